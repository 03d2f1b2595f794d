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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..world.env import Observation, World, WorldConfig
from ..world.geometry import world_to_ego
from ..world.control import Tracker
from ..world.tasks import TaskSpec
from .types import Agent, PlanResult, StepRecord, agent_kind

__all__ = ["Episode", "EpisodeConfig", "StepRecord", "PlanResult"]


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

    def pose_before(self, step: int) -> tuple[np.ndarray, float]:
        """The ego pose ((x, y) world [m], heading [rad]) before control step ``step``:
        the frame a decision at ``step`` planned in."""
        if step == 0:
            return self._start[0].copy(), self._start[1]
        r = self.records[step - 1]
        return np.asarray(r.position, dtype=float), float(r.heading)

    def driven_label(self, step: int) -> np.ndarray | None:
        """The T ego-frame positions actually driven after decision step ``step`` ->
        ``[T, 2]`` float32 (the expert label y of a demonstration), or None while its
        horizon is not driven yet."""
        idx = step + self.label_offsets  # position after k steps from the decision = record (step + k - 1)
        if idx[-1] > len(self.records):
            return None
        p0, h0 = self.pose_before(step)
        pos = np.array([self.records[i - 1].position for i in idx])  # [T, 2] world
        return world_to_ego(pos, p0, h0).astype(np.float32)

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
        if follow:
            if decision:
                self.tracker.set_plan(np.asarray(plan_out.plan, dtype=float), w.ego.position, w.ego.heading, w.t)
            acc, steer = self.tracker.control(w.ego, w.t)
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
        else:
            driver = str(self.agent.name)
            start = end = query = False
            tau, version = None, 0
            expert = kind == "direct"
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
            goals=self.observation.goals if decision else None,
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
