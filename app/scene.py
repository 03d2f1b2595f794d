"""All viser drawing for one dashboard session (one ``viser.ViserServer``).

Coordinates. The world's (x, y) plane is the highway-env road plane. highway-env
draws it with y pointing down on the screen, but our geometry is y-LEFT of x:
``geometry.right_normal((1, 0)) == (0, -1)``, lanes are offset to the right of
their direction, turns with increasing heading are "left" (``signed_turn``),
the ego frame is (x forward, y left). The faithful 3D picture is therefore
``to_scene(x, y) = (x, y, z)`` with z up (right-handed, seen from above):
traffic keeps to the right and a left turn looks like one. Flipping y (the
screen convention) would mirror the map into left-hand traffic. The mapping
lives in ``to_scene`` only, and tests/test_app.py checks it.

Per frame (``draw``), each node created once and then mutated (``handle.points = ...``
inside ``server.atomic()``): one batched mesh for all vehicles (ego red), ONE
line-segments node for all N candidates (coloured by a member's log-likelihood
or by the ensemble variance, fixed ranges, legend in the panel), the chosen
plan thick, the expert's/person's latest driven label plan, route goals, the
follow camera. GUI: colour dropdown, layer toggles, camera follow, and the
clicked candidate's log-likelihoods (the state and the u timeline are the page's sidebar).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from rip_core.world.geometry import ego_to_world, lane_edges

# the legend's ranges before a session has drawn anything: log q_k(y|x) in nats, log10 Var_k
# log q_k; from its first candidates on, a session's scale is the range of the values it has
# drawn (SessionScene.value_range)
LOGLIK_RANGE = (-30.0, -5.0)
LOGVAR_RANGE = (-1.5, 1.5)


def widen(rng: tuple[float, float] | None, vals: np.ndarray, step: float) -> tuple[float, float]:
    """The range ``rng`` widened to cover the finite ``vals`` (its ends rounded outward to
    multiples of ``step``, so the legend changes only when the values leave it)."""
    v = np.asarray(vals, dtype=np.float64)
    v = v[np.isfinite(v)]
    if not v.size:
        return rng if rng is not None else (0.0, step)
    lo, hi = float(np.floor(v.min() / step) * step), float(np.ceil(v.max() / step) * step)
    if rng is not None:
        lo, hi = min(lo, rng[0]), max(hi, rng[1])
    return (lo, hi if hi > lo else lo + step)

# a perceptual-ish ramp (viridis anchors): low -> high
_RAMP = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64)


def ramp(t: np.ndarray) -> np.ndarray:
    """Values in [0, 1] ``[N]`` -> RGB uint8 ``[N, 3]`` (viridis-like)."""
    t = np.clip(np.nan_to_num(np.asarray(t, dtype=np.float64), nan=0.0), 0.0, 1.0) * (len(_RAMP) - 1)
    i = np.minimum(t.astype(int), len(_RAMP) - 2)
    f = (t - i)[..., None]
    return ((1 - f) * _RAMP[i] + f * _RAMP[i + 1]).astype(np.uint8)


def to_scene(xy: np.ndarray, z: Any = 0.0) -> np.ndarray:
    """World plane points ``[..., 2]`` (+ heights) -> viser scene points ``[..., 3]`` (z up).
    See the module docstring: the world frame is y-left, so x and y carry over."""
    xy = np.asarray(xy, dtype=np.float64)
    z = np.broadcast_to(np.asarray(z, dtype=np.float64), xy.shape[:-1])
    return np.stack([xy[..., 0], xy[..., 1], z], axis=-1)


def heading_to_wxyz(heading: np.ndarray) -> np.ndarray:
    """Headings ``[N]`` (world, rad) -> quaternions ``[N, 4]`` (rotation about scene +z)."""
    h = np.asarray(heading, dtype=np.float64)
    return np.stack([np.cos(h / 2), np.zeros_like(h), np.zeros_like(h), np.sin(h / 2)], axis=-1)


def candidate_values(loglik: np.ndarray, color_by: str) -> tuple[np.ndarray, tuple[float, float], str]:
    """Per-candidate colour values ``[N]`` from ``loglik [K, N]``: ``"variance"`` ->
    log10 Var_k (Eq. var per candidate), ``"member k"`` -> log q_k. Returns (values, range, label)."""
    ll = np.asarray(loglik, dtype=np.float64)
    if color_by.startswith("member"):
        k = min(int(color_by.split()[-1]), ll.shape[0] - 1)
        return ll[k], LOGLIK_RANGE, f"log q_{k}(y|x) [nats]"
    var = ll.var(axis=0)  # [N], population variance over K
    return np.log10(np.maximum(var, 1e-6)), LOGVAR_RANGE, "log10 Var_k log q_k(y|x)"


def polylines_to_segments(lines: np.ndarray) -> np.ndarray:
    """Polylines ``[N, P, 3]`` -> segments ``[N * (P - 1), 2, 3]``."""
    a, b = lines[:, :-1], lines[:, 1:]
    return np.stack([a, b], axis=2).reshape(-1, 2, 3)


def _box() -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], dtype=np.float32)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], dtype=np.uint32)
    return v, f


def road_mesh(road_map) -> tuple[np.ndarray, np.ndarray]:
    """Road surfaces (lane strips, junction and roundabout polygons) -> (vertices [V, 3], faces [F, 3])."""
    verts, faces, lift = [], [], []
    n = 0
    for lane in road_map.lanes.values():
        pts = np.asarray(lane.points, dtype=np.float64)
        if len(pts) < 2:
            continue
        left, right = lane_edges(pts, lane.width)
        P = len(pts)
        v = np.vstack([left, right])
        verts.append(v)
        lift.append(np.full(len(v), 0.03))  # lanes above junction plates: no z-fighting
        i = np.arange(P - 1)
        faces.append(np.concatenate([np.stack([n + i, n + P + i, n + i + 1], 1), np.stack([n + i + 1, n + P + i, n + P + i + 1], 1)]))
        n += 2 * P
    for poly in list(road_map.junction_polygons):
        poly = np.asarray(poly, dtype=np.float64)
        c = poly.mean(0)
        P = len(poly)
        verts.append(np.vstack([c[None], poly]))
        lift.append(np.full(P + 1, 0.01))
        i = np.arange(P)
        faces.append(np.stack([np.full(P, n), n + 1 + i, n + 1 + (i + 1) % P], 1))
        n += P + 1
    v2 = np.vstack(verts)
    z = road_map.elevation(v2[:, 0], v2[:, 1]) + np.concatenate(lift)
    f = np.concatenate(faces).astype(np.uint32)
    return to_scene(v2, z).astype(np.float32), f  # counter-clockwise seen from above: normals up


def terrain_mesh(road_map, cells: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """A ground grid over the map bounds with the map's elevation (flat except Hills)."""
    b = road_map.bounds(margin=40.0)
    xs, ys = np.linspace(b[0], b[2], cells + 1), np.linspace(b[1], b[3], cells + 1)
    X, Y = np.meshgrid(xs, ys)
    Z = road_map.elevation(X, Y) - 0.05
    v = to_scene(np.stack([X, Y], -1).reshape(-1, 2), Z.reshape(-1)).astype(np.float32)
    i, j = np.meshgrid(np.arange(cells), np.arange(cells))
    a = (j * (cells + 1) + i).reshape(-1)
    f = np.concatenate([np.stack([a, a + 1, a + cells + 2], 1), np.stack([a, a + cells + 2, a + cells + 1], 1)]).astype(np.uint32)
    return v, f


def marking_segments(road_map, dash: float = 3.0) -> np.ndarray:
    """Lane markings -> segments ``[S, 2, 3]`` (dashed lines keep every other ``dash`` metres)."""
    segs = []
    for line in road_map.marking_solid:
        p = np.asarray(line, dtype=np.float64)
        if len(p) > 1:
            segs.append(np.stack([p[:-1], p[1:]], 1))
    for line in road_map.marking_dashed:
        p = np.asarray(line, dtype=np.float64)
        if len(p) < 2:
            continue
        s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        keep = (np.floor(s[:-1] / dash) % 2) == 0
        segs.append(np.stack([p[:-1], p[1:]], 1)[keep])
    s2 = np.concatenate(segs) if segs else np.zeros((0, 2, 2))
    z = road_map.elevation(s2[..., 0], s2[..., 1]) + 0.06
    return to_scene(s2, z).astype(np.float32)


def segments_to_ribbons(segs: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Segments ``[S, 2, 3]`` -> one flat triangle mesh of ``width``-wide strips (vertices
    ``[4S, 3]``, faces ``[2S, 3]``, counter-clockwise seen from above). Under software WebGL
    a plain mesh costs a fraction of viser's screen-space line segments (an instanced quad
    per segment, drawn in two passes with an antialiasing shader), and a map has thousands
    of marking segments."""
    segs = np.asarray(segs, dtype=np.float64)
    a, b = segs[:, 0], segs[:, 1]
    d = b[:, :2] - a[:, :2]
    L = np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    n = np.concatenate([-d[:, 1:2] / L, d[:, 0:1] / L, np.zeros_like(L)], axis=1) * (width / 2)  # left of a->b
    v = np.stack([a - n, b - n, b + n, a + n], axis=1).reshape(-1, 3)
    i = np.arange(len(segs))[:, None] * 4
    f = np.concatenate([i + np.array([0, 1, 2]), i + np.array([0, 2, 3])], axis=1).reshape(-1, 3)
    return v.astype(np.float32), f.astype(np.uint32)


@dataclass
class Frame:
    """What one drawn frame shows (live from an Episode, or replayed from a recording row).
    World frame unless said otherwise."""

    t: float
    ego: np.ndarray  # [4] x, y, heading, speed
    traffic: np.ndarray  # [M, 4]
    decision_pose: np.ndarray | None = None  # [3] x, y, heading the plans are relative to
    candidates: np.ndarray | None = None  # [N, T, 2] ego frame at decision_pose
    loglik: np.ndarray | None = None  # [K, N]
    score: np.ndarray | None = None  # [N]
    chosen: int = -1
    u: float | None = None
    tau: float | None = None
    goals: np.ndarray | None = None  # [G, 2] world
    destination: np.ndarray | None = None  # [2] world
    expert_plan: np.ndarray | None = None  # [T, 2] world: the latest driven label
    driver: str = "rip"
    query: bool = False
    takeover: bool = False
    infraction: bool = False


def _nested(v: Any) -> np.ndarray | None:
    """A step-table array cell (nested lists from ``step_row``, or the numpy object arrays
    pandas reads back from parquet) -> a float64 array; None stays None."""
    if v is None:
        return None
    if isinstance(v, (list, tuple, np.ndarray)) and len(v) and isinstance(v[0], (list, tuple, np.ndarray)):
        return np.stack([_nested(x) for x in v])
    return np.asarray(v, dtype=np.float64)


def _num(v: Any) -> float | None:
    return None if v is None or not np.isfinite(float(v)) else float(v)


def frame_from_row(row, decision=None, *, flags: dict | None = None, expert_plan=None, destination=None) -> Frame:
    """The frame of one step-table row (``rip_core.loop.schema``): the live session and the
    replay both draw through here, from the same rows, so they look the same.

    ``row``: the step drawn (a dict from ``step_row`` or a pandas row of a recording);
    ``decision``: the row of the decision whose plans are shown (None: none yet), its
    ``decision_pose`` the plans' frame;
    ``flags``: query/takeover/infraction over the steps this frame covers (default: ``row``'s);
    ``expert_plan``: ``[T, 2]`` world, the latest driven label; ``destination``: ``[2]`` world."""
    d = decision
    traffic = _nested(row["traffic"])
    decision_pose = None if d is None or d["decision_pose"] is None else np.asarray(_nested(d["decision_pose"]), dtype=np.float64)
    goals = None
    if decision_pose is not None and d["goals"] is not None and len(d["goals"]):
        goals = ego_to_world(_nested(d["goals"]), decision_pose[:2], float(decision_pose[2]))
    f = flags if flags is not None else {"query": bool(row["query"]), "takeover": bool(row["intervention_start"]), "infraction": len(row["infractions"]) > 0}
    has_plan = d is not None and d["candidates"] is not None
    return Frame(
        t=float(row["timestamp"]),
        ego=np.array([row["ego_x"], row["ego_y"], row["ego_heading"], row["ego_speed"]], dtype=np.float64),
        traffic=traffic.reshape(-1, 4) if traffic is not None and traffic.size else np.zeros((0, 4)),
        decision_pose=decision_pose,
        candidates=_nested(d["candidates"]) if has_plan else None,
        loglik=_nested(d["loglik"]) if has_plan else None,
        score=_nested(d["score"]) if has_plan else None,
        chosen=int(d["chosen"]) if has_plan else -1,
        u=_num(d["u"]) if d is not None else None,
        tau=_num(row["tau"]),
        goals=goals,
        destination=None if destination is None else np.asarray(destination, dtype=np.float64),
        expert_plan=expert_plan,
        driver=str(row["driver"]),
        query=bool(f.get("query", False)),
        takeover=bool(f.get("takeover", False)),
        infraction=bool(f.get("infraction", False)),
    )


@dataclass
class SceneConfig:
    candidate_thickness: float = 0.10  # world units (m)
    chosen_thickness: float = 0.45
    expert_thickness: float = 0.30
    plan_lift: float = 0.35  # plans drawn this high above the road
    camera_back: float = 22.0
    camera_up: float = 16.0
    pick_radius: float = 3.0  # metres: a click farther from every candidate picks none


class SessionScene:
    """The 3D scene and viser panel of one session. ``draw(frame)`` per decision."""

    LAYERS = ("roads", "markings", "terrain", "vehicles", "candidates", "chosen plan", "expert plan", "goals")

    def __init__(self, server, config: SceneConfig | None = None, title: str = "ripdash", on_pick: Callable[[dict], None] | None = None) -> None:
        import viser

        self.server = server
        self.cfg = config or SceneConfig()
        self.lock = threading.RLock()
        self.on_pick = on_pick
        self.road_map = None
        self.last: Frame | None = None
        self.picked: dict | None = None
        self.bytes_sent = 0
        self._vehicle_cap = 0
        self.ranges: dict[str, tuple[float, float]] = {}  # colour-by -> (lo, hi) drawn this session
        s = server.scene
        s.set_up_direction("+z")
        # render cost under software WebGL: no shadow maps (viser's default key
        # light renders the scene 3 more times into shadow cascades), and no environment map
        # (a PMREM bake at start-up, and until it lands the first frames are near-black);
        # the key light plus a brighter ambient light the scene from the first frame
        s.configure_default_lights(enabled=True, cast_shadow=False)
        s.configure_environment_map(None)
        s.add_light_ambient("/light/ambient", intensity=1.0)
        gui = server.gui
        gui.configure_theme(control_width="large", dark_mode=True, show_logo=False)
        # the panel holds the scene's controls only: the state (t, speed, driver, u, tau)
        # and the u timeline are the page's sidebar, one copy (two copies, drawn over two
        # sockets, could disagree at the same moment)
        self.g_info = gui.add_markdown(f"**{title}**")
        self.g_color = gui.add_dropdown("Colour candidates by", ("variance", "member 0"), initial_value="variance")
        self.g_legend = gui.add_html(self._legend_html("variance"))
        self.g_follow = gui.add_checkbox("Follow ego", True)
        with gui.add_folder("Layers", expand_by_default=False):
            self.g_layers = {name: gui.add_checkbox(name, True) for name in self.LAYERS}
        self.g_pick = gui.add_markdown("Click a candidate in the scene to see its log-likelihoods.")

        @self.g_color.on_update
        def _(_ev) -> None:
            self.g_legend.content = self._legend_html(self.g_color.value)
            if self.last is not None:
                self.draw(self.last)

        for name, cb in self.g_layers.items():
            cb.on_update(lambda _ev, name=name: self._apply_layers())

        @s.on_click()
        def _(ev) -> None:
            self.pick_ray(np.asarray(ev.ray_origin), np.asarray(ev.ray_direction))

        @server.on_client_connect
        def _(client) -> None:
            if self.last is not None:
                self._follow([client], self.last)

        self._nodes: dict[str, Any] = {}

    # -- static ---------------------------------------------------------------------------
    def set_map(self, road_map, num_members: int) -> None:
        """(Re)build the static layers for a task's map; a new episode starts a new timeline."""
        with self.lock, self.server.atomic():
            self.road_map = road_map
            s = self.server.scene
            tv, tf = terrain_mesh(road_map)
            self._nodes["terrain"] = s.add_mesh_simple("/map/terrain", tv, tf, color=(96, 130, 84), flat_shading=False, side="double", cast_shadow=False, receive_shadow=False)
            rv, rf = road_mesh(road_map)
            self._nodes["roads"] = s.add_mesh_simple("/map/roads", rv, rf, color=(58, 58, 62), side="double", cast_shadow=False, receive_shadow=False)
            mv, mf = segments_to_ribbons(marking_segments(road_map), width=0.15)
            self._nodes["markings"] = s.add_mesh_simple("/map/markings", mv, mf, color=(235, 235, 235), side="double", cast_shadow=False, receive_shadow=False)
            options = ("variance",) + tuple(f"member {k}" for k in range(num_members))
            cur = self.g_color.value if self.g_color.value in options else "variance"
            self.g_color.options = options
            self.g_color.value = cur
            self.picked = None
            self.g_pick.content = "Click a candidate in the scene to see its log-likelihoods."
            for layer in ("candidates", "chosen plan", "expert plan"):
                node = self._nodes.pop(layer, None)
                if node is not None:
                    node.remove()
            try:
                s.remove_by_name("/plans/picked")
            except Exception:
                pass
            self._apply_layers()

    def value_range(self, color_by: str) -> tuple[float, float]:
        """The colour range of ``color_by`` in this session: every value drawn so far lies in
        it (a scale fixed in advance saturates once an update moves u by decades)."""
        if color_by in self.ranges:
            return self.ranges[color_by]
        return candidate_values(np.zeros((2, 1)), color_by)[1]

    def _legend_html(self, color_by: str) -> str:
        _, _, label = candidate_values(np.zeros((2, 1)), color_by)
        lo, hi = self.value_range(color_by)
        stops = ", ".join(f"rgb({r},{g},{b})" for r, g, b in ramp(np.linspace(0, 1, 5)))
        fmt = (lambda v: f"{10 ** v:.2g}") if color_by == "variance" else (lambda v: f"{v:.0f}")
        label = "Var_k log q_k(y|x) (log scale)" if color_by == "variance" else label
        return (
            f'<div style="font:12px sans-serif;color:#ddd;padding:2px 8px">{label}'
            f'<div id="rip-legend" style="height:12px;border-radius:3px;background:linear-gradient(90deg,{stops})"></div>'
            f'<div style="display:flex;justify-content:space-between"><span>{fmt(lo)}</span><span>{fmt((lo + hi) / 2)}</span><span>{fmt(hi)}</span></div>'
            f'<div id="rip-legend-note" style="font-size:11px;color:#aaa">range: every value this session has drawn (it widens as new values arrive)</div></div>'
        )

    def _apply_layers(self) -> None:
        for name, cb in self.g_layers.items():
            node = self._nodes.get(name)
            if node is not None:
                node.visible = bool(cb.value)

    def _z(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)
        if self.road_map is None:
            return np.zeros(xy.shape[:-1])
        return self.road_map.elevation(xy[..., 0], xy[..., 1])

    # -- per frame ------------------------------------------------------------------------
    def draw(self, f: Frame) -> None:
        with self.lock, self.server.atomic():
            s, cfg = self.server.scene, self.cfg
            self.last = f
            # vehicles: one batched mesh, ego first (red)
            veh = np.vstack([f.ego[None, :4], np.asarray(f.traffic, dtype=np.float64).reshape(-1, 4)])
            n = len(veh)
            cap = max(self._vehicle_cap, 16)
            while cap < n:
                cap *= 2
            pos = np.zeros((cap, 3), np.float32)
            pos[:, 2] = -50.0
            scales = np.full((cap, 3), 1e-3, np.float32)
            wxyz = np.tile(np.array([1, 0, 0, 0], np.float32), (cap, 1))
            colors = np.tile(np.array([233, 196, 106], np.uint8), (cap, 1))
            pos[:n] = to_scene(veh[:, :2], self._z(veh[:, :2]) + 0.8)
            wxyz[:n] = heading_to_wxyz(veh[:, 2])
            scales[:n] = (5.0, 2.0, 1.6)
            colors[0] = (230, 57, 70)
            if cap != self._vehicle_cap:
                v, fc = _box()
                self._nodes["vehicles"] = s.add_batched_meshes_simple("/vehicles", v, fc, batched_wxyzs=wxyz, batched_positions=pos, batched_scales=scales, batched_colors=colors, lod="off", cast_shadow=False, receive_shadow=False)
                self._vehicle_cap = cap
            else:
                h = self._nodes["vehicles"]
                h.batched_positions, h.batched_wxyzs, h.batched_scales, h.batched_colors = pos, wxyz, scales, colors
            # candidates: ONE line-segments node, created once and then mutated
            if f.candidates is not None and f.decision_pose is not None and len(f.candidates):
                p0 = f.decision_pose
                world = ego_to_world(f.candidates, p0[:2], p0[2])  # [N, T, 2]
                N = world.shape[0]
                start = np.broadcast_to(p0[None, None, :2], (N, 1, 2))
                lines2 = np.concatenate([start, world], axis=1)  # [N, T+1, 2]
                lines = to_scene(lines2, self._z(lines2) + cfg.plan_lift)
                by = self.g_color.value
                vals, _, _ = candidate_values(f.loglik, by)
                rng = widen(self.ranges.get(by), vals, 0.5 if by == "variance" else 5.0)
                if rng != self.ranges.get(by):
                    self.ranges[by] = rng
                    self.g_legend.content = self._legend_html(by)
                lo, hi = rng
                rgb = ramp((vals - lo) / (hi - lo))  # [N, 3]
                segs = polylines_to_segments(lines)
                cols = np.repeat(rgb, lines.shape[1] - 1, axis=0)[:, None, :].repeat(2, axis=1)
                self._lines("candidates", "/plans/candidates", segs, cols, cfg.candidate_thickness)
                self.bytes_sent += segs.nbytes // 2 + cols.nbytes
                if 0 <= f.chosen < N:
                    ch = polylines_to_segments(lines[f.chosen : f.chosen + 1] + np.array([0, 0, 0.05]))
                    self._lines("chosen plan", "/plans/chosen", ch, (255, 255, 255), cfg.chosen_thickness)
            if f.expert_plan is not None:
                e2 = np.asarray(f.expert_plan, dtype=np.float64)  # [T, 2] world: where the expert/person drove
                e3 = to_scene(e2, self._z(e2) + cfg.plan_lift + 0.1)
                self._lines("expert plan", "/plans/expert", polylines_to_segments(e3[None]), (6, 214, 160), cfg.expert_thickness)
            if f.goals is not None and len(f.goals):
                g = np.asarray(f.goals, dtype=np.float64)
                pts = to_scene(g, self._z(g) + 0.5).astype(np.float32)
                if f.destination is not None:
                    d = np.asarray(f.destination, dtype=np.float64)[None]
                    pts = np.vstack([pts, to_scene(d, self._z(d) + 1.0).astype(np.float32)])
                h = self._nodes.get("goals")
                if h is None:
                    self._nodes["goals"] = s.add_point_cloud("/goals", pts, colors=(42, 157, 143), point_size=0.8, point_shape="circle", visible=self._vis("goals"))
                else:
                    h.points = pts
            self._follow(list(self.server.get_clients().values()), f)

    def _lines(self, layer: str, name: str, segs: np.ndarray, colors: Any, thickness: float) -> None:
        """The layer's line-segments node: created once, then its points (and per-segment
        colours) mutated in place; a new segment count with per-segment colours makes it anew."""
        segs = np.asarray(segs, dtype=np.float32)
        per_segment = np.ndim(colors) > 1
        h = self._nodes.get(layer)
        if h is not None and not (per_segment and h.points.shape != segs.shape):
            h.points = segs
            if per_segment:
                h.colors = colors
            return
        if h is not None:
            h.remove()
        self._nodes[layer] = self.server.scene.add_line_segments(name, segs, colors, thickness=thickness, visible=self._vis(layer))

    def _vis(self, layer: str) -> bool:
        return bool(self.g_layers[layer].value)

    def _follow(self, clients, f: Frame) -> None:
        if not self.g_follow.value:
            return
        x, y, h = float(f.ego[0]), float(f.ego[1]), float(f.ego[2])
        fwd = np.array([np.cos(h), np.sin(h)])
        z0 = float(self._z(np.array([x, y])))
        eye = to_scene(np.array([x, y]) - self.cfg.camera_back * fwd, z0 + self.cfg.camera_up)
        look = to_scene(np.array([x, y]) + 8.0 * fwd, z0)
        for c in clients:
            with c.atomic():
                c.camera.up_direction = (0.0, 0.0, 1.0)
                c.camera.position = eye
                c.camera.look_at = look

    # -- picking --------------------------------------------------------------------------
    def pick_ray(self, origin: np.ndarray, direction: np.ndarray) -> dict | None:
        """A click ray -> the nearest candidate of the last frame (or None): intersect the
        plan height above the ego, then the candidate with the closest point."""
        f = self.last
        if f is None or f.candidates is None or f.decision_pose is None or abs(direction[2]) < 1e-6:
            return None
        z = float(self._z(f.decision_pose[:2])) + self.cfg.plan_lift
        t = (z - origin[2]) / direction[2]
        if t <= 0:
            return None
        hit = origin + t * direction  # scene point; scene (x, y) == world (x, y)
        return self.pick_point(hit[:2])

    def pick_point(self, xy: np.ndarray) -> dict | None:
        """World point -> the nearest candidate's per-member log-likelihood, score, variance."""
        f = self.last
        if f is None or f.candidates is None or f.decision_pose is None:
            return None
        world = ego_to_world(f.candidates, f.decision_pose[:2], f.decision_pose[2])  # [N, T, 2]
        d = np.linalg.norm(world - np.asarray(xy)[None, None], axis=-1).min(axis=1)  # [N]
        n = int(np.argmin(d))
        if d[n] > self.cfg.pick_radius:
            return None
        ll = np.asarray(f.loglik, dtype=np.float64)[:, n]
        info = {
            "index": n,
            "distance_m": float(d[n]),
            "loglik": ll.tolist(),
            "score": float(f.score[n]) if f.score is not None else None,
            "variance": float(ll.var()),
            "chosen": n == f.chosen,
        }
        self.picked = info
        rows = " | ".join(f"{v:.2f}" for v in ll)
        self.g_pick.content = (
            f"**candidate {n}**{' (chosen)' if info['chosen'] else ''}  \nlog q_k: {rows}  \n"
            f"score {info['score']:.2f} · variance {info['variance']:.3g}"
        )
        with self.server.atomic():
            p0 = f.decision_pose
            l2 = np.vstack([p0[None, :2], world[n]])
            l3 = to_scene(l2, self._z(l2) + self.cfg.plan_lift + 0.15)
            self.server.scene.add_line_segments("/plans/picked", polylines_to_segments(l3[None]), (255, 0, 200), thickness=0.3)
        if self.on_pick:
            self.on_pick(info)
        return info
