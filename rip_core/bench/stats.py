"""The project's statistics, in one module (numpy + pandas, no plotting): for ``rip
report``, task-clustered errors, paired differences, window-maximum detection, the crash
window, closed-loop retention and the recovery score; for ``rip eval-offline``,
displacement errors and the retention of error by uncertainty; under both, one AUROC,
one average precision and the bootstraps.

Every function is pure and seeded: the same tables and the same ``seed`` give the same
numbers. They read the benchmark's two stored tables (``rip_core.bench.runner``) through
:func:`prepare`, the one place that knows their column names (:data:`SCHEMA`); the rest of
the module works on the normalised tables it returns, so a renamed column is one edit.

The unit that varies
--------------------
A CARNOVEL-HE run drives ``trials`` seeded scenes of each task with every method; the
tasks of a family differ far more from each other than the trials of a task do, so the
episodes of a family are not independent draws. Every standard error here is a
*task-clustered two-stage bootstrap* (:func:`cluster_bootstrap`): draw the family's tasks
with replacement, then, inside every drawn task, its units (episodes, or (trial) pairs)
with replacement, and recompute the statistic on the union. The episode-level
bootstrap (all episodes of a family as one pool) is kept beside it as ``*_se_episode``.
With one task the two-stage bootstrap is the episode bootstrap of that task. The second
stage adds the within-task noise once more on top of the spread of the observed task
means, so this SE is conservative (Davison & Hinkley 1997, sec. 3.8); ``within=False``
resamples tasks only.

Scores
------
A *score* is a per-decision number, larger = less sure. :data:`SCORES` names the ones the
report knows (``u``: u(y*) = Var_k log q_k(y*|x); ``nll``: DIM's NLL -log q_1(y*|x), from
member 0 of ``loglik_chosen``). A step-table column of any other name can be passed as a
score too (``prepare(..., scores=["u", "my_column"])``), so new per-decision scores need no
change here; registering them in :data:`SCORES` only gives them a label.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import pandas as pd

from ..names import INFRACTION_KINDS
from ..world.monitor import TERMINAL_KINDS

# ----------------------------------------------------------------------------- schema


@dataclass(frozen=True)
class Schema:
    """The column names of the benchmark's tables that this module reads (one place)."""

    task: str = "task"
    method: str = "method"
    trial: str = "trial"
    family: str = "family"
    # episodes table
    status: str = "status"
    ok: str = "ok"  # the status value of a finished run
    success: str = "success"
    infractions: str = "infractions"  # count per episode
    distance_m: str = "distance_m"
    truncated: str = "truncated"  # cut by --max-seconds before the episode ended
    seed: str = "seed"  # the scene's seed: the same for every method of a (task, trial)
    # steps table (the one step schema, ``rip_core.loop.schema``)
    step: str = "frame_index"
    time: str = "timestamp"  # simulated seconds after the step
    decision: str = "decision"  # bool: a plan was chosen at this step
    step_infractions: str = "infractions"  # kinds new at this step: a list ("a,b" strings also read)
    loglik: str = "loglik_chosen"  # [K] log q_k(y*|x) of the chosen plan

    @property
    def key(self) -> list[str]:
        return [self.task, self.method, self.trial]


SCHEMA = Schema()

#: names of normalised columns used below (the output of :func:`prepare`)
KEY = ["task", "method", "trial"]

#: a baseline run with several checkpoints (training seeds) is one method per
#: checkpoint, ``dim@0``, ``dim@1``, ...: the base name, this separator, its index
SEED_SEP = "@"


def base_method(method: str) -> str:
    """``dim`` for ``dim@1``; a name without a seed index is its own base."""
    return str(method).split(SEED_SEP, 1)[0]


def seed_groups(methods: Iterable[str]) -> dict[str, list[str]]:
    """base -> its seed methods (``{"dim": ["dim@0", "dim@1"]}``), for every base that
    ran under more than one name; in index order."""
    out: dict[str, list[str]] = {}
    for m in dict.fromkeys(methods):
        if SEED_SEP in str(m):
            out.setdefault(base_method(m), []).append(str(m))
    return {b: sorted(ms, key=lambda m: int(m.split(SEED_SEP, 1)[1]) if m.split(SEED_SEP, 1)[1].isdigit() else 10**9) for b, ms in out.items()}


def seed_se(values, missing=np.nan):
    """The seed SE of a baseline over seeds: SD over the seeds' finite values (ddof 1) /
    sqrt(their number); ``missing`` for fewer than two (None values count as missing)."""
    v = np.asarray([x for x in values if x is not None], dtype=float)
    v = v[np.isfinite(v)]
    return float(np.std(v, ddof=1) / np.sqrt(len(v))) if len(v) > 1 else missing


@dataclass(frozen=True)
class Score:
    """A per-decision score: a label for the tables and how to read it from the steps
    table (``column``, or ``derive(decision_rows, schema) -> array`` when it is computed)."""

    label: str
    column: str | None = None
    derive: Callable[[pd.DataFrame, "Schema"], np.ndarray] | None = None
    requires: tuple[str, ...] = ()  # Schema attributes naming the columns ``derive`` reads

    def available(self, steps: pd.DataFrame, schema: "Schema") -> bool:
        if self.column is not None:
            return self.column in steps.columns
        return all(getattr(schema, a) in steps.columns for a in self.requires)


def _member0_nll(steps: pd.DataFrame, schema: Schema = SCHEMA) -> np.ndarray:
    out = np.full(len(steps), np.nan)
    for i, v in enumerate(steps[schema.loglik].to_numpy(dtype=object)):
        if v is not None and not (isinstance(v, float) and np.isnan(v)):
            a = np.asarray(v, dtype=float).ravel()
            if len(a):
                out[i] = -a[0]
    return out


#: the scores the report knows; any other step-table column can be passed by name
SCORES: dict[str, Score] = {
    "u": Score("variance u(y*) = Var_k log q_k(y*|x)", column="u"),
    "nll": Score("DIM's NLL -log q_1(y*|x)", derive=_member0_nll, requires=("loglik",)),
    # scores beyond the paper (rip_core.plan.agent.decision_diagnostics)
    "u_cand_max": Score("max over candidates of Var_k log q_k(y|x)", column="u_cand_max"),
    "u_cand_mean": Score("mean over candidates of Var_k log q_k(y|x)", column="u_cand_mean"),
    "member_spread": Score("spread of the members' best plans [m]", column="member_spread"),
    "dim_nll": Score("NLL of y* under the DIM model -log q_DIM(y*|x)", column="dim_nll"),
}


def score_label(name: str) -> str:
    return SCORES[name].label if name in SCORES else name


# ----------------------------------------------------------------------------- normalised tables


@dataclass
class Prepared:
    """The finished episodes, their decisions and their infraction events, normalised.

    ``episodes``: one row per finished (status ok) episode: task, family, method, trial,
    ``ep`` (row id), success (0/1 float), infractions, km, truncated, ``t_end`` (last step
    time), ``t_fail`` (first terminal infraction time; the episode end for other failures;
    inf for successes), ``decisions``. ``decisions``: ep, t, one column per score.
    ``events``: ep, t, kind (one row per recorded infraction). ``scores``: score names."""

    episodes: pd.DataFrame
    decisions: pd.DataFrame
    events: pd.DataFrame
    scores: list[str] = field(default_factory=list)


def _kinds(cell) -> list[str]:
    """The infraction kinds of one step cell: a comma-joined string or a list/array."""
    if cell is None:
        return []
    if isinstance(cell, str):
        return [k for k in cell.split(",") if k]
    if isinstance(cell, float) and np.isnan(cell):
        return []
    return [str(k) for k in cell if str(k)]


def prepare(episodes: pd.DataFrame, steps: pd.DataFrame, scores: Sequence[str] | None = None, schema: Schema = SCHEMA) -> Prepared:
    """Normalise a run's tables (finished episodes only; failed runs are left out).

    ``scores``: the per-decision scores to carry (default: every name of :data:`SCORES`
    the steps table can give). An unknown name that is not a column raises ``KeyError``."""
    c = schema
    ok = episodes[episodes[c.status] == c.ok]
    eps = pd.DataFrame(
        {
            "task": ok[c.task].astype(str).to_numpy(),
            "family": ok[c.family].astype(str).to_numpy(),
            "method": ok[c.method].astype(str).to_numpy(),
            "trial": ok[c.trial].astype(int).to_numpy(),
            "success": ok[c.success].astype(bool).astype(float).to_numpy(),
            "infractions": ok[c.infractions].astype(float).to_numpy(),
            "km": ok[c.distance_m].astype(float).to_numpy() / 1000.0,
            "truncated": (ok[c.truncated].fillna(False).astype(bool).to_numpy() if c.truncated in ok else np.zeros(len(ok), bool)),
            "seed": (pd.to_numeric(ok[c.seed], errors="coerce").to_numpy(dtype=float) if c.seed in ok else np.full(len(ok), np.nan)),
        }
    )
    eps["ep"] = np.arange(len(eps))
    if scores is None:
        scores = [n for n, s in SCORES.items() if s.available(steps, c)]
    scores = list(scores)
    st = steps.rename(columns={c.task: "task", c.method: "method", c.trial: "trial"})
    st = st.merge(eps[KEY + ["ep"]], on=KEY, how="inner").sort_values(["ep", c.step], kind="mergesort")
    t_end = st.groupby("ep")[c.time].max()
    eps["t_end"] = eps["ep"].map(t_end).fillna(0.0).to_numpy(dtype=float)
    # events
    ev_ep, ev_t, ev_kind = [], [], []
    for e, t, cell in zip(st["ep"].to_numpy(), st[c.time].to_numpy(dtype=float), st[c.step_infractions].to_numpy(dtype=object)):
        for k in _kinds(cell):
            ev_ep.append(e)
            ev_t.append(t)
            ev_kind.append(k)
    events = pd.DataFrame({"ep": np.asarray(ev_ep, dtype=int), "t": np.asarray(ev_t, dtype=float), "kind": np.asarray(ev_kind, dtype=object)})
    term = events[events["kind"].isin(TERMINAL_KINDS)].groupby("ep")["t"].min()
    t_fail = np.where(eps["success"].to_numpy() > 0, np.inf, eps["t_end"].to_numpy())
    first_term = eps["ep"].map(term).to_numpy(dtype=float)
    t_fail = np.where(np.isfinite(first_term) & (eps["success"].to_numpy() == 0), first_term, t_fail)
    eps["t_fail"] = t_fail
    # decisions
    d = st[st[c.decision].fillna(False).astype(bool).to_numpy()]
    dec = pd.DataFrame({"ep": d["ep"].to_numpy(dtype=int), "t": d[c.time].to_numpy(dtype=float)})
    for name in scores:
        s = SCORES.get(name)
        if s is not None and s.derive is not None:
            dec[name] = np.asarray(s.derive(d, schema), dtype=float)
        else:
            col = s.column if s is not None and s.column else name
            if col not in d.columns:
                raise KeyError(f"score {name!r}: no column {col!r} in the steps table")
            dec[name] = pd.to_numeric(d[col], errors="coerce").to_numpy(dtype=float)
    eps["decisions"] = eps["ep"].map(dec.groupby("ep").size()).fillna(0).astype(int).to_numpy()
    return Prepared(eps, dec.reset_index(drop=True), events, scores)


# ----------------------------------------------------------------------------- ranking scores
#
# One AUROC and one average precision, each for a sample repeated ``W[b]`` times for every
# row b of ``W`` at once (the bootstrap's replicates without a loop); the plain statistic
# is the same code with every weight 1. Tied scores are one threshold throughout.


def weighted_auroc(scores, labels, W) -> np.ndarray:
    """Area under the ROC curve, P(score of a positive > score of a negative) with ties
    counted half (the Mann-Whitney U over n_pos n_neg), of the sample repeated ``W[b]``
    times, for every row b of ``W``. NaN where a class has no weight."""
    s = np.asarray(scores, float)
    y = np.asarray(labels).astype(bool)
    W = np.atleast_2d(np.asarray(W, float))
    order = np.argsort(s, kind="mergesort")
    s, y, W = s[order], y[order], W[:, order]
    starts = np.r_[0, np.nonzero(np.diff(s))[0] + 1] if len(s) else np.zeros(0, int)
    if len(s) == 0:
        return np.full(len(W), np.nan)
    P = np.add.reduceat(W * y, starts, axis=1)
    N = np.add.reduceat(W * ~y, starts, axis=1)
    below = np.cumsum(N, axis=1) - N
    tp, tn = P.sum(axis=1), N.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where((tp > 0) & (tn > 0), (P * (below + 0.5 * N)).sum(axis=1) / (tp * tn), np.nan)


def auroc(scores, labels) -> float:
    """Area under the ROC curve (:func:`weighted_auroc` with every weight 1): ``labels``
    1 = positive; NaN if a class is empty."""
    s = np.asarray(scores, dtype=float)
    return float(weighted_auroc(s, labels, np.ones((1, len(s))))[0])


def weighted_average_precision(scores, labels, W) -> np.ndarray:
    """Average precision of the sample repeated ``W[b]`` times, for every row b of ``W``:
    AP = sum over the distinct thresholds, from the highest score down, of (the recall
    gained there) x (the precision at that threshold), tied scores one threshold
    (scikit-learn's ``average_precision_score``). NaN with no positive weight."""
    s = np.asarray(scores, float)
    y = np.asarray(labels).astype(bool)
    W = np.atleast_2d(np.asarray(W, float))
    if len(s) == 0:
        return np.full(len(W), np.nan)
    order = np.argsort(-s, kind="mergesort")
    s, y, W = s[order], y[order], W[:, order]
    starts = np.r_[0, np.nonzero(np.diff(s))[0] + 1]
    P = np.add.reduceat(W * y, starts, axis=1)
    N = np.add.reduceat(W * ~y, starts, axis=1)
    tp = np.cumsum(P, axis=1)
    seen = tp + np.cumsum(N, axis=1)
    total = tp[:, -1]
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(seen > 0, tp / np.where(seen > 0, seen, 1.0), 0.0)
        gain = P / np.where(total > 0, total, 1.0)[:, None]
        return np.where(total > 0, (gain * precision).sum(axis=1), np.nan)


def average_precision(scores, labels) -> float:
    """Average precision (:func:`weighted_average_precision` with every weight 1); NaN
    with no positive."""
    s = np.asarray(scores, dtype=float)
    return float(weighted_average_precision(s, labels, np.ones((1, len(s))))[0])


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


# ----------------------------------------------------------------------------- bootstrap


def bootstrap_se(values, n_boot: int = 1000, seed: int = 0, stat=np.mean) -> float:
    """Standard error of ``stat`` by resampling the values (episodes as one pool, the
    paper's tables; ``*_se_episode`` beside the task-clustered SEs)."""
    v = np.asarray(values, dtype=float)
    if len(v) < 2:
        return 0.0
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(v), size=(n_boot, len(v)))
    return float(np.std(stat(v[idx], axis=1), ddof=1))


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


def bootstrap_counts(tasks: Sequence[Sequence[np.ndarray]], n_boot: int = 1000, seed: int = 0, within: bool = True) -> np.ndarray:
    """The task-clustered two-stage resamples as counts: ``C[b, k]`` = how many times
    unit k (numbered task by task, unit by unit) is in replicate b.

    A replicate draws ``len(tasks)`` tasks with replacement and, if ``within``, each
    drawn task's units with replacement (else every unit of a drawn task once)."""
    sizes = np.array([len(t) for t in tasks], dtype=int)
    T, K = len(sizes), int(sizes.sum())
    rng = np.random.default_rng(seed)
    if T == 0:
        return np.zeros((n_boot, 0), dtype=np.int64)
    start = np.r_[0, np.cumsum(sizes)[:-1]]
    picks = rng.integers(0, T, size=(n_boot, T))
    n = sizes[picks]  # [B, T]
    n_max = int(sizes.max())
    if within:
        j = np.floor(rng.random((n_boot, T, n_max)) * n[..., None]).astype(int)
    else:
        j = np.broadcast_to(np.arange(n_max), (n_boot, T, n_max))
    mask = np.arange(n_max)[None, None, :] < n[..., None]
    unit = np.minimum(start[picks][..., None] + j, K - 1)
    flat = (np.arange(n_boot)[:, None, None] * K + unit)[mask]
    return np.bincount(flat, minlength=n_boot * K).reshape(n_boot, K)


def _layout(tasks: Sequence[Sequence[np.ndarray]]):
    """(rows of every unit concatenated, each unit's length) in ``bootstrap_counts`` order."""
    units = [np.asarray(u, dtype=int).ravel() for t in tasks for u in t]
    return (np.concatenate(units) if units else np.zeros(0, int)), np.array([len(u) for u in units], dtype=int)


def _se(vals: np.ndarray) -> float:
    vals = np.asarray(vals, dtype=float)
    vals = vals[np.isfinite(vals)]
    return float(np.std(vals, ddof=1)) if len(vals) >= 2 else float("nan")


def cluster_bootstrap(tasks: Sequence[Sequence[np.ndarray]], stat: Callable[[np.ndarray], float], n_boot: int = 1000, seed: int = 0, within: bool = True) -> float:
    """Task-clustered two-stage bootstrap standard error of ``stat``.

    ``tasks[i]``: the units of task i, each an index array of the rows it owns (an
    episode's samples, a trial pair, or one row). A replicate draws ``len(tasks)`` tasks
    with replacement and, if ``within``, each drawn task's units with replacement
    (:func:`bootstrap_counts`); ``stat`` gets the replicate's row indices (repeated as
    drawn). Replicates where ``stat`` is not finite are dropped. Returns the standard
    deviation (ddof 1) of the replicates; NaN with no task or fewer than two finite
    replicates; 0 when the statistic cannot vary."""
    tasks = [list(t) for t in tasks if len(t)]
    if not tasks:
        return float("nan")
    C = bootstrap_counts(tasks, n_boot, seed, within)
    rows, lens = _layout(tasks)
    vals = np.array([stat(np.repeat(rows, np.repeat(c, lens))) for c in C])
    return _se(vals)


def cluster_ratio_se(tasks, num, den=None, n_boot: int = 1000, seed: int = 0, within: bool = True, minus=None) -> float:
    """:func:`cluster_bootstrap` of sum(num) / sum(den) over the rows (den None: the
    mean), computed for every replicate at once; ``minus = (num2, den2)`` gives the SE
    of the difference of two such ratios on the same rows. A replicate whose
    denominator is 0 has ratio 0 (no km driven, no infraction per km)."""
    tasks = [list(t) for t in tasks if len(t)]
    if not tasks:
        return float("nan")
    C = bootstrap_counts(tasks, n_boot, seed, within).astype(float)
    rows, lens = _layout(tasks)
    owner = np.repeat(np.arange(len(lens)), lens)

    def ratio(a, b):
        ua = np.bincount(owner, weights=np.asarray(a, float)[rows], minlength=len(lens))
        ub = np.bincount(owner, weights=(np.ones(len(rows)) if b is None else np.asarray(b, float)[rows]), minlength=len(lens))
        top, bottom = C @ ua, C @ ub
        return np.where(bottom > 0, top / np.where(bottom > 0, bottom, 1.0), 0.0)

    vals = ratio(num, den)
    if minus is not None:
        vals = vals - ratio(*minus)
    return _se(vals)


def _row_weights(tasks, n_boot: int, seed: int, within: bool, n_rows: int) -> np.ndarray:
    """``W[b, r]``: how many times row r is in replicate b (rows not in any unit: 0)."""
    C = bootstrap_counts(tasks, n_boot, seed, within)
    rows, lens = _layout(tasks)
    W = np.zeros((n_boot, n_rows))
    W[:, rows] = np.repeat(C, lens, axis=1)  # every row belongs to one unit
    return W


def _units(frame: pd.DataFrame, unit_col: str | None = None) -> list[list[np.ndarray]]:
    """Row positions of ``frame`` grouped by task (sorted), then by ``unit_col`` (sorted;
    None: one row per unit)."""
    if len(frame) == 0:
        return []
    task = pd.factorize(frame["task"], sort=True)[0]
    unit = pd.factorize(frame[unit_col], sort=True)[0] if unit_col is not None else np.arange(len(frame))
    order = np.lexsort((np.arange(len(frame)), unit, task))
    t_s, u_s = task[order], unit[order]
    cut = np.nonzero((np.diff(t_s) != 0) | (np.diff(u_s) != 0))[0] + 1
    pieces = np.split(order, cut)
    starts = np.r_[0, cut]
    out: list[list[np.ndarray]] = []
    last_task = -1
    for p, st in zip(pieces, starts):
        if t_s[st] != last_task:
            out.append([])
            last_task = t_s[st]
        out[-1].append(p)
    return out


def _ratio(num: np.ndarray, den: np.ndarray) -> Callable[[np.ndarray], float]:
    def f(i):
        d = den[i].sum()
        return float(num[i].sum() / d) if d > 0 else 0.0

    return f


# ----------------------------------------------------------------------------- 1. family table


def family_table(prep: Prepared, by: str = "family", n_boot: int = 1000, seed: int = 0, within: bool = True) -> pd.DataFrame:
    """Success (%), infractions per km and distance (m) per (``by``, method), with
    task-clustered SEs (``*_se``) and the episode-level SEs (``*_se_episode``).

    success = mean over the cell's episodes; infra_km = total infractions / total km;
    distance = mean metres. ``tasks`` and ``n`` (finished episodes) per cell."""
    rows = []
    e = prep.episodes
    for (key, method), g in e.groupby([by, "method"], sort=False):
        g = g.reset_index(drop=True)
        succ = g["success"].to_numpy() * 100.0
        inf, km = g["infractions"].to_numpy(), g["km"].to_numpy()
        dist = km * 1000.0
        units = _units(g)
        rows.append(
            {
                by: key,
                "method": method,
                "tasks": int(g["task"].nunique()),
                "n": len(g),
                "success": float(succ.mean()),
                "success_se": cluster_ratio_se(units, succ, None, n_boot, seed, within),
                "success_se_episode": bootstrap_se(succ, n_boot, seed),
                "infra_km": float(inf.sum() / km.sum()) if km.sum() > 0 else 0.0,
                "infra_km_se": cluster_ratio_se(units, inf, km, n_boot, seed, within),
                "infra_km_se_episode": bootstrap_ratio_se(inf, km, n_boot, seed),
                "distance": float(dist.mean()),
                "distance_se": cluster_ratio_se(units, dist, None, n_boot, seed, within),
            }
        )
    cols = [by, "method", "tasks", "n", "success", "success_se", "success_se_episode", "infra_km", "infra_km_se", "infra_km_se_episode", "distance", "distance_se"]
    return pd.DataFrame(rows, columns=cols)


# ----------------------------------------------------------------------------- 2. paired differences


def sign_test(positive: int, negative: int) -> float:
    """Exact two-sided sign test: P(a split at least as uneven as ``positive`` :
    ``negative``) under Binomial(n, 1/2), n = positive + negative (ties already dropped);
    = min(1, 2 P(X <= min(k, n - k))). NaN when n = 0."""
    n = int(positive) + int(negative)
    if n == 0:
        return float("nan")
    k = min(int(positive), int(negative))
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n
    return float(min(1.0, 2.0 * tail))


#: the paired comparisons of the report: (method, reference)
DEFAULT_PAIRS = (("rip-bcm", "dim"), ("rip-ma", "dim"), ("rip-wcm", "dim"), ("rip-cvar", "dim"), ("rip-mv", "dim"), ("rip-wcm", "rip-bcm"), ("rip-ma", "rip-bcm"))


def paired_differences(prep: Prepared, pairs: Iterable[tuple[str, str]] = DEFAULT_PAIRS, by: str = "family", n_boot: int = 1000, seed: int = 0, within: bool = True, overall: bool = True) -> pd.DataFrame:
    """Paired differences ``method - reference`` on the same (task, trial) scenes.

    Only (task, trial) pairs where both methods finished are used, and, where the run
    records seeds, only those whose two episodes had the same seed (``unpaired`` counts
    the pairs dropped for a seed mismatch). Per group of ``by``
    (and ``all`` over every group when ``overall``):

    * ``success_diff`` (percentage points) = mean over the pairs of success(method) -
      success(reference), i.e. the difference of the two success rates on the shared
      pairs; ``success_diff_se``: task-clustered two-stage bootstrap (tasks, then pairs
      within each task, a pair's two episodes kept together);
    * ``infra_km_diff`` = infra/km(method) - infra/km(reference), each the ratio of totals
      over the pairs, with its clustered SE;
    * the sign test over tasks on each task's success difference (mean over its pairs):
      ``tasks_better`` / ``tasks_worse`` / ``tasks_tied``; ties are dropped and
      ``sign_p`` is the exact two-sided binomial p (:func:`sign_test`); the same for
      infractions per km (better = fewer), ``infra_sign_p``.
    Pairs whose methods are not both in the run are skipped."""
    e = prep.episodes
    cols = [by, "method", "reference", "tasks", "pairs", "unpaired", "success_method", "success_reference", "success_diff", "success_diff_se",
            "tasks_better", "tasks_worse", "tasks_tied", "sign_p", "infra_km_method", "infra_km_reference", "infra_km_diff",
            "infra_km_diff_se", "infra_tasks_better", "infra_tasks_worse", "infra_sign_p"]  # fmt: skip
    rows = []
    present = set(e["method"])
    for m, ref in pairs:
        if m not in present or ref not in present:
            continue
        a = e[e["method"] == m][["task", "family", "trial", "seed", "success", "infractions", "km"]]
        b = e[e["method"] == ref][["task", "trial", "seed", "success", "infractions", "km"]]
        j = a.merge(b, on=["task", "trial"], suffixes=("_a", "_b")).sort_values(["task", "trial"]).reset_index(drop=True)
        same = ~(j["seed_a"].notna() & j["seed_b"].notna() & (j["seed_a"] != j["seed_b"]))
        mismatched = j[~same]
        j = j[same].reset_index(drop=True)
        if j.empty:
            continue
        groups = list(j.groupby(by, sort=True)) + ([("all", j)] if overall and j[by].nunique() > 1 else [])
        for key, g in groups:
            g = g.reset_index(drop=True)
            d = (g["success_a"] - g["success_b"]).to_numpy() * 100.0
            ia, ka, ib, kb = (g[c].to_numpy(dtype=float) for c in ("infractions_a", "km_a", "infractions_b", "km_b"))
            units = _units(g)

            def idiff(i):
                return _ratio(ia, ka)(i) - _ratio(ib, kb)(i)

            per_task = g.assign(d=d).groupby("task")
            td = per_task["d"].mean().to_numpy()
            tinf = np.array([_ratio(ia, ka)(idx) - _ratio(ib, kb)(idx) for idx in per_task.indices.values()])
            rows.append(
                {
                    by: key, "method": m, "reference": ref, "tasks": int(g["task"].nunique()), "pairs": len(g),
                    "unpaired": int(len(mismatched) if key == "all" else (mismatched[by] == key).sum()),
                    "success_method": float(g["success_a"].mean() * 100), "success_reference": float(g["success_b"].mean() * 100),
                    "success_diff": float(d.mean()), "success_diff_se": cluster_ratio_se(units, d, None, n_boot, seed, within),
                    "tasks_better": int((td > 0).sum()), "tasks_worse": int((td < 0).sum()), "tasks_tied": int((td == 0).sum()),
                    "sign_p": sign_test(int((td > 0).sum()), int((td < 0).sum())),
                    "infra_km_method": _ratio(ia, ka)(np.arange(len(g))), "infra_km_reference": _ratio(ib, kb)(np.arange(len(g))),
                    "infra_km_diff": idiff(np.arange(len(g))), "infra_km_diff_se": cluster_ratio_se(units, ia, ka, n_boot, seed, within, minus=(ib, kb)),
                    "infra_tasks_better": int((tinf < 0).sum()), "infra_tasks_worse": int((tinf > 0).sum()),
                    "infra_sign_p": sign_test(int((tinf < 0).sum()), int((tinf > 0).sum())),
                }
            )  # fmt: skip
    return pd.DataFrame(rows, columns=cols)


# ----------------------------------------------------------------------------- 3. window samples

def window_samples(prep: Prepared, score: str, horizon_s: float = 4.0) -> pd.DataFrame:
    """The samples of the window-maximum detection score for one per-decision ``score``.

    Per finished episode, with its decisions at times t_d and its recorded infraction
    events (onsets, as the monitor counts them) at times t_e:

    * **Positive** (``label`` True): one per distinct infraction time t_e of the episode,
      value = the maximum of the score over the decisions with t_e - H < t_d <= t_e
      (the H = ``horizon_s`` seconds before and up to the infraction). ``kind``: the
      kinds recorded at t_e ("collision,offroad" when two share the time) and ``kinds``
      their list. ``short``: the window reaches back more than one decision period
      before the episode's first decision, so it holds fewer decisions than a full one
      (an infraction less than H into the episode; kept, flagged). Infractions with no
      decision in their window are dropped.
    * **Negative** (``label`` False): a window of H seconds no decision of which has an
      infraction within H ahead. A decision d is *clear* when no infraction event falls in
      [t_d, t_d + H] and its window was observed (an episode cut by ``--max-seconds``
      leaves the decisions with t_d + H past the cut unobserved). Each maximal run of
      consecutive clear decisions, starting at its first decision r, is cut into windows
      [r + jH, r + (j+1)H); a window counts only if the run reaches its end (its last
      decision at or after r + (j+1)H - one decision period), so every negative window
      spans H seconds like a positive one. Value = the maximum of the score over it.

    Non-finite scores are ignored in a maximum; a window with none is dropped.
    Columns: ep, task, family, method, trial, label, kind, kinds, short, t, value."""
    H = float(horizon_s)
    eps = prep.episodes.set_index("ep")
    ev_by = {e: g for e, g in prep.events.groupby("ep")}
    rows: dict[str, list] = {k: [] for k in ("ep", "label", "kind", "short", "t", "value")}
    kinds_list: list[list[str]] = []
    for e, g in prep.decisions.groupby("ep", sort=True):
        g = g.sort_values("t", kind="mergesort")
        td = g["t"].to_numpy(dtype=float)
        s = g[score].to_numpy(dtype=float)
        s = np.where(np.isfinite(s), s, -np.inf)
        if not np.isfinite(s).any():
            continue
        period = float(np.median(np.diff(td))) if len(td) > 1 else 0.0
        ev = ev_by.get(e)
        te_all = ev["t"].to_numpy(dtype=float) if ev is not None else np.zeros(0)
        # positives
        if ev is not None:
            for te, ge in ev.groupby("t", sort=True):
                lo = np.searchsorted(td, te - H + 1e-9, side="left")  # first t_d > te - H
                hi = np.searchsorted(td, te + 1e-9, side="right")  # past the last t_d <= te
                if hi <= lo or not np.isfinite(s[lo:hi]).any():
                    continue
                ks = list(ge["kind"])
                rows["ep"].append(e)
                rows["label"].append(True)
                rows["kind"].append(",".join(ks))
                kinds_list.append(ks)
                rows["short"].append(bool(te - H < td[0] - period - 1e-9))
                rows["t"].append(float(te))
                rows["value"].append(float(np.max(s[lo:hi])))
        # negatives
        if len(te_all):
            ahead = ((te_all[None, :] >= td[:, None] - 1e-9) & (te_all[None, :] <= td[:, None] + H + 1e-9)).any(axis=1)
        else:
            ahead = np.zeros(len(td), bool)
        clear = ~ahead
        if bool(eps.at[e, "truncated"]):
            clear &= td + H <= float(eps.at[e, "t_end"]) + 1e-9
        i = 0
        n = len(td)
        while i < n:
            if not clear[i]:
                i += 1
                continue
            j = i
            while j + 1 < n and clear[j + 1]:
                j += 1
            r, last = td[i], td[j]
            w = 0
            while r + (w + 1) * H - period <= last + 1e-9:
                lo = np.searchsorted(td, r + w * H - 1e-9, side="left")
                hi = np.searchsorted(td, r + (w + 1) * H - 1e-9, side="left")
                hi = min(hi, j + 1)
                vals = s[lo:hi]
                if hi > lo and np.isfinite(vals).any():
                    rows["ep"].append(e)
                    rows["label"].append(False)
                    rows["kind"].append("")
                    kinds_list.append([])
                    rows["short"].append(False)
                    rows["t"].append(float(r + w * H))
                    rows["value"].append(float(np.max(vals)))
                w += 1
            i = j + 1
    out = pd.DataFrame(rows)
    out["ep"] = out["ep"].astype(int)
    out["kinds"] = kinds_list
    meta = prep.episodes.set_index("ep")[["task", "family", "method", "trial"]]
    out = out.join(meta, on="ep")
    return out[["ep", "task", "family", "method", "trial", "label", "kind", "kinds", "short", "t", "value"]].reset_index(drop=True)


def _scored_methods(prep: Prepared, score: str, exclude=("cil", "autopilot")) -> list[str]:
    d = prep.decisions[["ep", score]].join(prep.episodes.set_index("ep")["method"], on="ep")
    fin = d[np.isfinite(d[score].to_numpy(dtype=float))]
    return [m for m in dict.fromkeys(prep.episodes["method"]) if base_method(m) not in exclude and m in set(fin["method"])]


def _detect_row(w: pd.DataFrame, n_boot: int, seed: int) -> dict[str, Any]:
    y = w["label"].to_numpy(bool)
    v = w["value"].to_numpy(float)
    units = _units(w, "ep")
    W = _row_weights(units, n_boot, seed, True, len(w)) if units else np.zeros((0, len(w)))
    return {
        "positives": int(y.sum()),
        "negatives": int((~y).sum()),
        "base_rate": float(y.mean()) if len(y) else float("nan"),
        "auroc": auroc(v, y),
        "auroc_se": _se(weighted_auroc(v, y, W)) if len(W) else float("nan"),
        "auprc": average_precision(v, y),
        "auprc_se": _se(weighted_average_precision(v, y, W)) if len(W) else float("nan"),
    }


def detection_tables(prep: Prepared, horizon_s: float = 4.0, n_boot: int = 200, seed: int = 0, samples: dict | None = None) -> dict[str, pd.DataFrame]:
    """Window-maximum detection (:func:`window_samples`) per method and score.

    ``pooled``: every positive and negative window of the method; AUROC and AUPRC with
    task-clustered SEs (tasks, then episodes). ``within_task``: AUROC and AUPRC in each
    task that has both classes, then the mean over those tasks (``tasks``), its SE the
    standard deviation over tasks / sqrt(tasks). ``by_kind``: the positives of one
    infraction kind (an infraction time holding that kind) against all negatives.
    ``samples``: {(method, score): window_samples} to reuse (filled if given empty)."""
    pooled, within, kind_rows = [], [], []
    samples = {} if samples is None else samples
    for score in prep.scores:
        w_all = samples.get(score)
        if w_all is None:
            w_all = samples[score] = window_samples(prep, score, horizon_s)
        for m in _scored_methods(prep, score):
            w = w_all[w_all["method"] == m].reset_index(drop=True)
            if w.empty:
                continue
            base = {"method": m, "score": score}
            pooled.append(base | {"episodes": int(w["ep"].nunique()), "short": int((w["label"] & w["short"]).sum())} | _detect_row(w, n_boot, seed))
            ar, ap, nt = [], [], 0
            for _, g in w.groupby("task", sort=True):
                y = g["label"].to_numpy(bool)
                if y.all() or not y.any():
                    continue
                nt += 1
                ar.append(auroc(g["value"], y))
                ap.append(average_precision(g["value"], y))
            within.append(
                base
                | {
                    "tasks": nt,
                    "tasks_total": int(w["task"].nunique()),
                    "auroc": float(np.mean(ar)) if ar else float("nan"),
                    "auroc_se": float(np.std(ar, ddof=1) / np.sqrt(nt)) if nt > 1 else float("nan"),
                    "auprc": float(np.mean(ap)) if ap else float("nan"),
                    "auprc_se": float(np.std(ap, ddof=1) / np.sqrt(nt)) if nt > 1 else float("nan"),
                }
            )
            neg = w[~w["label"]]
            for k in INFRACTION_KINDS:
                pos = w[w["label"] & w["kinds"].map(lambda ks, k=k: k in ks)]
                if pos.empty:
                    continue
                kind_rows.append(base | {"kind": k} | _detect_row(pd.concat([pos, neg], ignore_index=True), n_boot, seed))
    det_cols = ["positives", "negatives", "base_rate", "auroc", "auroc_se", "auprc", "auprc_se"]
    return {
        "pooled": pd.DataFrame(pooled, columns=["method", "score", "episodes", "short"] + det_cols),
        "within_task": pd.DataFrame(within, columns=["method", "score", "tasks", "tasks_total", "auroc", "auroc_se", "auprc", "auprc_se"]),
        "by_kind": pd.DataFrame(kind_rows, columns=["method", "score", "kind"] + det_cols),
    }


# ----------------------------------------------------------------------------- 4. crash window


def crash_window_table(prep: Prepared, horizon_s: float = 4.0, n_boot: int = 200, seed: int = 0, samples: dict | None = None) -> pd.DataFrame:
    """The crash analysis (the paper's Figure detection) over the whole window.

    Crash = an infraction time holding a collision or an off-road exit. Per method and
    score: ``crashes`` (with a decision in their window), ``short`` (window cut by the
    episode start), ``median_crash`` = median over crashes of the window maximum over
    (t_c - H, t_c], ``median_negative`` = median of the negative windows' maxima
    (:func:`window_samples`), ``median_episode`` = median over crashes of the crash
    episode's median score over all its decisions, ``auroc`` (crash windows vs negative
    windows, task-clustered SE). For comparison, a single point: ``point_median``
    and ``point_auroc`` = the score of the last decision at or before t_c - H against
    every clear decision (``point_early``: crashes with no decision that early)."""
    samples = {} if samples is None else samples
    rows = []
    dec_by = {e: g.sort_values("t", kind="mergesort") for e, g in prep.decisions.groupby("ep")}
    for score in prep.scores:
        w_all = samples.get(score)
        if w_all is None:
            w_all = samples[score] = window_samples(prep, score, horizon_s)
        for m in _scored_methods(prep, score):
            w = w_all[w_all["method"] == m]
            crash = w[w["label"] & w["kinds"].map(lambda ks: any(k in TERMINAL_KINDS for k in ks))]
            neg = w[~w["label"]]
            both = pd.concat([crash, neg], ignore_index=True)
            ep_median = [float(np.nanmedian(dec_by[e][score].to_numpy(float))) for e in crash["ep"]]
            point, early = [], 0
            for e, tc in zip(crash["ep"], crash["t"]):
                g = dec_by[e]
                before = g[g["t"].to_numpy(float) <= tc - horizon_s + 1e-9]
                if before.empty or not np.isfinite(before[score].iloc[-1]):
                    early += 1
                    continue
                point.append(float(before[score].iloc[-1]))
            clear = _clear_decision_scores(prep, m, score, horizon_s)
            pt = np.asarray(point, float)
            y_pt = np.r_[np.ones(len(pt), bool), np.zeros(len(clear), bool)]
            row = _detect_row(both, n_boot, seed) if len(crash) else {"auroc": float("nan"), "auroc_se": float("nan")}
            rows.append(
                {
                    "method": m,
                    "score": score,
                    "crashes": int(len(crash)),
                    "short": int(crash["short"].sum()),
                    "negatives": int(len(neg)),
                    "median_crash": float(np.median(crash["value"])) if len(crash) else float("nan"),
                    "median_negative": float(np.median(neg["value"])) if len(neg) else float("nan"),
                    "median_episode": float(np.median(ep_median)) if ep_median else float("nan"),
                    "auroc": row["auroc"],
                    "auroc_se": row["auroc_se"],
                    "point_early": early,
                    "point_median": float(np.median(pt)) if len(pt) else float("nan"),
                    "point_auroc": auroc(np.r_[pt, clear], y_pt) if len(pt) else float("nan"),
                }
            )
    return pd.DataFrame(rows, columns=["method", "score", "crashes", "short", "negatives", "median_crash", "median_negative", "median_episode", "auroc", "auroc_se", "point_early", "point_median", "point_auroc"])


def _clear_decision_scores(prep: Prepared, method: str, score: str, horizon_s: float) -> np.ndarray:
    """Scores of the method's clear decisions (no infraction in [t_d, t_d + H], observed)."""
    eps = prep.episodes.set_index("ep")
    ev_by = {e: g["t"].to_numpy(float) for e, g in prep.events.groupby("ep")}
    out = []
    ids = set(prep.episodes.loc[prep.episodes["method"] == method, "ep"])
    for e, g in prep.decisions[prep.decisions["ep"].isin(ids)].groupby("ep"):
        td = g["t"].to_numpy(float)
        te = ev_by.get(e, np.zeros(0))
        ahead = ((te[None, :] >= td[:, None] - 1e-9) & (te[None, :] <= td[:, None] + horizon_s + 1e-9)).any(axis=1) if len(te) else np.zeros(len(td), bool)
        keep = ~ahead
        if bool(eps.at[e, "truncated"]):
            keep &= td + horizon_s <= float(eps.at[e, "t_end"]) + 1e-9
        v = g[score].to_numpy(float)[keep]
        out.append(v[np.isfinite(v)])
    return np.concatenate(out) if out else np.zeros(0)


# ----------------------------------------------------------------------------- 5. retention


@dataclass
class Retention:
    """A retention curve: ``share`` of decisions handed to the expert (0 -> 1) and the
    closed-loop ``success`` (%) estimated at each share; ``r_auc`` = the area under it
    (%, higher is better); ``own`` / ``expert``: the success with no hand-over / with every
    decision handed over."""

    share: np.ndarray
    success: np.ndarray
    r_auc: float
    own: float
    expert: float


def _method_decisions(prep: Prepared, method: str) -> dict[int, dict[str, np.ndarray]]:
    """ep -> {"t": times, score: values} of the method's decisions, in time order."""
    ids = set(prep.episodes.loc[prep.episodes["method"] == method, "ep"])
    d = prep.decisions[prep.decisions["ep"].isin(ids)].sort_values(["ep", "t"], kind="mergesort")
    cols = {c: d[c].to_numpy(dtype=float) for c in ["t", *prep.scores]}
    return {k: {c: v[idx] for c, v in cols.items()} for k, idx in d.groupby("ep", sort=False).indices.items()}


def _retention_records(prep: Prepared, method: str, score: str | None, expert_success: np.ndarray, rng=None, groups=None):
    """Per episode of ``method``: (values, d_handed, d_outcome) of the prefix-maximum
    records of its score (see :func:`retention_curve`), its decision count, own and
    handed-over outcomes. ``groups``: ``_method_decisions`` to reuse."""
    e = prep.episodes
    sel = e["method"].to_numpy() == method
    ids = e["ep"].to_numpy()[sel]
    succ, fail = e["success"].to_numpy(dtype=float), e["t_fail"].to_numpy(dtype=float)
    groups = _method_decisions(prep, method) if groups is None else groups
    recs = []
    for pos, ep_id in zip(np.nonzero(sel)[0], ids):
        g = groups.get(ep_id)
        y = float(succ[pos])
        x = float(expert_success[pos])
        if g is None or not len(g["t"]):
            recs.append((np.zeros(0), np.zeros(0), np.zeros(0), 0, y, x))
            continue
        t = g["t"]
        s = rng.random(len(t)) if score is None else g[score]
        s = np.where(np.isfinite(s), s, -np.inf)
        n = len(s)
        run = np.maximum.accumulate(s)
        rec = np.r_[0, np.nonzero(s[1:] > run[:-1])[0] + 1]  # first index of each new prefix maximum
        rec = rec[np.isfinite(s[rec])]
        if len(rec) == 0:
            recs.append((np.zeros(0), np.zeros(0), np.zeros(0), n, y, x))
            continue
        handed = n - rec  # decisions from the trigger on (0-based index)
        t_fail = float(fail[pos])
        outcome = np.where(t[rec] < t_fail, x, y)  # handed over before the failure: the expert's outcome
        # thresholds fall from the episode maximum (last record) to its first decision
        prev_h = np.r_[handed[1:], 0]
        prev_o = np.r_[outcome[1:], y]
        recs.append((s[rec], (handed - prev_h).astype(float), outcome - prev_o, n, y, x))
    return recs


def _curve_from_records(recs, idx=None) -> Retention:
    idx = range(len(recs)) if idx is None else idx
    vals, dh, do, total, own, exp = [], [], [], 0, 0.0, 0.0
    n_ep = 0
    for i in idx:
        v, h, o, n, y, x = recs[i]
        vals.append(v)
        dh.append(h)
        do.append(o)
        total += n
        own += y
        exp += x
        n_ep += 1
    if n_ep == 0 or total == 0:
        return Retention(np.zeros(0), np.zeros(0), float("nan"), float("nan"), float("nan"))
    v, h, o = np.concatenate(vals), np.concatenate(dh), np.concatenate(do)
    order = np.argsort(-v, kind="mergesort")
    v, h, o = v[order], h[order], o[order]
    last = np.r_[np.nonzero(np.diff(v))[0], len(v) - 1] if len(v) else np.zeros(0, int)
    share = np.r_[0.0, np.cumsum(h)[last] / total] if len(v) else np.zeros(1)
    succ = np.r_[own, own + np.cumsum(o)[last]] / n_ep * 100.0 if len(v) else np.array([own / n_ep * 100.0])
    if share[-1] < 1.0 - 1e-12:  # decisions whose score never triggers: hand them over last
        share = np.r_[share, 1.0]
        succ = np.r_[succ, exp / n_ep * 100.0]
    area = float(np.trapezoid(succ, share))
    return Retention(share, succ, area, own / n_ep * 100.0, exp / n_ep * 100.0)


def _r_auc_replicates(recs, C: np.ndarray) -> np.ndarray:
    """The R-AUC of the episodes repeated ``C[b, i]`` times (``recs[i]``), for every
    replicate b at once; the same curve as :func:`_curve_from_records`."""
    C = np.atleast_2d(np.asarray(C, float))
    lens = np.array([len(r[0]) for r in recs], dtype=int)
    n = np.array([r[3] for r in recs], float)
    y = np.array([r[4] for r in recs], float)
    x = np.array([r[5] for r in recs], float)
    total, n_ep = C @ n, C.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        own, exp = C @ y / n_ep * 100.0, C @ x / n_ep * 100.0
        if lens.sum() == 0:
            return np.where(total > 0, (own + exp) / 2.0, np.nan)
        v = np.concatenate([r[0] for r in recs])
        h = np.concatenate([r[1] for r in recs])
        o = np.concatenate([r[2] for r in recs])
        owner = np.repeat(np.arange(len(recs)), lens)
        order = np.argsort(-v, kind="mergesort")
        v, h, o, owner = v[order], h[order], o[order], owner[order]
        last = np.r_[np.nonzero(np.diff(v))[0], len(v) - 1]
        Wr = C[:, owner]
        share = np.cumsum(Wr * h, axis=1)[:, last] / total[:, None]
        succ = own[:, None] + np.cumsum(Wr * o, axis=1)[:, last] / n_ep[:, None] * 100.0
        B = len(C)
        share = np.hstack([np.zeros((B, 1)), share, np.ones((B, 1))])  # a zero-width last step when the share already reached 1
        succ = np.hstack([own[:, None], succ, exp[:, None]])
        area = np.trapezoid(succ, share, axis=1)
    return np.where(total > 0, area, np.nan)


def expert_outcomes(prep: Prepared, expert: str = "autopilot") -> tuple[np.ndarray, bool]:
    """Per episode row, the success of ``expert`` on the same (task, trial) scene; 1 where
    the expert did not run that scene. Returns (outcomes, whether every scene had one)."""
    e = prep.episodes
    ex = e[e["method"] == expert].set_index(["task", "trial"])["success"]
    look = pd.MultiIndex.from_arrays([e["task"], e["trial"]])
    vals = ex.reindex(look).to_numpy(dtype=float)
    full = bool(np.isfinite(vals[e["method"].to_numpy() != expert]).all()) if (e["method"] != expert).any() else False
    return np.where(np.isfinite(vals), vals, 1.0), full


def retention_curve(prep: Prepared, method: str, score: str | None, expert: str = "autopilot", seed: int = 0) -> Retention:
    """Closed-loop retention of ``method`` when its decisions are handed to ``expert`` by
    ``score`` (None: an i.i.d. uniform random score, seeded), pooled over the method's
    finished episodes.

    Estimator. For a threshold tau, an episode is handed over at its first decision whose
    score is >= tau (the trigger); the expert drives every decision from the trigger on.
    The share handed over = those decisions / all decisions of the method's episodes, as
    recorded. The episode's outcome becomes the expert's (its success on the same
    (task, trial) scene, 1 if it was not run) when the trigger comes strictly before the
    failure: the first collision / off-road exit, or, for an episode that failed
    otherwise (timeout, cut), its end; an episode that succeeded has no failure time, so
    any trigger gives it the expert's outcome. Otherwise the episode keeps its own
    outcome. tau falls through every distinct score value: share 0 (no hand-over, the
    method's success) to share 1 (every decision handed over, the expert's success).
    ``r_auc`` = the trapezoid area under success (%) against share.

    Assumptions, all optimistic for the hand-over: the expert recovers any scene it gets
    before the failure (as it drives it from the start), and a handed-over episode keeps
    its recorded length."""
    ex, _ = expert_outcomes(prep, expert)
    rng = np.random.default_rng(seed) if score is None else None
    return _curve_from_records(_retention_records(prep, method, score, ex, rng))


def retention_table(prep: Prepared, expert: str = "autopilot", n_boot: int = 200, seed: int = 0, n_random: int = 20, shares=(0.05, 0.1, 0.2)) -> tuple[pd.DataFrame, dict]:
    """R-AUC per method and score (:func:`retention_curve`), with task-clustered SEs
    (tasks, then episodes), against ``random`` = the mean R-AUC of ``n_random`` seeded
    uniform random scores, and the success at the given hand-over ``shares`` (linear
    interpolation on the curve). Returns (table, {(method, score): Retention})."""
    ex, full = expert_outcomes(prep, expert)
    rows, curves = [], {}
    e = prep.episodes
    groups: dict[str, dict] = {}
    random_auc: dict[str, list[float]] = {}
    for score in prep.scores:
        for m in _scored_methods(prep, score):
            if m not in groups:
                groups[m] = _method_decisions(prep, m)
                random_auc[m] = [_curve_from_records(_retention_records(prep, m, None, ex, np.random.default_rng([seed, r]), groups[m])).r_auc for r in range(n_random)]
            recs = _retention_records(prep, m, score, ex, groups=groups[m])
            cur = _curve_from_records(recs)
            curves[(m, score)] = cur
            sub = e[e["method"] == m].reset_index(drop=True)
            units = _units(sub)
            se = _se(_r_auc_replicates(recs, bootstrap_counts(units, n_boot, seed))) if units else float("nan")
            rnd = random_auc[m]
            row = {"method": m, "score": score, "episodes": len(sub), "expert": expert if full else f"{expert} (missing scenes counted as success)",
                   "success_own": cur.own, "success_expert": cur.expert, "r_auc": cur.r_auc, "r_auc_se": se,
                   "r_auc_random": float(np.mean(rnd)), "r_auc_random_sd": float(np.std(rnd, ddof=1)) if n_random > 1 else float("nan")}  # fmt: skip
            for q in shares:
                row[f"success_at_{int(round(q * 100))}"] = float(np.interp(q, cur.share, cur.success))
            rows.append(row)
    cols = ["method", "score", "episodes", "expert", "success_own", "success_expert", "r_auc", "r_auc_se", "r_auc_random", "r_auc_random_sd"] + [f"success_at_{int(round(q * 100))}" for q in shares]
    return pd.DataFrame(rows, columns=cols), curves


# ----------------------------------------------------------------------------- 6. recovery


def recovery_table(episodes, reference: str = "dim", n_boot: int = 1000, seed: int = 0, by: str = "family"):
    """Recovery score: among the (task, trial) pairs where ``reference`` (the
    uncertainty-unaware DIM) finished without success, the share (%) each method
    completes, per ``by`` group and ``all``; bootstrap s.e. over those pairs.
    Empty when the reference was not run."""
    cols = [by, "method", "pairs", "recovered", "recovery", "recovery_se"]
    ok = episodes[episodes[SCHEMA.status] == SCHEMA.ok]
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


# ----------------------------------------------------------------------------- 7. objective diagnostics

#: per-decision objective diagnostics of the step table: bool shares and medians
OBJECTIVE_SHARES = ("op_disagree", "goal_argmax_is_choice")
OBJECTIVE_MEDIANS = ("goal_term", "prior_term")


def objective_table(prep: Prepared, steps: pd.DataFrame, by: str = "family", n_boot: int = 1000, seed: int = 0, within: bool = True, schema: Schema = SCHEMA) -> pd.DataFrame:
    """Who decides between plans, per (``by``, method), over the decisions of finished episodes:

    * ``op_disagree``: share of decisions where single, BCM, MA and WCM, each maximising the
      same objective over the same final candidates, would not all choose the same plan;
    * ``goal_argmax_is_choice``: share where the goal term alone picks y* (the goal decides);
    * medians of the chosen plan's goal term and aggregated prior term (nats).

    Shares carry task-clustered SEs (tasks, then episodes). Methods whose steps lack the
    columns (the autopilot, CIL, an older run) are left out; an empty table if none has them."""
    c = schema
    cols = [k for k in OBJECTIVE_SHARES + OBJECTIVE_MEDIANS if k in steps.columns]
    out_cols = [by, "method", "tasks", "decisions"] + [x for k in OBJECTIVE_SHARES for x in (k, f"{k}_se")] + [f"{k}_median" for k in OBJECTIVE_MEDIANS]
    if not any(k in steps.columns for k in OBJECTIVE_SHARES):
        return pd.DataFrame(columns=out_cols)
    st = steps.rename(columns={c.task: "task", c.method: "method", c.trial: "trial"})
    st = st[st[c.decision].fillna(False).astype(bool).to_numpy()][KEY + cols]
    e = prep.episodes
    st = st.merge(e[KEY + ["ep", "family"]], on=KEY, how="inner")
    rows = []
    for (key, method), g in st.groupby([by, "method"], sort=False):
        shares = {k: g[k] for k in OBJECTIVE_SHARES if k in g}
        if not shares or all(v.isna().all() for v in shares.values()):
            continue
        row: dict[str, Any] = {by: key, "method": method, "tasks": int(g["task"].nunique())}
        n_dec = 0
        for k, v in shares.items():
            known = v.notna().to_numpy()
            hit = np.where(known, v.fillna(False).astype(bool).to_numpy(), False).astype(float)
            per_ep = pd.DataFrame({"task": g["task"].to_numpy(), "ep": g["ep"].to_numpy(), "hit": hit, "known": known.astype(float)}).groupby(["task", "ep"], sort=True).sum().reset_index()
            n_dec = max(n_dec, int(per_ep["known"].sum()))
            tot = per_ep["known"].sum()
            row[k] = float(per_ep["hit"].sum() / tot) if tot > 0 else float("nan")
            row[f"{k}_se"] = cluster_ratio_se(_units(per_ep), per_ep["hit"].to_numpy(), per_ep["known"].to_numpy(), n_boot, seed, within)
        for k in OBJECTIVE_MEDIANS:
            row[f"{k}_median"] = float(pd.to_numeric(g[k], errors="coerce").median()) if k in g else float("nan")
        row["decisions"] = n_dec
        rows.append(row)
    return pd.DataFrame(rows, columns=out_cols)


# ----------------------------------------------------------------------------- 8. offline evaluation
#
# ``rip eval-offline`` (``rip_core.bench.offline``) scores held-out scenes, not episodes:
# displacement errors of the planner's plans against the expert's, and the retention of
# the scenes' error by uncertainty.


def ade(plans, truth) -> np.ndarray:
    """Average displacement error: ``plans [..., T, 2]`` vs ``truth [T, 2]`` -> ``[...]``."""
    return np.linalg.norm(np.asarray(plans) - np.asarray(truth), axis=-1).mean(axis=-1)


def fde(plans, truth) -> np.ndarray:
    """Final displacement error -> ``[...]``."""
    return np.linalg.norm(np.asarray(plans)[..., -1, :] - np.asarray(truth)[..., -1, :], axis=-1)


def error_retention_curve(uncertainty, error, fractions=None) -> tuple[np.ndarray, np.ndarray]:
    """The error kept by uncertainty (Shifts-style, offline): keep the ``f`` most certain
    scenes (lowest uncertainty, ties in input order; at least one) and report their mean
    error, for each retention fraction ``f`` (default 0.02, 0.04, ..., 1) ->
    (fractions, errors). Not the closed-loop :func:`retention_curve`, which hands
    decisions to an expert and measures success."""
    u = np.asarray(uncertainty, dtype=float)
    e = np.asarray(error, dtype=float)
    if fractions is None:
        fractions = np.linspace(0.02, 1.0, 50)
    order = np.argsort(u, kind="mergesort")
    cum = np.cumsum(e[order])
    n = len(e)
    keep = np.maximum(np.round(np.asarray(fractions) * n).astype(int), 1)
    return np.asarray(fractions), cum[keep - 1] / keep


def error_r_auc(uncertainty, error, fractions=None) -> float:
    """Area under :func:`error_retention_curve` (lower is better), normalised by the span
    of the fraction grid."""
    f, err = error_retention_curve(uncertainty, error, fractions)
    return float(np.trapezoid(err, f) / (f[-1] - f[0])) if len(f) > 1 else float(err[0])


# ----------------------------------------------------------------------------- 9. a baseline over seeds
#
# A baseline trained with several seeds runs as one method per checkpoint (``dim@0``,
# ``dim@1``, ...; :func:`seed_groups`) on the same scenes. Its figure is the mean over
# its seeds, with two errors: the task SE (the unit that varies between scenes) and the
# seed SE, SD over the seeds / sqrt(seeds) (what one more training run would move).


def with_seed_means(prep: Prepared, groups: dict[str, list[str]]) -> Prepared:
    """``prep`` plus, for each base of ``groups``, one episode per (task, trial) that
    every one of its seeds finished: the mean over the seeds of success (a share, not
    0/1), infractions, km and decisions; method = the base name, seed = the scene's seed
    (NaN if the seeds' episodes disagree), truncated if any was. A paired difference
    or family table of the base is then the one of the seed-averaged baseline, on the
    scenes where it is defined. These episodes have no decisions."""
    e = prep.episodes
    rows = []
    for base, ms in groups.items():
        g = e[e["method"].isin(ms)]
        for (task, trial), h in g.groupby(["task", "trial"], sort=True):
            if h["method"].nunique() < len(ms):
                continue
            seeds = h["seed"].to_numpy(float)
            rows.append(
                {
                    "task": task, "family": h["family"].iloc[0], "method": base, "trial": int(trial),
                    "success": float(h["success"].mean()), "infractions": float(h["infractions"].mean()), "km": float(h["km"].mean()),
                    "truncated": bool(h["truncated"].any()), "seed": float(seeds[0]) if np.all(seeds == seeds[0]) else np.nan,
                    "t_end": float(h["t_end"].mean()), "t_fail": np.inf, "decisions": 0,
                }
            )  # fmt: skip
    if not rows:
        return prep
    add = pd.DataFrame(rows)
    add["ep"] = np.arange(len(e), len(e) + len(add))
    eps = pd.concat([e, add[e.columns]], ignore_index=True)
    return Prepared(eps, prep.decisions, prep.events, prep.scores)


def best_seed(prep: Prepared, groups: dict[str, list[str]]) -> dict[str, str]:
    """base -> its seed with the highest success over every finished episode of the run
    (the lowest index among ties): "the best single" baseline, chosen after the fact."""
    e = prep.episodes
    out = {}
    for base, ms in groups.items():
        rates = {m: float(e.loc[e["method"] == m, "success"].mean()) for m in ms if (e["method"] == m).any()}
        if rates:
            out[base] = max(rates, key=lambda m: (rates[m], -ms.index(m)))
    return out


def seed_pairs(pairs: Iterable[tuple[str, str]], groups: dict[str, list[str]]) -> list[tuple[str, str]]:
    """``pairs`` and, for each pair whose reference is a base of ``groups``, the same
    method against every one of its seeds (the seed SE of a difference needs them)."""
    out = list(pairs)
    for m, ref in list(out):
        out += [(m, s) for s in groups.get(ref, [])]
    return list(dict.fromkeys(out))


def add_seed_se(table: pd.DataFrame, groups: dict[str, list[str]], keys: Sequence[str], cols: Sequence[str], method: str = "method") -> pd.DataFrame:
    """``table`` with ``seeds`` and ``<col>_se_seed`` columns: on the row of a base of
    ``groups`` (its seed-averaged figure), the number of its seeds with a row of the same
    ``keys`` and SD over their ``col`` values (ddof 1) / sqrt(seeds); NaN on the other
    rows. ``method`` names the column that holds the base (``reference`` for a table of
    paired differences)."""
    t = table.copy()
    t["seeds"] = np.nan
    for c in cols:
        t[f"{c}_se_seed"] = np.nan
    if t.empty:
        return t
    index = {tuple(r[k] for k in keys) + (r[method],): i for i, r in t.iterrows()}
    for i, r in t.iterrows():
        ms = groups.get(r[method])
        if not ms:
            continue
        others = [index.get(tuple(r[k] for k in keys) + (s,)) for s in ms]
        others = [j for j in others if j is not None]
        t.at[i, "seeds"] = len(others)
        for c in cols:
            t.at[i, f"{c}_se_seed"] = seed_se(pd.to_numeric(t.loc[others, c], errors="coerce").to_numpy(float))
    return t


def seed_mean_rows(table: pd.DataFrame, groups: dict[str, list[str]], keys: Sequence[str], se_cols: Sequence[str]) -> pd.DataFrame:
    """``table`` plus one row per (base of ``groups``, ``keys``) whose seeds have rows: the
    mean over those rows of every numeric column (an SE column's mean: the seeds' mean
    task SE), ``seeds``, and ``<col>_se_seed`` = SD over the seeds / sqrt(seeds) for each
    of ``se_cols``. For the tables a seed-averaged episode cannot give (detection,
    retention: the scores of each seed's own decisions)."""
    if table.empty or not groups:
        return table
    rows = []
    num = [c for c in table.columns if c not in keys and c != "method" and pd.api.types.is_numeric_dtype(table[c])]
    for base, ms in groups.items():
        sub = table[table["method"].isin(ms)]
        for key, g in sub.groupby(list(keys), sort=False) if keys else [((), sub)]:
            if g.empty:
                continue
            key = key if isinstance(key, tuple) else (key,)
            row: dict[str, Any] = {k: v for k, v in zip(keys, key)}
            row["method"] = base
            for c in table.columns:
                if c in row:
                    continue
                if c in num:
                    v = pd.to_numeric(g[c], errors="coerce").to_numpy(float)
                    row[c] = float(np.nanmean(v)) if np.isfinite(v).any() else np.nan
                else:
                    vals = list(dict.fromkeys(g[c]))
                    row[c] = vals[0] if len(vals) == 1 else ", ".join(map(str, vals))
            row["seeds"] = len(g)
            for c in se_cols:
                row[f"{c}_se_seed"] = seed_se(pd.to_numeric(g[c], errors="coerce").to_numpy(float))
            rows.append(row)
    if not rows:
        return table
    out = pd.concat([table, pd.DataFrame(rows)], ignore_index=True)
    return out


def recovery_over_seeds(episodes, reference: str, seeds: Sequence[str], n_boot: int = 1000, seed: int = 0, by: str = "family") -> pd.DataFrame:
    """The recovery score against a baseline run over ``seeds``: :func:`recovery_table`
    with each seed as the reference, then per (``by``, method) the mean over the seeds
    (``recovery``, ``pairs``, ``recovered``: means; ``recovery_se``: the seeds' mean
    bootstrap SE) with ``recovery_se_seed``; the seeds' own rows are left out.
    ``reference`` names the result's ``reference`` column."""
    parts = []
    for s in seeds:
        t = recovery_table(episodes, reference=s, n_boot=n_boot, seed=seed, by=by)
        parts.append(t[~t["method"].isin(seeds)].assign(reference=s))
    cols = [by, "method", "pairs", "recovered", "recovery", "recovery_se"]
    t = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=cols + ["reference"])
    if t.empty:
        return pd.DataFrame(columns=cols + ["reference", "seeds", "recovery_se_seed"])
    rows = []
    for (key, m), g in t.groupby([by, "method"], sort=False):
        v = g["recovery"].to_numpy(float)
        rows.append({by: key, "method": m, "pairs": float(g["pairs"].mean()), "recovered": float(g["recovered"].mean()), "recovery": float(v.mean()),
                     "recovery_se": float(g["recovery_se"].mean()), "reference": reference, "seeds": len(g),
                     "recovery_se_seed": float(np.std(v, ddof=1) / np.sqrt(len(v))) if len(v) > 1 else np.nan})  # fmt: skip
    return pd.DataFrame(rows)


# ----------------------------------------------------------------------------- summary.json


def _clean(v):
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, np.ndarray):
        return [_clean(x) for x in v.tolist()]
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating, float)):
        return float(v) if np.isfinite(v) else None
    if isinstance(v, (np.bool_,)):
        return bool(v)
    return v


def records(table: pd.DataFrame) -> list[dict[str, Any]]:
    """A table as JSON-ready records (NaN and inf -> None)."""
    return _clean(table.to_dict("records"))


def to_jsonable(obj) -> Any:
    """Nested dicts / lists / DataFrames / numpy values -> plain JSON values."""
    if isinstance(obj, pd.DataFrame):
        return records(obj)
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    return _clean(obj)
