"""What the Hills grades do to driving: stopping distance, coasting and the autopilot's
speed, on each Hills task against the same roads built flat. No traffic, no randomness
beyond the (fixed) start; figures are physics of the world, not a speed benchmark.

    .venv/bin/python benchmarks/hills_dynamics.py

Per task: the steepest grade on the route; the full-braking (-6 m/s2) stopping distance
from 9 m/s starting 5 m before the steepest descent (flat: 6.75 m); the speed of a car
that coasts (zero command) from 9 m/s at the start, at its slowest point and at the end;
and the privileged autopilot's time over the route and slowest speed past the start
(it compensates the grade within its 3 m/s2 / -6 m/s2 limits). Prints a Markdown table.
"""

from __future__ import annotations

import numpy as np

from rip_core.world.env import World, WorldConfig
from rip_core.world.expert import Autopilot
from rip_core.world.roads import build_map, hills_spec
from rip_core.world.tasks import task_ids


def _world(task: str, flat: bool) -> World:
    w = World(task, WorldConfig(traffic=False))
    if flat:
        spec = hills_spec(w.task.builder_args[0])
        spec.elevation = None
        rm = build_map(spec)
        w.road_map = rm
        from rip_core.world.observe import Observer

        w.observer = Observer(rm, w.config.obs)
    w.reset(0)
    return w


def _put(w: World, s: float, speed: float) -> None:
    w.ego.position = w.route.position_at(s)
    w.ego.heading = float(w.route.heading_at(s))
    w.ego.speed = float(speed)
    w.ego.s = float(s)


def stopping(w: World, s: float) -> float:
    _put(w, s, 9.0)
    p0 = w.ego.position.copy()
    while w.ego.speed > 0.0:
        w.ego.set_control(-6.0, 0.0)
        w.road.step(w.dt)
    return float(np.linalg.norm(w.ego.position - p0))


def coast(w: World) -> tuple[float, float, float]:
    """Zero command from 9 m/s at the start, steering along the route -> (min speed, where [m], end speed or 0 if it stalls)."""
    from rip_core.world.traffic import RouteDriver

    _put(w, w.s0, 9.0)
    vmin, where = 9.0, 0.0
    for _ in range(int(120 / w.dt)):
        w.ego.set_control(0.0, RouteDriver.steering(w.ego))
        w.road.step(w.dt)
        w.ego.on_state_update()
        if w.ego.speed < vmin:
            vmin, where = w.ego.speed, w.ego.s - w.s0
        if w.ego.speed <= 0.0 or w.ego.s >= w.dest_s:
            break
    return vmin, where, (w.ego.speed if w.ego.s >= w.dest_s else 0.0)


def autopilot(w: World) -> tuple[float, float, bool]:
    ap = Autopilot()
    ap.reset(w)
    speeds = []
    while not w.done:
        acc, steer = ap.control(w)
        w.step(acc, steer)
        speeds.append(w.ego.speed)
    sp = np.array(speeds)
    return w.t, float(sp[int(5 / w.dt) : -int(5 / w.dt)].min()), bool(w.success)


def main() -> None:
    rows = ["| task | steepest grade | stop from 9 m/s, downhill (flat) | coasting from 9 m/s: slowest (at) / end speed | flat coasting end speed | autopilot time (flat) | autopilot slowest past 5 s (flat) |", "|---|---:|---:|---:|---:|---:|---:|"]
    for task in task_ids("Hills"):
        w = _world(task, flat=False)
        ss = np.linspace(10.0, w.dest_s - 10.0, 400)
        g = np.array([w.road_map.grade(w.route.position_at(s), float(w.route.heading_at(s))) for s in ss])
        s_down = float(ss[np.argmin(g)]) - 5.0
        d_hill = stopping(w, s_down)
        f = _world(task, flat=True)
        d_flat = stopping(f, s_down)
        vmin, at, vend = coast(_world(task, flat=False))
        fmin, _, fend = coast(_world(task, flat=True))
        t_h, vm_h, ok_h = autopilot(_world(task, flat=False))
        t_f, vm_f, ok_f = autopilot(_world(task, flat=True))
        rows.append(
            f"| {task} | +{g.max() * 100:.0f} / {g.min() * 100:.0f} % | {d_hill:.1f} m ({d_flat:.1f} m) | {vmin:.1f} m/s ({at:.0f} m) / {vend:.1f} m/s | {fend:.1f} m/s | "
            f"{t_h:.1f} s{'' if ok_h else ' (failed)'} ({t_f:.1f} s) | {vm_h:.1f} m/s ({vm_f:.1f} m/s) |"
        )
    print("\n".join(rows))


if __name__ == "__main__":
    main()
