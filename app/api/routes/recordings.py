"""``/api/recordings``: list, describe, download, serve files of, and replay recordings."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse, Response

from ...schemas import RecordingInfo, RecordingListing
from ...session import ReplaySession
from ...state import AppState
from ..deps import StateDep, TokenDep
from ..openapi import WRITE, errors
from .sessions import STATE, register, room_for_one

router = APIRouter(prefix="/api/recordings", tags=["recordings"], responses=errors(400))

ZIP = {200: {"content": {"application/zip": {"schema": {"type": "string", "format": "binary"}}}, "description": "the recording folder as a zip"}}
FILE = {200: {"content": {"*/*": {"schema": {"type": "string", "format": "binary"}}}, "description": "the file, its media type by its name"}}


def rec_dir(state: AppState, name: str) -> Path:
    from rip_core.recording import safe_child

    p = safe_child(state.settings.recordings, name)
    try:
        found = (p / "meta" / "info.json").is_file()
    except OSError:
        found = False
    if not found:
        raise HTTPException(404, f"no recording {name!r}")
    return p


@router.get("", response_model=list[RecordingListing])
def list_recordings(state: StateDep) -> list[dict]:
    """Every recording; one that cannot be read is listed with ``damaged`` (the reason)."""
    from rip_core.recording import RecordingError, partial_frames, recording_info, recover_partials

    out = []
    root = state.settings.recordings
    recover_partials(root)  # what a crashed writer left becomes a normal episode first
    for d in sorted(root.iterdir()) if root.exists() else []:
        if d.is_symlink() or not (d / "meta" / "info.json").is_file():
            continue
        try:
            inf = recording_info(d)
            # finished episodes by their length; one being recorded by its rows so far
            frames = sum(int(e.get("length", 0) or 0) if e.get("finished") else partial_frames(d / e["file"]) for e in inf["episodes"] if isinstance(e.get("length", 0), (int, float)))
            out.append({"name": d.name, "episodes": len(inf["episodes"]), "frames": frames, "session": inf.get("session"), "scenes": inf["scenes"]})
        except (RecordingError, OSError, ValueError, TypeError) as e:
            out.append({"name": d.name, "damaged": str(e)[:200]})
    return out


@router.get("/{name}", response_model=RecordingInfo, responses=errors(404))
def get_recording(name: str, state: StateDep) -> dict:
    from rip_core.recording import recording_info

    return recording_info(rec_dir(state, name))


@router.get("/{name}/download", response_class=Response, responses={**ZIP, **errors(404)})
def download(name: str, state: StateDep) -> Response:
    """The whole recording folder as a zip."""
    d = rec_dir(state, name)
    return Response(zip_dir(d), media_type="application/zip", headers={"Content-Disposition": f'attachment; filename="{d.name}.zip"'})


@router.get("/{name}/files/{path:path}", response_class=FileResponse, responses={**FILE, **errors(404)})
def recording_file(name: str, path: str, state: StateDep) -> FileResponse:
    """One file of a recording (e.g. scene/episode_000000.viser for viser's player)."""
    d = rec_dir(state, name).resolve()
    try:
        p = (d / path).resolve()
        ok = d in p.parents and p.is_file()
    except (OSError, ValueError):  # a component too long for the file system, a NUL byte
        ok = False
    if not ok:
        raise HTTPException(404, f"no file {path[:100]!r} in recording {name!r}")
    return FileResponse(p)


@router.post("/{name}/replay", status_code=201, tags=["replay"], dependencies=[TokenDep], responses=errors(*WRITE, 404, 429), **STATE)
def open_replay(name: str, state: StateDep) -> dict:
    """Open a recording in the dashboard (a replay session with a timeline to scrub)."""
    room_for_one(state)
    d = rec_dir(state, name)
    srv = state.hub.acquire()
    try:
        rs = ReplaySession(d, srv)
    except BaseException:
        state.hub.release(srv)
        raise
    register(state, rs)
    return rs.state()


def zip_dir(d: Path) -> bytes:
    """A recording folder as zip bytes: its own files only (no link is followed)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for p in sorted(d.rglob("*")):
            if p.is_symlink() or d.resolve() not in p.resolve().parents:
                continue  # a link may point anywhere: pack only the recording's own files
            if p.is_file():
                z.write(p, f"{d.name}/{p.relative_to(d)}")
    return buf.getvalue()
