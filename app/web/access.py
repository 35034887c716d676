"""Who may connect to the demo: the Host and Origin check, the access token, the port.

viser's websocket accepts any Origin and checks no Host header, so any web page the user
visits (and DNS rebinding) could drive the demo. `AccessGate` checks every HTTP request and
websocket handshake first: the Host header must name this server (its address and the port it
serves), a browser's Origin must be that same host and port, and on a non-loopback interface
the access token of the printed URL must come with it (as `?token=` or the cookie the page
receives with it). Refused requests get 403 and never reach viser.
"""

from __future__ import annotations

import contextlib
import errno
import hmac
import http
import ipaddress
import socket
import threading
from collections.abc import Callable, Iterator
from http.cookies import SimpleCookie
from urllib.parse import parse_qs, urlsplit

LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
TOKEN_COOKIE = "diffcontrol_token"


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def choose_port(host: str, port: int) -> int:
    """`port` if it can be bound on `host`, else the next free one above it; 0 stays 0.

    Raises OSError with a one-line reason for a host this machine cannot listen on, or when
    no port from `port` to 65535 is free (viser itself would then wait forever).
    """
    try:
        family, kind, proto, _, address = socket.getaddrinfo(
            host, None, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )[0]
    except socket.gaierror as exc:
        raise OSError(f"--host {host!r} is not a known address ({exc.strerror})") from None
    for candidate in [0] if port == 0 else range(port, 65536):
        with socket.socket(family, kind, proto) as sock:
            # As asyncio's server does, so a port in TIME_WAIT counts as free in both.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind((address[0], candidate, *address[2:]))
            except OSError as exc:
                if exc.errno == errno.EADDRINUSE:
                    continue
                raise OSError(f"cannot listen on {host}: {exc.strerror}") from None
        return candidate
    raise OSError(f"port {port} is busy and so is every port above it up to 65535")


class AccessGate:
    """Decides, for each HTTP request and websocket handshake, whether it may reach viser.

    Args:
        host: the interface served ("127.0.0.1", "0.0.0.0", a name or address).
        port: returns the port actually served (known once the server is bound).
        token: required on every request when not None (non-loopback hosts).
    """

    def __init__(self, host: str, port: Callable[[], int], token: str | None) -> None:
        self.host = host
        self.port = port
        self.token = token
        names = {*LOOPBACK_NAMES, host.lower()}
        self.any_address = host in ("0.0.0.0", "::", "")
        if self.any_address:
            # Served on every interface: the machine's own names too. Any IP literal is
            # accepted below (DNS rebinding needs a name that resolves to this machine).
            names |= {socket.gethostname().lower(), socket.getfqdn().lower()}
        self.names = names

    def refusal(self, request) -> tuple[http.HTTPStatus, str] | None:
        """None to let `request` (a websockets.http11.Request) through, else (status, why)."""
        host_header = request.headers.get("Host", "")
        if not self._host_is_ours(host_header):
            return http.HTTPStatus.FORBIDDEN, f"Host {host_header!r} is not this demo's address"
        origin = request.headers.get("Origin")
        if origin is not None and not self._origin_is_ours(origin, host_header):
            return http.HTTPStatus.FORBIDDEN, f"cross-origin request from {origin!r} refused"
        if self.token is not None and not hmac.compare_digest(
            self._presented_token(request), self.token
        ):
            return http.HTTPStatus.FORBIDDEN, "open the demo with the URL it printed (token)"
        return None

    def _host_is_ours(self, host_header: str) -> bool:
        try:
            parts = urlsplit(f"//{host_header}")
            name, port = (parts.hostname or "").lower(), parts.port
        except ValueError:
            return False
        if port != self.port():
            return False
        if name in self.names:
            return True
        if self.any_address:
            try:
                ipaddress.ip_address(name)
                return True
            except ValueError:
                return False
        return False

    def _origin_is_ours(self, origin: str, host_header: str) -> bool:
        try:
            parts = urlsplit(origin)
        except ValueError:
            return False
        return parts.scheme in ("http", "https") and parts.netloc.lower() == host_header.lower()

    @staticmethod
    def _presented_token(request) -> str:
        query = parse_qs(urlsplit(request.path).query).get("token")
        if query:
            return query[0]
        cookie = SimpleCookie()
        with contextlib.suppress(Exception):
            cookie.load(request.headers.get("Cookie", ""))
        morsel = cookie.get(TOKEN_COOKIE)
        return morsel.value if morsel is not None else ""


_serve_patch_lock = threading.Lock()


@contextlib.contextmanager
def gated_websockets(gate: AccessGate) -> Iterator[None]:
    """While a ViserServer is being built, route its requests through `gate` first.

    viser starts its server with `websockets.asyncio.server.serve(..., process_request=...)`
    and offers no hook of its own; this wraps that call (only while the server starts, under
    a lock) so the gate runs before viser's own request handler.
    """
    import websockets.asyncio.server as ws_server

    original = ws_server.serve

    def serve(*args, process_request=None, **kwargs):
        def guarded(connection, request):
            refused = gate.refusal(request)
            if refused is not None:
                status, why = refused
                return connection.respond(status, f"diffcontrol demo: {why}\n")
            response = None if process_request is None else process_request(connection, request)
            if gate.token is not None and response is not None and hasattr(response, "headers"):
                # The page's websocket (and its later requests) then carry the token.
                response.headers["Set-Cookie"] = (
                    f"{TOKEN_COOKIE}={gate.token}; Path=/; HttpOnly; SameSite=Strict"
                )
            return response

        return original(*args, process_request=guarded, **kwargs)

    with _serve_patch_lock:
        ws_server.serve = serve
        try:
            yield
        finally:
            ws_server.serve = original
