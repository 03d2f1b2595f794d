"""Closed loop with the shipped model: RIP plans, the PID tracker drives, the world
judges (issue 4: "a closed-loop episode on Town with the shipped model completes")."""

from __future__ import annotations

import numpy as np

from rip_core.loop.episode import Episode
from rip_core.agents import AgentSpec, build_agent


def test_rip_wcm_completes_a_town_episode_with_the_shipped_model(one_thread):
    agent, tracker = build_agent(AgentSpec("rip-wcm", seed=4))  # shipped ensemble, gradient planner, route goal
    ep = Episode("Town-v0", agent, seed=4, tracker=tracker)
    summary = ep.run()
    assert summary["success"], summary
    assert summary["infractions"] == 0, summary
    assert summary["distance_m"] > 0.9 * summary["route_m"]
    plans = [r.plan for r in ep.records if r.decision]
    assert len(plans) >= 5 * 10  # 5 Hz decisions over >= 10 s
    K = plans[0].num_members
    assert K == 5
    for p in plans[::25]:
        assert p.candidates.shape[1:] == (8, 2) and p.loglik.shape == (K, p.num_candidates)
        assert np.isfinite(p.u) and p.u >= 0
    # it drives like a car: moving at a town speed on average, not crawling
    speeds = np.array([r.speed for r in ep.records])
    assert speeds.mean() > 4.0


def test_closed_loop_replays_identically(one_thread):
    def run():
        a, tr = build_agent(AgentSpec("rip-wcm", seed=4))
        ep = Episode("Town-v0", a, seed=4, tracker=tr)
        ep.run(max_steps=60)
        return ep.trajectory(), [r.plan.u for r in ep.records if r.decision]

    (a, ua), (b, ub) = run(), run()
    np.testing.assert_array_equal(a, b)
    assert ua == ub
