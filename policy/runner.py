"""Running a policy in a closed loop: windows in, the first h actions out.

`WindowExecutor` is what an environment loop talks to. It is reset per episode, produces a
window for each observation, hands back the first `execution_horizon` actions of it, and keeps
the window it generated as the condition of the next call (the state that makes Diff-Control
stateful; stateless methods ignore it). Inputs and outputs are numpy arrays.

`replan_every` k < h replans more often: `act` hands back the first k actions, and the next
call's condition is still the window of [t - h, t - h + W) that training pairs with a window
at t: the last h actions executed, then the rest of the newest window (for k = h exactly that
window).

With `fast=True` the windows come from `policy.fast.make_fast` (the same windows up to float
rounding, several times faster). `submit`/`commit` sample the next window on a worker thread
while the caller executes the current one (the demo's asynchronous world).
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np
import torch

from policy.base import Policy
from policy.errors import ConfigError


class WindowExecutor:
    """Closed-loop execution of one policy.

    Args:
        policy: a trained policy (put in eval mode here).
        device: where the network runs.
        seed: makes the sampled windows of an episode reproducible.
        denoising_steps: overrides the diffusion methods' inference steps.
        fast: sample with `policy.fast.make_fast(policy)` (exported graphs are cached on disk;
            the first executor of a checkpoint pays the export once). Falls back to eager,
            saying so once, where no fast path can be built.
        sampler: what samples the windows, already built for this policy (e.g. another
            executor's `sampler`, so a second executor of the same policy shares its fast
            path); overrides `fast`.
        replan_every: k, the actions `act` hands back per window, 1 <= k <= h (None: h, the
            checkpoint's execution horizon).
        history: False never hands the policy its previous window: each window is sampled as
            an episode's first is (the ablation of a method's history, `diffcontrol eval
            --no-history`). The executor still keeps the window it executed.
    """

    def __init__(
        self,
        policy: Policy,
        device: str | torch.device = "cpu",
        seed: int | None = None,
        denoising_steps: int | None = None,
        fast: bool = False,
        sampler=None,
        replan_every: int | None = None,
        history: bool = True,
    ) -> None:
        h = policy.config.execution_horizon
        if replan_every is not None and not 1 <= replan_every <= h:
            raise ConfigError(
                f"replan_every should be between 1 and the execution horizon h = {h}. "
                f"Got {replan_every}."
            )
        self.replan_every = h if replan_every is None else int(replan_every)
        self.history = bool(history)
        self.policy = policy.to(device).eval()
        self.device = torch.device(device)
        self.sampler = policy if sampler is None else sampler
        if fast and sampler is None and self.device.type == "cpu":
            from policy.fast import make_fast

            self.sampler = make_fast(self.policy)
        self._worker: ThreadPoolExecutor | None = None
        self._submitted: Future | None = None  # the newest `submit`, until it is finished
        self.config = policy.config
        self.seed = seed
        self.denoising_steps = denoising_steps
        self.generator = torch.Generator(device="cpu")
        self.reset()

    @property
    def execution_horizon(self) -> int:
        return self.config.execution_horizon

    @property
    def method(self) -> str:
        return self.config.method

    def reset(self, prev_window: np.ndarray | None = None, seed: int | None = None) -> None:
        """Start an episode. `prev_window` (W, A) gives the policy a history to start from
        (the toy's rollouts do); by default the first window has none."""
        self.settle()
        if seed is not None:
            self.seed = seed
        if self.seed is not None:
            self.generator.manual_seed(int(self.seed))
        else:
            self.generator.seed()
        self.prev_window = None if prev_window is None else self._check_window(prev_window)
        self.last_window: np.ndarray | None = None
        self.last_samples: np.ndarray | None = None
        self.last_latency_ms = float("nan")
        self.calls = 0
        self._executed = np.zeros((0, self.config.action_dim), np.float32)  # the last h, k < h

    def _check_window(self, window: np.ndarray) -> np.ndarray:
        window = np.asarray(window, dtype=np.float32)
        want = (self.config.window, self.config.action_dim)
        if window.shape != want:
            raise ConfigError(f"A window should have shape {want} (W, A). Got {window.shape}.")
        if not np.isfinite(window).all():
            raise ConfigError("The previous window contains NaN or infinite values.")
        return window

    def _obs_batch(self, obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        cfg = self.config
        out: dict[str, torch.Tensor] = {}
        need = []
        if cfg.state_dim:
            need.append("state")
        if cfg.image_size is not None:
            need.append("image")
        if cfg.lang_dim is not None:
            need.append("lang")
        for key in need:
            if key not in obs:
                raise ConfigError(
                    f"The {cfg.method} policy needs observation {key!r}; got {', '.join(sorted(obs)) or 'nothing'}."
                )
        if cfg.state_dim:
            out["state"] = torch.as_tensor(np.asarray(obs["state"], dtype=np.float32)).reshape(
                1, -1
            )
        if cfg.image_size is not None:
            image = np.asarray(obs["image"])
            if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
                raise ConfigError(
                    f"`image` should be an (H, W, 3) uint8 array. Got {image.dtype} {image.shape}."
                )
            out["image"] = (
                torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float() / 255.0
            )
        if cfg.lang_dim is not None:
            out["lang"] = torch.as_tensor(np.asarray(obs["lang"], dtype=np.float32)).reshape(1, -1)
        return {k: v.to(self.device) for k, v in out.items()}

    def sample(
        self,
        obs: dict[str, np.ndarray],
        num_samples: int = 1,
        prev_window: np.ndarray | None = None,
        denoising_steps: int | None = None,
    ) -> np.ndarray:
        """(N, W, A) sampled windows for one observation, conditioned on `prev_window` (or on
        the executor's own previous window if None), without changing the executor's state.
        `denoising_steps` overrides the executor's (diffusion methods) for this call."""
        prev = self.prev_window if prev_window is None else self._check_window(prev_window)
        batch = self._obs_batch(obs)
        prev_t = None
        if prev is not None and self.policy.uses_history and self.history:
            prev_t = torch.from_numpy(prev)[None].to(self.device)
        kwargs = {}
        steps = self.denoising_steps if denoising_steps is None else denoising_steps
        if self.policy.stochastic and steps is not None:
            kwargs["steps"] = int(steps)
        with torch.no_grad():
            windows = self.sampler.sample(
                batch,
                num_samples=num_samples,
                prev_action=prev_t,
                generator=self.generator,
                **kwargs,
            )
        return windows[0].cpu().numpy()

    def submit(
        self,
        obs: dict[str, np.ndarray],
        num_samples: int = 1,
        prev_window: np.ndarray | None = None,
        denoising_steps: int | None = None,
    ) -> Future:
        """Start sampling on a worker thread; returns a Future of (N, W, A) windows.

        The condition is `prev_window`, or the executor's previous window as it is at this call
        (for asynchronous replanning: the window being executed). The observation is copied
        before this returns, so the caller may step its simulation at once. Nothing changes in
        the executor's state until the result is passed to `commit`. Calls run one at a time in
        submission order; do not mix them with `plan`/`sample` of the same executor while one
        is pending (they share its generator). The future's `latency_ms()` is the sampling time.
        """
        prev = self.prev_window if prev_window is None else self._check_window(prev_window)
        obs = {k: np.array(v, copy=True) for k, v in obs.items()}
        if self._worker is None:
            self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")
        timing = {"ms": float("nan")}

        def job() -> np.ndarray:
            start = time.perf_counter()
            samples = self.sample(obs, max(1, num_samples), prev, denoising_steps)
            timing["ms"] = (time.perf_counter() - start) * 1000.0
            return samples

        future = self._worker.submit(job)
        future.latency_ms = lambda: timing["ms"]
        self._submitted = future
        return future

    def settle(self) -> None:
        """Wait until a `submit` still sampling has finished (its result, or error, is left
        to its future). `reset` calls it: an episode abandoned while a window was sampling
        must not draw from the generator the next episode has just seeded."""
        future, self._submitted = self._submitted, None
        if future is not None:
            try:
                future.exception()
            except Exception:  # noqa: BLE001 - cancelled: nothing is running
                pass

    def commit(self, samples: np.ndarray, latency_ms: float = float("nan")) -> np.ndarray:
        """Make samples[0] the executed window (the next call's condition); returns it (W, A).

        `samples`: (N, W, A) from `submit` or `sample`; all are kept in `last_samples`."""
        samples = np.asarray(samples, dtype=np.float32)
        self._check_window(samples[0])
        self.last_latency_ms = float(latency_ms)
        self.last_samples = samples
        self.last_window = samples[0]
        self.prev_window = samples[0]
        self.calls += 1
        return samples[0]

    def close(self) -> None:
        """Stop `submit`'s worker thread (after a pending call finishes)."""
        if self._worker is not None:
            self._worker.shutdown(wait=True)
            self._worker = None

    def plan(
        self,
        obs: dict[str, np.ndarray],
        num_samples: int = 1,
        denoising_steps: int | None = None,
    ) -> np.ndarray:
        """Generate the next window (W, A) and make it the condition of the next call.

        With num_samples > 1 the first sample is executed and all are kept in `last_samples`
        for display."""
        start = time.perf_counter()
        samples = self.sample(obs, num_samples=max(1, num_samples), denoising_steps=denoising_steps)
        return self.commit(samples, (time.perf_counter() - start) * 1000.0)

    def act(
        self,
        obs: dict[str, np.ndarray],
        num_samples: int = 1,
        denoising_steps: int | None = None,
    ) -> np.ndarray:
        """(k, A): the actions to execute before the next call (k = `replan_every`, h by
        default)."""
        window = self.plan(obs, num_samples, denoising_steps)
        k, h = self.replan_every, self.execution_horizon
        actions = window[:k]
        if k < h:
            self.prev_window = self._carried(window)
            self._executed = np.concatenate([self._executed, actions])[-h:]
        return actions

    def _carried(self, window: np.ndarray) -> np.ndarray:
        """The condition of the call k steps after `window`'s: the h actions executed by then
        (the h - k before this window, padded at the episode's start with the first one, and
        its own first k), then the rest of `window`, W in all."""
        k, h = self.replan_every, self.execution_horizon
        past = self._executed[max(0, len(self._executed) - (h - k)) :]
        if len(past) < h - k:
            first = self._executed[:1] if len(self._executed) else window[:1]
            past = np.concatenate([np.repeat(first, h - k - len(past), axis=0), past])
        return np.concatenate([past, window[: self.config.window - (h - k)]]).astype(np.float32)
