"""Vehicles on routes: the path object, the route driver, traffic and the ego.

Traffic cars are highway-env ``IDMVehicle``s that follow a lane-level route
(``RoutePath``). Their acceleration is highway-env's IDM law, taken against the
nearest car in their path corridor and against virtual stop lines where they
must yield at a conflict zone (a junction crossing, a merge, a roundabout
entry). The expert autopilot uses the same driver (``RouteDriver``) with
privileged state, so traffic and expert share one set of right-of-way rules.
Gaps are checked analytically, never by copying the simulator.

The classes here drive car by car (the reference); a ``World`` steps its traffic on
arrays (``fleet.Fleet``), which hold the cars' state while they are on its road: the
same law, the same episodes.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from .geometry import wrap
from .lanes import LaneIndex
from .roads import RoadMap

GRAVITY = 9.81


class RoutePath:
    """A route as a lane sequence, flattened into one polyline with arc length s.

    ``points  # [P, 2]``, ``s  # [P]``; ``offsets[i]`` is where lane ``lanes[i]``
    starts along the path.
    """

    def __init__(self, road_map: RoadMap, lanes: list[LaneIndex]):
        if not lanes:
            raise ValueError("empty route")
        self.lanes = list(lanes)
        pts, lane_of = [], []
        offsets = []
        s_total = 0.0
        for i, idx in enumerate(self.lanes):
            lane = road_map.lanes[idx]
            offsets.append(s_total)
            p = lane.points if i == 0 else lane.points[1:]
            pts.append(p)
            lane_of.extend([i] * len(p))
            s_total += lane.length
        self.points = np.vstack(pts)
        self.knot_lane = np.array(lane_of)  # [P] the lane (position in ``lanes``) of each point
        seg = np.diff(self.points, axis=0)
        seg_len = np.maximum(np.linalg.norm(seg, axis=1), 1e-9)
        self.seg_dir = seg / seg_len[:, None]
        self.seg_len = seg_len
        self.s = np.concatenate([[0.0], np.cumsum(seg_len)])
        self.length = float(self.s[-1])
        self.offsets = np.array(offsets)
        self.lane_pos = {idx: i for i, idx in enumerate(self.lanes)}
        h = np.unwrap(np.arctan2(self.seg_dir[:, 1], self.seg_dir[:, 0]))
        self.heading = np.concatenate([[h[0]], (h[:-1] + h[1:]) / 2, [h[-1]]]) if len(h) > 1 else np.array([h[0], h[0]])
        k = np.zeros(len(self.points))
        if len(h) > 1:
            k[1:-1] = np.diff(h) / np.maximum((seg_len[:-1] + seg_len[1:]) / 2, 1e-6)
        # smooth curvature over ~3 m so polyline kinks do not spike it
        ker = np.ones(5) / 5
        self.curvature = np.convolve(k, ker, mode="same")
        self.kinds = [road_map.lanes[idx].kind for idx in self.lanes]
        self.speed_limits = np.array([road_map.lanes[idx].speed_limit for idx in self.lanes])

    def project(self, position: np.ndarray, s_hint: float | None = None, back: float = 8.0, ahead: float = 25.0) -> tuple[float, float]:
        """(s, lateral) of a position; lateral positive to the left of the path."""
        if s_hint is None:
            i0, i1 = 0, len(self.seg_len)
        else:
            i0 = max(int(np.searchsorted(self.s, s_hint - back)) - 1, 0)
            i1 = min(int(np.searchsorted(self.s, s_hint + ahead)) + 1, len(self.seg_len))
            if i1 <= i0:
                i0, i1 = 0, len(self.seg_len)
        a = self.points[i0:i1]
        d = self.seg_dir[i0:i1]
        L = self.seg_len[i0:i1]
        ap = position[None, :] - a
        t = np.sum(ap * d, axis=1)
        tc = np.minimum(np.maximum(t, 0.0), L)  # np.clip without its wrapper
        d2 = np.sum((ap - tc[:, None] * d) ** 2, axis=1)
        j = int(np.argmin(d2))
        tj = t[j] if (i0 + j == 0 and t[j] < 0) or (i0 + j == len(self.seg_len) - 1 and t[j] > L[j]) else tc[j]
        lat = d[j, 0] * ap[j, 1] - d[j, 1] * ap[j, 0]
        return float(self.s[i0 + j] + tj), float(lat)

    def position_at(self, s) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        x = np.interp(s, self.s, self.points[:, 0])
        y = np.interp(s, self.s, self.points[:, 1])
        # extrapolate straight past the end
        over = np.maximum(s - self.length, 0.0)
        x = x + over * self.seg_dir[-1, 0]
        y = y + over * self.seg_dir[-1, 1]
        return np.array([x, y]) if x.ndim == 0 else np.stack([x, y], axis=-1)

    def heading_at(self, s) -> np.ndarray:
        return np.interp(s, self.s, self.heading)

    def lane_at(self, s: float) -> tuple[int, float]:
        """(position in ``lanes``, s within that lane)."""
        i = min(max(int(np.searchsorted(self.offsets, s, side="right")) - 1, 0), len(self.lanes) - 1)
        return i, float(s - self.offsets[i])

    def speed_profile_limit(self, s: float, speed: float, lat_acc: float, decel: float, horizon: float) -> float:
        """Highest speed now from which every upcoming point can be taken within
        ``lat_acc`` (curves) and every lane speed limit reached braking at ``decel``."""
        i0 = int(np.searchsorted(self.s, s))
        i1 = int(np.searchsorted(self.s, s + horizon)) + 1
        ss = self.s[i0:i1]
        if len(ss) == 0:
            return np.inf
        kk = np.abs(self.curvature[i0:i1])
        v_curve = np.sqrt(lat_acc / np.maximum(kk, 1e-4))
        lane_idx = np.clip(np.searchsorted(self.offsets, ss, side="right") - 1, 0, len(self.lanes) - 1)
        v_pt = np.minimum(v_curve, self.speed_limits[lane_idx])
        return float(np.min(np.sqrt(v_pt**2 + 2 * decel * np.maximum(ss - s, 0.0))))


@dataclass
class DriverParams:
    """IDM + yielding parameters of a route driver (highway-env IDM defaults where they exist)."""

    comfort_acc: float = IDMVehicle.COMFORT_ACC_MAX  # 3.0
    comfort_dec: float = 3.5
    acc_max: float = IDMVehicle.ACC_MAX  # 6.0
    time_wanted: float = IDMVehicle.TIME_WANTED  # 1.5 s
    distance_wanted: float = 3.0  # jam gap (bumper to bumper) [m]
    delta: float = IDMVehicle.DELTA
    lat_acc: float = 2.0  # comfortable lateral acceleration in curves [m/s2]
    look: float = 45.0  # look-ahead for leaders and conflicts [m]
    corridor: float = 2.2  # half-width of the path corridor for leaders [m]
    yield_margin: float = 1.5  # extra seconds of gap before entering a conflict zone [s]
    stop_offset: float = 1.5  # stop this far before a conflict zone [m]
    patience: float = 8.0  # after waiting this long a driver stops yielding to cars not yet inside [s]
    speed_factor: float = 1.0  # fraction of the speed limit this driver aims for


def idm(v: float, v0: float, gap: float | None, dv: float, p: DriverParams) -> float:
    """highway-env's IDM law: free-road term minus the interaction term."""
    acc = p.comfort_acc * (1 - (max(v, 0.0) / max(v0, 0.1)) ** p.delta)
    if gap is not None:
        d_star = p.distance_wanted + v * p.time_wanted + v * dv / (2 * np.sqrt(p.comfort_acc * p.comfort_dec))
        acc -= p.comfort_acc * (max(d_star, 0.0) / max(gap, 0.1)) ** 2
    return acc


class RouteDriver:
    """Route following with gap keeping and right-of-way, for any vehicle with a path.

    The vehicle needs: ``position``, ``heading``, ``speed``, ``LENGTH``, ``path``
    (RoutePath), ``s`` (progress along it) and ``uid``. This is the law car by car, the
    reference: ``rip_core.world.fleet`` evaluates it for every car at once, operation
    for operation (a world drives with the fleet unless ``WorldConfig(traffic_arrays=False)``).
    """

    def __init__(self, params: DriverParams | None = None):
        self.p = params or DriverParams()
        self.wait_time = 0.0
        self.yielding_to: list[int] = []
        self.leader_gap: float | None = None
        self.leader_speed = 0.0
        self.commit_s: float | None = None  # path s up to which a driver that ran out of patience goes

    # -- longitudinal ------------------------------------------------------------------
    def leader(self, me, others) -> tuple[float | None, float]:
        """Nearest car in my path corridor ahead: (bumper gap, closing speed)."""
        path = me.path
        s0 = me.s
        best_gap, best_dv = None, 0.0
        i0 = int(np.searchsorted(path.s, s0))
        i1 = int(np.searchsorted(path.s, s0 + self.p.look)) + 1
        pts = path.points[max(i0 - 1, 0) : i1]
        ss = path.s[max(i0 - 1, 0) : i1]
        if len(pts) < 2:
            return None, 0.0
        for o in others:
            if o is me:
                continue
            rel = o.position - me.position
            dist = float(np.hypot(rel[0], rel[1]))
            if dist > self.p.look + 5.0:
                continue
            d = np.hypot(pts[:, 0] - o.position[0], pts[:, 1] - o.position[1])
            j = int(np.argmin(d))
            if d[j] > self.p.corridor + (0.3 if o.speed < 0.5 else 0.0):
                continue
            s_o = ss[j]
            # cars moving against the path direction are oncoming, not leaders
            h_path = path.heading_at(s_o)
            rel_heading = abs(wrap(o.heading - h_path))
            if rel_heading > 2.3 and o.speed > 1.0:
                continue
            gap = s_o - s0 - (me.LENGTH + o.LENGTH) / 2
            if s_o <= s0 + 0.5:
                continue
            if best_gap is None or gap < best_gap:
                v_along = o.speed * np.cos(wrap(o.heading - h_path))
                best_gap, best_dv = gap, me.speed - v_along
        return best_gap, best_dv

    def stop_lines(self, me, others, road_map: RoadMap, dt: float) -> list[float]:
        """Gaps to virtual stop lines before conflict zones where I must yield."""
        path = me.path
        p = self.p
        gaps: list[float] = []
        self.yielding_to = []
        v = max(me.speed, 0.0)
        if self.commit_s is not None and me.s >= self.commit_s:
            self.commit_s = None
        i_lane, _ = path.lane_at(me.s)
        for i in range(i_lane, len(path.lanes)):
            off = path.offsets[i]
            if off - me.s > p.look:
                break
            lane_idx = path.lanes[i]
            my_prio = road_map.lanes[lane_idx].priority
            for c in road_map.conflicts.get(lane_idx, ()):
                d_in = off + c.s_in - me.s - me.LENGTH / 2
                d_out = off + c.s_out - me.s + me.LENGTH / 2
                if d_out < 0 or d_in > p.look:
                    continue
                inside = d_in <= 0.0
                if inside:
                    continue  # committed: clear the zone
                can_stop = d_in > v * v / (2 * 6.0) + 0.5
                # do not block the box: enter only if there is room beyond the zone
                if can_stop and self.leader_gap is not None and self.leader_gap < d_out + p.distance_wanted and self.leader_speed < 1.0:
                    gaps.append(max(d_in - p.stop_offset, 0.05))
                    continue
                other_prio = road_map.lanes[c.other].priority
                for o in others:
                    if o is me or getattr(o, "path", None) is None:
                        continue
                    pos = o.path.lane_pos.get(c.other)
                    if pos is None or lane_idx in o.path.lane_pos:
                        continue
                    o_off = o.path.offsets[pos]
                    o_in = o_off + c.other_in - o.s - o.LENGTH / 2
                    o_out = o_off + c.other_out - o.s + o.LENGTH / 2
                    if o_out < 0 or o_in > p.look:
                        continue
                    o_inside = o_in <= 0.0
                    if o_inside:
                        must_yield = True
                    elif not can_stop:
                        must_yield = False
                    else:
                        t_me = d_in / max(v, 1.0)
                        t_o = o_in / max(o.speed, 1.0)
                        t_clear = t_me + (d_out - d_in) / max(v, 2.0) + p.yield_margin
                        if my_prio > other_prio:
                            must_yield = False
                        elif my_prio < other_prio:
                            must_yield = t_o < t_clear
                        else:
                            first = (t_o, o.uid) < (t_me, me.uid)
                            must_yield = first and t_o < t_clear
                        if must_yield and (self.commit_s is not None or (self.wait_time > p.patience and me.speed < 0.5)):
                            # break a deadlock: go when nobody is inside, and keep going until
                            # past this zone (yielding again on the way in would restart the wait)
                            must_yield = False
                            if self.commit_s is None:
                                self.commit_s = float(off + c.s_out)
                    if must_yield:
                        gaps.append(max(d_in - p.stop_offset, 0.05))
                        self.yielding_to.append(o.uid)
                        break
        if self.yielding_to and me.speed < 0.5:
            self.wait_time += dt
        elif not self.yielding_to:
            self.wait_time = 0.0
        return gaps

    def acceleration(self, me, others, road_map: RoadMap, dt: float, target_speed: float, extra_stops: tuple[float, ...] = ()) -> float:
        p = self.p
        v = me.speed
        v0 = min(target_speed, me.path.speed_profile_limit(me.s, v, p.lat_acc, 2.0, max(25.0, v * 4)))
        gap, dv = self.leader(me, others)
        self.leader_gap = gap
        self.leader_speed = v - dv
        acc = idm(v, v0, gap, dv, p)
        for g in list(self.stop_lines(me, others, road_map, dt)) + list(extra_stops):
            acc = min(acc, idm(v, v0, g, v, p))
        return float(np.clip(acc, -p.acc_max, p.acc_max))

    # -- lateral -----------------------------------------------------------------------
    @staticmethod
    def steering(me, lookahead: float | None = None) -> float:
        """Pure pursuit on the path, converted to highway-env's bicycle steering."""
        L = lookahead if lookahead is not None else max(4.0, 0.9 * me.speed + 2.0)
        target = me.path.position_at(me.s + L)
        rel = target - me.position
        alpha = wrap(np.arctan2(rel[1], rel[0]) - me.heading)
        ld = max(float(np.hypot(rel[0], rel[1])), 1.0)
        kappa = 2 * np.sin(alpha) / ld
        # highway-env: heading rate = v sin(beta) / (L/2), beta = atan(tan(delta)/2)
        sin_beta = np.clip(kappa * me.LENGTH / 2, -0.99, 0.99)
        delta = np.arctan(2 * np.tan(np.arcsin(sin_beta)))
        return float(np.clip(delta, -np.pi / 3, np.pi / 3))


_UID = [0]


def _next_uid() -> int:
    _UID[0] += 1
    return _UID[0]


class _FleetField:
    """A vehicle attribute that lives in its fleet's array ``Fleet.<column>[row]`` while the
    vehicle is on the fleet's road (``vehicle.fleet`` set), and on the vehicle otherwise.
    Reads and writes go to wherever it lives, so the vehicles stay the road's objects
    while their hot state is in arrays (``rip_core.world.fleet``)."""

    def __init__(self, column: str, scalar: bool = True):
        self.get_column = operator.attrgetter(column)
        self.scalar = scalar

    def __set_name__(self, owner, name: str) -> None:
        self.local = "_" + name

    def __get__(self, vehicle, owner=None):
        if vehicle is None:
            return self
        fleet = vehicle.fleet
        if fleet is None:
            return vehicle.__dict__[self.local]
        value = self.get_column(fleet)[vehicle.row]
        return value.item() if self.scalar else value

    def __set__(self, vehicle, value) -> None:
        fleet = vehicle.__dict__.get("fleet")
        if fleet is None:
            vehicle.__dict__[self.local] = value
        else:
            self.get_column(fleet)[vehicle.row] = value
            fleet.version += 1


class TrafficVehicle(IDMVehicle):
    """A highway-env IDM car on a lane-level route, yielding at conflict zones.

    Lane changes are off (our roads have one lane per direction, and ring lanes
    are chosen by route). Collisions between traffic cars are not checked: only
    the ego's collisions count, so a rare traffic conflict never blocks a road.

    Two ways to drive it, with the same episodes: ``act``/``step`` per vehicle (the
    reference: ``RouteDriver`` and highway-env's ``Vehicle.step``), or as one of a
    ``Fleet``'s rows (the world's default), where ``position``, ``heading``, ``speed``,
    ``s``, ``target_speed`` and ``crashed`` live in the fleet's arrays and the fleet
    steps every car at once. On a fleet, the driver's yield state (``driver.wait_time``,
    ``commit_s``, ``leader_gap``, ``leader_speed``) and ``_dwell`` are the fleet's too,
    written back to the vehicle when it leaves the road.
    """

    position = _FleetField("position", scalar=False)
    heading = _FleetField("heading")
    speed = _FleetField("speed")
    s = _FleetField("s")
    target_speed = _FleetField("target_speed")
    crashed = _FleetField("crashed")

    def __init__(self, road, road_map: RoadMap, path: RoutePath, s: float, speed: float, target_speed: float, params: DriverParams | None = None, uid: int | None = None, stops: list[tuple[float, float]] | None = None):
        self.fleet = None  # the Fleet whose arrays hold this car's state (set by the fleet)
        self.row = -1
        self.road_map = road_map
        self.path = path
        self.s = float(s)
        self.uid = uid if uid is not None else _next_uid()
        pos = path.position_at(s)
        # built off the road: highway-env would look up the closest lane; the route names it
        super().__init__(None, pos, float(path.heading_at(s)), speed, target_speed=target_speed, enable_lane_change=False)
        self.road = road
        self.lane_index = self.target_lane_index = path.lanes[path.lane_at(self.s)[0]]
        self.lane = road_map.lanes[self.lane_index]
        self.driver = RouteDriver(params)
        self.check_collisions = False
        self.finished = False
        self.stops = list(stops or [])  # (s along path, dwell seconds): stopping traffic
        self._dwell = 0.0

    @property
    def lane_index(self):
        return self._lane_index if self.fleet is None else self.path.lanes[self.fleet.lane_pos[self.row]]

    @lane_index.setter
    def lane_index(self, index) -> None:
        self._lane_index = index

    @property
    def lane(self):
        return self._lane if self.fleet is None else self.road_map.lanes[self.lane_index]

    @lane.setter
    def lane(self, lane) -> None:
        self._lane = lane

    @property
    def action(self) -> dict:
        if self.fleet is None:
            return self._action
        return {"acceleration": self.fleet.acceleration[self.row].item(), "steering": self.fleet.steering[self.row].item()}

    @action.setter
    def action(self, action: dict) -> None:
        if self.fleet is None:
            self._action = action
        else:
            self.fleet.acceleration[self.row] = action["acceleration"]
            self.fleet.steering[self.row] = action["steering"]

    def on_state_update(self) -> None:
        if getattr(self, "path", None) is None:
            return super().on_state_update()
        self.s, _ = self.path.project(self.position, self.s)
        i, _ = self.path.lane_at(self.s)
        self.lane_index = self.path.lanes[i]
        self.lane = self.road_map.lanes[self.lane_index]
        if self.s >= self.path.length - 2.0:
            self.finished = True

    def act(self, action=None) -> None:
        if self.crashed:
            return
        extra = []
        if self.stops:
            s_stop, dwell = self.stops[0]
            gap = s_stop - self.s
            if gap < self.driver.p.distance_wanted + 1.5 and self.speed < 0.3:
                self._dwell += getattr(self.road, "dt", 0.1)
                extra.append(0.05)
                if self._dwell >= dwell:
                    self.stops.pop(0)
                    self._dwell = 0.0
            elif gap > -2.0:
                extra.append(max(gap, 0.05))
            else:
                self.stops.pop(0)
        dt = getattr(self.road, "dt", 0.1)
        acc = self.driver.acceleration(self, self.road.vehicles, self.road_map, dt, self.target_speed, tuple(extra))
        # drivers compensate the slope (gravity along the grade acts in step())
        acc += GRAVITY * self.road_map.grade(self.position, self.heading) if not self.road_map.flat else 0.0
        steer = RouteDriver.steering(self)
        self.action = {"acceleration": float(acc), "steering": float(np.clip(steer, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))}

    def step(self, dt: float) -> None:
        if not self.road_map.flat:
            self.action["acceleration"] = float(self.action["acceleration"]) - GRAVITY * self.road_map.grade(self.position, self.heading)
        Vehicle.step(self, dt)
        self.speed = max(self.speed, 0.0)


class EgoVehicle(Vehicle):
    """The ego car: continuous (acceleration, steering) control, gravity on slopes."""

    MAX_STEERING = np.pi / 4
    ACC_RANGE = (-6.0, 3.0)

    def __init__(self, road, road_map: RoadMap, path: RoutePath, s: float, speed: float):
        self.road_map = road_map
        self.path = path
        self.s = float(s)
        self.uid = 0
        pos = path.position_at(s)
        super().__init__(None, pos, float(path.heading_at(s)), speed)  # its lane is looked up when asked
        self.road = road
        self.check_collisions = True
        self.lateral = 0.0
        self.applied_acc = 0.0

    @property
    def lane_index(self):
        """highway-env's closest lane to the ego now (looked up when asked: nothing in the
        step needs it)."""
        return self.road.network.get_closest_lane_index(self.position, self.heading) if self.road else None

    @lane_index.setter
    def lane_index(self, index) -> None:
        pass  # always the closest lane now

    @property
    def lane(self):
        return self.road.network.get_lane(self.lane_index) if self.road else None

    @lane.setter
    def lane(self, lane) -> None:
        pass

    def on_state_update(self) -> None:
        if getattr(self, "path", None) is None:
            return super().on_state_update()
        self.s, self.lateral = self.path.project(self.position, self.s, back=10.0, ahead=30.0)

    def set_control(self, acceleration: float, steering: float) -> None:
        lo, hi = self.ACC_RANGE
        acc = float(min(max(acceleration, lo), hi))
        steer = float(min(max(steering, -self.MAX_STEERING), self.MAX_STEERING))
        self.action = {"acceleration": acc, "steering": steer}

    def act(self, action=None) -> None:
        if action is not None:
            self.set_control(action["acceleration"], action["steering"])

    def step(self, dt: float) -> None:
        acc = self.action["acceleration"]
        if not self.road_map.flat:
            acc = acc - GRAVITY * self.road_map.grade(self.position, self.heading)
        self.applied_acc = acc
        saved = dict(self.action)
        self.action = {"acceleration": acc, "steering": saved["steering"]}
        Vehicle.step(self, dt)
        self.action = saved
        if self.speed < 0.0:  # no reversing: brakes hold the car
            self.speed = 0.0
