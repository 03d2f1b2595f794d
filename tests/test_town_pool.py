"""`rip calibrate` and `rip adapt` run as the README writes them on a
fresh clone. There is no data/town there; the first run collects a small Town pool into
it (with a progress bar) and later runs reuse it. Small version: a 2-episode pool."""

from __future__ import annotations

import json
import math
import subprocess
import sys


def rip(*args: str, cwd, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rip_core.cli", *args], capture_output=True, text=True, timeout=timeout, cwd=cwd)


def test_first_run_collects_the_town_pool_and_later_runs_reuse_it(tmp_path):
    r = rip("calibrate", "--method", "quantile", "--scenes", "4", "--planner", "sample", "--pool-episodes", "2", "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "data/town: no Town demonstrations yet; collecting a pool of 2 autopilot episodes" in r.stderr
    assert "collect" in r.stderr and "ep" in r.stderr  # the collection's progress bar
    meta = json.loads((tmp_path / "data" / "town" / "meta.json").read_text())
    assert meta["complete"] and meta["counts"]["train"]["episodes"] == 1 and meta["counts"]["val"]["episodes"] == 1
    assert meta["config"]["seed"] == 3 and meta["stats"]["success_rate"] == 1.0
    out = json.loads(r.stdout)
    assert math.isfinite(out["tau"]) and out["tau"] > 0 and out["id_samples"] == 4
    a = rip("adapt", "--task", "Town-v0", "--demos", "0", "--trials", "1", "--town-trials", "0", "--max-seconds", "2", "--planner", "sample", "--out", "out", "--quiet", cwd=tmp_path)
    assert a.returncode == 0, a.stderr[-2000:]
    assert "collecting a pool" not in a.stderr  # the pool is there now
    assert json.loads((tmp_path / "out" / "adaptation.json").read_text())["meta"]["replay"]["data"] == "data/town"
