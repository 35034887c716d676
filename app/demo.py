"""`diffcontrol demo`: the browser demo at localhost.

Starts a viser server with one shared simulation, prints the URL and runs until Ctrl-C.
It binds 127.0.0.1 unless --host says otherwise (viser's own default is every interface);
a busy port is replaced by the next free one, said on the console. Only pages the demo itself
served may connect (see app/web/server.py); any other --host prints a warning and a URL with
an access token that every request must carry. A host that cannot be bound, or no free port,
is a one-line error.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time

from app.catalogue import task_names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--task", default="drum", help="first task shown: drum (default), duck or cosine"
    )
    parser.add_argument(
        "--host",
        default="127.0.0.1",
        help="interface to bind (default 127.0.0.1; any other needs the printed URL's token)",
    )
    parser.add_argument("--port", type=int, default=8080, help="port (the next free one if taken)")
    parser.add_argument(
        "--stream-hz",
        type=float,
        default=10.0,
        help="most frames per second sent to the browser (adapts down under load; 0 pauses)",
    )
    parser.add_argument("--device", default="cpu", help="torch device for the policies")


def run(args: argparse.Namespace) -> int:
    from app.cli import CliError

    # `kill` (SIGTERM) shuts down as cleanly as Ctrl-C. SIGINT is set explicitly: a process
    # started in the background by a non-interactive shell inherits it ignored, and Python
    # then leaves it ignored. Set first, so that start-up can be interrupted too.
    signal.signal(signal.SIGTERM, _raise_keyboard_interrupt)
    signal.signal(signal.SIGINT, signal.default_int_handler)

    if args.task not in task_names():
        raise CliError(f"unknown task {args.task!r}; expected one of {', '.join(task_names())}")
    if not 0 <= args.port <= 65535:
        raise CliError(f"--port should be between 0 and 65535, got {args.port}")
    if args.stream_hz < 0:
        raise CliError(f"--stream-hz should be 0 or more, got {args.stream_hz}")
    os.environ.setdefault("MUJOCO_GL", "egl")
    from policy.fast import set_inference_threads

    set_inference_threads()  # 1 thread unless DIFFCONTROL_THREADS: see docs/bench.md

    from functools import partial

    from app.checkpoints import load_executor
    from app.web.access import choose_port, is_loopback
    from app.web.policies import PolicyBook
    from app.web.server import DemoApp

    try:
        port = choose_port(args.host, args.port)
    except OSError as exc:
        raise CliError(f"could not start the server on {args.host}:{args.port}: {exc}") from None
    if port != args.port:
        print(f"diffcontrol demo: port {args.port} is busy; using {port}", flush=True)
    if not is_loopback(args.host):
        print(
            f"diffcontrol demo: warning: --host {args.host} lets other machines reach the demo; "
            "only a browser opened with the URL below (it carries an access token) may use it",
            file=sys.stderr,
            flush=True,
        )
    fast_loader = partial(load_executor, fast=True)
    try:
        app = DemoApp(
            task=args.task,
            host=args.host,
            port=port,
            stream_hz=args.stream_hz,
            # the fast path (policy.fast; eager where none can be built, said once)
            policies=PolicyBook(device=args.device, loader=fast_loader),
        )
    except OSError as exc:
        raise CliError(f"could not start the server on {args.host}:{port}: {exc}") from None
    url = (
        app.url.replace(f"http://{app.host}:", "http://localhost:")
        if is_loopback(app.host)
        else app.url
    )
    try:  # entered before the URL is printed: a Ctrl-C right after it still stops cleanly
        print(f"diffcontrol demo: open {url} in a browser (Ctrl-C to stop)", flush=True)
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        print("diffcontrol demo: stopping", file=sys.stderr, flush=True)
    finally:
        app.stop()
    return 0


def _raise_keyboard_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt
