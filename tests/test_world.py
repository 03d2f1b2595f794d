"""Tests for rip_core.world: determinism, the task registry and gymnasium ids,
the autopilot, raster semantics, the infraction monitor and the frame convention.

Frame (``rip_core.world.geometry``): metres, y up, heading 0 along +x, positive
headings (and positive steering) turn left; traffic drives on the right.
Raster (``rip_core.world.observe``): row 0 is the far front, column 0 the far
left; ``ObsConfig.to_cell`` maps ego-frame (x forward, y left) to (row, col).

Budget: the whole file runs in well under 90 s on 2 cores (few seeds, short
episodes, maps cached per process).
"""

from __future__ import annotations

import warnings
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest

import rip_core.world  # noqa: F401  (registers the gymnasium ids)
from rip_core.loop.episode import Episode
from rip_core.names import COMMANDS
from rip_core.world.env import RipDriveEnv, World, WorldConfig, find_road_lane
from rip_core.world.expert import Autopilot
from rip_core.world.geometry import point_segment_distance, unit, wrap
from rip_core.world.geometry import world_to_ego
from rip_core.world.observe import CHANNELS, ObsConfig
from rip_core.world.tasks import OOD_FAMILIES, TASKS, get_task, task_ids
from rip_core.world.traffic import EgoVehicle, TrafficVehicle

CFG = ObsConfig()
CAR_L, CAR_W = 5.0, 2.0  # highway-env Vehicle.LENGTH, WIDTH
LANE_W = 3.5  # roads.LANE_WIDTH


# ----------------------------------------------------------------------------- helpers
def quiet_world(task: str = "Town-v0", min_room: float = 30.0, seeds=range(50), **config) -> World:
    """A world without traffic whose ego has at least ``min_room`` metres of
    straight lane ahead (first seed that gives it; deterministic)."""
    w = World(task, WorldConfig(traffic=False, **config))
    for seed in seeds:
        w.reset(seed)
        lane = w.road_map.lanes[w.route.lanes[0]]
        if lane.length - w.ego.s >= min_room and abs(lane.signed_turn()) < 1e-3:
            return w
    raise AssertionError(f"no seed gives {min_room} m of straight lane on {task}")


def park_car(world: World, ego_xy, rel_heading: float = 0.0, uid: int = 99) -> TrafficVehicle:
    """Put a stopped traffic car at ego-frame offset ``ego_xy`` (x fwd, y left)."""
    ego = world.ego
    c, s = np.cos(ego.heading), np.sin(ego.heading)
    x, y = ego_xy
    pos = ego.position + np.array([c * x - s * y, s * x + c * y])
    v = TrafficVehicle(world.road, world.road_map, world.route, ego.s, speed=0.0, target_speed=0.0, uid=uid)
    v.position = pos
    v.heading = float(ego.heading + rel_heading)
    world.road.vehicles.append(v)
    return v


def footprint_masks(cx: float, cy: float, rel_heading: float, shrink: float = 0.3, grow: float = 0.8):
    """Cells whose centres are surely inside / surely outside a car footprint
    centred at ego-frame (cx, cy) -> (inside [H, W], outside [H, W])."""
    cells = CFG.cell_centres()
    dx, dy = cells[..., 0] - cx, cells[..., 1] - cy
    c, s = np.cos(rel_heading), np.sin(rel_heading)
    lon, lat = c * dx + s * dy, -s * dx + c * dy
    inside = (np.abs(lon) <= CAR_L / 2 - shrink) & (np.abs(lat) <= CAR_W / 2 - shrink)
    outside = (np.abs(lon) > CAR_L / 2 + grow) | (np.abs(lat) > CAR_W / 2 + grow)
    return inside, outside


def snapshot(world: World) -> dict:
    """Every vehicle's state, keyed by uid."""
    return {v.uid: (tuple(np.round(v.position, 12)), round(float(v.heading), 12), round(float(v.speed), 12)) for v in world.road.vehicles}


def drive(world: World, acc: float, steer: float, steps: int) -> list:
    """Apply a constant control; returns the infractions in order."""
    out = []
    for _ in range(steps):
        if world.done:
            break
        info = world.step(acc, steer)
        out.extend(info.new_infractions)
    return out


# ----------------------------------------------------------------------------- determinism
@pytest.mark.parametrize("task", ["Town-v0", "BusyTown0-v0", "Roundabouts1-v0"])
def test_same_seed_same_episode(task):
    runs = []
    for _ in range(2):
        ep = Episode(task, Autopilot(), seed=7)
        summary = ep.run(max_steps=60)
        runs.append((snapshot(ep.world), ep.trajectory(), summary))
    (snap_a, traj_a, sum_a), (snap_b, traj_b, sum_b) = runs
    assert snap_a == snap_b
    assert np.array_equal(traj_a, traj_b)
    assert sum_a == sum_b
    # reusing a world (reset again) replays the same episode as a fresh one
    ep = Episode(task, Autopilot(), seed=3)
    ep.run(max_steps=30)
    ep.reset(7)
    assert ep.run(max_steps=60) == sum_a
    assert snapshot(ep.world) == snap_a


@pytest.mark.parametrize("task", ["Town-v0", "Roundabouts1-v0"])
def test_different_seeds_differ(task):
    w = World(task)
    w.reset(0)
    a = sorted(p for p, _, _ in snapshot(w).values())
    w.reset(1)
    b = sorted(p for p, _, _ in snapshot(w).values())
    assert len(a) > 1 and len(b) > 1
    assert a != b  # traffic spawn (and, on Town, the route) depends on the seed


# ----------------------------------------------------------------------------- registry
def test_registry_counts():
    assert len(TASKS) == 28
    assert len(task_ids("ood")) == 27
    counts = {f: len(task_ids(f)) for f in OOD_FAMILIES}
    assert counts == {"AbnormalTurns": 7, "BusyTown": 11, "Hills": 4, "Roundabouts": 5}
    assert get_task("Town-v0") is get_task("ripdash/Town-v0")
    for tid in TASKS:
        assert tid in gym.registry


def _check_observation(o, H=CFG.size):
    assert o.raster.shape == (len(CHANNELS), H, H) and o.raster.dtype == np.float32
    assert o.ego.shape == (3,) and o.ego.dtype == np.float32
    assert o.goals.shape == (CFG.n_goals, 2) and o.goals.dtype == np.float32
    assert isinstance(o.command, int) and 0 <= o.command < len(COMMANDS)
    assert np.all(np.isfinite(o.raster)) and np.all(np.isfinite(o.ego)) and np.all(np.isfinite(o.goals))
    for ch in range(3):  # drivable, markings, vehicles are binary
        assert set(np.unique(o.raster[ch])) <= {0.0, 1.0}
    assert o.raster[3].min() >= -1.0 and o.raster[3].max() <= 1.0


@pytest.mark.parametrize("task", list(TASKS))
def test_every_task_resets_and_steps(task):
    w = World(task)
    o = w.reset(seed=0)
    _check_observation(o)
    assert o.raster[0][CFG.to_cell((0.0, 0.0))] == 1.0  # the ego starts on the road
    assert o.goals[0, 0] > 0  # the first route goal lies ahead
    for _ in range(20):
        info = w.step(0.0, 0.0)
        assert not info.terminated, w.summary()
    _check_observation(w.observe())
    assert w.t == pytest.approx(2.0)


@pytest.mark.parametrize("short_id", ["Town-v0", "Roundabouts1-v0", "Hills2-v0"])
def test_gym_make(short_id):
    env = gym.make(f"rip_core.world:ripdash/{short_id}")
    try:
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        assert "summary" in info
        obs, reward, terminated, truncated, info = env.step(np.array([0.5, 0.0], np.float32))
        assert env.observation_space.contains(obs)
        assert isinstance(reward, float) and not terminated and not truncated
        assert set(info["rewards"]) == {"progress", "infraction", "success"}
        assert reward == pytest.approx(sum(info["rewards"].values()))
    finally:
        env.close()


def test_gym_env_checker():
    from gymnasium.utils.env_checker import check_env

    env = gym.make("ripdash/Town-v0").unwrapped  # made through its spec, so render modes are checked too
    assert isinstance(env, RipDriveEnv)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)  # raises on any API violation (spaces, seeding, determinism)
    # expected, harmless advice: the action box is in physical units
    # (acceleration m/s2, steering rad) and ego/goal boxes are unbounded
    msgs = [str(w.message) for w in caught]
    assert all("symmetric and normalized" in m or "infinity" in m for m in msgs), msgs


# ----------------------------------------------------------------------------- autopilot
def test_autopilot_town():
    results = [Episode("Town-v0", Autopilot(), seed=s).run() for s in range(5)]
    clean = [r for r in results if r["success"] and r["infractions"] == 0]
    assert len(clean) >= 4, results
    assert all(r["infractions_by_kind"]["collision"] == 0 for r in results), results


@pytest.mark.parametrize("task", ["AbnormalTurns5-v0", "BusyTown3-v0", "Hills2-v0", "Roundabouts4-v0"])
def test_autopilot_ood_family(task):
    r = Episode(task, Autopilot(), seed=0).run()
    assert r["success"] and r["infractions"] == 0, r


# ----------------------------------------------------------------------------- raster semantics
def test_raster_car_ahead():
    w = quiet_world()
    park_car(w, (10.0, 0.0))
    o = w.observe()
    veh = o.raster[2]
    assert veh[CFG.to_cell((10.0, 0.0))] == 1.0
    assert veh[CFG.to_cell((8.0, 0.5))] == 1.0 and veh[CFG.to_cell((12.0, -0.5))] == 1.0
    inside, outside = footprint_masks(10.0, 0.0, 0.0)
    assert np.all(veh[inside] == 1.0)
    assert np.all(veh[outside] == 0.0)
    assert veh[CFG.to_cell((0.0, 0.0))] == 0.0  # the ego is not drawn in the vehicle layer
    assert veh[CFG.to_cell((10.0, 3.5))] == 0.0 and veh[CFG.to_cell((20.0, 0.0))] == 0.0


def _centre_row(layer: np.ndarray) -> float:
    rows, _ = np.nonzero(layer)
    assert len(rows), "empty layer"
    return float(rows.mean())


def test_motion_channel_shows_where_cars_were_one_second_ago():
    """Channel 4 is the other cars' footprints ``history_s`` (1 s) ago in the current ego
    frame: a parked car's coincides with its footprint now; a car driving at 5 m/s is
    drawn about 5 m behind itself, also at the episode's start (extrapolated back)."""
    w = quiet_world()
    park_car(w, (10.0, 0.0))
    o = w.observe()
    assert o.raster.shape[0] == 5
    assert np.array_equal(o.raster[4], o.raster[2])
    w.reset(w.seed)
    car = park_car(w, (14.0, 0.0))
    car.speed = car.target_speed = 5.0
    o = w.observe()  # no history yet: extrapolated back at its speed
    assert abs((_centre_row(o.raster[4]) - _centre_row(o.raster[2])) * CFG.res - 5.0) <= 1.0
    for _ in range(15):
        w.step(-3.0, 0.0)  # the ego brakes, the car drives on
    o = w.observe()
    moved = (_centre_row(o.raster[4]) - _centre_row(o.raster[2])) * CFG.res  # rows grow backwards
    assert 3.5 <= moved <= 6.5, moved
    # without a look back the raster has the four channels of the earlier collections
    w4 = quiet_world(obs=ObsConfig(history_s=0.0))
    assert w4.observe().raster.shape[0] == 4


def test_raster_rotation_left_right_behind():
    w = quiet_world()
    assert abs(np.cos(w.ego.heading)) < 0.99 or np.cos(w.ego.heading) < 0  # not heading +x: rotation matters
    ego_row, ego_col = CFG.to_cell((0.0, 0.0))
    for (x, y), where in [((0.0, 6.0), "left"), ((0.0, -6.0), "right"), ((-9.0, 0.0), "behind"), ((20.0, 0.0), "ahead")]:
        w.reset(w.seed)
        park_car(w, (x, y))
        rows, cols = np.nonzero(w.observe().raster[2])
        assert len(rows) > 0, where
        if where == "left":
            assert cols.max() < CFG.size // 2 and abs(rows.mean() - ego_row) < 3
        elif where == "right":
            assert cols.min() >= CFG.size // 2 and abs(rows.mean() - ego_row) < 3
        elif where == "behind":
            assert rows.min() > ego_row and abs(cols.mean() - (ego_col - 0.5)) < 1
        else:
            assert rows.max() < ego_row and abs(cols.mean() - (ego_col - 0.5)) < 1


@pytest.mark.parametrize("heading", [0.0, 0.7, np.pi / 2, np.pi, -2.2])
@pytest.mark.parametrize("rel", [0.0, np.pi / 2, 0.4])
def test_raster_rotation_any_heading(heading, rel):
    """Observer.raster at arbitrary ego headings: a car at ego-frame (12, 5) with
    relative heading ``rel`` covers exactly its (rotated) footprint."""
    w = World("Town-v0", WorldConfig(traffic=False))
    ego_pos = np.array([35.0, 1.75])
    xy = np.array([12.0, 5.0])
    car_pos = ego_pos + xy[0] * unit(heading) + xy[1] * unit(heading + np.pi / 2)
    car = SimpleNamespace(position=car_pos, heading=heading + rel, LENGTH=CAR_L, WIDTH=CAR_W)
    veh = w.observer.raster(ego_pos, heading, [car])[2]
    inside, outside = footprint_masks(*xy, rel)
    assert veh[CFG.to_cell(xy)] == 1.0
    assert np.all(veh[inside] == 1.0) and np.all(veh[outside] == 0.0)


def test_raster_drivable():
    w = quiet_world()
    o = w.observe()
    drv = o.raster[0]
    assert drv[CFG.to_cell((0.0, 0.0))] == 1.0
    # independent geometry: distance of (every 2nd) cell centre to every lane centre line
    cells = CFG.cell_centres()[::2, ::2].reshape(-1, 2)
    world_pts = w.ego.position + cells[:, :1] * unit(w.ego.heading) + cells[:, 1:] * unit(w.ego.heading + np.pi / 2)
    near = [ln for ln in w.road_map.lanes.values() if np.min(np.linalg.norm(ln.points - w.ego.position, axis=1)) < 80]
    a = np.vstack([ln.points[:-1] for ln in near])
    b = np.vstack([ln.points[1:] for ln in near])
    dist = point_segment_distance(world_pts, a, b).min(axis=1)
    sub = drv[::2, ::2].reshape(-1)
    assert np.all(sub[dist < 1.0] == 1.0)  # on a lane centre line: drivable
    assert (dist > 7.0).sum() > 100  # plenty of the view is off the road ...
    assert np.all(sub[dist > 7.0] == 0.0)  # ... and none of it is drivable
    # markings (road edges, centre lines) lie on or at the edge of lanes, never in the fields
    mk = o.raster[1][::2, ::2].reshape(-1)
    assert mk.sum() > 0
    assert np.all(dist[mk == 1.0] < LANE_W / 2 + 1.5)


def test_raster_centre_line_visible():
    """The centre line 1.75 m to the ego's left (two-way Town road) shows in the
    markings channel on (almost) every row 5-15 m ahead, wherever the ego sits
    within its lane."""
    w = quiet_world()
    r0, _ = CFG.to_cell((15.0, 0.0))
    r1, _ = CFG.to_cell((5.0, 0.0))
    _, c_line = CFG.to_cell((0.0, LANE_W / 2))
    for shift in (0.0, 0.25, 0.5):
        pos = w.ego.position + shift * unit(w.ego.heading + np.pi / 2)
        mk = w.observer.raster(pos, w.ego.heading)[1]
        band = mk[r0:r1, c_line - 1 : c_line + 2]  # the line's column and its neighbours
        assert (band.sum(axis=1) > 0).mean() >= 0.9, (shift, band)


def test_raster_elevation_town_zero_hills_nonzero():
    ep = Episode("Town-v0", Autopilot(), seed=0)
    assert ep.world.road_map.flat
    for _ in range(60):
        ep.step()
        if ep.step_index % 10 == 0:
            assert np.all(ep.world.observe().raster[3] == 0.0)
    ep = Episode("Hills1-v0", Autopilot(), seed=0)
    o = ep.world.observe()
    # elevation is relative to the ego (0 at its cell); the Hills tasks start on a near-flat
    # stretch (0.1 m of relief in view), so the relief is checked along the drive below
    assert abs(o.raster[3][CFG.to_cell((0.0, 0.0))]) < 0.02
    peak = 0.0
    while not ep.done and ep.step_index < 400:
        ep.step()
        if ep.step_index % 10 == 0:
            peak = max(peak, float(np.abs(ep.world.observe().raster[3]).max()))
    assert peak > 0.5  # more than 2.5 m of relative elevation seen along the route


def _ego_at(w: World, s: float, speed: float = 0.0) -> None:
    """Put the ego on its route at arc length ``s``, along the route, at ``speed``."""
    w.ego.position = w.route.position_at(s)
    w.ego.heading = float(w.route.heading_at(s))
    w.ego.speed = float(speed)
    w.ego.s = float(s)


def test_a_crest_hides_the_car_that_flat_ground_shows():
    from rip_core.world.observe import Observer
    from rip_core.world.roads import build_map, hills_spec

    w = World("Hills1-v0", WorldConfig(traffic=False))
    w.reset(0)
    # the route climbs from y = -150 to the crest at y = 0: the ego 15 m below the top
    s_ego = float(w.route.project(np.array([1.75, -15.0]))[0])
    _ego_at(w, s_ego)
    near = TrafficVehicle(w.road, w.road_map, w.route, s_ego + 15.0, speed=0.0, target_speed=0.0, uid=98)
    far = TrafficVehicle(w.road, w.road_map, w.route, s_ego + 40.0, speed=0.0, target_speed=0.0, uid=99)  # 25 m past the top
    w.road.vehicles.extend([near, far])
    hills = w.observe().raster[2]
    spec = hills_spec(1)
    spec.elevation = None  # the same roads, flat
    flat = Observer(build_map(spec), CFG).raster(w.ego.position, w.ego.heading, w.road.vehicles, w.ego)[2]
    for r in (hills, flat):
        assert r[CFG.to_cell((15.0, 0.0))] == 1.0  # the car before the crest is seen on both
    assert flat[CFG.to_cell((40.0, 0.0))] == 1.0
    assert hills[CFG.to_cell((40.0, 0.0))] == 0.0 and hills[CFG.to_cell((36.0, 0.0))] == 0.0  # behind the crest: gone
    assert w.observer.in_sight(w.ego.position, near) and not w.observer.in_sight(w.ego.position, far)
    # from the top the same car is in sight again
    _ego_at(w, s_ego + 15.0)
    assert w.observer.in_sight(w.ego.position, far)
    assert w.observe().raster[2][CFG.to_cell((25.0, 0.0))] == 1.0


def test_downhill_braking_takes_longer_than_on_flat_ground():
    def stop_distance(w: World) -> float:
        p0 = w.ego.position.copy()
        while w.ego.speed > 0.0:
            w.ego.set_control(-6.0, 0.0)  # full braking
            w.road.step(w.dt)
        return float(np.linalg.norm(w.ego.position - p0))

    flat = quiet_world(min_room=20.0)
    flat.ego.speed = 9.0
    d_flat = stop_distance(flat)
    w = World("Hills1-v0", WorldConfig(traffic=False))
    w.reset(0)
    ss = np.linspace(10.0, w.route.length - 10.0, 300)
    grades = np.array([w.road_map.grade(w.route.position_at(s), float(w.route.heading_at(s))) for s in ss])
    assert grades.min() < -0.2 and grades.max() > 0.2  # grades over 20 %
    _ego_at(w, float(ss[np.argmin(grades)]) - 5.0, speed=9.0)  # brake into the steepest descent
    d_down = stop_distance(w)
    assert d_flat == pytest.approx(81.0 / 12.0, rel=0.1)
    assert d_down > 1.4 * d_flat, (d_down, d_flat)


def test_leader_is_the_nearest_car_ahead_in_the_ego_corridor():
    w = quiet_world(min_room=40.0)
    assert w.leader() is None
    park_car(w, (30.0, 0.0), uid=90)
    assert w.leader(15.0) is None and w.leader(30.0) is not None  # 25 m bumper gap
    park_car(w, (-8.0, 0.0), uid=91)  # behind: not a leader
    park_car(w, (9.0, LANE_W), rel_heading=np.pi, uid=92).speed = 5.0  # oncoming, in the other lane
    assert w.leader(15.0) is None
    park_car(w, (12.0, 0.3), uid=93)
    gap, speed = w.leader(15.0)
    assert gap == pytest.approx(12.0 - CAR_L, abs=0.6) and speed == 0.0  # along the 1 m route polyline


def test_town_traffic_has_leaders_on_the_route_slow_cars_and_stops():
    w = World("Town-v0")
    ahead, slow, stopping, cars = 0, 0, 0, 0
    for seed in range(10):
        w.reset(seed)
        ahead += w.leader(40.0) is not None  # the on-route car, placed 18-30 m ahead
        for v in w.traffic():
            cars += 1
            slow += v.target_speed <= 0.65 * 9.0 + 1e-9
            stopping += bool(v.stops)
    assert ahead >= 6, ahead
    assert 0.08 * cars <= slow <= 0.4 * cars and 0.03 * cars <= stopping <= 0.25 * cars, (cars, slow, stopping)


# ----------------------------------------------------------------------------- monitor
def test_forced_collision_terminates():
    w = quiet_world(min_room=35.0)
    park_car(w, (15.0, 0.0))
    infractions = drive(w, EgoVehicle.ACC_RANGE[1], 0.0, 80)
    kinds = [i.kind for i in infractions]
    assert kinds.count("collision") == 1, kinds
    assert w.done and not w.success
    s = w.summary()
    assert s["infractions_by_kind"]["collision"] == 1 and not s["timeout"]


def test_forced_offroad_terminates():
    w = quiet_world()
    lane = w.road_map.lanes[w.route.lanes[0]]
    infractions = drive(w, 1.0, -EgoVehicle.MAX_STEERING, 60)  # hard right: off the kerb
    kinds = [i.kind for i in infractions]
    assert "offroad" in kinds and "collision" not in kinds, kinds
    assert w.done and not w.success and w.summary()["infractions_by_kind"]["offroad"] == 1
    off = next(i for i in infractions if i.kind == "offroad")
    _, lat = lane.local_coordinates(np.array(off.position))
    assert lat < -lane.width / 2  # it left on the right, past the lane edge


def test_wrong_way():
    w = quiet_world(min_room=40.0)
    ego = w.ego
    # into the oncoming lane (one lane width to the left), still heading the old way
    ego.position = ego.position + LANE_W * unit(ego.heading + np.pi / 2)
    w.monitor.reset(ego.position)
    infractions = drive(w, 0.3, 0.0, 25)
    kinds = [i.kind for i in infractions]
    assert kinds.count("wrong_way") == 1 and kinds.count("lane_invasion") == 1, kinds
    wrong = next(i for i in infractions if i.kind == "wrong_way")
    assert wrong.t >= w.monitor.config.wrong_way_time - 1e-9  # only after a second against the lane
    assert not w.done  # counted, not terminal


def test_lane_invasion():
    w = quiet_world(min_room=40.0)
    lane = w.road_map.lanes[w.route.lanes[0]]
    infractions = []
    for _ in range(60):  # drift gently left across the centre line
        infractions += w.step(0.5, 0.08).new_infractions
        if infractions:
            break
    assert [i.kind for i in infractions] == ["lane_invasion"]
    _, lat = lane.local_coordinates(np.array(infractions[0].position))
    assert lat > lane.width / 2  # past the centre line
    more = drive(w, 0.0, 0.0, 5)
    assert "lane_invasion" not in [i.kind for i in more]  # one event, not one per step
    assert not w.done



# ----------------------------------------------------------------------------- frame convention
def test_frame_y_up_right_hand_traffic():
    rm = World("Town-v0").road_map
    east = rm.lanes[find_road_lane(rm, "J00", "J10")]
    west = rm.lanes[find_road_lane(rm, "J10", "J00")]
    assert np.cos(east.start_heading) > 0.99 and np.cos(west.start_heading) < -0.99
    # the road J00-J10 runs along y = 0; eastbound traffic keeps right = south = -y
    assert np.allclose(east.points[:, 1], -LANE_W / 2) and np.allclose(west.points[:, 1], LANE_W / 2)
    # lateral is to the left of travel
    assert east.position(10.0, 1.0)[1] > east.position(10.0, 0.0)[1]


@pytest.mark.parametrize("steer", [0.15, -0.15])
def test_steering_sign(steer):
    w = quiet_world()
    ego = w.ego
    p0, h0 = ego.position.copy(), float(ego.heading)
    drive(w, 0.5, steer, 15)
    dh = float(wrap(ego.heading - h0))
    lateral = world_to_ego(ego.position, p0, h0)[1]
    assert np.sign(dh) == np.sign(steer) and abs(dh) > 0.1
    assert np.sign(lateral) == np.sign(steer)  # positive steering: to the left
    assert np.sign(w.ego_state()[1]) == np.sign(steer)  # yaw rate


def test_heading_moves_along_y_up():
    w = quiet_world()
    ego = w.ego
    for h in (np.pi / 2, 0.0):
        ego.position = np.array([100.0, 100.0])
        ego.heading = h
        ego.speed = 5.0
        ego.set_control(0.0, 0.0)
        ego.step(0.1)
        d = ego.position - np.array([100.0, 100.0])
        assert np.allclose(d, 0.5 * unit(h), atol=1e-6)  # heading pi/2 drives +y


# ----------------------------------------------------------------------------- stopping traffic
@pytest.mark.parametrize(
    "sim_hz",
    [10, 20],
)
def test_stopping_traffic_dwells_its_time(sim_hz):
    w = quiet_world(min_room=10.0, sim_hz=sim_hz)
    s_car = w.ego.s + 20.0
    car = TrafficVehicle(w.road, w.road_map, w.route, s_car, speed=5.0, target_speed=8.0, uid=5, stops=[(s_car + 20.0, 3.0)])
    w.road.vehicles.append(car)
    stopped = 0.0
    for _ in range(int(15 * sim_hz)):
        w.step(-6.0, 0.0)  # the ego brakes and stays behind
        if car.speed < 0.3 and car.s > s_car + 10.0:
            stopped += w.dt
    assert stopped == pytest.approx(3.0, abs=0.8)


# ----------------------------------------------------------------------------- roundabout island
def test_roundabout_island_is_not_drivable():
    w = World("Roundabouts1-v0", WorldConfig(traffic=False))
    w.reset(0)
    centre = np.zeros(2)  # ring centre; island radius ~ 16 m
    assert not w.road_map.on_road(centre)
    drv = w.observer.raster(np.array([0.0, -30.0]), np.pi / 2)[0]
    assert drv[CFG.to_cell((30.0, 0.0))] == 0.0  # the island centre, 30 m ahead
    drive(w, 1.0, 0.0, 400)  # straight through the island
    s = w.summary()
    assert not s["success"] and s["infractions_by_kind"]["offroad"] >= 1, s


# ----------------------------------------------------------------------------- the public task API


def _dogleg(length: float = 90.0):
    """A task's road builder written outside the library: a road with a 60-degree bend."""
    from rip_core.world.roads import EdgeSpec, GraphSpec

    bend = (length * np.cos(np.radians(60)), length + length * np.sin(np.radians(60)))
    return GraphSpec({"S": (0.0, 0.0), "X": (0.0, length), "E": bend}, [EdgeSpec("S", "X"), EdgeSpec("X", "E")], name="dogleg")


def test_a_new_task_with_a_callable_builder_drives_without_touching_the_library():
    import gymnasium as gym

    from rip_core.world.tasks import TASKS, TaskSpec, TrafficSpec, build_task_map, get_task, register_task

    spec = TaskSpec("ripdash/Dogleg-v0", "Town", -1, _dogleg, (90.0,), TrafficSpec(count=2), ("S", "X"), ("X", "E"), 1.5, "a bend of 60 degrees")
    assert spec.id not in TASKS
    # World and Episode take the spec as it is: no registration needed
    ep = Episode(spec, Autopilot(), seed=3)
    summary = ep.run()
    assert summary["success"] and summary["infractions"] == 0 and summary["route_m"] > 100
    assert len(ep.world.traffic()) == 2
    # registered: the id works everywhere a task id does, gym.make included
    try:
        register_task(spec)
        assert get_task("Dogleg-v0") is spec
        env = gym.make("ripdash/Dogleg-v0")
        obs, info = env.reset(seed=3)
        assert obs["raster"].shape[0] == 5
        env.close()
        with pytest.raises(ValueError, match="registered already"):
            register_task(spec)
        # the map cache is keyed by content: the same id with another road gets its own map
        longer = TaskSpec(spec.id, "Town", -1, _dogleg, (140.0,), TrafficSpec(count=2), ("S", "X"), ("X", "E"), 1.5)
        register_task(longer, replace=True)
        assert build_task_map("Dogleg-v0") is not build_task_map(spec) and build_task_map("Dogleg-v0") is build_task_map(longer)
        assert World("Dogleg-v0").road_map is build_task_map(longer)
    finally:
        TASKS.pop(spec.id, None)
        gym.registry.pop(spec.id, None)
    with pytest.raises(KeyError, match="unknown builder"):
        register_task(TaskSpec("ripdash/Nowhere-v0", "Town", -1, "no_such_builder"))
