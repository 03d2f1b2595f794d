"""Dashboard sessions: one protocol (``DashboardSession``), three kinds.

- ``protocol.py``: the protocol, ``SessionError``, who is connected (``Presence``), the
  state stream's subscribers (``Listeners``);
- ``config.py``: ``SessionConfig``, ``ModelCache``, the agent a config builds;
- ``live.py``: ``LiveSession``, one ``Episode`` driven step by step, recorded and drawn;
- ``tour.py``: ``TourSession``, the Demo's tour (``DEMO_TOUR``), a live session;
- ``replay.py``: ``ReplaySession``, a recording shown row by row;
- ``rows.py``: what a state and a timeline show, read from step-table rows (live and
  replay alike).
"""

from __future__ import annotations

from pathlib import Path

from .config import DEFAULT_PLANNER, DEMO_MIN_QUERY_S, DEMO_SECONDS, ModelCache, SessionConfig
from .live import LiveSession
from .protocol import DashboardSession, Presence, SessionError
from .replay import ReplaySession
from .rows import EXTRA_SCORES
from .tour import DEMO_TASKS, DEMO_TOUR, TourSession

__all__ = [
    "DEFAULT_PLANNER", "DEMO_MIN_QUERY_S", "DEMO_SECONDS", "DEMO_TASKS", "DEMO_TOUR", "EXTRA_SCORES",
    "DashboardSession", "LiveSession", "ModelCache", "Presence", "ReplaySession", "SessionConfig",
    "SessionError", "TourSession", "open_live",
]  # fmt: skip


def open_live(cfg: SessionConfig, models: ModelCache, recordings_root: Path, viser_server=None) -> LiveSession:
    """A new live session: the Demo's tour when ``cfg.demo``, else one episode of ``cfg.task``."""
    kind = TourSession if cfg.demo else LiveSession
    return kind(cfg, models, recordings_root, viser_server=viser_server)
