"""Scores of one predicted frame and their summary over prediction points.

Per prediction: PSNR, SSIM, LPIPS over the image; dyn-PSNR and dyn-LPIPS inside the mask of the objects moving
at the target frame. dyn-PSNR is the PSNR of the masked pixels; dyn-LPIPS is LPIPS on the mask's bounding box
(grown to at least 32×32, LPIPS's minimum) with the prediction's pixels outside the mask replaced by the
target's, so only the masked pixels can differ. A metric that cannot be computed is ``None`` (LPIPS without
weights, dyn-* without moving pixels), never a stand-in number.
"""

from __future__ import annotations

import math

import numpy as np

from ..metrics import psnr, ssim

__all__ = ["score_prediction", "summarise", "mask_box", "METRICS"]

METRICS = ("psnr", "ssim", "lpips", "dyn_psnr", "dyn_lpips")
_MIN_LPIPS_SIDE = 32


def mask_box(mask: np.ndarray, min_side: int = _MIN_LPIPS_SIDE) -> tuple[slice, slice] | None:
    """Row and column slices of the bounding box of ``mask [H, W]``, grown (centred, clipped to the image) to at
    least ``min_side`` on each side; ``None`` for an empty mask."""
    ys, xs = np.nonzero(mask)
    if len(ys) == 0:
        return None
    H, W = mask.shape

    def grow(lo, hi, n):  # inclusive pixel range lo..hi → a slice of at least min(min_side, n) pixels
        size = int(hi) - int(lo) + 1
        side = max(size, min(min_side, n))
        start = min(max(int(lo) - (side - size) // 2, 0), n - side)
        return slice(start, start + side)

    return grow(ys.min(), ys.max(), H), grow(xs.min(), xs.max(), W)


def score_prediction(pred: np.ndarray, target: np.ndarray, moving: np.ndarray | None, lpips_fn=None) -> dict:
    """Scores of one prediction (module docstring). ``lpips_fn(pred, target) -> float`` or ``None``.

    ``pred``/``target`` ``[H, W, 3]`` in [0, 1] (``pred`` is clamped first); ``moving`` ``[H, W] bool`` or None.
    """
    pred = np.clip(np.asarray(pred, np.float32), 0.0, 1.0)
    target = np.asarray(target, np.float32)
    out = {"psnr": psnr(pred, target), "ssim": ssim(pred, target),
           "lpips": None if lpips_fn is None else float(lpips_fn(pred, target)),
           "dyn_psnr": None, "dyn_lpips": None, "moving_pixels": 0}
    if moving is not None and moving.any():
        out["moving_pixels"] = int(moving.sum())
        out["dyn_psnr"] = psnr(pred, target, mask=moving)
        if lpips_fn is not None:
            rows, cols = mask_box(moving)
            composite = np.where(moving[..., None], pred, target)
            out["dyn_lpips"] = float(lpips_fn(composite[rows, cols], target[rows, cols]))
    return out


def _finite(values) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def summarise(records: list[dict], horizons, methods) -> dict:
    """Mean ± std over prediction points: ``{str(h): {method: {metric: {"mean", "std", "n"}}}}`` plus the ego
    and object position errors (m) of the methods that move actors. ``records`` are the per-point records of
    :func:`wamwarp.evaluation.future.evaluate_point`."""
    out = {}
    keys = METRICS + ("ego_position_error_m", "object_center_error_m")
    for h in horizons:
        per_method = {}
        for m in methods:
            rows = [r["horizons"][str(h)]["methods"][m] for r in records if str(h) in r["horizons"]]
            stats = {}
            for k in keys:
                vals = _finite(row.get(k) for row in rows)
                stats[k] = ({"mean": float(np.mean(vals)), "std": float(np.std(vals)), "n": len(vals)} if vals
                            else {"mean": None, "std": None, "n": 0})
            per_method[m] = stats
        out[str(h)] = per_method
    return out
