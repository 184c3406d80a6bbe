"""Ego-pose providers: pose files, oxts (via the readers), and lidar scan-to-scan point-to-plane ICP (Warp).

All return an :class:`~wamwarp.perception.cues.EgoPoses` of camera-2 ``world_from_cam`` poses with
pose 0 = identity (world = camera frame of the first frame).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .cues import EgoPoses

__all__ = ["SequencePoses", "LidarICP", "icp_point_to_plane", "IcpResult", "voxel_downsample", "relative_motion"]


class SequencePoses:
    """Poses the sequence already has (``poses_orbslam3/``, ``poses/`` or oxts, as the reader found them).

    name: ``"pose_file"`` or ``"oxts"`` after the source.  Raises ValueError when the sequence has none.
    """

    def __init__(self, seq):
        self.seq = seq
        src = getattr(seq, "pose_source", None)
        self.name = "oxts" if (src is None or src.parent.name == "oxts") else "pose_file"

    def poses(self) -> EgoPoses:
        t0 = time.perf_counter()
        P = self.seq.poses
        if P is None:
            raise ValueError(f"{self.seq}: no poses (no pose file, no oxts); use LidarICP")
        n = len(P)
        return EgoPoses(world_from_cam=P, provider=self.name, fitness=np.full(max(n - 1, 0), np.nan),
                             seconds_per_frame=(time.perf_counter() - t0) / max(n, 1))


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point (the first) per occupied voxel of size ``voxel`` metres: ``[P, 3]`` → ``[P', 3]``."""
    keys = np.floor(points[:, :3] / voxel).astype(np.int64)
    _, idx = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(idx), :3]


def _so3_exp(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if th < 1e-9:
        return np.eye(3) + K
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K


@dataclass
class IcpResult:
    """target_from_source ``[4, 4]``; fitness: share of source points with an inlier match; rmse (m) of
    the point-to-plane residuals of inliers; iterations run."""

    target_from_source: np.ndarray
    fitness: float
    rmse: float
    iterations: int


def icp_point_to_plane(source: np.ndarray, target, *, init: np.ndarray | None = None,
                       max_dist: tuple = (1.0, 0.5, 0.3), iters_per_stage: int = 10, huber: float = 0.1,
                       tol: float = 1e-5, device=None) -> IcpResult:
    """Point-to-plane ICP (Gauss–Newton with Huber weights), nearest neighbours and normals in Warp kernels.

    Args:
        source: ``[S, 3]`` points (metres) to align.
        target: ``[T, 3]`` points or a prepared ``TargetCloud`` (its PCA normals, radius 0.8 m).
        init: initial ``[4, 4]`` target_from_source (identity if None).
        max_dist: correspondence distance per coarse-to-fine stage (metres).
    """
    import warp as wp

    from ._icp_kernels import TargetCloud, linearise

    tgt = target if isinstance(target, TargetCloud) else TargetCloud(target, device=device)
    src = wp.array(np.ascontiguousarray(source[:, :3], dtype=np.float32), dtype=wp.vec3, device=tgt.device)
    T = np.eye(4) if init is None else np.array(init, dtype=np.float64)
    buffers: dict = {}
    it = 0
    J = r = w = None
    for dist in max_dist:
        for _ in range(iters_per_stage):
            it += 1
            J, r, w = linearise(tgt, src, T[:3, :3], T[:3, 3], dist, huber, buffers)
            m = w > 0
            if m.sum() < 50:
                raise ValueError(f"ICP: only {int(m.sum())} correspondences within {dist} m; scans do not overlap "
                                 f"(wrong initial pose?)")
            Jm, rm, wm = J[m].astype(np.float64), r[m].astype(np.float64), w[m].astype(np.float64)
            A = (Jm * wm[:, None]).T @ Jm + 1e-6 * np.eye(6)
            b = (Jm * wm[:, None]).T @ rm
            dx = -np.linalg.solve(A, b)
            dT = np.eye(4)
            dT[:3, :3] = _so3_exp(dx[:3])
            dT[:3, 3] = dx[3:]  # first-order translation part of the twist (ω, v); exact enough per step
            T = dT @ T
            if np.abs(dx).max() < tol:
                break
    inl = (w > 0) & (np.abs(r) < huber * 3)
    rmse = float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else float("nan")
    return IcpResult(target_from_source=T, fitness=float(inl.mean()), rmse=rmse, iterations=it)


def relative_motion(world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per step n→n+1: translation norm ``[N−1]`` (m) and rotation angle ``[N−1]`` (deg) of cam_n_from_cam_{n+1}."""
    P = np.asarray(world_from_cam)
    rel = np.linalg.inv(P[:-1]) @ P[1:]
    trans = np.linalg.norm(rel[:, :3, 3], axis=1)
    cos = np.clip((np.trace(rel[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)
    return trans, np.degrees(np.arccos(cos))


class LidarICP:
    """Ego poses by lidar scan-to-scan point-to-plane ICP (for drives with neither pose file nor oxts).

    Each scan is cropped to ranges in [min_range, max_range] m (drops the ego car and far, sparse returns),
    voxel-downsampled (target ``target_voxel``, source ``source_voxel``), and registered to the previous scan
    starting from a constant-velocity guess.  Velodyne motions are moved to camera 2 with the calibration:
    cam_n_from_cam_{n+1} = V · velo_n_from_velo_{n+1} · V⁻¹, V = velo_to_cam2.
    """

    name = "lidar_icp"

    def __init__(self, seq, *, min_range: float = 3.0, max_range: float = 70.0, target_voxel: float = 0.15,
                 source_voxel: float = 0.35, device=None, progress: bool = False):
        self.seq = seq
        self.min_range, self.max_range = float(min_range), float(max_range)
        self.target_voxel, self.source_voxel = float(target_voxel), float(source_voxel)
        self.device = device
        self.progress = progress
        self.results: list[IcpResult] = []

    def _scan(self, frame: int) -> np.ndarray:
        pts = self.seq.velodyne(frame)[:, :3].astype(np.float64)
        rng = np.linalg.norm(pts, axis=1)
        pts = pts[(rng > self.min_range) & (rng < self.max_range)]
        if len(pts) < 500:
            raise ValueError(f"{self.seq.velodyne_path(frame)}: only {len(pts)} points between {self.min_range} and "
                             f"{self.max_range} m; too few for ICP")
        return pts

    def poses(self, frames: list | None = None) -> EgoPoses:
        from ._icp_kernels import TargetCloud

        frames = list(range(self.seq.frame_count)) if frames is None else list(frames)
        V = self.seq.calib.velo_to_cam2
        Vinv = np.linalg.inv(V)
        t0 = time.perf_counter()
        poses = [np.eye(4)]
        fitness = []
        prev_rel = np.eye(4)
        self.results = []
        tgt = TargetCloud(voxel_downsample(self._scan(frames[0]), self.target_voxel), device=self.device)
        for k, f in enumerate(frames[1:], 1):
            scan = self._scan(f)
            src = voxel_downsample(scan, self.source_voxel)
            res = icp_point_to_plane(src, tgt, init=prev_rel, device=self.device)
            self.results.append(res)
            prev_rel = res.target_from_source  # velo_{n} from velo_{n+1}; next guess: constant velocity
            poses.append(poses[-1] @ (V @ prev_rel @ Vinv))
            fitness.append(res.fitness)
            tgt = TargetCloud(voxel_downsample(scan, self.target_voxel), device=self.device)
            if self.progress:
                tr, rot = np.linalg.norm(prev_rel[:3, 3]), np.degrees(np.arccos(np.clip((np.trace(prev_rel[:3, :3]) - 1) / 2, -1, 1)))
                print(f"  icp {frames[k - 1]}→{f}: |t| {tr:.3f} m, rot {rot:.3f}°, fitness {res.fitness:.2f}, "
                      f"rmse {res.rmse:.3f} m, {res.iterations} it", flush=True)
        dt = time.perf_counter() - t0
        return EgoPoses(world_from_cam=np.stack(poses), provider=self.name, fitness=np.array(fitness),
                             seconds_per_frame=dt / max(len(frames) - 1, 1))
