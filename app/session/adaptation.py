"""What AdaRIP's update did on a scene, for the page and the API: u on the adapted scene
(a task and seed) before and after the update, as the median over an episode (or a
stage of the Demo's tour), with the model version that planned and who drove.

``measure(records, version)`` reads one episode's step records (of one model version);
``SceneLog`` keeps a measure per ended episode and version; ``effect`` compares the
current scene's latest measure of the current version with its latest of an earlier one.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

__all__ = ["SceneLog", "effect", "effect_line", "measure"]


def measure(records: Sequence, version: int | None = None) -> dict[str, Any] | None:
    """The median u(y*) over the decisions of ``records`` planned by model ``version``
    (None: every version), and who drove those steps -> ``{"model_version", "u_median",
    "decisions", "steps", "rip_steps"}``; None without a finite u."""
    rows = [r for r in records if version is None or r.model_version == version]
    us = sorted(float(r.u) for r in rows if r.decision and r.u is not None and math.isfinite(r.u))
    if not us:
        return None
    m = len(us) // 2
    med = us[m] if len(us) % 2 else 0.5 * (us[m - 1] + us[m])
    return {
        "model_version": int(version if version is not None else rows[-1].model_version),
        "u_median": round(med, 4),
        "decisions": len(us),
        "steps": len(rows),
        "rip_steps": sum(1 for r in rows if r.driver == "rip"),
    }


class SceneLog:
    """The measures of ended episodes: ``(task, seed) -> [measure, ...]`` in the order
    they ended (one per model version that planned in the episode)."""

    def __init__(self) -> None:
        self.by_scene: dict[tuple[str, int], list[dict[str, Any]]] = {}

    def add_episode(self, task: str, seed: int, records: Sequence) -> None:
        for v in sorted({int(r.model_version) for r in records}):
            m = measure(records, v)
            if m is not None:
                self.by_scene.setdefault((task, int(seed)), []).append(m)


def effect(log: SceneLog, task: str, seed: int, records: Sequence, version: int) -> dict[str, Any] | None:
    """u on the scene (``task``, ``seed``) before and after the update to ``version``:
    ``after`` is the running episode's measure under ``version`` (else the latest ended
    one), ``before`` the latest measure under an earlier version (the running episode's
    included, for an update made mid-episode) in which RIP drove (else the latest). None
    before the first update."""
    if version < 1:
        return None
    past = log.by_scene.get((task, int(seed)), [])
    now = [m for m in (measure(records, v) for v in sorted({int(r.model_version) for r in records})) if m is not None]
    after = next((m for m in reversed(now) if m["model_version"] == version), None)
    if after is None:
        after = next((m for m in reversed(past) if m["model_version"] == version), None)
    earlier = [m for m in past + now if m["model_version"] < version]
    # RIP's own drive of the scene first: a drive the person or the autopilot made whole
    # shows RIP's u along their path, not where RIP goes
    before = next((m for m in reversed(earlier) if m["rip_steps"] > 0), earlier[-1] if earlier else None)
    ratio = None
    if before is not None and after is not None and before["u_median"] > 0:
        ratio = round(after["u_median"] / before["u_median"], 3)
    return {"task": task, "seed": int(seed), "model_version": int(version), "before": before, "after": after, "ratio": ratio}


def effect_line(e: dict[str, Any] | None) -> str:
    """One line: did the update lower u on the scene, and did it change who drove."""
    if e is None:
        return "no update yet"
    b, a = e["before"], e["after"]
    if b is None or a is None:
        return f"model v{e['model_version']}: no {'earlier' if b is None else 'adapted'} drive of this scene to compare with"
    lowered = "lowered" if a["u_median"] < b["u_median"] else "did not lower"
    share = lambda m: m["rip_steps"] / max(m["steps"], 1)
    drove = "RIP drove more of it" if share(a) > share(b) else ("RIP drove less of it" if share(a) < share(b) else "who drove did not change")
    return (
        f"adaptation {lowered} u on this scene: median {b['u_median']:.3g} (v{b['model_version']}) -> {a['u_median']:.3g} (v{a['model_version']}); "
        f"{drove} ({b['rip_steps']}/{b['steps']} -> {a['rip_steps']}/{a['steps']} steps)"
    )
