"""The world model W of 4DGS-WAM (paper Sec. "Future Prediction", appendix "World Model"), number for number.

Per dynamic object ``o`` with ``N`` splats, its target-horizon action ``g_a = (R_a, t_a)`` (a world-frame motion
about the object centre, the engine's convention) and the horizon ``h`` (frames)::

    c = mean of the active splats,  y_i = μ_i − c                       (Eq. centered-splats)
    p_1..p_K = farthest-point seeds of {y_i},  K = 1 / 3 / 5            vehicles & unknown / two-wheelers / people
    φ⁰_i = Emb([log sc_i; rgb_i; α_i; h]),  V⁰_i = [y_i; t_a; ω_a]      (Eq. splat-lift), ω_a = Log R_a
    φ⁰_k = Emb([0₃; 0₃; 1; h]),            V⁰_k = [p_k; t_a; ω_a]      (Eq. part-lift)
    4 typed geometric tensor layers (width 128, 4 heads, 3 vector channels, dropout 0.05) on the graph
        splat←splat kNN (k = 16), splat←part and part←splat complete, part←part complete (no self edges)
    δ_k = 0.2·tanh MLP_δ([φ_k; vec V_k; t_a; ω_a; ι_a; h])              (Eq. part-twist), last layer zero
    w_ik = last layer's splat←part attention averaged over heads (Σ_k w_ik = 1, differentiable)
    δ_i = Σ_k w_ik δ_k,  g_i = Exp(δ_i)∘g_a,  μ̂_i = c + R_i y_i + t_i,  r̂_i = q(R_i) ⊗ r_i
    appearance: T_ij = softmax_j MLP_T([φ_i; φ_j; d_ij]) on the kNN graph, bounded residual head (zero-init)

Each layer (Eqs. edge-geometry … scalar-update), for an edge i ← j of type τ with Δ_ij = q_j − q_i::

    e_ij = [d_ij; ⟨V_i, V_j⟩_n; ⟨V_i, Δ_ij⟩_n; ⟨V_j, Δ_ij⟩_n]          (1 + 3·3 = 10 invariants, per channel)
    w^m_ij = softmax over j of the same type of MLP_attn([φ_i; φ_j; e_ij])_m
    ΔV_i = Σ_m Σ_j w^m_ij (a^m_τ ⊙ Δ_ij + b^m_τ ⊙ V_j)                  (gates per layer, head, type, channel)
    agg_i = attention-weighted e_ij, averaged over heads, one block per incoming edge type (2 × 10)
    φ ← φ + s_φ·[(1 + γ) ⊙ Dropout(SwiGLU([RMSNorm φ; agg])) + β],  (γ, β) = FiLM(ι_a),  ι_a = [θ, |t_a|, h]
    V ← V + s_V · ΔV / RMS(ΔV)                                            (RMS over the node's channels)

Choices the paper leaves open (documented in docs/world_model.md): the softmax runs per (node, edge type),
which makes Σ_k w_ik = 1 hold exactly; ⟨a, b⟩_n = a·b / (|a||b| + 1e-6); the attention MLP's first layer is
split per input block (the same function as a linear layer on the concatenation, without materialising
it per edge), hidden widths are 16 for the attention MLP (it runs on ~17 edges per splat; the last layer's
can be set apart, ``WorldModelConfig.attn_hidden_last``), 32 for the colour transport and the appearance
head, 128 for the decoder and SwiGLU;
the twist decoder reads its vector inputs in a per-part frame built from V_k by Gram–Schmidt and maps its
output back, so W stays SE(3)-equivariant with the componentwise 0.2·tanh bound of the paper.

The Warp kernels: :func:`kernels.knn_graph.knn_graph` (cell-grid kNN), :func:`kernels.edge_attention.edge_attention`
(each layer's fused per-edge invariants, attention MLP, segment softmax and aggregation; gradients into V, the
node projections, the MLP weights and through the weights w),
:func:`kernels.blend.blend_part_twists` (blend + composition, differentiable in w_ik),
:func:`kernels.transport.transport_splats` (mean/rotation update); the colour transport T_ij runs through
the edge kernel too (distance-only logits, the colour as the value); at inference
:func:`kernels.node_mix.node_mix_update` combines each node's two segment rows into ΔV, the V update and the
pooled invariants (training: the same function as dense products through autograd). torch does the per-node MLPs.
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from kernels.blend import MAX_PARTS, blend_part_twists
from kernels.edge_attention import edge_attention
from kernels.knn_graph import knn_graph
from kernels._threads import one_torch_thread, run_dynamic, run_parallel, split_range
from kernels.edge_attention import HIDDEN as EDGE_HIDDEN_MAX, THREADS as EDGE_THREADS
from kernels.node_mix import node_mix_prepare, node_mix_update
from kernels.transport import transport_splats
from wamwarp.models._layers import RMSNorm

__all__ = ["WorldModel", "WorldModelConfig", "ObjectBatch", "WorldOutput", "parts_for_category",
           "widen_last_attention", "PARTS_BY_CATEGORY", "object_centers", "load_default_world_model",
           "DEFAULT_WORLD_MODEL_PATH", "TWIST_BOUND", "APPEARANCE_BOUNDS", "OPACITY_CLAMP"]

SH_C0 = 0.28209479177387814
TWIST_BOUND = 0.2
"""δ_k = 0.2·tanh(·) (Eq. part-twist)."""
APPEARANCE_BOUNDS = {"lambda_rgb": 0.5, "beta": 0.5, "rgb_residual": 0.5, "opacity_logit": 3.0, "log_scale": 0.223}
"""λ^rgb ∈ [−0.5, 0.5]³, β ∈ [−0.5, 0.5], d^rgb clamped to [−0.5, 0.5], d^α ∈ [−3, 3], d^log sc ∈ [−0.223, 0.223]³."""
OPACITY_CLAMP = 1e-4
"""α is clamped to [1e-4, 1 − 1e-4] before its logit (Eq. appearance-apply-a)."""
DEFAULT_WORLD_MODEL_PATH = Path(__file__).resolve().parents[1] / "assets" / "world_model" / "world_model.safetensors"
FORMAT_NAME = "wamwarp-world-model-v1"

# Part tokens per category (appendix "Part-token construction"); keys are lower-case KITTI class names and
# aliases. "unknown"/"misc"/"dontcare" are the paper's unrecognised categories (K = 1, the rigid fallback).
PARTS_BY_CATEGORY: dict[str, int] = {
    **{c: 1 for c in ("car", "van", "truck", "bus", "tram", "train", "misc", "dontcare", "unknown")},
    **{c: 3 for c in ("cyclist", "bicycle", "motorcycle", "motorcyclist", "motorbike")},
    **{c: 5 for c in ("pedestrian", "person", "person_sitting", "people")},
}
CATEGORY_GROUPS = {1: "vehicle", 3: "two_wheeler", 5: "person"}


def parts_for_category(category) -> int:
    """K for a category name (case-insensitive); ``ValueError`` for a name not in :data:`PARTS_BY_CATEGORY`."""
    if not isinstance(category, str) or category.strip().lower() not in PARTS_BY_CATEGORY:
        raise ValueError(f"category: {category!r} is not a known category (known: {sorted(PARTS_BY_CATEGORY)}; "
                         "use 'unknown' for an unrecognised object, which gets K = 1)")
    return PARTS_BY_CATEGORY[category.strip().lower()]


@dataclass(frozen=True)
class WorldModelConfig:
    """Hyper-parameters; the defaults are the paper's (widths of hidden layers it leaves open are ours)."""

    width: int = 128
    layers: int = 4
    heads: int = 4
    vector_channels: int = 3
    dropout: float = 0.05
    knn_k: int = 16
    attn_hidden: int = 16     # 32 / 256 until the fifth session: 1.29 s per 50k-splat step, 16 / 128 0.91 s
    attn_hidden_last: int = 0  # the last layer's attention MLP width (its w_ik route the twists); 0: attn_hidden
    swiglu_hidden: int = 128
    decoder_hidden: int = 128
    appearance_hidden: int = 32

    def validate(self) -> None:
        if self.vector_channels != 3:
            raise ValueError("vector_channels: the splat/part lifts define exactly 3 vector rows (y, t_a, ω_a)")
        for name in ("width", "layers", "heads", "knn_k", "attn_hidden", "swiglu_hidden", "decoder_hidden",
                     "appearance_hidden"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be ≥ 1, got {getattr(self, name)}")
        if not 0 <= int(self.attn_hidden_last) <= EDGE_HIDDEN_MAX:
            raise ValueError(f"attn_hidden_last: must be in 0…{EDGE_HIDDEN_MAX} (0: attn_hidden; the edge kernel's "
                             f"largest width), got {self.attn_hidden_last}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"dropout: must be in [0, 1), got {self.dropout}")

    def layer_attn_hidden(self, index: int) -> int:
        """The attention MLP's hidden width of layer ``index`` (0 … layers − 1): ``attn_hidden_last`` for the
        last layer when set, else ``attn_hidden``."""
        if not 0 <= index < self.layers:
            raise ValueError(f"layer index {index} outside 0…{self.layers - 1}")
        last = index == self.layers - 1 and int(self.attn_hidden_last) > 0
        return int(self.attn_hidden_last) if last else int(self.attn_hidden)


# ---------------------------------------------------------------------------------------------- inputs / outputs
@dataclass
class ObjectBatch:
    """Packed objects (torch tensors on one device, one float dtype).

    Attributes:
        means ``[N, 3]`` world metres; rotations ``[N, 4]`` (w, x, y, z); log_scales ``[N, 3]``;
        opacity_logits ``[N]``; sh_dc ``[N, 3]`` (the DC SH coefficient, colour = 0.5 + C0·dc);
        splat_object ``[N]`` int in [0, B); active ``[N]`` bool (splats that define the centre);
        action_R ``[B, 3, 3]``, action_t ``[B, 3]``: g_a about the centre; h ``[B]`` frames;
        n_parts ``[B]`` int K per object.
    """

    means: torch.Tensor
    rotations: torch.Tensor
    log_scales: torch.Tensor
    opacity_logits: torch.Tensor
    sh_dc: torch.Tensor
    splat_object: torch.Tensor
    action_R: torch.Tensor
    action_t: torch.Tensor
    h: torch.Tensor
    n_parts: torch.Tensor
    active: torch.Tensor | None = None
    action_q: torch.Tensor | None = None  # [B, 4] (w, x, y, z) of action_R, when the caller has it exactly

    def validate(self) -> None:
        n = self.means.shape[0]
        b = self.action_t.shape[0]
        for name, x, tail in (("means", self.means, (3,)), ("rotations", self.rotations, (4,)),
                              ("log_scales", self.log_scales, (3,)), ("opacity_logits", self.opacity_logits, ()),
                              ("sh_dc", self.sh_dc, (3,)), ("splat_object", self.splat_object, ())):
            if tuple(x.shape) != (n, *tail):
                raise ValueError(f"{name}: expected shape {[n, *tail]}, got {list(x.shape)}")
        if tuple(self.action_R.shape) != (b, 3, 3) or tuple(self.h.shape) != (b,) or tuple(self.n_parts.shape) != (b,):
            raise ValueError(f"action_R/h/n_parts: expected [{b}, 3, 3], [{b}], [{b}], got "
                             f"{list(self.action_R.shape)}, {list(self.h.shape)}, {list(self.n_parts.shape)}")
        for name, x in (("means", self.means), ("action_R", self.action_R), ("action_t", self.action_t),
                        ("h", self.h)):
            if not torch.isfinite(x.detach()).all():
                raise ValueError(f"{name}: contains NaN or inf")
        if b and not bool((self.h > 0).all()):
            raise ValueError(f"h: horizons must be > 0 frames, got {self.h.tolist()}")
        counts = torch.bincount(self.splat_object.long(), minlength=b) if n else torch.zeros(b, dtype=torch.long)
        if n and (int(self.splat_object.min()) < 0 or int(self.splat_object.max()) >= b):
            raise ValueError(f"splat_object: indices must lie in [0, {b})")
        few = torch.nonzero(counts < 2).reshape(-1).tolist()
        if few:
            raise ValueError(f"objects {few}: W needs at least 2 splats per object (got {counts[few].tolist()})")
        if b and (int(self.n_parts.min()) < 1 or int(self.n_parts.max()) > MAX_PARTS):
            raise ValueError(f"n_parts: must lie in 1…{MAX_PARTS}, got {self.n_parts.tolist()}")


@dataclass
class WorldOutput:
    """W's prediction for a batch: new splat fields plus the intermediate quantities (all differentiable).

    means ``[N, 3]``, rotations ``[N, 4]``, log_scales ``[N, 3]``, opacity_logits ``[N]``, sh_dc ``[N, 3]``;
    rot_q ``[N, 4]`` / trans ``[N, 3]`` the composed g_i about pivots ``[N, 3]`` (the object centre);
    centers ``[B, 3]``; part_twists ``[P, 6]`` (ρ, ω); part_weights ``[N, MAX_PARTS]`` (w_ik);
    part_seeds ``[P, 3]`` centred; part_object ``[P]``.
    """

    means: torch.Tensor
    rotations: torch.Tensor
    log_scales: torch.Tensor
    opacity_logits: torch.Tensor
    sh_dc: torch.Tensor
    rot_q: torch.Tensor
    trans: torch.Tensor
    pivots: torch.Tensor
    centers: torch.Tensor
    part_twists: torch.Tensor
    part_weights: torch.Tensor
    part_seeds: torch.Tensor
    part_object: torch.Tensor


def object_centers(means: torch.Tensor, splat_object: torch.Tensor, n_objects: int,
                   active: torch.Tensor | None = None) -> torch.Tensor:
    """``[B, 3]`` mean of each object's active splats (all its splats when none is active), summed in float64
    so the engine's rigid pivot and W's centre are the same numbers. Differentiable in ``means``."""
    idx = splat_object.long()
    m64 = means.to(torch.float64)
    w = torch.ones(means.shape[0], dtype=torch.float64, device=means.device)
    if active is not None:
        act = active.to(torch.bool)
        has = torch.zeros(n_objects, dtype=torch.float64, device=means.device).index_add(0, idx, act.to(torch.float64))
        w = torch.where(act | (has[idx] == 0), w, torch.zeros_like(w))
    total = torch.zeros(n_objects, 3, dtype=torch.float64, device=means.device).index_add(0, idx, m64 * w[:, None])
    count = torch.zeros(n_objects, dtype=torch.float64, device=means.device).index_add(0, idx, w)
    return (total / count.clamp(min=1)[:, None]).to(means.dtype)


def farthest_point_seeds(y: torch.Tensor, splat_object: torch.Tensor, n_parts: torch.Tensor) -> torch.Tensor:
    """Indices ``[P]`` of K_o farthest-point seeds per object, objects in order: the first seed is the splat
    farthest from the centre (y = 0), each next one the farthest from the seeds so far. Depends only on the
    positions (not on the splats' order, barring exact ties)."""
    out = []
    yd = y.detach()
    obj = splat_object.long()
    for o in range(n_parts.shape[0]):
        idx = torch.nonzero(obj == o).reshape(-1)
        pts = yd[idx]
        dist = (pts * pts).sum(1)
        chosen = []
        for _ in range(int(n_parts[o])):
            j = int(torch.argmax(dist))
            chosen.append(j)
            dist = torch.minimum(dist, ((pts - pts[j]) ** 2).sum(1))
            dist[chosen] = -1.0
        out.append(idx[torch.tensor(chosen, device=idx.device)])
    return torch.cat(out) if out else torch.zeros(0, dtype=torch.long, device=y.device)


def spatial_order(y: torch.Tensor, splat_object: torch.Tensor, bits: int = 10) -> torch.Tensor:
    """``[N]`` permutation (new → old) listing the splats object by object (objects in order) and, within an
    object, along a Morton (Z-order) curve of ``y`` quantised to ``2^bits`` cells per axis of its bounding box;
    splats in the same cell keep their input order. Only a memory layout: W's function does not depend on it."""
    n = y.shape[0]
    if n == 0:
        return torch.zeros(0, dtype=torch.long, device=y.device)
    obj = splat_object.long()
    yd = y.detach()
    b = int(obj.max()) + 1
    lo = torch.full((b, 3), float("inf"), dtype=yd.dtype, device=yd.device).scatter_reduce(
        0, obj[:, None].expand(-1, 3), yd, reduce="amin")
    hi = torch.full((b, 3), float("-inf"), dtype=yd.dtype, device=yd.device).scatter_reduce(
        0, obj[:, None].expand(-1, 3), yd, reduce="amax")
    cells = (1 << bits) - 1
    u = ((yd - lo[obj]) / (hi - lo).clamp(min=1e-12)[obj] * cells).round().clamp(0, cells).long()  # [N, 3]
    # bit b of axis d goes to bit 3b + d: each axis's bits spread by a table of the 2^bits cell indices
    v = torch.arange(cells + 1, device=yd.device)
    spread = torch.zeros_like(v)
    for bit in range(bits):
        spread |= ((v >> bit) & 1) << (3 * bit)
    code = spread[u[:, 0]] | (spread[u[:, 1]] << 1) | (spread[u[:, 2]] << 2)
    return torch.argsort(obj * (1 << (3 * bits)) + code, stable=True)


# ---------------------------------------------------------------------------------------------- the graph
@dataclass
class TypedGraph:
    """CSR segments of the typed graph; node ids: splats 0…N−1, parts N…N+P−1.

    Segments, in order: splat←splat kNN (N), splat←part (N), part←splat (P), part←part (P); edges are sorted by
    segment; ``offsets [S + 1]``; ``dst``/``src`` ``[E]`` node ids; ``seg_type [S]`` in 0…3."""

    offsets: torch.Tensor
    dst: torch.Tensor
    src: torch.Tensor
    seg_type: torch.Tensor
    n_splats: int
    n_parts: int
    knn_edges: int  # edges 0 … knn_edges−1 are the kNN block (segments 0 … N−1)
    part_edge_range: tuple[int, int]  # the splat←part block


def build_typed_graph(y: torch.Tensor, splat_object: torch.Tensor, part_object: torch.Tensor,
                      part0: torch.Tensor, n_parts: torch.Tensor, k: int,
                      tie_key: torch.Tensor | None = None, index_dtype: torch.dtype = torch.long) -> TypedGraph:
    """The typed graph of :class:`TypedGraph` (splats grouped by object); ``offsets``, ``dst`` and ``src`` of
    ``index_dtype`` (W passes int32, the kernels' index type: no int64 copy of the ~1 M edges to convert)."""
    dev = y.device
    n, p = y.shape[0], part_object.shape[0]
    obj = splat_object.long()
    # splat ← splat kNN (cell-grid kernel); rows are nearest first with -1 padding at the end
    nbr = knn_graph(y, obj, k=k, tie_key=tie_key, index_dtype=index_dtype)  # ties: by tie_key (default the index)
    full = bool((nbr[:, -1] >= 0).all())  # every row full (objects of > k splats): no mask, no per-row counts
    if full:
        cnt0 = torch.full((n,), nbr.shape[1], dtype=torch.long, device=dev)
        dst0 = src0 = None  # written straight into the edge arrays below
    else:
        valid = nbr >= 0
        cnt0 = valid.sum(1)
        dst0 = torch.arange(n, device=dev).repeat_interleave(cnt0)
        src0 = nbr[valid]
    # splat ← part: every part of the splat's object
    kk = n_parts.long()[obj]
    dst1 = torch.arange(n, device=dev).repeat_interleave(kk)
    first = torch.cumsum(kk, 0) - kk
    local = torch.arange(int(kk.sum()), device=dev) - first.repeat_interleave(kk)
    src1 = n + part0.long()[obj].repeat_interleave(kk) + local
    # part ← splat: every splat of the part's object (splats grouped by object, stable)
    order = torch.argsort(obj, stable=True)
    n_per_obj = torch.bincount(obj, minlength=n_parts.shape[0])
    obj_first = torch.cumsum(n_per_obj, 0) - n_per_obj
    cnt2 = n_per_obj[part_object.long()]
    dst2 = n + torch.arange(p, device=dev).repeat_interleave(cnt2)
    start2 = obj_first[part_object.long()]
    local2 = torch.arange(int(cnt2.sum()), device=dev) - (torch.cumsum(cnt2, 0) - cnt2).repeat_interleave(cnt2)
    src2 = order[start2.repeat_interleave(cnt2) + local2]
    # part ← part: the other parts of the object
    kp = n_parts.long()[part_object.long()]
    dst3_all = torch.arange(p, device=dev).repeat_interleave(kp)
    base = part0.long()[part_object.long()]
    local3 = torch.arange(int(kp.sum()), device=dev) - (torch.cumsum(kp, 0) - kp).repeat_interleave(kp)
    src3_all = base.repeat_interleave(kp) + local3
    keep = src3_all != dst3_all
    dst3, src3 = n + dst3_all[keep], n + src3_all[keep]
    cnt3 = kp - 1

    counts = torch.cat([cnt0, kk, cnt2, cnt3])
    offsets = torch.cat([torch.zeros(1, dtype=torch.long, device=dev), torch.cumsum(counts, 0)]).to(index_dtype)
    seg_type = torch.cat([torch.full((n,), 0), torch.full((n,), 1), torch.full((p,), 2), torch.full((p,), 3)]).to(dev)
    e0, e1 = int(cnt0.sum()), int(cnt0.sum() + kk.sum())
    def cat(xs):  # the edge blocks in index_dtype, one after the other
        return torch.cat([x.to(index_dtype) for x in xs])

    if full:  # the kNN block (most of the edges) written in place: no int64 copy, no concatenation
        rest_d, rest_s = cat([dst1, dst2, dst3]), cat([src1, src2, src3])
        dst = torch.empty(e0 + rest_d.shape[0], dtype=index_dtype, device=dev)
        src = torch.empty_like(dst)
        dst[:e0].view(n, -1).copy_(torch.arange(n, device=dev, dtype=index_dtype)[:, None].expand(n, nbr.shape[1]))
        src[:e0].view(n, -1).copy_(nbr)
        dst[e0:], src[e0:] = rest_d, rest_s
    else:
        dst, src = cat([dst0, dst1, dst2, dst3]), cat([src0, src1, src2, src3])
    return TypedGraph(offsets=offsets, dst=dst, src=src, seg_type=seg_type, n_splats=n, n_parts=p, knn_edges=e0,
                      part_edge_range=(e0, e1))


class SwiGLU(nn.Module):
    def __init__(self, dim_in: int, hidden: int, dim_out: int):
        super().__init__()
        self.gate_up = nn.Linear(dim_in, 2 * hidden)
        self.down = nn.Linear(hidden, dim_out)

    def forward(self, x):
        g, u = self.gate_up(x).chunk(2, -1)
        return self.down(F.silu(g) * u)


N_EDGE_TYPES = 4
N_INVARIANTS = 1 + 3 * 3  # d, ⟨V_i,V_j⟩_n, ⟨V_i,Δ⟩_n, ⟨V_j,Δ⟩_n per vector channel


def _segment_mix(gate_a: torch.Tensor, gate_b: torch.Tensor) -> torch.Tensor:
    """``[4 types, M·22, 3C + 20]``: one segment's edge-kernel output row ``out [M, 22]`` (values Δ, V_j (C·3),
    e (10) per head) times this gives ``[ΔV (C·3); agg block]`` of that segment: ΔV_cd = Σ_m a^m_τc out_m,d +
    b^m_τc out_m,3+3c+d, and the head mean of out_m,3+3C+k in columns 3C + k (types 0, 2: a node's first
    segment) or 3C + 10 + k (types 1, 3). Differentiable in the gates ``[4, M, C]``."""
    t, m, c = gate_a.shape
    nv = 3 + 3 * c + N_INVARIANTS
    dt, dev = gate_a.dtype, gate_a.device
    eye3 = torch.eye(3, dtype=dt, device=dev)
    sel_delta = torch.zeros(nv, c, 3, dtype=dt, device=dev)  # value j feeds (c, d) through a: j = d
    sel_delta[:3] = eye3[:, None, :]
    sel_v = torch.zeros(nv, c, 3, dtype=dt, device=dev)  # … through b: j = 3 + 3c + d
    sel_v[3:3 + 3 * c] = torch.eye(3 * c, dtype=dt, device=dev).reshape(3 * c, c, 3)
    vec = (torch.einsum("tmc,jcd->tmjcd", gate_a, sel_delta) + torch.einsum("tmc,jcd->tmjcd", gate_b, sel_v))
    vec = vec.reshape(t, m * nv, 3 * c)
    pool = torch.zeros(t, m, nv, 2, N_INVARIANTS, dtype=dt, device=dev)  # head mean of e into block t % 2
    eye_e = torch.eye(N_INVARIANTS, dtype=dt, device=dev) / m
    pool[0::2, :, 3 + 3 * c:, 0] = eye_e
    pool[1::2, :, 3 + 3 * c:, 1] = eye_e
    return torch.cat([vec, pool.reshape(t, m * nv, 2 * N_INVARIANTS)], 2)


class TypedTensorLayer(nn.Module):
    """One typed geometric tensor layer (module docstring)."""

    def __init__(self, cfg: WorldModelConfig, attn_hidden: int | None = None):
        """``attn_hidden``: this layer's attention MLP width (default ``cfg.attn_hidden``)."""
        super().__init__()
        w, m, c = cfg.width, cfg.heads, cfg.vector_channels
        ah = cfg.attn_hidden if attn_hidden is None else int(attn_hidden)
        self.heads = m
        # MLP_attn([φ_i; φ_j; e_ij]): its first linear layer split per input block
        self.attn_dst = nn.Linear(w, ah)
        self.attn_src = nn.Linear(w, ah, bias=False)
        self.attn_edge = nn.Linear(N_INVARIANTS, ah, bias=False)
        self.attn_out = nn.Linear(ah, m)
        # gates a^m_τ, b^m_τ per edge type, head and vector channel
        self.gate_a = nn.Parameter(torch.randn(N_EDGE_TYPES, m, c) * 0.1)
        self.gate_b = nn.Parameter(torch.ones(N_EDGE_TYPES, m, c) / m)
        self.norm = RMSNorm(w)
        self.swiglu = SwiGLU(w + 2 * N_INVARIANTS, cfg.swiglu_hidden, w)
        self.film = nn.Linear(3, 2 * w)  # ι_a → (γ, β)
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)
        self.dropout = nn.Dropout(cfg.dropout)
        self.scale_phi = nn.Parameter(torch.ones(()))
        self.scale_vec = nn.Parameter(torch.full((), 0.1))

    def forward(self, phi, V, q, iota_obj, node_obj, graph: TypedGraph, need_weights: bool = True,
                out_buffer: torch.Tensor | None = None, in_place: bool = False):
        """phi [Nn, w], V [Nn, C, 3], q [Nn, 3] node positions, iota_obj [B, 3] (ι_a per object), node_obj [Nn]
        → (phi', V', weights [E, M], or None when ``need_weights`` is False); ``out_buffer``: the edge kernel's
        output buffer (inference, :func:`kernels.edge_attention.edge_attention`); ``in_place``: on the inference
        path (no autograd graph recorded) phi' and V' overwrite ``phi`` and ``V`` (the caller owns them: no fresh
        [Nn, w] output per layer, whose page faults cost ~20 ms at 50k splats); ignored when a gradient is recorded."""
        # per edge: invariants, MLP_attn, softmax per segment and the weighted [Δ; V_j; e_ij] — one fused Warp
        # kernel (kernels.edge_attention), nothing of size [E, width] materialised
        kernel_in = (q, V, self.attn_dst(phi), self.attn_src(phi), self.attn_edge.weight, self.attn_out.weight,
                     self.attn_out.bias)
        out, weights = edge_attention(graph.offsets, graph.dst, graph.src, *kernel_in, need_weights=need_weights,
                                      check_graph=False, out_buffer=_unless_grad(out_buffer, kernel_in))  # [S, M, 22]
        c = V.shape[1]
        n, p = graph.n_splats, graph.n_parts
        gamma, beta = self.film(iota_obj).chunk(2, -1)  # per object [B, w]: ι_a is the object's
        infer = not self.training and not _records_grad((phi, V, out, gamma, beta, self.gate_a, self.gate_b,
                                                         self.scale_phi, self.scale_vec, self.norm.weight,
                                                         *self.swiglu.parameters()))
        if infer and in_place and out.is_contiguous() and c == 3:
            # inference: ΔV, its RMS, the V update and the pooled invariants in one pass over the segment rows
            # (kernels.node_mix; the same function as the products below, ~25× fewer multiply-adds)
            agg = node_mix_update(out, self.gate_a, self.gate_b, self.scale_vec, V, n, p)
            phi = self._scalar_update_inference(phi, agg, self.scale_phi * (1 + gamma), self.scale_phi * beta,
                                                node_obj, out=phi)
            return phi, V, weights
        # gated vector update and pooled invariants of each node's two segments (splats: kNN, parts; parts:
        # splats, parts) as one product per segment block with a [M·22, 3C + 20] matrix built from the gates:
        # ΔV = Σ_m a^m_τ ⊙ out_Δ + b^m_τ ⊙ out_V and agg = [head mean of out_e (first type); (second type)]
        flat = out.reshape(out.shape[0], -1)
        mix = _segment_mix(self.gate_a, self.gate_b)  # [4 types, M·22, 3C + 20]
        mix = F.pad(mix, (0, (-mix.shape[2]) % 8))  # zero columns to a multiple of 8: MKL's GEMM is ×1.4 faster
        z = torch.cat([torch.addmm(flat[:n] @ mix[0], flat[n:2 * n], mix[1]),
                       torch.addmm(flat[2 * n:2 * n + p] @ mix[2], flat[2 * n + p:], mix[3])])  # [Nn, 3C + 20]
        dv = z[:, :3 * c].reshape(-1, c, 3)
        agg = z[:, 3 * c:3 * c + 2 * N_INVARIANTS]  # [Nn, 20]
        rms = torch.sqrt(dv.pow(2).sum(-1).mean(-1, keepdim=True) + 1e-12)[..., None]  # [Nn, 1, 1]
        if not infer:
            upd = (1 + gamma[node_obj]) * self.dropout(self.swiglu(torch.cat([self.norm(phi), agg], 1))) \
                + beta[node_obj]
            phi = phi + self.scale_phi * upd
            V = V + self.scale_vec * dv / rms
        else:
            phi = self._scalar_update_inference(phi, agg, self.scale_phi * (1 + gamma), self.scale_phi * beta,
                                                node_obj, out=phi if in_place else None)
            V = V.addcmul_(dv, self.scale_vec / rms) if in_place else V + self.scale_vec * dv / rms
        return phi, V, weights

    INFERENCE_ROWS = 2048
    """Rows per block and torch thread of the inference scalar update (its [rows, 2·hidden] intermediates stay in
    cache; with more threads, fewer and larger blocks: each op's thread start-up is paid once per block)."""

    def _scalar_update_inference(self, phi, agg, gain, shift, node_obj, out=None):
        """φ + s_φ·[(1 + γ) ⊙ SwiGLU([RMSNorm φ; agg]) + β] without an autograd graph (eval, dropout off; under
        ``torch.no_grad()`` or with nothing requiring a gradient, e.g. a frozen checkpoint), in row blocks within
        runs of nodes of one object: ``gain`` = s_φ(1 + γ), ``shift`` = s_φ β per object ``[B, w]``. The same
        function as the training path, rearranged: the RMSNorm gain is folded into SwiGLU's first weights and
        the rows' 1 / rms applied after the product (no normalised copy, no concatenation), and each object's
        gain into the down projection's weights and bias (with the shift: φ + c_o + act @ (W_down ⊙ gain_o), no
        per-row gathers or broadcasts). ``out`` ``[Nn, w]``: where to write (may be ``phi`` itself: each block's
        rows are read before they are written); default a fresh tensor."""
        new = torch.empty_like(phi) if out is None else out
        update = self._scalar_update_prepare(phi, agg, gain, shift, new)
        rows = self.INFERENCE_ROWS * max(1, torch.get_num_threads())
        for a, b, o in _node_blocks(node_obj, phi.shape[0], rows):
            update(a, b, o)
        return new

    def _scalar_update_prepare(self, phi, agg, gain, shift, out):
        """:meth:`_scalar_update_inference` in pieces: returns ``update(a, b, o)``, which writes rows a…b−1
        (all of object ``o``) of ``out`` from the same rows of ``phi`` and ``agg`` (``out`` may be ``phi``) on
        the calling thread, so that a caller can run the row blocks on several threads."""
        sw, norm = self.swiglu, self.norm
        hidden = sw.down.in_features
        w = phi.shape[1]
        w_phi = (sw.gate_up.weight[:, :w] * norm.weight).T  # [w, 2·hidden]
        w_agg = sw.gate_up.weight[:, w:].T  # [20, 2·hidden]
        w_down = sw.down.weight.T * gain[:, None, :]  # [B, hidden, w]: each object's gain folded in
        shift_o = torch.addcmul(shift, sw.down.bias, gain)  # [B, w]
        bias, eps = sw.gate_up.bias, norm.eps

        def update(a: int, b: int, o: int) -> None:
            x = phi[a:b]
            r = b - a
            # the block's intermediates in this thread's scratch (no fresh MBs per block: their page faults)
            h = torch.addmm(bias, agg[a:b], w_agg, out=_scratch("h", r, 2 * hidden, x.dtype, x.device))
            xw = torch.mm(x, w_phi, out=_scratch("xw", r, 2 * hidden, x.dtype, x.device))
            sq = torch.mul(x, x, out=_scratch("sq", r, w, x.dtype, x.device))
            h.addcmul_(xw, torch.rsqrt(sq.mean(-1, keepdim=True) + eps))
            g = F.silu(h[:, :hidden], inplace=True)
            act = torch.mul(g, h[:, hidden:], out=_scratch("act", r, hidden, x.dtype, x.device))
            torch.add(x, shift_o[o], out=out[a:b]).addmm_(act, w_down[o])

        return update

    def forward_inference(self, phi, V, q, pd, ps, iota_obj, graph: TypedGraph, blocks, workers: int,
                          need_weights: bool, out_buffer: torch.Tensor, after=None, vn: torch.Tensor | None = None):
        """The layer on W's inference path (eval, nothing records a gradient): :meth:`forward`'s function with
        ``phi`` and ``V`` updated in place and the node work fused per row block. ``pd``, ``ps`` ``[Nn, H]``:
        this layer's attention projections of ``phi`` (the caller computed them); ``blocks``: ``(a, b, o)`` row
        blocks of one object each (:func:`_node_blocks`); ``out_buffer`` ``[S, 4, 22]`` the edge kernel's output;
        ``vn`` ``[Nn, 3]``: V's channel norms (the kernel's input; updated with V for the next layer), or None.
        After the edge kernel, each block's segment mix and V update (:func:`kernels.node_mix.node_mix_prepare`),
        its scalar update and then ``after(a, b)`` (e.g. the next layer's projections of the new rows) run one
        after the other while the block is in cache; with ``workers`` > 1 the blocks are spread over that many
        threads, each taking the next block free (:func:`kernels._threads.run_dynamic`, torch on one
        intra-op thread each). Returns the weights ``[E, M]`` (``need_weights``) or None."""
        kernel_in = (q, V, pd, ps, self.attn_edge.weight, self.attn_out.weight, self.attn_out.bias)
        _, weights = edge_attention(graph.offsets, graph.dst, graph.src, *kernel_in, need_weights=need_weights,
                                    check_graph=False, out_buffer=out_buffer, channel_norms=vn)
        gamma, beta = self.film(iota_obj).chunk(2, -1)
        n, p = graph.n_splats, graph.n_parts
        # the full buffer (all 4 kernel heads; node_mix reads the first M)
        agg, mix = node_mix_prepare(out_buffer, self.gate_a, self.gate_b, self.scale_vec, V, n, p)
        update = self._scalar_update_prepare(phi, agg, self.scale_phi * (1 + gamma), self.scale_phi * beta, phi)

        def block(blk):
            a, b, o = blk
            if workers > 1:
                mix(a, b)
            if vn is not None:  # the next layer's kernel input, from the new V rows while they are in cache
                torch.linalg.vector_norm(V[a:b], dim=-1, out=vn[a:b])
            update(a, b, o)
            if after is not None:
                after(a, b)

        if workers > 1:
            run_dynamic(block, blocks, workers)
        else:  # torch on one thread: the mix still on the launch threads, then the blocks in order
            launch_threads = EDGE_THREADS if out_buffer.device.type == "cpu" else 1
            run_parallel([(lambda b=b, e=e: mix(b, e)) for b, e in split_range(n + p, launch_threads)])
            for blk in blocks:
                block(blk)
        return weights


def _apply_appearance_inference(batch: ObjectBatch, rgb, t_out, raw, inv, workers: int):
    """The appearance residuals of :meth:`WorldModel._forward` (its autograd path's formulas, op for op) in row
    blocks of the splats' original order on ``workers`` threads: ``t_out [N, ·, 22]`` the colour kernel's output
    and ``raw [N, 8]`` the appearance head's, both in the spatial order (gathered by ``inv``); ``rgb [N, 3]``.
    Returns fresh ``(sh_dc [N, 3], opacity_logits [N], log_scales [N, 3])``."""
    n = rgb.shape[0]
    sh_new, op_new, ls_new = (torch.empty_like(x) for x in (batch.sh_dc, batch.opacity_logits, batch.log_scales))
    bnd = APPEARANCE_BOUNDS
    lim = math.log(OPACITY_CLAMP / (1 - OPACITY_CLAMP))

    def block(r):
        a, b = r
        idx = inv[a:b]
        th = torch.tanh(raw[idx])
        lam = bnd["lambda_rgb"] * th[:, 0:3]
        beta = bnd["beta"] * th[:, 3:4]
        d_alpha = bnd["opacity_logit"] * th[:, 4]
        d_logsc = bnd["log_scale"] * th[:, 5:8]
        c = rgb[a:b]
        d_rgb = (lam * c + beta * (t_out[idx, 0, 3:6] - c)).clamp(-bnd["rgb_residual"], bnd["rgb_residual"])
        rgb_new = (c + d_rgb).clamp(0, 1)
        torch.add(batch.sh_dc[a:b], (rgb_new - c) / SH_C0, out=sh_new[a:b])
        torch.add(batch.opacity_logits[a:b].clamp(lim, -lim), d_alpha, out=op_new[a:b])
        torch.add(batch.log_scales[a:b], d_logsc, out=ls_new[a:b])

    run_dynamic(block, split_range(n, max(1, n // TypedTensorLayer.INFERENCE_ROWS)), workers)
    return sh_new, op_new, ls_new


def _workspace(ws: dict, name: str, shape: tuple, dtype, device) -> torch.Tensor:
    """A contiguous tensor of ``shape`` (contents undefined) backed by the storage ``ws[name]``, which is grown
    when too small and otherwise reused (W's inference buffers, kept between calls)."""
    numel = math.prod(shape)
    t = ws.get(name)
    if t is None or t.numel() < numel or t.dtype != dtype or t.device != torch.device(device):
        t = ws[name] = torch.empty(numel, dtype=dtype, device=device)
    return t[:numel].view(shape)


_SCRATCH = threading.local()


def _scratch(name: str, rows: int, cols: int, dtype, device) -> torch.Tensor:
    """``[rows, cols]`` scratch tensor ``name`` of the calling thread (contents undefined), grown as needed and
    kept for the next call: the inference row blocks' intermediates, reused instead of allocated per block."""
    store = _SCRATCH.__dict__
    key = (name, cols, dtype, device)
    t = store.get(key)
    if t is None or t.shape[0] < rows:
        t = store[key] = torch.empty(max(rows, TypedTensorLayer.INFERENCE_ROWS), cols, dtype=dtype, device=device)
    return t[:rows]


def _node_blocks(node_obj: torch.Tensor, n_splats: int, rows: int) -> list[tuple[int, int, int]]:
    """``[(a, b, o)]``: nodes 0…Nn−1 as row blocks of at most ``rows`` nodes, each within one object's run of
    ``node_obj`` and on one side of the splat / part boundary ``n_splats``."""
    nn_ = node_obj.shape[0]
    cuts = sorted(set((torch.nonzero(node_obj[1:] != node_obj[:-1]).reshape(-1) + 1).tolist()) | {n_splats} - {0, nn_})
    objs = node_obj.tolist() if nn_ < 4096 else None
    out = []
    for a, b in zip([0, *cuts], [*cuts, nn_]):
        o = objs[a] if objs is not None else int(node_obj[a])
        out.extend((r, min(r + rows, b), o) for r in range(a, b, rows))
    return out


def _records_grad(tensors) -> bool:
    """Autograd would record an op on ``tensors`` (grad mode is on and one of them requires a gradient)."""
    return torch.is_grad_enabled() and any(x.requires_grad for x in tensors)


def _unless_grad(buffer: torch.Tensor | None, inputs) -> torch.Tensor | None:
    """``buffer`` for an edge-attention call whose ``inputs`` record no gradient, else None: autograd keeps the
    output, so it must be a fresh tensor (:func:`kernels.edge_attention.edge_attention` refuses a buffer then)."""
    return None if buffer is None or _records_grad(inputs) else buffer


def _part_frames(Vk: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """``[P, 3, 3]`` right-handed frames (columns u1, u2, u3) from two equivariant vectors of each part:
    u1 ∥ V_k[0], u2 ⊥ u1 in the plane of V_k[0] and V_k[1] + V_k[2] (Gram–Schmidt). R·V → R·frame."""
    a = Vk[:, 0]
    b = Vk[:, 1] + Vk[:, 2]
    u1 = a / (torch.linalg.vector_norm(a, dim=-1, keepdim=True) + eps)
    b = b - (b * u1).sum(-1, keepdim=True) * u1
    u2 = b / (torch.linalg.vector_norm(b, dim=-1, keepdim=True) + eps)
    u3 = torch.linalg.cross(u1, u2, dim=-1)
    return torch.stack([u1, u2, u3], -1)


def _rotation_log(R: torch.Tensor) -> torch.Tensor:
    from .. import se3

    return se3.so3_log(R)


def _rotation_quat(R: torch.Tensor) -> torch.Tensor:
    from .. import se3

    return se3.matrix_to_quat(R)


class WorldModel(nn.Module):
    """W: per-object part-token geometric tensor network (module docstring). Call :meth:`forward` on an
    :class:`ObjectBatch`, or use the engine adapter :meth:`predict_state` / :meth:`splat_transforms` /
    :meth:`appearance` on a :class:`~wamwarp.scene.SceneState`."""

    def __init__(self, config: WorldModelConfig | None = None):
        super().__init__()
        cfg = config or WorldModelConfig()
        cfg.validate()
        self.config = cfg
        w = cfg.width
        self.embed = nn.Linear(3 + 3 + 1 + 1, w)  # Emb([log sc; rgb; α; h])
        self.layers = nn.ModuleList([TypedTensorLayer(cfg, cfg.layer_attn_hidden(i)) for i in range(cfg.layers)])
        dec_in = w + 9 + 3 + 3 + 3 + 1
        self.twist_mlp = nn.Sequential(nn.Linear(dec_in, cfg.decoder_hidden), nn.SiLU(),
                                       nn.Linear(cfg.decoder_hidden, 6))
        nn.init.zeros_(self.twist_mlp[-1].weight)
        nn.init.zeros_(self.twist_mlp[-1].bias)
        ah = cfg.appearance_hidden
        self.transport_dst = nn.Linear(w, ah)
        self.transport_src = nn.Linear(w, ah, bias=False)
        self.transport_dist = nn.Linear(1, ah, bias=False)
        self.transport_out = nn.Linear(ah, 1)
        self.appearance_head = nn.Sequential(nn.Linear(w, ah), nn.SiLU(), nn.Linear(ah, 8))
        nn.init.zeros_(self.appearance_head[-1].weight)
        nn.init.zeros_(self.appearance_head[-1].bias)

    # ------------------------------------------------------------------ parameter groups
    def geometry_parameters(self):
        """Θ_geom of L_anchor: everything but the appearance branch."""
        appearance = {id(p) for m in (self.transport_dst, self.transport_src, self.transport_dist,
                                      self.transport_out, self.appearance_head) for p in m.parameters()}
        return [(n, p) for n, p in self.named_parameters() if id(p) not in appearance]

    # ------------------------------------------------------------------ the network
    def forward(self, batch: ObjectBatch) -> WorldOutput:
        fields = (batch.means, batch.rotations, batch.log_scales, batch.opacity_logits, batch.sh_dc,
                  batch.action_R, batch.action_t, batch.h)
        if self.training or _records_grad((*self.parameters(), *fields)):
            batch.validate()
            return self._forward(batch, None)
        # inference: W parallelises its torch work itself (row blocks on the launch threads, torch on one
        # intra-op thread each), so torch's own OpenMP workers are not spun up (their spin-waits take the core
        # from the Warp launches; on a busy machine every barrier waits for a descheduled worker)
        # its large per-step tensors live in a workspace kept between calls (taken out while a call runs, so a
        # concurrent call gets its own): fresh ones cost a page fault per 4 KiB on every step (~80 MB at 50k)
        ws = self.__dict__.pop("_inference_workspace", None) or {}
        try:
            with one_torch_thread() as workers:
                batch.validate()
                return self._forward(batch, workers if batch.means.device.type == "cpu" else 1, ws)
        finally:
            self.__dict__["_inference_workspace"] = ws

    def _forward(self, batch: ObjectBatch, workers: int | None, ws: dict | None = None) -> WorldOutput:
        """The forward; ``workers`` None: the autograd path (training, or a gradient wanted), else the inference
        path with that many threads for the torch work (the caller's torch thread count) and its buffers in the
        workspace ``ws`` (:func:`_workspace`)."""
        dt, dev = batch.means.dtype, batch.means.device
        n, b = batch.means.shape[0], batch.action_t.shape[0]
        obj = batch.splat_object.long()
        centers = object_centers(batch.means, obj, b, batch.active)  # [B, 3]
        y = batch.means - centers[obj]
        seeds = farthest_point_seeds(y, obj, batch.n_parts)
        n_parts = batch.n_parts.long()
        part_object = torch.arange(b, device=dev).repeat_interleave(n_parts)
        part0 = torch.cumsum(n_parts, 0) - n_parts
        p = part_object.shape[0]
        seed_pos = y[seeds]  # [P, 3]

        # invariant action features ι_a = [θ, |t_a|, h]
        omega = _rotation_log(batch.action_R)  # [B, 3]
        iota_obj = torch.stack([torch.linalg.vector_norm(omega, dim=-1), torch.linalg.vector_norm(batch.action_t, dim=-1),
                                batch.h.to(dt)], 1)
        h_obj = batch.h.to(dt)[:, None]

        alpha = torch.sigmoid(batch.opacity_logits)[:, None]
        rgb = (SH_C0 * batch.sh_dc + 0.5).clamp(0, 1)
        # the graph and layers run on the splats in a spatial (Morton) order within each object — the same
        # function (the kNN breaks distance ties by the original index, so the graph is the original one
        # relabelled); neighbours' rows then lie close in memory, which the edge kernels' gathers need
        perm = spatial_order(y, obj)
        inv = torch.empty_like(perm)
        inv[perm] = torch.arange(n, device=dev)
        obj_p, y_p = obj[perm], y[perm]
        splat_in = torch.cat([batch.log_scales, rgb, alpha, h_obj[obj]], 1)[perm]
        part_in = torch.cat([torch.zeros(p, 6, dtype=dt, device=dev), torch.ones(p, 1, dtype=dt, device=dev),
                             h_obj[part_object]], 1)
        node_in = torch.cat([splat_in, part_in])
        phi = self.embed(node_in) if workers is None else None  # one product on the 8 inputs, not a cat of [Nn, w]
        t_a, w_a = batch.action_t, omega
        V = torch.cat([torch.stack([y_p, t_a[obj_p], w_a[obj_p]], 1),
                       torch.stack([seed_pos, t_a[part_object], w_a[part_object]], 1)])  # [Nn, 3, 3]
        q = torch.cat([y_p, seed_pos])
        node_obj = torch.cat([obj_p, part_object])

        graph = build_typed_graph(y_p, obj_p, part_object, part0, n_parts, self.config.knn_k, tie_key=perm,
                                  index_dtype=torch.int32)  # the kernels' index type
        weights = None
        # inference: one edge-kernel output buffer for all layers and the colour transport (not a fresh 35 MB
        # per call at 50k splats, whose page faults cost as much as a tenth of the kernel)
        n_seg = graph.offsets.shape[0] - 1
        buf = None if self.training else (torch.empty(n_seg, 4, 22, dtype=dt, device=dev) if workers is None
                                          else _workspace(ws, "edge_out", (n_seg, 4, 22), dt, dev))
        if workers is None:
            for li, layer in enumerate(self.layers):
                # only the last layer's weights are read (w_ik); inference skips the others'
                phi, V, weights = layer(phi, V, q, iota_obj, node_obj, graph,
                                        need_weights=li == len(self.layers) - 1, out_buffer=buf,
                                        in_place=True)  # phi, V: this forward's own tensors
            phi_s = phi[:n]
            transport_pd, transport_ps, raw = self.transport_dst(phi_s), self.transport_src(phi_s), None
        else:
            phi, weights, transport_pd, transport_ps, raw = self._layers_inference(
                node_in, V, q, iota_obj, node_obj, graph, buf, workers, ws)

        # part twists: decoder in each part's frame, output mapped back (SE(3)-equivariant)
        phi_k, V_k = phi[n:], V[n:]
        frame = _part_frames(V_k)  # [P, 3, 3]
        to_local = lambda v: (v[:, None, :] @ frame)[:, 0, :]  # noqa: E731   frameᵀ v
        v_local = torch.einsum("pcj,pjk->pck", V_k, frame).reshape(p, 9)
        dec_in = torch.cat([phi_k, v_local, to_local(t_a[part_object]), to_local(w_a[part_object]),
                            iota_obj[part_object], h_obj[part_object]], 1)
        local = TWIST_BOUND * torch.tanh(self.twist_mlp(dec_in))  # [P, 6] (ρ, ω) in the part frame
        twists = torch.cat([(frame @ local[:, :3, None])[..., 0], (frame @ local[:, 3:, None])[..., 0]], 1)
        # K = 1 objects (vehicles, unknown) reduce to the action, the paper's rigid fallback: a one-part residual
        # would only re-estimate the supplied rigid motion (exact for a rigid body), never articulate it
        twists = twists.masked_fill((n_parts[part_object] == 1)[:, None], 0.0)

        # w_ik: last layer's splat←part attention, averaged over heads, padded to MAX_PARTS
        e0, e1 = graph.part_edge_range
        w_sp = weights[e0:e1].mean(1)  # [Σ K_o over splats], splats in the spatial order
        kk_p = n_parts[obj_p]
        slot = torch.arange(e1 - e0, device=dev) - (torch.cumsum(kk_p, 0) - kk_p).repeat_interleave(kk_p)
        row = torch.arange(n, device=dev).repeat_interleave(kk_p)
        w_ik = torch.zeros(n, MAX_PARTS, dtype=dt, device=dev).index_put((row, slot), w_sp)[inv]  # original order

        kk = n_parts[obj]
        action_q = _rotation_quat(batch.action_R) if batch.action_q is None else batch.action_q
        rot_q, trans = blend_part_twists(w_ik, part0[obj], kk, obj, twists, action_q, t_a)
        pivots = centers[obj]
        means_new, rot_new = transport_splats(batch.means, batch.rotations, torch.arange(n, device=dev), pivots,
                                              rot_q, trans)

        # appearance: local colour transport on the kNN graph and the bounded residual head
        ke = graph.knn_edges
        dst, src = graph.dst[:ke], graph.src[:ke]
        # T_ij = softmax_j MLP_T([φ_i; φ_j; d_ij]) and rgb~_i = Σ_j T_ij rgb_j through the fused edge kernel: its
        # invariant weights are zero but for d_ij (column 0), and the colour rides as vector channel 0, whose
        # aggregate is the kernel's value block 3:6 — the same function as the per-edge MLP, nothing [E, 32]
        ah = self.transport_dst.out_features
        we = torch.cat([self.transport_dist.weight, torch.zeros(ah, 9, dtype=dt, device=dev)], 1)
        rgb_p = rgb[perm]
        colour = torch.stack([rgb_p, torch.zeros_like(rgb_p), torch.zeros_like(rgb_p)], 1)  # [N, 3, 3]
        colour_in = (y_p, colour, transport_pd, transport_ps, we, self.transport_out.weight, self.transport_out.bias)
        t_out, _ = edge_attention(graph.offsets[:n + 1], dst, src, *colour_in, need_weights=False, check_graph=False,
                                  colour_only=True, out_buffer=_unless_grad(None if buf is None else buf[:n], colour_in))
        if workers is not None:
            sh_dc_new, opacity_new, log_scales_new = _apply_appearance_inference(batch, rgb, t_out, raw, inv, workers)
            return WorldOutput(means=means_new, rotations=rot_new, log_scales=log_scales_new,
                               opacity_logits=opacity_new, sh_dc=sh_dc_new, rot_q=rot_q, trans=trans, pivots=pivots,
                               centers=centers, part_twists=twists, part_weights=w_ik, part_seeds=seed_pos,
                               part_object=part_object)
        rgb_tilde = t_out[:, 0, 3:6][inv]
        raw = (self.appearance_head(phi[:n]) if raw is None else raw)[inv]
        bnd = APPEARANCE_BOUNDS
        th = torch.tanh(raw)  # one pass over the contiguous [N, 8] (a column slice's tanh is not vectorised)
        lam = bnd["lambda_rgb"] * th[:, 0:3]
        beta = bnd["beta"] * th[:, 3:4]
        d_alpha = bnd["opacity_logit"] * th[:, 4]
        d_logsc = bnd["log_scale"] * th[:, 5:8]
        d_rgb = (lam * rgb + beta * (rgb_tilde - rgb)).clamp(-bnd["rgb_residual"], bnd["rgb_residual"])
        rgb_new = (rgb + d_rgb).clamp(0, 1)
        sh_dc_new = batch.sh_dc + (rgb_new - rgb) / SH_C0  # exactly sh_dc when the residual is zero
        lim = math.log(OPACITY_CLAMP / (1 - OPACITY_CLAMP))
        opacity_new = batch.opacity_logits.clamp(lim, -lim) + d_alpha
        return WorldOutput(means=means_new, rotations=rot_new, log_scales=batch.log_scales + d_logsc,
                           opacity_logits=opacity_new, sh_dc=sh_dc_new, rot_q=rot_q, trans=trans, pivots=pivots,
                           centers=centers, part_twists=twists, part_weights=w_ik, part_seeds=seed_pos,
                           part_object=part_object)

    def _layers_inference(self, node_in, V, q, iota_obj, node_obj, graph: TypedGraph, buf, workers: int, ws: dict):
        """The embedding, the layers and the appearance branch's per-splat products on the inference path (the
        same function as the autograd path's modules): each row block's work runs while it is in cache and on
        ``workers`` threads (:meth:`TypedTensorLayer.forward_inference`) — the embedding with the first layer's
        attention projections, each layer's node update with the next layer's projections, the last with the
        colour transport's projections and the appearance head. Updates ``V`` in place; returns
        ``(phi [Nn, w], last layer's weights [E, M], transport pd, ps [N, H], appearance raw [N, 8])`` (splats
        in the spatial order; all but the weights are views of the workspace ``ws``, overwritten by the next call)."""
        n = graph.n_splats
        nn_, dt, dev = node_in.shape[0], node_in.dtype, node_in.device
        blocks = _node_blocks(node_obj, n, TypedTensorLayer.INFERENCE_ROWS)
        phi = _workspace(ws, "phi", (nn_, self.config.width), dt, dev)
        # the attention projections of the layer to come ([Nn, its width]: the last layer's may differ)
        proj = {}

        def pd_ps(layer):
            hid = layer.attn_dst.out_features
            if hid not in proj:
                proj[hid] = (_workspace(ws, f"pd{hid}", (nn_, hid), dt, dev),
                             _workspace(ws, f"ps{hid}", (nn_, hid), dt, dev))
            return proj[hid]
        ah = self.config.appearance_hidden
        t_pd, t_ps = _workspace(ws, "t_pd", (n, ah), dt, dev), _workspace(ws, "t_ps", (n, ah), dt, dev)
        raw = _workspace(ws, "raw", (n, self.appearance_head[-1].out_features), dt, dev)
        head0, head1 = self.appearance_head[0], self.appearance_head[-1]

        def projections(layer):
            pd, ps = pd_ps(layer)

            def after(a, b):
                x = phi[a:b]
                torch.addmm(layer.attn_dst.bias, x, layer.attn_dst.weight.T, out=pd[a:b])
                torch.mm(x, layer.attn_src.weight.T, out=ps[a:b])
            return after

        def appearance(a, b):
            if a >= n:
                return
            x = phi[a:b]
            torch.addmm(self.transport_dst.bias, x, self.transport_dst.weight.T, out=t_pd[a:b])
            torch.mm(x, self.transport_src.weight.T, out=t_ps[a:b])
            torch.addmm(head1.bias, F.silu(torch.addmm(head0.bias, x, head0.weight.T)), head1.weight.T, out=raw[a:b])

        first = projections(self.layers[0])

        vn = _workspace(ws, "vn", (nn_, 3), dt, dev)  # V's channel norms, the edge kernel's input

        def embed(blk):
            a, b, _ = blk
            torch.addmm(self.embed.bias, node_in[a:b], self.embed.weight.T, out=phi[a:b])
            torch.linalg.vector_norm(V[a:b], dim=-1, out=vn[a:b])
            first(a, b)

        run_dynamic(embed, blocks, workers)
        weights = None
        last = len(self.layers) - 1
        for li, layer in enumerate(self.layers):
            # only the last layer's weights are read (w_ik); inference skips the others'
            after = projections(self.layers[li + 1]) if li < last else appearance
            weights = layer.forward_inference(phi, V, q, *pd_ps(layer), iota_obj, graph, blocks, workers,
                                              need_weights=li == last, out_buffer=buf, after=after,
                                              vn=vn)
        return phi, weights, t_pd, t_ps, raw

    # ------------------------------------------------------------------ the engine's adapter
    def batch_from_state(self, state, actions: Mapping, h: float, *, dtype=torch.float32) -> tuple[ObjectBatch, list]:
        """Pack the objects of ``state`` that have splats; returns the batch and their indices in
        ``state.objects``. ``actions`` are the engine's validated float64 6-vectors (missing → identity)."""
        from .. import se3

        g = state.dynamic.torch()
        dyn_obj = state.splat_object_index()
        keep = [k for k, o in enumerate(state.objects) if o.splat_count > 0]
        remap = np.full(max(len(state.objects), 1), -1, np.int64)
        remap[keep] = np.arange(len(keep))
        mats = np.stack([se3.action_to_matrix(np.asarray(actions.get(state.objects[k].id, np.zeros(6)), np.float64))
                         for k in keep]) if keep else np.zeros((0, 4, 4))
        quats = se3.matrix_to_quat(mats[:, :3, :3]) if keep else np.zeros((0, 4))  # as the engine's rigid path
        n_parts = [parts_for_category(state.objects[k].category) for k in keep]
        dev = g["means"].device
        active = torch.from_numpy(state.dynamic.active_mask(state.frame)).to(dev)
        batch = ObjectBatch(
            means=g["means"].to(dtype), rotations=g["rotations"].to(dtype), log_scales=g["log_scales"].to(dtype),
            opacity_logits=g["opacity_logits"].to(dtype), sh_dc=g["sh"][:, 0, :].to(dtype),
            splat_object=torch.from_numpy(remap[dyn_obj]).to(dev), active=active,
            action_R=torch.as_tensor(mats[:, :3, :3], dtype=dtype, device=dev),
            action_t=torch.as_tensor(mats[:, :3, 3], dtype=dtype, device=dev),
            h=torch.full((len(keep),), float(h), dtype=dtype, device=dev),
            n_parts=torch.tensor(n_parts, dtype=torch.long, device=dev),
            action_q=torch.as_tensor(quats, dtype=dtype, device=dev))
        return batch, keep

    def predict_state(self, state, actions: Mapping, h: float) -> WorldOutput | None:
        """W on every object of ``state`` (None when it has no dynamic splats)."""
        if state.dynamic.count == 0:
            return None
        batch, _ = self.batch_from_state(state, actions, h)
        return self(batch)

    def splat_transforms(self, state, actions: Mapping, h: float) -> tuple:
        """:class:`wamwarp.engine.WorldModel` protocol: ``(rot_q [N, 4], trans [N, 3], pivots [N, 3])``."""
        out = self.predict_state(state, actions, h)
        if out is None:
            z = torch.zeros(0, 3)
            return torch.zeros(0, 4), z, z
        return out.rot_q, out.trans, out.pivots

    def appearance(self, state, actions: Mapping, h: float) -> dict:
        """Protocol: the changed pre-activation fields (``sh`` DC replaced, opacity logits, log-scales)."""
        out = self.predict_state(state, actions, h)
        if out is None:
            return {}
        sh = state.dynamic.torch()["sh"].clone()
        sh[:, 0, :] = out.sh_dc.to(sh.dtype)
        return {"sh": sh, "opacity_logits": out.opacity_logits, "log_scales": out.log_scales}

    # ------------------------------------------------------------------ checkpoints
    def save(self, path, *, extra: Mapping | None = None) -> tuple[Path, Path]:
        """Write ``path`` (.safetensors) and its ``.json`` sibling atomically."""
        from safetensors.torch import save as safetensors_bytes

        from .._io import atomic_write_bytes, atomic_write_json

        path = Path(path)
        tensors = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        atomic_write_bytes(path, safetensors_bytes(tensors, metadata={"format": FORMAT_NAME}))
        meta = {"format": FORMAT_NAME, "config": dataclasses.asdict(self.config), **(dict(extra) if extra else {})}
        atomic_write_json(path.with_suffix(".json"), meta)
        return path, path.with_suffix(".json")

    @classmethod
    def load(cls, path) -> "WorldModel":
        """Load a checkpoint written by :meth:`save` (a ``.safetensors`` file with its ``.json``, or a folder
        holding ``world_model.safetensors``). No code is executed; mismatches raise ``ValueError``."""
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        path = Path(path)
        if path.is_dir():
            path = path / "world_model.safetensors"
        meta_path = path.with_suffix(".json")
        for p_ in (path, meta_path):
            if not p_.is_file():
                raise FileNotFoundError(f"{p_}: world-model checkpoint file not found")
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{meta_path}: not a readable JSON file ({exc})") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
            raise ValueError(f"{meta_path}: not a {FORMAT_NAME} checkpoint")
        try:
            cfg = WorldModelConfig(**meta.get("config", {}))
        except TypeError as exc:
            raise ValueError(f"{meta_path}: bad config ({exc})") from None
        model = cls(cfg)
        try:
            tensors = load_file(str(path))
        except (SafetensorError, OSError) as exc:
            raise ValueError(f"{path}: not a readable safetensors file ({exc})") from None
        own = model.state_dict()
        if set(tensors) != set(own):
            raise ValueError(f"{path}: tensors {sorted(set(tensors) ^ set(own))[:5]} do not match the model")
        for k, v in tensors.items():
            if v.shape != own[k].shape:
                raise ValueError(f"{path}: tensor {k} has shape {list(v.shape)}, expected {list(own[k].shape)}")
            if not torch.isfinite(v).all():
                raise ValueError(f"{path}: tensor {k} contains NaN or inf")
        model.load_state_dict(tensors)
        model.checkpoint_meta = meta
        return model.eval()


def widen_last_attention(model: WorldModel, hidden: int, *, seed: int = 0) -> WorldModel:
    """A copy of ``model`` whose last layer's attention MLP has ``hidden`` units (≥ its current width, ≤ the
    edge kernel's 32), computing the same function: the old units keep their weights, the new ones get fresh
    input weights (``nn.Linear``'s initialisation, seeded by ``seed``) and zero output weights (``attn_out``'s
    new columns), so they start contributing only once trained. Its config records ``attn_hidden_last``."""
    old = model.layers[-1].attn_dst.out_features
    if not old <= int(hidden) <= EDGE_HIDDEN_MAX:
        raise ValueError(f"hidden: must be in {old}…{EDGE_HIDDEN_MAX} (the current width … the edge kernel's), "
                         f"got {hidden}")
    # the plain config (0: attn_hidden) when the width is every layer's
    cfg = dataclasses.replace(model.config,
                              attn_hidden_last=0 if int(hidden) == model.config.attn_hidden else int(hidden))
    with torch.random.fork_rng(devices=[]):  # the caller's random stream stays where it was
        torch.manual_seed(seed)
        wide = WorldModel(cfg).to(next(model.parameters()).dtype)
    own, new = model.state_dict(), wide.state_dict()  # new: views of wide's parameters, written in place
    last = f"layers.{len(model.layers) - 1}."
    with torch.no_grad():
        for k, v in own.items():
            if not k.startswith(last + "attn_"):
                new[k].copy_(v)
            elif k == last + "attn_out.weight":  # [M, hidden]: the old columns, zeros for the new units
                new[k].zero_()
                new[k][:, :old].copy_(v)
            elif k == last + "attn_out.bias":
                new[k].copy_(v)
            else:  # attn_dst / attn_src / attn_edge: [hidden, ·], the old rows (and bias entries) first
                new[k][:old].copy_(v)
    wide.train(model.training)
    return wide


def load_default_world_model() -> WorldModel | None:
    """The checkpoint shipped in ``wamwarp/assets/world_model/`` for inference (eval mode, parameters frozen, so
    ``engine.step`` builds no autograd graph), or ``None`` when none is shipped."""
    if not DEFAULT_WORLD_MODEL_PATH.is_file():
        return None
    return WorldModel.load(DEFAULT_WORLD_MODEL_PATH).requires_grad_(False)
