"""Stage 2 of the tile rasterizer: binning (per-tile counts, the stable depth-order scatter or the
radix keys) and ``pack_splats``, which packs what compositing reads into one struct per Gaussian."""

from types import SimpleNamespace

import warp as wp

from .raster_common import TILE_SIZE, common, stage_module  # noqa: F401

__all__ = ["build"]


def build(real) -> SimpleNamespace:
    """This stage's kernels for scalar type ``real`` (see :func:`kernels.raster.get_kernels`)."""
    C = common(real)
    module = stage_module("bin", real)
    real = C.real
    vec2 = C.vec2
    vec3 = C.vec3
    Splat = C.Splat

    @wp.kernel(module=module)
    def pack_splats(
        order: wp.array(dtype=wp.int32),  # [≥N] Gaussian of each splat slot (depth order, or identity)
        mean2d: wp.array(dtype=vec2), conic: wp.array(dtype=vec3), opacity: wp.array(dtype=real),
        color: wp.array(dtype=vec3), depth: wp.array(dtype=real), radius: wp.array(dtype=real),
        slot: wp.array(dtype=wp.int32), rect: wp.array(dtype=wp.vec4i),
        begin: int,
        splats: wp.array(dtype=Splat),  # [N] out
        rect_sorted: wp.array(dtype=wp.vec4i),  # [N] out: rect in splat order (the scatter then reads it in order)
    ):
        j = wp.tid() + begin
        g = order[j]
        rect_sorted[j] = rect[g]
        sp = Splat()
        sp.gid = g
        sp.radius = radius[g]
        if sp.radius > real(0.0):
            cn = conic[g]
            o = opacity[g]
            sp.uv = mean2d[g]
            sp.conic = cn
            sp.opacity = o
            sp.tau = real(2.0) * wp.log(real(255.0) * o)
            # the ellipse q ≤ τ has half-height sqrt(τ Σyy), Σyy = a / det(conic)
            sp.y_extent = wp.sqrt(wp.max(sp.tau, real(0.0)) * cn[0] / (cn[0] * cn[2] - cn[1] * cn[1]))
            sp.color = color[g]
            sp.depth = depth[g]
            sp.slot = slot[g]
        splats[j] = sp


    # ------------------------------------------------------------------ binning
    @wp.kernel(module=module)
    def bin_count(
        rect: wp.array(dtype=wp.vec4i),  # [N]
        tiles_x: int,
        row_begin: int, row_end: int,  # tile rows owned by this launch
        begin: int,
        tile_counts: wp.array(dtype=wp.int32),  # [T + 1] in/out
    ):
        i = wp.tid() + begin
        rc = rect[i]
        for ty in range(wp.max(rc[1], row_begin), wp.min(rc[3], row_end)):
            for tx in range(rc[0], rc[2]):
                wp.atomic_add(tile_counts, ty * tiles_x + tx, 1)

    @wp.kernel(module=module)
    def bin_scatter(
        rect: wp.array(dtype=wp.vec4i),  # [N] tile rectangles of the splat slots (depth order)
        count: int,
        tiles_x: int,
        row_begin: int, row_end: int,  # tile rows owned by this launch
        cursor: wp.array(dtype=wp.int32),  # [T + 1] in: tile starts; advanced
        lists: wp.array(dtype=wp.int32),  # [M] out: splat slots (depth ranks) per tile, front to back
    ):
        # Sequential in depth order: a stable counting-sort scatter (one launch of dim 1 per row band).
        for j in range(count):
            rc = rect[j]
            for ty in range(wp.max(rc[1], row_begin), wp.min(rc[3], row_end)):
                for tx in range(rc[0], rc[2]):
                    t = ty * tiles_x + tx
                    lists[cursor[t]] = j  # splat slot j holds Gaussian g
                    cursor[t] = cursor[t] + 1

    @wp.kernel(module=module)
    def emit_keys(
        rect: wp.array(dtype=wp.vec4i),  # [N]
        offsets: wp.array(dtype=wp.int32),  # [N] exclusive scan of tile counts
        depth_key_q: wp.array(dtype=wp.int64),  # [N]
        tiles_x: int,
        begin: int,
        keys: wp.array(dtype=wp.int64),  # [2M] out: tile << 32 | depth
        values: wp.array(dtype=wp.int32),  # [2M] out: Gaussian id
    ):
        i = wp.tid() + begin
        rc = rect[i]
        k = offsets[i]
        dq = depth_key_q[i]
        for ty in range(rc[1], rc[3]):
            for tx in range(rc[0], rc[2]):
                keys[k] = (wp.int64(ty * tiles_x + tx) << wp.int64(32)) | dq
                values[k] = i
                k += 1


    return SimpleNamespace(pack_splats=pack_splats, bin_count=bin_count, bin_scatter=bin_scatter, emit_keys=emit_keys)
