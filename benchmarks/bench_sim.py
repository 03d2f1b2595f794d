"""Simulation speed: simulated seconds per CPU second, one process, one core, beside
stock highway-env in the same run; the cost per vehicle-step as the traffic grows; a
reset; one observation; optionally the benchmark's wall time on 2 workers.

    .venv/bin/python benchmarks/bench_sim.py --seconds 60 --seed 0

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

The configurations run in rounds: each round advances every configuration (stock
included) by ``--chunk`` simulated seconds, so the load of a shared machine, which swings
within a minute, is about the same for all of them within a round. ``ours/stock`` is the
median over rounds of the round's ratio (quartiles beside it); the rates are over all
rounds. Rates are per CPU second of this process (steadier on a shared machine than wall
seconds, also given).

``--vehicles 10,20,40,80``: Town-v0's map with that many vehicles (the ego and N - 1
traffic cars), observations off, the counts in rounds too: the CPU time of a control
step (autopilot + world step) per vehicle, and the marginal cost of a vehicle (the slope
between neighbouring counts, from the same round).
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


def _drive(n: int, done, reset, step, resets: list) -> tuple[float, float]:
    """``n`` calls of ``step()``, with ``reset()`` before a step where ``done()`` -> (wall s,
    CPU s) of the steps alone; each reset's CPU ms is appended to ``resets``."""
    wall = cpu = 0.0
    w0, c0 = _clock()
    for _ in range(n):
        if done():
            w1, c1 = _clock()
            wall += w1 - w0
            cpu += c1 - c0
            reset()
            w0, c0 = _clock()
            resets.append(1000 * (c0 - c1))
        step()
    w1, c1 = _clock()
    return wall + w1 - w0, cpu + c1 - c0


def _world(task, history_s: float = 1.0, traffic_arrays: bool = True):
    """Our World with traffic (the default config), its raster's motion channel looking
    back ``history_s`` seconds (0: the 4-channel raster without it)."""
    from rip_core.world.env import World, WorldConfig
    from rip_core.world.observe import ObsConfig

    return World(task, WorldConfig(obs=ObsConfig(history_s=history_s), traffic_arrays=traffic_arrays))


class Ours:
    """Our World driven by the autopilot, advanced a few simulated seconds at a time; an
    episode that ends is reset with the next seed (resets timed apart)."""

    def __init__(self, task, obs_hz: int, seed: int, history_s: float = 1.0, traffic_arrays: bool = True):
        from rip_core.world.expert import Autopilot

        self.world = world = _world(task, history_s, traffic_arrays)
        hz = world.config.sim_hz
        if obs_hz and hz % obs_hz:
            raise ValueError(f"obs rate {obs_hz} Hz must divide sim_hz={hz}")
        self.name = task if isinstance(task, str) else task.short_id
        self.obs_hz, self.history_s, self.hz = obs_hz, history_s, hz
        self.every = hz // obs_hz if obs_hz else 0
        self.agent = Autopilot()
        self.seed = seed
        world.reset(seed)
        self.agent.reset(world)
        self.k = 0  # step within the episode
        self.resets: list[float] = []  # CPU ms
        self.vehicles = [len(world.road.vehicles)]

    def advance(self, seconds: float) -> tuple[float, float, float]:
        """Drive ``seconds`` simulated seconds -> (simulated s, wall s, CPU s), resets excluded."""
        world, agent = self.world, self.agent
        n = int(round(seconds * self.hz))

        def reset():
            self.seed += 1
            world.reset(self.seed)
            agent.reset(world)
            self.vehicles.append(len(world.road.vehicles))
            self.k = 0

        def step():
            if self.every and self.k % self.every == 0:
                world.observe()
            world.step(*agent.control(world))
            self.k += 1

        return (n / self.hz, *_drive(n, lambda: world.done, reset, step, self.resets))


class Stock:
    """highway-v0 with a constant action (IDLE), advanced a few simulated seconds at a time."""

    def __init__(self, seed: int):
        import gymnasium as gym
        import highway_env  # noqa: F401  (registers highway-v0)

        self.env = gym.make("highway-v0")
        cfg = self.env.unwrapped.config
        self.pf, self.sf = cfg["policy_frequency"], cfg["simulation_frequency"]
        self.vehicles = [cfg["vehicles_count"] + 1]
        self.idle = self.env.unwrapped.action_type.actions_indexes["IDLE"]
        self.name, self.obs_hz, self.seed, self.history_s = "highway-v0 (stock)", self.pf, seed, None
        self.env.reset(seed=seed)
        self.done = False
        self.resets: list[float] = []

    def advance(self, seconds: float) -> tuple[float, float, float]:
        n = int(round(seconds * self.pf))

        def reset():
            self.seed += 1
            self.env.reset(seed=self.seed)

        def step():
            _, _, terminated, truncated, _ = self.env.step(self.idle)
            self.done = terminated or truncated

        return (n / self.pf, *_drive(n, lambda: self.done, reset, step, self.resets))

    def observe_ms(self) -> float:
        """One Kinematics observation, CPU ms."""
        obs_type = self.env.unwrapped.observation_type
        t0 = time.process_time()
        for _ in range(100):
            obs_type.observe()
        return (time.process_time() - t0) * 10.0


def run_rounds(runners: dict, seconds: float, chunk: float) -> dict:
    """Advance every runner ``chunk`` simulated seconds per round, round after round, until
    each has driven ``seconds``: a change in the machine's load reaches all of them within a
    round. -> key -> chunk results [(simulated s, wall s, CPU s)]."""
    out = {key: [] for key in runners}
    for _ in range(max(int(round(seconds / chunk)), 1)):
        for key, r in runners.items():
            out[key].append(r.advance(chunk))
    return out


def summarise(runner, chunks: list, stock_chunks: list | None) -> dict:
    """A table row from a runner's chunks: rates over all of them, and ours/stock as the
    median over rounds of the round's ratio."""
    sim, wall, cpu = (float(sum(c[i] for c in chunks)) for i in range(3))
    row = {
        "env": runner.name,
        "obs_hz": runner.obs_hz,
        "sim_s": sim,
        "wall_s": wall,
        "cpu_s": cpu,
        "rate_wall": sim / wall,
        "rate_cpu": sim / max(cpu, 1e-9),
        "episodes": 1 + len(runner.resets),
        "reset_ms": float(np.median(runner.resets)) if runner.resets else float("nan"),
        "vehicles": int(np.median(runner.vehicles)),
        "history_s": runner.history_s,
    }
    if stock_chunks is not None:
        r_cpu = [(c[0] / c[2]) / (s[0] / s[2]) for c, s in zip(chunks, stock_chunks)]
        r_wall = [(c[0] / c[1]) / (s[0] / s[1]) for c, s in zip(chunks, stock_chunks)]
        row["x_cpu"], row["x_wall"] = float(np.median(r_cpu)), float(np.median(r_wall))
        row["x_cpu_q"] = (float(np.percentile(r_cpu, 25)), float(np.percentile(r_cpu, 75)))
    return row


def time_observation(task: str, seed: int, n: int = 300, history_s: float = 1.0) -> dict:
    """CPU cost of one ``World.observe()`` along a drive (the median over every other of
    ``n`` steps), of the raster alone there, and of a reset (the median over 20 seeds)."""
    from rip_core.world.expert import Autopilot

    world = _world(task, history_s)
    world.reset(seed)
    agent = Autopilot()
    agent.reset(world)
    world.observe()  # warm (static map raster is cached per map)
    each = []
    for k in range(n):
        if world.done:
            world.reset(seed + 100 + k)
            agent.reset(world)
        if k % 2 == 0:
            t0 = time.process_time()
            world.observe()
            each.append((time.process_time() - t0) * 1000)
        world.step(*agent.control(world))
    obs_ms = float(np.median(each))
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


def scan_vehicles(counts: list[int], seconds: float, chunk: float, seed: int, traffic_arrays: bool = True, task: str = "Town-v0") -> list[dict]:
    """CPU time of a control step (autopilot + world step, observations off) with N vehicles
    on ``task``'s map (the ego and N - 1 traffic cars), the counts advanced in rounds; the
    marginal cost of a vehicle from the same round's neighbouring counts."""
    from rip_core.world.tasks import get_task

    base = get_task(task)
    runners = {}
    for n in counts:
        traffic = dataclasses.replace(base.traffic, count=n - 1 - base.traffic.on_route)
        runners[n] = Ours(dataclasses.replace(base, id=f"ripdash/{base.short_id.split('-')[0]}{n}cars-v0", traffic=traffic), 0, seed, traffic_arrays=traffic_arrays)
    chunks = run_rounds(runners, seconds, chunk)
    rows = []
    for n, r in runners.items():
        step_ms = [1000 * c[2] / (c[0] * r.hz) for c in chunks[n]]  # per round
        vehicles = int(np.median(r.vehicles))
        rows.append({"n": n, "vehicles": vehicles, "sim_s": sum(c[0] for c in chunks[n]), "step_ms": float(np.median(step_ms)), "per_vehicle_us": float(np.median(step_ms)) * 1000 / vehicles, "_rounds": step_ms})
    for a, b in zip(rows, rows[1:]):
        d = np.array(b["_rounds"]) - np.array(a["_rounds"])
        b["marginal_us"] = float(np.median(d)) * 1000 / max(b["vehicles"] - a["vehicles"], 1)
    for b in rows[1:]:  # per vehicle added to the smallest count: wider differences, steadier
        d = np.array(b["_rounds"]) - np.array(rows[0]["_rounds"])
        b["added_us"] = float(np.median(d)) * 1000 / max(b["vehicles"] - rows[0]["vehicles"], 1)
    for r in rows:
        del r["_rounds"]
    return rows


def time_rip_bench(args: str, workers: int = 2) -> dict:
    """Wall time of ``rip bench ARGS --workers N`` into a fresh folder."""
    with tempfile.TemporaryDirectory(prefix="bench_sim_rip_") as out:
        cmd = [sys.executable, "-m", "rip_core.cli", "bench", *shlex.split(args), "--workers", str(workers), "--out", out, "--quiet"]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True)
        return {"args": args, "workers": workers, "wall_s": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per configuration")
    ap.add_argument("--chunk", type=float, default=5.0, help="simulated seconds per configuration and round (at most --seconds)")
    ap.add_argument("--repeat", type=int, default=1, help="drive every configuration --repeat x --seconds in all (more rounds)")
    ap.add_argument("--seed", type=int, default=0, help="first episode seed (later episodes: seed+1, ...)")
    ap.add_argument("--tasks", default=",".join(TASKS), help="comma list of our task ids")
    ap.add_argument("--no-stock", action="store_true", help="skip highway-v0")
    ap.add_argument("--cpu", type=int, default=None, help="pin this process to one CPU core")
    ap.add_argument("--json", default=None, help="also write the rows to this file")
    ap.add_argument("--history-s", default="1.0", help="comma list of the raster's motion-channel look-back (s); 0 = the 4-channel raster without it; '1,0' measures both in one run (default %(default)s, the world's)")
    ap.add_argument("--vehicles", default="10,20,40,80", help="vehicle counts of the scan on Town's map ('' to skip)")
    ap.add_argument("--scan-seconds", type=float, default=None, help="simulated seconds per scan count (default --seconds)")
    ap.add_argument("--reference", action="store_true", help="scan the per-vehicle reference traffic too (at most 20 simulated s a count)")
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
    if args.chunk <= 0 or args.seconds <= 0 or args.repeat < 1:
        ap.error("--seconds and --chunk take simulated seconds > 0, --repeat a count >= 1")
    args.chunk = min(args.chunk, args.seconds)
    args.seconds *= args.repeat

    import highway_env

    load0 = os.getloadavg()
    rounds = max(int(round(args.seconds / args.chunk)), 1)
    print(f"# bench_sim: {args.seconds:g} simulated s per config in {rounds} rounds of {args.chunk:g} s, seed {args.seed}, python {platform.python_version()}, highway-env {getattr(highway_env, '__version__', '1.12')}, {os.cpu_count()} cores, load {load0[0]:.2f}", flush=True)
    runners = {}
    if not args.no_stock:
        runners["stock"] = Stock(args.seed)
    for task in tasks:
        for obs_hz in OBS_MODES:
            for h in looks if obs_hz else looks[:1]:  # no observations: the look-back costs nothing
                runners[(task, obs_hz, h)] = Ours(task, obs_hz, args.seed, h)
    chunks = run_rounds(runners, args.seconds, args.chunk)
    stock_chunks = chunks.get("stock")
    rows = [summarise(runners[k], chunks[k], None if k == "stock" else stock_chunks) for k in runners]
    stock = rows[0] if stock_chunks is not None else None
    stock_obs_ms = runners["stock"].observe_ms() if stock else None
    obs_rows = [time_observation(t, args.seed, history_s=h) for t in tasks for h in looks]
    scan_s = args.scan_seconds or args.seconds
    scan = scan_vehicles(counts, scan_s, args.chunk, args.seed) if counts else []
    ref_scan = scan_vehicles(counts, min(scan_s, 20.0), args.chunk, args.seed, traffic_arrays=False) if (counts and args.reference) else []
    rip = time_rip_bench(args.rip_bench) if args.rip_bench else None

    print()
    print(f"load average {load0[0]:.1f} at the start, {os.getloadavg()[0]:.1f} at the end, on {os.cpu_count()} cores")
    print()
    print("| env | observations | sim s | wall s | sim s / wall s | sim s / CPU s | ours/stock (wall) | ours/stock (CPU), quartiles over rounds | episodes | vehicles | reset CPU ms |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        reset = "-" if r["episodes"] == 1 else f"{r['reset_ms']:.1f}"
        obs = f"Kinematics @ {r['obs_hz']} Hz" if r is stock else (f"{5 if r['history_s'] > 0 else 4}-channel raster @ {r['obs_hz']} Hz" if r["obs_hz"] else "none")
        xw = f"{r['x_wall']:.1f}x" if "x_wall" in r else "-"
        xc = f"{r['x_cpu']:.1f}x ({r['x_cpu_q'][0]:.1f}-{r['x_cpu_q'][1]:.1f})" if "x_cpu" in r else "-"
        print(f"| {r['env']} | {obs} | {r['sim_s']:.0f} | {r['wall_s']:.2f} | {r['rate_wall']:.1f} | {r['rate_cpu']:.1f} | {xw} | {xc} | {r['episodes']} | {r['vehicles']} | {reset} |")
    print()
    print("| env | raster channels | one World.observe() CPU ms | raster alone ms | reset CPU ms (median of 20) | vehicles |")
    print("|---|---:|---:|---:|---:|---:|")
    for o in obs_rows:
        print(f"| {o['env']} | {o['channels']} | {o['observe_ms']:.2f} | {o['raster_ms']:.2f} | {o['reset_ms']:.1f} | {o['vehicles']} |")
    if stock:
        print(f"| highway-v0 (stock Kinematics) | - | {stock_obs_ms:.2f} | - | {stock['reset_ms']:.1f} | {stock['vehicles']} |")
    for label, sc in (("array traffic", scan), ("per-vehicle reference", ref_scan)):
        if not sc:
            continue
        print()
        print(f"Vehicles on Town's map, {label}, observations off ({sc[0]['sim_s']:.0f} simulated s each, medians over rounds):")
        print()
        print(f"| vehicles | control step CPU ms | per vehicle-step us | us per vehicle-step added since the last row | us per vehicle-step added to {sc[0]['vehicles']} |")
        print("|---:|---:|---:|---:|---:|")
        for r in sc:
            m = f"{r['marginal_us']:.1f}" if "marginal_us" in r else "-"
            ad = f"{r['added_us']:.1f}" if "added_us" in r else "-"
            print(f"| {r['vehicles']} | {r['step_ms']:.3f} | {r['per_vehicle_us']:.1f} | {m} | {ad} |")
    if rip:
        print(f"\n`rip bench {rip['args']} --workers {rip['workers']}`: {rip['wall_s']:.1f} s wall")

    print("\ntargets:")
    for (task, hz), (rate, times) in TARGETS.items():
        r = next((r for r in rows if r["env"] == task and r["obs_hz"] == hz and r["history_s"] == looks[0]), None)
        if r is None:
            continue
        x = r.get("x_cpu", float("nan"))
        ok = r["rate_cpu"] >= rate and (not stock or x >= times)
        print(f"  {task} (raster @ {hz} Hz) >= {rate:g} sim s per CPU s and >= {times:g}x stock: {'met' if ok else 'NOT met'} ({r['rate_cpu']:.1f}, {x:.1f}x)")
    added = [r["added_us"] for r in scan if "added_us" in r]
    if len(added) >= 2:
        placed = f"{scan[0]['vehicles']} to {scan[-1]['vehicles']} vehicles placed ({counts[0]} to {counts[-1]} asked)"
        if min(added) <= 0:
            print(f"  cost per added vehicle-step flat within {FLAT}x, {placed}: not measurable in so short a run ({', '.join(f'{m:.1f}' for m in added)} us)")
        else:
            spread = max(added) / min(added)
            print(f"  cost per added vehicle-step flat within {FLAT}x, {placed}: {'met' if spread <= FLAT else 'NOT met'} ({spread:.2f}x: {', '.join(f'{m:.1f}' for m in added)} us per vehicle added to {scan[0]['vehicles']})")
    town = next((o for o in obs_rows if o["env"] == "Town-v0"), None)
    if town:
        print(f"  one World.observe() on Town < {OBSERVE_MS} ms: {'met' if town['observe_ms'] < OBSERVE_MS else 'NOT met'} ({town['observe_ms']:.2f} ms)")
        print(f"  a Town reset < {RESET_MS:g} ms: {'met' if town['reset_ms'] < RESET_MS else 'NOT met'} ({town['reset_ms']:.1f} ms)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "observation": obs_rows, "scan": scan, "reference_scan": ref_scan, "rip_bench": rip, "seconds": args.seconds, "chunk": args.chunk, "seed": args.seed, "load": [load0[0], os.getloadavg()[0]]}, f, indent=1, default=str)


if __name__ == "__main__":
    main()
