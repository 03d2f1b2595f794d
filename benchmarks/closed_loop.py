"""Closed loop, a first look: success and infractions of learned agents over trials on one
task per family, with the shipped models (or ``--ensemble/--dim/--cil FILE``) and the
default planner.

    .venv/bin/python benchmarks/closed_loop.py --tasks Town-v0 --methods dim,rip-wcm,cil --trials 10 --first-seed 1000 --workers 2 --out out/town-1000

Trial i of every task uses seed FIRST + i (``--first-seed``, default 100; or the i-th
of ``--seeds``), the same for every method. Town training collections use episode seeds ``seed * 100003 + i`` (0-199
for ``--seed 0 --episodes 200``), so report Town on seeds outside them (e.g. 1000). Each
episode is one job of the benchmark runner (``rip_core.bench.runner``: the one loop, the
PID tracker, one torch thread per worker), so ``--out DIR`` is a published run folder
(run.json with the checkpoints' sha256, episodes.parquet, steps.parquet; resumable:
a rerun on the same folder drives only what is missing) and ``rip report DIR`` gives
its paired tables. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import sys
import tempfile

import numpy as np

TASKS = "Town-v0,AbnormalTurns0-v0,BusyTown0-v0,Hills0-v0,Roundabouts0-v0"


def table(episodes, tasks: list[str]) -> str:
    """One row per (task, method) of a run's episodes table."""
    out = ["| task | method | success | infractions/km | collisions | off-road | mean u(y*) | median of max u(y*) |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    short = [t if t.endswith("-v0") else t + "-v0" for t in tasks]
    groups = sorted(episodes.groupby(["task", "method"]), key=lambda kv: (short.index(kv[0][0]) if kv[0][0] in short else 99, kv[0][1]))
    for (task, method), g in groups:
        km = g["distance_m"].sum() / 1000
        u_mean = g["u_mean"].astype(float)
        out.append(
            f"| {task} | {method} | {int(g['success'].sum())}/{len(g)} | {g['infractions'].sum() / max(km, 1e-9):.1f} | {int(g['collision'].sum())} | {int(g['offroad'].sum())} | "
            f"{np.nanmean(u_mean) if u_mean.notna().any() else float('nan'):.2f} | {np.nanmedian(g['u_max'].astype(float)) if g['u_max'].notna().any() else float('nan'):.1f} |"
        )
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", default=TASKS, help="comma-separated task ids")
    ap.add_argument("--methods", default="dim,rip-wcm")
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=100, help="trial i runs on seed FIRST + i (default %(default)s)")
    ap.add_argument("--seeds", default=None, metavar="A-B,C,...", help="the trials' seeds instead (e.g. 1000-1009,2000-2009,6000-6019; replaces --trials and --first-seed)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None, metavar="DIR", help="run folder (the published layout; resumable). Default: a temporary one")
    ap.add_argument("--title", default=None, help="the run's name in run.json")
    ap.add_argument("--ensemble", default=None, metavar="FILE", help="ensemble checkpoint of the RIP methods (default: the shipped one)")
    ap.add_argument("--dim", default=None, metavar="FILE[,FILE...]", help="DIM checkpoint(s) (default: the shipped one; several: dim@0, dim@1, ...)")
    ap.add_argument("--cil", default=None, metavar="FILE[,FILE...]", help="CIL checkpoint(s) (default: the shipped one)")
    args = ap.parse_args()
    from rip_core.bench.runner import BenchConfig, BenchError, load_tables, parse_seeds, run_bench

    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    try:
        seeds = parse_seeds(args.seeds) if args.seeds else tuple(range(args.first_seed, args.first_seed + args.trials))
        cfg = BenchConfig(tasks=tuple(tasks), methods=tuple(args.methods.split(",")), scene_seeds=seeds, checkpoint=args.ensemble, dim_checkpoint=args.dim, cil_checkpoint=args.cil).validate()
        out = args.out or tempfile.mkdtemp(prefix="closed_loop-")
        # the benchmark's executors: spawned workers on one torch thread each
        s = run_bench(cfg, out, executor="process" if args.workers > 1 else "serial", workers=args.workers, title=args.title)
    except BenchError as e:
        print(f"closed_loop.py: error: {e}", file=sys.stderr)
        return 2
    episodes, _ = load_tables(out)
    print(table(episodes[episodes["status"] == "ok"], tasks))
    print(f"\n{s.ran} episodes driven ({s.failed} failed), {s.skipped} already in {out}; run folder {out} (rip report {out})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
