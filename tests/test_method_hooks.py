"""A sixth method needs its own file and its catalogue rows, nothing else.

Two toy methods, defined only here and registered the way `policy/registry.py`,
`policy.config.METHODS` and `app/catalogue.py` would hold them:

- `toy`: a trainable regression method with a checkpoint of its own (every hook at its
  default);
- `toy_vote`: a training-free decoder of `toy`'s checkpoint, with an optional extra folder
  that is part of its identity (BID's shape: it overrides every hook of `policy.base.Policy`).

The app's eval-side code (checkpoint folders, availability, loading, the fast path, the
results-cache fingerprint, bench's order, train's refusal, the CLI's choices) picks both up
without any app file naming them.
"""

from __future__ import annotations

import ast
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

import app.catalogue as catalogue
import policy.config
from policy import registry
from policy.base import Policy
from policy.checkpoint import read_checkpoint_config, save_checkpoint
from policy.config import PolicyConfig
from policy.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
W, H = 8, 4
VOTE_REASON = "toy_vote is training-free: it decodes toy's checkpoint (train --method toy)."


@dataclass
class ToyOptions:
    scale: float = 1.0


class ToyPolicy(Policy):
    """One linear map from the state to a window (deterministic)."""

    options_class = ToyOptions

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__(config)
        self.head = nn.Linear(max(config.state_dim, 1), config.window * config.action_dim)

    def compute_loss(self, batch):
        return (self._windows(batch) - batch["action"]).pow(2).mean()

    def sample(self, obs, num_samples=1, prev_action=None, generator=None, **kwargs):
        w = self._windows(obs) * self.config.method_options.scale
        return w[:, None].expand(-1, num_samples, -1, -1)

    def _windows(self, obs):
        cfg = self.config
        return self.head(obs["state"]).reshape(-1, cfg.window, cfg.action_dim)


@dataclass
class VoteOptions:
    extra: bool = False


class ToyVote(Policy):
    """`toy`'s windows, from its checkpoint, plus 1 where the extra folder is there."""

    options_class = VoteOptions
    checkpoint_method = "toy"
    not_trainable = VOTE_REASON
    fast_calls: list = []

    def __init__(self, inner: Policy, extra: bool = False, sampler=None) -> None:
        config = PolicyConfig.from_dict(
            {**inner.config.to_dict(), "method": "toy_vote", "method_options": {"extra": extra}}
        )
        super().__init__(config)
        self.inner, self.sampler = inner, sampler or inner

    @classmethod
    def load(cls, path, method, task=None, device="cpu"):
        return cls(ToyPolicy.load(path, "toy", task, device), extra=(path / "extra").exists())

    @classmethod
    def checkpoint_identity(cls, path):
        if not (path / "extra").exists():
            return {"extra": None}, ""
        steps = read_checkpoint_config(path / "extra")["training_steps"]
        return {"extra": steps}, f"|extra:{steps}"

    def fast_sampler(self, make_fast):
        ToyVote.fast_calls.append(self)
        return ToyVote(self.inner, self.config.method_options.extra, make_fast(self.inner))

    def compute_loss(self, batch):
        raise ConfigError(VOTE_REASON)

    def sample(self, obs, num_samples=1, prev_action=None, generator=None, **kwargs):
        bonus = 1.0 if self.config.method_options.extra else 0.0
        return self.sampler.sample(obs, num_samples, prev_action, generator) + bonus


@pytest.fixture
def toys(monkeypatch, tmp_path):
    """Register both toys as the catalogue would hold them; assets in tmp_path."""
    monkeypatch.setattr(policy.config, "METHODS", (*policy.config.METHODS, "toy", "toy_vote"))
    monkeypatch.setitem(registry.SPECS, "toy", registry.MethodSpec("toy", ToyPolicy))
    monkeypatch.setitem(registry.SPECS, "toy_vote", registry.MethodSpec("toy_vote", ToyVote))
    for name in ("toy", "toy_vote"):
        info = catalogue.MethodInfo(name, name.title(), (10, 20, 30), "slate")
        monkeypatch.setitem(catalogue.METHODS, name, info)
    monkeypatch.setenv("DIFFCONTROL_ASSETS", str(tmp_path))
    ToyVote.fast_calls.clear()
    return tmp_path / "checkpoints" / "cosine"


def save_toy(directory: Path, seed: int = 0, steps: int = 10) -> ToyPolicy:
    torch.manual_seed(seed)
    config = PolicyConfig(
        method="toy", task="cosine", action_dim=1, window=W, execution_horizon=H, state_dim=1
    )
    toy = ToyPolicy(config)
    toy.fit_normalizers(torch.linspace(-1, 1, 20)[:, None], torch.linspace(-1, 1, 20)[:, None])
    save_checkpoint(directory, toy, training_steps=steps)
    return toy


def test_checkpoint_folder_availability_and_loading_follow_the_class(toys):
    from app.checkpoints import available_methods, checkpoint_dir, load_executor, load_policy

    assert checkpoint_dir("cosine", "toy") == toys / "toy"
    assert checkpoint_dir("cosine", "toy_vote") == toys / "toy"  # it reads toy's folder
    before = available_methods("cosine")
    assert "no checkpoint" in before["toy"] and "no checkpoint" in before["toy_vote"]
    toy = save_toy(toys / "toy")
    after = available_methods("cosine")
    assert after["toy"] is None and after["toy_vote"] is None
    assert after["diffusion_policy"] is not None  # the shipped methods are still listed

    obs = {"state": torch.tensor([[0.3]])}
    loaded = load_policy("cosine", "toy")
    assert type(loaded) is ToyPolicy
    assert torch.equal(loaded.sample(obs), toy.sample(obs))
    vote = load_policy("cosine", "toy_vote")
    assert type(vote) is ToyVote and not vote.config.method_options.extra
    assert torch.equal(vote.sample(obs), toy.sample(obs))
    save_toy(toys / "toy" / "extra", seed=1)
    vote = load_policy("cosine", "toy_vote")
    assert vote.config.method_options.extra
    assert torch.equal(vote.sample(obs), toy.sample(obs) + 1)

    executor = load_executor("cosine", "toy_vote", seed=0)
    assert executor.act({"state": np.array([0.3], dtype=np.float32)}).shape == (H, 1)


def test_the_fast_path_asks_the_method(toys):
    from app.checkpoints import load_policy
    from policy.fast import make_fast

    save_toy(toys / "toy")
    vote = load_policy("cosine", "toy_vote")
    fast = make_fast(vote, backend="torch")
    assert ToyVote.fast_calls == [vote]
    assert type(fast) is ToyVote and fast.sampler is vote.inner  # make_fast(inner): eager
    toy = load_policy("cosine", "toy")
    assert make_fast(toy, backend="torch") is toy  # the default path, no hook


def test_the_results_cache_fingerprint_takes_the_methods_identity(toys):
    from app.reproduce import checkpoint_fingerprint

    save_toy(toys / "toy", steps=10)
    meta = read_checkpoint_config(toys / "toy")
    plain = hashlib.sha1(f"{meta['saved_at']}|10".encode()).hexdigest()[:12]
    toy = checkpoint_fingerprint("cosine", "toy")
    assert toy["fingerprint"] == plain and "extra" not in toy
    vote = checkpoint_fingerprint("cosine", "toy_vote")
    assert vote["fingerprint"] == plain and vote["extra"] is None
    save_toy(toys / "toy" / "extra", steps=3)
    vote = checkpoint_fingerprint("cosine", "toy_vote")
    assert vote["extra"] == 3
    assert (
        vote["fingerprint"]
        == hashlib.sha1(f"{meta['saved_at']}|10|extra:3".encode()).hexdigest()[:12]
    )
    assert checkpoint_fingerprint("cosine", "toy")["fingerprint"] == plain


def test_bench_times_what_the_catalogue_lists(toys):
    from app import bench

    assert bench.method_order() == tuple(catalogue.METHODS)
    assert bench.method_order()[-2:] == ("toy", "toy_vote")
    save_toy(toys / "toy")
    assert list(bench.load_policies("cosine")) == ["toy", "toy_vote"]


def test_train_refuses_a_training_free_method_with_its_own_reason(toys, tmp_path, capsys):
    from app.cli import main

    assert not registry.method_spec("toy_vote").trainable
    assert registry.method_spec("toy").trainable
    out = str(tmp_path / "run")
    assert main(["train", "--task", "cosine", "--method", "toy_vote", "--out", out]) == 2
    assert capsys.readouterr().err.strip() == f"diffcontrol train: error: {VOTE_REASON}"
    # A trainable one gets past the refusal, to the (missing) preset row.
    assert main(["train", "--task", "cosine", "--method", "toy", "--out", out]) == 2
    assert "No training preset for toy on cosine" in capsys.readouterr().err


def test_bid_declares_what_the_app_used_to_special_case():
    from policy.bid import BidPolicy

    spec = registry.method_spec("bid")
    assert spec.policy_class is BidPolicy
    assert spec.checkpoint_method == "diffusion_policy" and not spec.trainable
    assert "training-free" in spec.not_trainable
    for name in ("diff_control", "diffusion_policy", "image_bc", "modattn", "bcz_lstm"):
        other = registry.method_spec(name)
        assert other.checkpoint_method == name and other.trainable


def test_a_second_caller_gets_bids_networks_without_its_last_decision():
    from policy.bid import BidOptions, BidPolicy
    from tests.policy_helpers import tiny_policy

    bid = BidPolicy(tiny_policy(seed=1), tiny_policy(seed=2), BidOptions(candidates=4, keep=2))
    twin = bid.shared_copy()
    assert twin is not bid and twin.strong is bid.strong and twin.weak is bid.weak
    twin.sample({"state": torch.zeros(1, 1)}, generator=torch.Generator().manual_seed(0))
    assert twin.last_decision is not None and bid.last_decision is None
    plain = tiny_policy(seed=3)
    assert plain.shared_copy() is plain  # the default: no per-call state


#: The eval-side modules: none may name a method whose class overrides a hook.
EVAL_SIDE = [
    "app/checkpoints.py",
    "app/reproduce.py",
    "app/train.py",
    "app/bench.py",
    "app/evaluate.py",
    "app/rollout.py",
    "app/episode.py",
    "policy/fast.py",
    "policy/runner.py",
]
HOOKS = (
    "checkpoint_method",
    "not_trainable",
    "load",
    "checkpoint_identity",
    "fast_sampler",
    "shared_copy",
)


def _with_hooks() -> list[str]:
    """The methods whose class (or a base below `Policy`) overrides a hook."""

    def overrides(cls: type) -> bool:
        below = cls.__mro__[: cls.__mro__.index(Policy)]
        return any(h in vars(k) for k in below for h in HOOKS)

    return [name for name, spec in registry.SPECS.items() if overrides(spec.policy_class)]


def test_no_eval_side_module_names_a_method_with_hooks():
    special = _with_hooks()
    assert special == ["bid"]  # BID overrides them; the five trained methods use the defaults
    offenders = {}
    for rel in EVAL_SIDE:
        tree = ast.parse((ROOT / rel).read_text())
        names = {
            n.value
            for n in ast.walk(tree)
            if isinstance(n, ast.Constant) and isinstance(n.value, str) and n.value in special
        }
        classes = {
            n.id for n in ast.walk(tree) if isinstance(n, ast.Name) and n.id.endswith("Policy")
        } & {registry.SPECS[m].policy_class.__name__ for m in special}
        if names | classes:
            offenders[rel] = sorted(names | classes)
    assert not offenders, json.dumps(offenders)
