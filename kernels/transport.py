"""Splat transport: apply per-splat SE(3) transforms about pivots to Gaussian means and rotations.

For splat ``i`` with transform index ``k = index[i]`` (rotation quaternion ``q_k`` (w,x,y,z), translation
``t_k``, pivot ``c_k``)::

    mean_out[i] = c_k + R(q_k) · (mean[i] − c_k) + t_k        (paper Eq. mean-update)
    rot_out[i]  = q_k ⊗ rot[i]                                 (rotation composed with the splat quaternion)

With one transform per object this is the engine's rigid step; with one transform per splat
(``index = arange(N)``) it is the world model's blended per-splat transform ``g_i = Exp(δ_i)∘g_a``.

The kernel is straight-line code (no loops), so Warp's generated adjoint is exact; it is launched with
``adjoint=True`` from :class:`TransportSplats` (a ``torch.autograd.Function``). Gradients with respect to the
per-transform inputs are accumulated atomically across the splats that share a transform. Generic over
float32 / float64 so fp64 ``torch.autograd.gradcheck`` runs through the same kernel.
"""

from __future__ import annotations

from typing import Any

import torch
import warp as wp

from wamwarp import _warp

from .se3 import quat_wp_to_wxyz, quat_wxyz_to_wp

__all__ = ["transport_kernel", "transport_splats", "transport_splats_reference", "TransportSplats",
           "appearance_transport"]


@wp.kernel
def transport_kernel(
    means: wp.array(dtype=Any),  # [N] vec3, metres
    rotations: wp.array(dtype=Any),  # [N] vec4 (w, x, y, z)
    index: wp.array(dtype=wp.int32),  # [N] transform of each splat, in [0, M)
    pivots: wp.array(dtype=Any),  # [M] vec3, rotation centre c_k
    rot_q: wp.array(dtype=Any),  # [M] vec4 (w, x, y, z), unit
    trans: wp.array(dtype=Any),  # [M] vec3, translation t_k
    means_out: wp.array(dtype=Any),  # [N] vec3
    rotations_out: wp.array(dtype=Any),  # [N] vec4
):
    i = wp.tid()
    k = index[i]
    q = quat_wxyz_to_wp(rot_q[k])
    y = means[i] - pivots[k]
    # μ + (R·y − y) + t  ==  c + R·y + t, written so an identity transform returns μ bit-exactly
    means_out[i] = means[i] + (wp.quat_rotate(q, y) - y) + trans[k]
    rotations_out[i] = quat_wp_to_wxyz(q * quat_wxyz_to_wp(rotations[i]))


for _s, _v3, _v4 in ((wp.float32, wp.vec3f, wp.vec4f), (wp.float64, wp.vec3d, wp.vec4d)):
    wp.overload(
        transport_kernel,
        {
            "means": wp.array(dtype=_v3),
            "rotations": wp.array(dtype=_v4),
            "index": wp.array(dtype=wp.int32),
            "pivots": wp.array(dtype=_v3),
            "rot_q": wp.array(dtype=_v4),
            "trans": wp.array(dtype=_v3),
            "means_out": wp.array(dtype=_v3),
            "rotations_out": wp.array(dtype=_v4),
        },
    )


def _vec_dtypes(dtype: torch.dtype):
    if dtype == torch.float32:
        return wp.vec3f, wp.vec4f
    if dtype == torch.float64:
        return wp.vec3d, wp.vec4d
    raise TypeError(f"transport: float32 or float64 tensors required, got {dtype}")


def _wp(t: torch.Tensor, dtype):
    return wp.from_torch(t.contiguous(), dtype=dtype, requires_grad=False)


class TransportSplats(torch.autograd.Function):
    """Differentiable splat transport through the Warp kernel (forward + Warp-generated adjoint)."""

    @staticmethod
    def forward(ctx, means, rotations, index, pivots, rot_q, trans):
        v3, v4 = _vec_dtypes(means.dtype)
        device = _warp.device_of(means)
        n = means.shape[0]
        means_out = torch.empty_like(means)
        rot_out = torch.empty_like(rotations)
        inputs = [_wp(means, v3), _wp(rotations, v4), _wp(index, wp.int32), _wp(pivots, v3), _wp(rot_q, v4),
                  _wp(trans, v3)]
        if n:
            wp.launch(transport_kernel, dim=n, inputs=inputs, outputs=[_wp(means_out, v3), _wp(rot_out, v4)],
                      device=device)
        ctx.save_for_backward(means, rotations, index, pivots, rot_q, trans)
        return means_out, rot_out

    @staticmethod
    def backward(ctx, g_means, g_rot):
        means, rotations, index, pivots, rot_q, trans = ctx.saved_tensors
        v3, v4 = _vec_dtypes(means.dtype)
        device = _warp.device_of(means)
        grads = [torch.zeros_like(x) for x in (means, rotations)] + [None] + [
            torch.zeros_like(x) for x in (pivots, rot_q, trans)
        ]
        if means.shape[0]:
            inputs = [_wp(means, v3), _wp(rotations, v4), _wp(index, wp.int32), _wp(pivots, v3), _wp(rot_q, v4),
                      _wp(trans, v3)]
            outputs = [wp.empty_like(inputs[0]), wp.empty_like(inputs[1])]
            adj_inputs = [_wp(grads[0], v3), _wp(grads[1], v4), None, _wp(grads[3], v3), _wp(grads[4], v4),
                          _wp(grads[5], v3)]
            g_means = torch.zeros_like(means) if g_means is None else g_means
            g_rot = torch.zeros_like(rotations) if g_rot is None else g_rot
            adj_outputs = [_wp(g_means, v3), _wp(g_rot, v4)]
            wp.launch(transport_kernel, dim=means.shape[0], inputs=inputs, outputs=outputs, adj_inputs=adj_inputs,
                      adj_outputs=adj_outputs, adjoint=True, device=device)
        return tuple(grads)


def _check(name, x, shape_tail, n=None):
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch tensor, got {type(x).__name__}")
    if x.dim() != 1 + len(shape_tail) or tuple(x.shape[1:]) != shape_tail or (n is not None and x.shape[0] != n):
        want = f"[{n if n is not None else 'N'}, {', '.join(map(str, shape_tail))}]"
        raise ValueError(f"{name}: expected shape {want}, got {list(x.shape)}")


def transport_splats(
    means: torch.Tensor,  # [N, 3]
    rotations: torch.Tensor,  # [N, 4] (w, x, y, z)
    index: torch.Tensor,  # [N] int, transform of each splat
    pivots: torch.Tensor,  # [M, 3]
    rot_q: torch.Tensor,  # [M, 4] (w, x, y, z), unit
    trans: torch.Tensor,  # [M, 3]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Move splats by per-transform SE(3) about pivots; differentiable in every float argument.

    Returns ``(means_out [N, 3], rotations_out [N, 4])``. Shapes and ``index`` range are checked here so a bad
    call fails with a message instead of reading out of bounds inside the kernel.
    """
    n = means.shape[0] if isinstance(means, torch.Tensor) else None
    _check("means", means, (3,))
    _check("rotations", rotations, (4,), n)
    _check("pivots", pivots, (3,))
    m = pivots.shape[0]
    _check("rot_q", rot_q, (4,), m)
    _check("trans", trans, (3,), m)
    if not isinstance(index, torch.Tensor) or index.shape != (n,):
        raise ValueError(f"index: expected an integer tensor of shape [{n}], got {getattr(index, 'shape', index)}")
    if n and (int(index.min()) < 0 or int(index.max()) >= m):
        raise ValueError(f"index: values must lie in [0, {m}), got [{int(index.min())}, {int(index.max())}]")
    if m and float((torch.linalg.vector_norm(rot_q.detach(), dim=-1) - 1).abs().max()) > 1e-3:
        raise ValueError("rot_q: transform quaternions must be unit length (the kernel's rotation formula assumes it)")
    dtype = means.dtype
    for name, x in (("rotations", rotations), ("pivots", pivots), ("rot_q", rot_q), ("trans", trans)):
        if x.dtype != dtype:
            raise TypeError(f"{name}: dtype {x.dtype} differs from means' {dtype}")
    return TransportSplats.apply(means, rotations, index.to(torch.int32), pivots, rot_q, trans)


def _rotate_like_warp(q: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Warp's ``quat_rotate`` formula x(2w²−1) + 2u(u·x) + 2w(u×x), q = (w, u); equal to R(q)x for unit q."""
    w, u = q[..., :1], q[..., 1:]
    return x * (2 * w * w - 1) + 2 * u * (u * x).sum(-1, keepdim=True) + 2 * w * torch.linalg.cross(u, x, dim=-1)


def transport_splats_reference(means, rotations, index, pivots, rot_q, trans):
    """Pure-torch twin of :func:`transport_splats` (autograd), for tests; same formulas, so same gradients."""
    from wamwarp import se3

    idx = index.long()
    y = means - pivots[idx]
    means_out = means + (_rotate_like_warp(rot_q[idx], y) - y) + trans[idx]
    rot_out = se3.quat_multiply(rot_q[idx], rotations)
    return means_out, rot_out


def appearance_transport(
    offsets: torch.Tensor,  # [N + 1] int, CSR rows of the splat kNN graph
    logits: torch.Tensor,  # [E] or [E, 1], MLP_T([φ_i; φ_j; d_ij]) per edge i ← j
    source: torch.Tensor,  # [E] int, j of each edge
    rgb: torch.Tensor,  # [S, 3] source colours
) -> tuple[torch.Tensor, torch.Tensor]:
    """Local colour transport of paper Eq. appearance-transport: ``T_ij = softmax_j(logits)``,
    ``rgb~_i = Σ_j T_ij rgb_j``. Runs the Warp segment-attention kernel with one head and the source colour
    as the per-edge value, so gradients reach both the logits and the colours. Returns ``(rgb~ [N, 3],
    T [E])``; a splat without neighbours gets zeros."""
    from .knn_attention import segment_attention

    lg = logits.reshape(-1, 1)
    if source.shape != (lg.shape[0],):
        raise ValueError(f"source: expected shape [{lg.shape[0]}], got {list(source.shape)}")
    out, w = segment_attention(offsets, lg, rgb[source.long()])
    return out[:, 0, :], w[:, 0]
