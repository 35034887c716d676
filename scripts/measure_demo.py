"""Measure the demo with a real browser attached: real-time factor, frames sent per second and
policy latency (median over the run's replans) for Diff-Control (Compare on), Diffusion
Policy and Expert, 20 s each.

    python scripts/measure_demo.py [--task duck|drum] [--seconds 20]

Uses the shipped checkpoints and Debian's chromium (headless, SwiftShader) at --stream-hz 10.
The table in docs/app.md comes from this script.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import screenshot_demo as shot  # noqa: E402  (its chromium flags and instructions)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="duck", choices=("duck", "drum"))
    parser.add_argument("--seconds", type=float, default=20.0)
    args = parser.parse_args()

    from playwright.sync_api import sync_playwright

    from app.web.server import DemoApp

    app = DemoApp(task=args.task, port=0, stream_hz=10)
    panel = app.panel
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path="/usr/bin/chromium", headless=True, args=shot.CHROMIUM_ARGS
            )
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(app.url)
            page.get_by_text("Task", exact=True).wait_for(timeout=90_000)
            time.sleep(3)
            print("| Policy | Policy latency (ms) | Real-time factor | Frames sent per second |")
            print("| --- | --- | --- | --- |")
            for method, compare in (
                ("Diff-Control", True),
                ("Diffusion Policy", False),
                ("Expert", False),
            ):
                panel.policy.value = method
                panel.samples.value = 8
                panel.compare.value = compare
                panel.instruction.value = shot.INSTRUCTIONS[args.task]
                panel.on_run()
                steps0, frames0 = app.session.steps, app.session.rate.frames_sent
                t0 = time.monotonic()
                latencies = []  # the readout every 0.2 s: each replan's value, ~4 times
                while (
                    time.monotonic() - t0 < args.seconds
                    and app.session.readouts().status == "running"
                ):
                    time.sleep(0.2)
                    latency = app.session.readouts().latency_ms
                    if latency is not None:
                        latencies.append(latency)
                dt = time.monotonic() - t0
                rtf = (app.session.steps - steps0) * 0.1 / dt
                fps = (app.session.rate.frames_sent - frames0) / dt
                latency = float(np.median(latencies)) if latencies else None
                label = f"{args.task}, {method}" + (
                    ", Compare on, 8 + 8 samples" if compare else ""
                )
                print(
                    f"| {label} | {f'{latency:.0f}' if latency is not None else '-'} | {rtf:.2f} | {fps:.1f} |",
                    flush=True,
                )
            browser.close()
    finally:
        app.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
