"""The data/perception issue's "Must show" on the real KITTI files in ../shared/data.

    python examples/kitti_must_show.py [--data ../shared/data] [--out out/kitti] [--json out/kitti/must_show.json]

Writes PNG overlays (box projection + MOTS masks on sequence 0001; lidar depth, ICP trajectory, motion
segmentation on the raw drive) and a JSON with every number printed.  Headless; ~1–2 min on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from wamwarp._io import atomic_write_text
from wamwarp.data.kitti import KittiRaw, KittiTracking
from wamwarp.reconstruction.sequence import in_pixel_convention
from wamwarp.perception.depth import LidarDepth
from wamwarp.perception.ego import LidarICP, relative_motion
from wamwarp.perception.flow import DisFlow
from wamwarp.perception.geometry import photometric_error
from wamwarp.perception.lifting import ego_trajectory, flow_correspondences, label_tracks, lift_object_tracks
from wamwarp.perception.masks import BoxDepthMasks, MotionSegmentation, MotsMaskProvider, project_box_corners

PALETTE = np.array([(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
                    (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212), (0, 128, 128), (170, 110, 40)],
                   np.uint8)


def _bgr(img: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray((np.clip(img, 0, 1) * 255).astype(np.uint8)[:, :, ::-1])


def _write_png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    cv2.imwrite(str(tmp), img)
    tmp.replace(path)


def _iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def _overlay_ids(img_bgr, ids, alpha=0.45):
    out = img_bgr.copy()
    for tid in np.unique(ids):
        if tid < 0:
            continue
        m = ids == tid
        col = PALETTE[int(tid) % len(PALETTE)][::-1].astype(np.float32)
        out[m] = (out[m] * (1 - alpha) + col * alpha).astype(np.uint8)
        cs, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, cs, -1, tuple(int(c) for c in col), 2)
    return out


# ============================================================================ tracking
def tracking_part(root: Path, out: Path, report: dict) -> None:
    ds = KittiTracking(root)
    t0 = time.perf_counter()
    rows = {}
    for sid in ds.sequence_ids():
        s = ds.sequence(sid)
        s.mots.validate()
        rows[sid] = {"label_rows": len(s.labels), "non_dontcare": int((~s.labels.is_dontcare).sum()),
                     "mots_rows": len(s.mots), "poses": len(s.poses), "frames": s.frame_count}
    dt = time.perf_counter() - t0
    print(f"[tracking] {len(rows)} sequences read (labels, calib, MOTS RLE validated, poses) in {dt:.2f} s")
    report["tracking_read"] = {"sequences": rows, "seconds": dt}

    seq = ds.sequence("0001")
    calib = seq.calib
    mots = MotsMaskProvider(seq)
    checks, panels = [], []
    for frame in seq.image_frames(2):
        img = seq.image(frame)
        H, W = img.shape[:2]
        seq.mots.check_size(H, W)
        lab = seq.labels.at_frame(frame).without_dontcare()
        mm = mots.masks(frame)
        vis = _overlay_ids(_bgr(img), mm.ids)
        corners = lab.corners()
        for k in range(len(lab)):
            uv, z = project_box_corners(corners[k], calib.P2)
            if (z <= 0.1).any():
                continue
            proj = [max(uv[:, 0].min(), 0), max(uv[:, 1].min(), 0), min(uv[:, 0].max(), W - 1),
                    min(uv[:, 1].max(), H - 1)]
            box = lab.bbox[k]
            iou = _iou(proj, box)
            tid = int(lab.track_id[k])
            inside = None
            if tid in mm.track_ids:
                m = mm.mask(tid)
                l, t, r, b = box
                ys, xs = np.nonzero(m)
                inside = float(((xs >= l - 1) & (xs <= r + 1) & (ys >= t - 1) & (ys <= b + 1)).mean())
            checks.append({"frame": frame, "track_id": tid, "class": str(lab.cls[k]), "occluded": int(lab.occluded[k]),
                           "truncated": float(lab.truncated[k]), "iou_3d_proj_vs_2d": round(iou, 3),
                           "mots_inside_box": None if inside is None else round(inside, 3)})
            cv2.rectangle(vis, (int(box[0]), int(box[1])), (int(box[2]), int(box[3])), (0, 255, 0), 2)
            e = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
            for a, b in e:
                cv2.line(vis, tuple(np.round(uv[a]).astype(int)), tuple(np.round(uv[b]).astype(int)), (0, 0, 255), 1,
                         cv2.LINE_AA)
            cv2.putText(vis, f"{tid}", (int(box[0]), int(box[1]) - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 255, 0), 1)
        cv2.putText(vis, f"seq 0001 frame {frame}: green = label 2D box, red = projected 3D box, tint = KITTI-MOTS",
                    (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
        panels.append(vis)
        # box masks refined by depth need depth; sequence 0001 ships no velodyne here, so box ∩ 3D hull only
        bm = BoxDepthMasks(seq).masks(frame)
        _write_png(out / f"seq0001_boxmask_{frame:06d}.png", _overlay_ids(_bgr(img), bm.ids))
    _write_png(out / "seq0001_overlay.png", np.vstack(panels))
    cars = [c for c in checks if c["class"] == "Car"]
    unocc = [c for c in cars if c["occluded"] == 0]
    ok_iou = [c for c in unocc if c["iou_3d_proj_vs_2d"] >= 0.7]
    with_mask = [c for c in cars if c["mots_inside_box"] is not None]
    print(f"[0001] frames {seq.image_frames(2)}: {len(cars)} labelled cars, {len(unocc)} unoccluded (occluded = 0); "
          f"IoU(projected 3D box, 2D box) ≥ 0.7 for {len(ok_iou)}/{len(unocc)} "
          f"(min {min(c['iou_3d_proj_vs_2d'] for c in unocc):.3f}, median "
          f"{np.median([c['iou_3d_proj_vs_2d'] for c in unocc]):.3f}); all cars: median "
          f"{np.median([c['iou_3d_proj_vs_2d'] for c in cars]):.3f}, min {min(c['iou_3d_proj_vs_2d'] for c in cars):.3f}")
    print(f"[0001] MOTS masks of labelled cars: {len(with_mask)}; share of mask pixels inside the 2D box: min "
          f"{min(c['mots_inside_box'] for c in with_mask):.3f}, median "
          f"{np.median([c['mots_inside_box'] for c in with_mask]):.3f}")
    report["seq0001_boxes"] = {"checks": checks, "unoccluded_cars": len(unocc), "iou_ge_0.7": len(ok_iou),
                               "cars_with_mots_mask": len(with_mask),
                               "min_mots_inside": min(c["mots_inside_box"] for c in with_mask)}
    # trajectories of labelled actors through the ORB-SLAM3 poses (what the policy trains on)
    tr = label_tracks(seq.labels, calib, seq.poses)
    report["seq0001_label_tracks"] = {"tracks": len(tr), "observations": int(sum(len(t) for t in tr.values()))}


# ============================================================================ raw drive
def raw_part(root: Path, out: Path, report: dict, last_frame_lifting: int = 15) -> None:
    raw = KittiRaw(root)
    # the one pixel-centre conversion (KITTI integer centres → the rasterizer's integer + ½) before any
    # provider projects, lifts or renders with the calibration
    drive = in_pixel_convention(raw.drive(raw.drive_ids()[0]))
    N = drive.frame_count
    K = drive.calib.K2
    costs: dict[str, list] = {}
    sparse = LidarDepth(drive)
    dense = LidarDepth(drive, dense=True)
    depth_panels = []
    for f in (0, 24, 47):
        d_s = sparse.depth(f)
        d_d = dense.depth(f)
        img = _bgr(drive.image(f))
        for dm in (d_s, d_d):
            # log-depth colour map: red = 2 m, blue = 80 m
            z = np.clip(dm.depth, 2.0, 80.0)
            col = cv2.applyColorMap((255 * np.log(80.0 / z) / np.log(40.0)).astype(np.uint8), cv2.COLORMAP_JET)
            if not dm.dense:
                col = cv2.dilate(col * dm.valid[..., None].astype(np.uint8), np.ones((3, 3), np.uint8))
                vis = np.where(cv2.dilate(dm.valid.astype(np.uint8), np.ones((3, 3), np.uint8))[..., None] > 0, col, img // 2)
            else:
                vis = np.where(dm.valid[..., None], col, img // 2)
            cv2.putText(vis, f"frame {f}: {dm.provider} ({dm.valid.mean() * 100:.1f}% px, {dm.seconds * 1e3:.0f} ms)",
                        (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
            depth_panels.append(vis)
    _write_png(out / "raw_lidar_depth.png", np.vstack(depth_panels)[::2, ::2])

    # ---- ICP ego trajectory over the whole drive
    icp = LidarICP(drive)
    t0 = time.perf_counter()
    ego = icp.poses()
    icp_s = time.perf_counter() - t0
    trans, rot = relative_motion(ego.world_from_cam)
    P = ego.world_from_cam
    phot = []
    for n in range(N - 1):
        I0, I1 = drive.image(n), drive.image(n + 1)
        D = sparse.depth(n).depth
        e_pose = photometric_error(I0, I1, D, K, np.linalg.inv(P[n + 1]) @ P[n])
        e_id = photometric_error(I0, I1, D, K, np.eye(4))
        phot.append((e_pose, e_id))
    phot = np.array(phot)
    better = float((phot[:, 0] < phot[:, 1]).mean())
    print(f"[raw] ICP over {N} frames: {icp_s / (N - 1):.3f} s/frame; per-frame translation mean {trans.mean():.3f} m "
          f"(min {trans.min():.3f}, max {trans.max():.3f}), rotation mean {rot.mean():.3f}° (max {rot.max():.3f}°); "
          f"path length {trans.sum():.2f} m; end point {np.round(P[-1][:3, 3], 3).tolist()}")
    print(f"[raw] photometric error (frame n+1 warped into n with sparse lidar depth): pose {phot[:, 0].mean():.4f} "
          f"vs identity {phot[:, 1].mean():.4f}; pose lower on {better * 100:.1f}% of {N - 1} frames")
    for n in range(N - 1):
        r = icp.results[n]
        print(f"  {n:2d}→{n + 1:2d}  |t| {trans[n]:.3f} m  rot {rot[n]:.3f}°  fitness {r.fitness:.2f}  rmse "
              f"{r.rmse * 100:.1f} cm  photometric pose {phot[n, 0]:.4f} / identity {phot[n, 1]:.4f}")
    report["raw_icp"] = {"frames": N, "seconds_per_frame": icp_s / (N - 1), "translation_m": trans.round(4).tolist(),
                         "rotation_deg": rot.round(4).tolist(), "fitness": ego.fitness.round(3).tolist(),
                         "photometric_pose": phot[:, 0].round(5).tolist(),
                         "photometric_identity": phot[:, 1].round(5).tolist(), "pose_better_share": better,
                         "end_position_m": P[-1][:3, 3].round(4).tolist()}
    costs["lidar_icp"] = [icp_s / (N - 1)]
    _icp_figure(out / "raw_icp.png", P, trans, rot, phot)

    # ---- motion segmentation over the drive, tracked
    flow = DisFlow(drive)
    ms = MotionSegmentation(drive, dense, flow, ego)
    t0 = time.perf_counter()
    seg = ms.run(range(0, N - ms.baseline))
    seg_s = time.perf_counter() - t0
    costs[f"dis_medium {ms.baseline}-step (fwd+bwd+consistency)"] = [fl.seconds for fl in ms.flows.values()]
    costs["lidar_dense"] = [d.seconds for d in ms.depths.values()]
    costs["motion_seg (excluding flow, depth)"] = [m.seconds for m in seg.values()]
    tracks_seen: dict[int, list] = {}
    for f, m in seg.items():
        for k, tid in enumerate(m.track_ids):
            tracks_seen.setdefault(int(tid), []).append((f, m.categories[k], int((m.ids == tid).sum())))
    long_tracks = {t: v for t, v in tracks_seen.items() if len(v) >= 5}
    print(f"[raw] motion segmentation (frames 0–{N - 1 - ms.baseline}, flow baseline {ms.baseline}): {seg_s / len(seg):.3f} s/frame incl. flow+depth; {len(tracks_seen)} tracks, "
          f"{len(long_tracks)} seen in ≥ 5 frames:")
    for t, v in sorted(long_tracks.items()):
        cats = max(set(c for _, c, _ in v), key=[c for _, c, _ in v].count)
        print(f"  track {t}: {cats}, frames {v[0][0]}–{v[-1][0]} ({len(v)} frames), median area "
              f"{int(np.median([a for *_, a in v]))} px")
    panels = []
    for f in (0, 10, 20, 30, 40, N - 1 - ms.baseline):
        m = seg[f]
        vis = _overlay_ids(_bgr(drive.image(f)), m.ids, alpha=0.5)
        for k, tid in enumerate(m.track_ids):
            ys, xs = np.nonzero(m.ids == tid)
            cv2.putText(vis, f"#{tid} {m.categories[k]}", (int(xs.mean()) - 30, int(ys.mean())),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2)
        cv2.putText(vis, f"frame {f}: motion segmentation (DIS flow vs ICP ego motion + lidar depth)", (8, 22),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
        panels.append(vis)
    _write_png(out / "raw_motion_seg.png", np.vstack(panels)[::2, ::2])
    report["raw_motion_seg"] = {"seconds_per_frame": seg_s / len(seg), "baseline": ms.baseline,
                                "tracks": {str(t): [{"frame": f, "category": c, "area": a} for f, c, a in v]
                                           for t, v in long_tracks.items()}}

    # ---- lifting on frames 0..last_frame_lifting
    frames = list(range(0, last_frame_lifting + 1))
    t0 = time.perf_counter()
    objs = lift_object_tracks({f: seg[f] for f in frames}, {f: ms.depths[f] for f in frames}, K, P)
    lift_s = time.perf_counter() - t0
    print(f"[raw] object trajectories, frames 0–{last_frame_lifting} ({lift_s * 1e3 / len(frames):.0f} ms/frame):")
    obj_rep = {}
    for tid, tr in sorted(objs.items()):
        if len(tr) < 3:
            continue
        disp = np.linalg.norm(tr.centers[-1] - tr.centers[0])
        speed = disp / max(tr.frames[-1] - tr.frames[0], 1) * 10
        print(f"  #{tid} {tr.category}: {len(tr)} frames, start {np.round(tr.centers[0], 2).tolist()} → end "
              f"{np.round(tr.centers[-1], 2).tolist()}, {speed:.1f} m/s, heading "
              f"{np.degrees(np.nanmedian(tr.heading)) if np.isfinite(tr.heading).any() else float('nan'):.0f}°, "
              f"confidence {np.mean(tr.confidence):.2f}")
        obj_rep[str(tid)] = {"category": tr.category, "frames": tr.frames.tolist(), "centers": tr.centers.round(3).tolist(),
                             "heading": np.where(np.isfinite(tr.heading), tr.heading, None).tolist(),
                             "confidence": tr.confidence.round(3).tolist()}
    costs["lifting: object tracks"] = [lift_s / len(frames)]
    t0 = time.perf_counter()
    one_step = [flow.flow(f, f + 1) for f in frames[:-1]]
    costs["dis_medium one-step (fwd+bwd+consistency)"] = [fl.seconds for fl in one_step]
    t0 = time.perf_counter()
    corr = flow_correspondences(one_step, ms.depths[frames[0]], ms.depths[frames[-1]], K, P, masks=seg[frames[0]])
    corr_s = time.perf_counter() - t0
    fn = np.linalg.norm(corr.f, axis=1)
    static = corr.track < 0
    print(f"[raw] 3D flow correspondences {corr.t}→{corr.t2}: {len(corr)} of {corr.stats['samples']} samples survive "
          f"(flow/occlusion check {corr.stats['after_flow_check']}, depth check {corr.stats['after_depth_check']}); "
          f"static |f| median {np.median(fn[static]):.3f} m, 25th pct {np.percentile(fn[static], 25):.3f} m (ego moved "
          f"{np.linalg.norm(P[corr.t2][:3, 3] - P[corr.t][:3, 3]):.2f} m; ~0 where poses+depth+flow agree), "
          f"on moving objects median {np.median(fn[~static]) if (~static).any() else float('nan'):.3f} m; "
          f"{corr_s:.2f} s")
    costs["lifting: flow correspondences (15 chained flows)"] = [corr_s]
    ego_path = ego_trajectory(P, ego.provider)
    report["raw_lifting"] = {"objects": obj_rep, "correspondences": {
        "t": corr.t, "t2": corr.t2, "count": len(corr), **corr.stats,
        "static_median_disp_m": float(np.median(fn[static])),
        "moving_median_disp_m": float(np.median(fn[~static])) if (~static).any() else None},
        "ego_heading_deg": np.degrees(ego_path.heading[[0, -1]]).round(2).tolist()}
    report["costs_seconds_per_frame"] = {k: float(np.mean(v)) for k, v in costs.items()}
    print("[costs] per frame (1242×375, this machine, 1 thread):")
    for k, v in report["costs_seconds_per_frame"].items():
        print(f"  {k:<50} {v * 1e3:8.1f} ms")


def _icp_figure(path: Path, P, trans, rot, phot) -> None:
    Wd, Hd = 900, 600
    img = np.full((Hd, Wd, 3), 255, np.uint8)
    xz = P[:, [0, 2], 3]
    lo, hi = xz.min(0) - 1, xz.max(0) + 1
    s = min(380 / (hi[0] - lo[0]), 520 / (hi[1] - lo[1]))
    pts = [(int(30 + (p[0] - lo[0]) * s), int(570 - (p[1] - lo[1]) * s)) for p in xz]
    for a, b in zip(pts[:-1], pts[1:]):
        cv2.line(img, a, b, (200, 80, 0), 2)
    for i, p in enumerate(pts):
        cv2.circle(img, p, 3, (0, 0, 200), -1)
        if i % 10 == 0:
            cv2.putText(img, str(i), (p[0] + 5, p[1]), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.putText(img, "ICP ego path, top view (x right, z up the page), metres", (20, 20), cv2.FONT_HERSHEY_SIMPLEX,
                0.5, (0, 0, 0), 1)

    def bars(vals, y0, label, scale_max, color):
        n = len(vals)
        cv2.putText(img, label, (460, y0 - 150), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
        for i, v in enumerate(vals):
            x = 460 + int(i * 420 / n)
            cv2.rectangle(img, (x, y0), (x + max(int(420 / n) - 1, 1), y0 - int(130 * v / scale_max)), color, -1)
        cv2.line(img, (460, y0), (880, y0), (0, 0, 0), 1)

    bars(trans, 190, f"per-frame translation (m), max {trans.max():.3f}", max(trans.max(), 1e-6), (200, 80, 0))
    bars(rot, 380, f"per-frame rotation (deg), max {rot.max():.3f}", max(rot.max(), 1e-6), (0, 140, 0))
    ratio = phot[:, 0] / phot[:, 1]
    bars(ratio, 570, f"photometric error pose/identity (<1 better), max {ratio.max():.2f}", max(ratio.max(), 1.0),
         (0, 0, 200))
    _write_png(path, img)


def main() -> int:
    here = Path(__file__).resolve().parents[1]
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(here.parent / "shared" / "data"))
    ap.add_argument("--out", default=str(here / "out" / "kitti"))
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    data, out = Path(args.data), Path(args.out)
    if not (data / "kitti_tracking").is_dir() or not (data / "kitti_raw").is_dir():
        raise SystemExit(f"{data}: expected kitti_tracking/ and kitti_raw/ (the shared KITTI folder)")
    report: dict = {}
    tracking_part(data / "kitti_tracking", out, report)
    raw_part(data / "kitti_raw", out, report)
    js = Path(args.json) if args.json else out / "must_show.json"
    atomic_write_text(js, json.dumps(report, indent=1) + "\n")
    print(f"wrote {out}/*.png and {js}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
