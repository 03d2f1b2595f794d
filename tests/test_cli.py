"""The `rip` command line as a user runs it (a real subprocess each time)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from rip_core.world.tasks import TASKS


def rip(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rip_core.cli", *args], capture_output=True, text=True, timeout=timeout)


def test_help_lists_commands():
    r = rip("--help")
    assert r.returncode == 0
    for cmd in ("tasks", "render", "drive", "collect", "train", "eval-offline"):
        assert cmd in r.stdout


def test_tasks_one_per_line():
    r = rip("tasks")
    assert r.returncode == 0
    lines = r.stdout.strip().splitlines()
    assert len(lines) == len(TASKS) == 28
    assert lines[0] == "Town-v0 Town"
    fams = [ln.split()[1] for ln in lines]
    assert fams.count("AbnormalTurns") == 7 and fams.count("BusyTown") == 11 and fams.count("Hills") == 4 and fams.count("Roundabouts") == 5
    r = rip("tasks", "Roundabouts")
    assert r.stdout.split() == [w for i in range(5) for w in (f"Roundabouts{i}-v0", "Roundabouts")]


def test_render_writes_png(tmp_path: Path):
    out = tmp_path / "map.png"
    r = rip("render", "Roundabouts1-v0", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000


def test_drive_json_summary_and_plot(tmp_path: Path):
    plot = tmp_path / "drive.png"
    r = rip("drive", "--task", "AbnormalTurns4-v0", "--agent", "autopilot", "--seed", "0", "--json", "--plot", str(plot))
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s["success"] is True and s["infractions"] == 0 and s["distance_m"] > 100
    assert set(s["infractions_by_kind"]) == {"collision", "offroad", "lane_invasion", "wrong_way"}
    assert plot.exists()
    # same seed, same numbers
    r2 = rip("drive", "--task", "AbnormalTurns4-v0", "--agent", "autopilot", "--seed", "0", "--json")
    s2 = json.loads(r2.stdout.strip().splitlines()[-1])
    assert {k: v for k, v in s2.items() if k != "plot"} == {k: v for k, v in s.items() if k != "plot"}


@pytest.mark.parametrize(
    "args, needle",
    [
        (("drive", "--task", "Nowhere-v0"), "unknown task"),
        (("drive", "--task", "Town-v0", "--agent", "teleport"), "unknown agent"),
        (("render", "Town-v0", "--out", "map.jpg"), ".png"),
        (("collect", "--episodes", "0", "--out", "x"), "--episodes"),
        (("collect", "--episodes", "2", "--out", "x", "--perturb-accel", "-1"), "--perturb-accel"),
        (("drive", "--task", "Town-v0", "--agent", "rip-wcm", "--model", "/no/such.pt"), "no such file"),
    ],
)
def test_bad_input_one_line_exit_2(args, needle, tmp_path):
    r = subprocess.run([sys.executable, "-m", "rip_core.cli", *args], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 2
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and needle in err[0], r.stderr


def test_collect_then_reject_foreign_checkpoint(tmp_path: Path):
    data = tmp_path / "demos"
    r = rip("collect", "--episodes", "2", "--out", str(data), "--seed", "3", "--quiet")
    assert r.returncode == 0, r.stderr
    assert (data / "meta.json").exists() and list((data / "train").glob("shard-*.npz"))
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    r = rip("eval-offline", "--model", str(bad), "--data", str(data))
    assert r.returncode == 2 and str(bad) in r.stderr and len(r.stderr.strip().splitlines()) == 1
