"""``/api/recordings``: list, describe, download, serve files of, and replay recordings."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path
from typing import Literal

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import FileResponse, Response

from ...schemas import RecordingInfo, RecordingListing
from ...session import ReplaySession
from ...state import AppState
from ..deps import StateDep, TokenDep
from ..openapi import WRITE, errors
from .sessions import STATE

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
    """Every recording with its tasks, agent, episodes and frames; ``damaged`` is null for a
    whole one, else why it cannot be trusted (a finished episode that does not match its
    checksum, an unreadable meta/info.json): its replay is refused."""
    from rip_core.recording import recording_summary, recover_partials

    out = []
    root = state.settings.recordings
    recover_partials(root)  # what a crashed writer left becomes a normal episode first
    for d in sorted(root.iterdir()) if root.exists() else []:
        if d.is_symlink() or not (d / "meta" / "info.json").is_file():
            continue
        try:
            out.append(recording_summary(d))
        except (OSError, ValueError, TypeError) as e:
            out.append({"name": d.name, "damaged": f"unreadable ({type(e).__name__}: {str(e)[:160]})"})
    return out


@router.get("/{name}", response_model=RecordingInfo, responses=errors(404))
def get_recording(name: str, state: StateDep) -> dict:
    from rip_core.recording import recording_info

    return recording_info(rec_dir(state, name))


@router.get("/{name}/download", response_class=Response, responses={**ZIP, **errors(404)})
def download(name: str, state: StateDep, format: Literal["zip", "lerobot"] = Query("zip", description="zip: the recording folder as it is; lerobot: the recording as a LeRobotDataset v3.0 folder (refused with 400 for a damaged recording)")) -> Response:
    """The recording as a zip: its own folder, or (``format=lerobot``) its LeRobot export."""
    d = rec_dir(state, name)
    if format == "zip":
        return Response(zip_dir(d), media_type="application/zip", headers={"Content-Disposition": f'attachment; filename="{d.name}.zip"'})
    import tempfile

    from rip_core.recording import export_lerobot

    with tempfile.TemporaryDirectory(prefix="ripdash-export-") as tmp:
        out = Path(tmp) / f"{d.name}-lerobot"
        export_lerobot(d, out)  # a damaged recording: RecordingError -> 400
        data = zip_dir(out)
    return Response(data, media_type="application/zip", headers={"Content-Disposition": f'attachment; filename="{d.name}-lerobot.zip"'})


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
    """Open a recording in the dashboard (a replay session with a timeline to scrub). A
    damaged recording (see the list's ``damaged``) is refused with 400 and the reason."""
    from rip_core.recording import RecordingError, check_recording

    d = rec_dir(state, name)
    why = check_recording(d)
    if why:
        raise RecordingError(f"recording {name!r} is damaged: {why}")
    with state.reserve_slot():
        srv = state.hub.acquire()
        try:
            rs = ReplaySession(d, srv)
        except BaseException:
            state.hub.release(srv)
            raise
        state.add(rs)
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
