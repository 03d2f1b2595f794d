"""Tests for rip_core.learn.models: the imitation prior q(y|x) (Eq. r2p2), the stacked
ensemble, MC dropout, the training helpers (Eq. mle); and rip_core.learn.baselines (CIL)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from rip_core.learn.baselines import CILModel, cil_loss
from rip_core.learn.models import (
    DropoutImitativeModel,
    EnsembleImitativeModel,
    ImitativeModel,
    ModelConfig,
    bootstrap_episode_indices,
    bootstrap_indices,
    member_seed,
    nll_loss,
)

TINY = ModelConfig(
    in_channels=2,
    raster_size=16,
    ego_dim=3,
    horizon=3,
    hidden=16,
    feat=16,
    conv_channels=(4, 8),
    conv_kernels=(3, 3),
    conv_strides=(2, 2),
    ego_hidden=8,
    ensemble_size=3,
    mc_samples=4,
    cil_hidden=16,
)


def tiny(**kw) -> ModelConfig:
    return ModelConfig.from_dict({**TINY.to_dict(), **kw})


def inputs(cfg: ModelConfig, b: int = 2, n: int = 5, seed: int = 0):
    """raster [B,C,H,W], ego [B,E], y [B,N,T,2] (metres, realistic ranges)."""
    g = torch.Generator().manual_seed(seed)
    raster = torch.rand(b, cfg.in_channels, cfg.raster_size, cfg.raster_size, generator=g)
    ego = torch.randn(b, cfg.ego_dim, generator=g)
    t = torch.arange(1, cfg.horizon + 1, dtype=torch.float32)
    fwd = 3.0 * t[None, None, :] + torch.randn(b, n, 1, generator=g)
    lat = 0.5 * torch.randn(b, n, cfg.horizon, generator=g).cumsum(-1)
    return raster, ego, torch.stack([fwd.expand(b, n, cfg.horizon), lat], dim=-1)


# --------------------------------------------------------------------------- config


def test_config_roundtrip_and_head_size():
    cfg = tiny(horizon=7)
    d = cfg.to_dict()
    json.dumps(d)
    assert ModelConfig.from_dict(d) == cfg
    with pytest.raises(TypeError):
        ModelConfig.from_dict({**d, "nope": 1})
    m = ImitativeModel(cfg)
    # output heads sized by pos_dim, not by T (the authors' bug)
    assert m.mu_head.out_features == cfg.pos_dim == m.scale_head.out_features == 2


def test_default_config_shapes():
    cfg = ModelConfig()
    ens = EnsembleImitativeModel(cfg, seed=0).eval()
    raster = torch.rand(cfg.in_channels, cfg.raster_size, cfg.raster_size)
    ego = torch.randn(cfg.ego_dim)
    y = torch.randn(64, cfg.horizon, 2) * 5
    assert ens.loglik(raster, ego, y).shape == (5, 64)
    assert ens.sample(raster[None], ego[None], 3).shape == (5, 1, 3, cfg.horizon, 2)


# --------------------------------------------------------------------------- density


def test_density_integrates_to_one_T1():
    """T = 1: q(y|x) is one 2-D Gaussian in metres; integrate it on a grid."""
    cfg = tiny(horizon=1)
    m = ImitativeModel(cfg, seed=1).eval()
    raster, ego, _ = inputs(cfg, b=1)
    with torch.no_grad():
        ctx = m.encode(raster, ego)
        mu, sigma = m.gaussian_params_from_context(ctx, torch.zeros(1, 1, 1, 2))
        mu, sigma = mu[0, 0, 0], sigma[0, 0, 0]  # [2] metres
        g = 401
        axes = [torch.linspace(mu[d] - 8 * sigma[d], mu[d] + 8 * sigma[d], g) for d in range(2)]
        xx, yy = torch.meshgrid(*axes, indexing="ij")
        grid = torch.stack([xx, yy], -1).reshape(1, g * g, 1, 2)
        dens = m.log_prob_from_context(ctx, grid).exp().reshape(g, g).double()
    mass = torch.trapezoid(torch.trapezoid(dens, axes[1].double(), dim=1), axes[0].double())
    assert abs(mass.item() - 1.0) < 1e-3


@pytest.mark.parametrize("at_floor", [False, True])
def test_ensemble_density_normalises_T2(at_floor):
    """T = 2, every member of the fused ensemble decoder: q(y_1, y_2 | x) (metres) is
    integrated over R^4 on a nested grid (y_1 around each member's first-step mean, y_2
    around its conditional mean given that y_1; +-8 sigma, trapezoid): the mass is 1.
    ``at_floor``: the std heads pushed down to the floor (0.05 m), where the density is
    sharpest; a missing change of units (s -> metres) would give 10^4, not 1."""
    cfg = tiny(horizon=2, hidden=8, ensemble_size=2)
    ens = EnsembleImitativeModel(cfg, seed=11).eval()
    if at_floor:
        with torch.no_grad():
            ens.scale_head.weight.zero_()
            ens.scale_head.bias.fill_(-20.0)  # softplus -> 2e-9: sigma = min_scale
    raster, ego, _ = inputs(cfg, b=1)
    g = 17  # spacing 1 sigma: the trapezoid rule's error on a Gaussian is ~1e-8
    u = torch.linspace(-8.0, 8.0, g, dtype=torch.float64)
    w = torch.full((g,), 16.0 / (g - 1), dtype=torch.float64)
    w[0] = w[-1] = w[0] / 2  # trapezoid weights in standard units
    uu = torch.stack(torch.meshgrid(u, u, indexing="ij"), -1).reshape(-1, 2)  # [g^2, 2]
    ww = (w[:, None] * w[None, :]).reshape(-1)  # [g^2]
    K = cfg.ensemble_size
    with torch.no_grad():
        ctx = ens.encode(raster, ego)
        mu1, s1 = ens.gaussian_params_from_context(ctx, torch.zeros(1, 1, 2, 2))
        mu1, s1 = mu1[:, 0, 0, 0].double(), s1[:, 0, 0, 0].double()  # [K, 2] metres
        if at_floor:
            torch.testing.assert_close(s1, torch.full_like(s1, cfg.min_scale * cfg.plan_scale), rtol=1e-4, atol=0.0)
        y1 = mu1[:, None, :] + s1[:, None, :] * uu[None]  # [K, g^2, 2]
        probe = torch.stack([y1, torch.zeros_like(y1)], dim=2).float()  # [K, g^2, T=2, 2]
        mu2, s2 = ens.gaussian_params_from_context(ctx, probe[:, None])
        mu2, s2 = mu2[:, 0, :, 1].double(), s2[:, 0, :, 1].double()  # [K, g^2, 2]: y_2 | y_1
        y2 = mu2[:, :, None, :] + s2[:, :, None, :] * uu[None, None]  # [K, g^2, g^2, 2]
        plans = torch.stack([y1[:, :, None, :].expand_as(y2), y2], dim=3).reshape(K, -1, 2, 2)
        ll = torch.cat([ens.log_prob_from_context(ctx, c[:, None].float())[:, 0] for c in plans.split(40000, dim=1)], dim=1)
    jac = (s1.prod(-1)[:, None, None] * s2.prod(-1)[:, :, None]).expand(K, g * g, g * g).reshape(K, -1)  # du -> dy
    weight = (ww[:, None] * ww[None, :]).reshape(-1)
    mass = (ll.double().exp() * jac * weight).sum(dim=1)  # [K]
    torch.testing.assert_close(mass, torch.ones(K, dtype=torch.float64), rtol=0.0, atol=2e-3)


def test_log_prob_matches_closed_form_and_is_causal():
    cfg = tiny(horizon=4)
    m = ImitativeModel(cfg, seed=2).eval()
    raster, ego, y = inputs(cfg, b=2, n=6)
    with torch.no_grad():
        ctx = m.encode(raster, ego)
        mu, sigma = m.gaussian_params_from_context(ctx, y)  # metres
        expected = torch.distributions.Normal(mu, sigma).log_prob(y).sum((-2, -1))  # Eq. r2p2
        torch.testing.assert_close(m.log_prob_from_context(ctx, y), expected, rtol=1e-5, atol=1e-4)
        torch.testing.assert_close(m.log_prob(raster, ego, y), expected, rtol=1e-5, atol=1e-4)
        # autoregressive: p(s_t | s_<t, x) does not depend on s_>=t
        y2 = y.clone()
        y2[..., 2:, :] += 3.0
        mu2, sigma2 = m.gaussian_params_from_context(ctx, y2)
        torch.testing.assert_close(mu2[..., :3, :], mu[..., :3, :])
        torch.testing.assert_close(sigma2[..., :3, :], sigma[..., :3, :])
        # mu_1 is the same for every candidate of a context (s_0 = 0)
        assert torch.allclose(mu[:, :, 0], mu[:, :1, 0].expand_as(mu[:, :, 0]))


def test_sample_mean_matches_predicted_mean_T1():
    cfg = tiny(horizon=1)
    m = ImitativeModel(cfg, seed=3).eval()
    raster, ego, _ = inputs(cfg, b=1)
    n = 20000
    with torch.no_grad():
        ctx = m.encode(raster, ego)
        s = m.sample_from_context(ctx, n, generator=torch.Generator().manual_seed(0))
        mu, sigma = m.gaussian_params_from_context(ctx, torch.zeros(1, 1, 1, 2))
    assert s.shape == (1, n, 1, 2)
    mean, std = s[0, :, 0].mean(0), s[0, :, 0].std(0)
    assert torch.all((mean - mu[0, 0, 0]).abs() < 5 * sigma[0, 0, 0] / math.sqrt(n))
    torch.testing.assert_close(std, sigma[0, 0, 0], rtol=0.03, atol=0.0)


@pytest.mark.parametrize("which", ["single", "ensemble"])
def test_samples_are_consistent_with_log_prob(which):
    """Ancestral samples standardised by the teacher-forced heads are N(0, 1)."""
    cfg = tiny(horizon=4)
    raster, ego, _ = inputs(cfg, b=2)
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        if which == "single":
            m = ImitativeModel(cfg, seed=4).eval()
            ctx = m.encode(raster, ego)
            s = m.sample_from_context(ctx, 4000, gen)  # [B, n, T, 2]
        else:
            m = EnsembleImitativeModel(cfg, seed=4).eval()
            ctx = m.encode(raster, ego)
            s = m.sample_from_context(ctx, 4000, gen)  # [K, B, n, T, 2]
            assert s.shape == (3, 2, 4000, 4, 2)
        mu, sigma = m.gaussian_params_from_context(ctx, s)
    z = ((s - mu) / sigma).reshape(-1, 2)
    assert z.mean(0).abs().max() < 0.03
    assert (z.std(0) - 1).abs().max() < 0.03


# --------------------------------------------------------------------------- ensemble


def test_stacked_ensemble_equals_members_one_by_one():
    cfg = tiny()
    members = [ImitativeModel(cfg, seed=10 + k).eval() for k in range(3)]
    ens = EnsembleImitativeModel.from_members(members).eval()
    assert ens.num_members == 3
    raster, ego, y = inputs(cfg, b=2, n=7)
    with torch.no_grad():
        stacked = ens.log_prob(raster, ego, y)  # [K, B, N]
        assert stacked.shape == (3, 2, 7)
        one_by_one = torch.stack([m.log_prob(raster, ego, y) for m in members])
        torch.testing.assert_close(stacked, one_by_one, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(stacked, ens.log_prob_reference(raster, ego, y), rtol=1e-5, atol=1e-5)
        # member(k) round trip: identical outputs to the originals
        for k, m in enumerate(members):
            torch.testing.assert_close(ens.member(k).log_prob(raster, ego, y), m.log_prob(raster, ego, y))
        ens2 = EnsembleImitativeModel.from_members([ens.member(k) for k in range(3)])
        torch.testing.assert_close(ens2.log_prob(raster, ego, y), stacked)
        # single-context planning interface [K, N]; unbatched raster/ego accepted
        ll = ens.loglik(raster[0], ego[0], y[0])
        assert ll.shape == (3, 7)
        torch.testing.assert_close(ll, stacked[:, 0], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(ens.loglik(raster[:1], ego[:1], y[0]), ll)
        # encode once, score many times
        ctx = ens.encode(raster, ego)
        torch.testing.assert_close(ens.log_prob_from_context(ctx, y), stacked)
        torch.testing.assert_close(ens.log_prob_from_context(ctx, y + 1.0), ens.log_prob(raster, ego, y + 1.0))
        # per-member inputs [K, B, ...]
        rk, ek, yk = inputs(cfg, b=6, n=4, seed=5)
        rk, ek, yk = rk.reshape(3, 2, *rk.shape[1:]), ek.reshape(3, 2, -1), yk.reshape(3, 2, 4, 3, 2)
        per_member = ens.log_prob(rk, ek, yk)
        expected = torch.stack([members[k].log_prob(rk[k], ek[k], yk[k]) for k in range(3)])
        torch.testing.assert_close(per_member, expected, rtol=1e-5, atol=1e-5)


def test_nll_loss_per_member_batches():
    cfg = tiny()
    members = [ImitativeModel(cfg, seed=20 + k).eval() for k in range(3)]
    ens = EnsembleImitativeModel.from_members(members).eval()
    raster, ego, y = inputs(cfg, b=12, n=1, seed=7)
    rk, ek, yk = raster.reshape(3, 4, *raster.shape[1:]), ego.reshape(3, 4, -1), y[:, 0].reshape(3, 4, 3, 2)
    loss = nll_loss(ens, rk, ek, yk)
    assert loss.shape == (3,)
    expected = torch.stack([nll_loss(members[k], rk[k], ek[k], yk[k]) for k in range(3)])
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-5)
    sub = nll_loss(ens, rk[[2, 0]], ek[[2, 0]], yk[[2, 0]], member_idx=[2, 0])
    torch.testing.assert_close(sub, expected[[2, 0]], rtol=1e-5, atol=1e-5)
    # a shared batch gives every member the same data
    shared = nll_loss(ens, rk[0], ek[0], yk[0])
    torch.testing.assert_close(shared[0], expected[0], rtol=1e-5, atol=1e-5)


def test_seeded_init_is_deterministic_and_members_differ():
    a = EnsembleImitativeModel(TINY, seed=0)
    b = EnsembleImitativeModel(TINY, seed=0)
    for (n, p), (_, q) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(p, q), n
    w = a.state_dict()["encoder.convs.0.weight"]
    assert not torch.equal(w[0], w[1])


# --------------------------------------------------------------------------- bootstrap


def test_bootstrap_indices():
    idx = bootstrap_indices(100, 5, seed=3)
    assert idx.shape == (5, 100) and idx.dtype == np.int64
    assert idx.min() >= 0 and idx.max() < 100
    np.testing.assert_array_equal(idx, bootstrap_indices(100, 5, seed=3))
    assert not np.array_equal(idx, bootstrap_indices(100, 5, seed=4))
    for i in range(5):
        for j in range(i + 1, 5):
            assert not np.array_equal(idx[i], idx[j])
    # with replacement: some samples repeated (P(no repeat) is astronomically small)
    assert all(len(np.unique(row)) < 100 for row in idx)


def test_episode_bootstrap_resamples_whole_episodes():
    rng = np.random.default_rng(0)
    lengths = rng.integers(20, 60, size=30)
    episode = np.repeat(np.arange(30) * 7 + 100, lengths)  # ids need not be 0..E-1
    n = len(episode)
    idx = bootstrap_episode_indices(episode, 5, seed=2)
    assert idx.shape == (5, n) and idx.dtype == np.int64 and idx.min() >= 0 and idx.max() < n
    np.testing.assert_array_equal(idx, bootstrap_episode_indices(episode, 5, seed=2))
    assert not np.array_equal(idx, bootstrap_episode_indices(episode, 5, seed=3))
    for row in idx:
        eps, counts = np.unique(episode[row], return_counts=True)
        full = counts % lengths[(eps - 100) // 7] == 0
        assert (~full).sum() <= 1  # every episode whole (repeated whole), the last one cut
        assert len(eps) < 30  # with replacement: some episodes left out
    # members differ in WHICH episodes they hold, not only in frame multiplicities
    sets = [frozenset(np.unique(episode[row])) for row in idx]
    assert len(set(sets)) == 5
    with pytest.raises(ValueError):
        bootstrap_episode_indices(np.array([], dtype=np.int64), 2, 0)


def test_members_start_from_independent_seeds():
    """Member k's initial weights come from its own seed, whatever K is."""
    a = EnsembleImitativeModel(tiny(ensemble_size=2), seed=5)
    b = EnsembleImitativeModel(tiny(ensemble_size=4), seed=5)
    for name, p in a.state_dict().items():
        torch.testing.assert_close(p, b.state_dict()[name][:2])
    one = ImitativeModel(tiny(), seed=member_seed(5, 1))
    torch.testing.assert_close(a.member(1).state_dict()["gru.weight_hh_l0"], one.state_dict()["gru.weight_hh_l0"])
    assert len({member_seed(5, k) for k in range(5)} | {member_seed(6, k) for k in range(5)}) == 10


# --------------------------------------------------------------------------- gradients


def test_gradient_wrt_plans_and_ascent():
    cfg = tiny()
    ens = EnsembleImitativeModel(cfg, seed=5).eval()
    for p in ens.parameters():
        p.requires_grad_(False)
    raster, ego, y0 = inputs(cfg, b=1, n=8)
    ctx = ens.encode(raster, ego)
    y = y0[0].clone().requires_grad_(True)  # [N, T, 2]
    ll = ens.loglik_from_context(ctx, y)  # [K, N]
    (g,) = torch.autograd.grad(ll.sum(), y)
    assert torch.isfinite(g).all() and g.abs().sum() > 0
    start = ens.loglik_from_context(ctx, y).mean(0).detach()
    opt = torch.optim.Adam([y], lr=0.2)
    for _ in range(15):
        opt.zero_grad()
        (-ens.loglik_from_context(ctx, y).mean(0).sum()).backward()
        opt.step()
    end = ens.loglik_from_context(ctx, y).mean(0).detach()
    assert torch.all(end > start)


# --------------------------------------------------------------------------- training


def synthetic(cfg: ModelConfig, n: int, seed: int):
    """A bright blob on the left or right half of channel 0 says which way the expert
    turns; ego[0] sets the forward speed. Returns raster, ego, y [n,T,2], command [n]."""
    g = torch.Generator().manual_seed(seed)
    S = cfg.raster_size
    side = torch.randint(0, 2, (n,), generator=g) * 2 - 1  # -1 left, +1 right
    raster = 0.05 * torch.rand(n, cfg.in_channels, S, S, generator=g)
    rows = torch.randint(2, S - 4, (n,), generator=g)
    for i in range(n):  # data construction only
        c0 = 2 if side[i] < 0 else S - 6
        raster[i, 0, rows[i] : rows[i] + 3, c0 : c0 + 3] = 1.0
    ego = torch.randn(n, cfg.ego_dim, generator=g)
    t = torch.arange(1, cfg.horizon + 1, dtype=torch.float32)
    speed = 8.0 + 3.0 * ego[:, :1]  # m/s
    fwd = speed * 0.5 * t
    lat = side[:, None].float() * 1.5 * t
    y = torch.stack([fwd, lat], -1) + 0.3 * torch.randn(n, cfg.horizon, 2, generator=g)
    command = torch.where(side < 0, 1, 2)
    return raster, ego, y, command


def test_ensemble_training_lowers_validation_nll():
    torch.manual_seed(0)
    cfg = tiny()
    K = cfg.ensemble_size
    r, e, y, _ = synthetic(cfg, 256, seed=0)
    rv, ev, yv, _ = synthetic(cfg, 128, seed=1)
    ens = EnsembleImitativeModel(cfg, seed=0)
    opt = torch.optim.Adam(ens.parameters(), lr=3e-3)

    def val() -> torch.Tensor:
        ens.eval()
        with torch.no_grad():
            return nll_loss(ens, rv, ev, yv)  # shared validation set, [K]

    before = val()
    boot = bootstrap_indices(256, K, seed=0)  # [K, n]
    rng = np.random.default_rng(0)
    for _epoch in range(6):
        ens.train()
        order = rng.permuted(boot, axis=1)  # each member shuffles its own resample
        for i in range(0, 256, 32):
            idx = torch.from_numpy(order[:, i : i + 32])  # [K, B]
            loss = nll_loss(ens, r[idx], e[idx], y[idx])  # all members, one batched pass
            opt.zero_grad()
            loss.sum().backward()
            opt.step()
    after = val()
    assert after.shape == (K,)
    assert torch.all(after < before - 3.0), (before, after)


def test_cil_training_lowers_validation_loss():
    torch.manual_seed(0)
    cfg = tiny()
    r, e, y, cmd = synthetic(cfg, 256, seed=0)
    rv, ev, yv, cv = synthetic(cfg, 128, seed=1)
    model = CILModel(cfg, seed=0)
    assert model(rv, ev, cv).shape == (128, cfg.horizon, 2)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)

    def val() -> float:
        model.eval()
        with torch.no_grad():
            return cil_loss(model, rv, ev, cv, yv).item()

    before = val()
    for _epoch in range(8):
        model.train()
        perm = torch.randperm(256)
        for i in range(0, 256, 32):
            b = perm[i : i + 32]
            loss = cil_loss(model, r[b], e[b], cmd[b], y[b], kind="mse")
            opt.zero_grad()
            loss.backward()
            opt.step()
    after = val()
    assert after < 0.5 * before, (before, after)
    # the command picks the branch
    with torch.no_grad():
        assert not torch.allclose(model(rv[:4], ev[:4], torch.zeros(4, dtype=torch.long)), model(rv[:4], ev[:4], torch.full((4,), 3)))


# --------------------------------------------------------------------------- MC dropout


def test_mc_dropout_passes():
    cfg = tiny(dropout=0.2)
    m = DropoutImitativeModel(cfg, seed=0).eval()
    raster, ego, y = inputs(cfg, b=2, n=5)
    with torch.no_grad():
        lp = m.log_prob_mc(raster, ego, y, m=6, generator=torch.Generator().manual_seed(1))
        assert lp.shape == (6, 2, 5)
        for i in range(6):
            for j in range(i + 1, 6):
                assert not torch.allclose(lp[i], lp[j])
        again = m.log_prob_mc(raster, ego, y, m=6, generator=torch.Generator().manual_seed(1))
        assert torch.equal(lp, again)
        torch.manual_seed(3)
        a = m.loglik(raster[0], ego[0], y[0])
        torch.manual_seed(3)
        b = m.loglik(raster[0], ego[0], y[0])
        assert a.shape == (cfg.mc_samples, 5) and torch.equal(a, b)
        # an encoded MC context keeps its masks: re-scoring uses the same M theta-samples
        ctx = m.encode(raster, ego, m=3, generator=torch.Generator().manual_seed(2))
        assert torch.equal(m.log_prob_from_context(ctx, y), m.log_prob_from_context(ctx, y))
        assert m.sample_from_context(ctx, 7).shape == (3, 2, 7, cfg.horizon, 2)
        # the eval-mode single-model path has no dropout
        assert torch.equal(m.model.log_prob(raster, ego, y), m.model.log_prob(raster, ego, y))
    # without dropout all passes coincide
    m0 = DropoutImitativeModel(tiny(dropout=0.0), seed=0).eval()
    with torch.no_grad():
        lp0 = m0.log_prob_mc(raster, ego, y, m=3)
    torch.testing.assert_close(lp0[0], lp0[2])
    torch.testing.assert_close(lp0[0], m0.model.log_prob(raster, ego, y))


# --------------------------------------------------------------------------- state dict


@pytest.mark.parametrize("cls", [ImitativeModel, EnsembleImitativeModel, DropoutImitativeModel, CILModel])
def test_state_dict_roundtrip(cls):
    cfg = tiny(dropout=0.1)
    a = cls(cfg, seed=0).eval()
    b = cls(ModelConfig.from_dict(json.loads(json.dumps(a.config.to_dict()))), seed=123).eval()
    b.load_state_dict(a.state_dict())
    raster, ego, y = inputs(cfg, b=2, n=4)
    with torch.no_grad():
        if cls is CILModel:
            cmd = torch.tensor([0, 3])
            assert torch.equal(a(raster, ego, cmd), b(raster, ego, cmd))
        elif cls is DropoutImitativeModel:
            out_a = a.log_prob_mc(raster, ego, y, generator=torch.Generator().manual_seed(0))
            out_b = b.log_prob_mc(raster, ego, y, generator=torch.Generator().manual_seed(0))
            assert torch.equal(out_a, out_b)
        else:
            assert torch.equal(a.log_prob(raster, ego, y), b.log_prob(raster, ego, y))
