"""The one driving loop every consumer shares (benchmark, dashboard, collection, tests).

``Episode`` owns a ``World`` and an agent and advances them one control step at a
time. Decisions happen at ``decision_hz``; control at the world's ``sim_hz``. The agent
is one of the three protocols of ``rip_core.loop.types``:

- ``DirectAgent`` (the autopilot, a person): ``control(world)`` drives every step;
- ``PlannerAgent`` (RIP, DIM, CIL): ``plan(observation) -> PlanResult`` at each decision,
  the PID ``Tracker`` drives ``result.plan``;
- ``SwitchingAgent`` (AdaRIP, the dashboard's takeover): plans like a planner, then
  ``follow_plan`` says whether the Tracker or ``control(world)`` (an expert) drives.

Every step returns a complete ``StepRecord``: pose, command, driver, infractions, the
plan, traffic, tau, model version, the events (query, intervention start/end) and the
labels that became known. The pose a step started from is ``pose_before(step)``; the
expert label of a decision is ``driven_label(step)`` (one rule, used by data
collection, the recorder and AdaRIP alike).

Labels to the last step: when the episode ends (``World.done``: success, collision,
off-road, timeout) the expert decisions whose horizon was not driven yet are labelled
on the last record with what *was* driven, NaN beyond the end
(``driven_label(step, partial=True)``); ``fill_label`` turns such a label into the
filled ``[T, 2]`` (the last driven position held: the car stopped there) and its
validity mask ``[T]``. A decision with no driven position at all (in the last
``label_offsets[0]`` steps, 0.5 s) has nothing to label and gets none. The
pre-intervention rule is here too: ``pre_intervention_steps``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from ..world.env import Observation, World, WorldConfig
from ..world.geometry import world_to_ego
from ..world.control import Tracker
from ..world.tasks import TaskSpec
from .types import Agent, PlanResult, StepRecord, agent_kind, event_kinds

__all__ = ["Episode", "EpisodeConfig", "StepRecord", "PlanResult", "fill_label", "PRE_INTERVENTION_S"]

#: the seconds before a person takes over whose agent decisions are marked ``pre_intervention``
#: (Sirius, Liu et al. 2022, relabels the samples just before an intervention as the
#: ones that led to it; they use a window of about this size)
PRE_INTERVENTION_S = 2.0


def fill_label(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A label ``[T, 2]`` that may end in NaN rows (driven past the episode's end) ->
    (``[T, 2]`` float32 with each NaN row replaced by the last driven position,
    ``[T]`` bool validity mask: True where the position was driven). A label with no
    driven row is a ``ValueError``."""
    y = np.asarray(y, dtype=np.float32)
    valid = np.isfinite(y).all(axis=1)
    if not valid.any():
        raise ValueError("a label needs at least one driven position")
    out = y.copy()
    last = out[np.nonzero(valid)[0][0]]
    for i in range(len(out)):
        if valid[i]:
            last = out[i]
        else:
            out[i] = last
    return out, valid


@dataclass
class EpisodeConfig:
    decision_hz: int = 5
    horizon_s: float = 4.0  # plan horizon
    plan_steps: int = 8  # T positions at horizon_s / plan_steps spacing
    record_observations: bool = False  # keep the raster of every decision step


class Episode:
    """Drive one episode of a task with one agent."""

    def __init__(self, task: "str | TaskSpec", agent: Agent, seed: int = 0, world_config: WorldConfig | None = None, config: EpisodeConfig | None = None, tracker: "Tracker | None" = None):
        self.cfg = config or EpisodeConfig()
        self.world = World(task, world_config)
        if self.world.config.sim_hz % self.cfg.decision_hz:
            raise ValueError(f"decision_hz={self.cfg.decision_hz} must divide sim_hz={self.world.config.sim_hz}")
        self.agent = agent
        self.tracker = tracker
        self.seed = seed
        self.every = self.world.config.sim_hz // self.cfg.decision_hz
        self.records: list[StepRecord] = []
        self.observations: list[Observation] = []
        self.decision_steps: list[int] = []
        self.step_index = 0
        self.reset(seed)

    def reset(self, seed: int | None = None) -> Observation:
        if seed is not None:
            self.seed = seed
        obs = self.world.reset(self.seed)
        self.records = []
        self.observations = []
        self.decision_steps = []
        self.step_index = 0
        self._start = (self.world.ego.position.copy(), float(self.world.ego.heading))
        self._prev_driver = "rip"
        self._pending_labels: list[int] = []
        self.agent.reset(self.world)
        if self.tracker is not None:
            self.tracker.reset()
        # a switching agent's plan keeps a shadow Tracker while an expert drives: the
        # action RIP proposed at every step (the real one follows only RIP's own plan)
        self._shadow = copy.deepcopy(self.tracker) if self.tracker is not None and agent_kind(self.agent) == "switching" else None
        self.observation = obs
        return obs

    @property
    def done(self) -> bool:
        return self.world.done

    @property
    def label_offsets(self) -> np.ndarray:
        """``[T]`` control steps from a decision to each of its plan's T positions."""
        dt = 1.0 / self.world.config.sim_hz
        spacing = self.cfg.horizon_s / self.cfg.plan_steps
        return np.round(np.arange(1, self.cfg.plan_steps + 1) * spacing / dt).astype(int)

    @property
    def label_horizon(self) -> int:
        """Control steps from a decision to its label's last position: the label of a
        decision at step k is known at the end of step ``k + label_horizon - 1`` (or at
        the episode's last step, when it ends first)."""
        return int(self.label_offsets[-1])

    def pose_before(self, step: int) -> tuple[np.ndarray, float]:
        """The ego pose ((x, y) world [m], heading [rad]) before control step ``step``:
        the frame a decision at ``step`` planned in."""
        if step == 0:
            return self._start[0].copy(), self._start[1]
        r = self.records[step - 1]
        return np.asarray(r.position, dtype=float), float(r.heading)

    def _decision_pose(self) -> tuple[float, float, float]:
        """``pose_before`` of the step being recorded, as the record's (x, y, heading)."""
        p, h = self.pose_before(self.step_index)
        return float(p[0]), float(p[1]), float(h)

    def driven_label(self, step: int, partial: bool = False) -> np.ndarray | None:
        """The T ego-frame positions actually driven after decision step ``step`` ->
        ``[T, 2]`` float32 (the expert label y of a demonstration), or None while its
        horizon is not driven yet. ``partial``: the positions driven so far, NaN rows for
        the rest (None if not even the first was driven) -- the rule at an episode's end."""
        idx = step + self.label_offsets  # position after k steps from the decision = record (step + k - 1)
        n = len(self.records)
        if idx[-1] > n and not (partial and idx[0] <= n):
            return None
        p0, h0 = self.pose_before(step)
        have = idx[idx <= n]
        pos = np.array([self.records[i - 1].position for i in have]).reshape(-1, 2)  # world
        out = np.full((len(idx), 2), np.nan, dtype=np.float32)
        out[: len(have)] = world_to_ego(pos, p0, h0)
        return out

    def pre_intervention_steps(self, step: int, seconds: float = PRE_INTERVENTION_S) -> list[int]:
        """The agent's own decision steps (driver ``rip``) in the ``seconds`` before control
        step ``step`` (a person's takeover): the decisions that led to it."""
        lo = step - int(round(seconds * self.world.config.sim_hz))
        return [r.step for r in self.records[max(lo, 0) : step] if r.decision and r.driver == "rip"]

    def step(self) -> StepRecord:
        w = self.world
        decision = self.step_index % self.every == 0
        plan_out: PlanResult | None = None
        if decision:
            self.observation = w.observe() if self.step_index else self.observation
            self.decision_steps.append(self.step_index)
            if self.cfg.record_observations:
                self.observations.append(self.observation)
        kind = agent_kind(self.agent)
        if decision and kind != "direct":
            plan_out = self.agent.plan(self.observation)
            if not isinstance(plan_out, PlanResult):
                raise TypeError(f"{type(self.agent).__name__}.plan must return a PlanResult, got {type(plan_out).__name__}")
        # a planner's plan drives through the Tracker; a switching agent says who drives
        follow = kind == "planner" or (kind == "switching" and self.agent.follow_plan)
        proposed = None
        if self._shadow is not None:
            if decision:
                self._shadow.set_plan(np.asarray(plan_out.plan, dtype=float), w.ego.position, w.ego.heading, w.t)
            if self._shadow.plan_world is not None:
                proposed = tuple(float(v) for v in self._shadow.control(w.ego, w.t))
        if follow:
            if decision:
                self.tracker.set_plan(np.asarray(plan_out.plan, dtype=float), w.ego.position, w.ego.heading, w.t)
            acc, steer = self.tracker.control(w.ego, w.t)
            if kind == "planner":
                proposed = (float(acc), float(steer))
        else:
            acc, steer = self.agent.control(w)
        ego = w.ego
        info = w.step(acc, steer)
        traffic = np.array([[v.position[0], v.position[1], v.heading, v.speed] for v in w.traffic()], dtype=float).reshape(-1, 4)
        if kind == "switching":
            driver = str(self.agent.driver)
            start = driver != "rip" and self._prev_driver == "rip"
            end = driver == "rip" and self._prev_driver != "rip"
            self._prev_driver = driver
            query = bool(decision and self.agent.queried)
            tau = None if self.agent.tau is None else float(self.agent.tau)
            version = int(self.agent.model_version)
            expert = not follow and driver != "fallback"
            intervention = expert
            source = driver if driver in ("person", "autopilot", "fallback") else "rip"
        else:
            driver = str(self.agent.name)
            start = end = query = False
            tau, version = None, 0
            expert = kind == "direct"
            intervention = False
            source = ("person" if driver == "person" else "autopilot") if expert else "rip"
        rec = StepRecord(
            step=self.step_index,
            t=info.t,
            decision=decision,
            position=(float(ego.position[0]), float(ego.position[1])),
            heading=float(ego.heading),
            speed=float(ego.speed),
            acceleration=float(acc),
            steering=float(steer),
            s=float(ego.s),
            driver=driver,
            infractions=[i.kind for i in info.new_infractions],
            plan=plan_out,
            traffic=traffic,
            tau=tau,
            model_version=version,
            query=query,
            intervention_start=start,
            intervention_end=end,
            expert=expert,
            intervention=intervention,
            source=source,
            proposed=proposed,
            goals=self.observation.goals if decision else None,
            decision_pose=self._decision_pose() if decision else None,
            events=event_kinds(query, start, end, driver),
        )
        self.records.append(rec)
        self.step_index += 1
        if decision and expert:
            self._pending_labels.append(rec.step)
        if self._pending_labels:
            keep = []
            for k in self._pending_labels:
                y = self.driven_label(k)
                if y is None:
                    keep.append(k)
                else:
                    rec.labels.append((k, y))
            self._pending_labels = keep
        if self.world.done and self._pending_labels:
            # the episode ends: label every pending decision with what was driven (NaN beyond)
            for k in self._pending_labels:
                y = self.driven_label(k, partial=True)
                if y is not None:
                    rec.labels.append((k, y))
            self._pending_labels = []
        if kind == "switching":
            self.agent.observe_step(self, rec)
        return rec

    def run(self, max_steps: int | None = None) -> dict:
        n = 0
        while not self.done and (max_steps is None or n < max_steps):
            self.step()
            n += 1
        return self.summary()

    def summary(self) -> dict:
        out = self.world.summary()
        out["agent"] = self.agent.name
        return out

    def trajectory(self) -> np.ndarray:
        """Ego positions after every step -> [S, 2] (world frame)."""
        return np.array([r.position for r in self.records]) if self.records else np.zeros((0, 2))

    def events(self) -> list[dict]:
        """Every event of the episode so far: ``{"kind", "step", "t", "driver"}``
        (``StepRecord.events``, plus one ``infraction`` entry per infraction with ``what``)."""
        out = []
        for r in self.records:
            out += [{"kind": k, "step": r.step, "t": r.t, "driver": r.driver} for k in r.events]
            out += [{"kind": "infraction", "step": r.step, "t": r.t, "driver": r.driver, "what": k} for k in r.infractions]
        return out

    def driven_plans(self) -> tuple[list[int], np.ndarray]:
        """For every decision step whose full horizon was driven: ``driven_label`` of that
        step -> (decision indices, [D, T, 2]). The expert labels of a demonstration."""
        keep, plans = [], []
        for d, step in enumerate(self.decision_steps):
            y = self.driven_label(step)
            if y is None:
                break
            plans.append(y)
            keep.append(d)
        return keep, (np.array(plans, dtype=np.float32) if plans else np.zeros((0, self.cfg.plan_steps, 2), np.float32))
