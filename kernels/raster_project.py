"""Stage 1 of the tile rasterizer: projection + SH colour, one thread per Gaussian (``project_fwd``)."""

from types import SimpleNamespace

import warp as wp

from .raster_common import DEPTH_KEY_CULLED as _DEPTH_KEY_CULLED
from .raster_common import TILE_SIZE, common, stage_module  # noqa: F401

__all__ = ["build"]


def build(real) -> SimpleNamespace:
    """This stage's kernels for scalar type ``real`` (see :func:`kernels.raster.get_kernels`)."""
    C = common(real)
    module = stage_module("project", real)
    real = C.real
    vec2 = C.vec2
    vec3 = C.vec3
    vec4 = C.vec4
    mat33 = C.mat33
    c_half = C.c_half
    c_alpha_min = C.c_alpha_min
    c_extent = C.c_extent
    sh_color_raw = C.sh_color_raw
    covariance_world = C.covariance_world
    ewa_project = C.ewa_project
    view_dir = C.view_dir
    Splat = C.Splat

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
        key_split: int,  # m: the sort runs are Gaussians [0, m) and [m, N) (m = N: one run)
        slot: wp.array(dtype=wp.int32),  # [N] attribution channel or −1
        mean2d: wp.array(dtype=vec2),  # [N] out: pixel coordinates
        conic: wp.array(dtype=vec3),  # [N] out: inverse 2D covariance (a, b, c)
        opacity: wp.array(dtype=real),  # [N] out
        color: wp.array(dtype=vec3),  # [N] out: clamped SH colour
        depth: wp.array(dtype=real),  # [N] out: camera z
        radius: wp.array(dtype=real),  # [N] out: box half-size in pixels, 0 = culled
        rect: wp.array(dtype=wp.vec4i),  # [N] out: tile rectangle (x0, y0, x1, y1), exclusive ends
        tile_count: wp.array(dtype=wp.int32),  # [N] out: tiles in the rectangle
        depth_key: wp.array(dtype=wp.float32),  # [2N] out: sort keys, Gaussian i at i, or at i + m for i ≥ m:
        # run [0, m) sorts in place in [0, 2m) and run [m, N) in [2m, 2N) (radix scratch in each second half)
        order: wp.array(dtype=wp.int32),  # [2N] out: Gaussian ids (sort values), laid out as depth_key
        depth_key_q: wp.array(dtype=wp.int64),  # [N] out: quantised depth for radix keys
        bad: wp.array(dtype=wp.int32),  # [2] out: 1 + index of a non-finite input / zero quaternion
        splat_g: wp.array(dtype=Splat),  # [N] out: the packed Splat by Gaussian index (pack_splats gathers it in
        # depth order: one 64-byte struct per Gaussian instead of eight arrays)
    ):
        i = wp.tid() + begin
        key_at = i
        if i >= key_split:
            key_at = i + key_split
        tile_count[i] = 0
        radius[i] = real(0.0)
        rect[i] = wp.vec4i(0, 0, 0, 0)
        depth_key[key_at] = wp.float32(_DEPTH_KEY_CULLED)
        order[key_at] = i
        culled = Splat()
        culled.gid = i
        splat_g[i] = culled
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
        col_c = vec3(wp.max(col[0], real(0.0)), wp.max(col[1], real(0.0)), wp.max(col[2], real(0.0)))
        color[i] = col_c

        pc = rot_cw * m + trans_cw
        z = pc[2]
        if z < near or z > far:
            return
        _rg, _sc, _mm, cov_w = covariance_world(q / wp.sqrt(qn2), ls)
        cov_c = rot_cw * cov_w * wp.transpose(rot_cw)
        a, b, c, _j0, _j1, _x_free, _y_free, _tx, _ty = ewa_project(pc, cov_c, fx, fy, cx, cy, width, height)
        rz = real(1.0) / z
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
        cn = vec3(c / det, -b / det, a / det)
        mean2d[i] = vec2(u, v)
        conic[i] = cn
        opacity[i] = o
        depth[i] = z
        radius[i] = r
        rect[i] = wp.vec4i(x0, y0, x1, y1)
        tile_count[i] = (x1 - x0) * (y1 - y0)
        depth_key[key_at] = wp.float32(z)
        depth_key_q[i] = wp.int64(wp.float64(z) * far_key_scale)
        sp = Splat()
        sp.gid = i
        sp.radius = r
        sp.uv = vec2(u, v)
        sp.conic = cn
        sp.opacity = o
        sp.tau = tau
        # the ellipse q ≤ τ has half-height sqrt(τ Σyy), Σyy = a / det(conic)
        sp.y_extent = wp.sqrt(wp.max(tau, real(0.0)) * cn[0] / (cn[0] * cn[2] - cn[1] * cn[1]))
        sp.color = col_c
        sp.depth = z
        sp.slot = slot[i]
        splat_g[i] = sp


    return SimpleNamespace(project_fwd=project_fwd)
