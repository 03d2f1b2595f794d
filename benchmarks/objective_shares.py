"""Who decides, the goal term or the learned prior? Per family, over rip-wcm's decisions:

* ``op_disagree``: the share of decisions where single, BCM, MA and WCM, each maximising
  its own prior plus the same goal term over the same final candidates, do not all pick
  the same plan (the operator matters);
* ``goal_argmax``: the share where the goal term alone picks y* (the goal decides);
* the episodes that reached the goal within the cut, the infractions (all kinds) and
  the number of decisions.

Shares pool the decisions of a family; the +- is the standard error over episodes of
the per-episode share.

Both goal likelihoods run on the same seeds (a paired comparison):

    .venv/bin/python benchmarks/objective_shares.py --goals route lane --trials 1 --base-seed 1000 --workers 2

Seeds are the benchmark's trial seeds (``rip_core.bench.runner.trial_seed``) of
``--base-seed`` (default 1000: held out, the report's default base seed is 0). Each
episode is cut at ``--max-seconds`` simulated seconds (the shares are per decision).
``--out FILE.json`` keeps one row per episode; ``--from-json FILE.json`` prints the
table of such a file again without driving. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

#: two tasks per family (Town is one task with a random route per seed: two trials of it)
DEFAULT_TASKS = ("Town-v0", "AbnormalTurns1-v0", "AbnormalTurns4-v0", "BusyTown1-v0", "BusyTown4-v0", "Hills1-v0", "Hills2-v0", "Roundabouts1-v0", "Roundabouts3-v0")


def run_one(args):
    task, goal, trial, seed, cfg = args
    from rip_core.bench.runner import Job, run_job
    from rip_core.world.tasks import get_task

    kw = dict(cfg["planner_kwargs"], goal=goal)
    job = Job(task, cfg["method"], trial, seed, cfg["max_seconds"], cfg["planner"], tuple(sorted(kw.items())), cfg["checkpoint"])
    t0 = time.perf_counter()
    res = run_job(job)
    st, e = res["steps"], res["episode"]
    dec = np.array(st["decision"], bool)
    pick = lambda c: [v for v, d in zip(st[c], dec) if d]  # noqa: E731
    return {
        "task": task, "family": get_task(task).family, "goal": goal, "trial": trial, "seed": seed,
        "status": e["status"], "error": e["error"], "success": bool(e["success"]), "infractions": e["infractions"],
        "decisions": int(dec.sum()),
        "op_disagree": [bool(v) for v in pick("op_disagree") if v is not None],
        "goal_argmax_is_choice": [bool(v) for v in pick("goal_argmax_is_choice") if v is not None],
        "goal_term": [float(v) for v in pick("goal_term") if v is not None],
        "prior_term": [float(v) for v in pick("prior_term") if v is not None],
        "wall_s": time.perf_counter() - t0,
    }  # fmt: skip


def table(rows, goals):
    fams = list(dict.fromkeys(r["family"] for r in rows))
    out = ["| family | goal | episodes | decisions | op_disagree | goal_argmax = y* | reached goal | infractions |", "|---|---|---|---|---|---|---|---|"]
    for fam in fams + ["all"]:
        for g in goals:
            rs = [r for r in rows if r["goal"] == g and (fam == "all" or r["family"] == fam) and r["status"] == "ok"]
            if not rs:
                continue
            n_dec = sum(len(r["op_disagree"]) for r in rs)
            # episode-level spread of the per-episode shares (the unit that varies)
            def share(key):
                per = [np.mean(r[key]) for r in rs if len(r[key])]
                se = np.std(per, ddof=1) / np.sqrt(len(per)) if len(per) > 1 else float("nan")
                return f"{100 * np.mean(np.concatenate([r[key] for r in rs])):.0f} % (+- {100 * se:.0f})"

            succ = sum(r["success"] for r in rs)
            inf = sum(int(r["infractions"] or 0) for r in rs)
            out.append(f"| {fam} | {g} | {len(rs)} | {n_dec} | {share('op_disagree')} | {share('goal_argmax_is_choice')} | {succ}/{len(rs)} | {inf} |")
    return "\n".join(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    p.add_argument("--goals", nargs="+", default=["route", "lane"], choices=["lane", "route", "points"])
    p.add_argument("--method", default="rip-wcm")
    p.add_argument("--trials", type=int, default=1)
    p.add_argument("--base-seed", type=int, default=1000, help="trial seeds of this base seed (default 1000; the report's is 0)")
    p.add_argument("--max-seconds", type=float, default=30.0)
    p.add_argument("--planner", default="gradient")
    p.add_argument("--planner-opt", action="append", default=[], metavar="KEY=VALUE", help="planner option (e.g. reach=16), repeatable")
    p.add_argument("--checkpoint", default=None, help="ensemble checkpoint (default: the shipped one)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--out", default=None, help="per-episode rows as JSON")
    p.add_argument("--from-json", default=None, help="print the table of a saved --out file (no driving)")
    a = p.parse_args()
    if a.from_json:
        with open(a.from_json) as f:
            rows = json.load(f)
        print(table(rows, list(dict.fromkeys(r["goal"] for r in rows))))
        return
    from rip_core.bench.runner import trial_seed

    kw = {}
    for o in a.planner_opt:
        k, _, v = o.partition("=")
        try:
            kw[k] = float(v) if k not in ("goal",) else v
        except ValueError:
            raise SystemExit(f"--planner-opt {o}: KEY=NUMBER expected") from None
    cfg = {"method": a.method, "max_seconds": a.max_seconds, "planner": a.planner, "planner_kwargs": kw, "checkpoint": a.checkpoint}
    jobs = [(t, g, k, trial_seed(a.base_seed, t, k), cfg) for k in range(a.trials) for t in a.tasks for g in a.goals]
    t0 = time.perf_counter()
    from rip_core.bench.executors import make_executor

    order = {(t, g, k): i for i, (t, g, k, _, _) in enumerate(jobs)}
    rows = sorted(make_executor("process" if a.workers > 1 else "serial", a.workers).run(run_one, jobs), key=lambda r: order[(r["task"], r["goal"], r["trial"])])
    bad = [r for r in rows if r["status"] != "ok"]
    for r in bad:
        print(f"FAILED {r['task']} {r['goal']} t{r['trial']}: {r['error']}")
    print(f"{a.method}, base seed {a.base_seed}, {a.trials} trial(s), max {a.max_seconds:g} s, planner {a.planner} {kw or ''}; {time.perf_counter() - t0:.0f} s wall\n")
    print(table(rows, a.goals))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(rows, f)


if __name__ == "__main__":
    main()
