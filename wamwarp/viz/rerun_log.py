"""Rollouts to rerun ``.rrd`` recordings, written with the rerun SDK directly (not Newton's ViewerRerun).

Entity layout (all in the world frame = first camera frame, OpenCV axes; the view is set "right-down-forward")::

    world/static                 Ellipsoids3D   static bank (subsampled to ``max_splats``)
    world/objects/<id>           Ellipsoids3D   object splats of each object
    world/cameras/observed       Transform3D + Pinhole + Image   the camera at the observed frame
    world/cameras/given          Transform3D + Pinhole + Image   the true future camera (GT image)
    world/cameras/predicted      Transform3D + Pinhole + Image   the ego-predicted future camera (prediction)
    world/trajectories/<actor>/{past,predicted,true}   LineStrips3D
    images/{gt,<method>}         Image          the target and each method's prediction (wamwarp.evaluation)
    metrics/h<h>/<method>/<metric>    Scalars

Timelines: ``frame`` (the frame index shown) and ``horizon`` (h of the prediction being shown).
Quaternions are converted from the project's (w, x, y, z) to rerun's (x, y, z, w) in :func:`_xyzw`, the one
place this module does it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from ..gaussians import GaussianState, sh_dc_to_rgb
from ..se3 import wxyz_to_xyzw

__all__ = ["RolloutRecorder", "merge_recordings", "recording_entities", "rerun_executable"]


def _xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    q = np.asarray(q_wxyz, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True).clip(1e-12)
    return wxyz_to_xyzw(q).astype(np.float32)


class RolloutRecorder:
    """Writes one rollout recording. Use as a context manager or call :meth:`close`.

    The file is written next to its final path and renamed on :meth:`close`, so a crashed run never leaves
    a truncated ``.rrd`` under the final name.
    """

    def __init__(self, path, app_id: str = "wamwarp", *, max_splats: int = 60_000, seed: int = 0,
                 recording_id: str | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.tmp")
        # files that share a recording id are one recording in the viewer and merge into one (merge_recordings)
        self.rec = rr.RecordingStream(app_id, recording_id=recording_id)
        self.rec.save(str(self._tmp))
        self.max_splats = max_splats
        self._rng = np.random.default_rng(seed)
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)

    # ------------------------------------------------------------------ time
    def set_time(self, frame: int, horizon: int | None = None) -> None:
        self.rec.set_time("frame", sequence=int(frame))
        if horizon is not None:
            self.rec.set_time("horizon", sequence=int(horizon))

    # ------------------------------------------------------------------ geometry
    def log_gaussians(self, entity: str, g: GaussianState, *, static: bool = False, max_splats: int | None = None):
        """Gaussians as ellipsoids (half-sizes = 1σ scales, colour = SH DC, opacity as alpha)."""
        d = g.numpy()
        n = d["means"].shape[0]
        cap = self.max_splats if max_splats is None else max_splats
        idx = np.arange(n) if n <= cap else np.sort(self._rng.choice(n, cap, replace=False))
        rgb = np.clip(sh_dc_to_rgb(d["sh"][idx, 0, :]), 0, 1)
        alpha = 1.0 / (1.0 + np.exp(-d["opacity_logits"][idx]))
        colors = (np.concatenate([rgb, alpha[:, None]], 1) * 255).astype(np.uint8)
        self.rec.log(entity, rr.Ellipsoids3D(centers=d["means"][idx], half_sizes=np.exp(d["log_scales"][idx]),
                                             quaternions=_xyzw(d["rotations"][idx]), colors=colors,
                                             fill_mode=rr.components.FillMode.Solid), static=static)

    def log_camera(self, entity: str, K: np.ndarray, width: int, height: int, world_from_cam: np.ndarray,
                   image: np.ndarray | None = None):
        self.rec.log(entity, rr.Transform3D(translation=world_from_cam[:3, 3], mat3x3=world_from_cam[:3, :3]))
        self.rec.log(entity, rr.Pinhole(image_from_camera=K, resolution=[width, height],
                                        camera_xyz=rr.ViewCoordinates.RDF))
        if image is not None:
            self.rec.log(entity, rr.Image(_to_u8(image)))

    def log_trajectory(self, entity: str, points: np.ndarray, color=(255, 255, 255)):
        pts = np.asarray(points, np.float32).reshape(-1, 3)
        if len(pts) >= 2:
            self.rec.log(entity, rr.LineStrips3D([pts], colors=[color]))
        elif len(pts) == 1:
            self.rec.log(entity, rr.Points3D(pts, colors=[color], radii=0.1))

    def log_image(self, entity: str, image: np.ndarray):
        self.rec.log(entity, rr.Image(_to_u8(image)))

    def log_scalar(self, entity: str, value: float):
        if value is not None and np.isfinite(value):
            self.rec.log(entity, rr.Scalars([float(value)]))

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> Path:
        self.rec.flush()
        self.rec.disconnect()
        self._tmp.replace(self.path)
        return self.path

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.rec.disconnect()
            self._tmp.unlink(missing_ok=True)


def _to_u8(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    return img


def rerun_executable() -> str | None:
    """The ``rerun`` command-line tool of the installed rerun-sdk (beside this interpreter, else on PATH)."""
    import shutil
    import sys

    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.is_file() else shutil.which("rerun")


def merge_recordings(parts, path) -> Path:
    """Merge ``.rrd`` files into one at ``path`` (atomically) with ``rerun rrd merge``.

    Raises ``RuntimeError`` naming the reason when the tool is missing or fails."""
    import subprocess

    exe = rerun_executable()
    if exe is None:
        raise RuntimeError("the rerun command-line tool (part of rerun-sdk) is not installed")
    path = Path(path)
    tmp = path.with_name(f".{path.name}.merge.tmp")
    r = subprocess.run([exe, "rrd", "merge", *map(str, parts), "-o", str(tmp)], capture_output=True, text=True)
    if r.returncode != 0 or not tmp.is_file():
        tmp.unlink(missing_ok=True)
        raise RuntimeError(f"rerun rrd merge failed: {(r.stderr or r.stdout).strip()[-500:]}")
    tmp.replace(path)
    return path


def recording_entities(path) -> dict[str, set[str]]:
    """Read an ``.rrd`` back (``rerun.chunk.RrdReader``): entity path → set of archetype component columns."""
    import rerun.chunk as rc

    out: dict[str, set[str]] = {}
    for chunk in rc.RrdReader(str(path)).store().stream():
        cols = {f.name for f in chunk.to_record_batch().schema if ":" in f.name}
        out.setdefault(chunk.entity_path, set()).update(cols)
    return out
