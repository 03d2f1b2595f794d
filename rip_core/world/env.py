"""The world (highway-env road + traffic + route + monitor) and its gymnasium env.

``World`` is the simulator object every consumer drives (benchmark, dashboard,
data collection); ``RipDriveEnv`` wraps it in the gymnasium API with continuous
(acceleration, steering) actions. One ``World.step`` is one simulation and
control step (``sim_hz``, default 10 Hz); agents decide at ``decision_hz``
(default 5 Hz, the runner's business).
"""

from __future__ import annotations

import collections
import copy

from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
from highway_env.road.road import Road

from ..names import COMMANDS
from .monitor import Infraction, Monitor, MonitorConfig
from .observe import Observer, ObsConfig, num_channels
from .roads import RoadMap
from .tasks import TaskSpec, build_task_map, get_task
from .fleet import Fleet
from .traffic import DriverParams, EgoVehicle, RouteDriver, RoutePath, TrafficVehicle



@dataclass
class WorldConfig:
    sim_hz: int = 10
    obs: ObsConfig = field(default_factory=ObsConfig)
    monitor: MonitorConfig = field(default_factory=MonitorConfig)
    success_radius: float = 4.0  # metres from the destination
    time_limit: float | None = None  # seconds; None: from the route length
    town_route: tuple[float, float] = (150.0, 350.0)  # Town route length range [m]
    traffic: bool = True
    # the traffic step: all cars at once on arrays (``fleet.Fleet``), or False: car by car
    # (the per-vehicle reference, ``TrafficVehicle.act``/``step``; the same episodes, slower)
    traffic_arrays: bool = True


@dataclass
class Observation:
    """What an agent sees at one step (ego frame)."""

    raster: np.ndarray  # [C, H, W] float32
    ego: np.ndarray  # [3] float32: speed, yaw rate, acceleration
    goals: np.ndarray  # [G, 2] float32 route goals, ego frame
    command: int  # index into COMMANDS (for CIL)
    t: float


@dataclass
class StepInfo:
    t: float
    new_infractions: list[Infraction]
    success: bool
    terminated: bool
    truncated: bool
    progress: float  # metres along the route this step


@dataclass
class _Snapshot:
    """The other cars after one step: the cars (road order), position [M, 2], heading [M], speed [M]."""

    cars: list
    position: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    _rows: dict | None = None

    def rows(self) -> dict:
        """``car -> row``."""
        if self._rows is None:
            self._rows = {v: r for r, v in enumerate(self.cars)}
        return self._rows


def find_road_lane(road_map: RoadMap, a: str, b: str, k: int = 0):
    """The road lane from node a to node b (lane k)."""
    for idx, lane in road_map.lanes.items():
        if lane.kind == "road" and idx[0].startswith(f"{a}>{b}#") and idx[2] == k:
            return idx
    raise KeyError(f"no road from {a} to {b} in map {road_map.name}")


class World:
    """One task's simulator: map, traffic, ego on its route, infraction monitor."""

    def __init__(self, task: str | TaskSpec, config: WorldConfig | None = None):
        self.task = get_task(task) if isinstance(task, str) else task
        self.config = config or WorldConfig()
        self.road_map: RoadMap = build_task_map(self.task)
        self.observer = Observer(self.road_map, self.config.obs)
        self.dt = 1.0 / self.config.sim_hz
        self.road: Road | None = None
        self.ego: EgoVehicle | None = None
        self.fleet: Fleet | None = None  # the road's vehicles as arrays (None: the per-vehicle reference)
        self.t = 0.0
        self.seed = None

    # -- set-up ---------------------------------------------------------------------------
    def reset(self, seed: int = 0) -> Observation:
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)
        rm = self.road_map
        self.road = Road(network=rm.network, np_random=np.random.RandomState(self.seed % (2**32)), record_history=False)
        self.road.dt = self.dt
        self.route, s0, self.dest_s = self._make_route()
        self.s0 = s0
        self.ego = EgoVehicle(self.road, rm, self.route, s0, speed=float(self.rng.uniform(3.0, 6.0)))
        self.road.vehicles.append(self.ego)
        self._uid = 1
        self.fleet = Fleet(rm) if self.config.traffic_arrays else None
        if self.config.traffic:
            self._spawn_traffic()
        if self.fleet is not None:
            self.fleet.sync(self.road.vehicles)
        self.monitor = Monitor(rm, self.config.monitor)
        self.monitor.reset(self.ego.position)
        self.t = 0.0
        self.success = False
        self.done = False
        self.time_limit = self.config.time_limit or (self.task.time_factor * (self.dest_s - s0) / 3.0 + 20.0)
        self.destination = self.route.position_at(self.dest_s)
        self._prev_speed = self.ego.speed
        self._prev_heading = self.ego.heading
        self._history_steps = int(round(self.config.obs.history_s * self.config.sim_hz))
        self._past: collections.deque = collections.deque(maxlen=self._history_steps + 1)
        self._snapshot()
        return self.observe()

    def _make_route(self):
        rm, rng = self.road_map, self.rng
        if self.task.start is not None:
            a = find_road_lane(rm, *self.task.start)
            b = find_road_lane(rm, *self.task.destination)
            lanes = [a] if a == b else rm.shortest_route(a, b)
            if not lanes:
                raise RuntimeError(f"task {self.task.id}: no route from {self.task.start} to {self.task.destination}")
            path = RoutePath(rm, lanes)
            last = rm.lanes[lanes[-1]]
            dest = path.offsets[-1] + (last.length - 10.0 if len(lanes) == 1 else min(0.6 * last.length, last.length - 5.0))
            return path, 5.0, float(dest)
        lo, hi = self.config.town_route
        for _ in range(200):
            a = rm.spawn_lanes[rng.integers(len(rm.spawn_lanes))]
            b = rm.spawn_lanes[rng.integers(len(rm.spawn_lanes))]
            if a == b:
                continue
            lanes = rm.shortest_route(a, b)
            if not lanes:
                continue
            path = RoutePath(rm, lanes)
            s0 = float(rng.uniform(5.0, max(rm.lanes[a].length - 15.0, 6.0)))
            last = rm.lanes[b]
            dest = float(path.offsets[-1] + rng.uniform(0.3, 0.7) * last.length)
            if lo <= dest - s0 <= hi:
                return path, s0, dest
        raise RuntimeError("could not draw a Town route; check town_route")

    def _random_walk(self, start, min_length: float = 350.0) -> list:
        rm, rng = self.road_map, self.rng
        lanes = [start]
        total = rm.lanes[start].length
        while total < min_length:
            nxt = rm.successors.get(lanes[-1], [])
            if not nxt:
                break
            lanes.append(nxt[rng.integers(len(nxt))])
            total += rm.lanes[lanes[-1]].length
        return lanes

    def _clear(self, pos: np.ndarray, spacing: float, ego_clear: float) -> bool:
        """No vehicle within ``spacing`` of ``pos`` (the ego: within ``ego_clear``)."""
        vs = self.road.vehicles
        d = np.array([v.position for v in vs], dtype=float).reshape(-1, 2) - pos
        lim = np.array([ego_clear if v is self.ego else spacing for v in vs], dtype=float)
        return not np.any(np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) < lim)

    def _add_traffic(self, lanes, s, speed_factor) -> TrafficVehicle | None:
        rm, rng, spec = self.road_map, self.rng, self.task.traffic
        path = RoutePath(rm, lanes)
        target = 9.0 * speed_factor
        stops = []
        if spec.stopping > 0 and rng.random() < spec.stopping:
            s_stop = s + rng.uniform(20.0, 60.0)
            while s_stop < path.length - 20:
                # stop on plain road stretches only, never inside a junction
                i, _ = path.lane_at(s_stop)
                if path.kinds[i] == "road":
                    stops.append((float(s_stop), float(rng.uniform(*spec.dwell))))
                s_stop += rng.uniform(50.0, 110.0)
        params = DriverParams(time_wanted=float(rng.uniform(1.2, 1.8)))
        v = TrafficVehicle(self.road, rm, path, s, speed=float(target * rng.uniform(0.6, 1.0)), target_speed=target, params=params, uid=self._uid, stops=stops)
        self._uid += 1
        self.road.vehicles.append(v)
        return v

    def _spawn_traffic(self) -> None:
        rm, rng, spec = self.road_map, self.rng, self.task.traffic
        # cars ahead on the ego's route (BusyTown)
        s = self.ego.s + rng.uniform(18.0, 30.0)
        for _ in range(spec.on_route):
            if s > self.dest_s - 10:
                break
            i, s_lane = self.route.lane_at(s)
            lanes = self.route.lanes[i:] if spec.on_route_lanes <= 0 else self.route.lanes[i : i + spec.on_route_lanes]
            lanes = lanes + self._random_walk(lanes[-1], 200.0)[1:]
            pos = self.route.position_at(s)
            if self._clear(pos, 12.0, 15.0):
                self._add_traffic(lanes, s_lane, self._speed_factor())
            s += rng.uniform(20.0, 45.0)
        for _ in range(spec.count):
            self._spawn_one(ego_clear=25.0)

    def _spawn_one(self, ego_clear: float) -> bool:
        rm, rng, spec = self.road_map, self.rng, self.task.traffic
        for _ in range(30):
            start = rm.spawn_lanes[rng.integers(len(rm.spawn_lanes))]
            lane = rm.lanes[start]
            if lane.length < 12:
                continue
            s = float(rng.uniform(3.0, lane.length - 6.0))
            pos = lane.position(s, 0.0)
            if not self._clear(pos, 12.0, ego_clear):
                continue
            self._add_traffic(self._random_walk(start), s, self._speed_factor())
            return True
        return False

    def _speed_factor(self) -> float:
        """A traffic car's speed as a fraction of the limit; a share ``slow`` of the cars
        draws from ``slow_factor`` (no extra random draw where ``slow`` is 0)."""
        spec, rng = self.task.traffic, self.rng
        if spec.slow > 0 and rng.random() < spec.slow:
            return float(rng.uniform(*spec.slow_factor))
        return float(rng.uniform(*spec.speed_factor))

    # -- stepping -------------------------------------------------------------------------
    def step(self, acceleration: float, steering: float) -> StepInfo:
        if self.done:
            raise RuntimeError("episode is over; call reset()")
        if not (np.isfinite(acceleration) and np.isfinite(steering)):
            raise ValueError(f"control must be finite, got acceleration={acceleration}, steering={steering}")
        ego = self.ego
        s_before = ego.s
        self._prev_speed = ego.speed
        self._prev_heading = ego.heading
        ego.set_control(acceleration, steering)
        if self.fleet is None:
            for v in self.road.vehicles:
                if v is not ego:
                    v.act()
            self.road.step(self.dt)
            finished = [v for v in self.road.vehicles if getattr(v, "finished", False)]
        else:
            finished = self._step_fleet()
        self.t += self.dt
        # traffic that finished its route leaves; a new car keeps the density
        for v in finished:
            self.road.vehicles.remove(v)
            self._spawn_one(ego_clear=45.0)
        if self.fleet is not None:
            self.fleet.sync(self.road.vehicles)
        self._snapshot()
        new = self.monitor.update(ego, self.t)
        at_goal = ego.s >= self.dest_s - 1.0 and np.linalg.norm(ego.position - self.destination) < self.config.success_radius
        if at_goal and not self.monitor.infractions:
            self.success = True
        terminated = self.success or self.monitor.terminal or (at_goal and bool(self.monitor.infractions))
        truncated = (not terminated) and self.t >= self.time_limit - 1e-9
        self.done = terminated or truncated
        return StepInfo(self.t, new, self.success, terminated, truncated, ego.s - s_before)

    def _step_fleet(self) -> list:
        """``Road.act`` and ``Road.step`` with the traffic on the fleet's arrays: the
        traffic's actions, every vehicle's kinematics, the collision pass. Returns the
        cars on the road whose route is done."""
        fleet, road = self.fleet, self.road
        fleet.sync(road.vehicles)
        fleet.act(self.dt)
        external = fleet.rows[fleet.m :]
        for v in external:
            if v is not self.ego:
                v.act()
        for v in external:
            v.step(self.dt)
        finished = fleet.move(self.dt)  # in the road's order
        fleet.refresh()
        fleet.collide(self.dt)
        for v in road.vehicles:
            for obj in road.objects:
                v.handle_collisions(obj, self.dt)
        return finished

    # -- observing ------------------------------------------------------------------------
    def ego_state(self) -> np.ndarray:
        ego = self.ego
        yaw_rate = float(np.angle(np.exp(1j * (ego.heading - self._prev_heading)))) / self.dt
        acc = (ego.speed - self._prev_speed) / self.dt
        return np.array([ego.speed, yaw_rate, acc], dtype=np.float32)

    def command(self) -> int:
        """High-level command for CIL from the route: the next junction movement."""
        path, s = self.route, self.ego.s
        i, _ = path.lane_at(s)
        for j in range(i, len(path.lanes)):
            if path.offsets[j] - s > 25.0:
                break
            lane = self.road_map.lanes[path.lanes[j]]
            if lane.kind in ("connector", "entry", "exit"):
                turn = lane.signed_turn()
                return 1 if turn > 0.5 else 2 if turn < -0.5 else 3
        return 0

    def _snapshot(self) -> None:
        """Keep every other car's pose of this step (the motion channel's history)."""
        if self._history_steps > 0:
            pos, heading, speed = self.traffic_state()
            self._past.append(_Snapshot(self.traffic(), pos.copy(), heading.copy(), speed.copy()))

    def past_poses(self) -> dict:
        """``id(car) -> (position, heading)`` ``history_s`` ago for the cars on the road
        now (the raster's channel 4). A car seen for less than that (the episode's
        start, a new spawn) is extrapolated back along its heading at its speed when
        first seen, as if it had been driving; the snapshots hold the cars themselves,
        so an ``id`` is never reused while it is in the history."""
        if self._history_steps <= 0:
            return {}
        cars = self.traffic()
        p, h = self._past_arrays(cars, *self.traffic_state())
        return {id(v): (p[k], h[k]) for k, v in enumerate(cars)}

    def _past_arrays(self, cars: list, now_p: np.ndarray, now_h: np.ndarray, now_v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``past_poses`` of ``cars`` (the other cars now, poses ``now_*``) as arrays
        (position [M, 2], heading [M])."""
        snaps = list(self._past)  # oldest first; the last one is this step's
        if snaps and snaps[0].cars == cars:  # the same cars all along: the oldest holds them all
            age = np.full(len(cars), len(snaps) - 1)
            p, h, speed = snaps[0].position, snaps[0].heading, snaps[0].speed
        else:
            # the oldest pose kept of each car, and how long ago it was; a car in no
            # snapshot (added since this step's) is seen now
            age = np.zeros(len(cars), dtype=int)
            p, h, speed = now_p.copy(), now_h.copy(), now_v.copy()
            todo = set(range(len(cars)))
            for i, snap in enumerate(snaps):
                rows = snap.rows()
                for k in list(todo):
                    r = rows.get(cars[k])
                    if r is not None:
                        age[k] = len(snaps) - 1 - i
                        p[k], h[k], speed[k] = snap.position[r], snap.heading[r], snap.speed[r]
                        todo.discard(k)
                if not todo:
                    break
        missing = (self._history_steps - age) * self.dt  # seconds before it was first seen
        back = (missing * np.where(0.0 > speed, 0.0, speed))[:, None] * np.stack([np.cos(h), np.sin(h)], axis=-1)
        return np.where((missing > 1e-9)[:, None], p - back, p), h

    def observe(self) -> Observation:
        ego = self.ego
        cars = self.traffic()
        pos, hd, speed = self.traffic_state()
        size = np.array([(v.LENGTH, v.WIDTH) for v in cars], dtype=float).reshape(-1, 2)
        p_then, h_then = self._past_arrays(cars, pos, hd, speed) if self._history_steps > 0 else (pos, hd)
        raster = self.observer.raster_arrays(ego.position, ego.heading, pos, hd, size, p_then, h_then, cars)
        goals = self.observer.goals(self.route, ego.s, ego.position, ego.heading)
        return Observation(raster, self.ego_state(), goals, self.command(), self.t)

    def leader(self, within: float = 15.0) -> tuple[float, float] | None:
        """The nearest car ahead in the ego's route corridor (the follower's test of
        ``RouteDriver.leader``: within 2.2 m of the route polyline, not oncoming) whose
        bumper gap is at most ``within`` metres -> (gap, its speed along the route), or None."""
        driver = RouteDriver(DriverParams(look=within + 10.0))
        gap, dv = driver.leader(self.ego, self.road.vehicles)
        if gap is None or gap > within:
            return None
        return float(gap), float(self.ego.speed - dv)

    def traffic(self) -> list[TrafficVehicle]:
        return [v for v in self.road.vehicles if v is not self.ego]

    def traffic_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The other vehicles now, in the road's order: (position [M, 2], heading [M], speed [M])."""
        fleet = self.fleet
        if fleet is not None:
            fleet.sync(self.road.vehicles)
            rows = fleet.others(self.ego)
            return fleet.position[rows], fleet.heading[rows], fleet.speed[rows]
        cars = self.traffic()
        pos = np.array([v.position for v in cars], dtype=float).reshape(-1, 2)
        return pos, np.array([v.heading for v in cars], dtype=float), np.array([v.speed for v in cars], dtype=float)

    def summary(self) -> dict:
        counts = self.monitor.counts()
        return {
            "task": self.task.short_id,
            "seed": self.seed,
            "success": bool(self.success),
            "infractions": int(sum(counts.values())),
            "infractions_by_kind": counts,
            "infractions_per_km": round(self.monitor.per_km(), 3),
            "distance_m": round(self.monitor.distance, 2),
            "route_m": round(self.dest_s - self.s0, 1),
            "progress": round(float(np.clip((self.ego.s - self.s0) / max(self.dest_s - self.s0, 1e-6), 0, 1)), 3),
            "duration_s": round(self.t, 2),
            "timeout": bool(self.done and not self.success and not self.monitor.terminal and self.t >= self.time_limit - 1e-9),
        }


def copy_world(world):
    """Deep copy of a World that shares its static parts (map, network, observer):
    replays identically, at a fraction of a full copy's cost."""
    memo = {id(world.road_map): world.road_map, id(world.observer): world.observer}
    net = getattr(world.road_map, "network", None)
    if net is not None:
        memo[id(net)] = net
    return copy.deepcopy(world, memo)


class RipDriveEnv(gym.Env):
    """gymnasium env over ``World``: action ``[acceleration m/s2, steering rad]``.

    Observation dict: ``raster [C, H, W]``, ``ego [3]``, ``goals [G, 2]``,
    ``command`` (0 follow, 1 left, 2 right, 3 straight). The reward is a dict of
    named terms in ``info["rewards"]`` (progress along the route, infraction
    penalties) summed into the scalar reward.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task_id: str = "ripdash/Town-v0", config: WorldConfig | None = None, render_mode: str | None = None):
        self.world = World(task_id, config)
        cfg = self.world.config.obs
        self.render_mode = render_mode
        lo, hi = EgoVehicle.ACC_RANGE
        self.action_space = gym.spaces.Box(np.array([lo, -EgoVehicle.MAX_STEERING], np.float32), np.array([hi, EgoVehicle.MAX_STEERING], np.float32))
        self.observation_space = gym.spaces.Dict(
            {
                "raster": gym.spaces.Box(-1.0, 1.0, (num_channels(cfg), cfg.size, cfg.size), np.float32),
                "ego": gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
                "goals": gym.spaces.Box(-np.inf, np.inf, (cfg.n_goals, 2), np.float32),
                "command": gym.spaces.Discrete(len(COMMANDS)),
            }
        )

    @staticmethod
    def _obs(o: Observation) -> dict:
        return {"raster": o.raster, "ego": o.ego, "goals": o.goals, "command": o.command}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(2**31))
        obs = self.world.reset(seed)
        return self._obs(obs), {"summary": self.world.summary()}

    def step(self, action):
        a = np.asarray(action, dtype=float).reshape(-1)
        if a.shape != (2,):
            raise ValueError(f"action must be [acceleration, steering], got shape {a.shape}")
        info = self.world.step(float(a[0]), float(a[1]))
        rewards = {"progress": info.progress, "infraction": -10.0 * len(info.new_infractions), "success": 10.0 if info.success and info.terminated else 0.0}
        obs = self._obs(self.world.observe())
        return obs, float(sum(rewards.values())), info.terminated, info.truncated, {"rewards": rewards, "summary": self.world.summary()}

    def render(self):
        from .render import render_world

        return render_world(self.world)
