"""Checking a typed instruction before it drives the robot.

The text is embedded with the same frozen sentence encoder the policies were trained with
and compared with the task's trained paraphrases. Text that is empty, too long, or not close
enough in meaning to any of them is refused with a message saying why.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: Cosine similarity below which an instruction is taken as unrelated to the task. Measured
#: with all-MiniLM-L6-v2: paraphrases of the task score 0.65-1.0, the other task's
#: instructions 0.3-0.4, small talk under 0.3.
SIMILARITY_THRESHOLD = 0.5
#: Longer text is refused rather than silently truncated by the encoder (256 word pieces).
MAX_CHARS = 200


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


def check_instruction(
    text: str,
    trained: Sequence[str],
    encoder,
    threshold: float = SIMILARITY_THRESHOLD,
    max_chars: int = MAX_CHARS,
) -> InstructionCheck:
    """Embed `text` and compare it with the task's trained instructions.

    Args:
        text: what the person typed.
        trained: the task's instruction paraphrases.
        encoder: has `encode(list[str]) -> (N, L)` unit-norm rows.
    """
    text = (text or "").strip()
    if not text:
        return InstructionCheck(False, "Type an instruction first (the text is empty).")
    if len(text) > max_chars:
        return InstructionCheck(
            False, f"The instruction is too long ({len(text)} characters; at most {max_chars})."
        )
    vectors = encoder.encode([text, *trained])
    query, candidates = vectors[0], vectors[1:]
    similarities = candidates @ query
    best = int(np.argmax(similarities))
    nearest, similarity = trained[best], float(similarities[best])
    if similarity < threshold:
        return InstructionCheck(
            False,
            f"That does not sound like this task (similarity {similarity:.2f} < {threshold:.2f} "
            f"to the nearest trained instruction); the robot was not started.",
            nearest,
            similarity,
        )
    return InstructionCheck(
        True,
        f"Nearest trained instruction: \u201c{nearest}\u201d (similarity {similarity:.2f}).",
        nearest,
        similarity,
        np.asarray(query, dtype=np.float32),
    )
