"""Stage 2 of the tile rasterizer: binning (per-tile counts and their scan, the stable depth-order scatter or
the radix keys), ``merge_runs`` (the stable merge of the two depth-sorted halves on the scatter path) and
``pack_splats``, which packs what compositing reads into one struct per Gaussian, in list order."""

from types import SimpleNamespace

import warp as wp

from .raster_common import PREFETCH_GATHER, TILE_SET_READY, TILE_SIZE, common, stage_module  # noqa: F401

__all__ = ["build"]


def build(real) -> SimpleNamespace:
    """This stage's kernels for scalar type ``real`` (see :func:`kernels.raster.get_kernels`)."""
    C = common(real)
    module = stage_module("bin", real)
    real = C.real
    vec2 = C.vec2
    vec3 = C.vec3
    Splat = C.Splat

    @wp.func_native(PREFETCH_GATHER)
    def prefetch_gather(order: wp.array(dtype=wp.int32), splat_g: wp.array(dtype=Splat),
                        rect: wp.array(dtype=wp.vec4i), j: int) -> int:
        """Prefetch the Splat and rectangle that pack_splats gathers for slot j + 16 (CPU only; changes no value)."""
        ...

    @wp.kernel(module=module)
    def pack_splats(
        order: wp.array(dtype=wp.int32),  # [≥N] Gaussian of each splat slot (depth order, or identity)
        splat_g: wp.array(dtype=Splat),  # [N] the packed Splats by Gaussian index (project_fwd)
        rect: wp.array(dtype=wp.vec4i),  # [N] tile rectangles by Gaussian index
        begin: int,
        splats: wp.array(dtype=Splat),  # [N] out: in slot order
        rect_sorted: wp.array(dtype=wp.vec4i),  # [N] out: rect in splat order (the scatter then reads it in order)
    ):
        # a gather of one 64-byte struct and one rectangle per slot (it gathered eight arrays: eight cache misses
        # per Gaussian)
        j = wp.tid() + begin
        prefetch_gather(order, splat_g, rect, j)
        g = order[j]
        rect_sorted[j] = rect[g]
        splats[j] = splat_g[g]

    @wp.kernel(module=module)
    def merge_runs(
        keys: wp.array(dtype=wp.float32),  # [2N] depth keys: run A sorted in [0, n_a), run B in [b_at, b_at + n_b),
        # each followed by +inf
        values: wp.array(dtype=wp.int32),  # [2N] Gaussian ids, laid out as keys
        n_a: int,
        b_at: int, n_b: int,
        out_begin: int, out_end: int,  # the depth ranks this launch writes
        order: wp.array(dtype=wp.int32),  # [N] out: Gaussian of each depth rank
    ):
        # dim 1: a stable merge of the two depth-sorted runs (A holds the lower Gaussian ids, so it goes first on
        # equal keys: the order of one stable sort of all N keys), from output rank out_begin on. The start is
        # found by a binary search along the merge path (how many of the first out_begin ranks come from A), so
        # each launch writes its own contiguous range of ranks (no cache line written by two threads) and the
        # same thread can pack that range right after (pack_splats), without a barrier. Each run is followed by
        # a +inf sentinel key (keys[n_a], keys[b_at + n_b]; the keys are finite), so the walk needs no bounds
        # tests and takes its side by a select, not a branch: ~0.5 ms for 50k ranks.
        lo = wp.max(0, out_begin - n_b)
        hi = wp.min(out_begin, n_a)
        while lo < hi:
            mid = (lo + hi) / 2
            if keys[mid] <= keys[b_at + out_begin - 1 - mid]:
                lo = mid + 1
            else:
                hi = mid
        i = lo
        k = b_at + out_begin - lo
        for p in range(out_begin, out_end):
            from_a = int(keys[i] <= keys[k])
            order[p] = wp.where(from_a == 1, values[i], values[k])
            i += from_a
            k += 1 - from_a


    # ------------------------------------------------------------------ binning
    @wp.kernel(module=module)
    def bin_count(
        rect: wp.array(dtype=wp.vec4i),  # [N]
        tiles_x: int,
        begin: int,
        tile_counts: wp.array(dtype=wp.int32),  # [T + 1] in/out: this launch's own counts (no other writer)
    ):
        i = wp.tid() + begin
        rc = rect[i]
        for ty in range(rc[1], rc[3]):
            for tx in range(rc[0], rc[2]):
                wp.atomic_add(tile_counts, ty * tiles_x + tx, 1)

    @wp.kernel(module=module)
    def tile_scan(
        counts: wp.array(dtype=wp.int32),  # [R·(T + 1)] per-run tile counts (run s at s·(T + 1))
        runs: int,
        tile_count: int,  # T
        tile_start: wp.array(dtype=wp.int32),  # [T + 1] out: exclusive scan of the summed counts; [T] = pairs
        total: wp.array(dtype=wp.int32),  # out: total[total_at] = pairs (the host reads it with the input flags)
        total_at: int,
    ):
        # dim 1: T is a few hundred to a few thousand tiles
        acc = int(0)
        for t in range(tile_count):
            tile_start[t] = acc
            for s in range(runs):
                acc += counts[s * (tile_count + 1) + t]
        tile_start[tile_count] = acc
        total[total_at] = acc

    @wp.func_native(TILE_SET_READY)
    def tile_set_ready(queue: wp.array(dtype=wp.int32), sets: int, p: int) -> int:
        """Mark tile set p's lists complete for the compositing queue (a release store; see TILE_TAKE)."""
        ...

    @wp.kernel(module=module)
    def bin_scatter(
        rect: wp.array(dtype=wp.vec4i),  # [N] tile rectangles of the splat slots (depth order)
        count: int,
        tiles_x: int,
        tile_count: int,
        tile_set: int, tile_sets: int,  # tiles owned by this launch: the band of tile rows
        # [⌊tile_set·tiles_y / tile_sets⌋, ⌊(tile_set + 1)·tiles_y / tile_sets⌋) (TILE_TAKE's sets)
        tile_start: wp.array(dtype=wp.int32),  # [T + 1]
        cursor: wp.array(dtype=wp.int32),  # [T + 1] scratch: write position per tile (own tiles only)
        lists: wp.array(dtype=wp.int32),  # [M] out: splat slots (depth ranks) per tile, front to back
        queue: wp.array(dtype=wp.int32),  # [2·tile_sets] compositing tile queue: set tile_set marked ready
    ):
        # Sequential in depth order: a stable counting-sort scatter (one launch of dim 1 per tile set; the
        # same tile set as the compositing launch that follows it on the same thread). Each launch still reads
        # every rectangle, but clamps its rows to the band (no per-tile ownership test), so it writes and walks
        # only its own pairs.
        tiles_y = tile_count / tiles_x
        y0 = tile_set * tiles_y / tile_sets
        y1 = (tile_set + 1) * tiles_y / tile_sets
        for t in range(y0 * tiles_x, y1 * tiles_x):
            cursor[t] = tile_start[t]
        for j in range(count):
            rc = rect[j]
            for ty in range(wp.max(rc[1], y0), wp.min(rc[3], y1)):
                row = ty * tiles_x
                for t in range(row + rc[0], row + rc[2]):
                    lists[cursor[t]] = j  # splat slot j holds Gaussian g
                    cursor[t] = cursor[t] + 1
        tile_set_ready(queue, tile_sets, tile_set)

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


    return SimpleNamespace(pack_splats=pack_splats, merge_runs=merge_runs, bin_count=bin_count,
                           tile_scan=tile_scan, bin_scatter=bin_scatter, emit_keys=emit_keys)
