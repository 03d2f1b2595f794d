"""The page and the 3D scene through our origin: ``/`` (the dashboard page), ``/viser/``
(viser's client, same-origin), ``/viser-ws/{port}`` (a session's scene socket, proxied)."""

from __future__ import annotations

import asyncio
from pathlib import Path

from fastapi import APIRouter, Request, WebSocket
from fastapi.responses import FileResponse, HTMLResponse

from ...security import TOKEN_COOKIE
from ...state import PROXY_HEADER, AppState
from ..deps import StateDep

#: the dashboard page (plain HTML/JS/CSS), shipped inside the package: any install serves it
STATIC = Path(__file__).resolve().parents[2] / "static"

router = APIRouter(include_in_schema=False)

VISER_REWRITE = """<script>(function(){try{var u=new URL(location.href),w=u.searchParams.get("websocket");if(!w)return;
var t=new URL(w);if(!/^wss?:$/.test(t.protocol)||!t.port||(t.pathname&&t.pathname!=="/"))return;
u.searchParams.set("websocket",(location.protocol==="https:"?"wss://":"ws://")+location.host+"/viser-ws/"+t.port);
history.replaceState(null,"",u.toString());}catch(e){}})();</script>"""


@router.get("/")
def index(request: Request, state: StateDep) -> FileResponse:
    resp = FileResponse(STATIC / "index.html", media_type="text/html")
    tok = state.settings.token
    if tok and request.query_params.get("token") == tok:  # the page's own loads (scripts, the scene) carry it
        resp.set_cookie(TOKEN_COOKIE, tok, httponly=True, samesite="strict", path="/")
    return resp


@router.get("/viser/")
def viser_client() -> HTMLResponse:
    """viser's own client page, served from our origin (same-origin iframe). A
    ``?websocket=ws://HOST:PORT`` naming a session's viser port is rewritten, before
    viser's script runs, to this origin's token-checked proxy ``/viser-ws/PORT``."""
    import viser

    p = Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"
    html = p.read_text(encoding="utf-8").replace("<head>", "<head>" + VISER_REWRITE, 1)
    return HTMLResponse(html, headers={"Cache-Control": "no-cache"})


@router.websocket("/viser-ws/{port}")
async def viser_proxy(ws: WebSocket, port: int, state: StateDep) -> None:
    """The 3D scene through our origin: the Guard has checked Origin and token; this
    pipes the socket to the session's viser server, which listens on 127.0.0.1 only."""
    await proxy_viser(ws, port, state)


async def proxy_viser(ws: WebSocket, port: int, state: AppState) -> None:
    from websockets.asyncio.client import connect

    ports = {s.server.get_port() for s in list(state.sessions.values()) if s.server is not None}
    if port not in ports:
        await ws.close(code=4404, reason="no session draws on that viser port")
        return
    proto = next((p for p in ws.scope.get("subprotocols", []) if p.startswith("viser-v")), None)
    try:
        upstream = await connect(f"ws://127.0.0.1:{port}", subprotocols=[proto] if proto else None, additional_headers={PROXY_HEADER: state.hub.secret}, max_size=None, compression=None, open_timeout=10)
    except Exception:
        await ws.close(code=1011, reason="the scene server is not reachable")
        return
    await ws.accept(subprotocol=proto)

    async def up() -> None:
        while True:
            m = await ws.receive()
            if m["type"] == "websocket.disconnect":
                return
            data = m.get("bytes") if m.get("bytes") is not None else m.get("text")
            if data is not None:
                await upstream.send(data)

    async def down() -> None:
        async for m in upstream:
            if isinstance(m, bytes):
                await ws.send_bytes(m)
            else:
                await ws.send_text(m)

    tasks = [asyncio.create_task(up()), asyncio.create_task(down())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        for t in tasks:
            try:
                await t
            except BaseException:
                pass
        await upstream.close()
        try:
            await ws.close()
        except Exception:
            pass
