"""Tests for rip_core.learn.data: collecting expert demonstrations (Assumption 1),
the shard format, determinism across workers, resume, and robust loading."""

from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest

from rip_core.loop.episode import Episode, EpisodeConfig
from rip_core.learn.data import (
    DataError,
    Demonstrations,
    collect,
    episode_seed,
    iter_shards,
    load_demonstrations,
    load_meta,
    split_episodes,
)
from rip_core.world.env import WorldConfig
from rip_core.world.expert import Autopilot

# short episodes: Town routes of 50-90 m, at most 8 simulated seconds (~20 samples each)
WC = WorldConfig(town_route=(50.0, 90.0), time_limit=8.0)
KW = dict(episodes=3, seed=7, episodes_per_shard=1, progress=False, world_config=WC)
ARRAYS = ("raster", "ego", "goals", "command", "y", "episode", "task", "seed", "step", "t")


def _same(a: Demonstrations, b: Demonstrations) -> None:
    assert len(a) == len(b)
    for k in ARRAYS:
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos") / "d"
    meta = collect(out, **KW)
    return out, meta


def _copy(base, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(base[0], dst)
    return dst


def test_meta_and_shards(base):
    out, meta = base
    on_disk = json.loads((out / "meta.json").read_text())
    assert on_disk["dataset_hash"] == meta["dataset_hash"] and len(meta["dataset_hash"]) == 64
    for key in ("config", "versions", "counts", "episodes", "shards", "purpose", "stats", "complete"):
        assert key in meta, key
    assert meta["purpose"] == "train" and meta["complete"]
    cfg = meta["config"]
    assert cfg["tasks"] == ["ripdash/Town-v0"] and cfg["episodes"] == 3 and cfg["seed"] == 7
    assert cfg["T"] == 8 and cfg["spacing_s"] == 0.5 and cfg["obs"]["size"] == 64
    assert set(meta["versions"]) >= {"ripdash", "numpy", "highway-env", "gymnasium", "torch"}
    # 3 episodes, val_fraction 0.1 -> at least one val episode; one episode per shard
    assert meta["counts"]["val"]["episodes"] == 1 and meta["counts"]["train"]["episodes"] == 2
    assert sorted(e["seed"] for e in meta["episodes"]) == [episode_seed(7, i) for i in range(3)]
    assert all({"success", "infractions", "samples", "split"} <= set(e) for e in meta["episodes"])
    for split in ("train", "val"):
        for sh in meta["shards"][split]:
            path = out / sh["file"]
            assert path.name.startswith("shard-") and path.suffix == ".npz"
            with np.load(path, allow_pickle=False) as z:
                header = json.loads(z["header"].tobytes())
                assert header["format_version"] == 1 and header["seeds"] == sh["seeds"]
                assert header["content_hash"] == sh["content_hash"] and header["samples"] == len(z["y"])
                assert z["raster_bits"].dtype == np.uint8 and z["elevation"].dtype == np.float16
    assert not list(out.rglob(".shard-*"))  # no temporary files left


def test_load_shapes(base):
    out, meta = base
    tr = load_demonstrations(out, "train")
    va = load_demonstrations(out, "val")
    for d, split in ((tr, "train"), (va, "val")):
        n = meta["counts"][split]["samples"]
        assert len(d) == n > 0
        assert d.raster.shape == (n, 5, 64, 64) and d.raster.dtype == np.float32
        assert d.ego.shape == (n, 3) and d.goals.shape == (n, 5, 2) and d.y.shape == (n, 8, 2)
        assert d.command.shape == d.episode.shape == d.task.shape == (n,)
        assert set(np.unique(d.raster[:, :3])) <= {0.0, 1.0}
        assert np.all(d.task == "ripdash/Town-v0") and d.purpose == "train"
        assert np.isfinite(d.y).all() and (d.y[:, -1, 0] > d.y[:, 0, 0] - 1e-3).mean() > 0.9  # driving forwards
    assert not set(tr.episode) & set(va.episode)  # whole episodes per split
    sub = tr.subset(np.arange(0, len(tr), 2))
    assert len(sub) == (len(tr) + 1) // 2
    np.testing.assert_array_equal(sub.y, tr.y[::2])
    obs = tr.observation(3)
    assert obs.raster.shape == (5, 64, 64) and obs.goals.shape == (5, 2)
    shards = list(iter_shards(out, "train"))
    assert [s.path.name for s in shards] == ["shard-00000.npz", "shard-00001.npz"]
    assert sum(len(s.demos) for s in shards) == len(tr)
    assert len(load_demonstrations(out, "all")) == len(tr) + len(va)


def test_stored_sample_matches_episode(base):
    """Decoding a shard gives back the raster and the driven plan of the episode itself."""
    out, _ = base
    va = load_demonstrations(out, "val")
    seed = int(va.seed[0])
    ep = Episode("ripdash/Town-v0", Autopilot(), seed=seed, world_config=WC, config=EpisodeConfig(record_observations=True))
    ep.run()
    keep, y = ep.driven_plans()
    assert len(keep) == len(va)
    np.testing.assert_array_equal(va.y, y)
    ras = np.stack([ep.observations[d].raster for d in keep])
    np.testing.assert_array_equal(va.raster[:, :3], ras[:, :3])
    np.testing.assert_allclose(va.raster[:, 3], ras[:, 3], atol=1e-3)
    np.testing.assert_array_equal(va.raster[:, 4], ras[:, 4])  # the motion channel
    np.testing.assert_array_equal(va.command, [ep.observations[d].command for d in keep])
    np.testing.assert_array_equal(va.step, [ep.decision_steps[d] for d in keep])


def test_a_collection_without_the_motion_channel_stores_four(tmp_path):
    """``obs.history_s = 0``: the 4-channel raster of the collections made before the
    motion channel is stored and read back as 4 channels, equal to the episode's."""
    from dataclasses import replace

    from rip_core.world.observe import ObsConfig

    wc = replace(WC, obs=ObsConfig(history_s=0.0))
    collect(tmp_path / "d4", episodes=1, seed=7, val_fraction=0.0, progress=False, world_config=wc)
    tr = load_demonstrations(tmp_path / "d4", "train")
    ep = Episode("ripdash/Town-v0", Autopilot(), seed=int(tr.seed[0]), world_config=wc, config=EpisodeConfig(record_observations=True))
    ep.run()
    keep, _ = ep.driven_plans()
    ras = np.stack([ep.observations[d].raster for d in keep])
    assert tr.raster.shape[1] == ras.shape[1] == 4
    np.testing.assert_array_equal(tr.raster[:, :3], ras[:, :3])


def test_determinism_and_workers(base, tmp_path):
    """Same seed -> identical data; workers=2 gives the same shards as workers=1."""
    out, meta = base
    meta2 = collect(tmp_path / "w2", workers=2, **KW)
    assert meta2["dataset_hash"] == meta["dataset_hash"]
    assert meta2["last_run"]["workers"] == 2 and meta2["last_run"]["collected_shards"] == 3
    for split in ("train", "val"):
        _same(load_demonstrations(out, split), load_demonstrations(tmp_path / "w2", split))


def test_resume_skips_and_completes(base, tmp_path):
    out, meta = base
    d = _copy(base, tmp_path)
    files = sorted(d.rglob("shard-*.npz"))
    mtimes = {p: p.stat().st_mtime_ns for p in files}
    again = collect(d, **KW)
    assert again["last_run"]["collected_shards"] == 0 and again["last_run"]["skipped_shards"] == 3
    assert {p: p.stat().st_mtime_ns for p in files} == mtimes
    # a partially finished run: one shard never written, one cut short by a crash
    (d / "train" / "shard-00001.npz").unlink()
    bad = d / "val" / "shard-00000.npz"
    bad.write_bytes(bad.read_bytes()[:500])
    with pytest.raises(DataError, match="missing"):
        load_demonstrations(d, "train")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fixed = collect(d, **KW)
    assert fixed["last_run"]["collected_shards"] == 2 and fixed["last_run"]["skipped_shards"] == 1
    assert fixed["dataset_hash"] == meta["dataset_hash"]
    assert (d / "train" / "shard-00000.npz").stat().st_mtime_ns == mtimes[d / "train" / "shard-00000.npz"]
    _same(load_demonstrations(d, "val"), load_demonstrations(out, "val"))


def test_corrupt_shard_names_file_and_skip_bad(base, tmp_path):
    out, meta = base
    d = _copy(base, tmp_path)
    bad = d / "train" / "shard-00000.npz"
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError) as e:
        load_demonstrations(d, "train")
    msg = str(e.value)
    assert str(bad) in msg and "\n" not in msg
    with pytest.warns(UserWarning, match="shard-00000"):
        rest = load_demonstrations(d, "train", skip_bad=True)
    good = meta["shards"]["train"][1]["samples"]
    assert len(rest) == good and np.all(rest.episode == meta["shards"]["train"][1]["episodes"][0])
    assert len(load_demonstrations(d, "val")) == meta["counts"]["val"]["samples"]  # other split untouched


def test_foreign_and_tampered_shards(base, tmp_path):
    d = _copy(base, tmp_path)
    path = d / "train" / "shard-00001.npz"
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}

    def expect(match):
        with pytest.raises(DataError, match=match) as e:
            load_demonstrations(d, "train")
        assert str(path) in str(e.value) and "\n" not in str(e.value)

    path.write_bytes(b"this is not a zip file at all")
    expect("unreadable")
    np.savez_compressed(path, **{k: v for k, v in arrays.items() if k != "y"})
    expect("missing keys: y")
    header = json.loads(arrays["header"].tobytes())
    np.savez_compressed(path, **{**arrays, "header": np.frombuffer(json.dumps({**header, "format_version": 99}).encode(), np.uint8)})
    expect("format version 99")
    y = arrays["y"].copy()
    y[0, 0, 0] += 1.0
    np.savez_compressed(path, **{**arrays, "y": y})
    expect("hash mismatch")


def test_config_mismatch_and_missing(base, tmp_path):
    d = _copy(base, tmp_path)
    with pytest.raises(DataError, match=r"meta\.json.*different config.*seed"):
        collect(d, **{**KW, "seed": 8})
    with pytest.raises(DataError, match="meta.json"):
        collect(d, **{**KW, "episodes": 4})
    with pytest.raises(DataError, match="no such"):
        load_demonstrations(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="meta.json"):
        load_demonstrations(tmp_path / "empty")
    with pytest.raises(DataError, match="meta.json"):
        load_meta(tmp_path / "empty")


def test_ood_collection_is_for_evaluation(tmp_path):
    out = tmp_path / "ood"
    meta = collect(out, 1, tasks=("ripdash/Roundabouts1-v0",), progress=False, world_config=WorldConfig(time_limit=6.0))
    assert meta["purpose"] == "eval-ood" and meta["counts"]["val"]["episodes"] == 0
    d = load_demonstrations(out)
    assert d.purpose == "eval-ood" and len(d) > 0 and np.all(d.task == "ripdash/Roundabouts1-v0")
    with pytest.raises(DataError, match="eval-ood"):
        load_demonstrations(out, purpose="train")


def test_split_is_deterministic():
    seeds = [episode_seed(3, i) for i in range(40)]
    a = split_episodes(seeds, 0.1)
    assert a == split_episodes(seeds, 0.1) and a.count("val") == 4
    assert split_episodes(seeds[:2], 0.1).count("val") == 1
    assert split_episodes(seeds[:1], 0.1) == ["train"]
    assert split_episodes(seeds, 0.0).count("val") == 0
    # an episode's split depends on its seed, not on its position
    b = split_episodes(seeds[::-1], 0.1)[::-1]
    assert a == b


def test_throttle_perturbations_push_forward_and_stay_out_of_the_labels():
    """``--perturb-accel``: on the perturbed steps the autopilot accelerates 1-2 m/s2 more
    than the clean expert would in the same state (and nowhere else), and a collected
    sample is kept only when the clean expert drove its whole 4 s future."""
    import copy
    from dataclasses import replace

    from rip_core.learn.data import _encode_episode
    from rip_core.world.expert import AutopilotConfig

    cfg = AutopilotConfig(perturb_accel_rate=0.15)
    agent = Autopilot(cfg)
    ep = Episode("Town-v0", agent, seed=3, world_config=WorldConfig(town_route=(120.0, 200.0), time_limit=30.0), config=EpisodeConfig(record_observations=True))
    extra = {}
    while not ep.done:
        clean = copy.deepcopy(agent)
        clean.cfg = replace(cfg, perturb_accel_rate=0.0)
        a_clean, s_clean = clean.control(copy.deepcopy(ep.world))
        step = agent._step
        r = ep.step()
        extra[step] = (r.acceleration - a_clean, r.steering - s_clean)
    pushed = sorted(agent.perturbed)
    assert len(pushed) >= 10, "no throttle perturbation in 30 s at 0.15 per second"
    for k, (da, ds) in extra.items():
        assert abs(ds) < 1e-9
        if k in agent.perturbed:
            assert 1.0 - 1e-5 <= da <= 2.0 + 1e-5, (k, da)
        else:
            assert abs(da) < 1e-9, (k, da)
    arrays = _encode_episode(ep, 0, "ripdash/Town-v0")
    span = int(round(ep.cfg.horizon_s * ep.world.config.sim_hz))
    kept = arrays["step"]
    assert 0 < len(kept) < len(ep.decision_steps)
    for k in kept:
        assert not any(j in agent.perturbed for j in range(k, k + span))
