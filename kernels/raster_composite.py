"""Stage 3 of the tile rasterizer: front-to-back compositing, one thread per 16×16 tile
(``composite_fwd``), and the plain per-tile kernel the benchmark compares it with (``composite_plain``)."""

from types import SimpleNamespace

import warp as wp

from .raster_common import EXP8, EXP_LANE, LIST_PREFETCH, ROW8_COND, ROW8_TYPES, PREFETCH_ENTRY, TILE_SIZE, TILE_TAKE, common, stage_module

__all__ = ["build", "COMPOSITE_PAIR_SNIPPET"]

# One (Gaussian, tile) pair of the front-to-back walk: for each row of the Gaussian's box that still has running
# pixels, all 16 pixels of the tile row at once (the compiler turns the lane loop into masked SIMD): the exact
# per-pixel footprint test (|dx|, |dy| ≤ r and power ≥ −τ/2, i.e. α ≥ 1/255), exp(power) per lane (EXP_LANE),
# α = min(0.99, o·G), the stop test and the blend, as selects. Stopped lanes get their stop index and leave
# their row's live count. REAL is float or double. Returns α evaluations | stopped pixels << 16.
COMPOSITE_PAIR_SNIPPET = r"""
#if WW_ROW8
    if (row8) {
ROW8_BODY
    }
#endif
    int n_eval = 0, n_stop = 0;
    const REAL half_tau = (REAL)-0.5 * tau;
    for (int py = py_lo; py <= py_hi; ++py) {
        const int ry = py - y0;
        if (row_live.data[row_live_base + ry] == 0) continue;
        const REAL dy = (REAL)py + (REAL)0.5 - v;
        if ((dy < (REAL)0 ? -dy : dy) > r) continue;
        REAL* pr = state.data + base + ry * 16;
        REAL* pg = pr + 256;
        REAL* pb = pr + 512;
        REAL* pd = pr + 768;
        REAL* pt = pr + 1024;
        const REAL cdy = c * dy * dy;
        const REAL bdy = b * dy;
        int row_eval = 0, stopped = 0;
        REAL wl[16];
        int any_live = 0;  // a cheap first pass: skip the row when its footprint holds no running pixel
#if !defined(__CUDA_ARCH__)
#pragma clang loop vectorize(enable)
#endif
        for (int l = 0; l < 16; ++l) {
            const REAL dx = (REAL)(x0 + l) + (REAL)0.5 - u;
            const REAL p = (REAL)-0.5 * (a * dx * dx + cdy) - bdy * dx;
            const bool inside = (l < nx) & ((dx < (REAL)0 ? -dx : dx) <= r) & (p >= half_tau);
            any_live |= (inside & (pt[l] > (REAL)0)) ? 1 : 0;
        }
        if (!any_live) continue;
#if !defined(__CUDA_ARCH__)
#pragma clang loop vectorize(enable)
#endif
        for (int l = 0; l < 16; ++l) {
            const REAL dx = (REAL)(x0 + l) + (REAL)0.5 - u;
            const REAL p = (REAL)-0.5 * (a * dx * dx + cdy) - bdy * dx;
EXP_LANE
            const REAL t = pt[l];
            const bool inside = (l < nx) & ((dx < (REAL)0 ? -dx : dx) <= r) & (p >= half_tau);
            const bool live = inside & (t > (REAL)0);
            const REAL og = o * G;
            const REAL al = og < alpha_max ? og : alpha_max;
            const REAL t_next = t * ((REAL)1 - al);
            const bool ends = t_next <= t_min;
            const bool stop_here = live & ends;
            const bool blend = live & !ends;
            const REAL w = al * t;
            const REAL r_new = pr[l] + w * c0, g_new = pg[l] + w * c1, b_new = pb[l] + w * c2, d_new = pd[l] + w * z;
            pr[l] = blend ? r_new : pr[l];
            pg[l] = blend ? g_new : pg[l];
            pb[l] = blend ? b_new : pb[l];
            pd[l] = blend ? d_new : pd[l];
            pt[l] = stop_here ? -t : (blend ? t_next : t);
            row_eval += live ? 1 : 0;
            stopped |= (stop_here ? 1 : 0) << l;
            wl[l] = blend ? w : (REAL)0;
        }
        n_eval += row_eval;
        if (sg >= 0) {  // attribution: w into the object's channel (adding 0 elsewhere changes nothing)
            REAL* ap = attribution.data + (long long)sg * attribution.shape[1] + py * width + x0;
            for (int l = 0; l < nx; ++l) ap[l] = ap[l] + wl[l];
        }
        if (stopped) {
            for (int l = 0; l < 16; ++l) {
                if ((stopped >> l) & 1) {
                    stop.data[py * width + x0 + l] = k;
                    row_live.data[row_live_base + ry] -= 1;
                    n_stop += 1;
                }
            }
        }
    }
    return n_eval | (n_stop << 16);
"""


# COMPOSITE_PAIR_SNIPPET's body on AVX2 (ROW8_COND, float32): the same per-lane arithmetic on 8-lane vectors, in
# windows of 8 lanes. Per pair, the per-column terms (dx, a·dx², the |dx| ≤ r and lane < nx test) are computed once
# for the 16 columns. Per row, a first pass over both halves finds the lanes whose footprint holds a running pixel;
# when they span at most 8 columns, one 8-lane window (at min(first, 8): it stays inside the row) does the row,
# else the two halves. Lanes outside the window have no running pixel in the footprint, so in the 16-lane loop
# they change nothing either: the image is the same, bit for bit.
COMPOSITE_PAIR_ROW8 = r"""
ROW8_TYPES
    int n_eval = 0, n_stop = 0;
    const float half_tau = -0.5f * tau;
    float dxs[16], adx2[16];
    int colm[16];
    {
        const i8 lane = {0, 1, 2, 3, 4, 5, 6, 7};
        for (int h = 0; h < 16; h += 8) {
            const f8 dx = __builtin_convertvector(lane + (x0 + h), f8) + 0.5f - u;
            const f8 adx = a * dx;
            *(f8u*)(dxs + h) = dx;
            *(f8u*)(adx2 + h) = adx * dx;
            const f8 adx_abs = (f8)((i8)dx & 0x7fffffff);
            *(i8u*)(colm + h) = (lane + h < nx) & (adx_abs <= r);
        }
    }
    // when the box's columns in the tile span at most 8 lanes, every row takes the window at the first of them
    // without the first pass (and leaves it before the exp when no lane of it runs)
    const int colm16 = __builtin_ia32_movmskps256(*(const f8u*)colm)
        | __builtin_ia32_movmskps256(*(const f8u*)(colm + 8)) << 8;
    if (!colm16) return 0;
    const int c_first = __builtin_ctz(colm16);
    const bool narrow = (31 - __builtin_clz(colm16)) - c_first < 8;
    // the blend mask of each tile row (bit l: pixel l of the row blended this Gaussian, i.e. it is in the footprint
    // and stops after k), for composite_bwd (row_masks[16·k + ry]; rows not visited stay 0)
    unsigned short bm[16] = {};
    // three phases. First the windows whose footprint holds a running pixel (per row: at most two, the halves);
    // then, two windows at a time in one branch-free block (so that the core runs their long exp chains side by
    // side), everything that reads and writes only the window's own T: the exp, α, T·(1 − α), the stop test and
    // T's update (the windows of a pair touch different pixels: independent of one another); then, per window that
    // blended, the colour and depth planes, the stop indices and the attribution
    struct Cand { f8 p, t; i8 live; };
    struct Win { f8 w, blend; int ry, s, blend_bits, stop_bits; };
    Cand Cb[32];
    Win Wb[32];
    int nc = 0;
    for (int py = py_lo; py <= py_hi; ++py) {
        const int ry = py - y0;
        if (row_live.data[row_live_base + ry] == 0) continue;
        const float dy = (float)py + 0.5f - v;
        if ((dy < 0.0f ? -dy : dy) > r) continue;
        float* pr = state.data + base + ry * 16;
        const float cdy = c * dy * dy;
        const float bdy = b * dy;
        int s_lo, s_hi;
        if (narrow) {
            s_lo = s_hi = c_first < 8 ? c_first : 8;
        } else {
            int live16 = 0;  // the first pass: lanes whose footprint holds a running pixel
            for (int h = 0; h < 16; h += 8) {
                const f8 p = -0.5f * (*(const f8u*)(adx2 + h) + cdy) - bdy * *(const f8u*)(dxs + h);
                const i8 in = *(const i8u*)(colm + h) & (p >= half_tau) & (*(const f8u*)(pr + 1024 + h) > 0.0f);
                live16 |= __builtin_ia32_movmskps256((f8)in) << h;
            }
            if (!live16) continue;
            const int first = __builtin_ctz(live16), last = 31 - __builtin_clz(live16);
            s_lo = last - first < 8 ? (first < 8 ? first : 8) : 0;
            s_hi = last - first < 8 ? s_lo : 8;
        }
        for (int s = s_lo; s <= s_hi; s += 8) {
            const f8 dx = *(const f8u*)(dxs + s);
            const f8 p = -0.5f * (*(const f8u*)(adx2 + s) + cdy) - bdy * dx;
            const f8 t = *(const f8u*)(pr + s + 1024);
            const i8 live = *(const i8u*)(colm + s) & (p >= half_tau) & (t > 0.0f);
            const int live_bits = __builtin_ia32_movmskps256((f8)live);
            if (!live_bits) continue;
            n_eval += __builtin_popcount(live_bits);
            Cb[nc].p = p;
            Cb[nc].t = t;
            Cb[nc].live = live;
            Wb[nc].ry = ry;
            Wb[nc].s = s;
            ++nc;
        }
    }
    auto exp8 = [&](const f8 p) {
EXP8
        return G;
    };
    auto window = [&](int i, f8 G) {  // T's part of window i (run twice for the same i: the same stores)
        const f8 t = Cb[i].t;
        const i8 live = Cb[i].live;
        const f8 og = o * G;
        const f8 al = __builtin_ia32_blendvps256((f8){} + alpha_max, og, (f8)(og < alpha_max));
        const f8 t_next = t * (1.0f - al);
        const i8 ends = t_next <= t_min;
        const f8 stop_here = (f8)(live & ends);
        const f8 blend = (f8)(live & ~ends);
        float* q = state.data + base + Wb[i].ry * 16 + Wb[i].s;
        *(f8u*)(q + 1024) = __builtin_ia32_blendvps256(__builtin_ia32_blendvps256(t, t_next, blend), -t, stop_here);
        Wb[i].w = al * t;
        Wb[i].blend = blend;
        Wb[i].blend_bits = __builtin_ia32_movmskps256(blend);
        Wb[i].stop_bits = __builtin_ia32_movmskps256(stop_here);
    };
    for (int i = 0; i < nc; i += 2) {
        const int j = i + 1 < nc ? i + 1 : i;
        const f8 G0 = exp8(Cb[i].p), G1 = exp8(Cb[j].p);
        window(i, G0);
        window(j, G1);
    }
    for (int i = 0; i < nc; ++i) {
        const Win& W = Wb[i];
        const int ry = W.ry;
        for (int stopped = W.stop_bits << W.s; stopped; stopped &= stopped - 1) {
            stop.data[(y0 + ry) * width + x0 + __builtin_ctz(stopped)] = k;
            row_live.data[row_live_base + ry] -= 1;
            n_stop += 1;
        }
        if (!W.blend_bits) continue;
        bm[ry] |= (unsigned short)(W.blend_bits << W.s);
        float* q = state.data + base + ry * 16 + W.s;
        const f8 w = W.w, blend = W.blend;
        const f8 vr = *(const f8u*)q, vg = *(const f8u*)(q + 256), vb = *(const f8u*)(q + 512),
            vd = *(const f8u*)(q + 768);
        *(f8u*)q = __builtin_ia32_blendvps256(vr, vr + w * c0, blend);
        *(f8u*)(q + 256) = __builtin_ia32_blendvps256(vg, vg + w * c1, blend);
        *(f8u*)(q + 512) = __builtin_ia32_blendvps256(vb, vb + w * c2, blend);
        *(f8u*)(q + 768) = __builtin_ia32_blendvps256(vd, vd + w * z, blend);
        if (sg >= 0) {  // attribution: w into the object's channel (the window's blended lanes; attribution, a sum
            // of w ≥ 0 from +0, is never −0, so leaving out the +0 of the other lanes changes no bit)
            float wl[8];
            *(f8u*)wl = (f8)((i8)w & (i8)blend);
            float* ap = attribution.data + (long long)sg * attribution.shape[1] + (y0 + ry) * width + x0 + W.s;
            const int l_end = W.s + 8 < nx ? 8 : nx - W.s;
            for (int l = 0; l < l_end; ++l) ap[l] = ap[l] + wl[l];
        }
    }
    if (n_eval && row_masks.shape[0] > 1) {  // 32 bytes per list entry that the backward visits (entry_live 1)
        typedef short s16v __attribute__((vector_size(32), aligned(2)));
        *(s16v*)(row_masks.data + 16 * (long long)k) = *(const s16v*)bm;
    }
    return n_eval | (n_stop << 16);
"""


# The per-tile set-up and finish of composite_fwd on the CPU, a tile row of 16 pixels at a time as plain C lane
# loops (the compiler vectorises them; the Warp loops they replace index every element through the array
# structs, ~23 ns per pixel). The same operations, one per statement, as those Warp loops (bit-identical, tested):
# set-up: the five SoA planes (r, g, b, depth_sum = 0, T = 1), the row's running count, stop = 2³¹ − 1, the
# attribution channels 0; finish: T = |T| (a negative T marks a stopped pixel), alpha = 1 − T, depth_sum,
# depth = depth_sum / max(1 − T, 1e-10), rgb = (r, g, b) + T·background. Return 1 (0 on CUDA: the Warp loops run).
TILE_INIT_SNIPPET = r"""
#if !defined(__CUDA_ARCH__)
    for (int ry = 0; ry < ny; ++ry) {
        row_live.data[live_base + ry] = nx;
        REAL* p = state.data + base + ry * 16;
        int* st = stop.data + (long long)(y0 + ry) * width + x0;
        for (int l = 0; l < nx; ++l) {
            p[l] = (REAL)0; p[l + 256] = (REAL)0; p[l + 512] = (REAL)0; p[l + 768] = (REAL)0; p[l + 1024] = (REAL)1;
            st[l] = 2147483647;
        }
        for (int c = 0; c < attr_count; ++c) {
            REAL* ap = attribution.data + (long long)c * attribution.shape[1] + (long long)(y0 + ry) * width + x0;
            for (int l = 0; l < nx; ++l) ap[l] = (REAL)0;
        }
    }
    return 1;
#else
    return 0;
#endif
"""
TILE_FINISH_SNIPPET = r"""
#if !defined(__CUDA_ARCH__)
    for (int ry = 0; ry < ny; ++ry) {
        const REAL* p = state.data + base + ry * 16;
        const long long row = (long long)(y0 + ry) * width + x0;
        REAL* o_t = trans.data + row; REAL* o_a = alpha.data + row; REAL* o_ds = depth_sum.data + row;
        REAL* o_d = depth.data + row; REAL* o_rgb = (REAL*)rgb.data + 3 * row;
        for (int l = 0; l < nx; ++l) {
            const REAL t = wp::abs(p[l + 1024]);
            const REAL a = (REAL)1 - t;
            const REAL d_sum = p[l + 768];
            o_t[l] = t;
            o_a[l] = a;
            o_ds[l] = d_sum;
            o_d[l] = d_sum / wp::max(a, (REAL)1.0e-10);
            o_rgb[3 * l] = p[l] + t * bg0;
            o_rgb[3 * l + 1] = p[l + 256] + t * bg1;
            o_rgb[3 * l + 2] = p[l + 512] + t * bg2;
        }
    }
    return 1;
#else
    return 0;
#endif
"""

def build(real) -> SimpleNamespace:
    """This stage's kernels for scalar type ``real`` (see :func:`kernels.raster.get_kernels`)."""
    C = common(real)
    module = stage_module("composite", real, wide_simd=True)
    real = C.real
    vec2 = C.vec2
    vec3 = C.vec3
    vec16i = C.vec16i
    Splat = C.Splat
    c_half = C.c_half
    c_alpha_min = C.c_alpha_min
    c_alpha_max = C.c_alpha_max
    c_t_min = C.c_t_min
    c_row_margin = C.c_row_margin
    ctype = "float" if real == wp.float32 else "double"
    PLANE = TILE_SIZE * TILE_SIZE  # one channel of a tile's running state

    row8 = COMPOSITE_PAIR_ROW8.replace("ROW8_TYPES", ROW8_TYPES).replace("EXP8", EXP8)
    snippet = COMPOSITE_PAIR_SNIPPET.replace("ROW8_BODY", row8).replace("EXP_LANE", EXP_LANE).replace("REAL", ctype)
    snippet = snippet.replace("WW_ROW8", ROW8_COND if real == wp.float32 else "0")

    @wp.func_native(snippet)
    def composite_pair(state: wp.array(dtype=real), base: int, row_live: wp.array(dtype=wp.int32),
                       row_live_base: int, stop: wp.array(dtype=wp.int32), width: int, k: int,
                       x0: int, y0: int, nx: int, py_lo: int, py_hi: int,
                       u: real, v: real, a: real, b: real, c: real, o: real, r: real, tau: real,
                       c0: real, c1: real, c2: real, z: real, sg: int, attribution: wp.array2d(dtype=real),
                       alpha_max: real, t_min: real, row8: int, row_masks: wp.array(dtype=wp.uint16)) -> int:
        """Blend one Gaussian into the rows py_lo..py_hi of one tile (SoA running state r, g, b, depth_sum, T:
        planes of 256 at ``base + c·256``; ``row_live[row_live_base + ry]`` running pixels per row); ``row8`` ≠ 0
        runs the AVX2 body where it is compiled in (ROW8_COND), which also writes the pair's 16 row blend masks to
        ``row_masks[16·k : 16·k + 16]`` when that array holds more than one element (for composite_bwd's AVX2
        body). Returns ``α evaluations | stopped pixels << 16``."""
        ...

    @wp.func_native(PREFETCH_ENTRY)
    def prefetch_entry(lists: wp.array(dtype=wp.int32), splats: wp.array(dtype=Splat), k: int, k_lo: int,
                       k_hi: int) -> int:
        """Prefetch the Splat of list entry k when k_lo ≤ k < k_hi (CPU only; changes no value). Returns 0."""
        ...

    init_snippet = TILE_INIT_SNIPPET.replace("REAL", ctype)
    finish_snippet = TILE_FINISH_SNIPPET.replace("REAL", ctype)

    @wp.func_native(init_snippet)
    def tile_init_rows(state: wp.array(dtype=real), base: int, row_live: wp.array(dtype=wp.int32), live_base: int,
                       stop: wp.array(dtype=wp.int32), attribution: wp.array2d(dtype=real), attr_count: int,
                       width: int, x0: int, y0: int, nx: int, ny: int) -> int:
        """The tile's running state, row counts, stop indices and attribution before its walk (TILE_INIT_SNIPPET);
        1 on the CPU, 0 on CUDA (the caller's Warp loops run there)."""
        ...

    @wp.func_native(finish_snippet)
    def tile_finish_rows(state: wp.array(dtype=real), base: int, trans: wp.array(dtype=real),
                         alpha: wp.array(dtype=real), depth_sum: wp.array(dtype=real), depth: wp.array(dtype=real),
                         rgb: wp.array(dtype=vec3), bg0: real, bg1: real, bg2: real, width: int, x0: int, y0: int,
                         nx: int, ny: int) -> int:
        """The tile's output pixels from its running state after the walk (TILE_FINISH_SNIPPET); 1 on the CPU,
        0 on CUDA."""
        ...

    @wp.func_native(TILE_TAKE)
    def tile_take(queue: wp.array(dtype=wp.int32), own: int, sets: int, tile_count: int, tiles_x: int) -> int:
        """The next tile to composite: of set ``own`` first, then of the sets whose lists are complete (see
        TILE_TAKE); −1 when every tile is taken."""
        ...

    @wp.kernel(module=module)
    def composite_fwd(
        tile_start: wp.array(dtype=wp.int32),  # [T + 1]
        lists: wp.array(dtype=wp.int32),  # [M]
        splats: wp.array(dtype=Splat),  # [N] packed projected Gaussians
        width: int, height: int, tiles_x: int,
        tile_set: int, tile_sets: int,  # this launch's own tile set (a band of tile rows, see TILE_TAKE) and the count
        queue: wp.array(dtype=wp.int32),  # [2·tile_sets] the tile queue (TILE_TAKE), shared by the launches
        tile_count: int,
        scratch_per_job: int,  # 1: ``state`` / ``row_live`` hold one block per launch (a CPU launch runs its tiles
        #   one after another, so the block stays in L1); 0: one block per tile (CUDA: the tiles run concurrently)
        row8: int,  # 1: the AVX2 pair body where it is compiled in (ROW8_COND); 0: the 16-lane loop everywhere
        background: vec3,
        rgb: wp.array(dtype=vec3),  # [H·W] out
        trans: wp.array(dtype=real),  # [H·W] out: final transmittance
        alpha: wp.array(dtype=real),  # [H·W] out: 1 − T
        depth_sum: wp.array(dtype=real),  # [H·W] out: Σ wᵢ zᵢ
        depth: wp.array(dtype=real),  # [H·W] out: depth_sum / max(alpha, 1e-10)
        stop: wp.array(dtype=wp.int32),  # [H·W] out: list index where the pixel stopped (2³¹−1: never)
        attribution: wp.array2d(dtype=real),  # [A, H·W] out
        attr_count: int,
        tile_stats: wp.array(dtype=wp.vec2i),  # [T] out: (α evaluations, list entries walked)
        state: wp.array(dtype=real),  # [S·5·256] scratch: running (r, g, b, depth_sum, T), block-major SoA planes;
        #   S = tile_sets blocks with scratch_per_job, else T
        row_live: wp.array(dtype=wp.int32),  # [S·16] scratch: running pixels of each tile row
        entry_live: wp.array(dtype=wp.uint8),  # [M] out: 1 where list entry k had a running pixel in its footprint
        #   (for every entry the walk reaches; composite_bwd skips the others, whose pairs change nothing)
        row_masks: wp.array(dtype=wp.uint16),  # [16·M] out (the AVX2 body, where this holds more than one element):
        #   per entry with entry_live 1, per tile row, the pixels that blended its Gaussian (read by composite_bwd)
    ):
        # launched with dim = tile_count by each job: every thread index takes one tile from the queue (its own
        # band's first, then what is left of the others), so a job that runs ahead takes over the tail of the
        # slower one's set; the indices left once the queue is empty return at once
        tile = tile_take(queue, tile_set, tile_sets, tile_count, tiles_x)
        if tile < 0:
            return
        ty = tile / tiles_x
        tx = tile - ty * tiles_x
        x_begin = tx * TILE_SIZE
        y_begin = ty * TILE_SIZE
        x_end = wp.min(x_begin + TILE_SIZE, width)
        y_end = wp.min(y_begin + TILE_SIZE, height)
        # the running state: one contiguous, cache-line aligned block per launch on the CPU (reused tile after tile:
        # it stays in L1 instead of streaming T blocks through the caches), per tile on CUDA; either way two
        # threads never share a cache line of it
        slot = tile
        if scratch_per_job != 0:
            slot = tile_set
        state_base = slot * (5 * PLANE)
        live_base = slot * TILE_SIZE
        ready = int(0)
        if row8 != 0:  # the CPU's lane loops (the same values; ROW8 = False keeps these Warp loops, for the tests)
            ready = tile_init_rows(state, state_base, row_live, live_base, stop, attribution, attr_count, width,
                                   x_begin, y_begin, x_end - x_begin, y_end - y_begin)
        if ready == 0:
            for py in range(y_begin, y_end):
                row_live[live_base + py - y_begin] = x_end - x_begin  # running pixels per row
                for px in range(x_begin, x_end):
                    idx = py * width + px
                    si = state_base + (py - y_begin) * TILE_SIZE + px - x_begin
                    state[si] = real(0.0)
                    state[si + PLANE] = real(0.0)
                    state[si + 2 * PLANE] = real(0.0)
                    state[si + 3 * PLANE] = real(0.0)
                    state[si + 4 * PLANE] = real(1.0)  # T = 1; a negative T marks a pixel that has stopped
                    stop[idx] = 2147483647
                    for s in range(attr_count):
                        attribution[s, idx] = real(0.0)
        n_pixels = (x_end - x_begin) * (y_end - y_begin)
        n_done = int(0)
        n_eval = int(0)
        k_begin = tile_start[tile]
        k_end = tile_start[tile + 1]
        k = k_begin
        while k < k_end and n_done < n_pixels:
            prefetch_entry(lists, splats, k + 2 * LIST_PREFETCH, k_begin, k_end)
            sp = splats[lists[k]]
            r = sp.radius
            v = sp.uv[1]
            ry = wp.min(r, sp.y_extent) + c_row_margin  # rows beyond the α ≥ 1/255 ellipse are empty
            py_lo = int(wp.ceil(wp.clamp(v - ry - c_half, real(y_begin), real(y_end))))
            py_hi = int(wp.floor(wp.clamp(v + ry - c_half, real(y_begin - 1), real(y_end - 1))))
            live = int(0)
            if py_lo <= py_hi:
                col = sp.color
                packed = composite_pair(state, state_base, row_live, live_base, stop, width, k, x_begin,
                                        y_begin, x_end - x_begin, py_lo, py_hi, sp.uv[0], v, sp.conic[0],
                                        sp.conic[1], sp.conic[2], sp.opacity, r, sp.tau, col[0], col[1], col[2],
                                        sp.depth, sp.slot, attribution, c_alpha_max, c_t_min, row8, row_masks)
                n_eval += packed & 65535
                n_done += packed >> 16
                if (packed & 65535) != 0:
                    live = 1
            entry_live[k] = wp.uint8(live)
            k += 1
        done = int(0)
        if row8 != 0:
            done = tile_finish_rows(state, state_base, trans, alpha, depth_sum, depth, rgb, background[0],
                                    background[1], background[2], width, x_begin, y_begin, x_end - x_begin,
                                    y_end - y_begin)
        if done == 0:
            for py in range(y_begin, y_end):
                for px in range(x_begin, x_end):
                    idx = py * width + px
                    si = state_base + (py - y_begin) * TILE_SIZE + px - x_begin
                    t = wp.abs(state[si + 4 * PLANE])
                    d_sum = state[si + 3 * PLANE]
                    trans[idx] = t
                    alpha[idx] = real(1.0) - t
                    depth_sum[idx] = d_sum
                    depth[idx] = d_sum / wp.max(real(1.0) - t, real(1.0e-10))
                    rgb[idx] = vec3(state[si], state[si + PLANE], state[si + 2 * PLANE]) + t * background
        tile_stats[tile] = wp.vec2i(n_eval, k - k_begin)


    @wp.kernel(module=module)
    def composite_plain(
        tile_start: wp.array(dtype=wp.int32), lists: wp.array(dtype=wp.int32),
        mean2d: wp.array(dtype=vec2), conic: wp.array(dtype=vec3), opacity: wp.array(dtype=real),
        color: wp.array(dtype=vec3), radius: wp.array(dtype=real),
        width: int, height: int, tiles_x: int, tile_offset: int, tile_stride: int,
        rgb: wp.array(dtype=vec3), trans: wp.array(dtype=real),
    ):
        """Baseline for the benchmark: one list walk per tile, the Gaussian's box pixels in a double loop."""
        tile = tile_offset + tile_stride * wp.tid()
        ty = tile / tiles_x
        tx = tile - ty * tiles_x
        x_begin = tx * TILE_SIZE
        y_begin = ty * TILE_SIZE
        x_end = wp.min(x_begin + TILE_SIZE, width)
        y_end = wp.min(y_begin + TILE_SIZE, height)
        for py in range(y_begin, y_end):
            for px in range(x_begin, x_end):
                trans[py * width + px] = real(1.0)
                rgb[py * width + px] = vec3(real(0.0), real(0.0), real(0.0))
        for k in range(tile_start[tile], tile_start[tile + 1]):
            g = lists[k]
            uv = mean2d[g]
            cn = conic[g]
            o = opacity[g]
            r = radius[g]
            col = color[g]
            x_lo = int(wp.clamp(wp.ceil(uv[0] - r - c_half), real(x_begin), real(x_end)))
            x_hi = int(wp.clamp(wp.floor(uv[0] + r - c_half), real(x_begin - 1), real(x_end - 1)))
            y_lo = int(wp.clamp(wp.ceil(uv[1] - r - c_half), real(y_begin), real(y_end)))
            y_hi = int(wp.clamp(wp.floor(uv[1] + r - c_half), real(y_begin - 1), real(y_end - 1)))
            for py in range(y_lo, y_hi + 1):
                dy = real(py) + c_half - uv[1]
                for px in range(x_lo, x_hi + 1):
                    idx = py * width + px
                    t = trans[idx]
                    if t <= real(0.0):
                        continue
                    dx = real(px) + c_half - uv[0]
                    power = -c_half * (cn[0] * dx * dx + cn[2] * dy * dy) - cn[1] * dx * dy
                    if power > real(0.0):
                        continue
                    al = wp.min(c_alpha_max, o * wp.exp(power))
                    if al < c_alpha_min:
                        continue
                    t_next = t * (real(1.0) - al)
                    if t_next <= c_t_min:
                        trans[idx] = -t
                        continue
                    rgb[idx] = rgb[idx] + al * t * col
                    trans[idx] = t_next


    return SimpleNamespace(composite_fwd=composite_fwd, composite_plain=composite_plain)
