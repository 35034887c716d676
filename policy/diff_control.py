"""Diff-Control: Diffusion Policy made stateful by a ControlNet transition model.

The base Diffusion Policy (frozen in stage two) reads the observation; the transition model
(`policy.controlnet.ControlNet1D`) reads the previous window a_[W_{t-h}] and steers the base's
denoising through zero convolutions. Training is two-stage: train the base as
`diffusion_policy`, then build a `DiffControlPolicy` from it with `from_base` and train only
the copy (`trainable_parameters` holds nothing else, and the base's `requires_grad` is off).

At an episode's first step there is no previous window yet: the first window then comes from
the base policy alone, as in the original implementation (`sample(prev_action=None)`).

Blind training (`DiffControlOptions.blind_transition_prob`, this project's addition; see
docs/baselines.md): while the transition model trains, a fraction of each batch sees the
blocked view (a recorded frame of the camera occluder) in place of its own frame. For those
windows the frozen base reads an image that says nothing, and the only thing left that knows
where the scoop was going is the previous window, so the transition model learns to carry the
task on from it: the "internal action transition that maintains a stateful behaviour" of the
paper, made to hold when the camera is blocked. 0 (the default, and what checkpoints made
before the option read as) trains as the paper does.

Previous-window noise (`DiffControlOptions.prev_noise`, also this project's addition): while
the transition model trains, Gaussian noise of this standard deviation (in the normalised
[-1, 1] units) is added to the previous window. At run time the previous window is the policy's
own earlier sample, never quite a demonstration's; the noise trains the transition model on
previous windows that differ from the demonstrations' as its own do. 0 (the default) trains
as the paper does.

Instruction noise (`DiffControlOptions.lang_noise`, this project's addition for the drum's
held-out phrasings; docs/evaluation.md): while the transition model trains, Gaussian noise of
this standard deviation per value is added to the sentence embedding, which is then scaled back
to its own length (the embeddings are unit vectors). A phrasing no demonstration uses is a
nearby point of the same sphere; the noise trains the transition model to read the
neighbourhood of its training phrasings rather than the points. 0 (the default) trains as the
paper does.

The transition model where the camera is blocked (`DiffControlOptions.transition_when =
"blocked"`, this project's addition for the duck; docs/baselines.md): the paper conditions
every window on the previous one. With this option the policy first reads its own frame: if
it is the blocked view (within `blocked_distance` of the checkpoint's `blocked_view`, the
mean of recorded frames of the occluder), the window is conditioned on the previous window
as in the paper; if the camera sees, the base samples alone, as at an episode's first step.
The image is the measurement and the previous window the prior; where the measurement says
everything, this transition model, trained mostly on what to do without it, only costs. The
default "always" is the paper's.

Its own language projection (`DiffControlOptions.own_language`, this project's addition for the
drum's held-out phrasings): in the paper both networks read the observation through the base's
encoder, whose language projection (`ObservationEncoder.lang`, 384 -> 32) is frozen in stage
two. With this option the transition model reads the sentence embedding through a projection
of its own (`transition.lang`, the same shape, started as a copy of the base's and trained with
it), in place of the base's: the base is unchanged, and a new Diff-Control predicts exactly
what one without the option does until it trains. False (the default) is the paper's.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from policy.augment import blind_rows
from policy.config import PolicyConfig
from policy.controlnet import ControlNet1D
from policy.diffusion_policy import DiffusionOptions, DiffusionPolicy
from policy.errors import ConfigError
from policy.unet import ControlResiduals

TRANSITION_WHEN = ("always", "blocked")


@dataclass
class DiffControlOptions(DiffusionOptions):
    """Diffusion Policy's settings plus Diff-Control's own.

    Attributes:
        blind_transition_prob: chance that a window, while the transition model trains, gets
            the blocked view (a frame the batch holds with ``occluded`` True) in place of its
            own frame. 0 is the paper's training; batches without a blocked frame are left as
            they are.
        prev_noise: standard deviation of the Gaussian noise added to the previous window,
            in normalised units, while the transition model trains; 0 for none (the paper).
        lang_noise: standard deviation of the Gaussian noise added to each value of the
            sentence embedding (then scaled back to its length) while the transition model
            trains; 0 for none (the paper).
        align_previous: the transition model also reads the previous window moved h steps
            earlier, in line with the window it conditions (`policy.controlnet.AlignedPrevious`);
            False reads it as the paper does.
        own_language: the transition model reads the instruction through a trainable language
            projection of its own (started as a copy of the base's) instead of the base's frozen
            one; False reads it as the paper does. Needs an instruction (lang_dim).
        paraphrase_weight: with own_language, the weight of a loss that asks that projection
            to read two phrasings of the same meaning (a batch's ``lang`` and ``lang_alt``)
            alike (`paraphrase_spread`); 0 for none.
        transition_when: "always" (the paper) conditions every window on the previous one;
            "blocked" only windows whose frame is the blocked view (`DiffControlPolicy.sees`),
            the others come from the base alone. Needs a camera and a `blocked_view`.
        blocked_distance: "blocked" means a mean absolute difference from `blocked_view`
            below this, in [0, 1] pixel units (how far a dataset's blocked and clear frames
            lie from the view: `scripts/gate_transition.py` prints it).
    """

    blind_transition_prob: float = 0.0
    prev_noise: float = 0.0
    align_previous: bool = False
    lang_noise: float = 0.0
    own_language: bool = False
    paraphrase_weight: float = 0.0
    transition_when: str = "always"
    blocked_distance: float = 0.1

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.transition_when not in TRANSITION_WHEN:
            raise ConfigError(
                f"`transition_when` should be one of {', '.join(TRANSITION_WHEN)}. "
                f"Got transition_when={self.transition_when!r}."
            )
        if not 0.0 < self.blocked_distance < 1.0:
            raise ConfigError(
                f"`blocked_distance` should be in (0, 1). Got blocked_distance={self.blocked_distance}."
            )
        if not 0.0 <= self.blind_transition_prob < 1.0:
            raise ConfigError(
                "`blind_transition_prob` should be in [0, 1). "
                f"Got blind_transition_prob={self.blind_transition_prob}."
            )
        if not 0.0 <= self.prev_noise < 1.0:
            raise ConfigError(
                f"`prev_noise` should be in [0, 1). Got prev_noise={self.prev_noise}."
            )
        if not 0.0 <= self.lang_noise < 1.0:
            raise ConfigError(
                f"`lang_noise` should be in [0, 1). Got lang_noise={self.lang_noise}."
            )
        if self.paraphrase_weight < 0 or (self.paraphrase_weight > 0 and not self.own_language):
            raise ConfigError(
                "`paraphrase_weight` should be 0, or positive with own_language. "
                f"Got paraphrase_weight={self.paraphrase_weight}, own_language={self.own_language}."
            )


class DiffControlPolicy(DiffusionPolicy):
    """Base diffusion policy + transition model; see the module docstring."""

    uses_history = True
    options_class = DiffControlOptions

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__(config)
        if self.options.align_previous and config.execution_horizon >= config.window:
            raise ConfigError(
                "align_previous needs an execution horizon below the window (the previous and "
                f"the next window share W - h actions); got W={config.window}, "
                f"h={config.execution_horizon}."
            )
        shift = config.execution_horizon if self.options.align_previous else 0
        self.transition = ControlNet1D(self.unet, config.action_dim, align_shift=shift)
        if self.options.own_language:
            if config.lang_dim is None:
                raise ConfigError("own_language needs a task with an instruction (lang_dim).")
            # registered inside the transition model: trained with it, frozen with nothing else
            # (from_base copies the trained base's projection into it; a checkpoint loads its own)
            self.transition.add_module(
                "lang", torch.nn.Linear(config.lang_dim, config.lang_features)
            )
        if self.options.transition_when == "blocked":
            if config.image_size is None:
                raise ConfigError('transition_when="blocked" needs a camera (image_size).')
            size = config.image_size
            # set by `set_blocked_view` (training, or scripts/gate_transition.py); all zeros
            # until then, which `previous_for` refuses
            self.register_buffer("blocked_view", torch.zeros(3, size, size))
        self.freeze_base()

    @classmethod
    def from_base(
        cls, base: DiffusionPolicy, execution_horizon: int | None = None, **options
    ) -> DiffControlPolicy:
        """Diff-Control for a trained base: its weights, statistics and a fresh copy of them.

        `execution_horizon`: h, if not the base's (the previous window's offset).
        `options` are `DiffControlOptions` fields of its own (e.g. blind_transition_prob).
        The result predicts exactly the base's noise until the transition model is trained.
        """
        data = base.config.to_dict()
        data["method"] = "diff_control"
        if execution_horizon is not None:
            data["execution_horizon"] = execution_horizon
        data["method_options"] = {**data["method_options"], **options}
        cfg = PolicyConfig.from_dict(data)
        policy = cls(cfg)
        missing, unexpected = policy.load_state_dict(base.state_dict(), strict=False)
        assert not unexpected and all(
            k.startswith("transition.") or k == "blocked_view" for k in missing
        )
        policy.transition.copy_from_base(policy.unet)
        if policy.options.own_language:
            policy.transition.lang.load_state_dict(policy.obs_encoder.lang.state_dict())
        policy.freeze_base()
        return policy

    def with_transition_when(
        self, when: str, blocked_distance: float | None = None
    ) -> DiffControlPolicy:
        """A copy with `transition_when` set to `when` (and `blocked_distance`, if given): the
        same weights, statistics and mode. A gated copy keeps this policy's blocked view if it
        has one; otherwise its view is still to be set (`set_blocked_view`)."""
        data = self.config.to_dict()
        options = {**data["method_options"], "transition_when": when}
        if blocked_distance is not None:
            options["blocked_distance"] = blocked_distance
        data["method_options"] = options
        out = type(self)(PolicyConfig.from_dict(data))
        weights = {k: v for k, v in self.state_dict().items() if k != "blocked_view"}
        if when == "blocked":
            weights["blocked_view"] = getattr(self, "blocked_view", out.blocked_view)
        out.load_state_dict(weights)
        out.load_normalizer_stats(self.normalizer_stats())
        out.checkpoint_meta = getattr(self, "checkpoint_meta", {})
        return out.to(next(self.parameters()).device).train(self.training)

    def ungated(self) -> DiffControlPolicy:
        """This policy with the transition model on every window (`transition_when="always"`,
        the paper's), the same weights; itself if it is not gated."""
        if self.options.transition_when == "always":
            return self
        return self.with_transition_when("always")

    def set_blocked_view(self, frames: torch.Tensor) -> None:
        """Store the blocked view that `transition_when="blocked"` compares frames with: the
        mean of `frames`, (K, 3, H, H) in [0, 1] (`policy.augment.blocked_frames`), K >= 1."""
        if self.options.transition_when != "blocked":
            raise ConfigError('set_blocked_view is for transition_when="blocked".')
        frames = torch.as_tensor(frames)
        if frames.ndim != 4 or tuple(frames.shape[1:]) != tuple(self.blocked_view.shape):
            raise ConfigError(
                f"Blocked frames should have shape (K, {', '.join(map(str, self.blocked_view.shape))}). "
                f"Got {tuple(frames.shape)}."
            )
        if len(frames) == 0 or not torch.isfinite(frames).all():
            raise ConfigError("set_blocked_view needs at least one finite blocked frame.")
        self.blocked_view.copy_(frames.float().mean(0).to(self.blocked_view))

    def sees(self, image: torch.Tensor) -> torch.Tensor:
        """(B,) bool: whether each (B, 3, H, H) frame in [0, 1] is not the blocked view."""
        view = self.blocked_view.float()
        if not view.any():
            raise ConfigError(
                "This Diff-Control uses its transition model only where the camera is blocked "
                '(transition_when="blocked") but holds no blocked view; build it with '
                "scripts/gate_transition.py or train it with --transition-when blocked."
            )
        distance = (image.float() - view).abs().mean(dim=(1, 2, 3))
        return distance >= self.options.blocked_distance

    def previous_for(
        self, obs: dict[str, torch.Tensor], prev_action: torch.Tensor | None
    ) -> torch.Tensor | None:
        """The previous window to condition on: `prev_action` (the paper), or with
        `transition_when="blocked"` None where every frame of the batch sees (the base alone).
        A batch must be all blocked or all clear."""
        if prev_action is None or self.options.transition_when == "always":
            return prev_action
        sees = self.sees(obs["image"])
        if bool(sees.all()):
            return None
        if bool(sees.any()):
            raise ConfigError(
                'A Diff-Control with transition_when="blocked" samples a batch whose frames are '
                "all blocked or all clear; split the batch."
            )
        return prev_action

    def sample(
        self,
        obs: dict[str, torch.Tensor],
        num_samples: int = 1,
        prev_action: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        steps: int | None = None,
        sampler: str | None = None,
    ) -> torch.Tensor:
        """As `DiffusionPolicy.sample`, with the previous window of `previous_for`."""
        if prev_action is not None:
            self.check_batch(obs, need_action=False)
            prev_action = self.previous_for(obs, prev_action)
        return super().sample(obs, num_samples, prev_action, generator, steps, sampler)

    def freeze_base(self) -> None:
        """requires_grad off for everything but the transition model."""
        for name, param in self.named_parameters():
            param.requires_grad_(name.startswith("transition."))

    def trainable_parameters(self) -> list[torch.nn.Parameter]:
        return list(self.transition.parameters())

    #: the base's target head, if any, is frozen with its encoder in stage two
    trains_target_head = False

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        if self.training:
            batch = blind_rows(batch, self.options.blind_transition_prob)
            if self.options.prev_noise > 0 and "prev_action" in batch:
                prev = self.action_normalizer.normalize(batch["prev_action"])
                prev = prev + self.options.prev_noise * torch.randn_like(prev)
                batch = {**batch, "prev_action": self.action_normalizer.unnormalize(prev)}
            if self.options.lang_noise > 0 and "lang" in batch:
                lang = batch["lang"]
                noisy = lang + self.options.lang_noise * torch.randn_like(lang)
                scale = lang.norm(dim=-1, keepdim=True) / noisy.norm(dim=-1, keepdim=True)
                batch = {**batch, "lang": noisy * scale}
        loss = super().compute_loss(batch)
        if self.training and self.options.paraphrase_weight > 0 and "lang_alt" in batch:
            loss = loss + self.options.paraphrase_weight * self.paraphrase_spread(batch)
        return loss

    def paraphrase_spread(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """How far apart the transition model's projection puts two phrasings of one meaning
        (``lang``, ``lang_alt``), over how far apart it puts the batch's phrasings in general
        (each against another row's): scale-free, so that shrinking the projection does not
        lower it. The loss of `paraphrase_weight`."""
        read = self.transition.lang
        a, b = read(batch["lang"]), read(batch["lang_alt"])
        other = a.roll(1, dims=0)
        return ((a - b) ** 2).mean() / (((a - other) ** 2).mean() + 1e-8)

    def encode_obs(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, obs_dim) features; with `own_language`, (B, obs_dim + lang_features): the base's
        features followed by the transition model's own reading of the instruction."""
        feature = super().encode_obs(obs)
        if not self.options.own_language:
            return feature
        return torch.cat([feature, self.transition.lang(obs["lang"])], dim=-1)

    def predict_noise(
        self,
        sample: torch.Tensor,
        timestep: torch.Tensor,
        obs_feature: torch.Tensor,
        prev_norm: torch.Tensor | None = None,
    ) -> torch.Tensor:
        if not self.options.own_language:
            return super().predict_noise(sample, timestep, obs_feature, prev_norm)
        # The language features are the last slice of the encoder's output; the transition
        # model's FiLM vector has its own reading there, the base's keeps the base's.
        n_obs, n_lang = self.obs_encoder.out_dim, self.config.lang_features
        base_feature = obs_feature[:, :n_obs]
        own_feature = torch.cat([obs_feature[:, : n_obs - n_lang], obs_feature[:, n_obs:]], -1)
        cond = self.unet.condition(timestep, base_feature)
        own_cond = self.unet.condition(timestep, own_feature) if prev_norm is not None else None
        control = self.control(sample, own_cond, prev_norm)
        return self.unet(sample, timestep, base_feature, control, cond=cond)

    def control(
        self,
        sample: torch.Tensor,
        cond: torch.Tensor,
        prev_norm: torch.Tensor | None,
    ) -> ControlResiduals | None:
        if prev_norm is None:
            return None
        return self.transition(sample, prev_norm, cond)


def _sample_as_gated(
    policy: DiffControlPolicy,
    obs: dict[str, torch.Tensor],
    prev: torch.Tensor,
    generator: torch.Generator,
) -> torch.Tensor:
    """(B, W, A): one window per row, as the policy samples it in its loop. A gated policy
    (`transition_when="blocked"`) samples a batch's clear rows with its base alone and its
    blocked rows with the previous window, each part from the same generator in turn."""
    if policy.options.transition_when != "blocked":
        return policy.sample(obs, prev_action=prev, generator=generator)[:, 0]
    sees = policy.sees(obs["image"])
    out = torch.empty(prev.shape, dtype=prev.dtype, device=prev.device)
    for rows, previous in ((sees, None), (~sees, prev)):
        if rows.any():
            part = {k: v[rows] for k, v in obs.items()}
            prev_part = None if previous is None else previous[rows]
            out[rows] = policy.sample(part, prev_action=prev_part, generator=generator)[:, 0]
    return out


@torch.no_grad()
def own_previous_windows(
    policy: DiffControlPolicy,
    dataset,
    batch_size: int = 256,
    seed: int = 0,
    progress=None,
) -> torch.Tensor:
    """The previous window `policy` itself would have handed each training window.

    For the window at step t of a demonstration, this is the window `policy` samples at step
    t - h from that step's recorded observation and recorded previous window (one step of its
    closed loop, on the demonstration's path): what conditions the next window when the policy
    runs, rather than what the expert did. Rows whose step t - h lies before the episode start
    keep the recorded previous window (the episode's first action, padded): no step of the
    loop precedes them. Frames are the recorded ones (no augmentation).

    Args:
        policy: a Diff-Control policy with the dataset's W and h (in eval mode here).
        dataset: a `policy.dataset.WindowDataset`.
        seed: the sampling noise's generator seed, so the windows are reproducible.
        progress: called with the number of positions done after each chunk, or None.

    Returns:
        (len(dataset), W, A) raw actions, for `WindowDataset.use_own_previous`.
    """
    cfg = policy.config
    if (cfg.window, cfg.execution_horizon) != (dataset.window, dataset.execution_horizon):
        raise ConfigError(
            f"The policy plans W={cfg.window}, h={cfg.execution_horizon}; the dataset's windows "
            f"are W={dataset.window}, h={dataset.execution_horizon}."
        )
    was_training = policy.training
    policy.eval()
    device = next(policy.parameters()).device
    positions = torch.arange(len(dataset))
    out = torch.empty((len(dataset), cfg.window, cfg.action_dim))
    try:
        for i in range(0, len(dataset), batch_size):
            chunk = positions[i : i + batch_size]
            step, inside = dataset.previous_step(chunk)
            batch = dataset.batch_at(step)
            recorded = dataset.previous_at(dataset.indices[chunk])
            obs = {k: v.to(device) for k, v in batch.items() if k not in ("action",)}
            prev = obs.pop("prev_action")
            noise = torch.Generator().manual_seed(seed * 1_000_003 + i)
            sampled = _sample_as_gated(policy, obs, prev, noise).cpu()
            out[chunk] = torch.where(inside[:, None, None], sampled, recorded)
            if progress is not None:
                progress(min(i + batch_size, len(dataset)))
    finally:
        policy.train(was_training)
    return out
