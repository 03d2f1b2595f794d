"""Offline forecasting (paper Section 4.1, our data) and uncertainty separation.

For every held-out scene (x, y*) and every method (DIM = one member, RIP-BCM,
RIP-MA, RIP-WCM), N = 50 plans are found by gradient ascent on the aggregated
imitation prior alone (no goals, as in the paper's nuScenes protocol: "we only
optimise the imitation prior ... running N planning procedures with different
random initializations"), ranked by the objective, and scored against y*:

* NLL = -⊕_k log q_k(y*|x): the expert plan's negative log-likelihood under the
  method's aggregation (DIM: member 0; MA: the mean; WCM: the worst member).
* minADE_1 / minFDE_1 of the top-ranked plan, minADE_5 over the top five.

Uncertainty u = Var_k log q_k(y*|x) (Eq. var) separates OOD scenes from Town
ones: the ratio of medians and the AUROC per family; and a Shifts-style
retention curve (sort scenes by u, keep the most certain fraction) with its
area (R-AUC) against random and oracle orderings.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..bench.metrics import ade, auroc, bootstrap_se, fde, r_auc, retention_curve
from ..plan.aggregate import aggregate, parse_operator

METHODS = {"dim": "single", "rip-bcm": "bcm", "rip-ma": "ma", "rip-wcm": "wcm"}


@dataclass
class OfflineConfig:
    n_plans: int = 50
    steps: int = 12  # Adam steps per planning procedure
    lr: float = 0.3
    max_scenes: int = 300  # per dataset (Town val, each OOD family), drawn evenly
    seed: int = 0
    methods: tuple[str, ...] = tuple(METHODS)


def _family(task_id: str) -> str:
    from ..world.tasks import get_task

    return get_task(str(task_id)).family


def _pick(n: int, k: int, seed: int) -> np.ndarray:
    if n <= k:
        return np.arange(n)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n, size=k, replace=False))


def score_scenes(loaded, demos, config: OfflineConfig, label: str, progress: bool = True) -> list[dict]:
    """Per-scene metrics for every method -> rows (one dict per scene)."""
    from tqdm import tqdm

    from ..plan.planners import GradientPlanner

    planner = GradientPlanner(num_restarts=config.n_plans, steps=config.steps, lr=config.lr, seed=config.seed)
    idx = _pick(len(demos), config.max_scenes, config.seed)
    rows = []
    model = loaded.model
    for i in tqdm(idx, desc=f"offline {label}", disable=not progress, leave=False):
        raster, ego, y_star = demos.raster[i], demos.ego[i], demos.y[i]
        with torch.no_grad():
            ctx = loaded.encode(raster, ego)
            ll_star = model.loglik_from_context(ctx, torch.as_tensor(y_star[None], dtype=torch.float32)).numpy()[:, 0]  # [K]
        row = {"dataset": label, "task": str(demos.task[i]), "family": _family(demos.task[i]), "scene": int(i), "u": float(np.var(ll_star))}
        for name in config.methods:
            op = parse_operator(METHODS[name])
            row[f"nll_{name}"] = float(-aggregate(ll_star[:, None], op)[0])
            planner.reset(config.seed * 1000003 + int(i))
            out = planner.plan(model, ctx, goals=None, operator=op)
            cand = out.candidates.numpy() if hasattr(out.candidates, "numpy") else np.asarray(out.candidates)
            score = out.score.numpy() if hasattr(out.score, "numpy") else np.asarray(out.score)
            order = np.argsort(-score, kind="mergesort")
            errs = ade(cand[order], y_star)
            row[f"minade1_{name}"] = float(errs[0])
            row[f"minade5_{name}"] = float(errs[:5].min())
            row[f"minfde1_{name}"] = float(fde(cand[order[0]], y_star))
        rows.append(row)
    return rows


def summarise(rows: list[dict], methods) -> dict:
    """Tables and separation statistics from per-scene rows."""
    out: dict = {"forecasting": [], "separation": [], "retention": {}}
    datasets = list(dict.fromkeys(r["dataset"] for r in rows))
    for ds in datasets:
        rs = [r for r in rows if r["dataset"] == ds]
        for m in methods:
            entry = {"dataset": ds, "method": m, "scenes": len(rs)}
            for metric in ("nll", "minade1", "minade5", "minfde1"):
                v = np.array([r[f"{metric}_{m}"] for r in rs])
                entry[metric] = float(v.mean())
                entry[f"{metric}_se"] = bootstrap_se(v)
            out["forecasting"].append(entry)
    town = np.array([r["u"] for r in rows if r["family"] == "Town"])
    for fam in dict.fromkeys(r["family"] for r in rows):
        if fam == "Town":
            continue
        u = np.array([r["u"] for r in rows if r["family"] == fam])
        if len(town) == 0 or len(u) == 0:
            continue
        out["separation"].append(
            {
                "family": fam,
                "scenes": len(u),
                "median_u": float(np.median(u)),
                "median_u_town": float(np.median(town)),
                "ratio_of_medians": float(np.median(u) / max(np.median(town), 1e-12)),
                "auroc": auroc(np.concatenate([u, town]), np.concatenate([np.ones(len(u)), np.zeros(len(town))])),
            }
        )
    if len(town) and len(town) < len(rows):
        u_all = np.array([r["u"] for r in rows])
        ood = np.array([r["family"] != "Town" for r in rows])
        out["separation"].append({"family": "all OOD", "scenes": int(ood.sum()), "median_u": float(np.median(u_all[ood])), "median_u_town": float(np.median(town)), "ratio_of_medians": float(np.median(u_all[ood]) / max(np.median(town), 1e-12)), "auroc": auroc(u_all, ood)})
    # retention over all scenes, error = each method's minADE_1
    u_all = np.array([r["u"] for r in rows])
    rng = np.random.default_rng(0)
    for m in methods:
        err = np.array([r[f"minade1_{m}"] for r in rows])
        f, curve = retention_curve(u_all, err)
        _, oracle = retention_curve(err, err)
        rand = np.mean([retention_curve(rng.random(len(err)), err)[1] for _ in range(20)], axis=0)
        out["retention"][m] = {
            "fractions": f.tolist(),
            "by_u": curve.tolist(),
            "oracle": oracle.tolist(),
            "random": rand.tolist(),
            "r_auc": r_auc(u_all, err),
            "r_auc_oracle": r_auc(err, err),
            "r_auc_random": float(np.trapezoid(rand, f) / (f[-1] - f[0])),
        }
    return out


def format_tables(summary: dict) -> str:
    n = summary.get("config", {}).get("n_plans", 50)
    lines = [f"Offline forecasting (N={n} plans per scene; mean ± bootstrap s.e.)", ""]
    lines.append(f"{'dataset':22s} {'method':8s} {'NLL':>16s} {'minADE_1':>14s} {'minADE_5':>14s} {'minFDE_1':>14s}")
    for e in summary["forecasting"]:
        lines.append(
            f"{e['dataset']:22s} {e['method']:8s} {e['nll']:9.2f} ±{e['nll_se']:5.2f} {e['minade1']:7.2f} ±{e['minade1_se']:4.2f} {e['minade5']:7.2f} ±{e['minade5_se']:4.2f} {e['minfde1']:7.2f} ±{e['minfde1_se']:4.2f}"
        )
    lines += ["", "Uncertainty u = Var_k log q_k(y*|x): OOD family vs held-out Town", f"{'family':15s} {'scenes':>6s} {'median u':>10s} {'Town median':>12s} {'ratio':>7s} {'AUROC':>6s}"]
    for e in summary["separation"]:
        lines.append(f"{e['family']:15s} {e['scenes']:6d} {e['median_u']:10.3f} {e['median_u_town']:12.3f} {e['ratio_of_medians']:7.2f} {e['auroc']:6.3f}")
    lines += ["", "Retention on minADE_1 (R-AUC, lower is better)", f"{'method':8s} {'by u':>7s} {'random':>7s} {'oracle':>7s}"]
    for m, r in summary["retention"].items():
        lines.append(f"{m:8s} {r['r_auc']:7.3f} {r['r_auc_random']:7.3f} {r['r_auc_oracle']:7.3f}")
    return "\n".join(lines)


def eval_offline(model_path, town_data, ood_data=(), out_dir=None, config: OfflineConfig | None = None, progress: bool = True) -> dict:
    """Run the offline evaluation; returns the summary (and writes CSV/JSON/plots to ``out_dir``)."""
    from .data import load_demonstrations
    from .checkpoint import LoadedModel

    cfg = config or OfflineConfig()
    loaded = LoadedModel.from_checkpoint(model_path) if not hasattr(model_path, "model") else model_path
    if loaded.kind == "cil":
        raise ValueError("offline forecasting needs a density model (ensemble or dropout), not cil")
    torch.manual_seed(cfg.seed)
    t0 = time.time()
    rows = score_scenes(loaded, load_demonstrations(town_data, split="val"), cfg, "Town (held-out)", progress)
    for d in ood_data:
        demos = load_demonstrations(d, split="all")
        fams = np.array([_family(t) for t in demos.task])
        for fam in dict.fromkeys(fams):
            sub = demos.subset(np.nonzero(fams == fam)[0])
            rows += score_scenes(loaded, sub, cfg, fam, progress)
    summary = summarise(rows, cfg.methods)
    summary["seconds"] = round(time.time() - t0, 1)
    summary["config"] = cfg.__dict__ | {"methods": list(cfg.methods)}
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        with open(out / "scenes.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        with open(out / "forecasting.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(summary["forecasting"][0]))
            w.writeheader()
            w.writerows(summary["forecasting"])
        if summary["separation"]:
            with open(out / "separation.csv", "w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=list(summary["separation"][0]))
                w.writeheader()
                w.writerows(summary["separation"])
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
        from .plots import plot_offline

        summary["plots"] = [str(p) for p in plot_offline(summary, rows, out)]
    return summary
