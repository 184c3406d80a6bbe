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

__all__ = ["node_mix_update", "node_mix_prepare"]

N_VALUES = 22  # per head: Δ (3), V_j (3·3), e (10)
N_INV = 10


@wp.func
def _segment_dv(out: wp.array2d(dtype=Any), s: int, heads: int, gate_a: wp.array3d(dtype=Any),
                gate_b: wp.array3d(dtype=Any), t: int, dv: Any):
    """``dv`` (9) + Σ_m a^m_tc out_m,d + b^m_tc out_m,3+3c+d of segment row ``s`` (``out`` [S, 4·22])."""
    for m in range(heads):
        o = m * 22
        d0 = out[s, o + 0]
        d1 = out[s, o + 1]
        d2 = out[s, o + 2]
        a0 = gate_a[t, m, 0]
        a1 = gate_a[t, m, 1]
        a2 = gate_a[t, m, 2]
        b0 = gate_b[t, m, 0]
        b1 = gate_b[t, m, 1]
        b2 = gate_b[t, m, 2]
        dv = dv + type(dv)(a0 * d0 + b0 * out[s, o + 3], a0 * d1 + b0 * out[s, o + 4], a0 * d2 + b0 * out[s, o + 5],
                           a1 * d0 + b1 * out[s, o + 6], a1 * d1 + b1 * out[s, o + 7], a1 * d2 + b1 * out[s, o + 8],
                           a2 * d0 + b2 * out[s, o + 9], a2 * d1 + b2 * out[s, o + 10], a2 * d2 + b2 * out[s, o + 11])
    return dv


@wp.kernel(enable_backward=False)
def _node_mix_kernel(
    i_begin: int,  # first node of this launch
    n: int,  # splats (nodes 0 … n−1); parts are nodes n … n + p − 1
    p: int,
    heads: int,  # M ≤ 4
    out: wp.array2d(dtype=Any),  # [2n + 2p, 4·22] the edge kernel's segment outputs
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
    inv_m = type(zero)(1.0) / type(zero)(heads)
    dv = wp.vector(zero, zero, zero, zero, zero, zero, zero, zero, zero)
    dv = _segment_dv(out, s1, heads, gate_a, gate_b, t1, dv)
    dv = _segment_dv(out, s2, heads, gate_a, gate_b, t1 + 1, dv)
    for k in range(N_INV):
        e1 = out[s1, 12 + k]
        e2 = out[s2, 12 + k]
        for m in range(1, heads):
            e1 = e1 + out[s1, m * 22 + 12 + k]
            e2 = e2 + out[s2, m * 22 + 12 + k]
        agg[i, k] = e1 * inv_m
        agg[i, N_INV + k] = e2 * inv_m
    f = scale[0] / wp.sqrt(wp.dot(dv, dv) / type(zero)(3.0) + type(zero)(1e-12))
    for e in range(9):
        V[i, e] = V[i, e] + f * dv[e]


for _s in (wp.float32, wp.float64):
    wp.overload(_node_mix_kernel, {"i_begin": int, "n": int, "p": int, "heads": int, "out": wp.array2d(dtype=_s),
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
    agg, launch = node_mix_prepare(out, gate_a, gate_b, scale, V, n, p)
    if n + p:
        run_parallel([(lambda b=b, e=e: launch(b, e))
                      for b, e in split_range(n + p, 1 if out.device.type == "cuda" else threads)])
    return agg


def node_mix_prepare(out: torch.Tensor, gate_a: torch.Tensor, gate_b: torch.Tensor, scale: torch.Tensor,
                     V: torch.Tensor, n: int, p: int):
    """:func:`node_mix_update` in pieces: checks the inputs (as it does) and returns ``(agg, launch)``, where
    ``agg [n + p, 20]`` is the (not yet written) output and ``launch(begin, end)`` updates nodes begin…end−1 (V
    rows in place, their agg rows) on the calling thread — for a caller that runs each node block's later work
    right after its mix (W's inference layers); every node must be launched exactly once."""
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
        return agg, lambda b, e: None
    device = _warp.device_of(out)
    wp.load_module(_node_mix_kernel.module, device=device)  # before the launch threads race to load it
    f = lambda x: wp.from_torch(x.detach().contiguous(), requires_grad=False)  # noqa: E731
    args = [int(n), int(p), int(m), f(out.reshape(2 * nn_, 4 * N_VALUES)), f(gate_a), f(gate_b), f(scale.reshape(1)),
            f(V.reshape(nn_, 9)), f(agg)]

    def launch(b: int, e: int) -> None:
        if not 0 <= b <= e <= nn_:
            raise ValueError(f"node range [{b}, {e}) outside [0, {nn_})")
        if e > b:
            wp.launch(_node_mix_kernel, dim=e - b, inputs=[b, *args], device=device, record_tape=False)

    return agg, launch
