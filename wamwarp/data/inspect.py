"""``wamwarp inspect ROOT [--deep] [--json FILE]``: what a KITTI folder (tracking, raw or odometry) holds, validated.

JSON written (and printed as a table)::

    {"kind": "kitti_tracking" | "kitti_raw" | "kitti_odometry",
     "sequences": {ID: {"frames": int, "images": int, "labels": int, "tracks": {CLASS: int},
                        "mots_masks": int, "poses": int, "velodyne": int, "calib": bool,
                        "complete": bool, "problems": [str]}}}

``images`` counts camera-2 images; ``labels`` label rows other than DontCare; ``tracks`` distinct track ids per
class; ``mots_masks`` KITTI-MOTS rows other than class 10 (ignore); ``poses`` pose lines from whichever source
the reader uses (``poses_orbslam3/``, ``poses/``, oxts); for raw drives the id is the drive folder's name.

Every count comes from parsing what it counts: ``calib`` is true only for a calibration that parses and passes
the geometry checks; a file that does not parse is counted as 0 and named in ``problems``.  ``complete`` is
false when an interrupted write left the sequence marked (``.incomplete_SSSS``), when a ``wamwarp synth``
manifest (``synth_meta/SSSS.json``) disagrees with the files (missing, extra or resized: a mix of two runs), or
when any other problem was found.  ``--deep`` also decodes every MOTS RLE, image, depth png and velodyne scan
and checks the manifest's SHA-256 sums.  Exit status 1 when any sequence has a problem.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from .._io import atomic_write_text
from ._kitti_odometry import KittiOdometry
from .kitti import (KittiRaw, KittiTracking, TrackingSequence, incomplete_marker, read_depth_png, read_image,
                    read_velodyne)

__all__ = ["inspect_folder", "add_arguments", "run"]


def _summary(seq, *, deep: bool = False) -> dict:
    problems: list[str] = []

    def parsed(read, default=None):
        """``read()``, or ``default`` with the error (it names the file) recorded as a problem."""
        try:
            return read()
        except (ValueError, FileNotFoundError, OSError) as exc:
            problems.append(str(exc))
            return default

    labels = parsed(lambda: seq.labels)
    tracks: dict[str, int] = {}
    n_labels = 0
    if labels is not None:
        keep = labels.without_dontcare()
        n_labels = len(keep)
        for cls in sorted(set(keep.cls.tolist())):
            tracks[cls] = int(np.unique(keep.track_id[keep.cls == cls]).size)
    mots = parsed(lambda: seq.mots)
    calib_ok = bool(seq.has_calib) and parsed(lambda: seq.calib) is not None
    poses = parsed(lambda: seq.poses)
    frames = parsed(lambda: int(seq.frame_count), 0)
    if isinstance(seq, TrackingSequence):          # raw drives have neither markers nor manifests
        marker = incomplete_marker(seq.root, seq.sid)
        if marker.exists():
            problems.append(f"sequence {seq.sid} is incomplete: an interrupted write left {marker}")
        problems.extend(_manifest_problems(seq.root, seq.sid, deep=deep))
    if deep:
        problems.extend(_deep_problems(seq, mots))
    return {
        "frames": frames,
        "images": len(seq.image_frames(2)),
        "labels": int(n_labels),
        "tracks": tracks,
        "mots_masks": 0 if mots is None else int((~mots.is_ignore).sum()),
        "poses": 0 if poses is None else int(len(poses)),
        "velodyne": len(seq.velodyne_frames()),
        "calib": calib_ok,
        "complete": not problems,
        "problems": problems,
    }


def _manifest_problems(root: Path, sid: str, *, deep: bool) -> list[str]:
    """A ``wamwarp synth`` sequence's files against the manifest in ``synth_meta/SSSS.json`` (none: no checks)."""
    meta_path = root / "synth_meta" / f"{sid}.json"
    if not meta_path.is_file():
        return []
    try:
        manifest = json.loads(meta_path.read_text())["manifest"]
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):
        return [f"{meta_path}: not a wamwarp synth meta file with a manifest"]
    from .synthetic import SEQUENCE_DIRS, SEQUENCE_FILES

    on_disk = {f.relative_to(root).as_posix() for d in SEQUENCE_DIRS if (root / d / sid).is_dir()
               for f in (root / d / sid).iterdir()}
    on_disk |= {f"{d}/{name.format(sid=sid)}" for d, name in SEQUENCE_FILES
                if (root / d / name.format(sid=sid)).is_file() and not name.endswith(".json")}
    problems = []
    missing = sorted(set(manifest) - on_disk)
    extra = sorted(on_disk - set(manifest))
    if missing:
        problems.append(f"sequence {sid}: {len(missing)} file(s) of {meta_path.name}'s manifest missing "
                        f"(first: {root / missing[0]})")
    if extra:
        problems.append(f"sequence {sid}: {len(extra)} file(s) not in {meta_path.name}'s manifest "
                        f"(first: {root / extra[0]}): files of another run")
    for rel in sorted(set(manifest) & on_disk):
        size, digest = manifest[rel]
        f = root / rel
        if f.stat().st_size != size or (deep and hashlib.sha256(f.read_bytes()).hexdigest() != digest):
            problems.append(f"{f}: differs from {meta_path.name}'s manifest (a file of another run)")
            break
    return problems


def _deep_problems(seq, mots) -> list[str]:
    """Decode everything the folder holds: MOTS RLE rows, camera-2/3 images, depth pngs, velodyne scans.

    One problem per bad file (the reader's message names it); tracking sequences and raw drives alike."""
    readers = [mots.validate] if mots is not None else []
    for cam in (2, 3):
        readers += [lambda f=f, cam=cam: read_image(seq.image_path(f, cam)) for f in seq.image_frames(cam)]
    readers += [lambda f=f: read_velodyne(seq.velodyne_path(f)) for f in seq.velodyne_frames()]
    if isinstance(seq, TrackingSequence):       # exact depth of synthetic sequences
        depth_dir = seq.root / "depth_gt" / seq.sid
        readers += [lambda p=p: read_depth_png(p) for p in sorted(depth_dir.glob("*.png"))]
    problems = []
    for read in readers:
        try:
            read()
        except (ValueError, FileNotFoundError, OSError) as exc:
            problems.append(str(exc))
    return problems


def inspect_folder(root, *, deep: bool = False) -> dict:
    """The inspect JSON (a dict) for a KITTI tracking, raw or odometry folder; FileNotFoundError when it is none.

    ``deep``: also decode every MOTS RLE, image, depth png and scan, and check manifest checksums."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"inspect: folder not found: {root}")
    if (root / "sequences").is_dir() or root.name == "sequences":  # odometry (its poses/ looks like tracking's)
        odo = KittiOdometry(root)
        return {"kind": "kitti_odometry", "sequences": {s.sid: _summary(s, deep=deep) for s in odo}}
    try:
        ds = KittiTracking(root)
    except FileNotFoundError:
        ds = None
    if ds is not None:
        sids = sorted(set(ds.sequence_ids()) | {m.name.removeprefix(".incomplete_")
                                                 for m in ds.root.glob(".incomplete_*")})
        return {"kind": "kitti_tracking",
                "sequences": {sid: _summary(ds.sequence(sid, allow_incomplete=True), deep=deep)
                              if sid in ds.sequence_ids() else _marker_only(ds.root, sid) for sid in sids}}
    try:
        raw = KittiRaw(root)
    except FileNotFoundError:
        raise FileNotFoundError(f"inspect: {root} is neither a KITTI tracking folder (label_02/, calib/, image_02/, "
                                f"... or training/), a KITTI raw date/drive folder nor a KITTI odometry folder "
                                f"(sequences/)") from None
    return {"kind": "kitti_raw", "sequences": {d.did: _summary(d, deep=deep) for d in raw}}


def _marker_only(root: Path, sid: str) -> dict:
    """A sequence of which an interrupted write left only its marker."""
    return {"frames": 0, "images": 0, "labels": 0, "tracks": {}, "mots_masks": 0, "poses": 0, "velodyne": 0,
            "calib": False, "complete": False,
            "problems": [f"sequence {sid} is incomplete: an interrupted write left {incomplete_marker(root, sid)}"]}


def _table(report: dict) -> str:
    head = f"{'sequence':<28} {'frames':>6} {'images':>6} {'labels':>6} {'mots':>6} {'poses':>6} {'velo':>6} calib  tracks"
    lines = [f"kind: {report['kind']}", head]
    for sid, s in report["sequences"].items():
        tracks = ", ".join(f"{k}:{v}" for k, v in s["tracks"].items()) or "-"
        lines.append(f"{sid:<28} {s['frames']:>6} {s['images']:>6} {s['labels']:>6} {s['mots_masks']:>6} "
                     f"{s['poses']:>6} {s['velodyne']:>6} {str(s['calib']):<6} {tracks}")
    bad = [(sid, s) for sid, s in report["sequences"].items() if s.get("problems")]
    for sid, s in bad:
        lines += [f"problem {sid}: {msg}" for msg in s["problems"]]
    return "\n".join(lines)


def add_arguments(parser) -> None:
    parser.add_argument("root", help="a KITTI tracking folder (holding training/ or being it) or a KITTI raw "
                                     "date/drive folder")
    parser.add_argument("--json", metavar="FILE", help="also write the report as JSON to FILE")
    parser.add_argument("--deep", action="store_true", help="also decode every MOTS RLE, image, depth png and "
                                                            "velodyne scan, and check synth manifest checksums")


def run(args) -> int:
    from ..errors import UsageError

    if args.json and Path(args.json).is_dir():
        raise UsageError(f"--json: {args.json} is a folder; give a file name")
    report = inspect_folder(args.root, deep=args.deep)
    print(_table(report))
    if args.json:
        atomic_write_text(args.json, json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.json}")
    n_bad = sum(1 for s in report["sequences"].values() if s["problems"])
    if n_bad:
        print(f"inspect: {n_bad} sequence(s) with problems (listed above)")
    return 1 if n_bad else 0
