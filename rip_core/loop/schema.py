"""The one step table: column names, types and ``step_row(record)``.

A row is one ``StepRecord`` (one control step). The recorder
(``rip_core.recording``) writes every column; the benchmark's step table
(``rip_core.bench.runner``) writes ``BENCH_COLUMNS``, the scalar ones (the arrays
of every candidate would make a 1620-episode run's table hundreds of MB), next to
its job keys ``method`` and ``trial``. Either way a column has one name, one type
and one meaning. Array columns hold nested lists; ``null`` where a step has no such
value (no decision at this control step, no label, no uncertainty).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from .types import StepRecord

#: column -> "arrow type: description"
COLUMNS: dict[str, str] = {
    "episode_index": "int64: episode number within the recording (0, 1, ...)",
    "frame_index": "int64: control step within the episode (0, 1, ...)",
    "index": "int64: row number over the whole recording",
    "timestamp": "float64: simulated time after the step [s]",
    "wall_time": "float64: unix time the step was recorded [s]",
    "task": "string: task id (e.g. Town-v0)",
    "seed": "int64: episode seed",
    "model_version": "int64: AdaRIP model version that planned this step (0 = as loaded)",
    "decision": "bool: the agent decided (planned) at this step",
    "ego_x": "float64: ego x after the step, world frame [m]",
    "ego_y": "float64: ego y after the step, world frame [m]",
    "ego_heading": "float64: ego heading after the step [rad]",
    "ego_speed": "float64: ego speed after the step [m/s]",
    "ego_s": "float64: progress along the route [m]",
    "acceleration": "float64: commanded acceleration [m/s^2]",
    "steering": "float64: commanded steering [rad]",
    "traffic": "list<list<float32>> [M, 4]: other vehicles after the step (x, y, heading, speed)",
    "candidates": "list<list<list<float32>>> [N, T, 2]: ego-frame candidate plans (decision steps)",
    "loglik": "list<list<float32>> [K, N]: log q_k(y_n|x) of every candidate under every member",
    "score": "list<float32> [N]: aggregated objective of every candidate",
    "chosen": "int64: index of the chosen plan y* in candidates (-1: no decision)",
    "plan": "list<list<float32>> [T, 2]: the chosen plan y*, ego frame",
    "u": "float64: Var_k log q_k(y*|x), Eq. (var) (null: no decision, or no uncertainty)",
    "tau": "float64: AdaRIP query threshold in force (null: none)",
    "driver": "string: who drove this step: rip, person, autopilot, fallback, or the agent's name",
    "query": "bool: AdaRIP queried the expert at this step (u > tau)",
    "intervention_start": "bool: an expert or person took control at this step",
    "intervention_end": "bool: control returned to the agent at this step (hand-back)",
    "label_plan": "list<list<float32>> [T, 2]: the expert's/person's driven future from this decision step, ego frame (demonstration label y)",
    "infractions": "list<string>: infractions new at this step (collision, offroad, lane_invasion, wrong_way)",
    "loglik_chosen": "list<float64> [K]: log q_k(y*|x) of the chosen plan under every member (decision steps)",
    "score_chosen": "float64: the aggregated objective of y*",
    "plan_ms": "float64: wall ms of the decision (PlanResult.timings total_ms)",
    "goals": "list<list<float32>> [G, 2]: the decision's route goals, ego frame (decision steps)",
    # -- issue 12: objective and uncertainty diagnostics of the decision (PlanResult fields)
    "goal_term": "float64: w_G log p(G|y*), the goal term of the chosen plan [nats]",
    "prior_term": "float64: the aggregated prior of the chosen plan, (+)_k log q_k(y*|x) [nats]",
    "op_single": "int64: the candidate single (DIM) would choose from the same final candidates and goal term (-1: none)",
    "op_bcm": "int64: the candidate BCM would choose (-1: none)",
    "op_ma": "int64: the candidate MA would choose (-1: none)",
    "op_wcm": "int64: the candidate WCM would choose (-1: none)",
    "op_disagree": "bool: single, BCM, MA and WCM do not all choose the same candidate (null: not computed)",
    "goal_argmax_is_choice": "bool: the argmax of the goal term alone is y* (null: not computed)",
    "u_cand_max": "float64: max over the candidates of Var_k log q_k(y_n|x)",
    "u_cand_mean": "float64: mean over the candidates of Var_k log q_k(y_n|x)",
    "member_spread": "float64: mean pairwise average displacement between the members' own best plans [m]",
    "dim_nll": "float64: -log q_DIM(y*|x) under a separate DIM model (null: no DIM model)",
}

#: the issue-12 diagnostic columns (every one a scalar, so the benchmark writes them all)
DIAGNOSTIC_COLUMNS: tuple[str, ...] = (
    "goal_term", "prior_term", "op_single", "op_bcm", "op_ma", "op_wcm", "op_disagree", "goal_argmax_is_choice",
    "u_cand_max", "u_cand_mean", "member_spread", "dim_nll",
)  # fmt: skip

#: the benchmark's step table: the scalar columns (plus its job keys method, trial)
BENCH_COLUMNS: tuple[str, ...] = (
    "task", "frame_index", "timestamp", "ego_x", "ego_y", "ego_heading", "ego_speed", "acceleration", "steering",
    "ego_s", "driver", "decision", "infractions", "u", "loglik_chosen", "score_chosen", "plan_ms",
    "tau", "model_version", "query", "intervention_start", "intervention_end",
    *DIAGNOSTIC_COLUMNS,
)  # fmt: skip


def _types() -> dict[str, Any]:
    import pyarrow as pa

    f32 = pa.float32()
    l1, l2, l3 = pa.list_(f32), pa.list_(pa.list_(f32)), pa.list_(pa.list_(pa.list_(f32)))
    t = {
        "episode_index": pa.int64(), "frame_index": pa.int64(), "index": pa.int64(), "timestamp": pa.float64(),
        "wall_time": pa.float64(), "task": pa.string(), "seed": pa.int64(), "model_version": pa.int64(),
        "decision": pa.bool_(), "ego_x": pa.float64(), "ego_y": pa.float64(), "ego_heading": pa.float64(),
        "ego_speed": pa.float64(), "ego_s": pa.float64(), "acceleration": pa.float64(), "steering": pa.float64(),
        "traffic": l2, "candidates": l3, "loglik": l2, "score": l1, "chosen": pa.int64(), "plan": l2,
        "u": pa.float64(), "tau": pa.float64(), "driver": pa.string(), "query": pa.bool_(),
        "intervention_start": pa.bool_(), "intervention_end": pa.bool_(), "label_plan": l2,
        "infractions": pa.list_(pa.string()), "loglik_chosen": pa.list_(pa.float64()), "score_chosen": pa.float64(),
        "plan_ms": pa.float64(), "goals": l2,
        # issue 12 diagnostics
        "goal_term": pa.float64(), "prior_term": pa.float64(), "op_single": pa.int64(), "op_bcm": pa.int64(),
        "op_ma": pa.int64(), "op_wcm": pa.int64(), "op_disagree": pa.bool_(), "goal_argmax_is_choice": pa.bool_(),
        "u_cand_max": pa.float64(), "u_cand_mean": pa.float64(), "member_spread": pa.float64(), "dim_nll": pa.float64(),
    }  # fmt: skip
    assert list(t) == list(COLUMNS)
    return t


def step_schema(columns: "tuple[str, ...] | list[str] | None" = None, prefix: "list[tuple[str, Any]] | None" = None):
    """The pyarrow schema of ``columns`` (default all), after ``prefix`` fields (the
    benchmark's job keys)."""
    import pyarrow as pa

    t = _types()
    return pa.schema([pa.field(k, v) for k, v in (prefix or [])] + [pa.field(c, t[c]) for c in (columns or COLUMNS)])


def array_list(a: Any) -> Any:
    """An array as nested lists of floats rounded to 4 decimals (float32 precision, compact JSON)."""
    if a is None:
        return None
    return np.round(np.asarray(a, dtype=np.float32).astype(np.float64), 4).tolist()


def _finite(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if np.isfinite(x) else None


def step_row(record: StepRecord, *, task: str, seed: int, wall_time: float | None = None) -> dict[str, Any]:
    """One row of the step table from one ``StepRecord`` (every column but the recorder's
    ``episode_index`` and ``index``; ``label_plan`` stays null: a label is known only T
    steps later and is attached to its frame then). A decision's ``PlanResult`` fills the
    plan columns."""
    p = record.plan
    tr = record.traffic
    row: dict[str, Any] = {
        "frame_index": int(record.step),
        "timestamp": float(record.t),
        "wall_time": time.time() if wall_time is None else float(wall_time),
        "task": str(task),
        "seed": int(seed),
        "model_version": int(record.model_version),
        "decision": bool(record.decision),
        "ego_x": record.position[0],
        "ego_y": record.position[1],
        "ego_heading": record.heading,
        "ego_speed": record.speed,
        "ego_s": record.s,
        "acceleration": record.acceleration,
        "steering": record.steering,
        "traffic": array_list(tr) if len(tr) else [],
        "candidates": None,
        "loglik": None,
        "score": None,
        "chosen": -1,
        "plan": None,
        "u": None,
        "tau": _finite(record.tau),
        "driver": str(record.driver),
        "query": bool(record.query),
        "intervention_start": bool(record.intervention_start),
        "intervention_end": bool(record.intervention_end),
        "label_plan": None,
        "infractions": list(record.infractions),
        "loglik_chosen": None,
        "score_chosen": None,
        "plan_ms": None,
        "goals": None if record.goals is None else array_list(record.goals),
        # issue 12 diagnostics (null / -1 without a decision)
        **{c: None for c in DIAGNOSTIC_COLUMNS},
        "op_single": -1, "op_bcm": -1, "op_ma": -1, "op_wcm": -1,
    }
    if p is not None:
        row.update(candidates=array_list(p.candidates), loglik=array_list(p.loglik), score=array_list(np.nan_to_num(p.score, nan=-1e9, neginf=-1e9)),
                   chosen=int(p.chosen), plan=array_list(p.plan), u=_finite(p.u))
        if p.has_uncertainty:
            row.update(loglik_chosen=[float(v) for v in np.asarray(p.loglik_chosen).ravel()], score_chosen=p.score_chosen, plan_ms=_finite(p.total_ms))
        row.update(_diagnostics(p))
    return row


def _diagnostics(p: Any) -> dict[str, Any]:
    """The issue-12 diagnostic columns of one ``PlanResult`` (missing fields: null / -1)."""
    choices = getattr(p, "op_choices", None) or {}
    out: dict[str, Any] = {f"op_{k}": int(choices.get(k, -1)) for k in ("single", "bcm", "ma", "wcm")}
    for c in ("goal_term", "prior_term", "u_cand_max", "u_cand_mean", "member_spread", "dim_nll"):
        out[c] = _finite(getattr(p, c, None))
    for c in ("op_disagree", "goal_argmax_is_choice"):
        v = getattr(p, c, None)
        out[c] = None if v is None else bool(v)
    return out
