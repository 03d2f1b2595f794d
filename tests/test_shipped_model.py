"""The shipped default ensemble: it loads, it is what its metadata says, and its
variance u = Var_k log q_k(y*|x) of the expert plan is clearly higher on OOD
observations than on held-out Town ones (the property RIP rests on).

Scenes come from fresh autopilot episodes on seeds the training collection never
used (collection seeds are ``seed * 100003 + i`` for small i; these are 90000+).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rip_core.bench.metrics import auroc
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
    assert meta["summary"]["best_val"] < meta["summary"]["initial_val"]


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


# Bounds set well below what the shipped model measures (see the issue note and
# benchmarks/README.md), so the test fails only if the property is really lost.
RATIO_BOUND = 4.0  # measured 13.2
AUROC_BOUND = 0.70  # measured 0.787
