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


def test_takeover_driven_to_the_episode_end_is_labelled_through_the_end(tmp_path, one_thread):
    """A person takes over and drives (full throttle, straight) until the episode
    ends: every one of their decisions is a demonstration, the last 4 s included (label =
    what was driven, ``label_valid`` False past the end), the rows carry the HIL flags,
    meta/info.json declares every column, and AdaRIP's buffer holds as many as the file."""
    from app.session import LiveSession, ModelCache, SessionConfig
    from rip_core.loop.episode import PRE_INTERVENTION_S

    s = LiveSession(SessionConfig(task="Town-v0", seed=0, samples_per_member=2, query="off"), ModelCache(), tmp_path)
    try:
        for _ in range(6):  # RIP drives a little first: its decisions before the takeover
            s.step_decision()
        s.take_over()
        n = 0
        while not s.episode.done and n < 400:
            s.set_input(1.0, 0.0)  # full throttle, straight on: it leaves the road at a bend
            s.step_decision()
            s.pause()  # the test steps: no run loop in between (a takeover's wait would start one)
            n += 1
        assert s.episode.done, "the person's drive did not end the episode"
        buffer_size = len(s.ada.buffer)
        rec_dir = s.recording_dir
    finally:
        s.close()
    df = read_recording(rec_dir)
    assert list(df.columns) == list(COLUMNS)
    person = df[df.driver == "person"]
    dec = person[person.decision]
    assert len(dec) > 10 and person.intervention.all() and (person.action_source == "person").all()
    # every person decision with at least one position driven is labelled, the last ones too
    end = len(df)
    offsets = np.arange(1, 9) * 5
    expect = [int(f) for f in dec.frame_index if f + offsets[0] <= end]
    got = [int(f) for f in df.frame_index[df.demonstration]]
    assert got == expect and df.demonstration.sum() == buffer_size
    assert df.label_plan.notna().sum() == buffer_size
    partial = df[df.demonstration & df.label_valid.map(lambda v: v is not None and not all(v))]
    assert len(partial) >= 7, "the decisions of the last 4 s carry partial labels"
    for _, r in partial.iterrows():  # valid exactly where the horizon was driven, held after
        valid = np.array(r.label_valid, dtype=bool)
        assert list(valid) == list(r.frame_index + offsets <= end)
        y = np.array([list(p) for p in r.label_plan])
        assert np.allclose(y[~valid], y[valid][-1])
    # the last partial label's last valid position is the car's position at that time
    # (the record offsets[k] - 1 after the decision), in the decision's frame
    from rip_core.world.geometry import world_to_ego

    r = partial.iloc[-1]
    valid = np.array(r.label_valid, dtype=bool)
    y = np.array([list(p) for p in r.label_plan])
    at = df.iloc[int(r.frame_index + offsets[valid][-1] - 1)]
    p0 = df.iloc[int(r.frame_index) - 1]  # the pose before the decision: its frame
    there = world_to_ego(np.array([[at.ego_x, at.ego_y]]), np.array([p0.ego_x, p0.ego_y]), p0.ego_heading)[0]
    assert np.allclose(y[-1], there, atol=1e-3)
    # RIP's decisions: not interventions, source rip, proposed = executed; the ones in the
    # 2 s before the takeover are marked pre_intervention
    rip = df[df.driver == "rip"]
    assert len(rip) and not rip.intervention.any() and (rip.action_source == "rip").all()
    assert np.allclose(np.stack(rip.proposed_action.map(np.array)), np.stack(rip.action.map(np.array)))
    t0 = int(df.frame_index[df.intervention_start].iloc[0])
    pre = [int(f) for f in df.frame_index[df.pre_intervention]]
    assert pre == [f for f in rip[rip.decision].frame_index if f >= t0 - PRE_INTERVENTION_S * 10] and pre
    # while the person drives RIP still proposes: a command different from the person's
    props = np.stack(person.proposed_action.map(np.array))
    assert np.isfinite(props).all() and not np.allclose(props, np.stack(person.action.map(np.array)))
    info = json.loads((rec_dir / "meta" / "info.json").read_text())
    feats = info["features"]
    assert list(feats) == list(COLUMNS)
    assert feats["label_plan"]["shape"] == [None, 2] and feats["label_plan"]["dtype"] == "float32"
    assert feats["action"] == {"dtype": "float64", "shape": [2], "names": ["acceleration", "steering"], "description": COLUMNS["action"].split(": ", 1)[1]}
    assert feats["demonstration"]["dtype"] == "bool" and feats["demonstration"]["shape"] == [1]
    assert all({"dtype", "shape", "names", "description"} <= set(f) for f in feats.values())


def _takeover_recording(root: Path) -> tuple[Episode, Path]:
    """RIP drives, a person takes over unasked (the fallback brakes until their first
    key), drives, hands back: every new column has something to say."""
    from rip_core.adarip import AdaRIPAgent, AdaRIPConfig, PersonConfig, PersonExpert
    from rip_core.agents import AgentSpec, load_agent
    from rip_core.world.control import Tracker

    person = PersonExpert(PersonConfig(release_s=None))  # a held key holds: no wall-clock release
    rip = load_agent(AgentSpec("rip-wcm", planner="sample", planner_kwargs={"samples_per_member": 2}, seed=0))
    agent = AdaRIPAgent(rip, expert=person, config=AdaRIPConfig(query="off", update="manual"))
    ep = Episode("Town-v0", agent, seed=0, tracker=Tracker())
    w = RecordingWriter(root)
    p0, h0 = ep.pose_before(0)
    w.begin_episode(task="Town-v0", seed=0, start_pose=[float(p0[0]), float(p0[1]), float(h0)])
    for i in range(70):
        if i == 6:
            agent.take_over()
        if i == 10:
            person.set_input(0.3, 0.0)
        if i == 50:
            agent.hand_back()
        rec = ep.step()
        w.append(step_row(rec, task="Town-v0", seed=0))
        for frame, y in rec.labels:
            w.label(frame, y)
    return ep, w.end_episode()


def test_the_record_says_the_pose_the_events_and_when_a_label_was_known(tmp_path, one_thread):
    ep, out = _takeover_recording(tmp_path / "rec")
    df = read_recording(tmp_path / "rec")
    recs = ep.records
    # the decision pose is Episode.pose_before, on decision steps only
    for r, pose in zip(recs, df.decision_pose):
        if r.decision:
            p, h = ep.pose_before(r.step)
            assert r.decision_pose == (p[0], p[1], h) and list(pose) == list(r.decision_pose)
        else:
            assert r.decision_pose is None and pose is None
    # the takeover starts with the fallback braking (no key yet): a takeover, not an intervention
    start = next(r for r in recs if r.intervention_start)
    assert start.driver == "fallback" and not start.query and start.events == ["takeover"]
    assert [k for r in recs for k in r.events] == ["takeover", "hand_back"]
    assert [list(e) for e in df.events] == [r.events for r in recs]
    # a label is known at the end of its horizon (Episode.label_horizon), as the record carried it
    carried = {k: r.step for r in recs for k, _ in r.labels}
    assert carried and all(at == k + ep.label_horizon - 1 for k, at in carried.items())
    lab = df[df.demonstration]
    assert dict(zip(lab.frame_index, lab.label_frame)) == carried
    assert (df.label_frame[~df.demonstration] == -1).all()


def test_recordings_of_the_first_format_read_with_the_new_columns_derived(tmp_path, one_thread):
    """A recording written before ``events``, ``decision_pose`` and ``label_frame`` existed
    (parquet or a crash-left stream) reads with them derived by the loop's own rules."""
    import pyarrow.parquet as pq

    from rip_core.recording import DERIVED_COLUMNS

    _ep, out = _takeover_recording(tmp_path / "rec")
    new = read_recording(tmp_path / "rec")
    pq.write_table(pq.read_table(out).drop_columns(list(DERIVED_COLUMNS)), out)  # the first format
    old = read_recording(tmp_path / "rec")
    assert list(old.columns) == list(COLUMNS)
    # a partial stream of the first format: rows and label lines without the new keys
    stream = out.with_name("episode_000001.partial.jsonl")
    with open(stream, "w") as f:
        for r in pq.read_table(out).to_pylist():
            f.write(json.dumps({k: v for k, v in r.items() if k not in ("label_plan", "label_valid", "demonstration")}) + "\n")
            if r["label_plan"] is not None:
                f.write(json.dumps({"_label": r["frame_index"], "label_plan": r["label_plan"], "label_valid": r["label_valid"], "demonstration": True}) + "\n")
    both = read_recording(tmp_path / "rec")
    meta = json.loads((tmp_path / "rec" / "meta" / "episodes.jsonl").read_text().splitlines()[0])
    with open(tmp_path / "rec" / "meta" / "episodes.jsonl", "a") as f:
        f.write(json.dumps({**meta, "episode_index": 1}) + "\n")  # the same start pose
    both = read_recording(tmp_path / "rec")
    for name in DERIVED_COLUMNS:
        want = [None if v is None else list(v) if not np.isscalar(v) else v for v in new[name]]
        for got in (old[name], both[name][: len(new)], both[name][len(new):]):
            assert [None if v is None else list(v) if not np.isscalar(v) else v for v in got] == want, name
