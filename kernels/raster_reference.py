"""Dense pure-torch twin of the tile rasterizer (:mod:`kernels.raster`), differentiable by autograd.

Every Gaussian is evaluated against every pixel, sorted by camera depth (stable), with exactly the kernel's
conventions: pixel centres at ``+0.5``, 2D covariance ``+0.3``, gsplat's FOV-clamped EWA Jacobian, box
``|d| ≤ r`` with ``r = min(3, sqrt(2 ln 255o))·sqrt(λ_max)``, ``α = min(0.99, o·exp(power))``, skip ``α < 1/255``,
stop before the blend that would bring ``T ≤ 1e-4``, SH degree 0–3 (+0.5, clamp at 0), near/far culling.
Memory is O(N·H·W): meant for tests on small images (e.g. 2000 Gaussians at 64×48).
"""

from __future__ import annotations

import torch

__all__ = ["project_reference", "sh_reference", "composite_reference", "render_reference", "quat_to_rotation"]

# The 3DGS / gsplat numbers, stated here on their own (not imported from the kernel): the tests compare the
# kernel with this twin, so a changed constant on either side fails them.
ALPHA_MIN = 1.0 / 255.0  # skip α below this
ALPHA_MAX = 0.99  # clamp α
T_MIN = 1e-4  # a blend that would bring T to this or below is not done; the pixel stops
COV2D_EPS = 0.3  # added to the 2D covariance diagonal (pixels²)
SIGMA_EXTENT = 3.0  # box half-size in standard deviations

_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
       1.445305721320277, -0.5900435899266435)


def quat_to_rotation(q: torch.Tensor) -> torch.Tensor:
    """Unit (w, x, y, z) quaternions [..., 4] → rotation matrices [..., 3, 3]."""
    w, x, y, z = q.unbind(-1)
    rows = [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]
    return torch.stack(rows, -1).reshape(*q.shape[:-1], 3, 3)


def sh_reference(
    sh: torch.Tensor,  # [N, K, 3]
    dirs: torch.Tensor,  # [N, 3] unit view directions (camera centre → Gaussian)
    sh_count: int,  # coefficients used, (degree + 1)²
) -> torch.Tensor:
    """Colour [N, 3] = Σ_k sh_k Y_k(d) + 0.5, clamped at 0 (3DGS basis and constants)."""
    x, y, z = dirs.unbind(-1)
    basis = [torch.full_like(x, 0.28209479177387814)]
    if sh_count > 1:
        basis += [-_C1 * y, _C1 * z, -_C1 * x]
    if sh_count > 4:
        xx, yy, zz = x * x, y * y, z * z
        basis += [_C2[0] * x * y, _C2[1] * y * z, _C2[2] * (2 * zz - xx - yy), _C2[3] * x * z, _C2[4] * (xx - yy)]
    if sh_count > 9:
        basis += [_C3[0] * y * (3 * xx - yy), _C3[1] * x * y * z, _C3[2] * y * (4 * zz - xx - yy),
                  _C3[3] * z * (2 * zz - 3 * xx - 3 * yy), _C3[4] * x * (4 * zz - xx - yy),
                  _C3[5] * z * (xx - yy), _C3[6] * x * (xx - 3 * yy)]
    basis = torch.stack(basis[:sh_count], -1)  # [N, K]
    raw = (basis[..., None] * sh[:, :sh_count, :]).sum(1) + 0.5
    return torch.clamp_min(raw, 0.0)


def project_reference(
    means: torch.Tensor,  # [N, 3]
    quats: torch.Tensor,  # [N, 4] (w, x, y, z)
    log_scales: torch.Tensor,  # [N, 3]
    opacity_logits: torch.Tensor,  # [N]
    viewmat: torch.Tensor,  # [4, 4] camera_from_world
    fx: float, fy: float, cx: float, cy: float, width: int, height: int, near: float, far: float,
):
    """Projection stage. Returns dict: mean2d [N, 2], conic [N, 3] (a, b, c), opacity [N], depth [N],
    radius [N] (0 = culled, no gradient), visible [N] bool."""
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    pc = means @ R.T + t
    x, y, z = pc.unbind(-1)
    in_range = (z >= near) & (z <= far)
    zs = torch.where(in_range, z, torch.ones_like(z))  # keep culled rows finite
    rg = quat_to_rotation(quats / quats.norm(dim=-1, keepdim=True))
    mm = rg * torch.exp(log_scales)[:, None, :]
    cov_c = R @ (mm @ mm.transpose(1, 2)) @ R.T
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    lim_x_pos, lim_x_neg = (width - cx) / fx + 0.3 * tan_x, cx / fx + 0.3 * tan_x
    lim_y_pos, lim_y_neg = (height - cy) / fy + 0.3 * tan_y, cy / fy + 0.3 * tan_y
    rz = 1.0 / zs
    tx = zs * torch.clamp(x * rz, -lim_x_neg, lim_x_pos)
    ty = zs * torch.clamp(y * rz, -lim_y_neg, lim_y_pos)
    zero = torch.zeros_like(zs)
    j0 = torch.stack([fx * rz, zero, -fx * tx * rz * rz], -1)
    j1 = torch.stack([zero, fy * rz, -fy * ty * rz * rz], -1)
    a = (j0 * (cov_c @ j0[..., None])[..., 0]).sum(-1) + COV2D_EPS
    b = (j0 * (cov_c @ j1[..., None])[..., 0]).sum(-1)
    c = (j1 * (cov_c @ j1[..., None])[..., 0]).sum(-1) + COV2D_EPS
    det = a * c - b * b
    opacity = torch.sigmoid(opacity_logits)
    u = fx * x * rz + cx
    v = fy * y * rz + cy
    with torch.no_grad():
        half_tr = 0.5 * (a + c)
        lam = half_tr + torch.sqrt(torch.clamp_min(half_tr * half_tr - det, 0.01))
        ext = torch.clamp(torch.sqrt(torch.clamp_min(2.0 * torch.log(255.0 * opacity), 0.0)), max=SIGMA_EXTENT)
        radius = ext * torch.sqrt(lam)
        visible = in_range & (det > 0) & torch.isfinite(det) & (opacity >= ALPHA_MIN)
        visible &= torch.isfinite(u) & torch.isfinite(v) & torch.isfinite(radius)
        # box must reach a pixel centre of the image
        visible &= (u + radius - 0.5 >= 0) & (u - radius - 0.5 <= width - 1)
        visible &= (v + radius - 0.5 >= 0) & (v - radius - 0.5 <= height - 1)
        radius = torch.where(visible, radius, torch.zeros_like(radius))
    dets = torch.where(visible, det, torch.ones_like(det))
    conic = torch.stack([c / dets, -b / dets, a / dets], -1)
    return dict(mean2d=torch.stack([u, v], -1), conic=conic, opacity=opacity, depth=z, radius=radius, visible=visible)


def composite_reference(
    mean2d: torch.Tensor,  # [N, 2] sorted front to back
    conic: torch.Tensor,  # [N, 3]
    opacity: torch.Tensor,  # [N]
    colors: torch.Tensor,  # [N, 3]
    depth: torch.Tensor,  # [N]
    radius: torch.Tensor,  # [N]
    slot: torch.Tensor,  # [N] long, attribution channel or −1
    width: int, height: int,
    background: torch.Tensor,  # [3]
    attr_count: int = 0,
    pixel_chunk: int | None = None,  # evaluate this many pixels at a time (bounds memory at N·chunk)
):
    """Dense front-to-back compositing. Returns rgb [H, W, 3], alpha [H, W], depth_sum [H, W],
    attribution [A, H, W], trans [H, W]."""
    dev, dt = mean2d.device, mean2d.dtype
    py, px = torch.meshgrid(torch.arange(height, device=dev, dtype=dt), torch.arange(width, device=dev, dtype=dt),
                            indexing="ij")
    px, py = px.reshape(-1), py.reshape(-1)
    n_pix = height * width
    chunk = n_pix if pixel_chunk is None else max(1, int(pixel_chunk))
    parts = [_composite_pixels(mean2d, conic, opacity, colors, depth, radius, slot, px[s:s + chunk],
                               py[s:s + chunk], background, attr_count) for s in range(0, n_pix, chunk)]
    rgb, t_final, depth_sum, attribution = (torch.cat(x, -1 if i == 3 else 0) for i, x in enumerate(zip(*parts)))
    return (rgb.reshape(height, width, 3), (1 - t_final).reshape(height, width), depth_sum.reshape(height, width),
            attribution.reshape(attr_count, height, width), t_final.reshape(height, width))


def _composite_pixels(mean2d, conic, opacity, colors, depth, radius, slot, px, py, background, attr_count):
    dev, dt = mean2d.device, mean2d.dtype
    dx = px.reshape(1, -1) + 0.5 - mean2d[:, :1]  # [N, P]
    dy = py.reshape(1, -1) + 0.5 - mean2d[:, 1:2]
    a, b, c = conic[:, :1], conic[:, 1:2], conic[:, 2:3]
    power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
    alpha = torch.clamp(opacity[:, None] * torch.exp(power), max=ALPHA_MAX)
    with torch.no_grad():
        r = radius[:, None]
        valid = (r > 0) & (dx.abs() <= r) & (dy.abs() <= r) & (alpha >= ALPHA_MIN)
        a_masked = torch.where(valid, alpha, torch.zeros_like(alpha))
        t_incl = torch.cumprod(1 - a_masked, 0)
        keep = valid & (t_incl > T_MIN)  # monotone: the first failing blend and everything behind are dropped
        del a_masked, t_incl, valid
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    one_minus = 1 - alpha
    trans_incl = torch.cumprod(one_minus, 0)
    trans_before = torch.cat([torch.ones_like(trans_incl[:1]), trans_incl[:-1]], 0)
    w = alpha * trans_before  # [N, P]
    t_final = trans_incl[-1] if len(trans_incl) else torch.ones(px.shape[0], device=dev, dtype=dt)
    rgb = w.T @ colors + t_final[:, None] * background[None, :]
    depth_sum = w.T @ depth
    attribution = torch.stack([(w * (slot == k)[:, None].to(dt)).sum(0) for k in range(attr_count)], 0) \
        if attr_count else torch.zeros((0, px.shape[0]), device=dev, dtype=dt)
    return rgb, t_final, depth_sum, attribution


def render_reference(
    means: torch.Tensor,  # [N, 3]
    quats: torch.Tensor,  # [N, 4] (w, x, y, z)
    log_scales: torch.Tensor,  # [N, 3]
    opacity_logits: torch.Tensor,  # [N]
    sh: torch.Tensor,  # [N, K, 3]
    viewmat: torch.Tensor,  # [4, 4] camera_from_world
    K: torch.Tensor,  # [3, 3] intrinsics
    width: int, height: int,
    *,
    near: float = 0.01, far: float = 1e4,
    background: torch.Tensor | None = None,  # [3]
    sh_count: int | None = None,
    slot: torch.Tensor | None = None,  # [N] attribution channel or −1
    attr_count: int = 0,
    pixel_chunk: int | None = None,
):
    """The twin of ``wamwarp.render``: returns dict rgb [H, W, 3], alpha, depth_sum, depth (= depth_sum / alpha),
    attribution [A, H, W]."""
    fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    dt = means.dtype
    dev = means.device
    bg = torch.zeros(3, dtype=dt, device=dev) if background is None else background.to(device=dev, dtype=dt)
    sh_count = sh.shape[1] if sh_count is None else sh_count
    proj = project_reference(means, quats, log_scales, opacity_logits, viewmat, fx, fy, cx, cy, width, height,
                             near, far)
    campos = -viewmat[:3, :3].T @ viewmat[:3, 3]
    d = means - campos
    dirs = d / torch.clamp_min(d.norm(dim=-1, keepdim=True), 1e-12)
    colors = sh_reference(sh, dirs, sh_count)
    slot = torch.full((means.shape[0],), -1, dtype=torch.long, device=dev) if slot is None else slot.long().to(dev)
    vis = proj["visible"]
    idx = torch.nonzero(vis)[:, 0]
    order = idx[torch.argsort(proj["depth"][idx].detach().to(torch.float32), stable=True)]
    rgb, alpha, depth_sum, attribution, _ = composite_reference(
        proj["mean2d"][order], proj["conic"][order], proj["opacity"][order], colors[order], proj["depth"][order],
        proj["radius"][order], slot[order], width, height, bg, attr_count, pixel_chunk)
    return dict(rgb=rgb, alpha=alpha, depth_sum=depth_sum, depth=depth_sum / torch.clamp_min(alpha, 1e-10),
                attribution=attribution)
