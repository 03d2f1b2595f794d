"""The one agent factory: an ``AgentSpec`` in, ``(agent, tracker)`` out.

Every consumer that drives a named agent builds it here: ``rip drive``, the benchmark
runner (one spec per job), ``rip adapt`` / ``rip calibrate`` (a fresh RIP agent per
evaluation) and the dashboard session (the agent wrapped in AdaRIP with a person
as expert). The tracker decision is made once: a planner or switching agent gets a
PID ``Tracker``, a direct driver none.

    spec = AgentSpec("rip-wcm", planner="sample", seed=3)
    agent, tracker = build_agent(spec)
    Episode("Town-v0", agent, seed=3, tracker=tracker).run()

It imports ``adarip``, ``plan``, ``learn`` and the rooms below them; the benchmark, the
CLI and the dashboard import it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from .errors import RipError
from .loop.types import agent_kind
from .names import AGENT_NAMES, RIP_AGENT_NAMES

__all__ = ["AgentSpec", "AgentError", "build_agent", "learner_agent", "load_agent"]


class AgentError(RipError, ValueError):
    """An agent spec that cannot be built (unknown name, wrong checkpoint kind, bad K)."""


@dataclass
class AgentSpec:
    """What to build.

    Attributes:
        name:           an agent of ``AGENT_NAMES`` (``dim``, ``rip-wcm``, ..., ``cil``, ``autopilot``).
        checkpoint:     model file (None: the shipped ``rip_core/assets`` model of the agent's kind).
        planner:        planner of the learned agents (``rip_core.plan.planners.PLANNER_NAMES``).
        planner_kwargs: the planner's options (``num_restarts``, ``samples_per_member``, ``goal``, ...).
        seed:           seeds the planner's samples (and AdaRIP's fine-tune).
        operator:       override of the agent's aggregation operator (``"cvar(0.2)"``).
        epsilon:        goal tolerance of log p(G|y) [m].
        K:              ensemble members used (None: all of the model's).
        adarip:         wrap the agent in AdaRIP with this config (``AdaRIPConfig``; None: no
                        wrapper). Its ``query`` picks the expert: ``human``/``off`` a person,
                        ``autopilot`` the autopilot (a person may still take over).
        dim_scorer:     a DIM checkpoint whose NLL of y* a RIP agent records per decision
                        (``PlanResult.dim_nll``, an uncertainty score beyond the paper);
                        ``"shipped"``: the shipped ``dim.pt``; None: none (the ``dim`` agent
                        always records its own).
    """

    name: str
    checkpoint: str | None = None
    planner: str = "gradient"
    planner_kwargs: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    operator: str | None = None
    epsilon: float = 0.5
    K: int | None = None
    adarip: Any = None
    dim_scorer: str | None = None

    @property
    def key(self) -> str:
        return str(self.name).strip().lower()

    @property
    def model_kind(self) -> str | None:
        """The shipped checkpoint kind the agent loads by default (None: the autopilot needs
        none): ``dim`` its own single model (``dim.pt``), ``cil`` the CIL baseline, the RIP
        agents the ensemble."""
        return {"autopilot": None, "cil": "cil", "dim": "dim"}.get(self.key, "ensemble")


def load_agent(spec: AgentSpec, model: Any = None):
    """The spec's agent with its model (no AdaRIP wrapper, no tracker): ``model`` (a
    ``LoadedModel`` the caller holds, e.g. a dashboard's cache) or the checkpoint loaded
    by ``rip_core.learn.checkpoint.load_model``. Raises ``AgentError``."""
    from .plan.agent import make_agent  # torch: loaded when an agent is built, not with the spec

    key = spec.key
    if key not in AGENT_NAMES:
        raise AgentError(f"unknown agent {spec.name!r}; valid agents: {', '.join(AGENT_NAMES)}")
    if key == "autopilot":
        return make_agent(key)
    if model is None:
        from .learn.checkpoint import default_checkpoint, load_model

        path = spec.checkpoint or default_checkpoint(spec.model_kind)
        model = load_model(path)
    else:
        path = model.path
    if (key == "cil") != (model.kind == "cil"):
        raise AgentError(f"agent {key!r} cannot use a {model.kind} checkpoint ({path})")
    if model.kind == "dim" and key != "dim":  # dim with an ensemble given explicitly: member 0
        raise AgentError(f"agent {key!r} needs an ensemble (K > 1), {path} is a single dim model")
    if key == "cil":
        return make_agent(key, model)
    net, norm = model.model, model.normaliser
    K_all = int(model.num_members)
    if spec.K is not None and spec.K != K_all:
        if not 1 <= spec.K <= K_all:
            raise AgentError(f"K must be in 1..{K_all} (the model's ensemble size), got {spec.K}")
        from .learn.models import EnsembleImitativeModel

        net = EnsembleImitativeModel.from_members([net.member(k) for k in range(spec.K)])
        net.eval()
    extra = {}
    if spec.dim_scorer is not None and key != "dim":
        from .learn.checkpoint import default_checkpoint, load_model

        dim = load_model(default_checkpoint("dim") if spec.dim_scorer == "shipped" else spec.dim_scorer)
        if dim.kind != "dim":
            raise AgentError(f"dim_scorer {spec.dim_scorer}: a {dim.kind} checkpoint, not a dim model")
        extra["dim_model"] = dim
    try:
        return make_agent(key, net, planner=spec.planner, epsilon=spec.epsilon, ego_norm=norm, seed=spec.seed, operator=spec.operator, **extra, **spec.planner_kwargs)
    except TypeError as e:  # an option the planner does not take
        raise AgentError(f"planner {spec.planner!r}: {e}") from None


def build_agent(spec: AgentSpec, model: Any = None):
    """-> ``(agent, tracker)``: the spec's agent (wrapped in AdaRIP when ``spec.adarip`` is
    set) and the PID ``Tracker`` that executes its plans (None for a direct driver)."""
    agent = load_agent(spec, model)
    if spec.adarip is not None:
        if spec.key not in RIP_AGENT_NAMES:
            raise AgentError(f"AdaRIP needs a learned (RIP/DIM) agent, got {spec.name!r}")
        from .adarip import AdaRIPAgent, AutopilotExpert, PersonOrAutopilot, PersonExpert

        person = PersonExpert()
        expert = person if spec.adarip.query in ("human", "off") else PersonOrAutopilot(person, AutopilotExpert())
        agent = AdaRIPAgent(agent, expert=expert, config=spec.adarip)
    if agent_kind(agent) == "direct":
        return agent, None
    from .world.control import Tracker

    return agent, Tracker()


def learner_agent(learner: dict):
    """The learner of a DAgger collection (``rip_core.learn.data.collect``'s
    ``make_learner``): ``learner`` is its ``LearnerConfig`` as a dict (``checkpoint``,
    ``agent``: None for ``dim`` on a DIM checkpoint, else ``rip-wcm``; ``planner``)
    -> ``(agent, tracker)``, on one torch thread (it runs in a collection worker)."""
    import torch

    from .learn.checkpoint import load_model

    torch.set_num_threads(1)
    model = load_model(learner["checkpoint"])
    name = learner["agent"] or ("dim" if model.kind == "dim" else "rip-wcm")
    return build_agent(AgentSpec(name, checkpoint=learner["checkpoint"], planner=learner["planner"]), model)
