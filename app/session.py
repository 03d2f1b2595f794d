"""One dashboard session: one ``rip_core.loop.episode.Episode`` driven step by step, its
AdaRIP wrapper (the person or the autopilot as expert), its recording and its scene.

Wiring only: every number shown is computed in rip_core (``PlanResult``,
``AdaRIPAgent.counters``, ``rip_core.recording``). Thread model: each session
has its own loop thread for "run at a rate"; REST/WS calls step or change it
under the session's lock, so exactly one thing advances the episode at a time.

Modes: ``paused`` | ``running`` | ``waiting`` (AdaRIP asked a person, or a
takeover started, and no input came yet: the loop holds) | ``done`` (episode
over; reset starts the next one). A dashboard "step" is one decision: the
control steps from one agent decision to the next (``EpisodeConfig.decision_hz``).
"""

from __future__ import annotations

import logging
import math
import threading
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rip_core.adarip import PersonOrAutopilot
from rip_core.errors import RipError

log = logging.getLogger("ripdash.session")

DEFAULT_PLANNER = "sample"  # 16 samples per member -> 80 candidates at K = 5, ~4 ms (benchmarks/bench_dashboard.py)
#: the Demo's tour (issue 15): Town, then an OOD scene where u rises and RIP asks for help
#: (the autopilot answers; its decisions become AdaRIP's demonstrations), then AdaRIP's
#: update and the same OOD scene again. The scenes are ones where the autopilot is sound:
#: tests/test_app.py drives each with the autopilot alone, and the whole tour (slow).
DEMO_TOUR: tuple[dict, ...] = (
    {"stage": "town", "task": "Town-v0", "seed": 0, "what": "Town, where the models were trained (its u is the baseline)"},
    {"stage": "ood", "task": "AbnormalTurns1-v0", "seed": 0, "what": "an unfamiliar scene (OOD): u rises; above tau RIP asks for help and the autopilot drives"},
    {"stage": "adapted", "task": "AbnormalTurns1-v0", "seed": 0, "what": "the same scene after AdaRIP's update on the autopilot's demonstrations"},
)
DEMO_TASKS = tuple(dict.fromkeys(st["task"] for st in DEMO_TOUR))  # the tasks it visits
#: the Demo's shortest query (simulated s): one plan horizon, the span a demonstration's label needs
DEMO_MIN_QUERY_S = 4.0
#: uncertainty scores beyond u(y*) that the step table may carry (issue 12's columns): the
#: page shows those a row has, with a one-line meaning each
EXTRA_SCORES = {
    "u_cand_max": "max over the candidates of Var_k log q_k(y|x)",
    "u_cand_mean": "mean over the candidates of Var_k log q_k(y|x)",
    "member_spread": "metres between the members' own best plans",
    "dim_nll": "-log q(y*|x) under a single DIM model",
}
DEMO_SECONDS = 25.0  # simulated seconds on each demo task before the next one


class SessionError(RipError):
    """A request the session cannot honour now (HTTP 409)."""


@dataclass
class SessionConfig:
    task: str = "Town-v0"
    seed: int = 0
    agent: str = "rip-wcm"
    operator: str | None = None  # override of the agent's aggregation operator
    planner: str = DEFAULT_PLANNER
    K: int | None = None  # ensemble members used (None: all of the model's)
    tau: float | None = None  # None: rip_core.adarip.DEFAULT_TAUS[planner]
    query: str = "human"  # off | human | autopilot
    rate_hz: float = 5.0  # decisions per second when running (5 = real time)
    samples_per_member: int = 16  # sample/hybrid planners
    adapt_steps: int = 60  # optimiser steps of "Adapt now"
    demo: bool = False  # a prepared session: the DEMO_TOUR, then a summary
    demo_seconds: float = DEMO_SECONDS  # simulated seconds per demo stage (at most)
    name: str | None = None  # recording folder name (default: date + id)
    record: bool = True
    buffer_cap: int | None = None  # AdaRIP buffer cap (None: rip_core.adarip.DEFAULT_BUFFER_CAP); `rip serve --adarip-buffer`
    buffer_policy: str = "oldest"  # past the cap: oldest | reservoir
    record_candidates: int | None = None  # candidates kept per recorded step (None: all); `rip serve --record-candidates`


class ModelCache:
    """Loaded checkpoints, one per path (a session deep-copies what it adapts)."""

    def __init__(self, default_path: str | None = None) -> None:
        self.default_path = default_path
        self._models: dict[str, Any] = {}
        self._lock = threading.Lock()

    def get(self, kind: str = "ensemble"):
        from rip_core.learn.checkpoint import default_checkpoint, load_model

        path = str(self.default_path) if (self.default_path and kind == "ensemble") else str(default_checkpoint(kind))
        with self._lock:
            if path not in self._models:
                self._models[path] = load_model(path)
            return self._models[path]


def agent_spec(cfg: SessionConfig):
    """The session's ``rip_core.agents.AgentSpec``: a learned agent runs inside AdaRIP
    (a person, or the autopilot, as expert), with tau calibrated per planner
    (``rip_core.adarip.DEFAULT_TAUS``) unless the session sets one."""
    from rip_core.adarip import DEFAULT_TAUS, AdaRIPConfig
    from rip_core.agents import AgentSpec
    from rip_core.names import RIP_AGENT_NAMES

    name = cfg.agent.strip().lower()
    kw = {"samples_per_member": cfg.samples_per_member} if cfg.planner in ("sample", "hybrid") else {}
    ada = None
    if name in RIP_AGENT_NAMES:
        tau = cfg.tau if cfg.tau is not None else DEFAULT_TAUS.get(cfg.planner, DEFAULT_TAUS["gradient"])
        # the Demo's queries last at least one plan horizon (4 s), so that each one leaves
        # demonstrations for the tour's update: with the sixth-session ensemble its OOD
        # stage's queries all ended sooner, and the "adapted" stage had nothing to adapt on
        min_query = DEMO_MIN_QUERY_S if cfg.demo else 0.0
        ada = AdaRIPConfig(query=cfg.query, update="manual", steps=cfg.adapt_steps, seed=cfg.seed, tau=tau, min_query_s=min_query, **buffer_kwargs(cfg))
    return AgentSpec(name, planner=cfg.planner, planner_kwargs=kw, seed=cfg.seed, operator=cfg.operator, K=cfg.K, adarip=ada)


def buffer_kwargs(cfg: SessionConfig) -> dict:
    """The session's AdaRIP buffer cap and policy (``rip serve --adarip-buffer``)."""
    from rip_core.adarip import DEFAULT_BUFFER_CAP

    return {"buffer_cap": cfg.buffer_cap if cfg.buffer_cap is not None else DEFAULT_BUFFER_CAP, "buffer_policy": cfg.buffer_policy}


class Listeners:
    """The WebSocket state stream's subscribers: callbacks run after every change
    (a failing one never stops the session). Needs ``self._listeners = []``."""

    _listeners: list[Any]

    def subscribe(self, cb) -> None:
        self._listeners.append(cb)

    def unsubscribe(self, cb) -> None:
        if cb in self._listeners:
            self._listeners.remove(cb)

    def _notify(self) -> None:
        for cb in list(self._listeners):
            try:
                cb()
            except Exception:
                log.debug("state listener failed", exc_info=True)


class Session(Listeners):
    """A running episode with modes, AdaRIP, recording and scene."""

    kind = "live"

    def __init__(self, cfg: SessionConfig, models: ModelCache, recordings_root: Path, viser_server=None, sid: str | None = None) -> None:
        from rip_core.loop.episode import Episode, EpisodeConfig

        self.id = sid or uuid.uuid4().hex[:8]
        self.cfg = cfg
        self.lock = threading.RLock()
        self.tasks = [cfg.task]
        self.task_i = 0
        self.tour = [dict(st) for st in DEMO_TOUR] if cfg.demo else None
        self.tour_i = 0
        self.tour_log: list[dict] = []  # one entry per finished stage
        self.tour_summary: str | None = None
        if self.tour:
            self.tasks = [self.tour[0]["task"]]
            cfg.seed = int(self.tour[0]["seed"])
        from rip_core.adarip import AdaRIPAgent, PersonExpert
        from rip_core.agents import build_agent

        spec = agent_spec(cfg)
        self.agent, tracker = build_agent(spec, None if spec.model_kind is None else models.get(spec.model_kind))
        self.ada = self.agent if isinstance(self.agent, AdaRIPAgent) else None
        self.person = None
        if self.ada is not None:
            self.person = self.ada.expert if isinstance(self.ada.expert, PersonExpert) else self.ada.expert.person
        self.episode = Episode(self.tasks[0], self.agent, seed=cfg.seed, config=EpisodeConfig(), tracker=tracker)
        self.mode = "paused"
        self.reason = ""
        self.operator: dict | None = None  # {"id", "name", "since"} of the operator WS holding the lock
        self.viewers = 0
        self.adapting = False
        self.adapt_error: str | None = None
        self.last_plan = None  # PlanResult of the last decision
        self.last_decision_pose = None
        self.last_label_world = None
        self.picked: dict | None = None
        self.events: list[dict] = []  # queries, takeovers, hand-backs, infractions, episode ends
        self.last_end: dict | None = None  # why the last episode ended, who drove
        self.timings: dict[str, float] = {}
        self.created = time.time()
        self._episodes_done = 0
        self._closed = False
        self._wake = threading.Event()
        self._listeners: list[Any] = []
        self._flags: dict[str, bool] = {}
        # recording
        self.recording_dir = None
        self.writer = None
        if cfg.record:
            from rip_core.recording import RecordingWriter, safe_child

            name = cfg.name or time.strftime("%Y%m%d-%H%M%S-") + self.id
            self.recording_dir = safe_child(recordings_root, name)
            info = {"session": self.session_meta()}
            self.writer = RecordingWriter(self.recording_dir, info=info, sim_hz=self.episode.world.config.sim_hz, max_candidates=cfg.record_candidates)
        # scene
        self.server = viser_server
        self.scene = None
        self._serializer = None
        if viser_server is not None:
            from .scene import SessionScene

            self.scene = SessionScene(viser_server, title=f"ripdash · {self.id}", on_pick=self._on_pick)
        self._begin_episode()
        self._thread = threading.Thread(target=self._loop, name=f"session-{self.id}", daemon=True)
        self._thread.start()

    # -- meta ---------------------------------------------------------------------------
    @property
    def num_members(self) -> int:
        if self.ada is not None:
            return int(self.ada.rip.model.num_members)
        return 1

    def session_meta(self) -> dict:
        d = asdict(self.cfg)
        d["id"] = self.id
        return d

    def _person_took_over(self) -> bool:
        from rip_core.adarip import PersonExpert

        a = self.ada
        if a is None or getattr(a, "_mode", "rip") != "takeover":
            return False
        return isinstance(a.expert, PersonExpert) or bool(getattr(a.expert, "person_active", False))

    @property
    def takeover_allowed(self) -> bool:
        return self.ada is not None

    # -- episodes -----------------------------------------------------------------------
    def _begin_episode(self) -> None:
        ep = self.episode
        self._ended = False  # _end_episode() ends this episode once (reset after done must not count it again)
        self.picked = None
        self.last_plan = None
        self.last_label_world = None
        self.last_row = None  # the step-table row of the latest step (the frame is drawn from it)
        self.last_decision_row = None
        self.last_decision_pose = None
        self._u_hist: list[tuple[float, float]] = []
        # the episode's whole timeline (every late viewer gets all of it with the state):
        # one point per decision, one mark per event; a new episode starts a new one
        self.timeline: dict[str, Any] = {"episode": 0, "t": [], "u": [], "tau": [], "step": [], "marks": []}
        self.inspecting: int | None = None
        if self.writer is not None:
            p0, h0 = ep.pose_before(0)
            start = [float(p0[0]), float(p0[1]), float(h0)]  # the first decision's frame (a replay reads it)
            self.episode_index = self.writer.begin_episode(task=ep.world.task.short_id, seed=int(ep.seed), agent=self.cfg.agent, planner=self.cfg.planner, start_pose=start, destination=[float(v) for v in ep.world.destination])
        else:
            self.episode_index = 0
        self.timeline["episode"] = int(self.episode_index)
        if self.scene is not None:
            self.scene.set_map(ep.world.road_map, self.num_members)
            if self.writer is not None:
                self._serializer = self.server.get_scene_serializer()
            self._draw(initial=True)

    def _end_episode(self, aborted: bool = False, end: dict | None = None, by: str = "reset") -> None:
        if getattr(self, "_ended", False):
            return  # already ended by _finish_episode (a reset or close after "done")
        self._ended = True
        ep = self.episode
        summary = ep.summary() if ep.records else {}
        if end is None and ep.records:  # a reset or close mid-episode (``by``): the operator ended it
            end = {"why": by if aborted else self._end_reason()[0], "driver": ep.records[-1].driver}
        if end is not None:  # why it ended and who drove its last step (a replay shows it)
            summary["end_reason"], summary["end_driver"] = end["why"], end["driver"]
        if self.ada is not None:
            summary["counters"] = dict(self.ada.counters)
            summary["model_version"] = int(self.ada.model_version)
        summary["aborted"] = aborted
        if self.writer is not None:
            self.writer.end_episode(summary)
            if self._serializer is not None:
                try:
                    data = self._serializer.serialize()
                    p = self.writer.scene_path(self.episode_index)
                    p.parent.mkdir(parents=True, exist_ok=True)
                    p.write_bytes(data)
                except Exception as e:  # the parquet is the record; the scene is a bonus
                    log.warning("scene recording of %s failed: %s", self.id, e)
                self._serializer = None
        if self.ada is not None and not aborted:
            self.ada.end_episode()
        self._episodes_done += 1
        self.last_summary = summary

    # -- stepping -----------------------------------------------------------------------
    def step_decision(self, only_if_running: bool = False) -> dict:
        """Advance to the next decision (one dashboard step). Returns the timing split.
        ``only_if_running``: the run loop's call; a no-op if a pause came first."""
        with self.lock:
            if only_if_running and self.mode != "running":
                return dict(self.timings)
            if self._closed:
                raise SessionError("session is closed")
            ep = self.episode
            if self.tour and self.tour_i >= len(self.tour):
                raise SessionError("the demo is over: Repeat the demo (or Reset) starts its tour again")
            if ep.done:
                raise SessionError("the episode is over: reset the session (or the next demo task starts)")
            if self.ada is not None and self.ada.waiting:
                raise SessionError("waiting for the person to answer AdaRIP's query (drive, or hand back)")
            if self.inspecting is not None:  # back to the present
                self.inspecting = None
            if self.person is not None:
                self.person.step_started()  # the age of the person's input is judged now (250 ms: released)
            t_sim = t_rec = 0.0
            plan_ms = 0.0
            first = True
            while first or (ep.step_index % ep.every != 0 and not ep.done):
                first = False
                t0 = time.perf_counter()
                rec = ep.step()
                t1 = time.perf_counter()
                if rec.plan is not None:
                    plan_ms += float(rec.plan.timings.get("total_ms", 0.0))
                self._after_step(rec)
                t_rec += time.perf_counter() - t1
                t_sim += t1 - t0
                if self.ada is not None and self.ada.waiting:
                    break
            t2 = time.perf_counter()
            self._draw()
            draw_ms = (time.perf_counter() - t2) * 1000
            sim_ms = t_sim * 1000 - plan_ms
            self.timings = {"simulate_ms": sim_ms, "plan_ms": plan_ms, "draw_ms": draw_ms, "record_ms": t_rec * 1000}
            if ep.done or (self.cfg.demo and ep.world.t >= self.cfg.demo_seconds):
                self._finish_episode()
            elif self.ada is not None and self.ada.waiting:
                self.mode = "waiting"
                self.reason = self._waiting_reason()
            self._notify()
            return dict(self.timings)

    def _waiting_reason(self) -> str:
        q = bool(self.ada.decisions) and self.ada.decisions[-1].get("mode") == "query"
        return "AdaRIP asks a person to drive (u > tau): take the wheel, or hand back" if q else "waiting for the driver's first input"

    def _after_step(self, rec) -> None:
        """Read the step's record: remember the decision, log its events, write its row and
        the labels it completed, and flag what the next frame marks."""
        from rip_core.loop.episode import fill_label
        from rip_core.loop.schema import step_row
        from rip_core.world.geometry import ego_to_world

        ep = self.episode
        row = step_row(rec, task=ep.world.task.short_id, seed=int(ep.seed))
        self.last_row = row
        if rec.decision:
            self.last_decision_row = row
            p0, h0 = ep.pose_before(rec.step)
            self.last_decision_pose = np.array([p0[0], p0[1], h0], dtype=np.float64)
        if rec.plan is not None:
            self.last_plan = rec.plan
        # a person's takeover (not a query): its first step may be the fallback's, waiting
        # for the first key; it is a takeover all the same
        person_starts = rec.intervention_start and rec.driver in ("person", "fallback")  # a person drives next
        person_takeover = person_starts and not rec.query
        kinds = ["takeover" if k == "intervention" and person_takeover else k for k in rec.events]
        tl = self.timeline
        if rec.decision and rec.u is not None:
            tl["t"].append(round(float(rec.t), 3))
            tl["u"].append(float(f"{rec.u:.4g}"))
            tl["tau"].append(None if rec.tau is None else float(f"{rec.tau:.4g}"))
            tl["step"].append(int(rec.step))
        for kind in kinds + (["infraction"] if rec.infractions else []):
            tl["marks"].append({"kind": kind, "t": round(float(rec.t), 3), "step": int(rec.step), "driver": rec.driver, **({"what": ",".join(rec.infractions)} if kind == "infraction" else {})})
        for kind in kinds:
            self._event(kind, rec)
        if rec.intervention_end and isinstance(getattr(self.ada, "expert", None), PersonOrAutopilot):
            self.ada.expert.person_active = False
        for k in rec.infractions:
            self._event("infraction", rec, what=k)
        if self.writer is not None:
            self.writer.append(row)
            if person_starts:  # Sirius: the decisions that led to a person taking over
                self.writer.mark(ep.pre_intervention_steps(rec.step), pre_intervention=True)
        for frame, label in rec.labels:
            if self.writer is not None:
                self.writer.label(frame, label)
            p0, h0 = ep.pose_before(frame)
            self.last_label_world = ego_to_world(fill_label(label)[0], p0, h0)
        f = self._flags
        f["query"] = f.get("query", False) or rec.query
        f["takeover"] = f.get("takeover", False) or rec.intervention_start
        f["infraction"] = f.get("infraction", False) or bool(rec.infractions)

    def _event(self, kind: str, rec, **extra) -> None:
        self.events.append({"kind": kind, "step": int(rec.step), "t": float(rec.t), "driver": rec.driver, **extra})
        del self.events[:-200]

    def _end_reason(self) -> tuple[str, str]:
        """Why the episode ended (success, collision, offroad, timeout, demo_time) and who
        drove its last step."""
        ep = self.episode
        w = ep.world
        who = ep.records[-1].driver if ep.records else "rip"
        if w.success:
            why = "success"
        else:
            from rip_core.world.monitor import TERMINAL_KINDS

            term = [i.kind for i in w.monitor.infractions if i.kind in TERMINAL_KINDS]
            why = term[0] if term else ("timeout" if w.done else "demo_time")
        return why, who

    def _finish_episode(self) -> None:
        why, who = self._end_reason()
        if self.episode.records:
            self._event("episode_end", self.episode.records[-1], what=why)
            self.timeline["marks"].append({"kind": "episode_end", "t": round(float(self.episode.world.t), 3), "step": len(self.episode.records) - 1, "driver": who, "what": why})
        self.last_end = {"why": why, "driver": who, "episode_index": int(self.episode_index), "t": round(float(self.episode.world.t), 2), "task": self.episode.world.task.short_id}
        self._end_episode(end=self.last_end)
        if self.tour:  # the demo goes on: its next stage, or its summary
            self._tour_next(why, who)
            return
        self.mode = "done"
        said = {"success": "success, the destination reached", "collision": "a collision", "offroad": "off the road", "timeout": "timeout, the time limit passed"}.get(why, why)
        self.reason = f"episode over: {said} (t = {self.last_end['t']:.1f} s, {who} driving); reset for a new one"

    # -- the demo's tour -----------------------------------------------------------------
    def _tour_next(self, why: str, who: str) -> None:
        """A demo stage ended: log it, then start the next one (the adapted stage first runs
        AdaRIP's update; the run loop waits for it), or end the tour with a summary."""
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
            # a collision or leaving the road while the autopilot drove (it must not happen)
            "autopilot_crashes": int(sum(1 for r in recs if r.driver == "autopilot" and {"collision", "offroad"} & set(r.infractions))),
            "model_version": int(self.ada.model_version) if self.ada else 0,
            "tau": float(self.ada.cfg.tau) if self.ada else None,
        })
        self.tour_i += 1
        if self.tour_i >= len(self.tour):
            self.mode = "done"
            self.tour_summary = self._tour_text()
            self.reason = "Demo over: " + self.tour_summary
            return
        nxt = self.tour[self.tour_i]
        self._new_episode(nxt["task"], int(nxt["seed"]))
        if nxt["stage"] == "adapted" and self.ada is not None:
            if self.ada.buffer and not self.adapting:
                self.adapt(background=True)  # the run loop holds the demo until it is done
            elif not self.ada.buffer:
                self.tour_log[-1]["note"] = "no demonstrations: RIP never asked for help, nothing to adapt on"

    def _tour_text(self) -> str:
        parts = []
        for e in self.tour_log:
            u = "—" if e["u_median"] is None else f"{e['u_median']:.3g}"
            name = {"town": "Town", "ood": e["task"].removesuffix("-v0"), "adapted": f"same scene, model v{e['model_version']}"}.get(e["stage"], e["stage"])
            p90 = "" if e["u_p90"] is None else f" (p90 {e['u_p90']:.3g})"
            parts.append(f"{name}: median u {u}{p90}, {e['queries']} queries, {e['end'].replace('_', ' ')}")
        return "; ".join(parts) + (f" (tau {self.tour_log[-1]['tau']:.3g})" if self.tour_log and self.tour_log[-1]["tau"] is not None else "")

    def tour_state(self) -> dict | None:
        if not self.tour:
            return None
        return {"stage": self.tour_i, "stages": self.tour, "log": self.tour_log, "summary": self.tour_summary, "adapting": self.adapting}

    def _new_episode(self, task: str, seed: int) -> None:
        from rip_core.loop.episode import Episode

        if task != self.episode.world.task.short_id:
            self.episode = Episode(task, self.agent, seed=seed, config=self.episode.cfg, tracker=self.episode.tracker)
        else:
            self.episode.reset(seed)
        self._begin_episode()

    def reset(self, seed: int | None = None, task: str | None = None) -> None:
        with self.lock:
            self._end_episode(aborted=not self.episode.done)
            if task is not None:
                from rip_core.world.tasks import get_task

                get_task(task)  # KeyError -> 404
                self.tasks = [task]
                self.task_i = 0
            if self.tour and task is None:  # a demo's reset starts its tour again (the model stays adapted)
                self.tour_i, self.tour_log, self.tour_summary = 0, [], None
                self._new_episode(self.tour[0]["task"], int(self.tour[0]["seed"]) if seed is None else seed)
            else:
                self._new_episode(self.tasks[self.task_i], self.episode.seed if seed is None else seed)
            self.mode = "paused"
            self.reason = ""
            self._notify()

    # -- run / pause --------------------------------------------------------------------
    def run(self, rate_hz: float | None = None) -> None:
        with self.lock:
            if rate_hz is not None:
                self.cfg.rate_hz = float(rate_hz)
            if self.episode.done:
                raise SessionError("the episode is over: reset the session first")
            self.mode = "running"
            self.reason = ""
            self._wake.set()
            self._notify()

    def pause(self, reason: str = "") -> None:
        with self.lock:
            if self.mode in ("running", "waiting"):
                self.mode = "paused"
            self.reason = reason
            self._notify()

    def _loop(self) -> None:
        next_t = time.perf_counter()
        while not self._closed:
            if self.mode not in ("running", "waiting"):
                self._wake.wait(0.2)
                self._wake.clear()
                next_t = time.perf_counter()
                continue
            if self.tour and self.adapting:  # the demo's update: the next stage waits for it
                time.sleep(0.1)
                continue
            if self.mode == "running" and self.ada is not None and self.ada.waiting:
                with self.lock:
                    self.mode = "waiting"
                    self.reason = self._waiting_reason()
                    self._notify()
            if self.mode == "waiting":
                if self.ada is not None and self.ada.waiting:
                    time.sleep(0.02)
                    continue
                with self.lock:
                    if self.mode == "waiting":
                        self.mode = "running"
                        self.reason = ""
            try:
                self.step_decision(only_if_running=True)
            except SessionError as e:
                if self.mode != "waiting":
                    self.mode = "paused" if not self.episode.done else "done"
                    self.reason = str(e)
                    self._notify()
                continue
            except Exception as e:  # never die silently: pause and say why
                log.exception("session %s step failed", self.id)
                with self.lock:
                    self.mode = "paused"
                    self.reason = f"error: {e}"
                    self._notify()
                continue
            next_t += 1.0 / max(self.cfg.rate_hz, 0.01)
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.perf_counter()

    # -- takeover -----------------------------------------------------------------------
    def take_over(self) -> None:
        with self.lock:
            if not self.takeover_allowed:
                raise SessionError(f"agent {self.cfg.agent!r} cannot hand over: takeover needs a learned (RIP/DIM) agent")
            if self.episode.done:
                raise SessionError("the episode is over: reset first")
            if isinstance(self.ada.expert, PersonOrAutopilot):
                if self.ada.intervening and not self.ada.expert.person_active:
                    # the autopilot is answering a query: the person takes its place
                    self.ada.expert.person_active = True
                    self.ada.expert.person.begin()
                self.ada.expert.person_active = True
            self.ada.take_over()
            if self.mode == "running":
                self.mode = "waiting"
                self.reason = "waiting for the driver's first input"
            self._notify()

    def hand_back(self) -> None:
        with self.lock:
            if self.ada is None:
                raise SessionError("no takeover to end")
            self.ada.hand_back()
            if self.ada.waiting and self.person is not None:
                # nobody answered: end the query at the next decision with RIP's plan
                self.person.set_input(0.0, 0.0)
            if self.mode == "waiting":
                self.mode = "running" if self.reason.startswith(("AdaRIP", "waiting")) else "paused"
            self._notify()

    def set_input(self, throttle: Any, steer: Any) -> None:
        """A person's command: throttle in [-1, 1] (negative brakes), steer in [-1, 1]
        (positive = left on the dashboard, i.e. increasing heading; see app/scene.py).
        NaN / out of range -> ValueError (HTTP 422, the WS answers with an error)."""
        if self.person is None:
            raise SessionError(f"agent {self.cfg.agent!r} takes no driving input")
        self.person.set_input(throttle, steer)

    def operator_lost(self) -> None:
        """The operator's connection dropped: if a person was driving, pause safely
        (stop stepping, drop the held input so nothing drives on a stale key)."""
        with self.lock:
            self.operator = None
            if self.ada is not None and self.ada.intervening and self.ada.driver in ("person", "fallback"):
                self.person.begin()
                self.mode = "paused"
                self.reason = "operator connection lost during a takeover: paused"
            self._notify()

    def adapt(self, background: bool = True) -> None:
        """Run AdaRIP's update on the buffer (the model version increments when done)."""
        if self.ada is None:
            raise SessionError("no AdaRIP buffer for this agent")
        with self.lock:
            if self.adapting:
                raise SessionError("an update is already running")
            if not self.ada.buffer:
                raise SessionError("the buffer is empty: take over and drive first (each step of a takeover becomes a demonstration after 4 s)")
            self.adapting = True
            self.adapt_error = None

        def work() -> None:
            try:
                self.ada.update()
            except Exception as e:
                self.adapt_error = str(e)
            finally:
                self.adapting = False
                self._notify()

        if background:
            threading.Thread(target=work, name=f"adapt-{self.id}", daemon=True).start()
        else:
            work()
        self._notify()

    # -- drawing ------------------------------------------------------------------------
    def frame(self):
        """The scene Frame of the current state: drawn from the latest step-table row and
        the last decision's row (``app.scene.frame_from_row``, as a replay draws it)."""
        from .scene import frame_from_row

        w = self.episode.world
        row = self.last_row
        if row is None:  # before the first step: the world as reset
            ego = w.ego
            tr = [[v.position[0], v.position[1], v.heading, v.speed] for v in w.traffic()]
            row = {"timestamp": float(w.t), "ego_x": float(ego.position[0]), "ego_y": float(ego.position[1]), "ego_heading": float(ego.heading), "ego_speed": float(ego.speed),
                   "traffic": tr, "tau": self.ada.tau if self.ada is not None else None, "driver": "rip", "query": False, "intervention_start": False, "infractions": []}
        flags, self._flags = self._flags, {}
        return frame_from_row(row, self.last_decision_row, self.last_decision_pose, flags=flags, expert_plan=self.last_label_world, destination=w.destination)

    def _draw(self, initial: bool = False) -> None:
        if self.scene is None:
            return
        self.scene.draw(self.frame())
        if self._serializer is not None:
            self._serializer.insert_sleep(1.0 / self.episode.cfg.decision_hz)

    def inspect(self, step: int) -> None:
        """Pause and show the episode's decision at control step ``step`` (a click on the
        timeline): its plans in the pose before it, as the frame drew it then. The next
        Step or Run goes back to the present."""
        from rip_core.loop.schema import step_row

        from .scene import frame_from_row

        with self.lock:
            ep = self.episode
            if not isinstance(step, int) or isinstance(step, bool) or not 0 <= step < len(ep.records):
                raise ValueError(f"step must be a control step of this episode, 0..{len(ep.records) - 1}; got {step!r}")
            k = step
            while k > 0 and not ep.records[k].decision:
                k -= 1
            self.mode = "paused"
            self.reason = f"showing the decision at step {k} (t = {ep.records[k].t:.1f} s); Step or Run returns to the present"
            self.inspecting = k
            if self.scene is not None:
                row = step_row(ep.records[k], task=ep.world.task.short_id, seed=int(ep.seed))
                p0, h0 = ep.pose_before(k)
                self.scene.draw(frame_from_row(row, row, np.array([p0[0], p0[1], h0]), destination=ep.world.destination))
            self._notify()

    def _on_pick(self, info: dict) -> None:
        self.picked = info
        self._notify()

    # -- state --------------------------------------------------------------------------
    def state(self, full: bool = False) -> dict:
        """What the page and the API show. ``full`` adds the last PlanResult's arrays."""
        with self.lock:
            ep = self.episode
            w = ep.world
            recs = ep.records
            last = recs[-1] if recs else None
            p = self.last_plan
            s: dict[str, Any] = {
                "id": self.id,
                "task": w.task.short_id,
                "seed": int(ep.seed),
                "agent": self.cfg.agent,
                "planner": self.cfg.planner,
                "query_mode": self.cfg.query,
                "mode": self.mode,
                "reason": self.reason,
                "rate_hz": self.cfg.rate_hz,
                "step": int(ep.step_index),
                "t": round(float(w.t), 3),
                "episode_index": int(self.episode_index),
                "done": bool(ep.done),
                "speed": float(w.ego.speed),
                "position": [float(w.ego.position[0]), float(w.ego.position[1])],
                "heading": float(w.ego.heading),
                "u": None if p is None else float(p.u),
                "tau": float(self.ada.cfg.tau) if self.ada is not None else None,
                "driver": last.driver if last else "rip",
                "infractions": int(sum(w.monitor.counts().values())),
                "infractions_by_kind": w.monitor.counts(),
                "progress": w.summary()["progress"],
                "num_candidates": 0 if p is None else int(p.num_candidates),
                "num_members": self.num_members,
                "takeover_allowed": self.takeover_allowed,
                "intervening": bool(self.ada.intervening) if self.ada else False,
                # a person took the wheel (Take over): the operator's page drives from now on,
                # even before it saw the takeover's own state (a slow server)
                "person_took_over": self._person_took_over(),
                "waiting": bool(self.ada.waiting) if self.ada else False,
                "model_version": int(self.ada.model_version) if self.ada else 0,
                "buffer_size": len(self.ada.buffer) if self.ada else 0,
                "buffer_cap": self.ada.cfg.buffer_cap if self.ada else None,  # past it: buffer_policy
                "buffer_policy": self.ada.cfg.buffer_policy if self.ada else None,
                "counters": dict(self.ada.counters) if self.ada else {},
                "adapting": self.adapting,
                "adapt_error": self.adapt_error,
                "operator": self.operator,
                "viewers": self.viewers,
                "picked": self.picked,
                "events": self.events[-20:],
                "timings": self.timings,
                "recording": self.recording_dir.name if self.recording_dir else None,
                "demo": self.cfg.demo,
                "viser_port": self.server.get_port() if self.server is not None else None,
                "timeline": self.timeline,
                "inspecting": self.inspecting,
                "last_end": self.last_end,
                "demo_tour": self.tour_state(),
            }
            row, drow = self.last_row, self.last_decision_row
            if row is not None and self.inspecting is None:  # one state: the rows the scene drew
                s.update(t=round(float(row["timestamp"]), 3), speed=float(row["ego_speed"]), driver=str(row["driver"]), tau=row["tau"] if row["tau"] is not None else s["tau"])
                if drow is not None:
                    s.update(u=drow["u"], num_candidates=0 if drow["candidates"] is None else int(len(drow["candidates"])))
                    s["scores"] = _extra_scores(drow)
            if self.inspecting is not None:  # the sidebar shows the decision the scene shows
                r = recs[self.inspecting]
                s.update(t=round(float(r.t), 3), speed=float(r.speed), driver=r.driver, u=r.u, tau=r.tau,
                         num_candidates=0 if r.plan is None else int(r.plan.num_candidates))
            if full and p is not None:
                s["plan"] = p.to_dict()
            return s

    # -- close --------------------------------------------------------------------------
    def close(self) -> None:
        with self.lock:
            if self._closed:
                return
            self._closed = True
            self._wake.set()
            try:
                self._end_episode(aborted=not self.episode.done, by="closed")
            finally:
                self._listeners.clear()
        self._thread.join(timeout=5)


def _extra_scores(row) -> dict:
    """The EXTRA_SCORES a step-table row carries (absent columns are left out; a null is kept)."""
    out = {}
    for k in EXTRA_SCORES:
        try:
            v = row[k]
        except (KeyError, IndexError):
            continue
        out[k] = None if v is None or not np.isfinite(float(v)) else float(v)
    return out


class ReplaySession(Listeners):
    """A recording opened in the dashboard: the same scene drawn from recorded rows,
    with a timeline to scrub (``seek``) or play (``run``)."""

    kind = "replay"

    def __init__(self, recording_dir, viser_server) -> None:
        from rip_core.recording import read_recording, recording_info
        from rip_core.world.env import World

        self.dir = Path(recording_dir)
        self.info = recording_info(self.dir)
        self.df = read_recording(self.dir)
        if not len(self.df):
            raise SessionError(f"{self.dir}: the recording has no steps")
        self.id = "replay-" + uuid.uuid4().hex[:6]
        self.lock = threading.RLock()
        self.server = viser_server
        self.recording_dir = self.dir
        self.frame_i = 0
        self.mode = "paused"
        self.rate_hz = 10.0
        self._listeners: list[Any] = []
        self._closed = False
        self._task = None
        self.scene = None
        self.picked = None
        self.ada = None
        self._decision = None
        from .scene import SessionScene

        self.scene = SessionScene(viser_server, title=f"replay · {self.dir.name}")
        self._worlds: dict[str, Any] = {}
        self.seek(0)
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _map_for(self, task: str) -> None:
        from rip_core.world.env import World

        if task != self._task:
            w = self._worlds.get(task) or World(task)
            self._worlds[task] = w
            row = self.df[self.df.task == task]
            K = len(next((l for l in row.loglik if l is not None), [[0]]))
            self.scene.set_map(w.road_map, max(K, 1))
            self._task = task

    def _episode_rows(self, r):
        """The rows of ``r``'s episode up to and including ``r``."""
        df = self.df
        return df[(df.episode_index == r.episode_index) & (df.frame_index <= r.frame_index)]

    def _start_pose(self, episode_index: int):
        meta = next((e for e in self.info.get("episodes", []) if e.get("episode_index") == episode_index), {})
        return meta.get("start_pose")

    def _episode_starts(self) -> dict[str, int]:
        ei = self.df.episode_index.to_numpy()
        return {str(int(e)): int(np.flatnonzero(ei == e)[0]) for e in np.unique(ei)}

    def _timeline(self, episode_index: int) -> dict:
        """The whole recorded episode's timeline (as the live page built it): one point per
        decision with its global ``frame`` (a click seeks there), one mark per event."""
        from rip_core.loop.types import event_kinds

        cache = self.__dict__.setdefault("_timelines", {})
        if episode_index in cache:
            return cache[episode_index]
        df = self.df
        pos = np.flatnonzero((df.episode_index == episode_index).to_numpy())
        tl: dict[str, Any] = {"episode": int(episode_index), "t": [], "u": [], "tau": [], "step": [], "frame": [], "marks": []}
        for i in pos:
            r = df.iloc[i]
            u = r.u
            if bool(r.decision) and u is not None and np.isfinite(u):
                tl["t"].append(round(float(r.timestamp), 3))
                tl["u"].append(float(f"{u:.4g}"))
                tl["tau"].append(None if r.tau is None or not np.isfinite(r.tau) else float(f"{r.tau:.4g}"))
                tl["step"].append(int(r.frame_index))
                tl["frame"].append(int(i))
            inf = list(r.infractions) if r.infractions is not None else []
            kinds = event_kinds(bool(r.query), bool(r.intervention_start), bool(r.intervention_end), str(r.driver))
            if bool(r.intervention_start) and not bool(r.query) and str(r.driver) in ("person", "fallback"):
                kinds = ["takeover" if k == "intervention" else k for k in kinds]  # as live names it
            for kind in kinds + (["infraction"] if inf else []):
                tl["marks"].append({"kind": kind, "t": round(float(r.timestamp), 3), "step": int(r.frame_index), "frame": int(i), "driver": str(r.driver), **({"what": ",".join(inf)} if kind == "infraction" else {})})
        cache[episode_index] = tl
        return tl

    def seek(self, frame: int) -> None:
        """Draw recorded row ``frame`` as the live session drew it (``frame_from_row``):
        the last decision's plans in the pose before it, the latest label known by then,
        the episode's u timeline with its markers up to this row."""
        from rip_core.world.geometry import ego_to_world

        from .scene import frame_from_row

        with self.lock:
            n = len(self.df)
            if not 0 <= frame < n:
                raise ValueError(f"frame must be in 0..{n - 1}, got {frame}")
            self.frame_i = int(frame)
            r = self.df.iloc[self.frame_i]
            self._map_for(r.task)
            ep = self._episode_rows(r)
            frames = ep.frame_index.to_numpy()
            pose_of = lambda i: (np.array([ep.ego_x.iloc[i - 1], ep.ego_y.iloc[i - 1], ep.ego_heading.iloc[i - 1]]) if i > 0 else None)
            start = self._start_pose(int(r.episode_index))

            def pose_before(k: int):  # row position k in ep
                p = pose_of(k)
                if p is None:
                    p = np.asarray(start, dtype=np.float64) if start is not None else np.array([ep.ego_x.iloc[0], ep.ego_y.iloc[0], ep.ego_heading.iloc[0]])
                return p

            dec_pos = np.flatnonzero(ep.decision.to_numpy(dtype=bool))
            d = ep.iloc[dec_pos[-1]] if len(dec_pos) else None
            pose = pose_before(int(dec_pos[-1])) if len(dec_pos) else None
            # the latest label known at this row: its decision + horizon steps driven
            horizon = int(round(4.0 * int(self.info.get("fps", 10))))
            expert = None
            for k in dec_pos[::-1]:
                lab = ep.label_plan.iloc[k]
                if lab is not None and frames[k] + horizon - 1 <= r.frame_index:
                    expert = ego_to_world(np.array([np.asarray(p, dtype=np.float64) for p in lab]), *(lambda p: (p[:2], float(p[2])))(pose_before(int(k))))
                    break
            dest = next((e.get("destination") for e in self.info.get("episodes", []) if e.get("episode_index") == int(r.episode_index)), None)
            self.scene.draw(frame_from_row(r, d, pose, expert_plan=expert, destination=dest))
            self._decision = d
            self._notify()

    def run(self, rate_hz: float | None = None) -> None:
        if rate_hz:
            self.rate_hz = float(rate_hz)
        self.mode = "running"
        self._notify()

    def pause(self, reason: str = "") -> None:
        self.mode = "paused"
        self._notify()

    def step_decision(self) -> dict:
        if self.frame_i + 1 >= len(self.df):
            raise SessionError("end of the recording")
        self.seek(self.frame_i + 1)
        return {}

    def _loop(self) -> None:
        while not self._closed:
            if self.mode == "running":
                try:
                    self.step_decision()
                except SessionError:
                    self.mode = "paused"
                    self._notify()
                time.sleep(1.0 / self.rate_hz)
            else:
                time.sleep(0.1)

    def inspect(self, step: int) -> None:
        """A click on the timeline in replay: seek to control step ``step`` of the episode shown."""
        r = self.df.iloc[self.frame_i]
        pos = np.flatnonzero(((self.df.episode_index == r.episode_index) & (self.df.frame_index == step)).to_numpy())
        if not len(pos):
            raise ValueError(f"step {step!r} is not in episode {int(r.episode_index)} of this recording")
        self.mode = "paused"
        self.seek(int(pos[0]))

    def _refuse(self, *a, **k):
        raise SessionError("a replay cannot be driven; start a live session")

    take_over = hand_back = adapt = reset = _refuse

    def set_input(self, *a, **k):
        self._refuse()

    def operator_lost(self) -> None:
        self.operator = None

    operator = None
    viewers = 0

    def state(self, full: bool = False) -> dict:
        from rip_core.loop.types import event_kinds
        from rip_core.names import INFRACTION_KINDS

        with self.lock:
            r = self.df.iloc[self.frame_i]
            ep = self._episode_rows(r)
            d = self._decision
            events = []
            meta = next((e for e in self.info.get("episodes", []) if e.get("episode_index") == int(r.episode_index)), {})
            last_frame = int(self.df.frame_index[self.df.episode_index == r.episode_index].max())
            end = None
            if meta.get("end_reason"):
                end = {"why": str(meta["end_reason"]), "driver": str(meta.get("end_driver", "")), "episode_index": int(r.episode_index), "t": round(float(self.df.timestamp[(self.df.episode_index == r.episode_index) & (self.df.frame_index == last_frame)].iloc[0]), 2), "task": str(r.task)}
            for row in ep.itertuples():
                kinds = event_kinds(bool(row.query), bool(row.intervention_start), bool(row.intervention_end), str(row.driver))
                events += [{"kind": k, "step": int(row.frame_index), "t": float(row.timestamp), "driver": str(row.driver)} for k in kinds]
                events += [{"kind": "infraction", "step": int(row.frame_index), "t": float(row.timestamp), "driver": str(row.driver), "what": str(k)} for k in (row.infractions if row.infractions is not None else [])]
            if end is not None and int(r.frame_index) == last_frame:  # the episode's end, once the replay gets there
                events.append({"kind": "episode_end", "step": last_frame, "t": end["t"], "driver": end["driver"], "what": end["why"]})
            ep_frames = int((self.df.episode_index == r.episode_index).sum())
            first_pos = int(np.flatnonzero((self.df.episode_index == r.episode_index).to_numpy())[0])
            return {
                "id": self.id,
                "kind": "replay",
                "recording": self.dir.name,
                "mode": self.mode,
                "reason": "",
                "frame": self.frame_i,
                "frames": len(self.df),
                "step": int(r.frame_index),
                "episode_index": int(r.episode_index),
                "task": str(r.task),
                "seed": int(r.seed),
                "t": float(r.timestamp),
                "speed": float(r.ego_speed),
                "driver": str(r.driver),
                # u of the decision whose plans the scene shows (as live shows it)
                "u": None if d is None or d.u is None or not np.isfinite(d.u) else float(d.u),
                "tau": None if r.tau is None or not np.isfinite(r.tau) else float(r.tau),
                "model_version": int(r.model_version),
                "infractions": int(sum(len(x) for x in ep.infractions if x is not None)),
                "infractions_by_kind": {k: int(sum(k in list(x) for x in ep.infractions if x is not None)) for k in INFRACTION_KINDS},
                "num_candidates": 0 if d is None or d.candidates is None else int(len(d.candidates)),
                "num_members": 0 if d is None or d.loglik is None else int(len(d.loglik)),
                "events": events[-20:],
                "takeover_allowed": False,
                "operator": None,
                "viewers": 0,
                "scenes": self.info.get("scenes", []),
                "viser_port": self.server.get_port(),
                "timeline": self._timeline(int(r.episode_index)),
                "episode_frames": ep_frames,  # the slider counts this episode's steps
                "episode_first_frame": first_pos,
                "episode_starts": self._episode_starts(),  # episode -> its first frame (the episode picker)
                "scores": _extra_scores(d) if d is not None else {},  # the uncertainty scores the rows carry
                "last_end": end,
                "buffer_size": None,
                "adapting": False,
            }

    def close(self) -> None:
        self._closed = True
