"""AdaRIP's update, compared by measurement: which fine-tune makes the ensemble agree
where it was shown, drive better there, and keep Town.

For every task (by default the even-indexed OOD tasks that calibrate tau; never the odd
ones the adaptation curves report):

1. the autopilot drives the scene (task, seed) for --demo-seconds; its decisions with a
   whole driven horizon, --demos of them evenly spaced, are the demonstrations B;
2. RIP (the shipped ensemble, --agent, --planner) drives the same scene alone, before any
   update: median u(y*) over its decisions, success, infractions, and the share of its
   decisions with u > tau (the ones AdaRIP would hand to the expert);
3. for every candidate update (--candidates, ``name:key=value,...`` overrides of
   ``AdaRIPConfig``): fine-tune a copy on B (and Town replay where the candidate has
   any), measure the Town validation NLL it loses, and drive the same scene again, and
   --heldout further seeds of the task before and after.

Prints one table row per (task, candidate) and the medians over tasks; writes every
episode's per-decision u to --out (JSON). Seeded: the same command gives the same numbers.

    nice -n 5 .venv/bin/python benchmarks/adaptation_update.py --model M --data DATA --out out/update.json
    .venv/bin/python benchmarks/adaptation_update.py --assemble out/update-*.json      # tables of stored runs
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CAL_OOD_TASKS = "AbnormalTurns4-v0,BusyTown2-v0,Hills0-v0,Roundabouts2-v0"  # even indices (tau's calibration tasks)
#: name -> AdaRIPConfig overrides. "paper": each member on its own bootstrap of B and of the replay
CANDIDATES = (
    "paper:demos=bootstrap",
    "paper-noreplay:demos=bootstrap,replay_ratio=0",
    "shared:demos=shared",
    "shared-noreplay:demos=shared,replay_ratio=0",
    "shared-l2sp1-noreplay:demos=shared,replay_ratio=0,l2sp=1",
    "shared-steps120:demos=shared,steps=120",
    "shared-lr1e-3:demos=shared,lr=1e-3",
    "shared-lr1e-4:demos=shared,lr=1e-4",
    "shared-replay0.8:demos=shared,replay_ratio=0.8",
    "decoder:part=decoder",
    "heads:part=heads",
    "encoder:part=encoder",
)


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="adaptation_update.py", description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default=None, help="ensemble checkpoint (default: the shipped one)")
    p.add_argument("--data", default=None, metavar="DIR", help="Town data (rip collect): its train split is the replay, its val split measures the NLL lost; without it, no replay and no NLL")
    p.add_argument("--tasks", default=CAL_OOD_TASKS, help="tasks (default: the even-indexed OOD tasks, %(default)s)")
    p.add_argument("--seed", type=int, default=700000, help="the scene's episode seed (default %(default)s: AdaRIP's adaptation block)")
    p.add_argument("--heldout", type=int, default=0, help="further seeds of each task (seed+1, ...) driven before and after (default %(default)s)")
    p.add_argument("--demo-seconds", type=float, default=25.0, help="simulated seconds the autopilot drives the scene (default %(default)s)")
    p.add_argument("--demos", type=int, default=50, help="demonstrations kept, evenly spaced (default %(default)s)")
    p.add_argument("--max-seconds", type=float, default=40.0, help="cap on each RIP episode (default %(default)s)")
    p.add_argument("--agent", default="rip-wcm")
    p.add_argument("--planner", default="sample", help="the dashboard's planner by default (%(default)s)")
    p.add_argument("--samples-per-member", type=int, default=16)
    p.add_argument("--candidates", default=";".join(CANDIDATES), help="';'-separated name:key=value,... (default: %(default)s)")
    p.add_argument("--steps", type=int, default=None, help="fine-tune steps for every candidate (default: AdaRIPConfig's)")
    p.add_argument("--town-val", type=int, default=512, help="Town validation samples for the NLL (default %(default)s)")
    p.add_argument("--tau", type=float, default=None, help="tau for the 'would query' share (default: DEFAULT_TAUS[planner])")
    p.add_argument("--out", default=None, help="write the raw results (JSON) here")
    p.add_argument("--assemble", nargs="+", default=None, metavar="JSON", help="print the tables of stored runs and exit")
    return p.parse_args(argv)


def _defaults() -> dict:
    """AdaRIPConfig's field defaults: their types say how a candidate's values are read."""
    import dataclasses

    from rip_core.adarip import AdaRIPConfig

    return {f.name: f.default for f in dataclasses.fields(AdaRIPConfig)}


def candidates(text: str) -> list[tuple[str, dict]]:
    """``name:key=value,...;...`` -> [(name, overrides)]: a value stays text where the
    AdaRIPConfig field is text (demos, part), else it is a number."""
    text_fields = {k for k, v in _defaults().items() if isinstance(v, str)}
    out = []
    for part in [c for c in text.split(";") if c.strip()]:
        name, _, kv = part.partition(":")
        over = {}
        for item in [x for x in kv.split(",") if x.strip()]:
            k, _, v = item.partition("=")
            over[k.strip()] = v.strip() if k.strip() in text_fields else float(v)
        out.append((name.strip(), over))
    return out


def drive(make_rip, model, task: str, seed: int, max_seconds: float, tau: float) -> dict:
    import torch

    from rip_core.bench.adaptation import drive_scores

    rip = make_rip()
    rip.model = model
    with torch.no_grad():
        out = drive_scores(rip, task, seed, max_seconds)
    u = np.asarray(out["u"], dtype=np.float64)
    s = out["summary"]
    return {"seed": seed, "u": [round(float(x), 4) for x in u], "u_median": float(np.median(u)) if u.size else float("nan"), "would_query": float(np.mean(u > tau)) if u.size else float("nan"), "success": bool(s["success"]), "infractions": int(s["infractions"]), "progress": float(s["progress"]), "duration_s": float(s["duration_s"])}


def shown_u(make_rip, model, obs) -> float:
    """Median u(y*) of RIP's plans replanned at the demonstrations' own states (offline)."""
    import torch

    rip = make_rip()
    rip.model = model
    rip.reset()
    with torch.no_grad():
        return float(np.median([rip.plan(o).u for o in obs]))


def demonstrations(task: str, seed: int, seconds: float, n: int):
    """The autopilot's drive of the scene -> (observations, labels [n, T, 2])."""
    from rip_core.loop.episode import Episode, EpisodeConfig
    from rip_core.world.expert import Autopilot

    ep = Episode(task, Autopilot(), seed=seed, config=EpisodeConfig(record_observations=True))
    ep.run(max_steps=int(round(seconds * ep.world.config.sim_hz)))
    keep, y = ep.driven_plans()
    pick = np.unique(np.linspace(0, len(keep) - 1, num=min(n, len(keep))).round().astype(int))
    return [ep.observations[keep[j]] for j in pick], y[pick]


def run(args) -> dict:
    import torch

    from rip_core.adarip import DEFAULT_TAUS, AdaRIPAgent, AdaRIPConfig
    from rip_core.learn.checkpoint import default_checkpoint, load_model
    from rip_core.learn.train import evaluate, to_tensors
    from rip_core.plan.agent import make_agent

    torch.set_num_threads(1)
    path = args.model or str(default_checkpoint("ensemble"))
    loaded = load_model(path)
    tau = args.tau if args.tau is not None else DEFAULT_TAUS.get(args.planner, DEFAULT_TAUS["gradient"])
    kw = {"samples_per_member": args.samples_per_member} if args.planner in ("sample", "hybrid") else {}

    def make_rip():
        return make_agent(args.agent, loaded, planner=args.planner, seed=0, **kw)

    replay = town_val = None
    if args.data:
        from rip_core.bench.adaptation import load_replay
        from rip_core.learn.data import load_demonstrations

        replay = load_replay(args.data, AdaRIPConfig().replay_pool, seed=0)
        va = load_demonstrations(args.data, "val")
        idx = np.sort(np.random.default_rng([0, 77]).choice(len(va), size=min(args.town_val, len(va)), replace=False))
        town_val = to_tensors(va, loaded.normaliser, idx)

    def town_nll(model) -> float | None:
        return None if town_val is None else float(np.mean(evaluate("ensemble", model, town_val)))

    from rip_core.world.tasks import task_ids

    res = {"meta": {"model": path, "agent": args.agent, "planner": args.planner, "tau": tau, "seed": args.seed, "heldout": args.heldout, "demo_seconds": args.demo_seconds, "demos": args.demos, "max_seconds": args.max_seconds, "data": args.data, "town_val": None if town_val is None else len(town_val), "argv": sys.argv[1:]}, "tasks": {}}
    nll0 = town_nll(loaded.model)
    res["meta"]["town_nll_before"] = nll0
    scene_seeds = [args.seed + i for i in range(1 + args.heldout)]
    for task in task_ids(args.tasks):
        t0 = time.time()
        obs, y = demonstrations(task, args.seed, args.demo_seconds, args.demos)
        before = [drive(make_rip, loaded.model, task, s, args.max_seconds, tau) for s in scene_seeds]
        entry = {"n_demos": len(y), "before": before, "shown_u_before": shown_u(make_rip, loaded.model, obs), "after": {}}
        print(f"{task}: {len(y)} demonstrations; before: median u {before[0]['u_median']:.3g}, success {before[0]['success']} ({time.time() - t0:.0f} s)", flush=True)
        defaults = _defaults()
        for name, over in candidates(args.candidates):
            t1 = time.time()
            cfg_kw = {"update": "manual", "seed": 0, **{k: (int(v) if type(defaults.get(k)) is int else v) for k, v in over.items()}}  # steps, batch_size: whole numbers
            if args.steps is not None:
                cfg_kw["steps"] = args.steps
            cfg = AdaRIPConfig(**cfg_kw)
            ada = AdaRIPAgent(make_rip(), config=cfg, replay=replay if cfg.replay_ratio > 0 else None)
            for o, yy in zip(obs, y):
                ada.add_demonstration(o, yy)
            ada.update()
            model = ada.rip.model
            after = [drive(make_rip, model, task, s, args.max_seconds, tau) for s in scene_seeds]
            nll1 = town_nll(model)
            entry["after"][name] = {"config": over, "shown_u": shown_u(make_rip, model, obs), "town_nll": nll1, "town_nll_lost": None if nll1 is None else nll1 - nll0, "episodes": after, "update": ada.versions[-1]}
            a = after[0]
            lost = "-" if nll1 is None else f"{nll1 - nll0:+.2f}"
            print(f"  {name}: median u {a['u_median']:.3g} (before {before[0]['u_median']:.3g}), at the shown states {entry['after'][name]['shown_u']:.3g} (before {entry['shown_u_before']:.3g}), success {a['success']}, would query {a['would_query']:.2f}, Town NLL lost {lost} ({time.time() - t1:.0f} s)", flush=True)
        res["tasks"][task] = entry
        if args.out:
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            Path(args.out).write_text(json.dumps(res, indent=1))
    return res


def table(runs: list[dict]) -> str:
    """The markdown tables: one row per (task, candidate), then per candidate over tasks."""
    lines = ["| task | candidate | demos | median u before | median u after | after / before | success before -> after (route progress) | would query after | Town NLL lost | held-out median u after / before | u at the shown states after / before |", "|---|---|---:|---:|---:|---:|---|---:|---:|---:|---:|"]
    per: dict[str, dict[str, list]] = {}
    for r in runs:
        for task, e in r["tasks"].items():
            b = e["before"]
            for name, a in e["after"].items():
                ep = a["episodes"]
                ratio = ep[0]["u_median"] / b[0]["u_median"]
                ho = [x["u_median"] / y["u_median"] for x, y in zip(ep[1:], b[1:])]
                lost = a["town_nll_lost"]
                shown = a["shown_u"] / e["shown_u_before"]
                d = per.setdefault(name, {"ratio": [], "lost": [], "succ": [], "succ0": [], "ho": [], "shown": []})
                d["shown"].append(shown)
                d["ratio"].append(ratio)
                d["succ"].append(ep[0]["success"])
                d["succ0"].append(b[0]["success"])
                d["ho"] += ho
                if lost is not None:
                    d["lost"].append(lost)
                lines.append(f"| {task.split('/')[-1]} | {name} | {e['n_demos']} | {b[0]['u_median']:.3g} | {ep[0]['u_median']:.3g} | {ratio:.2f} | {int(b[0]['success'])} -> {int(ep[0]['success'])} ({b[0]['progress']:.2f} -> {ep[0]['progress']:.2f}) | {ep[0]['would_query']:.2f} | {'-' if lost is None else f'{lost:+.2f}'} | {'-' if not ho else f'{np.median(ho):.2f}'} | {shown:.2f} |")
    lines += ["", "| candidate | tasks | median of after / before (adapted scene) | max after / before | successes before -> after | median Town NLL lost | held-out median after / before | u at the shown states, median after / before |", "|---|---:|---:|---:|---|---:|---:|---:|"]
    for name, d in per.items():
        lost = f"{np.median(d['lost']):+.2f}" if d["lost"] else "-"
        ho = f"{np.median(d['ho']):.2f}" if d["ho"] else "-"
        lines.append(f"| {name} | {len(d['ratio'])} | {np.median(d['ratio']):.2f} | {np.max(d['ratio']):.2f} | {sum(d['succ0'])} -> {sum(d['succ'])} | {lost} | {ho} | {np.median(d['shown']):.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parse(argv)
    if args.assemble:
        print(table([json.loads(Path(p).read_text()) for p in args.assemble]))
        return 0
    res = run(args)
    print(table([res]))
    if args.out:
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
