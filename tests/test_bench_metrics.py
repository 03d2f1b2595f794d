"""Benchmark metrics on hand-made tables: known AUROC/AUPRC, bootstrap behaviour, the
4-second infraction labels, the crash analysis and the recovery score."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from rip_core.bench import metrics as M
from rip_core.bench.stats import auroc as stats_auroc


def brute_auroc(s, y):
    s, y = np.asarray(s, float), np.asarray(y, bool)
    pos, neg = s[y], s[~y]
    d = pos[:, None] - neg[None, :]
    return float(((d > 0) + 0.5 * (d == 0)).mean())


def test_auroc_known_values_and_ties():
    assert M.auroc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == 0.75
    assert stats_auroc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1], bool)) == 0.75
    assert M.auroc([1, 2, 3, 4], [0, 0, 1, 1]) == 1.0 and M.auroc([4, 3, 2, 1], [0, 0, 1, 1]) == 0.0
    assert M.auroc([5, 5, 5, 5], [0, 1, 0, 1]) == 0.5  # all tied: chance
    assert np.isnan(M.auroc([1, 2], [1, 1]))
    rng = np.random.default_rng(0)
    for _ in range(5):
        s = rng.integers(0, 6, 300).astype(float)  # many ties
        y = rng.random(300) < 0.3
        assert stats_auroc(s, y) == pytest.approx(brute_auroc(s, y), abs=1e-12)
        assert M.auroc(s, y) == pytest.approx(brute_auroc(s, y), abs=1e-12)


def test_auprc_and_roc_curve():
    # ranking: 0.9 (pos), 0.8 (neg), 0.7 (pos): AP = (1/1 + 2/3) / 2
    assert M.auprc([0.9, 0.8, 0.7], [1, 0, 1]) == pytest.approx((1 + 2 / 3) / 2)
    rng = np.random.default_rng(1)
    y = rng.random(20000) < 0.1
    assert M.auprc(rng.random(20000), y) == pytest.approx(y.mean(), abs=0.02)  # random ranking -> base rate
    fpr, tpr = M.roc_curve([0.9, 0.8, 0.7, 0.1], [1, 0, 1, 0])
    assert fpr.tolist() == [0, 0, 0.5, 0.5, 1.0] and tpr.tolist() == [0, 0.5, 0.5, 1.0, 1.0]
    assert np.trapezoid(tpr, fpr) == pytest.approx(M.auroc([0.9, 0.8, 0.7, 0.1], [1, 0, 1, 0]))


def test_bootstrap_se_matches_binomial_theory_and_is_seeded():
    rng = np.random.default_rng(2)
    for n in (40, 160):
        x = (rng.random(n) < 0.3).astype(float) * 100
        p = x.mean() / 100
        theory = 100 * np.sqrt(p * (1 - p) / n)
        se = M.bootstrap_se(x, n_boot=4000, seed=0)
        assert se == pytest.approx(theory, rel=0.1)
        assert M.bootstrap_se(x, n_boot=4000, seed=0) == se  # same seed, same number
        assert M.bootstrap_se(x, n_boot=4000, seed=1) != se
    assert M.bootstrap_se(np.full(30, 70.0)) == 0.0  # no spread, no error
    # the ratio estimator: infractions exactly proportional to km -> no error; else > 0
    km = rng.uniform(0.1, 0.5, 50)
    assert M.bootstrap_ratio_se(3 * km, km) == pytest.approx(0.0, abs=1e-12)
    assert M.bootstrap_ratio_se(rng.poisson(1.0, 50), km) > 0


def episodes_table(rows):
    base = {"family": "Hills", "status": "ok", "error": "", "truncated": False, "duration_s": 20.0, "infractions": 0, "distance_m": 100.0}
    return pd.DataFrame([{**base, **r} for r in rows])


def test_recovery_score():
    rows = []
    outcome = {  # (task, trial): {method: success}
        ("Hills0-v0", 0): {"dim": False, "rip-wcm": True, "cil": False},
        ("Hills0-v0", 1): {"dim": True, "rip-wcm": False, "cil": True},  # dim succeeded: not counted
        ("Hills1-v0", 0): {"dim": False, "rip-wcm": False, "cil": True},
        ("Roundabouts0-v0", 0): {"dim": False, "rip-wcm": True, "cil": False},
    }
    for (task, trial), res in outcome.items():
        for m, s in res.items():
            rows.append({"task": task, "family": task.rstrip("-v0").rstrip("0123456789"), "method": m, "trial": trial, "success": s})
    rec = M.recovery_table(episodes_table(rows), n_boot=200).set_index(["family", "method"])
    assert rec.loc[("all", "rip-wcm"), "pairs"] == 3 and rec.loc[("all", "rip-wcm"), "recovery"] == pytest.approx(200 / 3)
    assert rec.loc[("all", "dim"), "recovery"] == 0.0  # oblivious by construction
    assert rec.loc[("Hills", "cil"), "recovery"] == 50.0 and rec.loc[("Roundabouts", "rip-wcm"), "recovery"] == 100.0
    assert M.recovery_table(episodes_table(rows), reference="rip-bcm").empty  # reference not run
