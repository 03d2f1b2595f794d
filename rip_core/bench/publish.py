"""The one layout of a published run folder: written by every command that publishes
figures (``rip bench``, ``rip eval-offline``, ``rip adapt``, ``benchmarks/closed_loop.py``,
``benchmarks/adaptation_curves.py``) through this module, read by ``rip report``.

::

    DIR/run.json          what produced the run (:data:`RUN_KEYS`): its kind, the command,
                          the commit, the package versions, the sha256 of every checkpoint
                          it used, the seeds, the trials, wall and CPU time, and which
                          tables the folder holds
    DIR/episodes.parquet  one row per episode (kinds ``bench``, ``adaptation``)
    DIR/steps.parquet     one row per control step: the job keys, then every column of the
                          one step schema but the candidate arrays, the other cars, the
                          route goals and exact copies of other columns (:data:`STEP_COLUMNS`),
                          as written by ``step_row(record)``
    DIR/scenes.parquet    one row per held-out scene (kind ``offline``)
    DIR/report/           ``rip report DIR``: every table and figure, rebuilt from the above

Tables are parquet, zstd-compressed, floats byte-stream split (a quarter smaller than
the default). A figure published anywhere comes from a folder of this layout, so
recomputing it needs nothing but the folder.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Iterable, Sequence

from ..errors import RipError
from ..loop.schema import STEP_TABLE, step_row, step_schema

#: the layout's version (run.json ``layout``)
LAYOUT = 1

#: the keys every run.json holds (a value may be null where it is not known: an archived
#: run's CPU time, say; ``notes`` then says why)
RUN_KEYS = ("layout", "kind", "title", "command", "commit", "packages", "checkpoints", "seeds", "trials", "wall_s", "cpu_s", "tables")

#: kind -> the tables a folder of that kind holds (name -> file)
TABLES = {"episodes": "episodes.parquet", "steps": "steps.parquet", "scenes": "scenes.parquet"}
KINDS: dict[str, tuple[str, ...]] = {
    "bench": ("episodes", "steps"),  # rip bench, benchmarks/closed_loop.py
    "adaptation": ("episodes", "steps"),  # rip adapt, benchmarks/adaptation_curves.py
    "offline": ("scenes",),  # rip eval-offline
    "calibration": (),  # rip calibrate --save-scores: its tables, JSON files, are named in run.json
    "study": (),  # benchmarks/ensemble_study.py: its tables (CSV, JSON lines, gzipped CSV) named in run.json
}

#: the packages whose versions can move a figure
PACKAGES = ("ripdash", "numpy", "torch", "gymnasium", "highway-env", "numba", "pandas", "pyarrow", "scipy", "matplotlib")

#: step columns the published step table leaves out: the candidate arrays (every
#: candidate of every decision: the recorder keeps them), the other cars (``traffic``:
#: three times the rest of the table) and the route goals (``goals``: the task's route
#: seen from the pose), the copies of other columns (``action`` is ``acceleration``,
#: ``steering``; ``decision_pose`` is the previous step's ego pose), the labels (the
#: recorder fills them after the fact), the recorder's counters and the wall clock, and the
#: chosen plan and the tracker's proposed action (``plan``, ``proposed_action``: arrays that
#: no published figure reads, 40 % of a full run's table; the recorder keeps them)
LEFT_OUT = ("candidates", "loglik", "score", "traffic", "goals", "action", "decision_pose", "label_plan", "label_valid", "label_frame", "wall_time", "plan", "proposed_action")
#: the published step table's columns, in the step schema's order
STEP_COLUMNS: tuple[str, ...] = tuple(c.name for c in STEP_TABLE if not c.recorder and c.name not in LEFT_OUT)


class RunFolderError(RipError):
    """A run folder that does not hold the layout (a missing run.json key or table)."""


# ----------------------------------------------------------------------------- provenance


def sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


#: the checkout (or installed tree) this package runs from
ROOT = Path(__file__).resolve().parents[2]


def display_path(path: str | os.PathLike) -> str:
    """``path`` relative to the checkout when it lies inside it (``rip_core/assets/dim.pt``),
    else as given: a run.json names files the same on every machine."""
    p = Path(path)
    try:
        return str(p.resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def checkpoint(role: str, path: str | os.PathLike, **extra: Any) -> dict[str, Any]:
    """One entry of run.json's ``checkpoints``: its role (``ensemble``, ``dim``, ``cil``,
    ``dim_scorer``), path (:func:`display_path`) and sha256, plus ``extra`` (the method it
    drove, ...)."""
    return {"role": role, "path": display_path(path), "sha256": sha256(path), **extra}


def source() -> dict[str, Any]:
    """The commit of the checkout this package runs from, and whether tracked files
    differ from it (None when it is not a git checkout: an installed wheel)."""
    def git(*args: str) -> str | None:
        try:
            r = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return r.stdout.strip() if r.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    dirty = None if commit is None else bool(git("status", "--porcelain", "--untracked-files=no"))
    return {"commit": commit, "dirty": dirty}


def packages() -> dict[str, str | None]:
    from importlib import metadata

    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def machine() -> dict[str, Any]:
    info: dict[str, Any] = {"host": socket.gethostname(), "platform": platform.platform(), "cpus": os.cpu_count()}
    try:
        info["load_avg"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    return info


def command_line(argv: Sequence[str] | None = None) -> str:
    """The command as typed: ``rip ...`` for the CLI, else the interpreter's argv."""
    import shlex

    argv = list(sys.argv if argv is None else argv)
    if argv and Path(argv[0]).name in ("rip", "__main__.py"):
        argv[0] = "rip"
    elif argv and Path(argv[0]).suffix == ".py":
        argv[0] = display_path(argv[0])
        argv.insert(0, "python")
    return shlex.join(argv)


class Clock:
    """Wall and CPU time of this process and the children it has reaped (a process pool's
    workers once it shut down), from construction: ``clock.wall_s``, ``clock.cpu_s``."""

    def __init__(self) -> None:
        self.t0, self.c0 = time.time(), self._cpu()

    @staticmethod
    def _cpu() -> float:
        import resource

        s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime

    @property
    def started(self) -> str:
        return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self.t0))

    @property
    def wall_s(self) -> float:
        return round(time.time() - self.t0, 2)

    @property
    def cpu_s(self) -> float:
        return round(self._cpu() - self.c0, 2)


# ----------------------------------------------------------------------------- run.json


def run_record(kind: str, *, command: str, checkpoints: Iterable[dict[str, Any]], seeds: dict[str, Any], trials: int | None, wall_s: float | None, cpu_s: float | None, title: str | None = None, **extra: Any) -> dict[str, Any]:
    """A run.json: the keys of :data:`RUN_KEYS` (this checkout's commit and packages) and
    ``extra`` (the kind's own settings, invocations, ...)."""
    if kind not in KINDS:
        raise RunFolderError(f"unknown run kind {kind!r}; kinds: {', '.join(KINDS)}")
    src = source()
    rec = {
        "layout": LAYOUT, "kind": kind, "title": title, "command": command, "commit": src["commit"], "dirty": src["dirty"],
        "packages": packages(), "checkpoints": list(checkpoints), "seeds": seeds, "trials": trials, "wall_s": wall_s, "cpu_s": cpu_s,
        "tables": {t: TABLES[t] for t in KINDS[kind]}, "machine": machine(), "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }  # fmt: skip
    rec.update(extra)
    return rec


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """``obj`` as indented JSON, through a temporary file and an atomic rename."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=_plain))
    os.replace(tmp, path)
    return path


def write_run(folder: str | os.PathLike, record: dict[str, Any]) -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return write_json(folder / "run.json", record)


def _plain(x: Any) -> Any:
    import numpy as np

    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def read_run(folder: str | os.PathLike) -> dict[str, Any]:
    """A folder's run.json; ``RunFolderError`` when it is missing or unreadable."""
    p = Path(folder) / "run.json"
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise RunFolderError(f"{folder}: no run.json here") from None
    except (OSError, ValueError) as e:
        raise RunFolderError(f"{p}: unreadable ({e})") from None


def check_folder(folder: str | os.PathLike) -> list[str]:
    """What the folder lacks of the layout (empty: it holds it): a run.json key, a
    checkpoint without a sha256, a table its run.json names that is not there or does not
    read. A table an archived run lost is named under ``missing_tables`` with the reason."""
    import pyarrow.parquet as pq

    folder = Path(folder)
    try:
        run = read_run(folder)
    except RunFolderError as e:
        return [str(e)]
    problems = [f"run.json lacks {k!r}" for k in RUN_KEYS if k not in run]
    if run.get("kind") not in KINDS:
        problems.append(f"run.json kind {run.get('kind')!r} is not one of {', '.join(KINDS)}")
    for c in run.get("checkpoints") or []:
        if not (isinstance(c, dict) and len(str(c.get("sha256", ""))) == 64 and c.get("role")):
            problems.append(f"checkpoint without a role and sha256: {c}")
    if not run.get("checkpoints"):
        problems.append("run.json names no checkpoint")
    missing = run.get("missing_tables") or {}
    for name, f in (run.get("tables") or {}).items():
        if str(f).endswith(".json"):
            try:
                json.loads((folder / f).read_text())
            except (OSError, ValueError) as e:
                problems.append(f"{name} table {f}: {type(e).__name__}: {e}".splitlines()[0])
    for name in KINDS.get(run.get("kind"), ()):
        if name in missing:
            continue
        f = (run.get("tables") or {}).get(name)
        if f is None:
            problems.append(f"run.json names no {name} table")
            continue
        try:
            pq.read_metadata(folder / f)
        except (OSError, Exception) as e:  # noqa: BLE001 - a missing or broken file, either way not there
            problems.append(f"{name} table {f}: {type(e).__name__}: {e}".splitlines()[0])
    return problems


def require_folder(folder: str | os.PathLike) -> dict[str, Any]:
    """run.json of a folder that holds the layout; ``RunFolderError`` naming the first gap."""
    problems = check_folder(folder)
    if problems:
        raise RunFolderError(f"{folder}: {problems[0]}" + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""))
    return read_run(folder)


#: where the shipped checkpoints live, as run.json paths name them (:func:`display_path`)
ASSETS = "rip_core/assets/"


def replaced_checkpoints(run: dict[str, Any], root: str | os.PathLike = ROOT) -> list[dict[str, Any]]:
    """The checkpoints of ``run`` (a run.json) that name a shipped asset (a path under
    :data:`ASSETS`) whose file under ``root`` now has another sha256, or is gone: the run
    is of models that no longer ship. It stays valid (its run.json names what it used);
    it waits for its rerun or for :func:`archive_run`."""
    out = []
    for c in run.get("checkpoints") or []:
        path = str(c.get("path") or "")
        if path.startswith(ASSETS):
            f = Path(root) / path
            if not f.is_file() or sha256(f) != c.get("sha256"):
                out.append(c)
    return out


def archive_run(folder: str | os.PathLike, replaced_by: str | None = None) -> Path:
    """Move a published run of replaced models to ``archive/`` beside it
    (``benchmarks/NAME`` -> ``benchmarks/archive/NAME``, or ``archive/NAME-HASH8`` where
    that is taken), its run.json marked
    ``archived`` with ``replaced_by`` (what replaced its models) and the date. Nothing
    else changes: its tables, report and checkpoint hashes stay as they were. Returns the
    new folder; ``RunFolderError`` (nothing moved) for a folder that does not hold the
    layout, is archived already, or whose name (also with its first replaced checkpoint's
    hash, ``NAME-c903a39e``) is taken in the archive."""
    folder = Path(folder)
    run = require_folder(folder)
    if run.get("archived") or folder.parent.name == "archive":
        raise RunFolderError(f"{folder}: archived already")
    gone = replaced_checkpoints(run)
    if not gone and not replaced_by:
        raise RunFolderError(f"{folder}: its checkpoints still ship; say why it goes to the archive (--replaced-by TEXT)")
    dest = folder.parent / "archive" / folder.name
    if dest.exists():  # an earlier run of the same name: this one is told apart by its models
        dest = dest.with_name(f"{folder.name}-{(gone or run['checkpoints'])[0]['sha256'][:8]}")
    if dest.exists():
        raise RunFolderError(f"{dest} exists; move or rename it first")
    run["archived"] = True
    run["archived_on"] = time.strftime("%Y-%m-%d", time.gmtime())
    run["replaced_by"] = replaced_by or "its models no longer ship: " + ", ".join(f"{c['role']} `{c['sha256'][:8]}`" for c in gone) + " were replaced"
    dest.parent.mkdir(parents=True, exist_ok=True)
    write_run(folder, run)
    os.replace(folder, dest)
    return dest


# ----------------------------------------------------------------------------- tables


def write_parquet(table, path: str | os.PathLike) -> Path:
    """A pyarrow Table (or DataFrame) as the layout's parquet (zstd; floats byte-stream
    split, no dictionary), through a temporary file and an atomic rename."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not isinstance(table, pa.Table):
        table = pa.Table.from_pandas(table, preserve_index=False)
    floats = [f.name for f in table.schema if pa.types.is_floating(f.type)]
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    pq.write_table(table, tmp, compression="zstd", compression_level=9, use_byte_stream_split=floats or False, use_dictionary=[f.name for f in table.schema if f.name not in floats])
    os.replace(tmp, path)
    return path


def step_arrow_schema(keys: Sequence[tuple[str, Any]]):
    """The published step table's arrow schema: the ``keys`` fields (name, pyarrow type),
    then :data:`STEP_COLUMNS` (a key that is also a step column, ``task`` say, keeps the
    key's place)."""
    names = {k for k, _ in keys}
    return step_schema(tuple(c for c in STEP_COLUMNS if c not in names), prefix=list(keys))


def step_columns(records, *, task: str, seed: int, keys: dict[str, Any]) -> dict[str, list]:
    """The published step table of one episode as columns (``{name: [value per step]}``,
    picklable: it travels back from worker processes): ``keys`` (the same value on every
    step: method, trial, ...) and every :data:`STEP_COLUMNS` column of ``step_row(record)``."""
    names = list(keys) + [c for c in STEP_COLUMNS if c not in keys]
    cols: dict[str, list] = {c: [] for c in names}
    for r in records:
        row = {**step_row(r, task=task, seed=seed, wall_time=0.0), **keys}
        for c in names:
            cols[c].append(row[c])
    return cols
