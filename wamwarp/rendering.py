"""``wamwarp.render`` (defined here, in ``wamwarp.rendering``): the differentiable tile rasterizer (Warp kernels in :mod:`kernels.raster`).

Conventions are those of 3DGS / gsplat (see :mod:`kernels.raster` for the exact rules): pixel ``(px, py)`` is
evaluated at its centre ``(px + 0.5, py + 0.5)``, 16×16 tiles, 2D covariance + 0.3, 3σ box,
``α = min(0.99, o·exp(power))``, skip ``α < 1/255``, stop at ``T ≤ 1e-4``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
import torch
import warp as wp

from . import _warp
from .camera import Camera

__all__ = ["render", "render_warp", "RenderOutput"]

_REQUIRED = ("means", "rotations", "log_scales", "opacity_logits", "sh")


@dataclass
class RenderOutput:
    """Images of one render, torch tensors on the Gaussians' device.

    Attributes:
        rgb: ``[H, W, 3]`` colour composited over the background.
        alpha: ``[H, W]`` accumulated opacity ``1 − T``.
        depth: ``[H, W]`` expected camera depth (metres) **normalised by alpha**:
            ``Σ wᵢ zᵢ / max(alpha, 1e-10)`` (0 where nothing was hit); ``zᵢ`` is the camera z of Gaussian i's centre.
        depth_sum: ``[H, W]`` the unnormalised ``Σ wᵢ zᵢ`` (what a loss on "depth × alpha" wants).
        attribution: ``[len(attribution_ids), H, W]`` alpha contributed by each listed object id,
            ``Σ_{i ∈ object} wᵢ`` (alpha units, so each lies in [0, alpha]; divide by ``alpha`` for a fraction),
            or ``None`` when not asked for.
        stats: dict with ``alpha_evaluations`` (pixel–Gaussian pairs whose α was evaluated and blended or
            that stopped the pixel), ``entries_walked`` (tile-list entries visited before the tiles saturated),
            ``intersections`` (tile–Gaussian pairs), ``visible`` (Gaussians not culled).
    """

    rgb: torch.Tensor
    alpha: torch.Tensor
    depth: torch.Tensor
    depth_sum: torch.Tensor
    attribution: torch.Tensor | None
    _saved: object = field(default=None, repr=False)

    @property
    def stats(self) -> dict:
        s = self._saved
        if s is None or s.n == 0:
            return dict(alpha_evaluations=0, entries_walked=0, intersections=0, visible=0)
        counts = s.tile_stats.numpy().reshape(-1, 2).astype(np.int64).sum(0)
        return dict(alpha_evaluations=int(counts[0]), entries_walked=int(counts[1]), intersections=int(s.total),
                    visible=int((s.radius.numpy()[: s.n] > 0).sum()))


def _gaussian_tensors(gaussians) -> dict[str, torch.Tensor]:
    from .gaussians import GaussianState

    if isinstance(gaussians, GaussianState):
        return gaussians.torch()  # zero-copy views
    if isinstance(gaussians, Mapping):
        missing = [k for k in _REQUIRED if k not in gaussians]
        if missing:
            raise ValueError(f"gaussians: missing fields {missing} (need {list(_REQUIRED)}, optional object_id)")
        return dict(gaussians)
    raise TypeError(f"gaussians: expected a GaussianState or a mapping of torch tensors, "
                    f"got {type(gaussians).__name__}")


def _check_tensor(name: str, x, shape_tail: tuple, n: int | None, dtype=None) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch tensor, got {type(x).__name__}")
    if x.dim() != 1 + len(shape_tail) or tuple(x.shape[1:]) != shape_tail or (n is not None and x.shape[0] != n):
        want = "[" + ", ".join([str(n) if n is not None else "N", *map(str, shape_tail)]) + "]"
        raise ValueError(f"{name}: expected shape {want}, got {list(x.shape)}")
    if dtype is not None and x.dtype != dtype:
        raise TypeError(f"{name}: dtype {x.dtype} differs from means' {dtype}")
    return x


def _camera_fields(camera):
    if not isinstance(camera, Camera):
        raise TypeError(f"camera: expected a wamwarp.Camera, got {type(camera).__name__}")
    # Camera validates itself; repeat the checks that matter here so a hand-made object fails clearly too.
    if not (camera.fx > 0 and camera.fy > 0) or not np.isfinite([camera.fx, camera.fy, camera.cx, camera.cy]).all():
        raise ValueError(f"camera: focal lengths must be positive and finite, got fx={camera.fx}, fy={camera.fy}")
    if camera.width <= 0 or camera.height <= 0:
        raise ValueError(f"camera: image size must be positive, got {camera.width}×{camera.height}")
    return camera


_NO_SLOTS: dict = {}


def _no_slots(n: int, device) -> torch.Tensor:
    """A cached read-only [n] int32 tensor of −1 (no attribution), so the common call allocates nothing for it."""
    key = (str(device),)
    cached = _NO_SLOTS.get(key)
    if cached is None or cached.shape[0] < n:
        cached = torch.full((max(n, 1024),), -1, dtype=torch.int32, device=device)
        _NO_SLOTS[key] = cached
    return cached[:n]


def render(
    gaussians,
    camera: Camera,
    *,
    background=None,
    sh_degree: int | None = None,
    attribution_ids: Sequence[int] | torch.Tensor | None = None,
    world_from_cam: torch.Tensor | None = None,
    threads: int = 2,
    device=None,
    binning: str | None = None,
    timings: dict | None = None,
    backward: bool | None = None,
) -> RenderOutput:
    """Render Gaussians with the Warp tile rasterizer.

    Args:
        gaussians: a :class:`~wamwarp.gaussians.GaussianState` or a mapping of torch tensors ``means [N, 3]``,
            ``rotations [N, 4]`` (w, x, y, z, any non-zero norm), ``log_scales [N, 3]``, ``opacity_logits [N]``,
            ``sh [N, K, 3]`` (K = (degree+1)², channel-last), optional ``object_id [N]`` int. float32 renders;
            float64 runs the same kernels in double precision (used by finite-difference tests). Tensors that
            require grad get gradients through the hand-written backward kernels.
        camera: pinhole :class:`~wamwarp.camera.Camera` (size, intrinsics, near/far, pose).
        background: ``[3]`` colour behind everything (default black); a tensor requiring grad gets a gradient.
        sh_degree: SH degree to evaluate (≤ the data's; default: all coefficients given).
        attribution_ids: object ids whose alpha share to render (needs ``object_id``); ids must be unique.
        world_from_cam: optional ``[4, 4]`` torch pose overriding ``camera.world_from_cam``; when it requires
            grad, the camera pose gets a gradient (pose refinement: e.g. ``world_from_cam = pose @ se3_exp(δ)``
            with a 6-vector δ built by :func:`wamwarp.se3.se3_exp`).
        threads: CPU launch threads (tiles are split between them; ignored on CUDA).
        device: Warp device for the kernels (default: that of the tensors); tensors elsewhere are moved there
            (differentiably) and the outputs live there.
        binning: ``"scatter"`` (depth sort + stable scatter, CPU default) or ``"radix"`` (tile|depth radix sort,
            CUDA default).
        timings: if a dict, per-stage wall times in seconds are accumulated into it.
        backward: whether a backward may follow (default: grad mode is on and an input requires grad). False
            skips what only the backward reads (the forward's per-entry row blend masks); a backward run anyway
            still gives the same gradients, more slowly.

    Returns:
        :class:`RenderOutput`.

    Raises:
        ValueError / TypeError naming the argument: wrong shapes, NaN/inf in the Gaussians or the pose, a
        zero quaternion, a camera with non-positive focal length or size, unknown ``attribution_ids`` usage.
    """
    from kernels.raster import RasterPlan, Rasterize

    camera = _camera_fields(camera)
    g = _gaussian_tensors(gaussians)
    means = g["means"]
    _check_tensor("means", means, (3,), None)
    n = means.shape[0]
    dtype = means.dtype
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(f"means: float32 or float64 required, got {dtype}")
    quats = _check_tensor("rotations", g["rotations"], (4,), n, dtype)
    log_scales = _check_tensor("log_scales", g["log_scales"], (3,), n, dtype)
    opacity_logits = _check_tensor("opacity_logits", g["opacity_logits"], (), n, dtype)
    sh = g["sh"]
    if not isinstance(sh, torch.Tensor) or sh.dim() != 3 or sh.shape[0] != n or sh.shape[2] != 3 \
            or sh.shape[1] not in (1, 4, 9, 16):
        raise ValueError(f"sh: expected shape [{n}, K, 3] with K in (1, 4, 9, 16), got "
                         f"{list(sh.shape) if isinstance(sh, torch.Tensor) else type(sh).__name__}")
    if sh.dtype != dtype:
        raise TypeError(f"sh: dtype {sh.dtype} differs from means' {dtype}")
    k_avail = sh.shape[1]
    if sh_degree is None:
        sh_count = k_avail
    else:
        if sh_degree not in (0, 1, 2, 3):
            raise ValueError(f"sh_degree: must be 0..3, got {sh_degree}")
        sh_count = (sh_degree + 1) ** 2
        if sh_count > k_avail:
            raise ValueError(f"sh_degree: {sh_degree} needs {sh_count} coefficients, sh has {k_avail}")
    tdev = means.device
    for name, x in (("rotations", quats), ("log_scales", log_scales), ("opacity_logits", opacity_logits), ("sh", sh)):
        if x.device != tdev:
            raise ValueError(f"{name}: on {x.device}, means on {tdev}")

    try:
        wdev = _warp.resolve_device(device) if device is not None else _warp.device_of(means)
    except Exception as exc:
        raise ValueError(f"device: cannot use {device!r} ({exc})") from None
    if wp.device_from_torch(tdev) != wdev:  # render elsewhere: move the tensors (differentiably)
        tdev = wp.device_to_torch(wdev)
        means, quats, log_scales, opacity_logits, sh = (x.to(tdev) for x in
                                                        (means, quats, log_scales, opacity_logits, sh))

    # -- pose
    if world_from_cam is None:
        viewmat = torch.as_tensor(camera.cam_from_world, dtype=dtype, device=tdev)
    else:
        if not isinstance(world_from_cam, torch.Tensor) or tuple(world_from_cam.shape) != (4, 4):
            raise ValueError(f"world_from_cam: expected a [4, 4] torch tensor, got "
                             f"{getattr(world_from_cam, 'shape', type(world_from_cam).__name__)}")
        if not torch.isfinite(world_from_cam.detach()).all():
            raise ValueError("world_from_cam: contains NaN or inf")
        pose = world_from_cam.to(device=tdev, dtype=dtype)
        R, t = pose[:3, :3], pose[:3, 3]
        viewmat = torch.cat([torch.cat([R.T, (-R.T @ t)[:, None]], 1), pose.new_tensor([[0, 0, 0, 1]])], 0)

    # -- background
    if background is None:
        bg = torch.zeros(3, dtype=dtype, device=tdev)
    else:
        bg = background if isinstance(background, torch.Tensor) else torch.as_tensor(background)
        bg = bg.to(device=tdev, dtype=dtype)
        if bg.shape != (3,) or not torch.isfinite(bg.detach()).all():
            raise ValueError(f"background: expected 3 finite values, got {bg.detach().cpu().tolist()}")

    # -- attribution slots
    attr_count = 0
    if attribution_ids is not None:
        ids = torch.as_tensor(attribution_ids, dtype=torch.long).reshape(-1)
        if "object_id" not in g or g["object_id"] is None:
            raise ValueError("attribution_ids: the Gaussians have no object_id")
        if ids.unique().numel() != ids.numel():
            raise ValueError(f"attribution_ids: ids must be unique, got {ids.tolist()}")
        oid = torch.as_tensor(g["object_id"]).reshape(-1).long().to(tdev)
        if oid.shape[0] != n:
            raise ValueError(f"object_id: expected shape [{n}], got {list(oid.shape)}")
        attr_count = int(ids.numel())
        match = oid[:, None] == ids.to(tdev)[None, :]
        slot = torch.where(match.any(1), match.to(torch.int8).argmax(1), torch.full_like(oid, -1)).to(torch.int32)
    else:
        slot = _no_slots(n, tdev)

    if binning is None:
        binning = "radix" if wdev.is_cuda else "scatter"
    if int(threads) < 1:
        raise ValueError(f"threads: must be ≥ 1, got {threads}")
    if backward is None:
        backward = torch.is_grad_enabled() and any(
            x.requires_grad for x in (means, quats, log_scales, opacity_logits, sh, viewmat, bg))
    plan = RasterPlan(width=camera.width, height=camera.height, fx=camera.fx, fy=camera.fy, cx=camera.cx,
                      cy=camera.cy, near=float(camera.near), far=float(camera.far), sh_count=sh_count, device=wdev,
                      threads=int(threads), binning=binning, attr_count=attr_count, timings=timings,
                      backward=bool(backward))
    rgb, alpha, depth_sum, depth, attribution = Rasterize.apply(plan, means, quats, log_scales, opacity_logits, sh,
                                                                viewmat, bg, slot)
    saved, plan.saved = plan.saved, None  # no plan ↔ saved cycle: the pooled arrays go back as soon as it is freed
    return RenderOutput(rgb=rgb, alpha=alpha, depth=depth, depth_sum=depth_sum,
                        attribution=attribution if attribution_ids is not None else None,
                        _saved=saved)


def render_warp(
    gaussians,
    camera: Camera,
    *,
    background=None,
    sh_degree: int | None = None,
    threads: int = 2,
    tape: "wp.Tape | None" = None,
) -> dict:
    """Warp-native render for Warp autodiff: ``{"rgb": [H, W, 3], "alpha": [H, W], "depth_sum": [H, W]}`` as
    float Warp arrays with gradients.

    Pass the recording ``wp.Tape`` as ``tape``: the hand-written backward is recorded on it as one
    ``Tape.record_func`` entry, and ``tape.backward()`` then adds ∂L/∂(means, rotations, log_scales,
    opacity_logits, sh) into the ``.grad`` arrays of the GaussianState fields that have one
    (``requires_grad=True``). The forward launches themselves are never recorded. (Warp has no public way to
    ask for the active tape, so it must be passed; without it the images carry no gradient.)
    """
    from kernels.raster import rasterize_backward

    if not hasattr(gaussians, "torch") or not hasattr(gaussians, "means"):
        raise TypeError(f"gaussians: render_warp needs a GaussianState, got {type(gaussians).__name__}")
    names = {"means": "means", "rotations": "quats", "log_scales": "log_scales",
             "opacity_logits": "opacity_logits", "sh": "sh"}
    tensors = gaussians.torch()
    out = render({k: tensors[k] for k in (*names, "object_id")}, camera, background=background,
                 sh_degree=sh_degree, threads=threads, backward=tape is not None)
    plan = out._saved.plan
    images = {"rgb": out.rgb, "alpha": out.alpha, "depth_sum": out.depth_sum}
    arrays = {k: wp.from_torch(v, requires_grad=tape is not None) for k, v in images.items()}
    if tape is not None:
        saved = out._saved
        trans = saved.trans
        vm = camera.cam_from_world

        def backward():
            grads = rasterize_backward(
                plan, saved, trans, *(tensors[k] for k in names), vm,
                wp.to_torch(arrays["rgb"].grad), wp.to_torch(arrays["alpha"].grad),
                wp.to_torch(arrays["depth_sum"].grad), None, False)
            for field, key in names.items():
                arr = getattr(gaussians, field)
                if arr.grad is not None:
                    wp.to_torch(arr.grad).reshape(grads[key].shape).add_(grads[key])

        tape.record_func(backward, list(arrays.values()))
    return arrays
