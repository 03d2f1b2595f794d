"""Imitative models for Robust Imitative Planning (Filos et al., ICML 2020, Sec. 3.1).

Reads top to bottom:

1. ``ModelConfig``          one config for every model in this file.
2. ``ImitativeModel``       the autoregressive Gaussian imitation prior q(y|x; theta)
                            in the style of R2P2 / DIM (Eq. r2p2), trained by MLE (Eq. mle).
3. ``EnsembleImitativeModel``  K such models held as ONE module with parameters stacked
                            along a leading K axis; every forward is batched over K
                            (grouped convolutions + batched matmuls, no loop over members).
                            Its plan density runs as ONE fused decoder pass with a
                            hand-written backward (``rip_core.learn.gru_kernel``).
4. ``DropoutImitativeModel``   MC dropout (Gal & Ghahramani 2016): M stochastic passes
                            of one model, batched, seedable; looks like an ensemble of M.
5. ``bootstrap_indices``, ``bootstrap_episode_indices``, ``nll_loss``  training helpers.

The CIL baseline (``CILModel``, ``cil_loss``) lives in ``rip_core.learn.baselines``.

Units. Plans ``y  # [..., T, 2]`` are ego-frame positions in metres (x forward, y lateral).
Internally every model works on ``s = y / plan_scale`` (normalised units); reported
log-likelihoods are densities of ``y`` in METRES, i.e.
``log q(y|x) = log q_s(y / plan_scale | x) - T * pos_dim * log(plan_scale)``.
``min_scale`` is in normalised units (0.005 * 10 m = 0.05 m by default: a floor that keeps
the density finite, set well below the per-step spread of the data so that it does not
bind: a floor that binds holds every member's sigma at the same value along expert plans,
and the members could then disagree only through their means).

Planning interface shared by the three density models (a planner can duck-type them):

- ``num_members``                                   K (1 for a single model, M for MC dropout)
- ``encode(raster, ego) -> context``                 encode each context once
- ``log_prob_from_context(ctx, y) -> [K, B, N]``     (``[B, N]`` for a single model)
- ``loglik(raster, ego, y [N, T, 2]) -> [K, N]``     one context, N candidate plans
- ``loglik_from_context(ctx, y [N, T, 2]) -> [K, N]``
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from .gru_kernel import DENSITY_PARAMS, DecoderLayout, EnsembleLogProb, FusedDecoder, derive_layout, fused_forward, give_workspace, take_workspace

Tensor = torch.Tensor


_LOG_2PI = math.log(2.0 * math.pi)


# ---------------------------------------------------------------------------------------
# 1. Config
# ---------------------------------------------------------------------------------------


@dataclass
class ModelConfig:
    """Hyper-parameters of every model in this module (defaults work for 5x64x64 rasters, the world's).

    Attributes:
        in_channels: raster channels C.
        raster_size: raster side H = W (cells).
        ego_dim: ego state size E.
        horizon: plan length T (time steps).
        pos_dim: size of one plan point (2: x forward, y lateral).
        hidden: GRU hidden size H.
        feat: context feature size F.
        min_scale: lower bound on each per-step std, normalised units (sigma = softplus + min);
            0.005 = 0.05 m at the default plan_scale.
        dropout: dropout probability p (MC dropout at inference; ordinary dropout in training).
        plan_scale: metres per normalised plan unit (plans are divided by it internally).
        conv_channels / conv_kernels / conv_strides: the CNN over the raster, one entry per layer.
        ego_hidden: width of the ego-state MLP.
        ensemble_size: K, members of ``EnsembleImitativeModel``.
        mc_samples: M, default number of MC-dropout passes of ``DropoutImitativeModel``.
        cil_hidden: width of each CIL command branch (and of its speed branch).
        num_commands: number of CIL branches (4: follow, left, right, straight).
        cil_ego_inputs: indices of the ego state CIL reads (default (0,): speed only; no yaw
            rate, no acceleration; see ``rip_core.learn.baselines``).
        cil_raster_channels: indices of the raster channels CIL reads (None, the default:
            all ``in_channels``; ``(0, 1, 2, 3)``: not the motion channel).
    """

    in_channels: int = 5
    raster_size: int = 64
    ego_dim: int = 3
    horizon: int = 8
    pos_dim: int = 2
    hidden: int = 64
    feat: int = 64
    min_scale: float = 0.005
    dropout: float = 0.0
    plan_scale: float = 10.0
    conv_channels: tuple[int, ...] = (16, 32, 32)
    conv_kernels: tuple[int, ...] = (4, 3, 3)
    conv_strides: tuple[int, ...] = (4, 2, 2)
    ego_hidden: int = 32
    ensemble_size: int = 5
    mc_samples: int = 8
    cil_hidden: int = 64
    num_commands: int = 4
    cil_ego_inputs: tuple[int, ...] = (0,)
    cil_raster_channels: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        self.cil_ego_inputs = tuple(int(i) for i in self.cil_ego_inputs)
        if self.cil_raster_channels is not None:
            self.cil_raster_channels = tuple(int(i) for i in self.cil_raster_channels)
            ch = self.cil_raster_channels
            if not ch or any(not 0 <= i < self.in_channels for i in ch) or len(set(ch)) != len(ch):
                raise ValueError(f"cil_raster_channels must be distinct indices into the raster channels [0, {self.in_channels}), got {ch}")
        if any(not 0 <= i < self.ego_dim for i in self.cil_ego_inputs) or len(set(self.cil_ego_inputs)) != len(self.cil_ego_inputs):
            raise ValueError(f"cil_ego_inputs must be distinct indices into the ego state [0, {self.ego_dim}), got {self.cil_ego_inputs}")
        self.conv_channels = tuple(int(c) for c in self.conv_channels)
        self.conv_kernels = tuple(int(k) for k in self.conv_kernels)
        self.conv_strides = tuple(int(s) for s in self.conv_strides)
        if not (len(self.conv_channels) == len(self.conv_kernels) == len(self.conv_strides)):
            raise ValueError("conv_channels, conv_kernels and conv_strides need equal lengths")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.plan_scale <= 0 or self.min_scale <= 0:
            raise ValueError("plan_scale and min_scale must be positive")
        if self.conv_output_side() < 1:
            raise ValueError("raster_size too small for the conv stack")

    @property
    def conv_paddings(self) -> tuple[int, ...]:
        """Padding per conv layer so that a stride-s layer divides the side by s."""
        return tuple(max(0, (k - s + 1) // 2) for k, s in zip(self.conv_kernels, self.conv_strides))

    def conv_output_side(self) -> int:
        """Spatial side of the last conv feature map."""
        side = self.raster_size
        for k, s, p in zip(self.conv_kernels, self.conv_strides, self.conv_paddings):
            side = (side + 2 * p - k) // s + 1
        return side

    @property
    def flat_dim(self) -> int:
        """Size of the flattened last conv feature map."""
        last = self.conv_channels[-1] if self.conv_channels else self.in_channels
        return last * self.conv_output_side() ** 2

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples become lists)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelConfig":
        """Inverse of ``to_dict``; unknown keys raise ``TypeError``."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise TypeError(f"unknown ModelConfig keys: {sorted(unknown)}")
        return cls(**d)


# ---------------------------------------------------------------------------------------
# Small shared pieces
# ---------------------------------------------------------------------------------------


@dataclass
class ImitativeContext:
    """An encoded context x, reusable across many ``log_prob_from_context`` calls.

    Leading dims ``L`` are ``()`` for a single model and ``(K,)`` for a stacked ensemble.

    Attributes:
        feat: ``[*L, B, F]`` context vector.
        h0: ``[*L, B, H]`` initial GRU state.
        gi: ``[*L, B, 3H]`` context part of the GRU input projection incl. bias (ensemble only).
        head_mask: ``[*L, B, H]`` dropout mask on the GRU outputs, shared over plans and time
            steps (one theta-sample per context), or None when dropout is off.
        layout: ensemble only: the fused decoder's parameter layouts
            (``EnsembleImitativeModel.decoder_layout``), made on the context's first torch
            decode and re-made when the parameters are no longer the same tensors/versions.
    """

    feat: Tensor
    h0: Tensor
    gi: Tensor | None = None
    head_mask: Tensor | None = None
    layout: Any = dataclasses.field(default=None, repr=False, compare=False)

    @property
    def batch_size(self) -> int:
        return self.feat.shape[-2]


@dataclass
class MCContext:
    """Context of ``DropoutImitativeModel``: M passes folded into the batch (pass-major).

    Attributes:
        ctx: single-model context with batch ``M * B``; its dropout masks are fixed, so
            every ``log_prob_from_context`` call scores plans under the same M theta-samples.
        passes: M.
        batch: B.
    """

    ctx: ImitativeContext
    passes: int
    batch: int


def dropout_mask(shape: Sequence[int], p: float, like: Tensor, generator: torch.Generator | None) -> Tensor:
    """Inverted-dropout mask ``[*shape]`` with entries 0 or 1/(1-p), drawn from ``generator``."""
    keep = torch.rand(tuple(shape), generator=generator, device=like.device, dtype=like.dtype) >= p
    return keep.to(like.dtype) / (1.0 - p)


def _diag_gauss_logpdf(s: Tensor, mu: Tensor, sigma: Tensor) -> Tensor:
    """Sum over the last two dims (T, D) of log N(s; mu, diag sigma^2).  [..., T, D] -> [...]."""
    z = (s - mu) / sigma
    return (-0.5 * z * z - torch.log(sigma) - 0.5 * _LOG_2PI).sum(dim=(-2, -1))


def _shift_right(s: Tensor) -> Tensor:
    """Previous positions s_{t-1} with s_0 = 0 (the ego origin).  [..., T, D] -> [..., T, D]."""
    return torch.cat([torch.zeros_like(s[..., :1, :]), s[..., :-1, :]], dim=-2)


def _as_single_context(raster: Tensor, ego: Tensor) -> tuple[Tensor, Tensor]:
    """Accept ``[C, H, W]`` / ``[1, C, H, W]`` and ``[E]`` / ``[1, E]``; return batched B = 1."""
    if raster.dim() == 3:
        raster = raster.unsqueeze(0)
    if ego.dim() == 1:
        ego = ego.unsqueeze(0)
    if raster.shape[0] != 1 or ego.shape[0] != 1:
        raise ValueError("loglik expects one context: raster [C,H,W] or [1,C,H,W], ego [E] or [1,E]")
    return raster, ego


def seeded_init(seed: int | None):
    """Context manager: deterministic parameter init for ``seed`` without touching global RNG."""
    if seed is None:
        import contextlib

        return contextlib.nullcontext()

    class _Ctx:
        def __enter__(self):
            self._fork = torch.random.fork_rng(devices=[])
            self._fork.__enter__()
            torch.manual_seed(seed)

        def __exit__(self, *exc):
            return self._fork.__exit__(*exc)

    return _Ctx()


# ---------------------------------------------------------------------------------------
# 2. Single imitative model q(y|x; theta)  (Eq. r2p2)
# ---------------------------------------------------------------------------------------


class ContextEncoder(nn.Module):
    """Context x -> feature: strided CNN over the raster + MLP over the ego state.

    ``raster  # [B, C, H, W]``, ``ego  # [B, E]`` -> ``feat  # [B, F]``.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        c = config
        chans = (c.in_channels,) + c.conv_channels
        self.convs = nn.ModuleList(
            nn.Conv2d(chans[i], chans[i + 1], k, s, p)
            for i, (k, s, p) in enumerate(zip(c.conv_kernels, c.conv_strides, c.conv_paddings))
        )
        self.raster_fc = nn.Linear(c.flat_dim, c.feat)
        self.ego_fc = nn.Linear(c.ego_dim, c.ego_hidden)
        self.fuse = nn.Linear(c.feat + c.ego_hidden, c.feat)

    def trunk(self, raster: Tensor) -> Tensor:
        """Deterministic CNN part.  ``[B, C, H, W] -> [B, flat_dim]``."""
        x = raster
        for conv in self.convs:
            x = F.relu(conv(x))
        return x.flatten(1)

    def head(self, flat: Tensor, ego: Tensor, feat_mask: Tensor | None = None) -> Tensor:
        """``flat [B, flat_dim]``, ``ego [B, E]``, dropout ``feat_mask [B, F]`` -> ``[B, F]``."""
        x = F.relu(self.raster_fc(flat))
        if feat_mask is not None:
            x = x * feat_mask
        e = F.relu(self.ego_fc(ego))
        return F.relu(self.fuse(torch.cat([x, e], dim=-1)))

    def forward(self, raster: Tensor, ego: Tensor, feat_mask: Tensor | None = None) -> Tensor:
        return self.head(self.trunk(raster), ego, feat_mask)


class ImitativeModel(nn.Module):
    """Autoregressive Gaussian imitation prior q(y|x; theta) (R2P2 / DIM style).

    q(y|x) = prod_t N(s_t; mu_t, diag sigma_t^2)                       # Eq. r2p2
    with a GRU over t = 1..T whose input is (s_{t-1}, context), s_0 = 0, and two heads
    on the shared torso: mu_t = s_{t-1} + delta_t (velocity-style) and
    sigma_t = softplus(.) + min_scale. Both heads output ``pos_dim`` numbers per step
    (not T: the authors' code sized the head by T, a bug).

    Shapes: ``raster  # [B, C, H, W]``, ``ego  # [B, E]``, ``y  # [B, N, T, 2]`` (metres).
    """

    def __init__(self, config: ModelConfig | None = None, seed: int | None = None) -> None:
        super().__init__()
        self.config = c = config or ModelConfig()
        with seeded_init(seed):
            self.encoder = ContextEncoder(c)
            self.h0_fc = nn.Linear(c.feat, c.hidden)
            self.gru = nn.GRU(c.pos_dim + c.feat, c.hidden, batch_first=True)
            self.mu_head = nn.Linear(c.hidden, c.pos_dim)  # delta_t: size pos_dim, NOT T
            self.scale_head = nn.Linear(c.hidden, c.pos_dim)  # pre-softplus sigma_t

    @property
    def num_members(self) -> int:
        return 1

    # -- encoding ----------------------------------------------------------------------

    def _encode(
        self,
        raster: Tensor,
        ego: Tensor,
        passes: int = 1,
        generator: torch.Generator | None = None,
        mc: bool = False,
    ) -> ImitativeContext:
        """Encode ``B`` contexts, optionally repeated ``passes`` times (pass-major batch
        ``passes * B``) with independent dropout masks. Dropout is active when
        ``p > 0`` and (training or ``mc``)."""
        c = self.config
        flat = self.encoder.trunk(raster)  # [B, flat]; deterministic, computed once
        if passes > 1:
            flat = flat.unsqueeze(0).expand(passes, *flat.shape).reshape(-1, flat.shape[-1])
            ego = ego.unsqueeze(0).expand(passes, *ego.shape).reshape(-1, ego.shape[-1])
        bp = flat.shape[0]
        active = c.dropout > 0 and (self.training or mc)
        feat_mask = dropout_mask((bp, c.feat), c.dropout, flat, generator) if active else None
        head_mask = dropout_mask((bp, c.hidden), c.dropout, flat, generator) if active else None
        feat = self.encoder.head(flat, ego, feat_mask)
        h0 = torch.tanh(self.h0_fc(feat))
        return ImitativeContext(feat=feat, h0=h0, head_mask=head_mask)

    def encode(self, raster: Tensor, ego: Tensor) -> ImitativeContext:
        """Encode contexts once.  ``raster [B, C, H, W]``, ``ego [B, E]`` -> context (batch B)."""
        return self._encode(raster, ego)

    # -- density -----------------------------------------------------------------------

    def _decode(self, ctx: ImitativeContext, s: Tensor) -> tuple[Tensor, Tensor]:
        """Teacher-forced per-step Gaussians, normalised units.

        ``s [B, N, T, D]`` -> ``mu, sigma [B, N, T, D]`` of p(s_t | s_<t, x).
        """
        c = self.config
        B, N, T, D = s.shape
        s_prev = _shift_right(s)
        feat = ctx.feat[:, None, None, :].expand(B, N, T, c.feat)
        x = torch.cat([s_prev, feat], dim=-1).reshape(B * N, T, D + c.feat)  # fold N into batch
        h0 = ctx.h0[:, None, :].expand(B, N, c.hidden).reshape(1, B * N, c.hidden).contiguous()
        out, _ = self.gru(x, h0)
        out = out.reshape(B, N, T, c.hidden)
        if ctx.head_mask is not None:
            out = out * ctx.head_mask[:, None, None, :]
        mu = s_prev + self.mu_head(out)  # mu_t = s_{t-1} + delta_t
        sigma = F.softplus(self.scale_head(out)) + c.min_scale
        return mu, sigma

    def log_prob_from_context(self, ctx: ImitativeContext, y: Tensor) -> Tensor:
        """log q(y|x) in metres.  ``y [B, N, T, D]`` -> ``[B, N]``; differentiable in y."""
        c = self.config
        s = y / c.plan_scale
        mu, sigma = self._decode(ctx, s)
        # Eq. r2p2: sum_t log N(s_t; mu_t, Sigma_t), then change of units s -> y (metres)
        return _diag_gauss_logpdf(s, mu, sigma) - c.horizon * c.pos_dim * math.log(c.plan_scale)

    def log_prob(self, raster: Tensor, ego: Tensor, y: Tensor) -> Tensor:
        """``raster [B, C, H, W]``, ``ego [B, E]``, ``y [B, N, T, D]`` -> log q(y|x) ``[B, N]``."""
        return self.log_prob_from_context(self.encode(raster, ego), y)

    def loglik_from_context(self, ctx: ImitativeContext, y: Tensor) -> Tensor:
        """One context (B = 1): ``y [N, T, D]`` -> ``[1, N]`` (K = 1 planning interface)."""
        return self.log_prob_from_context(ctx, y.unsqueeze(0))

    def loglik(self, raster: Tensor, ego: Tensor, y: Tensor) -> Tensor:
        """One context: ``raster [C,H,W] | [1,C,H,W]``, ``ego [E] | [1,E]``, ``y [N, T, D]`` -> ``[1, N]``."""
        raster, ego = _as_single_context(raster, ego)
        return self.loglik_from_context(self.encode(raster, ego), y)

    def gaussian_params_from_context(self, ctx: ImitativeContext, y: Tensor) -> tuple[Tensor, Tensor]:
        """Teacher-forced per-step mean and std IN METRES: ``y [B, N, T, D]`` ->
        ``mu, sigma [B, N, T, D]`` of p(y_t | y_<t, x)."""
        ps = self.config.plan_scale
        mu, sigma = self._decode(ctx, y / ps)
        return mu * ps, sigma * ps

    # -- sampling ----------------------------------------------------------------------

    def sample_from_context(self, ctx: ImitativeContext, n: int, generator: torch.Generator | None = None) -> Tensor:
        """Ancestral sampling of Eq. r2p2: ``n`` plans per context -> ``[B, n, T, D]`` metres."""
        c = self.config
        B = ctx.batch_size
        feat = ctx.feat[:, None, :].expand(B, n, c.feat).reshape(B * n, c.feat)
        h = ctx.h0[:, None, :].expand(B, n, c.hidden).reshape(1, B * n, c.hidden).contiguous()
        mask = None
        if ctx.head_mask is not None:
            mask = ctx.head_mask[:, None, :].expand(B, n, c.hidden).reshape(B * n, c.hidden)
        s_prev = feat.new_zeros(B * n, c.pos_dim)
        out_steps = []
        for _ in range(c.horizon):
            o, h = self.gru(torch.cat([s_prev, feat], dim=-1).unsqueeze(1), h)
            o = o[:, 0]
            if mask is not None:
                o = o * mask
            mu = s_prev + self.mu_head(o)
            sigma = F.softplus(self.scale_head(o)) + c.min_scale
            eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
            s_prev = mu + sigma * eps
            out_steps.append(s_prev)
        s = torch.stack(out_steps, dim=1)  # [B*n, T, D]
        return s.reshape(B, n, c.horizon, c.pos_dim) * c.plan_scale

    def sample(self, raster: Tensor, ego: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
        """``raster [B, C, H, W]``, ``ego [B, E]`` -> ``n`` sampled plans ``[B, n, T, D]`` (metres)."""
        return self.sample_from_context(self.encode(raster, ego), n, generator)


# ---------------------------------------------------------------------------------------
# 3. Ensemble of K imitative models, stacked along a leading K axis
# ---------------------------------------------------------------------------------------


def _register_nested(root: nn.Module, dotted: str, param: nn.Parameter) -> None:
    """Register ``param`` under ``root`` at the dotted path ``a.b.c`` (creating containers)."""
    *path, leaf = dotted.split(".")
    mod = root
    for part in path:
        child = mod._modules.get(part)
        if child is None:
            child = nn.Module()
            mod.add_module(part, child)
        mod = child
    mod.register_parameter(leaf, param)


def _blinear(x: Tensor, w: Tensor, b: Tensor) -> Tensor:
    """Batched linear per member: ``x [K, ..., in]``, ``w [K, out, in]``, ``b [K, out]`` -> ``[K, ..., out]``."""
    K = w.shape[0]
    lead = x.shape[1:-1]
    y = torch.baddbmm(b.unsqueeze(1), x.reshape(K, -1, x.shape[-1]), w.transpose(1, 2))
    return y.reshape(K, *lead, w.shape[1])


class EnsembleImitativeModel(nn.Module):
    """K imitative models q_k(y|x) = q(y|x; theta_k) in ONE module (approximate posterior
    p(theta|D) by a deep ensemble, Sec. 3.1).

    Parameters carry the names of ``ImitativeModel``'s parameters with a leading K axis
    (``state_dict()[name][k]`` is member k's tensor). Every forward is batched over K:
    convolutions as grouped convolutions (groups = K) on channel-stacked inputs, linear
    layers and the GRU as batched matmuls. The plan density (``log_prob_from_context``,
    ``loglik_from_context``, ``nll_loss``) is the fused teacher-forced decoder
    ``gru_kernel.fused_forward`` with the hand-written backward of ``EnsembleLogProb`` (gradient-
    based planning differentiates it w.r.t. the plans ~12 times per decision);
    ``sample_from_context`` without autograd is ``_sample_fast``.

    Inputs may be shared by all members (``raster [B, C, H, W]``, ``ego [B, E]``,
    ``y [B, N, T, D]``) or per member (``[K, B, ...]``, e.g. bootstrap batches).
    """

    def __init__(self, config: ModelConfig | None = None, seed: int | None = None) -> None:
        super().__init__()
        self.config = config or ModelConfig()
        K = self.config.ensemble_size
        # independent initialisation per member: member k draws its weights from its own
        # seed (member_seed(seed, k)), as K separately seeded models would, so member k's
        # start does not depend on K or on the other members
        if seed is None:
            members = [ImitativeModel(self.config) for _ in range(K)]
        else:
            members = [ImitativeModel(self.config, seed=member_seed(seed, k)) for k in range(K)]
        self._names: list[str] = [n for n, _ in members[0].named_parameters()]
        for name in self._names:
            stacked = torch.stack([dict(m.named_parameters())[name].detach() for m in members])
            _register_nested(self, name, nn.Parameter(stacked.clone()))

    @property
    def num_members(self) -> int:
        return self.config.ensemble_size

    # -- members <-> stack -------------------------------------------------------------

    def params(self, member_idx: Sequence[int] | Tensor | None = None) -> dict[str, Tensor]:
        """Stacked parameters by ``ImitativeModel`` name, each ``[K, ...]`` (or ``[K', ...]``
        for the members in ``member_idx``; indexing keeps gradients)."""
        P = dict(self.named_parameters())
        if member_idx is None:
            return P
        idx = torch.as_tensor(member_idx, dtype=torch.long, device=next(iter(P.values())).device)
        return {k: v.index_select(0, idx) for k, v in P.items()}

    def member(self, k: int) -> ImitativeModel:
        """Member k as a standalone ``ImitativeModel`` (a copy) with identical outputs."""
        ref = next(self.parameters())
        m = ImitativeModel(self.config).to(device=ref.device, dtype=ref.dtype)
        m.load_state_dict({n: p[k].detach().clone() for n, p in self.params().items()})
        m.train(self.training)
        return m

    @classmethod
    def from_members(cls, members: Sequence[ImitativeModel]) -> "EnsembleImitativeModel":
        """Stack single models (same config up to ``ensemble_size``) into one ensemble."""
        if not members:
            raise ValueError("from_members needs at least one model")
        base = dataclasses.replace(members[0].config, ensemble_size=len(members))
        for m in members[1:]:
            if dataclasses.replace(m.config, ensemble_size=len(members)) != base:
                raise ValueError("members have different configs")
        ens = cls(base)
        ref = next(members[0].parameters())
        ens.to(device=ref.device, dtype=ref.dtype)
        with torch.no_grad():
            P = ens.params()
            for name in ens._names:
                P[name].copy_(torch.stack([dict(m.named_parameters())[name] for m in members]))
        ens.train(members[0].training)
        return ens

    # -- batched encoder ---------------------------------------------------------------

    def _encode(
        self,
        raster: Tensor,
        ego: Tensor,
        P: dict[str, Tensor],
        generator: torch.Generator | None = None,
    ) -> ImitativeContext:
        """``raster [B,C,H,W] | [K,B,C,H,W]``, ``ego [B,E] | [K,B,E]`` -> context ``[K, B, ...]``."""
        c = self.config
        K = P["h0_fc.weight"].shape[0]
        shared = raster.dim() == 4
        B = raster.shape[0] if shared else raster.shape[1]
        if shared:
            x = raster  # [B, C, H, W]: first conv maps it straight to K*C1 channels (groups=1)
        else:
            x = raster.transpose(0, 1).reshape(B, K * c.in_channels, *raster.shape[-2:])
        for i, (s, p) in enumerate(zip(c.conv_strides, c.conv_paddings)):
            w = P[f"encoder.convs.{i}.weight"]  # [K, out, in, kh, kw]
            b = P[f"encoder.convs.{i}.bias"]  # [K, out]
            groups = 1 if (shared and i == 0) else K
            x = F.relu(F.conv2d(x, w.reshape(-1, *w.shape[2:]), b.reshape(-1), s, p, groups=groups))
        flat = x.reshape(B, K, -1).transpose(0, 1)  # [K, B, flat], member-major channel blocks
        if ego.dim() == 2:
            ego = ego.unsqueeze(0).expand(K, *ego.shape)
        active = c.dropout > 0 and self.training
        xr = F.relu(_blinear(flat, P["encoder.raster_fc.weight"], P["encoder.raster_fc.bias"]))
        feat_mask = head_mask = None
        if active:
            feat_mask = dropout_mask((K, B, c.feat), c.dropout, xr, generator)
            head_mask = dropout_mask((K, B, c.hidden), c.dropout, xr, generator)
            xr = xr * feat_mask
        e = F.relu(_blinear(ego, P["encoder.ego_fc.weight"], P["encoder.ego_fc.bias"]))
        feat = F.relu(_blinear(torch.cat([xr, e], -1), P["encoder.fuse.weight"], P["encoder.fuse.bias"]))
        h0 = torch.tanh(_blinear(feat, P["h0_fc.weight"], P["h0_fc.bias"]))
        w_ctx = P["gru.weight_ih_l0"][:, :, c.pos_dim :]  # [K, 3H, F]: context columns of W_ih
        gi = _blinear(feat, w_ctx, P["gru.bias_ih_l0"])  # [K, B, 3H], computed once per context
        # the decoder's layouts (``layout``) are made on first use by the torch decoder and
        # kept on the context: the compiled planner (plan/fast_numba.py) never needs them
        return ImitativeContext(feat=feat, h0=h0, gi=gi, head_mask=head_mask)

    def encode(self, raster: Tensor, ego: Tensor) -> ImitativeContext:
        """Encode each context once for all K members -> context with leading ``[K, B]``."""
        return self._encode(raster, ego, self.params())

    # -- batched density ---------------------------------------------------------------

    def _heads(self, out: Tensor, s_prev: Tensor, P: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Both heads in one batched matmul. ``out [K, ..., H]``, ``s_prev [K, ..., D]``."""
        c = self.config
        w = torch.cat([P["mu_head.weight"], P["scale_head.weight"]], dim=1)  # [K, 2D, H]
        b = torch.cat([P["mu_head.bias"], P["scale_head.bias"]], dim=1)  # [K, 2D]
        delta, raw = _blinear(out, w, b).split(c.pos_dim, dim=-1)
        return s_prev + delta, F.softplus(raw) + c.min_scale  # mu_t = s_{t-1} + delta_t

    def _gru_step(self, gi_t: Tensor, h: Tensor, w_hh_t: Tensor, b_hh: Tensor) -> Tensor:
        """One GRU step for all members (torch.nn.GRU gate order r, z, n).
        ``gi_t, [K, M, 3H]``, ``h [K, M, H]`` -> ``[K, M, H]``."""
        H = h.shape[-1]
        gh = torch.baddbmm(b_hh, h, w_hh_t)
        r, z = torch.sigmoid(gi_t[..., : 2 * H] + gh[..., : 2 * H]).chunk(2, dim=-1)
        n = torch.tanh(torch.addcmul(gi_t[..., 2 * H :], r, gh[..., 2 * H :]))
        return torch.lerp(n, h, z)  # (1 - z) * n + z * h

    def _decode(self, ctx: ImitativeContext, s: Tensor, P: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Teacher forcing, all members at once. ``s [K, B, N, T, D]`` -> ``mu, sigma`` same shape."""
        c = self.config
        K, B, N, T, D = s.shape
        H = c.hidden
        s_prev = _shift_right(s)
        w_pos = P["gru.weight_ih_l0"][:, :, :D]  # [K, 3H, D]: position columns of W_ih
        gi = torch.bmm(s_prev.reshape(K, -1, D), w_pos.transpose(1, 2)).reshape(K, B, N, T, 3 * H)
        gi = (gi + ctx.gi[:, :, None, None, :]).reshape(K, B * N, T, 3 * H).permute(2, 0, 1, 3)  # [T, K, BN, 3H]
        h = ctx.h0[:, :, None, :].expand(K, B, N, H).reshape(K, B * N, H)
        w_hh_t = P["gru.weight_hh_l0"].transpose(1, 2)
        b_hh = P["gru.bias_hh_l0"].unsqueeze(1)
        outs = []
        for t in range(T):  # recurrence over time (members and candidates batched)
            h = self._gru_step(gi[t], h, w_hh_t, b_hh)
            outs.append(h)
        out = torch.stack(outs, dim=2).reshape(K, B, N, T, H)
        if ctx.head_mask is not None:
            out = out * ctx.head_mask[:, :, None, None, :]
        return self._heads(out, s_prev, P)

    def _log_prob(self, ctx: ImitativeContext, y: Tensor, P: dict[str, Tensor] | None = None) -> Tensor:
        """log q_k(y|x) in metres, ``y [B, N, T, D] | [K, B, N, T, D]`` -> ``[K, B, N]``: all
        members in one fused pass (``gru_kernel.fused_forward``), differentiable in y, the context
        and the parameters ``P`` (default: this module's)."""
        params = self.density_params() if P is None else tuple(P[n] for n in DENSITY_PARAMS)
        gi = ctx.gi
        d = self._layout(ctx, params)
        args = (y, gi, ctx.h0) + params
        if torch.is_grad_enabled() and any(a.requires_grad for a in args):
            # leaves get an alias with a grad_fn: backward asks the engine which grads are used
            # (y's own leaf is left alone: its gradient is what a caller wants)
            args = args[:1] + tuple(a.view_as(a) if a.requires_grad and a.grad_fn is None else a for a in args[1:])
            return EnsembleLogProb.apply(*args, ctx.head_mask, d)
        K, B = gi.shape[:2]
        with torch.no_grad():  # nothing requires grad (the workspace's views are no-grad views)
            ws = take_workspace(y, K, B, params[1].shape[-1], ctx.head_mask is not None)
            ll = fused_forward(y, gi, ctx.h0, ctx.head_mask, d, ws)[0]
        give_workspace(ws)
        return ll

    def density_params(self) -> tuple[Tensor, ...]:
        """The ``gru_kernel.DENSITY_PARAMS`` tensors ``[K, ...]`` (this module's own, in
        that order): what a plan's density depends on, given the context."""
        mods = self._modules  # direct: this runs on every decode, named_parameters() is slow
        gru, mu_head, scale_head = mods["gru"]._parameters, mods["mu_head"]._parameters, mods["scale_head"]._parameters
        return (
            gru["weight_ih_l0"], gru["weight_hh_l0"], gru["bias_hh_l0"],
            mu_head["weight"], mu_head["bias"], scale_head["weight"], scale_head["bias"],
        )  # fmt: skip

    def _layout(self, ctx: ImitativeContext, params: tuple[Tensor, ...]) -> DecoderLayout:
        d = ctx.layout
        if d is None or not d.valid_for(params + (ctx.gi,)):
            c = self.config
            d = ctx.layout = derive_layout(params, ctx.gi, c.pos_dim, c.plan_scale, c.min_scale)
        return d

    def decoder_layout(self, ctx: ImitativeContext) -> DecoderLayout:
        """The fused decoder's layouts of this model's parameters for context ``ctx`` (kept
        on the context; re-made when a parameter changed since)."""
        return self._layout(ctx, self.density_params())

    def fused_decoder(self, ctx: ImitativeContext, like: Tensor) -> FusedDecoder:
        """log q_k(y|x) of context ``ctx`` (ONE observation) and its gradient in the plans,
        for plans shaped like ``like [N, T, 2]``, on one workspace (``FusedDecoder``; call
        its ``close()``)."""
        return FusedDecoder(self.decoder_layout(ctx), ctx.gi, ctx.h0, ctx.head_mask, like)

    def log_prob_from_context(self, ctx: ImitativeContext, y: Tensor) -> Tensor:
        """log q_k(y|x) for all k.  ``y [B, N, T, D] | [K, B, N, T, D]`` -> ``[K, B, N]``."""
        return self._log_prob(ctx, y)

    def log_prob(self, raster: Tensor, ego: Tensor, y: Tensor) -> Tensor:
        """``raster [B,C,H,W] | [K,B,C,H,W]``, ``ego [B,E] | [K,B,E]``, ``y [B,N,T,D] | [K,B,N,T,D]``
        -> log-likelihoods ``[K, B, N]`` in one batched pass."""
        P = self.params()
        return self._log_prob(self._encode(raster, ego, P), y, P)

    def loglik_from_context(self, ctx: ImitativeContext, y: Tensor) -> Tensor:
        """One context (B = 1): ``y [N, T, D]`` -> ``[K, N]``."""
        if ctx.gi is not None and ctx.gi.shape[1] == 1 and y.dim() == 3:
            return self._log_prob(ctx, y)  # [N, T, D] is read as B = 1 directly
        return self._log_prob(ctx, y.unsqueeze(0))[:, 0]

    def loglik(self, raster: Tensor, ego: Tensor, y: Tensor) -> Tensor:
        """One context: ``raster [C,H,W] | [1,C,H,W]``, ``ego [E] | [1,E]``, ``y [N, T, D]`` -> ``[K, N]``."""
        raster, ego = _as_single_context(raster, ego)
        return self.loglik_from_context(self.encode(raster, ego), y)

    def gaussian_params_from_context(self, ctx: ImitativeContext, y: Tensor) -> tuple[Tensor, Tensor]:
        """Teacher-forced per-step mean and std in metres: ``y [B,N,T,D] | [K,B,N,T,D]`` ->
        ``mu, sigma [K, B, N, T, D]``."""
        c = self.config
        K = ctx.feat.shape[0]
        if y.dim() == 4:
            y = y.unsqueeze(0).expand(K, *y.shape)
        mu, sigma = self._decode(ctx, y / c.plan_scale, self.params())
        return mu * c.plan_scale, sigma * c.plan_scale

    # -- batched sampling --------------------------------------------------------------

    def sample_from_context(
        self, ctx: ImitativeContext, n_per_member: int, generator: torch.Generator | None = None
    ) -> Tensor:
        """Each member samples its own plans (ancestral sampling of Eq. r2p2) ->
        ``[K, B, n, T, D]`` metres."""
        if not torch.is_grad_enabled() or not (
            any(p.requires_grad for p in self.parameters()) or ctx.gi.requires_grad or ctx.h0.requires_grad
        ):
            return self._sample_fast(ctx, n_per_member, generator)  # nothing to differentiate
        c = self.config
        P = self.params()
        K, B = ctx.feat.shape[:2]
        n, H, D = n_per_member, c.hidden, c.pos_dim
        gi_ctx = ctx.gi[:, :, None, :].expand(K, B, n, 3 * H).reshape(K, B * n, 3 * H)
        h = ctx.h0[:, :, None, :].expand(K, B, n, H).reshape(K, B * n, H)
        mask = None
        if ctx.head_mask is not None:
            mask = ctx.head_mask[:, :, None, :].expand(K, B, n, H).reshape(K, B * n, H)
        w_pos_t = P["gru.weight_ih_l0"][:, :, :D].transpose(1, 2)  # [K, D, 3H]
        w_hh_t = P["gru.weight_hh_l0"].transpose(1, 2)
        b_hh = P["gru.bias_hh_l0"].unsqueeze(1)
        s_prev = ctx.feat.new_zeros(K, B * n, D)
        steps = []
        for _ in range(c.horizon):
            h = self._gru_step(torch.baddbmm(gi_ctx, s_prev, w_pos_t), h, w_hh_t, b_hh)
            o = h if mask is None else h * mask
            mu, sigma = self._heads(o, s_prev, P)
            eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
            s_prev = mu + sigma * eps
            steps.append(s_prev)
        s = torch.stack(steps, dim=2)  # [K, B*n, T, D]
        return s.reshape(K, B, n, c.horizon, D) * c.plan_scale

    @torch.no_grad()
    def _sample_fast(self, ctx: ImitativeContext, n: int, generator: torch.Generator | None) -> Tensor:
        """``sample_from_context`` without autograd: one matmul a step gives the GRU's r, z
        pre-activations, ``W_hn h + b_hn`` and the n input projection at once, from the
        state and the previous sample side by side (``[h, s_{t-1}]``); same random stream."""
        c = self.config
        K, B = ctx.gi.shape[:2]
        H, D, T = c.hidden, c.pos_dim, c.horizon
        H2, H3 = 2 * H, 3 * H
        M = B * n
        params = self.density_params()
        d = self._layout(ctx, params)
        if d.sampling is None:
            w_ih, w_hh, b_hh = params[:3]
            w_pos = w_ih[:, :, :D]
            w_aug = w_ih.new_zeros(K, H + D, 4 * H)  # [h, s] -> [r, z pre-act., W_hn h + b_hn, gi_n]
            w_aug[:, :H, :H3] = w_hh.transpose(1, 2)
            w_aug[:, H:, :H2] = w_pos[:, :H2].transpose(1, 2)
            w_aug[:, H:, H3:] = w_pos[:, H2:].transpose(1, 2)
            bias = torch.cat([d.bias3[0, :, :, 0, :], ctx.gi[..., H2:]], dim=-1)  # [K, B, 4H]
            d.sampling = (w_aug, bias, d.w_head.transpose(1, 2).contiguous(), d.b_head.transpose(1, 2))
        w_aug, bias, w_head_t, b_head = d.sampling
        bias = bias[:, :, None, :].expand(K, B, n, 4 * H).reshape(K, M, 4 * H) if B > 1 else bias
        hs = ctx.feat.new_empty(K, M, H + D)  # [h_{t-1}, s_{t-1}]
        hs.view(K, B, n, H + D)[..., :H] = ctx.h0[:, :, None, :]
        hs[..., H:].zero_()  # s_0 = 0 (the ego origin)
        h, s_prev = hs[..., :H], hs[..., H:]
        mask = None if ctx.head_mask is None else ctx.head_mask[:, :, None, :].expand(K, B, n, H).reshape(K, M, H)
        out = ctx.feat.new_empty(K, M, T, D)
        for t in range(T):
            x = torch.baddbmm(bias, hs, w_aug)  # [K, M, 4H]
            x[..., :H2].sigmoid_()
            nt = x[..., H3:].addcmul_(x[..., :H], x[..., H2:H3]).tanh_()
            torch.lerp(nt, h, x[..., H:H2], out=h)  # h_t
            hd = torch.baddbmm(b_head, h if mask is None else h * mask, w_head_t)  # [K, M, 2D]
            sigma = F.softplus(hd[..., D:]).add_(c.min_scale)
            eps = torch.randn((K, M, D), generator=generator, device=h.device, dtype=h.dtype)
            st = torch.addcmul(s_prev + hd[..., :D], sigma, eps, out=out[:, :, t])  # mu + sigma eps
            s_prev.copy_(st)
        return out.view(K, B, n, T, D) * c.plan_scale

    def sample(
        self, raster: Tensor, ego: Tensor, n_per_member: int, generator: torch.Generator | None = None
    ) -> Tensor:
        """``raster [B,C,H,W]``, ``ego [B,E]`` -> ``[K, B, n, T, D]`` plans (metres)."""
        return self.sample_from_context(self.encode(raster, ego), n_per_member, generator)

    # -- reference path (tests / benchmarks only) -------------------------------------

    def log_prob_reference(self, raster: Tensor, ego: Tensor, y: Tensor) -> Tensor:
        """REFERENCE ONLY (loops over members): shared inputs -> ``[K, B, N]``."""
        return torch.stack([self.member(k).log_prob(raster, ego, y) for k in range(self.num_members)])


# ---------------------------------------------------------------------------------------
# 4. MC dropout: M stochastic passes of one model, batched
# ---------------------------------------------------------------------------------------


class DropoutImitativeModel(nn.Module):
    """MC-dropout approximation of p(theta|D) (Sec. 3.1, "we also try Monte Carlo dropout").

    Wraps one ``ImitativeModel`` (``self.model``, dropout ``config.dropout``) and keeps
    dropout ON at inference: M passes are run as one batch of ``M * B`` contexts with
    independent masks (masks are shared over the N plans and T steps of a pass, so each
    pass is one theta-sample). Presents the ensemble planning interface with K = M.
    Train it like a single model: ``nll_loss(model, ...)`` in ``train()`` mode.
    """

    def __init__(self, config: ModelConfig | None = None, seed: int | None = None) -> None:
        super().__init__()
        self.config = config or ModelConfig(dropout=0.1)
        self.model = ImitativeModel(self.config, seed=seed)

    @property
    def num_members(self) -> int:
        return self.config.mc_samples

    def encode(
        self, raster: Tensor, ego: Tensor, m: int | None = None, generator: torch.Generator | None = None
    ) -> MCContext:
        """``raster [B,C,H,W]``, ``ego [B,E]`` -> M-pass context with fixed dropout masks."""
        m = m or self.config.mc_samples
        ctx = self.model._encode(raster, ego, passes=m, generator=generator, mc=True)
        return MCContext(ctx=ctx, passes=m, batch=raster.shape[0])

    def log_prob_from_context(self, ctx: MCContext, y: Tensor) -> Tensor:
        """``y [B, N, T, D]`` -> ``[M, B, N]`` (same M theta-samples on every call)."""
        M, B = ctx.passes, ctx.batch
        yy = y.unsqueeze(0).expand(M, *y.shape).reshape(M * B, *y.shape[1:])
        return self.model.log_prob_from_context(ctx.ctx, yy).reshape(M, B, -1)

    def log_prob_mc(
        self,
        raster: Tensor,
        ego: Tensor,
        y: Tensor,
        m: int | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """M stochastic passes in one batch: ``y [B, N, T, D]`` -> ``[M, B, N]``."""
        return self.log_prob_from_context(self.encode(raster, ego, m, generator), y)

    def log_prob(self, raster: Tensor, ego: Tensor, y: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Ensemble-like alias of ``log_prob_mc`` with M = ``config.mc_samples`` -> ``[M, B, N]``."""
        return self.log_prob_mc(raster, ego, y, None, generator)

    def loglik_from_context(self, ctx: MCContext, y: Tensor) -> Tensor:
        """One context: ``y [N, T, D]`` -> ``[M, N]``."""
        return self.log_prob_from_context(ctx, y.unsqueeze(0))[:, 0]

    def loglik(
        self,
        raster: Tensor,
        ego: Tensor,
        y: Tensor,
        m: int | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """One context: ``raster [C,H,W] | [1,C,H,W]``, ``ego [E] | [1,E]``, ``y [N,T,D]`` -> ``[M, N]``."""
        raster, ego = _as_single_context(raster, ego)
        return self.loglik_from_context(self.encode(raster, ego, m, generator), y)

    def sample_from_context(
        self, ctx: MCContext, n_per_member: int, generator: torch.Generator | None = None
    ) -> Tensor:
        """Each pass samples its own plans -> ``[M, B, n, T, D]`` metres."""
        s = self.model.sample_from_context(ctx.ctx, n_per_member, generator)
        return s.reshape(ctx.passes, ctx.batch, *s.shape[1:])

    def sample(
        self,
        raster: Tensor,
        ego: Tensor,
        n_per_member: int,
        m: int | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """``raster [B,C,H,W]``, ``ego [B,E]`` -> ``[M, B, n, T, D]`` plans (metres)."""
        return self.sample_from_context(self.encode(raster, ego, m, generator), n_per_member, generator)


# ---------------------------------------------------------------------------------------
# 5. Training helpers
# ---------------------------------------------------------------------------------------


def member_seed(seed: int, k: int) -> int:
    """Initialisation seed of ensemble member ``k`` of a run seeded ``seed`` (distinct per
    (seed, k) pair; member 0 of seed s is NOT the single model of seed s)."""
    return int(np.random.SeedSequence([int(seed), 1 + int(k)]).generate_state(1)[0])


def bootstrap_episode_indices(episode: np.ndarray, k: int, seed: int) -> np.ndarray:
    """Bootstrap over EPISODES for K members -> ``[K, N]`` int64 frame indices.

    Frames of one episode are strongly correlated, so resampling frames gives members
    nearly the same data. Here each member draws whole episodes with replacement (from
    its own stream of ``np.random.default_rng(seed)``) until it holds at least N frames;
    the last episode drawn gives only the frames still needed (a seeded random subset),
    so every member's resample has exactly N frames like a frame bootstrap.
    ``episode [N]`` holds each frame's episode id (any hashable ints)."""
    episode = np.asarray(episode)
    n = int(episode.shape[0])
    if n == 0:
        raise ValueError("bootstrap_episode_indices: no frames")
    _, inv = np.unique(episode, return_inverse=True)
    order = np.argsort(inv, kind="stable")
    counts = np.bincount(inv)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    groups = [order[a : a + c] for a, c in zip(starts, counts)]
    rng = np.random.default_rng(seed)
    out = np.empty((int(k), n), dtype=np.int64)
    for m in range(int(k)):
        parts, total = [], 0
        while total < n:
            g = groups[int(rng.integers(len(groups)))]
            parts.append(g)
            total += len(g)
        if total > n:
            last = parts[-1]
            need = n - (total - len(last))
            parts[-1] = last[np.sort(rng.choice(len(last), size=need, replace=False))]
        out[m] = np.concatenate(parts)
    return out


def bootstrap_indices(n_samples: int, k: int, seed: int) -> np.ndarray:
    """Bootstrap resamples for K ensemble members: ``[K, n_samples]`` int64 indices into the
    dataset, each row drawn with replacement from its own stream of ``np.random.default_rng(seed)``."""
    rng = np.random.default_rng(seed)
    return rng.integers(0, n_samples, size=(k, n_samples), dtype=np.int64)


def nll_loss(
    model: ImitativeModel | EnsembleImitativeModel | DropoutImitativeModel,
    raster: Tensor,
    ego: Tensor,
    y_true: Tensor,
    member_idx: Sequence[int] | Tensor | None = None,
) -> Tensor:
    """Mean negative log-likelihood of expert plans (Eq. mle), in metres.

    - ``ImitativeModel`` / ``DropoutImitativeModel``: ``raster [B,C,H,W]``, ``ego [B,E]``,
      ``y_true [B,T,D]`` -> scalar. (Dropout applies when the model is in ``train()``.)
    - ``EnsembleImitativeModel``: per-member batches ``raster [K,B,C,H,W]``, ``ego [K,B,E]``,
      ``y_true [K,B,T,D]`` (or shared ``[B, ...]`` batches) -> ``[K]`` mean NLL per member,
      all members in one batched pass; sum it for the optimiser. With ``member_idx``
      (K' indices) only those members are evaluated and the leading dim is K'.
    """
    if isinstance(model, DropoutImitativeModel):
        model = model.model
    if isinstance(model, EnsembleImitativeModel):
        P = model.params(member_idx)
        ctx = model._encode(raster, ego, P)
        return -model._log_prob(ctx, y_true.unsqueeze(-3), P)[..., 0].mean(dim=1)
    if member_idx is not None:
        raise ValueError("member_idx only applies to EnsembleImitativeModel")
    return -model.log_prob(raster, ego, y_true.unsqueeze(1)).mean()


__all__ = [
    "ModelConfig",
    "ImitativeContext",
    "MCContext",
    "ContextEncoder",
    "ImitativeModel",
    "EnsembleImitativeModel",
    "DropoutImitativeModel",
    "member_seed",
    "bootstrap_indices",
    "dropout_mask",
    "seeded_init",
    "bootstrap_episode_indices",
    "nll_loss",
]
