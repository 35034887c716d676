"""ModAttn, "Modularity through Attention" (Zhou et al., CoRL 2022), as a window regressor.

The network is a set of sub-modules that exist only as learned query slots. Perception
becomes tokens: one per cell of the ResNet's feature map (with its 2-D position appended),
one for the language embedding and one for the proprioception (the end-effector pose).
Stacked multi-head attention layers let the slots read those tokens and each other: in every
layer the slots are the queries and [slots, perception tokens] the keys and values, and a
token-type ("segment") embedding tells the layers which token is which. Sub-module outputs
are read from their slots and supervised where simulation knows the answer:

- ``target``: the target's position (the duck centre / the drum-head centre),
- ``ee``: the end-effector position,
- ``displacement``: target minus end effector,
- ``action``: the whole normalised action window (W x A), the policy's output.

As in the original, the position slots are read after `aux_layer` layers and the action slot
after all `num_layers`, so the action module sits above the position modules in the
hierarchy. The auxiliary terms use ``batch["target_pos"]`` and ``batch["ee_pos"]`` (B, 3)
when present and are skipped when absent. Positions are normalised with the action
normaliser's x, y, z statistics: the actions are end-effector positions in the same world
frame, so the targets fall in about the same range.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from policy.base import Policy
from policy.config import PolicyConfig, options_from_dict
from policy.errors import ConfigError
from policy.image_bc import _fraction, _positive_int, repeat_window
from policy.vision import ResNet18GN

#: Sub-module slots, in order. Position slots predict 3 values, the action slot the window.
SLOTS = ("target", "displacement", "ee", "action")
#: Token types for the segment embedding: one per slot, then image, proprioception, language.
_SEGMENTS = SLOTS + ("image", "proprio", "lang")


@dataclass
class ModAttnOptions:
    """Settings of ModAttn (`PolicyConfig.method_options`).

    Attributes:
        embed_dim: size of every token and slot.
        num_heads: attention heads (must divide embed_dim).
        num_layers: stacked attention layers.
        aux_layer: after how many layers the position slots are read (1..num_layers); the
            action slot is always read after the last.
        ffn_dim: hidden size of the feed-forward part of each layer.
        token_stage: ResNet stages built before the map becomes tokens: 3 gives
            (H/16)^2 tokens (36 at 96 px), 4 the full ResNet-18 with (H/32)^2 (9 at 96 px).
        hidden_dim: hidden size of the read-out heads.
        dropout: dropout inside the attention layers.
        aux_weight: weight of the auxiliary position losses (0 turns them off).
        huber_delta: Huber threshold of the action loss in normalised units.
    """

    embed_dim: int = 128
    num_heads: int = 4
    num_layers: int = 4
    aux_layer: int = 3
    ffn_dim: int = 256
    token_stage: int = 3
    hidden_dim: int = 256
    dropout: float = 0.0
    aux_weight: float = 1.0
    huber_delta: float = 0.1

    def __post_init__(self) -> None:
        for name in ("embed_dim", "num_heads", "num_layers", "aux_layer", "ffn_dim", "hidden_dim"):
            _positive_int(self, name)
        if self.embed_dim % self.num_heads:
            raise ConfigError(
                f"`num_heads` should divide `embed_dim`. Got embed_dim={self.embed_dim}, "
                f"num_heads={self.num_heads}."
            )
        if self.aux_layer > self.num_layers:
            raise ConfigError(
                f"`aux_layer` should be between 1 and num_layers={self.num_layers}. "
                f"Got aux_layer={self.aux_layer}."
            )
        if self.token_stage not in (2, 3, 4):
            raise ConfigError(
                f"`token_stage` should be 2, 3 or 4. Got token_stage={self.token_stage!r}."
            )
        _fraction(self, "dropout")
        if isinstance(self.aux_weight, bool) or not self.aux_weight >= 0:
            raise ConfigError(f"`aux_weight` should be >= 0. Got aux_weight={self.aux_weight!r}.")
        if not self.huber_delta > 0:
            raise ConfigError(f"`huber_delta` should be > 0. Got huber_delta={self.huber_delta!r}.")


class SlotAttentionLayer(nn.Module):
    """Slots attend over [slots, perception tokens]; pre-norm attention and feed-forward.

    Args:
        dim: token size. heads: attention heads. ffn_dim: feed-forward hidden size.
    """

    def __init__(self, dim: int, heads: int, ffn_dim: int, dropout: float) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.norm_ffn = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(
            nn.Linear(dim, ffn_dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(ffn_dim, dim)
        )

    def forward(
        self, slots: torch.Tensor, tokens: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """slots (B, K, D), tokens (B, T, D) -> new slots (B, K, D), attention (B, K, K+T)."""
        q = self.norm_q(slots)
        kv = self.norm_kv(torch.cat([slots, tokens], dim=1))
        attended, weights = self.attn(q, kv, kv, need_weights=True)
        slots = slots + attended
        return slots + self.ffn(self.norm_ffn(slots)), weights


class ModAttnPolicy(Policy):
    """Zhou et al.'s modular attention policy: sub-module query slots over perception tokens."""

    options_class = ModAttnOptions

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__(config)
        if config.image_size is None:
            raise ConfigError(
                "Method 'modattn' needs a camera image (its sub-modules attend over image "
                "tokens); set image_size. The cosine toy has no image."
            )
        if config.action_dim < 3:
            raise ConfigError(
                "Method 'modattn' predicts 3-D positions in the action's frame, so the action "
                f"needs x, y, z first. Got action_dim={config.action_dim}."
            )
        self.options: ModAttnOptions = options_from_dict(
            self.options_class, config.method_options, config.method
        )
        opts = self.options
        dim = opts.embed_dim
        self.vision = ResNet18GN(width=config.vision_width, out_dim=None, stages=opts.token_stage)
        side = self.vision.feature_size(config.image_size)
        # 2-D position of every feature-map cell in [-1, 1], appended to its channels as in
        # the original (which appended the raw row and column indices).
        ys, xs = torch.meshgrid(
            torch.linspace(-1, 1, side), torch.linspace(-1, 1, side), indexing="ij"
        )
        self.register_buffer("grid", torch.stack([xs, ys], dim=-1).reshape(-1, 2), persistent=False)
        self.image_tokens = nn.Sequential(
            nn.Linear(self.vision.feature_channels + 2, dim), nn.ReLU(), nn.Linear(dim, dim)
        )
        self.lang_token = nn.Linear(config.lang_dim, dim) if config.lang_dim else None
        self.proprio_token = (
            nn.Sequential(nn.Linear(config.state_dim, dim), nn.ReLU(), nn.Linear(dim, dim))
            if config.state_dim > 0
            else None
        )
        self.slots = nn.Parameter(torch.randn(len(SLOTS), dim) * 0.02)
        self.segments = nn.Embedding(len(_SEGMENTS), dim)
        self.layers = nn.ModuleList(
            SlotAttentionLayer(dim, opts.num_heads, opts.ffn_dim, opts.dropout)
            for _ in range(opts.num_layers)
        )
        self.norm_out = nn.LayerNorm(dim)
        self.heads = nn.ModuleDict(
            {name: _head(dim, opts.hidden_dim, 3) for name in SLOTS if name != "action"}
        )
        self.heads["action"] = _head(dim, opts.hidden_dim, config.window * config.action_dim)

    # ---- the network ----------------------------------------------------------------
    def _tokens(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Perception tokens (B, T, D): image cells, then proprioception, then language."""
        features = self.vision.spatial_features(obs["image"].float())
        batch_size = features.shape[0]
        cells = features.flatten(2).transpose(1, 2)  # (B, h*w, C)
        grid = self.grid.unsqueeze(0).expand(batch_size, -1, -1)
        tokens = [self.image_tokens(torch.cat([cells, grid], dim=-1)) + self._segment("image")]
        if self.proprio_token is not None:
            state = self.state_normalizer.normalize(obs["state"].float())
            tokens.append((self.proprio_token(state) + self._segment("proprio")).unsqueeze(1))
        if self.lang_token is not None:
            lang = obs["lang"].float()
            tokens.append((self.lang_token(lang) + self._segment("lang")).unsqueeze(1))
        return torch.cat(tokens, dim=1)

    def _segment(self, name: str) -> torch.Tensor:
        return self.segments.weight[_SEGMENTS.index(name)]

    def forward_modules(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Every sub-module's output, normalised.

        Args:
            obs: `image` (B, 3, H, H) in [0, 1], `state` (B, S), `lang` (B, L) as configured.

        Returns:
            "target", "displacement", "ee": (B, 3) normalised positions; "action": (B, W, A)
            normalised window (not clipped); "attention": (B, K, K+T) the last layer's
            attention of the K slots over slots and tokens.
        """
        batch_size = self.check_batch(obs, need_action=False)
        tokens = self._tokens(obs)
        slot_ids = self.segments.weight[: len(SLOTS)]
        slots = (self.slots + slot_ids).unsqueeze(0).expand(batch_size, -1, -1)
        out: dict[str, torch.Tensor] = {}
        for depth, layer in enumerate(self.layers, start=1):
            slots, weights = layer(slots, tokens)
            if depth == self.options.aux_layer:
                read = self.norm_out(slots)
                for i, name in enumerate(SLOTS[:-1]):
                    out[name] = self.heads[name](read[:, i])
        read = self.norm_out(slots)
        action = self.heads["action"](read[:, SLOTS.index("action")])
        out["action"] = action.view(batch_size, self.config.window, self.config.action_dim)
        out["attention"] = weights
        return out

    # ---- the surface ----------------------------------------------------------------
    def loss_terms(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Each loss term (unweighted): "action" always; "target", "ee", "displacement" only
        when the batch has the labels they need."""
        batch_size = self.check_batch(batch, need_action=True)
        labels = {}
        for key in ("target_pos", "ee_pos"):
            value = self.position_labels(batch, key, batch_size)
            if value is not None:
                labels[key] = value
        out = self.forward_modules(batch)
        target = self.action_normalizer.normalize(batch["action"].float())
        terms = {"action": F.huber_loss(out["action"], target, delta=self.options.huber_delta)}
        if "target_pos" in labels:
            terms["target"] = F.mse_loss(out["target"], labels["target_pos"])
        if "ee_pos" in labels:
            terms["ee"] = F.mse_loss(out["ee"], labels["ee_pos"])
        if len(labels) == 2:
            displacement = labels["target_pos"] - labels["ee_pos"]
            terms["displacement"] = F.mse_loss(out["displacement"], displacement)
        # Heads without labels still join the graph (with zero gradient) so that
        # DistributedDataParallel finds every parameter used in every step.
        unused = [out[name].sum() for name in SLOTS[:-1] if name not in terms]
        if unused:
            terms["action"] = terms["action"] + 0.0 * torch.stack(unused).sum()
        return terms

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Huber loss on the window plus aux_weight x the MSE of each supervised position."""
        terms = self.loss_terms(batch)
        aux = [value for name, value in terms.items() if name != "action"]
        loss = terms["action"]
        if aux:  # even with aux_weight 0, so that DDP sees the heads used
            loss = loss + self.options.aux_weight * torch.stack(aux).sum()
        return loss

    @torch.no_grad()
    def sample(
        self,
        obs: dict[str, torch.Tensor],
        num_samples: int = 1,
        prev_action: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """(B, N, W, A) raw units: the action slot's window, repeated N times.

        Deterministic and stateless: `prev_action` and `generator` are ignored.
        """
        return repeat_window(self, self.forward_modules(obs)["action"], num_samples)


def _head(dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim))
