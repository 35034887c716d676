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


def test_eval_with_video_writes_one_mp4_per_trial_and_the_same_result(tmp_path):
    from app.catalogue import EvalRequest
    from app.checkpoints import load_executor
    from app.rollout import evaluate_task

    request = dict(trials=1, occlude=True, progress=False)
    plain = evaluate_task(load_executor("duck", "image_bc", seed=0), "duck", EvalRequest(**request))
    recorded = evaluate_task(
        load_executor("duck", "image_bc", seed=0),
        "duck",
        EvalRequest(**request, video_dir=str(tmp_path)),
    )
    videos = sorted(tmp_path.glob("*.mp4"))
    assert [v.name for v in videos] == ["image_bc_seed10000.mp4"]
    frames = read_frames(videos[0])
    # one frame per control step and the reset, the last held
    assert len(frames) == round(plain["duration_mean"] * 10) + HOLD_FRAMES
    # recording changes nothing the policy sees or does
    for key in ("success_rate", "duration_mean", "execution_gap_mean", "failures"):
        assert recorded[key] == plain[key], key
