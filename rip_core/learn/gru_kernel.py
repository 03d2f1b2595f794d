"""The fused ensemble GRU decoder: log q_k(y|x) of N plans under K members in one pass,
with a hand-written backward. ``EnsembleImitativeModel`` (``rip_core.learn.models``)
builds on it; this module knows tensors only, not the model.

Its public face:

- ``DENSITY_PARAMS``: the parameters a plan's density depends on, given the context;
- ``derive_layout(params, gi, ...) -> DecoderLayout``: those parameters (and the
  context's input projection) in the layouts the loops want, made once per context;
- ``Workspace``, ``take_workspace`` / ``give_workspace``: the scratch buffers of one
  problem shape, from a small pool;
- ``fused_forward`` / ``fused_backward``: log q_k(y|x) and its gradients on a workspace;
- ``EnsembleLogProb``: the two as a torch autograd function (3 ops per step backward
  instead of ~20 through the per-step graph);
- ``FusedDecoder``: one context's forward and its gradient in the plans alone, on one
  workspace kept for a whole decision (the gradient planner's fast path,
  ``rip_core.plan.fast``).

Same numbers as the reference ``ImitativeModel`` loop (tests/test_models.py checks both
values and gradients). The two time loops run 5 ops a step forward and 3 backward on
per-step views made once per workspace (``_forward_loop``, ``_backward_loop``); they stay
plain Python (benchmarks/README.md, planner section, has what compiling them gave).
Workspaces made under ``torch.inference_mode`` are pooled apart from the others, and
inference tensors (no version counter) are accepted, so the scoring-only planners and
the fast path run in inference mode.

Private torch API: ``_engine_will_execute`` is the ONE place this package uses it
(``torch._C._will_engine_execute_node``, to skip weight gradients that the running
backward pass will not use, e.g. in gradient-based planning). If a torch release
drops or changes it, the helper answers "needed" and the kernel computes every
gradient: slower, never wrong.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

__all__ = [
    "DENSITY_PARAMS", "DecoderLayout", "derive_layout", "Workspace", "take_workspace", "give_workspace",
    "fused_forward", "fused_backward", "EnsembleLogProb", "FusedDecoder",
]  # fmt: skip

Tensor = torch.Tensor
_LOG_2PI = math.log(2.0 * math.pi)


def _engine_will_execute(fn) -> bool:
    """Whether the running backward pass will execute autograd node ``fn`` (private
    torch API, isolated here); True when that cannot be told."""
    try:
        return bool(torch._C._will_engine_execute_node(fn))
    except Exception:  # a leaf under autograd.grad, or the private API changed
        return True


#: ``ImitativeModel`` parameters that the density of a plan depends on, given the context
#: (``EnsembleImitativeModel.density_params()`` gives them stacked over K, in this order).
DENSITY_PARAMS = (
    "gru.weight_ih_l0",
    "gru.weight_hh_l0",
    "gru.bias_hh_l0",
    "mu_head.weight",
    "mu_head.bias",
    "scale_head.weight",
    "scale_head.bias",
)


class DecoderLayout:
    """Constant layouts of the ensemble decoder's parameters (and of the context's input
    projection), made once per context: the matmul operands in the order the fused
    decoder wants them, with the density's units (``plan_scale`` [m], ``min_scale``,
    ``pos_dim``). ``params`` are the ``DENSITY_PARAMS`` tensors it was made from.
    Valid while ``key`` holds the same tensors at the same versions."""

    __slots__ = (
        "key", "versions", "params", "plan_scale", "min_scale", "pos_dim",
        "w3", "w_n", "w_hh_t", "w_head", "w_head_bwd", "b_head", "bias3", "w4_t", "sampling",
    )  # fmt: skip

    def valid_for(self, key: tuple) -> bool:
        return (
            len(key) == len(self.key)
            and all(a is b for a, b in zip(key, self.key))
            and all(_version(a) == v for a, v in zip(key, self.versions))
        )


def _version(t: Tensor) -> int:
    """``t._version``; -1 for an inference tensor (made under ``torch.inference_mode``),
    which has no version counter (and cannot be changed in place outside that mode)."""
    return -1 if t.is_inference() else t._version


def derive_layout(params: tuple, gi: Tensor, pos_dim: int, plan_scale: float, min_scale: float) -> DecoderLayout:
    """``params`` = the ``DENSITY_PARAMS`` tensors ``[K, ...]``, ``gi [K, B, 3H]`` (the
    context part of the GRU input projection) -> ``DecoderLayout``."""
    w_ih, w_hh, b_hh, mu_w, mu_b, sc_w, sc_b = params
    K, H3 = w_ih.shape[:2]
    H, D = H3 // 3, pos_dim
    d = DecoderLayout()
    d.key = tuple(params) + (gi,)
    d.versions = tuple(_version(t) for t in d.key)
    d.params = tuple(params)
    d.plan_scale, d.min_scale, d.pos_dim = float(plan_scale), float(min_scale), int(pos_dim)
    with torch.no_grad():
        w_pos = w_ih[:, :, :D]  # [K, 3H, D]: position columns of W_ih
        # per position coordinate d, broadcastable over [T, K, B, N, .]: the W_ih columns for
        # X = [r, z | W_hn h + b_hn] (that block gets none) and for the n input projection
        w3 = torch.cat([w_pos[:, : 2 * H], w_pos.new_zeros(K, H, D)], 1)  # [K, 3H, D]
        d.w3 = [w3[:, :, i].reshape(1, K, 1, 1, H3).contiguous() for i in range(D)]
        d.w_n = [w_pos[:, 2 * H :, i].reshape(1, K, 1, 1, H).contiguous() for i in range(D)]
        d.w_hh_t = w_hh.transpose(1, 2).contiguous()  # [K, H, 3H]
        d.w_head = torch.cat([mu_w, sc_w], dim=1)  # [K, 2D, H], both heads
        d.w_head_bwd = torch.cat([mu_w, -sc_w], dim=1)  # backward carries -d ll / d raw
        d.b_head = torch.cat([mu_b, sc_b], dim=1).unsqueeze(2)  # [K, 2D, 1]
        bias3 = torch.cat([gi[..., : 2 * H] + b_hh[:, None, : 2 * H], b_hh[:, None, 2 * H :].expand(-1, gi.shape[1], -1)], -1)
        d.bias3 = bias3[None, :, :, None, :]  # [1, K, B, 1, 3H]: [gi_rz + b_hz, b_hn]
        # position weights for d (X_t; n input) in backward: the W_hn h block has none
        d.w4_t = torch.cat([w_pos[:, : 2 * H], w_pos.new_zeros(K, H, D), w_pos[:, 2 * H :]], 1).transpose(1, 2).contiguous()
    d.sampling = None
    return d


class Workspace:
    """Scratch buffers of the fused decoder for one problem shape, with the per-step views
    the time loops use (made once, not on every call). ``take_workspace`` hands one out
    for a forward; ``give_workspace`` puts it back after its backward (or at once when no
    backward can follow). ``key`` is its shape's key in the pool."""

    def __init__(self, like: Tensor, K: int, B: int, N: int, T: int, D: int, H: int, shared: bool, masked: bool) -> None:
        BN, H2, H3 = B * N, 2 * H, 3 * H
        self.key: tuple = ()
        new = like.new_empty
        self.X = X = new(T, K, BN, H3)  # [r, z | n] pre-activations, then [r, z, W_hn h + b_hn]
        self.GIN = G = new(T, K, BN, H)  # n input projection, then the candidate states n_t
        self.Hs = Hs = new(K, T + 1, BN, H)  # h_0 .. h_T, member-major (the heads' layout)
        self.h0_5 = Hs[:, 0].view(K, B, N, H)
        self.out = Hs[:, 1:].reshape(K, T * BN, H)
        if masked:
            self.out_m = new(K, T, B, N, H)
            self.Hs5 = Hs[:, 1:].view(K, T, B, N, H)
        # s_0 = 0, s_1 .. s_T [D, T + 1, BN] (or [K, D, T + 1, BN]): s_{t-1} and s_t are views
        self.sbuf = new((D, T + 1, BN) if shared else (K, D, T + 1, BN))
        self.sbuf[..., 0, :].zero_()
        self.s_prev, self.s_cur = self.sbuf[..., :T, :], self.sbuf[..., 1:, :]
        if shared:
            self.s_in = self.s_cur.view(D, T, B, N)
            self.s_d = [self.s_prev[i].view(T, 1, B, N, 1) for i in range(D)]
        else:
            self.s_in = self.s_cur.view(K, D, T, B, N)
            self.s_d = [self.s_prev[:, i].view(K, T, B, N, 1).transpose(0, 1) for i in range(D)]
        self.GIN5 = G.view(T, K, B, N, H)
        self.X5 = X.view(T, K, B, N, H3)
        self.xs, self.rzs, self.gins, self.hs = X.unbind(0), X[..., :H2].unbind(0), G.unbind(0), Hs.unbind(1)
        self.rs, self.zs, self.ghns = X[..., :H].unbind(0), X[..., H:H2].unbind(0), X[..., H2:].unbind(0)
        self.bwd_ready = False
        self.dims = (K, B, N, T, D, H)

    def backward_buffers(self) -> None:
        if self.bwd_ready:
            return
        K, B, N, T, D, H = self.dims
        BN, H2, H3 = B * N, 2 * H, 3 * H
        new = self.X.new_empty
        # d ll / d (delta, raw) for t < T, and a zero column at t = T (see the d s step)
        self.dhd_ext = new(K, 2 * D, T + 1, BN)
        self.dhd_ext[:, :, T].zero_()
        self.dhd = self.dhd_ext[:, :, :T]
        self.dhd2 = self.dhd.reshape(K, 2 * D, T * BN)  # a view
        self.dhd_mu, self.dhd_raw = self.dhd[:, :D], self.dhd[:, D:]
        self.dmu_next, self.dmu_cur = self.dhd_ext[:, :D, 1:], self.dhd_ext[:, :D, :T]
        self.ddmu = new(K, D, T, BN)  # dmu_{t+1} - dmu_t
        self.d_out = new(K, T * BN, H)  # d ll / d h_t through the heads
        self.d_out5 = self.d_out.view(K, T, B, N, H)
        self.douts = self.d_out.view(K, T, BN, H).unbind(1)
        self.dout_last_u = self.d_out.view(K, T, BN, 1, H)[:, T - 1]
        self.fac = fac = new(T, K, BN, 4 * H)  # d h_t / d (X_t; n input)
        self.fac_r, self.fac_z, self.fac_rz = fac[..., :H], fac[..., H:H2], fac[..., :H2]
        self.fac_n, self.fac_i = fac[..., H2:H3], fac[..., H3:]
        self.facs = fac.view(T, K, BN, 4, H).unbind(0)
        self.rz, self.r, self.zg, self.ghn = self.X[..., :H2], self.X[..., :H], self.X[..., H:H2], self.X[..., H2:]
        self.h_prev = self.Hs[:, :T].transpose(0, 1)
        # d ll / d (X_t; n input), member-major, for t < T, and zeros at t = T
        self.DG_ext = new(K, T + 1, BN, 4 * H)
        self.DG_ext[:, T].zero_()
        self.DG = DG = self.DG_ext[:, :T]
        self.DG2 = DG.reshape(K, T * BN, 4 * H)  # a view
        self.DG2_next = self.DG_ext[:, 1:].reshape(K, T * BN, 4 * H)  # step t + 1's, a view
        self.dg4s, self.dg3s = DG.view(K, T, BN, 4, H).unbind(1), DG[..., :H3].unbind(1)
        self.DH = DH = new(T, K, BN, H)  # d ll / d h_t (h_0 .. h_{T-1}), time-major
        self.dhs, self.dhus = DH.unbind(0), DH.unsqueeze(3).unbind(0)
        self.bwd_ready = True


def _forward_loop(
    xs: list[Tensor], rzs: list[Tensor], rs: list[Tensor], zs: list[Tensor],
    ghns: list[Tensor], gins: list[Tensor], hs: list[Tensor], w_hh_t: Tensor,
) -> None:
    """The forward recurrence, 5 ops a step in place (per-step views of the workspace)."""
    for t in range(len(xs)):  # torch.nn.GRU gate order r, z, n
        xs[t].baddbmm_(hs[t], w_hh_t)
        rzs[t].sigmoid_()  # X[t] now holds r, z and W_hn h + b_hn
        n = gins[t].addcmul_(rs[t], ghns[t]).tanh_()  # GIN[t] now holds n_t
        torch.lerp(n, hs[t], zs[t], out=hs[t + 1])  # (1 - z) * n + z * h


def _backward_loop(
    facs: list[Tensor], dg4s: list[Tensor], dg3s: list[Tensor], dhs: list[Tensor], dhus: list[Tensor],
    douts: list[Tensor], zs: list[Tensor], dout_last_u: Tensor, w_hh: Tensor,
) -> None:
    """The backward recurrence, 3 ops a step (d ll / d h_t and the gate gradients)."""
    T = len(facs)
    dh = douts[T - 1]
    dh_u = dout_last_u
    for i in range(T):
        t = T - 1 - i
        torch.mul(dh_u, facs[t], out=dg4s[t])
        if t > 0:
            dh = torch.addcmul(douts[t - 1], dh, zs[t], out=dhs[t])  # h_t = z h_{t-1} + (1 - z) n
        else:
            dh = torch.mul(dh, zs[0], out=dhs[0])
        dh.baddbmm_(dg3s[t], w_hh)
        dh_u = dhus[t]


#: free workspaces by problem shape: at most ``_WS_MAX_KEYS`` shapes, one free workspace
#: each, none bigger than ``_WS_MAX_ELEMS`` and all together under ``_WS_POOL_ELEMS``.
#: The caps must exceed the planners' problems: a shape over them gets a fresh workspace
#: on every forward (fresh pages from the kernel, zeroed on first touch), and the
#: gradient planner's cost would then grow faster than its restarts N.
_WORKSPACES: dict[tuple, list[Workspace]] = {}
_WS_MAX_ELEMS = 1 << 22  # of T * K * B * N * 4H (a workspace holds ~4x that many floats):
#                          N = 200 restarts at K = 10, T = 8, H = 64 fit
_WS_POOL_ELEMS = 1 << 23  # all pooled workspaces together, same measure (~128 MiB of floats)
_WS_MAX_KEYS = 8


def _ws_size(ws: Workspace) -> int:
    K, B, N, T, D, H = ws.dims
    return T * K * B * N * 4 * H


def _ws_key(y: Tensor, K: int, B: int, H: int, masked: bool) -> tuple:
    # a workspace made under inference_mode holds inference tensors, which cannot be
    # written outside that mode (and normal ones would cost version-counter bumps in it)
    inference = torch.is_inference_mode_enabled()
    return (y.dtype, y.device, K, B, y.shape[-3], y.shape[-2], y.shape[-1], H, y.dim(), masked, inference)


def take_workspace(y: Tensor, K: int, B: int, H: int, masked: bool) -> Workspace:
    """A workspace for plans shaped like ``y`` (``[N, T, D]``, ``[B, N, T, D]`` or
    ``[K, B, N, T, D]``) under K members, B contexts, H hidden units, with or without a
    head mask: a pooled one of that shape, else a new one."""
    key = _ws_key(y, K, B, H, masked)
    free = _WORKSPACES.get(key)
    if free:
        return free.pop()
    ws = Workspace(y, K, B, *y.shape[-3:], H, y.dim() != 5, masked)
    ws.key = key
    return ws


def give_workspace(ws: Workspace) -> None:
    """Put ``ws`` back in the pool (kept when it fits the pool's caps)."""
    key = ws.key
    size = _ws_size(ws)
    if size > _WS_MAX_ELEMS:
        return
    free = _WORKSPACES.get(key)
    if free is None:
        pooled = sum(_ws_size(w) for f in _WORKSPACES.values() for w in f)
        if len(_WORKSPACES) >= _WS_MAX_KEYS or pooled + size > _WS_POOL_ELEMS:
            _WORKSPACES.clear()
        free = _WORKSPACES[key] = []
    if not free:
        free.append(ws)


def fused_forward(
    y: Tensor,
    gi_ctx: Tensor,
    h0: Tensor,
    head_mask: Tensor | None,
    d: DecoderLayout,
    ws: Workspace,
) -> tuple[Tensor, tuple[Tensor, ...]]:
    """log q_k(y|x) of all K members in metres (Eq. r2p2, teacher forcing), without autograd.

    ``y [B, N, T, D]`` (shared by the members; ``[N, T, D]`` for B = 1, then ``ll [K, N]``)
    or ``[K, B, N, T, D]``; the context part of the GRU input projection ``gi_ctx [K, B, 3H]``
    (incl. ``b_ih``), ``h0 [K, B, H]``, the parameter layouts ``d`` (``derive_layout``) and the
    buffers ``ws`` -> ``(ll [K, B, N], (s_prev, raw, sigma, z))``; the rest of what the
    backward pass needs stays in ``ws``.

    Only the hidden-state recurrence is sequential: 5 ops a step, in place in time-major
    buffers ``[T, K, B*N, .]`` (one contiguous ``[K, B*N, .]`` slab per step). Teacher
    forcing makes the inputs s_{<t} known, so the input projections of all T steps are made
    before the loop (D = 2 rank-one updates, with ``b_hh``'s r, z part folded in: a step's
    r, z pre-activations and ``W_hn h + b_hn`` then come from ONE in-place ``baddbmm_``),
    and the heads (they do not feed back) are one batched matmul after it. The per-step
    Gaussians are laid out ``[K, D, T, B*N]`` (long contiguous rows for the elementwise math).
    """
    K, B, N, T, D, H = ws.dims
    BN, H2 = B * N, 2 * H
    shared = y.dim() != 5
    out_shape = (K,) + tuple(y.shape[:-2][-2:])  # [K, B, N] ([K, N] for y [N, T, D])
    if y.dim() == 3:
        y = y.unsqueeze(0)
    # s = y / plan_scale (normalised units), laid out [D, T, BN] after a zero column s_0
    torch.div(y.permute(3, 2, 0, 1) if shared else y.permute(0, 4, 3, 1, 2), d.plan_scale, out=ws.s_in)
    s_prev, sD = ws.s_prev, ws.s_cur
    # X[t] = [gi_rz + b_hz, b_hn] + W_hh h_{t-1}: the r, z pre-activations and W_hn h + b_hn;
    # the input projection is D = 2 rank-one updates (cheaper than a matmul this thin)
    s_d = ws.s_d
    torch.addcmul(d.bias3, s_d[0], d.w3[0], out=ws.X5)
    torch.addcmul(gi_ctx[None, :, :, None, H2:], s_d[0], d.w_n[0], out=ws.GIN5)
    for i in range(1, D):
        ws.X5.addcmul_(s_d[i], d.w3[i])
        ws.GIN5.addcmul_(s_d[i], d.w_n[i])
    ws.h0_5.copy_(h0[:, :, None, :])
    _forward_loop(ws.xs, ws.rzs, ws.rs, ws.zs, ws.ghns, ws.gins, ws.hs, d.w_hh_t)
    out = ws.out
    if head_mask is not None:
        out = torch.mul(ws.Hs5, head_mask[:, None, :, None, :], out=ws.out_m).view(K, T * BN, H)
    hd = torch.baddbmm(d.b_head, d.w_head, out.transpose(1, 2)).view(K, 2 * D, T, BN)
    raw = hd[:, D:]
    mu = s_prev + hd[:, :D]  # mu_t = s_{t-1} + delta_t
    sigma = F.softplus(raw).add_(d.min_scale)
    z = (sD - mu).div_(sigma)
    nll = torch.addcmul(torch.log(sigma), z, z, value=0.5).sum(dim=(1, 2))  # [K, BN]
    # Eq. r2p2 per member, then the change of units s -> y (metres)
    ll = torch.rsub(nll, -T * D * (0.5 * _LOG_2PI + math.log(d.plan_scale))).view(out_shape)
    return ll, (s_prev, raw, sigma, z)


class EnsembleLogProb(torch.autograd.Function):
    """``fused_forward`` with a hand-written backward pass (``fused_backward``).

    Autograd through the per-step GRU graph runs ~20 small ops per step (plus zero-filled
    gradients for every slice); this backward runs 3 per step: the gate-gradient factors
    of all steps are computed up front from the saved forward values, and the input and
    weight gradients are one batched matmul each after the loop. Only the gradients the
    running backward pass uses are computed (e.g. w.r.t. the plans alone, in
    gradient-based planning). Not twice differentiable.
    """

    @staticmethod
    def forward(ctx, y, gi_ctx, h0, w_ih, w_hh, b_hh, mu_w, mu_b, sc_w, sc_b, head_mask, layout):
        K, B = gi_ctx.shape[:2]
        ws = take_workspace(y, K, B, w_hh.shape[-1], head_mask is not None)
        ll, small = fused_forward(y, gi_ctx, h0, head_mask, layout, ws)
        ctx.save_for_backward(y, gi_ctx, h0, w_ih, w_hh)
        ctx.ws, ctx.small, ctx.rest = ws, small, (head_mask, layout)
        return ll

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):
        need = list(ctx.needs_input_grad[:10])
        for i, (fn, _) in enumerate(ctx.next_functions[1:10], 1):  # (y's gradient: always wanted)
            if need[i]:
                need[i] = _engine_will_execute(fn)
        y, gi_ctx, h0, w_ih, w_hh = ctx.saved_tensors
        head_mask, d = ctx.rest
        ws, small = ctx.ws, ctx.small
        ctx.ws = ctx.small = None  # the workspace goes back to the pool below
        grads: list[Tensor | None] = [None] * 12
        if not any(need):
            if ws is not None:
                give_workspace(ws)
            return tuple(grads)
        if ws is None:  # a second backward through the same graph (retain_graph): redo the forward
            ws = take_workspace(y, *gi_ctx.shape[:2], w_hh.shape[-1], head_mask is not None)
            _, small = fused_forward(y, gi_ctx, h0, head_mask, d, ws)
        ws.backward_buffers()
        grads = fused_backward(g, need, ws, small, y, w_ih, w_hh, head_mask, d)
        give_workspace(ws)
        return tuple(grads) + (None, None)


def fused_backward(g, need, ws, small, y, w_ih, w_hh, head_mask, d) -> list:
    """Gradients of ``fused_forward``'s ``ll`` w.r.t. (y, gi_ctx, h0, w_ih, w_hh, b_hh,
    mu_w, mu_b, sc_w, sc_b), those flagged in ``need`` (others None), given ``g = d/d ll``
    and what that forward left (``small``, and the rest in ``ws``, whose
    ``backward_buffers()`` must have been made)."""
    n_y, n_gi, n_h0, n_wih, n_whh, n_bhh, n_muw, n_mub, n_scw, n_scb = need
    grads: list[Tensor | None] = [None] * 10
    s_prev, raw, sigma, z = small
    K, B, N, T, D, H = ws.dims
    BN, H2, H3, TB = B * N, 2 * H, 3 * H, T * B * N
    ps = d.plan_scale
    rs = g.reshape(K, 1, 1, BN) / sigma
    dmu = torch.mul(z, rs, out=ws.dhd_mu)  # d ll / d mu = z / sigma * g
    q = torch.addcmul(rs, z, dmu, value=-1.0)  # -(z^2 - 1) / sigma * g = -d ll / d sigma
    torch.mul(q, torch.sigmoid(raw), out=ws.dhd_raw)  # -d ll / d raw (softplus' = sigmoid)
    dhd2 = ws.dhd2
    if n_muw or n_scw:
        out = ws.out if head_mask is None else ws.out_m.view(K, TB, H)
        dw = torch.bmm(dhd2, out)
        grads[6], grads[8] = (dw[:, :D] if n_muw else None), (dw[:, D:].neg_() if n_scw else None)
    if n_mub or n_scb:
        db = dhd2.sum(dim=2)
        grads[7], grads[9] = (db[:, :D] if n_mub else None), (db[:, D:].neg_() if n_scb else None)
    if not any(need[:6]):
        return grads
    torch.bmm(dhd2.transpose(1, 2), d.w_head_bwd, out=ws.d_out)  # d ll / d h_t through the heads
    if head_mask is not None:
        ws.d_out5.mul_(head_mask[:, None, :, None, :])
    # d h_t / d (X_t; n input) in blocks (r, z, W_hn h + b_hn; n input), all steps at once
    a = torch.sub(1.0, ws.zg, out=ws.fac_i)
    a.addcmul_(a, ws.GIN * ws.GIN, value=-1.0)  # (1 - z) (1 - n^2): d h_t / d (n pre-activation)
    torch.mul(a, ws.ghn, out=ws.fac_r)
    torch.sub(ws.h_prev, ws.GIN, out=ws.fac_z)
    ws.fac_rz.mul_(torch.addcmul(ws.rz, ws.rz, ws.rz, value=-1.0))  # sigmoid' = s (1 - s)
    torch.mul(a, ws.r, out=ws.fac_n)
    # backward recurrence, 3 ops a step
    _backward_loop(ws.facs, ws.dg4s, ws.dg3s, ws.dhs, ws.dhus, ws.douts, ws.zs, ws.dout_last_u, w_hh)
    DG2 = ws.DG2
    if n_y:
        # s_t enters mu_{t+1} = s_t + delta_{t+1}, the input projection of step t + 1 (DG at
        # t + 1, zero at t = T) and, as -z_t / sigma_t = -dmu_t, its own Gaussian:
        # d ll / d s_t = dmu_{t+1} - dmu_t + (d ll / d X_{t+1}; n input) W_pos, dmu_T = 0
        ddmu = torch.sub(ws.dmu_next, ws.dmu_cur, out=ws.ddmu)
        ds = torch.baddbmm(ddmu.view(K, D, TB), d.w4_t, ws.DG2_next.transpose(1, 2), beta=1.0 / ps, alpha=1.0 / ps)
        if y.dim() == 3:  # summed over the members, laid out like y
            grads[0] = ds.view(K, D, T, N).permute(0, 3, 2, 1).sum(dim=0)
        elif y.dim() == 4:
            grads[0] = ds.view(K, D, T, B, N).permute(0, 3, 4, 2, 1).sum(dim=0)
        else:
            grads[0] = ds.view(K, D, T, B, N).permute(0, 3, 4, 2, 1)
    if n_gi:
        dgi = ws.DG.view(K, T, B, N, 4 * H).sum(dim=(1, 3))
        grads[1] = torch.cat([dgi[..., :H2], dgi[..., H3:]], dim=-1)
    if n_h0:
        grads[2] = ws.DH[0].view(K, B, N, H).sum(dim=2)
    if n_wih:
        gw = w_ih.new_zeros(w_ih.shape)
        gp = torch.matmul(DG2.transpose(1, 2), s_prev.reshape(-1, D, TB).transpose(1, 2))  # [K, 4H, D]
        gw[:, :H2, :D] = gp[:, :H2]
        gw[:, H2:, :D] = gp[:, H3:]
        grads[3] = gw
    if n_whh:
        grads[4] = torch.bmm(DG2[..., :H3].transpose(1, 2), ws.Hs[:, :T].reshape(K, TB, H))
    if n_bhh:
        grads[5] = DG2[..., :H3].sum(dim=1)
    return grads


class FusedDecoder:
    """log q_k(y|x) of N plans ``y [N, T, 2]`` under all K members of ONE context, and its
    gradient in y alone, straight through ``fused_forward`` / ``fused_backward`` on one
    workspace kept until ``close()`` (no autograd: run it under ``torch.inference_mode``).

    ``forward(y) -> ll [K, N]``; then ``grad_y(g [K, N]) -> [N, T, 2]`` = d(sum g * ll)/dy
    at the last forward's y. ``close()`` returns the workspace to the pool.
    ``EnsembleImitativeModel.fused_decoder(ctx, like)`` builds one for a context.
    """

    def __init__(self, layout: DecoderLayout, gi: Tensor, h0: Tensor, head_mask: Tensor | None, like: Tensor) -> None:
        self.layout, self.gi, self.h0, self.head_mask = layout, gi, h0, head_mask
        self.ws: Workspace | None = take_workspace(like, gi.shape[0], 1, layout.params[1].shape[-1], head_mask is not None)
        self.ws.backward_buffers()
        self._need = [True] + [False] * 9  # d/dy only
        self._y: Tensor | None = None
        self._small: tuple | None = None

    def forward(self, y: Tensor) -> Tensor:
        ll, self._small = fused_forward(y, self.gi, self.h0, self.head_mask, self.layout, self.ws)
        self._y = y
        return ll

    def grad_y(self, g: Tensor) -> Tensor:
        w_ih, w_hh = self.layout.params[0], self.layout.params[1]
        return fused_backward(g, self._need, self.ws, self._small, self._y, w_ih, w_hh, self.head_mask, self.layout)[0]

    def close(self) -> None:
        if self.ws is not None:
            give_workspace(self.ws)
            self.ws = None
