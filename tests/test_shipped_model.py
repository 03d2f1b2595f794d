"""The shipped models: they load and are what their metadata says (the ensemble K = 5
full-data members, each a DIM of its own seed; DIM one model, its member 0; CIL; all three on
the same episodes, 20 MB at most in all); the per-step std floor does not bind along Town expert plans; and the
ensemble's variance u = Var_k log q_k(y*|x) of the expert plan is clearly higher on
OOD observations than on held-out Town ones (the property RIP rests on).

Scenes come from fresh autopilot episodes on seeds the training collection never
used (collection seeds are ``seed * 100003 + i`` for small i; these are 90000+).
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch

from rip_core.bench.stats import auroc
from rip_core.loop.episode import Episode, EpisodeConfig
from rip_core.learn.checkpoint import default_checkpoint, load_model
from rip_core.world.expert import Autopilot


@pytest.fixture(scope="module")
def model():
    torch.set_num_threads(1)
    return load_model()


def expert_u(model, task: str, seed: int, every: int = 2) -> np.ndarray:
    ep = Episode(task, Autopilot(), seed=seed, config=EpisodeConfig(record_observations=True))
    ep.run()
    keep, y = ep.driven_plans()
    us = []
    for j, d in enumerate(keep[::every]):
        o = ep.observations[d]
        ll = model.loglik(o.raster, o.ego, y[j * every][None])  # [K, 1]
        us.append(float(np.var(ll[:, 0])))
    return np.array(us)


def test_shipped_checkpoint_metadata(model):
    assert default_checkpoint().stat().st_size < 5 * 2**20  # a few MB at most
    assert model.kind == "ensemble" and model.num_members == 5
    meta = model.meta
    assert meta["data_hash"] and meta["format"] == "ripdash-checkpoint"
    # deep-ensemble members: five DIMs (one model on all the data each), differing in seed only
    assert meta["recipe"] == "joined(dim)" and len(meta["joined_from"]) == 5
    assert {s["recipe"] for s in meta["joined_from"]} == {"dim"}
    assert meta["train_config"]["kind"] == "dim" and meta["summary"]["data_hash"] == meta["data_hash"]
    assert len(meta["summary"]["best_val_per_member"]) == 5
    assert model.config.min_scale * model.config.plan_scale <= 0.05  # the std floor, metres


def test_shipped_dim_and_cil_are_their_own_models(model):
    dim, cil = load_model(default_checkpoint("dim")), load_model(default_checkpoint("cil"))
    assert dim.kind == "dim" and dim.num_members == 1 and cil.kind == "cil"
    assert dim.meta["bootstrap"]["bootstrap"] is False and dim.meta["recipe"] == "dim"  # all of the training data
    # DIM is the ensemble's member 0: the same weights, so RIP - DIM compares the ensemble with one of its members
    assert model.meta["joined_from"][0]["sha256"] == hashlib.sha256(default_checkpoint("dim").read_bytes()).hexdigest()
    raster, ego = torch.zeros(5, 64, 64), torch.tensor([6.0, 0.0, 0.0])
    y = torch.cumsum(torch.tensor([[3.0, 0.0]] * 8), dim=0)[None]
    assert float(dim.loglik(raster, ego, y)[0, 0]) == pytest.approx(float(model.loglik(raster, ego, y)[0, 0]), rel=1e-5)
    assert dim.meta["data_hash"] == model.meta["data_hash"]
    # every checkpoint records its recipe and data hash; CIL was trained on an earlier
    # build of the same collection (other bytes, the same episodes and sample counts)
    for m, recipe in ((model, "joined(dim)"), (dim, "dim"), (cil, "cil")):
        assert m.meta["recipe"] == recipe and len(m.meta["data_hash"]) == 64
    assert (cil.meta["summary"]["n_train"], cil.meta["summary"]["n_val"]) == (dim.meta["summary"]["n_train"], dim.meta["summary"]["n_val"])
    # no ego input at all (the speed input made it keep its speed: the inertia problem);
    # the speed branch still predicts the ego speed from the raster
    assert cil.config.cil_ego_inputs == ()
    assert cil.meta["train_config"]["cil_perturb"] > 0  # trained with recovery augmentation
    total = sum(p.stat().st_size for p in default_checkpoint().parent.glob("*.pt"))
    assert total <= 20 * 2**20, f"shipped models take {total / 2**20:.1f} MB"


def test_std_floor_does_not_bind_on_town_expert_plans(model):
    """Fresh autopilot Town episodes: under 10 % of the expert plans' per-step stds sit at
    the floor (within 10 % of it), for the ensemble's members and for DIM."""
    dim = load_model(default_checkpoint("dim"))
    shares = {"ensemble": [], "dim": []}
    for seed in (90001, 90002):
        ep = Episode("Town-v0", Autopilot(), seed=seed, config=EpisodeConfig(record_observations=True))
        ep.run()
        keep, y = ep.driven_plans()
        for j, d in enumerate(keep[::3]):
            o = ep.observations[d]
            yt = torch.as_tensor(y[j * 3][None, None], dtype=torch.float32)
            for name, m in (("ensemble", model), ("dim", dim)):
                with torch.no_grad():
                    _, sigma = m.model.gaussian_params_from_context(m.encode(o.raster, o.ego), yt)
                floor = m.config.min_scale * m.config.plan_scale
                shares[name].append(float((sigma <= 1.1 * floor).float().mean()))
    for name, v in shares.items():
        assert np.mean(v) < 0.10, f"{name}: {100 * np.mean(v):.1f} % of expert-plan steps at the std floor"


def test_variance_higher_out_of_distribution(model):
    town = np.concatenate([expert_u(model, "Town-v0", s) for s in (90001, 90002, 90003)])
    ood = {
        "AbnormalTurns": expert_u(model, "AbnormalTurns1-v0", 90001),
        "Hills": expert_u(model, "Hills1-v0", 90001),
        "Roundabouts": expert_u(model, "Roundabouts2-v0", 90001),
    }
    pooled = np.concatenate(list(ood.values()))
    ratio = np.median(pooled) / np.median(town)
    a = auroc(np.concatenate([pooled, town]), np.concatenate([np.ones(len(pooled)), np.zeros(len(town))]))
    assert ratio > RATIO_BOUND, f"median u OOD/Town = {ratio:.2f}"
    assert a > AUROC_BOUND, f"AUROC OOD vs Town by u = {a:.3f}"


# Bounds set below what the shipped model measures (benchmarks/README.md has the figures
# and how they compare with earlier models), so the test fails only if the property is lost.
RATIO_BOUND = 1.3
AUROC_BOUND = 0.60
