"""How closely the PID Tracker executes plans (Assumption 2, "inverse dynamics").

    .venv/bin/python benchmarks/bench_tracker.py --seeds 10
    .venv/bin/python benchmarks/bench_tracker.py --quick

Part 1, open loop (``rip_core.bench.tracking.tracking_error``): the autopilot drives
each seed through ``Episode``; at every ``--every``-th decision step (default 5, i.e.
every 1 s) the world is deep-copied, and afterwards, in each copy, the Tracker
follows the expert's own driven plan y for that step (T=8 points, 0.5 s apart,
4 s) while traffic in the copy reacts as it would. Executed positions at the
plan's time stamps against y: ADE (mean over T), FDE (at 4 s) and the error at
1 s, in metres, as mean / median / p90 over samples. Town-v0 on ``--seeds`` seeds
(default 10), and one task of each OOD family on ``--ood-seeds`` (default 3):
AbnormalTurns0, BusyTown0, Hills1, Roundabouts1. ``inf`` counts infractions the
tracked ego committed in the copies.

Part 2, closed loop: the plan->tracker expert (``expert_plan_agent``: at every
decision it rolls a copy of the world 4 s ahead with the autopilot driving and
returns that plan; ``Episode`` executes it with the Tracker) against the direct
autopilot, on Town seeds 0..``--closed-seeds``-1 (default 5) and seed 0 of each
OOD task above: success, infractions, episode duration, wall time.

``--quick``: 3 Town seeds, 1 seed per OOD task, 2 closed-loop Town seeds, no OOD
closed loop (about a minute). ``--out FILE.json`` keeps the numbers.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from rip_core.loop.episode import Episode
from rip_core.bench.tracking import expert_plan_agent, tracking_error
from rip_core.world.control import Tracker, TrackerConfig
from rip_core.world.expert import Autopilot

OOD = ("AbnormalTurns0-v0", "BusyTown0-v0", "Hills1-v0", "Roundabouts1-v0")


def _fmt(st: dict) -> str:
    return f"{st['mean']:.3f} | {st['median']:.3f} | {st['p90']:.3f}"


def open_loop(tasks_seeds, every: int, cfg: TrackerConfig) -> list[dict]:
    rows = []
    print("| task | seeds | samples | ADE mean | ADE median | ADE p90 | FDE mean | FDE median | FDE p90 | 1 s mean | 1 s median | 1 s p90 | inf | max ADE | wall s |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for task, seeds in tasks_seeds:
        t0 = time.time()
        r = tracking_error(task, seeds, every=every, tracker_config=cfg)
        wall = time.time() - t0
        worst = float(np.max(r["per_sample"]["ade"])) if r["n"] else float("nan")
        print(f"| {task} | {len(seeds)} | {r['n']} | {_fmt(r['ade'])} | {_fmt(r['fde'])} | {_fmt(r['err_1s'])} | {r['infractions']} | {worst:.2f} | {wall:.0f} |", flush=True)
        rows.append({k: r[k] for k in ("task", "n", "ade", "fde", "err_1s", "infractions")} | {"seeds": list(seeds), "max_ade": worst, "wall_s": wall})
    return rows


def closed_loop(tasks_seeds, cfg: TrackerConfig) -> list[dict]:
    rows = []
    print("| task | seed | agent | success | infractions | duration s | progress | wall s |")
    print("|---|---:|---|---|---:|---:|---:|---:|")
    for task, seeds in tasks_seeds:
        for seed in seeds:
            for name in ("autopilot", "autopilot-plan"):
                t0 = time.time()
                if name == "autopilot":
                    ep = Episode(task, Autopilot(), seed=seed)
                else:
                    ep = Episode(task, expert_plan_agent(), seed=seed, tracker=Tracker(cfg))
                s = ep.run()
                wall = time.time() - t0
                print(f"| {task} | {seed} | {name} | {s['success']} | {s['infractions']} | {s['duration_s']:.1f} | {s['progress']:.3f} | {wall:.1f} |", flush=True)
                rows.append({"task": task, "seed": seed, "agent": name, "success": s["success"], "infractions": s["infractions"], "duration_s": s["duration_s"], "wall_s": wall})
    print()
    for name in ("autopilot", "autopilot-plan"):
        rr = [r for r in rows if r["agent"] == name]
        print(f"{name:>15}: success {sum(r['success'] for r in rr)}/{len(rr)}, infractions {sum(r['infractions'] for r in rr)}")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=10, help="Town seeds for the open-loop table")
    ap.add_argument("--ood-seeds", type=int, default=3, help="seeds per OOD task (0: no OOD task, open or closed loop)")
    ap.add_argument("--closed-seeds", type=int, default=5, help="Town seeds for the closed-loop check")
    ap.add_argument("--every", type=int, default=5, help="sample every N-th decision step")
    ap.add_argument("--quick", action="store_true", help="3 Town seeds, 1 per OOD task, 2 closed-loop seeds")
    ap.add_argument("--out", default=None, help="write the numbers to this JSON file")
    a = ap.parse_args()
    if a.quick:
        a.seeds, a.ood_seeds, a.closed_seeds = 3, 1, 2
    cfg = TrackerConfig()
    print(f"TrackerConfig: {cfg}\n")
    print("## Open loop: expert plans executed by the tracker (metres)\n")
    t0 = time.time()
    opened = open_loop([("Town-v0", list(range(a.seeds)))] + [(t, list(range(a.ood_seeds))) for t in OOD if a.ood_seeds], a.every, cfg)
    print("\n## Closed loop: plan->tracker expert vs direct autopilot\n")
    closed_tasks = [("Town-v0", list(range(a.closed_seeds)))] + ([] if a.quick or not a.ood_seeds else [(t, [0]) for t in OOD])
    closed = closed_loop(closed_tasks, cfg)
    print(f"\ntotal wall {time.time() - t0:.0f} s")
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"config": cfg.__dict__, "open_loop": opened, "closed_loop": closed}, f, indent=1, default=float)


if __name__ == "__main__":
    main()
