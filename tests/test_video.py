"""`diffcontrol eval --video`: one MP4 per trial, the policy camera beside the scene, the
blocked interval marked."""

from types import SimpleNamespace

import pytest

cv2 = pytest.importorskip("cv2")

from app.video import HEADER_H, HOLD_FRAMES, PANEL, TrialVideo  # noqa: E402


@pytest.fixture
def duck_env():
    import scenes

    env = scenes.make("duck")
    env.reset(seed=0)
    yield env
    env.close()


def read_frames(path):
    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            return frames
        frames.append(frame)


def test_a_trial_video_shows_both_views_and_marks_the_blocked_steps(duck_env, tmp_path):
    video = TrialVideo(duck_env, "diff_control  seed 0")
    blocked_from = 4
    for step in range(8):
        occluded = step >= blocked_from
        duck_env.unwrapped.set_occluded(occluded)
        obs = duck_env.unwrapped.observe()
        video(SimpleNamespace(step=step, obs=obs, occluded=occluded))
    result = SimpleNamespace(success=False, failure="time limit", perturbations=[])
    path = video.write(tmp_path / "trial.mp4", result)
    frames = read_frames(path)
    assert len(frames) == 8 - 1 + HOLD_FRAMES
    assert frames[0].shape == (HEADER_H + PANEL + 34, 2 * PANEL, 3)
    # the left panel is the policy camera: the board fills it once the camera is blocked
    left = [f[HEADER_H + 40 : HEADER_H + PANEL - 40, 40 : PANEL - 40].astype(float) for f in frames]
    assert left[6].std() < 0.5 * left[0].std()

    # a red border frames the policy camera while it is blocked, not before
    def red_border(frame):
        b, g, r = frame[HEADER_H + PANEL // 2, 1].astype(int)
        return r > 150 and g < 100 and b < 100

    assert not red_border(frames[2]) and red_border(frames[6])
    # the scene view (right) still shows the tank while the policy camera is blocked
    right = frames[6][HEADER_H + 40 : HEADER_H + PANEL - 40, PANEL + 40 :].astype(float)
    assert right.std() > 2 * left[6].std()
