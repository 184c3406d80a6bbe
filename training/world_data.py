"""World-model examples from synthetic Newton sequences (the folders ``wamwarp synth --out`` writes).

One *prefix* = a sequence and an observed frame ``t``; its state ``s_t`` is the ground-truth lift
(:func:`wamwarp.lift.lift_ground_truth_state`: exact depth, instances and poses). For each horizon ``h`` the
example holds (paper appendix "Training Objectives"):

* **teacher actions** in the engine's convention (a transform about the object centre c = the mean of its
  active splats, ``wamwarp.engine``): translation = the displacement of c under the body's exact motion
  (part 0: car body, pedestrian torso, bicycle frame), ``T_0(t+h)·T_0(t)⁻¹·c − c``; yaw = heading change;
  roll = pitch = 0. (The box-centre displacement, the policy's teacher, is the same for a body that does not
  turn; for a turning one it moves c by (R − I)(c − c_box) less than the body does, an error rigid transport
  and W would both inherit — on the held-out seeds it was 0.046 m of the vehicles' 0.046 m rigid EPE at h = 3);
* **3D correspondences** ``x_j → x_j + f_j`` for every object splat with confidence ``q_j``: each splat of an
  articulated object is assigned to a rigid part (``synth_meta/SSSS_poses.npz``, ``world_from_part``) and
  carried by that part's exact motion ``T_p(t+h)·T_p(t)⁻¹``; vehicles move with their body. The part is the
  one the rendered part image (``parts/``) shows on most of the splat's pixel block at t, ``q_j = 1`` where the
  whole block shows it, 0.5 on a part boundary. Folders written before part images (and splats whose block
  shows no part of their object) fall back to the part whose motion t → t+1 reproduces the exact optical flow
  (``flow_gt``) best, ``q_j = 1`` where that is unambiguous (≥ 0.25 px better than the second), else 0.5 —
  on the fifth session's data that left 12–26 % of a walker's splats on a wrong limb (measured against the
  part images: dest off by 2–21 mm on average, against a rigid endpoint error of 17–60 mm);
* **wheels** (parts named ``wheel*``: rotationally symmetric tyres with a 4-fold spoke cross) are supervised
  modulo their spin: their splats are carried by the hub's motion, which is the frame's (part 0; the axle is
  fixed in it). The spin (4–5 rad in 0.3 s) is invisible in the images, aliased by the spokes' symmetry and far
  outside W's 0.2·tanh twist bound, so a spin-following target would only teach W an unobservable quantity;
* the target image ``I_{t+h}``, the camera pose at ``t+h`` and the object masks ``M^{(o)}_{t+h}``.

Only objects with ≥ 2 splats are kept in the state (W needs 2).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from wamwarp.errors import UsageError

__all__ = ["SequenceData", "Prefix", "load_sequences", "make_prefix", "category_group", "teacher_action",
           "symmetric_target_part", "keep_objects"]


def category_group(category: str) -> str:
    """``vehicle`` / ``two_wheeler`` / ``person`` by the world model's part count (K = 1 / 3 / 5)."""
    from wamwarp.models.world_model import CATEGORY_GROUPS, parts_for_category

    return CATEGORY_GROUPS[parts_for_category(category)]


@dataclass
class SequenceData:
    """One synthetic sequence read back: the lift's fields plus flow and exact part poses."""

    sid: str
    root: Path
    folder: object  # wamwarp.demo._FolderSequence (K, world_from_cam, rgb, depth, instance, objects)
    flow: np.ndarray  # [F−1, H, W, 2] pixels
    parts: dict  # track id → world_from_part [F, P, 4, 4]
    categories: dict  # track id → category
    part_names: dict | None = None  # track id → names of its parts (synth_meta), e.g. "frame", "wheel_front"
    part_image: np.ndarray | None = None  # [F, H, W] int16 part index seen (parts/), −1 none; None: not written

    @property
    def frames(self) -> int:
        return self.folder.rgb.shape[0]


def load_sequences(root, *, frames: int | None = None) -> list[SequenceData]:
    """Every labelled sequence under ``root/training`` (or ``root`` itself if it holds ``label_02``)."""
    from wamwarp.data.kitti import read_flow_png
    from wamwarp.demo import load_ground_truth_folder

    root = Path(root)
    base = root / "training" if (root / "training").is_dir() else root
    labels = base / "label_02"
    if not labels.is_dir():
        raise UsageError(f"--data: {root} has no training/label_02 folder (write one with `wamwarp synth --out`)")
    sids = sorted(p.stem for p in labels.glob("*.txt"))
    if not sids:
        raise UsageError(f"--data: {labels} holds no sequences")
    out = []
    for sid in sids:
        meta_path, pose_path = base / "synth_meta" / f"{sid}.json", base / "synth_meta" / f"{sid}_poses.npz"
        for p in (meta_path, pose_path):
            if not p.is_file():
                raise UsageError(f"--data: {p} is missing: world-model training needs the synthetic part poses")
        try:
            meta = json.loads(meta_path.read_text())
            poses = np.load(pose_path)
            n_frames = len(poses["world_from_cam"]) if frames is None else frames
        except (OSError, ValueError, KeyError) as exc:
            raise UsageError(f"--data: cannot read {meta_path} / {pose_path} ({exc})") from None
        folder = load_ground_truth_folder(base.parent if base.name == "training" else base, sid, n_frames)
        flow = []
        for f in range(n_frames - 1):
            try:
                flow.append(read_flow_png(base / "flow_gt" / sid / f"{f:06d}.png")[0])
            except (FileNotFoundError, ValueError) as exc:
                raise UsageError(f"--data: {exc}") from None
        parts = {int(o["track_id"]): poses[f"world_from_part_{o['track_id']}"][:n_frames] for o in meta["objects"]}
        cats = {int(o["track_id"]): o["category"] for o in meta["objects"]}
        names = {int(o["track_id"]): list(o.get("part_names", [])) for o in meta["objects"]}
        out.append(SequenceData(sid, base, folder, np.stack(flow), parts, cats, names,
                                _read_part_images(base, sid, n_frames, folder.depth.shape[1:])))
    return out


def _read_part_images(base: Path, sid: str, n_frames: int, hw) -> np.ndarray | None:
    """``parts/SSSS/*.png`` as ``[F, H, W] int16`` (−1 = no part), or None for a folder written before them."""
    from wamwarp.data.kitti import read_part_png

    folder = base / "parts" / sid
    if not folder.is_dir() or not any(folder.iterdir()):
        return None
    out = np.empty((n_frames, *hw), np.int16)
    for f in range(n_frames):
        try:
            img = read_part_png(folder / f"{f:06d}.png")
        except (FileNotFoundError, ValueError) as exc:
            raise UsageError(f"--data: {exc}") from None
        if img.shape != tuple(hw):
            raise UsageError(f"--data: {folder / f'{f:06d}.png'} is {img.shape[1]}×{img.shape[0]}, the frames "
                             f"{hw[1]}×{hw[0]}")
        out[f] = img
    return out


def teacher_action(traj_centers: np.ndarray, headings: np.ndarray) -> np.ndarray:
    """6-vector from two box observations ``[2, 3]`` and headings ``[2]``: (c₁ − c₀, roll 0, pitch 0, Δψ)."""
    d = float(headings[1] - headings[0])
    d = math.atan2(math.sin(d), math.cos(d))
    return np.array([*(traj_centers[1] - traj_centers[0]), 0.0, 0.0, d])


@dataclass
class Target:
    """Supervision of one horizon: see the module docstring."""

    h: int
    actions: dict  # object id → 6-vector (teacher)
    dest: np.ndarray  # [N_dyn, 3] x_j + f_j
    conf: np.ndarray  # [N_dyn] q_j
    image: np.ndarray  # [H, W, 3]
    instance: np.ndarray  # [H, W] track ids (−1 elsewhere)
    world_from_cam: np.ndarray  # [4, 4]


@dataclass
class Prefix:
    sid: str
    t: int
    state: object  # SceneState
    targets: list  # list[Target]


def _part_labels(seq: SequenceData, state, t: int, stride: int = 1) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per object id: part index ``[n]`` and confidence ``[n]`` of its splats.

    With the rendered part images (``parts/``): a splat of an articulated object is lifted from one
    ``stride × stride`` pixel block of frame t (centred on its projection); it takes the part most of that
    block's pixels show, q = 1 where they all show the same part, 0.5 where the block straddles a part
    boundary. A splat whose block shows no part of its own object, and every splat of a folder written before
    part images: the part whose motion t → t+1 reproduces the exact flow best, q = 1 where that is unambiguous
    (≥ 0.25 px better than the second part), else 0.5."""
    from wamwarp.camera import Camera

    f = seq.folder
    H, W = f.depth.shape[1:]
    cam0 = Camera(K=f.K, width=W, height=H, world_from_cam=f.world_from_cam[t])
    cam1 = Camera(K=f.K, width=W, height=H, world_from_cam=f.world_from_cam[t + 1])
    means = state.dynamic.means.numpy().astype(np.float64)
    out = {}
    for o in state.objects:
        x = means[o.splat_start:o.splat_start + o.splat_count]
        P = seq.parts[o.id]
        if P.shape[1] == 1:
            out[o.id] = (np.zeros(len(x), np.int64), np.ones(len(x)))
            continue
        uv0, _ = cam0.project(x)
        label, conf = np.full(len(x), -1, np.int64), np.ones(len(x))
        if seq.part_image is not None:
            label, conf = _block_parts(seq.part_image[t], f.instance[t] == o.id, uv0, stride, P.shape[1])
        rest = label < 0  # no part image, or its block shows no part of this object: the flow match
        if rest.any():
            label[rest], conf[rest] = _flow_match(seq.flow[t], cam1, P[t], P[t + 1], x[rest], uv0[rest])
        out[o.id] = (label, conf)
    return out


def _flow_match(flow: np.ndarray, cam1, parts_t: np.ndarray, parts_t1: np.ndarray, x: np.ndarray, uv0: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """The part whose motion t → t+1 (``parts_t``, ``parts_t1`` ``[P, 4, 4]``) carries the points ``x`` ``[n, 3]``
    (seen at ``uv0``) closest to the exact flow ``[H, W, 2]`` there: label ``[n]``, q ``[n]`` (1 where the best
    part is ≥ 0.25 px better than the second, else 0.5)."""
    H, W = flow.shape[:2]
    px = np.clip(np.floor(uv0).astype(np.int64), [0, 0], [W - 1, H - 1])
    measured = uv0 + flow[px[:, 1], px[:, 0]]
    err = []
    for p in range(len(parts_t)):
        M = parts_t1[p] @ np.linalg.inv(parts_t[p])
        uv1, _ = cam1.project(x @ M[:3, :3].T + M[:3, 3])
        err.append(np.linalg.norm(uv1 - measured, axis=1))
    err = np.stack(err, 1)
    order = np.sort(err, 1)
    return np.argmin(err, 1), np.where(order[:, 1] - order[:, 0] >= 0.25, 1.0, 0.5)


def _block_parts(part_image: np.ndarray, own: np.ndarray, uv: np.ndarray, stride: int, n_parts: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Majority part among the ``stride × stride`` pixels centred on each ``uv`` ``[n, 2]`` that show the object
    (``own`` ``[H, W]``): label ``[n]`` (−1: none of them does) and q ``[n]`` (1 unanimous, 0.5 mixed)."""
    H, W = part_image.shape
    offs = np.arange(stride) - stride / 2.0 + 0.5  # pixel-centre offsets of the block around uv
    du, dv = np.meshgrid(offs, offs)
    cols = np.floor(uv[:, :1] + du.reshape(1, -1)).astype(np.int64)
    rows = np.floor(uv[:, 1:] + dv.reshape(1, -1)).astype(np.int64)
    inside = (cols >= 0) & (cols < W) & (rows >= 0) & (rows < H)
    cols, rows = np.clip(cols, 0, W - 1), np.clip(rows, 0, H - 1)
    part = part_image[rows, cols].astype(np.int64)
    valid = inside & own[rows, cols] & (part >= 0) & (part < n_parts)
    # one bin per (splat, part) plus a discard bin per splat for the pixels that do not vote
    bins = np.arange(len(uv))[:, None] * (n_parts + 1) + np.where(valid, part, n_parts)
    votes = np.bincount(bins.reshape(-1), minlength=len(uv) * (n_parts + 1)).reshape(len(uv), n_parts + 1)[:, :n_parts]
    label = np.where(votes.sum(1) > 0, votes.argmax(1), -1)
    conf = np.where(votes.max(1) == votes.sum(1), 1.0, 0.5)
    return label, conf


def symmetric_target_part(seq: SequenceData, track_id: int, part: int) -> int:
    """The part whose motion carries splats labelled ``part``: a wheel's hub moves with the frame (part 0), so
    wheel splats get the frame's motion (the correspondence modulo the unobservable spin); others their own."""
    names = (seq.part_names or {}).get(track_id) or []
    return 0 if part < len(names) and names[part].startswith("wheel") else part


def keep_objects(state, keep, cap: int | None, *, seed: list):
    """``state`` with only the objects ``keep`` (a sub-list of ``state.objects``, in order), each larger than
    ``cap`` splats reduced to a random subset of ``cap`` (seeded by ``seed + [object id]``, rows in order);
    ``state`` itself when nothing changes."""
    from wamwarp.gaussians import GaussianState

    if len(keep) == len(state.objects) and (cap is None or all(o.splat_count <= cap for o in keep)):
        return state
    blocks, objs, start = [], [], 0
    for o in keep:
        rows = np.arange(o.splat_start, o.splat_start + o.splat_count)
        if cap is not None and len(rows) > cap:
            rows = np.sort(np.random.default_rng([*seed, o.id]).choice(rows, cap, replace=False))
        blocks.append(state.dynamic.subset(rows))
        objs.append(type(o)(o.id, o.category, o.confidence, start, len(rows)))
        start += len(rows)
    dyn = GaussianState.concat(blocks) if blocks else GaussianState.empty()
    return state.evolve(dynamic=dyn, objects=tuple(objs),
                        trajectories={o.id: state.trajectories[o.id] for o in keep if o.id in state.trajectories})


def make_prefix(seq: SequenceData, t: int, horizons=(1, 2, 3), *, stride: int = 2, past: int = 2,
                max_object_splats: int | None = None) -> Prefix:
    """The state at ``t`` and the targets at ``t + h`` (module docstring); objects with < 2 splats dropped.

    ``max_object_splats`` keeps a random subset (seeded by sequence, t and object) of each larger object's
    splats — a training-time economy: the vehicles' thousands of splats cost most of the CPU time."""
    from wamwarp.engine import _object_pivots
    from wamwarp.lift import _yaw_about_vertical, lift_ground_truth_state

    if t < 1 or t + max(horizons) >= seq.frames:
        raise ValueError(f"t: frame {t} with horizons {tuple(horizons)} does not fit the {seq.frames} frames")
    state = lift_ground_truth_state(seq.folder, t, past=past, stride=stride)
    keep = [o for o in state.objects if o.splat_count >= 2 and o.id in seq.parts]
    state = keep_objects(state, keep, max_object_splats, seed=[int(seq.sid), t])
    labels = _part_labels(seq, state, t, stride)
    pivots = _object_pivots(state)  # [n_objects, 3] float64, exactly the engine's rotation centres
    obj_k = {o.id: k for k, o in enumerate(state.objects)}
    f = seq.folder
    means = state.dynamic.means.numpy().astype(np.float64)
    targets = []
    for h in horizons:
        dest = means.copy()
        conf = np.zeros(len(means))
        actions = {}
        for o in state.objects:
            sl = slice(o.splat_start, o.splat_start + o.splat_count)
            label, q = labels[o.id]
            P = seq.parts[o.id]
            for p in np.unique(label):
                q_part = symmetric_target_part(seq, o.id, int(p))
                M = P[t + h, q_part] @ np.linalg.inv(P[t, q_part])
                rows = np.arange(sl.start, sl.stop)[label == p]
                dest[rows] = means[rows] @ M[:3, :3].T + M[:3, 3]
            conf[sl] = q
            Wt, Wh = P[t, 0], P[t + h, 0]
            # the engine's pivot c (mean of the active splats) carried by the body's exact motion
            body = Wh @ np.linalg.inv(Wt)
            c = pivots[obj_k[o.id]]
            centres = np.stack([c, body[:3, :3] @ c + body[:3, 3]])
            heads = np.array([_yaw_about_vertical(Wt[:3, :3]), _yaw_about_vertical(Wh[:3, :3])])
            actions[o.id] = teacher_action(centres, heads)
        targets.append(Target(h=h, actions=actions, dest=dest, conf=conf, image=f.rgb[t + h],
                              instance=f.instance[t + h], world_from_cam=f.world_from_cam[t + h]))
    return Prefix(seq.sid, t, state, targets)
