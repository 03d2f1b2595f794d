"""REST routes: sessions, recordings, the page. OpenAPI at /docs."""

from __future__ import annotations

import asyncio
import io
import json
import secrets
import time
import zipfile
from http.cookies import SimpleCookie
from pathlib import Path
from urllib.parse import parse_qs, urlsplit
from typing import Any

from fastapi import Depends, FastAPI, HTTPException, Request, WebSocket
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel

from .schemas import ControlInput, DemoRequest, PickRequest, ResetRequest, RunRequest, SeekRequest, SessionCreate, StepRequest

#: the operator page (plain HTML/JS/CSS), shipped inside the package: any install serves it
STATIC = Path(__file__).resolve().parent / "static"


TOKEN_COOKIE = "ripdash_token"
#: the header the /viser-ws proxy sends upstream; app.main's gate drops viser connections without it
PROXY_HEADER = "X-Ripdash-Proxy"
#: the largest request body accepted (bytes): every request model is a few hundred bytes
MAX_BODY = 64 * 1024
TOKEN_MESSAGE = "this server needs a token: send 'Authorization: Bearer TOKEN' (or open /?token=TOKEN once)"


def token_ok(state, supplied: str | None) -> bool:
    tok = state.settings.token
    return not tok or (supplied is not None and secrets.compare_digest(supplied.encode(), tok.encode()))


def check_token(state, supplied: str | None) -> None:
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

    def __init__(self, app, state) -> None:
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


def install_routes(app: FastAPI, state) -> None:
    from rip_core.errors import RipError
    from rip_core.recording import RecordingError

    from .limits import QuotaError, close_session, room_for_a_recording
    from .session import SessionConfig, SessionError

    def require_token(request: Request) -> None:
        check_token(state, token_from(request))

    def get_session(sid: str):
        s = state.sessions.get(sid)
        if s is None:
            raise HTTPException(404, f"no session {sid!r}; GET /api/sessions lists them")
        state.seen[sid] = time.time()  # a request naming it: not idle (app.limits)
        return s

    def controlled(sid: str, request: Request):
        """The session, for a control call: while an operator WebSocket holds the lock, only
        a request naming its id (``X-Operator: ID``, the ``you.id`` of its hello) may drive."""
        s = get_session(sid)
        op = getattr(s, "operator", None)
        if op is not None and request.headers.get("x-operator") != op.get("id"):
            raise HTTPException(409, f"the session is operated by {op.get('name', '?')!r} over the WebSocket; control is refused to anyone else")
        return s

    @app.exception_handler(SessionError)
    async def _conflict(_req, exc):
        return JSONResponse({"detail": str(exc)}, status_code=409)

    @app.exception_handler(QuotaError)
    async def _quota(_req, exc):
        return JSONResponse({"detail": str(exc)}, status_code=507)

    @app.exception_handler(RecordingError)
    async def _rec(_req, exc):
        return JSONResponse({"detail": str(exc)}, status_code=400)

    def unprocessable(msg: str, loc: list | None = None, kind: str = "value_error") -> JSONResponse:
        # the schema's 422 shape: detail is always a list of {loc, msg, type}
        return JSONResponse({"detail": [{"loc": loc or ["body"], "msg": msg[:500], "type": kind}]}, status_code=422)

    @app.exception_handler(ValueError)
    async def _invalid(_req, exc):
        return unprocessable(str(exc))

    @app.exception_handler(RipError)
    async def _rip(_req, exc):
        return unprocessable(str(exc))

    @app.exception_handler(RequestValidationError)
    async def _validation(_req, exc):
        # never echo the input (it may be megabytes): loc, a bounded msg, type
        detail = [{"loc": list(e.get("loc", ()))[:10], "msg": str(e.get("msg", ""))[:300], "type": str(e.get("type", ""))} for e in exc.errors()[:20]]
        return JSONResponse({"detail": detail}, status_code=422)

    def task_or_404(task: str) -> None:
        from rip_core.world.tasks import get_task

        try:
            get_task(task)
        except KeyError as e:
            raise HTTPException(404, str(e).strip("'\"")) from None

    # -- the page -----------------------------------------------------------------------
    @app.get("/", include_in_schema=False)
    def index(request: Request):
        resp = FileResponse(STATIC / "index.html", media_type="text/html")
        tok = state.settings.token
        if tok and request.query_params.get("token") == tok:  # the page's own loads (scripts, the scene) carry it
            resp.set_cookie(TOKEN_COOKIE, tok, httponly=True, samesite="strict", path="/")
        return resp

    @app.get("/viser/", include_in_schema=False)
    def viser_client():
        """viser's own client page, served from our origin (same-origin iframe). A
        ``?websocket=ws://HOST:PORT`` naming a session's viser port is rewritten, before
        viser's script runs, to this origin's token-checked proxy ``/viser-ws/PORT``."""
        import viser

        p = Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"
        html = p.read_text(encoding="utf-8").replace("<head>", "<head>" + VISER_REWRITE, 1)
        return HTMLResponse(html, headers={"Cache-Control": "no-cache"})

    @app.websocket("/viser-ws/{port}")
    async def viser_proxy(ws: WebSocket, port: int):
        """The 3D scene through our origin: the Guard has checked Origin and token; this
        pipes the socket to the session's viser server, which listens on 127.0.0.1 only."""
        await proxy_viser(ws, port, state)

    app.mount("/static", StaticFiles(directory=str(STATIC)), name="static")

    # -- info ---------------------------------------------------------------------------
    @app.get("/api/info", tags=["info"])
    def info() -> dict:
        """Tasks, agents, planners, query modes and the defaults of a new session."""
        from rip_core.names import AGENT_NAMES, PLANNER_NAMES, QUERY_MODES
        from rip_core.world.tasks import TASKS

        return {
            "tasks": [t.short_id for t in TASKS.values()],
            "agents": list(AGENT_NAMES),
            "planners": list(PLANNER_NAMES),
            "query_modes": list(QUERY_MODES),
            "defaults": SessionCreate().model_dump(),
            "token_required": bool(state.settings.token),
            "replay": [s.id for s in state.sessions.values() if s.kind == "replay"],
        }

    # -- sessions -----------------------------------------------------------------------
    @app.get("/api/sessions", tags=["sessions"])
    def list_sessions() -> list[dict]:
        return [s.state() for s in list(state.sessions.values())]

    def room_for_one() -> None:
        cap = state.settings.max_sessions
        if len(state.sessions) >= cap:
            raise HTTPException(429, f"{len(state.sessions)} sessions are open, the cap is {cap} (rip serve --max-sessions): delete one first")

    def _create(body: SessionCreate, demo: bool = False, demo_seconds: float = 25.0) -> dict:
        room_for_one()
        task_or_404(body.task)
        st = state.settings
        cfg = SessionConfig(**body.model_dump(), demo=demo, demo_seconds=demo_seconds, record_candidates=st.record_candidates, buffer_cap=st.adarip_buffer, buffer_policy=st.adarip_buffer_policy)
        if cfg.name is not None:
            from rip_core.recording import safe_child

            if safe_child(state.settings.recordings, cfg.name).exists():
                raise SessionError(f"recording {cfg.name!r} exists already; choose another name")
        if cfg.record:
            room_for_a_recording(state)  # the quota: oldest finished recordings out, or 507
        from .session import Session

        srv = state.hub.acquire()
        try:
            s = Session(cfg, state.models, state.settings.recordings, viser_server=srv)
        except BaseException:
            state.hub.release(srv)
            raise
        with state.lock:
            state.sessions[s.id] = s
            state.seen[s.id] = time.time()
        return s.state()

    @app.post("/api/sessions", status_code=201, tags=["sessions"], dependencies=[Depends(require_token)])
    def create_session(body: SessionCreate) -> dict:
        """Create a session (paused at step 0): task, seed, agent, operator, planner, K, tau, query mode."""
        return _create(body)

    @app.post("/api/demo", status_code=201, tags=["sessions"], dependencies=[Depends(require_token)])
    def create_demo(body: DemoRequest | None = None) -> dict:
        """The prepared demo: RIP-WCM drives Town-v0, then an OOD task (AbnormalTurns0-v0)
        where the variance visibly rises (``seconds`` simulated seconds each, in turn);
        the autopilot answers AdaRIP's queries; starts running unless ``run`` is false."""
        body = body or DemoRequest()
        st = _create(SessionCreate(task="Town-v0", agent="rip-wcm", query="autopilot", seed=0), demo=True, demo_seconds=body.seconds)
        if body.run:
            state.sessions[st["id"]].run()
        return state.sessions[st["id"]].state()

    @app.get("/api/sessions/{sid}", tags=["sessions"])
    def get_state(sid: str, plan: bool = True) -> dict:
        """The session's state; ``plan`` (default true) adds the last PlanResult
        (candidates [N,T,2], loglik [K,N], score [N], chosen, plan [T,2], u, ...)."""
        return get_session(sid).state(full=plan)

    @app.delete("/api/sessions/{sid}", tags=["sessions"], dependencies=[Depends(require_token)])
    def delete_session(sid: str) -> dict:
        s = get_session(sid)
        rec = s.recording_dir.name if getattr(s, "recording_dir", None) else None
        close_session(state, sid)  # loop thread, viser server, buffers dropped, memory trimmed
        return {"deleted": sid, "recording": rec}

    @app.post("/api/sessions/{sid}/step", tags=["control"], dependencies=[Depends(require_token)])
    def step(sid: str, request: Request, body: StepRequest | None = None) -> dict:
        """Advance ``n`` decisions (default 1) and return the state."""
        s = controlled(sid, request)
        n = body.n if body else 1
        for _ in range(n):
            s.step_decision()
        return s.state(full=True)

    @app.post("/api/sessions/{sid}/run", tags=["control"], dependencies=[Depends(require_token)])
    def run(sid: str, request: Request, body: RunRequest | None = None) -> dict:
        s = controlled(sid, request)
        s.run(body.rate_hz if body else None)
        return s.state()

    @app.post("/api/sessions/{sid}/pause", tags=["control"], dependencies=[Depends(require_token)])
    def pause(sid: str, request: Request) -> dict:
        s = controlled(sid, request)
        s.pause()
        return s.state()

    @app.post("/api/sessions/{sid}/reset", tags=["control"], dependencies=[Depends(require_token)])
    def reset(sid: str, request: Request, body: ResetRequest | None = None) -> dict:
        s = controlled(sid, request)
        if body and body.task is not None:
            task_or_404(body.task)
        s.reset(seed=body.seed if body else None, task=body.task if body else None)
        return s.state()

    @app.post("/api/sessions/{sid}/takeover", tags=["takeover"], dependencies=[Depends(require_token)])
    def takeover(sid: str, request: Request) -> dict:
        """A person takes the wheel (inputs: POST .../control or the operator WebSocket)."""
        s = controlled(sid, request)
        s.take_over()
        return s.state()

    @app.post("/api/sessions/{sid}/handback", tags=["takeover"], dependencies=[Depends(require_token)])
    def handback(sid: str, request: Request) -> dict:
        s = controlled(sid, request)
        s.hand_back()
        return s.state()

    @app.post("/api/sessions/{sid}/control", tags=["takeover"], dependencies=[Depends(require_token)])
    def control(sid: str, request: Request, body: ControlInput) -> dict:
        s = controlled(sid, request)
        s.set_input(body.throttle, body.steer)
        return {"ok": True}

    @app.post("/api/sessions/{sid}/adapt", tags=["takeover"], dependencies=[Depends(require_token)])
    def adapt(sid: str, request: Request, wait: bool = False) -> dict:
        """"Adapt now": AdaRIP's update on the buffer; the model version increments when done
        (``wait=true`` returns after it)."""
        s = controlled(sid, request)
        s.adapt(background=not wait)
        return s.state()

    @app.post("/api/sessions/{sid}/pick", tags=["scene"], dependencies=[Depends(require_token)])
    def pick(sid: str, request: Request, body: PickRequest) -> dict:
        """The candidate nearest a world point (what a click in the scene does): its
        log-likelihood under each member, the aggregated score, its variance."""
        s = controlled(sid, request)
        if s.scene is None:
            raise SessionError("this session has no scene")
        with s.lock:
            info = s.scene.pick_point((body.x, body.y))
        if info is None:
            raise HTTPException(404, "no candidate within 3 m of that point")
        s.picked = info
        return info

    @app.post("/api/sessions/{sid}/seek", tags=["replay"], dependencies=[Depends(require_token)])
    def seek(sid: str, request: Request, body: SeekRequest) -> dict:
        s = controlled(sid, request)
        if not hasattr(s, "seek"):
            raise SessionError("seek is for replay sessions")
        s.seek(body.frame)
        return s.state()

    # -- recordings ---------------------------------------------------------------------
    from rip_core.recording import recording_info, safe_child

    def rec_dir(name: str) -> Path:
        p = safe_child(state.settings.recordings, name)
        try:
            found = (p / "meta" / "info.json").is_file()
        except OSError:
            found = False
        if not found:
            raise HTTPException(404, f"no recording {name!r}")
        return p

    @app.get("/api/recordings", tags=["recordings"])
    def list_recordings() -> list[dict]:
        """Every recording; one that cannot be read is listed with ``damaged`` (the reason)."""
        from rip_core.recording import partial_frames, recover_partials

        out = []
        root = state.settings.recordings
        recover_partials(root)  # what a crashed writer left becomes a normal episode first
        for d in sorted(root.iterdir()) if root.exists() else []:
            if d.is_symlink() or not (d / "meta" / "info.json").is_file():
                continue
            try:
                inf = recording_info(d)
                # finished episodes by their length; one being recorded by its rows so far
                frames = sum(int(e.get("length", 0) or 0) if e.get("finished") else partial_frames(d / e["file"]) for e in inf["episodes"] if isinstance(e.get("length", 0), (int, float)))
                out.append({"name": d.name, "episodes": len(inf["episodes"]), "frames": frames, "session": inf.get("session"), "scenes": inf["scenes"]})
            except (RecordingError, OSError, ValueError, TypeError) as e:
                out.append({"name": d.name, "damaged": str(e)[:200]})
        return out

    @app.get("/api/recordings/{name}", tags=["recordings"])
    def get_recording(name: str) -> dict:
        return recording_info(rec_dir(name))

    @app.get("/api/recordings/{name}/download", tags=["recordings"], response_class=Response, responses={200: {"content": {"application/zip": {"schema": {"type": "string", "format": "binary"}}}, "description": "the recording folder as a zip"}})
    def download(name: str) -> Response:
        """The whole recording folder as a zip."""
        d = rec_dir(name)
        return Response(zip_dir(d), media_type="application/zip", headers={"Content-Disposition": f'attachment; filename="{d.name}.zip"'})

    @app.get("/api/recordings/{name}/files/{path:path}", tags=["recordings"])
    def recording_file(name: str, path: str):
        """One file of a recording (e.g. scene/episode_000000.viser for viser's player)."""
        d = rec_dir(name).resolve()
        try:
            p = (d / path).resolve()
            ok = d in p.parents and p.is_file()
        except (OSError, ValueError):  # a component too long for the file system, a NUL byte
            ok = False
        if not ok:
            raise HTTPException(404, f"no file {path[:100]!r} in recording {name!r}")
        return FileResponse(p)

    @app.post("/api/recordings/{name}/replay", status_code=201, tags=["replay"], dependencies=[Depends(require_token)])
    def open_replay(name: str) -> dict:
        """Open a recording in the dashboard (a replay session with a timeline to scrub)."""
        from .session import ReplaySession

        room_for_one()
        d = rec_dir(name)
        srv = state.hub.acquire()
        try:
            rs = ReplaySession(d, srv)
        except BaseException:
            state.hub.release(srv)
            raise
        state.sessions[rs.id] = rs
        state.seen[rs.id] = time.time()
        return rs.state()


VISER_REWRITE = """<script>(function(){try{var u=new URL(location.href),w=u.searchParams.get("websocket");if(!w)return;
var t=new URL(w);if(!/^wss?:$/.test(t.protocol)||!t.port||(t.pathname&&t.pathname!=="/"))return;
u.searchParams.set("websocket",(location.protocol==="https:"?"wss://":"ws://")+location.host+"/viser-ws/"+t.port);
history.replaceState(null,"",u.toString());}catch(e){}})();</script>"""


async def proxy_viser(ws, port: int, state) -> None:
    from websockets.asyncio.client import connect

    ports = {s.server.get_port() for s in list(state.sessions.values()) if getattr(s, "server", None) is not None}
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


def state_limits_in_openapi(app: FastAPI, state) -> None:
    """The OpenAPI says what this server accepts: ``K``'s maximum is the loaded ensemble's
    size (a larger K is refused with 422), read when the schema is first asked for."""
    from fastapi.openapi.utils import get_openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            try:
                members = int(state.models.get("ensemble").num_members)
            except Exception:  # a model that does not load: every create says why; the schema keeps 64
                members = None
            k = schema.get("components", {}).get("schemas", {}).get("SessionCreate", {}).get("properties", {}).get("K")
            if members and k:
                for alt in k.get("anyOf", [k]):
                    if alt.get("type") == "integer":
                        alt["maximum"] = members
                k["description"] = f"ensemble members used, 1..{members} (the loaded ensemble's size; default: all)"
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi


class ErrorDetail(BaseModel):
    detail: str


def document_errors(app: FastAPI) -> None:
    """Put the responses the server really gives in the OpenAPI: every route may get
    401 (token), 403 (foreign Origin) and, with a body, 413; a route naming a session or
    recording 404; control 409 (lock, mode); recordings 400 (damaged)."""
    from fastapi.routing import APIRoute

    def add(route, code: int, text: str) -> None:
        route.responses.setdefault(code, {"model": ErrorDetail, "description": text})

    for r in app.routes:
        if not isinstance(r, APIRoute):
            continue
        add(r, 401, "this server has a token and the request did not carry it")
        add(r, 403, "the request's Origin is not this server")
        if "POST" in r.methods:
            add(r, 413, "request body over the size limit")
            add(r, 409, "refused in the session's present state, or another operator holds its lock")
        if "{sid}" in r.path or "{name}" in r.path or r.path == "/api/sessions":
            add(r, 404, "no such session, recording, task or file")
        if "/recordings" in r.path or r.path == "/api/sessions" or "POST" in r.methods:
            add(r, 400, "a body that does not parse as JSON, a bad recording name or a damaged recording")
        if r.path in ("/api/sessions", "/api/demo", "/api/recordings/{name}/replay") and "POST" in r.methods:
            add(r, 429, "the session cap is reached")
        if r.path in ("/api/sessions", "/api/demo") and "POST" in r.methods:
            add(r, 507, "recordings/ is over its quota and only live sessions' recordings are left")


def zip_dir(d: Path) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for p in sorted(d.rglob("*")):
            if p.is_symlink() or d.resolve() not in p.resolve().parents:
                continue  # a link may point anywhere: pack only the recording's own files
            if p.is_file():
                z.write(p, f"{d.name}/{p.relative_to(d)}")
    return buf.getvalue()
