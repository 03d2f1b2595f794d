"""The PID plan follower (Assumption 2): synthetic plans in a real World, the
expert's own plans executed in copies of the world, and a closed-loop episode
driven from autopilot plans through the tracker."""

from __future__ import annotations

import numpy as np
import pytest

from rip_core.loop.episode import Episode
from rip_core.bench.tracking import expert_plan_agent, tracking_error
from rip_core.world.control import Tracker, TrackerConfig
from rip_core.world.env import World, WorldConfig
from rip_core.world.expert import Autopilot
from rip_core.world.geometry import world_to_ego

DT_PLAN = 0.5


def _world(task: str = "Town-v0", seed: int = 0) -> World:
    w = World(task, WorldConfig(traffic=False))
    w.reset(seed)
    return w


def _place(w: World, speed: float, position=None, heading=None) -> None:
    ego = w.ego
    if position is not None:
        ego.position = np.array(position, dtype=float)
    if heading is not None:
        ego.heading = float(heading)
    ego.speed = float(speed)
    ego.set_control(0.0, 0.0)


def _drive(w: World, tracker: Tracker, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The ego in a real World (its road, its EgoVehicle model, gravity on hills),
    stepped without the monitor: test paths leave the route on purpose.
    -> (positions after each step [steps, 2], speeds [steps])."""
    pos, spd = [], []
    for _ in range(steps):
        acc, steer = tracker.control(w.ego, w.t)
        w.ego.set_control(acc, steer)
        w.road.step(w.dt)
        w.t += w.dt
        pos.append(w.ego.position.copy())
        spd.append(w.ego.speed)
    return np.array(pos), np.array(spd)


def _follow(w: World, plan: np.ndarray, steps: int | None = None, config: TrackerConfig | None = None):
    """Track ``plan`` from the ego's current state; executed positions at the plan's
    time stamps in the ego frame at the start, plus everything driven."""
    tr = Tracker(config)
    p0, h0 = w.ego.position.copy(), float(w.ego.heading)
    tr.set_plan(plan, p0, h0, w.t)
    n = steps if steps is not None else 5 * len(plan)
    pos, spd = _drive(w, tr, n)
    stamps = world_to_ego(pos[4::5][: len(plan)], p0, h0)
    return stamps, world_to_ego(pos, p0, h0), spd


def test_straight_constant_speed_plan():
    w = _world()
    _place(w, 8.0)
    t = DT_PLAN * np.arange(1, 9)
    plan = np.stack([8.0 * t, np.zeros_like(t)], axis=1)
    got, _, spd = _follow(w, plan)
    err = np.linalg.norm(got - plan, axis=1)
    assert err.max() < 0.02, err
    assert abs(spd[-1] - 8.0) < 0.05


def test_accelerating_plan_from_a_different_speed():
    w = _world(seed=1)
    _place(w, 3.0)
    t = DT_PLAN * np.arange(1, 9)
    plan = np.stack([3.0 * t + 0.5 * 1.2 * t**2, np.zeros_like(t)], axis=1)  # 3 -> 7.8 m/s
    got, _, spd = _follow(w, plan)
    assert np.linalg.norm(got - plan, axis=1).max() < 0.05
    assert abs(spd[-1] - 7.8) < 0.3


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_curved_plan_on_a_circle(side):
    R, v = 20.0, 7.0  # 2.45 m/s2 lateral
    w = _world()
    _place(w, v)
    th = v * DT_PLAN * np.arange(1, 9) / R
    plan = np.stack([R * np.sin(th), side * R * (1 - np.cos(th))], axis=1)
    got, path, _ = _follow(w, plan)
    err = np.linalg.norm(got - plan, axis=1)
    assert err.max() < 0.1, err
    # every driven point is on the circle (centre at (0, side R)) within 10 cm
    radius = np.linalg.norm(path - np.array([0.0, side * R]), axis=1)
    assert np.abs(radius - R).max() < 0.1


def test_short_and_long_plans_and_running_past_the_end():
    w = _world()
    _place(w, 6.0)
    # a 12-point (6 s) plan is followed to its end
    t = DT_PLAN * np.arange(1, 13)
    plan = np.stack([6.0 * t, np.zeros_like(t)], axis=1)
    got, _, _ = _follow(w, plan)
    assert np.linalg.norm(got - plan, axis=1).max() < 0.02
    # a 2-point plan: past its end the final velocity is extrapolated (straight, 6 m/s) ...
    w = _world()
    _place(w, 6.0)
    plan = np.array([[3.0, 0.0], [6.0, 0.0]])
    _, path, spd = _follow(w, plan, steps=30)
    assert abs(path[-1, 0] - 18.0) < 0.1 and abs(path[-1, 1]) < 0.02 and abs(spd[-1] - 6.0) < 0.05
    # ... or, with extrapolate=False, the car stops at the last point and holds
    w = _world()
    _place(w, 6.0)
    _, path, spd = _follow(w, plan, steps=40, config=TrackerConfig(extrapolate=False))
    assert spd[-10:].max() == 0.0
    assert 5.5 < path[-1, 0] < 7.0


def test_stop_plan_stops_and_holds_without_creeping():
    w = _world()
    _place(w, 8.0)
    t = DT_PLAN * np.arange(1, 9)
    s = np.minimum(8.0 * t - t**2, 16.0)  # 2 m/s2 to rest at 16 m after 4 s
    plan = np.stack([s, np.zeros_like(s)], axis=1)
    got, path, spd = _follow(w, plan, steps=70)  # 3 s past the plan's end
    assert np.linalg.norm(got - plan, axis=1).max() < 0.15
    assert spd[40:].max() == 0.0  # at rest from the plan's end on
    assert np.ptp(path[40:, 0]) == 0.0  # not a millimetre of creep
    assert abs(path[-1, 0] - 16.0) < 0.2


def _replan_from_rest(config: TrackerConfig, plan: np.ndarray, seconds: float = 6.0) -> np.ndarray:
    """A learned planner's habit: the same gently starting plan at every decision (5 Hz),
    from rest. -> speeds after every control step."""
    w = _world()
    _place(w, 0.0)
    tr = Tracker(config)
    spd = []
    for _ in range(int(round(seconds * 5))):
        tr.set_plan(plan, w.ego.position.copy(), float(w.ego.heading), w.t)
        spd.extend(_drive(w, tr, 2)[1])
    return np.array(spd)


def test_a_gentle_start_from_rest_is_followed_with_min_stop_segments_2():
    s = np.array([0.08, 0.6, 1.5, 2.7, 4.2, 6.0, 8.1, 10.5])  # 0.16 m/s over the first 0.5 s, then ~1 m/s2
    plan = np.stack([s, np.zeros_like(s)], axis=1)
    # one slow first segment is a stop: replanned every 0.2 s, it is held at rest for ever
    held = _replan_from_rest(TrackerConfig(), plan)
    assert held.max() == 0.0
    # a stop must last two segments (1 s): the car rolls off at the plan's first speed
    # (the same plan every 0.2 s asks for no more than that: a model's next plan would)
    moved = _replan_from_rest(TrackerConfig(min_stop_segments=2), plan)
    assert moved[-1] > 0.05 and (moved[-10:] > 0.05).all()
    # a real wait (three slow segments, 1.5 s) is still held before the car goes
    wait = np.array([0.0, 0.02, 0.04, 0.5, 1.4, 2.6, 4.1, 5.9])
    w = _world()
    _place(w, 0.0)
    _, path, spd = _follow(w, np.stack([wait, np.zeros_like(wait)], axis=1), steps=40, config=TrackerConfig(min_stop_segments=2))
    assert spd[:12].max() == 0.0 and np.ptp(path[:12, 0]) == 0.0  # at rest through the wait
    assert spd[-1] > 0.5  # and off afterwards


def test_degenerate_plan_at_the_origin_brakes_to_rest():
    w = _world()
    _place(w, 5.0)
    _, path, spd = _follow(w, np.zeros((8, 2)), steps=30)
    assert spd[10:].max() == 0.0  # full braking: 5 m/s to rest within 1 s
    assert path[-1, 0] < 3.0 and np.ptp(path[10:, 0]) == 0.0


def test_stop_and_hold_on_a_downhill():
    w = World("Hills1-v0", WorldConfig(traffic=False))
    w.reset(0)
    route = w.route
    ss = np.linspace(10.0, route.length - 10.0, 400)
    grades = [w.road_map.grade(route.position_at(s), float(route.heading_at(s))) for s in ss]
    s_steep = ss[int(np.argmin(grades))]
    assert min(grades) < -0.05  # a real downhill
    _place(w, 6.0, route.position_at(s_steep), route.heading_at(s_steep))
    t = DT_PLAN * np.arange(1, 9)
    s = np.minimum(6.0 * t - 0.75 * t**2, 12.0)  # 1.5 m/s2 to rest at 12 m
    got, path, spd = _follow(w, np.stack([s, np.zeros_like(s)], axis=1), steps=60)
    assert spd[40:].max() == 0.0 and np.ptp(path[40:, 0]) == 0.0  # gravity does not roll it on
    assert abs(path[-1, 0] - 12.0) < 0.3


def _hill_and_flat():
    """Hills1 without traffic, and the same roads built flat (for a same-state comparison)."""
    from rip_core.world.roads import build_map, hills_spec

    w = World("Hills1-v0", WorldConfig(traffic=False))
    w.reset(0)
    spec = hills_spec(1)
    spec.elevation = None
    return w, build_map(spec)


def test_the_tracker_gets_no_grade_feedback_only():
    w, flat_map = _hill_and_flat()
    route = w.route
    ss = np.linspace(10.0, route.length - 10.0, 300)
    grades = [w.road_map.grade(route.position_at(s), float(route.heading_at(s))) for s in ss]
    s_up = float(ss[int(np.argmax(grades))])
    assert max(grades) > 0.2
    _place(w, 8.0, route.position_at(s_up), route.heading_at(s_up))
    t = DT_PLAN * np.arange(1, 9)
    plan = np.stack([8.0 * t, np.zeros_like(t)], axis=1)

    def first_control(config, road_map):
        tr = Tracker(config)
        tr.set_plan(plan, w.ego.position, w.ego.heading, w.t)
        w.ego.road_map = road_map
        try:
            return tr.control(w.ego, w.t)
        finally:
            w.ego.road_map = w.road_map

    # by default the command is the same on the 23 % climb as on flat ground: no grade input
    assert first_control(None, w.road_map) == first_control(None, flat_map)
    # the privileged option adds g * grade
    ff = TrackerConfig(grade_feedforward=True)
    assert first_control(ff, w.road_map)[0] > first_control(ff, flat_map)[0] + 1.5
    # feedback alone still follows 8 m/s up the climb, after a lag that shows the slope
    _, path, spd = _follow(w, plan, steps=40)
    assert spd[:5].min() < 7.8  # gravity first pulls the car below the plan
    assert np.all(np.abs(spd[20:] - 8.0) < 0.4), spd
    assert abs(path[-1, 0] - 32.0) < 1.0


@pytest.mark.parametrize(
    "plan, message",
    [
        (np.array([[1.0, 0.0], [np.nan, 0.0]]), "non-finite"),
        (np.array([[1.0, 0.0], [2.0, np.inf]]), "non-finite"),
        (np.zeros((0, 2)), r"\[T, 2\]"),
        (np.zeros((8, 3)), r"\[T, 2\]"),
    ],
)
def test_bad_plans_raise_one_clear_line(plan, message):
    tr = Tracker()
    with pytest.raises(ValueError, match=message) as e:
        tr.set_plan(plan, np.zeros(2), 0.0, 0.0)
    assert "\n" not in str(e.value)


def test_no_plan_yet_holds():
    w = _world()
    assert Tracker().control(w.ego, w.t)[0] < 0


def test_expert_plans_are_executed_closely():
    # Measured (benchmarks/bench_tracker.py): 10 Town seeds, 354 samples: ADE mean 0.019 m,
    # median 0.009, p90 0.039, worst 0.48 (a start from rest: the plan's 0.5 s samples do not
    # say when the car moved off, and at full throttle the lag cannot be made up). These
    # 2 seeds, 33 samples: ADE mean 0.041 / median 0.012, FDE mean 0.043, 1 s mean 0.029.
    # Bounds: ~3-5x those (seed and load variation), all well under 0.5 m.
    r = tracking_error("Town-v0", seeds=[0, 1], every=10)
    assert r["n"] >= 20
    assert r["ade"]["mean"] < 0.15 and r["ade"]["median"] < 0.06
    assert r["fde"]["mean"] < 0.2 and r["err_1s"]["mean"] < 0.15
    assert r["infractions"] == 0


def test_expert_plan_agent_drives_an_episode_through_the_tracker():
    cfg = WorldConfig(town_route=(60.0, 100.0))  # a short route with a junction: ~7 s wall
    direct = Episode("Town-v0", Autopilot(), seed=0, world_config=cfg).run()
    agent = expert_plan_agent()
    assert agent.kind == "planner" and agent.name == "autopilot-plan"
    ep = Episode("Town-v0", agent, seed=0, world_config=cfg, tracker=Tracker())
    out = ep.run()
    assert out["success"] and out["infractions"] == 0, out
    assert out["agent"] == "autopilot-plan"
    assert abs(out["duration_s"] - direct["duration_s"]) < 0.1 * direct["duration_s"] + 0.5
    plans = [r.plan for r in ep.records if r.decision]
    assert all(p.plan.shape == (8, 2) and p.num_candidates == 1 and not p.has_uncertainty for p in plans)  # a bare plan: no u
