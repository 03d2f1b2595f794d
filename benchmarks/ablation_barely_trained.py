"""Does the learned prior drive? The same planner on Town with a barely trained ensemble
against the shipped one, paired on the same seeds.

Build the barely trained ensemble first (3 members, 2 epochs, 430 training frames, about
5 Town episodes' worth, a seeded random subset of the Town demonstrations):

    .venv/bin/rip train --data /work/data/town-v2 --out /tmp/barely.pt --members 3 --epochs 2 --max-samples 430 --threads 1 --seed 0

then

    .venv/bin/python benchmarks/ablation_barely_trained.py --barely /tmp/barely.pt --trials 5 --goals lane route --workers 2

Each (goal, model) drives rip-wcm on Town-v0 for ``--trials`` full episodes; the seeds
are the benchmark's trial seeds of ``--base-seed`` (default 1000, held out: the report's
base seed is 0), the same for both models. Prints per (goal, model): successes, mean
route progress, mean speed (distance / duration), infractions (collisions, off-road,
lane invasions, wrong way) and the paired per-seed difference shipped - barely in
success, progress and speed (mean +- SE over seeds). ``--out FILE.json`` keeps one row
per episode; ``--from-json FILE.json [...]`` prints the tables of saved files again.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def run_one(args):
    goal, label, ckpt, trial, seed, method, planner_kwargs, max_seconds = args
    from rip_core.bench.runner import Job, run_job

    kw = dict(planner_kwargs, goal=goal)
    res = run_job(Job("Town-v0", method, trial, seed, max_seconds, "gradient", tuple(sorted(kw.items())), ckpt))
    e = res["episode"]
    return {
        "goal": goal, "model": label, "trial": trial, "seed": seed, "status": e["status"], "error": e["error"],
        "success": bool(e["success"]), "progress": e["progress"], "distance_m": e["distance_m"], "duration_s": e["duration_s"],
        "timeout": e["timeout"], **{k: e[k] for k in ("collision", "offroad", "lane_invasion", "wrong_way")},
    }  # fmt: skip


def _pm(x):
    x = np.asarray(x, float)
    se = x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else float("nan")
    return f"{x.mean():+.2f} +- {se:.2f}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--barely", help="the barely trained ensemble checkpoint")
    p.add_argument("--shipped", default=None, help="the reference ensemble (default: the shipped one)")
    p.add_argument("--goals", nargs="+", default=["lane"], choices=["lane", "route", "points"])
    p.add_argument("--method", default="rip-wcm")
    p.add_argument("--trials", type=int, default=5)
    p.add_argument("--base-seed", type=int, default=1000)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--max-seconds", type=float, default=None, help="cut episodes after this many simulated seconds (default: none, full episodes)")
    p.add_argument("--out", default=None)
    p.add_argument("--from-json", nargs="+", default=None, help="print the tables of saved --out files (no driving)")
    a = p.parse_args()
    if a.from_json:
        rows = [r for f in a.from_json for r in json.load(open(f))]
        tables(rows, list(dict.fromkeys(r["goal"] for r in rows)))
        return
    if not a.barely:
        raise SystemExit("--barely CHECKPOINT is required (see the module docstring to build one)")
    from rip_core.bench.executors import make_executor
    from rip_core.bench.runner import trial_seed

    models = [("shipped", a.shipped), ("barely", a.barely)]
    jobs = [(g, lab, ck, k, trial_seed(a.base_seed, "Town-v0", k), a.method, {}, a.max_seconds) for g in a.goals for k in range(a.trials) for lab, ck in models]
    t0 = time.perf_counter()
    order = {(g, lab, k): i for i, (g, lab, _, k, *_) in enumerate(jobs)}
    rows = sorted(make_executor("process" if a.workers > 1 else "serial", a.workers).run(run_one, jobs), key=lambda r: order[(r["goal"], r["model"], r["trial"])])
    for r in rows:
        if r["status"] != "ok":
            print(f"FAILED {r['goal']} {r['model']} t{r['trial']}: {r['error']}")
    print(f"{a.method} on Town-v0, base seed {a.base_seed}, seeds {sorted({r['seed'] for r in rows})}; {time.perf_counter() - t0:.0f} s wall\n")
    tables(rows, a.goals)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(rows, f)


def tables(rows, goals) -> None:
    speed = lambda r: r["distance_m"] / max(r["duration_s"], 1e-9)  # noqa: E731
    print("| goal | model | success | progress (mean) | speed m/s (mean) | collision | offroad | lane invasion | wrong way | timeout |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for g in goals:
        for lab in ("shipped", "barely"):
            rs = [r for r in rows if r["goal"] == g and r["model"] == lab and r["status"] == "ok"]
            if not rs:
                continue
            s = lambda k: sum(int(r[k]) for r in rs)  # noqa: E731
            print(f"| {g} | {lab} | {s('success')}/{len(rs)} | {np.mean([r['progress'] for r in rs]):.2f} | {np.mean([speed(r) for r in rs]):.2f} | {s('collision')} | {s('offroad')} | {s('lane_invasion')} | {s('wrong_way')} | {s('timeout')} |")
    print("\npaired shipped - barely, per seed (mean +- SE over seeds):\n")
    print("| goal | seeds | success | progress | speed m/s |")
    print("|---|---|---|---|---|")
    for g in goals:
        by = {(r["model"], r["seed"]): r for r in rows if r["goal"] == g and r["status"] == "ok"}
        seeds = sorted({sd for (_, sd) in by if ("shipped", sd) in by and ("barely", sd) in by})
        if seeds:
            ds = [float(by[("shipped", sd)]["success"]) - float(by[("barely", sd)]["success"]) for sd in seeds]
            dp = [by[("shipped", sd)]["progress"] - by[("barely", sd)]["progress"] for sd in seeds]
            dv = [speed(by[("shipped", sd)]) - speed(by[("barely", sd)]) for sd in seeds]
            print(f"| {g} | {len(seeds)} | {_pm(ds)} | {_pm(dp)} | {_pm(dv)} |")


if __name__ == "__main__":
    main()
