"""Pixel-grid geometry shared by the cues and the lifting: unprojection, rigid (ego) flow, photometric warps."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["unproject_depth", "rigid_flow", "photometric_error", "sample_bilinear", "sample_nearest"]


def unproject_depth(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """z-depth ``[H, W]`` (m) → camera points ``[H, W, 3]`` at pixel centres (u + 0.5, v + 0.5)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    z = depth.astype(np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)


def rigid_flow(depth: np.ndarray, K: np.ndarray, next_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flow a static scene would have: pixels of frame t with depth, moved by the camera motion
    ``next_from_cam`` ``[4, 4]`` (cam_{t'} from cam_t), reprojected.  → flow ``[H, W, 2] float32``, valid
    ``[H, W] bool`` (depth > 0 and in front of the next camera)."""
    X = unproject_depth(depth, K)
    Y = X @ next_from_cam[:3, :3].T + next_from_cam[:3, 3]
    z = Y[..., 2]
    ok = (depth > 0) & (z > 1e-3)
    zs = np.where(ok, z, 1.0)
    u1 = K[0, 0] * Y[..., 0] / zs + K[0, 2]
    v1 = K[1, 1] * Y[..., 1] / zs + K[1, 2]
    h, w = depth.shape
    u0, v0 = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    flow = np.stack([u1 - u0, v1 - v0], -1).astype(np.float32)
    flow[~ok] = 0
    return flow, ok


def sample_bilinear(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Sample ``img`` ``[H, W, ...]`` at pixel-index coordinates ``xy`` ``[..., 2]`` (x = column), bilinear,
    zero outside."""
    x = np.ascontiguousarray(xy[..., 0], dtype=np.float32)
    y = np.ascontiguousarray(xy[..., 1], dtype=np.float32)
    flat = x.ndim == 1
    if flat:
        x, y = x[None], y[None]
    out = cv2.remap(np.ascontiguousarray(img, dtype=np.float32), x, y, cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out[0] if flat else out


def sample_nearest(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Nearest-pixel sample at pixel-index coordinates ``xy`` ``[N, 2]`` (must be inside the image)."""
    xi = np.clip(np.rint(xy[:, 0]).astype(np.int64), 0, img.shape[1] - 1)
    yi = np.clip(np.rint(xy[:, 1]).astype(np.int64), 0, img.shape[0] - 1)
    return img[yi, xi]


def photometric_error(img_t: np.ndarray, img_next: np.ndarray, depth_t: np.ndarray, K: np.ndarray,
                      next_from_cam: np.ndarray) -> float:
    """Mean |I_t(p) − I_{t'}(π(T·π⁻¹(p, D_t(p))))| over pixels with depth whose warp lands inside ``img_next``.

    The warp of frame t' into frame t with depth and pose; images float [H, W, 3] in [0, 1].
    """
    flow, ok = rigid_flow(depth_t, K, next_from_cam)
    h, w = depth_t.shape
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    tx, ty = gx + flow[..., 0], gy + flow[..., 1]
    ok &= (tx >= 0) & (tx <= w - 1) & (ty >= 0) & (ty <= h - 1)
    warped = cv2.remap(np.ascontiguousarray(img_next, dtype=np.float32), tx, ty, cv2.INTER_LINEAR)
    if not ok.any():
        raise ValueError("photometric_error: no pixel with depth lands inside the next image")
    return float(np.abs(warped - img_t)[ok].mean())
