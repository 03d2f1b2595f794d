"""Tests for rip_core.learn.train: the training loop (Eq. mle, Algorithm 1 lines 1-4:
deep ensemble on bootstrap resamples), early stopping, checkpoints and LoadedModel.

Everything runs on tiny synthetic demonstrations (16x16 rasters) so the file stays fast."""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import rip_core
import rip_core.learn.train as train_mod
from rip_core.learn.data import ARRAY_KEYS, FORMAT_VERSION, DataError, Demonstrations, content_hash
from rip_core.learn.models import bootstrap_episode_indices, bootstrap_indices
from rip_core.learn.checkpoint import CheckpointError, LoadedModel, load_checkpoint, load_model, save_checkpoint
from rip_core.cli.train import add_train_arguments, run_from_args
from rip_core.learn.train import (
    TrainConfig,
    epoch_order,
    evaluate,
    fit,
    train,
)

SIZE, T = 16, 8
TINY = {
    "hidden": 16,
    "feat": 16,
    "conv_channels": [4, 8],
    "conv_kernels": [3, 3],
    "conv_strides": [2, 2],
    "ego_hidden": 8,
    "cil_hidden": 16,
}


def make_demos(n: int, seed: int, flip: bool = False, noise: float = 0.05) -> Demonstrations:
    """Synthetic demonstrations with a learnable rule: forward progress = 0.5 s * speed per
    step; a blob in the left (right) half of channel 0 means drift left (right), command
    1 (2). ``flip`` reverses the rule (a shifted distribution); ``noise``: std of y [m]."""
    rng = np.random.default_rng(seed)
    raster = np.zeros((n, 4, SIZE, SIZE), np.float32)
    side = rng.choice([-1.0, 1.0], size=n)
    for i in range(n):
        col = rng.integers(0, SIZE // 2 - 3) + (0 if side[i] > 0 else SIZE // 2)
        row = rng.integers(0, SIZE - 4)
        raster[i, 0, row : row + 4, col : col + 3] = 1.0
    raster[:, 1] = (rng.random((n, SIZE, SIZE)) < 0.1).astype(np.float32)
    raster[:, 3] = rng.uniform(-1, 1, size=(n, SIZE, SIZE)).astype(np.float16).astype(np.float32)
    speed = rng.uniform(3.0, 12.0, size=n)
    ego = np.stack([speed, rng.normal(0, 0.1, n), rng.normal(0, 1.0, n)], axis=1).astype(np.float32)
    t = np.arange(1, T + 1, dtype=np.float32)
    lat = (-side if flip else side)[:, None] * 0.4 * t[None]
    y = np.stack([speed[:, None] * 0.5 * t[None], lat], axis=-1) + rng.normal(0, noise, (n, T, 2))
    return Demonstrations(
        raster=raster,
        ego=ego,
        goals=np.zeros((n, 5, 2), np.float32),
        command=np.where(side > 0, 1, 2).astype(np.int64),
        y=y.astype(np.float32),
        episode=np.arange(n, dtype=np.int64) // 20,
        task=np.array(["ripdash/Town-v0"] * n),
        seed=np.arange(n, dtype=np.int64) // 20,
        step=np.arange(n, dtype=np.int64) % 20,
        t=(np.arange(n) % 20).astype(np.float32) * 0.2,
    )


def cfg(**kw) -> TrainConfig:
    base = dict(members=3, epochs=3, batch_size=32, lr=3e-3, num_threads=1, patience=0, model_overrides=TINY)
    base.update(kw)
    return TrainConfig(**base)


def write_data_dir(root: Path, train_d: Demonstrations, val_d: Demonstrations, purpose: str = "train") -> dict:
    """Write demonstrations in the ``rip collect`` on-disk format (meta.json + shards)."""
    config = {"format_version": FORMAT_VERSION, "obs": {"size": SIZE, "n_goals": 5}, "T": T, "synthetic": True}
    chash = hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:16]
    shards, hashes = {}, []
    for split, d in (("train", train_d), ("val", val_d)):
        (root / split).mkdir(parents=True, exist_ok=True)
        n = len(d)
        masks = d.raster[:, :3].reshape(n, -1).astype(np.uint8)
        arrays = {
            "raster_bits": np.packbits(masks, axis=1),
            "elevation": d.raster[:, 3].astype(np.float16),
            "ego": d.ego.astype(np.float32),
            "goals": d.goals.astype(np.float32),
            "command": d.command.astype(np.int8),
            "y": d.y.astype(np.float32),
            "episode": d.episode.astype(np.int32),
            "seed": d.seed.astype(np.int64),
            "task": d.task.astype("<U64"),
            "step": d.step.astype(np.int32),
            "t": d.t.astype(np.float32),
        }
        assert set(arrays) == set(ARRAY_KEYS)
        seeds = sorted({int(s) for s in d.seed})
        h = content_hash(arrays)
        header = {"format_version": FORMAT_VERSION, "split": split, "index": 0, "seeds": seeds, "samples": n, "config_hash": chash, "content_hash": h}
        hb = np.frombuffer(json.dumps(header, sort_keys=True).encode(), dtype=np.uint8)
        np.savez_compressed(root / split / "shard-00000.npz", header=hb, **arrays)
        shards[split] = [{"file": f"{split}/shard-00000.npz", "index": 0, "seeds": seeds, "content_hash": h, "samples": n}]
        hashes.append(h)
    meta = {
        "format_version": FORMAT_VERSION,
        "purpose": purpose,
        "config": config,
        "config_hash": chash,
        "complete": True,
        "shards": shards,
        "dataset_hash": hashlib.sha256("".join(hashes).encode()).hexdigest(),
    }
    (root / "meta.json").write_text(json.dumps(meta))
    return meta


@pytest.fixture(scope="module")
def demos():
    return make_demos(192, seed=1), make_demos(64, seed=2)


@pytest.fixture(scope="module")
def trained(demos):
    """One small trained ensemble shared by several tests."""
    return fit(*demos, cfg(epochs=4), progress=False)


# --------------------------------------------------------------------------- training


def test_ensemble_training_lowers_val_nll(trained):
    s, h = trained.summary, trained.history
    assert h[0]["epoch"] == 0 and h[0]["loss"] is None  # the untrained reference
    assert [e["epoch"] for e in h] == list(range(5))
    assert s["epochs_run"] == 4 and s["stopped"] == "max_epochs"
    assert s["best_val"] < s["initial_val"] - 5.0, (s["initial_val"], s["best_val"])
    assert all(e["val_per_member"][k] < h[0]["val_per_member"][k] for e in h[-1:] for k in range(3))
    assert h[-1]["loss"] < h[1]["loss"]
    assert s["n_train"] == 192 and s["n_val"] == 64 and s["members"] == 3
    for key in ("best_epoch", "seconds", "seconds_per_epoch_per_10k"):
        assert key in s
    assert trained.model.training is False


@pytest.fixture
def member_batches(monkeypatch):
    """The sample indices of every batch the members train on ([K, B] each), in order."""
    seen = []
    real = train_mod._member_batch

    def spy(data, idx):
        seen.append(idx.clone())
        return real(data, idx)

    monkeypatch.setattr(train_mod, "_member_batch", spy)
    return seen


@pytest.mark.parametrize("unit", ["episode", "frame"])
def test_members_train_on_their_own_bootstrap_samples(unit, demos, member_batches):
    seen = member_batches
    n, k, seed = len(demos[0]), 3, 5
    boot = bootstrap_episode_indices(demos[0].episode, k, seed) if unit == "episode" else bootstrap_indices(n, k, seed)
    assert all(not np.array_equal(boot[i], boot[j]) for i in range(k) for j in range(i + 1, k))
    res = fit(*demos, cfg(epochs=1, seed=seed, bootstrap=unit), progress=False)
    used = torch.cat(seen, dim=1).numpy()  # [K, N]: everything each member saw in epoch 1
    assert used.shape == (k, n)
    for m in range(k):  # member m saw exactly its own resample D_m, once each draw
        np.testing.assert_array_equal(np.sort(used[m]), np.sort(boot[m]))
        assert len(np.unique(used[m])) < 0.9 * n  # with replacement: some left out
        if unit == "episode":  # whole episodes (but for the last one drawn)
            eps, counts = np.unique(demos[0].episode[used[m]], return_counts=True)
            whole = counts % np.bincount(demos[0].episode)[eps] == 0
            assert (~whole).sum() <= 1
    assert len(set(res.bootstrap["sha256"])) == k
    assert res.bootstrap["unique"] == [len(np.unique(b)) for b in boot]
    assert res.bootstrap["unit"] == unit


def test_full_recipe_members_see_all_the_data_in_their_own_order(demos, member_batches):
    """--members-recipe full (deep ensembles): every member trains on every frame once an
    epoch, in its own order; members differ in initialisation; nothing is resampled."""
    seen = member_batches
    n = len(demos[0])
    res = fit(*demos, cfg(epochs=1, members_recipe="full"), progress=False)
    used = torch.cat(seen, dim=1).numpy()  # [K, N]
    assert used.shape == (3, n)
    for m in range(3):
        np.testing.assert_array_equal(np.sort(used[m]), np.arange(n))
    assert not np.array_equal(used[0], used[1]) and not np.array_equal(used[1], used[2])
    assert res.bootstrap["members_recipe"] == "full" and res.bootstrap["bootstrap"] is False
    assert res.bootstrap["unique"] == [n, n, n] and len(set(res.bootstrap["sha256"])) == 1
    P = res.model.params()
    w = P["encoder.convs.0.weight"]
    assert not torch.equal(w[0], w[1])  # own initialisation (and so own weights)
    assert res.summary["members_recipe"] == "full"


def test_a_stopped_member_keeps_its_own_best_epoch(demos, monkeypatch):
    """Early stopping per member, DIM's rule: a member whose validation NLL has not
    improved for ``patience`` epochs stops, and a later improvement of its (still
    computed) validation loss does not move its best epoch or its kept weights; the run
    goes on until every member has stopped."""
    # scripted validation losses (epoch 0 = untrained): member 0 peaks at epoch 1, stalls
    # for 2 epochs (patience 2: stopped at 3), then 'improves' at epoch 4 -- ignored;
    # member 1 improves until epoch 5, then stalls
    script = {0: [10.0, 11.0], 1: [9.0, 10.0], 2: [9.5, 9.0], 3: [9.6, 8.0], 4: [5.0, 7.0], 5: [4.0, 6.0], 6: [3.0, 6.5], 7: [2.0, 6.6]}
    snaps = {}
    calls = []

    def scripted(kind, model, data, batch_size=256):
        e = len(calls)
        calls.append(e)
        snaps[e] = model.params()["h0_fc.weight"][0].detach().clone()  # member 0's weights after epoch e
        return list(script[e])

    monkeypatch.setattr(train_mod, "evaluate", scripted)
    res = fit(*demos, cfg(epochs=20, patience=2, members=2, members_recipe="full"), progress=False)
    s = res.summary
    assert s["best_epoch_per_member"] == [1, 5]
    assert s["best_val_per_member"] == [9.0, 6.0]
    assert s["stopped_epoch_per_member"] == [3, 7]
    assert s["stopped"] == "early" and s["epochs_run"] == 7
    assert torch.equal(res.model.params()["h0_fc.weight"][0], snaps[1])  # member 0: epoch 1's weights
    assert not torch.equal(snaps[1], snaps[4])  # although it kept training


def test_join_and_extract_members(demos, tmp_path, capsys):
    """DIMs of several seeds joined into one ensemble give the same log q_k as each DIM
    alone; a member extracted from an ensemble is a dim checkpoint with that member's
    log q; mismatched inputs fail in one line."""
    from rip_core.learn.train import extract_member, join_members

    paths = []
    for seed in (0, 1):
        paths.append(tmp_path / f"dim{seed}.pt")
        train(demos, paths[-1], cfg(kind="dim", epochs=1, seed=seed), progress=False)
    joined = tmp_path / "joined.pt"
    s = join_members(paths, joined)
    assert s["members"] == 2 and len(s["sources"]) == 2
    val = demos[1]
    ens = load_model(joined)
    assert ens.kind == "ensemble" and ens.num_members == 2 and ens.meta["recipe"] == "joined(dim)"
    got = ens.loglik(val.raster[0], val.ego[0], val.y[:5])
    for k, p in enumerate(paths):
        np.testing.assert_allclose(got[k], load_model(p).loglik(val.raster[0], val.ego[0], val.y[:5])[0], rtol=1e-5, atol=1e-4)
    one = tmp_path / "member1.pt"
    extract_member(joined, 1, one)
    lm = load_model(one)
    assert lm.kind == "dim" and lm.meta["member_of"]["member"] == 1 and lm.meta["data_hash"] == ens.meta["data_hash"]
    np.testing.assert_allclose(lm.loglik(val.raster[0], val.ego[0], val.y[:5])[0], got[1], rtol=1e-5, atol=1e-4)

    other = tmp_path / "other.pt"  # other data: another normaliser and data hash
    train((make_demos(96, seed=9), demos[1]), other, cfg(kind="dim", epochs=1), progress=False)
    parser = argparse.ArgumentParser(prog="rip train")
    add_train_arguments(parser)
    assert run_from_args(parser.parse_args(["--join", str(paths[0]), str(other), "--out", str(tmp_path / "bad.pt")])) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rip train: error:") and "other.pt" in err and "\n" not in err
    assert not (tmp_path / "bad.pt").exists()
    assert run_from_args(parser.parse_args(["--member-of", str(paths[0]), "--out", str(tmp_path / "m.pt")])) == 2  # a dim has no members to extract
    assert "not an ensemble" in capsys.readouterr().err
    assert run_from_args(parser.parse_args(["--join", str(paths[0]), str(paths[1]), "--out", str(tmp_path / "j2.pt")])) == 0
    assert "K=2" in capsys.readouterr().out


def test_dim_is_one_model_on_all_the_data(demos, member_batches, tmp_path):
    """--kind dim: one imitative model, no bootstrap (every frame once an epoch); it is
    saved as kind 'dim', loads as one member, and only the dim agent accepts it."""
    from rip_core.agents import AgentSpec, load_agent

    seen = member_batches
    path = tmp_path / "dim.pt"
    s = train(demos, path, cfg(kind="dim", epochs=2, members=5), progress=False)
    used = torch.cat(seen, dim=1).numpy()
    assert used.shape == (1, 2 * len(demos[0]))
    np.testing.assert_array_equal(np.sort(used[0, : len(demos[0])]), np.arange(len(demos[0])))
    assert s["members"] == 1 and s["best_val"] < s["initial_val"]
    lm = load_model(path)
    assert lm.kind == "dim" and lm.num_members == 1
    val = demos[1]
    assert lm.loglik(val.raster[0], val.ego[0], val.y[:4]).shape == (1, 4)
    assert lm.sample(val.raster[0], val.ego[0], 3).shape == (1, 3, T, 2)
    agent = load_agent(AgentSpec("dim", checkpoint=str(path), planner_kwargs={"num_restarts": 2, "steps": 1}))
    assert agent.model.num_members == 1
    with pytest.raises(ValueError, match="ensemble"):
        load_agent(AgentSpec("rip-wcm", checkpoint=str(path)))
    with pytest.raises(ValueError):
        fit(*demos, cfg(kind="dim", model_overrides={**TINY, "ensemble_size": 3}), progress=False)


def test_epoch_order_is_a_per_member_shuffle():
    rows = torch.from_numpy(bootstrap_indices(50, 4, 0))
    g = torch.Generator().manual_seed(0)
    a, b = epoch_order(rows, g), epoch_order(rows, g)
    for k in range(4):
        assert torch.equal(a[k].sort().values, rows[k].sort().values)
    assert not torch.equal(a, b)


def test_early_stopping_when_val_stops_improving(demos):
    # lr = 0: the weights never move, so the val loss never improves on the untrained one
    res = fit(*demos, cfg(epochs=20, lr=0.0, patience=2), progress=False)
    assert res.summary["stopped"] == "early"
    assert res.summary["epochs_run"] == 2 < 20
    assert res.summary["best_epoch"] == 0


def test_early_stopping_keeps_the_best_weights():
    # validation plans are much noisier (2 m) than the training ones (5 cm): the fit first
    # helps, then the ever sharper density overfits and the val NLL rises again
    train_d, val_d = make_demos(256, seed=3), make_demos(64, seed=4, noise=2.0)
    res = fit(train_d, val_d, cfg(epochs=25, lr=1e-2, patience=2, members=2), progress=False)
    h, s = res.history, res.summary
    assert s["stopped"] == "early" and s["epochs_run"] < 25
    per_member_best = [min(e["val_per_member"][k] for e in h) for k in range(2)]
    assert per_member_best == pytest.approx(s["best_val_per_member"])
    assert h[-1]["val"] > s["best_val"] + 1.0  # the last epoch is worse than the kept weights
    val_t = train_mod.to_tensors(val_d, res.normaliser, None)
    assert evaluate("ensemble", res.model, val_t) == pytest.approx(s["best_val_per_member"], abs=1e-3)


def test_same_seed_same_weights_and_rng_untouched(demos, tmp_path):
    state = torch.get_rng_state()
    threads = torch.get_num_threads()
    a, b, c = tmp_path / "a.pt", tmp_path / "b.pt", tmp_path / "c.pt"
    train(demos, a, cfg(epochs=2, seed=7), progress=False)
    train(demos, b, cfg(epochs=2, seed=7), progress=False)
    train(demos, c, cfg(epochs=2, seed=8), progress=False)
    assert torch.equal(torch.get_rng_state(), state)
    assert torch.get_num_threads() == threads
    sa, sb, sc = (torch.load(p, weights_only=True)["state_dict"] for p in (a, b, c))
    assert sa.keys() == sb.keys()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


@pytest.mark.parametrize("kind", ["dropout", "cil"])
def test_dropout_and_cil_train_and_round_trip(kind, demos, tmp_path):
    res = fit(*demos, cfg(kind=kind, epochs=3, members=4), progress=False)
    s = res.summary
    assert s["best_val"] < s["initial_val"]
    path = _save(res, tmp_path / f"{kind}.pt")
    before, lm = LoadedModel.from_fit(res), load_model(path)
    assert lm.kind == kind and lm.meta["kind"] == kind
    val = demos[1]
    if kind == "cil":
        assert s["val_metric"] == "l1"
        p1 = lm.predict(val.raster[0], val.ego[0], val.command[0])
        assert p1.shape == (T, 2)
        np.testing.assert_array_equal(p1, before.predict(val.raster[0], val.ego[0], val.command[0]))
        pb = lm.predict(val.raster[:3], val.ego[:3], val.command[:3])
        assert pb.shape == (3, T, 2)
        np.testing.assert_allclose(pb[0], p1, atol=1e-5)
        with pytest.raises(TypeError):
            lm.loglik(val.raster[0], val.ego[0], val.y[:2])
        # it reads the speed alone: another yaw rate or acceleration changes nothing
        ego2 = val.ego[:3].copy()
        ego2[:, 1:] += 5.0
        np.testing.assert_array_equal(lm.predict(val.raster[:3], ego2, val.command[:3]), pb)
        ego3 = val.ego[:3].copy()
        ego3[:, 0] += 5.0
        assert not np.allclose(lm.predict(val.raster[:3], ego3, val.command[:3]), pb)
    else:
        assert lm.num_members == 4 and lm.config.dropout == pytest.approx(0.1)
        ll1 = before.loglik(val.raster[0], val.ego[0], val.y[:5], generator=torch.Generator().manual_seed(0))
        ll2 = lm.loglik(val.raster[0], val.ego[0], val.y[:5], generator=torch.Generator().manual_seed(0))
        assert ll1.shape == (4, 5)
        np.testing.assert_array_equal(ll1, ll2)
        assert np.var(ll1, axis=0).max() > 0  # M passes with different masks disagree


# --------------------------------------------------------------------------- checkpoints


def _save(trained, path) -> Path:
    meta = {"normalisation": trained.normaliser.to_dict(), "history": trained.history, "seed": 0, "data_hash": "test"}
    return save_checkpoint(path, trained.model, meta)


def test_save_load_round_trip_identical_logliks(trained, demos, tmp_path):
    path = _save(trained, tmp_path / "ens.pt")
    model, meta = load_checkpoint(path)
    for key in ("format", "format_version", "kind", "model_config", "normalisation", "package_version", "torch_version", "history", "seed", "data_hash"):
        assert key in meta, key
    assert meta["format"] == "ripdash-checkpoint" and meta["kind"] == "ensemble"
    assert meta["package_version"] == rip_core.__version__ and "state_dict" not in meta
    torch.load(path, weights_only=True)  # plain contents only
    before, after = LoadedModel.from_fit(trained), load_model(path)
    val = demos[1]
    for i in range(3):
        a = before.loglik(val.raster[i], val.ego[i], val.y[:6])
        b = after.loglik(val.raster[i], val.ego[i], val.y[:6])
        assert a.shape == (3, 6)
        np.testing.assert_array_equal(a, b)


def test_loaded_model_helpers(trained, demos):
    lm = LoadedModel.from_fit(trained)
    val = demos[1]
    e_np = lm.normalise_ego(val.ego[:4])
    e_t = lm.normalise_ego(torch.from_numpy(val.ego[:4]))
    np.testing.assert_allclose(e_np, e_t.numpy(), rtol=1e-6)
    assert abs(lm.normalise_ego(demos[0].ego).mean()) < 1e-4  # training stats
    # gradients flow to the plans (gradient-based planning through log q_k(y|x))
    y = torch.from_numpy(val.y[:3]).clone().requires_grad_(True)
    ll = lm.loglik(torch.from_numpy(val.raster[0]), torch.from_numpy(val.ego[0]), y)
    assert isinstance(ll, torch.Tensor) and ll.shape == (3, 3)
    ll.sum().backward()
    assert y.grad is not None and torch.isfinite(y.grad).all()
    s = lm.sample(val.raster[0], val.ego[0], 4, generator=torch.Generator().manual_seed(0))
    assert s.shape == (3, 4, T, 2) and np.isfinite(s).all()
    sb = lm.sample(val.raster[:2], val.ego[:2], 4)
    assert sb.shape == (3, 2, 4, T, 2)
    ctx = lm.encode(val.raster[:2], val.ego[:2])
    assert lm.log_prob_from_context(ctx, torch.from_numpy(val.y[:2]).unsqueeze(1)).shape == (3, 2, 1)
    with pytest.raises(ValueError):
        lm.loglik(val.raster[0][:2], val.ego[0], val.y[:2])  # wrong channel count


def test_bad_checkpoint_files_raise_one_line_errors(trained, tmp_path):
    good = _save(trained, tmp_path / "good.pt")
    data = good.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    rand = tmp_path / "random.pt"
    rand.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {"w": torch.zeros(2)}, "epoch": 3}, foreign)
    tensor_only = tmp_path / "tensor.pt"
    torch.save(torch.zeros(3), tensor_only)
    objects = tmp_path / "objects.pt"
    torch.save({"cfg": argparse.Namespace(a=1)}, objects)
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    newer = tmp_path / "newer.pt"
    obj = torch.load(good, weights_only=True)
    torch.save({**obj, "format_version": 99}, newer)
    broken = tmp_path / "broken_state.pt"
    torch.save({**obj, "state_dict": {"encoder.convs.0.weight": torch.zeros(1)}}, broken)
    cases = {
        truncated: "truncated",
        rand: "not a torch checkpoint",
        foreign: "not a ripdash checkpoint",
        tensor_only: "not a ripdash checkpoint",
        objects: "arbitrary Python objects",
        empty: "empty",
        newer: "format_version",
        broken: "state_dict",
        tmp_path / "missing.pt": "no such",
    }
    for path, what in cases.items():
        with pytest.raises(CheckpointError) as ei:
            load_checkpoint(path)
        msg = str(ei.value)
        assert str(path) in msg and what in msg, msg
        assert "\n" not in msg


# --------------------------------------------------------------------------- data dir + CLI


def test_train_from_a_demonstrations_directory(demos, tmp_path):
    meta = write_data_dir(tmp_path / "demos", *demos)
    out = tmp_path / "models" / "ens.pt"
    s = train(tmp_path / "demos", out, cfg(epochs=1, max_samples=100), progress=False)
    assert s["n_train"] == 100 and s["n_val"] == 64
    assert s["data_hash"] == meta["dataset_hash"]
    ck = torch.load(out, weights_only=True)
    assert ck["data_hash"] == meta["dataset_hash"] and ck["train_config"]["max_samples"] == 100
    assert ck["seed"] == 0 and len(ck["history"]) == 2
    assert not list(out.parent.glob(".*tmp*"))  # written atomically

    ood = tmp_path / "ood"
    write_data_dir(ood, *demos, purpose="eval-ood")
    with pytest.raises(DataError):
        train(ood, None, cfg(epochs=1), progress=False)


def test_cli_entry_points(demos, tmp_path, capsys):
    write_data_dir(tmp_path / "d", *demos)
    parser = argparse.ArgumentParser(prog="rip train")
    add_train_arguments(parser)
    out = tmp_path / "cli.pt"
    argv = ["--data", str(tmp_path / "d"), "--out", str(out), "--members", "2", "--epochs", "1", "--seed", "3", "--threads", "1", "--quiet"]
    for k, v in TINY.items():
        argv += ["--model", f"{k}={json.dumps(v)}"]
    args = parser.parse_args(argv)
    assert args.kind == "ensemble" and args.batch_size == 64 and args.patience == 5
    assert run_from_args(args) == 0
    assert "wrote" in capsys.readouterr().out
    lm = load_model(out)
    assert lm.num_members == 2 and lm.meta["train_config"]["seed"] == 3 and lm.config.hidden == 16

    bad = parser.parse_args(["--data", str(tmp_path / "nope"), "--out", str(tmp_path / "x.pt"), "--quiet"])
    assert run_from_args(bad) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rip train: error:") and "nope" in err and "\n" not in err
    assert not (tmp_path / "x.pt").exists()


def test_without_a_validation_split_the_training_loss_selects(demos):
    empty = demos[1].subset(np.zeros(0, dtype=np.int64))
    with pytest.warns(UserWarning, match="no validation samples"):
        res = fit(demos[0], empty, cfg(epochs=2, members=2), progress=False)
    assert res.summary["n_val"] == 0 and "train" in res.summary["val_metric"]
    assert res.history[-1]["val"] == pytest.approx(res.history[-1]["loss"])


def test_config_validation():
    with pytest.raises(ValueError):
        TrainConfig(kind="gan")
    with pytest.raises(ValueError):
        TrainConfig(model_overrides={"not_a_field": 1})
    with pytest.raises(ValueError):
        TrainConfig(members=0)
    with pytest.raises(ValueError, match="bootstrap"):
        TrainConfig(bootstrap="scene")
    with pytest.raises(ValueError):
        TrainConfig(cil_speed_weight=-1.0)
    c = TrainConfig(kind="cil", model_overrides={"hidden": 8})
    assert TrainConfig.from_dict(c.to_dict()) == c


# --------------------------------------------------------------------------- offline evaluation


def test_eval_offline_reports_both_u_the_floor_and_member_correlation(trained, demos, tmp_path):
    """`rip eval-offline` per family: u on the expert plan and on the planner's own y*,
    the share of steps at the std floor, the members' log q correlation, NLL/minADE/minFDE;
    DIM from its own model (u = 0 on its own y*)."""
    from rip_core.bench.offline import OfflineConfig, eval_offline

    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny matmuls: more threads only wait on each other
    try:
        _eval_offline_checks(trained, demos, tmp_path, OfflineConfig, eval_offline)
    finally:
        torch.set_num_threads(n_threads)


def _eval_offline_checks(trained, demos, tmp_path, OfflineConfig, eval_offline):
    town, ood = tmp_path / "town", tmp_path / "ood"
    write_data_dir(town, demos[0], demos[1])
    shifted = make_demos(16, seed=9, flip=True)
    shifted.task = np.array(["ripdash/Hills0-v0"] * 8 + ["ripdash/BusyTown0-v0"] * 8)
    extra = make_demos(4, seed=10, flip=True)
    extra.task = np.array(["ripdash/Hills0-v0"] * 4)
    write_data_dir(ood, shifted, extra, purpose="eval")
    dim = train(demos, tmp_path / "dim.pt", cfg(kind="dim", epochs=2), progress=False)
    ens = LoadedModel.from_fit(trained)
    cfg_off = OfflineConfig(n_plans=4, steps=2, max_scenes=8, seed=0)
    s = eval_offline(ens, town, [ood], tmp_path / "out", cfg_off, progress=False, dim_model=dim["checkpoint"])
    fams = {e["family"] for e in s["density"]}
    assert fams == {"Town", "Hills", "BusyTown"}
    sep = {e["family"]: e for e in s["separation"]}
    assert set(sep) == {"Hills", "BusyTown", "all OOD"}
    for e in sep.values():
        assert 0.0 <= e["auroc_expert"] <= 1.0 and 0.0 <= e["auroc_plan"] <= 1.0
    rows = list(__import__("csv").DictReader(open(tmp_path / "out" / "scenes.csv")))
    assert len(rows) == 8 + 8 + 8 and {"u_expert", "u_plan_rip-wcm", "floor_share", "ll_0", "ll_2"} <= set(rows[0])
    for r in rows:
        ll = np.array([float(r[f"ll_{k}"]) for k in range(3)])
        assert float(r["u_expert"]) == pytest.approx(np.var(ll), rel=1e-6, abs=1e-9)
        assert float(r["u_plan_dim"]) == 0.0  # DIM is one model: nothing to disagree with
        assert float(r["u_plan_rip-wcm"]) != float(r["u_expert"])  # y* is not y_E
        assert 0.0 <= float(r["floor_share"]) <= 1.0
    town_rows = [r for r in rows if r["family"] == "Town"]
    L = np.array([[float(r[f"ll_{k}"]) for k in range(3)] for r in town_rows])
    c = np.corrcoef(L.T)
    dens = {e["family"]: e for e in s["density"]}
    assert dens["Town"]["member_corr"] == pytest.approx(np.mean(c[np.triu_indices(3, 1)]))
    for e in s["forecasting"]:
        assert {"nll", "minade1", "minade5", "minfde1"} <= set(e) and e["minade5"] <= e["minade1"]
    text = __import__("rip_core.bench.offline", fromlist=["format_tables"]).format_tables(s)
    assert "u(y_E)" in text and "u(y*)" in text and "at floor" in text and "member r" in text
    # with every std at the floor, every step counts as at the floor
    with torch.no_grad():
        ens.model.scale_head.weight.zero_()
        ens.model.scale_head.bias.fill_(-20.0)
    s2 = eval_offline(ens, town, (), None, OfflineConfig(n_plans=2, steps=1, max_scenes=5, methods=("rip-wcm",)), progress=False)
    assert s2["density"][0]["floor_share"] == 1.0
