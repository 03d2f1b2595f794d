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
    """The session's refusals 409, the quota 507, a damaged recording 400, a bad value 422
    (always the schema's list of ``{loc, msg, type}``, never echoing the input)."""
    from rip_core.errors import RipError
    from rip_core.recording import RecordingError

    from ..limits import QuotaError
    from ..session import SessionError

    def unprocessable(msg: str, loc: list | None = None, kind: str = "value_error") -> JSONResponse:
        return JSONResponse({"detail": [{"loc": loc or ["body"], "msg": msg[:500], "type": kind}]}, status_code=422)

    @app.exception_handler(SessionError)
    async def _conflict(_req, exc):
        return JSONResponse({"detail": str(exc)}, status_code=409)

    @app.exception_handler(QuotaError)
    async def _quota(_req, exc):
        return JSONResponse({"detail": str(exc)}, status_code=507)

    @app.exception_handler(RecordingError)
    async def _rec(_req, exc):
        return JSONResponse({"detail": str(exc)}, status_code=400)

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
