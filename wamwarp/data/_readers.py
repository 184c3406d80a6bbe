"""Per-file KITTI readers shared by the tracking layout (:mod:`.kitti`) and the raw layout (:mod:`._kitti_raw`).

Calibration (:class:`TrackingCalib`), pose files, oxts packets and their devkit pose conversion, velodyne scans,
images and KITTI depth/flow pngs.  This module sits below both layouts (it imports neither), so they import it at
module level without a cycle.  Public names are re-exported by :mod:`wamwarp.data.kitti` (one public import
path); frames and units are described there.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._checks import check_projection, check_rigid, check_rigid_batch, check_rotation
from ._text import numbered_files, parse_floats, read_lines, require_file

__all__ = [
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
]


# ============================================================================================ calibration
_CALIB_ALIASES = {
    "R0_rect": "R_rect",
    "R_rect": "R_rect",
    "Tr_velo_to_cam": "Tr_velo_cam",
    "Tr_velo_cam": "Tr_velo_cam",
    "Tr_imu_to_velo": "Tr_imu_velo",
    "Tr_imu_velo": "Tr_imu_velo",
    "P0": "P0", "P1": "P1", "P2": "P2", "P3": "P3",
}
_CALIB_SIZES = {"P0": 12, "P1": 12, "P2": 12, "P3": 12, "R_rect": 9, "Tr_velo_cam": 12, "Tr_imu_velo": 12}


def _hom(M34: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[: M34.shape[0], : M34.shape[1]] = M34
    return out


@dataclass(frozen=True)
class TrackingCalib:
    """Calibration of one KITTI tracking sequence (or object-benchmark frame).

    Attributes:
        P0..P3 ``[3, 4]`` rectified projection matrices (camera i pixels from rectified camera-0 coordinates);
        R_rect ``[3, 3]`` rectifying rotation (camera-0 unrectified → rectified);
        Tr_velo_cam ``[3, 4]`` velodyne → camera-0 (unrectified); Tr_imu_velo ``[3, 4]`` IMU → velodyne.
        The last three are None when the file lacks them (P0, P1, P3 too); P2 is required.
        path: the file read.
    """

    P2: np.ndarray
    P0: np.ndarray | None = None
    P1: np.ndarray | None = None
    P3: np.ndarray | None = None
    R_rect: np.ndarray | None = None
    Tr_velo_cam: np.ndarray | None = None
    Tr_imu_velo: np.ndarray | None = None
    path: Path | None = None

    # ---------------------------------------------------------------- intrinsics
    @property
    def K2(self) -> np.ndarray:
        """``[3, 3]`` intrinsics of camera 2 (left colour), the project's camera."""
        return self.P2[:, :3].copy()

    def K(self, cam: int = 2) -> np.ndarray:
        P = self._P(cam)
        return P[:, :3].copy()

    def _P(self, cam: int) -> np.ndarray:
        P = getattr(self, f"P{cam}")
        if P is None:
            raise ValueError(f"{self.path}: calibration has no P{cam}")
        return P

    def cam_from_rect(self, cam: int = 2) -> np.ndarray:
        """``[4, 4]`` rectified camera-0 frame → rectified camera-``cam`` frame (a translation: P[:, 3] = K·t)."""
        P = self._P(cam)
        t = np.linalg.solve(P[:, :3], P[:, 3])
        out = np.eye(4)
        out[:3, 3] = t
        return out

    def cam2_from_rect(self) -> np.ndarray:
        """``[4, 4]`` rectified camera-0 → camera-2 (labels' frame → the project's camera frame)."""
        return self.cam_from_rect(2)

    @property
    def baseline_23(self) -> float:
        """Stereo baseline between cameras 2 and 3 in metres (positive)."""
        return float(self.cam_from_rect(2)[0, 3] - self.cam_from_rect(3)[0, 3])

    # ---------------------------------------------------------------- extrinsics
    @property
    def velo_to_rect(self) -> np.ndarray:
        """``[4, 4]`` velodyne → rectified camera-0 (R_rect · Tr_velo_cam)."""
        if self.Tr_velo_cam is None:
            raise ValueError(f"{self.path}: calibration has no Tr_velo_cam / Tr_velo_to_cam")
        R = np.eye(4) if self.R_rect is None else _hom(self.R_rect)
        return R @ _hom(self.Tr_velo_cam)

    @property
    def velo_to_cam2(self) -> np.ndarray:
        """``[4, 4]`` velodyne → rectified camera-2 frame."""
        return self.cam2_from_rect() @ self.velo_to_rect

    @property
    def imu_to_velo(self) -> np.ndarray:
        if self.Tr_imu_velo is None:
            raise ValueError(f"{self.path}: calibration has no Tr_imu_velo / Tr_imu_to_velo")
        return _hom(self.Tr_imu_velo)

    @property
    def imu_to_cam2(self) -> np.ndarray:
        """``[4, 4]`` IMU → rectified camera-2 frame."""
        return self.velo_to_cam2 @ self.imu_to_velo


def read_tracking_calib(path) -> TrackingCalib:
    """Read ``calib/SSSS.txt`` (tracking devkit keys ``R_rect``/``Tr_velo_cam``/``Tr_imu_velo`` or the object
    benchmark's ``R0_rect``/``Tr_velo_to_cam``/``Tr_imu_to_velo``; with or without a colon after the key).

    Unknown keys are ignored; a known key with the wrong number of values or a non-number → ValueError with
    file and line; no P2 → ValueError.
    """
    lines = read_lines(path, "tracking calib")
    found: dict[str, np.ndarray] = {}
    where: dict[str, str] = {}
    for no, line in enumerate(lines, 1):
        tok = line.split()
        if not tok:
            continue
        key = tok[0].rstrip(":")
        if key not in _CALIB_ALIASES:
            continue
        name = _CALIB_ALIASES[key]
        vals = parse_floats(tok[1:], path, no, key)
        if vals.size != _CALIB_SIZES[name]:
            raise ValueError(f"{path}:{no}: {key}: expected {_CALIB_SIZES[name]} numbers, got {vals.size}")
        if not np.isfinite(vals).all():
            raise ValueError(f"{path}:{no}: {key}: contains NaN/inf")
        found[name] = vals.reshape(3, 3) if name == "R_rect" else vals.reshape(3, 4)
        where[name] = f"{path}:{no}: {key}"
    if "P2" not in found:
        raise ValueError(f"{path}: calibration has no P2 line (the left colour camera); keys found: "
                         f"{sorted(found) or 'none'}")
    _check_calib(found, where)
    return TrackingCalib(**found, path=Path(path))


def _check_calib(found: dict[str, np.ndarray], where: dict[str, str]) -> None:
    """Projections are ``K·[I | t]`` with valid intrinsics, R_rect a rotation, extrinsics rigid (ValueError
    naming ``file:line: key``)."""
    for name, M in found.items():
        if name.startswith("P"):
            check_projection(M, where[name])
        elif name == "R_rect":
            check_rotation(M, where[name])
        else:
            check_rigid(M, where[name])


# ============================================================================================ poses
def read_pose_file(path, *, normalize: bool = True) -> np.ndarray:
    """Odometry-style pose file → ``[N, 4, 4]`` float64 ``world_from_cam``.

    One pose per non-empty line: 12 numbers, the 3×4 matrix ``[R | t]`` row-major.  With ``normalize`` (the
    default) poses are re-expressed so that pose 0 is the identity (world = camera frame of the first frame);
    files that already start at the identity are unchanged.
    """
    lines = read_lines(path, "pose file")
    rows, line_nos = [], []
    for no, line in enumerate(lines, 1):
        tok = line.split()
        if not tok:
            continue
        if len(tok) != 12:
            raise ValueError(f"{path}:{no}: expected 12 numbers (3×4 row-major pose), got {len(tok)}")
        v = parse_floats(tok, path, no, "pose")
        if not np.isfinite(v).all():
            raise ValueError(f"{path}:{no}: pose holds NaN/inf")
        rows.append(v)
        line_nos.append(no)
    if not rows:
        raise ValueError(f"{path}: pose file is empty")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = np.stack(rows).reshape(-1, 3, 4)
    check_rigid_batch(poses, f"{path}", lines=line_nos)
    if normalize:
        poses = _normalize_first(poses)
    return poses


def _normalize_first(poses: np.ndarray) -> np.ndarray:
    """world_from_cam ``[N,4,4]`` → the same with pose 0 = identity: P'_n = P_0⁻¹ · P_n."""
    P0 = poses[0]
    inv = np.eye(4)
    inv[:3, :3] = P0[:3, :3].T
    inv[:3, 3] = -P0[:3, :3].T @ P0[:3, 3]
    return np.einsum("ij,njk->nik", inv, poses)


def _to_camera2(poses_cam: np.ndarray, cam2_from_cam: np.ndarray) -> np.ndarray:
    """Poses of another rigidly attached camera → camera-2 poses (world = camera-2 frame of frame 0).

    world_from_cam2(n) = C · world_from_cam(n) · C⁻¹ with C = cam2_from_cam, when world was that camera's
    frame 0.  The one place that converts pose cameras.
    """
    C = cam2_from_cam
    Cinv = np.linalg.inv(C)
    return np.einsum("ij,njk,kl->nil", C, poses_cam, Cinv)


# ============================================================================================ oxts
_OXTS_FIELDS = ("lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu", "ax", "ay", "az", "af",
                "al", "au", "wx", "wy", "wz", "wf", "wl", "wu", "pos_accuracy", "vel_accuracy", "navstat",
                "numsats", "posmode", "velmode", "orimode")


@dataclass(frozen=True)
class Oxts:
    """GPS/IMU packets, one row per frame: ``data [N, 30]`` in the devkit's field order (``Oxts.FIELDS``);
    ``lat``/``lon`` degrees, ``alt`` metres, ``roll``/``pitch``/``yaw`` radians; ``vf``/``vl``/``vu`` m/s."""

    data: np.ndarray
    path: Path | None = None
    FIELDS = _OXTS_FIELDS

    def __len__(self) -> int:
        return int(self.data.shape[0])

    def __getattr__(self, name):
        if name in _OXTS_FIELDS:
            return self.data[:, _OXTS_FIELDS.index(name)]
        raise AttributeError(name)


def read_oxts(path) -> Oxts:
    """Read oxts packets: a tracking ``oxts/SSSS.txt`` (one line per frame) or a raw ``oxts/data`` folder (one
    file per frame).  Each line needs 30 numbers."""
    p = Path(path)
    files = list(numbered_files(p, ".txt").values()) if p.is_dir() else [require_file(p, "oxts")]
    if p.is_dir() and not files:
        raise FileNotFoundError(f"oxts: no NNNNNNNNNN.txt files in {p}")
    rows = []
    for f in files:
        for no, line in enumerate(read_lines(f, "oxts"), 1):
            tok = line.split()
            if not tok:
                continue
            if len(tok) != 30:
                raise ValueError(f"{f}:{no}: expected 30 oxts fields, got {len(tok)}")
            rows.append(parse_floats(tok, f, no, "oxts field"))
    if not rows:
        raise ValueError(f"{p}: no oxts packets")
    return Oxts(data=np.stack(rows), path=p)


_EARTH_RADIUS = 6378137.0


def oxts_to_poses(oxts: Oxts, imu_to_cam: np.ndarray) -> np.ndarray:
    """Devkit conversion: oxts packets → camera ``world_from_cam`` ``[N, 4, 4]``, pose 0 = identity.

    IMU poses in a local metric frame use the Mercator projection with scale ``cos(lat₀)`` fixed by the first
    packet (t = [s·r·lon·π/180, s·r·ln tan((90+lat)·π/360), alt]) and rotation R = Rz(yaw)·Ry(pitch)·Rx(roll);
    they are then moved to the camera with ``imu_to_cam`` ([4, 4], e.g. :attr:`TrackingCalib.imu_to_cam2`):
    world_from_cam(n) = C · imu₀_from_imu(n) · C⁻¹ with C = imu_to_cam.
    """
    lat, lon, alt = oxts.lat, oxts.lon, oxts.alt
    scale = np.cos(lat[0] * np.pi / 180.0)
    tx = scale * _EARTH_RADIUS * lon * np.pi / 180.0
    ty = scale * _EARTH_RADIUS * np.log(np.tan((90.0 + lat) * np.pi / 360.0))
    t = np.stack([tx, ty, alt], -1)
    r, p, y = oxts.roll, oxts.pitch, oxts.yaw
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    n = len(oxts)
    Rx = np.zeros((n, 3, 3)); Rx[:, 0, 0] = 1; Rx[:, 1, 1] = cr; Rx[:, 1, 2] = -sr; Rx[:, 2, 1] = sr; Rx[:, 2, 2] = cr
    Ry = np.zeros((n, 3, 3)); Ry[:, 1, 1] = 1; Ry[:, 0, 0] = cp; Ry[:, 0, 2] = sp; Ry[:, 2, 0] = -sp; Ry[:, 2, 2] = cp
    Rz = np.zeros((n, 3, 3)); Rz[:, 2, 2] = 1; Rz[:, 0, 0] = cy; Rz[:, 0, 1] = -sy; Rz[:, 1, 0] = sy; Rz[:, 1, 1] = cy
    world_from_imu = np.tile(np.eye(4), (n, 1, 1))
    world_from_imu[:, :3, :3] = Rz @ Ry @ Rx
    world_from_imu[:, :3, 3] = t
    imu0_from_imu = _normalize_first(world_from_imu)
    return _to_camera2(imu0_from_imu, np.asarray(imu_to_cam, dtype=np.float64))


# ============================================================================================ sensors
def read_velodyne(path) -> np.ndarray:
    """Velodyne scan ``.bin`` → ``[P, 4]`` float32 (x, y, z metres in the velodyne frame, reflectance)."""
    p = require_file(path, "velodyne scan")
    size = p.stat().st_size
    if size % 16:   # checked on the byte size: np.fromfile silently drops a partial float32
        raise ValueError(f"{p}: size {size} bytes is not a multiple of 16 (x, y, z, r float32 per point)")
    raw = np.fromfile(p, dtype=np.float32)
    pts = raw.reshape(-1, 4)
    if not np.isfinite(pts).all():
        warnings.warn(f"{p}: dropped {int((~np.isfinite(pts).all(1)).sum())} non-finite points", stacklevel=2)
        pts = pts[np.isfinite(pts).all(1)]
    return pts


def read_depth_png(path) -> np.ndarray:
    """KITTI depth png (uint16, metres × 256, 0 = unknown; e.g. the synthetic ``depth_gt/``) → float32 ``[H, W]``."""
    import cv2

    p = require_file(path, "depth png")
    d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if d is None or d.dtype != np.uint16 or d.ndim != 2:
        raise ValueError(f"{p}: expected a single-channel uint16 depth png (metres × 256)")
    return d.astype(np.float32) / 256.0


def read_flow_png(path) -> tuple[np.ndarray, np.ndarray]:
    """KITTI flow png (uint16 RGB: u, v as value/64 − 512 px, valid in B; e.g. the synthetic ``flow_gt/``) →
    flow ``[H, W, 2] float32`` (pixels, u right, v down) and valid ``[H, W] bool``."""
    import cv2

    p = require_file(path, "flow png")
    f = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if f is None or f.dtype != np.uint16 or f.ndim != 3 or f.shape[2] != 3:
        raise ValueError(f"{p}: expected a 3-channel uint16 KITTI flow png")
    flow = (f[..., [2, 1]].astype(np.float32) - 32768.0) / 64.0  # OpenCV gives BGR = (valid, v, u)
    return flow, f[..., 0] > 0


PART_NONE = 255
"""Value of a part-png pixel (the synthetic ``parts/``) that shows no object part."""


def read_part_png(path) -> np.ndarray:
    """Synthetic part png (uint8 index of the object part seen, ``PART_NONE`` = none; ``parts/``) →
    int16 ``[H, W]``, −1 where no part is seen."""
    import cv2

    p = require_file(path, "part png")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint8 or img.ndim != 2:
        raise ValueError(f"{p}: expected a single-channel uint8 part png")
    return np.where(img == PART_NONE, -1, img.astype(np.int16))


def read_image(path) -> np.ndarray:
    """Image file → float32 ``[H, W, 3]`` RGB in [0, 1] (grey images are expanded to 3 channels)."""
    import cv2

    p = require_file(path, "image")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{p}: cannot decode image")
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        img = img[:, :, :3]
    img = img[:, :, ::-1] if img.shape[2] == 3 else img
    return np.ascontiguousarray(img, dtype=np.float32) / scale
