"""Pydantic models at the edge of the API: request bodies (``requests.py``), a session's
state (``state.py``), the other responses (``responses.py``) and the WebSocket's messages
(``messages.py``)."""

from .messages import MESSAGES, WsAck, WsCommand, WsControl, WsError, WsHello, WsLiveState, WsReplayState
from .requests import (
    NAME_PATTERN,
    AgentName,
    ControlInput,
    DemoRequest,
    PickRequest,
    PlannerName,
    QueryMode,
    ResetRequest,
    RunRequest,
    SeekRequest,
    SessionCreate,
    StepRequest,
)
from .responses import ControlAck, DamagedRecording, Deleted, ErrorDetail, Info, RecordingInfo, RecordingListing, RecordingSummary
from .state import LiveState, Picked, ReplayState, SessionState

__all__ = [
    "MESSAGES", "NAME_PATTERN", "AgentName", "ControlAck", "ControlInput", "DamagedRecording", "Deleted", "DemoRequest",
    "ErrorDetail", "Info", "LiveState", "Picked", "PickRequest", "PlannerName", "QueryMode", "RecordingInfo",
    "RecordingListing", "RecordingSummary", "ReplayState", "ResetRequest", "RunRequest", "SeekRequest", "SessionCreate",
    "SessionState", "StepRequest", "WsAck", "WsCommand", "WsControl", "WsError", "WsHello", "WsLiveState", "WsReplayState",
]  # fmt: skip
