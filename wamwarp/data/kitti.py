"""KITTI readers: tracking (labels, calib, poses, oxts, images, velodyne), KITTI-MOTS, KITTI raw.

Conventions (the project's, DESIGN.md):

* Camera frame: the **rectified camera-2 frame** (left colour camera; OpenCV axes x right, y down, z forward).
  KITTI labels give 3D boxes in the rectified camera-0 frame; camera 2 differs from it by a pure translation
  (``P2[:, 3] / fx``, about 6 cm), see :meth:`TrackingCalib.cam2_from_rect`.
* World frame of a sequence = camera-2 frame of its first frame.  Every pose array returned here is
  ``world_from_cam`` ``[N, 4, 4]`` for camera 2, normalised so that pose 0 is the identity.
* Pose sources, in order of preference: ``poses_orbslam3/SSSS.txt`` (stereo ORB-SLAM3 on image_02/image_03, so
  already camera 2), ``poses/SSSS.txt`` (odometry-style files, e.g. the synthetic generator's; camera 2),
  ``oxts/SSSS.txt`` (GPS/IMU, converted by the devkit rule, :func:`oxts_to_poses`).  A pose file whose camera
  is another one must be converted in :func:`_to_camera2` — the only place that knows about pose cameras.
* Lengths in metres, angles in radians, pixel coordinates with the OpenCV continuous convention.

Public API (one import path per symbol)::

    read_tracking_labels(path) -> TrackingLabels
    read_tracking_calib(path)  -> TrackingCalib
    read_pose_file(path)       -> [N, 4, 4]
    read_oxts(path_or_folder)  -> Oxts          ; oxts_to_poses(oxts, imu_to_cam) -> [N, 4, 4]
    read_velodyne(path)        -> [P, 4] float32 (x, y, z, reflectance)
    read_depth_png(path), read_flow_png(path)   (KITTI depth/flow pngs: the synthetic depth_gt/, flow_gt/)
    KittiTracking(root)        .sequence_ids() / .sequence(sid) -> TrackingSequence
    read_mots_txt(path), decode_rle(...), read_mots_png(path)   (KITTI-MOTS)
    KittiRaw(root)             .drive_ids() / .drive(did) -> RawDrive; read_raw_calib(date_folder)
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

# Re-exported: this module is the one public import path.  The layers below it (_readers, _mots, _kitti_raw)
# never import this module, so the imports are plain module-level ones.
from ._kitti_raw import KittiRaw, RawCalib, RawDrive, read_raw_calib
from ._mots import MotsMasks, decode_rle, encode_rle, read_mots_png, read_mots_png_folder, read_mots_txt
from ._readers import (
    PART_NONE, Oxts, TrackingCalib, oxts_to_poses, read_depth_png, read_flow_png, read_image, read_oxts,
    read_part_png, read_pose_file, read_tracking_calib, read_velodyne,
)
from ._text import numbered_files, parse_floats, parse_int, read_lines

__all__ = [
    "TrackingLabels",
    "read_tracking_labels",
    "TrackingCalib",
    "read_tracking_calib",
    "read_pose_file",
    "Oxts",
    "read_oxts",
    "oxts_to_poses",
    "read_velodyne",
    "read_image",
    "read_depth_png",
    "read_flow_png",
    "read_part_png",
    "PART_NONE",
    "KittiTracking",
    "TrackingSequence",
    "KITTI_CLASSES",
    "incomplete_marker",
    # re-exported from the MOTS / raw helpers (defined in private modules, one public path: here)
    "MotsMasks",
    "read_mots_txt",
    "read_mots_png",
    "decode_rle",
    "encode_rle",
    "RawCalib",
    "read_raw_calib",
    "KittiRaw",
    "RawDrive",
]

KITTI_CLASSES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc", "DontCare")


# ============================================================================================ tracking labels
@dataclass(frozen=True)
class TrackingLabels:
    """KITTI tracking labels, one row per label line (DontCare rows kept; see :meth:`without_dontcare`).

    Attributes (M rows):
        frame ``[M] int64`` frame index; track_id ``[M] int64`` (−1 for DontCare);
        cls ``[M] str`` class name (``KITTI_CLASSES``); truncated ``[M] float64`` (tracking: 0/1/2 level,
        object benchmark: fraction); occluded ``[M] int64`` (0 visible … 3 unknown);
        alpha ``[M]`` observation angle (rad); bbox ``[M, 4]`` 2D box (left, top, right, bottom) in pixels of
        image 2; dims ``[M, 3]`` (h, w, l) metres; location ``[M, 3]`` bottom centre of the 3D box in the
        rectified camera-0 frame (metres, as KITTI); rotation_y ``[M]`` yaw about the camera y axis (rad);
        score ``[M]`` detection score, NaN when the file has none.
        path: the file read.
    """

    frame: np.ndarray
    track_id: np.ndarray
    cls: np.ndarray
    truncated: np.ndarray
    occluded: np.ndarray
    alpha: np.ndarray
    bbox: np.ndarray
    dims: np.ndarray
    location: np.ndarray
    rotation_y: np.ndarray
    score: np.ndarray
    path: Path | None = None

    def __len__(self) -> int:
        return int(self.frame.shape[0])

    @property
    def is_dontcare(self) -> np.ndarray:
        """``[M] bool``: rows of class DontCare."""
        return self.cls == "DontCare"

    def select(self, mask) -> "TrackingLabels":
        """Rows where ``mask`` (bool ``[M]`` or index array) holds."""
        fields = {k: getattr(self, k)[mask] for k in _LABEL_FIELDS}
        return TrackingLabels(**fields, path=self.path)

    def without_dontcare(self) -> "TrackingLabels":
        return self.select(~self.is_dontcare)

    def at_frame(self, frame: int) -> "TrackingLabels":
        return self.select(self.frame == frame)

    def track_ids(self) -> np.ndarray:
        """Sorted distinct track ids other than −1."""
        ids = np.unique(self.track_id)
        return ids[ids >= 0]

    def centers(self) -> np.ndarray:
        """``[M, 3]`` geometric 3D box centres (camera-0 rect frame): the bottom centre raised by h/2 (−y)."""
        c = self.location.copy()
        c[:, 1] -= self.dims[:, 0] / 2
        return c

    def corners(self) -> np.ndarray:
        """``[M, 8, 3]`` 3D box corners in the rectified camera-0 frame (devkit order: bottom 4, then top 4)."""
        h, w, l = self.dims[:, 0], self.dims[:, 1], self.dims[:, 2]
        x = np.stack([l / 2, l / 2, -l / 2, -l / 2, l / 2, l / 2, -l / 2, -l / 2], -1)
        y = np.stack([np.zeros_like(h)] * 4 + [-h] * 4, -1)
        z = np.stack([w / 2, -w / 2, -w / 2, w / 2, w / 2, -w / 2, -w / 2, w / 2], -1)
        c, s = np.cos(self.rotation_y)[:, None], np.sin(self.rotation_y)[:, None]
        xr = c * x + s * z
        zr = -s * x + c * z
        return np.stack([xr, y, zr], -1) + self.location[:, None, :]


_LABEL_FIELDS = ("frame", "track_id", "cls", "truncated", "occluded", "alpha", "bbox", "dims", "location",
                 "rotation_y", "score")


def read_tracking_labels(path) -> TrackingLabels:
    """Read a KITTI tracking label file ``label_02/SSSS.txt``.

    Line format: ``frame track_id type truncated occluded alpha l t r b h w l x y z rotation_y [score]``
    (17 or 18 fields).  Empty lines are skipped; a short or non-numeric line raises ValueError naming file
    and line.  An empty file gives zero rows.
    """
    lines = read_lines(path, "tracking labels")
    frame, tid, cls, nums, score = [], [], [], [], []
    for no, line in enumerate(lines, 1):
        tok = line.split()
        if not tok:
            continue
        if len(tok) not in (17, 18):
            raise ValueError(f"{path}:{no}: expected 17 or 18 fields (frame id type trunc occ alpha bbox[4] "
                             f"dims[3] loc[3] rot_y [score]), got {len(tok)}")
        frame.append(parse_int(tok[0], path, no, "frame"))
        tid.append(parse_int(tok[1], path, no, "track id"))
        cls.append(tok[2])
        nums.append(parse_floats(tok[3:17], path, no, "label field"))
        score.append(float(parse_floats(tok[17:18], path, no, "score")[0]) if len(tok) == 18 else np.nan)
        if frame[-1] < 0:
            raise ValueError(f"{path}:{no}: negative frame index {frame[-1]}")
        if tid[-1] < -1:
            raise ValueError(f"{path}:{no}: track id {tid[-1]} (ids are ≥ 0, or −1 for DontCare)")
    n = np.array(nums, dtype=np.float64).reshape(-1, 14)
    if n.size and not np.isfinite(n).all():
        bad = int(np.nonzero(~np.isfinite(n).all(1))[0][0])
        raise ValueError(f"{path}: a label line holds NaN/inf (row {bad + 1} of the non-empty lines)")
    return TrackingLabels(
        frame=np.array(frame, dtype=np.int64),
        track_id=np.array(tid, dtype=np.int64),
        cls=np.array(cls, dtype=object).astype(str) if cls else np.zeros(0, dtype="<U14"),
        truncated=n[:, 0].copy(),
        occluded=n[:, 1].astype(np.int64),
        alpha=n[:, 2].copy(),
        bbox=n[:, 3:7].copy(),
        dims=n[:, 7:10].copy(),
        location=n[:, 10:13].copy(),
        rotation_y=n[:, 13].copy(),
        score=np.array(score, dtype=np.float64),
        path=Path(path),
    )


# ============================================================================================ dataset
_POSE_DIRS = ("poses_orbslam3", "poses")


def incomplete_marker(split_root, sid: str) -> Path:
    """``<split>/.incomplete_SSSS``: a writer (``wamwarp synth``) holds it while it replaces sequence ``SSSS``;
    left behind, it marks a sequence whose write was interrupted (readers refuse it, ``inspect`` reports it)."""
    return Path(split_root) / f".incomplete_{sid}"


class TrackingSequence:
    """One KITTI tracking sequence; every part is read lazily on first access and cached.

    Attributes / properties:
        sid: "0000"…; root: the ``training`` folder.
        labels: TrackingLabels or None (no ``label_02/SSSS.txt``).
        calib: TrackingCalib (FileNotFoundError when ``calib/SSSS.txt`` is missing).
        poses: ``[N, 4, 4]`` camera-2 world_from_cam, pose 0 = identity, or None; pose_source says which file.
        mots: KITTI-MOTS masks from ``instances_txt/SSSS.txt`` (or ``instances/SSSS/*.png``) or None.
        frame_count: number of frames (poses, else oxts, else the largest frame index seen + 1).
        image_frames(cam): frame indices that have an image; image_path(frame, cam); image(frame, cam).
        velodyne_frames(); velodyne_path(frame); velodyne(frame).
    """

    def __init__(self, root: Path, sid: str):
        self.root = Path(root)
        self.sid = sid

    def __repr__(self) -> str:
        return f"TrackingSequence({self.root}, {self.sid!r})"

    # ---------------------------------------------------------------- files
    @cached_property
    def labels(self) -> TrackingLabels | None:
        p = self.root / "label_02" / f"{self.sid}.txt"
        return read_tracking_labels(p) if p.is_file() else None

    @cached_property
    def calib(self) -> TrackingCalib:
        return read_tracking_calib(self.root / "calib" / f"{self.sid}.txt")

    @property
    def has_calib(self) -> bool:
        return (self.root / "calib" / f"{self.sid}.txt").is_file()

    @cached_property
    def pose_source(self) -> Path | None:
        """The file poses come from (``poses_orbslam3/``, ``poses/`` or ``oxts/``), None if there is none."""
        for d in _POSE_DIRS:
            p = self.root / d / f"{self.sid}.txt"
            if p.is_file():
                return p
        p = self.root / "oxts" / f"{self.sid}.txt"
        return p if p.is_file() else None

    @cached_property
    def poses(self) -> np.ndarray | None:
        src = self.pose_source
        if src is None:
            return None
        if src.parent.name == "oxts":
            return oxts_to_poses(read_oxts(src), self.calib.imu_to_cam2)
        # ORB-SLAM3 (stereo on image_02/03) and odometry-style files are camera-2 poses already.
        return read_pose_file(src)

    @cached_property
    def oxts(self) -> Oxts | None:
        p = self.root / "oxts" / f"{self.sid}.txt"
        return read_oxts(p) if p.is_file() else None

    @cached_property
    def mots(self):
        p = self.root / "instances_txt" / f"{self.sid}.txt"
        if p.is_file():
            return read_mots_txt(p)
        d = self.root / "instances" / self.sid
        if d.is_dir():
            return read_mots_png_folder(d)
        return None

    # ---------------------------------------------------------------- frames
    def image_dir(self, cam: int = 2) -> Path:
        return self.root / f"image_{cam:02d}" / self.sid

    @cached_property
    def _images(self) -> dict[int, dict[int, Path]]:
        return {}

    def image_frames(self, cam: int = 2) -> list[int]:
        """Frame indices that have an image file for camera ``cam``."""
        return list(self._image_files(cam))

    def _image_files(self, cam: int) -> dict[int, Path]:
        if cam not in self._images:
            self._images[cam] = numbered_files(self.image_dir(cam), ".png")
        return self._images[cam]

    def image_path(self, frame: int, cam: int = 2) -> Path:
        """Path of ``image_0{cam}/SSSS/NNNNNN.png`` (FileNotFoundError if absent)."""
        p = self.image_dir(cam) / f"{int(frame):06d}.png"
        if not p.is_file():
            raise FileNotFoundError(f"sequence {self.sid}: no image for frame {frame} of camera {cam}: {p}")
        return p

    def image(self, frame: int, cam: int = 2) -> np.ndarray:
        """Float32 ``[H, W, 3]`` RGB in [0, 1], loaded now (not cached)."""
        return read_image(self.image_path(frame, cam))

    def velodyne_dir(self) -> Path:
        return self.root / "velodyne" / self.sid

    def velodyne_frames(self) -> list[int]:
        return list(numbered_files(self.velodyne_dir(), ".bin"))

    def velodyne_path(self, frame: int) -> Path:
        p = self.velodyne_dir() / f"{int(frame):06d}.bin"
        if not p.is_file():
            raise FileNotFoundError(f"sequence {self.sid}: no velodyne scan for frame {frame}: {p}")
        return p

    def velodyne(self, frame: int) -> np.ndarray:
        return read_velodyne(self.velodyne_path(frame))

    def depth_gt_path(self, frame: int) -> Path:
        """``depth_gt/SSSS/NNNNNN.png`` (exact depth of synthetic sequences; FileNotFoundError if absent)."""
        p = self.root / "depth_gt" / self.sid / f"{int(frame):06d}.png"
        if not p.is_file():
            raise FileNotFoundError(f"sequence {self.sid}: no exact depth for frame {frame}: {p}")
        return p

    def flow_gt_path(self, frame: int) -> Path:
        """``flow_gt/SSSS/NNNNNN.png``: exact flow frame → frame + 1 (synthetic sequences)."""
        p = self.root / "flow_gt" / self.sid / f"{int(frame):06d}.png"
        if not p.is_file():
            raise FileNotFoundError(f"sequence {self.sid}: no exact flow {frame}→{frame + 1}: {p}")
        return p

    @cached_property
    def frame_count(self) -> int:
        """Frames of the sequence, checked for agreement between sources.

        The pose file (or oxts) fixes the count when present; labels, MOTS masks, images and scans must not
        reference a frame beyond it, and a complete image folder (frames 0..K−1 contiguous) must hold exactly
        that many.  Without poses/oxts: the largest frame index seen + 1.
        """
        fixed_by, n = None, None
        if self.poses is not None:
            fixed_by, n = self.pose_source, len(self.poses)
        elif self.oxts is not None:
            fixed_by, n = self.root / "oxts" / f"{self.sid}.txt", len(self.oxts)
        seen: list[tuple[int, str]] = []
        if self.labels is not None and len(self.labels):
            seen.append((int(self.labels.frame.max()), str(self.labels.path)))
        if self.mots is not None and len(self.mots):
            seen.append((int(self.mots.frame.max()), str(self.mots.path)))
        for cam in (2, 3):
            frames = self.image_frames(cam)
            if frames:
                seen.append((frames[-1], str(self.image_dir(cam))))
                if n is not None and frames[0] == 0 and len(frames) == frames[-1] + 1 and len(frames) != n:
                    raise ValueError(f"sequence {self.sid}: {self.image_dir(cam)} holds {len(frames)} frames but "
                                     f"{fixed_by} holds {n}")
        vf = self.velodyne_frames()
        if vf:
            seen.append((vf[-1], str(self.velodyne_dir())))
        if n is None:
            return max((f for f, _ in seen), default=-1) + 1
        for last, src in seen:
            if last >= n:
                raise ValueError(f"sequence {self.sid}: {src} references frame {last} but {fixed_by} holds only "
                                 f"{n} frames")
        return n


class KittiTracking:
    """A KITTI tracking dataset folder.

    ``root`` is either the ``training`` (or ``testing``) folder itself — one holding ``label_02``, ``calib``,
    ``image_02``, ... — or a folder containing ``training/``.
    """

    _PARTS = ("label_02", "calib", "image_02", "image_03", "velodyne", "oxts", "instances_txt", "instances",
              *_POSE_DIRS)

    def __init__(self, root):
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"KITTI tracking root not found: {root}")
        if not any((root / p).exists() for p in self._PARTS) and (root / "training").is_dir():
            root = root / "training"
        if not any((root / p).exists() for p in self._PARTS):
            raise FileNotFoundError(f"{root}: not a KITTI tracking folder (none of {', '.join(self._PARTS)})")
        self.root = root

    def __repr__(self) -> str:
        return f"KittiTracking({str(self.root)!r})"

    def sequence_ids(self) -> list[str]:
        """Sorted sequence ids ("0000", ...) found in any part of the folder."""
        ids: set[str] = set()
        for part in self._PARTS:
            d = self.root / part
            if not d.is_dir():
                continue
            for e in d.iterdir():
                stem = e.stem if e.is_file() else e.name
                if stem.isdigit() and (e.suffix == ".txt" or e.is_dir()):
                    ids.add(stem)
        return sorted(ids)

    def sequence(self, sid, *, allow_incomplete: bool = False) -> TrackingSequence:
        """Sequence ``sid``; ValueError when an interrupted write left it incomplete (see
        :func:`incomplete_marker`) unless ``allow_incomplete`` (``inspect`` reports such sequences)."""
        sid = f"{int(sid):04d}" if str(sid).isdigit() else str(sid)
        if sid not in self.sequence_ids():
            raise KeyError(f"{self.root}: no sequence {sid!r} (have {', '.join(self.sequence_ids()) or 'none'})")
        marker = incomplete_marker(self.root, sid)
        if marker.exists() and not allow_incomplete:
            raise ValueError(f"{self.root}: sequence {sid} is incomplete (an interrupted write left {marker.name}); "
                             "write it again (wamwarp synth --overwrite)")
        return TrackingSequence(self.root, sid)

    def __iter__(self):
        return (self.sequence(s) for s in self.sequence_ids())

