"""Pinhole camera in OpenCV/KITTI axes (x right, y down, z forward)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Camera"]


def _as_matrix(x, shape, name) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains NaN or inf")
    return arr


@dataclass(frozen=True)
class Camera:
    """A pinhole camera.

    Args:
        K: ``[3, 3]`` intrinsics in pixels (fx, fy > 0; principal point cx, cy; zero skew expected).
        width, height: image size in pixels (> 0).
        world_from_cam: ``[4, 4]`` rigid pose mapping camera coordinates to world coordinates (metres).
        near, far: depth clipping planes in metres used by the rasterizer.

    Pixel centres are at integer + 0.5 coordinates (the 3DGS/gsplat convention, **not** OpenCV's or KITTI's):
    pixel (u, v) with integer indices covers [u, u+1) × [v, v+1), its centre is (u + 0.5, v + 0.5), and the
    projection of a point is ``u = fx·x/z + cx`` on that continuous axis. OpenCV and the KITTI calibrations put
    pixel centres at integers instead; their intrinsics enter the project with ``cx + 0.5, cy + 0.5`` (see
    :func:`wamwarp.reconstruction.sequence.pixel_centre_calib`). In this convention :meth:`resized` (an
    ``INTER_AREA`` resize of the image) scales ``K`` exactly.
    """

    K: np.ndarray
    width: int
    height: int
    world_from_cam: np.ndarray = field(default_factory=lambda: np.eye(4))
    near: float = 0.01
    far: float = 1e4

    def __post_init__(self):
        K = _as_matrix(self.K, (3, 3), "K")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"K: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
        pose = _as_matrix(self.world_from_cam, (4, 4), "world_from_cam")
        R = pose[:3, :3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or abs(np.linalg.det(R) - 1) > 1e-4:
            raise ValueError("world_from_cam: the rotation block is not a proper rotation matrix")
        if int(self.width) != self.width or int(self.height) != self.height or self.width <= 0 or self.height <= 0:
            raise ValueError(f"width/height: image size must be positive integers, got {self.width}×{self.height}")
        if not (0 < self.near < self.far):
            raise ValueError(f"near/far: need 0 < near < far, got near={self.near}, far={self.far}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "world_from_cam", pose)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # ------------------------------------------------------------------ derived quantities
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def cam_from_world(self) -> np.ndarray:
        """``[4, 4]`` world → camera transform."""
        R, t = self.world_from_cam[:3, :3], self.world_from_cam[:3, 3]
        out = np.eye(4)
        out[:3, :3] = R.T
        out[:3, 3] = -R.T @ t
        return out

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates ``[3]``."""
        return self.world_from_cam[:3, 3].copy()

    # ------------------------------------------------------------------ operations
    def with_pose(self, world_from_cam: np.ndarray) -> "Camera":
        """Same intrinsics and size at another pose."""
        return Camera(K=self.K, width=self.width, height=self.height, world_from_cam=world_from_cam,
                      near=self.near, far=self.far)

    def resized(self, width: int, height: int) -> "Camera":
        """Same camera with intrinsics scaled to another image size."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0] *= sx
        K[1] *= sy
        return Camera(K=K, width=width, height=height, world_from_cam=self.world_from_cam, near=self.near, far=self.far)

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points ``[N, 3]`` → pixel coordinates ``[N, 2]`` and camera depth z ``[N]`` (metres)."""
        p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        pc = p @ self.cam_from_world[:3, :3].T + self.cam_from_world[:3, 3]
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.fx * pc[:, 0] / z + self.cx, self.fy * pc[:, 1] / z + self.cy], -1)
        return uv, z

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixel coordinates ``[N, 2]`` with camera depth z ``[N]`` → world points ``[N, 3]``."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        z = np.asarray(depth, dtype=np.float64).reshape(-1)
        pc = np.stack([(uv[:, 0] - self.cx) / self.fx * z, (uv[:, 1] - self.cy) / self.fy * z, z], -1)
        return pc @ self.world_from_cam[:3, :3].T + self.world_from_cam[:3, 3]
