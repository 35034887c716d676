"""The fast inference path gives the eager path's windows (policy/fast.py).

Compared on the shipped duck checkpoints, seeded, with and without a previous window, for
DDIM and DDPM; speed is never asserted here (`diffcontrol bench` prints it).
"""

import warnings

import numpy as np
import pytest
import torch

import policy.fast as fast
import policy.native as native
from app.checkpoints import checkpoint_dir
from policy.checkpoint import load_checkpoint
from policy.diff_control import DiffControlPolicy
from policy.errors import ConfigError
from policy.runner import WindowExecutor
from tests.policy_helpers import TINY_UNET, tiny_policy

# Raw action units of the duck task are metres and radians; 1e-4 is far below any effect.
ATOL = 1e-4
BACKENDS = ["onnxruntime", "torch"] if fast.onnxruntime_available() else ["torch"]
if native.compiler() is not None:
    BACKENDS.insert(0, "native")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("fast-cache")


@pytest.fixture(scope="module")
def shipped():
    """The shipped duck checkpoints; Diff-Control with the transition model on every window
    (the shipped one uses it only where the camera is blocked, tests/test_gated_transition.py),
    so that these tests compare the transition model's path too."""
    policies = {m: load_checkpoint(checkpoint_dir("duck", m)) for m in fast_methods()}
    policies["diff_control"] = policies["diff_control"].ungated()
    return policies


def fast_methods():
    return ["diffusion_policy", "diff_control", "image_bc", "bcz_lstm", "modattn"]


def duck_obs(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "state": 0.4 + 0.2 * torch.rand(1, 7, generator=g),
        "image": torch.rand(1, 3, 96, 96, generator=g),
        "lang": 0.1 * torch.randn(1, 384, generator=g),
    }


def seeded(policy, *args, **kw):
    return policy.sample(*args, generator=torch.Generator().manual_seed(7), **kw)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("method", ["diffusion_policy", "diff_control"])
@pytest.mark.parametrize("sampler,steps,n", [("ddim", 10, 8), ("ddpm", 12, 2)])
def test_fast_windows_equal_the_eager_ones(shipped, cache, backend, method, sampler, steps, n):
    policy = shipped[method]
    quick = fast.FastSampler(policy, backend=backend, cache_dir=cache)
    obs = duck_obs()
    prev = seeded(policy, obs)[:, 0]
    for prev_action in (None, prev):
        eager = seeded(policy, obs, n, prev_action, steps=steps, sampler=sampler)
        got = seeded(quick, obs, n, prev_action, steps=steps, sampler=sampler)
        assert got.shape == eager.shape == (1, n, policy.config.window, 7)
        np.testing.assert_allclose(got.numpy(), eager.numpy(), atol=ATOL, rtol=0)
    # The previous window matters to Diff-Control on the fast path as on the eager one.
    moved = seeded(quick, obs, n, prev + 0.05, steps=steps, sampler=sampler)
    changed = not torch.allclose(moved, got, atol=ATOL)
    assert changed == (method == "diff_control")


@pytest.mark.parametrize("backend", BACKENDS)
def test_large_batches_go_to_the_policys_own_sample_except_native(shipped, cache, backend):
    policy = shipped["diff_control"]
    quick = fast.FastSampler(policy, backend=backend, cache_dir=cache)
    obs = duck_obs()
    prev = seeded(policy, obs)[:, 0]
    n = fast.EAGER_FROM_WINDOWS
    got, eager = seeded(quick, obs, n, prev), seeded(policy, obs, n, prev)
    if backend == "native":  # its own path at every batch, the same windows within rounding
        assert not torch.equal(got, eager)
        np.testing.assert_allclose(got.numpy(), eager.numpy(), atol=ATOL, rtol=0)
    else:
        assert torch.equal(got, eager)


@pytest.mark.skipif(not fast.onnxruntime_available(), reason="needs onnxruntime")
@pytest.mark.parametrize("method", ["image_bc", "bcz_lstm", "modattn"])
def test_regression_baselines_fast_equal_eager(shipped, cache, method):
    policy = shipped[method]
    quick = fast.make_fast(policy, cache_dir=cache)
    assert fast.sampler_backend(quick) == "onnxruntime"
    for seed in (0, 1):
        obs = duck_obs(seed)
        prev = policy.sample(duck_obs(seed + 5))[:, 0]
        for prev_action in (None, prev):
            eager = policy.sample(obs, 3, prev_action)
            got = quick.sample(obs, 3, prev_action)
            np.testing.assert_allclose(got.numpy(), eager.numpy(), atol=ATOL, rtol=0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_fast_diff_control_at_initialisation_is_the_base(cache, backend):
    base = tiny_policy(seed=3)
    dc = DiffControlPolicy.from_base(base)
    obs = {"state": torch.tensor([[0.2]])}
    prev = torch.full((1, 8, 1), 0.3)
    got = seeded(fast.FastSampler(dc, backend=backend, cache_dir=cache), obs, 4, prev)
    want = seeded(base, obs, 4)
    # float rounding only (onnxruntime sums in another order than torch): the previous window
    # is 0.3 away from anything the base saw, so a transition model that leaked would show.
    np.testing.assert_allclose(got.numpy(), want.numpy(), atol=1e-5, rtol=0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_fast_aligned_diff_control_equals_eager(cache, backend):
    """The aligned previous window (policy/controlnet.py, AlignedPrevious) on every backend."""
    dc = DiffControlPolicy.from_base(tiny_policy(seed=3), align_previous=True)
    torch.manual_seed(4)
    with torch.no_grad():
        for p in dc.transition.parameters():
            p.add_(0.2 * torch.randn_like(p))
    quick = fast.FastSampler(dc, backend=backend, cache_dir=cache)
    obs = {"state": torch.tensor([[0.2]])}
    prev = torch.linspace(-0.5, 0.5, 8).reshape(1, 8, 1)
    got, want = seeded(quick, obs, 4, prev), seeded(dc, obs, 4, prev)
    np.testing.assert_allclose(got.numpy(), want.numpy(), atol=1e-5, rtol=0)


@pytest.mark.parametrize("sampler,steps", [("ddim", 5), ("ddim", 3), ("ddpm", 20), ("ddpm", 7)])
def test_step_table_is_the_diffusers_scheduler(sampler, steps):
    policy = tiny_policy()
    scheduler = policy._scheduler(sampler)
    scheduler.set_timesteps(steps)
    table = fast.step_table(scheduler, sampler)
    assert table.timesteps.tolist() == scheduler.timesteps.tolist()
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 8, 2, generator=g)
    for k, t in enumerate(scheduler.timesteps):
        eps = torch.randn(3, 8, 2, generator=g)
        state = g.get_state()
        want = scheduler.step(eps, t, x, generator=g).prev_sample
        g.set_state(state)
        noise = torch.randn(3, 8, 2, generator=g) if table.noisy[k] else torch.zeros(3, 8, 2)
        got = fast.scheduler_update(x, eps, table.coef[k], noise)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
        x = want


@pytest.fixture
def no_compiler(monkeypatch):
    """A machine without a C compiler (and nothing said yet)."""
    monkeypatch.setattr(native, "compiler", lambda: None)
    monkeypatch.setattr(native, "_library", None)
    monkeypatch.setattr(fast, "_warned", set())


def test_without_onnxruntime_the_fast_path_says_so_once_and_still_matches(
    monkeypatch, cache, shipped, no_compiler
):
    monkeypatch.setattr(fast, "onnxruntime_available", lambda: False)
    policy = tiny_policy(seed=1)
    with pytest.warns(RuntimeWarning, match="onnxruntime is not installed") as record:
        first = fast.make_fast(policy, cache_dir=cache)
        fast.make_fast(policy, cache_dir=cache)
    assert len(record) == 1
    assert fast.sampler_backend(first) == "torch"
    obs = {"state": torch.tensor([[0.4]])}
    # float rounding only: the FiLM rows are summed as (steps' part) + (features' part)
    torch.testing.assert_close(seeded(first, obs, 3), seeded(policy, obs, 3), atol=1e-5, rtol=0)
    baseline = shipped["image_bc"]
    with pytest.warns(RuntimeWarning, match="running it eager") as record:
        got = fast.make_fast(baseline, cache_dir=cache)
        fast.make_fast(baseline, cache_dir=cache)
    assert len(record) == 1
    assert got is baseline and fast.sampler_backend(got) == "eager"


@pytest.mark.skipif(not fast.onnxruntime_available(), reason="needs onnxruntime")
def test_a_failing_export_falls_back_to_eager(monkeypatch, tmp_path):
    monkeypatch.setattr(fast, "_warned", set())

    def broken(*args, **kwargs):
        raise RuntimeError("exporter broke")

    monkeypatch.setattr(torch.onnx, "export", broken)
    policy = tiny_policy(seed=2)
    with pytest.warns(RuntimeWarning, match="exporter broke"):
        got = fast.make_fast(policy, backend="onnxruntime", cache_dir=tmp_path)
    assert got is policy


def test_exported_graphs_are_cached_and_keyed_by_the_weights(cache):
    if not fast.onnxruntime_available():
        pytest.skip("needs onnxruntime")
    policy = tiny_policy(seed=4)
    fast.FastSampler(policy, backend="onnxruntime", cache_dir=cache)
    before = set(cache.glob("*.onnx"))
    fast.FastSampler(policy, backend="onnxruntime", cache_dir=cache)
    assert set(cache.glob("*.onnx")) == before  # nothing exported again
    with torch.no_grad():
        policy.unet.final[1].bias.add_(1.0)
    fast.FastSampler(policy, backend="onnxruntime", cache_dir=cache)
    assert len(set(cache.glob("*.onnx")) - before) == 1  # a new graph for the new weights


def test_executor_fast_and_asynchronous_give_the_eager_episode(shipped, monkeypatch, cache):
    monkeypatch.setenv("DIFFCONTROL_CACHE", str(cache.parent / "executor-cache"))
    policy = shipped["diff_control"]
    obs = {
        "state": np.full(7, 0.5, np.float32),
        "image": np.full((96, 96, 3), 128, np.uint8),
        "lang": np.zeros(384, np.float32),
    }
    eager = WindowExecutor(policy, seed=3)
    quick = WindowExecutor(policy, seed=3, fast=True)
    assert fast.sampler_backend(quick.sampler) in ("native", "onnxruntime", "torch")
    async_ex = WindowExecutor(policy, seed=3, sampler=quick.sampler)  # shares the fast path
    for _ in range(3):
        want = eager.plan(obs, num_samples=2)
        np.testing.assert_allclose(quick.plan(obs, num_samples=2), want, atol=ATOL)
        future = async_ex.submit(obs, num_samples=2)
        obs["state"] += 0.01  # the caller moves on; the submitted observation was copied
        got = async_ex.commit(future.result(), future.latency_ms())
        np.testing.assert_allclose(got, want, atol=ATOL)
        assert async_ex.last_latency_ms > 0
        obs["state"] -= 0.01
        obs["state"] += 0.002
    async_ex.close()


def test_the_demos_overlay_executors_share_the_running_executors_fast_path(shipped, cache):
    """The demo's overlay sampler (extra samples, Compare) samples through the fast path that
    the running executor built, with a state of its own; an eager executor's stays eager."""
    from app.web.session import _overlay_executor

    policy = shipped["diff_control"]
    quick = WindowExecutor(policy, seed=3, sampler=fast.make_fast(policy, cache_dir=cache))
    overlay = _overlay_executor(quick)
    assert overlay is not quick and overlay.policy is policy and overlay.sampler is quick.sampler
    eager = WindowExecutor(policy, seed=3)
    assert _overlay_executor(eager).sampler is policy


def test_inference_threads_come_from_the_argument_or_the_environment(monkeypatch):
    before = torch.get_num_threads()
    try:
        monkeypatch.setenv("DIFFCONTROL_THREADS", "2")
        assert fast.set_inference_threads() == 2 and torch.get_num_threads() == 2
        assert fast.set_inference_threads(1) == 1 and torch.get_num_threads() == 1
        monkeypatch.delenv("DIFFCONTROL_THREADS")
        assert fast.set_inference_threads() == fast.DEFAULT_INFERENCE_THREADS
        monkeypatch.setenv("DIFFCONTROL_THREADS", "two")
        with pytest.raises(ConfigError, match="DIFFCONTROL_THREADS"):
            fast.set_inference_threads()
    finally:
        torch.set_num_threads(before)


def test_fast_sampler_refuses_what_sample_refuses(shipped, cache):
    quick = fast.FastSampler(shipped["diffusion_policy"], backend="torch", cache_dir=cache)
    obs = duck_obs()
    with pytest.raises(ConfigError, match="0..255"):
        quick.sample({**obs, "image": obs["image"] * 255})
    with pytest.raises(ConfigError, match="num_samples"):
        quick.sample(obs, num_samples=0)
    with pytest.raises(ConfigError, match="Denoising steps"):
        quick.sample(obs, steps=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        quick.sample(obs)  # no warning on the normal path


# ---- the native step (policy/native.py, policy/native_step.c) ---------------------------

needs_cc = pytest.mark.skipif(native.compiler() is None, reason="needs a C compiler")


@needs_cc
@pytest.mark.parametrize(
    "method,film_scale,a", [("diffusion_policy", True, 1), ("diff_control", False, 3)]
)
def test_native_step_is_the_lean_step(tmp_path, method, film_scale, a):
    """One step, random inputs at batch 3, against the restructured network in torch: both
    FiLM forms, a previous window, an action size that is not a multiple of 8."""
    options = {"unet": {**TINY_UNET, "film_scale": film_scale}}
    base = tiny_policy(seed=5, action_dim=a, method_options=options)
    policy = DiffControlPolicy.from_base(base) if method == "diff_control" else base
    if method == "diff_control":  # zero convolutions that are not zero, so the copy counts
        with torch.no_grad():
            for p in policy.transition.parameters():
                p.add_(0.05 * torch.randn_like(p))
    transition = getattr(policy, "transition", None)
    net = fast.LeanDenoiser(policy.unet, 8, a, transition, stack=False).eval()
    step = native.NativeStep(net, tmp_path)
    g = torch.Generator().manual_seed(0)
    args = [
        torch.randn(3, 8, a, generator=g),
        torch.randn(3, net.film_size, generator=g),
        torch.tensor([1.3, 0.4, 0.8, 0.1, 0.2, 0.05]),
        torch.randn(3, 8, a, generator=g),
    ]
    if transition is not None:
        args.append(torch.randn(3, a, 8, generator=g))
    want = fast.LeanStep(net)(*args)
    got = step(*args)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=0)
    # each sample is its own: the batch's first sample alone gives the same row
    alone = step(*(t[:1] if t.ndim > 1 else t for t in args))
    torch.testing.assert_close(alone, got[:1], atol=1e-6, rtol=0)
    if transition is not None:  # the previous window's encoder, compiled as well
        prev = torch.randn(3, 8, a, generator=g)
        torch.testing.assert_close(
            step.control_input(prev), net.control_input(prev), atol=1e-5, rtol=0
        )


@needs_cc
def test_native_step_refuses_wrong_inputs(tmp_path):
    policy = tiny_policy(seed=6)
    step = native.NativeStep(fast.LeanDenoiser(policy.unet, 8, 1).eval(), tmp_path)
    film = torch.zeros(2, step.film_size)
    with pytest.raises(ConfigError, match="expected x"):
        step(torch.zeros(2, 9, 1), film, torch.zeros(6), torch.zeros(2, 9, 1))
    with pytest.raises(ConfigError, match="expected x"):
        step(torch.zeros(2, 8, 1), film[:, :-1], torch.zeros(6), torch.zeros(2, 8, 1))
    stacked = fast.LeanDenoiser(
        policy.unet, 8, 1, DiffControlPolicy.from_base(policy).transition, stack=True
    )
    with pytest.raises(ConfigError, match="unstacked"):
        native.NativeStep(stacked, tmp_path)


def test_without_a_compiler_auto_says_so_once_and_uses_onnxruntime(no_compiler, tmp_path):
    if not fast.onnxruntime_available():
        pytest.skip("needs onnxruntime")
    policy = tiny_policy(seed=1)
    with pytest.warns(RuntimeWarning, match="native step is unavailable.*C compiler") as record:
        first = fast.make_fast(policy, cache_dir=tmp_path)
        fast.make_fast(policy, cache_dir=tmp_path)
    assert len(record) == 1 and fast.sampler_backend(first) == "onnxruntime"


@needs_cc
def test_a_failing_build_is_a_clear_error_and_auto_falls_back(monkeypatch, tmp_path):
    monkeypatch.setattr(native, "_library", None)
    monkeypatch.setattr(native, "compiler", lambda: "/bin/false")
    with pytest.raises(ConfigError, match="building native_step.c failed"):
        native.load_library(tmp_path)
    assert not list(tmp_path.glob("*.so"))  # nothing half-built is left to be loaded later
    monkeypatch.setattr(fast, "_warned", set())
    with pytest.warns(RuntimeWarning, match="native step is unavailable"):
        got = fast.make_fast(tiny_policy(seed=1), cache_dir=tmp_path)
    assert fast.sampler_backend(got) in ("onnxruntime", "torch")


@needs_cc
def test_native_step_from_two_threads_at_once(tmp_path):
    """The demo's executor and its overlay sampler share one fast path on two threads: each
    thread has its own arena, so concurrent calls give what calls one at a time give."""
    from concurrent.futures import ThreadPoolExecutor

    policy = tiny_policy(seed=7, action_dim=2)
    step = native.NativeStep(fast.LeanDenoiser(policy.unet, 8, 2).eval(), tmp_path)
    g = torch.Generator().manual_seed(1)
    calls = [
        (
            torch.randn(n, 8, 2, generator=g),
            torch.randn(n, step.film_size, generator=g),
            torch.tensor([1.1, 0.2, 0.9, 0.0, 0.1, 0.0]),
            torch.zeros(n, 8, 2),
        )
        for n in (1, 3) * 20
    ]
    alone = [step(*c) for c in calls]
    with ThreadPoolExecutor(2) as pool:
        together = list(pool.map(lambda c: step(*c), calls))
    for a, b in zip(alone, together, strict=True):
        assert torch.equal(a, b)


@needs_cc
def test_a_network_the_native_step_refuses_falls_back_to_onnxruntime(monkeypatch, tmp_path):
    """auto: a network the native program cannot express (here: refused on purpose) runs on
    the next backend, said once; an explicit backend="native" raises instead."""

    def refuse(net, cache_dir):
        raise ConfigError("GroupNorm eps 1e-3 is not 1e-5")

    monkeypatch.setattr(native, "NativeStep", refuse)
    monkeypatch.setattr(fast, "_warned", set())
    policy = tiny_policy(seed=8)
    with pytest.warns(RuntimeWarning, match="cannot run this network.*eps"):
        got = fast.FastSampler(policy, cache_dir=tmp_path)
    assert got.backend == ("onnxruntime" if fast.onnxruntime_available() else "torch")
    obs = {"state": torch.tensor([[0.1]])}
    torch.testing.assert_close(seeded(got, obs, 2), seeded(policy, obs, 2), atol=1e-5, rtol=0)
    with pytest.raises(ConfigError, match="eps"):
        fast.FastSampler(policy, backend="native", cache_dir=tmp_path)
