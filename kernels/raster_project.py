"""Stage 1 of the tile rasterizer: projection + SH colour, one thread per Gaussian (``project_fwd``)."""

from types import SimpleNamespace

import warp as wp

from .raster_common import DEPTH_KEY_CULLED as _DEPTH_KEY_CULLED
from .raster_common import (ALPHA_MIN, SIGMA_EXTENT, TILE_SIZE, common,  # noqa: F401
                            project8_snippet, stage_module)

__all__ = ["build", "PROJECT_FWD8_SNIPPET"]


# project_fwd for 8 Gaussians at a time on AVX2 CPUs (ROW8_COND, float32): the chain of the Warp kernel project_fwd
# above up to the 2D covariance (view direction, SH colour, camera point, Σ = M Mᵀ, Σc = R Σ Rᵀ, EWA with the FOV
# clamp, the projected mean) on 8-lane vectors of Gaussians, written operation for operation as Warp compiles the
# scalar code (see PROJECT8_HELPERS and PROJECT_BWD8_SNIPPET: no FMA contraction, wp::exp lane by lane, divisions
# stay divisions), then each Gaussian's checks, culling, box and outputs lane by lane with the scalar kernel's own
# wp:: functions in its order. So every output (and the bad-input flags) has the scalar kernel's bits
# (tests/test_raster_stages.py compares the two). Lanes past ``end`` repeat the last Gaussian and store nothing; a
# lane whose inputs are bad computes garbage in the vector part, which its scalar checks then drop. Returns 0 where
# it is not compiled in (the caller then runs project_fwd).
PROJECT_FWD8_SNIPPET = r"""
#if WW_ROW8
WW_PROJECT8_HELPERS
    f8 m[3], q[4], logit;
    for (int c = 0; c < 3; ++c) WW_GATHER(m[c], means.data[i].c[c]);
    for (int c = 0; c < 4; ++c) WW_GATHER(q[c], quats.data[i].c[c]);
    WW_GATHER(logit, opacity_logits.data[i]);
    // -- view direction (view_dir) and the SH colour (sh_color_raw)
    f8 dvec[3];
    for (int c = 0; c < 3; ++c) dvec[c] = m[c] - campos.c[c];
    const f8 len = __builtin_elementwise_sqrt(dvec[0] * dvec[0] + dvec[1] * dvec[1] + dvec[2] * dvec[2]);
    const f8 dn = wmax(len, zero + 1.0e-12f);
    const f8 x = dvec[0] / dn, y = dvec[1] / dn, zd = dvec[2] / dn;
    const bool rows16 = sh.shape[1] == 16 && sh.strides[1] == 12;
    f8 shT[48];
WW_SH_ROWS16
    // coefficient k, channel c: from the transposed rows, or gathered lane by lane
    auto coef = [&](int k, int c) {
        if (rows16) return shT[3 * k + c];
        f8 v;
        WW_GATHER(v, ((const float*)((const char*)sh.data + (long long)i * sh.strides[0]
                                     + (long long)k * sh.strides[1]))[c]);
        return v;
    };
    f8 col[3];
    const float c0 = (float)0.28209479177387814;
    for (int c = 0; c < 3; ++c) col[c] = (zero + 0.5f) + c0 * coef(0, c);
    if (sh_count > 1) {
        const float c1 = (float)0.4886025119029199;
        const f8 b1 = c1 * y, b2 = c1 * zd, b3 = c1 * x;
        for (int c = 0; c < 3; ++c) col[c] = ((col[c] - b1 * coef(1, c)) + b2 * coef(2, c)) - b3 * coef(3, c);
    }
    if (sh_count > 4) {
        const f8 xx = x * x, yy = y * y, zz = zd * zd;
        f8 bk[12];
        bk[0] = (float)1.0925484305920792 * x * y;
        bk[1] = (float)-1.0925484305920792 * y * zd;
        bk[2] = (float)0.31539156525252005 * (2.0f * zz - xx - yy);
        bk[3] = (float)-1.0925484305920792 * x * zd;
        bk[4] = (float)0.5462742152960396 * (xx - yy);
        int top = 9;
        if (sh_count > 9) {
            top = 16;
            bk[5] = (float)-0.5900435899266435 * y * (3.0f * xx - yy);
            bk[6] = (float)2.890611442640554 * x * y * zd;
            bk[7] = (float)-0.4570457994644658 * y * (4.0f * zz - xx - yy);
            bk[8] = (float)0.3731763325901154 * zd * (2.0f * zz - 3.0f * xx - 3.0f * yy);
            bk[9] = (float)-0.4570457994644658 * x * (4.0f * zz - xx - yy);
            bk[10] = (float)1.445305721320277 * zd * (xx - yy);
            bk[11] = (float)-0.5900435899266435 * x * (xx - 3.0f * yy);
        }
        for (int k = 4; k < top; ++k)
            for (int c = 0; c < 3; ++c) col[c] = col[c] + bk[k - 4] * coef(k, c);
    }
    // -- camera point, Σ = M Mᵀ, Σc = R Σ Rᵀ, ewa_project (a, b, c) and det (PROJECT8_PROJECTION)
WW_PROJECTION
    // -- opacity, extent, box and tile rectangle (the scalar kernel's expressions; garbage in lanes it drops)
    f8 e_neg;
    WW_GATHER(e_neg, wp::exp(-opacity_logits.data[i]));
    const f8 o = one / (one + e_neg);
    const f8 u = fx * pc[0] * rz + cx;
    const f8 v = fy * pc[1] * rz + cy;
    const f8 half_tr = 0.5f * (a + c);
    const f8 lam = half_tr + __builtin_elementwise_sqrt(wmax(zero + 0.01f, half_tr * half_tr - det));
    f8 lg;  // 2 ln(255 o) is τ; the scalar kernel takes the same logarithm twice
    {
        const f8 o255 = 255.0f * o;
        float ob[8];
        *(f8u*)ob = o255;
        for (int l = 0; l < 8; ++l) buf[l] = wp::log(ob[l]);
        lg = *(const f8u*)buf;
    }
    const f8 ext = wmin(zero + (float)WW_EXTENT, __builtin_elementwise_sqrt(wmax(zero, 2.0f * lg)));
    const f8 r = ext * __builtin_elementwise_sqrt(lam);
    const f8 tau = 2.0f * lg;
    const f8 rx = wmin(r, __builtin_elementwise_sqrt(tau * a) + 0.01f);
    const f8 ry = wmin(r, __builtin_elementwise_sqrt(tau * c) + 0.01f);
    const float ts = (float)WW_TILE;
    const f8 txs = zero + (float)tiles_x, tys = zero + (float)tiles_y;
    auto clampf = [&](f8 x, f8 hi) { return wmin(wmax(zero, x), hi); };  // wp::clamp(x, 0, hi)
    const i8 x0 = __builtin_convertvector(clampf(__builtin_elementwise_floor((u - rx - 0.5f) / ts), txs), i8);
    const i8 x1 = __builtin_convertvector(clampf(__builtin_elementwise_floor((u + rx - 0.5f) / ts) + one, txs), i8);
    const i8 y0 = __builtin_convertvector(clampf(__builtin_elementwise_floor((v - ry - 0.5f) / ts), tys), i8);
    const i8 y1 = __builtin_convertvector(clampf(__builtin_elementwise_floor((v + ry - 0.5f) / ts) + one, tys), i8);
    const f8 cn0 = c / det, cn1 = -b / det, cn2 = a / det;
    const f8 y_ext = __builtin_elementwise_sqrt(wmax(tau, zero) * cn0 / (cn0 * cn2 - cn1 * cn1));
    f8 colc[3];
    for (int k = 0; k < 3; ++k) colc[k] = wmax(col[k], zero);
    float L[20][8];
    const f8 outs[16] = {col[0], col[1], col[2], z, det, o, u, v, r, tau, cn0, cn1, cn2, y_ext, qn2, colc[0]};
    for (int j = 0; j < 16; ++j) *(f8u*)L[j] = outs[j];
    *(f8u*)L[16] = colc[1]; *(f8u*)L[17] = colc[2];
    typedef int i8u __attribute__((vector_size(32), aligned(4)));
    int I[4][8];
    *(i8u*)I[0] = x0; *(i8u*)I[1] = y0; *(i8u*)I[2] = x1; *(i8u*)I[3] = y1;

    // -- lane by lane: the scalar kernel's checks and stores, in its order
    const float c_alpha_min = (float)WW_ALPHA_MIN;
    for (int l = 0; l < cnt; ++l) {
        const int i = idx[l];
        const int key_at = i >= key_split ? i + key_split : i;
        tile_count.data[i] = 0;
        radius.data[i] = 0.0f;
        rect.data[i] = wp::vec_t<4, wp::int32>(0, 0, 0, 0);
        depth_key.data[key_at] = (float)WW_KEY_CULLED;
        order.data[key_at] = i;
        auto& sp = splat_g.data[i];
        __builtin_memset(&sp, 0, sizeof(sp));
        sp.gid = i;
        if (!(wp::isfinite(means.data[i]) && wp::isfinite(quats.data[i]) && wp::isfinite(log_scales.data[i])
              && wp::isfinite(opacity_logits.data[i]))) {
            bad.data[0] = i + 1;
            continue;
        }
        if (L[14][l] == 0.0f) {
            bad.data[1] = i + 1;
            continue;
        }
        if (!(wp::isfinite(L[0][l]) && wp::isfinite(L[1][l]) && wp::isfinite(L[2][l]))) {
            bad.data[0] = i + 1;
            continue;
        }
        const wp::vec_t<3, float> col_c(L[15][l], L[16][l], L[17][l]);
        color.data[i] = col_c;
        const float zl = L[3][l], detl = L[4][l], ol = L[5][l], ul = L[6][l], vl = L[7][l], rl = L[8][l];
        if (zl < near || zl > far) continue;
        if (!(detl > 0.0f) || !wp::isfinite(detl)) continue;
        if (ol < c_alpha_min) continue;
        if (!(wp::isfinite(ul) && wp::isfinite(vl) && wp::isfinite(rl))) continue;
        const int X0 = I[0][l], Y0 = I[1][l], X1 = I[2][l], Y1 = I[3][l];
        if (X1 <= X0 || Y1 <= Y0) continue;
        const wp::vec_t<3, float> cn(L[10][l], L[11][l], L[12][l]);
        mean2d.data[i] = wp::vec_t<2, float>(ul, vl);
        conic.data[i] = cn;
        opacity.data[i] = ol;
        depth.data[i] = zl;
        radius.data[i] = rl;
        rect.data[i] = wp::vec_t<4, wp::int32>(X0, Y0, X1, Y1);
        tile_count.data[i] = (X1 - X0) * (Y1 - Y0);
        depth_key.data[key_at] = zl;
        depth_key_q.data[i] = wp::int64(wp::float64(zl) * far_key_scale);
        sp.radius = rl;
        sp.uv = wp::vec_t<2, float>(ul, vl);
        sp.conic = cn;
        sp.opacity = ol;
        sp.tau = L[9][l];
        sp.y_extent = L[13][l];
        sp.color = col_c;
        sp.depth = zl;
        sp.slot = slot.data[i];
    }
#undef WW_GATHER
#undef WW_SCATTER
    return 1;
#else
    return 0;
#endif
"""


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


    project_fwd8 = None
    if real == wp.float32:
        snippet = (project8_snippet(PROJECT_FWD8_SNIPPET).replace("WW_ALPHA_MIN", repr(float(ALPHA_MIN)))
                   .replace("WW_EXTENT", repr(float(SIGMA_EXTENT))).replace("WW_TILE", str(TILE_SIZE))
                   .replace("WW_KEY_CULLED", repr(float(_DEPTH_KEY_CULLED))))

        @wp.func_native(snippet)
        def project_fwd8_block(
            means: wp.array(dtype=vec3), quats: wp.array(dtype=vec4), log_scales: wp.array(dtype=vec3),
            opacity_logits: wp.array(dtype=real), sh: wp.array2d(dtype=vec3), sh_count: int, rot_cw: mat33,
            trans_cw: vec3, campos: vec3, fx: real, fy: real, cx: real, cy: real, width: int, height: int,
            near: real, far: real, tiles_x: int, tiles_y: int, far_key_scale: wp.float64, i0: int, end: int,
            key_split: int, slot: wp.array(dtype=wp.int32), mean2d: wp.array(dtype=vec2), conic: wp.array(dtype=vec3),
            opacity: wp.array(dtype=real), color: wp.array(dtype=vec3), depth: wp.array(dtype=real),
            radius: wp.array(dtype=real), rect: wp.array(dtype=wp.vec4i), tile_count: wp.array(dtype=wp.int32),
            depth_key: wp.array(dtype=wp.float32), order: wp.array(dtype=wp.int32),
            depth_key_q: wp.array(dtype=wp.int64), bad: wp.array(dtype=wp.int32), splat_g: wp.array(dtype=Splat),
        ) -> int:
            """project_fwd of Gaussians i0 … min(i0 + 8, end) − 1 (see PROJECT_FWD8_SNIPPET). Returns 1, or 0 where
            the AVX2 body is not compiled in (nothing written)."""
            ...

        @wp.kernel(module=module)
        def project_fwd8(
            means: wp.array(dtype=vec3), quats: wp.array(dtype=vec4), log_scales: wp.array(dtype=vec3),
            opacity_logits: wp.array(dtype=real), sh: wp.array2d(dtype=vec3), sh_count: int, rot_cw: mat33,
            trans_cw: vec3, campos: vec3, fx: real, fy: real, cx: real, cy: real, width: int, height: int,
            near: real, far: real, tiles_x: int, tiles_y: int, far_key_scale: wp.float64, begin: int, end: int,
            key_split: int, slot: wp.array(dtype=wp.int32), mean2d: wp.array(dtype=vec2), conic: wp.array(dtype=vec3),
            opacity: wp.array(dtype=real), color: wp.array(dtype=vec3), depth: wp.array(dtype=real),
            radius: wp.array(dtype=real), rect: wp.array(dtype=wp.vec4i), tile_count: wp.array(dtype=wp.int32),
            depth_key: wp.array(dtype=wp.float32), order: wp.array(dtype=wp.int32),
            depth_key_q: wp.array(dtype=wp.int64), bad: wp.array(dtype=wp.int32), splat_g: wp.array(dtype=Splat),
            done: wp.array(dtype=wp.int32),
        ):
            """dim ⌈(end − begin)/8⌉: project_fwd of Gaussians [begin, end), 8 per thread (AVX2 CPUs); the
            arguments are project_fwd's with ``end`` after ``begin``; done[0] = 1 when the 8-lane body ran (0: not
            compiled in here, run project_fwd instead)."""
            t = wp.tid()
            ran = project_fwd8_block(means, quats, log_scales, opacity_logits, sh, sh_count, rot_cw, trans_cw, campos,
                                     fx, fy, cx, cy, width, height, near, far, tiles_x, tiles_y, far_key_scale,
                                     begin + 8 * t, end, key_split, slot, mean2d, conic, opacity, color, depth,
                                     radius, rect, tile_count, depth_key, order, depth_key_q, bad, splat_g)
            if t == 0:
                done[0] = ran

    return SimpleNamespace(project_fwd=project_fwd, project_fwd8=project_fwd8)
