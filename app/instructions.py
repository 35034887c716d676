"""Checking a typed instruction before it drives the robot.

The text is embedded with the same frozen sentence encoder the policies were trained with
and compared with the task's trained paraphrases. Refused, with a message that names an
instruction that works:

- empty or too long text;
- text not close enough in meaning to any trained instruction;
- a negation ("do not hit the drum", "never scoop the duck"): a sentence embedding puts it
  next to the sentence it negates, and the policy would do exactly what was forbidden;
- text closer to a goal the task contradicts than to any trained instruction ("drown the
  duck" scores 0.83 against "scoop the duck out of the water");
- a count the task's policies cannot honour, or none where the task needs one ("hit the drum
  nineteen times", "play the drum": the drum's policies were trained on one to five strikes,
  and the count in the text is the count they strike).
"""

from __future__ import annotations

import re
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

#: Cosine similarity below which an instruction is taken as unrelated to the task. Measured
#: with all-MiniLM-L6-v2: paraphrases of the task score 0.65-1.0, the other task's
#: instructions 0.3-0.4, small talk under 0.3.
SIMILARITY_THRESHOLD = 0.5
#: Longer text is refused rather than silently truncated by the encoder (256 word pieces).
MAX_CHARS = 200
#: A text is taken for a contrary goal only if it is this much nearer to it than to every
#: trained instruction ("save the duck" is about as near "drown the duck" as to the task).
CONTRARY_MARGIN = 0.05
#: ... or if it is nearer to it than to the task and this close to it in absolute terms.
CONTRARY_CLOSE = 0.85

_NEGATION = re.compile(
    r"\b(not|don'?t|doesn'?t|never|avoid|without|refrain|nothing|none|neither|nor)\b|n't\b",
    re.IGNORECASE,
)
_NUMBER_WORDS = {
    "once": 1,
    "twice": 2,
    "thrice": 3,
    "one": 1,
    "two": 2,
    "three": 3,
    "four": 4,
    "five": 5,
    "six": 6,
    "seven": 7,
    "eight": 8,
    "nine": 9,
    "ten": 10,
    "eleven": 11,
    "twelve": 12,
    "thirteen": 13,
    "fourteen": 14,
    "fifteen": 15,
    "sixteen": 16,
    "seventeen": 17,
    "eighteen": 18,
    "nineteen": 19,
    "twenty": 20,
    "thirty": 30,
    "forty": 40,
    "fifty": 50,
    "hundred": 100,
    "dozen": 12,
    "single": 1,
    "double": 2,
    "triple": 3,
}
_COUNT = re.compile(r"\b(\d+|" + "|".join(_NUMBER_WORDS) + r")\b", re.IGNORECASE)
_VAGUE_COUNT = re.compile(
    r"\b(several|many|multiple|a few|a couple|some times|repeatedly|forever|endlessly|"
    r"again and again|nonstop|non-stop|continuously)\b",
    re.IGNORECASE,
)


@dataclass(frozen=True)
class InstructionCheck:
    """The verdict on one instruction.

    Attributes:
        ok: whether the instruction may drive the robot.
        message: one sentence for the panel.
        nearest: the closest trained instruction (None if none was computed).
        similarity: its cosine similarity in [-1, 1].
        embedding: (L,) float32 unit vector fed to the policy; None unless ok.
    """

    ok: bool
    message: str
    nearest: str | None = None
    similarity: float | None = None
    embedding: np.ndarray | None = None


def counts_in(text: str) -> list[int]:
    """The numbers a text asks for ("nineteen", "19", "twice" -> 19, 19, 2)."""
    out = []
    for match in _COUNT.finditer(text):
        word = match.group(1).lower()
        out.append(int(word) if word.isdigit() else _NUMBER_WORDS[word])
    return out


def _understood(counts: tuple[int, ...]) -> str:
    if len(counts) == 1:
        return f"exactly {counts[0]}"
    return ", ".join(str(n) for n in counts[:-1]) + f" or {counts[-1]}"


def _count_refusal(text: str, counts: tuple[int, ...], read_count) -> str | None:
    """Why the count in `text` cannot drive the policy, or None if it names one of `counts`."""
    understood = f"the policy was trained on {_understood(counts)}"
    if _VAGUE_COUNT.search(text):
        return f"Say how many: {understood}; it cannot honour that count."
    named = sorted(set(counts_in(text)))
    outside = [n for n in named if n not in counts]
    if outside:
        return f"The count is out of reach: {understood}; it cannot honour {outside[0]}."
    if read_count is not None:
        try:
            said = read_count(text)
        except ValueError as exc:
            return str(exc)
    elif len(named) == 1:
        said = named[0]
    else:
        return f"Say one count: {understood}."
    if said not in counts:
        return f"The count is out of reach: {understood}; it cannot honour {said}."
    return None


def check_instruction(
    text: str,
    trained: Sequence[str],
    encoder,
    threshold: float = SIMILARITY_THRESHOLD,
    max_chars: int = MAX_CHARS,
    counts: Sequence[int] | None = None,
    read_count: Callable[[str], int] | None = None,
    contrary: Sequence[str] = (),
) -> InstructionCheck:
    """Embed `text` and compare it with the task's trained instructions.

    Args:
        text: what the person typed.
        trained: the task's instruction paraphrases; the first is named as one that works.
        encoder: has `encode(list[str]) -> (N, L)` unit-norm rows.
        counts: the counts the task's policies honour (the drum's strikes); the text must
            name exactly one of them. None: counts not checked.
        read_count: the task's own reading of the count (`scenes.drum_instructions.
            parse_hit_count`), which raises `ValueError` with a sentence; by default the
            numbers `counts_in` finds.
        contrary: goals the task contradicts ("drown the duck"); text nearer one of them
            than to every trained instruction is refused.
    """
    example = f"\u201c{trained[0]}\u201d" if trained else "one of the task's instructions"
    try_this = f" Try {example}."
    text = (text or "").strip()
    if not text:
        return InstructionCheck(False, "Type an instruction first (the text is empty)." + try_this)
    if len(text) > max_chars:
        return InstructionCheck(
            False,
            f"The instruction is too long ({len(text)} characters; at most {max_chars})."
            + try_this,
        )
    if _NEGATION.search(text):
        return InstructionCheck(
            False,
            "The policy cannot follow a negation (it would do what the sentence forbids); "
            "say what it should do." + try_this,
        )
    vectors = encoder.encode([text, *trained, *contrary])
    query = vectors[0]
    similarities = vectors[1 : 1 + len(trained)] @ query
    best = int(np.argmax(similarities))
    nearest, similarity = trained[best], float(similarities[best])
    if similarity < threshold:
        return InstructionCheck(
            False,
            f"That does not sound like this task (similarity {similarity:.2f} < {threshold:.2f} "
            f"to the nearest trained instruction); the robot was not started." + try_this,
            nearest,
            similarity,
        )
    if contrary:
        against = vectors[1 + len(trained) :] @ query
        worst = int(np.argmax(against))
        near = float(against[worst])
        if near > similarity and (near >= CONTRARY_CLOSE or near > similarity + CONTRARY_MARGIN):
            return InstructionCheck(
                False,
                f"That sounds like \u201c{contrary[worst]}\u201d (similarity "
                f"{float(against[worst]):.2f}, against {similarity:.2f} for the nearest trained "
                "instruction): not what the policy was trained to do; the robot was not "
                "started." + try_this,
                nearest,
                similarity,
            )
    if counts is not None:  # about the task: now the count it names must be one trained
        refusal = _count_refusal(text, tuple(counts), read_count)
        if refusal is not None:
            return InstructionCheck(False, refusal + try_this, nearest, similarity)
    return InstructionCheck(
        True,
        f"Nearest trained instruction: \u201c{nearest}\u201d (similarity {similarity:.2f}).",
        nearest,
        similarity,
        np.asarray(query, dtype=np.float32),
    )


_GROUNDINGS: dict[tuple[str, int], tuple[object, object]] = {}
_GROUNDINGS_LOCK = threading.Lock()


def grounding(task: str, encoder=None):
    """The task's `policy.language.InstructionGrounding`: what a typed or held-out
    instruction is read as before a policy sees it.

    The drum's reader is fitted on the twenty training phrasings of each count
    (`TRAINING_INSTRUCTIONS`, recorded with the demonstrations, and
    `EXTRA_TRAINING_INSTRUCTIONS`, which `--resample-phrasings` draws from; never the held-out
    ones) and hands the policy the recorded phrasing of the count it reads, nearest to the
    text. The duck has one meaning: the nearest of its recorded instructions. One per task
    and encoder, fitted on first use (a fraction of a second).
    """
    from policy.language import InstructionGrounding, get_text_encoder
    from scenes import task_config

    encoder = get_text_encoder() if encoder is None else encoder
    key = (task, id(encoder))
    with _GROUNDINGS_LOCK:
        found = _GROUNDINGS.get(key)
        if found is not None and found[0] is encoder:
            return found[1]
        if task == "drum":
            from scenes.drum_instructions import (
                EXTRA_TRAINING_INSTRUCTIONS,
                TRAINING_INSTRUCTIONS,
            )

            phrasings = {
                n: TRAINING_INSTRUCTIONS[n] + EXTRA_TRAINING_INSTRUCTIONS[n]
                for n in TRAINING_INSTRUCTIONS
            }
            made = InstructionGrounding(phrasings, TRAINING_INSTRUCTIONS, encoder)
        else:
            made = InstructionGrounding({task: task_config(task).instructions}, encoder=encoder)
        _GROUNDINGS[key] = (encoder, made)  # the encoder is kept, so its id is not reused
        return made
