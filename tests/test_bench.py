"""`rip bench` / `rip report` end to end on the smoke profile: real episodes, the real
simulator and the shipped models; serial, process-pool and Ray executors give the same
tables; resume; a failing episode is recorded; bad input exits 2."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rip_core.bench.runner import PROFILES, TIMING_COLUMNS, BenchConfig, BenchError, load_tables, make_jobs, run_bench, trial_seed
from rip_core.cli import main as rip_main

SMOKE = PROFILES["smoke"]


def smoke_config(**over) -> BenchConfig:
    return BenchConfig(**{**SMOKE, **over})


def assert_same_tables(a_dir, b_dir):
    for a, b in zip(load_tables(a_dir), load_tables(b_dir)):
        drop = [c for c in TIMING_COLUMNS if c in a.columns]
        pd.testing.assert_frame_equal(a.drop(columns=drop), b.drop(columns=drop), check_exact=True)


@pytest.fixture(scope="module")
def serial_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bench") / "serial"
    s = run_bench(smoke_config(), out, executor="serial", progress=False)
    assert (s.ran, s.failed, s.skipped) == (9, 0, 0)
    return out


def test_smoke_tables_hold_every_episode_and_step(serial_run):
    eps, steps = load_tables(serial_run)
    assert len(eps) == 9 and set(eps["status"]) == {"ok"}
    assert set(eps["method"]) == {"dim", "rip-wcm", "autopilot"} and eps["family"].nunique() == 3
    # every method drives the same scene of a (task, trial); tasks differ
    seeds = eps.groupby("task")["seed"].nunique()
    assert (seeds == 1).all() and eps.groupby("task")["seed"].first().nunique() == 3
    assert make_jobs(smoke_config(trials=3))[0].seed == make_jobs(smoke_config())[0].seed == trial_seed(0, SMOKE["tasks"][0], 0)
    for r in eps.to_dict("records"):  # 10 s cut at 10 Hz unless the episode ended first
        st = steps[(steps["task"] == r["task"]) & (steps["method"] == r["method"])]
        assert len(st) == r["steps"] and r["steps"] <= 100
        assert (r["steps"] == 100) if r["truncated"] else (r["success"] or r["collision"] + r["offroad"] > 0)
        assert r["infractions"] == sum(len(c) for c in st["infractions"])
        assert st["decision"].sum() == r["decisions"] == (r["steps"] + 1) // 2
        dec = st[st["decision"]]
        if r["method"] == "autopilot":
            assert dec["u"].isna().all() and set(st["driver"]) == {"autopilot"}
        else:
            assert dec["u"].notna().all() and (dec["u"] >= 0).all()
            K = 1 if r["method"] == "dim" else 5  # DIM is one model; the ensemble has 5 members
            assert all(len(v) == K for v in dec["loglik_chosen"])
            assert np.isclose(dec["u"], [np.var(v) for v in dec["loglik_chosen"]]).all()  # Eq. (var)
            assert dec["score_chosen"].notna().all() and st[~st["decision"]]["u"].isna().all()
            # the objective of y* splits into its prior and goal terms; scores beside u
            assert np.allclose(dec["prior_term"] + dec["goal_term"], dec["score_chosen"], rtol=1e-4, atol=1e-2)
            assert (dec[["op_single", "op_bcm", "op_ma", "op_wcm"]] >= 0).all().all() and dec["op_disagree"].notna().all()
            assert dec["goal_argmax_is_choice"].notna().all() and (st[~st["decision"]]["op_wcm"] == -1).all()
            assert (dec["u_cand_max"] >= dec["u"] - 1e-6).all() and (dec["u_cand_mean"] <= dec["u_cand_max"] + 1e-9).all()
            assert dec["dim_nll"].notna().all()  # dim its own model's; rip-wcm the shipped DIM's (score_dim)
            if r["method"] == "dim":
                assert np.allclose(dec["dim_nll"], -dec["prior_term"]) and not dec["op_disagree"].any() and dec["member_spread"].isna().all()
            else:
                assert (dec["member_spread"] >= 0).all()
    # the driven distance matches the step positions
    r = eps.iloc[0]
    st = steps[(steps["task"] == r["task"]) & (steps["method"] == r["method"])]
    assert np.linalg.norm(np.diff(st[["ego_x", "ego_y"]].to_numpy(), axis=0), axis=1).sum() == pytest.approx(r["distance_m"], abs=1.0)


def test_cli_bench_process_pool_same_tables_then_report(serial_run, tmp_path):
    out = tmp_path / "proc"
    r = subprocess.run([sys.executable, "-m", "rip_core.cli", "bench", "--profile", "smoke", "--executor", "process", "--workers", "2", "--out", str(out), "--quiet"], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    assert "ran 9 episodes (0 failed)" in r.stdout
    assert_same_tables(serial_run, out)  # same seeds, same tables, whichever executor ran them
    # rip report: Markdown + CSV + PNGs, rebuilt from the stored tables
    assert rip_main(["report", str(out), "--n-boot", "200"]) == 0
    rep = out / "report"
    for name in ("report.md", "summary.json", "carnovel.csv", "per_task.csv", "paired.csv", "detection.csv", "crash.csv", "retention.csv", "recovery.csv"):
        assert (rep / name).stat().st_size > 0, name
    for name in ("detection.png", "retention.png", "success_heatmap.png"):
        assert (rep / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and (rep / name).stat().st_size > 10_000
    md = (rep / "report.md").read_text()
    for needle in ("## Table carnovel", "## Appendix B", "## Paired differences", "## Detection score", "## Retention", "## Recovery score", "| DIM |", "| RIP-WCM (ours) |", "cut at 10 simulated s"):
        assert needle in md, needle
    eps, steps = load_tables(out)
    table = pd.read_csv(rep / "carnovel.csv").set_index(["family", "method"])
    summary = json.loads((rep / "summary.json").read_text())
    fam_json = {(r["family"], r["method"]): r for r in summary["family"]}
    for (fam, m), g in eps.groupby(["family", "method"]):
        assert table.loc[(fam, m), "distance"] == pytest.approx(g["distance_m"].mean())
        assert table.loc[(fam, m), "success"] == pytest.approx(100 * g["success"].mean()) == fam_json[(fam, m)]["success"]
        assert fam_json[(fam, m)]["distance"] == pytest.approx(g["distance_m"].mean()) and fam_json[(fam, m)]["tasks"] == 1
    # paired rip-wcm - dim on the same scenes, per family and over all; detection counts every recorded infraction
    paired = {(r["family"], r["method"], r["reference"]): r for r in summary["paired"]}
    for fam, g in eps.groupby("family"):
        s = g.set_index("method")["success"].astype(float)
        assert paired[(fam, "rip-wcm", "dim")]["success_diff"] == pytest.approx(100 * (s["rip-wcm"] - s["dim"]))
    det = {(r["method"], r["score"]): r for r in summary["detection"]["pooled"]}
    for m in ("dim", "rip-wcm"):
        st = steps[(steps["method"] == m) & (steps["infractions"].map(len) > 0)]
        assert det[(m, "u")]["positives"] == st.groupby(["task", "trial"])["timestamp"].nunique().sum()
        assert det[(m, "u")]["negatives"] > 0
    beyond = ("u_cand_max", "u_cand_mean", "dim_nll")  # the scores beyond the paper (K = 1: no member spread)
    assert {(r["method"], r["score"]) for r in summary["retention"]} == {(m, sc) for m in ("dim", "rip-wcm") for sc in ("u", "nll", *beyond)} | {("rip-wcm", "member_spread")}
    assert {r["score"] for r in summary["detection"]["pooled"] if r["method"] == "rip-wcm"} >= {"u", "member_spread", "dim_nll"}
    assert "spread of the members' best plans [m]" in md and "NLL of y* under the DIM model" in md
    # who decides: the learned planners' operator-disagreement and goal-argmax shares, per family
    obj = {(r["family"], r["method"]): r for r in summary["objective"]}
    assert {m for _, m in obj} == {"dim", "rip-wcm"} and "## Who decides between plans" in md
    for fam, g in eps.groupby("family"):
        st = steps[(steps["method"] == "rip-wcm") & (steps["task"].isin(g["task"])) & steps["decision"] & steps["op_disagree"].notna()]
        assert obj[(fam, "rip-wcm")]["op_disagree"] == pytest.approx(st["op_disagree"].astype(bool).mean())
    # Appendix B: the learned method that drove furthest on Hills is bold in Hills' Distance column
    hills = table.loc["Hills"].drop(index="autopilot")
    best = hills["distance"].idxmax()
    appendix = md.split("## Appendix B", 1)[1].split("## Detection", 1)[0].splitlines()
    head = next(ln for ln in appendix if ln.startswith("| Methods") and "Hills" in ln)
    col = [c.strip() for c in head.split("|")].index(next(c.strip() for c in head.split("|") if c.strip().startswith("Hills") and "Distance" in c))
    rows = appendix[appendix.index(head) + 2 :]
    name = {"dim": "DIM", "rip-wcm": "RIP-WCM (ours)"}
    for m, label in name.items():
        cell = next(ln for ln in rows if ln.startswith(f"| {label} |")).split("|")[col].strip()
        assert cell.startswith("**") == (m == best or round(hills.loc[m, "distance"]) == round(hills.loc[best, "distance"])), (m, cell)
        assert cell.strip("*").startswith(f"{hills.loc[m, 'distance']:.0f} ±")


def test_ray_local_smoke_same_tables(serial_run, tmp_path):
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'ripdash[ray]'); the Ray executor cannot be tested")
    s = run_bench(smoke_config(), tmp_path / "ray", executor="ray", workers=2, progress=False)
    assert (s.ran, s.failed) == (9, 0)
    assert_same_tables(serial_run, tmp_path / "ray")


def test_resume_skips_finished_work(serial_run, tmp_path):
    out = tmp_path / "resume"
    shutil.copytree(serial_run, out)
    gone = sorted((out / "parts").glob("*rip-wcm*.episode.parquet"))[0]
    gone.unlink()  # as if the run had been killed while this episode was in flight
    s = run_bench(smoke_config(), out, executor="serial", progress=False)
    assert (s.ran, s.skipped, s.jobs) == (1, 8, 9)
    assert_same_tables(serial_run, out)
    s = run_bench(smoke_config(), out, executor="serial", progress=False)
    assert (s.ran, s.skipped) == (0, 9)
    # more trials extend the run: only the new ones are driven (autopilot only, to stay quick)
    s = run_bench(smoke_config(trials=2, methods=("autopilot",)), out, executor="serial", progress=False)
    assert (s.ran, s.skipped, s.jobs) == (3, 3, 6)
    eps, _ = load_tables(out)
    assert len(eps) == 12 and sorted(eps[eps["method"] == "autopilot"]["trial"]) == [0, 0, 0, 1, 1, 1]
    # settings that change the numbers cannot be mixed into the same folder
    with pytest.raises(BenchError, match="other settings"):
        run_bench(smoke_config(seed=1), out, executor="serial", progress=False)
    with pytest.raises(BenchError, match="other settings"):
        run_bench(smoke_config(max_seconds=5.0), out, executor="serial", progress=False)


def test_failing_episode_is_recorded_not_fatal(tmp_path):
    bad = tmp_path / "broken.pt"
    bad.write_bytes(b"not a checkpoint" * 64)
    cfg = BenchConfig(tasks=("Hills1-v0",), methods=("dim", "autopilot"), trials=2, max_seconds=3.0, dim_checkpoint=str(bad))
    s = run_bench(cfg, tmp_path / "fail", executor="serial", progress=False)
    assert (s.ran, s.failed) == (4, 2)
    eps, steps = load_tables(tmp_path / "fail")
    dim = eps[eps["method"] == "dim"]
    assert set(dim["status"]) == {"failed"} and dim["error"].str.contains("broken.pt").all() and not dim["success"].any()
    ap = eps[eps["method"] == "autopilot"]
    assert set(ap["status"]) == {"ok"} and (ap["steps"] == 30).all() and len(steps) == 60
    # a rerun retries the failed episodes (still failing: still recorded) and skips the rest
    s = run_bench(cfg, tmp_path / "fail", executor="serial", progress=False)
    assert (s.ran, s.failed, s.skipped) == (2, 2, 2)


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--tasks", "Nowhere-v0"], "unknown task 'Nowhere-v0'"),
        (["--methods", "dim,teleport"], "unknown method 'teleport'"),
        (["--trials", "0"], "--trials must be at least 1"),
        (["--executor", "slurm"], "unknown --executor 'slurm'"),
        (["--workers", "0"], "--workers must be at least 1"),
        (["--profile", "huge"], "unknown --profile 'huge'"),
        (["--model", "/nonexistent/model.pt"], "no such file"),
    ],
)
def test_bad_input_exits_2_with_one_line(args, needle, tmp_path, capsys):
    out = tmp_path / "never"
    assert rip_main(["bench", "--profile", "smoke", "--out", str(out), *args] if "--profile" not in args else ["bench", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("rip bench: error:") and needle in err[0], err
    assert not out.exists()  # nothing written


def test_report_of_missing_or_empty_folder_exits_2(tmp_path, capsys):
    assert rip_main(["report", str(tmp_path / "nope")]) == 2
    (tmp_path / "empty").mkdir()
    assert rip_main(["report", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(e.startswith("rip report: error:") for e in err)
    r = subprocess.run([sys.executable, "-m", "rip_core.cli", "bench", "--trials", "0"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.strip() == "rip bench: error: --trials must be at least 1, got 0"


def test_process_executor_reports_a_dead_worker_and_goes_on():
    """A worker that dies outright (as if killed for memory) is reported through
    ``on_error`` (the runner records the job as failed); no hang, no exception."""
    import os

    from rip_core.bench.executors import ProcessExecutor

    got = list(ProcessExecutor(1).run(os._exit, [3], on_error=lambda job, exc: ("failed", job, type(exc).__name__)))
    assert got == [("failed", 3, "BrokenProcessPool")]
