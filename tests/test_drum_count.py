""" "Hit the drum N times": the count read from the instruction, the env that judges exactly N
hits, the expert that strikes N times, datasets with the counts mixed, and the three-strike
default left exactly as it was (issue 14)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import zarr

import scenes
from scenes.dataset import collect
from scenes.drum_instructions import (
    COUNTS,
    DEFAULT_COUNT,
    EXTRA_TRAINING_INSTRUCTIONS,
    HELD_OUT_INSTRUCTIONS,
    TRAINING_INSTRUCTIONS,
    CountError,
    paraphrases,
    parse_hit_count,
    training_instructions,
)
from scenes.errors import DatasetError, SceneError

# ---- reading the count ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "text,count",
    [
        ("hit the drum once", 1),
        ("give the drum one beat", 1),
        ("hit the drum twice", 2),
        ("Hit The Drum THRICE", 3),
        ("strike it 4 times", 4),
        ("hit the drum for 5 times", 5),  # the authors' drum prompt
        ("five beats, then stop. Five!", 5),  # the same count twice is one count
        ("drum, 2 times", 2),
    ],
)
def test_the_count_is_read_from_words_digits_and_once_twice_thrice(text, count):
    assert parse_hit_count(text) == count


@pytest.mark.parametrize("count", COUNTS)
def test_every_paraphrase_trained_or_held_out_names_its_count(count):
    for text in TRAINING_INSTRUCTIONS[count] + HELD_OUT_INSTRUCTIONS[count]:
        assert parse_hit_count(text) == count, text


def test_at_least_eight_training_paraphrases_per_count_and_none_held_out_is_trained():
    trained = set(training_instructions())
    for count in COUNTS:
        assert len(set(TRAINING_INSTRUCTIONS[count])) >= 8
        assert len(HELD_OUT_INSTRUCTIONS[count]) >= 4
        assert not trained & set(HELD_OUT_INSTRUCTIONS[count])
    # digits and words are both trained, for every count but three (its ten are the ones
    # from before counts existed; the held-out set has "3")
    for count in (1, 2, 4, 5):
        assert any(str(count) in t for t in TRAINING_INSTRUCTIONS[count])


def test_the_extra_training_phrasings_name_their_count_and_share_nothing_held_out():
    held_out = {t for n in COUNTS for t in HELD_OUT_INSTRUCTIONS[n]}
    for count in COUNTS:
        extra = EXTRA_TRAINING_INSTRUCTIONS[count]
        assert len(set(extra)) >= 8
        assert all(parse_hit_count(t) == count for t in extra)
        assert not set(extra) & held_out and not set(extra) & set(TRAINING_INSTRUCTIONS[count])
        # nor the held-out set's verbs and sentence shapes
        for text in extra:
            assert not any(
                w in text for w in ("bang", "whack", "use the stick", "on the drum, then")
            )
        assert paraphrases(extra[0]) == TRAINING_INSTRUCTIONS[count] + extra
    with pytest.raises(CountError):
        paraphrases("hit the drum")


@pytest.mark.parametrize(
    "text,why",
    [
        ("hit the drum", "No number of strikes"),
        ("play some beats on the drum", "No number of strikes"),
        ("hit the drum zero times", "asks for 0 strikes"),
        ("hit the drum six times", "asks for 6 strikes"),
        ("hit the drum 19 times", "asks for 19 strikes"),
        ("hit the drum 2.5 times", "not a whole number"),
        ("hit the drum two or three times", "more than one count"),
        ("", "No number of strikes"),
    ],
)
def test_a_missing_or_impossible_count_is_refused_naming_the_counts_understood(text, why):
    with pytest.raises(CountError, match=why) as info:
        parse_hit_count(text)
    message = str(info.value)
    assert "one to five" in message and "\n" not in message
    assert isinstance(info.value, ValueError)


def test_text_that_is_not_a_string_is_refused():
    with pytest.raises(CountError, match="should be text"):
        parse_hit_count(3)


# ---- the env -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def drum():
    env = scenes.make("drum", camera=False)
    yield env
    env.close()


def run_expert(env, seed, count=None):
    """(last info, actions (T, 7), hits after each step (T,)) of one expert episode."""
    options = None if count is None else {"target_hits": count}
    policy = scenes.expert(env)
    obs, info = env.reset(seed=seed, options=options)
    actions, hits = [], []
    while True:
        action = policy(obs, info)
        obs, _, terminated, truncated, info = env.step(action)
        actions.append(action)
        hits.append(info["hits"])
        if terminated or truncated:
            return info, np.array(actions), np.array(hits)


def replay(env, seed, count, actions, hold_to_the_end=False):
    """Execute `actions` from reset(seed) in an env asked for `count`; with `hold_to_the_end`
    the last action is repeated until the episode ends. Returns the last info."""
    env.reset(seed=seed, options={"target_hits": count})
    steps = list(actions)
    while True:
        action = steps.pop(0) if steps else actions[-1]
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated or (not steps and not hold_to_the_end):
            return info


def test_the_default_count_is_three_and_info_reports_it(drum):
    _, info = drum.reset(seed=0)
    assert info["target_hits"] == DEFAULT_COUNT == 3 and info["hits"] == 0
    assert drum.unwrapped.instruction in TRAINING_INSTRUCTIONS[3]


def test_a_reset_option_asks_for_one_episode_and_the_env_option_for_all(drum):
    _, info = drum.reset(seed=0, options={"target_hits": 5})
    assert info["target_hits"] == 5
    assert parse_hit_count(drum.unwrapped.instruction) == 5
    _, info = drum.reset(seed=0)
    assert info["target_hits"] == 3
    env = scenes.make("drum", camera=False, target_hits=2)
    try:
        for seed in range(3):
            _, info = env.reset(seed=seed)
            assert info["target_hits"] == 2
            assert env.unwrapped.instruction in TRAINING_INSTRUCTIONS[2]
    finally:
        env.close()


def test_an_instruction_given_at_reset_is_the_episodes_and_sets_its_count(drum):
    _, plain = drum.reset(seed=4)
    pose = drum.unwrapped.ee_pose().copy()
    _, info = drum.reset(seed=4, options={"instruction": "give the drum two hits"})
    assert info["target_hits"] == 2
    assert drum.unwrapped.instruction == "give the drum two hits"
    np.testing.assert_array_equal(drum.unwrapped.ee_pose(), pose)  # the same scene
    with pytest.raises(CountError, match="disagree"):
        drum.reset(seed=4, options={"instruction": "hit it twice", "target_hits": 3})
    with pytest.raises(CountError, match="counts understood|No number"):
        drum.reset(seed=4, options={"instruction": "play the drum"})


def test_held_out_phrasings_are_drawn_only_from_the_held_out_set():
    env = scenes.make("drum", camera=False, target_hits=4, phrasings="held_out")
    try:
        drawn = set()
        for seed in range(12):
            env.reset(seed=seed)
            drawn.add(env.unwrapped.instruction)
        assert drawn <= set(HELD_OUT_INSTRUCTIONS[4]) and len(drawn) > 1
    finally:
        env.close()
    with pytest.raises(SceneError, match="Unknown phrasings"):
        scenes.make("drum", camera=False, phrasings="mine")


@pytest.mark.parametrize("bad", [0, 6, 2.5, True, "3"])
def test_an_impossible_count_is_refused_at_make_and_at_reset(drum, bad):
    with pytest.raises(CountError, match="integer from 1 to 5"):
        scenes.make("drum", camera=False, target_hits=bad)
    drum.reset(seed=0, options={"target_hits": 4})
    with pytest.raises(CountError):
        drum.reset(seed=1, options={"target_hits": bad})
    assert drum.unwrapped.target_hits == 4  # the refused reset changed nothing


def test_the_duck_takes_no_count():
    with pytest.raises(SceneError, match="target_hits"):
        scenes.make("duck", camera=False, target_hits=2)


def test_the_count_does_not_change_the_scene_a_seed_draws(drum):
    scenes_drawn = []
    for count in COUNTS:
        obs, _ = drum.reset(seed=7, options={"target_hits": count})
        u = drum.unwrapped
        scenes_drawn.append((u.drum_pos.copy(), obs["ee_pose"].copy(), u.episode_seed))
    for pos, pose, episode_seed in scenes_drawn[1:]:
        np.testing.assert_array_equal(pos, scenes_drawn[0][0])
        np.testing.assert_array_equal(pose, scenes_drawn[0][1])
        assert episode_seed == scenes_drawn[0][2]


# Recorded with the code before counts existed (commit e468f8b): the evaluation seeds'
# instructions, expert seeds and drum positions, and the expert's episode (length, sum of
# |action|) on two collection seeds. The default env must still draw exactly these, so that
# the three-strike evaluation and the shipped checkpoints' results stay as they were.
BEFORE_COUNTS = {
    10000: ("hit the drum three times", 873812724, (0.480389, 0.057264)),
    10001: ("knock on the drum three times", 61086792, (0.496382, -0.044979)),
    10002: ("beat the drum exactly three times", 723451720, (0.537565, 0.077408)),
    10003: ("give the drum three hits", 760094363, (0.527623, -0.037629)),
    10004: ("strike the drum three times and stop", 780275200, (0.496392, -0.052228)),
}
EXPERT_BEFORE_COUNTS = {0: (61, 56.19289781106409), 1: (62, 55.78795802417299)}


def test_the_default_three_strike_episodes_are_the_ones_from_before_counts(drum):
    for seed, (instruction, episode_seed, xy) in BEFORE_COUNTS.items():
        drum.reset(seed=seed)
        u = drum.unwrapped
        assert (u.instruction, u.episode_seed) == (instruction, episode_seed)
        np.testing.assert_allclose(u.drum_pos[:2], xy, atol=1e-6)
    for seed, (length, action_sum) in EXPERT_BEFORE_COUNTS.items():
        info, actions, _ = run_expert(drum, seed)
        assert info["success"] and info["hits"] == 3
        assert len(actions) == length
        assert np.abs(actions).sum() == pytest.approx(action_sum, rel=1e-9)


# ---- the expert, and the env's verdict -----------------------------------------------------


@pytest.mark.parametrize("count", COUNTS)
@pytest.mark.parametrize("seed", [0, 1])
def test_the_expert_strikes_exactly_the_count_it_is_told_and_rests(drum, count, seed):
    info, actions, hits = run_expert(drum, seed, count)
    assert info["success"] and info["failure"] == ""
    assert info["hits"] == count == info["target_hits"]
    assert len(actions) < scenes.task_config("drum").max_episode_steps
    # success only after the stick has been off the head for 2.5 s (25 control steps)
    last_hit_step = int(np.argmax(hits == count))
    assert len(actions) - 1 - last_hit_step >= 25
    # the hover pose before the first strike is the pose after the last one: only the
    # history tells "about to start" from "done" (the approach comes from above the hover)
    hover = actions[-1]
    first_stroke = int(np.argmax(actions[:, 2] < hover[2] - 0.01))
    assert first_stroke > 0 and hits[first_stroke - 1] == 0
    np.testing.assert_array_equal(actions[first_stroke - 1], hover)


@pytest.mark.parametrize("count", COUNTS)
def test_one_hit_more_than_asked_fails_and_one_fewer_never_succeeds(drum, count):
    seed = 3
    # The expert told count + 1 strikes strikes the same scene (the count does not change
    # it), so its actions replayed in an env asked for `count` make one hit too many.
    if count < COUNTS[-1]:
        _, more, more_hits = run_expert(drum, seed, count + 1)
        assert more_hits[-1] == count + 1
        info = replay(drum, seed, count, more)
        assert not info["success"] and info["hits"] == count + 1
        assert info["failure"].endswith(" hit") and info["failure"] != ""
        if count == 3:
            assert info["failure"] == "fourth hit"  # as before counts existed
    if count > COUNTS[0]:
        _, fewer, _ = run_expert(drum, seed, count - 1)
        info = replay(drum, seed, count, fewer, hold_to_the_end=True)
        assert not info["success"] and info["hits"] == count - 1
        assert info["failure"] == "time limit"


# ---- datasets with the counts mixed --------------------------------------------------------


def test_a_collection_with_counts_takes_them_in_turn_and_records_them(tmp_path):
    out = tmp_path / "drum.zarr"
    result = collect(
        "drum", 5, out, image_size=16, progress=False, counts=(1, 2, 3, 4, 5), seed=100
    )
    assert result.episodes == 5
    group = zarr.open_group(str(out), mode="r")
    recorded = group["meta/target_hits"][:].tolist()
    assert recorded == [1, 2, 3, 4, 5] and list(group.attrs["counts"]) == [1, 2, 3, 4, 5]
    for count, text in zip(recorded, group["meta/instruction"][:], strict=True):
        assert str(text) in TRAINING_INSTRUCTIONS[count]
    # each episode struck its count: hits are where the stick's command dips to the head
    ends = group["meta/episode_ends"][:]
    starts = np.concatenate([[0], ends[:-1]])
    z = group["data/action"][:, 2]
    head = group["data/target_pos"][:, 2]
    for count, s, e in zip(recorded, starts, ends, strict=True):
        onto_head = z[s:e] < head[s:e] + 0.014  # the commanded tip below the head's top
        strikes = int(np.sum(onto_head[1:] & ~onto_head[:-1]))
        assert strikes == count
    # resuming with other counts is refused; with the same ones it carries on in turn
    with pytest.raises(DatasetError, match="--counts 1,2,3,4,5"):
        collect("drum", 6, out, image_size=16, progress=False, counts=(1, 2), seed=100)
    collect("drum", 6, out, image_size=16, progress=False, counts=(1, 2, 3, 4, 5), seed=100)
    assert zarr.open_group(str(out), mode="r")["meta/target_hits"][:].tolist()[-1] == 1


def test_a_default_drum_collection_is_three_strikes_and_old_ones_gain_the_count(tmp_path):
    out = tmp_path / "drum.zarr"
    collect("drum", 1, out, image_size=16, progress=False)
    group = zarr.open_group(str(out), mode="r+")
    assert group["meta/target_hits"][:].tolist() == [3]
    assert str(group["meta/instruction"][0]) in TRAINING_INSTRUCTIONS[3]
    # a dataset from before counts existed: no meta/target_hits, no attrs counts
    del group["meta/target_hits"]
    del group.attrs["counts"]
    collect("drum", 2, out, image_size=16, progress=False)
    assert zarr.open_group(str(out), mode="r")["meta/target_hits"][:].tolist() == [3, 3]


def test_counts_are_refused_for_the_duck_and_outside_one_to_five(tmp_path):
    with pytest.raises(DatasetError, match="applies to the drum"):
        collect("duck", 1, tmp_path / "d.zarr", image_size=16, progress=False, counts=(2,))
    with pytest.raises(DatasetError, match="from 1 to 5"):
        collect("drum", 1, tmp_path / "e.zarr", image_size=16, progress=False, counts=(2, 7))
    assert not (tmp_path / "e.zarr").exists()  # refused before touching the disk


# ---- the command line ----------------------------------------------------------------------


def cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "app.cli", *args], capture_output=True, text=True, timeout=600
    )


@pytest.mark.parametrize(
    "args,message",
    [
        (("eval", "--task", "drum", "--count", "7"), "integer from 1 to 5, got 7"),
        (
            ("eval", "--task", "drum", "--count", "2", "--instruction", "strike it 4 times"),
            "(4 strikes) disagree",
        ),
        (("eval", "--task", "drum", "--instruction", "play the drum"), "No number of strikes"),
        (("eval", "--task", "duck", "--count", "2"), "applies to the drum"),
        (("eval", "--task", "duck", "--held-out"), "applies to the drum"),
        (("collect", "--task", "drum", "--counts", "1,9"), "from 1 to 5"),
        (("collect", "--task", "duck", "--counts", "2"), "applies to the drum"),
    ],
)
def test_the_command_line_refuses_bad_counts_in_one_line(args, message, tmp_path):
    if args[0] == "eval":
        args = (*args, "--method", "diff_control")
    else:
        args = (*args, "--out", str(tmp_path / "out.zarr"))
    proc = cli(*args)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "out.zarr").exists()


# ---- the instruction gate ------------------------------------------------------------------


@pytest.fixture(scope="module")
def gate():
    from app.instructions import check_instruction
    from app.web.tasks import TASKS
    from policy.language import get_text_encoder

    view, encoder = TASKS["drum"], get_text_encoder()
    trained = scenes.task_config("drum").instructions

    def check(text, counts=view.counts):
        return check_instruction(
            text, trained, encoder, counts=counts, read_count=view.read_count,
            contrary=view.contrary,
        )  # fmt: skip

    return check


@pytest.mark.parametrize("count", COUNTS)
def test_the_gate_lets_every_trained_and_held_out_count_through(gate, count):
    for text in (TRAINING_INSTRUCTIONS[count][0], *HELD_OUT_INSTRUCTIONS[count]):
        verdict = gate(text)
        assert verdict.ok, (text, verdict.message)
        assert parse_hit_count(text) == count


@pytest.mark.parametrize(
    "text,says",
    [
        ("hit the drum nineteen times", "cannot honour 19"),
        ("hit the drum six times", "cannot honour 6"),
        ("play the drum", "No number of strikes"),
        ("hit the drum a few times", "Say how many"),
        ("hit it once and then twice", "more than one count"),
        ("scoop the duck out of the water", "does not sound like this task"),
        ("what is the weather like", "does not sound like this task"),
    ],
)
def test_the_gate_refuses_counts_it_cannot_read_and_other_tasks(gate, text, says):
    verdict = gate(text)
    assert not verdict.ok and says in verdict.message, verdict.message
    assert "Try \u201chit the drum three times\u201d" in verdict.message


def test_a_gate_for_policies_trained_on_three_refuses_two(gate):
    verdict = gate("hit the drum twice", counts=(3,))
    assert not verdict.ok and "trained on exactly 3" in verdict.message


def test_the_demo_explains_a_failure_against_the_count_asked():
    from app.web.tasks import failure_reason

    assert failure_reason("drum", {"hits": 3, "target_hits": 2}, False) == (
        "3 hits: one more than the 2 asked for"
    )
    assert failure_reason("drum", {"hits": 4, "target_hits": 5}, True) == (
        "time is up at 4 of 5 hits"
    )


# ---- the counting table -------------------------------------------------------------------


def _metrics(hits, successes, n=None):
    return {
        "success_rate": successes / len(hits),
        "trials": len(hits),
        "final_progress": [{"hits": h} for h in hits],
    }


def test_count_outcomes_say_what_happened_in_each_trial():
    from app.counting import outcomes

    # 2 asked: two rested, one at 2 that never rested, one extra hit, one stopped at 1, one at 0
    o = outcomes(_metrics([2, 2, 2, 3, 1, 0], successes=2), 2)
    assert o == {"success": 2, "not_rested": 1, "extra_hit": 1, "stopped_early": 2,
                 "no_hit": 1, "trials": 6}  # fmt: skip


def test_the_count_summary_reads_table_iis_drum_column_for_three_and_averages_five():
    from app.counting import render_table, summary

    row = {"drum": _metrics([3, 3, 4, 2], 2)}
    for n in (1, 2, 4, 5):
        row[f"drum_count{n}"] = _metrics([n] * 4, 4)
    for n in COUNTS:
        row[f"drum_held_out{n}"] = _metrics([n, n, n + 1, 0], 2)
    rows = {"diff_control": row, "image_bc": {"drum": _metrics([0] * 4, 0)}}
    s = summary(rows)
    assert set(s) == {"diff_control"}  # Table II's column alone is no counting experiment
    assert s["diff_control"]["trained"][3] == 0.5
    assert s["diff_control"]["mean_trained"] == pytest.approx((4 * 1.0 + 0.5) / 5)
    assert s["diff_control"]["mean_held_out"] == pytest.approx(0.5)
    results = {"results": rows, "settings": {"methods": ["image_bc", "diff_control"],
                                             "count_trials": 4, "held_out_trials": 4}}  # fmt: skip
    table = render_table(results, {"diff_control": "Diff-Control", "image_bc": "Image-BC"})
    assert "Image-BC" not in table and "| Diff-Control | 100% | 100% | 50% |" in table
    # the N = 3 outcomes of Table II's column: 3, 3 (rested), 4, 2 hits
    assert "| 2 ok, 1 extra, 1 early |" in table.split("held-out phrasings (ok")[0]
