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
from .planners import Planner, encode_observation, make_planner, normalize_ego

__all__ = ["AGENT_NAMES", "RIP_AGENT_NAMES", "RIPAgent", "CILAgent", "make_agent"]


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
        planner_kwargs: passed to ``make_planner`` when ``planner`` is a name.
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

    def reset(self, world: Any = None, seed: int | None = None) -> None:
        """Start an episode: restart the random streams (decisions replay identically)."""
        if seed is not None:
            self.seed = int(seed)
        self.planner.reset(self.seed)
        self._mask_gen = torch.Generator().manual_seed(self.seed)

    def plan(self, observation: Any) -> PlanResult:
        """``observation`` (raster, ego, goals) -> ``PlanResult``; encodes the context once."""
        t0 = time.perf_counter()
        ctx = encode_observation(self.model, observation, self.ego_norm, self._mask_gen)
        t_enc = (time.perf_counter() - t0) * 1000.0
        out = self.planner.plan(self.model, ctx, observation.goals, self.operator, self.epsilon)
        c = out.chosen
        ll_c = out.loglik[:, c]  # [K]
        u = float(np.var(ll_c.astype(np.float64)))  # Eq. (var), population variance
        timings = {"encode_ms": t_enc, **out.timings, "total_ms": (time.perf_counter() - t0) * 1000.0}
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
