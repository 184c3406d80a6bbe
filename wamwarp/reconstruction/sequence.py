"""Observed sequences for reconstruction: frames at the evaluation size, cameras in the project's pixel
convention, and the perception cues chosen for the data.

**Pixel conventions.** KITTI calibrations (and OpenCV) put pixel centres at integer coordinates: a point projects
to ``u = fx·x/z + cx`` and lands in the pixel whose *index* is ``round(u)``. The project's
:class:`~wamwarp.camera.Camera` and rasterizer put pixel centres at integer + 0.5 (pixel ``i`` covers
``[i, i+1)``, the gsplat convention). The conversion happens once, here, where calibrations enter: every
projection matrix ``P`` becomes ``A·P`` with ``A = [[1, 0, ½], [0, 1, ½], [0, 0, 1]]`` (so ``cx, cy`` gain ½ and
the stereo/velodyne translations ``P⁻¹[:, :3]·P[:, 3]`` are unchanged). A reduced evaluation size is
``cv2.resize(image, (W, H), interpolation=cv2.INTER_AREA)`` and, in the +½ convention, scales the continuous
image axes exactly: ``K ← diag(W/W₀, H/H₀, 1)·K``. Sequences written by ``wamwarp synth`` are rendered in the
project's convention already (``synth_meta/`` present) and are not shifted.

All perception providers run on the converted, resized view (:class:`EvalView`), so depth, flow and masks are
computed at the evaluation size with the converted intrinsics; providers that only read stored full-size
cues (exact depth/flow, MOTS masks) are resized (nearest, flow vectors scaled).
"""

from __future__ import annotations

import dataclasses
import warnings
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from ..camera import Camera
from ..errors import UsageError

__all__ = ["ObservedSequence", "EvalView", "open_sequence", "pixel_centre_calib", "in_pixel_convention",
           "KITTI_TO_PIXEL_CENTRE"]

KITTI_TO_PIXEL_CENTRE = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
"""Maps KITTI/OpenCV pixel coordinates (centres at integers) to the project's (centres at integer + ½)."""

_CUES = ("auto", "exact", "estimated")


def pixel_centre_calib(calib, *, shift: bool = True, scale: tuple[float, float] = (1.0, 1.0)):
    """A :class:`~wamwarp.data.kitti.TrackingCalib` with every projection in the project's pixel convention
    (``shift``: KITTI integer centres → +½) and scaled by ``scale = (sx, sy)`` to another image size.
    Rigid transforms (stereo baseline, velodyne, IMU) are unchanged."""
    A = np.diag([scale[0], scale[1], 1.0]) @ (KITTI_TO_PIXEL_CENTRE if shift else np.eye(3))
    fields = {k: (None if getattr(calib, k) is None else A @ getattr(calib, k)) for k in ("P0", "P1", "P2", "P3")}
    return dataclasses.replace(calib, **fields)


# ------------------------------------------------------------------------------------ the resized view
class EvalView:
    """A reader's sequence seen at the evaluation size in the project's pixel convention: the object every
    perception provider is given (same interface as a tracking sequence / raw drive)."""

    def __init__(self, base, size: tuple[int, int], *, shift: bool):
        self.base = base
        self.size = (int(size[0]), int(size[1]))
        self.native = _native_size(base)
        self.scale = (self.size[0] / self.native[0], self.size[1] / self.native[1])
        self.shift = shift
        self._images: dict = {}

    def __repr__(self) -> str:
        return f"EvalView({self.base!r}, {self.size[0]}x{self.size[1]})"

    def __getattr__(self, name):  # everything not resized is the reader's (velodyne, poses, paths, ...)
        if name == "base":
            raise AttributeError(name)
        return getattr(self.base, name)

    @cached_property
    def calib(self):
        return pixel_centre_calib(self.base.calib, shift=self.shift, scale=self.scale)

    @cached_property
    def labels(self):
        lab = getattr(self.base, "labels", None)
        if lab is None:
            return None
        sx, sy = self.scale
        return dataclasses.replace(lab, bbox=lab.bbox * np.array([sx, sy, sx, sy]))

    def image(self, frame: int, cam: int = 2) -> np.ndarray:
        """``[H, W, 3]`` float32 in [0, 1] at the evaluation size (INTER_AREA; cached)."""
        key = (int(frame), cam)
        if key not in self._images:
            img = self.base.image(frame, cam)
            if (img.shape[1], img.shape[0]) != self.size:
                img = cv2.resize(img, self.size, interpolation=cv2.INTER_AREA)
            self._images[key] = np.ascontiguousarray(np.clip(img, 0, 1), dtype=np.float32)
        return self._images[key]


def in_pixel_convention(base, size: tuple[int, int] | None = None) -> EvalView:
    """A KITTI reader's sequence (raw drive, tracking or odometry) as the perception providers and the
    rasterizer want it: calibration in the project's pixel convention (centres at integer + ½), at ``size``
    (default the images' own). Hand this, not the reader, to anything that projects, lifts or renders."""
    return EvalView(base, size or _native_size(base), shift=True)


def _native_size(base) -> tuple[int, int]:
    frames = base.image_frames(2)
    if not frames:
        raise UsageError(f"{base}: no camera images ({base.image_dir(2)})")
    p = base.image_path(frames[0], 2)
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise UsageError(f"{p}: cannot decode image")
    return img.shape[1], img.shape[0]


# ------------------------------------------------------------------------------------ resizing wrappers
class _ResizedDepth:
    """A depth provider whose maps are resized (nearest) to the evaluation size."""

    def __init__(self, inner, size):
        self.inner, self.size, self.name = inner, size, inner.name

    def depth(self, frame):
        dm = self.inner.depth(frame)
        if dm.depth.shape[::-1] == tuple(self.size):
            return dm
        d = cv2.resize(dm.depth, self.size, interpolation=cv2.INTER_NEAREST)
        return dataclasses.replace(dm, depth=d, valid=d > 0)


class _ResizedMasks:
    def __init__(self, inner, size):
        self.inner, self.size, self.name = inner, size, inner.name

    def masks(self, frame):
        m = self.inner.masks(frame)
        if m.ids.shape[::-1] == tuple(self.size):
            return m
        if m.ids.size == 0:
            return dataclasses.replace(m, ids=np.full(self.size[::-1], -1, np.int32))
        ids = cv2.resize(m.ids.astype(np.float32), self.size, interpolation=cv2.INTER_NEAREST).astype(np.int32)
        return dataclasses.replace(m, ids=ids)


class _ResizedFlow:
    def __init__(self, inner, size):
        self.inner, self.size, self.name = inner, size, inner.name

    def flow(self, frame, frame_next):
        f = self.inner.flow(frame, frame_next)
        h, w = f.flow.shape[:2]
        if (w, h) == tuple(self.size):
            return f
        s = np.array([self.size[0] / w, self.size[1] / h], np.float32)
        fl = cv2.resize(f.flow, self.size, interpolation=cv2.INTER_NEAREST) * s
        valid = cv2.resize(f.valid.astype(np.uint8), self.size, interpolation=cv2.INTER_NEAREST) > 0
        return dataclasses.replace(f, flow=fl, valid=valid, backward=None)


class _PrecomputedMotionMasks:
    """Motion segmentation run once over the whole range (its tracking needs consecutive frames); frames whose
    flow baseline would leave the sequence (or, causal, precede the first frame) get no objects."""

    def __init__(self, seg, frames, frame_count, size):
        self.seg, self.frames, self.size = seg, list(frames), size
        self.name = seg.name
        causal = getattr(seg, "causal", False)
        self.first_ok = self.frames[0] + seg.baseline if causal else self.frames[0]
        self.last_ok = frame_count - 1 if causal else frame_count - 1 - seg.baseline
        self._done = False

    def masks(self, frame):
        from ..perception.cues import InstanceMasks

        if not self._done:
            self.seg.run([f for f in self.frames if self.first_ok <= f <= self.last_ok])
            self._done = True
        if not self.first_ok <= frame <= self.last_ok or frame not in self.seg._out:
            return InstanceMasks(ids=np.full(self.size[::-1], -1, np.int32), track_ids=np.zeros(0, np.int64),
                                 categories=[], scores=np.zeros(0), provider=self.name, frame=frame)
        return self.seg.masks(frame)


# ------------------------------------------------------------------------------------ the sequence
class ObservedSequence:
    """Frames, cameras and cues of one sequence at the evaluation size (see :func:`open_sequence`).

    Attributes:
        frames: the frame indices to reconstruct (the data's numbering), increasing.
        size: ``(W, H)`` evaluation size; kind: ``kitti_raw`` | ``kitti_tracking`` | ``kitti_odometry`` |
            ``synthetic``; name: drive / sequence id; view: the :class:`EvalView` the providers read;
        providers: ``{cue: provider name}`` for ``depth`` (initialisation), ``depth_target`` (depth loss),
            ``ego``, ``masks``, ``flow``.
    """

    def __init__(self, *, view: EvalView, kind: str, name: str, frames: list[int], poses: np.ndarray,
                 depth_init, depth_target, masks, flow, ego_name: str, data_root: Path):
        self.view, self.kind, self.name, self.frames = view, kind, name, list(frames)
        self.size = view.size
        self.data_root = data_root
        self._poses = poses
        self.depth_init, self.depth_target, self.mask_provider, self.flow_provider = depth_init, depth_target, masks, flow
        self.providers = {"depth": depth_init.name, "depth_target": depth_target.name, "ego": ego_name,
                          "masks": masks.name if masks is not None else "none", "flow": flow.name}
        self._cache: dict = {}

    def __repr__(self) -> str:
        return (f"ObservedSequence({self.kind} {self.name!r}, frames {self.frames[0]}–{self.frames[-1]}, "
                f"{self.size[0]}x{self.size[1]})")

    # ---------------------------------------------------------------- per frame
    def _check(self, t: int) -> int:
        t = int(t)
        if t not in self.frames:
            raise ValueError(f"frame {t} is not among the sequence's frames {self.frames[0]}–{self.frames[-1]}")
        return t

    @property
    def K(self) -> np.ndarray:
        """``[3, 3]`` intrinsics at the evaluation size, project convention (pixel centres at integer + ½)."""
        return self.view.calib.K2

    def world_from_cam(self, t: int) -> np.ndarray:
        return self._poses[self._check(t)].copy()

    def camera(self, t: int) -> Camera:
        """:class:`~wamwarp.camera.Camera` of frame ``t`` at the evaluation size."""
        return Camera(K=self.K, width=self.size[0], height=self.size[1], world_from_cam=self.world_from_cam(t),
                      near=0.2, far=5e3)

    def image(self, t: int) -> np.ndarray:
        """``[H, W, 3]`` float32 in [0, 1] (greyscale as three equal channels)."""
        return self.view.image(self._check(t), 2)

    def _cached(self, key, fn):
        if key not in self._cache:
            self._cache[key] = fn()
        return self._cache[key]

    def depth(self, t: int):
        """DepthMap used to initialise Gaussians (dense where the provider completes)."""
        t = self._check(t)
        return self._cached(("depth", t), lambda: self.depth_init.depth(t))

    def target_depth(self, t: int):
        """DepthMap the optional depth loss compares with (sparse lidar on raw drives)."""
        t = self._check(t)
        if self.depth_target is self.depth_init:
            return self.depth(t)
        return self._cached(("depth_target", t), lambda: self.depth_target.depth(t))

    def masks(self, t: int):
        """InstanceMasks with identities at frame ``t`` (``ids`` −1 = static)."""
        from ..perception.cues import InstanceMasks

        t = self._check(t)
        if self.mask_provider is None:
            return InstanceMasks(ids=np.full(self.size[::-1], -1, np.int32), track_ids=np.zeros(0, np.int64),
                                 categories=[], scores=np.zeros(0), provider="none", frame=t)
        return self._cached(("masks", t), lambda: self.mask_provider.masks(t))

    def flow(self, t: int, t2: int):
        return self._cached(("flow", t, t2), lambda: self.flow_provider.flow(self._check(t), self._check(t2)))


def _parse_frames(frames, count: int, what: str) -> list[int]:
    if frames is None:
        return list(range(count))
    try:
        a, b = (int(frames[0]), int(frames[1]))
    except (TypeError, ValueError, IndexError):
        raise UsageError(f"frames: expected (first, last), got {frames!r}") from None
    if a < 0 or b < a:
        raise UsageError(f"frames: need 0 ≤ first ≤ last, got {a}-{b}")
    if b >= count:
        raise UsageError(f"frames: {a}-{b} outside {what}, which has frames 0-{count - 1}")
    return list(range(a, b + 1))


def open_sequence(data_root, *, drive: str | None = None, sequence: str | None = None, frames=None,
                  size: tuple[int, int] | None = None, cues: str = "auto", causal_masks: bool = False,
                  device=None) -> ObservedSequence:
    """Open a KITTI raw drive (``drive``), a KITTI tracking / ``wamwarp synth`` sequence or a KITTI odometry
    sequence (``sequence``) for reconstruction.

    Args:
        data_root: a raw date folder, a tracking folder (``training/`` or its parent), or an odometry folder
            (holding ``sequences/``).
        frames: ``(first, last)`` inclusive, in the data's numbering (default: all).
        size: ``(W, H)`` evaluation size (default: the images' own).
        cues: ``auto`` (exact cues where the data has them, else estimated), ``exact`` (synthetic ground truth:
            depth_gt, flow_gt, instances; fails elsewhere) or ``estimated`` (stereo/lidar depth, DIS flow,
            motion segmentation even where exact cues exist).
        causal_masks: motion segmentation of frame t reads only frames ≤ t (flow t → t−3; the first 3 frames get
            no objects) — what a streaming predictor may use; the default pairs t with t+3 (batch reconstruction).

    Cues chosen (written into ``providers``): raw drives — lidar depth (+completion for the initialisation),
    oxts poses or lidar ICP, motion segmentation, DIS flow; odometry — stereo SGBM depth, the given poses,
    motion segmentation, DIS flow; tracking — lidar (or stereo) depth, pose files, KITTI-MOTS masks (or label
    boxes refined by depth), DIS flow; synthetic — exact depth, poses, instances and flow (``cues="exact"``) or
    stereo depth, motion segmentation and DIS flow (``cues="estimated"``).

    Raises :class:`~wamwarp.errors.UsageError` naming the argument or file for a missing folder, drive or
    sequence, frames outside the data, a non-positive size, missing calibration, scans or images.
    """
    from ..data._kitti_odometry import KittiOdometry
    from ..data.kitti import KittiRaw, KittiTracking

    if cues not in _CUES:
        raise UsageError(f"cues: one of {_CUES}, got {cues!r}")
    root = Path(data_root)
    if not root.is_dir():
        raise UsageError(f"--data: folder not found: {root}")
    if (drive is None) == (sequence is None):
        raise UsageError("give exactly one of drive (KITTI raw) or sequence (tracking / odometry / synth)")
    try:
        if drive is not None:
            base, kind, name = KittiRaw(root).drive(drive), "kitti_raw", drive
        elif (root / "sequences").is_dir() or root.name == "sequences":
            base, kind = KittiOdometry(root).sequence(sequence), "kitti_odometry"
            name = base.sid
        else:
            base = KittiTracking(root).sequence(sequence)
            name = base.sid
            kind = "synthetic" if (base.root / "synth_meta" / f"{base.sid}.json").is_file() else "kitti_tracking"
    except (KeyError, FileNotFoundError) as exc:
        raise UsageError(str(exc).strip('"')) from None
    if not base.has_calib:
        raise UsageError(f"{base}: no calibration file (calib_cam_to_cam.txt / calib/SSSS.txt / calib.txt)")
    try:
        count = int(base.frame_count)
        base.calib  # noqa: B018  (parse now: a corrupt calibration fails before any work)
    except (ValueError, FileNotFoundError) as exc:
        raise UsageError(str(exc)) from None
    frame_list = _parse_frames(frames, count, f"{kind} {name}")
    have = set(base.image_frames(2))
    missing = [f for f in frame_list if f not in have]
    if missing:
        raise UsageError(f"{base.image_dir(2)}: no image for frames {missing[:5]}{' …' if len(missing) > 5 else ''}")
    native = _native_size(base)
    if size is None:
        size = native
    if len(size) != 2 or int(size[0]) <= 0 or int(size[1]) <= 0:
        raise UsageError(f"size: width and height must be positive, got {size}")
    view = EvalView(base, (int(size[0]), int(size[1])), shift=(kind != "synthetic"))
    if cues == "exact" and kind != "synthetic":
        raise UsageError(f"cues='exact' needs a synthetic sequence (depth_gt/, flow_gt/); {name} is {kind}")
    exact = kind == "synthetic" and cues in ("auto", "exact")
    return _build(view, kind, name, frame_list, count, exact, root, device, causal_masks=causal_masks)


def _build(view, kind, name, frame_list, count, exact, root, device, *, causal_masks: bool = False) -> ObservedSequence:
    from ..perception.depth import ExactDepth, LidarDepth, StereoDepth
    from ..perception.ego import LidarICP, SequencePoses
    from ..perception.flow import DisFlow, ExactFlow
    from ..perception.masks import BoxDepthMasks, MotionSegmentation, MotsMaskProvider

    size = view.size
    base = view.base
    has_lidar = bool(base.velodyne_frames())
    has_right = bool(base.image_frames(3))
    # depth
    if exact:
        depth_init = depth_target = _ResizedDepth(ExactDepth(view), size)
    elif has_lidar and kind != "synthetic":
        missing = [f for f in frame_list if f not in set(base.velodyne_frames())]
        if missing:
            raise UsageError(f"{base.velodyne_dir()}: no velodyne scan for frames {missing[:5]}")
        try:
            view.calib.velo_to_cam2  # noqa: B018
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        depth_init, depth_target = LidarDepth(view, dense=True, size=size), LidarDepth(view, size=size)
    elif has_right:
        depth_init = depth_target = StereoDepth(view, num_disparities=max(16, 16 * round(128 * view.scale[0] / 16)))
    else:
        raise UsageError(f"{base}: no depth source (no velodyne scans, no right-camera images for stereo)")
    # ego poses
    if base.poses is not None:
        ego = SequencePoses(view)
        poses, ego_name = np.asarray(base.poses, np.float64), ego.name
    elif has_lidar:
        last = min(count - 1, frame_list[-1] + 3)
        icp = LidarICP(view, device=device)
        rel = icp.poses(list(range(frame_list[0], last + 1))).world_from_cam
        poses = np.tile(np.eye(4), (count, 1, 1))  # world = camera frame of the first reconstructed frame
        poses[frame_list[0]:last + 1] = rel
        ego_name = icp.name
    else:
        raise UsageError(f"{base}: no ego poses (no pose file, no oxts, no velodyne for ICP)")
    # flow
    flow = _ResizedFlow(ExactFlow(view), size) if exact else DisFlow(view, preset="medium")
    # masks
    area = size[0] * size[1] / (1242 * 375)
    if exact or (kind == "kitti_tracking" and base.mots is not None):
        masks = _ResizedMasks(MotsMaskProvider(view), size)
    elif kind == "kitti_tracking" and base.labels is not None:
        masks = BoxDepthMasks(view, depth_target, size=size)
    else:
        seg = MotionSegmentation(view, depth_init, DisFlow(view, preset="medium"), poses,
                                 min_area=max(50, int(800 * area)), causal=causal_masks)
        masks = _PrecomputedMotionMasks(seg, frame_list, count, size)
        if not causal_masks and frame_list[-1] > masks.last_ok:
            warnings.warn(f"motion segmentation needs frame t+{seg.baseline}: frames after {masks.last_ok} get no "
                          f"objects", stacklevel=3)
    return ObservedSequence(view=view, kind=kind, name=name, frames=frame_list, poses=poses, depth_init=depth_init,
                            depth_target=depth_target, masks=masks, flow=flow, ego_name=ego_name, data_root=root)
