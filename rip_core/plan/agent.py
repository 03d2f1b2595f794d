"""Planning agents: observation -> ``PlanResult`` (the record every consumer reads).

``RIPAgent`` is Robust Imitative Planning (Filos et al., ICML 2020): encode the context
once, let a planner (``rip_core.plan.planners``) maximise

    ⊕_k log q_k(y|x) + log p(G|y)                   # Eq. (generic-objective)

and report the chosen plan y* with its epistemic uncertainty

    u(y*) = Var_k log q_k(y*|x)                      # Eq. (var), population variance over K

``CILAgent`` wraps the conditional imitation learning baseline (no likelihood, so no
uncertainty). ``make_agent`` builds the named agents of the benchmark (``dim``,
``rip-bcm``, ``rip-ma``, ``rip-wcm``, ``rip-cvar``, ``rip-mv``, ``cil``, ``autopilot``).

Planner agents follow ``rip_core.loop.types.PlannerAgent``: ``kind = "planner"``, ``name``,
``reset(world)``, ``plan(observation) -> PlanResult``; the episode hands
``result.plan  # [T, 2]`` to the Tracker. Loading a named agent with its model is
``rip_core.agents`` (``AgentSpec``, ``build_agent``).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from ..loop.types import PlanResult
from ..names import AGENT_NAMES, AGENT_OPERATORS, RIP_AGENT_NAMES
from .aggregate import Operator, parse_operator
from .corridor import route_centreline
from .planners import Planner, encode_observation, make_planner, normalize_ego

__all__ = ["RIPAgent", "CILAgent", "make_agent", "decision_diagnostics", "DIAGNOSTIC_OPERATORS"]

#: the operators compared on every decision's final candidates (``op_choices``)
DIAGNOSTIC_OPERATORS = ("single", "bcm", "ma", "wcm")


_DIAGNOSTIC_OPS = tuple(parse_operator(name) for name in DIAGNOSTIC_OPERATORS)


def _argmax(x: np.ndarray) -> Any:
    """argmax over the last axis, NaN never chosen, ties to the lowest index
    (``aggregate.select``'s rule): ``[N]`` -> an index, ``[R, N]`` -> ``[R]`` indices."""
    return np.argmax(np.where(np.isnan(x), -np.inf, x), axis=-1)


def decision_diagnostics(candidates: np.ndarray, loglik: np.ndarray, goal: np.ndarray, operator: Operator, chosen: int) -> dict[str, Any]:
    """The objective and uncertainty diagnostics of one decision (the ``PlanResult`` fields of that name).

    ``candidates [N, T, 2]``, ``loglik [K, N]``, ``goal [N]`` = w_G log p(G|y_n) (as the
    planner scored them), the agent's ``operator`` and its ``chosen`` index. Every
    operator's choice is the argmax of its own prior plus the same goal term over the
    same final candidates (what it would have picked from this set)."""
    ll = np.asarray(loglik, dtype=np.float64)
    g = np.asarray(goal, dtype=np.float64)
    K, N = ll.shape
    prior = np.asarray(operator(ll), dtype=np.float64)
    by_op = np.stack([np.asarray(op(ll), dtype=np.float64) for op in _DIAGNOSTIC_OPS]) + g  # [4, N]
    picks = _argmax(by_op)
    choices = {name: int(i) for name, i in zip(DIAGNOSTIC_OPERATORS, picks)}
    var = ll.var(axis=0) if K else np.full(N, np.nan)  # Eq. (var) of every candidate
    spread = float("nan")
    if K >= 2:
        best = _argmax(ll + g)  # each member's own best plan
        y = np.asarray(candidates, dtype=np.float64)[best]  # [K, T, 2]
        ade = np.linalg.norm(y[:, None] - y[None, :], axis=-1).mean(-1)  # [K, K]
        spread = float(ade[np.triu_indices(K, 1)].mean())
    return {
        "goal_term": float(g[chosen]),
        "prior_term": float(prior[chosen]),
        "op_choices": choices,
        "op_disagree": len(set(choices.values())) > 1,
        "goal_argmax_is_choice": int(_argmax(g)) == int(chosen),
        "u_cand_max": float(np.nanmax(var)) if np.isfinite(var).any() else float("nan"),
        "u_cand_mean": float(np.nanmean(var)) if np.isfinite(var).any() else float("nan"),
        "member_spread": spread,
    }


def _unwrap(model: Any, ego_norm: Any) -> tuple[Any, Any]:
    """Accept a ``rip_core.learn.checkpoint.LoadedModel`` (``.model`` + ``.normaliser``): the bare
    model, and its ego normalisation unless one was given explicitly."""
    if hasattr(model, "normaliser") and hasattr(model, "model") and hasattr(model.model, "config"):
        return model.model, (ego_norm if ego_norm is not None else model.normaliser)
    return model, ego_norm


# ----------------------------------------------------------------------------- RIP


class RIPAgent:
    """Robust Imitative Planning with any operator and planner.

    Args:
        model: an ``EnsembleImitativeModel`` (or ``DropoutImitativeModel``, or a single
            ``ImitativeModel`` for DIM), in the mode the caller wants (eval for driving);
            or a ``rip_core.learn.checkpoint.LoadedModel``, whose normaliser is then ``ego_norm``.
        operator: ⊕ spec or ``Operator`` (default ``"wcm"``, Eq. RIP-WCM).
        planner: ``"gradient"`` (default, the paper's), ``"sample"``, ``"library"``,
            ``"hybrid"`` or a ``Planner`` instance.
        epsilon: goal tolerance eps (m) of log p(G|y).
        ego_norm: ego normalisation of the training data: None (identity), ``(mean, std)``
            or a callable (checkpoints from ``rip_core.learn.train`` carry the stats).
        name: the driver's name in records (default ``rip-<operator>``).
        seed: seeds the planner's samples (and MC-dropout masks); ``reset`` restarts it.
        dim_model: a separate DIM model (a ``LoadedModel``, or a bare single model) whose
            NLL of y* is recorded per decision (``PlanResult.dim_nll``); None: NaN, except
            for the ``single`` operator on a K = 1 model, which is its own DIM.
        planner_kwargs: passed to ``make_planner`` when ``planner`` is a name.

    The ``lane`` goal reads the route's lane centre line from the world
    the agent was ``reset`` with; an observation that is not the world's current one
    (a different ``t``) is planned against the chords through its goals instead.
    """

    kind = "planner"

    def __init__(
        self,
        model: Any,
        operator: "str | Operator" = "wcm",
        planner: "str | Planner" = "gradient",
        epsilon: float = 0.5,
        ego_norm: Any = None,
        name: str | None = None,
        seed: int = 0,
        dim_model: Any = None,
        **planner_kwargs: Any,
    ) -> None:
        if epsilon <= 0:
            raise ValueError(f"epsilon must be > 0, got {epsilon}")
        self.model, self.ego_norm = _unwrap(model, ego_norm)
        self.operator = parse_operator(operator)
        if isinstance(planner, str):
            planner_kwargs.setdefault("seed", seed)
        self.planner = make_planner(planner, **planner_kwargs)
        self.epsilon = float(epsilon)
        self.seed = int(seed)
        self.name = name or f"rip-{self.operator}"
        self._mask_gen = torch.Generator().manual_seed(self.seed)
        self.dim_model, self.dim_norm = _unwrap(dim_model, None) if dim_model is not None else (None, None)
        self._world: Any = None
        self._centre: Any = None

    def reset(self, world: Any = None, seed: int | None = None) -> None:
        """Start an episode: restart the random streams (decisions replay identically)
        and, given the world, read its route's lane centre line (for the ``lane`` goal)."""
        if seed is not None:
            self.seed = int(seed)
        self.planner.reset(self.seed)
        self._mask_gen = torch.Generator().manual_seed(self.seed)
        self._world = world
        self._centre = None
        if world is not None:
            self._centre = route_centreline(world)

    def corridor(self, observation: Any):
        """The ``Corridor`` of this decision: the route lanes' centre line in the ego frame
        of ``observation`` (None without a world, or for an observation that is not the
        world's current one)."""
        w = self._world
        if self._centre is None or w is None or w.ego is None:
            return None
        if abs(float(observation.t) - float(w.t)) > 1e-6:
            return None
        cfg = w.config.obs
        target = min(float(w.ego.s) + cfg.goal_spacing * cfg.n_goals, float(w.route.length))  # the furthest goal
        return self._centre.corridor(float(w.ego.s), w.ego.position, float(w.ego.heading), target)

    def _dim_nll(self, observation: Any, plan: np.ndarray) -> float:
        if self.dim_model is None:
            return float("nan")
        ctx = encode_observation(self.dim_model, observation, self.dim_norm)
        with torch.no_grad():
            ll = self.dim_model.loglik_from_context(ctx, torch.as_tensor(np.asarray(plan, np.float32))[None])
        return float(-ll.reshape(-1)[0])

    def plan(self, observation: Any) -> PlanResult:
        """``observation`` (raster, ego, goals) -> ``PlanResult``; encodes the context once."""
        t0 = time.perf_counter()
        ctx = encode_observation(self.model, observation, self.ego_norm, self._mask_gen)
        t_enc = (time.perf_counter() - t0) * 1000.0
        corridor = self.corridor(observation)
        out = self.planner.plan(self.model, ctx, observation.goals, self.operator, self.epsilon, corridor=corridor)
        c = out.chosen
        ll_c = out.loglik[:, c]  # [K]
        u = float(np.var(ll_c.astype(np.float64)))  # Eq. (var), population variance
        t1 = time.perf_counter()
        goal = self.planner.goal_values(out.candidates, observation.goals, self.epsilon, corridor)
        diag = decision_diagnostics(out.candidates, out.loglik, goal, self.operator, c)
        if self.dim_model is not None:
            diag["dim_nll"] = self._dim_nll(observation, out.candidates[c])
        elif self.operator.name == "single" and out.loglik.shape[0] == 1:
            diag["dim_nll"] = float(-out.loglik[0, c])
        timings = {"encode_ms": t_enc, **out.timings, "diagnostics_ms": (time.perf_counter() - t1) * 1000.0, "total_ms": (time.perf_counter() - t0) * 1000.0}
        return PlanResult(
            candidates=out.candidates,
            loglik=out.loglik,
            score=out.score,
            chosen=c,
            plan=out.candidates[c],
            u=u,
            loglik_chosen=ll_c.copy(),
            timings=timings,
            operator=str(self.operator),
            planner=self.planner.name,
            **diag,
        )


# ----------------------------------------------------------------------------- CIL


class CILAgent:
    """Conditional imitation learning baseline (Codevilla et al. 2018) as a planner agent.

    The plan is the CIL regression for the observation's high-level command. CIL has
    no likelihood and no uncertainty: the ``PlanResult`` has one candidate, K = 1 with
    ``loglik`` zeros, ``score`` zeros and ``u = 0``.
    """

    kind = "planner"

    def __init__(self, cil_model: Any, ego_norm: Any = None, name: str = "cil") -> None:
        self.model, self.ego_norm = _unwrap(cil_model, ego_norm)
        self.name = name

    def reset(self, world: Any = None, seed: int | None = None) -> None:
        """Nothing to reset (CIL is deterministic)."""

    def plan(self, observation: Any) -> PlanResult:
        t0 = time.perf_counter()
        try:
            p = next(self.model.parameters())
            device, dtype = p.device, p.dtype
        except (AttributeError, StopIteration):
            device, dtype = torch.device("cpu"), torch.float32
        raster = torch.as_tensor(np.asarray(observation.raster, np.float32), device=device, dtype=dtype)[None]
        ego = torch.as_tensor(normalize_ego(observation.ego, self.ego_norm), device=device, dtype=dtype)[None]
        cmd = torch.as_tensor([int(observation.command)], device=device, dtype=torch.long)
        with torch.no_grad():
            plan = self.model(raster, ego, cmd)[0].cpu().numpy().astype(np.float32)  # [T, 2]
        ms = (time.perf_counter() - t0) * 1000.0
        return PlanResult(
            candidates=plan[None],
            loglik=np.zeros((1, 1), np.float32),
            score=np.zeros(1, np.float32),
            chosen=0,
            plan=plan,
            u=0.0,
            loglik_chosen=np.zeros(1, np.float32),
            timings={"encode_ms": 0.0, "plan_ms": ms, "total_ms": ms},
            operator="none",
            planner="cil",
        )


# ----------------------------------------------------------------------------- registry




def make_agent(
    name: str,
    model: Any = None,
    planner: "str | Planner" = "gradient",
    epsilon: float = 0.5,
    ego_norm: Any = None,
    seed: int = 0,
    operator: "str | Operator | None" = None,
    **planner_kwargs: Any,
):
    """Build a named agent.

    ``dim`` (operator single, member 0), ``rip-bcm``, ``rip-ma``, ``rip-wcm``,
    ``rip-cvar`` (alpha 0.4), ``rip-mv`` (mean_var, lambda 1.0): ``RIPAgent(model, ...)``
    with ``planner`` (+ ``planner_kwargs``); ``operator=`` overrides the default spec
    (e.g. ``make_agent("rip-cvar", m, operator="cvar(0.2)")``). ``cil``: ``CILAgent(model)``
    with a ``CILModel``. ``autopilot``: the privileged expert (a direct driver, no model).

    Raises ``ValueError`` for an unknown name (listing the valid ones) or a missing model.
    """
    key = str(name).strip().lower()
    if key == "autopilot":
        from rip_core.world.expert import Autopilot

        return Autopilot()
    if key not in AGENT_NAMES:
        raise ValueError(f"unknown agent {name!r}; valid agents: {', '.join(AGENT_NAMES)}")
    if model is None:
        raise ValueError(f"agent {key!r} needs a model (an ensemble checkpoint, or a CILModel for 'cil')")
    if key == "cil":
        return CILAgent(model, ego_norm=ego_norm)
    op = operator if operator is not None else AGENT_OPERATORS[key]
    return RIPAgent(model, operator=op, planner=planner, epsilon=epsilon, ego_norm=ego_norm, name=key, seed=seed, **planner_kwargs)
