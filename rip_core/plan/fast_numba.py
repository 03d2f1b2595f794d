"""The gradient planner's Adam loop compiled with numba: the whole loop of a decision in
ONE compiled call, float32, no Python and no torch op inside it.

The torch loop (``rip_core.plan.planners._adam_loop`` with ``fast.ClosedFormAscent``)
runs the same iterations as thousands of small torch calls a decision, and the call
overhead is most of its cost, not the arithmetic. Here the loop is machine code
(``numba.njit``, cached on disk): one call per decision (``_decide``) runs every
iteration,

- the fused ensemble decoder's forward, member by member and step by step: a step's
  ``[h_i; s_i] -> [mu head, scale head, -r, -z, W_hn h + b_hn]`` product is a small gemm
  (``_gemm``: 5 plans x 16 or 8 output columns held in AVX registers over the whole
  sum, a micro-kernel emitted as LLVM IR by ``_make_block``, since LLVM's loop
  vectoriser keeps the accumulators in memory), then the gates in a few passes a plan
  (sigmoid and tanh through ``_expf``, a Cephes-style float32 exp that vectorises,
  instead of libm's scalar one), and the Gaussian terms (softplus, log sigma through
  ``_logf``) in one vectorised pass a plan;
- its backward in the plans only, one gemm a step against the transposed weights;
- the operator's gradient in closed form (every operator: the formulas of
  ``fast.operator_value_grad``);
- the goal term's value and gradient in closed form (every goal likelihood, ``route``,
  ``lane``, ``points``: the formulas of ``fast.GOAL_GRADIENTS``);
- Adam (``torch.optim.Adam``'s single-tensor arithmetic) and the best-iterate rule.

The kernels take their inputs grouped: ``DecoderArrays`` (the decision's decoder),
``OperatorArgs``, ``GoalArgs`` and ``Best`` (what a decision fills). Beside the loop:
``sample_numba``, the restarts' ancestral sampling (the same torch normals, so the same
plans as the torch sampler), and ``goal_values_numba``, the step record's goal term of
the final candidates.

Same iterates as the reference up to float rounding (FMA contraction is the only
fast-math flag; exp, tanh and the sums round differently from torch's):
tests/test_fastpath.py checks that it chooses the same plans as the autograd path on
recorded Town scenes for every operator and goal term. The weight layouts are cached
per model and rebuilt when a density parameter changes. It is the gradient planner's
default where numba imports and the CPU has AVX2 and FMA (``planners.planner_loop``);
this module needs numba (``import`` fails without it). The first decision of a process
with an empty compilation cache compiles the kernels; later processes load them from
the cache (benchmarks/bench_planning.py times both).
"""

from __future__ import annotations

import math
import weakref
from collections import namedtuple
from typing import Any

import numpy as np
import torch
from llvmlite import ir as _ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from .aggregate import Operator, planner_reach

__all__ = ["optimise_numba", "sample_numba", "goal_values_numba", "NumbaDecoder", "numba_weights", "OPERATOR_CODES", "GOAL_CODES",
           "DecoderArrays", "OperatorArgs", "GoalArgs", "Best"]

_F32 = np.float32
_LOG_2PI = math.log(2.0 * math.pi)
#: FMA contraction only: no reassociation, no finite-math assumptions (NaN and inf
#: behave as in plain float arithmetic, the sums keep their written order); IEEE
#: division (numba's default Python error model checks every division for zero, and
#: that branch stops LLVM from vectorising any loop with a division in it)
_JIT = dict(cache=True, nogil=True, fastmath={"contract"}, error_model="numpy")

#: operator name -> the kernels' code (every one of ``aggregate.OPERATOR_NAMES``)
OPERATOR_CODES = {"single": 0, "bcm": 1, "ma": 2, "wcm": 3, "cvar": 4, "mean_var": 5}
#: goal likelihood -> the kernels' code (every one of ``rip_core.names.GOAL_LIKELIHOODS``; 0: no goal term)
GOAL_CODES = {"route": 1, "lane": 2, "points": 3}

# What the kernels take, grouped (numba passes namedtuples of arrays and scalars as they are):

#: one decision's decoder (``_layouts``): ``ps`` plan scale [m], ``min_scale`` (the std
#: floor), ``const`` (the density's constant), the step gemm ``WF [K, CP, RFP]`` and its
#: bias ``BF [K, RFP]`` (the context's part folded in), its transpose ``WB [K, RFP, CPB]``,
#: the n input projection's position columns ``WN [K, D, H]`` and the context's part of
#: it ``GN [K, H]``, the initial state ``H0 [K, H]``
DecoderArrays = namedtuple("DecoderArrays", "ps min_scale const WF BF WB WN GN H0")
#: the operator (``_operator_args``): its code, ``member`` (single), ``m`` (cvar: the
#: members averaged), ``lam`` (mean_var)
OperatorArgs = namedtuple("OperatorArgs", "code member m lam")
#: the goal term (``_goal_constants``): its code (0: none), the weight w_G, ``gf`` float64
#: ``[eps, reach, const / target, half width, far x, far y]`` and the arrays of its kind
#: (``GL`` the points; ``LA``, ``LAB`` the segments; ``PW``, ``PB``, ``TAB`` the lane's
#: projection and table; dummies where the kind has none)
GoalArgs = namedtuple("GoalArgs", "code weight gf GL LA LAB PW PB TAB")
#: what a decision fills: each restart's best iterate ``y [N, T, D]``, its log q
#: ``ll [K, N]`` and score ``s [N]``, the first and last iterates' scores, and the
#: per-iterate max ``trace [steps + 1]``
Best = namedtuple("Best", "y ll s s_init s_last trace")

# float32 constants (a Python float would promote the arithmetic to float64)
_ZERO, _ONE, _HALF, _TWO = _F32(0.0), _F32(1.0), _F32(0.5), _F32(2.0)
_LOG2E, _C1, _C2 = _F32(1.44269504088896341), _F32(0.693359375), _F32(-2.12194440e-4)
_E0, _E1, _E2, _E3, _E4, _E5 = (_F32(v) for v in (1.9875691500e-4, 1.3981999507e-3, 8.3334519073e-3, 4.1665795894e-2, 1.6666665459e-1, 5.0000001201e-1))
_EXP_HI, _EXP_LO = _F32(88.0), _F32(-87.0)
_T0, _T1, _T2, _T3, _T4 = (_F32(v) for v in (-5.70498872745e-3, 2.06390887954e-2, -5.37397155531e-2, 1.33314422036e-1, -3.33332819422e-1))
_TANH_SMALL = _F32(0.625)
_SQRTHF = _F32(0.707106781186547524)
_L0, _L1, _L2, _L3, _L4, _L5, _L6, _L7, _L8 = (_F32(v) for v in (7.0376836292e-2, -1.1514610310e-1, 1.1676998740e-1, -1.2420140846e-1, 1.4249322787e-1, -1.6668057665e-1, 2.0000714765e-1, -2.4999993993e-1, 3.3333331174e-1))
_SOFTPLUS_T = _F32(20.0)


# ----------------------------------------------------------------------------- elementwise


@intrinsic
def _i2f(typingctx, x):
    """The float32 with the bits of int32 ``x`` (a bitcast: vectorises, unlike ldexp)."""
    sig = types.float32(types.int32)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], _ir.FloatType())

    return sig, codegen


@intrinsic
def _f2i(typingctx, x):
    """The int32 with the bits of float32 ``x`` (a bitcast)."""
    sig = types.int32(types.float32)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], _ir.IntType(32))

    return sig, codegen


@njit(inline="always", **_JIT)
def _logf(x):
    """log x in float32 for normal x > 0 (Cephes logf: |rel. error| < 2e-7; vectorises)."""
    bits = _f2i(x)
    e = (bits >> np.int32(23)) - np.int32(126)
    m = _i2f((bits & np.int32(0x007FFFFF)) | np.int32(0x3F000000))  # x = m 2^e, m in [0.5, 1)
    if m < _SQRTHF:
        e = e - np.int32(1)
        m = m + m - _ONE
    else:
        m = m - _ONE
    ef = np.float32(e)
    z = m * m
    p = _L0
    p = p * m + _L1
    p = p * m + _L2
    p = p * m + _L3
    p = p * m + _L4
    p = p * m + _L5
    p = p * m + _L6
    p = p * m + _L7
    p = p * m + _L8
    y = p * m * z + ef * _C2 - _HALF * z
    return m + y + ef * _C1


@njit(inline="always", **_JIT)
def _expf(x):
    """e^x in float32 (Cephes expf: |rel. error| < 2e-7; clamped to [-87, 88])."""
    x = min(max(x, _EXP_LO), _EXP_HI)
    n = np.floor(x * _LOG2E + _HALF)
    r = x - n * _C1
    r = r - n * _C2
    p = _E0
    p = p * r + _E1
    p = p * r + _E2
    p = p * r + _E3
    p = p * r + _E4
    p = p * r + _E5
    p = p * (r * r) + r + _ONE
    return p * _i2f((np.int32(n) + np.int32(127)) << np.int32(23))


@njit(inline="always", **_JIT)
def _tanhf(x):
    """tanh in float32 (Cephes tanhf: a polynomial below |x| = 0.625, else 1 - 2 / (e^2|x| + 1))."""
    ax = abs(x)
    z = x * x
    p = _T0
    p = p * z + _T1
    p = p * z + _T2
    p = p * z + _T3
    p = p * z + _T4
    small = p * z * x + x
    big = _ONE - _TWO / (_expf(ax + ax) + _ONE)
    if x < _ZERO:
        big = -big
    return small if ax < _TANH_SMALL else big


# ----------------------------------------------------------------------------- gemm


def _make_block(ROWS: int, VECS: int):
    """An intrinsic ``block(O, W, A, B, n, jb, C)``: ``O[n:n+ROWS, jb:jb+8 VECS] =
    B[jb:...] + sum_{c < C} A[n:n+ROWS, c] W[c, jb:...]`` with the ROWS x VECS
    accumulators held in AVX registers over the whole sum (``<8 x float>`` and
    ``llvm.fma``: the register blocking LLVM's loop vectoriser does not find for the
    loop form; the sum runs over c in order, as ``_gemm``'s loop form). No bounds checks:
    the caller keeps the block inside the arrays (2-D, C-contiguous, float32)."""

    @intrinsic
    def block(typingctx, O, W, A, B, n, jb, C):
        for a in (O, W, A):
            if not (isinstance(a, types.Array) and a.ndim == 2 and a.layout == "C" and a.dtype == types.float32):
                raise TypeError(f"the gemm block needs 2-D C-contiguous float32 arrays, got {a}")
        if not (isinstance(B, types.Array) and B.ndim == 1 and B.layout == "C" and B.dtype == types.float32):
            raise TypeError(f"the gemm block needs a 1-D C-contiguous float32 bias, got {B}")
        sig = types.void(O, W, A, B, n, jb, C)
        def codegen(context, builder, signature, args):
            Ov, Wv, Av, Bv, nv, jbv, Cv = args
            Ot, Wt, At, Bt = signature.args[:4]
            oa = context.make_array(Ot)(context, builder, Ov)
            wa = context.make_array(Wt)(context, builder, Wv)
            aa = context.make_array(At)(context, builder, Av)
            ba = context.make_array(Bt)(context, builder, Bv)
            i64 = _ir.IntType(64)
            f32 = _ir.FloatType()
            vt = _ir.VectorType(f32, 8)
            vp = vt.as_pointer()
            four = _ir.Constant(i64, 4)
            def row_stride(arr):  # elements
                st = cgutils.unpack_tuple(builder, arr.strides)
                return builder.sdiv(st[0], four)
            ldo, ldw, lda = row_stride(oa), row_stride(wa), row_stride(aa)
            nv = builder.sext(nv, i64) if nv.type.width < 64 else nv
            jbv = builder.sext(jbv, i64) if jbv.type.width < 64 else jbv
            Cv = builder.sext(Cv, i64) if Cv.type.width < 64 else Cv
            fma = cgutils.get_or_insert_function(builder.module, _ir.FunctionType(vt, [vt, vt, vt]), "llvm.fma.v8f32")
            bptr = builder.gep(ba.data, [jbv])
            init = [builder.load(builder.bitcast(builder.gep(bptr, [_ir.Constant(i64, 8 * v)]), vp), align=4) for v in range(VECS)]
            a_rows = [builder.gep(aa.data, [builder.mul(builder.add(nv, _ir.Constant(i64, r)), lda)]) for r in range(ROWS)]
            wbase = builder.gep(wa.data, [jbv])
            pre = builder.block
            fn = builder.function
            hdr = fn.append_basic_block("blk_hdr"); body = fn.append_basic_block("blk_body"); done = fn.append_basic_block("blk_done")
            builder.branch(hdr)
            builder.position_at_end(hdr)
            cphi = builder.phi(i64)
            cphi.add_incoming(_ir.Constant(i64, 0), pre)
            acc = [[builder.phi(vt) for v in range(VECS)] for r in range(ROWS)]
            for r in range(ROWS):
                for v in range(VECS):
                    acc[r][v].add_incoming(init[v], pre)
            builder.cbranch(builder.icmp_signed("<", cphi, Cv), body, done)
            builder.position_at_end(body)
            wrow = builder.gep(wbase, [builder.mul(cphi, ldw)])
            ws = [builder.load(builder.bitcast(builder.gep(wrow, [_ir.Constant(i64, 8 * v)]), vp), align=4) for v in range(VECS)]
            undef = _ir.Constant(vt, _ir.Undefined)
            zmask = _ir.Constant(_ir.VectorType(_ir.IntType(32), 8), [0] * 8)
            new = []
            for r in range(ROWS):
                a = builder.load(builder.gep(a_rows[r], [cphi]))
                splat = builder.shuffle_vector(builder.insert_element(undef, a, _ir.Constant(_ir.IntType(32), 0)), undef, zmask)
                new.append([builder.call(fma, [splat, ws[v], acc[r][v]]) for v in range(VECS)])
            cn = builder.add(cphi, _ir.Constant(i64, 1))
            endb = builder.block
            cphi.add_incoming(cn, endb)
            for r in range(ROWS):
                for v in range(VECS):
                    acc[r][v].add_incoming(new[r][v], endb)
            builder.branch(hdr)
            builder.position_at_end(done)
            for r in range(ROWS):
                orow = builder.gep(oa.data, [builder.add(builder.mul(builder.add(nv, _ir.Constant(i64, r)), ldo), jbv)])
                for v in range(VECS):
                    builder.store(acc[r][v], builder.bitcast(builder.gep(orow, [_ir.Constant(i64, 8 * v)]), vp), align=4)
            return context.get_dummy_value()
        return sig, codegen

    return block


_block5x16 = _make_block(5, 2)
_block5x8 = _make_block(5, 1)


@njit(**_JIT)
def _gemm(A, W, B, O, C, R):
    """``O[n, :R] = B[:R] + sum_{c < C} A[n, c] W[c, :R]`` for every row n of A: 5 plans
    at a time in register blocks of 16 and 8 output columns (``_make_block``: R a
    multiple of 8), the last rows in the loop form (1 plan, 4 input rows a pass, the
    output row contiguous, C a multiple of 4: the inner loop vectorises)."""
    N = A.shape[0]
    n = 0
    while n + 4 < N:
        jb = 0
        while jb + 16 <= R:
            _block5x16(O, W, A, B, n, jb, C)
            jb += 16
        while jb + 8 <= R:
            _block5x8(O, W, A, B, n, jb, C)
            jb += 8
        for r in range(n, n + 5):  # columns past the last multiple of 8 (none in the planner's layouts)
            for j in range(jb, R):
                acc = B[j]
                for c in range(C):
                    acc += A[r, c] * W[c, j]
                O[r, j] = acc
        n += 5
    while n < N:
        o0 = O[n]
        for j in range(R):
            o0[j] = B[j]
        for c in range(0, C, 4):
            a00, a01, a02, a03 = A[n, c], A[n, c + 1], A[n, c + 2], A[n, c + 3]
            w0, w1, w2, w3 = W[c], W[c + 1], W[c + 2], W[c + 3]
            for j in range(R):
                o0[j] = o0[j] + a00 * w0[j] + a01 * w1[j] + a02 * w2[j] + a03 * w3[j]
        n += 1


# ----------------------------------------------------------------------------- the decoder


@njit(**_JIT)
def _dot8(a, b, n):
    """sum_j a[j] b[j], j < n, in 8 interleaved partial sums (vectorises; the order of
    the sum is this one, not a BLAS's)."""
    p0 = p1 = p2 = p3 = p4 = p5 = p6 = p7 = _ZERO
    j = 0
    while j + 7 < n:
        p0 += a[j] * b[j]
        p1 += a[j + 1] * b[j + 1]
        p2 += a[j + 2] * b[j + 2]
        p3 += a[j + 3] * b[j + 3]
        p4 += a[j + 4] * b[j + 4]
        p5 += a[j + 5] * b[j + 5]
        p6 += a[j + 6] * b[j + 6]
        p7 += a[j + 7] * b[j + 7]
        j += 8
    while j < n:
        p0 += a[j] * b[j]
        j += 1
    return ((p0 + p1) + (p2 + p3)) + ((p4 + p5) + (p6 + p7))


@njit(**_JIT)
def _gates(x, hin, hout, ns, wn0, wn1, gn, H, hd):
    """One GRU step's gates for one plan (torch.nn.GRU order r, z, n), in passes of few
    arrays each (so LLVM's alias checks stay few and every pass vectorises):
    ``x`` the gemm outputs (the r, z rows negated; r and z written back), ``hin`` =
    [h_i; s_i], ``hout`` <- h_{i+1}, ``ns`` <- n_i."""
    rz = x[hd : hd + 2 * H]
    for j in range(2 * H):  # sigmoid(-x) = 1 / (1 + e^x)
        rz[j] = _ONE / (_ONE + _expf(rz[j]))
    r, z, ghn = x[hd : hd + H], x[hd + H : hd + 2 * H], x[hd + 2 * H : hd + 3 * H]
    s0, s1 = hin[H], hin[H + 1]
    for j in range(H):
        ns[j] = _tanhf(gn[j] + s0 * wn0[j] + s1 * wn1[j] + r[j] * ghn[j])
    for j in range(H):  # (1 - z) n + z h
        hout[j] = ns[j] + z[j] * (hin[j] - ns[j])


@njit(**_JIT)
def _gate_grads(x, hin, ns, dh, dg, dgin, H, hd):
    """d ll / d (the gemm outputs) ``dg`` and d ll / d (n input) ``dgin`` of one step
    and plan from d ll / d h_{i+1} ``dh`` (the gemm's r, z rows are negated)."""
    r, z, ghn = x[hd : hd + H], x[hd + H : hd + 2 * H], x[hd + 2 * H : hd + 3 * H]
    for j in range(H):  # (1 - z)(1 - n^2): d h_{i+1} / d (n pre-activation)
        dgin[j] = (_ONE - z[j]) * (_ONE - ns[j] * ns[j]) * dh[j]
    g_r, g_z, g_n = dg[hd : hd + H], dg[hd + H : hd + 2 * H], dg[hd + 2 * H : hd + 3 * H]
    for j in range(H):  # d / d (W_hn h + b_hn)
        g_n[j] = dgin[j] * r[j]
    for j in range(H):  # d / d (-r pre-activation)
        g_r[j] = (r[j] - _ONE) * ghn[j] * g_n[j]
    for j in range(H):  # d / d (-z pre-activation)
        g_z[j] = (z[j] * z[j] - z[j]) * (hin[j] - ns[j]) * dh[j]




@njit(**_JIT)
def _buffers(K, N, T, H, D, CP, RFP, CPB):
    """The decision's work arrays (zeroed: the padding columns must stay 0)."""
    INP = np.zeros((K, T + 1, N, CP), np.float32)  # [h_i; s_i; 0 pad], i = 0..T
    X = np.zeros((K, T, N, RFP), np.float32)  # gemm outputs of step i, then [heads, r, z, ghn]
    NS = np.zeros((K, T, N, H), np.float32)  # n_i
    HT = np.zeros((K, N, 2 * D), np.float32)  # heads of h_T
    Z = np.zeros((K, N, T, D), np.float32)  # (s_t - mu_t) / sigma_t
    SIG = np.zeros((K, N, T, D), np.float32)  # sigma_t
    SG = np.zeros((K, N, T, D), np.float32)  # softplus'(raw_t)
    SS = np.zeros((N, T + 1, D), np.float32)  # s_0 = 0, s_1 .. s_T
    DG = np.zeros((N, RFP), np.float32)  # d ll / d (gemm outputs) of one step
    DGIN = np.zeros((N, H), np.float32)  # d ll / d (n input projection) of one step
    DIN = np.zeros((N, CPB), np.float32)  # d ll / d [h_i; s_i]
    DHD = np.zeros((N, T, 2 * D), np.float32)  # d ll / d (delta, raw) of h_1 .. h_T
    DH = np.zeros((N, H), np.float32)  # d ll / d h_{i+1}
    DS = np.zeros((N, T + 1, D), np.float32)  # d ll / d s_t, summed over members
    ZB = np.zeros(CPB, np.float32)  # a zero bias
    return INP, X, NS, HT, Z, SIG, SG, SS, DG, DGIN, DIN, DHD, DH, DS, ZB


@njit(**_JIT)
def _forward(y, dec, bufs, ll):
    """log q_k(y|x) of ``y [N, T, D]`` under every member (``dec``: ``DecoderArrays``) ->
    ``ll [K, N]`` (float32), keeping what the backward reads in ``bufs`` (``_buffers``)."""
    ps, min_scale, const, WF, BF, WT, WN, GN, H0 = dec.ps, dec.min_scale, dec.const, dec.WF, dec.BF, dec.WB, dec.WN, dec.GN, dec.H0
    INP, X, NS, HT, Z, SIG, SG, SS = bufs[0], bufs[1], bufs[2], bufs[3], bufs[4], bufs[5], bufs[6], bufs[7]
    K, CP, RFP = WF.shape
    N, T, D = y.shape
    H = H0.shape[1]
    hd = 2 * D
    TERM = np.empty(T * D, np.float32)  # log sigma + z^2 / 2 of one plan's steps
    for n in range(N):
        for t in range(T):
            for d in range(D):
                SS[n, t + 1, d] = y[n, t, d] / ps
    for k in range(K):
        Wk, Bk, WNk, GNk = WF[k], BF[k], WN[k], GN[k]
        for n in range(N):
            for j in range(H):
                INP[k, 0, n, j] = H0[k, j]
            for i in range(1, T + 1):
                for d in range(D):
                    INP[k, i, n, H + d] = SS[n, i, d]
        # step 0 reads h_0 and s_0 = 0 only: the same for every plan, so plan 0's is
        # computed and copied (the same arithmetic, 1/T of the forward saved)
        _gemm(INP[k, 0, :1], Wk, Bk, X[k, 0, :1], CP, RFP)
        _gates(X[k, 0, 0], INP[k, 0, 0], INP[k, 1, 0], NS[k, 0, 0], WNk[0], WNk[1], GNk, H, hd)
        for n in range(1, N):
            X[k, 0, n] = X[k, 0, 0]
            NS[k, 0, n] = NS[k, 0, 0]
            INP[k, 1, n, :H] = INP[k, 1, 0, :H]
        for i in range(1, T):
            Xi = X[k, i]
            _gemm(INP[k, i], Wk, Bk, Xi, CP, RFP)  # (the padding columns come out 0)
            for n in range(N):
                _gates(Xi[n], INP[k, i, n], INP[k, i + 1, n], NS[k, i, n], WNk[0], WNk[1], GNk, H, hd)
        for n in range(N):  # heads of h_T
            hT = INP[k, T, n]
            for e in range(hd):
                HT[k, n, e] = Bk[e] + _dot8(hT, WT[k, e], H)
        for n in range(N):
            zk, sk, gk = Z[k, n], SIG[k, n], SG[k, n]
            for t in range(T):  # the Gaussian of step t + 1 reads the heads of h_{t+1}
                heads = X[k, t + 1, n] if t + 1 < T else HT[k, n]
                for d in range(D):  # gathered: raw scale -> SG, the residual of the mean -> Z
                    gk[t, d] = heads[D + d]
                    zk[t, d] = SS[n, t + 1, d] - (SS[n, t, d] + heads[d])
            zf, sf, gf = zk.reshape(-1), sk.reshape(-1), gk.reshape(-1)
            for j in range(T * D):  # one vectorised pass: softplus, its slope, log sigma
                raw = gf[j]
                e = _expf(raw)
                u = _ONE + e
                lu = _logf(u)
                sp = e if u == _ONE else lu * (e / (u - _ONE))  # log1p(e), accurate for small e
                big = raw > _SOFTPLUS_T  # torch's softplus threshold
                sigma = (raw if big else sp) + min_scale
                z = zf[j] / sigma
                zf[j] = z
                sf[j] = sigma
                gf[j] = _ONE if big else e / u
                TERM[j] = _logf(sigma) + _HALF * z * z
            nll = 0.0
            for j in range(T * D):  # (a sum in its written order: not vectorised, kept apart)
                nll += TERM[j]
            ll[k, n] = np.float32(const - nll)


@njit(**_JIT)
def _backward(G, dec, bufs, GY):
    """``GY [N, T, D]`` = d(sum_k,n G[k, n] ll[k, n]) / dy at the last forward's y (``bufs``)."""
    ps, WB, WN = dec.ps, dec.WB, dec.WN
    INP, X, NS, Z, SIG, SG = bufs[0], bufs[1], bufs[2], bufs[4], bufs[5], bufs[6]
    DG, DGIN, DIN, DHD, DH, DS, ZB = bufs[8], bufs[9], bufs[10], bufs[11], bufs[12], bufs[13], bufs[14]
    K, T, N, RFP = X.shape
    D = Z.shape[3]
    H = NS.shape[3]
    hd = 2 * D
    RF = hd + 3 * H
    RF4 = -(-RF // 4) * 4  # gemm rows (the padding rows of WB and DG are 0)
    CPB = WB.shape[2]
    DS[:] = 0.0
    for k in range(K):
        WBk, WNk = WB[k], WN[k]
        for n in range(N):
            g = G[k, n]
            for t in range(T):
                for d in range(D):
                    rs = g / SIG[k, n, t, d]
                    z = Z[k, n, t, d]
                    dmu = z * rs  # d ll / d mu_t
                    DHD[n, t, d] = dmu
                    DHD[n, t, D + d] = (z * dmu - rs) * SG[k, n, t, d]  # d ll / d raw_t
                    DS[n, t + 1, d] -= dmu  # z_t = (s_t - mu_t) / sigma_t
                    DS[n, t, d] += dmu  # mu_t = s_{t-1} + delta_t
            dh = DH[n]  # d ll / d h_T through its heads
            for j in range(H):
                dh[j] = 0.0
            for e in range(hd):
                v = DHD[n, T - 1, e]
                w = WBk[e]
                for j in range(H):
                    dh[j] = dh[j] + v * w[j]  # (vectorises: one array written)
        for i in range(T - 1, 0, -1):  # step 0's gradients reach only h_0 and s_0: constants
            for n in range(N):
                dg = DG[n]
                for e in range(hd):
                    dg[e] = DHD[n, i - 1, e]  # the heads of h_i: the Gaussian of step i
                _gate_grads(X[k, i, n], INP[k, i, n], NS[k, i, n], DH[n], dg, DGIN[n], H, hd)
            _gemm(DG, WBk, ZB, DIN, RF4, CPB)  # d [h_i; s_i] = W^T d (gemm outputs)
            for n in range(N):
                z, dh, din, dgin = X[k, i, n, hd + H : hd + 2 * H], DH[n], DIN[n], DGIN[n]
                for d in range(D):  # s_i through the n input projection
                    DS[n, i, d] += din[H + d] + _dot8(dgin, WNk[d], H)
                for j in range(H):  # h_{i+1} = z h_i + (1 - z) n
                    dh[j] = dh[j] * z[j] + din[j]
    for n in range(N):
        for t in range(T):
            for d in range(D):
                GY[n, t, d] = DS[n, t + 1, d] / ps


# ----------------------------------------------------------------------------- operators


@njit(**_JIT)
def _operator(op, ll, s, gop):
    """``s [N] = op(ll)``, ``gop [K, N] = d op / d ll`` (ties share the gradient evenly);
    ``op``: ``OperatorArgs``."""
    code, member, m, lam = op.code, op.member, op.m, op.lam
    K, N = ll.shape
    for n in range(N):
        if code == 0:  # single
            for k in range(K):
                gop[k, n] = 0.0
            gop[member, n] = 1.0
            s[n] = ll[member, n]
        elif code == 1 or code == 3:  # bcm, wcm
            ext = ll[0, n]
            bad = False
            for k in range(K):
                v = ll[k, n]
                if v != v:
                    bad = True
                elif (code == 3 and v < ext) or (code == 1 and v > ext):
                    ext = v
            if bad:
                ext = np.float32(np.nan)
            cnt = 0
            for k in range(K):
                if ll[k, n] == ext:
                    cnt += 1
            for k in range(K):
                gop[k, n] = np.float32(1.0 / cnt) if (cnt > 0 and ll[k, n] == ext) else (0.0 if cnt > 0 else np.nan)
            s[n] = ext
        elif code == 2:  # ma
            acc = 0.0
            for k in range(K):
                acc += ll[k, n]
                gop[k, n] = np.float32(1.0 / K)
            s[n] = np.float32(acc / K)
        elif code == 4:  # cvar: the m lowest members (stable ranks)
            acc = 0.0
            for k in range(K):
                v = ll[k, n]
                rank = 0
                for q in range(K):
                    u = ll[q, n]
                    if u < v or (u == v and q < k):
                        rank += 1
                if rank < m:
                    gop[k, n] = np.float32(1.0 / m)
                    acc += v
                else:
                    gop[k, n] = 0.0
            s[n] = np.float32(acc / m)
        else:  # mean_var: mean - lam * population variance
            acc = 0.0
            for k in range(K):
                acc += ll[k, n]
            mean = acc / K
            var = 0.0
            for k in range(K):
                dv = ll[k, n] - mean
                var += dv * dv
                gop[k, n] = np.float32(1.0 / K - 2.0 * lam / K * dv)
            s[n] = np.float32(mean - lam * var / K)


# ----------------------------------------------------------------------------- goal terms


@njit(**_JIT)
def _route(y, LA, LAB, INV, far, const, eps, reach, gv, gg):
    """``aggregate.route_loglik`` and its gradient (``fast.route_value_grad``'s closed
    form: -e / eps^2 for the offset e of each point from its nearest segment)."""
    N, T, _ = y.shape
    S = LA.shape[1]
    k_e = -1.0 / (eps * eps)
    for n in range(N):
        acc = 0.0
        for t in range(T):
            px, py = float(y[n, t, 0]), float(y[n, t, 1])
            best, bx, by = np.inf, 0.0, 0.0
            for s in range(S):
                abx, aby = float(LAB[0, s]), float(LAB[1, s])
                apx, apy = px - LA[0, s], py - LA[1, s]
                h = min(max((apx * abx + apy * aby) * INV[s], 0.0), 1.0)
                ex, ey = apx - h * abx, apy - h * aby
                d2 = ex * ex + ey * ey
                if d2 < best:  # the first nearest segment, as argmin
                    best, bx, by = d2, ex, ey
            acc += best
            gg[n, t, 0] = k_e * bx
            gg[n, t, 1] = k_e * by
        v = const + 0.5 * k_e * acc
        if reach > 0:
            r2 = reach * reach
            dx, dy = y[n, T - 1, 0] - far[0], y[n, T - 1, 1] - far[1]
            v -= 0.5 * (dx * dx + dy * dy) / r2
            gg[n, T - 1, 0] -= dx / r2
            gg[n, T - 1, 1] -= dy / r2
        gv[n] = v


@njit(**_JIT)
def _lane(y, LA, LAB, PW, PB, TAB, target, eps, hw, reach, D2, gv, gg):
    """``corridor.lane_loglik`` and its gradient (``corridor.lane_value_and_grad``'s
    closed form): the distance to every segment in one vectorised pass (``D2``), the
    nearest one, then its offset."""
    N, T, _ = y.shape
    S = LA.shape[1]
    ax, ay, abx, aby, pw0, pw1 = LA[0], LA[1], LAB[0], LAB[1], PW[0], PW[1]
    k_e = -1.0 / (eps * eps)
    for n in range(N):
        acc = 0.0
        for t in range(T):
            px, py = y[n, t, 0], y[n, t, 1]
            for s in range(S):
                h = min(max(px * pw0[s] + py * pw1[s] + PB[s], _ZERO), _ONE)
                ex = px - ax[s] - h * abx[s]
                ey = py - ay[s] - h * aby[s]
                D2[s] = ex * ex + ey * ey
            j = 0
            best = D2[0]
            for s in range(1, S):
                if D2[s] < best:
                    best, j = D2[s], s
            hr = px * pw0[j] + py * pw1[j] + PB[j]
            hc = min(max(hr, _ZERO), _ONE)
            ex = px - ax[j] - hc * abx[j]
            ey = py - ay[j] - hc * aby[j]
            dd = math.sqrt(best + 1e-12)
            over = max(dd - hw, 0.0)
            acc += over * over
            kk = over / dd * k_e  # -relu(d - h) / eps^2 / d
            gg[n, t, 0] = ex * kk
            gg[n, t, 1] = ey * kk
            if t == T - 1 and reach > 0:  # progress: the end point's segment
                short = max(target - (TAB[j, 0] + hc * TAB[j, 1]), 0.0)
                r2 = reach * reach
                acc += short * short * (eps * eps) / r2
                if hc == hr:  # 0 where the projection is clamped to a segment end
                    gg[n, t, 0] += short / r2 * TAB[j, 2]
                    gg[n, t, 1] += short / r2 * TAB[j, 3]
        gv[n] = 0.5 * k_e * acc


@njit(**_JIT)
def _points(y, GL, eps, gv, gg):
    """``aggregate.goal_loglik`` (uniform weights) and its gradient (softmax-weighted)."""
    N, T, _ = y.shape
    G = GL.shape[0]
    c0 = -math.log(2.0 * math.pi) - 2.0 * math.log(eps) - math.log(G)
    k_e = -1.0 / (eps * eps)
    zs = np.empty(G)
    for n in range(N):
        px, py = float(y[n, T - 1, 0]), float(y[n, T - 1, 1])
        zmax = -np.inf
        for i in range(G):
            dx, dy = px - GL[i, 0], py - GL[i, 1]
            zs[i] = 0.5 * k_e * (dx * dx + dy * dy) + c0
            zmax = max(zmax, zs[i])
        se, wx, wy = 0.0, 0.0, 0.0
        for i in range(G):
            w = math.exp(zs[i] - zmax)
            se += w
            wx += w * (px - GL[i, 0])
            wy += w * (py - GL[i, 1])
        gv[n] = zmax + math.log(se)
        for t in range(T):
            gg[n, t, 0] = 0.0
            gg[n, t, 1] = 0.0
        gg[n, T - 1, 0] = k_e * wx / se
        gg[n, T - 1, 1] = k_e * wy / se


@njit(**_JIT)
def _goal(goal, y, D2, gv, gg):
    """The goal term's value ``gv [N]`` and gradient ``gg [N, T, D]`` (``goal``: ``GoalArgs``;
    ``D2``: scratch of the segments' count)."""
    code, gf = goal.code, goal.gf
    eps, reach = gf[0], gf[1]
    if code == 1:
        _route(y, goal.LA, goal.LAB, goal.PB, gf[4:6], gf[2], eps, reach, gv, gg)
    elif code == 2:
        _lane(y, goal.LA, goal.LAB, goal.PW, goal.PB, goal.TAB, gf[2], eps, gf[3], reach, D2, gv, gg)
    elif code == 3:
        _points(y, goal.GL, eps, gv, gg)


# ----------------------------------------------------------------------------- Adam, best iterate


@njit(**_JIT)
def _adam(y, grad, m, v, step, lr, b1, b2, eps):
    """One ``torch.optim.Adam`` step UP ``grad`` (on -s: the sign folded into the update)."""
    bc1 = 1.0 - b1**step
    bc2 = 1.0 - b2**step
    size = np.float32(lr / bc1)
    sq = np.float32(bc2**0.5)
    w1, w2, e = np.float32(1.0 - b1), np.float32(b2), np.float32(eps)
    w3 = np.float32(1.0 - b2)
    yf, gf, mf, vf = y.reshape(-1), grad.reshape(-1), m.reshape(-1), v.reshape(-1)
    for j in range(yf.shape[0]):
        g = gf[j]
        if not (g - g == 0.0):  # nan or inf -> 0 (nan_to_num)
            g = _ZERO
        mj = mf[j] + w1 * (g - mf[j])  # m.lerp_(grad, 1 - b1)
        vj = vf[j] * w2 + w3 * (g * g)  # v.mul_(b2).addcmul_(grad, grad, 1 - b2)
        mf[j] = mj
        vf[j] = vj
        yf[j] = yf[j] + size * (mj / (np.sqrt(vj) / sq + e))


@njit(**_JIT)
def _best(y, ll, s, best_y, best_ll, best_s, first):
    """Keep each restart's best iterate (NaN scores count as -inf, in ``s`` too; the
    first iterate's priors stand for a restart that never scores) -> the max score."""
    N = s.shape[0]
    top = -np.inf
    for n in range(N):
        v = s[n]
        if v != v:
            s[n] = -np.inf
        v = s[n]
        if first:
            best_ll[:, n] = ll[:, n]
        if v > best_s[n]:
            best_s[n] = v
            best_y[n] = y[n]
            best_ll[:, n] = ll[:, n]
        top = max(top, v)
    return top


# ----------------------------------------------------------------------------- the loop


@njit(**_JIT)
def _decide(y, steps, lr, op, goal, dec, best):
    """The whole decision: ``steps`` Adam steps (rate ``lr``) on ``y [N, T, D]`` (in place),
    the objective (``op``: ``OperatorArgs``, ``goal``: ``GoalArgs``, through ``dec``:
    ``DecoderArrays``) at every iterate; each restart's best iterate into ``best``
    (``Best``).

    The restarts are independent (the operator and the goal term act plan by plan, Adam
    elementwise), so they run in chunks of ``CHUNK`` plans, every iteration of one chunk
    before the next: the work arrays stay the size of one chunk (in L2 here), and the
    cost is linear in N (one array for all N spills to memory at N ~ 100 and beyond).
    ``best.trace`` is the max over all plans of each iterate, as one pass over N gives it."""
    N, T, D = y.shape
    K, CP, RFP = dec.WF.shape
    H = dec.H0.shape[1]
    trace = best.trace
    trace[:] = -np.inf
    ctrace = np.empty(trace.shape[0], np.float64)
    full = _buffers(K, min(N, CHUNK), T, H, D, CP, RFP, dec.WB.shape[2])  # made once, reused by every full chunk
    rest = full if N % CHUNK == 0 else _buffers(K, N % CHUNK, T, H, D, CP, RFP, dec.WB.shape[2])  # the last, shorter chunk's
    for a in range(0, N, CHUNK):
        b = min(N, a + CHUNK)
        bll = np.empty((K, b - a), np.float32)
        bufs = full if b - a == min(N, CHUNK) else rest
        chunk = Best(best.y[a:b], bll, best.s[a:b], best.s_init[a:b], best.s_last[a:b], ctrace)
        _decide_chunk(y[a:b], steps, lr, op, goal, dec, chunk, bufs)
        best.ll[:, a:b] = bll
        for i in range(trace.shape[0]):
            trace[i] = max(trace[i], ctrace[i])


#: plans per chunk of ``_decide`` (two 5-plan gemm blocks)
CHUNK = 10


@njit(**_JIT)
def _decide_chunk(y, steps, lr, op, goal, dec, best, bufs):
    """``_decide`` on one chunk of plans (all arrays the chunk's, C-contiguous; ``bufs``
    the work arrays of ``_buffers`` for this chunk's size)."""
    K = dec.WF.shape[0]
    N, T, D = y.shape
    ll = np.empty((K, N), np.float32)
    s = np.empty(N, np.float32)
    gop = np.empty((K, N), np.float32)
    gv = np.zeros(N, np.float64)
    gg = np.zeros((N, T, D), np.float64)
    D2 = np.empty(goal.LA.shape[1], np.float32)
    grad = np.empty((N, T, D), np.float32)
    m1 = np.zeros((N, T, D), np.float32)
    v2 = np.zeros((N, T, D), np.float32)
    wg = np.float32(goal.weight)
    for i in range(steps + 1):
        _forward(y, dec, bufs, ll)
        _operator(op, ll, s, gop)
        if goal.code > 0:
            _goal(goal, y, D2, gv, gg)
            for n in range(N):
                s[n] = s[n] + wg * np.float32(gv[n])
        best.trace[i] = _best(y, ll, s, best.y, best.ll, best.s, i == 0)
        if i == 0:
            best.s_init[:] = s
        if i == steps:
            best.s_last[:] = s
            break
        _backward(gop, dec, bufs, grad)
        if goal.code > 0:
            for n in range(N):
                for t in range(T):
                    for d in range(D):
                        grad[n, t, d] = grad[n, t, d] + wg * np.float32(gg[n, t, d])
        _adam(y, grad, m1, v2, i + 1, lr, 0.9, 0.999, 1e-8)


# ----------------------------------------------------------------------------- sampling


@njit(**_JIT)
def _sample(eps, dec, out):
    """Ancestral sampling (Eq. r2p2) of ``M`` plans per member (``dec``: ``DecoderArrays``):
    ``eps [T, K, M, D]`` standard normals (the torch stream, drawn outside) ->
    ``out [K, M, T, D]`` metres. The step-t Gaussian reads the heads of h_{t+1}, whose
    gates read [h_t; s_t]: the heads come first (the scale and mean head columns read h
    only), then s_{t+1}."""
    ps, min_scale, WF, BF, WB, WN, GN, H0 = dec.ps, dec.min_scale, dec.WF, dec.BF, dec.WB, dec.WN, dec.GN, dec.H0
    K, CP, RFP = WF.shape
    T, _, M, D = eps.shape
    H = H0.shape[1]
    hd = 2 * D
    INP = np.zeros((2, M, CP), np.float32)  # [h; s; 0 pad] of this step and the next
    X = np.zeros((M, RFP), np.float32)
    NS = np.zeros(H, np.float32)
    for k in range(K):
        Wk, Bk, WNk, GNk, WBk = WF[k], BF[k], WN[k], GN[k], WB[k]
        for n in range(M):
            for j in range(CP):
                INP[0, n, j] = H0[k, j] if j < H else _ZERO
        for t in range(T):
            a, b = t % 2, (t + 1) % 2
            _gemm(INP[a], Wk, Bk, X, CP, RFP)
            for n in range(M):
                _gates(X[n], INP[a, n], INP[b, n], NS, WNk[0], WNk[1], GNk, H, hd)
                hn = INP[b, n]
                for d in range(D):
                    delta = Bk[d] + _dot8(hn, WBk[d], H)
                    raw = Bk[D + d] + _dot8(hn, WBk[D + d], H)
                    sp = raw if raw > _SOFTPLUS_T else np.float32(math.log1p(math.exp(raw)))
                    st = INP[a, n, H + d] + delta + (sp + min_scale) * eps[t, k, n, d]
                    INP[b, n, H + d] = st
                    out[k, n, t, d] = st * ps


def sample_numba(model: Any, ctx: Any, n: int, generator: "torch.Generator | None") -> torch.Tensor:
    """``EnsembleImitativeModel.sample_from_context`` of a one-observation context
    through the compiled kernels -> ``[K, 1, n, T, D]`` metres. The normals are drawn
    as ``_sample_fast`` draws them (one ``torch.randn((K, n, D))`` a step, the same
    generator), so the same seed gives the same plans up to float rounding."""
    dec = _layouts(model, ctx, numba_weights(model))
    K, H = dec.H0.shape
    D, T = dec.WN.shape[1], int(model.config.horizon)
    n = int(n)
    eps = np.empty((T, K, n, D), _F32)
    for t in range(T):
        eps[t] = torch.randn((K, n, D), generator=generator, dtype=torch.float32).numpy()
    out = np.empty((K, n, T, D), _F32)
    _sample(eps, dec, out)
    return torch.from_numpy(out).reshape(K, 1, n, T, D)


# ----------------------------------------------------------------------------- weights


class _Weights:
    """The decoder's parameters in the kernels' layouts (float32), for one model version.

    ``wf [K, CP, RFP]``: a step's gemm, input rows [h (H), s (D), 0 pad] -> output
    columns [mu head (D), scale head (D), -r, -z, W_hn h] (0 pad to a multiple of 8);
    ``bf [K, RFP]`` the biases of those columns (the context's part is added per
    decision); ``wb [K, RFP, CPB]`` the transpose (backward); ``wn [K, D, H]`` the n input
    projection's position columns."""

    __slots__ = ("key", "wf", "bf", "wb", "wn", "K", "H", "D", "__weakref__")  # wb[:, :2D, :H] doubles as the heads' [K, 2D, H]


_CACHE: "weakref.WeakKeyDictionary[Any, _Weights]" = weakref.WeakKeyDictionary()


def _round_up(x: int, m: int) -> int:
    return -(-x // m) * m


def _weights_key(params: tuple[torch.Tensor, ...]) -> tuple:
    """What identifies the density parameters as they are now (identity, storage,
    version): the cached layouts are valid while it is the same."""
    return tuple((id(p), p.data_ptr(), -1 if p.is_inference() else p._version) for p in params)


def numba_weights(model: Any) -> _Weights:
    """The cached ``_Weights`` of an ``EnsembleImitativeModel`` (rebuilt when a density
    parameter was changed in place or replaced since: AdaRIP's fine-tune updates them in
    place)."""
    params = model.density_params()
    key = _weights_key(params)
    w = _CACHE.get(model)
    if w is not None and w.key == key:
        return w
    w_ih, w_hh, b_hh, mu_w, mu_b, sc_w, sc_b = (p.detach().cpu().numpy().astype(_F32) for p in params)
    K, H3, _ = w_ih.shape
    H = H3 // 3
    D = mu_w.shape[1]
    if D != 2:
        raise ValueError(f"the numba planner loop needs pos_dim 2, got {D}")
    hd = 2 * D
    RF = hd + 3 * H
    CP, RFP, CPB = _round_up(H + D, 4), _round_up(RF, 8), _round_up(H + D, 8)
    w_pos = w_ih[:, :, :D]  # [K, 3H, D]
    wf = np.zeros((K, CP, RFP), _F32)
    wf[:, :H, :D], wf[:, :H, D:hd] = mu_w.transpose(0, 2, 1), sc_w.transpose(0, 2, 1)
    wf[:, :H, hd : hd + 2 * H] = -w_hh[:, : 2 * H].transpose(0, 2, 1)  # r, z, negated
    wf[:, H : H + D, hd : hd + 2 * H] = -w_pos[:, : 2 * H].transpose(0, 2, 1)
    wf[:, :H, hd + 2 * H : RF] = w_hh[:, 2 * H :].transpose(0, 2, 1)  # W_hn h (+ b_hn)
    bf = np.zeros((K, RFP), _F32)
    bf[:, :D], bf[:, D:hd] = mu_b, sc_b
    bf[:, hd : hd + 2 * H] = -b_hh[:, : 2 * H]
    bf[:, hd + 2 * H : RF] = b_hh[:, 2 * H :]
    wb = np.zeros((K, RFP, CPB), _F32)
    wb[:, :, : H + D] = wf[:, : H + D].transpose(0, 2, 1)
    w = _Weights()
    w.key, w.wf, w.bf, w.wb, w.K, w.H, w.D = key, wf, bf, np.ascontiguousarray(wb), K, H, D
    w.wn = np.ascontiguousarray(w_pos[:, 2 * H :].transpose(0, 2, 1))  # [K, D, H]
    _CACHE[model] = w
    return w


class NumbaDecoder:
    """log q_k(y|x) of N plans and its gradient in y through the compiled kernels, for one
    decision (one context of one observation): ``forward(y [N, T, 2]) -> ll [K, N]``,
    then ``grad_y(g [K, N]) -> [N, T, 2]`` at the last forward's y."""

    def __init__(self, model: Any, ctx: Any, n: int) -> None:
        self.dec = dec = _layouts(model, ctx, numba_weights(model))
        K, H = dec.H0.shape
        D, T, N = dec.WN.shape[1], int(model.config.horizon), int(n)
        self.bufs = _buffers(K, N, T, H, D, dec.WF.shape[1], dec.WF.shape[2], dec.WB.shape[2])
        self.ll = np.empty((K, N), _F32)
        self.gy = np.empty((N, T, D), _F32)

    def forward(self, y: np.ndarray) -> np.ndarray:
        _forward(np.ascontiguousarray(y, dtype=_F32), self.dec, self.bufs, self.ll)
        return self.ll

    def grad_y(self, g: np.ndarray) -> np.ndarray:
        _backward(np.ascontiguousarray(g, dtype=_F32), self.dec, self.bufs, self.gy)
        return self.gy


# ----------------------------------------------------------------------------- goal constants


_NO2 = np.zeros((2, 1), _F32)
_NO1 = np.zeros(1, _F32)
_NO4 = np.zeros((1, 4), _F32)


def _goal_constants(kind: str | None, goals: np.ndarray, epsilon: float, reach: float | None, corridor: Any, half_width: float | None, T: int, weight: float = 1.0) -> GoalArgs:
    """The ``GoalArgs`` of goal likelihood ``kind`` (None: no goal term) for ``_goal``;
    unused slots get dummies."""
    if kind is None:
        return GoalArgs(0, 0.0, np.zeros(6, np.float64), np.zeros((1, 2), np.float64), _NO2, _NO2, _NO2, _NO1, _NO4)
    code, weight = GOAL_CODES[kind], float(weight)
    eps = float(epsilon)
    r = 0.0 if reach is None else float(reach)
    gf = np.zeros(6, np.float64)
    gf[0], gf[1] = eps, r
    GL, LA, LAB, PW, PB, TAB = np.zeros((1, 2), np.float64), _NO2, _NO2, _NO2, _NO1, _NO4
    if kind == "route":
        g = goals.astype(np.float64)
        poly = np.concatenate([np.zeros((1, 2)), g], 0)  # the ego, then the goals
        a, ab = poly[:-1].astype(_F32), (poly[1:] - poly[:-1]).astype(_F32)
        LA, LAB = np.ascontiguousarray(a.T), np.ascontiguousarray(ab.T)  # [2, S]
        PB = (1.0 / np.maximum((ab * ab).sum(-1), 1e-9)).astype(_F32)
        gf[2] = -T * (0.5 * _LOG_2PI + math.log(eps) + 0.5e-12 / (eps * eps))
        gf[4:6] = g[-1]
        return GoalArgs(code, weight, gf, GL, LA, LAB, PW, PB, TAB)
    if kind == "lane":
        from .corridor import LANE_HALF_WIDTH, check_lane_args, goals_corridor, lane_constants

        hw = LANE_HALF_WIDTH if half_width is None else float(half_width)
        check_lane_args(np.zeros((1, 1, 2), _F32), eps, hw, reach)
        corr = corridor if corridor is not None else goals_corridor(goals)
        c = lane_constants(corr, like=np.zeros(1, _F32))
        LA, LAB = np.ascontiguousarray(c["a"].T), np.ascontiguousarray(c["ab"].T)
        PW, PB, TAB = np.ascontiguousarray(c["proj_w"]), np.ascontiguousarray(c["proj_b"]), np.ascontiguousarray(c["table"], dtype=_F32)
        gf[2], gf[3] = c["target"], hw
        return GoalArgs(code, weight, gf, GL, LA, LAB, PW, PB, TAB)
    return GoalArgs(code, weight, gf, np.ascontiguousarray(goals, dtype=np.float64), LA, LAB, PW, PB, TAB)  # points


# ----------------------------------------------------------------------------- entry


def goal_values_numba(planner: Any, y: np.ndarray, goals: np.ndarray, epsilon: float, corridor: Any = None) -> np.ndarray:
    """log p(G|y) of plans ``y [N, T, 2]`` (float32) under ``planner``'s goal likelihood
    through the compiled goal kernels -> ``[N]`` float64."""
    kind = planner.goal
    y = np.ascontiguousarray(y, dtype=_F32)
    N, T, _ = y.shape
    goal = _goal_constants(kind, np.asarray(goals, _F32).reshape(-1, 2), epsilon, planner_reach(planner, kind), corridor, planner.half_width, T)
    gv, gg = np.zeros(N, np.float64), np.zeros((N, T, 2), np.float64)
    _goal(goal, y, np.empty(goal.LA.shape[1], _F32), gv, gg)
    return gv


def _operator_args(op: Operator, K: int) -> OperatorArgs:
    if op.name not in OPERATOR_CODES:
        raise ValueError(f"no closed-form gradient for operator {op}")
    m = min(K, max(1, math.ceil(op.alpha * K - 1e-9))) if op.name == "cvar" else 1  # aggregate._CEIL_EPS
    if op.name == "single" and op.member >= K:
        raise ValueError(f"single(member={op.member}) but loglik has only K={K} members")
    lam = float(op.lam) if op.name == "mean_var" else 0.0
    return OperatorArgs(OPERATOR_CODES[op.name], int(op.member), int(m), lam)


def optimise_numba(
    planner: Any,
    model: Any,
    ctx: Any,
    y0: torch.Tensor,
    goals: Any,
    op: Operator,
    epsilon: float,
    steps: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict]:
    """``GradientPlanner.optimise`` compiled (same arguments, same returns, torch tensors
    out): ``(best_y [N,T,2], best_loglik [K,N], best_score [N], info)``."""
    steps = planner.steps if steps is None else int(steps)
    w_goal = float(planner.goal_weight)
    y = y0.detach().cpu().numpy().astype(_F32, copy=True)
    N, T, _ = y.shape
    gt = None if goals is None or w_goal == 0.0 else np.asarray(goals, dtype=_F32).reshape(-1, 2)
    if gt is not None and gt.shape[0] > 0:
        kind = planner.goal
        goal = _goal_constants(kind, gt, epsilon, planner_reach(planner, kind), planner._corridor, planner.half_width, T, w_goal)
    else:  # no goal term: no goals, or weight 0
        goal = _goal_constants(None, gt, epsilon, None, None, None, T)
    w = numba_weights(model)
    K = w.K
    best = Best(y.copy(), np.zeros((K, N), _F32), np.full(N, -np.inf, _F32), np.empty(N, _F32), np.empty(N, _F32), np.empty(steps + 1, np.float64))
    _decide(y, steps, float(planner.lr), _operator_args(op, K), goal, _layouts(model, ctx, w), best)
    info = {"steps": steps, "objective_init": best.s_init, "objective_last": best.s_last, "objective_trace": [float(v) for v in best.trace]}
    dev = y0.device
    return torch.from_numpy(best.y).to(dev), torch.from_numpy(best.ll).to(dev), torch.from_numpy(best.s).to(dev), info


def _layouts(model: Any, ctx: Any, w: _Weights) -> DecoderArrays:
    """One decision's ``DecoderArrays``: the model's cached weights with the context's
    part of the biases, its dropout mask (if any) and initial state."""
    cfg = model.config
    H, D, T = w.H, w.D, int(cfg.horizon)
    const = -T * D * (0.5 * _LOG_2PI + math.log(cfg.plan_scale))
    hd = 2 * D
    gi = ctx.gi.detach()[:, 0].cpu().numpy().astype(_F32)
    bf = w.bf.copy()
    bf[:, hd : hd + 2 * H] -= gi[:, : 2 * H]
    WF, WB = w.wf, w.wb
    if ctx.head_mask is not None:
        mask = ctx.head_mask.detach()[:, 0].cpu().numpy().astype(_F32)
        WF = w.wf.copy()
        WF[:, :H, :hd] *= mask[:, :, None]
        WB = w.wb.copy()
        WB[:, :hd, :H] *= mask[:, None, :]
    H0 = np.ascontiguousarray(ctx.h0.detach()[:, 0].cpu().numpy().astype(_F32))
    return DecoderArrays(_F32(cfg.plan_scale), _F32(cfg.min_scale), const, WF, bf, WB, w.wn, np.ascontiguousarray(gi[:, 2 * H :]), H0)
