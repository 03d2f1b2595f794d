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
# The functions below read the benchmark's stored tables (``rip_core.bench.runner``):
#   episodes: one row per (task, method, trial): family, status ("ok" | "failed"), success,
#             infractions, infractions_per_km, distance_m, collision, offroad, ...
#   steps:    one row per control step, the one step schema (``rip_core.loop.schema``):
#             task, method, trial, frame_index, timestamp, decision, infractions (a list of
#             kinds), u, loglik_chosen [K], score_chosen, query, intervention_start, ...
# Everything a report prints is recomputed from these two tables.

CRASH_KINDS = ("collision", "offroad")  # the terminal infractions ("crashes")
EPISODE_KEY = ["task", "method", "trial"]


def _fast_auroc(s: np.ndarray, y: np.ndarray) -> float:
    """``auroc`` without the Python tie loop (average ranks by ``np.unique``)."""
    n_pos = int(y.sum())
    n_neg = len(y) - n_pos
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    _, inv, counts = np.unique(s, return_inverse=True, return_counts=True)
    upper = np.cumsum(counts)  # rank of the last member of each tie group
    avg = upper - (counts - 1) / 2.0  # average rank of each group
    return float((avg[inv][y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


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


def family_table(episodes, n_boot: int = 1000, seed: int = 0, by: str = "family"):
    """The paper's Table carnovel / Appendix B cells: one row per (``by``, method).

    Columns: ``n`` (finished episodes), ``failed`` (crashed runs, left out of the metrics),
    ``success`` (%) and ``success_se``; ``infra_km`` = total infractions / total km driven
    and ``infra_km_se``; ``distance`` (mean metres driven) and ``distance_se``. Standard
    errors by bootstrap over the episodes of the cell, seeded."""
    import pandas as pd

    rows = []
    for (key, method), g in episodes.groupby([by, "method"], sort=False):
        ok = _ok(g)
        succ = ok["success"].to_numpy(dtype=float) * 100.0
        inf = ok["infractions"].to_numpy(dtype=float)
        km = ok["distance_m"].to_numpy(dtype=float) / 1000.0
        dist = ok["distance_m"].to_numpy(dtype=float)
        rows.append(
            {
                by: key,
                "method": method,
                "n": len(ok),
                "failed": int(len(g) - len(ok)),
                "success": float(succ.mean()) if len(ok) else float("nan"),
                "success_se": bootstrap_se(succ, n_boot, seed),
                "infra_km": float(inf.sum() / km.sum()) if km.sum() > 0 else (0.0 if len(ok) else float("nan")),
                "infra_km_se": bootstrap_ratio_se(inf, km, n_boot, seed),
                "distance": float(dist.mean()) if len(ok) else float("nan"),
                "distance_se": bootstrap_se(dist, n_boot, seed),
            }
        )
    return pd.DataFrame(rows, columns=[by, "method", "n", "failed", "success", "success_se", "infra_km", "infra_km_se", "distance", "distance_se"])


def _kinds(cell) -> list[str]:
    """A step's infraction kinds (a list; a comma-joined string in tables written before
    the one step schema)."""
    if cell is None:
        return []
    if isinstance(cell, str):
        return [k for k in cell.split(",") if k]
    return [str(k) for k in cell]


def decision_labels(episodes, steps, horizon_s: float = 4.0):
    """The decision steps of finished episodes with their labels (one row each).

    ``infraction_ahead``: an infraction at this step or at any step ending within
    ``horizon_s`` after it (the paper's 4 s window); ``crash_ahead``: the same for a
    collision or leaving the road. ``nll0`` = -loglik_chosen[0] (DIM's negative
    log-likelihood of its plan; member 0 is DIM's model). Decisions of episodes cut
    short by ``--max-seconds`` (``truncated``) whose window runs past the cut are
    dropped: what happened next was not observed."""
    import pandas as pd

    ok = _ok(episodes)[EPISODE_KEY + ["truncated", "duration_s"]]
    st = steps.merge(ok, on=EPISODE_KEY, how="inner")
    out = []
    for _, g in st.groupby(EPISODE_KEY, sort=False):
        g = g.sort_values("frame_index")
        t = g["timestamp"].to_numpy(dtype=float)
        kinds = [_kinds(c) for c in g["infractions"]]
        inf_t = np.array([ti for ti, k in zip(t, kinds) if k])
        crash_t = np.array([ti for ti, k in zip(t, kinds) if any(x in CRASH_KINDS for x in k)])
        dec = g[g["decision"].to_numpy(dtype=bool)].copy()
        td = dec["timestamp"].to_numpy(dtype=float)

        def ahead(times):
            if len(times) == 0:
                return np.zeros(len(td), dtype=bool)
            return ((times[None, :] >= td[:, None] - 1e-9) & (times[None, :] <= td[:, None] + horizon_s + 1e-9)).any(axis=1)

        dec["infraction_ahead"] = ahead(inf_t)
        dec["crash_ahead"] = ahead(crash_t)
        if bool(g["truncated"].iloc[0]):
            end = float(t[-1])
            dec = dec[(td + horizon_s <= end + 1e-9) | dec["infraction_ahead"].to_numpy()]
        out.append(dec)
    cols = list(steps.columns) + ["infraction_ahead", "crash_ahead", "nll0"]
    if not out:
        return pd.DataFrame(columns=cols)
    d = pd.concat(out, ignore_index=True)
    d["nll0"] = [(-float(np.asarray(v)[0]) if v is not None and len(np.asarray(v)) else float("nan")) for v in d["loglik_chosen"]]
    return d[cols]


#: uncertainty scores a method's decisions can be ranked by
DETECTION_SCORES = {"u": "variance u(y*) = Var_k log q_k(y*|x)", "nll": "DIM's NLL -log q_1(y*|x)"}


def _score_column(d, score: str) -> np.ndarray:
    return d["u" if score == "u" else "nll0"].to_numpy(dtype=float)


def detection_table(episodes, steps, horizon_s: float = 4.0, n_boot: int = 200, seed: int = 0, methods=None, labels=None):
    """Detection score: how well an uncertainty at decision time t ranks the decisions
    followed by an infraction within ``horizon_s`` (AUROC, AUPRC and its base rate, the
    positives' share), per method and score (``u`` for every method with a likelihood,
    also ``nll`` for ``dim``). Errors by cluster bootstrap over episodes (seeded)."""
    import pandas as pd

    d = decision_labels(episodes, steps, horizon_s)
    rows = []
    for method, g in d.groupby("method", sort=False):
        if methods is not None and method not in methods:
            continue
        if g["u"].isna().all() or method in ("cil", "autopilot"):
            continue  # no likelihood, no uncertainty
        for score in ("u", "nll") if method == "dim" else ("u",):
            s = _score_column(g, score)
            y = g["infraction_ahead"].to_numpy(dtype=bool)
            keep = np.isfinite(s)
            s, y = s[keep], y[keep]
            ep = g[keep].groupby(EPISODE_KEY, sort=False).indices
            groups = [np.asarray(v) for v in ep.values()]
            rows.append(
                {
                    "method": method,
                    "score": score,
                    "decisions": int(len(y)),
                    "positives": int(y.sum()),
                    "base_rate": float(y.mean()) if len(y) else float("nan"),
                    "auroc": _fast_auroc(s, y),
                    "auroc_se": cluster_bootstrap_se(groups, lambda i: _fast_auroc(s[i], y[i]), n_boot, seed),
                    "auprc": auprc(s, y),
                    "auprc_se": cluster_bootstrap_se(groups, lambda i: auprc(s[i], y[i]), n_boot, seed),
                }
            )
    return pd.DataFrame(rows, columns=["method", "score", "decisions", "positives", "base_rate", "auroc", "auroc_se", "auprc", "auprc_se"])


def crash_analysis(episodes, steps, method: str, score: str = "u", horizon_s: float = 4.0, labels=None) -> dict:
    """The paper's Figure detection for one method: the uncertainty ``horizon_s`` before
    each crash (the last decision at or before t_crash - horizon_s) against the rest
    (every decision with no infraction in its window).

    Returns ``crash`` [C] and ``rest`` [R] scores, ``auroc`` (crash vs rest), the medians,
    and ``early``: crashes less than ``horizon_s`` into their episode (no decision that
    far back; left out). ``labels``: a precomputed ``decision_labels``."""
    d = decision_labels(episodes, steps, horizon_s) if labels is None else labels
    d = d[d["method"] == method]
    st = steps[steps["method"] == method].merge(_ok(episodes)[EPISODE_KEY], on=EPISODE_KEY, how="inner")
    crash_scores, early = [], 0
    by_ep = {k: g for k, g in d.groupby(EPISODE_KEY, sort=False)}
    for key, g in st.groupby(EPISODE_KEY, sort=False):
        crashes = [float(t) for t, c in zip(g["timestamp"], g["infractions"]) if any(k in CRASH_KINDS for k in _kinds(c))]
        dec = by_ep.get(key)
        for tc in crashes:
            before = dec[dec["timestamp"].to_numpy(dtype=float) <= tc - horizon_s + 1e-9] if dec is not None else None
            if before is None or before.empty:
                early += 1
                continue
            crash_scores.append(float(_score_column(before.iloc[[-1]], score)[0]))
    rest = _score_column(d[~d["infraction_ahead"].to_numpy(dtype=bool)], score)
    rest = rest[np.isfinite(rest)]
    crash = np.array(crash_scores, dtype=float)
    crash = crash[np.isfinite(crash)]
    y = np.r_[np.ones(len(crash), bool), np.zeros(len(rest), bool)]
    return {
        "method": method,
        "score": score,
        "crash": crash,
        "rest": rest,
        "crashes": int(len(crash)),
        "early": int(early),
        "auroc": _fast_auroc(np.r_[crash, rest], y),
        "median_crash": float(np.median(crash)) if len(crash) else float("nan"),
        "median_rest": float(np.median(rest)) if len(rest) else float("nan"),
    }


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
