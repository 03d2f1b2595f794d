"""The gradient planner's torch loop without the autograd engine: closed-form gradients.

``GradientPlanner.optimise`` (``rip_core.plan.planners``) maximises

    s(y) = ⊕_k log q_k(y|x) + w_G log p(G|y)                 # Eq. (generic-objective)

in one torch Adam loop (``planners._adam_loop``). Its reference iterate takes the
gradient through ``torch.autograd`` and steps ``torch.optim.Adam`` (``fast="autograd"``);
``ClosedFormAscent`` here gives the same iterates with every gradient written out, for an
``EnsembleImitativeModel`` context of one observation (``fast="torch"``):

- the fused ensemble decoder's forward and its hand-written backward called directly
  (``model.fused_decoder``: a ``rip_core.learn.gru_kernel.FusedDecoder``), on one
  workspace kept for the whole decision, asking only for d/dy;
- the operator's gradient d⊕/d log q_k in closed form (``operator_grad``):
  ``single`` a one-hot on its member, ``wcm`` / ``bcm`` a one-hot on the argmin /
  argmax member (ties shared evenly, as autograd's ``amin`` / ``amax`` do), ``ma``
  1/K, ``cvar(alpha)`` 1/m on the m = ceil(alpha K) lowest members, ``mean_var(lambda)``
  1/K - 2 lambda (log q_k - mean) / K;
- the goal term's value and gradient together (``GOAL_GRADIENTS``, one closed form for
  each of ``rip_core.names.GOAL_LIKELIHOODS``): ``lane`` (``corridor.lane_value_and_grad``),
  ``route`` (-e / eps^2 for the offset e of each point from its nearest route segment,
  and -(y_T - g_G) / reach^2 on the end point), ``points`` (softmax-weighted
  -(y_T - g) / eps^2);
- Adam updated in place with ``torch.optim.Adam``'s single-tensor arithmetic (same
  operations in the same order);
- everything under ``torch.inference_mode`` (no version counters, no autograd keys).

The iterates, the best-iterate rule and the returned values are the reference's; the
two differ by float rounding in the gradients only (tests/test_fastpath.py checks that
both choose the same plans on recorded Town scenes for every operator). The numba loop
(``rip_core.plan.fast_numba``) compiles the same iterations.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import torch

from .aggregate import Operator, planner_reach

Tensor = torch.Tensor

__all__ = ["fast_supported", "ClosedFormAscent", "operator_grad", "operator_value_grad", "GOAL_GRADIENTS"]

_LOG_2PI = math.log(2.0 * math.pi)


# ----------------------------------------------------------------------------- the decoder


def fast_supported(model: Any, ctx: Any) -> bool:
    """True when ``ctx`` is an ``EnsembleImitativeModel`` context of ONE observation
    (the fused decoder's B = 1 layout); anything else takes the reference path."""
    from ..learn.models import EnsembleImitativeModel, ImitativeContext

    return (
        isinstance(model, EnsembleImitativeModel)
        and isinstance(ctx, ImitativeContext)
        and ctx.gi is not None
        and ctx.gi.dim() == 3
        and ctx.gi.shape[1] == 1
    )


# ----------------------------------------------------------------------------- operators


def operator_grad(op: Operator, ll: Tensor) -> Tensor:
    """d⊕/d log q_k in closed form: ``ll [K, N]`` -> ``[K, N]`` (see the module docstring)."""
    return operator_value_grad(op, ll)[1]


def operator_value_grad(op: Operator, ll: Tensor) -> tuple[Tensor, Tensor]:
    """``(op(ll) [N], d op / d ll [K, N])``, sharing the reduction where they can."""
    K = ll.shape[0]
    name = op.name
    if name in ("wcm", "bcm"):
        ext = ll.amin(dim=0) if name == "wcm" else ll.amax(dim=0)
        mask = (ll == ext).to(ll.dtype)  # ties share the gradient evenly, as autograd's amin/amax
        return ext, mask.div_(mask.sum(dim=0))
    if name == "single":
        g = torch.zeros_like(ll)
        g[op.member] = 1.0
        return op(ll), g
    if name == "ma":
        return op(ll), torch.full_like(ll, 1.0 / K)
    if name == "cvar":
        m = min(K, max(1, math.ceil(op.alpha * K - 1e-9)))  # aggregate._CEIL_EPS
        idx = ll.sort(dim=0).indices[:m]  # the same sort as Operator.__call__
        return op(ll), torch.zeros_like(ll).scatter_(0, idx, 1.0 / m)
    if name == "mean_var":
        dev = ll - ll.mean(dim=0)
        return op(ll), torch.add(torch.full_like(ll, 1.0 / K), dev, alpha=-2.0 * op.lam / K)
    raise ValueError(f"no closed-form gradient for operator {op}")


# ----------------------------------------------------------------------------- goal terms


class _Goal:
    """What a goal gradient needs: the goals ``[G, 2]``, eps, the progress tolerance
    ``reach`` (already resolved: None = the kind's default, ``aggregate.DEFAULT_REACH``),
    the decision's ``corridor`` and ``half_width`` (lane goal), and a per-decision cache."""

    __slots__ = ("goals", "epsilon", "reach", "corridor", "half_width", "cache")

    def __init__(self, goals: Tensor, epsilon: float, reach: float | None, corridor: Any = None, half_width: float | None = None) -> None:
        self.goals, self.epsilon, self.reach, self.cache = goals, float(epsilon), reach, {}
        self.corridor, self.half_width = corridor, half_width


def route_value_grad(y: Tensor, g: _Goal) -> tuple[Tensor, Tensor]:
    """``aggregate.route_loglik`` and its gradient in y, in fewer operations than the
    reference (the constant terms summed over T first, the projection fused): the same
    value up to float rounding. ``y [N, T, 2]`` -> ``(value [N], grad [N, T, 2])``."""
    eps, reach = g.epsilon, g.reach
    c = g.cache
    N, T, _ = y.shape
    if "a" not in c:
        goals = g.goals
        poly = torch.cat([goals[:1] * 0, goals], 0)  # [G+1, 2]: the ego, then the goals
        a = poly[:-1]
        ab = poly[1:] - a  # [S, 2]
        c["a"], c["ab"], c["inv_ab2"] = a, ab, 1.0 / (ab * ab).sum(-1).clamp_min(1e-9)
        c["far"] = goals[-1:]
        # sum_t log N(d_t; 0, eps^2) = -sum_t (d_t^2 + 1e-12) / (2 eps^2) - T (log(2 pi) / 2 + log eps)
        c["const"] = -T * (0.5 * _LOG_2PI + math.log(eps) + 0.5e-12 / (eps * eps))
    ap = y.reshape(N * T, 1, 2) - c["a"]  # [P, S, 2]
    ab = c["ab"]
    h = (ap * ab).sum(-1).mul_(c["inv_ab2"]).clamp_(0.0, 1.0)
    e = torch.addcmul(ap, h[..., None], ab, value=-1.0)  # offset of the point from segment s
    d2s, idx = (e * e).sum(-1).min(-1)  # nearest segment of every point
    out = torch.add(c["const"], d2s.view(N, T).sum(-1), alpha=-0.5 / (eps * eps))
    # d/dp of -|e|^2 / (2 eps^2) is -e / eps^2 (e is orthogonal to its segment, or h is clamped)
    grad = e.gather(1, idx.view(-1, 1, 1).expand(-1, 1, 2)).view(N, T, 2).mul_(-1.0 / (eps * eps))
    if reach is not None and reach > 0:
        dT = y[:, -1, :] - c["far"]
        out.add_((dT * dT).sum(-1), alpha=-0.5 / (reach * reach))
        grad[:, -1, :].add_(dT, alpha=-1.0 / (reach * reach))
    return out, grad


def points_value_grad(y: Tensor, g: _Goal) -> tuple[Tensor, Tensor]:
    """``aggregate.goal_loglik`` (uniform weights) and its gradient in y (softmax-weighted
    -(y_T - g) / eps^2 on the end point)."""
    eps = g.epsilon
    goals = g.goals
    G = goals.shape[0]
    diff = y[:, -1, None, :] - goals[None]  # [N, G, 2]
    d2 = (diff * diff).sum(-1)
    log_n = -0.5 * d2 / (eps * eps) - math.log(2.0 * math.pi) - 2.0 * math.log(eps)
    z = log_n + (-math.log(G))
    out = torch.logsumexp(z, dim=-1)
    w = torch.softmax(z, dim=-1)  # [N, G]
    grad = torch.zeros_like(y)
    grad[:, -1, :] = (w[..., None] * diff).sum(1) * (-1.0 / (eps * eps))
    return out, grad


def lane_value_grad(y: Tensor, g: _Goal) -> tuple[Tensor, Tensor]:
    """``corridor.lane_loglik`` and its gradient in y: ``corridor.lane_value_and_grad`` on
    the decision's corridor (or the chords through the goals without one), its segment
    constants (``corridor.lane_constants``) made once per decision."""
    from .corridor import LANE_HALF_WIDTH, goals_corridor, lane_constants, lane_value_and_grad

    c = g.cache
    if "lane" not in c:
        corr = g.corridor if g.corridor is not None else goals_corridor(g.goals.cpu().numpy())
        c["lane"] = lane_constants(corr, like=y)
        c["half_width"] = LANE_HALF_WIDTH if g.half_width is None else float(g.half_width)
    return lane_value_and_grad(y, None, g.epsilon, c["half_width"], g.reach, constants=c["lane"])


#: goal likelihood -> ``(y [N,T,2], goal) -> (value [N], d value / dy [N,T,2])``, one for
#: each of ``rip_core.names.GOAL_LIKELIHOODS``
GOAL_GRADIENTS: dict[str, Callable[[Tensor, _Goal], tuple[Tensor, Tensor]]] = {
    "lane": lane_value_grad,
    "route": route_value_grad,
    "points": points_value_grad,
}


# ----------------------------------------------------------------------------- Adam


class _Adam:
    """``torch.optim.Adam`` (defaults: betas 0.9, 0.999, eps 1e-8, no weight decay) on one
    tensor, in place, with the single-tensor implementation's operations."""

    def __init__(self, p: Tensor, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
        self.lr, (self.b1, self.b2), self.eps = float(lr), betas, eps
        self.m = torch.zeros_like(p)
        self.v = torch.zeros_like(p)
        self.step = 0

    def ascend(self, p: Tensor, grad: Tensor) -> None:
        """One step UP ``grad`` (d s/dy): Adam on -s, with the sign folded into the update
        (the moments of -g are -m and v; float negation is exact)."""
        self.step += 1
        step = float(self.step)
        self.m.lerp_(grad, 1 - self.b1)
        self.v.mul_(self.b2).addcmul_(grad, grad, value=1 - self.b2)
        bias_correction1 = 1 - self.b1**step
        bias_correction2 = 1 - self.b2**step
        step_size = self.lr / bias_correction1
        denom = self.v.sqrt().div_(bias_correction2**0.5).add_(self.eps)
        p.addcdiv_(self.m, denom, value=step_size)


# ----------------------------------------------------------------------------- the loop


class ClosedFormAscent:
    """The torch loop's iterate with closed-form gradients (see the module docstring), for
    ``planners._adam_loop``: ``evaluate(last) -> (y, log q [K, N], objective [N])``, then
    ``ascend()`` steps Adam up the objective's gradient at that iterate."""

    def __init__(self, planner: Any, model: Any, ctx: Any, y0: Tensor, goals: Any, op: Operator, epsilon: float) -> None:
        self.op, self.w_goal = op, float(planner.goal_weight)
        self._mode = torch.inference_mode()
        with torch.inference_mode():
            self.y = y = y0.detach().clone()
            self.use_goal = goals is not None and self.w_goal != 0.0
            if self.use_goal:
                gt = torch.as_tensor(goals, dtype=y.dtype, device=y.device).reshape(-1, 2)
                self.use_goal = gt.shape[0] > 0
            if self.use_goal:
                kind = planner.goal
                self.value_grad = GOAL_GRADIENTS[kind]
                self.goal = _Goal(gt, epsilon, planner_reach(planner, kind), planner._corridor, planner.half_width)
            self.dec = model.fused_decoder(ctx, y)
            self.adam = _Adam(y, planner.lr)
        self._g_op = self._gg = None

    def __enter__(self):
        self._mode.__enter__()
        return self

    def __exit__(self, *exc):
        self.dec.close()
        return self._mode.__exit__(*exc)

    def evaluate(self, last: bool) -> tuple[Tensor, Tensor, Tensor]:
        y = self.y
        ll = self.dec.forward(y)  # [K, N]
        s, self._g_op = operator_value_grad(self.op, ll)
        if self.use_goal:
            gv, self._gg = self.value_grad(y, self.goal)
            s = torch.add(s, gv, alpha=self.w_goal)
        return y, ll, torch.nan_to_num(s, nan=-math.inf, posinf=math.inf, neginf=-math.inf)

    def ascend(self) -> None:
        # ds/dy: the decoder's backward of d⊕/dll, plus w_G d goal/dy; Adam ascends on it
        grad = self.dec.grad_y(self._g_op)
        if self.use_goal:
            grad.add_(self._gg, alpha=self.w_goal)
        torch.nan_to_num_(grad, nan=0.0, posinf=0.0, neginf=0.0)
        self.adam.ascend(self.y, grad)
