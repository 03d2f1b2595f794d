"""The gradient planner's fast path in NumPy: the whole Adam loop of a decision on float32
arrays, no torch op inside it.

``rip_core.plan.fast`` runs the same iterations with torch ops; on this kind of problem
(K = 5 members, N = 10 plans, T = 8 steps, H = 64) a decision there is ~2,000 ATen ops
and the per-op dispatch (7-11 us each) is most of its cost, not the FLOPs. A NumPy ufunc
call on arrays this small costs about 1 us, so the same arithmetic written as NumPy calls
is cheaper per op; but NumPy needs about twice the elementwise passes (no fused
addcmul / lerp / sigmoid) and its OpenBLAS runs these thin gemms slower than the fused
torch kernel's, so the decision as a whole gained 1.1-1.25x over the torch loop in the
same run (benchmarks/README.md, planner section). It is selectable
(``GradientPlanner(fast="numpy")``, ``RIP_FAST_PLANNER=numpy``); the default is the
numba loop (``rip_core.plan.fast_numba``; the torch loop without numba) and the
autograd reference stays ``fast=False``.

What runs per iteration, all float32, on buffers made once per decision:

- the fused ensemble decoder's forward, one batched gemm a step: every step's matmul
  input is ``[h_i; 1; s_i]`` (``[K, H + 1 + D, N]``, feature-major: gates are row blocks,
  so every elementwise op works on contiguous blocks) against
  ``[W_head | r | z | W_hn h | n input]`` rows (``[K, 4 + 4H, H + 1 + D]``): the heads of
  h_i (the Gaussian of s_i), the r and z pre-activations (rows negated, so the sigmoid is
  exp, +1, reciprocal), ``W_hn h + b_hn`` and the n input projection, biases and the
  context projection in the ones column; then 9 elementwise ops a step;
- its backward in the plans only, one gemm a step against the transposed rows (gate and
  head gradients in, d h_{i} and d s_{i} out), the gate factors of all steps made
  before the loop;
- the operator's gradient (one-hot on the argmin member for WCM, ...), the goal term's
  value and gradient in closed form (``route``, ``lane``, ``points``; other goal terms:
  autograd on the goal term alone), in-place Adam, the best-iterate rule.

Same iterates as the reference up to float rounding (tests/test_fastpath.py checks that
the three paths choose the same plans, to 1e-4 m, on recorded Town scenes for every
operator). The weight layouts are cached per model and rebuilt when any density
parameter changes (its ``_version`` or identity: AdaRIP's fine-tune updates them in
place).

Threads: NumPy's BLAS runs one thread inside the loop, like torch (``_OneBlasThread``:
NumPy's bundled OpenBLAS would start a second thread for the gemms of N >~ 30 restarts,
and a spinning BLAS worker takes the second core of the shared machine).
"""

from __future__ import annotations

import math
import weakref
from typing import Any, Callable

import numpy as np
import torch

from .aggregate import Operator, goal_term, planner_reach

__all__ = ["optimise_numpy", "decision_arrays", "NumpyDecoder", "operator_value_grad_np", "GOAL_GRADIENTS_NP", "register_goal_gradient_np", "decoder_weights"]

_F32 = np.float32
_LOG_2PI = math.log(2.0 * math.pi)
_DENSITY = ("weight_ih_l0", "weight_hh_l0", "bias_hh_l0")


# ----------------------------------------------------------------------------- weights


class _Weights:
    """The decoder's parameters in the gemm layouts, for one model version (float32).

    ``wf [K, H + 1 + D, 2D + 3H]``: a step's gemm, input columns [h (H), 1, s (D)] ->
    outputs [mu head (D), scale head (D), -r, -z, W_hn h + b_hn] pre-activations (the
    bias row holds what does not depend on the context; a decision adds ``gi``);
    ``w_pos_n [K, H, D]``: the n input projection's position columns.
    """

    __slots__ = ("key", "wf", "w_pos_n", "b_in", "K", "H", "D", "__weakref__")


_CACHE: "weakref.WeakKeyDictionary[Any, _Weights]" = weakref.WeakKeyDictionary()


def weights_key(params: tuple[torch.Tensor, ...]) -> tuple:
    """What identifies a model's density parameters as they are now (identity, storage,
    version): a cache of their layouts is valid while the key is the same."""
    return tuple((id(p), p.data_ptr(), -1 if p.is_inference() else p._version) for p in params)


def decoder_weights(model: Any) -> _Weights:
    """The cached ``_Weights`` of an ``EnsembleImitativeModel``, rebuilt when a density
    parameter was changed in place (its ``_version``) or replaced since."""
    params = model.density_params()
    key = weights_key(params)
    w = _CACHE.get(model)
    if w is not None and w.key == key:
        return w
    w_ih, w_hh, b_hh, mu_w, mu_b, sc_w, sc_b = (p.detach().cpu().numpy().astype(_F32) for p in params)
    K, H3, _ = w_ih.shape
    H = H3 // 3
    D = mu_w.shape[1]
    hd = 2 * D
    w_pos = w_ih[:, :, :D]  # [K, 3H, D]
    wf = np.zeros((K, H + 1 + D, hd + 3 * H), _F32)
    wf[:, :H, :D], wf[:, :H, D:hd] = mu_w.transpose(0, 2, 1), sc_w.transpose(0, 2, 1)
    wf[:, H, :D], wf[:, H, D:hd] = mu_b, sc_b
    wf[:, :H, hd : hd + 2 * H] = -w_hh[:, : 2 * H].transpose(0, 2, 1)  # r, z, negated
    wf[:, H, hd : hd + 2 * H] = -b_hh[:, : 2 * H]
    wf[:, H + 1 :, hd : hd + 2 * H] = -w_pos[:, : 2 * H].transpose(0, 2, 1)
    wf[:, :H, hd + 2 * H :] = w_hh[:, 2 * H :].transpose(0, 2, 1)  # W_hn h + b_hn
    wf[:, H, hd + 2 * H :] = b_hh[:, 2 * H :]
    w = _Weights()
    w.key, w.wf, w.w_pos_n, w.K, w.H, w.D = key, wf, np.ascontiguousarray(w_pos[:, 2 * H :]), K, H, D
    _CACHE[model] = w
    return w


# ----------------------------------------------------------------------------- threads


def openblas() -> Any:
    """NumPy's bundled OpenBLAS as a ctypes library with ``(get, set)`` of its thread
    count, or None (another BLAS, or symbols not found)."""
    global _BLAS
    if _BLAS is not False:
        return _BLAS
    _BLAS = None
    try:
        import ctypes
        import glob
        import os

        libs = glob.glob(os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs", "*openblas*.so*"))
        for path in libs:
            lib = ctypes.CDLL(path)
            for get, set_ in (("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"), ("openblas_get_num_threads", "openblas_set_num_threads")):
                if hasattr(lib, get) and hasattr(lib, set_):
                    _BLAS = (getattr(lib, get), getattr(lib, set_))
                    return _BLAS
    except Exception:  # pragma: no cover - no OpenBLAS at hand: leave the BLAS as it is
        _BLAS = None
    return _BLAS


_BLAS: Any = False


class _OneBlasThread:
    """NumPy's BLAS runs one thread inside (OpenBLAS would otherwise start a second
    thread for the larger gemms, N >~ 30 restarts, and spin it on the other core)."""

    def __enter__(self) -> None:
        lib = openblas()
        self.old = None
        if lib is not None:
            self.old = int(lib[0]())
            if self.old != 1:
                lib[1](1)

    def __exit__(self, *exc: Any) -> None:
        lib = openblas()
        if lib is not None and self.old not in (None, 1):
            lib[1](self.old)


# ----------------------------------------------------------------------------- the decoder


class NumpyDecoder:
    """log q_k(y|x) of N plans ``y [N, T, D]`` under all K members, and its gradient in y,
    in NumPy on buffers made once (one decision: one context of one observation).

    ``forward(y) -> ll [K, N]``; then ``grad_y(g [K, N]) -> [N, T, D]`` = d(sum g * ll)/dy
    at the last forward's y (a buffer reused by the next call).

    Layout: feature-major with the members inside (``[features, K, N]`` per step), so a
    gate of all members and plans is ONE contiguous block and every elementwise op runs
    NumPy's contiguous loop (a strided operand costs it several microseconds more a
    call); each member's gemm reads and writes its ``[features, N]`` slab with a row
    stride of K N.
    """

    def __init__(self, model: Any, ctx: Any, n: int) -> None:
        w = decoder_weights(model)
        cfg = model.config
        K, H, D, T, N = w.K, w.H, w.D, int(cfg.horizon), int(n)
        self.dims = (K, H, D, T, N)
        self.ps, self.min_scale = float(cfg.plan_scale), float(cfg.min_scale)
        self.const = -T * D * (0.5 * _LOG_2PI + math.log(cfg.plan_scale))
        hd = 2 * D
        self.RF = RF = hd + 3 * H  # gemm outputs: heads, r, z, ghn
        self.C = C = H + 1 + D  # gemm inputs: h, 1, s
        gi = ctx.gi.detach()[:, 0].cpu().numpy().astype(_F32)  # [K, 3H], b_ih included
        wf = w.wf.copy()  # [K, C, RF]
        wf[:, H, hd : hd + 2 * H] -= gi[:, : 2 * H]
        if ctx.head_mask is not None:  # dropout on the GRU outputs: the heads read h * mask
            wf[:, :H, :hd] *= ctx.head_mask.detach()[:, 0].cpu().numpy().astype(_F32)[:, :, None]
        self.Wf = np.ascontiguousarray(wf.transpose(0, 2, 1))  # [K, RF, C]: out = Wf @ in
        self.Wb = np.ascontiguousarray(wf)  # [K, C, RF]: d in = Wb @ d out
        self.Wn = np.concatenate([w.w_pos_n, gi[:, 2 * H :, None]], 2)[None]  # [1, K, H, D + 1]: [s; 1] -> n input
        self.WnT = np.ascontiguousarray(w.w_pos_n.transpose(0, 2, 1))[None]  # [1, K, D, H]
        # forward buffers
        self.HS = HS = np.zeros((T + 1, C, K, N), _F32)  # [h_i; 1; s_i], i = 0..T
        HS[:, H] = 1.0
        HS[0, :H] = ctx.h0.detach()[:, 0].cpu().numpy().astype(_F32).T[:, :, None]
        self.SA = SA = np.zeros((T, 1, D + 1, N), _F32)  # [s_i; 1], i = 0..T-1
        SA[:, :, D] = 1.0
        self.GIN = np.empty((T, H, K, N), _F32)  # n input projection of step i
        self.X = X = np.empty((T + 1, RF, K, N), _F32)  # gemm outputs of step i (heads of h_i first)
        self.NS = np.empty((T, H, K, N), _F32)  # n of step i
        self.HMN = np.empty((T, H, K, N), _F32)  # h_i - n_i
        self.ST = np.zeros((D, T + 1, 1, N), _F32)  # s_0 = 0, s_1 .. s_T
        self.DSG = np.empty((D, T, 1, N), _F32)  # s_t - s_{t-1}
        self.HD = np.empty((hd, T, K, N), _F32)  # heads of h_1 .. h_T: delta, raw
        self.Z = np.empty((D, T, K, N), _F32)
        self.SIG = np.empty((D, T, K, N), _F32)
        self.tmp = np.empty((D, T, K, N), _F32)
        self.E = np.empty((D, T, K, N), _F32)  # e^raw
        # per-step views (member-batched matrices for the gemms; contiguous blocks for the rest)
        g0 = hd
        self.f_in = [HS[i].transpose(1, 0, 2) for i in range(T + 1)]  # [K, C, N]
        self.f_out = [X[i].transpose(1, 0, 2) for i in range(T + 1)]  # [K, RF, N]
        self.f_rz = [X[i, g0 : g0 + 2 * H] for i in range(T)]
        self.f_r = [X[i, g0 : g0 + H] for i in range(T)]
        self.f_z = [X[i, g0 + H : g0 + 2 * H] for i in range(T)]
        self.f_ghn = [X[i, g0 + 2 * H :] for i in range(T)]
        self.f_gin = [self.GIN[i] for i in range(T)]
        self.f_n = [self.NS[i] for i in range(T)]
        self.f_hmn = [self.HMN[i] for i in range(T)]
        self.f_h = [HS[i, :H] for i in range(T + 1)]
        self.gin_out = self.GIN.transpose(0, 2, 1, 3)  # [T, K, H, N]
        self.heads_T = X[T, :hd].transpose(1, 0, 2)  # [K, 2D, N]
        self.bwd = False
        self.y_shape = (N, T, D)

    def _backward_buffers(self) -> None:
        K, H, D, T, N = self.dims
        hd, RF, C = 2 * D, self.RF, self.C
        self.DHD = np.empty((hd, T, K, N), _F32)  # d ll / d (delta, raw) of h_1 .. h_T
        self.DG = DG = np.zeros((T, RF + H, K, N), _F32)  # d ll / d [heads, r, z, ghn, n input] of step i
        self.FAC = FAC = np.empty((T, 4 * H, K, N), _F32)  # d h_{i+1} / d (r, z, ghn, n input) of step i
        self.DHS = np.zeros((T, C, K, N), _F32)  # d ll / d [h_i; 1; s_i]
        self.dh = [np.empty((H, K, N), _F32) for _ in range(2)]
        self.tmpH = np.empty((T, H, K, N), _F32)
        self.DSI = np.empty((T - 1, K, D, N), _F32)  # d ll / d s_i through the n input, i >= 1
        self.DSG_ = np.empty((D, T, K, N), _F32)  # d ll / d s_t through the Gaussians
        self.GY = np.empty(self.y_shape, _F32)
        self.rs = np.empty((D, T, K, N), _F32)
        self.sg = np.empty((D, T, K, N), _F32)
        self.b_dg4 = [DG[i, hd:].reshape(4, H, K, N) for i in range(T)]
        self.b_fac4 = [FAC[i].reshape(4, H, K, N) for i in range(T)]
        assert all(np.shares_memory(v, DG) for v in self.b_dg4) and all(np.shares_memory(v, FAC) for v in self.b_fac4)
        self.b_dg = [DG[i, :RF].transpose(1, 0, 2) for i in range(T)]  # [K, RF, N]
        self.b_dhs = [self.DHS[i].transpose(1, 0, 2) for i in range(T)]  # [K, C, N]
        self.b_dhs_h = [self.DHS[i, :H] for i in range(T)]
        self.gin_in = DG[1:, RF:].transpose(0, 2, 1, 3)  # [T-1, K, H, N]
        self.bwd = True

    def forward(self, y: np.ndarray) -> np.ndarray:
        K, H, D, T, N = self.dims
        ST, HS, X, SA = self.ST, self.HS, self.X, self.SA
        ps = self.ps
        np.divide(y.transpose(2, 1, 0)[:, :, None, :], ps, out=ST[:, 1:])  # s = y / plan_scale, [D, T, 1, N]
        SA[1:, 0, :D] = ST[:, 1:T, 0].transpose(1, 0, 2)  # s_1 .. s_{T-1}: the inputs of steps 1 .. T-1
        HS[1:T, H + 1 :] = SA[1:, :, :D].transpose(0, 2, 1, 3)  # [T-1, D, K (broadcast), N]
        np.matmul(self.Wn, SA, out=self.gin_out)  # n input projection, all steps
        Wf = self.Wf
        f_in, f_out, f_rz, f_r, f_z, f_ghn, f_gin, f_n, f_hmn, f_h = (
            self.f_in, self.f_out, self.f_rz, self.f_r, self.f_z, self.f_ghn, self.f_gin, self.f_n, self.f_hmn, self.f_h,
        )  # fmt: skip
        exp, recip, mul, add, sub, tanh, matmul = np.exp, np.reciprocal, np.multiply, np.add, np.subtract, np.tanh, np.matmul
        for i in range(T):  # torch.nn.GRU gate order r, z, n
            matmul(Wf, f_in[i], out=f_out[i])
            rz = f_rz[i]
            exp(rz, out=rz)  # the r, z rows hold -pre-activation: sigmoid = 1 / (1 + exp(-x))
            add(rz, 1.0, out=rz)
            recip(rz, out=rz)
            n = f_n[i]
            mul(f_r[i], f_ghn[i], out=n)
            add(n, f_gin[i], out=n)
            tanh(n, out=n)
            hmn = f_hmn[i]
            sub(f_h[i], n, out=hmn)
            h = f_h[i + 1]
            mul(hmn, f_z[i], out=h)
            add(h, n, out=h)  # (1 - z) n + z h = n + z (h - n)
        hd = 2 * D
        matmul(Wf[:, :hd], f_in[T], out=self.heads_T)  # heads of h_T
        HD = self.HD
        np.copyto(HD, X[1:, :hd].transpose(1, 0, 2, 3))  # [2D, T, K, N]
        delta, raw = HD[:D], HD[D:]
        np.subtract(ST[:, 1:], ST[:, :T], out=self.DSG)  # s_t - s_{t-1}
        Z, SIG = self.Z, self.SIG
        np.subtract(self.DSG, delta, out=Z)  # s_t - mu_t
        E = self.E
        if raw.max() < 20.0:  # softplus = log(1 + e^x) (torch's threshold: x itself above 20)
            np.exp(raw, out=E)
            np.log1p(E, out=SIG)
        else:
            np.logaddexp(0.0, raw, out=SIG)
            np.exp(np.minimum(raw, 80.0), out=E)
        SIG += self.min_scale
        Z /= SIG
        tmp = self.tmp
        np.log(SIG, out=tmp)
        nll = tmp.sum(axis=(0, 1))
        np.multiply(Z, Z, out=tmp)
        nll += 0.5 * tmp.sum(axis=(0, 1))
        return np.subtract(self.const, nll).astype(_F32, copy=False)  # [K, N]

    def grad_y(self, g: np.ndarray) -> np.ndarray:
        if not self.bwd:
            self._backward_buffers()
        K, H, D, T, N = self.dims
        hd, RF = 2 * D, self.RF
        Z, SIG, X, DHD = self.Z, self.SIG, self.X, self.DHD
        rs = np.divide(g, SIG, out=self.rs)  # g [K, N] broadcast
        dmu = np.multiply(Z, rs, out=DHD[:D])  # d ll / d mu = z / sigma * g
        dsg = DHD[D:]
        np.multiply(Z, dmu, out=dsg)
        dsg -= rs  # (z^2 - 1) / sigma * g = d ll / d sigma
        sg = self.sg
        np.add(self.E, 1.0, out=sg)
        np.divide(self.E, sg, out=sg)  # softplus' = sigmoid = e^x / (1 + e^x)
        dsg *= sg  # d ll / d raw
        DG = self.DG
        np.copyto(DG[1:T, :hd], DHD[:, : T - 1].transpose(1, 0, 2, 3))  # heads of h_i: step i's gemm
        # d h_{i+1} / d (gemm rows of step i), all steps at once (the r, z rows are negated)
        g0 = hd
        R_, Zg, GHN = X[:T, g0 : g0 + H], X[:T, g0 + H : g0 + 2 * H], X[:T, g0 + 2 * H :]
        FAC, NS, tmp = self.FAC, self.NS, self.tmpH
        A = FAC[:, 3 * H :]
        np.subtract(1.0, Zg, out=A)
        np.multiply(NS, NS, out=tmp)
        np.subtract(1.0, tmp, out=tmp)
        A *= tmp  # (1 - z)(1 - n^2): d h / d (n pre-activation) = d h / d n input
        far = np.multiply(A, R_, out=FAC[:, 2 * H : 3 * H])  # d / d (W_hn h + b_hn) = A r
        fr = FAC[:, :H]
        np.subtract(R_, 1.0, out=fr)
        fr *= GHN
        fr *= far  # -A ghn r (1 - r)
        fz = FAC[:, H : 2 * H]
        np.multiply(Zg, Zg, out=fz)
        fz -= Zg
        fz *= self.HMN  # -(h - n) z (1 - z)
        # backward recurrence: dh_T from the heads, then one gemm a step
        Wb = self.Wb
        dh = self.dh[0]
        np.matmul(Wb[:, :H, :hd], DHD[:, T - 1].transpose(1, 0, 2), out=dh.transpose(1, 0, 2))
        b_dg4, b_fac4, b_dg, b_dhs, b_dhs_h, f_z, bufs = self.b_dg4, self.b_fac4, self.b_dg, self.b_dhs, self.b_dhs_h, self.f_z, self.dh
        mul, matmul, add = np.multiply, np.matmul, np.add
        for i in range(T - 1, 0, -1):  # step 0's gradients reach only h_0 and s_0: constants
            mul(dh, b_fac4[i], out=b_dg4[i])
            matmul(Wb, b_dg[i], out=b_dhs[i])
            nxt = bufs[i & 1]
            mul(dh, f_z[i], out=nxt)  # h_{i+1} = z h_i + (1 - z) n
            add(nxt, b_dhs_h[i], out=nxt)
            dh = nxt
        # d ll / d s_i, i >= 1, through step i's inputs (the gemm's s rows: r, z; and the
        # n input projection); d ll / d s_t through the Gaussians: -dmu_t + dmu_{t+1}
        DSI = self.DSI
        np.matmul(self.WnT, self.gin_in, out=DSI)  # [T-1, K, D, N]
        DSG = self.DSG_
        np.negative(dmu, out=DSG)
        DSG[:, : T - 1] += dmu[:, 1:]
        DSG[:, : T - 1] += self.DHS[1:, H + 1 :].transpose(1, 0, 2, 3)
        GY = self.GY
        np.copyto(GY, DSG.sum(axis=2).transpose(2, 1, 0))  # [N, T, D]
        GY[:, : T - 1] += DSI.sum(axis=1).transpose(2, 0, 1)
        GY /= self.ps
        return GY


# ----------------------------------------------------------------------------- operators


def operator_value_grad_np(op: Operator, ll: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(op(ll) [N], d op / d ll [K, N])`` on a float32 ``ll [K, N]``: the closed forms of
    ``fast.operator_value_grad`` (ties share the gradient evenly, as autograd's amin/amax)."""
    K = ll.shape[0]
    name = op.name
    if name in ("wcm", "bcm"):
        ext = ll.min(axis=0) if name == "wcm" else ll.max(axis=0)
        mask = (ll == ext).astype(_F32)
        return ext, mask / mask.sum(axis=0)
    if name == "single":
        g = np.zeros_like(ll)
        g[op.member] = 1.0
        return op(ll), g
    if name == "ma":
        return op(ll), np.full_like(ll, 1.0 / K)
    if name == "cvar":
        m = min(K, max(1, math.ceil(op.alpha * K - 1e-9)))  # aggregate._CEIL_EPS
        idx = np.argsort(ll, axis=0, kind="stable")[:m]
        g = np.zeros_like(ll)
        np.put_along_axis(g, idx, _F32(1.0 / m), axis=0)
        return op(ll), g
    if name == "mean_var":
        dev = ll - ll.mean(axis=0)
        return op(ll), (_F32(1.0 / K) - _F32(2.0 * op.lam / K) * dev).astype(_F32)
    raise ValueError(f"no closed-form gradient for operator {op}")


# ----------------------------------------------------------------------------- goal terms


class GoalNP:
    """A goal term's constants for one decision: goals ``[G, 2]``, eps, the resolved
    ``reach``, the corridor and half width (lane goal), and a cache."""

    __slots__ = ("goals", "epsilon", "reach", "corridor", "half_width", "cache")

    def __init__(self, goals: np.ndarray, epsilon: float, reach: float | None, corridor: Any = None, half_width: float | None = None) -> None:
        self.goals, self.epsilon, self.reach, self.cache = goals, float(epsilon), reach, {}
        self.corridor, self.half_width = corridor, half_width


def route_value_grad_np(y: np.ndarray, g: GoalNP) -> tuple[np.ndarray, np.ndarray]:
    """``aggregate.route_loglik`` and its gradient in y (``fast.route_value_grad`` in
    NumPy, x and y components apart: every op runs on contiguous ``[P, S]`` arrays)."""
    eps, reach = g.epsilon, g.reach
    c = g.cache
    N, T, _ = y.shape
    if "a" not in c:
        goals = g.goals
        poly = np.concatenate([np.zeros((1, 2), _F32), goals], 0)  # the ego, then the goals
        a = poly[:-1]
        ab = poly[1:] - a  # [S, 2]
        inv = (1.0 / np.maximum((ab * ab).sum(-1), 1e-9)).astype(_F32)
        c["proj_w"] = np.ascontiguousarray((ab * inv[:, None]).T)  # [2, S]: h = y . ab / |ab|^2 - a . ab / |ab|^2
        c["proj_b"] = (-(a * ab).sum(-1) * inv).astype(_F32)
        c["a"], c["ab"] = np.ascontiguousarray(a.T), np.ascontiguousarray(ab.T)  # [2, S]
        c["far"] = goals[-1]
        c["const"] = -T * (0.5 * _LOG_2PI + math.log(eps) + 0.5e-12 / (eps * eps))
        c["rows"] = np.arange(N * T)
    flat = y.reshape(N * T, 2)
    h = flat @ c["proj_w"]
    h += c["proj_b"]
    np.clip(h, 0.0, 1.0, out=h)
    a, ab = c["a"], c["ab"]
    ex = flat[:, :1] - a[0]
    ex -= h * ab[0]  # offset of the point from segment s, x
    ey = flat[:, 1:] - a[1]
    ey -= h * ab[1]
    d2s = ex * ex
    d2s += ey * ey
    idx = d2s.argmin(-1)  # nearest segment of every point
    rows = c["rows"]
    out = np.add(c["const"], _F32(-0.5 / (eps * eps)) * d2s[rows, idx].reshape(N, T).sum(-1), dtype=_F32)
    # d/dp of -|e|^2 / (2 eps^2) is -e / eps^2 (e is orthogonal to its segment, or h is clamped)
    grad = np.empty_like(y)
    k = _F32(-1.0 / (eps * eps))
    np.multiply(ex[rows, idx].reshape(N, T), k, out=grad[..., 0])
    np.multiply(ey[rows, idx].reshape(N, T), k, out=grad[..., 1])
    if reach is not None and reach > 0:
        dT = y[:, -1, :] - c["far"]
        out -= _F32(0.5 / (reach * reach)) * (dT[:, 0] * dT[:, 0] + dT[:, 1] * dT[:, 1])
        grad[:, -1, :] -= _F32(1.0 / (reach * reach)) * dT
    return out, grad


def points_value_grad_np(y: np.ndarray, g: GoalNP) -> tuple[np.ndarray, np.ndarray]:
    """``aggregate.goal_loglik`` (uniform weights) and its gradient in y."""
    eps = g.epsilon
    goals = g.goals
    G = goals.shape[0]
    diff = y[:, -1, None, :] - goals[None]  # [N, G, 2]
    d2 = (diff * diff).sum(-1)
    z = (-0.5 / (eps * eps)) * d2 + (-math.log(2.0 * math.pi) - 2.0 * math.log(eps) - math.log(G))
    zmax = z.max(-1, keepdims=True)
    ez = np.exp(z - zmax)
    se = ez.sum(-1, keepdims=True)
    out = (zmax + np.log(se))[:, 0].astype(_F32)
    w = ez / se
    grad = np.zeros_like(y)
    grad[:, -1, :] = (w[..., None] * diff).sum(1) * _F32(-1.0 / (eps * eps))
    return out, grad


def lane_value_grad_np(y: np.ndarray, g: GoalNP) -> tuple[np.ndarray, np.ndarray]:
    """``corridor.lane_loglik`` and its gradient in y: ``corridor.lane_value_and_grad`` on
    the decision's corridor (or the chords through the goals without one), its segment
    constants made once per decision."""
    from .corridor import LANE_HALF_WIDTH, goals_corridor, lane_constants, lane_value_and_grad

    c = g.cache
    if "lane" not in c:
        corr = g.corridor if g.corridor is not None else goals_corridor(g.goals)
        c["lane"] = lane_constants(corr, like=y)
        c["half_width"] = LANE_HALF_WIDTH if g.half_width is None else float(g.half_width)
    return lane_value_and_grad(y, None, g.epsilon, c["half_width"], g.reach, constants=c["lane"])


def autograd_goal_grad_np(kind: str) -> Callable[[np.ndarray, GoalNP], tuple[np.ndarray, np.ndarray]]:
    """Fallback for a goal term without a closed form: ``aggregate.goal_term(kind)`` in
    torch with autograd on it alone."""

    def value_grad(y: np.ndarray, g: GoalNP) -> tuple[np.ndarray, np.ndarray]:
        with torch.inference_mode(False), torch.enable_grad():
            yy = torch.tensor(y, requires_grad=True)
            reach = 0.0 if g.reach is None else g.reach
            v = goal_term(yy, torch.as_tensor(g.goals), g.epsilon, kind, reach, g.corridor, g.half_width)
            (gr,) = torch.autograd.grad(v.sum(), yy)
        return v.detach().numpy(), gr.numpy()

    return value_grad


#: goal term name -> ``(y [N,T,2] float32, goal) -> (value [N], d value / dy [N,T,2])``
GOAL_GRADIENTS_NP: dict[str, Callable[[np.ndarray, GoalNP], tuple[np.ndarray, np.ndarray]]] = {
    "lane": lane_value_grad_np,
    "route": route_value_grad_np,
    "points": points_value_grad_np,
}


def register_goal_gradient_np(kind: str, fn: Callable[[np.ndarray, GoalNP], tuple[np.ndarray, np.ndarray]]) -> None:
    """Give goal term ``kind`` a closed-form value-and-gradient for the NumPy fast path."""
    GOAL_GRADIENTS_NP[kind] = fn


# ----------------------------------------------------------------------------- Adam


class _AdamNP:
    """``torch.optim.Adam`` (betas 0.9, 0.999, eps 1e-8, no weight decay) on one float32
    array, in place, with the single-tensor implementation's arithmetic."""

    def __init__(self, p: np.ndarray, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
        self.lr, (self.b1, self.b2), self.eps = float(lr), betas, eps
        self.m = np.zeros_like(p)
        self.v = np.zeros_like(p)
        self.t1 = np.empty_like(p)
        self.t2 = np.empty_like(p)
        self.step = 0

    def ascend(self, p: np.ndarray, grad: np.ndarray) -> None:
        """One step UP ``grad`` (Adam on -s, the sign folded into the update)."""
        self.step += 1
        b1, b2, m, v, t1, t2 = self.b1, self.b2, self.m, self.v, self.t1, self.t2
        np.subtract(grad, m, out=t1)  # m.lerp_(grad, 1 - b1) = m + (1 - b1)(grad - m)
        t1 *= _F32(1 - b1)
        m += t1
        v *= _F32(b2)
        np.multiply(grad, grad, out=t1)
        t1 *= _F32(1 - b2)
        v += t1
        bc1 = 1 - b1**self.step
        bc2 = 1 - b2**self.step
        np.sqrt(v, out=t2)
        t2 /= _F32(bc2**0.5)
        t2 += _F32(self.eps)
        np.divide(m, t2, out=t1)
        t1 *= _F32(self.lr / bc1)
        p += t1


# ----------------------------------------------------------------------------- the loop


def decision_arrays(planner: Any, y0: torch.Tensor, goals: Any, steps: int | None) -> tuple[int, float, np.ndarray, "np.ndarray | None"]:
    """What the NumPy and the numba loops start a decision from: the Adam steps, the
    goal weight, the initial plans as a float32 copy ``[N, T, 2]`` and the goals
    ``[G, 2]`` (None when the goal term is off: no goals, or weight 0)."""
    steps = planner.steps if steps is None else int(steps)
    w_goal = float(planner.goal_weight)
    y = y0.detach().cpu().numpy().astype(_F32, copy=True)
    gt = None
    if goals is not None and w_goal != 0.0:
        gt = np.asarray(goals, dtype=_F32).reshape(-1, 2)
        if gt.shape[0] == 0:
            gt = None
    return steps, w_goal, y, gt


def optimise_numpy(
    planner: Any,
    model: Any,
    ctx: Any,
    y0: torch.Tensor,
    goals: Any,
    op: Operator,
    epsilon: float,
    steps: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict]:
    """``GradientPlanner.optimise`` in NumPy (same arguments, same returns, torch tensors
    out): ``(best_y [N,T,2], best_loglik [K,N], best_score [N], info)``."""
    steps, w_goal, y, gt = decision_arrays(planner, y0, goals, steps)
    use_goal = gt is not None
    if use_goal:
        kind = planner.goal
        value_grad = GOAL_GRADIENTS_NP.get(kind) or autograd_goal_grad_np(kind)
        reach = planner_reach(planner, kind)
        goal = GoalNP(gt, epsilon, reach, getattr(planner, "_corridor", None), getattr(planner, "half_width", None))
    N = y.shape[0]
    with _OneBlasThread(), np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        dec = NumpyDecoder(model, ctx, N)
        adam = _AdamNP(y, planner.lr)
        best_y = y.copy()
        best_s = np.full(N, -np.inf, _F32)
        best_ll = None
        trace: list[float] = []
        s_init = s_last = None
        for i in range(steps + 1):
            last = i == steps
            ll = dec.forward(y)  # [K, N]
            s, g_op = operator_value_grad_np(op, ll)
            if use_goal:
                gv, gg = value_grad(y, goal)
                s = s + _F32(w_goal) * gv
            sd = np.where(np.isnan(s), _F32(-np.inf), s).astype(_F32, copy=False)
            if best_ll is None:
                best_ll = ll.copy()
                s_init = sd.copy()
            better = sd > best_s  # keep the best iterate of every restart
            if better.any():
                best_s = np.where(better, sd, best_s)
                best_y[better] = y[better]
                best_ll[:, better] = ll[:, better]
            trace.append(float(sd.max()))
            if last:
                s_last = sd
                break
            grad = dec.grad_y(g_op)
            if use_goal:
                grad += _F32(w_goal) * gg
            if not np.isfinite(grad).all():
                np.nan_to_num(grad, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
            adam.ascend(y, grad)
    info = {"steps": steps, "objective_init": s_init, "objective_last": s_last, "objective_trace": trace, "fast": True, "backend": "numpy"}
    dev = y0.device
    return torch.from_numpy(best_y).to(dev), torch.from_numpy(best_ll).to(dev), torch.from_numpy(best_s).to(dev), info
