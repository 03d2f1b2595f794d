"""What a session shows, read from step-table rows (``rip_core.loop.schema``): the live
session reads the rows it writes, a replay the rows it reads back, through the same
functions, so the two cannot show one step differently.

A row is a mapping from column to value: a ``step_row`` dict, or a pandas row of a
recording (its array cells then hold numpy object arrays).
"""

from __future__ import annotations

from collections import Counter
from typing import Any, Iterable, Mapping

import numpy as np

from rip_core.names import INFRACTION_KINDS

#: uncertainty scores beyond u(y*) that the step table may carry: the page shows those a
#: row has, with a one-line meaning each
EXTRA_SCORES = {
    "u_cand_max": "max over the candidates of Var_k log q_k(y|x)",
    "u_cand_mean": "mean over the candidates of Var_k log q_k(y|x)",
    "member_spread": "metres between the members' own best plans",
    "dim_nll": "-log q(y*|x) under a single DIM model",
}

Row = Mapping[str, Any]


def number(v: Any) -> float | None:
    """A float cell, None for null or not finite."""
    return None if v is None or not np.isfinite(float(v)) else float(v)


def extra_scores(row: Row) -> dict[str, float | None]:
    """The EXTRA_SCORES a row carries (absent columns are left out; a null is kept)."""
    out = {}
    for k in EXTRA_SCORES:
        try:
            v = row[k]
        except (KeyError, IndexError):
            continue
        out[k] = number(v)
    return out


def infractions_of(row: Row) -> list[str]:
    v = row["infractions"]
    return [] if v is None else [str(k) for k in v]


def event_kinds(row: Row) -> list[str]:
    """The row's events by name, as the loop decided them (``StepRecord.events``:
    ``query``, ``takeover``, ``intervention``, ``hand_back``)."""
    v = row["events"]
    return [] if v is None else [str(k) for k in v]


def row_events(row: Row) -> list[dict[str, Any]]:
    """The event log's entries for one row: its events, then one per infraction."""
    at = {"step": int(row["frame_index"]), "t": float(row["timestamp"]), "driver": str(row["driver"])}
    return [{"kind": k, **at} for k in event_kinds(row)] + [{"kind": "infraction", **at, "what": k} for k in infractions_of(row)]


def label_world(row: Row) -> np.ndarray | None:
    """A decision row's label ``[T, 2]`` in the world frame (its ``decision_pose`` is the
    label's frame), or None without one."""
    from rip_core.world.geometry import ego_to_world

    if row["label_plan"] is None or row["decision_pose"] is None:
        return None
    pose = np.asarray([float(v) for v in row["decision_pose"]])
    return ego_to_world(np.array([np.asarray(p, dtype=np.float64) for p in row["label_plan"]]), pose[:2], float(pose[2]))


def infraction_counts(rows: Iterable[Row]) -> dict[str, int]:
    """Infractions by kind over ``rows`` (every kind listed, 0 where none)."""
    c: Counter = Counter()
    for r in rows:
        c.update(infractions_of(r))
    return {k: int(c.get(k, 0)) for k in INFRACTION_KINDS}


class Timeline:
    """An episode's whole history, as the page draws it: one point per decision with a
    finite u (its t, u, tau, control step and, in a replay, the row's ``frame`` a click
    seeks to), one mark per event. A late viewer gets all of it with the state."""

    def __init__(self, episode: int, frames: bool = False) -> None:
        self.data: dict[str, Any] = {"episode": int(episode), "t": [], "u": [], "tau": [], "step": [], "marks": []}
        if frames:
            self.data["frame"] = []

    def add(self, row: Row, frame: int | None = None) -> None:
        d = self.data
        at = {"t": round(float(row["timestamp"]), 3), "step": int(row["frame_index"])}
        if frame is not None:
            at["frame"] = int(frame)
        u = number(row["u"])
        if bool(row["decision"]) and u is not None:
            tau = number(row["tau"])
            d["t"].append(at["t"])
            d["u"].append(float(f"{u:.4g}"))
            d["tau"].append(None if tau is None else float(f"{tau:.4g}"))
            d["step"].append(at["step"])
            if frame is not None:
                d["frame"].append(int(frame))
        inf = infractions_of(row)
        for kind in event_kinds(row) + (["infraction"] if inf else []):
            d["marks"].append({"kind": kind, **at, "driver": str(row["driver"]), **({"what": ",".join(inf)} if kind == "infraction" else {})})

    def end(self, row: Row, why: str, frame: int | None = None) -> None:
        """The episode ended by itself (success, collision, timeout, the demo's time) at ``row``."""
        at = {"t": round(float(row["timestamp"]), 3), "step": int(row["frame_index"])}
        if frame is not None:
            at["frame"] = int(frame)
        self.data["marks"].append({"kind": "episode_end", **at, "driver": str(row["driver"]), "what": why})


def shown(row: Row, decision: Row | None, num_members: int) -> dict[str, Any]:
    """The state's view of the step the scene draws: ``row`` (the step) and ``decision``
    (the decision whose plans are shown; None: none yet). ``num_members``: K before any
    decision."""
    has_plan = decision is not None and decision["candidates"] is not None
    return {
        "t": round(float(row["timestamp"]), 3),
        "speed": float(row["ego_speed"]),
        "position": [float(row["ego_x"]), float(row["ego_y"])],
        "heading": float(row["ego_heading"]),
        "driver": str(row["driver"]),
        "tau": number(row["tau"]),
        "u": None if decision is None else number(decision["u"]),
        "num_candidates": int(len(decision["candidates"])) if has_plan else 0,
        "num_members": int(len(decision["loglik"])) if has_plan and decision["loglik"] is not None else int(num_members),
        "scores": {} if decision is None else extra_scores(decision),
    }
