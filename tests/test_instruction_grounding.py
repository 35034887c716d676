"""Grounding: an instruction is read as the training instruction it means before a policy
sees it (policy.language.InstructionGrounding, app.instructions.grounding)."""

from __future__ import annotations

import numpy as np
import pytest

import scenes
from app.catalogue import EvalRequest, task
from app.episode import Episode, Plan, run_episodes
from app.instructions import grounding
from policy.errors import PolicyError
from policy.language import InstructionGrounding, fit_linear_reader, get_text_encoder
from scenes.drum_instructions import COUNTS, HELD_OUT_INSTRUCTIONS, TRAINING_INSTRUCTIONS


class TableEncoder:
    """Texts -> fixed unit vectors (a stand-in for the sentence encoder)."""

    def __init__(self, table: dict[str, np.ndarray]) -> None:
        self.table = {k: np.asarray(v, float) / np.linalg.norm(v) for k, v in table.items()}
        self.calls: list[list[str]] = []

    def encode(self, texts):
        self.calls.append(list(texts))
        return np.stack([self.table[t] for t in texts]).astype(np.float32)


def test_every_held_out_drum_phrasing_is_read_as_a_recorded_phrasing_of_its_count():
    ground = grounding("drum")
    for count in COUNTS:
        for text in HELD_OUT_INSTRUCTIONS[count]:
            reading = ground.read(text)
            assert reading.label == count, (text, reading)
            assert reading.instruction in TRAINING_INSTRUCTIONS[count], reading
            assert reading.changed and 0.0 < reading.similarity < 1.0
        for text in TRAINING_INSTRUCTIONS[count]:  # what the policy was trained on: itself
            reading = ground.read(text)
            assert (reading.instruction, reading.label, reading.changed) == (text, count, False)


def test_the_policy_is_handed_a_target_of_the_meaning_read_nearest_the_text():
    table = {
        "a1": [1.0, 0.0, 1.0],
        "a2": [1.0, 0.0, -1.0],
        "b1": [-1.0, 0.0, 1.0],
        "b2": [-1.0, 0.0, -1.0],
        "new a": [0.8, 0.0, -0.9],
        "a up": [1.0, 0.3, 1.0],
        "a down": [1.0, 0.3, -1.0],
        "b target": [-1.0, 0.2, 0.0],
    }
    enc = TableEncoder(table)
    ground = InstructionGrounding(
        {"a": ("a1", "a2"), "b": ("b1", "b2")}, {"a": ("a up", "a down"), "b": ("b target",)}, enc
    )
    reading = ground.read("new a")
    assert (reading.label, reading.instruction) == ("a", "a down")
    assert reading.similarity == pytest.approx(float(enc.table["new a"] @ enc.table["a down"]))
    assert ground.read("b target").instruction == "b target"  # a target reads as itself
    assert ground.read("a1").instruction == "a up"  # fitted on, but not handed to the policy
    assert ground.labels == ("a", "b")


def test_one_meaning_hands_over_the_nearest_instruction_without_a_reader():
    enc = TableEncoder({"x": [1.0, 0.1], "y": [0.0, 1.0], "new": [0.9, 0.3]})
    ground = InstructionGrounding({"duck": ("x", "y")}, encoder=enc)
    assert ground.read("new").instruction == "x" and ground.read("new").label == "duck"
    assert all(len(call) <= 2 for call in enc.calls)  # no reader was fitted on the targets


@pytest.mark.parametrize(
    "phrasings,targets,says",
    [
        ({}, None, "at least one phrasing"),
        ({"a": ()}, None, "at least one phrasing"),
        ({"a": ("x",), "b": ("y",)}, {"a": ("x",)}, "should be the same"),
        ({"a": ("x",)}, {"a": ()}, "should be the same"),
    ],
)
def test_a_grounding_it_cannot_build_is_refused_in_one_line(phrasings, targets, says):
    with pytest.raises(PolicyError, match=says):
        InstructionGrounding(phrasings, targets, TableEncoder({"x": [1, 0], "y": [0, 1]}))


def test_an_empty_instruction_is_refused_and_the_reader_needs_two_labels():
    ground = InstructionGrounding({"a": ("x",)}, encoder=TableEncoder({"x": [1.0, 0.0]}))
    with pytest.raises(ValueError, match="should not be empty"):
        ground.read("   ")
    with pytest.raises(PolicyError, match="two labels or more"):
        fit_linear_reader(np.eye(2), ["a", "a"])
    with pytest.raises(PolicyError, match="N labels"):
        fit_linear_reader(np.eye(3), ["a", "b"])


class LanguageDriver:
    """Records the embedding an episode hands a policy."""

    name = "language"
    reads_image = False
    reads_language = True

    def __init__(self) -> None:
        self.langs: list[np.ndarray] = []

    def reset(self, env, seed):
        pass

    def plan(self, env_obs, info, lang, step):
        self.langs.append(np.asarray(lang))
        w = np.tile(np.asarray(env_obs["ee_pose"]), (2, 1))  # hold the pose
        return Plan(actions=w[:1], window=w, samples=w[None], step=step)


@pytest.fixture
def drum_env():
    env = scenes.make("drum", camera=False)
    yield env
    env.close()


def test_an_episode_hands_the_policy_the_grounded_instruction_and_says_so(drum_env):
    encoder = get_text_encoder()
    text = HELD_OUT_INSTRUCTIONS[2][0]
    want = grounding("drum").read(text).instruction
    for ground, given in ((True, want), (False, text)):
        driver = LanguageDriver()
        episode = Episode(drum_env, driver, seed=0, instruction=text, ground=ground)
        np.testing.assert_array_equal(episode.lang, encoder.encode([given])[0])
        assert episode.instruction == text  # the env still reads the count from the text
        assert drum_env.unwrapped.target_hits == 2
        episode.step()
        np.testing.assert_array_equal(driver.langs[0], encoder.encode([given])[0])
    (grounded,) = run_episodes(lambda: scenes.make("drum", camera=False), driver, [0],
                               instruction=text, ground=True)  # fmt: skip
    (plain,) = run_episodes(lambda: scenes.make("drum", camera=False), driver, [0],
                            instruction=text, ground=False)  # fmt: skip
    assert (grounded.read_as, plain.read_as) == (want, None)
    trained = Episode(drum_env, LanguageDriver(), 0, instruction=TRAINING_INSTRUCTIONS[4][1])
    assert trained.reading is not None and not trained.reading.changed


def test_no_grounding_is_refused_where_nothing_reads_text():
    info = task("cosine")
    with pytest.raises(ValueError, match="--no-grounding applies to duck and drum"):
        info.check_request(info, EvalRequest(ground=False))
    task("drum").check_request(task("drum"), EvalRequest(ground=False))  # drum: allowed
