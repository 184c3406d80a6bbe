"""Per-object k-nearest-neighbour graph of splats on a ``wp.HashGrid`` (the world model's splat–splat edges).

For every splat ``i`` of object ``o`` (``group[i] = o``), ``neighbours[i]`` lists the ``k`` nearest *other*
splats of the same object by Euclidean distance, nearest first (ties broken by the lower index, or by a given
key), padded with
``-1`` when the object has fewer than ``k + 1`` splats.

One hash grid holds every splat of every object; each query walks the radius ``radius[i]`` and keeps the
``k`` best candidates of its own group by insertion into the output row. A row that found fewer than the
``min(k, n_o − 1)`` neighbours its object can supply is queried again with twice the radius (only those
rows), so the result is the exact kNN: once ``k`` points lie inside the radius, the ``k`` nearest do too.

Graph construction has no gradient (indices). The twin :func:`knn_graph_reference` is brute force in torch.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import warp as wp

from wamwarp import _warp

from ._threads import run_parallel, split_range

__all__ = ["knn_graph", "knn_graph_reference", "KNN_MAX"]

KNN_MAX = 32
"""Largest supported ``k`` (the paper uses 16)."""


@wp.kernel
def _knn_query_kernel(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3),  # [N]
    group: wp.array(dtype=wp.int32),  # [N] object index
    radius: wp.array(dtype=wp.float32),  # [N] query radius
    todo: wp.array(dtype=wp.int32),  # [T] rows to (re)query
    key: wp.array(dtype=wp.int32),  # [N] tie-break key of each point (equal distances: the lower key first)
    k: int,
    neighbours: wp.array2d(dtype=wp.int32),  # [N, k] out, nearest first, -1 padded
    dist2: wp.array2d(dtype=wp.float32),  # [N, k] out, squared distances (scratch for the insertion)
    found: wp.array(dtype=wp.int32),  # [N] out, number of neighbours kept (≤ k)
):
    t = wp.tid()
    i = todo[t]
    p = points[i]
    g = group[i]
    r = radius[i]
    r2 = r * r
    for s in range(k):
        neighbours[i, s] = -1
        dist2[i, s] = 3.0e38
    count = int(0)
    query = wp.hash_grid_query(grid, p, r)
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if j != i and group[j] == g:
            d = points[j] - p
            dd = wp.dot(d, d)
            if dd <= r2:
                # insertion into the sorted row (distance, then key)
                last = k - 1
                kj = key[j]
                nl = neighbours[i, last]
                if nl < 0 or dd < dist2[i, last] or (dd == dist2[i, last] and kj < key[wp.max(nl, 0)]):
                    s = last
                    while s > 0 and (dd < dist2[i, s - 1] or (dd == dist2[i, s - 1] and kj < key[wp.max(neighbours[i, s - 1], 0)])):
                        dist2[i, s] = dist2[i, s - 1]
                        neighbours[i, s] = neighbours[i, s - 1]
                        s = s - 1
                    dist2[i, s] = dd
                    neighbours[i, s] = j
                    if count < k:
                        count = count + 1
    found[i] = count


def knn_graph(
    points: torch.Tensor,  # [N, 3] float
    group: torch.Tensor,  # [N] int, object index of each point
    *,
    k: int = 16,
    max_rounds: int = 24,
    threads: int = 2,
    tie_key: torch.Tensor | None = None,
    index_dtype: torch.dtype = torch.long,
) -> torch.Tensor:
    """``[N, k]`` indices (``index_dtype``: int64 by default, or int32 — the kernel's own, no conversion) of each
    point's ``k`` nearest other points of its group (module docstring).

    The first radius of a group with ``n`` points spread over a box of diagonal ``L`` is ``L·(k / n)^(1/3)``
    (about ``k`` points of a uniform cloud), or the radius of a disc holding about ``k`` points when they are
    uniform on the faces of the group's bounding box (×1.5) if that is smaller; rows short of neighbours double
    it, at most ``max_rounds`` times (the result is the exact kNN whatever the first radius). Runs on the
    points' device; on the CPU the rows are split over ``threads`` launch threads (the result does not depend on
    it).
    """
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads: must be an integer ≥ 1, got {threads!r}")
    if not isinstance(points, torch.Tensor) or points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected a [N, 3] tensor, got {getattr(points, 'shape', type(points).__name__)}")
    n = points.shape[0]
    if not isinstance(group, torch.Tensor) or group.shape != (n,):
        raise ValueError(f"group: expected an integer tensor of shape [{n}], got {getattr(group, 'shape', group)}")
    if not 1 <= int(k) <= KNN_MAX:
        raise ValueError(f"k: must be in 1…{KNN_MAX}, got {k}")
    k = int(k)
    if index_dtype not in (torch.long, torch.int32):
        raise ValueError(f"index_dtype: torch.long or torch.int32, got {index_dtype}")
    if n == 0:
        return torch.zeros(0, k, dtype=index_dtype, device=points.device)
    pts = points.detach().to(torch.float32).contiguous()
    if not torch.isfinite(pts).all():
        raise ValueError("points: contains NaN or inf")
    grp = group.detach().to(torch.int32).contiguous()
    if int(grp.min()) < 0:
        raise ValueError("group: indices must be ≥ 0")
    # (an empty slot's key is read at index 0: the distance test already decides for it)
    if tie_key is None:
        key = torch.arange(n, dtype=torch.int32, device=pts.device)
    else:
        if not isinstance(tie_key, torch.Tensor) or tie_key.shape != (n,) or tie_key.dtype.is_floating_point:
            raise ValueError(f"tie_key: expected an integer tensor of shape [{n}], got {getattr(tie_key, 'shape', tie_key)}")
        key = tie_key.detach().to(device=pts.device, dtype=torch.int32).contiguous()
    device = _warp.device_of(pts)

    # per-group first radius and the number of neighbours each row can get
    gl = grp.long()
    n_groups = int(gl.max()) + 1
    counts = torch.bincount(gl, minlength=n_groups)
    lo = torch.full((n_groups, 3), float("inf"), device=pts.device).scatter_reduce(
        0, gl[:, None].expand(-1, 3), pts, reduce="amin")
    hi = torch.full((n_groups, 3), float("-inf"), device=pts.device).scatter_reduce(
        0, gl[:, None].expand(-1, 3), pts, reduce="amax")
    ext = (hi - lo).clamp(min=0)
    diag = torch.linalg.vector_norm(ext, dim=1).clamp(min=1e-6)
    frac = (k / counts.clamp(min=1).to(torch.float32)).clamp(max=1.0)
    # first radius: the smaller of a volume estimate (k of n points uniform in the box's diagonal cube) and a
    # surface estimate (uniform on the box's faces, area 2(ab + bc + ca), ×1.5): splats lie on surfaces, and a
    # radius holding hundreds of candidates costs more than re-querying the few short rows at twice the radius
    area = 2 * (ext[:, 0] * ext[:, 1] + ext[:, 1] * ext[:, 2] + ext[:, 2] * ext[:, 0])
    r_surface = 1.5 * torch.sqrt(frac * area / math.pi)
    r0 = torch.minimum(diag * frac ** (1.0 / 3.0), r_surface).clamp(min=1e-6 * diag)
    radius = r0[gl].contiguous()
    want = torch.clamp(counts[gl] - 1, max=k).to(torch.int32)

    cell = float(torch.median(r0[counts > 0]).item())
    dims = int(np.clip(np.ceil(np.cbrt(n / 2.0)), 8, 128))
    grid = wp.HashGrid(dims, dims, dims, device=device)
    wp_points = wp.from_torch(pts, dtype=wp.vec3)
    grid.build(wp_points, cell)

    neighbours = torch.full((n, k), -1, dtype=torch.int32, device=pts.device)
    dist2 = torch.empty(n, k, dtype=torch.float32, device=pts.device)
    found = torch.zeros(n, dtype=torch.int32, device=pts.device)
    todo = torch.arange(n, dtype=torch.int32, device=pts.device)
    wp.load_module(_knn_query_kernel.module, device=device)  # before the launch threads race to load it
    common = [wp.from_torch(grp), wp.from_torch(radius)]
    wp_key = wp.from_torch(key)
    outs = [wp.from_torch(neighbours), wp.from_torch(dist2), wp.from_torch(found)]
    threads = 1 if device.is_cuda else threads
    for _ in range(max_rounds):
        common[1] = wp.from_torch(radius)
        # rows are independent (each writes only its own row): the todo list split over the launch threads
        run_parallel([(lambda b=b, e=e: wp.launch(
            _knn_query_kernel, dim=e - b, inputs=[grid.id, wp_points, *common, wp.from_torch(todo[b:e]), wp_key, k],
            outputs=outs, device=device)) for b, e in split_range(todo.shape[0], threads)])
        short = found < want
        if not bool(short.any()):
            break
        radius = torch.where(short, radius * 2, radius).contiguous()
        todo = torch.nonzero(short).reshape(-1).to(torch.int32).contiguous()
    else:
        raise RuntimeError("knn_graph: rows still short of neighbours after the radius doublings")
    return neighbours if index_dtype == torch.int32 else neighbours.long()


def knn_graph_reference(points: torch.Tensor, group: torch.Tensor, *, k: int = 16) -> torch.Tensor:
    """Brute-force twin of :func:`knn_graph` (same order: distance, then index; -1 padded)."""
    n = points.shape[0]
    out = torch.full((n, k), -1, dtype=torch.long)
    pts = points.detach().to(torch.float32).cpu()
    grp = group.cpu().long()
    for g in torch.unique(grp):
        idx = torch.nonzero(grp == g).reshape(-1)
        d = ((pts[idx, None, :] - pts[None, idx, :]) ** 2).sum(-1)
        d.fill_diagonal_(float("inf"))
        # stable sort by distance keeps the lower index first among ties (idx is ascending)
        order = torch.sort(d, dim=1, stable=True).indices[:, :k]
        m = min(k, len(idx) - 1)
        out[idx, :m] = idx[order[:, :m]]
    return out.to(points.device)
