"""rip_core.recording: the labelled schema, the append-only writer (a killed writer
loses at most the step in flight), the reader of both forms, labels, safe names."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rip_core.loop.episode import Episode
from rip_core.loop.schema import COLUMNS, step_row
from rip_core.recording import RecordingError, RecordingWriter, list_episode_files, read_recording, recording_info, safe_child
from rip_core.world.expert import Autopilot


def _drive(writer: RecordingWriter, n: int, seed: int = 0) -> Episode:
    ep = Episode("Town-v0", Autopilot(), seed=seed)
    writer.begin_episode(task="Town-v0", seed=seed)
    for _ in range(n):
        rec = ep.step()
        writer.append(step_row(rec, task="Town-v0", seed=seed))
        for frame, y in rec.labels:  # the autopilot is an expert: its decisions get labels
            writer.label(frame, y)
    return ep


def test_writer_consolidates_to_parquet_with_documented_columns(tmp_path):
    w = RecordingWriter(tmp_path / "rec", info={"session": {"agent": "autopilot"}})
    ep = _drive(w, 60)
    out = w.end_episode(ep.summary())
    df = pd.read_parquet(out)
    assert list(df.columns) == list(COLUMNS)
    assert len(df) == 60 and list(df.frame_index) == list(range(60)) and list(df["index"]) == list(range(60))
    assert np.allclose(df[["ego_x", "ego_y"]].to_numpy(), ep.trajectory())
    assert (df.driver == "autopilot").all() and df.tau.isna().all()  # a direct driver queries nobody
    assert not (df["query"] | df.intervention_start | df.intervention_end).any()
    assert np.array([list(v) for v in df.traffic.iloc[-1]]).shape == (len(ep.world.traffic()), 4)
    # labels: the autopilot's driven futures, identical to Episode.driven_plans
    keep, plans = ep.driven_plans()
    lab = df[df.label_plan.notna()]
    assert len(lab) == len(keep) > 0
    got = np.array([np.array([list(p) for p in y]) for y in lab.label_plan])
    assert np.allclose(got, plans, atol=1e-3)
    assert not list_episode_files(tmp_path / "rec")[0].name.endswith(".jsonl")
    info = recording_info(tmp_path / "rec")
    assert info["total_frames"] == 60 and info["episodes"][0]["finished"] and info["session"]["agent"] == "autopilot"
    # a second episode continues the global index
    _drive(w, 4, seed=1)
    w.end_episode()
    all_rows = read_recording(tmp_path / "rec")
    assert len(all_rows) == 64 and list(all_rows["index"]) == list(range(64)) and list(all_rows.episode_index.unique()) == [0, 1]


_CHILD = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    sys.path.insert(0, {root!r})
    from rip_core.loop.episode import Episode
    from rip_core.loop.schema import step_row
    from rip_core.recording import RecordingWriter
    from rip_core.world.expert import Autopilot
    w = RecordingWriter(Path({out!r}))
    ep = Episode("Town-v0", Autopilot(), seed=0)
    w.begin_episode(task="Town-v0", seed=0)
    while True:
        rec = ep.step()
        i = w.append(step_row(rec, task="Town-v0", seed=0))
        print(i, flush=True)
    """
)


def test_killed_writer_loses_at_most_the_step_in_flight(tmp_path):
    out = tmp_path / "killed"
    root = str(Path(__file__).resolve().parent.parent)
    proc = subprocess.Popen([sys.executable, "-c", _CHILD.format(root=root, out=str(out))], stdout=subprocess.PIPE, text=True)
    try:
        last = -1
        while last < 30:
            last = int(proc.stdout.readline())
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    partial = out / "data" / "chunk-000" / "episode_000000.partial.jsonl"
    assert partial.exists()
    df = read_recording(out)  # never consolidated, still readable
    assert len(df) >= last + 1  # every step reported written is there
    assert list(df.frame_index) == list(range(len(df))) and list(df.columns) == list(COLUMNS)
    # the step in flight (a torn last line) is skipped, not an error
    with open(partial, "a") as f:
        f.write('{"frame_index": 999, "ego_x": 1.')
    df2 = read_recording(out)
    assert len(df2) == len(df)
    # a writer opened on the same folder starts a new episode and keeps the old data
    w = RecordingWriter(out)
    assert w.begin_episode() == 1
    w.end_episode()
    assert len(read_recording(out)) == len(df)


def test_recording_names_cannot_escape(tmp_path):
    assert safe_child(tmp_path, "session-1.a_b") == (tmp_path / "session-1.a_b").resolve()
    for bad in ("../x", "a/b", "/etc", "..", ".", "", "x" * 200, "a\\b", "ok\n"):
        with pytest.raises(RecordingError):
            safe_child(tmp_path, bad)
    with pytest.raises(RecordingError):
        read_recording(tmp_path)  # not a recording
