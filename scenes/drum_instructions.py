"""The drum's instructions, and the number of strikes an instruction asks for.

The number in the instruction is the number of strikes: "hit the drum twice" asks for two,
"strike it 4 times" for four. `TRAINING_INSTRUCTIONS[n]` are the paraphrases the
demonstrations of n strikes are recorded with (one drawn per episode);
`HELD_OUT_INSTRUCTIONS[n]` are phrasings no demonstration uses, to test that a policy reads
the count rather than remembering sentences. The ten three-strike paraphrases are the ones
the drum had before counts existed, in the same order, so a seeded three-strike episode draws
the same instruction as before.

`parse_hit_count(text)` reads the count: number words ("one" .. "five", and any other number
word, so that "seven" is refused rather than ignored), digits ("4"), and "once", "twice",
"thrice". Text without a count, with a count outside one to five, or with two different
counts raises `CountError`, whose message says which counts are understood.
"""

from __future__ import annotations

import numbers
import re

from scenes.errors import SceneError

#: The strike counts an instruction may ask for.
COUNTS = (1, 2, 3, 4, 5)
#: The count when none is given: the paper's Table II three-strike task.
DEFAULT_COUNT = 3

TRAINING_INSTRUCTIONS: dict[int, tuple[str, ...]] = {
    1: (
        "hit the drum once",
        "strike the drum one time and stop",
        "beat the drum exactly once",
        "play one beat on the drum",
        "tap the drum head once, then rest",
        "give the drum one beat",
        "drum 1 time and then hold still",
        "hit the drum with the stick 1 time",
        "knock on the drum once",
        "play the drum: one strike, no more",
    ),
    2: (
        "hit the drum twice",
        "strike the drum two times and stop",
        "beat the drum exactly twice",
        "play two beats on the drum",
        "tap the drum head twice, then rest",
        "give the drum two hits",
        "drum 2 times and then hold still",
        "hit the drum with the stick 2 times",
        "knock on the drum two times",
        "play the drum: two strikes, no more",
    ),
    # Unchanged from before counts existed (same texts, same order): see the module docstring.
    3: (
        "hit the drum three times",
        "strike the drum three times and stop",
        "beat the drum exactly three times",
        "play three beats on the drum",
        "tap the drum head three times, then rest",
        "give the drum three hits",
        "drum three times and then hold still",
        "hit the drum with the stick three times",
        "knock on the drum three times",
        "play the drum: three strikes, no more",
    ),
    4: (
        "hit the drum four times",
        "strike it 4 times",
        "beat the drum exactly four times",
        "play four beats on the drum",
        "tap the drum head 4 times, then rest",
        "give the drum four hits",
        "drum four times and then hold still",
        "hit the drum with the stick 4 times",
        "knock on the drum four times",
        "play the drum: four strikes, no more",
    ),
    5: (
        "hit the drum five times",
        "strike the drum 5 times and stop",
        "beat the drum exactly five times",
        "play five beats on the drum",
        "tap the drum head 5 times, then rest",
        "give the drum five hits",
        "hit the drum for 5 times",  # the authors' drum prompt
        "hit the drum with the stick 5 times",
        "knock on the drum five times",
        "play the drum: five strikes, no more",
    ),
}

# More training phrasings, never recorded with a demonstration: a training run that resamples
# instructions (`app.presets.Preset.resample_phrasings`) draws each window's instruction from
# its count's `TRAINING_INSTRUCTIONS` and these. They vary the sentence's shape the way people
# do (the count first, the verb last, a request, no verb at all) so that the policy learns the
# count rather than ten sentences; none of them is a held-out phrasing or its shape
# (tests/test_drum_count.py).
EXTRA_TRAINING_INSTRUCTIONS: dict[int, tuple[str, ...]] = {
    1: (
        "please hit the drum one time",
        "one beat on the drum and then wait",
        "drum it once",
        "I want 1 strike on the drum",
        "make the drum sound once",
        "tap it once and stop there",
        "1 tap of the stick on the drum",
        "strike one beat, then pause",
        "the drum needs one hit",
        "hit 1 time and then rest the stick",
    ),
    2: (
        "please hit the drum two times",
        "two beats on the drum and then wait",
        "drum it twice",
        "I want 2 strikes on the drum",
        "make the drum sound twice",
        "tap it two times and stop there",
        "2 taps of the stick on the drum",
        "strike two beats, then pause",
        "the drum needs two hits",
        "hit 2 times and then rest the stick",
    ),
    3: (
        "please hit the drum three times",
        "three beats on the drum and then wait",
        "drum it thrice",
        "I want 3 strikes on the drum",
        "make the drum sound three times",
        "tap it 3 times and stop there",
        "3 taps of the stick on the drum",
        "strike three beats, then pause",
        "the drum needs three hits",
        "hit 3 times and then rest the stick",
    ),
    4: (
        "please hit the drum four times",
        "four beats on the drum and then wait",
        "drum it 4 times",
        "I want four strikes on the drum",
        "make the drum sound four times",
        "tap it 4 times and stop there",
        "4 taps of the stick on the drum",
        "strike four beats, then pause",
        "the drum needs 4 hits",
        "hit four times and then rest the stick",
    ),
    5: (
        "please hit the drum five times",
        "five beats on the drum and then wait",
        "drum it 5 times",
        "I want five strikes on the drum",
        "make the drum sound five times",
        "tap it 5 times and stop there",
        "5 taps of the stick on the drum",
        "strike five beats, then pause",
        "the drum needs 5 hits",
        "hit five times and then rest the stick",
    ),
}

# Never used to record a demonstration: other verbs and sentence shapes, words and digits.
HELD_OUT_INSTRUCTIONS: dict[int, tuple[str, ...]] = {
    1: (
        "bang the drum 1 time",
        "one hit on the drum, then stop",
        "whack the drum once and keep still",
        "use the stick to hit the drum one time",
        "once on the drum, then rest",
    ),
    2: (
        "bang the drum 2 times",
        "two hits on the drum, then stop",
        "whack the drum twice and keep still",
        "use the stick to hit the drum two times",
        "twice on the drum, then rest",
    ),
    3: (
        "bang the drum 3 times",
        "three hits on the drum, then stop",
        "whack the drum thrice and keep still",
        "use the stick to hit the drum 3 times",
        "three times on the drum, then rest",
    ),
    4: (
        "bang the drum 4 times",
        "four hits on the drum, then stop",
        "whack the drum four times and keep still",
        "use the stick to hit the drum four times",
        "4 times on the drum, then rest",
    ),
    5: (
        "bang the drum 5 times",
        "five hits on the drum, then stop",
        "whack the drum five times and keep still",
        "use the stick to hit the drum five times",
        "5 times on the drum, then rest",
    ),
}

_NUMBER_WORDS = {
    word: value
    for value, word in enumerate(
        (
            "zero one two three four five six seven eight nine ten eleven twelve thirteen "
            "fourteen fifteen sixteen seventeen eighteen nineteen twenty"
        ).split()
    )
}
_NUMBER_WORDS.update({"once": 1, "twice": 2, "thrice": 3})
_TOKEN = re.compile(r"\d+(?:[.,]\d+)?|[a-z]+")

#: What the refusals say is understood.
UNDERSTOOD = (
    "one to five strikes, as a word, a digit or once/twice/thrice "
    '(e.g. "hit the drum twice", "strike it 4 times")'
)


class CountError(SceneError, ValueError):
    """An instruction whose number of strikes cannot be read or is not one to five."""


def parse_hit_count(text: str) -> int:
    """The number of strikes `text` asks for, 1..5.

    Reads number words, digits and "once"/"twice"/"thrice" anywhere in the text (case does
    not matter). Raises `CountError` (a `ValueError`) with a one-line message naming the
    counts understood if the text names no count, a count outside one to five, a fraction,
    or two different counts.
    """
    if not isinstance(text, str):
        raise CountError(f"The instruction should be text, got {type(text).__name__}.")
    found: list[tuple[str, int]] = []
    for token in _TOKEN.findall(text.lower()):
        if token[0].isdigit():
            if not token.isdigit():
                raise CountError(
                    f"{token!r} is not a whole number of strikes: the drum understands "
                    f"{UNDERSTOOD}."
                )
            found.append((token, int(token)))
        elif token in _NUMBER_WORDS:
            found.append((token, _NUMBER_WORDS[token]))
    values = sorted({v for _, v in found})
    if not values:
        raise CountError(f"No number of strikes in {text!r}: the drum understands {UNDERSTOOD}.")
    if len(values) > 1:
        words = " and ".join(repr(w) for w in dict.fromkeys(w for w, _ in found))
        raise CountError(
            f"{text!r} names more than one count ({words}): the drum understands "
            f"{UNDERSTOOD}, one count per instruction."
        )
    count = values[0]
    if count not in COUNTS:
        raise CountError(f"{text!r} asks for {count} strikes: the drum understands {UNDERSTOOD}.")
    return count


def check_count(count: object) -> int:
    """`count` as an int if it is one of `COUNTS`; `CountError` otherwise."""
    if isinstance(count, bool) or not isinstance(count, numbers.Integral) or count not in COUNTS:
        raise CountError(
            f"The number of strikes must be an integer from {COUNTS[0]} to {COUNTS[-1]}, "
            f"got {count!r}."
        )
    return int(count)


def training_instructions() -> tuple[str, ...]:
    """Every count's training paraphrases, count by count (1 .. 5)."""
    return tuple(text for n in COUNTS for text in TRAINING_INSTRUCTIONS[n])


def paraphrases(instruction: str) -> tuple[str, ...]:
    """The training phrasings that ask for the same count as `instruction`: its count's
    `TRAINING_INSTRUCTIONS` and `EXTRA_TRAINING_INSTRUCTIONS`. Raises `CountError` if the
    count cannot be read."""
    n = parse_hit_count(instruction)
    return TRAINING_INSTRUCTIONS[n] + EXTRA_TRAINING_INSTRUCTIONS[n]
