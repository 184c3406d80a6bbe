"""Ground-truth lift: a :class:`~wamwarp.scene.SceneState` from a sequence's exact depth, instances and poses.

This is **not perception**: it reads the synthetic generator's ground truth (depth, instance ids, camera and
object poses) to place Gaussians exactly, so the engine, policy and renderer can be evaluated in isolation.
Reconstruction from real cues (``wamwarp.perception``) replaces it.

One Gaussian per ``stride × stride`` pixel block of each lifted frame:

* **static bank** — pixels of static scenery (instance −1, depth > 0) from the frames ``t − past … t``, lifted
  to the world. A past point that frame ``t`` sees unoccluded (same depth within 3 %) is dropped — frame t
  already holds that surface at a finer footprint; the rest (surfaces occluded or out of view at t, which the
  future may reveal) are deduplicated on a world-space voxel grid whose cell is the Gaussian's own footprint
  (multi-resolution: near and far Gaussians do not suppress each other); the newest frame wins.
* **objects** — pixels of each object visible at frame ``t``; for rigid categories also from the past frames,
  carried into the object frame with the known ``world_from_object`` and back to the world at ``t`` (so sides
  seen earlier are kept), deduplicated in the object frame.
* **trajectories** — the 3D box centre ``world_from_object · (0, −h/2, 0)`` and the heading (yaw about the
  vertical) of every frame ≤ t in which the object has labelled pixels; the ego trajectory from the camera poses.

Each Gaussian is isotropic with σ = ``scale_factor`` · footprint (footprint = stride · z / f metres), colour
from the block's mean RGB (SH DC only), opacity ``opacity``.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from .camera import Camera
from .gaussians import GaussianState, rgb_to_sh_dc
from .scene import EgoTrajectory, ObjectInfo, SceneState, Trajectory

__all__ = ["lift_ground_truth_state", "box_center", "ARTICULATED_CATEGORIES"]

ARTICULATED_CATEGORIES = ("Pedestrian", "Cyclist", "Person_sitting")
_MIN_OBJECT_PIXELS = 4


def _blocks(img: np.ndarray, stride: int) -> np.ndarray:
    """Mean over non-overlapping stride×stride blocks: ``[H, W, ...] -> [H//s, W//s, ...]``."""
    h, w = (img.shape[0] // stride) * stride, (img.shape[1] // stride) * stride
    x = img[:h, :w].reshape(h // stride, stride, w // stride, stride, *img.shape[2:])
    return x.mean(axis=(1, 3))


def _block_samples(seq, n: int, stride: int):
    """Per block of frame ``n``: centre pixel coords [M, 2], depth [M], rgb [M, 3], instance [M] (majority-free:
    a block is kept only if all its pixels share one instance id and all have depth)."""
    depth, inst, rgb = seq.depth[n], seq.instance[n], seq.rgb[n]
    H, W = depth.shape
    h, w = (H // stride) * stride, (W // stride) * stride
    d = depth[:h, :w].reshape(h // stride, stride, w // stride, stride)
    i = inst[:h, :w].reshape(h // stride, stride, w // stride, stride)
    i0 = i[:, 0, :, 0]
    uniform = (i == i0[:, None, :, None]).all(axis=(1, 3)) & (d > 0).all(axis=(1, 3))
    d_med = np.median(d, axis=(1, 3))
    # a block spanning a depth edge would place one Gaussian between two surfaces: drop it
    spread = d.max(axis=(1, 3)) - d.min(axis=(1, 3))
    keep = uniform & (spread < 0.1 * np.maximum(d_med, 1e-6) + 0.05)
    by, bx = np.nonzero(keep)
    uv = np.stack([(bx + 0.5) * stride, (by + 0.5) * stride], -1).astype(np.float64)
    return uv, d_med[by, bx].astype(np.float64), _blocks(rgb, stride)[by, bx], i0[by, bx]


def _dedup(points: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Indices of the first point in each multi-resolution voxel (cell = footprint rounded to a power of 2)."""
    if len(points) == 0:
        return np.zeros(0, np.int64)
    level = np.floor(np.log2(np.maximum(footprint, 1e-4))).astype(np.int64)
    cell = np.exp2(level.astype(np.float64))
    key = np.concatenate([level[:, None], np.floor(points / cell[:, None]).astype(np.int64)], 1)
    _, first = np.unique(key, axis=0, return_index=True)
    return np.sort(first)


def _seen_at(cam: Camera, depth: np.ndarray, points: np.ndarray, rel_tol: float = 0.03) -> np.ndarray:
    """Boolean [M]: points that ``cam`` sees unoccluded (inside the image, depth within ``rel_tol``)."""
    uv, z = cam.project(points)
    H, W = depth.shape
    ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    seen = np.zeros(len(points), bool)
    u, v = uv[ok, 0].astype(np.int64), uv[ok, 1].astype(np.int64)
    d = depth[v, u]
    seen[ok] = (d > 0) & (np.abs(d - z[ok]) <= rel_tol * z[ok])
    return seen


def box_center(world_from_object: np.ndarray, h: float) -> np.ndarray:
    """World centre ``[3]`` of a 3D box of height ``h`` whose frame (KITTI convention) has its origin at the
    bottom centre, y down."""
    return (world_from_object @ np.array([0.0, -h / 2, 0.0, 1.0]))[:3]


def _yaw_about_vertical(R: np.ndarray) -> float:
    """Heading of an object frame whose x axis points forward: yaw about world y (as KITTI's rotation_y)."""
    return math.atan2(R[0, 2], R[0, 0])


def lift_ground_truth_state(
    seq,
    t: int,
    *,
    past: int = 4,
    stride: int = 1,
    scale_factor: float = 0.5,
    opacity: float = 0.97,
    history: int = 8,
    device=None,
) -> SceneState:
    """Build s_t from a synthetic sequence's ground truth (module docstring).

    Args:
        seq: a :class:`~wamwarp.data.synthetic.SynthSequence` (or anything with its fields: ``K``,
            ``world_from_cam [F,4,4]``, ``rgb``, ``depth``, ``instance``, ``objects``).
        t: current frame (0 ≤ t < F).
        past: number of earlier frames lifted into the static bank / rigid objects.
        stride: pixel block size (one Gaussian per block).
        history: trajectory length kept (frames ≤ t).
    """
    F = seq.rgb.shape[0]
    if not 0 <= t < F:
        raise ValueError(f"t: frame {t} outside the sequence's 0…{F - 1}")
    if stride < 1 or past < 0:
        raise ValueError(f"stride/past: need stride ≥ 1 and past ≥ 0, got {stride}, {past}")
    K = np.asarray(seq.K, np.float64)
    f = 0.5 * (K[0, 0] + K[1, 1])
    H, W = seq.depth.shape[1:]
    frames = list(range(t, max(-1, t - past - 1), -1))  # newest first: it wins deduplication
    depth_seen = np.asarray(seq.depth[frames])
    if not (np.isfinite(depth_seen) & (depth_seen > 0)).any():
        raise ValueError(f"depth: no pixel has a positive depth in frames {frames[-1]}…{t}: nothing to lift "
                         "(an all-zero depth map is 'no surface', e.g. a depth file of the wrong scale or sky only)")
    logit = math.log(opacity / (1 - opacity))

    static_pts, static_rgb, static_fp = [], [], []
    obj_local: dict[int, list] = {}
    objects_by_id = {o.track_id: o for o in seq.objects}

    def posed(oid: int, n: int) -> bool:  # a labelled pose at frame n (folders label only some frames)
        o = objects_by_id.get(oid)
        return o is not None and np.isfinite(o.world_from_object[n]).all()

    visible_at_t = {int(i) for i in np.unique(seq.instance[t]) if i >= 0 and posed(int(i), t)
                    and (seq.instance[t] == i).sum() >= _MIN_OBJECT_PIXELS}
    cam_t = Camera(K=K, width=W, height=H, world_from_cam=seq.world_from_cam[t])
    for n in frames:
        cam = Camera(K=K, width=W, height=H, world_from_cam=seq.world_from_cam[n])
        uv, z, rgb, inst = _block_samples(seq, n, stride)
        pts = cam.unproject(uv, z)
        fp = stride * z / f
        s = inst < 0
        if n != t:
            # world-space dedup against frame t: a past point that frame t sees unoccluded is already in the bank
            s &= ~_seen_at(cam_t, seq.depth[t], pts)
        static_pts.append(pts[s]); static_rgb.append(rgb[s]); static_fp.append(fp[s])
        for oid in visible_at_t:
            o = objects_by_id.get(oid)
            if o is None or not posed(oid, n) or (n != t and o.category in ARTICULATED_CATEGORIES):
                continue
            m = inst == oid
            if not m.any():
                continue
            obj_from_world = np.linalg.inv(o.world_from_object[n])
            local = pts[m] @ obj_from_world[:3, :3].T + obj_from_world[:3, 3]
            obj_local.setdefault(oid, []).append((local, rgb[m], fp[m]))

    sp, sc, sf = (np.concatenate(x) if x else np.zeros((0, k)) for x, k in
                  ((static_pts, 3), (static_rgb, 3), (static_fp, 1)))
    sf = sf.reshape(-1)
    keep = _dedup(sp, sf)
    static = _gaussians(sp[keep], sc[keep], sf[keep] * scale_factor, logit, -1, device)

    objects, blocks, trajectories = [], [], {}
    start = 0
    for oid in sorted(obj_local):
        o = objects_by_id[oid]
        local = np.concatenate([a for a, _, _ in obj_local[oid]])
        rgb = np.concatenate([b for _, b, _ in obj_local[oid]])
        fp = np.concatenate([c for _, _, c in obj_local[oid]])
        keep = _dedup(local, fp)
        Wt = o.world_from_object[t]
        world = local[keep] @ Wt[:3, :3].T + Wt[:3, 3]
        g = _gaussians(world, rgb[keep], fp[keep] * scale_factor, logit, oid, device)
        blocks.append(g)
        objects.append(ObjectInfo(oid, o.category, 1.0, start, g.count))
        start += g.count
        seen = [n for n in range(max(0, t - history + 1), t + 1)
                if posed(oid, n) and (seq.instance[n] == oid).sum() >= _MIN_OBJECT_PIXELS]
        if t not in seen:
            seen.append(t)
        trajectories[oid] = Trajectory(
            np.array(seen), np.stack([box_center(o.world_from_object[n], o.dims[0]) for n in seen]),
            headings=np.array([_yaw_about_vertical(o.world_from_object[n][:3, :3]) for n in seen]))
    if not objects:
        warnings.warn(f"lift: no object is visible at frame {t} (instance masks with ≥ {_MIN_OBJECT_PIXELS} pixels "
                      "and a known track): the state holds only the static bank", stacklevel=2)
    dynamic = GaussianState.concat(blocks) if blocks else GaussianState.empty(device=device)
    ego_frames = np.arange(max(0, t - history + 1), t + 1)
    ego = EgoTrajectory(ego_frames, seq.world_from_cam[ego_frames])
    camera = Camera(K=K, width=W, height=H, world_from_cam=seq.world_from_cam[t])
    sky = seq.rgb[t][seq.depth[t] <= 0]
    background = np.median(sky, axis=0) if len(sky) else np.zeros(3)
    return SceneState(static=static, dynamic=dynamic, objects=objects, trajectories=trajectories, ego=ego,
                      frame=t, camera=camera, meta={"source": "ground-truth lift (synthetic)",
                                                    "background": background.astype(np.float32).tolist(),
                                                    "stride": stride, "past": past})


def _gaussians(points, rgb, sigma, logit, object_id, device) -> GaussianState:
    n = len(points)
    return GaussianState.from_numpy(
        means=points.astype(np.float32),
        log_scales=np.repeat(np.log(np.maximum(sigma, 1e-4))[:, None], 3, 1).astype(np.float32),
        opacity_logits=np.full(n, logit, np.float32),
        sh=rgb_to_sh_dc(np.clip(rgb, 0, 1)).astype(np.float32)[:, None, :],
        object_id=np.full(n, object_id, np.int32),
        device=device,
    )
