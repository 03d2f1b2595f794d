"""Autopilot expert quality per CARNOVEL-HE family (success, infractions/km).

    .venv/bin/python benchmarks/autopilot_quality.py --trials 10 --workers 2

Trial k of a task uses seed k (the same seeds the benchmark uses for trials).
Prints one row per task and a per-family table; `--out FILE.json` keeps the rows.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np


def run_one(job):
    task, seed = job
    from rip_core.loop.episode import Episode
    from rip_core.world.expert import Autopilot

    t0 = time.time()
    s = Episode(task, Autopilot(), seed=seed).run()
    s["wall_s"] = round(time.time() - t0, 2)
    return s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--tasks", default="all")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    from rip_core.world.tasks import TASKS, task_ids

    jobs = [(t, k) for t in task_ids(args.tasks) for k in range(args.trials)]
    t0 = time.time()
    with ProcessPoolExecutor(args.workers) as ex:
        rows = list(ex.map(run_one, jobs, chunksize=2))
    wall = time.time() - t0
    by_task: dict[str, list] = {}
    for r in rows:
        by_task.setdefault(r["task"], []).append(r)
    print(f"{'task':20s} {'success':>8s} {'infra/km':>9s} {'dist m':>8s}  infractions")
    fam: dict[str, list] = {}
    for task, rs in by_task.items():
        fam.setdefault(TASKS[f"ripdash/{task}"].family, []).extend(rs)
        kinds = {}
        for r in rs:
            for k, v in r["infractions_by_kind"].items():
                kinds[k] = kinds.get(k, 0) + v
        print(f"{task:20s} {np.mean([r['success'] for r in rs]) * 100:7.0f}% {sum(r['infractions'] for r in rs) / max(sum(r['distance_m'] for r in rs) / 1000, 1e-9):9.2f} {np.mean([r['distance_m'] for r in rs]):8.1f}  {kinds}  timeouts {sum(r['timeout'] for r in rs)}")
    print()
    print(f"{'family':15s} {'episodes':>8s} {'success':>8s} {'infra/km':>9s} {'km':>6s}")
    for f, rs in fam.items():
        km = sum(r["distance_m"] for r in rs) / 1000
        print(f"{f:15s} {len(rs):8d} {np.mean([r['success'] for r in rs]) * 100:7.1f}% {sum(r['infractions'] for r in rs) / max(km, 1e-9):9.2f} {km:6.2f}")
    print(f"\n{len(rows)} episodes in {wall:.0f} s wall ({args.workers} workers)")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(rows, fh)


if __name__ == "__main__":
    main()
