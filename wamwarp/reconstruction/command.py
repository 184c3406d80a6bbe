"""``wamwarp reconstruct``: past 4DGS reconstruction of observed frames, batch or streaming.

    wamwarp reconstruct --data ROOT (--drive NAME | --sequence ID) --frames A-B [--size WxH] --out DIR
                        [--iterations N] [--time-budget MIN] [--resume] [--static] [--streaming]
                        [--cues auto|exact|estimated] [--lpips-weights FILE] [--no-camera-fit] [--exposure-fit]

Each frame's camera pose is fitted with the Gaussians unless ``--no-camera-fit``; pixels without depth get one
triangulated from the flow to the frame of widest baseline within 5 (any frame in batch mode, an earlier one in
streaming mode).

Writes under ``--out`` (every file atomically; ``metrics.json`` last):

* ``scene/`` — the fitted :class:`~wamwarp.scene.SceneState` at the last frame (:func:`save_scene` layout);
* ``renders/frame_NNNNNN.png`` — the 8-bit render of every observed frame at the evaluation size;
* ``grid.png`` — GT | render | error (×4) for a few frames;
* ``metrics.json`` — per frame and mean ± std: PSNR, SSIM, LPIPS (``"unavailable"`` without weights), and
  dyn-PSNR / dyn-SSIM inside the dynamic-object masks; iterations, Gaussian counts, wall time per stage,
  providers, load average; in streaming mode the PSNR of each newly added frame after its refinement and the
  seconds per frame;
* ``reconstruction.rrd`` — a rerun recording of the fitted state (static bank, objects, cameras, renders);
* ``checkpoint/`` — the fit's state every few hundred iterations (safetensors + JSON) with the job's
  description; ``--resume`` continues from it and refuses a different job (data, frames, size, settings).

Batch mode adds every frame (initialisation), then refines ``--iterations`` (default 150 per frame) over all of
them; ``--streaming`` adds frames one at a time, each followed by ``--iterations`` / frames refinement
iterations (half on the new frame).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from .._cli_args import add_sequence_arguments, parse_frames
from .._io import atomic_write_bytes, atomic_write_json, check_writable_dir
from ..errors import UsageError

__all__ = ["add_arguments", "run"]

_CHECKPOINT_EVERY = 300


def add_arguments(p) -> None:
    add_sequence_arguments(p)
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--iterations", type=int, help="fitting iterations in total (default 150 per frame)")
    p.add_argument("--time-budget", type=float, metavar="MIN",
                   help="stop fitting after MIN minutes of fitting (batch: initialisation not counted; streaming: "
                        "adding frames counted)")
    p.add_argument("--resume", action="store_true", help="continue from --out/checkpoint (same job only)")
    p.add_argument("--static", action="store_true", help="static-3DGS ablation: no object decomposition")
    p.add_argument("--streaming", action="store_true", help="add frames one at a time, refining after each")
    p.add_argument("--cues", default="auto", choices=("auto", "exact", "estimated"),
                   help="synthetic data: exact ground-truth cues or estimated ones (default auto = exact there)")
    p.add_argument("--lpips-weights", type=Path, help="LPIPS AlexNet weights file (see wamwarp.metrics.LPIPS)")
    p.add_argument("--no-camera-fit", action="store_true",
                   help="keep the provider's camera poses (default: fit each frame's pose with the Gaussians, the "
                        "first frame being the reference)")
    p.add_argument("--exposure-fit", action="store_true",
                   help="fit each frame's exposure (per-channel gain and bias; the first frame is the reference)")
    p.add_argument("--stride", type=int, default=1, help="one initial Gaussian per stride×stride pixels (default 1)")
    p.add_argument("--no-rrd", action="store_true", help="skip the rerun recording")


def _parse_size(text: str | None):
    if text is None:
        return None
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise UsageError(f"--size: expected WxH like 621x188, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise UsageError(f"--size: width and height must be positive, got {text!r}")
    return w, h


def _job(args, config, frames, size) -> dict:
    """What identifies the job: a resumed run must match it exactly."""
    return {"data": str(args.data.resolve()), "drive": args.drive, "sequence": args.sequence,
            "frames": list(frames), "size": list(size) if size else None, "cues": args.cues,
            "streaming": bool(args.streaming), "iterations": int(args.iterations_total),
            "config": asdict(config)}


def _fingerprint(job: dict) -> str:
    return hashlib.sha256(json.dumps(job, sort_keys=True).encode()).hexdigest()[:16]


# ------------------------------------------------------------------------------------ checkpoints
def _save_checkpoint(rec, ck: Path, job: dict, progress: dict) -> None:
    from safetensors.torch import save

    from .reconstructor import checkpoint_data

    tensors, doc = checkpoint_data(rec)
    ck.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(ck / "state.safetensors", save(tensors))
    atomic_write_json(ck / "checkpoint.json", {"job": job, "fingerprint": _fingerprint(job), "progress": progress,
                                               "reconstructor": doc})


def _load_checkpoint(rec, ck: Path, job: dict) -> dict:
    from safetensors.torch import load_file

    from .reconstructor import restore_checkpoint

    path = ck / "checkpoint.json"
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise UsageError(f"{path}: unreadable checkpoint ({exc})") from None
    if doc.get("fingerprint") != _fingerprint(job):
        old = doc.get("job", {})
        diff = sorted(k for k in set(old) | set(job) if old.get(k) != job.get(k))
        raise UsageError(f"--resume: {ck} belongs to a different job (differs in {', '.join(diff) or 'format'}); "
                         f"use another --out or the same arguments")
    try:
        tensors = load_file(str(ck / "state.safetensors"))
    except Exception as exc:  # safetensors' own error types
        raise UsageError(f"{ck / 'state.safetensors'}: unreadable checkpoint ({exc})") from None
    restore_checkpoint(rec, tensors, doc["reconstructor"])
    return doc["progress"]


# ------------------------------------------------------------------------------------ outputs
def _png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    ok, buf = cv2.imencode(".png", (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)[..., ::-1])
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, buf.tobytes())


def _mean_std(values) -> dict:
    v = [x for x in values if x is not None and np.isfinite(x)]
    return {"mean": float(np.mean(v)) if v else None, "std": float(np.std(v)) if v else None, "n": len(v)}


def evaluate(rec, *, out: Path | None = None, lpips=None) -> dict:
    """Render every reconstructed frame and score it (per frame and mean ± std); write renders when ``out``."""
    from ..evaluation.scoring import score_prediction  # the scores eval-future reports, the same way

    rows, renders = [], {}
    for t in rec.frames:
        res, _, _ = rec.render_frame(t)
        img = res.rgb.detach().clamp(0, 1).numpy().astype(np.float64)
        gt = rec.seq.image(t).astype(np.float64)
        dyn = rec.seq.masks(t).ids >= 0
        sc = score_prediction(img, gt, dyn, lpips)
        row = {"frame": t, "psnr": sc["psnr"], "ssim": sc["ssim"],
               "lpips": sc["lpips"] if lpips is not None else "unavailable", "dyn_pixels": int(dyn.sum()),
               "dyn_psnr": sc["dyn_psnr"], "dyn_lpips": sc["dyn_lpips"] if lpips is not None else "unavailable"}
        rows.append(row)
        renders[t] = img
        if out is not None:
            _png(out / "renders" / f"frame_{t:06d}.png", img)
    summary = {k: _mean_std([r[k] for r in rows if r[k] is not None]) for k in ("psnr", "ssim", "dyn_psnr")}
    for k in ("lpips", "dyn_lpips"):
        summary[k] = (_mean_std([r[k] for r in rows if r[k] is not None]) if lpips is not None else "unavailable")
    return {"frames": rows, "summary": summary, "renders": renders}


def _grid(rec, renders: dict) -> np.ndarray:
    frames = rec.frames
    pick = sorted({frames[0], frames[len(frames) // 2], frames[-1]})
    rows = []
    for t in pick:
        gt = rec.seq.image(t)
        err = np.clip(np.abs(renders[t] - gt) * 4, 0, 1)
        rows.append(np.concatenate([gt, renders[t], err], 1))
    return np.concatenate(rows, 0)


def _write_rrd(rec, state, path: Path, renders: dict) -> None:
    from ..viz.rerun_log import RolloutRecorder

    with RolloutRecorder(path, app_id="wamwarp-reconstruct") as r:
        r.log_gaussians("world/static", state.static, static=True)
        for t in rec.frames:
            r.set_time(t)
            cam = rec.camera(t)  # with the fitted correction (camera_fit)
            r.log_camera("world/cameras/observed", cam.K, cam.width, cam.height, cam.world_from_cam,
                         image=rec.seq.image(t))
            r.log_image("images/render", renders[t])
            st = rec.state(t)
            for o in st.objects:
                block = st.dynamic.subset(np.arange(o.splat_start, o.splat_start + o.splat_count))
                r.log_gaussians(f"world/objects/{o.id}", block)
            for oid, tr in st.trajectories.items():
                r.log_trajectory(f"world/trajectories/{oid}/past", tr.centers)


# ------------------------------------------------------------------------------------ the job
def run(args) -> int:
    import torch
    from tqdm import tqdm

    from .reconstructor import ReconstructionConfig, Reconstructor
    from .scene_io import save_scene
    from .sequence import open_sequence

    t_all = time.perf_counter()
    # ---- every check before long work
    frames = parse_frames(args.frames)
    size = _parse_size(args.size)
    if args.iterations is not None and args.iterations < 0:
        raise UsageError(f"--iterations: must be ≥ 0, got {args.iterations}")
    if args.time_budget is not None and not args.time_budget > 0:
        raise UsageError(f"--time-budget: must be > 0 minutes, got {args.time_budget}")
    if args.lpips_weights is not None and not args.lpips_weights.is_file():
        raise UsageError(f"--lpips-weights: {args.lpips_weights} not found")
    out = args.out
    check_writable_dir(out)
    ck = out / "checkpoint"
    if (ck / "checkpoint.json").is_file() and not args.resume:
        raise UsageError(f"--out: {out} holds a checkpoint of an earlier run; pass --resume to continue it or "
                         f"choose another --out")
    if args.resume and not (ck / "checkpoint.json").is_file():
        raise UsageError(f"--resume: no checkpoint in {ck}")
    # the batch fit knows every frame of the range: flow depth may triangulate against a later one
    config = ReconstructionConfig(objects=not args.static, stride=args.stride, camera_fit=not args.no_camera_fit,
                                  exposure_fit=args.exposure_fit,
                                  flow_depth="previous" if args.streaming else "neighbour").validate()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    seq = open_sequence(args.data, drive=args.drive, sequence=args.sequence, frames=frames, size=size,
                        cues=args.cues)
    args.iterations_total = args.iterations if args.iterations is not None else 150 * len(seq.frames)
    job = _job(args, config, frames, seq.size)
    from ..lpips import lpips_status
    from ..metrics import LPIPS

    lpips_ok, lpips_info = lpips_status("alex", args.lpips_weights)  # the package's weights unless a file is named
    if args.lpips_weights is not None and not lpips_ok:  # a file the user named must work, not be skipped
        raise UsageError(f"--lpips-weights: {lpips_info}")
    lpips = LPIPS(args.lpips_weights) if lpips_ok else None
    print(f"reconstruct: {seq} providers {seq.providers}", file=sys.stderr, flush=True)
    for t in seq.frames:  # cues up front (motion segmentation tracks over the range)
        seq.depth(t), seq.masks(t)
    timings["open+cues"] = time.perf_counter() - t0

    rec = Reconstructor(seq, config)
    progress = {"frames_added": 0, "iterations": 0, "streaming": []}
    if args.resume:
        progress = _load_checkpoint(rec, ck, job)
        print(f"reconstruct: resumed at {progress['frames_added']} frames, {progress['iterations']} iterations",
              file=sys.stderr, flush=True)
    budget = None if args.time_budget is None else args.time_budget * 60.0
    fit_start = time.perf_counter()
    total = args.iterations_total
    bar = tqdm(total=total, initial=progress["iterations"], desc="fit", unit="it", file=sys.stderr,
               dynamic_ncols=True)

    def fit(n, streaming):
        left = None if budget is None else budget - (time.perf_counter() - fit_start)
        if left is not None and left <= 0:
            return 0
        r = rec.refine(n, streaming=streaming, time_budget_s=left,
                       progress=lambda it, loss: (bar.update(1), bar.set_postfix(loss=f"{loss:.4f}", n=rec.count)))
        progress["iterations"] += r["iterations"]
        return r["iterations"]

    adding = [False]  # inside add_frame (an interrupt there leaves a half-added frame)
    try:
        if args.streaming:
            per = total // len(seq.frames)
            for t in seq.frames[progress["frames_added"]:]:
                ts = time.perf_counter()
                adding[0] = True
                rec.add_frame(t)
                adding[0] = False
                fit(per, True)
                from ..metrics import psnr

                img = rec.render_frame(t)[0].rgb.detach().clamp(0, 1).numpy()
                progress["frames_added"] += 1
                progress["streaming"].append({"frame": t, "psnr_new_frame": psnr(img, seq.image(t)),
                                              "seconds": time.perf_counter() - ts, "gaussians": rec.count})
                _save_checkpoint(rec, ck, job, progress)
        else:
            for t in seq.frames[progress["frames_added"]:]:
                adding[0] = True
                rec.add_frame(t)
                adding[0] = False
                progress["frames_added"] += 1
                _save_checkpoint(rec, ck, job, progress)  # initialisation is minutes: resume it frame by frame
            timings["init"] = rec.timings["init"]
            _save_checkpoint(rec, ck, job, progress)
            fit_start = time.perf_counter()  # the budget is for fitting; initialisation is not counted
            while progress["iterations"] < total:
                n = min(_CHECKPOINT_EVERY, total - progress["iterations"])
                if fit(n, False) < n:
                    _save_checkpoint(rec, ck, job, progress)
                    break
                _save_checkpoint(rec, ck, job, progress)
    except KeyboardInterrupt:
        bar.close()
        if not adding[0]:  # a frame half added is no state to resume from: keep the last complete checkpoint
            _save_checkpoint(rec, ck, job, progress)
        if not (ck / "checkpoint.json").is_file():
            print("\nreconstruct: interrupted before the first frame was added; nothing to resume", file=sys.stderr)
            return 130
        print(f"\nreconstruct: interrupted; checkpoint kept in {ck} (--resume continues)", file=sys.stderr)
        return 130
    bar.close()
    timings["fit"] = time.perf_counter() - fit_start
    timings["init"] = rec.timings["init"]
    # ---- outputs
    t1 = time.perf_counter()
    state = rec.state()
    save_scene(state, out / "scene")
    ev = evaluate(rec, out=out, lpips=lpips)
    _png(out / "grid.png", _grid(rec, ev["renders"]))
    if not args.no_rrd:
        _write_rrd(rec, state, out / "reconstruction.rrd", ev["renders"])
    timings["export"] = time.perf_counter() - t1
    timings["total"] = time.perf_counter() - t_all
    n_static = int((rec.owner < 0).sum())
    metrics = {"job": job, "providers": seq.providers, "frames": ev["frames"], "summary": ev["summary"],
               "iterations": progress["iterations"], "gaussians": {"total": rec.count, "static_bank": n_static,
                                                                   "objects": rec.count - n_static,
                                                                   "per_object": {str(o.id): o.splat_count
                                                                                  for o in state.objects}},
               "objects": {str(k): {"category": o.category, "lifespan": [o.first, o.last]}
                           for k, o in rec.objects.items() if o.observed},
               "frame_adjust": rec.adjust.summary() if rec.adjust.active else None,
               "streaming": progress["streaming"] if args.streaming else None,
               "seconds_per_frame": (float(np.mean([s["seconds"] for s in progress["streaming"]]))
                                     if args.streaming and progress["streaming"] else None),
               "wall_seconds": {k: round(v, 2) for k, v in timings.items()},
               "loadavg": list(os.getloadavg()), "torch_threads": torch.get_num_threads()}
    atomic_write_json(out / "metrics.json", metrics)
    s = ev["summary"]
    fmt = lambda d: "n/a" if d["mean"] is None else f"{d['mean']:.2f} ± {d['std']:.2f}"  # noqa: E731
    print(f"reconstruct: {len(rec.frames)} frames, {progress['iterations']} iterations, {rec.count} Gaussians; "
          f"PSNR {fmt(s['psnr'])} dB, SSIM {fmt(s['ssim'])}, dyn-PSNR {fmt(s['dyn_psnr'])} dB; "
          f"{timings['total'] / 60:.1f} min; wrote {out}")
    return 0
