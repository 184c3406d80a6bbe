"""Warp kernels for lidar point-to-plane ICP: target normals by local PCA and nearest-neighbour linearisation.

Both kernels query a ``wp.HashGrid`` built on the target scan with cell size = search radius; the nearest
neighbour is kept by a running minimum (the grid gives a radius query, top-1 is ours).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .. import _warp  # noqa: F401  (shared kernel cache)


@wp.kernel
def _normals_kernel(grid: wp.uint64, points: wp.array(dtype=wp.vec3), radius: float, min_neighbours: int,
                    normals: wp.array(dtype=wp.vec3), planarity: wp.array(dtype=float)):
    i = wp.tid()
    p = points[i]
    mean = wp.vec3(0.0)
    count = int(0)
    q = wp.hash_grid_query(grid, p, radius)
    j = int(0)
    while wp.hash_grid_query_next(q, j):
        d = points[j] - p
        if wp.dot(d, d) < radius * radius:
            mean += points[j]
            count += 1
    if count < min_neighbours:
        normals[i] = wp.vec3(0.0)
        planarity[i] = 0.0
        return
    mean = mean / float(count)
    cov = wp.mat33(0.0)
    q = wp.hash_grid_query(grid, p, radius)
    while wp.hash_grid_query_next(q, j):
        d = points[j] - p
        if wp.dot(d, d) < radius * radius:
            e = points[j] - mean
            cov += wp.outer(e, e)
    cov = cov / float(count)
    Q, ev = wp.eig3(cov)
    # smallest eigenvalue's eigenvector = the local plane normal
    k = int(0)
    if ev[1] < ev[k]:
        k = 1
    if ev[2] < ev[k]:
        k = 2
    n = wp.vec3(Q[0, k], Q[1, k], Q[2, k])
    n = wp.normalize(n)
    # orient towards the sensor (origin of the scan frame) so residual signs are consistent
    if wp.dot(n, p) > 0.0:
        n = -n
    lam_max = wp.max(ev[0], wp.max(ev[1], ev[2]))
    normals[i] = n
    planarity[i] = 1.0 - ev[k] / wp.max(lam_max, 1e-12)


@wp.kernel
def _linearise_kernel(grid: wp.uint64, target: wp.array(dtype=wp.vec3), target_normals: wp.array(dtype=wp.vec3),
                      source: wp.array(dtype=wp.vec3), R: wp.mat33, t: wp.vec3, max_dist: float, huber: float,
                      jac: wp.array2d(dtype=float), res: wp.array(dtype=float), weight: wp.array(dtype=float)):
    """Per source point: transform, find the nearest target point, write the point-to-plane residual
    r = n·(R·s + t − q), its Jacobian wrt a left-multiplied twist (ω, v) [ (p×n)ᵀ, nᵀ ] and a Huber weight."""
    i = wp.tid()
    p = R * source[i] + t
    best = max_dist * max_dist
    best_j = int(-1)
    q = wp.hash_grid_query(grid, p, max_dist)
    j = int(0)
    while wp.hash_grid_query_next(q, j):
        d = target[j] - p
        dd = wp.dot(d, d)
        if dd < best:
            best = dd
            best_j = j
    w = float(0.0)
    r = float(0.0)
    if best_j >= 0:
        n = target_normals[best_j]
        if wp.dot(n, n) > 0.5:
            r = wp.dot(n, p - target[best_j])
            ar = wp.abs(r)
            w = 1.0
            if ar > huber:
                w = huber / ar
            c = wp.cross(p, n)
            jac[i, 0] = c[0]
            jac[i, 1] = c[1]
            jac[i, 2] = c[2]
            jac[i, 3] = n[0]
            jac[i, 4] = n[1]
            jac[i, 5] = n[2]
    res[i] = r
    weight[i] = w


class TargetCloud:
    """A target scan on a device with its hash grid and PCA normals (``[P, 3]`` float32 metres)."""

    def __init__(self, points: np.ndarray, *, normal_radius: float = 0.8, device=None):
        self.device = device
        self.points_np = np.ascontiguousarray(points, dtype=np.float32)
        self.points = wp.array(self.points_np, dtype=wp.vec3, device=device)
        self.normal_radius = float(normal_radius)
        self.grid = wp.HashGrid(128, 128, 32, device=device)
        self.grid.build(self.points, self.normal_radius)
        self.normals = wp.zeros(len(self.points_np), dtype=wp.vec3, device=device)
        self.planarity = wp.zeros(len(self.points_np), dtype=float, device=device)
        wp.launch(_normals_kernel, dim=len(self.points_np), inputs=[self.grid.id, self.points, self.normal_radius, 6],
                  outputs=[self.normals, self.planarity], device=device)


def linearise(target: TargetCloud, source_wp, R: np.ndarray, t: np.ndarray, max_dist: float, huber: float,
              buffers: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run the linearisation kernel: per-point Jacobians ``[S, 6]``, residuals ``[S]``, weights ``[S]`` (numpy).

    ``max_dist`` must not exceed the grid's cell size (target.normal_radius) by much: the grid query visits the
    cells overlapping the search sphere, so a larger radius only costs time.
    """
    n = source_wp.shape[0]
    if "jac" not in buffers or buffers["jac"].shape[0] != n:
        buffers["jac"] = wp.zeros((n, 6), dtype=float, device=target.device)
        buffers["res"] = wp.zeros(n, dtype=float, device=target.device)
        buffers["w"] = wp.zeros(n, dtype=float, device=target.device)
    wp.launch(_linearise_kernel, dim=n,
              inputs=[target.grid.id, target.points, target.normals, source_wp, wp.mat33(*R.astype(np.float32).ravel()),
                      wp.vec3(*t.astype(np.float32)), float(max_dist), float(huber)],
              outputs=[buffers["jac"], buffers["res"], buffers["w"]], device=target.device)
    return buffers["jac"].numpy(), buffers["res"].numpy(), buffers["w"].numpy()
