"""The published layout (``rip_core.bench.publish``) end to end: a small `rip bench` run
with two DIM checkpoints holds run.json (command, commit, packages, the sha256 of every
checkpoint, seeds, trials, wall and CPU time) and its raw tables, `rip report` rebuilds
the same figures from those files alone and reports DIM over its seeds; `rip
eval-offline` and `rip adapt` folders hold the layout and `rip report` rebuilds their
tables from it. Real simulator, real models, real training for the offline check."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from rip_core.bench import publish
from rip_core.bench.runner import load_tables
from rip_core.cli import main as rip_main
from rip_core.learn.checkpoint import default_checkpoint, load_checkpoint, save_checkpoint

ROOT = Path(__file__).resolve().parents[1]
LAYOUT_FILES = ("run.json", "episodes.parquet", "steps.parquet")


def second_dim(path: Path, kind: str = "dim") -> Path:
    """Another DIM (or CIL) checkpoint: the shipped one's weights moved by 2 % of each
    tensor's spread (seeded). A different model of the same kind, as another training
    seed gives."""
    model, meta = load_checkpoint(default_checkpoint(kind))
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.02 * (p.std() if p.numel() > 1 else p.new_zeros(())) * torch.randn(p.shape, generator=g))
    return save_checkpoint(path, model, dict(meta), kind=kind)


@pytest.fixture(scope="module")
def two_dim_run(tmp_path_factory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("published")
    dim2 = second_dim(tmp / "dim-seed7.pt")
    out = tmp / "run"
    r = subprocess.run(
        [sys.executable, "-m", "rip_core.cli", "bench", "--profile", "smoke", "--tasks", "Hills1-v0,Roundabouts1-v0", "--methods", "dim,rip-wcm",
         "--max-seconds", "6", "--dim-model", str(default_checkpoint("dim")), "--dim-model", str(dim2), "--workers", "2", "--out", str(out), "--quiet", "--title", "two DIMs"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "ran 6 episodes (0 failed)" in r.stdout
    return out, dim2


def test_a_small_run_folder_holds_the_layout(two_dim_run):
    out, dim2 = two_dim_run
    assert publish.check_folder(out) == []
    run = json.loads((out / "run.json").read_text())
    assert set(publish.RUN_KEYS) <= set(run) and run["kind"] == "bench" and run["title"] == "two DIMs"
    assert run["command"].startswith("rip bench --profile smoke") and len(run["commit"]) == 40 and run["packages"]["torch"] == torch.__version__
    assert run["trials"] == 1 and run["seeds"]["base"] == 0 and run["wall_s"] > 0 and run["cpu_s"] > 0
    ck = {c.get("method", c["role"]): c for c in run["checkpoints"]}
    assert set(ck) == {"ensemble", "dim@0", "dim@1"}
    assert ck["dim@0"]["sha256"] == publish.sha256(default_checkpoint("dim")) and ck["dim@1"]["sha256"] == publish.sha256(dim2)
    assert ck["ensemble"]["sha256"] == publish.sha256(default_checkpoint("ensemble")) and ck["dim@0"]["path"] == "rip_core/assets/dim.pt"
    eps = pd.read_parquet(out / "episodes.parquet")
    steps = pd.read_parquet(out / "steps.parquet")
    assert sorted(eps["method"].unique()) == ["dim@0", "dim@1", "rip-wcm"] and len(eps) == 6
    # the step table: every column of the step schema but the candidate arrays, the other cars, the goals, the chosen plan and copies
    assert list(steps.columns) == ["task", "method", "trial", *[c for c in publish.STEP_COLUMNS if c != "task"]]
    assert not {"candidates", "loglik", "score", "traffic", "goals", "plan", "proposed_action"} & set(steps.columns) and {"seed", "events", "loglik_chosen", "driver", "u", "ego_x"} <= set(steps.columns)
    dec = steps[steps["decision"]]
    assert all(v is not None and len(v) >= 1 for v in dec["loglik_chosen"]) and steps["seed"].notna().all()  # every decision has the members' log q of its plan
    assert len(steps) == eps["steps"].sum()
    # every DIM drives the same per-scene seed as RIP, and the second checkpoint drove
    assert (eps.groupby("task")["seed"].nunique() == 1).all()
    d0, d1 = (steps[steps["method"] == m].reset_index(drop=True) for m in ("dim@0", "dim@1"))
    n = min(len(d0), len(d1))
    assert not np.allclose(d0["ego_x"][:n], d1["ego_x"][:n]) or not np.allclose(d0["ego_y"][:n], d1["ego_y"][:n])
    # compressed: zstd
    import pyarrow.parquet as pq

    assert pq.ParquetFile(out / "steps.parquet").metadata.row_group(0).column(0).compression == "ZSTD"


def test_rip_report_rebuilds_the_figures_from_the_folder_alone(two_dim_run, tmp_path):
    out, _ = two_dim_run
    bare = tmp_path / "bare"
    bare.mkdir()
    for f in LAYOUT_FILES:
        shutil.copy(out / f, bare / f)  # no parts/, no episodes.csv: the published files only
    assert rip_main(["report", str(out), "--n-boot", "50"]) == 0
    assert rip_main(["report", str(bare), "--n-boot", "50"]) == 0
    a, b = (json.loads((d / "report" / "summary.json").read_text()) for d in (out, bare))
    a.pop("run"), b.pop("run")
    assert a == b
    for png in ("detection.png", "retention.png", "success_heatmap.png"):
        assert (bare / "report" / png).read_bytes()[:4] == b"\x89PNG"


def test_report_gives_dim_as_the_mean_over_its_seeds(two_dim_run):
    out, _ = two_dim_run
    if not (out / "report" / "summary.json").exists():
        assert rip_main(["report", str(out), "--n-boot", "50"]) == 0
    s = json.loads((out / "report" / "summary.json").read_text())
    eps, _ = load_tables(out)
    assert s["seed_groups"] == {"dim": ["dim@0", "dim@1"]}
    fam = {(r["family"], r["method"]): r for r in s["family"]}
    for f, g in eps.groupby("family"):
        per = {m: 100 * h["success"].astype(float).mean() for m, h in g.groupby("method")}
        dist = {m: h["distance_m"].mean() for m, h in g.groupby("method")}
        r = fam[(f, "dim")]
        assert r["success"] == pytest.approx((per["dim@0"] + per["dim@1"]) / 2) and r["seeds"] == 2
        assert r["distance"] == pytest.approx((dist["dim@0"] + dist["dim@1"]) / 2)
        assert r["distance_se_seed"] == pytest.approx(abs(dist["dim@0"] - dist["dim@1"]) / 2)  # SD of two / sqrt(2)
        assert fam[(f, "rip-wcm")].get("distance_se_seed") is None
    # RIP - DIM against the mean and against the best single DIM, on the same scenes
    overall = eps.groupby("method")["success"].mean()
    best = max(["dim@0", "dim@1"], key=lambda m: (overall[m], m == "dim@0"))
    assert s["best_single"] == {"dim": best}
    paired = {(r["family"], r["reference"]): r for r in s["paired"] if r["method"] == "rip-wcm"}
    for f, g in eps.groupby("family"):
        succ = g.set_index("method")["success"].astype(float) * 100
        assert paired[(f, "dim")]["success_diff"] == pytest.approx(succ["rip-wcm"] - (succ["dim@0"] + succ["dim@1"]) / 2)
        assert paired[(f, best)]["reference_kind"] == "best single seed" and paired[(f, "dim")]["reference_kind"] == "mean of 2 seeds"
        assert paired[(f, "dim")]["unpaired"] == 0 and paired[(f, best)]["success_diff"] == pytest.approx(succ["rip-wcm"] - succ[best])
    det = {(r["method"], r["score"]): r for r in s["detection"]["pooled"]}
    if ("dim@0", "nll") in det and ("dim@1", "nll") in det:
        assert det[("dim", "nll")]["auroc"] == pytest.approx(np.nanmean([det[("dim@0", "nll")]["auroc"], det[("dim@1", "nll")]["auroc"]]))
    md = (out / "report" / "report.md").read_text()
    assert "| DIM (mean of 2 seeds) |" in md and "(seeds ± " in md and "RIP-WCM − DIM (mean of 2)" in md and f"RIP-WCM − DIM@{best[-1]} (best single)" in md
    table_carnovel = md.split("## Table carnovel", 1)[1].split("## Appendix B", 1)[0]
    assert "DIM@0" not in table_carnovel and "| DIM@0 |" in md  # the seeds in the appendix, their mean in the main table


def test_cil_over_seeds_drives_the_same_scenes_and_reports_their_mean(tmp_path):
    """`rip bench --cil-model A,B`: each CIL is its own method (cil@0, cil@1) on the same
    per-scene seeds, run.json names both checkpoints, and the report gives CIL as their
    mean with the seed SE."""
    cil2 = second_dim(tmp_path / "cil-seed7.pt", kind="cil")
    out = tmp_path / "run"
    assert rip_main(["bench", "--profile", "smoke", "--tasks", "Hills1-v0,Roundabouts1-v0", "--methods", "cil", "--max-seconds", "6",
                     "--cil-model", f"{default_checkpoint('cil')},{cil2}", "--workers", "1", "--out", str(out), "--quiet", "--title", "two CILs"]) == 0  # fmt: skip
    eps, _ = load_tables(out)
    assert set(eps["method"]) == {"cil@0", "cil@1"}
    seeds = {m: sorted(zip(g["task"], g["seed"])) for m, g in eps.groupby("method")}
    assert seeds["cil@0"] == seeds["cil@1"] and len(seeds["cil@0"]) == 2
    run = json.loads((out / "run.json").read_text())
    shas = {c["sha256"] for c in run["checkpoints"] if c["role"].startswith("cil")}
    assert shas == {publish.sha256(str(default_checkpoint("cil"))), publish.sha256(str(cil2))}
    assert rip_main(["report", str(out), "--n-boot", "50"]) == 0
    s = json.loads((out / "report" / "summary.json").read_text())
    assert s["seed_groups"] == {"cil": ["cil@0", "cil@1"]}
    fam = {(r["family"], r["method"]): r for r in s["family"]}
    for f, g in eps.groupby("family"):
        dist = {m: h["distance_m"].mean() for m, h in g.groupby("method")}
        r = fam[(f, "cil")]
        assert r["seeds"] == 2 and r["distance"] == pytest.approx((dist["cil@0"] + dist["cil@1"]) / 2)
        assert r["distance_se_seed"] == pytest.approx(abs(dist["cil@0"] - dist["cil@1"]) / 2)


def test_bad_dim_lists_exit_2(tmp_path, capsys):
    dim = str(default_checkpoint("dim"))
    for args, needle in ((["--dim-model", f"{dim},{dim}"], "names a checkpoint twice"), (["--methods", "dim@0"], "give its checkpoints with --dim-model"), (["--seeds", "5-2"], "--seeds")):
        assert rip_main(["bench", "--profile", "smoke", "--out", str(tmp_path / "x"), *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "x").exists()


def test_eval_offline_folder_holds_the_layout_and_report_rebuilds_it(tmp_path):
    from test_train import cfg, make_demos, write_data_dir

    from rip_core.bench.offline import OfflineConfig, eval_offline
    from rip_core.learn.train import train

    town, ood = tmp_path / "town", tmp_path / "ood"
    write_data_dir(town, make_demos(96, seed=1), make_demos(24, seed=2))
    shifted = make_demos(8, seed=9, flip=True)
    shifted.task = np.array(["ripdash/Hills0-v0"] * 8)
    write_data_dir(ood, shifted, make_demos(2, seed=10, flip=True), purpose="eval")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        data = (make_demos(96, seed=1), make_demos(24, seed=2))
        ens = train(data, tmp_path / "ens.pt", cfg(epochs=1), progress=False)["checkpoint"]
        dim = train(data, tmp_path / "dim.pt", cfg(kind="dim", epochs=1), progress=False)["checkpoint"]
        s = eval_offline(ens, town, [ood], tmp_path / "out", OfflineConfig(n_plans=3, steps=1, max_scenes=6, seed=0), progress=False, dim_model=dim)
    finally:
        torch.set_num_threads(threads)
    out = tmp_path / "out"
    assert publish.check_folder(out) == []
    run = json.loads((out / "run.json").read_text())
    assert run["kind"] == "offline" and {c["role"]: c["sha256"] for c in run["checkpoints"]} == {"ensemble": publish.sha256(ens), "dim": publish.sha256(dim)}
    assert len(pd.read_parquet(out / "scenes.parquet")) == sum(e["scenes"] for e in s["forecasting"] if e["method"] == "dim") > 0
    first = json.loads((out / "report" / "summary.json").read_text())
    shutil.rmtree(out / "report")
    assert rip_main(["report", str(out)]) == 0
    again = json.loads((out / "report" / "summary.json").read_text())
    first.pop("seconds"), again.pop("seconds")
    assert again == first and again["forecasting"] == s["forecasting"]


def test_eval_offline_with_two_dims_reports_their_mean_and_rebuilds_it(tmp_path, capsys, one_thread):
    """`rip eval-offline --dim-model A,B`: each DIM is its own method on the ensemble's
    scenes, the tables give DIM as the mean of the two with the seed SE, run.json names
    both by sha256, `rip report DIR` rebuilds the same tables; a missing second path is
    refused in one line before anything runs. Tiny real models, trained here."""
    from test_train import cfg, make_demos, write_data_dir

    from rip_core.learn.train import train

    town, ood = tmp_path / "town", tmp_path / "ood"
    write_data_dir(town, make_demos(96, seed=1), make_demos(24, seed=2))
    shifted, extra = make_demos(8, seed=9, flip=True), make_demos(2, seed=10, flip=True)
    shifted.task, extra.task = np.array(["ripdash/Hills0-v0"] * 8), np.array(["ripdash/Hills0-v0"] * 2)
    write_data_dir(ood, shifted, extra, purpose="eval")
    data = (make_demos(96, seed=1), make_demos(24, seed=2))
    ens = train(data, tmp_path / "ens.pt", cfg(epochs=1), progress=False)["checkpoint"]
    dims = [train(data, tmp_path / f"dim-{k}.pt", cfg(kind="dim", epochs=1, seed=k), progress=False)["checkpoint"] for k in (1, 2)]
    out = tmp_path / "out"
    base = ["eval-offline", "--model", str(ens), "--data", str(town), "--ood", str(ood), "--plans", "3", "--max-scenes", "6", "--quiet"]
    assert rip_main([*base, "--dim-model", f"{dims[0]},{dims[1]}", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert publish.check_folder(out) == []

    # the scenes table: both DIMs scored on every scene the ensemble was scored on
    scenes = pd.read_parquet(out / "scenes.parquet")
    assert len(scenes) == 6 + 6 and "nll_dim" not in scenes  # at most 6 per dataset: held-out Town, Hills
    for m in ("dim@0", "dim@1", "rip-wcm"):
        assert scenes[[f"nll_{m}", f"minade1_{m}", f"minfde1_{m}"]].notna().all().all(), m
    assert (scenes["nll_dim@0"] != scenes["nll_dim@1"]).any()  # two models, not one twice
    run = json.loads((out / "run.json").read_text())
    assert run["config"]["methods"] == ["dim@0", "dim@1", "rip-bcm", "rip-ma", "rip-wcm"]
    assert [(c["methods"], c["sha256"]) for c in run["checkpoints"] if c["role"] == "dim"] == [(["dim@0"], publish.sha256(dims[0])), (["dim@1"], publish.sha256(dims[1]))]

    # the forecasting table: per dataset the mean row first, then each seed, on the same scenes
    s = json.loads((out / "report" / "summary.json").read_text())
    for ds in ("Town (held-out)", "Hills"):
        rows = [r for r in s["forecasting"] if r["dataset"] == ds]
        assert [r["method"] for r in rows] == ["dim", "dim@0", "dim@1", "rip-bcm", "rip-ma", "rip-wcm"]
        mean, a, b = rows[:3]
        assert {r["scenes"] for r in rows} == {6} and mean["seeds"] == 2
        for metric in ("nll", "minade1", "minade5", "minfde1"):
            assert mean[metric] == pytest.approx((a[metric] + b[metric]) / 2)
            assert mean[f"{metric}_se_seed"] == pytest.approx(abs(a[metric] - b[metric]) / 2)  # SD (ddof 1) of two / sqrt 2
    sep = [r for r in s["separation_dim"] if r["family"] == "Hills"]
    assert [r["method"] for r in sep] == ["dim", "dim@0", "dim@1"]
    assert sep[0]["auroc_plan"] == pytest.approx((sep[1]["auroc_plan"] + sep[2]["auroc_plan"]) / 2)
    table = (out / "report" / "table.txt").read_text()
    assert "mean over its 2 seeds (dim@0, dim@1)" in table and table.strip() in printed

    # rip report DIR: the same tables from the folder alone
    first = {f: (out / "report" / f).read_text() for f in ("table.txt", "forecasting.csv", "separation.csv", "separation_dim.csv", "density.csv")}
    shutil.rmtree(out / "report")
    assert rip_main(["report", str(out)]) == 0
    assert {f: (out / "report" / f).read_text() for f in first} == first
    again = json.loads((out / "report" / "summary.json").read_text())
    assert again["dim_model"] == [publish.display_path(d) for d in dims] and again["forecasting"] == s["forecasting"]

    # a missing second DIM: one line naming it, exit 2, nothing written
    capsys.readouterr()
    missing = tmp_path / "no-such-dim.pt"
    assert rip_main([*base, "--dim-model", str(dims[0]), "--dim-model", str(missing), "--out", str(tmp_path / "never")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--dim-model {missing}: no such file" in err[0], err
    assert not (tmp_path / "never").exists()


def test_rip_adapt_folder_holds_the_layout_and_report_rebuilds_its_curve(tmp_path):
    out = tmp_path / "adapt"
    args = ["adapt", "--task", "Roundabouts1-v0", "--demos", "0,2", "--trials", "1", "--town-trials", "0", "--max-seconds", "4", "--adapt-episodes", "1", "--tau", "0.05", "--planner", "sample", "--ft-steps", "3", "--replay", "none", "--out", str(out), "--quiet"]
    assert rip_main(args) == 0
    assert publish.check_folder(out) == []
    run = json.loads((out / "run.json").read_text())
    assert run["kind"] == "adaptation" and run["tau"] == 0.05 and run["checkpoints"][0]["sha256"] == publish.sha256(default_checkpoint("ensemble"))
    eps = pd.read_parquet(out / "episodes.parquet")
    steps = pd.read_parquet(out / "steps.parquet")
    assert set(eps["phase"]) == {"adapt", "eval"} and set(steps["phase"]) == {"adapt", "eval"}
    assert (steps[steps["phase"] == "adapt"]["query"]).any()  # tau 0.05: AdaRIP queried while adapting
    assert rip_main(["report", str(out)]) == 0
    mine = {(r["demos"], r["eval_task"]): r for r in csv.DictReader(open(out / "adaptation.csv")) if r["reached"] == "True"}
    rebuilt = {(r["demos"], r["eval_task"]): r for r in csv.DictReader(open(out / "report" / "adaptation.csv")) if r["reached"] == "True"}
    assert mine.keys() == rebuilt.keys() and mine
    for k in mine:
        assert {c: mine[k][c] for c in ("success_rate", "success_se", "buffer_size", "query_rate", "model_version")} == {c: rebuilt[k][c] for c in ("success_rate", "success_se", "buffer_size", "query_rate", "model_version")}


# ----------------------------------------------------------------------------- the published runs


BENCHMARKS = ROOT / "benchmarks"


def run_folders() -> list[Path]:
    return sorted(p.parent for p in BENCHMARKS.rglob("run.json"))


def test_every_published_folder_holds_the_layout():
    """Every folder under benchmarks/ that holds figures (tables, a summary, plots) is a
    run folder or inside one, and every run folder passes the layout's check (an
    archived run may lack tables only where its run.json says which and why)."""
    runs = run_folders()
    kinds = {json.loads((p / "run.json").read_text())["kind"] for p in runs if "archive" not in p.relative_to(BENCHMARKS).parts}
    assert kinds >= {"bench", "offline", "calibration"} and any("archive" in p.relative_to(BENCHMARKS).parts for p in runs)
    for folder in runs:
        assert publish.check_folder(folder) == [], folder
        run = json.loads((folder / "run.json").read_text())
        if not run.get("archived"):
            assert not run.get("missing_tables"), folder  # a run of the shipped models keeps every table
    figures = {p.parent for ext in ("csv", "png", "parquet") for p in BENCHMARKS.rglob(f"*.{ext}")} | {p.parent for p in BENCHMARKS.rglob("summary.json")}
    for d in figures:
        assert any(d == r or r in d.parents for r in runs), f"{d}: figures outside any run folder"


def _commit_blob_sha256(commit: str, path: str) -> str | None:
    """sha256 of ``path`` as committed at ``commit`` (None: no such commit or file here)."""
    r = subprocess.run(["git", "-C", str(ROOT), "show", f"{commit}:{path}"], capture_output=True, timeout=60)
    return hashlib.sha256(r.stdout).hexdigest() if r.returncode == 0 else None


def test_published_runs_name_the_checkpoints_they_used():
    """A run's models are what its run.json records, not what ships now: each shipped
    asset a run names has, at the run's commit, the sha256 its run.json gives (git
    history), so a run stays valid after the assets are replaced; an archived run says
    what replaced its models."""
    if subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True).returncode != 0:
        pytest.skip("not a git checkout: the commits the runs name cannot be read")
    checked = 0
    for folder in run_folders():
        run = json.loads((folder / "run.json").read_text())
        if run.get("archived"):
            assert run.get("replaced_by"), folder
        for c in run["checkpoints"]:
            if not c["path"].startswith(publish.ASSETS) or run.get("dirty") or not run.get("commit"):
                continue  # a checkpoint outside the assets, or a run with uncommitted changes: its hash alone names it
            blob = _commit_blob_sha256(run["commit"], c["path"])
            if blob is not None:
                assert blob == c["sha256"], (folder, c["role"])
                checked += 1
    assert checked >= 10  # the runs' commits are in this history


def test_a_run_of_replaced_models_stays_published_until_archived(two_dim_run, tmp_path, capsys):
    """What happens when the shipped models change after a run: the run still holds the
    layout and its README section (naming the models it ran) still matches it, so
    nothing fails; `rip report --readme` says the run waits for its rerun, and `rip report
    --archive` moves it to benchmarks/archive/ with its run.json saying why."""
    from rip_core.bench.readme import BEGIN, END

    out, _ = two_dim_run
    readme = tmp_path / "README.md"
    readme.write_text(f"# results\n\n{BEGIN}\n{END}\n\nafter the block\n")
    run_dir = tmp_path / "benchmarks" / "two-dims"
    run_dir.mkdir(parents=True)
    for f in LAYOUT_FILES:
        shutil.copy(out / f, run_dir / f)
    assert rip_main(["report", str(run_dir), "--n-boot", "20"]) == 0
    run = json.loads((run_dir / "run.json").read_text())
    old = "ab" * 32  # the DIM of this run, as if dim.pt had been retrained since
    for c in run["checkpoints"]:
        if c.get("method") == "dim@0":
            c["sha256"] = old
    publish.write_run(run_dir, run)
    assert publish.check_folder(run_dir) == []
    assert [c.get("method") for c in publish.replaced_checkpoints(run)] == ["dim@0"]
    capsys.readouterr()
    assert rip_main(["report", "--readme", str(readme)]) == 0
    said = capsys.readouterr().out
    assert f"note: {run_dir} ran models that no longer ship (dim abababab)" in said and "rip report --archive" in said
    text = readme.read_text()
    assert "benchmarks/two-dims/" in text and "dim `abababab` (dim@0)" in text and "| DIM (mean of 2 seeds) |" in text and text.endswith("after the block\n")
    assert rip_main(["report", "--readme", str(readme), "--check"]) == 0  # the assets do not enter the block
    # archived: moved with its files, marked, out of the block
    assert rip_main(["report", "--archive", str(run_dir)]) == 0
    moved = tmp_path / "benchmarks" / "archive" / "two-dims"
    assert not run_dir.exists() and publish.check_folder(moved) == []
    arch = publish.read_run(moved)
    assert arch["archived"] is True and "dim `abababab`" in arch["replaced_by"] and {f.name for f in moved.iterdir()} >= {*LAYOUT_FILES, "report"}
    assert rip_main(["report", "--readme", str(readme), "--check"]) == 2  # the block still shows the run
    capsys.readouterr()
    assert rip_main(["report", "--readme", str(readme)]) == 0
    assert "two-dims" not in readme.read_text() and "note:" not in capsys.readouterr().out
    # bad archive requests: one line, exit 2, nothing moved
    shipped = tmp_path / "benchmarks" / "shipped"
    shutil.copytree(moved, shipped)
    run = publish.read_run(shipped)
    run.pop("archived")
    run["checkpoints"] = [c for c in run["checkpoints"] if c.get("method") != "dim@0"]
    publish.write_run(shipped, run)
    for args, needle in ((["--archive", str(moved)], "archived already"), (["--archive", str(shipped)], "still ship"), (["--archive", str(tmp_path / "nothing")], "no run.json"), (["--replaced-by", "x", "--readme", str(readme)], "goes with --archive")):
        assert rip_main(["report", *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], (args, err)
    assert shipped.is_dir() and moved.is_dir()
    assert rip_main(["report", "--archive", str(shipped), "--replaced-by", "a rerun"]) == 0
    assert publish.read_run(tmp_path / "benchmarks" / "archive" / "shipped")["replaced_by"] == "a rerun"


def test_readme_results_block_matches_the_published_runs():
    """The README's results block is what `rip report --readme` makes of the runs'
    summary.json files: a figure edited by hand, or a run republished without
    regenerating the block, fails here."""
    from rip_core.bench.readme import update_readme

    assert update_readme(ROOT / "README.md", check=True) is False, "README.md's results block is stale: run `rip report --readme README.md`"


def test_published_summaries_recompute_from_the_raw_tables(tmp_path):
    """The headline figures of each run of the shipped models, recomputed from its raw
    tables alone, equal its report's summary.json: success per family and method, the
    paired differences, the window AUROC; the offline tables; tau."""
    from rip_core.adarip import DEFAULT_TAUS
    from rip_core.bench import stats
    from rip_core.bench.adaptation import calibration_report
    from rip_core.bench.offline import report_from_folder

    for folder in run_folders():
        run = json.loads((folder / "run.json").read_text())
        if run.get("archived"):
            continue
        summary = json.loads((folder / "report" / "summary.json").read_text())
        if run["kind"] == "bench":
            eps, steps = load_tables(folder)
            prep = stats.prepare(eps, steps)
            fam = stats.family_table(prep, n_boot=2)
            got = {(r["family"], r["method"]): r["success"] for r in fam.to_dict("records")}
            assert got == pytest.approx({(r["family"], r["method"]): r["success"] for r in summary["family"] if r["method"] in set(eps["method"])}), folder
            pd_ = stats.paired_differences(prep, n_boot=2)
            got = {(r["family"], r["method"], r["reference"]): r["success_diff"] for r in pd_.to_dict("records")}
            want = {(r["family"], r["method"], r["reference"]): r["success_diff"] for r in summary["paired"] if (r["family"], r["method"], r["reference"]) in got}
            assert (want or not got) and all(got[k] == pytest.approx(v) for k, v in want.items()), folder  # a run without a reference method (the ensemble-size runs) has no pairs
            w = stats.window_samples(prep, "u", summary["report"]["horizon_s"])
            for r in summary["detection"]["pooled"]:
                if r["score"] == "u" and r["method"] != "dim":
                    g = w[w["method"] == r["method"]]
                    assert stats.auroc(g["value"], g["label"]) == pytest.approx(r["auroc"]), (folder, r["method"])
        elif run["kind"] == "offline":
            again = report_from_folder(folder, tmp_path / folder.name)
            for k in ("forecasting", "separation", "density"):
                assert len(again[k]) == len(summary[k]) > 0, (folder, k)
                for a, b in zip(again[k], summary[k]):  # rows of a table: its text cells equal, its numbers close
                    assert a.keys() == b.keys() and {c: v for c, v in a.items() if isinstance(v, str)} == {c: v for c, v in b.items() if isinstance(v, str)}, (folder, k)
                    assert {c: v for c, v in a.items() if not isinstance(v, str)} == pytest.approx({c: v for c, v in b.items() if not isinstance(v, str)}, nan_ok=True), (folder, k, a)
        elif run["kind"] == "calibration":
            again = calibration_report(folder, tmp_path / folder.name)
            assert again["rows"] == summary["rows"]
            if publish.replaced_checkpoints(run):
                continue  # a calibration of an ensemble that no longer ships: not the defaults' source
            for r in again["rows"]:
                assert DEFAULT_TAUS[r["planner"]] == pytest.approx(r["tau"], abs=0.005), r  # the shipped default is this calibration's
        elif run["kind"] == "study":  # the selection study's rows, rebuilt from its raw tables and spec
            import importlib.util

            spec = importlib.util.spec_from_file_location("ensemble_study", BENCHMARKS / "ensemble_study.py")
            mod = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(mod)
            cwd = os.getcwd()
            try:
                os.chdir(ROOT)  # the spec names its folders from the repository root
                rows = mod.build(json.loads((ROOT / run["spec"]).read_text()))
            finally:
                os.chdir(cwd)
            assert json.loads(json.dumps(rows)) == summary["rows"], folder


def test_rip_calibrate_publishes_a_calibration_folder(tmp_path, capsys):
    """`rip calibrate --publish DIR` writes the calibration layout (run.json naming the
    ensemble by sha256, the scores, report/summary.json), a second planner joins the same
    folder, and `rip report DIR` recomputes the same tau. Reuses the published scores, so
    nothing is driven."""
    cal = next(f for f in run_folders() if json.loads((f / "run.json").read_text())["kind"] == "calibration" and not json.loads((f / "run.json").read_text()).get("archived"))
    files = publish.read_run(cal)["tables"]
    out = tmp_path / "cal"
    for planner, f in files.items():
        assert rip_main(["calibrate", "--method", "miss", "--scores", str(cal / f), "--planner", planner, "--publish", str(out)]) == 0
        printed = float(capsys.readouterr().out.split("tau = ", 1)[1].split()[0])
        rows = {r["planner"]: r for r in json.loads((out / "report" / "summary.json").read_text())["rows"]}
        assert rows[planner]["tau"] == pytest.approx(printed, rel=1e-3)
    assert publish.check_folder(out) == []
    run = publish.read_run(out)
    assert run["kind"] == "calibration" and set(run["tables"]) == set(files) and len(run["commands"]) == len(files) and run["scores_from"]
    assert [c["sha256"] for c in run["checkpoints"]] == [publish.sha256(default_checkpoint("ensemble"))]
    first = json.loads((out / "report" / "summary.json").read_text())
    shutil.rmtree(out / "report")
    assert rip_main(["report", str(out)]) == 0
    again = json.loads((out / "report" / "summary.json").read_text())
    published = {r["planner"]: r["tau"] for r in json.loads((cal / "report" / "summary.json").read_text())["rows"]}
    assert again["rows"] == first["rows"] and {r["planner"]: r["tau"] for r in again["rows"]} == pytest.approx(published)
    capsys.readouterr()
    bench = tmp_path / "bench"
    bench.mkdir()
    (bench / "run.json").write_text(json.dumps({"kind": "bench"}))
    for args, needle in ((["--method", "quantile", "--publish", str(tmp_path / "q")], "--publish needs --method miss"), (["--method", "miss", "--scores", str(cal / next(iter(files.values()))), "--publish", str(bench)], "not a calibration")):
        assert rip_main(["calibrate", *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], (args, err)
