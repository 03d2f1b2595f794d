"""Planners and planning agents (rip_core.plan.planners, rip_core.plan.agent)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from rip_core.learn.baselines import CILModel
from rip_core.learn.models import DropoutImitativeModel, EnsembleImitativeModel, ImitativeModel, ModelConfig
from rip_core.loop.types import PlanResult
from rip_core.names import AGENT_NAMES
from rip_core.plan.agent import CILAgent, RIPAgent, make_agent
from rip_core.plan.planners import (
    GradientPlanner,
    HybridPlanner,
    LibraryPlanner,
    SampleScorePlanner,
    arc_library,
    encode_observation,
    kmeans,
    make_planner,
)
from rip_core.world.env import Observation

# A small model on the real observation shape (5 x 64 x 64 raster, T = 8).
SMALL = ModelConfig(hidden=16, feat=16, conv_channels=(8, 8, 8), ego_hidden=8, ensemble_size=3, mc_samples=3, cil_hidden=16)
OPERATORS = ["single", "bcm", "ma", "wcm", "cvar(0.4)", "mean_var(1.0)"]


def make_obs(seed: int = 0, goals=None) -> Observation:
    rng = np.random.default_rng(seed)
    raster = (rng.random((5, 64, 64)) > 0.8).astype(np.float32)
    if goals is None:
        goals = np.array([[8.0 * i, 0.0] for i in range(1, 6)], np.float32)
    return Observation(raster, np.array([6.0, 0.0, 0.0], np.float32), np.asarray(goals, np.float32), 0, 0.0)


pytestmark = pytest.mark.usefixtures("one_thread")  # tiny tensors: intra-op threads only add barrier waits


@pytest.fixture(scope="module")
def ensemble() -> EnsembleImitativeModel:
    return EnsembleImitativeModel(SMALL, seed=0).eval()


# ----------------------------------------------------------------------------- didactic example (Figure 1)

# Figure 1(b): rows are models q_1..q_3, columns plans y^1..y^3 (likelihoods).
FIG1 = np.array([[0.6, 0.1, 0.3], [0.3, 0.4, 0.3], [0.2, 0.2, 0.6]])
FIG1_PLANS = np.stack([np.stack([np.arange(1, 9) * 2.0, np.full(8, lat)], -1) for lat in (-3.0, 0.0, 3.0)]).astype(np.float32)


class TableModel:
    """A stub ensemble of K=3 whose log q_k(y) is Figure 1's table for the 3 fixed plans."""

    num_members = 3

    def __init__(self) -> None:
        self.plans = torch.as_tensor(FIG1_PLANS)
        self.log_table = torch.log(torch.as_tensor(FIG1, dtype=torch.float32))  # [K, 3]
        self.calls = 0

    def encode(self, raster, ego):
        return "ctx"

    def loglik_from_context(self, ctx, y):
        assert ctx == "ctx"
        self.calls += 1
        idx = ((y[:, None] - self.plans[None]) ** 2).sum((-1, -2)).argmin(1)  # which plan
        return self.log_table[:, idx]  # [K, N]

    def sample_from_context(self, ctx, n, generator=None):
        return self.plans[None, None, :n].expand(3, 1, n, 8, 2)


@pytest.mark.parametrize(
    "operator, expected",
    [("wcm", 2), ("ma", 2), ("cvar(0.4)", 2), ("mean_var(1.0)", 2), ("bcm", 0), ("single", 0), ("single(1)", 1), ("single(2)", 2)],
)
def test_figure1_selection_through_library_planner(operator, expected):
    model = TableModel()
    planner = LibraryPlanner(FIG1_PLANS)
    out = planner.plan(model, "ctx", None, operator, 1.0)
    assert out.chosen == expected
    np.testing.assert_allclose(out.loglik, np.log(FIG1), rtol=1e-6)
    assert model.calls == 1  # one batched scoring of all K x N


def test_figure1_wcm_picks_the_third_plan_through_the_agent():
    agent = RIPAgent(TableModel(), operator="wcm", planner=LibraryPlanner(FIG1_PLANS))
    res = agent.plan(make_obs(goals=np.zeros((0, 2))))
    assert res.chosen == 2
    np.testing.assert_array_equal(res.plan, FIG1_PLANS[2])
    # min_k column values 0.2, 0.1, 0.3: y^3 is the max-min
    np.testing.assert_allclose(np.exp(res.score), [0.2, 0.1, 0.3], rtol=1e-5)
    np.testing.assert_allclose(res.u, np.var(np.log([0.3, 0.3, 0.6])), rtol=1e-5)


# ----------------------------------------------------------------------------- gradient planner


@pytest.mark.parametrize("operator", OPERATORS)
def test_gradient_planner_increases_its_objective(ensemble, operator):
    planner = GradientPlanner(num_restarts=6, steps=15, lr=0.2, seed=1)
    out = planner.plan(ensemble, encode_observation(ensemble, make_obs()), make_obs().goals, operator, 2.0)
    init, last = out.info["objective_init"], out.info["objective_last"]
    assert np.mean(last - init) > 0.0  # the final iterates are better than the starts
    assert out.score.max() > init.max()
    assert np.all(out.score >= init - 1e-4)  # best iterate kept per restart
    trace = out.info["objective_trace"]
    assert len(trace) == 16 and trace[-1] > trace[0]


def test_gradient_planner_one_batched_forward_per_scoring(ensemble):
    class Counting:
        def __init__(self, m):
            self.m, self.calls, self.num_members = m, 0, m.num_members

        def encode(self, *a):
            return self.m.encode(*a)

        def loglik_from_context(self, ctx, y):
            self.calls += 1
            return self.m.loglik_from_context(ctx, y)

        def sample_from_context(self, ctx, n, generator=None):
            return self.m.sample_from_context(ctx, n, generator=generator)

    model = Counting(ensemble)
    GradientPlanner(num_restarts=5, steps=7).plan(model, make_obs(), None, "wcm", 1.0)
    assert model.calls == 8  # steps + 1 evaluations, each over all K members and N restarts


def test_plans_reach_toward_a_goal(ensemble):
    goal = np.array([[20.0, 0.0]], np.float32)
    planner = GradientPlanner(num_restarts=6, steps=30, lr=0.5, goal_weight=50.0, seed=0)
    ctx = encode_observation(ensemble, make_obs())
    y0 = planner.initial_plans(ensemble, ctx)
    y, _, _, _ = planner.optimise(ensemble, ctx, y0, goal, planner_op("ma"), 1.0)
    d0 = np.linalg.norm(y0[:, -1].numpy() - goal[0], axis=-1)
    d1 = np.linalg.norm(y[:, -1].numpy() - goal[0], axis=-1)
    assert np.all(d1 < d0 - 3.0)  # every restart's final point moved toward the goal
    # from slow straight plans (final points 4-12 m ahead) the goal 20 m ahead is nearly reached
    y0 = torch.as_tensor(np.stack([np.stack([np.arange(1, 9) * v / 8, np.zeros(8)], -1) for v in (4.0, 8.0, 12.0)]), dtype=torch.float32)
    y, _, _, _ = planner.optimise(ensemble, ctx, y0, goal, planner_op("wcm"), 1.0)
    d0 = np.linalg.norm(y0[:, -1].numpy() - goal[0], axis=-1)
    d1 = np.linalg.norm(y[:, -1].numpy() - goal[0], axis=-1)
    assert np.all(d1 < 0.5 * d0)


def planner_op(spec):
    from rip_core.plan.aggregate import parse_operator

    return parse_operator(spec)


def test_gradient_planner_is_seeded(ensemble):
    a = make_agent("rip-wcm", ensemble, seed=3)
    b = make_agent("rip-wcm", ensemble, seed=3)
    a.reset(), b.reset()
    obs = make_obs()
    np.testing.assert_array_equal(a.plan(obs).plan, b.plan(obs).plan)
    first = a.plan(obs).plan
    a.reset()
    a.plan(obs)
    np.testing.assert_array_equal(a.plan(obs).plan, first)  # reset replays the stream


# ----------------------------------------------------------------------------- PlanResult


@pytest.mark.parametrize("planner", ["gradient", "sample", "library", "hybrid"])
def test_plan_result_shapes_variance_and_timings(ensemble, planner):
    agent = make_agent("rip-wcm", ensemble, planner=planner)
    agent.reset()
    res = agent.plan(make_obs())
    assert isinstance(res, PlanResult)
    N = res.candidates.shape[0]
    K = SMALL.ensemble_size
    assert res.candidates.shape == (N, 8, 2) and res.loglik.shape == (K, N) and res.score.shape == (N,)
    assert 0 <= res.chosen < N and res.chosen == int(np.argmax(res.score))
    np.testing.assert_array_equal(res.plan, res.candidates[res.chosen])
    np.testing.assert_array_equal(res.loglik_chosen, res.loglik[:, res.chosen])
    assert res.u == pytest.approx(float(np.var(res.loglik_chosen.astype(np.float64))), rel=1e-6, abs=1e-9)
    assert res.u > 0.0
    assert {"encode_ms", "plan_ms", "total_ms"} <= set(res.timings)
    assert ("optimise_ms" in res.timings) or ("score_ms" in res.timings)
    assert all(v >= 0 for v in res.timings.values())
    assert res.timings["total_ms"] >= res.timings["plan_ms"]
    assert res.operator == "wcm" and res.planner == planner
    d = json.loads(json.dumps(res.to_dict()))
    assert np.asarray(d["candidates"]).shape == (N, 8, 2) and d["chosen"] == res.chosen


def test_sample_planner_scores_all_members_samples(ensemble):
    out = SampleScorePlanner(samples_per_member=4).plan(ensemble, make_obs(), None, "ma", 1.0)
    assert out.candidates.shape == (12, 8, 2) and out.loglik.shape == (3, 12)


def test_hybrid_refines_library_seeds(ensemble):
    lib = arc_library(4, 4)
    hyb = HybridPlanner(library=lib, samples_per_member=1, refine=3, steps=5)
    ctx = encode_observation(ensemble, make_obs())
    base = LibraryPlanner(lib).plan(ensemble, ctx, make_obs().goals, "wcm", 1.0)
    out = hyb.plan(ensemble, ctx, make_obs().goals, "wcm", 1.0)
    assert out.candidates.shape == (16 + 3, 8, 2)
    assert out.score.max() >= base.score.max() - 1e-4
    assert len(out.info["refined"]) == 3


def test_dropout_and_single_models_plan(ensemble):
    mc = DropoutImitativeModel(ModelConfig(**{**SMALL.__dict__, "dropout": 0.2}), seed=0).eval()
    a = RIPAgent(mc, "wcm", planner="gradient", num_restarts=6, steps=3)
    a.reset()
    r1 = a.plan(make_obs())
    a.reset()
    r2 = a.plan(make_obs())
    assert r1.loglik.shape == (SMALL.mc_samples, 6)
    np.testing.assert_array_equal(r1.plan, r2.plan)  # masks and samples seeded
    single = ImitativeModel(SMALL, seed=0).eval()
    r = make_agent("dim", single, planner="sample", samples_per_member=5).plan(make_obs())
    assert r.loglik.shape == (1, 5) and r.u == 0.0


def test_ego_norm_is_applied(ensemble):
    obs = make_obs()
    mean, std = np.array([5.0, 0.0, 0.0]), np.array([2.0, 1.0, 1.0])
    c1 = encode_observation(ensemble, obs, (mean, std))
    c2 = encode_observation(ensemble, obs, lambda e: (e - mean) / std)
    c0 = encode_observation(ensemble, obs)
    torch.testing.assert_close(c1.feat, c2.feat)
    assert not torch.allclose(c0.feat, c1.feat)


# ----------------------------------------------------------------------------- library


def _blobs(seed=0):
    rng = np.random.default_rng(seed)
    centres = rng.normal(0, 10, size=(4, 8, 2))
    return (centres[:, None] + rng.normal(0, 0.1, size=(4, 50, 8, 2))).reshape(-1, 8, 2), centres


def test_kmeans_library_is_deterministic_and_round_trips(tmp_path):
    plans, centres = _blobs()
    a = LibraryPlanner.fit(plans, k=4, seed=7)
    b = LibraryPlanner.fit(plans, k=4, seed=7)
    np.testing.assert_array_equal(a.library, b.library)
    assert a.library.shape == (4, 8, 2)
    # each true centre is recovered
    d = np.linalg.norm((a.library[:, None] - centres[None]).reshape(4, 4, -1), axis=-1).min(0)
    assert np.all(d < 0.5)
    path = a.save(tmp_path / "lib.npz")
    c = LibraryPlanner.load(path)
    np.testing.assert_array_equal(c.library, a.library)
    assert int(c.meta["k"]) == 4 and int(c.meta["seed"]) == 7
    _, labels, inertia = kmeans(plans.reshape(len(plans), -1), 4, seed=7)
    assert labels.shape == (200,) and inertia >= 0
    with pytest.raises(ValueError):
        kmeans(plans[:3].reshape(3, -1), 4)


def test_library_default_size_is_64(ensemble):
    rng = np.random.default_rng(0)
    plans = np.cumsum(rng.normal([4.0, 0.0], [1.0, 0.3], size=(300, 8, 2)), axis=1)
    lib = LibraryPlanner.fit(plans, seed=0)
    assert lib.library.shape == (64, 8, 2)
    out = lib.plan(ensemble, make_obs(), None, "wcm", 1.0)
    assert out.loglik.shape == (3, 64)


# ----------------------------------------------------------------------------- agents


def test_cil_agent():
    cil = CILModel(SMALL, seed=0).eval()
    agent = make_agent("cil", cil)
    assert isinstance(agent, CILAgent) and agent.kind == "planner"
    res = agent.plan(make_obs())
    assert res.plan.shape == (8, 2) and res.candidates.shape == (1, 8, 2)
    assert res.loglik.shape == (1, 1) and res.u == 0.0 and res.planner == "cil"
    with torch.no_grad():
        ref = cil(torch.as_tensor(make_obs().raster)[None], torch.as_tensor(make_obs().ego)[None], torch.tensor([0]))[0]
    np.testing.assert_allclose(res.plan, ref.numpy(), rtol=1e-6)


def test_make_agent_names(ensemble):
    ops = {"dim": "single", "rip-bcm": "bcm", "rip-ma": "ma", "rip-wcm": "wcm", "rip-cvar": "cvar(0.4)", "rip-mv": "mean_var(1)"}
    for name, op in ops.items():
        a = make_agent(name, ensemble)
        assert a.kind == "planner" and a.name == name and str(a.operator) == op
    ap = make_agent("autopilot")
    assert ap.kind == "direct" and ap.name == "autopilot"
    with pytest.raises(ValueError, match="valid agents: dim, rip-bcm"):
        make_agent("rip-xyz", ensemble)
    with pytest.raises(ValueError, match="needs a model"):
        make_agent("rip-wcm")
    with pytest.raises(ValueError, match="valid planners"):
        make_planner("annealing")
    assert set(AGENT_NAMES) == set(ops) | {"cil", "autopilot"}


def test_rip_agent_drives_an_episode(ensemble):
    from rip_core.loop.episode import Episode
    from rip_core.world.control import Tracker

    agent = make_agent("rip-wcm", ensemble, planner="library")
    ep = Episode("Town-v0", agent, seed=0, tracker=Tracker())
    for _ in range(4):
        rec = ep.step()
    plans = [r.plan for r in ep.records if r.decision]
    assert plans and all(isinstance(p, PlanResult) for p in plans)
    assert rec.driver == "rip-wcm"


def test_a_model_of_another_raster_width_is_refused_in_one_line():
    """A checkpoint trained on 4-channel rasters (before the motion channel) meets the
    world's 5-channel observation: a ValueError that says what to do, not a conv error."""
    old = EnsembleImitativeModel(dataclasses.replace(SMALL, in_channels=4), seed=0).eval()
    with pytest.raises(ValueError, match="4-channel rasters but the observation has 5: .*retrain"):
        encode_observation(old, make_obs())
