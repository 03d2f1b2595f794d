"""A recording as a LeRobotDataset v3.0 folder: ``export_lerobot`` writes one,
``read_lerobot`` reads one back by the v3 rules (the path templates of meta/info.json
formatted with each episode's chunk and file index).

Layout (LeRobot's own, codebase_version ``v3.0``)::

    meta/info.json                                   codebase_version, fps, robot_type, totals,
                                                     chunks_size, splits, path templates, features
    meta/stats.json                                  min, max, mean, std, count, q01..q99 per feature
    meta/tasks.parquet                               task (the index) -> task_index
    meta/episodes/chunk-000/file-000.parquet         one row per episode: length, tasks,
                                                     data/chunk_index, data/file_index,
                                                     dataset_from_index, dataset_to_index,
                                                     meta/episodes/chunk_index, file_index,
                                                     per-episode stats, ripdash/* (source episode,
                                                     seed, agent, why it ended)
    data/chunk-000/file-000.parquet                  the frames of many episodes, in order
    meta/ripdash.json                                what each feature means, the source recording

One frame per control step (fps = the recording's control rate, 10). A frame is LeRobot's
(observation at ``timestamp``, the action taken from it, what happened next):

- ``observation.state`` ``[x, y, heading, speed]``: the ego before the step (world frame).
- ``observation.raster`` ``[C, H, W]`` float32, ``observation.ego`` ``[3]``, ``observation.goals``
  ``[G, 2]``, ``observation.command``: the observation of the decision in force (the agent
  observes at its decisions, every second step at 5 Hz; ``decision`` marks those frames),
  bit-exactly as ``World.observe()`` made it. Present when the recording stored observations.
- ``action`` ``[acceleration, steering]``; ``next.done`` (the episode's last frame),
  ``next.success`` (it ended at the destination).
- the intervention flags: ``intervention`` and ``complementary_info.is_intervention`` (a
  person or expert drove instead of the agent; LeRobot's HIL convention), ``action_source``,
  ``pre_intervention`` (Sirius), ``waiting``, ``query``, ``intervention_start``/``_end``,
  ``proposed_action`` (+ ``proposed_action_valid``).
- the decision (on decision frames; zeros with the ``*_valid``/``*_mask`` False elsewhere):
  ``plan.chosen`` ``[T, 2]``, ``plan.u``, the top ``N`` candidates ``plan.candidates``
  ``[N, T, 2]`` with ``plan.candidates_score`` and ``plan.candidates_mask`` (the chosen one
  first, then by score; padded), the demonstration label ``label.plan`` ``[T, 2]`` with
  ``label.valid`` ``[T]``, ``demonstration``.

Ragged data (every candidate, the K x N log-likelihoods, the traffic, the events and
infraction names, the diagnostics) stays in the ripdash recording the export names.
Stats: per element for vectors and arrays, per channel (``[C, 1, 1]``) for the raster;
booleans as 0/1; strings have none.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .store import FORMAT, RecordingError, read_recording, recording_info, rasters

#: LeRobot's dataset format version (``lerobot.datasets.lerobot_dataset.CODEBASE_VERSION``)
CODEBASE_VERSION = "v3.0"
CHUNK_FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE_PATTERN + ".parquet"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE_PATTERN + ".parquet"
TASKS_PATH = "meta/tasks.parquet"
ROBOT_TYPE = "ripdash_highway_car"
#: the per-frame features every LeRobot dataset has
DEFAULT_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)


@dataclass
class LeRobotExportConfig:
    """How a recording becomes a LeRobot dataset.

    Attributes:
        top_candidates: N, the candidates kept per decision (the chosen one and the best
            scored others; fewer are padded and masked).
        chunks_size: files per chunk folder (LeRobot's ``chunks_size``).
        data_files_size_in_mb: a data file takes whole episodes until about this size
            (LeRobot's ``data_files_size_in_mb``, in-memory bytes).
    """

    top_candidates: int = 8
    chunks_size: int = 1000
    data_files_size_in_mb: int = 100

    def __post_init__(self) -> None:
        if self.top_candidates < 1 or self.chunks_size < 1 or self.data_files_size_in_mb < 1:
            raise RecordingError("top_candidates, chunks_size and data_files_size_in_mb must be >= 1")


def _feature(dtype: str, shape: tuple, names: Any, doc: str) -> dict:
    return {"dtype": dtype, "shape": list(shape), "names": None if names is None else list(names), "doc": doc}


def export_features(T: int, G: int, N: int, layout: "dict | None") -> dict[str, dict]:
    """The export's features (LeRobot's dtype, shape, names; ``doc`` goes to meta/ripdash.json)
    for plans of T positions, G route goals, N candidates and the raster ``layout`` (None:
    the recording stored no observation)."""
    f: dict[str, dict] = {
        "observation.state": _feature("float32", (4,), ("x", "y", "heading", "speed"), "the ego before the step: world x, y [m], heading [rad], speed [m/s]"),
    }
    if layout is not None:
        C, H, W = int(layout["channels"]), int(layout["height"]), int(layout["width"])
        f.update({
            "observation.raster": _feature("float32", (C, H, W), ("channel", "height", "width"), "the ego-frame raster of the decision in force (channels: drivable, markings, cars, elevation, cars 1 s ago), bit-exactly as World.observe() made it"),
            "observation.ego": _feature("float32", (3,), ("speed", "yaw_rate", "acceleration"), "the model's ego input of the decision in force"),
            "observation.goals": _feature("float32", (G, 2), ("goal", "xy"), "the route goals of the decision in force, in its ego frame [m]"),
            "observation.command": _feature("int64", (1,), None, "the route command of the decision in force (index into rip_core.names.COMMANDS)"),
        })
    f.update({
        "action": _feature("float32", (2,), ("acceleration", "steering"), "the executed command: acceleration [m/s^2], steering [rad]"),
        "next.done": _feature("bool", (1,), None, "the episode's last frame"),
        "next.success": _feature("bool", (1,), None, "the episode ended at its destination at this frame"),
        "decision": _feature("bool", (1,), None, "the agent observed and decided at this frame (its plan.* and label.* are set)"),
        "intervention": _feature("bool", (1,), None, "an expert or person drove instead of the agent's plan"),
        "complementary_info.is_intervention": _feature("bool", (1,), None, "the same as intervention, under LeRobot's HIL name"),
        "action_source": _feature("string", (1,), None, "who produced the action: rip (the agent's plan), person, autopilot, fallback"),
        "pre_intervention": _feature("bool", (1,), None, "an agent decision in the 2 s before a query or takeover a person then drove (Sirius)"),
        "waiting": _feature("bool", (1,), None, "a query or takeover waits for the person's first input; the fallback brakes"),
        "query": _feature("bool", (1,), None, "AdaRIP queried the expert at this frame (u > tau)"),
        "intervention_start": _feature("bool", (1,), None, "an expert or person took control at this frame"),
        "intervention_end": _feature("bool", (1,), None, "control returned to the agent at this frame"),
        "proposed_action": _feature("float32", (2,), ("acceleration", "steering"), "the command the agent's plan proposed (zeros where proposed_action_valid is False)"),
        "proposed_action_valid": _feature("bool", (1,), None, "the agent's plan proposed a command at this frame"),
        "infraction": _feature("bool", (1,), None, "an infraction began at this frame (its kind is in the recording)"),
        "model_version": _feature("int64", (1,), None, "the AdaRIP model version that planned (0 = as loaded)"),
        "plan.valid": _feature("bool", (1,), None, "a decision with a plan at this frame"),
        "plan.chosen": _feature("float32", (T, 2), ("t", "xy"), "the chosen plan y*, ego frame of the decision [m]"),
        "plan.u": _feature("float32", (1,), None, "u = Var_k log q_k(y*|x) of the decision (0 where plan.u_valid is False)"),
        "plan.u_valid": _feature("bool", (1,), None, "the decision's u is defined (an ensemble planned)"),
        "plan.candidates": _feature("float32", (N, T, 2), ("candidate", "t", "xy"), f"the top {N} candidate plans: the chosen one first, then by score (padded with zeros)"),
        "plan.candidates_score": _feature("float32", (N,), None, "the aggregated objective of each kept candidate (0 where masked)"),
        "plan.candidates_mask": _feature("bool", (N,), None, "which rows of plan.candidates hold a candidate"),
        "demonstration": _feature("bool", (1,), None, "this decision is a labelled demonstration (x, label.plan)"),
        "label.plan": _feature("float32", (T, 2), ("t", "xy"), "the expert's or person's driven future from this decision, its ego frame [m] (the last driven position held past the episode's end)"),
        "label.valid": _feature("bool", (T,), None, "which positions of label.plan were driven"),
        "timestamp": _feature("float32", (1,), None, "frame_index / fps [s]: the time of the frame's observation"),
        "frame_index": _feature("int64", (1,), None, "control step within the episode"),
        "episode_index": _feature("int64", (1,), None, "episode of the dataset (0, 1, ...; ripdash/episode_index in meta/episodes names the recording's)"),
        "index": _feature("int64", (1,), None, "frame of the dataset (0, 1, ...)"),
        "task_index": _feature("int64", (1,), None, "row of meta/tasks.parquet"),
    })  # fmt: skip
    return f


def _arr(cells: Any, shape: tuple, dtype=np.float32) -> np.ndarray:
    """A column of nested-list cells (None: zeros) -> ``[n, *shape]``."""
    out = np.zeros((len(cells), *shape), dtype=dtype)
    for i, c in enumerate(cells):
        if c is not None:
            out[i] = np.asarray([np.asarray(v, dtype=np.float64) for v in c] if shape and len(shape) > 1 else c, dtype=np.float64)
    return out


def _held(values: list, decision: np.ndarray) -> list:
    """Each frame's value of the latest decision frame at or before it (within one episode)."""
    out, last = [], None
    for v, d in zip(values, decision):
        if d:
            last = v
        out.append(last)
    return out


def _top(cands: Any, score: Any, chosen: int, N: int, T: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    c = np.zeros((N, T, 2), np.float32)
    s = np.zeros(N, np.float32)
    m = np.zeros(N, bool)
    if cands is None:
        return c, s, m
    sc = [float(x) for x in score] if score is not None else [0.0] * len(cands)
    order = sorted(range(len(cands)), key=lambda i: (i != chosen, -sc[i]))[:N]
    for j, i in enumerate(order):
        c[j] = np.asarray([np.asarray(p, np.float64) for p in cands[i]], np.float32)
        s[j] = sc[i]
        m[j] = True
    return c, s, m


def _episode_frames(ep, meta: dict, layout: "dict | None", T: int, G: int, N: int) -> dict[str, np.ndarray]:
    """One recorded episode's rows (a DataFrame, in order) -> its feature columns."""
    n = len(ep)
    dec = ep.decision.to_numpy(dtype=bool)
    x, y, h, v = (ep[k].to_numpy(dtype=np.float64) for k in ("ego_x", "ego_y", "ego_heading", "ego_speed"))
    first = ep.decision_pose.iloc[0]
    start = np.asarray(first, np.float64) if first is not None else np.array([x[0], y[0], h[0]])
    obs_ego0 = ep.obs_ego.iloc[0]
    v0 = float(obs_ego0[0]) if obs_ego0 is not None else float(v[0])  # no observation stored: the first step's end
    state = np.empty((n, 4), np.float32)
    state[0] = [start[0], start[1], start[2], v0]
    state[1:] = np.stack([x[:-1], y[:-1], h[:-1], v[:-1]], axis=1)
    end = str(meta.get("end_reason") or "")
    out: dict[str, np.ndarray] = {"observation.state": state}
    if layout is not None:
        held_rows = _held(list(range(n)), dec)
        have = np.array([ep.obs_raster_bits.iloc[i] is not None for i in held_rows])
        if not have.all():
            raise RecordingError(f"episode {int(ep.episode_index.iloc[0])}: a decision without its observation (recorded with observations off?)")
        uniq = sorted(set(held_rows))
        r = rasters([ep.obs_raster_bits.iloc[i] for i in uniq], [ep.obs_elevation.iloc[i] for i in uniq], layout)
        at = {i: k for k, i in enumerate(uniq)}
        out["observation.raster"] = r[[at[i] for i in held_rows]]
        out["observation.ego"] = np.stack([np.asarray(ep.obs_ego.iloc[i], np.float32) for i in held_rows])
        out["observation.goals"] = _arr([ep.goals.iloc[i] for i in held_rows], (G, 2))
        out["observation.command"] = np.array([int(ep.obs_command.iloc[i]) for i in held_rows], np.int64)
    last = np.zeros(n, bool)
    last[-1] = True
    proposed = ep.proposed_action.tolist()
    plan = ep.plan.tolist()
    u = ep.u.to_numpy(dtype=np.float64)
    top = [_top(c, s, int(k), N, T) for c, s, k in zip(ep.candidates.tolist(), ep.score.tolist(), ep.chosen.tolist())]
    label_valid = ep.label_valid.tolist()
    out.update({
        "action": np.stack([np.asarray(a, np.float32) for a in ep.action]),
        "next.done": last,
        "next.success": last & (end == "success"),
        "decision": dec,
        "intervention": ep.intervention.to_numpy(dtype=bool),
        "complementary_info.is_intervention": ep.intervention.to_numpy(dtype=bool),
        "action_source": ep.action_source.astype(str).to_numpy(),
        "pre_intervention": ep.pre_intervention.to_numpy(dtype=bool),
        "waiting": ep.waiting.to_numpy(dtype=bool),
        "query": ep["query"].to_numpy(dtype=bool),
        "intervention_start": ep.intervention_start.to_numpy(dtype=bool),
        "intervention_end": ep.intervention_end.to_numpy(dtype=bool),
        "proposed_action": _arr(proposed, (2,)),
        "proposed_action_valid": np.array([p is not None for p in proposed]),
        "infraction": np.array([c is not None and len(c) > 0 for c in ep.infractions]),
        "model_version": ep.model_version.to_numpy(dtype=np.int64),
        "plan.valid": np.array([p is not None for p in plan]),
        "plan.chosen": _arr(plan, (T, 2)),
        "plan.u": np.where(np.isfinite(u), u, 0.0).astype(np.float32),
        "plan.u_valid": np.isfinite(u),
        "plan.candidates": np.stack([t[0] for t in top]).reshape(n, N, T, 2),
        "plan.candidates_score": np.stack([t[1] for t in top]).reshape(n, N),
        "plan.candidates_mask": np.stack([t[2] for t in top]).reshape(n, N),
        "demonstration": ep.demonstration.to_numpy(dtype=bool),
        "label.plan": _arr(ep.label_plan.tolist(), (T, 2)),
        "label.valid": np.array([np.zeros(T, bool) if lv is None else np.asarray(lv, bool) for lv in label_valid]).reshape(n, T),
        "timestamp": ep.timestamp.to_numpy(dtype=np.float32),
        "frame_index": ep.frame_index.to_numpy(dtype=np.int64),
    })  # fmt: skip
    return out


# -- stats -------------------------------------------------------------------------------


def feature_stats(values: np.ndarray, feature: dict) -> dict[str, np.ndarray]:
    """LeRobot's stats of one feature over frames ``values [n, *shape]``: min, max, mean,
    std, count ``[1]``, q01, q10, q50, q90, q99; per element (a scalar's stats have shape
    ``[1]``), per channel ``[C, 1, 1]`` for the raster. Booleans count as 0/1."""
    a = np.asarray(values, dtype=np.float64)
    n = len(a)
    if feature["names"] is not None and feature["names"][:1] == ["channel"]:  # an image-like [C, H, W]
        a = a.transpose(0, 2, 3, 1).reshape(-1, a.shape[1])
        shape = (-1, 1, 1)
    else:
        a = a.reshape(n, *([1] if a.ndim == 1 else a.shape[1:]))
        shape = a.shape[1:]
    stats = {"min": a.min(axis=0), "max": a.max(axis=0), "mean": a.mean(axis=0), "std": a.std(axis=0), "count": np.array([n])}
    for q, qv in zip(QUANTILES, np.quantile(a, QUANTILES, axis=0)):
        stats[f"q{int(round(q * 100)):02d}"] = qv
    return {k: (v if k == "count" else np.asarray(v).reshape(shape)) for k, v in stats.items()}


def _aggregate(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stats of the concatenated frames from stats of parts: exact for min, max, mean,
    std and count (the parallel variance); quantiles are the count-weighted mean of the
    parts' (as LeRobot's ``aggregate_stats``)."""
    counts = np.array([float(p["count"][0]) for p in parts])
    w = counts / counts.sum()
    mean = sum(wi * p["mean"] for wi, p in zip(w, parts))
    var = sum(wi * (p["std"] ** 2 + (p["mean"] - mean) ** 2) for wi, p in zip(w, parts))
    out = {"min": np.min([p["min"] for p in parts], axis=0), "max": np.max([p["max"] for p in parts], axis=0), "mean": mean, "std": np.sqrt(var), "count": np.array([int(counts.sum())])}
    for k in parts[0]:
        if k.startswith("q"):
            out[k] = sum(wi * p[k] for wi, p in zip(w, parts))
    return out


def _stats_json(stats: dict[str, dict[str, np.ndarray]]) -> dict:
    return {k: {s: np.asarray(v).tolist() for s, v in st.items()} for k, st in stats.items()}


# -- writing -----------------------------------------------------------------------------


def _arrow_column(values: np.ndarray, feature: dict):
    """Frames of one feature -> a pyarrow array as ``datasets`` stores it in parquet:
    scalars plain, vectors ``fixed_size_list``, arrays nested lists."""
    import pyarrow as pa

    d = feature["dtype"]
    shape = feature["shape"]
    if d == "string":
        return pa.array([str(v) for v in values], type=pa.string())
    base = {"float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_()}[d]
    a = np.asarray(values)
    if shape == [1]:
        return pa.array(a.reshape(-1), type=base)
    flat = pa.array(a.reshape(-1), type=base)
    if len(shape) == 1:
        return pa.FixedSizeListArray.from_arrays(flat, shape[0])
    arr = flat
    for size in reversed(shape):
        arr = pa.FixedSizeListArray.from_arrays(arr, size)
    # datasets' ArrayND stores nested variable lists: cast the fixed ones to that
    t = base
    for _ in shape:
        t = pa.list_(t)
    return arr.cast(t)


def _hf_features(features: dict[str, dict]) -> dict:
    """The ``huggingface`` schema metadata ``datasets`` writes, for these features (so that
    ``datasets`` reads the columns back as LeRobot declared them)."""
    out = {}
    for k, f in features.items():
        shape = f["shape"]
        if shape == [1]:
            out[k] = {"dtype": f["dtype"], "_type": "Value"}
        elif len(shape) == 1:
            out[k] = {"feature": {"dtype": f["dtype"], "_type": "Value"}, "length": shape[0], "_type": "List"}
        else:
            out[k] = {"shape": shape, "dtype": f["dtype"], "_type": f"Array{len(shape)}D"}
    return {"info": {"features": out}}


def _table(columns: dict[str, np.ndarray], features: dict[str, dict]):
    import pyarrow as pa

    arrays = {k: _arrow_column(columns[k], f) for k, f in features.items()}
    schema = pa.schema([pa.field(k, a.type) for k, a in arrays.items()], metadata={"huggingface": json.dumps(_hf_features(features))})
    return pa.table(list(arrays.values()), schema=schema)


def _next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    """LeRobot's ``update_chunk_file_indices``."""
    return (chunk + 1, 0) if file == chunks_size - 1 else (chunk, file + 1)


def export_lerobot(source: "str | Path", out: "str | Path", config: LeRobotExportConfig | None = None) -> dict[str, Any]:
    """Write the recording ``source`` as a LeRobotDataset v3.0 folder ``out`` (created; it
    must not exist or be empty). A damaged recording is a ``RecordingError`` (nothing is
    written). Episodes being recorded are exported as far as they are. Returns a summary:
    episodes, frames, tasks, files, bytes."""
    import pandas as pd
    import pyarrow.parquet as pq

    cfg = config or LeRobotExportConfig()
    source, out = Path(source), Path(out)
    info = recording_info(source)
    df = read_recording(source)  # checks the checksums first
    if not len(df):
        raise RecordingError(f"{source.name}: the recording has no steps to export")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise RecordingError(f"{out}: exists and is not an empty folder")
    fps = int(info.get("fps") or 10)
    layout = info.get("observation") if df.obs_raster_bits.notna().any() else None
    T = int(next(len(p) for p in df.plan if p is not None)) if df.plan.notna().any() else int(next((len(p) for p in df.label_plan if p is not None), 8))
    G = int(next((len(g) for g in df.goals if g is not None), 0))
    N = int(cfg.top_candidates)
    feats = export_features(T, G, N, layout)
    metas = {int(e["episode_index"]): e for e in info["episodes"]}
    tasks: dict[str, int] = {}
    episodes, frames_by_ep = [], []
    index = 0
    for new_i, (src_i, ep) in enumerate(df.groupby("episode_index", sort=True)):
        ep = ep.sort_values("frame_index", kind="mergesort")
        meta = metas.get(int(src_i), {})
        cols = _episode_frames(ep, meta, layout, T, G, N)
        task = str(ep.task.iloc[0])
        tasks.setdefault(task, len(tasks))
        n = len(ep)
        cols["episode_index"] = np.full(n, new_i, np.int64)
        cols["index"] = np.arange(index, index + n, dtype=np.int64)
        cols["task_index"] = np.full(n, tasks[task], np.int64)
        frames_by_ep.append(cols)
        episodes.append({"episode_index": new_i, "tasks": [task], "length": n, "dataset_from_index": index, "dataset_to_index": index + n,
                         "ripdash/episode_index": int(src_i), "ripdash/seed": int(ep.seed.iloc[0]), "ripdash/agent": str(meta.get("agent") or ""),
                         "ripdash/end_reason": str(meta.get("end_reason") or ""), "ripdash/aborted": bool(meta.get("aborted", not meta.get("finished", False)))})
        index += n
    tmp = Path(tempfile.mkdtemp(prefix=".export-", dir=out.parent if out.parent.exists() else None))
    try:
        # data files: whole episodes, a new file past data_files_size_in_mb, a new chunk past chunks_size files
        chunk = file = 0
        current: list[int] = []
        size = 0

        def flush() -> None:
            if not current:
                return
            cols = {k: np.concatenate([frames_by_ep[i][k] for i in current]) for k in feats}
            path = tmp / DATA_PATH.format(chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(_table(cols, feats), path)

        limit = cfg.data_files_size_in_mb * 1024 * 1024
        for i, cols in enumerate(frames_by_ep):
            nbytes = sum(np.asarray(v).nbytes for v in cols.values())
            if current and size + nbytes >= limit:
                flush()
                chunk, file = _next_file(chunk, file, cfg.chunks_size)
                current, size = [], 0
            current.append(i)
            size += nbytes
            episodes[i]["data/chunk_index"], episodes[i]["data/file_index"] = chunk, file
        flush()
        # stats: per episode (in meta/episodes) and over the dataset
        numeric = {k: f for k, f in feats.items() if f["dtype"] != "string"}
        ep_stats = [{k: feature_stats(cols[k], f) for k, f in numeric.items()} for cols in frames_by_ep]
        stats = {k: _aggregate([s[k] for s in ep_stats]) for k in numeric}
        rows = []
        for e, st in zip(episodes, ep_stats):
            row = {**e, "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
            for k, s in st.items():
                for name, v in s.items():
                    row[f"stats/{k}/{name}"] = np.asarray(v).reshape(-1).tolist()
            rows.append(row)
        ep_path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        ep_path.parent.mkdir(parents=True, exist_ok=True)
        pd.DataFrame(rows).to_parquet(ep_path, index=False)
        pd.DataFrame({"task_index": list(tasks.values())}, index=pd.Index(list(tasks), name=None)).to_parquet(tmp / TASKS_PATH)
        lerobot_features = {k: {"dtype": f["dtype"], "shape": f["shape"], "names": f["names"]} for k, f in feats.items()}
        lr_info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": ROBOT_TYPE,
            "total_episodes": len(episodes),
            "total_frames": index,
            "total_tasks": len(tasks),
            "chunks_size": cfg.chunks_size,
            "data_files_size_in_mb": cfg.data_files_size_in_mb,
            "video_files_size_in_mb": 200,
            "fps": fps,
            "splits": {"train": f"0:{len(episodes)}"},
            "data_path": DATA_PATH,
            "video_path": None,
            "features": lerobot_features,
        }
        (tmp / "meta" / "info.json").write_text(json.dumps(lr_info, indent=4))
        (tmp / "meta" / "stats.json").write_text(json.dumps(_stats_json(stats), indent=4))
        (tmp / "meta" / "ripdash.json").write_text(json.dumps({
            "source": {"recording": source.name, "format": str(info.get("format", FORMAT)), "session": info.get("session")},
            "exported_unix": round(time.time(), 3),
            "top_candidates": N,
            "observation": layout,
            "features": {k: f["doc"] for k, f in feats.items()},
            "kept_in_the_recording": "every candidate, loglik [K, N], traffic [M, 4], the events and infraction kinds, the diagnostics",
        }, indent=1))  # fmt: skip
        if out.exists():
            out.rmdir()
        out.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    nbytes = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return {"out": str(out), "episodes": len(episodes), "frames": index, "tasks": list(tasks), "observations": layout is not None, "bytes": nbytes,
            "data_files": sorted(str(p.relative_to(out)) for p in (out / "data").rglob("*.parquet"))}


# -- reading -----------------------------------------------------------------------------


def is_lerobot_dataset(path: "str | Path") -> bool:
    """``path`` holds a meta/info.json of LeRobot's v3.0 format."""
    p = Path(path) / "meta" / "info.json"
    try:
        return p.is_file() and json.loads(p.read_text(encoding="utf-8")).get("codebase_version") == CODEBASE_VERSION
    except (OSError, ValueError, AttributeError):
        return False


def column_array(table, name: str, shape: "list[int]") -> np.ndarray:
    """One feature of a frames table (pyarrow) -> ``[n, *shape]`` numpy, its nested lists flattened."""
    import pyarrow as pa
    import pyarrow.compute as pc

    col = table.column(name).combine_chunks()
    n = len(col)
    while pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
        col = pc.list_flatten(col)
    a = col.to_numpy(zero_copy_only=False)
    return a.reshape(n, *shape) if shape != [1] else a.reshape(n)


def read_lerobot(path: "str | Path") -> tuple[dict, Any, Any, dict[int, str]]:
    """A LeRobotDataset v3.0 folder -> (info, frames as a pyarrow Table in ``index`` order,
    episodes DataFrame, task_index -> task), read by the v3 rules: each episode's data file
    is ``data_path`` formatted with its ``data/chunk_index`` and ``data/file_index``."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    if not is_lerobot_dataset(path):
        raise RecordingError(f"{path}: not a LeRobotDataset {CODEBASE_VERSION} (no meta/info.json with that codebase_version)")
    info = json.loads((path / "meta" / "info.json").read_text(encoding="utf-8"))
    try:
        episodes = pd.concat([pd.read_parquet(p) for p in sorted((path / "meta" / "episodes").glob("*/*.parquet"))], ignore_index=True)
        tasks_df = pd.read_parquet(path / TASKS_PATH)
        files = sorted({(int(c), int(f)) for c, f in zip(episodes["data/chunk_index"], episodes["data/file_index"])})
        frames = pa.concat_tables([pq.read_table(path / info["data_path"].format(chunk_index=c, file_index=f)) for c, f in files])
    except (OSError, ValueError, KeyError, pa.ArrowException) as e:
        raise RecordingError(f"{path}: unreadable LeRobot dataset ({type(e).__name__}: {str(e)[:120]})") from None
    tasks = {int(i): str(t) for t, i in zip(tasks_df.index, tasks_df["task_index"])}
    return info, frames.take(np.argsort(column_array(frames, "index", [1]), kind="stable")), episodes, tasks
