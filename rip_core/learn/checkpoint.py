"""Checkpoints: the one place models are saved, loaded and found.

A ripdash checkpoint is a ``torch.save``'d plain dict (``torch.load(weights_only=True)``
reads it; nothing is unpickled). ``load_model(path)`` -> ``LoadedModel`` (the model with
its ego normalisation: what planners use); ``default_checkpoint(kind)`` finds the shipped
one in ``rip_core/assets``. Training (``rip_core.learn.train``) writes them; the agent
factory (``rip_core.agents``) and AdaRIP read them. Moved here from ``learn/train.py``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn

from .. import __version__
from ..errors import RipError
from .baselines import CILModel
from .models import DropoutImitativeModel, EnsembleImitativeModel, ModelConfig

Tensor = torch.Tensor

KINDS = ("ensemble", "dim", "dropout", "cil")
CHECKPOINT_FORMAT = "ripdash-checkpoint"
CHECKPOINT_FORMAT_VERSION = 1


def plain(x: Any) -> Any:
    """Plain, ``torch.load(weights_only=True)``-safe copy: dict/list/str/int/float/bool/None/Tensor."""
    if isinstance(x, dict):
        return {str(k): plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().clone()
    if isinstance(x, np.ndarray):
        return plain(x.tolist())
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, Path):
        return str(x)
    if x is None:
        return None
    for t in (bool, int, float, str):  # exact builtins (e.g. torch.__version__ is a str subclass)
        if isinstance(x, t):
            return t(x)
    return str(x)


def file_sha256(path: str | os.PathLike) -> str:
    """The sha256 of a file's bytes (hex): how a checkpoint or data file is named in a
    provenance record."""
    import hashlib

    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


@dataclass
class EgoNormaliser:
    """Ego state standardisation with training statistics: ``(ego - mean) / std``."""

    mean: Tensor  # [E]
    std: Tensor  # [E]

    @classmethod
    def fit(cls, ego: np.ndarray) -> "EgoNormaliser":
        """``ego [N, E]`` -> mean/std over N (std floored: a constant feature gets std 1)."""
        e = np.asarray(ego, dtype=np.float64)
        mean = e.mean(axis=0)
        std = e.std(axis=0)
        std = np.where(std > 1e-6, std, 1.0)
        return cls(torch.tensor(mean, dtype=torch.float32), torch.tensor(std, dtype=torch.float32))

    def __call__(self, ego):
        """``ego [..., E]`` (numpy or torch) -> standardised, same type (torch keeps grad)."""
        if isinstance(ego, torch.Tensor):
            m, s = self.mean.to(ego.device, ego.dtype), self.std.to(ego.device, ego.dtype)
            return (ego - m) / s
        e = np.asarray(ego, dtype=np.float32)
        return (e - self.mean.numpy()) / self.std.numpy()

    def to_dict(self) -> dict[str, Any]:
        return {"ego_mean": [float(v) for v in self.mean], "ego_std": [float(v) for v in self.std]}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "EgoNormaliser":
        return cls(torch.tensor(d["ego_mean"], dtype=torch.float32), torch.tensor(d["ego_std"], dtype=torch.float32))


def build_model(kind: str, model_config: ModelConfig, seed: int | None = None) -> nn.Module:
    """A fresh model of ``kind`` ("ensemble" | "dim" | "dropout" | "cil"). DIM is the
    ensemble code with K = 1 (the fused decoder), trained without a bootstrap."""
    if kind == "ensemble":
        return EnsembleImitativeModel(model_config, seed=seed)
    if kind == "dim":
        if model_config.ensemble_size != 1:
            raise ValueError(f"a dim model has one member, its config says ensemble_size {model_config.ensemble_size}")
        return EnsembleImitativeModel(model_config, seed=seed)
    if kind == "dropout":
        return DropoutImitativeModel(model_config, seed=seed)
    if kind == "cil":
        return CILModel(model_config, seed=seed)
    raise ValueError(f"kind must be one of {', '.join(KINDS)}; got {kind!r}")


def model_kind(model: nn.Module) -> str:
    """The kind of a model (an ``EnsembleImitativeModel`` reads as "ensemble"; pass the
    kind to ``save_checkpoint`` to store a K = 1 one as "dim")."""
    if isinstance(model, EnsembleImitativeModel):
        return "ensemble"
    if isinstance(model, DropoutImitativeModel):
        return "dropout"
    if isinstance(model, CILModel):
        return "cil"
    raise TypeError(f"not a ripdash model: {type(model).__name__}")


# ---------------------------------------------------------------------------------------
# files
# ---------------------------------------------------------------------------------------


class CheckpointError(RipError):
    """A checkpoint file is missing, unreadable, truncated, foreign or inconsistent (one line)."""


def _one_line(e: BaseException, limit: int = 200) -> str:
    return f"{type(e).__name__}: {e}".replace("\n", " ").replace("\r", " ")[:limit]


def save_checkpoint(path, model: nn.Module, meta: dict[str, Any], kind: str | None = None) -> Path:
    """Write ``model`` and ``meta`` to ``path`` (atomically: temp file + rename).

    The file is a ``torch.save``'d plain dict (``torch.load(weights_only=True)`` reads it):
    ``format``, ``format_version``, ``kind``, ``model_config``, ``state_dict``,
    ``package_version``, ``torch_version`` and every key of ``meta`` (expected:
    ``normalisation`` (``EgoNormaliser.to_dict()``), ``train_config``, ``data_hash``,
    ``history``, ``seed``, ...). ``kind`` overrides the kind read from the model's class
    ("dim" for a K = 1 ``EnsembleImitativeModel``). Returns the path.
    """
    path = Path(path)
    found = model_kind(model)
    if kind is None:
        kind = found
    elif kind != found and not (found == "ensemble" and kind == "dim"):
        raise ValueError(f"cannot store a {type(model).__name__} as kind {kind!r}")
    if kind == "dim" and model.config.ensemble_size != 1:
        raise ValueError("a dim checkpoint holds one model (ensemble_size 1)")
    if "normalisation" not in meta:
        raise ValueError("meta needs 'normalisation' (EgoNormaliser.to_dict())")
    reserved = {"format", "format_version", "kind", "model_config", "state_dict"}
    obj = {k: plain(v) for k, v in meta.items() if k not in reserved}
    obj.update(
        {
            "format": CHECKPOINT_FORMAT,
            "format_version": CHECKPOINT_FORMAT_VERSION,
            "kind": kind,
            "model_config": model.config.to_dict(),
            "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
            "package_version": str(__version__),
            "torch_version": str(torch.__version__),
        }
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


_REQUIRED_KEYS = ("kind", "model_config", "state_dict", "normalisation")


def verify_archive(p: Path) -> None:
    """Check every member's CRC-32 in a ``torch.save`` zip archive (torch's own reader does
    not): a flipped byte anywhere in the file raises ``CheckpointError`` naming it, where it
    would otherwise load weights silently wrong (u = NaN)."""
    import zipfile

    try:
        with zipfile.ZipFile(p) as z:
            bad = z.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError) as e:
        raise CheckpointError(f"{p}: corrupt checkpoint archive ({_one_line(e, 120)})") from None
    except Exception as e:  # zlib.error and friends from a damaged member
        raise CheckpointError(f"{p}: corrupt checkpoint archive ({_one_line(e, 120)})") from None
    if bad is not None:
        raise CheckpointError(f"{p}: corrupt checkpoint (CRC mismatch in {bad}); re-copy or retrain it")


def check_finite(p: Path, tensors: dict[str, Any]) -> None:
    """Every floating tensor of ``tensors`` (a state_dict, the normalisation) is finite:
    a NaN or inf weight (a diverged run, an altered file) would load and then plan NaN, so
    it is refused here, naming the first such tensor."""
    for name, t in tensors.items():
        if isinstance(t, torch.Tensor) and (t.is_floating_point() or t.is_complex()):
            bad = int((~torch.isfinite(t)).sum())
            if bad:
                raise CheckpointError(f"{p}: tensor {name!r} has {bad} non-finite value{'s' if bad > 1 else ''} (NaN/inf) of {t.numel()}; "
                                      "the model is unusable: retrain it or use another checkpoint")


def load_checkpoint(path) -> tuple[nn.Module, dict[str, Any]]:
    """Read a checkpoint -> ``(model in eval mode, meta)``; ``meta`` is the stored dict
    without ``state_dict``. Any problem raises ``CheckpointError`` (one line naming the file)."""
    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"{p}: no such checkpoint file")
    if p.is_dir():
        raise CheckpointError(f"{p}: is a directory, not a checkpoint file")
    try:
        with open(p, "rb") as f:
            head = f.read(4)
    except OSError as e:
        raise CheckpointError(f"{p}: unreadable ({_one_line(e)})") from None
    if not head:
        raise CheckpointError(f"{p}: empty file, not a checkpoint")
    if head == b"PK\x03\x04":
        verify_archive(p)
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises RuntimeError, UnpicklingError, EOFError, IndexError, ...
        if head != b"PK\x03\x04":  # torch.save writes a zip archive
            raise CheckpointError(f"{p}: not a torch checkpoint file (unrecognised contents)") from None
        if "weights only" in str(e).lower() or "weights_only" in str(e).lower():
            raise CheckpointError(f"{p}: a torch file holding arbitrary Python objects, not a ripdash checkpoint (refused to unpickle)") from None
        raise CheckpointError(f"{p}: truncated or corrupt torch file ({_one_line(e, 120)})") from None
    if not isinstance(obj, dict) or obj.get("format") != CHECKPOINT_FORMAT:
        what = f"a dict with keys {sorted(map(str, obj))[:6]}" if isinstance(obj, dict) else f"a {type(obj).__name__}"
        raise CheckpointError(f"{p}: not a ripdash checkpoint (a torch file holding {what}, no 'format': '{CHECKPOINT_FORMAT}')")
    version = obj.get("format_version")
    if not isinstance(version, int) or version > CHECKPOINT_FORMAT_VERSION or version < 1:
        raise CheckpointError(f"{p}: checkpoint format_version {version!r}; this ripdash {__version__} reads 1..{CHECKPOINT_FORMAT_VERSION}")
    missing = [k for k in _REQUIRED_KEYS if k not in obj]
    if missing:
        raise CheckpointError(f"{p}: incomplete ripdash checkpoint (missing {', '.join(missing)})")
    kind = obj["kind"]
    if kind not in KINDS:
        raise CheckpointError(f"{p}: unknown model kind {kind!r} (known: {', '.join(KINDS)})")
    try:
        mcfg = ModelConfig.from_dict(dict(obj["model_config"]))
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{p}: bad model_config ({_one_line(e)})") from None
    state_dict = obj["state_dict"]
    if isinstance(state_dict, dict):
        check_finite(p, state_dict)
    try:
        model = build_model(kind, mcfg)
        model.load_state_dict(state_dict, strict=True)
    except (RuntimeError, KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{p}: state_dict does not match its {kind} model_config ({_one_line(e)})") from None
    try:
        norm = EgoNormaliser.from_dict(obj["normalisation"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{p}: bad normalisation stats ({_one_line(e)})") from None
    check_finite(p, {"normalisation.ego_mean": norm.mean, "normalisation.ego_std": norm.std})
    model.eval()
    meta = {k: v for k, v in obj.items() if k != "state_dict"}
    return model, meta


def _tensor(x, dtype=torch.float32) -> Tensor:
    if isinstance(x, torch.Tensor):
        return x if x.dtype == dtype else x.to(dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype)


@dataclass
class LoadedModel:
    """A trained model bundled with its ego normalisation: what planners use.

    All methods take the RAW ego state (as in ``Observation.ego``) and standardise it.
    Inputs may be numpy or torch; ``loglik``/``sample``/``predict`` return numpy when
    their main input is numpy (no grad), torch otherwise (grad flows when an input
    requires it, e.g. gradient-based planning through ``log q_k(y|x)``).
    """

    model: nn.Module
    kind: str
    normaliser: EgoNormaliser
    meta: dict[str, Any] = field(default_factory=dict)
    path: str | None = None

    @classmethod
    def from_checkpoint(cls, path) -> "LoadedModel":
        model, meta = load_checkpoint(path)
        return cls(model, meta["kind"], EgoNormaliser.from_dict(meta["normalisation"]), meta, str(path))

    @classmethod
    def from_fit(cls, result: "Any") -> "LoadedModel":
        return cls(result.model, result.kind, result.normaliser, {"summary": result.summary})

    @property
    def config(self) -> ModelConfig:
        return self.model.config

    @property
    def num_members(self) -> int:
        """K (ensemble), M (MC-dropout passes) or 1 (CIL)."""
        return int(getattr(self.model, "num_members", 1))

    @property
    def horizon(self) -> int:
        return self.config.horizon

    def normalise_ego(self, ego):
        """Raw ``ego [..., E]`` -> standardised (same type)."""
        return self.normaliser(ego)

    def _need_density(self) -> None:
        if self.kind == "cil":
            raise TypeError("a CIL model has no likelihood; use predict(raster, ego, command)")

    def _batched(self, raster, ego) -> tuple[Tensor, Tensor, bool]:
        r, e = _tensor(raster), _tensor(ego)
        single = r.dim() == 3
        if single:
            r = r.unsqueeze(0)
        if e.dim() == 1:
            e = e.unsqueeze(0)
        c = self.config
        if r.dim() != 4 or tuple(r.shape[1:]) != (c.in_channels, c.raster_size, c.raster_size):
            raise ValueError(f"raster must be [C,H,W] or [B,C,H,W] with C,H,W = {c.in_channels},{c.raster_size},{c.raster_size}; got {tuple(r.shape)}")
        if e.shape != (r.shape[0], c.ego_dim):
            raise ValueError(f"ego must be [E] or [B,E] with E = {c.ego_dim} matching the rasters; got {tuple(e.shape)}")
        return r, self.normaliser(e), single

    def encode(self, raster, ego, generator: torch.Generator | None = None):
        """Encode context(s) once (ego raw): ``raster [B,C,H,W]``, ``ego [B,E]`` -> model context.
        For MC dropout the M dropout masks are drawn here (from ``generator``)."""
        self._need_density()
        r, e, _ = self._batched(raster, ego)
        if self.kind == "dropout":
            return self.model.encode(r, e, generator=generator)
        return self.model.encode(r, e)

    def log_prob_from_context(self, ctx, y: Tensor) -> Tensor:
        """``y [B, N, T, 2]`` metres -> ``[K, B, N]`` (torch; differentiable in y)."""
        return self.model.log_prob_from_context(ctx, y)

    def loglik_from_context(self, ctx, y: Tensor) -> Tensor:
        """One context: ``y [N, T, 2]`` -> ``[K, N]`` (torch)."""
        return self.model.loglik_from_context(ctx, y)

    def loglik(self, raster, ego, plans, generator: torch.Generator | None = None):
        """log q_k(y|x) of N plans in ONE context: ``raster [C,H,W]``, ``ego [3]`` (raw),
        ``plans [N, T, 2]`` metres -> ``[K, N]`` (numpy if ``plans`` is numpy)."""
        self._need_density()
        as_numpy = not isinstance(plans, torch.Tensor)
        y = _tensor(plans)
        grad = torch.is_grad_enabled() and any(isinstance(a, torch.Tensor) and a.requires_grad for a in (raster, ego, plans))
        with torch.set_grad_enabled(grad):
            r, e, _ = self._batched(raster, ego)
            if r.shape[0] != 1:
                raise ValueError("loglik scores plans in one context; use encode + log_prob_from_context for batches")
            ctx = self.model.encode(r, e, generator=generator) if self.kind == "dropout" else self.model.encode(r, e)
            out = self.model.loglik_from_context(ctx, y)
        return out.detach().numpy() if as_numpy else out

    def sample(self, raster, ego, n_per_member: int, generator: torch.Generator | None = None):
        """Each member samples ``n_per_member`` plans (ancestral sampling of Eq. r2p2):
        one context ``[C,H,W]`` -> ``[K, n, T, 2]``; a batch ``[B,C,H,W]`` -> ``[K, B, n, T, 2]``
        (metres; numpy if ``raster`` is numpy)."""
        self._need_density()
        as_numpy = not isinstance(raster, torch.Tensor)
        with torch.no_grad():
            r, e, single = self._batched(raster, ego)
            s = self.model.sample(r, e, n_per_member, generator=generator)
        s = s[:, 0] if single else s
        return s.numpy() if as_numpy else s

    def predict(self, raster, ego, command):
        """CIL: the plan for ``command`` -> ``[T, 2]`` (one context) or ``[B, T, 2]``."""
        if self.kind != "cil":
            raise TypeError(f"predict is for the cil kind; a {self.kind} model scores plans with loglik/sample")
        as_numpy = not isinstance(raster, torch.Tensor)
        with torch.no_grad():
            r, e, single = self._batched(raster, ego)
            cmd = torch.as_tensor(np.asarray(command), dtype=torch.int64).reshape(-1)
            out = self.model(r, e, cmd)
        out = out[0] if single else out
        return out.numpy() if as_numpy else out


def load_model(path=None) -> LoadedModel:
    """``LoadedModel.from_checkpoint(path)``; ``None`` loads the shipped default ensemble."""
    return LoadedModel.from_checkpoint(default_checkpoint() if path is None else path)


ASSETS = Path(__file__).resolve().parent.parent / "assets"


def default_checkpoint(kind: str = "ensemble") -> Path:
    """The shipped model of a kind (``rip_core/assets/<kind>.pt``); see assets/README.md
    for the command that reproduces it."""
    p = ASSETS / f"{kind}.pt"
    if not p.exists():
        raise CheckpointError(f"{p}: shipped {kind} model missing (reinstall ripdash, or rebuild it with the command in rip_core/assets/README.md)")
    return p
