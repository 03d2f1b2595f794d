"""Planning time per decision of every planner at K=5 (Filos et al. 2020, Sec. 3.3 and
the Appendix "Online planning with a trajectory library").

    .venv/bin/python benchmarks/bench_planning.py --decisions 50 --threads 2

Observations are real: the autopilot drives a Town-v0 episode through
``rip_core.loop.episode.Episode`` with ``record_observations=True``; the trajectory
library is K-means (k=64) over the autopilot's driven plans from other Town seeds.
Every planner plans on the same observations, round-robin per observation (so
machine-load drift hits all rows alike); times are ``agent.plan`` wall ms, encode
included, after a warm-up. Rows:

* ``gradient``      the default planner (batched over K and over N restarts)
* ``gradient-ref``  REFERENCE in the authors' structure: the same GradientPlanner, but
                    the model is a Python loop over K separate ``ImitativeModel`` members
                    (``EnsembleImitativeModel.member(k)``), each encoded and scored
                    separately, log-likelihoods stacked into [K, N]
* ``gradient-30``   the paper-sized optimisation (30 Adam steps)
* ``sample``        sample-and-score, 16 samples per member (80 plans)
* ``library``       Eq. (RIP-Ty), 64 K-means centroids
* ``hybrid``        library + 2 samples/member scored, top 8 refined by 8 Adam steps

Ratios: reference / batched (target >= 5x) and gradient / library (paper: 20x).
``--checkpoint FILE`` plans with a trained ensemble (``rip_core.learn.train``, read by ``rip_core.learn.checkpoint``),
else a randomly initialised ``EnsembleImitativeModel(ModelConfig(ensemble_size=5))``.
``--out FILE.json`` keeps the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch


class LoopEnsemble:
    """REFERENCE ONLY: the authors' structure, a Python loop over K separate models.

    Presents the planning interface of ``EnsembleImitativeModel`` (``encode``,
    ``loglik_from_context -> [K, N]``, ``sample_from_context -> [K, 1, n, T, 2]``) so the
    very same planner runs on it; every call loops over the members.
    """

    def __init__(self, ensemble) -> None:
        self.members = [ensemble.member(k).eval() for k in range(ensemble.num_members)]
        self.num_members = len(self.members)
        self.config = ensemble.config

    def parameters(self):
        return self.members[0].parameters()

    def encode(self, raster, ego):
        return [m.encode(raster, ego) for m in self.members]

    def loglik_from_context(self, ctxs, y):
        return torch.cat([m.loglik_from_context(c, y) for m, c in zip(self.members, ctxs)], 0)  # [K, N]

    def sample_from_context(self, ctxs, n, generator=None):
        return torch.stack([m.sample_from_context(c, n, generator) for m, c in zip(self.members, ctxs)])  # [K, 1, n, T, 2]


def load_model(checkpoint: str | None):
    """-> (ensemble model, ego_norm, description)."""
    from rip_core.learn.models import EnsembleImitativeModel, ModelConfig

    if checkpoint:
        from rip_core.learn import checkpoint as ckpt

        model, meta = ckpt.load_checkpoint(checkpoint)
        norm = meta.get("normalisation") or {}
        ego_norm = (np.asarray(norm["ego_mean"]), np.asarray(norm["ego_std"])) if "ego_mean" in norm else None
        return model.eval(), ego_norm, f"checkpoint {checkpoint} ({meta.get('kind')}, K={model.num_members})"
    model = EnsembleImitativeModel(ModelConfig(ensemble_size=5), seed=0).eval()
    return model, None, "random init EnsembleImitativeModel(ModelConfig(ensemble_size=5), seed=0)"


def town_observations(n: int, seed: int, task: str):
    """>= n decision observations from autopilot episodes of ``task`` (seeds seed, seed+1, ...)."""
    from rip_core.loop.episode import Episode, EpisodeConfig
    from rip_core.world.expert import Autopilot

    obs, s = [], seed
    while len(obs) < n:
        ep = Episode(task, Autopilot(), seed=s, config=EpisodeConfig(record_observations=True))
        ep.run()
        obs.extend(ep.observations)
        s += 1
    return obs[:n]


def expert_plans(seeds, task: str) -> np.ndarray:
    """The autopilot's driven plans ``[M, T, 2]`` over episodes with these seeds."""
    from rip_core.loop.episode import Episode
    from rip_core.world.expert import Autopilot

    out = []
    for s in seeds:
        ep = Episode(task, Autopilot(), seed=s)
        ep.run()
        out.append(ep.driven_plans()[1])
    return np.concatenate(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--decisions", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads (2 = '2 cores')")
    ap.add_argument("--task", default="Town-v0")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--library-seeds", type=int, default=6, help="autopilot episodes whose plans build the library")
    ap.add_argument("--operator", default="wcm")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from rip_core.plan.agent import RIPAgent
    from rip_core.plan.planners import GradientPlanner, HybridPlanner, LibraryPlanner, SampleScorePlanner

    model, ego_norm, what = load_model(args.checkpoint)
    K = model.num_members
    t0 = time.time()
    observations = town_observations(args.decisions + args.warmup, args.seed, args.task)
    plans = expert_plans(range(args.seed + 100, args.seed + 100 + args.library_seeds), args.task)
    library = LibraryPlanner.fit(plans, k=64, seed=0)
    setup_s = time.time() - t0

    reference = LoopEnsemble(model)
    rows = {
        "gradient": RIPAgent(model, args.operator, GradientPlanner(), ego_norm=ego_norm),
        "gradient-ref": RIPAgent(reference, args.operator, GradientPlanner(), ego_norm=ego_norm),
        "gradient-30": RIPAgent(model, args.operator, GradientPlanner(steps=30), ego_norm=ego_norm),
        "gradient-30-ref": RIPAgent(reference, args.operator, GradientPlanner(steps=30), ego_norm=ego_norm),
        "sample": RIPAgent(model, args.operator, SampleScorePlanner(), ego_norm=ego_norm),
        "library": RIPAgent(model, args.operator, library, ego_norm=ego_norm),
        "hybrid": RIPAgent(model, args.operator, HybridPlanner(library=library), ego_norm=ego_norm),
    }
    for agent in rows.values():
        agent.reset()
    times: dict[str, list[float]] = {k: [] for k in rows}
    cpu: dict[str, list[float]] = {k: [] for k in rows}  # CPU ms of this thread: robust to other processes' load
    stages: dict[str, dict[str, list[float]]] = {k: {} for k in rows}
    ncand: dict[str, int] = {}
    max_ll_diff = 0.0
    load0 = os.getloadavg()[0]
    for i, obs in enumerate(observations):
        for name, agent in rows.items():  # round-robin: the same load for every row
            t, c = time.perf_counter(), time.thread_time()
            res = agent.plan(obs)
            ms, cms = (time.perf_counter() - t) * 1000.0, (time.thread_time() - c) * 1000.0
            if i >= args.warmup:
                times[name].append(ms)
                cpu[name].append(cms)
                for k, v in res.timings.items():
                    stages[name].setdefault(k, []).append(v)
            ncand[name] = res.num_candidates
            if name == "gradient" and i < args.warmup + 5:
                # the reference computes the same log-likelihoods (same members, same plans)
                from rip_core.plan.planners import encode_observation

                y = torch.as_tensor(res.candidates)
                with torch.no_grad():
                    ll_ref = reference.loglik_from_context(encode_observation(reference, obs, ego_norm), y).numpy()
                max_ll_diff = max(max_ll_diff, float(np.abs(ll_ref - res.loglik).max()))
    load1 = os.getloadavg()[0]

    med = {k: float(np.median(v)) for k, v in times.items()}
    p90 = {k: float(np.percentile(v, 90)) for k, v in times.items()}
    cmed = {k: float(np.median(v)) for k, v in cpu.items()}
    cp90 = {k: float(np.percentile(v, 90)) for k, v in cpu.items()}
    print(f"# {what}; K={K}; operator {args.operator}; torch threads {args.threads}; cpus {os.cpu_count()}; "
          f"load avg {load0:.1f}->{load1:.1f}; {args.decisions} decisions on {args.task} seed {args.seed}; "
          f"library from {len(plans)} autopilot plans; setup {setup_s:.1f} s")
    print(f"# reference vs batched log q_k max |diff| = {max_ll_diff:.2e} nats")
    print("# wall = agent.plan wall time; cpu = CPU time of the planning thread (what wall would be on an idle")
    print("# machine with 1 intra-op thread); encode/search = wall ms of the two stages (medians)")
    print(f"{'planner':16s} {'N':>4s} {'wall med':>9s} {'wall p90':>9s} {'cpu med':>8s} {'cpu p90':>8s} {'encode':>7s} {'search':>7s} {'vs gradient (wall/cpu)':>23s}")
    for k in rows:
        st = stages[k]
        search = st.get("plan_ms", [0.0])
        print(f"{k:16s} {ncand[k]:4d} {med[k]:9.1f} {p90[k]:9.1f} {cmed[k]:8.1f} {cp90[k]:8.1f} {np.median(st['encode_ms']):7.1f} "
              f"{np.median(search):7.1f} {med[k] / med['gradient']:11.2f}x {cmed[k] / cmed['gradient']:8.2f}x")
    pairs = {
        "reference / batched (gradient, default steps)": ("gradient-ref", "gradient"),
        "reference / batched (gradient, 30 steps)": ("gradient-30-ref", "gradient-30"),
        "gradient / library (default steps)": ("gradient", "library"),
        "gradient-30 / library": ("gradient-30", "library"),
        "gradient / hybrid": ("gradient", "hybrid"),
    }
    ratios = {}
    print(f"{'ratio':48s} {'wall':>7s} {'cpu':>7s}")
    for k, (a, b) in pairs.items():
        ratios[k] = {"wall": med[a] / med[b], "cpu": cmed[a] / cmed[b]}
        print(f"{k:48s} {ratios[k]['wall']:6.1f}x {ratios[k]['cpu']:6.1f}x")
    ok = med["gradient"] <= 50.0
    print(f"default planner (gradient): wall median {med['gradient']:.1f} ms ({'within' if ok else 'OVER'} the 50 ms budget), "
          f"cpu median {cmed['gradient']:.1f} ms ({'within' if cmed['gradient'] <= 50.0 else 'OVER'})")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"model": what, "threads": args.threads, "load": [load0, load1], "median_ms": med, "p90_ms": p90, "cpu_median_ms": cmed, "cpu_p90_ms": cp90,
                       "candidates": ncand, "ratios": ratios, "max_ll_diff": max_ll_diff}, f, indent=1)


if __name__ == "__main__":
    main()
