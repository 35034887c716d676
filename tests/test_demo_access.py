"""Who may drive the demo: only pages it served itself, at the address it serves.

A hostile web page the user visits can open a websocket to localhost:8080, and DNS
rebinding can make its own name resolve to 127.0.0.1; both are refused at the handshake
(403), before viser sees the connection. The demo's own page still connects and gets the
scene. On a non-loopback --host every request needs the printed URL's token. A host that
cannot be bound, or no free port, ends the command with one line instead of a hang.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import urllib.error
import urllib.request
from pathlib import Path

import pytest
import viser
import websockets.sync.client
from websockets.exceptions import InvalidStatus

from app.web.policies import PolicyBook
from app.web.server import DemoApp
from tests.test_app import fake_availability, loader

REPO = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main(sys.argv[1:]))"]
SUBPROTOCOL = f"viser-v{viser.__version__}"


def handshake(port: int, host: str, origin: str | None, path: str = "/", cookie: str = "") -> str:
    """Send a websocket handshake with the given Host and Origin; returns the status line."""
    lines = [
        f"GET {path} HTTP/1.1",
        f"Host: {host}",
        "Upgrade: websocket",
        "Connection: Upgrade",
        "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==",
        "Sec-WebSocket-Version: 13",
        f"Sec-WebSocket-Protocol: {SUBPROTOCOL}",
    ]
    if origin is not None:
        lines.append(f"Origin: {origin}")
    if cookie:
        lines.append(f"Cookie: {cookie}")
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        reply = sock.recv(4096).decode(errors="replace")
    return reply.splitlines()[0] if reply else ""


def get(url: str, host: str | None = None) -> tuple[int, dict, bytes]:
    request = urllib.request.Request(url, headers={"Host": host} if host else {})
    try:
        with urllib.request.urlopen(request, timeout=10) as response:
            return response.status, dict(response.headers), response.read()
    except urllib.error.HTTPError as exc:
        return exc.code, dict(exc.headers), exc.read()


@pytest.fixture(scope="module")
def app():
    app = DemoApp(
        task="cosine",
        port=0,
        stream_hz=0,
        policies=PolicyBook(availability=fake_availability, loader=loader),
    )
    yield app
    app.stop()


def test_the_demos_own_page_connects_and_receives_the_scene(app):
    origin = f"http://127.0.0.1:{app.port}"
    status, _, body = get(f"{origin}/")
    assert status == 200 and b"<html" in body.lower()
    assert handshake(app.port, f"127.0.0.1:{app.port}", origin).startswith("HTTP/1.1 101")
    assert handshake(app.port, f"localhost:{app.port}", f"http://localhost:{app.port}").startswith(
        "HTTP/1.1 101"
    )
    with websockets.sync.client.connect(
        f"ws://127.0.0.1:{app.port}", origin=origin, subprotocols=[SUBPROTOCOL]
    ) as ws:
        assert len(ws.recv(timeout=10)) > 0  # the scene's first messages arrive


@pytest.mark.parametrize(
    "origin",
    ["http://evil.example", "http://127.0.0.1:1", "null", "https://localhost.evil.example"],
)
def test_a_cross_origin_handshake_is_refused(app, origin):
    assert handshake(app.port, f"127.0.0.1:{app.port}", origin) == "HTTP/1.1 403 Forbidden"
    with pytest.raises(InvalidStatus) as caught:
        websockets.sync.client.connect(
            f"ws://127.0.0.1:{app.port}", origin=origin, subprotocols=[SUBPROTOCOL]
        )
    assert caught.value.response.status_code == 403


def test_a_foreign_host_header_is_refused_dns_rebinding(app):
    # A rebinding page is same-origin with itself, so its Origin matches its Host: the Host
    # is what gives it away.
    evil = f"rebind.evil.example:{app.port}"
    assert handshake(app.port, evil, f"http://{evil}") == "HTTP/1.1 403 Forbidden"
    assert handshake(app.port, f"127.0.0.1:{app.port + 1}", None) == "HTTP/1.1 403 Forbidden"
    status, _, body = get(f"http://127.0.0.1:{app.port}/", host=evil)
    assert status == 403 and b"not this demo's address" in body


def test_a_non_loopback_host_requires_the_printed_token():
    app = DemoApp(
        task="cosine",
        host="0.0.0.0",
        port=0,
        stream_hz=0,
        policies=PolicyBook(availability=fake_availability, loader=loader),
    )
    try:
        assert app.token and app.url.endswith(f":{app.port}/?token={app.token}")
        base = f"http://127.0.0.1:{app.port}"
        host = f"127.0.0.1:{app.port}"
        assert get(f"{base}/")[0] == 403
        assert get(f"{base}/?token=wrong")[0] == 403
        status, headers, body = get(f"{base}/?token={app.token}")
        assert status == 200 and b"<html" in body.lower()
        cookie = headers["Set-Cookie"].split(";")[0]
        assert cookie == f"diffcontrol_token={app.token}"
        # The page's websocket carries the cookie it was given (or the token in its URL).
        assert handshake(app.port, host, base, cookie=cookie).startswith("HTTP/1.1 101")
        assert handshake(app.port, host, base, path=f"/?token={app.token}").startswith(
            "HTTP/1.1 101"
        )
        assert handshake(app.port, host, base) == "HTTP/1.1 403 Forbidden"
        assert handshake(app.port, host, "http://evil.example", cookie=cookie) == (
            "HTTP/1.1 403 Forbidden"
        )
    finally:
        app.stop()


def run_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    env = dict(os.environ, DIFFCONTROL_ASSETS=str(REPO / "tests" / "no-assets"))
    return subprocess.run(
        [*CLI, "demo", "--task", "cosine", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.parametrize(
    "host, says",
    [("203.0.113.7", "cannot listen on 203.0.113.7"), ("no-such-host.invalid", "not a known")],
)
def test_an_unbindable_host_exits_with_one_line(host, says):
    proc = run_cli("--host", host, "--port", "0")
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr.strip().splitlines()
    assert says in err[-1] and "Traceback" not in proc.stderr, proc.stderr


def test_a_busy_last_port_exits_with_one_line():
    with socket.socket() as busy:
        try:
            busy.bind(("127.0.0.1", 65535))
        except OSError:
            pytest.skip("port 65535 is taken on this machine")
        busy.listen()
        proc = run_cli("--port", "65535")
    assert proc.returncode == 2, proc.stderr
    assert "port 65535 is busy" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def test_a_non_loopback_host_warns_and_prints_a_token_url_and_start_up_can_be_interrupted():
    env = dict(os.environ, DIFFCONTROL_ASSETS=str(REPO / "tests" / "no-assets"))
    # SIGINT inherited ignored (a background job of a script); it arrives during start-up,
    # right after the warning, while the server and the simulation are being built.
    proc = subprocess.Popen(
        [*CLI, "demo", "--task", "cosine", "--host", "0.0.0.0", "--port", "0"],
        cwd=REPO,
        env=env,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines = []
    watchdog = threading.Timer(90, proc.kill)  # a demo that never stops must not hang the test
    watchdog.start()
    try:
        for line in proc.stdout:
            lines.append(line)
            if "warning" in line:
                proc.send_signal(signal.SIGINT)
                break
        out, _ = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        raise AssertionError("SIGINT during start-up did not stop the demo:\n" + out) from None
    finally:
        watchdog.cancel()
    text = "".join(lines) + out
    assert "--host 0.0.0.0 lets other machines reach the demo" in text
    assert proc.returncode in (0, 130), (
        text
    )  # not -9: the watchdog had to kill it  # stopped during start-up (130) or just after
    assert "Traceback" not in text
    if "open http://" in text:
        assert "/?token=" in text.split("open http://")[1].split()[0]
