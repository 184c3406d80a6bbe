"""Depth providers: lidar projected into camera 2 (sparse, plus a dense completion for the splat init) and
stereo SGBM (when the sequence has right images, camera 3)."""

from __future__ import annotations

import time

import cv2
import numpy as np

from .cues import DepthMap

__all__ = ["LidarDepth", "StereoDepth", "ExactDepth", "project_lidar", "complete_depth", "sgbm_disparity"]


def project_lidar(points_velo: np.ndarray, velo_to_cam: np.ndarray, K: np.ndarray, width: int, height: int, *,
                  min_depth: float = 0.5) -> np.ndarray:
    """Velodyne points ``[P, ≥3]`` → sparse z-depth ``[H, W] float32`` (0 = no return; nearest return wins).

    ``velo_to_cam`` ``[4, 4]`` maps velodyne to the (rectified) camera frame whose intrinsics are ``K``;
    pixel (u, v) receives the points with floor(u), floor(v) in it (OpenCV continuous convention).
    """
    p = np.asarray(points_velo, dtype=np.float64)[:, :3]
    pc = p @ velo_to_cam[:3, :3].T + velo_to_cam[:3, 3]
    z = pc[:, 2]
    keep = z > min_depth
    pc, z = pc[keep], z[keep]
    u = np.floor(K[0, 0] * pc[:, 0] / z + K[0, 2]).astype(np.int64)
    v = np.floor(K[1, 1] * pc[:, 1] / z + K[1, 2]).astype(np.int64)
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    u, v, z = u[inside], v[inside], z[inside]
    order = np.argsort(-z)  # far first, so the nearest return is written last
    depth = np.zeros((height, width), dtype=np.float32)
    depth[v[order], u[order]] = z[order]
    return depth


def complete_depth(sparse: np.ndarray, *, max_depth: float = 100.0, fill_top: bool = False) -> np.ndarray:
    """Dense completion of a sparse depth map with OpenCV morphology (inverted-depth dilation / closing / hole
    fill / median + bilateral smoothing, in the spirit of IP-Basic, Ku et al. 2018).

    Dilating inverted depth (max_depth − z) makes nearer surfaces win at boundaries.  Pixels above the highest
    lidar return in each column stay 0 unless ``fill_top`` (the sky has no depth).  ``[H, W]`` → ``[H, W]``.
    """
    d = sparse.astype(np.float32).copy()
    valid = d > 0.1
    inv = np.where(valid, max_depth - d, 0).astype(np.float32)
    diamond = np.array([[0, 0, 1, 0, 0], [0, 1, 1, 1, 0], [1, 1, 1, 1, 1], [0, 1, 1, 1, 0], [0, 0, 1, 0, 0]], np.uint8)
    inv = cv2.dilate(inv, diamond)
    inv = cv2.morphologyEx(inv, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    empty = inv < 0.1
    big = cv2.dilate(inv, np.ones((7, 7), np.uint8))
    inv[empty] = big[empty]
    empty = inv < 0.1
    bigger = cv2.dilate(inv, np.ones((15, 15), np.uint8))
    inv[empty] = bigger[empty]
    med = cv2.medianBlur(inv, 5)
    inv = np.where(inv > 0.1, med, inv)
    blur = cv2.bilateralFilter(inv, 5, 1.5, 2.0)
    inv = np.where(inv > 0.1, blur, inv)
    out = np.where(inv > 0.1, max_depth - inv, 0).astype(np.float32)
    if not fill_top and valid.any():
        rows = np.where(valid.any(0), valid.argmax(0), d.shape[0]).astype(np.float32)  # first return per column
        rows = cv2.erode(rows[None, :], np.ones((1, 31), np.uint8))[0]  # columns between returns: neighbours' top
        rr = np.arange(d.shape[0])[:, None]
        out[rr < rows[None, :]] = 0
    return out


class LidarDepth:
    """Depth of camera 2 from the velodyne scan of the same frame (sequence must have velodyne + calib).

    ``depth(frame)`` returns the sparse projection (name ``lidar``) or, with ``dense=True``, its completion
    (name ``lidar_dense``) for initialising splats everywhere the lidar sees.
    """

    def __init__(self, seq, *, dense: bool = False, size: tuple | None = None):
        self.seq = seq
        self.dense = dense
        self.name = "lidar_dense" if dense else "lidar"
        self._size = size

    def _image_size(self, frame: int) -> tuple[int, int]:
        if self._size is None:
            img = cv2.imread(str(self.seq.image_path(frame, 2)), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise ValueError(f"{self.seq.image_path(frame, 2)}: cannot decode image")
            self._size = (img.shape[1], img.shape[0])
        return self._size

    def sparse(self, frame: int) -> np.ndarray:
        w, h = self._image_size(frame)
        c = self.seq.calib
        return project_lidar(self.seq.velodyne(frame), c.velo_to_cam2, c.K2, w, h)

    def depth(self, frame: int) -> DepthMap:
        t0 = time.perf_counter()
        d = self.sparse(frame)
        if self.dense:
            d = complete_depth(d)
        return DepthMap(depth=d, valid=d > 0, provider=self.name, dense=self.dense,
                        seconds=time.perf_counter() - t0)


def sgbm_disparity(left: np.ndarray, right: np.ndarray, *, num_disparities: int = 128, block: int = 5) -> np.ndarray:
    """Rectified pair (float [H, W, 3] in [0, 1] or uint8) → disparity ``[H, W] float32`` pixels (≤ 0 invalid),
    OpenCV StereoSGBM in 3-way mode."""
    def grey(x):
        x = np.asarray(x)
        if x.dtype != np.uint8:
            x = np.clip(x * 255 + 0.5, 0, 255).astype(np.uint8)
        return cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) if x.ndim == 3 else x

    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num_disparities, blockSize=block,
                                 P1=8 * block * block, P2=32 * block * block, disp12MaxDiff=1,
                                 uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    return sgbm.compute(grey(left), grey(right)).astype(np.float32) / 16.0


class StereoDepth:
    """Depth of camera 2 from the rectified stereo pair (image_02, image_03): z = fx · baseline / disparity."""

    name = "stereo_sgbm"

    def __init__(self, seq, *, num_disparities: int = 128, min_disparity: float = 1.0):
        self.seq = seq
        self.num_disparities = num_disparities
        self.min_disparity = float(min_disparity)

    def depth(self, frame: int) -> DepthMap:
        t0 = time.perf_counter()
        try:
            right_path = self.seq.image_path(frame, 3)
        except FileNotFoundError as exc:
            raise FileNotFoundError(f"stereo depth needs the right image (camera 3): {exc}") from None
        left = self.seq.image(frame, 2)
        right = self.seq.image(frame, 3)
        if left.shape != right.shape:
            raise ValueError(f"{right_path}: right image {right.shape} differs from the left {left.shape}")
        disp = sgbm_disparity(left, right, num_disparities=self.num_disparities)
        c = self.seq.calib
        fx, B = c.K2[0, 0], c.baseline_23
        valid = disp > self.min_disparity
        depth = np.where(valid, fx * B / np.maximum(disp, 1e-6), 0).astype(np.float32)
        return DepthMap(depth=depth, valid=valid, provider=self.name, seconds=time.perf_counter() - t0)


class ExactDepth:
    """Exact depth stored with a sequence (``depth_gt/SSSS/NNNNNN.png``, uint16 metres × 256): the synthetic
    generator's ground truth, replacing the lidar where present."""

    name = "depth_gt"

    def __init__(self, seq):
        self.seq = seq

    def depth(self, frame: int) -> DepthMap:
        from ..data.kitti import read_depth_png

        t0 = time.perf_counter()
        d = read_depth_png(self.seq.depth_gt_path(frame))
        return DepthMap(depth=d, valid=d > 0, provider=self.name, dense=True, seconds=time.perf_counter() - t0)
