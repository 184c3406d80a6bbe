"""Mask providers with identities: KITTI-MOTS masks, label boxes refined by depth, and motion segmentation
(flow that ego motion + depth do not explain, grouped into connected instances and tracked over time)."""

from __future__ import annotations

import time

import cv2
import numpy as np

from .cues import InstanceMasks
from .geometry import rigid_flow, unproject_depth

__all__ = ["MotsMaskProvider", "BoxDepthMasks", "MotionSegmentation", "box_hull_mask", "project_box_corners"]

MOTS_CLASSES = {1: "Car", 2: "Pedestrian"}


class MotsMaskProvider:
    """KITTI-MOTS masks of a sequence (``instances_txt`` or ``instances/*.png``); class-10 ignore regions are
    dropped.  Track ids are the MOTS instance ids (``obj_id % 1000``, the label_02 track ids)."""

    name = "kitti_mots"

    def __init__(self, seq):
        if seq.mots is None:
            raise FileNotFoundError(f"{seq}: no KITTI-MOTS masks (instances_txt/ or instances/)")
        self.seq = seq
        self.mots = seq.mots

    def masks(self, frame: int) -> InstanceMasks:
        t0 = time.perf_counter()
        rows = [r for r in self.mots.rows_at(frame) if not self.mots.is_ignore[r]]
        if rows:
            h, w = int(self.mots.height[rows[0]]), int(self.mots.width[rows[0]])
        else:
            h, w = (int(self.mots.height[0]), int(self.mots.width[0])) if len(self.mots) else (0, 0)
        ids = np.full((h, w), -1, dtype=np.int32)
        tids, cats = [], []
        for r in rows:
            m = self.mots.mask(r)
            if m.shape != (h, w):
                raise ValueError(f"{self.mots.path}:{int(self.mots.line[r])}: mask size {m.shape} differs from "
                                 f"the frame's other masks {(h, w)}")
            tid = int(self.mots.track_id[r])
            ids[m] = tid
            tids.append(tid)
            cats.append(MOTS_CLASSES.get(int(self.mots.class_id[r]), f"class_{int(self.mots.class_id[r])}"))
        return InstanceMasks(ids=ids, track_ids=np.array(tids, dtype=np.int64), categories=cats,
                             scores=np.ones(len(tids)), provider=self.name, frame=frame,
                             seconds=time.perf_counter() - t0)


def project_box_corners(corners_rect0: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """3D box corners ``[..., 8, 3]`` (rectified camera-0 frame) through a projection ``P [3, 4]`` →
    pixels ``[..., 8, 2]`` and depths ``[..., 8]``."""
    X = np.concatenate([corners_rect0, np.ones(corners_rect0.shape[:-1] + (1,))], -1)
    x = X @ P.T
    z = x[..., 2]
    return x[..., :2] / np.where(np.abs(z) < 1e-9, 1e-9, z)[..., None], z


def box_hull_mask(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """Filled convex hull of projected points ``[8, 2]`` → bool ``[H, W]``."""
    hull = cv2.convexHull(np.round(uv).astype(np.int32).reshape(-1, 1, 2))
    m = np.zeros((height, width), np.uint8)
    cv2.fillConvexPoly(m, hull, 1)
    return m.astype(bool)


class BoxDepthMasks:
    """Masks from KITTI labels: the 2D label box ∩ the projected 3D box, refined by depth when a depth provider
    is given (keep pixels whose lifted point lies inside the 3D box inflated by ``margin`` metres).

    Track ids and categories are the labels'; score = share of the box-hull pixels kept by the depth test
    (1 without depth).
    """

    def __init__(self, seq, depth_provider=None, *, margin: float = 0.3, size: tuple | None = None):
        if seq.labels is None:
            raise FileNotFoundError(f"{seq}: no label_02 file for box masks")
        self.seq = seq
        self.depth_provider = depth_provider
        self.margin = float(margin)
        self.size = size
        self.name = "label_box" + (f"+{depth_provider.name}" if depth_provider is not None else "")

    def _size(self, frame):
        if self.size is None:
            img = cv2.imread(str(self.seq.image_path(frame, 2)), cv2.IMREAD_UNCHANGED)
            self.size = (img.shape[1], img.shape[0])
        return self.size

    def masks(self, frame: int) -> InstanceMasks:
        t0 = time.perf_counter()
        w, h = self._size(frame)
        calib = self.seq.calib
        lab = self.seq.labels.at_frame(frame).without_dontcare()
        ids = np.full((h, w), -1, dtype=np.int32)
        zbuf = np.full((h, w), np.inf)
        pts_cam2 = None
        if self.depth_provider is not None:
            dm = self.depth_provider.depth(frame)
            pts_cam2 = unproject_depth(dm.depth, calib.K2)
            has_depth = dm.valid
        rect_from_cam2 = np.linalg.inv(calib.cam2_from_rect())
        corners = lab.corners()
        scores = []
        for k in range(len(lab)):
            uv, z = project_box_corners(corners[k], calib.P2)
            if (z <= 0.1).any():
                scores.append(0.0)
                continue
            m = box_hull_mask(uv, w, h)
            l, t, r, b = lab.bbox[k]
            box2d = np.zeros_like(m)
            box2d[max(int(np.floor(t)), 0):int(np.ceil(b)) + 1, max(int(np.floor(l)), 0):int(np.ceil(r)) + 1] = True
            m &= box2d
            hull_px = int(m.sum())
            if pts_cam2 is not None:
                # lifted point in the object's frame: inside the inflated box, or no depth there (keep: unknown)
                P = pts_cam2[m] @ rect_from_cam2[:3, :3].T + rect_from_cam2[:3, 3] - lab.location[k]
                c, s = np.cos(lab.rotation_y[k]), np.sin(lab.rotation_y[k])
                xo = c * P[:, 0] - s * P[:, 2]
                zo = s * P[:, 0] + c * P[:, 2]
                hh, ww, ll = lab.dims[k]
                inside = (np.abs(xo) <= ll / 2 + self.margin) & (np.abs(zo) <= ww / 2 + self.margin) & \
                         (P[:, 1] <= self.margin) & (P[:, 1] >= -hh - self.margin)
                keep = inside | ~has_depth[m]
                mm = np.zeros_like(m)
                mm[m] = keep
                m = mm
            scores.append(float(m.sum()) / max(hull_px, 1))
            # nearer objects occlude farther ones
            dist = float(np.linalg.norm(lab.centers()[k]))
            closer = m & (dist < zbuf)
            ids[closer] = int(lab.track_id[k])
            zbuf[closer] = dist
        return InstanceMasks(ids=ids, track_ids=lab.track_id.copy(), categories=list(lab.cls), scores=np.array(scores),
                             provider=self.name, frame=frame, seconds=time.perf_counter() - t0)


class MotionSegmentation:
    """Moving-object masks for drives without labels.

    At frame t: residual r = |F_{t→t+k} − F_rigid|, F_rigid the flow ego motion and depth predict for a static
    scene, k = ``baseline`` frames (3 by default: objects moving almost with the ego, like the car ahead, leave
    a residual that grows with k while flow noise does not).  Pixels with consistent flow, depth and r > ``abs_px`` + ``rel`` · |F_rigid| are moving; they are
    cleaned by morphology, grouped into 8-connected components (≥ ``min_area`` px), each split where its world-frame 3D scene
    flow (depth at t and t+k, flow, poses) on the ground plane holds two motions (2-means, centres more than
    ``split_m`` metres apart, each ≥ 10 % of the pixels: the car ahead touching a passing truck), and
    tracked: a component
    inherits the id of the previous frame's instance that covers most of it after warping the previous id map
    with the backward flow (share ≥ ``min_overlap``) and whose lifted centre is within ``max_jump_m`` of the
    track's last one, else it starts a new track.  Category from the lifted 3D
    extent (``Truck`` when longer than 6 m or taller than 2.6 m, else ``Car``); score = 1 − exp(−(mean normalised
    residual − 1)); components scoring below ``min_score`` are dropped.

    ``causal=True`` pairs frame t with t − k instead of t + k (flow, depth and pose of the past frame only), so
    the masks of frame t never read a later frame: what a streaming predictor at t may use.  The first k frames
    of a sequence then get no masks.

    Call :meth:`run` over consecutive frames (tracking needs the previous frame); ``masks(frame)`` returns
    what ``run`` computed.
    """

    name = "motion_seg"

    def __init__(self, seq, depth_provider, flow_provider, ego, *, abs_px: float = 2.5, rel: float = 0.3,
                 min_area: int = 800, min_overlap: float = 0.3, min_score: float = 0.12, baseline: int = 3,
                 depth_edge: float | None = None, split_m: float = 0.4, max_jump_m: float = 3.0,
                 causal: bool = False):
        self.seq = seq
        self.depth_provider = depth_provider
        self.flow_provider = flow_provider
        self.poses = ego.world_from_cam if hasattr(ego, "world_from_cam") else np.asarray(ego)
        self.abs_px, self.rel = float(abs_px), float(rel)
        self.min_area, self.min_overlap, self.min_score = int(min_area), float(min_overlap), float(min_score)
        self.name = f"motion_seg({depth_provider.name},{flow_provider.name})"
        self._out: dict[int, InstanceMasks] = {}
        self.flows: dict[int, object] = {}
        self.depths: dict[int, object] = {}
        self._next_id = 0
        self.baseline = int(baseline)
        self.depth_edge = None if depth_edge is None else float(depth_edge)
        self.split_m = float(split_m)
        self.max_jump_m = float(max_jump_m)
        if self.baseline < 1:
            raise ValueError(f"baseline: frames between the flow's ends must be ≥ 1, got {baseline}")
        self.causal = bool(causal)
        # the other end of the flow window: t + k, or t − k when causal (no later frame is read)
        self.step = -self.baseline if self.causal else self.baseline
        if self.causal:
            self.name = f"motion_seg_causal({depth_provider.name},{flow_provider.name})"
        self._votes: dict[int, list] = {}
        self._last_centre: dict[int, np.ndarray] = {}  # world-frame median of each track's lifted points

    def moving_pixels(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """Bool ``[H, W]`` moving-pixel mask and the normalised residual ``[H, W]`` at ``frame`` (t → t+1)."""
        K = self.seq.calib.K2
        dm = self.depths.get(frame) or self.depth_provider.depth(frame)
        fl = self.flows.get(frame) or self.flow_provider.flow(frame, frame + self.step)
        self.depths[frame], self.flows[frame] = dm, fl
        t0 = time.perf_counter()
        T = np.linalg.inv(self.poses[frame + self.step]) @ self.poses[frame]
        rf, ok = rigid_flow(dm.depth, K, T)
        res = np.linalg.norm(fl.flow - rf, axis=-1)
        thr = self.abs_px + self.rel * np.linalg.norm(rf, axis=-1)
        norm_res = res / thr
        moving = ok & fl.valid & (norm_res > 1.0)
        m = moving.astype(np.uint8)
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((11, 11), np.uint8))
        out = m.astype(bool) & ok
        if self.depth_edge is not None:  # optional: cut along depth edges (splits objects with see-through gaps)
            logz = np.log(np.maximum(dm.depth, 0.1)).astype(np.float32)
            grad = np.maximum(np.abs(cv2.Sobel(logz, cv2.CV_32F, 1, 0, ksize=3)),
                              np.abs(cv2.Sobel(logz, cv2.CV_32F, 0, 1, ksize=3))) / 4
            out &= ~(cv2.dilate((grad > self.depth_edge).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)
        # 3D scene flow in the world frame, X(t+k) − X(t), from the flow and depth at both ends: constant over a
        # translating rigid object whatever its depth, so it separates touching objects that move differently
        Kinv_dep = self.depths.get(frame + self.step) or self.depth_provider.depth(frame + self.step)
        self.depths[frame + self.step] = Kinv_dep
        h, w = dm.depth.shape
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        tx = np.clip(np.rint(gx + fl.flow[..., 0]), 0, w - 1).astype(int)
        ty = np.clip(np.rint(gy + fl.flow[..., 1]), 0, h - 1).astype(int)
        z2 = Kinv_dep.depth[ty, tx]
        X1 = unproject_depth(dm.depth, K)
        X2 = np.stack([(tx + 0.5 - K[0, 2]) / K[0, 0] * z2, (ty + 0.5 - K[1, 2]) / K[1, 1] * z2, z2], -1)
        P1, P2 = self.poses[frame], self.poses[frame + self.step]
        self._scene_flow = (X2 @ P2[:3, :3].T + P2[:3, 3]) - (X1 @ P1[:3, :3].T + P1[:3, 3])
        self._scene_flow[z2 <= 0] = np.nan
        self._residual_seconds = time.perf_counter() - t0
        return out, norm_res

    def _category(self, pts: np.ndarray) -> str:
        if len(pts) < 20:
            return "Car"
        lo, hi = np.percentile(pts, 5, axis=0), np.percentile(pts, 95, axis=0)
        ext = hi - lo
        return "Truck" if (max(ext[0], ext[2]) > 6.0 or ext[1] > 2.6) else "Car"

    def _split(self, comp: np.ndarray, depth: int) -> list:
        """Split a component whose residual flow holds two distinct motions (2-means on the residual vectors;
        split when the centres differ by more than ``split_px``), recursively ``depth`` times; parts smaller than
        ``min_area`` are dropped."""
        if depth == 0 or comp.sum() < 2 * self.min_area:
            return [comp]
        r = self._scene_flow[comp][:, [0, 2]].astype(np.float32)  # ground-plane motion (x, z)
        fin = np.isfinite(r).all(1)
        if fin.sum() < 2 * self.min_area:
            return [comp]
        # robust 2-means: depth mismatches at t+k give scene-flow outliers of metres; fit on inliers only
        med = np.median(r[fin], 0)
        mad = np.median(np.abs(r[fin] - med), 0) * 1.4826 + 0.05
        inl = fin & (np.abs(r - med) <= np.maximum(4 * mad, 1.0)).all(1)
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.01)
        cv2.setRNGSeed(0)
        fit = r[inl][:: max(1, int(inl.sum()) // 4000)]  # a few thousand points fix two centres
        _, _, centres = cv2.kmeans(np.ascontiguousarray(fit), 2, None, crit, 2, cv2.KMEANS_PP_CENTERS)
        rr = np.where(fin[:, None], r, med)
        labels = np.argmin(((rr[:, None, :] - centres[None]) ** 2).sum(-1), 1)
        share = float((labels == 0).mean())
        if np.linalg.norm(centres[0] - centres[1]) < self.split_m or min(share, 1 - share) < 0.1:
            return [comp]
        out = []
        for k in (0, 1):
            sub = np.zeros_like(comp)
            sub[comp] = labels.ravel() == k
            sub = cv2.morphologyEx(sub.astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
            n, lab, stats, _ = cv2.connectedComponentsWithStats(sub, connectivity=8)
            for c in range(1, n):
                if stats[c, cv2.CC_STAT_AREA] >= self.min_area:
                    out.extend(self._split(lab == c, depth - 1))
        return out or [comp]

    def _segment(self, frame: int, prev: InstanceMasks | None) -> InstanceMasks:
        moving, norm_res = self.moving_pixels(frame)
        t0 = time.perf_counter()  # the segmentation's own cost; flow and depth report theirs
        n, lab, stats, _ = cv2.connectedComponentsWithStats(moving.astype(np.uint8), connectivity=8)
        h, w = moving.shape
        ids = np.full((h, w), -1, dtype=np.int32)
        prop = None
        if prev is not None:
            # where each pixel of t was at t−1: the backward one-frame flow, or for a longer baseline the
            # forward flow t → t+k scaled by −1/k (constant motion over the window)
            if self.causal:  # the flow t → t−k scaled by 1/k
                back = self.flows[frame].flow / self.baseline
            elif self.baseline == 1 and self.flows[frame - 1].backward is not None:
                back = self.flows[frame - 1].backward
            else:
                back = -self.flows[frame].flow / self.baseline
            gx, gy = np.meshgrid(np.arange(w), np.arange(h))
            xs = np.clip(np.rint(gx + back[..., 0]).astype(int), 0, w - 1)
            ys = np.clip(np.rint(gy + back[..., 1]).astype(int), 0, h - 1)
            prop = prev.ids[ys, xs]
        K = self.seq.calib.K2
        pts_all = unproject_depth(self.depths[frame].depth, K)
        parts = []
        for c in range(1, n):
            if stats[c, cv2.CC_STAT_AREA] >= self.min_area:
                parts.extend(self._split(lab == c, depth=2))
        parts.sort(key=lambda m: -int(m.sum()))
        tids, cats, scores, taken = [], [], [], set()
        for cm in parts:
            area = int(cm.sum())
            score = float(1 - np.exp(-(np.mean(norm_res[cm]) - 1)))
            if score < self.min_score:  # weakly moving blobs: flow noise on the road, far parallel traffic
                continue
            valid_pts = pts_all[cm & self.depths[frame].valid]
            centre = None
            if len(valid_pts) >= 20:
                P = self.poses[frame]
                centre = np.median(valid_pts, 0) @ P[:3, :3].T + P[:3, 3]
            tid = None
            if prop is not None:
                vals = prop[cm]
                vals = vals[vals >= 0]
                if vals.size:
                    u, cnt = np.unique(vals, return_counts=True)
                    best = int(u[np.argmax(cnt)])
                    last = self._last_centre.get(best)
                    near = centre is None or last is None or np.linalg.norm(centre - last) <= self.max_jump_m
                    if cnt.max() / area >= self.min_overlap and best not in taken and near:
                        tid = best
            if tid is None:
                tid = self._next_id
                self._next_id += 1
            taken.add(tid)
            if centre is not None:
                self._last_centre[tid] = centre
            ids[cm] = tid
            tids.append(tid)
            votes = self._votes.setdefault(tid, [])
            votes.append(self._category(valid_pts))
            cats.append(max(set(votes), key=votes.count))  # the track's majority so far
            scores.append(score)
        return InstanceMasks(ids=ids, track_ids=np.array(tids, dtype=np.int64), categories=cats,
                             scores=np.clip(np.array(scores), 0, 1), provider=self.name, frame=frame,
                             seconds=time.perf_counter() - t0 + self._residual_seconds)

    def run(self, frames) -> dict[int, InstanceMasks]:
        """Segment and track over consecutive ``frames`` (each needs frame ± baseline for flow and pose)."""
        prev = None
        for f in frames:
            if not 0 <= f + self.step < len(self.poses):
                raise ValueError(f"motion segmentation at frame {f} needs frame {f + self.step} "
                                 f"(poses: {len(self.poses)})")
            if prev is not None and prev.frame != f - 1:
                prev = None
            prev = self._segment(f, prev)
            self._out[f] = prev
        return self._out

    def masks(self, frame: int) -> InstanceMasks:
        if frame not in self._out:
            self.run([frame])
        return self._out[frame]
