"""How often the autopilot has a leader: the share of decisions (5 Hz) with a car ahead
in the ego's route corridor within 15 m (bumper gap), per CARNOVEL-HE family.

    .venv/bin/python benchmarks/leader_share.py --town-seeds 100 --trials 3 --workers 2

Town episodes use seeds 0..town_seeds-1; each OOD task runs trials 0..trials-1 (seed =
trial, as in the benchmark). The leader test is ``World.leader`` (the route driver's
corridor test: within 2.2 m of the route, not oncoming). Prints a Markdown table: the
share within 15 m and within 10 m (decision-weighted, with the spread over episodes),
the share of episodes that ever follow within 15 m, and the autopilot's mean speed
while a leader is within 10 m; ``--out FILE.json`` keeps one row per episode.
"""

from __future__ import annotations

import argparse
import json
import numpy as np
from tqdm import tqdm


def run_one(job):
    task, seed = job
    from rip_core.loop.episode import Episode
    from rip_core.world.expert import Autopilot

    ep = Episode(task, Autopilot(), seed=seed)
    n = n15 = n10 = 0
    v10 = []
    while not ep.done:
        if ep.step_index % ep.every == 0:
            n += 1
            lead = ep.world.leader(15.0)
            if lead is not None:
                n15 += 1
                if lead[0] <= 10.0:
                    n10 += 1
                    v10.append(float(ep.world.ego.speed))
        ep.step()
    s = ep.summary()
    return {"task": s["task"], "job_task": task, "seed": seed, "decisions": n, "lead15": n15, "lead10": n10, "speed_lead10": v10, "success": s["success"], "infractions": s["infractions"]}


def table(rows: list[dict]) -> str:
    from rip_core.world.tasks import FAMILIES, TASKS

    fam: dict[str, list] = {f: [] for f in FAMILIES}
    for r in rows:
        fam[TASKS[f"ripdash/{r['task']}"].family].append(r)
    out = [
        "| family | episodes | decisions | leader <= 15 m | leader <= 10 m | per-episode share <= 15 m (mean +- sd) | episodes ever following | speed with leader <= 10 m | autopilot success |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for f, rs in fam.items():
        if not rs:
            continue
        n = sum(r["decisions"] for r in rs)
        per = np.array([r["lead15"] / max(r["decisions"], 1) for r in rs])
        v = [x for r in rs for x in r["speed_lead10"]]
        vs = f"{np.mean(v):.1f} m/s" if v else "-"
        out.append(
            f"| {f} | {len(rs)} | {n} | {100 * sum(r['lead15'] for r in rs) / n:.1f} % | {100 * sum(r['lead10'] for r in rs) / n:.1f} % | "
            f"{100 * per.mean():.1f} +- {100 * per.std(ddof=1) if len(per) > 1 else 0:.1f} % | {sum(r['lead15'] > 0 for r in rs)}/{len(rs)} | {vs} | {sum(r['success'] for r in rs)}/{len(rs)} |"
        )
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--town-seeds", type=int, default=100, help="Town episodes (seeds 0..N-1)")
    ap.add_argument("--seed-offset", type=int, default=0, help="add this to every seed (tuning runs use seeds the report does not)")
    ap.add_argument("--trials", type=int, default=3, help="trials per OOD task (seeds 0..N-1); 0 skips the OOD families")
    ap.add_argument("--families", default="all", help="'all' or a comma list of families")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None, help="write per-episode rows as JSON")
    args = ap.parse_args()
    from rip_core.world.tasks import FAMILIES, TASKS

    fams = FAMILIES if args.families == "all" else tuple(f.strip() for f in args.families.split(","))
    bad = [f for f in fams if f not in FAMILIES]
    if bad or args.town_seeds < 0 or args.trials < 0:
        ap.error(f"unknown family {bad[0]!r} (one of {', '.join(FAMILIES)})" if bad else "--town-seeds and --trials must be >= 0")
    o = args.seed_offset
    jobs = []
    if "Town" in fams:
        jobs += [("Town-v0", o + k) for k in range(args.town_seeds)]
    for t in TASKS.values():
        if t.family != "Town" and t.family in fams:
            jobs += [(t.short_id, o + k) for k in range(args.trials)]
    if not jobs:
        ap.error("nothing to run: raise --town-seeds or --trials")
    from rip_core.bench.executors import make_executor

    rows = list(tqdm(make_executor("process" if args.workers > 1 else "serial", args.workers).run(run_one, jobs), total=len(jobs), desc="episodes"))
    order = {job: i for i, job in enumerate(jobs)}
    rows.sort(key=lambda r: order.get((r["job_task"], r["seed"]), len(order)))  # job order, whatever order they finished in
    print(table(rows))
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(rows, fh)


if __name__ == "__main__":
    main()
