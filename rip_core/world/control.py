"""The PID plan follower (the paper's Assumption 2, "inverse dynamics").

A planner returns a plan ``y  # [T, 2]``: future ego positions in the ego frame
at the decision time, spaced ``dt_plan`` (0.5 s) apart. The ``Tracker`` turns
it into continuous (acceleration, steering) for highway-env's kinematic
bicycle at every control step (10 Hz) until the next plan arrives (5 Hz).

The plan is read as a time-parametrised trajectory:

* geometry: a C1 cubic Hermite curve ``C(u)`` through the plan points (the ego
  origin prepended, its first tangent the ego heading), ``u`` the chord length;
* schedule: ``u = s(tau)`` through the (time stamp, chord length) knots, a C2
  cubic spline (its start slope the car's speed, its end slope the three-point
  one) with the knot slopes clipped to keep it monotone (Hyman's filter), so the
  reference never runs backwards and a plan whose points bunch up is a
  reference that stops. Plan segments slower than ``stop_speed`` are stops.

Longitudinal: PID on speed toward ``s'(t)`` with the schedule's acceleration
``s''(t)`` as feedforward, plus a term on the along-track position error
``s(t) - u_ego`` (stay on schedule), an integral with conditional integration
and a clamp (anti-windup). Feedback only on hills: the tracker gets no grade
(``grade_feedforward`` off by default; on, it adds g * grade, an inclinometer's
privileged reading), so a slope shows as a tracking error the feedback removes. A
stop the car has reached is a hold: the brakes stay on (``hold_brake`` holds on
grades up to 30 %), so the car neither creeps nor (EgoVehicle clamps speed at 0) reverses; a
stopping envelope ``v^2 / 2d`` keeps it from running past a stop when the
plan brakes harder than the PID follows.

Lateral: pure pursuit toward ``C(u_ego + L)``, ``L = lookahead_min +
lookahead_time * v``, with the arc measured from the direction of motion
(heading + slip angle beta, which the bicycle model moves the centre along),
converted to highway-env's steering: heading rate ``v sin(beta) / (l/2)``,
``beta = atan(tan(delta) / 2)``.

How well this executes the expert's own plans is measured on the benchmark side
(``rip_core.bench.tracking``: ``tracking_error``, and ``ExpertPlanAgent`` closing
the loop autopilot plan -> tracker -> world).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import wrap
from .geometry import ego_to_world
from .traffic import GRAVITY, EgoVehicle


@dataclass
class TrackerConfig:
    dt_plan: float = 0.5  # s between plan points (EpisodeConfig.horizon_s / plan_steps)
    # longitudinal: a = a_ff + k_v (v_ref - v) + k_i I + k_s (s_ref - s_ego)
    k_v: float = 6.0  # 1/s on the speed error
    k_i: float = 0.2  # 1/s2 on the integral of the speed error
    i_max: float = 2.0  # m/s: anti-windup clamp of the integral
    k_s: float = 9.0  # 1/s2 on the along-track position error
    s_err_max: float = 4.0  # m: the position error term saturates here
    feedforward: bool = True  # schedule acceleration s''(t) as feedforward
    grade_feedforward: bool = False  # add g * grade on slopes (privileged; off: feedback only)
    schedule: str = "spline"  # "spline" (C2, monotone-clipped) or "pchip" for s(tau)
    preview: float = 0.05  # s: speed reference taken this far ahead (Euler step moves with the pre-step speed)
    # stop and hold
    stop_speed: float = 0.2  # m/s: plan segments slower than this are stops
    # a run of slow segments is a stop only if it lasts this many segments or ends the plan.
    # 1 (the default): every slow segment is a stop. 2: a single slow segment between moving
    # ones, e.g. a gentle first 0.5 s from rest, is followed, not held; a learned plan that
    # keeps starting gently from rest is otherwise held at rest decision after decision
    min_stop_segments: int = 1
    hold_distance: float = 0.5  # m: this close to (or past) a stop point while the plan waits there: hold
    hold_brake: float = 3.0  # m/s2 of braking while holding
    envelope_decel: float = 4.0  # m/s2: brake at v^2 / 2d once the next stop needs more than this
    # lateral
    lookahead_min: float = 1.0  # m
    lookahead_time: float = 0.15  # s: lookahead grows with speed
    # limits (EgoVehicle's)
    acc_min: float = EgoVehicle.ACC_RANGE[0]
    acc_max: float = EgoVehicle.ACC_RANGE[1]
    max_steering: float = EgoVehicle.MAX_STEERING
    # geometry
    min_step: float = 0.05  # m: plan points closer than this to the previous one are the same place
    extrapolate: bool = True  # past the last plan point: keep the final velocity (False: stop there)
    extension: float = 60.0  # m of straight curve added past the last point (projection, lookahead)
    resolution: float = 0.25  # m between samples of the dense curve


def _stop_segments(slow: np.ndarray, min_run: int) -> np.ndarray:
    """The slow plan segments that are stops: those in a run of at least ``min_run``
    consecutive slow segments, or in the run that ends the plan."""
    if min_run <= 1:
        return slow
    out = np.zeros_like(slow)
    k, n = 0, len(slow)
    while k < n:
        if not slow[k]:
            k += 1
            continue
        j = k
        while j < n and slow[j]:
            j += 1
        if j - k >= min_run or j == n:
            out[k:j] = True
        k = j
    return out


def _pchip_slopes(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Fritsch-Carlson monotone derivatives at the knots (scipy's PCHIP rule)."""
    n = len(x)
    h = np.diff(x)
    delta = np.diff(y) / h
    m = np.zeros(n)
    if n == 2:
        m[:] = delta[0]
        return m
    for k in range(1, n - 1):
        d0, d1 = delta[k - 1], delta[k]
        if d0 * d1 <= 0:
            m[k] = 0.0
        else:
            w1, w2 = 2 * h[k] + h[k - 1], h[k] + 2 * h[k - 1]
            m[k] = (w1 + w2) / (w1 / d0 + w2 / d1)

    def end(h0, h1, d0, d1):
        d = ((2 * h0 + h1) * d0 - h0 * d1) / (h0 + h1)
        if np.sign(d) != np.sign(d0):
            return 0.0
        if np.sign(d0) != np.sign(d1) and abs(d) > abs(3 * d0):
            return 3 * d0
        return d

    m[0] = end(h[0], h[1], delta[0], delta[1])
    m[-1] = end(h[-1], h[-2], delta[-1], delta[-2])
    return m


def _spline_slopes(x: np.ndarray, y: np.ndarray, m0: float | None) -> np.ndarray:
    """Knot derivatives of the C2 cubic spline through (x, y): clamped to m0 at the
    start if given (else natural), to the three-point slope at the end."""
    n = len(x)
    if n == 2:
        d = (y[1] - y[0]) / (x[1] - x[0])
        return np.array([d if m0 is None else m0, d])
    h = np.diff(x)
    delta = np.diff(y) / h
    A = np.zeros((n, n))
    b = np.zeros(n)
    if m0 is None:
        A[0, 0], A[0, 1], b[0] = 2.0, 1.0, 3 * delta[0]
    else:
        A[0, 0], b[0] = 1.0, m0
    for k in range(1, n - 1):
        A[k, k - 1], A[k, k], A[k, k + 1] = h[k], 2 * (h[k - 1] + h[k]), h[k - 1]
        b[k] = 3 * (h[k] * delta[k - 1] + h[k - 1] * delta[k])
    # the end slope of the parabola through the last three knots (exact for constant
    # acceleration: a plan that brakes to rest at its end ends at rest)
    end = ((2 * h[-1] + h[-2]) * delta[-1] - h[-1] * delta[-2]) / (h[-1] + h[-2])
    A[-1, -1], b[-1] = 1.0, max(end, 0.0)
    return np.linalg.solve(A, b)


def _hyman_filter(x: np.ndarray, y: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Clip knot derivatives so that the cubic is monotone (non-decreasing) on every segment."""
    delta = np.diff(y) / np.diff(x)
    m = np.maximum(m, 0.0)
    lim = np.full(len(m), np.inf)
    lim[:-1] = np.minimum(lim[:-1], 3 * delta)
    lim[1:] = np.minimum(lim[1:], 3 * delta)
    return np.minimum(m, lim)


class Schedule:
    """Monotone cubic s(tau) through (tau_k, s_k): a C2 spline where it is monotone,
    clipped to monotone (Hyman) where it is not; s' and s'' analytic."""

    def __init__(self, tau: np.ndarray, s: np.ndarray, v0: float | None, extrapolate: bool, kind: str = "spline"):
        self.tau, self.s = tau, s
        if kind == "pchip":
            m = _pchip_slopes(tau, s)
            if v0 is not None:
                m[0] = v0
        else:
            m = _spline_slopes(tau, s, v0)
        self.m = _hyman_filter(tau, s, m)
        self.v_end = float(m[-1]) if extrapolate else 0.0

    def __call__(self, t: float) -> tuple[float, float, float]:
        """(s, s', s'') at time t; clamped before the start, extrapolated after the end."""
        tau, s, m = self.tau, self.s, self.m
        if t <= tau[0]:
            return float(s[0]), float(m[0]), 0.0
        if t >= tau[-1]:
            return float(s[-1] + self.v_end * (t - tau[-1])), self.v_end, 0.0
        k = int(np.searchsorted(tau, t, side="right") - 1)
        h = tau[k + 1] - tau[k]
        x = (t - tau[k]) / h
        p0, p1, m0, m1 = s[k], s[k + 1], m[k] * h, m[k + 1] * h
        h00, h10, h01, h11 = 2 * x**3 - 3 * x**2 + 1, x**3 - 2 * x**2 + x, -2 * x**3 + 3 * x**2, x**3 - x**2
        d00, d10, d01, d11 = 6 * x**2 - 6 * x, 3 * x**2 - 4 * x + 1, -6 * x**2 + 6 * x, 3 * x**2 - 2 * x
        e00, e10, e01, e11 = 12 * x - 6, 6 * x - 4, -12 * x + 6, 6 * x - 2
        val = h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1
        d1 = (d00 * p0 + d10 * m0 + d01 * p1 + d11 * m1) / h
        d2 = (e00 * p0 + e10 * m0 + e01 * p1 + e11 * m1) / h**2
        return float(val), float(d1), float(d2)


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-9)


def _hermite_curve(P: np.ndarray, u: np.ndarray, T: np.ndarray, res: float) -> tuple[np.ndarray, np.ndarray]:
    """Dense samples of the C1 cubic Hermite curve through P [J, 2] at parameters
    u [J] with unit tangents T [J, 2] -> (parameters [M], points [M, 2])."""
    us, pts = [u[:1]], [P[:1]]
    for j in range(len(P) - 1):
        h = u[j + 1] - u[j]
        n = max(int(np.ceil(h / res)), 1)
        x = np.arange(1, n + 1) / n
        h00, h10, h01, h11 = 2 * x**3 - 3 * x**2 + 1, x**3 - 2 * x**2 + x, -2 * x**3 + 3 * x**2, x**3 - x**2
        seg = h00[:, None] * P[j] + (h10 * h)[:, None] * T[j] + h01[:, None] * P[j + 1] + (h11 * h)[:, None] * T[j + 1]
        us.append(u[j] + x * h)
        pts.append(seg)
    return np.concatenate(us), np.vstack(pts)


class Tracker:
    """PID plan follower: ``set_plan`` at each decision, ``control`` every step."""

    def __init__(self, config: TrackerConfig | None = None):
        self.cfg = config or TrackerConfig()
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0
        self.plan_world: np.ndarray | None = None  # [n+1, 2] world frame, ego origin first
        self.plan_times: np.ndarray | None = None  # [n+1] s
        self.u_ego = 0.0
        self._pending_v0 = False
        self.last: dict = {}

    # -- the plan --------------------------------------------------------------------------
    def set_plan(self, plan: np.ndarray, position: np.ndarray, heading: float, t: float) -> None:
        """Take a plan ``[n, 2]`` (ego frame at time ``t``, points ``dt_plan`` apart,
        any n >= 1) from the ego at ``position``/``heading``."""
        cfg = self.cfg
        plan = np.asarray(plan, dtype=float)
        if plan.ndim != 2 or plan.shape[1] != 2 or len(plan) == 0:
            raise ValueError(f"plan must be [T, 2] ego-frame positions with T >= 1, got shape {plan.shape}")
        if not np.all(np.isfinite(plan)):
            raise ValueError(f"plan has non-finite values (NaN/inf) at rows {sorted(set(np.nonzero(~np.isfinite(plan))[0].tolist()))}")
        position = np.asarray(position, dtype=float)
        if not (np.all(np.isfinite(position)) and np.isfinite(heading) and np.isfinite(t)):
            raise ValueError(f"set_plan needs a finite position, heading and time, got {position}, {heading}, {t}")
        n = len(plan)
        P = np.vstack([position[None], ego_to_world(plan, position, heading)])  # [n+1, 2]
        self.plan_world = P
        self.plan_times = t + cfg.dt_plan * np.arange(n + 1)
        # chord length along the plan; points within min_step of the last distinct one stay there
        keep = [0]
        s = np.zeros(n + 1)
        for k in range(1, n + 1):
            d = float(np.linalg.norm(P[k] - P[keep[-1]]))
            if d > cfg.min_step:
                s[k] = s[keep[-1]] + d
                keep.append(k)
            else:
                s[k] = s[keep[-1]]
        self.s_knots = s
        # stops: plan segments slower than stop_speed (the car must be at rest there);
        # a final stop lasts forever unless extrapolation keeps moving
        seg = np.diff(s)
        ks = np.nonzero(_stop_segments(seg < cfg.stop_speed * cfg.dt_plan, int(cfg.min_stop_segments)))[0]
        self.stop_t0 = self.plan_times[ks]  # when the plan reaches the stop
        self.stop_t1 = self.plan_times[ks + 1].copy()  # when it leaves
        self.stop_u = s[ks + 1]
        if len(ks) and ks[-1] == n - 1:
            self.stop_t1[-1] = np.inf
        elif not cfg.extrapolate or self._schedule_end_speed(s) < cfg.stop_speed:
            # the plan ends at rest (or is not extrapolated): its last point is a stop
            self.stop_t0 = np.append(self.stop_t0, self.plan_times[-1])
            self.stop_t1 = np.append(self.stop_t1, np.inf)
            self.stop_u = np.append(self.stop_u, s[-1])
        self._build_geometry(P[keep], s[keep], heading)
        self._schedule = Schedule(self.plan_times, s, None, cfg.extrapolate, cfg.schedule)
        self._pending_v0 = True  # refine the start of the schedule with the car's speed at the first control
        self.u_ego = 0.0

    def _schedule_end_speed(self, s: np.ndarray) -> float:
        return Schedule(self.plan_times, s, None, True, self.cfg.schedule).v_end

    def _build_geometry(self, Pk: np.ndarray, uk: np.ndarray, heading: float) -> None:
        cfg = self.cfg
        h0 = np.array([np.cos(heading), np.sin(heading)])
        J = len(Pk)
        if J == 1:  # a plan that never leaves the origin: a straight stub along the heading
            T = np.array([h0, h0])
            Pk = np.vstack([Pk, Pk + 1e-3 * h0])
            uk = np.array([0.0, 1e-3])
            J = 2
        else:
            chords = _unit(np.diff(Pk, axis=0))
            hseg = np.diff(uk)
            T = np.zeros((J, 2))
            # start along the heading unless the plan first heads elsewhere (> 60 deg)
            T[0] = h0 if float(h0 @ chords[0]) > 0.5 else chords[0]
            for j in range(1, J - 1):
                # three-point (Bessel) tangent for uneven knots
                T[j] = _unit((chords[j - 1] * hseg[j] + chords[j] * hseg[j - 1]) / (hseg[j - 1] + hseg[j]))
            T[-1] = _unit(2 * chords[-1] - T[-2]) if J > 2 else chords[-1]
            if float(T[-1] @ chords[-1]) < 0.5:
                T[-1] = chords[-1]
        u, pts = _hermite_curve(Pk, uk, T, cfg.resolution)
        # straight extension past the end (extrapolation, projection, lookahead)
        ext = np.arange(1, int(cfg.extension) + 1, dtype=float)  # 1 m samples
        u = np.concatenate([u, uk[-1] + ext])
        pts = np.vstack([pts, Pk[-1] + ext[:, None] * T[-1]])
        self.curve_u, self.curve = u, pts
        seg = np.diff(pts, axis=0)
        self.curve_seglen = np.maximum(np.linalg.norm(seg, axis=1), 1e-9)
        self.curve_dir = seg / self.curve_seglen[:, None]
        self.u_end = float(uk[-1])

    def point_at(self, u) -> np.ndarray:
        """Curve point(s) at parameter u (chord length along the plan)."""
        u = np.asarray(u, dtype=float)
        return np.stack([np.interp(u, self.curve_u, self.curve[:, 0]), np.interp(u, self.curve_u, self.curve[:, 1])], axis=-1)

    def reference(self, t: float) -> tuple[np.ndarray, float, float]:
        """(position [2], speed, acceleration) of the plan at time t."""
        u, v, a = self._schedule(t)
        return self.point_at(u), v, a

    def _project(self, position: np.ndarray) -> float:
        """Parameter u of the curve point nearest ``position`` (searched near the last one)."""
        u, pts, d, L = self.curve_u, self.curve, self.curve_dir, self.curve_seglen
        i0 = max(int(np.searchsorted(u, self.u_ego - 5.0)) - 1, 0)
        i1 = min(int(np.searchsorted(u, self.u_ego + 25.0)) + 1, len(L))
        a = pts[i0:i1]
        ap = position[None, :] - a
        tt = np.clip(np.sum(ap * d[i0:i1], axis=1), 0.0, L[i0:i1])
        d2 = np.sum((ap - tt[:, None] * d[i0:i1]) ** 2, axis=1)
        j = int(np.argmin(d2))
        frac = tt[j] / L[i0 + j]
        return float(u[i0 + j] + frac * (u[i0 + j + 1] - u[i0 + j]))

    # -- control ---------------------------------------------------------------------------
    def control(self, ego, t: float) -> tuple[float, float]:
        """(acceleration m/s2, steering rad) for the ego at time t."""
        cfg = self.cfg
        if self.plan_world is None:
            return -cfg.hold_brake, 0.0  # no plan yet: hold
        pos = np.asarray(ego.position, dtype=float)
        v = float(ego.speed)
        if self._pending_v0:
            if abs(t - self.plan_times[0]) < 1e-6 and len(self.s_knots) > 1 and self.s_knots[1] > 0:
                self._schedule = Schedule(self.plan_times, self.s_knots, v, cfg.extrapolate, cfg.schedule)
            self._pending_v0 = False
        self.u_ego = self._project(pos)
        dt = float(getattr(getattr(ego, "road", None), "dt", None) or 0.1)  # control step

        # -- longitudinal
        s_ref, _, _ = self._schedule(t)
        _, v_ref, _ = self._schedule(t + cfg.preview)
        _, _, a_ref = self._schedule(t + dt)
        e_s = float(np.clip(s_ref - self.u_ego, -cfg.s_err_max, cfg.s_err_max))
        e_v = v_ref - v
        grade = 0.0
        rm = getattr(ego, "road_map", None)
        if cfg.grade_feedforward and rm is not None and not rm.flat:
            grade = rm.grade(pos, float(ego.heading))
        # the next stop of the plan not yet over: (reached at, left at, where)
        i_stop = int(np.searchsorted(self.stop_t1, t, side="right"))
        d_stop = float(self.stop_u[i_stop] - self.u_ego) if i_stop < len(self.stop_u) else np.inf
        if i_stop < len(self.stop_u) and t >= self.stop_t0[i_stop] - 1e-9 and d_stop < cfg.hold_distance and v_ref < cfg.stop_speed:
            # the plan waits here and we are there (or past it): brakes on, no creeping;
            # with the grade known, the brake also adds gravity on a downhill (speed is clamped at 0, no reversing)
            acc = -cfg.hold_brake - cfg.k_v * v + GRAVITY * min(grade, 0.0)
            self.integral = 0.0
            mode = "hold"
        else:
            acc = (a_ref if cfg.feedforward else 0.0) + cfg.k_v * e_v + cfg.k_s * e_s + cfg.k_i * self.integral + GRAVITY * grade
            mode = "track"
            if np.isfinite(d_stop):
                # stopping envelope: never run past a stop point the plan waits at
                d_eff = max(d_stop - 0.5 * v * dt, 0.05)
                a_env = -(v * v) / (2 * d_eff)
                if a_env < -cfg.envelope_decel and a_env < acc:
                    acc, mode = a_env, "envelope"
            saturated = (acc > cfg.acc_max and e_v > 0) or (acc < cfg.acc_min and e_v < 0)
            if not saturated and mode == "track":  # conditional integration (anti-windup)
                self.integral = float(np.clip(self.integral + e_v * dt, -cfg.i_max, cfg.i_max))
        acc = float(np.clip(acc, cfg.acc_min, cfg.acc_max))

        # -- lateral: pure pursuit from the direction of motion
        L = cfg.lookahead_min + cfg.lookahead_time * max(v, 0.0)
        target = self.point_at(self.u_ego + L)
        rel = target - pos
        ld = max(float(np.hypot(rel[0], rel[1])), 1.0)
        bearing = float(np.arctan2(rel[1], rel[0]))
        # the centre moves along heading + beta on an arc of curvature sin(beta) / (l/2);
        # the arc through the target: sin(beta) = (l / ld) sin(alpha0 - beta), solved in closed form
        alpha0 = wrap(bearing - float(ego.heading))
        g = ego.LENGTH / ld
        beta = float(np.arctan2(g * np.sin(alpha0), 1.0 + g * np.cos(alpha0)))
        beta = float(np.clip(beta, -1.2, 1.2))
        delta = float(np.arctan(2 * np.tan(beta)))
        steer = float(np.clip(delta, -cfg.max_steering, cfg.max_steering))
        self.last = {"mode": mode, "d_stop": d_stop, "t": t, "s_ref": s_ref, "u_ego": self.u_ego, "v_ref": v_ref, "a_ref": a_ref, "e_s": e_s, "target": target, "acc": acc, "steer": steer}
        return acc, steer
