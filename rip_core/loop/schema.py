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
    "label_valid": "list<bool> [T]: which positions of label_plan were driven (False: past the episode's end, the last driven position held)",
    "demonstration": "bool: this decision is a labelled demonstration (x, label_plan); AdaRIP's buffer holds the same ones",
    "intervention": "bool: an expert or person drove instead of the agent's plan (LeRobot's is_intervention)",
    "pre_intervention": "bool: an agent decision in the PRE_INTERVENTION_S (2 s) before a person took over (Sirius)",
    "action_source": "string: who produced the executed action: rip (the agent's plan), autopilot, person, fallback",
    "action": "list<float64> [2]: the executed command (acceleration [m/s^2], steering [rad])",
    "proposed_action": "list<float64> [2]: the command the agent's plan proposed at this step (acceleration, steering); null: no plan",
}

#: the arrow types' LeRobot v3 dtype names, and each column's shape and axis names
#: (``features`` of meta/info.json). Variable sizes: M vehicles, N candidates, K members,
#: T plan positions, G goals -> ``null`` in the shape.
_FEATURE_SHAPES: dict[str, tuple[tuple, "list[str] | None"]] = {
    "traffic": ((None, 4), ["vehicle", "x, y, heading, speed"]),
    "candidates": ((None, None, 2), ["candidate", "t", "x, y"]),
    "loglik": ((None, None), ["member", "candidate"]),
    "score": ((None,), ["candidate"]),
    "plan": ((None, 2), ["t", "x, y"]),
    "label_plan": ((None, 2), ["t", "x, y"]),
    "label_valid": ((None,), ["t"]),
    "infractions": ((None,), ["infraction"]),
    "loglik_chosen": ((None,), ["member"]),
    "goals": ((None, 2), ["goal", "x, y"]),
    "action": ((2,), ["acceleration", "steering"]),
    "proposed_action": ((2,), ["acceleration", "steering"]),
}

#: the benchmark's step table: the scalar columns (plus its job keys method, trial)
BENCH_COLUMNS: tuple[str, ...] = (
    "task", "frame_index", "timestamp", "ego_x", "ego_y", "ego_heading", "ego_speed", "acceleration", "steering",
    "ego_s", "driver", "decision", "infractions", "u", "loglik_chosen", "score_chosen", "plan_ms",
    "tau", "model_version", "query", "intervention_start", "intervention_end",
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
        "plan_ms": pa.float64(), "goals": l2, "label_valid": pa.list_(pa.bool_()), "demonstration": pa.bool_(),
        "intervention": pa.bool_(), "pre_intervention": pa.bool_(), "action_source": pa.string(),
        "action": pa.list_(pa.float64()), "proposed_action": pa.list_(pa.float64()),
    }  # fmt: skip
    assert list(t) == list(COLUMNS)
    return t


def step_schema(columns: "tuple[str, ...] | list[str] | None" = None, prefix: "list[tuple[str, Any]] | None" = None):
    """The pyarrow schema of ``columns`` (default all), after ``prefix`` fields (the
    benchmark's job keys)."""
    import pyarrow as pa

    t = _types()
    return pa.schema([pa.field(k, v) for k, v in (prefix or [])] + [pa.field(c, t[c]) for c in (columns or COLUMNS)])


def features() -> dict[str, dict[str, Any]]:
    """Every column as LeRobot v3 declares its ``features``: ``{name: {"dtype", "shape",
    "names", "description"}}`` (dtype of the innermost element; shape ``[1]`` for a
    scalar, ``null`` for a size that varies per row)."""
    import pyarrow as pa

    out = {}
    for name, t in _types().items():
        inner = t
        while pa.types.is_list(inner):
            inner = inner.value_type
        dtype = {"float": "float32", "double": "float64"}.get(str(inner), str(inner))
        shape, names = _FEATURE_SHAPES.get(name, ((1,), None))
        out[name] = {"dtype": dtype, "shape": list(shape), "names": names, "description": COLUMNS[name].split(": ", 1)[1]}
    return out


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
        "label_valid": None,
        "demonstration": False,  # set with the label, known T steps later
        "intervention": bool(record.intervention),
        "pre_intervention": False,  # set when a person takes over within PRE_INTERVENTION_S
        "action_source": str(record.source),
        "action": [float(record.acceleration), float(record.steering)],
        "proposed_action": None if record.proposed is None else [float(v) for v in record.proposed],
    }
    if p is not None:
        row.update(candidates=array_list(p.candidates), loglik=array_list(p.loglik), score=array_list(np.nan_to_num(p.score, nan=-1e9, neginf=-1e9)),
                   chosen=int(p.chosen), plan=array_list(p.plan), u=_finite(p.u))
        if p.has_uncertainty:
            row.update(loglik_chosen=[float(v) for v in np.asarray(p.loglik_chosen).ravel()], score_chosen=p.score_chosen, plan_ms=_finite(p.total_ms))
    return row
