"""``@wp.func`` twins of :mod:`wamwarp.se3` for use inside Warp kernels.

Same conventions as the torch module: twists are ``(rho, omega)`` (translation first), quaternions are stored
as ``vec4`` in (w, x, y, z) order, actions are ``(dx, dy, dz, roll, pitch, yaw)`` with
``R = Rz(roll)·Rx(pitch)·Ry(yaw)``. Functions are generic over float32/float64 (``Any``-typed arguments).
Warp's own ``wp.quat`` is (x, y, z, w); :func:`quat_wxyz_to_wp` / :func:`quat_wp_to_wxyz` are the only
conversions.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from wamwarp import _warp  # noqa: F401  (kernel cache)

vec6 = wp.types.vector(length=6, dtype=wp.float32)
vec6d = wp.types.vector(length=6, dtype=wp.float64)


@wp.func
def quat_wxyz_to_wp(q: Any):
    """(w, x, y, z) ``vec4`` → Warp ``quat`` (x, y, z, w)."""
    return wp.quaternion(q[1], q[2], q[3], q[0])


@wp.func
def quat_wp_to_wxyz(q: Any):
    """Warp ``quat`` (x, y, z, w) → (w, x, y, z) ``vec4``."""
    return wp.vector(q[3], q[0], q[1], q[2])


@wp.func
def so3_coeffs(theta2: Any):
    """(sin θ/θ, (1−cos θ)/θ², (θ−sin θ)/θ³) with Taylor series below θ = 1e-4 (as the torch twin)."""
    one = type(theta2)(1.0)
    if theta2 < type(theta2)(1.0e-8):
        a = one - theta2 / type(theta2)(6.0) + theta2 * theta2 / type(theta2)(120.0)
        b = type(theta2)(0.5) - theta2 / type(theta2)(24.0) + theta2 * theta2 / type(theta2)(720.0)
        c = one / type(theta2)(6.0) - theta2 / type(theta2)(120.0) + theta2 * theta2 / type(theta2)(5040.0)
        return wp.vector(a, b, c)
    t = wp.sqrt(theta2)
    return wp.vector(wp.sin(t) / t, (one - wp.cos(t)) / theta2, (t - wp.sin(t)) / (theta2 * t))


@wp.func
def hat(w: Any):
    z = type(w[0])(0.0)
    return wp.matrix(z, -w[2], w[1], w[2], z, -w[0], -w[1], w[0], z, shape=(3, 3))


@wp.func
def so3_exp(w: Any):
    """Rotation vector [3] → rotation matrix 3×3 (Rodrigues)."""
    k = so3_coeffs(wp.dot(w, w))
    K = hat(w)
    eye = wp.identity(n=3, dtype=type(w[0]))
    return eye + k[0] * K + k[1] * (K * K)


@wp.func
def se3_exp_translation(xi_rho: Any, xi_omega: Any):
    """Translation part V(ω)·ρ of Exp((ρ, ω))."""
    k = so3_coeffs(wp.dot(xi_omega, xi_omega))
    K = hat(xi_omega)
    eye = wp.identity(n=3, dtype=type(xi_rho[0]))
    V = eye + k[1] * K + k[2] * (K * K)
    return V * xi_rho


@wp.func
def so3_log(R: Any):
    """Rotation matrix 3×3 → rotation vector [3], angle in [0, π] (via a quaternion: stable near π)."""
    q = wp.quat_from_matrix(R)  # (x, y, z, w)
    s = type(q[3])(1.0)
    if q[3] < type(q[3])(0.0):
        s = type(q[3])(-1.0)
    v = wp.vector(q[0] * s, q[1] * s, q[2] * s)
    w = q[3] * s
    n2 = wp.dot(v, v)
    if n2 < type(n2)(1.0e-8):
        return v * (type(n2)(2.0) / w * (type(n2)(1.0) - n2 / (type(n2)(3.0) * w * w)))
    n = wp.sqrt(n2)
    return v * (type(n2)(2.0) * wp.atan2(n, w) / n)


@wp.func
def rot_x(a: Any):
    c = wp.cos(a)
    s = wp.sin(a)
    o = type(a)(0.0)
    i = type(a)(1.0)
    return wp.matrix(i, o, o, o, c, -s, o, s, c, shape=(3, 3))


@wp.func
def rot_y(a: Any):
    c = wp.cos(a)
    s = wp.sin(a)
    o = type(a)(0.0)
    i = type(a)(1.0)
    return wp.matrix(c, o, s, o, i, o, -s, o, c, shape=(3, 3))


@wp.func
def rot_z(a: Any):
    c = wp.cos(a)
    s = wp.sin(a)
    o = type(a)(0.0)
    i = type(a)(1.0)
    return wp.matrix(c, -s, o, s, c, o, o, o, i, shape=(3, 3))


@wp.func
def action_rotation(a: Any):
    """Rotation of an action [6]: Rz(roll)·Rx(pitch)·Ry(yaw)."""
    return rot_z(a[3]) * rot_x(a[4]) * rot_y(a[5])


@wp.func
def action_translation(a: Any):
    return wp.vector(a[0], a[1], a[2])
