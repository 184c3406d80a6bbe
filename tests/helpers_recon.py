"""A tiny ray-cast driving scene written in the ``wamwarp synth`` layout (exact depth, instances, poses), for
the reconstruction tests: a textured back wall with sky above it, a textured ground, and one box face (track 7)
that crosses the view in frames 1–2 only, while the camera drives forward."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

W, H, F = 64, 40, 4
K = np.array([[48.0, 0.0, 32.0], [0.0, 48.0, 18.0], [0.0, 0.0, 1.0]])
OBJECT_FRAMES = (1, 2)
TRACK = 7


def _object_x(t: int) -> float:
    """Left edge of the moving box face (world x, metres): far left at 0, in view at 1–2, gone at 3."""
    return {0: -30.0, 1: -2.5, 2: -0.5, 3: 30.0}[t]


def render_frame(t: int):
    """rgb [H, W, 3] float, depth [H, W] (0 = sky), instance [H, W] (−1 / TRACK) of frame t."""
    cz = 0.5 * t
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    dx, dy = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    depth = np.zeros((H, W))
    rgb = np.zeros((H, W, 3))
    inst = np.full((H, W), -1, np.int32)
    rgb[:] = (0.55, 0.7, 0.9)  # sky
    # back wall z = 14 (world) for y > -2.5
    zw = 14.0 - cz
    x, y = dx * zw, dy * zw
    m = y > -2.5
    depth[m] = zw
    rgb[m] = np.stack([0.5 + 0.3 * np.sin(1.3 * x), 0.4 + 0.2 * np.cos(0.9 * y), 0.3 + 0.2 * np.sin(0.7 * (x + y))],
                      -1)[m]
    # ground y = 1.5
    with np.errstate(divide="ignore"):
        zg = np.where(dy > 1e-3, 1.5 / np.maximum(dy, 1e-3), np.inf)
    m = (zg < depth) | ((depth == 0) & np.isfinite(zg))
    m &= np.isfinite(zg)
    xg, wz = dx * zg, zg + cz
    xg, wz = np.where(np.isfinite(zg), xg, 0), np.where(np.isfinite(zg), wz, 0)
    tex = np.stack([0.35 + 0.15 * np.sin(2.0 * xg), 0.35 + 0.15 * np.sin(1.5 * wz), 0.3 + 0.1 * np.cos(xg + wz)], -1)
    depth[m] = zg[m]
    rgb[m] = tex[m]
    # moving box face at world z = 6, x ∈ [x0, x0 + 2], y ∈ [-0.5, 1.5]
    zo = 6.0 - cz
    xo, yo = dx * zo, dy * zo
    x0 = _object_x(t)
    m = (xo >= x0) & (xo <= x0 + 2.0) & (yo >= -0.5) & (yo <= 1.5) & ((depth == 0) | (zo < depth))
    depth[m] = zo
    rgb[m] = np.stack([0.8 + 0.1 * np.sin(4 * (xo - x0)), 0.2 + 0.1 * np.cos(5 * yo), 0.15 + 0 * xo], -1)[m]
    inst[m] = TRACK
    return np.clip(rgb, 0, 1), depth, inst


def write_scene(root: Path) -> Path:
    """Write the scene as sequence 0000 under ``root/training`` and return ``root``."""
    from wamwarp.data.kitti import encode_rle

    tr = Path(root) / "training"
    for d in ("image_02/0000", "depth_gt/0000", "flow_gt/0000", "calib", "poses", "instances_txt", "synth_meta"):
        (tr / d).mkdir(parents=True, exist_ok=True)
    mots, poses = [], []
    for t in range(F):
        rgb, depth, inst = render_frame(t)
        cv2.imwrite(str(tr / f"image_02/0000/{t:06d}.png"), (np.round(rgb * 255)).astype(np.uint8)[..., ::-1])
        cv2.imwrite(str(tr / f"depth_gt/0000/{t:06d}.png"), np.round(depth * 256).astype(np.uint16))
        if t < F - 1:  # flow unknown here (valid = 0): the reconstructor must cope without correspondences
            cv2.imwrite(str(tr / f"flow_gt/0000/{t:06d}.png"), (np.full((H, W, 3), 32768) * [0, 1, 1]).astype(np.uint16))
        if (inst == TRACK).any():
            mots.append(f"{t} {1000 + TRACK} 1 {H} {W} {encode_rle(inst == TRACK)}")
        P = np.eye(4)
        P[2, 3] = 0.5 * t
        poses.append(" ".join(f"{x:.9e}" for x in P[:3].reshape(-1)))
    (tr / "instances_txt/0000.txt").write_text("".join(r + "\n" for r in mots))
    (tr / "poses/0000.txt").write_text("".join(r + "\n" for r in poses))
    Pm = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    Pr = K @ np.hstack([np.eye(3), np.array([[-0.54], [0.0], [0.0]])])
    fmt = lambda M: " ".join(f"{x:.12e}" for x in M.reshape(-1))  # noqa: E731
    (tr / "calib/0000.txt").write_text(f"P0: {fmt(Pm)}\nP1: {fmt(Pr)}\nP2: {fmt(Pm)}\nP3: {fmt(Pr)}\n"
                                       f"R_rect: {fmt(np.eye(3))}\n")
    (tr / "synth_meta/0000.json").write_text(json.dumps({"generator": "tests/helpers_recon.py"}))
    return Path(root)
