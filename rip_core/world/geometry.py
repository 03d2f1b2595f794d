"""Small geometry helpers shared by the road builders, the paths and the raster.

World coordinates are metres in a right-handed (x, y) frame, y pointing up
(math convention, *not* highway-env's screen convention): a heading of 0 drives
along +x, positive headings turn left (counter-clockwise). Traffic drives on the
right. Our renderers and the 3D scene draw y up, so pictures show right-hand
traffic; highway-env's own pygame viewer would show the world mirrored.
"""

from __future__ import annotations

import numpy as np


def wrap(angle):
    """Wrap an angle (or array of angles) to (-pi, pi]."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def unit(heading: float) -> np.ndarray:
    return np.array([np.cos(heading), np.sin(heading)])


def right_normal(direction: np.ndarray) -> np.ndarray:
    """The unit normal to the right of a direction vector [..., 2]."""
    d = np.asarray(direction, dtype=float)
    return np.stack([d[..., 1], -d[..., 0]], axis=-1)


def resample(points: np.ndarray, step: float = 1.0) -> np.ndarray:
    """Resample a polyline [P, 2] at (about) fixed arc-length spacing, ends kept."""
    pts = np.asarray(points, dtype=float)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    pts = pts[keep]
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(np.ceil(s[-1] / step)), 1)
    t = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1)


def cut(points: np.ndarray, start: float, end: float) -> np.ndarray:
    """The part of a polyline [P, 2] between arc lengths start and (length - end)."""
    pts = np.asarray(points, dtype=float)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    a, b = start, s[-1] - end
    if b <= a:
        raise ValueError(f"road of length {s[-1]:.1f} m too short to trim {start:.1f}+{end:.1f} m")
    inner = (s > a) & (s < b)
    pa = np.array([np.interp(a, s, pts[:, 0]), np.interp(a, s, pts[:, 1])])
    pb = np.array([np.interp(b, s, pts[:, 0]), np.interp(b, s, pts[:, 1])])
    return np.vstack([pa, pts[inner], pb])


def offset(points: np.ndarray, dist: float) -> np.ndarray:
    """Offset a polyline [P, 2] by ``dist`` metres to its right (negative: left)."""
    pts = np.asarray(points, dtype=float)
    d = np.diff(pts, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # vertex directions: average of neighbouring segment directions
    vd = np.vstack([d[:1], d[:-1] + d[1:], d[-1:]])
    vd /= np.linalg.norm(vd, axis=1, keepdims=True)
    # keep the offset distance perpendicular to the segments at corners
    cosang = np.ones(len(pts))
    cosang[1:-1] = np.clip(np.sum(vd[1:-1] * d[:-1], axis=1), 0.5, 1.0)
    return pts + right_normal(vd) * (dist / cosang)[:, None]


def bezier(p0, h0, p1, h1, n: int = 24, k: float = 0.42) -> np.ndarray:
    """Cubic Bezier from p0 (heading h0) to p1 (heading h1): a smooth connector."""
    p0 = np.asarray(p0, float)
    p1 = np.asarray(p1, float)
    d = np.linalg.norm(p1 - p0) * k
    c0 = p0 + d * unit(h0)
    c1 = p1 - d * unit(h1)
    t = np.linspace(0, 1, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t**2 * c1 + t**3 * p1


def arc(center, radius: float, a0: float, a1: float, step: float = 1.0) -> np.ndarray:
    """Points on a circular arc from angle a0 to a1 (counter-clockwise if a1 > a0)."""
    n = max(int(np.ceil(abs(a1 - a0) * radius / step)), 2)
    a = np.linspace(a0, a1, n + 1)
    c = np.asarray(center, float)
    return c + radius * np.stack([np.cos(a), np.sin(a)], axis=1)


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points p [M, 2] to each segment (a[S, 2], b[S, 2]) -> [M, S]."""
    ab = b - a
    ab2 = np.maximum(np.sum(ab * ab, axis=1), 1e-12)
    ap = p[:, None, :] - a[None, :, :]
    t = np.clip(np.sum(ap * ab[None], axis=2) / ab2[None], 0.0, 1.0)
    proj = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(p[:, None, :] - proj, axis=2)


# ---------------------------------------------------------------------------------------
# frames: world (x east, y left of x, headings counter-clockwise) <-> ego (x forward, y left)


def _pairs(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``np.stack([x, y], axis=-1)`` (without its Python overhead)."""
    out = np.empty(np.shape(x) + (2,))
    out[..., 0] = x
    out[..., 1] = y
    return out


def ego_to_world(xy: np.ndarray, position: np.ndarray, heading: float) -> np.ndarray:
    """Ego-frame points [..., 2] (x forward, y left) -> world frame."""
    c, s = np.cos(heading), np.sin(heading)
    xy = np.asarray(xy, dtype=float)
    return _pairs(position[0] + c * xy[..., 0] - s * xy[..., 1], position[1] + s * xy[..., 0] + c * xy[..., 1])


def world_to_ego(xy: np.ndarray, position: np.ndarray, heading: float) -> np.ndarray:
    """World points [..., 2] -> ego frame (x forward, y left)."""
    c, s = np.cos(heading), np.sin(heading)
    d = np.asarray(xy, dtype=float) - np.asarray(position, dtype=float)
    return _pairs(c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1])


# ---------------------------------------------------------------------------------------
# lane outlines (the scene, the map render and the observation raster draw from these)


def segment_normals(points: np.ndarray) -> np.ndarray:
    """Unit left normals of a polyline's segments ``[P, 2]`` -> ``[P - 1, 2]``."""
    pts = np.asarray(points)
    seg = np.diff(pts, axis=0)
    return np.stack([-seg[:, 1], seg[:, 0]], axis=1) / np.maximum(np.linalg.norm(seg, axis=1, keepdims=True), 1e-9)


def lane_edges(points: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    """A lane's left and right edges ``([P, 2], [P, 2])``: its centre line offset by half
    its width along each vertex's normal (the last segment's at the end)."""
    pts = np.asarray(points)
    nrm = segment_normals(pts)
    nrm = np.vstack([nrm, nrm[-1:]])
    return pts + nrm * width / 2, pts - nrm * width / 2


def lane_quads(points: np.ndarray, width: float) -> np.ndarray:
    """A lane as one quad per segment ``[P - 1, 4, 2]`` (left start, left end, right end,
    right start), each offset along its own segment's normal: no gaps at bends when filled."""
    pts = np.asarray(points)
    nrm = segment_normals(pts)
    hw = width / 2
    a, b = pts[:-1], pts[1:]
    return np.stack([a + nrm * hw, b + nrm * hw, b - nrm * hw, a - nrm * hw], axis=1)
