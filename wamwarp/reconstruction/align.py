"""Direct photometric alignment of depth-lifted points to an image: the camera pose refinement and the object
pose initialisation of the reconstructor.

Points ``X [N, 3]`` (world, metres) lifted from one frame carry their colours ``c [N, 3]``; a rigid motion
``M = exp(ξ) · M0`` (ξ = (ρ, ω) ∈ se(3), metres and radians, applied about ``pivot``) moves them, the target
camera projects them, and ``ξ`` minimises the robust colour difference with the target image sampled
bilinearly there (Huber, δ = 0.05) — coarse to fine over Gaussian-blurred copies of both (σ = 2, 1, 0 px)
so the basin is a few pixels wide. Torch autograd through ``grid_sample``; Adam on ξ.

* camera refinement: the motion is that of the *scene* seen from the target camera (M applied to the world
  points = the inverse of the camera's correction, :func:`refine_camera`);
* object motion: the motion of the object's points between two frames (:func:`align_points`).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .. import se3

__all__ = ["align_points", "refine_camera", "HUBER_DELTA"]

HUBER_DELTA = 0.05
"""Colour residual (image units in [0, 1]) above which the alignment's loss grows linearly (occlusions)."""

_LEVELS = (2.0, 1.0, 0.0)


def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    return img if sigma <= 0 else cv2.GaussianBlur(img, (0, 0), sigma)


def align_points(points: np.ndarray, colours: np.ndarray, image: np.ndarray, camera, *,
                 init: np.ndarray | None = None, pivot: np.ndarray | None = None, iterations: int = 40,
                 lr_t: float = 0.01, lr_r: float = 0.002, source_image: np.ndarray | None = None,
                 source_uv: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """The rigid world motion ``M [4, 4]`` (float64) that best carries ``points [N, 3]`` with ``colours [N, 3]``
    into ``image [H, W, 3]`` seen by ``camera``, starting from ``init`` (identity), rotating about ``pivot``
    (the points' median). ``iterations`` Adam steps per pyramid level, step sizes ``lr_t`` m / ``lr_r`` rad.

    With ``source_image`` and ``source_uv [N, 2]`` (where the points were seen) the colours are re-sampled
    from the equally blurred source at every level. Returns ``(M, info)`` with the mean robust loss before and
    after (``info["loss_init"]``, ``info["loss"]``) — a caller keeps ``M`` only when the loss went down."""
    X = torch.as_tensor(np.asarray(points, np.float64).reshape(-1, 3), dtype=torch.float32)
    M0 = torch.as_tensor(np.eye(4) if init is None else init, dtype=torch.float32)
    c = torch.as_tensor(np.median(points, 0) if pivot is None else pivot, dtype=torch.float32)
    X0 = X @ M0[:3, :3].T + M0[:3, 3] - c
    Rcw = torch.as_tensor(camera.cam_from_world[:3, :3], dtype=torch.float32)
    tcw = torch.as_tensor(camera.cam_from_world[:3, 3], dtype=torch.float32)
    W, H = camera.width, camera.height
    xi = torch.zeros(6, requires_grad=True)
    scale = torch.tensor([lr_t] * 3 + [lr_r] * 3)
    opt = torch.optim.Adam([xi], lr=1.0)
    info = {}

    def loss_at(img_t, col):
        T = se3.se3_exp(xi * scale)
        p = X0 @ T[:3, :3].T + T[:3, 3] + c
        q = p @ Rcw.T + tcw
        z = q[:, 2].clamp_min(1e-3)
        u = camera.fx * q[:, 0] / z + camera.cx
        v = camera.fy * q[:, 1] / z + camera.cy
        ok = (q[:, 2] > 0.1) & (u > 0.5) & (u < W - 0.5) & (v > 0.5) & (v < H - 0.5)
        grid = torch.stack([(u - 0.5) / (W - 1) * 2 - 1, (v - 0.5) / (H - 1) * 2 - 1], -1)[None, None]
        s = F.grid_sample(img_t, grid, mode="bilinear", align_corners=True)[0, :, 0].T  # [N, 3]
        r = F.huber_loss(s, col, reduction="none", delta=HUBER_DELTA).sum(1)
        return (r * ok).sum() / ok.sum().clamp_min(1)

    for level, sigma in enumerate(_LEVELS):
        img_t = torch.as_tensor(_blur(np.asarray(image, np.float32), sigma)).permute(2, 0, 1)[None]
        if source_image is not None and source_uv is not None:
            src = _blur(np.asarray(source_image, np.float32), sigma)
            uv = np.asarray(source_uv, np.float32) - 0.5
            col = torch.as_tensor(cv2.remap(src, uv[:, :1], uv[:, 1:], cv2.INTER_LINEAR)[:, 0])
        else:
            col = torch.as_tensor(np.asarray(colours, np.float32))
        if level == len(_LEVELS) - 1:
            with torch.no_grad():
                xi_now = xi.detach().clone()
                xi.zero_()
                info["loss_init"] = float(loss_at(img_t, col))
                xi.copy_(xi_now)
        for _ in range(int(iterations)):
            opt.zero_grad()
            loss = loss_at(img_t, col)
            loss.backward()
            opt.step()
    with torch.no_grad():
        info["loss"] = float(loss_at(img_t, col))
        T = se3.se3_exp(xi * scale).double().numpy()
    P = np.eye(4)
    P[:3, 3] = c.double().numpy()
    Pi = np.eye(4)
    Pi[:3, 3] = -c.double().numpy()
    return P @ T @ Pi @ M0.double().numpy(), info


def refine_camera(points: np.ndarray, colours: np.ndarray, image: np.ndarray, camera, **kw):
    """Refined ``world_from_cam [4, 4]`` of ``camera`` aligning ``points``/``colours`` (world) to ``image``:
    the scene motion ``M`` found by :func:`align_points` is the inverse of the camera's correction,
    ``world_from_cam' = M⁻¹ · world_from_cam``. Returns ``(world_from_cam', info)``."""
    M, info = align_points(points, colours, image, camera, pivot=camera.world_from_cam[:3, 3], **kw)
    return np.linalg.inv(M) @ camera.world_from_cam, info
