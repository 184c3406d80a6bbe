"""KITTI raw drives: ``<date>/calib_*.txt`` and ``<date>/<drive>/{image_0x,oxts,velodyne_points}/...``.

Public names are re-exported by :mod:`wamwarp.data.kitti`.  A raw drive is converted to the same records as a
tracking sequence: :meth:`RawCalib.to_tracking_calib` gives a :class:`TrackingCalib` (P_rect_0i → Pi,
R_rect_00 → R_rect, velo_to_cam and imu_to_velo as 3×4), poses are camera-2 world_from_cam from oxts when
``oxts/data`` exists (devkit rule), else None (estimate them: :mod:`wamwarp.perception.ego`).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from functools import cached_property
from pathlib import Path

import numpy as np

from .._checks import check_intrinsics, check_projection, check_rotation
from ._readers import TrackingCalib, oxts_to_poses, read_image, read_oxts, read_velodyne
from ._text import numbered_files, read_lines, require_file


def _read_key_values(path, what: str) -> dict[str, tuple[np.ndarray | str, int]]:
    """``key: v v v`` lines → {key: (float array, or the raw string when not numeric, line number)}."""
    out = {}
    for no, line in enumerate(read_lines(path, what), 1):
        if not line.strip():
            continue
        if ":" not in line:
            raise ValueError(f"{path}:{no}: expected 'key: values'")
        key, rest = line.split(":", 1)
        try:
            out[key.strip()] = (np.array([float(t) for t in rest.split()], dtype=np.float64), no)
        except ValueError:
            out[key.strip()] = (rest.strip(), no)  # e.g. calib_time
    return out


def _where(kv, key, path) -> str:
    """``file:line: key`` of a key read by :func:`_read_key_values` (for error messages)."""
    return f"{path}:{kv[key][1]}: {key}"


def _get(kv, key, size, path) -> np.ndarray:
    if key not in kv:
        raise ValueError(f"{path}: no {key} line")
    v, no = kv[key]
    if isinstance(v, str):
        raise ValueError(f"{path}:{no}: {key}: {v!r} is not a list of numbers")
    if v.size != size:
        raise ValueError(f"{path}:{no}: {key}: expected {size} numbers, got {v.size}")
    if not np.isfinite(v).all():
        raise ValueError(f"{path}:{no}: {key}: holds NaN/inf")
    return v


@dataclass(frozen=True)
class RawCalib:
    """Calibration of a KITTI raw date folder.

    Attributes:
        P_rect ``{i: [3, 4]}`` rectified projections of cameras 0..3; R_rect_00 ``[3, 3]``;
        S_rect ``{i: (width, height)}`` rectified image sizes; K ``{i: [3, 3]}``, D ``{i: [5]}`` unrectified
        intrinsics and distortion; velo_to_cam ``[4, 4]`` (velodyne → unrectified camera 0);
        imu_to_velo ``[4, 4]`` or None when calib_imu_to_velo.txt is missing.
    """

    P_rect: dict
    R_rect_00: np.ndarray
    S_rect: dict
    K: dict
    D: dict
    velo_to_cam: np.ndarray
    imu_to_velo: np.ndarray | None
    folder: Path

    def to_tracking_calib(self) -> TrackingCalib:
        return TrackingCalib(
            P0=self.P_rect.get(0), P1=self.P_rect.get(1), P2=self.P_rect[2], P3=self.P_rect.get(3),
            R_rect=self.R_rect_00, Tr_velo_cam=self.velo_to_cam[:3], path=self.folder / "calib_cam_to_cam.txt",
            Tr_imu_velo=None if self.imu_to_velo is None else self.imu_to_velo[:3],
        )


def _rt(kv, path) -> np.ndarray:
    R = check_rotation(_get(kv, "R", 9, path).reshape(3, 3), _where(kv, "R", path))
    T = _get(kv, "T", 3, path)
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = T
    return out


def read_raw_calib(date_folder) -> RawCalib:
    """Read ``calib_cam_to_cam.txt``, ``calib_velo_to_cam.txt`` and (optional) ``calib_imu_to_velo.txt``."""
    folder = Path(date_folder)
    c2c = require_file(folder / "calib_cam_to_cam.txt", "KITTI raw calib")
    kv = _read_key_values(c2c, "calib_cam_to_cam")
    P, S, K, D = {}, {}, {}, {}
    for i in range(4):
        if f"P_rect_0{i}" in kv:
            P[i] = check_projection(_get(kv, f"P_rect_0{i}", 12, c2c).reshape(3, 4), _where(kv, f"P_rect_0{i}", c2c))
        if f"S_rect_0{i}" in kv:
            S[i] = tuple(int(x) for x in _get(kv, f"S_rect_0{i}", 2, c2c))
        if f"K_0{i}" in kv:
            K[i] = check_intrinsics(_get(kv, f"K_0{i}", 9, c2c).reshape(3, 3), _where(kv, f"K_0{i}", c2c))
        if f"D_0{i}" in kv:
            D[i] = _get(kv, f"D_0{i}", 5, c2c)
    if 2 not in P:
        raise ValueError(f"{c2c}: no P_rect_02 line (the left colour camera)")
    R0 = check_rotation(_get(kv, "R_rect_00", 9, c2c).reshape(3, 3), _where(kv, "R_rect_00", c2c))
    v2c_path = require_file(folder / "calib_velo_to_cam.txt", "KITTI raw calib")
    v2c = _rt(_read_key_values(v2c_path, "calib_velo_to_cam"), v2c_path)
    i2v_path = folder / "calib_imu_to_velo.txt"
    i2v = _rt(_read_key_values(i2v_path, "calib_imu_to_velo"), i2v_path) if i2v_path.is_file() else None
    return RawCalib(P_rect=P, R_rect_00=R0, S_rect=S, K=K, D=D, velo_to_cam=v2c, imu_to_velo=i2v, folder=folder)


def read_timestamps(path) -> np.ndarray:
    """``timestamps.txt`` (``YYYY-MM-DD HH:MM:SS.fffffffff`` a line) → float64 seconds since the first line."""
    lines = [(no, l.strip()) for no, l in enumerate(read_lines(path, "timestamps"), 1) if l.strip()]
    out = []
    for no, s in lines:
        try:
            date, frac = (s.split(".") + ["0"])[:2]
            t = datetime.strptime(date, "%Y-%m-%d %H:%M:%S").timestamp() + float("0." + frac)
        except ValueError:
            raise ValueError(f"{path}:{no}: {s!r} is not a 'YYYY-MM-DD HH:MM:SS.fff' timestamp") from None
        out.append(t)
    a = np.array(out, dtype=np.float64)
    return a - a[0] if a.size else a


class RawDrive:
    """One raw drive folder ``<date>/<date>_drive_XXXX_sync``; parts read lazily.

    Properties: did (folder name), calib (TrackingCalib from the date folder), raw_calib (RawCalib),
    frame_count, image_frames(cam) / image_path(frame, cam) / image(frame, cam), velodyne_frames() /
    velodyne_path(frame) / velodyne(frame), timestamps(sensor) ("image_02", "oxts", "velodyne_points"),
    oxts (Oxts or None), poses (camera-2 world_from_cam from oxts or None), labels = None, mots = None.
    """

    labels = None
    mots = None

    def __init__(self, path: Path, date_folder: Path):
        self.path = Path(path)
        self.did = self.path.name
        self.date_folder = Path(date_folder)

    def __repr__(self) -> str:
        return f"RawDrive({str(self.path)!r})"

    @cached_property
    def raw_calib(self) -> RawCalib:
        return read_raw_calib(self.date_folder)

    @cached_property
    def calib(self):
        return self.raw_calib.to_tracking_calib()

    @property
    def has_calib(self) -> bool:
        return (self.date_folder / "calib_cam_to_cam.txt").is_file()

    def image_dir(self, cam: int = 2) -> Path:
        return self.path / f"image_{cam:02d}" / "data"

    def image_frames(self, cam: int = 2) -> list[int]:
        return list(numbered_files(self.image_dir(cam), ".png"))

    def image_path(self, frame: int, cam: int = 2) -> Path:
        p = self.image_dir(cam) / f"{int(frame):010d}.png"
        if not p.is_file():
            raise FileNotFoundError(f"drive {self.did}: no image for frame {frame} of camera {cam}: {p}")
        return p

    def image(self, frame: int, cam: int = 2) -> np.ndarray:
        return read_image(self.image_path(frame, cam))

    def velodyne_dir(self) -> Path:
        return self.path / "velodyne_points" / "data"

    def velodyne_frames(self) -> list[int]:
        return list(numbered_files(self.velodyne_dir(), ".bin"))

    def velodyne_path(self, frame: int) -> Path:
        p = self.velodyne_dir() / f"{int(frame):010d}.bin"
        if not p.is_file():
            raise FileNotFoundError(f"drive {self.did}: no velodyne scan for frame {frame}: {p}")
        return p

    def velodyne(self, frame: int) -> np.ndarray:
        return read_velodyne(self.velodyne_path(frame))

    def timestamps(self, sensor: str = "image_02") -> np.ndarray | None:
        p = self.path / sensor / "timestamps.txt"
        return read_timestamps(p) if p.is_file() else None

    @cached_property
    def oxts(self):
        d = self.path / "oxts" / "data"
        return read_oxts(d) if d.is_dir() and numbered_files(d, ".txt") else None

    @cached_property
    def poses(self) -> np.ndarray | None:
        if self.oxts is None:
            return None
        return oxts_to_poses(self.oxts, self.calib.imu_to_cam2)

    @cached_property
    def frame_count(self) -> int:
        """Frames of the drive: the image/scan/oxts counts, which must agree where present."""
        counts = {}
        for cam in range(4):
            f = self.image_frames(cam)
            if f:
                counts[str(self.image_dir(cam))] = len(f)
        if self.velodyne_frames():
            counts[str(self.velodyne_dir())] = len(self.velodyne_frames())
        if self.oxts is not None:
            counts[str(self.path / "oxts" / "data")] = len(self.oxts)
        if len(set(counts.values())) > 1:
            detail = ", ".join(f"{k}: {v}" for k, v in counts.items())
            raise ValueError(f"drive {self.did}: frame counts disagree ({detail})")
        return next(iter(counts.values()), 0)


class KittiRaw:
    """KITTI raw data: ``root`` is a date folder (holding ``calib_cam_to_cam.txt`` and drive folders), a folder
    of date folders, or one drive folder."""

    def __init__(self, root):
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"KITTI raw root not found: {root}")
        self.root = root
        self._drives: dict[str, RawDrive] = {}
        for date in self._date_folders(root):
            for d in sorted(date.iterdir()):
                if d.is_dir() and any((d / s).is_dir() for s in ("image_00", "image_02", "velodyne_points", "oxts")):
                    self._drives[d.name] = RawDrive(d, date)
        if not self._drives and (root.parent / "calib_cam_to_cam.txt").is_file():
            self._drives[root.name] = RawDrive(root, root.parent)
        if not self._drives:
            raise FileNotFoundError(f"{root}: no KITTI raw drive (a date folder with calib_cam_to_cam.txt and "
                                    f"<drive>/image_02/data or velodyne_points/data)")

    @staticmethod
    def _date_folders(root: Path) -> list[Path]:
        if (root / "calib_cam_to_cam.txt").is_file():
            return [root]
        return [d for d in sorted(root.iterdir()) if d.is_dir() and (d / "calib_cam_to_cam.txt").is_file()]

    def __repr__(self) -> str:
        return f"KittiRaw({str(self.root)!r})"

    def drive_ids(self) -> list[str]:
        return list(self._drives)

    def drive(self, did: str) -> RawDrive:
        if did not in self._drives:
            raise KeyError(f"{self.root}: no drive {did!r} (have {', '.join(self._drives)})")
        return self._drives[did]

    def __iter__(self):
        return iter(self._drives.values())
