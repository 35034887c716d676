"""The demo's own page still connects through the access gate, in a real browser: on
127.0.0.1, and on a non-loopback host through the printed URL with its token (the page then
holds the token as a cookie, which its websocket sends)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

CHROMIUM = Path("/usr/bin/chromium")
if not CHROMIUM.exists():
    pytest.skip("Debian's chromium is not installed (/usr/bin/chromium)", allow_module_level=True)
playwright_api = pytest.importorskip("playwright.sync_api", reason="pip install playwright")

from app.web.policies import PolicyBook  # noqa: E402
from app.web.server import DemoApp  # noqa: E402
from tests.test_app import fake_availability, loader  # noqa: E402

pytestmark = pytest.mark.browser
ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


@pytest.mark.parametrize("host", ["127.0.0.1", "0.0.0.0"])
def test_the_printed_url_opens_a_connected_page(host):
    app = DemoApp(
        task="cosine",
        host=host,
        port=0,
        stream_hz=0,
        policies=PolicyBook(availability=fake_availability, loader=loader),
    )
    try:
        url = app.url.replace("0.0.0.0", "127.0.0.1")
        with playwright_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=ARGS)
            try:
                page = browser.new_page()
                page.goto(url)
                deadline = time.monotonic() + 90
                while not app.server.get_clients() and time.monotonic() < deadline:
                    time.sleep(0.2)
                assert len(app.server.get_clients()) == 1
                if host != "127.0.0.1":
                    # Without the token the same page is refused.
                    other = browser.new_page()
                    response = other.goto(url.split("?")[0])
                    assert response.status == 403
            finally:
                browser.close()
    finally:
        app.stop()
