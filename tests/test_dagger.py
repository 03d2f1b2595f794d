"""Tests for DAgger data (Ross et al. 2011) in rip_core.learn.data: the learner drives,
the autopilot labels every visited state with a forked clean future; collections are
aggregated (D <- D u D_i) and hashed as one dataset; ``dagger`` runs the rounds."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rip_core.agents import AgentSpec, build_agent, learner_agent
from rip_core.learn.data import (
    DAggerDriver,
    DataError,
    LearnerConfig,
    aggregate,
    collect,
    load_demonstrations,
    load_meta,
)
from rip_core.learn.dagger import dagger
from rip_core.learn.train import TrainConfig, train
from rip_core.loop.episode import Episode, EpisodeConfig
from rip_core.world.env import WorldConfig
from rip_core.world.expert import Autopilot

# short episodes: Town routes of 50-90 m, at most 8 simulated seconds
WC = WorldConfig(town_route=(50.0, 90.0), time_limit=8.0)
KW = dict(episodes_per_shard=1, progress=False, world_config=WC)
OFFSETS = [5, 10, 15, 20, 25, 30, 35, 40]  # control steps (10 Hz) to the 8 label positions
TINY = {"hidden": 16, "feat": 16, "conv_channels": [4, 8], "conv_kernels": [3, 3], "conv_strides": [2, 2], "ego_hidden": 8}


def test_the_fork_label_is_the_future_the_autopilot_drives():
    """beta = 1 (the autopilot drives every interval): each forked label equals the future
    the episode then actually drove, so a fork replays the clean expert exactly; beta = 0:
    the learner drives every interval and the labels are the expert's, not its own."""
    agent, tracker = build_agent(AgentSpec("dim", planner_kwargs={"num_restarts": 2, "steps": 2}))
    cfg = EpisodeConfig(record_observations=True)
    # focus_m: decisions behind a near leader are labelled too (all of them clean futures)
    drv = DAggerDriver(agent, Autopilot(), beta=1.0, label_every=4, offsets=OFFSETS, focus_m=25.0)
    ep = Episode("Town-v0", drv, seed=5003, tracker=tracker, config=cfg)
    ep.run(max_steps=100)
    checked = 0
    for d, y in drv.labels.items():
        driven = ep.driven_label(ep.decision_steps[d])
        if driven is not None:
            np.testing.assert_array_equal(y, driven)
            checked += 1
    assert checked >= 5 and drv.stats["learner_decisions"] == 0
    assert drv.stats["focus_forks"] > 0 and any(d % 4 for d in drv.labels)

    drv = DAggerDriver(agent, Autopilot(), beta=0.0, label_every=4, offsets=OFFSETS)
    ep = Episode("Town-v0", drv, seed=5003, tracker=tracker, config=cfg)
    ep.run(max_steps=100)
    assert drv.stats["expert_decisions"] == 0 and drv.stats["labels"] >= 5
    assert all(r.driver == "rip" for r in ep.records)  # the learner's plan drove every step
    gaps = [np.abs(y - ep.driven_label(ep.decision_steps[d])).max() for d, y in drv.labels.items() if ep.driven_label(ep.decision_steps[d]) is not None]
    assert max(gaps) > 0.05  # the learner drove otherwise than the label


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    root = tmp_path_factory.mktemp("dagger")
    base = root / "base"
    collect(base, 3, seed=7, **KW)
    learner = root / "tiny.pt"
    train(base, learner, TrainConfig(kind="dim", epochs=1, num_threads=1, model_overrides=TINY), progress=False)
    new = root / "new"
    meta = collect(new, 2, seed=8, val_fraction=0.0, learner=LearnerConfig(str(learner), beta=0.5, label_every=3), make_learner=learner_agent, episode_offset=3, **KW)
    return root, base, learner, new, meta


def test_a_learner_collection_records_its_learner_and_the_labels_cost(parts):
    root, base, learner, new, meta = parts
    lc = meta["config"]["learner"]
    assert lc["checkpoint"] == str(learner) and len(lc["sha256"]) == 64 and lc["beta"] == 0.5
    st = meta["stats"]["learner"]
    assert st["forks"] >= st["labels"] > 0 and 0.0 < st["learner_share"] < 1.0
    assert 0.0 < st["fork_share_of_wall"] < 1.0
    d = load_demonstrations(new, "train")
    assert len(d) == st["labels"] and set(np.unique(d.episode)) <= {3, 4}
    assert meta["counts"]["val"]["samples"] == 0
    with pytest.raises(ValueError, match="Town tasks only"):
        collect(root / "x", 1, tasks=("ripdash/Hills0-v0",), learner=LearnerConfig(str(learner)), make_learner=learner_agent, **KW)
    with pytest.raises(ValueError, match="make_learner"):
        collect(root / "y", 1, learner=LearnerConfig(str(learner)), **KW)  # nothing to build the learner with
    with pytest.raises(ValueError, match="beta"):
        LearnerConfig(str(learner), beta=1.5)


def test_aggregate_is_the_union_hashed_as_one_dataset(parts, tmp_path):
    root, base, learner, new, meta = parts
    agg = aggregate(tmp_path / "agg", [base, new])
    b, n = load_demonstrations(base, "train"), load_demonstrations(new, "train")
    a = load_demonstrations(tmp_path / "agg", "train")
    assert len(a) == len(b) + len(n)
    np.testing.assert_array_equal(a.y, np.concatenate([b.y, n.y]))
    np.testing.assert_array_equal(a.raster, np.concatenate([b.raster, n.raster]))
    np.testing.assert_array_equal(load_demonstrations(tmp_path / "agg", "val").y, load_demonstrations(base, "val").y)
    base_hash, new_hash = load_meta(base)["dataset_hash"], meta["dataset_hash"]
    assert agg["dataset_hash"] not in (base_hash, new_hash)
    assert [p["dataset_hash"] for p in agg["config"]["aggregate_of"]] == [base_hash, new_hash]
    again = aggregate(tmp_path / "agg", [base, new])  # rebuilding gives the same dataset
    assert again["dataset_hash"] == agg["dataset_hash"]
    with pytest.raises(DataError, match="episode"):
        aggregate(tmp_path / "clash", [base, base])  # the same episodes twice
    with pytest.raises(DataError, match="other data"):
        aggregate(tmp_path / "agg", [new, base])
    ood = root / "ood"
    collect(ood, 1, tasks=("ripdash/Hills0-v0",), **KW)
    with pytest.raises(DataError, match="eval-ood"):
        aggregate(tmp_path / "o", [base, ood])


def test_dagger_rounds_aggregate_retrain_and_resume(parts, tmp_path, capsys):
    root, base, learner, new, meta = parts
    out = tmp_path / "dg"
    rounds = dagger(out, base, LearnerConfig(str(learner), label_every=3), iterations=2, episodes=1, betas=[0.5, 0.0], seed=11, progress=False, make_learner=learner_agent)
    assert [r["beta"] for r in rounds] == [0.5, 0.0]
    n_base = load_meta(base)["counts"]["train"]["samples"]
    sizes = [r["samples"]["train"]["samples"] for r in rounds]
    assert sizes[0] == n_base + rounds[0]["new_samples"] and sizes[1] == sizes[0] + rounds[1]["new_samples"]
    assert rounds[1]["learner"] == rounds[0]["model"]  # round 2 is driven by round 1's model
    assert load_meta(out / "iter-2" / "new")["config"]["learner"]["checkpoint"] == str(out / "iter-1" / "learner.pt")
    ids = load_demonstrations(out / "iter-2" / "data", "train").episode
    base_train = load_meta(base)["counts"]["train"]["episodes"]
    assert len(np.unique(ids)) == base_train + 2 and ids.max() == 4  # the base's training episodes, one per round after them
    from rip_core.learn.checkpoint import load_model

    m = load_model(out / "iter-2" / "learner.pt")
    assert m.meta["data_hash"] == rounds[1]["dataset_hash"] and m.kind == "dim"
    assert json.loads((out / "dagger.json").read_text())["rounds"][1]["dataset_hash"] == rounds[1]["dataset_hash"]
    before = (out / "iter-2" / "learner.pt").stat().st_mtime_ns
    again = dagger(out, base, LearnerConfig(str(learner), label_every=3), iterations=2, episodes=1, betas=[0.5, 0.0], seed=11, progress=False, make_learner=learner_agent)
    assert [r["dataset_hash"] for r in again] == [r["dataset_hash"] for r in rounds]
    assert (out / "iter-2" / "learner.pt").stat().st_mtime_ns == before  # resumed, not retrained


@pytest.mark.parametrize(
    "args, needle",
    [
        (("--episodes", "2", "--out", "x", "--iterations", "2"), "--learner"),
        (("--episodes", "2", "--out", "x", "--learner", "/no/such.pt"), "no such file"),
        (("--episodes", "2", "--out", "x", "--aggregate", "a", "b"), "--aggregate"),
        (("--out", "x", "--aggregate", "/no/such/dir"), "no such demonstrations directory"),
        (("--out", "x"), "--episodes"),
    ],
)
def test_collect_bad_input_one_line_exit_2(args, needle, tmp_path):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "rip_core.cli", "collect", *args], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 2
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and needle in err[0], r.stderr
