"""`rip report DIR`: the paper's tables and figures, rebuilt from a run's stored tables.

Reads ``episodes.parquet`` / ``steps.parquet`` (``rip_core.bench.runner``); the statistics
are ``rip_core.bench.stats`` (definitions there). Writes to ``DIR/report`` (or ``out``):

* ``report.md``: Table carnovel (AbnormalTurns, Hills, Roundabouts: Success, Infra/km),
  the Appendix B tables (every family: Success, Infra/km, Distance), each cell
  ``mean ± task-clustered bootstrap s.e.`` with the best learned method in bold; paired
  per-scene differences (each RIP method - DIM, RIP-WCM - RIP-BCM, RIP-MA - RIP-BCM) with
  clustered SEs and a sign test over tasks; window-maximum detection (AUROC / AUPRC of
  every per-decision score for an infraction within 4 s: pooled, within task, by kind);
  the crash analysis over the whole 4-s window; the retention curve (R-AUC) of handing
  decisions to the expert; the recovery score; cost; the failed episodes.
* ``summary.json``: every number of those tables (NaN as null), plus the retention
  curves on a 101-point grid.
* ``carnovel.csv`` (per family and method), ``per_task.csv``, ``paired.csv``,
  ``detection.csv`` (pooled), ``detection_within_task.csv``, ``detection_by_kind.csv``,
  ``crash.csv``, ``retention.csv``, ``recovery.csv``, ``cost.csv``, ``objective.csv`` (who decides: operator
  disagreement and goal-argmax shares per family and method): the same tables as CSV.
* ``detection.png`` (Figure detection), ``retention.png`` and ``success_heatmap.png``.

Infractions per km are the total infractions over the total km driven in a cell (the
paper prints "x 1e-3"; ours are plain per-km counts). The autopilot is the privileged
expert: shown for reference, never bold.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..names import RIP_AGENT_NAMES
from . import stats
from .runner import BenchError, load_tables

METHOD_ORDER = ("cil", *RIP_AGENT_NAMES, "autopilot")  # the paper's table order: CIL, DIM, the RIP operators, the expert
DISPLAY = {
    "cil": "CIL",
    "dim": "DIM",
    "rip-bcm": "RIP-BCM (baseline)",
    "rip-ma": "RIP-MA (ours)",
    "rip-wcm": "RIP-WCM (ours)",
    "rip-cvar": "RIP-CVaR",
    "rip-mv": "RIP-MV",
    "autopilot": "Autopilot (privileged expert)",
}
FAMILY_ORDER = ("Town", "AbnormalTurns", "BusyTown", "Hills", "Roundabouts")
MAIN_FAMILIES = ("AbnormalTurns", "Hills", "Roundabouts")  # the paper's Table carnovel
REFERENCE = ("autopilot",)  # shown, never bold


def _order(values, order):
    values = list(dict.fromkeys(values))
    return [v for v in order if v in values] + sorted(v for v in values if v not in order)


def _fmt(v: float, se: float, digits: int) -> str:
    if v is None or not np.isfinite(v):
        return "-"
    se_s = f"{se:.{digits}f}" if se is not None and np.isfinite(se) else "-"
    return f"{v:.{digits}f} ± {se_s}"


# metric -> (column, s.e. column, digits, higher is better, header)
METRICS = {
    "success": ("success", "success_se", 2, True, "Success ↑ (%)"),
    "infra_km": ("infra_km", "infra_km_se", 2, False, "Infra/km ↓"),
    "distance": ("distance", "distance_se", 0, True, "Distance ↑ (m)"),
}


def family_markdown(table, families, metric_keys, methods) -> str:
    """One Markdown table: a row per method, (family x metric) columns, best in bold."""
    head = ["Methods"]
    for f in families:
        n_tasks = table.attrs.get("tasks_per_family", {}).get(f)
        trials = table.attrs.get("trials")
        scenes = f" ({n_tasks} × {trials})" if n_tasks and trials else ""
        head += [f"{f}{scenes if i == 0 else ''} {METRICS[m][4]}" for i, m in enumerate(metric_keys)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" + "---:|" * (len(head) - 1)]
    cell = {(r["family"], r["method"]): r for r in table.to_dict("records")}
    best: dict[tuple[str, str], float] = {}
    for f in families:
        for m in metric_keys:
            col, _, digits, higher, _ = METRICS[m]
            vals = [round(cell[(f, me)][col], digits) for me in methods if (f, me) in cell and me not in REFERENCE and np.isfinite(cell[(f, me)][col])]
            if vals:
                best[(f, m)] = max(vals) if higher else min(vals)
    for me in methods:
        row = [DISPLAY.get(me, me)]
        for f in families:
            for m in metric_keys:
                col, se_col, digits, _, _ = METRICS[m]
                r = cell.get((f, me))
                if r is None:
                    row.append("-")
                    continue
                s = _fmt(r[col], r[se_col], digits)
                if me not in REFERENCE and (f, m) in best and np.isfinite(r[col]) and round(r[col], digits) == best[(f, m)]:
                    s = f"**{s}**"
                row.append(s)
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def _run_meta(run_dir: Path) -> dict[str, Any]:
    p = run_dir / "run.json"
    try:
        return json.loads(p.read_text()) if p.exists() else {}
    except (OSError, ValueError):
        return {}


def _failed_counts(episodes, by: str):
    g = episodes.assign(_failed=(episodes["status"] != "ok").astype(int)).groupby([by, "method"])["_failed"].sum()
    return g


def _with_failed(table, episodes, by: str):
    f = _failed_counts(episodes, by)
    table = table.copy()
    table.insert(table.columns.get_loc("n") + 1, "failed", [int(f.get((k, m), 0)) for k, m in zip(table[by], table["method"])])
    return table


def cost_table(episodes, methods):
    """Per method, the mean per-episode simulated time, wall time, CPU time and plan time."""
    import pandas as pd

    ok = episodes[episodes["status"] == "ok"]
    rows = []
    for me in methods:
        g = ok[ok["method"] == me]
        if len(g):
            row = {"method": me, "episodes": len(g)}
            for c in ("duration_s", "wall_s", "cpu_s", "plan_ms_mean"):
                row[c] = float(pd.to_numeric(g[c], errors="coerce").mean()) if c in g else float("nan")
            rows.append(row)
    return pd.DataFrame(rows, columns=["method", "episodes", "duration_s", "wall_s", "cpu_s", "plan_ms_mean"])


def build_report(run_dir, out=None, n_boot: int = 1000, seed: int = 0, horizon_s: float = 4.0) -> dict[str, str]:
    """Write the report files; returns {name: path}."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise BenchError(f"{run_dir}: no such folder")
    episodes, steps = load_tables(run_dir)
    if episodes.empty:
        raise BenchError(f"{run_dir}: the run holds no episodes yet")
    out = Path(out) if out else run_dir / "report"
    out.mkdir(parents=True, exist_ok=True)
    meta = _run_meta(run_dir)
    methods = _order(episodes["method"], METHOD_ORDER)
    families = _order(episodes["family"], FAMILY_ORDER)
    paths: dict[str, str] = {}
    prep = stats.prepare(episodes, steps)
    n_boot_det = min(n_boot, 200)  # the detection and retention bootstraps recompute a ranking each time

    def rank(table, cols):
        order = {c: {v: i for i, v in enumerate(o)} for c, o in cols.items()}
        return table.sort_values(list(cols), key=lambda c: c.map(order[c.name]), kind="mergesort").reset_index(drop=True)

    # -- success / infractions / distance: task-clustered SEs ----------------------------------
    fam = _with_failed(stats.family_table(prep, n_boot=n_boot, seed=seed), episodes, "family")
    fam = rank(fam, {"family": families, "method": methods})
    fam.attrs["tasks_per_family"] = episodes.groupby("family")["task"].nunique().to_dict()
    trials = episodes.groupby(["task", "method"])["trial"].nunique()
    fam.attrs["trials"] = int(trials.max()) if len(trials) and trials.min() == trials.max() else None
    per_task = _with_failed(stats.family_table(prep, by="task", n_boot=n_boot, seed=seed), episodes, "task")
    paired = stats.paired_differences(prep, n_boot=n_boot, seed=seed)
    # -- detection (window maximum), crash window, retention, recovery -------------------------
    samples: dict = {}
    by_method = {"method": methods, "score": prep.scores}
    det = {k: rank(v, by_method) for k, v in stats.detection_tables(prep, horizon_s, n_boot=n_boot_det, seed=seed, samples=samples).items()}
    crash = rank(stats.crash_window_table(prep, horizon_s, n_boot=n_boot_det, seed=seed, samples=samples), by_method)
    ret, curves = stats.retention_table(prep, n_boot=n_boot_det, seed=seed)
    ret = rank(ret, by_method)
    rec = stats.recovery_table(episodes, n_boot=n_boot, seed=seed)
    cost = cost_table(episodes, methods)
    obj = stats.objective_table(prep, steps, n_boot=n_boot, seed=seed)
    if not obj.empty:
        obj = rank(obj, {"family": families, "method": methods})
    tables = {
        "carnovel.csv": fam, "per_task.csv": per_task, "paired.csv": paired, "detection.csv": det["pooled"],
        "detection_within_task.csv": det["within_task"], "detection_by_kind.csv": det["by_kind"], "crash.csv": crash,
        "retention.csv": ret, "recovery.csv": rec, "cost.csv": cost, "objective.csv": obj,
    }  # fmt: skip
    for name, t in tables.items():
        t.to_csv(out / name, index=False)
        paths[name] = str(out / name)

    # -- figures -----------------------------------------------------------------------------
    paths["detection.png"] = str(detection_figure(samples, crash, methods, out / "detection.png", horizon_s))
    paths["retention.png"] = str(retention_figure(curves, ret, methods, out / "retention.png"))
    paths["success_heatmap.png"] = str(success_heatmap(per_task, methods, out / "success_heatmap.png"))

    # -- summary.json: every number of the tables ----------------------------------------------
    grid = np.linspace(0.0, 1.0, 101)
    failed = episodes[episodes["status"] != "ok"]
    summary = {
        "run": str(run_dir),
        "settings": meta.get("settings", {}),
        "report": {"n_boot": n_boot, "n_boot_detection": n_boot_det, "seed": seed, "horizon_s": horizon_s,
                   "se": "task-clustered two-stage bootstrap: tasks of the group with replacement, then the trials (episodes, pairs) of each drawn task with replacement"},
        "episodes": {"total": len(episodes), "failed_runs": len(failed), "tasks": int(episodes["task"].nunique()), "methods": methods, "families": families,
                     "tasks_per_family": fam.attrs["tasks_per_family"], "trials": fam.attrs["trials"]},
        "scores": {k: stats.score_label(k) for k in prep.scores},
        "family": fam, "per_task": per_task, "paired": paired,
        "detection": {"pooled": det["pooled"], "within_task": det["within_task"], "by_kind": det["by_kind"]},
        "crash_window": crash, "retention": ret,
        "retention_curves": [{"method": m, "score": sc, "share": grid, "success": np.interp(grid, c.share, c.success)} for (m, sc), c in curves.items()],
        "recovery": rec, "cost": cost, "objective": obj,
        "failed_runs": failed[["task", "method", "trial", "error"]] if len(failed) else [],
    }  # fmt: skip
    (out / "summary.json").write_text(json.dumps(stats.to_jsonable(summary), indent=1, default=str))
    paths["summary.json"] = str(out / "summary.json")

    # -- markdown ----------------------------------------------------------------------------
    md = _markdown(run_dir, meta, episodes, fam, families, methods, det, crash, paired, ret, rec, cost, horizon_s, n_boot, n_boot_det, seed, obj)
    (out / "report.md").write_text(md)
    paths["report.md"] = str(out / "report.md")
    return paths


def _p(v) -> str:
    if v is None or not np.isfinite(v):
        return "-"
    return f"{v:.3f}" if v >= 0.001 else f"{v:.1e}"


def _markdown(run_dir, meta, episodes, fam, families, methods, det, crash, paired, ret, rec, cost, horizon_s, n_boot, n_boot_det, seed, obj=None) -> str:
    st = meta.get("settings", {})
    inv = meta.get("invocations", [])
    failed = episodes[episodes["status"] != "ok"]
    H = f"{horizon_s:g}"
    L = [f"# CARNOVEL-HE benchmark: {run_dir}", ""]
    L.append(f"{len(episodes)} episodes ({len(failed)} failed runs, left out of the metrics): {episodes['task'].nunique()} tasks × {len(methods)} methods × up to {int(episodes['trial'].max()) + 1} trials.")
    cut = st.get("max_seconds")
    L.append(f"Settings: seed {st.get('seed')}, planner {st.get('planner')} {st.get('planner_kwargs') or ''}, episodes " + (f"**cut at {cut:g} simulated s** (the autopilot needs 20-120 s per route, so success counts only routes finished by the cut)" if cut else "run to the task's time limit") + ".")
    if st.get("checkpoint"):
        L.append(f"Ensemble: `{st['checkpoint']['path']}` (sha256 {st['checkpoint']['sha256'][:12]}).")
    if inv:
        wall = sum(float(i.get("wall_s") or 0) for i in inv)
        m = inv[-1].get("machine", {})
        L.append(f"Wall time: {wall:.0f} s over {len(inv)} invocation(s); last on {m.get('host')} ({m.get('cpus')} CPUs, load {m.get('load_avg')}), executor {inv[-1].get('executor')}.")
    L.append(
        f"Errors (±) are task-clustered bootstrap standard errors ({n_boot} resamples, seed {seed}): the tasks of a family are drawn with replacement, "
        "then the trials of each drawn task, because trials of one task share its map and are not independent. (Earlier reports resampled episodes; "
        "those narrower errors are kept as `*_se_episode` in `carnovel.csv` and `summary.json`.) With one task in a family the error covers trial noise only. "
        "Infra/km: total infractions / total km driven. Bold: best learned method; the autopilot is the privileged expert (reference). "
        "Every number below is also in `summary.json`."
    )
    L.append("")
    L.append(
        "Operator names follow the paper's equations: RIP-WCM aggregates with min_k log q_k (the worst case), RIP-BCM with max_k log q_k (the best case). "
        "The authors' public code computes WCM as -max_k(-log q_k), i.e. the best case, and BCM as the worst case: its labels are swapped against the equations, "
        "so this project's BCM is the code's \"WCM\" and the other way round."
    )
    L.append("")
    main = [f for f in MAIN_FAMILIES if f in families]
    if main:
        L += ["## Table carnovel", "", family_markdown(fam, main, ["success", "infra_km"], methods), ""]
    L += ["## Appendix B: all families", ""]
    for i in range(0, len(families), 2):
        L += [family_markdown(fam, families[i : i + 2], ["success", "infra_km", "distance"], methods), ""]
    L += ["## Paired differences on the same scenes", ""]
    if paired.empty:
        L.append("Needs two of the compared methods (each RIP method - DIM, RIP-WCM - RIP-BCM, RIP-MA - RIP-BCM) in the run.")
    else:
        L.append(
            "Every method drives the same seeded scenes of a (task, trial), so differences are taken per scene. Success diff: percentage points, method - reference, "
            "over the scenes both finished, ± task-clustered bootstrap SE (tasks, then scene pairs within each task). Tasks +/−/=: tasks where the method's success "
            "(mean over that task's scenes) is higher / lower / equal. Sign p: exact two-sided sign test over tasks, ties dropped. "
            "Infra/km diff: the difference of the two infra/km ratios; its sign test counts a task as better when the method has fewer infractions per km."
        )
        L.append("")
        L += ["| Family | Method − reference | Tasks | Scenes | Success diff (pp) | Tasks +/−/= | Sign p | Infra/km diff | Sign p (infra) |", "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
        fams = _order(paired["family"], FAMILY_ORDER + ("all",))
        for f in fams:
            for r in paired[paired["family"] == f].to_dict("records"):
                name = f"{_short(r['method'])} − {_short(r['reference'])}"
                L.append(f"| {f} | {name} | {r['tasks']} | {r['pairs']} | {_fmt(r['success_diff'], r['success_diff_se'], 1)} | {r['tasks_better']}/{r['tasks_worse']}/{r['tasks_tied']} | {_p(r['sign_p'])} | {_fmt(r['infra_km_diff'], r['infra_km_diff_se'], 2)} | {_p(r['infra_sign_p'])} |")
        bad = paired[paired["family"] == "all"]["unpaired"].sum() if (paired["family"] == "all").any() else paired["unpaired"].sum()
        if bad:
            L += ["", f"{int(bad)} (task, trial) pairs were left out: their two episodes ran with different seeds."]
    L.append("")
    L += ["## Who decides between plans: the operator or the goal term", ""]
    if obj is None or obj.empty:
        L.append("The steps table holds no objective diagnostics (a run from before they were recorded, or no learned planner).")
    else:
        L.append(
            "Per decision the planner records, from its final candidate set: whether single, BCM, MA and WCM, each maximising the same objective, "
            "would not all choose the same plan (operators disagree), and whether the goal term alone would pick y* (goal argmax = y*). "
            "Shares over decisions, ± task-clustered bootstrap SE (tasks, then episodes). Goal and prior: medians of y*'s goal term w_G log p(G|y*) "
            "and aggregated prior (+)_k log q_k(y*|x), in nats. Table: `objective.csv`."
        )
        L += ["", "| Family | Method | Tasks | Decisions | Operators disagree | Goal argmax = y* | Goal term (median) | Prior term (median) |", "|---|---|---:|---:|---:|---:|---:|---:|"]
        for r in obj.to_dict("records"):
            L.append(
                f"| {r['family']} | {DISPLAY.get(r['method'], r['method'])} | {r['tasks']} | {r['decisions']} | {_fmt(100 * r['op_disagree'], 100 * r['op_disagree_se'], 1)} % | "
                f"{_fmt(100 * r['goal_argmax_is_choice'], 100 * r['goal_argmax_is_choice_se'], 1)} % | {_num_f(r['goal_term_median'], 2)} | {_num_f(r['prior_term_median'], 2)} |"
            )
    L.append("")
    L += ["## Detection score (window maximum)", ""]
    L.append(
        f"Each per-decision score is summarised by its maximum over a {H}-s window. Positive: one window per infraction (the decisions in the {H} s before and up to it, "
        f"(t - {H} s, t]). Negative: a {H}-s window of decisions none of which has an infraction within {H} s ahead (runs of such decisions cut into whole {H}-s windows; "
        f"decisions of a run cut by `--max-seconds` whose {H} s were not observed are left out). AUROC: P(positive window's max > negative window's), ties half; "
        "AUPRC: average precision, base rate = positives / windows. Pooled: all windows of a method, ± task-clustered bootstrap SE "
        f"({n_boot_det} resamples: tasks, then episodes). Within task: AUROC/AUPRC inside each task with both classes, averaged over those tasks, ± SD / sqrt(tasks). "
        "Short: infractions less than one window into the episode (their window holds fewer decisions; kept)."
    )
    L.append("")
    pooled = det["pooled"]
    if pooled.empty:
        L.append("No method with a per-decision score was run (or no window had both classes).")
    else:
        wt = {(r["method"], r["score"]): r for r in det["within_task"].to_dict("records")}
        L += ["| Method | Score | Positives (short) | Negatives | Base rate | AUROC pooled | AUPRC pooled | AUROC within task (tasks) | AUPRC within task |", "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
        for r in pooled.to_dict("records"):
            w = wt.get((r["method"], r["score"]), {})
            L.append(
                f"| {DISPLAY.get(r['method'], r['method'])} | {stats.score_label(r['score'])} | {r['positives']} ({r['short']}) | {r['negatives']} | {_num_f(r['base_rate'], 3)} | "
                f"{_fmt(r['auroc'], r['auroc_se'], 3)} | {_fmt(r['auprc'], r['auprc_se'], 3)} | {_fmt(w.get('auroc'), w.get('auroc_se'), 3)} ({w.get('tasks', 0)}) | {_fmt(w.get('auprc'), w.get('auprc_se'), 3)} |"
            )
        bk = det["by_kind"]
        if not bk.empty:
            L += ["", "### By infraction kind", "", f"The positives of one kind against all negative windows (the same negatives as above).", ""]
            L += ["| Method | Score | Kind | Positives | Base rate | AUROC | AUPRC |", "|---|---|---|---:|---:|---:|---:|"]
            for r in bk.to_dict("records"):
                L.append(f"| {DISPLAY.get(r['method'], r['method'])} | {stats.score_label(r['score'])} | {r['kind']} | {r['positives']} | {_num_f(r['base_rate'], 3)} | {_fmt(r['auroc'], r['auroc_se'], 3)} | {_fmt(r['auprc'], r['auprc_se'], 3)} |")
    L += ["", f"### Crash analysis over the {H}-s window (Figure detection)", ""]
    L.append(
        f"Crashes: collisions and off-road exits. Each crash is scored by the maximum over the whole {H}-s window before it, against the negative windows above. "
        "Median episode: the median over crashes of the crash episode's own median score. For comparison, the single point earlier reports used: "
        f"the score of the last decision at or before t - {H} s, against every decision with no infraction within {H} s (early: crashes with no decision that far back)."
    )
    L.append("")
    if crash.empty:
        L.append("No method with a per-decision score was run.")
    else:
        L += ["| Method | Score | Crashes (short) | Negatives | Median window max, crash | Median window max, negative | Median episode | AUROC crash vs negative | Point median (early) | Point AUROC |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for r in crash.to_dict("records"):
            L.append(
                f"| {DISPLAY.get(r['method'], r['method'])} | {stats.score_label(r['score'])} | {r['crashes']} ({r['short']}) | {r['negatives']} | {_num(r['median_crash'])} | {_num(r['median_negative'])} | "
                f"{_num(r['median_episode'])} | {_fmt(r['auroc'], r['auroc_se'], 3)} | {_num(r['point_median'])} ({r['point_early']}) | {_num(r['point_auroc'], 3)} |"
            )
    L += ["", "![detection](detection.png)", "", "## Retention: handing decisions to the expert", ""]
    L.append(
        "An offline estimate from the closed-loop runs. For a threshold tau, an episode is handed to the expert (the autopilot) at its first decision whose score is >= tau, "
        "and the expert drives every later decision; the share handed over counts those decisions among all the method's recorded decisions. A handed-over episode takes the "
        "expert's outcome on the same scene when the hand-over comes before the failure (the first collision or off-road exit, or the end of an episode that failed otherwise); "
        "otherwise it keeps its own. tau runs through every score value, from share 0 (the method alone) to share 1 (the expert alone). R-AUC: the area under success (%) against "
        f"the share (higher is better), ± task-clustered bootstrap SE; random: the mean R-AUC of 20 seeded i.i.d. uniform scores. Optimistic for the hand-over: the expert is "
        "assumed to recover any scene it is given before the failure, and an episode keeps its recorded length."
    )
    L.append("")
    if ret.empty:
        L.append("No method with a per-decision score was run.")
    else:
        share_cols = [c for c in ret.columns if c.startswith("success_at_")]
        L += ["| Method | Score | Episodes | Success alone | Expert alone | R-AUC | R-AUC random | " + " | ".join(f"Success at {c.rsplit('_', 1)[1]} % handed" for c in share_cols) + " |", "|---|---|---:|---:|---:|---:|---:|" + "---:|" * len(share_cols)]
        for r in ret.to_dict("records"):
            L.append(
                f"| {DISPLAY.get(r['method'], r['method'])} | {stats.score_label(r['score'])} | {r['episodes']} | {_num_f(r['success_own'], 1)} | {_num_f(r['success_expert'], 1)} | "
                f"{_fmt(r['r_auc'], r['r_auc_se'], 1)} | {_num_f(r['r_auc_random'], 1)} | " + " | ".join(_num_f(r[c], 1) for c in share_cols) + " |"
            )
        if any(not str(e).endswith("autopilot") for e in ret["expert"]):
            L += ["", "The autopilot did not drive every scene of this run: scenes it did not drive count as expert successes."]
    L += ["", "![retention](retention.png)", "", "## Recovery score", ""]
    if rec.empty:
        L.append("Needs `dim` in the run and at least one (task, trial) where it did not succeed.")
    else:
        L.append("Among the (task, trial) pairs where DIM (uncertainty-unaware) did not succeed, the share each method completed (%), ± bootstrap s.e. over those pairs. DIM is 0 by construction.")
        L.append("")
        groups = _order(rec["family"], FAMILY_ORDER + ("all",))
        L += ["| Method | " + " | ".join(f"{g} (pairs)" for g in groups) + " |", "|---|" + "---:|" * len(groups)]
        cell = {(r["family"], r["method"]): r for r in rec.to_dict("records")}
        for me in methods:
            row = [DISPLAY.get(me, me)]
            for g in groups:
                r = cell.get((g, me))
                row.append(f"{_fmt(r['recovery'], r['recovery_se'], 1)} ({r['pairs']})" if r else "-")
            L.append("| " + " | ".join(row) + " |")
    L += ["", "## Cost", "", "Per episode, mean over this run's finished episodes (wall time includes the machine's other load).", ""]
    L += ["| Method | Episodes | Simulated s | Wall s | CPU s | Plan ms per decision |", "|---|---:|---:|---:|---:|---:|"]
    for r in cost.to_dict("records"):
        L.append(f"| {DISPLAY.get(r['method'], r['method'])} | {r['episodes']} | " + " | ".join(_num_f(r[c], d) for c, d in zip(("duration_s", "wall_s", "cpu_s", "plan_ms_mean"), (1, 2, 2, 1))) + " |")
    L += ["", "## Per task", "", "Success (%) per task and method, ± bootstrap s.e. over the task's trials: `per_task.csv`.", "", "![success per task](success_heatmap.png)", ""]
    if len(failed):
        L += ["## Failed runs", "", "| Task | Method | Trial | Error |", "|---|---|---:|---|"]
        for r in failed.head(30).to_dict("records"):
            L.append(f"| {r['task']} | {r['method']} | {r['trial']} | {str(r['error']).replace('|', '/')} |")
        if len(failed) > 30:
            L.append(f"| ... | | | {len(failed) - 30} more in episodes.csv |")
        L.append("")
    return "\n".join(L)


def _legend_or_note(ax, drew: bool, empty: str) -> None:
    """The legend of the curves drawn on ``ax``, or ``empty`` in its middle if none was."""
    if drew:
        ax.legend(fontsize=8, loc="lower right")
    else:
        ax.text(0.5, 0.5, empty, ha="center", va="center", transform=ax.transAxes)


def _short(method: str) -> str:
    return DISPLAY.get(method, method).split(" (")[0]


def _num_f(v, digits: int) -> str:
    return f"{v:.{digits}f}" if v is not None and np.isfinite(v) else "-"


def _num(v, digits: int = 3) -> str:
    return f"{v:.{digits}g}" if v is not None and np.isfinite(v) else "-"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _score_tr(score: str):
    if score == "u":
        return (lambda v: np.log10(np.maximum(np.asarray(v, float), 1e-6))), "log10 u(y*)"
    return (lambda v: np.asarray(v, float)), stats.score_label(score)


def detection_figure(samples: dict, crash, methods, path: Path, horizon_s: float = 4.0) -> Path:
    """Figure detection from the window maxima (``stats.window_samples``): the ROC of u(y*)
    for an infraction (every method with u), and the crash windows against the negative
    windows for RIP's u(y*) (blue) and DIM's NLL (orange)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.3))
    ax = axes[0]
    ax.plot([0, 1], [0, 1], color="0.7", lw=1, ls="--")
    drew = False
    w_u = samples.get("u")
    for me in methods:
        if w_u is None or me in ("cil", "autopilot"):
            continue
        g = w_u[w_u["method"] == me]
        y = g["label"].to_numpy(bool)
        fpr, tpr = stats.roc_curve(g["value"].to_numpy(float), y)
        if len(fpr):
            ax.plot(fpr, tpr, lw=1.5, label=f"{DISPLAY.get(me, me)} (AUROC {stats.auroc(g['value'], y):.2f})")
            drew = True
    ax.set(xlabel="false positive rate", ylabel="true positive rate", title=f"max u(y*) over {horizon_s:g} s: infraction vs none", xlim=(0, 1), ylim=(0, 1))
    _legend_or_note(ax, drew, "no windows with both classes")
    have = {(r["method"], r["score"]) for r in crash.to_dict("records")} if len(crash) else set()
    rip = next((k for k in (("rip-wcm", "u"), ("rip-ma", "u")) if k in have), next((k for k in sorted(have) if k[0].startswith("rip") and k[1] == "u"), None))
    for ax, key, colour in ((axes[1], rip, "#0072BD"), (axes[2], ("dim", "nll"), "#D95319")):
        if key is None or key not in have or samples.get(key[1]) is None:
            ax.text(0.5, 0.5, f"{'RIP u(y*)' if colour == '#0072BD' else 'DIM NLL'}: not in this run", ha="center", va="center", transform=ax.transAxes)
            ax.set_axis_off()
            continue
        w = samples[key[1]]
        w = w[w["method"] == key[0]]
        tr, xl = _score_tr(key[1])
        cr = tr(w[w["label"] & w["kinds"].map(lambda ks: any(k in ("collision", "offroad") for k in ks))]["value"])
        neg = tr(w[~w["label"]]["value"])
        allv = np.r_[neg, cr]
        allv = allv[np.isfinite(allv)]
        bins = np.linspace(allv.min(), allv.max(), 31) if len(allv) and allv.min() < allv.max() else 10
        if len(neg):
            ax.hist(neg, bins=bins, density=True, color="0.75", label=f"no infraction within {horizon_s:g} s ({len(neg)} windows)")
        if len(cr):
            ax.hist(cr, bins=bins, density=True, color=colour, alpha=0.75, label=f"{horizon_s:g} s before a crash ({len(cr)})")
        else:
            ax.text(0.5, 0.9, "no crashes recorded", ha="center", transform=ax.transAxes)
        r = crash[(crash["method"] == key[0]) & (crash["score"] == key[1])].iloc[0]
        ax.set(xlabel=f"window max of {xl}", ylabel="density", title=f"{_short(key[0])}: crash windows" + (f", AUROC {r['auroc']:.2f}" if np.isfinite(r["auroc"]) else ""))
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def retention_figure(curves: dict, ret, methods, path: Path) -> Path:
    """Success (%) against the share of decisions handed to the expert, per method, for
    every score (``stats.retention_curve``)."""
    plt = _plt()
    scores = list(dict.fromkeys(sc for _, sc in curves)) or ["u"]
    fig, axes = plt.subplots(1, len(scores), figsize=(5.5 * len(scores), 4.3), squeeze=False)
    for ax, sc in zip(axes[0], scores):
        drew = False
        for me in methods:
            c = curves.get((me, sc))
            if c is None or not len(c.share):
                continue
            ax.plot(100 * c.share, c.success, lw=1.5, label=f"{_short(me)} (R-AUC {c.r_auc:.1f})")
            drew = True
        ax.set(xlabel="decisions handed to the expert (%)", ylabel="success (%)", title=f"retention by {stats.score_label(sc)}", xlim=(0, 100), ylim=(0, 102))
        _legend_or_note(ax, drew, "no method with this score")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def success_heatmap(per_task, methods, path: Path) -> Path:
    """Success (%) per task (rows, grouped by family) and method (columns)."""
    from ..world.tasks import get_task

    plt = _plt()
    tasks = sorted(per_task["task"].unique(), key=lambda t: (FAMILY_ORDER.index(get_task(t).family) if get_task(t).family in FAMILY_ORDER else 99, get_task(t).index))
    grid = np.full((len(tasks), len(methods)), np.nan)
    for r in per_task.to_dict("records"):
        grid[tasks.index(r["task"]), methods.index(r["method"])] = r["success"]
    fig, ax = plt.subplots(figsize=(1.3 * len(methods) + 2.5, 0.32 * len(tasks) + 1.6))
    im = ax.imshow(grid, cmap="RdYlGn", vmin=0, vmax=100, aspect="auto")
    for i in range(len(tasks)):
        for j in range(len(methods)):
            if np.isfinite(grid[i, j]):
                ax.text(j, i, f"{grid[i, j]:.0f}", ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(methods)), [DISPLAY.get(m, m).split(" (")[0] for m in methods], rotation=30, ha="right")
    ax.set_yticks(range(len(tasks)), tasks, fontsize=7)
    ax.set_title("success per task (%)")
    fig.colorbar(im, ax=ax, fraction=0.04)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
