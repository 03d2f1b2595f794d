"""The one driving loop every consumer shares (benchmark, dashboard, collection, tests).

``Episode`` owns a ``World`` and an agent and advances them one control step
at a time. An agent either controls the car directly (the autopilot, a person)
or returns a plan that the PID ``Tracker`` executes (learned agents). Decisions
happen at ``decision_hz``; control at the world's ``sim_hz``.

Agent protocol (duck-typed):
  ``reset(world)``;
  ``control(world) -> (acceleration, steering)`` for direct drivers, or
  ``plan(observation) -> PlanResult | np.ndarray [T, 2]`` for planners
  (``agent.kind`` is ``"direct"`` or ``"planner"``).

A third kind, ``"switching"`` (AdaRIP, the dashboard's takeover), plans at every
decision like a planner and then says who drives until the next decision:
``agent.follow_plan`` True -> the Tracker drives ``result.plan``; False ->
``agent.control(world)`` drives directly (an expert: the autopilot or a person).
``agent.driver`` (str) names who drove each step in the records. Any agent may
define ``observe_step(episode, record)``, called after every control step (AdaRIP
uses it to collect the driven futures of queried steps as labels).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .world.env import Observation, World, WorldConfig


@dataclass
class EpisodeConfig:
    decision_hz: int = 5
    horizon_s: float = 4.0  # plan horizon
    plan_steps: int = 8  # T positions at horizon_s / plan_steps spacing
    record_observations: bool = False  # keep the raster of every decision step


@dataclass
class StepRecord:
    """What happened in one control step."""

    step: int
    t: float
    decision: bool  # an agent decision happened at this step
    position: tuple[float, float]
    heading: float
    speed: float
    acceleration: float  # commanded
    steering: float
    s: float  # progress along the route [m]
    driver: str  # who drove: autopilot, rip, person, ...
    infractions: list[str] = field(default_factory=list)
    plan: Any = None  # the agent's output at a decision step (PlanResult or [T, 2])


class Episode:
    """Drive one episode of a task with one agent."""

    def __init__(self, task: str, agent, seed: int = 0, world_config: WorldConfig | None = None, config: EpisodeConfig | None = None, tracker=None):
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
        self.current_plan = None
        self._start = (self.world.ego.position.copy(), float(self.world.ego.heading))
        if hasattr(self.agent, "reset"):
            self.agent.reset(self.world)
        if self.tracker is not None:
            self.tracker.reset()
        self._obs = obs
        return obs

    @property
    def done(self) -> bool:
        return self.world.done

    def step(self) -> StepRecord:
        w = self.world
        decision = self.step_index % self.every == 0
        plan_out = None
        if decision:
            self._obs = w.observe() if self.step_index else self._obs
            self.decision_steps.append(self.step_index)
            if self.cfg.record_observations:
                self.observations.append(self._obs)
        kind = getattr(self.agent, "kind", "direct")
        if decision and kind != "direct":
            plan_out = self.agent.plan(self._obs)
        # a planner's plan drives through the Tracker; a switching agent says who drives
        follow = kind != "direct" and (kind != "switching" or self.agent.follow_plan)
        if follow:
            if decision:
                plan = getattr(plan_out, "plan", plan_out)
                self.tracker.set_plan(np.asarray(plan, dtype=float), w.ego.position, w.ego.heading, w.t)
            acc, steer = self.tracker.control(w.ego, w.t)
        else:
            acc, steer = self.agent.control(w)
        ego = w.ego
        info = w.step(acc, steer)
        rec = StepRecord(
            self.step_index,
            info.t,
            decision,
            (float(ego.position[0]), float(ego.position[1])),
            float(ego.heading),
            float(ego.speed),
            float(acc),
            float(steer),
            float(ego.s),
            str(self.agent.driver) if kind == "switching" else getattr(self.agent, "name", type(self.agent).__name__),
            [i.kind for i in info.new_infractions],
            plan_out,
        )
        self.records.append(rec)
        self.step_index += 1
        if hasattr(self.agent, "observe_step"):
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
        out["agent"] = getattr(self.agent, "name", type(self.agent).__name__)
        return out

    def trajectory(self) -> np.ndarray:
        """Ego positions after every step -> [S, 2] (world frame)."""
        return np.array([r.position for r in self.records]) if self.records else np.zeros((0, 2))

    def driven_plans(self) -> tuple[list[int], np.ndarray]:
        """For every decision step whose full horizon was driven: the T future ego
        positions actually driven, in the ego frame at that step -> (decision
        indices, [D, T, 2]). This is the expert label y of a demonstration."""
        from .world.observe import world_to_ego

        w = self.world
        dt = 1.0 / w.config.sim_hz
        spacing = self.cfg.horizon_s / self.cfg.plan_steps
        offsets = np.round(np.arange(1, self.cfg.plan_steps + 1) * spacing / dt).astype(int)
        # positions[k] = ego position after k steps (index 0 = start)
        start = self._start
        pos = np.vstack([start[0][None], self.trajectory()])
        heads = np.concatenate([[start[1]], [r.heading for r in self.records]])
        keep, plans = [], []
        for d, step in enumerate(self.decision_steps):
            idx = step + offsets
            if idx[-1] >= len(pos):
                break
            plans.append(world_to_ego(pos[idx], pos[step], heads[step]))
            keep.append(d)
        return keep, (np.array(plans, dtype=np.float32) if plans else np.zeros((0, self.cfg.plan_steps, 2), np.float32))
