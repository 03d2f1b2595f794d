"""Access to the server: the allowed hosts, the token, the same-origin rule, and the
``Guard`` middleware that applies them (and a body size limit) to every request and
WebSocket upgrade before any route sees it.

- The ``Host`` a request names must be on the server's allow-list (``allowed_hosts``:
  127.0.0.1, localhost, [::1], ``--host`` and each ``--allowed-host``), token or not: a page
  on a domain that resolves to 127.0.0.1 (DNS rebinding) names its own domain and is refused.
- With ``--token`` every request and upgrade carries it, in one of three equivalent forms,
  read by one rule (``token_from_headers``): ``Authorization: Bearer TOKEN``, the query
  ``?token=TOKEN``, or the ``ripdash_token`` cookie that ``/?token=TOKEN`` sets for the page.
- A request with an ``Origin`` comes from a page of this server (same host and port).
"""

from __future__ import annotations

import json
import secrets
import socket
from http.cookies import SimpleCookie
from typing import TYPE_CHECKING
from urllib.parse import parse_qs, urlsplit

from fastapi import HTTPException, Request

if TYPE_CHECKING:
    from .state import AppState, Settings

TOKEN_COOKIE = "ripdash_token"
#: the largest request body accepted (bytes): every request model is a few hundred bytes
MAX_BODY = 64 * 1024
TOKEN_MESSAGE = "this server needs a token: send 'Authorization: Bearer TOKEN', add ?token=TOKEN, or open /?token=TOKEN once (the page keeps it in a cookie)"
#: the names every server answers to: the loopback ones
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
#: bind addresses that name every interface, not a host anybody connects by
WILDCARDS = ("0.0.0.0", "::")


def token_ok(state: "AppState", supplied: str | None) -> bool:
    tok = state.settings.token
    return not tok or (supplied is not None and secrets.compare_digest(supplied.encode(), tok.encode()))


def check_token(state: "AppState", supplied: str | None) -> None:
    if not token_ok(state, supplied):
        raise HTTPException(401, TOKEN_MESSAGE)


def token_from_headers(headers: dict[str, str], query: str) -> str | None:
    """The one rule for the token's three forms (``headers`` lower-cased): the first present
    of ``Authorization: Bearer``, ``?token=`` and the page's cookie is the one checked."""
    auth = headers.get("authorization", "")
    if auth[:7].lower() == "bearer ":
        return auth[7:].strip()
    q = parse_qs(query).get("token")
    if q:
        return q[0]
    jar = SimpleCookie()
    try:
        jar.load(headers.get("cookie", ""))
    except Exception:
        return None
    return jar[TOKEN_COOKIE].value if TOKEN_COOKIE in jar else None


def token_from(request: Request) -> str | None:
    return token_from_headers({k.lower(): v for k, v in request.headers.items()}, request.url.query)


def host_name(host: str | None) -> str | None:
    """``"Name:8000"`` / ``"[::1]:8000"`` (a ``Host`` header) -> ``"name"`` / ``"::1"``; None
    when it does not parse."""
    if not host or any(ch.isspace() for ch in host):
        return None
    try:
        h = urlsplit("//" + host)
        h.port  # noqa: B018 (a bad port raises)
    except ValueError:
        return None
    if h.username is not None or h.password is not None or h.path or h.query or h.fragment:
        return None
    return (h.hostname or "").lower() or None


def allowed_hosts(settings: "Settings") -> frozenset[str]:
    """The host names a request may name: the loopback ones, ``--host`` and every
    ``--allowed-host``; a wildcard ``--host`` (0.0.0.0, ::) adds this machine's name and
    the addresses it resolves to (any other name it is reached by: ``--allowed-host``)."""
    names = {*LOOPBACK_HOSTS, *(h.strip().lower().strip("[]") for h in settings.allowed_hosts)}
    host = settings.host.strip().lower().strip("[]")
    if host in WILDCARDS:
        me = socket.gethostname().lower()
        names.add(me)
        try:
            names.update(str(ai[4][0]).lower() for ai in socket.getaddrinfo(me, None))
        except OSError:
            pass
    else:
        names.add(host)
    return frozenset(names)


def host_message(host: str | None) -> str:
    if not host:
        return "a request must name the server in its Host header"
    return (f"Host {host[:100]!r} is not a name of this server (allowed: 127.0.0.1, localhost and rip serve's --host; "
            "rip serve --allowed-host NAME adds one)")


def same_origin(origin: str, host: str | None) -> bool:
    """``Origin`` names the server the request was sent to (its ``Host``)."""
    if not host:
        return False
    u = urlsplit(origin)
    if u.scheme not in ("http", "https") or not u.hostname:
        return False
    default = 443 if u.scheme == "https" else 80
    try:
        o_port = u.port or default
    except ValueError:
        return False
    h = urlsplit("//" + host)
    try:
        h_port = h.port or default
    except ValueError:
        return False
    return (u.hostname or "").lower() == (h.hostname or "").lower() and o_port == h_port


class Guard:
    """ASGI middleware in front of every route and socket: a ``Host`` off the allow-list
    and a foreign ``Origin`` get 403 (requests and WebSocket upgrades, token or not); with
    a token set, everything needs it (``token_from_headers``: its three forms); bodies over
    ``MAX_BODY`` get 413 before they are read to the end."""

    def __init__(self, app, state: "AppState") -> None:
        self.app, self.state = app, state
        self._hosts: tuple[tuple, frozenset[str]] = ((), frozenset())

    def hosts(self) -> frozenset[str]:
        """``allowed_hosts`` of the settings as they are now (worked out again if changed)."""
        st = self.state.settings
        key = (st.host, tuple(st.allowed_hosts))
        if self._hosts[0] != key:
            self._hosts = (key, allowed_hosts(st))
        return self._hosts[1]

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        ws = scope["type"] == "websocket"
        host = headers.get("host")
        if host_name(host) not in self.hosts():
            if ws:
                return await _deny_ws(scope, send, 403, host_message(host))
            return await _plain(send, 403, host_message(host))
        origin = headers.get("origin")
        if origin is not None and not same_origin(origin, headers.get("host")):
            msg = f"cross-origin requests are refused (Origin {origin[:100]!r} is not this server)"
            if ws:
                return await _deny_ws(scope, send, 403, msg)
            return await _plain(send, 403, msg)
        if not token_ok(self.state, token_from_headers(headers, scope.get("query_string", b"").decode("latin-1"))):
            if ws:  # refused at the upgrade: the socket never opens
                return await _deny_ws(scope, send, 401, TOKEN_MESSAGE)
            if scope.get("path") == "/" and scope.get("method") in ("GET", "HEAD"):
                return await _plain(send, 401, TOKEN_MESSAGE, html=TOKEN_PAGE)  # a person opened the page
            return await _plain(send, 401, TOKEN_MESSAGE)
        if ws:
            return await self.app(scope, receive, send)
        try:
            length = int(headers.get("content-length", "0") or 0)
        except ValueError:
            return await _plain(send, 400, "Content-Length must be an integer")
        if length > MAX_BODY:
            return await _plain(send, 413, f"request body too large ({length} bytes; at most {MAX_BODY})")
        if "content-length" not in headers and headers.get("transfer-encoding"):  # chunked: read it up to the limit
            body, more = b"", True
            while more:
                m = await receive()
                if m["type"] != "http.request":
                    return
                body += m.get("body", b"")
                more = m.get("more_body", False)
                if len(body) > MAX_BODY:
                    return await _plain(send, 413, f"request body too large (over {MAX_BODY} bytes)")
            sent = False

            async def replay():
                nonlocal sent
                if sent:
                    return await receive()
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}

            return await self.app(scope, replay, send)
        return await self.app(scope, receive, send)


async def _plain(send, status: int, detail: str, html: str | None = None) -> None:
    if html is not None:
        body, ctype = html.encode(), b"text/html; charset=utf-8"
    else:
        body, ctype = json.dumps({"detail": detail}).encode(), b"application/json"
    await send({"type": "http.response.start", "status": status, "headers": [(b"content-type", ctype), (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


async def _deny_ws(scope, send, status: int, detail: str) -> None:
    """Refuse a WebSocket upgrade before it is accepted: an HTTP ``status`` answer with
    ``{"detail"}`` (ASGI's websocket.http.response extension, which uvicorn has), else a
    close before accept (the server then answers the upgrade with 403)."""
    if "websocket.http.response" in scope.get("extensions", {}):
        body = json.dumps({"detail": detail}).encode()
        await send({"type": "websocket.http.response.start", "status": status, "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
        return await send({"type": "websocket.http.response.body", "body": body})
    await send({"type": "websocket.close", "code": 1008})


TOKEN_PAGE = """<!doctype html><html lang="en"><head><meta charset="utf-8"><title>ripdash: token needed</title></head>
<body style="font-family:sans-serif;max-width:40em;margin:3em auto">
<h1>This dashboard needs a token</h1>
<p>The server was started with <code>--token</code>. Open the URL that <code>rip serve</code> printed
(it ends in <code>?token=...</code>), or add <code>?token=YOUR_TOKEN</code> to this address.</p>
<p>API clients send <code>Authorization: Bearer YOUR_TOKEN</code>.</p></body></html>"""
