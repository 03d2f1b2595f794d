"""Bounds on long use of ``rip serve``: the recordings quota, idle-session expiry, and
memory given back when a session closes.

- ``--recordings-quota`` (default 2 GB): before a recorded session starts, and every
  reaper tick, the oldest *finished* recordings (no live session writes them, no partial
  episode) are deleted until ``recordings/`` is under the quota; if only live ones are
  left and it is still over, a new recorded session is refused (507, saying so).
- ``--idle-timeout`` (default 1800 s): a session with no client (no session WebSocket,
  no pilot, no 3D view) and no request naming it for that long is closed, as a
  DELETE would close it (its recording finished).
- ``close_session``: one way to close (DELETE, expiry): the session's loop thread
  joined, its viser server stopped, its references dropped, then ``gc`` and glibc's
  ``malloc_trim`` so the freed memory goes back to the OS; every reaper tick trims too
  (what an episode's end freed).
- ``fix_mmap_threshold``: glibc's mmap threshold held at 4 MiB (not raised as large blocks
  come and go), so what an episode's end freed in a thread's arena goes back too.
"""

from __future__ import annotations

import asyncio
import ctypes
import gc
import logging
import os
import re
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .session import DashboardSession
    from .state import AppState

log = logging.getLogger("ripdash.limits")

DEFAULT_QUOTA = 2 * 1024**3  # bytes: ~7 hours of default sessions at ~300 MB per hour
DEFAULT_IDLE_TIMEOUT = 1800.0  # seconds


class QuotaError(Exception):
    """recordings/ is over its quota and nothing can be rotated out (HTTP 507)."""


_UNITS = {"": 1, "b": 1, "k": 1024, "kb": 1024, "kib": 1024, "m": 1024**2, "mb": 1024**2, "mib": 1024**2, "g": 1024**3, "gb": 1024**3, "gib": 1024**3, "t": 1024**4, "tb": 1024**4, "tib": 1024**4}


def parse_size(text: str) -> int:
    """``"2GB"``, ``"500 MiB"``, ``"0"`` (no quota) -> bytes (binary units). ValueError otherwise."""
    m = re.fullmatch(r"\s*([0-9]+(?:\.[0-9]+)?)\s*([A-Za-z]*)\s*", str(text))
    if not m or m.group(2).lower() not in _UNITS:
        raise ValueError(f"{text!r} is not a size: write e.g. 2GB, 500MB, 0 (no quota)")
    return int(float(m.group(1)) * _UNITS[m.group(2).lower()])


def human(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1024 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TB"


def tree_size(d: Path) -> int:
    """Bytes under ``d`` (links not followed, counted as themselves)."""
    total = 0
    stack = [d]
    while stack:
        try:
            with os.scandir(stack.pop()) as it:
                for e in it:
                    try:
                        if e.is_dir(follow_symlinks=False):
                            stack.append(Path(e.path))
                        else:
                            total += e.stat(follow_symlinks=False).st_size
                    except OSError:
                        continue
        except OSError:
            continue
    return total


def live_recordings(state: "AppState") -> set[str]:
    """The recordings an open session writes or reads: never rotated out."""
    return {s.recording_dir.name for s in list(state.sessions.values()) if s.recording_dir is not None}


def enforce_quota(root: Path, quota: int, live: set[str]) -> tuple[int, list[str]]:
    """Delete the oldest finished recordings until ``root`` holds less than ``quota`` bytes.
    Returns (bytes held afterwards, names removed). ``quota <= 0``: no quota."""
    root = Path(root)
    if quota <= 0 or not root.is_dir():
        return 0, []
    sizes: dict[Path, int] = {}
    for d in root.iterdir():
        if d.is_symlink():
            continue  # a link is the user's own: never followed, never removed
        sizes[d] = tree_size(d) if d.is_dir() else d.lstat().st_size
    total = sum(sizes.values())
    removed: list[str] = []
    if total < quota:
        return total, removed

    def finished(d: Path) -> bool:
        if d.name in live or not d.is_dir() or not (d / "meta" / "info.json").is_file():
            return False
        return not any((d / "data").glob("*/*.partial.jsonl"))

    for d in sorted((d for d in sizes if finished(d)), key=lambda d: (d / "meta" / "info.json").stat().st_mtime):
        if total < quota:
            break
        try:
            shutil.rmtree(d)
        except OSError as e:
            log.warning("recordings quota: could not remove %s: %s", d, e)
            continue
        total -= sizes[d]
        removed.append(d.name)
        log.warning("recordings quota (%s): removed the oldest finished recording %s (%s)", human(quota), d.name, human(sizes[d]))
    return total, removed


def room_for_a_recording(state: "AppState") -> None:
    """Before a recorded session starts: rotate, then refuse if still over the quota."""
    quota = state.settings.recordings_quota
    held, _ = enforce_quota(state.settings.recordings, quota, live_recordings(state))
    if quota > 0 and held >= quota:
        raise QuotaError(
            f"recordings/ holds {human(held)}, over its quota of {human(quota)} (rip serve --recordings-quota), "
            "and all of it belongs to live sessions: delete a session, start this one with record=false, or raise the quota"
        )


#: glibc's mallopt parameter numbers (malloc.h)
M_MMAP_THRESHOLD = -3
#: blocks this big or bigger get their own mmap, unmapped (given back) on free
MMAP_THRESHOLD = 4 * 1024**2


def fix_mmap_threshold(threshold: int = MMAP_THRESHOLD) -> bool:
    """Fix glibc's mmap threshold (``mallopt(M_MMAP_THRESHOLD)``), which also fixes its trim
    threshold at the default 128 KiB. Returns whether it was set.

    Why: glibc raises the threshold to the size of each large block it unmaps (up to
    32 MiB) and the trim threshold to twice that. Each episode's end serialises its 3D
    scene (viser compresses with one worker thread per core, so its multi-MB buffers are
    freed in short-lived threads' arenas); after the first, blocks of that size come from
    the arenas' heaps, and a thread arena keeps up to the raised trim threshold at its
    top, which ``malloc_trim`` never releases (it trims only the main arena's top), so
    every arena would hold on to memory a deleted session freed (``benchmarks/bench_memory.py``
    measures it; ``MALLOC_ARENA_MAX=2`` helps too, but only before the arenas exist). A
    ``MALLOC_MMAP_THRESHOLD_`` in the environment (glibc's own setting) is left as it is."""
    if os.environ.get("MALLOC_MMAP_THRESHOLD_") is not None:
        return False
    try:
        return bool(ctypes.CDLL("libc.so.6").mallopt(M_MMAP_THRESHOLD, int(threshold)))
    except (OSError, AttributeError):
        return False  # not glibc


def trim_heap() -> None:
    """Hand freed heap pages back to the OS (glibc ``malloc_trim``): an episode's end
    (its scene serialised, its parquet written) frees tens of MB that glibc would keep."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass  # not glibc: the allocator keeps its pages for reuse


def release_memory() -> None:
    """Collect cycles, then trim the heap."""
    gc.collect()
    trim_heap()


def close_session(state: "AppState", sid: str, trim: bool = True) -> "DashboardSession | None":
    """Close and forget session ``sid`` (DELETE, expiry): returns it, or None if gone."""
    with state.lock:
        s = state.sessions.pop(sid, None)
        state.seen.pop(sid, None)
    if s is None:
        return None
    server = s.server
    try:
        s.close()  # its thread joined
    finally:
        if server is not None:
            state.hub.release(server)
        s.release()  # what it held is dropped at once: a caller keeping the object keeps bytes only
    if trim:
        release_memory()
    return s


def has_clients(s: "DashboardSession") -> bool:
    """A session WebSocket (pilot or viewer) or a 3D view is connected."""
    if s.presence.watched:
        return True
    try:
        return s.server is not None and len(s.server.get_clients()) > 0
    except Exception:
        return False


def idle_sessions(state: "AppState", now: float) -> list[str]:
    """Sessions nobody watched or asked about for ``settings.idle_timeout`` seconds."""
    timeout = state.settings.idle_timeout
    out = []
    for sid, s in list(state.sessions.items()):
        if has_clients(s):
            state.seen[sid] = now
            continue
        last = state.seen.setdefault(sid, now)
        if timeout > 0 and now - last > timeout:
            out.append(sid)
    return out


async def reaper(state: "AppState", interval: float | None = None) -> None:
    """Runs in the app's lifespan: expires idle sessions, keeps the recordings quota."""
    while True:
        timeout = state.settings.idle_timeout  # read each tick: a test (or a later setting) may change it
        await asyncio.sleep(interval or (min(30.0, max(0.25, timeout / 4)) if timeout > 0 else 30.0))
        try:
            for sid in idle_sessions(state, time.time()):
                log.warning("session %s: no client and no request for %.0f s (rip serve --idle-timeout): closed", sid, timeout)
                await asyncio.to_thread(close_session, state, sid)
            if state.settings.recordings_quota > 0:
                await asyncio.to_thread(enforce_quota, state.settings.recordings, state.settings.recordings_quota, live_recordings(state))
            await asyncio.to_thread(trim_heap)
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("reaper tick failed")
