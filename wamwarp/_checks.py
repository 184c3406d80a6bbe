"""Geometry checks at the boundary, shared by the file readers (``wamwarp.data``) and :class:`wamwarp.Camera`.

Every check raises ``ValueError`` whose message starts with ``what`` (a ``file:line: key`` or an argument
name), so a bad calibration or pose is refused where it enters, naming where it came from, instead of
producing NaN or a silently wrong projection later.

* intrinsics ``K [3, 3]``: finite, zero skew, bottom row ``[0 0 1]``, focal lengths ≥ ``MIN_FOCAL_PX``;
* rectified projections ``P [3, 4]``: the left block is such a ``K`` (KITTI's ``P = K·[I | t]``);
* rotations ``R [3, 3]``: orthonormal (``|RRᵀ − I| ≤ ROTATION_TOL``) with det +1;
* rigid transforms ``T [4, 4]`` (or ``[3, 4]``): a rotation block, finite translation, bottom row ``[0 0 0 1]``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MIN_FOCAL_PX", "ROTATION_TOL", "check_intrinsics", "check_projection", "check_rotation",
           "check_rigid", "check_rigid_batch"]

# A focal length below one pixel is no camera (a 1e-9 fx maps every point to the principal point).
MIN_FOCAL_PX = 1.0
# KITTI's published rotations are orthonormal to ~1e-6; 1e-3 accepts rounding in text files, refuses scaling.
ROTATION_TOL = 1e-3
# Skew and bottom-row entries count as zero below this fraction of the focal length (float text round-off).
_REL_ZERO = 1e-9


def _as_finite(x, shape: tuple[int, ...], what: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"{what}: expected shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{what}: contains NaN or inf")
    return a


def check_intrinsics(K, what: str = "K") -> np.ndarray:
    """``K [3, 3]`` pinhole intrinsics (pixels) → the float64 array; ValueError naming ``what`` otherwise."""
    K = _as_finite(K, (3, 3), what)
    fx, fy = K[0, 0], K[1, 1]
    if not (fx >= MIN_FOCAL_PX and fy >= MIN_FOCAL_PX):
        raise ValueError(f"{what}: focal lengths must be ≥ {MIN_FOCAL_PX:g} px, got fx={fx:g}, fy={fy:g}")
    scale = max(abs(fx), abs(fy))
    if abs(K[0, 1]) > _REL_ZERO * scale or abs(K[1, 0]) > _REL_ZERO * scale:
        raise ValueError(f"{what}: skew must be zero (K[0,1]={K[0, 1]:g}, K[1,0]={K[1, 0]:g}); the project's "
                         "cameras are rectified pinholes")
    if np.abs(K[2] - [0.0, 0.0, 1.0]).max() > _REL_ZERO:
        raise ValueError(f"{what}: bottom row must be [0 0 1], got {K[2].tolist()}")
    return K


def check_projection(P, what: str = "P") -> np.ndarray:
    """Rectified projection ``P [3, 4] = K·[I | t]`` → the float64 array (its ``K`` checked as intrinsics)."""
    P = _as_finite(P, (3, 4), what)
    check_intrinsics(P[:, :3], what)
    return P


def check_rotation(R, what: str = "R", tol: float = ROTATION_TOL) -> np.ndarray:
    """``R [3, 3]`` → the float64 array if it is a proper rotation (orthonormal, det +1)."""
    R = _as_finite(R, (3, 3), what)
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if err > tol or abs(det - 1.0) > tol:
        raise ValueError(f"{what} is not a rotation matrix (|RRᵀ−I| = {err:.2e}, det = {det:.4g})")
    return R


def check_rigid(T, what: str = "T", tol: float = ROTATION_TOL) -> np.ndarray:
    """Rigid transform ``[4, 4]`` (or ``[3, 4]``, completed) → the float64 ``[4, 4]`` if rotation + translation."""
    a = np.asarray(T, dtype=np.float64)
    if a.shape == (3, 4):
        a = np.vstack([a, [0.0, 0.0, 0.0, 1.0]])
    a = _as_finite(a, (4, 4), what)
    if np.abs(a[3] - [0.0, 0.0, 0.0, 1.0]).max() > _REL_ZERO:
        raise ValueError(f"{what}: bottom row must be [0 0 0 1], got {a[3].tolist()}")
    check_rotation(a[:3, :3], f"{what} rotation", tol)
    return a


def check_rigid_batch(T, what: str, tol: float = ROTATION_TOL, *, lines=None, noun: str = "pose") -> np.ndarray:
    """``[N, 4, 4]`` rigid transforms; the error names the first bad one as ``what:LINE`` (``lines[i]``, the
    file line of transform i) or ``what: transform i`` without ``lines``."""
    a = np.asarray(T, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (4, 4):
        raise ValueError(f"{what}: expected [N, 4, 4] transforms, got shape {a.shape}")
    finite = np.isfinite(a).all(axis=(1, 2))
    R = np.where(finite[:, None, None], a[:, :3, :3], np.eye(3))
    err = np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bottom = np.abs(np.where(finite[:, None], a[:, 3], 0.0) - [0.0, 0.0, 0.0, 1.0]).max(axis=1)
    bad = np.nonzero(~finite | (err > tol) | (np.abs(det - 1.0) > tol) | (bottom > _REL_ZERO))[0]
    if bad.size:
        i = int(bad[0])
        where = f"{what}:{lines[i]}: {noun}" if lines is not None else f"{what}: {noun} {i}"
        check_rigid(a[i], where, tol)   # raises with the detail
    return a
