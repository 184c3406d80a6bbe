"""Photometric losses of the fit: differentiable SSIM (torch) and the 3DGS objective (1 − λ)·L1 + λ·(1 − SSIM).

SSIM uses the 11×11 Gaussian window (σ = 1.5) and constants C1 = 0.01², C2 = 0.03² of Wang et al. 2004 (and
:func:`wamwarp.metrics.ssim`), with "same" zero padding as in the 3DGS training code, so its gradient reaches
every pixel.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["ssim_torch", "photometric_loss", "SSIM_LAMBDA"]

SSIM_LAMBDA = 0.2
"""Weight of the D-SSIM term (3DGS)."""

_WINDOWS: dict = {}


def _window(size: int, sigma: float, dtype, device) -> torch.Tensor:
    key = (size, sigma, dtype, str(device))
    if key not in _WINDOWS:
        x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
        g = torch.exp(-(x ** 2) / (2 * sigma ** 2))
        g = (g / g.sum()).to(dtype=dtype, device=device)
        _WINDOWS[key] = (g.view(1, 1, 1, size).expand(3, 1, 1, size).contiguous(),
                         g.view(1, 1, size, 1).expand(3, 1, size, 1).contiguous())
    return _WINDOWS[key]


def ssim_torch(pred: torch.Tensor, target: torch.Tensor, *, window: int = 11, sigma: float = 1.5,
               c1: float = 0.01 ** 2, c2: float = 0.03 ** 2) -> torch.Tensor:
    """Mean SSIM of two ``[H, W, 3]`` images (differentiable in both), separable Gaussian window."""
    if pred.shape != target.shape or pred.dim() != 3 or pred.shape[-1] != 3:
        raise ValueError(f"pred/target: expected two [H, W, 3] images, got {list(pred.shape)} and {list(target.shape)}")
    gx, gy = _window(window, sigma, pred.dtype, pred.device)
    p = pred.permute(2, 0, 1)[None]
    t = target.permute(2, 0, 1)[None]
    r = window // 2

    def blur(z):
        return F.conv2d(F.conv2d(z, gx, padding=(0, r), groups=3), gy, padding=(r, 0), groups=3)

    mx, my = blur(p), blur(t)
    sxx = blur(p * p) - mx * mx
    syy = blur(t * t) - my * my
    sxy = blur(p * t) - mx * my
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return s.mean()


def photometric_loss(pred: torch.Tensor, target: torch.Tensor, *, ssim_lambda: float = SSIM_LAMBDA) -> torch.Tensor:
    """``(1 − λ)·mean|pred − target| + λ·(1 − SSIM)`` (3DGS, λ = 0.2)."""
    l1 = (pred - target).abs().mean()
    if ssim_lambda == 0:
        return l1
    return (1 - ssim_lambda) * l1 + ssim_lambda * (1 - ssim_torch(pred, target))
