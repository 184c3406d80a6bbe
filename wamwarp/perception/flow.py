"""Optical flow provider: OpenCV DIS, forward and backward, with a forward–backward consistency mask."""

from __future__ import annotations

import time

import cv2
import numpy as np

from .cues import FlowField

__all__ = ["DisFlow", "ExactFlow", "dis_flow", "consistency_mask", "warp_backward", "to_grey_u8"]

_PRESETS = {"ultrafast": 0, "fast": 1, "medium": 2}


def to_grey_u8(img: np.ndarray) -> np.ndarray:
    """Float ``[H, W, 3]`` in [0, 1] (or uint8, or grey) → uint8 ``[H, W]``."""
    x = np.asarray(img)
    if x.dtype != np.uint8:
        x = np.clip(x * 255 + 0.5, 0, 255).astype(np.uint8)
    return cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) if x.ndim == 3 else x


def dis_flow(img0: np.ndarray, img1: np.ndarray, *, preset: str = "medium") -> np.ndarray:
    """Dense flow 0→1 ``[H, W, 2] float32`` (pixel p of img0 is at p + flow in img1) with OpenCV DIS."""
    if preset not in _PRESETS:
        raise ValueError(f"preset: one of {sorted(_PRESETS)}, got {preset!r}")
    dis = cv2.DISOpticalFlow_create(_PRESETS[preset])
    return dis.calc(to_grey_u8(img0), to_grey_u8(img1), None)


def warp_backward(img: np.ndarray, flow: np.ndarray, *, border=cv2.BORDER_CONSTANT) -> np.ndarray:
    """Sample ``img`` (``[H, W, ...]``) at p + flow[p]: brings frame t' into frame t's pixel grid (bilinear)."""
    h, w = flow.shape[:2]
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(np.ascontiguousarray(img, dtype=np.float32), gx + flow[..., 0], gy + flow[..., 1],
                     cv2.INTER_LINEAR, borderMode=border)


def consistency_mask(forward: np.ndarray, backward: np.ndarray, *, alpha: float = 0.01, beta: float = 0.5) -> np.ndarray:
    """``[H, W] bool``: forward–backward consistent pixels whose target lies in the image.

    Consistent when |f(p) + b(p + f(p))|² < alpha·(|f|² + |b(p+f)|²) + beta (Sundaram et al. 2010).
    """
    h, w = forward.shape[:2]
    b = warp_backward(backward, forward)
    s = forward + b
    lhs = (s ** 2).sum(-1)
    rhs = alpha * ((forward ** 2).sum(-1) + (b ** 2).sum(-1)) + beta
    gx, gy = np.meshgrid(np.arange(w), np.arange(h))
    tx, ty = gx + forward[..., 0], gy + forward[..., 1]
    inside = (tx >= 0) & (tx <= w - 1) & (ty >= 0) & (ty <= h - 1)
    return (lhs < rhs) & inside


class DisFlow:
    """Flow between two frames of a sequence (camera 2): DIS forward and backward + consistency mask."""

    def __init__(self, seq, *, preset: str = "medium", cam: int = 2):
        self.seq = seq
        self.preset = preset
        self.cam = cam
        self.name = f"dis_{preset}"

    def flow(self, frame: int, frame_next: int) -> FlowField:
        a, b = self.seq.image(frame, self.cam), self.seq.image(frame_next, self.cam)
        if a.shape != b.shape:
            raise ValueError(f"flow: frames {frame} and {frame_next} differ in size ({a.shape} vs {b.shape})")
        t0 = time.perf_counter()
        fwd = dis_flow(a, b, preset=self.preset)
        bwd = dis_flow(b, a, preset=self.preset)
        valid = consistency_mask(fwd, bwd)
        return FlowField(flow=fwd, valid=valid, provider=self.name, t=frame, t_next=frame_next, backward=bwd,
                         seconds=time.perf_counter() - t0)


class ExactFlow:
    """Exact forward flow stored with a sequence (``flow_gt/SSSS/NNNNNN.png`` for n → n+1, KITTI flow png with
    the occlusion mask as ``valid``): the synthetic generator's ground truth.  Only consecutive frames."""

    name = "flow_gt"

    def __init__(self, seq):
        self.seq = seq

    def flow(self, frame: int, frame_next: int) -> FlowField:
        from ..data.kitti import read_flow_png

        if frame_next != frame + 1:
            raise ValueError(f"exact flow is stored for consecutive frames only, asked {frame}→{frame_next}")
        t0 = time.perf_counter()
        f, valid = read_flow_png(self.seq.flow_gt_path(frame))
        return FlowField(flow=f, valid=valid, provider=self.name, t=frame, t_next=frame_next,
                         seconds=time.perf_counter() - t0)
