"""Who may talk to the browser servers: the control port needs its own Origin and the session token; no
server opens viser's public share tunnel.

The control server steers a needle, so a websocket is accepted only when
- its `Origin` is this server's own address (`http://127.0.0.1:<port>`, `http://localhost:<port>`, the bind
  address): a page from any other site open in the bedside browser is refused, and
- it presents the per-session token: the printed URL carries it as `?token=...` (like Jupyter's); loading the
  page with it sets an HttpOnly, SameSite=Strict cookie that the page's websocket then sends. A raw client may
  put `?token=...` on the websocket URL instead. Without a valid token the page itself is refused too.
The observer server is view-only (no inputs exist on it) and takes no token; a browser's websocket to it must
still come from the observer's own page (Origin host = Host header), so a foreign page cannot read the scene.

The check runs in the websocket handshake (websockets' `process_request`, the hook viser 1.1.1 uses for its
HTTP server): a refused client never becomes a viser client, so no message of it is ever handled. viser
builds its `serve(...)` call inside its server thread, so `open_server` wraps `websockets.asyncio.server.serve`
for exactly that call (under a lock, restored before it returns). viser's share-URL request handler (which
would open a public tunnel to share.viser.studio for any client that asks) is replaced by one that refuses.
"""

from __future__ import annotations

import contextlib
import hmac
import http
import logging
import secrets
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qs, urlsplit

import viser
import websockets.asyncio.server
from viser import _messages
from websockets.datastructures import Headers
from websockets.http11 import Response

log = logging.getLogger(__name__)

TOKEN_PARAM = "token"
COOKIE_PREFIX = "breastnav_token_"
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")
_WILDCARD = ("0.0.0.0", "", "::")
_serve_lock = threading.Lock()


def new_token() -> str:
    """A fresh per-session token (URL-safe, 192 bits)."""
    return secrets.token_urlsafe(24)


@dataclass(frozen=True)
class Refusal:
    """A connection or request the guard turned away (kept for the session log and the tests)."""

    t: float
    reason: str
    origin: str
    path: str


class Guard:
    """The admission rules of one server (see the module docstring).

    Args:
        host: the bind address (its name is an allowed Origin host; a wildcard bind adds this machine's names).
        token: the session token, or None for a server that needs none (observers).
        same_origin_only: refuse a browser whose Origin is not the server's own page; raw clients (no Origin)
            are accepted only when `token` is None.
    """

    def __init__(self, *, host: str, token: str | None, same_origin_only: bool = True) -> None:
        if token is not None and (not isinstance(token, str) or len(token) < 16):
            raise ValueError(f"token: expected a string of at least 16 characters, got {token!r}")
        self.host = host
        self.token = token
        self.same_origin_only = same_origin_only
        self.port: int | None = None  # known once the server is bound; until then every websocket is refused
        self.refusals: deque[Refusal] = deque(maxlen=200)
        self.on_refusal: Callable[[Refusal], None] | None = None
        names = set(LOOPBACK_NAMES)
        if host in _WILDCARD:
            for name in (socket.gethostname(), socket.getfqdn()):
                if name:
                    names.add(name.lower())
        else:
            names.add(f"[{host}]" if ":" in host and not host.startswith("[") else host.lower())
        self._names = frozenset(names)

    @property
    def cookie_name(self) -> str:
        return f"{COOKIE_PREFIX}{self.port}"

    def allowed_origins(self) -> frozenset[str]:
        """The Origin values a browser page of this server sends (empty until the port is known)."""
        if self.port is None:
            return frozenset()
        return frozenset(f"http://{name}:{self.port}" for name in self._names)

    # ------------------------------------------------------------------------------------------- checks

    def _token_ok(self, request: Any) -> bool:
        if self.token is None:
            return True
        query = parse_qs(urlsplit(request.path).query)
        presented = list(query.get(TOKEN_PARAM, []))
        for cookie in request.headers.get_all("Cookie"):
            for part in cookie.split(";"):
                key, _, value = part.strip().partition("=")
                if key == self.cookie_name:
                    presented.append(value)
        return any(hmac.compare_digest(p.encode(), self.token.encode()) for p in presented)

    def websocket_refusal(self, request: Any) -> str | None:
        """Why this websocket handshake is refused, or None to accept it."""
        origin = request.headers.get("Origin")
        if self.port is None:
            return "server not ready"
        if origin is None:
            if self.token is not None:
                return "no Origin header"  # every browser sends one; a raw client must still show the token
        elif self.same_origin_only:
            host = request.headers.get("Host", "")
            own = origin.lower() in self.allowed_origins()
            same_page = self.token is None and origin.lower() == f"http://{host.lower()}"
            if not (own or same_page):
                return f"foreign Origin {origin}"
        if not self._token_ok(request):
            return "missing or wrong session token"
        return None

    def refuse(self, reason: str, request: Any) -> Response:
        refusal = Refusal(
            time.monotonic(), reason, request.headers.get("Origin", ""), urlsplit(request.path).path
        )
        self.refusals.append(refusal)
        log.warning("refused a connection to port %s: %s", self.port, reason)
        if self.on_refusal is not None:
            try:
                self.on_refusal(refusal)
            except Exception:  # noqa: BLE001 - logging a refusal must never let the request through
                log.exception("on_refusal callback failed")
        body = (
            "breastnav: refused (" + reason + "). Open the address breastnav printed when it started: it "
            "carries this session's token.\n"
        ).encode()
        headers = Headers([("Content-Type", "text/plain; charset=utf-8"), ("Content-Length", str(len(body)))])
        return Response(http.HTTPStatus.FORBIDDEN.value, "Forbidden", headers, body)

    def process_request(self, inner: Callable[[Any, Any], Any] | None) -> Callable[[Any, Any], Any]:
        """websockets' `process_request` around viser's (`inner`, its static HTTP server)."""

        def handler(connection: Any, request: Any) -> Any:
            if request.headers.get("Upgrade", "").lower() == "websocket":
                reason = self.websocket_refusal(request)
                return None if reason is None else self.refuse(reason, request)
            page = urlsplit(request.path).path in ("/", "/index.html")
            if self.token is not None and page and not self._token_ok(request):
                return self.refuse("page requested without the session token", request)
            response = inner(connection, request) if inner is not None else None
            if response is not None and self.token is not None and page and self.port is not None:
                response.headers["Set-Cookie"] = (
                    f"{self.cookie_name}={self.token}; Path=/; HttpOnly; SameSite=Strict"
                )
                response.headers["Cache-Control"] = "no-store"
            return response

        return handler

    def share_refused(self, client_id: int) -> None:
        """viser's share-URL request from a client: refused (no public tunnel is ever opened)."""
        refusal = Refusal(time.monotonic(), "share-URL request", "", f"client {client_id}")
        self.refusals.append(refusal)
        log.warning("refused a share-URL request from client %s on port %s", client_id, self.port)
        if self.on_refusal is not None:
            try:
                self.on_refusal(refusal)
            except Exception:  # noqa: BLE001
                log.exception("on_refusal callback failed")


def open_server(*, host: str, port: int, label: str, guard: Guard) -> viser.ViserServer:
    """A viser server whose websocket handshakes go through `guard` and that refuses share-URL requests.

    Args:
        host: bind address (viser's default would be all interfaces: always pass one).
        port: port to try first (viser moves to the next free one; `guard.port` is the one bound).
        label: the panel label.
        guard: the admission rules; its `port` is set here.
    """
    original = websockets.asyncio.server.serve

    def guarded_serve(*args: Any, process_request: Any = None, **kwargs: Any) -> Any:
        return original(*args, process_request=guard.process_request(process_request), **kwargs)

    with _serve_lock:
        websockets.asyncio.server.serve = guarded_serve  # type: ignore[assignment,misc]
        try:
            # viser prints its banner to stdout whatever `verbose` says; stdout is for JSON results.
            with contextlib.redirect_stdout(sys.stderr):
                server = viser.ViserServer(host=host, port=port, label=label, verbose=False)
        finally:
            websockets.asyncio.server.serve = original  # type: ignore[misc]
    guard.port = server.get_port()
    ws = server._websock_server
    for message_cls in (_messages.ShareUrlRequest, _messages.ShareUrlDisconnect):
        with contextlib.suppress(AssertionError, KeyError):
            ws.unregister_handler(message_cls)
    ws.register_handler(_messages.ShareUrlRequest, lambda client_id, _msg: guard.share_refused(client_id))
    return server


def url_with_token(base: str, token: str | None) -> str:
    """`base` with `?token=...` (the address to print and open)."""
    return base if token is None else f"{base}/?{TOKEN_PARAM}={token}"
