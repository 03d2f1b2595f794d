"""Access to the server: the token (header, ``?token=`` or the cookie the page gets), the
same-origin rule, and the ``Guard`` middleware that applies both (and a body size limit)
to every request and WebSocket upgrade before any route sees it."""

from __future__ import annotations

import json
import secrets
from http.cookies import SimpleCookie
from typing import TYPE_CHECKING
from urllib.parse import parse_qs, urlsplit

from fastapi import HTTPException, Request

if TYPE_CHECKING:
    from .state import AppState

TOKEN_COOKIE = "ripdash_token"
#: the largest request body accepted (bytes): every request model is a few hundred bytes
MAX_BODY = 64 * 1024
TOKEN_MESSAGE = "this server needs a token: send 'Authorization: Bearer TOKEN' (or open /?token=TOKEN once)"


def token_ok(state: "AppState", supplied: str | None) -> bool:
    tok = state.settings.token
    return not tok or (supplied is not None and secrets.compare_digest(supplied.encode(), tok.encode()))


def check_token(state: "AppState", supplied: str | None) -> None:
    if not token_ok(state, supplied):
        raise HTTPException(401, TOKEN_MESSAGE)


def _token_from(headers: dict[str, str], query: str) -> str | None:
    auth = headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    q = parse_qs(query).get("token")
    if q:
        return q[0]
    if "x-token" in headers:
        return headers["x-token"]
    jar = SimpleCookie()
    try:
        jar.load(headers.get("cookie", ""))
    except Exception:
        return None
    return jar[TOKEN_COOKIE].value if TOKEN_COOKIE in jar else None


def token_from(request: Request) -> str | None:
    return _token_from({k.lower(): v for k, v in request.headers.items()}, request.url.query)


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
    """ASGI middleware in front of every route and socket: a foreign ``Origin`` gets 403
    (requests and WebSocket upgrades, token or not); with a token set, everything needs
    it (header, ``?token=``, or the cookie that ``/?token=`` sets); bodies over
    ``MAX_BODY`` get 413 before they are read to the end."""

    def __init__(self, app, state: "AppState") -> None:
        self.app, self.state = app, state

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        ws = scope["type"] == "websocket"
        origin = headers.get("origin")
        if origin is not None and not same_origin(origin, headers.get("host")):
            msg = f"cross-origin requests are refused (Origin {origin[:100]!r} is not this server)"
            if ws:
                return await _deny_ws(scope, send, 403, msg)
            return await _plain(send, 403, msg)
        if not token_ok(self.state, _token_from(headers, scope.get("query_string", b"").decode("latin-1"))):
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
