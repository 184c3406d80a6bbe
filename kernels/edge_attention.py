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

Layout of the forward for speed on the CPU (AVX2): every per-edge quantity is a vector of LANES = 8 edges
(Warp vector types; the loops over lanes vectorise, including e^x, which is written in plain arithmetic for
float32 — `_exp`, within float32 rounding of libm's; float64 uses libm). One thread takes a group of 8 lanes:
8 segments of at most 32 edges (kNN, splat ← part, part ← part) one per lane, step t evaluating edge t of
each (shorter segments masked), or one long segment (a part's splats) split into 8 contiguous parts whose
per-lane online softmaxes are merged at the end. Each lane keeps its own running max, total and weighted values,
so nothing is summed across lanes per step. The hidden units run four at a time (independent dependency chains);
a one-edge segment skips the MLP (its weights are 1). Warp compiles these lane loops mostly to scalar code, so on
an AVX2 CPU the float32 forward runs the same arithmetic, operation for operation, as a native 8-wide body
(:mod:`kernels.edge_attention_simd`, switched by :data:`EDGE8`; the same bits, tested). Every segment is evaluated by one thread with its own
lane, so the forward does not depend on the number of launch threads. ``colour_only`` (W's colour transport,
inference) skips the invariants other than d, V_j's channels 1-2 and unused heads.

CPU threads: Warp runs a CPU launch on one thread and releases the GIL, so the groups are split into ranges
of guided sizes by cost (large first), which ``threads`` launch threads take one after the other, each the next
one free (``kernels._threads``' pool; a thread slowed by a busy core takes fewer). The
backward (one thread per segment, scalar) gives each launch its own gradient buffers (CPU atomics are plain
adds) and sums them. Inference (``need_weights=False``, no gradient) skips the normalised weights. About
0.14 µs of CPU per edge forward at H = 8 and 0.24 µs at H = 32 (the 1.0 M edges of a 50k-splat layer,
loaded machine; the fourth session's per-segment scalar kernel: 0.34 / 0.70 µs); the AVX2 body at H = 16
≈ 0.10 µs (0.17 µs for the Warp lane loops, same run, load 5).
:func:`edge_attention_reference` is the torch twin (the layer's former formulation, autograd); both are
generic over float32/float64.
"""

from __future__ import annotations

import threading
import time
import weakref
from typing import Any

import torch
import warp as wp

from wamwarp import _warp

from ._threads import run_dynamic, run_parallel, split_by_cost, split_guided
from .edge_attention_simd import edge8_compiled, forward8_kernel

__all__ = ["edge_attention", "edge_attention_reference", "N_VALUES", "N_INVARIANTS", "MAX_HEADS", "THREADS"]

N_INVARIANTS = 10
N_VALUES = 3 + 9 + N_INVARIANTS
MAX_HEADS = 4
HIDDEN = 32
"""The kernels' largest hidden width (the forward keeps the destination nodes' pd rows in a HIDDEN × LANES
matrix); a width that is not a multiple of 4 is zero-padded (padded units contribute silu(0)·0 = 0)."""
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
    """⟨a, b⟩_n per lane, a and b both lane vectors per component."""
    return wp.cw_div(wp.cw_mul(ax, bx) + wp.cw_mul(ay, by) + wp.cw_mul(az, bz), wp.cw_mul(na, nb) + eps)


@wp.func
def _gather(a: wp.array2d(dtype=Any), jl: Any, c: int, z: Any):
    """The lane vector of ``a[jl[l], c]`` (``z``: a zero lane vector of the scalar type)."""
    r = z
    for l in range(LANES):
        r[l] = a[jl[l], c]
    return r


@wp.func
def _silu_unit(pk: Any, pdk: Any, we: wp.array2d(dtype=Any), k: int, dn: Any, x1: Any, x2: Any, x3: Any, x4: Any,
               x5: Any, x6: Any, x7: Any, x8: Any, x9: Any, ones: Any):
    """silu of hidden unit k per lane, hidden = ps_jk + pd_ik + Σ_c We_kc inv_c (summed as a tree: a short
    dependency chain)."""
    h = (pk + pdk) + ((we[k, 0] * dn + we[k, 1] * x1) + (we[k, 2] * x2 + we[k, 3] * x3)) \
        + (((we[k, 4] * x4 + we[k, 5] * x5) + (we[k, 6] * x6 + we[k, 7] * x7)) + (we[k, 8] * x8 + we[k, 9] * x9))
    return wp.cw_div(h, _lanes_exp(-h) + ones)


SHORT_EDGES = 4 * LANES
"""Segments with at most this many edges take one lane of :func:`_forward_kernel` (LANES segments per thread);
a longer one (a part's splats) is split over the LANES lanes of one thread, whose partial softmaxes are merged."""


@wp.kernel(enable_backward=False)
def _forward_kernel(
    g_begin: int,  # first group of this launch
    keep_weights: int,  # 0: skip the normalised weights (inference: nothing reads them)
    full: int,  # 0: the colour-transport form (logits from d alone, only values 3…5 aggregated; module docstring)
    heads: int,  # heads actually used (≤ 4; the others' outputs are left 0)
    lane_seg: wp.array(dtype=wp.int32),  # [G·LANES] each lane's segment (−1: an unused lane)
    lane_first: wp.array(dtype=wp.int32),  # [G·LANES] its first edge
    lane_count: wp.array(dtype=wp.int32),  # [G·LANES] and number of edges
    merged: wp.array(dtype=wp.int32),  # [G] 1: the group's lanes share one (long) segment, merged at the end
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
    """A group of LANES lanes per thread; step t evaluates edge t of each lane's range (a segment, or a part of a
    long one), lanes whose range is shorter masked; each lane keeps its own online softmax (running max, total,
    weighted values), so nothing is summed across lanes but in the final merge of a long segment's parts."""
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
        sg = lane_seg[g * LANES + l]
        seg[l] = sg
        if sg >= 0:
            a = lane_first[g * LANES + l]
            first[l] = a
            count[l] = lane_count[g * LANES + l]
            steps = wp.max(steps, count[l])
            if count[l] > 0:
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
        u3 = lane0  # V_j's channels 1 and 2 and |V_j,c| (only the full form reads them)
        u4 = lane0
        u5 = lane0
        u6 = lane0
        u7 = lane0
        u8 = lane0
        nj0 = lane0
        nj1 = lane0
        nj2 = lane0
        # one lane vector gathered at a time (not 15 half-built ones: register spills)
        dx = _gather(q, jl, 0, lane0) - qi0
        dy = _gather(q, jl, 1, lane0) - qi1
        dz = _gather(q, jl, 2, lane0) - qi2
        u0 = _gather(V, jl, 0, lane0)
        u1 = _gather(V, jl, 1, lane0)
        u2 = _gather(V, jl, 2, lane0)
        if full != 0:
            u3 = _gather(V, jl, 3, lane0)
            u4 = _gather(V, jl, 4, lane0)
            u5 = _gather(V, jl, 5, lane0)
            u6 = _gather(V, jl, 6, lane0)
            u7 = _gather(V, jl, 7, lane0)
            u8 = _gather(V, jl, 8, lane0)
            nj0 = _gather(vn, jl, 0, lane0)
            nj1 = _gather(vn, jl, 1, lane0)
            nj2 = _gather(vn, jl, 2, lane0)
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
            x1 = _lanes_nd(w0, w1, w2, u0, u1, u2, ni0, nj0, eps)
            x2 = _lanes_nd(w3, w4, w5, u3, u4, u5, ni1, nj1, eps)
            x3 = _lanes_nd(w6, w7, w8, u6, u7, u8, ni2, nj2, eps)
            x4 = _lanes_nd(w0, w1, w2, dx, dy, dz, ni0, dn, eps)
            x5 = _lanes_nd(w3, w4, w5, dx, dy, dz, ni1, dn, eps)
            x6 = _lanes_nd(w6, w7, w8, dx, dy, dz, ni2, dn, eps)
            x7 = _lanes_nd(u0, u1, u2, dx, dy, dz, nj0, dn, eps)
            x8 = _lanes_nd(u3, u4, u5, dx, dy, dz, nj1, dn, eps)
            x9 = _lanes_nd(u6, u7, u8, dx, dy, dz, nj2, dn, eps)
        lg0 = _splat(lane0, bo[0])
        lg1 = _splat(lane0, bo[1])
        lg2 = _splat(lane0, bo[2])
        lg3 = _splat(lane0, bo[3])
        if steps > 1:  # one-edge segments' weights are 1 whatever their logits
            for kb in range(0, hh, 4):  # four independent units per pass (hh is a multiple of 4)
                for u in range(4):
                    k = kb + u
                    pk = _gather(ps, jl, k, lane0)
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
    if merged[g] != 0:  # the lanes hold parts of one segment: merge their softmaxes (max, then rescaled sums)
        sg = seg[0]
        used = lane0
        for l in range(LANES):
            if count[l] > 0:
                used[l] = one
        for m in range(4):
            top = big[0]
            for l in range(LANES):
                if count[l] > 0:
                    top = wp.max(top, mx[m, l])
            f = wp.cw_mul(_lanes_exp(mx[m] - _splat(lane0, top)), used)
            inv_total = zero
            if m < heads:
                inv_total = one / wp.dot(total[m], f)
            for c in range(N_VALUES):
                out[sg, m, c] = wp.dot(acc[22 * m + c], f) * inv_total
            if keep_weights != 0:
                for l in range(LANES):
                    for t in range(count[l]):
                        e = first[l] + t
                        if m < heads:
                            weights[e, m] = _exp(weights[e, m] - top) * inv_total
                        else:
                            weights[e, m] = zero  # an unused head (read by the backward: it contributes 0)
        return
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
    wp.overload(_forward_kernel, {"g_begin": int, "keep_weights": int, "full": int, "heads": int, "lane_seg": _i,
                                  "lane_first": _i, "lane_count": _i, "merged": _i, "dst": _i, "src": _i, "q": _a2,
                                  "V": _a2, "vn": _a2, "pd": _a2, "ps": _a2, "we": _a2, "wo": _a2, "bo": _a1,
                                  "acc0": wp.array(dtype=_acc), "pd0": wp.array(dtype=_pdm), "weights": _a2,
                                  "out": _a3})
    wp.overload(_backward_kernel, {"s_begin": int, "offsets": _i, "dst": _i, "src": _i, "q": _a2, "V": _a2, "vn": _a2, "pd": _a2,
                                   "ps": _a2, "we": _a2, "wo": _a2, "weights": _a2, "g_out": _a3, "g_w": _a2,
                                   "g_q": _a2, "g_V": _a2, "g_pd": _a2, "g_ps": _a2, "g_we": _a2, "g_wo": _a2,
                                   "g_bo": _a1})


EDGE8 = True
"""The float32 CPU forward on 8-wide AVX2 vectors (:mod:`kernels.edge_attention_simd`) where the CPU has them.
False runs the Warp kernel there too: the same outputs, bit for bit (``tests/test_edge_attention.py`` compares the
two), slower."""


def _use_edge8(device, dtype) -> bool:
    """Whether a forward launch of ``dtype`` on ``device`` takes the AVX2 body
    (:func:`kernels.edge_attention_simd.forward8_kernel`)."""
    if not EDGE8 or dtype != torch.float32 or not device.is_cpu:
        return False
    return edge8_compiled(device)


_TYPES_SCALAR = {torch.float32: wp.float32, torch.float64: wp.float64}

THREADS = 2
"""CPU launch threads of :func:`edge_attention` by default (Warp runs a CPU launch on one thread and releases the
GIL; the segments are split into ``THREADS`` ranges of about equal edge counts, one launch per range)."""


def _wp(t, dtype=None):
    return wp.from_torch(t.contiguous(), dtype=dtype, requires_grad=False)


def _segment_ranges(offsets: torch.Tensor, threads: int) -> list[tuple[int, int]]:
    """``threads`` contiguous segment ranges ``[(s_begin, s_end)]`` holding about equal numbers of edges (empty
    ranges dropped; a segment is never split, so each range's outputs are disjoint from the others')."""
    return split_by_cost(offsets, threads)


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


def _lane_tables(offsets: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The forward's groups of LANES lanes: ``(lane_seg, lane_first, lane_count [G·LANES], merged [G])`` int32.
    The segments of at most :data:`SHORT_EDGES` edges one per lane, in order (the last group padded with unused
    lanes: segment −1, no edges); then each longer segment as one group, its edges split into LANES near-equal
    contiguous parts (``merged`` 1)."""
    counts = (offsets[1:] - offsets[:-1]).long()
    start = offsets[:-1].long()
    short = counts <= SHORT_EDGES
    sid = torch.nonzero(short).reshape(-1)
    pad = (-sid.shape[0]) % LANES
    fill = lambda x, v: torch.cat([x, torch.full((pad,), v, dtype=x.dtype, device=x.device)])  # noqa: E731
    lid = torch.nonzero(~short).reshape(-1)
    part = torch.arange(LANES, device=offsets.device)
    base, rem = (counts[lid] // LANES)[:, None], (counts[lid] % LANES)[:, None]
    l_count = base + (part < rem).long()  # [L, LANES]
    l_first = start[lid][:, None] + part * base + torch.minimum(part, rem)
    tables = (torch.cat([fill(sid, -1), lid.repeat_interleave(LANES)]),
              torch.cat([fill(start[sid], 0), l_first.reshape(-1)]),
              torch.cat([fill(counts[sid], 0), l_count.reshape(-1)]),
              torch.cat([torch.zeros((sid.shape[0] + pad) // LANES, dtype=torch.long, device=offsets.device),
                         torch.ones(lid.shape[0], dtype=torch.long, device=offsets.device)]))
    return tuple(t.to(torch.int32).contiguous() for t in tables)


_LAST_TABLES: list = [None, None, None, {}]
"""``[weakref to the offsets tensor, its version, its tables, their work ranges by thread count]`` of the last
forward call: W's layers call the kernel with one graph four times, so the tables (and the launch split) are
built once per step."""


def _cached_lane_tables(offsets: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """:func:`_lane_tables` of ``offsets``, reused when the same tensor object, unmodified (its version counter
    unchanged), was the last call's."""
    ref, version, tables = _LAST_TABLES[:3]
    if ref is not None and ref() is offsets and version == offsets._version:
        return tables
    tables = _lane_tables(offsets)
    _LAST_TABLES[:] = [weakref.ref(offsets), offsets._version, tables, {}]
    return tables


def _cached_work_ranges(tables: tuple[torch.Tensor, ...], threads: int) -> list[tuple[int, int]]:
    """:func:`_work_ranges` of the lane tables, kept with them when they are :func:`_cached_lane_tables`' own."""
    if len(_LAST_TABLES) < 4 or _LAST_TABLES[2] is not tables:
        return _work_ranges(tables[2], threads)
    ranges = _LAST_TABLES[3]
    if threads not in ranges:
        ranges[threads] = _work_ranges(tables[2], threads)
    return ranges[threads]


def _work_ranges(lane_count: torch.Tensor, threads: int) -> list[tuple[int, int]]:
    """Contiguous ranges of the groups for ``threads`` launch threads, by estimated cost (LANES × the group's
    longest lane, plus one): guided sizes (:func:`kernels._threads.split_guided`, large ranges first), taken by
    whichever launch thread is free. Each group, so each segment, is evaluated by exactly one launch."""
    cost = lane_count.reshape(-1, LANES).long().amax(1) * LANES + 1
    return split_guided(torch.cat([cost.new_zeros(1), torch.cumsum(cost, 0)]), threads)


def _launch_jobs(jobs, threads, head, tail, device, kernel=None) -> None:
    """The forward's launches (``jobs``: group ranges) of ``kernel`` (default :func:`_forward_kernel`) on ``threads``
    launch threads, each taking the next range not yet taken (:func:`kernels._threads.run_dynamic`); inputs
    ``[g0, *head, *tail]``."""
    kernel = _forward_kernel if kernel is None else kernel
    if len(jobs) > 1:
        wp.load_module(kernel.module, device=device)  # compile / load once, before the threads race to it
    spent: dict[int, float] = {}

    def job(j):
        t = time.thread_time()
        wp.launch(kernel, dim=j[1] - j[0], inputs=[j[0], *head, *tail], device=device, record_tape=False)
        me = threading.get_ident()
        spent[me] = spent.get(me, 0.0) + time.thread_time() - t

    run_dynamic(job, jobs, threads)
    if TIMINGS is not None and jobs:
        TIMINGS["forward cpu"] = TIMINGS.get("forward cpu", 0.0) + sum(spent.values())
        TIMINGS["forward critical"] = TIMINGS.get("forward critical", 0.0) + max(spent.values())


class _EdgeAttention(torch.autograd.Function):
    """Heads padded to 4 (wo [4, H], bo [4]) by the caller; outputs out [S, 4, 22], weights [E, 4] ([0, 4] when
    ``keep`` is False and nothing needs a gradient: inference skips them)."""

    @staticmethod
    def forward(ctx, offsets, dst, src, q, V, pd, ps, we, wo, bo, keep, threads, grad, full, heads, buf, vn=None):
        s, e = offsets.shape[0] - 1, dst.shape[0]
        device = _warp.device_of(q)  # starts Warp's runtime before any wp.from_torch
        keep = keep or grad  # the backward reads the normalised weights
        if vn is None:
            vn = _channel_norms(V)  # [Nn, 3]
        weights = torch.empty(e if keep else 0, 4, dtype=q.dtype, device=q.device)
        out = torch.empty(s, 4, N_VALUES, dtype=q.dtype, device=q.device) if buf is None else buf  # all written
        if s:
            acc_t, pdm_t = _ACC[_TYPES_SCALAR[q.dtype]]
            acc0 = torch.zeros(1, 4 * N_VALUES, LANES, dtype=q.dtype, device=q.device)
            pd0 = torch.zeros(1, HIDDEN, LANES, dtype=q.dtype, device=q.device)
            w_out = _wp(weights) if keep else wp.zeros((1, 4), dtype=_TYPES_SCALAR[q.dtype], device=device)
            tables = _cached_lane_tables(offsets)
            head = [int(keep), int(full), int(heads), *(_wp(t) for t in tables)]
            tail = [_wp(dst), _wp(src), _wp(q), _wp(V), _wp(vn), _wp(pd), _wp(ps), _wp(we), _wp(wo), _wp(bo),
                    _wp(acc0, acc_t), _wp(pd0, pdm_t), w_out, _wp(out)]
            threads = 1 if device.is_cuda else threads
            kernel = forward8_kernel if _use_edge8(device, q.dtype) else _forward_kernel
            if kernel is forward8_kernel:
                tail = tail[:10] + tail[12:]  # without the Warp kernel's zero accumulators acc0 and pd0
            _launch_jobs(_cached_work_ranges(tables, threads), threads, head, tail, device, kernel)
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
        return (None, None, None, *grads, None, None, None, None, None, None, None)


def _channel_norms(V: torch.Tensor) -> torch.Tensor:
    """``[Nn, 3]`` norms of the three vector channels of ``V`` ``[Nn, 9]`` / ``[Nn, 3, 3]`` (no gradient)."""
    return torch.linalg.vector_norm(V.detach().reshape(-1, 3, 3), dim=-1).contiguous()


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
        if e:
            counts = (offsets[1:] - offsets[:-1]).long()
            head = dst[offsets[:-1].long().clamp(max=e - 1)].repeat_interleave(counts)
            if not torch.equal(head, dst.to(head.dtype)):
                raise ValueError("dst: all edges of a segment must share their destination node")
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
    if not 1 <= hidden <= HIDDEN:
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
                   out_buffer: torch.Tensor | None = None,
                   channel_norms: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The fused per-edge attention of one layer (module docstring).

    Args:
        offsets ``[S + 1]`` CSR segment bounds; dst, src ``[E]`` node ids of each edge (edges sorted by segment,
        all edges of a segment with one destination node);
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
        channel_norms: ``[Nn, 3]`` the norms of V's three channels (``torch.linalg.vector_norm`` of each), when
            the caller has them (W's inference computes them in its parallel node blocks); only without a
            gradient. Default: computed here.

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
    if channel_norms is not None:
        if grad:
            raise ValueError("channel_norms: only without a gradient (the backward recomputes nothing)")
        if tuple(channel_norms.shape) != (q.shape[0], 3) or channel_norms.dtype != q.dtype \
                or channel_norms.device != q.device or not channel_norms.is_contiguous():
            raise ValueError(f"channel_norms: expected a contiguous [{q.shape[0]}, 3] {q.dtype} tensor on "
                             f"{q.device}, got {list(channel_norms.shape)} {channel_norms.dtype}")
    out, weights = _EdgeAttention.apply(i32(offsets), i32(dst), i32(src), q.contiguous(), V9.contiguous(),
                                        pd.contiguous(), ps.contiguous(), we.contiguous(), wo4.contiguous(),
                                        bo4.contiguous(), bool(need_weights), threads, grad, full, m, out_buffer,
                                        channel_norms)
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
                             out_buffer: torch.Tensor | None = None, channel_norms: torch.Tensor | None = None):
    """Pure-torch twin of :func:`edge_attention` (autograd; materialises the per-edge tensors; the keywords as
    there: ``need_weights=False`` gives ``None`` weights; ``threads``, ``check_graph``, ``colour_only`` (all
    values are computed), ``out_buffer`` (a new tensor is returned) and ``channel_norms`` (the twin takes V's
    norms from V) change nothing)."""
    from kernels.knn_attention import segment_attention_reference

    V3 = V.reshape(V.shape[0], 3, 3)
    dst, src = dst.long(), src.long()
    delta, inv = edge_invariants(q, V3, dst, src)
    hidden = pd[dst] + ps[src] + inv @ we.T
    logits = torch.nn.functional.silu(hidden) @ wo.T + bo
    values = torch.cat([delta, V3[src].reshape(-1, 9), inv], 1)
    out, weights = segment_attention_reference(offsets.long(), logits, values)
    return out, (weights if need_weights else None)
