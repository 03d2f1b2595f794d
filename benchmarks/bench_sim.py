"""Simulation speed: simulated seconds per CPU second, one process, one core, beside
stock highway-env in the same run; the cost per vehicle-step as the traffic grows; a
reset; one observation; optionally the benchmark's wall time on 2 workers.

    .venv/bin/python benchmarks/bench_sim.py --seconds 60 --seed 0 --repeat 3

Our env (``rip_core.world.World``, traffic on, the autopilot driving) on Town-v0,
BusyTown0-v0 and Roundabouts1-v0, each with observations built
  * never (``obs 0 Hz``: simulation + autopilot only),
  * every decision step (``obs 5 Hz``, what ``Episode`` does at decision_hz=5),
  * every control step (``obs 10 Hz``, what the gymnasium ``RipDriveEnv.step`` does),
beside stock highway-env 1.12 ``highway-v0`` measured in the same run: default
config (50 vehicles, 4 lanes, simulation_frequency 15 Hz, policy_frequency 1 Hz,
Kinematics observation, DiscreteMetaAction) and a constant action (IDLE).
Simulated seconds = control steps / control frequency (ours: steps / sim_hz;
stock: steps / policy_frequency). Resets are timed apart and excluded from the
rates (an episode that ends is reset and driving goes on with the next seed).

Each configuration runs ``--repeat`` times (same seeds, identical episodes), the
repeats interleaved (stock, ours, stock, ours, ...) so that a change in the machine's
load reaches both; each row is the median over the repeats. Rates are per CPU second of
this process (steadier on a shared machine than wall seconds, also given); ``ours/stock``
divides by the stock rate of the same run.

``--vehicles 10,20,40,80``: Town-v0's map with that many vehicles (the ego and N - 1
traffic cars), observations off: the CPU time of a control step (autopilot + world step)
per vehicle, and the marginal cost of a vehicle (the slope between neighbouring counts).
``--reference`` adds the per-vehicle reference traffic (``WorldConfig(traffic_arrays=False)``)
to that scan. ``--rip-bench ARGS`` times ``rip bench ARGS --workers 2`` (wall clock).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core: no BLAS thread pools

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import shlex  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

TASKS = ("Town-v0", "BusyTown0-v0", "Roundabouts1-v0")
OBS_MODES = (0, 5, 10)  # observations per simulated second
#: the figures this script checks: (task, observations per s) -> (sim s per CPU s, x stock)
TARGETS = {("Town-v0", 5): (60.0, 15.0), ("BusyTown0-v0", 5): (30.0, 7.5)}
FLAT = 1.5  # the marginal cost of a vehicle may vary this much from 10 to 80 vehicles
OBSERVE_MS = 0.5  # one World.observe() on Town
RESET_MS = 10.0  # one Town reset


def _clock():
    return time.perf_counter(), time.process_time()


def _world(task, history_s: float = 1.0, traffic_arrays: bool = True):
    """Our World with traffic (the default config), its raster's motion channel looking
    back ``history_s`` seconds (0: the 4-channel raster without it)."""
    from rip_core.world.env import World, WorldConfig
    from rip_core.world.observe import ObsConfig

    return World(task, WorldConfig(obs=ObsConfig(history_s=history_s), traffic_arrays=traffic_arrays))


def bench_ours(task, obs_hz: int, seconds: float, seed: int, history_s: float = 1.0, traffic_arrays: bool = True) -> dict:
    from rip_core.world.expert import Autopilot

    world = _world(task, history_s, traffic_arrays)
    hz = world.config.sim_hz
    if obs_hz and hz % obs_hz:
        raise ValueError(f"obs rate {obs_hz} Hz must divide sim_hz={hz}")
    every = hz // obs_hz if obs_hz else 0
    agent = Autopilot()
    n_steps = int(round(seconds * hz))
    ep_seed = seed
    reset_cpu = 0.0
    episodes = 1
    world.reset(ep_seed)
    agent.reset(world)
    vehicles = [len(world.road.vehicles)]
    k = 0  # step within the episode
    wall = cpu = 0.0
    w0, c0 = _clock()
    for _ in range(n_steps):
        if world.done:
            w1, c1 = _clock()
            wall += w1 - w0
            cpu += c1 - c0
            ep_seed += 1
            world.reset(ep_seed)
            agent.reset(world)
            episodes += 1
            vehicles.append(len(world.road.vehicles))
            w0, c0 = _clock()
            reset_cpu += c0 - c1
            k = 0
        if every and k % every == 0:
            world.observe()
        acc, steer = agent.control(world)
        world.step(acc, steer)
        k += 1
    w1, c1 = _clock()
    wall += w1 - w0
    cpu += c1 - c0
    name = task if isinstance(task, str) else task.short_id
    return {**_row(name, obs_hz, n_steps / hz, wall, cpu, episodes, reset_cpu, int(np.median(vehicles))), "history_s": history_s, "steps": n_steps}


def _row(env: str, obs_hz, sim: float, wall: float, cpu: float, episodes: int, reset_cpu: float, vehicles: int) -> dict:
    """One table row: simulated seconds per wall and per CPU second, reset cost."""
    return {
        "env": env,
        "obs_hz": obs_hz,
        "sim_s": sim,
        "wall_s": wall,
        "cpu_s": cpu,
        "rate_wall": sim / wall,
        "rate_cpu": sim / max(cpu, 1e-9),
        "episodes": episodes,
        "reset_ms": 1000 * reset_cpu / (episodes - 1) if episodes > 1 else float("nan"),
        "vehicles": vehicles,
    }


def bench_stock(seconds: float, seed: int) -> dict:
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers highway-v0)

    env = gym.make("highway-v0")
    cfg = env.unwrapped.config
    pf, sf = cfg["policy_frequency"], cfg["simulation_frequency"]
    n_steps = int(round(seconds * pf))
    idle = env.unwrapped.action_type.actions_indexes["IDLE"]
    ep_seed = seed
    env.reset(seed=ep_seed)
    episodes, reset_cpu = 1, 0.0
    wall = cpu = 0.0
    w0, c0 = _clock()
    done = False
    for _ in range(n_steps):
        if done:
            w1, c1 = _clock()
            wall += w1 - w0
            cpu += c1 - c0
            ep_seed += 1
            env.reset(seed=ep_seed)
            episodes += 1
            w0, c0 = _clock()
            reset_cpu += c0 - c1
        _, _, terminated, truncated, _ = env.step(idle)
        done = terminated or truncated
    w1, c1 = _clock()
    wall += w1 - w0
    cpu += c1 - c0
    # one Kinematics observation alone
    obs_type = env.unwrapped.observation_type
    t0 = time.process_time()
    for _ in range(100):
        obs_type.observe()
    obs_ms = (time.process_time() - t0) * 10.0
    env.close()
    return {
        **_row("highway-v0 (stock)", pf, n_steps / pf, wall, cpu, episodes, reset_cpu, cfg["vehicles_count"] + 1),
        "policy_frequency": pf,
        "simulation_frequency": sf,
        "obs_ms": obs_ms,
    }


def time_observation(task: str, seed: int, n: int = 200, history_s: float = 1.0) -> dict:
    """CPU cost of one ``World.observe()`` (and of the raster alone) mid-episode, and of a
    reset (median over 20 seeds)."""
    from rip_core.world.expert import Autopilot

    world = _world(task, history_s)
    world.reset(seed)
    agent = Autopilot()
    agent.reset(world)
    for _ in range(50):  # drive into traffic a little
        if world.done:
            break
        world.step(*agent.control(world))
    world.observe()  # warm (static map raster is cached per map)
    t0 = time.process_time()
    for _ in range(n):
        world.observe()
    obs_ms = (time.process_time() - t0) * 1000 / n
    ego = world.ego
    t0 = time.process_time()
    for _ in range(n):
        world.observer.raster(ego.position, ego.heading, world.road.vehicles, ego)
    raster_ms = (time.process_time() - t0) * 1000 / n
    resets = []
    for s in range(seed + 1, seed + 21):
        t0 = time.process_time()
        world.reset(s)
        resets.append((time.process_time() - t0) * 1000)
    return {"env": task, "observe_ms": obs_ms, "raster_ms": raster_ms, "reset_ms": float(np.median(resets)), "vehicles": len(world.road.vehicles), "channels": int(world.observe().raster.shape[0])}


def scan_vehicles(counts: list[int], seconds: float, seed: int, traffic_arrays: bool = True, task: str = "Town-v0") -> list[dict]:
    """CPU time of a control step with N vehicles on ``task``'s map (observations off)."""
    from rip_core.world.tasks import get_task

    base = get_task(task)
    rows = []
    for n in counts:
        spec = dataclasses.replace(base, id=f"ripdash/{base.short_id.split('-')[0]}{n}cars-v0", traffic=dataclasses.replace(base.traffic, count=n - 1 - base.traffic.on_route))
        r = bench_ours(spec, 0, seconds, seed, traffic_arrays=traffic_arrays)
        r["n"] = n
        r["step_ms"] = 1000 * r["cpu_s"] / r["steps"]
        r["per_vehicle_us"] = 1000 * r["step_ms"] / r["vehicles"]
        rows.append(r)
    for a, b in zip(rows, rows[1:]):
        b["marginal_us"] = 1000 * (b["step_ms"] - a["step_ms"]) / max(b["vehicles"] - a["vehicles"], 1)
    return rows


def time_rip_bench(args: str, workers: int = 2) -> dict:
    """Wall time of ``rip bench ARGS --workers N`` into a fresh folder."""
    with tempfile.TemporaryDirectory(prefix="bench_sim_rip_") as out:
        cmd = [sys.executable, "-m", "rip_core.cli", "bench", *shlex.split(args), "--workers", str(workers), "--out", out, "--quiet"]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True)
        return {"args": args, "workers": workers, "wall_s": time.perf_counter() - t0}


def median_row(rows: list[dict]) -> dict:
    """The repeats of one configuration -> one row: each rate the median over repeats."""
    out = dict(rows[len(rows) // 2])
    for key in ("wall_s", "cpu_s", "rate_wall", "rate_cpu", "reset_ms", "obs_ms", "step_ms", "per_vehicle_us"):
        if key in out:
            out[key] = float(np.median([r[key] for r in rows]))
    out["runs"] = len(rows)
    out["rate_cpu_runs"] = [round(r["rate_cpu"], 1) for r in rows]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per configuration")
    ap.add_argument("--seed", type=int, default=0, help="first episode seed (later episodes: seed+1, ...)")
    ap.add_argument("--tasks", default=",".join(TASKS), help="comma list of our task ids")
    ap.add_argument("--repeat", type=int, default=3, help="runs per configuration, interleaved; rows are medians")
    ap.add_argument("--no-stock", action="store_true", help="skip highway-v0")
    ap.add_argument("--cpu", type=int, default=None, help="pin this process to one CPU core")
    ap.add_argument("--json", default=None, help="also write the rows to this file")
    ap.add_argument("--history-s", default="1.0", help="comma list of the raster's motion-channel look-back (s); 0 = the 4-channel raster without it; '1,0' measures both in one run (default %(default)s, the world's)")
    ap.add_argument("--vehicles", default="10,20,40,80", help="vehicle counts of the scan on Town's map ('' to skip)")
    ap.add_argument("--scan-seconds", type=float, default=None, help="simulated seconds per scan count (default --seconds)")
    ap.add_argument("--reference", action="store_true", help="scan the per-vehicle reference traffic too")
    ap.add_argument("--rip-bench", default=None, metavar="ARGS", help="also time `rip bench ARGS --workers 2` (wall clock), e.g. '--profile smoke'")
    args = ap.parse_args()
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    try:
        looks = [float(h) for h in args.history_s.split(",") if h.strip()]
        counts = [int(n) for n in args.vehicles.split(",") if n.strip()]
    except ValueError:
        ap.error("--history-s takes a comma list of seconds (e.g. 1,0), --vehicles a comma list of counts (e.g. 10,20,40,80)")
    if not looks or any(h < 0 for h in looks):
        ap.error("--history-s takes seconds >= 0, e.g. 1,0")
    if any(n < 2 for n in counts):
        ap.error("--vehicles counts the ego too: each at least 2")

    import highway_env

    load0 = os.getloadavg()
    print(f"# bench_sim: {args.seconds:g} simulated s per config, seed {args.seed}, median of {args.repeat} interleaved runs, python {platform.python_version()}, highway-env {getattr(highway_env, '__version__', '1.12')}, {os.cpu_count()} cores, load {load0[0]:.2f}", flush=True)
    configs = []  # (key, run)
    if not args.no_stock:
        configs.append((("stock",), lambda: bench_stock(args.seconds, args.seed)))
    for task in tasks:
        for obs_hz in OBS_MODES:
            for h in looks if obs_hz else looks[:1]:  # no observations: the look-back costs nothing
                configs.append(((task, obs_hz, h), lambda task=task, obs_hz=obs_hz, h=h: bench_ours(task, obs_hz, args.seconds, args.seed, h)))
    runs: dict = {key: [] for key, _ in configs}
    for rep in range(max(args.repeat, 1)):
        for key, run in configs:
            runs[key].append(run())
        print(f"  repeat {rep + 1}: " + ", ".join(f"{'/'.join(map(str, k))} {v[-1]['rate_cpu']:.1f}" for k, v in runs.items()), flush=True)
    rows = [median_row(v) for v in runs.values()]
    stock = rows[0] if not args.no_stock else None
    obs_rows = [time_observation(t, args.seed, history_s=h) for t in tasks for h in looks]
    scan = []
    if counts:
        secs = args.scan_seconds or args.seconds
        for rep in range(max(args.repeat, 1)):
            scan.append(scan_vehicles(counts, secs, args.seed))
        scan = [median_row([s[i] for s in scan]) for i in range(len(counts))]
        for a, b in zip(scan, scan[1:]):
            b["marginal_us"] = 1000 * (b["step_ms"] - a["step_ms"]) / max(b["vehicles"] - a["vehicles"], 1)
    ref_scan = scan_vehicles(counts, min(args.scan_seconds or args.seconds, 20.0), args.seed, traffic_arrays=False) if (counts and args.reference) else []
    rip = time_rip_bench(args.rip_bench) if args.rip_bench else None

    def ratio(r, key):
        return f"{r[key] / stock[key]:.1f}x" if stock and r is not stock else "-"

    print()
    print(f"load average {load0[0]:.1f} at the start, {os.getloadavg()[0]:.1f} at the end, on {os.cpu_count()} cores")
    print()
    print("| env | observations | sim s | wall s | sim s / wall s | sim s / CPU s | ours/stock (wall) | ours/stock (CPU) | CPU runs | episodes | vehicles | reset ms |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|")
    for r in rows:
        reset = "-" if r["episodes"] == 1 else f"{r['reset_ms']:.1f}"
        obs = f"Kinematics @ {r['obs_hz']} Hz" if r is stock else (f"{5 if r.get('history_s', 1.0) > 0 else 4}-channel raster @ {r['obs_hz']} Hz" if r["obs_hz"] else "none")
        print(
            f"| {r['env']} | {obs} | {r['sim_s']:.0f} | {r['wall_s']:.2f} | {r['rate_wall']:.1f} | {r['rate_cpu']:.1f} | {ratio(r, 'rate_wall')} | {ratio(r, 'rate_cpu')} | {', '.join(map(str, r['rate_cpu_runs']))} | {r['episodes']} | {r['vehicles']} | {reset} |"
        )
    print()
    print("| env | raster channels | one World.observe() CPU ms | raster alone ms | reset CPU ms (median of 20) | vehicles |")
    print("|---|---:|---:|---:|---:|---:|")
    for o in obs_rows:
        print(f"| {o['env']} | {o['channels']} | {o['observe_ms']:.2f} | {o['raster_ms']:.2f} | {o['reset_ms']:.1f} | {o['vehicles']} |")
    if stock:
        print(f"| highway-v0 (stock Kinematics) | - | {stock['obs_ms']:.2f} | - | {stock['reset_ms']:.1f} | {stock['vehicles']} |")
    for label, sc in (("array traffic", scan), ("per-vehicle reference", ref_scan)):
        if not sc:
            continue
        print()
        print(f"Vehicles on Town's map, {label}, observations off ({sc[0]['sim_s']:.0f} simulated s each):")
        print()
        print("| vehicles | control step CPU ms | per vehicle-step us | marginal us per added vehicle-step |")
        print("|---:|---:|---:|---:|")
        for r in sc:
            m = f"{r['marginal_us']:.1f}" if "marginal_us" in r else "-"
            print(f"| {r['vehicles']} | {r['step_ms']:.3f} | {r['per_vehicle_us']:.1f} | {m} |")
    if rip:
        print(f"\n`rip bench {rip['args']} --workers {rip['workers']}`: {rip['wall_s']:.1f} s wall")

    print("\ntargets:")
    for (task, hz), (rate, times) in TARGETS.items():
        r = next((r for r in rows if r["env"] == task and r["obs_hz"] == hz and r.get("history_s", 1.0) == looks[0]), None)
        if r is None:
            continue
        x = r["rate_cpu"] / stock["rate_cpu"] if stock else float("nan")
        ok = r["rate_cpu"] >= rate and (not stock or x >= times)
        print(f"  {task} (raster @ {hz} Hz) >= {rate:g} sim s per CPU s and >= {times:g}x stock: {'met' if ok else 'NOT met'} ({r['rate_cpu']:.1f}, {x:.1f}x)")
    marg = [r["marginal_us"] for r in scan if "marginal_us" in r]
    if len(marg) >= 2:
        spread = max(marg) / max(min(marg), 1e-9)
        print(f"  marginal cost per vehicle-step flat within {FLAT}x from {counts[0]} to {counts[-1]} vehicles: {'met' if spread <= FLAT else 'NOT met'} ({spread:.2f}x: {', '.join(f'{m:.1f}' for m in marg)} us)")
    town = next((o for o in obs_rows if o["env"] == "Town-v0"), None)
    if town:
        print(f"  one World.observe() on Town < {OBSERVE_MS} ms: {'met' if town['observe_ms'] < OBSERVE_MS else 'NOT met'} ({town['observe_ms']:.2f} ms)")
        print(f"  a Town reset < {RESET_MS:g} ms: {'met' if town['reset_ms'] < RESET_MS else 'NOT met'} ({town['reset_ms']:.1f} ms)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "observation": obs_rows, "scan": scan, "reference_scan": ref_scan, "rip_bench": rip, "seconds": args.seconds, "seed": args.seed, "load": [load0[0], os.getloadavg()[0]]}, f, indent=1, default=str)


if __name__ == "__main__":
    main()
