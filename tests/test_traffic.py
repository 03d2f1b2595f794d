"""The traffic step on arrays (``rip_core.world.fleet``) gives the same episodes.

Evidence, strongest first:

* the fixture ``fixtures/traffic_reference.npz`` was recorded with the per-vehicle
  traffic code before the array step existed (``traffic_reference.py``): the autopilot on
  all 28 tasks for 60 s, and DIM and RIP-WCM episodes. Ego and traffic must match it to
  1e-6 m (they match to the bit). Its numbers hold on a machine whose NumPy float64
  loops (and, for the learned agents, planner loop) are the recording machine's: NumPy's
  AVX-512 and AVX2 ``sin``/``arctan``/... differ in the last bit, and within a minute
  such a bit flips a yield decision on two tasks, for the old code as for the new.
  Elsewhere these tests skip and say why;
* the per-vehicle reference still runs (``WorldConfig(traffic_arrays=False)``): on seeds
  the fixture never saw, both give the same trajectories, successes and infractions, on
  any CPU;
* the pieces (route search and interpolation, the lane-grid table, the monitor's lane
  projections, the footprint raster) against direct computations.

Budget: the default tests take about 30 s on 2 cores; ``-m slow`` adds every task for
the full 60 s and 10 seeds per family against the reference (several minutes).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rip_core.world.env import World, WorldConfig
from rip_core.world.expert import Autopilot
from rip_core.world.fleet import lane_tables
from rip_core.world.tasks import FAMILIES, TASKS, get_task, task_ids
from rip_core.world.traffic import TrafficVehicle

import json

from traffic_reference import AGENT_CASES, FIXTURE, STEPS, machine, models, record_agent, record_autopilot

TOL = 1e-6  # metres (positions), radians, m/s
#: one task per family, and one whose traffic runs out of patience: the default suite drives
#: these for the full minute
MINUTE = ("Town-v0", "AbnormalTurns5-v0", "BusyTown0-v0", "Hills2-v0", "Roundabouts2-v0", "Roundabouts3-v0")


@pytest.fixture(scope="module")
def recorded():
    """The fixture and whether this machine computes as the recording one did:
    (arrays, numpy loops the same, planner loop the same)."""
    ref = np.load(FIXTURE)
    then, now = json.loads(str(ref["meta/machine"])), machine()
    same_numpy = all(then[k] == now[k] for k in ("numpy", "numpy_loops"))
    return ref, same_numpy, same_numpy and all(then[k] == now[k] for k in ("planner_loop", "numba_cpu"))


@pytest.fixture
def reference(recorded):
    ref, same_numpy, _ = recorded
    if not same_numpy:
        pytest.skip("NumPy's float64 loops here are not the recording machine's (fixture meta/machine): its trajectories may part in the last bit; the tests against the reference step hold")
    return ref


@pytest.fixture
def agent_reference(recorded):
    ref, _, same = recorded
    if not same:
        pytest.skip("NumPy's loops or the planner's loop here are not the recording machine's (fixture meta/machine); test_a_learned_agent_is_the_reference_step holds")
    pinned = json.loads(str(ref["meta/models"])) if "meta/models" in ref.files else None
    assert pinned == models(), "the shipped models are not the ones the fixture's learned-agent episodes were recorded with: record them again with `python tests/traffic_reference.py --agents` (the per-vehicle reference step)"
    return ref


def _check_autopilot(ref, task: str, steps: int) -> None:
    got = record_autopilot(task, steps=steps)
    ego = ref[f"{task}/ego"][:steps]
    assert got["ego"].shape == ego.shape
    assert np.abs(got["ego"] - ego).max() <= TOL, f"{task}: the ego left the reference trajectory"
    cars, at = ref[f"{task}/cars"], ref[f"{task}/car_step"]
    cars = cars[at < steps]
    assert got["cars"].shape == cars.shape, f"{task}: other cars on the road"
    assert np.array_equal(got["cars"][:, 0], cars[:, 0]), f"{task}: other cars on the road"
    assert np.abs(got["cars"][:, 1:] - cars[:, 1:]).max() <= TOL, f"{task}: a traffic car left its reference trajectory"
    n = np.bincount(at[at < steps]).max()
    assert np.abs(got["sums"] - ref[f"{task}/sums"][:steps]).max() <= TOL * n, f"{task}: the traffic deviates between the sampled seconds"
    if steps == STEPS:
        assert np.array_equal(got["episodes"], ref[f"{task}/episodes"]), f"{task}: other outcomes (success, infractions)"


@pytest.mark.parametrize("task", MINUTE)
def test_the_autopilot_drives_the_recorded_minute(reference, task):
    _check_autopilot(reference, task, STEPS)


@pytest.mark.parametrize("task", [t.split("/")[-1] for t in TASKS if t.split("/")[-1] not in MINUTE])
def test_the_autopilot_drives_the_recorded_first_seconds(reference, task):
    _check_autopilot(reference, task, 150)


@pytest.mark.slow
@pytest.mark.parametrize("task", [t.split("/")[-1] for t in TASKS])
def test_the_autopilot_drives_the_recorded_minute_on_every_task(reference, task):
    _check_autopilot(reference, task, STEPS)


def test_a_learned_agent_drives_its_recorded_episode(agent_reference, one_thread):
    _check_agent(agent_reference, AGENT_CASES[3])  # RIP-WCM on a roundabout


@pytest.mark.slow
@pytest.mark.parametrize("case", AGENT_CASES, ids=lambda c: "-".join(map(str, c)))
def test_every_recorded_learned_agent_episode(agent_reference, case, one_thread):
    _check_agent(agent_reference, case)


def _check_agent(ref, case) -> None:
    name, task, seed = case
    got = record_agent(name, task, seed)
    key = f"agent/{name}/{task}/{seed}"
    assert np.array_equal(got["summary"], ref[f"{key}/summary"]), "another outcome"
    assert np.abs(got["ego"] - ref[f"{key}/ego"]).max() <= TOL
    assert np.abs(got["sums"] - ref[f"{key}/sums"]).max() <= TOL * 40


# ------------------------------------------------------------------ against the reference step
def _drive(task: str, seed: int, arrays: bool, max_steps: int) -> tuple[np.ndarray, dict]:
    """The autopilot's episode: (every vehicle's x, y, heading, speed after each step, in uid
    order, stacked [steps * cars, 5] with the uid first; the summary)."""
    w = World(task, WorldConfig(traffic_arrays=arrays))
    a = Autopilot()
    w.reset(seed)
    a.reset(w)
    rows = []
    while not w.done and len(rows) < max_steps:
        w.step(*a.control(w))
        rows.append(sorted((v.uid, *v.position, v.heading, v.speed) for v in w.road.vehicles))
    return np.array([r for step in rows for r in step]), w.summary()


def _same_episode(task: str, seed: int, max_steps: int) -> None:
    ref_traj, ref_sum = _drive(task, seed, False, max_steps)
    traj, summary = _drive(task, seed, True, max_steps)
    assert summary == ref_sum
    assert traj.shape == ref_traj.shape
    assert np.abs(traj - ref_traj).max() <= TOL


def test_a_learned_agent_is_the_reference_step(one_thread):
    """DIM drives the same episode over the array traffic as over the per-vehicle one."""
    from rip_core.agents import AgentSpec, build_agent
    from rip_core.loop.episode import Episode

    runs = []
    for arrays in (False, True):
        agent, tracker = build_agent(AgentSpec("dim", seed=4))
        ep = Episode("BusyTown3-v0", agent, seed=4, world_config=WorldConfig(traffic_arrays=arrays), tracker=tracker)
        rows = []
        while not ep.done and len(rows) < 120:
            rec = ep.step()
            rows.append([*rec.position, rec.heading, rec.speed, *rec.traffic.ravel()])
        runs.append((np.concatenate(rows), ep.summary()))
    (a, sa), (b, sb) = runs
    assert sa == sb and a.shape == b.shape
    assert np.abs(a - b).max() <= TOL


@pytest.mark.parametrize("family", FAMILIES)
def test_array_traffic_is_the_reference_on_new_seeds(family):
    _same_episode(task_ids(family)[-1].split("/")[-1], 101, 120)


@pytest.mark.slow
@pytest.mark.parametrize("family", FAMILIES)
def test_array_traffic_has_the_reference_outcomes_on_10_seeds_per_family(family):
    ids = task_ids(family)
    for k in range(10):
        _same_episode(ids[k % len(ids)].split("/")[-1], 1000 + k, 1500)


def test_a_crowded_road_is_the_reference():
    """40 cars on Town's map, a third of them stopping now and then: leaders everywhere,
    queues and yielding at the junctions."""
    base = get_task("Town-v0")
    spec = dataclasses.replace(base, id="ripdash/Crowded-v0", traffic=dataclasses.replace(base.traffic, count=38, stopping=0.3))
    ref_traj, ref_sum = _drive(spec, 5, False, 150)
    traj, summary = _drive(spec, 5, True, 150)
    assert summary == ref_sum and traj.shape == ref_traj.shape
    assert np.abs(traj - ref_traj).max() <= TOL


@pytest.mark.parametrize("task", ["Roundabouts2-v0", "Roundabouts3-v0"])
def test_the_recorded_minutes_hold_the_patience_rule(task):
    """A driver that waited longer than its patience stops yielding to cars not yet inside
    and commits past the zone: the rule with the most history behind it. It fires within
    the recorded minutes of Roundabouts2 (the autopilot) and Roundabouts3 (traffic cars),
    which the tests above check against the fixture."""
    w = World(task)
    a = Autopilot()
    w.reset(0)
    a.reset(w)
    committed = 0
    for _ in range(300):
        w.step(*a.control(w))
        committed += int(np.isfinite(w.fleet.commit[: w.fleet.m]).sum()) + (a.driver.commit_s is not None)
    assert committed > 0


# ------------------------------------------------------------------ the fleet's pieces
def _drive_both(a: World, b: World, steps: int) -> None:
    """Step two worlds side by side, each under its own autopilot (reset on it now)."""
    pa, pb = Autopilot(), Autopilot()
    pa.reset(a)
    pb.reset(b)
    for _ in range(steps):
        a.step(*pa.control(a))
        b.step(*pb.control(b))


def _busy_world(task: str = "BusyTown3-v0", seed: int = 0, steps: int = 40) -> World:
    w = World(task)
    a = Autopilot()
    w.reset(seed)
    a.reset(w)
    for _ in range(steps):
        w.step(*a.control(w))
    return w


def test_route_search_and_interpolation_are_numpys():
    w = _busy_world()
    f = w.fleet
    rng = np.random.default_rng(0)
    rows = slice(0, f.n)
    paths = [v.path for v in f.rows]
    for _ in range(20):
        x = np.array([rng.uniform(-20, p.length + 20) for p in paths])
        x[::3] = [p.s[rng.integers(len(p.s))] for p in paths[::3]]  # on a knot
        for strict, side in ((True, "left"), (False, "right")):
            want = np.array([np.searchsorted(p.s, xi, side=side) for p, xi in zip(paths, x)])
            assert np.array_equal(f._count(rows, x, strict), want)
        want = np.array([p.position_at(xi) for p, xi in zip(paths, x)])
        gx, gy = f._position_at(rows, x)
        assert np.array_equal(np.stack([gx, gy], axis=1), want)


def test_the_lane_grid_names_every_lane_near_a_point():
    """``LaneTables.near`` may name too many lanes, never too few: every lane with a knot
    within the corridor radius of a point is named by the point's cell."""
    for task in ("Town-v0", "Roundabouts4-v0", "AbnormalTurns6-v0"):
        w = World(task, WorldConfig(traffic=False))
        t = lane_tables(w.road_map)
        lanes = list(w.road_map.lanes.values())
        rng = np.random.default_rng(1)
        knots = np.vstack([ln.points for ln in lanes])
        owner = np.concatenate([np.full(len(ln.points), i) for i, ln in enumerate(lanes)])
        pts = knots[rng.integers(len(knots), size=3000)] + rng.uniform(-t.radius, t.radius, (3000, 2))
        cells = t.cells(pts)
        for p, c in zip(pts, cells):
            close = np.unique(owner[np.hypot(*(knots - p).T) <= t.radius])
            assert t.near[c, close].all()
        assert t.near.mean() < 0.05  # and it is selective


def test_the_monitors_lane_projections_are_each_lanes():
    for task in ("Town-v0", "Roundabouts2-v0"):
        rm = World(task, WorldConfig(traffic=False)).road_map
        b = rm.bounds(5.0)
        rng = np.random.default_rng(2)
        for p in rng.uniform(b[:2], b[2:], (500, 2)):
            got = [(i, s, lat) for i, _, s, lat in rm.lane_offsets(p)]
            assert got == [(i, *rm.lanes[i].local_coordinates(p)) for i in rm.network.lanes_near(p)]


def test_footprints_are_the_cells_inside_each_car():
    """The raster's car layer against the full-grid test of every cell centre."""
    w = _busy_world("BusyTown0-v0", steps=30)
    cfg = w.observer.cfg
    cells = cfg.cell_centres()
    ego = w.ego
    layer = w.observer.raster(ego.position, ego.heading, w.road.vehicles, ego)[2]
    want = np.zeros_like(layer)
    c0, s0 = np.cos(ego.heading), np.sin(ego.heading)
    for v in w.traffic():
        d = v.position - ego.position
        rel = np.array([c0 * d[0] + s0 * d[1], -s0 * d[0] + c0 * d[1]])
        if max(abs(rel[0]), abs(rel[1])) > cfg.size * cfg.res:
            continue
        h = v.heading - ego.heading
        dx, dy = cells[..., 0] - rel[0], cells[..., 1] - rel[1]
        lon, lat = np.cos(h) * dx + np.sin(h) * dy, -np.sin(h) * dx + np.cos(h) * dy
        want[(np.abs(lon) <= v.LENGTH / 2 + cfg.res / 4) & (np.abs(lat) <= v.WIDTH / 2 + cfg.res / 4)] = 1.0
    assert want.sum() > 20
    assert np.array_equal(layer, want)


def test_a_car_keeps_its_state_off_the_road_and_back():
    """Cars read their state from the fleet's rows; one taken off the road keeps it, and put
    back it drives on as if it had stayed (the same episode as a world never touched)."""
    a, b = _busy_world(steps=20), _busy_world(steps=20)
    car = a.traffic()[3]
    before = (car.position.copy(), car.heading, car.speed, car.s, car.driver.wait_time)
    i = a.road.vehicles.index(car)
    a.road.vehicles.remove(car)
    a.fleet.sync(a.road.vehicles)
    assert car.fleet is None
    assert np.array_equal(car.position, before[0]) and (car.heading, car.speed, car.s, car.driver.wait_time) == before[1:]
    a.road.vehicles.insert(i, car)
    _drive_both(a, b, 30)
    assert [(v.uid, *v.position, v.speed) for v in a.road.vehicles] == [(v.uid, *v.position, v.speed) for v in b.road.vehicles]


def test_writing_a_cars_attribute_reaches_the_fleet():
    w = _busy_world(steps=5)
    car = next(v for v in w.traffic() if isinstance(v, TrafficVehicle))
    car.speed = 0.0
    car.target_speed = 0.0
    assert w.fleet.speed[car.row] == 0.0 and car.speed == 0.0
    for _ in range(10):
        w.step(0.0, 0.0)
    assert car.speed < 1.0  # it holds still (it may creep towards its zero target)


def test_a_deep_copy_of_a_world_replays_it():
    """The tracker's tools drive sandbox copies (``copy.deepcopy`` sharing the map): a copy
    replays the original step for step, autopilot and traffic alike."""
    import copy

    w = _busy_world("BusyTown3-v0", steps=25)
    memo = {id(w.road_map): w.road_map, id(w.observer): w.observer}
    c = copy.deepcopy(w, memo)
    assert c.fleet.tables is w.fleet.tables  # the static tables are shared, not copied
    _drive_both(w, c, 30)
    assert [(v.uid, *v.position, v.heading, v.speed) for v in w.road.vehicles] == [(v.uid, *v.position, v.heading, v.speed) for v in c.road.vehicles]
    assert np.array_equal(w.observe().raster, c.observe().raster)
