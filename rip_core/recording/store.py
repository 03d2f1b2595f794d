"""Labelled recordings in ripdash's own format: one row per control step, one parquet file
per finished episode, every column of the step table (ragged arrays included), the
decision's observation bit-packed, a content checksum per finished episode.

Layout of a recording directory::

    <dir>/meta/info.json                    what the recording is: format, fps, columns, features
    <dir>/meta/episodes.jsonl               one line per finished episode: its summary, its
                                            file's sha256 and size
    <dir>/data/chunk-000/episode_000000.parquet        a finished episode
    <dir>/data/chunk-000/episode_000001.partial.jsonl  the episode being recorded
    <dir>/scene/episode_000000.viser        3D replay for viser's player (written by app)

This is not a LeRobot dataset (its arrays are ragged: every candidate, every vehicle);
``rip_core.recording.lerobot.export_lerobot`` writes one (LeRobotDataset v3.0).

Crash safety: while an episode runs, every step is appended to its ``.partial.jsonl`` as
ONE ``write`` of one JSON line followed by ``flush`` (the bytes are in the OS when
``append`` returns, so killing the process loses at most the step in flight). Labels,
known only T positions after their step, are appended as separate ``{"_label": frame,
...}`` lines, flags set later as ``{"_mark": [frames], ...}``. ``end_episode``
consolidates the stream into the parquet file (written to a temporary name and renamed),
appends the episode's line to ``meta/episodes.jsonl`` with the file's sha256, and only
then removes the stream. ``read_recording`` reads both forms, so a recording whose
consolidation never happened is still readable; a torn last line (the step in flight) is
skipped.

Integrity: a finished episode whose file no longer has the sha256 its line names
(bytes flipped, truncated, a damaged footer) makes the recording *damaged*:
``check_recording`` names why, ``read_recording`` refuses it with a ``RecordingError`` (the
dashboard lists it as ``damaged`` and refuses its replay with 400). Recordings of the
previous format (``ripdash-recording-v1``, no checksums) are still read: their episode
files are checked by structure only (a readable footer with the recorded number of
rows), their ``timestamp`` (then the time after the step) is re-derived as frame / fps,
``waiting`` from the driver, and they have no observations.

Columns: the one step schema of ``rip_core.loop.schema`` (``COLUMNS`` documents each,
``step_row(record)`` fills a row, ``append(row, observation)`` adds the decision's
observation), shared with the benchmark's step table. Array columns hold nested lists;
``null`` where a step has no such value (no decision at this control step, no label).
Observations: ``obs_raster_bits`` (the 0/1 channels, packed as the training shards pack
them: ``rip_core.learn.data.pack_masks``), ``obs_elevation`` (float32 bytes, null when
all zero), ``obs_ego``, ``obs_command``, and the row's ``goals``; ``row_observation``
gives the ``Observation`` back bit-exactly as ``World.observe()`` made it.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import re
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ..errors import RipError
from ..loop.schema import COLUMN, COLUMNS, array_list, arrow_type, features, step_schema

FORMAT = "ripdash-recording-v2"
#: the format before checksums, observations and start-of-step timestamps (still read)
FORMAT_V1 = "ripdash-recording-v1"
CHUNK = "chunk-000"
#: the recorder's binary columns: bytes in parquet, base64 text in the partial stream
BINARY_COLUMNS: tuple[str, ...] = tuple(c.name for c in COLUMN.values() if c.dtype == "binary")


class RecordingError(RipError):
    """A recording directory or name that cannot be used (one line: what is wrong)."""


_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


def safe_child(root: "str | Path", name: str) -> Path:
    """``root / name`` for a plain recording name; anything that could leave ``root``
    (``..``, slashes, absolute paths, odd characters) raises ``RecordingError``."""
    if not isinstance(name, str) or not _NAME.fullmatch(name) or ".." in name:
        raise RecordingError(f"bad recording name {name!r}: use letters, digits, '.', '_' and '-' only")
    root = Path(root).resolve()
    p = (root / name).resolve()
    if p.parent != root:
        raise RecordingError(f"recording name {name!r} leaves the recordings folder")
    return p


# -- observations ------------------------------------------------------------------------


def observation_columns(observation: Any) -> dict[str, Any]:
    """An ``Observation`` (raster ``[C, H, W]`` float32, ego ``[3]``, command) -> the
    recorder's observation cells: ``obs_raster_bits`` (``pack_masks``), ``obs_elevation``
    (float32 bytes; None when every value is +0.0), ``obs_ego``, ``obs_command``. The
    route goals are the row's own ``goals``."""
    from ..learn.data import pack_masks
    from ..world.observe import ELEVATION

    r = np.asarray(observation.raster, dtype=np.float32)
    elev = np.ascontiguousarray(r[ELEVATION], dtype="<f4")
    raw = elev.tobytes()
    return {
        "obs_raster_bits": pack_masks(r[None])[0].tobytes(),
        "obs_elevation": raw if any(raw) else None,
        "obs_ego": [float(v) for v in np.asarray(observation.ego, dtype=np.float32)],
        "obs_command": int(observation.command),
    }


def observation_layout(observation: Any) -> dict[str, int]:
    """meta/info.json's ``observation``: the raster's channels C and size H = W."""
    from ..world.observe import ELEVATION

    c, h, w = np.asarray(observation.raster).shape
    return {"channels": int(c), "height": int(h), "width": int(w), "elevation_channel": int(ELEVATION)}


def _cell_bytes(v: Any) -> bytes | None:
    if v is None:
        return None
    if isinstance(v, (bytes, bytearray, memoryview)):
        return bytes(v)
    if isinstance(v, np.ndarray):  # a pandas cell read back
        return v.tobytes()
    raise RecordingError(f"a binary cell of {type(v).__name__}")


def rasters(bits: Iterable[Any], elevation: Iterable[Any], layout: dict) -> np.ndarray:
    """The recorded raster cells of N decision rows -> ``[N, C, H, W]`` float32, bit-exact
    (``rip_core.learn.data.unpack_raster``); ``layout`` is meta/info.json's ``observation``."""
    from ..learn.data import unpack_raster

    c, h, w = int(layout["channels"]), int(layout["height"]), int(layout["width"])
    width = ((c - 1) * h * w + 7) // 8
    b, e = [], []
    for bi, ei in zip(bits, elevation):
        raw = _cell_bytes(bi)
        if raw is None or len(raw) != width:
            raise RecordingError(f"a raster of {0 if raw is None else len(raw)} bytes, the layout needs {width}")
        b.append(np.frombuffer(raw, dtype=np.uint8))
        er = _cell_bytes(ei)
        if er is not None and len(er) != 4 * h * w:
            raise RecordingError(f"an elevation of {len(er)} bytes, the layout needs {4 * h * w}")
        e.append(np.zeros((h, w), np.float32) if er is None else np.frombuffer(er, dtype="<f4").reshape(h, w))
    if not b:
        return np.zeros((0, c, h, w), np.float32)
    return unpack_raster(np.stack(b), np.stack(e).astype(np.float32), c)


def row_observation(row: Any, layout: dict):
    """One recorded decision row -> the ``Observation`` ``World.observe()`` made before its
    step (raster, ego, goals, command, t = the row's timestamp); None where the row holds
    none (between decisions, a recording without observations)."""
    from ..world.env import Observation

    if row["obs_raster_bits"] is None:
        return None
    raster = rasters([row["obs_raster_bits"]], [row["obs_elevation"]], layout)[0]
    goals = np.asarray([np.asarray(g, np.float32) for g in row["goals"]], np.float32) if row["goals"] is not None else np.zeros((0, 2), np.float32)
    return Observation(raster, np.asarray(row["obs_ego"], np.float32), goals, int(row["obs_command"]), float(row["timestamp"]))


# -- the writer ---------------------------------------------------------------------------


@dataclass
class _Open:
    index: int
    path: Path
    fh: Any
    frames: int = 0
    meta: dict = field(default_factory=dict)


class RecordingWriter:
    """Append-only writer for one recording directory (one dashboard session).

    ``begin_episode(**meta)`` -> episode index; ``append(row, observation)`` per step
    (``rip_core.loop.schema.step_row``; the observation of a decision step, None between);
    ``label(frame, plan)`` when a label is known; ``mark(frames, flag=True)`` for flags
    known later; ``end_episode(summary)`` consolidates and checksums.
    ``observations=False`` records none (the figures' baseline).
    """

    def __init__(self, root: "str | Path", info: dict | None = None, sim_hz: int = 10, max_candidates: int | None = None, observations: bool = True) -> None:
        self.root = Path(root)
        self.max_candidates = max_candidates  # candidates kept per step (trim_candidates); None: all
        self.observations = bool(observations)
        (self.root / "data" / CHUNK).mkdir(parents=True, exist_ok=True)
        (self.root / "meta").mkdir(parents=True, exist_ok=True)
        self.info = {
            "format": FORMAT,
            "fps": int(sim_hz),
            "chunks": [CHUNK],
            "data_path": "data/{chunk}/episode_{episode_index:06d}.parquet",
            "partial_path": "data/{chunk}/episode_{episode_index:06d}.partial.jsonl",
            "scene_path": "scene/episode_{episode_index:06d}.viser",
            "created": time.time(),
            "columns": COLUMNS,
            "features": features(),  # dtype, shape, names of every column (ragged axes: null)
            "total_episodes": 0,
            "total_frames": 0,
            "max_candidates": max_candidates,  # None: every candidate of a decision is stored
            "observation": None,  # the raster's layout, from the first observation stored
            "checksum": "sha256 of each finished episode file, in meta/episodes.jsonl",
            **(info or {}),
        }
        existing = list_episode_files(self.root)
        self._next_episode = (max(existing) + 1) if existing else 0
        self._next_index = _count_rows_meta(self.root)
        self._write_info()
        self.current: _Open | None = None

    def _write_info(self) -> None:
        _write_json(self.root / "meta" / "info.json", self.info)

    def episode_path(self, index: int, partial: bool = False) -> Path:
        ext = "partial.jsonl" if partial else "parquet"
        return self.root / "data" / CHUNK / f"episode_{index:06d}.{ext}"

    def scene_path(self, index: int) -> Path:
        return self.root / "scene" / f"episode_{index:06d}.viser"

    def begin_episode(self, **meta: Any) -> int:
        if self.current is not None:
            self.end_episode({"aborted": True})
        i = self._next_episode
        self._next_episode += 1
        path = self.episode_path(i, partial=True)
        fh = open(path, "a", encoding="utf-8")
        _lock_live(fh)  # "a writer is alive": recover_partials leaves this stream alone
        self.current = _Open(i, path, fh, meta={"start_wall_time": time.time(), **meta})
        return i

    def _write(self, obj: dict) -> None:
        line = json.dumps(obj, separators=(",", ":"), allow_nan=False) + "\n"
        self.current.fh.write(line)  # one write per line
        self.current.fh.flush()

    def append(self, row: dict[str, Any], observation: Any = None) -> int:
        """Append one step (and, on a decision step, the ``Observation`` it acted on);
        returns its frame index."""
        if self.current is None:
            raise RecordingError("append() before begin_episode()")
        c = self.current
        if self.max_candidates is not None:
            row = trim_candidates(row, self.max_candidates)
        row = {**row, "episode_index": c.index, "frame_index": c.frames, "index": self._next_index}
        if observation is not None and self.observations:
            if self.info["observation"] is None:
                self.info["observation"] = observation_layout(observation)
                self._write_info()
            cells = observation_columns(observation)
            row.update({k: base64.b64encode(v).decode("ascii") if k in BINARY_COLUMNS and v is not None else v for k, v in cells.items()})
        self._write(row)
        c.frames += 1
        self._next_index += 1
        return c.frames - 1

    def label(self, frame_index: int, label_plan: Any) -> None:
        """Attach a label plan ``[T, 2]`` to an earlier frame of the current episode: that
        frame becomes a ``demonstration``, its label known at the last appended frame (the
        step whose ``StepRecord.labels`` carried it: ``label_frame``). NaN rows (driven
        past the episode's end) are filled and masked by
        ``rip_core.loop.episode.fill_label`` (``label_valid``)."""
        from ..loop.episode import fill_label

        if self.current is None:
            raise RecordingError("label() before begin_episode()")
        y, valid = fill_label(label_plan)
        self._write({"_label": int(frame_index), "label_plan": array_list(y), "label_valid": [bool(v) for v in valid],
                     "label_frame": self.current.frames - 1, "demonstration": True})

    def mark(self, frame_indices: Iterable[int], **flags: bool) -> None:
        """Set boolean columns (e.g. ``pre_intervention=True``) on earlier frames of the
        current episode (known only later, like labels)."""
        if self.current is None:
            raise RecordingError("mark() before begin_episode()")
        frames = [int(frame) for frame in frame_indices]
        bad = [k for k in flags if k not in COLUMNS]
        if bad:
            raise RecordingError(f"mark(): unknown column(s) {bad}")
        if frames:
            self._write({"_mark": frames, **{k: bool(v) for k, v in flags.items()}})

    def end_episode(self, summary: dict | None = None) -> Path | None:
        """Consolidate the current episode into its parquet file, checksum it; returns its path."""
        c = self.current
        if c is None:
            return None
        self.current = None
        c.fh.close()
        out = None
        rows = _read_partial(c.path)
        meta = {"episode_index": c.index, "length": len(rows), **c.meta, "end_wall_time": time.time(), **_jsonable(summary or {})}
        if rows:
            out = self.episode_path(c.index)
            meta.update(_write_parquet(rows, out))
        _append_line(self.root / "meta" / "episodes.jsonl", meta)
        c.path.unlink(missing_ok=True)
        self.info["total_episodes"] += 1
        self.info["total_frames"] += len(rows)
        self._write_info()
        return out

    def close(self, summary: dict | None = None) -> None:
        self.end_episode(summary)


def trim_candidates(row: dict, n: int) -> dict:
    """A step row with at most ``n`` candidates: the chosen one and the best-scored others,
    in their original order (``candidates``, ``score``, ``loglik``'s columns and
    ``chosen`` kept consistent); ``n >= 1``, so the chosen plan is always kept."""
    if n < 1:
        raise RecordingError(f"candidates kept per step must be >= 1 (the chosen one), got {n}")
    cand = row.get("candidates")
    if cand is None or len(cand) <= n:
        return row
    score = row.get("score") or [0.0] * len(cand)
    chosen = row.get("chosen", -1)
    order = sorted(range(len(cand)), key=lambda i: (i != chosen, -float(score[i]) if i < len(score) else 0.0))
    keep = sorted(order[:n])
    out = dict(row)
    out["candidates"] = [cand[i] for i in keep]
    if row.get("score") is not None:
        out["score"] = [row["score"][i] for i in keep]
    if row.get("loglik") is not None:
        out["loglik"] = [[lk[i] for i in keep] for lk in row["loglik"]]
    out["chosen"] = keep.index(chosen) if chosen in keep else -1
    return out


def _jsonable(d: dict) -> dict:
    return json.loads(json.dumps(d, default=lambda o: o.item() if isinstance(o, np.generic) else str(o)))


def _write_json(path: Path, obj: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def _append_line(path: Path, obj: dict) -> None:
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(_jsonable(obj)) + "\n")
        f.flush()


def _iter_episode_meta(root: Path) -> Iterable[dict]:
    p = Path(root) / "meta" / "episodes.jsonl"
    if not p.exists():
        return
    for line in p.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            m = json.loads(line)
        except (ValueError, RecursionError):
            continue  # a torn last line
        if isinstance(m, dict):
            yield m


def _count_rows_meta(root: Path) -> int:
    return int(sum(int(m.get("length", 0) or 0) for m in _iter_episode_meta(root) if isinstance(m.get("length", 0), (int, float))))


def list_episode_files(root: "str | Path") -> dict[int, Path]:
    """episode index -> its file (the parquet if consolidated, else the partial stream)."""
    d = Path(root) / "data" / CHUNK
    out: dict[int, Path] = {}
    if not d.exists():
        return out
    for p in sorted(d.iterdir()):
        m = re.match(r"^episode_(\d{6})\.(parquet|partial\.jsonl)$", p.name)
        if not m:
            continue
        i = int(m.group(1))
        if m.group(2) == "parquet" or i not in out:
            out[i] = p
    return out


def _read_partial(path: Path) -> list[dict]:
    rows: list[dict] = []
    labels: dict[int, Any] = {}
    bad = 0
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        for line in f:
            if not line.endswith("\n"):
                break  # the step in flight when the writer died
            try:
                obj = json.loads(line)
                if not isinstance(obj, dict):
                    raise ValueError("not an object")
                if "_label" in obj:  # a label line: its columns go onto that frame
                    targets = [int(obj.pop("_label"))]
                elif "_mark" in obj:  # flags set later on earlier frames (pre_intervention)
                    targets = [int(frame) for frame in obj.pop("_mark")]
                else:
                    targets = None
                    for k in BINARY_COLUMNS:
                        if obj.get(k) is not None:
                            obj[k] = base64.b64decode(obj[k], validate=True)
            except (ValueError, TypeError, RecursionError):
                bad += 1  # one garbled line loses only itself
                continue
            if targets is None:
                rows.append(obj)
            else:
                for frame in targets:
                    labels.setdefault(frame, {}).update(obj)
    if bad:
        warnings.warn(f"{path}: skipped {bad} unreadable line(s); kept {len(rows)} rows", RuntimeWarning, stacklevel=2)
    for r in rows:
        if r.get("frame_index") in labels:
            r.update(labels[r["frame_index"]])
    return rows


def file_sha256(path: Path) -> str:
    """The sha256 of a file's bytes (hex)."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _write_parquet(rows: list[dict], out: Path) -> dict[str, Any]:
    """The rows as the episode's parquet file (written whole, then renamed) -> its
    ``sha256`` and ``bytes`` for the episode's line."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = step_schema()
    table = pa.table({f.name: pa.array([r.get(f.name, COLUMN[f.name].empty) for r in rows], type=f.type) for f in schema}, schema=schema)
    tmp = out.with_name(out.name + ".tmp")
    pq.write_table(table, tmp)
    digest = file_sha256(tmp)
    size = tmp.stat().st_size
    os.replace(tmp, out)
    return {"sha256": digest, "bytes": size}


# -- reading ------------------------------------------------------------------------------

#: step-table columns that recordings of earlier formats lack; the reader derives them
#: from the columns such a recording has, by the rules the loop applies (``waiting`` from
#: the driver; the observation columns empty: no observation was stored)
DERIVED_COLUMNS: tuple[str, ...] = ("events", "decision_pose", "label_frame", "waiting", "obs_raster_bits", "obs_elevation", "obs_ego", "obs_command")


def _derive(table, missing: "list[str]", fps: "int | None", start_pose: "Any | None"):
    """``table`` (one episode, rows in order) with the ``DERIVED_COLUMNS`` it lacks added:
    ``events`` by ``event_kinds``, ``decision_pose`` as ``Episode.pose_before`` (the row
    before; for the first row the episode's recorded ``start_pose``, else its own pose),
    ``label_frame`` the step at whose end the label was known (frame + the label horizon
    - 1, or the episode's last recorded step), ``waiting`` where the fallback drove, the
    observation columns empty."""
    import pyarrow as pa

    from ..loop.episode import EpisodeConfig
    from ..loop.types import event_kinds

    col = {n: table.column(n).to_pylist() for n in table.column_names}
    n = table.num_rows
    out: dict[str, list] = {}
    if "events" in missing:
        out["events"] = [event_kinds(bool(q), bool(s), bool(e), str(d)) for q, s, e, d in zip(col["query"], col["intervention_start"], col["intervention_end"], col["driver"])]
    if "decision_pose" in missing:
        pose = [[float(x), float(y), float(h)] for x, y, h in zip(col["ego_x"], col["ego_y"], col["ego_heading"])]
        first = [float(v) for v in start_pose] if start_pose is not None else (pose[0] if n else None)
        out["decision_pose"] = [(pose[i - 1] if i else first) if col["decision"][i] else None for i in range(n)]
    if "label_frame" in missing:
        horizon = int(round(EpisodeConfig().horizon_s * int(fps or 10)))
        last = max(col["frame_index"], default=-1)
        out["label_frame"] = [min(int(f) + horizon - 1, last) if y is not None else -1 for f, y in zip(col["frame_index"], col["label_plan"])]
    if "waiting" in missing:
        out["waiting"] = [str(d) == "fallback" for d in col["driver"]]
    for name in ("obs_raster_bits", "obs_elevation", "obs_ego", "obs_command"):
        if name in missing:
            out[name] = [COLUMN[name].empty] * n
    for name, values in out.items():
        table = table.append_column(pa.field(name, arrow_type(COLUMN[name])), pa.array(values, type=arrow_type(COLUMN[name])))
    return table


def _pose3(v: Any) -> "list[float] | None":
    """A recorded ``[x, y, heading]``, or None where it is not three finite numbers."""
    try:
        p = [float(x) for x in v]
    except (TypeError, ValueError):
        return None
    return p if len(p) == 3 and all(x == x and abs(x) != float("inf") for x in p) else None


def read_episode(path: "str | Path", *, fps: "int | None" = None, start_pose: "Any | None" = None, fmt: str = FORMAT):
    """One episode file (parquet or partial stream) -> ``pandas.DataFrame`` with ``COLUMNS``.

    A file of an earlier format lacks some ``DERIVED_COLUMNS``; they are derived (``fps``:
    the recording's control rate, ``start_pose``: the episode's ``[x, y, heading]`` before
    its first step, both from the recording's meta; ``read_recording`` passes them). A
    ``ripdash-recording-v1`` file's ``timestamp`` (the time after the step) becomes
    frame / fps. This reads the file as it is: ``read_recording`` checks checksums first."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    schema = step_schema()
    if path.suffix == ".parquet":
        try:
            table = pq.read_table(path)
        except (OSError, pa.ArrowException) as e:
            raise RecordingError(f"{path}: damaged episode file ({str(e)[:120]})") from None
        missing = [n for n in schema.names if n not in table.column_names]
        absent = [n for n in missing if n not in DERIVED_COLUMNS]
        if absent:
            raise RecordingError(f"{path}: not a ripdash episode (missing columns {', '.join(absent[:5])}{' ...' if len(absent) > 5 else ''})")
        try:
            table = table.select([n for n in schema.names if n not in missing]).cast(pa.schema([schema.field(n) for n in schema.names if n not in missing]))
        except (pa.ArrowException, ValueError) as e:
            raise RecordingError(f"{path}: columns of the wrong type ({str(e)[:120]})") from None
    else:
        try:
            rows = _read_partial(path)
        except OSError as e:
            raise RecordingError(f"{path}: unreadable ({e.strerror or e})") from None
        if not rows:
            return schema.empty_table().to_pandas()
        missing = [n for n in DERIVED_COLUMNS if n not in rows[0]]
        try:
            table = pa.table({f.name: pa.array([r.get(f.name, COLUMN[f.name].empty) for r in rows], type=f.type) for f in schema if f.name not in missing})
        except (pa.ArrowException, ValueError, TypeError) as e:
            raise RecordingError(f"{path}: rows that do not fit the step table ({str(e)[:120]})") from None
    if missing:
        table = _derive(table, missing, fps, start_pose)
    if fmt == FORMAT_V1:
        frames = np.asarray(table.column("frame_index").to_pylist(), dtype=np.float64)
        ts = pa.array((frames / int(fps or 10)).astype(np.float32), type=pa.float32())
        table = table.set_column(table.schema.get_field_index("timestamp"), pa.field("timestamp", pa.float32()), ts)
    return table.select(schema.names).to_pandas()


def read_recording(root: "str | Path", verify: bool = True):
    """All episodes of a recording directory -> one ``pandas.DataFrame`` (rows in order).
    ``verify``: a damaged recording (``check_recording``) is a ``RecordingError`` naming
    why, before anything is read."""
    import pandas as pd

    root = Path(root)
    if not (root / "meta" / "info.json").exists():
        raise RecordingError(f"{root}: not a recording (no meta/info.json)")
    if verify:
        why = check_recording(root)
        if why:
            raise RecordingError(f"{root.name}: damaged recording: {why}")
    fps, start, fmt = None, {}, FORMAT
    try:  # what an earlier format's derived columns need (a damaged meta: defaults)
        info = recording_info(root)
        fps = info.get("fps") if isinstance(info.get("fps"), int) else None
        fmt = str(info.get("format", FORMAT_V1))
        start = {e["episode_index"]: _pose3(e.get("start_pose")) for e in info["episodes"]}
    except RecordingError:
        pass
    files = list_episode_files(root)
    frames = [read_episode(files[i], fps=fps, start_pose=start.get(i), fmt=fmt) for i in sorted(files)]
    if not frames:
        return step_schema().empty_table().to_pandas()
    return pd.concat(frames, ignore_index=True)


def recording_info(root: "str | Path") -> dict:
    """``meta/info.json`` plus the episode list (finished and in progress)."""
    root = Path(root)
    p = root / "meta" / "info.json"
    if not p.exists():
        raise RecordingError(f"{root}: not a recording (no meta/info.json)")
    try:
        info = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError) as e:
        raise RecordingError(f"{root.name}: damaged meta/info.json ({str(e)[:80]})") from None
    if not isinstance(info, dict):
        raise RecordingError(f"{root.name}: damaged meta/info.json (not a JSON object)")
    finished = {m["episode_index"]: m for m in _iter_episode_meta(root) if isinstance(m.get("episode_index"), int)}
    eps = []
    for i, f in sorted(list_episode_files(root).items()):
        eps.append({"episode_index": i, "file": str(f.relative_to(root)), "finished": f.suffix == ".parquet", **finished.get(i, {})})
    info["episodes"] = eps
    scenes = sorted((root / "scene").glob("*.viser")) if (root / "scene").exists() else []
    info["scenes"] = [str(s.relative_to(root)) for s in scenes]
    return info


# -- integrity ----------------------------------------------------------------------------

#: (path) -> (the file's stat key, its sha256): a file is hashed again only once it changed
#: (any write changes its ctime, which no user tool can set back)
_HASHED: dict[str, tuple[tuple, str]] = {}


def _stat_key(path: Path) -> tuple:
    st = path.stat()
    return (st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


def _sha256_cached(path: Path) -> str:
    key = _stat_key(path)
    hit = _HASHED.get(str(path))
    if hit is not None and hit[0] == key:
        return hit[1]
    digest = file_sha256(path)
    _HASHED[str(path)] = (key, digest)
    return digest


def _structure_problem(path: Path, length: Any) -> str | None:
    """A first-format episode file (no checksum): a readable footer with its recorded rows."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        rows = pq.read_metadata(path).num_rows
    except (OSError, pa.ArrowException) as e:
        return f"episode file {path.name} is unreadable ({str(e)[:80]})"
    if isinstance(length, int) and rows != length:
        return f"episode file {path.name} holds {rows} rows, its episode {length}"
    return None


def check_recording(root: "str | Path") -> str | None:
    """Why the recording at ``root`` is damaged (one line), or None when it is whole: a
    finished episode file whose sha256 differs from its episode line's (or, in the first
    format, whose footer is unreadable or row count differs), a finished file without its
    line, an unreadable meta/info.json. An episode being written (its stream) is not
    checked: the stream loses at most a torn line."""
    root = Path(root)
    try:
        info = recording_info(root)
    except RecordingError as e:
        return str(e).split(": ", 1)[-1]
    fmt = info.get("format")
    if fmt not in (FORMAT, FORMAT_V1):
        what = "a LeRobot dataset (an export), not a ripdash recording" if "codebase_version" in info else f"format {fmt!r}"
        return f"{what}; this ripdash reads {FORMAT} and {FORMAT_V1}"
    d = root / "data" / CHUNK
    for e in info["episodes"]:
        if not e["finished"]:
            continue
        path = root / e["file"]
        if fmt == FORMAT_V1:
            why = _structure_problem(path, e.get("length"))
            if why:
                return why
            continue
        want = e.get("sha256")
        if not isinstance(want, str):
            if (d / f"episode_{e['episode_index']:06d}.partial.jsonl").exists():
                continue  # consolidating this moment: its line follows the file
            return f"episode file {path.name} has no checksum in meta/episodes.jsonl"
        try:
            got = _sha256_cached(path)
        except OSError as err:
            return f"episode file {path.name} is unreadable ({err.strerror or err})"
        if got != want:
            return f"episode file {path.name} does not match its checksum (sha256 {got[:12]}, recorded {want[:12]}): altered or truncated"
    return None


def recording_summary(root: "str | Path") -> dict[str, Any]:
    """What a list of recordings shows of one: its name, format, tasks, agent, episodes,
    frames (finished episodes by their length, one being recorded by its rows so far),
    the recording session and scene files, and ``damaged`` (``check_recording``: the
    reason, or None when whole)."""
    root = Path(root)
    out: dict[str, Any] = {"name": root.name, "damaged": check_recording(root)}
    try:
        inf = recording_info(root)
    except RecordingError as e:
        return {**out, "damaged": out["damaged"] or str(e)}
    eps = inf["episodes"]
    frames = sum(int(e.get("length", 0) or 0) if e["finished"] else partial_frames(root / e["file"]) for e in eps if isinstance(e.get("length", 0), (int, float)))
    sess = inf.get("session") if isinstance(inf.get("session"), dict) else {}
    tasks = list(dict.fromkeys(str(e["task"]) for e in eps if e.get("task") is not None))
    agents = list(dict.fromkeys(str(e["agent"]) for e in eps if e.get("agent") is not None))
    return {**out, "format": str(inf.get("format", FORMAT_V1)), "episodes": len(eps), "frames": int(frames), "tasks": tasks or ([str(sess["task"])] if sess.get("task") else []),
            "agent": agents[0] if agents else (str(sess["agent"]) if sess.get("agent") else None), "session": inf.get("session"), "scenes": inf["scenes"],
            "observations": inf.get("observation") is not None}


# -- partial episodes a crash left ---------------------------------------------------------


def _lock_live(fh) -> bool:
    """Hold an exclusive ``flock`` on an open partial stream while its writer lives (the
    OS drops it when the process dies, ``kill -9`` included). False: already held."""
    try:
        import fcntl
    except ImportError:  # no flock (Windows): recovery then runs at server start only
        return True
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except OSError:
        return False


def partial_frames(path: "str | Path") -> int:
    """Steps in a partial stream (complete lines that are rows, not label/mark lines)."""
    n = 0
    try:
        with open(path, "rb") as f:
            for line in f:
                if line.endswith(b"\n") and not line.startswith(b'{"_'):
                    n += 1
    except OSError:
        return 0
    return n


def consolidate_partial(root: "str | Path", path: "str | Path") -> int | None:
    """Turn the partial stream ``path`` of recording ``root`` into a normal episode (its
    parquet, an ``episodes.jsonl`` line marked ``recovered`` with the file's checksum, the
    totals in info.json), as ``end_episode`` would have. Returns its frame count, or None
    if a live writer holds it (or it is not a partial episode of ``root``)."""
    root, path = Path(root), Path(path)
    m = re.match(r"^episode_(\d{6})\.partial\.jsonl$", path.name)
    if not m:
        return None
    i = int(m.group(1))
    try:
        fh = open(path, "a", encoding="utf-8")
    except OSError:
        return None
    try:
        if not _lock_live(fh):
            return None  # a writer is alive (this process or another)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a garbled line loses only itself
            rows = _read_partial(path)
        out = root / "data" / CHUNK / f"episode_{i:06d}.parquet"
        sums: dict[str, Any] = {}
        if rows and not out.exists():
            sums = _write_parquet(rows, out)
        elif rows:
            sums = {"sha256": file_sha256(out), "bytes": out.stat().st_size}  # its writer died after the rename
        finished = {e.get("episode_index") for e in _iter_episode_meta(root)}
        if rows and i not in finished:
            first = rows[0]
            meta = {"episode_index": i, "length": len(rows), "task": first.get("task"), "seed": first.get("seed"), "aborted": True,
                    "recovered": "consolidated after its writer stopped without ending the episode (a crash)", "end_wall_time": time.time(), **sums}
            _append_line(root / "meta" / "episodes.jsonl", meta)
            try:
                info = json.loads((root / "meta" / "info.json").read_text(encoding="utf-8"))
                if isinstance(info, dict):
                    info["total_episodes"] = int(info.get("total_episodes", 0) or 0) + 1
                    info["total_frames"] = int(info.get("total_frames", 0) or 0) + len(rows)
                    _write_json(root / "meta" / "info.json", info)
            except (OSError, ValueError, TypeError):
                pass  # a damaged info.json stays damaged (the list says so); the episode is saved
        path.unlink(missing_ok=True)
        return len(rows)
    finally:
        fh.close()


def recover_partials(recordings: "str | Path") -> list[tuple[str, int]]:
    """Every partial episode under the recordings folder that no live writer holds ->
    a normal episode (``consolidate_partial``). Returns (recording name, frames) each."""
    done: list[tuple[str, int]] = []
    recordings = Path(recordings)
    if not recordings.is_dir():
        return done
    for d in sorted(recordings.iterdir()):
        try:
            if d.is_symlink() or not (d / "meta" / "info.json").is_file():
                continue
            parts = sorted((d / "data" / CHUNK).glob("episode_*.partial.jsonl"))
        except OSError:
            continue
        for p in parts:
            try:
                n = consolidate_partial(d, p)
            except Exception as e:  # one bad stream (rows that fit no table, a full disk) never stops the rest
                warnings.warn(f"{p}: not consolidated ({str(e)[:120]})", RuntimeWarning, stacklevel=2)
                continue
            if n is not None:
                done.append((d.name, n))
    return done
