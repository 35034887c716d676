"""scripts/duck_perception.py: how precisely image features tell where the duck is."""

from __future__ import annotations

import json

import numpy as np
import pytest
from policy_helpers import load_script

perception = load_script("duck_perception")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """Two duck episodes at 32 px and a Diffusion Policy with a target head trained 2 steps
    on them (and one without)."""
    from app import cli

    root = tmp_path_factory.mktemp("perception")
    data = str(root / "duck.zarr")
    collect = ["collect", "--task", "duck", "--episodes", "2", "--image-size", "32"]
    assert cli.main([*collect, "--no-progress", "--out", data]) == 0
    train = ["train", "--task", "duck", "--data", data, "--steps", "2", "--no-progress"]
    assert cli.main([*train, "--method", "diffusion_policy", "--target-weight", "1",
                     "--out", str(root / "aux")]) == 0  # fmt: skip
    assert cli.main([*train, "--method", "image_bc", "--out", str(root / "bc")]) == 0
    return root, data


def test_error_cm_and_ridge():
    truth = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    predicted = np.array([[0.01, 0.0], [0.0, 0.02], [0.03, 0.04], [0.0, 0.0]])
    e = perception.error_cm(predicted, truth)
    assert e == {"median_cm": 1.5, "mean_cm": 2.0, "p90_cm": 4.1, "frames": 4}
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 5))
    y = x @ rng.normal(size=(5, 2)) + 0.3
    w = perception.ridge(x, y, strength=1e-9)
    np.testing.assert_allclose(perception._ridge_apply(x, w), y, atol=1e-6)


def test_replan_frames_are_every_eighth_clear_step(tiny):
    import zarr

    _, data = tiny
    images, ee, duck = perception.replan_frames(data)
    z = zarr.open_group(data, mode="r")
    ends = z["meta/episode_ends"][:]
    blocked = z["data/occluded"][:]
    every_8th = [s for start, end in zip(np.r_[0, ends[:-1]], ends, strict=True)
                 for s in range(start, end, 8)]  # fmt: skip
    expected = [s for s in every_8th if not blocked[s]]
    assert 0 < len(expected) < len(every_8th)  # the collection blocked some of them
    assert len(images) == len(expected) and images.shape[1:] == (32, 32, 3)
    np.testing.assert_array_equal(duck, z["data/target_pos"][:][expected, :2])
    np.testing.assert_array_equal(ee, z["data/ee_pose"][:][expected])


def test_probe_reads_the_features_and_the_target_head(tiny, capsys):
    root, data = tiny
    assert perception.main(["probe", str(root / "aux"), "--fit-data", data, "--data", data,
                            "--json"]) == 0  # fmt: skip
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("ridge", "target_head"):
        assert out[key]["frames"] > 0 and np.isfinite(out[key]["mean_cm"])
    # a read-out fitted and tested on the same few frames is nearly exact
    assert out["ridge"]["mean_cm"] < 0.5


def test_dedicated_trains_the_encoder_alone(tiny, capsys):
    _, data = tiny
    assert perception.main(["dedicated", "--fit-data", data, "--data", data, "--steps", "2",
                            "--no-progress"]) == 0  # fmt: skip
    assert "dedicated encoder: duck x, y read" in capsys.readouterr().out


def test_bad_input_is_one_line(tiny, capsys, tmp_path):
    root, data = tiny
    bad = [
        (["probe", str(root / "bc"), "--data", data], "the probe reads the diffusion methods"),
        (["probe", str(tmp_path / "none"), "--data", data], "No checkpoint"),
        (["probe", str(root / "aux"), "--data", str(tmp_path / "x.zarr")], "No dataset"),
        (["dedicated", "--data", data, "--steps", "0"], "at least 1"),
    ]
    for argv, message in bad:
        assert perception.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, err
