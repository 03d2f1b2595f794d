"""`rip_core.bench.stats` on constructed tables with known answers: the task-clustered
bootstrap against its closed form, the exact sign test against binomial sums, paired
differences counted by hand, window-maximum detection samples, AUROC, average precision
and the offline error retention against their definitions, the crash window against the
old single point, a closed-loop retention curve whose area is computed by hand, and the
recovery score."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from rip_core.bench import stats

# ----------------------------------------------------------------------------- builders


def episodes(rows):
    base = {"family": "Roundabouts", "status": "ok", "error": "", "truncated": False, "infractions": 0, "distance_m": 100.0}
    return pd.DataFrame([{**base, **r} for r in rows])


#: the step table's columns these tests fill (the one step schema's names)
EMPTY_STEPS = ["task", "method", "trial", "frame_index", "timestamp", "decision", "infractions"]


def steps(task, method, trial, n_dec, infractions=None, u=None, every=2, dt=0.1, nll=None):
    """A decision every ``every`` steps (decision k at t = (every k + 1) dt);
    ``infractions``: {step: "kind" or "a,b"} (stored as a list); ``u``: one value per decision."""
    rows = []
    for i in range(n_dec * every):
        dec = i % every == 0
        k = i // every
        rows.append(
            {
                "task": task, "method": method, "trial": trial, "frame_index": i, "timestamp": round((i + 1) * dt, 6), "decision": dec,
                "infractions": [x for x in (infractions or {}).get(i, "").split(",") if x],
                "u": (float(u[k]) if u is not None else 0.1) if dec else np.nan,
                "loglik_chosen": [-(nll[k] if nll is not None else 1.0)] + [0.0] * 4 if dec else None,
            }
        )  # fmt: skip
    return pd.DataFrame(rows)


def outcome_run(success: dict, method="m", family="Roundabouts"):
    """Episodes only (no steps): ``success`` = {task: [0/1 per trial]}."""
    rows = [{"task": t, "family": family, "method": method, "trial": k, "success": bool(v)} for t, vals in success.items() for k, v in enumerate(vals)]
    return stats.prepare(episodes(rows), pd.DataFrame(columns=EMPTY_STEPS + ["u"]), scores=[])


# ----------------------------------------------------------------------------- 1. clustered SEs


def test_clustered_se_exceeds_episode_se_when_tasks_differ():
    # 5 tasks x 10 trials: three tasks always succeed, two always fail. Episodes look
    # like 50 draws (episode SE = 100 sqrt(.24 / 50) = 6.9) but there are 5 (tasks: 21.9).
    prep = outcome_run({f"Roundabouts{i}-v0": [i < 3] * 10 for i in range(5)})
    t = stats.family_table(prep, n_boot=4000, seed=0).iloc[0]
    assert (t["tasks"], t["n"], t["success"]) == (5, 50, 60.0)
    assert t["success_se_episode"] == pytest.approx(100 * math.sqrt(0.24 / 50), rel=0.05)
    assert t["success_se"] == pytest.approx(100 * math.sqrt(0.24 / 5), rel=0.05)
    assert t["success_se"] > 2.5 * t["success_se_episode"]


def test_clustered_se_equals_episode_se_when_tasks_are_alike():
    # every task 6 of 10: nothing varies between tasks, so the two-stage bootstrap is the
    # within-task (episode) bootstrap, and the tasks-only bootstrap sees no spread at all
    prep = outcome_run({f"Roundabouts{i}-v0": [1] * 6 + [0] * 4 for i in range(5)})
    t = stats.family_table(prep, n_boot=4000, seed=0).iloc[0]
    assert t["success_se"] == pytest.approx(100 * math.sqrt(0.24 / 50), rel=0.07)
    assert t["success_se"] == pytest.approx(t["success_se_episode"], rel=0.07)
    assert stats.family_table(prep, n_boot=500, seed=0, within=False).iloc[0]["success_se"] == 0.0


def test_clustered_ratio_se_and_seeding():
    # infractions/km: the total over the total; tasks whose rates differ widen the SE
    rows = []
    for i, rate in enumerate([1.0, 1.0, 20.0, 20.0]):
        for k in range(8):
            rows.append({"task": f"AbnormalTurns{i}-v0", "family": "AbnormalTurns", "method": "m", "trial": k, "success": True, "infractions": int(rate), "distance_m": 1000.0})
    prep = stats.prepare(episodes(rows), pd.DataFrame(columns=EMPTY_STEPS), scores=[])
    a = stats.family_table(prep, n_boot=2000, seed=3).iloc[0]
    assert a["infra_km"] == pytest.approx(10.5)
    # within tasks every episode has the same rate: the SE is the tasks' (rates 1,1,20,20): 9.5 / sqrt(4)
    assert a["infra_km_se"] == pytest.approx(9.5 / 2, rel=0.07)
    assert a["infra_km_se_episode"] == pytest.approx(9.5 / math.sqrt(32), rel=0.07)  # as if 32 independent episodes
    b = stats.family_table(prep, n_boot=2000, seed=3).iloc[0]
    c = stats.family_table(prep, n_boot=2000, seed=4).iloc[0]
    assert a["infra_km_se"] == b["infra_km_se"] and a["infra_km_se"] != c["infra_km_se"]


def test_cluster_bootstrap_edge_cases():
    assert np.isnan(stats.cluster_bootstrap([], lambda i: 0.0))
    one_task = [[np.array([0]), np.array([1]), np.array([2]), np.array([3])]]
    x = np.array([0.0, 0.0, 1.0, 1.0])
    # one task: the episode bootstrap of its four values, sqrt(.25 / 4) = 0.25
    assert stats.cluster_bootstrap(one_task, lambda i: x[i].mean(), n_boot=4000) == pytest.approx(0.25, rel=0.07)
    assert stats.cluster_bootstrap(one_task, lambda i: x[i].mean(), within=False) == 0.0


# ----------------------------------------------------------------------------- 2. paired differences


def binom_two_sided(k, n):
    """scipy.stats.binomtest(k, n, 0.5).pvalue by its definition: the total probability of
    the outcomes no more likely than k."""
    pmf = [math.comb(n, i) / 2**n for i in range(n + 1)]
    return min(1.0, sum(p for p in pmf if p <= pmf[k] * (1 + 1e-7)))


def test_sign_test_exact_values():
    assert stats.sign_test(9, 1) == pytest.approx(22 / 1024)  # 2 (1 + 10) / 2^10
    assert stats.sign_test(1, 9) == stats.sign_test(9, 1)
    assert stats.sign_test(0, 6) == pytest.approx(2 / 64)
    assert stats.sign_test(3, 0) == pytest.approx(0.25)
    assert stats.sign_test(7, 3) == pytest.approx(2 * (1 + 10 + 45 + 120) / 1024)
    assert stats.sign_test(5, 5) == 1.0 and stats.sign_test(1, 0) == 1.0
    assert np.isnan(stats.sign_test(0, 0))
    for n in range(1, 16):
        for k in range(n + 1):
            assert stats.sign_test(k, n - k) == pytest.approx(binom_two_sided(k, n), rel=1e-9), (k, n)


def test_paired_differences_by_hand():
    # 4 tasks x 4 trials on shared seeds. A beats B on tasks 0, 1, 2 by one trial each; task 3 ties.
    a = {"T0": [1, 1, 0, 0], "T1": [1, 0, 0, 0], "T2": [1, 1, 1, 1], "T3": [0, 1, 0, 1]}
    b = {"T0": [1, 0, 0, 0], "T1": [0, 0, 0, 0], "T2": [1, 1, 1, 0], "T3": [1, 0, 0, 1]}
    rows = []
    for m, res in (("rip-wcm", a), ("dim", b)):
        for t, vals in res.items():
            for k, v in enumerate(vals):
                rows.append({"task": f"Roundabouts{t[1]}-v0", "family": "Roundabouts", "method": m, "trial": k, "success": bool(v), "infractions": 1 - v, "distance_m": 200.0})
    prep = stats.prepare(episodes(rows), pd.DataFrame(columns=EMPTY_STEPS), scores=[])
    p = stats.paired_differences(prep, n_boot=2000, seed=0)
    assert len(p) == 1  # only rip-wcm - dim has both methods in the run
    r = p.iloc[0]
    assert (r["method"], r["reference"], r["tasks"], r["pairs"]) == ("rip-wcm", "dim", 4, 16)
    assert r["success_method"] == pytest.approx(100 * 9 / 16) and r["success_reference"] == pytest.approx(100 * 6 / 16)
    assert r["success_diff"] == pytest.approx(100 * 3 / 16)
    assert (r["tasks_better"], r["tasks_worse"], r["tasks_tied"]) == (3, 0, 1)
    assert r["sign_p"] == pytest.approx(0.25)  # 3 of 3 untied tasks: 2 / 2^3
    # infractions: one per failed trial over 0.2 km each; fewer for A on the same three tasks
    assert r["infra_km_method"] == pytest.approx(7 / 3.2) and r["infra_km_diff"] == pytest.approx(-3 / 3.2)
    assert (r["infra_tasks_better"], r["infra_tasks_worse"], r["infra_sign_p"]) == (3, 0, 0.25)
    # the pair SE: the pair differences d (in points) are 100 on 3 pairs, -100 on 1 (task 3
    # has +100 and -100), 0 elsewhere; the two-stage bootstrap SE exceeds the task-only one
    assert 0 < r["success_diff_se"] < 20
    only_tasks = stats.paired_differences(prep, n_boot=2000, seed=0, within=False).iloc[0]
    td = np.array([25.0, 25.0, 25.0, 0.0])  # the task means of d
    assert only_tasks["success_diff_se"] == pytest.approx(td.std() / 2, rel=0.1)  # plug-in sd / sqrt(4)
    assert r["success_diff_se"] > only_tasks["success_diff_se"]


def test_pairing_removes_scene_difficulty():
    # both methods fail on the same hard scenes; A also wins one scene per task: the paired
    # SE is far below the SE of the difference of two independent family means
    rng = np.random.default_rng(1)
    rows = []
    for i in range(6):
        hard = rng.random(10) < rng.uniform(0.2, 0.8)
        for k in range(10):
            ok_b = not hard[k]
            ok_a = ok_b or k == int(np.argmax(hard))  # A rescues the first hard scene
            rows.append({"task": f"AbnormalTurns{i}-v0", "family": "AbnormalTurns", "method": "rip-ma", "trial": k, "success": ok_a})
            rows.append({"task": f"AbnormalTurns{i}-v0", "family": "AbnormalTurns", "method": "dim", "trial": k, "success": ok_b})
    prep = stats.prepare(episodes(rows), pd.DataFrame(columns=EMPTY_STEPS), scores=[])
    r = stats.paired_differences(prep, n_boot=2000, seed=0).iloc[0]
    fam = stats.family_table(prep, n_boot=2000, seed=0).set_index("method")
    unpaired = math.hypot(fam.loc["rip-ma", "success_se"], fam.loc["dim", "success_se"])
    assert r["success_diff"] == pytest.approx(fam.loc["rip-ma", "success"] - fam.loc["dim", "success"])
    assert r["tasks_better"] == 6 and r["sign_p"] == pytest.approx(2 / 64)
    assert r["success_diff_se"] < unpaired / 3


# ----------------------------------------------------------------------------- 3. detection


def brute_auroc(pos, neg):
    d = np.asarray(pos, float)[:, None] - np.asarray(neg, float)[None, :]
    return float(((d > 0) + 0.5 * (d == 0)).mean())


def brute_average_precision(scores, labels):
    """The definition (scikit-learn's ``average_precision_score``): over the distinct
    thresholds t, highest first, sum (recall at t - recall before) x precision at t,
    where a score >= t is called positive."""
    s, y = np.asarray(scores, float), np.asarray(labels, bool)
    ap, recall_before = 0.0, 0.0
    for t in sorted(set(s.tolist()), reverse=True):
        called = s >= t
        recall = (called & y).sum() / y.sum()
        ap += (recall - recall_before) * (called & y).sum() / called.sum()
        recall_before = recall
    return ap


def test_auroc_and_average_precision_by_hand():
    y = np.array([1, 0, 1, 0, 0], bool)
    s = np.array([3.0, 2.0, 1.0, 0.0, 0.0])
    assert stats.auroc(s, y) == pytest.approx(5 / 6)  # 3 beats all three, 1 beats two zeros
    assert stats.average_precision(s, y) == pytest.approx((1 + 2 / 3) / 2)  # precision 1 at 3, 2/3 at 1
    # ties form one threshold: all tied -> AP = the base rate, AUROC 1/2, in either order
    for yy in (np.array([1, 0, 0, 1]), np.array([0, 1, 1, 0])):
        assert stats.average_precision(np.ones(4), yy.astype(bool)) == 0.5 and stats.auroc(np.ones(4), yy) == 0.5
    # a positive tied with a negative at the top: precision 1/2 there
    assert stats.average_precision([2.0, 2.0, 1.0], [True, False, True]) == pytest.approx(0.5 * 0.5 + 0.5 * (2 / 3))
    # three tied in the middle, two of them negative: (1 + 1/2 + 3/5) / 3, whatever their order
    assert stats.average_precision([0.9, 0.5, 0.5, 0.5, 0.1], [1, 0, 1, 0, 1]) == pytest.approx(0.7, abs=1e-12)
    assert stats.average_precision([0.9, 0.5, 0.5, 0.5, 0.1], [1, 1, 0, 0, 1]) == pytest.approx(0.7, abs=1e-12)
    assert np.isnan(stats.average_precision([1.0, 2.0], [False, False]))
    assert stats.auroc([1, 2, 3, 4], [0, 0, 1, 1]) == 1.0 and stats.auroc([4, 3, 2, 1], [0, 0, 1, 1]) == 0.0
    assert np.isnan(stats.auroc([1, 2], [1, 1]))


def test_auroc_and_average_precision_equal_their_definitions():
    rng = np.random.default_rng(0)
    for n, levels in ((7, 3), (60, 6), (300, 1000)):  # many ties, some, almost none
        for _ in range(5):
            s = rng.integers(0, levels, n).astype(float)
            y = rng.random(n) < 0.3
            if y.all() or not y.any():
                continue
            assert stats.auroc(s, y) == pytest.approx(brute_auroc(s[y], s[~y]), abs=1e-12)
            assert stats.average_precision(s, y) == pytest.approx(brute_average_precision(s, y), abs=1e-12)
    y = rng.random(20000) < 0.1
    assert stats.average_precision(rng.random(20000), y) == pytest.approx(y.mean(), abs=0.02)  # random ranking -> base rate


def test_roc_curve_steps_and_its_area_is_the_auroc():
    fpr, tpr = stats.roc_curve([0.9, 0.8, 0.7, 0.1], [1, 0, 1, 0])
    assert fpr.tolist() == [0, 0, 0.5, 0.5, 1.0] and tpr.tolist() == [0, 0.5, 0.5, 1.0, 1.0]
    assert np.trapezoid(tpr, fpr) == pytest.approx(stats.auroc([0.9, 0.8, 0.7, 0.1], [1, 0, 1, 0]))
    s = np.random.default_rng(3).integers(0, 5, 40).astype(float)
    y = np.arange(40) % 3 == 0
    fpr, tpr = stats.roc_curve(s, y)
    assert np.trapezoid(tpr, fpr) == pytest.approx(stats.auroc(s, y), abs=1e-12)  # ties: the diagonal step


def test_episode_bootstrap_matches_binomial_theory_and_is_seeded():
    rng = np.random.default_rng(2)
    for n in (40, 160):
        x = (rng.random(n) < 0.3).astype(float) * 100
        p = x.mean() / 100
        theory = 100 * np.sqrt(p * (1 - p) / n)
        se = stats.bootstrap_se(x, n_boot=4000, seed=0)
        assert se == pytest.approx(theory, rel=0.1)
        assert stats.bootstrap_se(x, n_boot=4000, seed=0) == se  # same seed, same number
        assert stats.bootstrap_se(x, n_boot=4000, seed=1) != se
    assert stats.bootstrap_se(np.full(30, 70.0)) == 0.0  # no spread, no error
    # the ratio estimator: infractions exactly proportional to km -> no error; else > 0
    km = rng.uniform(0.1, 0.5, 50)
    assert stats.bootstrap_ratio_se(3 * km, km) == pytest.approx(0.0, abs=1e-12)
    assert stats.bootstrap_ratio_se(rng.poisson(1.0, 50), km) > 0


def test_window_samples_by_hand():
    # 100 decisions at t = 0.1, 0.3, ..., 19.9 with u = the decision index; a lane invasion
    # at step 99 (t = 10.0). Positive: max u over (6, 10] = decisions 6.1 .. 9.9 -> 49.
    # Clear decisions (no infraction in [t, t + 4]): t <= 5.9 and t >= 10.1. Runs cut into
    # 4-s windows that the run fills: [0.1, 4.1) -> max 19; [10.1, 14.1) -> 69, [14.1, 18.1) -> 89.
    st = steps("Roundabouts1-v0", "rip-wcm", 0, 100, infractions={99: "lane_invasion"}, u=np.arange(100))
    eps = episodes([{"task": "Roundabouts1-v0", "method": "rip-wcm", "trial": 0, "success": True, "infractions": 1}])
    w = stats.window_samples(stats.prepare(eps, st), "u", 4.0)
    pos, neg = w[w["label"]], w[~w["label"]]
    assert pos["value"].tolist() == [49.0] and pos["kind"].tolist() == ["lane_invasion"] and not pos["short"].any()
    assert neg["value"].tolist() == [19.0, 69.0, 89.0]
    assert neg["t"].tolist() == pytest.approx([0.1, 10.1, 14.1])
    assert stats.auroc(w["value"], w["label"]) == pytest.approx(1 / 3)  # 49 beats only 19
    # a run cut at 20 s (truncated): decisions whose 4 s were not seen (t > 16) are not clear
    eps_cut = eps.assign(truncated=True, success=False)
    w2 = stats.window_samples(stats.prepare(eps_cut, st), "u", 4.0)
    assert w2[~w2["label"]]["value"].tolist() == [19.0, 69.0]
    # DIM's NLL is a score too (derived from loglik_chosen member 0)
    st3 = steps("Roundabouts1-v0", "dim", 0, 100, infractions={99: "lane_invasion"}, nll=100 - np.arange(100))
    w3 = stats.window_samples(stats.prepare(eps.assign(method="dim"), st3), "nll", 4.0)
    assert w3[w3["label"]]["value"].tolist() == [70.0] and w3[~w3["label"]]["value"].tolist() == [100.0, 50.0, 30.0]


def test_window_samples_short_and_shared_time():
    # a collision and an off-road exit on the same step at t = 2.0: one pooled positive
    # (both kinds), its window reaches back before the first decision (short)
    st = steps("Roundabouts0-v0", "rip-wcm", 0, 10, infractions={19: "collision,offroad"}, u=np.arange(10))
    eps = episodes([{"task": "Roundabouts0-v0", "method": "rip-wcm", "trial": 0, "success": False, "infractions": 2}])
    w = stats.window_samples(stats.prepare(eps, st), "u", 4.0)
    assert len(w) == 1 and w["label"].all() and w["short"].all()
    assert w.iloc[0]["kinds"] == ["collision", "offroad"] and w.iloc[0]["value"] == 9.0


def _detection_run():
    """Two tasks; rip-wcm's u rises in the 4 s before each infraction; dim's u is flat."""
    st, rows = [], []
    rng = np.random.default_rng(0)
    for ti, task in enumerate(("Roundabouts0-v0", "Roundabouts1-v0")):
        for trial in range(3):
            inf_step = 99 + 20 * trial  # t = 10, 12, 14
            kind = "collision" if trial == 0 else "lane_invasion"
            u = rng.uniform(0, 1, 100)
            k_inf = (inf_step + 1) // 2
            u[k_inf - 20 : k_inf] += 2.0  # the 20 decisions before the infraction
            st.append(steps(task, "rip-wcm", trial, 100, infractions={inf_step: kind}, u=u))
            st.append(steps(task, "dim", trial, 100, infractions={inf_step: kind}, u=np.full(100, 0.3)))
            for m in ("rip-wcm", "dim"):
                rows.append({"task": task, "method": m, "trial": trial, "success": trial != 0, "infractions": 1})
    return stats.prepare(episodes(rows), pd.concat(st, ignore_index=True), scores=["u"])


def test_detection_tables_pooled_within_task_and_by_kind():
    prep = _detection_run()
    t = stats.detection_tables(prep, 4.0, n_boot=100, seed=0)
    pooled = t["pooled"].set_index("method")
    w = stats.window_samples(prep, "u", 4.0)
    ww = w[w["method"] == "rip-wcm"]
    assert pooled.loc["rip-wcm", "positives"] == 6 == ww["label"].sum()
    assert pooled.loc["rip-wcm", "negatives"] == (~ww["label"]).sum() > 6
    assert pooled.loc["rip-wcm", "auroc"] == pytest.approx(brute_auroc(ww[ww["label"]]["value"], ww[~ww["label"]]["value"]))
    assert pooled.loc["rip-wcm", "auroc"] == 1.0 and pooled.loc["rip-wcm", "auprc"] == 1.0
    assert pooled.loc["dim", "auroc"] == 0.5 and pooled.loc["dim", "auprc"] == pytest.approx(pooled.loc["dim", "base_rate"])
    within = t["within_task"].set_index("method")
    assert within.loc["rip-wcm", "tasks"] == 2 and within.loc["rip-wcm", "auroc"] == 1.0
    kinds = t["by_kind"].set_index(["method", "kind"])
    assert kinds.loc[("rip-wcm", "collision"), "positives"] == 2 and kinds.loc[("rip-wcm", "lane_invasion"), "positives"] == 4
    assert ("rip-wcm", "wrong_way") not in kinds.index


def test_within_task_average_differs_from_pooled():
    # task A: scores all high, task B all low; inside each task the positive is on top
    # (within-task AUROC 1), but pooled, B's positive sits below A's negatives
    st, rows = [], []
    for task, base in (("Roundabouts0-v0", 10.0), ("Roundabouts1-v0", 0.0)):
        u = np.full(100, base)
        u[30:50] += 1.0  # before the infraction at t = 10
        st.append(steps(task, "rip-wcm", 0, 100, infractions={99: "lane_invasion"}, u=u))
        rows.append({"task": task, "method": "rip-wcm", "trial": 0, "success": True, "infractions": 1})
    prep = stats.prepare(episodes(rows), pd.concat(st, ignore_index=True), scores=["u"])
    t = stats.detection_tables(prep, 4.0, n_boot=50)
    assert t["within_task"].iloc[0]["auroc"] == 1.0
    # pooled: positives 11 and 1; negatives 10,10,10 and 0,0,0 -> (6 + 3) / 12
    assert t["pooled"].iloc[0]["auroc"] == pytest.approx(9 / 12)


# ----------------------------------------------------------------------------- 4. crash window


def test_crash_window_sees_the_rise_the_single_point_misses():
    # crash at t = 8.0 (step 79): u is low at t = 3.9 (the single point) and high at 6.1 .. 7.9
    u = np.full(40, 0.1)
    u[30:40] = 5.0
    crash = steps("Roundabouts1-v0", "rip-wcm", 0, 40, infractions={79: "collision"}, u=u)
    safe = steps("Roundabouts1-v0", "rip-wcm", 1, 100, u=np.linspace(0.2, 1.0, 100))
    eps = episodes(
        [
            {"task": "Roundabouts1-v0", "method": "rip-wcm", "trial": 0, "success": False, "infractions": 1},
            {"task": "Roundabouts1-v0", "method": "rip-wcm", "trial": 1, "success": True},
        ]
    )
    prep = stats.prepare(eps, pd.concat([crash, safe], ignore_index=True), scores=["u"])
    c = stats.crash_window_table(prep, 4.0, n_boot=50).iloc[0]
    assert c["crashes"] == 1 and c["short"] == 0
    assert c["median_crash"] == 5.0 and c["auroc"] == 1.0
    assert c["point_median"] == pytest.approx(0.1) and c["point_auroc"] < 0.2
    assert c["median_episode"] == pytest.approx(0.1)
    # negatives: the safe episode's five 4-s windows (decisions 0.1 .. 19.9) and the crash
    # episode's first (0.1 .. 3.9, clear of the crash at 8.0)
    assert c["negatives"] == 6


# ----------------------------------------------------------------------------- 5. retention


def _retention_prep(expert_fails_on_a=False, b_crash_step=7):
    # A succeeds, u = [1, 2, 0, 0]; B crashes (t = 0.8 or 0.6), u = [0, 0, 0, 3];
    # C crashes at t = 0.8, u = [4, 0, 0, 0]. Decisions at t = 0.1, 0.3, 0.5, 0.7.
    st = pd.concat(
        [
            steps("Roundabouts0-v0", "rip-wcm", 0, 4, u=[1, 2, 0, 0]),
            steps("Roundabouts0-v0", "rip-wcm", 1, 4, infractions={b_crash_step: "collision"}, u=[0, 0, 0, 3]),
            steps("Roundabouts0-v0", "rip-wcm", 2, 4, infractions={7: "collision"}, u=[4, 0, 0, 0]),
        ],
        ignore_index=True,
    )
    rows = [
        {"task": "Roundabouts0-v0", "method": "rip-wcm", "trial": 0, "success": True},
        {"task": "Roundabouts0-v0", "method": "rip-wcm", "trial": 1, "success": False, "infractions": 1},
        {"task": "Roundabouts0-v0", "method": "rip-wcm", "trial": 2, "success": False, "infractions": 1},
    ] + [{"task": "Roundabouts0-v0", "method": "autopilot", "trial": k, "success": not (expert_fails_on_a and k == 0)} for k in range(3)]
    st_ap = pd.concat([steps("Roundabouts0-v0", "autopilot", k, 4) for k in range(3)], ignore_index=True).assign(u=np.nan, loglik_chosen=None)
    return stats.prepare(episodes(rows), pd.concat([st, st_ap], ignore_index=True), scores=["u"])


def test_retention_curve_by_hand():
    # thresholds 4, 3, 2, 1, 0 hand over 4, 1, 3, 1, 3 more of the 12 decisions:
    # C rescued at 4 (2/3), B rescued at 3 (its trigger at 0.7 < its crash at 0.8) -> 1
    r = stats.retention_curve(_retention_prep(), "rip-wcm", "u")
    assert r.share.tolist() == pytest.approx([0, 4 / 12, 5 / 12, 8 / 12, 9 / 12, 1])
    assert r.success.tolist() == pytest.approx([100 / 3, 200 / 3, 100, 100, 100, 100])
    assert r.r_auc == pytest.approx(100 * 59 / 72)
    assert (r.own, r.expert) == (pytest.approx(100 / 3), 100.0)


def test_retention_too_late_and_failing_expert():
    # B crashes at t = 0.6, before its u = 3 at t = 0.7: that trigger is too late; only the
    # last threshold (0, its first decision) rescues it
    r = stats.retention_curve(_retention_prep(b_crash_step=5), "rip-wcm", "u")
    assert r.success.tolist() == pytest.approx([100 / 3, 200 / 3, 200 / 3, 200 / 3, 200 / 3, 100])
    assert r.r_auc == pytest.approx(100 * 47 / 72)
    # the expert fails A's scene: handing A over (thresholds 2 and below) costs its success
    r2 = stats.retention_curve(_retention_prep(expert_fails_on_a=True), "rip-wcm", "u")
    assert r2.success.tolist() == pytest.approx([100 / 3, 200 / 3, 100, 200 / 3, 200 / 3, 200 / 3])
    assert r2.expert == pytest.approx(200 / 3)


def test_retention_table_informative_score_beats_random():
    prep = _detection_run()  # rip-wcm's u rises before infractions (the collision episodes fail)
    t, curves = stats.retention_table(prep, n_boot=50, seed=0, n_random=10)
    r = t.set_index("method").loc["rip-wcm"]
    assert r["success_own"] == pytest.approx(100 * 4 / 6) and r["expert"].startswith("autopilot (missing")  # no autopilot run
    assert r["r_auc"] > r["r_auc_random"] and curves[("rip-wcm", "u")].share[-1] == 1.0
    assert stats.retention_table(prep, n_boot=50, seed=0, n_random=10)[0].equals(t)  # seeded


# ----------------------------------------------------------------------------- schema, summary


def _detection_steps(prep):
    """The steps table of ``_detection_run`` rebuilt, with its u values."""
    st = pd.concat(
        [steps(r.task, r.method, r.trial, 100, infractions={99 + 20 * r.trial: "collision" if r.trial == 0 else "lane_invasion"}) for r in prep.episodes.itertuples()],
        ignore_index=True,
    )
    st.loc[st["decision"].to_numpy(), "u"] = prep.decisions.sort_values(["ep", "t"])["u"].to_numpy()
    return st


def test_error_retention_equals_its_definition():
    """Offline retention: at fraction f, the mean error of the round(f n) (at least one)
    scenes of lowest uncertainty, ties in input order."""
    rng = np.random.default_rng(4)
    u, err = rng.integers(0, 10, 37).astype(float), rng.random(37)
    f, curve = stats.error_retention_curve(u, err)
    assert len(f) == 50 and f[0] == pytest.approx(0.02) and f[-1] == 1.0
    order = sorted(range(37), key=lambda i: (u[i], i))
    for fk, ck in zip(f, curve):
        k = max(int(round(fk * 37)), 1)
        assert ck == pytest.approx(np.mean(err[order[:k]]), abs=1e-12)
    assert curve[-1] == pytest.approx(err.mean())
    # the oracle (ordered by the error itself) keeps the smallest errors first: the lowest area
    assert stats.error_r_auc(err, err) < stats.error_r_auc(u, err) and stats.error_r_auc(-err, err) > stats.error_r_auc(u, err)
    assert stats.error_r_auc(u, err) == pytest.approx(np.trapezoid(curve, f) / (f[-1] - f[0]))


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
    table = episodes(rows).assign(duration_s=20.0)
    rec = stats.recovery_table(table, n_boot=200).set_index(["family", "method"])
    assert rec.loc[("all", "rip-wcm"), "pairs"] == 3 and rec.loc[("all", "rip-wcm"), "recovery"] == pytest.approx(200 / 3)
    assert rec.loc[("all", "dim"), "recovery"] == 0.0  # oblivious by construction
    assert rec.loc[("Hills", "cil"), "recovery"] == 50.0 and rec.loc[("Roundabouts", "rip-wcm"), "recovery"] == 100.0
    assert stats.recovery_table(table, reference="rip-bcm").empty  # reference not run


def test_renamed_columns_and_list_infractions_give_the_same_numbers():
    prep = _detection_run()
    base = stats.detection_tables(prep, 4.0, n_boot=30)
    eps = prep.episodes.assign(status="ok", distance_m=prep.episodes["km"] * 1000)
    st = _detection_steps(prep)
    assert stats.detection_tables(stats.prepare(eps, st, scores=["u"]), 4.0, n_boot=30)["pooled"].equals(base["pooled"])
    # other column names (one Schema) and infractions as comma-joined strings (as older step tables hold them)
    schema = stats.Schema(task="task_id", trial="trial_k", success="ok", status="state", ok="done", step="step", time="t", step_infractions="events")
    eps2 = eps.assign(status="done").rename(columns={"task": "task_id", "trial": "trial_k", "success": "ok", "status": "state"})
    st2 = st.rename(columns={"task": "task_id", "trial": "trial_k", "frame_index": "step", "timestamp": "t", "infractions": "events"})
    st2["events"] = [",".join(c) for c in st2["events"]]
    prep2 = stats.prepare(eps2, st2, scores=["u"], schema=schema)
    for name, table in stats.detection_tables(prep2, 4.0, n_boot=30).items():
        pd.testing.assert_frame_equal(table, base[name])


def test_new_score_columns_by_name():
    prep = _detection_run()
    st = _detection_steps(prep)
    st["plan_spread_m"] = np.where(st["decision"], -st["timestamp"], np.nan)  # a score item 2 might add
    eps = prep.episodes.assign(status="ok", distance_m=100.0)
    p2 = stats.prepare(eps, st, scores=["u", "plan_spread_m"])
    assert p2.scores == ["u", "plan_spread_m"] and stats.score_label("plan_spread_m") == "plan_spread_m"
    assert set(stats.detection_tables(p2, 4.0, n_boot=10)["pooled"]["score"]) == {"u", "plan_spread_m"}
    with pytest.raises(KeyError, match="no column 'nope'"):
        stats.prepare(eps, st, scores=["nope"])
    assert stats.prepare(eps, st).scores == ["u", "nll"]  # the known scores the table can give


def test_jsonable_turns_nan_into_null():
    import json

    t = pd.DataFrame({"a": [1.0, np.nan], "b": [np.int64(2), np.int64(3)], "c": [np.inf, 0.5]})
    out = json.loads(json.dumps(stats.to_jsonable({"t": t, "x": np.float32(0.25), "v": np.arange(2)})))
    assert out == {"t": [{"a": 1.0, "b": 2, "c": None}, {"a": None, "b": 3, "c": 0.5}], "x": 0.25, "v": [0, 1]}


# ----------------------------------------------------------------------------- 6. objective diagnostics


def test_objective_table_shares_by_hand():
    """Who decides: shares over the decisions (not the episodes), unknown (null) decisions
    left out, methods without the columns (the autopilot) left out, medians of the terms."""
    rows, st = [], []
    for i, (dis, goal) in enumerate((([1, 1, 0, 0], [1, 0, 0, 0]), ([1, 0, 0, None], [0, 0, 0, 0]))):
        task = f"Roundabouts{i}-v0"
        rows += [{"task": task, "method": m, "trial": 0, "success": True} for m in ("rip-wcm", "autopilot")]
        s = steps(task, "rip-wcm", 0, 4)
        dec = s["decision"].to_numpy()
        col = np.full(len(s), None, dtype=object)
        col[dec] = [None if v is None else bool(v) for v in dis]
        s["op_disagree"] = col
        col = np.full(len(s), None, dtype=object)
        col[dec] = [bool(v) for v in goal]
        s["goal_argmax_is_choice"] = col
        s["goal_term"] = np.where(dec, -1.0 - i, np.nan)
        s["prior_term"] = np.where(dec, 5.0 + i, np.nan)
        st += [s, steps(task, "autopilot", 0, 4).assign(u=np.nan)]
    prep = stats.prepare(episodes(rows), pd.concat(st, ignore_index=True), scores=[])
    t = stats.objective_table(prep, pd.concat(st, ignore_index=True), n_boot=200)
    assert list(t["method"]) == ["rip-wcm"]
    r = t.iloc[0]
    assert r["tasks"] == 2 and r["decisions"] == 8
    assert r["op_disagree"] == pytest.approx(3 / 7)  # 3 of the 7 known decisions
    assert r["goal_argmax_is_choice"] == pytest.approx(1 / 8)
    assert r["op_disagree_se"] > 0  # the two tasks differ (2/4 against 1/3)
    assert r["goal_term_median"] == pytest.approx(-1.5) and r["prior_term_median"] == pytest.approx(5.5)
    # a run without the columns (an older run): an empty table, no error
    assert stats.objective_table(prep, pd.concat(st, ignore_index=True).drop(columns=["op_disagree", "goal_argmax_is_choice"])).empty


# ----------------------------------------------------------------------------- rip report on a small run


def _write_run(folder):
    """A hand-made run folder: AbnormalTurns (3 tasks) and Roundabouts (2) x dim, rip-wcm,
    autopilot x 4 trials. AbnormalTurns: dim succeeds on tasks 0 and 1 only (all trials),
    rip-wcm also on trial 0 of task 2; Roundabouts: both succeed on trials 0-1. Failures
    are collisions at t = 8.0 s, and rip-wcm's u is high in the 4 s before them."""
    rows, st = [], []
    for fam, n_tasks in (("AbnormalTurns", 3), ("Roundabouts", 2)):
        for i in range(n_tasks):
            task = f"{fam}{i}-v0"
            for k in range(4):
                for m in ("dim", "rip-wcm", "autopilot"):
                    if m == "autopilot":
                        ok = True
                    elif fam == "AbnormalTurns":
                        ok = i < 2 or (m == "rip-wcm" and k == 0)
                    else:
                        ok = k < 2
                    n_dec = 100 if ok else 40
                    u = np.full(n_dec, 0.2 + 0.01 * k)
                    if not ok and m == "rip-wcm":
                        u[21:40] = 3.0
                    s = steps(task, m, k, n_dec, infractions=None if ok else {79: "collision"}, u=u)
                    if m == "autopilot":
                        s = s.assign(u=np.nan, loglik_chosen=None)
                    st.append(s)
                    rows.append({"task": task, "family": fam, "method": m, "trial": k, "success": ok, "infractions": 0 if ok else 1,
                                 "distance_m": 200.0 if ok else 80.0, "duration_s": n_dec * 0.2, "collision": 0 if ok else 1, "wall_s": 1.0, "cpu_s": 1.0, "plan_ms_mean": 5.0})  # fmt: skip
    folder.mkdir()
    episodes(rows).to_parquet(folder / "episodes.parquet")
    pd.concat(st, ignore_index=True).to_parquet(folder / "steps.parquet")
    return folder


def test_rip_report_on_a_small_run_writes_every_table_and_summary(tmp_path):
    import json

    from rip_core.cli import main as rip_main

    run = _write_run(tmp_path / "run")
    assert rip_main(["report", str(run), "--n-boot", "300"]) == 0
    rep = run / "report"
    summary = json.loads((rep / "summary.json").read_text())
    md = (rep / "report.md").read_text()
    fam = {(r["family"], r["method"]): r for r in summary["family"]}
    # AbnormalTurns: dim 8 of 12, rip-wcm 9 of 12; the tasks differ, so the clustered SE is wider
    assert fam[("AbnormalTurns", "dim")]["success"] == pytest.approx(200 / 3) and fam[("AbnormalTurns", "rip-wcm")]["success"] == pytest.approx(75)
    assert fam[("AbnormalTurns", "dim")]["success_se"] > 1.5 * fam[("AbnormalTurns", "dim")]["success_se_episode"]
    assert fam[("AbnormalTurns", "dim")]["tasks"] == 3 and fam[("AbnormalTurns", "dim")]["failed"] == 0
    # every Table carnovel cell is the summary's number
    for (f, m), r in fam.items():
        if f == "AbnormalTurns" and m != "autopilot":
            row = next(ln for ln in md.split("## Table carnovel")[1].splitlines() if ln.startswith(f"| {'DIM' if m == 'dim' else 'RIP-WCM (ours)'} |"))
            assert f"{r['success']:.2f} ± {r['success_se']:.2f}" in row and f"{r['infra_km']:.2f} ± {r['infra_km_se']:.2f}" in row
    # paired: rip-wcm - dim = +1 scene of 12 on AbnormalTurns (task 2 better, two tied: sign p = 1), 0 on Roundabouts
    paired = {(r["family"], r["method"], r["reference"]): r for r in summary["paired"]}
    at = paired[("AbnormalTurns", "rip-wcm", "dim")]
    assert at["success_diff"] == pytest.approx(100 / 12) and (at["tasks_better"], at["tasks_worse"], at["tasks_tied"]) == (1, 0, 2) and at["sign_p"] == 1.0
    assert paired[("Roundabouts", "rip-wcm", "dim")]["success_diff"] == 0 and paired[("Roundabouts", "rip-wcm", "dim")]["sign_p"] is None
    assert f"| AbnormalTurns | RIP-WCM − DIM | 3 | 12 | {at['success_diff']:.1f} ± {at['success_diff_se']:.1f} | 1/0/2 | 1.000 |" in md
    # detection: one positive window per collision (rip-wcm: 3 + 4 failures), u catches every one
    det = {(r["method"], r["score"]): r for r in summary["detection"]["pooled"]}
    assert det[("rip-wcm", "u")]["positives"] == 7 and det[("rip-wcm", "u")]["auroc"] == 1.0
    assert det[("dim", "u")]["auroc"] < 1.0
    assert {(r["method"], r["kind"]) for r in summary["detection"]["by_kind"]} >= {("rip-wcm", "collision")}
    crash = {(r["method"], r["score"]): r for r in summary["crash_window"]}
    assert crash[("rip-wcm", "u")]["crashes"] == 7 and crash[("rip-wcm", "u")]["median_crash"] == 3.0
    # retention: handing over rip-wcm's uncertain decisions rescues its failures (the autopilot succeeds everywhere)
    ret = {(r["method"], r["score"]): r for r in summary["retention"]}
    assert ret[("rip-wcm", "u")]["r_auc"] > ret[("rip-wcm", "u")]["r_auc_random"] and ret[("rip-wcm", "u")]["expert"] == "autopilot"
    curve = next(c for c in summary["retention_curves"] if (c["method"], c["score"]) == ("rip-wcm", "u"))
    assert curve["success"][0] == pytest.approx(ret[("rip-wcm", "u")]["success_own"]) and curve["success"][-1] == 100.0
    for name in ("paired.csv", "detection_within_task.csv", "detection_by_kind.csv", "retention.csv", "cost.csv"):
        assert (rep / name).stat().st_size > 0, name
    for name in ("detection.png", "retention.png", "success_heatmap.png"):
        assert (rep / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    for needle in ("## Paired differences", "### By infraction kind", "### Crash analysis over the 4-s window", "## Retention", "labels are swapped"):
        assert needle in md, needle


def test_vectorised_bootstrap_matches_the_replicates_it_stands_for():
    rng = np.random.default_rng(5)
    s = rng.integers(0, 8, 60).astype(float)  # ties
    y = rng.random(60) < 0.3
    W = rng.integers(0, 3, size=(25, 60))
    W[0] = 1
    wa, wp = stats.weighted_auroc(s, y, W), stats.weighted_average_precision(s, y, W)
    for b in range(25):
        idx = np.repeat(np.arange(60), W[b])
        assert wa[b] == pytest.approx(stats.auroc(s[idx], y[idx]), abs=1e-12)
        assert wp[b] == pytest.approx(stats.average_precision(s[idx], y[idx]), abs=1e-12)
    # the ratio fast path and the generic bootstrap draw the same replicates
    tasks = [[np.array([i * 5 + j]) for j in range(5)] for i in range(4)]
    x, km = rng.poisson(2.0, 20).astype(float), rng.uniform(0.1, 1.0, 20)
    fast = stats.cluster_ratio_se(tasks, x, km, n_boot=300, seed=2)
    slow = stats.cluster_bootstrap(tasks, lambda i: x[i].sum() / km[i].sum(), n_boot=300, seed=2)
    assert fast == pytest.approx(slow, rel=1e-9)
    # two-row units (a pair's episodes) move together
    pairs = [[np.array([2 * (i * 3 + j), 2 * (i * 3 + j) + 1]) for j in range(3)] for i in range(3)]
    v = np.tile([1.0, -1.0], 9)  # each unit sums to 0: every replicate's sum is 0
    assert stats.cluster_bootstrap(pairs, lambda i: v[i].sum(), n_boot=200) == 0.0
    C = stats.bootstrap_counts(pairs, n_boot=100, seed=0)
    assert C.shape == (100, 9) and (C.sum(axis=1) == 9).all()


def test_vectorised_retention_bootstrap_matches_the_curve():
    prep = _detection_run()
    ex, _ = stats.expert_outcomes(prep)
    recs = stats._retention_records(prep, "rip-wcm", "u", ex)
    C = np.random.default_rng(0).integers(0, 3, size=(20, len(recs)))
    C[0] = 1
    fast = stats._r_auc_replicates(recs, C)
    for b in range(20):
        idx = np.repeat(np.arange(len(recs)), C[b])
        assert fast[b] == pytest.approx(stats._curve_from_records(recs, idx).r_auc, abs=1e-9)
    assert fast[0] == pytest.approx(stats.retention_curve(prep, "rip-wcm", "u").r_auc)


def test_failed_runs_and_seed_mismatches_are_left_out():
    rows = [
        {"task": "Hills0-v0", "family": "Hills", "method": "dim", "trial": 0, "seed": 11, "success": True, "infractions": 0, "distance_m": 200.0},
        {"task": "Hills0-v0", "family": "Hills", "method": "dim", "trial": 1, "seed": 12, "success": False, "infractions": 2, "distance_m": 50.0},
        {"task": "Hills0-v0", "family": "Hills", "method": "dim", "trial": 2, "seed": 13, "status": "failed", "error": "boom", "success": False, "infractions": None, "distance_m": None},
        {"task": "Hills0-v0", "family": "Hills", "method": "rip-wcm", "trial": 0, "seed": 11, "success": True, "infractions": 0, "distance_m": 300.0},
        {"task": "Hills0-v0", "family": "Hills", "method": "rip-wcm", "trial": 1, "seed": 99, "success": True, "infractions": 0, "distance_m": 300.0},
        {"task": "Hills0-v0", "family": "Hills", "method": "rip-wcm", "trial": 2, "seed": 13, "success": True, "infractions": 0, "distance_m": 300.0},
    ]
    prep = stats.prepare(episodes(rows), pd.DataFrame(columns=EMPTY_STEPS), scores=[])
    t = stats.family_table(prep, n_boot=200).set_index("method")
    assert (t.loc["dim", "n"], t.loc["dim", "success"], t.loc["dim", "infra_km"]) == (2, 50.0, pytest.approx(2 / 0.25))
    # pairs: trial 0 only (trial 1 has two seeds, trial 2 a failed dim run)
    p = stats.paired_differences(prep, n_boot=200).iloc[0]
    assert (p["pairs"], p["unpaired"], p["success_diff"]) == (1, 1, 0.0)
