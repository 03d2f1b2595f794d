"""The routes' typed dependencies: the shared ``AppState``, the token, a session by id,
and a session a control call may drive (the control lock)."""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from starlette.requests import HTTPConnection

from ..security import check_token, token_from
from ..session import DashboardSession
from ..state import AppState


def get_app_state(conn: HTTPConnection) -> AppState:
    return conn.app.state.rip


StateDep = Annotated[AppState, Depends(get_app_state)]


def require_token(request: Request, state: StateDep) -> None:
    """With ``--token``: the request carries it (the Guard has refused it already if not)."""
    check_token(state, token_from(request))


def get_session(sid: str, state: StateDep) -> DashboardSession:
    """The session named in the path; 404 if there is none. A request naming a session
    counts as a client of it (``app.limits``: not idle)."""
    s = state.sessions.get(sid)
    if s is None:
        raise HTTPException(404, f"no session {sid!r}; GET /api/sessions lists them")
    state.seen[sid] = time.time()
    return s


SessionDep = Annotated[DashboardSession, Depends(get_session)]


def controlled_session(s: SessionDep, request: Request) -> DashboardSession:
    """The session, for a control call: while a WebSocket connection holds the control
    lock, only a request naming its id (``X-Operator: ID``, the ``you.id`` of its hello)
    may drive."""
    if not s.presence.may_control(request.headers.get("x-operator")):
        holder = s.presence.pilot
        raise HTTPException(409, f"the session is operated by {holder.name if holder else '?'!r} over the WebSocket; control is refused to anyone else")
    return s


ControlledDep = Annotated[DashboardSession, Depends(controlled_session)]
TokenDep = Depends(require_token)
