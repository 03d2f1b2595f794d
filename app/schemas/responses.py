"""Response bodies of the REST routes other than a session's state (``state.py``)."""

from __future__ import annotations

from typing import Any, Literal, Optional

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
    """One recording of the list (``rip_core.recording.recording_summary``): what it holds,
    and whether it is whole. ``damaged`` is always present: null when every finished
    episode matches its checksum, else why not (its replay is refused with 400)."""

    name: str
    damaged: Optional[str] = Field(description="null: whole; else the reason (a file that does not match its checksum, an unreadable meta/info.json)")
    format: Optional[str] = Field(None, description="ripdash-recording-v2 (checksums, observations) or -v1 (checked by structure only)")
    tasks: list[str] = Field(default_factory=list, description="the tasks its episodes drove, in order")
    agent: Optional[str] = Field(None, description="the agent that drove")
    episodes: int = 0
    frames: int = Field(0, description="steps recorded: finished episodes by their length, one being recorded by its rows so far")
    observations: bool = Field(False, description="its decisions carry their observation (it can be trained on)")
    session: Any = Field(None, description="the session settings that recorded it (meta/info.json's session)")
    scenes: list[str] = Field(default_factory=list, description="3D scene files for viser's player")


RecordingListing = RecordingSummary


class RecordingInfo(BaseModel):
    """meta/info.json (format, fps, columns, features, totals, the session settings: kept as
    the writer wrote them) with the episode list and the scene files."""

    model_config = ConfigDict(extra="allow")
    episodes: list[dict[str, Any]] = Field(description="each episode: episode_index, file, finished, and its summary once finished")
    scenes: list[str]
