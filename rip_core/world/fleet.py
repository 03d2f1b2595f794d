"""The traffic step as array operations over every vehicle at once.

A ``Fleet`` holds the hot state of the vehicles on one road as arrays, one row per
vehicle: position ``[n, 2]``, heading, speed, route progress ``s``, the drivers' IDM
parameters and yield state ``[n]``, and every row's route (``RoutePath``) laid out flat
(knots of all routes end to end, ``base[r]`` where row r's start). Traffic cars
(``TrafficVehicle``) are attached to it: their ``position``, ``heading``, ``speed``, ...
read and write the fleet's rows. The ego (and any other vehicle that steps itself) is
an *external* row, refreshed from its object at every ``sync``.

One control step is ``sync`` (re-lay the rows out if the road's vehicle list changed),
``act`` (every traffic car's acceleration and steering), the external vehicles' own
``step``, ``move`` (every traffic car's kinematics and its progress along its route)
and ``collide`` (the external vehicles against everyone). ``drive`` answers the same
driving question for an external row with its own driver (the autopilot for the ego),
in the traffic's pass when it comes first on a state (``version`` counts the changes).

What each step computes, all rows at once:
- progress ``s``: the nearest route segment in a window around the last ``s``, one
  ``[rows, window]`` gather;
- leaders: the cars within a driver's look-ahead that sit in its route corridor. A map
  table (``LaneTables.near``: grid cell -> lanes with a knot within the corridor) names
  the few cars that can be near a row's route window; only those pairs are measured;
- stop lines: each route's conflict zones, tabled when the rows are laid out, filtered
  to those ahead, joined with the cars whose routes run through the crossing lane
  (``rows_of_lane``; ``last[row, lane]`` the route's last position of a lane), the
  right-of-way rule evaluated for every (zone, car) pair;
- IDM, the curve and speed-limit profile (per-route tables) and pure pursuit.

The rows reproduce the per-vehicle reference (``RouteDriver`` and highway-env's
``Vehicle.step``, ``traffic.py``) operation for operation, so the episodes are the same
to the last bit: every array expression is the reference's scalar expression with the
same IEEE operations in the same order; NumPy's vectorised transcendental loops give
the same results as its scalar calls; ``np.interp`` and ``searchsorted`` are
re-implemented per row with numpy's own rules; Python's ``max``/``min`` keep their
argument order (``_pymax``); ties go to the first car in the road's list, as the
reference's loops do. One exception to arrays: the IDM ratios' powers go through
Python's ``pow`` (``_pypow``), which is libm's and differs in the last bit from both
NumPy's vectorised power and ``x * x`` for about one input in a thousand.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from functools import lru_cache

import numpy as np

from .geometry import wrap
from .lanes import LaneIndex
from .roads import RoadMap
from .traffic import GRAVITY, DriverParams, EgoVehicle, RouteDriver, RoutePath, TrafficVehicle

#: knots per block of the two-level route search
_BLOCK = 16
#: highway-env's Vehicle.MAX_SPEED: acceleration is capped above it
_MAX_SPEED = 40.0
_PARAMS = tuple(f.name for f in fields(DriverParams))


def _pymax(a, b):
    """Python's ``max(a, b)`` elementwise: ``b`` only where ``b > a``."""
    return np.where(b > a, b, a)


def _pymin(a, b):
    """Python's ``min(a, b)`` elementwise: ``b`` only where ``b < a``."""
    return np.where(b < a, b, a)


def _clip(x, lo, hi):
    """``np.clip``'s values without its Python wrapper: ``minimum(maximum(x, lo), hi)`` (the
    two differ only in the sign of a zero at a bound of 0, which no sum here keeps)."""
    return np.minimum(np.maximum(x, lo), hi)


def _pypow(base: np.ndarray, exponent) -> np.ndarray:
    """``base ** exponent`` with Python's (libm's) ``pow``, elementwise."""
    e = exponent.tolist() if isinstance(exponent, np.ndarray) else [exponent] * base.size
    return np.array(list(map(pow, base.tolist(), e)), dtype=float)


# ------------------------------------------------------------------------------------------
# per-map tables
@dataclass
class LaneTables:
    """A map's lanes as integer ids with the tables the fleet reads.

    ``near [G, L + 1]``: grid cell -> the lanes with a knot within ``radius`` of some
    point of the cell (the last column: no lane, never near). Conflicts in CSR form over
    lane ids, each lane's in ``RoadMap.conflicts`` order: lane ``a``'s are entries
    ``conf_start[a]:conf_start[a + 1]`` of ``conf_s_in``, ``conf_s_out``, ``conf_other``,
    ``conf_other_in``, ``conf_other_out`` ``[C]``."""

    index: dict[LaneIndex, int]
    priority: np.ndarray  # [L] int
    conf_start: np.ndarray  # [L + 1]
    conf_s_in: np.ndarray  # [C]
    conf_s_out: np.ndarray
    conf_other: np.ndarray  # [C] int
    conf_other_in: np.ndarray
    conf_other_out: np.ndarray
    radius: float
    origin: np.ndarray  # [2]
    cell: float
    grid: tuple[int, int]  # cells along x, y
    near: np.ndarray  # [G, L + 1] bool

    def cells(self, xy: np.ndarray) -> np.ndarray:
        """Grid cell of points ``[n, 2]`` -> ``[n]``. A point off the grid takes the nearest
        border cell: the border cells are farther than ``radius`` from every lane."""
        ij = np.minimum(np.maximum(((xy - self.origin) * (1.0 / self.cell)).astype(np.int64), 0), self._last_cell)
        return ij[:, 0] * self.grid[1] + ij[:, 1]

    def __post_init__(self) -> None:
        self._last_cell = np.array(self.grid) - 1

    def __deepcopy__(self, memo) -> "LaneTables":
        return self  # a map's static tables: a copied world shares them, as it shares the map


@lru_cache(maxsize=64)
def lane_tables(road_map: RoadMap, radius: float = 2.5, cell: float = 2.0) -> LaneTables:
    """The fleet's tables of a map (built once per map and corridor radius)."""
    index = {idx: i for i, idx in enumerate(road_map.lanes)}
    lanes = list(road_map.lanes.values())
    priority = np.array([ln.priority for ln in lanes], dtype=np.int64)
    rows = [[(c.s_in, c.s_out, index[c.other], c.other_in, c.other_out) for c in road_map.conflicts.get(idx, ())] for idx in road_map.lanes]
    conf_start = np.concatenate([[0], np.cumsum([len(r) for r in rows])]).astype(np.int64)
    flat = np.array([c for r in rows for c in r], dtype=float).reshape(-1, 5)
    # a point of a cell lies within ``radius`` of a knot only if the cell's centre lies
    # within ``radius`` + half the cell's diagonal of it
    reach = radius + cell * np.sqrt(0.5) + 1e-6  # (and a hair more than rounding moves a point)
    lo = road_map.bounds(margin=reach + cell)[:2]
    hi = road_map.bounds(margin=reach + cell)[2:]
    gx, gy = (int(np.ceil(v)) for v in (hi - lo) / cell)
    near = np.zeros((gx * gy, len(lanes) + 1), dtype=bool)
    k = int(np.ceil(reach / cell)) + 1
    offs = np.stack(np.meshgrid(np.arange(-k, k + 1), np.arange(-k, k + 1), indexing="ij"), axis=-1).reshape(-1, 2)  # [O, 2]
    for li, lane in enumerate(lanes):
        home = np.floor((lane.points - lo) / cell).astype(np.int64)  # [P, 2]
        ij = (home[:, None, :] + offs[None, :, :]).reshape(-1, 2)
        centre = lo + (ij + 0.5) * cell
        knot = np.repeat(lane.points, len(offs), axis=0)
        ok = np.linalg.norm(centre - knot, axis=1) <= reach
        ok &= (ij[:, 0] >= 0) & (ij[:, 0] < gx) & (ij[:, 1] >= 0) & (ij[:, 1] < gy)
        near[ij[ok, 0] * gy + ij[ok, 1], li] = True
    return LaneTables(
        index,
        priority,
        conf_start,
        flat[:, 0].copy(),
        flat[:, 1].copy(),
        flat[:, 2].astype(np.int64),
        flat[:, 3].copy(),
        flat[:, 4].copy(),
        float(radius),
        lo,
        float(cell),
        (gx, gy),
        near,
    )


# ------------------------------------------------------------------------------------------
# per-route arrays
@dataclass
class _Route:
    """One route's arrays for the flat layout: per knot ``[P]``, per lane ``[N]``, and
    ``last [L]`` (the route's last position of each map lane, -1 if not on it)."""

    path: RoutePath
    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    dir_x: np.ndarray  # [P]: segment k's direction from knot k (the last entry unused)
    dir_y: np.ndarray
    seg_len: np.ndarray
    knot_lane: np.ndarray  # [P] the route lane each knot belongs to
    lane_off: np.ndarray  # [N]
    lane_id: np.ndarray  # [N]
    last: np.ndarray  # [L]
    v_pt2: dict  # lat_acc -> [P] squared speed bound at each knot (curves, limits)
    zones: dict  # the conflict zones along the route, see ``_zones``

    @classmethod
    def of(cls, path: RoutePath, tables: LaneTables) -> "_Route":
        pad = lambda a, v: np.concatenate([a, [v]])  # noqa: E731
        last = np.full(len(tables.index), -1, dtype=np.int64)
        for idx, pos in path.lane_pos.items():
            last[tables.index[idx]] = pos
        return cls(
            path,
            path.s,
            path.points[:, 0].copy(),
            path.points[:, 1].copy(),
            path.heading,
            pad(path.seg_dir[:, 0], 0.0),
            pad(path.seg_dir[:, 1], 0.0),
            pad(path.seg_len, 1.0),
            path.knot_lane,
            path.offsets,
            np.array([tables.index[idx] for idx in path.lanes], dtype=np.int64),
            last,
            {},
            _zones(path, tables),
        )

    def speed_bound2(self, lat_acc: float) -> np.ndarray:
        """``v_pt ** 2`` of ``RoutePath.speed_profile_limit`` at every knot -> [P]."""
        out = self.v_pt2.get(lat_acc)
        if out is None:
            p = self.path
            kk = np.abs(p.curvature)
            v_curve = np.sqrt(lat_acc / np.maximum(kk, 1e-4))
            lane_idx = np.clip(np.searchsorted(p.offsets, p.s, side="right") - 1, 0, len(p.lanes) - 1)
            v_pt = np.minimum(v_curve, p.speed_limits[lane_idx])
            out = self.v_pt2[lat_acc] = v_pt**2
        return out


def _zones(path: RoutePath, tables: LaneTables) -> dict:
    """The conflict zones along a route, in ``RouteDriver.stop_lines``' loop order (route
    lane, then the lane's conflicts) -> arrays ``[Z]``: ``lane`` (its route lane), ``off``
    (that lane's offset on the route), ``enter``/``leave`` (``off + s_in``, ``off + s_out``:
    the zone along the route, the reference's first sums), ``lane_id``, ``other`` (the
    crossing lane's id), ``other_in``/``other_out`` (the zone along the crossing lane)."""
    lane, conf = [], []
    for i, idx in enumerate(path.lanes):
        a = tables.index[idx]
        c = np.arange(tables.conf_start[a], tables.conf_start[a + 1])
        lane.append(np.full(len(c), i, dtype=np.int64))
        conf.append(c)
    lane, conf = np.concatenate(lane), np.concatenate(conf)
    off = path.offsets[lane]
    ids = np.array([tables.index[idx] for idx in path.lanes], dtype=np.int64)
    return {
        "lane": lane,
        "off": off,
        "enter": off + tables.conf_s_in[conf],
        "leave": off + tables.conf_s_out[conf],
        "lane_id": ids[lane],
        "other": tables.conf_other[conf],
        "other_in": tables.conf_other_in[conf],
        "other_out": tables.conf_other_out[conf],
    }


# ------------------------------------------------------------------------------------------
class Fleet:
    """The vehicles of one road as arrays (see the module docstring).

    Rows: the traffic cars in the road's order (``0:m``), then the external vehicles
    (``m:n``, the ego). ``order [n]`` is each row's position in ``road.vehicles``: between
    equal candidates the first in that list wins, as in the reference's loops."""

    #: per-row state arrays, carried over when the rows are laid out again
    _STATE = ("heading", "speed", "s", "target_speed", "crashed", "acceleration", "steering", "lane_pos", "dwell", "stop_s", "stop_dwell", "wait", "commit", "leader_gap", "leader_speed")
    _DTYPES = {"crashed": bool, "lane_pos": np.int64}

    def __init__(self, road_map: RoadMap):
        self.road_map = road_map
        self.tables = lane_tables(road_map)
        self.vehicles: list = []  # the road's list as last laid out
        self.rows: list = []  # the vehicle of each row
        self.n = self.m = 0  # rows; traffic rows (0:m)
        self._routes: dict[RoutePath, _Route] = {}  # (keyed by the objects: a deep copy keeps them apart)
        self._impacts: set[int] = set()  # traffic rows with an impact to apply at their next move
        self._others: dict = {}  # vehicle -> the rows of all others
        self._external: list = []
        self.version = 0  # counts the changes of state; the traffic acted on state ``_acted``
        self._acted = -1
        self.position = np.zeros((0, 2))
        for name in self._STATE:
            setattr(self, name, np.zeros(0, dtype=self._DTYPES.get(name, float)))

    # -- layout ---------------------------------------------------------------------------
    def sync(self, vehicles: list) -> None:
        """Make the rows the road's vehicles (a new layout when cars were added or removed)
        and read the external vehicles' state."""
        if vehicles != self.vehicles:
            self._layout(list(vehicles))
            self.version += 1
        self.refresh()

    def refresh(self) -> None:
        """Read the external vehicles' (the ego's) state into their rows."""
        for r in range(self.m, self.n):
            v = self.rows[r]
            x, y = v.position.tolist()
            now = (x, y, v.heading, v.speed, v.s if self.has_route[r] else np.nan)
            if now != self._external[r - self.m]:
                self._external[r - self.m] = now
                self.position[r] = x, y
                self.heading[r], self.speed[r], self.s[r] = now[2:]
                self.version += 1

    def others(self, vehicle) -> np.ndarray:
        """The rows of every vehicle but ``vehicle``, in the road's order -> ``[n - 1]``."""
        rows = self._others.get(vehicle)
        if rows is None:
            rows = self._others[vehicle] = np.array([r for r in np.argsort(self.order) if self.rows[r] is not vehicle], dtype=np.int64)
        return rows

    def row_of(self, vehicle) -> int:
        """The row of an external vehicle."""
        for r in range(self.m, self.n):
            if self.rows[r] is vehicle:
                return r
        raise KeyError("vehicle is not on this fleet's road")

    def _layout(self, vehicles: list) -> None:
        traffic = [v for v in vehicles if isinstance(v, TrafficVehicle)]
        external = [v for v in vehicles if not isinstance(v, TrafficVehicle)]
        kept = {id(v) for v in traffic}
        for v in self.rows[: self.m]:
            if id(v) not in kept:
                self._detach(v)
        for v in traffic:
            if v.fleet is not None and v.fleet is not self:
                v.fleet._detach(v)
        rows = traffic + external
        n, m = len(rows), len(traffic)
        # kept cars' state from the old arrays, new cars' from their objects
        src = np.array([v.row if v.fleet is self else -1 for v in traffic], dtype=np.int64)
        take = np.maximum(src, 0)
        position = np.zeros((n, 2))
        if m and self.n:
            position[:m] = self.position[take]
        self.position = position
        for name in self._STATE:
            a = getattr(self, name)
            new = np.zeros(n, dtype=a.dtype)
            if m and len(a):
                new[:m] = a[take]
            setattr(self, name, new)
        for r in np.flatnonzero(src < 0):
            self._attach(int(r), traffic[r])
        for r, v in enumerate(traffic):
            v.fleet, v.row = self, r
        self._impacts = {r for r in range(m) if traffic[r].impact is not None}
        self.vehicles = vehicles
        self.rows = rows
        self.n, self.m = n, m
        pos = {id(v): i for i, v in enumerate(vehicles)}
        self.order = np.array([pos[id(v)] for v in rows], dtype=np.int64)
        self._others = {}
        self._external: list = [None] * (n - m)  # the external rows' state as last read
        self.length_car = np.array([v.LENGTH for v in rows], dtype=float)
        self.diagonal = np.array([v.diagonal for v in rows], dtype=float)
        routed = (TrafficVehicle, EgoVehicle)
        self.has_route = np.array([isinstance(v, routed) for v in rows], dtype=bool)
        self.uid = np.array([v.uid if isinstance(v, routed) else -1 for v in rows], dtype=np.int64)
        params = [v.driver.p if isinstance(v, TrafficVehicle) else DriverParams() for v in rows]
        self.params = {name: np.array([getattr(q, name) for q in params], dtype=float) for name in _PARAMS}
        self._v2_lat = self.params["lat_acc"].copy()  # the lat_acc of each row's speed bounds k_v2
        self._layout_routes([v.path if isinstance(v, routed) else None for v in rows])

    def _attach(self, r: int, v: TrafficVehicle) -> None:
        """Row ``r`` takes car ``v``'s state (held on the car until now)."""
        d = v.__dict__
        self.position[r] = d["_position"]
        for name in ("heading", "speed", "s", "target_speed", "crashed"):
            getattr(self, name)[r] = d["_" + name]
        self.acceleration[r] = d["_action"]["acceleration"]
        self.steering[r] = d["_action"]["steering"]
        self.lane_pos[r] = v.path.lane_at(d["_s"])[0]
        self.dwell[r] = v._dwell
        self.stop_s[r], self.stop_dwell[r] = v.stops[0] if v.stops else (np.inf, 0.0)
        drv = v.driver
        self.wait[r] = drv.wait_time
        self.commit[r] = np.nan if drv.commit_s is None else drv.commit_s
        self.leader_gap[r] = np.nan if drv.leader_gap is None else drv.leader_gap
        self.leader_speed[r] = drv.leader_speed

    def _detach(self, v: TrafficVehicle) -> None:
        """Car ``v`` leaves the fleet: its state goes back onto it."""
        r = v.row
        d = v.__dict__
        d["_position"] = self.position[r].copy()
        for name in ("heading", "speed", "s", "target_speed", "crashed"):
            d["_" + name] = getattr(self, name)[r].item()
        d["_action"] = {"acceleration": self.acceleration[r].item(), "steering": self.steering[r].item()}
        d["_lane_index"] = v.path.lanes[self.lane_pos[r]]
        d["_lane"] = self.road_map.lanes[d["_lane_index"]]
        v._dwell = self.dwell[r].item()
        drv = v.driver
        drv.wait_time = self.wait[r].item()
        drv.commit_s = None if np.isnan(self.commit[r]) else self.commit[r].item()
        drv.leader_gap = None if np.isnan(self.leader_gap[r]) else self.leader_gap[r].item()
        drv.leader_speed = self.leader_speed[r].item()
        v.fleet, v.row = None, -1

    def _layout_routes(self, paths: list) -> None:
        """Every row's route end to end: knot arrays ``k_* [K]`` with ``base [n]`` and
        ``knots [n]``; route-lane arrays ``l_* `` with ``lane_base [n]``, ``lanes [n]``;
        ``last [n, L]``; and the coarse knots ``[n, M]`` of the route search."""
        t = self.tables
        routes = {}
        for path in paths:
            if path is not None and path not in routes:
                routes[path] = self._routes.get(path) or _Route.of(path, t)
        self._routes = routes
        rr = [routes[p] if p is not None else None for p in paths]
        present = [r for r in rr if r is not None]
        P = np.array([len(r.s) if r else 0 for r in rr], dtype=np.int64)
        N = np.array([len(r.lane_off) if r else 0 for r in rr], dtype=np.int64)
        self.base = (np.cumsum(P) - P).astype(np.int64)
        self.knots = P
        self.lane_base = (np.cumsum(N) - N).astype(np.int64)
        self.lanes = N

        def cat(name, pad, dtype=float):
            # every route's array end to end, then a block of padding (window gathers may overrun)
            return np.concatenate([getattr(r, name) for r in present] + [np.full(_BLOCK, pad, dtype=dtype)])

        self.k_s = cat("s", np.inf)
        self.k_x, self.k_y, self.k_h = cat("x", 0.0), cat("y", 0.0), cat("heading", 0.0)
        self.k_dx, self.k_dy, self.k_len = cat("dir_x", 0.0), cat("dir_y", 0.0), cat("seg_len", 1.0)
        self.k_lane = cat("knot_lane", 0, np.int64)
        self.k_v2 = np.concatenate([r.speed_bound2(q) for r, q in zip(rr, self.params["lat_acc"].tolist()) if r is not None] + [np.zeros(_BLOCK)])
        self.l_off = cat("lane_off", np.inf)
        self.l_id = cat("lane_id", -1, np.int64)
        self.last = np.stack([r.last if r else np.full(len(t.index), -1, dtype=np.int64) for r in rr]) if rr else np.zeros((0, len(t.index)), dtype=np.int64)
        # lane id -> the rows whose route runs through it: rows_of_lane[on_lane[a]:on_lane[a + 1]]
        lanes_of, rows_of = (self.last.T >= 0).nonzero()
        self.rows_of_lane = rows_of
        self.on_lane = np.searchsorted(lanes_of, np.arange(len(t.index) + 1))
        self.route_length = np.array([r.path.length if r else 0.0 for r in rr])
        self.end_dir = np.array([r.path.seg_dir[-1] if r else (0.0, 0.0) for r in rr]).reshape(-1, 2)
        Z = np.array([len(r.zones["lane"]) if r else 0 for r in rr], dtype=np.int64)
        self.z_start = np.concatenate([[0], np.cumsum(Z)]).astype(np.int64)  # row r's zones: z_start[r]:z_start[r + 1]
        self.z_row = np.repeat(np.arange(len(rr)), Z)
        self.zones = {key: np.concatenate([r.zones[key] for r in present]) for key in present[0].zones} if present else {}
        M = int(np.ceil(P.max() / _BLOCK)) if len(P) else 0
        first = _BLOCK * np.arange(M)[None, :]
        self.coarse = np.where(first < P[:, None], self.k_s[np.minimum(self.base[:, None] + first, len(self.k_s) - 1)], np.inf)  # [n, M]

    # -- route queries (numpy's searchsorted and interp, per row) ----------------------------
    def _count(self, rows: slice, x: np.ndarray, strict: bool) -> np.ndarray:
        """Per row: how many of its route knots lie below ``x`` (``strict``: ``s < x``,
        searchsorted 'left'; else ``s <= x``, 'right'); ``x [k]`` or ``[k, Q]`` (Q queries a
        row) -> the same shape. A coarse pass over every ``_BLOCK``-th knot, then one block."""
        below = np.less if strict else np.less_equal
        xq = x.reshape(len(x), -1)  # [k, Q]
        c = below(self.coarse[rows][:, None, :], xq[:, :, None]).sum(axis=2)  # [k, Q]
        start = _BLOCK * np.maximum(c - 1, 0)
        local = start[:, :, None] + np.arange(_BLOCK)  # [k, Q, B]
        vals = self.k_s[self.base[rows][:, None, None] + local]
        n = start + (below(vals, xq[:, :, None]) & (local < self.knots[rows][:, None, None])).sum(axis=2)
        return n.reshape(x.shape)

    def _interp(self, rows: slice, x: np.ndarray, f: np.ndarray, j: np.ndarray | None = None) -> np.ndarray:
        """``np.interp(x[r], route_s[r], f[r])`` per row, ``f`` a knot array (``k_x`` ...);
        ``j``: the knots at most ``x``, less one, if known."""
        j = self._count(rows, x, strict=False) - 1 if j is None else j
        P = self.knots[rows]
        base = self.base[rows]
        jj = base + _clip(j, 0, P - 2)
        s0, s1 = self.k_s[jj], self.k_s[jj + 1]
        f0, f1 = f[jj], f[jj + 1]
        out = (f1 - f0) / (s1 - s0) * (x - s0) + f0
        out = np.where(s0 == x, f0, out)
        out = np.where(j < 0, f[base], out)
        return np.where(j >= P - 1, f[base + P - 1], out)

    def _position_at(self, rows: slice, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``RoutePath.position_at`` per row -> (x [k], y [k])."""
        j = self._count(rows, s, strict=False) - 1
        x = self._interp(rows, s, self.k_x, j)
        y = self._interp(rows, s, self.k_y, j)
        over = np.maximum(s - self.route_length[rows], 0.0)
        return x + over * self.end_dir[rows, 0], y + over * self.end_dir[rows, 1]

    def _lane_table(self, rows: slice, table: np.ndarray, fill) -> np.ndarray:
        """A per-route-lane array as ``[k, N_max]`` (``fill`` past each route's lanes)."""
        N = self.lanes[rows]
        j = np.arange(int(N.max()) if len(N) else 0)
        idx = self.lane_base[rows][:, None] + j[None, :]
        return np.where(j[None, :] < N[:, None], table[np.minimum(idx, len(table) - 1)], fill)

    def _lane_at(self, rows: slice, s: np.ndarray, off: np.ndarray | None = None) -> np.ndarray:
        """``RoutePath.lane_at(s)[0]`` per row: the route lane that holds ``s``."""
        off = self._lane_table(rows, self.l_off, np.inf) if off is None else off
        return _clip((off <= s[:, None]).sum(axis=1) - 1, 0, self.lanes[rows] - 1)

    # -- driving ----------------------------------------------------------------------------
    def act(self, dt: float) -> None:
        """Every traffic car's action (``TrafficVehicle.act``), once per state: a crashed car
        keeps its last."""
        if self._acted != self.version:
            self._act(dt)

    def drive(self, vehicle, driver: RouteDriver, target_speed: float, stops: tuple, dt: float) -> tuple[float, float]:
        """``(driver.acceleration(vehicle, road.vehicles, ...), RouteDriver.steering(vehicle))``
        for an external vehicle with a route (the autopilot's ego), against the fleet's
        rows; updates ``driver``'s state. Asked before the traffic acted on this state, it
        is answered in the same pass as the traffic's actions."""
        r = self.row_of(vehicle)
        for name in _PARAMS:
            self.params[name][r] = getattr(driver.p, name)
        self.target_speed[r] = target_speed
        self.wait[r] = driver.wait_time
        self.commit[r] = np.nan if driver.commit_s is None else driver.commit_s
        gaps = np.asarray(stops, dtype=float)
        if self._acted != self.version and r == self.m:
            acc, steer = self._act(dt, ego_stops=gaps)
        else:
            rows = slice(r, r + 1)
            p = {name: a[rows] for name, a in self.params.items()}
            state = (self.wait[rows], self.commit[rows], self.leader_gap[rows], self.leader_speed[rows])
            acc = self.accelerations(rows, p, self.target_speed[rows], np.zeros(len(gaps), dtype=np.int64), gaps, dt, state)[0]
            steer = self.steer(rows)[0]
        driver.wait_time = self.wait[r].item()
        driver.commit_s = None if np.isnan(self.commit[r]) else self.commit[r].item()
        driver.leader_gap = None if np.isnan(self.leader_gap[r]) else self.leader_gap[r].item()
        driver.leader_speed = self.leader_speed[r].item()
        return float(acc), float(steer)

    def _act(self, dt: float, ego_stops: np.ndarray | None = None):
        """The traffic's actions on the current state; with ``ego_stops``, also the first
        external row's (``drive``) -> its (acceleration, steering)."""
        m = self.m
        k = m + (ego_stops is not None)
        self._acted = self.version
        if k == 0:
            return None
        rows = slice(0, k)
        p = {name: a[:k] for name, a in self.params.items()}
        live = np.ones(k, dtype=bool)
        live[:m] = ~self.crashed[:m]
        state = (self.wait[:k], self.commit[:k], self.leader_gap[:k], self.leader_speed[:k])
        frozen = [a[~live].copy() for a in state]
        # stopping traffic: dwell at the next stop, or brake for it
        s, speed = self.s[:m], self.speed[:m]
        has = np.isfinite(self.stop_s[:m]) & live[:m]
        gap = self.stop_s[:m] - s
        dwelling = has & (gap < p["distance_wanted"][:m] + 1.5) & (speed < 0.3)
        braking = has & ~dwelling & (gap > -2.0)
        self.dwell[:m] = np.where(dwelling, self.dwell[:m] + dt, self.dwell[:m])
        for r in np.flatnonzero((dwelling & (self.dwell[:m] >= self.stop_dwell[:m])) | (has & ~dwelling & ~braking)):
            v = self.rows[r]
            v.stops.pop(0)
            if dwelling[r]:
                self.dwell[r] = 0.0
            self.stop_s[r], self.stop_dwell[r] = v.stops[0] if v.stops else (np.inf, 0.0)
        stop_row = np.flatnonzero(dwelling | braking)
        stop_gap = np.where(dwelling, 0.05, _pymax(gap, 0.05))[stop_row]
        if ego_stops is not None:
            stop_row = np.concatenate([stop_row, np.full(len(ego_stops), m, dtype=np.int64)])
            stop_gap = np.concatenate([stop_gap, ego_stops])
        acc = self.accelerations(rows, p, self.target_speed[:k], stop_row, stop_gap, dt, state)
        steer = self.steer(rows)
        for a, f in zip(state, frozen):
            a[~live] = f
        traffic_acc = acc[:m] + (GRAVITY * self._grade(slice(0, m)) if not self.road_map.flat else 0.0)
        traffic_steer = _clip(steer[:m], -TrafficVehicle.MAX_STEERING_ANGLE, TrafficVehicle.MAX_STEERING_ANGLE)
        self.acceleration[:m] = np.where(live[:m], traffic_acc, self.acceleration[:m])
        self.steering[:m] = np.where(live[:m], traffic_steer, self.steering[:m])
        return (acc[m], steer[m]) if ego_stops is not None else None

    def _grade(self, rows: slice) -> np.ndarray:
        """``RoadMap.grade`` at each row's pose."""
        h = self.heading[rows]
        dx, dy = np.cos(h) * 1.0, np.sin(h) * 1.0
        x, y = self.position[rows, 0], self.position[rows, 1]
        rm = self.road_map
        return (rm.elevation(x + dx, y + dy) - rm.elevation(x - dx, y - dy)) / (2 * 1.0)

    def accelerations(self, rows: slice, p: dict, target: np.ndarray, stop_row: np.ndarray, stop_gap: np.ndarray, dt: float, state: tuple) -> np.ndarray:
        """``RouteDriver.acceleration`` for ``rows``: driver parameters ``p`` (name ->
        ``[k]``), target speeds ``[k]``, extra stops (row within ``rows``, gap) and the
        drivers' state ``(wait, commit, leader_gap, leader_speed)``, arrays ``[k]`` updated
        in place -> ``[k]``."""
        v = self.speed[rows]
        s = self.s[rows]
        horizon = np.where(v * 4 > 25.0, v * 4, 25.0)
        # the route windows: knots below s, s + horizon (speed profile), s + look (leaders)
        at, at_horizon, at_look = self._count(rows, np.array([s, s + horizon, s + p["look"]]).T, strict=True).T
        v0 = _pymin(target, self._speed_limit(rows, p["lat_acc"], at, at_horizon))
        gap, dv = self._leaders(rows, p["look"], p["corridor"], at, at_look)
        state[2][:] = gap
        state[3][:] = v - dv
        # IDM (traffic.idm): the free-road term, less the interaction with the leader
        ca, s0, tw = p["comfort_acc"], p["distance_wanted"], p["time_wanted"]
        root = 2 * np.sqrt(ca * p["comfort_dec"])
        free = ca * (1 - _pypow(_pymax(v, 0.0) / _pymax(v0, 0.1), p["delta"]))
        acc = np.where(np.isnan(gap), free, free - self._interaction(v, np.where(np.isnan(gap), 1.0, gap), dv, ca, s0, tw, root))
        line_row, line_gap = self._stop_lines(rows, p, dt, state)
        # every stop (extra stops, stop lines): idm(v, v0, gap, v); the least acceleration wins
        k = np.concatenate([stop_row, line_row]).astype(np.int64)
        if len(k):
            vk = v[k]
            a_stop = free[k] - self._interaction(vk, np.concatenate([stop_gap, line_gap]), vk, ca[k], s0[k], tw[k], root[k])
            for i, a in zip(k.tolist(), a_stop.tolist()):
                if a < acc[i]:
                    acc[i] = a
        return _clip(acc, -p["acc_max"], p["acc_max"])

    @staticmethod
    def _interaction(v, gap, dv, comfort_acc, distance_wanted, time_wanted, root) -> np.ndarray:
        """IDM's interaction term ``comfort_acc (d* / gap)^2`` (``traffic.idm``; ``root`` is
        ``2 sqrt(comfort_acc comfort_dec)``)."""
        d_star = distance_wanted + v * time_wanted + v * dv / root
        return comfort_acc * _pypow(_pymax(d_star, 0.0) / _pymax(gap, 0.1), 2)

    def _speed_limit(self, rows: slice, lat_acc: np.ndarray, i0: np.ndarray, i1: np.ndarray, decel: float = 2.0) -> np.ndarray:
        """``RoutePath.speed_profile_limit`` per row, over knots ``i0`` (the first at ``s``
        or beyond) to ``i1`` (the first at ``s + horizon`` or beyond)."""
        s = self.s[rows]
        i1 = np.minimum(i1 + 1, self.knots[rows])
        width = i1 - i0
        W = int(width.max()) if len(width) else 0
        if W <= 0:
            return np.full(len(s), np.inf)
        j = np.arange(W)
        ok = j[None, :] < width[:, None]
        idx = np.where(ok, self.base[rows][:, None] + i0[:, None] + j[None, :], 0)
        v2 = self.k_v2[idx]
        mismatch = np.flatnonzero(self._v2_lat[rows] != lat_acc)
        for i in mismatch:  # another driver on this row (the autopilot on the ego's): its own bounds
            r = rows.start + int(i)
            table = self._routes[self.rows[r].path].speed_bound2(float(lat_acc[i]))
            v2[i] = table[np.where(ok[i], idx[i] - self.base[r], 0)]
        val = np.sqrt(v2 + 2 * decel * np.maximum(self.k_s[idx] - s[:, None], 0.0))
        return np.where(ok, val, np.inf).min(axis=1)

    def _leaders(self, rows: slice, look: np.ndarray, corridor: np.ndarray, i0: np.ndarray, i1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``RouteDriver.leader`` per row, the route window from knot ``i0 - 1`` (``i0``: the
        first at ``s`` or beyond) to ``i1`` (the first at ``s + look`` or beyond) -> (bumper
        gap ``[k]`` (nan: none), closing speed ``[k]``)."""
        me = np.arange(*rows.indices(self.n))
        k = len(me)
        gap, dv = np.full(k, np.nan), np.zeros(k)
        s0 = self.s[rows]
        w0 = np.maximum(i0 - 1, 0)
        w1 = np.minimum(i1 + 1, self.knots[rows])
        width = w1 - w0
        if self.n < 2 or not (width >= 2).any():
            return gap, dv
        # candidates: cars in a grid cell near a lane of my route window (the window's knots
        # are knots of those lanes), within the look-ahead
        base = self.base[rows]
        la = self.k_lane[base + w0]
        lb = self.k_lane[base + np.maximum(w1 - 1, w0)]
        j = np.arange(int((lb - la).max()) + 1)
        lane = la[:, None] + j[None, :]
        lane_id = np.where(lane <= lb[:, None], self.l_id[self.lane_base[rows][:, None] + np.minimum(lane, lb[:, None])], -1)  # [k, J]
        if (corridor + 0.3 <= self.tables.radius).all():
            near = self.tables.near.take(self.tables.cells(self.position), axis=0)  # [n, L + 1]; lane -1: none
            cand = near[:, lane_id].any(axis=2).T  # [k, n]
        else:  # a corridor wider than the table's: every car is a candidate
            cand = np.ones((k, self.n), dtype=bool)
        cand[np.arange(k), me] = False
        cand &= (width >= 2)[:, None]
        a, o = cand.nonzero()
        rel = self.position[o] - self.position[me[a]]
        near = ~(np.hypot(rel[:, 0], rel[:, 1]) > look[a] + 5.0)
        a, o = a[near], o[near]
        if len(a) == 0:
            return gap, dv
        # each pair: my window's knot nearest the other car. Only knots within the widest
        # corridor (its box) can be it: a nearest knot farther away is refused anyway
        W = int(width[a].max())
        j = np.arange(W)
        ok = j[None, :] < width[a][:, None]
        idx = np.where(ok, base[a][:, None] + w0[a][:, None] + j[None, :], 0)
        dx = self.k_x[idx] - self.position[o, 0][:, None]
        dy = self.k_y[idx] - self.position[o, 1][:, None]
        box = (corridor[a] + 0.3)[:, None]
        inside = ok & ~(np.abs(dx) > box) & ~(np.abs(dy) > box)
        d = np.full(dx.shape, np.inf)
        d[inside] = np.hypot(dx[inside], dy[inside])
        at = np.arange(len(a))
        jj = d.argmin(axis=1)
        knot = idx[at, jj]
        so = self.speed[o]
        keep = ~(d[at, jj] > corridor[a] + np.where(so < 0.5, 0.3, 0.0))
        s_o, h_path = self.k_s[knot], self.k_h[knot]
        keep &= ~((np.abs(wrap(self.heading[o] - h_path)) > 2.3) & (so > 1.0))  # oncoming
        keep &= ~(s_o <= s0[a] + 0.5)
        g = s_o - s0[a] - (self.length_car[me[a]] + self.length_car[o]) / 2
        a, o, g, h_path = a[keep], o[keep], g[keep], h_path[keep]
        if len(a) == 0:
            return gap, dv
        # the least gap; between equal gaps the first car in the road's list
        by = np.lexsort((self.order[o], g, a))  # by row, then gap, then road order
        first = np.ones(len(by), dtype=bool)
        first[1:] = a[by[1:]] != a[by[:-1]]
        sel = by[first]
        found, oo = a[sel], o[sel]
        gap[found] = g[sel]
        dv[found] = self.speed[me[found]] - self.speed[oo] * np.cos(wrap(self.heading[oo] - h_path[sel]))
        return gap, dv

    def _stop_lines(self, rows: slice, p: dict, dt: float, state: tuple) -> tuple[np.ndarray, np.ndarray]:
        """``RouteDriver.stop_lines`` per row: updates the yield state and returns the stop
        gaps as (row within ``rows`` [g], gap [g])."""
        wait, commit, leader_gap, leader_speed = state
        me = np.arange(*rows.indices(self.n))
        k = len(me)
        t = self.tables
        s, speed = self.s[rows], self.speed[rows]
        v = _pymax(speed, 0.0)
        commit[:] = np.where(~np.isnan(commit) & (s >= commit), np.nan, commit)
        # the zones along the routes, in the reference's loop order: those on the route
        # lanes from the current one while a lane starts within the look-ahead (offsets
        # grow along a route), ahead and not yet entered
        z0, z1 = self.z_start[rows.start], self.z_start[rows.stop]
        z = self.zones
        e_r = self.z_row[z0:z1] - rows.start
        look = p["look"][e_r]
        s_e = s[e_r]
        L = self.length_car[me[e_r]]
        d_in = z["enter"][z0:z1] - s_e - L / 2
        d_out = z["leave"][z0:z1] - s_e + L / 2
        keep = (z["lane"][z0:z1] >= self._lane_at(rows, s)[e_r]) & ~(z["off"][z0:z1] - s_e > look)
        keep &= ~((d_out < 0) | (d_in > look)) & ~(d_in <= 0.0)
        none = np.zeros(0, dtype=np.int64), np.zeros(0)
        if not keep.any():
            wait[:] = 0.0  # yielding to nobody
            return none
        e_z = z0 + keep.nonzero()[0]
        e_r, d_in, d_out = e_r[keep], d_in[keep], d_out[keep]
        e_lid = z["lane_id"][e_z]
        vv = v[e_r]
        can_stop = d_in > vv * vv / (2 * 6.0) + 0.5
        # do not block the box: no room beyond the zone behind a stopped leader
        box = can_stop & ~np.isnan(leader_gap[e_r]) & (leader_gap[e_r] < d_out + p["distance_wanted"][e_r]) & (leader_speed[e_r] < 1.0)
        gaps_r = [e_r[box]]
        gaps_g = [_pymax(d_in[box] - p["stop_offset"][e_r[box]], 0.05)]
        # every other car whose route runs through the zone's other lane (not through mine)
        q = (~box).nonzero()[0]
        other = z["other"][e_z[q]]
        lo = self.on_lane[other]
        cnt = self.on_lane[other + 1] - lo
        qe = np.arange(len(q)).repeat(cnt)
        o = self.rows_of_lane[(lo - (cnt.cumsum() - cnt)).repeat(cnt) + np.arange(int(cnt.sum()))]
        mine = e_lid[q][qe]
        cross = (self.last[o, mine] < 0) & (o != me[e_r[q]][qe])
        qe, o = qe[cross], o[cross]
        if len(o) == 0:
            wait[:] = 0.0
            return gaps_r[0], gaps_g[0]
        e = q[qe]
        pos = self.last[o, other[qe]]
        o_off = self.l_off[self.lane_base[o] + pos]
        Lo = self.length_car[o]
        o_in = o_off + z["other_in"][e_z[e]] - self.s[o] - Lo / 2
        o_out = o_off + z["other_out"][e_z[e]] - self.s[o] + Lo / 2
        r_e = e_r[e]
        ok = ~((o_out < 0) | (o_in > p["look"][r_e]))
        if not ok.any():
            wait[:] = 0.0
            return gaps_r[0], gaps_g[0]
        e, r_e, o, o_in = e[ok], r_e[ok], o[ok], o_in[ok]
        inside = o_in <= 0.0
        vm = v[r_e]
        t_me = d_in[e] / _pymax(vm, 1.0)
        t_o = o_in / _pymax(self.speed[o], 1.0)
        t_clear = t_me + (d_out[e] - d_in[e]) / _pymax(vm, 2.0) + p["yield_margin"][r_e]
        my_prio = t.priority[e_lid[e]]
        other_prio = t.priority[z["other"][e_z[e]]]
        first = (t_o < t_me) | ((t_o == t_me) & (self.uid[o] < self.uid[me[r_e]]))
        rule = np.where(my_prio > other_prio, False, np.where(my_prio < other_prio, t_o < t_clear, first & (t_o < t_clear)))
        would = ~inside & can_stop[e] & rule
        # a driver that ran out of patience (or committed) yields only to cars inside
        gone = ~np.isnan(commit) | ((wait > p["patience"]) & (speed < 0.5))
        n_e = len(e_r)
        yielded = np.zeros(n_e, dtype=bool)
        yielded[e[inside | (would & ~gone[r_e])]] = True
        gaps_r.append(e_r[yielded])
        gaps_g.append(_pymax(d_in[yielded] - p["stop_offset"][e_r[yielded]], 0.05))
        # it commits past the first zone (loop order) where it would have yielded to a car
        # before the first car inside (the reference's loop over cars stops at that one)
        rank = self.order[o]
        first_inside = np.full(n_e, np.iinfo(np.int64).max)
        np.minimum.at(first_inside, e[inside], rank[inside])
        waived = would & gone[r_e] & (rank < first_inside[e])
        if waived.any():
            zone = np.full(k, n_e)
            np.minimum.at(zone, r_e[waived], e[waived])
            for r in np.flatnonzero((zone < n_e) & np.isnan(commit)):
                commit[r] = float(z["leave"][e_z[zone[r]]])  # off + s_out
        yielding = np.zeros(k, dtype=bool)
        yielding[e_r[yielded]] = True
        wait[:] = np.where(yielding & (speed < 0.5), wait + dt, np.where(yielding, wait, 0.0))
        return np.concatenate(gaps_r), np.concatenate(gaps_g)

    def steer(self, rows: slice) -> np.ndarray:
        """``RouteDriver.steering`` per row (pure pursuit on the route)."""
        speed = self.speed[rows]
        x = 0.9 * speed + 2.0
        tx, ty = self._position_at(rows, self.s[rows] + np.where(x > 4.0, x, 4.0))
        rx, ry = tx - self.position[rows, 0], ty - self.position[rows, 1]
        alpha = wrap(np.arctan2(ry, rx) - self.heading[rows])
        h = np.hypot(rx, ry)
        kappa = 2 * np.sin(alpha) / np.where(1.0 > h, 1.0, h)
        sin_beta = _clip(kappa * self.length_car[rows] / 2, -0.99, 0.99)
        return _clip(np.arctan(2 * np.tan(np.arcsin(sin_beta))), -np.pi / 3, np.pi / 3)

    # -- kinematics -------------------------------------------------------------------------
    def move(self, dt: float) -> list:
        """Every traffic car's ``TrafficVehicle.step``: highway-env's bicycle model, then its
        progress along its route. Returns the cars that reached their route's end."""
        m = self.m
        if m == 0:
            return []
        acc = self.acceleration[:m]
        if not self.road_map.flat:
            acc = acc - GRAVITY * self._grade(slice(0, m))
        speed, crashed = self.speed[:m], self.crashed[:m]
        steer = np.where(crashed, 0.0, self.steering[:m])  # highway-env: a crashed car brakes to a stop
        acc = np.where(crashed, -1.0 * speed, acc)
        acc = np.where(speed > _MAX_SPEED, np.minimum(acc, 1.0 * (_MAX_SPEED - speed)), acc)
        self.acceleration[:m], self.steering[:m] = acc, steer
        beta = np.arctan(1 / 2 * np.tan(steer))
        h = self.heading[:m]
        self.position[:m, 0] += speed * np.cos(h + beta) * dt
        self.position[:m, 1] += speed * np.sin(h + beta) * dt
        for r in sorted(self._impacts):
            v = self.rows[r]
            self.position[r] += v.impact
            self.crashed[r] = True
            v.impact = None
        self._impacts = set()
        self.heading[:m] = h + speed * np.sin(beta) / (self.length_car[:m] / 2) * dt
        self.speed[:m] = speed + acc * dt
        self._project(slice(0, m))
        self.speed[:m] = np.where(0.0 > self.speed[:m], 0.0, self.speed[:m])
        self.version += 1
        out = [self.rows[r] for r in np.flatnonzero(self.s[:m] >= self.route_length[:m] - 2.0)]
        for v in out:
            v.finished = True
        return out

    def _project(self, rows: slice, back: float = 8.0, ahead: float = 25.0) -> None:
        """``RoutePath.project`` of each row's position from its last ``s``; its lane."""
        s = self.s[rows]
        nseg = self.knots[rows] - 1
        lo, hi = self._count(rows, np.array([s - back, s + ahead]).T, strict=True).T
        i0 = np.maximum(lo - 1, 0)
        i1 = np.minimum(hi + 1, nseg)
        odd = np.flatnonzero(i1 <= i0)  # the reference then scans the whole route
        i1 = np.maximum(i1, i0 + 1)
        width = i1 - i0
        j = np.arange(int(width.max()))
        ok = j[None, :] < width[:, None]
        seg = np.where(ok, i0[:, None] + j[None, :], i0[:, None])
        idx = self.base[rows][:, None] + seg
        apx = self.position[rows, 0][:, None] - self.k_x[idx]
        apy = self.position[rows, 1][:, None] - self.k_y[idx]
        dx, dy, L = self.k_dx[idx], self.k_dy[idx], self.k_len[idx]
        tt = apx * dx + apy * dy
        tc = _clip(tt, 0.0, L)
        d2 = np.where(ok, (apx - tc * dx) ** 2 + (apy - tc * dy) ** 2, np.inf)
        at = np.arange(len(s))
        jj = d2.argmin(axis=1)
        sj, tj, tcj = seg[at, jj], tt[at, jj], tc[at, jj]
        beyond = ((sj == 0) & (tj < 0)) | ((sj == nseg - 1) & (tj > L[at, jj]))
        new = self.k_s[self.base[rows] + sj] + np.where(beyond, tj, tcj)
        for i in odd:
            r = rows.start + int(i)
            new[i] = self.rows[r].path.project(self.position[r], s[i])[0]
        self.s[rows] = new
        self.lane_pos[rows] = self._lane_at(rows, new)

    def collide(self, dt: float) -> None:
        """highway-env's ``Road.step`` collision pass over the pairs with an external vehicle
        (traffic cars check none): ``handle_collisions`` for the pairs, in the road's order,
        that pass a looser form of its distance pre-check (the others would do nothing)."""
        pairs = set()
        for x in range(self.m, self.n):
            d = self.position - self.position[x]
            dist = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
            lim = (self.diagonal[x] + self.diagonal) / 2 + np.maximum(abs(self.speed[x]), np.abs(self.speed)) * dt + 1e-6
            for o in np.flatnonzero(dist <= lim):
                if o != x:
                    pairs.add(tuple(sorted((int(self.order[x]), int(self.order[o])))))
        for i, j in sorted(pairs):
            a, b = self.vehicles[i], self.vehicles[j]
            a.handle_collisions(b, dt)
            for v in (a, b):
                if isinstance(v, TrafficVehicle) and v.fleet is self and v.impact is not None:
                    self._impacts.add(v.row)
