"""Reference trajectories of the traffic simulation: what the trajectory-equality tests
compare the simulator against.

``record_autopilot(task, seed)`` drives the autopilot on a task for ``steps`` control
steps (60 s at 10 Hz); an episode that ends early is followed by the next seed's, so
every task covers the full minute. It returns arrays:

* ``ego [S, 4]``: the ego's x, y, heading, speed after every step;
* ``sums [S, 4]``: the sums of x, y, heading and speed over the traffic after every
  step (cars in uid order), so a deviation of any car at any step shows;
* ``cars [R, 5]`` and ``car_step [R]``: every traffic car (uid, x, y, heading, speed)
  each second (every ``every``-th step);
* ``episodes [E, 6]``: per episode its seed, steps, success, infractions, collisions,
  traffic cars at the start.

``record_agent(name, task, seed)`` drives a learned agent (``rip_core.agents``) for one
episode and returns the ego and traffic sums the same way.

``machine()`` names what the numbers depend on beyond the code: the CPU targets NumPy's
float64 loops dispatch to (its AVX-512 and AVX2 ``sin``/``arctan``/... differ in the last
bit, and over a minute a last bit can flip a yield decision) and the planner's loop and
numba target (the learned agents' plans). The fixture stores the recording machine's
(``meta/machine``); its trajectories are comparable where ``machine()`` is the same.

    .venv/bin/python tests/traffic_reference.py  # writes tests/fixtures/traffic_reference.npz
    .venv/bin/python tests/traffic_reference.py --agents  # the learned agents' part again, for new shipped models

The fixture was written by the per-vehicle traffic code this simulator replaced; the
array-based traffic must reproduce it (``tests/test_traffic.py``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "traffic_reference.npz"
STEPS = 600  # 60 s at 10 Hz
EVERY = 10  # full traffic state once a second
#: learned agents whose episodes are pinned too: (agent, task, seed)
AGENT_CASES = (("dim", "Town-v0", 0), ("dim", "BusyTown0-v0", 1), ("rip-wcm", "Town-v0", 2), ("rip-wcm", "Roundabouts1-v0", 0))
AGENT_STEPS = 300  # 30 s


def _state(world) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ego [4], traffic sums [4], cars [M, 5] in uid order) of a world now."""
    ego = world.ego
    cars = sorted(world.traffic(), key=lambda v: v.uid)
    rows = np.array([[v.uid, v.position[0], v.position[1], v.heading, v.speed] for v in cars], dtype=np.float64).reshape(-1, 5)
    sums = np.zeros(4)
    for r in rows:  # a fixed order, so the sums are the same wherever they are taken
        sums += r[1:]
    return np.array([ego.position[0], ego.position[1], ego.heading, ego.speed], dtype=np.float64), sums, rows


def record_autopilot(task: str, seed: int = 0, steps: int = STEPS, every: int = EVERY, traffic_arrays: bool = True) -> dict:
    from rip_core.world.env import World, WorldConfig
    from rip_core.world.expert import Autopilot

    world = World(task, WorldConfig(traffic_arrays=traffic_arrays))
    agent = Autopilot()
    ep_seed = seed
    world.reset(ep_seed)
    agent.reset(world)
    episodes = [[ep_seed, 0, 0, 0, 0, len(world.traffic())]]
    ego, sums, cars, car_step = [], [], [], []
    for k in range(steps):
        if world.done:
            s = world.summary()
            episodes[-1][1:5] = [round(world.t * world.config.sim_hz), s["success"], s["infractions"], s["infractions_by_kind"]["collision"]]
            ep_seed += 1
            world.reset(ep_seed)
            agent.reset(world)
            episodes.append([ep_seed, 0, 0, 0, 0, len(world.traffic())])
        world.step(*agent.control(world))
        e, su, rows = _state(world)
        ego.append(e)
        sums.append(su)
        if k % every == every - 1:
            cars.append(rows)
            car_step.append(np.full(len(rows), k))
    s = world.summary()
    episodes[-1][1:5] = [round(world.t * world.config.sim_hz), s["success"], s["infractions"], s["infractions_by_kind"]["collision"]]
    return {
        "ego": np.array(ego),
        "sums": np.array(sums),
        "cars": np.vstack(cars),
        "car_step": np.concatenate(car_step),
        "episodes": np.array(episodes, dtype=np.float64),
    }


def record_agent(name: str, task: str, seed: int, steps: int = AGENT_STEPS, traffic_arrays: bool = True) -> dict:
    from rip_core.agents import AgentSpec, build_agent
    from rip_core.loop.episode import Episode
    from rip_core.world.env import WorldConfig

    agent, tracker = build_agent(AgentSpec(name, seed=seed))
    ep = Episode(task, agent, seed=seed, tracker=tracker, world_config=WorldConfig(traffic_arrays=traffic_arrays))
    ego, sums = [], []
    while not ep.done and len(ego) < steps:
        ep.step()
        e, su, _ = _state(ep.world)
        ego.append(e)
        sums.append(su)
    s = ep.summary()
    return {"ego": np.array(ego), "sums": np.array(sums), "summary": np.array([len(ego), s["success"], s["infractions"]], dtype=np.float64)}


#: NumPy float64 loops the simulation calls
UFUNCS = "sin|cos|tan|arctan|arctan2|arcsin|hypot|exp|sqrt|power|remainder|floor"


def machine() -> dict:
    """What the recorded numbers depend on beyond the code (see the module docstring)."""
    import llvmlite.binding as llvm
    import numpy as np

    from rip_core.plan.planners import planner_loop

    info = np.lib.introspect.opt_func_info(func_name=UFUNCS, signature="float64")
    numpy_loops = {name: {sig: d["current"] for sig, d in sigs.items()} for name, sigs in sorted(info.items())}
    return {"numpy": np.__version__, "numpy_loops": numpy_loops, "planner_loop": planner_loop(), "numba_cpu": llvm.get_host_cpu_name()}


def models() -> dict:
    """The sha256 of the shipped checkpoints the learned agents drive with."""
    from rip_core.bench.publish import sha256
    from rip_core.learn.checkpoint import default_checkpoint

    return {kind: sha256(default_checkpoint(kind)) for kind in ("ensemble", "dim")}


def task_list() -> list[str]:
    from rip_core.world.tasks import TASKS

    return [t.split("/", 1)[-1] for t in TASKS]


def write(path: Path = FIXTURE, agents_only: bool = False) -> None:
    """Record the fixture with the per-vehicle reference step
    (``WorldConfig(traffic_arrays=False)``). ``agents_only``: keep the autopilot's
    trajectories of the fixture at ``path`` (recorded by the per-vehicle code before the
    array step) and record only the learned agents' episodes again, for shipped models
    that changed."""
    import torch

    torch.set_num_threads(1)
    out = {}
    if agents_only:
        old = np.load(path)
        if json.loads(str(old["meta/machine"])) != machine():
            raise SystemExit(f"{path} was recorded on another machine (meta/machine): record the whole fixture here instead")
        out = {k: old[k] for k in old.files if not k.startswith("agent/") and k != "meta/models"}
    else:
        for task in task_list():
            r = record_autopilot(task, traffic_arrays=False)
            for k, v in r.items():
                out[f"{task}/{k}"] = v
            print(task, r["episodes"].tolist(), flush=True)
    for name, task, seed in AGENT_CASES:
        r = record_agent(name, task, seed, traffic_arrays=False)
        for k, v in r.items():
            out[f"agent/{name}/{task}/{seed}/{k}"] = v
        print(name, task, seed, r["summary"].tolist(), flush=True)
    out["meta/machine"] = np.array(json.dumps(machine(), sort_keys=True))
    out["meta/models"] = np.array(json.dumps(models(), sort_keys=True))
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **out)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    args = [a for a in sys.argv[1:] if a != "--agents"]
    write(Path(args[0]) if args else FIXTURE, agents_only="--agents" in sys.argv[1:])
