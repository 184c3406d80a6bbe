"""Per-part SE(3) blending (paper Eq. residual-compose): part twists → per-splat transforms.

For splat ``i`` of object ``o`` with part weights ``w_ik`` (k < K_o, Σ_k w_ik = 1) over the object's part
residual twists ``δ_k = (ρ_k, ω_k)`` and the object's action transform ``g_a = (R_a, t_a)``::

    δ_i = Σ_k w_ik δ_k                     (Lie-algebra blend)
    Δg_i = Exp(δ_i) = (R_δ, t_δ)
    g_i = Δg_i ∘ g_a = (R_δ R_a, R_δ t_a + t_δ)

The output ``(rot_q [N, 4] (w,x,y,z), trans [N, 3])`` feeds :func:`kernels.transport.transport_splats` with
``index = arange(N)`` and the object centre as pivot, giving ``μ̂_i = c + R_i y_i + t_i`` (Eq. mean-update).

Parts per object are capped at :data:`MAX_PARTS` (the paper uses K ∈ {1, 3, 5}); the weight loop runs over
that constant bound (Warp unrolls it), so Warp's generated adjoint is exact. Generic over float32/float64.
"""

from __future__ import annotations

from typing import Any

import torch
import warp as wp

from wamwarp import _warp

from ._threads import run_parallel, split_range
from .se3 import quat_wp_to_wxyz, quat_wxyz_to_wp, se3_exp_translation, so3_exp

__all__ = ["MAX_PARTS", "blend_kernel", "blend_part_twists", "blend_part_twists_reference"]

MAX_PARTS = 5


@wp.kernel
def blend_kernel(
    weights: wp.array2d(dtype=Any),  # [N, MAX_PARTS], zero beyond the object's part count
    splat_part0: wp.array(dtype=wp.int32),  # [N] index of the object's first part in part_twists
    splat_nparts: wp.array(dtype=wp.int32),  # [N] the object's part count K_o (1..MAX_PARTS)
    splat_object: wp.array(dtype=wp.int32),  # [N] object index into action_q / action_t
    part_twists: wp.array2d(dtype=Any),  # [P, 6] (ρ, ω) per part
    action_q: wp.array(dtype=Any),  # [M] vec4 (w, x, y, z) rotation of g_a
    action_t: wp.array(dtype=Any),  # [M] vec3 translation of g_a
    rot_out: wp.array(dtype=Any),  # [N] vec4 (w, x, y, z)
    trans_out: wp.array(dtype=Any),  # [N] vec3
):
    i = wp.tid()
    p0 = splat_part0[i]
    kmax = splat_nparts[i]
    zero = weights[i, 0] * type(weights[i, 0])(0.0)
    rho = wp.vector(zero, zero, zero)
    omega = wp.vector(zero, zero, zero)
    for k in range(MAX_PARTS):  # constant bound: unrolled, so the adjoint is exact
        if k < kmax:
            w = weights[i, k]
            p = p0 + k
            rho = rho + w * wp.vector(part_twists[p, 0], part_twists[p, 1], part_twists[p, 2])
            omega = omega + w * wp.vector(part_twists[p, 3], part_twists[p, 4], part_twists[p, 5])
    R_d = so3_exp(omega)
    t_d = se3_exp_translation(rho, omega)
    o = splat_object[i]
    qa = quat_wxyz_to_wp(action_q[o])
    q_d = wp.quat_from_matrix(R_d)
    rot_out[i] = quat_wp_to_wxyz(q_d * qa)
    trans_out[i] = R_d * action_t[o] + t_d


for _s, _v3, _v4 in ((wp.float32, wp.vec3f, wp.vec4f), (wp.float64, wp.vec3d, wp.vec4d)):
    wp.overload(blend_kernel, {
        "weights": wp.array2d(dtype=_s), "splat_part0": wp.array(dtype=wp.int32),
        "splat_nparts": wp.array(dtype=wp.int32), "splat_object": wp.array(dtype=wp.int32),
        "part_twists": wp.array2d(dtype=_s), "action_q": wp.array(dtype=_v4), "action_t": wp.array(dtype=_v3),
        "rot_out": wp.array(dtype=_v4), "trans_out": wp.array(dtype=_v3)})


THREADS = 2
"""CPU launch threads of the forward (splats split into contiguous ranges; the result does not depend on it)."""
PARALLEL_MIN = 4096
"""Fewer splats: one launch."""


def _types(dtype):
    if dtype == torch.float32:
        return wp.float32, wp.vec3f, wp.vec4f
    if dtype == torch.float64:
        return wp.float64, wp.vec3d, wp.vec4d
    raise TypeError(f"blend: float32 or float64 tensors required, got {dtype}")


def _wp(t, dtype):
    return wp.from_torch(t.contiguous(), dtype=dtype, requires_grad=False)


class _BlendPartTwists(torch.autograd.Function):
    @staticmethod
    def forward(ctx, weights, part0, nparts, obj, part_twists, action_q, action_t):
        s, v3, v4 = _types(weights.dtype)
        n = weights.shape[0]
        rot = torch.empty(n, 4, dtype=weights.dtype, device=weights.device)
        trans = torch.empty(n, 3, dtype=weights.dtype, device=weights.device)
        if n:
            device = _warp.device_of(weights)
            shared = [_wp(part_twists, s), _wp(action_q, v4), _wp(action_t, v3)]

            def launch(b, e):  # splats b…e−1: the per-splat arrays sliced (each splat is independent)
                wp.launch(blend_kernel, dim=e - b, inputs=[_wp(weights[b:e], s), _wp(part0[b:e], wp.int32),
                                                           _wp(nparts[b:e], wp.int32), _wp(obj[b:e], wp.int32),
                                                           *shared],
                          outputs=[_wp(rot[b:e], v4), _wp(trans[b:e], v3)], device=device)

            ranges = split_range(n, 1 if device.is_cuda or n < PARALLEL_MIN else THREADS)
            if len(ranges) > 1:
                wp.load_module(blend_kernel.module, device=device)  # before the launch threads race to load it
            run_parallel([(lambda b=b, e=e: launch(b, e)) for b, e in ranges])
        ctx.save_for_backward(weights, part0, nparts, obj, part_twists, action_q, action_t)
        return rot, trans

    @staticmethod
    def backward(ctx, g_rot, g_trans):
        weights, part0, nparts, obj, part_twists, action_q, action_t = ctx.saved_tensors
        s, v3, v4 = _types(weights.dtype)
        n = weights.shape[0]
        gw, gp, gq, gt = (torch.zeros_like(x) for x in (weights, part_twists, action_q, action_t))
        if n:
            # allocate on the inputs' device (never a hard-coded CPU tensor)
            g_rot = torch.zeros(n, 4, dtype=weights.dtype, device=weights.device) if g_rot is None else g_rot
            g_trans = torch.zeros(n, 3, dtype=weights.dtype, device=weights.device) if g_trans is None else g_trans
            inputs = [_wp(weights, s), _wp(part0, wp.int32), _wp(nparts, wp.int32), _wp(obj, wp.int32),
                      _wp(part_twists, s), _wp(action_q, v4), _wp(action_t, v3)]
            outputs = [wp.empty(n, dtype=v4, device=inputs[0].device), wp.empty(n, dtype=v3, device=inputs[0].device)]
            wp.launch(blend_kernel, dim=n, inputs=inputs, outputs=outputs,
                      adj_inputs=[_wp(gw, s), None, None, None, _wp(gp, s), _wp(gq, v4), _wp(gt, v3)],
                      adj_outputs=[_wp(g_rot.contiguous(), v4), _wp(g_trans.contiguous(), v3)], adjoint=True,
                      device=_warp.device_of(weights))
        return gw, None, None, None, gp, gq, gt


def blend_part_twists(
    weights: torch.Tensor,  # [N, MAX_PARTS]
    splat_part0: torch.Tensor,  # [N] int
    splat_nparts: torch.Tensor,  # [N] int, 1..MAX_PARTS
    splat_object: torch.Tensor,  # [N] int
    part_twists: torch.Tensor,  # [P, 6]
    action_q: torch.Tensor,  # [M, 4] (w, x, y, z) unit
    action_t: torch.Tensor,  # [M, 3]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Blend part twists onto splats and compose with each object's action; differentiable in the weights,
    the part twists and the action. Returns ``(rot_q [N, 4], trans [N, 3])``."""
    n = weights.shape[0]
    if weights.dim() != 2 or weights.shape[1] != MAX_PARTS:
        raise ValueError(f"weights: expected shape [N, {MAX_PARTS}], got {list(weights.shape)}")
    for name, x in (("splat_part0", splat_part0), ("splat_nparts", splat_nparts), ("splat_object", splat_object)):
        if x.shape != (n,):
            raise ValueError(f"{name}: expected shape [{n}], got {list(x.shape)}")
    if part_twists.dim() != 2 or part_twists.shape[1] != 6:
        raise ValueError(f"part_twists: expected shape [P, 6], got {list(part_twists.shape)}")
    if action_q.shape[-1] != 4 or action_t.shape[-1] != 3 or action_q.shape[0] != action_t.shape[0]:
        raise ValueError(f"action_q/action_t: expected [M, 4] and [M, 3], got {list(action_q.shape)}, "
                         f"{list(action_t.shape)}")
    if n:
        if int(splat_nparts.min()) < 1 or int(splat_nparts.max()) > MAX_PARTS:
            raise ValueError(f"splat_nparts: part counts must lie in 1..{MAX_PARTS}")
        if int(splat_part0.min()) < 0 or int((splat_part0 + splat_nparts).max()) > part_twists.shape[0]:
            raise ValueError(f"splat_part0: part ranges exceed the {part_twists.shape[0]} part twists")
        if int(splat_object.min()) < 0 or int(splat_object.max()) >= action_q.shape[0]:
            raise ValueError(f"splat_object: object indices must lie in [0, {action_q.shape[0]})")
    return _BlendPartTwists.apply(weights, splat_part0.to(torch.int32), splat_nparts.to(torch.int32),
                                  splat_object.to(torch.int32), part_twists, action_q, action_t)


def blend_part_twists_reference(weights, splat_part0, splat_nparts, splat_object, part_twists, action_q, action_t):
    """Pure-torch twin of :func:`blend_part_twists` (autograd)."""
    from wamwarp import se3

    k = torch.arange(MAX_PARTS, device=weights.device)
    valid = k[None, :] < splat_nparts[:, None].long()
    idx = (splat_part0[:, None].long() + k[None, :]).clamp(max=part_twists.shape[0] - 1)
    delta = (torch.where(valid, weights, torch.zeros_like(weights))[..., None] * part_twists[idx]).sum(1)
    T = se3.se3_exp(delta)
    R_d, t_d = T[:, :3, :3], T[:, :3, 3]
    o = splat_object.long()
    rot = se3.quat_multiply(se3.matrix_to_quat(R_d), action_q[o])
    trans = (R_d @ action_t[o][..., None])[..., 0] + t_d
    return rot, trans
