"""The gradient planner's autograd-free fast path (rip_core.plan.fast) against the
autograd reference (GradientPlanner(fast=False)), the closed-form gradients against
autograd, inference mode for the scoring planners, and the decoder workspace pool.

Scenes are recorded from a real autopilot episode on Town (the simulator), planned
with the shipped ensemble (K = 5).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rip_core.learn import gru_kernel
from rip_core.learn.checkpoint import load_model
from rip_core.learn.models import DropoutImitativeModel, EnsembleImitativeModel, ModelConfig
from rip_core.loop.episode import Episode, EpisodeConfig
from rip_core.plan import fast
from rip_core.plan.agent import RIPAgent
from rip_core.plan.aggregate import goal_loglik, parse_operator, route_loglik
from rip_core.plan.planners import GradientPlanner, LibraryPlanner, SampleScorePlanner, encode_observation, make_planner
from rip_core.world.expert import Autopilot

OPERATORS = ["single", "single(3)", "bcm", "ma", "wcm", "cvar(0.4)", "mean_var(1.0)"]

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def shipped():
    return load_model()


@pytest.fixture(scope="module")
def scenes():
    """Five decisions of a recorded autopilot episode on Town (seed 90011, not a training seed)."""
    ep = Episode("Town-v0", Autopilot(), seed=90011, config=EpisodeConfig(record_observations=True))
    ep.run(max_steps=60)
    obs = ep.observations
    assert len(obs) >= 20
    return [obs[i] for i in np.linspace(2, len(obs) - 1, 5).astype(int)]


# ----------------------------------------------------------------------------- same plans


@pytest.mark.parametrize("operator", OPERATORS)
def test_fast_and_autograd_choose_the_same_plans(shipped, scenes, operator):
    fast_agent = RIPAgent(shipped, operator, "gradient")
    ref_agent = RIPAgent(shipped, operator, "gradient", fast=False)
    assert fast_agent.planner.fast and not ref_agent.planner.fast
    fast_agent.reset()
    ref_agent.reset()
    for obs in scenes:
        a, b = fast_agent.plan(obs), ref_agent.plan(obs)
        assert a.chosen == b.chosen
        assert np.abs(a.plan - b.plan).max() <= 1e-4  # metres
        assert np.abs(a.candidates - b.candidates).max() <= 1e-4  # every restart's best iterate
        np.testing.assert_allclose(a.score, b.score, rtol=1e-5, atol=1e-3)
        np.testing.assert_allclose(a.loglik, b.loglik, rtol=1e-5, atol=1e-3)


def test_points_goal_and_30_steps_match_too(shipped, scenes):
    for kwargs in ({"goal": "points"}, {"steps": 30}, {"num_restarts": 3, "goal_weight": 0.5}):
        a_ag = RIPAgent(shipped, "wcm", "gradient", **kwargs)
        r_ag = RIPAgent(shipped, "wcm", "gradient", fast=False, **kwargs)
        a_ag.reset()
        r_ag.reset()
        for obs in scenes[:3]:
            a, b = a_ag.plan(obs), r_ag.plan(obs)
            assert a.chosen == b.chosen, kwargs
            assert np.abs(a.candidates - b.candidates).max() <= 1e-4, kwargs


def test_fast_path_is_the_default_and_falls_back_where_it_cannot_run(shipped, scenes):
    obs = scenes[0]
    model = shipped.model
    ctx = encode_observation(model, obs, shipped.normaliser)
    p = make_planner("gradient")
    assert p.fast
    out = p.plan(model, ctx, obs.goals, "wcm", 0.5)
    assert out.info.get("fast") is True
    ref = make_planner("gradient", fast=False).plan(model, ctx, obs.goals, "wcm", 0.5)
    assert "fast" not in ref.info
    # MC dropout has no fused ensemble decoder: the reference path runs, and plans
    mc = DropoutImitativeModel(ModelConfig(dropout=0.1, mc_samples=3), seed=0).eval()
    mctx = encode_observation(mc, obs, None, torch.Generator().manual_seed(0))
    out = make_planner("gradient", steps=2).plan(mc, mctx, obs.goals, "wcm", 0.5)
    assert "fast" not in out.info and np.isfinite(out.score).all()


# ----------------------------------------------------------------------------- closed forms


@pytest.mark.parametrize("operator", OPERATORS[:1] + OPERATORS[2:])
def test_operator_gradients_equal_autograd(operator):
    op = parse_operator(operator)
    g = torch.Generator().manual_seed(1)
    ll = torch.randn(5, 12, generator=g) * 10
    ll[1, 3] = ll[4, 3] = ll[:, 3].min() - 1.0  # a tie for the worst member
    ll[0, 7] = ll[2, 7] = ll[:, 7].max() + 1.0  # and for the best
    x = ll.clone().requires_grad_(True)
    (want,) = torch.autograd.grad(op(x).sum(), x)
    value, got = fast.operator_value_grad(op, ll)
    torch.testing.assert_close(value, op(ll))
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-7)
    if op.name == "wcm":
        assert got[1, 3] == got[4, 3] == 0.5  # ties share the gradient as autograd's amin does


def _plans(n=7, seed=0):
    g = torch.Generator().manual_seed(seed)
    base = torch.stack([torch.arange(1, 9, dtype=torch.float32) * 2.0, torch.zeros(8)], -1)
    return base + torch.randn(n, 8, 2, generator=g) * 2.0


@pytest.mark.parametrize("reach", [8.0, None])
def test_route_goal_value_and_gradient_equal_autograd(reach):
    y = _plans()
    goals = torch.tensor([[6.0, 0.5], [12.0, 2.0], [18.0, 6.0]])
    x = y.clone().requires_grad_(True)
    v_ref = route_loglik(x, goals, 0.7, reach)
    (g_ref,) = torch.autograd.grad(v_ref.sum(), x)
    v, g = fast.route_value_grad(y, fast._Goal(goals, 0.7, reach))
    torch.testing.assert_close(v, v_ref.detach(), rtol=1e-6, atol=1e-4)
    torch.testing.assert_close(g, g_ref, rtol=1e-4, atol=1e-4)
    # the autograd fallback (for goal terms without a closed form) agrees too
    v2, g2 = fast.autograd_goal_grad("route")(y, fast._Goal(goals, 0.7, reach))
    torch.testing.assert_close(v2, v_ref.detach())
    torch.testing.assert_close(g2, g_ref)


def test_points_goal_value_and_gradient_equal_autograd():
    y = _plans()
    goals = torch.tensor([[14.0, 0.5], [16.0, -1.0]])
    x = y.clone().requires_grad_(True)
    v_ref = goal_loglik(x, goals, 1.5)
    (g_ref,) = torch.autograd.grad(v_ref.sum(), x)
    v, g = fast.points_value_grad(y, fast._Goal(goals, 1.5, None))
    torch.testing.assert_close(v, v_ref.detach(), rtol=1e-6, atol=1e-5)
    torch.testing.assert_close(g, g_ref, rtol=1e-5, atol=1e-6)


def test_in_place_adam_is_torch_adam():
    g = torch.Generator().manual_seed(3)
    p_ref = torch.randn(4, 8, 2, generator=g)
    p = p_ref.clone()
    p_ref.requires_grad_(True)
    opt = torch.optim.Adam([p_ref], lr=0.3)
    adam = fast._Adam(p, 0.3)
    for _ in range(6):
        ascent = torch.randn(4, 8, 2, generator=g)
        p_ref.grad = -ascent  # torch descends on -s
        opt.step()
        adam.ascend(p, ascent)
    assert torch.equal(p, p_ref.detach())  # bitwise


def test_fused_decoder_gradient_equals_autograd_through_the_kernel(shipped, scenes):
    model = shipped.model
    ctx = encode_observation(model, scenes[1], shipped.normaliser)
    y = _plans(9)
    w = torch.randn(model.num_members, 9, generator=torch.Generator().manual_seed(0))
    x = y.clone().requires_grad_(True)
    ll_ref = model.loglik_from_context(ctx, x)
    (g_ref,) = torch.autograd.grad((ll_ref * w).sum(), x)
    with torch.inference_mode():
        dec = fast.FusedDecoder(model, ctx, y)
        ll = dec.forward(y.clone())
        g = dec.grad_y(w)
        dec.close()
    assert torch.equal(ll, ll_ref.detach())  # the same kernel
    assert torch.equal(g, g_ref)


# ----------------------------------------------------------------------------- kernel details


def test_scripted_time_loops_give_the_python_loops_numbers(shipped, scenes):
    model = shipped.model
    ctx = encode_observation(model, scenes[2], shipped.normaliser)
    y = _plans(6).requires_grad_(True)
    saved = gru_kernel._LOOPS
    try:
        out = []
        for loops in ("scripted", "python"):
            if loops == "python":
                py = gru_kernel._Loops.__new__(gru_kernel._Loops)
                py.forward, py.backward, py.scripted = gru_kernel._forward_loop, gru_kernel._backward_loop, False
                gru_kernel._LOOPS = py
            ll = model.loglik_from_context(ctx, y)
            (g,) = torch.autograd.grad(ll.sum(), y)
            out.append((ll.detach(), g))
    finally:
        gru_kernel._LOOPS = saved
    assert torch.equal(out[0][0], out[1][0]) and torch.equal(out[0][1], out[1][1])


def test_workspace_is_reused_at_200_restarts():
    """Past the old 1 << 19 cap (N > 51 at K = 5) every forward allocated its buffers afresh."""
    model = EnsembleImitativeModel(ModelConfig(ensemble_size=5), seed=0).eval()
    ctx = model.encode(torch.zeros(1, 4, 64, 64), torch.zeros(1, 3))
    y = _plans(200)
    gru_kernel._WORKSPACES.clear()
    with torch.no_grad():
        model.loglik_from_context(ctx, y)
    key = gru_kernel._ws_key(y, 5, 1, 64, False)
    assert gru_kernel._WORKSPACES.get(key), "the N = 200 workspace was not kept"
    ws = gru_kernel._WORKSPACES[key][0]
    with torch.no_grad():
        model.loglik_from_context(ctx, y)
    assert gru_kernel._WORKSPACES[key][0] is ws  # taken and given back, not rebuilt


def test_scoring_planners_run_under_inference_mode(shipped, scenes):
    model = shipped.model
    obs = scenes[3]
    lib = LibraryPlanner()
    for planner in (SampleScorePlanner(seed=4), lib):
        ctx = encode_observation(model, obs, shipped.normaliser)
        planner.reset(4)
        want = planner.plan(model, ctx, obs.goals, "wcm", 0.5)
        with torch.inference_mode():  # the whole decision, encode included
            ctx_i = encode_observation(model, obs, shipped.normaliser)
            planner.reset(4)
            got = planner.plan(model, ctx_i, obs.goals, "wcm", 0.5)
        assert got.chosen == want.chosen
        np.testing.assert_allclose(got.score, want.score, rtol=1e-6, atol=1e-5)
    # a workspace made in inference mode does not leak into an autograd forward (keys differ)
    agent = RIPAgent(shipped, "wcm", "gradient", fast=False, steps=2)
    agent.reset()
    assert math.isfinite(float(agent.plan(obs).score.max()))
