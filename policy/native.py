"""The fast path's "native" backend: a denoising step as one call into compiled C.

`policy/native_step.c` runs a step of the restructured network (`policy.fast.LeanDenoiser`)
as a short program of fused operations; this module compiles it once per machine with the
system's C compiler (cached beside the exported graphs), builds the program and its weight
table from a `LeanDenoiser`, and calls it through ctypes. Why it exists: at batch 1 a
step is a few hundred framework operators of microseconds each, and onnxruntime spends about
as long per operator as the arithmetic takes (docs/bench.md, "The native step").

`NativeStep(net)(x, film, coef, noise, control)` has `LeanStep`'s contract: the same inputs
(torch tensors), the next sample as a torch tensor. It reads only its own immutable program
and weights; each call uses an arena of its own thread, so calls from several threads are safe.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import threading
from pathlib import Path

import numpy as np
import torch
from torch import nn

from policy.controlnet import AlignedPrevious
from policy.errors import ConfigError

SOURCE = Path(__file__).with_name("native_step.c")
#: compiler flags. -march=native: the library is built on, and cached for, this machine;
#: -ffp-contract=fast: multiply-adds as FMA instructions (ISO C mode turns that off).
CFLAGS = ["-O3", "-march=native", "-ffp-contract=fast", "-std=c11", "-fPIC", "-shared"]
_FIELDS = 16
_LOAD, _CONV, _NORM, _ADD, _CONCAT, _UPDATE, _STORE = range(7)
_TRANSPOSED, _FILM_SCALE, _FILM_BIAS, _HALF = 1, 2, 4, 8
_lock = threading.Lock()
_library: ctypes.CDLL | None = None


def compiler() -> str | None:
    """The C compiler the native backend uses: $CC, else cc, gcc or clang on PATH."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _machine_key(cc: str) -> str:
    """What the compiled library depends on: the source, the flags, the compiler and the CPU
    (-march=native), so a cache shared between machines never loads a foreign build."""
    digest = hashlib.sha1(SOURCE.read_bytes())
    digest.update(" ".join(CFLAGS).encode())
    version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30)
    digest.update(version.stdout.encode())
    digest.update(platform.machine().encode())
    try:
        cpu = Path("/proc/cpuinfo").read_text()
        digest.update(next((ln for ln in cpu.splitlines() if ln.startswith("flags")), "").encode())
        digest.update(
            next((ln for ln in cpu.splitlines() if ln.startswith("model name")), "").encode()
        )
    except OSError:
        digest.update(platform.processor().encode())
    return digest.hexdigest()[:16]


def load_library(cache_dir: Path) -> ctypes.CDLL:
    """The compiled step library, built into `cache_dir` on first use (about a second).

    Raises ConfigError when there is no C compiler or the build fails (the fast path then
    falls back to onnxruntime and says so once)."""
    global _library
    with _lock:
        if _library is not None:
            return _library
        cc = compiler()
        if cc is None:
            raise ConfigError("the native backend needs a C compiler (cc, gcc or clang) on PATH")
        target = Path(cache_dir) / f"native-step-{_machine_key(cc)}.so"
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            tmp = target.with_name(f"{target.stem}.{os.getpid()}.tmp.so")
            build = subprocess.run(
                [cc, *CFLAGS, "-o", str(tmp), str(SOURCE), "-lm"],
                capture_output=True,
                text=True,
                timeout=300,
            )
            if build.returncode != 0:
                tmp.unlink(missing_ok=True)
                raise ConfigError(f"building {SOURCE.name} failed: {build.stderr.strip()[:500]}")
            os.replace(tmp, target)
        lib = ctypes.CDLL(str(target))
        p = ctypes.c_void_p
        i = ctypes.c_int
        lib.dc_step.argtypes = [p, i, p, p, p, p, p, i, i, i, p, p, i, p, p, p, p]
        lib.dc_step.restype = i
        for name in ("dc_half_weights", "dc_lanes"):
            getattr(lib, name).argtypes = []
            getattr(lib, name).restype = i
        _library = lib
        return lib


def _pad(n: int, lanes: int) -> int:
    """`n` channels rounded up to whole vectors of `lanes` floats."""
    return -(-n // lanes) * lanes


class _Program:
    """Operations, buffers and weights of one step, built by walking a `LeanDenoiser` in the
    order of its `forward` (the unstacked form: base, then the copy, then the merges)."""

    def __init__(self, half: bool, lanes: int) -> None:
        #: floats per vector in the library (channels are padded to a multiple of it)
        self.lanes = lanes
        #: store a convolution's weights as float16 where that is exact (the shipped
        #: checkpoints are saved in float16) and the library reads them (F16C)
        self.half = half
        self.half_convs = 0
        self.ops: list[list[int]] = []
        self.buffers: list[tuple[int, int]] = []  # (steps T, padded channels)
        self.channels: list[int] = []  # true channels
        self.chunks: list[np.ndarray] = []
        self.size = 0  # floats in the weight table

    def weight(self, array: np.ndarray) -> int:
        """Append `array` (flattened, padded to 8 floats) to the weight table; its offset."""
        flat = np.ascontiguousarray(array, dtype=np.float32).reshape(-1)
        pad = (-flat.size) % 8
        offset = self.size
        self.chunks.append(np.concatenate([flat, np.zeros(pad, np.float32)]) if pad else flat)
        self.size += flat.size + pad
        return offset

    def buffer(self, steps: int, channels: int) -> int:
        self.buffers.append((steps, _pad(channels, self.lanes)))
        self.channels.append(channels)
        return len(self.buffers) - 1

    def op(self, kind: int, **fields: int) -> None:
        row = [0] * _FIELDS
        row[0] = kind
        names = ["in_", "in2", "out", "cin", "cout", "tin", "tout", "k", "stride", "pad"]
        names += ["woff", "boff", "groups", "film", "flags"]
        for name, value in fields.items():
            row[1 + names.index(name)] = int(value)
        self.ops.append(row)

    # ---- the network's pieces -----------------------------------------------------------
    def conv(self, module: nn.Module, src: int) -> int:
        """A `_Conv` (one branch), nn.Conv1d or nn.ConvTranspose1d of the U-Net on `src`."""
        if isinstance(module, nn.Identity):
            return src
        weight = module.weight.detach().float()
        transposed = isinstance(module, nn.ConvTranspose1d)
        if getattr(module, "groups", 1) != 1:
            raise ConfigError("the native backend runs the unstacked network (groups = 1)")
        if transposed:  # (C_in, C_out, K)
            cin, cout, k = weight.shape
            layout = weight.permute(2, 0, 1)
        else:  # (C_out, C_in, K)
            cout, cin, k = weight.shape
            layout = weight.permute(2, 1, 0)
        if cin != self.channels[src]:
            raise ConfigError(f"convolution expects {cin} channels, got {self.channels[src]}")
        stride, pad = int(module.stride[0]), int(module.padding[0])
        tin = self.buffers[src][0]
        if transposed:
            tout = (tin - 1) * stride - 2 * pad + k + int(module.output_padding[0])
        else:
            tout = (tin + 2 * pad - k) // stride + 1
        cs, width = _pad(cout, self.lanes), 4 * self.lanes
        padded = np.zeros((k, cin, cs), np.float32)
        padded[:, :, :cout] = layout.numpy()
        # blocks of 4 vectors of output channels, each [k][c_in][its channels] (native_step.c)
        blocks = [padded[:, :, j : j + width].reshape(-1) for j in range(0, cs, width)]
        packed = np.concatenate(blocks)
        flags = _TRANSPOSED if transposed else 0
        halves = packed.astype(np.float16)
        if self.half and np.array_equal(halves.astype(np.float32), packed):
            # two float16 weights per float32 slot of the table; the same values exactly
            halves = np.concatenate([halves, np.zeros(halves.size % 2, np.float16)])
            packed = halves.view(np.float32)
            flags |= _HALF
            self.half_convs += 1
        bias = np.zeros(cs, np.float32)
        if module.bias is not None:
            bias[:cout] = module.bias.detach().float().numpy()
        out = self.buffer(tout, cout)
        self.op(
            _CONV,
            in_=src,
            out=out,
            cin=cin,
            cout=cout,
            tin=tin,
            tout=tout,
            k=k,
            stride=stride,
            pad=pad,
            woff=self.weight(packed),
            boff=self.weight(bias),
            flags=flags,
        )
        return out

    def norm_mish(self, norm, buf: int, film: int | None = None, film_scale: bool = False):
        """`_Norm` + Mish in place on `buf`, then FiLM from row offset `film` if given."""
        c = self.channels[buf]
        if norm.weight.numel() != c:
            raise ConfigError("GroupNorm channels do not match the convolution's")
        if abs(norm.eps - 1e-5) > 1e-12:
            raise ConfigError(f"the native backend's GroupNorm uses eps 1e-5, got {norm.eps}")
        flags = 0 if film is None else (_FILM_SCALE if film_scale else _FILM_BIAS)
        self.op(
            _NORM,
            in_=buf,
            cout=c,
            tin=self.buffers[buf][0],
            groups=getattr(norm, "groups", None) or norm.num_groups,
            woff=self.weight(norm.weight.detach().numpy()),
            boff=self.weight(norm.bias.detach().numpy()),
            film=film or 0,
            flags=flags,
        )

    def add(self, a: int, b: int) -> int:
        if self.buffers[a] != self.buffers[b] or self.channels[a] != self.channels[b]:
            raise ConfigError("added tensors differ in shape")
        out = self.buffer(self.buffers[a][0], self.channels[a])
        self.op(_ADD, in_=a, in2=b, out=out)
        return out

    def concat(self, a: int, b: int) -> int:
        ca, cb = self.channels[a], self.channels[b]
        out = self.buffer(self.buffers[a][0], ca + cb)
        self.op(_CONCAT, in_=a, in2=b, out=out, cin=ca, cout=cb)
        return out

    def res_block(self, blk, src: int, film: int) -> int:
        """`policy.fast._ResBlock` (one branch) with its FiLM row at offset `film`."""
        out = self.conv(blk.conv1.conv, src)
        self.norm_mish(blk.conv1.norm, out, film, blk.film_scale)
        out = self.conv(blk.conv2.conv, out)
        self.norm_mish(blk.conv2.norm, out)
        residual = src if blk.residual is None else self.conv(blk.residual, src)
        return self.add(out, residual)

    # ---- memory ------------------------------------------------------------------------
    def plan(self) -> tuple[list[int], int]:
        """Per-sample arena offsets of the buffers, reusing a buffer's space once its last
        reader has run; and the per-sample arena size (floats)."""
        last = {b: -1 for b in range(len(self.buffers))}
        first = {}
        for i, row in enumerate(self.ops):
            for b in (row[1], row[2], row[3]):
                last[b] = max(last[b], i)
            first.setdefault(row[3], i)  # written here (OP_NORM writes in place: its input)
            if row[0] == _NORM:
                first.setdefault(row[1], i)
        sizes = [t * c for t, c in self.buffers]
        offsets = [0] * len(self.buffers)
        live: list[tuple[int, int, int]] = []  # (offset, size, last use)
        top = 0
        for b in sorted(range(len(self.buffers)), key=lambda b: first.get(b, 0)):
            start = first.get(b, 0)
            live = [seg for seg in live if seg[2] >= start]
            offset, gap_start = None, 0
            for seg_off, seg_size, _ in sorted(live):
                if seg_off - gap_start >= sizes[b]:
                    offset = gap_start
                    break
                gap_start = max(gap_start, seg_off + seg_size)
            if offset is None:
                offset = gap_start
            offsets[b] = offset
            top = max(top, offset + sizes[b])
            live.append((offset, sizes[b], last[b]))
        return offsets, top


class _Compiled:
    """A `_Program` ready to run: its operation and weight tables, its arena plan, and one
    arena per thread and batch size."""

    def __init__(self, prog: _Program, lib: ctypes.CDLL) -> None:
        self.lib = lib
        self.ops = np.ascontiguousarray(np.array(prog.ops, np.int32))
        self.weights = np.ascontiguousarray(np.concatenate(prog.chunks))
        self.steps = [t for t, _ in prog.buffers]
        self.widths = [c for _, c in prog.buffers]
        self.offsets, self.per_sample = prog.plan()
        self.zero = np.zeros(max(self.widths) + 16, np.float32)
        self.local = threading.local()
        self.half_convs = prog.half_convs
        self.convs = sum(1 for row in prog.ops if row[0] == _CONV)

    def _arena(self, batch: int) -> tuple:
        """This thread's arena for `batch` samples, as the pointers `dc_step` takes before
        its batch argument (kept, with the arrays behind them, for the next call)."""
        cached = getattr(self.local, "arenas", None)
        if cached is None:
            cached = self.local.arenas = {}
        if batch not in cached:
            rows = zip(self.offsets, self.steps, self.widths, strict=True)
            table = np.array([(off * batch, t, c) for off, t, c in rows], np.int32).reshape(-1)
            arena = np.zeros(self.per_sample * batch + 8, np.float32)
            scratch = np.zeros(5 * max(self.widths), np.float32)
            keep = (table, arena, scratch)
            arrays = (table, arena, scratch, self.zero, self.weights)
            pointers = (self.ops.ctypes.data, len(self.ops), *(a.ctypes.data for a in arrays))
            cached[batch] = (keep, pointers)
        return cached[batch][1]

    def run(self, b, w, a, x, film=None, film_size=0, coef=None, noise=None, control=None):
        """Run on contiguous float32 torch tensors (None: not read by this program);
        the (B, W, A) result."""
        out = torch.empty(b, w, a)
        ptr = lambda t: None if t is None else t.data_ptr()  # noqa: E731
        status = self.lib.dc_step(
            *self._arena(b), b, w, a, ptr(x), ptr(film), film_size, ptr(coef), ptr(noise),
            ptr(control), out.data_ptr(),
        )  # fmt: skip
        if status:
            raise RuntimeError(f"native step: unknown operation {status - 1}")
        return out


def _contiguous(t: torch.Tensor) -> torch.Tensor:
    return t.detach().float().contiguous()


class NativeStep:
    """One denoising step of `net` (a `LeanDenoiser` built with stack=False) in compiled C.

    Called as `LeanStep`: (x (B, W, A), film (B, F), coef (6,), noise (B, W, A)[, control
    (B, A, W)]) -> (B, W, A). The inputs are torch float32 tensors. For Diff-Control,
    `control_input` is `LeanDenoiser.control_input` compiled too.
    """

    def __init__(self, net, cache_dir: Path, half: bool = True) -> None:
        """`half`: read weights as float16 where that is exact (False: float32 tables, for
        scripts/bench_native_step.py's comparison)."""
        if net.stacked:
            raise ConfigError("the native backend runs the unstacked network (stack=False)")
        self.lib = load_library(cache_dir)
        self.window, self.action_dim = net.window, net.action_dim
        self.film_size = int(net.film_size)
        self.with_control = net.prev_encoder is not None
        half, lanes = half and bool(self.lib.dc_half_weights()), int(self.lib.dc_lanes())
        prog = _Program(half, lanes)
        films, at = {}, 0  # each block's offset in the FiLM row
        for blk in net.blocks:
            films[id(blk)] = at
            at += blk.film_size

        def block(blk, src):
            return prog.res_block(blk, src, films[id(blk)])

        def down_mid(h, down, downsample, mid):
            skips = []
            for (res1, res2), ds in zip(down, downsample, strict=True):
                h = block(res2, block(res1, h))
                skips.append(h)
                h = prog.conv(ds, h)
            return skips, block(mid[1], block(mid[0], h))

        w, a = self.window, self.action_dim
        h = prog.buffer(w, a)
        prog.op(_LOAD, in_=0, out=h)
        inp = h
        skips, h = down_mid(h, net.down, net.downsample, net.mid)
        if net.separate:
            control = prog.buffer(w, a)
            prog.op(_LOAD, in_=1, out=control)
            copy_skips, copy_mid = down_mid(
                prog.add(inp, control), net.copy_down, net.copy_downsample, net.copy_mid
            )
            merges = zip(net.merge[:-1], skips, copy_skips, strict=True)
            skips = [prog.add(s, prog.conv(m, c)) for m, s, c in merges]
            h = prog.add(h, prog.conv(net.merge[-1], copy_mid))
        for (res1, res2), up in zip(net.up, net.upsample, strict=True):
            h = prog.concat(h, skips.pop())
            h = prog.conv(up, block(res2, block(res1, h)))
        final = net.final[0]
        h = prog.conv(final.conv, h)
        prog.norm_mish(final.norm, h)
        eps = prog.conv(net.final_conv, h)
        if prog.buffers[eps] != (w, _pad(a, prog.lanes)):
            raise ConfigError("the network's output is not a (W, A) window")
        prog.op(_UPDATE, in_=eps)
        self._step = _Compiled(prog, self.lib)
        # an aligned previous window (policy/controlnet.py, AlignedPrevious) is encoded by torch:
        # once per window, not per denoising step
        aligned = self.with_control and isinstance(net.prev_encoder[0], AlignedPrevious)
        self._torch_control = net.prev_encoder if aligned else None
        self._control = (
            self._control_program(net, half, lanes)
            if self.with_control and self._torch_control is None
            else None
        )
        self.operations = len(prog.ops)
        #: convolutions whose weights are stored as float16 (exactly), and all of them
        self.half_convs, self.convs = self._step.half_convs, self._step.convs
        #: bytes of the weight table a step reads
        self.weight_bytes = int(self._step.weights.nbytes)

    def _control_program(self, net, half: bool, lanes: int) -> _Compiled:
        """Diff-Control's previous-window encoder: Conv1dBlock (conv, GroupNorm, Mish), then
        its zero convolution (policy/controlnet.py)."""
        block, zero = net.prev_encoder
        conv, norm, _ = block.block
        prog = _Program(half, lanes)
        h = prog.buffer(self.window, self.action_dim)
        prog.op(_LOAD, in_=0, out=h)
        h = prog.conv(conv, h)
        prog.norm_mish(norm, h)
        h = prog.conv(zero, h)
        prog.op(_STORE, in_=h)
        return _Compiled(prog, self.lib)

    def control_input(self, prev_norm: torch.Tensor) -> torch.Tensor:
        """(B, W, A) normalised previous window -> (B, A, W), as `LeanDenoiser.control_input`
        (a transposed view of a (B, W, A) tensor, which `__call__` reads without a copy)."""
        if not self.with_control:
            raise ConfigError("this step has no transition model")
        b, w, a = prev_norm.shape
        if (w, a) != (self.window, self.action_dim):
            raise ConfigError(
                f"native step: expected a previous window (B, {self.window}, "
                f"{self.action_dim}); got {tuple(prev_norm.shape)}"
            )
        if self._torch_control is not None:
            with torch.no_grad():
                return self._torch_control(prev_norm.transpose(1, 2)).contiguous()
        return self._control.run(b, w, a, _contiguous(prev_norm)).transpose(1, 2)

    def __call__(self, x, film, coef, noise, control=None) -> torch.Tensor:
        b, w, a = x.shape
        if (w, a) != (self.window, self.action_dim) or film.shape != (b, self.film_size):
            raise ConfigError(
                f"native step: expected x (B, {self.window}, {self.action_dim}) and film "
                f"(B, {self.film_size}); got {tuple(x.shape)} and {tuple(film.shape)}"
            )
        if self.with_control and control is None:
            raise ConfigError("this step is Diff-Control's: it needs the control input")
        ctrl = _contiguous(control.transpose(1, 2)) if self.with_control else None
        x, film, coef, noise = (_contiguous(t) for t in (x, film, coef, noise))
        return self._step.run(b, w, a, x, film, self.film_size, coef, noise, ctrl)
