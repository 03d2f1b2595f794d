"""Long use of the dashboard (issue 14, "Limits and long use"): counters that count each
episode once, the AdaRIP buffer cap, the recordings quota and the candidates kept per
step, partial recordings consolidated on the next start, idle sessions expired and
memory given back on delete. Real sessions (simulator, shipped model, viser) and a real
uvicorn on 127.0.0.1 where a server is named."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _session(tmp_path, **kw):
    from app.session import ModelCache, Session, SessionConfig

    cfg = SessionConfig(**{"task": "Town-v0", "seed": 0, "query": "off", **kw})
    return Session(cfg, ModelCache(), tmp_path / "rec", viser_server=None)


def _short_episodes(s, seconds: float = 0.4) -> None:
    """Episodes of ``seconds`` simulated seconds (the world's own time limit): the next
    reset starts one; a test of many episodes then takes a second, not minutes."""
    s.episode.world.config.time_limit = seconds


# ------------------------------------------------------------------ episode counter


def test_ten_episodes_count_ten(tmp_path, one_thread):
    """After 10 episodes that ended (done, then reset), the counters read 10, and the
    recording has 10 episode lines, not 20."""
    s = _session(tmp_path)
    try:
        _short_episodes(s)
        s.reset()  # the first episode was started before the time limit: start a short one
        ended0 = s.ada.counters["episodes"]
        lines0 = len((s.recording_dir / "meta" / "episodes.jsonl").read_text().splitlines())
        for i in range(10):
            while s.mode != "done":
                s.step_decision()
            assert s.episode.done
            s.reset(seed=i + 1)
        assert s.ada.counters["episodes"] - ended0 == 10
        assert s.state()["counters"]["episodes"] - ended0 == 10
        lines = (s.recording_dir / "meta" / "episodes.jsonl").read_text().splitlines()
        assert len(lines) - lines0 == 10
        assert all(not json.loads(l)["aborted"] for l in lines[lines0:])
    finally:
        s.close()
    # closing after "done" does not end the last episode twice either
    assert s.ada.counters["episodes"] - ended0 == 10
