"""Shared pieces of the tile rasterizer's stages (:mod:`kernels.raster`): constants, vector types, the
per-float-type Warp module of each stage, the SH / rotation helpers, the packed ``Splat`` struct, and the
``exp`` lane code of the native compositing snippets (compositing and its backward share it, so both see
exactly the same α).

The 3DGS numbers live here (``ALPHA_MAX``, ``T_MIN``, ...); the torch twin (:mod:`kernels.raster_reference`)
states them again on its own, so a changed constant here makes the kernel–twin tests fail.
"""

import threading
from types import SimpleNamespace
from typing import Any

import warp as wp

from wamwarp import _warp  # noqa: F401  (kernel cache)

__all__ = ["F8_TYPES", "F8_MINMAX", "F8_TRANSPOSE", "PROJECT8_HELPERS", "PROJECT8_PROJECTION", "PROJECT8_SH_ROWS16", "project8_snippet", "EXP_LANE", "EXP8", "ROW8_COND", "ROW8_TYPES", "TILE_TAKE", "TILE_SET_READY", "PREFETCH_ENTRY", "PREFETCH_GRAD_OF_ENTRY", "PREFETCH_GATHER", "TILE_TAKE_BWD", "STOLEN_DONE", "MERGE_STOLEN", "ZERO_SLOTS", "LIST_PREFETCH", "TILE_SIZE", "ALPHA_MIN", "ALPHA_MAX", "T_MIN", "COV2D_EPS", "SIGMA_EXTENT", "SH_C0", "ROW_MARGIN",
           "DEPTH_KEY_CULLED", "common", "stage_module"]

TILE_SIZE = 16
ALPHA_MIN = 1.0 / 255.0  # skip α below this
ALPHA_MAX = 0.99  # clamp α
T_MIN = 1e-4  # stop once the transmittance would fall to this
COV2D_EPS = 0.3  # added to the 2D covariance diagonal (pixels²)
SIGMA_EXTENT = 3.0  # box half-size in standard deviations
SH_C0 = 0.28209479177387814
ROW_MARGIN = 0.01  # widen the rows a Gaussian visits (pixels); the per-pixel α test stays exact
DEPTH_KEY_CULLED = 3.0e38

# C++ statement block for the native compositing snippets: ``REAL G = exp(p)`` for one SIMD lane. float: Cephes'
# expf (Cody–Waite reduction by ln 2, degree-5 minimax on |r| ≤ ½ ln 2, ≤ ~1 ulp for the p ≤ 0 used here,
# p clamped at −87 so masked lanes stay finite) in plain arithmetic the compiler vectorises; double: wp::exp
# (the fp64 build serves the finite-difference tests, where accuracy, not speed, counts).
EXP_LANE = r"""
#if defined(__CUDA_ARCH__)
#define WW_RINT rintf
#define WW_MEMCPY memcpy
#else
#define WW_RINT __builtin_rintf
#define WW_MEMCPY __builtin_memcpy
#endif
        REAL G;
        if (sizeof(REAL) == 4) {
            const float pc = p < -87.0f ? -87.0f : (float)p;
            const float kf = WW_RINT(pc * 1.44269504088896341f);
            float x = pc - kf * 0.693359375f;
            x = x - kf * -2.12194440e-4f;
            const float xx = x * x;
            float y = 1.9875691500e-4f;
            y = y * x + 1.3981999507e-3f;
            y = y * x + 8.3334519073e-3f;
            y = y * x + 4.1665795894e-2f;
            y = y * x + 1.6666665459e-1f;
            y = y * x + 5.0000001201e-1f;
            y = y * xx + x + 1.0f;
            const int bits = ((int)kf + 127) << 23;
            float scale;
            WW_MEMCPY(&scale, &bits, 4);
            G = (REAL)(y * scale);
        } else {
            G = (REAL)wp::exp((double)p);
        }
"""

# The 8-lane row code of the compositing snippets on AVX2 CPUs without AVX-512 (float32 only; the float64 build,
# AVX-512 CPUs and CUDA keep the 16-lane loops). ROW8_COND is the preprocessor test, ROW8_TYPES the vector types
# (clang/gcc vector extensions and x86 builtins: Warp's JIT has no <immintrin.h>), EXP8 the same Cephes expf as
# EXP_LANE on one 8-lane vector, operation for operation (so the same bits: no FMA contraction in these builds).
ROW8_COND = "(defined(__AVX2__) && !defined(__AVX512F__) && !defined(__CUDA_ARCH__))"
ROW8_TYPES = r"""
    typedef float f8 __attribute__((vector_size(32)));
    typedef int i8 __attribute__((vector_size(32)));
    typedef float f8u __attribute__((vector_size(32), aligned(4)));
    typedef int i8u __attribute__((vector_size(32), aligned(4)));
    // the exp constants as opaque register values (the empty asm): the compiler keeps or spills them instead of
    // reloading each from the constant pool through a 64-bit address at every use (two instructions each)
#define WW_OPAQUE(x) __asm__("" : "+x"(x))
    f8 K_m87 = (f8){} - 87.0f, K_log2e = (f8){} + 1.44269504088896341f, K_ln2_hi = (f8){} + 0.693359375f,
       K_ln2_lo = (f8){} - 2.12194440e-4f, K_p0 = (f8){} + 1.9875691500e-4f, K_p1 = (f8){} + 1.3981999507e-3f,
       K_p2 = (f8){} + 8.3334519073e-3f, K_p3 = (f8){} + 4.1665795894e-2f, K_p4 = (f8){} + 1.6666665459e-1f,
       K_p5 = (f8){} + 5.0000001201e-1f, K_one = (f8){} + 1.0f;
    i8 K_127 = (i8){} + 127;
    WW_OPAQUE(K_m87); WW_OPAQUE(K_log2e); WW_OPAQUE(K_ln2_hi); WW_OPAQUE(K_ln2_lo); WW_OPAQUE(K_p0);
    WW_OPAQUE(K_p1); WW_OPAQUE(K_p2); WW_OPAQUE(K_p3); WW_OPAQUE(K_p4); WW_OPAQUE(K_p5); WW_OPAQUE(K_one);
    WW_OPAQUE(K_127);
"""

# The 8-Gaussian SIMD bodies of project_fwd8 (kernels.raster_project) and project_bwd8 (kernels.raster_backward):
# their shared helpers (wp::max/min with their NaN rule, wp::mul of matrices and of a matrix and a vector, wp::dot,
# the 8×8 transpose), the group's lanes (WW_GATHER / WW_SCATTER: lanes past ``end`` repeat the last Gaussian, and
# store nothing), and the transposed load of 16-coefficient SH rows (six 8-float loads per Gaussian, the next
# groups' rows prefetched). Both snippets take the parameters sh, i0 and end.
#
# The 8-lane vector types (clang/gcc vector extensions), wp::max / wp::min with their NaN rule, and the 8×8
# transpose: C++ text shared by PROJECT8_HELPERS and kernels.edge_attention_simd's body (each piece starts with a
# newline, dropped where it is joined).
F8_TYPES = r"""
    typedef float f8 __attribute__((vector_size(32)));
    typedef int i8 __attribute__((vector_size(32)));
    typedef float f8u __attribute__((vector_size(32), aligned(4)));
"""
F8_MINMAX = r"""
    // wp::max / wp::min on the CPU: (a >= b) ? a : ((b == b) ? b : a), (a <= b) ? a : ((b == b) ? b : a)
    auto sel = [](i8 m, f8 a, f8 b) { return __builtin_ia32_blendvps256(b, a, (f8)m); };
    auto wmax = [&](f8 a, f8 b) { return sel(a >= b, a, sel(b == b, b, a)); };
    auto wmin = [&](f8 a, f8 b) { return sel(a <= b, a, sel(b == b, b, a)); };
"""
F8_TRANSPOSE = r"""
    // 8×8 transpose of r[0..7] (unpack, shuffle, 128-bit lane swap): r[j][l] becomes the old r[l][j]
    auto tr8 = [](f8* r) {
        f8 t[8], u[8];
        for (int p = 0; p < 4; ++p) {
            t[2 * p] = __builtin_shufflevector(r[2 * p], r[2 * p + 1], 0, 8, 1, 9, 4, 12, 5, 13);
            t[2 * p + 1] = __builtin_shufflevector(r[2 * p], r[2 * p + 1], 2, 10, 3, 11, 6, 14, 7, 15);
        }
        for (int p = 0; p < 2; ++p) {
            const int o4 = 4 * p;
            u[o4 + 0] = __builtin_shufflevector(t[o4 + 0], t[o4 + 2], 0, 1, 8, 9, 4, 5, 12, 13);
            u[o4 + 1] = __builtin_shufflevector(t[o4 + 0], t[o4 + 2], 2, 3, 10, 11, 6, 7, 14, 15);
            u[o4 + 2] = __builtin_shufflevector(t[o4 + 1], t[o4 + 3], 0, 1, 8, 9, 4, 5, 12, 13);
            u[o4 + 3] = __builtin_shufflevector(t[o4 + 1], t[o4 + 3], 2, 3, 10, 11, 6, 7, 14, 15);
        }
        for (int j = 0; j < 4; ++j) {
            r[j] = __builtin_shufflevector(u[j], u[j + 4], 0, 1, 2, 3, 8, 9, 10, 11);
            r[j + 4] = __builtin_shufflevector(u[j], u[j + 4], 4, 5, 6, 7, 12, 13, 14, 15);
        }
    };
"""
_P8_ZERO = r"""
    const f8 zero = {};
    const f8 one = zero + 1.0f;
"""
_P8_MID = r"""
    auto fma8 = [](f8 a, f8 b, f8 c) { return __builtin_elementwise_fma(a, b, c); };  // muladd<float>: fmaf
    // one 3×3 matrix of 8-lane entries; mat-mat products as wp::mul (sum = fmaf(a_ik, b_kj, sum) from 0)
    struct M3 { f8 m[3][3]; };
    auto matmul = [&](const M3& a, const M3& b) {
        M3 t;
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) {
                f8 s = zero;
                for (int k = 0; k < 3; ++k) s = fma8(a.m[i][k], b.m[k][j], s);
                t.m[i][j] = s;
            }
        return t;
    };
    auto transp = [](const M3& a) {
        M3 t;
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) t.m[i][j] = a.m[j][i];
        return t;
    };
    // wp::mul(mat, vec): r = col0·v0, r += col1·v1, r += col2·v2
    auto matvec = [](const M3& a, const f8* v, f8* r) {
        for (int i = 0; i < 3; ++i) r[i] = a.m[i][0] * v[0];
        for (int i = 0; i < 3; ++i) r[i] = r[i] + a.m[i][1] * v[1];
        for (int i = 0; i < 3; ++i) r[i] = r[i] + a.m[i][2] * v[2];
    };
    auto dot3 = [](const f8* a, const f8* b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; };
    auto uni = [&](const wp::mat_t<3, 3, float>& a) {
        M3 t;
        for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) t.m[i][j] = zero + a.data[i][j];
        return t;
    };

"""
_P8_TAIL = r"""
    const int cnt = end - i0 < 8 ? end - i0 : 8;
    int idx[8];
    for (int l = 0; l < 8; ++l) idx[l] = i0 + (l < cnt ? l : cnt - 1);  // lanes past the end repeat the last one
    float buf[8];
#define WW_GATHER(dst, expr) { for (int l = 0; l < 8; ++l) { const int i = idx[l]; buf[l] = (expr); } \
        dst = *(const f8u*)buf; }
#define WW_SCATTER(src, lhs) { *(f8u*)buf = (src); for (int l = 0; l < cnt; ++l) { const int i = idx[l]; \
        lhs = buf[l]; } }
"""
PROJECT8_HELPERS = "\n" + "".join(x[1:] for x in (F8_TYPES, _P8_ZERO, F8_MINMAX, _P8_MID, F8_TRANSPOSE, _P8_TAIL))
PROJECT8_SH_ROWS16 = r"""
    if (rows16) {
        for (int l = 0; l < 8; ++l) {  // the next groups' rows
            const int ahead = i0 + 16 + l < end ? i0 + 16 + l : end - 1;
            const char* pr = (const char*)sh.data + (long long)ahead * sh.strides[0];
            __builtin_prefetch(pr, 0, 0); __builtin_prefetch(pr + 64, 0, 0); __builtin_prefetch(pr + 128, 0, 0);
        }
        for (int blk = 0; blk < 6; ++blk) {
            f8 r[8];
            for (int l = 0; l < 8; ++l)
                r[l] = *(const f8u*)((const float*)((const char*)sh.data + (long long)idx[l] * sh.strides[0]) + 8 * blk);
            tr8(r);
            for (int j = 0; j < 8; ++j) shT[8 * blk + j] = r[j];
        }
    }
"""

# the projection both recompute the same way: camera point pc, z, the unit quaternion qn (of norm qnorm), R(q) rg,
# the scales sc, M = R(q) diag(sc) mm, Σ cov_w, Σc cov_c, and ewa_project's rz, FOV clamp (x_free, y_free, tx, ty),
# Jacobian rows j0, j1 and the dilated 2D covariance (a, b, c) with its determinant det
PROJECT8_PROJECTION = r"""
    const M3 R = uni(rot_cw);
    f8 pc[3];
    matvec(R, m, pc);
    for (int c = 0; c < 3; ++c) pc[c] = pc[c] + trans_cw.c[c];
    const f8 z = pc[2];
    const f8 qn2 = ((zero + q[0] * q[0]) + q[1] * q[1]) + q[2] * q[2] + q[3] * q[3];
    const f8 qnorm = __builtin_elementwise_sqrt(qn2);
    f8 qn[4];
    for (int c = 0; c < 4; ++c) qn[c] = q[c] / qnorm;
    M3 rg;
    {
        const f8 w = qn[0], qx = qn[1], qy = qn[2], qz = qn[3];
        rg.m[0][0] = one - 2.0f * (qy * qy + qz * qz); rg.m[0][1] = 2.0f * (qx * qy - w * qz);
        rg.m[0][2] = 2.0f * (qx * qz + w * qy);
        rg.m[1][0] = 2.0f * (qx * qy + w * qz); rg.m[1][1] = one - 2.0f * (qx * qx + qz * qz);
        rg.m[1][2] = 2.0f * (qy * qz - w * qx);
        rg.m[2][0] = 2.0f * (qx * qz - w * qy); rg.m[2][1] = 2.0f * (qy * qz + w * qx);
        rg.m[2][2] = one - 2.0f * (qx * qx + qy * qy);
    }
    f8 sc[3];
    for (int c = 0; c < 3; ++c) WW_GATHER(sc[c], wp::exp(log_scales.data[i].c[c]));
    M3 mm;
    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) mm.m[r][c] = rg.m[r][c] * sc[c];
    const M3 cov_w = matmul(mm, transp(mm));
    const M3 cov_c = matmul(matmul(R, cov_w), transp(R));
    // ewa_project
    const f8 rz = one / z;
    const float tan_x = 0.5f * (float)width / fx;
    const float tan_y = 0.5f * (float)height / fy;
    const float lim_x_pos = ((float)width - cx) / fx + (float)0.3 * tan_x;
    const float lim_x_neg = cx / fx + (float)0.3 * tan_x;
    const float lim_y_pos = ((float)height - cy) / fy + (float)0.3 * tan_y;
    const float lim_y_neg = cy / fy + (float)0.3 * tan_y;
    const f8 xr = pc[0] * rz, yr = pc[1] * rz;
    const i8 x_free = (xr >= -lim_x_neg) & (xr <= lim_x_pos);
    const i8 y_free = (yr >= -lim_y_neg) & (yr <= lim_y_pos);
    const f8 tx = z * wmin(zero + lim_x_pos, wmax(zero - lim_x_neg, xr));
    const f8 ty = z * wmin(zero + lim_y_pos, wmax(zero - lim_y_neg, yr));
    const f8 j0[3] = {fx * rz, zero, -fx * tx * rz * rz};
    const f8 j1[3] = {zero, fy * rz, -fy * ty * rz * rz};
    f8 t0[3], t1[3];
    matvec(cov_c, j0, t0);
    matvec(cov_c, j1, t1);
    const float eps2d = (float)0.3;
    const f8 a = dot3(j0, t0) + eps2d;
    const f8 b = dot3(j0, t1);
    const f8 c = dot3(j1, t1) + eps2d;
    const f8 det = a * c - b * b;
"""


def project8_snippet(snippet: str) -> str:
    """``snippet`` with WW_ROW8, WW_PROJECT8_HELPERS, WW_SH_ROWS16 and WW_PROJECTION filled in (see
    PROJECT8_HELPERS)."""
    return (snippet.replace("WW_PROJECT8_HELPERS", PROJECT8_HELPERS).replace("WW_SH_ROWS16", PROJECT8_SH_ROWS16)
            .replace("WW_PROJECTION", PROJECT8_PROJECTION).replace("WW_ROW8", ROW8_COND))

EXP8 = r"""
    f8 G;
    {
        const f8 pc = __builtin_ia32_blendvps256(p, K_m87, (f8)(p < K_m87));
        const f8 kf = __builtin_ia32_roundps256(pc * K_log2e, 4);
        f8 x = pc - kf * K_ln2_hi;
        x = x - kf * K_ln2_lo;
        const f8 xx = x * x;
        f8 y = K_p0;
        y = y * x + K_p1;
        y = y * x + K_p2;
        y = y * x + K_p3;
        y = y * x + K_p4;
        y = y * x + K_p5;
        y = y * xx + x + K_one;
        const i8 bits = (__builtin_convertvector(kf, i8) + K_127) << 23;
        G = y * (f8)bits;
    }
"""

# C++ bodies of the native prefetch helpers (CPU only; they change no value). A tile's list walk loads one 64-byte
# Splat per entry, at depth ranks scattered over the whole array, and the backward also adds into the thread's
# gradient buffer at the entry's Gaussian: each entry's loads missed the caches, and the long per-entry SIMD
# body leaves the core no room to overlap them (a third of composite_bwd's time). So the walks prefetch the
# Splat of the entry 2·LIST_PREFETCH ahead (PREFETCH_ENTRY) and, in the backward, the gradient slot of the
# entry LIST_PREFETCH ahead (PREFETCH_GRAD_OF_ENTRY: its Splat, holding the Gaussian id, is in cache by then).
LIST_PREFETCH = 3
PREFETCH_ENTRY = r"""
#if !defined(__CUDA_ARCH__)
    if (k >= k_lo && k < k_hi) {
        const char* sp = (const char*)(splats.data + lists.data[k]);
        __builtin_prefetch(sp, 0, 3);
        __builtin_prefetch(sp + sizeof(splats.data[0]) - 1, 0, 3);
    }
#endif
    return 0;
"""
PREFETCH_GRAD_OF_ENTRY = r"""
#if !defined(__CUDA_ARCH__)
    if (k >= k_lo && k < k_hi) {
        const char* gp = (const char*)(grad.data + grad_offset + splats.data[lists.data[k]].gid);
        __builtin_prefetch(gp, 1, 3);
        __builtin_prefetch(gp + sizeof(grad.data[0]) - 1, 1, 3);
    }
#endif
    return 0;
"""

# pack_splats gathers one Splat and one rectangle per depth rank at random Gaussian indices: latency-bound (on
# scene (b) its 2-thread section took as long as the 1-thread pack). Prefetch the ones 16 slots ahead (the ids
# below N are valid; CPU only).
PREFETCH_GATHER = r"""
#if !defined(__CUDA_ARCH__)
    const int ahead = j + 16;
    if (ahead < splat_g.shape[0]) {
        const int g = order.data[ahead];
        const char* sp = (const char*)(splat_g.data + g);
        __builtin_prefetch(sp, 0, 3);
        __builtin_prefetch(sp + sizeof(splat_g.data[0]) - 1, 0, 3);
        __builtin_prefetch(rect.data + g, 0, 3);
    }
#endif
    return 0;
"""

# C++ bodies of the forward compositing's tile queue (tiles are per-tile independent there, so which thread
# composites a tile changes no value). Tile set p is a band of whole tile rows, the tiles [b(p), b(p + 1)) with
# b(p) = ⌊p·tiles_y / sets⌋·tiles_x (the tiles whose lists job p scattered: neighbouring tiles, which share
# Gaussians, stay on one thread, and the scatter clamps a rectangle's rows to its band instead of stepping
# through every other tile); queue[p] counts the tiles of set p handed out, queue[sets + p] is 1 once set p's
# lists are complete. TILE_TAKE hands out the next tile of the caller's own set, then of the others whose lists
# are complete (a job that finishes early takes over the rest of a slower job's tiles); −1 when none is left.
# Real atomics on the CPU too (Warp's CPU atomic_add is a plain add: CPU launches normally run one at a time).
TILE_TAKE = r"""
    for (int s = 0; s < sets; ++s) {
        const int p = (own + s) % sets;
        const int tiles_y = tile_count / tiles_x;
        const int b_p = (p * tiles_y / sets) * tiles_x;
        const int n_p = ((p + 1) * tiles_y / sets) * tiles_x - b_p;
#if defined(__CUDA_ARCH__)
        if (s > 0 && atomicAdd(queue.data + sets + p, 0) == 0) continue;
        const int i = atomicAdd(queue.data + p, 1);
#else
        if (s > 0 && __atomic_load_n(queue.data + sets + p, __ATOMIC_ACQUIRE) == 0) continue;
        const int i = __atomic_fetch_add(queue.data + p, 1, __ATOMIC_RELAXED);
#endif
        if (i < n_p) return b_p + i;
    }
    return -1;
"""
TILE_SET_READY = r"""
#if defined(__CUDA_ARCH__)
    __threadfence();
    atomicExch(queue.data + sets + p, 1);
#else
    __atomic_store_n(queue.data + sets + p, 1, __ATOMIC_RELEASE);
#endif
    return 0;
"""

# composite_bwd's schedule (CPU). The tiles fall in two classes, even and odd tile index, each summed into its own
# per-Gaussian gradient buffer in ascending tile order: the order of the earlier static split over two threads, so
# its bits. Job c < 2 owns class c and takes its tiles from the front, ascending; a job that has run out of work
# (and any job beyond the second) steals tiles of the other class from the back, descending; a claim per tile
# (compare-and-swap) settles which of the two gets a tile. A stolen tile's pairs write their sums into slots of
# their own (by list entry) instead of the class buffer, and once the owner has stopped (at the first tile it found
# claimed) and the thieves have finished, the owner adds the stolen tiles' slots into its buffer in ascending tile
# order (MERGE_STOLEN): the same sequence of additions as if it had done those tiles itself. So the gradients are
# the same bits for any thread count and any schedule. queue[16] (zero at the launch): [c] front and [2 + c] back
# counters of class c, [4 + c] stolen tiles finished, [6 + c] 1 + the owner's stopping index, [8 + c] owner done,
# [10 + c] nothing left to steal. Returns the tile for its owner, −(tile + 2) for a thief, −1 when nothing is left.
TILE_TAKE_BWD = r"""
#if !defined(__CUDA_ARCH__)
    int* qd = queue.data;
    if (own >= 0 && __atomic_load_n(qd + 8 + own, __ATOMIC_RELAXED) == 0) {
        const int n_c = (tile_count - own + 1) / 2;
        const int i = __atomic_fetch_add(qd + own, 1, __ATOMIC_RELAXED);
        if (i < n_c) {
            int expect = 0;
            if (__atomic_compare_exchange_n(claims.data + own + 2 * i, &expect, 1, false, __ATOMIC_ACQ_REL,
                                            __ATOMIC_ACQUIRE))
                return own + 2 * i;
        }
        __atomic_store_n(qd + 6 + own, (i < n_c ? i : n_c) + 1, __ATOMIC_RELEASE);
        __atomic_store_n(qd + 8 + own, 1, __ATOMIC_RELAXED);
    }
    if (!steal) return -1;
    for (int s = 0; s < 2; ++s) {
        const int c = own >= 0 ? 1 - own : s;
        if (__atomic_load_n(qd + 10 + c, __ATOMIC_RELAXED) == 0) {
            const int n_c = (tile_count - c + 1) / 2;
            const int i = __atomic_fetch_add(qd + 2 + c, 1, __ATOMIC_RELAXED);
            if (i < n_c) {
                const int t = c + 2 * (n_c - 1 - i);
                int expect = 0;
                if (__atomic_compare_exchange_n(claims.data + t, &expect, 2, false, __ATOMIC_ACQ_REL,
                                                __ATOMIC_ACQUIRE))
                    return -(t + 2);
            }
            __atomic_store_n(qd + 10 + c, 1, __ATOMIC_RELAXED);
        }
        if (own >= 0) break;
    }
#endif
    return -1;
"""
# A thief has finished stolen tile t (its slots are written): count it for the owner's merge.
STOLEN_DONE = r"""
#if !defined(__CUDA_ARCH__)
    __atomic_fetch_add(queue.data + 4 + (tile & 1), 1, __ATOMIC_RELEASE);
#endif
    return 0;
"""
# dim 1, run by the owner of class c after its compositing launch: wait until the thieves have finished the tiles
# they took from class c (from the owner's stopping index to the class's end), then add their slots into the class
# buffer in ascending tile order and entry order (each slot holds one pair's sums; the tile's other slots are zero).
MERGE_STOLEN = r"""
#if !defined(__CUDA_ARCH__)
    const int n_c = (tile_count - c + 1) / 2;
    const int stop_i = __atomic_load_n(queue.data + 6 + c, __ATOMIC_ACQUIRE) - 1;
    if (stop_i < 0) return 0;  // the owner never ran (no tiles)
    const int stolen = n_c - stop_i;
    while (__atomic_load_n(queue.data + 4 + c, __ATOMIC_ACQUIRE) < stolen) {
#if defined(__x86_64__) || defined(__i386__)
        __builtin_ia32_pause();
#endif
    }
    for (int i = stop_i; i < n_c; ++i) {
        const int t = c + 2 * i;
        for (int k = tile_start.data[t]; k < tile_start.data[t + 1]; ++k) {
            REAL* dst = (REAL*)(grad.data + (long long)c * n + splats.data[lists.data[k]].gid);
            const REAL* src = (const REAL*)(grad.data + stolen_at + k);
            for (int j = 0; j < 10; ++j) dst[j] += src[j];
        }
    }
#endif
    return 0;
"""
# A stolen tile's slots (list entries k_lo ≤ k < k_hi, at grad[at + k]) start at zero.
ZERO_SLOTS = r"""
    REAL* p = (REAL*)(grad.data + at + k_lo);
    for (long long j = 0; j < 10LL * (k_hi - k_lo); ++j) p[j] = (REAL)0;
    return 0;
"""

_LOCK = threading.Lock()
_COMMON: dict = {}


def stage_module(stage: str, real, *, wide_simd: bool = False):
    """The Warp module of one stage for one float type, e.g. ``kernels.raster.f32.composite``: a change to one
    stage recompiles only that stage. Warp's adjoints are off (the backward is written by hand).

    ``wide_simd``: let the compiler use 512-bit vectors where the CPU has them (clang's default for AVX-512 CPUs
    is 256 bits); the compositing snippets work on 16-pixel tile rows, one AVX-512 register of float32 (on AVX2
    CPUs their ROW8 bodies use 8-lane vectors, see ROW8_COND)."""
    suffix = "f32" if real == wp.float32 else "f64"
    module = wp.get_module(f"kernels.raster.{suffix}.{stage}")
    module.options["enable_backward"] = False
    if wide_simd:
        module.options["cpu_compiler_flags"] = "-march=native -mprefer-vector-width=512"
    return module


def common(real) -> SimpleNamespace:
    """Types, constants and ``wp.func`` helpers for scalar type ``real`` (built once per process)."""
    with _LOCK:
        if real not in _COMMON:
            _COMMON[real] = _build_common(real)
        return _COMMON[real]


def _build_common(real):  # noqa: C901 - one namespace per float type
    vec2 = wp.types.vector(2, real)
    vec3 = wp.types.vector(3, real)
    vec4 = wp.types.vector(4, real)
    vec5 = wp.types.vector(5, real)
    vec8 = wp.types.vector(8, real)
    vec10 = wp.types.vector(10, real)
    mat33 = wp.types.matrix((3, 3), real)
    vec16i = wp.types.vector(TILE_SIZE, wp.int32)

    c_half = real(0.5)
    c_row_margin = real(ROW_MARGIN)
    c_eps2d = real(COV2D_EPS)

    # ------------------------------------------------------------------ SH, rotation, view direction
    @wp.func
    def sh_basis(k: int, x: real, y: real, z: real):
        """Real SH basis Y_k at unit direction (x, y, z) and its gradient: vec4 (Y, ∂x, ∂y, ∂z); 3DGS constants."""
        o = real(0.0)
        if k == 0:
            return vec4(real(0.28209479177387814), o, o, o)
        if k == 1:
            c = real(-0.4886025119029199)
            return vec4(c * y, o, c, o)
        if k == 2:
            c = real(0.4886025119029199)
            return vec4(c * z, o, o, c)
        if k == 3:
            c = real(-0.4886025119029199)
            return vec4(c * x, c, o, o)
        if k == 4:
            c = real(1.0925484305920792)
            return vec4(c * x * y, c * y, c * x, o)
        if k == 5:
            c = real(-1.0925484305920792)
            return vec4(c * y * z, o, c * z, c * y)
        if k == 6:
            c = real(0.31539156525252005)
            return vec4(c * (real(2.0) * z * z - x * x - y * y), real(-2.0) * c * x, real(-2.0) * c * y,
                        real(4.0) * c * z)
        if k == 7:
            c = real(-1.0925484305920792)
            return vec4(c * x * z, c * z, o, c * x)
        if k == 8:
            c = real(0.5462742152960396)
            return vec4(c * (x * x - y * y), real(2.0) * c * x, real(-2.0) * c * y, o)
        if k == 9:
            c = real(-0.5900435899266435)
            return vec4(c * y * (real(3.0) * x * x - y * y), real(6.0) * c * x * y,
                        c * (real(3.0) * x * x - real(3.0) * y * y), o)
        if k == 10:
            c = real(2.890611442640554)
            return vec4(c * x * y * z, c * y * z, c * x * z, c * x * y)
        if k == 11:
            c = real(-0.4570457994644658)
            return vec4(c * y * (real(4.0) * z * z - x * x - y * y), real(-2.0) * c * x * y,
                        c * (real(4.0) * z * z - x * x - real(3.0) * y * y), real(8.0) * c * y * z)
        if k == 12:
            c = real(0.3731763325901154)
            return vec4(c * z * (real(2.0) * z * z - real(3.0) * x * x - real(3.0) * y * y),
                        real(-6.0) * c * x * z, real(-6.0) * c * y * z,
                        c * (real(6.0) * z * z - real(3.0) * x * x - real(3.0) * y * y))
        if k == 13:
            c = real(-0.4570457994644658)
            return vec4(c * x * (real(4.0) * z * z - x * x - y * y),
                        c * (real(4.0) * z * z - real(3.0) * x * x - y * y), real(-2.0) * c * x * y,
                        real(8.0) * c * x * z)
        if k == 14:
            c = real(1.445305721320277)
            return vec4(c * z * (x * x - y * y), real(2.0) * c * x * z, real(-2.0) * c * y * z, c * (x * x - y * y))
        c = real(-0.5900435899266435)
        return vec4(c * x * (x * x - real(3.0) * y * y), c * (real(3.0) * x * x - real(3.0) * y * y),
                    real(-6.0) * c * x * y, o)

    @wp.func
    def sh_coef(sh: wp.array3d(dtype=real), i: int, k: int):
        return vec3(sh[i, k, 0], sh[i, k, 1], sh[i, k, 2])

    @wp.func
    def sh_coef(sh: wp.array2d(dtype=vec3), i: int, k: int):  # noqa: F811 - overload: one load per coefficient
        return sh[i, k]

    @wp.func
    def sh_color_raw(sh: Any, i: int, sh_count: int, d: vec3):
        """Σ_k sh_k Y_k(d) + 0.5 (unclamped), the basis unrolled by degree (same values as sh_basis)."""
        x = d[0]
        y = d[1]
        z = d[2]
        col = vec3(c_half, c_half, c_half) + real(0.28209479177387814) * sh_coef(sh, i, 0)
        if sh_count > 1:
            c1 = real(0.4886025119029199)
            col = col - (c1 * y) * sh_coef(sh, i, 1) + (c1 * z) * sh_coef(sh, i, 2) - (c1 * x) * sh_coef(sh, i, 3)
        if sh_count > 4:
            xx = x * x
            yy = y * y
            zz = z * z
            col = col + (real(1.0925484305920792) * x * y) * sh_coef(sh, i, 4)
            col = col + (real(-1.0925484305920792) * y * z) * sh_coef(sh, i, 5)
            col = col + (real(0.31539156525252005) * (real(2.0) * zz - xx - yy)) * sh_coef(sh, i, 6)
            col = col + (real(-1.0925484305920792) * x * z) * sh_coef(sh, i, 7)
            col = col + (real(0.5462742152960396) * (xx - yy)) * sh_coef(sh, i, 8)
            if sh_count > 9:
                col = col + (real(-0.5900435899266435) * y * (real(3.0) * xx - yy)) * sh_coef(sh, i, 9)
                col = col + (real(2.890611442640554) * x * y * z) * sh_coef(sh, i, 10)
                col = col + (real(-0.4570457994644658) * y * (real(4.0) * zz - xx - yy)) * sh_coef(sh, i, 11)
                col = col + (real(0.3731763325901154) * z * (real(2.0) * zz - real(3.0) * xx - real(3.0) * yy)) \
                    * sh_coef(sh, i, 12)
                col = col + (real(-0.4570457994644658) * x * (real(4.0) * zz - xx - yy)) * sh_coef(sh, i, 13)
                col = col + (real(1.445305721320277) * z * (xx - yy)) * sh_coef(sh, i, 14)
                col = col + (real(-0.5900435899266435) * x * (xx - real(3.0) * yy)) * sh_coef(sh, i, 15)
        return col

    @wp.func
    def quat_to_rotation(q: vec4):
        """Unit (w, x, y, z) quaternion → rotation matrix."""
        w = q[0]
        x = q[1]
        y = q[2]
        z = q[3]
        one = real(1.0)
        two = real(2.0)
        return mat33(
            one - two * (y * y + z * z), two * (x * y - w * z), two * (x * z + w * y),
            two * (x * y + w * z), one - two * (x * x + z * z), two * (y * z - w * x),
            two * (x * z - w * y), two * (y * z + w * x), one - two * (x * x + y * y),
        )

    @wp.func
    def scale_columns(m: mat33, s: vec3):
        """m · diag(s), as nine products (the same values as the matrix product, whose zero terms the compiler
        may not drop without fast-math)."""
        return mat33(m[0, 0] * s[0], m[0, 1] * s[1], m[0, 2] * s[2],
                     m[1, 0] * s[0], m[1, 1] * s[1], m[1, 2] * s[2],
                     m[2, 0] * s[0], m[2, 1] * s[1], m[2, 2] * s[2])

    @wp.func
    def covariance_world(q_unit: vec4, log_scale: vec3):
        """3D covariance Σ = M Mᵀ, M = R(q) diag(exp(log_scale)), of a unit (w, x, y, z) quaternion.
        Returns (R(q), scales, M, Σ): the backward chains through each of them."""
        rg = quat_to_rotation(q_unit)
        sc = vec3(wp.exp(log_scale[0]), wp.exp(log_scale[1]), wp.exp(log_scale[2]))
        mm = scale_columns(rg, sc)
        return rg, sc, mm, mm * wp.transpose(mm)

    @wp.func
    def ewa_project(pc: vec3, cov_c: mat33, fx: real, fy: real, cx: real, cy: real, width: int, height: int):
        """EWA projection of a camera-space covariance ``cov_c`` at camera point ``pc`` (z > 0): the rows j0, j1 of
        the Jacobian, with x/z and y/z clamped to 1.3× the field of view (gsplat), and the dilated 2D covariance
        (a, b, c) = (j0ᵀΣj0 + 0.3, j0ᵀΣj1, j1ᵀΣj1 + 0.3) in pixels². Also returns, for the backward, whether x/z
        and y/z lie inside the clamp (x_free, y_free) and the clamped tx = z·clamp(x/z), ty = z·clamp(y/z).
        One function for project_fwd and project_bwd, so both see the same numbers."""
        z = pc[2]
        rz = real(1.0) / z
        tan_x = c_half * real(width) / fx
        tan_y = c_half * real(height) / fy
        lim_x_pos = (real(width) - cx) / fx + real(0.3) * tan_x
        lim_x_neg = cx / fx + real(0.3) * tan_x
        lim_y_pos = (real(height) - cy) / fy + real(0.3) * tan_y
        lim_y_neg = cy / fy + real(0.3) * tan_y
        xr = pc[0] * rz
        yr = pc[1] * rz
        x_free = xr >= -lim_x_neg and xr <= lim_x_pos
        y_free = yr >= -lim_y_neg and yr <= lim_y_pos
        tx = z * wp.min(lim_x_pos, wp.max(-lim_x_neg, xr))
        ty = z * wp.min(lim_y_pos, wp.max(-lim_y_neg, yr))
        j0 = vec3(fx * rz, real(0.0), -fx * tx * rz * rz)
        j1 = vec3(real(0.0), fy * rz, -fy * ty * rz * rz)
        a = wp.dot(j0, cov_c * j0) + c_eps2d
        b = wp.dot(j0, cov_c * j1)
        c = wp.dot(j1, cov_c * j1) + c_eps2d
        return a, b, c, j0, j1, x_free, y_free, tx, ty

    @wp.func
    def view_dir(m: vec3, campos: vec3):
        """Unit direction camera centre → Gaussian (zero vector when they coincide)."""
        d = m - campos
        n = wp.max(wp.length(d), real(1.0e-12))
        return d / n


    @wp.struct
    class Splat:
        """Everything compositing reads of one projected Gaussian, packed (one cache line in float32) and stored
        in front-to-back order on the scatter path, so a tile's list walks memory forwards."""

        uv: vec2  # pixel centre
        conic: vec3  # (a, b, c) of the inverse 2D covariance
        opacity: real
        radius: real  # box half-size
        tau: real  # 2 ln(255 o): q ≤ τ ⇔ α ≥ 1/255
        pad: real  # unused: keeps the struct at 64 bytes (one cache line) in float32
        y_extent: real  # half-height of the α ≥ 1/255 ellipse (rows beyond it are empty)
        color: vec3
        depth: real
        slot: wp.int32  # attribution channel or −1
        gid: wp.int32  # Gaussian index (gradient destination)


    return SimpleNamespace(
        real=real, vec2=vec2, vec3=vec3, vec4=vec4, vec5=vec5, vec8=vec8, vec10=vec10, mat33=mat33, vec16i=vec16i,
        c_half=c_half, c_alpha_min=real(ALPHA_MIN), c_alpha_max=real(ALPHA_MAX), c_t_min=real(T_MIN),
        c_eps2d=c_eps2d, c_extent=real(SIGMA_EXTENT), c_row_margin=c_row_margin,
        sh_basis=sh_basis, sh_color_raw=sh_color_raw, quat_to_rotation=quat_to_rotation, view_dir=view_dir,
        covariance_world=covariance_world, ewa_project=ewa_project, scale_columns=scale_columns,
        Splat=Splat)
