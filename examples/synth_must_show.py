"""The synthetic-scene issue's "Must show": generate, write, read back with the data layer, check, time, look.

    python examples/synth_must_show.py [--out out/synth] [--frames 10] [--size 621x188] [--seed 0]

1. Generates one sequence in memory (``generate_sequence``) and reports the throughput at the chosen size
   (first frame = render-kernel compile or cache load, reported separately from the steady state).
2. Writes it in the KITTI tracking layout under ``OUT/kitti/training`` and reads it back with
   ``wamwarp.data.kitti`` (labels, calib, poses, MOTS masks), then checks from the files on disk:
   each labelled object's 2D box against the bounding box of its MOTS segment (IoU), the depth png against the
   3D boxes (share of segment pixels whose unprojected point lies in the object's box), and the flow png by
   warping image n+1 into n on the valid pixels (mean absolute error, [0, 1] intensities).
3. Saves PNG contact sheets under ``OUT/`` (left, right, depth, instances, flow and its validity) and a JSON of
   every number printed.

Headless; about 20 s at 621×188 × 10 frames on 2 shared CPU cores once the kernels are cached.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from wamwarp.data.synthetic import SynthConfig, generate_sequence, write_sequence

PALETTE = np.array([(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
                    (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212), (0, 128, 128), (170, 110, 40)],
                   np.uint8)


def _write_png(path: Path, img_bgr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    if not cv2.imwrite(str(tmp), img_bgr):
        raise OSError(f"could not write {tmp}")
    tmp.replace(path)


def _depth_vis(depth: np.ndarray) -> np.ndarray:
    inv = np.where(depth > 0, 1.0 / np.maximum(depth, 1e-3), 0.0)
    v = np.clip(inv / 0.5, 0, 1)  # 2 m → white end of the map
    out = cv2.applyColorMap((v * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)
    out[depth <= 0] = 0
    return out


def _instance_vis(inst: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    out = (rgb[..., ::-1] * 255 * 0.35).astype(np.uint8)
    m = inst >= 0
    out[m] = PALETTE[inst[m] % len(PALETTE)][:, ::-1]
    return out


def _flow_vis(flow: np.ndarray, valid: np.ndarray) -> np.ndarray:
    mag, ang = cv2.cartToPolar(flow[..., 0].astype(np.float32), flow[..., 1].astype(np.float32))
    hsv = np.zeros((*flow.shape[:2], 3), np.uint8)
    hsv[..., 0] = (ang * 180 / np.pi / 2).astype(np.uint8)
    hsv[..., 1] = 255
    hsv[..., 2] = np.clip(mag / max(np.percentile(mag, 99), 1e-6) * 255, 0, 255).astype(np.uint8)
    out = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)
    out[~valid] = (out[~valid] * 0.25).astype(np.uint8)
    return out


def _iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]) + 1)
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]) + 1)
    area = lambda r: (r[2] - r[0] + 1) * (r[3] - r[1] + 1)  # noqa: E731
    return ix * iy / (area(a) + area(b) - ix * iy)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/synth")
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--size", default="621x188")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    W, H = (int(x) for x in args.size.lower().split("x"))
    out = Path(args.out)
    report: dict = {"size": [W, H], "frames": args.frames, "seed": args.seed}

    t0 = time.perf_counter()
    seq = generate_sequence(SynthConfig(frames=args.frames, width=W, height=H, seed=args.seed))
    tm = seq.timings
    steady = (tm["render_s"] - tm["first_frame_s"]) / max(args.frames - 1, 1)
    report["timings"] = {**{k: round(v, 3) for k, v in tm.items()}, "steady_s_per_frame": round(steady, 3),
                         "steady_frames_per_s": round(1.0 / max(steady, 1e-9), 3),
                         "generate_wall_s": round(time.perf_counter() - t0, 3)}
    print(f"generated {args.frames} frames at {W}x{H}: build {tm['build_s']:.2f} s, first frame "
          f"{tm['first_frame_s']:.2f} s (kernel compile/load), then {steady:.2f} s/frame "
          f"({1 / max(steady, 1e-9):.2f} frames/s; left+right+depth+instances, 5× AA colour) — flow etc. incl. "
          f"total {tm['total_s']:.1f} s")
    report["objects"] = [{"track_id": o.track_id, "category": o.category, "profile": o.profile,
                          "visible_frames": int((seq.instance == o.track_id).any(axis=(1, 2)).sum())}
                         for o in seq.objects]
    print("objects:", ", ".join(f"{o.track_id}:{o.category}/{o.profile}" for o in seq.objects),
          f"| ego {seq.ego_profile}")

    t1 = time.perf_counter()
    root = write_sequence(seq, out / "kitti", 0)
    report["write_s"] = round(time.perf_counter() - t1, 3)

    # ---------------------------------------------------------------- read back with the data layer
    from wamwarp.data.kitti import KittiTracking, read_mots_png

    ts = KittiTracking(root).sequence("0000")
    labels, calib, poses = ts.labels, ts.calib, ts.poses
    K = calib.K2
    ious, inside_share, n_vis = [], [], 0
    j, i = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    for f in range(ts.frame_count):
        png = read_mots_png(root / "instances" / "0000" / f"{f:06d}.png")
        d = cv2.imread(str(root / "depth_gt" / "0000" / f"{f:06d}.png"), cv2.IMREAD_UNCHANGED) / 256.0
        X = np.stack([(j - K[0, 2]) / K[0, 0], (i - K[1, 2]) / K[1, 1], np.ones_like(j)], -1) * d[..., None]
        rows = labels.at_frame(f)
        for k in range(len(rows)):
            tid = int(rows.track_id[k])
            seg = (png % 1000 == tid) & (png > 0)
            ys, xs = np.nonzero(seg)
            ious.append(_iou(tuple(rows.bbox[k]), (xs.min(), ys.min(), xs.max(), ys.max())))
            n_vis += 1
            # depth png → camera points → object box frame of the label (location, rotation_y, dims)
            h, w, l = rows.dims[k]
            ry = rows.rotation_y[k]
            c, s = np.cos(ry), np.sin(ry)
            R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
            P = (X[seg & (d > 0)] - rows.location[k]) @ R   # R^T applied to row vectors
            tol = 0.05
            ok = (np.abs(P[:, 0]) <= l / 2 + tol) & (P[:, 1] <= tol) & (P[:, 1] >= -h - tol) & \
                 (np.abs(P[:, 2]) <= w / 2 + tol)
            inside_share.append(float(ok.mean()) if len(ok) else 1.0)
    errs, valid_share = [], []
    jj, ii = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    for n in range(ts.frame_count - 1):
        fl = cv2.imread(str(root / "flow_gt" / "0000" / f"{n:06d}.png"), cv2.IMREAD_UNCHANGED)[..., ::-1]
        flow = (fl[..., :2].astype(np.float32) - 32768.0) / 64.0
        valid = fl[..., 2] > 0
        a = ts.image(n, 2).astype(np.float32)
        b = ts.image(n + 1, 2).astype(np.float32)
        if a.max() > 1.5:
            a, b = a / 255.0, b / 255.0
        warped = cv2.remap(b, jj + flow[..., 0], ii + flow[..., 1], cv2.INTER_LINEAR)
        errs.append(float(np.abs(warped - a).mean(-1)[valid].mean()))
        valid_share.append(float(valid.mean()))
    report["check"] = {
        "labelled_boxes": n_vis,
        "bbox_vs_segment_iou_min": round(min(ious), 4), "bbox_vs_segment_iou_mean": round(float(np.mean(ious)), 4),
        "depth_points_inside_3d_box_min_share": round(min(inside_share), 4),
        "depth_points_inside_3d_box_mean_share": round(float(np.mean(inside_share)), 4),
        "flow_warp_mae_mean": round(float(np.mean(errs)), 4), "flow_warp_mae_max": round(float(np.max(errs)), 4),
        "flow_valid_share_mean": round(float(np.mean(valid_share)), 3),
        "poses_match": bool(np.allclose(poses, seq.world_from_cam, atol=1e-6)),
        "calib_baseline_m": round(float(calib.baseline_23), 6),
    }
    print("read back:", json.dumps(report["check"]))

    # ---------------------------------------------------------------- pictures
    for f in sorted({0, args.frames // 2, args.frames - 1}):
        n = min(f, args.frames - 2) if args.frames > 1 else None
        tiles = [seq.rgb[f][..., ::-1] * 255, seq.rgb_right[f][..., ::-1] * 255, _depth_vis(seq.depth[f]),
                 _instance_vis(seq.instance[f], seq.rgb[f])]
        if n is not None:
            tiles.append(_flow_vis(seq.flow[n], seq.flow_valid[n]))
        sheet = np.concatenate([t.astype(np.uint8) for t in tiles], 0)
        _write_png(out / f"frame_{f:04d}.png", sheet)
        _write_png(out / f"rgb_{f:04d}.png", (seq.rgb[f][..., ::-1] * 255).round().astype(np.uint8))
    (out / "must_show.json").write_text(json.dumps(report, indent=1) + "\n")
    print(f"pictures and must_show.json under {out}/ (frame_NNNN.png: left, right, depth, instances, flow)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
