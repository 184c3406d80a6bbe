"""KITTI-tracking trajectories → policy training / evaluation samples.

Frames (see ``wamwarp.data.kitti``): labels give the box *bottom* centre in the rectified camera-0 frame; the
ORB-SLAM3 poses (``poses_orbslam3``, stereo on image_02/03) are ``world_from_cam`` of camera 2 with pose 0 = identity.
A box centre in world coordinates is therefore

    c_world(n) = P_n · cam2_from_rect · (location − (0, h/2, 0))        (y down: the centre is h/2 above the bottom)

and the ego "centre" is the camera-2 centre P_n[:3, 3]. Every labelled track except DontCare is an actor (all
classes, parked cars included), with confidence 1.

One *sample* = (sequence, frame t) for 1 ≤ t ≤ N−2: the actors observed at t (plus the ego) with their latest ≤ 8
observations, and teacher targets for every horizon h = 1..5 that the sequence still covers (t + h ≤ N−1). An
epoch of training visits every sample once, with one horizon drawn per sample (see ``train_policy``).
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from wamwarp.models.policy import ActorTrack, PolicyConfig, SceneSample, build_scene_sample, teacher_targets

__all__ = ["parse_sequences", "SequenceTracks", "load_sequence", "PolicySample", "build_samples", "MAX_HORIZON"]

MAX_HORIZON = 5


def parse_sequences(spec: str) -> list[str]:
    """``"0000-0012"``, ``"13-15"``, ``"0,3,7-9"`` → zero-padded sequence ids (ValueError on a bad spec)."""
    out: list[str] = []
    for part in str(spec).split(","):
        part = part.strip()
        if not part:
            continue
        m = re.fullmatch(r"(\d+)(?:\s*-\s*(\d+))?", part)
        if not m:
            raise ValueError(f"--sequences: cannot parse {part!r} (use e.g. 0000-0012 or 0,3,5-7)")
        a = int(m.group(1))
        b = int(m.group(2)) if m.group(2) else a
        if b < a:
            raise ValueError(f"--sequences: empty range {part!r}")
        out.extend(f"{i:04d}" for i in range(a, b + 1))
    if not out:
        raise ValueError(f"--sequences: no sequence in {spec!r}")
    return list(dict.fromkeys(out))


@dataclass
class SequenceTracks:
    """World-frame actor tracks of one sequence: poses [N, 4, 4] world_from_cam2, tracks {track_id: ActorTrack},
    classes {track_id: str}."""

    sid: str
    poses: np.ndarray
    tracks: dict
    classes: dict


def load_sequence(root, sid: str) -> SequenceTracks:
    """Read labels, calibration and poses of one KITTI tracking sequence and lift every track to world."""
    from wamwarp.data.kitti import KittiTracking

    ds = KittiTracking(root)
    try:
        seq = ds.sequence(sid)
    except KeyError as exc:
        raise ValueError(f"--sequences: {exc.args[0]}") from None
    labels = seq.labels
    if labels is None:
        raise FileNotFoundError(f"{root}: sequence {sid} has no label_02/{sid}.txt")
    poses = seq.poses
    if poses is None:
        raise FileNotFoundError(f"{root}: sequence {sid} has no camera poses (poses_orbslam3/, poses/ or oxts/)")
    cam2_from_rect = seq.calib.cam2_from_rect()
    lab = labels.without_dontcare()
    N = len(poses)
    inside = lab.frame < N
    if not inside.all():
        warnings.warn(f"{labels.path}: {int((~inside).sum())} label rows beyond the {N} poses are ignored")
        lab = lab.select(inside)
    c_rect = lab.centers()
    c_cam2 = c_rect + cam2_from_rect[:3, 3]
    P = poses[lab.frame]
    c_world = np.einsum("nij,nj->ni", P[:, :3, :3], c_cam2) + P[:, :3, 3]
    tracks, classes = {}, {}
    for tid in lab.track_ids():
        rows = np.nonzero(lab.track_id == tid)[0]
        order = np.argsort(lab.frame[rows], kind="stable")
        rows = rows[order]
        frames = lab.frame[rows]
        if np.any(np.diff(frames) <= 0):
            raise ValueError(f"{labels.path}: track {tid} has two labels in one frame")
        tracks[int(tid)] = ActorTrack(frames=frames, centers=c_world[rows], confidence=1.0)
        classes[int(tid)] = str(lab.cls[rows[0]])
    return SequenceTracks(sid=sid, poses=poses, tracks=tracks, classes=classes)


@dataclass
class PolicySample:
    """One (sequence, t) training/evaluation sample.

    scene: the policy input; per_step [5, A, 6] teacher Φ_h⁻¹(a) for h = 1..5 (model frame); action [5, A, 6] the
    cumulative teacher; dim_mask [5, A, 6] χ; supervised [5, A]; confidence [A]; max_h: largest covered horizon.
    """

    sid: str
    t: int
    scene: SceneSample
    per_step: np.ndarray
    action: np.ndarray
    dim_mask: np.ndarray
    supervised: np.ndarray
    confidence: np.ndarray
    max_h: int


def build_samples(seq: SequenceTracks, cfg: PolicyConfig) -> list[PolicySample]:
    """Every (t, actors observed at t) sample of a sequence, t = 1..N−2, with targets for h = 1..5."""
    N = len(seq.poses)
    horizons = list(range(1, MAX_HORIZON + 1))
    by_frame: dict[int, list] = {}
    for tid, tr in seq.tracks.items():
        for f in tr.frames:
            by_frame.setdefault(int(f), []).append(tid)
    out = []
    for t in range(1, N - 1):
        tracks = {tid: seq.tracks[tid] for tid in by_frame.get(t, [])}
        scene = build_scene_sample(tracks, seq.poses, t, cfg)
        tg = teacher_targets(scene, tracks, seq.poses, t, horizons, cfg)
        conf = np.array([1.0 if e else tracks[a].confidence for a, e in zip(scene.actor_ids, scene.is_ego)])
        out.append(PolicySample(sid=seq.sid, t=t, scene=scene, per_step=tg["per_step"].astype(np.float32),
                                action=tg["action"], dim_mask=tg["dim_mask"].astype(np.float32),
                                supervised=tg["supervised"], confidence=conf.astype(np.float32),
                                max_h=min(MAX_HORIZON, N - 1 - t)))
    return out


def load_samples(root, sids, cfg: PolicyConfig) -> tuple[list[PolicySample], dict[str, SequenceTracks]]:
    """Samples of several sequences (in order) and their tracks."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"--data: folder not found: {root}")
    seqs = {sid: load_sequence(root, sid) for sid in sids}
    samples = [s for sid in sids for s in build_samples(seqs[sid], cfg)]
    return samples, seqs
