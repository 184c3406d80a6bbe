"""Per-object k-nearest-neighbour graph of splats on dense per-object cell grids (the world model's splat–splat
edges).

For every splat ``i`` of object ``o`` (``group[i] = o``), ``neighbours[i]`` lists the ``k`` nearest *other*
splats of the same object by Euclidean distance, nearest first (ties broken by the lower index, or by a given
key), padded with
``-1`` when the object has fewer than ``k + 1`` splats.

Each object has a dense grid of cubic cells over its bounding box (cell = its first query radius, see
:func:`knn_graph`); the points are sorted by cell (torch), so the cells that a query's box [p − r, p + r] touches
are one contiguous run of points per (y, z) row of cells — no other object's points, no hash collisions. Each
query keeps the ``k`` best candidates within ``radius[i]`` by insertion into a row held in local vectors. A row that found fewer than the
``min(k, n_o − 1)`` neighbours its object can supply is queried again with twice the radius (only those
rows), so the result is the exact kNN: once ``k`` points lie inside the radius, the ``k`` nearest do too.

Graph construction has no gradient (indices). The twin :func:`knn_graph_reference` is brute force in torch.
"""

from __future__ import annotations

import math

import torch
import warp as wp

from wamwarp import _warp

from ._threads import run_parallel, split_range

__all__ = ["knn_graph", "knn_graph_reference", "KNN_MAX"]

KNN_MAX = 32
"""Largest supported ``k`` (the paper uses 16)."""


@wp.kernel(enable_backward=False)
def _knn_query_kernel(
    cell_start: wp.array(dtype=wp.int32),  # [C + 1] first sorted point of each cell (all groups' grids, in order)
    sorted_points: wp.array(dtype=wp.vec3),  # [N] the points in cell order
    sorted_ids: wp.array(dtype=wp.int32),  # [N] their indices
    grid_lo: wp.array(dtype=wp.vec3),  # [G] each group's grid corner
    grid_cell: wp.array(dtype=wp.float32),  # [G] its cell size
    grid_dims: wp.array(dtype=wp.vec3i),  # [G] its cells per axis
    grid_base: wp.array(dtype=wp.int32),  # [G] its first cell
    points: wp.array(dtype=wp.vec3),  # [N]
    group: wp.array(dtype=wp.int32),  # [N] object index
    radius: wp.array(dtype=wp.float32),  # [N] query radius
    todo: wp.array(dtype=wp.int32),  # [T] rows to (re)query
    key: wp.array(dtype=wp.int32),  # [N] tie-break key of each point (equal distances: the lower key first)
    k: int,
    neighbours: wp.array2d(dtype=wp.int32),  # [N, k] out, nearest first, -1 padded
    found: wp.array(dtype=wp.int32),  # [N] out, number of neighbours kept (≤ k)
):
    """Row ``todo[tid]``: the points of its group's cells that the box [p − r, p + r] touches (one contiguous run
    of sorted points per (y, z) row of cells), the ``k`` best within ``r`` (distance, then key) kept sorted in
    local vectors by insertion; a candidate that cannot enter the full row is rejected by one comparison."""
    t = wp.tid()
    i = todo[t]
    p = points[i]
    g = group[i]
    r = radius[i]
    r2 = r * r
    lo = grid_lo[g]
    c = grid_cell[g]
    dims = grid_dims[g]
    base = grid_base[g]
    rb = r * 1.0001 + c * 1.0e-5  # the cell range with a margin (rounding of the cell coordinates)
    x0 = wp.clamp(int(wp.floor((p[0] - rb - lo[0]) / c)), 0, dims[0] - 1)
    x1 = wp.clamp(int(wp.floor((p[0] + rb - lo[0]) / c)), 0, dims[0] - 1)
    y0 = wp.clamp(int(wp.floor((p[1] - rb - lo[1]) / c)), 0, dims[1] - 1)
    y1 = wp.clamp(int(wp.floor((p[1] + rb - lo[1]) / c)), 0, dims[1] - 1)
    z0 = wp.clamp(int(wp.floor((p[2] - rb - lo[2]) / c)), 0, dims[2] - 1)
    z1 = wp.clamp(int(wp.floor((p[2] + rb - lo[2]) / c)), 0, dims[2] - 1)
    bd = wp.vector(wp.float32(3.0e38), length=KNN_MAX)  # the row's squared distances (3e38: empty)
    bj = wp.vector(wp.int32(-1), length=KNN_MAX)  # and point indices (-1: empty)
    count = int(0)
    last = k - 1
    for z in range(z0, z1 + 1):
        for y in range(y0, y1 + 1):
            row = base + (z * dims[1] + y) * dims[0]
            for s in range(cell_start[row + x0], cell_start[row + x1 + 1]):
                d = sorted_points[s] - p
                dd = wp.dot(d, d)
                if dd <= r2:
                    j = sorted_ids[s]
                    if j != i:
                        nl = bj[last]
                        take = nl < 0 or dd < bd[last]
                        if not take:
                            if dd == bd[last]:
                                take = key[j] < key[nl]
                        if take:
                            kj = key[j]
                            q = last
                            while q > 0:  # shift the worse entries down (an empty one: 3e38 > dd)
                                dq = bd[q - 1]
                                move = dd < dq
                                if not move:
                                    if dd == dq:
                                        move = kj < key[bj[q - 1]]
                                if not move:
                                    break
                                bd[q] = dq
                                bj[q] = bj[q - 1]
                                q = q - 1
                            bd[q] = dd
                            bj[q] = j
                            if count < k:
                                count = count + 1
    for q in range(k):
        neighbours[i, q] = bj[q]
    found[i] = count


MAX_CELLS_PER_POINT = 4
"""A group's grid has at most this many cells per point (+ 64): where its first radius would give more (points
on a line or a plane in a large box), the cells are doubled until it does not (the query visits more points)."""


def _cell_grids(pts: torch.Tensor, gl: torch.Tensor, lo: torch.Tensor, ext: torch.Tensor, r0: torch.Tensor,
                counts: torch.Tensor):
    """Each group's dense grid of cubic cells (the first radius, or larger: :data:`MAX_CELLS_PER_POINT`) over its
    bounding box, and the points sorted by cell: ``(cell_start [C + 1], order [N], cell [G], dims [G, 3],
    base [G])``, cells numbered x fastest, groups one after the other."""
    cell = r0.clone()
    for _ in range(64):  # r0 ≥ 1e-6 of the box diagonal: at most ~60 doublings
        dims = (torch.floor(ext / cell[:, None]) + 1).clamp(min=1)
        big = dims.prod(1) > MAX_CELLS_PER_POINT * counts + 64
        if not bool(big.any()):
            break
        cell = torch.where(big, cell * 2, cell)
    dims = dims.long()
    cells = dims.prod(1)
    base = torch.cumsum(cells, 0) - cells
    ijk = torch.floor((pts - lo[gl]) / cell[gl, None]).long()
    ijk = torch.minimum(ijk.clamp(min=0), dims[gl] - 1)
    lin = base[gl] + (ijk[:, 2] * dims[gl, 1] + ijk[:, 1]) * dims[gl, 0] + ijk[:, 0]
    order = torch.argsort(lin)
    per_cell = torch.bincount(lin, minlength=int(cells.sum()))
    cell_start = torch.cat([per_cell.new_zeros(1), torch.cumsum(per_cell, 0)])
    return cell_start.to(torch.int32), order, cell, dims.to(torch.int32), base.to(torch.int32)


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

    cell_start, order, cell, dims, base = _cell_grids(pts, gl, lo, ext, r0, counts)
    sorted_points = pts[order].contiguous()
    sorted_ids = order.to(torch.int32)
    neighbours = torch.full((n, k), -1, dtype=torch.int32, device=pts.device)
    found = torch.zeros(n, dtype=torch.int32, device=pts.device)
    todo = sorted_ids  # the rows in cell order (neighbouring queries read the same cells)
    wp.load_module(_knn_query_kernel.module, device=device)  # before the launch threads race to load it
    v3 = lambda x: wp.from_torch(x.contiguous(), dtype=wp.vec3)  # noqa: E731
    head = [wp.from_torch(cell_start), v3(sorted_points), wp.from_torch(sorted_ids), v3(lo),
            wp.from_torch(cell.contiguous()), wp.from_torch(dims.contiguous(), dtype=wp.vec3i),
            wp.from_torch(base.contiguous()), v3(pts), wp.from_torch(grp)]
    wp_key = wp.from_torch(key)
    outs = [wp.from_torch(neighbours), wp.from_torch(found)]
    threads = 1 if device.is_cuda else threads
    for _ in range(max_rounds):
        wp_radius = wp.from_torch(radius)
        # rows are independent (each writes only its own row): the todo list split over the launch threads
        run_parallel([(lambda b=b, e=e: wp.launch(
            _knn_query_kernel, dim=e - b, inputs=[*head, wp_radius, wp.from_torch(todo[b:e]), wp_key, k],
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
