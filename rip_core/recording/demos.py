"""Demonstrations from what was recorded: the labelled decisions of a recording (or of a
folder of recordings, or of a LeRobot export of one) as the ``Demonstrations`` that
``rip_core.learn.data``'s loaders return, so that training (``rip train --data``) and
AdaRIP's fine-tune (``rip adapt --from-recordings``) take a person's dashboard drives.

A demonstration is a decision row with a label (``demonstration``): x = its observation
(raster, ego, goals, command: stored with the recording, bit-exact), y = the driven
future (``label_plan``; at an episode's end the last driven position held, as AdaRIP's
buffer takes it). ``label_rule="expert"`` keeps, as AdaRIP's default rule does, only those
whose whole horizon an expert or person drove (``action_source`` person or autopilot).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..names import LABEL_RULES
from .lerobot import column_array, is_lerobot_dataset, read_lerobot
from .store import RecordingError, read_recording, recording_info, rasters

EXPERT_SOURCES = ("person", "autopilot")


def _label_array(cells: Any, T: int) -> np.ndarray:
    return np.asarray([[np.asarray(p, np.float64) for p in c] for c in cells], np.float32).reshape(-1, T, 2)


def _expert_horizon(sources: np.ndarray, keep: np.ndarray, horizon: int) -> np.ndarray:
    """Of the decision rows ``keep`` (positions in one episode), those whose next ``horizon``
    rows (or the rest of the episode) an expert or person drove."""
    expert = np.isin(sources, EXPERT_SOURCES)
    return np.array([expert[k : k + horizon].all() for k in keep], bool)


def _from_recording(root: Path, label_rule: str, episode_offset: int):
    from ..learn.data import Demonstrations
    from ..loop.episode import EpisodeConfig

    info = recording_info(root)
    df = read_recording(root)
    layout = info.get("observation")
    horizon = int(round(EpisodeConfig().horizon_s * int(info.get("fps") or 10)))
    parts = []
    for e, ep in df.groupby("episode_index", sort=True):
        ep = ep.sort_values("frame_index", kind="mergesort").reset_index(drop=True)
        keep = np.flatnonzero(ep.demonstration.to_numpy(dtype=bool))
        if label_rule == "expert" and len(keep):
            keep = keep[_expert_horizon(ep.action_source.astype(str).to_numpy(), keep, horizon)]
        if not len(keep):
            continue
        rows = ep.iloc[keep]
        if layout is None or rows.obs_raster_bits.isna().any():
            raise RecordingError(f"{root.name}: its demonstrations have no stored observation (a recording of the first format, or recorded without observations): nothing to train on")
        T = len(rows.label_plan.iloc[0])
        parts.append(Demonstrations(
            raster=rasters(rows.obs_raster_bits, rows.obs_elevation, layout),
            ego=np.stack([np.asarray(v, np.float32) for v in rows.obs_ego]),
            goals=np.stack([np.asarray([np.asarray(g, np.float32) for g in v], np.float32) for v in rows.goals]),
            command=rows.obs_command.to_numpy(dtype=np.int64),
            y=_label_array(rows.label_plan, T),
            episode=np.full(len(rows), episode_offset + int(e), np.int64),
            task=rows.task.astype(str).to_numpy(),
            seed=rows.seed.to_numpy(dtype=np.int64),
            step=rows.frame_index.to_numpy(dtype=np.int64),
            t=rows.timestamp.to_numpy(dtype=np.float32),
        ))  # fmt: skip
    return parts


def _from_lerobot(path: Path, label_rule: str):
    from ..learn.data import Demonstrations
    from ..loop.episode import EpisodeConfig

    info, frames, episodes, tasks = read_lerobot(path)
    feats = info["features"]
    if "observation.raster" not in feats:
        raise RecordingError(f"{path}: the export holds no observations (its recording stored none): nothing to train on")
    horizon = int(round(EpisodeConfig().horizon_s * int(info.get("fps") or 10)))
    seeds = dict(zip(episodes.episode_index.astype(int), episodes["ripdash/seed"].astype(int))) if "ripdash/seed" in episodes else {}
    col = {k: column_array(frames, k, feats[k]["shape"]) for k in ("episode_index", "frame_index", "demonstration", "action_source", "task_index", "timestamp")}
    keep_all = []
    for e in np.unique(col["episode_index"]):
        pos = np.flatnonzero(col["episode_index"] == e)  # in index order: frame order
        keep = np.flatnonzero(col["demonstration"][pos].astype(bool))
        if label_rule == "expert" and len(keep):
            keep = keep[_expert_horizon(col["action_source"][pos].astype(str), keep, horizon)]
        keep_all.append(pos[keep])
    rows = np.concatenate(keep_all) if keep_all else np.zeros(0, int)
    if not len(rows):
        return []
    sel = frames.take(rows)

    def cells(name: str) -> np.ndarray:
        return column_array(sel, name, feats[name]["shape"])

    ep = col["episode_index"][rows].astype(np.int64)
    return [Demonstrations(
        raster=cells("observation.raster").astype(np.float32),
        ego=cells("observation.ego").astype(np.float32),
        goals=cells("observation.goals").astype(np.float32),
        command=cells("observation.command").astype(np.int64),
        y=cells("label.plan").astype(np.float32),
        episode=ep,
        task=np.array([tasks[int(i)] for i in col["task_index"][rows]]),
        seed=np.array([seeds.get(int(e), 0) for e in ep], np.int64),
        step=col["frame_index"][rows].astype(np.int64),
        t=col["timestamp"][rows].astype(np.float32),
    )]  # fmt: skip


def is_recording(path: "str | Path") -> bool:
    """``path`` is a ripdash recording (its meta/info.json names a ripdash format)."""
    p = Path(path)
    return (p / "meta" / "info.json").is_file() and not is_lerobot_dataset(p)


def recorded_demonstrations(source: "str | Path", label_rule: str = "expert"):
    """The demonstrations in ``source`` -> ``rip_core.learn.data.Demonstrations``.

    ``source``: a recording directory, a folder of recording directories (all of them, in
    name order; a damaged one is an error naming it), or a LeRobotDataset v3.0 export
    (``export_lerobot``). ``label_rule``: "expert" (only decisions whose whole horizon an
    expert or person drove) or "driven" (every labelled decision). No demonstration at all
    is a ``RecordingError``."""
    from ..learn.data import Demonstrations

    if label_rule not in LABEL_RULES:
        raise RecordingError(f"label_rule must be one of {', '.join(LABEL_RULES)}; got {label_rule!r}")
    src = Path(source)
    if is_lerobot_dataset(src):
        parts = _from_lerobot(src, label_rule)
    elif is_recording(src):
        parts = _from_recording(src, label_rule, 0)
    elif src.is_dir():
        roots = sorted(d for d in src.iterdir() if d.is_dir() and not d.is_symlink() and is_recording(d))
        if not roots:
            raise RecordingError(f"{src}: neither a recording, a folder of recordings, nor a LeRobot export")
        parts = []
        for i, d in enumerate(roots):
            parts += _from_recording(d, label_rule, 1_000_000 * i)  # episodes of one recording stay apart
    else:
        raise RecordingError(f"{src}: no such recording, folder of recordings or LeRobot export")
    if not parts:
        raise RecordingError(f"{src}: no demonstrations (label rule {label_rule!r}): take over and drive in the dashboard, at least 4 s, to make one")
    return Demonstrations(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in ("raster", "ego", "goals", "command", "y", "episode", "task", "seed", "step", "t")})


def split_demonstrations(demos, val_fraction: float = 0.1):
    """Whole episodes to validation by ``rip_core.learn.data.split_episodes`` (on the
    episode numbers) -> ``(train, val)``; val is None with a single episode."""
    from ..learn.data import split_episodes

    eps = np.unique(demos.episode)
    if len(eps) < 2 or val_fraction <= 0:
        return demos, None
    to = dict(zip(eps.tolist(), split_episodes([int(e) for e in eps], val_fraction)))
    val = np.array([to[int(e)] == "val" for e in demos.episode])
    return demos.subset(~val), demos.subset(val)


def training_data(path: "str | Path"):
    """What ``rip train --data`` takes: a recording, a folder of recordings or a LeRobot
    export -> its demonstrations as ``(train, val)`` (``split_demonstrations``); anything
    else (a ``rip collect`` folder, a missing path) is returned as it is, for the
    demonstrations loader to take or refuse."""
    p = Path(path)
    try:
        if not p.is_dir() or (p / "meta.json").is_file():
            return path
        if is_lerobot_dataset(p) or is_recording(p) or any(d.is_dir() and is_recording(d) for d in p.iterdir()):
            return split_demonstrations(recorded_demonstrations(p))
    except OSError:
        return path
    return path
