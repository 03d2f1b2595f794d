"""``/api/sessions``, ``/api/demo``: open, list, show and close sessions."""

from __future__ import annotations

import time

from fastapi import APIRouter, HTTPException

from ...limits import close_session, room_for_a_recording
from ...schemas import DemoRequest, Deleted, SessionCreate, SessionState
from ...session import DEMO_SECONDS, DashboardSession, SessionConfig, SessionError, open_live
from ...state import AppState
from ..deps import SessionDep, StateDep, TokenDep
from ..openapi import WRITE, errors

router = APIRouter(prefix="/api", tags=["sessions"])
#: state routes answer with the keys the session's state has (``plan`` only when asked)
STATE = {"response_model": SessionState, "response_model_exclude_unset": True}


def task_or_404(task: str) -> None:
    from rip_core.world.tasks import get_task

    try:
        get_task(task)
    except KeyError as e:
        raise HTTPException(404, str(e).strip("'\"")) from None


def room_for_one(state: AppState) -> None:
    cap = state.settings.max_sessions
    if len(state.sessions) >= cap:
        raise HTTPException(429, f"{len(state.sessions)} sessions are open, the cap is {cap} (rip serve --max-sessions): delete one first")


def register(state: AppState, s: DashboardSession) -> None:
    with state.lock:
        state.sessions[s.id] = s
        state.seen[s.id] = time.time()


def open_session(state: AppState, body: SessionCreate, demo: bool = False, demo_seconds: float = DEMO_SECONDS) -> DashboardSession:
    room_for_one(state)
    task_or_404(body.task)
    st = state.settings
    cfg = SessionConfig(**body.model_dump(), demo=demo, demo_seconds=demo_seconds, record_candidates=st.record_candidates, buffer_cap=st.adarip_buffer, buffer_policy=st.adarip_buffer_policy)
    if cfg.name is not None:
        from rip_core.recording import safe_child

        if safe_child(st.recordings, cfg.name).exists():
            raise SessionError(f"recording {cfg.name!r} exists already; choose another name")
    if cfg.record:
        room_for_a_recording(state)  # the quota: oldest finished recordings out, or 507
    srv = state.hub.acquire()
    try:
        s = open_live(cfg, state.models, st.recordings, viser_server=srv)
    except BaseException:
        state.hub.release(srv)
        raise
    register(state, s)
    return s


@router.get("/sessions", response_model=list[SessionState], response_model_exclude_unset=True, responses=errors(400, 404))
def list_sessions(state: StateDep) -> list[dict]:
    out = []
    for s in list(state.sessions.values()):
        try:
            out.append(s.state())
        except SessionError:  # closed meanwhile
            continue
    return out


@router.post("/sessions", status_code=201, dependencies=[TokenDep], responses=errors(*WRITE, 404, 429, 507), **STATE)
def create_session(body: SessionCreate, state: StateDep) -> dict:
    """Create a session (paused at step 0): task, seed, agent, aggregation operator, planner, K, tau, query mode."""
    return open_session(state, body).state()


@router.post("/demo", status_code=201, dependencies=[TokenDep], responses=errors(*WRITE, 429, 507), **STATE)
def create_demo(state: StateDep, body: DemoRequest | None = None) -> dict:
    """The prepared demo (the tour of ``DEMO_TOUR``: Town-v0, then an OOD scene where the
    variance visibly rises, then the same scene after AdaRIP's update, ``seconds``
    simulated seconds each); the autopilot answers AdaRIP's queries; starts running
    unless ``run`` is false."""
    body = body or DemoRequest()
    s = open_session(state, SessionCreate(task="Town-v0", agent="rip-wcm", query="autopilot", seed=0), demo=True, demo_seconds=body.seconds)
    if body.run:
        s.run()
    return s.state()


@router.get("/sessions/{sid}", responses=errors(404), **STATE)
def get_state(s: SessionDep, plan: bool = True) -> dict:
    """The session's state; ``plan`` (default true) adds the shown decision's PlanResult
    (candidates [N,T,2], loglik [K,N], score [N], chosen, plan [T,2], u, ...)."""
    return s.state(full=plan)


@router.delete("/sessions/{sid}", response_model=Deleted, dependencies=[TokenDep], responses=errors(404))
def delete_session(s: SessionDep, state: StateDep) -> dict:
    rec = s.recording_dir.name if s.recording_dir is not None else None
    close_session(state, s.id)  # loop thread, viser server, buffers dropped, memory trimmed
    return {"deleted": s.id, "recording": rec}
