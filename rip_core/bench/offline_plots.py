"""Figures of the offline evaluation (``rip_core.bench.offline`` computes the numbers;
this draws them)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_offline(summary: dict, rows: list[dict], out_dir: Path) -> list[Path]:
    """``rip eval-offline``'s figures from its summary and scene rows: retention by u
    (``retention.png``) and u on the planner's own y* by family (``uncertainty_by_family.png``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    fig, ax = plt.subplots(figsize=(6, 4))
    for m, r in summary["retention"].items():
        ax.plot(r["fractions"], r["by_u"], label=f"{m} by u (R-AUC {r['r_auc']:.2f})")
    any_m = next(iter(summary["retention"].values()))
    ax.plot(any_m["fractions"], any_m["random"], "k--", lw=1, label="random")
    ax.plot(any_m["fractions"], any_m["oracle"], "k:", lw=1, label="oracle")
    ax.set_xlabel("retention fraction (most certain first)")
    ax.set_ylabel("mean minADE$_1$ [m]")
    ax.set_title("Retention by ensemble variance u(y*)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    p = out_dir / "retention.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    paths.append(p)
    fig, ax = plt.subplots(figsize=(6, 4))
    fams = list(dict.fromkeys(r["family"] for r in rows))
    um = summary.get("u_method", "rip-wcm")
    data = [np.log10(np.maximum([r[f"u_plan_{um}"] for r in rows if r["family"] == f], 1e-6)) for f in fams]
    ax.boxplot(data, tick_labels=fams, showfliers=False)
    ax.set_ylabel("log10 u = log10 Var_k log q_k(y*|x)")
    ax.set_title(f"Ensemble disagreement on the planner's own y* ({um}), by family")
    fig.tight_layout()
    p = out_dir / "uncertainty_by_family.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    paths.append(p)
    return paths
