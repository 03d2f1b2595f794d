"""Tests for rip_core.plan.aggregate: operators ⊕, u(y), goal likelihood, objective."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rip_core.plan.aggregate import (
    OPERATOR_NAMES,
    Operator,
    aggregate,
    goal_loglik,
    objective,
    parse_operator,
    select,
    variance,
)

RNG = np.random.default_rng(0)


def _straight_plan(end, T=8):
    """[T, 2] straight line from the origin to ``end``."""
    return np.linspace([0.0, 0.0], end, T + 1)[1:]


# ----------------------------------------------------------------------------- didactic example


# Figure 1 (as the brief states it): 3 models x 3 plans, loglik[k, n] = log q_k(y^n).
# Each model's favourite is y^1 or y^2, and each favourite is catastrophic under
# another model; y^3 is good under all but best under none.
DIDACTIC = np.array(
    [
        #  y1     y2     y3
        [-0.5, -40.0, -2.0],  # q1: favours y1; y2 catastrophic
        [-30.0, -0.2, -2.5],  # q2: favours y2; y1 catastrophic
        [-1.0, -35.0, -1.5],  # q3: favours y1; y2 catastrophic
    ]
)
CATASTROPHIC = {0, 1}


def test_didactic_matrix_has_the_stated_structure():
    favourites = DIDACTIC.argmax(axis=1)
    assert set(favourites) <= CATASTROPHIC  # y3 is best under no model
    for k, n in enumerate(favourites):
        others = np.delete(DIDACTIC[:, n], k)
        assert others.min() < -20.0  # catastrophic under another model
    assert np.all(DIDACTIC[:, 2] > -3.0)  # y3 good under all


def test_didactic_wcm_picks_the_safe_plan():
    # Eq. (RIP-WCM): min over models = [-30, -40, -2.5] -> y3
    np.testing.assert_allclose(aggregate(DIDACTIC, "wcm"), [-30.0, -40.0, -2.5])
    assert int(np.argmax(aggregate(DIDACTIC, "wcm"))) == 2


def test_didactic_bcm_picks_a_catastrophic_plan():
    # optimistic max = [-0.5, -0.2, -1.5] -> y2, catastrophic under q1 and q3
    bcm = aggregate(DIDACTIC, "bcm")
    np.testing.assert_allclose(bcm, [-0.5, -0.2, -1.5])
    assert int(np.argmax(bcm)) in CATASTROPHIC
    assert int(np.argmax(bcm)) == 1


def test_didactic_ma_choice():
    # Eq. (RIP-MA): mean = [-31.5/3, -75.2/3, -6/3] = [-10.5, -25.07, -2.0] -> y3
    ma = aggregate(DIDACTIC, "ma")
    np.testing.assert_allclose(ma, [-10.5, -75.2 / 3, -2.0])
    assert int(np.argmax(ma)) == 2


def test_didactic_single_model_dim_is_fooled():
    # DIM with any single member picks that member's favourite, never y3
    for k in range(3):
        assert int(np.argmax(aggregate(DIDACTIC, "single", member=k))) in CATASTROPHIC


def test_ma_and_wcm_can_disagree():
    # a milder catastrophe lets the average be fooled while the minimum is not
    x = np.array([[0.0, -3.0], [-4.0, -3.0], [0.0, -3.0]])
    assert int(np.argmax(aggregate(x, "ma"))) == 0  # mean [-1.33, -3]
    assert int(np.argmax(aggregate(x, "wcm"))) == 1  # min  [-4, -3]


def test_figure1_numbers_from_the_paper():
    # the figure's own table of likelihoods q_k(y^n); min_k row is [0.2, 0.1, 0.3] -> y3
    q = np.array([[0.6, 0.1, 0.3], [0.3, 0.4, 0.3], [0.2, 0.2, 0.6]])
    wcm = aggregate(np.log(q), "wcm")
    np.testing.assert_allclose(np.exp(wcm), [0.2, 0.1, 0.3])
    assert int(np.argmax(wcm)) == 2
    assert int(np.argmax(aggregate(np.log(q), "ma"))) == 2  # geometric means .330, .200, .378
    assert list(np.log(q).argmax(axis=1)) == [0, 1, 2]  # q1 -> y1, q2 -> y2 (the caption)


# ----------------------------------------------------------------------------- operator identities


@pytest.mark.parametrize("K", [1, 3, 5, 8])
def test_operator_identities(K):
    x = RNG.normal(size=(K, 7))
    ma, wcm = aggregate(x, "ma"), aggregate(x, "wcm")
    np.testing.assert_allclose(aggregate(x, "cvar", alpha=1.0), ma)
    np.testing.assert_allclose(aggregate(x, "cvar(1.0)"), ma)
    np.testing.assert_allclose(aggregate(x, "cvar", alpha=1.0 / K), wcm)
    np.testing.assert_allclose(aggregate(x, "cvar", alpha=1e-6), wcm)
    np.testing.assert_allclose(aggregate(x, "mean_var(0)"), ma)
    np.testing.assert_allclose(ma, x.mean(axis=0))
    np.testing.assert_allclose(wcm, x.min(axis=0))
    np.testing.assert_allclose(aggregate(x, "bcm"), x.max(axis=0))
    for k in range(K):
        np.testing.assert_array_equal(aggregate(x, "single", member=k), x[k])
        np.testing.assert_array_equal(aggregate(x, f"single({k})"), x[k])
    np.testing.assert_array_equal(aggregate(x, "dim"), x[0])


def test_cvar_counts_ceil_alpha_k_members():
    x = np.arange(10.0)[:, None] * np.ones((1, 2))  # members 0..9
    np.testing.assert_allclose(aggregate(x, "cvar(0.7)"), [3.0, 3.0])  # mean(0..6), not 0..7
    np.testing.assert_allclose(aggregate(x, "cvar(0.25)"), [1.0, 1.0])  # ceil(2.5)=3: mean(0,1,2)
    np.testing.assert_allclose(aggregate(x, "cvar(0.3)"), [1.0, 1.0])  # 3 members
    # monotone: wcm <= cvar(a) <= cvar(b) <= ma for a < b
    y = RNG.normal(size=(6, 20))
    vals = [aggregate(y, "wcm")] + [aggregate(y, f"cvar({a})") for a in (0.2, 0.5, 0.8)] + [aggregate(y, "ma")]
    for lo, hi in zip(vals, vals[1:]):
        assert np.all(lo <= hi + 1e-12)


def test_mean_var_formula():
    x = RNG.normal(size=(5, 9))
    np.testing.assert_allclose(aggregate(x, "mean_var(0.5)"), x.mean(0) - 0.5 * x.var(0))
    np.testing.assert_allclose(aggregate(x, "mv", lam=2.0), x.mean(0) - 2.0 * x.var(0))


@pytest.mark.parametrize("spec", ["single", "single(2)", "bcm", "ma", "wcm", "cvar(0.4)", "mean_var(0.7)"])
def test_numpy_and_torch_agree(spec):
    x = RNG.normal(size=(2, 3, 4, 6))  # batch [2, 3], K=4, N=6
    ref = aggregate(x, spec)
    got = aggregate(torch.from_numpy(x), spec)
    assert isinstance(got, torch.Tensor) and not isinstance(ref, torch.Tensor)
    assert tuple(got.shape) == ref.shape == (2, 3, 6)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("spec", ["wcm", "ma", "cvar(0.5)", "mean_var(0.3)", "bcm", "single(1)"])
def test_torch_gradients_flow(spec):
    x = torch.randn(4, 5, dtype=torch.float64, requires_grad=True)
    aggregate(x, spec).sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    assert torch.autograd.gradcheck(lambda t: aggregate(t, spec), (x.detach().clone().requires_grad_(),))


def test_wcm_gradient_goes_to_the_worst_member():
    x = torch.tensor([[0.0, 1.0], [-2.0, 3.0], [5.0, -1.0]], requires_grad=True)
    aggregate(x, "wcm").sum().backward()
    np.testing.assert_array_equal(x.grad.numpy(), [[0, 0], [1, 0], [0, 1]])


def test_operator_call_and_shapes_with_batch_dims():
    x = RNG.normal(size=(2, 3, 5, 7))
    op = parse_operator("cvar(0.4)")
    assert op(x).shape == (2, 3, 7)
    np.testing.assert_allclose(op(x)[1, 2], op(x[1, 2]))
    assert variance(x).shape == (2, 3, 7)
    assert aggregate(x.tolist(), "wcm").shape == (2, 3, 7)  # array-likes accepted


def test_bad_inputs():
    with pytest.raises(ValueError):
        aggregate(np.zeros(4), "wcm")  # needs [K, N]
    with pytest.raises(ValueError):
        aggregate(np.zeros((3, 4)), "single", member=3)  # only K=3 members
    with pytest.raises(ValueError):
        Operator("cvar", alpha=0.0)
    with pytest.raises(ValueError):
        Operator("cvar", alpha=1.5)
    with pytest.raises(ValueError):
        Operator("cvar")  # alpha required
    with pytest.raises(ValueError):
        Operator("mean_var", lam=-1.0)
    with pytest.raises(ValueError):
        Operator("wcm", alpha=0.5)
    with pytest.raises(ValueError):
        aggregate(np.zeros((3, 4)), "wcm", beta=1.0)


# ----------------------------------------------------------------------------- variance, Eq. (var)


def test_variance_is_population_variance():
    x = RNG.normal(size=(5, 11))
    np.testing.assert_allclose(variance(x), np.var(x, axis=0))
    np.testing.assert_allclose(variance(torch.from_numpy(x)).numpy(), np.var(x, axis=0), rtol=1e-12)
    np.testing.assert_array_equal(variance(x[:1]), np.zeros(11))  # K=1
    xb = RNG.normal(size=(3, 5, 11))
    np.testing.assert_allclose(variance(xb), np.var(xb, axis=1))
    np.testing.assert_allclose(variance(DIDACTIC), np.var(DIDACTIC, axis=0))
    assert np.argmax(variance(DIDACTIC)) != 2  # the safe plan is the one the models agree on
    t = torch.from_numpy(x).requires_grad_()
    variance(t).sum().backward()
    assert t.grad is not None and torch.isfinite(t.grad).all()


# ----------------------------------------------------------------------------- goal likelihood


def test_plan_ending_at_goal_beats_one_5m_away():
    goal = np.array([[20.0, 0.0]])
    plans = np.stack([_straight_plan([20.0, 0.0]), _straight_plan([20.0, 5.0])])  # [2, T, 2]
    s = goal_loglik(plans, goal, epsilon=2.0)
    assert s.shape == (2,)
    assert s[0] > s[1]
    np.testing.assert_allclose(s[0] - s[1], 25.0 / (2 * 4.0))


def test_mixture_prefers_the_nearer_goal():
    goals = np.array([[20.0, 0.0], [20.0, 10.0]])
    plans = np.stack([_straight_plan([20.0, 1.0]), _straight_plan([20.0, 8.0]), _straight_plan([20.0, 5.0])])
    s = goal_loglik(plans, goals, epsilon=1.0)
    # plan 0 is 1 m from goal 0, plan 1 2 m from goal 1, plan 2 5 m from both
    assert s[0] > s[1] > s[2]
    # the mixture is dominated by the nearer component
    single0 = goal_loglik(plans[:1], goals[:1], epsilon=1.0)[0]
    np.testing.assert_allclose(s[0], single0 + math.log(0.5), atol=1e-10)
    # weights move the mixture: all weight on the far goal makes plan 1 best
    w = goal_loglik(plans, goals, epsilon=1.0, weights=[0.0, 1.0])
    assert int(np.argmax(w)) == 1
    np.testing.assert_allclose(goal_loglik(plans, goals, 1.0, weights=[3.0, 3.0]), s)  # normalised


@pytest.mark.parametrize("eps", [0.5, 1.0, 3.0])
def test_goal_loglik_closed_form_gaussian(eps):
    g = np.array([12.0, -3.0])
    ends = RNG.normal(scale=4.0, size=(6, 2)) + g
    plans = np.stack([_straight_plan(e) for e in ends])
    got = goal_loglik(plans, g[None], epsilon=eps)
    d2 = ((ends - g) ** 2).sum(-1)
    want = -d2 / (2 * eps**2) - math.log(2 * math.pi * eps**2)  # log N(y_T; g, eps^2 I), D=2
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # two-component closed form with weights 0.25 / 0.75
    g2 = np.array([[0.0, 0.0], [10.0, 0.0]])
    dens = sum(
        w * np.exp(-((ends - gi) ** 2).sum(-1) / (2 * eps**2)) / (2 * math.pi * eps**2)
        for w, gi in zip((0.25, 0.75), g2)
    )
    with np.errstate(divide="ignore"):
        ref = np.log(dens)
    mix = goal_loglik(plans, g2, epsilon=eps, weights=[0.25, 0.75])
    finite = np.isfinite(ref)
    np.testing.assert_allclose(mix[finite], ref[finite], rtol=1e-9)
    assert np.all(np.isfinite(mix))  # log-sum-exp stays finite where the density underflows


def test_goal_loglik_only_uses_final_position():
    goal = np.array([[10.0, 0.0]])
    a = _straight_plan([10.0, 0.0])
    b = a.copy()
    b[:-1] += 7.0  # same final point, different path
    np.testing.assert_allclose(goal_loglik(np.stack([a, b]), goal, 1.0)[0], goal_loglik(np.stack([a, b]), goal, 1.0)[1])


def test_goal_loglik_no_goals_and_batch():
    plans = RNG.normal(size=(5, 8, 2))
    np.testing.assert_array_equal(goal_loglik(plans, np.zeros((0, 2)), 1.0), np.zeros(5))
    np.testing.assert_array_equal(goal_loglik(plans, None, 1.0), np.zeros(5))
    z = goal_loglik(torch.from_numpy(plans), torch.zeros(0, 2, dtype=torch.float64), 1.0)
    assert isinstance(z, torch.Tensor) and tuple(z.shape) == (5,) and float(z.abs().sum()) == 0.0
    pb = RNG.normal(size=(3, 5, 8, 2))
    gb = RNG.normal(size=(3, 2, 2))
    out = goal_loglik(pb, gb, 1.5)
    assert out.shape == (3, 5)
    for b in range(3):
        np.testing.assert_allclose(out[b], goal_loglik(pb[b], gb[b], 1.5))
    shared = goal_loglik(pb, gb[0], 1.5)  # [G, 2] goals broadcast over the batch
    np.testing.assert_allclose(shared[2], goal_loglik(pb[2], gb[0], 1.5))
    assert goal_loglik(pb, np.zeros((3, 0, 2)), 1.0).shape == (3, 5)
    with pytest.raises(ValueError):
        goal_loglik(plans, gb[0], 0.0)
    with pytest.raises(ValueError):
        goal_loglik(plans[..., :1], gb[0], 1.0)


def test_goal_loglik_torch_matches_numpy_and_is_differentiable():
    plans = RNG.normal(size=(4, 6, 2)) * 5
    goals = np.array([[3.0, 1.0], [-2.0, 4.0]])
    ref = goal_loglik(plans, goals, 2.0, weights=[0.3, 0.7])
    pt = torch.from_numpy(plans).requires_grad_()
    got = goal_loglik(pt, goals, 2.0, weights=[0.3, 0.7])  # numpy goals promoted to torch
    np.testing.assert_allclose(got.detach().numpy(), ref, rtol=1e-12)
    got.sum().backward()
    assert torch.isfinite(pt.grad).all()
    assert pt.grad[:, :-1].abs().sum() == 0 and pt.grad[:, -1].abs().sum() > 0  # final point only
    assert torch.autograd.gradcheck(
        lambda p: goal_loglik(p, torch.from_numpy(goals), 2.0), (pt.detach().clone().requires_grad_(),)
    )


def test_gradient_ascent_on_goal_loglik_reaches_the_goal():
    y = torch.zeros(1, 4, 2, dtype=torch.float64, requires_grad=True)
    goal = torch.tensor([[6.0, -2.0]], dtype=torch.float64)
    opt = torch.optim.SGD([y], lr=0.5)
    for _ in range(50):
        opt.zero_grad()
        (-goal_loglik(y, goal, 1.0)).sum().backward()
        opt.step()
    np.testing.assert_allclose(y[0, -1].detach().numpy(), [6.0, -2.0], atol=1e-6)


# ----------------------------------------------------------------------------- objective and select


def test_objective_is_operator_plus_goal():
    K, N = 4, 6
    ll = RNG.normal(size=(K, N))
    plans = RNG.normal(size=(N, 8, 2)) * 3
    goals = np.array([[5.0, 0.0]])
    s = objective(ll, plans, goals, "cvar(0.5)", 2.0)
    np.testing.assert_allclose(s, aggregate(ll, "cvar(0.5)") + goal_loglik(plans, goals, 2.0))
    idx, score = select(ll, plans, goals, "cvar(0.5)", 2.0)
    assert isinstance(idx, int) and idx == int(np.argmax(s))
    np.testing.assert_allclose(score, s)
    # no goals: the plain operator (the paper's nuScenes setting)
    np.testing.assert_allclose(objective(ll, plans, None, "wcm", 1.0), aggregate(ll, "wcm"))


def test_select_didactic_with_goal_at_every_plan_end():
    # all three plans end equally far from the goal, so the operator decides
    ends = np.array([[20.0, -3.0], [20.0, 3.0], [23.0, 0.0]])
    plans = np.stack([_straight_plan(e) for e in ends])
    goals = np.array([[20.0, 0.0]])
    assert select(DIDACTIC, plans, goals, "wcm", 2.0)[0] == 2
    assert select(DIDACTIC, plans, goals, Operator("bcm"), 2.0)[0] in CATASTROPHIC
    # a tight goal tolerance on a different plan overrides the operator
    plans2 = np.stack([_straight_plan([20.0, 0.0]), _straight_plan([20.0, 9.0]), _straight_plan([20.0, 9.0])])
    assert select(DIDACTIC, plans2, goals, "wcm", 0.5)[0] == 0


def test_select_torch_and_batched():
    ll = torch.randn(2, 3, 5, dtype=torch.float64, requires_grad=True)
    plans = torch.randn(2, 5, 6, 2, dtype=torch.float64, requires_grad=True)
    goals = torch.randn(2, 1, 2, dtype=torch.float64)
    idx, score = select(ll, plans, goals, "ma", 1.0)
    assert tuple(idx.shape) == (2,) and tuple(score.shape) == (2, 5)
    np.testing.assert_array_equal(idx.numpy(), score.detach().argmax(-1).numpy())
    score.sum().backward()  # the whole objective is differentiable
    assert ll.grad is not None and plans.grad is not None
    i0, _ = select(ll[0], plans[0], goals[0], "wcm", 1.0)
    assert isinstance(i0, int)


def test_select_ignores_nan():
    ll = np.array([[np.nan, -1.0, -3.0]])
    plans = np.zeros((3, 4, 2))
    assert select(ll, plans, None, "single", 1.0)[0] == 1


def test_objective_shape_mismatch():
    with pytest.raises(ValueError):
        objective(np.zeros((3, 4)), np.zeros((5, 8, 2)), np.zeros((1, 2)), "wcm", 1.0)


# ----------------------------------------------------------------------------- parsing


@pytest.mark.parametrize(
    "spec, canonical",
    [
        ("single", "single"),
        ("dim", "single"),
        ("DIM", "single"),
        ("single(2)", "single(2)"),
        ("single(member=3)", "single(3)"),
        ("bcm", "bcm"),
        ("ma", "ma"),
        (" wcm ", "wcm"),
        ("cvar(0.4)", "cvar(0.4)"),
        ("cvar( alpha = 0.25 )", "cvar(0.25)"),
        ("CVaR(1)", "cvar(1)"),
        ("mean_var(0.5)", "mean_var(0.5)"),
        ("mv(2)", "mean_var(2)"),
        ("mv(lambda=0.1)", "mean_var(0.1)"),
        ("mean-var(0)", "mean_var(0)"),
    ],
)
def test_parse_str_round_trip(spec, canonical):
    op = parse_operator(spec)
    assert isinstance(op, Operator)
    assert str(op) == canonical
    assert Operator.from_string(str(op)) == op
    assert parse_operator(op) is op


def test_round_trip_awkward_floats():
    for alpha in (1 / 3, 0.1, 1e-3, 0.7):
        op = Operator("cvar", alpha=alpha)
        assert Operator.from_string(str(op)) == op
    assert str(Operator("mean_var", lam=1 / 7)) == f"mean_var({1 / 7!r})"


def test_parse_fields_and_params():
    assert parse_operator("cvar(0.4)") == Operator("cvar", alpha=0.4)
    assert parse_operator("cvar", alpha=0.4) == Operator("cvar", alpha=0.4)
    assert parse_operator("mv(1)") == Operator("mean_var", lam=1.0)
    assert parse_operator("dim") == Operator("single", member=0)
    assert parse_operator("single", member=2).member == 2
    assert Operator("dim").name == "single"
    op = Operator("wcm")
    with pytest.raises(Exception):
        op.name = "bcm"  # frozen
    assert {parse_operator(n if n not in ("cvar", "mean_var") else f"{n}(0.5)").name for n in OPERATOR_NAMES} == set(
        OPERATOR_NAMES
    )


@pytest.mark.parametrize(
    "bad",
    ["", "worst", "wcm(0.5)", "cvar", "cvar()", "cvar(0)", "cvar(1.5)", "cvar(abc)", "cvar(0.1, 0.2)",
     "mean_var", "mv(-1)", "single(1.5)", "single(-1)", "cvar(lam=0.3)", "max", "wcm)", "(wcm)"],
)
def test_bad_names_raise_value_error(bad):
    with pytest.raises(ValueError) as err:
        parse_operator(bad)
    assert "\n" not in str(err.value)


def test_unknown_name_message_lists_valid_names():
    with pytest.raises(ValueError) as err:
        parse_operator("worst_case")
    msg = str(err.value)
    assert "\n" not in msg
    for name in ("single", "dim", "bcm", "ma", "wcm", "cvar", "mean_var", "mv"):
        assert name in msg
    with pytest.raises(ValueError):
        aggregate(np.zeros((2, 2)), "nope")
    with pytest.raises(ValueError):
        parse_operator(3)


# ----------------------------------------------------------------------------- route goal likelihood

from rip_core.plan.aggregate import goal_term, polyline_distance, route_loglik  # noqa: E402


def test_polyline_distance_known_values():
    poly = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, -10.0]])  # straight, then a right turn
    pts = np.array([[5.0, 2.0], [12.0, -5.0], [-3.0, 4.0], [10.0, -10.0]])
    np.testing.assert_allclose(polyline_distance(pts, poly), [2.0, 2.0, 5.0, 0.0], atol=1e-9)
    t = polyline_distance(torch.from_numpy(pts), torch.from_numpy(poly))
    np.testing.assert_allclose(t.numpy(), [2.0, 2.0, 5.0, 0.0], atol=1e-5)


def test_route_likelihood_punishes_cutting_the_corner():
    # the route goes 12 m ahead, then turns right; both plans end on the route at the same point
    goals = np.array([[6.0, 0.0], [12.0, 0.0], [12.0, -6.0], [12.0, -12.0]])
    T = 8
    follow = np.concatenate([np.stack([np.linspace(1.5, 12, 7), np.zeros(7)], 1), [[12.0, -6.0]]])  # along, then down
    cut = np.stack([np.linspace(1.5, 12, T), np.linspace(-0.75, -6.0, T)], 1)  # diagonal across the inside
    plans = np.stack([follow, cut])[None]  # [1, 2, T, 2]
    s = route_loglik(plans, goals[None], epsilon=1.0, reach=None)[0]
    assert s[0] > s[1] + 5.0  # several steps 2-3 m off the route cost the cut plan
    # the end-point (points) likelihood cannot tell them apart
    from rip_core.plan.aggregate import goal_loglik

    p = goal_loglik(plans, goals[None], 1.0)[0]
    assert abs(p[0] - p[1]) < 1e-9


def test_route_reach_rewards_progress_along_the_route():
    goals = np.array([[8.0, 0.0], [16.0, 0.0], [24.0, 0.0], [32.0, 0.0]])
    xs = [np.stack([np.linspace(v / 8, v * 4, 8), np.zeros(8)], 1) for v in (1.0, 4.0, 7.0)]  # 1, 4, 7 m/s
    plans = np.stack(xs)
    no_reach = route_loglik(plans, goals, 1.0, reach=None)
    np.testing.assert_allclose(no_reach, no_reach[0])  # all on the route: no preference
    with_reach = route_loglik(plans, goals, 1.0, reach=8.0)
    assert with_reach[2] > with_reach[1] > with_reach[0]


def test_route_likelihood_torch_matches_numpy_and_has_gradients():
    rng = np.random.default_rng(0)
    plans = rng.normal(size=(3, 5, 8, 2)) * 3
    goals = rng.normal(size=(3, 4, 2)) * 10
    ref = route_loglik(plans, goals, 1.5)
    pt = torch.from_numpy(plans).requires_grad_()
    got = route_loglik(pt, torch.from_numpy(goals), 1.5)
    np.testing.assert_allclose(got.detach().numpy(), ref, rtol=1e-6, atol=1e-6)
    got.sum().backward()
    assert torch.isfinite(pt.grad).all() and pt.grad.abs().sum() > 0
    np.testing.assert_array_equal(route_loglik(plans[0], np.zeros((0, 2)), 1.0), np.zeros(5))
    with pytest.raises(ValueError, match="goal likelihood"):
        goal_term(plans, goals, 1.0, kind="nope")
    with pytest.raises(ValueError, match="epsilon"):
        route_loglik(plans, goals, 0.0)
