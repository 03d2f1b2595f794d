"""Training the imitative models (Filos et al., ICML 2020, Sec. 3.1; Algorithm 1, lines 1-4).

Reads top to bottom:

1. ``TrainConfig``        one config for a training run (kind, K, epochs, optimiser, ...).
2. Data                   demonstrations -> torch tensors once; ego standardised with the
                          training mean/std (``EgoNormaliser``, stored in the checkpoint).
3. ``fit``                the loop. Deep ensemble, two member recipes
                          (``members_recipe``): "bootstrap", the paper's Alg. 1 (member k
                          trains on its own bootstrap resample D_k of D, line 3; whole
                          EPISODES are resampled, not frames), or "full" (every member on
                          all of D, members differing only in initialisation and batch
                          order: deep ensembles, Lakshminarayanan et al. 2017). ALL K
                          members train in one batched forward/backward pass with one
                          Adam over the stacked parameters, by MLE (Eq. mle, Alg. 1 line
                          4). DIM: ONE imitative model on all of D (no bootstrap; the
                          fused K = 1 ensemble code). MC dropout: one model with dropout
                          p, by NLL. CIL (``baselines``): command-branched regression,
                          L1, plus the speed branch.
                          Validation each epoch; early stopping per member, by DIM's rule:
                          a member stops once ``patience`` epochs pass without a
                          validation improvement and keeps the weights of its own best
                          epoch; the run ends when every member has stopped. K separate
                          runs would select the same epochs (Adam, the decay and the
                          losses act per member).
4. ``train``              data dir (or in-memory (train, val) pair) -> checkpoint + summary,
                          written by ``rip_core.learn.checkpoint.save_checkpoint``.

Checkpoint files (``load_model``, ``LoadedModel``) live in ``rip_core.learn.checkpoint``;
the ``rip train`` command line in ``rip_core.cli.train``.

Units: plans ``y  # [N, T, 2]`` stay in metres (the models scale internally); losses are
the models' own (NLL of y in metres, nats; CIL L1 in normalised plan units).

Speed: the stacked ensemble's convolutions dominate; K = 5 costs ~5x one model. With
more runnable processes than cores, OpenMP's spin-waiting makes 2 threads ~8x slower
than 1; ``OMP_WAIT_POLICY=PASSIVE`` (set before torch is imported) removes that.

Determinism: same data + config (seed included) + ``num_threads`` -> identical weights.
All randomness (init, bootstrap, shuffling, dropout masks) derives from ``config.seed``;
the global torch RNG state is restored after training.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
import torch.nn as nn

from .baselines import cil_loss, perturb_batch
from .checkpoint import KINDS, EgoNormaliser, build_model, file_sha256, plain, save_checkpoint
from .models import (
    ModelConfig,
    bootstrap_episode_indices,
    bootstrap_indices,
    nll_loss,
)

Tensor = torch.Tensor

BOOTSTRAP_UNITS = ("episode", "frame")
#: how the ensemble's members get their data: "bootstrap" (Alg. 1: a resample per member)
#: or "full" (all of D for every member; deep ensembles)
MEMBERS_RECIPES = ("bootstrap", "full")

# ---------------------------------------------------------------------------------------
# 1. Config
# ---------------------------------------------------------------------------------------


@dataclass
class TrainConfig:
    """One training run.

    Attributes:
        kind: "ensemble" (deep ensemble of K imitative models, bootstrap), "dim" (ONE
            imitative model on all the data, the DIM baseline), "dropout" (one imitative
            model with MC dropout) or "cil" (CIL baseline).
        members: K ensemble members; for "dropout" the number of MC passes M used at
            inference (``ModelConfig.mc_samples``); ignored by "dim" and "cil".
        members_recipe: the ensemble's members' data: "bootstrap" (the paper's Alg. 1: each
            member its own resample of D, unit ``bootstrap``) or "full" (every member all of
            D; members differ in initialisation and batch order only). Ensemble kind only.
        bootstrap: the ensemble's resampling unit: "episode" (default: whole episodes with
            replacement, ``bootstrap_episode_indices``) or "frame" (frames, i.i.d.).
        cil_speed_weight: weight of the CIL speed-branch L1 loss (standardised speed).
        cil_perturb: share of each CIL batch whose ego pose is shifted and turned, with the
            raster resampled and the plan bent back onto the expert's path
            (``baselines.perturb_batch``; 0 = off).
        cil_perturb_lateral, cil_perturb_yaw: the largest such shift (m) and turn (degrees).
        epochs: maximum epochs; an epoch is one pass of N samples per member.
        batch_size: samples per member per optimiser step.
        lr: Adam learning rate.
        weight_decay: decoupled (AdamW) weight decay.
        patience: a member stops after this many epochs without a val improvement and keeps
            its best epoch's weights (the run ends when every member has stopped); 0
            disables early stopping.
        min_delta: an improvement must lower the val loss by more than this.
        grad_clip: clip each member's gradient norm to this (None: no clipping). At the
            default settings NLL gradient norms run at 1e2-1e3, so only a large value is a
            spike guard; a small one turns Adam into normalised-gradient steps (slower).
        seed: seed of init, bootstrap, shuffling and dropout masks.
        max_samples: use at most this many training samples (a seeded random subset).
        max_val_samples: use at most this many validation samples (a seeded random subset).
        num_threads: ``torch.set_num_threads`` during training (0: leave as is).
        dropout: dropout p of the "dropout" kind.
        val_batch_size: batch size of the validation pass.
        model_overrides: ``ModelConfig`` fields to override (e.g. ``{"hidden": 128}``);
            they win over the kind's defaults. Data-shaped fields (in_channels,
            raster_size, ego_dim, horizon, pos_dim) are taken from the data.
    """

    kind: str = "ensemble"
    members: int = 5
    epochs: int = 30
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-6
    patience: int = 5
    min_delta: float = 0.0
    grad_clip: float | None = None
    seed: int = 0
    max_samples: int | None = None
    max_val_samples: int | None = None
    num_threads: int = 2
    dropout: float = 0.1
    plan_noise: float = 0.1  # m, std of the plan-noise augmentation (0 = off); density kinds only
    members_recipe: str = "bootstrap"
    bootstrap: str = "episode"
    cil_speed_weight: float = 0.05
    cil_perturb: float = 0.5
    cil_perturb_lateral: float = 2.5
    cil_perturb_yaw: float = 15.0
    val_batch_size: int = 256
    model_overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {', '.join(KINDS)}; got {self.kind!r}")
        for name in ("members", "epochs", "batch_size", "val_batch_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.members_recipe not in MEMBERS_RECIPES:
            raise ValueError(f"members_recipe must be one of {', '.join(MEMBERS_RECIPES)}; got {self.members_recipe!r}")
        if self.bootstrap not in BOOTSTRAP_UNITS:
            raise ValueError(f"bootstrap must be one of {', '.join(BOOTSTRAP_UNITS)}; got {self.bootstrap!r}")
        if self.lr < 0 or self.weight_decay < 0 or self.min_delta < 0 or self.cil_speed_weight < 0:
            raise ValueError("lr, weight_decay, min_delta and cil_speed_weight must be >= 0")
        if not 0.0 <= self.cil_perturb <= 1.0:
            raise ValueError(f"cil_perturb is a share of the batch, in [0, 1]; got {self.cil_perturb}")
        if self.cil_perturb_lateral < 0 or not 0 <= self.cil_perturb_yaw < 45:
            raise ValueError("cil_perturb_lateral must be >= 0 and cil_perturb_yaw in [0, 45) degrees")
        if self.patience < 0 or self.num_threads < 0:
            raise ValueError("patience and num_threads must be >= 0")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        for name in ("max_samples", "max_val_samples"):
            v = getattr(self, name)
            if v is not None and int(v) < 1:
                raise ValueError(f"{name} must be at least 1 (or None), got {v}")
        if self.grad_clip is not None and self.grad_clip <= 0:
            raise ValueError("grad_clip must be positive (or None)")
        self.model_overrides = dict(self.model_overrides or {})
        unknown = set(self.model_overrides) - {f.name for f in dataclasses.fields(ModelConfig)}
        if unknown:
            raise ValueError(f"unknown ModelConfig field(s) in model_overrides: {', '.join(sorted(unknown))}")

    def to_dict(self) -> dict[str, Any]:
        return plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


# ---------------------------------------------------------------------------------------
# 2. Data
# ---------------------------------------------------------------------------------------


@dataclass
class TensorData:
    """Training-ready samples: tensors on the CPU, ego standardised.

    ``raster [N, C, H, W]`` float32 (shares memory with the numpy array when possible),
    ``ego [N, E]`` float32 standardised, ``command [N]`` int64, ``y [N, T, 2]`` float32 metres,
    ``episode [N]`` int64 episode ids (None when the data has none).
    """

    raster: Tensor
    ego: Tensor
    command: Tensor
    y: Tensor
    episode: Tensor | None = None

    def __len__(self) -> int:
        return int(self.y.shape[0])


def _check_demos(d: Any, what: str) -> None:
    for name in ("raster", "ego", "y"):
        if not hasattr(d, name):
            raise ValueError(f"{what}: needs a {name!r} array (a Demonstrations-like object)")
    r, e, y = np.shape(d.raster), np.shape(d.ego), np.shape(d.y)
    if len(r) != 4 or len(e) != 2 or len(y) != 3:
        raise ValueError(f"{what}: expected raster [N,C,H,W], ego [N,E], y [N,T,2]; got {r}, {e}, {y}")
    if not (r[0] == e[0] == y[0]):
        raise ValueError(f"{what}: raster, ego and y hold different sample counts ({r[0]}, {e[0]}, {y[0]})")
    cmd = getattr(d, "command", None)
    if cmd is not None and np.shape(cmd) != (y[0],):
        raise ValueError(f"{what}: command must be [N] = [{y[0]}], got {np.shape(cmd)}")
    if not (np.isfinite(np.asarray(d.ego)).all() and np.isfinite(np.asarray(d.y)).all()):
        raise ValueError(f"{what}: ego or y holds NaN/inf values")


def _subset_indices(n: int, cap: int | None, seed: int, stream: int) -> np.ndarray | None:
    """A seeded random subset of ``cap`` of ``n`` indices (sorted), or None for all."""
    if cap is None or cap >= n:
        return None
    rng = np.random.default_rng([int(seed), stream])
    return np.sort(rng.choice(n, size=int(cap), replace=False))


def to_tensors(d: Any, norm: EgoNormaliser, idx: np.ndarray | None) -> TensorData:
    """Demonstrations-like -> ``TensorData`` (one conversion; no copy of a float32 raster)."""

    def arr(a, dtype):
        a = np.asarray(a)
        if idx is not None:
            a = a[idx]
        return torch.from_numpy(np.ascontiguousarray(a, dtype=dtype))

    n = len(d.y) if idx is None else len(idx)
    cmd = getattr(d, "command", None)
    ep = getattr(d, "episode", None)
    return TensorData(
        raster=arr(d.raster, np.float32),
        ego=torch.from_numpy(np.ascontiguousarray(norm(arr(d.ego, np.float32).numpy()), dtype=np.float32)),
        command=arr(cmd, np.int64) if cmd is not None else torch.zeros(n, dtype=torch.int64),
        y=arr(d.y, np.float32),
        episode=arr(ep, np.int64) if ep is not None else None,
    )


def _array_hash(*demos: Any) -> str:
    """sha256 over the arrays that training reads (raster, ego, command, y) of each set."""
    h = hashlib.sha256()
    for d in demos:
        if d is None:
            h.update(b"<none>")
            continue
        for name in ("raster", "ego", "command", "y"):
            a = getattr(d, name, None)
            if a is None:
                h.update(f"{name}|none|".encode())
                continue
            a = np.ascontiguousarray(a)
            h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
            h.update(memoryview(a).cast("B"))
    return h.hexdigest()


def load_training_data(data: Any) -> tuple[Any, Any, str, str]:
    """``data`` -> ``(train, val, data_hash, source)``.

    ``data`` is a demonstrations directory (``rip collect`` output; its ``meta.json``
    dataset hash is recorded) or an in-memory pair ``(train, val)`` of
    ``Demonstrations``-like objects (``val`` may be None; the hash is then computed
    over the arrays). Raises ``DataError`` (from ``data.py``) for a bad directory.
    """
    if isinstance(data, (str, os.PathLike)):
        from .data import load_demonstrations, load_meta

        meta = load_meta(data)
        train = load_demonstrations(data, "train", purpose="train")
        val = load_demonstrations(data, "val", purpose="train")
        return train, val, str(meta.get("dataset_hash") or ""), str(Path(data))
    if isinstance(data, (tuple, list)) and len(data) == 2:
        train, val = data
        return train, val, "sha256-arrays:" + _array_hash(train, val), "<in-memory>"
    raise TypeError("data must be a demonstrations directory or a (train, val) pair of Demonstrations")


def _model_config(config: TrainConfig, train: TensorData) -> ModelConfig:
    """Data-shaped fields from the data, then the kind's defaults, then the user's overrides."""
    shaped = {
        "in_channels": int(train.raster.shape[1]),
        "raster_size": int(train.raster.shape[2]),
        "ego_dim": int(train.ego.shape[1]),
        "horizon": int(train.y.shape[1]),
        "pos_dim": int(train.y.shape[2]),
    }
    if train.raster.shape[2] != train.raster.shape[3]:
        raise ValueError(f"rasters must be square, got {tuple(train.raster.shape[2:])}")
    kind = {
        "ensemble": {"ensemble_size": config.members},
        "dim": {"ensemble_size": 1},
        "dropout": {"dropout": config.dropout, "mc_samples": config.members},
        "cil": {},
    }[config.kind]
    clash = {k: v for k, v in config.model_overrides.items() if k in shaped and v != shaped[k]}
    if clash:
        raise ValueError(f"model_overrides {clash} contradict the data ({ {k: shaped[k] for k in clash} })")
    over = dict(config.model_overrides)
    if config.kind == "dim" and over.get("ensemble_size", 1) != 1:
        raise ValueError("the dim kind is one model (ensemble_size 1)")
    return ModelConfig.from_dict({**ModelConfig().to_dict(), **kind, **over, **shaped})


# ---------------------------------------------------------------------------------------
# 3. The training loop
# ---------------------------------------------------------------------------------------


def epoch_order(rows: Tensor, generator: torch.Generator) -> Tensor:
    """Each member's own shuffle of its (bootstrap) sample indices.
    ``rows [K, N]`` -> ``[K, N]`` (row k a permutation of rows[k])."""
    keys = torch.rand(rows.shape, generator=generator)
    return torch.gather(rows, 1, keys.argsort(dim=1))


def _member_batch(data: TensorData, idx: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per-member batches for ``idx [K, b]`` -> raster ``[K,b,C,H,W]`` (a transposed view of a
    contiguous ``[b,K,...]`` gather, which is the layout the grouped conv wants), ego
    ``[K,b,E]``, command ``[K,b]``, y ``[K,b,T,2]``."""
    K, b = idx.shape
    flat_bk = idx.t().reshape(-1)
    raster = data.raster.index_select(0, flat_bk).view(b, K, *data.raster.shape[1:]).transpose(0, 1)
    flat = idx.reshape(-1)
    ego = data.ego.index_select(0, flat).view(K, b, -1)
    y = data.y.index_select(0, flat).view(K, b, *data.y.shape[1:])
    return raster, ego, data.command.index_select(0, flat).view(K, b), y


def _jitter(y: Tensor, sigma: float, generator: torch.Generator | None) -> Tensor:
    """Plan-noise augmentation: y + N(0, sigma^2) per position (metres), fresh each batch.
    The autoregressive model then sees prefixes a little off the expert's path, so its
    samples and gradient-ascent plans do not run away after one off-path step."""
    if sigma <= 0:
        return y
    return y + sigma * torch.randn(y.shape, generator=generator, dtype=y.dtype)


def train_loss(kind: str, model: nn.Module, data: TensorData, idx: Tensor, plan_noise: float = 0.0, generator: torch.Generator | None = None, cil_speed_weight: float = 0.0, cil_perturb: tuple[float, float, float] | None = None) -> Tensor:
    """Per-member training objective on batch ``idx [K, b]`` -> ``[K]`` (K = 1 unless ensemble)."""
    if kind in ("ensemble", "dim"):
        raster, ego, _, y = _member_batch(data, idx)
        return nll_loss(model, raster, ego, _jitter(y, plan_noise, generator))  # Eq. mle, each member on its own D_k
    i = idx[0]
    raster, ego, y = data.raster.index_select(0, i), data.ego.index_select(0, i), data.y.index_select(0, i)
    if kind == "dropout":
        return nll_loss(model, raster, ego, _jitter(y, plan_noise, generator)).reshape(1)  # Eq. mle with dropout masks
    if cil_perturb is not None and cil_perturb[0] > 0:
        share, lat, yaw = cil_perturb
        raster, y = perturb_batch(raster, y, generator, share=share, max_lateral=lat, max_yaw_deg=yaw)
    return cil_loss(model, raster, ego, data.command.index_select(0, i), y, "l1", speed_weight=cil_speed_weight).reshape(1)


@torch.no_grad()
def evaluate(kind: str, model: nn.Module, data: TensorData, batch_size: int = 256) -> list[float]:
    """Validation loss per member (mean NLL; L1 for CIL) over all of ``data`` -> [K] floats.
    Runs in eval mode (no dropout) and restores the model's mode."""
    was = model.training
    model.eval()
    n = len(data)
    total = None
    try:
        for s in range(0, n, batch_size):
            sl = slice(s, min(n, s + batch_size))
            r, e, y = data.raster[sl], data.ego[sl], data.y[sl]
            if kind == "cil":
                loss = cil_loss(model, r, e, data.command[sl], y, "l1").reshape(1)
            else:
                loss = nll_loss(model, r, e, y).reshape(-1)  # shared batch: [K] per member
            part = loss.double() * (sl.stop - sl.start)
            total = part if total is None else total + part
    finally:
        model.train(was)
    return [float(v) for v in (total / max(n, 1))] if total is not None else []


def clip_per_member(params: Sequence[Tensor], max_norm: float, stacked: bool) -> Tensor:
    """Clip each member's gradient norm (stacked params: leading K axis) -> norms ``[K]``."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(1)
    if not stacked:
        return torch.nn.utils.clip_grad_norm_(params, max_norm).reshape(1)
    sq = torch.stack([g.pow(2).flatten(1).sum(1) for g in grads]).sum(0)  # [K]
    norm = sq.sqrt()
    scale = (max_norm / (norm + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(scale.view(-1, *([1] * (g.dim() - 1))))
    return norm


@dataclass
class FitResult:
    """What ``fit`` returns: the trained model (best weights) and its bookkeeping."""

    model: nn.Module
    kind: str
    normaliser: EgoNormaliser
    history: list[dict[str, Any]]
    summary: dict[str, Any]
    bootstrap: dict[str, Any]


def fit(
    train_demos: Any,
    val_demos: Any,
    config: TrainConfig,
    progress: bool = True,
    on_epoch: Callable[[dict[str, Any]], None] | None = None,
) -> FitResult:
    """Train a model of ``config.kind`` on in-memory demonstrations (no files written).

    ``train_demos`` / ``val_demos``: ``Demonstrations``-like (``raster [N,C,H,W]``,
    ``ego [N,E]``, ``y [N,T,2]``, ``command [N]``). ``val_demos`` None or empty: early
    stopping and model selection use the training loss (with a warning).
    ``on_epoch(entry)`` is called after every epoch with its history entry.
    """
    _check_demos(train_demos, "train")
    if len(train_demos.y) == 0:
        raise ValueError("train: no training samples")
    has_val = val_demos is not None and len(val_demos.y) > 0
    if has_val:
        _check_demos(val_demos, "val")
    else:
        warnings.warn("no validation samples: early stopping and model selection use the training loss", stacklevel=2)
    t_start = time.perf_counter()
    old_threads = torch.get_num_threads()
    if config.num_threads:
        torch.set_num_threads(int(config.num_threads))
    try:
        with torch.random.fork_rng(devices=[]):  # dropout masks use the global RNG; leave it as found
            torch.manual_seed(config.seed)
            return _fit(train_demos, val_demos if has_val else None, config, progress, on_epoch, t_start)
    finally:
        torch.set_num_threads(old_threads)


def _fit(train_demos, val_demos, config: TrainConfig, progress: bool, on_epoch, t_start: float) -> FitResult:
    from tqdm.auto import tqdm

    kind = config.kind
    tr_idx = _subset_indices(len(train_demos.y), config.max_samples, config.seed, 1)
    ego_tr = np.asarray(train_demos.ego) if tr_idx is None else np.asarray(train_demos.ego)[tr_idx]
    norm = EgoNormaliser.fit(ego_tr)
    train = to_tensors(train_demos, norm, tr_idx)
    val = None
    if val_demos is not None:
        val = to_tensors(val_demos, norm, _subset_indices(len(val_demos.y), config.max_val_samples, config.seed, 2))
    if kind == "cil" and getattr(train_demos, "command", None) is None:
        raise ValueError("train: the cil kind needs a 'command' array")
    mcfg = _model_config(config, train)
    model = build_model(kind, mcfg, seed=config.seed)
    model.train()
    params = list(model.parameters())
    stacked = kind in ("ensemble", "dim")
    K = mcfg.ensemble_size if stacked else 1
    N = len(train)

    # Alg. 1 line 3: D_k ~boot D, one resample per member (single-model kinds, DIM
    # included: D itself). The unit is the episode: frames of one episode are nearly
    # copies of each other, so a frame bootstrap gives every member almost the same data.
    unit = None
    recipe = config.members_recipe if kind == "ensemble" else None
    if recipe == "full":  # deep ensembles: all of D for every member, its own order and init
        rows = torch.arange(N, dtype=torch.int64).unsqueeze(0).expand(K, N).contiguous()
    elif kind == "ensemble":
        unit = config.bootstrap
        if unit == "episode" and train.episode is None:
            warnings.warn("training data has no episode ids: bootstrapping frames", stacklevel=3)
            unit = "frame"
        if unit == "episode":
            rows = torch.from_numpy(bootstrap_episode_indices(train.episode.numpy(), K, config.seed))
        else:
            rows = torch.from_numpy(bootstrap_indices(N, K, config.seed))
    else:
        rows = torch.arange(N, dtype=torch.int64).unsqueeze(0)
    boot_info = {
        "seed": int(config.seed),
        "members_recipe": recipe,
        "bootstrap": recipe == "bootstrap",
        "unit": unit,
        "n": int(N),
        "sha256": [hashlib.sha256(r.numpy().tobytes()).hexdigest()[:16] for r in rows],
        "unique": [int(torch.unique(r).numel()) for r in rows],
    }
    gen = torch.Generator().manual_seed(int(config.seed) * 7919 + 17)
    # Decoupled decay (AdamW): weights the data never moves -- e.g. the elevation channel's,
    # all zeros on flat Town -- keep their random, member-specific values. Adam's L2 term
    # would be normalised to a full-size step and drive them to zero, blinding every member
    # to elevation (measured: the ensemble's u on Hills equalled Town's).
    opt = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    B = int(config.batch_size)
    cil_perturb = (config.cil_perturb, config.cil_perturb_lateral, config.cil_perturb_yaw) if kind == "cil" else None
    n_batches = math.ceil(N / B)

    def val_losses(tr_loss: list[float]) -> list[float]:
        return evaluate(kind, model, val, config.val_batch_size) if val is not None else tr_loss

    # epoch 0: the untrained model (reference for "training lowered the val loss")
    t0 = time.perf_counter()
    init_val = evaluate(kind, model, val if val is not None else train, config.val_batch_size)
    history: list[dict[str, Any]] = [
        {"epoch": 0, "loss": None, "val": float(np.mean(init_val)), "val_per_member": init_val, "seconds": 0.0, "val_seconds": round(time.perf_counter() - t0, 3)}
    ]
    best_val = [v if math.isfinite(v) else math.inf for v in init_val]
    best_epoch = [0] * K
    best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    stale = [0] * K
    stopped_epoch: list[int | None] = [None] * K  # the epoch each member ran out of patience
    stopped = "max_epochs"

    for epoch in range(1, config.epochs + 1):
        t0 = time.perf_counter()
        order = epoch_order(rows, gen)  # [K, N]
        loss_sum = torch.zeros(K, dtype=torch.float64)
        bar = tqdm(total=n_batches, desc=f"{kind} epoch {epoch}/{config.epochs}", unit="batch", disable=not progress, dynamic_ncols=True, leave=True)
        try:
            for bi, s in enumerate(range(0, N, B)):
                idx = order[:, s : s + B]
                losses = train_loss(kind, model, train, idx, config.plan_noise, gen, config.cil_speed_weight, cil_perturb)  # [K]
                opt.zero_grad(set_to_none=True)
                losses.sum().backward()  # members' losses are independent: one backward for all
                if config.grad_clip is not None:
                    clip_per_member(params, float(config.grad_clip), stacked)
                opt.step()
                loss_sum += losses.detach().double() * idx.shape[1]
                bar.update(1)
                if progress and (bi % 10 == 0 or bi == n_batches - 1):
                    bar.set_postfix(loss=f"{float(loss_sum.sum()) / (K * (s + idx.shape[1])):.3f}")
            tr_loss = [float(v) for v in loss_sum / N]
            t_train = time.perf_counter() - t0
            t1 = time.perf_counter()
            vl = val_losses(tr_loss)
            t_val = time.perf_counter() - t1
            improved = []
            for k in range(K):
                if stopped_epoch[k] is not None:
                    continue  # stopped: its best epoch is final, as in a run of its own
                if math.isfinite(vl[k]) and vl[k] < best_val[k] - config.min_delta:
                    best_val[k], best_epoch[k], stale[k] = vl[k], epoch, 0
                    improved.append(k)
                else:
                    stale[k] += 1
                    if config.patience and stale[k] >= config.patience:
                        stopped_epoch[k] = epoch
            if improved:
                sd = model.state_dict()
                for name, v in sd.items():
                    if stacked:
                        best_state[name][improved] = v.detach()[improved]
                    else:
                        best_state[name] = v.detach().clone()
            entry = {
                "epoch": epoch,
                "loss": float(np.mean(tr_loss)),
                "loss_per_member": tr_loss,
                "val": float(np.mean(vl)),
                "val_per_member": vl,
                "improved": improved,
                "stopped": [k for k in range(K) if stopped_epoch[k] == epoch],
                "seconds": round(t_train, 3),
                "val_seconds": round(t_val, 3),
            }
            history.append(entry)
            bar.set_postfix(loss=f"{entry['loss']:.3f}", val=f"{entry['val']:.3f}", best=f"{float(np.mean(best_val)):.3f}")
        finally:
            bar.close()
        if on_epoch is not None:
            on_epoch(entry)
        if not any(math.isfinite(v) for v in tr_loss):
            stopped = "diverged"
            warnings.warn(f"training diverged at epoch {epoch} (non-finite loss); keeping the best weights", stacklevel=3)
            break
        if config.patience and all(e is not None for e in stopped_epoch):
            stopped = "early"
            break

    model.load_state_dict(best_state)
    model.eval()
    epochs_run = len(history) - 1
    train_seconds = sum(h["seconds"] for h in history)
    summary = {
        "kind": kind,
        "members": K,
        "best_epoch": max(best_epoch) if K == 1 else int(round(float(np.median(best_epoch)))),
        "best_epoch_per_member": best_epoch,
        "stopped_epoch_per_member": stopped_epoch,
        "members_recipe": recipe,
        "best_val": float(np.mean(best_val)),
        "best_val_per_member": [float(v) for v in best_val],
        "initial_val": history[0]["val"],
        "val_metric": ("l1" if kind == "cil" else "nll") + ("" if val is not None else " (train: no val split)"),
        "epochs_run": epochs_run,
        "stopped": stopped,
        "seconds": round(time.perf_counter() - t_start, 3),
        "train_seconds": round(train_seconds, 3),
        "seconds_per_epoch": round(train_seconds / max(epochs_run, 1), 3),
        "seconds_per_epoch_per_10k": round(train_seconds / max(epochs_run, 1) * 1e4 / N, 3),
        "n_train": N,
        "n_val": len(val) if val is not None else 0,
        "num_threads": torch.get_num_threads(),
    }
    return FitResult(model=model, kind=kind, normaliser=norm, history=history, summary=summary, bootstrap=boot_info)


# ---------------------------------------------------------------------------------------
# 4. train(): data -> checkpoint + summary
# ---------------------------------------------------------------------------------------


def recipe_name(config: TrainConfig) -> str:
    """The training recipe in one line, as recorded in a checkpoint's ``recipe``:
    ``ensemble/full``, ``ensemble/bootstrap-episode``, ``dim``, ``dropout`` or ``cil``."""
    if config.kind != "ensemble":
        return config.kind
    if config.members_recipe == "full":
        return "ensemble/full"
    return f"ensemble/bootstrap-{config.bootstrap}"


def train(data, out_path, config: TrainConfig | None = None, progress: bool = True) -> dict[str, Any]:
    """Train on ``data`` (a demonstrations directory, or an in-memory ``(train, val)`` pair)
    and write the checkpoint to ``out_path`` (None: write nothing).

    Returns the summary: ``best_epoch`` (the median over members of each member's best
    epoch; ``best_epoch_per_member`` lists them), ``best_val`` (mean over members), ``initial_val``, ``epochs_run``,
    ``stopped`` ("early" | "max_epochs" | "diverged"), ``seconds``, ``seconds_per_epoch``,
    ``seconds_per_epoch_per_10k``, ``n_train``, ``n_val``, ``data_hash``, ``checkpoint``, ...
    """
    config = config or TrainConfig()
    train_d, val_d, data_hash, source = load_training_data(data)
    result = fit(train_d, val_d, config, progress=progress)
    summary = {**result.summary, "recipe": recipe_name(config), "data_hash": data_hash, "data": source, "checkpoint": None if out_path is None else str(out_path)}
    if out_path is not None:
        meta = {
            "recipe": recipe_name(config),
            "normalisation": result.normaliser.to_dict(),
            "train_config": config.to_dict(),
            "seed": int(config.seed),
            "data_hash": data_hash,
            "data": source,
            "history": result.history,
            "summary": summary,
            "bootstrap": result.bootstrap,
            "created_unix": round(time.time(), 3),
        }
        save_checkpoint(out_path, result.model, meta, kind=result.kind)
    return summary


# ---------------------------------------------------------------------------------------
# 5. Ensembles from single models, single models from ensembles
# ---------------------------------------------------------------------------------------


def join_members(paths: Sequence[Any], out_path) -> dict[str, Any]:
    """Stack the members of several imitative-model checkpoints (``dim`` or ``ensemble``,
    e.g. DIMs of several seeds) into one ensemble checkpoint, in the order given
    (``EnsembleImitativeModel.from_members``). They must share the model config, the ego
    normalisation (one normaliser serves the whole ensemble) and the data hash. Writes
    ``out_path``; returns its summary (``members``, ``best_val_per_member``, ``sources``)."""
    from .checkpoint import CheckpointError, LoadedModel
    from .models import EnsembleImitativeModel

    if len(paths) < 2:
        raise ValueError("joining needs at least two checkpoints")
    loaded = [LoadedModel.from_checkpoint(p) for p in paths]
    members, best, sources = [], [], []
    first = loaded[0]
    for p, m in zip(paths, loaded):
        if m.kind not in ("dim", "ensemble"):
            raise CheckpointError(f"{p}: a {m.kind} checkpoint; only dim and ensemble models have members to join")
        if m.normaliser.to_dict() != first.normaliser.to_dict():
            raise CheckpointError(f"{p}: its ego normalisation differs from {paths[0]}'s (trained on other data); cannot share one normaliser")
        if m.meta.get("data_hash") != first.meta.get("data_hash"):
            raise CheckpointError(f"{p}: trained on data {str(m.meta.get('data_hash'))[:12]}, {paths[0]} on {str(first.meta.get('data_hash'))[:12]}")
        per = (m.meta.get("summary") or {}).get("best_val_per_member") or [None] * m.num_members
        for k in range(m.num_members):
            members.append(m.model.member(k))
            best.append(per[k] if k < len(per) else None)
            sources.append({"checkpoint": str(p), "sha256": file_sha256(p), "member": k, "recipe": m.meta.get("recipe", m.kind)})
    try:
        ens = EnsembleImitativeModel.from_members(members)
    except ValueError as e:
        raise CheckpointError(f"cannot join {', '.join(map(str, paths))}: {e}") from None
    ens.eval()
    recipes = sorted({s["recipe"] for s in sources})
    finite = [b for b in best if b is not None]
    summary = {
        "kind": "ensemble",
        "members": len(members),
        "best_val": float(np.mean(finite)) if finite else None,
        "best_val_per_member": best,
        "val_metric": (first.meta.get("summary") or {}).get("val_metric", "nll"),
        "data_hash": first.meta.get("data_hash"),
        "checkpoint": str(out_path),
    }
    meta = {
        "recipe": "joined(" + ",".join(recipes) + ")",
        "normalisation": first.normaliser.to_dict(),
        "train_config": first.meta.get("train_config"),
        "data_hash": first.meta.get("data_hash"),
        "data": first.meta.get("data"),
        "summary": summary,
        "joined_from": sources,
        "created_unix": round(time.time(), 3),
    }
    save_checkpoint(out_path, ens, meta, kind="ensemble")
    return {**summary, "sources": sources}


def extract_member(path, k: int, out_path) -> dict[str, Any]:
    """Member ``k`` of an ensemble checkpoint as a ``dim`` checkpoint of its own (one model;
    the same weights, normalisation and data hash). Writes ``out_path``; returns its summary."""
    from .checkpoint import CheckpointError, LoadedModel
    from .models import EnsembleImitativeModel

    m = LoadedModel.from_checkpoint(path)
    if m.kind != "ensemble":
        raise CheckpointError(f"{path}: a {m.kind} checkpoint, not an ensemble")
    if not 0 <= int(k) < m.num_members:
        raise ValueError(f"member must be in 0..{m.num_members - 1}, got {k}")
    one = EnsembleImitativeModel.from_members([m.model.member(int(k))])
    one.eval()
    s = m.meta.get("summary") or {}
    per = s.get("best_val_per_member") or []
    epochs = s.get("best_epoch_per_member") or []
    summary = {
        "kind": "dim",
        "members": 1,
        "best_val": per[k] if k < len(per) else None,
        "best_val_per_member": [per[k]] if k < len(per) else [],
        "best_epoch": epochs[k] if k < len(epochs) else None,
        "val_metric": s.get("val_metric", "nll"),
        "data_hash": m.meta.get("data_hash"),
        "checkpoint": str(out_path),
    }
    meta = {
        "recipe": f"member {int(k)} of {m.meta.get('recipe', 'ensemble')}",
        "normalisation": m.normaliser.to_dict(),
        "train_config": m.meta.get("train_config"),
        "data_hash": m.meta.get("data_hash"),
        "data": m.meta.get("data"),
        "summary": summary,
        "member_of": {"checkpoint": str(path), "sha256": file_sha256(path), "member": int(k)},
        "created_unix": round(time.time(), 3),
    }
    save_checkpoint(out_path, one, meta, kind="dim")
    return summary


__all__ = [
    "MEMBERS_RECIPES",
    "recipe_name",
    "join_members",
    "extract_member",
    "TrainConfig",
    "TensorData",
    "FitResult",
    "load_training_data",
    "epoch_order",
    "evaluate",
    "fit",
    "train",
]
