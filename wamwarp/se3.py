"""SO(3)/SE(3) maths in the paper's conventions (torch, batched, differentiable; numpy accepted).

Conventions (DESIGN.md, paper appendix "Action convention"):

* Rotation vectors ``omega`` are axis·angle, shape ``[..., 3]``, radians.
* Twists are ``xi = (rho, omega)`` — **translation part first, rotation part last** — shape ``[..., 6]``,
  the same order as actions. ``se3_exp(xi) = [[R, V(omega)·rho], [0, 1]]`` with ``R = so3_exp(omega)``.
* Quaternions are ``(w, x, y, z)`` at every public boundary. Warp and Newton use ``(x, y, z, w)``: convert only
  with :func:`wxyz_to_xyzw` / :func:`xyzw_to_wxyz`.
* An action ``a = (dx, dy, dz, roll, pitch, yaw)`` (metres, radians) maps to ``t = (dx, dy, dz)`` and
  ``R(a) = Rz(roll) · Rx(pitch) · Ry(yaw)``; in the KITTI camera/world frame (y down) yaw turns about the
  vertical axis.
* The horizon map ``Φ_h`` turns a per-step action into the cumulative transform over ``h`` frames:
  translation × h, ``R ↦ Exp(h · Log R)``; :func:`horizon_unmap` is its inverse.

Every function takes torch tensors (any float dtype, any leading batch shape) or numpy arrays; numpy in gives
numpy out (computed in float64). Small-angle and near-π cases use series expansions / quaternion-based
logarithms so values and gradients stay finite.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch

__all__ = [
    "hat",
    "so3_exp",
    "so3_log",
    "se3_exp",
    "se3_log",
    "quat_normalize",
    "quat_multiply",
    "quat_conjugate",
    "quat_rotate",
    "quat_to_matrix",
    "matrix_to_quat",
    "wxyz_to_xyzw",
    "xyzw_to_wxyz",
    "rot_x",
    "rot_y",
    "rot_z",
    "action_to_matrix",
    "matrix_to_action",
    "horizon_map",
    "horizon_unmap",
    "make_transform",
    "invert_transform",
    "heading_of",
]

_SMALL = 1e-4  # below this angle (rad) the closed forms switch to Taylor series


def _accept_numpy(fn):
    """Let a torch function take numpy arrays (computed in float64, returned as numpy)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if any(isinstance(a, np.ndarray) for a in args):
            targs = [torch.from_numpy(np.array(a, dtype=np.float64)) if isinstance(a, np.ndarray) else a for a in args]
            out = fn(*targs, **kwargs)
            if isinstance(out, tuple):
                return tuple(o.detach().numpy() for o in out)
            return out.detach().numpy()
        return fn(*args, **kwargs)

    return wrapper


def _check_last(x: torch.Tensor, shape: tuple[int, ...], name: str) -> None:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch tensor or numpy array, got {type(x).__name__}")
    if tuple(x.shape[x.dim() - len(shape):]) != shape or x.dim() < len(shape):
        raise ValueError(f"{name}: expected shape [..., {', '.join(map(str, shape))}], got {list(x.shape)}")


def _as_horizon(h, like: torch.Tensor) -> torch.Tensor:
    """h as a tensor broadcastable against ``like[..., 0]``; raises for h ≤ 0 or non-finite h."""
    ht = torch.as_tensor(h, dtype=like.dtype, device=like.device)
    if not bool(torch.isfinite(ht).all()) or bool((ht <= 0).any()):
        raise ValueError(f"h: the horizon must be finite and > 0 (frames), got {h!r}")
    return ht


@_accept_numpy
def hat(omega: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrix: ``[..., 3] -> [..., 3, 3]`` with ``hat(w) @ v = w × v``."""
    _check_last(omega, (3,), "omega")
    x, y, z = omega.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*omega.shape[:-1], 3, 3)


def _so3_coeffs(theta2: torch.Tensor):
    """A = sin θ/θ, B = (1−cos θ)/θ², C = (θ − sin θ)/θ³ with Taylor series for small θ (gradient-safe)."""
    small = theta2 < _SMALL**2
    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    t = torch.sqrt(t2)
    a = torch.where(small, 1 - theta2 / 6 + theta2**2 / 120, torch.sin(t) / t)
    b = torch.where(small, 0.5 - theta2 / 24 + theta2**2 / 720, (1 - torch.cos(t)) / t2)
    c = torch.where(small, 1.0 / 6 - theta2 / 120 + theta2**2 / 5040, (t - torch.sin(t)) / (t2 * t))
    return a, b, c


@_accept_numpy
def so3_exp(omega: torch.Tensor) -> torch.Tensor:
    """Rotation vector → rotation matrix (Rodrigues). ``[..., 3] -> [..., 3, 3]``."""
    _check_last(omega, (3,), "omega")
    theta2 = (omega * omega).sum(-1)
    a, b, _ = _so3_coeffs(theta2)
    K = hat(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand(K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


@_accept_numpy
def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix → unit quaternion (w, x, y, z) with w ≥ 0. ``[..., 3, 3] -> [..., 4]``.

    Shepperd's method: picks the numerically largest of 4w², 4x², 4y², 4z², so it is stable near π.
    """
    _check_last(R, (3, 3), "R")
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    cand = torch.stack(
        [
            torch.stack([1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01], -1),
            torch.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], -1),
            torch.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], -1),
            torch.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], -1),
        ],
        dim=-2,
    )  # [..., 4 candidates, 4]; candidate i has component i equal to 4·q_i²
    diag = torch.stack([cand[..., 0, 0], cand[..., 1, 1], cand[..., 2, 2], cand[..., 3, 3]], -1)
    best = diag.argmax(-1, keepdim=True)
    q = torch.gather(cand, -2, best[..., None].expand(*best.shape[:-1], 1, 4)).squeeze(-2)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(1e-30)
    return torch.where(q[..., :1] < 0, -q, q)


def _quat_log(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternion (w ≥ 0) → rotation vector, stable near 0 (series) and π (atan2)."""
    w, v = q[..., 0], q[..., 1:]
    n2 = (v * v).sum(-1)
    small = n2 < _SMALL**2
    n = torch.sqrt(torch.where(small, torch.ones_like(n2), n2))
    # 2·atan2(n, w)/n, with its series 2/w·(1 − n²/(3w²)) near n = 0
    scale = torch.where(small, 2.0 / w * (1 - n2 / (3 * w * w)), 2.0 * torch.atan2(n, w) / n)
    return scale[..., None] * v


@_accept_numpy
def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix → rotation vector with angle in [0, π]. ``[..., 3, 3] -> [..., 3]``."""
    return _quat_log(matrix_to_quat(R))


@_accept_numpy
def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Twist ``(rho, omega)`` → 4×4 transform. ``[..., 6] -> [..., 4, 4]``."""
    _check_last(xi, (6,), "xi")
    rho, omega = xi[..., :3], xi[..., 3:]
    theta2 = (omega * omega).sum(-1)
    a, b, c = _so3_coeffs(theta2)
    K = hat(omega)
    K2 = K @ K
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand(K.shape)
    R = eye + a[..., None, None] * K + b[..., None, None] * K2
    V = eye + b[..., None, None] * K + c[..., None, None] * K2
    return make_transform(R, (V @ rho[..., None])[..., 0])


@_accept_numpy
def se3_log(T: torch.Tensor) -> torch.Tensor:
    """4×4 transform → twist ``(rho, omega)``. ``[..., 4, 4] -> [..., 6]``."""
    _check_last(T, (4, 4), "T")
    omega = so3_log(T[..., :3, :3])
    theta2 = (omega * omega).sum(-1)
    a, b, _ = _so3_coeffs(theta2)
    small = theta2 < _SMALL**2
    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    # V⁻¹ = I − K/2 + (1/θ²)(1 − A/(2B)) K²; series 1/12 + θ²/720 near 0
    d = torch.where(small, 1.0 / 12 + theta2 / 720, (1 - a / (2 * b)) / t2)
    K = hat(omega)
    eye = torch.eye(3, dtype=T.dtype, device=T.device).expand(K.shape)
    Vinv = eye - 0.5 * K + d[..., None, None] * (K @ K)
    rho = (Vinv @ T[..., :3, 3:4])[..., 0]
    return torch.cat([rho, omega], -1)


# ---------------------------------------------------------------------------------------------- quaternions
@_accept_numpy
def quat_normalize(q: torch.Tensor) -> torch.Tensor:
    """Normalise quaternions ``[..., 4]``; raises for (near-)zero quaternions."""
    _check_last(q, (4,), "q")
    n = torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    if bool((n < 1e-12).any()):
        raise ValueError("q: zero quaternion cannot be normalised")
    return q / n


@_accept_numpy
def quat_multiply(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``q1 ⊗ q2`` in (w, x, y, z); rotating by the result = rotate by q2, then q1."""
    _check_last(q1, (4,), "q1")
    _check_last(q2, (4,), "q2")
    w1, x1, y1, z1 = q1.unbind(-1)
    w2, x2, y2, z2 = q2.unbind(-1)
    return torch.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        -1,
    )


@_accept_numpy
def quat_conjugate(q: torch.Tensor) -> torch.Tensor:
    _check_last(q, (4,), "q")
    return q * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=q.dtype, device=q.device)


@_accept_numpy
def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(w, x, y, z) quaternion (normalised here) → rotation matrix. ``[..., 4] -> [..., 3, 3]``."""
    _check_last(q, (4,), "q")
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(1e-30)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        -1,
    ).reshape(*q.shape[:-1], 3, 3)


@_accept_numpy
def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors ``v [..., 3]`` by unit quaternions ``q [..., 4]`` (w, x, y, z)."""
    _check_last(v, (3,), "v")
    return (quat_to_matrix(q) @ v[..., None])[..., 0]


def wxyz_to_xyzw(q):
    """(w, x, y, z) → (x, y, z, w): the one conversion to Warp/Newton/rerun order. numpy or torch."""
    if isinstance(q, np.ndarray):
        return np.concatenate([q[..., 1:], q[..., :1]], -1)
    return torch.cat([q[..., 1:], q[..., :1]], -1)


def xyzw_to_wxyz(q):
    """(x, y, z, w) → (w, x, y, z). numpy or torch."""
    if isinstance(q, np.ndarray):
        return np.concatenate([q[..., 3:], q[..., :3]], -1)
    return torch.cat([q[..., 3:], q[..., :3]], -1)


# ---------------------------------------------------------------------------------------------- actions
def _axis_rot(angle: torch.Tensor, axis: int) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    o, i = torch.zeros_like(angle), torch.ones_like(angle)
    if axis == 0:
        m = [i, o, o, o, c, -s, o, s, c]
    elif axis == 1:
        m = [c, o, s, o, i, o, -s, o, c]
    else:
        m = [c, -s, o, s, c, o, o, o, i]
    return torch.stack(m, -1).reshape(*angle.shape, 3, 3)


@_accept_numpy
def rot_x(angle: torch.Tensor) -> torch.Tensor:
    """Rotation about x by ``angle [...]`` → ``[..., 3, 3]``."""
    return _axis_rot(torch.as_tensor(angle), 0)


@_accept_numpy
def rot_y(angle: torch.Tensor) -> torch.Tensor:
    """Rotation about y by ``angle [...]`` → ``[..., 3, 3]``."""
    return _axis_rot(torch.as_tensor(angle), 1)


@_accept_numpy
def rot_z(angle: torch.Tensor) -> torch.Tensor:
    """Rotation about z by ``angle [...]`` → ``[..., 3, 3]``."""
    return _axis_rot(torch.as_tensor(angle), 2)


@_accept_numpy
def make_transform(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``R [..., 3, 3]``, ``t [..., 3]`` → homogeneous ``[..., 4, 4]``."""
    top = torch.cat([R, t[..., None]], -1)
    bottom = torch.zeros(*R.shape[:-2], 1, 4, dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], -2)


@_accept_numpy
def invert_transform(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms ``[..., 4, 4]`` (uses Rᵀ, not a general inverse)."""
    _check_last(T, (4, 4), "T")
    Rt = T[..., :3, :3].transpose(-1, -2)
    return make_transform(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


@_accept_numpy
def action_to_matrix(a: torch.Tensor) -> torch.Tensor:
    """Action ``(dx, dy, dz, roll, pitch, yaw) [..., 6]`` → ``[..., 4, 4]`` with R = Rz(roll)·Rx(pitch)·Ry(yaw)."""
    _check_last(a, (6,), "a")
    R = _axis_rot(a[..., 3], 2) @ _axis_rot(a[..., 4], 0) @ _axis_rot(a[..., 5], 1)
    return make_transform(R, a[..., :3])


@_accept_numpy
def matrix_to_action(M: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`action_to_matrix`: ``[..., 4, 4]`` (or ``[..., 3, 4]``) → ``[..., 6]``.

    pitch ∈ [−π/2, π/2]; at gimbal lock (|pitch| = π/2) yaw is set to 0 and the rotation goes to roll.
    """
    if M.shape[-2:] not in ((4, 4), (3, 4)):
        raise ValueError(f"M: expected shape [..., 4, 4] or [..., 3, 4], got {list(M.shape)}")
    R = M[..., :3, :3]
    # R = Rz(r)Rx(p)Ry(y): R[2,1] = sin p, R[2,0] = −cos p sin y, R[2,2] = cos p cos y,
    # R[0,1] = −sin r cos p, R[1,1] = cos r cos p
    cp = torch.sqrt(R[..., 2, 0] ** 2 + R[..., 2, 2] ** 2)
    pitch = torch.atan2(R[..., 2, 1], cp)
    lock = cp < 1e-9
    yaw = torch.where(lock, torch.zeros_like(cp), torch.atan2(-R[..., 2, 0], R[..., 2, 2]))
    roll = torch.where(lock, torch.atan2(R[..., 1, 0], R[..., 0, 0]), torch.atan2(-R[..., 0, 1], R[..., 1, 1]))
    return torch.cat([M[..., :3, 3], torch.stack([roll, pitch, yaw], -1)], -1)


@_accept_numpy
def horizon_map(a: torch.Tensor, h) -> torch.Tensor:
    """Φ_h: per-step action → cumulative action over ``h`` frames (translation × h, R ↦ Exp(h·Log R)).

    ``a [..., 6]``; ``h`` a positive scalar or a tensor broadcastable to ``a[..., 0]``. Invertible by
    :func:`horizon_unmap` while the cumulative angle h·θ stays below π (Log returns angles in [0, π]).
    """
    _check_last(a, (6,), "a")
    ht = _as_horizon(h, a)
    return _scale_action(a, ht)


@_accept_numpy
def horizon_unmap(a: torch.Tensor, h) -> torch.Tensor:
    """Φ_h⁻¹: cumulative action over ``h`` frames → per-step action (translation / h, R ↦ Exp(Log R / h))."""
    _check_last(a, (6,), "a")
    ht = _as_horizon(h, a)
    return _scale_action(a, 1.0 / ht)


def _scale_action(a: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    s = torch.broadcast_to(s, a.shape[:-1])
    R = action_to_matrix(a)[..., :3, :3]
    omega = so3_log(R) * s[..., None]
    M = make_transform(so3_exp(omega), a[..., :3] * s[..., None])
    return matrix_to_action(M)


def angle_wrap(x):
    """Wrap angles to (−π, π]."""
    return (x + math.pi) % (2 * math.pi) - math.pi


def heading_of(direction) -> np.ndarray:
    """The project's one heading definition: forward vectors ``[..., 3]`` (world or camera, y down) → θ ``[...]``
    radians in KITTI's ``rotation_y`` convention, forward = Ry(θ)·x̂ = (cos θ, 0, −sin θ), i.e.
    θ = atan2(−d_z, d_x). A yaw action adds to it (Ry(yaw)·Ry(θ) = Ry(θ + yaw)); a camera looking along +z has
    θ = −π/2. Used by the lifting, ``Trajectory.headings`` and the policy (numpy in, numpy float64 out)."""
    d = np.asarray(direction, dtype=np.float64)
    return np.arctan2(-d[..., 2], d[..., 0])
