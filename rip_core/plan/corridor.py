"""The lane goal likelihood: log p(G|y) from the centre line of the route's lanes.

The route corridor is the centre line of the lanes of the ego's route, read from the
road network (each highway-env lane's ``position(s, 0)``), not the straight chords
between the route goals 8 m apart that ``aggregate.route_loglik`` uses (those cut a
turn's corner by up to a metre, and the planner followed them off the turn lane).

    log p(G|y) =  - sum_t 0.5 * relu(d(y_t, C) - h)^2 / eps^2          (corridor)
                  - 0.5 * relu(s* - s(y_T))^2 / R^2                     (progress)

with ``C`` the centre line (a polyline in the ego frame), ``d`` the distance of a plan
position to it, ``h`` the half width of the flat part of the corridor (inside it the
term is exactly 0, so it does not prefer one on-lane plan over another: the learned
prior decides between them), ``eps`` the softness of the penalty for leaving it,
``s(y_T)`` the arc length along ``C`` of the plan's final position's projection and
``s*`` the arc length of the furthest route goal (the progress target; a plan that
reaches it pays nothing, one that stops short pays quadratically in the shortfall,
with tolerance ``R`` metres). It is a log-likelihood up to a constant (the terms are
log-densities of a flat-topped corridor and a one-sided Gaussian on progress).

``lane_loglik`` is written with differentiable torch/numpy ops (autograd gives the
gradient); ``lane_value_and_grad`` gives the same value and its gradient in closed form
(no autograd), for the planners' closed-form loops (``plan.fast``, ``plan.fast_numba``), on the
segment constants ``lane_constants`` makes once per decision:

    d/dy_t corridor = -relu(d_t - h) / eps^2 * (y_t - p_t) / d_t        p_t: nearest point of C
    d/dy_T progress = +relu(s* - s_T) / R^2 * e_j                       e_j: unit direction of the
                                                                        segment y_T projects onto
                                                                        (0 where the projection is
                                                                        clamped to a segment end)

``route_centreline(world)`` builds the ``Corridor`` for the ego's current pose;
``goals_corridor(goals)`` is the fallback when no world is at hand (the chords through
the goals, as ``route``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Corridor", "RouteCentreline", "route_centreline", "goals_corridor", "lane_loglik", "lane_value_and_grad", "lane_constants", "check_lane_args", "LANE_HALF_WIDTH", "LANE_REACH"]

#: flat half width of the corridor [m]: a 3.5 m lane less a car's half width (0.9 m) and margin
LANE_HALF_WIDTH = 1.0
#: tolerance [m] of the progress term (one-sided Gaussian on the shortfall to the furthest goal)
LANE_REACH = 16.0


@dataclass(frozen=True)
class Corridor:
    """The route's centre line for one decision, ego frame.

    Attributes:
        points: ``[V, 2]`` float32 polyline (V >= 2), ego frame (x forward, y left) [m],
                from a little behind the ego's projection on the route to well past the
                plan horizon.
        target: arc length along ``points`` (from ``points[0]``) of the progress target
                s* (the furthest route goal) [m].
    """

    points: np.ndarray
    target: float

    def __post_init__(self) -> None:
        p = np.asarray(self.points, dtype=np.float32)
        if p.ndim != 2 or p.shape[-1] != 2 or p.shape[0] < 2:
            raise ValueError(f"corridor points must be [V>=2, 2], got {p.shape}")
        object.__setattr__(self, "points", p)
        object.__setattr__(self, "target", float(self.target))


class RouteCentreline:
    """The centre line of a world's route, sampled once per episode from the road network.

    ``lanes``: the route's lanes (highway-env ``AbstractLane``s, any kind: their
    ``position(s, 0)`` and ``length`` are all that is read), in order. The samples are
    ``step`` metres apart along every lane (plus each lane's end), concatenated into one
    world-frame polyline with arc length ``s`` (the ``RoutePath`` convention: lane i
    starts at the sum of the lengths before it)."""

    def __init__(self, lanes: list, step: float = 1.0) -> None:
        pts, ss = [], []
        off = 0.0
        for i, lane in enumerate(lanes):
            L = float(lane.length)
            n = max(int(math.ceil(L / step)), 1)
            s = np.linspace(0.0, L, n + 1)
            if i > 0:
                s = s[1:]
            pts.append(np.array([lane.position(float(v), 0.0) for v in s], dtype=float))
            ss.append(off + s)
            off += L
        self.points = np.vstack(pts)  # [P, 2] world
        self.s = np.concatenate(ss)  # [P]
        self.length = off
        d = self.points[-1] - self.points[-2]
        self.end_dir = d / max(float(np.linalg.norm(d)), 1e-9)

    def position_at(self, s: np.ndarray) -> np.ndarray:
        """World positions at arc lengths ``s [M]`` (straight on past either end)."""
        s = np.asarray(s, dtype=float)
        x = np.interp(s, self.s, self.points[:, 0])
        y = np.interp(s, self.s, self.points[:, 1])
        over = np.maximum(s - self.length, 0.0)
        p = np.stack([x + over * self.end_dir[0], y + over * self.end_dir[1]], -1)
        d0 = self.points[1] - self.points[0]
        d0 = d0 / max(float(np.linalg.norm(d0)), 1e-9)
        under = np.minimum(s, 0.0)
        return p + under[:, None] * d0[None, :]

    def corridor(self, s_ego: float, position: np.ndarray, heading: float, target: float, back: float = 4.0, ahead: float = 70.0, step: float = 1.0) -> Corridor:
        """The ``Corridor`` around route progress ``s_ego`` in the frame of the ego pose
        (``position`` world [m], ``heading`` [rad]); ``target`` is s* in route arc length."""
        lo = float(s_ego) - back
        s = lo + np.arange(0.0, back + ahead + 1e-9, step)
        # keep the lanes' own vertices inside the window, so tight curves stay exact
        inner = self.s[(self.s > s[0]) & (self.s < s[-1])]
        s = np.union1d(s, inner)
        w = self.position_at(s)
        c, sn = math.cos(heading), math.sin(heading)
        d = w - np.asarray(position, dtype=float)[None, :]
        ego = np.stack([c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]], -1)
        return Corridor(ego.astype(np.float32), float(target) - lo)


def route_centreline(world: Any) -> RouteCentreline:
    """The ``RouteCentreline`` of ``world.route``, from the road network's lanes."""
    net = world.road_map.network
    return RouteCentreline([net.get_lane(idx) for idx in world.route.lanes])


def goals_corridor(goals: Any) -> Corridor | None:
    """Fallback corridor without a world: the polyline ego -> g_1 -> ... -> g_G (the
    ``route`` likelihood's chords), continued 30 m straight past the last goal, target
    the last goal. ``goals [G, 2]``; None when G = 0."""
    if goals is None:
        return None
    g = np.asarray(goals, dtype=np.float64).reshape(-1, 2)
    if len(g) == 0:
        return None
    poly = np.vstack([np.zeros((1, 2)), g])
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    poly = poly[keep]
    if len(poly) < 2:
        return Corridor(np.array([[0.0, 0.0], [30.0, 0.0]]), 0.0)
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    d = (poly[-1] - poly[-2]) / seg[-1]
    poly = np.vstack([poly, poly[-1] + 30.0 * d])
    return Corridor(poly, float(seg.sum()))


# ----------------------------------------------------------------------------- the likelihood


def _xp(plans: Any):
    import sys

    torch = sys.modules.get("torch")
    return torch is not None and isinstance(plans, torch.Tensor)


def _project(points: Any, poly: Any):
    """Nearest points of a polyline: ``points [..., P, 2]``, ``poly [V, 2]`` ->
    ``(d [..., P], s [..., P])``: the distance to the polyline and the arc length of the
    nearest point. Numpy or torch (as ``points``); differentiable in ``points`` for torch."""
    t = _xp(points)
    if t:
        import torch

        poly = torch.as_tensor(poly, dtype=points.dtype, device=points.device)
    else:
        poly = np.asarray(poly, dtype=points.dtype)
    a, b = poly[:-1], poly[1:]  # [S, 2]
    ab = b - a
    L2 = (ab * ab).sum(-1)  # [S]
    L = L2.sqrt() if t else np.sqrt(L2)
    L2c = L2.clamp_min(1e-12) if t else np.maximum(L2, 1e-12)
    s0 = (torch.cat([L.new_zeros(1), L.cumsum(0)[:-1]]) if t else np.concatenate([[0.0], np.cumsum(L)[:-1]]).astype(L.dtype))  # [S]
    ap = points[..., :, None, :] - a  # [..., P, S, 2]
    h = (ap * ab).sum(-1) / L2c  # [..., P, S]
    h = h.clamp(0.0, 1.0) if t else np.clip(h, 0.0, 1.0)
    e = ap - h[..., None] * ab  # [..., P, S, 2]
    d2 = (e * e).sum(-1)
    if t:
        j = d2.detach().argmin(-1, keepdim=True)  # [..., P, 1]
        d2j = d2.gather(-1, j)[..., 0]
        hj = h.gather(-1, j)[..., 0]
        jj = j[..., 0]
        return (d2j + 1e-12).sqrt(), s0[jj] + hj * L[jj]
    jj = d2.argmin(-1)
    d2j = np.take_along_axis(d2, jj[..., None], -1)[..., 0]
    hj = np.take_along_axis(h, jj[..., None], -1)[..., 0]
    return np.sqrt(d2j + 1e-12), s0[jj] + hj * L[jj]


def check_lane_args(plans: Any, epsilon: float, half_width: float, reach: float | None) -> None:
    """``ValueError`` unless ``plans [..., T, 2]`` and the lane term's tolerances are usable."""
    if plans.ndim < 2 or plans.shape[-1] != 2 or plans.shape[-2] < 1:
        raise ValueError(f"plans must have shape [..., T>=1, 2], got {tuple(plans.shape)}")
    if not (float(epsilon) > 0 and math.isfinite(float(epsilon))):
        raise ValueError(f"epsilon must be a finite number > 0, got {epsilon}")
    if not float(half_width) >= 0:
        raise ValueError(f"half_width must be >= 0, got {half_width}")
    if reach is not None and not float(reach) >= 0:
        raise ValueError(f"reach must be >= 0 (or None), got {reach}")


def _as_plans(plans: Any):
    if _xp(plans):
        return plans
    p = np.asarray(plans)
    return p if np.issubdtype(p.dtype, np.floating) else p.astype(np.float64)


def lane_loglik(plans: Any, centreline: Any, epsilon: float = 0.5, half_width: float = LANE_HALF_WIDTH, reach: float | None = LANE_REACH, target: float | None = None) -> Any:
    """Lane goal likelihood log p(G|y) of every plan (see the module docstring).

    Args:
        plans:      ``[..., T, 2]`` ego-frame positions [m] (e.g. ``[N, T, 2]``), numpy or torch.
        centreline: a ``Corridor`` (its ``points`` and ``target``), or ``[V, 2]`` polyline
                    points in the ego frame (then ``target`` or the polyline's length).
        epsilon:    softness eps [m] of the penalty outside the flat corridor (> 0).
        half_width: h [m], half width of the flat corridor (0: a Gaussian tube).
        reach:      R [m], tolerance of the progress shortfall; None or 0: no progress term.
        target:     s* [m] along the polyline; default the ``Corridor``'s, else the polyline's length.

    Returns:
        ``[...]`` (one value per plan, e.g. ``[N]``), nats; torch (differentiable in
        ``plans``) if ``plans`` is a torch tensor, else numpy.
    """
    plans = _as_plans(plans)
    check_lane_args(plans, epsilon, half_width, reach)
    poly, tgt = _poly(centreline, target)
    t = _xp(plans)
    d, s = _project(plans, poly)  # [..., T]
    over = (d - half_width).clamp_min(0.0) if t else np.maximum(d - half_width, 0.0)
    out = -0.5 * (over * over).sum(-1) / (epsilon * epsilon)
    if reach is not None and reach > 0:
        short = (tgt - s[..., -1]).clamp_min(0.0) if t else np.maximum(tgt - s[..., -1], 0.0)
        out = out - 0.5 * short * short / (reach * reach)
    return out


def lane_constants(centreline: Any, target: float | None = None, like: Any = None) -> dict:
    """The polyline's segment constants that ``lane_value_and_grad`` reads, made once per
    decision (a planner evaluates the same corridor at every step): segment starts ``a``
    and vectors ``ab [S, 2]``, the projection as one affine map (``proj_w [2, S]``,
    ``proj_b [S]``: h = y . ab / |ab|^2 - a . ab / |ab|^2), ``table [S, 4]`` (arc length
    at the segment start, length, unit direction) and the ``target`` s*. Arrays like
    ``like`` (a torch tensor or a numpy array: its kind, dtype and device; default numpy
    float32)."""
    poly, tgt = _poly(centreline, target)
    if like is not None and _xp(like):
        import torch

        poly = torch.as_tensor(np.asarray(poly) if not _xp(poly) else poly, dtype=like.dtype, device=like.device)
        a, ab = poly[:-1], poly[1:] - poly[:-1]
        L2 = (ab * ab).sum(-1)
        L = L2.sqrt()
        inv_L2 = 1.0 / L2.clamp_min(1e-12)
        s0 = torch.cat([L.new_zeros(1), L.cumsum(0)[:-1]])
        unit = ab / L.clamp_min(1e-9)[:, None]
        proj_w = (ab * inv_L2[:, None]).t().contiguous()
        proj_b = -(a * ab).sum(-1) * inv_L2
        table = torch.cat([s0[:, None], L[:, None], unit], 1)
    else:
        dtype = np.float32 if like is None else np.asarray(like).dtype
        poly = np.asarray(poly, dtype=dtype)
        a, ab = poly[:-1], poly[1:] - poly[:-1]
        L2 = (ab * ab).sum(-1)
        L = np.sqrt(L2)
        inv_L2 = (1.0 / np.maximum(L2, 1e-12)).astype(dtype)
        s0 = np.concatenate([np.zeros(1, dtype), np.cumsum(L)[:-1]]).astype(dtype)
        unit = (ab / np.maximum(L, 1e-9)[:, None]).astype(dtype)
        proj_w = np.ascontiguousarray((ab * inv_L2[:, None]).T)
        proj_b = (-(a * ab).sum(-1) * inv_L2).astype(dtype)
        table = np.concatenate([s0[:, None], L[:, None], unit], 1)
    return {"a": a, "ab": ab, "proj_w": proj_w, "proj_b": proj_b, "table": table, "target": float(tgt)}


def lane_value_and_grad(
    plans: Any,
    centreline: Any,
    epsilon: float = 0.5,
    half_width: float = LANE_HALF_WIDTH,
    reach: float | None = LANE_REACH,
    target: float | None = None,
    constants: dict | None = None,
) -> tuple[Any, Any]:
    """``lane_loglik`` and its gradient with respect to ``plans [N, T, 2]``, in closed
    form (no autograd; formulas in the module docstring): the same value up to float
    rounding. Same arguments as ``lane_loglik``, plus ``constants``: ``lane_constants``
    of the centre line, made once and passed at every call of a decision (then
    ``centreline`` and ``target`` are not read). Returns ``(value [N], grad [N, T, 2])``
    as the input's array kind (torch tensors are not tracked).

    The offset e = y - foot of every point from its nearest segment gives the corridor
    gradient; the progress term reads the N end points' segments only."""
    plans = _as_plans(plans)
    check_lane_args(plans, epsilon, half_width, reach)
    t = _xp(plans)
    k = constants if constants is not None else lane_constants(centreline, target, like=plans)
    a, ab, proj_w, proj_b, table, tgt = k["a"], k["ab"], k["proj_w"], k["proj_b"], k["table"], k["target"]
    N, T, _ = plans.shape
    eps2 = float(epsilon) * float(epsilon)
    if t:
        import torch

        with torch.no_grad():
            flat = plans.detach().reshape(N * T, 2)
            hr = torch.addmm(proj_b, flat, proj_w)  # [P, S] unclamped projection on every segment
            h = hr.clamp(0.0, 1.0)
            e = torch.addcmul(flat[:, None, :] - a, h[..., None], ab, value=-1.0)  # y - foot
            d2, j = (e * e).sum(-1).min(-1)  # nearest segment
            d = d2.add_(1e-12).sqrt_()
            over = (d - half_width).clamp_min_(0.0)
            value = (over * over).view(N, T).sum(-1).mul_(-0.5 / eps2)
            grad = e.gather(1, j.view(-1, 1, 1).expand(-1, 1, 2)).view(N, T, 2)
            grad.mul_(torch.div(over, d).mul_(-1.0 / eps2).view(N, T, 1))  # -relu(d - h) / eps^2 (y - foot) / d
            if reach is not None and reach > 0:
                jT = j.view(N, T)[:, -1:]
                hrT = hr.view(N, T, -1)[:, -1].gather(1, jT)[:, 0]
                tab = table[jT[:, 0]]  # [N, 4]: s0, L, unit direction
                hc = hrT.clamp(0.0, 1.0)
                short = (tgt - torch.addcmul(tab[:, 0], hc, tab[:, 1])).clamp_min_(0.0)  # s* - s(y_T) >= 0
                r2 = float(reach) * float(reach)
                value.addcmul_(short, short, value=-0.5 / r2)
                inside = short * (hc == hrT)  # 0 where the projection is clamped to a segment end
                grad[:, -1, :].addcmul_(tab[:, 2:], inside[:, None], value=1.0 / r2)
        return value, grad
    dt = plans.dtype.type
    flat = plans.reshape(N * T, 2)
    hr = flat @ proj_w
    hr += proj_b
    h = np.clip(hr, 0.0, 1.0)
    # y - foot on every segment, x and y apart (contiguous [P, S] arrays)
    ex = flat[:, :1] - a[:, 0]
    ex -= h * ab[:, 0]
    ey = flat[:, 1:] - a[:, 1]
    ey -= h * ab[:, 1]
    d2s = ex * ex
    d2s += ey * ey
    j = d2s.argmin(-1)  # nearest segment
    rows = np.arange(N * T)
    d = np.sqrt(d2s[rows, j] + dt(1e-12))
    over = np.maximum(d - dt(half_width), dt(0.0))
    value = (over * over).reshape(N, T).sum(-1) * dt(-0.5 / eps2)
    k = ((over / d) * dt(-1.0 / eps2)).reshape(N, T)  # -relu(d - h) / eps^2 / d
    grad = np.empty_like(plans)
    np.multiply(ex[rows, j].reshape(N, T), k, out=grad[..., 0])
    np.multiply(ey[rows, j].reshape(N, T), k, out=grad[..., 1])
    if reach is not None and reach > 0:
        last = rows.reshape(N, T)[:, -1]
        jT = j[last]
        hrT = hr[last, jT]
        tab = table[jT]
        hc = np.clip(hrT, 0.0, 1.0)
        short = np.maximum(dt(tgt) - (tab[:, 0] + hc * tab[:, 1]), dt(0.0))
        r2 = float(reach) * float(reach)
        value = value - dt(0.5 / r2) * short * short
        inside = short * (hc == hrT)
        grad[:, -1, :] += dt(1.0 / r2) * inside[:, None] * tab[:, 2:]
    return value, grad


def _poly(centreline: Any, target: float | None) -> tuple[Any, float]:
    if isinstance(centreline, Corridor):
        return centreline.points, float(centreline.target if target is None else target)
    if _xp(centreline):
        p = centreline
        L = float((p[1:] - p[:-1]).norm(dim=-1).sum())
    else:
        p = np.asarray(centreline, dtype=np.float64)
        if p.ndim != 2 or p.shape[-1] != 2 or p.shape[0] < 2:
            raise ValueError(f"centreline must be [V>=2, 2], got {p.shape}")
        L = float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
    return p, float(L if target is None else target)
