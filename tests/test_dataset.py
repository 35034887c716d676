import numpy as np
import pytest
import torch

from policy.dataset import WindowDataset, load_replay_buffer
from policy.errors import DatasetError


def make(full=False):
    # two episodes: 0..9 and 100..105, action = step value
    action = np.concatenate([np.arange(10), 100 + np.arange(6)])[:, None].astype(np.float32)
    return WindowDataset(
        action,
        np.array([10, 16]),
        window=4,
        execution_horizon=2,
        state=action.copy(),
        full_windows_only=full,
    )


def test_windows_and_previous_windows_follow_the_replay_buffer_convention():
    ds = make()
    b = ds.batch(torch.tensor([3]))  # step 3
    assert b["action"][0, :, 0].tolist() == [3, 4, 5, 6]
    assert b["prev_action"][0, :, 0].tolist() == [1, 2, 3, 4]
    assert b["state"][0, 0] == 3


def test_windows_are_padded_inside_their_own_episode():
    ds = make()
    end = ds.batch(torch.tensor([8]))
    assert end["action"][0, :, 0].tolist() == [8, 9, 9, 9]  # never crosses into episode 2
    start = ds.batch(torch.tensor([10]))
    assert start["prev_action"][0, :, 0].tolist() == [100, 100, 100, 101]


def test_full_windows_only_skips_padded_steps():
    ds = make(full=True)
    steps = ds.indices.tolist()
    assert steps == [2, 3, 4, 5, 6, 12]


def test_epochs_split_across_processes_without_overlap():
    ds = make()
    a = torch.cat([b["state"] for b in ds.iter_batches(2, epoch=0, rank=0, world_size=2)])
    b = torch.cat([b["state"] for b in ds.iter_batches(2, epoch=0, rank=1, world_size=2)])
    assert not set(a[:, 0].tolist()) & set(b[:, 0].tolist())


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"episode_ends": np.array([10, 15])}, "episode_ends"),
        ({"state": np.zeros((3, 1))}, "has 3 rows"),
        ({"action": np.full((16, 1), np.nan)}, "NaN"),
    ],
)
def test_inconsistent_arrays_are_rejected(kwargs, match):
    args = {"action": np.zeros((16, 1)), "episode_ends": np.array([10, 16])}
    args.update(kwargs)
    with pytest.raises(DatasetError, match=match):
        WindowDataset(window=4, execution_horizon=2, **args)


def test_missing_or_foreign_stores_are_reported(tmp_path):
    with pytest.raises(DatasetError, match="No dataset at"):
        load_replay_buffer(tmp_path / "none.zarr")
    junk = tmp_path / "junk.zarr"
    junk.write_text("hello")
    with pytest.raises(DatasetError):
        load_replay_buffer(junk)


def test_a_zarr_replay_buffer_is_read(tmp_path):
    import zarr

    root = zarr.open_group(str(tmp_path / "d.zarr"), mode="w")
    root.create_array("data/action", data=np.arange(12, dtype=np.float32).reshape(6, 2))
    root.create_array("data/ee_pose", data=np.arange(42, dtype=np.float32).reshape(6, 7))
    root.create_array("meta/episode_ends", data=np.array([4, 6], dtype=np.int64))
    root.attrs["task"] = "drum"
    buf = load_replay_buffer(tmp_path / "d.zarr", keys=("ee_pose",))
    assert buf["action"].shape == (6, 2) and buf["ee_pose"].shape == (6, 7)
    assert buf["attrs"]["task"] == "drum"
    with pytest.raises(DatasetError, match="no 'data/image'"):
        load_replay_buffer(tmp_path / "d.zarr", keys=("image",))


def replay_store(path, episodes=6, steps=40, chunk=64):
    """A small replay buffer as `diffcontrol collect` writes it (chunked rows)."""
    import zarr

    rng = np.random.default_rng(0)
    n = episodes * steps
    root = zarr.open_group(str(path), mode="w")
    action = np.cumsum(rng.normal(0, 0.01, size=(n, 7)), axis=0).astype(np.float32)
    action[:, 6] = 0.0  # the gripper does not move in this task: a constant channel is fine
    root.create_array("data/action", data=action, chunks=(chunk, 7))
    root.create_array("data/ee_pose", data=action + 0.001, chunks=(chunk, 7))
    root.create_array(
        "data/image",
        data=rng.integers(0, 255, (n, 8, 8, 3), dtype=np.uint8),
        chunks=(chunk, 8, 8, 3),
    )
    root.create_array("data/occluded", data=np.zeros(n, dtype=np.uint8), chunks=(chunk,))
    # A target that stays put (one drum position) is fine too.
    target = np.tile(np.float32([0.5, 0.0, 0.1]), (n, 1))
    root.create_array("data/target_pos", data=target, chunks=(chunk, 3))
    ends = np.arange(1, episodes + 1, dtype=np.int64) * steps
    root.create_array("meta/episode_ends", data=ends)
    root.attrs["task"] = "duck"
    return path


KEYS = ("image", "ee_pose", "target_pos", "occluded")


def test_a_whole_store_passes_the_integrity_checks(tmp_path):
    buf = load_replay_buffer(replay_store(tmp_path / "d.zarr"), keys=KEYS)
    assert buf["action"].shape == (240, 7) and not buf["occluded"].any()


@pytest.mark.parametrize("key", ["action", "image", "ee_pose"])
def test_a_store_with_a_deleted_chunk_is_refused(tmp_path, key):
    import shutil

    path = replay_store(tmp_path / "d.zarr")
    chunk = path / "data" / key / "c" / "1"
    assert chunk.exists()
    shutil.rmtree(chunk)
    with pytest.raises(DatasetError, match=f"'data/{key}' is missing 1 of its 4 chunks"):
        load_replay_buffer(path, keys=KEYS)


def test_a_store_with_every_action_chunk_deleted_is_refused(tmp_path):
    import shutil

    path = replay_store(tmp_path / "d.zarr")
    shutil.rmtree(path / "data" / "action" / "c")
    with pytest.raises(DatasetError, match="'data/action' is missing 4 of its 4 chunks"):
        load_replay_buffer(path, keys=KEYS)


def test_episode_ends_that_do_not_increase_are_refused(tmp_path):
    import zarr

    path = replay_store(tmp_path / "d.zarr")
    zarr.open_group(str(path), mode="r+")["meta/episode_ends"][2] = 40
    with pytest.raises(DatasetError, match="episode_ends is not increasing"):
        load_replay_buffer(path, keys=KEYS)


def test_an_episode_whose_commanded_position_never_moves_is_refused(tmp_path):
    import zarr

    path = replay_store(tmp_path / "d.zarr")
    action = zarr.open_group(str(path), mode="r+")["data/action"]
    action[80:120, :3] = 0.25  # episode 2 overwritten with one pose
    with pytest.raises(DatasetError, match=r"episode 2 \(rows 80-119\).*never moves"):
        load_replay_buffer(path, keys=KEYS)


def test_an_array_with_one_value_in_every_row_is_refused(tmp_path):
    import zarr

    path = replay_store(tmp_path / "d.zarr")
    zarr.open_group(str(path), mode="r+")["data/image"][:] = 7
    with pytest.raises(DatasetError, match="'data/image' holds the same value in every row"):
        load_replay_buffer(path, keys=KEYS)


def test_normaliser_maps_the_range_to_unit_interval_and_a_constant_dimension_back_to_itself():
    from policy.normalizer import MinMaxNormalizer

    norm = MinMaxNormalizer(2).fit(np.array([[0.0, 5.0], [2.0, 5.0], [1.0, 5.0]]))
    x = torch.tensor([[0.0, 5.0], [2.0, 5.0]])
    assert torch.allclose(norm.normalize(x), torch.tensor([[-1.0, 0.0], [1.0, 0.0]]))
    # whatever the network outputs for the constant dimension, it comes back as the constant
    y = torch.tensor([[0.3, -1.0], [-0.5, 1.0]])
    assert torch.allclose(norm.unnormalize(y)[:, 1], torch.tensor([5.0, 5.0]))
    assert torch.allclose(norm.unnormalize(norm.normalize(x)), x)


def test_select_episodes_keeps_those_episodes_steps_and_counts_their_ends_from_zero():
    from policy.dataset import select_episodes

    ends = np.array([3, 7, 12, 14])
    buf = {
        "episode_ends": ends,
        "action": np.arange(14, dtype=np.float32)[:, None],
        "image": np.arange(14)[:, None, None] * np.ones((1, 2, 2)),
        "instruction": np.array(["a", "b", "c", "d"]),
        "seed": np.array([10, 11, 12, 13]),
        "attrs": {"task": "duck"},
    }
    out = select_episodes(buf, 1, 2)
    assert out["episode_ends"].tolist() == [4, 9]
    assert out["action"][:, 0].tolist() == list(range(3, 12))
    assert out["image"][:, 0, 0].tolist() == list(range(3, 12))
    assert out["instruction"].tolist() == ["b", "c"] and out["seed"].tolist() == [11, 12]
    assert out["attrs"] == {"task": "duck"}
    assert select_episodes(buf, 0, 0)["action"][:, 0].tolist() == [0, 1, 2]
    assert select_episodes(buf, 3, 3)["episode_ends"].tolist() == [2]


@pytest.mark.parametrize(
    ("first", "last", "match"), [(2, 4, "has 4 episodes"), (3, 1, "first"), (-1, 2, "first")]
)
def test_an_episode_range_outside_the_dataset_is_refused(first, last, match):
    from policy.dataset import select_episodes

    buf = {"episode_ends": np.array([3, 7, 12, 14]), "action": np.zeros((14, 1))}
    with pytest.raises(DatasetError, match=match):
        select_episodes(buf, first, last)


def test_driven_steps_start_no_window_but_fill_the_previous_windows_after_them():
    """Takeover data: where another driver commanded (steps 0-3 of episode 1), no training
    window starts; the first expert window's previous window still holds what it did."""
    action = np.concatenate([np.arange(10), 100 + np.arange(6)])[:, None].astype(np.float32)
    driven = np.zeros(16, bool)
    driven[:4] = True
    ds = WindowDataset(action, np.array([10, 16]), window=4, execution_horizon=2, driven=driven)
    assert ds.indices.tolist() == [4, 5, 6, 7, 8, 9, *range(10, 16)]
    first = ds.batch(torch.tensor([0]))
    assert first["action"][0, :, 0].tolist() == [4, 5, 6, 7]
    assert first["prev_action"][0, :, 0].tolist() == [2, 3, 4, 5]
    with pytest.raises(DatasetError, match="Every step is marked `driven`"):
        WindowDataset(action, np.array([10, 16]), 4, 2, driven=np.ones(16, bool))
    with pytest.raises(DatasetError, match="`driven` has 3 rows"):
        WindowDataset(action, np.array([10, 16]), 4, 2, driven=np.ones(3, bool))
