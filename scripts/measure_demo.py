"""Measure the demo with a real browser attached: real-time factor, frames sent per second,
what the browser reports it draws, and policy latency (median over the run's replans) for
Diff-Control (Compare on), Diffusion Policy and Expert, 20 s each.

    python scripts/measure_demo.py [--task duck|drum] [--seconds 20] [--stream-hz 10]
        [--samples 8] [--sync] [--eager]

Uses the shipped checkpoints and Debian's chromium (headless, SwiftShader), and runs the demo
as `diffcontrol demo` does: the fast path, asynchronous replanning (`--eager`, `--sync`: the
eager policies, the world waiting for each window, as before issue 12). Also prints the
windows that came late and the median delay in control steps. The table in docs/app.md comes
from this script; say the machine and its load (`uptime`, printed before and after) beside it.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="duck", choices=("duck", "drum"))
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--stream-hz", type=float, default=10.0)
    parser.add_argument("--samples", type=int, default=8)
    parser.add_argument("--sync", action="store_true", help="the world waits for each window")
    parser.add_argument("--eager", action="store_true", help="no fast path")
    args = parser.parse_args()
    from functools import partial

    from app.checkpoints import load_executor
    from app.web.policies import PolicyBook
    from policy.fast import set_inference_threads

    set_inference_threads()  # as `diffcontrol demo`
    print(f"load before: {os.getloadavg()[0]:.2f}", flush=True)

    from playwright.sync_api import sync_playwright

    from app.web import browser as chromium
    from app.web.server import DemoApp
    from app.web.tasks import TASKS

    app = DemoApp(
        task=args.task,
        port=0,
        stream_hz=args.stream_hz,
        policies=PolicyBook(loader=partial(load_executor, fast=not args.eager)),
        asynchronous=not args.sync,
    )
    panel, session = app.panel, app.session
    try:
        with sync_playwright() as pw:
            browser = chromium.launch(pw)
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.goto(app.url)
            page.get_by_text("Task", exact=True).wait_for(timeout=120_000)
            time.sleep(3)
            print(
                "| Policy | Policy latency (ms) | Late windows | Delay (steps) | Real-time factor "
                "| Frames sent per second | Browser draws (frames/s) |"
            )
            print("| --- | --- | --- | --- | --- | --- | --- |")
            for method, compare in (
                ("Diff-Control", True),
                ("Diffusion Policy", False),
                ("Expert", False),
            ):
                panel.policy.value = method
                panel.samples.value = args.samples
                panel.compare.value = compare
                panel.instruction.value = TASKS[args.task].first_instruction
                if not panel.on_run():
                    print(f"| {method} | could not start: {panel.feedback.content} |")
                    continue
                steps0, frames0 = session.steps, session.rate.frames_sent
                t0 = time.monotonic()
                latencies, drawn, delays = [], [], []
                while time.monotonic() - t0 < args.seconds and session.frame.status == "running":
                    time.sleep(0.2)
                    frame = session.frame
                    if frame.latency_ms is not None:
                        latencies.append(frame.latency_ms)
                    if frame.browser_hz is not None:
                        drawn.append(frame.browser_hz)
                    if frame.delay_steps is not None:
                        delays.append(frame.delay_steps)
                frame = session.frame
                dt = time.monotonic() - t0
                rtf = (session.steps - steps0) * session.control_dt / dt
                fps = (session.rate.frames_sent - frames0) / dt
                latency = f"{np.median(latencies):.0f}" if latencies else "-"
                browser_fps = f"{np.median(drawn):.1f}" if drawn else "-"
                label = f"{args.task}, {method}" + (
                    f", Compare on, {args.samples} + {args.samples} samples" if compare else ""
                )
                late = f"{frame.late_windows} of {frame.replans}"
                delay = f"{np.median(delays):.0f}" if delays else "-"
                print(
                    f"| {label} | {latency} | {late} | {delay} | {rtf:.2f} | {fps:.1f} "
                    f"| {browser_fps} |",
                    flush=True,
                )
                panel.reset.value = True
            browser.close()
    finally:
        app.stop()
    print(f"load after: {os.getloadavg()[0]:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
