"""Aggregation operators ⊕ over ensemble log-likelihoods, and the RIP objective.

Robust Imitative Planning (Filos et al., ICML 2020), Section 3.2-3.3. A plan
``y`` is scored by an ensemble of K imitation priors ``log q_k(y|x)``; the
operator ⊕ folds the K scores into one, and the goal likelihood is added:

    y* = argmax_y  ⊕_k log q_k(y|x) + log p(G|y)          # Eq. (generic-objective)

Operators (Table "methods"), with the PAPER's signs. The authors' public code
has WCM and BCM swapped; this module does not copy that:

    single  (alias dim)  log q_{k=member}           Deep Imitative Model (DIM)
    bcm                  max_k log q_k              best case model (optimistic)
    ma                   mean_k log q_k             Eq. (RIP-MA)
    wcm                  min_k log q_k              Eq. (RIP-WCM)
    cvar(alpha)          mean of the ceil(alpha*K) lowest log q_k
    mean_var(lambda)     mean_k log q_k - lambda * Var_k log q_k   (alias mv)

``ma`` is the MEAN over members. The paper's table writes ``sum_k log q_k``;
Eq. (RIP-MA) integrates against the posterior, which an ensemble of K equally
weighted members approximates by the mean. The two differ by the constant
factor 1/K, which changes no argmax but keeps ``ma`` on the same scale as the
other operators (so it can be added to ``log p(G|y)`` without reweighting the
goal term by K).

Every function takes numpy arrays or torch tensors and returns the same kind.
Torch paths use only differentiable ops (``amin``/``amax``/``sort``/
``logsumexp``), so a gradient planner can backpropagate through them.

Shapes: ``loglik  # [..., K, N]`` (K members on axis -2, N candidate plans on
axis -1, any leading batch dims); ``plans  # [..., N, T, 2]`` ego-frame
positions in metres; ``goals  # [..., G, 2]`` ego-frame goal waypoints.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..names import DEFAULT_GOAL, GOAL_LIKELIHOODS

__all__ = [
    "OPERATOR_NAMES",
    "Operator",
    "parse_operator",
    "aggregate",
    "variance",
    "goal_loglik",
    "objective",
    "select",
]

# Canonical operator names, and the aliases the parser accepts for them.
OPERATOR_NAMES: tuple[str, ...] = ("single", "bcm", "ma", "wcm", "cvar", "mean_var")
_ALIASES: dict[str, str] = {
    "single": "single",
    "dim": "single",
    "bcm": "bcm",
    "ma": "ma",
    "wcm": "wcm",
    "cvar": "cvar",
    "mean_var": "mean_var",
    "mv": "mean_var",
}
_VALID_HELP = "valid operators: single, dim, bcm, ma, wcm, cvar(alpha), mean_var(lambda), mv(lambda)"
_SPEC_RE = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_\-]*)\s*(?:\(\s*(.*?)\s*\))?\s*$")
# Tolerance for ceil(alpha * K): 0.7 * 10 is 7.000000000000001 in floats, which must mean 7.
_CEIL_EPS = 1e-9


# ----------------------------------------------------------------------------- backends


def _is_torch(x: Any) -> bool:
    """True when ``x`` is a torch tensor (without importing torch for numpy users)."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def _as_array(x: Any, like: Any = None) -> Any:
    """``x`` as a torch tensor when ``x`` or ``like`` is one (on ``like``'s device/dtype), else as numpy."""
    if _is_torch(x):
        return x
    if like is not None and _is_torch(like):
        import torch

        dtype = like.dtype if like.is_floating_point() else torch.get_default_dtype()
        return torch.as_tensor(np.asarray(x), dtype=dtype, device=like.device)
    arr = np.asarray(x)
    if not np.issubdtype(arr.dtype, np.floating):
        arr = arr.astype(np.float64)
    return arr


def _check_loglik(loglik: Any) -> Any:
    loglik = _as_array(loglik)
    if loglik.ndim < 2:
        raise ValueError(f"loglik must have shape [..., K, N], got shape {tuple(loglik.shape)}")
    if loglik.shape[-2] < 1:
        raise ValueError("loglik has K=0 ensemble members")
    return loglik


def _mean_k(x: Any) -> Any:
    return x.mean(dim=-2) if _is_torch(x) else x.mean(axis=-2)


def _var_k(x: Any) -> Any:
    # population variance (ddof=0) over the members axis
    if _is_torch(x):
        return x.var(dim=-2, correction=0)
    return x.var(axis=-2)


def _logsumexp(x: Any, axis: int) -> Any:
    if _is_torch(x):
        import torch

        return torch.logsumexp(x, dim=axis)
    m = np.max(x, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        out = np.log(np.sum(np.exp(x - m), axis=axis, keepdims=True)) + m
    return np.squeeze(out, axis=axis)


# ----------------------------------------------------------------------------- operators


def _fmt(x: float) -> str:
    """Shortest float text that round-trips exactly (``0.4``, ``1``, ``0.3333333333333333``)."""
    short = f"{x:g}"
    return short if float(short) == x else repr(float(x))


@dataclass(frozen=True)
class Operator:
    """One aggregation operator ⊕ (Table "methods"), with its parameter.

    Fields:
        name:   canonical name, one of ``OPERATOR_NAMES``.
        alpha:  CVaR level in (0, 1]; only for ``cvar`` (required there).
        lam:    mean-variance weight, >= 0; only for ``mean_var`` (required there).
        member: which ensemble member ``single`` (DIM) uses; default 0.

    ``op(loglik)`` with ``loglik  # [..., K, N]`` returns ``[..., N]``.
    ``str(op)`` is the canonical spec (``"wcm"``, ``"cvar(0.4)"``,
    ``"mean_var(0.5)"``, ``"single"`` or ``"single(2)"``), and
    ``Operator.from_string(str(op)) == op``.
    """

    name: str
    alpha: float | None = None
    lam: float | None = None
    member: int = 0

    def __post_init__(self) -> None:
        name = _ALIASES.get(str(self.name).strip().lower())
        if name is None:
            raise ValueError(f"unknown operator {self.name!r}; {_VALID_HELP}")
        object.__setattr__(self, "name", name)
        if name == "cvar":
            if self.alpha is None:
                raise ValueError("cvar needs alpha in (0, 1], e.g. 'cvar(0.4)'")
            alpha = float(self.alpha)
            if not (0.0 < alpha <= 1.0):
                raise ValueError(f"cvar alpha must be in (0, 1], got {alpha}")
            object.__setattr__(self, "alpha", alpha)
        elif self.alpha is not None:
            raise ValueError(f"alpha applies only to cvar, not {name}")
        if name == "mean_var":
            if self.lam is None:
                raise ValueError("mean_var needs lambda >= 0, e.g. 'mean_var(0.5)'")
            lam = float(self.lam)
            if not (lam >= 0.0 and math.isfinite(lam)):
                raise ValueError(f"mean_var lambda must be finite and >= 0, got {lam}")
            object.__setattr__(self, "lam", lam)
        elif self.lam is not None:
            raise ValueError(f"lam applies only to mean_var, not {name}")
        member = self.member
        if isinstance(member, float) and member.is_integer():
            member = int(member)
        if isinstance(member, bool) or not isinstance(member, (int, np.integer)) or member < 0:
            raise ValueError(f"member must be an integer >= 0, got {self.member!r}")
        if member != 0 and name != "single":
            raise ValueError(f"member applies only to single, not {name}")
        object.__setattr__(self, "member", int(member))

    @classmethod
    def from_string(cls, spec: str, **params: Any) -> "Operator":
        """Parse ``"wcm"``, ``"cvar(0.4)"``, ``"mv(lambda=1)"`` ...; see ``parse_operator``."""
        return parse_operator(spec, **params)

    def __str__(self) -> str:
        if self.name == "cvar":
            return f"cvar({_fmt(self.alpha)})"
        if self.name == "mean_var":
            return f"mean_var({_fmt(self.lam)})"
        if self.name == "single" and self.member != 0:
            return f"single({self.member})"
        return self.name

    def __call__(self, loglik: Any) -> Any:
        """⊕_k over ``loglik  # [..., K, N]`` -> ``[..., N]`` (numpy or torch, as given)."""
        x = _check_loglik(loglik)
        K = x.shape[-2]
        t = _is_torch(x)
        if self.name == "single":
            # Deep Imitative Model: one point estimate theta_k (Table "methods", "Imitative Models")
            if self.member >= K:
                raise ValueError(f"single(member={self.member}) but loglik has only K={K} members")
            return x[..., self.member, :]
        if self.name == "bcm":
            # RIP-BCM, optimistic: max_k log q_k (Table "methods")
            return x.amax(dim=-2) if t else x.max(axis=-2)
        if self.name == "ma":
            # Eq. (RIP-MA): posterior expectation of log q, the ensemble mean (table's sum / K)
            return _mean_k(x)
        if self.name == "wcm":
            # Eq. (RIP-WCM): min_k log q_k, the most pessimistic member
            return x.amin(dim=-2) if t else x.min(axis=-2)
        if self.name == "cvar":
            # CVaR_alpha (Sec. 3.3): mean of the m = ceil(alpha*K) lowest members
            m = min(K, max(1, math.ceil(self.alpha * K - _CEIL_EPS)))
            if t:
                lowest = x.sort(dim=-2).values[..., :m, :]
                return lowest.mean(dim=-2)
            return np.sort(x, axis=-2)[..., :m, :].mean(axis=-2)
        if self.name == "mean_var":
            # mean-variance (Sec. 3.3): mean_k log q_k - lambda * u(y), u from Eq. (var)
            return _mean_k(x) - self.lam * _var_k(x)
        raise AssertionError(self.name)  # unreachable: __post_init__ validates name


def parse_operator(spec: "str | Operator", **params: Any) -> Operator:
    """Parse an operator spec into an ``Operator``.

    Accepted (case-insensitive, spaces ignored): ``single``, ``dim`` (alias of
    single), ``single(k)``, ``bcm``, ``ma``, ``wcm``, ``cvar(alpha)``,
    ``mean_var(lambda)``, ``mv(lambda)``; arguments may also be named:
    ``cvar(alpha=0.4)``, ``mv(lambda=0.5)`` / ``mv(lam=0.5)``,
    ``single(member=2)``. Keyword ``params`` (``alpha=``, ``lam=``/``lambda_=``,
    ``member=``) fill in or override the string's value, so
    ``parse_operator("cvar", alpha=0.4) == parse_operator("cvar(0.4)")``.
    An ``Operator`` passes through (with ``params`` applied).

    Raises ``ValueError`` (one line, listing valid names) on anything else.
    """
    if "lambda_" in params:
        params["lam"] = params.pop("lambda_")
    unknown = set(params) - {"alpha", "lam", "member"}
    if unknown:
        raise ValueError(f"unknown operator parameter(s) {sorted(unknown)}; use alpha, lam or member")
    if isinstance(spec, Operator):
        return dataclasses.replace(spec, **params) if params else spec
    if not isinstance(spec, str):
        raise ValueError(f"operator must be a string or Operator, got {type(spec).__name__}; {_VALID_HELP}")
    m = _SPEC_RE.match(spec)
    if m is None:
        raise ValueError(f"cannot parse operator {spec!r}; {_VALID_HELP}")
    raw_name, raw_args = m.group(1).lower().replace("-", "_"), m.group(2)
    name = _ALIASES.get(raw_name)
    if name is None:
        raise ValueError(f"unknown operator {spec!r}; {_VALID_HELP}")
    field = {"cvar": "alpha", "mean_var": "lam", "single": "member"}.get(name)
    kwargs: dict[str, Any] = {}
    if raw_args is not None and raw_args != "":
        if field is None:
            raise ValueError(f"operator {name!r} takes no argument, got {spec!r}; {_VALID_HELP}")
        if "," in raw_args:
            raise ValueError(f"operator {name!r} takes one argument, got {spec!r}; {_VALID_HELP}")
        key, sep, value = raw_args.partition("=")
        if sep:
            key = key.strip().lower()
            key = {"lambda": "lam", "lambda_": "lam"}.get(key, key)
            if key != field:
                raise ValueError(f"operator {name!r} takes {field}=..., got {spec!r}; {_VALID_HELP}")
        else:
            value = key
        try:
            num = float(value)
        except ValueError:
            raise ValueError(f"bad number {value.strip()!r} in operator {spec!r}; {_VALID_HELP}") from None
        if field == "member":
            if not num.is_integer():
                raise ValueError(f"single(member) needs an integer, got {spec!r}; {_VALID_HELP}")
            kwargs[field] = int(num)
        else:
            kwargs[field] = num
    kwargs.update(params)
    return Operator(name, **kwargs)


def aggregate(loglik: Any, operator: "str | Operator" = "wcm", **params: Any) -> Any:
    """Apply the aggregation operator ⊕ over ensemble members.

    Args:
        loglik: ``[..., K, N]`` log q_k(y_n|x), K members on axis -2 (numpy or torch).
        operator: an ``Operator`` or a spec string (``"wcm"``, ``"cvar(0.4)"``, ...).
        **params: ``alpha=`` (cvar), ``lam=`` (mean_var), ``member=`` (single),
            filling in or overriding the spec's value: ``aggregate(x, "cvar", alpha=0.4)``.

    Returns:
        ``[..., N]`` aggregated log-likelihood, same array kind as ``loglik``;
        differentiable for torch.
    """
    return parse_operator(operator, **params)(loglik)


def variance(loglik: Any) -> Any:
    """Epistemic uncertainty u(y) = Var_k log q_k(y|x), Eq. (var).

    POPULATION variance over the K members (ddof=0, i.e. divide by K, as
    ``np.var``), the variance of the empirical (ensemble) posterior; it is 0
    for K=1. ``loglik  # [..., K, N]`` -> ``[..., N]``; numpy or torch
    (differentiable).
    """
    return _var_k(_check_loglik(loglik))


# ----------------------------------------------------------------------------- goal likelihood


def _goal_inputs(plans: Any, epsilon: Any, *others: Any) -> tuple[Any, Any]:
    """Checked goal-likelihood inputs: ``plans [..., N, T>=1, 2]`` as an array (torch if
    any of plans/others is) and a finite ``epsilon > 0``; ValueError naming what is wrong."""
    if not _is_torch(epsilon):
        epsilon = float(epsilon)
        if not (epsilon > 0.0 and math.isfinite(epsilon)):
            raise ValueError(f"epsilon must be a finite number > 0, got {epsilon}")
    like = next((a for a in (plans, *others) if _is_torch(a)), None)
    plans = _as_array(plans, like)
    if plans.ndim < 3 or plans.shape[-1] != 2:
        raise ValueError(f"plans must have shape [..., N, T, 2], got {tuple(plans.shape)}")
    if plans.shape[-2] < 1:
        raise ValueError("plans have T=0 steps")
    return plans, epsilon


def goal_loglik(plans: Any, goals: Any, epsilon: float, weights: Any = None) -> Any:
    """Goal likelihood log p(G|y) of Eq. (generic-objective).

    A Gaussian on the plan's FINAL position, N(y_T; g, eps^2 I) in 2-D, as a
    mixture over the G next route goals:

        log p(G|y) = logsumexp_g [ log w_g - |y_T - g|^2 / (2 eps^2) - log(2 pi eps^2) ]

    Args:
        plans:   ``[..., N, T, 2]`` ego-frame positions in metres.
        goals:   ``[..., G, 2]`` ego-frame goal waypoints (leading dims broadcast
                 against ``plans``'s, e.g. ``[B, G, 2]`` with ``[B, N, T, 2]``,
                 or ``[G, 2]`` shared by every batch row). ``None`` or G=0: no
                 goal, the term is 0 (returns zeros ``[..., N]``).
        epsilon: tolerance eps > 0 in metres (Gaussian standard deviation).
        weights: ``[G]`` or ``[..., G]`` non-negative mixture weights; normalised
                 to sum to 1 over G; default uniform (1/G).

    Returns:
        ``[..., N]`` log-density (nats), numpy or torch (torch if either input is),
        differentiable with respect to ``plans`` (and ``goals``) for torch.
    """
    plans, epsilon = _goal_inputs(plans, epsilon, goals, weights)
    t = _is_torch(plans)
    y_T = plans[..., -1, :]  # [..., N, 2] final positions
    if goals is None:
        goals = np.zeros((0, 2))
    goals = _as_array(goals, plans)
    if goals.ndim < 2 or goals.shape[-1] != 2:
        raise ValueError(f"goals must have shape [..., G, 2], got {tuple(goals.shape)}")
    G = goals.shape[-2]
    if G == 0:
        # no goal given (cf. the paper's nuScenes runs): log p(G|y) contributes nothing
        if t:
            import torch

            return torch.zeros_like(y_T[..., 0])
        return np.zeros(y_T.shape[:-1], dtype=y_T.dtype)
    diff = y_T[..., :, None, :] - goals[..., None, :, :]  # [..., N, G, 2]
    d2 = (diff * diff).sum(-1)  # [..., N, G]
    log_eps = epsilon.log() if _is_torch(epsilon) else math.log(epsilon)
    # Eq. (generic-objective): log N(y_T; g, eps^2 I) for D=2
    log_n = -0.5 * d2 / (epsilon * epsilon) - math.log(2.0 * math.pi) - 2.0 * log_eps
    if weights is None:
        log_w = -math.log(G)
    else:
        w = _as_array(weights, plans)
        if w.shape[-1] != G:
            raise ValueError(f"weights must have shape [..., G] with G={G}, got {tuple(w.shape)}")
        if not t and (np.any(w < 0) or np.any(w.sum(-1) <= 0)):
            raise ValueError("weights must be non-negative with a positive sum")
        if t:
            log_w = (w / w.sum(-1, keepdim=True)).log()[..., None, :]  # [..., 1, G]
        else:
            with np.errstate(divide="ignore"):
                log_w = np.log(w / w.sum(-1, keepdims=True))[..., None, :]  # [..., 1, G]
    return _logsumexp(log_n + log_w, axis=-1)


def polyline_distance(points: Any, polyline: Any) -> Any:
    """Distance of each point to a polyline: ``points [..., P, 2]``, ``polyline [..., V, 2]``
    (V >= 1 vertices; leading dims broadcast) -> ``[..., P]`` metres (numpy or torch,
    differentiable almost everywhere for torch)."""
    t = _is_torch(points) or _is_torch(polyline)
    like = points if _is_torch(points) else (polyline if t else None)
    points = _as_array(points, like)
    polyline = _as_array(polyline, points)
    a = polyline[..., :-1, :]  # [..., S, 2] segment starts
    b = polyline[..., 1:, :]
    if a.shape[-2] == 0:  # one vertex: distance to a point
        d = points - polyline[..., :1, :]
        d2 = (d * d).sum(-1)
    else:
        ab = b - a  # [..., S, 2]
        ab2 = (ab * ab).sum(-1)  # [..., S]
        ap = points[..., :, None, :] - a[..., None, :, :]  # [..., P, S, 2]
        if t:
            h = ((ap * ab[..., None, :, :]).sum(-1) / ab2.clamp_min(1e-9)[..., None, :]).clamp(0.0, 1.0)
        else:
            h = np.clip((ap * ab[..., None, :, :]).sum(-1) / np.maximum(ab2, 1e-9)[..., None, :], 0.0, 1.0)
        e = ap - h[..., None] * ab[..., None, :, :]  # [..., P, S, 2]
        d2s = (e * e).sum(-1)  # [..., P, S]
        d2 = d2s.min(-1).values if t else d2s.min(-1)
    if t:
        import torch

        return torch.sqrt(d2 + 1e-12)
    return np.sqrt(d2)


def route_loglik(plans: Any, goals: Any, epsilon: float, reach: float | None = 8.0) -> Any:
    """Route goal likelihood log p(G|y): every plan position near the route, the end
    drawn toward the furthest goal.

    DIM's line-segment goal likelihood (Rhinehart et al., ICLR 2020) extended from the
    final position to the whole plan: the route polyline R runs from the ego (the origin
    of the ego frame) through the G next route goals g_1..g_G, and

        log p(G|y) = sum_t log N(d(y_t, R); 0, eps^2)  +  log N(y_T; g_G, reach^2 I)  (+ const)

    with d the distance to the polyline. The first term keeps every step on the route
    (a plan that cuts a corner pays for each step off it, not only for its end point)
    without tying the plan's length to the goal spacing; the second, a wide Gaussian
    around the furthest goal (the paper's final-position goal with tolerance ``reach``),
    gives progress: measured on Town, maximising the imitation prior alone settles on
    slow plans (mean speed 1.6-3.5 m/s against the autopilot's ~7), with reach 8 m the
    planner drives at 5-6 m/s and still stops for traffic. ``reach=None`` or 0 drops it.

    Args:
        plans: ``[..., N, T, 2]`` ego-frame positions (m).
        goals: ``[..., G, 2]`` route goals (ego frame); ``None``/G=0: zeros ``[..., N]``.
        epsilon: tolerance eps > 0 (m) of the route corridor.
        reach: tolerance (m) of the pull toward the furthest goal.
    Returns: ``[..., N]`` (numpy or torch, differentiable for torch).
    """
    plans, epsilon = _goal_inputs(plans, epsilon, goals)
    t = _is_torch(plans)
    if goals is None or np.shape(goals)[-2] == 0:
        z = plans[..., 0, 0]
        return z * 0 if t else np.zeros(z.shape, dtype=plans.dtype)
    goals = _as_array(goals, plans)
    origin = goals[..., :1, :] * 0  # [..., 1, 2] the ego
    if t:
        import torch

        poly = torch.cat([origin, goals], -2)  # [..., G+1, 2]
    else:
        poly = np.concatenate([origin, goals], -2)
    shape = plans.shape  # [..., N, T, 2]
    flat = plans.reshape(*shape[:-3], shape[-3] * shape[-2], 2)  # [..., N*T, 2]
    d = polyline_distance(flat, poly).reshape(*shape[:-1])  # [..., N, T]
    log_eps = epsilon.log() if _is_torch(epsilon) else math.log(epsilon)
    log_n = -0.5 * d * d / (epsilon * epsilon) - 0.5 * math.log(2.0 * math.pi) - log_eps
    out = log_n.sum(-1)
    if reach is not None and reach > 0:
        far = goals[..., -1:, :]  # [..., 1, 2]
        dT = plans[..., -1, :] - far  # [..., N, 2]
        out = out - 0.5 * (dT * dT).sum(-1) / (reach * reach)
    return out


#: the progress tolerance (m) of each goal likelihood when none is given
DEFAULT_REACH = {"lane": 16.0, "route": 8.0, "points": None}


def planner_reach(planner: Any, kind: str) -> float | None:
    """The progress tolerance a planner's goal term uses: its own ``reach``, else the
    kind's default (``DEFAULT_REACH``)."""
    return planner.reach if planner.reach is not None else DEFAULT_REACH.get(kind)


def goal_term(plans: Any, goals: Any, epsilon: float, kind: str = DEFAULT_GOAL, reach: float | None = None, corridor: Any = None, half_width: float | None = None) -> Any:
    """log p(G|y) of the chosen kind, ``[..., N]``:

    - ``lane``: ``corridor.lane_loglik``, a flat corridor around the centre line
      of the route's lanes plus a one-sided progress term. ``corridor`` is the decision's
      ``corridor.Corridor`` (from the road network); without one, the chords through
      ``goals`` stand in (``corridor.goals_corridor``). ``half_width`` its flat half width.
    - ``route``: ``route_loglik`` (a Gaussian tube around the chords through the goals,
      end pulled toward the furthest goal).
    - ``points``: ``goal_loglik``, the paper's end-point Gaussian on the route goals.

    ``reach`` None: the kind's default (``DEFAULT_REACH``); 0: no progress term."""
    if kind not in GOAL_LIKELIHOODS:
        raise ValueError(f"unknown goal likelihood {kind!r}; valid: {', '.join(GOAL_LIKELIHOODS)}")
    if reach is None:
        reach = DEFAULT_REACH[kind]
    if kind == "lane":
        from .corridor import LANE_HALF_WIDTH, goals_corridor, lane_loglik

        c = corridor if corridor is not None else goals_corridor(goals)
        if c is None:
            return route_loglik(plans, None, epsilon)  # no goal: zeros
        return lane_loglik(plans, c, epsilon, LANE_HALF_WIDTH if half_width is None else half_width, reach)
    if kind == "route":
        return route_loglik(plans, goals, epsilon, reach)
    return goal_loglik(plans, goals, epsilon)


# ----------------------------------------------------------------------------- objective


def objective(
    loglik: Any,
    plans: Any,
    goals: Any,
    operator: "str | Operator",
    epsilon: float,
    weights: Any = None,
) -> Any:
    """RIP score s(y) = ⊕_k log q_k(y|x) + log p(G|y), Eq. (generic-objective).

    Args:
        loglik:  ``[..., K, N]`` imitation priors of the N candidate plans.
        plans:   ``[..., N, T, 2]`` the candidates (ego frame, metres).
        goals:   ``[..., G, 2]`` route goals, or ``None``/G=0 for no goal term.
        operator: ``Operator`` or spec string (``"wcm"``, ``"cvar(0.4)"``, ...).
        epsilon: goal tolerance eps > 0 (metres).
        weights: optional goal mixture weights ``[..., G]``.

    Returns:
        ``[..., N]`` score (numpy or torch; differentiable for torch).
    """
    agg = aggregate(loglik, operator)
    goal = goal_loglik(plans, goals, epsilon, weights)
    if _is_torch(agg) != _is_torch(goal):
        agg = _as_array(agg, goal)
        goal = _as_array(goal, agg)
    if tuple(agg.shape[-1:]) != tuple(goal.shape[-1:]):
        raise ValueError(f"loglik has N={agg.shape[-1]} plans but plans has N={goal.shape[-1]}")
    return agg + goal


def select(
    loglik: Any,
    plans: Any,
    goals: Any,
    operator: "str | Operator",
    epsilon: float,
    weights: Any = None,
) -> tuple[Any, Any]:
    """The RIP plan y* = argmax_n s(y_n), Eq. (generic-objective), over N candidates.

    Same arguments as ``objective``. Returns ``(index, score)`` with
    ``score  # [..., N]`` from ``objective`` and ``index`` the argmax over N: a
    Python ``int`` when unbatched, else an integer array/tensor ``[...]``.
    Ties go to the lowest index; NaN scores are never chosen (treated as -inf;
    if every score is NaN or -inf, index 0).
    """
    score = objective(loglik, plans, goals, operator, epsilon, weights)
    if _is_torch(score):
        import torch

        s = score.detach()
        s = torch.where(torch.isnan(s), torch.full_like(s, -math.inf), s)
        idx = s.argmax(dim=-1)
        return (int(idx.item()) if idx.ndim == 0 else idx), score
    s = np.where(np.isnan(score), -np.inf, score)
    idx = np.argmax(s, axis=-1)
    return (int(idx) if np.ndim(idx) == 0 else idx), score
