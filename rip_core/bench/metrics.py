"""Metrics shared by the offline evaluation and the benchmark (numpy only).

AUROC/AUPRC by ranks (no scikit-learn dependency), bootstrap standard errors,
displacement errors, and Shifts-style retention curves.
"""

from __future__ import annotations

import numpy as np


def auroc(scores, labels) -> float:
    """Area under the ROC curve: P(score of a positive > score of a negative),
    ties counted half (Mann-Whitney U). ``labels`` 1 = positive. NaN if a class is empty."""
    s = np.asarray(scores, dtype=float)
    y = np.asarray(labels).astype(bool)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s), dtype=float)
    sorted_s = s[order]
    # average ranks for ties
    i = 0
    r = np.arange(1, len(s) + 1, dtype=float)
    while i < len(s):
        j = i
        while j + 1 < len(s) and sorted_s[j + 1] == sorted_s[i]:
            j += 1
        r[i : j + 1] = (i + j + 2) / 2.0
        i = j + 1
    ranks[order] = r
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def auprc(scores, labels) -> float:
    """Average precision (area under the precision-recall curve, step-wise)."""
    s = np.asarray(scores, dtype=float)
    y = np.asarray(labels).astype(bool)
    if y.sum() == 0:
        return float("nan")
    order = np.argsort(-s, kind="mergesort")
    yt = y[order]
    tp = np.cumsum(yt)
    precision = tp / np.arange(1, len(yt) + 1)
    return float(np.sum(precision[yt]) / y.sum())


def bootstrap_se(values, n_boot: int = 1000, seed: int = 0, stat=np.mean) -> float:
    """Standard error of ``stat`` by bootstrap resampling (as in the paper's tables)."""
    v = np.asarray(values, dtype=float)
    if len(v) < 2:
        return 0.0
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(v), size=(n_boot, len(v)))
    return float(np.std(stat(v[idx], axis=1), ddof=1))


def ade(plans, truth) -> np.ndarray:
    """Average displacement error: ``plans [..., T, 2]`` vs ``truth [T, 2]`` -> ``[...]``."""
    return np.linalg.norm(np.asarray(plans) - np.asarray(truth), axis=-1).mean(axis=-1)


def fde(plans, truth) -> np.ndarray:
    """Final displacement error -> ``[...]``."""
    return np.linalg.norm(np.asarray(plans)[..., -1, :] - np.asarray(truth)[..., -1, :], axis=-1)


def retention_curve(uncertainty, error, fractions=None) -> tuple[np.ndarray, np.ndarray]:
    """Shifts-style retention: keep the ``f`` most certain scenes (lowest uncertainty)
    and report their mean error, for each retention fraction ``f`` -> (fractions, errors)."""
    u = np.asarray(uncertainty, dtype=float)
    e = np.asarray(error, dtype=float)
    if fractions is None:
        fractions = np.linspace(0.02, 1.0, 50)
    order = np.argsort(u, kind="mergesort")
    cum = np.cumsum(e[order])
    n = len(e)
    keep = np.maximum(np.round(np.asarray(fractions) * n).astype(int), 1)
    return np.asarray(fractions), cum[keep - 1] / keep


def r_auc(uncertainty, error, fractions=None) -> float:
    """Area under the retention curve (lower is better), on the fraction grid."""
    f, err = retention_curve(uncertainty, error, fractions)
    return float(np.trapezoid(err, f) / (f[-1] - f[0])) if len(f) > 1 else float(err[0])


# ----------------------------------------------------------------------------- benchmark tables
#
# The function below reads the benchmark's stored tables (``rip_core.bench.runner``); the
# family, detection and crash tables are ``rip_core.bench.stats``:
#   episodes: one row per (task, method, trial): family, status ("ok" | "failed"), success,
#             infractions, infractions_per_km, distance_m, collision, offroad, ...
#   steps:    one row per control step, the one step schema (``rip_core.loop.schema``):
#             task, method, trial, frame_index, timestamp, decision, infractions (a list of
#             kinds), u, loglik_chosen [K], score_chosen, query, intervention_start, ...
# Everything a report prints is recomputed from these two tables.



def roc_curve(scores, labels) -> tuple[np.ndarray, np.ndarray]:
    """(false positive rate, true positive rate) at every distinct threshold, from the
    highest score down, starting at (0, 0); empty arrays if a class is empty."""
    s = np.asarray(scores, dtype=float)
    y = np.asarray(labels).astype(bool)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return np.zeros(0), np.zeros(0)
    order = np.argsort(-s, kind="mergesort")
    s, y = s[order], y[order]
    last = np.r_[np.nonzero(np.diff(s))[0], len(s) - 1]  # last index of each threshold
    tp = np.cumsum(y)[last]
    fp = (last + 1) - tp
    return np.r_[0.0, fp / n_neg], np.r_[0.0, tp / n_pos]


def bootstrap_ratio_se(numerator, denominator, n_boot: int = 1000, seed: int = 0) -> float:
    """Bootstrap s.e. of ``sum(numerator) / sum(denominator)`` resampling the rows
    (e.g. infractions per km over episodes: the total infractions over the total km)."""
    a = np.asarray(numerator, dtype=float)
    b = np.asarray(denominator, dtype=float)
    if len(a) < 2:
        return 0.0
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(a), size=(n_boot, len(a)))
    den = b[idx].sum(axis=1)
    ratio = np.where(den > 0, a[idx].sum(axis=1) / np.where(den > 0, den, 1.0), 0.0)
    return float(np.std(ratio, ddof=1))


def cluster_bootstrap_se(groups, stat, n_boot: int = 200, seed: int = 0) -> float:
    """Bootstrap s.e. of ``stat(rows)`` resampling whole clusters with replacement.

    ``groups``: a list of index arrays (the rows of each cluster, e.g. the decision steps
    of one episode, which are correlated); ``stat(idx) -> float`` on the concatenated row
    indices of a resample. Resamples where ``stat`` is NaN (a class went missing) are
    dropped; NaN when fewer than two remain."""
    if len(groups) < 2:
        return float("nan")
    rng = np.random.default_rng(seed)
    vals = []
    for _ in range(n_boot):
        pick = rng.integers(0, len(groups), size=len(groups))
        v = stat(np.concatenate([groups[i] for i in pick]))
        if np.isfinite(v):
            vals.append(v)
    return float(np.std(vals, ddof=1)) if len(vals) >= 2 else float("nan")


def _ok(episodes):
    return episodes[episodes["status"] == "ok"]


def recovery_table(episodes, reference: str = "dim", n_boot: int = 1000, seed: int = 0, by: str = "family"):
    """Recovery score: among the (task, trial) pairs where ``reference`` (the
    uncertainty-unaware DIM) finished without success, the share (%) each method
    completes, per ``by`` group and ``all``; bootstrap s.e. over those pairs.
    Empty when the reference was not run."""
    import pandas as pd

    cols = [by, "method", "pairs", "recovered", "recovery", "recovery_se"]
    ok = _ok(episodes)
    ref = ok[(ok["method"] == reference) & (~ok["success"].astype(bool))][["task", "trial"]]
    if ref.empty:
        return pd.DataFrame(columns=cols)
    sub = ok.merge(ref, on=["task", "trial"], how="inner")
    rows = []
    for key, g0 in list(sub.groupby(by, sort=False)) + [("all", sub)]:
        for method, g in g0.groupby("method", sort=False):
            s = g["success"].to_numpy(dtype=float) * 100.0
            rows.append({by: key, "method": method, "pairs": len(g), "recovered": int(g["success"].sum()), "recovery": float(s.mean()), "recovery_se": bootstrap_se(s, n_boot, seed)})
    return pd.DataFrame(rows, columns=cols)
