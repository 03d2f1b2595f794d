"""Closed-loop first look (issue 4): success and infractions of learned agents over
trials on one task per family, with the shipped models (or ``--ensemble/--dim/--cil FILE``) and the default planner.

    .venv/bin/python benchmarks/closed_loop.py --trials 10 --workers 2 --out /tmp/closed_loop.jsonl

Trial i of every task uses seed FIRST + i (``--first-seed``, default 100), the same for
every method. Town training collections use episode seeds ``seed * 100003 + i`` (0-199
for ``--seed 0 --episodes 200``), so report Town on seeds outside them (e.g. 1000). Each
episode runs through ``rip_core.loop.episode.Episode`` with the PID tracker (one torch
thread per worker).
Prints a Markdown table; ``--out`` keeps one JSON summary per episode (appended, so a
rerun with the same file adds rows: delete it first). The full benchmark with errors
and detection scores is ``rip bench`` (issue 5); this is the quick look.
"""

from __future__ import annotations

import argparse
import collections
import json
import numpy as np
from tqdm import tqdm

TASKS = "Town-v0,AbnormalTurns0-v0,BusyTown0-v0,Hills0-v0,Roundabouts0-v0"


def job(a):
    task, agent, seed, checkpoints = a
    import torch

    torch.set_num_threads(1)
    from rip_core.loop.episode import Episode
    from rip_core.agents import AgentSpec, build_agent

    spec = AgentSpec(agent, seed=seed)
    a, tracker = build_agent(AgentSpec(agent, seed=seed, checkpoint=checkpoints.get(spec.model_kind)))
    ep = Episode(task, a, seed=seed, tracker=tracker)
    s = ep.run()
    us = [r.plan.u for r in ep.records if r.decision and r.plan is not None]
    # a direct driver (the autopilot) plans nothing: no u
    s["u_mean"], s["u_max"] = (float(np.mean(us)), float(np.max(us))) if us else (float("nan"), float("nan"))
    return s


def table(rows: list[dict], tasks: list[str]) -> str:
    c = collections.defaultdict(list)
    for d in rows:
        c[(d["task"], d["agent"])].append(d)
    out = ["| task | method | success | infractions/km | collisions | off-road | mean u(y*) | median of max u(y*) |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    short = [t if t.endswith("-v0") else t + "-v0" for t in tasks]
    for k in sorted(c, key=lambda k: (short.index(k[0]) if k[0] in short else 99, k[1])):
        v = c[k]
        km = sum(x["distance_m"] for x in v) / 1000
        kinds = lambda name: sum(x["infractions_by_kind"][name] for x in v)  # noqa: E731
        out.append(
            f"| {k[0]} | {k[1]} | {sum(x['success'] for x in v)}/{len(v)} | {sum(x['infractions'] for x in v) / max(km, 1e-9):.1f} | {kinds('collision')} | {kinds('offroad')} | "
            f"{np.mean([x['u_mean'] for x in v]):.2f} | {np.median([x['u_max'] for x in v]):.1f} |"
        )
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", default=TASKS, help="comma-separated task ids")
    ap.add_argument("--methods", default="dim,rip-wcm")
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=100, help="trial i runs on seed FIRST + i (default %(default)s)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None, help="JSONL file of episode summaries (appended)")
    ap.add_argument("--ensemble", default=None, metavar="FILE", help="ensemble checkpoint of the RIP methods (default: the shipped one)")
    ap.add_argument("--dim", default=None, metavar="FILE", help="DIM checkpoint (default: the shipped one)")
    ap.add_argument("--cil", default=None, metavar="FILE", help="CIL checkpoint (default: the shipped one)")
    args = ap.parse_args()
    tasks, methods = args.tasks.split(","), args.methods.split(",")
    checkpoints = {k: v for k, v in (("ensemble", args.ensemble), ("dim", args.dim), ("cil", args.cil)) if v}
    jobs = [(t, m, args.first_seed + i, checkpoints) for t in tasks for i in range(args.trials) for m in methods]
    from rip_core.bench.executors import make_executor

    rows = []
    # the benchmark's executors: spawned workers on one torch thread each, results as they finish
    for s in tqdm(make_executor("process" if args.workers > 1 else "serial", args.workers).run(job, jobs), total=len(jobs), desc="episodes"):
        rows.append(s)
        if args.out:
            with open(args.out, "a") as f:
                f.write(json.dumps(s) + "\n")
    print(table(rows, tasks))


if __name__ == "__main__":
    main()
