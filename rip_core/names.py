"""The one source of the names the library, the CLI and the dashboard share.

Pure data (no imports), so anything can read it without loading torch or the
simulator: the CLI's ``--help``, the dashboard's request schemas (``app/schemas.py``
builds its ``Literal`` types from these), the benchmark's validation.
"""

from __future__ import annotations

#: learned agent -> its aggregation operator (``rip_core.plan.aggregate``); DIM plans with
#: one model (its own dim.pt; member 0 of an ensemble given explicitly)
AGENT_OPERATORS: dict[str, str] = {
    "dim": "single",  # Deep Imitative Model: one model
    "rip-bcm": "bcm",
    "rip-ma": "ma",
    "rip-wcm": "wcm",
    "rip-cvar": "cvar(0.4)",
    "rip-mv": "mean_var(1.0)",
}
#: the learned agents that plan with the imitative ensemble (DIM and the RIP operators)
RIP_AGENT_NAMES: tuple[str, ...] = tuple(AGENT_OPERATORS)
#: every agent
AGENT_NAMES: tuple[str, ...] = RIP_AGENT_NAMES + ("cil", "autopilot")
#: the planners of ``rip_core.plan.planners.make_planner``
PLANNER_NAMES: tuple[str, ...] = ("gradient", "sample", "library", "hybrid")
#: the gradient planner's Adam loops (``GradientPlanner(fast=...)``, ``RIP_FAST_PLANNER``;
#: ``rip_core.plan.planners.planner_loop`` picks one): compiled with numba, torch ops with
#: closed-form gradients, and autograd with ``torch.optim.Adam`` (the reference)
PLANNER_LOOPS: tuple[str, ...] = ("numba", "torch", "autograd")
#: who answers AdaRIP's queries: nobody (off), a person (human), the autopilot
QUERY_MODES: tuple[str, ...] = ("off", "human", "autopilot")
#: which expert-driven decisions become AdaRIP demonstrations (``AdaRIPConfig.label_rule``;
#: the first is the default): only those whose whole horizon the expert drove, or every one
LABEL_RULES: tuple[str, ...] = ("expert", "driven")
#: when ``rip adapt`` fine-tunes while adapting (``AdaptExperiment.update``): after every
#: query (Algorithm 2), at every episode's end, or exactly when the buffer first holds n
ADAPT_UPDATE_MODES: tuple[str, ...] = ("query", "episode", "at-n")

#: how AdaRIP's fine-tune shows the K members the buffer (``AdaRIPConfig.demos``): all of it to
#: every member, or each member its own bootstrap of it (the paper's Alg. 1 line 3)
FINETUNE_DEMOS: tuple[str, ...] = ("shared", "bootstrap")
#: which weights AdaRIP's fine-tune moves (``AdaRIPConfig.part``), each the parameter-name
#: prefixes of ``ImitativeModel`` it trains: every weight; the perception (raster and ego
#: encoder); the plan decoder (its initial state, GRU and output heads); the output heads alone
FINETUNE_PARTS: dict[str, tuple[str, ...]] = {
    "all": ("",),
    "encoder": ("encoder.",),
    "decoder": ("h0_fc.", "gru.", "mu_head.", "scale_head."),
    "heads": ("mu_head.", "scale_head."),
}
#: infraction kinds of ``rip_core.world.monitor``
INFRACTION_KINDS: tuple[str, ...] = ("collision", "offroad", "lane_invasion", "wrong_way")
#: high-level route commands of an ``Observation`` (``command`` indexes this; CIL's branches)
COMMANDS: tuple[str, ...] = ("follow", "left", "right", "straight")

#: the planners' goal likelihoods log p(G|y) (``rip_core.plan.aggregate.goal_term``)
GOAL_LIKELIHOODS: tuple[str, ...] = ("lane", "route", "points")
#: the default goal likelihood of the planners and the CLI. "lane" lets the prior decide,
#: but with the shipped models rip-wcm collided on 4 of 8 held-out Town seeds with it
#: against 1 of 8 with "route" (README, "Goal likelihood")
DEFAULT_GOAL: str = "route"
