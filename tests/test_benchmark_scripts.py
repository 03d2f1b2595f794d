"""Every script under benchmarks/ runs to its end.

Each script is run as a user runs it (``python benchmarks/NAME.py ...``, a fresh process,
the shipped models, the real simulator) with the smallest arguments that still go
through all of its code, and must exit 0 and print the table it exists for. Their
numbers mean nothing at this size; the point is that no script rots (a benchmark
that prints its tables and then dies on a changed model or a renamed function is a
benchmark nobody can rerun). A script whose smallest run takes minutes is checked
with ``--help`` here and run small under ``-m slow``. A new script must be added to
``TINY``: ``test_every_benchmark_script_has_a_tiny_run`` fails until it is.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
ENSEMBLE = str(ROOT / "rip_core" / "assets" / "ensemble.pt")
DIM = str(ROOT / "rip_core" / "assets" / "dim.pt")

#: script -> (arguments of its smallest run, a line fragment that run prints, whether
#: that run is slow). ``{tmp}`` is the test's temporary folder.
TINY: dict[str, tuple[list[str], str, bool]] = {
    "ablation_barely_trained.py": (["--barely", ENSEMBLE, "--trials", "1", "--goals", "route", "--max-seconds", "4", "--out", "{tmp}/abl.json"], "paired shipped - barely", False),
    "adaptation_tour.py": (["--seconds", "3", "--adapt-steps", "2"], "summary:", False),
    "adaptation_update.py": (["--tasks", "Roundabouts2-v0", "--candidates", "shared:demos=shared", "--steps", "2", "--demo-seconds", "6", "--demos", "5", "--max-seconds", "3"], "| shared |", False),
    "adaptation_curves.py": (["--small", "--workers", "1", "--out", "{tmp}/curves", "--work", "{tmp}/work", "--quiet"], "wrote", True),
    "autopilot_quality.py": (["--tasks", "Roundabouts1-v0", "--trials", "1", "--workers", "1"], "Roundabouts", False),
    "bench_dashboard.py": (["--decisions", "3", "--planners", "sample"], "| sample |", False),
    "bench_memory.py": (["--seconds", "6", "--sample-s", "2", "--viewers", "1", "--scene-clients", "1"], "with the buffer counted apart", False),
    "bench_planning.py": (["--decisions", "1", "--warmup", "0", "--scaling-decisions", "0", "--library-seeds", "1", "--no-compile-check"], "default planner (gradient", False),
    "bench_recording_size.py": (["--steps", "4", "--tasks", "Town-v0,ripdash/Hills1-v0"], "LeRobot export (top 8 candidates", False),
    "bench_runner.py": (["--tasks", "Roundabouts1-v0", "--methods", "autopilot", "--trials", "1", "--max-seconds", "3", "--workers", "1"], "tables identical across rows: True", False),
    "bench_sim.py": (["--seconds", "3", "--tasks", "Town-v0", "--repeat", "1", "--vehicles", "10,20", "--reference", "--rip-bench", "--tasks Roundabouts1-v0 --methods autopilot --trials 1 --max-seconds 2"], "a Town reset <", False),
    "bench_tracker.py": (["--seeds", "1", "--ood-seeds", "0", "--closed-seeds", "0", "--every", "20"], "| Town-v0 | 1 |", False),
    "carnovel_he_stats.py": (["--n-boot", "20"], "rip-wcm", False),
    "dagger_states.py": (["--collect", "1", "{tmp}/town"], "counted 1 data folder", False),
    "ensemble_size.py": (["benchmarks/carnovel-he", "benchmarks/ensemble-size/k2", "benchmarks/ensemble-size/k3"], "| 2 | rip-wcm |", False),
    "ensemble_study.py": (["benchmarks/ensemble-study/study.json", "--out", "{tmp}/study"], "| fullj-0 | ensemble/full", False),
    "closed_loop.py": (["--tasks", "Roundabouts1-v0", "--methods", "dim,autopilot", "--trials", "1", "--workers", "1"], "| Roundabouts1-v0 | dim |", False),
    "goal_compare.py": (["--methods", "dim", "--trials", "1", "--workers", "1", "--max-seconds", "4"], "| dim | route |", False),
    "hills_dynamics.py": ([], "Hills3-v0", False),
    "leader_share.py": (["--town-seeds", "1", "--trials", "0", "--workers", "1"], "| Town | 1 |", False),
    "town_runs.py": (["--first-seed", "5000", "--trials", "1", "--run", "d=dim:" + DIM, "--run", "e=rip-wcm:" + ENSEMBLE + ":2", "--max-steps", "30", "--workers", "1", "--out", "{tmp}/runs"], "| e | rip-wcm | Town-v0 | ", False),
    "objective_shares.py": (["--tasks", "Roundabouts1-v0", "--goals", "route", "--trials", "1", "--max-seconds", "3", "--workers", "1"], "op_disagree", False),
}


def _run(script: str, args: list[str], tmp_path: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}
    env.pop("RIP_FAST_PLANNER", None)
    argv = [a.replace("{tmp}", str(tmp_path)) for a in args]
    return subprocess.run([sys.executable, str(BENCH / script), *argv], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


def _explain(r: subprocess.CompletedProcess) -> str:
    return f"exit {r.returncode}\n--- stdout (end)\n{r.stdout[-3000:]}\n--- stderr (end)\n{r.stderr[-3000:]}"


def test_every_benchmark_script_has_a_tiny_run():
    assert sorted(TINY) == sorted(p.name for p in BENCH.glob("*.py"))


FAST = sorted(s for s, (_, _, slow) in TINY.items() if not slow)


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """Every fast script's tiny run, started at once on two worker threads (each run is
    one process, mostly one core: two at a time halve the wall time on 2 cores)."""
    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(max_workers=2)
    futures = {s: pool.submit(_run, s, TINY[s][0], tmp_path_factory.mktemp(s.removesuffix(".py"))) for s in FAST}
    yield futures
    pool.shutdown(wait=True, cancel_futures=True)


@pytest.mark.parametrize("script", FAST)
def test_benchmark_script_runs_to_its_end(script, tiny_runs):
    r = tiny_runs[script].result()
    assert r.returncode == 0, _explain(r)
    assert TINY[script][1] in r.stdout + r.stderr, _explain(r)


@pytest.mark.parametrize("script", sorted(s for s, (_, _, slow) in TINY.items() if slow))
def test_slow_benchmark_script_explains_itself(script, tmp_path):
    r = _run(script, ["--help"], tmp_path, timeout=120)
    assert r.returncode == 0 and "usage:" in r.stdout, _explain(r)


@pytest.mark.slow
@pytest.mark.parametrize("script", sorted(s for s, (_, _, slow) in TINY.items() if slow))
def test_slow_benchmark_script_runs_to_its_end(script, tmp_path):
    args, prints, _ = TINY[script]
    r = _run(script, args, tmp_path, timeout=1800)
    assert r.returncode == 0, _explain(r)
    assert prints in r.stdout + r.stderr, _explain(r)


def test_the_planning_benchmarks_first_decision_runs_on_the_shipped_raster():
    """``bench_planning.py``'s compile check times the numba loop's first decision in
    fresh processes (a cold compilation cache, then a warm one: minutes, so the check is
    skipped above). Its child program is run here once on the ordinary cache: it must
    plan on a raster of the model's own channel count."""
    import importlib.util
    import json

    spec = importlib.util.spec_from_file_location("bench_planning", BENCH / "bench_planning.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-c", mod._FIRST_DECISION], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, _explain(r)
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["first_s"] > 0 and out["second_ms"] > 0


@pytest.mark.slow
def test_the_planning_benchmark_runs_with_its_compile_check(tmp_path):
    r = _run("bench_planning.py", ["--decisions", "1", "--warmup", "0", "--scaling-decisions", "0", "--library-seeds", "1"], tmp_path, timeout=1800)
    assert r.returncode == 0, _explain(r)
    assert "first decision in a fresh process, cold cache" in r.stdout, _explain(r)
