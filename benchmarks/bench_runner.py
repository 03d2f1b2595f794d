"""Benchmark-runner throughput: episodes per minute at 1 and 2 workers (process executor).

    .venv/bin/python benchmarks/bench_runner.py --trials 2 --max-seconds 15

The same job list (one task per OOD family x dim, rip-wcm, autopilot x trials, episodes
cut at --max-seconds, the default gradient planner: the full run's per-decision work)
runs through ``rip_core.bench.runner.run_bench`` with the process-pool executor once per
worker count, each into a fresh folder, in this one invocation. Reported per row: wall
seconds (pool start-up included), episodes per minute, the summed per-episode busy time
(``wall_s`` of the jobs) beside their CPU time (``cpu_s``: their share of a core
while they ran; well under 1 means other processes took the cores) and the load
average around the row, and the CPU time of the runner's own process (storing
results, scheduling: what could serialise the workers); then the scaling ratio
(episodes/min at W workers over 1 worker; target >= 1.7x at 2 workers on 2 cores) and a
check that the tables of every row are identical (timing columns aside).

The runner's workers each run torch on one thread, so W workers use about W cores; on a
machine shared with other jobs the ratio is a lower bound (the load average says how
shared it was).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pandas as pd  # noqa: E402

from rip_core.bench.runner import TIMING_COLUMNS, BenchConfig, load_tables, run_bench  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default="AbnormalTurns0-v0,BusyTown5-v0,Hills1-v0,Roundabouts1-v0")
    p.add_argument("--methods", default="dim,rip-wcm,autopilot")
    p.add_argument("--trials", type=int, default=2)
    p.add_argument("--max-seconds", type=float, default=15.0)
    p.add_argument("--workers", default="1,2", help="comma-separated worker counts (the first is the baseline)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="write the numbers as JSON here")
    args = p.parse_args()
    cfg = dict(tasks=tuple(args.tasks.split(",")), methods=tuple(args.methods.split(",")), trials=args.trials, seed=args.seed, max_seconds=args.max_seconds)
    workers = [int(w) for w in args.workers.split(",")]
    rows, dirs = [], []
    root = Path(tempfile.mkdtemp(prefix="bench_runner_"))
    n_jobs = len(cfg["tasks"]) * len(cfg["methods"]) * cfg["trials"]
    print(f"{n_jobs} episodes per row: tasks {args.tasks}; methods {args.methods}; {args.trials} trials; cut at {args.max_seconds:g} s; default gradient planner")
    print(f"machine: {os.cpu_count()} CPUs; load average before: {os.getloadavg()[0]:.2f}")
    for w in workers:
        out = root / f"w{w}"
        load0 = os.getloadavg()[0]
        t0, c0 = time.perf_counter(), time.process_time()
        s = run_bench(BenchConfig(**cfg), out, executor="process", workers=w, progress=False)
        wall, parent_cpu = time.perf_counter() - t0, time.process_time() - c0
        eps, _ = load_tables(out)
        busy, cpu = float(eps["wall_s"].sum()), float(eps["cpu_s"].sum())
        rows.append({"workers": w, "episodes": s.ran, "failed": s.failed, "wall_s": wall, "episodes_per_min": 60 * s.ran / wall, "busy_s": busy, "cpu_s": cpu, "parent_cpu_s": parent_cpu, "load_before": load0, "load_after": os.getloadavg()[0]})
        dirs.append(out)
        r = rows[-1]
        print(f"  {w} worker(s): {r['episodes']} episodes ({r['failed']} failed) in {wall:.1f} s = {r['episodes_per_min']:.1f} episodes/min; episodes' wall {busy:.1f} s, CPU {cpu:.1f} s; the runner process's own CPU {parent_cpu:.1f} s; load {load0:.2f} -> {r['load_after']:.2f}", flush=True)
    base = rows[0]["episodes_per_min"]
    print()
    print("| workers | episodes | wall s | episodes / min | scaling vs 1 | episode wall s (sum) | episode CPU s (sum) | CPU / wall in episodes | load avg (1 min) before -> after |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for r in rows:
        print(f"| {r['workers']} | {r['episodes']} | {r['wall_s']:.1f} | {r['episodes_per_min']:.1f} | {r['episodes_per_min'] / base:.2f}x | {r['busy_s']:.1f} | {r['cpu_s']:.1f} | {r['cpu_s'] / r['busy_s']:.2f} | {r['load_before']:.2f} -> {r['load_after']:.2f} |")
    same = True
    ref = load_tables(dirs[0])
    for d in dirs[1:]:
        for a, b in zip(ref, load_tables(d)):
            drop = [c for c in TIMING_COLUMNS if c in a.columns]
            try:
                pd.testing.assert_frame_equal(a.drop(columns=drop), b.drop(columns=drop), check_exact=True)
            except AssertionError:
                same = False
    ratio = rows[-1]["episodes_per_min"] / base
    print(f"\nscaling at {rows[-1]['workers']} workers: {ratio:.2f}x (target >= 1.7x at 2 workers); tables identical across rows: {same}")
    if args.out:
        Path(args.out).write_text(json.dumps({"config": cfg, "rows": rows, "scaling": ratio, "identical": same}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
