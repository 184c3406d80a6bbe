"""The prediction pipeline: state at t → π for every actor and the ego → W → render at the given and the
predicted camera, and the baselines that see the same prefix.

Methods (every one renders at the *given* future camera unless named otherwise):

* ``wamwarp`` — π's actions, stepped by ``Engine()`` (its default world model: the W shipped in
  ``wamwarp/assets/world_model/``, rigid transport without one; :attr:`FuturePipeline.world_model` reports which);
* ``wamwarp_predicted_camera`` — the same state rendered at the camera π predicts for the ego;
* ``wamwarp_rigid`` — π's actions, ``Engine(world_model=None)`` (rigid transport);
* ``constant_velocity`` — constant-velocity actions for every actor (the policy's prior with a zero residual),
  rigid transport;
* ``static_only`` — the static bank alone (objects dropped);
* ``copy_last_frame`` — the last observed image.

Uncovered pixels (alpha < 1) show the state's background colour (``underlay="none"``) or the last observed
frame reprojected with its depth into the target camera (``underlay="last-frame"``); the choice is recorded.
Renders are clamped to [0, 1] before anything scores them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..engine import Engine
from ..scene import EGO, SceneState

__all__ = ["METHODS", "UNDERLAYS", "FuturePipeline", "MethodOutput", "reproject_frame"]

METHODS = ("wamwarp", "wamwarp_predicted_camera", "wamwarp_rigid", "constant_velocity", "static_only",
           "copy_last_frame")
UNDERLAYS = ("none", "last-frame")


@dataclass
class MethodOutput:
    """One method's prediction of frame t + h: image ``[H, W, 3]`` in [0, 1]; the predicted ego pose and object
    centres (``None`` / ``{}`` for image-space baselines); the render's camera ("given" or "predicted")."""

    image: np.ndarray
    ego_pose: np.ndarray | None = None
    object_centers: dict = field(default_factory=dict)
    camera: str = "given"


def reproject_frame(image: np.ndarray, depth: np.ndarray, K: np.ndarray, src_pose: np.ndarray,
                    dst_pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward-warp an observed frame into another camera with its depth (nearest surface wins).

    Args: image ``[H, W, 3]``; depth ``[H, W]`` metres (0 = unknown); K ``[3, 3]``; poses world_from_cam
    ``[4, 4]`` of the source and the target. Returns the warped image ``[H, W, 3]`` and its coverage
    ``[H, W] bool`` (holes closed by one 3×3 dilation pass so the point splat leaves no pinholes).
    """
    import cv2

    H, W = depth.shape
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    pc = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0] * z, (v + 0.5 - K[1, 2]) / K[1, 1] * z, z], -1)
    T = np.linalg.inv(dst_pose) @ src_pose
    q = pc @ T[:3, :3].T + T[:3, 3]
    ok = q[:, 2] > 0.1
    q, cols = q[ok], image[v[ok], u[ok]]
    x = np.floor(K[0, 0] * q[:, 0] / q[:, 2] + K[0, 2]).astype(np.int64)
    y = np.floor(K[1, 1] * q[:, 1] / q[:, 2] + K[1, 2]).astype(np.int64)
    inside = (x >= 0) & (x < W) & (y >= 0) & (y < H)
    x, y, zq, cols = x[inside], y[inside], q[inside, 2], cols[inside]
    order = np.argsort(-zq)  # far first: the nearest surface is written last
    out = np.zeros((H, W, 3), np.float32)
    zbuf = np.zeros((H, W), np.float32)
    out[y[order], x[order]] = cols[order]
    zbuf[y[order], x[order]] = zq[order]
    covered = zbuf > 0
    # close single-pixel holes: fill from the 3×3 neighbourhood where uncovered
    grown = cv2.dilate(out, np.ones((3, 3), np.uint8))
    grown_cov = cv2.dilate(covered.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    fill = ~covered & grown_cov
    out[fill] = grown[fill]
    return out, covered | fill


class FuturePipeline:
    """π → W → render, with the baselines (module docstring).

    Args:
        policy_model: a :class:`~wamwarp.models.policy.PolicyModel` (π).
        engine: the engine for ``wamwarp`` (default ``Engine()``: the engine's default world model).
        underlay: ``"none"`` or ``"last-frame"``.
    """

    def __init__(self, policy_model, *, engine: Engine | None = None, underlay: str = "none"):
        from ..models.policy import PolicyModel, state_policy

        if underlay not in UNDERLAYS:
            raise ValueError(f"underlay: expected one of {UNDERLAYS}, got {underlay!r}")
        self.policy = state_policy(policy_model.eval())
        self.cv_policy = state_policy(PolicyModel(policy_model.config).eval())  # zero residual = the CV prior
        self.engine = engine if engine is not None else Engine()
        self.rigid_engine = Engine(world_model=None)
        self.underlay = underlay
        self.timings: dict[str, float] = {}

    @property
    def world_model(self) -> str:
        wm = self.engine.world_model
        if wm is None:
            return "rigid transport (no world model)"
        n = sum(p.numel() for p in wm.parameters()) if hasattr(wm, "parameters") else None
        return type(wm).__name__ + (f" ({n} parameters)" if n else "")

    def _timed(self, key: str, fn, *args):
        t0 = time.perf_counter()
        out = fn(*args)
        self.timings[key] = self.timings.get(key, 0.0) + time.perf_counter() - t0
        return out

    def render(self, state: SceneState, gaussians, pose: np.ndarray, underlay_src=None) -> np.ndarray:
        """Render ``gaussians`` at ``pose`` with the state's camera; ``underlay_src = (image, depth, pose)`` of the
        last observed frame fills uncovered pixels when the underlay is ``last-frame``. → ``[H, W, 3]`` in [0, 1]."""
        from ..rendering import render

        bg = np.asarray(state.meta.get("background", (0.0, 0.0, 0.0)), np.float32)
        use_underlay = self.underlay == "last-frame" and underlay_src is not None
        t0 = time.perf_counter()
        r = render(gaussians, state.camera.with_pose(pose),
                   background=torch.zeros(3) if use_underlay else torch.from_numpy(bg))
        rgb = r.rgb.detach().cpu().numpy()
        self.timings["render"] = self.timings.get("render", 0.0) + time.perf_counter() - t0
        if use_underlay:
            img, depth, src_pose = underlay_src
            under, covered = reproject_frame(img, depth, state.camera.K, src_pose, pose)
            under[~covered] = bg
            rgb = rgb + (1.0 - r.alpha.detach().cpu().numpy())[..., None] * under
        return np.clip(rgb, 0.0, 1.0).astype(np.float32)

    def predict_state(self, state: SceneState, h: int, *, method: str = "wamwarp") -> SceneState:
        """s_{t+h} for ``wamwarp`` (π, W), ``wamwarp_rigid`` (π, rigid) or ``constant_velocity`` (CV, rigid)."""
        if method == "constant_velocity":
            actions = self._timed("policy", self.cv_policy, state, h)
            return self._timed("engine_step", self.rigid_engine.step, state, actions, h)
        actions = self._timed("policy", self.policy, state, h)
        engine = self.engine if method == "wamwarp" else self.rigid_engine
        return self._timed("engine_step", engine.step, state, actions, h)

    def predict(self, state: SceneState, h: int, given_pose: np.ndarray, last_image: np.ndarray,
                last_depth: np.ndarray | None = None) -> dict[str, MethodOutput]:
        """Every method's prediction of frame ``state.frame + h`` (``METHODS`` order)."""
        under = None if last_depth is None else (last_image, last_depth, state.world_from_cam)
        out: dict[str, MethodOutput] = {}
        nxt = self.predict_state(state, h, method="wamwarp")
        out["wamwarp"] = MethodOutput(self.render(nxt, nxt.gaussians(), given_pose, under), nxt.world_from_cam,
                                      _centres(nxt))
        out["wamwarp_predicted_camera"] = MethodOutput(
            self.render(nxt, nxt.gaussians(), nxt.world_from_cam, under), nxt.world_from_cam, _centres(nxt),
            camera="predicted")
        if self.engine.world_model is None:  # W is rigid transport today: the same state, not recomputed
            out["wamwarp_rigid"] = MethodOutput(out["wamwarp"].image, nxt.world_from_cam, _centres(nxt))
        else:
            rig = self.predict_state(state, h, method="wamwarp_rigid")
            out["wamwarp_rigid"] = MethodOutput(self.render(rig, rig.gaussians(), given_pose, under),
                                                rig.world_from_cam, _centres(rig))
        cv = self.predict_state(state, h, method="constant_velocity")
        out["constant_velocity"] = MethodOutput(self.render(cv, cv.gaussians(), given_pose, under),
                                                cv.world_from_cam, _centres(cv))
        out["static_only"] = MethodOutput(self.render(state, state.static, given_pose, under))
        out["copy_last_frame"] = MethodOutput(np.clip(np.asarray(last_image, np.float32), 0, 1))
        return out


def _centres(state: SceneState) -> dict:
    return {int(oid): tr.centers[-1].copy() for oid, tr in state.trajectories.items() if oid != EGO}
