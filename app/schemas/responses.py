"""Response bodies of the REST routes other than a session's state (``state.py``)."""

from __future__ import annotations

from typing import Any, Literal, Optional, Union

from pydantic import BaseModel, ConfigDict, Field

from .requests import SessionCreate


class ErrorDetail(BaseModel):
    """An error the server refused a request with (4xx)."""

    detail: str


class Info(BaseModel):
    tasks: list[str]
    agents: list[str]
    planners: list[str]
    query_modes: list[str]
    defaults: SessionCreate = Field(description="what a new session gets for each field left out")
    token_required: bool
    replay: list[str] = Field(description="the open replay sessions")


class Deleted(BaseModel):
    deleted: str = Field(description="the session id")
    recording: Optional[str] = Field(description="its recording, which stays")


class ControlAck(BaseModel):
    ok: Literal[True] = True


class RecordingSummary(BaseModel):
    name: str
    episodes: int
    frames: int = Field(description="steps recorded: finished episodes by their length, one being recorded by its rows so far")
    session: Any = Field(description="the session settings that recorded it (meta/info.json's session)")
    scenes: list[str] = Field(description="3D scene files for viser's player")


class DamagedRecording(BaseModel):
    name: str
    damaged: str = Field(description="why it cannot be read")


RecordingListing = Union[RecordingSummary, DamagedRecording]


class RecordingInfo(BaseModel):
    """meta/info.json (format, fps, columns, features, totals, the session settings: kept as
    the writer wrote them) with the episode list and the scene files."""

    model_config = ConfigDict(extra="allow")
    episodes: list[dict[str, Any]] = Field(description="each episode: episode_index, file, finished, and its summary once finished")
    scenes: list[str]
