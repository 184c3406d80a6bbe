"""Stage 3 of the tile rasterizer: front-to-back compositing, one thread per 16×16 tile
(``composite_fwd``), and the plain per-tile kernel the benchmark compares it with (``composite_plain``)."""

from types import SimpleNamespace

import warp as wp

from .raster_common import TILE_SIZE, common, stage_module  # noqa: F401

__all__ = ["build"]


def build(real) -> SimpleNamespace:
    """This stage's kernels for scalar type ``real`` (see :func:`kernels.raster.get_kernels`)."""
    C = common(real)
    module = stage_module("composite", real)
    real = C.real
    vec2 = C.vec2
    vec3 = C.vec3
    vec5 = C.vec5
    vec16i = C.vec16i
    Splat = C.Splat
    c_half = C.c_half
    c_alpha_min = C.c_alpha_min
    c_alpha_max = C.c_alpha_max
    c_t_min = C.c_t_min
    c_row_margin = C.c_row_margin
    span_coefs = C.span_coefs
    row_span = C.row_span
    row_start = C.row_start

    @wp.kernel(module=module)
    def composite_fwd(
        tile_start: wp.array(dtype=wp.int32),  # [T + 1]
        lists: wp.array(dtype=wp.int32),  # [M]
        splats: wp.array(dtype=Splat),  # [N] packed projected Gaussians
        width: int, height: int, tiles_x: int,
        tile_offset: int, tile_stride: int,  # this launch's tiles: offset + stride·tid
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
        state: wp.array(dtype=vec5),  # [T·256] scratch: running (r, g, b, depth_sum, T) of each pixel, tile-major
    ):
        tile = tile_offset + tile_stride * wp.tid()
        ty = tile / tiles_x
        tx = tile - ty * tiles_x
        x_begin = tx * TILE_SIZE
        y_begin = ty * TILE_SIZE
        x_end = wp.min(x_begin + TILE_SIZE, width)
        y_end = wp.min(y_begin + TILE_SIZE, height)
        # the running state is stored tile by tile (one contiguous, cache-line aligned block per tile), so the
        # two threads, which composite neighbouring tiles at the same time, never share a cache line of it
        state_base = tile * (TILE_SIZE * TILE_SIZE)
        for py in range(y_begin, y_end):
            for px in range(x_begin, x_end):
                idx = py * width + px
                # T = 1; a negative T marks a pixel that has stopped
                state[state_base + (py - y_begin) * TILE_SIZE + px - x_begin] = vec5(
                    real(0.0), real(0.0), real(0.0), real(0.0), real(1.0))
                stop[idx] = 2147483647
                for s in range(attr_count):
                    attribution[s, idx] = real(0.0)
        n_pixels = (x_end - x_begin) * (y_end - y_begin)
        n_done = int(0)
        # pixels still running in each row of the tile: a row whose pixels have all stopped is skipped whole
        row_left = vec16i()
        for ry_i in range(y_end - y_begin):
            row_left[ry_i] = x_end - x_begin
        n_eval = int(0)
        k_begin = tile_start[tile]
        k_end = tile_start[tile + 1]
        k = k_begin
        while k < k_end and n_done < n_pixels:
            sp = splats[lists[k]]
            g = sp.gid
            o = sp.opacity
            r = sp.radius
            col = sp.color
            zg = sp.depth
            sg = sp.slot
            u = sp.uv[0]
            v = sp.uv[1]
            ca = sp.conic[0]
            cb = sp.conic[1]
            cc = sp.conic[2]
            tau = sp.tau
            step2 = sp.step2
            slope, h0, h2, box_l, box_r = span_coefs(u, r, ca, cb, cc, tau, x_begin, x_end)
            ry = wp.min(r, sp.y_extent) + c_row_margin
            py_lo = int(wp.ceil(wp.clamp(v - ry - c_half, real(y_begin), real(y_end))))
            py_hi = int(wp.floor(wp.clamp(v + ry - c_half, real(y_begin - 1), real(y_end - 1))))
            for py in range(py_lo, py_hi + 1):
                if row_left[py - y_begin] == 0:
                    continue
                dy = real(py) + c_half - v
                if wp.abs(dy) > r:
                    continue
                lo, hi, p_lo = row_span(u, dy, r, ca, cb, cc, tau, slope, h0, h2, box_l, box_r, x_begin, x_end)
                if lo > hi:
                    continue
                # exp(power) along the row by recurrence (two exp per row instead of one per pixel)
                gauss, ratio = row_start(lo, p_lo, u, dy, ca, cb)
                # plain while loops: Warp's range() iterator costs several instructions per pixel
                idx = py * width + lo
                idx_end = py * width + hi
                si = state_base + (py - y_begin) * TILE_SIZE + lo - x_begin
                while idx <= idx_end:
                    st = state[si]
                    t = st[4]
                    if t > real(0.0):
                        n_eval += 1
                        og = o * gauss
                        al = wp.where(og < c_alpha_max, og, c_alpha_max)  # = min(0.99, o·G) without NaN logic
                        t_next = t * (real(1.0) - al)
                        if t_next <= c_t_min:
                            state[si] = vec5(st[0], st[1], st[2], st[3], -t)
                            stop[idx] = k
                            n_done += 1
                            row_left[py - y_begin] = row_left[py - y_begin] - 1
                        else:
                            w = al * t
                            state[si] = vec5(st[0] + w * col[0], st[1] + w * col[1], st[2] + w * col[2],
                                              st[3] + w * zg, t_next)
                            if sg >= 0:
                                attribution[sg, idx] = attribution[sg, idx] + w
                    gauss = gauss * ratio
                    ratio = ratio * step2
                    idx += 1
                    si += 1
            k += 1
        for py in range(y_begin, y_end):
            for px in range(x_begin, x_end):
                idx = py * width + px
                st = state[state_base + (py - y_begin) * TILE_SIZE + px - x_begin]
                t = wp.abs(st[4])
                trans[idx] = t
                alpha[idx] = real(1.0) - t
                depth_sum[idx] = st[3]
                depth[idx] = st[3] / wp.max(real(1.0) - t, real(1.0e-10))
                rgb[idx] = vec3(st[0], st[1], st[2]) + t * background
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
