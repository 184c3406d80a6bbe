"""Fused typed-graph edge attention of the world model (paper Eqs. edge-geometry, typed-attention, vector-update).

One Warp thread per CSR segment (a destination node and one incoming edge type) does, for each edge
``e = (i ← j)`` of the segment, everything the layer needs per edge — without materialising any ``[E, width]``
tensor (the torch formulation builds a dozen of them: gathered vectors, invariants, the 32-wide hidden layer,
the value rows)::

    Δ = q_j − q_i,  d = |Δ|,  ⟨a, b⟩_n = a·b / (|a||b| + 1e-6)
    inv_e = [d; ⟨V_i,c, V_j,c⟩_n (c = 0..2); ⟨V_i,c, Δ⟩_n; ⟨V_j,c, Δ⟩_n]                      (10 invariants)
    hidden_e = pd_i + ps_j + We · inv_e      (pd = W_dst φ + b, ps = W_src φ: per-node halves of MLP_attn's
                                              first layer, computed once per node in torch)
    logits_em = Wo · silu(hidden_e) + bo     (M heads)
    w_em = softmax over the segment's edges of logits_em
    out[s, m] = Σ_e w_em · [Δ; V_j (9); inv_e]                                              (22 values)

Outputs: ``out [S, M, 22]`` and the normalised weights ``w [E, M]`` (the world model's w_ik), both
differentiable. The backward is written by hand (runtime loop bounds): it recomputes the per-edge quantities
instead of storing them, with

    G_em = ⟨g_out[s, m], value_e⟩ + g_w[e, m],   g_logit_em = w_em (G_em − Σ_e' w_e'm G_e'm)
    g_value_e = Σ_m w_em g_out[s, m],   g_hidden = silu'(hidden) ⊙ Woᵀ g_logit
    ∂⟨a,b⟩_n/∂a = b / D − (a·b) |b| â / D²,   D = |a||b| + 1e-6,   ∂d/∂Δ = Δ̂

and atomic accumulation into the node tensors (q, V, pd, ps) and the shared weights (We, Wo, bo).
:func:`edge_attention_reference` is the torch twin (the layer's former formulation, autograd); both are
generic over float32/float64.
"""

from __future__ import annotations

from typing import Any

import torch
import warp as wp

from wamwarp import _warp

__all__ = ["edge_attention", "edge_attention_reference", "N_VALUES", "N_INVARIANTS", "MAX_HEADS"]

N_INVARIANTS = 10
N_VALUES = 3 + 9 + N_INVARIANTS
MAX_HEADS = 8
EPS_DOT = 1e-6


@wp.func
def _node_vec(a: wp.array2d(dtype=Any), n: int, c: int):
    return wp.vector(a[n, 3 * c], a[n, 3 * c + 1], a[n, 3 * c + 2])


@wp.func
def _safe_unit(a: Any, na: Any):
    if na > type(na)(0.0):
        return a / na
    return a * type(na)(0.0)


@wp.func
def _ndot(a: Any, b: Any):
    """⟨a, b⟩_n."""
    return wp.dot(a, b) / (wp.length(a) * wp.length(b) + type(a[0])(EPS_DOT))


@wp.func
def _edge_values(q: wp.array2d(dtype=Any), V: wp.array2d(dtype=Any), i: int, j: int):
    """[Δ (3); V_j (9); inv (10)] of the edge i ← j as one 22-vector."""
    delta = wp.vector(q[j, 0] - q[i, 0], q[j, 1] - q[i, 1], q[j, 2] - q[i, 2])
    z = delta[0] * type(delta[0])(0.0)
    out = wp.vector(z, length=22)
    for d in range(3):
        out[d] = delta[d]
    for c in range(3):
        for d in range(3):
            out[3 + 3 * c + d] = V[j, 3 * c + d]
    out[12] = wp.length(delta)
    for c in range(3):
        vi = _node_vec(V, i, c)
        vj = _node_vec(V, j, c)
        out[13 + c] = _ndot(vi, vj)
        out[16 + c] = _ndot(vi, delta)
        out[19 + c] = _ndot(vj, delta)
    return out


@wp.func
def _silu(x: Any):
    return x / (type(x)(1.0) + wp.exp(-x))


@wp.kernel
def _forward_kernel(
    offsets: wp.array(dtype=wp.int32),  # [S + 1]
    dst: wp.array(dtype=wp.int32),  # [E] node i
    src: wp.array(dtype=wp.int32),  # [E] node j
    q: wp.array2d(dtype=Any),  # [Nn, 3]
    V: wp.array2d(dtype=Any),  # [Nn, 9]
    pd: wp.array2d(dtype=Any),  # [Nn, H]
    ps: wp.array2d(dtype=Any),  # [Nn, H]
    we: wp.array2d(dtype=Any),  # [H, 10]
    wo: wp.array2d(dtype=Any),  # [M, H]
    bo: wp.array(dtype=Any),  # [M]
    weights: wp.array2d(dtype=Any),  # [E, M] out
    out: wp.array3d(dtype=Any),  # [S, M, 22] out
):
    s = wp.tid()
    e0 = offsets[s]
    e1 = offsets[s + 1]
    hh = we.shape[0]
    mm = wo.shape[0]
    z = bo[0] * type(bo[0])(0.0)
    for m in range(mm):
        for c in range(22):
            out[s, m, c] = z
    if e1 == e0:
        return
    # one pass over the edges with an online softmax per head: out accumulates exp(l − running max)·value and
    # is rescaled when the max rises; the logits are kept in `weights` and normalised in a second, cheap pass
    mx = wp.vector(z, length=8)
    total = wp.vector(z, length=8)
    for e in range(e0, e1):
        i = dst[e]
        j = src[e]
        v = _edge_values(q, V, i, j)
        lg = wp.vector(z, length=8)
        for m in range(mm):
            lg[m] = bo[m]
        for k in range(hh):
            h = pd[i, k] + ps[j, k]
            for c in range(10):
                h = h + we[k, c] * v[12 + c]
            a = _silu(h)
            for m in range(mm):
                lg[m] = lg[m] + wo[m, k] * a
        for m in range(mm):
            weights[e, m] = lg[m]
            if e == e0:
                mx[m] = lg[m]
            elif lg[m] > mx[m]:
                scale = wp.exp(mx[m] - lg[m])
                total[m] = total[m] * scale
                for c in range(22):
                    out[s, m, c] = out[s, m, c] * scale
                mx[m] = lg[m]
            w = wp.exp(lg[m] - mx[m])
            total[m] = total[m] + w
            for c in range(22):
                out[s, m, c] = out[s, m, c] + w * v[c]
    for m in range(mm):
        for c in range(22):
            out[s, m, c] = out[s, m, c] / total[m]
    for e in range(e0, e1):
        for m in range(mm):
            weights[e, m] = wp.exp(weights[e, m] - mx[m]) / total[m]


@wp.func
def _ndot_grad(a: Any, b: Any, g: Any):
    """(∂/∂a, ∂/∂b) of g·⟨a, b⟩_n."""
    na = wp.length(a)
    nb = wp.length(b)
    den = na * nb + type(na)(EPS_DOT)
    ab = wp.dot(a, b)
    ga = g * (b / den - (ab * nb / (den * den)) * _safe_unit(a, na))
    gb = g * (a / den - (ab * na / (den * den)) * _safe_unit(b, nb))
    return ga, gb


@wp.kernel
def _backward_kernel(
    offsets: wp.array(dtype=wp.int32),
    dst: wp.array(dtype=wp.int32),
    src: wp.array(dtype=wp.int32),
    q: wp.array2d(dtype=Any),
    V: wp.array2d(dtype=Any),
    pd: wp.array2d(dtype=Any),
    ps: wp.array2d(dtype=Any),
    we: wp.array2d(dtype=Any),
    wo: wp.array2d(dtype=Any),
    weights: wp.array2d(dtype=Any),  # [E, M] normalised (saved)
    g_out: wp.array3d(dtype=Any),  # [S, M, 22]
    g_w: wp.array2d(dtype=Any),  # [E, M]
    g_q: wp.array2d(dtype=Any),  # out (atomic)
    g_V: wp.array2d(dtype=Any),
    g_pd: wp.array2d(dtype=Any),
    g_ps: wp.array2d(dtype=Any),
    g_we: wp.array2d(dtype=Any),
    g_wo: wp.array2d(dtype=Any),
    g_bo: wp.array(dtype=Any),
):
    s = wp.tid()
    e0 = offsets[s]
    e1 = offsets[s + 1]
    if e1 == e0:
        return
    hh = we.shape[0]
    mm = wo.shape[0]
    z = weights[e0, 0] * type(weights[e0, 0])(0.0)
    # Σ_e w_em G_em per head
    mean_g = wp.vector(z, length=8)
    for e in range(e0, e1):
        v = _edge_values(q, V, dst[e], src[e])
        for m in range(mm):
            g = g_w[e, m]
            for c in range(22):
                g = g + g_out[s, m, c] * v[c]
            mean_g[m] = mean_g[m] + weights[e, m] * g
    for e in range(e0, e1):
        i = dst[e]
        j = src[e]
        v = _edge_values(q, V, i, j)
        g_logit = wp.vector(z, length=8)
        gv = wp.vector(z, length=22)
        for m in range(mm):
            w = weights[e, m]
            g = g_w[e, m]
            for c in range(22):
                g = g + g_out[s, m, c] * v[c]
                gv[c] = gv[c] + w * g_out[s, m, c]
            g_logit[m] = w * (g - mean_g[m])
            wp.atomic_add(g_bo, m, g_logit[m])
        # through the attention MLP (hidden recomputed)
        for k in range(hh):
            h = pd[i, k] + ps[j, k]
            for c in range(10):
                h = h + we[k, c] * v[12 + c]
            sig = type(h)(1.0) / (type(h)(1.0) + wp.exp(-h))
            a = h * sig
            ga = z
            for m in range(mm):
                ga = ga + wo[m, k] * g_logit[m]
                wp.atomic_add(g_wo, m, k, g_logit[m] * a)
            gh = ga * sig * (type(h)(1.0) + h * (type(h)(1.0) - sig))
            wp.atomic_add(g_pd, i, k, gh)
            wp.atomic_add(g_ps, j, k, gh)
            for c in range(10):
                wp.atomic_add(g_we, k, c, gh * v[12 + c])
                gv[12 + c] = gv[12 + c] + we[k, c] * gh
        # through the values and invariants to Δ, V_i, V_j
        delta = wp.vector(v[0], v[1], v[2])
        g_delta = wp.vector(gv[0], gv[1], gv[2]) + gv[12] * _safe_unit(delta, v[12])
        for c in range(3):
            vi = _node_vec(V, i, c)
            vj = _node_vec(V, j, c)
            gi, gj = _ndot_grad(vi, vj, gv[13 + c])
            gi2, gd2 = _ndot_grad(vi, delta, gv[16 + c])
            gj3, gd3 = _ndot_grad(vj, delta, gv[19 + c])
            gi = gi + gi2
            gj = gj + gj3 + wp.vector(gv[3 + 3 * c], gv[4 + 3 * c], gv[5 + 3 * c])
            g_delta = g_delta + gd2 + gd3
            for d in range(3):
                wp.atomic_add(g_V, i, 3 * c + d, gi[d])
                wp.atomic_add(g_V, j, 3 * c + d, gj[d])
        for d in range(3):
            wp.atomic_add(g_q, j, d, g_delta[d])
            wp.atomic_add(g_q, i, d, -g_delta[d])


for _s in (wp.float32, wp.float64):
    _a1, _a2, _a3 = wp.array(dtype=_s), wp.array2d(dtype=_s), wp.array3d(dtype=_s)
    _i = wp.array(dtype=wp.int32)
    wp.overload(_forward_kernel, {"offsets": _i, "dst": _i, "src": _i, "q": _a2, "V": _a2, "pd": _a2, "ps": _a2,
                                  "we": _a2, "wo": _a2, "bo": _a1, "weights": _a2, "out": _a3})
    wp.overload(_backward_kernel, {"offsets": _i, "dst": _i, "src": _i, "q": _a2, "V": _a2, "pd": _a2, "ps": _a2,
                                   "we": _a2, "wo": _a2, "weights": _a2, "g_out": _a3, "g_w": _a2, "g_q": _a2,
                                   "g_V": _a2, "g_pd": _a2, "g_ps": _a2, "g_we": _a2, "g_wo": _a2, "g_bo": _a1})


def _wp(t):
    return wp.from_torch(t.contiguous(), requires_grad=False)


class _EdgeAttention(torch.autograd.Function):
    @staticmethod
    def forward(ctx, offsets, dst, src, q, V, pd, ps, we, wo, bo):
        s, e, m = offsets.shape[0] - 1, dst.shape[0], wo.shape[0]
        device = _warp.device_of(q)  # starts Warp's runtime before any wp.from_torch
        weights = torch.zeros(e, m, dtype=q.dtype, device=q.device)
        out = torch.zeros(s, m, N_VALUES, dtype=q.dtype, device=q.device)
        if s and e:
            wp.launch(_forward_kernel, dim=s,
                      inputs=[_wp(offsets), _wp(dst), _wp(src), _wp(q), _wp(V), _wp(pd), _wp(ps), _wp(we), _wp(wo),
                              _wp(bo)],
                      outputs=[_wp(weights), _wp(out)], device=device)
        ctx.save_for_backward(offsets, dst, src, q, V, pd, ps, we, wo, weights)
        return out, weights

    @staticmethod
    def backward(ctx, g_out, g_w):
        offsets, dst, src, q, V, pd, ps, we, wo, weights = ctx.saved_tensors
        device = _warp.device_of(q)
        grads = [torch.zeros_like(x) for x in (q, V, pd, ps, we, wo)] + [torch.zeros(wo.shape[0], dtype=q.dtype,
                                                                                      device=q.device)]
        g_out = torch.zeros(offsets.shape[0] - 1, wo.shape[0], N_VALUES, dtype=q.dtype, device=q.device) \
            if g_out is None else g_out.contiguous()
        g_w = torch.zeros_like(weights) if g_w is None else g_w.contiguous()
        if offsets.shape[0] > 1 and dst.shape[0]:
            wp.launch(_backward_kernel, dim=offsets.shape[0] - 1,
                      inputs=[_wp(offsets), _wp(dst), _wp(src), _wp(q), _wp(V), _wp(pd), _wp(ps), _wp(we), _wp(wo),
                              _wp(weights), _wp(g_out), _wp(g_w)],
                      outputs=[_wp(g) for g in grads], device=device)
        return (None, None, None, *grads)


def _check(offsets, dst, src, q, V, pd, ps, we, wo, bo) -> None:
    e = dst.shape[0]
    nn_ = q.shape[0]
    if offsets.dim() != 1 or offsets.shape[0] < 1 or int(offsets[0]) != 0 or int(offsets[-1]) != e:
        raise ValueError(f"offsets: expected [S + 1] rising from 0 to the {e} edges, got {list(offsets.shape)}")
    if bool((offsets[1:] < offsets[:-1]).any()):
        raise ValueError("offsets: must be non-decreasing")
    if src.shape != dst.shape or dst.dim() != 1:
        raise ValueError(f"dst/src: expected two [E] index vectors, got {list(dst.shape)}, {list(src.shape)}")
    if e and (int(torch.minimum(dst, src).min()) < 0 or int(torch.maximum(dst, src).max()) >= nn_):
        raise ValueError(f"dst/src: node indices must lie in [0, {nn_})")
    hidden = we.shape[0]
    for name, x, shape in (("q", q, (nn_, 3)), ("V", V, (nn_, 9)), ("pd", pd, (nn_, hidden)),
                           ("ps", ps, (nn_, hidden)), ("we", we, (hidden, N_INVARIANTS)),
                           ("wo", wo, (wo.shape[0], hidden)), ("bo", bo, (wo.shape[0],))):
        if tuple(x.shape) != shape:
            raise ValueError(f"{name}: expected shape {list(shape)}, got {list(x.shape)}")
        if x.dtype != q.dtype or x.device != q.device:
            raise TypeError(f"{name}: expected {q.dtype} on {q.device}, got {x.dtype} on {x.device}")
    if q.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"q: need float32 or float64, got {q.dtype}")
    if not 1 <= wo.shape[0] <= MAX_HEADS:
        raise ValueError(f"wo: 1…{MAX_HEADS} heads, got {wo.shape[0]}")
    for name, x in (("q", q), ("V", V), ("pd", pd), ("ps", ps)):
        if not torch.isfinite(x.detach()).all():
            raise ValueError(f"{name}: contains NaN or inf")


def edge_attention(offsets: torch.Tensor, dst: torch.Tensor, src: torch.Tensor, q: torch.Tensor, V: torch.Tensor,
                   pd: torch.Tensor, ps: torch.Tensor, we: torch.Tensor, wo: torch.Tensor,
                   bo: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The fused per-edge attention of one layer (module docstring).

    Args:
        offsets ``[S + 1]`` CSR segment bounds; dst, src ``[E]`` node ids of each edge (edges sorted by segment);
        q ``[Nn, 3]`` node positions (m); V ``[Nn, 3, 3]`` or ``[Nn, 9]`` vector channels; pd, ps ``[Nn, H]``;
        we ``[H, 10]``; wo ``[M, H]``; bo ``[M]``.

    Returns ``(out [S, M, 22], weights [E, M])``, differentiable in q, V, pd, ps, we, wo and bo.
    """
    V9 = V.reshape(V.shape[0], -1)
    _check(offsets, dst, src, q, V9, pd, ps, we, wo, bo)
    i32 = lambda x: x.to(torch.int32).contiguous()  # noqa: E731
    return _EdgeAttention.apply(i32(offsets), i32(dst), i32(src), q.contiguous(), V9.contiguous(), pd.contiguous(),
                                ps.contiguous(), we.contiguous(), wo.contiguous(), bo.contiguous())


def _normalized_dot(a, b, eps: float = EPS_DOT):
    return (a * b).sum(-1) / (torch.linalg.vector_norm(a, dim=-1) * torch.linalg.vector_norm(b, dim=-1) + eps)


def edge_invariants(q, V, dst, src):
    """Torch: ``(delta [E, 3], inv [E, 10])`` of the edges (the layer's Eq. edge-geometry)."""
    delta = q[src] - q[dst]
    d = torch.linalg.vector_norm(delta, dim=-1, keepdim=True)
    Vi, Vj = V[dst], V[src]
    inv = torch.cat([d, _normalized_dot(Vi, Vj), _normalized_dot(Vi, delta[:, None, :]),
                     _normalized_dot(Vj, delta[:, None, :])], 1)
    return delta, inv


def edge_attention_reference(offsets, dst, src, q, V, pd, ps, we, wo, bo):
    """Pure-torch twin of :func:`edge_attention` (autograd; materialises the per-edge tensors)."""
    from kernels.knn_attention import segment_attention_reference

    V3 = V.reshape(V.shape[0], 3, 3)
    dst, src = dst.long(), src.long()
    delta, inv = edge_invariants(q, V3, dst, src)
    hidden = pd[dst] + ps[src] + inv @ we.T
    logits = torch.nn.functional.silu(hidden) @ wo.T + bo
    values = torch.cat([delta, V3[src].reshape(-1, 9), inv], 1)
    return segment_attention_reference(offsets.long(), logits, values)
