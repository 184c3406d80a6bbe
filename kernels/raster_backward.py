"""Stage 4 of the tile rasterizer: the hand-written backward. ``composite_bwd`` walks each tile's list back to
front over the forward's spans and α values; ``project_bwd`` chains the 2D gradients through the projection
and the SH per Gaussian."""

from types import SimpleNamespace

import warp as wp

from .raster_common import EXP8, project8_snippet, EXP_LANE, LIST_PREFETCH, ROW8_COND, ROW8_TYPES, MERGE_STOLEN, PREFETCH_ENTRY, PREFETCH_GRAD_OF_ENTRY, STOLEN_DONE, TILE_SIZE, TILE_TAKE_BWD, ZERO_SLOTS, common, stage_module

__all__ = ["build", "COMPOSITE_PAIR_BWD_SNIPPET", "PROJECT_BWD8_SNIPPET", "TILE_SETUP_BWD_SNIPPET"]

# The backward of raster_composite.COMPOSITE_PAIR_SNIPPET for one (Gaussian, tile) pair, back to front: the same
# footprint test and α per lane (EXP_LANE), the lanes of a 16-pixel tile row at once (masked SIMD), the pair's
# ten gradient sums kept per lane and added into grad[grad_index] once at the end. Without AVX-512 the lane
# loop runs as two groups of 8 (one 256-bit register of float32 each; the same per-lane arithmetic, so the
# same bits): on an AVX2 CPU the 16-lane loop was 3–6 % slower over the whole backward (paired, 20–30 pairs),
# groups of 4 were 30 % slower. SoA planes of 256 at
# base + c·256: 0–2 ∂L/∂rgb, 3 ∂L/∂depth_sum, 4 T, 5 S, 6 T_final·(∂L/∂alpha − bg·∂L/∂rgb).
COMPOSITE_PAIR_BWD_SNIPPET = r"""
#if WW_ROW8
    if (row8) {
ROW8_BODY
    }
#endif
#if defined(__AVX512F__) || defined(__CUDA_ARCH__)
#define LANE_GROUP 16
#else
#define LANE_GROUP 8
#endif
    REAL acc_u[16], acc_v[16], acc_a[16], acc_b[16], acc_c[16], acc_o[16], acc_r[16], acc_g[16], acc_bl[16],
        acc_z[16], fa[16];
    for (int l = 0; l < 16; ++l) {
        acc_u[l] = acc_v[l] = acc_a[l] = acc_b[l] = acc_c[l] = acc_o[l] = (REAL)0;
        acc_r[l] = acc_g[l] = acc_bl[l] = acc_z[l] = fa[l] = (REAL)0;
    }
    int touched = 0;
    const REAL half_tau = (REAL)-0.5 * tau;
    for (int py = py_lo; py <= py_hi; ++py) {
        const int ry = py - y0;
        if (k >= row_stop.data[row_base + ry]) continue;
        const REAL dy = (REAL)py + (REAL)0.5 - v;
        if ((dy < (REAL)0 ? -dy : dy) > r) continue;
        REAL* p0 = state.data + base + ry * 16;
        const int* sk = stop_tile.data + row_base * 16 + ry * 16;  // row_base·16 = tile·256
        if (sg >= 0) {
            const REAL* ap = v_attr.data + (long long)sg * v_attr.shape[1] + py * width + x0;
            for (int l = 0; l < nx; ++l) fa[l] = ap[l];
        }
        const REAL cdy = c * dy * dy;
        const REAL bdy = b * dy;
        int live_any = 0;
#if !defined(__CUDA_ARCH__)
#pragma clang loop vectorize(enable)
#endif
        for (int l = 0; l < 16; ++l) {  // a cheap first pass: skip the row when no pixel of it takes part
            const REAL dx = (REAL)(x0 + l) + (REAL)0.5 - u;
            const REAL p = (REAL)-0.5 * (a * dx * dx + cdy) - bdy * dx;
            const bool inside = (l < nx) & ((dx < (REAL)0 ? -dx : dx) <= r) & (p >= half_tau);
            live_any |= (inside & (k < sk[l])) ? 1 : 0;
        }
        if (!live_any) continue;
        for (int h = 0; h < 16; h += LANE_GROUP) {
#if !defined(__CUDA_ARCH__)
#pragma clang loop vectorize(enable)
#endif
        for (int l = h; l < h + LANE_GROUP; ++l) {
            const REAL dx = (REAL)(x0 + l) + (REAL)0.5 - u;
            const REAL p = (REAL)-0.5 * (a * dx * dx + cdy) - bdy * dx;
EXP_LANE
            const bool inside = (l < nx) & ((dx < (REAL)0 ? -dx : dx) <= r) & (p >= half_tau);
            const bool live = inside & (k < sk[l]);
            const REAL raw = o * G;
            const bool unclamped = raw < alpha_max;
            const REAL al = unclamped ? raw : alpha_max;
            const REAL one_minus = (REAL)1 - al;
            const REAL vr = p0[l], vg = p0[l + 256], vb = p0[l + 512], vd = p0[l + 768];
            const REAL t_behind = p0[l + 1024], behind = p0[l + 1280], tfv = p0[l + 1536];
            const REAL inv_one_minus = (REAL)1 / one_minus;
            const REAL t = t_behind * inv_one_minus;
            const REAL w = al * t;
            const REAL fv = c0 * vr + c1 * vg + c2 * vb + z * vd + fa[l];
            const REAL v_al = t * (fv - behind) + tfv * inv_one_minus;
            const REAL s_new = al * fv + one_minus * behind;
            p0[l + 1024] = live ? t : t_behind;
            p0[l + 1280] = live ? s_new : behind;
            const REAL wl = live ? w : (REAL)0;
            acc_r[l] += live ? wl * vr : (REAL)0;  // selects, not products: idle lanes may hold anything
            acc_g[l] += live ? wl * vg : (REAL)0;
            acc_bl[l] += live ? wl * vb : (REAL)0;
            acc_z[l] += live ? wl * vd : (REAL)0;
            const REAL v_pow = (live & unclamped) ? al * v_al : (REAL)0;
            acc_o[l] += (live & unclamped) ? G * v_al : (REAL)0;
            acc_a[l] -= (REAL)0.5 * dx * dx * v_pow;
            acc_b[l] -= dx * dy * v_pow;
            acc_c[l] -= (REAL)0.5 * dy * dy * v_pow;
            acc_u[l] += (a * dx + bdy) * v_pow;
            acc_v[l] += (b * dx + c * dy) * v_pow;
            live_any |= live ? 1 : 0;
        }
        }
        touched |= live_any;
    }
    if (touched) {  // pairwise lane sums 16 → 8 → 4 → 2 → 1 (vectorised; a serial sum would be 10 chains of 16)
        for (int h = 8; h >= 1; h /= 2) {
            for (int l = 0; l < h; ++l) {
                acc_u[l] += acc_u[l + h]; acc_v[l] += acc_v[l + h]; acc_a[l] += acc_a[l + h];
                acc_b[l] += acc_b[l + h]; acc_c[l] += acc_c[l + h]; acc_o[l] += acc_o[l + h];
                acc_r[l] += acc_r[l + h]; acc_g[l] += acc_g[l + h]; acc_bl[l] += acc_bl[l + h];
                acc_z[l] += acc_z[l + h];
            }
        }
        REAL* gp = (REAL*)grad.data + (long long)grad_index * 10;
#if defined(__CUDA_ARCH__)  // one launch, tiles in parallel: tiles of a class add into the same buffer
        const REAL sums[10] = {acc_u[0], acc_v[0], acc_a[0], acc_b[0], acc_c[0], acc_o[0], acc_r[0], acc_g[0],
                               acc_bl[0], acc_z[0]};
        for (int j = 0; j < 10; ++j) atomicAdd(gp + j, sums[j]);
#else
        gp[0] += acc_u[0]; gp[1] += acc_v[0]; gp[2] += acc_a[0]; gp[3] += acc_b[0]; gp[4] += acc_c[0];
        gp[5] += acc_o[0]; gp[6] += acc_r[0]; gp[7] += acc_g[0]; gp[8] += acc_bl[0]; gp[9] += acc_z[0];
#endif
    }
    return touched;
"""


# COMPOSITE_PAIR_BWD_SNIPPET's body on AVX2 (ROW8_COND, float32): the same per-lane arithmetic on 8-lane vectors.
# Per pair, the per-column terms are computed once, and the lanes that take part (inside the footprint, k before the
# pixel's stop; none of this changes during the pair) come from the forward's row masks of the entry (composite_fwd's
# AVX2 body writes them: the pixels that blended the entry's Gaussian, the same lanes). When they span at most
# 8 columns, one 8-lane window at min(first, 8) does every row and the ten sums stay in registers; else both
# halves do. Lane l's sums are lane l's of the 16-lane code (the lanes left out would have added zeros), so the
# pairwise reduction at the end sees the same numbers: the gradients are the same, bit for bit.
COMPOSITE_PAIR_BWD_ROW8 = r"""
ROW8_TYPES
    // the pair's lanes that take part, per tile row, as composite_fwd's AVX2 body recorded them: bit l of
    // row_masks[16·k + ry] is set where pixel l of the row blended this Gaussian (in its footprint, p ≥ −τ/2, and
    // stopped after k), which is exactly "inside the footprint and k before the pixel's stop" here (the same dx, dy
    // and p arithmetic, bit for bit): no first pass over the rows, and no window without a lane that takes part
    typedef short s16v __attribute__((vector_size(32), aligned(2)));
    typedef short s16a __attribute__((vector_size(32)));
    const s16a mk = (s16a)*(const s16v*)(row_masks.data + 16 * (long long)k);
    typedef char c32 __attribute__((vector_size(32)));
    const int rows_nz = __builtin_ia32_pmovmskb256((c32)(mk != (s16a){})) & 0x55555555;  // bit 2·ry: row ry takes part
    if (!rows_nz) return 0;
    int any;
    {
        typedef short s8a __attribute__((vector_size(16)));
        s8a o8 = __builtin_shufflevector(mk, mk, 0, 1, 2, 3, 4, 5, 6, 7)
            | __builtin_shufflevector(mk, mk, 8, 9, 10, 11, 12, 13, 14, 15);  // the OR of the 16 rows
        o8 = o8 | __builtin_shufflevector(o8, o8, 4, 5, 6, 7, 0, 1, 2, 3);
        o8 = o8 | __builtin_shufflevector(o8, o8, 2, 3, 0, 1, 2, 3, 0, 1);
        any = (unsigned short)(o8[0] | o8[1]);
    }
    float dxs[16], adx[16], adx2[16], hdx2[16], bdx[16], fa[16];
    {
        const i8 lane = {0, 1, 2, 3, 4, 5, 6, 7};
        for (int h = 0; h < 16; h += 8) {
            const f8 dx = __builtin_convertvector(lane + (x0 + h), f8) + 0.5f - u;
            const f8 ax = a * dx;
            *(f8u*)(dxs + h) = dx;
            *(f8u*)(adx + h) = ax;
            *(f8u*)(adx2 + h) = ax * dx;
            *(f8u*)(hdx2 + h) = 0.5f * dx * dx;
            *(f8u*)(bdx + h) = b * dx;
            *(f8u*)(fa + h) = (f8){};
        }
    }
    const i8 lane_bit = {1, 2, 4, 8, 16, 32, 64, 128};
    // one window's geometry-only part: its α and 1 / (1 − α) (no state: the windows of an entry touch different
    // pixels, so the entry's windows all do this first, independent of one another, and the core overlaps their
    // long exp and division chains; then each window's state part below)
    struct Win { f8 G, al, inv; i8 live, lu; };
    auto pre = [&](int s, int py, Win& W) {  // the window's live lanes: bits s … s + 7 of the row's mask
        const float dy = (float)py + 0.5f - v;
        const float cdy = c * dy * dy;
        const float bdy = b * dy;
        const f8 dx = *(const f8u*)(dxs + s);
        const f8 p = -0.5f * (*(const f8u*)(adx2 + s) + cdy) - bdy * dx;
        const i8 live = (((i8){} + ((int)(unsigned short)mk[py - y0] >> s)) & lane_bit) != 0;
EXP8
        const f8 raw = o * G;
        const i8 unclamped = raw < alpha_max;
        const f8 al = __builtin_ia32_blendvps256((f8){} + alpha_max, raw, (f8)unclamped);
        const f8 one_minus = 1.0f - al;
        W.G = G;
        W.al = al;
        W.inv = 1.0f / one_minus;
        W.live = live;
        W.lu = live & unclamped;
    };
    // its ten terms into T (masked: idle lanes hold +0, which leaves a sum that started at +0 unchanged, bit for
    // bit) and the row's T and S planes updated
    auto terms = [&](int s, int py, const float* fa_row, const Win& W, f8* T) {
        const int ry = py - y0;
        const float dy = (float)py + 0.5f - v;
        float* q = state.data + base + ry * 16 + s;
        const float bdy = b * dy;
        const f8 dx = *(const f8u*)(dxs + s);
        const i8 live = W.live;
        const f8 G = W.G, al = W.al, inv_one_minus = W.inv;
        const f8 one_minus = 1.0f - al;
        const f8 vr = *(const f8u*)q, vg = *(const f8u*)(q + 256), vb = *(const f8u*)(q + 512),
            vd = *(const f8u*)(q + 768);
        const f8 t_behind = *(const f8u*)(q + 1024), behind = *(const f8u*)(q + 1280), tfv = *(const f8u*)(q + 1536);
        const f8 t = t_behind * inv_one_minus;
        const f8 w = al * t;
        const f8 fv = c0 * vr + c1 * vg + c2 * vb + z * vd + *(const f8u*)(fa_row + s);
        const f8 v_al = t * (fv - behind) + tfv * inv_one_minus;
        const f8 s_new = al * fv + one_minus * behind;
        const f8 livef = (f8)live;
        *(f8u*)(q + 1024) = __builtin_ia32_blendvps256(t_behind, t, livef);
        *(f8u*)(q + 1280) = __builtin_ia32_blendvps256(behind, s_new, livef);
        const f8 wv = (f8)((i8)w & live);
        T[6] = (f8)((i8)(wv * vr) & live);  // selects, not products: idle lanes may hold anything
        T[7] = (f8)((i8)(wv * vg) & live);
        T[8] = (f8)((i8)(wv * vb) & live);
        T[9] = (f8)((i8)(wv * vd) & live);
        const i8 lu = W.lu;
        const f8 v_pow = (f8)((i8)(al * v_al) & lu);
        T[5] = (f8)((i8)(G * v_al) & lu);
        T[2] = *(const f8u*)(hdx2 + s) * v_pow;
        T[3] = dx * dy * v_pow;
        T[4] = 0.5f * dy * dy * v_pow;
        T[0] = (*(const f8u*)(adx + s) + bdy) * v_pow;
        T[1] = (*(const f8u*)(bdx + s) + c * dy) * v_pow;
    };
    auto add_terms = [](f8* A, const f8* T) {
        A[0] += T[0]; A[1] += T[1]; A[2] -= T[2]; A[3] -= T[3]; A[4] -= T[4];
        A[5] += T[5]; A[6] += T[6]; A[7] += T[7]; A[8] += T[8]; A[9] += T[9];
    };
    auto load_fa = [&](int py, float* dst) {
        if (sg >= 0) {
            const float* ap = v_attr.data + (long long)sg * v_attr.shape[1] + py * width + x0;
            for (int l = 0; l < nx; ++l) dst[l] = ap[l];
        }
    };
    // the sums of the 16 lanes, pairwise 16 → 8 → 4 → 2 → 1 as in the 16-lane code: the first step adds lane l + 8
    // to lane l; with one window at s (the other lanes zero) that is lane (l − s) mod 8 of the window. Each lane's
    // rows are added in ascending order (all windows' α first, see pre, then their terms in that order)
    typedef float f4 __attribute__((vector_size(16)));
    f8 S[10];
    const int first = __builtin_ctz(any), last = 31 - __builtin_clz(any);
    Win Wb[32];
    int wrow[32];
    int nw = 0;
    if (last - first < 8) {  // one window per row, at s
        const int s = first < 8 ? first : 8;
        f8 A[10] = {};
        for (int rz = rows_nz; rz; rz &= rz - 1) {
            const int py = y0 + (__builtin_ctz(rz) >> 1);
            pre(s, py, Wb[nw]);
            wrow[nw++] = py;
        }
        for (int w = 0; w < nw; ++w) {
            f8 T1[10];
            load_fa(wrow[w], fa);
            terms(s, wrow[w], fa, Wb[w], T1);
            add_terms(A, T1);
        }
        const i8 rot = ((i8){0, 1, 2, 3, 4, 5, 6, 7} - s) & 7;
        for (int j = 0; j < 10; ++j) S[j] = __builtin_ia32_permvarsf256(A[j], rot);
    } else {  // both halves: each lane's rows in ascending order
        f8 A[10] = {}, B[10] = {};
        for (int rz = rows_nz; rz; rz &= rz - 1) {
            const int py = y0 + (__builtin_ctz(rz) >> 1);
            const int rm = (unsigned short)mk[py - y0];
            if (rm & 255) { pre(0, py, Wb[nw]); wrow[nw++] = py; }
            if (rm >> 8) { pre(8, py, Wb[nw]); wrow[nw++] = py + 1024; }
        }
        for (int w = 0; w < nw; ++w) {
            const int py = wrow[w] & 1023;
            if (w == 0 || py != (wrow[w - 1] & 1023)) load_fa(py, fa);
            f8 T1[10];
            if (wrow[w] < 1024) {
                terms(0, py, fa, Wb[w], T1);
                add_terms(A, T1);
            } else {
                terms(8, py, fa, Wb[w], T1);
                add_terms(B, T1);
            }
        }
        for (int j = 0; j < 10; ++j) S[j] = A[j] + B[j];
    }
    float* gp = (float*)grad.data + (long long)grad_index * 10;
    // sums 0-7 side by side: h = lanes l + (l + 4) of two sums in one vector, then (h0 + h2, h1 + h3) of four, then
    // the two halves of eight: each sum's additions are those of the per-sum code below (the same bits), in ~20
    // shuffles and adds instead of ~60 extracts and scalar adds; gp[0..7] in one 8-float load, add and store
    auto h2 = [](f8 x, f8 y) {  // (x0 + x4, …, x3 + x7, y0 + y4, …, y3 + y7)
        return __builtin_shufflevector(x, y, 0, 1, 2, 3, 8, 9, 10, 11)
            + __builtin_shufflevector(x, y, 4, 5, 6, 7, 12, 13, 14, 15);
    };
    auto g4 = [&](int j) {  // sums j … j + 3: (h_j0 + h_j2, h_j1 + h_j3, h_(j+1)0 + …, …)
        const f8 xa = h2(S[j], S[j + 2]), xb = h2(S[j + 1], S[j + 3]);  // (h_j | h_(j+2)), (h_(j+1) | h_(j+3))
        return __builtin_shufflevector(xa, xb, 0, 1, 8, 9, 4, 5, 12, 13)
            + __builtin_shufflevector(xa, xb, 2, 3, 10, 11, 6, 7, 14, 15);
    };
    const f8 ga = g4(0), gb = g4(4);
    const f8 r8 = __builtin_shufflevector(ga, gb, 0, 2, 4, 6, 8, 10, 12, 14)
        + __builtin_shufflevector(ga, gb, 1, 3, 5, 7, 9, 11, 13, 15);
    *(f8u*)gp = *(const f8u*)gp + r8;
    for (int j = 8; j < 10; ++j) {
        const f4 s4 = __builtin_shufflevector(S[j], S[j], 0, 1, 2, 3) + __builtin_shufflevector(S[j], S[j], 4, 5, 6, 7);
        gp[j] += (s4[0] + s4[2]) + (s4[1] + s4[3]);
    }
    return 1;
"""


# project_bwd for 8 Gaussians at a time on AVX2 CPUs (ROW8_COND, float32): the same chain as the
# Warp kernel project_bwd below, each operation on an 8-lane vector of Gaussians, written operation for operation as
# Warp compiles the scalar code (no FMA contraction in these builds; wp::mul of two matrices sums with fmaf from 0;
# wp::dot / wp::length from the first product (vec3) or from 0 (vec4); wp::max/min with their NaN rule; wp::exp
# lane by lane): so the same bits (tests/test_raster_stages.py compares the two). The Gaussians' fields are
# gathered into lanes and the gradients scattered back (lanes past ``end`` repeat the last Gaussian and store
# nothing); culled lanes (radius 0) store zeros. Returns 0 where it is not compiled in (the caller then runs
# project_bwd).
PROJECT_BWD8_SNIPPET = r"""
#if WW_ROW8
WW_PROJECT8_HELPERS
    const int N = radius.shape[0];
    f8 rad;
    WW_GATHER(rad, radius.data[i]);
    const i8 culled = rad <= zero;
    const int any_live = __builtin_ia32_movmskps256((f8)~culled);
    const int K = v_sh.shape[1];
    const f8 v_zero = zero;
    if (!any_live) {
        for (int l = 0; l < cnt; ++l) {
            const int i = idx[l];
            float* vs = (float*)((char*)v_sh.data + (long long)i * v_sh.strides[0]);
            for (int j = 0; j < 3 * K; ++j) vs[j] = 0.0f;
            float* vm = (float*)(v_means.data + i); vm[0] = vm[1] = vm[2] = 0.0f;
            float* vq = (float*)(v_quats.data + i); vq[0] = vq[1] = vq[2] = vq[3] = 0.0f;
            float* vl = (float*)(v_log_scales.data + i); vl[0] = vl[1] = vl[2] = 0.0f;
            v_opacity_logits.data[i] = 0.0f;
        }
        return 1;
    }
    // the 2D gradient: the slices' sums, in order (gr = grad2d[i]; gr = gr + grad2d[s·N + i])
    f8 gr[10];
    for (int j = 0; j < 10; ++j) {
        WW_GATHER(gr[j], ((const float*)(grad2d.data + i))[j]);
        for (int s = 1; s < slices; ++s) {
            f8 t;
            WW_GATHER(t, ((const float*)(grad2d.data + (long long)s * N + i))[j]);
            gr[j] = gr[j] + t;
        }
    }
    const f8 v_u = gr[0], v_v = gr[1], v_ca = gr[2], v_cb = gr[3], v_cc = gr[4], v_o = gr[5], v_z = gr[9];
    const f8 v_col[3] = {gr[6], gr[7], gr[8]};
    f8 m[3], q[4], ls[3], logit;
    for (int c = 0; c < 3; ++c) WW_GATHER(m[c], means.data[i].c[c]);
    for (int c = 0; c < 4; ++c) WW_GATHER(q[c], quats.data[i].c[c]);
    for (int c = 0; c < 3; ++c) WW_GATHER(ls[c], log_scales.data[i].c[c]);
    WW_GATHER(logit, opacity_logits.data[i]);

    // -- opacity (wp::exp is ::expf, lane by lane)
    f8 e_neg;
    WW_GATHER(e_neg, wp::exp(-opacity_logits.data[i]));
    const f8 o = one / (one + e_neg);
    const f8 v_logit = v_o * o * (one - o);

    // -- colour (SH); the clamp at 0 stops the gradient
    f8 dvec[3];
    for (int c = 0; c < 3; ++c) dvec[c] = m[c] - campos.c[c];
    // wp::length: sqrt of the squares summed from the first (Compute = float)
    const f8 len = __builtin_elementwise_sqrt(dvec[0] * dvec[0] + dvec[1] * dvec[1] + dvec[2] * dvec[2]);
    const f8 dn = wmax(len, zero + 1.0e-12f);
    f8 d[3];
    for (int c = 0; c < 3; ++c) d[c] = dvec[c] / dn;
    f8 v_raw[3];
    for (int c = 0; c < 3; ++c) {
        f8 colc;
        WW_GATHER(colc, color.data[i].c[c]);
        v_raw[c] = sel(colc > zero, v_col[c], zero);
    }
    // 16 coefficients of contiguous vec3 (the usual [N, 16, 3] at degree 3, or a lower degree in its storage): each
    // Gaussian's 48 floats as six 8-float loads, transposed 8×8 into one vector per float across the 8 lanes (the
    // same values as the lane-by-lane gather, far fewer instructions); the SH gradient goes back the same way
    const bool rows16 = K == 16 && sh.shape[1] == 16 && sh.strides[1] == 12 && v_sh.strides[1] == 12;
    f8 shT[48], vshT[48];
    // the SH gradient is written once and read by the optimizer much later: streaming stores (no read for
    // ownership of the lines) where the rows are 32-byte aligned (192-byte rows from an aligned base)
    const bool nt_ok = rows16 && ((unsigned long long)v_sh.data & 31) == 0 && (v_sh.strides[0] & 31) == 0;
WW_SH_ROWS16
    f8 v_d[3] = {zero, zero, zero};
    const f8 x = d[0], y = d[1], zd = d[2];
    const f8 ov = zero;
    for (int k = 0; k < 16; ++k) {
        if (k >= sh_count) break;
        f8 yb[4];
        switch (k) {  // sh_basis(k, x, y, z), operation for operation
        case 0: { yb[0] = zero + (float)0.28209479177387814; yb[1] = ov; yb[2] = ov; yb[3] = ov; break; }
        case 1: { const float c = (float)-0.4886025119029199; yb[0] = c * y; yb[1] = ov; yb[2] = zero + c; yb[3] = ov; break; }
        case 2: { const float c = (float)0.4886025119029199; yb[0] = c * zd; yb[1] = ov; yb[2] = ov; yb[3] = zero + c; break; }
        case 3: { const float c = (float)-0.4886025119029199; yb[0] = c * x; yb[1] = zero + c; yb[2] = ov; yb[3] = ov; break; }
        case 4: { const float c = (float)1.0925484305920792; yb[0] = c * x * y; yb[1] = c * y; yb[2] = c * x; yb[3] = ov; break; }
        case 5: { const float c = (float)-1.0925484305920792; yb[0] = c * y * zd; yb[1] = ov; yb[2] = c * zd; yb[3] = c * y; break; }
        case 6: { const float c = (float)0.31539156525252005;
            yb[0] = c * (2.0f * zd * zd - x * x - y * y); yb[1] = (-2.0f * c) * x; yb[2] = (-2.0f * c) * y;
            yb[3] = (4.0f * c) * zd; break; }
        case 7: { const float c = (float)-1.0925484305920792; yb[0] = c * x * zd; yb[1] = c * zd; yb[2] = ov; yb[3] = c * x; break; }
        case 8: { const float c = (float)0.5462742152960396;
            yb[0] = c * (x * x - y * y); yb[1] = (2.0f * c) * x; yb[2] = (-2.0f * c) * y; yb[3] = ov; break; }
        case 9: { const float c = (float)-0.5900435899266435;
            yb[0] = c * y * (3.0f * x * x - y * y); yb[1] = (6.0f * c) * x * y;
            yb[2] = c * (3.0f * x * x - 3.0f * y * y); yb[3] = ov; break; }
        case 10: { const float c = (float)2.890611442640554;
            yb[0] = c * x * y * zd; yb[1] = c * y * zd; yb[2] = c * x * zd; yb[3] = c * x * y; break; }
        case 11: { const float c = (float)-0.4570457994644658;
            yb[0] = c * y * (4.0f * zd * zd - x * x - y * y); yb[1] = (-2.0f * c) * x * y;
            yb[2] = c * (4.0f * zd * zd - x * x - 3.0f * y * y); yb[3] = (8.0f * c) * y * zd; break; }
        case 12: { const float c = (float)0.3731763325901154;
            yb[0] = c * zd * (2.0f * zd * zd - 3.0f * x * x - 3.0f * y * y);
            yb[1] = (-6.0f * c) * x * zd; yb[2] = (-6.0f * c) * y * zd;
            yb[3] = c * (6.0f * zd * zd - 3.0f * x * x - 3.0f * y * y); break; }
        case 13: { const float c = (float)-0.4570457994644658;
            yb[0] = c * x * (4.0f * zd * zd - x * x - y * y);
            yb[1] = c * (4.0f * zd * zd - 3.0f * x * x - y * y); yb[2] = (-2.0f * c) * x * y;
            yb[3] = (8.0f * c) * x * zd; break; }
        case 14: { const float c = (float)1.445305721320277;
            yb[0] = c * zd * (x * x - y * y); yb[1] = (2.0f * c) * x * zd; yb[2] = (-2.0f * c) * y * zd;
            yb[3] = c * (x * x - y * y); break; }
        default: { const float c = (float)-0.5900435899266435;
            yb[0] = c * x * (x * x - 3.0f * y * y); yb[1] = c * (3.0f * x * x - 3.0f * y * y);
            yb[2] = (-6.0f * c) * x * y; yb[3] = ov; break; }
        }
        f8 shk[3];
        if (rows16) {
            for (int c = 0; c < 3; ++c) {
                shk[c] = shT[3 * k + c];
                vshT[3 * k + c] = sel(culled, v_zero, yb[0] * v_raw[c]);
            }
        } else {
            for (int c = 0; c < 3; ++c)
                WW_GATHER(shk[c], ((const float*)((const char*)sh.data + (long long)i * sh.strides[0]
                                                   + (long long)k * sh.strides[1]))[c]);
            for (int c = 0; c < 3; ++c)
                WW_SCATTER(sel(culled, v_zero, yb[0] * v_raw[c]),
                           ((float*)((char*)v_sh.data + (long long)i * v_sh.strides[0]
                                     + (long long)k * v_sh.strides[1]))[c]);
        }
        const f8 s_dot = shk[0] * v_raw[0] + shk[1] * v_raw[1] + shk[2] * v_raw[2];
        for (int c = 0; c < 3; ++c) v_d[c] = v_d[c] + s_dot * yb[1 + c];
    }
    if (rows16) {  // the coefficients past sh_count are zero; back to one row per Gaussian, six 8×8 blocks
        for (int j = 3 * sh_count; j < 48; ++j) vshT[j] = v_zero;
        for (int blk = 0; blk < 6; ++blk) {
            f8 r[8];
            for (int j = 0; j < 8; ++j) r[j] = vshT[8 * blk + j];
            tr8(r);
            for (int l = 0; l < cnt; ++l) {
                f8* dst = (f8*)((float*)((char*)v_sh.data + (long long)idx[l] * v_sh.strides[0]) + 8 * blk);
                if (nt_ok) __builtin_nontemporal_store(r[l], dst);
                else *(f8u*)dst = r[l];
            }
        }
    } else {
        for (int l = 0; l < cnt; ++l) {  // the coefficients past sh_count
            const int i = idx[l];
            float* vs = (float*)((char*)v_sh.data + (long long)i * v_sh.strides[0]);
            const int from = sh_count < K ? sh_count : K;
            for (int j = 3 * from; j < 3 * K; ++j) vs[j] = 0.0f;
        }
    }
    const f8 dd = dot3(d, v_d);
    f8 v_dvec[3];
    for (int c = 0; c < 3; ++c) v_dvec[c] = (v_d[c] - d[c] * dd) / dn;

    // -- recompute the projection
WW_PROJECTION
    const f8 ia = c / det, ib = -b / det, ic = a / det;

    // -- conic → 2D covariance entries
    const f8 v_a = -ia * ia * v_ca - ia * ib * v_cb - ib * ib * v_cc;
    const f8 v_b = -2.0f * ia * ib * v_ca - (ia * ic + ib * ib) * v_cb - 2.0f * ib * ic * v_cc;
    const f8 v_c = -ib * ib * v_ca - ib * ic * v_cb - ic * ic * v_cc;

    // -- a = j0ᵀ Σc j0, b = j0ᵀ Σc j1, c = j1ᵀ Σc j1
    const M3 cov_c_t = transp(cov_c);
    M3 cs;
    for (int r = 0; r < 3; ++r)
        for (int k = 0; k < 3; ++k) cs.m[r][k] = cov_c.m[r][k] + cov_c_t.m[r][k];
    f8 s0[3], s1[3], u0[3], u1[3];
    matvec(cs, j0, s0);
    matvec(cov_c, j1, u0);
    matvec(cs, j1, s1);
    matvec(cov_c_t, j0, u1);
    f8 v_j0[3], v_j1[3];
    for (int k = 0; k < 3; ++k) {
        v_j0[k] = v_a * s0[k] + v_b * u0[k];
        v_j1[k] = v_c * s1[k] + v_b * u1[k];
    }
    M3 v_cov_c;
    for (int r = 0; r < 3; ++r)
        for (int k = 0; k < 3; ++k)
            v_cov_c.m[r][k] = v_a * (j0[r] * j0[k]) + v_b * (j0[r] * j1[k]) + v_c * (j1[r] * j1[k]);
    const M3 v_cov_w = matmul(matmul(transp(R), v_cov_c), R);
    M3 vsym;
    for (int r = 0; r < 3; ++r)
        for (int k = 0; k < 3; ++k) vsym.m[r][k] = v_cov_w.m[r][k] + v_cov_w.m[k][r];
    const M3 v_mm = matmul(vsym, mm);
    M3 v_rg;
    for (int r = 0; r < 3; ++r)
        for (int k = 0; k < 3; ++k) v_rg.m[r][k] = v_mm.m[r][k] * sc[k];
    f8 v_ls[3];
    for (int cj = 0; cj < 3; ++cj) {
        f8 acc = zero;
        for (int ri = 0; ri < 3; ++ri) acc = acc + v_mm.m[ri][cj] * rg.m[ri][cj];
        v_ls[cj] = acc * sc[cj];
    }
    f8 v_q[4];
    {
        const f8 w = qn[0], qx = qn[1], qy = qn[2], qz = qn[3];
        const float two = 2.0f;
#define VR(r, k) v_rg.m[r][k]
        const f8 g_w = two * (-qz * VR(0, 1) + qy * VR(0, 2) + qz * VR(1, 0) - qx * VR(1, 2) - qy * VR(2, 0)
                              + qx * VR(2, 1));
        const f8 g_x = two * (qy * VR(0, 1) + qz * VR(0, 2) + qy * VR(1, 0) - two * qx * VR(1, 1) - w * VR(1, 2)
                              + qz * VR(2, 0) + w * VR(2, 1) - two * qx * VR(2, 2));
        const f8 g_y = two * (-two * qy * VR(0, 0) + qx * VR(0, 1) + w * VR(0, 2) + qx * VR(1, 0) + qz * VR(1, 2)
                              - w * VR(2, 0) + qz * VR(2, 1) - two * qy * VR(2, 2));
        const f8 g_z = two * (-two * qz * VR(0, 0) - w * VR(0, 1) + qx * VR(0, 2) + w * VR(1, 0)
                              - two * qz * VR(1, 1) + qy * VR(1, 2) + qx * VR(2, 0) + qy * VR(2, 1));
#undef VR
        const f8 g[4] = {g_w, g_x, g_y, g_z};
        const f8 qd = (((zero + qn[0] * g[0]) + qn[1] * g[1]) + qn[2] * g[2]) + qn[3] * g[3];
        for (int k = 0; k < 4; ++k) v_q[k] = (g[k] - qn[k] * qd) / qnorm;
    }

    // -- J (with the FOV clamp) and the projected mean → camera point
    f8 v_pc[3] = {zero, zero, v_z};
    const f8 rz2 = rz * rz;
    const f8 rz3 = rz2 * rz;
    v_pc[2] = v_pc[2] - fx * rz2 * v_j0[0] - fy * rz2 * v_j1[1];
    v_pc[0] = sel(x_free, v_pc[0] - fx * rz2 * v_j0[2], v_pc[0]);
    v_pc[2] = sel(x_free, v_pc[2] + 2.0f * fx * tx * rz3 * v_j0[2], v_pc[2] + fx * tx * rz3 * v_j0[2]);
    v_pc[1] = sel(y_free, v_pc[1] - fy * rz2 * v_j1[2], v_pc[1]);
    v_pc[2] = sel(y_free, v_pc[2] + 2.0f * fy * ty * rz3 * v_j1[2], v_pc[2] + fy * ty * rz3 * v_j1[2]);
    v_pc[0] = v_pc[0] + fx * rz * v_u;
    v_pc[1] = v_pc[1] + fy * rz * v_v;
    v_pc[2] = v_pc[2] - fx * pc[0] * rz2 * v_u - fy * pc[1] * rz2 * v_v;
    f8 v_m[3];
    matvec(transp(R), v_pc, v_m);
    for (int k = 0; k < 3; ++k) v_m[k] = v_dvec[k] + v_m[k];

    if (pose_grad != 0) {  // Σc = R Σ Rᵀ, p = R μ + t: the per-Gaussian camera-gradient terms (culled lanes: 0)
        const M3 r1 = matmul(matmul(v_cov_c, R), transp(cov_w));
        const M3 r2 = matmul(matmul(transp(v_cov_c), R), cov_w);
        for (int r = 0; r < 3; ++r)
            for (int k = 0; k < 3; ++k)
                WW_SCATTER(sel(culled, v_zero, (r1.m[r][k] + r2.m[r][k]) + v_pc[r] * m[k]), v_rot_cw.data[i].data[r][k]);
        for (int k = 0; k < 3; ++k) {
            WW_SCATTER(sel(culled, v_zero, v_pc[k]), v_trans_cw.data[i].c[k]);
            WW_SCATTER(sel(culled, v_zero, -v_dvec[k]), v_campos.data[i].c[k]);
        }
    }
    for (int k = 0; k < 3; ++k) WW_SCATTER(sel(culled, v_zero, v_m[k]), v_means.data[i].c[k]);
    for (int k = 0; k < 4; ++k) WW_SCATTER(sel(culled, v_zero, v_q[k]), v_quats.data[i].c[k]);
    for (int k = 0; k < 3; ++k) WW_SCATTER(sel(culled, v_zero, v_ls[k]), v_log_scales.data[i].c[k]);
    WW_SCATTER(sel(culled, v_zero, v_logit), v_opacity_logits.data[i]);
#undef WW_GATHER
#undef WW_SCATTER
    return 1;
#else
    return 0;
#endif
"""


# The per-tile set-up of composite_bwd, one tile row of 16 pixels at a time (the lane loops vectorise): each
# pixel's stop index (and the per-row bound past which no entry blends into the row), its output gradients,
# with ∂L/∂depth chained into ∂L/∂depth_sum and ∂L/∂alpha, and the seven SoA planes. The same operations, one
# per statement, as the scalar Warp code it replaces (bit-identical). Returns the last entry any pixel blended.
TILE_SETUP_BWD_SNIPPET = r"""
    int k_end = k_begin - 1;
    for (int ry = 0; ry < 16; ++ry) {
        int* st = stop_tile.data + pix_base + ry * 16;
        for (int l = 0; l < 16; ++l) st[l] = -1;  // pixels outside the image: no entry is live there
        int row_bound = k_begin;
        if (ry < ny) {
            const long long row = (long long)(y0 + ry) * width + x0;
            REAL* p0 = state.data + state_base + ry * 16;
            const int* sr = stop.data + row;
            const REAL* tr = trans_final.data + row;
            const REAL* vrgb = (const REAL*)v_rgb.data + 3 * row;
            for (int l = 0; l < nx; ++l) {
                const int sk_raw = sr[l];
                const int sk = sk_raw < k_stop ? sk_raw : k_stop;
                row_bound = row_bound > sk ? row_bound : sk;
                k_end = k_end > sk - 1 ? k_end : sk - 1;
                st[l] = sk_raw;
                const REAL tf = tr[l];
                REAL vr0 = (REAL)0, vr1 = (REAL)0, vr2 = (REAL)0, va = (REAL)0, vds = (REAL)0;
                if (grad_flags & 1) { vr0 = vrgb[3 * l]; vr1 = vrgb[3 * l + 1]; vr2 = vrgb[3 * l + 2]; }
                if (grad_flags & 2) va = v_alpha.data[row + l];
                if (grad_flags & 4) vds = v_depth_sum.data[row + l];
                if (grad_flags & 8) {  // depth = depth_sum / max(alpha, 1e-10), alpha = 1 − T
                    const REAL vdn = v_depth.data[row + l];
                    const REAL al_px = (REAL)1 - tf;
                    const REAL denom = al_px > (REAL)1.0e-10 ? al_px : (REAL)1.0e-10;
                    const REAL q = vdn / denom;
                    vds = vds + q;
                    const REAL num = vdn * depth_sum.data[row + l];
                    const REAL den2 = denom * denom;
                    const REAL q2 = num / den2;
                    va = al_px >= (REAL)1.0e-10 ? va - q2 : va;
                }
                const REAL bg_dot = bg0 * vr0 + bg1 * vr1 + bg2 * vr2;
                const REAL diff = va - bg_dot;
                p0[l] = vr0;
                p0[l + 256] = vr1;
                p0[l + 512] = vr2;
                p0[l + 768] = vds;
                p0[l + 1024] = tf;
                p0[l + 1280] = (REAL)0;
                p0[l + 1536] = tf * diff;
            }
        }
        row_stop.data[row_base + ry] = row_bound;
    }
    return k_end;
"""

def build(real) -> SimpleNamespace:
    """This stage's kernels for scalar type ``real`` (see :func:`kernels.raster.get_kernels`)."""
    C = common(real)
    module = stage_module("backward", real)
    module_c = stage_module("backward_composite", real, wide_simd=True)
    real = C.real
    vec3 = C.vec3
    vec4 = C.vec4
    vec10 = C.vec10
    mat33 = C.mat33
    Splat = C.Splat
    c_half = C.c_half
    c_alpha_max = C.c_alpha_max
    c_row_margin = C.c_row_margin
    sh_basis = C.sh_basis
    covariance_world = C.covariance_world
    ewa_project = C.ewa_project
    scale_columns = C.scale_columns

    ctype = "float" if real == wp.float32 else "double"
    PLANE = TILE_SIZE * TILE_SIZE

    row8 = COMPOSITE_PAIR_BWD_ROW8.replace("ROW8_TYPES", ROW8_TYPES).replace("EXP8", EXP8)
    snippet = COMPOSITE_PAIR_BWD_SNIPPET.replace("ROW8_BODY", row8).replace("EXP_LANE", EXP_LANE).replace("REAL", ctype)
    snippet = snippet.replace("WW_ROW8", ROW8_COND if real == wp.float32 else "0")

    @wp.func_native(snippet)
    def composite_pair_bwd(state: wp.array(dtype=real), base: int, stop_tile: wp.array(dtype=wp.int32),
                           row_stop: wp.array(dtype=wp.int32), row_base: int, v_attr: wp.array2d(dtype=real),
                           width: int, k: int, x0: int, y0: int, nx: int, py_lo: int, py_hi: int,
                           u: real, v: real, a: real, b: real, c: real, o: real, r: real, tau: real,
                           c0: real, c1: real, c2: real, z: real, sg: int, alpha_max: real,
                           grad: wp.array(dtype=vec10), grad_index: int, row8: int,
                           row_masks: wp.array(dtype=wp.uint16)) -> int:
        """The backward of :func:`composite_pair` for one (Gaussian, tile) pair; adds the pair's 2D gradient
        (u, v, conic a, b, c, opacity, colour, depth) into ``grad[grad_index]``; ``row8`` ≠ 0 runs the AVX2 body where
        it is compiled in (ROW8_COND), which reads the pair's row blend masks that composite_fwd's AVX2 body wrote
        (``row_masks[16·k : 16·k + 16]``; the host passes row8 = 1 only when the forward wrote them). Returns 1 if
        it touched a pixel."""
        ...

    @wp.func_native(TILE_SETUP_BWD_SNIPPET.replace("REAL", ctype))
    def tile_setup_bwd(stop: wp.array(dtype=wp.int32), trans_final: wp.array(dtype=real), v_rgb: wp.array(dtype=vec3),
                       v_alpha: wp.array(dtype=real), v_depth_sum: wp.array(dtype=real), v_depth: wp.array(dtype=real),
                       depth_sum: wp.array(dtype=real), grad_flags: int, bg0: real, bg1: real, bg2: real,
                       state: wp.array(dtype=real), state_base: int, stop_tile: wp.array(dtype=wp.int32),
                       pix_base: int, row_stop: wp.array(dtype=wp.int32), row_base: int, k_begin: int, k_stop: int,
                       x0: int, y0: int, nx: int, ny: int, width: int) -> int:
        """Set up one tile's backward state (see TILE_SETUP_BWD_SNIPPET); returns the last list entry any of its
        pixels blended (k_begin − 1 if none)."""
        ...

    @wp.func_native(PREFETCH_ENTRY)
    def prefetch_entry(lists: wp.array(dtype=wp.int32), splats: wp.array(dtype=Splat), k: int, k_lo: int,
                       k_hi: int) -> int:
        """Prefetch the Splat of list entry k when k_lo ≤ k < k_hi (CPU only; changes no value). Returns 0."""
        ...

    @wp.func_native(PREFETCH_GRAD_OF_ENTRY)
    def prefetch_grad_of_entry(lists: wp.array(dtype=wp.int32), splats: wp.array(dtype=Splat),
                               grad: wp.array(dtype=vec10), grad_offset: int, k: int, k_lo: int, k_hi: int) -> int:
        """Prefetch grad[grad_offset + gid] of list entry k's Gaussian when k_lo ≤ k < k_hi (its Splat should be
        in cache already; CPU only; changes no value). Returns 0."""
        ...

    @wp.func_native(TILE_TAKE_BWD)
    def tile_take_bwd(queue: wp.array(dtype=wp.int32), claims: wp.array(dtype=wp.int32), own: int, steal: int,
                      tile_count: int) -> int:
        """The next tile of composite_bwd's schedule (see TILE_TAKE_BWD): the tile for its owner, −(tile + 2) for a
        thief, −1 when none is left."""
        ...

    @wp.func_native(STOLEN_DONE)
    def stolen_done(queue: wp.array(dtype=wp.int32), tile: int) -> int:
        """Count a finished stolen tile for its class's merge (a release increment). Returns 0."""
        ...

    @wp.func_native(ZERO_SLOTS.replace("REAL", ctype))
    def zero_slots(grad: wp.array(dtype=vec10), at: int, k_lo: int, k_hi: int) -> int:
        """Zero grad[at + k] for k_lo ≤ k < k_hi (a stolen tile's slots). Returns 0."""
        ...

    @wp.func_native(MERGE_STOLEN.replace("REAL", ctype))
    def merge_stolen_tiles(tile_start: wp.array(dtype=wp.int32), lists: wp.array(dtype=wp.int32),
                           splats: wp.array(dtype=Splat), queue: wp.array(dtype=wp.int32), tile_count: int, c: int,
                           n: int, stolen_at: int, grad: wp.array(dtype=vec10)) -> int:
        """Add the stolen tiles' slots of class c into its buffer, in tile order (see MERGE_STOLEN). Returns 0."""
        ...

    @wp.kernel(module=module_c)
    def merge_stolen(tile_start: wp.array(dtype=wp.int32), lists: wp.array(dtype=wp.int32),
                     splats: wp.array(dtype=Splat), queue: wp.array(dtype=wp.int32), tile_count: int, c: int, n: int,
                     stolen_at: int, grad2d: wp.array(dtype=vec10)):
        """dim 1, by the owner of tile class c after its composite_bwd launch (CPU)."""
        merge_stolen_tiles(tile_start, lists, splats, queue, tile_count, c, n, stolen_at, grad2d)

    @wp.kernel(module=module_c)
    def composite_bwd(
        tile_start: wp.array(dtype=wp.int32), lists: wp.array(dtype=wp.int32),
        splats: wp.array(dtype=Splat),  # [N] packed projected Gaussians
        entry_live: wp.array(dtype=wp.uint8),  # [M] forward: 0 where list entry k had no running pixel in its
        #   footprint (then no pixel takes part in its backward either: skipped, with its Splat load)
        width: int, height: int, tiles_x: int, tile_count: int,
        queue: wp.array(dtype=wp.int32),  # [16] the schedule's counters (TILE_TAKE_BWD), zero at the launch
        claims: wp.array(dtype=wp.int32),  # [T] per tile: 0 free, 1 its owner's, 2 stolen
        own: int,  # the tile class this launch owns (0, 1), −1: none (a pure thief), −2: tile = thread index (CUDA;
        #   on the CPU one launch doing every tile in order)
        steal: int,  # 1: steal from the other class once the own class is done
        scratch_block: int,  # ≥ 0: the scratch block of this launch (a CPU launch runs its tiles one after another,
        #   so one block reused tile after tile stays in L1); −1: one block per tile (CUDA: tiles run concurrently)
        n: int,  # N: class c's buffer is grad2d[c·N : (c + 1)·N]
        stolen_at: int,  # the slot of a stolen tile's list entry k is grad2d[stolen_at + k]
        background: vec3,
        trans_final: wp.array(dtype=real),  # [H·W] forward T
        stop: wp.array(dtype=wp.int32),  # [H·W] forward stop index
        v_rgb: wp.array(dtype=vec3),  # [H·W] ∂L/∂rgb
        v_alpha: wp.array(dtype=real),  # [H·W] ∂L/∂alpha
        v_depth_sum: wp.array(dtype=real),  # [H·W] ∂L/∂depth_sum
        v_depth: wp.array(dtype=real),  # [H·W] ∂L/∂depth (the normalised depth)
        depth_sum: wp.array(dtype=real),  # [H·W] forward depth_sum (for ∂depth/∂alpha)
        grad_flags: int,  # which of v_rgb (1), v_alpha (2), v_depth_sum (4), v_depth (8) are given
        v_attr: wp.array2d(dtype=real),  # [A, H·W] ∂L/∂attribution
        state: wp.array(dtype=real),  # [S·7·256] scratch (S blocks: the launches with scratch_block ≥ 0, else T),
        #   block-major SoA planes: ∂L/∂rgb (3), ∂L/∂depth_sum, T in
        #   front of the current Gaussian, S = Σ_{j behind} (f_j·v) w_j / T_behind, T_final (∂L/∂alpha − bg·∂L/∂rgb)
        stop_tile: wp.array(dtype=wp.int32),  # [S·256] scratch: stop index per tile pixel (−1 outside the image)
        row_stop: wp.array(dtype=wp.int32),  # [S·16] scratch: entries at or beyond this blend into none of the row
        grad2d: wp.array(dtype=vec10),  # [2·N + pairs] out: the two classes' buffers, by Gaussian: (u, v, conic a, b, c,
        #   opacity, rgb, depth), then the stolen tiles' slots by list entry
        row8: int,  # 1: the AVX2 pair body where it is compiled in (ROW8_COND); 0: the 16-lane loop everywhere
        row_masks: wp.array(dtype=wp.uint16),  # [16·M] composite_fwd's row blend masks (read by the AVX2 body)
    ):
        """Back to front over the tile's list, mirroring composite_fwd's pixel walk (same footprint, same α).

        With fᵢ·v = cᵢ·∂L/∂rgb + zᵢ ∂L/∂depth_sum + ∂L/∂attribution[slotᵢ] and S the same sum over the Gaussians
        behind (normalised by the transmittance behind i), ∂L/∂αᵢ = Tᵢ (fᵢ·v − S) + T_final/(1 − αᵢ)·(∂L/∂alpha −
        background·∂L/∂rgb); Tᵢ is recovered as T_{i+1}/(1 − αᵢ). Each (Gaussian, tile) pair adds its sums once
        into its tile class's buffer, at the Gaussian's index (project_bwd then reads the two buffers in order; the
        walk prefetches the slot a few entries ahead), or, on a stolen tile, into the pair's own slot (merged by the
        owner afterwards): no atomics on the CPU, no cache line of a buffer written by two threads.
        """
        tile = wp.tid()
        stolen = int(0)
        if own != -2:
            code = tile_take_bwd(queue, claims, own, steal, tile_count)
            if code == -1:
                return
            if code < -1:
                tile = -(code + 2)
                stolen = 1
            else:
                tile = code
        ty = tile / tiles_x
        tx = tile - ty * tiles_x
        x_begin = tx * TILE_SIZE
        y_begin = ty * TILE_SIZE
        x_end = wp.min(x_begin + TILE_SIZE, width)
        y_end = wp.min(y_begin + TILE_SIZE, height)
        k_begin = tile_start[tile]
        k_stop = tile_start[tile + 1]
        block = tile
        if scratch_block >= 0:
            block = scratch_block
        state_base = block * (7 * PLANE)
        pix_base = block * PLANE
        row_base = block * TILE_SIZE
        k_end = tile_setup_bwd(stop, trans_final, v_rgb, v_alpha, v_depth_sum, v_depth, depth_sum, grad_flags,
                               background[0], background[1], background[2], state, state_base, stop_tile, pix_base,
                               row_stop, row_base, k_begin, k_stop, x_begin, y_begin, x_end - x_begin,
                               y_end - y_begin, width)  # last list entry any pixel of the tile blended
        grad_offset = (tile & 1) * n
        k_prefetch_end = k_end + 1
        if stolen != 0:
            zero_slots(grad2d, stolen_at, k_begin, k_stop)
            k_prefetch_end = k_begin  # the slots are the tile's own (just zeroed): nothing to prefetch
        for kk in range(k_end - k_begin + 1):
            k = k_end - kk  # back to front
            prefetch_entry(lists, splats, k - 2 * LIST_PREFETCH, k_begin, k_end + 1)
            prefetch_grad_of_entry(lists, splats, grad2d, grad_offset, k - LIST_PREFETCH, k_begin, k_prefetch_end)
            if entry_live[k] == wp.uint8(0):
                continue
            j = lists[k]
            sp = splats[j]
            r = sp.radius
            v = sp.uv[1]
            ry = wp.min(r, sp.y_extent) + c_row_margin
            py_lo = int(wp.ceil(wp.clamp(v - ry - c_half, real(y_begin), real(y_end))))
            py_hi = int(wp.floor(wp.clamp(v + ry - c_half, real(y_begin - 1), real(y_end - 1))))
            if py_lo <= py_hi:
                col = sp.color
                dst = grad_offset + sp.gid
                if stolen != 0:
                    dst = stolen_at + k
                composite_pair_bwd(state, state_base, stop_tile, row_stop, row_base, v_attr, width, k, x_begin,
                                   y_begin, x_end - x_begin, py_lo, py_hi, sp.uv[0], v, sp.conic[0], sp.conic[1],
                                   sp.conic[2], sp.opacity, r, sp.tau, col[0], col[1], col[2], sp.depth, sp.slot,
                                   c_alpha_max, grad2d, dst, row8, row_masks)
        if stolen != 0:
            stolen_done(queue, tile)

    @wp.kernel(module=module)
    def project_bwd(
        means: wp.array(dtype=vec3), quats: wp.array(dtype=vec4), log_scales: wp.array(dtype=vec3),
        opacity_logits: wp.array(dtype=real), sh: wp.array2d(dtype=vec3), sh_count: int,
        rot_cw: mat33, trans_cw: vec3, campos: vec3,
        fx: real, fy: real, cx: real, cy: real, width: int, height: int,
        radius: wp.array(dtype=real),  # [N] forward; 0 = culled
        color: wp.array(dtype=vec3),  # [N] forward clamped SH colour (its zeros are the clamp's)
        grad2d: wp.array(dtype=vec10),  # [slices·N]
        slices: int,
        pose_grad: int,  # 1: write the per-Gaussian camera-gradient terms
        begin: int,
        v_means: wp.array(dtype=vec3), v_quats: wp.array(dtype=vec4), v_log_scales: wp.array(dtype=vec3),
        v_opacity_logits: wp.array(dtype=real), v_sh: wp.array2d(dtype=vec3),  # out, every entry written
        v_rot_cw: wp.array(dtype=mat33),  # [N] ∂L/∂R_cw per Gaussian (when pose_grad)
        v_trans_cw: wp.array(dtype=vec3),  # [N] ∂L/∂t_cw per Gaussian
        v_campos: wp.array(dtype=vec3),  # [N] ∂L/∂campos per Gaussian
    ):
        i = wp.tid() + begin
        # the gradient arrays come uninitialised (no memset of N·K·3 floats): every entry is written here
        zero3 = vec3(real(0.0), real(0.0), real(0.0))
        for k in range(sh_count, v_sh.shape[1]):  # [N, K] of vec3: one store, one load per coefficient
            v_sh[i, k] = zero3
        if radius[i] <= real(0.0):
            v_means[i] = vec3(real(0.0), real(0.0), real(0.0))
            v_quats[i] = vec4(real(0.0), real(0.0), real(0.0), real(0.0))
            v_log_scales[i] = vec3(real(0.0), real(0.0), real(0.0))
            v_opacity_logits[i] = real(0.0)
            for k in range(sh_count):
                v_sh[i, k] = zero3
            return
        gr = grad2d[i]  # the threads' sums, by Gaussian: read in order
        for s in range(1, slices):
            gr = gr + grad2d[s * radius.shape[0] + i]
        v_u = gr[0]
        v_v = gr[1]
        v_ca = gr[2]
        v_cb = gr[3]
        v_cc = gr[4]
        v_o = gr[5]
        v_col = vec3(gr[6], gr[7], gr[8])
        v_z = gr[9]
        m = means[i]
        q = quats[i]
        ls = log_scales[i]
        logit = opacity_logits[i]

        # -- opacity
        o = real(1.0) / (real(1.0) + wp.exp(-logit))
        v_opacity_logits[i] = v_o * o * (real(1.0) - o)

        # -- colour (SH); the clamp at 0 stops the gradient
        dvec = m - campos
        dn = wp.max(wp.length(dvec), real(1.0e-12))
        d = dvec / dn
        # colour = max(raw, 0): the forward's clamped colour is > 0 exactly where raw > 0 (no SH re-evaluation)
        col_fwd = color[i]
        v_raw = vec3(real(0.0), real(0.0), real(0.0))
        for ch in range(3):
            if col_fwd[ch] > real(0.0):
                v_raw[ch] = v_col[ch]
        v_d = vec3(real(0.0), real(0.0), real(0.0))
        for k in range(16):  # constant trip count: Warp unrolls it, so each sh_basis(k) folds to its one case
            if k < sh_count:
                yb = sh_basis(k, d[0], d[1], d[2])
                v_sh[i, k] = vec3(yb[0] * v_raw[0], yb[0] * v_raw[1], yb[0] * v_raw[2])
                shk = sh[i, k]
                s_dot = shk[0] * v_raw[0] + shk[1] * v_raw[1] + shk[2] * v_raw[2]
                v_d = v_d + s_dot * vec3(yb[1], yb[2], yb[3])
        v_dvec = (v_d - d * wp.dot(d, v_d)) / dn
        v_m = v_dvec

        # -- recompute the projection
        pc = rot_cw * m + trans_cw
        z = pc[2]
        qn2 = wp.dot(q, q)
        qnorm = wp.sqrt(qn2)
        qn = q / qnorm
        rg, sc, mm, cov_w = covariance_world(qn, ls)
        cov_c = rot_cw * cov_w * wp.transpose(rot_cw)
        a, b, c, j0, j1, x_free, y_free, tx, ty = ewa_project(pc, cov_c, fx, fy, cx, cy, width, height)
        rz = real(1.0) / z
        det = a * c - b * b
        ia = c / det
        ib = -b / det
        ic = a / det

        # -- conic (A, B, C) = (c, −b, a)/det → 2D covariance entries (a, b, c)
        v_a = -ia * ia * v_ca - ia * ib * v_cb - ib * ib * v_cc
        v_b = real(-2.0) * ia * ib * v_ca - (ia * ic + ib * ib) * v_cb - real(2.0) * ib * ic * v_cc
        v_c = -ib * ib * v_ca - ib * ic * v_cb - ic * ic * v_cc

        # -- a = j0ᵀ Σc j0, b = j0ᵀ Σc j1, c = j1ᵀ Σc j1
        cov_c_t = wp.transpose(cov_c)
        v_j0 = v_a * ((cov_c + cov_c_t) * j0) + v_b * (cov_c * j1)
        v_j1 = v_c * ((cov_c + cov_c_t) * j1) + v_b * (cov_c_t * j0)
        v_cov_c = v_a * wp.outer(j0, j0) + v_b * wp.outer(j0, j1) + v_c * wp.outer(j1, j1)

        # -- Σc = R Σ Rᵀ
        v_cov_w = wp.transpose(rot_cw) * v_cov_c * rot_cw

        # -- Σ = M Mᵀ, M = R(q) diag(s)
        v_mm = (v_cov_w + wp.transpose(v_cov_w)) * mm
        v_rg = scale_columns(v_mm, sc)
        v_ls = vec3(real(0.0), real(0.0), real(0.0))
        for col_j in range(3):
            acc = real(0.0)
            for row_i in range(3):
                acc = acc + v_mm[row_i, col_j] * rg[row_i, col_j]
            v_ls[col_j] = acc * sc[col_j]
        v_log_scales[i] = v_ls
        w = qn[0]
        x = qn[1]
        y = qn[2]
        zq = qn[3]
        two = real(2.0)
        g_w = two * (-zq * v_rg[0, 1] + y * v_rg[0, 2] + zq * v_rg[1, 0] - x * v_rg[1, 2] - y * v_rg[2, 0]
                     + x * v_rg[2, 1])
        g_x = two * (y * v_rg[0, 1] + zq * v_rg[0, 2] + y * v_rg[1, 0] - two * x * v_rg[1, 1] - w * v_rg[1, 2]
                     + zq * v_rg[2, 0] + w * v_rg[2, 1] - two * x * v_rg[2, 2])
        g_y = two * (-two * y * v_rg[0, 0] + x * v_rg[0, 1] + w * v_rg[0, 2] + x * v_rg[1, 0] + zq * v_rg[1, 2]
                     - w * v_rg[2, 0] + zq * v_rg[2, 1] - two * y * v_rg[2, 2])
        g_z = two * (-two * zq * v_rg[0, 0] - w * v_rg[0, 1] + x * v_rg[0, 2] + w * v_rg[1, 0]
                     - two * zq * v_rg[1, 1] + y * v_rg[1, 2] + x * v_rg[2, 0] + y * v_rg[2, 1])
        v_qn = vec4(g_w, g_x, g_y, g_z)
        v_quats[i] = (v_qn - qn * wp.dot(qn, v_qn)) / qnorm

        # -- J (with the FOV clamp) and the projected mean → camera point
        v_pc = vec3(real(0.0), real(0.0), v_z)
        rz2 = rz * rz
        rz3 = rz2 * rz
        v_pc[2] = v_pc[2] - fx * rz2 * v_j0[0] - fy * rz2 * v_j1[1]
        if x_free:
            v_pc[0] = v_pc[0] - fx * rz2 * v_j0[2]
            v_pc[2] = v_pc[2] + real(2.0) * fx * tx * rz3 * v_j0[2]
        else:
            v_pc[2] = v_pc[2] + fx * tx * rz3 * v_j0[2]
        if y_free:
            v_pc[1] = v_pc[1] - fy * rz2 * v_j1[2]
            v_pc[2] = v_pc[2] + real(2.0) * fy * ty * rz3 * v_j1[2]
        else:
            v_pc[2] = v_pc[2] + fy * ty * rz3 * v_j1[2]
        v_pc[0] = v_pc[0] + fx * rz * v_u
        v_pc[1] = v_pc[1] + fy * rz * v_v
        v_pc[2] = v_pc[2] - fx * pc[0] * rz2 * v_u - fy * pc[1] * rz2 * v_v

        # -- p = R μ + t
        v_m = v_m + wp.transpose(rot_cw) * v_pc
        v_means[i] = v_m
        if pose_grad != 0:  # Σc = R Σ Rᵀ, p = R μ + t (only with a pose gradient: four 3×3 products saved)
            v_rot = v_cov_c * rot_cw * wp.transpose(cov_w) + wp.transpose(v_cov_c) * rot_cw * cov_w
            v_rot_cw[i] = v_rot + wp.outer(v_pc, m)
            v_trans_cw[i] = v_pc
            v_campos[i] = -v_dvec


    project_bwd8 = None
    if real == wp.float32:
        @wp.func_native(project8_snippet(PROJECT_BWD8_SNIPPET))
        def project_bwd8_block(
            means: wp.array(dtype=vec3), quats: wp.array(dtype=vec4), log_scales: wp.array(dtype=vec3),
            opacity_logits: wp.array(dtype=real), sh: wp.array2d(dtype=vec3), sh_count: int,
            rot_cw: mat33, trans_cw: vec3, campos: vec3, fx: real, fy: real, cx: real, cy: real, width: int,
            height: int, radius: wp.array(dtype=real), color: wp.array(dtype=vec3), grad2d: wp.array(dtype=vec10),
            slices: int, pose_grad: int, i0: int, end: int, v_means: wp.array(dtype=vec3),
            v_quats: wp.array(dtype=vec4), v_log_scales: wp.array(dtype=vec3), v_opacity_logits: wp.array(dtype=real),
            v_sh: wp.array2d(dtype=vec3), v_rot_cw: wp.array(dtype=mat33), v_trans_cw: wp.array(dtype=vec3),
            v_campos: wp.array(dtype=vec3)) -> int:
            """project_bwd of Gaussians i0 … min(i0 + 8, end) − 1 (see PROJECT_BWD8_SNIPPET). Returns 1, or 0 where
            the AVX2 body is not compiled in (nothing written)."""
            ...

        @wp.kernel(module=module)
        def project_bwd8(
            means: wp.array(dtype=vec3), quats: wp.array(dtype=vec4), log_scales: wp.array(dtype=vec3),
            opacity_logits: wp.array(dtype=real), sh: wp.array2d(dtype=vec3), sh_count: int,
            rot_cw: mat33, trans_cw: vec3, campos: vec3, fx: real, fy: real, cx: real, cy: real, width: int,
            height: int, radius: wp.array(dtype=real), color: wp.array(dtype=vec3), grad2d: wp.array(dtype=vec10),
            slices: int, pose_grad: int, begin: int, end: int, v_means: wp.array(dtype=vec3),
            v_quats: wp.array(dtype=vec4), v_log_scales: wp.array(dtype=vec3), v_opacity_logits: wp.array(dtype=real),
            v_sh: wp.array2d(dtype=vec3), v_rot_cw: wp.array(dtype=mat33), v_trans_cw: wp.array(dtype=vec3),
            v_campos: wp.array(dtype=vec3), done: wp.array(dtype=wp.int32)):
            """dim ⌈(end − begin)/8⌉: project_bwd of Gaussians [begin, end), 8 per thread (AVX2 CPUs);
            done[0] = 1 when the 8-lane body ran (0: not compiled in here, run project_bwd instead)."""
            t = wp.tid()
            ran = project_bwd8_block(means, quats, log_scales, opacity_logits, sh, sh_count, rot_cw, trans_cw, campos,
                                     fx, fy, cx, cy, width, height, radius, color, grad2d, slices, pose_grad,
                                     begin + 8 * t, end, v_means, v_quats, v_log_scales, v_opacity_logits, v_sh,
                                     v_rot_cw, v_trans_cw, v_campos)
            if t == 0:
                done[0] = ran


    return SimpleNamespace(composite_bwd=composite_bwd, merge_stolen=merge_stolen, project_bwd=project_bwd,
                           project_bwd8=project_bwd8)
