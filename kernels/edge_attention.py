"""Fused typed-graph edge attention of the world model (paper Eqs. edge-geometry, typed-attention, vector-update).

One Warp thread per CSR segment (a destination node and one incoming edge type) does, for each edge
``e = (i ← j)`` of the segment, everything the layer needs per edge — without materialising any ``[E, width]``
tensor (the torch formulation builds a dozen of them: gathered vectors, invariants, the 32-wide hidden layer,
the value rows)::

    Δ = q_j − q_i,  d = |Δ|,  ⟨a, b⟩_n = a·b / (|a||b| + 1e-6)
    inv_e = [d; ⟨V_i,c, V_j,c⟩_n (c = 0..2); ⟨V_i,c, Δ⟩_n; ⟨V_j,c, Δ⟩_n]                      (10 invariants)
    hidden_e = pd_i + ps_j + We · inv_e      (pd = W_dst φ + b, ps = W_src φ: per-node halves of MLP_attn's
                                              first layer, computed once per node in torch)
    logits_em = Wo · silu(hidden_e) + bo     (M heads)
    w_em = softmax over the segment's edges of logits_em
    out[s, m] = Σ_e w_em · [Δ; V_j (9); inv_e]                                              (22 values)

Outputs: ``out [S, M, 22]`` and the normalised weights ``w [E, M]`` (the world model's w_ik), both
differentiable. The backward is written by hand (runtime loop bounds): it recomputes the per-edge quantities
instead of storing them, with

    G_em = ⟨g_out[s, m], value_e⟩ + g_w[e, m],   g_logit_em = w_em (G_em − Σ_e' w_e'm G_e'm)
    g_value_e = Σ_m w_em g_out[s, m],   g_hidden = silu'(hidden) ⊙ Woᵀ g_logit
    ∂⟨a,b⟩_n/∂a = b / D − (a·b) |b| â / D²,   D = |a||b| + 1e-6,   ∂d/∂Δ = Δ̂

and atomic accumulation into the node tensors (q, V, pd, ps) and the shared weights (We, Wo, bo).

Layout for speed on the CPU (one thread per segment, so per-edge work is scalar code): the forward reads
We as one fixed-size H × 10 matrix and pd/ps rows as H-vectors, H the next of 8 / 16 / 32 above the MLP's width
(a narrower MLP is zero-padded: padded units contribute silu(0)·0), runs 4 heads (fewer are padded and
dropped), keeps the 4 × 22 accumulator in a local matrix, and takes the channel norms |V_c| once per node.

CPU threads: Warp runs a CPU launch on one thread and releases the GIL, so the segments are split into
``threads`` ranges of about equal edge counts, one launch per range side by side (``kernels.raster``'s pool); a
segment is never split, so the forward is bit for bit the one-thread result. The backward gives each launch its
own gradient buffers (CPU atomics are plain adds) and sums them. Inference (``need_weights=False``, no
gradient) skips the normalised weights. About 0.45 µs of CPU per edge forward at H = 32 on this AVX2 machine
(0.46 s over the launch threads for the 1.0 M edges of a 50k-splat layer, critical path 0.25 s on 2 threads).
:func:`edge_attention_reference` is the torch twin (the layer's former formulation, autograd); both are
generic over float32/float64.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch
import warp as wp

from wamwarp import _warp

from ._threads import run_parallel

__all__ = ["edge_attention", "edge_attention_reference", "N_VALUES", "N_INVARIANTS", "MAX_HEADS", "THREADS"]

N_INVARIANTS = 10
N_VALUES = 3 + 9 + N_INVARIANTS
MAX_HEADS = 4
HIDDEN = 32
"""The kernel's largest hidden width; a narrower MLP is zero-padded to the next of :data:`HIDDEN_SIZES` (padded
units contribute silu(0)·0 = 0)."""
HIDDEN_SIZES = (8, 16, 32)
"""The hidden widths the forward kernel is compiled for (fixed-size vectors and matrices)."""
EPS_DOT = 1e-6


@wp.func
def _vec(a: wp.array2d(dtype=Any), n: int, c: int):
    """Row ``n``'s 3-vector at columns 3c … 3c + 2."""
    return wp.vector(a[n, 3 * c], a[n, 3 * c + 1], a[n, 3 * c + 2])


@wp.func
def _unit(a: Any, na: Any):
    """a / |a| (0 for a zero vector, as torch's norm gradient)."""
    if na > type(na)(0.0):
        return a / na
    return a * type(na)(0.0)


@wp.func
def _nd(a: Any, b: Any, na: Any, nb: Any):
    """⟨a, b⟩_n with the norms given."""
    return wp.dot(a, b) / (na * nb + type(na)(EPS_DOT))


@wp.func
def _nd_grad(a: Any, b: Any, na: Any, nb: Any, g: Any):
    """(∂/∂a, ∂/∂b) of g·⟨a, b⟩_n."""
    den = na * nb + type(na)(EPS_DOT)
    c = wp.dot(a, b) / (den * den)
    return g * (b / den - (c * nb) * _unit(a, na)), g * (a / den - (c * na) * _unit(b, nb))


@wp.func
def _head_vec(a: wp.array2d(dtype=Any), k: int):
    """Column ``k`` of a [4, H] array as a 4-vector (the heads)."""
    return wp.vector(a[0, k], a[1, k], a[2, k], a[3, k])


@wp.func
def _values_dot(g: wp.array3d(dtype=Any), s: int, m: int, delta: Any, vj0: Any, vj1: Any, vj2: Any,
                x0: Any, x1: Any, x2: Any, x3: Any, x4: Any, x5: Any, x6: Any, x7: Any, x8: Any, x9: Any):
    """⟨g[s, m, :], [Δ; V_j; inv]⟩."""
    r = wp.dot(delta, wp.vector(g[s, m, 0], g[s, m, 1], g[s, m, 2]))
    r = r + wp.dot(vj0, wp.vector(g[s, m, 3], g[s, m, 4], g[s, m, 5]))
    r = r + wp.dot(vj1, wp.vector(g[s, m, 6], g[s, m, 7], g[s, m, 8]))
    r = r + wp.dot(vj2, wp.vector(g[s, m, 9], g[s, m, 10], g[s, m, 11]))
    r = r + g[s, m, 12] * x0 + g[s, m, 13] * x1 + g[s, m, 14] * x2 + g[s, m, 15] * x3 + g[s, m, 16] * x4
    return r + g[s, m, 17] * x5 + g[s, m, 18] * x6 + g[s, m, 19] * x7 + g[s, m, 20] * x8 + g[s, m, 21] * x9


@wp.func
def _hidden(pd: wp.array2d(dtype=Any), ps: wp.array2d(dtype=Any), we: wp.array2d(dtype=Any), i: int, j: int,
            k: int, x0: Any, x1: Any, x2: Any, x3: Any, x4: Any, x5: Any, x6: Any, x7: Any, x8: Any, x9: Any):
    """hidden unit k of edge i ← j: pd_ik + ps_jk + Σ_c We_kc inv_c."""
    h = pd[i, k] + ps[j, k] + we[k, 0] * x0 + we[k, 1] * x1 + we[k, 2] * x2 + we[k, 3] * x3 + we[k, 4] * x4
    return h + we[k, 5] * x5 + we[k, 6] * x6 + we[k, 7] * x7 + we[k, 8] * x8 + we[k, 9] * x9


LANES = 8
"""Edges evaluated side by side by one thread of the forward kernel (one SIMD vector per per-edge quantity)."""


@wp.func
def _exp(x: wp.float32):
    """e^x for float32 in plain arithmetic, so a loop over lanes vectorises (libm's expf is a scalar call): 2^n·P(f)
    with n = rint(x·log2 e), f = x − n·ln 2 in two parts (|f| ≤ ln 2 / 2) and P the degree-7 Taylor polynomial
    (truncation < 6e-9 relative, below float32's rounding); x is clamped to [−87, 88] (normal range)."""
    x = wp.clamp(x, -87.0, 88.0)
    n = wp.rint(x * 1.4426950408889634)
    f = x - n * 0.693145751953125
    f = f - n * 1.4286067653301870e-06
    p = 1.0 + f * (1.0 + f * (0.5 + f * (0.16666667 + f * (0.041666668 + f * (0.008333334 + f * (
        0.0013888889 + f * 0.0001984127))))))
    return p * wp.cast((wp.int32(n) + 127) << 23, wp.float32)


@wp.func
def _exp(x: wp.float64):
    """e^x for float64: libm (the fp64 path is the reference for the checks, not the fast path)."""
    return wp.exp(x)


@wp.func
def _lanes_exp(x: Any):
    """Componentwise e^x of a lane vector."""
    r = x
    for l in range(LANES):
        r[l] = _exp(x[l])
    return r


@wp.func
def _lanes_sqrt(x: Any):
    r = x
    for l in range(LANES):
        r[l] = wp.sqrt(x[l])
    return r


@wp.func
def _splat(z: Any, x: Any):
    """The lane vector of type ``z`` with every lane ``x``."""
    r = z
    for l in range(LANES):
        r[l] = x
    return r


@wp.func
def _lanes_nd(ax: Any, ay: Any, az: Any, bx: Any, by: Any, bz: Any, na: Any, nb: Any, eps: Any):
    """⟨a, b⟩_n per lane, each of a, b given by its three component lane vectors (scalars broadcast)."""
    return wp.cw_div(ax * bx + ay * by + az * bz, na * nb + eps)


@wp.kernel(enable_backward=False)
def _forward_kernel(
    s_begin: int,  # first entry of ``segs`` of this launch
    keep_weights: int,  # 0: skip the normalised weights (inference: nothing reads them)
    segs: wp.array(dtype=wp.int32),  # the segments this kernel evaluates (the long ones)
    offsets: wp.array(dtype=wp.int32),  # [S + 1]
    dst: wp.array(dtype=wp.int32),  # [E] node i (one per segment: all edges of a segment share it)
    src: wp.array(dtype=wp.int32),  # [E] node j
    q: wp.array2d(dtype=Any),  # [Nn, 3]
    V: wp.array2d(dtype=Any),  # [Nn, 9]
    vn: wp.array2d(dtype=Any),  # [Nn, 3] |V_c| (precomputed)
    pd: wp.array2d(dtype=Any),  # [Nn, H]
    ps: wp.array2d(dtype=Any),  # [Nn, H]
    we: wp.array2d(dtype=Any),  # [H, 10]
    wo: wp.array2d(dtype=Any),  # [4, H] (heads padded to 4)
    bo: wp.array(dtype=Any),  # [4]
    acc0: wp.array(dtype=Any),  # [1] zero (4·22) × LANES matrix (the accumulator's type and initial value)
    weights: wp.array2d(dtype=Any),  # [E, 4] out (unused when keep_weights == 0)
    out: wp.array3d(dtype=Any),  # [S, 4, 22] out (every entry written; an empty segment's are 0)
):
    s = segs[s_begin + wp.tid()]
    e0 = offsets[s]
    e1 = offsets[s + 1]
    hh = we.shape[0]
    acc = acc0[0]  # per head m and value c, row 22m + c: the lanes' partial sums of exp(l_em − mx_m)·value_ec
    lane0 = acc[0]  # a zero lane vector of the scalar type
    one = bo[0] * type(bo[0])(0.0) + type(bo[0])(1.0)
    zero = one - one
    eps = _splat(lane0, type(one)(EPS_DOT))
    mx = wp.vector(zero, zero, zero, zero)
    total = mx
    if e1 > e0:
        i = dst[e0]
        qi0 = q[i, 0]
        qi1 = q[i, 1]
        qi2 = q[i, 2]
        ni0 = vn[i, 0]
        ni1 = vn[i, 1]
        ni2 = vn[i, 2]
        # LANES edges at a time, one lane each (lanes past the segment's end repeat its last edge, masked out)
        for eb in range(e0, e1, LANES):
            mask = lane0
            jl = wp.vector(i, i, i, i, i, i, i, i)
            for l in range(LANES):
                e = wp.min(eb + l, e1 - 1)
                jl[l] = src[e]
                if eb + l < e1:
                    mask[l] = one
            dx = lane0
            dy = lane0
            dz = lane0
            u0 = lane0  # V_j, channel c component d: u(3c + d)
            u1 = lane0
            u2 = lane0
            u3 = lane0
            u4 = lane0
            u5 = lane0
            u6 = lane0
            u7 = lane0
            u8 = lane0
            nj0 = lane0
            nj1 = lane0
            nj2 = lane0
            for l in range(LANES):
                j = jl[l]
                dx[l] = q[j, 0] - qi0
                dy[l] = q[j, 1] - qi1
                dz[l] = q[j, 2] - qi2
                u0[l] = V[j, 0]
                u1[l] = V[j, 1]
                u2[l] = V[j, 2]
                u3[l] = V[j, 3]
                u4[l] = V[j, 4]
                u5[l] = V[j, 5]
                u6[l] = V[j, 6]
                u7[l] = V[j, 7]
                u8[l] = V[j, 8]
                nj0[l] = vn[j, 0]
                nj1[l] = vn[j, 1]
                nj2[l] = vn[j, 2]
            dn = _lanes_sqrt(wp.cw_mul(dx, dx) + wp.cw_mul(dy, dy) + wp.cw_mul(dz, dz))
            x1 = _lanes_nd(V[i, 0], V[i, 1], V[i, 2], u0, u1, u2, ni0, nj0, eps)
            x2 = _lanes_nd(V[i, 3], V[i, 4], V[i, 5], u3, u4, u5, ni1, nj1, eps)
            x3 = _lanes_nd(V[i, 6], V[i, 7], V[i, 8], u6, u7, u8, ni2, nj2, eps)
            x4 = _lanes_nd(V[i, 0], V[i, 1], V[i, 2], dx, dy, dz, ni0, dn, eps)
            x5 = _lanes_nd(V[i, 3], V[i, 4], V[i, 5], dx, dy, dz, ni1, dn, eps)
            x6 = _lanes_nd(V[i, 6], V[i, 7], V[i, 8], dx, dy, dz, ni2, dn, eps)
            x7 = wp.cw_div(wp.cw_mul(u0, dx) + wp.cw_mul(u1, dy) + wp.cw_mul(u2, dz), wp.cw_mul(nj0, dn) + eps)
            x8 = wp.cw_div(wp.cw_mul(u3, dx) + wp.cw_mul(u4, dy) + wp.cw_mul(u5, dz), wp.cw_mul(nj1, dn) + eps)
            x9 = wp.cw_div(wp.cw_mul(u6, dx) + wp.cw_mul(u7, dy) + wp.cw_mul(u8, dz), wp.cw_mul(nj2, dn) + eps)
            lg0 = _splat(lane0, bo[0])
            lg1 = _splat(lane0, bo[1])
            lg2 = _splat(lane0, bo[2])
            lg3 = _splat(lane0, bo[3])
            if e1 - e0 > 1:  # a one-edge segment's weights are 1 whatever its logits
                ones = _splat(lane0, one)
                for kb in range(0, hh, 4):  # four independent units per pass (hh is a multiple of 4)
                    for u in range(4):
                        k = kb + u
                        pk = lane0
                        for l in range(LANES):
                            pk[l] = ps[jl[l], k]
                        sk = _silu_unit(pk, _splat(lane0, pd[i, k]), we, k, dn, x1, x2, x3, x4, x5, x6, x7, x8, x9,
                                        ones)
                        lg0 = lg0 + wo[0, k] * sk
                        lg1 = lg1 + wo[1, k] * sk
                        lg2 = lg2 + wo[2, k] * sk
                        lg3 = lg3 + wo[3, k] * sk
            lgs = wp.matrix_from_rows(lg0, lg1, lg2, lg3)
            vals = wp.matrix_from_rows(dx, dy, dz, u0, u1, u2, u3, u4, u5, u6, u7, u8, dn, x1, x2, x3, x4, x5, x6,
                                       x7, x8, x9)
            for m in range(4):
                lg = lgs[m]
                cmax = lg[0]
                for l in range(LANES):
                    if eb + l < e1:
                        if keep_weights != 0:
                            weights[eb + l, m] = lg[l]
                        cmax = wp.max(cmax, lg[l])
                scale = one
                if eb == e0:
                    mx[m] = cmax
                elif cmax > mx[m]:
                    scale = _exp(mx[m] - cmax)
                    mx[m] = cmax
                p = wp.cw_mul(_lanes_exp(lg - _splat(lane0, mx[m])), mask)
                total[m] = total[m] * scale + wp.dot(p, mask)
                for c in range(N_VALUES):
                    acc[22 * m + c] = acc[22 * m + c] * scale + wp.cw_mul(p, vals[c])
    for m in range(4):
        inv_total = zero  # an empty segment's outputs are 0
        if e1 > e0:
            inv_total = one / total[m]
        for c in range(N_VALUES):
            out[s, m, c] = wp.dot(acc[22 * m + c], _splat(lane0, one)) * inv_total
        if keep_weights != 0:
            for e in range(e0, e1):
                weights[e, m] = _exp(weights[e, m] - mx[m]) * inv_total


@wp.func
def _lanes_nd3(ax: Any, ay: Any, az: Any, bx: Any, by: Any, bz: Any, na: Any, nb: Any, eps: Any):
    """⟨a, b⟩_n per lane, a and b both lane vectors per component."""
    return wp.cw_div(wp.cw_mul(ax, bx) + wp.cw_mul(ay, by) + wp.cw_mul(az, bz), wp.cw_mul(na, nb) + eps)


@wp.func
def _silu_unit(pk: Any, pdk: Any, we: wp.array2d(dtype=Any), k: int, dn: Any, x1: Any, x2: Any, x3: Any, x4: Any,
               x5: Any, x6: Any, x7: Any, x8: Any, x9: Any, ones: Any):
    """silu of hidden unit k per lane, hidden = ps_jk + pd_ik + Σ_c We_kc inv_c (summed as a tree: a short
    dependency chain)."""
    h = (pk + pdk) + ((we[k, 0] * dn + we[k, 1] * x1) + (we[k, 2] * x2 + we[k, 3] * x3)) \
        + (((we[k, 4] * x4 + we[k, 5] * x5) + (we[k, 6] * x6 + we[k, 7] * x7)) + (we[k, 8] * x8 + we[k, 9] * x9))
    return wp.cw_div(h, _lanes_exp(-h) + ones)


SHORT_EDGES = 4 * LANES
"""Segments with at most this many edges go to :func:`_forward_short_kernel` (one segment per lane, LANES
segments per thread); longer ones (a part's splats) to :func:`_forward_kernel` (LANES edges of one segment per
step)."""


@wp.kernel(enable_backward=False)
def _forward_short_kernel(
    g_begin: int,  # first group of this launch
    keep_weights: int,
    full: int,  # 0: the colour-transport form (logits from d alone, only values 3…5 aggregated; module docstring)
    heads: int,  # heads actually used (≤ 4; the others' outputs are left 0)
    groups: wp.array(dtype=wp.int32),  # [G·LANES] segment ids, LANES per group (−1: an unused lane)
    offsets: wp.array(dtype=wp.int32),
    dst: wp.array(dtype=wp.int32),
    src: wp.array(dtype=wp.int32),
    q: wp.array2d(dtype=Any),
    V: wp.array2d(dtype=Any),
    vn: wp.array2d(dtype=Any),
    pd: wp.array2d(dtype=Any),
    ps: wp.array2d(dtype=Any),
    we: wp.array2d(dtype=Any),
    wo: wp.array2d(dtype=Any),
    bo: wp.array(dtype=Any),
    acc0: wp.array(dtype=Any),  # [1] zero (4·22) × LANES matrix
    pd0: wp.array(dtype=Any),  # [1] zero HIDDEN × LANES matrix
    weights: wp.array2d(dtype=Any),
    out: wp.array3d(dtype=Any),
):
    """The same function as :func:`_forward_kernel` with one segment per lane: step t evaluates edge t of each of
    the group's LANES segments (lanes whose segment is shorter are masked), so no value is summed across lanes."""
    g = g_begin + wp.tid()
    hh = we.shape[0]
    acc = acc0[0]  # row 22m + c: per lane Σ_t exp(l_tm − mx_m)·value_tc
    lane0 = acc[0]
    one = bo[0] * type(bo[0])(0.0) + type(bo[0])(1.0)
    zero = one - one
    ones = _splat(lane0, one)
    big = _splat(lane0, type(one)(-3.0e38))  # the running max before any edge
    eps = _splat(lane0, type(one)(EPS_DOT))
    seg = wp.vector(-1, -1, -1, -1, -1, -1, -1, -1)
    first = wp.vector(0, 0, 0, 0, 0, 0, 0, 0)
    count = first
    qi0 = lane0
    qi1 = lane0
    qi2 = lane0
    w0 = lane0  # V_i, component 3c + d
    w1 = lane0
    w2 = lane0
    w3 = lane0
    w4 = lane0
    w5 = lane0
    w6 = lane0
    w7 = lane0
    w8 = lane0
    ni0 = lane0
    ni1 = lane0
    ni2 = lane0
    pdm = pd0[0]  # row k: pd_ik of each lane's node i
    steps = int(0)
    for l in range(LANES):
        sg = groups[g * LANES + l]
        seg[l] = sg
        if sg >= 0:
            a = offsets[sg]
            b = offsets[sg + 1]
            first[l] = a
            count[l] = b - a
            steps = wp.max(steps, b - a)
            if b > a:
                i = dst[a]
                qi0[l] = q[i, 0]
                qi1[l] = q[i, 1]
                qi2[l] = q[i, 2]
                w0[l] = V[i, 0]
                w1[l] = V[i, 1]
                w2[l] = V[i, 2]
                w3[l] = V[i, 3]
                w4[l] = V[i, 4]
                w5[l] = V[i, 5]
                w6[l] = V[i, 6]
                w7[l] = V[i, 7]
                w8[l] = V[i, 8]
                ni0[l] = vn[i, 0]
                ni1[l] = vn[i, 1]
                ni2[l] = vn[i, 2]
                for k in range(hh):
                    pdm[k, l] = pd[i, k]
    mx = wp.matrix_from_rows(big, big, big, big)
    total = wp.matrix_from_rows(lane0, lane0, lane0, lane0)
    for t in range(steps):
        valid = lane0
        jl = wp.vector(0, 0, 0, 0, 0, 0, 0, 0)
        for l in range(LANES):
            if t < count[l]:
                valid[l] = one
                jl[l] = src[first[l] + t]
        dx = lane0
        dy = lane0
        dz = lane0
        u0 = lane0
        u1 = lane0
        u2 = lane0
        u3 = lane0
        u4 = lane0
        u5 = lane0
        u6 = lane0
        u7 = lane0
        u8 = lane0
        nj0 = lane0
        nj1 = lane0
        nj2 = lane0
        # one loop per gathered quantity (one lane vector live at a time: no spills of 15 half-built vectors)
        for l in range(LANES):
            dx[l] = q[jl[l], 0] - qi0[l]
        for l in range(LANES):
            dy[l] = q[jl[l], 1] - qi1[l]
        for l in range(LANES):
            dz[l] = q[jl[l], 2] - qi2[l]
        for l in range(LANES):
            u0[l] = V[jl[l], 0]
        for l in range(LANES):
            u1[l] = V[jl[l], 1]
        for l in range(LANES):
            u2[l] = V[jl[l], 2]
        if full != 0:
            for l in range(LANES):
                u3[l] = V[jl[l], 3]
            for l in range(LANES):
                u4[l] = V[jl[l], 4]
            for l in range(LANES):
                u5[l] = V[jl[l], 5]
            for l in range(LANES):
                u6[l] = V[jl[l], 6]
            for l in range(LANES):
                u7[l] = V[jl[l], 7]
            for l in range(LANES):
                u8[l] = V[jl[l], 8]
            for l in range(LANES):
                nj0[l] = vn[jl[l], 0]
            for l in range(LANES):
                nj1[l] = vn[jl[l], 1]
            for l in range(LANES):
                nj2[l] = vn[jl[l], 2]
        dn = _lanes_sqrt(wp.cw_mul(dx, dx) + wp.cw_mul(dy, dy) + wp.cw_mul(dz, dz))
        x1 = lane0
        x2 = lane0
        x3 = lane0
        x4 = lane0
        x5 = lane0
        x6 = lane0
        x7 = lane0
        x8 = lane0
        x9 = lane0
        if full != 0:
            x1 = _lanes_nd3(w0, w1, w2, u0, u1, u2, ni0, nj0, eps)
            x2 = _lanes_nd3(w3, w4, w5, u3, u4, u5, ni1, nj1, eps)
            x3 = _lanes_nd3(w6, w7, w8, u6, u7, u8, ni2, nj2, eps)
            x4 = _lanes_nd3(w0, w1, w2, dx, dy, dz, ni0, dn, eps)
            x5 = _lanes_nd3(w3, w4, w5, dx, dy, dz, ni1, dn, eps)
            x6 = _lanes_nd3(w6, w7, w8, dx, dy, dz, ni2, dn, eps)
            x7 = _lanes_nd3(u0, u1, u2, dx, dy, dz, nj0, dn, eps)
            x8 = _lanes_nd3(u3, u4, u5, dx, dy, dz, nj1, dn, eps)
            x9 = _lanes_nd3(u6, u7, u8, dx, dy, dz, nj2, dn, eps)
        lg0 = _splat(lane0, bo[0])
        lg1 = _splat(lane0, bo[1])
        lg2 = _splat(lane0, bo[2])
        lg3 = _splat(lane0, bo[3])
        if steps > 1:  # one-edge segments' weights are 1 whatever their logits
            for kb in range(0, hh, 4):  # four independent units per pass (hh is a multiple of 4)
                for u in range(4):
                    k = kb + u
                    pk = lane0
                    for l in range(LANES):
                        pk[l] = ps[jl[l], k]
                    sk = lane0
                    if full != 0:
                        sk = _silu_unit(pk, pdm[k], we, k, dn, x1, x2, x3, x4, x5, x6, x7, x8, x9, ones)
                    else:
                        h = (pk + pdm[k]) + we[k, 0] * dn
                        sk = wp.cw_div(h, _lanes_exp(-h) + ones)
                    lg0 = lg0 + wo[0, k] * sk
                    if heads > 1:
                        lg1 = lg1 + wo[1, k] * sk
                        lg2 = lg2 + wo[2, k] * sk
                        lg3 = lg3 + wo[3, k] * sk
        lgs = wp.matrix_from_rows(lg0, lg1, lg2, lg3)
        vals = wp.matrix_from_rows(dx, dy, dz, u0, u1, u2, u3, u4, u5, u6, u7, u8, dn, x1, x2, x3, x4, x5, x6,
                                   x7, x8, x9)
        invalid = ones - valid
        for m in range(4):
            if m < heads:
                if keep_weights != 0:
                    for l in range(LANES):
                        if t < count[l]:
                            weights[first[l] + t, m] = lgs[m, l]
                lgm = wp.cw_mul(lgs[m], valid) + wp.cw_mul(big, invalid)
                new = wp.max(mx[m], lgm)
                scale = _lanes_exp(mx[m] - new)
                p = wp.cw_mul(_lanes_exp(lgm - new), valid)
                total[m] = wp.cw_mul(total[m], scale) + p
                mx[m] = new
                if full != 0:
                    for c in range(N_VALUES):
                        acc[22 * m + c] = wp.cw_mul(acc[22 * m + c], scale) + wp.cw_mul(p, vals[c])
                else:
                    for c in range(3, 6):
                        acc[22 * m + c] = wp.cw_mul(acc[22 * m + c], scale) + wp.cw_mul(p, vals[c])
    for l in range(LANES):
        sg = seg[l]
        if sg >= 0:
            for m in range(4):
                inv_total = zero  # an empty segment's outputs are 0 (and an unused head's)
                if count[l] > 0 and m < heads:
                    inv_total = one / total[m, l]
                for c in range(N_VALUES):
                    out[sg, m, c] = acc[22 * m + c, l] * inv_total
                if keep_weights != 0:
                    for t in range(count[l]):
                        e = first[l] + t
                        if m < heads:
                            weights[e, m] = _exp(weights[e, m] - mx[m, l]) * inv_total
                        else:
                            weights[e, m] = zero  # an unused head (read by the backward: it contributes 0)


@wp.kernel
def _backward_kernel(
    s_begin: int,
    offsets: wp.array(dtype=wp.int32),
    dst: wp.array(dtype=wp.int32),
    src: wp.array(dtype=wp.int32),
    q: wp.array2d(dtype=Any),
    V: wp.array2d(dtype=Any),
    vn: wp.array2d(dtype=Any),
    pd: wp.array2d(dtype=Any),
    ps: wp.array2d(dtype=Any),
    we: wp.array2d(dtype=Any),
    wo: wp.array2d(dtype=Any),
    weights: wp.array2d(dtype=Any),  # [E, 4] normalised (saved)
    g_out: wp.array3d(dtype=Any),  # [S, 4, 22]
    g_w: wp.array2d(dtype=Any),  # [E, 4]
    g_q: wp.array2d(dtype=Any),  # out (atomic)
    g_V: wp.array2d(dtype=Any),
    g_pd: wp.array2d(dtype=Any),
    g_ps: wp.array2d(dtype=Any),
    g_we: wp.array2d(dtype=Any),
    g_wo: wp.array2d(dtype=Any),
    g_bo: wp.array(dtype=Any),
):
    s = s_begin + wp.tid()
    e0 = offsets[s]
    e1 = offsets[s + 1]
    hh = we.shape[0]
    one = wo[0, 0] * type(wo[0, 0])(0.0) + type(wo[0, 0])(1.0)
    zero = one - one
    # pass A: Σ_e w_em G_em per head, G_em = ⟨g_out[s, m], value_e⟩ + g_w[e, m]
    mean_g = wp.vector(zero, zero, zero, zero)
    for pass_b in range(2):
        for e in range(e0, e1):
            i = dst[e]
            j = src[e]
            delta = wp.vector(q[j, 0] - q[i, 0], q[j, 1] - q[i, 1], q[j, 2] - q[i, 2])
            dn = wp.length(delta)
            vi0 = _vec(V, i, 0)
            vi1 = _vec(V, i, 1)
            vi2 = _vec(V, i, 2)
            vj0 = _vec(V, j, 0)
            vj1 = _vec(V, j, 1)
            vj2 = _vec(V, j, 2)
            x1 = _nd(vi0, vj0, vn[i, 0], vn[j, 0])
            x2 = _nd(vi1, vj1, vn[i, 1], vn[j, 1])
            x3 = _nd(vi2, vj2, vn[i, 2], vn[j, 2])
            x4 = _nd(vi0, delta, vn[i, 0], dn)
            x5 = _nd(vi1, delta, vn[i, 1], dn)
            x6 = _nd(vi2, delta, vn[i, 2], dn)
            x7 = _nd(vj0, delta, vn[j, 0], dn)
            x8 = _nd(vj1, delta, vn[j, 1], dn)
            x9 = _nd(vj2, delta, vn[j, 2], dn)
            if pass_b == 0:
                for m in range(4):
                    g = g_w[e, m] + _values_dot(g_out, s, m, delta, vj0, vj1, vj2, dn, x1, x2, x3, x4, x5, x6, x7,
                                                x8, x9)
                    mean_g[m] = mean_g[m] + weights[e, m] * g
                continue
            # pass B: the logits' gradient and the values' gradient g_v = Σ_m w_em g_out[s, m]
            gl = wp.vector(zero, zero, zero, zero)
            g_delta = wp.vector(zero, zero, zero)
            g_vj0 = g_delta
            g_vj1 = g_delta
            g_vj2 = g_delta
            gx = wp.vector(zero, length=10)
            for m in range(4):
                w = weights[e, m]
                g = g_w[e, m] + _values_dot(g_out, s, m, delta, vj0, vj1, vj2, dn, x1, x2, x3, x4, x5, x6, x7, x8,
                                            x9)
                gl[m] = w * (g - mean_g[m])
                g_delta = g_delta + w * _vec(g_out[s], m, 0)
                g_vj0 = g_vj0 + w * _vec(g_out[s], m, 1)
                g_vj1 = g_vj1 + w * _vec(g_out[s], m, 2)
                g_vj2 = g_vj2 + w * _vec(g_out[s], m, 3)
                for c in range(10):
                    gx[c] = gx[c] + w * g_out[s, m, 12 + c]
                wp.atomic_add(g_bo, m, gl[m])
            # through the attention MLP (hidden units recomputed)
            for k in range(hh):
                h = _hidden(pd, ps, we, i, j, k, dn, x1, x2, x3, x4, x5, x6, x7, x8, x9)
                sig = one / (one + wp.exp(-h))
                a = h * sig
                for m in range(4):
                    wp.atomic_add(g_wo, m, k, gl[m] * a)
                gh = wp.dot(_head_vec(wo, k), gl) * sig * (one + h * (one - sig))
                wp.atomic_add(g_pd, i, k, gh)
                wp.atomic_add(g_ps, j, k, gh)
                wp.atomic_add(g_we, k, 0, gh * dn)
                wp.atomic_add(g_we, k, 1, gh * x1)
                wp.atomic_add(g_we, k, 2, gh * x2)
                wp.atomic_add(g_we, k, 3, gh * x3)
                wp.atomic_add(g_we, k, 4, gh * x4)
                wp.atomic_add(g_we, k, 5, gh * x5)
                wp.atomic_add(g_we, k, 6, gh * x6)
                wp.atomic_add(g_we, k, 7, gh * x7)
                wp.atomic_add(g_we, k, 8, gh * x8)
                wp.atomic_add(g_we, k, 9, gh * x9)
                for c in range(10):
                    gx[c] = gx[c] + we[k, c] * gh
            # through the invariants to Δ, V_i, V_j
            g_delta = g_delta + gx[0] * _unit(delta, dn)
            gi0, gj0 = _nd_grad(vi0, vj0, vn[i, 0], vn[j, 0], gx[1])
            gi1, gj1 = _nd_grad(vi1, vj1, vn[i, 1], vn[j, 1], gx[2])
            gi2, gj2 = _nd_grad(vi2, vj2, vn[i, 2], vn[j, 2], gx[3])
            a0, d0 = _nd_grad(vi0, delta, vn[i, 0], dn, gx[4])
            a1, d1 = _nd_grad(vi1, delta, vn[i, 1], dn, gx[5])
            a2, d2 = _nd_grad(vi2, delta, vn[i, 2], dn, gx[6])
            b0, f0 = _nd_grad(vj0, delta, vn[j, 0], dn, gx[7])
            b1, f1 = _nd_grad(vj1, delta, vn[j, 1], dn, gx[8])
            b2, f2 = _nd_grad(vj2, delta, vn[j, 2], dn, gx[9])
            g_delta = g_delta + d0 + d1 + d2 + f0 + f1 + f2
            gi0 = gi0 + a0
            gi1 = gi1 + a1
            gi2 = gi2 + a2
            gj0 = gj0 + b0 + g_vj0
            gj1 = gj1 + b1 + g_vj1
            gj2 = gj2 + b2 + g_vj2
            for d in range(3):
                wp.atomic_add(g_V, i, d, gi0[d])
                wp.atomic_add(g_V, i, 3 + d, gi1[d])
                wp.atomic_add(g_V, i, 6 + d, gi2[d])
                wp.atomic_add(g_V, j, d, gj0[d])
                wp.atomic_add(g_V, j, 3 + d, gj1[d])
                wp.atomic_add(g_V, j, 6 + d, gj2[d])
                wp.atomic_add(g_q, j, d, g_delta[d])
                wp.atomic_add(g_q, i, d, -g_delta[d])


_ACC = {}  # scalar → the forward kernels' (4·22) × LANES accumulator and HIDDEN × LANES matrix types
for _s in (wp.float32, wp.float64):
    _acc = wp.types.matrix(shape=(4 * N_VALUES, LANES), dtype=_s)
    _pdm = wp.types.matrix(shape=(HIDDEN, LANES), dtype=_s)
    _ACC[_s] = (_acc, _pdm)
    _a1, _a2, _a3 = wp.array(dtype=_s), wp.array2d(dtype=_s), wp.array3d(dtype=_s)
    _i = wp.array(dtype=wp.int32)
    wp.overload(_forward_short_kernel, {"g_begin": int, "keep_weights": int, "full": int, "heads": int, "groups": _i, "offsets": _i,
                                        "dst": _i, "src": _i, "q": _a2, "V": _a2, "vn": _a2, "pd": _a2, "ps": _a2,
                                        "we": _a2, "wo": _a2, "bo": _a1, "acc0": wp.array(dtype=_acc),
                                        "pd0": wp.array(dtype=_pdm), "weights": _a2, "out": _a3})
    wp.overload(_forward_kernel, {"s_begin": int, "keep_weights": int, "segs": _i, "offsets": _i, "dst": _i, "src": _i,
                                  "q": _a2, "V": _a2, "vn": _a2, "pd": _a2, "ps": _a2, "we": _a2, "wo": _a2,
                                  "bo": _a1, "acc0": wp.array(dtype=_acc), "weights": _a2, "out": _a3})
    wp.overload(_backward_kernel, {"s_begin": int, "offsets": _i, "dst": _i, "src": _i, "q": _a2, "V": _a2, "vn": _a2, "pd": _a2,
                                   "ps": _a2, "we": _a2, "wo": _a2, "weights": _a2, "g_out": _a3, "g_w": _a2,
                                   "g_q": _a2, "g_V": _a2, "g_pd": _a2, "g_ps": _a2, "g_we": _a2, "g_wo": _a2,
                                   "g_bo": _a1})


_TYPES_SCALAR = {torch.float32: wp.float32, torch.float64: wp.float64}

THREADS = 2
"""CPU launch threads of :func:`edge_attention` by default (Warp runs a CPU launch on one thread and releases the
GIL; the segments are split into ``THREADS`` ranges of about equal edge counts, one launch per range)."""


def _wp(t, dtype=None):
    return wp.from_torch(t.contiguous(), dtype=dtype, requires_grad=False)


def _segment_ranges(offsets: torch.Tensor, threads: int) -> list[tuple[int, int]]:
    """``threads`` contiguous segment ranges ``[(s_begin, s_end)]`` holding about equal numbers of edges (empty
    ranges dropped; a segment is never split, so each range's outputs are disjoint from the others')."""
    s = offsets.shape[0] - 1
    if threads <= 1 or s <= 1:
        return [(0, s)] if s else []
    off = offsets.cpu().numpy()
    cuts = np.searchsorted(off, np.linspace(0, int(off[-1]), threads + 1)[1:-1], side="left")
    bounds = [0, *sorted({int(min(max(c, 0), s)) for c in cuts}), s]
    return [(b, e) for b, e in zip(bounds[:-1], bounds[1:]) if e > b]


TIMINGS: dict | None = None
"""When a dict: each call adds its launches' thread CPU seconds under ``"<name> cpu"`` (summed over the threads)
and ``"<name> critical"`` (the slowest thread's), ``name`` = ``forward`` / ``backward`` (the benchmark's profile)."""


def _launch_ranges(name, kernel, ranges, head, tail, device) -> None:
    """One ``wp.launch`` of ``kernel`` per segment range, side by side on the CPU launch threads: inputs
    ``[s_begin, *head, *tail(r)]`` for range ``r`` (``tail``: that launch's own outputs)."""
    if len(ranges) > 1:
        wp.load_module(kernel.module, device=device)  # compile / load once, before the threads race to it
    spent = [0.0] * len(ranges)

    def job(r, b, e):
        t = time.thread_time()
        wp.launch(kernel, dim=e - b, inputs=[b, *head, *tail(r)], device=device, record_tape=False)
        spent[r] = time.thread_time() - t

    run_parallel([(lambda r=r, b=b, e=e: job(r, b, e)) for r, (b, e) in enumerate(ranges)])
    if TIMINGS is not None and ranges:
        TIMINGS[f"{name} cpu"] = TIMINGS.get(f"{name} cpu", 0.0) + sum(spent)
        TIMINGS[f"{name} critical"] = TIMINGS.get(f"{name} critical", 0.0) + max(spent)


def _split_segments(offsets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(groups [G·LANES], longs [L])`` int32: the segments of at most :data:`SHORT_EDGES` edges in order, LANES
    per group (the last group padded with −1), and the longer ones."""
    counts = offsets[1:] - offsets[:-1]
    short = counts <= SHORT_EDGES
    ids = torch.nonzero(short).reshape(-1).to(torch.int32)
    pad = (-ids.shape[0]) % LANES
    groups = torch.cat([ids, torch.full((pad,), -1, dtype=torch.int32, device=ids.device)]) if pad else ids
    return groups.contiguous(), torch.nonzero(~short).reshape(-1).to(torch.int32).contiguous()


def _work_ranges(groups, longs, offsets, threads: int) -> list[tuple[int, int, int, int]]:
    """Per launch thread ``(g0, g1, l0, l1)``: contiguous ranges of the groups and of the long segments, cut so
    that the threads' estimated costs (a group: LANES × its longest segment, plus one; a long segment: its
    edges) are about equal. Each segment is evaluated by exactly one launch."""
    counts = (offsets[1:] - offsets[:-1]).to(torch.int64)
    g = groups.shape[0] // LANES
    gc = torch.where(groups >= 0, counts[groups.clamp(min=0).long()], 0).reshape(g, LANES).amax(1) * LANES + 1
    cost = torch.cat([gc, counts[longs.long()]])
    n = cost.shape[0]
    if threads <= 1 or n <= 1:
        cuts = [0, n]
    else:
        cum = torch.cumsum(cost, 0)
        inner = torch.searchsorted(cum, torch.linspace(0, float(cum[-1]), threads + 1)[1:-1].to(cum.dtype))
        cuts = [0, *sorted({int(min(max(c, 0), n)) for c in inner}), n]
    return [(min(a, g), min(b, g), max(a - g, 0), max(b - g, 0)) for a, b in zip(cuts[:-1], cuts[1:]) if b > a]


def _launch_jobs(jobs, keep: int, full: int, heads: int, groups, longs, tail, pd0, w_out, out, device) -> None:
    """The forward's launches, one job per launch thread (its groups, then its long segments), side by side."""
    kernels = [k for k in (_forward_short_kernel, _forward_kernel)]
    if len(jobs) > 1:
        for k in kernels:
            wp.load_module(k.module, device=device)  # compile / load once, before the threads race to it
    spent = [0.0] * len(jobs)

    def job(r, g0, g1, l0, l1):
        t = time.thread_time()
        if g1 > g0:
            wp.launch(_forward_short_kernel, dim=g1 - g0, inputs=[g0, keep, full, heads, groups, *tail, pd0, w_out, out],
                      device=device, record_tape=False)
        if l1 > l0:
            wp.launch(_forward_kernel, dim=l1 - l0, inputs=[l0, keep, longs, *tail, w_out, out], device=device,
                      record_tape=False)
        spent[r] = time.thread_time() - t

    run_parallel([(lambda r=r, j=j: job(r, *j)) for r, j in enumerate(jobs)])
    if TIMINGS is not None and jobs:
        TIMINGS["forward cpu"] = TIMINGS.get("forward cpu", 0.0) + sum(spent)
        TIMINGS["forward critical"] = TIMINGS.get("forward critical", 0.0) + max(spent)


class _EdgeAttention(torch.autograd.Function):
    """Heads padded to 4 (wo [4, H], bo [4]) by the caller; outputs out [S, 4, 22], weights [E, 4] ([0, 4] when
    ``keep`` is False and nothing needs a gradient: inference skips them)."""

    @staticmethod
    def forward(ctx, offsets, dst, src, q, V, pd, ps, we, wo, bo, keep, threads, grad, full, heads, buf):
        s, e = offsets.shape[0] - 1, dst.shape[0]
        device = _warp.device_of(q)  # starts Warp's runtime before any wp.from_torch
        keep = keep or grad  # the backward reads the normalised weights
        vn = torch.linalg.vector_norm(V.detach().reshape(-1, 3, 3), dim=-1).contiguous()  # [Nn, 3]
        weights = torch.empty(e if keep else 0, 4, dtype=q.dtype, device=q.device)
        out = torch.empty(s, 4, N_VALUES, dtype=q.dtype, device=q.device) if buf is None else buf  # all written
        if s:
            acc_t, pdm_t = _ACC[_TYPES_SCALAR[q.dtype]]
            acc0 = torch.zeros(1, 4 * N_VALUES, LANES, dtype=q.dtype, device=q.device)
            pd0 = torch.zeros(1, HIDDEN, LANES, dtype=q.dtype, device=q.device)
            w_out = _wp(weights) if keep else wp.zeros((1, 4), dtype=_TYPES_SCALAR[q.dtype], device=device)
            tail = [_wp(offsets), _wp(dst), _wp(src), _wp(q), _wp(V), _wp(vn), _wp(pd), _wp(ps), _wp(we), _wp(wo),
                    _wp(bo), _wp(acc0, acc_t)]
            groups, longs = _split_segments(offsets)
            jobs = _work_ranges(groups, longs, offsets, 1 if device.is_cuda else threads)
            _launch_jobs(jobs, int(keep), int(full), int(heads), _wp(groups), _wp(longs), tail, _wp(pd0, pdm_t), w_out, _wp(out), device)
        ctx.threads = threads
        if grad:
            ctx.save_for_backward(offsets, dst, src, q, V, vn, pd, ps, we, wo, weights)
        return out, weights

    @staticmethod
    def backward(ctx, g_out, g_w):
        offsets, dst, src, q, V, vn, pd, ps, we, wo, weights = ctx.saved_tensors
        device = _warp.device_of(q)
        g_out = torch.zeros(offsets.shape[0] - 1, 4, N_VALUES, dtype=q.dtype, device=q.device) \
            if g_out is None else g_out.contiguous()
        g_w = torch.zeros_like(weights) if g_w is None else g_w.contiguous()
        ranges = _segment_ranges(offsets, 1 if device.is_cuda else ctx.threads) if dst.shape[0] else []
        # one set of gradient buffers per launch (CPU atomics are plain adds: concurrent launches must not share
        # them), summed afterwards in range order
        sets = [[torch.zeros_like(x) for x in (q, V, pd, ps, we, wo)] + [torch.zeros(4, dtype=q.dtype,
                                                                                      device=q.device)]
                for _ in range(max(len(ranges), 1))]
        if ranges:
            head = [_wp(offsets), _wp(dst), _wp(src), _wp(q), _wp(V), _wp(vn), _wp(pd), _wp(ps), _wp(we), _wp(wo),
                    _wp(weights), _wp(g_out), _wp(g_w)]
            _launch_ranges("backward", _backward_kernel, ranges, head, lambda r: [_wp(g) for g in sets[r]], device)
        grads = sets[0]
        for extra in sets[1:]:
            for g, x in zip(grads, extra):
                g.add_(x)
        return (None, None, None, *grads, None, None, None, None, None, None)


def _finite(x: torch.Tensor) -> bool:
    """All entries finite (one reduction pass: a NaN propagates through amax, ±inf shows in amin / amax)."""
    if x.numel() == 0:
        return True
    lo, hi = torch.aminmax(x.detach())
    return bool(torch.isfinite(lo) & torch.isfinite(hi))


def _check(offsets, dst, src, q, V, pd, ps, we, wo, bo, graph: bool = True) -> None:
    e = dst.shape[0]
    nn_ = q.shape[0]
    if offsets.dim() != 1 or offsets.shape[0] < 1 or int(offsets[0]) != 0 or int(offsets[-1]) != e:
        raise ValueError(f"offsets: expected [S + 1] rising from 0 to the {e} edges, got {list(offsets.shape)}")
    if src.shape != dst.shape or dst.dim() != 1:
        raise ValueError(f"dst/src: expected two [E] index vectors, got {list(dst.shape)}, {list(src.shape)}")
    if graph:
        if bool((offsets[1:] < offsets[:-1]).any()):
            raise ValueError("offsets: must be non-decreasing")
        if e and (int(torch.minimum(dst, src).min()) < 0 or int(torch.maximum(dst, src).max()) >= nn_):
            raise ValueError(f"dst/src: node indices must lie in [0, {nn_})")
    hidden = we.shape[0]
    for name, x, shape in (("q", q, (nn_, 3)), ("V", V, (nn_, 9)), ("pd", pd, (nn_, hidden)),
                           ("ps", ps, (nn_, hidden)), ("we", we, (hidden, N_INVARIANTS)),
                           ("wo", wo, (wo.shape[0], hidden)), ("bo", bo, (wo.shape[0],))):
        if tuple(x.shape) != shape:
            raise ValueError(f"{name}: expected shape {list(shape)}, got {list(x.shape)}")
        if x.dtype != q.dtype or x.device != q.device:
            raise TypeError(f"{name}: expected {q.dtype} on {q.device}, got {x.dtype} on {x.device}")
    if q.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"q: need float32 or float64, got {q.dtype}")
    if not 1 <= hidden <= HIDDEN:  # (HIDDEN = max(HIDDEN_SIZES))
        raise ValueError(f"we: the attention MLP's hidden width must be 1…{HIDDEN}, got {hidden}")
    if not 1 <= wo.shape[0] <= MAX_HEADS:
        raise ValueError(f"wo: 1…{MAX_HEADS} heads, got {wo.shape[0]}")
    for name, x in (("q", q), ("V", V), ("pd", pd), ("ps", ps)):
        if not _finite(x):
            raise ValueError(f"{name}: contains NaN or inf")


def edge_attention(offsets: torch.Tensor, dst: torch.Tensor, src: torch.Tensor, q: torch.Tensor, V: torch.Tensor,
                   pd: torch.Tensor, ps: torch.Tensor, we: torch.Tensor, wo: torch.Tensor,
                   bo: torch.Tensor, *, need_weights: bool = True, threads: int | None = None,
                   check_graph: bool = True, colour_only: bool = False,
                   out_buffer: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The fused per-edge attention of one layer (module docstring).

    Args:
        offsets ``[S + 1]`` CSR segment bounds; dst, src ``[E]`` node ids of each edge (edges sorted by segment);
        q ``[Nn, 3]`` node positions (m); V ``[Nn, 3, 3]`` or ``[Nn, 9]`` vector channels; pd, ps ``[Nn, H]``;
        we ``[H, 10]``; wo ``[M, H]``; bo ``[M]``.
        need_weights: False → the second output is ``None`` (the kernel then skips the normalised weights unless
            autograd needs them for the backward); the first output is the same either way.
        threads: CPU launch threads (default :data:`THREADS`; 1 on CUDA); the result does not depend on it (each
            segment is computed by one launch, the backward sums per-launch gradient buffers).
        check_graph: False skips the O(E) checks of the indices (a caller that built the graph itself).
        colour_only: the colour-transport form (W's T_ij): the logits depend on the distance alone (``we[:, 1:]``
            must be 0) and only values 3…5 (the aggregate of V_j's first channel) are used — without a gradient the
            kernel then skips the other invariants and values (left 0) and the unused heads; with one, the full form.
        out_buffer: a contiguous ``[S, 4, 22]`` tensor of q's dtype and device that the kernel writes into (its
            contents are overwritten; the first output is a view of it), so that a caller evaluating several layers
            does not fault in a fresh output each time; only without a gradient.

    Returns ``(out [S, M, 22], weights [E, M] or None)``, differentiable in q, V, pd, ps, we, wo and bo.
    """
    V9 = V.reshape(V.shape[0], -1)
    _check(offsets, dst, src, q, V9, pd, ps, we, wo, bo, graph=check_graph)
    if out_buffer is not None and (tuple(out_buffer.shape) != (offsets.shape[0] - 1, MAX_HEADS, N_VALUES)
                                   or out_buffer.dtype != q.dtype or out_buffer.device != q.device
                                   or not out_buffer.is_contiguous()):
        raise ValueError(f"out_buffer: expected a contiguous [{offsets.shape[0] - 1}, {MAX_HEADS}, {N_VALUES}] "
                         f"{q.dtype} tensor on {q.device}, got {list(out_buffer.shape)} {out_buffer.dtype}")
    if colour_only and bool((we[:, 1:] != 0).any()):
        raise ValueError("colour_only: the logits must depend on the distance alone (we[:, 1:] == 0)")
    threads = THREADS if threads is None else int(threads)
    if threads < 1:
        raise ValueError(f"threads: must be ≥ 1, got {threads}")
    i32 = lambda x: x.to(torch.int32).contiguous()  # noqa: E731
    grad = torch.is_grad_enabled() and any(x.requires_grad for x in (q, V, pd, ps, we, wo, bo))
    m = wo.shape[0]
    pad = MAX_HEADS - m  # the kernel always runs 4 heads; padded heads are dropped from the outputs
    wo4 = torch.nn.functional.pad(wo, (0, 0, 0, pad)) if pad else wo
    bo4 = torch.nn.functional.pad(bo, (0, pad)) if pad else bo
    hpad = (-we.shape[0]) % 4  # the kernels evaluate four hidden units per pass (padded units: silu(0)·0 = 0)
    if hpad:
        pd, ps = (torch.nn.functional.pad(x, (0, hpad)) for x in (pd, ps))
        we = torch.nn.functional.pad(we, (0, 0, 0, hpad))
        wo4 = torch.nn.functional.pad(wo4, (0, hpad))
    full = not (colour_only and not grad)  # with a gradient the full form (its backward is the full one's)
    if out_buffer is not None and grad:
        raise ValueError("out_buffer: only without a gradient (autograd keeps the output)")
    out, weights = _EdgeAttention.apply(i32(offsets), i32(dst), i32(src), q.contiguous(), V9.contiguous(),
                                        pd.contiguous(), ps.contiguous(), we.contiguous(), wo4.contiguous(),
                                        bo4.contiguous(), bool(need_weights), threads, grad, full, m, out_buffer)
    if pad:
        out = out[:, :m]
        weights = weights[:, :m]
    return out, (weights if need_weights else None)


def _normalized_dot(a, b, eps: float = EPS_DOT):
    return (a * b).sum(-1) / (torch.linalg.vector_norm(a, dim=-1) * torch.linalg.vector_norm(b, dim=-1) + eps)


def edge_invariants(q, V, dst, src):
    """Torch: ``(delta [E, 3], inv [E, 10])`` of the edges (the layer's Eq. edge-geometry)."""
    delta = q[src] - q[dst]
    d = torch.linalg.vector_norm(delta, dim=-1, keepdim=True)
    Vi, Vj = V[dst], V[src]
    inv = torch.cat([d, _normalized_dot(Vi, Vj), _normalized_dot(Vi, delta[:, None, :]),
                     _normalized_dot(Vj, delta[:, None, :])], 1)
    return delta, inv


def edge_attention_reference(offsets, dst, src, q, V, pd, ps, we, wo, bo, *, need_weights: bool = True,
                             threads: int | None = None, check_graph: bool = True, colour_only: bool = False,
                             out_buffer: torch.Tensor | None = None):
    """Pure-torch twin of :func:`edge_attention` (autograd; materialises the per-edge tensors; the keywords as
    there: ``need_weights=False`` gives ``None`` weights; ``threads``, ``check_graph``, ``colour_only`` (all
    values are computed) and ``out_buffer`` (a new tensor is returned) change nothing)."""
    from kernels.knn_attention import segment_attention_reference

    V3 = V.reshape(V.shape[0], 3, 3)
    dst, src = dst.long(), src.long()
    delta, inv = edge_invariants(q, V3, dst, src)
    hidden = pd[dst] + ps[src] + inv @ we.T
    logits = torch.nn.functional.silu(hidden) @ wo.T + bo
    values = torch.cat([delta, V3[src].reshape(-1, 9), inv], 1)
    out, weights = segment_attention_reference(offsets.long(), logits, values)
    return out, (weights if need_weights else None)
