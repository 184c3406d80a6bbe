"""World-model examples from real frames (KITTI): streamed reconstruction states and cue-based targets.

The synthetic examples (:mod:`training.world_data`) take s_t from the ground-truth lift and the targets from
exact part poses. On real data both come from perception, as the paper's training does:

* **state** s_t: the streaming reconstruction of the frames ≤ t (:class:`wamwarp.evaluation.reconstruction_source.
  ReconstructionSource`: the same source ``wamwarp eval-future`` predicts from, so W trains on the states it will
  be run on), objects with fewer than 2 splats dropped (W needs 2);
* **3D correspondences** x_j → x_j + f_j for every object splat, by chaining the flow cue (DIS) and the depth
  cue frame by frame: the splat's mean is projected into frame s; where it is the visible surface of its own
  object there (the depth cue within ``max(5 % of z, 0.3 m)`` of the splat's depth and the mask's id its
  object's), the flow there (bilinear) and the depth at the landing pixel of frame s + 1, inside the same object's
  mask, lift it into frame s + 1; ``q_j`` = the product over the steps of the photometric agreement
  exp(−|I_s(p) − I_{s+1}(p')| / 0.05) (the reconstruction's own correspondence confidence), 0 where a step
  fails (occluded, out of the image, no depth, flow inconsistent forward–backward, left the mask);
* **teacher actions** in the engine's convention (a transform about the object centre c, the mean of its
  active splats): the confidence-weighted rigid fit (Kabsch) of the object's correspondences, refitted without
  the outliers (:func:`robust_rigid_fit`), gives R, t; the translation is R·c + t − c, yaw = R's rotation about
  the vertical, roll = pitch = 0 — the synthetic teacher's "displacement of c under the body's motion" with the
  body's motion estimated. Correspondences farther than ``GROSS_ERROR_M`` (and 5 × the inliers' median) from
  that motion get q = 0 (flow or depth across the silhouette); articulation within it stays. An object with
  fewer than ``min_matches`` agreeing correspondences at some horizon has no teacher and is left out of the
  prefix (its pixels then lie outside the photometric losses' object masks);
* the target image I_{t+h}, the ego pose at t + h and the mask provider's instances at t + h.

:func:`build_real_prefixes` streams a sequence once; :func:`save_real_prefixes` writes them as a folder that
``wamwarp train-world --data / --extra-data`` reads (``world_data.json`` marks it), all or nothing;
:func:`load_real_prefixes` reads one back without executing code.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from wamwarp.errors import UsageError
from wamwarp.reconstruction.reconstructor import PHOTO_SCALE  # the reconstruction's exp(−|ΔI| / 0.05)

from .world_data import Prefix, Target, keep_objects, teacher_action

__all__ = ["chain_correspondences", "chain_correspondence_steps", "rigid_fit", "build_real_prefixes",
           "save_real_prefixes", "load_real_prefixes", "is_real_data", "robust_rigid_fit", "MARKER"]

MARKER = "world_data.json"
FORMAT = "wamwarp-world-data-real/1"
MIN_MATCHES = 8


def chain_correspondence_steps(seq, points: np.ndarray, track_ids, t: int, h: int):
    """Carry world points ``[n, 3]`` of objects ``track_ids`` (one id, or ``[n]``) from frame ``t`` through the
    flow and depth cues of ``seq`` (an :class:`~wamwarp.reconstruction.ObservedSequence`), one frame at a time up
    to ``t + h``. Yields, after each step, ``dest [n, 3]`` (world, metres; the start where a step failed) and the
    confidence ``q [n]`` in [0, 1] (0 where a step failed; see the module docstring)."""
    from wamwarp.perception.geometry import sample_bilinear, sample_nearest

    if h < 1:
        raise ValueError(f"h: must be ≥ 1, got {h}")
    x = np.asarray(points, np.float64).reshape(-1, 3).copy()
    q = np.ones(len(x))
    ids = np.broadcast_to(np.asarray(track_ids), (len(x),))
    W, H = seq.size

    def inside(xy):  # pixel-index coordinates (pixel centres at integers)
        return np.isfinite(xy).all(1) & (xy[:, 0] >= -0.5) & (xy[:, 0] < W - 0.5) & (xy[:, 1] >= -0.5) & \
            (xy[:, 1] < H - 0.5)

    for s in range(t, t + h):
        cam_n, dm_s, dm_n, fl = seq.camera(s + 1), seq.depth(s), seq.depth(s + 1), seq.flow(s, s + 1)
        uv, z = seq.camera(s).project(x)  # pixel centres at integer + ½
        xy = np.nan_to_num(uv - 0.5)
        d_s = sample_nearest(dm_s.depth, xy)
        ok = (q > 0) & inside(uv - 0.5) & (z > 0) & sample_nearest(dm_s.valid, xy)
        ok &= np.abs(d_s - z) <= np.maximum(0.05 * z, 0.3)  # the visible surface there, not occluded
        ok &= (sample_nearest(seq.masks(s).ids, xy) == ids) & sample_nearest(fl.valid, xy)
        xy2 = xy + sample_bilinear(fl.flow, xy).astype(np.float64)
        ok &= inside(xy2)
        xy2 = np.nan_to_num(xy2)
        ok &= sample_nearest(dm_n.valid, xy2) & (sample_nearest(seq.masks(s + 1).ids, xy2) == ids)
        x_next = cam_n.unproject(xy2 + 0.5, sample_nearest(dm_n.depth, xy2))
        photo = np.exp(-np.abs(sample_nearest(seq.image(s), xy) - sample_nearest(seq.image(s + 1), xy2)).mean(-1)
                       / PHOTO_SCALE)
        q = np.where(ok, q * photo, 0.0)
        x = np.where(ok[:, None], x_next, x)
        yield x, q


def chain_correspondences(seq, points: np.ndarray, track_ids, t: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """``dest``, ``q`` at ``t + h`` of :func:`chain_correspondence_steps`."""
    for dest, q in chain_correspondence_steps(seq, points, track_ids, t, h):
        pass
    return dest, q


def rigid_fit(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares rotation ``R [3, 3]`` and translation ``t [3]`` with ``dst ≈ R·src + t``
    (Kabsch with the reflection fixed); ``src``, ``dst`` ``[n, 3]``, weights ``w [n]`` ≥ 0 with a positive sum."""
    w = np.asarray(w, np.float64)
    if not (w.sum() > 0):
        raise ValueError("w: the weights must have a positive sum")
    ws = w / w.sum()
    mu_s, mu_d = ws @ src, ws @ dst
    C = ((dst - mu_d) * ws[:, None]).T @ (src - mu_s)
    U, _, Vt = np.linalg.svd(C)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ D @ Vt
    return R, mu_d - R @ mu_s


def robust_rigid_fit(src: np.ndarray, dst: np.ndarray, w: np.ndarray, *, rounds: int = 3,
                     floor_m: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`rigid_fit` with outliers left out: refitted ``rounds`` times on the correspondences whose residual
    is at most max(3 × the inliers' median residual, ``floor_m``). Returns ``R``, ``t`` and the inlier mask
    ``[n]`` (the correspondences with weight 0 are never inliers)."""
    inlier = np.asarray(w) > 0
    R, t = rigid_fit(src, dst, np.where(inlier, w, 0.0))
    for _ in range(rounds):
        r = np.linalg.norm(src @ R.T + t - dst, axis=1)
        new = (np.asarray(w) > 0) & (r <= max(3.0 * float(np.median(r[inlier])), floor_m))
        if new.sum() < 3 or (new == inlier).all():
            break
        inlier = new
        R, t = rigid_fit(src, dst, np.where(inlier, w, 0.0))
    return R, t, inlier


# A correspondence this far (metres) from the object's rigid motion, and farther than 5 × the inliers' median, is
# taken for a gross error (flow or depth across the object's silhouette) and gets confidence 0; closer ones
# stay, articulation included (a limb moves ≤ ~0.5 m against the body in 0.3 s).
GROSS_ERROR_M = 1.0


def _object_target(means: np.ndarray, dest: np.ndarray, q: np.ndarray, centre: np.ndarray, min_matches: int):
    """(dest ``[n, 3]``, conf ``[n]``, teacher action 6-vector) of one object from its chained correspondences
    ``dest``, ``q``, or None when fewer than ``min_matches`` of them agree on a rigid motion (no teacher)."""
    from wamwarp.lift import _yaw_about_vertical

    if (q > 0).sum() < min_matches:
        return None
    R, tr, inlier = robust_rigid_fit(means, dest, q)
    if inlier.sum() < min_matches:
        return None
    r = np.linalg.norm(means @ R.T + tr - dest, axis=1)
    gross = r > max(GROSS_ERROR_M, 5.0 * float(np.median(r[inlier])))
    q = np.where(gross, 0.0, q)
    action = teacher_action(np.stack([centre, R @ centre + tr]), np.array([0.0, _yaw_about_vertical(R)]))
    return np.where(q[:, None] > 0, dest, means), q, action


def _prefix(seq, state, t: int, horizons, min_matches: int) -> Prefix | None:
    """The prefix at ``t``: objects without a teacher action at some horizon left out (None if none is left).
    Every object splat is chained once, all objects together, to ``t + max(horizons)``."""
    from wamwarp.engine import _object_pivots

    means = state.dynamic.means.numpy().astype(np.float64)
    pivots = _object_pivots(state)
    ids = np.concatenate([np.full(o.splat_count, o.id) for o in state.objects])
    chained = {}
    for h, step in enumerate(chain_correspondence_steps(seq, means, ids, t, max(horizons)), start=1):
        if h in horizons:
            chained[h] = step
    per_object = {}
    for k, o in enumerate(state.objects):
        rows = slice(o.splat_start, o.splat_start + o.splat_count)
        res = [_object_target(means[rows], chained[h][0][rows], chained[h][1][rows], pivots[k], min_matches)
               for h in horizons]
        if all(r is not None for r in res):
            per_object[o.id] = res
    kept = [o for o in state.objects if o.id in per_object]
    if not kept:
        return None
    state = keep_objects(state, kept, None, seed=[t])
    targets = []
    for i, h in enumerate(horizons):
        parts = [per_object[o.id][i] for o in kept]  # keep_objects keeps the objects' order and their rows
        targets.append(Target(h=h, actions={o.id: p[2] for o, p in zip(kept, parts)},
                              dest=np.concatenate([p[0] for p in parts]), conf=np.concatenate([p[1] for p in parts]),
                              image=seq.image(t + h), instance=np.asarray(seq.masks(t + h).ids, np.int32),
                              world_from_cam=seq.world_from_cam(t + h)))
    return Prefix(f"{seq.kind}:{seq.name}", t, state, targets)


def build_real_prefixes(source, points, horizons=(1, 2, 3), *, max_object_splats: int | None = None,
                        min_matches: int = MIN_MATCHES, progress=None) -> list[Prefix]:
    """Stream ``source`` (a :class:`~wamwarp.evaluation.reconstruction_source.ReconstructionSource`) through its
    frames and build one :class:`~training.world_data.Prefix` per prediction point in ``points`` (each t with
    t + max(horizons) among the frames). ``max_object_splats`` keeps a seeded random subset of each larger
    object's splats; ``progress(t)`` is called after each point."""
    seq = source.seq
    frames = list(source.frames)
    horizons = tuple(int(h) for h in horizons)
    if not horizons or min(horizons) < 1:
        raise UsageError(f"--horizons: every horizon must be ≥ 1, got {horizons}")
    points = sorted(int(t) for t in points)
    bad = [t for t in points if t not in frames or t + max(horizons) > frames[-1]]
    if bad:
        raise UsageError(f"points: {bad} do not leave {max(horizons)} frames after them within {frames[0]}-{frames[-1]}")
    out, todo = [], list(points)
    for t in frames:
        if not todo:
            break
        source.observe(t)
        if t != todo[0]:
            continue
        todo.pop(0)
        state = source.state(t)
        keep = [o for o in state.objects if o.splat_count >= 2]
        prefix = _prefix(seq, keep_objects(state, keep, max_object_splats, seed=[t]), t, horizons, min_matches)
        if prefix is not None:
            out.append(prefix)
        if progress is not None:
            progress(t)
    return out


def is_real_data(folder) -> bool:
    """Whether ``folder`` was written by :func:`save_real_prefixes`."""
    return (Path(folder) / MARKER).is_file()


def save_real_prefixes(prefixes, out, *, description: dict) -> Path:
    """Write ``prefixes`` under ``out`` (must not exist yet, or be a folder of this format, which is replaced):
    ``t_NNNNNN/scene/`` (:func:`wamwarp.reconstruction.save_scene`), ``t_NNNNNN/targets.safetensors`` and ``world_data.json``
    (the format, the points, the horizons, ``description``). Written into a temporary sibling folder that is
    renamed into place at the end: a reader sees the whole dataset or none of it."""
    from safetensors.numpy import save_file

    from wamwarp.reconstruction.scene_io import save_scene

    out = Path(out)
    if out.exists() and not is_real_data(out):
        raise UsageError(f"--out: {out} exists and is not a world-data folder; choose a new folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        index = []
        for p in prefixes:
            d = tmp / f"t_{p.t:06d}"
            save_scene(p.state, d / "scene")
            arrays = {}
            for tg in p.targets:
                ids = sorted(tg.actions)
                arrays.update({f"h{tg.h}/dest": tg.dest, f"h{tg.h}/conf": tg.conf, f"h{tg.h}/image": tg.image,
                               f"h{tg.h}/instance": tg.instance, f"h{tg.h}/world_from_cam": tg.world_from_cam,
                               f"h{tg.h}/action_ids": np.asarray(ids, np.int64),
                               f"h{tg.h}/actions": np.asarray([tg.actions[i] for i in ids], np.float64).reshape(-1, 6)})
            save_file({k: np.ascontiguousarray(v) for k, v in arrays.items()}, str(d / "targets.safetensors"))
            index.append({"sid": p.sid, "t": p.t, "horizons": [tg.h for tg in p.targets]})
        (tmp / MARKER).write_text(json.dumps({"format": FORMAT, "prefixes": index, **description}, indent=1))
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def load_real_prefixes(folder, horizons=None) -> list[Prefix]:
    """Read a folder of :func:`save_real_prefixes` back (safetensors + JSON only). ``horizons``: keep those
    targets, each of which every prefix must have (an error names the first prefix without one)."""
    from safetensors.numpy import load_file

    from wamwarp.reconstruction.scene_io import load_scene

    folder = Path(folder)
    try:
        doc = json.loads((folder / MARKER).read_text())
    except (OSError, ValueError) as exc:
        raise UsageError(f"--data: cannot read {folder / MARKER} ({exc})") from None
    if doc.get("format") != FORMAT:
        raise UsageError(f"--data: {folder / MARKER} is format {doc.get('format')!r}, expected {FORMAT!r}")
    out = []
    for entry in doc["prefixes"]:
        d = folder / f"t_{int(entry['t']):06d}"
        want = list(entry["horizons"]) if horizons is None else [int(h) for h in horizons]
        missing = [h for h in want if h not in entry["horizons"]]
        if missing:
            raise UsageError(f"--horizons: {d} has targets for h = {entry['horizons']}, not {missing}")
        try:
            arrays = load_file(str(d / "targets.safetensors"))
        except (OSError, ValueError, RuntimeError) as exc:
            raise UsageError(f"--data: cannot read {d / 'targets.safetensors'} ({exc})") from None
        state = load_scene(d / "scene")
        targets = []
        for h in want:
            try:
                ids, acts = arrays[f"h{h}/action_ids"], arrays[f"h{h}/actions"]
                targets.append(Target(h=h, actions={int(i): a for i, a in zip(ids, acts)}, dest=arrays[f"h{h}/dest"],
                                      conf=arrays[f"h{h}/conf"], image=arrays[f"h{h}/image"],
                                      instance=arrays[f"h{h}/instance"], world_from_cam=arrays[f"h{h}/world_from_cam"]))
            except KeyError as exc:
                raise UsageError(f"--data: {d / 'targets.safetensors'} lacks {exc}") from None
            if len(targets[-1].dest) != state.dynamic.count:
                raise UsageError(f"--data: {d} holds {len(targets[-1].dest)} correspondences for "
                                 f"{state.dynamic.count} object splats")
        out.append(Prefix(entry["sid"], int(entry["t"]), state, targets))
    return out


# ---------------------------------------------------------------------------------------------- the command
def add_arguments(p) -> None:
    from wamwarp._cli_args import add_sequence_arguments, add_streaming_arguments

    add_sequence_arguments(p)
    p.add_argument("--out", required=True, type=Path, help="output folder (written whole at the end)")
    p.add_argument("--horizons", default="1,2,3", help="comma-separated horizons in frames (default 1,2,3)")
    p.add_argument("--warmup", type=int, default=8, help="frames observed before the first prefix (default 8)")
    p.add_argument("--every", type=int, default=2, help="frames between prefixes (default 2)")
    add_streaming_arguments(p, point="each prefix's state")
    p.add_argument("--max-object-splats", type=int, default=None,
                   help="keep a seeded random subset of each larger object's splats")
    p.add_argument("--min-matches", type=int, default=MIN_MATCHES,
                   help=f"correspondences an object needs for its teacher action from the rigid fit (default "
                        f"{MIN_MATCHES}; fewer at some horizon: the object is left out of the prefix)")


def run(args) -> int:
    import sys
    import time

    from tqdm import tqdm

    from wamwarp._cli_args import parse_frames
    from wamwarp._io import check_writable_dir
    from wamwarp.demo import _parse_horizons, _parse_size
    from wamwarp.evaluation.future import prediction_points
    from wamwarp.evaluation.reconstruction_source import open_reconstruction_source

    horizons = _parse_horizons(args.horizons)
    frames = parse_frames(args.frames)
    size = _parse_size(args.size) if args.size else None
    for name in ("iterations", "max_object_splats", "min_object_pixels"):
        v = getattr(args, name)
        if v is not None and v < (0 if name == "iterations" else 1):
            raise UsageError(f"--{name.replace('_', '-')}: must be ≥ {0 if name == 'iterations' else 1}, got {v}")
    if args.min_matches < 3:
        raise UsageError(f"--min-matches: a rigid fit needs ≥ 3 correspondences, got {args.min_matches}")
    points = [t for t in prediction_points(frames, warmup=args.warmup, stride=args.every, horizons=horizons)
              if t + max(horizons) <= frames[1]]
    out = Path(args.out)
    if out.exists() and not is_real_data(out):
        raise UsageError(f"--out: {out} exists and is not a world-data folder; choose a new folder")
    check_writable_dir(out.parent if str(out.parent) else Path("."), arg="--out")
    t0 = time.time()
    source = open_reconstruction_source(args.data, drive=args.drive, sequence=args.sequence, frames=frames,
                                        size=size, iterations=args.iterations,
                                        min_object_pixels=args.min_object_pixels)
    print(f"world-data: {source.name}; {len(points)} prefixes at t = {points}, horizons {list(horizons)}", flush=True)
    with tqdm(total=len(points), desc="world-data", unit="prefix", file=sys.stderr) as bar:
        prefixes = build_real_prefixes(source, points, horizons, max_object_splats=args.max_object_splats,
                                       min_matches=args.min_matches,
                                       progress=lambda t: (bar.update(1), bar.set_postfix_str(f"t={t}")))
    stats = _statistics(prefixes)
    save_real_prefixes(prefixes, out, description={
        "data": str(Path(args.data).resolve()), "drive": args.drive, "sequence": args.sequence,
        "frames": list(frames), "size": list(source.seq.size), "providers": source.providers,
        "iterations": args.iterations, "min_matches": args.min_matches, "statistics": stats,
        "seconds": round(time.time() - t0, 1)})
    print(f"world-data: wrote {len(prefixes)} prefixes to {out} in {time.time() - t0:.0f} s; per horizon, the "
          f"share of object splats with a correspondence: {stats['matched_share']}", flush=True)
    return 0


def _statistics(prefixes) -> dict:
    """Objects, splats and the share of splats with a correspondence (q > 0) per horizon."""
    share: dict = {}
    for p in prefixes:
        for tg in p.targets:
            share.setdefault(str(tg.h), []).append(float((tg.conf > 0).mean()) if len(tg.conf) else 0.0)
    return {"prefixes": len(prefixes), "objects": sum(len(p.state.objects) for p in prefixes),
            "object_splats": sum(p.state.dynamic.count for p in prefixes),
            "matched_share": {h: round(float(np.mean(v)), 3) for h, v in share.items()}}
