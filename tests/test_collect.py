"""`diffcontrol collect`: the dataset layout, resuming after an interruption, refusals."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from app.cli import main
from scenes.dataset import (
    OCCLUSION_MIN_STEPS,
    OCCLUSION_START,
    append_episode,
    collect,
    occlusion_interval,
    open_dataset,
    record_episode,
)
from scenes.errors import DatasetError

SIZE = 32  # small images keep the test fast; the layout is the same at 96


def check_dataset(path: Path, task: str, episodes: int) -> zarr.Group:
    group = open_dataset(path)
    ends = group["meta/episode_ends"][:]
    assert group.attrs["task"] == task and group.attrs["image_size"] == SIZE
    assert ends.shape == (episodes,) and ends.dtype == np.int64
    assert np.all(np.diff(ends) > 0) and ends[0] > 0
    rows = int(ends[-1])
    assert group["data/image"].shape == (rows, SIZE, SIZE, 3)
    assert group["data/image"].dtype == np.uint8
    for key, dim in (("action", 7), ("ee_pose", 7), ("target_pos", 3)):
        assert group[f"data/{key}"].shape == (rows, dim)
    assert group["data/occluded"].shape == (rows,) and group["data/occluded"].dtype == np.uint8
    assert group["meta/instruction"].shape == (episodes,)
    assert group["meta/seed"].shape == (episodes,)
    assert group["meta/strategy"].shape == (episodes,)
    assert all(isinstance(s, str) and s for s in group["meta/instruction"][:])
    return group


def test_collect_writes_the_replay_buffer_layout(tmp_path):
    out = tmp_path / "drum.zarr"
    result = collect("drum", 2, out, seed=5, image_size=SIZE, progress=False)
    assert result.episodes == 2 and result.new_episodes == 2
    group = check_dataset(out, "drum", 2)
    assert list(group["meta/seed"][:]) == [5, 6]
    # Action at row t is the command issued at step t; the pose at row t+1 has followed it
    # (except on strikes, whose target lies below the drum head the stick stops on).
    action, pose = group["data/action"][:], group["data/ee_pose"][:]
    end = group["meta/episode_ends"][0]
    error = np.linalg.norm(pose[1:end, :3] - action[: end - 1, :3], axis=1)
    assert np.median(error) < 0.002 and np.mean(error < 0.005) > 0.8


def test_interrupted_collection_resumes_into_a_valid_dataset(tmp_path):
    out = tmp_path / "duck.zarr"

    def stop_after_two(count):
        if count == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        collect("duck", 4, out, image_size=SIZE, progress=False, on_episode=stop_after_two)
    check_dataset(out, "duck", 2)

    # A crash in the middle of writing the third episode: its rows are there, its end is not
    # (plus the fill value a resize leaves behind before the end is written).
    group = zarr.open_group(str(out), mode="r+")
    rows = group["data/action"].shape[0]
    for key in ("image", "action", "ee_pose", "target_pos", "occluded"):
        arr = group[f"data/{key}"]
        arr.resize((rows + 17, *arr.shape[1:]))
    group["meta/episode_ends"].resize((3,))

    first_two = group["data/action"][:rows]
    result = collect("duck", 4, out, image_size=SIZE, progress=False)
    assert result.new_episodes == 2
    group = check_dataset(out, "duck", 4)
    np.testing.assert_array_equal(group["data/action"][:rows], first_two)
    assert len(set(group["meta/seed"][:])) == 4


def test_killed_collection_process_resumes(tmp_path):
    out = tmp_path / "drum.zarr"
    cmd = [
        sys.executable,
        "-m",
        "app.cli",
        "collect",
        "--task",
        "drum",
        "--episodes",
        "30",
        "--out",
        str(out),
        "--image-size",
        str(SIZE),
        "--no-progress",
    ]
    env = dict(os.environ, MUJOCO_GL="egl")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 50
        while time.time() < deadline:
            time.sleep(0.05)
            try:
                if zarr.open_group(str(out), mode="r")["meta/episode_ends"].shape[0] >= 1:
                    break
            except Exception:
                continue
        time.sleep(0.3)  # land somewhere inside the next episode's writes
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    done = zarr.open_group(str(out), mode="r")["meta/episode_ends"].shape[0]
    assert 1 <= done < 30
    assert (
        main(
            [
                "collect",
                "--task",
                "drum",
                "--episodes",
                str(done + 1),
                "--out",
                str(out),
                "--image-size",
                str(SIZE),
                "--no-progress",
            ]
        )
        == 0
    )
    check_dataset(out, "drum", done + 1)


def test_other_tasks_dataset_is_refused(tmp_path, capsys):
    out = tmp_path / "drum.zarr"
    collect("drum", 1, out, image_size=SIZE, progress=False)
    code = main(
        [
            "collect",
            "--task",
            "duck",
            "--episodes",
            "1",
            "--out",
            str(out),
            "--image-size",
            str(SIZE),
        ]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert "holds a 'drum' dataset" in err and "Traceback" not in err
    check_dataset(out, "drum", 1)  # untouched
    with pytest.raises(DatasetError, match="--image-size 32"):
        collect("drum", 2, out, image_size=96, progress=False)


@pytest.mark.parametrize("kind", ["file", "folder"])
def test_a_path_that_is_not_a_dataset_is_refused(tmp_path, capsys, kind):
    out = tmp_path / "thing"
    if kind == "file":
        out.write_bytes(os.urandom(100))
    else:
        out.mkdir()
        (out / "notes.txt").write_text("my notes")
    code = main(["collect", "--task", "duck", "--episodes", "1", "--out", str(out)])
    assert code == 2
    err = capsys.readouterr().err
    assert "not a" in err and "Traceback" not in err
    if kind == "folder":
        assert (out / "notes.txt").read_text() == "my notes"


def test_bad_episode_count_is_a_clear_error(tmp_path, capsys):
    assert (
        main(["collect", "--task", "drum", "--episodes", "0", "--out", str(tmp_path / "x.zarr")])
        == 2
    )
    assert "--episodes must be at least 1" in capsys.readouterr().err


def test_append_episode_writes_the_end_last(tmp_path):
    """The episode end is what makes rows count: without it they are dropped on resume."""
    from scenes.dataset import open_for_writing

    group = open_for_writing(tmp_path / "d.zarr", "drum", SIZE)
    steps = 3
    episode = {
        "image": np.zeros((steps, SIZE, SIZE, 3), np.uint8),
        "action": np.ones((steps, 7)),
        "ee_pose": np.ones((steps, 7)),
        "target_pos": np.ones((steps, 3)),
        "instruction": "hit the drum three times",
        "seed": 0,
    }
    append_episode(group, episode)
    append_episode(group, episode)
    assert list(group["meta/episode_ends"][:]) == [3, 6]


def test_occluded_frames_are_marked_and_show_the_board_while_the_expert_acts_on(tmp_path):
    import scenes

    env = scenes.make("duck", image_size=SIZE)
    try:
        clear, _ = record_episode(env, scenes.expert(env), 3)
        blocked, info = record_episode(env, scenes.expert(env), 3, occlusion=(8, 20))
        assert not env.unwrapped.occluded  # parked again for the next episode
    finally:
        env.close()
    assert info["success"]
    # The expert saw the true state: the same actions with and without the board.
    np.testing.assert_array_equal(blocked["action"], clear["action"])
    marked = np.flatnonzero(blocked["occluded"])
    assert blocked["occluded"].dtype == np.uint8 and list(marked) == list(range(8, 20))
    assert not clear["occluded"].any()
    inside, outside = blocked["image"][8:20].astype(int), blocked["image"][:8].astype(int)
    np.testing.assert_array_equal(blocked["image"][20:], clear["image"][20:])
    np.testing.assert_array_equal(outside, clear["image"][:8])
    # The board fills the frame: the blocked frames are alike whatever the arm does, and far
    # from the frames of the scene they replace.
    assert np.abs(inside - inside[0]).mean() < 1.0
    assert np.abs(inside - clear["image"][8:20].astype(int)).mean() > 20.0


def test_collect_occludes_the_share_of_episodes_it_is_told(tmp_path):
    out = tmp_path / "duck.zarr"
    collect("duck", 2, out, seed=2, image_size=SIZE, progress=False, occlusion_fraction=1.0)
    group = check_dataset(out, "duck", 2)
    occluded, ends = group["data/occluded"][:], group["meta/episode_ends"][:]
    for start, end, seed in zip(np.r_[0, ends[:-1]], ends, group["meta/seed"][:], strict=True):
        rows = np.flatnonzero(occluded[start:end])
        first, last = rows[0], rows[-1]
        assert OCCLUSION_START[0] <= first <= OCCLUSION_START[1]
        assert list(rows) == list(range(first, last + 1))  # one interval
        assert last + 1 - first >= OCCLUSION_MIN_STEPS or last == end - start - 1
        assert (first, last + 1) == tuple(
            np.minimum(occlusion_interval(seed, 1.0, 150), end - start)
        )
    assert set(group["meta/strategy"][:]) <= {"left", "right"}
    share = np.mean([occlusion_interval(seed, 0.5, 150) is not None for seed in range(400)])
    assert 0.4 < share < 0.6
    assert all(occlusion_interval(seed, 0.0, 150) is None for seed in range(100))


def test_a_dataset_from_before_the_occluder_key_resumes_and_loads(tmp_path):
    from policy.dataset import load_replay_buffer

    out = tmp_path / "drum.zarr"
    collect("drum", 1, out, image_size=SIZE, progress=False)
    group = zarr.open_group(str(out), mode="r+")
    rows = group["data/action"].shape[0]
    del group["data/occluded"], group["meta/strategy"]  # as the first datasets were written
    assert load_replay_buffer(out, keys=("image",))["action"].shape == (rows, 7)
    collect("drum", 2, out, image_size=SIZE, progress=False, occlusion_fraction=1.0)
    group = check_dataset(out, "drum", 2)
    occluded = group["data/occluded"][:]
    assert not occluded[:rows].any() and occluded[rows:].any()
    assert list(group["meta/strategy"][:]) == ["", ""]


def test_occlusion_fraction_is_checked_and_explained(tmp_path, capsys):
    out = str(tmp_path / "x.zarr")
    code = main(["collect", "--task", "duck", "--occlusion-fraction", "1.5", "--out", out])
    assert code == 2
    err = capsys.readouterr().err
    assert "--occlusion-fraction must be between 0 and 1, got 1.5" in err
    assert "Traceback" not in err and not Path(out).exists()
    with pytest.raises(SystemExit):
        main(["collect", "--help"])
    assert "data/occluded" in capsys.readouterr().out


def test_the_blocked_view_is_recorded_and_a_resume_must_repeat_it(tmp_path, capsys):
    out = tmp_path / "duck.zarr"
    collect("duck", 1, out, seed=2, image_size=SIZE, progress=False, occlusion_fraction=1.0,
            blocked_view="last-seen")  # fmt: skip
    assert open_dataset(out).attrs["blocked_view"] == "last-seen"
    with pytest.raises(DatasetError, match="collected with --blocked-view last-seen"):
        collect("duck", 2, out, seed=2, image_size=SIZE, progress=False)
    assert open_dataset(out)["meta/episode_ends"].shape == (1,)  # nothing lost
    # A dataset from before the attribute was collected true-state.
    del zarr.open_group(str(out), mode="r+").attrs["blocked_view"]
    with pytest.raises(DatasetError, match="collected with --blocked-view true-state"):
        collect("duck", 2, out, seed=2, image_size=SIZE, progress=False, blocked_view="last-seen")
    with pytest.raises(SystemExit):
        main(["collect", "--task", "duck", "--blocked-view", "x-ray", "--out", str(out)])
    assert "invalid choice: 'x-ray'" in capsys.readouterr().err


def test_approach_noise_pushes_the_arm_off_the_path_and_records_the_clean_command():
    import scenes
    from scenes.dataset import ApproachNoise

    env = scenes.make("duck", image_size=SIZE)
    try:
        clean, _ = record_episode(env, scenes.expert(env), 3)
        noisy, info = record_episode(env, scenes.expert(env), 3, noise=ApproachNoise())
        again, _ = record_episode(env, scenes.expert(env), 3, noise=ApproachNoise())
    finally:
        env.close()
    assert info["success"]
    np.testing.assert_array_equal(noisy["action"], again["action"])  # drawn from the seed
    steps = min(len(clean["ee_pose"]), len(noisy["ee_pose"]))
    # The arm went where the noise pushed it: centimetres off the clean episode's path ...
    off = np.linalg.norm(noisy["ee_pose"][:steps, :2] - clean["ee_pose"][:steps, :2], axis=1)
    assert off.max() > 0.02
    # ... while the recorded commands are the expert's own: no step faster than its fastest
    # approach (25 cm/s at 10 Hz), where the executed ones jump by the noise.
    jumps = np.linalg.norm(np.diff(noisy["action"][:, :3], axis=0), axis=1)
    assert jumps.max() <= 0.025 + 1e-6
    assert np.abs(noisy["ee_pose"][:, :2] - noisy["action"][:, :2]).max() > 0.03


def test_approach_noise_is_recorded_checked_and_refused_where_it_does_not_apply(tmp_path):
    out = tmp_path / "duck.zarr"
    collect("duck", 1, out, seed=2, image_size=SIZE, progress=False, occlusion_fraction=0.0,
            approach_noise=1.0)  # fmt: skip
    assert open_dataset(out).attrs["approach_noise"] == 1.0
    with pytest.raises(DatasetError, match="collected with --approach-noise 1.0"):
        collect("duck", 2, out, seed=2, image_size=SIZE, progress=False, occlusion_fraction=0.0)
    with pytest.raises(DatasetError, match="between 0 and 3"):
        collect("duck", 1, tmp_path / "x.zarr", image_size=SIZE, approach_noise=float("nan"))
    with pytest.raises(DatasetError, match="duck expert only"):
        collect("drum", 1, tmp_path / "y.zarr", image_size=SIZE, approach_noise=0.5)
    assert not (tmp_path / "x.zarr").exists() and not (tmp_path / "y.zarr").exists()


def test_the_duck_approach_is_recorded_checked_and_refused_where_it_does_not_apply(tmp_path):
    out = tmp_path / "duck.zarr"
    over = collect("duck", 1, out, seed=2, image_size=SIZE, progress=False,
                   occlusion_fraction=0.0, duck_approach="over")  # fmt: skip
    assert open_dataset(out).attrs["duck_approach"] == "over"
    side = collect("duck", 1, tmp_path / "side.zarr", seed=2, image_size=SIZE, progress=False,
                   occlusion_fraction=0.0)  # fmt: skip
    assert over.steps != side.steps  # the same seed, another path to the duck
    with pytest.raises(DatasetError, match="collected with --duck-approach over"):
        collect("duck", 2, out, seed=2, image_size=SIZE, progress=False, occlusion_fraction=0.0)
    with pytest.raises(DatasetError, match="must be one of side, over"):
        collect("duck", 1, tmp_path / "x.zarr", image_size=SIZE, duck_approach="straight")
    with pytest.raises(DatasetError, match="duck expert only"):
        collect("drum", 1, tmp_path / "y.zarr", image_size=SIZE, duck_approach="over")
    assert not (tmp_path / "x.zarr").exists() and not (tmp_path / "y.zarr").exists()


def _lead_to(side: float, steps: list):
    """A takeover driver that slides the bowl 6 cm towards the duck with its yaw turned
    `side` rad from the line robot -> duck, a pose the expert would not take itself."""

    def drive(env, obs, info, step):
        steps.append(step)
        duck = env.unwrapped.duck_pos
        start = obs["ee_pose"][:3]
        toward = (duck[:2] - start[:2]) / np.linalg.norm(duck[:2] - start[:2])
        yaw = np.arctan2(duck[1], duck[0]) + side
        return np.array([*(start[:2] + 0.006 * toward), start[2], 0.0, 0.0, yaw, 0.0])

    return drive


@pytest.mark.parametrize("side, strategy", [(1.1, "right"), (-1.1, "left")])
def test_takeover_marks_the_driven_steps_and_the_expert_finishes_from_the_last_command(
    side, strategy
):
    import scenes
    from scenes.dataset import Takeover

    env = scenes.make("duck", image_size=SIZE)
    called: list = []
    takeover = Takeover(drive=_lead_to(side, called), steps=(6, 12), name="test")
    k = takeover.steps_for(3)
    try:
        episode, info = record_episode(env, scenes.expert(env), 3, takeover=takeover)
    finally:
        env.close()
    assert 6 <= k <= 12 and called == list(range(k))
    assert info["success"]
    assert episode["driven"].tolist() == [1] * k + [0] * (len(episode["action"]) - k)
    # The expert went on from where the driver left the bowl, on the side its yaw led to.
    assert np.linalg.norm(episode["action"][k, :3] - episode["action"][k - 1, :3]) <= 0.025 + 1e-6
    assert episode["strategy"] == strategy


def test_takeover_is_recorded_mixes_with_expert_episodes_and_refuses_bad_actions(tmp_path):
    from scenes.dataset import Takeover

    out = tmp_path / "duck.zarr"
    takeover = Takeover(drive=_lead_to(1.1, []), steps=(5, 5), name="test")
    collect("duck", 1, out, seed=3, image_size=SIZE, progress=False, occlusion_fraction=0.0)
    collect("duck", 2, out, seed=3, image_size=SIZE, progress=False, occlusion_fraction=0.0,
            takeover=takeover)  # fmt: skip
    group = open_dataset(out)
    ends = group["meta/episode_ends"][:]
    driven = group["data/driven"][:]
    assert not driven[: ends[0]].any() and driven[ends[0] : ends[0] + 5].all()
    assert not driven[ends[0] + 5 :].any()
    assert group.attrs["takeover"] == [{"first_episode": 1, "driver": "test", "steps": [5, 5]}]

    def nan_driver(env, obs, info, step):
        return np.full(7, np.nan)

    bad = Takeover(drive=nan_driver, steps=(2, 4), name="nan")
    with pytest.raises(DatasetError, match="not a finite \\(7,\\) pose"):
        collect("duck", 3, out, seed=3, image_size=SIZE, progress=False, takeover=bad)
    assert open_dataset(out)["meta/episode_ends"].shape == (2,)  # nothing lost
    with pytest.raises(DatasetError, match="duck expert only"):
        collect("drum", 1, tmp_path / "d.zarr", image_size=SIZE, takeover=takeover)
    with pytest.raises(DatasetError, match="do not go together"):
        collect("duck", 1, tmp_path / "e.zarr", image_size=SIZE, takeover=takeover,
                approach_noise=1.0)  # fmt: skip
    with pytest.raises(DatasetError, match="1 <= lo <= hi"):
        Takeover(drive=nan_driver, steps=(4, 2))


def test_takeover_flags_are_explained_and_a_bad_checkpoint_is_one_line(tmp_path, capsys):
    out = tmp_path / "x.zarr"
    base = ["collect", "--task", "duck", "--out", str(out)]
    assert main([*base, "--takeover-steps", "8-24"]) == 2
    assert "--takeover-steps goes with --takeover-from" in capsys.readouterr().err
    assert main([*base, "--takeover-from", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error: --takeover-from: No checkpoint at" in err[0], err
    assert not out.exists()
    with pytest.raises(SystemExit):
        main([*base, "--takeover-from", "x", "--takeover-steps", "9-3"])
    assert "expected 1 <= A <= B" in capsys.readouterr().err


def test_taking_over_a_low_bowl_the_expert_does_not_lift_it_first():
    import scenes
    from scenes.dataset import Takeover

    env = scenes.make("duck", image_size=SIZE)
    surface = env.unwrapped.surface_z
    lead = _lead_to(1.1, [])

    def low(env, obs, info, step):  # the same drive, the bowl commanded 2 cm above the water
        action = lead(env, obs, info, step)
        action[2] = surface + 0.02
        return action

    try:
        episode, info = record_episode(
            env, scenes.expert(env), 3, takeover=Takeover(drive=low, steps=(12, 12))
        )
    finally:
        env.close()
    z = episode["action"][:, 2]
    assert z[11] < surface + 0.03  # the driver left the bowl low ...
    assert z[12:20].max() <= z[11] + 1e-6  # ... and the expert went on from there, not up


def test_takeover_from_the_shipped_diff_control_drives_the_first_k_steps(tmp_path):
    """The CLI path: the shipped policy drives (PolicyLead), the expert finishes."""
    from scenes.dataset import Takeover

    out = tmp_path / "duck.zarr"
    args = ["collect", "--task", "duck", "--episodes", "1", "--no-progress", "--out", str(out)]
    ckpt = str(Path(__file__).resolve().parents[1] / "assets/checkpoints/duck/diff_control")
    assert main([*args, "--takeover-from", ckpt, "--occlusion-fraction", "0"]) == 0
    group = open_dataset(out)
    k = Takeover(drive=print).steps_for(int(group["meta/seed"][0]))
    driven = group["data/driven"][:]
    assert driven.tolist() == [1] * k + [0] * (len(driven) - k)
    assert group.attrs["takeover"][0]["driver"].startswith("diff_control ")
