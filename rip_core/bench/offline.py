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

DIM has no u: its OOD score is its own NLL, of the expert plan and of its own top plan
y* (``separation_dim``, for runs whose scenes table holds ``nll_plan_dim``).

Several DIM checkpoints (DIMs trained with other seeds) are one method each, ``dim@0``,
``dim@1``, ... (in the order given), scored on the same scenes with the same planner
seeds; a single DIM stays ``dim``. The tables then give DIM as the mean over its seeds
(method ``dim``) with the seed SE (SD over the seeds / sqrt(seeds), ``*_se_seed``)
beside the scene SE, followed by each seed's row, as ``rip report`` does for `rip bench`.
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
from .stats import SEED_SEP, ade, auroc, base_method, bootstrap_se, error_r_auc, error_retention_curve, fde, seed_groups, seed_se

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


def method_names(methods, n_dims: int) -> list[str]:
    """The methods as the scenes table names them: with several DIM checkpoints, ``dim``
    becomes ``dim@0``, ``dim@1``, ... (one per checkpoint, in their order)."""
    out: list[str] = []
    for m in methods:
        out += [f"{m}{SEED_SEP}{i}" for i in range(n_dims)] if m == "dim" and n_dims > 1 else [m]
    return out


def table_methods(methods) -> list[str]:
    """The rows of a table in order: a baseline over seeds as its mean (the base name)
    followed by its seeds (``dim``, ``dim@0``, ``dim@1``, ...), the others as they come."""
    groups = seed_groups(methods)
    out: list[str] = []
    for m in methods:
        b = base_method(m)
        if b not in groups:
            out.append(m)
        elif b not in out:
            out += [b, *groups[b]]
    return out


def _dim_index(name: str) -> int:
    return int(name.split(SEED_SEP, 1)[1]) if SEED_SEP in name else 0


def score_scenes(loaded, demos, config: OfflineConfig, label: str, progress: bool = True, dim=None) -> list[dict]:
    """Per-scene metrics for every method -> rows (one dict per scene). ``dim``: the DIM
    baseline's own ``LoadedModel`` (one model), or a list of them (methods ``dim@0``,
    ``dim@1``, ...: every one plans on the same scene with the same planner seed); None:
    DIM is the ensemble's member 0."""
    from tqdm import tqdm

    from ..plan.planners import GradientPlanner

    dims = list(dim) if isinstance(dim, (list, tuple)) else ([] if dim is None else [dim])
    names = method_names(config.methods, len(dims))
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
            dctx = [d.encode(raster, ego) for d in dims]
            ll_dim = [float(d.model.loglik_from_context(c, y_t).numpy()[0, 0]) for d, c in zip(dims, dctx)]
        sig = sigma.numpy().reshape(len(ll_star), -1)
        row = {
            "dataset": label, "task": str(demos.task[i]), "family": _family(demos.task[i]), "scene": int(i),
            "u_expert": float(np.var(ll_star)),
            "floor_share": float(np.mean(sig <= FLOOR_MARGIN * floor_m)),
            "sigma_median": float(np.median(sig)),
        }  # fmt: skip
        row.update({f"ll_{k}": float(v) for k, v in enumerate(ll_star)})
        for name in names:
            base = base_method(name)
            op = parse_operator(METHODS[base])
            j = _dim_index(name) if base == "dim" and dims else None  # which DIM's own model plans
            own = j is not None
            row[f"nll_{name}"] = -ll_dim[j] if own else float(-aggregate(ll_star[:, None], op)[0])
            planner.reset(config.seed * 1000003 + int(i))  # the same restarts for every method
            out = planner.plan(dims[j].model if own else model, dctx[j] if own else ctx, goals=None, operator=op)
            cand = out.candidates.numpy() if hasattr(out.candidates, "numpy") else np.asarray(out.candidates)
            score = out.score.numpy() if hasattr(out.score, "numpy") else np.asarray(out.score)
            ll = out.loglik.numpy() if hasattr(out.loglik, "numpy") else np.asarray(out.loglik)
            order = np.argsort(-score, kind="mergesort")
            errs = ade(cand[order], y_star)
            row[f"minade1_{name}"] = float(errs[0])
            row[f"minade5_{name}"] = float(errs[:5].min())
            row[f"minfde1_{name}"] = float(fde(cand[order[0]], y_star))
            row[f"u_plan_{name}"] = float(np.var(ll[:, order[0]].astype(np.float64)))
            if base == "dim":  # one model: its OOD score is its own NLL of its top plan (member 0's without its own)
                row[f"nll_plan_{name}"] = float(-ll[0, order[0]])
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
    ms = [m for m in methods if base_method(m) != "dim"] or list(methods)
    return "rip-wcm" if "rip-wcm" in ms else ms[-1]


FORECAST_METRICS = ("nll", "minade1", "minade5", "minfde1")


def _seed_mean_row(seed_rows: list[dict], keys: dict, se_cols) -> dict:
    """One row of a baseline over seeds: ``keys``, then the mean over ``seed_rows`` of every
    number (an SE column's mean: the seeds' mean SE), ``seeds``, and ``<col>_se_seed`` for
    each of ``se_cols`` (``rip_core.bench.stats.seed_mean_rows``, for dict rows)."""
    row = dict(keys)
    for c in seed_rows[0]:
        if c in row:
            continue
        vals = [r[c] for r in seed_rows]
        num = [float(x) for x in vals if isinstance(x, (int, float, np.number)) and not isinstance(x, bool) and np.isfinite(x)]
        if all(v == vals[0] for v in vals):
            row[c] = vals[0]  # the scene count, a family's Town median: the same for every seed
        else:
            row[c] = float(np.mean(num)) if num else None
    row["seeds"] = len(seed_rows)
    for c in se_cols:
        row[f"{c}_se_seed"] = seed_se([r.get(c) for r in seed_rows], None)
    return row


def _with_seed_columns(table: list[dict], se_cols) -> list[dict]:
    """Every row with the ``seeds`` and ``<col>_se_seed`` columns (None where they do not
    apply), so the table is one CSV."""
    cols = ["seeds", *(f"{c}_se_seed" for c in se_cols)]
    return [{**r, **{c: r.get(c) for c in cols}} for r in table]


def summarise(rows: list[dict], methods) -> dict:
    """Tables and separation statistics from per-scene rows. A baseline over seeds
    (``dim@0``, ``dim@1``, ... in ``methods``) gets, before its seeds' rows, a row named
    by its base: the forecasting figures of the seed-averaged baseline (per scene, the
    mean over the seeds; its SE over scenes) and, in the other tables, the mean of its
    seeds' rows; ``<metric>_se_seed`` beside (SD over the seeds / sqrt(seeds))."""
    groups = seed_groups(methods)
    order = table_methods(methods)
    out: dict = {"forecasting": [], "separation": [], "density": [], "retention": {}, "u_method": _u_method(rows, methods)}
    datasets = list(dict.fromkeys(r["dataset"] for r in rows))
    for ds in datasets:
        rs = [r for r in rows if r["dataset"] == ds]
        for m in order:
            entry = {"dataset": ds, "method": m, "scenes": len(rs)}
            seeds = groups.get(m, [m])
            for metric in FORECAST_METRICS:
                v = np.array([[r[f"{metric}_{s}"] for s in seeds] for r in rs]).mean(axis=1)  # per scene, the mean over the seeds
                entry[metric] = float(v.mean())
                entry[f"{metric}_se"] = bootstrap_se(v)
            if m in groups:
                entry["seeds"] = len(seeds)
                for metric in FORECAST_METRICS:
                    entry[f"{metric}_se_seed"] = seed_se([np.mean([r[f"{metric}_{s}"] for r in rs]) for s in seeds], None)
            out["forecasting"].append(entry)
    if groups:
        out["forecasting"] = _with_seed_columns(out["forecasting"], FORECAST_METRICS)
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
    ood_groups = _ood_groups(rows, fams)
    for fam, sel in ood_groups:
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
    dim_methods = [m for m in methods if base_method(m) == "dim"]
    if dim_methods and rows and all(f"nll_plan_{m}" in rows[0] for m in dim_methods):
        out["separation_dim"] = _separation_dim(rows, dim_methods, groups, ood_groups)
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
    if groups:  # the mean of each baseline's seeds before them (their curves share the fractions: the same u order)
        ret = out["retention"]
        for b, ms in groups.items():
            mean = {k: np.mean([ret[s][k] for s in ms], axis=0).tolist() for k in ("by_u", "oracle", "random")}
            mean |= {k: float(np.mean([ret[s][k] for s in ms])) for k in ("r_auc", "r_auc_oracle", "r_auc_random")}
            ret[b] = {"fractions": ret[ms[0]]["fractions"], **mean, "seeds": len(ms), "r_auc_se_seed": seed_se([ret[s]["r_auc"] for s in ms], None)}
        out["retention"] = {m: ret[m] for m in order}
    return out


def _ood_groups(rows: list[dict], fams) -> list[tuple[str, np.ndarray]]:
    """The rows of the separation tables: each OOD family, and all OOD when there are
    several; each with its scene mask."""
    out = [(f, np.array([r["family"] == f for r in rows])) for f in fams if f != "Town"]
    if len(out) > 1:
        out.append(("all OOD", np.array([r["family"] != "Town" for r in rows])))
    return out


#: the separation_dim rows' seed-SE columns
DIM_SEP_SE = ("auroc_expert", "auroc_plan")


def _separation_dim(rows: list[dict], dim_methods, groups: dict[str, list[str]], ood_groups) -> list[dict]:
    """DIM's own NLL as its OOD score (one model: no u), per OOD family against held-out
    Town: on the expert plan (``nll_<m>``) and on its own top plan (``nll_plan_<m>``); a
    DIM over seeds as the mean of its seeds' rows first, with the seed SE."""
    is_town = np.array([r["family"] == "Town" for r in rows])
    out: list[dict] = []
    if not is_town.any():
        return out
    for fam, sel in ood_groups:
        if not sel.any():
            continue
        per: dict[str, dict] = {}
        for m in dim_methods:
            entry = {"family": fam, "method": m, "scenes": int(sel.sum())}
            for key, name in ((f"nll_{m}", "expert"), (f"nll_plan_{m}", "plan")):
                v = np.array([r[key] for r in rows])
                u, t = v[sel], v[is_town]
                entry[f"median_nll_{name}"] = float(np.median(u))
                entry[f"median_nll_{name}_town"] = float(np.median(t))
                entry[f"auroc_{name}"] = auroc(np.concatenate([u, t]), np.concatenate([np.ones(len(u)), np.zeros(len(t))]))
            per[m] = entry
        for m in table_methods(dim_methods):
            out.append(_seed_mean_row([per[s] for s in groups[m]], {"family": fam, "method": m}, DIM_SEP_SE) if m in groups else per[m])
    return _with_seed_columns(out, DIM_SEP_SE) if groups else out


def _pm(v, width: int, digits: int = 2) -> str:
    """``±v`` in ``width + 1`` characters (``-`` for none)."""
    return f"±{v:{width}.{digits}f}" if v is not None and np.isfinite(v) else f"{'-':>{width + 1}s}"


def format_tables(summary: dict) -> str:
    n = summary.get("config", {}).get("n_plans", 50)
    lines = [f"Offline forecasting (N={n} plans per scene; mean ± bootstrap s.e.)", ""]
    groups = seed_groups(e["method"] for e in summary["forecasting"])
    for b, ms in groups.items():
        lines.insert(1, f"{b}: the mean over its {len(ms)} seeds ({', '.join(ms)}) ± the s.e. over scenes of that mean; on the line below it, ± the seed s.e. (SD over the seeds / sqrt(seeds)); then each seed's row")
    lines.append(f"{'dataset':22s} {'method':8s} {'NLL':>16s} {'minADE_1':>14s} {'minADE_5':>14s} {'minFDE_1':>14s}")
    for e in summary["forecasting"]:
        lines.append(
            f"{e['dataset']:22s} {e['method']:8s} {e['nll']:9.2f} ±{e['nll_se']:5.2f} {e['minade1']:7.2f} ±{e['minade1_se']:4.2f} {e['minade5']:7.2f} ±{e['minade5_se']:4.2f} {e['minfde1']:7.2f} ±{e['minfde1_se']:4.2f}"
        )
        if e["method"] in groups:
            lines.append(f"{'':22s} {'  seeds':8s} {'':9s} {_pm(e.get('nll_se_seed'), 5)} {'':7s} {_pm(e.get('minade1_se_seed'), 4)} {'':7s} {_pm(e.get('minade5_se_seed'), 4)} {'':7s} {_pm(e.get('minfde1_se_seed'), 4)}")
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
    if summary.get("separation_dim"):
        lines += [
            "",
            "DIM has no u: its own NLL -log q(.|x) on the expert plan y_E and on its own top plan y* as the OOD score, OOD family vs held-out Town"
            + ("; a DIM over seeds: the mean of its seeds' rows, ± the seed s.e. below it" if groups else ""),
            f"{'family':15s} {'method':8s} {'scenes':>6s} {'NLL(y_E) med':>12s} {'Town':>8s} {'AUROC':>6s} {'NLL(y*) med':>11s} {'Town':>8s} {'AUROC':>6s}",
        ]
        for e in summary["separation_dim"]:
            lines.append(
                f"{e['family']:15s} {e['method']:8s} {e['scenes']:6d} {e['median_nll_expert']:12.3f} {e['median_nll_expert_town']:8.3f} {e['auroc_expert']:6.3f} "
                f"{e['median_nll_plan']:11.3f} {e['median_nll_plan_town']:8.3f} {e['auroc_plan']:6.3f}"
            )
            if e["method"] in groups:
                lines.append(f"{'':15s} {'  seeds':8s} {'':6s} {'':12s} {'':8s} {_pm(e.get('auroc_expert_se_seed'), 5, 3)} {'':11s} {'':8s} {_pm(e.get('auroc_plan_se_seed'), 5, 3)}")
    lines += ["", f"Retention on minADE_1 ordered by u(y*) of {um} (R-AUC, lower is better)", f"{'method':8s} {'by u':>7s} {'random':>7s} {'oracle':>7s}"]
    for m, r in summary["retention"].items():
        seeds = f"  (mean of {r['seeds']} seeds; seed s.e. {_pm(r.get('r_auc_se_seed'), 5, 3).strip()})" if "seeds" in r else ""
        lines.append(f"{m:8s} {r['r_auc']:7.3f} {r['r_auc_random']:7.3f} {r['r_auc_oracle']:7.3f}{seeds}")
    return "\n".join(lines)


def _dataset(data_dir) -> dict:
    """A data folder as run.json names it: its path and ``dataset_hash`` (the hash of its
    shards, ``rip collect``'s meta.json)."""
    from ..learn.data import DataError, load_meta
    from . import publish

    try:
        h = load_meta(data_dir).get("dataset_hash")
    except DataError:
        h = None
    return {"path": publish.display_path(data_dir), "dataset_hash": h}


def eval_offline(model_path, town_data, ood_data=(), out_dir=None, config: OfflineConfig | None = None, progress: bool = True, dim_model=None, command: str | None = None) -> dict:
    """Run the offline evaluation; returns the summary. With ``out_dir``, the folder gets
    the published layout (``rip_core.bench.publish``: run.json, ``scenes.parquet``, one
    row per scene) and its report (:func:`write_report`: ``report/``, tables and figures,
    which ``rip report out_dir`` rebuilds from the scenes alone).
    ``dim_model``: the DIM baseline's checkpoint (or ``LoadedModel``); several (a list, or
    one comma-separated string): one method each, ``dim@0``, ``dim@1``, ..., on the same
    scenes; None: DIM is the ensemble's member 0. Every model loads before any scene is
    scored."""
    from ..learn.checkpoint import LoadedModel
    from ..learn.data import load_demonstrations
    from . import publish

    cfg = config or OfflineConfig()
    loaded = LoadedModel.from_checkpoint(model_path) if not hasattr(model_path, "model") else model_path
    if loaded.kind in ("cil", "dim"):
        raise ValueError(f"offline forecasting needs an ensemble (or MC-dropout) model for u, not {loaded.kind}")
    dims = _load_dims(dim_model)
    dim = dims if len(dims) > 1 else (dims[0] if dims else None)
    methods = method_names(cfg.methods, len(dims))
    torch.manual_seed(cfg.seed)
    clock = publish.Clock()
    rows = score_scenes(loaded, load_demonstrations(town_data, split="val"), cfg, "Town (held-out)", progress, dim)
    for d in ood_data:
        demos = load_demonstrations(d, split="all")
        fams = np.array([_family(t) for t in demos.task])
        for fam in dict.fromkeys(fams):
            sub = demos.subset(np.nonzero(fams == fam)[0])
            rows += score_scenes(loaded, sub, cfg, fam, progress, dim)
    config_dict = cfg.__dict__ | {"methods": methods}  # dim@0, dim@1, ... with several DIMs: what the rebuild reads
    paths = [publish.display_path(d.path) if d.path else None for d in dims] if "dim" in cfg.methods else []
    summary = _summary(rows, config_dict, paths if len(paths) > 1 else (paths[0] if paths else None), round(time.time() - clock.t0, 1))
    if out_dir is not None:
        import pandas as pd

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        publish.write_parquet(pd.DataFrame(rows), out / publish.TABLES["scenes"])
        _write_csv(out / "scenes.csv", rows)  # the same table, readable
        cks = [_model_entry("ensemble", loaded, [m for m in methods if base_method(m) != "dim" or not dims])]
        if "dim" in cfg.methods:
            cks += [_model_entry("dim", d, [m]) for d, m in zip(dims, [m for m in methods if base_method(m) == "dim"])]
        record = publish.run_record(
            "offline", command=command or publish.command_line(), checkpoints=cks,
            seeds={"planner": cfg.seed, "scenes": f"at most {cfg.max_scenes} scenes per dataset, drawn with seed {cfg.seed}; each scene's planner restarts seeded by (seed, scene)"},
            trials=None, wall_s=clock.wall_s, cpu_s=clock.cpu_s, config=config_dict,
            data={"town": _dataset(town_data), "ood": [_dataset(d) for d in ood_data]},
        )  # fmt: skip
        publish.write_run(out, record)
        summary["plots"] = [str(p) for p in write_report(summary, rows, out / "report")]
    return summary


def _load_dims(dim_model) -> list:
    """``eval_offline``'s ``dim_model`` as a list of ``LoadedModel`` (each a dim one)."""
    from ..learn.checkpoint import LoadedModel
    from .runner import checkpoint_list

    if dim_model is None:
        return []
    items = list(dim_model) if isinstance(dim_model, (list, tuple)) else [dim_model]
    dims = []
    for d in items:
        dims += [d] if hasattr(d, "model") else [LoadedModel.from_checkpoint(p) for p in checkpoint_list(d)]
    for d in dims:
        if d.kind != "dim":
            raise ValueError(f"--dim-model {d.path}: must be a dim checkpoint, got {d.kind}" if len(dims) > 1 else f"--dim-model must be a dim checkpoint, got {d.kind}")
    return dims


def _model_entry(role: str, loaded, methods: list[str]) -> dict:
    """run.json's entry of a model: its checkpoint file's sha256, or, for a model held only
    in memory (``LoadedModel.from_fit``), the sha256 of its serialised state dict."""
    from . import publish

    if loaded.path:
        return publish.checkpoint(role, loaded.path, methods=methods)
    import hashlib
    import io

    buf = io.BytesIO()
    torch.save({k: v.detach().cpu() for k, v in loaded.model.state_dict().items()}, buf)
    return {"role": role, "path": None, "sha256": hashlib.sha256(buf.getvalue()).hexdigest(), "methods": methods, "note": "a model in memory: the sha256 of its torch.save'd state dict"}


def _summary(rows: list[dict], config: dict, dim_model: str | list[str] | None, seconds: float | None) -> dict:
    summary = summarise(rows, config["methods"])
    summary["dim_model"] = dim_model
    summary["seconds"] = seconds
    summary["config"] = config
    return summary


def _write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def write_report(summary: dict, rows: list[dict], out) -> list[Path]:
    """The offline tables (``forecasting.csv``, ``separation.csv``, ``density.csv``,
    ``separation_dim.csv`` when DIM's own NLL was recorded, ``table.txt``),
    ``summary.json`` and the figures, into ``out``; returns the figures."""
    from .offline_plots import plot_offline

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for name in ("forecasting", "separation", "density", "separation_dim"):
        if summary.get(name):
            _write_csv(out / f"{name}.csv", summary[name])
    (out / "summary.json").write_text(json.dumps({k: v for k, v in summary.items() if k != "plots"}, indent=1))
    (out / "table.txt").write_text(format_tables(summary) + "\n")
    return plot_offline(summary, rows, out)


def report_from_folder(folder, out=None) -> dict:
    """``rip report`` of an offline run folder: the summary, tables and figures rebuilt
    from its ``scenes.parquet`` and run.json alone (into ``out``, default ``folder/report``)."""
    import pandas as pd

    from . import publish

    folder = Path(folder)
    run = publish.require_folder(folder)
    if run["kind"] != "offline":
        raise publish.RunFolderError(f"{folder}: a {run['kind']} run, not an offline one")
    rows = pd.read_parquet(folder / run["tables"]["scenes"]).to_dict("records")
    dims = [c["path"] for c in run["checkpoints"] if c["role"] == "dim"]
    summary = _summary(rows, run["config"], dims if len(dims) > 1 else (dims[0] if dims else None), run.get("wall_s"))
    summary["plots"] = [str(p) for p in write_report(summary, rows, Path(out) if out else folder / "report")]
    return summary
