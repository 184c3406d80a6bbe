"""Perception cues, providers and lifting: synthetic cases with known answers, and the real KITTI drive
(skipped without ../shared/data)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from wamwarp.data import kitti
from wamwarp.perception import adapters, cues
from wamwarp.perception.depth import LidarDepth, StereoDepth, complete_depth, project_lidar
from wamwarp.perception.ego import LidarICP, SequencePoses, icp_point_to_plane, relative_motion
from wamwarp.perception.flow import DisFlow, consistency_mask, dis_flow
from wamwarp.perception.geometry import photometric_error, rigid_flow, unproject_depth
from wamwarp.perception.lifting import (ego_trajectory, flow_correspondences, heading_of, label_tracks,
                                        lift_object_tracks)
from wamwarp.perception.masks import BoxDepthMasks, MotionSegmentation, MotsMaskProvider

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
RAW = DATA / "kitti_raw"
TRACKING = DATA / "kitti_tracking" / "training"


def _kitti_helpers():
    try:  # rootdir-relative import (pytest's default prepend mode) or as a package
        import test_kitti
    except ImportError:
        from tests import test_kitti
    return test_kitti


def need_data():
    if not RAW.is_dir() or not TRACKING.is_dir():
        pytest.skip(f"real KITTI files not found: {DATA} (../shared/data beside the checkout)")


K = np.array([[200.0, 0, 80], [0, 200.0, 50], [0, 0, 1]])
W, H = 160, 100


def _texture(h, w, seed=0):
    rng = np.random.default_rng(seed)
    t = rng.random((h // 4 + 1, w // 4 + 1)).astype(np.float32)
    t = cv2.resize(t, (w, h), interpolation=cv2.INTER_CUBIC)
    return np.clip(np.repeat(t[..., None], 3, 2), 0, 1)


class FakeSeq:
    """A stand-in for a TrackingSequence/RawDrive: images, a calib, optional scans, frame count."""

    def __init__(self, images, right=None, scans=None, poses=None):
        self.images, self.right, self.scans = images, right, scans
        P2 = np.hstack([K, [[0], [0], [0]]])
        P3 = np.hstack([K, [[-K[0, 0] * 0.5], [0], [0]]])
        self.calib = kitti.TrackingCalib(P2=P2, P3=P3, R_rect=np.eye(3), Tr_velo_cam=np.eye(4)[:3])
        self.frame_count = len(images)
        self.poses = poses
        self.pose_source = None

    def image(self, f, cam=2):
        if cam == 3:
            if self.right is None:
                raise FileNotFoundError("no right image")
            return self.right[f]
        return self.images[f]

    def image_path(self, f, cam=2):
        if cam == 3 and self.right is None:
            raise FileNotFoundError(f"no image for frame {f} of camera 3")
        return Path(f"/fake/{cam}/{f}.png")

    def velodyne(self, f):
        return self.scans[f]


# ============================================================================ depth
def test_project_lidar_nearest_wins_and_pixel_convention():
    pts = np.array([[0.0, 0.0, 10.0, 1], [0.0, 0.0, 5.0, 1], [1.0, 0.5, 10.0, 1], [0, 0, -3, 1]])
    d = project_lidar(pts, np.eye(4), K, W, H)
    assert d[50, 80] == pytest.approx(5.0)  # two points on the principal ray: the nearer one
    assert d[60, 100] == pytest.approx(10.0)  # u = 200·0.1 + 80 = 100, v = 200·0.05 + 50 = 60
    assert (d > 0).sum() == 2


def test_complete_depth_fills_plane_not_sky():
    sparse = np.zeros((H, W), np.float32)
    sparse[40::4, ::3] = 12.0  # lidar rows from row 40 down
    dense = complete_depth(sparse)
    assert (dense[:40] == 0).all()
    filled = dense[44:, 3:-3]
    assert (filled > 0).all() and np.abs(filled - 12).max() < 1e-3


def test_lidar_depth_provider_and_protocol():
    pts = np.stack([np.zeros(3), np.zeros(3), [4.0, 6, 8], np.ones(3)], -1)
    seq = FakeSeq([_texture(H, W)], scans=[pts])
    dp = LidarDepth(seq, size=(W, H))
    assert isinstance(dp, cues.DepthProvider) and dp.name == "lidar"
    out = dp.depth(0)
    assert out.provider == "lidar" and out.depth[50, 80] == pytest.approx(4.0) and out.valid.sum() == 1


def test_stereo_sgbm_recovers_known_disparity():
    left = _texture(H, W + 40, seed=3)
    d = 10
    right = np.zeros_like(left)
    right[:, : W + 40 - d] = left[:, d:]  # x_right = x_left − d
    seq = FakeSeq([left[:, :W].copy()], right=[right[:, :W].copy()])
    dm = StereoDepth(seq, num_disparities=32).depth(0)
    z_true = K[0, 0] * 0.5 / d
    core = dm.depth[10:-10, 40:-10]
    assert dm.provider == "stereo_sgbm"
    assert np.median(core[core > 0]) == pytest.approx(z_true, rel=0.02)
    assert (core > 0).mean() > 0.8
    with pytest.raises(FileNotFoundError, match="right image"):
        StereoDepth(FakeSeq([left])).depth(0)


# ============================================================================ flow
def test_dis_flow_translation_and_consistency():
    big = _texture(H + 20, W + 20, seed=5)
    a = big[10:10 + H, 10:10 + W]
    b = big[8:8 + H, 6:6 + W]  # content moves by (+4, +2) px from a to b
    f = dis_flow(a, b)
    core = f[15:-15, 15:-15]
    np.testing.assert_allclose(np.median(core.reshape(-1, 2), 0), [4, 2], atol=0.2)
    seq = FakeSeq([a, b])
    ff = DisFlow(seq).flow(0, 1)
    assert isinstance(DisFlow(seq), cues.FlowProvider) and ff.provider == "dis_medium"
    assert ff.valid[15:-15, 15:-15].mean() > 0.95
    assert not ff.valid[:, -2:].any()  # targets leave the image on the right edge
    # an inconsistent backward flow is rejected everywhere
    assert not consistency_mask(ff.flow, ff.flow).any()


# ============================================================================ ego
def _plane_scene(rng):
    """Points on a ground plane, two walls and a few boxes (metres, velodyne-like frame, z up)."""
    g = np.c_[rng.uniform(-20, 20, 6000), rng.uniform(-20, 20, 6000), np.full(6000, -1.7)]
    w1 = np.c_[rng.uniform(-20, 20, 3000), np.full(3000, 8.0), rng.uniform(-1.7, 4, 3000)]
    w2 = np.c_[np.full(3000, 15.0), rng.uniform(-20, 20, 3000), rng.uniform(-1.7, 4, 3000)]
    boxes = []
    for cx, cy in [(5, -4), (-6, 3), (10, 2)]:
        face = np.c_[np.full(800, cx), cy + rng.uniform(-1, 1, 800), rng.uniform(-1.7, 0, 800)]
        side = np.c_[cx + rng.uniform(0, 2, 800), np.full(800, cy + 1), rng.uniform(-1.7, 0, 800)]
        boxes += [face, side]
    return np.vstack([g, w1, w2, *boxes])


def test_icp_point_to_plane_recovers_known_motion():
    rng = np.random.default_rng(0)
    target = _plane_scene(rng)
    T = np.eye(4)
    a = np.radians(2.0)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = [0.6, -0.2, 0.05]
    # the source sees the same scene re-sampled, from the moved sensor: target = T · source
    src_world = _plane_scene(np.random.default_rng(1))
    source = (src_world - T[:3, 3]) @ T[:3, :3]
    res = icp_point_to_plane(source, target)
    err = np.linalg.inv(T) @ res.target_from_source
    assert np.linalg.norm(err[:3, 3]) < 0.02
    assert np.degrees(np.arccos(np.clip((np.trace(err[:3, :3]) - 1) / 2, -1, 1))) < 0.05
    assert res.fitness > 0.8
    with pytest.raises(ValueError, match="correspondences"):
        icp_point_to_plane(source + 100, target)


def test_sequence_poses_provider(tmp_path):
    P = np.tile(np.eye(4), (3, 1, 1))
    P[:, 2, 3] = [0, 1, 2]
    seq = FakeSeq([None] * 3, poses=P)
    seq.pose_source = tmp_path / "poses" / "0000.txt"
    out = SequencePoses(seq).poses()
    assert isinstance(SequencePoses(seq), cues.EgoPoseProvider) and out.provider == "pose_file"
    tr, rot = relative_motion(out.world_from_cam)
    np.testing.assert_allclose(tr, [1, 1])
    np.testing.assert_allclose(rot, 0, atol=1e-6)
    seq.poses = None
    with pytest.raises(ValueError, match="no poses"):
        SequencePoses(seq).poses()


def test_rigid_flow_and_photometric_error():
    img = _texture(H, W, seed=7)
    depth = np.full((H, W), 10.0)
    T = np.eye(4)
    T[0, 3] = -0.25  # camera moves +0.25 m right → static points move −0.25 m in camera x: flow −5 px
    flow, ok = rigid_flow(depth, K, T)
    assert ok.sum() > 0.5 * ok.size   # most pixels stay in view: the checks below see data
    np.testing.assert_allclose(flow[ok][:, 0], -5.0, atol=1e-9)
    np.testing.assert_allclose(flow[ok][:, 1], 0, atol=1e-9)
    nxt = np.zeros_like(img)
    nxt[:, : W - 5] = img[:, 5:]
    assert photometric_error(img, nxt, depth, K, T) < 1e-4 < photometric_error(img, nxt, depth, K, np.eye(4))


# ============================================================================ masks
def test_box_depth_masks_inside_2d_box(tmp_path):
    _write_sequence = _kitti_helpers()._write_sequence

    _write_sequence(tmp_path, frames=2, size=(1242, 375))
    seq = kitti.KittiTracking(tmp_path).sequence("0000")
    # relabel one car at a realistic place; project it, then refine with a depth map of the box's front
    lines = ["0 0 Car 0 0 -1.57 500 160 700 260 1.5 1.6 3.9 1.0 1.6 12 -1.57",
             "1 0 Car 0 0 -1.57 500 160 700 260 1.5 1.6 3.9 1.0 1.6 12 -1.57"]
    (seq.root / "label_02" / "0000.txt").write_text("\n".join(lines) + "\n")
    seq = kitti.KittiTracking(tmp_path).sequence("0000")
    bm = BoxDepthMasks(seq).masks(0)
    m = bm.mask(0)
    ys, xs = np.nonzero(m)
    assert m.sum() > 500 and xs.min() >= 500 and xs.max() <= 701 and ys.min() >= 160 and ys.max() <= 261

    class WallDepth:  # a wall 30 m away behind the car, the car's rear face at z ≈ 10
        name = "test_depth"

        def depth(self, frame):
            d = np.full((375, 1242), 30.0, np.float32)
            d[m] = 10.1
            d[ys.min():ys.min() + 10] = 30.0  # the top rows of the hull see the background
            return cues.DepthMap(depth=d, valid=np.ones_like(d, bool), provider=self.name)

    bd = BoxDepthMasks(seq, WallDepth()).masks(0)
    assert bd.provider == "label_box+test_depth"
    assert bd.mask(0).sum() == m.sum() - m[ys.min():ys.min() + 10].sum()
    assert bd.scores[0] < 1


def _moving_patch_sequence(n=4, step=6):
    bg = _texture(H, W, seed=11)
    patch = _texture(30, 30, seed=12) * 0.5 + 0.5
    imgs, truth = [], []
    for f in range(n):
        img = bg.copy()
        x0 = 30 + step * f
        img[40:70, x0:x0 + 30] = patch
        m = np.zeros((H, W), bool)
        m[40:70, x0:x0 + 30] = True
        imgs.append(img)
        truth.append(m)
    return imgs, truth


class ConstDepth:
    name = "const"

    def __init__(self, z):
        self.z = z

    def depth(self, frame):
        d = np.full((H, W), self.z, np.float32)
        return cues.DepthMap(depth=d, valid=np.ones((H, W), bool), provider=self.name)


def _assert_one_tracked_patch(out, frames, truth) -> None:
    """Each frame holds exactly one instance overlapping the true patch (IoU > 0.6), with one identity over time."""
    ids = set()
    for f in frames:
        m = out[f]
        assert len(m.track_ids) == 1, f"frame {f}: {m.track_ids}"
        seg = m.mask(m.track_ids[0])
        iou = (seg & truth[f]).sum() / (seg | truth[f]).sum()
        assert iou > 0.6, f"frame {f}: IoU {iou:.2f}"
        ids.add(int(m.track_ids[0]))
    assert len(ids) == 1  # one identity over time


@pytest.mark.parametrize("baseline, step", [(1, 4), (3, 2)])  # DIS on this small image keeps up to ~6 px
def test_motion_segmentation_tracks_a_moving_patch(baseline, step):
    imgs, truth = _moving_patch_sequence(n=6, step=step)
    seq = FakeSeq(imgs)
    poses = np.tile(np.eye(4), (len(imgs), 1, 1))
    ms = MotionSegmentation(seq, ConstDepth(20.0), DisFlow(seq), poses, min_area=200, baseline=baseline)
    out = ms.run(range(3))
    _assert_one_tracked_patch(out, range(3), truth)
    with pytest.raises(ValueError, match=f"needs frame {6 - baseline + baseline}"):
        ms.run([6 - baseline])


class _RecordingSeq(FakeSeq):
    """A FakeSeq that records which frames' images were read."""

    def __init__(self, images):
        super().__init__(images)
        self.read = set()

    def image(self, f, cam=2):
        self.read.add(int(f))
        return super().image(f, cam)


@pytest.mark.parametrize("baseline, step", [(1, 4), (3, 2)])
def test_causal_motion_segmentation_reads_no_later_frame(baseline, step):
    """causal=True pairs t with t − k: the masks of frames ≤ t read images of frames ≤ t only, and still find and
    track the moving patch; a frame without k predecessors is refused."""
    imgs, truth = _moving_patch_sequence(n=6, step=step)
    seq = _RecordingSeq(imgs)
    poses = np.tile(np.eye(4), (len(imgs), 1, 1))
    ms = MotionSegmentation(seq, ConstDepth(20.0), DisFlow(seq), poses, min_area=200, baseline=baseline,
                            causal=True)
    last = baseline + 2
    out = ms.run(range(baseline, last + 1))
    assert max(seq.read) == last, f"read frames {sorted(seq.read)} beyond {last}"
    _assert_one_tracked_patch(out, range(baseline, last + 1), truth)  # tracked with the past-pointing flow
    assert ms.name.startswith("motion_seg_causal(")
    with pytest.raises(ValueError, match=f"needs frame {-1}"):
        MotionSegmentation(seq, ConstDepth(20.0), DisFlow(seq), poses, baseline=baseline, causal=True).run(
            [baseline - 1])


def test_mots_provider_real():
    need_data()
    seq = kitti.KittiTracking(TRACKING).sequence("0001")
    mp = MotsMaskProvider(seq)
    m = mp.masks(10)
    lab = seq.labels.at_frame(10)
    assert m.ids.shape == (375, 1242) and len(m.track_ids) > 5
    assert set(m.track_ids.tolist()) <= set(lab.track_id.tolist())  # MOTS ids are the tracking ids
    assert set(m.categories) <= {"Car", "Pedestrian"}


# ============================================================================ lifting
def test_lifting_known_answer():
    """A fronto-parallel square patch 10 m ahead moves +0.5 m/frame along x while the camera moves +1 m/frame
    along z past a static wall at 30 m: centres, heading, and 3D flow correspondences are known exactly."""
    n, z_obj, z_wall, half = 4, 10.0, 30.0, 0.5
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = np.arange(n) * 1.0
    masks, depths, flows = {}, {}, []
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    obj_world = [np.array([-1.0 + 0.5 * f, 0.2, z_obj]) for f in range(n)]

    def frame_maps(f):
        cz = poses[f][2, 3]
        c = obj_world[f] - [0, 0, cz]
        x = (u - K[0, 2]) / K[0, 0]
        y = (v - K[1, 2]) / K[1, 1]
        zo = c[2]
        on = (np.abs(x * zo - c[0]) <= half) & (np.abs(y * zo - c[1]) <= half)
        depth = np.where(on, zo, z_wall - cz).astype(np.float32)
        ids = np.where(on, 7, -1).astype(np.int32)
        return depth, ids

    for f in range(n):
        d, ids = frame_maps(f)
        depths[f] = cues.DepthMap(depth=d, valid=np.ones_like(d, bool), provider="exact")
        masks[f] = cues.InstanceMasks(ids=ids, track_ids=np.array([7]), categories=["Car"], scores=np.ones(1),
                                      provider="exact", frame=f)
    for f in range(n - 1):  # exact flow: lift with depth, move (object or static), reproject
        X = unproject_depth(depths[f].depth, K) + [0, 0, poses[f][2, 3]]
        on = masks[f].ids == 7
        X[on] += obj_world[f + 1] - obj_world[f]
        Xc = X - [0, 0, poses[f + 1][2, 3]]
        fu = K[0, 0] * Xc[..., 0] / Xc[..., 2] + K[0, 2] - u
        fv = K[1, 1] * Xc[..., 1] / Xc[..., 2] + K[1, 2] - v
        flows.append(cues.FlowField(flow=np.stack([fu, fv], -1).astype(np.float32), valid=np.ones((H, W), bool),
                                    provider="exact", t=f, t_next=f + 1))
    tracks = lift_object_tracks(masks, depths, K, poses, min_points=5)
    tr = tracks[7]
    np.testing.assert_allclose(tr.centers, np.stack(obj_world), atol=0.02)
    np.testing.assert_allclose(tr.heading, 0.0, atol=1e-6)  # moving along +x: heading 0
    assert tr.category == "Car" and (tr.confidence > 0.9).all()
    corr = flow_correspondences(flows, depths[0], depths[n - 1], K, poses, stride=2, masks=masks[0])
    on = corr.track == 7
    assert on.sum() > 20 and (~on).sum() > 1000
    np.testing.assert_allclose(corr.f[on], np.tile(obj_world[-1] - obj_world[0], (on.sum(), 1)), atol=0.05)
    np.testing.assert_allclose(np.median(np.abs(corr.f[~on]), 0), 0, atol=1e-3)  # static: no world motion
    with pytest.raises(ValueError, match="do not chain"):
        flow_correspondences([flows[0], flows[2]], depths[0], depths[3], K, poses)
    ego = ego_trajectory(poses, "exact")
    np.testing.assert_allclose(ego.centers[:, 2], np.arange(n))
    np.testing.assert_allclose(ego.heading, -np.pi / 2)  # looking along +z
    assert heading_of(np.array([0.0, 0, -1])) == pytest.approx(np.pi / 2)


def test_label_tracks_world_centres(tmp_path):
    _write_sequence = _kitti_helpers()._write_sequence

    _write_sequence(tmp_path, frames=3)
    seq = kitti.KittiTracking(tmp_path).sequence("0000")
    tr = label_tracks(seq.labels, seq.calib, seq.poses)
    assert sorted(tr) == [0, 1]
    car = tr[0]
    c2r = seq.calib.cam2_from_rect()[:3, 3]
    # camera moves +0.5 m/frame in z while the box's camera z grows by 1 m/frame: world z grows 1.5 m/frame
    expect = np.array([[1.0, 1.6 - 0.75, 10 + f] + np.array([0, 0, 0.5 * f]) for f in range(3)]) + c2r
    np.testing.assert_allclose(car.centers, expect, atol=1e-9)
    np.testing.assert_allclose(car.heading, -1.57)
    assert car.category == "Car" and tr[1].confidence[0] == pytest.approx(0.75)


# ============================================================================ adapters
@pytest.mark.parametrize("cls, pip", [(adapters.Sam3Masks, "sam3"), (adapters.DepthAnything3Depth, "Depth-Anything-3"),
                                      (adapters.VggtGeometry, "vggt"), (adapters.WaftFlow, "WAFT")])
def test_adapters_fail_with_instructions(cls, pip, tmp_path, monkeypatch):
    monkeypatch.setenv("WAMWARP_MODELS", str(tmp_path / "models"))
    with pytest.raises(adapters.ModelUnavailable) as ei:
        cls(None)
    msg = str(ei.value)
    assert pip in msg and str(tmp_path / "models") in msg and "weights" in msg


# ============================================================================ real drive
def test_real_icp_and_photometric():
    need_data()
    drive = kitti.KittiRaw(RAW).drive("2011_09_26_drive_sfnd_sync")
    ego = LidarICP(drive).poses([0, 1, 2, 3])
    tr, rot = relative_motion(ego.world_from_cam)
    assert ego.provider == "lidar_icp" and (tr > 0.15).all() and (tr < 0.3).all() and (rot < 0.2).all()
    assert (ego.world_from_cam[1:, 2, 3] > 0).all()  # driving forward along camera z
    sparse = LidarDepth(drive)
    P = ego.world_from_cam
    for n in range(3):
        I0, I1, D = drive.image(n), drive.image(n + 1), sparse.depth(n).depth
        assert photometric_error(I0, I1, D, drive.calib.K2, np.linalg.inv(P[n + 1]) @ P[n]) < \
            photometric_error(I0, I1, D, drive.calib.K2, np.eye(4))


def test_real_seq0001_boxes_project_into_label_boxes():
    """Must-show: cars of sequence 0001 (frames 10/15/20): the projected 3D box matches the 2D label box
    (IoU ≥ 0.7 when unoccluded) and the KITTI-MOTS mask lies inside the 2D box."""
    need_data()
    from wamwarp.perception.masks import project_box_corners

    seq = kitti.KittiTracking(TRACKING).sequence("0001")
    mp = MotsMaskProvider(seq)
    n_unocc = 0
    for frame in (10, 15, 20):
        lab = seq.labels.at_frame(frame).without_dontcare()
        m = mp.masks(frame)
        for k in np.nonzero(lab.cls == "Car")[0]:
            uv, z = project_box_corners(lab.corners()[k], seq.calib.P2)
            assert (z > 0).all()
            proj = np.array([max(uv[:, 0].min(), 0), max(uv[:, 1].min(), 0), min(uv[:, 0].max(), 1241),
                             min(uv[:, 1].max(), 374)])
            b = lab.bbox[k]
            ix = max(0, min(proj[2], b[2]) - max(proj[0], b[0]))
            iy = max(0, min(proj[3], b[3]) - max(proj[1], b[1]))
            iou = ix * iy / ((proj[2] - proj[0]) * (proj[3] - proj[1]) + (b[2] - b[0]) * (b[3] - b[1]) - ix * iy)
            if lab.occluded[k] == 0:
                n_unocc += 1
                assert iou >= 0.7, (frame, int(lab.track_id[k]), iou)
            tid = int(lab.track_id[k])
            if tid in m.track_ids:
                ys, xs = np.nonzero(m.mask(tid))
                inside = ((xs >= b[0] - 1) & (xs <= b[2] + 1) & (ys >= b[1] - 1) & (ys <= b[3] + 1)).mean()
                assert inside >= 0.95, (frame, tid, inside)
    assert n_unocc >= 3


def test_icp_rejects_empty_scan(tmp_path):
    seq = FakeSeq([None, None], scans=[np.zeros((10, 4), np.float32)] * 2)
    seq.velodyne_path = lambda f: tmp_path / f"{f:06d}.bin"
    with pytest.raises(ValueError, match=r"000000\.bin: only 0 points"):
        LidarICP(seq).poses()
