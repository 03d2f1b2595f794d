"""The one step table: ``STEP_TABLE`` declares every column once (name, type, shape,
meaning), and ``step_row(record)`` fills one row from one ``StepRecord``.

``COLUMNS`` (meta/info.json's descriptions), the arrow schema (``step_schema``), the
LeRobot ``features`` and ``step_row``'s keys all come from the table. The recorder
(``rip_core.recording``) writes every column; the benchmark's step table
(``rip_core.bench.runner``) writes ``rip_core.bench.publish.STEP_COLUMNS``, the table's
columns less the candidate arrays, the other cars, the route goals and the chosen plan (they would make a
1620-episode run's table hundreds of MB), next to its job keys ``method`` and ``trial``. Either way a column has one name, one type and one
meaning. Array columns hold nested lists; ``null`` where a step has no such value (no
decision at this control step, no label, no uncertainty).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from .types import StepRecord

@dataclass(frozen=True)
class Column:
    """One column of the step table.

    ``dtype`` is the innermost element's type (``int64``, ``float64``, ``float32``, ``bool``,
    ``string``, ``binary``: bytes); ``shape`` has one entry per list axis: an int where the size is fixed, a
    letter where it varies per row (M vehicles, N candidates, K members, T plan positions,
    G goals, I infractions, E events); ``()`` is a scalar. ``axes`` names the axes (LeRobot's
    ``names``), ``empty`` is the value of a step that has none (no decision, no label), and
    ``recorder`` marks the columns the recorder fills itself (its counters, the decision's
    observation), which ``step_row`` leaves out."""

    name: str
    dtype: str
    shape: tuple = ()
    doc: str = ""
    axes: "tuple[str, ...] | None" = None
    empty: Any = None
    recorder: bool = False

    @property
    def type_name(self) -> str:
        """The arrow type spelled out: ``list<list<float32>>`` for ``float32`` of shape ``(T, 2)``."""
        t = self.dtype
        for _ in self.shape:
            t = f"list<{t}>"
        return t


_XY = ("x, y",)

#: THE step table: every column once, in file order (name, dtype, shape, meaning, axis names,
#: empty value). Everything else here is derived from it.
STEP_TABLE: tuple[Column, ...] = (
    Column("episode_index", "int64", (), "episode number within the recording (0, 1, ...)", recorder=True),
    Column("frame_index", "int64", (), "control step within the episode (0, 1, ...)"),
    Column("index", "int64", (), "row number over the whole recording", recorder=True),
    Column("timestamp", "float32", (), "simulated time at the step's start [s]: frame_index / fps, from 0 (LeRobot's timestamp; the time the step's observation was made). The ego_* columns are the pose at the step's end, 1/fps later"),
    Column("wall_time", "float64", (), "unix time the step was recorded [s]"),
    Column("task", "string", (), "task id (e.g. Town-v0)"),
    Column("seed", "int64", (), "episode seed"),
    Column("model_version", "int64", (), "AdaRIP model version that planned this step (0 = as loaded)"),
    Column("decision", "bool", (), "the agent decided (planned) at this step"),
    Column("ego_x", "float64", (), "ego x after the step, world frame [m]"),
    Column("ego_y", "float64", (), "ego y after the step, world frame [m]"),
    Column("ego_heading", "float64", (), "ego heading after the step [rad]"),
    Column("ego_speed", "float64", (), "ego speed after the step [m/s]"),
    Column("ego_s", "float64", (), "progress along the route [m]"),
    Column("acceleration", "float64", (), "commanded acceleration [m/s^2]"),
    Column("steering", "float64", (), "commanded steering [rad]"),
    Column("traffic", "float32", ("M", 4), "other vehicles after the step (x, y, heading, speed)", ("vehicle", "x, y, heading, speed"), []),
    Column("candidates", "float32", ("N", "T", 2), "ego-frame candidate plans (decision steps)", ("candidate", "t", *_XY)),
    Column("loglik", "float32", ("K", "N"), "log q_k(y_n|x) of every candidate under every member", ("member", "candidate")),
    Column("score", "float32", ("N",), "aggregated objective of every candidate", ("candidate",)),
    Column("chosen", "int64", (), "index of the chosen plan y* in candidates (-1: no decision)", empty=-1),
    Column("plan", "float32", ("T", 2), "the chosen plan y*, ego frame", ("t", *_XY)),
    Column("u", "float64", (), "Var_k log q_k(y*|x), Eq. (var) (null: no decision, or no uncertainty)"),
    Column("tau", "float64", (), "AdaRIP query threshold in force (null: none)"),
    Column("driver", "string", (), "who drove this step: rip, person, autopilot, fallback, or the agent's name"),
    Column("query", "bool", (), "AdaRIP queried the expert at this step (u > tau)", empty=False),
    Column("intervention_start", "bool", (), "an expert or person took control at this step", empty=False),
    Column("intervention_end", "bool", (), "control returned to the agent at this step (hand-back)", empty=False),
    Column("waiting", "bool", (), "a query or takeover waits for the person's first input: the fallback brakes (driver fallback); not an intervention", empty=False),
    Column("events", "string", ("E",), "the step's events by name (StepRecord.events): query, takeover (a person took the wheel), intervention (an expert did), hand_back", ("event",), []),
    Column("label_plan", "float32", ("T", 2), "the expert's/person's driven future from this decision step, ego frame (demonstration label y)", ("t", *_XY)),
    Column("infractions", "string", ("I",), "infractions new at this step (collision, offroad, lane_invasion, wrong_way)", ("infraction",), []),
    Column("loglik_chosen", "float64", ("K",), "log q_k(y*|x) of the chosen plan under every member (decision steps)", ("member",)),
    Column("score_chosen", "float64", (), "the aggregated objective of y*"),
    Column("plan_ms", "float64", (), "wall ms of the decision (PlanResult.timings total_ms)"),
    Column("goals", "float32", ("G", 2), "the decision's route goals, ego frame (decision steps)", ("goal", *_XY)),
    Column("decision_pose", "float64", (3,), "the ego pose before a decision step (StepRecord.decision_pose): the frame of its plans, goals and label (null between decisions)", ("x", "y", "heading")),
    Column("label_valid", "bool", ("T",), "which positions of label_plan were driven (False: past the episode's end, the last driven position held)", ("t",)),
    Column("label_frame", "int64", (), "the control step at whose end this decision's label became known: its horizon driven (frame + Episode.label_horizon - 1), or the episode's last step (-1: no label)", empty=-1),
    Column("demonstration", "bool", (), "this decision is a labelled demonstration (x, label_plan); AdaRIP's buffer holds the same ones", empty=False),
    Column("intervention", "bool", (), "an expert or person drove instead of the agent's plan (LeRobot's is_intervention)", empty=False),
    Column("pre_intervention", "bool", (), "an agent decision in the PRE_INTERVENTION_S (2 s) before a query or takeover that a person then drove (Sirius; StepRecord.pre_intervention); not before one nobody answered", empty=False),
    Column("action_source", "string", (), "who produced the executed action: rip (the agent's plan), autopilot, person, fallback"),
    Column("action", "float64", (2,), "the executed command (acceleration [m/s^2], steering [rad])", ("acceleration", "steering")),
    Column("proposed_action", "float64", (2,), "the command the agent's plan proposed at this step (acceleration, steering); null: no plan", ("acceleration", "steering")),
    # the decision's objective and uncertainty diagnostics (PlanResult fields)
    Column("goal_term", "float64", (), "w_G log p(G|y*), the goal term of the chosen plan [nats]"),
    Column("prior_term", "float64", (), "the aggregated prior of the chosen plan, (+)_k log q_k(y*|x) [nats]"),
    Column("op_single", "int64", (), "the candidate single (DIM) would choose from the same final candidates and goal term (-1: none)", empty=-1),
    Column("op_bcm", "int64", (), "the candidate BCM would choose (-1: none)", empty=-1),
    Column("op_ma", "int64", (), "the candidate MA would choose (-1: none)", empty=-1),
    Column("op_wcm", "int64", (), "the candidate WCM would choose (-1: none)", empty=-1),
    Column("op_disagree", "bool", (), "single, BCM, MA and WCM do not all choose the same candidate (null: not computed)"),
    Column("goal_argmax_is_choice", "bool", (), "the argmax of the goal term alone is y* (null: not computed)"),
    Column("u_cand_max", "float64", (), "max over the candidates of Var_k log q_k(y_n|x)"),
    Column("u_cand_mean", "float64", (), "mean over the candidates of Var_k log q_k(y_n|x)"),
    Column("member_spread", "float64", (), "mean pairwise average displacement between the members' own best plans [m]"),
    Column("dim_nll", "float64", (), "-log q_DIM(y*|x) under a separate DIM model (null: no DIM model)"),
    # the decision's observation x (World.observe() before the step), stored by the recorder
    Column("obs_raster_bits", "binary", (), "the raster's 0/1 channels (every one but the elevation, channel order), np.packbits over the flattened [C-1, H, W], as the training shards store them (decision steps)", recorder=True),
    Column("obs_elevation", "binary", (), "the raster's elevation channel [H, W], float32 bytes (little-endian); null on a decision step: all zeros (a flat map)", recorder=True),
    Column("obs_ego", "float32", (3,), "the observation's ego state: speed [m/s], yaw rate [rad/s], acceleration [m/s^2] (decision steps)", ("speed", "yaw_rate", "acceleration"), recorder=True),
    Column("obs_command", "int64", (), "the observation's route command (index into rip_core.world.env.COMMANDS; -1: no observation)", empty=-1, recorder=True),
)  # fmt: skip

#: column -> its table entry
COLUMN: dict[str, Column] = {c.name: c for c in STEP_TABLE}


def _describe(c: Column) -> str:
    shape = f" [{', '.join(str(s) for s in c.shape)}]" if c.shape else ""
    return f"{c.type_name}{shape}: {c.doc}"


#: column -> "arrow type [shape]: meaning" (meta/info.json's ``columns``)
COLUMNS: dict[str, str] = {c.name: _describe(c) for c in STEP_TABLE}

#: the columns ``step_row`` fills (all but the recorder's counters), each at its empty value
_EMPTY_ROW: dict[str, Any] = {c.name: c.empty for c in STEP_TABLE if not c.recorder}

#: the decision's objective and uncertainty diagnostics (every one a scalar, so the benchmark writes them all)
DIAGNOSTIC_COLUMNS: tuple[str, ...] = (
    "goal_term", "prior_term", "op_single", "op_bcm", "op_ma", "op_wcm", "op_disagree", "goal_argmax_is_choice",
    "u_cand_max", "u_cand_mean", "member_spread", "dim_nll",
)  # fmt: skip


def arrow_type(c: Column) -> Any:
    """The pyarrow type of column ``c``: its dtype, one ``list_`` per axis."""
    import pyarrow as pa

    t = {"int64": pa.int64(), "float64": pa.float64(), "float32": pa.float32(), "bool": pa.bool_(), "string": pa.string(), "binary": pa.binary()}[c.dtype]
    for _ in c.shape:
        t = pa.list_(t)
    return t


def _types() -> dict[str, Any]:
    return {c.name: arrow_type(c) for c in STEP_TABLE}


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
    return {
        c.name: {"dtype": c.dtype, "shape": [s if isinstance(s, int) else None for s in c.shape] or [1],
                 "names": None if c.axes is None else list(c.axes), "description": c.doc}
        for c in STEP_TABLE
    }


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
    """One row of the step table from one ``StepRecord``: every column of ``STEP_TABLE``
    but the recorder's ``episode_index`` and ``index``, at its empty value where the step
    has none. ``label_plan`` and its companions stay empty: a label is known only later
    and is attached to its frame then. A decision's ``PlanResult`` fills the plan columns."""
    p = record.plan
    tr = record.traffic
    row = dict(_EMPTY_ROW)
    values: dict[str, Any] = {
        "frame_index": int(record.step),
        "timestamp": float(np.float32(record.timestamp)),  # the column's float32: live and replay show one value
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
        "tau": _finite(record.tau),
        "driver": str(record.driver),
        "query": bool(record.query),
        "intervention_start": bool(record.intervention_start),
        "intervention_end": bool(record.intervention_end),
        "waiting": bool(record.waiting),
        "events": list(record.events),
        "infractions": list(record.infractions),
        "goals": None if record.goals is None else np.asarray(record.goals, np.float32).astype(np.float64).tolist(),  # float32 exact: the observation's
        "decision_pose": None if record.decision_pose is None else [float(v) for v in record.decision_pose],
        "intervention": bool(record.intervention),
        "action_source": str(record.source),
        "action": [float(record.acceleration), float(record.steering)],
        "proposed_action": None if record.proposed is None else [float(v) for v in record.proposed],
    }
    if p is not None:
        values.update(candidates=array_list(p.candidates), loglik=array_list(p.loglik), score=array_list(np.nan_to_num(p.score, nan=-1e9, neginf=-1e9)),
                      chosen=int(p.chosen), plan=array_list(p.plan), u=_finite(p.u))
        if p.has_uncertainty:
            values.update(loglik_chosen=[float(v) for v in np.asarray(p.loglik_chosen).ravel()], score_chosen=p.score_chosen, plan_ms=_finite(p.total_ms))
        values.update(_diagnostics(p))
    unknown = values.keys() - row.keys()
    if unknown:
        raise KeyError(f"step_row: {sorted(unknown)} are not step-table columns (add them to STEP_TABLE)")
    row.update(values)
    return row


def _diagnostics(p: Any) -> dict[str, Any]:
    """The diagnostic columns of one ``PlanResult`` (not computed: null / -1)."""
    out: dict[str, Any] = {f"op_{k}": int(p.op_choices.get(k, -1)) for k in ("single", "bcm", "ma", "wcm")}
    out.update(goal_term=_finite(p.goal_term), prior_term=_finite(p.prior_term), u_cand_max=_finite(p.u_cand_max),
               u_cand_mean=_finite(p.u_cand_mean), member_spread=_finite(p.member_spread), dim_nll=_finite(p.dim_nll),
               op_disagree=None if p.op_disagree is None else bool(p.op_disagree),
               goal_argmax_is_choice=None if p.goal_argmax_is_choice is None else bool(p.goal_argmax_is_choice))
    return out
