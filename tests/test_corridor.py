"""The lane goal likelihood (rip_core.plan.corridor): flat inside the lane, a penalty for
leaving it, progress toward the furthest goal, the closed-form gradient, and the corridor
read from a real world's road network."""

import numpy as np
import pytest
import torch

from rip_core.plan.corridor import Corridor, goals_corridor, lane_constants, lane_loglik, lane_value_and_grad, route_centreline
from rip_core.world.env import World


def _turn():
    """A quarter circle of radius 12 m from the ego heading +x, turning left, then straight."""
    a = np.linspace(0, np.pi / 2, 40)
    arc = np.stack([12 * np.sin(a), 12 * (1 - np.cos(a))], -1)
    tail = arc[-1] + np.stack([np.zeros(20), np.arange(1, 21)], -1)
    return np.vstack([[[-3.0, 0.0]], arc, tail])


def test_flat_inside_the_lane_and_penalised_outside():
    poly = np.array([[-2.0, 0.0], [60.0, 0.0]])
    T = 8
    x = np.linspace(2, 16, T)
    on = [np.stack([x, np.full(T, dy)], -1) for dy in (0.0, 0.5, -0.9)]
    off = np.stack([x, np.full(T, 2.0)], -1)
    v = lane_loglik(np.array(on + [off]), poly, epsilon=0.5, half_width=1.0, reach=None)
    assert np.allclose(v[:3], 0.0)  # the corridor does not rank on-lane plans
    assert v[3] == pytest.approx(-0.5 * T * (1.0 / 0.5) ** 2)


def test_progress_prefers_reaching_the_target_but_is_one_sided():
    poly = np.array([[0.0, 0.0], [80.0, 0.0]])
    T = 8
    plans = np.array([np.stack([np.linspace(1, L, T), np.zeros(T)], -1) for L in (5.0, 20.0, 40.0, 50.0)])
    v = lane_loglik(plans, Corridor(poly, 40.0), reach=16.0)
    assert v[0] < v[1] < v[2]
    assert v[2] == pytest.approx(0.0) and v[3] == pytest.approx(0.0)  # past the target costs nothing
    assert v[1] == pytest.approx(-0.5 * 20.0**2 / 16.0**2, rel=1e-5)


def test_the_centre_line_follows_the_turn_where_the_chords_cut_it():
    poly = _turn()
    a = np.linspace(0.1, 1.2, 8)
    on_turn = np.stack([12 * np.sin(a), 12 * (1 - np.cos(a))], -1)[None]  # the lane itself
    assert lane_loglik(on_turn, poly, half_width=0.0, reach=None)[0] == pytest.approx(0.0, abs=1e-3)
    # goals 8 m apart along the arc: the chords lie inside the turn, up to ~0.7 m off the lane
    s = 8.0 * np.arange(1, 4) / 12.0
    goals = np.stack([12 * np.sin(s), 12 * (1 - np.cos(s))], -1)
    chord = goals_corridor(goals)
    assert lane_loglik(on_turn, chord, half_width=0.0, reach=None)[0] < -0.5


@pytest.mark.parametrize("reach", [16.0, None])
def test_closed_form_gradient_equals_autograd(reach):
    g = torch.Generator().manual_seed(0)
    poly = torch.as_tensor(_turn(), dtype=torch.float64)
    y = (torch.rand(12, 8, 2, generator=g, dtype=torch.float64) * torch.tensor([20.0, 14.0]) - torch.tensor([0.0, 2.0])).requires_grad_(True)
    c = Corridor(poly.numpy(), 30.0)
    v = lane_loglik(y, c, epsilon=0.5, half_width=1.0, reach=reach)
    (ga,) = torch.autograd.grad(v.sum(), y)
    v2, g2 = lane_value_and_grad(y.detach(), c, epsilon=0.5, half_width=1.0, reach=reach)
    assert torch.allclose(v.detach(), v2) and torch.allclose(ga, g2, atol=1e-9)
    vn, gn = lane_value_and_grad(y.detach().numpy(), c, epsilon=0.5, half_width=1.0, reach=reach)
    assert np.allclose(vn, v2.numpy()) and np.allclose(gn, g2.numpy())
    # the segment constants made once (as a planner does per decision) give the same
    k = lane_constants(c, like=y.detach().numpy())
    vc, gc = lane_value_and_grad(y.detach().numpy(), None, epsilon=0.5, half_width=1.0, reach=reach, constants=k)
    assert np.array_equal(vc, vn) and np.array_equal(gc, gn)
    # and so does float32 (the planners' dtype), to float32 rounding
    v32, g32 = lane_value_and_grad(y.detach().numpy().astype(np.float32), c, epsilon=0.5, half_width=1.0, reach=reach)
    assert v32.dtype == np.float32 and np.allclose(v32, vn, atol=1e-3) and np.allclose(g32, gn, atol=1e-4)


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="epsilon"):
        lane_loglik(np.zeros((1, 8, 2)), np.array([[0.0, 0], [1, 0]]), epsilon=0.0)
    with pytest.raises(ValueError, match="centreline"):
        lane_loglik(np.zeros((1, 8, 2)), np.zeros((1, 2)))


def test_corridor_from_a_worlds_road_network_runs_along_the_route():
    w = World("AbnormalTurns1-v0")
    w.reset(3)
    cl = route_centreline(w)
    from rip_core.plan.agent import RIPAgent  # noqa: F401  (the agent builds it the same way)

    c = cl.corridor(w.ego.s, w.ego.position, w.ego.heading, target=w.ego.s + 40.0)
    # the goals the observation gives lie on the route's lanes: on the centre line
    goals = w.observe().goals
    v = lane_loglik(goals[None], c, half_width=0.0, reach=None)
    assert v[0] > -0.05
    # the ego projects at the corridor's start + 4 m (back), near its origin
    from rip_core.plan.corridor import _project

    d, s = _project(np.zeros((1, 2)), c.points)
    assert d[0] < 2.0 and s[0] == pytest.approx(4.0, abs=2.0)
