"""Adaptive Robust Imitative Planning (AdaRIP; Filos et al., ICML 2020, Sec. 5, Algorithm 2).

Reads top to bottom:

1. Experts             who drives when RIP is unsure: ``AutopilotExpert`` (scripted, the
                       benchmark's and tests' expert) and ``PersonExpert`` (a person at the
                       dashboard; answers arrive over time from another thread).
2. ``AdaRIPConfig``    the query threshold tau, the hand-back hysteresis, when to update,
                       the fine-tune sizes.
3. ``AdaRIPAgent``     the loop (an Episode agent of kind ``"switching"``). At every decision:

                         y* <- RIP plan                                  # Eq. (generic-objective)
                         u(y*) = Var_k log q_k(y*|x)                     # Eq. (var)
                         if RIP drives and u(y*) > tau: query the expert  # Alg. 2, "Query expert at x"
                         expert drives; (x, y_expert) -> buffer B         # Alg. 2, B <- B U (x, y*)
                         update the posterior on B                        # Alg. 2, few-shot adaptation

                       Hand-back (hysteresis): the expert keeps the wheel until u(y*) has
                       stayed below ``tau_exit`` (< tau) for ``min_handback_s`` of simulated
                       time, so control does not flicker around tau.
4. ``finetune``        the update: a few-shot fine-tune of EVERY member in one batched pass
                       over K (the stacked ensemble), on B mixed with replay from the original
                       demonstrations, member k on its own bootstrap of both (Alg. 1 line 3
                       again: keeps the ensemble diverse, and replay limits forgetting).
                       It fine-tunes a deep copy: the model the agent was built with (the
                       shipped file, a model the dashboard shares) is never modified.
5. Calibration         ``tau_for_query_rate`` ((1 - alpha) quantile of in-distribution u) and
                       ``tau_for_miss_rate`` (a target share of infractions not preceded by
                       u > tau within 4 s, the paper's detection-score window), pure numpy.

Labels. A demonstration is one decision step x the expert drove, with y = the T ego-frame
positions actually driven after it, once the horizon has been driven: the record's
``StepRecord.labels`` (``Episode.driven_label``, the one rule), read here.
``AdaRIPConfig.label_rule="expert"`` (the default) keeps only
decisions whose whole horizon the expert drove, so y is the expert's driving alone (Alg. 2:
B <- B U (x, y_expert)); ``"driven"`` keeps every expert-driven decision, including the
last ``horizon`` seconds before a hand-back, whose y ends in RIP's own (confident) driving:
the model would partly be trained on its own plans.

Drivers per step (``StepRecord.driver``): ``"rip"``, the expert's name (``"autopilot"``,
``"person"``), or ``"fallback"``: the expert was asked but has not answered (a person who
has not touched the controls yet); the car then brakes gently along its route and the
session is expected to pause (``agent.waiting``). Fallback steps are never labels.
Model versions: ``agent.model_version`` (0 = as loaded, +1 per update) and the per-decision
log ``agent.decisions`` (step, t, u, driver, model_version, ...) say what drove each step.

It imports ``plan``, ``learn``, ``loop`` and ``world`` (and names, errors); its experiments
(``rip adapt``, ``rip calibrate``) live in ``rip_core.bench.adaptation``.
"""

from __future__ import annotations

import collections
import copy
import math
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol, Sequence, runtime_checkable

import numpy as np

from .errors import RipError
from .names import FINETUNE_DEMOS, FINETUNE_PARTS, LABEL_RULES, QUERY_MODES
from .loop.episode import fill_label

__all__ = [
    "AdaRIPError",
    "Expert",
    "AutopilotExpert",
    "PersonExpert",
    "PersonConfig",
    "PersonOrAutopilot",
    "AdaRIPConfig",
    "AdaRIPAgent",
    "DEFAULT_TAU",
    "DEFAULT_TAUS",
    "default_tau",
    "FinetuneResult",
    "finetune",
    "tau_for_query_rate",
    "tau_for_miss_rate",
    "infraction_scores",
    "miss_rate",
    "query_rate",
]

#: Query threshold on u(y*) for the shipped ensemble (rip_core/assets/ensemble.pt: five
#: full-data members, with the raster's motion channel), agent rip-wcm with the default
#: gradient planner, calibrated as in the paper (a target share of false negatives): the
#: largest tau such that at most 10 % of the infractions of 10 closed-loop validation
#: episodes (2 seeds each of Town-v0, AbnormalTurns4, BusyTown2, Hills1, Roundabouts1;
#: seeds 900000-900001, apart from every reported seed; at most 60 s each) are not
#: preceded by u > tau within 4 s:
#:   rip calibrate --method miss --miss-rate 0.1 --episodes 2 --max-seconds 60 \
#:       --save-scores benchmarks/adaptation/calibration_scores_gradient.json
#: -> tau = 6.684: 0 of 5 infractions missed (the lowest of their window maxima); 4.7 % of
#: the 1817 validation decisions query, 4.2 % of the Town ones. Few infractions: a coarse
#: estimate. A new model needs its own calibration (benchmarks/adaptation/README.md).
DEFAULT_TAU = 6.684

#: Calibrated tau per planner (same agent, model, tasks, seeds and target miss rate as above):
#:   rip calibrate --planner sample --method miss --miss-rate 0.1 --episodes 2 --max-seconds 60 \
#:       --save-scores benchmarks/adaptation/calibration_scores_sample.json
#: -> 25.83: 0 of 7 infractions missed; 3.9 % of the 1627 validation decisions query, 3.3 %
#: of the Town ones.
DEFAULT_TAUS = {"gradient": DEFAULT_TAU, "sample": 25.83}


def default_tau(planner: str = "gradient") -> float:
    """The calibrated tau of rip-wcm on the shipped model for ``planner``; ``AdaRIPError``
    for a planner not calibrated yet (run ``rip calibrate --planner NAME --method miss``)."""
    try:
        return DEFAULT_TAUS[str(planner)]
    except KeyError:
        raise AdaRIPError(f"no calibrated tau for the {planner!r} planner (calibrated: {', '.join(DEFAULT_TAUS)}); run `rip calibrate --planner {planner} --method miss` and pass --tau") from None


class AdaRIPError(RipError, ValueError):
    """Bad AdaRIP input (a config value, an expert input, an update with nothing to learn).
    A ``ValueError`` too, so callers that catch ValueError (``set_input``'s contract) do."""


# ---------------------------------------------------------------------------------------
# 1. Experts
# ---------------------------------------------------------------------------------------


@runtime_checkable
class Expert(Protocol):
    """Who AdaRIP asks for a demonstration.

    ``control(world)`` returns ``(acceleration m/s2, steering rad)``, or None while the
    expert has not answered yet (a person). ``begin()`` (optional) is called when a query
    or a takeover starts; ``answered`` says whether the expert has given an answer since.
    """

    name: str

    def reset(self, world) -> None: ...

    def control(self, world) -> "tuple[float, float] | None": ...


class AutopilotExpert:
    """The scripted expert: the privileged ``rip_core.world.expert.Autopilot``; always answers."""

    name = "autopilot"
    answered = True

    def __init__(self, config=None) -> None:
        from .world.expert import Autopilot

        self.autopilot = Autopilot(config)

    def reset(self, world) -> None:
        self.autopilot.reset(world)

    def begin(self) -> None:
        """Nothing to do: the autopilot answers at once."""

    def control(self, world) -> tuple[float, float]:
        return self.autopilot.control(world)


@dataclass
class PersonConfig:
    """How a person's (throttle, steer) in [-1, 1]^2 maps to the car (the ranges the
    Autopilot's commands are clipped to: ``EgoVehicle.ACC_RANGE``, ``MAX_STEERING``)."""

    acc_max: float = 3.0  # m/s2 at throttle +1
    brake_max: float = 6.0  # m/s2 of braking at throttle -1
    steer_max: float = math.pi / 4  # rad at steer +-1 (positive steers right: the world's y points down)
    # a key held is sent again and again; no message for release_s [s] = every key released
    # (a lost keyup, a frozen tab). None: hold the last input (scripted callers).
    release_s: "float | None" = 0.25
    # coast-down: rolling resistance + drivetrain [m/s2] and air drag [1/m] (acc -= a + c v^2),
    # applied with the throttle released (or braking), so a released throttle slows the car
    # (about 0.55 m/s2 at 10 m/s) instead of holding speed; acc_max stays the net full throttle
    rolling_acc: float = 0.3
    drag_per_m: float = 0.0025
    # the road's speed limit: the throttle pushes the car no faster than the lane's limit
    # x (1 + speed_margin) (``speed_cap``); near the cap it gives cap_gain x (cap - v), so a
    # held throttle settles at the cap, and above it (a slower lane ahead) it slows the car
    # by at most cap_brake [m/s2]. The brake and steering stay the person's. None: no cap.
    speed_margin: "float | None" = 0.1
    cap_gain: float = 2.0  # 1/s
    cap_brake: float = 2.0  # m/s2


class PersonExpert:
    """A person driving: the web server's thread calls ``set_input`` as keys/pads move;
    the episode's thread calls ``control``. Thread-safe.

    ``answered`` is False from ``begin()`` (a query or takeover starting) until the first
    ``set_input`` that moves a control (an all-zero input is nobody touching a key: it
    answers nothing; ``let_go`` answers with neutral controls on purpose); until then
    ``control`` returns None (AdaRIP falls back to braking and reports ``waiting``). After
    that the latest input holds until the next one, or until ``release_s`` passes without
    one (then all keys count as released: throttle 0, steer 0). Rolling resistance and drag
    act on every command, so a released throttle slows the car; the throttle stops pushing
    at the lane's speed limit plus ``speed_margin`` (``speed_cap``). ``history`` keeps the
    last inputs as (unix time, throttle, steer).
    """

    name = "person"

    def __init__(self, config: PersonConfig | None = None) -> None:
        self.cfg = config or PersonConfig()
        self._lock = threading.Lock()
        self._input: tuple[float, float] | None = None
        self._answered = False
        self._input_at = 0.0
        self._step_at: "float | None" = None
        self.inputs = 0  # set_input calls accepted, ever
        self.history: "collections.deque[tuple[float, float, float]]" = collections.deque(maxlen=512)

    @staticmethod
    def _check(name: str, v: Any) -> float:
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise AdaRIPError(f"{name} must be a number in [-1, 1], got {v!r}") from None
        if not math.isfinite(f) or not -1.0 <= f <= 1.0:
            raise AdaRIPError(f"{name} must be a finite number in [-1, 1], got {v!r}")
        return f

    def set_input(self, throttle: float, steer: float) -> None:
        """``throttle`` in [-1, 1] (negative = brake), ``steer`` in [-1, 1] (positive =
        right). Raises ``AdaRIPError`` (a ``ValueError``-like user error) on NaN/inf or out
        of range; the previous input is then kept."""
        t = self._check("throttle", throttle)
        s = self._check("steer", steer)
        with self._lock:
            self._input = (t, s)
            self._input_at = time.monotonic()
            self._answered = self._answered or t != 0.0 or s != 0.0
            self.inputs += 1
            self.history.append((time.time(), t, s))

    def let_go(self) -> None:
        """Answer with neutral controls (throttle 0, steer 0): a hand-back with no answer yet,
        so that the next decision can end the query with RIP's plan."""
        with self._lock:
            self._input = (0.0, 0.0)
            self._input_at = time.monotonic()
            self._answered = True

    @property
    def answered(self) -> bool:
        with self._lock:
            return self._answered

    def begin(self) -> None:
        """A query/takeover starts: wait for a fresh answer (the old input is dropped)."""
        with self._lock:
            self._answered = False
            self._input = None

    def decline(self) -> None:
        """The person answers without driving (hands a query back untouched): answered, with
        no input, so nobody waits and ``control`` gives None (AdaRIP's fallback brakes until
        RIP drives again). Not a demonstration, not an intervention."""
        with self._lock:
            self._answered = True
            self._input = None

    def reset(self, world=None) -> None:
        self.begin()

    def step_started(self) -> None:
        """The driving loop starts a decision now: the input's age is judged at this
        moment (so a slow plan in between does not make a fresh key look released)."""
        with self._lock:
            self._step_at = time.monotonic()

    def control(self, world=None) -> "tuple[float, float] | None":
        cfg = self.cfg
        with self._lock:
            inp = self._input if self._answered else None
            now = self._step_at if self._step_at is not None else time.monotonic()
            stale = cfg.release_s is not None and now - self._input_at > cfg.release_s
        if inp is None:
            return None
        t, s = (0.0, 0.0) if stale else inp
        acc = t * cfg.acc_max if t >= 0 else t * cfg.brake_max
        v = float(world.ego.speed) if world is not None else 0.0
        if t <= 0.0 and v > 0.05:  # coasting or braking (at rest nothing pushes back: no reversing)
            acc -= cfg.rolling_acc + cfg.drag_per_m * v * v
        cap = self.speed_cap(world)
        if t > 0.0 and cap is not None:  # the throttle obeys the road: settle at the cap
            acc = max(min(acc, cfg.cap_gain * (cap - v)), -cfg.cap_brake)
        return float(acc), float(s * cfg.steer_max)

    def speed_cap(self, world) -> "float | None":
        """The fastest the throttle drives [m/s]: the speed limit of the lane the car is on
        x (1 + ``speed_margin``); None without a world or with ``speed_margin`` None."""
        if world is None or self.cfg.speed_margin is None:
            return None
        return float(world.ego.lane.speed_limit) * (1.0 + float(self.cfg.speed_margin))


class PersonOrAutopilot:
    """AdaRIP's expert when queries go to the autopilot but a person may still take
    over: delegates to the person while ``person_active`` (set by a takeover)."""

    def __init__(self, person, autopilot) -> None:
        self.person, self.autopilot = person, autopilot
        self.person_active = False

    @property
    def name(self) -> str:
        return "person" if self.person_active else self.autopilot.name

    @property
    def answered(self) -> bool:
        return self.person.answered if self.person_active else True

    def _active(self):
        return self.person if self.person_active else self.autopilot

    def reset(self, world) -> None:
        self.person_active = False
        self.person.reset(world)
        self.autopilot.reset(world)

    def begin(self) -> None:
        self._active().begin()

    def control(self, world):
        return self._active().control(world)


# ---------------------------------------------------------------------------------------
# 2. Config
# ---------------------------------------------------------------------------------------



#: the dashboard's buffer cap (``rip serve --adarip-buffer``): 500 demonstrations, ~32 MB of
#: rasters; the library's default stays unbounded, as in the paper (``rip adapt`` needs n of them)
DEFAULT_BUFFER_CAP = 500
BUFFER_POLICIES = ("oldest", "reservoir")


@dataclass
class AdaRIPConfig:
    """One AdaRIP run.

    Attributes:
        tau: query threshold on u(y*) (``DEFAULT_TAU``: calibrated on the shipped model).
        tau_exit: hand-back threshold (< tau); None = tau / 2.
        min_handback_s: u must stay below tau_exit this long (simulated s) before RIP
            gets the wheel back.
        min_query_s: a query lasts at least this long (simulated s), whatever u does.
        query: "off" (never ask; take_over still works), "autopilot" or "human" (the
            expert may take time to answer: ``waiting``).
        update: when to fine-tune: "query" (after each query's labels are in), an int n
            (every n queries), "episode" (``end_episode``), "manual" (``update()`` only).
        label_rule: "expert" (only decisions whose whole horizon the expert drove; the
            default) or "driven" (every expert-driven decision, y = what was driven, RIP's
            driving after a hand-back included).
        steps: optimiser steps per update (each step: one batch per member, all K at once).
        batch_size: samples per member per step.
        lr: AdamW learning rate of the fine-tune.
        weight_decay: AdamW decoupled weight decay (the shipped model's training value).
        replay_ratio: share of every member's batch drawn from the replay demonstrations
            (0 = buffer only; ignored without replay data).
        replay_pool: at most this many replay samples are kept in memory (a seeded subset).
        plan_noise: std (m) of the plan-noise augmentation (the shipped model's training value).
        grad_clip: per-member gradient norm clip (None: off).
        demos: how the K members see the buffer B: "shared" (every member trains on all of
            B, the same demonstrations in the same batches, so the members learn the same
            thing where they were shown and u falls there; the replay stays each member's
            own bootstrap) or "bootstrap" (the paper's Alg. 1 line 3: member k on its own
            bootstrap of B; with a few dozen demonstrations the members then see different
            handfuls of scenes and disagree more on them).
        l2sp: strength of the pull toward the pre-update weights theta_0 (L2-SP, Li et al.
            2018): each step's loss adds ``l2sp * sum((theta - theta_0)^2)`` per member; it
            keeps what the members knew where no replay data is at hand (the dashboard).
            0 = off.
        part: which weights the fine-tune moves (``rip_core.names.FINETUNE_PARTS``): "all"
            (the default), "encoder" (the raster and ego encoder), "decoder" (the GRU plan
            decoder with its initial state and heads) or "heads" (the output heads alone);
            the rest stays as it was.
        fallback_decel: m/s2 of braking while a person has not answered.
        seed: seeds bootstraps, batches and the plan noise of every update.
        buffer_cap: at most this many demonstrations in the buffer B (None, the default: no
            cap, as in the paper; each holds its raster, 81.9 kB at 5 x 64 x 64); past it
            ``buffer_policy`` decides. The dashboard sets ``DEFAULT_BUFFER_CAP``.
        buffer_policy: "oldest" (the oldest demonstration goes out) or "reservoir" (B stays
            a uniform sample of every demonstration seen, seeded by ``seed``).
        keep_crashes: False (the default): a person's decision whose label horizon ends in
            a collision or leaving the road is not a demonstration of driving, and stays out
            of B (``counters['crash_labels']`` counts them, ``crash_steps`` names them);
            True: it goes in like any other.
    """

    tau: float = DEFAULT_TAU
    tau_exit: float | None = None
    min_handback_s: float = 1.0
    min_query_s: float = 0.0
    query: str = "autopilot"
    update: "str | int" = "episode"
    label_rule: str = "expert"
    steps: int = 60
    batch_size: int = 32
    lr: float = 1e-4
    weight_decay: float = 1e-6
    replay_ratio: float = 0.5
    replay_pool: int = 2048
    plan_noise: float = 0.1
    grad_clip: float | None = None
    demos: str = "shared"
    l2sp: float = 0.0
    part: str = "all"
    fallback_decel: float = 3.0
    seed: int = 0
    buffer_cap: int | None = None  # the paper's B is unbounded; the dashboard caps it (DEFAULT_BUFFER_CAP)
    buffer_policy: str = "oldest"
    keep_crashes: bool = False

    def __post_init__(self) -> None:
        if self.buffer_cap is not None and (isinstance(self.buffer_cap, bool) or not isinstance(self.buffer_cap, int) or self.buffer_cap < 1):
            raise AdaRIPError(f"buffer_cap must be an int >= 1 or None, got {self.buffer_cap!r}")
        if self.buffer_policy not in BUFFER_POLICIES:
            raise AdaRIPError(f"buffer_policy must be one of {', '.join(BUFFER_POLICIES)}; got {self.buffer_policy!r}")
        if not (math.isfinite(self.tau) and self.tau >= 0):
            raise AdaRIPError(f"tau must be a finite number >= 0, got {self.tau}")
        if self.tau_exit is None:
            self.tau_exit = self.tau / 2.0
        if not (math.isfinite(self.tau_exit) and 0 <= self.tau_exit <= self.tau):
            raise AdaRIPError(f"tau_exit must be in [0, tau={self.tau}], got {self.tau_exit}")
        if self.min_handback_s < 0 or self.min_query_s < 0:
            raise AdaRIPError("min_handback_s and min_query_s must be >= 0")
        if self.query not in QUERY_MODES:
            raise AdaRIPError(f"query must be one of {', '.join(QUERY_MODES)}; got {self.query!r}")
        if isinstance(self.update, bool) or not (self.update in ("query", "episode", "manual") or (isinstance(self.update, int) and self.update >= 1)):
            raise AdaRIPError(f"update must be 'query', 'episode', 'manual' or an int n >= 1; got {self.update!r}")
        if self.label_rule not in LABEL_RULES:
            raise AdaRIPError(f"label_rule must be one of {', '.join(LABEL_RULES)}; got {self.label_rule!r}")
        if self.weight_decay < 0 or self.plan_noise < 0 or self.fallback_decel < 0:
            raise AdaRIPError("weight_decay, plan_noise and fallback_decel must be >= 0")
        if self.steps < 1 or self.batch_size < 1 or self.replay_pool < 1:
            raise AdaRIPError("steps, batch_size and replay_pool must be >= 1")
        if not self.lr > 0:
            raise AdaRIPError(f"lr must be > 0, got {self.lr}")
        if self.demos not in FINETUNE_DEMOS:
            raise AdaRIPError(f"demos must be one of {', '.join(FINETUNE_DEMOS)}; got {self.demos!r}")
        if self.part not in FINETUNE_PARTS:
            raise AdaRIPError(f"part must be one of {', '.join(FINETUNE_PARTS)}; got {self.part!r}")
        if not (math.isfinite(self.l2sp) and self.l2sp >= 0):
            raise AdaRIPError(f"l2sp must be a finite number >= 0, got {self.l2sp}")
        if not 0.0 <= self.replay_ratio < 1.0:
            raise AdaRIPError(f"replay_ratio must be in [0, 1), got {self.replay_ratio}")

    @property
    def every_n_queries(self) -> int | None:
        if self.update == "query":
            return 1
        return self.update if isinstance(self.update, int) else None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ---------------------------------------------------------------------------------------
# 3. The loop
# ---------------------------------------------------------------------------------------


@dataclass
class _Pending:
    step: int  # control step of the decision
    obs: Any  # its Observation
    segment: int  # query/takeover id


class AdaRIPAgent:
    """AdaRIP around a ``RIPAgent`` (an Episode agent of kind ``"switching"``).

    Args:
        rip_agent: a ``rip_core.plan.agent.RIPAgent`` with a stacked ensemble. Its model is
            deep-copied here; updates replace ``rip_agent.model`` by new copies (the model
            object it came with, e.g. the shipped checkpoint's, is never modified).
        expert: an ``Expert``; None: ``AutopilotExpert`` for query "autopilot"/"off",
            ``PersonExpert`` for "human".
        config: ``AdaRIPConfig``.
        replay: ``Demonstrations`` of the original training data for replay (None: none).

    State a dashboard reads: ``driver``, ``follow_plan``, ``waiting``, ``model_version``,
    ``counters``, ``buffer``, ``last_result``, ``decisions``, ``versions``.

    ``counters`` (since construction, over all episodes): ``queries`` (u > tau starts),
    ``takeovers`` (``take_over`` calls), ``steps`` (control steps seen by
    ``observe_step``), ``expert_steps`` (steps RIP did not drive: the expert's, plus
    ``fallback_steps`` spent waiting for a person), ``intervention_rate`` = expert_steps /
    steps, ``decisions``, ``labels`` (demonstrations added), ``buffer_size``, ``updates``,
    ``episodes`` (``end_episode`` calls). ``decisions``: this episode's per-decision log
    (``t``, ``step``, ``u``, ``driver``, ``mode``, ``segment``, ``model_version``,
    ``waiting``); ``versions``: one entry per model version (buffer size, fine-tune losses,
    seconds).
    """

    kind = "switching"

    def __init__(self, rip_agent, expert: Expert | None = None, config: AdaRIPConfig | None = None, replay=None) -> None:
        self.cfg = config or AdaRIPConfig()
        from .loop.types import PlannerAgent

        if not isinstance(rip_agent, PlannerAgent) or not hasattr(rip_agent, "model"):
            raise AdaRIPError("rip_agent must be a RIPAgent (a PlannerAgent: plan(obs) -> PlanResult, with .model)")
        self.rip = rip_agent
        self.base_model = rip_agent.model  # as loaded; never modified
        self.rip.model = copy.deepcopy(rip_agent.model)
        if hasattr(self.rip.model, "eval"):
            self.rip.model.eval()
        if expert is None:
            expert = PersonExpert() if self.cfg.query == "human" else AutopilotExpert()
        self.expert = expert
        self.name = f"adarip-{rip_agent.name}"
        self.replay = replay
        self._replay_tensors = None
        self._lock = threading.RLock()
        self._update_lock = threading.Lock()
        self.buffer: list[tuple[Any, np.ndarray]] = []  # (Observation, plan [T, 2])
        self.model_version = 0
        self.versions: list[dict[str, Any]] = [{"version": 0, "buffer_size": 0, "what": "as loaded"}]
        self.decisions: list[dict[str, Any]] = []  # one per decision (this episode)
        self.counters: dict[str, Any] = {k: 0 for k in ("queries", "takeovers", "expert_steps", "fallback_steps", "steps", "decisions", "updates", "labels", "episodes")}
        self.counters.update(intervention_rate=0.0, buffer_size=0, buffer_dropped=0, crash_labels=0)
        self.last_result = None
        self.queried = False  # the last plan() started a query (StepRecord.query)
        self._completed_since_update = 0  # queries completed (labels in) since the last update
        self._new_since_update = False  # demonstrations added since the last update
        self._reset_state()

    # -- episode -----------------------------------------------------------------------
    def _reset_state(self) -> None:
        self.driver = "rip"
        self._mode = "rip"  # "rip" | "query" | "takeover"
        self._segment = 0  # id of the current/last query or takeover (0 = none yet)
        self._segment_start_t = 0.0
        self._below_since: float | None = None
        self._handback_requested = False
        self._pending: list[_Pending] = []
        self._open_segments: set[int] = set()  # ended segments whose labels are not all in
        self._last_obs = None
        self.crash_steps: list[int] = []  # this episode's decisions left out of B: their horizon crashed

    def reset(self, world=None) -> None:
        """A new episode (``Episode.reset`` calls this): RIP drives; unfinished labels of the
        last episode are dropped (their futures were never driven)."""
        with self._lock:
            self._reset_state()
            self.decisions = []
            self.rip.reset(world)
            if self.expert is not None:
                self.expert.reset(world)

    @property
    def tau(self) -> float:
        """The query threshold in force (``StepRecord.tau``)."""
        return float(self.cfg.tau)

    @property
    def follow_plan(self) -> bool:
        """True: the Tracker drives RIP's plan; False: ``control(world)`` drives (expert)."""
        return self._mode == "rip"

    @property
    def waiting(self) -> bool:
        """The expert was asked (or took over) and has not answered yet: a session must pause."""
        return self._mode != "rip" and self.expert is not None and not bool(getattr(self.expert, "answered", True))

    @property
    def intervening(self) -> bool:
        """A query or takeover is on (the expert has the wheel, or is being waited for)."""
        return self._mode != "rip"

    @property
    def mode(self) -> str:
        """``rip`` (the plan drives), ``query`` (the expert answers a query) or ``takeover``
        (a person took the wheel)."""
        return self._mode

    # -- decisions ---------------------------------------------------------------------
    def _start_segment(self, mode: str, t: float) -> None:
        self._segment += 1
        self._mode = mode
        self._segment_start_t = t
        self._below_since = None
        self.counters["queries" if mode == "query" else "takeovers"] += 1
        if hasattr(self.expert, "begin"):
            self.expert.begin()

    def _end_segment(self) -> None:
        self._mode = "rip"
        self._below_since = None
        self._handback_requested = False
        self._open_segments.add(self._segment)
        self._settle_segments()

    def plan(self, obs):
        """Plan with RIP (so u is known every decision), then apply the query rule and the
        hand-back hysteresis. Returns RIP's ``PlanResult``."""
        with self._lock:
            res = self.rip.plan(obs)
            u = float(res.u)
            t = float(getattr(obs, "t", 0.0))
            cfg = self.cfg
            self.queried = False
            if self._mode == "rip":
                if cfg.query != "off" and u > cfg.tau:  # Alg. 2: u(y*) > tau -> query the expert at x
                    self._start_segment("query", t)
                    self.queried = True
            elif self._mode == "takeover":
                if self._handback_requested:
                    self._end_segment()
            else:  # a query: hysteresis
                if u < cfg.tau_exit:
                    if self._below_since is None:
                        self._below_since = t
                    if t - self._below_since >= cfg.min_handback_s - 1e-9 and t - self._segment_start_t >= cfg.min_query_s - 1e-9:
                        self._end_segment()
                else:
                    self._below_since = None
            self._last_obs = obs
            self.driver = self._current_driver()
            self.last_result = res
            self.decisions.append(
                {"t": t, "u": u, "driver": self.driver, "mode": self._mode, "segment": self._segment if self._mode != "rip" else 0, "model_version": self.model_version, "waiting": self.waiting}
            )
            return res

    def _current_driver(self) -> str:
        if self._mode == "rip":
            return "rip"
        return "fallback" if self.waiting else str(self.expert.name)

    def control(self, world) -> tuple[float, float]:
        """The expert's command (the Episode calls this while ``follow_plan`` is False);
        while a person has not answered: brake gently along the route (``fallback``)."""
        with self._lock:
            out = self.expert.control(world) if self.expert is not None else None
            if out is None:
                self.driver = "fallback"
                from .world.traffic import RouteDriver

                return -float(self.cfg.fallback_decel), RouteDriver.steering(world.ego)
            self.driver = str(self.expert.name)
            return float(out[0]), float(out[1])

    def take_over(self) -> None:
        """The expert (a person) drives from the next control step, whatever u says, until
        ``hand_back()``. Counted in ``counters['takeovers']``; its labels go into the buffer."""
        with self._lock:
            if self.expert is None:
                raise AdaRIPError("take_over needs an expert")
            if self._mode == "takeover":
                self._handback_requested = False  # taken again before the hand-back's decision
                return
            t = float(getattr(self._last_obs, "t", 0.0))
            if self._mode == "query":  # the person takes over a running query: same segment
                self._mode = "takeover"
                self.counters["takeovers"] += 1
            else:
                self._start_segment("takeover", t)
            self._handback_requested = False
            self.driver = self._current_driver()

    def hand_back(self) -> None:
        """End a takeover (or a query) at the next decision: RIP plans and drives again."""
        with self._lock:
            if self._mode == "rip":
                return
            if self._mode == "query":
                self._mode = "takeover"  # so the next decision ends it regardless of u
            self._handback_requested = True

    # -- labels ------------------------------------------------------------------------
    def observe_step(self, episode, record) -> None:
        """After every control step: count who drove, queue expert-driven decisions, and
        turn queued decisions into demonstrations once their label is on the record
        (``record.labels``: the decisions whose horizon this step completed)."""
        with self._lock:
            c = self.counters
            c["steps"] += 1
            if record.driver != "rip":
                c["expert_steps"] += 1
                if record.driver == "fallback":
                    c["fallback_steps"] += 1
            c["intervention_rate"] = c["expert_steps"] / c["steps"]
            if record.decision:
                c["decisions"] += 1
                if self.decisions:
                    self.decisions[-1]["step"] = record.step
                if self.expert is not None and record.expert and self._last_obs is not None:
                    self._pending.append(_Pending(record.step, self._last_obs, self._segment))
            if self._pending and record.labels:
                self._collect_labels(episode, dict(record.labels))
            self._settle_segments()

    def _collect_labels(self, episode, labels: dict) -> None:
        keep: list[_Pending] = []
        for p in self._pending:
            y = labels.get(p.step)
            if y is None:
                keep.append(p)
                continue
            span = episode.records[p.step : p.step + episode.label_horizon]
            if self.cfg.label_rule == "expert" and any(not r.expert for r in span):
                continue
            if not self.cfg.keep_crashes and _crashed(span):
                self.crash_steps.append(p.step)
                self.counters["crash_labels"] += 1
                continue
            # at the episode's end a label is driven only partly: the recording keeps the
            # mask; the buffer takes the filled label (last driven position held)
            y, _valid = fill_label(y)
            self.add_demonstration(p.obs, y)
        self._pending = keep

    def add_demonstration(self, obs, plan) -> None:
        """Put (x, y) into the buffer B: ``obs`` an Observation, ``plan [T, 2]`` ego frame."""
        y = np.asarray(plan, dtype=np.float32)
        T = getattr(getattr(self.rip.model, "config", None), "horizon", None)
        if y.ndim != 2 or y.shape[1] != 2 or (T is not None and y.shape[0] != T) or not np.isfinite(y).all():
            raise AdaRIPError(f"a demonstration plan must be finite [T, 2] (T = {T or 'the model horizon'}); got shape {y.shape}")
        if not hasattr(obs, "raster") or not hasattr(obs, "ego"):
            raise AdaRIPError("a demonstration needs an Observation (raster, ego) as x")
        with self._lock:
            self._buffer_put((obs, y))
            self.counters["labels"] += 1
            self.counters["buffer_size"] = len(self.buffer)
            self._new_since_update = True

    def _buffer_put(self, item) -> None:
        """Add one demonstration to B within ``cfg.buffer_cap``: past it the oldest goes
        out, or (``reservoir``) the new one replaces a uniform random slot with
        probability cap / seen (Vitter's algorithm R), so B samples all seen uniformly."""
        cap = self.cfg.buffer_cap
        seen = self.counters.get("labels", 0) + 1  # this demonstration's rank among all seen
        if cap is None or len(self.buffer) < cap:
            self.buffer.append(item)
            return
        self.counters["buffer_dropped"] = self.counters.get("buffer_dropped", 0) + 1
        if self.cfg.buffer_policy == "oldest":
            del self.buffer[0]
            self.buffer.append(item)
            return
        if getattr(self, "_reservoir_rng", None) is None:
            self._reservoir_rng = np.random.default_rng([int(self.cfg.seed), 4242])
        j = int(self._reservoir_rng.integers(0, seen))
        if j < cap:
            self.buffer[j] = item

    def _settle_segments(self) -> None:
        """Ended segments whose labels are all in count as completed (for update='query'/n)."""
        if not self._open_segments:
            return
        waiting = {p.segment for p in self._pending}
        done = [s for s in self._open_segments if s not in waiting]
        for s in done:
            self._open_segments.discard(s)
            self._completed_since_update += 1
        n = self.cfg.every_n_queries
        if done and n is not None and self._completed_since_update >= n and self._new_since_update:
            self.update()

    def end_episode(self) -> int:
        """The episode is over: unfinished labels are dropped, open queries count as ended,
        and the update runs when ``config.update == "episode"`` (or a query/n update is due).
        Returns the model version."""
        with self._lock:
            self._pending = []
            if self._mode != "rip":
                self._open_segments.add(self._segment)
            self._mode = "rip"
            self.driver = "rip"
            self.counters["episodes"] += 1
            self._settle_segments()
            if self.cfg.update == "episode" and self._new_since_update and self.buffer:
                self.update()
            return self.model_version

    # -- the posterior update ----------------------------------------------------------
    def buffer_demonstrations(self, n: int | None = None):
        """The buffer (first ``n`` samples) as a ``Demonstrations``-like object."""
        from types import SimpleNamespace

        items = self.buffer[: n if n is not None else len(self.buffer)]
        if not items:
            raise AdaRIPError("the buffer is empty: no demonstrations to learn from yet")
        return SimpleNamespace(
            raster=np.stack([np.asarray(o.raster, np.float32) for o, _ in items]),  # [n, C, H, W]
            ego=np.stack([np.asarray(o.ego, np.float32) for o, _ in items]),  # [n, E] raw
            command=np.array([int(getattr(o, "command", 0)) for o, _ in items], dtype=np.int64),  # [n]
            y=np.stack([y for _, y in items]),  # [n, T, 2]
        )

    def _replay(self):
        if self.replay is None or len(self.replay.y) == 0:
            return None
        if self._replay_tensors is None:
            from .learn.train import to_tensors

            n = len(self.replay.y)
            idx = None
            if n > self.cfg.replay_pool:
                rng = np.random.default_rng([int(self.cfg.seed), 31337])
                idx = np.sort(rng.choice(n, size=self.cfg.replay_pool, replace=False))
            self._replay_tensors = to_tensors(self.replay, _normaliser(self.rip.ego_norm), idx)
        return self._replay_tensors

    def update(self, n: int | None = None) -> int:
        """Fine-tune every member on the buffer (its first ``n`` samples; default all) plus
        replay, on a copy of the current model; the RIP agent then plans with the new
        ensemble. Returns the new model version id. Raises ``AdaRIPError`` if the buffer
        is empty."""
        with self._update_lock:  # one update at a time (a dashboard may run it in a thread)
            with self._lock:
                demos = self.buffer_demonstrations(n)
                current = self.rip.model
                version = self.model_version + 1
                self._completed_since_update = 0
                self._new_since_update = False
            # planning goes on with the current model meanwhile (the lock is not held here)
            res = finetune(current, self.rip.ego_norm, demos, self._replay(), self.cfg, seed=int(self.cfg.seed) * 1009 + version)
            with self._lock:
                self.rip.model = res.model  # swapped between decisions: a plan never mixes versions
                self.model_version = version
                self.counters["updates"] += 1
                self.versions.append({"version": version, "buffer_size": len(demos.y), **res.info})
                return version

    def save(self, path) -> "Any":
        """Write the current (adapted) ensemble as a ripdash checkpoint (``load_model`` reads it)."""
        from .learn.checkpoint import save_checkpoint

        norm = self.rip.ego_norm
        if not hasattr(norm, "to_dict"):
            raise AdaRIPError("the RIP agent has no EgoNormaliser to store with the checkpoint")
        meta = {"normalisation": norm.to_dict(), "adarip": {"config": self.cfg.to_dict(), "model_version": self.model_version, "versions": self.versions, "counters": dict(self.counters)}}
        return save_checkpoint(path, self.rip.model, meta)


def _crashed(span) -> bool:
    """A person drove some step of ``span`` (records) into a collision or off the road."""
    from .world.monitor import TERMINAL_KINDS

    return any(r.driver == "person" and any(k in TERMINAL_KINDS for k in r.infractions) for r in span)


def _normaliser(ego_norm):
    """The agent's ego normalisation as a callable on numpy ``[N, E]``."""
    if ego_norm is None:
        return lambda e: np.asarray(e, np.float32)
    if callable(ego_norm):
        return ego_norm
    mean, std = ego_norm
    return lambda e: (np.asarray(e, np.float32) - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)


# ---------------------------------------------------------------------------------------
# 4. The update: batched few-shot fine-tune of every member
# ---------------------------------------------------------------------------------------


@dataclass
class FinetuneResult:
    model: Any  # the fine-tuned copy (eval mode)
    info: dict[str, Any] = field(default_factory=dict)


def finetune(model, ego_norm, buffer, replay_tensors, config: AdaRIPConfig, seed: int = 0, num_threads: int | None = None) -> FinetuneResult:
    """Few-shot fine-tune of all K members of a stacked ensemble, on a deep copy.

    ``buffer``: Demonstrations-like (``raster [n,C,H,W]``, raw ``ego [n,E]``, ``y [n,T,2]``);
    ``replay_tensors``: ``TensorData`` of replay samples (already normalised) or None.
    Every step draws ``batch_size`` samples per member, ``replay_ratio`` of them from the
    member's own bootstrap of the replay pool, the rest from B: with ``config.demos ==
    "shared"`` the same draw of all of B for every member, with ``"bootstrap"`` (Alg. 1
    line 3) a draw from member k's own bootstrap of B. One AdamW step on the sum of the K
    losses (one batched forward/backward; Eq. mle per member), plus ``config.l2sp`` times
    each member's squared distance to its weights before the update (L2-SP).
    Deterministic given ``seed``.
    """
    import torch

    from .learn.models import bootstrap_indices
    from .learn.train import TensorData, to_tensors, train_loss

    t0 = time.perf_counter()
    if type(model).__name__ != "EnsembleImitativeModel":
        raise AdaRIPError(f"AdaRIP fine-tunes a stacked ensemble (EnsembleImitativeModel); got a {type(model).__name__}")
    new = copy.deepcopy(model)
    K = int(new.num_members)
    buf = to_tensors(buffer, _normaliser(ego_norm), None)
    nB = len(buf)
    nR = len(replay_tensors) if replay_tensors is not None and config.replay_ratio > 0 else 0
    if nR:
        data = TensorData(
            raster=torch.cat([buf.raster, replay_tensors.raster]),
            ego=torch.cat([buf.ego, replay_tensors.ego]),
            command=torch.cat([buf.command, replay_tensors.command]),
            y=torch.cat([buf.y, replay_tensors.y]),
        )
    else:
        data = buf
    b = int(config.batch_size)
    bR = int(round(b * config.replay_ratio)) if nR else 0
    bB = b - bR
    shared = config.demos == "shared"
    rows_B = torch.from_numpy(bootstrap_indices(nB, K, seed))  # [K, nB]: D_k^B ~boot B (demos="bootstrap")
    rows_R = torch.from_numpy(bootstrap_indices(nR, K, seed + 1)) + nB if nR else None  # [K, nR]: D_k^R ~boot replay
    wd, noise = float(config.weight_decay), float(config.plan_noise)
    gen = torch.Generator().manual_seed(int(seed) * 7919 + 17)
    old_threads = torch.get_num_threads()
    if num_threads:
        torch.set_num_threads(int(num_threads))
    losses_first = losses_last = None
    frozen: list = []
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(seed))
            new.train()
            prefixes = FINETUNE_PARTS[config.part]
            frozen = [p for n, p in new.named_parameters() if p.requires_grad and not n.startswith(prefixes)]
            for p in frozen:  # config.part: the rest keeps its weights (and costs no gradient)
                p.requires_grad_(False)
            params = [p for p in new.parameters() if p.requires_grad]
            l2sp = float(config.l2sp)
            theta0 = [p.detach().clone() for p in params] if l2sp > 0 else None  # [K, ...] each: the weights before the update
            opt = torch.optim.AdamW(params, lr=config.lr, weight_decay=wd)
            for step in range(int(config.steps)):
                if shared:
                    idx = torch.randint(0, nB, (1, bB), generator=gen).expand(K, bB)  # [K, bB]: one draw of all of B
                else:
                    jB = torch.randint(0, nB, (K, bB), generator=gen)
                    idx = torch.gather(rows_B, 1, jB)  # [K, bB]
                if bR:
                    jR = torch.randint(0, nR, (K, bR), generator=gen)
                    idx = torch.cat([idx, torch.gather(rows_R, 1, jR)], 1)  # [K, b]
                losses = train_loss("ensemble", new, data, idx, noise, gen)  # [K], Eq. mle per member
                total = losses.sum()
                if theta0 is not None:  # L2-SP: sum over members of ||theta_k - theta_k,0||^2
                    total = total + l2sp * sum((p - p0).pow(2).sum() for p, p0 in zip(params, theta0))
                opt.zero_grad(set_to_none=True)
                total.backward()  # members are independent: one backward for all K
                if config.grad_clip is not None:
                    from .learn.train import clip_per_member

                    clip_per_member(params, float(config.grad_clip), True)
                opt.step()
                lv = [float(v) for v in losses.detach()]
                if step == 0:
                    losses_first = lv
                losses_last = lv
    finally:
        torch.set_num_threads(old_threads)
        for p in frozen:
            p.requires_grad_(True)
        new.eval()
    info = {
        "n_buffer": nB,
        "n_replay": nR,
        "steps": int(config.steps),
        "batch": [bB, bR],
        "lr": float(config.lr),
        "demos": config.demos,
        "l2sp": float(config.l2sp),
        "part": config.part,
        "seed": int(seed),
        "loss_first": losses_first,
        "loss_last": losses_last,
        "seconds": round(time.perf_counter() - t0, 3),
    }
    return FinetuneResult(new, info)


# ---------------------------------------------------------------------------------------
# 5. Calibrating tau
# ---------------------------------------------------------------------------------------


def tau_for_query_rate(u, alpha: float) -> float:
    """tau = the (1 - alpha) quantile of in-distribution u (``np.quantile``, linear), so a
    share ``alpha`` of in-distribution decisions has u > tau (the expected query rate)."""
    u = np.asarray(u, dtype=np.float64).ravel()
    if u.size == 0 or not np.isfinite(u).all():
        raise AdaRIPError("need at least one finite u value to calibrate tau")
    if not 0.0 <= alpha <= 1.0:
        raise AdaRIPError(f"alpha (target query rate) must be in [0, 1], got {alpha}")
    return float(np.quantile(u, 1.0 - alpha))


def infraction_scores(t, u, infraction_times, window_s: float = 4.0) -> np.ndarray:
    """For each infraction at time t_i: max u over the decisions in [t_i - window_s, t_i]
    (the paper's 4 s detection window) -> ``[I]``; -inf if no decision fell in the window.
    ``t [D]``, ``u [D]``: one episode's decision times and u(y*)."""
    t = np.asarray(t, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    if t.shape != u.shape:
        raise AdaRIPError(f"t and u must have the same shape, got {t.shape} and {u.shape}")
    out = []
    for ti in np.asarray(infraction_times, dtype=np.float64).ravel():
        m = (t >= ti - window_s) & (t <= ti)
        out.append(float(u[m].max()) if m.any() else -np.inf)
    return np.array(out, dtype=np.float64)


def miss_rate(scores, tau: float) -> float:
    """Share of infractions NOT preceded by u > tau (false negatives); NaN if none."""
    s = np.asarray(scores, dtype=np.float64).ravel()
    return float(np.mean(~(s > tau))) if s.size else float("nan")


def query_rate(u, tau: float) -> float:
    """Share of decisions with u > tau (they would query the expert); NaN if none."""
    u = np.asarray(u, dtype=np.float64).ravel()
    return float(np.mean(u > tau)) if u.size else float("nan")


def tau_for_miss_rate(scores, target: float) -> float:
    """The largest tau whose miss rate on ``scores`` (``infraction_scores``) is <= ``target``:
    with s sorted and m = floor(target * I) allowed misses, tau is just below s_(m+1) (the
    next float down), so s_(1..m) are missed and the rest are detected (u > tau). With
    target >= 1 every infraction may be missed: tau = max(s)."""
    s = np.sort(np.asarray(scores, dtype=np.float64).ravel())
    if s.size == 0:
        raise AdaRIPError("no infractions to calibrate on: drive more (or harder) validation episodes")
    if not 0.0 <= target <= 1.0:
        raise AdaRIPError(f"target miss rate must be in [0, 1], got {target}")
    m = int(math.floor(target * s.size + 1e-9))
    if m >= s.size:
        return float(s[-1])
    if not np.isfinite(s[m]):
        raise AdaRIPError("an infraction with no decision in its window cannot be detected at this target miss rate")
    return float(np.nextafter(s[m], -np.inf))
