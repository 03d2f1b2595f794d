"""The loop's types: what an agent returns (``PlanResult``), what one control step
records (``StepRecord``) and what an agent must provide (the three protocols).

Every consumer (the benchmark, the recorder, AdaRIP, the dashboard) reads these; none
re-derives a field. This module imports numpy only, so the layers below the loop
(``rip_core.plan`` builds ``PlanResult``) can use it without importing ``Episode``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, Protocol, Union, runtime_checkable

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from ..world.env import Observation, World

__all__ = ["PlanResult", "StepRecord", "DirectAgent", "PlannerAgent", "SwitchingAgent", "Agent", "AGENT_KINDS", "EVENT_KINDS", "agent_kind", "event_kinds"]

# ----------------------------------------------------------------------------- a decision


@dataclass
class PlanResult:
    """One decision of a planning agent.

    Attributes:
        candidates:    ``[N, T, 2]`` float32 ego-frame plans the planner ended with (metres).
        loglik:        ``[K, N]`` float32 log q_k(y_n|x) of every candidate under every member.
        score:         ``[N]`` float32 objective ⊕_k log q_k + w_G log p(G|y) of each candidate.
        chosen:        index of y* in ``candidates`` (argmax of ``score``).
        plan:          ``[T, 2]`` = ``candidates[chosen]``, what the Tracker drives.
        u:             Var_k log q_k(y*|x), Eq. (var), population variance (0 for K=1).
        loglik_chosen: ``[K]`` = ``loglik[:, chosen]``.
        timings:       wall ms: ``encode_ms``, ``plan_ms`` (the planner), ``total_ms``, plus
                       the planner's stages (``sample_ms``, ``optimise_ms``, ``score_ms``).
        operator:      the operator's canonical spec (``"wcm"``, ``"cvar(0.4)"``; ``"none"`` for CIL).
        planner:       the planner's name (``gradient``, ``sample``, ``library``, ``hybrid``, ``cil``).

    Objective and uncertainty diagnostics (NaN / None / empty where the agent
    does not compute them, e.g. CIL or the autopilot as a planner):

        goal_term:     w_G log p(G|y*), the goal term of the chosen plan (nats).
        prior_term:    ⊕_k log q_k(y*|x), the aggregated prior of the chosen plan (nats).
        op_choices:    ``{"single", "bcm", "ma", "wcm"} -> index`` each operator's argmax of
                       (its prior + the same goal term) over the same final candidates.
        op_disagree:   the four operators do not all choose the same candidate.
        goal_argmax_is_choice: the argmax of the goal term alone is y*.
        u_cand_max, u_cand_mean: max and mean over the candidates of Var_k log q_k(y_n|x).
        member_spread: mean pairwise average displacement [m] between the members' own
                       best plans (member k's argmax of log q_k + goal term); NaN for K < 2.
        dim_nll:       -log q_DIM(y*|x) under a separate DIM model (the ``dim`` agent's own
                       model; a RIP agent's when it was given one); NaN without.
    """

    candidates: np.ndarray
    loglik: np.ndarray
    score: np.ndarray
    chosen: int
    plan: np.ndarray
    u: float
    loglik_chosen: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)
    operator: str = ""
    planner: str = ""
    # -- objective and uncertainty diagnostics (one block, see the docstring)
    goal_term: float = float("nan")
    prior_term: float = float("nan")
    op_choices: dict[str, int] = field(default_factory=dict)
    op_disagree: bool | None = None
    goal_argmax_is_choice: bool | None = None
    u_cand_max: float = float("nan")
    u_cand_mean: float = float("nan")
    member_spread: float = float("nan")
    dim_nll: float = float("nan")

    @classmethod
    def from_plan(cls, plan: Any, planner: str = "") -> "PlanResult":
        """A bare plan ``[T, 2]`` (a planner without likelihoods, e.g. the autopilot as a
        planner) as a one-candidate record: K = 0 members, ``u`` NaN (no uncertainty)."""
        y = np.asarray(plan, dtype=np.float32)
        return cls(candidates=y[None], loglik=np.zeros((0, 1), np.float32), score=np.zeros(1, np.float32), chosen=0, plan=y,
                   u=float("nan"), loglik_chosen=np.zeros(0, np.float32), operator="none", planner=planner)

    @property
    def has_uncertainty(self) -> bool:
        """u is defined (finite): the planner scored its plans under an ensemble."""
        return bool(np.isfinite(self.u))

    @property
    def score_chosen(self) -> float:
        """The objective of y*."""
        return float(np.asarray(self.score)[self.chosen])

    @property
    def total_ms(self) -> float:
        """Wall ms of the whole decision (NaN when the agent did not time it)."""
        return float(self.timings.get("total_ms", np.nan))

    @property
    def num_members(self) -> int:
        """K."""
        return int(self.loglik.shape[0])

    @property
    def num_candidates(self) -> int:
        """N."""
        return int(self.candidates.shape[0])

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict: arrays become nested lists of floats."""

        def lst(a: Any) -> list:
            return np.asarray(a, dtype=float).tolist()

        return {
            "candidates": lst(self.candidates),
            "loglik": lst(self.loglik),
            "score": lst(self.score),
            "chosen": int(self.chosen),
            "plan": lst(self.plan),
            "u": float(self.u),
            "loglik_chosen": lst(self.loglik_chosen),
            "timings": {k: float(v) for k, v in self.timings.items()},
            "operator": str(self.operator),
            "planner": str(self.planner),
            # objective and uncertainty diagnostics
            "goal_term": float(self.goal_term),
            "prior_term": float(self.prior_term),
            "op_choices": {k: int(v) for k, v in self.op_choices.items()},
            "op_disagree": None if self.op_disagree is None else bool(self.op_disagree),
            "goal_argmax_is_choice": None if self.goal_argmax_is_choice is None else bool(self.goal_argmax_is_choice),
            "u_cand_max": float(self.u_cand_max),
            "u_cand_mean": float(self.u_cand_mean),
            "member_spread": float(self.member_spread),
            "dim_nll": float(self.dim_nll),
        }


# ----------------------------------------------------------------------------- a control step

#: the events a step can carry, in the order ``StepRecord.events`` lists them
EVENT_KINDS: tuple[str, ...] = ("query", "takeover", "intervention", "hand_back")


def event_kinds(query: bool, intervention_start: bool, intervention_end: bool, driver: str) -> list[str]:
    """A step's events by name from its flags: ``query``; at an intervention's start
    ``takeover`` (a person took the wheel: the person drives, or the fallback brakes while
    the car waits for the first input of a person who took over unasked) or
    ``intervention`` (an expert was queried, or took the wheel); ``hand_back``. The loop
    applies it once per step (``StepRecord.events``); the reader applies it to rows
    recorded before the table had an ``events`` column."""
    out = ["query"] if query else []
    if intervention_start:
        person = driver == "person" or (driver == "fallback" and not query)
        out.append("takeover" if person else "intervention")
    if intervention_end:
        out.append("hand_back")
    return out


@dataclass
class StepRecord:
    """What happened in one control step, complete: every consumer reads it as is.

    Pose fields are the ego's *after* the step; ``decision_pose`` is the pose a decision
    step started from (``Episode.pose_before``), the frame of its plans, goals and label.

    Attributes:
        step:          control step index in the episode (0, 1, ...).
        t:             simulated time after the step [s].
        decision:      the agent decided at this step.
        position:      ego (x, y) after the step, world frame [m].
        heading, speed, s: ego heading [rad], speed [m/s], route progress [m] after the step.
        acceleration, steering: the command that drove the step.
        driver:        who drove: the agent's name (``autopilot``, ``rip-wcm``, ``cil``), or for
                       a switching agent ``rip``, ``person``, ``autopilot``, ``fallback``.
        infractions:   kinds new at this step (``rip_core.world.monitor.INFRACTION_KINDS``).
        plan:          the agent's ``PlanResult`` at a decision step (None otherwise, and for
                       direct drivers).
        traffic:       ``[M, 4]`` other vehicles after the step (x, y, heading, speed).
        tau:           the query threshold in force (None: the agent does not query).
        model_version: the model version that planned (0 = as loaded).
        query:         the agent queried the expert at this step (u(y*) > tau).
        intervention_start: an expert or a person took the wheel at this step.
        intervention_end:   the wheel went back to the agent's plan at this step (hand-back).
        expert:        an expert (autopilot or person, not a fallback) drove: a decision
                       step with ``expert`` True gets a label once its horizon is driven
                       (or, at the episode's end, as far as it was driven: NaN rows beyond).
        intervention:  an expert or person drove *instead of* the agent's plan (a switching
                       agent's expert steps; LeRobot's ``is_intervention``). A direct
                       driver (the autopilot as the agent) is a demonstrator, not an
                       intervention.
        source:        the action source: ``rip`` (the agent's plan; any planner), ``autopilot``,
                       ``person`` or ``fallback``.
        proposed:      ``(acceleration, steering)`` the Tracker would have commanded for the
                       agent's plan at this step (None: the agent plans nothing, e.g. a
                       direct driver); equals the executed command while the plan drives.
        labels:        ``(decision step, y [T, 2])`` of earlier expert decisions whose whole
                       horizon was driven by the end of this step (``Episode.driven_label``);
                       on the episode's last step also every pending one, ``y`` NaN beyond
                       the end (``rip_core.loop.episode.fill_label`` -> filled y + mask).
        goals:         ``[G, 2]`` the decision's route goals, ego frame (decision steps only).
        decision_pose: ``(x, y, heading)`` world [m, rad], the ego pose before a decision
                       step: the frame of ``plan``, ``goals`` and the decision's label (None
                       between decisions).
        events:        the step's events by name, decided once (``event_kinds``): ``query``,
                       ``takeover`` (a person took the wheel), ``intervention`` (an expert
                       did), ``hand_back``.
    """

    step: int
    t: float
    decision: bool
    position: tuple[float, float]
    heading: float
    speed: float
    acceleration: float
    steering: float
    s: float
    driver: str
    infractions: list[str] = field(default_factory=list)
    plan: PlanResult | None = None
    traffic: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    tau: float | None = None
    model_version: int = 0
    query: bool = False
    intervention_start: bool = False
    intervention_end: bool = False
    expert: bool = False
    intervention: bool = False
    source: str = "rip"
    proposed: tuple[float, float] | None = None
    labels: list[tuple[int, np.ndarray]] = field(default_factory=list)
    goals: np.ndarray | None = None
    decision_pose: tuple[float, float, float] | None = None
    events: list[str] = field(default_factory=list)

    @property
    def u(self) -> float | None:
        """u(y*) of this step's decision (None: no decision, or no uncertainty)."""
        return float(self.plan.u) if self.plan is not None and self.plan.has_uncertainty else None


# ----------------------------------------------------------------------------- agents

AGENT_KINDS: tuple[str, ...] = ("direct", "planner", "switching")


@runtime_checkable
class DirectAgent(Protocol):
    """Drives the car itself (the autopilot, a person): ``control(world)`` every step."""

    kind: Literal["direct"]
    name: str

    def reset(self, world: "World") -> None: ...

    def control(self, world: "World") -> tuple[float, float]: ...


@runtime_checkable
class PlannerAgent(Protocol):
    """Plans at every decision; the ``Tracker`` drives ``result.plan``."""

    kind: Literal["planner"]
    name: str

    def reset(self, world: "World") -> None: ...

    def plan(self, observation: "Observation") -> PlanResult: ...


@runtime_checkable
class SwitchingAgent(Protocol):
    """Plans at every decision like a planner, then says who drives until the next one
    (AdaRIP, the dashboard's takeover): ``follow_plan`` True -> the Tracker drives the
    plan; False -> ``control(world)`` drives (an expert). ``driver`` names who drove the
    last step; ``queried`` says the last ``plan`` started a query; ``tau`` and
    ``model_version`` go on every record. ``observe_step(episode, record)`` runs after
    every control step."""

    kind: Literal["switching"]
    name: str
    driver: str
    follow_plan: bool
    queried: bool
    tau: float | None
    model_version: int

    def reset(self, world: "World") -> None: ...

    def plan(self, observation: "Observation") -> PlanResult: ...

    def control(self, world: "World") -> tuple[float, float]: ...

    def observe_step(self, episode: Any, record: StepRecord) -> None: ...


Agent = Union[DirectAgent, PlannerAgent, SwitchingAgent]


def agent_kind(agent: Any) -> str:
    """The agent's declared kind; anything else is a ``TypeError`` (no silent default)."""
    kind = agent.kind
    if kind not in AGENT_KINDS:
        raise TypeError(f"{type(agent).__name__}.kind must be one of {', '.join(AGENT_KINDS)}, got {kind!r}")
    return kind
