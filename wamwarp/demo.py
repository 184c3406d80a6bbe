"""``wamwarp demo``: the project's main job — state, policy, ``engine.step``, render, rerun log, baselines.

On its embedded default it generates a short synthetic Newton street sequence (nothing to download), lifts the
state at frame ``t`` from the sequence's exact ground truth (:mod:`wamwarp.lift` — not perception), predicts
one target-horizon action per actor with the shipped policy, steps the engine (rigid transport) for each
horizon, renders at the given future camera and at the ego-predicted camera, and writes:

* ``grid_h{h}.png``  GT | wamwarp | copy-last-frame | static-only (given camera), and a second row with the
  constant-velocity baseline and wamwarp at the ego-predicted camera;
* ``metrics.json``  PSNR / SSIM (/ LPIPS with ``--lpips-weights``) per method and horizon, timings per stage;
* ``rollout.rrd``   the rerun recording (see :mod:`wamwarp.viz.rerun_log` for its entities).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._io import atomic_write_bytes, atomic_write_json
from .errors import UsageError

DEFAULT_OUT = Path("out/demo")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder (default: out/demo)")
    p.add_argument("--size", default="621x188", help="image size WxH of the synthetic sequence (default 621x188)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    p.add_argument("--horizons", default="1,3", help="comma-separated horizons in frames (default 1,3)")
    p.add_argument("--frame", type=int, default=7, help="observed frame t (default 7: 8 frames of history)")
    p.add_argument("--data", type=Path, help="a KITTI-layout folder written by `wamwarp synth` (needs depth_gt/ "
                                              "and instances/) instead of generating one")
    p.add_argument("--sequence", default="0000", help="sequence id in --data (default 0000)")
    p.add_argument("--stride", type=int, default=1, help="pixel block per lifted Gaussian (default 1)")
    p.add_argument("--lpips-weights", type=Path, help="LPIPS AlexNet weights file (see wamwarp.metrics.LPIPS)")
    p.add_argument("--policy", type=Path, help="policy checkpoint (default: the shipped one)")
    p.add_argument("--no-rrd", action="store_true", help="skip the rerun recording")


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise UsageError(f"--size: expected WxH like 621x188, got {text!r}") from None
    if w < 32 or h < 32 or w > 4096 or h > 4096:
        raise UsageError(f"--size: each side must be in 32…4096 pixels, got {w}x{h}")
    return w, h


def _parse_horizons(text: str) -> list[int]:
    try:
        hs = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"--horizons: expected comma-separated integers like 1,3, got {text!r}") from None
    if not hs or any(h <= 0 for h in hs):
        raise UsageError(f"--horizons: horizons must be integers > 0, got {text!r}")
    return sorted(set(hs))


def _check_writable(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"--out: cannot write to {out} ({exc.strerror or exc})") from None


class _Progress:
    """Stage progress on stderr: ``[demo 12.3s] stage …``."""

    def __init__(self):
        self.t0 = time.perf_counter()
        self.timings: dict[str, float] = {}
        self._stage, self._ts = None, None

    def stage(self, name: str) -> None:
        self.end()
        self._stage, self._ts = name, time.perf_counter()
        print(f"[demo {time.perf_counter() - self.t0:6.1f}s] {name} …", file=sys.stderr, flush=True)

    def end(self) -> None:
        if self._stage is not None:
            self.timings[self._stage] = round(time.perf_counter() - self._ts, 3)
            self._stage = None

    def frames(self, done: int, total: int) -> None:
        print(f"\r    rendered {done}/{total} frames", end="" if done < total else "\n", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------- data sources
@dataclass
class _FolderObject:
    track_id: int
    category: str
    dims: tuple
    world_from_object: np.ndarray  # [F, 4, 4], NaN where unlabelled


@dataclass
class _FolderSequence:
    """A KITTI-layout sequence with exact depth and instance masks, read back into the fields the lift uses."""

    K: np.ndarray
    world_from_cam: np.ndarray
    rgb: np.ndarray
    depth: np.ndarray
    instance: np.ndarray
    objects: list


def load_ground_truth_folder(root: Path, sid: str, frames_needed: int) -> _FolderSequence:
    """Read images, exact depth (``depth_gt``, uint16 m×256), MOTS instance PNGs, labels, calib and poses."""
    from .data.kitti import KittiTracking, read_depth_png, read_mots_png

    try:
        seq = KittiTracking(root).sequence(sid)
    except (FileNotFoundError, KeyError, ValueError) as exc:
        raise UsageError(f"--data: {exc}") from None
    depth_dir, inst_dir = seq.root / "depth_gt" / sid, seq.root / "instances" / sid
    for d, what in ((depth_dir, "exact depth (depth_gt/)"), (inst_dir, "instance masks (instances/)")):
        if not d.is_dir():
            raise UsageError(f"--data: {d} is missing: the demo's ground-truth lift needs {what}, as written by "
                             "`wamwarp synth`; real KITTI needs reconstruction from perception cues instead")
    poses, labels = seq.poses, seq.labels
    if poses is None or labels is None:
        raise UsageError(f"--data: sequence {sid} needs poses and labels")
    n = min(len(poses), frames_needed)
    if n < frames_needed:
        raise UsageError(f"--data: sequence {sid} has {len(poses)} frames, the demo needs {frames_needed}")
    rgb = np.stack([seq.image(f) for f in range(n)]).astype(np.float32)
    if rgb.max() > 1.5:
        rgb /= 255.0
    depth, inst = [], []
    for f in range(n):
        try:
            depth.append(read_depth_png(depth_dir / f"{f:06d}.png"))
            ids = read_mots_png(inst_dir / f"{f:06d}.png")
        except (FileNotFoundError, ValueError) as exc:
            raise UsageError(f"--data: {exc}") from None
        inst.append(np.where(ids > 0, ids % 1000, -1).astype(np.int32))  # class·1000 + track id → track id
    from . import se3

    objects = []
    lab = labels.without_dontcare()
    for tid in np.unique(lab.track_id):
        sel = lab.select(lab.track_id == tid)
        W = np.full((n, 4, 4), np.nan)
        for k in range(len(sel)):
            f = int(sel.frame[k])
            if f >= n:
                continue
            cam_from_obj = np.eye(4)
            cam_from_obj[:3, :3] = se3.rot_y(np.float64(sel.rotation_y[k]))
            cam_from_obj[:3, 3] = sel.location[k]
            W[f] = poses[f] @ cam_from_obj
        objects.append(_FolderObject(int(tid), str(sel.cls[0]), tuple(float(x) for x in sel.dims[0]), W))
    return _FolderSequence(K=seq.calib.K2, world_from_cam=poses[:n], rgb=rgb, depth=np.stack(depth),
                           instance=np.stack(inst), objects=objects)


# ---------------------------------------------------------------------------------------------- the job
def _grid(rows: list[list[tuple[str, np.ndarray]]]) -> np.ndarray:
    import cv2

    out_rows = []
    for row in rows:
        tiles = []
        for label, img in row:
            tile = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8).copy()
            cv2.putText(tile, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(tile, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(tile)
        while len(tiles) < len(rows[0]):
            tiles.append(np.zeros_like(tiles[0]))
        out_rows.append(np.concatenate(tiles, 1))
    return np.concatenate(out_rows, 0)


def _write_png(path: Path, rgb_u8: np.ndarray) -> None:
    import cv2

    ok, buf = cv2.imencode(".png", rgb_u8[..., ::-1])
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, buf.tobytes())


def run(args) -> int:
    # ---- all checks before any long work
    horizons = _parse_horizons(args.horizons)
    width, height = _parse_size(args.size)
    t = int(args.frame)
    if t < 1:
        raise UsageError(f"--frame: the observed frame needs at least one earlier frame (t ≥ 1), got {t}")
    if args.stride < 1 or args.stride > 16:
        raise UsageError(f"--stride: must be in 1…16, got {args.stride}")
    frames_needed = t + max(horizons) + 1
    out = Path(args.out)
    _check_writable(out)
    if args.data is not None and not Path(args.data).is_dir():
        raise UsageError(f"--data: {args.data} is not a folder")
    if args.lpips_weights is not None and not Path(args.lpips_weights).is_file():
        raise UsageError(f"--lpips-weights: {args.lpips_weights} not found")
    if args.policy is not None and not Path(args.policy).exists():
        raise UsageError(f"--policy: {args.policy} not found")

    prog = _Progress()
    prog.stage("loading modules")
    import torch

    from . import Engine
    from .lift import box_center, lift_ground_truth_state
    from .metrics import LPIPS, psnr, ssim
    from .models.policy import PolicyModel, load_default_policy, state_policy
    from .rendering import render
    from .scene import EGO

    torch.set_num_threads(max(1, os.cpu_count() or 1))
    lpips = LPIPS(args.lpips_weights) if args.lpips_weights else None
    policy_model = PolicyModel.load(args.policy) if args.policy else load_default_policy()
    policy_model.eval()
    cv_model = PolicyModel(policy_model.config).eval()  # zero-initialised residual head = exactly the CV prior

    if args.data is None:
        prog.stage(f"generating a synthetic sequence ({frames_needed} frames at {width}x{height}, seed {args.seed})")
        from .data.synthetic import SynthConfig, generate_sequence

        seq = generate_sequence(SynthConfig(frames=frames_needed, width=width, height=height, seed=args.seed),
                                progress=prog.frames)
        source = f"synthetic Newton scene (seed {args.seed}, {width}x{height})"
    else:
        prog.stage(f"reading {args.data} sequence {args.sequence}")
        seq = load_ground_truth_folder(Path(args.data), args.sequence, frames_needed)
        source = f"{args.data} sequence {args.sequence}"
    H, W = seq.depth.shape[1:]

    prog.stage(f"lifting the state at frame {t} (ground truth)")
    state = lift_ground_truth_state(seq, t, stride=args.stride)
    background = torch.tensor(state.meta["background"], dtype=torch.float32)
    engine = Engine()

    def draw(gaussians, pose):
        r = render(gaussians, state.camera.with_pose(pose), background=background)
        return r.rgb.detach().cpu().numpy()

    results = {"source": source, "frame": t, "size": [W, H], "horizons": {}, "lifted": {
        "static_gaussians": state.static.count, "object_gaussians": state.dynamic.count,
        "objects": len(state.objects)}, "providers": {
        "depth": "exact (synthetic ground truth)", "masks": "exact instance ids (synthetic ground truth)",
        "ego_poses": "exact (synthetic ground truth)", "policy": "shipped checkpoint" if not args.policy else str(args.policy)}}
    prog.stage("rendering the observed frame")
    recon = draw(state.gaussians(), state.world_from_cam)
    results["reconstruction_at_t"] = {"psnr": psnr(recon, seq.rgb[t]), "ssim": ssim(recon, seq.rgb[t])}

    recorder = None
    if not args.no_rrd:
        from .viz.rerun_log import RolloutRecorder

        recorder = RolloutRecorder(out / "rollout.rrd")
        recorder.set_time(t, 0)
        recorder.log_gaussians("world/static", state.static, static=True)
        for o in state.objects:
            recorder.log_gaussians(f"world/objects/{o.id}", state.dynamic.subset(
                np.arange(o.splat_start, o.splat_start + o.splat_count)))
        recorder.log_camera("world/cameras/observed", state.camera.K, W, H, state.world_from_cam, seq.rgb[t])
        for oid, tr in state.trajectories.items():
            recorder.log_trajectory(f"world/trajectories/{oid}/past", tr.centers, (200, 200, 200))
        recorder.log_trajectory(f"world/trajectories/{EGO}/past", state.ego.centers, (200, 200, 200))

    table = []
    for h in horizons:
        prog.stage(f"h={h}: policy, engine.step, render")
        tp = t + h
        gt = seq.rgb[tp]
        given_pose = seq.world_from_cam[tp]
        t_pol = time.perf_counter()
        actions = state_policy(policy_model)(state, h)
        policy_ms = (time.perf_counter() - t_pol) * 1e3
        t_step = time.perf_counter()
        nxt = engine.step(state, actions, h)
        step_ms = (time.perf_counter() - t_step) * 1e3
        cv_state = engine.step(state, state_policy(cv_model)(state, h), h)
        t_r = time.perf_counter()
        pred_given = draw(nxt.gaussians(), given_pose)
        render_ms = (time.perf_counter() - t_r) * 1e3
        pred_cam = draw(nxt.gaussians(), nxt.world_from_cam)
        cv_given = draw(cv_state.gaussians(), given_pose)
        static_img = draw(state.static, given_pose)
        copy_last = seq.rgb[t]
        methods = {"wamwarp": pred_given, "wamwarp_predicted_camera": pred_cam, "constant_velocity": cv_given,
                   "copy_last_frame": copy_last, "static_only": static_img}
        metrics = {}
        for name, img in methods.items():
            m = {"psnr": psnr(img, gt), "ssim": ssim(img, gt)}
            if lpips is not None:
                m["lpips"] = lpips(img, gt)
            metrics[name] = m
            table.append((h, name, m))
        # ego-prediction error and object centre error against the truth
        true_centres = {}
        for o in state.objects:
            obj = next((x for x in seq.objects if x.track_id == o.id), None)
            if obj is not None and np.isfinite(obj.world_from_object[tp]).all():
                true_centres[o.id] = box_center(obj.world_from_object[tp], obj.dims[0])
        obj_err = [float(np.linalg.norm(nxt.trajectories[i].centers[-1] - c)) for i, c in true_centres.items()]
        ego_err = float(np.linalg.norm(nxt.world_from_cam[:3, 3] - given_pose[:3, 3]))
        results["horizons"][str(h)] = {
            "metrics": metrics, "object_center_error_m": float(np.mean(obj_err)) if obj_err else None,
            "ego_position_error_m": ego_err, "timings_ms": {"policy": policy_ms, "engine_step": step_ms,
                                                             "render": render_ms}}
        grid = _grid([[("GT", gt), ("wamwarp", pred_given), ("copy last frame", copy_last),
                       ("static only", static_img)],
                      [("constant velocity", cv_given), ("wamwarp, predicted camera", pred_cam),
                       ("reconstruction at t", recon)]])
        _write_png(out / f"grid_h{h}.png", grid)
        if recorder is not None:
            recorder.set_time(tp, h)
            for o in nxt.objects:
                recorder.log_gaussians(f"world/objects/{o.id}", nxt.dynamic.subset(
                    np.arange(o.splat_start, o.splat_start + o.splat_count)))
            recorder.log_camera("world/cameras/given", state.camera.K, W, H, given_pose, gt)
            recorder.log_camera("world/cameras/predicted", state.camera.K, W, H, nxt.world_from_cam, pred_cam)
            for oid, tr in nxt.trajectories.items():
                recorder.log_trajectory(f"world/trajectories/{oid}/predicted", tr.centers[-2:], (255, 80, 80))
                if oid in true_centres:
                    recorder.log_trajectory(f"world/trajectories/{oid}/true",
                                            np.stack([tr.centers[-2], true_centres[oid]]), (80, 255, 80))
            recorder.log_trajectory(f"world/trajectories/{EGO}/predicted", nxt.ego.centers[-2:], (255, 80, 80))
            recorder.log_trajectory(f"world/trajectories/{EGO}/true",
                                    np.stack([state.ego.centers[-1], given_pose[:3, 3]]), (80, 255, 80))
            for key, img in (("gt", gt), ("wamwarp", pred_given), ("copy_last", copy_last),
                             ("static_only", static_img)):
                recorder.log_image(f"images/{key}", img)
            for name, m in metrics.items():
                for k, v in m.items():
                    recorder.log_scalar(f"metrics/{name}/{k}", v)
    prog.stage("writing outputs")
    if recorder is not None:
        recorder.close()
    prog.end()
    results["timings_s"] = dict(prog.timings, total=round(time.perf_counter() - prog.t0, 3))
    if hasattr(seq, "timings"):
        results["timings_s"]["synthetic_generator"] = seq.timings
    atomic_write_json(out / "metrics.json", results)

    print(f"\nwamwarp demo — {source}, observed frame t={t}, {state.static.count} static + "
          f"{state.dynamic.count} object Gaussians in {len(state.objects)} objects")
    print(f"reconstruction at t: PSNR {results['reconstruction_at_t']['psnr']:.2f} dB, "
          f"SSIM {results['reconstruction_at_t']['ssim']:.3f}")
    has_lpips = lpips is not None
    print(f"{'h':>3}  {'method':<26} {'PSNR':>7} {'SSIM':>7}" + (f" {'LPIPS':>7}" if has_lpips else ""))
    for h, name, m in table:
        print(f"{h:>3}  {name:<26} {m['psnr']:7.2f} {m['ssim']:7.3f}" + (f" {m['lpips']:7.3f}" if has_lpips else ""))
    if not has_lpips:
        print("(LPIPS not computed: pass --lpips-weights FILE to score it)")
    print(f"wrote {out}/metrics.json, grid_h*.png" + ("" if args.no_rrd else ", rollout.rrd")
          + f" in {results['timings_s']['total']:.1f} s")
    return 0
