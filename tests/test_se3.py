"""SE(3) maths: round trips, near-singular cases, the action convention, the horizon map, Warp twins."""

import math

import numpy as np
import pytest
import torch
import warp as wp

from wamwarp import se3
import kernels.se3 as kse3

torch.manual_seed(0)


def _rand_rotvec(n, max_angle=math.pi, dtype=torch.float64):
    axis = torch.nn.functional.normalize(torch.randn(n, 3, dtype=dtype), dim=-1)
    return axis * torch.rand(n, 1, dtype=dtype) * max_angle


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-6, 1e-4, 0.3, 2.0, math.pi - 1e-3, math.pi - 1e-7])
def test_so3_exp_log_round_trip_including_near_zero_and_pi(angle):
    axis = torch.nn.functional.normalize(torch.tensor([[0.3, -0.5, 0.8]], dtype=torch.float64), dim=-1)
    w = axis * angle
    R = se3.so3_exp(w)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64), atol=1e-12)
    w2 = se3.so3_log(R)
    assert torch.allclose(w2, w, atol=1e-9), (w, w2)


def test_so3_log_exactly_pi_gives_angle_pi():
    R = se3.rot_y(torch.tensor(math.pi, dtype=torch.float64))
    w = se3.so3_log(R)
    assert abs(float(w.norm()) - math.pi) < 1e-9
    assert torch.allclose(se3.so3_exp(w), R, atol=1e-9)


def test_se3_exp_log_round_trip_batched():
    xi = torch.cat([torch.randn(7, 5, 3, dtype=torch.float64), _rand_rotvec(35, 3.0).reshape(7, 5, 3)], -1)
    T = se3.se3_exp(xi)
    assert T.shape == (7, 5, 4, 4)
    assert torch.allclose(se3.se3_log(T), xi, atol=1e-8)


def test_se3_exp_matches_matrix_exponential():
    xi = torch.tensor([0.4, -1.0, 2.0, 0.3, -0.2, 0.5], dtype=torch.float64)
    A = torch.zeros(4, 4, dtype=torch.float64)
    A[:3, :3] = se3.hat(xi[3:])
    A[:3, 3] = xi[:3]
    assert torch.allclose(se3.se3_exp(xi), torch.linalg.matrix_exp(A), atol=1e-12)


def test_gradients_finite_at_zero_rotation():
    w = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    se3.so3_exp(w).sum().backward()
    assert torch.isfinite(w.grad).all()
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    se3.se3_log(se3.se3_exp(xi)).sum().backward()
    assert torch.allclose(xi.grad, torch.ones(6, dtype=torch.float64), atol=1e-9)


def test_so3_gradcheck_generic_and_small_angles():
    for w in (torch.tensor([0.3, -0.2, 0.9]), torch.tensor([1e-6, 2e-6, -1e-6])):
        w = w.double().requires_grad_()
        assert torch.autograd.gradcheck(se3.so3_exp, (w,))
        assert torch.autograd.gradcheck(lambda x: se3.so3_log(se3.so3_exp(x)), (w,))


def test_action_to_matrix_is_rz_rx_ry_product():
    a = torch.tensor([[1.0, -2.0, 3.0, 0.2, -0.3, 0.7]], dtype=torch.float64)
    M = se3.action_to_matrix(a)[0]
    Rz = se3.rot_z(a[0, 3]); Rx = se3.rot_x(a[0, 4]); Ry = se3.rot_y(a[0, 5])
    assert torch.allclose(M[:3, :3], Rz @ Rx @ Ry, atol=1e-14)
    assert torch.allclose(M[:3, 3], a[0, :3])
    assert torch.equal(M[3], torch.tensor([0, 0, 0, 1.0], dtype=torch.float64))
    # yaw alone turns about the vertical (y) axis: the y coordinate of any point is unchanged
    Myaw = se3.action_to_matrix(torch.tensor([0, 0, 0, 0, 0, 0.5], dtype=torch.float64))
    p = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    assert float((Myaw[:3, :3] @ p)[1]) == pytest.approx(2.0)


def test_matrix_to_action_inverts_action_to_matrix_and_handles_gimbal_lock():
    a = torch.cat([torch.randn(100, 3), (torch.rand(100, 3) - 0.5) * torch.tensor([6.0, 3.0, 6.0])], -1).double()
    assert torch.allclose(se3.matrix_to_action(se3.action_to_matrix(a)), a, atol=1e-9)
    lock = torch.tensor([0, 0, 0, 0.4, math.pi / 2, 0.3], dtype=torch.float64)
    M = se3.action_to_matrix(lock)
    assert torch.allclose(se3.action_to_matrix(se3.matrix_to_action(M)), M, atol=1e-7)


def test_horizon_map_identities():
    # per-step rotations small enough that h·θ < π (beyond that Log wraps and Φ_h is not invertible)
    a = torch.cat([torch.randn(20, 3), (torch.rand(20, 3) - 0.5) * 0.3], -1).double()
    assert torch.allclose(se3.horizon_map(a, 1), a, atol=1e-12)
    for h in (2, 3, 5, 0.5, 2.7):
        assert torch.allclose(se3.horizon_unmap(se3.horizon_map(a, h), h), a, atol=1e-9)


@pytest.mark.parametrize("h", [2, 3, 5])
def test_horizon_map_integer_h_equals_matrix_power(h):
    a = torch.tensor([0.5, 0.0, 1.2, 0.05, -0.02, 0.2], dtype=torch.float64)
    Mh = se3.action_to_matrix(se3.horizon_map(a, h))
    R = se3.action_to_matrix(a)[:3, :3]
    assert torch.allclose(Mh[:3, :3], torch.linalg.matrix_power(R, h), atol=1e-12)
    assert torch.allclose(Mh[:3, 3], a[:3] * h)


def test_horizon_map_rejects_nonpositive_h():
    a = torch.zeros(6)
    for bad in (0, -1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="h"):
            se3.horizon_map(a, bad)


def test_numpy_in_numpy_out_and_shape_errors():
    out = se3.action_to_matrix(np.zeros(6))
    assert isinstance(out, np.ndarray) and out.shape == (4, 4)
    with pytest.raises(ValueError, match="a: expected shape"):
        se3.action_to_matrix(torch.zeros(5))


def test_quaternion_helpers_agree_with_matrices():
    q = se3.quat_normalize(torch.randn(50, 4, dtype=torch.float64))
    R = se3.quat_to_matrix(q)
    q2 = se3.matrix_to_quat(R)
    assert torch.allclose(torch.abs((q * q2).sum(-1)), torch.ones(50, dtype=torch.float64), atol=1e-12)
    q1b = se3.quat_normalize(torch.randn(50, 4, dtype=torch.float64))
    assert torch.allclose(se3.quat_to_matrix(se3.quat_multiply(q1b, q)), se3.quat_to_matrix(q1b) @ R, atol=1e-12)
    v = torch.randn(50, 3, dtype=torch.float64)
    assert torch.allclose(se3.quat_rotate(q, v), (R @ v[..., None])[..., 0], atol=1e-12)
    assert np.allclose(se3.xyzw_to_wxyz(se3.wxyz_to_xyzw(q.numpy())), q.numpy())
    with pytest.raises(ValueError, match="zero quaternion"):
        se3.quat_normalize(torch.zeros(4))


# ---------------------------------------------------------------------------------------------- Warp twins
@wp.kernel
def _twin_kernel(
    omega: wp.array(dtype=wp.vec3d),
    rho: wp.array(dtype=wp.vec3d),
    actions: wp.array(dtype=kse3.vec6d),
    R_exp: wp.array(dtype=wp.mat33d),
    w_log: wp.array(dtype=wp.vec3d),
    t_exp: wp.array(dtype=wp.vec3d),
    R_act: wp.array(dtype=wp.mat33d),
):
    i = wp.tid()
    R = kse3.so3_exp(omega[i])
    R_exp[i] = R
    w_log[i] = kse3.so3_log(R)
    t_exp[i] = kse3.se3_exp_translation(rho[i], omega[i])
    R_act[i] = kse3.action_rotation(actions[i])


def test_warp_twins_equal_torch():
    n = 64
    omega = torch.cat([_rand_rotvec(n - 4, 3.1), torch.tensor([[0, 0, 0], [1e-7, 0, 0], [0, 3.14159, 0], [1e-5, -2e-5, 0]])]).double()
    rho = torch.randn(n, 3, dtype=torch.float64)
    acts = torch.cat([torch.randn(n, 3), torch.rand(n, 3) - 0.5], -1).double()
    outs = [wp.empty(n, dtype=t) for t in (wp.mat33d, wp.vec3d, wp.vec3d, wp.mat33d)]
    wp.launch(_twin_kernel, dim=n, inputs=[wp.array(omega.numpy(), dtype=wp.vec3d), wp.array(rho.numpy(), dtype=wp.vec3d),
                                            wp.array(acts.numpy(), dtype=kse3.vec6d)], outputs=outs)
    R_exp, w_log, t_exp, R_act = (torch.from_numpy(o.numpy()) for o in outs)
    T = se3.se3_exp(torch.cat([rho, omega], -1))
    assert torch.allclose(R_exp, se3.so3_exp(omega), atol=1e-12)
    assert torch.allclose(w_log, se3.so3_log(se3.so3_exp(omega)), atol=1e-8)
    assert torch.allclose(t_exp, T[:, :3, 3], atol=1e-12)
    assert torch.allclose(R_act, se3.action_to_matrix(acts)[:, :3, :3], atol=1e-12)


# ------------------------------------------------------------------------- fp64 gradchecks (issue 15)
def _away_from_pi(n, seed):
    """Rotation vectors with angles in [0.2, 2.5] rad: away from 0's series switch and from the π branch cut."""
    g = torch.Generator().manual_seed(seed)
    axis = torch.nn.functional.normalize(torch.randn(n, 3, dtype=torch.float64, generator=g), dim=-1)
    return axis * (0.2 + 2.3 * torch.rand(n, 1, dtype=torch.float64, generator=g))


def _twists(n, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.cat([torch.randn(n, 3, dtype=torch.float64, generator=g), _away_from_pi(n, seed + 1)], -1)


def _actions(n, seed):
    """Per-step actions with |pitch| < 1.2 (off gimbal lock) and small angles (h·θ < π for h ≤ 3)."""
    g = torch.Generator().manual_seed(seed)
    return torch.cat([torch.randn(n, 3, dtype=torch.float64, generator=g),
                      0.8 * (torch.rand(n, 3, dtype=torch.float64, generator=g) - 0.5)], -1)


def _quats(n, seed):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, dtype=torch.float64, generator=g)
    q[:, 0] = q[:, 0].abs() + 0.5
    return q


@pytest.mark.parametrize("name,fn,make", [
    ("so3_exp", se3.so3_exp, lambda: _away_from_pi(4, 1)),
    ("so3_exp near 0", se3.so3_exp, lambda: 1e-4 * _away_from_pi(3, 2)),
    ("so3_log", lambda R: se3.so3_log(R), lambda: se3.so3_exp(_away_from_pi(4, 3))),
    ("se3_exp", se3.se3_exp, lambda: _twists(4, 4)),
    ("se3_log", se3.se3_log, lambda: se3.se3_exp(_twists(4, 5))),
    ("horizon_map h=3", lambda a: se3.horizon_map(a, 3.0), lambda: _actions(4, 6)),
    ("horizon_unmap h=2.5", lambda a: se3.horizon_unmap(a, 2.5), lambda: _actions(4, 7)),
    ("matrix_to_action", se3.matrix_to_action, lambda: se3.action_to_matrix(_actions(4, 8))),
    ("action_to_matrix", se3.action_to_matrix, lambda: _actions(4, 9)),
    ("quat_normalize", se3.quat_normalize, lambda: _quats(4, 10)),
    ("quat_to_matrix", se3.quat_to_matrix, lambda: _quats(4, 11)),
    ("matrix_to_quat", se3.matrix_to_quat, lambda: se3.so3_exp(_away_from_pi(4, 12))),
])
def test_fp64_gradcheck(name, fn, make):
    x = make().detach().requires_grad_(True)
    assert torch.autograd.gradcheck(fn, (x,), eps=1e-6, atol=1e-6, rtol=1e-4), name


def test_fp64_gradcheck_quaternion_products():
    q1 = se3.quat_normalize(_quats(4, 13)).detach().requires_grad_(True)
    q2 = se3.quat_normalize(_quats(4, 14)).detach().requires_grad_(True)
    v = torch.randn(4, 3, dtype=torch.float64).requires_grad_(True)
    assert torch.autograd.gradcheck(se3.quat_multiply, (q1, q2), eps=1e-6, atol=1e-6)
    assert torch.autograd.gradcheck(se3.quat_rotate, (q1, v), eps=1e-6, atol=1e-6)
    assert torch.autograd.gradcheck(se3.quat_conjugate, (q1,), eps=1e-6, atol=1e-6)


def test_horizon_map_composes_the_step_h_times():
    """Φ_h(a) for integer h is the step applied h times (a value check beside the gradchecks)."""
    a = _actions(5, 15)
    M = se3.action_to_matrix(a)
    M3 = M @ M @ M
    R3 = se3.action_to_matrix(se3.horizon_map(a, 3))[..., :3, :3]
    assert torch.allclose(R3, M3[..., :3, :3], atol=1e-10)
