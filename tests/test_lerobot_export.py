"""`export_lerobot`: a recording as a LeRobotDataset v3.0 folder, read back by the v3 rules
alone (this file's own reader: the path templates formatted with each episode's chunk and
file index, every feature's shape in the parquet, contiguous episode ranges, the stats
recomputed from the data), the observations bit-exact, the intervention flags carried;
and, where ``lerobot`` is installed, read by LeRobot's own ``LeRobotDataset``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from rip_core.loop.episode import Episode
from rip_core.loop.schema import step_row
from rip_core.recording import LeRobotExportConfig, RecordingWriter, export_lerobot, read_recording, recording_info, row_observation


def _recording(root: Path) -> tuple[Path, dict]:
    """Two episodes: RIP (in AdaRIP) drives, a person takes over unasked (the fallback
    brakes until their first key), drives, hands back; then an autopilot-answered query
    episode. Every decision's true observation is kept: {(episode, frame): Observation}."""
    from rip_core.adarip import AdaRIPAgent, AdaRIPConfig, PersonConfig, PersonExpert
    from rip_core.agents import AgentSpec, load_agent
    from rip_core.world.control import Tracker

    person = PersonExpert(PersonConfig(release_s=None))
    rip = load_agent(AgentSpec("rip-wcm", planner="sample", planner_kwargs={"samples_per_member": 2}, seed=0))
    agent = AdaRIPAgent(rip, expert=person, config=AdaRIPConfig(query="off", update="manual"))
    w = RecordingWriter(root, info={"session": {"agent": "rip-wcm"}})
    truth = {}
    for e, (seed, steps) in enumerate(((0, 70), (3, 24))):
        ep = Episode("Town-v0", agent, seed=seed, tracker=Tracker())
        p0, h0 = ep.pose_before(0)
        w.begin_episode(task="Town-v0", seed=seed, agent="adarip-rip-wcm", start_pose=[float(p0[0]), float(p0[1]), float(h0)])
        for i in range(steps):
            if e == 0 and i == 6:
                agent.take_over()
            if e == 0 and i == 10:
                person.set_input(0.3, 0.0)
            if e == 0 and i == 50:
                agent.hand_back()
            rec = ep.step()
            frame = w.append(step_row(rec, task="Town-v0", seed=seed), ep.observation if rec.decision else None)
            if rec.decision:
                truth[(e, frame)] = ep.observation
            for f, y in rec.labels:
                w.label(f, y)
            if rec.pre_intervention:
                w.mark(rec.pre_intervention, pre_intervention=True)
        w.end_episode({"end_reason": "closed", "end_driver": rec.driver, "aborted": True})
    return root, truth


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        tmp = tmp_path_factory.mktemp("lerobot")
        rec, truth = _recording(tmp / "rec")
        summary = export_lerobot(rec, tmp / "lr")
    finally:
        torch.set_num_threads(n)
    return rec, tmp / "lr", truth, summary


# -- the v3 rules, read here without the exporter's code ------------------------------------

ARROW = {"float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_(), "string": pa.string()}


def _cell_shape(t: pa.DataType, values) -> tuple[list[int], pa.DataType]:
    """A column's element shape (every row's lengths checked equal) and its innermost type."""
    shape = []
    while pa.types.is_list(t) or pa.types.is_fixed_size_list(t) or pa.types.is_large_list(t):
        lengths = set(pa.compute.list_value_length(values).to_pylist())
        assert len(lengths) == 1, f"ragged: lengths {sorted(lengths)[:5]}"
        shape.append(lengths.pop())
        values = pa.compute.list_flatten(values)
        t = t.value_type
    return shape or [1], t


def _dense(table: pa.Table, name: str, shape: list[int]) -> np.ndarray:
    col = table.column(name).combine_chunks()
    n = len(col)
    while pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type):
        col = pa.compute.list_flatten(col)
    return col.to_numpy(zero_copy_only=False).reshape(n, *shape)


def _read_v3(root: Path):
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    for key in ("robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size", "data_files_size_in_mb", "fps", "splits", "data_path", "video_path", "features"):
        assert key in info, key
    assert "{chunk_index" in info["data_path"] and "{file_index" in info["data_path"]
    eps = pa.concat_tables([pq.read_table(p) for p in sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))]).to_pandas()
    for c, f in zip(eps["meta/episodes/chunk_index"], eps["meta/episodes/file_index"]):
        assert (root / "meta" / "episodes" / f"chunk-{int(c):03d}" / f"file-{int(f):03d}.parquet").is_file()
    tables = {}
    for c, f in sorted(set(zip(eps["data/chunk_index"].astype(int), eps["data/file_index"].astype(int)))):
        path = root / info["data_path"].format(chunk_index=c, file_index=f)
        tables[(c, f)] = pq.read_table(path)
    return info, eps, tables


@pytest.fixture(scope="module")
def split_export(exported, tmp_path_factory):
    """The same recording with one-file chunks and 1 MB data files: each episode in its own
    file of its own chunk (chunk-000/file-000, chunk-001/file-000)."""
    rec = exported[0]
    out = tmp_path_factory.mktemp("lerobot-split") / "lr"
    return rec, out, exported[2], export_lerobot(rec, out, LeRobotExportConfig(chunks_size=1, data_files_size_in_mb=1))


@pytest.mark.parametrize("which", ["one-file", "split"])
def test_the_export_reads_back_by_the_v3_rules_alone(which, exported, split_export):
    rec, root, _truth, summary = exported if which == "one-file" else split_export
    info, eps, tables = _read_v3(root)
    # the data files: many episodes in one by default; past the size, the next file of the next chunk
    assert sorted(tables) == ([(0, 0)] if which == "one-file" else [(0, 0), (1, 0)])
    assert summary["data_files"] == sorted(info["data_path"].format(chunk_index=c, file_index=f) for c, f in tables)
    feats = info["features"]
    df = read_recording(rec)
    # totals and splits
    assert info["total_episodes"] == len(eps) == 2 == summary["episodes"]
    assert info["total_frames"] == sum(t.num_rows for t in tables.values()) == len(df) == int(eps.length.sum())
    assert info["splits"] == {"train": "0:2"} and info["fps"] == 10 and info["robot_type"]
    tasks = pq.read_table(root / "meta" / "tasks.parquet").to_pandas()
    assert info["total_tasks"] == len(tasks) == 1 and list(tasks.index) == ["Town-v0"] and list(tasks.task_index) == [0]
    # every feature is a column of every data file, of its declared dtype and shape, and nothing else is
    for t in tables.values():
        assert set(t.column_names) == set(feats)
        for name, f in feats.items():
            shape, inner = _cell_shape(t.schema.field(name).type, t.column(name).combine_chunks())
            assert shape == f["shape"] and inner == ARROW[f["dtype"]], name
            assert f["names"] is None or len(f["names"]) == len(f["shape"]) or len(f["names"]) == f["shape"][0], name
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert feats[k]["shape"] == [1] and feats[k]["dtype"] == ("float32" if k == "timestamp" else "int64")
    # episodes: contiguous index ranges from 0, each in the file its row names, frames 0.., timestamps from 0
    assert list(eps.dataset_from_index) == [0] + list(eps.dataset_to_index[:-1]) and list(eps.episode_index) == [0, 1]
    for _, e in eps.iterrows():
        t = tables[(int(e["data/chunk_index"]), int(e["data/file_index"]))]
        ep_idx = _dense(t, "episode_index", [1]).reshape(-1)
        rows = np.flatnonzero(ep_idx == e.episode_index)
        assert len(rows) == e.length == e.dataset_to_index - e.dataset_from_index
        assert list(_dense(t, "index", [1]).reshape(-1)[rows]) == list(range(e.dataset_from_index, e.dataset_to_index))
        frames = _dense(t, "frame_index", [1]).reshape(-1)[rows]
        assert list(frames) == list(range(e.length))
        ts = _dense(t, "timestamp", [1]).reshape(-1)[rows]
        assert ts.dtype == np.float32 and ts[0] == 0.0 and np.array_equal(ts, (frames / 10.0).astype(np.float32))
        assert list(e.tasks) == ["Town-v0"]
    # stats.json: recomputed from the data (per element; the raster per channel)
    stats = json.loads((root / "meta" / "stats.json").read_text())
    table = pa.concat_tables(list(tables.values()))
    numeric = [k for k, f in feats.items() if f["dtype"] != "string"]
    assert set(stats) == set(numeric)
    for k in numeric:
        a = _dense(table, k, feats[k]["shape"]).astype(np.float64)
        if k == "observation.raster":
            a = a.transpose(0, 2, 3, 1).reshape(-1, a.shape[1])
        s = stats[k]
        assert s["count"] == [table.num_rows], k
        for name, fn in (("min", np.min), ("max", np.max), ("mean", np.mean), ("std", np.std)):
            np.testing.assert_allclose(np.asarray(s[name]).reshape(-1), fn(a, axis=0).reshape(-1), rtol=1e-6, atol=1e-6, err_msg=f"{k} {name}")
        for q in ("q01", "q10", "q50", "q90", "q99"):
            got = np.asarray(s[q]).reshape(-1)
            assert got.shape == np.min(a, axis=0).reshape(-1).shape and np.all(got >= np.min(a, axis=0).reshape(-1) - 1e-6) and np.all(got <= np.max(a, axis=0).reshape(-1) + 1e-6), f"{k} {q}"
    assert np.asarray(stats["observation.raster"]["mean"]).shape == (5, 1, 1)


def test_the_export_keeps_observations_bit_exact_and_the_intervention_flags(exported):
    rec, root, truth, _ = exported
    info, eps, tables = _read_v3(root)
    table = pa.concat_tables(list(tables.values()))
    feats = info["features"]
    col = {k: _dense(table, k, f["shape"]) for k, f in feats.items() if f["dtype"] != "string"}
    df = read_recording(rec)
    layout = recording_info(rec)["observation"]
    ep = col["episode_index"].reshape(-1)
    fr = col["frame_index"].reshape(-1)
    for (e, frame), o in truth.items():
        i = int(np.flatnonzero((ep == e) & (fr == frame))[0])
        np.testing.assert_array_equal(col["observation.raster"][i], o.raster)  # the export's
        np.testing.assert_array_equal(col["observation.ego"][i], o.ego)
        np.testing.assert_array_equal(col["observation.goals"][i], o.goals)
        got = row_observation(df.iloc[i], layout)  # the recording's own reader
        np.testing.assert_array_equal(got.raster, o.raster)
        np.testing.assert_array_equal(got.goals, o.goals)
        assert col["decision"][i] and col["observation.command"][i] == o.command
        if frame + 1 < (ep == e).sum():  # between decisions the decision's observation holds
            np.testing.assert_array_equal(col["observation.raster"][i + 1], o.raster)
    assert len(truth) == int(df.decision.sum())
    # the flags, LeRobot's names beside ripdash's
    np.testing.assert_array_equal(col["complementary_info.is_intervention"], col["intervention"])
    np.testing.assert_array_equal(col["intervention"].reshape(-1), df.intervention.to_numpy())
    np.testing.assert_array_equal(col["pre_intervention"].reshape(-1), df.pre_intervention.to_numpy())
    np.testing.assert_array_equal(col["waiting"].reshape(-1), df.waiting.to_numpy())
    sources = table.column("action_source").to_pylist()
    assert sources == df.action_source.tolist() and {"rip", "fallback", "person"} <= set(sources)
    np.testing.assert_array_equal(col["action"], np.stack(df.action.map(np.asarray)).astype(np.float32))
    done = col["next.done"].reshape(-1)
    assert list(np.flatnonzero(done)) == [int(eps.dataset_to_index[0]) - 1, len(df) - 1] and not col["next.success"].any()
    # the state is the pose before the step: the start pose, then the step before's end
    first = df.iloc[1]
    np.testing.assert_allclose(col["observation.state"][2], [first.ego_x, first.ego_y, first.ego_heading, first.ego_speed], rtol=1e-6)
    np.testing.assert_allclose(col["observation.state"][0][:3], df.decision_pose.iloc[0], rtol=1e-6)
    # decisions: the chosen plan first among the kept candidates; labels where demonstrations are
    dec = col["plan.valid"].reshape(-1)
    assert dec.sum() == df.plan.notna().sum() and col["plan.candidates_mask"][dec].all()
    np.testing.assert_allclose(col["plan.candidates"][dec][:, 0], col["plan.chosen"][dec], atol=1e-6)
    demo = col["demonstration"].reshape(-1)
    assert demo.sum() == df.demonstration.sum() > 0 and col["label.valid"][demo].any(axis=1).all() and not col["label.valid"][~demo].any()


def test_the_intervention_flags_say_who_drove_and_why(exported):
    """The takeover's first steps wait for the person (the fallback brakes: waiting, not an
    intervention); the person's steps are interventions; RIP's decisions in the 2 s before
    the takeover are pre-intervention, and none anywhere else."""
    rec, *_ = exported
    df = read_recording(rec)
    e0 = df[df.episode_index == 0]
    start = int(np.flatnonzero(e0.intervention_start.to_numpy())[0])
    fallback = e0[e0.driver == "fallback"]
    assert len(fallback) and fallback.waiting.all() and not fallback.intervention.any() and fallback.iloc[0].frame_index == start
    assert (e0.waiting == (e0.driver == "fallback")).all()
    person = e0[e0.driver == "person"]
    assert person.intervention.all() and not person.waiting.any()
    pre = list(e0.frame_index[e0.pre_intervention])
    assert pre == [f for f in e0.frame_index[e0.decision & (e0.driver == "rip")] if start - 20 <= f < start] and pre
    assert not df[df.episode_index == 1].pre_intervention.any()
    assert df.timestamp.dtype == np.float32 and (df.timestamp.to_numpy() == (df.frame_index.to_numpy() / 10.0).astype(np.float32)).all()


@pytest.mark.parametrize("which", ["one-file", "split"])
def test_lerobots_own_loader_reads_the_export(which, exported, split_export, monkeypatch):
    """LeRobot's ``LeRobotDataset`` (codebase v3.0) loads the folder from disk, offline: its
    totals, its episode table, and for a decision of each episode the frame ripdash
    recorded (the raster bit-exact, the action, the task, the timestamp from 0)."""
    pytest.importorskip("lerobot", reason="lerobot is not installed (it pins its own torch; see README: Recordings as datasets)")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rec, root, truth, summary = exported if which == "one-file" else split_export
    df = read_recording(rec)
    ds = LeRobotDataset("local/ripdash-export", root=root)
    assert len(ds) == summary["frames"] == len(df) and ds.num_episodes == 2 and ds.fps == 10
    starts = [int(ds.meta.episodes[e]["dataset_from_index"]) for e in range(2)]
    assert starts == [0, int((df.episode_index == 0).sum())]
    for want in (0, 1):
        (e, frame), o = next((k, v) for k, v in truth.items() if k[0] == want and k[1] > 0)
        item = ds[starts[e] + frame]
        assert int(item["episode_index"]) == e and int(item["frame_index"]) == frame
        np.testing.assert_array_equal(item["observation.raster"].numpy(), o.raster)
        np.testing.assert_array_equal(item["observation.goals"].numpy(), o.goals)
        row = df[(df.episode_index == e) & (df.frame_index == frame)].iloc[0]
        np.testing.assert_array_equal(item["action"].numpy(), np.asarray(row.action, np.float32))
        assert item["task"] == "Town-v0" and float(item["timestamp"]) == pytest.approx(frame / 10)
