"""The loop's record: ``Episode`` returns a complete, typed ``StepRecord`` every step
(pose, plan, events, driver, tau, model version, labels); ``pose_before`` and the
driven label are public and exist once; the recorder and the benchmark write the one
step schema from it."""

from __future__ import annotations

import numpy as np
import pytest

from rip_core.loop.episode import Episode
from rip_core.bench.publish import STEP_COLUMNS
from rip_core.loop.schema import COLUMNS, STEP_TABLE, features, step_row, step_schema
from rip_core.loop.types import PlanResult, StepRecord
from rip_core.world.expert import Autopilot


@pytest.fixture(scope="module")
def autopilot_episode():
    ep = Episode("Town-v0", Autopilot(), seed=0)
    start = (ep.world.ego.position.copy(), float(ep.world.ego.heading))
    ep.run(max_steps=70)
    return ep, start


def test_record_is_complete_for_a_direct_driver(autopilot_episode):
    ep, _ = autopilot_episode
    assert len(ep.records) == 70 and all(isinstance(r, StepRecord) for r in ep.records)
    for r in ep.records:
        assert r.driver == "autopilot" and r.plan is None and r.u is None and r.tau is None and r.model_version == 0
        assert r.events == [] and r.expert  # the autopilot is an expert: nobody intervenes, its driving is a label
        assert r.traffic.ndim == 2 and r.traffic.shape[1] == 4
    # traffic is the world's after the step: the last record matches the world now
    now = np.array([[v.position[0], v.position[1], v.heading, v.speed] for v in ep.world.traffic()])
    np.testing.assert_allclose(ep.records[-1].traffic, now.reshape(-1, 4))


def test_pose_before_is_the_start_then_the_previous_record(autopilot_episode):
    ep, (p0, h0) = autopilot_episode
    p, h = ep.pose_before(0)
    np.testing.assert_array_equal(p, p0)
    assert h == h0
    for k in (1, 2, 37, 69):
        p, h = ep.pose_before(k)
        assert tuple(p) == ep.records[k - 1].position and h == ep.records[k - 1].heading
    # the start is the world's pose before any step: the first record moved away from it
    assert np.linalg.norm(np.asarray(ep.records[0].position) - p0) > 0


def test_driven_label_is_the_driven_future_in_the_decision_frame(autopilot_episode):
    ep, _ = autopilot_episode
    off = ep.label_offsets  # [T] control steps to each plan point: 0.5 s at 10 Hz -> 5, 10, ..., 40
    assert list(off) == [5, 10, 15, 20, 25, 30, 35, 40]
    y = ep.driven_label(10)
    assert y.shape == (8, 2) and y.dtype == np.float32
    # by hand: the position after step 10 + 40 - 1, rotated into the heading before step 10
    (px, py), h = ep.pose_before(10)
    wx, wy = ep.records[10 + 40 - 1].position
    c, s = np.cos(h), np.sin(h)
    np.testing.assert_allclose(y[-1], [c * (wx - px) + s * (wy - py), -s * (wx - px) + c * (wy - py)], atol=1e-4)
    assert y[-1, 0] > 5.0  # driving forward: x (ego forward) grows
    assert ep.driven_label(40) is None  # its horizon runs past the 70 steps driven
    # the records carry each expert decision's label at the step that completes it, once
    got = {k: (r.step, lab) for r in ep.records for k, lab in r.labels}
    keep, plans = ep.driven_plans()
    assert sorted(got) == [ep.decision_steps[d] for d in keep] == list(range(0, 31, 2))
    for d, yd in zip(keep, plans):
        step = ep.decision_steps[d]
        done_at, lab = got[step]
        assert done_at == step + off[-1] - 1
        np.testing.assert_array_equal(lab, yd)


def test_one_schema_for_the_recorder_and_the_benchmark(autopilot_episode):
    ep, _ = autopilot_episode
    r = ep.records[12]
    row = step_row(r, task="Town-v0", seed=0, wall_time=1.0)
    # every column of the schema but the recorder's own counters, nothing else
    assert set(row) == set(COLUMNS) - {c.name for c in STEP_TABLE if c.recorder}
    # one declaration: the arrow schema, the descriptions and LeRobot's features are the table's
    assert step_schema().names == list(COLUMNS) == list(features()) == [c.name for c in STEP_TABLE]
    assert set(STEP_COLUMNS) <= set(row)  # the benchmark's step table is a view of the same row
    assert (row["ego_x"], row["ego_y"]) == r.position and row["frame_index"] == 12 and row["timestamp"] == np.float32(r.timestamp) == np.float32(1.2) and r.timestamp == r.step / 10  # the step's start
    assert row["driver"] == "autopilot" and row["chosen"] == -1 and row["u"] is None and row["tau"] is None
    assert row["infractions"] == r.infractions and not (row["query"] or row["intervention_start"] or row["intervention_end"])
    assert np.array(row["traffic"]).shape == r.traffic.shape


def _rip_adarip(tau: float, seed: int = 0):
    from rip_core.adarip import AdaRIPConfig
    from rip_core.agents import AgentSpec, build_agent

    spec = AgentSpec("rip-wcm", planner="sample", planner_kwargs={"samples_per_member": 4}, seed=seed, adarip=AdaRIPConfig(query="autopilot", tau=tau, tau_exit=0.0, update="manual"))
    return build_agent(spec)


def test_switching_agent_events_driver_tau_and_version_are_on_the_record(one_thread):
    agent, tracker = _rip_adarip(tau=0.0)  # u > 0 always: the first decision queries the autopilot
    ep = Episode("Town-v0", agent, seed=1, tracker=tracker)
    for _ in range(20):
        ep.step()
    first = ep.records[0]
    assert isinstance(first.plan, PlanResult) and first.plan.num_candidates == 20 and first.u is not None
    assert first.query and first.intervention_start and first.driver == "autopilot" and first.events == ["query", "intervention"]
    assert all(r.tau == 0.0 and r.model_version == 0 for r in ep.records)
    assert all(r.expert and r.driver == "autopilot" for r in ep.records)  # tau_exit 0: never hands back by itself
    assert sum(r.query for r in ep.records) == agent.counters["queries"] == 1
    # a hand-back ends the intervention at the next decision: RIP drives, the event is on that step
    agent.hand_back()
    while not ep.records[-1].intervention_end:
        ep.step()
    last = ep.records[-1]
    assert last.decision and last.driver == "rip" and not last.expert and last.events == ["hand_back"]
    assert [e["kind"] for e in ep.events() if e["kind"] != "infraction"] == ["query", "intervention", "hand_back"]
    # the step table carries the events and tau (the benchmark's and the recorder's alike)
    rows = [step_row(r, task="Town-v0", seed=1) for r in ep.records]
    assert rows[0]["query"] and rows[0]["intervention_start"] and rows[-1]["intervention_end"] and rows[0]["tau"] == 0.0
    assert rows[0]["chosen"] == first.plan.chosen and len(rows[0]["candidates"]) == 20 and rows[0]["u"] == pytest.approx(first.plan.u)


def test_agents_that_break_the_protocol_are_refused():
    class NoKind(Autopilot):
        kind = "driving"

    with pytest.raises(TypeError, match="kind must be one of direct, planner, switching"):
        Episode("Town-v0", NoKind(), seed=0).step()

    class BarePlanner:
        kind = "planner"
        name = "bare"

        def reset(self, world):
            pass

        def plan(self, obs):
            return np.zeros((8, 2))

    from rip_core.world.control import Tracker

    with pytest.raises(TypeError, match="must return a PlanResult"):
        Episode("Town-v0", BarePlanner(), seed=0, tracker=Tracker()).step()
