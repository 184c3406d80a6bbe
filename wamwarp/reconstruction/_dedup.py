"""Spatial deduplication of new Gaussians against existing ones with Warp's HashGrid (multi-resolution)."""

from __future__ import annotations

import numpy as np
import warp as wp

from .. import _warp

__all__ = ["has_neighbour"]


@wp.kernel
def _has_neighbour_kernel(grid: wp.uint64, existing: wp.array(dtype=wp.vec3), queries: wp.array(dtype=wp.vec3),
                          radius: wp.array(dtype=wp.float32), out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    p = queries[i]
    r = radius[i]
    found = int(0)
    it = wp.hash_grid_query(grid, p, r)
    j = int(0)
    while wp.hash_grid_query_next(it, j):
        if wp.length(existing[j] - p) < r:
            found = 1
    out[i] = found


def has_neighbour(existing: np.ndarray, queries: np.ndarray, radius: np.ndarray, *, device=None) -> np.ndarray:
    """``[Q] bool``: query points ``[Q, 3]`` with an existing point ``[E, 3]`` closer than their own ``radius [Q]``
    (metres). Radii span orders of magnitude (near surface vs far field), so queries are bucketed by octave and
    each bucket searches a grid whose cell is its largest radius."""
    q = np.asarray(queries, np.float32).reshape(-1, 3)
    r = np.asarray(radius, np.float32).reshape(-1)
    out = np.zeros(len(q), bool)
    e = np.asarray(existing, np.float32).reshape(-1, 3)
    if len(q) == 0 or len(e) == 0:
        return out
    dev = _warp.resolve_device(device)
    level = np.floor(np.log2(np.maximum(r, 1e-6))).astype(np.int64)
    pts = wp.array(e, dtype=wp.vec3, device=dev)
    for lv in np.unique(level):
        sel = np.nonzero(level == lv)[0]
        cell = float(2.0 ** (lv + 1))
        grid = wp.HashGrid(128, 128, 128, device=dev)
        grid.build(pts, cell)
        res = wp.zeros(len(sel), dtype=wp.int32, device=dev)
        wp.launch(_has_neighbour_kernel, dim=len(sel), device=dev,
                  inputs=[grid.id, pts, wp.array(q[sel], dtype=wp.vec3, device=dev),
                          wp.array(r[sel], dtype=wp.float32, device=dev), res])
        out[sel] = res.numpy() > 0
    return out
