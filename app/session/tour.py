"""The Demo's tour: a live session that walks ``DEMO_TOUR`` and ends with a summary.

Town first (its u is the baseline), then an OOD scene where u rises and RIP asks for help
(the autopilot answers; its decisions become AdaRIP's demonstrations), then AdaRIP's
update and the same OOD scene again. The scenes are ones where the autopilot is sound:
tests/test_app.py drives each with the autopilot alone, and the whole tour (slow).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from .adaptation import effect_line
from .config import ModelCache, SessionConfig
from .live import LiveSession

DEMO_TOUR: tuple[dict, ...] = (
    {"stage": "town", "task": "Town-v0", "seed": 0, "what": "Town, where the models were trained (its u is the baseline)"},
    {"stage": "ood", "task": "AbnormalTurns1-v0", "seed": 0, "what": "an unfamiliar scene (OOD): u rises; above tau RIP asks for help and the autopilot drives"},
    {"stage": "adapted", "task": "AbnormalTurns1-v0", "seed": 0, "what": "the same scene after AdaRIP's update on the autopilot's demonstrations"},
)
DEMO_TASKS = tuple(dict.fromkeys(st["task"] for st in DEMO_TOUR))  # the tasks it visits

__all__ = ["DEMO_TASKS", "DEMO_TOUR", "TourSession"]


class TourSession(LiveSession):
    """The Demo (``SessionConfig.demo``): each stage runs ``cfg.demo_seconds`` simulated
    seconds (or to its episode's end); the adapted stage first runs AdaRIP's update (the
    run loop waits for it); after the last stage the session is ``done`` with a summary.
    A reset starts the tour again (the model stays adapted)."""

    def __init__(self, cfg: SessionConfig, models: ModelCache, recordings_root: Path, viser_server=None, sid: str | None = None) -> None:
        self.tour = [dict(st) for st in DEMO_TOUR]
        self.tour_i = 0
        self.tour_log: list[dict] = []  # one entry per finished stage
        self.tour_summary: str | None = None
        cfg.demo = True
        cfg.task, cfg.seed = self.tour[0]["task"], int(self.tour[0]["seed"])
        super().__init__(cfg, models, recordings_root, viser_server=viser_server, sid=sid)

    def _refusal(self) -> str | None:
        if self.tour_i >= len(self.tour):
            return "the demo is over: Repeat the demo (or Reset) starts its tour again"
        return None

    def _episode_over(self) -> bool:
        return self.episode.done or self.episode.world.t >= self.cfg.demo_seconds

    def _held(self) -> bool:
        return self.adapting  # the demo's update: the next stage waits for it

    def _restart(self, seed: int | None, task: str | None) -> None:
        if task is not None:  # a task of the user's choosing: a plain episode of it
            super()._restart(seed, task)
            return
        self.tour_i, self.tour_log, self.tour_summary = 0, [], None
        first = self.tour[0]
        self._new_episode(first["task"], int(first["seed"]) if seed is None else seed)

    def _after_episode(self, why: str, who: str) -> None:
        """A stage ended: log it, then start the next one, or end the tour with a summary."""
        recs = self.episode.records
        us = np.array([r.u for r in recs if r.decision and r.u is not None and np.isfinite(r.u)], dtype=np.float64)
        st = self.tour[self.tour_i]
        self.tour_log.append({
            "stage": st["stage"], "task": st["task"], "seed": int(st["seed"]), "end": why, "driver": who,
            "t": round(float(self.episode.world.t), 1), "decisions": int(len(us)),
            "u_median": None if not len(us) else round(float(np.median(us)), 3),
            "u_p90": None if not len(us) else round(float(np.percentile(us, 90)), 3),
            "queries": int(sum(1 for r in recs if r.query)),
            "expert_steps": int(sum(1 for r in recs if r.driver == "autopilot")),
            "steps": len(recs),
            "rip_steps": int(sum(1 for r in recs if r.driver == "rip")),
            # a collision or leaving the road while the autopilot drove (it must not happen)
            "autopilot_crashes": int(sum(1 for r in recs if r.driver == "autopilot" and {"collision", "offroad"} & set(r.infractions))),
            "model_version": int(self.ada.model_version) if self.ada else 0,
            "tau": float(self.ada.cfg.tau) if self.ada else None,
        })
        self.tour_i += 1
        if self.tour_i >= len(self.tour):
            self.mode = "done"
            self.tour_summary = self._summary()
            self.reason = "the Demo is over: its result is shown over the scene (Repeat the demo starts it again)"
            return
        nxt = self.tour[self.tour_i]
        self._new_episode(nxt["task"], int(nxt["seed"]))
        if nxt["stage"] == "adapted" and self.ada is not None:
            if self.ada.buffer and not self.adapting:
                self.adapt(background=True)  # the run loop holds the demo until it is done
            elif not self.ada.buffer:
                self.tour_log[-1]["note"] = "no demonstrations: RIP never asked for help, nothing to adapt on"

    def _summary(self) -> str:
        by = {e["stage"]: e for e in self.tour_log}
        parts = []
        if "ood" in by and "adapted" in by and by["ood"]["u_median"] is not None and by["adapted"]["u_median"] is not None:
            b, a = by["ood"], by["adapted"]
            parts.append(effect_line({"model_version": a["model_version"], "before": b, "after": a}).capitalize())
        for e in self.tour_log:
            u = "—" if e["u_median"] is None else f"{e['u_median']:.3g}"
            name = {"town": "Town", "ood": e["task"].removesuffix("-v0"), "adapted": f"same scene, model v{e['model_version']}"}.get(e["stage"], e["stage"])
            p90 = "" if e["u_p90"] is None else f" (p90 {e['u_p90']:.3g})"
            parts.append(f"{name}: median u {u}{p90}, {e['queries']} queries, {e['end'].replace('_', ' ')}")
        return "; ".join(parts) + (f" (tau {self.tour_log[-1]['tau']:.3g})" if self.tour_log and self.tour_log[-1]["tau"] is not None else "")

    def drive_to_end(self) -> list[dict[str, Any]]:
        """Drive the whole tour on the calling thread, decision by decision, waiting out
        each AdaRIP update (a headless run: no client, no pacing) -> the stages' log."""
        while self.tour_i < len(self.tour):
            while self.adapting:
                time.sleep(0.1)
            self.step_decision()
            self.pause()
        return self.tour_log

    def tour_state(self) -> dict[str, Any] | None:
        return {"stage": self.tour_i, "stages": self.tour, "log": self.tour_log, "summary": self.tour_summary, "adapting": self.adapting}
