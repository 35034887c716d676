"""Screenshot of the running demo page, made through Debian's chromium (for the README).

Starts the web app in this process, runs the task for a few seconds with the best policy
that has a checkpoint (Diff-Control with Compare on, or else the expert), pauses it, opens
the page in headless chromium and saves a PNG.

    python scripts/screenshot_demo.py                      # docs/img/demo.png, duck task
    python scripts/screenshot_demo.py --task cosine --out docs/img/demo_cosine.png
    python scripts/screenshot_demo.py --task drum --hits 3 --view "Close-up (side)" \
        --out docs/img/demo_drum.png          # the first replan after the third hit
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
INSTRUCTIONS = {"duck": "scoop the duck out of the water", "drum": "hit the drum three times"}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="duck", choices=("duck", "drum", "cosine"))
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "img" / "demo.png")
    parser.add_argument(
        "--seconds", type=float, default=4.0, help="simulated seconds before the shot"
    )
    parser.add_argument(
        "--hits", type=int, default=0, help="drum: run on until this many hits are counted"
    )
    parser.add_argument("--view", default=None, help="the panel's View, e.g. 'Close-up (side)'")
    parser.add_argument("--width", type=int, default=1400)
    parser.add_argument("--height", type=int, default=860)
    args = parser.parse_args()
    if not Path(CHROMIUM).exists():
        print(f"screenshot_demo: {CHROMIUM} is missing (apt-get install chromium)", file=sys.stderr)
        return 2
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.path.insert(0, str(REPO))
    from playwright.sync_api import sync_playwright

    from app.web.server import DemoApp

    app = DemoApp(task=args.task, port=0, stream_hz=2.0)
    try:
        if args.view is not None and args.view not in app.panel.view.options:
            print(f"screenshot_demo: --view must be one of {app.panel.view.options}")
            return 2
        if args.task != "cosine":
            stage_run(app, args.task, args.seconds, args.hits)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": args.width, "height": args.height})
            page.set_default_timeout(90_000)
            page.goto(f"http://127.0.0.1:{app.port}/")
            page.get_by_text("Task", exact=True).wait_for()
            page.locator("canvas").first.wait_for()
            if args.view is not None:  # the view moves the cameras of connected clients
                app.panel.view.value = args.view
            time.sleep(4)  # meshes arrive, SwiftShader draws them
            # viser warns that WebGL is software-rendered: true here, noise in a picture.
            warning = page.get_by_text("Software WebGL rendering detected")
            if warning.count():
                page.mouse.click(args.width / 2, args.height - 5)
                page.evaluate(
                    "() => document.querySelectorAll('.mantine-Notification-root')"
                    ".forEach(n => n.remove())"
                )
            time.sleep(1)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(args.out))
            browser.close()
    finally:
        app.stop()
    print(f"screenshot_demo: wrote {args.out}")
    return 0


def stage_run(app, task: str, seconds: float, hits: int = 0) -> None:
    """Run the best available policy for `seconds` of simulated time (and, on the drum, until
    `hits` hits are counted and a replan after that is drawn), then pause."""
    panel, session = app.panel, app.session
    available = session.policies.available(task)
    if available.get("diff_control") is None:
        panel.policy.value = "Diff-Control"
        panel.compare.value = available.get("diffusion_policy") is None
    else:
        panel.policy.value = "Expert"
    panel.instruction.value = INSTRUCTIONS[task]
    if not panel.on_run():
        raise SystemExit(f"screenshot_demo: could not start a run: {panel.feedback.content}")
    steps = round(seconds / session.control_dt)
    deadline = time.monotonic() + 20 * seconds + 60

    # The step at which `hits` hits were first seen (-1: none asked for); the shot waits for a
    # plan made after it.
    counted_at: int | None = -1 if hits == 0 else None

    def drawn() -> bool:  # the latest replan's samples (and Compare's) are in the scene
        plan = session.drawn_plan
        if panel.policy.value == "Expert":
            return True
        return (
            plan is not None
            and plan.step > counted_at
            and len(plan.samples) == session.num_samples
            and (not panel.compare.value or plan.compare_samples is not None)
        )

    while session.readouts().status == "running" and time.monotonic() < deadline:
        if counted_at is None and (session.readouts().hits or 0) >= hits:
            counted_at = session.steps
        if session.steps >= steps and counted_at is not None and drawn():
            break
        time.sleep(0.05)
    panel.pause.value = True


if __name__ == "__main__":
    sys.exit(main())
