"""`rip report DIR`: the paper's tables and figures, rebuilt from a run's stored tables.

Reads ``episodes.parquet`` / ``steps.parquet`` (``rip_core.bench.runner``) and writes to
``DIR/report`` (or ``out``):

* ``report.md``: Table carnovel (AbnormalTurns, Hills, Roundabouts: Success, Infra/km),
  the Appendix B tables (every family: Success, Infra/km, Distance), each cell
  ``mean ± bootstrap s.e.`` with the best learned method in bold; the detection score
  (AUROC / AUPRC of u(y*) for an infraction within 4 s, with the base rate), the crash
  analysis of Figure detection, the recovery score, and the failed episodes.
* ``carnovel.csv`` (per family and method), ``per_task.csv``, ``detection.csv``,
  ``crash.csv``, ``recovery.csv``: the same numbers, machine-readable.
* ``detection.png`` (Figure detection) and ``success_heatmap.png`` (per-task success).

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
from . import metrics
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


def per_task_table(episodes, n_boot: int, seed: int):
    """Success / infractions / distance per (task, method)."""
    return metrics.family_table(episodes, n_boot=n_boot, seed=seed, by="task")


def _run_meta(run_dir: Path) -> dict[str, Any]:
    p = run_dir / "run.json"
    try:
        return json.loads(p.read_text()) if p.exists() else {}
    except (OSError, ValueError):
        return {}


def build_report(run_dir, out=None, n_boot: int = 1000, seed: int = 0, horizon_s: float = 4.0) -> dict[str, str]:
    """Write the report files; returns {name: path}."""
    import pandas as pd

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

    # -- success / infractions / distance -------------------------------------------------------
    fam = metrics.family_table(episodes, n_boot=n_boot, seed=seed)
    fam.attrs["tasks_per_family"] = episodes.groupby("family")["task"].nunique().to_dict()
    trials = episodes.groupby(["task", "method"])["trial"].nunique()
    fam.attrs["trials"] = int(trials.max()) if len(trials) and trials.min() == trials.max() else None
    fam = fam.sort_values(["family", "method"], key=lambda c: c.map({v: i for i, v in enumerate(families if c.name == "family" else methods)})).reset_index(drop=True)
    fam.to_csv(out / "carnovel.csv", index=False)
    paths["carnovel.csv"] = str(out / "carnovel.csv")
    per_task = per_task_table(episodes, n_boot, seed)
    per_task.to_csv(out / "per_task.csv", index=False)
    paths["per_task.csv"] = str(out / "per_task.csv")

    # -- detection, crash analysis, recovery --------------------------------------------------
    labels = metrics.decision_labels(episodes, steps, horizon_s)
    det = metrics.detection_table(episodes, steps, horizon_s, n_boot=min(n_boot, 200), seed=seed, labels=labels)
    det.to_csv(out / "detection.csv", index=False)
    paths["detection.csv"] = str(out / "detection.csv")
    crash_rows, crash = [], {}
    for me in methods:
        if me in ("cil", "autopilot") or labels[labels["method"] == me]["u"].isna().all():
            continue
        for score in ("u", "nll") if me == "dim" else ("u",):
            c = metrics.crash_analysis(episodes, steps, me, score, horizon_s, labels=labels)
            crash[(me, score)] = c
            crash_rows.append({k: c[k] for k in ("method", "score", "crashes", "early", "median_crash", "median_rest", "auroc")} | {"rest": len(c["rest"])})
    crash_df = pd.DataFrame(crash_rows, columns=["method", "score", "crashes", "early", "rest", "median_crash", "median_rest", "auroc"])
    crash_df.to_csv(out / "crash.csv", index=False)
    paths["crash.csv"] = str(out / "crash.csv")
    rec = metrics.recovery_table(episodes, n_boot=n_boot, seed=seed)
    rec.to_csv(out / "recovery.csv", index=False)
    paths["recovery.csv"] = str(out / "recovery.csv")

    # -- figures -----------------------------------------------------------------------------
    paths["detection.png"] = str(detection_figure(labels, crash, methods, out / "detection.png", horizon_s))
    paths["success_heatmap.png"] = str(success_heatmap(per_task, methods, out / "success_heatmap.png"))

    # -- markdown ----------------------------------------------------------------------------
    md = _markdown(run_dir, meta, episodes, fam, families, methods, det, crash_df, rec, horizon_s, n_boot, seed)
    (out / "report.md").write_text(md)
    paths["report.md"] = str(out / "report.md")
    return paths


def _markdown(run_dir, meta, episodes, fam, families, methods, det, crash_df, rec, horizon_s, n_boot, seed) -> str:
    st = meta.get("settings", {})
    inv = meta.get("invocations", [])
    ok = episodes[episodes["status"] == "ok"]
    failed = episodes[episodes["status"] != "ok"]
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
    L.append(f"Errors are bootstrap standard errors over the episodes of each cell ({n_boot} resamples, seed {seed}). Infra/km: total infractions / total km driven. Bold: best learned method; the autopilot is the privileged expert (reference).")
    L.append("")
    main = [f for f in MAIN_FAMILIES if f in families]
    if main:
        L += ["## Table carnovel", "", family_markdown(fam, main, ["success", "infra_km"], methods), ""]
    L += ["## Appendix B: all families", ""]
    for i in range(0, len(families), 2):
        L += [family_markdown(fam, families[i : i + 2], ["success", "infra_km", "distance"], methods), ""]
    L += ["## Detection score", ""]
    L.append(f"Each decision step is labelled positive when an infraction happens within the next {horizon_s:g} s; the uncertainty at that step ranks the steps. Base rate = share of positives (AUPRC of a random ranking). ± cluster-bootstrap s.e. over episodes.")
    L.append("")
    if det.empty:
        L.append("No method with an uncertainty was run (or no decision steps were recorded).")
    else:
        L += ["| Method | Score | Decisions | Positives | Base rate | AUROC | AUPRC |", "|---|---|---:|---:|---:|---:|---:|"]
        for r in det.to_dict("records"):
            L.append(f"| {DISPLAY.get(r['method'], r['method'])} | {metrics.DETECTION_SCORES[r['score']]} | {r['decisions']} | {r['positives']} | {r['base_rate']:.3f} | {_fmt(r['auroc'], r['auroc_se'], 3)} | {_fmt(r['auprc'], r['auprc_se'], 3)} |")
    L += ["", "### Crash analysis (Figure detection)", ""]
    L.append(f"The uncertainty {horizon_s:g} s before each crash (collision or leaving the road; the last decision at or before that time) against every decision with no infraction ahead. `early`: crashes less than {horizon_s:g} s into an episode (left out).")
    L.append("")
    if crash_df.empty:
        L.append("No method with an uncertainty was run.")
    else:
        L += ["| Method | Score | Crashes | Early | Rest | Median before crash | Median rest | AUROC crash vs rest |", "|---|---|---:|---:|---:|---:|---:|---:|"]
        for r in crash_df.to_dict("records"):
            L.append(f"| {DISPLAY.get(r['method'], r['method'])} | {metrics.DETECTION_SCORES[r['score']]} | {r['crashes']} | {r['early']} | {r['rest']} | {_num(r['median_crash'])} | {_num(r['median_rest'])} | {_num(r['auroc'], 3)} |")
    L += ["", "![detection](detection.png)", "", "## Recovery score", ""]
    if rec.empty:
        L.append("Needs `dim` in the run and at least one (task, trial) where it did not succeed.")
    else:
        L.append("Among the (task, trial) pairs where DIM (uncertainty-unaware) did not succeed, the share each method completed (%). DIM is 0 by construction.")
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
    for me in methods:
        g = ok[ok["method"] == me]
        if len(g):
            cells = [g[c].mean() if c in g else float("nan") for c in ("duration_s", "wall_s", "cpu_s", "plan_ms_mean")]
            L.append(f"| {DISPLAY.get(me, me)} | {len(g)} | " + " | ".join(_num_f(v, d) for v, d in zip(cells, (1, 2, 2, 1))) + " |")
    L += ["", "## Per task", "", "Success (%) per task and method: `per_task.csv`.", "", "![success per task](success_heatmap.png)", ""]
    if len(failed):
        L += ["## Failed runs", "", "| Task | Method | Trial | Error |", "|---|---|---:|---|"]
        for r in failed.head(30).to_dict("records"):
            L.append(f"| {r['task']} | {r['method']} | {r['trial']} | {str(r['error']).replace('|', '/')} |")
        if len(failed) > 30:
            L.append(f"| ... | | | {len(failed) - 30} more in episodes.csv |")
        L.append("")
    return "\n".join(L)


def _num_f(v, digits: int) -> str:
    return f"{v:.{digits}f}" if v is not None and np.isfinite(v) else "-"


def _num(v, digits: int = 3) -> str:
    return f"{v:.{digits}g}" if v is not None and np.isfinite(v) else "-"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def detection_figure(labels, crash: dict, methods, path: Path, horizon_s: float = 4.0) -> Path:
    """Figure detection: ROC of u(y*) for an infraction within ``horizon_s`` per method, and
    the crash analysis (uncertainty before each crash vs the rest) for RIP's variance
    (blue) and DIM's negative log-likelihood (orange)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.3))
    ax = axes[0]
    ax.plot([0, 1], [0, 1], color="0.7", lw=1, ls="--")
    drew = False
    for me in methods:
        g = labels[labels["method"] == me]
        if me in ("cil", "autopilot") or g.empty or g["u"].isna().all():
            continue
        s = g["u"].to_numpy(float)
        y = g["infraction_ahead"].to_numpy(bool)
        keep = np.isfinite(s)
        fpr, tpr = metrics.roc_curve(s[keep], y[keep])
        if len(fpr):
            ax.plot(fpr, tpr, lw=1.5, label=f"{DISPLAY.get(me, me)} (AUROC {metrics._fast_auroc(s[keep], y[keep]):.2f})")
            drew = True
    ax.set(xlabel="false positive rate", ylabel="true positive rate", title=f"u(y*) vs an infraction within {horizon_s:g} s", xlim=(0, 1), ylim=(0, 1))
    if drew:
        ax.legend(fontsize=8, loc="lower right")
    else:
        ax.text(0.5, 0.5, "no decisions with both classes", ha="center", va="center", transform=ax.transAxes)
    rip = next((k for k in (("rip-wcm", "u"), ("rip-ma", "u")) if k in crash), next((k for k in crash if k[0].startswith("rip") and k[1] == "u"), None))
    for ax, key, colour, label in ((axes[1], rip, "#0072BD", "variance u(y*)"), (axes[2], ("dim", "nll"), "#D95319", "NLL -log q_1(y*|x)")):
        c = crash.get(key) if key else None
        if c is None:
            ax.text(0.5, 0.5, f"{'RIP' if colour == '#0072BD' else 'DIM'} {label}: method not in this run", ha="center", va="center", transform=ax.transAxes)
            ax.set_axis_off()
            continue
        if key[1] == "u":
            tr, xl = (lambda v: np.log10(np.maximum(v, 1e-6))), "log10 u(y*)"
        else:
            tr, xl = (lambda v: v), "-log q_1(y*|x)"
        rest, cr = tr(c["rest"]), tr(c["crash"])
        allv = np.r_[rest, cr]
        bins = np.linspace(allv.min(), allv.max(), 31) if len(allv) and allv.min() < allv.max() else 10
        if len(rest):
            ax.hist(rest, bins=bins, density=True, color="0.75", label=f"rest ({len(rest)} decisions)")
        if len(cr):
            ax.hist(cr, bins=bins, density=True, color=colour, alpha=0.75, label=f"{horizon_s:g} s before a crash ({len(cr)})")
        else:
            ax.text(0.5, 0.9, "no crashes recorded", ha="center", transform=ax.transAxes)
        name = DISPLAY.get(key[0], key[0]).split(" (")[0]
        ax.set(xlabel=xl, ylabel="density", title=f"{name}: {label}" + (f", AUROC {c['auroc']:.2f}" if np.isfinite(c["auroc"]) else ""))
        ax.legend(fontsize=8)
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
