"""The new `rip report` statistics on the committed CARNOVEL-HE tables (benchmarks/carnovel-he/).

The full run's per-episode and per-step parquet tables are not committed, only the
per-task table (success %, infra/km, mean distance over the 10 trials of each task and
method). From it, what can be recomputed exactly with ``rip_core.bench.stats``:

* family success with the task-clustered SE. Success is 0/1 per trial, so a task's k
  successes of n fix its trials up to order, and the two-stage bootstrap (tasks, then
  trials) does not depend on the order;
* infra/km with the tasks-only clustered SE (a task's totals fix its share of a
  resample; the two-stage SE would need each trial's infractions and km);
* paired differences per family: the mean difference over the shared scenes, the sign
  test over tasks and the tasks-only SE all depend on the task means only. The
  two-stage SE of a paired difference needs which trials of a task each method won,
  which the per-task table does not hold; it is not printed.

    .venv/bin/python benchmarks/carnovel_he_stats.py [--per-task benchmarks/carnovel-he/per_task.csv] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from rip_core.bench import stats
from rip_core.world.tasks import get_task

ROOT = Path(__file__).resolve().parent


def trial_rows(per_task: pd.DataFrame) -> pd.DataFrame:
    """One row per trial: k = round(success n / 100) successes of n, in trial order."""
    rows = []
    for r in per_task.itertuples():
        k = int(round(r.success * r.n / 100.0))
        for j in range(int(r.n)):
            rows.append({"task": r.task, "family": get_task(r.task).family, "method": r.method, "trial": j, "status": "ok", "success": j < k, "infractions": 0, "distance_m": 1.0})
    return pd.DataFrame(rows)


def task_rows(per_task: pd.DataFrame) -> pd.DataFrame:
    """One pseudo-episode per (task, method) holding the task's totals (for the tasks-only ratio SE)."""
    rows = []
    for r in per_task.itertuples():
        km = r.distance * r.n / 1000.0
        rows.append({"task": r.task, "family": get_task(r.task).family, "method": r.method, "trial": 0, "status": "ok", "success": False, "infractions": r.infra_km * km, "distance_m": km * 1000.0})
    return pd.DataFrame(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--per-task", default=str(ROOT / "carnovel-he" / "per_task.csv"))
    ap.add_argument("--carnovel", default=str(ROOT / "carnovel-he" / "carnovel.csv"), help="the committed family table (its episode-level SEs)")
    ap.add_argument("--n-boot", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="also write the tables here")
    a = ap.parse_args(argv)
    pt = pd.read_csv(a.per_task)
    old = pd.read_csv(a.carnovel).set_index(["family", "method"])
    c = stats.SCHEMA
    empty = pd.DataFrame(columns=[c.task, c.method, c.trial, c.step, c.time, c.decision, c.step_infractions])
    trials = stats.prepare(trial_rows(pt), empty, scores=[])
    totals = stats.prepare(task_rows(pt), empty, scores=[])
    fam = stats.family_table(trials, n_boot=a.n_boot, seed=a.seed)
    fam_t = stats.family_table(trials, n_boot=a.n_boot, seed=a.seed, within=False).set_index(["family", "method"])
    inf_t = stats.family_table(totals, n_boot=a.n_boot, seed=a.seed, within=False).set_index(["family", "method"])
    fam["success_se_tasks_only"] = [fam_t.loc[(f, m), "success_se"] for f, m in zip(fam["family"], fam["method"])]
    fam["success_se_committed"] = [old.loc[(f, m), "success_se"] for f, m in zip(fam["family"], fam["method"])]
    fam["infra_km_se_tasks_only"] = [inf_t.loc[(f, m), "infra_km_se"] for f, m in zip(fam["family"], fam["method"])]
    fam["infra_km_se_committed"] = [old.loc[(f, m), "infra_km_se"] for f, m in zip(fam["family"], fam["method"])]
    fam = fam.drop(columns=["infra_km", "infra_km_se", "infra_km_se_episode", "distance", "distance_se", "success_se_episode"])
    fam["infra_km"] = [old.loc[(f, m), "infra_km"] for f, m in zip(fam["family"], fam["method"])]
    pairs = (("rip-bcm", "dim"), ("rip-ma", "dim"), ("rip-wcm", "dim"), ("rip-wcm", "rip-bcm"), ("rip-ma", "rip-bcm"))
    pd_ = stats.paired_differences(trials, pairs, n_boot=a.n_boot, seed=a.seed, within=False)
    pd_ = pd_.rename(columns={"success_diff_se": "success_diff_se_tasks_only"})[["family", "method", "reference", "tasks", "pairs", "success_diff", "success_diff_se_tasks_only", "tasks_better", "tasks_worse", "tasks_tied", "sign_p"]]
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        print(f"# family success (%) and infra/km from {a.per_task}: task-clustered SEs ({a.n_boot} resamples, seed {a.seed})")
        print(fam[["family", "method", "tasks", "n", "success", "success_se", "success_se_tasks_only", "success_se_committed", "infra_km", "infra_km_se_tasks_only", "infra_km_se_committed"]].round(2).to_string(index=False))
        print("\n# paired differences (pp) on the shared scenes; SE over tasks only; exact sign test over tasks (ties dropped)")
        print(pd_.round(3).to_string(index=False))
    if a.json:
        Path(a.json).write_text(json.dumps(stats.to_jsonable({"family": fam, "paired": pd_}), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
