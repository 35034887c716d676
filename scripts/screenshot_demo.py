"""Screenshots of the running demo page, through Debian's chromium (README and docs pictures).

Starts the web app in this process with its defaults (Diff-Control, Compare on, the task's
first instruction, the close-up view), presses Run as a person would, pauses at the moment
asked for, opens the page in headless chromium and saves a PNG.

    python scripts/screenshot_demo.py                  # docs/img/demo.png: the drum after the
                                                       # third hit, at the hover pose
    python scripts/screenshot_demo.py --task duck --out docs/img/demo_duck.png --seconds 3
    python scripts/screenshot_demo.py --task cosine --out docs/img/demo_cosine.png

Drum: by default the shot is the first replan after the third hit at which Diffusion
Policy's windows are split between striking and hovering while Diff-Control's keep to one
mode (`--any-replan`: the first replan after the third hit, whatever it shows); the script
prints which replan it was and both methods' strike counts.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="drum", choices=("duck", "drum", "cosine"))
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "img" / "demo.png")
    parser.add_argument(
        "--seconds", type=float, default=3.0, help="duck: simulated seconds before the shot"
    )
    parser.add_argument(
        "--hits", type=int, default=3, help="drum: hits counted before the shot (default 3)"
    )
    parser.add_argument(
        "--any-replan",
        action="store_true",
        help="drum: the first replan after --hits hits, not the first with split windows",
    )
    parser.add_argument("--view", default=None, help="the panel's View (default: the page's)")
    parser.add_argument("--seed", type=int, default=0, help="the first episode's seed")
    parser.add_argument(
        "--episodes",
        type=int,
        default=6,
        help="drum: episodes tried (Reset, Run) until the moment asked for comes",
    )
    parser.add_argument("--width", type=int, default=1400)
    parser.add_argument("--height", type=int, default=900)
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.path.insert(0, str(REPO))
    from playwright.sync_api import sync_playwright

    from app.web import browser as chromium
    from app.web.server import DemoApp

    if not chromium.CHROMIUM.exists():
        print(f"screenshot_demo: {chromium.CHROMIUM} is missing (apt-get install chromium)")
        return 2
    # The world waits at each replan for the drawn windows, so that they start where the
    # tool is when the picture is taken.
    moment = Moment(args)
    app = DemoApp(task=args.task, port=0, stream_hz=2.0, wait_for_overlays=True, pause_when=moment)
    try:
        if args.view is not None:
            if args.view not in app.panel.view.options:
                print(f"screenshot_demo: --view must be one of {app.panel.view.options}")
                return 2
            app.panel.view.value = args.view
        app.session.request_reset(seed=args.seed).result(60)
        if args.task != "cosine":
            for _ in range(args.episodes if args.task == "drum" else 1):
                found, line = stage_run(app, args)
                print(f"{line} (episode seed {app.session.seed})")
                if found:
                    break
                app.panel.reset.value = True
        with sync_playwright() as p:
            browser = chromium.launch(p)
            page = browser.new_page(viewport={"width": args.width, "height": args.height})
            # A software-rendered page on a busy machine can take minutes per frame.
            page.set_default_timeout(900_000)
            page.goto(app.url)
            page.get_by_text("Task", exact=True).wait_for()
            page.locator("canvas").first.wait_for()
            app.session.sync()
            time.sleep(10)  # meshes, labels and the plot arrive; SwiftShader draws them
            # Nothing changes any more: stop streaming so the page only has the shot to draw.
            app.session.set_stream_hz(0)
            chromium.hide_notifications(page)
            time.sleep(2)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(args.out))
            browser.close()
    finally:
        app.stop()
    print(f"screenshot_demo: wrote {args.out}")
    return 0


class Moment:
    """Decides, on the simulation thread, at which complete replan the world pauses."""

    def __init__(self, args) -> None:
        from app.web.tasks import TASKS

        self.args = args
        self.view = TASKS[args.task]
        self.found: str | None = None
        self.hits_seen_at: int | None = None

    def __call__(self, plan, info) -> bool:
        args = self.args
        if args.task == "duck":
            if plan.step * 0.1 >= args.seconds:
                self.found = f"duck, the replan at step {plan.step}"
            return self.found is not None
        hits = int(info.get("hits", 0))
        if self.hits_seen_at is None and hits >= args.hits:
            self.hits_seen_at = plan.step
        if self.hits_seen_at is None or plan.compare_samples is None:
            return False
        mine = self.view.spread(plan.samples, plan.target, None)
        other = self.view.spread(plan.compare_samples, plan.target, None)
        if args.any_replan or (other.minority > 0 and mine.minority == 0):
            self.found = (
                f"drum, the replan at step {plan.step} ({hits} hits): {mine.text} "
                f"(Diff-Control), {other.text} (Diffusion Policy)"
            )
            return True
        return False


def stage_run(app, args) -> tuple[bool, str]:
    """Press Run with the page's defaults and wait until the world pauses at the moment;
    returns whether it came and a line saying what the picture shows."""
    panel, session = app.panel, app.session
    moment = session.pause_when
    moment.found, moment.hits_seen_at = None, None
    if not panel.on_run():
        raise SystemExit(f"screenshot_demo: could not start a run: {panel.feedback.content}")
    deadline = time.monotonic() + 1200
    while time.monotonic() < deadline and session.frame.status == "running":
        time.sleep(0.1)
    frame = session.sync()
    if moment.found is not None and frame.status == "paused":
        return True, f"screenshot_demo: {moment.found}"
    panel.pause.value = True
    return False, f"screenshot_demo: the run ended first ({frame.status})"


if __name__ == "__main__":
    sys.exit(main())
