"""A live dashboard session: one ``rip_core.loop.episode.Episode`` driven step by step,
its AdaRIP wrapper (a person or the autopilot as expert), its recording and its scene.

Wiring only: every number shown is computed in rip_core (``StepRecord``, ``PlanResult``,
``AdaRIPAgent.counters``) and read from the step-table row each step writes
(``app.session.rows``). Thread model: each session has its own loop thread for "run
at a rate"; REST/WS calls step or change it under the session's lock, so exactly one
thing advances the episode at a time. A dashboard "step" is one decision: the control
steps from one agent decision to the next (``EpisodeConfig.decision_hz``).
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections import Counter
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from rip_core.adarip import AdaRIPAgent, PersonOrAutopilot, PersonExpert
from rip_core.names import INFRACTION_KINDS

from .adaptation import SceneLog, effect, effect_line
from .rows import Timeline, infractions_of, label_world, row_events, shown
from .config import ModelCache, SessionConfig, agent_spec
from .protocol import Listeners, Mode, Presence, ScenePicks, SessionError, SessionFault, SessionKind

log = logging.getLogger("ripdash.session")


class LiveSession(Listeners, ScenePicks):
    """A running episode with modes, AdaRIP, recording and scene (``DashboardSession``)."""

    kind: SessionKind = "live"
    # the sessions of this process whose recording writer is open (until close() has ended
    # its last episode): while any is, nothing here consolidates partial episodes, whose
    # streams such a writer is about to turn into parquet itself (``recording_writers``)
    _writers: set[str] = set()
    _writers_lock = threading.Lock()

    @classmethod
    def recording_writers(cls) -> int:
        """How many sessions of this process write a recording now."""
        with cls._writers_lock:
            return len(cls._writers)

    def __init__(self, cfg: SessionConfig, models: ModelCache, recordings_root: Path, viser_server=None, sid: str | None = None) -> None:
        from rip_core.agents import build_agent
        from rip_core.loop.episode import Episode, EpisodeConfig

        super().__init__()
        self.id = sid or uuid.uuid4().hex[:8]
        self.cfg = cfg
        self.lock = threading.RLock()
        self.presence = Presence()
        self.task = cfg.task
        spec = agent_spec(cfg)
        self.agent, tracker = build_agent(spec, None if spec.model_kind is None else models.get(spec.model_kind))
        self.ada = self.agent if isinstance(self.agent, AdaRIPAgent) else None
        self.models = models
        self.person = None
        if self.ada is not None:
            models.prefetch_replay()  # ready by the time a first update needs it
            self.person = self.ada.expert if isinstance(self.ada.expert, PersonExpert) else self.ada.expert.person
        self.episode = Episode(self.task, self.agent, seed=cfg.seed, config=EpisodeConfig(), tracker=tracker)
        self.mode: Mode = "paused"
        self.reason = ""
        self.adapting = False
        self.adapt_error: str | None = None
        self.adapt_run: dict | None = None  # the update in progress (the page's progress line)
        self._adapt_resume: str | None = None  # the mode the session goes back to after it
        self._after_wait = "paused"  # the mode a wait for the driver goes back to
        # +1 at every change of who has the wheel (takeover, hand-back, a query, an answer,
        # an episode's start and end): the page drops its held keys at each one
        self.control_seq = 0
        self._handing_back = False  # Hand back pressed; RIP drives from the next decision
        self.last_plan = None  # PlanResult of the last decision
        self.picked: dict | None = None
        self.events: list[dict] = []  # queries, takeovers, hand-backs, infractions, episode ends (over episodes)
        self.last_end: dict | None = None  # why the last episode ended, who drove
        self.scene_log = SceneLog()  # median u per ended episode and model version, per scene
        self.timings: dict[str, float] = {}
        self._closed = False
        self._wake = threading.Event()
        self._flags: dict[str, bool] = {}
        # recording
        self.recording_dir: Path | None = None
        self.writer = None
        if cfg.record:
            from rip_core.recording import RecordingWriter, safe_child

            name = cfg.name or time.strftime("%Y%m%d-%H%M%S-") + self.id
            self.recording_dir = safe_child(recordings_root, name)
            self.writer = RecordingWriter(self.recording_dir, info={"session": self.session_meta()}, sim_hz=self.episode.world.config.sim_hz, max_candidates=cfg.record_candidates)
        # scene
        self.server = viser_server
        self.scene = None
        self._serializer = None
        if viser_server is not None:
            from ..scene import SessionScene

            self.scene = SessionScene(viser_server, title=f"ripdash · {self.id}", on_pick=self._on_pick)
        if self.writer is not None:
            with self._writers_lock:
                self._writers.add(self.id)
        self._begin_episode()
        self._thread = threading.Thread(target=self._loop, name=f"session-{self.id}", daemon=True)
        self._thread.start()

    # -- meta ---------------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def num_members(self) -> int:
        return int(self.ada.rip.model.num_members) if self.ada is not None else 1

    def session_meta(self) -> dict:
        d = asdict(self.cfg)
        d["id"] = self.id
        return d

    @property
    def takeover_allowed(self) -> bool:
        return self.ada is not None

    def _person_took_over(self) -> bool:
        """A person has the wheel by a takeover, or by answering a query with a key (not
        the autopilot answering one), and has not handed it back."""
        a = self.ada
        if a is None or a.mode != "takeover" or self._handing_back:
            return False
        return isinstance(a.expert, PersonExpert) or (isinstance(a.expert, PersonOrAutopilot) and a.expert.person_active)

    # -- the hooks the Demo's tour changes ----------------------------------------------
    def _refusal(self) -> str | None:
        """Why a step is refused before the episode's own checks (None: it is not)."""
        return None

    def _episode_over(self) -> bool:
        return self.episode.done

    def _held(self) -> bool:
        """The run loop waits (the tour's update runs)."""
        return False

    def _control_changed(self) -> None:
        """Who drives changed: the count the page compares to drop its held keys."""
        self.control_seq += 1

    def _after_episode(self, why: str, who: str) -> None:
        """The episode ended by itself and is recorded: say so and stop."""
        self.mode = "done"
        said = {"success": "success, the destination reached", "collision": "a collision", "offroad": "off the road", "timeout": "timeout, the time limit passed"}.get(why, why)
        self.reason = f"episode over: {said} (t = {self.last_end['t']:.1f} s, {who} driving); reset for a new one"

    def _restart(self, seed: int | None, task: str | None) -> None:
        """A reset's next episode: ``task`` (default the session's), ``seed`` (default the same)."""
        if task is not None:
            self.task = task
        self._new_episode(self.task, self.episode.seed if seed is None else seed)

    def tour_state(self) -> dict | None:
        return None

    # -- episodes -----------------------------------------------------------------------
    def _begin_episode(self) -> None:
        ep = self.episode
        self._ended = False  # _end_episode() ends this episode once (reset after done must not count it again)
        self.fault: str | None = None  # why the planner failed in this episode (steps refused until a reset)
        self._crash_labels = self.ada.counters["crash_labels"] if self.ada is not None else 0
        if self.person is not None:
            self.person.begin()  # a key held into the last episode drives nothing in this one
        self._handing_back = False
        self._control_changed()
        self.picked = None
        self.last_plan = None
        self.last_label_world = None
        self.last_row: dict | None = None  # the step-table row of the latest step (the frame is drawn from it)
        self.last_decision_row: dict | None = None
        self._infractions: Counter = Counter()
        self.inspecting: int | None = None
        self._inspected_row: dict | None = None
        if self.writer is not None:
            p0, h0 = ep.pose_before(0)
            start = [float(p0[0]), float(p0[1]), float(h0)]  # where the episode starts (the 3D player looks there)
            self.episode_index = self.writer.begin_episode(task=ep.world.task.short_id, seed=int(ep.seed), agent=self.cfg.agent, planner=self.cfg.planner, start_pose=start, destination=[float(v) for v in ep.world.destination])
        else:
            self.episode_index = 0
        # the episode's whole timeline (every late viewer gets all of it with the state)
        self.timeline = Timeline(self.episode_index)
        if self.scene is not None:
            self.scene.set_map(ep.world.road_map, self.num_members)
            if self.writer is not None:
                self._serializer = self.server.get_scene_serializer()
            self._draw()

    def _end_episode(self, aborted: bool = False, end: dict | None = None, by: str = "reset") -> None:
        if self._ended:
            return  # already ended by _finish_episode (a reset or close after "done")
        self._ended = True
        ep = self.episode
        summary = ep.summary() if ep.records else {}
        if end is None and ep.records:  # a reset or close mid-episode (``by``): the pilot ended it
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
        if ep.records:
            self.scene_log.add_episode(ep.world.task.short_id, ep.seed, ep.records)
        if self.ada is not None and not aborted:
            self.ada.end_episode()

    def _new_episode(self, task: str, seed: int) -> None:
        from rip_core.loop.episode import Episode

        if task != self.episode.world.task.short_id:
            self.episode = Episode(task, self.agent, seed=seed, config=self.episode.cfg, tracker=self.episode.tracker)
        else:
            self.episode.reset(seed)
        self._begin_episode()

    def _end_reason(self) -> tuple[str, str]:
        """Why the episode ended (success, collision, offroad, timeout, demo_time) and who
        drove its last step."""
        from rip_core.world.monitor import TERMINAL_KINDS

        ep = self.episode
        w = ep.world
        who = ep.records[-1].driver if ep.records else "rip"
        if w.success:
            return "success", who
        term = [i.kind for i in w.monitor.infractions if i.kind in TERMINAL_KINDS]
        return (term[0] if term else ("timeout" if w.done else "demo_time")), who

    def _finish_episode(self) -> None:
        why, who = self._end_reason()
        t_end = round(float(self.episode.world.t), 2)  # after the last step (its row's timestamp is the step's start)
        if self.last_row is not None:
            self._event("episode_end", self.last_row, what=why, t=t_end)
            self.timeline.end(self.last_row, why)
        self.last_end = {"why": why, "driver": who, "episode_index": int(self.episode_index), "t": t_end, "task": self.episode.world.task.short_id}
        self._end_episode(end=self.last_end)
        if self.person is not None:
            self.person.begin()
        self._control_changed()
        self._after_episode(why, who)

    # -- stepping -----------------------------------------------------------------------
    def step_decision(self, only_if_running: bool = False) -> dict[str, float]:
        """Advance to the next decision (one dashboard step). Returns the timing split.
        ``only_if_running``: the run loop's call; a no-op if a pause came first."""
        with self.lock:
            if only_if_running and self.mode != "running":
                return dict(self.timings)
            if self._closed:
                raise SessionError("session is closed")
            refused = self._refusal()
            if refused:
                raise SessionError(refused)
            if self.fault is not None:
                raise SessionError(f"{self.fault}: reset the session (or serve another model)")
            ep = self.episode
            if ep.done:
                raise SessionError("the episode is over: reset the session (or the next demo task starts)")
            if self.adapting:
                raise SessionError("AdaRIP's update is running: the session goes on when it is done")
            if self.ada is not None and self.ada.waiting:
                raise SessionError("waiting for the person to answer AdaRIP's query (drive, or hand back)")
            self._keep_answered_query()
            self.inspecting = self._inspected_row = None  # back to the present
            if self.person is not None:
                self.person.step_started()  # the age of the person's input is judged now (250 ms: released)
            t_sim = t_rec = 0.0
            plan_ms = 0.0
            first = True
            while first or (ep.step_index % ep.every != 0 and not ep.done):
                first = False
                t0 = time.perf_counter()
                try:
                    rec = ep.step()
                except Exception as e:  # the planner or its model, not the request
                    raise self._fault(e) from None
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
            self.timings = {"simulate_ms": t_sim * 1000 - plan_ms, "plan_ms": plan_ms, "draw_ms": draw_ms, "record_ms": t_rec * 1000}
            if self._episode_over():
                self._finish_episode()
            elif self.ada is not None and self.ada.waiting:
                self._wait_for_driver()
            self.notify()
            return dict(self.timings)

    def _fault(self, e: Exception) -> SessionFault:
        """A step failed inside the episode (the planner, its model: e.g. non-finite plans):
        the session pauses with a one-line reason, the fault is logged once, and steps are
        refused until a reset."""
        what = f"{type(e).__name__}: {e}".replace("\n", " ").replace("\r", " ")[:300]
        self.fault = f"the planner failed at step {self.episode.step_index}: {what}"
        log.error("session %s: %s; paused", self.id, self.fault)
        log.debug("session %s: the failed step's traceback", self.id, exc_info=e)
        self.mode = "paused"
        self.reason = f"{self.fault}; paused: reset the session (or serve another model)"
        self.notify()
        return SessionFault(self.reason)
    def _wait_for_driver(self) -> None:
        """AdaRIP waits for a person's first input: hold, and go back to running or paused
        (as before the wait) once they answer or hand back."""
        if self.mode != "waiting":
            self._after_wait = "running" if self.mode == "running" else "paused"
        self.mode = "waiting"
        self.reason = self._waiting_reason()

    def _end_wait(self) -> None:
        if self.mode == "waiting":
            self.mode = self._after_wait
            self.reason = ""

    def _waiting_reason(self) -> str:
        if self.ada.mode == "query":
            return "AdaRIP asks a person to drive (u > tau): press a drive key to take the wheel, or hand back"
        return "waiting for the driver's first input (press a drive key)"

    def _keep_answered_query(self) -> None:
        """A person who answered AdaRIP's query (a key pressed) keeps the wheel until they
        hand back: the query becomes their takeover, so the hand-back hysteresis (u below
        tau_exit for min_handback_s) never takes it from under a held key."""
        a = self.ada
        if a is not None and a.mode == "query" and isinstance(a.expert, PersonExpert) and a.expert.answered:
            a.take_over()
            self._control_changed()

    def _after_step(self, rec) -> None:
        """Read the step's record: its row (written, drawn, shown), its events, the labels
        it completed, and what the next frame marks."""
        from rip_core.loop.episode import fill_label
        from rip_core.loop.schema import step_row

        ep = self.episode
        row = step_row(rec, task=ep.world.task.short_id, seed=int(ep.seed))
        self.last_row = row
        if rec.decision:
            self.last_decision_row = row
        if rec.plan is not None:
            self.last_plan = rec.plan
        self.timeline.add(row)
        for e in row_events(row):  # the events as the loop named them
            self._log(e)
        self._infractions.update(infractions_of(row))
        if rec.intervention_end and self.ada is not None and isinstance(self.ada.expert, PersonOrAutopilot):
            self.ada.expert.person_active = False  # the wheel is back: the next query is the autopilot's
        if rec.query or rec.intervention_start or rec.intervention_end:
            self._handing_back = False
            self._control_changed()
        if self.ada is not None and self.ada.counters["crash_labels"] > self._crash_labels:
            n = self.ada.counters["crash_labels"] - self._crash_labels
            self._crash_labels = self.ada.counters["crash_labels"]
            self._event("crash_labels", row, what=f"{n} decision{'s' if n > 1 else ''} before the crash left out of the AdaRIP buffer")
        if self.writer is not None:
            self.writer.append(row, ep.observation if rec.decision else None)  # a decision: the x it planned from
            if rec.pre_intervention:  # Sirius: the decisions that led to a person driving (the loop names them)
                self.writer.mark(rec.pre_intervention, pre_intervention=True)
        for frame, label in rec.labels:
            if self.writer is not None:
                self.writer.label(frame, label)
            self.last_label_world = label_world({"label_plan": fill_label(label)[0], "decision_pose": ep.records[frame].decision_pose})
        f = self._flags
        f["query"] = f.get("query", False) or rec.query
        f["takeover"] = f.get("takeover", False) or rec.intervention_start
        f["infraction"] = f.get("infraction", False) or bool(rec.infractions)

    def _event(self, kind: str, row: dict, **extra) -> None:
        self._log({"kind": kind, "step": int(row["frame_index"]), "t": float(row["timestamp"]), "driver": str(row["driver"]), **extra})  # extra may set t

    def _log(self, event: dict) -> None:
        self.events.append(event)
        del self.events[:-200]

    # -- reset, run, pause --------------------------------------------------------------
    def reset(self, seed: int | None = None, task: str | None = None) -> None:
        with self.lock:
            if task is not None:
                from rip_core.world.tasks import get_task

                get_task(task)  # KeyError -> 404
            self._end_episode(aborted=not self.episode.done)
            self._restart(seed, task)
            self.mode = "paused"
            self.reason = ""
            self._adapt_resume = None
            self.notify()

    def run(self, rate_hz: float | None = None) -> None:
        with self.lock:
            if rate_hz is not None:
                self.cfg.rate_hz = float(rate_hz)
            if self.episode.done:
                raise SessionError("the episode is over: reset the session first")
            if self.adapting:  # it runs once the update is done
                self._adapt_resume = "running"
                self.notify()
                return
            self.mode = "running"
            self.reason = ""
            self._wake.set()
            self.notify()

    def pause(self, reason: str = "") -> None:
        with self.lock:
            if self.mode in ("running", "waiting"):
                self.mode = "paused"
            self._adapt_resume = None  # paused by hand: it stays paused after an update
            self.reason = reason if reason or not self.adapting else self.reason
            self.notify()

    def _loop(self) -> None:
        next_t = time.perf_counter()
        while not self._closed:
            if self.mode not in ("running", "waiting"):
                self._wake.wait(0.2)
                self._wake.clear()
                next_t = time.perf_counter()
                continue
            if self._held():
                time.sleep(0.1)
                continue
            if self.mode == "running" and self.ada is not None and self.ada.waiting:
                with self.lock:
                    self._wait_for_driver()
                    self.notify()
            if self.mode == "waiting":
                if self.ada is not None and self.ada.waiting:
                    time.sleep(0.02)
                    continue
                with self.lock:
                    self._end_wait()
                    if self.mode != "running":
                        self.notify()
                        continue
            try:
                self.step_decision(only_if_running=True)
            except SessionFault:  # paused, said and logged by _fault
                continue
            except SessionError as e:
                if self.mode != "waiting":
                    self.mode = "paused" if not self.episode.done else "done"
                    self.reason = str(e)
                    self.notify()
                continue
            except Exception as e:  # never die silently: pause and say why
                log.exception("session %s step failed", self.id)
                with self.lock:
                    self.mode = "paused"
                    self.reason = f"error: {e}"
                    self.notify()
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
            expert = self.ada.expert
            if isinstance(expert, PersonOrAutopilot):
                if self.ada.intervening and not expert.person_active:
                    expert.person.begin()  # the autopilot is answering a query: the person takes its place
                expert.person_active = True
            self.ada.take_over()
            self._handing_back = False
            self._control_changed()
            if self.mode == "running" and self.ada.waiting:
                self._wait_for_driver()
            self.notify()

    def hand_back(self) -> None:
        with self.lock:
            if self.ada is None:
                raise SessionError("no takeover to end")
            was = self.ada.intervening
            self.ada.hand_back()
            self._handing_back = was
            if self.ada.waiting and self.person is not None:
                # nobody answered: the fallback brakes until the next decision gives RIP the
                # wheel (no person drove: no demonstration, no pre-intervention steps)
                self.person.decline()
            if was:
                self._control_changed()
            self._end_wait()
            self.notify()

    def set_input(self, throttle: Any, steer: Any) -> None:
        """A person's command: throttle in [-1, 1] (negative brakes), steer in [-1, 1]
        (positive = left on the dashboard, i.e. increasing heading; see app/scene.py).
        NaN / out of range -> ValueError (HTTP 422, the WS answers with an error)."""
        if self.person is None:
            raise SessionError(f"agent {self.cfg.agent!r} takes no driving input")
        self.person.set_input(throttle, steer)

    def pilot_left(self) -> None:
        """The pilot's connection dropped: if a person was driving, pause safely (stop
        stepping, drop the held input so nothing drives on a stale key)."""
        with self.lock:
            if self.ada is not None and self.ada.intervening and self.ada.driver in ("person", "fallback"):
                self.person.begin()
                self.mode = "paused"
                self.reason = "the driver's connection was lost during a takeover: paused"
                self._adapt_resume = None
                self._control_changed()
            self.notify()

    def adapt(self, background: bool = True) -> None:
        """Run AdaRIP's update on the buffer (the model version increments when done). The
        session holds still meanwhile (a car driven by nobody would roll on) and goes back
        to running, or waiting, when it is done; ``adapt_run`` says what it fine-tunes."""
        if self.ada is None:
            raise SessionError("no AdaRIP buffer for this agent")
        with self.lock:
            if self.adapting:
                raise SessionError("an update is already running")
            if not self.ada.buffer:
                raise SessionError("the buffer is empty: take over and drive first (each step of a takeover becomes a demonstration after 4 s)")
            self.adapting = True
            self.adapt_error = None
            self._adapt_resume = {"running": "running", "waiting": self._after_wait}.get(self.mode)
            if self._adapt_resume == "paused":
                self._adapt_resume = None
            if self.mode in ("running", "waiting"):
                self.mode = "paused"
            self.reason = ""
            cfg = self.ada.cfg
            self.adapt_run = {"since": time.time(), "demonstrations": len(self.ada.buffer), "members": self.num_members, "steps": int(cfg.steps),
                              "replay": self.ada.replay is not None and cfg.replay_ratio > 0, "version": int(self.ada.model_version) + 1, "resume": self._adapt_resume}

        def work() -> None:
            try:
                if self.ada.replay is None:  # Town replay against forgetting (collected once per server)
                    self.ada.replay = self.models.replay()
                self.ada.update()
            except Exception as e:
                self.adapt_error = str(e)
            finally:
                with self.lock:
                    self.adapting = False
                    self.adapt_run = None
                    resume, self._adapt_resume = self._adapt_resume, None
                    if resume and self.mode == "paused" and not self._closed and not self.episode.done:
                        self.mode = "running"  # the run loop finds a waiting query again by itself
                        self.reason = ""
                        self._wake.set()
                self.notify()

        if background:
            threading.Thread(target=work, name=f"adapt-{self.id}", daemon=True).start()
        else:
            work()
        self.notify()

    def seek(self, frame: int) -> None:
        raise SessionError("seek is for replay sessions; a live session shows a past decision with inspect")

    # -- drawing ------------------------------------------------------------------------
    def _world_row(self) -> dict:
        """Before the first step: the world as reset, in the row's shape."""
        w = self.episode.world
        ego = w.ego
        tr = [[v.position[0], v.position[1], v.heading, v.speed] for v in w.traffic()]
        return {"frame_index": 0, "timestamp": float(w.t), "ego_x": float(ego.position[0]), "ego_y": float(ego.position[1]), "ego_heading": float(ego.heading), "ego_speed": float(ego.speed),
                "traffic": tr, "tau": self.ada.tau if self.ada is not None else None, "driver": "rip", "query": False, "intervention_start": False, "infractions": []}

    def frame(self):
        """The scene Frame of the current state: drawn from the latest step-table row and
        the last decision's row (``app.scene.frame_from_row``, as a replay draws it)."""
        from ..scene import frame_from_row

        row = self.last_row if self.last_row is not None else self._world_row()
        flags, self._flags = self._flags, {}
        return frame_from_row(row, self.last_decision_row, flags=flags, expert_plan=self.last_label_world, destination=self.episode.world.destination)

    def _draw(self) -> None:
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

        from ..scene import frame_from_row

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
            row = step_row(ep.records[k], task=ep.world.task.short_id, seed=int(ep.seed))
            self._inspected_row = row
            if self.scene is not None:
                self.scene.draw(frame_from_row(row, row, destination=ep.world.destination))
            self.notify()

    # -- state --------------------------------------------------------------------------
    def state(self, full: bool = False) -> dict[str, Any]:
        """What the page and the API show (``app.schemas.LiveState``), read from the rows
        the scene draws. ``full`` adds the last PlanResult's arrays."""
        with self.lock:
            if self._closed:
                raise SessionError("session is closed")
            ep = self.episode
            w = ep.world
            a = self.ada
            if self._inspected_row is not None:  # the sidebar shows the decision the scene shows
                row = drow = self._inspected_row
            else:
                row = self.last_row if self.last_row is not None else self._world_row()
                drow = self.last_decision_row
            s: dict[str, Any] = {
                "id": self.id,
                "kind": self.kind,
                "task": w.task.short_id,
                "seed": int(ep.seed),
                "agent": self.cfg.agent,
                "planner": self.cfg.planner,
                "query_mode": self.cfg.query,
                "mode": self.mode,
                "reason": self.reason,
                "rate_hz": self.cfg.rate_hz,
                "step": int(ep.step_index),
                "episode_index": int(self.episode_index),
                "done": bool(ep.done),
                **shown(row, drow, self.num_members),
                "infractions": int(sum(self._infractions.values())),
                "infractions_by_kind": {k: int(self._infractions.get(k, 0)) for k in INFRACTION_KINDS},
                "progress": w.summary()["progress"],
                "takeover_allowed": self.takeover_allowed,
                "intervening": bool(a.intervening) if a else False,
                # a person took the wheel (Take over): the pilot's page drives from now on,
                # even before it saw the takeover's own state (a slow server)
                "person_took_over": self._person_took_over(),
                "waiting": bool(a.waiting) if a else False,
                "model_version": int(a.model_version) if a else 0,
                "buffer_size": len(a.buffer) if a else 0,
                "buffer_bytes": self._buffer_bytes(),
                "buffer_cap": a.cfg.buffer_cap if a else None,  # past it: buffer_policy
                "buffer_policy": a.cfg.buffer_policy if a else None,
                "counters": dict(a.counters) if a else {},
                "adapting": self.adapting,
                "adapt_error": self.adapt_error,
                "adapt_run": None if self.adapt_run is None else {**self.adapt_run, "seconds": round(time.time() - self.adapt_run["since"], 1)},
                "control_seq": self.control_seq,
                "keep_crashes": bool(a.cfg.keep_crashes) if a else False,
                **self._speed_limits(),
                "operator": self.presence.public(),
                "viewers": self.presence.viewers,
                "picked": self.picked,
                "events": self.events[-20:],
                "timings": self.timings,
                "recording": self.recording_dir.name if self.recording_dir else None,
                "demo": self.cfg.demo,
                "viser_port": self.server.get_port() if self.server is not None else None,
                "timeline": self.timeline.data,
                "inspecting": self.inspecting,
                "last_end": self.last_end,
                "demo_tour": self.tour_state(),
                "adaptation": self.adaptation_effect(),
            }
            plan = self.last_plan if self.inspecting is None else ep.records[self.inspecting].plan
            if full and plan is not None:  # the shown decision's arrays at full precision (a row rounds them)
                s["plan"] = plan.to_dict()
            return s

    def _buffer_bytes(self) -> int:
        """The AdaRIP buffer's arrays in bytes: every demonstration has the same shapes."""
        b = self.ada.buffer if self.ada is not None else []
        if not b:
            return 0
        obs, y = b[-1]
        return len(b) * int(obs.raster.nbytes + obs.ego.nbytes + obs.goals.nbytes + np.asarray(y).nbytes)

    def _speed_limits(self) -> dict[str, float | None]:
        """The lane's speed limit where the car is, and the cap a person's throttle obeys."""
        w = self.episode.world
        limit = float(w.ego.lane.speed_limit)
        cap = self.person.speed_cap(w) if self.person is not None else None
        return {"speed_limit": limit, "speed_cap": None if cap is None else round(cap, 2)}

    def adaptation_effect(self) -> dict[str, Any] | None:
        """u on the current scene before and after the last update (``app.session.adaptation``)."""
        if self.ada is None:
            return None
        ep = self.episode
        e = effect(self.scene_log, ep.world.task.short_id, ep.seed, ep.records, int(self.ada.model_version))
        if e is not None:
            e["line"] = effect_line(e)
        return e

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
                with self._writers_lock:
                    self._writers.discard(self.id)
                self.clear_listeners()
        self._thread.join(timeout=5)

    def release(self) -> None:
        for name in ("episode", "agent", "ada", "scene", "_serializer", "last_plan", "writer", "person", "last_row", "last_decision_row", "_inspected_row"):
            setattr(self, name, None)
        self.clear_listeners()
