"""Bidirectional Decoding (BID; Liu, Hamid, Xie, Lee, Du, Finn, ICLR 2025).

A training-free way to make a stateless diffusion policy coherent over time. At each replan
BID samples N candidate windows from the trained policy in one batched call and picks one by
two criteria (the reference code is `bidirectional_sampler` in YuejiangLIU/bid_diffusion):

- Backward coherence: the weighted L2 distance of a candidate to the previous window over the
  steps they share (the previous window's unexecuted tail a_[h:W] against the candidate's
  head a_[0:W-h]); the step i of the overlap weighs beta**i (normalised to sum 1), so a
  deviation at the start of the overlap, the action about to be executed, counts most. The K
  closest candidates are kept (the reference keeps N // 3), and likewise K of the weak
  policy's samples.
- Forward contrast: among the kept candidates, prefer one close to the other strong samples
  (mean distance to its K // 2 nearest neighbours) and far from the weak policy's samples
  (mean distance to its K // 2 nearest weak samples). The weak policy is an earlier
  checkpoint of the same training run.

The window executed is the kept candidate with the smallest backward distance + positive
distance - negative distance. At an episode's first window there is no previous window: with
forward contrast on, the pick is by forward contrast over all N; with it off, BID is plain
sampling (one window from the policy, as the reference's coherence sampler does).

Distances are L2 over the raw action vector (positions in metres, angles in radians, the
gripper), as the reference measures them on every task, robomimic's pose actions included.
(Normalised units were tried first: min-max scaling blows up the drum's nearly constant roll,
pitch and yaw, whose sampling noise then outweighed the strike's z; a 3-trial smoke run
hovered without a hit, and the reference's raw units replaced them before any measurement.)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import torch

from policy.base import Policy
from policy.config import PolicyConfig
from policy.errors import ConfigError


@dataclass
class BidOptions:
    """Settings of BID (none is learned).

    Attributes:
        candidates: N, windows sampled from the policy per replan (the reference: 15).
        keep: K, candidates kept by backward coherence, among which forward contrast picks
            (the reference: N // 3 = 5).
        beta: decay of the backward-coherence weights per step into the overlap (the paper:
            0.99; the reference's Push-T script used 0.5).
        forward_contrast: use the forward criterion (positive samples from the policy itself,
            negative samples from the weak policy if one is given).
    """

    candidates: int = 15
    keep: int = 5
    beta: float = 0.99
    forward_contrast: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.candidates, int) or self.candidates < 1:
            raise ConfigError(
                f"`candidates` should be a positive integer. Got candidates={self.candidates!r}."
            )
        if not isinstance(self.keep, int) or not 1 <= self.keep <= self.candidates:
            raise ConfigError(
                f"`keep` should be between 1 and candidates={self.candidates}. Got keep={self.keep!r}."
            )
        if not 0.0 < self.beta <= 1.0:
            raise ConfigError(f"`beta` should be in (0, 1]. Got beta={self.beta!r}.")


@dataclass
class BidDecision:
    """What BID saw and chose at its last call (for display; B = decisions, N = candidates;
    N = 1 at a first window without forward contrast, which is plain sampling).

    Attributes:
        candidates: (B, N, W, A) raw units, the strong policy's samples in the order drawn.
        weak: (B, N, W, A) raw units, the weak policy's samples, or None.
        order: (B, N) candidate indices ranked: the chosen one first, then the other kept ones
            by score, then the rest by backward distance.
        kept: (B, K) indices of the candidates kept by backward coherence (all N, in rank
            order, when there was no previous window).
        backward: (B, N) weighted distance to the previous window, or None at the first window.
        score: (B, N) the final criterion of each candidate (inf for those not kept).
    """

    candidates: torch.Tensor
    weak: torch.Tensor | None
    order: torch.Tensor
    kept: torch.Tensor
    backward: torch.Tensor | None
    score: torch.Tensor

    @property
    def chosen(self) -> torch.Tensor:
        """(B,) index of the executed candidate."""
        return self.order[:, 0]


# ---- the two criteria (tensors in raw action units) ---------------------------------------
def window_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean over steps of the per-step L2 distance: a (..., T, A), b (..., T, A) -> (...)."""
    return torch.linalg.vector_norm(a - b, dim=-1).mean(-1)


def backward_coherence(
    candidates: torch.Tensor, prev_window: torch.Tensor, execution_horizon: int, beta: float
) -> torch.Tensor:
    """(B, N) weighted distance of each candidate's head to the previous window's tail.

    candidates: (B, N, W, A); prev_window: (B, W, A), generated `execution_horizon` (h) steps
    earlier, so its steps h..W-1 are the candidate's steps 0..W-h-1. Step i of the overlap
    weighs beta**i / sum_j beta**j.
    """
    overlap = prev_window.shape[1] - execution_horizon
    if overlap < 1:
        raise ConfigError(
            "Backward coherence needs the windows to overlap: the execution horizon "
            f"({execution_horizon}) should be smaller than the window ({prev_window.shape[1]})."
        )
    steps = torch.linalg.vector_norm(
        candidates[:, :, :overlap] - prev_window[:, None, execution_horizon:], dim=-1
    )
    weights = beta ** torch.arange(overlap, dtype=steps.dtype, device=steps.device)
    return (steps * (weights / weights.sum())).sum(-1)


def forward_contrast(strong: torch.Tensor, weak: torch.Tensor | None) -> torch.Tensor:
    """(B, K) forward criterion of each strong sample: lower is better.

    strong: (B, K, W, A) the kept candidates; weak: (B, K', W, A) the weak policy's kept
    samples, or None. Positive term: mean distance to the K // 2 nearest other strong samples;
    negative term: mean distance to the K' // 2 nearest weak samples, subtracted.
    """
    k = strong.shape[1]
    score = torch.zeros(strong.shape[:2], dtype=strong.dtype, device=strong.device)
    n_pos = k // 2
    if n_pos > 0:
        pos = window_distance(strong[:, :, None], strong[:, None])  # (B, K, K), 0 on the diagonal
        # The smallest entry of a row is the sample itself (distance 0): skip it.
        score = score + pos.topk(n_pos + 1, dim=-1, largest=False).values[:, :, 1:].mean(-1)
    if weak is not None and weak.shape[1] // 2 > 0:
        neg = window_distance(strong[:, :, None], weak[:, None])  # (B, K, K')
        score = score - neg.topk(weak.shape[1] // 2, dim=-1, largest=False).values.mean(-1)
    return score


# ---- the policy ------------------------------------------------------------------------
class BidPolicy(Policy):
    """A trained diffusion policy decoded with BID; see the module docstring.

    Args:
        strong: the trained policy (a `DiffusionPolicy`; any stochastic `Policy` works).
        weak: an earlier checkpoint of the same training run, the negative samples of forward
            contrast; None to use only the positive term.
        options: `BidOptions`.
        samplers: (strong, weak) objects with the policies' `sample` contract that draw the
            candidates instead of the policies themselves (`policy.fast.make_fast` gives BID
            its fast samplers this way); None: the policies.
    """

    uses_history = True
    stochastic = True
    options_class = BidOptions
    # The hooks of `policy.base.Policy`: BID stores nothing of its own.
    #: It reads the task's Diffusion Policy checkpoint ...
    checkpoint_method = "diffusion_policy"
    #: ... and, as its weak model, an earlier checkpoint of that run in this sub-folder (without
    #: one, forward contrast is off: backward coherence alone).
    weak_dir = "early"
    not_trainable = (
        "bid is training-free: it decodes the task's Diffusion Policy (train --method "
        "diffusion_policy; an earlier checkpoint of that run in <checkpoint>/early/ is its "
        "weak model)."
    )

    def __init__(
        self,
        strong: Policy,
        weak: Policy | None = None,
        options: BidOptions | None = None,
        samplers: tuple | None = None,
    ) -> None:
        if isinstance(strong, PolicyConfig):
            raise ConfigError(
                "BID has no weights of its own: build it around a trained Diffusion Policy "
                "(policy.bid.load_bid(checkpoint, weak_checkpoint, options))."
            )
        options = options or BidOptions()
        # The base's config, renamed: BID sees, predicts and executes exactly what it does.
        config = PolicyConfig.from_dict(
            {
                **strong.config.to_dict(),
                "method": "bid",
                "method_options": dataclasses.asdict(options),
            }
        )
        super().__init__(config)
        self.options = options
        if weak is not None:
            for name in ("window", "action_dim", "execution_horizon"):
                if getattr(weak.config, name) != getattr(strong.config, name):
                    raise ConfigError(
                        f"The weak policy's {name} ({getattr(weak.config, name)}) differs from "
                        f"the policy's ({getattr(strong.config, name)}); use a checkpoint of "
                        "the same training run."
                    )
        self.strong = strong
        self.weak = weak
        self._samplers = samplers or (strong, weak)
        # The statistics of a BID policy are its Diffusion Policy's.
        self.action_normalizer = strong.action_normalizer
        self.state_normalizer = strong.state_normalizer
        self.last_decision: BidDecision | None = None

    @classmethod
    def load(cls, path, method: str = "bid", task: str | None = None, device="cpu") -> BidPolicy:
        """BID around the Diffusion Policy checkpoint in `path`, with forward contrast against
        `path/early/` if that is there."""
        weak = Path(path) / cls.weak_dir
        weak = weak if weak.exists() else None
        options = BidOptions(forward_contrast=weak is not None)
        return load_bid(path, weak, options, task=task, device=device)

    @classmethod
    def checkpoint_identity(cls, path) -> tuple[dict, str]:
        """The weak model: forward contrast is on exactly when it is there."""
        from policy.checkpoint import read_checkpoint_config

        weak = Path(path) / cls.weak_dir
        if not weak.exists():
            return {"weak_model": None}, ""
        meta = read_checkpoint_config(weak)
        entry = {k: meta.get(k) for k in ("saved_at", "training_steps")}
        return {"weak_model": entry}, f"|weak:{entry['saved_at']}|{entry['training_steps']}"

    def fast_sampler(self, make_fast) -> BidPolicy:
        """BID drawing its candidates from its policies' fast samplers."""
        strong, weak = (None if p is None else make_fast(p) for p in (self.strong, self.weak))
        return BidPolicy(self.strong, self.weak, self.options, samplers=(strong, weak))

    def shared_copy(self) -> BidPolicy:
        """BID around the same policies and samplers, with a `last_decision` of its own."""
        return BidPolicy(self.strong, self.weak, self.options, samplers=self._samplers)

    @property
    def backend(self) -> str:
        """What draws the candidates: "eager", or the fast samplers' backend."""
        return getattr(self._samplers[0], "backend", "eager")

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        raise ConfigError("BID is training-free: train its Diffusion Policy instead.")

    @torch.no_grad()
    def sample(
        self,
        obs: dict[str, torch.Tensor],
        num_samples: int = 1,
        prev_action: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        **kwargs,
    ) -> torch.Tensor:
        """(B, num_samples, W, A) raw units: `num_samples` independent BID decisions per
        observation, each the window BID executes out of its own N candidates (so that, as for
        every method, the samples show what the policy might do).

        `last_decision` keeps the candidates, the ranking and the scores of this call's
        decisions, row b * num_samples + j for decision j of observation b. `kwargs` (steps,
        sampler) go to the policy's own sampler, for the strong and the weak model alike.
        """
        if num_samples < 1:
            raise ConfigError(f"`num_samples` should be at least 1. Got num_samples={num_samples}.")
        b = self.check_batch(obs, need_action=False)
        if prev_action is not None:
            self.check_prev_action(prev_action, b)
        if num_samples > 1:
            obs = {k: v.repeat_interleave(num_samples, 0) for k, v in obs.items()}
            if prev_action is not None:
                prev_action = prev_action.repeat_interleave(num_samples, 0)
        chosen = self.decide(obs, prev_action, generator, **kwargs)
        return chosen.reshape(b, num_samples, *chosen.shape[1:])

    @torch.no_grad()
    def decide(
        self,
        obs: dict[str, torch.Tensor],
        prev_action: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        **kwargs,
    ) -> torch.Tensor:
        """(B, W, A): one decision per observation; sets `last_decision`.

        prev_action: (B, W, A) raw units, the window executed from h steps ago, or None.
        """
        opts = self.options
        if prev_action is None and not opts.forward_contrast:
            # No history and no forward criterion: nothing to choose by.
            windows = self._samplers[0].sample(obs, 1, None, generator, **kwargs)
            b = windows.shape[0]
            order = torch.zeros(b, 1, dtype=torch.long)
            self.last_decision = BidDecision(
                windows, None, order, order, None, torch.zeros(b, 1, dtype=windows.dtype)
            )
            return windows[:, 0]
        n = opts.candidates
        candidates = self._samplers[0].sample(obs, n, None, generator, **kwargs)
        b = candidates.shape[0]
        weak = None
        if opts.forward_contrast and self.weak is not None:
            weak = self._samplers[1].sample(obs, n, None, generator, **kwargs)
        rows = torch.arange(b)[:, None]
        backward, weak_kept = None, weak
        if prev_action is None:
            kept = torch.arange(n).expand(b, n)
        else:
            h = self.config.execution_horizon
            backward = backward_coherence(candidates, prev_action, h, opts.beta)
            kept = backward.argsort(dim=1)[:, : opts.keep]
            if weak is not None:
                weak_back = backward_coherence(weak, prev_action, h, opts.beta)
                weak_kept = weak[rows, weak_back.argsort(dim=1)[:, : opts.keep]]
        score_kept = backward[rows, kept] if backward is not None else torch.zeros(kept.shape)
        if opts.forward_contrast:
            score_kept = score_kept + forward_contrast(candidates[rows, kept], weak_kept)
        rank = score_kept.argsort(dim=1)
        kept = kept[rows, rank]
        score = torch.full((b, n), float("inf"), dtype=candidates.dtype)
        score[rows, kept] = score_kept[rows, rank]
        order = kept
        if backward is not None:
            # The candidates not kept follow the kept ones, closest to the previous window first.
            rest = torch.where(torch.isinf(score), backward, torch.full_like(backward, torch.inf))
            order = torch.cat([kept, rest.argsort(dim=1)[:, : n - kept.shape[1]]], dim=1)
        self.last_decision = BidDecision(candidates, weak, order, kept, backward, score)
        return candidates[torch.arange(b), order[:, 0]]


def load_bid(
    checkpoint,
    weak_checkpoint=None,
    options: BidOptions | None = None,
    task: str | None = None,
    device: str | torch.device = "cpu",
) -> BidPolicy:
    """BID around a trained Diffusion Policy checkpoint directory, with the weak model from
    `weak_checkpoint` (an earlier checkpoint of the same run) or none.

    Raises policy.errors.CheckpointError with the reason when either cannot be loaded.
    """
    from policy.checkpoint import load_checkpoint

    strong = load_checkpoint(checkpoint, method="diffusion_policy", task=task, device=device)
    weak = None
    if weak_checkpoint is not None:
        weak = load_checkpoint(weak_checkpoint, method="diffusion_policy", task=task, device=device)
    return BidPolicy(strong, weak, options).to(device).eval()
