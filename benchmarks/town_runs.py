"""Closed-loop runs of learned agents over explicit episode seeds, one row per episode and
one per decision: the development-seed measurements of the ensemble study and the
issue-25 figures (``closed_loop.py``'s episode, plus checkpoints, K and the raw tables).

    .venv/bin/python benchmarks/town_runs.py --tasks Town-v0 --first-seed 5000 --trials 40 \\
        --run dim-s0=dim:models/dim-s0.pt --run full-s0=rip-wcm,rip-ma:models/full-s0.pt \\
        --workers 2 --out out/town-dev

``--run LABEL=METHODS:CHECKPOINT[:K[:TRACKER]]`` (repeatable): the agents ``METHODS`` (comma
separated: dim, rip-wcm, rip-ma, cil, ...) with that checkpoint, and for an ensemble its
first K members (default all); ``TRACKER``: ``rip_core.world.control.TrackerConfig``
overrides, ``KEY=VALUE,...`` (e.g. ``dim-gate=dim:dim.pt::min_stop_segments=2``), recorded
in checkpoints.json. Trial i of a task runs on seed FIRST + i for every run, so
runs are paired per seed. ``--history-s 0`` drives with the 4-channel raster (for
checkpoints trained before the motion channel). Each episode goes through
``rip_core.loop.episode.Episode`` with the PID tracker, one torch thread per worker.

Output in ``--out``: ``episodes.jsonl`` (one summary per episode: run, method, task, seed,
success, infractions by kind, distance, mean / max u(y*)), ``steps.csv`` (one row per
decision: run, method, task, seed, step, t, speed, u(y*), driver, infractions of the step)
and ``checkpoints.json`` (each run's checkpoint with its sha256, recipe, data hash and best
validation NLL). Resumable: episodes already in ``episodes.jsonl`` are skipped. Prints a
success table per run and method over every episode in the folder, and with ``--baseline
RUN/METHOD`` the others' success minus that one's, paired per seed (mean +- SE).
"""

from __future__ import annotations

import argparse
import collections
import csv
import json
import os
from pathlib import Path

import numpy as np

from rip_core.bench.publish import sha256


def task_id(name: str) -> str:
    """The registry id of a task: ``Town-v0`` and ``ripdash/Town-v0`` are one task (the
    episode rows store the short name)."""
    return name if name.startswith("ripdash/") else "ripdash/" + name


def parse_run(text: str) -> dict:
    if "=" not in text or ":" not in text.split("=", 1)[1]:
        raise SystemExit(f"--run LABEL=METHODS:CHECKPOINT[:K[:TRACKER]], got {text!r}")
    label, rest = text.split("=", 1)
    parts = rest.split(":")
    methods, ckpt = parts[0].split(","), parts[1]
    K = int(parts[2]) if len(parts) > 2 and parts[2] else None
    if not Path(ckpt).is_file():
        raise SystemExit(f"--run {label}: no such checkpoint {ckpt}")
    tracker = {}
    if len(parts) > 3 and parts[3]:  # TrackerConfig overrides, e.g. min_stop_segments=2
        import dataclasses

        from rip_core.world.control import TrackerConfig

        fields = [f.name for f in dataclasses.fields(TrackerConfig)]
        for item in parts[3].split(","):
            k, _, v = item.partition("=")
            if k not in fields or not v:
                raise SystemExit(f"--run {label}: {item!r} is not KEY=VALUE of a TrackerConfig field ({', '.join(fields)})")
            tracker[k] = json.loads(v)
    return {"label": label, "methods": methods, "checkpoint": ckpt, "K": K, "tracker": tracker}


def job(a: dict) -> dict:
    import torch

    torch.set_num_threads(1)
    from rip_core.agents import AgentSpec, build_agent
    from rip_core.loop.episode import Episode
    from rip_core.world.env import WorldConfig
    from rip_core.world.observe import ObsConfig

    spec = AgentSpec(a["method"], seed=a["seed"], checkpoint=a["checkpoint"], K=a["K"] if a["method"] not in ("dim", "cil") else None)
    agent, tracker = build_agent(spec)
    if tracker is not None and a.get("tracker"):
        from rip_core.world.control import Tracker, TrackerConfig

        tracker = Tracker(TrackerConfig(**a["tracker"]))
    wc = None if a["history_s"] is None else WorldConfig(obs=ObsConfig(history_s=a["history_s"]))
    ep = Episode(a["task"], agent, seed=a["seed"], tracker=tracker, world_config=wc)
    s = ep.run(max_steps=a["max_steps"])
    steps = []
    for r in ep.records:
        if r.decision:
            u = r.plan.u if r.plan is not None else float("nan")
            steps.append([r.step, round(r.t, 2), round(r.speed, 3), None if u is None or not np.isfinite(u) else round(float(u), 5), r.driver, "|".join(r.infractions)])
        elif r.infractions and steps:
            steps[-1][-1] = "|".join(filter(None, [steps[-1][-1], *r.infractions]))
    us = [x[3] for x in steps if x[3] is not None]
    row = {
        "run": a["label"],
        "method": a["method"],
        "task": s["task"],
        "seed": a["seed"],
        "success": bool(s["success"]),
        "infractions": s["infractions"],
        "infractions_by_kind": s["infractions_by_kind"],
        "distance_m": s["distance_m"],
        "route_m": s["route_m"],
        "duration_s": s["duration_s"],
        "progress": s.get("progress"),
        "u_mean": float(np.mean(us)) if us else None,
        "u_max": float(np.max(us)) if us else None,
    }
    return {"row": row, "steps": steps}


def table(rows: list[dict]) -> str:
    by = collections.defaultdict(list)
    for r in rows:
        by[(r["run"], r["method"], r["task"])].append(r)
    out = ["| run | method | task | success | collisions | off-road | infractions/km |", "|---|---|---|---:|---:|---:|---:|"]
    for k in sorted(by):
        v = by[k]
        km = sum(x["distance_m"] for x in v) / 1000
        kind = lambda n: sum(x["infractions_by_kind"].get(n, 0) for x in v)  # noqa: E731
        out.append(f"| {k[0]} | {k[1]} | {k[2]} | {sum(x['success'] for x in v)}/{len(v)} | {kind('collision')} | {kind('offroad')} | {sum(x['infractions'] for x in v) / max(km, 1e-9):.1f} |")
    return "\n".join(out)


def paired(rows: list[dict], baseline: str) -> str:
    """Success of every other (run, method) minus ``baseline`` ("RUN/METHOD"), paired per
    (task, seed) on the seeds both drove: mean +- SE over seeds, seeds better / worse."""
    succ = collections.defaultdict(dict)
    for r in rows:
        succ[f"{r['run']}/{r['method']}"][(r["task"], r["seed"])] = float(r["success"])
    if baseline not in succ:
        raise SystemExit(f"--baseline {baseline!r}: no such RUN/METHOD among {', '.join(sorted(succ))}")
    out = [f"| paired on seeds | minus {baseline} | seeds | better | worse |", "|---|---:|---:|---:|---:|"]
    for k in sorted(succ):
        if k == baseline:
            continue
        keys = sorted(set(succ[k]) & set(succ[baseline]))
        d = np.array([succ[k][x] - succ[baseline][x] for x in keys])
        if len(d) == 0:
            continue
        se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")
        out.append(f"| {k} | {d.mean():+.3f} +- {se:.3f} | {len(d)} | {int((d > 0).sum())} | {int((d < 0).sum())} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", action="append", required=True, type=parse_run, metavar="LABEL=METHODS:CHECKPOINT[:K[:TRACKER]]")
    ap.add_argument("--tasks", default="Town-v0", help="comma-separated task ids (default %(default)s)")
    ap.add_argument("--first-seed", type=int, required=True, help="trial i runs on seed FIRST + i")
    ap.add_argument("--trials", type=int, required=True)
    ap.add_argument("--history-s", type=float, default=None, help="the world's motion-channel look back (0: the 4-channel raster; default: the world's)")
    ap.add_argument("--max-steps", type=int, default=None, help="cap on world steps per episode (default: the task's own end; a capped episode is a pipeline check, not a figure)")
    ap.add_argument("--baseline", default=None, metavar="RUN/METHOD", help="also print every other run's success minus this one's, paired per seed")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", required=True, help="output folder (resumable)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ck_path = out / "checkpoints.json"
    cks = json.loads(ck_path.read_text()) if ck_path.exists() else {}
    for r in args.run:
        import torch

        meta = torch.load(r["checkpoint"], map_location="cpu", weights_only=True)
        summ = meta.get("summary") or {}
        info = {"checkpoint": r["checkpoint"], "sha256": sha256(r["checkpoint"]), "K": r["K"], "kind": meta.get("kind"), "recipe": meta.get("recipe"), "data_hash": meta.get("data_hash"), "best_val": summ.get("best_val"), "best_val_per_member": summ.get("best_val_per_member"), **({"tracker": r["tracker"]} if r["tracker"] else {})}
        if r["label"] in cks and cks[r["label"]].get("tracker", {}) != r["tracker"]:
            raise SystemExit(f"{ck_path}: run {r['label']!r} was measured with tracker settings {cks[r['label']].get('tracker', {})}; use another --out or label")
        if r["label"] in cks and cks[r["label"]]["sha256"] != info["sha256"]:
            raise SystemExit(f"{ck_path}: run {r['label']!r} was measured with another checkpoint (sha256 {cks[r['label']]['sha256'][:12]}); use another --out or label")
        cks[r["label"]] = info
    ck_path.write_text(json.dumps(cks, indent=1) + "\n")
    ep_path, st_path = out / "episodes.jsonl", out / "steps.csv"
    done = set()
    rows = []
    if ep_path.exists():
        for line in ep_path.read_text().splitlines():
            d = json.loads(line)
            rows.append(d)
            done.add((d["run"], d["method"], task_id(d["task"]), d["seed"]))
    tasks = args.tasks.split(",")
    jobs = []
    for t in tasks:
        tid = task_id(t)
        for i in range(args.trials):
            for r in args.run:
                for m in r["methods"]:
                    if (r["label"], m, tid, args.first_seed + i) in done:
                        continue
                    jobs.append({"label": r["label"], "method": m, "task": t, "seed": args.first_seed + i, "checkpoint": r["checkpoint"], "K": r["K"], "tracker": r["tracker"], "history_s": args.history_s, "max_steps": args.max_steps})
    from tqdm import tqdm

    from rip_core.bench.executors import make_executor

    new_file = not st_path.exists()
    with open(st_path, "a", newline="") as fs, open(ep_path, "a") as fe:
        w = csv.writer(fs)
        if new_file:
            w.writerow(["run", "method", "task", "seed", "step", "t", "speed", "u", "driver", "infractions"])
        for res in tqdm(make_executor("process" if args.workers > 1 else "serial", args.workers).run(job, jobs), total=len(jobs), desc="episodes"):
            row = res["row"]
            for s in res["steps"]:
                w.writerow([row["run"], row["method"], row["task"], row["seed"], *s])
            fe.write(json.dumps(row) + "\n")
            fe.flush()
            fs.flush()
            os.fsync(fe.fileno())
            rows.append(row)
    print(table(rows))
    if args.baseline:
        print()
        print(paired(rows, args.baseline))


if __name__ == "__main__":
    main()
