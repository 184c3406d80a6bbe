"""Lifting 2D cues to the 3D inputs the policy and the world-model losses consume (paper, Eq.
object-motion-observations):

* per object n, the world-frame centre trajectory c_n(t) (a robust statistic of the lifted mask points, or
  the 3D label box centre), a heading and a confidence;
* 3D flow correspondences (x_j, f_j) from frame t to t' (flow chained over frames, lifted by depth at both
  ends, occlusion-checked by forward–backward consistency at every step);
* the ego trajectory from the poses.

Heading convention (everywhere): the KITTI ``rotation_y`` convention expressed in the world frame, i.e. the
object's forward direction is (cos θ, 0, −sin θ) in world coordinates (y down), so θ = atan2(−d_z, d_x) of a
forward vector d.  A camera looking along +z has θ = −π/2.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from ..se3 import heading_of  # the one heading definition (rotation_y convention), re-exported
from .geometry import sample_bilinear, sample_nearest, unproject_depth

__all__ = ["ObjectTrack", "lift_object_tracks", "label_tracks", "FlowCorrespondences", "flow_correspondences",
           "EgoPath", "ego_trajectory", "heading_of", "robust_center"]


@dataclass
class ObjectTrack:
    """One object's observed trajectory.

    track_id; category; frames ``[T] int``; centers ``[T, 3]`` world (m); heading ``[T]`` rad (NaN where
    unknown); confidence ``[T]`` in [0, 1]; n_points ``[T]`` lifted points used; source: cue names;
    heading_source: ``"box"`` or ``"tangent"``.
    """

    track_id: int
    category: str
    frames: np.ndarray
    centers: np.ndarray
    heading: np.ndarray
    confidence: np.ndarray
    n_points: np.ndarray
    source: str
    heading_source: str = "tangent"

    def __len__(self) -> int:
        return int(self.frames.size)


def robust_center(points: np.ndarray, *, depth_axis: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Median centre of points ``[P, 3]`` after dropping depth outliers (|z − med| > 3·1.4826·MAD + 0.5 m,
    e.g. background leaking through a mask edge).  → (centre ``[3]``, inlier mask ``[P]``)."""
    z = points[:, depth_axis]
    med = np.median(z)
    mad = np.median(np.abs(z - med))
    keep = np.abs(z - med) <= 3 * 1.4826 * mad + 0.5
    return np.median(points[keep], axis=0), keep


def _tangent_heading(frames: np.ndarray, centers: np.ndarray, min_step: float) -> np.ndarray:
    """Heading from the trajectory tangent (central differences in x–z), NaN where the object barely moves."""
    T = len(frames)
    head = np.full(T, np.nan)
    for i in range(T):
        a, b = max(i - 1, 0), min(i + 1, T - 1)
        if a == b:
            continue
        d = centers[b] - centers[a]
        if np.hypot(d[0], d[2]) >= min_step * (frames[b] - frames[a]):
            head[i] = heading_of(d)
    return head


def lift_object_tracks(masks: dict, depths: dict, K: np.ndarray, world_from_cam: np.ndarray, *,
                       min_points: int = 20, min_step: float = 0.1) -> dict[int, ObjectTrack]:
    """Object centre trajectories from per-frame instance masks and depth maps.

    Args:
        masks: ``{frame: InstanceMasks}``; depths: ``{frame: DepthMap}`` (same frames, camera 2);
        K: ``[3, 3]`` camera-2 intrinsics; world_from_cam: ``[N, 4, 4]`` camera-2 poses.
        min_points: frames where fewer mask pixels have depth are skipped.
        min_step: metres per frame below which the tangent heading is left NaN (standing objects).
    Category = the most frequent per-frame category of the track.
    Confidence per frame = mask score · (share of mask pixels with depth) · (1 − exp(−inliers / min_points)).
    """
    obs: dict[int, list] = {}
    cats: dict[int, str] = {}
    source = ""
    for f in sorted(masks):
        m = masks[f]
        if f not in depths:
            raise ValueError(f"lift_object_tracks: no depth for frame {f}")
        dm = depths[f]
        if dm.depth.shape != m.ids.shape:
            raise ValueError(f"lift_object_tracks: frame {f}: depth {dm.depth.shape} and masks {m.ids.shape} differ")
        source = f"{m.provider}+{dm.provider}"
        X = None
        for k, tid in enumerate(m.track_ids):
            sel = m.ids == tid
            area = int(sel.sum())
            if area == 0:
                continue
            sel_d = sel & dm.valid
            if int(sel_d.sum()) < min_points:
                continue
            if X is None:
                X = unproject_depth(dm.depth, K)
            pts = X[sel_d]
            c_cam, keep = robust_center(pts)
            P = world_from_cam[f]
            c = P[:3, :3] @ c_cam + P[:3, 3]
            score = float(m.scores[k]) if k < len(m.scores) else 1.0
            conf = score * (sel_d.sum() / area) * (1 - np.exp(-keep.sum() / min_points))
            obs.setdefault(int(tid), []).append((f, c, conf, int(keep.sum())))
            cats.setdefault(int(tid), []).append(m.categories[k] if k < len(m.categories) else "Unknown")
    if masks and not obs:
        n_inst = sum(len(m.track_ids) for m in masks.values())
        why = ("the masks hold no instance" if n_inst == 0 else
               f"none of {n_inst} instance masks has ≥ {min_points} pixels with valid depth")
        warnings.warn(f"lift_object_tracks: no object track from {len(masks)} frame(s): {why}", stacklevel=2)
    out = {}
    for tid, rows in obs.items():
        frames = np.array([r[0] for r in rows])
        centers = np.stack([r[1] for r in rows])
        votes = cats[tid]
        out[tid] = ObjectTrack(track_id=tid, category=max(set(votes), key=votes.count), frames=frames, centers=centers,
                               heading=_tangent_heading(frames, centers, min_step),
                               confidence=np.array([r[2] for r in rows]), n_points=np.array([r[3] for r in rows]),
                               source=source, heading_source="tangent")
    return out


def label_tracks(labels, calib, world_from_cam: np.ndarray) -> dict[int, ObjectTrack]:
    """World-frame trajectories of every labelled actor (all classes but DontCare) from the 3D boxes.

    Centre = geometric box centre (bottom centre raised by h/2), moved rect-cam-0 → cam 2 → world with the
    frame's pose; heading from rotation_y through the pose's rotation; confidence 1 for fully visible boxes,
    lowered by 0.25 per occlusion level and 0.2 per truncation level (tracking labels: 0/1/2).
    """
    lab = labels.without_dontcare()
    if len(lab) and lab.frame.max() >= len(world_from_cam):
        raise ValueError(f"{labels.path}: labels reach frame {int(lab.frame.max())} but there are only "
                         f"{len(world_from_cam)} poses")
    c2r = calib.cam2_from_rect()
    centers_cam2 = lab.centers() @ c2r[:3, :3].T + c2r[:3, 3]
    P = world_from_cam[lab.frame]
    cw = np.einsum("nij,nj->ni", P[:, :3, :3], centers_cam2) + P[:, :3, 3]
    fwd_cam = np.stack([np.cos(lab.rotation_y), np.zeros(len(lab)), -np.sin(lab.rotation_y)], -1)
    fwd_w = np.einsum("nij,nj->ni", P[:, :3, :3], fwd_cam)
    head = heading_of(fwd_w)
    occ = np.clip(lab.occluded, 0, 2)
    trunc = np.clip(lab.truncated, 0, 2)
    conf = np.clip(1 - 0.25 * occ - 0.2 * trunc, 0.05, 1)
    out = {}
    for tid in lab.track_ids():
        s = np.nonzero(lab.track_id == tid)[0]
        s = s[np.argsort(lab.frame[s])]
        out[int(tid)] = ObjectTrack(track_id=int(tid), category=str(lab.cls[s[0]]), frames=lab.frame[s],
                                    centers=cw[s], heading=head[s], confidence=conf[s],
                                    n_points=np.zeros(len(s), int), source="labels", heading_source="box")
    return out


@dataclass
class FlowCorrespondences:
    """3D flow correspondences from frame t to t' (world frame, metres).

    x ``[J, 3]`` points at t; f ``[J, 3]`` their displacement to t' (x + f = position at t');
    uv_t, uv_t2 ``[J, 2]`` pixel-index coordinates at both ends; track ``[J]`` instance id at t (−1 = static
    or unknown, when masks were given); provider: cue names.
    """

    t: int
    t2: int
    x: np.ndarray
    f: np.ndarray
    uv_t: np.ndarray
    uv_t2: np.ndarray
    track: np.ndarray
    provider: str
    stats: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.x.shape[0])


def _depth_ok(depth: np.ndarray, uv: np.ndarray, max_ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest depth at uv and a check that the 3×3 neighbourhood has no depth edge (max/min < max_ratio)."""
    z = sample_nearest(depth, uv)
    h, w = depth.shape
    xi = np.clip(np.rint(uv[:, 0]).astype(int), 1, w - 2)
    yi = np.clip(np.rint(uv[:, 1]).astype(int), 1, h - 2)
    zmin = np.full(len(uv), np.inf)
    zmax = np.zeros(len(uv))
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            v = depth[yi + dy, xi + dx]
            zmin = np.minimum(zmin, np.where(v > 0, v, np.inf))
            zmax = np.maximum(zmax, v)
    ok = (z > 0) & np.isfinite(zmin) & (zmax < max_ratio * zmin)
    return z, ok


def flow_correspondences(flows: list, depth_t, depth_t2, K: np.ndarray, world_from_cam: np.ndarray, *,
                         stride: int = 4, masks=None, max_depth_ratio: float = 1.15) -> FlowCorrespondences:
    """Chain consecutive flows t→t+1→…→t' and lift both ends.

    Args:
        flows: FlowFields for (t, t+1), (t+1, t+2), …, (t'−1, t'), each with a consistency ``valid`` mask.
        depth_t, depth_t2: DepthMap at t and t'.
        K: camera-2 intrinsics; world_from_cam: ``[N, 4, 4]`` poses.
        stride: sample every ``stride``-th pixel of frame t.
        masks: optional InstanceMasks at t (fills ``track``).
    A sample survives when every step's target is in the image and forward–backward consistent there
    (occlusion check), and both ends have depth away from a depth edge.
    """
    if not flows:
        raise ValueError("flow_correspondences: need at least one flow field")
    for a, b in zip(flows[:-1], flows[1:]):
        if a.t_next != b.t:
            raise ValueError(f"flow_correspondences: flows do not chain ({a.t}→{a.t_next} then {b.t}→{b.t_next})")
    t, t2 = flows[0].t, flows[-1].t_next
    h, w = depth_t.depth.shape
    ys, xs = np.mgrid[stride // 2:h:stride, stride // 2:w:stride]
    uv0 = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float64)
    alive = np.ones(len(uv0), bool)
    uv = uv0.copy()
    n0 = len(uv0)
    for fl in flows:
        valid = sample_nearest(fl.valid.astype(np.uint8), uv) > 0
        alive &= valid
        step = sample_bilinear(fl.flow, uv.astype(np.float32))
        uv = uv + step
        alive &= (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    after_flow = int(alive.sum())
    z0, ok0 = _depth_ok(depth_t.depth, uv0, max_depth_ratio)
    z1, ok1 = _depth_ok(depth_t2.depth, np.clip(uv, 0, [w - 1, h - 1]), max_depth_ratio)
    alive &= ok0 & ok1

    def lift(uv_, z, P):
        pc = np.stack([(uv_[:, 0] + 0.5 - K[0, 2]) / K[0, 0] * z, (uv_[:, 1] + 0.5 - K[1, 2]) / K[1, 1] * z, z], -1)
        return pc @ P[:3, :3].T + P[:3, 3]

    x = lift(uv0[alive], z0[alive], world_from_cam[t])
    x2 = lift(uv[alive], z1[alive], world_from_cam[t2])
    track = (sample_nearest(masks.ids, uv0[alive]).astype(np.int64) if masks is not None
             else np.full(int(alive.sum()), -1, np.int64))
    provider = f"{flows[0].provider}+{depth_t.provider}"
    return FlowCorrespondences(t=t, t2=t2, x=x, f=x2 - x, uv_t=uv0[alive], uv_t2=uv[alive], track=track,
                               provider=provider, stats={"samples": n0, "after_flow_check": after_flow,
                                                         "after_depth_check": int(alive.sum())})


@dataclass
class EgoPath:
    """The ego (camera 2) as an actor: centers ``[N, 3]`` world, heading ``[N]`` (same convention as objects;
    forward = the camera's +z), relative ``[N−1, 4, 4]`` cam_n_from_cam_{n+1}, provider."""

    centers: np.ndarray
    heading: np.ndarray
    relative: np.ndarray
    provider: str


def ego_trajectory(world_from_cam: np.ndarray, provider: str = "") -> EgoPath:
    P = np.asarray(world_from_cam, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise ValueError(f"ego_trajectory: world_from_cam must be [N, 4, 4], got {P.shape}")
    if not np.isfinite(P).all():
        raise ValueError("ego_trajectory: poses hold NaN/inf")
    rel = np.linalg.inv(P[:-1]) @ P[1:]
    return EgoPath(centers=P[:, :3, 3].copy(), heading=heading_of(P[:, :3, 2]), relative=rel, provider=provider)
