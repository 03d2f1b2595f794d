"""Simulation speed: simulated seconds per wall second, one process, one core.

    .venv/bin/python benchmarks/bench_sim.py --seconds 120 --seed 0 --repeat 3

Our env (``rip_core.world.World``, traffic on, the autopilot driving) on
Town-v0, BusyTown0-v0 and Roundabouts1-v0, each with observations built
  * never (``obs 0 Hz``: simulation + autopilot only),
  * every decision step (``obs 5 Hz``, what ``Episode`` does at decision_hz=5),
  * every control step (``obs 10 Hz``, what the gymnasium ``RipDriveEnv.step`` does),
beside stock highway-env 1.12 ``highway-v0`` measured in the same run: default
config (50 vehicles, 4 lanes, simulation_frequency 15 Hz, policy_frequency 1 Hz,
Kinematics observation, DiscreteMetaAction) and a constant action (IDLE).
Simulated seconds = control steps / control frequency (ours: steps / sim_hz;
stock: steps / policy_frequency). Resets are timed apart and excluded from the
rates (an episode that ends is reset and driving goes on with the next seed).

Each configuration runs ``--repeat`` times (same seeds, identical episodes)
and the fastest run is kept, the usual way to read through a machine's noise.
Rates are given per wall second and per CPU second of this process (the second
is steadier on a shared machine); ``ours/stock`` compares both. One
observation build (``World.observe``: raster + goals + ego state) is also timed
alone, as is the stock Kinematics observation.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core: no BLAS thread pools

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402


TASKS = ("Town-v0", "BusyTown0-v0", "Roundabouts1-v0")
OBS_MODES = (0, 5, 10)  # observations per simulated second


def _clock():
    return time.perf_counter(), time.process_time()


def _world(task: str, history_s: float):
    """Our World with traffic (the default config), its raster's motion channel looking
    back ``history_s`` seconds (0: the 4-channel raster without it)."""
    from rip_core.world.env import World, WorldConfig
    from rip_core.world.observe import ObsConfig

    return World(task, WorldConfig(obs=ObsConfig(history_s=history_s)))


def bench_ours(task: str, obs_hz: int, seconds: float, seed: int, history_s: float = 1.0) -> dict:
    from rip_core.world.expert import Autopilot

    world = _world(task, history_s)
    hz = world.config.sim_hz
    if obs_hz and hz % obs_hz:
        raise ValueError(f"obs rate {obs_hz} Hz must divide sim_hz={hz}")
    every = hz // obs_hz if obs_hz else 0
    agent = Autopilot()
    n_steps = int(round(seconds * hz))
    ep_seed = seed
    reset_wall = 0.0
    episodes = 1
    world.reset(ep_seed)
    agent.reset(world)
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
            k = 0
            w0, c0 = _clock()
            reset_wall += w0 - w1
        if every and k % every == 0:
            world.observe()
        acc, steer = agent.control(world)
        world.step(acc, steer)
        k += 1
    w1, c1 = _clock()
    wall += w1 - w0
    cpu += c1 - c0
    return {**_row(task, obs_hz, n_steps / hz, wall, cpu, episodes, reset_wall, len(world.road.vehicles)), "history_s": history_s}


def _row(env: str, obs_hz, sim: float, wall: float, cpu: float, episodes: int, reset_wall: float, vehicles: int) -> dict:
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
        "reset_ms": 1000 * reset_wall / max(episodes - 1, 1) if episodes > 1 else float("nan"),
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
    episodes, reset_wall = 1, 0.0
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
            reset_wall += w0 - w1
        _, _, terminated, truncated, _ = env.step(idle)
        done = terminated or truncated
    w1, c1 = _clock()
    wall += w1 - w0
    cpu += c1 - c0
    # one Kinematics observation alone
    obs_type = env.unwrapped.observation_type
    t0 = time.perf_counter()
    for _ in range(100):
        obs_type.observe()
    obs_ms = (time.perf_counter() - t0) * 10.0
    env.close()
    return {
        **_row("highway-v0 (stock)", pf, n_steps / pf, wall, cpu, episodes, reset_wall, cfg["vehicles_count"] + 1),
        "policy_frequency": pf,
        "simulation_frequency": sf,
        "obs_ms": obs_ms,
    }


def time_observation(task: str, seed: int, n: int = 200, history_s: float = 1.0) -> dict:
    """Mean cost of one ``World.observe()`` (and of the raster alone) mid-episode."""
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
    t0 = time.perf_counter()
    for _ in range(n):
        world.observe()
    obs_ms = (time.perf_counter() - t0) * 1000 / n
    ego = world.ego
    t0 = time.perf_counter()
    for _ in range(n):
        world.observer.raster(ego.position, ego.heading, world.road.vehicles, ego)
    raster_ms = (time.perf_counter() - t0) * 1000 / n
    return {"env": task, "observe_ms": obs_ms, "raster_ms": raster_ms, "vehicles": len(world.road.vehicles), "channels": int(world.observe().raster.shape[0])}


def best(run, repeat: int) -> dict:
    """The fastest (by wall time) of ``repeat`` identical runs."""
    rows = [run() for _ in range(max(repeat, 1))]
    out = min(rows, key=lambda r: r["wall_s"])
    out["runs"] = len(rows)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=120.0, help="simulated seconds per configuration")
    ap.add_argument("--seed", type=int, default=0, help="first episode seed (later episodes: seed+1, ...)")
    ap.add_argument("--tasks", default=",".join(TASKS), help="comma list of our task ids")
    ap.add_argument("--repeat", type=int, default=1, help="runs per configuration; the fastest is kept")
    ap.add_argument("--no-stock", action="store_true", help="skip highway-v0")
    ap.add_argument("--cpu", type=int, default=None, help="pin this process to one CPU core")
    ap.add_argument("--json", default=None, help="also write the rows to this file")
    ap.add_argument("--history-s", default="1.0", help="comma list of the raster's motion-channel look-back (s); 0 = the 4-channel raster without it; '1,0' measures both in one run (default %(default)s, the world's)")
    args = ap.parse_args()
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    try:
        looks = [float(h) for h in args.history_s.split(",") if h.strip()]
    except ValueError:
        ap.error("--history-s takes a comma list of seconds, e.g. 1,0")
    if not looks or any(h < 0 for h in looks):
        ap.error("--history-s takes seconds >= 0, e.g. 1,0")

    import highway_env

    print(f"# bench_sim: {args.seconds:g} simulated s per config, seed {args.seed}, best of {args.repeat}, python {platform.python_version()}, highway-env {getattr(highway_env, '__version__', '1.12')}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}", flush=True)
    rows = []
    stock = None
    if not args.no_stock:
        stock = best(lambda: bench_stock(args.seconds, args.seed), args.repeat)
        rows.append(stock)
        print(f"  stock highway-v0: {stock['rate_wall']:.2f} sim s/wall s (policy_frequency {stock['policy_frequency']} Hz, simulation_frequency {stock['simulation_frequency']} Hz)", flush=True)
    for task in tasks:
        for obs_hz in OBS_MODES:
            for h in looks if obs_hz else looks[:1]:  # no observations: the look-back costs nothing
                r = best(lambda: bench_ours(task, obs_hz, args.seconds, args.seed, h), args.repeat)
                rows.append(r)
                print(f"  {task} obs {obs_hz} Hz, look-back {h:g} s: {r['rate_wall']:.1f} sim s/wall s", flush=True)
    obs_rows = [time_observation(t, args.seed, history_s=h) for t in tasks for h in looks]

    def ratio(r, key):
        return f"{r[key] / stock[key]:.1f}x" if stock and r is not stock else "-"

    print()
    print("| env | observations | sim s | wall s | sim s / wall s | sim s / CPU s | ours/stock (wall) | ours/stock (CPU) | episodes | vehicles | reset ms |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    # (a raster row's observations say its channels: 5 with the motion channel, 4 without)
    for r in rows:
        reset = "-" if r["episodes"] == 1 else f"{r['reset_ms']:.0f}"
        obs = f"Kinematics @ {r['obs_hz']} Hz" if r is stock else (f"{5 if r.get('history_s', 1.0) > 0 else 4}-channel raster @ {r['obs_hz']} Hz" if r["obs_hz"] else "none")
        print(
            f"| {r['env']} | {obs} | {r['sim_s']:.0f} | {r['wall_s']:.2f} | {r['rate_wall']:.1f} | {r['rate_cpu']:.1f} | {ratio(r, 'rate_wall')} | {ratio(r, 'rate_cpu')} | {r['episodes']} | {r['vehicles']} | {reset} |"
        )
    print()
    print("| env | raster channels | one World.observe() ms | raster alone ms | vehicles |")
    print("|---|---:|---:|---:|---:|")
    for o in obs_rows:
        print(f"| {o['env']} | {o['channels']} | {o['observe_ms']:.2f} | {o['raster_ms']:.2f} | {o['vehicles']} |")
    if stock:
        print(f"| highway-v0 (stock Kinematics) | - | {stock['obs_ms']:.2f} | - | {stock['vehicles']} |")
    town = [r for r in rows if r["env"] == "Town-v0" and r["obs_hz"] == 5 and r.get("history_s", 1.0) == looks[0]]
    if town:
        ok = town[0]["rate_wall"] >= 10.0
        print(f"\ntarget Town-v0 (obs 5 Hz) >= 10 sim s per wall s: {'met' if ok else 'NOT met'} ({town[0]['rate_wall']:.1f})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "observation": obs_rows, "seconds": args.seconds, "seed": args.seed}, f, indent=1)


if __name__ == "__main__":
    main()
