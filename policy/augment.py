"""Training for a blocked camera: the blocked view swapped into training batches.

The evaluation's occluder (and the demo's "Occlude camera") is a board 8 cm in front of the
lens. It fills the whole frame, so every blocked frame is the same grey picture, and a policy
that never saw it in training reads it as a scene it does not know. Two things prepare a
policy for it, both using the dataset's own recorded blocked frames (the camera's real
pixels of the real board, never a synthetic imitation):

- `OcclusionAugment`, applied identically to every method's training batches: each window's
  frame is swapped, with probability `prob`, for a recorded blocked frame and flagged
  `occluded`. The demonstrations' recorded occluder intervals fix which steps are blocked;
  the swap lets every step of every demonstration be seen both ways over the epochs, so what
  a policy does blind is learned from all of the data rather than from the steps that
  happened to fall into an interval.
- `blind_rows`, used by Diff-Control's stage two (`DiffControlOptions.blind_transition_prob`):
  a further fraction of the batch gets the blocked view, so that the transition model learns
  to continue from the previous window when the image says nothing.

Batch keys (see `policy.base`): ``image`` (B, 3, H, H) float in [0, 1] and ``occluded`` (B,)
bool, True where the frame shows the board.
"""

from __future__ import annotations

import numpy as np
import torch

from policy.errors import ConfigError, DatasetError

#: recorded blocked frames kept for swapping (they are all but identical; a few suffice).
BANK_SIZE = 32


def evenly_spread(mask: np.ndarray, at_most: int) -> np.ndarray:
    """Indices of up to `at_most` of the rows where `mask` is True, evenly spread over them
    (the first and the last included): how the blocked frames are taken from a dataset."""
    rows = np.flatnonzero(np.asarray(mask).astype(bool).reshape(-1))
    if len(rows) > at_most:
        rows = rows[np.linspace(0, len(rows) - 1, at_most).round().astype(int)]
    return rows


def blocked_frames(image: np.ndarray, occluded: np.ndarray, bank_size: int = BANK_SIZE):
    """Up to `bank_size` recorded blocked frames, evenly spread over the dataset.

    Args:
        image: (N, H, H, 3) uint8 camera frames of a replay buffer.
        occluded: (N,) bool, True where the frame shows the occluder.

    Returns:
        (K, 3, H, H) float in [0, 1], K <= bank_size; K = 0 if no frame is blocked.
    """
    occluded = np.asarray(occluded).astype(bool).reshape(-1)
    if len(occluded) != len(image):
        raise DatasetError(f"`occluded` has {len(occluded)} rows but `image` has {len(image)}.")
    rows = evenly_spread(occluded, bank_size)
    frames = torch.from_numpy(np.ascontiguousarray(np.asarray(image)[rows]))
    return frames.permute(0, 3, 1, 2).float().div_(255.0)


class OcclusionAugment:
    """Swap a batch's frames for recorded blocked frames with probability `prob`.

    Args:
        frames: (K, 3, H, H) float in [0, 1], from `blocked_frames`; K >= 1.
        prob: chance that a window's frame is swapped (0 leaves batches as they are).

    Draws come from torch's global generator, which training seeds and its resume restores,
    so an interrupted run replays the same swaps.
    """

    def __init__(self, frames: torch.Tensor, prob: float) -> None:
        if not 0.0 <= prob < 1.0:
            raise ConfigError(f"The occlusion probability should be in [0, 1). Got prob={prob}.")
        if frames.ndim != 4 or frames.shape[1] != 3 or len(frames) == 0:
            raise ConfigError(
                f"Blocked frames should be a non-empty (K, 3, H, H) tensor. Got {tuple(frames.shape)}."
            )
        self.frames = frames
        self.prob = prob

    def __call__(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        image = batch["image"]
        if tuple(image.shape[1:]) != tuple(self.frames.shape[1:]):
            raise ConfigError(
                f"Blocked frames are {tuple(self.frames.shape[1:])} but the batch's images are "
                f"{tuple(image.shape[1:])}."
            )
        b = len(image)
        swap = torch.rand(b) < self.prob
        pick = torch.randint(0, len(self.frames), (b,))
        out = dict(batch)
        out["image"] = torch.where(swap[:, None, None, None], self.frames[pick], image)
        occluded = batch.get("occluded", torch.zeros(b, dtype=torch.bool))
        out["occluded"] = occluded | swap
        return out

    def describe(self) -> dict:
        """What a checkpoint records about it (config.json)."""
        return {"blocked_prob": self.prob, "blocked_frames": len(self.frames)}


def blind_rows(batch: dict[str, torch.Tensor], prob: float) -> dict[str, torch.Tensor]:
    """Give a `prob` fraction of the batch's rows the blocked view of another row.

    The blocked view is a frame the batch already holds with ``occluded`` True (recorded or
    swapped in by `OcclusionAugment`). A batch without one is returned as it is: without a
    real blocked frame there is nothing honest to show.
    """
    occluded = batch.get("occluded")
    if prob <= 0 or occluded is None or "image" not in batch or not bool(occluded.any()):
        return batch
    image = batch["image"]
    b = len(image)
    sources = torch.nonzero(occluded.to(device="cpu"), as_tuple=False).flatten()
    blind = torch.rand(b) < prob
    pick = sources[torch.randint(0, len(sources), (b,))]
    out = dict(batch)
    blind = blind.to(image.device)
    out["image"] = torch.where(blind[:, None, None, None], image[pick.to(image.device)], image)
    out["occluded"] = occluded | blind
    return out
