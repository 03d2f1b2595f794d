"""The CARNOVEL-HE benchmark runner: (task, method, trial) jobs -> parquet tables on disk.

Every job drives one ``rip_core.loop.episode.Episode`` (the one loop every consumer shares)
with one agent on one seed, and returns two tables: one row for the episode (outcome,
infractions by kind, distance, duration) and one row per control step (position,
speed, driver, the infractions and events of that step and, at decision steps, the
chosen plan's u(y*), loglik_chosen [K] and aggregated score: the scalar columns of the
one step schema, ``rip_core.loop.schema``, filled by ``step_row(record)``). Any metric can be recomputed from them
later (``rip_core.bench.stats``, ``rip report``).

Seeds: trial k of a task uses ``trial_seed(seed, task, k)`` for the world (traffic) and
the agent (planner samples), the same for every method, so methods are compared on the
same scenes, and independent of how many trials or tasks a run holds (a run can be
extended with more trials later). A job's tables do not depend on the executor or worker
that ran it: it sets torch to one thread while it runs and builds its agent afresh.

On disk (``out``)::

    run.json                  settings that fix the results (seed, max_seconds, planner,
                              checkpoint hashes) and a log of every invocation
    parts/NAME.steps.parquet  one pair per finished job, written atomically as it
    parts/NAME.episode.parquet  finishes (a kill loses only the episodes in flight)
    episodes.parquet, steps.parquet, episodes.csv   the merged tables (rebuilt at the end)

Resume: a rerun on the same ``out`` skips every job whose episode part says ``ok`` and
retries the ``failed`` ones; a crash inside a job is recorded (status ``failed``, the
error in one line, the steps driven until then) and the run goes on.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import socket
import sys
import time
import traceback
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import RipError
from ..loop.schema import BENCH_COLUMNS, step_row, step_schema
from ..names import AGENT_NAMES, INFRACTION_KINDS

#: the six methods of the paper's online experiments
DEFAULT_METHODS: tuple[str, ...] = ("cil", "dim", "rip-bcm", "rip-ma", "rip-wcm", "autopilot")

#: columns that measure wall time: they differ between runs, everything else must not
TIMING_COLUMNS: tuple[str, ...] = ("wall_s", "cpu_s", "plan_ms_mean", "plan_ms")


EPISODE_COLUMNS = (
    "task", "family", "method", "trial", "seed", "status", "error",
    "success", "infractions", *INFRACTION_KINDS, "infractions_per_km", "distance_m", "route_m",
    "progress", "duration_s", "timeout", "truncated", "steps", "decisions", "u_mean", "u_max",
    "wall_s", "cpu_s", "plan_ms_mean",
)  # fmt: skip

#: the step table: the job keys, then the scalar columns of the one step schema
#: (``rip_core.loop.schema``, the recorder's names)
STEP_KEYS = ("method", "trial")
STEP_COLUMNS = ("task", *STEP_KEYS, *BENCH_COLUMNS[1:])

#: step columns renamed by the one step schema: a part written before keeps its values
LEGACY_STEP_NAMES = {"step": "frame_index", "t": "timestamp", "x": "ego_x", "y": "ego_y", "heading": "ego_heading", "speed": "ego_speed", "s": "ego_s"}


class BenchError(RipError):
    """Bad benchmark input (unknown task or method, a foreign output folder, ...)."""


# ----------------------------------------------------------------------------- configuration


@dataclass
class BenchConfig:
    """What to run. ``tasks`` are short ids (``Roundabouts1-v0``), ``methods`` agent names.

    ``max_seconds`` cuts every episode after that many simulated seconds (None: the
    task's own time limit); ``planner`` / ``planner_kwargs`` configure the learned agents'
    planner (``rip_core.plan.planners.make_planner``); ``checkpoint`` (the RIP agents'
    ensemble) / ``dim_checkpoint`` / ``cil_checkpoint`` default to the shipped models.
    ``score_dim``: the RIP agents also record, per decision, the NLL of their plan under
    the DIM checkpoint (the ``dim_nll`` column, a detection score beside u)."""

    tasks: tuple[str, ...]
    methods: tuple[str, ...] = DEFAULT_METHODS
    trials: int = 10
    seed: int = 0
    max_seconds: float | None = None
    planner: str = "gradient"
    planner_kwargs: dict[str, Any] = field(default_factory=dict)
    checkpoint: str | None = None
    cil_checkpoint: str | None = None
    dim_checkpoint: str | None = None
    score_dim: bool = True

    def validate(self) -> "BenchConfig":
        """Resolve task ids and check every field; raises ``BenchError`` (one line).
        The cheap checks come first (the method names need torch's import)."""
        if int(self.trials) < 1:
            raise BenchError(f"--trials must be at least 1, got {self.trials}")
        if self.max_seconds is not None and not float(self.max_seconds) > 0:
            raise BenchError(f"--max-seconds must be > 0, got {self.max_seconds}")
        for name, p in (("--model", self.checkpoint), ("--cil-model", self.cil_checkpoint), ("--dim-model", self.dim_checkpoint)):
            if p is not None and not Path(p).is_file():
                raise BenchError(f"{name} {p}: no such file")
        from ..world.tasks import get_task

        tasks = []
        for t in self.tasks:
            try:
                tasks.append(get_task(t).short_id)
            except KeyError as e:
                raise BenchError(str(e).strip("'\"")) from None
        if not tasks:
            raise BenchError("no tasks selected")
        methods = [m.strip().lower() for m in self.methods if m.strip()]
        if not methods:
            raise BenchError("no methods selected")
        for m in methods:
            if m not in AGENT_NAMES:
                raise BenchError(f"unknown method {m!r}; valid methods: {', '.join(AGENT_NAMES)}")
        if len(set(tasks)) != len(tasks) or len(set(methods)) != len(methods):
            raise BenchError("a task or method is listed twice")
        self.tasks, self.methods, self.trials = tuple(tasks), tuple(methods), int(self.trials)
        self.max_seconds = None if self.max_seconds is None else float(self.max_seconds)
        return self

    def settings(self) -> dict[str, Any]:
        """What fixes the numbers of a job (a rerun on the same folder must match these)."""
        from ..learn.checkpoint import default_checkpoint

        learned = [m for m in self.methods if m != "autopilot"]
        ens = any(m not in ("cil", "dim") for m in learned)
        cil = "cil" in learned
        dim = "dim" in learned or (ens and self.score_dim)

        def ck(p, kind):
            path = Path(p) if p else default_checkpoint(kind)
            return {"path": str(path), "sha256": _sha256(path)}

        return {
            "seed": int(self.seed),
            "max_seconds": self.max_seconds,
            "planner": self.planner,
            "planner_kwargs": dict(sorted(self.planner_kwargs.items())),
            "checkpoint": ck(self.checkpoint, "ensemble") if ens else None,
            "cil_checkpoint": ck(self.cil_checkpoint, "cil") if cil else None,
            "dim_checkpoint": ck(self.dim_checkpoint, "dim") if dim else None,
        }


#: ``--profile`` presets (explicit flags override them)
PROFILES: dict[str, dict[str, Any]] = {
    # three families, three methods, one 10-s trial, small planner: the test suite's run
    "smoke": {
        "tasks": ("AbnormalTurns4-v0", "Hills1-v0", "Roundabouts1-v0"),
        "methods": ("dim", "rip-wcm", "autopilot"),
        "trials": 1,
        "max_seconds": 10.0,
        "planner_kwargs": {"num_restarts": 4, "steps": 4},
    },
    # the paper's experiment: 27 OOD tasks x 6 methods x 10 trials, full planner
    "full": {"tasks": "ood", "methods": DEFAULT_METHODS, "trials": 10, "max_seconds": None, "planner_kwargs": {}},
}


def trial_seed(seed: int, task: str, trial: int) -> int:
    """The seed of trial ``trial`` of ``task`` (the same for every method): a hash of
    (base seed, task id, trial), stable across processes and machines."""
    ss = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, zlib.crc32(task.encode()), int(trial)])
    return int(ss.generate_state(1, np.uint32)[0] & 0x7FFFFFFF)


@dataclass(frozen=True)
class Job:
    """One episode to drive (picklable: it travels to worker processes and Ray)."""

    task: str
    method: str
    trial: int
    seed: int
    max_seconds: float | None
    planner: str
    planner_kwargs: tuple[tuple[str, Any], ...]
    checkpoint: str | None
    dim_scorer: str | None = None  # a RIP job's DIM checkpoint for the dim_nll score ("shipped": dim.pt)

    @property
    def key(self) -> tuple[str, str, int]:
        return (self.task, self.method, self.trial)

    @property
    def name(self) -> str:
        return part_name(self.task, self.method, self.trial)


def part_name(task: str, method: str, trial: int) -> str:
    return f"{task}__{method}__t{int(trial):03d}"


def make_jobs(cfg: BenchConfig) -> list[Job]:
    """Every (task, method, trial), trial-major (a run cut short has whole trials of
    every method), each with its trial seed."""
    jobs = []
    kw = tuple(sorted(cfg.planner_kwargs.items()))
    for k in range(cfg.trials):
        for task in cfg.tasks:
            s = trial_seed(cfg.seed, task, k)
            for m in cfg.methods:
                ck = {"cil": cfg.cil_checkpoint, "dim": cfg.dim_checkpoint, "autopilot": None}.get(m, cfg.checkpoint)
                scorer = (cfg.dim_checkpoint or "shipped") if cfg.score_dim and m not in ("cil", "dim", "autopilot") else None
                jobs.append(Job(task, m, k, s, cfg.max_seconds, cfg.planner, kw, ck, scorer))
    return jobs


# ----------------------------------------------------------------------------- one job


def _one_line(e: BaseException) -> str:
    tb = traceback.extract_tb(e.__traceback__)
    where = f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno} in {tb[-1].name})" if tb else ""
    return (f"{type(e).__name__}: {e}".replace("\n", " ").replace("\r", " ")[:400] + where)


def agent_spec(job: Job):
    """The job's ``AgentSpec`` (its agent is seeded with the trial seed)."""
    from ..agents import AgentSpec

    return AgentSpec(job.method, checkpoint=job.checkpoint, planner=job.planner, planner_kwargs=dict(job.planner_kwargs), seed=job.seed, dim_scorer=job.dim_scorer)


def run_job(job: Job) -> dict[str, Any]:
    """Drive one episode; never raises for a failure of the episode itself.

    Returns ``{"episode": {column: value}, "steps": {column: list}}``."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # results must not depend on the worker's thread count
    t0, c0 = time.perf_counter(), time.process_time()
    ep = None
    status, error = "ok", ""
    try:
        from ..agents import build_agent
        from ..loop.episode import Episode

        agent, tracker = build_agent(agent_spec(job))
        ep = Episode(job.task, agent, seed=job.seed, tracker=tracker)
        max_steps = None if job.max_seconds is None else int(round(job.max_seconds * ep.world.config.sim_hz))
        ep.run(max_steps)
    except Exception as e:  # noqa: BLE001 - a crashed episode is data, not the end of the run
        status, error = "failed", _one_line(e)
    finally:
        torch.set_num_threads(threads)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"episode": _episode_row(job, ep, status, error, wall, cpu), "steps": _step_columns(job, ep)}


def failed_result(job: Job, exc: BaseException) -> dict[str, Any]:
    """The record of a job that died outside ``run_job`` (a killed worker, a lost Ray task)."""
    return {"episode": _episode_row(job, None, "failed", _one_line(exc), float("nan")), "steps": _step_columns(job, None)}


def _episode_row(job: Job, ep, status: str, error: str, wall: float, cpu: float = float("nan")) -> dict[str, Any]:
    from ..world.tasks import get_task

    row: dict[str, Any] = {c: None for c in EPISODE_COLUMNS}
    row.update(task=job.task, family=get_task(job.task).family, method=job.method, trial=job.trial, seed=job.seed, status=status, error=error, wall_s=wall, cpu_s=cpu)
    recs = ep.records if ep is not None else []
    us = [r.u for r in recs if r.u is not None]
    ms = [r.plan.total_ms for r in recs if r.plan is not None and r.plan.timings]
    row.update(steps=len(recs), decisions=sum(r.decision for r in recs), u_mean=float(np.mean(us)) if us else None, u_max=float(np.max(us)) if us else None, plan_ms_mean=float(np.mean(ms)) if ms else None)
    if ep is not None and ep.world.ego is not None:
        s = ep.summary()
        row.update({k: s[k] for k in ("success", "infractions", "infractions_per_km", "distance_m", "route_m", "progress", "duration_s", "timeout")})
        row.update(s["infractions_by_kind"])
        row["truncated"] = bool(status == "ok" and not ep.done)
    if status == "failed":
        row["success"] = False
    return row


def _step_columns(job: Job, ep) -> dict[str, list]:
    cols: dict[str, list] = {c: [] for c in STEP_COLUMNS}
    for r in ep.records if ep is not None else []:
        row = {**step_row(r, task=job.task, seed=job.seed, wall_time=0.0), "method": job.method, "trial": job.trial}
        for c in STEP_COLUMNS:
            cols[c].append(row[c])
    return cols


# ----------------------------------------------------------------------------- storage


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _episode_schema():
    import pyarrow as pa

    types = {
        "task": pa.string(), "family": pa.string(), "method": pa.string(), "trial": pa.int32(), "seed": pa.int64(),
        "status": pa.string(), "error": pa.string(), "success": pa.bool_(), "infractions": pa.int32(),
        **{k: pa.int32() for k in INFRACTION_KINDS}, "infractions_per_km": pa.float64(), "distance_m": pa.float64(),
        "route_m": pa.float64(), "progress": pa.float64(), "duration_s": pa.float64(), "timeout": pa.bool_(),
        "truncated": pa.bool_(), "steps": pa.int32(), "decisions": pa.int32(), "u_mean": pa.float64(),
        "u_max": pa.float64(), "wall_s": pa.float64(), "cpu_s": pa.float64(), "plan_ms_mean": pa.float64(),
    }  # fmt: skip
    return pa.schema([(c, types[c]) for c in EPISODE_COLUMNS])


def _step_schema():
    import pyarrow as pa

    return step_schema(BENCH_COLUMNS[1:], prefix=[("task", pa.string()), ("method", pa.string()), ("trial", pa.int32())])


def _conform(table, schema):
    """``table`` in ``schema``'s column order and types; columns it lacks (a part written
    by an older version) become nulls."""
    import pyarrow as pa
    import pyarrow.compute as pc

    names = {LEGACY_STEP_NAMES.get(n, n): n for n in table.column_names}

    def col(f):
        c = table.column(names[f.name])
        if f.name == "infractions" and pa.types.is_string(c.type):  # older parts: comma-joined kinds
            c = pc.split_pattern(pc.fill_null(c, ""), ",")
            c = pa.chunked_array([pa.array([[k for k in v if k] for v in ch.to_pylist()], type=f.type) for ch in c.chunks], type=f.type)
        return c.cast(f.type)

    cols = [col(f) if f.name in names else pa.nulls(table.num_rows, f.type) for f in schema]
    return pa.Table.from_arrays(cols, schema=schema)


class RunStore:
    """The output folder of a run: settings, per-job parts, merged tables."""

    def __init__(self, out: str | os.PathLike):
        self.out = Path(out)
        self.parts = self.out / "parts"

    # -- settings ---------------------------------------------------------------------------
    def open(self, settings: dict[str, Any]) -> dict[str, Any]:
        """Create the folder or check that it holds a run with the same settings."""
        if self.out.exists() and not self.out.is_dir():
            raise BenchError(f"--out {self.out}: not a folder")
        meta_path = self.out / "run.json"
        if meta_path.exists():
            try:
                meta = json.loads(meta_path.read_text())
            except (OSError, ValueError) as e:
                raise BenchError(f"{meta_path}: unreadable ({e}); use another --out") from None
            old = meta.get("settings", {})
            optional = ("checkpoint", "cil_checkpoint", "dim_checkpoint")  # None: no method of that run used it
            diff = [k for k in settings if old.get(k) != settings[k] and not (k in optional and (old.get(k) is None or settings[k] is None))]
            for k in optional:
                if old.get(k) is None and settings.get(k) is not None:
                    old[k] = settings[k]  # first use of this model in the folder: remember it
            meta["settings"] = old
            if diff:
                k = diff[0]
                raise BenchError(f"{self.out} holds a run with other settings ({k}: {old.get(k)!r} there, {settings[k]!r} now); use another --out or the same settings")
        else:
            if self.out.is_dir() and any(self.out.iterdir()):
                raise BenchError(f"--out {self.out}: folder exists, is not empty and holds no run.json; use another --out")
            meta = {"settings": settings, "invocations": []}
        self.parts.mkdir(parents=True, exist_ok=True)
        self._write_meta(meta)
        return meta

    def _write_meta(self, meta: dict[str, Any]) -> None:
        tmp = self.out / "run.json.tmp"
        tmp.write_text(json.dumps(meta, indent=2, default=str))
        os.replace(tmp, self.out / "run.json")

    def log_invocation(self, entry: dict[str, Any]) -> None:
        meta = json.loads((self.out / "run.json").read_text())
        meta.setdefault("invocations", []).append(entry)
        self._write_meta(meta)

    # -- parts ------------------------------------------------------------------------------
    def write(self, result: dict[str, Any]) -> None:
        """Store one finished job: steps first, then the episode row (its presence marks
        the job done), each through a temporary file and an atomic rename."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        e = result["episode"]
        name = part_name(e["task"], e["method"], e["trial"])
        steps = pa.Table.from_pydict(result["steps"], schema=_step_schema())
        episode = pa.Table.from_pylist([e], schema=_episode_schema())
        for table, suffix in ((steps, "steps"), (episode, "episode")):
            final = self.parts / f"{name}.{suffix}.parquet"
            tmp = final.with_suffix(".tmp")
            pq.write_table(table, tmp)
            os.replace(tmp, final)

    def statuses(self) -> dict[tuple[str, str, int], str]:
        """(task, method, trial) -> status of every stored episode."""
        import pyarrow.parquet as pq

        out = {}
        for p in sorted(self.parts.glob("*.episode.parquet")):
            try:
                t = pq.read_table(p, columns=["task", "method", "trial", "status"]).to_pylist()[0]
            except Exception:  # noqa: BLE001 - a half-written part counts as not done
                continue
            out[(t["task"], t["method"], int(t["trial"]))] = t["status"]
        return out

    # -- tables -----------------------------------------------------------------------------
    def merge(self) -> tuple[Any, Any]:
        """Concatenate the parts into ``episodes.parquet``, ``steps.parquet`` and
        ``episodes.csv`` (sorted by task, method, trial, step) -> (episodes, steps)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        eps, steps = [], []
        for p in sorted(self.parts.glob("*.episode.parquet")):
            sp = p.with_name(p.name.replace(".episode.", ".steps."))
            if not sp.exists():
                continue
            eps.append(_conform(pq.read_table(p), _episode_schema()))
            steps.append(_conform(pq.read_table(sp), _step_schema()))
        ep_t = pa.concat_tables(eps) if eps else _episode_schema().empty_table()
        st_t = pa.concat_tables(steps) if steps else _step_schema().empty_table()
        ep_t = ep_t.sort_by([("task", "ascending"), ("method", "ascending"), ("trial", "ascending")])
        st_t = st_t.sort_by([("task", "ascending"), ("method", "ascending"), ("trial", "ascending"), ("frame_index", "ascending")])
        for table, name in ((ep_t, "episodes"), (st_t, "steps")):
            tmp = self.out / f"{name}.parquet.{os.getpid()}.tmp"  # a report may merge while a run does
            pq.write_table(table, tmp)
            os.replace(tmp, self.out / f"{name}.parquet")
        ep_df, st_df = ep_t.to_pandas(), st_t.to_pandas()
        tmp = self.out / f"episodes.csv.{os.getpid()}.tmp"
        ep_df.to_csv(tmp, index=False)
        os.replace(tmp, self.out / "episodes.csv")
        return ep_df, st_df


def load_tables(out: str | os.PathLike) -> tuple[Any, Any]:
    """The (episodes, steps) DataFrames of a run folder: the merged tables when they are
    newer than every part, else merged afresh from the parts."""
    import pandas as pd

    store = RunStore(out)
    ep_p, st_p = store.out / "episodes.parquet", store.out / "steps.parquet"
    parts = list(store.parts.glob("*.parquet")) if store.parts.is_dir() else []
    if ep_p.exists() and st_p.exists():
        newest = max((p.stat().st_mtime for p in parts), default=0.0)
        if min(ep_p.stat().st_mtime, st_p.stat().st_mtime) >= newest:
            return pd.read_parquet(ep_p), pd.read_parquet(st_p)
    if not parts:
        raise BenchError(f"{out}: no benchmark tables here (run `rip bench --out {out}` first)")
    return store.merge()


# ----------------------------------------------------------------------------- the run


@dataclass
class RunSummary:
    out: str
    jobs: int  # in the configuration
    skipped: int  # already finished (status ok) before this invocation
    ran: int
    failed: int  # of those run now
    wall_s: float
    executor: str
    workers: int

    @property
    def episodes_per_minute(self) -> float:
        return 60.0 * self.ran / self.wall_s if self.wall_s > 0 else float("nan")


def run_bench(cfg: BenchConfig, out: str | os.PathLike, executor: str = "process", workers: int = 1, address: str | None = None, progress: bool = True, command: str | None = None) -> RunSummary:
    """Run (or resume) a benchmark into ``out``; returns what this invocation did."""
    from .executors import make_executor

    cfg.validate()
    ex = make_executor(executor, workers, address)  # validates before anything is written
    store = RunStore(out)
    store.open(cfg.settings())
    jobs = make_jobs(cfg)
    done = store.statuses()
    todo = [j for j in jobs if done.get(j.key) != "ok"]
    skipped = len(jobs) - len(todo)
    t0 = time.time()
    failed = ran = 0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc=f"rip bench ({ex.describe()})", unit="ep", dynamic_ncols=True)
        if skipped:
            bar.write(f"resuming: {skipped} of {len(jobs)} episodes already done in {out}")
    try:
        for result in ex.run(run_job, todo, on_error=failed_result):
            store.write(result)
            ran += 1
            e = result["episode"]
            if e["status"] != "ok":
                failed += 1
                if bar is not None:
                    bar.write(f"failed: {e['task']} {e['method']} trial {e['trial']}: {e['error']}")
            if bar is not None:
                bar.set_postfix(ok=ran - failed, failed=failed, refresh=False)
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        wall = time.time() - t0
        store.log_invocation(
            {
                "command": command or " ".join(sys.argv),
                "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t0)),
                "wall_s": round(wall, 2),
                "executor": ex.describe(),
                "jobs": len(jobs),
                "skipped": skipped,
                "ran": ran,
                "failed": failed,
                "config": {k: v for k, v in asdict(cfg).items()},
                "machine": machine_info(),
            }
        )
        store.merge()
    return RunSummary(str(out), len(jobs), skipped, ran, failed, wall, executor, workers)


def machine_info() -> dict[str, Any]:
    info: dict[str, Any] = {"host": socket.gethostname(), "python": platform.python_version(), "platform": platform.platform(), "cpus": os.cpu_count()}
    try:
        info["load_avg"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    return info
