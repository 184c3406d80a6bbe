"""KITTI odometry sequences: ``<root>/sequences/NN/{image_0,image_1,image_2,image_3,velodyne}/``,
``sequences/NN/calib.txt`` (``P0``…``P3``, optional ``Tr``), optional ``sequences/NN/times.txt`` and
``<root>/poses/NN.txt`` (ground truth, 3×4 row-major ``world_from_cam`` of camera 0).

An odometry sequence is exposed with the interface of a tracking sequence (``calib``, ``poses``,
``image(frame, cam)``, ``frame_count``, ...) so every consumer of a raw drive or tracking sequence works on it:

* The project's camera ("camera 2" in the readers' API) is the odometry **left camera of the pair used**:
  ``image_2``/``image_3`` (colour) when present, else ``image_0``/``image_1`` (greyscale, read as three equal
  channels). ``calib.P2``/``P3`` are that pair's projections.
* Poses are camera-0 poses; camera 0 and the greyscale left camera coincide (P0 has no translation), so they are
  used as they are for the greyscale pair and moved to camera 2 (a translation) for the colour pair.
* No labels, no MOTS masks; velodyne scans only where ``velodyne/`` exists.
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path

import numpy as np

from ._text import numbered_files, parse_floats, read_lines, require_file

__all__ = ["KittiOdometry", "OdometrySequence", "read_odometry_calib"]

_KEYS = {"P0": 12, "P1": 12, "P2": 12, "P3": 12, "Tr": 12}


def read_odometry_calib(path, *, colour: bool):
    """``sequences/NN/calib.txt`` → :class:`~wamwarp.data.kitti.TrackingCalib` whose P2/P3 are the left/right
    camera of the pair used (``colour``: image_2/3, else image_0/1); ``Tr`` (velodyne → camera 0) becomes
    ``Tr_velo_cam`` with ``R_rect`` = identity (odometry images are rectified, camera 0 is the reference)."""
    from .kitti import TrackingCalib

    found: dict[str, np.ndarray] = {}
    for no, line in enumerate(read_lines(path, "odometry calib"), 1):
        tok = line.split()
        if not tok:
            continue
        key = tok[0].rstrip(":")
        if key not in _KEYS:
            continue
        vals = parse_floats(tok[1:], path, no, key)
        if vals.size != _KEYS[key] or not np.isfinite(vals).all():
            raise ValueError(f"{path}:{no}: {key}: expected {_KEYS[key]} finite numbers, got {vals.size}")
        found[key] = vals.reshape(3, 4)
    left, right = ("P2", "P3") if colour else ("P0", "P1")
    for k in (left, right):
        if k not in found:
            raise ValueError(f"{path}: no {k} line (the {'colour' if colour else 'greyscale'} stereo pair's "
                             f"projection); keys found: {sorted(found) or 'none'}")
    if found[left][0, 0] <= 0 or found[left][1, 1] <= 0:
        raise ValueError(f"{path}: {left} has non-positive focal length")
    return TrackingCalib(P2=found[left], P3=found[right], P0=found.get("P0"), P1=found.get("P1"),
                         R_rect=np.eye(3) if "Tr" in found else None, Tr_velo_cam=found.get("Tr"), path=Path(path))


class OdometrySequence:
    """One odometry sequence with the tracking-sequence interface (module docstring)."""

    labels = None
    mots = None

    def __init__(self, root: Path, sid: str):
        self.root = Path(root)
        self.sid = sid
        self.path = self.root / "sequences" / sid
        self.colour = (self.path / "image_2").is_dir() and (self.path / "image_3").is_dir()

    def __repr__(self) -> str:
        return f"OdometrySequence({str(self.root)!r}, {self.sid!r})"

    # ---------------------------------------------------------------- calibration and poses
    @cached_property
    def calib(self):
        return read_odometry_calib(self.path / "calib.txt", colour=self.colour)

    @property
    def has_calib(self) -> bool:
        return (self.path / "calib.txt").is_file()

    @cached_property
    def pose_source(self) -> Path | None:
        p = self.root / "poses" / f"{self.sid}.txt"
        return p if p.is_file() else None

    @cached_property
    def poses(self) -> np.ndarray | None:
        """``[N, 4, 4]`` world_from_cam of the project's camera, pose 0 = identity, or None without a pose file."""
        from .kitti import _to_camera2, read_pose_file

        if self.pose_source is None:
            return None
        poses = read_pose_file(self.pose_source)
        if self.colour:  # camera 0 → camera 2: a pure translation (cam2_from_cam0 from P2)
            poses = _to_camera2(poses, self.calib.cam_from_rect(2))
        return poses

    @cached_property
    def times(self) -> np.ndarray | None:
        """Seconds of each frame from ``times.txt`` or None."""
        p = self.path / "times.txt"
        if not p.is_file():
            return None
        return np.array([float(parse_floats(l.split(), p, no, "time")[0])
                         for no, l in enumerate(read_lines(p, "odometry times"), 1) if l.strip()])

    # ---------------------------------------------------------------- frames
    def image_dir(self, cam: int = 2) -> Path:
        """Folder of the project's camera ``cam`` (2 = left, 3 = right of the pair used)."""
        if cam not in (2, 3):
            raise ValueError(f"cam: an odometry sequence has the stereo pair 2 (left) and 3 (right), got {cam}")
        index = cam if self.colour else cam - 2
        return self.path / f"image_{index}"

    def image_frames(self, cam: int = 2) -> list[int]:
        return list(numbered_files(self.image_dir(cam), ".png"))

    def image_path(self, frame: int, cam: int = 2) -> Path:
        p = self.image_dir(cam) / f"{int(frame):06d}.png"
        if not p.is_file():
            raise FileNotFoundError(f"odometry sequence {self.sid}: no image for frame {frame} of camera {cam}: {p}")
        return p

    def image(self, frame: int, cam: int = 2) -> np.ndarray:
        """Float32 ``[H, W, 3]`` RGB in [0, 1] (greyscale as three equal channels)."""
        from .kitti import read_image

        return read_image(self.image_path(frame, cam))

    def velodyne_dir(self) -> Path:
        return self.path / "velodyne"

    def velodyne_frames(self) -> list[int]:
        return list(numbered_files(self.velodyne_dir(), ".bin"))

    def velodyne_path(self, frame: int) -> Path:
        return require_file(self.velodyne_dir() / f"{int(frame):06d}.bin", f"odometry sequence {self.sid} velodyne")

    def velodyne(self, frame: int) -> np.ndarray:
        from .kitti import read_velodyne

        return read_velodyne(self.velodyne_path(frame))

    @cached_property
    def frame_count(self) -> int:
        """Frames: the pose file fixes the count when present; left images must agree with it."""
        frames = self.image_frames(2)
        n_img = (frames[-1] + 1) if frames else 0
        if self.poses is not None:
            n = len(self.poses)
            if n_img > n:
                raise ValueError(f"odometry sequence {self.sid}: {self.image_dir(2)} references frame "
                                 f"{n_img - 1} but {self.pose_source} holds only {n} poses")
            return n
        return n_img


class KittiOdometry:
    """A KITTI odometry folder: ``root`` holds ``sequences/`` (and optionally ``poses/``), or is ``sequences/``
    itself."""

    def __init__(self, root):
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"KITTI odometry root not found: {root}")
        if root.name == "sequences" and not (root / "sequences").is_dir():
            root = root.parent
        if not (root / "sequences").is_dir():
            raise FileNotFoundError(f"{root}: not a KITTI odometry folder (no sequences/)")
        self.root = root

    def __repr__(self) -> str:
        return f"KittiOdometry({str(self.root)!r})"

    def sequence_ids(self) -> list[str]:
        d = self.root / "sequences"
        return sorted(e.name for e in d.iterdir() if e.is_dir() and e.name.isdigit() and
                      any((e / f"image_{i}").is_dir() for i in range(4)))

    def sequence(self, sid) -> OdometrySequence:
        sid = str(sid)
        ids = self.sequence_ids()
        if sid not in ids and sid.isdigit():  # "91" or "091"
            match = [s for s in ids if int(s) == int(sid)]
            sid = match[0] if match else sid
        if sid not in ids:
            raise KeyError(f"{self.root}: no odometry sequence {sid!r} (have {', '.join(ids) or 'none'})")
        return OdometrySequence(self.root, sid)

    def __iter__(self):
        return (self.sequence(s) for s in self.sequence_ids())
