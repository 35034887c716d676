"""scripts/paired.py: two evaluations on the same seeds, paired seed by seed (McNemar)."""

from __future__ import annotations

import json

import pytest

from app.episode import EpisodeResult
from app.rollout import summarize
from tests.policy_helpers import load_script


def _metrics(outcomes: dict[int, bool]) -> dict:
    """The metrics of an evaluation with these per-seed outcomes (`app.rollout.summarize`)."""
    results = [
        EpisodeResult(
            seed=s,
            success=ok,
            duration_s=1.0,
            failure="" if ok else "timeout",
            steps=10,
            instruction="scoop the duck",
        )  # fmt: skip
        for s, ok in outcomes.items()
    ]
    return summarize(results)


def test_summarize_records_each_trial_in_seed_order():
    m = _metrics({10_002: True, 10_000: False, 10_001: True})
    assert m["seeds"] == [10_002, 10_000, 10_001]
    assert m["successes"] == [True, False, True]
    assert m["success_rate"] == pytest.approx(2 / 3)


def test_paired_counts_and_exact_mcnemar(tmp_path, capsys):
    paired = load_script("paired")
    # A succeeds on seeds 0-5, B on 4-9: both 2 (4, 5), only A 4, only B 4, neither 2 (10, 11)
    a = {s: s <= 5 for s in range(12)}
    b = {s: 4 <= s <= 9 for s in range(12)}
    # what `diffcontrol eval --json` prints (the metrics wrapped), after a line of its log
    printed = {"task": "duck", "method": "diff_control", "metrics": _metrics(a)}
    (tmp_path / "a.json").write_text("progress line\n" + json.dumps(printed) + "\n")
    (tmp_path / "b.json").write_text(json.dumps(_metrics(b)))
    assert paired.main([str(tmp_path / "a.json"), str(tmp_path / "b.json"), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert (r["both"], r["only_a"], r["only_b"], r["neither"]) == (2, 4, 4, 2)
    assert r["mcnemar_p"] == pytest.approx(1.0)
    # 9 discordant seeds all one way: p = 2 / 2**9
    assert paired.mcnemar_exact(9, 0) == pytest.approx(2 / 512)
    # 7 against 1: p = 2 * (1 + 8) / 256
    assert paired.mcnemar_exact(1, 7) == pytest.approx(18 / 256)
    assert paired.mcnemar_exact(0, 0) == 1.0


def test_paired_reads_reproduce_results(tmp_path, capsys):
    paired = load_script("paired")
    results = {"results": {
        "diff_control": {"duck_occluded": _metrics({1: True, 2: True, 3: False})},
        "diffusion_policy": {"duck_occluded": _metrics({1: False, 2: True, 3: False})},
    }}  # fmt: skip
    path = tmp_path / "results.json"
    path.write_text(json.dumps(results))
    argv = [f"{path}:diff_control/duck_occluded", f"{path}:diffusion_policy/duck_occluded"]
    assert paired.main(argv) == 0
    out = capsys.readouterr().out
    assert "both 1, only A 1, only B 0, neither 1" in out


@pytest.mark.parametrize(
    "content, second, message",
    [
        (None, None, "no such file"),
        ("not json at all", None, "is JSON"),
        (json.dumps({"success_rate": 0.5, "seeds": [1, 2]}), None, "per-trial"),
        ("same", {5: True, 6: True}, "different seeds"),
    ],
)
def test_paired_refuses_what_cannot_be_paired(tmp_path, capsys, content, second, message):
    paired = load_script("paired")
    good = tmp_path / "good.json"
    good.write_text(json.dumps(_metrics({1: True, 2: False})))
    first = tmp_path / "first.json"
    if content == "same":
        first.write_text(json.dumps(_metrics(second)))
    elif content is not None:
        first.write_text(content)
    assert paired.main([str(first), str(good)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and message in err and len(err.splitlines()) == 1, err
