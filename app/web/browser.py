"""Debian's chromium, headless, for the browser tests and the screenshot scripts.

Playwright drives the system's `/usr/bin/chromium` (no browser download). It renders viser
through SwiftShader, slowly: tests and scripts stream at 1-2 Hz and read the page's state
through viser's own test hooks rather than screenshots where they can.
"""

from __future__ import annotations

from pathlib import Path

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def launch(playwright, headless: bool = True):
    """A chromium browser of `playwright` (a `sync_playwright()` context)."""
    if not CHROMIUM.exists():
        raise FileNotFoundError(f"{CHROMIUM} is missing (apt-get install chromium)")
    return playwright.chromium.launch(
        executable_path=str(CHROMIUM), headless=headless, args=CHROMIUM_ARGS
    )


def hide_notifications(page) -> None:
    """Remove viser's notifications (its "Software WebGL rendering detected" warning is true
    under SwiftShader and noise in a picture)."""
    page.evaluate(
        "() => document.querySelectorAll('.mantine-Notification-root, .mantine-Notifications-root')"
        ".forEach(n => n.remove())"
    )
