"""The OpenAPI document says what this server really does: the error answers of each
route (``errors``, declared on the routers), ``K``'s maximum (the loaded ensemble's size) and the session WebSocket's
messages (``app.schemas.messages``, under ``components.schemas``)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from fastapi import FastAPI

from ..schemas import MESSAGES, ErrorDetail

if TYPE_CHECKING:
    from ..state import AppState

WEBSOCKET_DOC = """

## The session WebSocket

`GET /ws/sessions/{sid}?role=operator|viewer&name=NAME&token=TOKEN` (an upgrade; the
first `role=operator` connection holds the session's control lock, a later one is served
as a viewer). Every message is one JSON object with a `type`; their schemas are in
`components.schemas`:

- server -> page: `WsHello` once; `WsLiveState` or `WsReplayState` (a session's state,
  `type: "state"`) on every change, at most ~25 a second, at least twice a second;
  `WsAck` after a command; `WsError` for a refused message (nothing changed).
- page -> server, the lock's holder only: `WsControl` (a person's throttle and steer,
  20 a second or more while driving) and `WsCommand` (takeover, handback, step, run,
  pause, reset, adapt, inspect, seek).

Close codes: 4404 no such session, 4422 bad role, 4401 operator without the token,
4410 the session was closed.

While a connection holds the lock, a REST control call (`/api/sessions/{sid}/...`) must
name it in the header `X-Operator: ID` (the `you.id` of its `WsHello`); any other gets 409.
"""


#: the error answers the server really gives, each a ``{"detail": "..."}`` (``ErrorDetail``)
ERRORS: dict[int, str] = {
    400: "a body that does not parse as JSON, a bad recording name or a damaged recording",
    401: "this server has a token and the request did not carry it",
    403: "the request's Origin is not this server",
    404: "no such session, recording, task or file",
    409: "refused in the session's present state, or another connection holds its control lock",
    413: "request body over the size limit",
    429: "the session cap is reached",
    507: "recordings/ is over its quota and only live sessions' recordings are left",
}
#: every route: the Guard's answers
ACCESS = (401, 403)
#: every route with a body: its size, JSON, the session's present state or lock
WRITE = (400, 409, 413)


def errors(*codes: int) -> dict[int | str, dict]:
    """The OpenAPI ``responses`` of these error codes."""
    return {c: {"model": ErrorDetail, "description": ERRORS[c]} for c in codes}


def describe(app: FastAPI, state: "AppState") -> None:
    """``app.openapi()``, built once when first asked for: ``K``'s maximum is the loaded
    ensemble's size (a larger K is refused with 422), and the WebSocket's messages."""
    from fastapi.openapi.utils import get_openapi
    from pydantic.json_schema import models_json_schema

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description + WEBSOCKET_DOC, routes=app.routes)
            comps = schema.setdefault("components", {}).setdefault("schemas", {})
            _, ws = models_json_schema([(m, "serialization") for m in MESSAGES], ref_template="#/components/schemas/{model}")
            for name, s in ws.get("$defs", {}).items():
                comps.setdefault(name, s)
            try:
                members = int(state.models.get("ensemble").num_members)
            except Exception:  # a model that does not load: every create says why; the schema keeps 64
                members = None
            k = comps.get("SessionCreate", {}).get("properties", {}).get("K")
            if members and k:
                for alt in k.get("anyOf", [k]):
                    if alt.get("type") == "integer":
                        alt["maximum"] = members
                k["description"] = f"ensemble members used, 1..{members} (the loaded ensemble's size; default: all)"
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi
