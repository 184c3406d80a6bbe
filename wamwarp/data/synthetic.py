"""Synthetic KITTI-layout driving sequences rendered with Newton, with exact depth, flow and instance ground truth.

In-memory API (the demo's embedded default scene)::

    from wamwarp.data.synthetic import SynthConfig, generate_sequence, write_sequence
    seq = generate_sequence(SynthConfig(frames=10, width=621, height=188, seed=0))
    write_sequence(seq, "out/synth_kitti", sequence_id=0)     # KITTI tracking layout under out/.../training/

Command line: ``wamwarp synth --out DIR --sequences N --frames F --size WxH --seed S [--first-id K] [--overwrite]``.

Conventions (DESIGN.md; full description in ``docs/synthetic.md``):

* Camera 2 (left) is the reference camera: world = its OpenCV frame (x right, y down, z forward) at frame 0.
  Camera 3 sits ``baseline_m = 0.54`` m to its right (+x). Rectified camera 0 = camera 2 here (P2 has no
  translation column), so label locations are directly camera-2 coordinates.
* Object frame = KITTI box convention: origin at the bottom centre of the 3D box, x forward along the length l,
  y down (along −height), z = x × y (to the object's left, along the width w). ``world_from_object`` maps it
  into the world; KITTI's ``rotation_y`` is the yaw of that frame about the camera y axis.
* Depth is z-depth (metres along the optical axis) of the surface seen at each pixel centre; **0 where no
  surface is hit** (sky), as in KITTI depth maps.
* Pixel (u, v) integer indices are sampled at their centres (u + 0.5, v + 0.5) in the continuous OpenCV
  convention of :class:`wamwarp.camera.Camera`; flow is the displacement of that centre between frames.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._io import atomic_write_text, check_writable_dir
from . import _synth_scene as sc
from ._mots import encode_rle
from .kitti import PART_NONE, incomplete_marker

__all__ = [
    "SynthConfig",
    "SynthObject",
    "SynthSequence",
    "generate_sequence",
    "write_sequence",
    "kitti_intrinsics",
    "sequence_seed",
    "MOTS_CLASS_IDS",
    "add_arguments",
    "run",
]

BASELINE_M = 0.54
# KITTI-MOTS only has cars (1) and pedestrians (2): vans and trucks count as cars, cyclists (rider + bicycle)
# as pedestrians. The exact class stays in label_02.
MOTS_CLASS_IDS = {"Car": 1, "Van": 1, "Truck": 1, "Pedestrian": 2, "Cyclist": 2}
# Newton object frame (x forward, y left, z up) from the KITTI object frame (x forward, y down, z left).
_N_FROM_K = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])
# OpenGL/USD camera (Newton: looks along −z, y up) from the OpenCV camera.
_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])
# Nominal sensor rig of the KITTI car (for calib files; the generator renders no lidar).
_VELO_IN_CAM = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27], [0, 0, 0, 1]])
_IMU_IN_VELO = np.array([[1.0, 0, 0, -0.81], [0, 1.0, 0, 0.32], [0, 0, 1.0, -0.80], [0, 0, 0, 1]])
_MIN_LABEL_PIXELS = 4
# flow occlusion test: a moved point is hidden when it lies this far behind the surface seen at n+1
_OCC_REL, _OCC_ABS = 0.003, 0.03


# ================================================================================================ public types
@dataclass(frozen=True)
class SynthConfig:
    """What to generate. All counts are upper bounds: actors that would collide are dropped.

    Args:
        frames: number of frames F (≥ 1; 10 Hz).
        width, height: image size in pixels (16…4096); intrinsics scale with the width from KITTI's
            (fx = fy = 721.54·W/1242, principal point at KITTI's relative position).
        seed: everything (layout, actors, textures) is a deterministic function of it.
        vehicles: moving cars/vans/trucks; parked: parked cars along the kerbs; cyclists; pedestrians walking
            along the sidewalks (some standing); crossing_pedestrians: pedestrians crossing the road.
        ego_speed: range (m/s) the ego's initial speed is drawn from.
        antialias_samples: colour rays per pixel (1 = none; depth/instance always use the one centre ray).
        shadows: cast sun shadows (off by default: moving shadows break brightness constancy on the road).
        render_threads: 1 renders every view in the calling thread; 2 renders the right view in a second
            thread (Warp launches release the GIL). Same output. On this project's 2 shared, saturated cores 2
            was no faster (1.3–1.6 vs 1.5–1.9 s/frame), hence the default; it may pay on an idle multi-core CPU.
        device: Warp device for Newton (None = Warp's default; "cpu").
    """

    frames: int = 10
    width: int = 621
    height: int = 188
    seed: int = 0
    vehicles: int = 6
    parked: int = 8
    cyclists: int = 1
    pedestrians: int = 4
    crossing_pedestrians: int = 1
    ego_speed: tuple[float, float] = (5.0, 10.0)
    antialias_samples: int = 5
    shadows: bool = False
    render_threads: int = 1
    device: str | None = "cpu"

    def validate(self) -> None:
        for name in ("frames", "width", "height", "seed", "vehicles", "parked", "cyclists", "pedestrians",
                     "crossing_pedestrians", "antialias_samples", "render_threads"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool):
                raise ValueError(f"SynthConfig.{name}: expected an integer, got {v!r}")
        if self.frames < 1 or self.frames > 100000:
            raise ValueError(f"SynthConfig.frames: need 1 ≤ frames ≤ 100000, got {self.frames}")
        if not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            raise ValueError(f"SynthConfig size: width and height must lie in 16…4096 pixels, got "
                             f"{self.width}×{self.height}")
        if self.seed < 0:
            raise ValueError(f"SynthConfig.seed: must be ≥ 0, got {self.seed}")
        for name in ("vehicles", "parked", "cyclists", "pedestrians", "crossing_pedestrians"):
            if not 0 <= getattr(self, name) <= 200:
                raise ValueError(f"SynthConfig.{name}: need 0…200, got {getattr(self, name)}")
        if self.render_threads not in (1, 2):
            raise ValueError(f"SynthConfig.render_threads: 1 or 2, got {self.render_threads}")
        if not 1 <= self.antialias_samples <= 16:
            raise ValueError(f"SynthConfig.antialias_samples: need 1…16, got {self.antialias_samples}")
        lo, hi = self.ego_speed
        if not (0.0 <= lo <= hi <= 30.0):
            raise ValueError(f"SynthConfig.ego_speed: need 0 ≤ low ≤ high ≤ 30 m/s, got {self.ego_speed}")


@dataclass
class SynthObject:
    """One labelled object of a sequence.

    Attributes:
        track_id: KITTI track id (0-based, < 1000), also the value in :attr:`SynthSequence.instance`.
        category: "Car", "Van", "Truck", "Cyclist" or "Pedestrian".
        dims: (h, w, l) metres of its 3D box.
        world_from_object: ``[F, 4, 4]`` object frame (KITTI box convention, see module doc) → world.
        moving: False for parked cars and standing pedestrians.
        profile: motion profile ("parked", "standing", "cruise", "accelerate", "brake", "lane_change", "turn",
            "walk", "cross", "ride").
        part_names: the rigid parts; part 0 is the root and moves with the object ("body" for vehicles;
            pedestrians: torso, legs, arms; cyclists: frame with rider, two wheels, two legs).
        world_from_part: ``[F, P, 4, 4]`` part frames → world. Part frames use the object frame's axes with
            the origin at the part's joint (hip, shoulder, axle); part 0 equals ``world_from_object``.
    """

    track_id: int
    category: str
    dims: tuple[float, float, float]
    world_from_object: np.ndarray
    moving: bool
    profile: str
    part_names: tuple[str, ...]
    world_from_part: np.ndarray


@dataclass
class SynthSequence:
    """A rendered sequence (F frames of H×W).

    Attributes:
        config: the :class:`SynthConfig` it came from.
        K: ``[3, 3]`` intrinsics of both cameras (pixels); baseline_m: camera 3 lies this far along +x of
            camera 2.
        world_from_cam: ``[F, 4, 4]`` camera-2 poses (world = camera-2 frame of frame 0, OpenCV axes).
        rgb, rgb_right: ``[F, H, W, 3] float32`` in [0, 1] (cameras 2 and 3; sRGB, 8-bit exact).
        depth: ``[F, H, W] float32`` z-depth (m) of camera 2, 0 where nothing is hit (sky).
        instance: ``[F, H, W] int32`` track id of the object seen, −1 for static scenery and sky.
        flow: ``[F−1, H, W, 2] float32`` forward flow n→n+1 (pixels, (du, dv)) of camera 2; where nothing is
            hit it is the flow of the point at infinity (camera rotation only).
        flow_valid: ``[F−1, H, W] bool``: a surface is hit at n and is still visible (not occluded, in the
            image) at n+1.
        objects: the :class:`SynthObject` list (every generated actor, visible or not).
        ego_profile: the ego's motion profile; timings: seconds spent building, compiling and rendering.
        part: ``[F, H, W] int16`` index of the object part seen (into its ``SynthObject.part_names``), −1 for
            static scenery and sky: the exact splat → part assignment that the correspondences need (a flow
            match cannot tell a small walker's limbs apart over one frame).
    """

    config: SynthConfig
    K: np.ndarray
    baseline_m: float
    world_from_cam: np.ndarray
    rgb: np.ndarray
    rgb_right: np.ndarray
    depth: np.ndarray
    instance: np.ndarray
    flow: np.ndarray
    flow_valid: np.ndarray
    objects: list[SynthObject]
    ego_profile: str = ""
    timings: dict = field(default_factory=dict)
    part: np.ndarray | None = None

    @property
    def frame_count(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def world_from_cam_right(self) -> np.ndarray:
        """``[F, 4, 4]`` camera-3 poses (camera 2 shifted by ``baseline_m`` along its +x)."""
        T = np.eye(4)
        T[0, 3] = self.baseline_m
        return self.world_from_cam @ T

    def camera(self, frame: int, *, right: bool = False):
        """:class:`wamwarp.camera.Camera` of camera 2 (or 3 with ``right=True``) at ``frame``."""
        from ..camera import Camera

        poses = self.world_from_cam_right if right else self.world_from_cam
        return Camera(K=self.K, width=self.rgb.shape[2], height=self.rgb.shape[1], world_from_cam=poses[frame])

    def object_by_track(self, track_id: int) -> SynthObject:
        for o in self.objects:
            if o.track_id == track_id:
                return o
        raise KeyError(f"no object with track id {track_id}")

    def labels_for(self, frame: int) -> list[str]:
        """KITTI tracking label rows of ``frame`` (objects with ≥ 4 visible pixels in camera 2), line format
        ``frame track_id type truncated occluded alpha left top right bottom h w l x y z rotation_y``.

        2D box: the bounding box of the object's visible segment, inclusive pixel indices (as KITTI).
        truncated: 0/1/2 for < 10 %, < 50 %, ≥ 50 % of the projected 3D box outside the image (2 also when the
        box reaches behind the camera). occluded: 0/1/2 for < 15 %, < 50 %, ≥ 50 % of the pixels inside the
        projected 3D box hull being covered by a nearer surface (relative to visible + covered pixels).
        3D box: dims (h, w, l), location = bottom centre in camera-2 coordinates, rotation_y in [−π, π].
        """
        if not 0 <= frame < self.frame_count:
            raise IndexError(f"frame {frame} outside 0…{self.frame_count - 1}")
        H, W = self.depth.shape[1:]
        cam_from_world = np.linalg.inv(self.world_from_cam[frame])
        inst, depth = self.instance[frame], self.depth[frame]
        rows = []
        for o in self.objects:
            vis = inst == o.track_id
            n_vis = int(vis.sum())
            if n_vis < _MIN_LABEL_PIXELS:
                continue
            ys, xs = np.nonzero(vis)
            x1, y1, x2, y2 = float(xs.min()), float(ys.min()), float(xs.max()), float(ys.max())
            cam_from_obj = cam_from_world @ o.world_from_object[frame]
            R, loc = cam_from_obj[:3, :3], cam_from_obj[:3, 3]
            ry = math.atan2(R[0, 2], R[0, 0])
            h, w, l = o.dims
            corners = _box_corners(h, w, l) @ R.T + loc
            trunc_lvl, occ_lvl = 2, 0
            if (corners[:, 2] > 0.1).all():
                uv = corners[:, :2] / corners[:, 2:3] * [self.K[0, 0], self.K[1, 1]] + self.K[:2, 2]
                bx0, by0 = uv.min(0)
                bx1, by1 = uv.max(0)
                area = max((bx1 - bx0) * (by1 - by0), 1e-9)
                cx0, cy0, cx1, cy1 = max(bx0, 0), max(by0, 0), min(bx1, W), min(by1, H)
                inside = max(cx1 - cx0, 0) * max(cy1 - cy0, 0)
                frac_out = 1.0 - inside / area
                trunc_lvl = 0 if frac_out < 0.10 else (1 if frac_out < 0.5 else 2)
                occ_lvl = _occlusion_level(uv, corners[:, 2].min(), vis, inst, depth, o.track_id)
            alpha = _wrap(ry - math.atan2(loc[0], loc[2]))
            rows.append(f"{frame} {o.track_id} {o.category} {trunc_lvl} {occ_lvl} {alpha:.6f} {x1:.6f} {y1:.6f} "
                        f"{x2:.6f} {y2:.6f} {h:.6f} {w:.6f} {l:.6f} {loc[0]:.6f} {loc[1]:.6f} {loc[2]:.6f} "
                        f"{_wrap(ry):.6f}")
        return rows


def kitti_intrinsics(width: int, height: int) -> np.ndarray:
    """``[3, 3]`` KITTI-like intrinsics for an image of width × height (fx = fy scaled by the width)."""
    f = 721.5377 * width / 1242.0
    return np.array([[f, 0.0, 609.5593 / 1242.0 * width], [0.0, f, 172.854 / 375.0 * height], [0, 0, 1.0]])


# ================================================================================================ helpers
def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _box_corners(h, w, l) -> np.ndarray:
    """``[8, 3]`` corners of a KITTI box in its object frame (x ±l/2, y ∈ {0, −h}, z ±w/2)."""
    x = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * l / 2
    y = np.array([0, 0, 0, 0, -1, -1, -1, -1]) * h
    z = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * w / 2
    return np.stack([x, y, z], -1)


def _occlusion_level(uv, z_near, vis, inst, depth, track_id) -> int:
    import cv2

    H, W = inst.shape
    hull = cv2.convexHull(np.round(uv).astype(np.int32).clip(-10 * W, 10 * W))
    mask = np.zeros((H, W), np.uint8)
    cv2.fillConvexPoly(mask, hull, 1)
    covered = (mask > 0) & ~vis & (depth > 0) & (depth < z_near - 0.05) & (inst != track_id)
    n_cov, n_vis = int(covered.sum()), int(vis.sum())
    frac = n_cov / max(n_cov + n_vis, 1)
    return 0 if frac < 0.15 else (1 if frac < 0.5 else 2)


def _pose_to_transform7(T: np.ndarray) -> np.ndarray:
    """``[..., 4, 4]`` → ``[..., 7]`` (px, py, pz, qx, qy, qz, qw) for Warp/Newton transforms."""
    from ..se3 import matrix_to_quat, wxyz_to_xyzw

    q = wxyz_to_xyzw(matrix_to_quat(np.asarray(T[..., :3, :3], dtype=np.float64)))
    return np.concatenate([T[..., :3, 3], np.asarray(q)], -1)


def _ray_bundle(K, W, H, offsets) -> np.ndarray:
    """Camera-space rays ``[H, W, S, 2, 3]`` (origin 0, unit direction in Newton's camera axes: x right, y up,
    looking along −z) through sub-pixel ``offsets`` ``[S, 2]`` of every pixel."""
    j, i = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    out = np.zeros((H, W, len(offsets), 2, 3), np.float32)
    for k, (ox, oy) in enumerate(offsets):
        d = np.stack([(j + ox - K[0, 2]) / K[0, 0], (i + oy - K[1, 2]) / K[1, 1], np.ones_like(j)], -1)
        d = d * np.array([1.0, -1.0, -1.0])
        out[:, :, k, 1] = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return out


def _sample_offsets(n: int) -> np.ndarray:
    """Centre first, then a rotated ring (sub-pixel offsets in [0, 1)²)."""
    if n == 1:
        return np.array([[0.5, 0.5]])
    k = np.arange(n - 1)
    ang = 0.4636 + 2 * math.pi * k / (n - 1)
    ring = 0.5 + 0.38 * np.stack([np.cos(ang), np.sin(ang)], -1)
    return np.concatenate([[[0.5, 0.5]], ring])


# ================================================================================================ scene assembly
def _make_actors(rng, cfg: SynthConfig, layout: sc.Layout, ego_xy, ego_yaw) -> list[sc.Actor]:
    F = cfg.frames
    t = np.arange(F) * sc.DT
    ego_x0 = float(ego_xy[0, 0])
    ego_speed = float(np.hypot(*(ego_xy[-1] - ego_xy[0])) / max(t[-1], sc.DT)) if F > 1 else 7.0
    ego_fp = []
    for f in range(F):
        back, front, half_w = sc.EGO_FOOTPRINT
        c = ego_xy[f] + (front + back) / 2 * np.array([math.cos(ego_yaw[f]), math.sin(ego_yaw[f])])
        ego_fp.append(sc._footprint_corners(c[0], c[1], ego_yaw[f], front - back + 1.0, 2 * half_w + 0.6))
    placed: list[tuple[list[np.ndarray], sc.Actor]] = []
    actors: list[sc.Actor] = []

    def jitter_dims(cat):
        h, w, l = sc.CATEGORY_DIMS[cat]
        s = rng.uniform(0.92, 1.08, size=3)
        return (round(h * s[0], 3), round(w * s[1], 3), round(l * s[2], 3))

    def try_place(make, tries=25) -> None:
        for _ in range(tries):
            cat, dims, x, y, yaw, moving, profile, s_travel, *z = make()
            l_fp = dims[2]
            w_fp = dims[1]
            fp = sc.footprints(x, y, yaw, l_fp, w_fp, margin=0.35 if cat in ("Car", "Van", "Truck") else 0.15)
            if sc.collides(fp, ego_fp) or any(sc.collides(fp, other) for other, _ in placed):
                continue
            poses = sc.planar_poses(x, y, yaw, z[0] if z else 0.0)
            if cat in ("Car", "Van", "Truck"):
                names, shapes = ["body"], [sc.vehicle_shapes(cat, dims, rng)]
                part = np.tile(np.eye(4), (F, 1, 1, 1))
            else:
                names, shapes, joints = (sc.pedestrian_parts if cat == "Pedestrian" else sc.cyclist_parts)(dims, rng)
                part = sc.gait_poses(s_travel, names, joints, cat)
            a = sc.Actor(len(actors), cat, dims, moving, profile, poses, names, shapes, part)
            actors.append(a)
            placed.append((fp, a))
            return

    # articulated actors first (rarer, and crossing the ego's path they are the hardest to fit), then moving
    # vehicles, then parked cars; each later actor must avoid the earlier ones
    for _ in range(cfg.cyclists):
        def make_cyclist():
            direction = 1.0 if rng.random() < 0.7 else -1.0
            v = rng.uniform(3.0, 6.0)
            x0 = ego_x0 + (rng.uniform(8.0, 40.0) if direction > 0 else rng.uniform(30.0, 70.0) + v * t[-1])
            s = v * t
            x = x0 + direction * s
            y = np.full(F, -direction * sc.BIKE_Y)   # bike lane on the right of its direction
            return "Cyclist", jitter_dims("Cyclist"), x, y, np.full(F, 0.0 if direction > 0 else math.pi), True, \
                "ride", s
        try_place(make_cyclist)
    for _ in range(cfg.crossing_pedestrians):
        def make_crosser():
            direction = 1.0 if rng.random() < 0.5 else -1.0
            v = rng.uniform(1.1, 1.7)
            at_zebra = rng.random() < 0.6
            x = layout.x_intersection - (sc.CROSS_HALF + 2.2) if at_zebra else \
                ego_x0 + rng.uniform(15.0, 30.0) + ego_speed * t[-1] * 0.5
            # start so that it is mid-road around a random time of the sequence
            t_mid = rng.uniform(0.2, 0.8) * t[-1] if F > 1 else 0.0
            y0 = -direction * v * t_mid
            # waits on the sidewalk before crossing and stands still after it (off the buildings)
            y = np.clip(y0 + direction * v * t, -sc.WALK_Y[1], sc.WALK_Y[1])
            s = np.concatenate([[0.0], np.cumsum(np.abs(np.diff(y)))])
            z = np.where(np.abs(y) > sc.ROAD_HALF, sc.KERB_H, 0.0)   # steps up onto the kerb
            return "Pedestrian", jitter_dims("Pedestrian"), np.full(F, x), y, \
                np.full(F, direction * math.pi / 2), bool(np.ptp(y) > 1e-9), "cross", s, z
        try_place(make_crosser)
    for _ in range(cfg.pedestrians):
        def make_walker():
            side = 1.0 if rng.random() < 0.5 else -1.0
            direction = 1.0 if rng.random() < 0.5 else -1.0
            standing = rng.random() < 0.2
            v = 0.0 if standing else rng.uniform(1.0, 1.6)
            x0 = ego_x0 + rng.uniform(5.0, 30.0 + ego_speed * t[-1] + 20.0)
            s = v * t
            x = x0 + direction * s
            y = side * rng.uniform(*sc.WALK_Y)
            # on the sidewalk (kerb height), at road level where it crosses the cross street
            z = np.where(np.abs(x - layout.x_intersection) < sc.CROSS_HALF, 0.0, sc.KERB_H)
            return "Pedestrian", jitter_dims("Pedestrian"), x, np.full(F, y), \
                np.full(F, 0.0 if direction > 0 else math.pi), not standing, "standing" if standing else "walk", s, z
        try_place(make_walker)
    for _ in range(cfg.vehicles):
        def make_vehicle():
            cat = str(rng.choice(["Car", "Van", "Truck"], p=[0.65, 0.22, 0.13]))
            x, y, yaw, prof = sc.vehicle_motion(rng, F, layout, ego_x0, ego_speed)
            return cat, jitter_dims(cat), x, y, yaw, True, prof, None
        try_place(make_vehicle)
    for _ in range(cfg.parked):
        def make_parked():
            side = 1.0 if rng.random() < 0.5 else -1.0
            while True:
                x = ego_x0 + rng.uniform(-5.0, 25.0 + ego_speed * t[-1] + 40.0)
                if abs(x - layout.x_intersection) > sc.CROSS_HALF + 4.0:
                    break
            yaw = (0.0 if side < 0 else math.pi) + rng.normal(0, 0.03)
            cat = "Car" if rng.random() < 0.85 else "Van"
            dims = jitter_dims(cat)
            y = side * (sc.ROAD_HALF - dims[1] / 2 - 0.25)
            return cat, dims, np.full(F, x), np.full(F, y), np.full(F, yaw), False, "parked", None
        try_place(make_parked)
    return actors


def _build_model(static: sc.StaticScene, actors: list[sc.Actor], textures, device):
    """Newton model: static shapes on the world body, one kinematic body per actor part."""
    from .._warp import init_warp

    init_warp()          # before Newton: its modules must see the project's kernel cache
    import newton
    import warp as wp

    builder = newton.ModelBuilder()
    # render-only shapes on kinematic bodies: no collision, no mass properties (density 0 skips inertia sums)
    cfg = newton.ModelBuilder.ShapeConfig(has_shape_collision=False, has_particle_collision=False, density=0.0)
    mesh_cache: dict = {}

    def add(body: int, spec: sc.ShapeSpec):
        p = spec.pose
        xf = wp.transform(wp.vec3(*p[:3, 3]), wp.quat(*_pose_to_transform7(p)[3:]))
        if spec.kind == "box":
            # Boxes are triangle meshes, textured or not: Newton 1.8's analytic ray-box test picks the face normal
            # with an absolute 1e-6 m tolerance on the float32 hit distance, so beyond ~10 m it often finds no
            # face and returns a zero normal (the pixel loses its sun light: flickering shading).
            img, tile = textures[spec.texture] if spec.texture is not None else (None, 1.0)
            key = (spec.size, spec.texture)
            if key not in mesh_cache:
                v, i, uv = sc.box_mesh_arrays(np.asarray(spec.size), tile)
                mesh_cache[key] = newton.Mesh(v, i, uvs=uv if img is not None else None, texture=img,
                                              compute_inertia=False)
            return builder.add_shape_mesh(body, xform=xf, mesh=mesh_cache[key], cfg=cfg, color=spec.color)
        if spec.kind == "cylinder":
            return builder.add_shape_cylinder(body, xform=xf, radius=spec.size[0], half_height=spec.size[1], cfg=cfg,
                                              color=spec.color)
        if spec.kind == "sphere":
            return builder.add_shape_sphere(body, xform=xf, radius=spec.size[0], cfg=cfg, color=spec.color)
        raise ValueError(f"unknown shape kind {spec.kind!r}")

    for spec in static.shapes:
        add(-1, spec)
    body_owner: list[tuple[int, int]] = []        # body index → (actor index, part index)
    for ai, a in enumerate(actors):
        for pi, shapes in enumerate(a.part_shapes):
            T0 = a.poses[0] @ a.object_from_part[0, pi]
            t7 = _pose_to_transform7(T0)
            body = builder.add_body(xform=wp.transform(wp.vec3(*t7[:3]), wp.quat(*t7[3:])), mass=1.0,
                                    inertia=wp.mat33(np.eye(3) * 0.1), lock_inertia=True, is_kinematic=True,
                                    label=f"track{a.track_id}_{a.part_names[pi]}")
            body_owner.append((ai, pi))
            for spec in shapes:
                add(body, spec)
    model = builder.finalize(device=device, skip_validation_inertia=True)  # kinematic bodies: inertia unused
    return model, body_owner


# ================================================================================================ generation
def generate_sequence(config: SynthConfig | None = None, *, progress=None) -> SynthSequence:
    """Build and render one synthetic sequence in memory.

    Args:
        config: what to generate (defaults to ``SynthConfig()``).
        progress: optional ``callable(done_frames, total_frames)`` called after each rendered frame.

    Returns:
        A :class:`SynthSequence` (deterministic for ``config``).
    """
    cfg = config or SynthConfig()
    cfg.validate()
    t_start = time.perf_counter()
    from .._warp import compiler_output_captured, init_warp

    init_warp()
    import warp as wp
    from newton.sensors import SensorCamera

    F, W, H = cfg.frames, cfg.width, cfg.height
    rng = np.random.default_rng(cfg.seed)
    K = kitti_intrinsics(W, H)

    # ---- layout, ego and actors (road frame)
    ego_xy, ego_yaw, ego_profile = sc.ego_motion(rng, F, cfg.ego_speed)
    travel = float(ego_xy[-1, 0] - ego_xy[0, 0])
    layout = sc.Layout(x_min=-40.0, x_max=travel + 160.0, x_intersection=float(rng.uniform(22.0, 32.0) + 0.5 * travel))
    textures = sc.make_textures(np.random.default_rng(rng.integers(2**31)))
    static = sc.build_static(rng, layout)
    actors = _make_actors(rng, cfg, layout, ego_xy, ego_yaw)

    # camera-2 (OpenCV) poses in the road frame, then the sequence world = camera 2 at frame 0
    road_from_cam = np.tile(np.eye(4), (F, 1, 1))
    for f in range(F):
        c, s = math.cos(ego_yaw[f]), math.sin(ego_yaw[f])
        road_from_cam[f, :3, :3] = np.array([[s, 0, c], [-c, 0, s], [0, -1, 0]])   # columns: x right, y down, z fwd
        road_from_cam[f, :3, 3] = (ego_xy[f, 0], ego_xy[f, 1], sc.CAM_HEIGHT)
    world_from_road = np.linalg.inv(road_from_cam[0])
    world_from_cam = world_from_road @ road_from_cam
    right_from_left = np.eye(4)
    right_from_left[0, 3] = BASELINE_M   # camera-2 frame → camera-3 pose offset

    # ---- Newton model and camera.  Their first use on a machine compiles Newton's kernels: the compiler's
    # pages of warnings go to a log file, the user sees one line (closed after frame 0 has rendered).
    with contextlib.ExitStack() as first_use:   # closed after frame 0; also on an error before it
        first_use.enter_context(compiler_output_captured("compiling renderer kernels, once per machine …"))
        t0 = time.perf_counter()
        model, body_owner = _build_model(static, actors, textures, cfg.device)
        state = model.state()
        shape_body = model.shape_body.numpy().astype(np.int64)
        body_track = np.array([actors[a].track_id for a, _ in body_owner] + [-1], dtype=np.int32)  # [-1] = static
        t_build = time.perf_counter() - t0

        def make_camera():
            cam = SensorCamera(model, default_clear_data=SensorCamera.ClearData(
                clear_color=(255 << 24) | (222 << 16) | (196 << 8) | 160, clear_depth=0.0))
            sun = np.array([0.45, -0.35, -1.0])
            cam.create_default_light(enable_shadows=cfg.shadows, direction=wp.vec3f(*(sun / np.linalg.norm(sun))),
                                     color=(0.95, 0.92, 0.85))
            cam.set_ambient_light((0.42, 0.45, 0.52), (0.18, 0.17, 0.16))
            return cam

        # two sensors on the same model: the right view renders in a second thread (Warp launches release the
        # GIL), each sensor writing only its own buffers
        cam_left, cam_right = make_camera(), make_camera()
        dev = model.device
        rays_center = wp.array(_ray_bundle(K, W, H, _sample_offsets(1)), dtype=wp.vec3f, device=dev)
        rays_color = rays_center if cfg.antialias_samples == 1 else wp.array(
            _ray_bundle(K, W, H, _sample_offsets(cfg.antialias_samples)), dtype=wp.vec3f, device=dev)
        geo_cfg = SensorCamera.RenderConfig(enable_textures=False, enable_shadows=False)
        col_cfg = SensorCamera.RenderConfig(
            enable_textures=True, enable_shadows=cfg.shadows,
            anti_aliasing=SensorCamera.AntiAliasing.SSAA if cfg.antialias_samples > 1 else SensorCamera.AntiAliasing.NONE)
        depth_img = cam_left.allocate_image_depth_forward(1, W, H)
        shape_img = cam_left.allocate_image_shape_index(1, W, H)
        color_left = cam_left.allocate_image_color(1, W, H)
        color_right = cam_right.allocate_image_color(1, W, H)
        pool = ThreadPoolExecutor(max_workers=1) if cfg.render_threads > 1 else None

        rgb = np.empty((F, H, W, 3), np.float32)
        rgb_r = np.empty((F, H, W, 3), np.float32)
        depth = np.empty((F, H, W), np.float32)
        shape_idx = np.empty((F, H, W), np.int64)
        body_poses = np.empty((F, len(body_owner), 4, 4))
        for b, (ai, pi) in enumerate(body_owner):
            body_poses[:, b] = actors[ai].poses @ actors[ai].object_from_part[:, pi]

        t_first = None
        t0 = time.perf_counter()
        for f in range(F):
            tf = time.perf_counter()
            if len(body_owner):
                state.body_q.assign(_pose_to_transform7(body_poses[f]).astype(np.float32))
            model.bvh_refit_shapes(state)
            gl_left = road_from_cam[f] @ _GL_FROM_CV
            gl_right = road_from_cam[f] @ right_from_left @ _GL_FROM_CV
            tf_left = wp.array([_pose_to_transform7(gl_left).astype(np.float32)], dtype=wp.transformf, device=dev)
            tf_right = wp.array([_pose_to_transform7(gl_right).astype(np.float32)], dtype=wp.transformf, device=dev)

            def render_right():
                cam_right.update(state, tf_right, rays_color, color_image=color_right, render_config=col_cfg)
                wp.synchronize_device(dev)

            # the first frame compiles/loads the render kernels: keep it sequential
            job = pool.submit(render_right) if (pool is not None and f > 0) else None
            cam_left.update(state, tf_left, rays_center, forward_depth_image=depth_img, shape_index_image=shape_img,
                            render_config=geo_cfg)
            cam_left.update(state, tf_left, rays_color, color_image=color_left, render_config=col_cfg)
            wp.synchronize_device(dev)
            if job is None:
                render_right()
            else:
                job.result()
            rgb[f] = _unpack_rgb(color_left.numpy()[0])
            rgb_r[f] = _unpack_rgb(color_right.numpy()[0])
            depth[f] = depth_img.numpy()[0]
            s = shape_img.numpy()[0].astype(np.int64)
            shape_idx[f] = np.where(s >= model.shape_count, -1, s)
            if t_first is None:
                t_first = time.perf_counter() - tf
                first_use.close()
            if progress is not None:
                progress(f + 1, F)
        t_render = time.perf_counter() - t0
    if pool is not None:
        pool.shutdown()

    # instance map: shape → body → track (static world body −1 and sky → −1)
    hit = shape_idx >= 0
    body_of_pixel = np.where(hit, shape_body[np.maximum(shape_idx, 0)], -1)
    depth = np.where(hit, depth, 0.0).astype(np.float32)
    instance = body_track[np.where(body_of_pixel >= 0, body_of_pixel, len(body_owner))].astype(np.int32)
    body_part = np.array([pi for _, pi in body_owner] + [-1], dtype=np.int16)
    part = body_part[np.where(body_of_pixel >= 0, body_of_pixel, len(body_owner))]

    flow, flow_valid = _exact_flow(K, road_from_cam, body_poses, depth, body_of_pixel, instance)

    objects = []
    for a in actors:
        world_from_obj = world_from_road @ a.poses @ _N_FROM_K
        world_from_part = np.einsum("ij,fjk,fpkl,lm->fpim", world_from_road, a.poses, a.object_from_part, _N_FROM_K)
        objects.append(SynthObject(a.track_id, a.category, tuple(float(d) for d in a.dims), world_from_obj, a.moving,
                                   a.profile, tuple(a.part_names), world_from_part))
    timings = {"build_s": t_build, "first_frame_s": t_first, "render_s": t_render,
               "frames_per_s": F / max(t_render, 1e-9), "total_s": time.perf_counter() - t_start}
    return SynthSequence(cfg, K, BASELINE_M, world_from_cam, rgb, rgb_r, depth, instance, flow, flow_valid,
                         objects, ego_profile, timings, part=part)


def _unpack_rgb(packed: np.ndarray) -> np.ndarray:
    p = packed.astype(np.uint32)
    return (np.stack([p & 255, (p >> 8) & 255, (p >> 16) & 255], -1).astype(np.float32) / 255.0)


def _exact_flow(K, road_from_cam, body_poses, depth, body_of_pixel, instance):
    """Forward flow n→n+1 from the rigid motion of every pixel's surface point.

    Each pixel centre at n is unprojected with its z-depth, moved with its body's motion
    ``T_b(n+1)·T_b(n)⁻¹`` (identity for static scenery), and projected with camera n+1. It is valid when it
    lands inside the image in front of the camera, the object seen there at n+1 is the same track (or static
    for static points), and it is not behind the surface seen there (its depth is at most the farthest of the
    4 depths around the landing point, +0.3 % + 3 cm).
    """
    F, H, W = depth.shape
    if F < 2:
        return np.zeros((0, H, W, 2), np.float32), np.zeros((0, H, W), bool)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    j, i = np.meshgrid(np.arange(W, dtype=np.float64) + 0.5, np.arange(H, dtype=np.float64) + 0.5)
    rays = np.stack([(j - cx) / fx, (i - cy) / fy, np.ones_like(j)], -1)             # [H, W, 3], z = 1
    flow = np.zeros((F - 1, H, W, 2), np.float32)
    valid = np.zeros((F - 1, H, W), bool)
    B = body_poses.shape[1]
    for n in range(F - 1):
        motion = np.tile(np.eye(4), (B + 1, 1, 1))                                    # last = static
        if B:
            motion[:B] = body_poses[n + 1] @ np.linalg.inv(body_poses[n])
        cam_next_from_cam = np.linalg.inv(road_from_cam[n + 1]) @ road_from_cam[n]
        z = depth[n].astype(np.float64)
        hit = z > 0
        b = np.where(body_of_pixel[n] >= 0, body_of_pixel[n], B)
        # per pixel: cam(n+1) ← road ← motion ← road ← cam(n)
        M = np.einsum("ij,bjk,kl->bil", np.linalg.inv(road_from_cam[n + 1]), motion, road_from_cam[n])[b]
        X = rays * z[..., None]
        Xn = np.einsum("hwij,hwj->hwi", M[..., :3, :3], X) + M[..., :3, 3]
        # sky: points at infinity move with the camera rotation only
        D = np.einsum("ij,hwj->hwi", cam_next_from_cam[:3, :3], rays)
        P = np.where(hit[..., None], Xn, D)
        zn = P[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u2 = fx * P[..., 0] / zn + cx
            v2 = fy * P[..., 1] / zn + cy
        fl = np.stack([u2 - j, v2 - i], -1)
        fl = np.where(np.isfinite(fl) & (zn[..., None] > 1e-6), fl, 0.0)
        flow[n] = fl
        ok = hit & (zn > 0.05) & (u2 >= 0) & (u2 < W) & (v2 >= 0) & (v2 < H)
        ui = np.clip(np.floor(np.where(ok, u2, 0)), 0, W - 1).astype(np.int64)
        vi = np.clip(np.floor(np.where(ok, v2, 0)), 0, H - 1).astype(np.int64)
        # the 4 pixels whose centres surround the landing point
        u0 = np.clip(np.floor(np.where(ok, u2 - 0.5, 0)), 0, W - 1).astype(np.int64)
        v0 = np.clip(np.floor(np.where(ok, v2 - 0.5, 0)), 0, H - 1).astype(np.int64)
        u1, v1 = np.minimum(u0 + 1, W - 1), np.minimum(v0 + 1, H - 1)
        d1 = depth[n + 1].astype(np.float64)
        d1_far = np.where(d1 > 0, d1, np.inf)           # sky never occludes
        far = np.maximum.reduce([d1_far[v0, u0], d1_far[v0, u1], d1_far[v1, u0], d1_far[v1, u1]])
        not_behind = zn <= far * (1.0 + _OCC_REL) + _OCC_ABS
        same = instance[n + 1][vi, ui] == instance[n]
        valid[n] = ok & not_behind & same & (d1[vi, ui] > 0)
    return flow, valid


# ================================================================================================ writing
def write_sequence(seq: SynthSequence, out_dir, sequence_id: int, *, split: str = "training") -> Path:
    """Write ``seq`` in the KITTI tracking layout under ``out_dir/<split>/`` as sequence ``SSSS``.

    Files (see docs/synthetic.md): ``image_02/SSSS/NNNNNN.png``, ``image_03/...``, ``label_02/SSSS.txt``,
    ``calib/SSSS.txt``, ``poses/SSSS.txt``, ``instances/SSSS/NNNNNN.png``, ``instances_txt/SSSS.txt``,
    ``depth_gt/SSSS/NNNNNN.png`` (uint16, metres × 256, 0 = no surface or > 255.99 m), ``flow_gt/SSSS/NNNNNN.png``
    (KITTI flow png for n→n+1, F−1 files), ``parts/SSSS/NNNNNN.png`` (uint8 index of the object part seen, into
    the object's ``part_names``; 255 = static scenery or sky), ``synth_meta/SSSS.json`` +
    ``synth_meta/SSSS_poses.npz``.

    MOTS masks (``instances/``, ``instances_txt/``) hold exactly the objects that have a label row in that frame:
    an object seen on fewer than ``_MIN_LABEL_PIXELS`` pixels gets no label row, and its pixels are left as
    background (0), so every mask has a 3D box (a reader never meets a mask without a pose).

    All or nothing per sequence: everything is written under ``<split>/.staging_SSSS_<pid>/`` first, with a
    manifest of every file (size, SHA-256) in ``synth_meta/SSSS.json``.  The commit then writes the marker
    ``<split>/.incomplete_SSSS``, removes the sequence's old files (labels first), moves the new ones in (labels
    last) and removes the marker; a run stopped at any point leaves either the old sequence, or the new one, or a
    marked sequence that :class:`~wamwarp.data.kitti.KittiTracking` refuses and ``wamwarp inspect`` reports —
    never an unmarked mix of two runs.  Returns the split folder.
    """
    import cv2

    if not isinstance(sequence_id, (int, np.integer)) or not 0 <= sequence_id <= 9999:
        raise ValueError(f"sequence_id: need an integer in 0…9999, got {sequence_id!r}")
    sid = f"{int(sequence_id):04d}"
    root = Path(out_dir) / split
    root.mkdir(parents=True, exist_ok=True)
    for stale in root.glob(f".staging_{sid}_*"):   # left by an interrupted run
        shutil.rmtree(stale, ignore_errors=True)
    stage = root / f".staging_{sid}_{os.getpid()}"
    F, H, W = seq.depth.shape
    dirs = SEQUENCE_DIRS
    for d in dirs:
        (stage / d / sid).mkdir(parents=True)
    for d in ("label_02", "calib", "poses", "instances_txt", "synth_meta"):
        (stage / d).mkdir(parents=True)
    png = [cv2.IMWRITE_PNG_COMPRESSION, 3]

    def imwrite(path: Path, img: np.ndarray):
        if not cv2.imwrite(str(path), img, png):
            raise OSError(f"could not write {path}")

    cats = {o.track_id: o.category for o in seq.objects}
    mots_rows = []
    label_rows = [seq.labels_for(f) for f in range(F)]
    labelled = [{int(row.split()[1]) for row in rows} for rows in label_rows]

    for f in range(F):
        name = f"{f:06d}.png"
        imwrite(stage / "image_02" / sid / name, _to_u8(seq.rgb[f])[..., ::-1])
        imwrite(stage / "image_03" / sid / name, _to_u8(seq.rgb_right[f])[..., ::-1])
        d = seq.depth[f]
        d16 = np.where((d > 0) & (d * 256.0 < 65535.5), np.round(d * 256.0), 0).astype(np.uint16)
        imwrite(stage / "depth_gt" / sid / name, d16)
        inst = seq.instance[f]
        mots = np.zeros((H, W), np.uint16)
        for tid in np.unique(inst[inst >= 0]):
            if int(tid) not in labelled[f]:      # too small for a label row: background (see the docstring)
                continue
            m = inst == tid
            cid = MOTS_CLASS_IDS[cats[int(tid)]]
            mots[m] = cid * 1000 + int(tid)
            mots_rows.append(f"{f} {cid * 1000 + int(tid)} {cid} {H} {W} {encode_rle(m)}")
        imwrite(stage / "instances" / sid / name, mots)
        if seq.part is not None:
            imwrite(stage / "parts" / sid / name, np.where(seq.part[f] >= 0, seq.part[f], PART_NONE).astype(np.uint8))
        if f < F - 1:
            fl = np.clip(seq.flow[f].astype(np.float64) * 64.0 + 32768.0, 0, 65535)
            v = seq.flow_valid[f]
            kflow = np.stack([v.astype(np.uint16), np.round(fl[..., 1]).astype(np.uint16),
                              np.round(fl[..., 0]).astype(np.uint16)], -1)    # BGR = (valid, v, u)
            imwrite(stage / "flow_gt" / sid / name, kflow)
    _write_text(stage / "instances_txt" / f"{sid}.txt", mots_rows)
    _write_text(stage / "poses" / f"{sid}.txt",
                [" ".join(f"{x:.9e}" for x in T[:3].reshape(-1)) for T in seq.world_from_cam])
    _write_text(stage / "calib" / f"{sid}.txt", _calib_lines(seq.K, seq.baseline_m))
    _write_text(stage / "label_02" / f"{sid}.txt", [row for rows in label_rows for row in rows])
    arrays = {"world_from_cam": seq.world_from_cam}
    for o in seq.objects:
        arrays[f"world_from_object_{o.track_id}"] = o.world_from_object
        arrays[f"world_from_part_{o.track_id}"] = o.world_from_part
    _savez_deterministic(stage / "synth_meta" / f"{sid}_poses.npz", arrays)
    meta = {
        "generator": "wamwarp.data.synthetic",
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in seq.config.__dict__.items()},
        "K": seq.K.tolist(), "baseline_m": seq.baseline_m, "ego_profile": seq.ego_profile,
        "depth_png": "uint16, metres × 256, 0 = no surface", "flow_png": "KITTI: (u·64 + 2^15, v·64 + 2^15, valid)",
        "mots_class_ids": MOTS_CLASS_IDS,
        "objects": [{"track_id": o.track_id, "category": o.category, "dims_hwl": list(o.dims), "moving": o.moving,
                     "profile": o.profile, "part_names": list(o.part_names)} for o in seq.objects],
        "manifest": _manifest(stage),
    }
    (stage / "synth_meta" / f"{sid}.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    _commit_sequence(stage, root, sid)
    return root


# Where a sequence's files live in the split folder: per-frame folders, then single files (labels last: a
# sequence with labels reads as complete).
SEQUENCE_DIRS = ("image_02", "image_03", "instances", "depth_gt", "flow_gt", "parts")
SEQUENCE_FILES = (("instances_txt", "{sid}.txt"), ("poses", "{sid}.txt"), ("synth_meta", "{sid}_poses.npz"),
                  ("synth_meta", "{sid}.json"), ("calib", "{sid}.txt"), ("label_02", "{sid}.txt"))


def _sequence_paths(root: Path, sid: str) -> list[Path]:
    """The sequence's folders and files under ``root``, in commit order (labels last)."""
    return [root / d / sid for d in SEQUENCE_DIRS] + [root / d / f.format(sid=sid) for d, f in SEQUENCE_FILES]


def _commit_sequence(stage: Path, root: Path, sid: str) -> None:
    """Move a staged sequence into ``root``: marker, old files out (labels first), new in (labels last), unmark."""
    marker = incomplete_marker(root, sid)
    atomic_write_text(marker, f"sequence {sid} is being written by process {os.getpid()}; if no `wamwarp synth` "
                              "is running, that run was interrupted: write the sequence again\n")
    for path in reversed(_sequence_paths(root, sid)):
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
    for path in _sequence_paths(root, sid):
        src = stage / path.relative_to(root)
        path.parent.mkdir(parents=True, exist_ok=True)
        os.replace(src, path)
    marker.unlink()
    shutil.rmtree(stage)


def _manifest(stage: Path) -> dict[str, list]:
    """``{relative path: [bytes, sha256 hex]}`` of every staged file (the meta JSON itself excluded)."""
    import hashlib

    out = {}
    for f in sorted(stage.rglob("*")):
        if f.is_file() and not (f.parent.name == "synth_meta" and f.suffix == ".json"):
            out[f.relative_to(stage).as_posix()] = [f.stat().st_size, hashlib.sha256(f.read_bytes()).hexdigest()]
    return out


def _to_u8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


def _write_text(path: Path, lines: list[str]) -> None:
    path.write_text("".join(line + "\n" for line in lines))


def _savez_deterministic(path: Path, arrays: dict) -> None:
    """np.savez with fixed zip timestamps so identical inputs give identical bytes."""
    import io
    import zipfile

    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for k in sorted(arrays):
            buf = io.BytesIO()
            np.save(buf, np.ascontiguousarray(arrays[k]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{k}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            z.writestr(info, buf.getvalue())


def _calib_lines(K: np.ndarray, baseline: float) -> list[str]:
    """KITTI tracking calib lines: P0..P3 (P0 = P2 = K[I|0], P1 = P3 = K[I|(−b, 0, 0)]), R_rect = I and the
    nominal velodyne/IMU extrinsics (tracking devkit key names)."""
    P = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P_right = K @ np.hstack([np.eye(3), np.array([[-baseline], [0.0], [0.0]])])
    fmt = lambda M: " ".join(f"{x:.12e}" for x in np.asarray(M).reshape(-1))  # noqa: E731
    return [f"P0: {fmt(P)}", f"P1: {fmt(P_right)}", f"P2: {fmt(P)}", f"P3: {fmt(P_right)}",
            f"R_rect: {fmt(np.eye(3))}", f"Tr_velo_cam: {fmt(_VELO_IN_CAM[:3])}",
            f"Tr_imu_velo: {fmt(_IMU_IN_VELO[:3])}"]


# ================================================================================================ CLI
def add_arguments(parser) -> None:
    parser.add_argument("--out", required=True, help="output folder (a KITTI tracking root; training/ is created)")
    parser.add_argument("--sequences", type=int, default=1, help="number of sequences (default 1)")
    parser.add_argument("--frames", type=int, default=20, help="frames per sequence (default 20, 10 Hz)")
    parser.add_argument("--size", default="621x188", help="image size WxH (default 621x188, half KITTI)")
    parser.add_argument("--seed", type=int, default=0, help="base seed (each sequence uses a seed derived from it and its id)")
    parser.add_argument("--first-id", type=int, default=0, help="id of the first sequence written (default 0)")
    parser.add_argument("--overwrite", action="store_true", help="allow writing into a non-empty folder")
    for name in _ACTOR_FIELDS:
        parser.add_argument(f"--{name.replace('_', '-')}", type=int, default=None, metavar="N",
                            help=f"upper bound on {name.replace('_', ' ')} per sequence "
                                 f"(default {getattr(SynthConfig, name)})")


_ACTOR_FIELDS = ("vehicles", "parked", "cyclists", "pedestrians", "crossing_pedestrians")


def _actor_counts(args) -> dict:
    """The ``--vehicles`` … ``--crossing-pedestrians`` given on the command line (SynthConfig validates them)."""
    return {name: getattr(args, name) for name in _ACTOR_FIELDS if getattr(args, name, None) is not None}


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--size: expected WxH such as 621x188, got {text!r}") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise ValueError(f"--size: width and height must lie in 16…4096, got {w}x{h}")
    return w, h


def sequence_seed(base_seed: int, sequence_id: int) -> int:
    """Seed of sequence ``sequence_id`` of a run with ``--seed base_seed`` (independent streams; depends on the id,
    not on the order, so ``--first-id 0 --sequences 20`` equals two runs of 10 with ids from 0 and 10)."""
    return int(np.random.SeedSequence([int(base_seed), int(sequence_id)]).generate_state(1)[0])


def run(args) -> int:
    from tqdm import tqdm

    from ..errors import Interrupted, UsageError

    w, h = _parse_size(args.size)
    if args.frames < 1:
        raise UsageError(f"--frames: need at least 1 frame, got {args.frames}")
    if args.sequences < 1:
        raise UsageError(f"--sequences: need at least 1, got {args.sequences}")
    if args.seed < 0:
        raise UsageError(f"--seed: must be ≥ 0, got {args.seed}")
    if args.first_id < 0 or args.first_id + args.sequences > 10000:
        raise UsageError("--first-id/--sequences: sequence ids must stay within 0…9999")
    try:  # the actor counts (and every other field) are checked before anything is written
        SynthConfig(frames=args.frames, width=w, height=h, seed=0, **_actor_counts(args)).validate()
    except ValueError as exc:
        raise UsageError(str(exc).replace("SynthConfig.", "--").replace("_", "-")) from None
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not args.overwrite:
        raise UsageError(f"--out: {out} is not empty (pass --overwrite to write into it)")
    check_writable_dir(out)
    total = args.sequences * args.frames
    t0 = time.perf_counter()
    written: list[str] = []
    # tqdm draws a bar on a terminal; in logs (disable=None off a TTY) one line per sequence is printed instead
    bar = tqdm(total=total, desc="synth", unit="frame", disable=None, dynamic_ncols=True)
    try:
        for k in range(args.sequences):
            sid = args.first_id + k
            cfg = SynthConfig(frames=args.frames, width=w, height=h, seed=sequence_seed(args.seed, sid),
                              **_actor_counts(args))
            bar.set_postfix_str(f"sequence {sid:04d} ({k + 1}/{args.sequences})")
            seq = generate_sequence(cfg, progress=lambda done, n: bar.update(1))
            write_sequence(seq, out, sid)
            written.append(f"{sid:04d}")
            if bar.disable:
                print(f"synth: sequence {sid:04d} written ({k + 1}/{args.sequences}, "
                      f"{time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    except KeyboardInterrupt:
        raise Interrupted(_interrupt_note(out / "training", written)) from None
    finally:
        bar.close()
    el = time.perf_counter() - t0
    print(f"wrote {args.sequences} sequence(s) × {args.frames} frames at {w}x{h} to {out / 'training'} "
          f"in {el:.1f} s ({total / el:.2f} frames/s overall)")
    return 0


def _interrupt_note(root: Path, written: list[str]) -> str:
    """One line for Ctrl-C: the sequences kept complete, and one left marked incomplete if the commit was cut."""
    kept = f"kept {len(written)} complete sequence(s) in {root}" + (f" ({', '.join(written)})" if written else "")
    cut = sorted(p.name.removeprefix(".incomplete_") for p in root.glob(".incomplete_*")) if root.is_dir() else []
    return kept + (f"; sequence(s) {', '.join(cut)} left marked incomplete (write again with --overwrite)"
                   if cut else "; the sequence in progress was not written")
