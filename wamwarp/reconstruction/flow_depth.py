"""Depth where the depth cue has none, triangulated from optical flow and the ego motion.

The Velodyne sees nothing above ~2° of elevation, so the tops of trees, bridges, poles and trucks have no depth
at 621×188. Lifted at the far-field depth (300 m) they move with the wrong parallax: the frames of a range
disagree about where they are, and the frames at the ends of the range, seen by the fewest neighbours, render
them worst. With the camera poses known, a flow match ``p → p + f(p)`` between two frames gives the depth of ``p``
by triangulating the two viewing rays (closest points of the two lines); the sky and anything too far for the
baseline show too little parallax and stay far field.
"""

from __future__ import annotations

import numpy as np

__all__ = ["triangulate_flow_depth"]


def _rays(cam, uv: np.ndarray) -> np.ndarray:
    """World directions ``[N, 3]`` of pixels ``uv [N, 2]`` of ``cam``, scaled so that their camera z is 1 (a ray
    parameter is then the camera depth)."""
    return cam.unproject(uv, np.ones(len(uv))) - cam.world_from_cam[:3, 3]


def triangulate_flow_depth(flow: np.ndarray, valid: np.ndarray, cam, cam_other, *, min_parallax_deg: float = 0.5,
                           max_depth: float = 200.0, max_residual: float = 0.02) -> np.ndarray:
    """Depth of every pixel of frame a from its flow into frame b.

    Args:
        flow: ``[H, W, 2]`` pixels, pixel p of frame a lands at p + flow[p] in frame b.
        valid: ``[H, W] bool`` pixels to triangulate (e.g. forward–backward consistent and without depth).
        cam, cam_other: the :class:`~wamwarp.camera.Camera` of frames a and b (intrinsics and world_from_cam).
        min_parallax_deg: rays closer in angle than this are left out (sky, far field, a too-short baseline).
        max_depth: depths beyond this (m) are left out.
        max_residual: the two rays' closest distance over the depth (a relative miss) above which a match is
            inconsistent with a static point (a mover, a bad match) and left out.

    Returns: ``[H, W] float32`` camera-z depth of frame a in metres, 0 where left out.
    """
    H, W = valid.shape
    if flow.shape != (H, W, 2):
        raise ValueError(f"flow: expected [{H}, {W}, 2], got {list(flow.shape)}")
    out = np.zeros((H, W), np.float32)
    vs, us = np.nonzero(valid)
    if len(vs) == 0:
        return out
    uv_a = np.stack([us + 0.5, vs + 0.5], -1).astype(np.float64)
    uv_b = uv_a + flow[vs, us].astype(np.float64)
    a, b = _rays(cam, uv_a), _rays(cam_other, uv_b)
    w0 = cam.world_from_cam[:3, 3] - cam_other.world_from_cam[:3, 3]
    A, B, C = (a * a).sum(1), (a * b).sum(1), (b * b).sum(1)
    D, E = a @ w0, b @ w0
    denom = A * C - B * B
    with np.errstate(divide="ignore", invalid="ignore"):
        za = (B * E - C * D) / denom  # closest point parameters of the two lines (camera depths)
        zb = (A * E - B * D) / denom
        cos = np.clip(B / np.sqrt(A * C), -1.0, 1.0)
        miss = np.linalg.norm(w0 + za[:, None] * a - zb[:, None] * b, axis=1)
    parallax = np.degrees(np.arccos(cos))
    ok = np.isfinite(za) & np.isfinite(zb) & np.isfinite(miss) & (denom > 1e-12)
    ok &= (za > 0) & (zb > 0) & (za <= max_depth) & (parallax >= min_parallax_deg)
    ok &= miss <= max_residual * np.maximum(za, 1e-6) * np.sqrt(A)
    out[vs[ok], us[ok]] = za[ok]
    return out
