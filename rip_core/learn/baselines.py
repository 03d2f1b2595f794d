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

Everything else is CIL as in Codevilla et al. (2018): a shared encoder over the raster
and the (selected) ego state, one MLP branch per high-level command (``COMMANDS``),
deterministic regression of the whole plan ``[T, 2]`` (metres, ego frame). No likelihood.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..names import COMMANDS
from .models import ContextEncoder, ModelConfig, _dropout_mask, _seeded_init

Tensor = torch.Tensor

__all__ = ["COMMANDS", "CILModel", "cil_loss"]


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
        enc_cfg = dataclasses.replace(c, ego_dim=len(c.cil_ego_inputs), cil_ego_inputs=tuple(range(len(c.cil_ego_inputs))))
        out = c.horizon * c.pos_dim  # a whole plan per branch
        with _seeded_init(seed):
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

    def forward_with_speed(self, raster: Tensor, ego: Tensor, command: Tensor) -> tuple[Tensor, Tensor]:
        """-> ``(plan [B, T, D] metres, predicted standardised speed [B])``."""
        c = self.config
        enc = self.encoder
        mask = None
        if self.training and c.dropout > 0:
            mask = _dropout_mask((raster.shape[0], c.feat), c.dropout, raster, None)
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
