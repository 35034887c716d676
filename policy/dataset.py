"""Training windows cut from a replay buffer.

A replay buffer is Diffusion Policy's layout: per-step arrays concatenated over episodes and
`episode_ends`, the cumulative episode lengths. Window t of an episode is actions[t : t + W]
and its previous window, the one a policy executing h actions per call generated h steps
earlier, is actions[t - h : t - h + W]. Indices past an episode's end repeat its last action
and indices before its start its first, as Diffusion Policy pads.

Batches are gathered with array indexing rather than one item at a time, which keeps a
two-core CPU busy with the network rather than with Python.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

from policy.errors import DatasetError


class WindowDataset:
    """Windows for training, from arrays of one replay buffer.

    Args:
        action: (N, A) raw actions; row t is the command issued at step t.
        episode_ends: (E,) cumulative episode lengths, the last equal to N.
        window: W.
        execution_horizon: h, the offset of the previous window.
        state: (N, S) low-dimensional observations, or None.
        image: (N, H, H, 3) uint8 camera frames, or None.
        episode_lang: (E, L) one sentence embedding per episode, or None.
        target_pos, ee_pos: (N, 3) auxiliary labels (ModAttn), or None.
        occluded: (N,) bool, True where the recorded frame shows the camera occluder; batches
            then carry it as ``occluded`` (B,).
        driven: (N,) bool, True where another driver, not the expert, commanded the step
            (takeover data, scenes/dataset.py): no training window starts there, though a
            later window's previous window may hold those actions, as in a rollout.
        augment: called on every batch before it is returned (e.g.
            `policy.augment.OcclusionAugment`); None for none.
        full_windows_only: use only steps whose window and previous window both lie inside
            the episode (no padding), e.g. for the toy task whose episodes are long enough.
    """

    def __init__(
        self,
        action: np.ndarray,
        episode_ends: np.ndarray,
        window: int,
        execution_horizon: int,
        state: np.ndarray | None = None,
        image: np.ndarray | None = None,
        episode_lang: np.ndarray | None = None,
        target_pos: np.ndarray | None = None,
        ee_pos: np.ndarray | None = None,
        full_windows_only: bool = False,
        occluded: np.ndarray | None = None,
        augment=None,
        driven: np.ndarray | None = None,
    ) -> None:
        action = np.asarray(action, dtype=np.float32)
        ends = np.asarray(episode_ends, dtype=np.int64)
        if action.ndim != 2 or len(action) == 0:
            raise DatasetError(
                f"`action` should be a non-empty (N, A) array. Got shape {action.shape}."
            )
        if (
            ends.ndim != 1
            or len(ends) == 0
            or ends[-1] != len(action)
            or np.any(np.diff(ends) <= 0)
        ):
            raise DatasetError(
                f"`episode_ends` should be increasing and end at N={len(action)}. Got {ends[:5]}...{ends[-1:]}."
            )
        if not np.isfinite(action).all():
            raise DatasetError("The dataset's actions contain NaN or infinite values.")
        n = len(action)
        for name, arr in (
            ("state", state),
            ("image", image),
            ("target_pos", target_pos),
            ("ee_pos", ee_pos),
            ("occluded", occluded),
            ("driven", driven),
        ):
            if arr is not None and len(arr) != n:
                raise DatasetError(f"`{name}` has {len(arr)} rows but `action` has {n}.")
        if episode_lang is not None and len(episode_lang) != len(ends):
            raise DatasetError(
                f"`episode_lang` has {len(episode_lang)} rows for {len(ends)} episodes."
            )
        self.window = window
        self.execution_horizon = execution_horizon
        self.action = torch.from_numpy(action)
        self.state = (
            None if state is None else torch.from_numpy(np.asarray(state, dtype=np.float32))
        )
        self.image = None if image is None else torch.from_numpy(np.ascontiguousarray(image))
        self.lang = (
            None
            if episode_lang is None
            else torch.from_numpy(np.asarray(episode_lang, dtype=np.float32))
        )
        self.target_pos = (
            None
            if target_pos is None
            else torch.from_numpy(np.asarray(target_pos, dtype=np.float32))
        )
        self.ee_pos = (
            None if ee_pos is None else torch.from_numpy(np.asarray(ee_pos, dtype=np.float32))
        )
        self.occluded = (
            None
            if occluded is None
            else torch.from_numpy(np.asarray(occluded).astype(bool).reshape(-1))
        )
        self.augment = augment
        self.episode_ends = ends
        starts = np.concatenate([[0], ends[:-1]])
        self.episode_of_step = torch.from_numpy(np.repeat(np.arange(len(ends)), ends - starts))
        self.start_of_step = torch.from_numpy(np.repeat(starts, ends - starts))
        self.end_of_step = torch.from_numpy(np.repeat(ends, ends - starts))
        steps = np.arange(n)
        if full_windows_only:
            s, e = self.start_of_step.numpy(), self.end_of_step.numpy()
            keep = (steps - execution_horizon >= s) & (steps + window <= e)
            steps = steps[keep]
            if len(steps) == 0:
                raise DatasetError(
                    f"No step has a complete window (W={window}) and previous window (h={execution_horizon}); "
                    "the episodes are too short."
                )
        if driven is not None:
            steps = steps[~np.asarray(driven).astype(bool).reshape(-1)[steps]]
            if len(steps) == 0:
                raise DatasetError(
                    "Every step is marked `driven`: there is no expert window to train on."
                )
        self.indices = torch.from_numpy(steps)
        self.fingerprint = _fingerprint(action, ends)
        self.image_feature: torch.Tensor | None = None
        self.lang_bank: torch.Tensor | None = None
        self.lang_choices: torch.Tensor | None = None
        self.lang_choice_counts: torch.Tensor | None = None
        # With resampled phrasings, each batch also holds `lang_alt`, another phrasing of the
        # same meaning (Diff-Control's paraphrase loss reads it).
        self.paraphrase_pairs = False
        self.own_prev: torch.Tensor | None = None
        self.own_prev_prob = 0.0

    def use_own_previous(self, windows: torch.Tensor, prob: float) -> None:
        """Give a fraction `prob` of each batch's rows `windows` as their previous window.

        Args:
            windows: (len(self), W, A) raw actions, one per dataset position: the window a
                policy sampled itself h steps before that position's step
                (`policy.diff_control.own_previous_windows`), in place of the recorded one.
            prob: chance per row and batch, drawn from torch's global generator (which
                training seeds and resume restores); 0 leaves every previous window recorded.
        """
        windows = torch.as_tensor(windows, dtype=torch.float32)
        shape = (len(self), self.window, self.action.shape[1])
        if tuple(windows.shape) != shape:
            raise DatasetError(
                f"Own previous windows should be {shape}. Got {tuple(windows.shape)}."
            )
        if not torch.isfinite(windows).all():
            raise DatasetError("The own previous windows contain NaN or infinite values.")
        if not 0.0 <= prob <= 1.0:
            raise DatasetError(
                f"The own-previous-window probability should be in [0, 1]. Got {prob}."
            )
        self.own_prev = windows
        self.own_prev_prob = float(prob)

    def previous_step(self, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """For dataset positions (B,): the step h before each one's step, and whether it lies
        inside the episode (False where the previous window is the episode's first action
        padded)."""
        t = self.indices[positions]
        prev = t - self.execution_horizon
        return prev.clamp(min=0), prev >= self.start_of_step[t]

    def resample_lang(self, bank: np.ndarray, choices: list[list[int]]) -> None:
        """Draw each window's instruction embedding afresh from its episode's choices.

        Args:
            bank: (M, L) sentence embeddings.
            choices: per episode, the rows of `bank` that mean what its recorded instruction
                means (e.g. the training phrasings of its drum count); one is drawn per window
                and batch, from torch's global generator (which training seeds and resume
                restores).
        """
        bank = np.asarray(bank, dtype=np.float32)
        if self.lang is None:
            raise DatasetError("This dataset has no instruction embeddings to resample.")
        if bank.ndim != 2 or bank.shape[1] != self.lang.shape[1]:
            raise DatasetError(
                f"The phrasing bank should be (M, {self.lang.shape[1]}). Got {bank.shape}."
            )
        if len(choices) != len(self.episode_ends) or any(len(c) == 0 for c in choices):
            raise DatasetError(
                f"Every one of the {len(self.episode_ends)} episodes needs at least one phrasing."
            )
        if any(not 0 <= i < len(bank) for c in choices for i in c):
            raise DatasetError(f"A phrasing index is outside the bank of {len(bank)}.")
        width = max(len(c) for c in choices)
        table = torch.zeros((len(choices), width), dtype=torch.long)
        for e, c in enumerate(choices):
            table[e, : len(c)] = torch.as_tensor(c, dtype=torch.long)
        self.lang_bank = torch.from_numpy(bank)
        self.lang_choices = table
        self.lang_choice_counts = torch.as_tensor([len(c) for c in choices], dtype=torch.long)

    @torch.no_grad()
    def cache_image_features(self, encode, batch_size: int = 256, progress=None) -> None:
        """Run every frame through `encode` once; batches then carry ``image_feature``
        (B, F) in place of ``image``.

        Only for an image encoder that does not train (Diff-Control's stage two, whose base is
        frozen) and for batches nobody changes afterwards: a dataset with an `augment` (which
        swaps frames) is refused.

        Args:
            encode: (B, 3, H, H) float in [0, 1] -> (B, F) features.
            progress: called with the number of frames done after each chunk, or None.
        """
        if self.image is None:
            raise DatasetError("This dataset has no images to encode.")
        if self.augment is not None:
            raise DatasetError(
                "Image features cannot be cached for a dataset whose batches are augmented "
                "(the augmentation changes the frames)."
            )
        parts = []
        for i in range(0, len(self.image), batch_size):
            frames = self.image[i : i + batch_size].permute(0, 3, 1, 2).float().div_(255.0)
            parts.append(encode(frames).float().cpu())
            if progress is not None:
                progress(min(i + batch_size, len(self.image)))
        feature = torch.cat(parts)
        if feature.ndim != 2 or len(feature) != len(self.image):
            raise DatasetError(f"`encode` returned {tuple(feature.shape)}, not (N, F).")
        self.image_feature = feature

    def __len__(self) -> int:
        return len(self.indices)

    def _window_rows(self, t: torch.Tensor, offset: int) -> torch.Tensor:
        rows = t[:, None] + offset + torch.arange(self.window)[None, :]
        lo = self.start_of_step[t][:, None]
        hi = self.end_of_step[t][:, None] - 1
        return torch.maximum(torch.minimum(rows, hi), lo)

    def batch(self, positions: torch.Tensor) -> dict[str, torch.Tensor]:
        """The batch for dataset positions (B,) (indices into `self.indices`)."""
        out = self.batch_at(self.indices[positions], augment=self.augment is not None)
        if self.own_prev is not None and self.own_prev_prob > 0:
            own = torch.rand(len(positions)) < self.own_prev_prob
            out["prev_action"] = torch.where(
                own[:, None, None], self.own_prev[positions], out["prev_action"]
            )
        return out

    def previous_at(self, t: torch.Tensor) -> torch.Tensor:
        """(B, W, A) the recorded previous windows of steps t (B,), padded at episode edges."""
        return self.action[self._window_rows(t, -self.execution_horizon)]

    def batch_at(self, t: torch.Tensor, augment: bool = False) -> dict[str, torch.Tensor]:
        """The batch of steps t (B,) (rows of the replay buffer), with the recorded previous
        windows; `augment` applies `self.augment` (the training batches do)."""
        out = {"action": self.action[self._window_rows(t, 0)], "prev_action": self.previous_at(t)}
        if self.state is not None:
            out["state"] = self.state[t]
        if self.image_feature is not None:
            out["image_feature"] = self.image_feature[t]
        elif self.image is not None:
            out["image"] = self.image[t].permute(0, 3, 1, 2).float().div_(255.0)
        if self.lang_bank is not None:
            episode = self.episode_of_step[t]
            pick = (torch.rand(len(t)) * self.lang_choice_counts[episode]).long()
            out["lang"] = self.lang_bank[self.lang_choices[episode, pick]]
            if self.paraphrase_pairs:  # a second phrasing of the same meaning, drawn apart
                pick = (torch.rand(len(t)) * self.lang_choice_counts[episode]).long()
                out["lang_alt"] = self.lang_bank[self.lang_choices[episode, pick]]
        elif self.lang is not None:
            out["lang"] = self.lang[self.episode_of_step[t]]
        if self.target_pos is not None:
            out["target_pos"] = self.target_pos[t]
        if self.ee_pos is not None:
            out["ee_pos"] = self.ee_pos[t]
        if self.occluded is not None:
            out["occluded"] = self.occluded[t]
        if augment and self.augment is not None:
            out = self.augment(out)
        return out

    def iter_batches(
        self, batch_size: int, epoch: int, seed: int = 0, rank: int = 0, world_size: int = 1
    ) -> Iterator[dict[str, torch.Tensor]]:
        """One epoch of shuffled batches; with several processes each gets a disjoint share
        of the same permutation (as DistributedSampler does)."""
        gen = torch.Generator().manual_seed(seed * 100_003 + epoch)
        perm = torch.randperm(len(self), generator=gen)
        per_rank = len(perm) // world_size
        perm = perm[rank * per_rank : (rank + 1) * per_rank]
        for i in range(0, len(perm) - batch_size + 1 if len(perm) >= batch_size else 1, batch_size):
            yield self.batch(perm[i : i + batch_size])


def _fingerprint(action: np.ndarray, ends: np.ndarray) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(ends).tobytes())
    h.update(np.ascontiguousarray(action).tobytes())
    return h.hexdigest()[:16]


REQUIRED_KEYS = ("data/action", "meta/episode_ends")
# Arrays whose chunks may legitimately be absent: zarr stores no chunk that holds only the
# fill value (0), as a chunk of `occluded` flags of an unoccluded stretch does.
MAY_BE_ALL_FILL = ("occluded", "driven")
# Arrays a real demonstration always changes (a task's target may stay put, e.g. the drum).
MUST_VARY = ("action", "ee_pose", "image")


def load_replay_buffer(path: str | Path, keys: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Read a zarr replay buffer into memory.

    Returns `action`, `episode_ends` and each of `keys` found under `data/` (e.g. "image",
    "ee_pose", "target_pos"), plus per-episode `instruction` and `seed` if present, and the
    root attributes under `attrs`. Missing, empty or inconsistent stores raise DatasetError,
    and so do damaged ones, which zarr would read back as zeros (see `check_integrity`).
    """
    import zarr

    path = Path(path)
    if not path.exists():
        raise DatasetError(f"No dataset at {path}. Make one with `diffcontrol collect`.")
    try:
        root = zarr.open_group(str(path), mode="r")
    except Exception as exc:  # zarr raises several types for a non-store
        raise DatasetError(f"{path} is not a zarr dataset ({type(exc).__name__}: {exc}).") from exc
    for key in REQUIRED_KEYS:
        if key not in root:
            raise DatasetError(f"The dataset at {path} has no {key!r}; is it a replay buffer?")
    try:
        out: dict = {"episode_ends": np.asarray(root["meta/episode_ends"][:], dtype=np.int64)}
        n = int(out["episode_ends"][-1]) if len(out["episode_ends"]) else 0
        if n == 0:
            raise DatasetError(f"The dataset at {path} holds no complete episode.")
        out["action"] = np.asarray(root["data/action"][:n])
        for key in keys:
            if f"data/{key}" not in root:
                raise DatasetError(f"The dataset at {path} has no 'data/{key}'.")
            out[key] = np.asarray(root[f"data/{key}"][:n])
        for key in ("action", *keys):
            if key not in MAY_BE_ALL_FILL:
                _check_chunks(root[f"data/{key}"], n, f"{path}: 'data/{key}'")
        e = len(out["episode_ends"])
        for key in ("instruction", "seed"):
            if f"meta/{key}" in root:
                out[key] = np.asarray(root[f"meta/{key}"][:e])
        out["attrs"] = dict(root.attrs)
    except DatasetError:
        raise
    except Exception as exc:
        raise DatasetError(
            f"The dataset at {path} could not be read: {type(exc).__name__}: {exc}"
        ) from exc
    for key in ("action", *keys):
        if len(out[key]) < n:
            raise DatasetError(
                f"The dataset at {path} is truncated: 'data/{key}' has {len(out[key])} of {n} rows."
            )
    check_integrity(out, str(path))
    return out


def select_episodes(buf: dict, first: int, last: int, name: str = "The dataset") -> dict:
    """Episodes `first`..`last` (inclusive, 0-based) of a `load_replay_buffer` result.

    Per-step arrays (``action`` and the ``keys`` read) are cut to those episodes' steps,
    per-episode ones (``instruction``, ``seed``) to those episodes, and ``episode_ends`` is
    counted from the first kept step. ``attrs`` is kept as it is.
    """
    ends = np.asarray(buf["episode_ends"], dtype=np.int64)
    if not 0 <= first <= last:
        raise DatasetError(
            f"An episode range runs from a first to a last episode >= 0; got {first}-{last}."
        )
    if last >= len(ends):
        raise DatasetError(
            f"{name} has {len(ends)} episodes (0-{len(ends) - 1}); asked for {first}-{last}."
        )
    start = int(ends[first - 1]) if first > 0 else 0
    stop = int(ends[last])
    n = int(ends[-1])
    out: dict = {"episode_ends": ends[first : last + 1] - start}
    for key, value in buf.items():
        if key in ("episode_ends", "attrs"):
            continue
        if key in ("instruction", "seed"):
            out[key] = np.asarray(value)[first : last + 1]
        elif len(value) == n:
            out[key] = value[start:stop]
        else:
            raise DatasetError(f"{name}: {key!r} has {len(value)} rows, not one per step ({n}).")
    if "attrs" in buf:
        out["attrs"] = buf["attrs"]
    return out


def _check_chunks(array, rows: int, name: str) -> None:
    """Every chunk holding rows [0, rows) of `array` must be stored (a deleted or lost chunk
    reads back as the fill value, silently)."""
    grid = [-(-size // chunk) for size, chunk in zip(array.shape, array.chunks, strict=True)]
    per_row_block = int(np.prod(grid[1:], dtype=np.int64))
    needed = -(-rows // array.chunks[0]) * per_row_block
    present = array.nchunks_initialized
    complete = present == array.nchunks if array.shape[0] == rows else present >= needed
    if not complete:
        raise DatasetError(
            f"{name} is missing {max(needed - present, 1)} of its {needed} chunks "
            "(deleted or not copied); collect it again."
        )


def _is_constant(value: np.ndarray, block: int = 256) -> bool:
    """Whether every row equals the first; block by block, so that a real image array
    answers after its first block without a full-size comparison."""
    if value.ndim == 0 or len(value) < 2:
        return False
    for i in range(1, len(value), block):
        if not np.array_equal(
            value[i : i + block], np.broadcast_to(value[:1], value[i : i + block].shape)
        ):
            return False
    return True


def check_integrity(buf: dict, name: str = "The dataset") -> None:
    """Refuse a replay buffer whose contents cannot be real demonstrations.

    Episode ends must increase from above 0; actions, poses and images must change somewhere
    (`MUST_VARY`); in every episode of two or more steps the commanded position (the action's
    first three channels, x y z) must move. An all-zero action written by lost chunks fails
    all of these.
    """
    ends = np.asarray(buf["episode_ends"])
    if len(ends) == 0 or ends[0] <= 0 or np.any(np.diff(ends) <= 0):
        raise DatasetError(f"{name}: meta/episode_ends is not increasing from above 0.")
    for key in MUST_VARY:
        if key in buf and _is_constant(np.asarray(buf[key])):
            raise DatasetError(f"{name}: 'data/{key}' holds the same value in every row.")
    action = np.asarray(buf["action"], dtype=np.float64)
    if action.ndim != 2 or action.shape[1] < 3:
        return
    starts = np.concatenate([[0], ends[:-1]])
    for episode, (start, end) in enumerate(zip(starts, ends, strict=True)):
        if end - start < 2:
            continue
        rows = action[start:end, :3]
        if np.any(rows.max(axis=0) == rows.min(axis=0)):
            raise DatasetError(
                f"{name}: in episode {episode} (rows {start}-{end - 1}) the commanded "
                "position (action x, y, z) never moves in some axis; the data is damaged."
            )
