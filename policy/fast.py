"""A fast inference path for the diffusion methods, with the same windows as `sample`.

A denoising step of the shipped networks is about 10 MFLOP spread over ~150 small operators,
so at batch 1 the time goes to framework overhead per operator, not to arithmetic. This module
restructures the work so that per window there is as little of it as possible:

- Everything that does not depend on the noisy sample is computed once per window: the
  observation features, every residual block's FiLM scale and bias for every denoising step
  (one matrix product per block for all steps), and the transition model's encoding of the
  previous window.
- Diff-Control's transition model runs in the same operators as the base: its down path and
  middle block are copies of the base's, so the two are stacked channel-wise and run as grouped
  convolutions (groups=2). GroupNorm groups never straddle the two halves, so this is exact.
  Its zero convolutions are folded into one 1x1 convolution that also adds the base's skip.
- The scheduler (diffusers' DDIM or DDPM, still the reference) is read once into per-step
  coefficients, so a step is x0 = clip(a x - b eps), x <- c x0 + d x + e eps + s noise.

`LeanDenoiser` is that network as a plain torch module. `FastSampler` runs it with a backend:
"native" (each step one call into C compiled once per machine, `policy/native.py`; the
observation encoder in onnxruntime), "onnxruntime" (the network exported to ONNX once per
policy and cached on disk; a step is a few hundred of its operators) or "torch" (the same
restructured network in eager torch). `make_fast` picks the first that works, in that order,
and says once when it has to fall back.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import subprocess
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from policy.errors import ConfigError

# ---------------------------------------------------------------------------------------
# The scheduler, read into coefficients


@dataclass
class StepTable:
    """Per-step coefficients of a diffusers DDIM/DDPM schedule (S steps).

    timesteps: (S,) int64 diffusion steps, in the order they are run.
    coef: (S, 6) float32 rows (a, b, c, d, e, s):
        x0 = clamp(a * x - b * eps, -1, 1);  x_prev = c * x0 + d * x + e * eps + s * noise.
    noisy: (S,) bool, whether the step draws fresh noise (DDPM with t > 0).
    """

    timesteps: torch.Tensor
    coef: torch.Tensor
    noisy: list[bool]


def step_table(scheduler, sampler: str) -> StepTable:
    """Read a scheduler whose `set_timesteps` was called into a `StepTable`.

    The formulas are diffusers' own (DDIMScheduler.step with eta=0 and DDPMScheduler.step with
    its fixed_small variance), evaluated in float32 as diffusers does.
    """
    acp = scheduler.alphas_cumprod
    one = torch.tensor(1.0)
    rows, noisy = [], []
    for t in scheduler.timesteps.tolist():
        if sampler == "ddim":
            prev_t = t - scheduler.config.num_train_timesteps // scheduler.num_inference_steps
            a_prev = acp[prev_t] if prev_t >= 0 else scheduler.final_alpha_cumprod
        else:
            prev_t = int(scheduler.previous_timestep(t))
            a_prev = acp[prev_t] if prev_t >= 0 else one
        a_t = acp[t]
        beta_t = 1 - a_t
        a, b = 1 / a_t**0.5, beta_t**0.5 / a_t**0.5
        if sampler == "ddim":
            c, d, e, s = a_prev**0.5, 0.0 * one, (1 - a_prev) ** 0.5, 0.0 * one
            noisy.append(False)
        else:
            cur_alpha = a_t / a_prev
            cur_beta = 1 - cur_alpha
            c = a_prev**0.5 * cur_beta / beta_t
            d = cur_alpha**0.5 * (1 - a_prev) / beta_t
            e = 0.0 * one
            s = scheduler._get_variance(t) ** 0.5 if t > 0 else 0.0 * one
            noisy.append(t > 0)
        rows.append(
            torch.stack([torch.as_tensor(v, dtype=torch.float32) for v in (a, b, c, d, e, s)])
        )
    return StepTable(scheduler.timesteps.to(torch.long), torch.stack(rows), noisy)


def scheduler_update(
    x: torch.Tensor, eps: torch.Tensor, coef: torch.Tensor, noise: torch.Tensor
) -> torch.Tensor:
    """One scheduler step from a `StepTable` row coef (6,)."""
    x0 = (coef[0] * x - coef[1] * eps).clamp(-1.0, 1.0)
    return coef[2] * x0 + coef[3] * x + coef[4] * eps + coef[5] * noise


# ---------------------------------------------------------------------------------------
# The restructured network


#: True while a graph is exported for onnxruntime (`_onnx_layout`): the network then runs on
#: (B, C, 1, T) tensors and traces into the forms onnxruntime's CPU provider runs fastest
#: (docs/bench.md): every Conv1d as a Conv2d of height 1, every GroupNorm as one
#: LayerNormalization over (C / G) x T rows (no Shape operators for the batch). Eager torch
#: keeps the plain (B, C, T) forms.
_ONNX_LAYOUT = False


@contextlib.contextmanager
def _onnx_layout():
    global _ONNX_LAYOUT
    before, _ONNX_LAYOUT = _ONNX_LAYOUT, True
    try:
        yield
    finally:
        _ONNX_LAYOUT = before


class _Conv(nn.Module):
    """Conv1d weights of one or more stacked branches (groups = branches)."""

    def __init__(self, convs: list[nn.Conv1d]) -> None:
        super().__init__()
        first = convs[0]
        self.weight = nn.Parameter(torch.cat([c.weight.detach() for c in convs]), False)
        self.bias = nn.Parameter(torch.cat([c.bias.detach() for c in convs]), False)
        self.stride, self.padding, self.groups = first.stride, first.padding, len(convs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if _ONNX_LAYOUT:  # x (B, C, 1, T)
            return _conv_2d(x, self.weight, self.bias, self.stride, self.padding, self.groups)
        return F.conv1d(x, self.weight, self.bias, self.stride, self.padding, 1, self.groups)


def _conv_2d(x, weight, bias, stride, padding, groups=1) -> torch.Tensor:
    """A Conv1d's weights applied to (B, C, 1, T) as a height-1 Conv2d."""
    return F.conv2d(x, weight[:, :, None, :], bias, (1, stride[0]), (0, padding[0]), 1, groups)


def _module_2d(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """A torch Conv1d / ConvTranspose1d / Identity of the U-Net applied to (B, C, 1, T)."""
    if isinstance(module, nn.ConvTranspose1d):
        return F.conv_transpose2d(
            x,
            module.weight[:, :, None, :],
            module.bias,
            (1, module.stride[0]),
            (0, module.padding[0]),
            (0, module.output_padding[0]),
            module.groups,
        )
    if isinstance(module, nn.Conv1d):
        return _conv_2d(x, module.weight, module.bias, module.stride, module.padding, module.groups)
    return module(x)


class _Norm(nn.Module):
    """GroupNorm of stacked branches: branches * groups groups over the stacked channels."""

    def __init__(self, norms: list[nn.GroupNorm]) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.cat([n.weight.detach() for n in norms]), False)
        self.bias = nn.Parameter(torch.cat([n.bias.detach() for n in norms]), False)
        self.groups = norms[0].num_groups * len(norms)
        self.eps = norms[0].eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if _ONNX_LAYOUT:  # x (B, C, 1, T)
            # The same statistics: each (sample, group) row of C / G channels x T steps, as one
            # LayerNormalization over (B, G, row); the affine is applied to those rows with
            # (G, row) tables, which onnxruntime runs faster than a per-channel broadcast over
            # (B, C, 1, T) (docs/bench.md).
            c, g, t = int(self.weight.numel()), self.groups, int(x.shape[-1])
            row = (c // g) * t
            y = F.layer_norm(x.reshape(-1, g, row), (row,), eps=self.eps)
            scale, shift = (_rows(v, g, t) for v in (self.weight, self.bias))
            return (y * scale + shift).reshape(-1, c, 1, t)
        return F.group_norm(x, self.groups, self.weight, self.bias, self.eps)


def _rows(per_channel: torch.Tensor, groups: int, t: int) -> torch.Tensor:
    """(C,) -> (G, C / G * T): each channel's value repeated over the T steps of its group's
    row; made from plain numbers, so a trace records it as one constant."""
    rows = per_channel.detach().reshape(groups, -1, 1).expand(-1, -1, t).reshape(groups, -1)
    return torch.tensor(rows.tolist(), dtype=torch.float32)


class _ConvBlock(nn.Module):
    """`policy.unet.Conv1dBlock` (Conv1d -> GroupNorm -> Mish) of stacked branches."""

    def __init__(self, blocks: list) -> None:
        super().__init__()
        self.conv = _Conv([b.block[0] for b in blocks])
        self.norm = _Norm([b.block[1] for b in blocks])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _mish(self.norm(self.conv(x)))


def _mish(x: torch.Tensor) -> torch.Tensor:
    """Mish, x tanh(softplus(x)); in an exported graph written with a sigmoid.

    onnxruntime's Softplus is slower on these tensors than the six operators that replace it
    (scripts/bench_graph_forms.py, docs/bench.md). With s = sigmoid(x) and p = s (2 - s) =
    1 - (1 - s)^2, tanh(softplus(x)) = p / (2 - p) exactly; every operand stays in [0, 2], so
    nothing overflows (within 2.1e-6 of float64 Mish for |x| <= 30, against 0.7e-6 for torch's
    float32 Mish). Eager torch keeps F.mish.
    """
    if not _ONNX_LAYOUT:
        return F.mish(x)
    s = torch.sigmoid(x)
    p = s * (2.0 - s)
    return x * p / (2.0 - p)


class _ResBlock(nn.Module):
    """`policy.unet.ConditionalResidualBlock1D` of stacked branches, FiLM given per call."""

    def __init__(self, blocks: list) -> None:
        super().__init__()
        first = blocks[0]
        self.film_scale = first.film_scale
        self.channels = first.c_out * len(blocks)
        self.conv1 = _ConvBlock([b.conv1 for b in blocks])
        self.conv2 = _ConvBlock([b.conv2 for b in blocks])
        self.residual = (
            _Conv([b.residual for b in blocks]) if isinstance(first.residual, nn.Conv1d) else None
        )
        #: the FiLM linear layers, read once per window by `LeanDenoiser.film_table`.
        self.films = [b.film[1] for b in blocks]

    @property
    def film_size(self) -> int:
        return self.channels * (2 if self.film_scale else 1)

    @property
    def film_pieces(self) -> list[int]:
        return [self.channels] * (2 if self.film_scale else 1)

    def film_weights(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The FiLM linears of all branches as one (film_size, cond_dim) weight and its bias,
        rows ordered [scales of all branches, biases of all branches]."""
        w = [lin.weight.detach() for lin in self.films]
        b = [lin.bias.detach() for lin in self.films]
        if self.film_scale:
            c = w[0].shape[0] // 2
            w = [x[:c] for x in w] + [x[c:] for x in w]
            b = [x[:c] for x in b] + [x[c:] for x in b]
        return torch.cat(w), torch.cat(b)

    def forward(self, x: torch.Tensor, film: list[torch.Tensor]) -> torch.Tensor:
        """x: (B, C_in, T); film: [scale, bias] or [bias], each (B, channels, 1)."""
        out = self.conv1(x)
        out = out * film[0] + film[1] if self.film_scale else out + film[0]
        out = self.conv2(out)
        return out + (x if self.residual is None else self.residual(x))


class LeanDenoiser(nn.Module):
    """A diffusion policy's noise prediction restructured for inference (see module docstring).

    Built from a `DiffusionPolicy`'s U-Net for windows (W, A), and for Diff-Control from its
    transition model too (`transition` given): then the down path and middle block run base and
    copy stacked (`stack`, one grouped convolution for both) or one after the other.
    The weights are copied: build it after loading, not during training.

    forward(x (B, W, A) normalised noisy window, film (B, film_size) this step's row of
    `film_table`, control (B, A, W) `control_input` or None) -> eps (B, W, A).
    """

    def __init__(
        self, unet, window: int, action_dim: int, transition=None, stack: bool = True
    ) -> None:
        super().__init__()
        self.window, self.action_dim = window, action_dim
        self.stacked = transition is not None and stack
        self.separate = transition is not None and not stack
        main = [unet, transition] if self.stacked else [unet]
        self.step_encoder = unet.step_encoder
        self.down, self.downsample = self._down_path(main)
        self.mid = self._mid(main)
        self.up = nn.ModuleList()
        self.upsample = nn.ModuleList()
        for block in unet.up:
            self.up.append(nn.ModuleList([_ResBlock([block["res1"]]), _ResBlock([block["res2"]])]))
            self.upsample.append(block["up"])
        self.final = nn.ModuleList([_ConvBlock([unet.final[0]])])
        self.final_conv = unet.final[1]
        self.merge = nn.ModuleList()
        self.prev_encoder = None
        blocks = [*self.down, self.mid, *self.up]
        if self.stacked:
            # base skip + zero_conv(copy's skip) as one 1x1 conv over the stacked channels:
            # weight [I | W_zero], bias b_zero. At initialisation W_zero = 0: exactly the base.
            for zero in [*transition.zero_skips, transition.zero_mid]:
                c = zero.weight.shape[0]
                w = torch.cat([torch.eye(c)[:, :, None], zero.weight.detach()], dim=1)
                conv = nn.Conv1d(2 * c, c, 1)
                conv.weight = nn.Parameter(w, False)
                conv.bias = nn.Parameter(zero.bias.detach().clone(), False)
                self.merge.append(conv)
        if self.separate:
            self.copy_down, self.copy_downsample = self._down_path([transition])
            self.copy_mid = self._mid([transition])
            self.merge.extend([*transition.zero_skips, transition.zero_mid])
            blocks += [*self.copy_down, self.copy_mid]
        if transition is not None:
            self.prev_encoder = transition.prev_encoder
        self.blocks = [b for pair in blocks for b in pair]
        self.film_size = sum(b.film_size for b in self.blocks)
        self.film_pieces = [n for b in self.blocks for n in b.film_pieces]
        weights = [blk.film_weights() for blk in self.blocks]
        self.register_buffer("film_weight", torch.cat([w for w, _ in weights]))
        self.register_buffer("film_bias", torch.cat([b for _, b in weights]))
        #: `film_table` in two parts: the steps' (per schedule, kept by its timesteps) and the
        #: features' weight, contiguous so that the product takes torch's fast path
        self._step_rows: dict[tuple, torch.Tensor] = {}
        self._step_dim = int(self.step_encoder[-1].out_features)
        self._obs_weight = self.film_weight[:, self._step_dim :].contiguous()
        self.requires_grad_(False)

    @staticmethod
    def _down_path(branches: list) -> tuple[nn.ModuleList, nn.ModuleList]:
        down, downsample = nn.ModuleList(), nn.ModuleList()
        for i, level in enumerate(branches[0].down):
            levels = [b.down[i] for b in branches]
            down.append(
                nn.ModuleList(
                    [_ResBlock([lv.res1 for lv in levels]), _ResBlock([lv.res2 for lv in levels])]
                )
            )
            is_conv = isinstance(level.down, nn.Conv1d)
            downsample.append(_Conv([lv.down for lv in levels]) if is_conv else nn.Identity())
        return down, downsample

    @staticmethod
    def _mid(branches: list) -> nn.ModuleList:
        return nn.ModuleList(
            [_ResBlock([b.mid.res1 for b in branches]), _ResBlock([b.mid.res2 for b in branches])]
        )

    @torch.no_grad()
    def film_table(self, timesteps: torch.Tensor, obs_feature: torch.Tensor) -> torch.Tensor:
        """(S,) steps and (B, obs_dim) features -> (S, B, film_size) FiLM rows of every block.

        Every block's FiLM linear reads mish(cond), cond = [step embedding, features], so
        all of them are one matrix product, and it splits into a part of the steps alone
        (computed once per schedule and kept) plus one of the features (once per window).
        """
        key = tuple(timesteps.tolist())
        steps = self._step_rows.get(key)
        if steps is None:
            emb = F.mish(self.step_encoder(timesteps))
            steps = F.linear(emb, self.film_weight[:, : self._step_dim], self.film_bias)
            self._step_rows[key] = steps
        obs = F.linear(F.mish(obs_feature), self._obs_weight)
        return steps[:, None, :] + obs[None, :, :]

    @torch.no_grad()
    def control_input(self, prev_norm: torch.Tensor) -> torch.Tensor:
        """(B, W, A) normalised previous window -> (B, A, W), what the copy adds to its input."""
        return self.prev_encoder(prev_norm.transpose(1, 2))

    def forward(
        self, x: torch.Tensor, film: torch.Tensor, control: torch.Tensor | None = None
    ) -> torch.Tensor:
        two_d = _ONNX_LAYOUT  # (B, C, 1, T) throughout (the exported graph)
        conv = _module_2d if two_d else (lambda module, t: module(t))
        h = x.transpose(1, 2)
        film = film[:, :, None]
        if two_d:
            h, film = h[:, :, None, :], film[..., None]
            control = None if control is None else control[:, :, None, :]
        inp = h
        if self.stacked:
            h = torch.cat([h, h + control], dim=1)
        # One split of the FiLM row for all blocks (one operator, not two per block).
        pieces = iter(torch.split(film, self.film_pieces, dim=1))
        films = {id(b): [next(pieces) for _ in b.film_pieces] for b in self.blocks}

        def block(blk: _ResBlock, inp: torch.Tensor) -> torch.Tensor:
            return blk(inp, films[id(blk)])

        def down_mid(h, down, downsample, mid):
            skips = []
            for (res1, res2), ds in zip(down, downsample, strict=True):
                h = block(res2, block(res1, h))
                skips.append(h)
                h = ds(h)
            return skips, block(mid[1], block(mid[0], h))

        skips, h = down_mid(h, self.down, self.downsample, self.mid)
        if self.stacked:
            skips = [conv(m, s) for m, s in zip(self.merge[:-1], skips, strict=True)]
            h = conv(self.merge[-1], h)
        if self.separate:
            copy_skips, copy_mid = down_mid(
                inp + control, self.copy_down, self.copy_downsample, self.copy_mid
            )
            merged = zip(self.merge[:-1], skips, copy_skips, strict=True)
            skips = [s + conv(m, c) for m, s, c in merged]
            h = h + conv(self.merge[-1], copy_mid)
        for (res1, res2), up in zip(self.up, self.upsample, strict=True):
            h = torch.cat([h, skips.pop()], dim=1)
            h = conv(up, block(res2, block(res1, h)))
        out = conv(self.final_conv, self.final[0](h))
        return (out[:, :, 0, :] if two_d else out).transpose(1, 2)


def step_inputs(net: LeanDenoiser, batch: int = 2) -> tuple[tuple, list[str]]:
    """Zero example inputs of a `LeanStep` of `net` and their graph names, for export: x, film,
    coef, noise, and control when `net` is Diff-Control's."""
    b, w, a = batch, net.window, net.action_dim
    args = (
        torch.zeros(b, w, a),
        torch.zeros(b, net.film_size),
        torch.zeros(6),
        torch.zeros(b, w, a),
    )
    names = ["x", "film", "coef", "noise"]
    if net.prev_encoder is not None:
        args, names = (*args, torch.zeros(b, a, w)), [*names, "control"]
    return args, names


class LeanStep(nn.Module):
    """One denoising step, network and scheduler update: what a backend runs S times."""

    def __init__(self, net: LeanDenoiser) -> None:
        super().__init__()
        self.net = net

    def forward(self, x, film, coef, noise, control=None):
        eps = self.net(x, film, control)
        return scheduler_update(x, eps, coef, noise)


# ---------------------------------------------------------------------------------------
# Backends


class LeanEncoder(nn.Module):
    """The observation encoder as a module of plain tensors, for export.

    forward(state_norm (B, S) or (B, 0), image (B, 3, H, H) in [0, 1] or (B, 0), lang (B, L) or
    (B, 0)) -> (B, obs_dim), what `ObservationEncoder` returns. The input checks stay in
    `FastSampler.sample`, before the call.
    """

    def __init__(self, encoder) -> None:
        super().__init__()
        self.encoder = encoder
        self.has_state = encoder.config.state_dim > 0

    def forward(self, state_norm, image, lang):
        enc = self.encoder
        parts = [state_norm] if self.has_state else []
        if enc.vision is not None:
            out = enc.vision.stem(image * 2.0 - 1.0)
            for block in enc.vision.blocks:
                out = block(out)
            parts.append(enc.vision.proj(out.mean(dim=(2, 3))))
        if enc.lang is not None:
            parts.append(enc.lang(lang))
        return torch.cat(parts, dim=-1)


def export_graph(module: nn.Module, args: tuple, names: list[str], target) -> None:
    """Export `module` called on `args` to ONNX (a path or a file object) in the fast path's
    layout (`_onnx_layout`), its inputs named `names`, every input of rank > 1 with a dynamic
    batch dimension, its output named "out"."""
    with warnings.catch_warnings(), _onnx_layout():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            args,
            target,
            input_names=names,
            output_names=["out"],
            dynamic_axes={n: {0: "batch"} for n, a in zip(names, args, strict=True) if a.ndim > 1},
            opset_version=17,
            dynamo=False,
        )


def ort_session(model, threads: int):
    """An onnxruntime CPU session of `model` (a path or serialized bytes) as the fast path runs
    its graphs: `threads` intra-op threads, sequential, worker threads that never spin."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    # Spinning worker threads are what collapses latency when other jobs share the cores.
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.log_severity_level = 3
    return ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])


class _OrtModule:
    """A module exported once to ONNX (cached on disk) and run by onnxruntime."""

    def __init__(self, module: nn.Module, args: tuple, names: list[str], path: Path, threads: int):
        import onnxruntime  # noqa: F401 - fail before exporting anything when it is missing

        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp")
            export_graph(module, args, names, str(tmp))
            os.replace(tmp, path)
        self.session = ort_session(str(path), threads)
        self.inputs = {i.name for i in self.session.get_inputs()}
        self.names = names

    def __call__(self, *tensors: torch.Tensor | None) -> torch.Tensor:
        tensors = tensors[: len(self.names)]  # the base's step is called with control=None
        feed = {n: t.numpy() for n, t in zip(self.names, tensors, strict=True) if n in self.inputs}
        return torch.from_numpy(self.session.run(None, feed)[0])


BACKENDS = ("auto", "native", "onnxruntime", "torch")
#: From this many windows per call the onnxruntime and torch backends hand the call to the
#: policy's own `sample`: at batch 32 torch's convolutions beat onnxruntime's and the
#: per-operator overhead that the restructured network saves is a small part of the time
#: (docs/bench.md). The native step shares each weight read among the samples and stays
#: faster than eager at every batch, so it has no such limit.
EAGER_FROM_WINDOWS = 32


def hands_to_eager(backend: str, windows: int) -> bool:
    """Whether a fast sampler of `backend` runs a call of `windows` windows eagerly."""
    return backend != "native" and windows >= EAGER_FROM_WINDOWS


#: bumped when the exported graphs change, so stale cached ones are not reused.
_GRAPH_VERSION = "4"
_warned: set[str] = set()


def _say_once(message: str) -> None:
    if message not in _warned:
        _warned.add(message)
        warnings.warn(message, RuntimeWarning, stacklevel=3)


def onnxruntime_available() -> bool:
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def _auto_backend(cache_dir) -> str:
    """What backend="auto" runs: "native" (the step compiled from C, policy/native.py) where
    a C compiler builds it, else "onnxruntime" when installed, else "torch"; a fallback is
    said once, with its reason."""
    from policy.native import load_library

    try:
        load_library(Path(cache_dir) if cache_dir is not None else default_cache_dir())
        return "native"
    except (ConfigError, OSError, subprocess.SubprocessError) as exc:
        reason = f"the native step is unavailable ({exc})"
    if onnxruntime_available():
        _say_once(f"{reason}: the fast path runs its steps in onnxruntime.")
        return "onnxruntime"
    _say_once(
        f"{reason} and onnxruntime is not installed: the fast path runs its network in eager "
        "torch (pip install onnxruntime, or install a C compiler, for a faster backend)."
    )
    return "torch"


def default_cache_dir() -> Path:
    """Where exported graphs are kept: $DIFFCONTROL_CACHE or ~/.cache/diffcontrol, /fast."""
    root = os.environ.get("DIFFCONTROL_CACHE") or Path.home() / ".cache" / "diffcontrol"
    return Path(root) / "fast"


def _graph_path(cache_dir: Path, policy, module: nn.Module, part: str) -> Path:
    """Cache file of an exported graph: named by task, method, part and a hash of the weights
    and the versions that shape the graph, so a retrained checkpoint never reuses a stale one."""
    digest = hashlib.sha1(f"{_GRAPH_VERSION}:{torch.__version__}:{part}".encode())
    for name, tensor in module.state_dict().items():
        digest.update(name.encode())
        digest.update(str(tuple(tensor.shape)).encode())
        digest.update(tensor.detach().contiguous().numpy().tobytes())
    cfg = policy.config
    return cache_dir / f"{cfg.task}-{cfg.method}-{part}-{digest.hexdigest()[:16]}.onnx"


class FastSampler:
    """`DiffusionPolicy.sample` on the restructured network: the same windows, faster.

    Args:
        policy: a loaded `DiffusionPolicy` or `DiffControlPolicy` (its weights are copied now;
            rebuild the sampler if they change).
        backend: "native" (the steps in compiled C, policy/native.py), "onnxruntime", "torch"
            (the restructured network in eager torch), or "auto": native where a C compiler
            builds it, else onnxruntime when installed, else torch (a fallback is said once).
        threads: the backend's intra-op threads; default torch's current thread count.
        cache_dir: where the exported ONNX graphs are kept across runs (keyed by a hash of the
            weights); default `default_cache_dir()`.

    `sample` has `DiffusionPolicy.sample`'s signature and contract, including the generator's
    draws: the start noise and (DDPM) each step's noise come from it in the same order, so a
    seeded fast window equals the seeded eager one up to float rounding. It only reads the
    sampler's own immutable state, so it may be called from a worker thread while another
    thread steps a simulation.
    """

    def __init__(
        self,
        policy,
        backend: str = "auto",
        threads: int | None = None,
        cache_dir: str | Path | None = None,
    ) -> None:
        from policy.diffusion_policy import DiffusionPolicy

        if not isinstance(policy, DiffusionPolicy):
            raise ConfigError(
                f"The fast path is for the diffusion methods; got {policy.config.method!r}."
            )
        if backend not in BACKENDS:
            raise ConfigError(
                f"Unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}."
            )
        if getattr(policy.options, "own_language", False):
            raise ConfigError(
                "The fast path does not run a transition model with its own language "
                "projection (own_language); run it without --fast."
            )
        auto = backend == "auto"
        if auto:
            backend = _auto_backend(cache_dir)
        elif backend == "onnxruntime" and not onnxruntime_available():
            raise ConfigError("backend='onnxruntime' needs the onnxruntime package installed.")
        self.policy = policy.eval()
        self.threads = int(threads or torch.get_num_threads())
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.encoder = LeanEncoder(policy.obs_encoder).eval()
        self._tables: dict[tuple[str, int], StepTable] = {}
        try:
            self._build(backend)
        except ConfigError as exc:
            if not (auto and backend == "native"):
                raise
            # a network the native step does not run (policy/native.py says which part)
            fallback = "onnxruntime" if onnxruntime_available() else "torch"
            _say_once(f"The native step cannot run this network ({exc}); using {fallback}.")
            self._build(fallback)
        self._run_encoder = self._backend_encoder()

    # ---- building ----------------------------------------------------------------------
    def _build(self, backend: str) -> None:
        """The restructured networks and their steps on `backend`."""
        policy, cfg = self.policy, self.policy.config
        self.backend = backend
        transition = getattr(policy, "transition", None) if policy.uses_history else None
        w, a = cfg.window, cfg.action_dim
        #: the network given a previous window (Diff-Control), and the base alone (every
        #: diffusion policy; Diff-Control's first window of an episode).
        self.base = LeanDenoiser(policy.unet, w, a).eval()
        # Stacked (grouped convolutions) has fewer operators, which is what onnxruntime's time
        # follows; eager torch's grouped Conv1d is slower than two plain ones (docs/bench.md);
        # the native step runs the copy after the base.
        stack = backend == "onnxruntime"
        self.full = (
            LeanDenoiser(policy.unet, w, a, transition, stack=stack).eval() if transition else None
        )
        self._run_base = self._backend_step(self.base, "base")
        self._run_full = self._backend_step(self.full, "full") if self.full else None

    def _backend_step(self, net: LeanDenoiser, part: str):
        step = LeanStep(net).eval()
        if self.backend == "torch":
            return step
        if self.backend == "native":
            from policy.native import NativeStep

            return NativeStep(net, self.cache_dir)
        args, names = step_inputs(net)
        return _OrtModule(
            step, args, names, _graph_path(self.cache_dir, self.policy, step, part), self.threads
        )

    def _backend_encoder(self):
        # The native backend runs the steps only; its encoder is onnxruntime's when installed.
        if self.backend == "torch" or (self.backend == "native" and not onnxruntime_available()):
            return self.encoder
        cfg = self.policy.config
        b = 2
        args = (
            torch.zeros(b, cfg.state_dim),
            torch.zeros(b, 3, cfg.image_size, cfg.image_size)
            if cfg.image_size
            else torch.zeros(b, 0),
            torch.zeros(b, cfg.lang_dim) if cfg.lang_dim else torch.zeros(b, 0),
        )
        return _OrtModule(
            self.encoder,
            args,
            ["state", "image", "lang"],
            _graph_path(self.cache_dir, self.policy, self.encoder, "encoder"),
            self.threads,
        )

    def table(self, sampler: str, steps: int) -> StepTable:
        """The `StepTable` of `sampler` with `steps` steps (built once)."""
        key = (sampler, steps)
        if key not in self._tables:
            scheduler = self.policy._scheduler(sampler)
            scheduler.set_timesteps(steps)
            self._tables[key] = step_table(scheduler, sampler)
        return self._tables[key]

    # ---- sampling ----------------------------------------------------------------------
    @torch.no_grad()
    def encode_obs(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, obs_dim) features, as `DiffusionPolicy.encode_obs`."""
        return self._encode(obs, self.policy.check_batch(obs, need_action=False))

    def _encode(self, obs: dict[str, torch.Tensor], b: int) -> torch.Tensor:
        """`encode_obs` of a batch whose shapes `check_batch` has passed (B = b)."""
        policy, cfg = self.policy, self.policy.config
        if cfg.image_size is not None:
            policy.obs_encoder.vision._check(obs["image"], None)
        empty = torch.zeros(b, 0)
        state = policy.state_normalizer.normalize(obs["state"]) if cfg.state_dim else empty
        image = obs["image"].float().contiguous() if cfg.image_size is not None else empty
        lang = obs["lang"].float().contiguous() if cfg.lang_dim is not None else empty
        return self._run_encoder(state.contiguous(), image, lang)

    @torch.no_grad()
    def sample(
        self,
        obs: dict[str, torch.Tensor],
        num_samples: int = 1,
        prev_action: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        steps: int | None = None,
        sampler: str | None = None,
    ) -> torch.Tensor:
        """(B, N, W, A) windows in raw units, as `DiffusionPolicy.sample`."""
        policy, cfg, opts = self.policy, self.policy.config, self.policy.options
        if num_samples < 1:
            raise ConfigError(f"`num_samples` should be at least 1. Got num_samples={num_samples}.")
        sampler = sampler or opts.sampler
        if sampler not in ("ddim", "ddpm"):
            raise ConfigError(f"Unknown sampler {sampler!r}; expected one of ddim, ddpm.")
        if steps is None:
            steps = opts.num_train_timesteps if sampler == "ddpm" else opts.inference_steps
        if not 1 <= steps <= opts.num_train_timesteps:
            raise ConfigError(
                f"Denoising steps should be between 1 and {opts.num_train_timesteps}. Got {steps}."
            )
        b = policy.check_batch(obs, need_action=False)
        if prev_action is not None and hasattr(policy, "previous_for"):
            prev_action = policy.previous_for(obs, prev_action)  # a gated transition model
        if hands_to_eager(self.backend, b * num_samples):
            return policy.sample(obs, num_samples, prev_action, generator, steps, sampler)
        feature = self._encode(obs, b)
        net, run, control = self.base, self._run_base, None
        if prev_action is not None and self.full is not None:
            policy.check_prev_action(prev_action, b)
            net, run = self.full, self._run_full
            prev_norm = policy.action_normalizer.normalize(prev_action.float())
            if hasattr(run, "control_input"):
                # the native step's own encoder: a (B, A, W) view of (B, W, A), the layout its
                # steps read, repeated in that layout so that no step has to copy it
                control = run.control_input(prev_norm).transpose(1, 2)
                control = control.repeat_interleave(num_samples, 0).transpose(1, 2)
            else:
                control = net.control_input(prev_norm).repeat_interleave(num_samples, 0)
                control = control.contiguous()
        table = self.table(sampler, steps)
        films = net.film_table(table.timesteps, feature).repeat_interleave(num_samples, 1)
        shape = (b * num_samples, cfg.window, cfg.action_dim)
        x = torch.randn(shape, generator=generator)
        zeros = torch.zeros(shape)
        for k, noisy in enumerate(table.noisy):
            noise = torch.randn(shape, generator=generator) if noisy else zeros
            x = run(x, films[k].contiguous(), table.coef[k], noise, control)
        x = policy.action_normalizer.unnormalize(x.clamp(-1.0, 1.0))
        return x.reshape(b, num_samples, cfg.window, cfg.action_dim)


class _RegressionGraph(nn.Module):
    """A regression baseline's network on plain tensors, for export.

    forward(state (B, S), image (B, 3, H, H), lang (B, L)[, prev (B, W, A) raw]) -> (B, W, A)
    normalised; an input with size 0 in dimension 1 is absent. The checks on the inputs run in
    Python before the call (`FastRegression.sample`), not in the graph.
    """

    def __init__(self, policy, with_prev: bool) -> None:
        super().__init__()
        from policy.modattn import ModAttnPolicy

        self.policy = policy
        self.with_prev = with_prev
        self.modattn = isinstance(policy, ModAttnPolicy)

    def forward(self, state, image, lang, prev=None):
        obs = {k: v for k, v in (("state", state), ("image", image), ("lang", lang)) if v.shape[1]}
        if self.modattn:
            return self.policy.forward_modules(obs)["action"]
        return self.policy.predict_window(obs, prev if self.with_prev else None)


@contextlib.contextmanager
def _checks_skipped(policy):
    """The policy's input checks as no-ops while it is traced: they read values and shapes
    as Python numbers, which a trace cannot hold; `sample` runs them before each call."""
    b = lambda batch, need_action: next(iter(batch.values())).shape[0]  # noqa: E731
    policy.check_batch, policy.check_prev_action = b, lambda prev, size: None
    vision = getattr(policy, "vision", None)
    if vision is not None:
        vision._check = lambda x, film: None
    try:
        yield
    finally:
        del policy.check_batch, policy.check_prev_action
        if vision is not None:
            del vision._check


class FastRegression:
    """`sample` of a regression baseline (Image-BC, BC-Z LSTM, ModAttn) run by onnxruntime.

    The same contract as the policy's `sample`; the windows equal the eager ones up to float
    rounding. Graphs are exported once per policy and cached like `FastSampler`'s.
    """

    backend = "onnxruntime"

    def __init__(self, policy, threads: int | None = None, cache_dir=None) -> None:
        if not onnxruntime_available():
            raise ConfigError("The regression baselines' fast path needs onnxruntime installed.")
        self.policy = policy.eval()
        self.threads = int(threads or torch.get_num_threads())
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self._graphs: dict[bool, _OrtModule] = {}
        self.graph(False)
        if policy.uses_history:
            self.graph(True)

    def graph(self, with_prev: bool) -> _OrtModule:
        if with_prev not in self._graphs:
            cfg, b = self.policy.config, 2
            module = _RegressionGraph(self.policy, with_prev).eval()
            args = [
                torch.rand(b, cfg.state_dim),
                torch.rand(b, 3, cfg.image_size, cfg.image_size)
                if cfg.image_size
                else torch.zeros(b, 0),
                torch.rand(b, cfg.lang_dim) if cfg.lang_dim else torch.zeros(b, 0),
            ]
            names = ["state", "image", "lang"]
            if with_prev:
                args.append(torch.rand(b, cfg.window, cfg.action_dim))
                names.append("prev")
            part = "prev" if with_prev else "noprev"
            path = _graph_path(self.cache_dir, self.policy, module, part)
            with torch.no_grad(), _checks_skipped(self.policy):
                self._graphs[with_prev] = _OrtModule(module, tuple(args), names, path, self.threads)
        return self._graphs[with_prev]

    @torch.no_grad()
    def sample(
        self,
        obs: dict[str, torch.Tensor],
        num_samples: int = 1,
        prev_action: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        from policy.image_bc import repeat_window

        policy, cfg = self.policy, self.policy.config
        b = policy.check_batch(obs, need_action=False)
        if cfg.image_size is not None:
            policy.vision._check(obs["image"].float(), None)
        with_prev = prev_action is not None and policy.uses_history
        args = [
            obs["state"].float().contiguous() if cfg.state_dim else torch.zeros(b, 0),
            obs["image"].float().contiguous() if cfg.image_size else torch.zeros(b, 0),
            obs["lang"].float().contiguous() if cfg.lang_dim else torch.zeros(b, 0),
        ]
        if with_prev:
            policy.check_prev_action(prev_action, b)
            if not torch.isfinite(prev_action).all():
                raise ConfigError("'prev_action' contains NaN or infinite values.")
            args.append(prev_action.float().contiguous())
        window = self.graph(with_prev)(*args)
        return repeat_window(policy, window, num_samples)


def make_fast(policy, backend: str = "auto", threads: int | None = None, cache_dir=None):
    """The fastest available sampler for `policy`, with the policy's `sample` contract.

    Diffusion methods get a `FastSampler`, the regression baselines a `FastRegression`. Where
    neither can be built (onnxruntime missing for a baseline, an export that fails), the policy
    itself is returned, eager, and a warning says so once per reason.
    """
    from policy.diffusion_policy import DiffusionPolicy

    # A method that samples through other policies builds its own (BID: its candidates come
    # from its policies' fast samplers), with this function for each of them.
    hook = getattr(policy, "fast_sampler", None)
    own = hook(lambda p: make_fast(p, backend, threads, cache_dir)) if hook else None
    if own is not None:
        return own
    try:
        if isinstance(policy, DiffusionPolicy):
            return FastSampler(policy, backend=backend, threads=threads, cache_dir=cache_dir)
        if backend == "torch":
            return policy
        return FastRegression(policy, threads=threads, cache_dir=cache_dir)
    except Exception as exc:  # noqa: BLE001 - any failure of the fast path means eager
        _say_once(
            f"No fast path for {policy.config.method} ({type(exc).__name__}: {exc}); "
            "running it eager."
        )
        return policy


def sampler_backend(sampler) -> str:
    """ "onnxruntime", "torch" or "eager" (the policy itself) for what `make_fast` returned."""
    return getattr(sampler, "backend", "eager")


# ---------------------------------------------------------------------------------------
# Threads

#: Torch's intra-op threads for inference unless DIFFCONTROL_THREADS says otherwise.
#: One thread: a window is hundreds of small operators, a second thread halves little of
#: each, and with other jobs on the cores an OpenMP team that waits for a descheduled member
#: makes a call many times slower (docs/bench.md has the measurement).
DEFAULT_INFERENCE_THREADS = 1


def set_inference_threads(threads: int | None = None) -> int:
    """Choose the threads policy inference runs on, for eval, bench and the demo.

    `threads` if given, else $DIFFCONTROL_THREADS, else DEFAULT_INFERENCE_THREADS. Sets
    torch's intra-op threads and (if torch has not started its inter-op pool yet) one inter-op
    thread; the fast path's onnxruntime sessions read the same number. Returns it.
    """
    if threads is None:
        env = os.environ.get("DIFFCONTROL_THREADS", "").strip()
        if env:
            if not env.isdigit() or int(env) < 1:
                raise ConfigError(f"DIFFCONTROL_THREADS should be a positive integer. Got {env!r}.")
            threads = int(env)
        else:
            threads = DEFAULT_INFERENCE_THREADS
    if threads < 1:
        raise ConfigError(f"Inference threads should be at least 1. Got {threads}.")
    torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass  # the inter-op pool already started; it is unused by inference here
    return threads
