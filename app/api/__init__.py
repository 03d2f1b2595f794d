"""The HTTP and WebSocket API, as FastAPI routers (``routes/``) with typed dependencies
(``deps.py``) and pydantic models at the edge (``app.schemas``):

- ``routes/page.py``: the page, viser's client and the scene proxy (not in the OpenAPI);
- ``routes/info.py``, ``routes/sessions.py``, ``routes/control.py``, ``routes/recordings.py``;
- ``routes/ws.py``: the session WebSocket (its messages: ``app.schemas.messages``);
- ``openapi.py``: the error answers each route declares, K's maximum and the WebSocket's
  messages in the document.

The access rules (token, Origin, body size) are ``app.security.Guard``, in front of all of it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from fastapi import APIRouter, FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles

from .openapi import ACCESS, describe, errors
from .routes import control, info, page, recordings, sessions, ws
from .routes.page import STATIC

if TYPE_CHECKING:
    from ..state import AppState

__all__ = ["STATIC", "api_router", "install"]

api_router = APIRouter(responses=errors(*ACCESS))
for _r in (page, info, sessions, control, recordings, ws):
    api_router.include_router(_r.router)


def install(app: FastAPI, state: "AppState") -> None:
    """Routes, the static page, the error answers and the OpenAPI document of ``app``."""
    install_error_handlers(app)
    app.include_router(api_router)
    app.mount("/static", StaticFiles(directory=str(STATIC)), name="static")
    describe(app, state)


def install_error_handlers(app: FastAPI) -> None:
    """The session's refusals 409, the cap 429, the quota 507, a damaged recording 400, a
    bad value 422 (always the schema's list of ``{loc, msg, type}``, never echoing the
    input), and a fault of the session's own machinery (its planner) 500: the session
    paused and says why, the fault logged once."""
    from rip_core.errors import RipError
    from rip_core.recording import RecordingError

    from ..limits import QuotaError
    from ..session import SessionError, SessionFault
    from ..state import SessionCapError

    def unprocessable(msg: str, loc: list | None = None, kind: str = "value_error") -> JSONResponse:
        return JSONResponse({"detail": [{"loc": loc or ["body"], "msg": msg[:500], "type": kind}]}, status_code=422)

    def detail(status: int):
        async def handler(_req, exc):
            return JSONResponse({"detail": str(exc)}, status_code=status)

        return handler

    # each refusal's status; its message is the detail
    for exc_type, status in ((SessionError, 409), (SessionCapError, 429), (SessionFault, 500), (QuotaError, 507), (RecordingError, 400)):
        app.add_exception_handler(exc_type, detail(status))

    @app.exception_handler(ValueError)
    async def _invalid(_req, exc):
        return unprocessable(str(exc))

    @app.exception_handler(RipError)
    async def _rip(_req, exc):
        return unprocessable(str(exc))

    @app.exception_handler(RequestValidationError)
    async def _validation(_req, exc):
        detail = [{"loc": list(e.get("loc", ()))[:10], "msg": str(e.get("msg", ""))[:300], "type": str(e.get("type", ""))} for e in exc.errors()[:20]]
        return JSONResponse({"detail": detail}, status_code=422)
