"""Road builders: maps as data, built on highway-env's road network and lanes.

A map is described by a ``GraphSpec`` (junction nodes, two-way roads between
them with optional shape points, optional roundabouts, an elevation field) and
turned into a ``RoadMap`` by ``build_map``: every road becomes one
``PolylineLane`` per direction and lane, every junction gets connector lanes for
each allowed movement, and the lane graph, conflict zones (where paths cross or
merge), markings and drivable polygons are derived from the geometry, once per
map. The builders below (`town_spec`, `abnormal_spec`, ...) only produce specs.

Frame: metres, y up, right-hand traffic (see ``geometry``).
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from highway_env.road.lane import LineType

from .geometry import arc, bezier, cut, offset, point_segment_distance, resample, wrap
from .lanes import LaneIndex, PolylineLane, RipRoadNetwork

LANE_WIDTH = 3.5


# ------------------------------------------------------------------------------------
# Specs
# ------------------------------------------------------------------------------------
@dataclass
class EdgeSpec:
    """A two-way road from node ``a`` to node ``b`` through optional shape points."""

    a: str
    b: str
    shape: list[tuple[float, float]] = field(default_factory=list)
    lanes: int = 1  # lanes per direction
    speed_limit: float = 9.0


@dataclass
class RoundaboutSpec:
    """A roundabout: ring centre, ring radius (centre of the inner lane), ring lanes,
    and arms given as (angle in degrees, arm length in metres, node name)."""

    center: tuple[float, float]
    radius: float
    ring_lanes: int
    arms: list[tuple[float, float, str]]
    speed_limit: float = 7.0


@dataclass
class GraphSpec:
    nodes: dict[str, tuple[float, float]]
    edges: list[EdgeSpec]
    roundabouts: list[RoundaboutSpec] = field(default_factory=list)
    elevation: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
    junction_radius: float = 9.0
    name: str = "map"


# ------------------------------------------------------------------------------------
# The built map
# ------------------------------------------------------------------------------------
@dataclass
class Conflict:
    """Two lanes whose paths come within ``CONFLICT_DIST`` of each other.

    ``s_in``/``s_out`` bound the stretch of ``lane`` that is in conflict with the
    stretch ``other_in``/``other_out`` of ``other``; ``merge`` when both lanes end
    at the same point.
    """

    lane: LaneIndex
    s_in: float
    s_out: float
    other: LaneIndex
    other_in: float
    other_out: float
    merge: bool


class RoadMap:
    """A built map: highway-env network + lane graph + conflicts + drawing data."""

    CONFLICT_DIST = 2.6

    def __init__(self, name: str, elevation_fn=None):
        self.name = name
        self.network = RipRoadNetwork()
        self.elevation_fn = elevation_fn
        self.lanes: dict[LaneIndex, PolylineLane] = {}
        self.successors: dict[LaneIndex, list[LaneIndex]] = {}
        self.predecessors: dict[LaneIndex, list[LaneIndex]] = {}
        self.conflicts: dict[LaneIndex, list[Conflict]] = {}
        self.marking_solid: list[np.ndarray] = []  # polylines [P, 2]
        self.marking_dashed: list[np.ndarray] = []
        self.junction_polygons: list[np.ndarray] = []  # polygons [P, 2]
        self.islands: list[np.ndarray] = []  # never drivable, even inside a junction polygon
        self.spawn_lanes: list[LaneIndex] = []  # road lanes (not connectors)
        self._packs: dict[int, _LanePack] = {}  # grid cell's lane list -> its lanes' segments stacked
        self._last_offsets = None
        self._corners = None  # every junction polygon's corners [K, 2], each polygon's first at _corner_start
        self._polygon_edges: dict[int, tuple] = {}

    # geometry queries ---------------------------------------------------------------
    def elevation(self, x, y):
        """Elevation z(x, y) in metres (0 on flat maps)."""
        x = np.asarray(x, dtype=float)
        if self.elevation_fn is None:
            return np.zeros_like(x)
        return self.elevation_fn(x, np.asarray(y, dtype=float))

    def grade(self, position: np.ndarray, heading: float, h: float = 1.0) -> float:
        """Road slope dz/ds along ``heading`` at ``position`` (rise over run)."""
        if self.elevation_fn is None:
            return 0.0
        d = np.array([np.cos(heading), np.sin(heading)]) * h
        p1, p0 = position + d, position - d
        return float((self.elevation(p1[0], p1[1]) - self.elevation(p0[0], p0[1])) / (2 * h))

    @property
    def flat(self) -> bool:
        return self.elevation_fn is None

    def bounds(self, margin: float = 20.0) -> np.ndarray:
        """[xmin, ymin, xmax, ymax] of all lanes plus a margin."""
        bb = np.array([lane.bbox for lane in self.lanes.values()])
        return np.array([bb[:, 0].min() - margin, bb[:, 1].min() - margin, bb[:, 2].max() + margin, bb[:, 3].max() + margin])

    def lane_offsets(self, position: np.ndarray):
        """Yield (index, lane, s, lateral) for the lanes near a position (the lanes of its
        grid cell, ``PolylineLane.local_coordinates`` of all of them at once)."""
        indices, s, lat = self._offsets(position)
        for index, si, li in zip(indices, s, lat):
            yield index, self.lanes[index], si, li

    def _offsets(self, position: np.ndarray) -> tuple[list, list, list]:
        """(indices, s, lateral) of the lanes near ``position``; the last position's are kept."""
        p = np.asarray(position, dtype=float)
        key = (float(p[0]), float(p[1]))
        if self._last_offsets is not None and self._last_offsets[0] == key:
            return self._last_offsets[1]
        indices = self.network.lanes_near(p)
        out = (indices, [], [])
        if indices:
            pack = self._cell_pack(indices)
            s, lat = pack.local_coordinates(p)
            out = (indices, s.tolist(), lat.tolist())
        self._last_offsets = (key, out)
        return out

    def _cell_pack(self, indices: list) -> "_LanePack":
        pack = self._packs.get(id(indices))
        if pack is None or pack.indices is not indices:
            pack = self._packs[id(indices)] = _LanePack(indices, [self.lanes[i] for i in indices])
        return pack

    def on_road(self, position: np.ndarray, margin: float = 0.5) -> bool:
        """True if ``position`` lies on any lane (within ``margin`` beyond its edge) or
        inside a junction area. More robust than highway-env's ``on_road`` at joins."""
        for _, lane, s, lat in self.lane_offsets(position):
            if -0.5 <= s <= lane.length + 0.5 and abs(lat) <= lane.width / 2 + margin:
                return True
        return self.in_junction(position)

    def in_junction(self, position: np.ndarray) -> bool:
        """Inside a junction area (a box, a roundabout ring), not on an island."""
        if not any(_point_in_polygon(position, self._edges(poly)) for poly in self.junction_polygons_near(position)):
            return False
        return not any(_point_in_polygon(position, self._edges(isl)) for isl in self.islands)

    def _edges(self, poly: np.ndarray) -> tuple:
        """A polygon's edges (vertex i, vertex i - 1) as (xi, yi, xj, yj) [P] each (kept)."""
        e = self._polygon_edges.get(id(poly))
        if e is None or e[0] is not poly:
            xi, yi = poly[:, 0].copy(), poly[:, 1].copy()
            e = self._polygon_edges[id(poly)] = (poly, (xi, yi, np.roll(xi, 1), np.roll(yi, 1)))
        return e[1]

    def junction_polygons_near(self, position):
        """The junction polygons with a corner within 40 m of ``position``."""
        if not self.junction_polygons:
            return []
        if self._corners is None:
            self._corners = np.vstack(self.junction_polygons)
            self._corner_start = np.cumsum([0] + [len(p) for p in self.junction_polygons[:-1]])
        d = self._corners - np.asarray(position)
        near = np.minimum.reduceat(np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]), self._corner_start) < 40.0
        return [p for p, ok in zip(self.junction_polygons, near) if ok]

    # routing --------------------------------------------------------------------------
    def shortest_route(self, start: LaneIndex, goal: LaneIndex) -> list[LaneIndex]:
        """Dijkstra over the lane graph by lane length; [] if unreachable."""
        dist = {start: 0.0}
        prev: dict[LaneIndex, LaneIndex] = {}
        heap = [(0.0, 0, start)]
        counter = 1
        while heap:
            d, _, u = heapq.heappop(heap)
            if u == goal:
                break
            if d > dist.get(u, np.inf):
                continue
            for v in self.successors.get(u, []):
                nd = d + self.lanes[u].length
                if nd < dist.get(v, np.inf):
                    dist[v] = nd
                    prev[v] = u
                    heapq.heappush(heap, (nd, counter, v))
                    counter += 1
        if goal not in dist:
            return []
        route = [goal]
        while route[-1] != start:
            route.append(prev[route[-1]])
        return route[::-1]

    # building -------------------------------------------------------------------------
    def add_lane(self, index: LaneIndex, lane: PolylineLane) -> None:
        _from, _to, _id = index
        existing = self.network.graph.get(_from, {}).get(_to, [])
        assert len(existing) == _id, f"lane ids must be added in order: {index}"
        self.network.add_lane(_from, _to, lane)
        self.lanes[index] = lane

    def finalize(self) -> None:
        self.network.build_index()
        # lane graph by endpoint matching: B follows A if A ends where B starts
        starts: dict[tuple[int, int], list[LaneIndex]] = {}
        for idx, lane in self.lanes.items():
            starts.setdefault(_key(lane.start), []).append(idx)
        for idx in self.lanes:
            self.successors[idx] = []
            self.predecessors.setdefault(idx, [])
        for idx, lane in self.lanes.items():
            for nxt in _near_keys(starts, lane.end):
                if nxt != idx and abs(wrap(self.lanes[nxt].start_heading - lane.end_heading)) < 0.6:
                    self.successors[idx].append(nxt)
                    self.predecessors.setdefault(nxt, []).append(idx)
        self._find_conflicts()

    def _find_conflicts(self) -> None:
        items = list(self.lanes.items())
        self.conflicts = {idx: [] for idx, _ in items}
        dmax = self.CONFLICT_DIST
        for i, (ia, a) in enumerate(items):
            for ib, b in items[i + 1 :]:
                if not _bbox_overlap(a.bbox, b.bbox, dmax):
                    continue
                if ib in self.successors[ia] or ia in self.successors[ib]:
                    continue
                if np.linalg.norm(a.start - b.start) < 0.5:  # diverging siblings
                    continue
                if abs(wrap(a.start_heading - b.start_heading)) > 2.6 and abs(wrap(a.end_heading - b.end_heading)) > 2.6 and a.kind == b.kind == "road":
                    continue  # opposite directions of one road
                pa = resample(a.points, 0.5)
                pb = resample(b.points, 0.5)
                da = point_segment_distance(pa, b.points[:-1], b.points[1:]).min(axis=1)
                close_a = np.nonzero(da < dmax)[0]
                if len(close_a) == 0:
                    continue
                db = point_segment_distance(pb, a.points[:-1], a.points[1:]).min(axis=1)
                close_b = np.nonzero(db < dmax)[0]
                if len(close_b) == 0:
                    continue
                merge = np.linalg.norm(a.end - b.end) < 0.5
                if merge and (a.kind == "road" and b.kind == "road"):
                    continue
                sa = (close_a[0] * a.length / (len(pa) - 1), close_a[-1] * a.length / (len(pa) - 1))
                sb = (close_b[0] * b.length / (len(pb) - 1), close_b[-1] * b.length / (len(pb) - 1))
                # parallel neighbours that only touch at a shared start or end are not conflicts
                if not merge and sa[1] - sa[0] > 25 and sb[1] - sb[0] > 25:
                    continue
                self.conflicts[ia].append(Conflict(ia, sa[0], sa[1], ib, sb[0], sb[1], merge))
                self.conflicts[ib].append(Conflict(ib, sb[0], sb[1], ia, sa[0], sa[1], merge))


def _key(p, q: float = 0.25) -> tuple[int, int]:
    return (int(round(p[0] / q)), int(round(p[1] / q)))


def _near_keys(table, p, q: float = 0.25):
    kx, ky = _key(p, q)
    out = []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            out.extend(table.get((kx + dx, ky + dy), []))
    return list(dict.fromkeys(out))


def _bbox_overlap(a, b, margin):
    return not (a[2] + margin < b[0] or b[2] + margin < a[0] or a[3] + margin < b[1] or b[3] + margin < a[1])


def _point_in_polygon(p, edges: tuple) -> bool:
    """Even-odd rule: the polygon's edges (vertex i, vertex i - 1), ``edges`` = (xi, yi,
    xj, yj) [P] each (``RoadMap._edges``), crossed by a ray from ``p`` towards +x."""
    x, y = p
    xi, yi, xj, yj = edges
    straddle = (yi > y) != (yj > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        crosses = straddle & (x < (xj - xi) * (y - yi) / (yj - yi + 1e-12) + xi)
    return bool(np.count_nonzero(crosses) % 2)


class _LanePack:
    """The segments of several lanes stacked, to project a point on all of them at once
    (``PolylineLane.local_coordinates`` per lane, the same arithmetic)."""

    def __init__(self, indices: list, lanes: list):
        self.indices = indices
        n = np.array([len(ln.seg_len) for ln in lanes])
        self.start = np.cumsum(n) - n  # [N] each lane's first segment
        self.local = np.arange(n.sum()) - np.repeat(self.start, n)  # [S] segment index within its lane
        self.last = np.repeat(n - 1, n)
        self.n = n
        self.a = np.vstack([ln.points[:-1] for ln in lanes])  # [S, 2]
        self.d = np.vstack([ln.seg_dir for ln in lanes])
        self.seg_len = np.concatenate([ln.seg_len for ln in lanes])
        self.s0 = np.concatenate([ln.s0[:-1] for ln in lanes])
        self.order = np.arange(n.sum())

    def local_coordinates(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s [N], lateral [N]) of point ``p`` on every lane."""
        apx, apy = p[0] - self.a[:, 0], p[1] - self.a[:, 1]
        dx, dy = self.d[:, 0], self.d[:, 1]
        t = apx * dx + apy * dy
        tc = np.minimum(np.maximum(t, 0.0), self.seg_len)  # np.clip without its wrapper
        d2 = (p[0] - (self.a[:, 0] + tc * dx)) ** 2 + (p[1] - (self.a[:, 1] + tc * dy)) ** 2
        best = np.minimum.reduceat(d2, self.start)
        i = np.minimum.reduceat(np.where(d2 == np.repeat(best, self.n), self.order, len(self.order)), self.start)  # first nearest
        li, ti = self.local[i], t[i]
        beyond = ((li == 0) & (ti < 0)) | ((li == self.last[i]) & (ti > self.seg_len[i]))
        s = self.s0[i] + np.where(beyond, ti, tc[i])
        return s, dx[i] * apy[i] - dy[i] * apx[i]


# ------------------------------------------------------------------------------------
# build_map: spec -> RoadMap
# ------------------------------------------------------------------------------------
def build_map(spec: GraphSpec) -> RoadMap:
    rm = RoadMap(spec.name, spec.elevation)
    w = LANE_WIDTH
    # departure directions of every edge at every node
    incident: dict[str, list[tuple[int, float]]] = {n: [] for n in spec.nodes}
    polylines = []
    for ei, e in enumerate(spec.edges):
        pts = np.array([spec.nodes[e.a], *e.shape, spec.nodes[e.b]], dtype=float)
        pts = resample(pts, 1.0)
        polylines.append(pts)
        da = pts[min(3, len(pts) - 1)] - pts[0]
        db = pts[max(-4, -len(pts))] - pts[-1]
        incident[e.a].append((ei, float(np.arctan2(da[1], da[0]))))
        incident[e.b].append((ei, float(np.arctan2(db[1], db[0]))))
    # trim radius per node: big enough that neighbouring roads do not overlap
    radius: dict[str, float] = {}
    ring_nodes = {arm[2] for r in spec.roundabouts for arm in r.arms}
    for n, inc in incident.items():
        if len(inc) <= 1:
            radius[n] = 0.0
            continue
        half = max(spec.edges[ei].lanes for ei, _ in inc) * w + 1.0
        angs = sorted(a for _, a in inc)
        gaps = np.diff(angs + [angs[0] + 2 * np.pi])
        min_gap = max(float(np.min(gaps)), 0.2)
        r = spec.junction_radius if len(inc) > 2 or min_gap < 2.8 else 3.0
        if min_gap < np.pi / 2:
            r = max(r, half / np.sin(min_gap / 2) + 1.0)
        radius[n] = r

    ends: dict[str, list[dict]] = {n: [] for n in spec.nodes}  # lane ends at each node
    for ei, (e, pts) in enumerate(zip(spec.edges, polylines)):
        centre = cut(pts, radius[e.a], radius[e.b])
        centre = resample(centre, 1.0)
        for direction, (src, dst) in enumerate(((e.a, e.b), (e.b, e.a))):
            c = centre if direction == 0 else centre[::-1]
            for k in range(e.lanes):
                pts_k = offset(c, (k + 0.5) * w)
                left = LineType.CONTINUOUS if k == 0 else LineType.STRIPED
                right = LineType.CONTINUOUS if k == e.lanes - 1 else LineType.STRIPED
                index = (f"{src}>{dst}#{ei}:s", f"{src}>{dst}#{ei}:e", k)
                lane = PolylineLane(pts_k, w, (left, right), e.speed_limit, kind="road")
                rm.add_lane(index, lane)
                rm.spawn_lanes.append(index)
                ends[dst].append({"index": index, "lane": lane, "in": True, "edge": ei, "k": k})
                ends[src].append({"index": index, "lane": lane, "in": False, "edge": ei, "k": k})
        # markings: centre line solid, dividers dashed, edges solid
        rm.marking_solid.append(centre)
        rm.marking_solid.append(offset(centre, e.lanes * w))
        rm.marking_solid.append(offset(centre, -e.lanes * w))
        for k in range(1, e.lanes):
            rm.marking_dashed.append(offset(centre, k * w))
            rm.marking_dashed.append(offset(centre, -k * w))

    # junction connectors
    for n, lst in ends.items():
        if n in ring_nodes or radius.get(n, 0.0) == 0.0:
            continue
        ins = [d for d in lst if d["in"]]
        outs = [d for d in lst if not d["in"]]
        degree = len(incident[n])
        counter: dict[tuple[str, str], int] = {}
        for di in ins:
            for do in outs:
                if do["edge"] == di["edge"]:
                    continue  # no U-turns
                if di["k"] != do["k"]:
                    continue
                li, lo = di["lane"], do["lane"]
                pts = bezier(li.end, li.end_heading, lo.start, lo.start_heading, n=max(8, int(np.linalg.norm(lo.start - li.end) / 0.8)))
                key = (di["index"][1], do["index"][0])
                cid = counter.get(key, 0)
                counter[key] = cid + 1
                kind = "connector" if degree > 2 else "bend"
                lane = PolylineLane(pts, w, (LineType.NONE, LineType.NONE), min(li.speed_limit, lo.speed_limit), kind=kind)
                rm.add_lane((key[0], key[1], cid), lane)
        if degree > 2 or radius[n] > 0:
            corners = []
            for d in lst:
                lane = d["lane"]
                p, h = (lane.end, lane.end_heading) if d["in"] else (lane.start, lane.start_heading)
                nrm = np.array([np.sin(h), -np.cos(h)])
                corners.append(p + nrm * w / 2)
                corners.append(p - nrm * w / 2)
            corners = np.array(corners)
            c = np.asarray(spec.nodes[n], float)
            ang = np.arctan2(corners[:, 1] - c[1], corners[:, 0] - c[0])
            rm.junction_polygons.append(corners[np.argsort(ang)])

    for rb in spec.roundabouts:
        _build_roundabout(rm, spec, rb, ends)
    rm.finalize()
    return rm


def _build_roundabout(rm: RoadMap, spec: GraphSpec, rb: RoundaboutSpec, ends) -> None:
    """Ring lanes (counter-clockwise, right-hand traffic), entries, exits."""
    w = LANE_WIDTH
    c = np.asarray(rb.center, float)
    r_out = rb.radius + (rb.ring_lanes - 1) * w  # centre of the outer lane
    arms = sorted(rb.arms, key=lambda a: a[0])
    delta = np.arcsin(min(0.9, (w * 1.6) / r_out))
    marks = []  # (angle, kind, arm)
    for i, (deg, _, name) in enumerate(arms):
        phi = np.deg2rad(deg)
        marks.append((phi - delta, "d", i))
        marks.append((phi + delta, "m", i))
    marks.sort(key=lambda m: m[0])
    names = [f"ring@{rb.center[0]:.0f},{rb.center[1]:.0f}:{k}{i}" for _, k, i in marks]
    for j in range(len(marks)):
        a0 = marks[j][0]
        a1 = marks[(j + 1) % len(marks)][0]
        if a1 <= a0:
            a1 += 2 * np.pi
        for k in range(rb.ring_lanes):
            rr = rb.radius + k * w
            pts = arc(c, rr, a0, a1, 1.0)
            lt = (LineType.CONTINUOUS if k == 0 else LineType.STRIPED, LineType.CONTINUOUS if k == rb.ring_lanes - 1 else LineType.STRIPED)
            rm.add_lane((names[j], names[(j + 1) % len(marks)], k), PolylineLane(pts, w, lt, rb.speed_limit, priority=1, kind="ring"))
    # markings: inner island edge, outer edge, dividers
    full = arc(c, rb.radius - w / 2, 0, 2 * np.pi, 1.0)
    rm.marking_solid.append(full)
    rm.marking_solid.append(arc(c, r_out + w / 2, 0, 2 * np.pi, 1.0))
    for k in range(1, rb.ring_lanes):
        rm.marking_dashed.append(arc(c, rb.radius + (k - 0.5) * w, 0, 2 * np.pi, 1.0))
    ring_poly = arc(c, r_out + w / 2 + 0.3, 0, 2 * np.pi, 2.0)
    rm.junction_polygons.append(ring_poly)
    rm.islands.append(arc(c, rb.radius - w / 2, 0, 2 * np.pi, 1.0))  # the central island
    # entries and exits: connect arm lanes ending at the ring node
    for j, (ang, kind, i) in enumerate(marks):
        name = arms[i][2]
        for d in ends[name]:
            lane = d["lane"]
            if kind == "m" and d["in"]:
                for k in range(rb.ring_lanes):
                    target = c + (rb.radius + k * w) * np.array([np.cos(ang), np.sin(ang)])
                    pts = bezier(lane.end, lane.end_heading, target, ang + np.pi / 2, n=16, k=0.5)
                    rm.add_lane((d["index"][1], names[j], _next_id(rm, d["index"][1], names[j])), PolylineLane(pts, w, (0, 0), rb.speed_limit, priority=0, kind="entry"))
            if kind == "d" and not d["in"]:
                for k in range(rb.ring_lanes):
                    src = c + (rb.radius + k * w) * np.array([np.cos(ang), np.sin(ang)])
                    pts = bezier(src, ang + np.pi / 2, lane.start, lane.start_heading, n=16, k=0.5)
                    rm.add_lane((names[j], d["index"][0], _next_id(rm, names[j], d["index"][0])), PolylineLane(pts, w, (0, 0), rb.speed_limit, priority=0, kind="exit"))


def _next_id(rm: RoadMap, a: str, b: str) -> int:
    return len(rm.network.graph.get(a, {}).get(b, []))


# ------------------------------------------------------------------------------------
# Map builders (specs)
# ------------------------------------------------------------------------------------
def town_spec(nx: int = 4, ny: int = 4, spacing: float = 70.0, removed=((1, 1, "h"),), name="town") -> GraphSpec:
    """A flat grid town of two-lane roads (one lane each way) with right-angle
    four-way and T junctions: the training distribution (CARLA Town01's analogue).
    ``removed`` lists (i, j, 'h'|'v') grid edges left out to make T junctions."""
    nodes = {f"J{i}{j}": (i * spacing, j * spacing) for i in range(nx) for j in range(ny)}
    rem = set(removed)
    edges = []
    for i in range(nx):
        for j in range(ny):
            if i + 1 < nx and (i, j, "h") not in rem:
                edges.append(EdgeSpec(f"J{i}{j}", f"J{i + 1}{j}"))
            if j + 1 < ny and (i, j, "v") not in rem:
                edges.append(EdgeSpec(f"J{i}{j}", f"J{i}{j + 1}"))
    return GraphSpec(nodes, edges, name=name)


def _polar(origin, deg, dist):
    a = np.deg2rad(deg)
    return (origin[0] + dist * np.cos(a), origin[1] + dist * np.sin(a))


def abnormal_spec(variant: int) -> GraphSpec:
    """Junctions and bends at angles Town never has (AbnormalTurns0..6)."""
    O = (0.0, 0.0)
    if variant in (0, 1, 4, 5):
        # skewed junctions: an approach from the south and arms at unusual angles
        # arm angles (deg); the approach from the south drives north (heading 90)
        arms = {0: [90, 320, 160], 1: [90, 210, 20], 4: [45, 135, 315], 5: [100, 200, 20]}[variant]
        nodes = {"X": O, "S": _polar(O, 270, 90)}
        edges = [EdgeSpec("S", "X")]
        for k, deg in enumerate(arms):
            nodes[f"A{k}"] = _polar(O, deg, 90)
            edges.append(EdgeSpec("X", f"A{k}"))
        return GraphSpec(nodes, edges, name=f"abnormal{variant}")
    if variant == 2:
        # hairpin: up, a tight 180-degree bend, back down beside the approach
        shape = [(0, 60)] + [tuple(p) for p in arc((14, 60), 14, np.pi, 0, 2.0)[1:-1]] + [(28, 60)]
        nodes = {"S": (0, -40), "E": (28, -40)}
        return GraphSpec(nodes, [EdgeSpec("S", "E", shape=shape)], name="abnormal2")
    if variant == 3:
        # S-bend: two opposite 90-degree curves of small radius
        shape = [(0, 20)] + [tuple(p) for p in arc((-15, 20), 15, 0, np.pi / 2, 2.0)[1:-1]] + [(-15, 35), (-25, 35)]
        shape += [tuple(p) for p in arc((-25, 50), 15, -np.pi / 2, -np.pi, 2.0)[1:-1]] + [(-40, 50), (-40, 120)]
        nodes = {"S": (0, -50), "E": (-40, 160)}
        return GraphSpec(nodes, [EdgeSpec("S", "E", shape=shape)], name="abnormal3")
    if variant == 6:
        # a 120-degree bend followed by a skewed junction
        p1 = (0.0, 50.0)
        nodes = {"S": (0.0, -40.0), "B": p1}
        nodes["X"] = _polar(p1, 210, 60)  # sharp turn back to the lower left
        nodes["A0"] = _polar(nodes["X"], 250, 70)
        nodes["A1"] = _polar(nodes["X"], 165, 70)
        edges = [EdgeSpec("S", "B"), EdgeSpec("B", "X"), EdgeSpec("X", "A0"), EdgeSpec("X", "A1")]
        return GraphSpec(nodes, edges, name="abnormal6")
    raise ValueError(f"no AbnormalTurns variant {variant}")


def hills_spec(variant: int) -> GraphSpec:
    """Roads over a Gaussian hill (Hills0..3): grades of 16-23 % act on the dynamics
    (uphill the ego keeps under 1 m/s2 of its 3 m/s2 for accelerating, downhill its
    braking loses up to 2.2 m/s2) and the crests (curvature amp / sigma^2) hide cars
    beyond about 30-35 m from the ego's eye height (``ObsConfig.eye_height``)."""
    amp, sigma, layout = [(8.0, 30.0, "line"), (12.0, 32.0, "line"), (10.0, 28.0, "junction"), (14.0, 40.0, "curve")][variant]
    if layout == "line":
        nodes = {"S": (0.0, -150.0), "E": (0.0, 150.0)}
        edges = [EdgeSpec("S", "E")]
        centre = (0.0, 0.0)
    elif layout == "junction":
        nodes = {"S": (0.0, -140.0), "X": (0.0, 0.0), "N": (0.0, 140.0), "W": (-140.0, 0.0), "E": (140.0, 0.0)}
        edges = [EdgeSpec("S", "X"), EdgeSpec("X", "N"), EdgeSpec("W", "X"), EdgeSpec("X", "E")]
        centre = (0.0, 0.0)
    else:
        shape = [tuple(p) for p in arc((-80.0, -60.0), 80.0, 0.0, np.pi / 2, 3.0)]
        nodes = {"S": (0.0, -160.0), "E": (-160.0, 20.0)}
        edges = [EdgeSpec("S", "E", shape=[(0.0, -60.0)] + shape[1:-1] + [(-80.0, 20.0)])]
        centre = (-20.0, -10.0)

    def elevation(x, y, amp=amp, sigma=sigma, c=centre):
        return amp * np.exp(-((x - c[0]) ** 2 + (y - c[1]) ** 2) / (2 * sigma**2))

    return GraphSpec(nodes, edges, elevation=elevation, name=f"hills{variant}")


def roundabout_spec(variant: int) -> GraphSpec:
    """One- and two-lane roundabouts, 3 to 5 arms, several radii (Roundabouts0..4)."""
    radius, lanes, arm_degs = [
        (14.0, 1, [270, 30, 150]),
        (18.0, 1, [270, 0, 90, 180]),
        (22.0, 2, [270, 0, 90, 180]),
        (16.0, 1, [270, 342, 54, 126, 198]),
        (26.0, 2, [270, 350, 70, 150, 200]),
    ][variant]
    c = (0.0, 0.0)
    r_out = radius + (lanes - 1) * LANE_WIDTH
    arm_len = 90.0
    nodes = {}
    edges = []
    arms = []
    for k, deg in enumerate(arm_degs):
        inner = _polar(c, deg, r_out + 8.0)
        outer = _polar(c, deg, r_out + 8.0 + arm_len)
        nodes[f"R{k}"] = inner
        nodes[f"A{k}"] = outer
        edges.append(EdgeSpec(f"R{k}", f"A{k}", speed_limit=9.0))
        arms.append((float(deg), arm_len, f"R{k}"))
    return GraphSpec(nodes, edges, roundabouts=[RoundaboutSpec(c, radius, lanes, arms)], name=f"roundabout{variant}")
