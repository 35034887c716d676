"""The `diffcontrol` command line.

Each subcommand lives in its own module of `app/` with two functions, `add_arguments(parser)`
and `run(args) -> int`. Those modules import only the standard library at the top and load
torch, MuJoCo or viser inside `run`, so `--help` is quick and `collect` never loads torch.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading

# name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("app.demo", "start the viser web app at localhost"),
    "collect": ("app.collect", "record scripted-expert demonstrations into a zarr dataset"),
    "train": ("app.train", "train a policy on a task's dataset (resumable)"),
    "eval": ("app.evaluate", "evaluate a trained policy; --json prints one JSON object last"),
    "bench": ("app.bench", "measure policy latency and simulation speed on this machine"),
    "reproduce": (
        "app.reproduce",
        "regenerate Table II, the perturbation experiments and the figures (docs/results)",
    ),
    "cosine-report": (
        "app.cosine_report",
        "the toy cosine experiment: table, results.json and figure (docs/cosine)",
    ),
}


class CliError(Exception):
    """A bad input the user can fix; printed as one line, exit status 2."""


# Seeds feed numpy, gymnasium and torch generators, which take non-negative integers below
# 2**64; 32 bits leave room for the offsets commands add (evaluation seeds are 10000 + s + i).
SEED_LIMIT = 2**32


def seed_type(text: str) -> int:
    """argparse `type=` for a --seed: a whole number in [0, 2**32)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"should be a whole number, got {text!r}") from None
    if not 0 <= value < SEED_LIMIT:
        raise argparse.ArgumentTypeError(f"should be between 0 and {SEED_LIMIT - 1}, got {value}")
    return value


def wrapper_arguments(argv: list[str] | None) -> tuple[list[str], list[str]]:
    """A script that wraps a `diffcontrol` command: its own arguments (before `--`) and those it
    hands on (after), from `argv` or the command line."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        return argv, []
    return argv[: argv.index("--")], argv[argv.index("--") + 1 :]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="diffcontrol",
        description="Diff-Control: a stateful diffusion policy, its baselines, simulated UR5e "
        "tasks and a browser demo.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        module = importlib.import_module(module_name)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def _is_user_error(exc: BaseException) -> bool:
    from policy.errors import PolicyError
    from scenes.errors import SceneError

    return isinstance(exc, CliError | PolicyError | SceneError)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    args.argv = argv[1:]  # the subcommand's own arguments, for the results files it writes
    if threading.current_thread() is threading.main_thread():
        # Explicitly: a command started in the background by a non-interactive shell
        # inherits SIGINT ignored, and Python then leaves it ignored (kill -INT did nothing).
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return int(args._run(args) or 0)
    except Exception as exc:
        if not _is_user_error(exc):
            raise
        print(f"diffcontrol {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        _close_progress_bars()  # so that the message starts a line of its own
        print(f"diffcontrol {args.command}: interrupted", file=sys.stderr)
        return 130


def _close_progress_bars() -> None:
    """End every progress bar still drawn (one interrupted mid-construction, or never closed)."""
    tqdm_module = sys.modules.get("tqdm")
    if tqdm_module is None:
        return
    for bar in list(getattr(tqdm_module.tqdm, "_instances", ())):
        # A bar interrupted during its first draw has no `last_print_t` yet, and its close()
        # then writes nothing: end its line here.
        drawn_fully = hasattr(bar, "last_print_t")
        bar.close()
        if not drawn_fully and getattr(bar, "fp", None) is not None:
            bar.fp.write("\n")


if __name__ == "__main__":
    # Under `python -m app.cli` (e.g. torchrun) this file is `__main__`; run the imported
    # module so that the CliError the subcommands raise is the class caught above.
    from app.cli import main as _main

    sys.exit(_main())
