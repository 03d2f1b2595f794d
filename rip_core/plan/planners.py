"""Planners: maximise the RIP objective over plans y, Eq. (generic-objective).

    y* = argmax_y  ⊕_k log q_k(y|x) + w_G * log p(G|y)      # Eq. (generic-objective), w_G = 1 in the paper

Four ways to search for the argmax (Filos et al., ICML 2020, Sec. 3.3 and the
Appendix "Online planning with a trajectory library"):

1. ``GradientPlanner``     the paper's method: online gradient ascent with Adam on y,
                           N restarts optimised in parallel (one batch), initialised from
                           the members' own samples; keeps each restart's best iterate.
2. ``SampleScorePlanner``  the Shifts-challenge way: every member samples Q plans, all
                           K*Q plans are scored under all K members, best one wins.
3. ``LibraryPlanner``      a fixed trajectory library (K-means centroids of expert plans,
                           64 by default) scored by the objective, Eq. (RIP-Ty).
4. ``HybridPlanner``       the paper's stated future work: library centroids and member
                           samples are scored once, the best few seed a short Adam
                           refinement.

Every planner reads the same model interface (duck-typed; see ``rip_core.learn.models``):
``encode(raster, ego) -> ctx``, ``loglik_from_context(ctx, y [N,T,2]) -> [K,N]``
(differentiable in y) and ``sample_from_context(ctx, n) -> [K,1,n,T,2]`` (a single
``ImitativeModel`` returns ``[1,N]`` and ``[1,n,T,2]``; both are accepted). Each scoring
of the candidates is ONE batched call over all K members and all N candidates; there is
no Python loop over members anywhere here. The context is encoded once per decision
(by the agent) and reused for every scoring.

``planner.plan(model, ctx_or_obs, goals, operator, epsilon) -> PlannerOutput``:
candidates ``[N,T,2]``, loglik ``[K,N]``, score ``[N]``, chosen index, timings (ms).
``rip_core.plan.agent.RIPAgent`` turns that into a ``PlanResult``.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from ..names import DEFAULT_GOAL, GOAL_LIKELIHOODS, PLANNER_LOOPS, PLANNER_NAMES
from .aggregate import Operator, goal_term, parse_operator

Tensor = torch.Tensor

__all__ = [
    "PlannerOutput",
    "Planner",
    "GradientPlanner",
    "SampleScorePlanner",
    "LibraryPlanner",
    "HybridPlanner",
    "make_planner",
    "kmeans",
    "arc_library",
    "normalize_ego",
    "encode_observation",
    "planner_loop",
    "default_loop",
    "numba_available",
    "numba_target_missing",
]



def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0


# ----------------------------------------------------------------------------- outputs


@dataclass
class PlannerOutput:
    """What a planner found for one decision.

    Attributes:
        candidates: ``[N, T, 2]`` float32, ego-frame plans in metres.
        loglik:     ``[K, N]`` float32, log q_k(y_n|x) of every candidate under every member.
        score:      ``[N]`` float32, the objective the planner maximised (operator + goal term).
        chosen:     argmax of ``score`` (ties to the lowest index, NaN never chosen).
        timings:    planner-internal wall times in ms (``plan_ms`` always; ``sample_ms``,
                    ``optimise_ms``, ``score_ms`` where the planner has that stage;
                    ``encode_ms`` when the planner had to encode an observation itself).
        info:       extras: ``steps``, ``objective_init`` / ``objective_last`` ``[N]`` for
                    gradient planners, ``objective_trace`` (best score per step), ...
    """

    candidates: np.ndarray
    loglik: np.ndarray
    score: np.ndarray
    chosen: int
    timings: dict[str, float] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------------- model helpers


def normalize_ego(ego: Any, ego_norm: Any = None) -> np.ndarray:
    """Ego state as the model saw it in training.

    ``ego_norm`` is ``None`` (identity), a ``(mean, std)`` pair (``(ego - mean) / std``)
    or a callable ``ego -> ego``. ``ego  # [E]`` -> ``[E]`` float32.
    """
    ego = np.asarray(ego, dtype=np.float32)
    if ego_norm is None:
        return ego
    if callable(ego_norm):
        return np.asarray(ego_norm(ego), dtype=np.float32)
    mean, std = ego_norm
    return ((ego - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)).astype(np.float32)


def _model_ref(model: Any) -> tuple[torch.device, torch.dtype]:
    """Device and floating dtype of a torch model (CPU float32 for parameter-free stubs)."""
    try:
        p = next(model.parameters())
        return p.device, (p.dtype if p.is_floating_point() else torch.float32)
    except (AttributeError, StopIteration, TypeError):
        return torch.device("cpu"), torch.float32


def encode_observation(model: Any, obs: Any, ego_norm: Any = None, generator: torch.Generator | None = None) -> Any:
    """Encode one observation once: ``obs.raster [C,H,W]``, ``obs.ego [E]`` -> the model's context.

    Runs without gradients (the context is a constant of the plan optimisation). For
    ``DropoutImitativeModel`` the seeded ``generator`` fixes the M dropout masks.
    """
    device, dtype = _model_ref(model)
    raster = torch.as_tensor(np.asarray(obs.raster, dtype=np.float32), device=device, dtype=dtype)
    if raster.dim() == 3:
        raster = raster.unsqueeze(0)  # [1, C, H, W]
    cfg = getattr(model, "config", None) or getattr(getattr(model, "model", None), "config", None)
    if cfg is not None and raster.shape[1] != cfg.in_channels:
        raise ValueError(
            f"the model reads {cfg.in_channels}-channel rasters but the observation has {raster.shape[1]}"
            + (": a checkpoint from before the motion channel; retrain it on data collected with this version" if cfg.in_channels == 4 and raster.shape[1] == 5 else "")
        )
    ego = torch.as_tensor(normalize_ego(obs.ego, ego_norm), device=device, dtype=dtype)
    if ego.dim() == 1:
        ego = ego.unsqueeze(0)  # [1, E]
    with torch.no_grad():
        if generator is not None and type(model).__name__ == "DropoutImitativeModel":
            return model.encode(raster, ego, generator=generator)
        return model.encode(raster, ego)


def _prior(model: Any, ctx: Any, y: Tensor) -> Tensor:
    """Imitation priors log q_k(y|x) of N plans, one batched call: ``y [N,T,2]`` -> ``[K,N]``."""
    ll = model.loglik_from_context(ctx, y)
    return ll.unsqueeze(0) if ll.dim() == 1 else ll


def _samples(model: Any, ctx: Any, n_per_member: int, generator: torch.Generator | None) -> Tensor:
    """Every member samples ``n`` plans (one batched call) -> ``[K*n, T, 2]``, member-major."""
    s = model.sample_from_context(ctx, n_per_member, generator=generator)
    if s.dim() == 5:  # ensemble / MC dropout: [K, B=1, n, T, 2]
        s = s[:, 0]
    elif s.dim() == 4:  # single model: [B=1, n, T, 2]
        s = s[:1]
    return s.reshape(-1, *s.shape[-2:])


def _goals_tensor(goals: Any, like: Tensor) -> Tensor | None:
    if goals is None:
        return None
    g = torch.as_tensor(np.asarray(goals, dtype=np.float32), device=like.device, dtype=like.dtype)
    return g.reshape(-1, 2)


def _objective(op: Operator, ll: Tensor, y: Tensor, goals: Tensor | None, epsilon: float, goal_weight: float, goal: str = DEFAULT_GOAL, reach: float | None = None, corridor: Any = None, half_width: float | None = None) -> Tensor:
    """s(y) = ⊕_k log q_k(y|x) + w_G log p(G|y), Eq. (generic-objective).  -> ``[N]``.
    No goal term without goals (G = 0), whatever the kind."""
    s = op(ll)
    if goals is not None and goals.shape[0] > 0 and goal_weight != 0.0:
        s = s + goal_weight * goal_term(y, goals, epsilon, goal, reach, corridor, half_width)
    return s


def _nan_to_neginf(s: Tensor) -> Tensor:
    return torch.where(torch.isnan(s), torch.full_like(s, -math.inf), s)


def _finish(candidates: Tensor, ll: Tensor, score: Tensor, timings: dict, info: dict) -> PlannerOutput:
    """Tensors -> numpy ``PlannerOutput``; the choice is ``aggregate.select``'s rule (argmax, NaN never)."""
    cand = candidates.detach().cpu().numpy().astype(np.float32, copy=False)
    ll_np = ll.detach().cpu().numpy().astype(np.float32, copy=False)
    s_np = score.detach().cpu().numpy().astype(np.float32, copy=False)
    s_safe = np.where(np.isnan(s_np), -np.inf, s_np)
    return PlannerOutput(cand, ll_np, s_np, int(np.argmax(s_safe)), timings, info)


# ----------------------------------------------------------------------------- base


class Planner:
    """Base: a seeded torch generator, observation handling and the shared ``plan`` front.

    Subclasses implement ``_search(model, ctx, goals, op, epsilon) -> (candidates, loglik,
    score, timings, info)`` with torch tensors.
    """

    name = "planner"
    #: the step record's goal values come from the numba loop's goal kernels (the
    #: gradient planner on the numba loop), else from the torch goal term
    numba_goals = False

    def __init__(self, seed: int = 0, goal_weight: float = 1.0) -> None:
        self.seed = int(seed)
        self.goal_weight = float(goal_weight)
        self.goal = DEFAULT_GOAL  # log p(G|y): "route" (default), "lane" (corridor.lane_loglik) or "points"
        self.reach: float | None = None  # progress tolerance (m); None: the goal kind's default
        self.half_width: float | None = None  # lane: flat corridor half width (m); None: default
        self._corridor: Any = None  # the corridor of the decision being planned (plan(corridor=))
        self.generator = torch.Generator().manual_seed(self.seed)

    def reset(self, seed: int | None = None) -> None:
        """Restart the random stream (at each episode) so decisions replay identically."""
        if seed is not None:
            self.seed = int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)

    def plan(
        self,
        model: Any,
        ctx_or_obs: Any,
        goals: Any = None,
        operator: "str | Operator" = "wcm",
        epsilon: float = 1.0,
        ego_norm: Any = None,
        corridor: Any = None,
    ) -> PlannerOutput:
        """Search plans for one context.

        Args:
            model: density model (ensemble, MC dropout or single imitative model).
            ctx_or_obs: a context from ``model.encode`` (preferred: encode once per
                decision), or an ``Observation`` (then encoded here, ``encode_ms`` timed;
                its ``goals`` are used when ``goals`` is None).
            goals: ``[G, 2]`` ego-frame route goals, or None / G=0 for no goal term.
            operator: ⊕, an ``Operator`` or spec (``"wcm"``, ``"cvar(0.4)"``, ...).
            epsilon: goal tolerance eps > 0 (m).
            ego_norm: ego normalisation, only used when an observation is passed.
            corridor: the decision's ``corridor.Corridor`` (the route lanes' centre line,
                ego frame) for the ``lane`` goal; None: the chords through ``goals``.
        """
        t0 = time.perf_counter()
        op = parse_operator(operator)
        timings: dict[str, float] = {}
        ctx = ctx_or_obs
        if hasattr(ctx_or_obs, "raster") and hasattr(ctx_or_obs, "ego"):
            if goals is None:
                goals = getattr(ctx_or_obs, "goals", None)
            gen = torch.Generator().manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=self.generator)))
            ctx = encode_observation(model, ctx_or_obs, ego_norm, gen)
            timings["encode_ms"] = _ms(t0)
        self._corridor = corridor
        try:
            cand, ll, score, t_parts, info = self._search(model, ctx, goals, op, float(epsilon))
        finally:
            self._corridor = None
        timings.update(t_parts)
        timings["plan_ms"] = _ms(t0)
        return _finish(cand, ll, score, timings, info)

    def _search(self, model, ctx, goals, op, epsilon):  # pragma: no cover - abstract
        raise NotImplementedError

    # The scoring used by every planner: one batched forward over K members x N plans.
    def score(self, model: Any, ctx: Any, y: Tensor, goals: Any, op: Operator, epsilon: float) -> tuple[Tensor, Tensor]:
        """``y [N,T,2]`` -> ``(loglik [K,N], score [N])`` without gradients (inference mode)."""
        with torch.inference_mode():
            ll = _prior(model, ctx, y)
            g = _goals_tensor(goals, y)
            return ll, _objective(op, ll, y, g, epsilon, self.goal_weight, self.goal, self.reach, self._corridor, self.half_width)

    def goal_values(self, y: Any, goals: Any, epsilon: float, corridor: Any = None) -> np.ndarray:
        """w_G log p(G|y) of plans ``y [N,T,2]`` as this planner scores them -> ``[N]``
        float64 (zeros without goals or with w_G = 0)."""
        y = torch.as_tensor(np.asarray(y, dtype=np.float32))
        g = _goals_tensor(goals, y)
        if g is None or g.shape[0] == 0 or self.goal_weight == 0.0:
            return np.zeros(y.shape[0])
        if self.numba_goals and y.shape[-1] == 2:  # the compiled goal kernels
            from .fast_numba import goal_values_numba

            return self.goal_weight * goal_values_numba(self, y.numpy(), g.numpy(), epsilon, corridor)
        with torch.no_grad():
            v = goal_term(y, g, epsilon, self.goal, self.reach, corridor, self.half_width)
        return self.goal_weight * v.double().numpy()


# ----------------------------------------------------------------------------- 1. gradient

_NUMBA: list = []  # [error or None] once numba's import was tried


def numba_available() -> bool:
    """True when numba imports here (the compiled loop, ``rip_core.plan.fast_numba``, can run)."""
    if not _NUMBA:
        try:
            import numba  # noqa: F401

            _NUMBA.append(None)
        except Exception as e:  # ImportError, or a broken llvmlite
            _NUMBA.append(e)
    return _NUMBA[0] is None


#: CPU features the numba loop's register-blocked gemms are written for: 8-wide float32
#: vectors (AVX2) and fused multiply-adds (FMA). Without them LLVM emulates both, the
#: plans stay the same and a decision costs several times the torch loop's.
NUMBA_CPU_FEATURES = ("avx2", "fma")

_CPU_CHECK: list = []  # [missing features] once the numba target was read


def numba_target_missing() -> list[str]:
    """The ``NUMBA_CPU_FEATURES`` the numba loop would be compiled without: numba's
    target is the host CPU, or ``NUMBA_CPU_NAME`` / ``NUMBA_CPU_FEATURES`` where they are
    set (``NUMBA_CPU_NAME=generic`` is baseline x86-64)."""
    if not _CPU_CHECK:
        from numba.core import config

        feats = config.CPU_FEATURES
        if feats is None:
            import llvmlite.binding as llvm

            feats = llvm.get_host_cpu_features().flatten()
        have = {f[1:] for f in str(feats).split(",") if f.startswith("+")}
        _CPU_CHECK.append([f for f in NUMBA_CPU_FEATURES if f not in have])
    return _CPU_CHECK[0]


def default_loop() -> str:
    """The loop ``fast=None`` (``RIP_FAST_PLANNER`` unset) and ``fast=True`` run: the
    numba loop where numba imports and its target has ``NUMBA_CPU_FEATURES`` (same
    plans as the torch loop, faster: benchmarks/README.md), else the torch loop. Asking
    for ``"numba"`` by name runs it on any CPU."""
    if not numba_available():
        return "torch"
    missing = numba_target_missing()
    if missing:
        if len(_CPU_CHECK) == 1:  # one line per process
            _CPU_CHECK.append("logged")
            logging.getLogger(__name__).warning(
                "the CPU has no %s: the gradient planner runs the torch loop (the numba loop would emulate them; "
                "RIP_FAST_PLANNER=numba forces it)", "/".join(f.upper() for f in missing))
        return "torch"
    return "numba"


def planner_loop(fast: "bool | str | None" = None) -> str:
    """The one choice of the gradient planner's Adam loop -> a name of
    ``rip_core.names.PLANNER_LOOPS``: ``"numba"`` (compiled, ``rip_core.plan.fast_numba``),
    ``"torch"`` (closed-form gradients in torch ops, ``rip_core.plan.fast``) or
    ``"autograd"`` (autograd and ``torch.optim.Adam``, the reference).

    ``fast``: a loop's name; True: the default (``default_loop``); False: the reference;
    None: ``RIP_FAST_PLANNER`` from the environment (a loop's name), the default where it
    is unset. Another value is a ``ValueError``; ``"numba"`` where numba does not import
    is an ``ImportError``."""
    import os

    where = f"fast={fast!r}"
    if fast is None:
        env = os.environ.get("RIP_FAST_PLANNER", "").strip()
        if not env:
            return default_loop()
        fast, where = env, f"RIP_FAST_PLANNER={env}"
    if isinstance(fast, (bool, np.bool_)):
        return default_loop() if fast else "autograd"
    name = str(fast).strip().lower()
    if name not in PLANNER_LOOPS:
        raise ValueError(f"{where}: the gradient planner's loops are {', '.join(PLANNER_LOOPS)} (or True for the default, False for autograd)")
    if name == "numba" and not numba_available():
        raise ImportError(f"{where} asks for the numba planner loop, but numba cannot be imported here ({_NUMBA[0]!r}); "
                          "pip install numba, or use fast='torch' / RIP_FAST_PLANNER=torch")
    return name


class _AutogradAscent:
    """The reference's iterate: the objective through autograd, ``torch.optim.Adam``."""

    def __init__(self, planner: "GradientPlanner", model: Any, ctx: Any, y0: Tensor, goals: Any, op: Operator, epsilon: float) -> None:
        self.p, self.model, self.ctx, self.op, self.epsilon = planner, model, ctx, op, epsilon
        self.y = y0.detach().clone().requires_grad_(True)
        self.goals = _goals_tensor(goals, self.y)
        self.opt = torch.optim.Adam([self.y], lr=planner.lr)
        self._s: Tensor | None = None

    def __enter__(self):
        self._grad = torch.enable_grad()
        self._grad.__enter__()
        return self

    def __exit__(self, *exc):
        return self._grad.__exit__(*exc)

    def evaluate(self, last: bool) -> tuple[Tensor, Tensor, Tensor]:
        """-> (y, log q [K, N], objective [N] with NaN as -inf) at the current iterate."""
        p = self.p
        with torch.set_grad_enabled(not last):
            ll = _prior(self.model, self.ctx, self.y)  # [K, N], one batched forward
            self._s = _objective(self.op, ll, self.y, self.goals, self.epsilon, p.goal_weight, p.goal, p.reach, p._corridor, p.half_width)  # [N]
        return self.y.detach(), ll.detach(), _nan_to_neginf(self._s.detach())

    def ascend(self) -> None:
        (grad,) = torch.autograd.grad(-self._s.sum(), self.y)  # ascent on s; restarts independent
        self.y.grad = torch.nan_to_num(grad, nan=0.0, posinf=0.0, neginf=0.0)
        self.opt.step()


def _adam_loop(ascent: Any, y0: Tensor, steps: int) -> tuple[Tensor, Tensor, Tensor, dict]:
    """The torch loop, whichever gradient ``ascent`` gives (``_AutogradAscent``, or the
    closed forms of ``rip_core.plan.fast.ClosedFormAscent``): ``steps`` Adam steps, the
    objective at every iterate, each restart's best iterate kept."""
    best_y = y0.detach().clone()
    best_s = torch.full(y0.shape[:1], -math.inf, dtype=y0.dtype, device=y0.device)
    best_ll = None
    trace: list[float] = []
    s_init = s_last = None
    with ascent:
        for i in range(steps + 1):
            last = i == steps
            y, ll, sd = ascent.evaluate(last)
            if best_ll is None:
                best_ll = ll.clone()
                s_init = sd.clone()
            better = sd > best_s  # keep the best iterate of every restart
            best_s = torch.where(better, sd, best_s)
            best_y = torch.where(better[:, None, None], y, best_y)
            best_ll = torch.where(better[None, :], ll, best_ll)
            trace.append(float(sd.max()))
            if last:
                s_last = sd
                break
            ascent.ascend()
    info = {"steps": steps, "objective_init": s_init.cpu().numpy(), "objective_last": s_last.cpu().numpy(), "objective_trace": trace}
    return best_y, best_ll, best_s, info


class GradientPlanner(Planner):
    """Online gradient ascent on plans with Adam (Sec. 3.3, "solved with online
    gradient-based adaptive optimization, specifically ADAM").

    ``num_restarts`` (N) plans are optimised in parallel as one ``[N,T,2]`` tensor:
    each step is ONE batched forward/backward of all K members on all N plans. The
    restarts are independent (the objective is a sum over n of per-plan terms and Adam
    is per-coordinate). They start from the members' own samples (N/K per member,
    rounded up, so every member proposes), and every restart keeps its best iterate by
    the objective (evaluated at every step, plus once after the last update).

    Args:
        num_restarts: N parallel restarts (default 10 = 2 per member at K=5).
        steps: Adam steps (default 12: what fits a decision's time budget, benchmarks/README.md).
        lr: Adam step size in metres (each coordinate moves about ``lr`` per step).
        goal_weight: w_G on log p(G|y) (1 = the paper's objective).
        seed: seeds the initial samples.
        fast: which Adam loop runs (``planner_loop``: the one choice, the names in
            ``rip_core.names.PLANNER_LOOPS``): ``"numba"`` (the default where numba
            imports and the CPU has AVX2 and FMA; True means the default) the whole loop
            compiled, one call a decision (``rip_core.plan.fast_numba``), ``"torch"``
            (the default otherwise) the same iterations with closed-form gradients in
            torch ops (``rip_core.plan.fast``), ``"autograd"`` (or False) autograd +
            ``torch.optim.Adam``, the reference. None: ``RIP_FAST_PLANNER`` in the
            environment names the loop (unset: the default), so ``rip drive``, the
            benchmark runner and the dashboard can be switched without code (or pass
            ``planner_kwargs={"fast": False}``). ``"numba"`` without numba raises
            ``ImportError``. A decision the chosen loop cannot run takes the next one
            down (``loop_for``).
    """

    name = "gradient"

    def __init__(
        self,
        num_restarts: int = 10,
        steps: int = 12,
        lr: float = 0.3,
        goal_weight: float = 1.0,
        seed: int = 0,
        fast: bool | str | None = None,
    ) -> None:
        super().__init__(seed, goal_weight)
        #: the Adam loop asked for: a name of ``PLANNER_LOOPS``
        self.loop = planner_loop(fast)
        if num_restarts < 1 or steps < 0 or lr <= 0:
            raise ValueError("GradientPlanner needs num_restarts >= 1, steps >= 0, lr > 0")
        self.num_restarts = int(num_restarts)
        self.steps = int(steps)
        self.lr = float(lr)

    @property
    def numba_goals(self) -> bool:  # type: ignore[override]
        return self.loop == "numba"

    def loop_for(self, model: Any, ctx: Any) -> str:
        """The loop that runs a decision on ``ctx``: ``self.loop`` where it can, else the
        next one down ``PLANNER_LOOPS``. The numba loop needs a float32 CPU ensemble
        context of one observation and 2-D plans; the torch loop an ensemble context of
        one observation (``fast.fast_supported``: the fused decoder's layout); the
        autograd reference runs any model (a single ``ImitativeModel``, MC dropout)."""
        from .fast import fast_supported

        if self.loop == "autograd" or not fast_supported(model, ctx):
            return "autograd"
        if self.loop == "numba" and ctx.gi.device.type == "cpu" and ctx.gi.dtype == torch.float32 and model.config.pos_dim == 2:
            return "numba"
        return "torch"

    def initial_plans(self, model: Any, ctx: Any) -> Tensor:
        """N restarts from the members' samples: ``ceil(N/K)`` per member, first N kept -> ``[N,T,2]``."""
        K = int(getattr(model, "num_members", 1))
        per = -(-self.num_restarts // K)
        if self.loop_for(model, ctx) == "numba":  # the compiled sampler: the same normals, the same plans
            from .fast_numba import sample_numba

            y0 = sample_numba(model, ctx, per, self.generator)[:, 0].reshape(-1, int(model.config.horizon), 2)
        else:
            with torch.no_grad():
                y0 = _samples(model, ctx, per, self.generator)  # [K*per, T, 2], member-major
        if per * K > self.num_restarts:
            # interleave members so the first N keep as many members as possible
            y0 = y0.reshape(K, per, *y0.shape[1:]).transpose(0, 1).reshape(-1, *y0.shape[1:])
        return y0[: self.num_restarts]

    def optimise(
        self,
        model: Any,
        ctx: Any,
        y0: Tensor,
        goals: Any,
        op: Operator,
        epsilon: float,
        steps: int | None = None,
    ) -> tuple[Tensor, Tensor, Tensor, dict]:
        """Adam on ``y0 [N,T,2]`` for ``steps``; returns each restart's best iterate.

        Returns ``(best_y [N,T,2], best_loglik [K,N], best_score [N], info)``; ``info``
        has ``objective_init`` / ``objective_last`` ``[N]`` (score of the first and the
        final iterate), ``objective_trace`` ``[steps+1]`` (max over N of each iterate)
        and ``loop`` (the one that ran, ``loop_for``).
        """
        loop = self.loop_for(model, ctx)
        steps = self.steps if steps is None else int(steps)
        if loop == "numba":
            from .fast_numba import optimise_numba

            out = optimise_numba(self, model, ctx, y0, goals, op, epsilon, steps)
        else:
            if loop == "torch":
                from .fast import ClosedFormAscent

                ascent = ClosedFormAscent(self, model, ctx, y0, goals, op, epsilon)
            else:
                ascent = _AutogradAscent(self, model, ctx, y0, goals, op, epsilon)
            out = _adam_loop(ascent, y0, steps)
        out[3]["loop"] = loop
        return out

    def _search(self, model, ctx, goals, op, epsilon):
        t0 = time.perf_counter()
        y0 = self.initial_plans(model, ctx)
        t1 = time.perf_counter()
        y, ll, s, info = self.optimise(model, ctx, y0, goals, op, epsilon)
        return y, ll, s, {"sample_ms": (t1 - t0) * 1000.0, "optimise_ms": _ms(t1)}, info


# ----------------------------------------------------------------------------- 2. sample and score


class SampleScorePlanner(Planner):
    """Every member samples Q plans; all K*Q are scored under all K members in one
    batched forward and ranked by the objective (the Shifts-challenge RIP)."""

    name = "sample"

    def __init__(self, samples_per_member: int = 16, goal_weight: float = 1.0, seed: int = 0) -> None:
        super().__init__(seed, goal_weight)
        if samples_per_member < 1:
            raise ValueError("samples_per_member must be >= 1")
        self.samples_per_member = int(samples_per_member)

    def _search(self, model, ctx, goals, op, epsilon):
        t0 = time.perf_counter()
        with torch.inference_mode():
            y = _samples(model, ctx, self.samples_per_member, self.generator)  # [K*Q, T, 2]
        t1 = time.perf_counter()
        ll, s = self.score(model, ctx, y, goals, op, epsilon)
        return y, ll, s, {"sample_ms": (t1 - t0) * 1000.0, "score_ms": _ms(t1)}, {}


# ----------------------------------------------------------------------------- 3. trajectory library


def kmeans(
    x: np.ndarray, k: int, seed: int = 0, iters: int = 100, n_init: int = 3, tol: float = 1e-6
) -> tuple[np.ndarray, np.ndarray, float]:
    """Seeded K-means (k-means++ init, Lloyd iterations), numpy only.

    ``x  # [M, D]`` -> ``(centroids [k, D], labels [M], inertia)``; the best of ``n_init``
    runs by inertia (sum of squared distances). Deterministic for a seed. Empty
    clusters are re-seeded at the point farthest from its centroid.
    """
    x = np.asarray(x, dtype=np.float64)
    M = x.shape[0]
    if k < 1 or M < k:
        raise ValueError(f"kmeans needs 1 <= k <= M, got k={k}, M={M}")
    rng = np.random.default_rng(seed)
    x2 = (x * x).sum(1)

    def d2(c: np.ndarray) -> np.ndarray:  # [M, k] squared distances
        return np.maximum(x2[:, None] - 2.0 * x @ c.T + (c * c).sum(1)[None, :], 0.0)

    best = None
    for _ in range(max(1, n_init)):
        # k-means++ seeding
        c = np.empty((k, x.shape[1]))
        c[0] = x[rng.integers(M)]
        closest = ((x - c[0]) ** 2).sum(1)
        for j in range(1, k):
            tot = closest.sum()
            i = rng.choice(M, p=closest / tot) if tot > 0 else rng.integers(M)
            c[j] = x[i]
            closest = np.minimum(closest, ((x - c[j]) ** 2).sum(1))
        prev = math.inf
        for _ in range(iters):
            dist = d2(c)
            labels = dist.argmin(1)
            mind = dist[np.arange(M), labels]
            inertia = float(mind.sum())
            counts = np.bincount(labels, minlength=k)
            sums = np.zeros_like(c)
            np.add.at(sums, labels, x)
            nonempty = counts > 0
            c[nonempty] = sums[nonempty] / counts[nonempty, None]
            for j in np.nonzero(~nonempty)[0]:
                far = int(mind.argmax())
                c[j] = x[far]
                mind[far] = 0.0
            if prev - inertia <= tol * max(prev, 1e-12) and nonempty.all():
                break
            prev = inertia
        dist = d2(c)
        labels = dist.argmin(1)
        inertia = float(dist[np.arange(M), labels].sum())
        if best is None or inertia < best[2]:
            best = (c.copy(), labels, inertia)
    return best


def arc_library(n_speeds: int = 8, n_yaw: int = 8, horizon: int = 8, dt: float = 0.5, max_speed: float = 12.0, max_yaw_rate: float = 0.6) -> np.ndarray:
    """A fallback library without data: constant speed and yaw-rate arcs, ego frame.

    ``n_speeds`` speeds in ``[0, max_speed]`` x ``n_yaw`` yaw rates in
    ``[-max_yaw_rate, max_yaw_rate]`` (rad/s) -> ``[n_speeds * n_yaw, horizon, 2]`` float32.
    Fit a ``LibraryPlanner`` on expert plans for the paper's library.
    """
    v = np.linspace(0.0, max_speed, n_speeds)[:, None, None]
    w = np.linspace(-max_yaw_rate, max_yaw_rate, n_yaw)[None, :, None]
    t = (np.arange(1, horizon + 1) * dt)[None, None, :]
    heading = w * t
    with np.errstate(invalid="ignore", divide="ignore"):
        xs = np.where(np.abs(w) > 1e-9, v * np.sin(heading) / np.where(w == 0, 1, w), v * t)
        ys = np.where(np.abs(w) > 1e-9, v * (1 - np.cos(heading)) / np.where(w == 0, 1, w), 0.0 * t)
    return np.stack([xs, ys], -1).reshape(-1, horizon, 2).astype(np.float32)


class LibraryPlanner(Planner):
    """Search over a fixed trajectory library T_Y (Appendix, Eq. RIP-Ty):

        y* ≈ argmax_{y in T_Y} ⊕_k log q_k(y|x) + log p(G|y)       # Eq. (RIP-Ty)

    The library is K-means centroids of expert plans (``fit``, 64 by default), scored
    in ONE batched forward of all K members on all L centroids per decision.

    Args:
        library: ``[L, T, 2]`` plans, or a path to a ``.npz`` from ``save``; None: the
            ``arc_library`` fallback (constant speed/yaw-rate arcs) until ``fit``/``load``.
    """

    name = "library"

    def __init__(self, library: Any = None, goal_weight: float = 1.0, seed: int = 0) -> None:
        super().__init__(seed, goal_weight)
        self.meta: dict[str, Any] = {}
        if library is None:
            self.library = arc_library()
            self.meta = {"source": "arc_library"}
        elif isinstance(library, (str, Path)):
            self.library, self.meta = self._read(library)
        else:
            self.library = np.asarray(library, dtype=np.float32)
            self.meta = {"source": "array"}
        if self.library.ndim != 3 or self.library.shape[-1] != 2:
            raise ValueError(f"library must be [L, T, 2], got {self.library.shape}")
        self._cache: dict[tuple, Tensor] = {}

    # -- building ------------------------------------------------------------------------

    @classmethod
    def fit(cls, plans: np.ndarray, k: int = 64, seed: int = 0, iters: int = 100, n_init: int = 3, **kwargs: Any) -> "LibraryPlanner":
        """K-means over expert plans ``[M, T, 2]`` -> planner with ``k`` centroids ``[k, T, 2]``."""
        plans = np.asarray(plans, dtype=np.float64)
        if plans.ndim != 3 or plans.shape[-1] != 2:
            raise ValueError(f"plans must be [M, T, 2], got {plans.shape}")
        M, T, _ = plans.shape
        c, labels, inertia = kmeans(plans.reshape(M, T * 2), k, seed=seed, iters=iters, n_init=n_init)
        order = np.argsort(-np.bincount(labels, minlength=k), kind="stable")  # most used first
        planner = cls(c[order].reshape(k, T, 2).astype(np.float32), seed=seed, **kwargs)
        planner.meta = {
            "source": "kmeans",
            "k": k,
            "seed": seed,
            "num_plans": M,
            "inertia": inertia,
            "counts": np.bincount(labels, minlength=k)[order],
        }
        return planner

    def save(self, path: "str | Path") -> Path:
        """Write the library (``centroids [L,T,2]`` plus metadata) as ``.npz``."""
        path = Path(path)
        meta = {k: np.asarray(v) for k, v in self.meta.items()}
        np.savez(path, centroids=self.library, **meta)
        return path if path.suffix == ".npz" else path.with_name(path.name + ".npz")

    @staticmethod
    def _read(path: "str | Path") -> tuple[np.ndarray, dict]:
        with np.load(path, allow_pickle=False) as z:
            lib = z["centroids"].astype(np.float32)
            meta = {k: (z[k].item() if z[k].ndim == 0 else z[k]) for k in z.files if k != "centroids"}
        return lib, meta

    @classmethod
    def load(cls, path: "str | Path", **kwargs: Any) -> "LibraryPlanner":
        """Inverse of ``save``."""
        return cls(path, **kwargs)

    def centroids(self, like_device: torch.device, dtype: torch.dtype) -> Tensor:
        key = (str(like_device), dtype)
        if key not in self._cache:
            self._cache[key] = torch.as_tensor(self.library, device=like_device, dtype=dtype)
        return self._cache[key]

    def _search(self, model, ctx, goals, op, epsilon):
        t0 = time.perf_counter()
        device, dtype = _model_ref(model)
        y = self.centroids(device, dtype)
        ll, s = self.score(model, ctx, y, goals, op, epsilon)
        return y, ll, s, {"score_ms": _ms(t0)}, {"library_size": int(y.shape[0])}


# ----------------------------------------------------------------------------- 4. hybrid


class HybridPlanner(GradientPlanner):
    """Library + samples, then a short gradient refinement (the paper's future work).

    1. score the L library centroids and ``samples_per_member`` samples of every member
       in one batched forward;
    2. the ``refine`` best by the objective seed ``steps`` Adam steps (``GradientPlanner.optimise``);
    3. candidates are all seeds, the refined ones replaced by their best iterate.

    Defaults (64 centroids + 2 samples/member, top 8 refined by 8 steps) cost about 60%
    of the default ``GradientPlanner`` and reached a better objective than it on Town
    (a small trained ensemble, ``benchmarks/bench_planning.py`` has the timings).
    """

    name = "hybrid"

    def __init__(
        self,
        library: Any = None,
        samples_per_member: int = 2,
        refine: int = 8,
        steps: int = 8,
        lr: float = 0.3,
        goal_weight: float = 1.0,
        seed: int = 0,
    ) -> None:
        super().__init__(num_restarts=max(1, refine), steps=steps, lr=lr, goal_weight=goal_weight, seed=seed)
        self.lib = library if isinstance(library, LibraryPlanner) else LibraryPlanner(library)
        self.samples_per_member = int(samples_per_member)
        self.refine = int(refine)

    def _search(self, model, ctx, goals, op, epsilon):
        t0 = time.perf_counter()
        device, dtype = _model_ref(model)
        seeds = [self.lib.centroids(device, dtype)]
        if self.samples_per_member > 0:
            with torch.no_grad():
                seeds.append(_samples(model, ctx, self.samples_per_member, self.generator).to(dtype))
        y = torch.cat(seeds, 0)  # [L + K*q, T, 2]
        t1 = time.perf_counter()
        ll, s = self.score(model, ctx, y, goals, op, epsilon)
        t2 = time.perf_counter()
        n = min(self.refine, y.shape[0])
        top = torch.topk(_nan_to_neginf(s), n).indices
        y_r, ll_r, s_r, info = self.optimise(model, ctx, y[top], goals, op, epsilon)
        y, ll, s = y.clone(), ll.clone(), s.clone()
        y[top], ll[:, top], s[top] = y_r, ll_r, s_r
        info["refined"] = top.cpu().numpy()
        timings = {"sample_ms": (t1 - t0) * 1000.0, "score_ms": (t2 - t1) * 1000.0, "optimise_ms": _ms(t2)}
        return y, ll, s, timings, info


# ----------------------------------------------------------------------------- registry


_PLANNERS: dict[str, Callable[..., Planner]] = {
    "gradient": GradientPlanner,
    "sample": SampleScorePlanner,
    "library": LibraryPlanner,
    "hybrid": HybridPlanner,
}


def make_planner(planner: "str | Planner" = "gradient", **kwargs: Any) -> Planner:
    """``"gradient" | "sample" | "library" | "hybrid"`` (+ constructor kwargs) -> planner;
    a ``Planner`` passes through. ``library=`` for library/hybrid is an array or ``.npz`` path;
    ``goal=`` picks the goal likelihood (``"route"``, default, ``"lane"`` or ``"points"``,
    ``aggregate.goal_term``), ``reach=`` its progress tolerance (m; default 16 for lane, 8
    for route; 0 = none), ``half_width=`` the lane corridor's flat half width (m, default 1)."""
    goal = kwargs.pop("goal", None)
    reach = kwargs.pop("reach", None)
    half_width = kwargs.pop("half_width", None)
    if reach is not None and not (float(reach) >= 0):
        raise ValueError(f"reach must be >= 0, got {reach}")
    if half_width is not None and not (float(half_width) >= 0):
        raise ValueError(f"half_width must be >= 0, got {half_width}")
    if goal is not None and goal not in GOAL_LIKELIHOODS:
        raise ValueError(f"unknown goal likelihood {goal!r}; valid: {', '.join(GOAL_LIKELIHOODS)}")
    if isinstance(planner, Planner):
        if kwargs or goal is not None or reach is not None or half_width is not None:
            raise ValueError("planner instance given: configure it directly, not with kwargs")
        return planner
    key = str(planner).strip().lower()
    if key not in _PLANNERS:
        raise ValueError(f"unknown planner {planner!r}; valid planners: {', '.join(PLANNER_NAMES)}")
    out = _PLANNERS[key](**kwargs)
    if goal is not None:
        out.goal = goal
    if reach is not None:
        out.reach = float(reach)
    if half_width is not None:
        out.half_width = float(half_width)
    return out
