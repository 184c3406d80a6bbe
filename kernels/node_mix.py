"""The world model's per-node combine of the edge kernel's segment outputs (inference only).

Each node of W's typed graph owns two CSR segments (splat i: the kNN segment i and the splat←part segment N + i;
part k: the part←splat segment 2N + k and the part←part segment 2N + P + k), and each segment's edge-attention
output row ``out [M, 22]`` (per head: Δ (3), V_j (3C), e (10), attention-weighted) is turned into the node's

    ΔV_cd = Σ_segments Σ_m a^m_τc out_m,d + b^m_τc out_m,3+3c+d     (τ the segment's edge type)
    agg   = [head mean of out_m,3+3C+k of the first segment; … of the second]          [20]

and the vector update ``V ← V + s_V · ΔV / RMS(ΔV)`` (RMS over the node's C·3 entries, + 1e-12 under the root).
The training path computes the same with :func:`wamwarp.models.world_model._segment_mix` (one dense
``[M·22, 3C + 20]`` product per segment type, through autograd); this kernel does the ~110 multiply-adds a node
needs instead of the product's 2 800 (a memory-bound pass) and has no backward: it is used only when nothing
records a gradient, and ``tests/test_world_model_kernels.py`` checks it against the product form.
"""

from __future__ import annotations

from typing import Any

import torch
import warp as wp

from wamwarp import _warp

from ._threads import run_parallel, split_range

__all__ = ["node_mix_update"]

N_VALUES = 22  # per head: Δ (3), V_j (3·3), e (10)
N_INV = 10


@wp.kernel(enable_backward=False)
def _node_mix_kernel(
    i_begin: int,  # first node of this launch
    n: int,  # splats (nodes 0 … n−1); parts are nodes n … n + p − 1
    p: int,
    heads: int,  # M ≤ 4
    out: wp.array3d(dtype=Any),  # [2n + 2p, 4, 22] the edge kernel's segment outputs
    gate_a: wp.array3d(dtype=Any),  # [4 types, M, 3]
    gate_b: wp.array3d(dtype=Any),  # [4 types, M, 3]
    scale: wp.array(dtype=Any),  # [1] s_V
    V: wp.array2d(dtype=Any),  # [n + p, 9] in: V, out: V + s_V ΔV / RMS(ΔV)
    agg: wp.array2d(dtype=Any),  # [n + p, 20] out
):
    i = i_begin + wp.tid()
    s1 = i
    s2 = n + i
    t1 = 0
    if i >= n:
        s1 = n + i
        s2 = n + p + i
        t1 = 2
    zero = scale[0] * type(scale[0])(0.0)
    inv_m = type(scale[0])(1.0) / type(scale[0])(float(heads))
    dv = wp.vector(zero, zero, zero, zero, zero, zero, zero, zero, zero)
    for half in range(2):
        s = s1
        t = t1
        if half == 1:
            s = s2
            t = t1 + 1
        for k in range(N_INV):
            acc = zero
            for m in range(heads):
                acc = acc + out[s, m, 12 + k]
            agg[i, half * N_INV + k] = acc * inv_m
        for m in range(heads):
            d0 = out[s, m, 0]
            d1 = out[s, m, 1]
            d2 = out[s, m, 2]
            for c in range(3):
                a = gate_a[t, m, c]
                b = gate_b[t, m, c]
                dv[3 * c + 0] = dv[3 * c + 0] + a * d0 + b * out[s, m, 3 + 3 * c + 0]
                dv[3 * c + 1] = dv[3 * c + 1] + a * d1 + b * out[s, m, 3 + 3 * c + 1]
                dv[3 * c + 2] = dv[3 * c + 2] + a * d2 + b * out[s, m, 3 + 3 * c + 2]
    r = wp.sqrt(wp.dot(dv, dv) / type(zero)(3.0) + type(zero)(1e-12))
    f = scale[0] / r
    for e in range(9):
        V[i, e] = V[i, e] + f * dv[e]


for _s in (wp.float32, wp.float64):
    wp.overload(_node_mix_kernel, {"i_begin": int, "n": int, "p": int, "heads": int, "out": wp.array3d(dtype=_s),
                                   "gate_a": wp.array3d(dtype=_s), "gate_b": wp.array3d(dtype=_s),
                                   "scale": wp.array(dtype=_s), "V": wp.array2d(dtype=_s),
                                   "agg": wp.array2d(dtype=_s)})


def node_mix_update(out: torch.Tensor, gate_a: torch.Tensor, gate_b: torch.Tensor, scale: torch.Tensor,
                    V: torch.Tensor, n: int, p: int, *, threads: int = 2) -> torch.Tensor:
    """Update ``V`` in place and return ``agg`` (module docstring); no gradient (refused when one is needed).

    Args:
        out ``[2n + 2p, 4, 22]`` contiguous: the edge kernel's output (heads beyond M ignored);
        gate_a, gate_b ``[4, M, 3]`` (M ≤ 4); scale: s_V (a 0-d tensor); V ``[n + p, 3, 3]`` contiguous, of
        out's dtype (float32 or float64) and device; n splats, p parts; threads: CPU launch threads (the
        result does not depend on it: each node is one thread's).

    Returns ``agg [n + p, 20]``.
    """
    nn_ = n + p
    if out.dim() != 3 or tuple(out.shape) != (2 * nn_, 4, N_VALUES) or not out.is_contiguous():
        raise ValueError(f"out: expected a contiguous [{2 * nn_}, 4, {N_VALUES}] tensor, got {list(out.shape)}")
    m = gate_a.shape[1] if gate_a.dim() == 3 else -1
    if tuple(gate_a.shape) != (4, m, 3) or tuple(gate_b.shape) != (4, m, 3) or not 1 <= m <= 4:
        raise ValueError(f"gate_a, gate_b: expected [4, M ≤ 4, 3], got {list(gate_a.shape)}, {list(gate_b.shape)}")
    if tuple(V.shape) != (nn_, 3, 3) or not V.is_contiguous():
        raise ValueError(f"V: expected a contiguous [{nn_}, 3, 3] tensor, got {list(V.shape)}")
    xs = (out, gate_a, gate_b, scale, V)
    if out.dtype not in (torch.float32, torch.float64) or any(x.dtype != out.dtype or x.device != out.device
                                                               for x in xs):
        raise ValueError("out, gate_a, gate_b, scale, V: one float32 / float64 dtype and one device")
    if torch.is_grad_enabled() and any(x.requires_grad for x in xs):
        raise ValueError("node_mix_update: inference only (no backward); use the product form with a gradient")
    agg = torch.empty(nn_, 2 * N_INV, dtype=out.dtype, device=out.device)
    if nn_ == 0:
        return agg
    device = _warp.device_of(out)
    wp.load_module(_node_mix_kernel.module, device=device)  # before the launch threads race to load it
    f = lambda x: wp.from_torch(x.detach().contiguous(), requires_grad=False)  # noqa: E731
    args = [int(n), int(p), int(m), f(out), f(gate_a), f(gate_b), f(scale.reshape(1)), f(V.reshape(nn_, 9)), f(agg)]
    run_parallel([(lambda b=b, e=e: wp.launch(_node_mix_kernel, dim=e - b, inputs=[b, *args], device=device,
                                              record_tape=False))
                  for b, e in split_range(nn_, 1 if device.is_cuda else threads)])
    return agg
