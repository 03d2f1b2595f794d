"""REST routes: sessions, recordings, the page. OpenAPI at /docs."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path
from typing import Any

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles

from .schemas import ControlInput, DemoRequest, PickRequest, ResetRequest, RunRequest, SeekRequest, SessionCreate, StepRequest

#: the operator page (plain HTML/JS/CSS), shipped inside the package: any install serves it
STATIC = Path(__file__).resolve().parent / "static"


def check_token(state, supplied: str | None) -> None:
    tok = state.settings.token
    if tok and supplied != tok:
        raise HTTPException(401, "this server needs a token for control: send 'Authorization: Bearer TOKEN' (or ?token=)")


def token_from(request: Request) -> str | None:
    auth = request.headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    return request.query_params.get("token") or request.headers.get("x-token")


def install_routes(app: FastAPI, state) -> None:
    from rip_core.errors import RipError
    from rip_core.recording import RecordingError

    from .session import SessionConfig, SessionError

    def require_token(request: Request) -> None:
        check_token(state, token_from(request))

    def get_session(sid: str):
        s = state.sessions.get(sid)
        if s is None:
            raise HTTPException(404, f"no session {sid!r}; GET /api/sessions lists them")
        return s

    @app.exception_handler(SessionError)
    async def _conflict(_req, exc):
        return JSONResponse({"detail": str(exc)}, status_code=409)

    @app.exception_handler(RecordingError)
    async def _rec(_req, exc):
        return JSONResponse({"detail": str(exc)}, status_code=400)

    @app.exception_handler(ValueError)
    async def _invalid(_req, exc):
        return JSONResponse({"detail": str(exc)}, status_code=422)

    @app.exception_handler(RipError)
    async def _rip(_req, exc):
        return JSONResponse({"detail": str(exc)}, status_code=422)

    def task_or_404(task: str) -> None:
        from rip_core.world.tasks import get_task

        try:
            get_task(task)
        except KeyError as e:
            raise HTTPException(404, str(e).strip("'\"")) from None

    # -- the page -----------------------------------------------------------------------
    @app.get("/", include_in_schema=False)
    def index():
        return FileResponse(STATIC / "index.html", media_type="text/html")

    @app.get("/viser/", include_in_schema=False)
    def viser_client():
        """viser's own client page, served from our origin (same-origin iframe)."""
        import viser

        p = Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"
        return HTMLResponse(p.read_text(encoding="utf-8"), headers={"Cache-Control": "no-cache"})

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

    def _create(body: SessionCreate, demo: bool = False, demo_seconds: float = 25.0) -> dict:
        task_or_404(body.task)
        cfg = SessionConfig(**body.model_dump(), demo=demo, demo_seconds=demo_seconds)
        if cfg.name is not None:
            from rip_core.recording import safe_child

            if safe_child(state.settings.recordings, cfg.name).exists():
                raise SessionError(f"recording {cfg.name!r} exists already; choose another name")
        from .session import Session

        srv = state.hub.acquire()
        try:
            s = Session(cfg, state.models, state.settings.recordings, viser_server=srv)
        except BaseException:
            state.hub.release(srv)
            raise
        with state.lock:
            state.sessions[s.id] = s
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
        with state.lock:
            state.sessions.pop(sid, None)
        s.close()
        if s.server is not None:
            state.hub.release(s.server)
        return {"deleted": sid, "recording": s.recording_dir.name if getattr(s, "recording_dir", None) else None}

    @app.post("/api/sessions/{sid}/step", tags=["control"], dependencies=[Depends(require_token)])
    def step(sid: str, body: StepRequest | None = None) -> dict:
        """Advance ``n`` decisions (default 1) and return the state."""
        s = get_session(sid)
        n = body.n if body else 1
        for _ in range(n):
            s.step_decision()
        return s.state(full=True)

    @app.post("/api/sessions/{sid}/run", tags=["control"], dependencies=[Depends(require_token)])
    def run(sid: str, body: RunRequest | None = None) -> dict:
        s = get_session(sid)
        s.run(body.rate_hz if body else None)
        return s.state()

    @app.post("/api/sessions/{sid}/pause", tags=["control"], dependencies=[Depends(require_token)])
    def pause(sid: str) -> dict:
        s = get_session(sid)
        s.pause()
        return s.state()

    @app.post("/api/sessions/{sid}/reset", tags=["control"], dependencies=[Depends(require_token)])
    def reset(sid: str, body: ResetRequest | None = None) -> dict:
        s = get_session(sid)
        if body and body.task is not None:
            task_or_404(body.task)
        s.reset(seed=body.seed if body else None, task=body.task if body else None)
        return s.state()

    @app.post("/api/sessions/{sid}/takeover", tags=["takeover"], dependencies=[Depends(require_token)])
    def takeover(sid: str) -> dict:
        """A person takes the wheel (inputs: POST .../control or the operator WebSocket)."""
        s = get_session(sid)
        s.take_over()
        return s.state()

    @app.post("/api/sessions/{sid}/handback", tags=["takeover"], dependencies=[Depends(require_token)])
    def handback(sid: str) -> dict:
        s = get_session(sid)
        s.hand_back()
        return s.state()

    @app.post("/api/sessions/{sid}/control", tags=["takeover"], dependencies=[Depends(require_token)])
    def control(sid: str, body: ControlInput) -> dict:
        s = get_session(sid)
        s.set_input(body.throttle, body.steer)
        return {"ok": True}

    @app.post("/api/sessions/{sid}/adapt", tags=["takeover"], dependencies=[Depends(require_token)])
    def adapt(sid: str, wait: bool = False) -> dict:
        """"Adapt now": AdaRIP's update on the buffer; the model version increments when done
        (``wait=true`` returns after it)."""
        s = get_session(sid)
        s.adapt(background=not wait)
        return s.state()

    @app.post("/api/sessions/{sid}/pick", tags=["scene"])
    def pick(sid: str, body: PickRequest) -> dict:
        """The candidate nearest a world point (what a click in the scene does): its
        log-likelihood under each member, the aggregated score, its variance."""
        s = get_session(sid)
        if s.scene is None:
            raise SessionError("this session has no scene")
        with s.lock:
            info = s.scene.pick_point((body.x, body.y))
        if info is None:
            raise HTTPException(404, "no candidate within 3 m of that point")
        s.picked = info
        return info

    @app.post("/api/sessions/{sid}/seek", tags=["replay"])
    def seek(sid: str, body: SeekRequest) -> dict:
        s = get_session(sid)
        if not hasattr(s, "seek"):
            raise SessionError("seek is for replay sessions")
        s.seek(body.frame)
        return s.state()

    # -- recordings ---------------------------------------------------------------------
    from rip_core.recording import recording_info, safe_child

    def rec_dir(name: str) -> Path:
        p = safe_child(state.settings.recordings, name)
        if not (p / "meta" / "info.json").exists():
            raise HTTPException(404, f"no recording {name!r}")
        return p

    @app.get("/api/recordings", tags=["recordings"])
    def list_recordings() -> list[dict]:
        out = []
        root = state.settings.recordings
        for d in sorted(root.iterdir()) if root.exists() else []:
            if (d / "meta" / "info.json").is_file():
                inf = recording_info(d)
                out.append({"name": d.name, "episodes": len(inf["episodes"]), "frames": sum(int(e.get("length", 0) or 0) for e in inf["episodes"]), "session": inf.get("session"), "scenes": inf["scenes"]})
        return out

    @app.get("/api/recordings/{name}", tags=["recordings"])
    def get_recording(name: str) -> dict:
        return recording_info(rec_dir(name))

    @app.get("/api/recordings/{name}/download", tags=["recordings"])
    def download(name: str) -> Response:
        """The whole recording folder as a zip."""
        d = rec_dir(name)
        return Response(zip_dir(d), media_type="application/zip", headers={"Content-Disposition": f'attachment; filename="{d.name}.zip"'})

    @app.get("/api/recordings/{name}/files/{path:path}", tags=["recordings"])
    def recording_file(name: str, path: str):
        """One file of a recording (e.g. scene/episode_000000.viser for viser's player)."""
        d = rec_dir(name).resolve()
        p = (d / path).resolve()
        if d not in p.parents or not p.is_file():
            raise HTTPException(404, f"no file {path!r} in recording {name!r}")
        return FileResponse(p)

    @app.post("/api/recordings/{name}/replay", status_code=201, tags=["replay"], dependencies=[Depends(require_token)])
    def open_replay(name: str) -> dict:
        """Open a recording in the dashboard (a replay session with a timeline to scrub)."""
        from .session import ReplaySession

        srv = state.hub.acquire()
        try:
            rs = ReplaySession(rec_dir(name), srv)
        except BaseException:
            state.hub.release(srv)
            raise
        state.sessions[rs.id] = rs
        return rs.state()


def zip_dir(d: Path) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for p in sorted(d.rglob("*")):
            if p.is_file():
                z.write(p, f"{d.name}/{p.relative_to(d)}")
    return buf.getvalue()
