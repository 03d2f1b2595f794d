"""The observation x: an ego-centred bird's-eye raster plus the ego state.

Raster ``[C, H, W]`` float32, default 5 x 64 x 64 at 1.0 m per cell, the ego at
the centre column, ``back`` cells above the bottom row, looking up:

* row ``i`` (0 = top) is ``x_fwd = (H - back - i - 0.5) * res`` metres ahead,
* column ``j`` (0 = left) is ``y_left = (W / 2 - j - 0.5) * res`` metres left.

Channels:
  0 drivable area (any lane or junction area), 0/1
  1 lane markings and road edges, 0/1
  2 other vehicles (their footprints), 0/1; on hills only those in line of sight:
    a car whose roof (``vehicle_height``, front, centre and rear) cannot be seen
    from the ego's eye (``eye_height`` above the road) over the elevation field
    is left out, so a crest hides what lies beyond it
  3 elevation relative to the ego, (z - z_ego) / ``elev_scale`` clipped to [-1, 1];
    exactly zero everywhere on flat maps (Town), so Hills is a true covariate shift.
  4 other vehicles ``history_s`` (1 s) ago, 0/1: the footprints where the cars of
    channel 2 were then, drawn in the CURRENT ego frame (a second sensor frame, as
    DIM's and R2P2's past inputs). A parked car's two footprints coincide; a car
    driving at v m/s is drawn v metres behind itself, so a single observation
    carries the others' motion, which the autopilot's gap keeping reads (its leader's
    speed) and a one-frame raster cannot show. A car seen for less than ``history_s``
    (the episode's start, a new spawn) is extrapolated back at its speed then.
    Present when ``history_s > 0`` (the default); ``history_s = 0`` gives the
    4-channel raster of the collections made before the motion channel.

Static layers are drawn once per map into a world-aligned raster (0.5 m cells,
PIL polygon and line fills); each observation samples it at the rotated ego
grid (a gather, not a redraw), draws vehicles as oriented rectangles and
evaluates the elevation field at the cell centres. Ego state
``[speed m/s, yaw rate rad/s, longitudinal acceleration m/s2]``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np
from PIL import Image, ImageDraw

from .geometry import lane_quads, world_to_ego

CHANNELS = ("drivable", "markings", "vehicles", "elevation", "vehicles_past")
#: the raster channel of the relative elevation (the only one that is not a 0/1 mask)
ELEVATION = 3


def num_channels(obs: "ObsConfig | dict") -> int:
    """Raster channels C of an observation config (or its ``to_dict``): 5 with the
    motion channel (``history_s > 0``), 4 without (and for configs written before it)."""
    h = obs.get("history_s", 0.0) if isinstance(obs, dict) else obs.history_s
    return 5 if h and h > 0 else 4


@dataclass(frozen=True)
class ObsConfig:
    size: int = 64  # H = W cells
    res: float = 1.0  # metres per cell
    back: int = 16  # cells behind the ego
    elev_scale: float = 5.0  # metres of relative elevation mapped to 1.0
    n_goals: int = 5  # route goal waypoints given to the planner
    goal_spacing: float = 8.0  # metres between route goals
    eye_height: float = 1.3  # m: the ego's eye above the road (line of sight over crests)
    vehicle_height: float = 1.4  # m: other cars' roofs (hidden when no part of the roof is in sight)
    history_s: float = 1.0  # s: the motion channel's look back (0: no motion channel, 4 channels)

    def to_dict(self) -> dict:
        return asdict(self)

    def cell_centres(self) -> np.ndarray:
        """Ego-frame (x_fwd, y_left) of every cell centre -> [H, W, 2]."""
        H = W = self.size
        i = np.arange(H)[:, None]
        j = np.arange(W)[None, :]
        x = (H - self.back - i - 0.5) * self.res + 0 * j
        y = (W / 2 - j - 0.5) * self.res + 0 * i
        return np.stack([x, y], axis=-1)

    def to_cell(self, xy) -> tuple[np.ndarray, np.ndarray]:
        """Ego-frame points [..., 2] -> (row, col) integer cells (may be out of range)."""
        xy = np.asarray(xy, dtype=float)
        i = np.floor(self.size - self.back - xy[..., 0] / self.res).astype(int)
        j = np.floor(self.size / 2 - xy[..., 1] / self.res).astype(int)
        return i, j


class MapRaster:
    """World-aligned static layers of one map (drivable, markings) at ``px`` m/cell."""

    def __init__(self, road_map, px: float = 0.5):
        self.px = px
        b = road_map.bounds(margin=60.0)
        self.origin = b[:2]
        self.shape = (int(np.ceil((b[3] - b[1]) / px)), int(np.ceil((b[2] - b[0]) / px)))  # rows (y), cols (x)
        H, W = self.shape
        drv = Image.new("L", (W, H), 0)
        d = ImageDraw.Draw(drv)
        for lane in road_map.lanes.values():
            for quad in lane_quads(lane.points, lane.width):
                d.polygon([tuple(p) for p in self._px(quad)], fill=1)
        for poly in road_map.junction_polygons:
            d.polygon([tuple(p) for p in self._px(poly)], fill=1)
        for poly in road_map.islands:
            d.polygon([tuple(p) for p in self._px(poly)], fill=0)
        mk = Image.new("L", (W, H), 0)
        dm = ImageDraw.Draw(mk)
        # lines 1 m wide, so that observation cells (1 m) always catch them
        lw = max(int(round(1.0 / px)), 1)
        for line in road_map.marking_solid:
            dm.line([tuple(p) for p in self._px(line)], fill=1, width=lw)
        for line in road_map.marking_dashed:
            s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
            on = (s % 6.0) < 3.0
            for k in range(len(line) - 1):
                if on[k]:
                    dm.line([tuple(p) for p in self._px(line[k : k + 2])], fill=1, width=lw)
        self.drivable = np.asarray(drv, dtype=np.uint8)
        self.markings = np.asarray(mk, dtype=np.uint8)
        self._both = (self.drivable | (self.markings << 1)).ravel()

    def _px(self, pts: np.ndarray) -> np.ndarray:
        """World points [P, 2] -> PIL pixel coordinates (col, row); y grows with row."""
        return (np.asarray(pts) - self.origin) / self.px

    def sample(self, world_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest-cell lookup of both layers at world points [..., 2] (0 off the raster)."""
        return self.sample_xy(world_xy[..., 0], world_xy[..., 1])

    def sample_xy(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``sample`` of the world points (x, y), each [...]."""
        c = np.floor((x - self.origin[0]) / self.px).astype(np.int64)
        r = np.floor((y - self.origin[1]) / self.px).astype(np.int64)
        ok = (r >= 0) & (r < self.shape[0]) & (c >= 0) & (c < self.shape[1])
        both = self._both[np.where(ok, r * self.shape[1] + c, 0)] * ok  # drivable in bit 0, markings in bit 1
        return both & 1, both >> 1


@lru_cache(maxsize=64)
def map_raster(road_map) -> MapRaster:
    return MapRaster(road_map)


class Observer:
    """Builds observations for one map."""

    def __init__(self, road_map, config: ObsConfig | None = None):
        self.cfg = config or ObsConfig()
        self.road_map = road_map
        self.static = map_raster(road_map)
        self.cells = self.cfg.cell_centres()  # [H, W, 2]
        self._cx, self._cy = self.cells[..., 0].copy(), self.cells[..., 1].copy()  # [H, W] each

    def raster(self, position: np.ndarray, heading: float, vehicles=(), ego=None, past: dict | None = None) -> np.ndarray:
        """The ``[C, H, W]`` raster at an ego pose. ``past`` maps ``id(vehicle)`` to its
        ``(position, heading)`` ``history_s`` ago (channel 4; a vehicle missing from it is
        drawn where it is now, i.e. as if parked)."""
        cars = [v for v in vehicles if v is not ego]
        pos = np.array([v.position for v in cars], dtype=float).reshape(-1, 2)
        hd = np.array([v.heading for v in cars], dtype=float)
        size = np.array([(v.LENGTH, v.WIDTH) for v in cars], dtype=float).reshape(-1, 2)
        then = [(past or {}).get(id(v), (v.position, v.heading)) for v in cars]
        p_then = np.array([p for p, _ in then], dtype=float).reshape(-1, 2)
        h_then = np.array([h for _, h in then], dtype=float)
        return self.raster_arrays(position, heading, pos, hd, size, p_then, h_then, cars)

    def raster_arrays(self, position: np.ndarray, heading: float, pos: np.ndarray, hd: np.ndarray, size: np.ndarray, past_pos: np.ndarray, past_hd: np.ndarray, cars: list) -> np.ndarray:
        """``raster`` of other cars given as arrays: positions ``[K, 2]``, headings ``[K]``,
        (length, width) ``[K, 2]``, their poses ``history_s`` ago ``[K, 2]``, ``[K]``, and
        the cars themselves (line of sight on hills)."""
        cfg = self.cfg
        H = W = cfg.size
        out = np.zeros((num_channels(cfg), H, W), dtype=np.float32)
        # the cell centres in the world (``ego_to_world``'s arithmetic, x and y apart)
        c, s = np.cos(heading), np.sin(heading)
        wx = position[0] + c * self._cx - s * self._cy  # [H, W]
        wy = position[1] + s * self._cx + c * self._cy
        out[0], out[1] = self.static.sample_xy(wx, wy)
        radius = cfg.size * cfg.res
        if len(pos):
            rel = world_to_ego(pos, position, heading)  # [K, 2]
            keep = ~((np.abs(rel[:, 0]) > radius) | (np.abs(rel[:, 1]) > radius))
            if not self.road_map.flat:
                keep &= np.array([self.in_sight(position, v) for v in cars], dtype=bool)
            if keep.any():
                rel, h, size = rel[keep], hd[keep] - heading, size[keep]
                layer = np.full(len(rel), 2)
                if out.shape[0] > 4:  # the motion channel: the same cars where they were
                    rel = np.concatenate([rel, world_to_ego(past_pos[keep], position, heading)])
                    h = np.concatenate([h, past_hd[keep] - heading])
                    size = np.concatenate([size, size])
                    layer = np.concatenate([layer, np.full(len(layer), 4)])
                self._footprints(out, layer, rel, h, size)
        if not self.road_map.flat:
            z = self.road_map.elevation(wx, wy)
            z0 = float(self.road_map.elevation(position[0], position[1]))
            out[ELEVATION] = np.clip((z - z0) / cfg.elev_scale, -1.0, 1.0)
        return out

    def _footprints(self, out: np.ndarray, layer: np.ndarray, rel: np.ndarray, h: np.ndarray, size: np.ndarray) -> None:
        """Mark car footprints in ``out[layer[k]]``: centres ``rel [K, 2]`` (ego frame),
        relative headings ``h [K]``, (length, width) ``size [K, 2]``; a cell is occupied if
        its centre lies in the footprint grown by a quarter cell. Only the cells of each
        car's bounding box are tested, all cars at once."""
        cfg = self.cfg
        H = W = cfg.size
        g = cfg.res / 2
        half_l = size[:, 0] / 2 + g * 0.5
        half_w = size[:, 1] / 2 + g * 0.5
        reach = np.sqrt(half_l**2 + half_w**2) + cfg.res  # [K] the footprint lies within this of its centre
        B = int(np.ceil(2 * reach.max() / cfg.res)) + 2
        k = np.arange(B)
        # rows: x_fwd = (H - back - i - 0.5) res; columns: y_left = (W / 2 - j - 0.5) res
        i = np.floor(H - cfg.back - 0.5 - (rel[:, 0] + reach) / cfg.res).astype(int)[:, None] + k[None, :]  # [K, B]
        j = np.floor(W / 2 - 0.5 - (rel[:, 1] + reach) / cfg.res).astype(int)[:, None] + k[None, :]
        ok = ((i >= 0) & (i < H))[:, :, None] & ((j >= 0) & (j < W))[:, None, :]  # [K, B, B]
        ii, jj = np.minimum(np.maximum(i, 0), H - 1), np.minimum(np.maximum(j, 0), W - 1)
        cell = self.cells[ii[:, :, None], jj[:, None, :]]  # [K, B, B, 2]
        c, s = np.cos(h)[:, None, None], np.sin(h)[:, None, None]
        dx = cell[..., 0] - rel[:, 0, None, None]
        dy = cell[..., 1] - rel[:, 1, None, None]
        lon = c * dx + s * dy
        lat = -s * dx + c * dy
        hit = ok & (np.abs(lon) <= half_l[:, None, None]) & (np.abs(lat) <= half_w[:, None, None])
        kk, bi, bj = hit.nonzero()
        out[layer[kk], ii[kk, bi], jj[kk, bj]] = 1.0

    def in_sight(self, eye_xy: np.ndarray, vehicle, step: float = 0.5) -> bool:
        """True if any of the vehicle's roof points (front, centre, rear) can be seen
        from ``eye_height`` above the road at ``eye_xy``: the straight sight line stays
        above the elevation field (sampled every ``step`` metres). Always True on flat maps."""
        rm, cfg = self.road_map, self.cfg
        if rm.flat:
            return True
        eye = np.asarray(eye_xy, dtype=float)
        z_eye = float(rm.elevation(eye[0], eye[1])) + cfg.eye_height
        d = np.array([np.cos(vehicle.heading), np.sin(vehicle.heading)]) * (vehicle.LENGTH / 2)
        targets = np.stack([vehicle.position + d, vehicle.position, vehicle.position - d])  # [3, 2]
        z_t = rm.elevation(targets[:, 0], targets[:, 1]) + cfg.vehicle_height  # [3]
        dist = float(np.max(np.linalg.norm(targets - eye, axis=1)))
        n = max(int(np.ceil(dist / step)), 2)
        f = np.arange(1, n) / n  # interior of the sight line [n-1]
        pts = eye[None, None, :] + f[None, :, None] * (targets - eye)[:, None, :]  # [3, n-1, 2]
        ground = rm.elevation(pts[..., 0], pts[..., 1])  # [3, n-1]
        line = z_eye + f[None, :] * (z_t - z_eye)[:, None]
        return bool(np.any(np.all(ground < line, axis=1)))

    def goals(self, path, s: float, position: np.ndarray, heading: float) -> np.ndarray:
        """The next ``n_goals`` route waypoints ahead of progress ``s``, ego frame -> [G, 2]."""
        cfg = self.cfg
        ss = s + cfg.goal_spacing * np.arange(1, cfg.n_goals + 1)
        ss = np.minimum(ss, path.length)
        return world_to_ego(path.position_at(ss), position, heading).astype(np.float32)
