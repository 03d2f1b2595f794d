"""The gradient planner's two loops: compiled with numba (rip_core.plan.fast_numba), and in
torch, with closed-form gradients (rip_core.plan.fast) against the autograd reference
(GradientPlanner(fast=False)); the one choice of the loop; the closed-form gradients
against autograd, inference mode for the scoring planners, and the decoder workspace pool.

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
from rip_core.names import GOAL_LIKELIHOODS, PLANNER_LOOPS
from rip_core.plan import fast
from rip_core.plan.agent import RIPAgent
from rip_core.plan.aggregate import OPERATOR_NAMES, goal_loglik, parse_operator, route_loglik
from rip_core.plan.planners import GradientPlanner, LibraryPlanner, SampleScorePlanner, encode_observation, make_planner, numba_available, numba_target_missing, planner_loop
from rip_core.world.expert import Autopilot

OPERATORS = ["single", "single(3)", "bcm", "ma", "wcm", "cvar(0.4)", "mean_var(1.0)"]

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def shipped():
    return load_model()


@pytest.fixture(scope="module")
def recorded(shipped):
    """Six decisions of an autopilot episode on Town (seed 90011, not a training seed),
    recorded with the lane corridor of each decision (the route lanes' centre line, read
    from the road network at the decision's pose)."""
    ep = Episode("Town-v0", Autopilot(), seed=90011, config=EpisodeConfig(record_observations=True))
    ep.reset()
    helper = RIPAgent(shipped, "wcm")
    helper.reset(ep.world)
    out = []
    while len(out) < 30 and not ep.done:
        if ep.step_index % ep.every == 0:
            obs = ep.world.observe() if ep.step_index else ep.observation
            corr = helper.corridor(obs)
            assert corr is not None
            out.append((obs, corr))
        ep.step()
    assert len(out) == 30
    return out[2::5]


@pytest.fixture(scope="module")
def scenes(recorded):
    return [obs for obs, _ in recorded]


#: the loops checked against autograd; the numba loop where numba imports (else its
#: own tests below are skipped, saying so)
BACKENDS = (("numba",) if numba_available() else ()) + ("torch",)
#: the loop the product plans with here: numba where it imports and the CPU has AVX2 and FMA
DEFAULT_BACKEND = "numba" if numba_available() and not numba_target_missing() else "torch"
needs_numba = pytest.mark.skipif(not numba_available(), reason="numba is not installed here: the compiled planner loop cannot run")


def _plan_all(shipped, obs, corridor, operator, **kwargs):
    """-> {"numba": ..., "torch": ..., "autograd": ...} PlannerOutputs of the same decision."""
    model = shipped.model
    outs = {}
    for fast_path in BACKENDS + ("autograd",):
        p = make_planner("gradient", fast=fast_path, **kwargs)
        p.reset(7)
        ctx = encode_observation(model, obs, shipped.normaliser)
        outs[fast_path] = p.plan(model, ctx, obs.goals, operator, 0.5, corridor=corridor)
    return outs


def _assert_same_choice(a, b):
    """The decision two loops made: the same plan, with the same score.

    Only the chosen plan is compared after the full optimisation. Adam divides each step
    by the gradient's running RMS, so a restart that is not chosen, passing near a
    stationary point or a kink of the goal term, turns a rounding-level difference in its
    gradient (another BLAS, fma or not, our exp/tanh, another SIMD width) into a whole
    step: where such a restart ends depends on the CPU's floating-point path (one
    points-goal restart 5.4 cm apart on one CPU, 2.7 cm on another) and is no property of
    the planner. The chosen plan is the best restart after the full optimisation; it is
    compared at the scale that makes it the same plan for the car, not at rounding level:
    where the chosen restart is still moving by a whole Adam step (lr = 0.3 m) at the last
    step, rounding is amplified on it as on any other restart. Measured on the recorded
    scenes: the chosen plans agree to 1e-5-2.5e-4 m with the previous ensemble and to at
    most 1.8e-3 m (scores 7e-3 of 12.7 nats) with the shipped one, whose scene 4 restart
    jumps 0.25 m at step 12; the torch loop to 1.2e-6 m there. A loop bug moves plans by
    decimetres: the bound is 1 cm, far below a raster cell (1 m) and the Adam step, and the
    rounding-level checks are the first step of every restart and the gradients at fixed
    plans (below), which are as tight as before.
    """
    assert np.abs(a.candidates[a.chosen] - b.candidates[b.chosen]).max() <= 1e-2  # metres
    ref = float(b.score[b.chosen])
    assert abs(float(a.score[a.chosen]) - ref) <= 2e-3 + 1e-3 * abs(ref)  # nats
    # the index too, unless two restarts found the same plan (checked above)
    assert a.chosen == b.chosen or np.abs(a.candidates[a.chosen] - a.candidates[b.chosen]).max() <= 1e-2


def _assert_every_restart_agrees(a, b):
    """Every restart after the first Adam step, before rounding can be amplified: the
    loops start from the same samples (the sampler's stream, to 1e-4 m) and take the same
    first step (Adam's first step is lr * g / |g| per coordinate), so every restart of
    every loop agrees with the reference to 1e-4 m (measured: at most 2.5e-5 m)."""
    assert a.candidates.shape == b.candidates.shape
    np.testing.assert_allclose(a.candidates, b.candidates, rtol=0, atol=1e-4)
    np.testing.assert_allclose(a.loglik, b.loglik, rtol=1e-5, atol=1e-2)
    np.testing.assert_allclose(a.score, b.score, rtol=1e-5, atol=1e-2)


@pytest.mark.parametrize("operator", OPERATORS)
def test_fast_loops_and_autograd_choose_the_same_plans(shipped, recorded, operator):
    """The lane goal on the decision's corridor (the fast path's hardest goal term) for
    every operator, each fast loop against the autograd reference: the same decision
    after the full optimisation, and every restart after the first step."""
    for obs, corridor in recorded:
        outs = _plan_all(shipped, obs, corridor, operator, goal="lane")
        first = _plan_all(shipped, obs, corridor, operator, goal="lane", steps=1)
        b = outs["autograd"]
        assert b.info["loop"] == "autograd"
        for backend in BACKENDS:
            a = outs[backend]
            assert a.info["loop"] == backend
            _assert_same_choice(a, b)
            np.testing.assert_allclose(a.loglik[:, a.chosen], b.loglik[:, b.chosen], rtol=1e-3, atol=2e-3)  # each member of the chosen plan, as its score
            _assert_every_restart_agrees(first[backend], first["autograd"])


def test_other_goal_terms_and_settings_match_too(shipped, recorded):
    for kwargs in ({"goal": "route"}, {"goal": "points"}, {"steps": 30}, {"num_restarts": 3, "goal_weight": 0.5}, {"half_width": 0.5, "reach": 0}, {"num_restarts": 40}, {"num_restarts": 23}):
        for obs, corridor in recorded[:2]:
            outs = _plan_all(shipped, obs, corridor, "wcm", **kwargs)
            first = _plan_all(shipped, obs, corridor, "wcm", **{**kwargs, "steps": 1})
            for backend in BACKENDS:
                _assert_same_choice(outs[backend], outs["autograd"])
                _assert_every_restart_agrees(first[backend], first["autograd"])


def test_the_product_plans_on_the_fast_path_unless_told_not_to(monkeypatch):
    from rip_core.agents import AgentSpec, build_agent

    default = DEFAULT_BACKEND
    agent, _ = build_agent(AgentSpec("rip-wcm", seed=0))  # what rip drive, the runner and the dashboard build
    assert agent.planner.name == "gradient" and agent.planner.loop == default
    agent, _ = build_agent(AgentSpec("rip-wcm", seed=0, planner_kwargs={"fast": False}))
    assert agent.planner.loop == "autograd"
    agent, _ = build_agent(AgentSpec("rip-wcm", seed=0, planner_kwargs={"fast": "torch"}))
    assert agent.planner.loop == "torch"
    monkeypatch.setenv("RIP_FAST_PLANNER", "autograd")
    assert make_planner("gradient").loop == "autograd" and make_planner("hybrid").loop == "autograd"
    assert make_planner("gradient", fast=True).loop == default  # an argument wins over the environment
    assert make_planner("gradient", fast="Torch").loop == "torch"
    monkeypatch.setenv("RIP_FAST_PLANNER", "torch")
    assert make_planner("gradient").loop == "torch" and make_planner("hybrid").loop == "torch"
    # the loops are named in one place; anything else is refused, saying which exist
    assert PLANNER_LOOPS == ("numba", "torch", "autograd")
    for bad in ("fastest", "numpy", "1"):
        monkeypatch.setenv("RIP_FAST_PLANNER", bad)
        with pytest.raises(ValueError, match=f"RIP_FAST_PLANNER={bad}: the gradient planner's loops are numba, torch, autograd"):
            make_planner("gradient")
    with pytest.raises(ValueError, match="fast='jax'"):
        planner_loop("jax")


def test_fast_path_is_the_default_and_falls_back_where_it_cannot_run(shipped, scenes):
    obs = scenes[0]
    model = shipped.model
    ctx = encode_observation(model, obs, shipped.normaliser)
    p = make_planner("gradient")
    assert p.loop == DEFAULT_BACKEND
    out = p.plan(model, ctx, obs.goals, "wcm", 0.5)
    assert out.info["loop"] == DEFAULT_BACKEND
    ref = make_planner("gradient", fast=False).plan(model, ctx, obs.goals, "wcm", 0.5)
    assert ref.info["loop"] == "autograd"
    # MC dropout has no fused ensemble decoder: the reference loop runs it, and plans
    mc = DropoutImitativeModel(ModelConfig(dropout=0.1, mc_samples=3), seed=0).eval()
    mctx = encode_observation(mc, obs, None, torch.Generator().manual_seed(0))
    p = make_planner("gradient", steps=2)
    out = p.plan(mc, mctx, obs.goals, "wcm", 0.5)
    assert p.loop_for(mc, mctx) == "autograd" and out.info["loop"] == "autograd" and np.isfinite(out.score).all()


def test_both_loops_have_a_closed_form_for_every_operator_and_goal_term():
    """Nothing falls back silently: the torch loop's goal gradients and the numba loop's
    kernel codes cover every goal likelihood and every operator there is."""
    assert set(fast.GOAL_GRADIENTS) == set(GOAL_LIKELIHOODS)
    if numba_available():
        from rip_core.plan import fast_numba

        assert set(fast_numba.GOAL_CODES) == set(GOAL_LIKELIHOODS) and set(fast_numba.OPERATOR_CODES) == set(OPERATOR_NAMES)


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


@pytest.mark.parametrize("reach, half_width", [(16.0, 1.0), (0.0, 0.5), (3.0, 0.0)])
def test_lane_goal_value_and_gradient_equal_autograd(recorded, reach, half_width):
    from rip_core.plan.corridor import lane_loglik

    corridor = recorded[3][1]  # a real decision's centre line
    y = _plans(30, seed=2)
    x = y.clone().requires_grad_(True)
    v_ref = lane_loglik(x, corridor, 0.5, half_width, reach)
    (g_ref,) = torch.autograd.grad(v_ref.sum(), x)
    v, g = fast.lane_value_grad(y, fast._Goal(torch.zeros(1, 2), 0.5, reach, corridor, half_width))
    torch.testing.assert_close(v, v_ref.detach(), rtol=1e-6, atol=1e-4)
    torch.testing.assert_close(g, g_ref, rtol=1e-4, atol=1e-5)
    assert (g_ref != 0).any()  # the plans leave the corridor: the gradient is not trivially 0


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
        dec = model.fused_decoder(ctx, y)
        ll = dec.forward(y.clone())
        g = dec.grad_y(w)
        dec.close()
    assert torch.equal(ll, ll_ref.detach())  # the same kernel
    assert torch.equal(g, g_ref)


# ----------------------------------------------------------------------------- the numba decoder


@needs_numba
def test_numba_decoder_equals_autograd_through_the_model(shipped, scenes):
    """The numba loop's decoder: log q and its plan gradient against autograd through the
    model, at plan counts that exercise the kernel's 5-plan blocks, the single-plan
    remainder and both."""
    from rip_core.plan.fast_numba import NumbaDecoder as Decoder

    model = shipped.model
    ctx = encode_observation(model, scenes[1], shipped.normaliser)
    for n in (9, 1, 60, 13):
        y = _plans(n, seed=n)
        w = torch.randn(model.num_members, n, generator=torch.Generator().manual_seed(n))
        x = y.clone().requires_grad_(True)
        ll_ref = model.loglik_from_context(ctx, x)
        (g_ref,) = torch.autograd.grad((ll_ref * w).sum(), x)
        dec = Decoder(model, ctx, n)
        ll = dec.forward(y.numpy().copy()).copy()
        g = dec.grad_y(w.numpy())
        np.testing.assert_allclose(ll, ll_ref.detach().numpy(), rtol=2e-6, atol=2e-3)
        np.testing.assert_allclose(g, g_ref.numpy(), rtol=1e-4, atol=2e-3)
        assert np.abs(g_ref.numpy()).max() > 10.0  # not a trivially small gradient


@needs_numba
def test_numba_decoder_reads_the_dropout_mask_and_follows_weight_updates():
    """MC-dropout-style head masks (a training-mode ensemble), and weights changed in
    place after the layouts were cached (AdaRIP's fine-tune does that)."""
    from rip_core.plan.fast_numba import NumbaDecoder as Decoder

    model = EnsembleImitativeModel(ModelConfig(ensemble_size=3, dropout=0.3), seed=4).train()
    ctx = model.encode(torch.rand(1, 5, 64, 64), torch.rand(1, 3))
    assert ctx.head_mask is not None
    y = _plans(6, seed=5)
    w = torch.randn(3, 6, generator=torch.Generator().manual_seed(6))
    for round_ in range(2):
        x = y.clone().requires_grad_(True)
        ll_ref = model.loglik_from_context(ctx, x)
        (g_ref,) = torch.autograd.grad((ll_ref * w).sum(), x)
        dec = Decoder(model, ctx, 6)
        np.testing.assert_allclose(dec.forward(y.numpy().copy()), ll_ref.detach().numpy(), rtol=2e-6, atol=2e-3)
        np.testing.assert_allclose(dec.grad_y(w.numpy()), g_ref.numpy(), rtol=1e-4, atol=2e-3)
        with torch.no_grad():  # an optimiser step on the decoder's weights
            for name, p in model.named_parameters():
                if name.startswith(("gru.", "mu_head.", "scale_head.")):
                    p.add_(0.05 * torch.randn(p.shape, generator=torch.Generator().manual_seed(round_)))
        ctx = model.encode(torch.rand(1, 5, 64, 64), torch.rand(1, 3))


def _tied_loglik_and_autograd(op):
    """A [5, 12] log q with ties (plan 3: two members share the minimum; plan 7: two share
    the maximum) and the autograd gradient of the operator's sum over plans."""
    g = torch.Generator().manual_seed(1)
    ll = torch.randn(5, 12, generator=g) * 10
    ll[1, 3] = ll[4, 3] = ll[:, 3].min() - 1.0
    ll[0, 7] = ll[2, 7] = ll[:, 7].max() + 1.0
    x = ll.clone().requires_grad_(True)
    (want,) = torch.autograd.grad(op(x).sum(), x)
    return ll, want


# ----------------------------------------------------------------------------- kernel details


def test_workspace_is_reused_at_200_restarts():
    """A planner's largest problems (N = 200 restarts at K = 5) fit the pool's caps: the
    workspace is taken and given back, not allocated afresh on every forward."""
    model = EnsembleImitativeModel(ModelConfig(ensemble_size=5), seed=0).eval()
    ctx = model.encode(torch.zeros(1, 5, 64, 64), torch.zeros(1, 3))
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


# ----------------------------------------------------------------------------- the numba loop's parts


@needs_numba
@pytest.mark.parametrize("operator", OPERATORS)
def test_numba_operator_gradients_equal_autograd(operator):
    from rip_core.plan import fast_numba

    op = parse_operator(operator)
    ll, want = _tied_loglik_and_autograd(op)
    value, got = np.empty(12, np.float32), np.empty((5, 12), np.float32)
    fast_numba._operator(fast_numba._operator_args(op, 5), ll.numpy(), value, got)
    # the kernel sums in float64: against the float64 value (mean_var's float32 one
    # cancels to ~3e-5 relative here)
    np.testing.assert_allclose(value, op(ll.double()).numpy(), rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(got, want.numpy(), rtol=1e-5, atol=1e-6)
    if op.name == "wcm":
        assert got[1, 3] == got[4, 3] == 0.5


def _numba_goal(kind, y, goals, eps, reach, corridor=None, half_width=None):
    from rip_core.plan import fast_numba

    N, T, _ = y.shape
    goal = fast_numba._goal_constants(kind, np.asarray(goals, np.float32), eps, reach, corridor, half_width, T)
    gv, gg = np.zeros(N), np.zeros((N, T, 2))
    fast_numba._goal(goal, y.numpy().copy(), np.empty(goal.LA.shape[1], np.float32), gv, gg)
    return gv, gg


@needs_numba
@pytest.mark.parametrize("kind, reach", [("route", 8.0), ("route", None), ("points", None)])
def test_numba_route_and_points_goal_gradients_equal_autograd(kind, reach):
    y = _plans()
    goals = torch.tensor([[6.0, 0.5], [12.0, 2.0], [18.0, 6.0]])
    x = y.clone().requires_grad_(True)
    v_ref = route_loglik(x, goals, 0.7, reach) if kind == "route" else goal_loglik(x, goals, 0.7)
    (g_ref,) = torch.autograd.grad(v_ref.sum(), x)
    v, g = _numba_goal(kind, y, goals.numpy(), 0.7, reach)
    np.testing.assert_allclose(v, v_ref.detach().numpy(), rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(g, g_ref.numpy(), rtol=1e-4, atol=1e-4)
    assert np.abs(g).max() > 0.1


@needs_numba
@pytest.mark.parametrize("reach, half_width", [(16.0, 1.0), (0.0, 0.5), (3.0, 0.0)])
def test_numba_lane_goal_gradient_equals_autograd(recorded, reach, half_width):
    from rip_core.plan.corridor import lane_loglik

    corridor = recorded[3][1]
    y = _plans(30, seed=2)
    x = y.clone().requires_grad_(True)
    v_ref = lane_loglik(x, corridor, 0.5, half_width, reach)
    (g_ref,) = torch.autograd.grad(v_ref.sum(), x)
    v, g = _numba_goal("lane", y, np.zeros((1, 2)), 0.5, reach, corridor, half_width)
    np.testing.assert_allclose(v, v_ref.detach().numpy(), rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(g, g_ref.numpy(), rtol=1e-4, atol=1e-5)
    assert (g_ref != 0).any()


@needs_numba
def test_numba_adam_is_torch_adam():
    from rip_core.plan import fast_numba

    g = torch.Generator().manual_seed(3)
    p_ref = torch.randn(4, 8, 2, generator=g)
    p = p_ref.numpy().copy()
    m, v = np.zeros_like(p), np.zeros_like(p)
    p_ref.requires_grad_(True)
    opt = torch.optim.Adam([p_ref], lr=0.3)
    for step in range(1, 7):
        ascent = torch.randn(4, 8, 2, generator=g)
        p_ref.grad = -ascent
        opt.step()
        fast_numba._adam(p, ascent.numpy().copy(), m, v, step, 0.3, 0.9, 0.999, 1e-8)
    np.testing.assert_allclose(p, p_ref.detach().numpy(), rtol=1e-6, atol=1e-6)


@needs_numba
def test_on_a_cpu_without_avx2_and_fma_the_default_is_the_torch_loop_with_one_line_saying_so():
    """``NUMBA_CPU_NAME=generic`` (baseline x86-64, numba's own setting) in a fresh process:
    the default and ``fast=True`` take the torch loop and say why once; ``"numba"`` asked
    for by name still runs (emulated, slowly, with the same plans: the suite passes so)."""
    import os
    import subprocess
    import sys

    code = (
        "from rip_core.plan.planners import make_planner, numba_target_missing\n"
        "print(numba_target_missing(), make_planner('gradient').loop, make_planner('gradient', fast=True).loop,"
        " make_planner('hybrid').loop, make_planner('gradient', fast='numba').loop)\n"
    )
    env = {**os.environ, "NUMBA_CPU_NAME": "generic"}
    env.pop("NUMBA_CPU_FEATURES", None)
    env.pop("RIP_FAST_PLANNER", None)
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["['avx2',", "'fma']", "torch", "torch", "torch", "numba"], r.stdout
    lines = [ln for ln in r.stderr.splitlines() if "AVX2/FMA" in ln]
    assert len(lines) == 1 and "torch loop" in lines[0], r.stderr
    env["NUMBA_CPU_NAME"], env["NUMBA_CPU_FEATURES"] = "haswell", "+avx,+avx2,+fma,+sse4.2"
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.split() == ["[]", "numba", "numba", "numba", "numba"], (r.stdout, r.stderr)
    assert "AVX2/FMA" not in r.stderr


def test_numba_is_asked_for_clearly_and_the_default_does_without_it(monkeypatch):
    from rip_core.plan import planners

    monkeypatch.setattr(planners, "_NUMBA", [ImportError("No module named 'numba'")])
    with pytest.raises(ImportError, match="numba"):
        make_planner("gradient", fast="numba")
    monkeypatch.setenv("RIP_FAST_PLANNER", "numba")
    with pytest.raises(ImportError, match="RIP_FAST_PLANNER"):
        make_planner("gradient")
    monkeypatch.delenv("RIP_FAST_PLANNER")
    assert make_planner("gradient").loop == "torch"  # the default without numba
    assert make_planner("gradient", fast=True).loop == "torch"


# ----------------------------------------------------------------------------- the numba sampler, gemm and goal values


@needs_numba
@pytest.mark.parametrize("per", [1, 2, 7])
def test_numba_sampler_draws_the_torch_samplers_plans_from_the_same_stream(shipped, scenes, per):
    """The compiled ancestral sampler (the gradient planner's restarts under numba) gives
    the torch sampler's plans for the same seed, and leaves the generator where torch
    leaves it (the next decision's normals are the same too)."""
    from rip_core.plan import fast_numba

    model = shipped.model
    for obs in scenes[:2]:
        ctx = encode_observation(model, obs, shipped.normaliser)
        g_t, g_n = torch.Generator().manual_seed(11), torch.Generator().manual_seed(11)
        with torch.no_grad():
            want = model.sample_from_context(ctx, per, g_t)
        got = fast_numba.sample_numba(model, ctx, per, g_n)
        assert got.shape == want.shape == (5, 1, per, 8, 2)
        torch.testing.assert_close(got, want, rtol=0, atol=1e-4)  # metres, after 8 steps of float rounding
        assert torch.equal(torch.randn(3, generator=g_t), torch.randn(3, generator=g_n))


@needs_numba
@pytest.mark.parametrize("shape", [(10, 68, 200), (10, 196, 72), (7, 12, 20), (3, 8, 16), (5, 4, 13)])
def test_numba_gemm_register_blocks_equal_a_float64_matmul(shape):
    """``_gemm``: the 5-plan register blocks (16 and 8 columns), the columns past the last
    multiple of 8 and the single-plan tail rows all give bias + A W."""
    from rip_core.plan import fast_numba

    N, C, R = shape
    rng = np.random.default_rng(N * 1000 + C + R)
    A = rng.standard_normal((N, C)).astype(np.float32)
    W = rng.standard_normal((C, R)).astype(np.float32)
    B = rng.standard_normal(R).astype(np.float32)
    O = np.full((N, R), np.nan, np.float32)
    fast_numba._gemm(A, W, B, O, C, R)
    np.testing.assert_allclose(O, A.astype(np.float64) @ W + B, rtol=1e-5, atol=1e-4 * np.sqrt(C))


@needs_numba
def test_numba_logf_is_log_to_float32_precision():
    from numba import njit

    from rip_core.plan import fast_numba

    @njit
    def logs(x, out):
        for i in range(x.shape[0]):
            out[i] = fast_numba._logf(x[i])

    x = np.concatenate([np.geomspace(1e-30, 1e30, 20001), np.linspace(0.5, 2.0, 1001)]).astype(np.float32)
    out = np.empty_like(x)
    logs(x, out)
    np.testing.assert_allclose(out, np.log(x.astype(np.float64)), rtol=2e-7, atol=2e-7)


@needs_numba
@pytest.mark.parametrize("kind", ["route", "lane", "points"])
def test_numba_goal_values_equal_the_torch_goal_term(shipped, recorded, kind):
    """``Planner.goal_values`` under the numba backend (the step record's goal term) is
    the torch goal term of the same plans."""
    p_n = make_planner("gradient", fast="numba", goal=kind)
    p_t = make_planner("gradient", fast="torch", goal=kind)
    for obs, corridor in recorded[:3]:
        y = p_n.plan(shipped.model, obs, ego_norm=shipped.normaliser).candidates
        got = p_n.goal_values(y, obs.goals, 0.5, corridor)
        want = p_t.goal_values(y, obs.goals, 0.5, corridor)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-3)
        assert np.ptp(want) > 0  # the plans differ in their goal term: the check means something


@needs_numba
def test_numba_loop_in_chunks_keeps_every_restart_and_the_trace(shipped, recorded):
    """``_decide`` runs the restarts in chunks of ``CHUNK`` plans (23 = two full chunks and
    a remainder of 3, which takes the gemm's single-plan rows): every restart's best
    iterate and the per-iterate max are those of the torch loop, which plans all N at once."""
    from rip_core.plan import fast_numba

    assert fast_numba.CHUNK == 10
    obs, corridor = recorded[1]
    outs = {}
    for backend in ("numba", "torch"):
        for steps in (1, None):  # every restart after the first step; the decision at the end
            kw = {} if steps is None else {"steps": steps}
            p = make_planner("gradient", fast=backend, num_restarts=23, goal="route", **kw)
            p.reset(3)
            outs[backend, steps] = p.plan(shipped.model, obs, ego_norm=shipped.normaliser, corridor=corridor)
    a, b = outs["numba", 1], outs["torch", 1]
    assert a.candidates.shape == (23, 8, 2)
    _assert_every_restart_agrees(a, b)
    np.testing.assert_allclose(a.info["objective_trace"], b.info["objective_trace"], rtol=1e-5, atol=1e-3)
    _assert_same_choice(outs["numba", None], outs["torch", None])
