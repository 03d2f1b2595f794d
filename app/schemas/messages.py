"""The session WebSocket's messages: ``/ws/sessions/{sid}?role=operator|viewer&name=&token=``.

Server -> page: ``hello`` once, then ``state`` on every change (at most ~25 a second) and at
least twice a second, ``ack`` after each command, ``error`` for a refused message. Page ->
server (the pilot only: the ``role=operator`` connection holding the lock): ``control`` and
``cmd``. Each model is in the OpenAPI document's components (``WsHello``, ...).
"""

from __future__ import annotations

from typing import Literal, Optional

from pydantic import BaseModel, ConfigDict, Field

from .requests import ResetRequest, RunRequest
from .state import LiveState, PilotInfo, ReplayState

Role = Literal["operator", "viewer"]
#: a ``cmd`` message's actions
ACTIONS = ("takeover", "handback", "step", "run", "pause", "reset", "adapt", "inspect", "seek")
Action = Literal[ACTIONS]


class WsHello(BaseModel):
    """First message of every connection."""

    type: Literal["hello"] = "hello"
    role: Role = Field(description="operator: this connection holds the control lock; viewer: it watches")
    you: PilotInfo = Field(description="this connection (its id goes in REST's X-Operator header while it holds the lock)")
    operator: Optional[PilotInfo] = Field(description="who holds the lock")
    locked: Optional[bool] = Field(None, description="present (true) when role=operator was asked but another connection holds the lock")


class WsLiveState(LiveState):
    """A live session's state (``LiveState``), streamed."""

    type: Literal["state"] = "state"
    you_operate: bool = Field(description="this connection holds the control lock")


class WsReplayState(ReplayState):
    """A replay's state (``ReplayState``), streamed."""

    type: Literal["state"] = "state"
    you_operate: bool


class WsAck(BaseModel):
    """A ``cmd`` was carried out."""

    type: Literal["ack"] = "ack"
    action: Action


class WsError(BaseModel):
    """A message was refused; nothing changed. ``code``: 400 (not a JSON object), 409 (a
    viewer, or the session's present state refuses it), 413 (over 16 KiB), 422 (a bad value)."""

    type: Literal["error"] = "error"
    code: Optional[int] = Field(None, description="absent only before the connection is served (unknown session, role or token)")
    message: str


class WsControl(BaseModel):
    """A person's driving input, 20 times a second or more while driving (after 250 ms
    without one every key counts as released)."""

    model_config = ConfigDict(extra="allow")
    type: Literal["control"] = "control"
    throttle: float = Field(ge=-1.0, le=1.0, allow_inf_nan=False, description="negative brakes")
    steer: float = Field(ge=-1.0, le=1.0, allow_inf_nan=False, description="positive turns left")


class WsCommand(BaseModel):
    """A command, checked as REST's control routes check theirs (the same fields): ``reset``
    takes ``seed``, ``run`` ``rate_hz``, ``inspect`` ``step`` (a live decision to show),
    ``seek`` ``frame`` (a replay's row)."""

    model_config = ConfigDict(extra="allow", strict=True)
    type: Literal["cmd"] = "cmd"
    action: Action
    seed: Optional[int] = ResetRequest.model_fields["seed"]
    rate_hz: Optional[float] = RunRequest.model_fields["rate_hz"]
    step: Optional[int] = Field(None, ge=0, description="inspect: the control step")
    frame: Optional[int] = Field(None, ge=0, description="seek: the recorded row")


#: every message model, for the OpenAPI document
MESSAGES = (WsHello, WsLiveState, WsReplayState, WsAck, WsError, WsControl, WsCommand)
