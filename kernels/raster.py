"""Differentiable tile rasterizer for 3D Gaussians (3DGS / gsplat conventions) in Warp.

Stages, each a Warp kernel (built per float type by :func:`get_kernels`, float32 for rendering and float64 for
finite-difference tests), composed by :func:`rasterize_forward` / :func:`rasterize_backward`:

1. **projection + SH** (``project_fwd``, one thread per Gaussian): world → camera (``p = R·μ + t``), near/far
   culling, 3D covariance ``Σ = R(q) S Sᵀ R(q)ᵀ``, EWA Jacobian with gsplat's 1.3×FOV clamp, 2D covariance
   ``J W Σ Wᵀ Jᵀ + 0.3·I``, conic, opacity ``σ(logit)``, colour ``Σ_k sh_k Y_k(d) + 0.5`` clamped at 0 with
   ``d`` the unit direction from the camera centre, the pixel box radius and its 16×16-tile rectangle.
2. **binning**: per-tile counts (``bin_count``) over each Gaussian's tile rectangle (the α ≥ 1/255 ellipse's
   bounding box ∩ its pixel box) and an exclusive scan give each tile its range; the per-tile lists, front to
   back, come either from one depth sort of the N Gaussians followed by a stable scatter into the tiles
   (``bin_scatter``, the CPU default: linear in the number of pairs) or from one radix sort of int64
   ``tile << 32 | depth`` keys (``emit_keys`` + ``wp.utils.radix_sort_pairs``, the CUDA default).
   ``pack_splats`` then packs what compositing reads into one 64-byte struct per Gaussian, in depth order on
   the scatter path (the lists hold depth ranks, so a tile's walk moves forwards through memory).
3. **compositing** (``composite_fwd``, one thread per tile): one walk of the tile's list; for each Gaussian only
   the rows of its box inside the tile, and in each row only the exact x-range of the α ≥ 1/255 ellipse
   (solved with a small margin; the two end pixels get the exact test). Along a row ``exp(power)`` comes from
   the recurrence ``G(x+1) = G(x)·R(x), R(x+1) = R(x)·exp(−a)`` (two ``exp`` per row instead of one per pixel;
   relative error ≲ 1e-5 in float32; the blend decisions use exact arithmetic only).
4. **backward** (``composite_bwd`` back to front per tile over the same spans and α values, then
   ``project_bwd`` per Gaussian), written by hand: Warp's generated adjoint is not trustworthy through the
   dynamic, early-terminating compositing loop (and Warp's adjoints are disabled for these modules).

Conventions (identical in the torch twin, :mod:`kernels.raster_reference`):

* Pixel ``(px, py)`` (integer column, row) is evaluated at its centre ``(px + 0.5, py + 0.5)``; a camera point
  projects to ``u = fx·x/z + cx, v = fy·y/z + cy`` on that continuous axis (gsplat).
* A Gaussian touches pixel ``p`` iff the pixel centre lies in its box ``|u − pu| ≤ r, |v − pv| ≤ r`` with
  ``r = min(3, sqrt(2 ln(255 o)))·sqrt(λ_max(Σ₂ᴅ))`` (the 3σ radius, shrunk where the α ≥ 1/255 region is smaller)
  and ``α = min(0.99, o·exp(−½ dᵀ Σ₂ᴅ⁻¹ d)) ≥ 1/255``.  Front to back, a Gaussian whose blend would bring the
  transmittance to ``T ≤ 1e-4`` is not blended and the pixel stops (gsplat).
* Culled (no contribution, zero gradient): ``z < near`` or ``z > far``, non-positive / non-finite 2D
  determinant, ``o < 1/255``, box outside the image.
* Outputs: ``rgb = Σ wᵢ cᵢ + T·background``, ``alpha = 1 − T``, ``depth_sum = Σ wᵢ zᵢ`` (camera z of the
  Gaussian centre, not normalised), ``attribution[k] = Σ_{i: slot_i = k} wᵢ`` with ``wᵢ = αᵢ Tᵢ``.

CPU parallelism: Warp runs a CPU launch on one thread and releases the GIL, so each stage is launched on
disjoint index ranges (Gaussians) or interleaved tile sets from ``threads`` Python threads; the backward
accumulates per-Gaussian 2D gradients into one buffer per thread (no races), summed in ``project_bwd``.
"""



import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch
import warp as wp

from wamwarp import _warp  # noqa: F401  (kernel cache)

__all__ = [
    "TILE_SIZE", "ALPHA_MIN", "ALPHA_MAX", "T_MIN", "COV2D_EPS", "SIGMA_EXTENT", "SH_C0",
    "get_kernels", "RasterPlan", "rasterize_forward", "rasterize_backward", "Rasterize",
    "plain_composite_forward",
]

TILE_SIZE = 16
ALPHA_MIN = 1.0 / 255.0  # skip α below this
ALPHA_MAX = 0.99  # clamp α
T_MIN = 1e-4  # stop once the transmittance would fall to this
COV2D_EPS = 0.3  # added to the 2D covariance diagonal (pixels²)
SIGMA_EXTENT = 3.0  # box half-size in standard deviations
SH_C0 = 0.28209479177387814
_DEPTH_KEY_CULLED = 3.0e38

# ---------------------------------------------------------------------------------------------- kernels
_KERNEL_CACHE: dict = {}
_KERNEL_LOCK = threading.Lock()


def get_kernels(real=wp.float32) -> SimpleNamespace:
    """The rasterizer kernels for scalar type ``real`` (``wp.float32`` or ``wp.float64``), built once per process.

    Each float type lives in its own Warp module (``kernels.raster.f32`` / ``.f64``) so rendering never compiles
    the float64 variant; compiled modules load from the kernel cache in ~ms.
    """
    with _KERNEL_LOCK:
        if real not in _KERNEL_CACHE:
            _KERNEL_CACHE[real] = _build_kernels(real)
        return _KERNEL_CACHE[real]


def _build_kernels(real):  # noqa: C901 - one namespace of kernels per float type
    vec2 = wp.types.vector(2, real)
    vec3 = wp.types.vector(3, real)
    vec4 = wp.types.vector(4, real)
    vec10 = wp.types.vector(10, real)
    mat33 = wp.types.matrix((3, 3), real)
    vec16i = wp.types.vector(TILE_SIZE, wp.int32)
    vec5 = wp.types.vector(5, real)
    vec8 = wp.types.vector(8, real)
    suffix = "f32" if real == wp.float32 else "f64"
    module = wp.get_module(f"kernels.raster.{suffix}")
    module.options["enable_backward"] = False  # the backward is written by hand; skip Warp's adjoints

    c_half = real(0.5)
    c_alpha_min = real(ALPHA_MIN)
    c_alpha_max = real(ALPHA_MAX)
    c_t_min = real(T_MIN)
    c_eps2d = real(COV2D_EPS)
    c_extent = real(SIGMA_EXTENT)
    c_row_margin = real(0.01)  # widen each row's solved x-range; the per-pixel α test stays exact

    # ------------------------------------------------------------------ helpers
    @wp.func
    def sh_basis(k: int, x: real, y: real, z: real):
        """Real SH basis Y_k at unit direction (x, y, z) and its gradient: vec4 (Y, ∂x, ∂y, ∂z); 3DGS constants."""
        o = real(0.0)
        if k == 0:
            return vec4(real(0.28209479177387814), o, o, o)
        if k == 1:
            c = real(-0.4886025119029199)
            return vec4(c * y, o, c, o)
        if k == 2:
            c = real(0.4886025119029199)
            return vec4(c * z, o, o, c)
        if k == 3:
            c = real(-0.4886025119029199)
            return vec4(c * x, c, o, o)
        if k == 4:
            c = real(1.0925484305920792)
            return vec4(c * x * y, c * y, c * x, o)
        if k == 5:
            c = real(-1.0925484305920792)
            return vec4(c * y * z, o, c * z, c * y)
        if k == 6:
            c = real(0.31539156525252005)
            return vec4(c * (real(2.0) * z * z - x * x - y * y), real(-2.0) * c * x, real(-2.0) * c * y,
                        real(4.0) * c * z)
        if k == 7:
            c = real(-1.0925484305920792)
            return vec4(c * x * z, c * z, o, c * x)
        if k == 8:
            c = real(0.5462742152960396)
            return vec4(c * (x * x - y * y), real(2.0) * c * x, real(-2.0) * c * y, o)
        if k == 9:
            c = real(-0.5900435899266435)
            return vec4(c * y * (real(3.0) * x * x - y * y), real(6.0) * c * x * y,
                        c * (real(3.0) * x * x - real(3.0) * y * y), o)
        if k == 10:
            c = real(2.890611442640554)
            return vec4(c * x * y * z, c * y * z, c * x * z, c * x * y)
        if k == 11:
            c = real(-0.4570457994644658)
            return vec4(c * y * (real(4.0) * z * z - x * x - y * y), real(-2.0) * c * x * y,
                        c * (real(4.0) * z * z - x * x - real(3.0) * y * y), real(8.0) * c * y * z)
        if k == 12:
            c = real(0.3731763325901154)
            return vec4(c * z * (real(2.0) * z * z - real(3.0) * x * x - real(3.0) * y * y),
                        real(-6.0) * c * x * z, real(-6.0) * c * y * z,
                        c * (real(6.0) * z * z - real(3.0) * x * x - real(3.0) * y * y))
        if k == 13:
            c = real(-0.4570457994644658)
            return vec4(c * x * (real(4.0) * z * z - x * x - y * y),
                        c * (real(4.0) * z * z - real(3.0) * x * x - y * y), real(-2.0) * c * x * y,
                        real(8.0) * c * x * z)
        if k == 14:
            c = real(1.445305721320277)
            return vec4(c * z * (x * x - y * y), real(2.0) * c * x * z, real(-2.0) * c * y * z, c * (x * x - y * y))
        c = real(-0.5900435899266435)
        return vec4(c * x * (x * x - real(3.0) * y * y), c * (real(3.0) * x * x - real(3.0) * y * y),
                    real(-6.0) * c * x * y, o)

    @wp.func
    def sh_coef(sh: wp.array3d(dtype=real), i: int, k: int):
        return vec3(sh[i, k, 0], sh[i, k, 1], sh[i, k, 2])

    @wp.func
    def sh_coef(sh: wp.array2d(dtype=vec3), i: int, k: int):  # noqa: F811 - overload: one load per coefficient
        return sh[i, k]

    @wp.func
    def sh_color_raw(sh: Any, i: int, sh_count: int, d: vec3):
        """Σ_k sh_k Y_k(d) + 0.5 (unclamped), the basis unrolled by degree (same values as sh_basis)."""
        x = d[0]
        y = d[1]
        z = d[2]
        col = vec3(c_half, c_half, c_half) + real(0.28209479177387814) * sh_coef(sh, i, 0)
        if sh_count > 1:
            c1 = real(0.4886025119029199)
            col = col - (c1 * y) * sh_coef(sh, i, 1) + (c1 * z) * sh_coef(sh, i, 2) - (c1 * x) * sh_coef(sh, i, 3)
        if sh_count > 4:
            xx = x * x
            yy = y * y
            zz = z * z
            col = col + (real(1.0925484305920792) * x * y) * sh_coef(sh, i, 4)
            col = col + (real(-1.0925484305920792) * y * z) * sh_coef(sh, i, 5)
            col = col + (real(0.31539156525252005) * (real(2.0) * zz - xx - yy)) * sh_coef(sh, i, 6)
            col = col + (real(-1.0925484305920792) * x * z) * sh_coef(sh, i, 7)
            col = col + (real(0.5462742152960396) * (xx - yy)) * sh_coef(sh, i, 8)
            if sh_count > 9:
                col = col + (real(-0.5900435899266435) * y * (real(3.0) * xx - yy)) * sh_coef(sh, i, 9)
                col = col + (real(2.890611442640554) * x * y * z) * sh_coef(sh, i, 10)
                col = col + (real(-0.4570457994644658) * y * (real(4.0) * zz - xx - yy)) * sh_coef(sh, i, 11)
                col = col + (real(0.3731763325901154) * z * (real(2.0) * zz - real(3.0) * xx - real(3.0) * yy)) \
                    * sh_coef(sh, i, 12)
                col = col + (real(-0.4570457994644658) * x * (real(4.0) * zz - xx - yy)) * sh_coef(sh, i, 13)
                col = col + (real(1.445305721320277) * z * (xx - yy)) * sh_coef(sh, i, 14)
                col = col + (real(-0.5900435899266435) * x * (xx - real(3.0) * yy)) * sh_coef(sh, i, 15)
        return col

    @wp.func
    def quat_to_rotation(q: vec4):
        """Unit (w, x, y, z) quaternion → rotation matrix."""
        w = q[0]
        x = q[1]
        y = q[2]
        z = q[3]
        one = real(1.0)
        two = real(2.0)
        return mat33(
            one - two * (y * y + z * z), two * (x * y - w * z), two * (x * z + w * y),
            two * (x * y + w * z), one - two * (x * x + z * z), two * (y * z - w * x),
            two * (x * z - w * y), two * (y * z + w * x), one - two * (x * x + y * y),
        )

    @wp.func
    def view_dir(m: vec3, campos: vec3):
        """Unit direction camera centre → Gaussian (zero vector when they coincide)."""
        d = m - campos
        n = wp.max(wp.length(d), real(1.0e-12))
        return d / n

    # ------------------------------------------------------------------ 1. projection + SH
    @wp.kernel(module=module)
    def project_fwd(
        means: wp.array(dtype=vec3),  # [N] world metres
        quats: wp.array(dtype=vec4),  # [N] (w, x, y, z), any non-zero norm
        log_scales: wp.array(dtype=vec3),  # [N]
        opacity_logits: wp.array(dtype=real),  # [N]
        sh: wp.array2d(dtype=vec3),  # [N, K] (one vec3 load per coefficient)
        sh_count: int,  # coefficients used, (degree + 1)²
        rot_cw: mat33,  # camera_from_world rotation
        trans_cw: vec3,  # camera_from_world translation
        campos: vec3,  # camera centre, world
        fx: real, fy: real, cx: real, cy: real,
        width: int, height: int, near: real, far: real,
        tiles_x: int, tiles_y: int,
        far_key_scale: wp.float64,  # 4e9 / far, for the quantised depth key of the radix path
        begin: int,  # first Gaussian of this launch (launch ranges split across threads)
        mean2d: wp.array(dtype=vec2),  # [N] out: pixel coordinates
        conic: wp.array(dtype=vec3),  # [N] out: inverse 2D covariance (a, b, c)
        opacity: wp.array(dtype=real),  # [N] out
        color: wp.array(dtype=vec3),  # [N] out: clamped SH colour
        depth: wp.array(dtype=real),  # [N] out: camera z
        radius: wp.array(dtype=real),  # [N] out: box half-size in pixels, 0 = culled
        rect: wp.array(dtype=wp.vec4i),  # [N] out: tile rectangle (x0, y0, x1, y1), exclusive ends
        tile_count: wp.array(dtype=wp.int32),  # [N] out: tiles in the rectangle
        depth_key: wp.array(dtype=wp.float32),  # [2N] out: sort key (first N)
        order: wp.array(dtype=wp.int32),  # [2N] out: identity (sort values, first N)
        depth_key_q: wp.array(dtype=wp.int64),  # [N] out: quantised depth for radix keys
        bad: wp.array(dtype=wp.int32),  # [2] out: 1 + index of a non-finite input / zero quaternion
    ):
        i = wp.tid() + begin
        tile_count[i] = 0
        radius[i] = real(0.0)
        rect[i] = wp.vec4i(0, 0, 0, 0)
        depth_key[i] = wp.float32(_DEPTH_KEY_CULLED)
        order[i] = i
        m = means[i]
        q = quats[i]
        ls = log_scales[i]
        logit = opacity_logits[i]
        if not (wp.isfinite(m) and wp.isfinite(q) and wp.isfinite(ls) and wp.isfinite(logit)):
            bad[0] = i + 1
            return
        qn2 = wp.dot(q, q)
        if qn2 == real(0.0):
            bad[1] = i + 1
            return
        d = view_dir(m, campos)
        col = sh_color_raw(sh, i, sh_count, d)
        if not wp.isfinite(col):
            bad[0] = i + 1
            return
        color[i] = vec3(wp.max(col[0], real(0.0)), wp.max(col[1], real(0.0)), wp.max(col[2], real(0.0)))

        pc = rot_cw * m + trans_cw
        z = pc[2]
        if z < near or z > far:
            return
        rg = quat_to_rotation(q / wp.sqrt(qn2))
        sc = vec3(wp.exp(ls[0]), wp.exp(ls[1]), wp.exp(ls[2]))
        mm = rg * wp.diag(sc)
        cov_w = mm * wp.transpose(mm)
        cov_c = rot_cw * cov_w * wp.transpose(rot_cw)
        rz = real(1.0) / z
        tan_x = c_half * real(width) / fx
        tan_y = c_half * real(height) / fy
        lim_x_pos = (real(width) - cx) / fx + real(0.3) * tan_x
        lim_x_neg = cx / fx + real(0.3) * tan_x
        lim_y_pos = (real(height) - cy) / fy + real(0.3) * tan_y
        lim_y_neg = cy / fy + real(0.3) * tan_y
        tx = z * wp.min(lim_x_pos, wp.max(-lim_x_neg, pc[0] * rz))
        ty = z * wp.min(lim_y_pos, wp.max(-lim_y_neg, pc[1] * rz))
        j0 = vec3(fx * rz, real(0.0), -fx * tx * rz * rz)
        j1 = vec3(real(0.0), fy * rz, -fy * ty * rz * rz)
        a = wp.dot(j0, cov_c * j0) + c_eps2d
        b = wp.dot(j0, cov_c * j1)
        c = wp.dot(j1, cov_c * j1) + c_eps2d
        det = a * c - b * b
        if not (det > real(0.0)) or not wp.isfinite(det):
            return
        o = real(1.0) / (real(1.0) + wp.exp(-logit))
        if o < c_alpha_min:
            return
        u = fx * pc[0] * rz + cx
        v = fy * pc[1] * rz + cy
        half_tr = c_half * (a + c)
        lam = half_tr + wp.sqrt(wp.max(real(0.01), half_tr * half_tr - det))
        ext = wp.min(c_extent, wp.sqrt(wp.max(real(0.0), real(2.0) * wp.log(real(255.0) * o))))
        r = ext * wp.sqrt(lam)
        if not (wp.isfinite(u) and wp.isfinite(v) and wp.isfinite(r)):
            return
        # Tiles holding a pixel centre inside the box and the α ≥ 1/255 ellipse's bounding box (half-sizes
        # sqrt(τ·Σxx), sqrt(τ·Σyy), slightly widened), clamped in float before int conversion.
        tau = real(2.0) * wp.log(real(255.0) * o)
        rx = wp.min(r, wp.sqrt(tau * a) + real(0.01))
        ry = wp.min(r, wp.sqrt(tau * c) + real(0.01))
        ts = real(TILE_SIZE)
        x0 = int(wp.clamp(wp.floor((u - rx - c_half) / ts), real(0.0), real(tiles_x)))
        x1 = int(wp.clamp(wp.floor((u + rx - c_half) / ts) + real(1.0), real(0.0), real(tiles_x)))
        y0 = int(wp.clamp(wp.floor((v - ry - c_half) / ts), real(0.0), real(tiles_y)))
        y1 = int(wp.clamp(wp.floor((v + ry - c_half) / ts) + real(1.0), real(0.0), real(tiles_y)))
        if x1 <= x0 or y1 <= y0:
            return
        mean2d[i] = vec2(u, v)
        conic[i] = vec3(c / det, -b / det, a / det)
        opacity[i] = o
        depth[i] = z
        radius[i] = r
        rect[i] = wp.vec4i(x0, y0, x1, y1)
        tile_count[i] = (x1 - x0) * (y1 - y0)
        depth_key[i] = wp.float32(z)
        depth_key_q[i] = wp.int64(wp.float64(z) * far_key_scale)

    @wp.struct
    class Splat:
        """Everything compositing reads of one projected Gaussian, packed (one cache line in float32) and stored
        in front-to-back order on the scatter path, so a tile's list walks memory forwards."""

        uv: vec2  # pixel centre
        conic: vec3  # (a, b, c) of the inverse 2D covariance
        opacity: real
        radius: real  # box half-size
        tau: real  # 2 ln(255 o): q ≤ τ ⇔ α ≥ 1/255
        step2: real  # exp(−a), the row recurrence's ratio of ratios
        y_extent: real  # half-height of the α ≥ 1/255 ellipse (rows beyond it are empty)
        color: vec3
        depth: real
        slot: wp.int32  # attribution channel or −1
        gid: wp.int32  # Gaussian index (gradient destination)

    @wp.kernel(module=module)
    def pack_splats(
        order: wp.array(dtype=wp.int32),  # [≥N] Gaussian of each splat slot (depth order, or identity)
        mean2d: wp.array(dtype=vec2), conic: wp.array(dtype=vec3), opacity: wp.array(dtype=real),
        color: wp.array(dtype=vec3), depth: wp.array(dtype=real), radius: wp.array(dtype=real),
        slot: wp.array(dtype=wp.int32), rect: wp.array(dtype=wp.vec4i),
        begin: int,
        splats: wp.array(dtype=Splat),  # [N] out
        rect_sorted: wp.array(dtype=wp.vec4i),  # [N] out: rect in splat order (the scatter then reads it in order)
    ):
        j = wp.tid() + begin
        g = order[j]
        rect_sorted[j] = rect[g]
        sp = Splat()
        sp.gid = g
        sp.radius = radius[g]
        if sp.radius > real(0.0):
            cn = conic[g]
            o = opacity[g]
            sp.uv = mean2d[g]
            sp.conic = cn
            sp.opacity = o
            sp.tau = real(2.0) * wp.log(real(255.0) * o)
            sp.step2 = wp.exp(-cn[0])
            # the ellipse q ≤ τ has half-height sqrt(τ Σyy), Σyy = a / det(conic)
            sp.y_extent = wp.sqrt(wp.max(sp.tau, real(0.0)) * cn[0] / (cn[0] * cn[2] - cn[1] * cn[1]))
            sp.color = color[g]
            sp.depth = depth[g]
            sp.slot = slot[g]
        splats[j] = sp

    # ------------------------------------------------------------------ 2. binning
    @wp.kernel(module=module)
    def bin_count(
        rect: wp.array(dtype=wp.vec4i),  # [N]
        tiles_x: int,
        row_begin: int, row_end: int,  # tile rows owned by this launch
        begin: int,
        tile_counts: wp.array(dtype=wp.int32),  # [T + 1] in/out
    ):
        i = wp.tid() + begin
        rc = rect[i]
        for ty in range(wp.max(rc[1], row_begin), wp.min(rc[3], row_end)):
            for tx in range(rc[0], rc[2]):
                wp.atomic_add(tile_counts, ty * tiles_x + tx, 1)

    @wp.kernel(module=module)
    def bin_scatter(
        rect: wp.array(dtype=wp.vec4i),  # [N] tile rectangles of the splat slots (depth order)
        count: int,
        tiles_x: int,
        row_begin: int, row_end: int,  # tile rows owned by this launch
        cursor: wp.array(dtype=wp.int32),  # [T + 1] in: tile starts; advanced
        lists: wp.array(dtype=wp.int32),  # [M] out: splat slots (depth ranks) per tile, front to back
    ):
        # Sequential in depth order: a stable counting-sort scatter (one launch of dim 1 per row band).
        for j in range(count):
            rc = rect[j]
            for ty in range(wp.max(rc[1], row_begin), wp.min(rc[3], row_end)):
                for tx in range(rc[0], rc[2]):
                    t = ty * tiles_x + tx
                    lists[cursor[t]] = j  # splat slot j holds Gaussian g
                    cursor[t] = cursor[t] + 1

    @wp.kernel(module=module)
    def emit_keys(
        rect: wp.array(dtype=wp.vec4i),  # [N]
        offsets: wp.array(dtype=wp.int32),  # [N] exclusive scan of tile counts
        depth_key_q: wp.array(dtype=wp.int64),  # [N]
        tiles_x: int,
        begin: int,
        keys: wp.array(dtype=wp.int64),  # [2M] out: tile << 32 | depth
        values: wp.array(dtype=wp.int32),  # [2M] out: Gaussian id
    ):
        i = wp.tid() + begin
        rc = rect[i]
        k = offsets[i]
        dq = depth_key_q[i]
        for ty in range(rc[1], rc[3]):
            for tx in range(rc[0], rc[2]):
                keys[k] = (wp.int64(ty * tiles_x + tx) << wp.int64(32)) | dq
                values[k] = i
                k += 1

    # ------------------------------------------------------------------ 3. compositing
    @wp.func
    def gauss_power(dx: real, dy: real, a: real, b: real, c: real):
        """Exponent −½ dᵀ Q d of the Gaussian at offset (dx, dy) from its centre (same association as the twin)."""
        return -c_half * (a * dx * dx + c * dy * dy) - b * dx * dy

    @wp.func
    def span_coefs(u: real, r: real, a: real, b: real, c: real, tau: real, x_begin: int, x_end: int):
        """Per (Gaussian, tile) constants of :func:`row_span`: the ellipse q ≤ τ meets row offset dy in
        x − ½ ∈ [cen − hw, cen + hw], cen = u − ½ − (b/a)·dy, hw² = τ/a − (det/a²)·dy² (+ a few ulps of τ/a as
        slack near the tips); the box ∩ tile bounds on x − ½ (widened by the margin) are folded in once."""
        inv_a = real(1.0) / a
        slope = -b * inv_a
        h0 = wp.max(tau, real(0.0)) * inv_a
        h2 = (a * c - b * b) * inv_a * inv_a
        slack = h0 * real(4.0e-7)
        box_l = wp.max(u - r - c_half - c_row_margin, real(x_begin))
        box_r = wp.min(u + r - c_half + c_row_margin, real(x_end - 1))
        return slope, h0 + slack, h2, box_l, box_r

    @wp.func
    def row_span(u: real, dy: real, r: real, a: real, b: real, c: real, tau: real, slope: real, h0: real,
                 h2: real, box_l: real, box_r: real, x_begin: int, x_end: int):
        """The pixels [lo, hi] of one row (clipped to [x_begin, x_end)) the Gaussian blends into: inside its box
        and with α = min(0.99, o·exp(power)) ≥ 1/255, i.e. q(dx) = a dx² + 2b dx dy + c dy² ≤ τ = 2 ln(255 o).
        lo > hi when empty.

        The exact x-range of the ellipse (from the per-tile constants of :func:`span_coefs`: one multiply-add
        and one sqrt per row) is widened by a small margin; the two end pixels then get the exact box and q ≤ τ
        tests (the interior ones are ≥ 0.99 px inside), so the pixel set is the per-pixel test's.
        """
        hw = wp.sqrt(wp.max(h0 - h2 * dy * dy, real(0.0)))
        cen = u - c_half + slope * dy
        left = wp.min(wp.max(cen - hw - c_row_margin, box_l), real(x_end))
        right = wp.max(wp.min(cen + hw + c_row_margin, box_r), real(x_begin - 1))
        lo = int(wp.ceil(left))
        hi = int(wp.floor(right))
        # exact tests of both end pixels, branch-free in the common case where both pass
        half_tau = -c_half * tau
        dx_lo = real(lo) + c_half - u
        dx_hi = real(hi) + c_half - u
        p_lo = gauss_power(dx_lo, dy, a, b, c)
        p_hi = gauss_power(dx_hi, dy, a, b, c)
        ok_lo = (wp.abs(dx_lo) <= r) and (p_lo >= half_tau)
        ok_hi = (wp.abs(dx_hi) <= r) and (p_hi >= half_tau)
        if lo <= hi and not (ok_lo and ok_hi):  # rare: the margin admitted an outside pixel at an end
            while lo <= hi:
                dx = real(lo) + c_half - u
                p_lo = gauss_power(dx, dy, a, b, c)
                if wp.abs(dx) <= r and p_lo >= half_tau:
                    break
                lo += 1
            while hi > lo:
                dx = real(hi) + c_half - u
                if wp.abs(dx) <= r and gauss_power(dx, dy, a, b, c) >= half_tau:
                    break
                hi -= 1
        return lo, hi, p_lo

    @wp.func
    def row_start(lo: int, p_lo: real, u: real, dy: real, a: real, b: real):
        """exp(power) at pixel lo of the row and the ratio to the next pixel, exp(power(lo + 1) − power(lo));
        along the row G(x+1) = G(x)·R(x) and R(x+1) = R(x)·exp(−a)."""
        dx = real(lo) + c_half - u
        return wp.exp(p_lo), wp.exp(-a * dx - b * dy - c_half * a)

    @wp.kernel(module=module)
    def composite_fwd(
        tile_start: wp.array(dtype=wp.int32),  # [T + 1]
        lists: wp.array(dtype=wp.int32),  # [M]
        splats: wp.array(dtype=Splat),  # [N] packed projected Gaussians
        width: int, height: int, tiles_x: int,
        tile_offset: int, tile_stride: int,  # this launch's tiles: offset + stride·tid
        background: vec3,
        rgb: wp.array(dtype=vec3),  # [H·W] out
        trans: wp.array(dtype=real),  # [H·W] out: final transmittance
        alpha: wp.array(dtype=real),  # [H·W] out: 1 − T
        depth_sum: wp.array(dtype=real),  # [H·W] out: Σ wᵢ zᵢ
        depth: wp.array(dtype=real),  # [H·W] out: depth_sum / max(alpha, 1e-10)
        stop: wp.array(dtype=wp.int32),  # [H·W] out: list index where the pixel stopped (2³¹−1: never)
        attribution: wp.array2d(dtype=real),  # [A, H·W] out
        attr_count: int,
        tile_stats: wp.array(dtype=wp.vec2i),  # [T] out: (α evaluations, list entries walked)
        state: wp.array(dtype=vec5),  # [T·256] scratch: running (r, g, b, depth_sum, T) of each pixel, tile-major
    ):
        tile = tile_offset + tile_stride * wp.tid()
        ty = tile / tiles_x
        tx = tile - ty * tiles_x
        x_begin = tx * TILE_SIZE
        y_begin = ty * TILE_SIZE
        x_end = wp.min(x_begin + TILE_SIZE, width)
        y_end = wp.min(y_begin + TILE_SIZE, height)
        # the running state is stored tile by tile (one contiguous, cache-line aligned block per tile), so the
        # two threads, which composite neighbouring tiles at the same time, never share a cache line of it
        state_base = tile * (TILE_SIZE * TILE_SIZE)
        for py in range(y_begin, y_end):
            for px in range(x_begin, x_end):
                idx = py * width + px
                # T = 1; a negative T marks a pixel that has stopped
                state[state_base + (py - y_begin) * TILE_SIZE + px - x_begin] = vec5(
                    real(0.0), real(0.0), real(0.0), real(0.0), real(1.0))
                stop[idx] = 2147483647
                for s in range(attr_count):
                    attribution[s, idx] = real(0.0)
        n_pixels = (x_end - x_begin) * (y_end - y_begin)
        n_done = int(0)
        # pixels still running in each row of the tile: a row whose pixels have all stopped is skipped whole
        row_left = vec16i()
        for ry_i in range(y_end - y_begin):
            row_left[ry_i] = x_end - x_begin
        n_eval = int(0)
        k_begin = tile_start[tile]
        k_end = tile_start[tile + 1]
        k = k_begin
        while k < k_end and n_done < n_pixels:
            sp = splats[lists[k]]
            g = sp.gid
            o = sp.opacity
            r = sp.radius
            col = sp.color
            zg = sp.depth
            sg = sp.slot
            u = sp.uv[0]
            v = sp.uv[1]
            ca = sp.conic[0]
            cb = sp.conic[1]
            cc = sp.conic[2]
            tau = sp.tau
            step2 = sp.step2
            slope, h0, h2, box_l, box_r = span_coefs(u, r, ca, cb, cc, tau, x_begin, x_end)
            ry = wp.min(r, sp.y_extent) + c_row_margin
            py_lo = int(wp.ceil(wp.clamp(v - ry - c_half, real(y_begin), real(y_end))))
            py_hi = int(wp.floor(wp.clamp(v + ry - c_half, real(y_begin - 1), real(y_end - 1))))
            for py in range(py_lo, py_hi + 1):
                if row_left[py - y_begin] == 0:
                    continue
                dy = real(py) + c_half - v
                if wp.abs(dy) > r:
                    continue
                lo, hi, p_lo = row_span(u, dy, r, ca, cb, cc, tau, slope, h0, h2, box_l, box_r, x_begin, x_end)
                if lo > hi:
                    continue
                # exp(power) along the row by recurrence (two exp per row instead of one per pixel)
                gauss, ratio = row_start(lo, p_lo, u, dy, ca, cb)
                # plain while loops: Warp's range() iterator costs several instructions per pixel
                idx = py * width + lo
                idx_end = py * width + hi
                si = state_base + (py - y_begin) * TILE_SIZE + lo - x_begin
                while idx <= idx_end:
                    st = state[si]
                    t = st[4]
                    if t > real(0.0):
                        n_eval += 1
                        og = o * gauss
                        al = wp.where(og < c_alpha_max, og, c_alpha_max)  # = min(0.99, o·G) without NaN logic
                        t_next = t * (real(1.0) - al)
                        if t_next <= c_t_min:
                            state[si] = vec5(st[0], st[1], st[2], st[3], -t)
                            stop[idx] = k
                            n_done += 1
                            row_left[py - y_begin] = row_left[py - y_begin] - 1
                        else:
                            w = al * t
                            state[si] = vec5(st[0] + w * col[0], st[1] + w * col[1], st[2] + w * col[2],
                                              st[3] + w * zg, t_next)
                            if sg >= 0:
                                attribution[sg, idx] = attribution[sg, idx] + w
                    gauss = gauss * ratio
                    ratio = ratio * step2
                    idx += 1
                    si += 1
            k += 1
        for py in range(y_begin, y_end):
            for px in range(x_begin, x_end):
                idx = py * width + px
                st = state[state_base + (py - y_begin) * TILE_SIZE + px - x_begin]
                t = wp.abs(st[4])
                trans[idx] = t
                alpha[idx] = real(1.0) - t
                depth_sum[idx] = st[3]
                depth[idx] = st[3] / wp.max(real(1.0) - t, real(1.0e-10))
                rgb[idx] = vec3(st[0], st[1], st[2]) + t * background
        tile_stats[tile] = wp.vec2i(n_eval, k - k_begin)

    @wp.kernel(module=module)
    def composite_plain(
        tile_start: wp.array(dtype=wp.int32), lists: wp.array(dtype=wp.int32),
        mean2d: wp.array(dtype=vec2), conic: wp.array(dtype=vec3), opacity: wp.array(dtype=real),
        color: wp.array(dtype=vec3), radius: wp.array(dtype=real),
        width: int, height: int, tiles_x: int, tile_offset: int, tile_stride: int,
        rgb: wp.array(dtype=vec3), trans: wp.array(dtype=real),
    ):
        """Baseline for the benchmark: one list walk per tile, the Gaussian's box pixels in a double loop."""
        tile = tile_offset + tile_stride * wp.tid()
        ty = tile / tiles_x
        tx = tile - ty * tiles_x
        x_begin = tx * TILE_SIZE
        y_begin = ty * TILE_SIZE
        x_end = wp.min(x_begin + TILE_SIZE, width)
        y_end = wp.min(y_begin + TILE_SIZE, height)
        for py in range(y_begin, y_end):
            for px in range(x_begin, x_end):
                trans[py * width + px] = real(1.0)
                rgb[py * width + px] = vec3(real(0.0), real(0.0), real(0.0))
        for k in range(tile_start[tile], tile_start[tile + 1]):
            g = lists[k]
            uv = mean2d[g]
            cn = conic[g]
            o = opacity[g]
            r = radius[g]
            col = color[g]
            x_lo = int(wp.clamp(wp.ceil(uv[0] - r - c_half), real(x_begin), real(x_end)))
            x_hi = int(wp.clamp(wp.floor(uv[0] + r - c_half), real(x_begin - 1), real(x_end - 1)))
            y_lo = int(wp.clamp(wp.ceil(uv[1] - r - c_half), real(y_begin), real(y_end)))
            y_hi = int(wp.clamp(wp.floor(uv[1] + r - c_half), real(y_begin - 1), real(y_end - 1)))
            for py in range(y_lo, y_hi + 1):
                dy = real(py) + c_half - uv[1]
                for px in range(x_lo, x_hi + 1):
                    idx = py * width + px
                    t = trans[idx]
                    if t <= real(0.0):
                        continue
                    dx = real(px) + c_half - uv[0]
                    power = -c_half * (cn[0] * dx * dx + cn[2] * dy * dy) - cn[1] * dx * dy
                    if power > real(0.0):
                        continue
                    al = wp.min(c_alpha_max, o * wp.exp(power))
                    if al < c_alpha_min:
                        continue
                    t_next = t * (real(1.0) - al)
                    if t_next <= c_t_min:
                        trans[idx] = -t
                        continue
                    rgb[idx] = rgb[idx] + al * t * col
                    trans[idx] = t_next

    # ------------------------------------------------------------------ 4. backward
    @wp.kernel(module=module)
    def composite_bwd(
        tile_start: wp.array(dtype=wp.int32), lists: wp.array(dtype=wp.int32),
        splats: wp.array(dtype=Splat),  # [N] packed projected Gaussians
        width: int, height: int, tiles_x: int, tile_offset: int, tile_stride: int,
        background: vec3,
        trans_final: wp.array(dtype=real),  # [H·W] forward T
        stop: wp.array(dtype=wp.int32),  # [H·W] forward stop index
        v_rgb: wp.array(dtype=vec3),  # [H·W] ∂L/∂rgb
        v_alpha: wp.array(dtype=real),  # [H·W] ∂L/∂alpha
        v_depth_sum: wp.array(dtype=real),  # [H·W] ∂L/∂depth_sum
        v_attr: wp.array2d(dtype=real),  # [A, H·W] ∂L/∂attribution
        state: wp.array(dtype=vec8),  # [T·256] scratch per pixel, tile-major: (∂L/∂rgb (3), ∂L/∂depth_sum, T in front of the
        #   current Gaussian, S = Σ_{j behind} (f_j·v) w_j / T_behind, T_final (∂L/∂alpha − background·∂L/∂rgb), 0)
        grad_offset: int,  # this launch's slice of grad2d (one per thread on CPU)
        grad2d: wp.array(dtype=vec10),  # [threads·N] out: (u, v, conic a, b, c, opacity, colour rgb, depth)
    ):
        """Back to front over the tile's list, mirroring composite_fwd's pixel walk (same spans, same α values).

        With fᵢ·v = cᵢ·∂L/∂rgb + zᵢ ∂L/∂depth_sum + ∂L/∂attribution[slotᵢ] and S the same sum over the Gaussians
        behind (normalised by the transmittance behind i), ∂L/∂αᵢ = Tᵢ (fᵢ·v − S) + T_final/(1 − αᵢ)·(∂L/∂alpha −
        background·∂L/∂rgb); Tᵢ is recovered as T_{i+1}/(1 − αᵢ).
        """
        tile = tile_offset + tile_stride * wp.tid()
        ty = tile / tiles_x
        tx = tile - ty * tiles_x
        x_begin = tx * TILE_SIZE
        y_begin = ty * TILE_SIZE
        x_end = wp.min(x_begin + TILE_SIZE, width)
        y_end = wp.min(y_begin + TILE_SIZE, height)
        k_begin = tile_start[tile]
        k_end = k_begin - 1  # last list entry any pixel of the tile blended
        row_stop = vec16i()  # per tile row: entries at or beyond this index blend into none of its pixels
        state_base = tile * (TILE_SIZE * TILE_SIZE)  # tile-major scratch (no cache line shared between threads)
        for py in range(y_begin, y_end):
            row_stop[py - y_begin] = k_begin
            for px in range(x_begin, x_end):
                idx = py * width + px
                row_stop[py - y_begin] = wp.max(row_stop[py - y_begin], wp.min(stop[idx], tile_start[tile + 1]))
                tf = trans_final[idx]
                vr = v_rgb[idx]
                state[state_base + (py - y_begin) * TILE_SIZE + px - x_begin] = vec8(
                    vr[0], vr[1], vr[2], v_depth_sum[idx], tf, real(0.0),
                    tf * (v_alpha[idx] - wp.dot(background, vr)), real(0.0))
                k_end = wp.max(k_end, wp.min(stop[idx], tile_start[tile + 1]) - 1)
        for kk in range(k_end - k_begin + 1):
            k = k_end - kk  # back to front
            sp = splats[lists[k]]
            g = sp.gid
            o = sp.opacity
            r = sp.radius
            col = sp.color
            zg = sp.depth
            sg = sp.slot
            u = sp.uv[0]
            v = sp.uv[1]
            ca = sp.conic[0]
            cb = sp.conic[1]
            cc = sp.conic[2]
            tau = sp.tau
            step2 = sp.step2
            slope, h0, h2, box_l, box_r = span_coefs(u, r, ca, cb, cc, tau, x_begin, x_end)
            ry = wp.min(r, sp.y_extent) + c_row_margin
            g_u = real(0.0)
            g_v = real(0.0)
            g_a = real(0.0)
            g_b = real(0.0)
            g_c = real(0.0)
            g_o = real(0.0)
            g_col = vec3(real(0.0), real(0.0), real(0.0))
            g_z = real(0.0)
            touched = int(0)
            py_lo = int(wp.ceil(wp.clamp(v - ry - c_half, real(y_begin), real(y_end))))
            py_hi = int(wp.floor(wp.clamp(v + ry - c_half, real(y_begin - 1), real(y_end - 1))))
            for py in range(py_lo, py_hi + 1):
                if k >= row_stop[py - y_begin]:
                    continue
                dy = real(py) + c_half - v
                if wp.abs(dy) > r:
                    continue
                lo, hi, p_lo = row_span(u, dy, r, ca, cb, cc, tau, slope, h0, h2, box_l, box_r, x_begin, x_end)
                if lo > hi:
                    continue
                gauss, ratio = row_start(lo, p_lo, u, dy, ca, cb)
                idx = py * width + lo
                si = state_base + (py - y_begin) * TILE_SIZE + lo - x_begin
                px = lo
                while px <= hi:  # plain loop (Warp's range() iterator costs instructions per pixel)
                    if k < stop[idx]:
                        raw = o * gauss
                        al = wp.where(raw < c_alpha_max, raw, c_alpha_max)
                        touched = 1
                        one_minus = real(1.0) - al
                        st = state[si]
                        t = st[4] / one_minus
                        w = al * t
                        vr = vec3(st[0], st[1], st[2])
                        vd = st[3]
                        fv = wp.dot(col, vr) + zg * vd
                        if sg >= 0:
                            fv = fv + v_attr[sg, idx]
                        g_col = g_col + w * vr
                        g_z = g_z + w * vd
                        behind = st[5]
                        v_al = t * (fv - behind) + st[6] / one_minus
                        state[si] = vec8(st[0], st[1], st[2], st[3], t, al * fv + one_minus * behind, st[6],
                                          real(0.0))
                        if raw < c_alpha_max:
                            dx = real(px) + c_half - u
                            g_o = g_o + gauss * v_al
                            v_pow = al * v_al
                            g_a = g_a - c_half * dx * dx * v_pow
                            g_b = g_b - dx * dy * v_pow
                            g_c = g_c - c_half * dy * dy * v_pow
                            # ∂power/∂u = a·dx + b·dy, ∂power/∂v = b·dx + c·dy (dx = px + ½ − u)
                            g_u = g_u + (ca * dx + cb * dy) * v_pow
                            g_v = g_v + (cb * dx + cc * dy) * v_pow
                    gauss = gauss * ratio
                    ratio = ratio * step2
                    idx += 1
                    si += 1
                    px += 1
            if touched != 0:
                wp.atomic_add(grad2d, grad_offset + g,
                              vec10(g_u, g_v, g_a, g_b, g_c, g_o, g_col[0], g_col[1], g_col[2], g_z))

    @wp.kernel(module=module)
    def project_bwd(
        means: wp.array(dtype=vec3), quats: wp.array(dtype=vec4), log_scales: wp.array(dtype=vec3),
        opacity_logits: wp.array(dtype=real), sh: wp.array3d(dtype=real), sh_count: int,
        rot_cw: mat33, trans_cw: vec3, campos: vec3,
        fx: real, fy: real, cx: real, cy: real, width: int, height: int,
        radius: wp.array(dtype=real),  # [N] forward; 0 = culled
        grad2d: wp.array(dtype=vec10),  # [slices·N]
        slices: int,
        pose_grad: int,  # 1: write the per-Gaussian camera-gradient terms
        begin: int,
        v_means: wp.array(dtype=vec3), v_quats: wp.array(dtype=vec4), v_log_scales: wp.array(dtype=vec3),
        v_opacity_logits: wp.array(dtype=real), v_sh: wp.array3d(dtype=real),  # zero-initialised
        v_rot_cw: wp.array(dtype=mat33),  # [N] ∂L/∂R_cw per Gaussian (when pose_grad)
        v_trans_cw: wp.array(dtype=vec3),  # [N] ∂L/∂t_cw per Gaussian
        v_campos: wp.array(dtype=vec3),  # [N] ∂L/∂campos per Gaussian
    ):
        i = wp.tid() + begin
        if radius[i] <= real(0.0):
            return
        gr = grad2d[i]
        for s in range(1, slices):
            gr = gr + grad2d[s * radius.shape[0] + i]
        v_u = gr[0]
        v_v = gr[1]
        v_ca = gr[2]
        v_cb = gr[3]
        v_cc = gr[4]
        v_o = gr[5]
        v_col = vec3(gr[6], gr[7], gr[8])
        v_z = gr[9]
        m = means[i]
        q = quats[i]
        ls = log_scales[i]
        logit = opacity_logits[i]

        # -- opacity
        o = real(1.0) / (real(1.0) + wp.exp(-logit))
        v_opacity_logits[i] = v_o * o * (real(1.0) - o)

        # -- colour (SH); the clamp at 0 stops the gradient
        dvec = m - campos
        dn = wp.max(wp.length(dvec), real(1.0e-12))
        d = dvec / dn
        raw = sh_color_raw(sh, i, sh_count, d)
        v_raw = vec3(real(0.0), real(0.0), real(0.0))
        for ch in range(3):
            if raw[ch] > real(0.0):
                v_raw[ch] = v_col[ch]
        v_d = vec3(real(0.0), real(0.0), real(0.0))
        for k in range(sh_count):
            yb = sh_basis(k, d[0], d[1], d[2])
            v_sh[i, k, 0] = yb[0] * v_raw[0]
            v_sh[i, k, 1] = yb[0] * v_raw[1]
            v_sh[i, k, 2] = yb[0] * v_raw[2]
            s_dot = sh[i, k, 0] * v_raw[0] + sh[i, k, 1] * v_raw[1] + sh[i, k, 2] * v_raw[2]
            v_d = v_d + s_dot * vec3(yb[1], yb[2], yb[3])
        v_dvec = (v_d - d * wp.dot(d, v_d)) / dn
        v_m = v_dvec

        # -- recompute the projection
        pc = rot_cw * m + trans_cw
        z = pc[2]
        qn2 = wp.dot(q, q)
        qnorm = wp.sqrt(qn2)
        qn = q / qnorm
        rg = quat_to_rotation(qn)
        sc = vec3(wp.exp(ls[0]), wp.exp(ls[1]), wp.exp(ls[2]))
        mm = rg * wp.diag(sc)
        cov_w = mm * wp.transpose(mm)
        cov_c = rot_cw * cov_w * wp.transpose(rot_cw)
        rz = real(1.0) / z
        tan_x = c_half * real(width) / fx
        tan_y = c_half * real(height) / fy
        lim_x_pos = (real(width) - cx) / fx + real(0.3) * tan_x
        lim_x_neg = cx / fx + real(0.3) * tan_x
        lim_y_pos = (real(height) - cy) / fy + real(0.3) * tan_y
        lim_y_neg = cy / fy + real(0.3) * tan_y
        xr = pc[0] * rz
        yr = pc[1] * rz
        x_free = xr >= -lim_x_neg and xr <= lim_x_pos
        y_free = yr >= -lim_y_neg and yr <= lim_y_pos
        tx = z * wp.min(lim_x_pos, wp.max(-lim_x_neg, xr))
        ty = z * wp.min(lim_y_pos, wp.max(-lim_y_neg, yr))
        j0 = vec3(fx * rz, real(0.0), -fx * tx * rz * rz)
        j1 = vec3(real(0.0), fy * rz, -fy * ty * rz * rz)
        a = wp.dot(j0, cov_c * j0) + c_eps2d
        b = wp.dot(j0, cov_c * j1)
        c = wp.dot(j1, cov_c * j1) + c_eps2d
        det = a * c - b * b
        ia = c / det
        ib = -b / det
        ic = a / det

        # -- conic (A, B, C) = (c, −b, a)/det → 2D covariance entries (a, b, c)
        v_a = -ia * ia * v_ca - ia * ib * v_cb - ib * ib * v_cc
        v_b = real(-2.0) * ia * ib * v_ca - (ia * ic + ib * ib) * v_cb - real(2.0) * ib * ic * v_cc
        v_c = -ib * ib * v_ca - ib * ic * v_cb - ic * ic * v_cc

        # -- a = j0ᵀ Σc j0, b = j0ᵀ Σc j1, c = j1ᵀ Σc j1
        cov_c_t = wp.transpose(cov_c)
        v_j0 = v_a * ((cov_c + cov_c_t) * j0) + v_b * (cov_c * j1)
        v_j1 = v_c * ((cov_c + cov_c_t) * j1) + v_b * (cov_c_t * j0)
        v_cov_c = v_a * wp.outer(j0, j0) + v_b * wp.outer(j0, j1) + v_c * wp.outer(j1, j1)

        # -- Σc = R Σ Rᵀ
        v_cov_w = wp.transpose(rot_cw) * v_cov_c * rot_cw
        v_rot = v_cov_c * rot_cw * wp.transpose(cov_w) + wp.transpose(v_cov_c) * rot_cw * cov_w

        # -- Σ = M Mᵀ, M = R(q) diag(s)
        v_mm = (v_cov_w + wp.transpose(v_cov_w)) * mm
        v_rg = v_mm * wp.diag(sc)
        v_ls = vec3(real(0.0), real(0.0), real(0.0))
        for col_j in range(3):
            acc = real(0.0)
            for row_i in range(3):
                acc = acc + v_mm[row_i, col_j] * rg[row_i, col_j]
            v_ls[col_j] = acc * sc[col_j]
        v_log_scales[i] = v_ls
        w = qn[0]
        x = qn[1]
        y = qn[2]
        zq = qn[3]
        two = real(2.0)
        g_w = two * (-zq * v_rg[0, 1] + y * v_rg[0, 2] + zq * v_rg[1, 0] - x * v_rg[1, 2] - y * v_rg[2, 0]
                     + x * v_rg[2, 1])
        g_x = two * (y * v_rg[0, 1] + zq * v_rg[0, 2] + y * v_rg[1, 0] - two * x * v_rg[1, 1] - w * v_rg[1, 2]
                     + zq * v_rg[2, 0] + w * v_rg[2, 1] - two * x * v_rg[2, 2])
        g_y = two * (-two * y * v_rg[0, 0] + x * v_rg[0, 1] + w * v_rg[0, 2] + x * v_rg[1, 0] + zq * v_rg[1, 2]
                     - w * v_rg[2, 0] + zq * v_rg[2, 1] - two * y * v_rg[2, 2])
        g_z = two * (-two * zq * v_rg[0, 0] - w * v_rg[0, 1] + x * v_rg[0, 2] + w * v_rg[1, 0]
                     - two * zq * v_rg[1, 1] + y * v_rg[1, 2] + x * v_rg[2, 0] + y * v_rg[2, 1])
        v_qn = vec4(g_w, g_x, g_y, g_z)
        v_quats[i] = (v_qn - qn * wp.dot(qn, v_qn)) / qnorm

        # -- J (with the FOV clamp) and the projected mean → camera point
        v_pc = vec3(real(0.0), real(0.0), v_z)
        rz2 = rz * rz
        rz3 = rz2 * rz
        v_pc[2] = v_pc[2] - fx * rz2 * v_j0[0] - fy * rz2 * v_j1[1]
        if x_free:
            v_pc[0] = v_pc[0] - fx * rz2 * v_j0[2]
            v_pc[2] = v_pc[2] + real(2.0) * fx * tx * rz3 * v_j0[2]
        else:
            v_pc[2] = v_pc[2] + fx * tx * rz3 * v_j0[2]
        if y_free:
            v_pc[1] = v_pc[1] - fy * rz2 * v_j1[2]
            v_pc[2] = v_pc[2] + real(2.0) * fy * ty * rz3 * v_j1[2]
        else:
            v_pc[2] = v_pc[2] + fy * ty * rz3 * v_j1[2]
        v_pc[0] = v_pc[0] + fx * rz * v_u
        v_pc[1] = v_pc[1] + fy * rz * v_v
        v_pc[2] = v_pc[2] - fx * pc[0] * rz2 * v_u - fy * pc[1] * rz2 * v_v

        # -- p = R μ + t
        v_m = v_m + wp.transpose(rot_cw) * v_pc
        v_means[i] = v_m
        if pose_grad != 0:
            v_rot_cw[i] = v_rot + wp.outer(v_pc, m)
            v_trans_cw[i] = v_pc
            v_campos[i] = -v_dvec

    return SimpleNamespace(real=real, vec5=vec5, vec8=vec8, vec2=vec2, vec3=vec3, vec4=vec4, vec10=vec10, mat33=mat33,
                           module=module,
                           Splat=Splat, pack_splats=pack_splats, project_fwd=project_fwd, bin_count=bin_count,
                           bin_scatter=bin_scatter, emit_keys=emit_keys,
                           composite_fwd=composite_fwd, composite_plain=composite_plain,
                           composite_bwd=composite_bwd, project_bwd=project_bwd)


# ---------------------------------------------------------------------------------------------- host side
_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _run_parallel(jobs) -> None:
    """Run callables concurrently: the first on this thread, the rest on a persistent pool (Warp CPU launches
    release the GIL, so two threads give two cores)."""
    global _POOL
    if len(jobs) == 1:
        jobs[0]()
        return
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=7, thread_name_prefix="wamwarp-raster")
    futures = [_POOL.submit(job) for job in jobs[1:]]
    try:
        jobs[0]()
    finally:
        for f in futures:
            f.result()


def _split(n: int, parts: int) -> list[tuple[int, int]]:
    """[0, n) as ``parts`` contiguous (begin, end) ranges, empty ones dropped."""
    bounds = [round(n * p / parts) for p in range(parts + 1)]
    return [(bounds[p], bounds[p + 1]) for p in range(parts) if bounds[p + 1] > bounds[p]]


@dataclass
class RasterPlan:
    """Everything about one render call that is not a differentiable tensor.

    ``threads`` is the number of CPU launch threads (1 on CUDA, where one launch covers every tile);
    ``binning`` is ``"scatter"`` (depth sort + stable counting-sort scatter; CPU default) or ``"radix"``
    (int64 tile|depth keys through ``wp.utils.radix_sort_pairs``; CUDA default).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    near: float
    far: float
    sh_count: int
    device: object  # wp.context.Device
    threads: int = 2
    binning: str = "scatter"
    attr_count: int = 0
    timings: dict | None = field(default=None)  # when a dict, per-stage wall times (s) are written into it

    @property
    def tiles_x(self) -> int:
        return (self.width + TILE_SIZE - 1) // TILE_SIZE

    @property
    def tiles_y(self) -> int:
        return (self.height + TILE_SIZE - 1) // TILE_SIZE

    @property
    def tile_count(self) -> int:
        return self.tiles_x * self.tiles_y

    @property
    def launch_threads(self) -> int:
        return 1 if self.device.is_cuda else max(1, int(self.threads))


def _kernels_for(dtype: torch.dtype) -> SimpleNamespace:
    if dtype == torch.float32:
        return get_kernels(wp.float32)
    if dtype == torch.float64:
        return get_kernels(wp.float64)
    raise TypeError(f"render: float32 or float64 Gaussian tensors required, got {dtype}")


def _wp(t: torch.Tensor, dtype=None):
    return wp.from_torch(t.contiguous(), dtype=dtype, requires_grad=False)


class _Timer:
    """Accumulates per-stage times into ``plan.timings`` (wall clock; process CPU time when the dict holds
    ``"_clock": "cpu"``, which is what to compare on a loaded machine)."""

    def __init__(self, plan: RasterPlan):
        self.out = plan.timings
        self.device = plan.device
        self.clock = None
        if self.out is not None:
            import time

            self.clock = time.process_time if self.out.get("_clock") == "cpu" else time.perf_counter
            self.t = self.clock()

    def lap(self, name: str) -> None:
        if self.out is not None:
            if self.device.is_cuda:
                wp.synchronize_device(self.device)
            t = self.clock()
            self.out[name] = self.out.get(name, 0.0) + (t - self.t)
            self.t = t


def _camera_args(K, rot_cw: np.ndarray, trans_cw: np.ndarray):
    rot = K.mat33(*[float(v) for v in np.asarray(rot_cw, np.float64).reshape(-1)])
    trans = K.vec3(*[float(v) for v in np.asarray(trans_cw, np.float64).reshape(-1)])
    campos_np = -np.asarray(rot_cw, np.float64).T @ np.asarray(trans_cw, np.float64)
    return rot, trans, K.vec3(*[float(v) for v in campos_np])


class _TapeSuspended:
    """Launch internal kernels without recording them on an active ``wp.Tape`` (their adjoints are not used:
    the backward is recorded as one ``record_func`` entry instead)."""

    def __enter__(self):
        rt = wp._src.context.runtime
        self.tape, rt.tape = rt.tape, None

    def __exit__(self, *exc):
        wp._src.context.runtime.tape = self.tape


def rasterize_forward(plan: RasterPlan, *args):
    """See :func:`_rasterize_forward`; never records on an active Warp tape."""
    with _TapeSuspended():
        return _rasterize_forward(plan, *args)


def rasterize_backward(plan: RasterPlan, *args):
    """See :func:`_rasterize_backward`; never records on an active Warp tape."""
    with _TapeSuspended():
        return _rasterize_backward(plan, *args)


def _rasterize_forward(
    plan: RasterPlan,
    means: torch.Tensor,  # [N, 3]
    quats: torch.Tensor,  # [N, 4] (w, x, y, z)
    log_scales: torch.Tensor,  # [N, 3]
    opacity_logits: torch.Tensor,  # [N]
    sh: torch.Tensor,  # [N, K, 3]
    viewmat: np.ndarray,  # [4, 4] camera_from_world
    background: torch.Tensor,  # [3]
    slot: torch.Tensor,  # [N] int32 attribution channel, −1 = none
):
    """Project, bin and composite. Returns ``(outputs, saved)``: ``outputs`` = torch tensors ``rgb [H, W, 3]``,
    ``alpha [H, W]``, ``depth_sum [H, W]``, ``depth [H, W]``, ``attribution [A, H, W]``, ``trans [H, W]``;
    ``saved`` holds what the backward needs (Warp arrays of the projection, packed splats, tile lists, per-pixel stop index, stats).
    Raises ``ValueError`` naming the field of the first non-finite input / zero quaternion."""
    K = _kernels_for(means.dtype)
    dev = plan.device
    n = means.shape[0]
    H, W = plan.height, plan.width
    P = H * W
    T = plan.tile_count
    nthreads = plan.launch_threads
    timer = _Timer(plan)
    tdev = means.device
    dtype = means.dtype

    rot, trans, campos = _camera_args(K, viewmat[:3, :3], viewmat[:3, 3])
    bg = K.vec3(*[float(v) for v in background.detach().cpu().reshape(-1).tolist()])
    real = K.real
    n_alloc = max(n, 1)
    mean2d = wp.empty(n_alloc, dtype=K.vec2, device=dev)
    conic = wp.empty(n_alloc, dtype=K.vec3, device=dev)
    opacity = wp.empty(n_alloc, dtype=real, device=dev)
    color = wp.empty(n_alloc, dtype=K.vec3, device=dev)
    depth = wp.empty(n_alloc, dtype=real, device=dev)
    radius = wp.zeros(n_alloc, dtype=real, device=dev)
    rect = wp.empty(n_alloc, dtype=wp.vec4i, device=dev)
    g_tiles = wp.zeros(n_alloc, dtype=wp.int32, device=dev)
    depth_key = wp.empty(2 * n_alloc, dtype=wp.float32, device=dev)
    order = wp.empty(2 * n_alloc, dtype=wp.int32, device=dev)
    depth_key_q = wp.empty(n_alloc, dtype=wp.int64, device=dev)
    bad = wp.zeros(2, dtype=wp.int32, device=dev)

    if n:
        w_means, w_quats, w_scales = _wp(means, K.vec3), _wp(quats, K.vec4), _wp(log_scales, K.vec3)
        w_logits, w_sh = _wp(opacity_logits), _wp(sh, K.vec3)
        common = [w_means, w_quats, w_scales, w_logits, w_sh, plan.sh_count, rot, trans, campos,
                  real(plan.fx), real(plan.fy), real(plan.cx), real(plan.cy), W, H, real(plan.near), real(plan.far),
                  plan.tiles_x, plan.tiles_y, float(4.0e9 / plan.far)]
        outs = [mean2d, conic, opacity, color, depth, radius, rect, g_tiles, depth_key, order, depth_key_q, bad]
        _run_parallel([
            (lambda b=b, e=e: wp.launch(K.project_fwd, dim=e - b, inputs=common + [b], outputs=outs, device=dev))
            for b, e in _split(n, nthreads)
        ])
        flags = bad.numpy()
        if flags[0]:
            i = int(flags[0]) - 1
            raise ValueError(f"gaussians: non-finite value (NaN/inf) in means, rotations, log_scales, opacity_logits "
                             f"or sh of Gaussian {i}")
        if flags[1]:
            raise ValueError(f"rotations: zero quaternion at Gaussian {int(flags[1]) - 1}")
    timer.lap("project")

    # -- binning
    tile_counts = wp.zeros(T + 1, dtype=wp.int32, device=dev)
    tile_start = wp.empty(T + 1, dtype=wp.int32, device=dev)
    row_bands = _split(plan.tiles_y, nthreads)
    # On the CPU scatter path the depth sort does not depend on the counts: it runs on one thread while the
    # other counts every tile row (one count launch reads all N rectangles either way).
    sort_with_count = bool(n) and plan.binning == "scatter" and nthreads > 1
    if sort_with_count:
        _run_parallel([
            lambda: wp.launch(K.bin_count, dim=n, inputs=[rect, plan.tiles_x, 0, plan.tiles_y, 0, tile_counts],
                              device=dev),
            lambda: wp.utils.radix_sort_pairs(depth_key, order, n),
        ])
    elif n:
        _run_parallel([
            (lambda rb=rb, re=re: wp.launch(K.bin_count, dim=n, inputs=[rect, plan.tiles_x, rb, re, 0, tile_counts],
                                            device=dev))
            for rb, re in row_bands
        ])
    wp.utils.array_scan(tile_counts, tile_start, inclusive=False)
    total = int(tile_start[T:].numpy()[0])
    timer.lap("bin_count")
    # -- pack the projected Gaussians in list order (depth order on the scatter path, where the sort is done by
    # now: the scatter then reads the rectangles in that order)
    w_slot = _wp(slot.to(torch.int32)) if n else wp.full(1, -1, dtype=wp.int32, device=dev)
    splats = wp.empty(n_alloc, dtype=K.Splat, device=dev)
    rect_sorted = wp.empty(n_alloc, dtype=wp.vec4i, device=dev)

    def pack():
        if n:
            _run_parallel([
                (lambda b=b, e=e: wp.launch(K.pack_splats, dim=e - b,
                                            inputs=[order, mean2d, conic, opacity, color, depth, radius, w_slot, rect,
                                                    b, splats, rect_sorted],
                                            device=dev))
                for b, e in _split(n, nthreads)
            ])
        timer.lap("pack")

    lists_len = max(total, 1)
    if plan.binning == "scatter":
        lists = wp.empty(lists_len, dtype=wp.int32, device=dev)
        if total:
            if not sort_with_count:
                wp.utils.radix_sort_pairs(depth_key, order, n)
            timer.lap("depth_sort")
        pack()
        if total:
            cursor = wp.clone(tile_start)
            _run_parallel([
                (lambda rb=rb, re=re: wp.launch(K.bin_scatter, dim=1,
                                                inputs=[rect_sorted, n, plan.tiles_x, rb, re, cursor, lists],
                                                device=dev))
                for rb, re in row_bands
            ])
        timer.lap("scatter")
    elif plan.binning == "radix":
        keys = wp.empty(2 * lists_len, dtype=wp.int64, device=dev)
        values = wp.empty(2 * lists_len, dtype=wp.int32, device=dev)
        if total:
            offsets = wp.empty(n, dtype=wp.int32, device=dev)
            wp.utils.array_scan(g_tiles[:n], offsets, inclusive=False)
            _run_parallel([
                (lambda b=b, e=e: wp.launch(K.emit_keys, dim=e - b,
                                            inputs=[rect, offsets, depth_key_q, plan.tiles_x, b, keys, values],
                                            device=dev))
                for b, e in _split(n, nthreads)
            ])
            timer.lap("emit_keys")
            wp.utils.radix_sort_pairs(keys, values, total)
        lists = values
        timer.lap("radix_sort")
        pack()
    else:
        raise ValueError(f"binning: expected 'scatter' or 'radix', got {plan.binning!r}")


    # -- compositing
    rgb = torch.empty((H, W, 3), dtype=dtype, device=tdev)
    alpha = torch.empty((H, W), dtype=dtype, device=tdev)
    depth_sum = torch.empty((H, W), dtype=dtype, device=tdev)
    trans_t = torch.empty((H, W), dtype=dtype, device=tdev)
    attribution = torch.empty((plan.attr_count, H, W), dtype=dtype, device=tdev)
    stop = wp.empty(P, dtype=wp.int32, device=dev)
    tile_stats = wp.empty(T, dtype=wp.vec2i, device=dev)
    pixel_state = wp.empty(T * TILE_SIZE * TILE_SIZE, dtype=K.vec5, device=dev)
    w_attr = (_wp(attribution.view(plan.attr_count, P)) if plan.attr_count
              else wp.empty((1, 1), dtype=real, device=dev))
    depth_n = torch.empty((H, W), dtype=dtype, device=tdev)
    w_rgb, w_alpha, w_depth, w_trans = _wp(rgb.view(P, 3), K.vec3), _wp(alpha.view(P)), _wp(depth_sum.view(P)), \
        _wp(trans_t.view(P))
    w_depth_n = _wp(depth_n.view(P))
    args_head = [tile_start, lists, splats, W, H, plan.tiles_x]
    jobs = []
    for j in range(min(nthreads, T)):
        count = (T - j + nthreads - 1) // nthreads
        jobs.append(lambda j=j, count=count: wp.launch(
            K.composite_fwd, dim=count, inputs=args_head + [j, nthreads, bg],
            outputs=[w_rgb, w_trans, w_alpha, w_depth, w_depth_n, stop, w_attr, plan.attr_count, tile_stats,
                     pixel_state],
            device=dev))
    _run_parallel(jobs)
    timer.lap("composite")
    saved = SimpleNamespace(mean2d=mean2d, conic=conic, opacity=opacity, color=color, depth=depth, radius=radius,
                            tile_start=tile_start, lists=lists, stop=stop, splats=splats, order=order, n=n,
                            total=total, tile_stats=tile_stats, bg=bg, binning=plan.binning, trans=trans_t)
    outputs = dict(rgb=rgb, alpha=alpha, depth_sum=depth_sum, depth=depth_n, attribution=attribution, trans=trans_t)
    return outputs, saved


def _rasterize_backward(
    plan: RasterPlan,
    saved: SimpleNamespace,
    trans: torch.Tensor,  # [H, W] forward final transmittance
    means: torch.Tensor, quats: torch.Tensor, log_scales: torch.Tensor, opacity_logits: torch.Tensor,
    sh: torch.Tensor, viewmat: np.ndarray,
    v_rgb: torch.Tensor,  # [H, W, 3]
    v_alpha: torch.Tensor,  # [H, W]
    v_depth_sum: torch.Tensor,  # [H, W]
    v_attr: torch.Tensor | None,  # [A, H, W]
    pose_grad: bool,
):
    """Hand-written backward: per-tile back-to-front compositing adjoint, then the per-Gaussian projection/SH
    adjoint. Returns a dict of torch gradients (means, quats, log_scales, opacity_logits, sh, and when
    ``pose_grad`` rot_cw [3, 3], trans_cw [3], campos [3])."""
    K = _kernels_for(means.dtype)
    dev = plan.device
    n = saved.n
    H, W = plan.height, plan.width
    P = H * W
    T = plan.tile_count
    nthreads = plan.launch_threads
    real = K.real
    timer = _Timer(plan)
    grads = dict(means=torch.zeros_like(means), quats=torch.zeros_like(quats),
                 log_scales=torch.zeros_like(log_scales), opacity_logits=torch.zeros_like(opacity_logits),
                 sh=torch.zeros_like(sh))
    if n == 0 or saved.total == 0:
        if pose_grad:
            z = means.new_zeros(3)
            grads.update(rot_cw=means.new_zeros(3, 3), trans_cw=z, campos=z.clone())
        return grads
    rot, trans_cw, campos = _camera_args(K, viewmat[:3, :3], viewmat[:3, 3])
    slices = nthreads
    grad2d = wp.zeros(slices * n, dtype=K.vec10, device=dev)
    scratch = [wp.empty(T * TILE_SIZE * TILE_SIZE, dtype=K.vec8, device=dev)]  # tile-major
    w_vrgb = _wp(v_rgb.reshape(P, 3), K.vec3)
    w_valpha = _wp(v_alpha.reshape(P))
    w_vdepth = _wp(v_depth_sum.reshape(P))
    w_vattr = _wp(v_attr.reshape(plan.attr_count, P)) if plan.attr_count else wp.zeros((1, 1), dtype=real, device=dev)
    w_trans = _wp(trans.reshape(P))
    head = [saved.tile_start, saved.lists, saved.splats, W, H, plan.tiles_x]
    jobs = []
    for j in range(min(nthreads, T)):
        count = (T - j + nthreads - 1) // nthreads
        jobs.append(lambda j=j, count=count: wp.launch(
            K.composite_bwd, dim=count,
            inputs=head + [j, nthreads, saved.bg, w_trans, saved.stop, w_vrgb, w_valpha, w_vdepth, w_vattr]
            + scratch + [j * n, grad2d], device=dev))
    _run_parallel(jobs)
    timer.lap("composite_bwd")

    m_alloc = n if pose_grad else 1
    v_rot = wp.zeros(m_alloc, dtype=K.mat33, device=dev)
    v_trans = wp.zeros(m_alloc, dtype=K.vec3, device=dev)
    v_campos = wp.zeros(m_alloc, dtype=K.vec3, device=dev)
    inputs = [_wp(means, K.vec3), _wp(quats, K.vec4), _wp(log_scales, K.vec3), _wp(opacity_logits), _wp(sh),
              plan.sh_count, rot, trans_cw, campos, real(plan.fx), real(plan.fy), real(plan.cx), real(plan.cy),
              W, H, saved.radius, grad2d, slices, int(pose_grad)]
    outs = [_wp(grads["means"], K.vec3), _wp(grads["quats"], K.vec4), _wp(grads["log_scales"], K.vec3),
            _wp(grads["opacity_logits"]), _wp(grads["sh"]), v_rot, v_trans, v_campos]
    _run_parallel([
        (lambda b=b, e=e: wp.launch(K.project_bwd, dim=e - b, inputs=inputs + [b], outputs=outs, device=dev))
        for b, e in _split(n, nthreads)
    ])
    if pose_grad:
        grads["rot_cw"] = wp.to_torch(v_rot).sum(0)
        grads["trans_cw"] = wp.to_torch(v_trans).sum(0)
        grads["campos"] = wp.to_torch(v_campos).sum(0)
    timer.lap("project_bwd")
    return grads


class Rasterize(torch.autograd.Function):
    """``(means, quats, log_scales, opacity_logits, sh, viewmat, background, slot) → (rgb, alpha, depth_sum, depth,
    attribution)`` through the Warp kernels, with the hand-written backward. ``viewmat`` is the [4, 4]
    camera_from_world tensor; its gradient (when it requires grad) includes the SH view-direction term through
    the camera centre −Rᵀt. ``depth = depth_sum / max(alpha, 1e-10)`` is computed in the compositing kernel
    (no extra torch pass on the hot path) and differentiated here."""

    @staticmethod
    def forward(ctx, plan, means, quats, log_scales, opacity_logits, sh, viewmat, background, slot):
        vm = viewmat.detach().to("cpu", torch.float64).numpy()
        outputs, saved = rasterize_forward(plan, means.detach(), quats.detach(), log_scales.detach(),
                                           opacity_logits.detach(), sh.detach(), vm, background.detach(), slot)
        ctx.plan, ctx.saved, ctx.vm = plan, saved, vm
        plan.saved = saved  # for RenderOutput.stats
        saved.plan = plan
        ctx.save_for_backward(means, quats, log_scales, opacity_logits, sh, viewmat, outputs["trans"],
                              outputs["depth_sum"])
        return outputs["rgb"], outputs["alpha"], outputs["depth_sum"], outputs["depth"], outputs["attribution"]

    @staticmethod
    def backward(ctx, v_rgb, v_alpha, v_depth_sum, v_depth, v_attr):
        means, quats, log_scales, opacity_logits, sh, viewmat, trans, depth_sum = ctx.saved_tensors
        plan = ctx.plan
        H, W = plan.height, plan.width

        def dense(g, shape):
            return torch.zeros(shape, dtype=means.dtype, device=means.device) if g is None else g.contiguous()

        v_rgb = dense(v_rgb, (H, W, 3))
        v_alpha = dense(v_alpha, (H, W))
        v_depth_sum = dense(v_depth_sum, (H, W))
        if v_depth is not None:  # depth = depth_sum / max(alpha, 1e-10)
            alpha = 1 - trans
            denom = alpha.clamp_min(1e-10)
            v_depth_sum = v_depth_sum + v_depth / denom
            v_alpha = v_alpha - torch.where(alpha >= 1e-10, v_depth * depth_sum / (denom * denom),
                                            torch.zeros_like(alpha))
        v_attr = dense(v_attr, (plan.attr_count, H, W)) if plan.attr_count else None
        pose_grad = bool(ctx.needs_input_grad[6])
        g = rasterize_backward(plan, ctx.saved, trans, means.detach(), quats.detach(), log_scales.detach(),
                               opacity_logits.detach(), sh.detach(), ctx.vm, v_rgb, v_alpha, v_depth_sum, v_attr,
                               pose_grad)
        v_viewmat = None
        if pose_grad:
            vm = viewmat.detach()
            R, t = vm[:3, :3], vm[:3, 3]
            v_c = g["campos"].to(vm.dtype)
            v_viewmat = torch.zeros_like(vm)
            # campos = −Rᵀ t
            v_viewmat[:3, :3] = g["rot_cw"].to(vm.dtype) - torch.outer(t, v_c)
            v_viewmat[:3, 3] = g["trans_cw"].to(vm.dtype) - R @ v_c
        v_bg = None
        if ctx.needs_input_grad[7]:
            v_bg = (trans[..., None] * v_rgb).sum((0, 1))
        return None, g["means"], g["quats"], g["log_scales"], g["opacity_logits"], g["sh"], v_viewmat, v_bg, None


def plain_composite_forward(plan: RasterPlan, saved: SimpleNamespace, dtype=torch.float32):
    """Benchmark baseline: composite an already binned frame with the plain per-tile kernel (rgb only)."""
    K = _kernels_for(dtype)
    H, W = plan.height, plan.width
    P = H * W
    T = plan.tile_count
    nthreads = plan.launch_threads
    rgb = wp.empty(P, dtype=K.vec3, device=plan.device)
    trans = wp.empty(P, dtype=K.real, device=plan.device)
    lists = saved.lists
    if saved.binning == "scatter" and saved.total:  # lists hold depth ranks there: map back to Gaussian ids
        ids = wp.to_torch(saved.order)[: saved.n].long()[wp.to_torch(saved.lists)[: saved.total].long()]
        lists = wp.from_torch(ids.to(torch.int32).contiguous())
    head = [saved.tile_start, lists, saved.mean2d, saved.conic, saved.opacity, saved.color, saved.radius,
            W, H, plan.tiles_x]
    jobs = []
    for j in range(min(nthreads, T)):
        count = (T - j + nthreads - 1) // nthreads
        jobs.append(lambda j=j, count=count: wp.launch(K.composite_plain, dim=count,
                                                       inputs=head + [j, nthreads, rgb, trans], device=plan.device))
    _run_parallel(jobs)
    return rgb, trans
