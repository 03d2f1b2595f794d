"""Labelled recordings: one row per control step, one parquet file per episode.

It imports the loop's step table (``rip_core.loop.schema``) and the rooms below; the
dashboard (``app``) writes and replays recordings through it.

Layout of a recording directory (LeRobot-like)::

    <dir>/meta/info.json                    what the recording is: format, fps, columns
    <dir>/meta/episodes.jsonl               one line per finished episode (summary)
    <dir>/data/chunk-000/episode_000000.parquet        a finished episode
    <dir>/data/chunk-000/episode_000001.partial.jsonl  the episode being recorded
    <dir>/scene/episode_000000.viser        3D replay for viser's player (written by app)

Crash safety: while an episode runs, every step is appended to its
``.partial.jsonl`` as ONE ``write`` of one JSON line followed by ``flush`` (the
bytes are in the OS when ``append`` returns, so killing the process loses at
most the step in flight). Labels, known only T positions after their step,
are appended as separate ``{"_label": frame, ...}`` lines. ``end_episode``
consolidates the stream into the parquet file (written to a temporary name and
renamed) and only then removes the stream. ``read_recording`` reads both
forms, so a recording whose consolidation never happened is still readable;
a torn last line (the step in flight) is skipped.

Columns: the one step schema of ``rip_core.loop.schema`` (``COLUMNS`` documents
each, ``step_row(record)`` fills a row), shared with the benchmark's step table.
Array columns hold nested lists; ``null`` where a step has no such value (no
decision at this control step, no label).
"""

from __future__ import annotations

import json
import os
import re
import warnings
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable


from .errors import RipError
from .loop.schema import COLUMNS, array_list, features, step_schema

FORMAT = "ripdash-recording-v1"
CHUNK = "chunk-000"

class RecordingError(RipError):
    """A recording directory or name that cannot be used."""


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


@dataclass
class _Open:
    index: int
    path: Path
    fh: Any
    frames: int = 0
    meta: dict = field(default_factory=dict)


class RecordingWriter:
    """Append-only writer for one recording directory (one dashboard session).

    ``begin_episode(task, seed)`` -> episode index; ``append(row)`` per step (``rip_core.loop.schema.step_row``);
    ``label(frame, plan)`` when a label is known; ``end_episode(summary)`` consolidates.
    """

    def __init__(self, root: "str | Path", info: dict | None = None, sim_hz: int = 10, max_candidates: int | None = None) -> None:
        self.root = Path(root)
        self.max_candidates = max_candidates  # candidates kept per step (trim_candidates); None: all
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
            "features": features(),  # LeRobot v3 style: dtype, shape, names of every column
            "total_episodes": 0,
            "total_frames": 0,
            "max_candidates": max_candidates,  # None: every candidate of a decision is stored
            **(info or {}),
        }
        existing = list_episode_files(self.root)
        self._next_episode = (max(existing) + 1) if existing else 0
        self._next_index = _count_rows_meta(self.root)
        self._write_info()
        self.current: _Open | None = None

    def _write_info(self) -> None:
        tmp = self.root / "meta" / "info.json.tmp"
        tmp.write_text(json.dumps(self.info, indent=1))
        os.replace(tmp, self.root / "meta" / "info.json")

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

    def append(self, row: dict[str, Any]) -> int:
        """Append one step; returns its frame index."""
        if self.current is None:
            raise RecordingError("append() before begin_episode()")
        c = self.current
        if self.max_candidates is not None:
            row = trim_candidates(row, self.max_candidates)
        row = {**row, "episode_index": c.index, "frame_index": c.frames, "index": self._next_index}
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
        from .loop.episode import fill_label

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
        """Consolidate the current episode into its parquet file; returns its path."""
        c = self.current
        if c is None:
            return None
        self.current = None
        c.fh.close()
        out = None
        rows = _read_partial(c.path)
        if rows:
            out = self.episode_path(c.index)
            _write_parquet(rows, out)
        meta = {"episode_index": c.index, "length": len(rows), **c.meta, "end_wall_time": time.time(), **_jsonable(summary or {})}
        with open(self.root / "meta" / "episodes.jsonl", "a", encoding="utf-8") as f:
            f.write(json.dumps(meta) + "\n")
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
    return json.loads(json.dumps(d, default=lambda o: o.item() if hasattr(o, "item") else str(o)))


def _iter_episode_meta(root: Path) -> Iterable[dict]:
    p = Path(root) / "meta" / "episodes.jsonl"
    if not p.exists():
        return
    for line in p.read_text(encoding="utf-8").splitlines():
        try:
            yield json.loads(line)
        except (ValueError, RecursionError):
            continue  # a torn last line


def _count_rows_meta(root: Path) -> int:
    return int(sum(int(m.get("length", 0) or 0) for m in _iter_episode_meta(root) if isinstance(m, dict) and isinstance(m.get("length", 0), (int, float))))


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


def _write_parquet(rows: list[dict], out: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = step_schema()
    cols = {name: [r.get(name) for r in rows] for name in schema.names}
    table = pa.table({f.name: pa.array(cols[f.name], type=f.type) for f in schema}, schema=schema)
    tmp = out.with_name(out.name + ".tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, out)


#: step-table columns that recordings of the first format lack; the reader derives them
#: from the columns such a recording has, by the rules the loop applies
DERIVED_COLUMNS: tuple[str, ...] = ("events", "decision_pose", "label_frame")


def _derive(table, missing: "list[str]", fps: "int | None", start_pose: "Any | None"):
    """``table`` (one episode, rows in order) with the ``DERIVED_COLUMNS`` it lacks added:
    ``events`` by ``event_kinds``, ``decision_pose`` as ``Episode.pose_before`` (the row
    before; for the first row the episode's recorded ``start_pose``, else its own pose),
    ``label_frame`` the step at whose end the label was known (frame + the label horizon
    - 1, or the episode's last recorded step)."""
    import pyarrow as pa

    from .loop.episode import EpisodeConfig
    from .loop.schema import COLUMN, arrow_type
    from .loop.types import event_kinds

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


def read_episode(path: "str | Path", *, fps: "int | None" = None, start_pose: "Any | None" = None):
    """One episode file (parquet or partial stream) -> ``pandas.DataFrame`` with ``COLUMNS``.

    A file of the first format lacks the ``DERIVED_COLUMNS``; they are derived (``fps``:
    the recording's control rate, ``start_pose``: the episode's ``[x, y, heading]`` before
    its first step, both from the recording's meta; ``read_recording`` passes them)."""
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
            table = pa.table({f.name: pa.array([r.get(f.name) for r in rows], type=f.type) for f in schema if f.name not in missing})
        except (pa.ArrowException, ValueError, TypeError) as e:
            raise RecordingError(f"{path}: rows that do not fit the step table ({str(e)[:120]})") from None
    if missing:
        table = _derive(table, missing, fps, start_pose)
    return table.select(schema.names).to_pandas()


def read_recording(root: "str | Path"):
    """All episodes of a recording directory -> one ``pandas.DataFrame`` (rows in order)."""
    import pandas as pd

    root = Path(root)
    if not (root / "meta" / "info.json").exists():
        raise RecordingError(f"{root}: not a recording (no meta/info.json)")
    fps, start = None, {}
    try:  # what a first-format episode's derived columns need (a damaged meta: defaults)
        info = recording_info(root)
        fps = info.get("fps") if isinstance(info.get("fps"), int) else None
        start = {e["episode_index"]: _pose3(e.get("start_pose")) for e in info["episodes"]}
    except RecordingError:
        pass
    files = list_episode_files(root)
    frames = [read_episode(files[i], fps=fps, start_pose=start.get(i)) for i in sorted(files)]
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
    finished = {m["episode_index"]: m for m in _iter_episode_meta(root) if isinstance(m, dict) and isinstance(m.get("episode_index"), int)}
    eps = []
    for i, f in sorted(list_episode_files(root).items()):
        eps.append({"episode_index": i, "file": str(f.relative_to(root)), "finished": f.suffix == ".parquet", **finished.get(i, {})})
    info["episodes"] = eps
    scenes = sorted((root / "scene").glob("*.viser")) if (root / "scene").exists() else []
    info["scenes"] = [str(s.relative_to(root)) for s in scenes]
    return info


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
    parquet, an ``episodes.jsonl`` line marked ``recovered``, the totals in info.json),
    as ``end_episode`` would have. Returns its frame count, or None if a live writer
    holds it (or it is not a partial episode of ``root``)."""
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
        if rows and not out.exists():
            _write_parquet(rows, out)
        finished = {e.get("episode_index") for e in _iter_episode_meta(root) if isinstance(e, dict)}
        if rows and i not in finished:
            first = rows[0]
            meta = {"episode_index": i, "length": len(rows), "task": first.get("task"), "seed": first.get("seed"), "aborted": True,
                    "recovered": "consolidated after its writer stopped without ending the episode (a crash)", "end_wall_time": time.time()}
            with open(root / "meta" / "episodes.jsonl", "a", encoding="utf-8") as f:
                f.write(json.dumps(_jsonable(meta)) + "\n")
            try:
                info = json.loads((root / "meta" / "info.json").read_text(encoding="utf-8"))
                if isinstance(info, dict):
                    info["total_episodes"] = int(info.get("total_episodes", 0) or 0) + 1
                    info["total_frames"] = int(info.get("total_frames", 0) or 0) + len(rows)
                    tmp = root / "meta" / "info.json.tmp"
                    tmp.write_text(json.dumps(info, indent=1))
                    os.replace(tmp, root / "meta" / "info.json")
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
