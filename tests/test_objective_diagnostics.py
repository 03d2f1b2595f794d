"""The per-decision objective and uncertainty diagnostics (rip_core.plan.agent.decision_diagnostics) by
hand, and the lane goal of a real agent in a real world."""

import numpy as np
import pytest

from rip_core.plan.agent import decision_diagnostics
from rip_core.plan.aggregate import parse_operator

# K = 3 members x N = 4 candidates: single picks 0, BCM 1, MA 2, WCM 3
LL = np.array([[10.0, 0.0, 4.0, 1.0], [-5.0, 12.0, 4.0, 1.0], [-5.0, -6.0, -1.0, 1.0]])
# candidate n drives T = 2 steps at lateral offset n metres
CAND = np.array([[[1.0, n], [2.0, n]] for n in range(4)])


def test_each_operator_picks_its_own_plan_from_the_same_candidates():
    d = decision_diagnostics(CAND, LL, np.zeros(4), parse_operator("wcm"), chosen=3)
    assert d["op_choices"] == {"single": 0, "bcm": 1, "ma": 2, "wcm": 3} and d["op_disagree"]
    assert d["prior_term"] == 1.0 and d["goal_term"] == 0.0
    var = LL.var(axis=0)
    assert d["u_cand_max"] == pytest.approx(var.max()) and d["u_cand_mean"] == pytest.approx(var.mean())
    # members' own best plans: 0, 1, 3 -> pairwise displacements 1, 3, 2 m
    assert d["member_spread"] == pytest.approx(2.0)


def test_goal_argmax_and_a_goal_term_that_overrides_the_operators():
    op = parse_operator("wcm")
    assert decision_diagnostics(CAND, LL, np.array([0.0, 0, 0, 0.5]), op, 3)["goal_argmax_is_choice"]
    assert not decision_diagnostics(CAND, LL, np.array([0.5, 0, 0, 0]), op, 3)["goal_argmax_is_choice"]
    big = decision_diagnostics(CAND, LL, np.array([0.0, 0, 50.0, 0]), op, 2)  # the goal decides: all agree
    assert set(big["op_choices"].values()) == {2} and not big["op_disagree"] and big["goal_argmax_is_choice"]
    assert big["goal_term"] == 50.0 and big["prior_term"] == -1.0


def test_one_member_has_no_spread_and_no_disagreement():
    d = decision_diagnostics(CAND, LL[:1], np.zeros(4), parse_operator("single"), 0)
    assert not d["op_disagree"] and np.isnan(d["member_spread"]) and d["u_cand_max"] == 0.0


def test_agent_plans_against_the_worlds_lane_centre_line(one_thread):
    from rip_core.agents import AgentSpec, build_agent
    from rip_core.world.env import World

    agent, _ = build_agent(AgentSpec("rip-wcm", planner_kwargs={"num_restarts": 4, "steps": 2}))
    w = World("AbnormalTurns1-v0")
    obs = w.reset(5)
    agent.reset(w)
    c = agent.corridor(obs)
    assert c is not None and c.target == pytest.approx(4.0 + 40.0, abs=0.5)  # back 4 m + 5 goals x 8 m
    r = agent.plan(obs)
    assert r.goal_term + r.prior_term == pytest.approx(r.score_chosen, rel=1e-4, abs=1e-2)
    assert np.isnan(r.dim_nll)  # no DIM model given
    # an observation that is not the world's current one falls back to the goals' chords
    w.step(0.0, 0.0)
    assert agent.corridor(obs) is None
