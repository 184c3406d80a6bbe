"""The AVX2 body of the edge-attention forward (:mod:`kernels.edge_attention`): C++ text for ``wp.func_native``.

``EDGE8_SNIPPET`` (with the 8-lane types, wp::max / wp::min and the 8×8 transpose of
:mod:`kernels.raster_common` filled in) evaluates one group of 8 lanes of ``_forward_kernel`` (float32) on real 8-wide vectors (clang
vector extensions and x86 builtins; Warp's JIT has no ``<immintrin.h>``): the same per-lane arithmetic as the Warp
code, operation for operation and in its order — the sums as the Warp expressions group them, divisions as
divisions, ``_exp`` (clamp, rint, the two-part ln 2, the degree-7 Taylor polynomial, the exponent bits) and the
NaN rule of ``wp::max`` / ``wp::min`` — and no FMA contraction in these builds, so every output has the Warp
kernel's bits (``tests/test_edge_attention.py`` compares the two on every path: full and colour forms, merged
long segments, one-edge groups, 1–4 heads, kept weights). The Warp kernel compiles its 8-lane loops mostly to
scalar code; this body is what they were written to be. ``EDGE8_COND`` is the preprocessor test (AVX2 on a CPU);
elsewhere the snippet returns 0 and the caller runs the Warp kernel (``EDGE8_PROBE`` tells which, once).

Parameters (the stub's names): ``g`` the group; ``keep_weights``, ``full``, ``heads``, the lane tables and the
node / weight arrays as the Warp kernel's (all contiguous float32 / int32); returns 1 where compiled in.

A Warp module of its own (a change here recompiles only this), with :func:`forward8_kernel` (the launch) and
:func:`edge8_compiled` (the probe).
"""

import warp as wp

from wamwarp import _warp  # noqa: F401  (kernel cache)

from .raster_common import F8_MINMAX, F8_TRANSPOSE, F8_TYPES

__all__ = ["EDGE8_COND", "EDGE8_SNIPPET", "EDGE8_PROBE", "forward8_kernel", "edge8_compiled"]

EDGE8_COND = "(defined(__AVX2__) && !defined(__CUDA_ARCH__))"

EDGE8_PROBE = r"""
#if WW_EDGE8
    return 1;
#else
    return 0;
#endif
"""

EDGE8_SNIPPET = r"""
#if WW_EDGE8
WW_F8_TYPES
    const f8 zero8 = {};
    const f8 one8 = zero8 + 1.0f;
    const f8 big8 = zero8 + (float)-3.0e38;
    const f8 eps8 = zero8 + (float)1e-06;
WW_F8_MINMAX
    // _exp of kernels.edge_attention, per lane and for one float
    f8 K_lo = zero8 - 87.0f, K_hi = zero8 + 88.0f, K_log2e = zero8 + (float)1.4426950408889634,
             K_ln2a = zero8 + (float)0.693145751953125, K_ln2b = zero8 + (float)1.428606765330187e-06,
             K_c2 = zero8 + (float)0.5, K_c3 = zero8 + (float)0.16666667, K_c4 = zero8 + (float)0.041666668,
             K_c5 = zero8 + (float)0.008333334, K_c6 = zero8 + (float)0.0013888889,
             K_c7 = zero8 + (float)0.0001984127;
    i8 K_127 = (i8){} + 127;
    // the constants as opaque register values (the empty asm): kept in registers or spilled to the stack instead
    // of reloaded from the constant pool through a 64-bit address at every use (two instructions each)
#define WW_OPAQUE(x) __asm__("" : "+x"(x))
    WW_OPAQUE(K_lo); WW_OPAQUE(K_hi); WW_OPAQUE(K_log2e); WW_OPAQUE(K_ln2a); WW_OPAQUE(K_ln2b); WW_OPAQUE(K_c2);
    WW_OPAQUE(K_c3); WW_OPAQUE(K_c4); WW_OPAQUE(K_c5); WW_OPAQUE(K_c6); WW_OPAQUE(K_c7); WW_OPAQUE(K_127);
    auto exp8 = [&](f8 x) {
        // wp::clamp(x, lo, hi) = fmin(fmax(lo, x), hi): vmaxps(x, lo) is fmax(lo, x) with its NaN rule (a NaN x
        // gives lo), and the result is never NaN, so vminps is fmin there
        x = __builtin_ia32_minps256(__builtin_ia32_maxps256(x, K_lo), K_hi);
        const f8 n = __builtin_ia32_roundps256(x * K_log2e, 4);
        f8 f = x - n * K_ln2a;
        f = f - n * K_ln2b;
        f8 p = f * K_c7;
        p = K_c6 + p; p = f * p;
        p = K_c5 + p; p = f * p;
        p = K_c4 + p; p = f * p;
        p = K_c3 + p; p = f * p;
        p = K_c2 + p; p = f * p;
        p = one8 + p; p = f * p;
        p = one8 + p;
        const i8 bits = (__builtin_convertvector(n, i8) + K_127) << 23;
        return p * (f8)bits;
    };
    auto exp1 = [&](float x) {
        f8 v = zero8 + x;
        return exp8(v)[0];
    };
    auto fmax1 = [](float a, float b) { return (a >= b) ? a : ((b == b) ? b : a); };
    const float* Q = q.data;
    const float* VV = V.data;
    const float* VN = vn.data;
    const float* PD = pd.data;
    const float* PS = ps.data;
    const float* WE = we.data;
    const float* WO = wo.data;
    const float* BO = bo.data;
    float* WT = weights.data;
    float* OUT = out.data;
    const long long qs = q.strides[0] / 4, vs = V.strides[0] / 4, vns = vn.strides[0] / 4, pds = pd.strides[0] / 4,
                    pss = ps.strides[0] / 4, wes = we.strides[0] / 4, wos = wo.strides[0] / 4;
    const int hh = we.shape[0];
    // a lane's weights, edges e0 … e0 + n − 1 ([E, 4] contiguous: an edge's 4 heads side by side): the logits held
    // there → exp(logit − sub[m]) · mul[m], 8 floats (2 edges) at a time
    auto normalise = [&](long long e0, int n, const float* sub, const float* mul) {
        float* w = WT + e0 * 4;
        f8 s8, m8;
        for (int j = 0; j < 8; ++j) { s8[j] = sub[j % 4]; m8[j] = mul[j % 4]; }
        int i = 0;
        for (; i + 8 <= 4 * n; i += 8) *(f8u*)(w + i) = exp8(*(const f8u*)(w + i) - s8) * m8;
        for (; i < 4 * n; ++i) w[i] = exp1(w[i] - sub[i % 4]) * mul[i % 4];
    };
    const int* SRC = src.data;
    auto gather = [&](const float* base, long long rs, const int* jl, int c) {
        f8 r;
        for (int l = 0; l < 8; ++l) r[l] = base[(long long)jl[l] * rs + c];
        return r;
    };
WW_F8_TRANSPOSE
    // columns c0 … c0 + 7 of the rows jl[l] of a row-major array: 8 row loads and a transpose
    auto load_cols8 = [&](const float* base, long long rs, const int* jl, int c0, f8* t) {
        for (int l = 0; l < 8; ++l) t[l] = *(const f8u*)(base + (long long)jl[l] * rs + c0);
        tr8(t);
    };
    const int hh8 = (ps.shape[1] / 8) * 8;  // hidden units whose ps columns are read 8 at a time (in-row loads)
    int seg[8], first[8], count[8];
    int steps = 0;
    f8 qi0 = zero8, qi1 = zero8, qi2 = zero8, w0 = zero8, w1 = zero8, w2 = zero8, w3 = zero8, w4 = zero8,
       w5 = zero8, w6 = zero8, w7 = zero8, w8 = zero8, ni0 = zero8, ni1 = zero8, ni2 = zero8;
    f8 pdm[32];
    for (int k = 0; k < 32; ++k) pdm[k] = zero8;
    for (int l = 0; l < 8; ++l) {
        const int sg = lane_seg.data[g * 8 + l];
        seg[l] = sg;
        first[l] = 0;
        count[l] = 0;
        if (sg >= 0) {
            const int a = lane_first.data[g * 8 + l];
            first[l] = a;
            count[l] = lane_count.data[g * 8 + l];
            steps = steps > count[l] ? steps : count[l];
            if (count[l] > 0) {
                const long long i = dst.data[a];
                qi0[l] = Q[i * qs + 0]; qi1[l] = Q[i * qs + 1]; qi2[l] = Q[i * qs + 2];
                w0[l] = VV[i * vs + 0]; w1[l] = VV[i * vs + 1]; w2[l] = VV[i * vs + 2];
                w3[l] = VV[i * vs + 3]; w4[l] = VV[i * vs + 4]; w5[l] = VV[i * vs + 5];
                w6[l] = VV[i * vs + 6]; w7[l] = VV[i * vs + 7]; w8[l] = VV[i * vs + 8];
                ni0[l] = VN[i * vns + 0]; ni1[l] = VN[i * vns + 1]; ni2[l] = VN[i * vns + 2];
                for (int k = 0; k < hh; ++k) pdm[k][l] = PD[i * pds + k];
            }
        }
    }
    f8 mx[4] = {big8, big8, big8, big8};
    f8 total[4] = {zero8, zero8, zero8, zero8};
    f8 acc[88];
    for (int c = 0; c < 88; ++c) acc[c] = zero8;
    auto nd = [&](f8 ax, f8 ay, f8 az, f8 bx, f8 by, f8 bz, f8 na, f8 nb) {
        return (ax * bx + ay * by + az * bz) / (na * nb + eps8);
    };
    for (int t = 0; t < steps; ++t) {
        f8 valid = zero8;
        int jl[8];
        for (int l = 0; l < 8; ++l) {
            jl[l] = 0;
            if (t < count[l]) {
                valid[l] = 1.0f;
                jl[l] = SRC[first[l] + t];
            }
        }
        f8 u3 = zero8, u4 = zero8, u5 = zero8, u6 = zero8, u7 = zero8, u8 = zero8, nj0 = zero8, nj1 = zero8,
           nj2 = zero8;
        const f8 dx = gather(Q, qs, jl, 0) - qi0;
        const f8 dy = gather(Q, qs, jl, 1) - qi1;
        const f8 dz = gather(Q, qs, jl, 2) - qi2;
        f8 u0, u1, u2;
        if (full != 0) {
            f8 ut[8];
            load_cols8(VV, vs, jl, 0, ut);  // V_j's entries 0 … 7 (a row has 9)
            u0 = ut[0]; u1 = ut[1]; u2 = ut[2]; u3 = ut[3]; u4 = ut[4]; u5 = ut[5]; u6 = ut[6]; u7 = ut[7];
            u8 = gather(VV, vs, jl, 8);
            nj0 = gather(VN, vns, jl, 0); nj1 = gather(VN, vns, jl, 1); nj2 = gather(VN, vns, jl, 2);
        } else {
            u0 = gather(VV, vs, jl, 0); u1 = gather(VV, vs, jl, 1); u2 = gather(VV, vs, jl, 2);
        }
        const f8 dn = __builtin_elementwise_sqrt(dx * dx + dy * dy + dz * dz);
        f8 x1 = zero8, x2 = zero8, x3 = zero8, x4 = zero8, x5 = zero8, x6 = zero8, x7 = zero8, x8 = zero8,
           x9 = zero8;
        if (full != 0) {
            x1 = nd(w0, w1, w2, u0, u1, u2, ni0, nj0);
            x2 = nd(w3, w4, w5, u3, u4, u5, ni1, nj1);
            x3 = nd(w6, w7, w8, u6, u7, u8, ni2, nj2);
            x4 = nd(w0, w1, w2, dx, dy, dz, ni0, dn);
            x5 = nd(w3, w4, w5, dx, dy, dz, ni1, dn);
            x6 = nd(w6, w7, w8, dx, dy, dz, ni2, dn);
            x7 = nd(u0, u1, u2, dx, dy, dz, nj0, dn);
            x8 = nd(u3, u4, u5, dx, dy, dz, nj1, dn);
            x9 = nd(u6, u7, u8, dx, dy, dz, nj2, dn);
        }
        f8 lg[4] = {zero8 + BO[0], zero8 + BO[1], zero8 + BO[2], zero8 + BO[3]};
        if (steps > 1) {  // one-edge segments' weights are 1 whatever their logits
            f8 pst[8];
            for (int k = 0; k < hh; ++k) {
                if (k < hh8 && k % 8 == 0) load_cols8(PS, pss, jl, k, pst);
                const f8 pk = k < hh8 ? pst[k % 8] : gather(PS, pss, jl, k);
                const float* wk = WE + (long long)k * wes;
                f8 h;
                if (full != 0)
                    h = ((pk + pdm[k]) + ((wk[0] * dn + wk[1] * x1) + (wk[2] * x2 + wk[3] * x3)))
                        + (((wk[4] * x4 + wk[5] * x5) + (wk[6] * x6 + wk[7] * x7)) + (wk[8] * x8 + wk[9] * x9));
                else
                    h = (pk + pdm[k]) + wk[0] * dn;
                const f8 sk = h / (exp8(-h) + one8);
                lg[0] = lg[0] + WO[k] * sk;
                if (heads > 1) {
                    lg[1] = lg[1] + WO[wos + k] * sk;
                    lg[2] = lg[2] + WO[2 * wos + k] * sk;
                    lg[3] = lg[3] + WO[3 * wos + k] * sk;
                }
            }
        }
        const f8 vals[22] = {dx, dy, dz, u0, u1, u2, u3, u4, u5, u6, u7, u8, dn, x1, x2, x3, x4, x5, x6, x7, x8, x9};
        const f8 invalid = one8 - valid;
        if (keep_weights != 0) {  // the 4 heads' logits of each lane's edge t: one 4-float store
            typedef float f4u __attribute__((vector_size(16), aligned(4)));
            const f8 a = __builtin_shufflevector(lg[0], lg[1], 0, 8, 1, 9, 4, 12, 5, 13);
            const f8 b = __builtin_shufflevector(lg[2], lg[3], 0, 8, 1, 9, 4, 12, 5, 13);
            const f8 c = __builtin_shufflevector(lg[0], lg[1], 2, 10, 3, 11, 6, 14, 7, 15);
            const f8 d = __builtin_shufflevector(lg[2], lg[3], 2, 10, 3, 11, 6, 14, 7, 15);
            f8 rows[4];  // rows[r]: lanes (0, 1), (4, 5), (2, 3), (6, 7) for r = 0 … 3, 4 heads each
            rows[0] = __builtin_shufflevector(a, b, 0, 1, 8, 9, 2, 3, 10, 11);
            rows[1] = __builtin_shufflevector(a, b, 4, 5, 12, 13, 6, 7, 14, 15);
            rows[2] = __builtin_shufflevector(c, d, 0, 1, 8, 9, 2, 3, 10, 11);
            rows[3] = __builtin_shufflevector(c, d, 4, 5, 12, 13, 6, 7, 14, 15);
            const int row_of[8] = {0, 0, 2, 2, 1, 1, 3, 3};
            for (int l = 0; l < 8; ++l)
                if (t < count[l]) {
                    const f8 r = rows[row_of[l]];
                    *(f4u*)(WT + (long long)(first[l] + t) * 4) = (l & 1) ? __builtin_shufflevector(r, r, 4, 5, 6, 7)
                                                                           : __builtin_shufflevector(r, r, 0, 1, 2, 3);
                }
        }
        for (int m = 0; m < 4; ++m) {
            if (m < heads) {
                const f8 lgm = lg[m] * valid + big8 * invalid;
                const f8 nw = wmax(mx[m], lgm);
                const f8 scale = exp8(mx[m] - nw);
                const f8 p = exp8(lgm - nw) * valid;
                total[m] = total[m] * scale + p;
                mx[m] = nw;
                if (full != 0)
                    for (int c = 0; c < 22; ++c) acc[22 * m + c] = acc[22 * m + c] * scale + p * vals[c];
                else
                    for (int c = 3; c < 6; ++c) acc[22 * m + c] = acc[22 * m + c] * scale + p * vals[c];
            }
        }
    }
    if (merged.data[g] != 0) {  // the lanes hold parts of one segment: merge their softmaxes
        const long long sg = seg[0];
        f8 used = zero8;
        for (int l = 0; l < 8; ++l)
            if (count[l] > 0) used[l] = 1.0f;
        float tops[4], invs[4];
        for (int m = 0; m < 4; ++m) {
            float top = big8[0];
            for (int l = 0; l < 8; ++l)
                if (count[l] > 0) top = fmax1(top, mx[m][l]);
            const f8 f = exp8(mx[m] - (zero8 + top)) * used;
            float inv_total = 0.0f;
            if (m < heads) {
                float d = 0.0f;
                for (int l = 0; l < 8; ++l) d += total[m][l] * f[l];
                inv_total = 1.0f / d;
            }
            for (int c = 0; c < 22; ++c) {
                float d = 0.0f;
                for (int l = 0; l < 8; ++l) d += acc[22 * m + c][l] * f[l];
                OUT[(sg * 4 + m) * 22 + c] = d * inv_total;
            }
            tops[m] = top;
            invs[m] = inv_total;  // 0 for an unused head: its weights become exp(·)·0 = 0 (exp clamps: finite)
        }
        if (keep_weights != 0)
            for (int l = 0; l < 8; ++l) normalise(first[l], count[l], tops, invs);
        return 1;
    }
    // each lane's segment: out row = acc[c][l] · inv_total (0 for an empty segment or an unused head), the 88
    // values of a lane contiguous in out: 11 blocks of 8 accumulator rows, scaled, transposed, stored per lane
    f8 inv[4];
    for (int m = 0; m < 4; ++m) {
        const f8 r = one8 / total[m];  // (inf where total is 0: not selected)
        for (int l = 0; l < 8; ++l) inv[m][l] = (count[l] > 0 && m < heads) ? r[l] : 0.0f;
    }
    for (int b = 0; b < 88; b += 8) {
        f8 t[8];
        for (int i = 0; i < 8; ++i) t[i] = acc[b + i] * inv[(b + i) / 22];
        tr8(t);
        for (int l = 0; l < 8; ++l)
            if (seg[l] >= 0) *(f8u*)(OUT + (long long)seg[l] * 88 + b) = t[l];
    }
    if (keep_weights != 0)
        for (int l = 0; l < 8; ++l)
            if (seg[l] >= 0) {
                float subs[4], invs[4];
                for (int m = 0; m < 4; ++m) {
                    subs[m] = mx[m][l];
                    invs[m] = inv[m][l];
                }
                normalise(first[l], count[l], subs, invs);
            }
    return 1;
#else
    return 0;
#endif
"""


_F32 = wp.array2d(dtype=wp.float32)
_I32 = wp.array(dtype=wp.int32)


@wp.func_native(EDGE8_SNIPPET.replace("WW_EDGE8", EDGE8_COND).replace("WW_F8_TYPES\n", F8_TYPES[1:])
                 .replace("WW_F8_MINMAX\n", F8_MINMAX[1:]).replace("WW_F8_TRANSPOSE\n", F8_TRANSPOSE[1:]))
def _forward8_group(g: int, keep_weights: int, full: int, heads: int, lane_seg: _I32, lane_first: _I32,
                    lane_count: _I32, merged: _I32, dst: _I32, src: _I32, q: _F32, V: _F32, vn: _F32, pd: _F32,
                    ps: _F32, we: _F32, wo: _F32, bo: wp.array(dtype=wp.float32), weights: _F32,
                    out: wp.array3d(dtype=wp.float32)) -> int:
    """Group ``g`` of the edge kernel's forward (float32) on 8-wide AVX2 vectors, the Warp kernel's bits (module
    docstring); returns 0 where the body is not compiled in (nothing written)."""
    ...


@wp.func_native(EDGE8_PROBE.replace("WW_EDGE8", EDGE8_COND))
def _edge8_present() -> int:
    """1 where :func:`_forward8_group`'s AVX2 body is compiled in (an AVX2 CPU), else 0."""
    ...


@wp.kernel(enable_backward=False)
def forward8_kernel(g_begin: int, keep_weights: int, full: int, heads: int, lane_seg: _I32, lane_first: _I32,
                    lane_count: _I32, merged: _I32, dst: _I32, src: _I32, q: _F32, V: _F32, vn: _F32, pd: _F32,
                    ps: _F32, we: _F32, wo: _F32, bo: wp.array(dtype=wp.float32), weights: _F32,
                    out: wp.array3d(dtype=wp.float32)):
    """The float32 forward launch on AVX2 CPUs: ``kernels.edge_attention._forward_kernel``'s inputs without its
    zero accumulators (acc0, pd0); group ``g_begin + tid`` per thread, by :func:`_forward8_group`. Launch it only
    where :func:`edge8_compiled` is True (elsewhere it writes nothing)."""
    _forward8_group(g_begin + wp.tid(), keep_weights, full, heads, lane_seg, lane_first, lane_count, merged, dst,
                    src, q, V, vn, pd, ps, we, wo, bo, weights, out)


@wp.kernel(enable_backward=False)
def _probe_kernel(flag: wp.array(dtype=wp.int32)):
    flag[0] = _edge8_present()


_COMPILED: dict = {}  # device alias → whether the AVX2 body is compiled in (probed once)


def edge8_compiled(device) -> bool:
    """Whether :func:`forward8_kernel`'s AVX2 body is compiled in on Warp CPU ``device`` (probed at the first call)."""
    key = str(device)
    if key not in _COMPILED:
        flag = wp.zeros(1, dtype=wp.int32, device=device)
        wp.launch(_probe_kernel, dim=1, inputs=[flag], device=device, record_tape=False)
        _COMPILED[key] = bool(flag.numpy()[0])
    return _COMPILED[key]
