"""Baselines that are not imitative densities: conditional imitation learning (CIL).

``CILModel`` follows Codevilla et al. (ICCV 2019, "Exploring the limitations of behavior
cloning for autonomous driving", CILRS) in the two ways that matter for closed loop:

- **Ego inputs.** It reads only the ego speed (``ModelConfig.cil_ego_inputs``, default
  ``(0,)``), not the yaw rate and not the longitudinal acceleration. Our first CIL read all
  three and failed every Town episode within seconds: once it drifted, its own yaw rate
  told it to keep turning the same way (a copycat of its own motion, the causal confusion
  that CILRS discusses), and the plan ran off the lane.
- **Speed-prediction branch.** A head on the raster features alone (before the ego state
  is fused in) predicts the ego speed, trained with a small weight next to the plan loss.
  It makes the perception features carry what the scene says about speed (a leader, a
  junction), so the plan does not lean on the speed input alone (the inertia problem).

- **Recovery augmentation** (``perturb_batch``; not in Codevilla et al., whose data
  already holds the recoveries of noise injection; here from Bansal et al. 2018,
  ChauffeurNet). The DART perturbations of our collection are too few for a regressor
  that sees only the raster: the CIL trained without this kept driving straight along its
  own heading (2 s ahead it stayed 1.3 m off the lane for a 1.5 m offset, and an 8-degree
  heading error grew to 1.8 m in 4 s), so it drifted off the road in seconds. Training
  shifts and turns a share of the samples' ego pose (the raster resampled as the observer
  would see it from there) and bends their plan back onto the expert's path within a
  speed-dependent distance.

Everything else is CIL as in Codevilla et al. (2018): a shared encoder over the raster
and the (selected) ego state, one MLP branch per high-level command (``COMMANDS``),
deterministic regression of the whole plan ``[T, 2]`` (metres, ego frame). No likelihood.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..names import COMMANDS
from .models import ContextEncoder, ModelConfig, dropout_mask, seeded_init

Tensor = torch.Tensor

__all__ = ["COMMANDS", "CILModel", "cil_loss", "perturb_raster", "recovery_plan", "perturb_batch"]


class CILModel(nn.Module):
    """Conditional imitation learning with a speed branch (CILRS-style, see module doc).

    ``forward(raster [B,C,H,W], ego [B,E], command [B] long) -> plan [B, T, D]`` (metres);
    ``ego`` is the full (standardised) ego state, of which only ``config.cil_ego_inputs``
    are read. ``forward_with_speed`` also returns the predicted (standardised) speed ``[B]``.
    The branch for each sample is gathered, so only it gets gradients.
    """

    def __init__(self, config: ModelConfig | None = None, seed: int | None = None) -> None:
        super().__init__()
        self.config = c = config or ModelConfig()
        chans = c.cil_raster_channels
        enc_cfg = dataclasses.replace(
            c,
            ego_dim=len(c.cil_ego_inputs),
            cil_ego_inputs=tuple(range(len(c.cil_ego_inputs))),
            in_channels=len(chans) if chans is not None else c.in_channels,
            cil_raster_channels=None,
        )
        out = c.horizon * c.pos_dim  # a whole plan per branch
        with seeded_init(seed), warnings.catch_warnings():
            # no ego input (cil_ego_inputs=()): the ego layer has zero inputs, and torch
            # warns that initialising its empty weight is a no-op (it is: its output is the bias)
            warnings.filterwarnings("ignore", message="Initializing zero-element tensors is a no-op")
            self.encoder = ContextEncoder(enc_cfg)
            l1 = [nn.Linear(c.feat, c.cil_hidden) for _ in range(c.num_commands)]
            l2 = [nn.Linear(c.cil_hidden, out) for _ in range(c.num_commands)]
            self.speed_fc1 = nn.Linear(c.feat, c.cil_hidden)
            self.speed_fc2 = nn.Linear(c.cil_hidden, 1)
        self.branch_w1 = nn.Parameter(torch.stack([l.weight.detach() for l in l1]))  # [4, h, F]
        self.branch_b1 = nn.Parameter(torch.stack([l.bias.detach() for l in l1]))  # [4, h]
        self.branch_w2 = nn.Parameter(torch.stack([l.weight.detach() for l in l2]))  # [4, T*D, h]
        self.branch_b2 = nn.Parameter(torch.stack([l.bias.detach() for l in l2]))  # [4, T*D]
        self.register_buffer("ego_index", torch.tensor(c.cil_ego_inputs, dtype=torch.long), persistent=False)
        self.register_buffer("raster_index", torch.tensor(chans if chans is not None else (), dtype=torch.long), persistent=False)

    def forward_with_speed(self, raster: Tensor, ego: Tensor, command: Tensor) -> tuple[Tensor, Tensor]:
        """-> ``(plan [B, T, D] metres, predicted standardised speed [B])``."""
        c = self.config
        enc = self.encoder
        mask = None
        if self.training and c.dropout > 0:
            mask = dropout_mask((raster.shape[0], c.feat), c.dropout, raster, None)
        if c.cil_raster_channels is not None:
            raster = raster.index_select(1, self.raster_index)
        xr = F.relu(enc.raster_fc(enc.trunk(raster)))  # [B, F]: what the raster says
        speed = self.speed_fc2(F.relu(self.speed_fc1(xr))).squeeze(-1)  # from the scene alone
        if mask is not None:
            xr = xr * mask
        e = F.relu(enc.ego_fc(ego.index_select(-1, self.ego_index)))
        f = F.relu(enc.fuse(torch.cat([xr, e], dim=-1)))  # [B, F]
        cmd = command.long()
        h = F.relu(torch.bmm(self.branch_w1[cmd], f.unsqueeze(-1)).squeeze(-1) + self.branch_b1[cmd])
        o = torch.bmm(self.branch_w2[cmd], h.unsqueeze(-1)).squeeze(-1) + self.branch_b2[cmd]
        return o.reshape(-1, c.horizon, c.pos_dim) * c.plan_scale, speed

    def forward(self, raster: Tensor, ego: Tensor, command: Tensor) -> Tensor:
        return self.forward_with_speed(raster, ego, command)[0]


def cil_loss(
    model: CILModel,
    raster: Tensor,
    ego: Tensor,
    command: Tensor,
    y_true: Tensor,
    kind: str = "l1",
    speed_weight: float = 0.0,
) -> Tensor:
    """CIL regression loss in normalised units (metres / plan_scale): ``y_true [B, T, D]`` ->
    scalar; plus ``speed_weight`` x the L1 error of the speed branch against the
    (standardised) ego speed ``ego[:, 0]`` (Codevilla et al. 2019)."""
    if kind not in ("l1", "mse"):
        raise ValueError(f"unknown loss kind {kind!r} (use 'l1' or 'mse')")
    plan, speed = model.forward_with_speed(raster, ego, command)
    diff = (plan - y_true) / model.config.plan_scale
    loss = diff.abs().mean() if kind == "l1" else (diff * diff).mean()
    if speed_weight:
        loss = loss + float(speed_weight) * (speed - ego[:, 0]).abs().mean()
    return loss


# ----------------------------------------------------------------------------- recovery augmentation


def perturb_raster(raster: Tensor, lateral: Tensor, yaw: Tensor, back: int = 16, res: float = 1.0) -> Tensor:
    """The raster ``[B, C, H, W]`` as seen from an ego moved ``lateral [B]`` metres to its
    left and turned ``yaw [B]`` radians (left positive), both in the original ego frame.

    Nearest-cell resampling (the observer samples its layers by nearest cell too), zeros
    outside the original view. Cell (i, j) has its centre at ego-frame
    ``x = (H - back - i - 0.5) res``, ``y = (W/2 - j - 0.5) res`` (``ObsConfig.cell_centres``).
    """
    B, C, H, W = raster.shape
    dt = raster.dtype
    i = torch.arange(H, dtype=dt)
    j = torch.arange(W, dtype=dt)
    x = ((H - back - i - 0.5) * res)[:, None].expand(H, W)  # new-frame cell centres
    y = ((W / 2 - j - 0.5) * res)[None, :].expand(H, W)
    c, s = torch.cos(yaw).to(dt)[:, None, None], torch.sin(yaw).to(dt)[:, None, None]
    xo = c * x - s * y  # [B, H, W]: the same points in the original frame
    yo = s * x + c * y + lateral.to(dt)[:, None, None]
    gx = -yo / (W / 2 * res)  # grid_sample, align_corners=False: -1/+1 are the outer cell edges
    gy = 2.0 * (H - back - xo / res) / H - 1.0
    grid = torch.stack([gx, gy], dim=-1)
    return F.grid_sample(raster, grid, mode="nearest", padding_mode="zeros", align_corners=False)


def recovery_plan(y: Tensor, lateral: Tensor, yaw: Tensor, recover_s: float = 2.5, min_len: float = 12.0, max_len: float = 30.0, dt: float = 0.5) -> Tensor:
    """The expert's plan ``y [B, T, 2]`` (original ego frame) bent so that it starts from a
    pose ``lateral [B]`` m to the left, turned ``yaw [B]`` rad (left positive), and rejoins
    the expert's path: the lateral error e(sigma) along the path's left normal is a cubic
    Hermite in the arc length sigma with e(0) = lateral, e'(0) = tan(yaw) (the car first
    keeps its heading) and e = e' = 0 from L = clip(recover_s x v0, min_len, max_len)
    metres on (v0: the plan's first-step speed). -> ``[B, T, 2]`` in the new ego frame."""
    B, T, _ = y.shape
    dt_ = y.dtype
    pts = torch.cat([torch.zeros(B, 1, 2, dtype=dt_), y], dim=1)  # [B, T+1, 2] with the ego
    seg = pts[:, 1:] - pts[:, :-1]  # [B, T, 2]
    seg_len = seg.norm(dim=-1)  # [B, T]
    sigma = seg_len.cumsum(dim=1)  # arc length at each plan point
    # the path's direction at each point: the chord through its neighbours (the ego's x axis at the start)
    nxt = torch.cat([pts[:, 2:], pts[:, -1:] + seg[:, -1:]], dim=1)  # [B, T, 2]
    tang = nxt - pts[:, :-1]
    tang = torch.where(tang.norm(dim=-1, keepdim=True) > 1e-3, tang, torch.tensor([1.0, 0.0], dtype=dt_))
    tang = tang / tang.norm(dim=-1, keepdim=True)
    normal = torch.stack([-tang[..., 1], tang[..., 0]], dim=-1)  # left normal
    v0 = seg_len[:, 0] / dt
    L = (recover_s * v0).clamp(min_len, max_len)[:, None]  # [B, 1]
    u = (sigma / L).clamp(max=1.0)
    h00 = 2 * u**3 - 3 * u**2 + 1
    h10 = u**3 - 2 * u**2 + u
    e = h00 * lateral[:, None] + h10 * L * torch.tan(yaw)[:, None]  # [B, T]
    q = y + normal * e[..., None]  # original frame
    c, s = torch.cos(yaw)[:, None], torch.sin(yaw)[:, None]
    dx, dy = q[..., 0], q[..., 1] - lateral[:, None]
    return torch.stack([c * dx + s * dy, -s * dx + c * dy], dim=-1)  # into the new frame


def perturb_batch(
    raster: Tensor,
    y: Tensor,
    generator: torch.Generator | None,
    share: float = 0.5,
    max_lateral: float = 2.5,
    max_yaw_deg: float = 15.0,
    min_plan_m: float = 4.0,
    back: int = 16,
    res: float = 1.0,
) -> tuple[Tensor, Tensor]:
    """Recovery augmentation of a CIL batch: a ``share`` of the samples (those whose plan
    moves at least ``min_plan_m`` metres: a stopped car cannot recover sideways) get a pose
    offset uniform in +-``max_lateral`` m and +-``max_yaw_deg`` degrees; their raster is
    resampled from there (``perturb_raster``) and their plan bent back onto the expert's
    path (``recovery_plan``). -> ``(raster, y)``, fresh draws from ``generator``."""
    B = raster.shape[0]
    if share <= 0 or B == 0:
        return raster, y
    pick = (torch.rand(B, generator=generator) < share) & ((y[:, -1] - 0).norm(dim=-1) >= min_plan_m)
    lat = (torch.rand(B, generator=generator) * 2 - 1) * max_lateral * pick
    yaw = (torch.rand(B, generator=generator) * 2 - 1) * math.radians(max_yaw_deg) * pick
    if not bool(pick.any()):
        return raster, y
    idx = pick.nonzero().squeeze(1)
    r2, y2 = raster.clone(), y.clone()
    r2[idx] = perturb_raster(raster[idx], lat[idx], yaw[idx], back=back, res=res)
    y2[idx] = recovery_plan(y[idx], lat[idx].to(y.dtype), yaw[idx].to(y.dtype))
    return r2, y2
