"""Image metrics: PSNR, SSIM (11×11 Gaussian window, σ = 1.5), and LPIPS from a user-supplied weights file.

Images are float ``[H, W, 3]`` in [0, 1] (numpy or torch). LPIPS backbones cannot be downloaded here: pass
``--lpips-weights FILE`` (see :class:`LPIPS`) or LPIPS is reported as absent, never silently approximated.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["psnr", "ssim", "LPIPS", "image_metrics"]


# Renders are float32 and may overshoot [0, 1] by rounding; anything beyond this is a caller's mistake.
_RANGE_TOL = 1e-4


def _as_image(x, name: str) -> torch.Tensor:
    """A float image ``[H, W, 3]`` with values in [0, 1] → float64 tensor; ValueError naming ``name`` otherwise
    (integer images such as uint8, 0–255 floats, empty images, NaN)."""
    t = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    if not t.dtype.is_floating_point:
        raise ValueError(f"{name}: expected a float image in [0, 1], got dtype {str(t.dtype).removeprefix('torch.')}"
                         " (divide 8-bit images by 255)")
    t = t.detach().to(torch.float64)
    if t.dim() != 3 or t.shape[-1] != 3:
        raise ValueError(f"{name}: expected an image of shape [H, W, 3], got {list(t.shape)}")
    if t.numel() == 0:
        raise ValueError(f"{name}: empty image {list(t.shape)}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name}: contains NaN or inf")
    lo, hi = float(t.min()), float(t.max())
    if lo < -_RANGE_TOL or hi > 1 + _RANGE_TOL:
        hint = " (looks like 0–255: divide by 255)" if hi > 2 else " (clamp renders to [0, 1] before scoring)"
        raise ValueError(f"{name}: values must lie in [0, 1], got {lo:.4g}…{hi:.4g}{hint}")
    return t


def psnr(pred, target, mask=None) -> float:
    """Peak signal-to-noise ratio in dB for images in [0, 1]; ``mask [H, W]`` restricts the pixels."""
    p, t = _as_image(pred, "pred"), _as_image(target, "target")
    if p.shape != t.shape:
        raise ValueError(f"pred/target: shapes differ {list(p.shape)} vs {list(t.shape)}")
    err = (p - t) ** 2
    if mask is not None:
        m = torch.as_tensor(np.asarray(mask)).bool()
        if m.shape != p.shape[:2]:
            raise ValueError(f"mask: expected shape {list(p.shape[:2])}, got {list(m.shape)}")
        if not m.any():
            raise ValueError("mask: selects no pixel")
        err = err[m]
    mse = float(err.mean())
    return float("inf") if mse == 0 else 10.0 * np.log10(1.0 / mse)


def _gaussian_taps(size: int = 11, sigma: float = 1.5) -> np.ndarray:
    x = np.arange(size, dtype=np.float64) - (size - 1) / 2
    g = np.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def ssim(pred, target, *, window: int = 11, sigma: float = 1.5, c1: float = 0.01**2, c2: float = 0.03**2) -> float:
    """Mean SSIM (Wang et al. 2004) with a Gaussian window, per channel, over the valid region (no padding).

    The window is separable, so the local moments are two 1-D passes (OpenCV ``sepFilter2D``, float64); the
    border rows/columns a full window does not fit are cropped, as in the reference implementation.
    """
    import cv2

    p, t = _as_image(pred, "pred").numpy(), _as_image(target, "target").numpy()
    if p.shape != t.shape:
        raise ValueError(f"pred/target: shapes differ {list(p.shape)} vs {list(t.shape)}")
    if min(p.shape[:2]) < window:
        raise ValueError(f"pred: image {list(p.shape[:2])} is smaller than the {window}×{window} SSIM window")
    g = _gaussian_taps(window, sigma)
    r = window // 2

    def blur(z):
        return cv2.sepFilter2D(z, cv2.CV_64F, g, g, borderType=cv2.BORDER_REFLECT)[r:-r, r:-r]

    mx, my = blur(p), blur(t)
    sxx = blur(p * p) - mx * mx
    syy = blur(t * t) - my * my
    sxy = blur(p * t) - mx * my
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return float(s.mean())


class LPIPS(torch.nn.Module):
    """LPIPS (Zhang et al. 2018) with the AlexNet backbone, weights from a local file.

    The file is a safetensors (or ``torch.save`` state dict, loaded with ``weights_only=True``) holding the
    AlexNet feature convolutions ``features.{0,3,6,8,10}.{weight,bias}`` (torchvision's layout) and the LPIPS
    linear heads ``lin{0..4}.model.1.weight`` (the reference implementation's layout). Nothing is downloaded;
    a missing or incomplete file raises with the expected keys.
    """

    _CONV = [(3, 64, 11, 4, 2), (64, 192, 5, 1, 2), (192, 384, 3, 1, 1), (384, 256, 3, 1, 1), (256, 256, 3, 1, 1)]
    _FEATURE_IDX = [0, 3, 6, 8, 10]

    def __init__(self, weights_path):
        super().__init__()
        path = Path(weights_path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: LPIPS weights file not found (AlexNet features + LPIPS linear heads; "
                                    "see wamwarp.metrics.LPIPS for the expected keys)")
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            sd = load_file(str(path))
        else:
            sd = torch.load(path, map_location="cpu", weights_only=True)
        self.convs = torch.nn.ModuleList([torch.nn.Conv2d(i, o, k, s, p) for i, o, k, s, p in self._CONV])
        self.lins = torch.nn.ModuleList([torch.nn.Conv2d(c[1], 1, 1, bias=False) for c in self._CONV])
        missing = []
        for conv, idx in zip(self.convs, self._FEATURE_IDX):
            for name in ("weight", "bias"):
                key = f"features.{idx}.{name}"
                if key not in sd:
                    missing.append(key)
                else:
                    getattr(conv, name).data.copy_(sd[key].float())
        for k, lin in enumerate(self.lins):
            key = f"lin{k}.model.1.weight"
            if key not in sd:
                missing.append(key)
            else:
                lin.weight.data.copy_(sd[key].float())
        if missing:
            raise ValueError(f"{path}: LPIPS weights file lacks {missing}")
        self.register_buffer("shift", torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1))
        self.eval()

    def _features(self, x):
        feats = []
        for k, conv in enumerate(self.convs):
            if k in (1, 2):
                x = F.max_pool2d(x, 3, 2)
            x = F.relu(conv(x))
            feats.append(x)
        return feats

    @torch.no_grad()
    def forward(self, pred, target) -> float:
        p = _as_image(pred, "pred").float().permute(2, 0, 1)[None] * 2 - 1
        t = _as_image(target, "target").float().permute(2, 0, 1)[None] * 2 - 1
        fp, ft = self._features((p - self.shift) / self.scale), self._features((t - self.shift) / self.scale)
        total = 0.0
        for a, b, lin in zip(fp, ft, self.lins):
            a = a / (a.norm(dim=1, keepdim=True) + 1e-10)
            b = b / (b.norm(dim=1, keepdim=True) + 1e-10)
            total += float(lin((a - b) ** 2).mean())
        return total


def image_metrics(pred, target, lpips: LPIPS | None = None) -> dict[str, float]:
    """``{"psnr": dB, "ssim": .., "lpips": .. or None}`` for one image pair."""
    return {"psnr": psnr(pred, target), "ssim": ssim(pred, target),
            "lpips": None if lpips is None else lpips(pred, target)}
