"""Planning cost per decision of every planner, measured the way the product runs
(Filos et al. 2020, Sec. 3.3 and the Appendix "Online planning with a trajectory library").

    .venv/bin/python benchmarks/bench_planning.py --decisions 20

Thread policy: the CLI's. ``OMP_WAIT_POLICY=PASSIVE`` is set before torch is imported
(as ``rip_core.cli`` does) and torch runs 1 intra-op thread by default (``--threads``).
Times per decision: wall (``time.perf_counter``) and PROCESS CPU time
(``time.process_time``: every thread of this process, so a spinning OpenMP worker is
counted), with the load average before and after; on a shared machine the CPU time is
the figure that says what an idle core would do, and wall says what the load did to it.

Observations are real: the autopilot drives Town-v0 episodes
(``rip_core.loop.episode.Episode``, ``record_observations=True``); the trajectory
library is K-means (k = 64) over the autopilot's driven plans of other seeds. Every
planner plans on the same observations, round-robin per observation (load drift hits
all rows alike); times are ``agent.plan`` (encode included) after a warm-up. Rows:

* ``gradient``           the autograd-free Adam loop in torch ops (``rip_core.plan.fast``,
                         ``fast="torch"``; the ratios' baseline)
* ``gradient-numba``     the same loop compiled with numba, one call a decision
                         (``rip_core.plan.fast_numba``, ``fast="numba"``)
* ``gradient-autograd``  the same GradientPlanner with ``fast=False`` (autograd + torch.optim.Adam)
* ``gradient-ref``       REFERENCE in the authors' structure: a Python loop over K separate
                         ``ImitativeModel`` members (``EnsembleImitativeModel.member(k)``),
                         each encoded and scored separately, stacked into [K, N]
* ``gradient-30`` / ``gradient-30-numba`` / ``gradient-30-autograd``
                         the paper-sized optimisation (30 Adam steps), the three loops
* ``sample``             sample-and-score, 16 samples per member (80 plans)
* ``library``            Eq. (RIP-Ty), 64 K-means centroids
* ``hybrid``             library + 2 samples/member scored, top 8 refined by 8 Adam steps

Then, in the same run: the one-core fp32 matmul peak (1024 x 1024, and the decoder's own
bmm shape), the achieved GFLOP/s of the gradient rows (matmul/conv FLOPs counted from the
layer shapes, ``decision_flops``; elementwise work is not counted), the scaling in K
(1, 2, 5, 10: randomly initialised ensembles) and in N restarts (1 .. 200, the shipped
ensemble), the three loops side by side, whether the fast loops and the autograd
reference chose the same plans, and the numba loop's first decision in a fresh process
with an empty and with a warm compilation cache (``--compile-check``, on by default).
``--out FILE.json`` keeps every number.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as rip_core.cli: must precede torch

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

SHIPPED = Path(__file__).resolve().parents[1] / "rip_core" / "assets" / "ensemble.pt"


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

    if checkpoint and checkpoint != "random":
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


# ----------------------------------------------------------------------------- FLOPs


def decision_flops(cfg, K: int, N: int, steps: int) -> dict[str, float]:
    """Matmul and convolution FLOPs (2 per multiply-add) of one gradient-planner decision,
    counted from the layer shapes: encode, the initial samples (ceil(N/K) per member),
    ``steps + 1`` fused decoder forwards and ``steps`` backwards in the plans only."""
    T, H, D, F, E = cfg.horizon, cfg.hidden, cfg.pos_dim, cfg.feat, cfg.ego_dim
    side, chans, enc = cfg.raster_size, (cfg.in_channels,) + tuple(cfg.conv_channels), 0
    for i, (k, s, p) in enumerate(zip(cfg.conv_kernels, cfg.conv_strides, cfg.conv_paddings)):
        side = (side + 2 * p - k) // s + 1
        enc += 2 * side * side * chans[i + 1] * chans[i] * k * k
    enc += 2 * (cfg.flat_dim * F + E * cfg.ego_hidden + (F + cfg.ego_hidden) * F + F * H + F * 3 * H)
    per = -(-N // K)
    sample = per * T * (2 * (H + D) * 4 * H + 2 * H * 2 * D)
    fwd = N * T * (2 * H * 3 * H + 2 * D * 4 * H + 2 * H * 2 * D)  # W_hh, input projection, heads
    bwd = N * T * (2 * 3 * H * H + 2 * 2 * D * H + 2 * 4 * H * D)  # dh W_hh, heads, d/ds
    out = {"encode": K * enc, "sample": K * sample, "forward": K * (steps + 1) * fwd, "backward": K * steps * bwd}
    out["total"] = sum(out.values())
    return out


def matmul_peak(reps: int = 7) -> dict[str, float]:
    """fp32 matmul rate on this thread count: 1024^3 (the machine's peak) and the fused
    decoder's step shape [5, 10, 64] x [5, 64, 192]; best of ``reps`` by process CPU time."""
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    a @ b
    best = math.inf
    for _ in range(reps):
        t = time.process_time()
        a @ b
        best = min(best, time.process_time() - t)
    x, w, c = torch.randn(5, 10, 64), torch.randn(5, 64, 192), torch.randn(5, 10, 192)
    n_in = 2000
    best_s = math.inf
    for _ in range(reps):
        t = time.process_time()
        for _ in range(n_in):
            torch.baddbmm(c, x, w)
        best_s = min(best_s, (time.process_time() - t) / n_in)
    return {"peak_gflops": 2 * 1024**3 / best / 1e9, "decoder_bmm_gflops": 2 * 5 * 10 * 64 * 192 / best_s / 1e9, "decoder_bmm_us": best_s * 1e6}


# ----------------------------------------------------------------------------- compile cost


_FIRST_DECISION = r"""
import os, sys, time, json
t0, c0 = time.perf_counter(), time.process_time()
import numpy as np, torch
torch.set_num_threads(1)
from rip_core.learn.models import EnsembleImitativeModel, ModelConfig
from rip_core.plan.planners import GradientPlanner
model = EnsembleImitativeModel(ModelConfig(ensemble_size=5), seed=0).eval()
ctx = model.encode(torch.zeros(1, model.config.in_channels, 64, 64), torch.zeros(1, 3))
goals = np.array([[8.0, 0.0], [16.0, 1.0]], np.float32)
p = GradientPlanner(fast="numba")
t1, c1 = time.perf_counter(), time.process_time()
out = p.plan(model, ctx, goals, "wcm", 0.5)
assert out.info["loop"] == "numba"
t2, c2 = time.perf_counter(), time.process_time()
p.plan(model, ctx, goals, "wcm", 0.5)
t3, c3 = time.perf_counter(), time.process_time()
print(json.dumps({"setup_s": t1 - t0, "first_s": t2 - t1, "first_cpu_s": c2 - c1, "second_ms": 1000 * (t3 - t2)}))
"""


def compile_check() -> dict:
    """The numba loop's first decision in fresh processes: an empty compilation cache
    (``NUMBA_CACHE_DIR`` a new folder: everything compiles) and then the same, now warm
    cache (the kernels load from disk)."""
    import subprocess
    import sys
    import tempfile

    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache, OMP_NUM_THREADS="1")
        root = Path(__file__).resolve().parents[1]
        for label in ("cold", "warm"):
            r = subprocess.run([sys.executable, "-c", _FIRST_DECISION], env=env, cwd=root, capture_output=True, text=True)
            if r.returncode:
                raise SystemExit(f"the compile check's {label} process failed:\n{r.stderr.strip()}")
            out[label] = json.loads(r.stdout.strip().splitlines()[-1])
    return out


# ----------------------------------------------------------------------------- timing


def _time(agent, obs) -> tuple[float, float, object]:
    t, c = time.perf_counter(), time.process_time()
    res = agent.plan(obs)
    return (time.perf_counter() - t) * 1000.0, (time.process_time() - c) * 1000.0, res


def _round_robin(rows: dict, observations, warmup: int):
    """-> (wall ms lists, cpu ms lists, stage lists, results of the last call per row per obs)."""
    wall = {k: [] for k in rows}
    cpu = {k: [] for k in rows}
    stages: dict[str, dict[str, list[float]]] = {k: {} for k in rows}
    plans: dict[str, list] = {k: [] for k in rows}
    for agent in rows.values():
        agent.reset()
    for i, obs in enumerate(observations):
        for name, agent in rows.items():
            ms, cms, res = _time(agent, obs)
            if i >= warmup:
                wall[name].append(ms)
                cpu[name].append(cms)
                for k, v in res.timings.items():
                    stages[name].setdefault(k, []).append(v)
                plans[name].append(res)
    return wall, cpu, stages, plans


def _back_to_back(rows: dict, observations, warmup: int, passes: int = 2) -> dict:
    """Each agent alone over all the observations, one decision after another as ``rip
    drive`` runs it (the round-robin table interleaves nine planners, so every decision
    there starts with the others' data in the caches); agents alternate per pass, so load
    drifts hit them alike. -> {name: {"cpu": median ms, "wall": median ms}}."""
    cpu = {k: [] for k in rows}
    wall = {k: [] for k in rows}
    for _ in range(passes):
        for name, agent in rows.items():
            agent.reset()
            for i, obs in enumerate(observations):
                ms, cms, _ = _time(agent, obs)
                if i >= warmup:
                    wall[name].append(ms)
                    cpu[name].append(cms)
    return {k: {"cpu": float(np.median(cpu[k])), "wall": float(np.median(wall[k]))} for k in rows}


def _scaling(make_agent, values, observations, warmup: int) -> dict:
    """cpu/wall medians for each value, the numba, torch and autograd loops
    round-robin per observation."""
    out = {}
    for v in values:
        rows = {"numba": make_agent(v, "numba"), "torch": make_agent(v, "torch"), "autograd": make_agent(v, False)}
        wall, cpu, _, _ = _round_robin(rows, observations, warmup)
        out[v] = {k: {"cpu": float(np.median(cpu[k])), "wall": float(np.median(wall[k]))} for k in rows}
    return out


def _linear_fit(ns, ms) -> tuple[float, float, float]:
    """Least squares ms = a + b N -> (a, b, largest |residual| / value)."""
    ns, ms = np.asarray(ns, float), np.asarray(ms, float)
    b, a = np.polyfit(ns, ms, 1)
    return float(a), float(b), float(np.max(np.abs(a + b * ns - ms) / ms))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--decisions", type=int, default=20, help="timed decisions per planner row (main table)")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--scaling-decisions", type=int, default=5, help="timed decisions per point of the K and N scans (0: skip the scans)")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1, as the CLI, runner and dashboard)")
    ap.add_argument("--task", default="Town-v0")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--library-seeds", type=int, default=6, help="autopilot episodes whose plans build the library")
    ap.add_argument("--operator", default="wcm")
    ap.add_argument("--checkpoint", default=str(SHIPPED), help="ensemble checkpoint (default: the shipped one; 'random' for a random init)")
    ap.add_argument("--no-compile-check", action="store_true", help="skip the numba loop's first-decision compile timing (two fresh processes)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from rip_core.learn.models import EnsembleImitativeModel, ModelConfig
    from rip_core.plan.agent import RIPAgent
    from rip_core.plan.planners import GradientPlanner, HybridPlanner, LibraryPlanner, SampleScorePlanner, planner_loop

    load_start = os.getloadavg()
    model, ego_norm, what = load_model(args.checkpoint)
    K = model.num_members
    t0 = time.time()
    observations = town_observations(args.decisions + args.warmup, args.seed, args.task)
    plans = expert_plans(range(args.seed + 100, args.seed + 100 + args.library_seeds), args.task)
    library = LibraryPlanner.fit(plans, k=64, seed=0)
    setup_s = time.time() - t0
    op = args.operator

    reference = LoopEnsemble(model)
    rows = {
        "gradient": RIPAgent(model, op, GradientPlanner(fast="torch"), ego_norm=ego_norm),
        "gradient-numba": RIPAgent(model, op, GradientPlanner(fast="numba"), ego_norm=ego_norm),
        "gradient-autograd": RIPAgent(model, op, GradientPlanner(fast=False), ego_norm=ego_norm),
        "gradient-ref": RIPAgent(reference, op, GradientPlanner(), ego_norm=ego_norm),
        "gradient-30": RIPAgent(model, op, GradientPlanner(steps=30, fast="torch"), ego_norm=ego_norm),
        "gradient-30-numba": RIPAgent(model, op, GradientPlanner(steps=30, fast="numba"), ego_norm=ego_norm),
        "gradient-30-autograd": RIPAgent(model, op, GradientPlanner(steps=30, fast=False), ego_norm=ego_norm),
        "sample": RIPAgent(model, op, SampleScorePlanner(), ego_norm=ego_norm),
        "library": RIPAgent(model, op, library, ego_norm=ego_norm),
        "hybrid": RIPAgent(model, op, HybridPlanner(library=library), ego_norm=ego_norm),
    }
    peak = matmul_peak()
    load0 = os.getloadavg()
    wall, cpu, stages, results = _round_robin(rows, observations, args.warmup)
    load1 = os.getloadavg()

    # the fast and the autograd path choose the same plans (same restarts, same iterates);
    # gradient-ref is not compared: its members draw their initial samples one by one, a
    # different random stream, so its restarts start elsewhere
    agree = {}
    for a, b in (("gradient", "gradient-autograd"), ("gradient-numba", "gradient-autograd"),
                 ("gradient-30", "gradient-30-autograd"), ("gradient-30-numba", "gradient-30-autograd")):
        same = sum(int(x.chosen == y.chosen) for x, y in zip(results[a], results[b]))
        dmax = max(float(np.abs(x.plan - y.plan).max()) for x, y in zip(results[a], results[b]))
        agree[f"{a} vs {b}"] = {"same_choice": same, "of": len(results[a]), "max_plan_diff_m": dmax}

    med = {k: float(np.median(v)) for k, v in wall.items()}
    cmed = {k: float(np.median(v)) for k, v in cpu.items()}
    cp90 = {k: float(np.percentile(v, 90)) for k, v in cpu.items()}
    ncand = {k: int(results[k][0].candidates.shape[0]) for k in rows}
    print(f"# {what}; K={K}; operator {op}; torch threads {args.threads}; OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}; "
          f"cpus {os.cpu_count()}; {args.decisions} decisions on {args.task} seed {args.seed}; library from {len(plans)} plans; setup {setup_s:.1f} s")
    print(f"# load average (1, 5, 15 min): start {load_start[0]:.1f} {load_start[1]:.1f} {load_start[2]:.1f}; "
          f"table {load0[0]:.1f} -> {load1[0]:.1f}")
    print(f"# numpy {np.__version__}; torch {torch.__version__}")
    print(f"# one-core fp32 matmul peak (1024^3): {peak['peak_gflops']:.1f} GFLOP/s; decoder bmm [5,10,64]x[5,64,192]: "
          f"{peak['decoder_bmm_gflops']:.1f} GFLOP/s ({peak['decoder_bmm_us']:.1f} us)")
    print("# wall = agent.plan wall ms; cpu = process CPU ms (all threads); medians over decisions; encode/search = wall ms of the stages")
    print(f"{'planner':22s} {'N':>4s} {'wall med':>9s} {'cpu med':>8s} {'cpu p90':>8s} {'encode':>7s} {'search':>7s} {'cpu vs gradient':>16s}")
    for k in rows:
        st = stages[k]
        print(f"{k:22s} {ncand[k]:4d} {med[k]:9.1f} {cmed[k]:8.1f} {cp90[k]:8.1f} {np.median(st['encode_ms']):7.1f} "
              f"{np.median(st['plan_ms']):7.1f} {cmed[k] / cmed['gradient']:15.2f}x")
    pairs = {
        "reference loop over members / gradient (12 steps)": ("gradient-ref", "gradient"),
        "reference loop over members / gradient-numba": ("gradient-ref", "gradient-numba"),
        "torch loop / numba loop (12 steps)": ("gradient", "gradient-numba"),
        "autograd path / numba loop (12 steps)": ("gradient-autograd", "gradient-numba"),
        "torch loop / numba loop (30 steps)": ("gradient-30", "gradient-30-numba"),
        "autograd path / torch loop (12 steps)": ("gradient-autograd", "gradient"),
        "autograd path / torch loop (30 steps)": ("gradient-30-autograd", "gradient-30"),
        "gradient / library": ("gradient", "library"),
        "gradient-30 / library": ("gradient-30", "library"),
    }
    ratios = {}
    print(f"{'ratio (medians)':52s} {'cpu':>7s} {'wall':>7s}")
    for k, (a, b) in pairs.items():
        ratios[k] = {"cpu": cmed[a] / cmed[b], "wall": med[a] / med[b]}
        print(f"{k:52s} {ratios[k]['cpu']:6.2f}x {ratios[k]['wall']:6.2f}x")
    for k, v in agree.items():
        print(f"# same plan: {k}: {v['same_choice']}/{v['of']} decisions, max |plan diff| {v['max_plan_diff_m']:.1e} m")

    flops = {}
    print(f"{'achieved FLOP rate':22s} {'MFLOP':>7s} {'cpu ms':>7s} {'GFLOP/s':>8s} {'% of peak':>9s}")
    for k, steps in (("gradient", 12), ("gradient-numba", 12), ("gradient-autograd", 12),
                     ("gradient-30", 30), ("gradient-30-numba", 30), ("gradient-30-autograd", 30)):
        f = decision_flops(model.config, K, 10, steps)["total"]
        rate = f / (cmed[k] / 1000.0) / 1e9
        flops[k] = {"mflop": f / 1e6, "gflops": rate, "pct_peak": 100.0 * rate / peak["peak_gflops"]}
        print(f"{k:22s} {f / 1e6:7.1f} {cmed[k]:7.1f} {rate:8.1f} {flops[k]['pct_peak']:8.1f}%")

    solo_rows = {k: rows[k] for k in ("gradient-numba", "gradient", "gradient-autograd")}
    solo = _back_to_back(solo_rows, observations, args.warmup)
    print("# one planner at a time (each alone over the same decisions, as rip drive runs it; 2 passes): process CPU ms per decision, medians")
    print(f"{'planner':22s} {'cpu med':>8s} {'wall med':>9s} {'vs numba':>9s} {'round-robin cpu':>16s}")
    for k, v in solo.items():
        print(f"{k:22s} {v['cpu']:8.1f} {v['wall']:9.1f} {v['cpu'] / solo['gradient-numba']['cpu']:8.2f}x {cmed[k]:16.1f}")

    scan_k = scan_n = None
    if args.scaling_decisions > 0:
        obs_s = observations[: args.scaling_decisions + 1]

        def agent_k(k, fast):
            m = EnsembleImitativeModel(ModelConfig(ensemble_size=k), seed=0).eval()
            return RIPAgent(m, op, GradientPlanner(fast=fast), ego_norm=ego_norm)

        def agent_n(n, fast):
            return RIPAgent(model, op, GradientPlanner(num_restarts=n, fast=fast), ego_norm=ego_norm)

        scan_k = _scaling(agent_k, (1, 2, 5, 10), obs_s, 1)
        print("# scaling in K (random-init ensembles, N = 10, 12 steps): process CPU ms per decision, medians")
        print(f"{'K':>4s} {'numba':>8s} {'torch':>8s} {'autograd':>9s} {'torch/numba':>12s} {'autograd/numba':>15s} {'numba GFLOP/s':>14s} {'% peak':>7s}")
        for k, v in scan_k.items():
            rate = decision_flops(model.config, k, 10, 12)["total"] / (v["numba"]["cpu"] / 1000.0) / 1e9
            print(f"{k:4d} {v['numba']['cpu']:8.1f} {v['torch']['cpu']:8.1f} {v['autograd']['cpu']:9.1f} {v['torch']['cpu'] / v['numba']['cpu']:11.2f}x "
                  f"{v['autograd']['cpu'] / v['numba']['cpu']:14.2f}x {rate:14.1f} {100 * rate / peak['peak_gflops']:6.1f}%")
        ns = (1, 2, 5, 10, 20, 50, 100, 200)
        scan_n = _scaling(agent_n, ns, obs_s, 1)
        print(f"# scaling in N restarts ({what.split(' (')[0]}, K = {K}, 12 steps): process CPU ms per decision, medians")
        print(f"{'N':>4s} {'numba':>8s} {'numba/N':>8s} {'torch':>8s} {'torch/N':>8s} {'autograd':>9s} {'torch/numba':>12s} {'numba GFLOP/s':>14s}")
        for n, v in scan_n.items():
            rate = decision_flops(model.config, K, n, 12)["total"] / (v["numba"]["cpu"] / 1000.0) / 1e9
            print(f"{n:4d} {v['numba']['cpu']:8.1f} {v['numba']['cpu'] / n:8.2f} {v['torch']['cpu']:8.1f} {v['torch']['cpu'] / n:8.2f} "
                  f"{v['autograd']['cpu']:9.1f} {v['torch']['cpu'] / v['numba']['cpu']:11.2f}x {rate:14.1f}")
        for path in ("numba", "torch", "autograd"):
            a, b, res = _linear_fit(ns, [scan_n[n][path]["cpu"] for n in ns])
            c50, c100, c200 = (scan_n[n][path]["cpu"] for n in (50, 100, 200))
            print(f"# {path}: least squares cpu = {a:.1f} + {b:.3f} N ms (largest residual {100 * res:.0f} % of the point); "
                  f"marginal ms per restart 50->100 {(c100 - c50) / 50:.3f}, 100->200 {(c200 - c100) / 100:.3f}")
    compiled = None
    if not args.no_compile_check:
        compiled = compile_check()
        for label, v in compiled.items():
            print(f"# numba loop, first decision in a fresh process, {label} cache: {v['first_s']:.2f} s wall "
                  f"({v['first_cpu_s']:.2f} s CPU; imports and model {v['setup_s']:.2f} s before it), second decision {v['second_ms']:.1f} ms")
    load2 = os.getloadavg()
    print(f"# load average at the end: {load2[0]:.1f} {load2[1]:.1f} {load2[2]:.1f}")
    default = planner_loop(None)
    row = {"torch": "gradient", "numba": "gradient-numba", "autograd": "gradient-autograd"}[default]
    g = cmed[row]
    print(f"default planner (gradient, the {default} loop: row {row}, K={K}, N=10, 12 steps, {args.threads} thread): cpu median {g:.1f} ms "
          f"({'within' if g <= 10.0 else 'OVER'} the 10 ms target), wall median {med[row]:.1f} ms; alone: cpu median {solo[row]['cpu']:.1f} ms "
          f"({'within' if solo[row]['cpu'] <= 10.0 else 'OVER'} the target)")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"model": what, "threads": args.threads, "load": {"start": load_start, "table": [load0, load1], "end": load2},
                       "peak": peak, "median_ms": med, "cpu_median_ms": cmed, "cpu_p90_ms": cp90, "candidates": ncand,
                       "ratios": ratios, "agreement": agree, "flops": flops, "back_to_back": solo,
                       "scaling_k": {str(k): v for k, v in (scan_k or {}).items()},
                       "scaling_n": {str(k): v for k, v in (scan_n or {}).items()}, "compile": compiled, "default": default}, f, indent=1)


if __name__ == "__main__":
    main()
