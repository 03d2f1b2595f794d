"""Measurement tools for the PID ``Tracker`` (``world/control.py`` holds the tracker
itself): how closely does it execute the expert's own plans
(``tracking_error``, the paper's Assumption 2 measured), and the autopilot as a
planner driven through it (``ExpertPlanAgent``). ``benchmarks/bench_tracker.py``
prints the figures."""

from __future__ import annotations

import copy

import numpy as np

from ..loop.types import PlanResult
from ..world.control import Tracker, TrackerConfig
from ..world.env import copy_world
from ..world.geometry import world_to_ego


def _stats(x: np.ndarray) -> dict:
    if len(x) == 0:
        return {"mean": float("nan"), "median": float("nan"), "p90": float("nan")}
    return {"mean": float(np.mean(x)), "median": float(np.median(x)), "p90": float(np.percentile(x, 90))}


def track_in_copy(world, plan: np.ndarray, tracker: Tracker, steps_per_point: int, n_steps: int) -> tuple[np.ndarray, int]:
    """Drive ``world`` (a copy: it is changed) with ``tracker`` following ``plan``
    for ``n_steps`` control steps; terminations are ignored so the horizon is
    always full. -> (ego-frame positions at every ``steps_per_point``-th step
    [n_steps // steps_per_point, 2], number of infractions committed)."""
    ego = world.ego
    p0, h0 = ego.position.copy(), float(ego.heading)
    tracker.reset()
    tracker.set_plan(plan, p0, h0, world.t)
    out = []
    n_inf = 0
    for k in range(1, n_steps + 1):
        acc, steer = tracker.control(world.ego, world.t)
        world.done = False  # a sandbox: keep going through goal, timeout or crash
        info = world.step(acc, steer)
        n_inf += len(info.new_infractions)
        if k % steps_per_point == 0:
            out.append(world.ego.position.copy())
    return world_to_ego(np.array(out), p0, h0), n_inf


def tracking_error(task: str, seeds, every: int = 5, tracker_config: TrackerConfig | None = None, world_config=None, episode_config=None, expert=None) -> dict:
    """Execution error of expert plans under the tracker (Assumption 2, measured).

    For each seed: drive the Autopilot through an ``Episode``, keeping a copy of
    the world at every ``every``-th decision step; afterwards, in each copy, the
    Tracker follows the expert's driven plan y for that step (its full horizon,
    traffic in the copy reacting as it would) and the executed positions at the
    plan's time stamps are compared with y. -> ``{"n", "ade", "fde", "err_1s"
    (each mean/median/p90, metres), "infractions" (in the copies), "per_sample"}``.
    The copies are exact: the world replays identically from a deep copy.
    """
    from ..loop.episode import Episode, EpisodeConfig
    from ..world.expert import Autopilot

    ecfg = episode_config or EpisodeConfig()
    tcfg = tracker_config or TrackerConfig(dt_plan=ecfg.horizon_s / ecfg.plan_steps)
    ade, fde, e1, n_inf, where = [], [], [], 0, []
    for seed in seeds:
        ep = Episode(task, expert if expert is not None else Autopilot(), seed=int(seed), world_config=world_config, config=ecfg)
        snaps: dict[int, object] = {}
        while not ep.done:
            if ep.step_index % ep.every == 0 and (ep.step_index // ep.every) % every == 0:
                snaps[ep.step_index // ep.every] = copy_world(ep.world)
            ep.step()
        keep, plans = ep.driven_plans()
        sim_hz = ep.world.config.sim_hz
        per_point = int(round(tcfg.dt_plan * sim_hz))
        i_1s = int(round(1.0 / tcfg.dt_plan)) - 1
        for d, y in zip(keep, plans):
            if d not in snaps:
                continue
            w = snaps.pop(d)
            got, ninf = track_in_copy(w, y, Tracker(tcfg), per_point, per_point * len(y))
            err = np.linalg.norm(got - y, axis=1)  # [T]
            ade.append(float(err.mean()))
            fde.append(float(err[-1]))
            e1.append(float(err[min(i_1s, len(err) - 1)]))
            n_inf += ninf
            where.append((int(seed), int(d)))
    ade, fde, e1 = np.array(ade), np.array(fde), np.array(e1)
    return {
        "task": task,
        "n": int(len(ade)),
        "ade": _stats(ade),
        "fde": _stats(fde),
        "err_1s": _stats(e1),
        "infractions": int(n_inf),
        "per_sample": {"seed_decision": where, "ade": ade, "fde": fde, "err_1s": e1},
    }


# ---------------------------------------------------------------------------------------------
# closed loop: the autopilot as a planner, executed by the tracker


class ExpertPlanAgent:
    """A planner-kind agent that returns the autopilot's intended plan.

    At each decision it rolls a copy of the world ``horizon_s`` forward with the
    autopilot driving and returns the ego positions every ``dt_plan`` in the
    ego frame (a ``PlanResult.from_plan`` of ``[T, 2]``: one candidate, no uncertainty). The autopilot's internal state (its yielding timer)
    is carried from the roll to the next decision, as if it had driven. A
    measurement tool (~40 world steps per decision), not a fast agent.
    """

    kind = "planner"
    name = "autopilot-plan"

    def __init__(self, horizon_s: float = 4.0, dt_plan: float = 0.5, autopilot_config=None):
        from ..world.expert import Autopilot

        self.horizon_s, self.dt_plan = horizon_s, dt_plan
        self.autopilot = Autopilot(autopilot_config)
        self.world = None

    def reset(self, world) -> None:
        self.world = world
        self.autopilot.reset(world)
        self._snap: list = []
        self._t_last: float | None = None

    def plan(self, observation=None) -> PlanResult:
        w = self.world
        if w is None:
            raise RuntimeError("ExpertPlanAgent.plan before reset(world)")
        # carry the autopilot's state as it would be after driving since the last decision
        if self._t_last is not None and self._snap:
            k = int(round((w.t - self._t_last) / w.dt))
            if k >= 1:
                self.autopilot = self._snap[min(k, len(self._snap)) - 1]
        self._t_last = w.t
        sim = copy_world(w)
        ap = copy.deepcopy(self.autopilot)
        p0, h0 = sim.ego.position.copy(), float(sim.ego.heading)
        per_point = int(round(self.dt_plan / sim.dt))
        n = int(round(self.horizon_s / self.dt_plan)) * per_point
        pts, snaps = [], []
        for k in range(1, n + 1):
            acc, steer = ap.control(sim)
            if k <= 10:
                snaps.append(copy.deepcopy(ap))
            sim.done = False
            sim.step(acc, steer)
            if k % per_point == 0:
                pts.append(sim.ego.position.copy())
        self._snap = snaps
        return PlanResult.from_plan(world_to_ego(np.array(pts), p0, h0), planner="autopilot")


def expert_plan_agent(**kwargs) -> ExpertPlanAgent:
    """The autopilot as a planner (``kind = "planner"``, ``name = "autopilot-plan"``)."""
    return ExpertPlanAgent(**kwargs)
