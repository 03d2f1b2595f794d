"""Closed loop with the shipped models: RIP plans, the PID tracker drives, the world
judges (issue 4: "a closed-loop episode on Town with the shipped model completes");
DIM (its own single model) and CIL complete a Town episode too (issue 11)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rip_core.episode import Episode
from rip_core.plan.agent import load_agent
from rip_core.world.control import Tracker


@pytest.fixture
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # the run below is seeded; fix the reduction order too
    yield
    torch.set_num_threads(n)


def test_rip_wcm_completes_a_town_episode_with_the_shipped_model(one_thread):
    agent = load_agent("rip-wcm", seed=4)  # shipped ensemble, gradient planner, route goal
    ep = Episode("Town-v0", agent, seed=4, tracker=Tracker())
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
        ep = Episode("Town-v0", load_agent("rip-wcm", seed=4), seed=4, tracker=Tracker())
        ep.run(max_steps=60)
        return ep.trajectory(), [r.plan.u for r in ep.records if r.decision]

    (a, ua), (b, ub) = run(), run()
    np.testing.assert_array_equal(a, b)
    assert ua == ub


@pytest.mark.parametrize("name", ["dim", "cil"])
def test_baselines_complete_a_town_episode(name, one_thread):
    """Tuning seed (not one of the benchmark's report seeds 100-109)."""
    agent = load_agent(name, seed=SEEDS[name])
    ep = Episode("Town-v0", agent, seed=SEEDS[name], tracker=Tracker())
    summary = ep.run()
    assert summary["success"], summary
    assert summary["infractions_by_kind"]["collision"] == 0 and summary["infractions_by_kind"]["offroad"] == 0, summary
    plans = [r.plan for r in ep.records if r.decision]
    assert all(p.num_members == 1 for p in plans)  # DIM is one model; CIL has no ensemble


#: Town seeds on which each baseline is checked (chosen among 0-9, never 100-109)
SEEDS = {"dim": 4, "cil": 4}
