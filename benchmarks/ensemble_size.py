"""RIP against the number of ensemble members, on the same scenes: success of RIP-MA and
RIP-WCM with K members over the OOD tasks, paired per scene against the mean of the five
DIM seeds (the shipped members driving alone) and against the best of them, from published
run folders alone.

    .venv/bin/python benchmarks/ensemble_size.py benchmarks/carnovel-he benchmarks/ensemble-size/k2 benchmarks/ensemble-size/k3 benchmarks/ensemble-size/k8

The first folder is the full run (DIM as dim@0..dim@4, RIP with all K members); the
others are `rip bench --model ENS_K --methods rip-ma,rip-wcm` runs of a K-member ensemble
(`rip train --join` of DIM checkpoints: the shipped ensemble's first K members, or for
K = 8 its five and the DIMs of training seeds 5-7). Only the trials every folder
drove are compared (the same per-scene seeds: checked). ``--more-dims FOLDER`` adds a
run of further DIM seeds on the same scenes (for K = 8: training seeds 5-7, so that DIM
(mean) is over the same eight models the ensemble joins). Each run's K is read from its
step table. K = 1 is DIM@0: with one member every operator is the model itself. ± is the SE over tasks of the per-task mean
difference.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd


def members(folder: Path) -> int:
    """K of a run's ensemble: how many members scored its RIP decisions (the length of
    the step table's ``loglik_chosen``, one log q per member)."""
    col = pd.read_parquet(folder / "steps.parquet", columns=["method", "decision", "loglik_chosen"])
    return len(col.loc[col["decision"] & col["method"].str.startswith("rip-"), "loglik_chosen"].iloc[0])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="ensemble_size.py", description=__doc__.split("\n\n")[0])
    p.add_argument("full", help="the full run's folder (DIM over seeds and RIP with every member)")
    p.add_argument("runs", nargs="+", help="folders of runs with other numbers of members")
    p.add_argument("--more-dims", default=None, metavar="FOLDER", help="a `rip bench --methods dim --dim-model ...` run of further DIM seeds on the same scenes: DIM (mean) and the best DIM are then taken over the full run's DIMs and these")
    args = p.parse_args(argv)
    full = pd.read_parquet(Path(args.full) / "episodes.parquet")
    if args.more_dims:
        more = pd.read_parquet(Path(args.more_dims) / "episodes.parquet")
        more = more[more["method"].str.startswith("dim")].copy()
        offset = full.loc[full["method"].str.startswith("dim@"), "method"].nunique()  # the full run's DIMs keep dim@0.., these follow
        more["method"] = [f"dim@{offset + int(m.split('@')[1])}" if "@" in m else f"dim@{offset}" for m in more["method"]]
        full = pd.concat([full, more], ignore_index=True)
    runs = {Path(f): pd.read_parquet(Path(f) / "episodes.parquet") for f in args.runs}
    trials = min(int(e["trial"].max()) + 1 for e in runs.values())
    full = full[full["trial"] < trials]
    dims = full[full["method"].str.startswith("dim@")]
    if dims.empty:
        raise SystemExit(f"{args.full}: no dim@k methods (run it with several --dim-model checkpoints)")
    dim_mean = dims.groupby(["task", "trial"])["success"].mean().rename("dim")
    best = dims.groupby("method")["success"].mean().idxmax()  # picked on this run: favours DIM
    dim_best = dims[dims.method == best].set_index(["task", "trial"])["success"].astype(float).rename("best")
    scenes = set(zip(dims[dims.method == "dim@0"].task, dims[dims.method == "dim@0"].seed))
    for m, g in dims.groupby("method"):
        if set(zip(g.task, g.seed)) != scenes:
            raise SystemExit(f"{m}: not the full run's scenes (seeds differ)")
    ks = [members(f) for f in runs]
    rows = []

    def add(k: int, method: str, eps: pd.DataFrame) -> None:
        if set(zip(eps.task, eps.seed)) != scenes:
            raise SystemExit(f"K = {k} {method}: not the full run's scenes (seeds differ)")
        j = pd.concat([eps.set_index(["task", "trial"])["success"].astype(float).rename("m"), dim_mean, dim_best], axis=1, join="inner")
        per_task = (j["m"] - j["dim"]).groupby(level=0).mean()
        vs_best = (j["m"] - j["best"]).groupby(level=0).mean()

        def se(x: pd.Series) -> float:
            return 100 * x.std(ddof=1) / np.sqrt(len(x))

        rows.append((k, method, 100 * j["m"].mean(), 100 * per_task.mean(), se(per_task), (per_task > 0).sum(), (per_task < 0).sum(), (per_task == 0).sum(), 100 * vs_best.mean(), se(vs_best)))

    add(1, "DIM@0 (one member)", dims[dims["method"] == "dim@0"])
    for (f, e), k in sorted(zip(runs.items(), ks), key=lambda x: x[1]):
        for m in sorted(set(e["method"]) - {"autopilot"}):
            add(k, m, e[e["method"] == m])
    k_full = members(Path(args.full))
    for m in ("rip-ma", "rip-wcm"):
        if m in set(full["method"]):
            add(k_full, m, full[full["method"] == m])
    rows.sort(key=lambda r: r[0])
    print(f"{len(scenes)} scenes ({trials} trials of {full['task'].nunique()} tasks); DIM (mean) = the mean of {dims['method'].nunique()} DIM seeds on each scene; best DIM = {best}, the best seed on this run")
    print("DIM seeds: " + ", ".join(f"{m} {100 * g['success'].astype(float).mean():.1f} %" for m, g in sorted(dims.groupby("method"), key=lambda x: int(x[0].split("@")[1]))))
    print("| K | method | success | − DIM (mean), pp | tasks +/−/= | − best DIM, pp |")
    print("|---:|---|---:|---:|---:|---:|")
    for k, m, s, d, e, up, down, tie, b, eb in rows:
        print(f"| {k} | {m} | {s:.1f} % | {d:+.1f} ± {e:.1f} | {up}/{down}/{tie} | {b:+.1f} ± {eb:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
