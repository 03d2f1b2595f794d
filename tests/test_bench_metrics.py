"""Benchmark metrics on hand-made tables: known AUROC/AUPRC, bootstrap behaviour, the
4-second infraction labels, the crash analysis and the recovery score."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from rip_core.bench import metrics as M


def brute_auroc(s, y):
    s, y = np.asarray(s, float), np.asarray(y, bool)
    pos, neg = s[y], s[~y]
    d = pos[:, None] - neg[None, :]
    return float(((d > 0) + 0.5 * (d == 0)).mean())


def test_auroc_known_values_and_ties():
    assert M.auroc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == 0.75
    assert M._fast_auroc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1], bool)) == 0.75
    assert M.auroc([1, 2, 3, 4], [0, 0, 1, 1]) == 1.0 and M.auroc([4, 3, 2, 1], [0, 0, 1, 1]) == 0.0
    assert M.auroc([5, 5, 5, 5], [0, 1, 0, 1]) == 0.5  # all tied: chance
    assert np.isnan(M.auroc([1, 2], [1, 1]))
    rng = np.random.default_rng(0)
    for _ in range(5):
        s = rng.integers(0, 6, 300).astype(float)  # many ties
        y = rng.random(300) < 0.3
        assert M._fast_auroc(s, y) == pytest.approx(brute_auroc(s, y), abs=1e-12)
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


def test_family_table_cells():
    eps = episodes_table(
        [
            {"task": "Hills0-v0", "method": "dim", "trial": 0, "success": True, "infractions": 0, "distance_m": 200.0},
            {"task": "Hills0-v0", "method": "dim", "trial": 1, "success": False, "infractions": 2, "distance_m": 50.0},
            {"task": "Hills1-v0", "method": "dim", "trial": 0, "success": True, "infractions": 1, "distance_m": 250.0},
            {"task": "Hills1-v0", "method": "dim", "trial": 1, "status": "failed", "error": "boom", "success": False, "infractions": None, "distance_m": None},
            {"task": "Hills0-v0", "method": "rip-wcm", "trial": 0, "success": True, "infractions": 0, "distance_m": 300.0},
        ]
    )
    t = M.family_table(eps, n_boot=500, seed=0).set_index("method")
    d = t.loc["dim"]
    assert (d["n"], d["failed"]) == (3, 1)  # the failed run is counted apart, not in the metrics
    assert d["success"] == pytest.approx(200 / 3)
    assert d["infra_km"] == pytest.approx(3 / 0.5)  # total infractions / total km
    assert d["distance"] == pytest.approx(500 / 3)
    assert d["success_se"] > 0 and d["distance_se"] > 0
    w = t.loc["rip-wcm"]
    assert (w["n"], w["success"], w["infra_km"], w["success_se"]) == (1, 100.0, 0.0, 0.0)


def steps_table(task, method, trial, n_dec, infractions=None, u=None, nll=None, every=2, dt=0.1):
    """Decision every ``every`` control steps; ``infractions``: {step: "kind"}."""
    rows = []
    for i in range(n_dec * every):
        dec = i % every == 0
        k = i // every
        rows.append(
            {
                "task": task, "method": method, "trial": trial, "frame_index": i, "timestamp": round((i + 1) * dt, 6), "decision": dec,
                "infractions": [k for k in [(infractions or {}).get(i)] if k],
                "u": (u[k] if u is not None else 0.1) if dec else np.nan,
                "loglik_chosen": [-(nll[k] if nll is not None else 1.0)] + [0.0] * 4 if dec else None,
            }
        )  # fmt: skip
    return pd.DataFrame(rows)


def test_decision_labels_four_second_window_and_censoring():
    # 100 control steps of 0.1 s, a decision every 0.2 s (t = 0.1, 0.3, ...), a collision at step 59 (t = 6.0)
    st = steps_table("Hills0-v0", "rip-wcm", 0, 50, infractions={59: "collision"})
    eps = episodes_table([{"task": "Hills0-v0", "method": "rip-wcm", "trial": 0, "success": False, "infractions": 1}])
    d = M.decision_labels(eps, st, horizon_s=4.0)
    assert len(d) == 50
    pos = d[d["infraction_ahead"]]["timestamp"].to_numpy()
    assert pos.min() == pytest.approx(2.1) and pos.max() == pytest.approx(5.9)  # t in [6 - 4, 6]
    assert d["crash_ahead"].equals(d["infraction_ahead"])
    # lane invasions count as infractions, not as crashes
    st2 = steps_table("Hills0-v0", "rip-wcm", 0, 50, infractions={59: "lane_invasion"})
    d2 = M.decision_labels(eps, st2)
    assert d2["infraction_ahead"].sum() == 20 and not d2["crash_ahead"].any()
    # a run cut short: the decisions whose 4 s window passes the cut (t > 10 - 4) are unobserved
    st3 = steps_table("Hills0-v0", "rip-wcm", 0, 50)
    eps3 = episodes_table([{"task": "Hills0-v0", "method": "rip-wcm", "trial": 0, "success": False, "truncated": True}])
    d3 = M.decision_labels(eps3, st3)
    assert d3["timestamp"].max() == pytest.approx(5.9) and len(d3) == 30
    # failed runs are left out
    eps4 = episodes_table([{"task": "Hills0-v0", "method": "rip-wcm", "trial": 0, "success": False, "status": "failed"}])
    assert M.decision_labels(eps4, st3).empty


def test_detection_table_and_crash_analysis():
    # rip-wcm: u high exactly when an infraction is ahead -> AUROC 1; dim: u uninformative, nll informative
    n = 50
    crash_step = 79  # t = 8.0: decisions 20..39 (t 4.1 .. 7.9) are positive
    k_pos = np.arange(n)[(np.arange(n) * 0.2 + 0.1 >= 4.0 - 1e-9) & (np.arange(n) * 0.2 + 0.1 <= 8.0)]
    u = np.full(n, 0.1)
    u[k_pos] = 5.0
    wcm = steps_table("Hills0-v0", "rip-wcm", 0, n, infractions={crash_step: "collision"}, u=u)
    nll = np.full(n, 2.0)
    nll[k_pos] = 9.0
    dim = steps_table("Hills0-v0", "dim", 0, n, infractions={crash_step: "offroad"}, u=np.full(n, 0.3), nll=nll)
    safe = steps_table("Hills1-v0", "rip-wcm", 0, n, u=np.linspace(0, 1, n))
    st = pd.concat([wcm, dim, safe], ignore_index=True)
    eps = episodes_table(
        [
            {"task": "Hills0-v0", "method": "rip-wcm", "trial": 0, "success": False},
            {"task": "Hills0-v0", "method": "dim", "trial": 0, "success": False},
            {"task": "Hills1-v0", "method": "rip-wcm", "trial": 0, "success": True},
        ]
    )
    det = M.detection_table(eps, st, n_boot=50, seed=0).set_index(["method", "score"])
    r = det.loc[("rip-wcm", "u")]
    assert r["decisions"] == 100 and r["positives"] == len(k_pos) == 20
    assert r["base_rate"] == pytest.approx(0.2) and r["auroc"] == 1.0 and r["auprc"] == 1.0
    assert det.loc[("dim", "u"), "auroc"] == 0.5  # constant u: chance
    assert det.loc[("dim", "nll"), "auroc"] == 1.0
    # the crash at t = 8.0: the score of the last decision at or before t = 4.0 (t = 3.9, before the window)
    c = M.crash_analysis(eps, st, "rip-wcm", "u")
    assert c["crashes"] == 1 and c["crash"].tolist() == [0.1] and c["early"] == 0
    assert len(c["rest"]) == 80  # every rip-wcm decision with no infraction ahead
    cd = M.crash_analysis(eps, st, "dim", "nll")
    assert cd["crash"].tolist() == [2.0] and cd["median_rest"] == 2.0
    # a crash 2 s into an episode has no decision 4 s before it
    early = steps_table("Hills0-v0", "rip-wcm", 1, n, infractions={19: "collision"})
    eps2 = pd.concat([eps, episodes_table([{"task": "Hills0-v0", "method": "rip-wcm", "trial": 1, "success": False}])], ignore_index=True)
    c2 = M.crash_analysis(eps2, pd.concat([st, early], ignore_index=True), "rip-wcm", "u")
    assert c2["early"] == 1 and c2["crashes"] == 1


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
