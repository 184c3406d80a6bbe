"""Per-frame corrections fitted with the Gaussians: the camera pose and the exposure of each observed frame.

* **Camera**: ``world_from_cam(t) = base(t) · Exp(δ_t ⊙ s)`` with a 6-vector ``δ_t`` (translation first, then
  rotation) scaled by ``s = (lr_t, lr_t, lr_t, lr_r, lr_r, lr_r)`` so that Adam at lr 1 steps each component by
  about its rate (metres, radians per iteration). The rasterizer gives the pose gradient (``render(...,
  world_from_cam=...)``). The poses of the ICP / SLAM / odometry providers drift by centimetres between frames,
  which a static bank shared by every frame cannot absorb: the frames at the ends of a range, seen by fewer
  neighbours, pay the most.
* **Exposure**: ``rgb' = rgb · exp(g_t) + b_t`` per colour channel (KITTI's cameras adjust their exposure frame to
  frame), identity at start.

The first frame is the gauge: it gets neither (its pose and colours are the reference the others are corrected
against). Everything here is a plain tensor with its own Adam, checkpointed through :meth:`state_tensors`.
"""

from __future__ import annotations

import numpy as np
import torch

from .. import se3

__all__ = ["FrameAdjustments"]


class FrameAdjustments:
    """Per-frame camera-pose and exposure parameters with their optimiser.

    Args:
        camera: fit the camera pose of every frame but the first.
        exposure: fit a per-channel gain and bias of every frame but the first.
        lr_t, lr_r: camera steps (m, rad per iteration); lr_exposure: gain (log) and bias steps per iteration.
    """

    def __init__(self, *, camera: bool, exposure: bool, lr_t: float = 1e-3, lr_r: float = 2e-4,
                 lr_exposure: float = 5e-3):
        self.camera, self.exposure = bool(camera), bool(exposure)
        self.scale = torch.tensor([lr_t] * 3 + [lr_r] * 3, dtype=torch.float32)
        self.lr_exposure = float(lr_exposure)
        self.gauge: int | None = None
        self.delta: dict[int, torch.Tensor] = {}  # frame -> [6] camera correction (scaled units)
        self.colour: dict[int, torch.Tensor] = {}  # frame -> [6] (log gain rgb, bias rgb)
        self._adam: dict[int, torch.optim.Adam] = {}

    @property
    def active(self) -> bool:
        return self.camera or self.exposure

    def add_frame(self, t: int) -> None:
        """Give frame ``t`` its parameters (the first frame added becomes the gauge and gets none)."""
        t = int(t)
        if not self.active:
            return
        if self.gauge is None:
            self.gauge = t
            return
        if t == self.gauge or t in self._adam:
            return
        params = []
        if self.camera:
            self.delta[t] = torch.zeros(6, dtype=torch.float32, requires_grad=True)
            params.append({"params": [self.delta[t]], "lr": 1.0})
        if self.exposure:
            self.colour[t] = torch.zeros(6, dtype=torch.float32, requires_grad=True)
            params.append({"params": [self.colour[t]], "lr": self.lr_exposure})
        self._adam[t] = torch.optim.Adam(params, eps=1e-15)

    # ------------------------------------------------------------------ applying
    def pose_tensor(self, t: int, base: np.ndarray) -> torch.Tensor | None:
        """world_from_cam ``[4, 4]`` of frame ``t`` as a differentiable torch tensor, or ``None`` without a
        correction (the base pose then renders as it is)."""
        d = self.delta.get(int(t))
        if d is None:
            return None
        return torch.as_tensor(base, dtype=torch.float32) @ se3.se3_exp(d * self.scale)

    def pose(self, t: int, base: np.ndarray) -> np.ndarray:
        """The corrected world_from_cam ``[4, 4]`` (float64 numpy, no gradient)."""
        d = self.delta.get(int(t))
        if d is None:
            return np.asarray(base, np.float64)
        with torch.no_grad():
            corr = se3.se3_exp((d * self.scale).double()).numpy()
        return np.asarray(base, np.float64) @ corr

    def apply_exposure(self, t: int, rgb: torch.Tensor) -> torch.Tensor:
        """``rgb [H, W, 3]`` as frame ``t``'s camera recorded it (identity without an exposure correction)."""
        c = self.colour.get(int(t))
        if c is None:
            return rgb
        return rgb * torch.exp(c[:3]) + c[3:]

    def exposure_of(self, t: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Frame ``t``'s fitted ``(gain [3], bias [3])`` (float64), or ``None`` where it has none."""
        c = self.colour.get(int(t))
        if c is None:
            return None
        c = c.detach().double().numpy()
        return np.exp(c[:3]), c[3:].copy()

    # ------------------------------------------------------------------ fitting
    def zero_grad(self, t: int) -> None:
        opt = self._adam.get(int(t))
        if opt is not None:
            opt.zero_grad(set_to_none=True)

    def step(self, t: int) -> None:
        """One Adam step of frame ``t``'s parameters (only that frame's loss touched them)."""
        opt = self._adam.get(int(t))
        if opt is not None:
            opt.step()

    def summary(self) -> dict:
        """Per frame: the camera correction's translation (m) and rotation (rad) norms and the exposure gains."""
        out = {}
        for t in sorted(set(self.delta) | set(self.colour)):
            row = {}
            if t in self.delta:
                x = (self.delta[t].detach() * self.scale).numpy()
                row["camera_m"] = float(np.linalg.norm(x[:3]))
                row["camera_rad"] = float(np.linalg.norm(x[3:]))
            if t in self.colour:
                c = self.colour[t].detach().numpy()
                row["gain"] = np.exp(c[:3]).round(4).tolist()
                row["bias"] = c[3:].round(4).tolist()
            out[str(t)] = row
        return out

    # ------------------------------------------------------------------ checkpoints
    def state_tensors(self) -> tuple[dict, dict]:
        """``(tensors, doc)`` for safetensors + JSON; the optimiser's moments restart on load (as the object poses')."""
        tensors = {f"cam_{t}": d.detach().contiguous() for t, d in self.delta.items()}
        tensors.update({f"exp_{t}": c.detach().contiguous() for t, c in self.colour.items()})
        return tensors, {"gauge": self.gauge, "frames": sorted(self._adam)}

    def load(self, tensors: dict, doc: dict) -> None:
        self.gauge = doc.get("gauge")
        self.delta, self.colour, self._adam = {}, {}, {}
        for t in doc.get("frames", []):
            self.add_frame(int(t))
            if f"cam_{t}" in tensors and self.camera:
                with torch.no_grad():
                    self.delta[int(t)].copy_(tensors[f"cam_{t}"])
            if f"exp_{t}" in tensors and self.exposure:
                with torch.no_grad():
                    self.colour[int(t)].copy_(tensors[f"exp_{t}"])
