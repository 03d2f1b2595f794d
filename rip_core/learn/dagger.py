"""DAgger (Ross et al. 2011) over the project's own pieces: ``data.collect`` with a
learner (the learned planner drives, forked clean-autopilot futures label its states),
``data.aggregate`` (D u D_i, hashed as one dataset) and ``train.train`` (the learner
retrained on the aggregate). A module of its own because it uses both ``data`` and
``train``, and ``train`` reads ``data``."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable, Sequence

from ..errors import RipError
from .checkpoint import load_checkpoint
from .data import DataError, LearnerConfig, aggregate, collect, load_meta, write_json
from .train import TrainConfig, train

__all__ = ["dagger"]


def dagger(out_dir, base, learner: LearnerConfig, iterations: int, episodes: int, betas: Sequence[float], seed: int = 1, workers: int = 1, tasks=("ripdash/Town-v0",), progress: bool = True, train_threads: int = 1, make_learner: Callable[[dict], tuple] | None = None) -> list[dict]:
    """DAgger (Ross et al. 2011): ``iterations`` rounds of (1) ``episodes`` episodes driven
    by the current learner mixed with the autopilot (beta of round i: ``betas[i-1]``, the
    last one repeated), labelled by forked autopilot futures, collected with seed
    ``seed + i - 1`` into ``out_dir/iter-i/new`` (all training episodes: the validation
    split stays the base's expert episodes, so every round's validation NLL is measured
    on the same held-out data); (2) ``out_dir/iter-i/data`` = ``base`` + every round's
    new data so far (``aggregate``, hashed); (3) ``out_dir/iter-i/learner.pt``, the
    learner retrained on it with the training config its first checkpoint recorded.
    Resumable: finished collections and a learner whose data hash matches are kept.
    ``make_learner``: as ``collect``'s. Returns one summary per round (also in
    ``out_dir/dagger.json``)."""

    if int(iterations) < 1:
        raise ValueError(f"iterations must be at least 1, got {iterations}")
    if not betas:
        raise ValueError("betas: give at least one")
    out = Path(out_dir)
    base_meta = load_meta(base)
    if base_meta.get("purpose", "train") != "train":
        raise DataError(f"{base}: {base_meta.get('purpose')!r} data cannot be DAgger's base")
    _, ck_meta = load_checkpoint(learner.checkpoint)
    train_config = dict(ck_meta.get("train_config") or {})
    if not train_config:
        raise DataError(f"{learner.checkpoint}: records no training config to retrain the learner with")
    train_config["num_threads"] = int(train_threads)
    offset = 1 + max((int(e["episode"]) for e in base_meta.get("episodes", [])), default=-1)
    parts, rounds, ck = [Path(base)], [], str(learner.checkpoint)
    for i in range(1, int(iterations) + 1):
        beta = float(betas[min(i, len(betas)) - 1])
        new_dir = out / f"iter-{i}" / "new"
        lc = dataclasses.replace(learner, checkpoint=ck, beta=beta)
        m_new = collect(new_dir, episodes, workers=workers, seed=seed + i - 1, tasks=tasks, val_fraction=0.0, progress=progress, learner=lc, make_learner=make_learner, episode_offset=offset)
        offset += int(episodes)
        parts.append(new_dir)
        data_dir = out / f"iter-{i}" / "data"
        m_agg = aggregate(data_dir, parts)
        ck_next = out / f"iter-{i}" / "learner.pt"
        summary = None
        if ck_next.exists():
            try:
                _, old = load_checkpoint(ck_next)
                if old.get("data_hash") == m_agg["dataset_hash"]:
                    summary = old.get("summary")
            except RipError:
                summary = None
        if summary is None:
            summary = train(data_dir, ck_next, TrainConfig.from_dict(train_config), progress=progress)
        rounds.append(
            {
                "iteration": i,
                "beta": beta,
                "learner": ck,
                "learner_sha256": m_new["config"]["learner"]["sha256"],
                "new": str(new_dir),
                "new_samples": m_new["counts"]["train"]["samples"],
                "new_stats": m_new["stats"].get("learner"),
                "data": str(data_dir),
                "dataset_hash": m_agg["dataset_hash"],
                "samples": m_agg["counts"],
                "model": str(ck_next),
                "best_val": summary.get("best_val"),
                "best_val_per_member": summary.get("best_val_per_member"),
            }
        )
        write_json(out / "dagger.json", {"base": str(base), "base_dataset_hash": base_meta.get("dataset_hash"), "first_learner": str(learner.checkpoint), "rounds": rounds})
        ck = str(ck_next)
    return rounds


# ---------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------
