"""``wamwarp inspect ROOT [--json FILE]``: what a KITTI folder (tracking, raw or odometry) holds.

JSON written (and printed as a table)::

    {"kind": "kitti_tracking" | "kitti_raw" | "kitti_odometry",
     "sequences": {ID: {"frames": int, "images": int, "labels": int, "tracks": {CLASS: int},
                        "mots_masks": int, "poses": int, "velodyne": int, "calib": bool}}}

``images`` counts camera-2 images; ``labels`` label rows other than DontCare; ``tracks`` distinct track ids per
class; ``mots_masks`` KITTI-MOTS rows other than class 10 (ignore); ``poses`` pose lines from whichever source
the reader uses (``poses_orbslam3/``, ``poses/``, oxts); for raw drives the id is the drive folder's name.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .._io import atomic_write_text
from ._kitti_odometry import KittiOdometry
from .kitti import KittiRaw, KittiTracking

__all__ = ["inspect_folder", "add_arguments", "run"]


def _summary(seq) -> dict:
    labels = seq.labels
    tracks: dict[str, int] = {}
    n_labels = 0
    if labels is not None:
        keep = labels.without_dontcare()
        n_labels = len(keep)
        for cls in sorted(set(keep.cls.tolist())):
            tracks[cls] = int(np.unique(keep.track_id[keep.cls == cls]).size)
    mots = seq.mots
    return {
        "frames": int(seq.frame_count),
        "images": len(seq.image_frames(2)),
        "labels": int(n_labels),
        "tracks": tracks,
        "mots_masks": 0 if mots is None else int((~mots.is_ignore).sum()),
        "poses": 0 if seq.poses is None else int(len(seq.poses)),
        "velodyne": len(seq.velodyne_frames()),
        "calib": bool(seq.has_calib),
    }


def inspect_folder(root) -> dict:
    """The inspect JSON (a dict) for a KITTI tracking or raw folder; FileNotFoundError when it is neither."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"inspect: folder not found: {root}")
    if (root / "sequences").is_dir() or root.name == "sequences":  # odometry (its poses/ looks like tracking's)
        odo = KittiOdometry(root)
        return {"kind": "kitti_odometry", "sequences": {s.sid: _summary(s) for s in odo}}
    try:
        ds = KittiTracking(root)
    except FileNotFoundError:
        ds = None
    if ds is not None:
        return {"kind": "kitti_tracking", "sequences": {sid: _summary(ds.sequence(sid)) for sid in ds.sequence_ids()}}
    try:
        raw = KittiRaw(root)
    except FileNotFoundError:
        raise FileNotFoundError(f"inspect: {root} is neither a KITTI tracking folder (label_02/, calib/, image_02/, "
                                f"... or training/), a KITTI raw date/drive folder nor a KITTI odometry folder "
                                f"(sequences/)") from None
    return {"kind": "kitti_raw", "sequences": {d.did: _summary(d) for d in raw}}


def _table(report: dict) -> str:
    head = f"{'sequence':<28} {'frames':>6} {'images':>6} {'labels':>6} {'mots':>6} {'poses':>6} {'velo':>6} calib  tracks"
    lines = [f"kind: {report['kind']}", head]
    for sid, s in report["sequences"].items():
        tracks = ", ".join(f"{k}:{v}" for k, v in s["tracks"].items()) or "-"
        lines.append(f"{sid:<28} {s['frames']:>6} {s['images']:>6} {s['labels']:>6} {s['mots_masks']:>6} "
                     f"{s['poses']:>6} {s['velodyne']:>6} {str(s['calib']):<6} {tracks}")
    return "\n".join(lines)


def add_arguments(parser) -> None:
    parser.add_argument("root", help="a KITTI tracking folder (holding training/ or being it) or a KITTI raw "
                                     "date/drive folder")
    parser.add_argument("--json", metavar="FILE", help="also write the report as JSON to FILE")


def run(args) -> int:
    report = inspect_folder(args.root)
    print(_table(report))
    if args.json:
        atomic_write_text(args.json, json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
