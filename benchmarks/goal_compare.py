"""Town-v0 closed loop with the shipped models: the `lane` goal against `route`, paired.

    .venv/bin/python benchmarks/goal_compare.py --methods rip-wcm,dim --trials 8 --out goal_compare.jsonl

Each (method, goal) drives the same ``--trials`` Town episodes (trial seeds of
``--base-seed``, default 1000: held out, the report's base seed is 0). Prints one JSON
line per episode, then successes per (method, goal) and the paired per-seed comparison.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ablation_barely_trained import run_one  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--methods", default="rip-wcm,dim")
    p.add_argument("--trials", type=int, default=8)
    p.add_argument("--base-seed", type=int, default=1000)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--max-seconds", type=float, default=None, help="cut episodes after this many simulated seconds (default: none, full episodes)")
    p.add_argument("--out", default=None, help="JSONL file of the episodes (written)")
    a = p.parse_args()
    from rip_core.bench.executors import make_executor
    from rip_core.bench.runner import trial_seed

    methods = [m for m in a.methods.split(",") if m]
    jobs = [(g, m, None, k, trial_seed(a.base_seed, "Town-v0", k), m, {}, a.max_seconds) for m in methods for g in ("lane", "route") for k in range(a.trials)]
    t0 = time.perf_counter()
    rows = list(make_executor("process" if a.workers > 1 else "serial", a.workers).run(run_one, jobs))
    for r in rows:
        print(json.dumps(r))
    if a.out:
        Path(a.out).write_text("".join(json.dumps(r) + "\n" for r in rows))
    print(f"\n{len(rows)} episodes, {time.perf_counter() - t0:.0f} s wall\n")
    print("| method | goal | success | collisions | lane wins / route wins (paired seeds) |")
    print("|---|---|---|---|---|")
    for m in methods:
        by = {(r["goal"], r["seed"]): r for r in rows if r["model"] == m and r["status"] == "ok"}
        seeds = sorted({s for _, s in by})
        both = [s for s in seeds if ("lane", s) in by and ("route", s) in by]
        lw = sum(by[("lane", s)]["success"] and not by[("route", s)]["success"] for s in both)
        rw = sum(by[("route", s)]["success"] and not by[("lane", s)]["success"] for s in both)
        for g in ("lane", "route"):
            rs = [by[(g, s)] for s in seeds if (g, s) in by]
            print(f"| {m} | {g} | {sum(r['success'] for r in rs)}/{len(rs)} | {sum(r['collision'] > 0 for r in rs)} | {lw} / {rw} |")


if __name__ == "__main__":
    main()
