"""Stage 4 of the tile rasterizer: the hand-written backward. ``composite_bwd`` walks each tile's list back to
front over the forward's spans and α values; ``project_bwd`` chains the 2D gradients through the projection
and the SH per Gaussian."""

from types import SimpleNamespace

import warp as wp

from .raster_common import TILE_SIZE, common, stage_module  # noqa: F401

__all__ = ["build"]


def build(real) -> SimpleNamespace:
    """This stage's kernels for scalar type ``real`` (see :func:`kernels.raster.get_kernels`)."""
    C = common(real)
    module = stage_module("backward", real)
    real = C.real
    vec3 = C.vec3
    vec4 = C.vec4
    vec8 = C.vec8
    vec10 = C.vec10
    mat33 = C.mat33
    vec16i = C.vec16i
    Splat = C.Splat
    c_half = C.c_half
    c_alpha_max = C.c_alpha_max
    c_eps2d = C.c_eps2d
    c_row_margin = C.c_row_margin
    sh_basis = C.sh_basis
    sh_color_raw = C.sh_color_raw
    quat_to_rotation = C.quat_to_rotation
    span_coefs = C.span_coefs
    row_span = C.row_span
    row_start = C.row_start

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


    return SimpleNamespace(composite_bwd=composite_bwd, project_bwd=project_bwd)
