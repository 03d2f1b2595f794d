"""Offline forecasting (paper Section 4.1, our data) and uncertainty separation.

For every held-out scene (x, y_E) (y_E: the plan the expert drove) and every method
(DIM = its own single model when one is given, else member 0 of the ensemble; RIP-BCM,
RIP-MA, RIP-WCM), N = 50 plans are found by gradient ascent on the aggregated
imitation prior alone (no goals, as in the paper's nuScenes protocol: "we only
optimise the imitation prior ... running N planning procedures with different
random initializations"), ranked by the objective, and scored against y_E:

* NLL = -⊕_k log q_k(y_E|x): the expert plan's negative log-likelihood under the
  method's aggregation (DIM: its one model; MA: the mean; WCM: the worst member).
* minADE_1 / minFDE_1 of the top-ranked plan, minADE_5 over the top five.

Two uncertainties, kept apart (the planner never sees y_E when it drives):

* ``u_expert`` = Var_k log q_k(y_E|x) on the expert plan;
* ``u_plan`` = Var_k log q_k(y*|x) on the planner's OWN top plan y* (RIP-WCM's by
  default, the driving agent's; each method's is in ``scenes.csv``), Eq. (var) as the
  agent reports it.

Per family: both u's against held-out Town (ratio of medians, AUROC), the share of
expert-plan steps whose per-step std sits at the floor (``min_scale``; within 10 %
of it), and the members' correlation: Pearson's r of log q_i(y_E|x) and log q_j(y_E|x)
across the family's scenes, averaged over member pairs. A Shifts-style retention curve
(sort scenes by u_plan, keep the most certain fraction) with its area (R-AUC) against
random and oracle orderings.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..plan.aggregate import aggregate, parse_operator
from .stats import ade, auroc, bootstrap_se, error_r_auc, error_retention_curve, fde

METHODS = {"dim": "single", "rip-bcm": "bcm", "rip-ma": "ma", "rip-wcm": "wcm"}


@dataclass
class OfflineConfig:
    n_plans: int = 50
    steps: int = 12  # Adam steps per planning procedure
    lr: float = 0.3
    max_scenes: int = 300  # per dataset (Town val, each OOD family), drawn evenly
    seed: int = 0
    methods: tuple[str, ...] = tuple(METHODS)
    u_method: str = "rip-wcm"  # whose y* u_plan is measured on (the driving agent)

#: a per-step std counts as "at the floor" below this multiple of it
FLOOR_MARGIN = 1.1


def _family(task_id: str) -> str:
    from ..world.tasks import get_task

    return get_task(str(task_id)).family


def _pick(n: int, k: int, seed: int) -> np.ndarray:
    if n <= k:
        return np.arange(n)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n, size=k, replace=False))


def score_scenes(loaded, demos, config: OfflineConfig, label: str, progress: bool = True, dim=None) -> list[dict]:
    """Per-scene metrics for every method -> rows (one dict per scene). ``dim``: the DIM
    baseline's own ``LoadedModel`` (one model); None: DIM is the ensemble's member 0."""
    from tqdm import tqdm

    from ..plan.planners import GradientPlanner

    planner = GradientPlanner(num_restarts=config.n_plans, steps=config.steps, lr=config.lr, seed=config.seed)
    idx = _pick(len(demos), config.max_scenes, config.seed)
    rows = []
    model = loaded.model
    floor_m = float(loaded.config.min_scale * loaded.config.plan_scale)
    for i in tqdm(idx, desc=f"offline {label}", disable=not progress, leave=False):
        raster, ego, y_star = demos.raster[i], demos.ego[i], demos.y[i]
        y_t = torch.as_tensor(y_star[None], dtype=torch.float32)
        with torch.no_grad():
            ctx = loaded.encode(raster, ego)
            ll_star = model.loglik_from_context(ctx, y_t).numpy()[:, 0]  # [K]
            _, sigma = model.gaussian_params_from_context(ctx, y_t[None])  # [K, 1, 1, T, D] metres
            dctx = dim.encode(raster, ego) if dim is not None else None
            ll_dim = float(dim.model.loglik_from_context(dctx, y_t).numpy()[0, 0]) if dim is not None else None
        sig = sigma.numpy().reshape(len(ll_star), -1)
        row = {
            "dataset": label, "task": str(demos.task[i]), "family": _family(demos.task[i]), "scene": int(i),
            "u_expert": float(np.var(ll_star)),
            "floor_share": float(np.mean(sig <= FLOOR_MARGIN * floor_m)),
            "sigma_median": float(np.median(sig)),
        }  # fmt: skip
        row.update({f"ll_{k}": float(v) for k, v in enumerate(ll_star)})
        for name in config.methods:
            op = parse_operator(METHODS[name])
            own = name == "dim" and dim is not None
            row[f"nll_{name}"] = -ll_dim if own else float(-aggregate(ll_star[:, None], op)[0])
            planner.reset(config.seed * 1000003 + int(i))
            out = planner.plan(dim.model if own else model, dctx if own else ctx, goals=None, operator=op)
            cand = out.candidates.numpy() if hasattr(out.candidates, "numpy") else np.asarray(out.candidates)
            score = out.score.numpy() if hasattr(out.score, "numpy") else np.asarray(out.score)
            ll = out.loglik.numpy() if hasattr(out.loglik, "numpy") else np.asarray(out.loglik)
            order = np.argsort(-score, kind="mergesort")
            errs = ade(cand[order], y_star)
            row[f"minade1_{name}"] = float(errs[0])
            row[f"minade5_{name}"] = float(errs[:5].min())
            row[f"minfde1_{name}"] = float(fde(cand[order[0]], y_star))
            row[f"u_plan_{name}"] = float(np.var(ll[:, order[0]].astype(np.float64)))
        rows.append(row)
    return rows


def member_correlation(rows: list[dict]) -> float:
    """Mean over member pairs of Pearson's r of log q_i(y_E|x), log q_j(y_E|x) across
    ``rows`` (NaN for fewer than 3 scenes or one member)."""
    keys = sorted((k for k in rows[0] if k.startswith("ll_")), key=lambda k: int(k[3:])) if rows else []
    if len(rows) < 3 or len(keys) < 2:
        return float("nan")
    L = np.array([[r[k] for k in keys] for r in rows], dtype=np.float64)  # [S, K]
    c = np.corrcoef(L.T)
    iu = np.triu_indices(len(keys), 1)
    return float(np.nanmean(c[iu]))


def _u_method(rows: list[dict], methods) -> str:
    """The method whose y* carries u_plan: rip-wcm when it ran, else the last RIP method."""
    ms = [m for m in methods if m != "dim"] or list(methods)
    return "rip-wcm" if "rip-wcm" in ms else ms[-1]


def summarise(rows: list[dict], methods) -> dict:
    """Tables and separation statistics from per-scene rows."""
    out: dict = {"forecasting": [], "separation": [], "density": [], "retention": {}, "u_method": _u_method(rows, methods)}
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
    um = f"u_plan_{_u_method(rows, methods)}"
    fams = list(dict.fromkeys(r["family"] for r in rows))
    for fam in fams:
        rs = [r for r in rows if r["family"] == fam]
        out["density"].append(
            {
                "family": fam,
                "scenes": len(rs),
                "floor_share": float(np.mean([r["floor_share"] for r in rs])),
                "sigma_median": float(np.median([r["sigma_median"] for r in rs])),
                "member_corr": member_correlation(rs),
            }
        )
    town = {k: np.array([r[k] for r in rows if r["family"] == "Town"]) for k in ("u_expert", um)}
    ood_all = np.array([r["family"] != "Town" for r in rows])
    groups = [(f, np.array([r["family"] == f for r in rows])) for f in fams if f != "Town"]
    if len(groups) > 1:
        groups.append(("all OOD", ood_all))
    for fam, sel in groups:
        if len(town["u_expert"]) == 0 or not sel.any():
            continue
        entry = {"family": fam, "scenes": int(sel.sum())}
        for key, name in (("u_expert", "expert"), (um, "plan")):
            u_all = np.array([r[key] for r in rows])
            u, t = u_all[sel], town[key]
            entry[f"median_u_{name}"] = float(np.median(u))
            entry[f"median_u_{name}_town"] = float(np.median(t))
            entry[f"ratio_{name}"] = float(np.median(u) / max(np.median(t), 1e-12))
            entry[f"auroc_{name}"] = auroc(np.concatenate([u, t]), np.concatenate([np.ones(len(u)), np.zeros(len(t))]))
        out["separation"].append(entry)
    # retention over all scenes, error = each method's minADE_1, order = u on y*
    u_all = np.array([r[um] for r in rows])
    rng = np.random.default_rng(0)
    for m in methods:
        err = np.array([r[f"minade1_{m}"] for r in rows])
        f, curve = error_retention_curve(u_all, err)
        _, oracle = error_retention_curve(err, err)
        rand = np.mean([error_retention_curve(rng.random(len(err)), err)[1] for _ in range(20)], axis=0)
        out["retention"][m] = {
            "fractions": f.tolist(),
            "by_u": curve.tolist(),
            "oracle": oracle.tolist(),
            "random": rand.tolist(),
            "r_auc": error_r_auc(u_all, err),
            "r_auc_oracle": error_r_auc(err, err),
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
    um = summary.get("u_method", "rip-wcm")
    lines += ["", "Density along the expert plan y_E, per family", f"{'family':15s} {'scenes':>6s} {'at floor':>9s} {'median sigma m':>15s} {'member r':>9s}"]
    for e in summary["density"]:
        lines.append(f"{e['family']:15s} {e['scenes']:6d} {100 * e['floor_share']:8.1f}% {e['sigma_median']:15.3f} {e['member_corr']:9.3f}")
    lines += [
        "",
        f"Uncertainty u = Var_k log q_k(.|x) on the expert plan y_E and on the planner's own y* ({um}): OOD family vs held-out Town",
        f"{'family':15s} {'scenes':>6s} {'u(y_E) med':>11s} {'Town':>8s} {'AUROC':>6s} {'u(y*) med':>10s} {'Town':>8s} {'AUROC':>6s}",
    ]
    for e in summary["separation"]:
        lines.append(
            f"{e['family']:15s} {e['scenes']:6d} {e['median_u_expert']:11.3f} {e['median_u_expert_town']:8.3f} {e['auroc_expert']:6.3f} "
            f"{e['median_u_plan']:10.3f} {e['median_u_plan_town']:8.3f} {e['auroc_plan']:6.3f}"
        )
    lines += ["", f"Retention on minADE_1 ordered by u(y*) of {um} (R-AUC, lower is better)", f"{'method':8s} {'by u':>7s} {'random':>7s} {'oracle':>7s}"]
    for m, r in summary["retention"].items():
        lines.append(f"{m:8s} {r['r_auc']:7.3f} {r['r_auc_random']:7.3f} {r['r_auc_oracle']:7.3f}")
    return "\n".join(lines)


def eval_offline(model_path, town_data, ood_data=(), out_dir=None, config: OfflineConfig | None = None, progress: bool = True, dim_model=None) -> dict:
    """Run the offline evaluation; returns the summary (and writes CSV/JSON/plots to ``out_dir``).
    ``dim_model``: the DIM baseline's checkpoint (or ``LoadedModel``); None: member 0."""
    from ..learn.checkpoint import LoadedModel
    from ..learn.data import load_demonstrations

    cfg = config or OfflineConfig()
    loaded = LoadedModel.from_checkpoint(model_path) if not hasattr(model_path, "model") else model_path
    if loaded.kind in ("cil", "dim"):
        raise ValueError(f"offline forecasting needs an ensemble (or MC-dropout) model for u, not {loaded.kind}")
    dim = None
    if dim_model is not None:
        dim = LoadedModel.from_checkpoint(dim_model) if not hasattr(dim_model, "model") else dim_model
        if dim.kind != "dim":
            raise ValueError(f"--dim-model must be a dim checkpoint, got {dim.kind}")
    torch.manual_seed(cfg.seed)
    t0 = time.time()
    rows = score_scenes(loaded, load_demonstrations(town_data, split="val"), cfg, "Town (held-out)", progress, dim)
    for d in ood_data:
        demos = load_demonstrations(d, split="all")
        fams = np.array([_family(t) for t in demos.task])
        for fam in dict.fromkeys(fams):
            sub = demos.subset(np.nonzero(fams == fam)[0])
            rows += score_scenes(loaded, sub, cfg, fam, progress, dim)
    summary = summarise(rows, cfg.methods)
    summary["dim_model"] = None if dim is None else str(dim.path)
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
        with open(out / "density.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(summary["density"][0]))
            w.writeheader()
            w.writerows(summary["density"])
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
        from .offline_plots import plot_offline

        summary["plots"] = [str(p) for p in plot_offline(summary, rows, out)]
    return summary
