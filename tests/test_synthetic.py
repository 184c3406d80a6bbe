"""Synthetic Newton sequences: conventions, exact ground truth, KITTI layout read back by the data layer."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from wamwarp.data import synthetic as syn
from wamwarp.data.synthetic import SynthConfig, generate_sequence, write_sequence

W, H, F = 621, 188, 4   # the working resolution (half KITTI)


@pytest.fixture(scope="module")
def seq():
    return generate_sequence(SynthConfig(frames=F, width=W, height=H, seed=1))


@pytest.fixture(scope="module")
def written(seq, tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    write_sequence(seq, out, 0)
    return out / "training"


def _box_iou(a, b):
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]) + 1)
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]) + 1)
    inter = ix * iy
    area = lambda r: (r[2] - r[0] + 1) * (r[3] - r[1] + 1)  # noqa: E731
    return inter / (area(a) + area(b) - inter)


# ------------------------------------------------------------------------------------------------ config
@pytest.mark.parametrize("kwargs", [dict(frames=0), dict(width=8), dict(height=5000), dict(seed=-1),
                                    dict(antialias_samples=0), dict(ego_speed=(5.0, 1.0)), dict(frames=2.5)])
def test_bad_config_is_refused(kwargs):
    with pytest.raises(ValueError, match="SynthConfig"):
        generate_sequence(SynthConfig(**kwargs))


# ------------------------------------------------------------------------------------------------ in memory
def test_arrays_and_conventions(seq):
    assert seq.rgb.shape == (F, H, W, 3) and seq.rgb.dtype == np.float32
    assert seq.rgb_right.shape == (F, H, W, 3)
    assert 0.0 <= seq.rgb.min() and seq.rgb.max() <= 1.0
    assert seq.depth.shape == (F, H, W) and seq.depth.dtype == np.float32 and (seq.depth >= 0).all()
    assert seq.instance.shape == (F, H, W) and seq.instance.dtype == np.int32
    assert seq.flow.shape == (F - 1, H, W, 2) and seq.flow_valid.shape == (F - 1, H, W)
    np.testing.assert_allclose(seq.world_from_cam[0], np.eye(4), atol=1e-12)
    assert seq.baseline_m == pytest.approx(0.54)
    np.testing.assert_allclose(seq.K, syn.kitti_intrinsics(W, H))
    # sky (no hit) only in the upper half; the road fills the bottom rows
    assert (seq.depth[:, -5:] > 0).all()
    sky_rows = np.nonzero((seq.depth == 0).any(axis=(0, 2)))[0]
    assert sky_rows.max() < H * 0.6
    ids = {o.track_id for o in seq.objects}
    assert set(np.unique(seq.instance)) <= ids | {-1}
    cats = {o.category for o in seq.objects}
    assert {"Car", "Pedestrian", "Cyclist"} <= cats
    # the ego drives forward (+z of camera 0) on a flat road: camera height constant, no roll/pitch
    assert seq.world_from_cam[-1, 2, 3] > seq.world_from_cam[0, 2, 3]
    np.testing.assert_allclose(seq.world_from_cam[:, 1, 3], 0.0, atol=1e-9)
    np.testing.assert_allclose(seq.world_from_cam[:, :3, 1], np.tile([0, 1.0, 0], (F, 1)), atol=1e-9)
    # the stereo pair differs (parallax) but shows the same scene
    assert 0.005 < np.abs(seq.rgb - seq.rgb_right).mean() < 0.2


def test_objects_and_parts(seq):
    for o in seq.objects:
        assert o.world_from_object.shape == (F, 4, 4)
        assert o.world_from_part.shape == (F, len(o.part_names), 4, 4)
        np.testing.assert_allclose(o.world_from_part[:, 0], o.world_from_object, atol=1e-9)
        R = o.world_from_object[:, :3, :3]
        np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.tile(np.eye(3), (F, 1, 1)), atol=1e-9)
        # KITTI object frame: y axis points down (world y, since the road is flat)
        np.testing.assert_allclose(R[:, :, 1], np.tile([0, 1.0, 0], (F, 1)), atol=1e-9)
        # objects stand on the road (1.65 m below camera 0) or on the 0.15 m sidewalk
        height = 1.65 - o.world_from_object[:, 1, 3]
        assert np.all((np.abs(height) < 1e-6) | (np.abs(height - 0.15) < 1e-6))
        moved = np.ptp(o.world_from_object[:, :3, 3], axis=0).max()
        assert (moved > 1e-6) if o.moving else (moved < 1e-9), (o.category, o.profile, moved)
    walkers = [o for o in seq.objects if o.category == "Pedestrian" and o.moving]
    assert walkers, "the scene should hold a walking pedestrian"
    for o in walkers:
        rel = np.linalg.inv(o.world_from_object) @ o.world_from_part[:, o.part_names.index("leg_left")]
        assert np.ptp(rel[:, 0, 0]) > 1e-3  # the leg swings relative to the torso
    for o in (o for o in seq.objects if o.category == "Cyclist"):
        rel = np.linalg.inv(o.world_from_object) @ o.world_from_part[:, o.part_names.index("wheel_front")]
        assert np.ptp(rel[:, 0, 0]) > 1e-3  # wheels spin


def test_part_image_names_the_part_whose_motion_is_the_flow(seq):
    """Every object pixel names one of its object's parts, and that part's exact motion n → n+1 carries the
    pixel's surface point onto the exact flow; the frame's (part 0) motion does not for the limbs (so a wrong
    or shifted part index fails)."""
    assert seq.part is not None and seq.part.shape == seq.depth.shape
    np.testing.assert_array_equal(seq.part >= 0, seq.instance >= 0)
    by_track = {o.track_id: o for o in seq.objects}
    fx, fy, cx, cy = seq.K[0, 0], seq.K[1, 1], seq.K[0, 2], seq.K[1, 2]
    worst, limb_gap, n_limb = 0.0, 0.0, 0
    for n in range(F - 1):
        cam_next_from_world = np.linalg.inv(seq.world_from_cam[n + 1])
        for tid in np.unique(seq.instance[n][seq.instance[n] >= 0]):
            o = by_track[int(tid)]
            ii, jj = np.nonzero((seq.instance[n] == tid) & seq.flow_valid[n])
            parts = seq.part[n][ii, jj]
            assert parts.max() < len(o.part_names)
            z = seq.depth[n][ii, jj].astype(np.float64)
            X = np.stack([(jj + 0.5 - cx) / fx * z, (ii + 0.5 - cy) / fy * z, z, np.ones_like(z)], 1)
            Xw = X @ seq.world_from_cam[n].T

            def flow_by(part_of_pixel):
                M = o.world_from_part[n + 1][part_of_pixel] @ np.linalg.inv(o.world_from_part[n][part_of_pixel])
                P = np.einsum("ij,njk,nk->ni", cam_next_from_world, M, Xw)
                return np.stack([fx * P[:, 0] / P[:, 2] + cx - (jj + 0.5), fy * P[:, 1] / P[:, 2] + cy - (ii + 0.5)], 1)

            measured = seq.flow[n][ii, jj]
            worst = max(worst, float(np.abs(flow_by(parts) - measured).max(initial=0.0)))
            limbs = parts > 0
            if limbs.any():
                gap = np.abs(flow_by(np.zeros_like(parts)) - measured)[limbs].max()
                limb_gap, n_limb = max(limb_gap, float(gap)), n_limb + int(limbs.sum())
    assert worst < 2e-3, worst
    assert n_limb > 20 and limb_gap > 0.05, (n_limb, limb_gap)


def test_part_images_read_back(seq, written, tmp_path):
    from wamwarp.data.kitti import read_part_png

    for f in (0, F - 1):
        path = written / "parts" / "0000" / f"{f:06d}.png"
        png = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        assert png.dtype == np.uint8
        np.testing.assert_array_equal(png, np.where(seq.part[f] >= 0, seq.part[f], syn.PART_NONE))
        np.testing.assert_array_equal(read_part_png(path), seq.part[f])
    bad = tmp_path / "depth_not_parts.png"
    cv2.imwrite(str(bad), np.zeros((4, 4), np.uint16))
    with pytest.raises(ValueError, match="depth_not_parts.png"):
        read_part_png(bad)
    with pytest.raises(FileNotFoundError):
        read_part_png(tmp_path / "missing.png")


def test_depth_agrees_with_3d_boxes(seq):
    """Every pixel of an object's segment, unprojected with its depth, lies inside that object's 3D box."""
    K = seq.K
    j, i = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    checked = 0
    for f in range(F):
        X = np.stack([(j - K[0, 2]) / K[0, 0], (i - K[1, 2]) / K[1, 1], np.ones_like(j)], -1) * seq.depth[f, ..., None]
        for o in seq.objects:
            m = seq.instance[f] == o.track_id
            if m.sum() < 4:
                continue
            obj_from_cam = np.linalg.inv(o.world_from_object[f]) @ seq.world_from_cam[f]
            P = X[m] @ obj_from_cam[:3, :3].T + obj_from_cam[:3, 3]
            h, w, l = o.dims
            tol = 0.01   # metres; depth is float32 ray-traced, so this is geometry, not noise
            inside = (np.abs(P[:, 0]) <= l / 2 + tol) & (P[:, 1] <= tol) & (P[:, 1] >= -h - tol) & \
                     (np.abs(P[:, 2]) <= w / 2 + tol)
            assert inside.mean() == 1.0, (f, o.track_id, o.category, P[~inside][:3])
            checked += 1
    assert checked >= 5


def test_exact_flow_warps_next_frame_into_current(seq):
    """Backward-warping frame n+1 by the exact flow reproduces frame n on non-occluded pixels."""
    j, i = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    for n in range(F - 1):
        v = seq.flow_valid[n]
        assert v.mean() > 0.5
        warped = cv2.remap(seq.rgb[n + 1], j + seq.flow[n, ..., 0], i + seq.flow[n, ..., 1], cv2.INTER_LINEAR)
        err = np.abs(warped - seq.rgb[n]).mean(-1)[v].mean()
        assert err <= 0.02, (n, err)
        # the zero flow is much worse: the test has signal (textured scene, ego motion)
        assert np.abs(seq.rgb[n + 1] - seq.rgb[n]).mean(-1)[v].mean() > 2 * err
        # occluded / out-of-view pixels are the ones the warp cannot explain
        assert not v[seq.depth[n] == 0].any()


def test_labels_rows_parse_and_match_objects(seq):
    for f in range(F):
        for row in seq.labels_for(f):
            parts = row.split()
            # the projected 3D box encloses the 2D box of the visible segment (objects fully in front)
            cam = seq.camera(f)
            o = seq.object_by_track(int(parts[1]))
            h, w, l = o.dims
            corners = np.array([[x, y, z] for x in (-l / 2, l / 2) for y in (-h, 0.0) for z in (-w / 2, w / 2)])
            world = corners @ o.world_from_object[f, :3, :3].T + o.world_from_object[f, :3, 3]
            uv, z = cam.project(world)
            if (z > 0.1).all():
                x1, y1, x2, y2 = (float(v) for v in parts[6:10])
                assert uv[:, 0].min() <= x1 + 1 and uv[:, 1].min() <= y1 + 1
                assert uv[:, 0].max() >= x2 - 1 and uv[:, 1].max() >= y2 - 1
            assert len(parts) == 17 and int(parts[0]) == f
            o = seq.object_by_track(int(parts[1]))
            assert parts[2] == o.category
            np.testing.assert_allclose([float(x) for x in parts[10:13]], o.dims, atol=1e-6)
            loc = (np.linalg.inv(seq.world_from_cam[f]) @ o.world_from_object[f])[:3, 3]
            np.testing.assert_allclose([float(x) for x in parts[13:16]], loc, atol=1e-5)
    with pytest.raises(IndexError):
        seq.labels_for(F)


# ------------------------------------------------------------------------------------------------ on disk
def test_layout_reads_back_with_the_kitti_readers(seq, written):
    from wamwarp.data.kitti import KittiTracking, read_mots_png, read_pose_file, read_tracking_calib, \
        read_tracking_labels

    root = written
    calib = read_tracking_calib(root / "calib" / "0000.txt")
    np.testing.assert_allclose(calib.K2, seq.K, atol=1e-9)
    assert calib.baseline_23 == pytest.approx(0.54, abs=1e-9)
    np.testing.assert_allclose(read_pose_file(root / "poses" / "0000.txt"), seq.world_from_cam, atol=1e-7)
    labels = read_tracking_labels(root / "label_02" / "0000.txt")
    ts = KittiTracking(root).sequence("0000")
    assert ts.frame_count == F
    assert ts.pose_source.name == "0000.txt" and ts.pose_source.parent.name == "poses"
    n_checked = 0
    for f in range(F):
        png = read_mots_png(root / "instances" / "0000" / f"{f:06d}.png")
        rows = labels.at_frame(f)
        assert len(rows) == len(seq.labels_for(f))
        for k in range(len(rows)):
            tid = int(rows.track_id[k])
            seg = (png % 1000 == tid) & (png > 0)
            ys, xs = np.nonzero(seg)
            seg_box = (xs.min(), ys.min(), xs.max(), ys.max())
            assert _box_iou(tuple(rows.bbox[k]), seg_box) >= 0.9
            n_checked += 1
        # RLE masks equal the png masks
        masks = ts.mots.masks_at(f)   # {class·1000 + track id: mask}
        assert masks
        for obj_id, m in masks.items():
            np.testing.assert_array_equal(m, png == obj_id)
            cat = seq.object_by_track(obj_id % 1000).category
            assert obj_id // 1000 == syn.MOTS_CLASS_IDS[cat]
    assert n_checked >= 5
    # depth and flow pngs decode to the in-memory ground truth within their quantisation
    d16 = cv2.imread(str(root / "depth_gt" / "0000" / "000001.png"), cv2.IMREAD_UNCHANGED)
    assert d16.dtype == np.uint16
    ok = (seq.depth[1] > 0) & (seq.depth[1] < 255)
    assert np.abs(d16[ok] / 256.0 - seq.depth[1][ok]).max() <= 0.5 / 256 + 1e-6
    assert (d16[seq.depth[1] == 0] == 0).all()
    fl = cv2.imread(str(root / "flow_gt" / "0000" / "000000.png"), cv2.IMREAD_UNCHANGED)[..., ::-1]
    flow = (fl[..., :2].astype(np.float64) - 32768) / 64.0
    v = fl[..., 2] > 0
    np.testing.assert_array_equal(v, seq.flow_valid[0])
    assert np.abs(flow[v] - seq.flow[0][v]).max() <= 0.5 / 64 + 1e-5
    # ... and through the data layer's readers of the extra folders
    from wamwarp.data.kitti import read_depth_png, read_flow_png

    np.testing.assert_array_equal(read_depth_png(ts.depth_gt_path(1)), d16.astype(np.float32) / 256.0)
    rf, rv = read_flow_png(ts.flow_gt_path(0))
    np.testing.assert_array_equal(rv, seq.flow_valid[0])
    assert np.abs(rf[rv] - seq.flow[0][rv]).max() <= 0.5 / 64 + 1e-5
    img = cv2.imread(str(root / "image_02" / "0000" / "000002.png"))[..., ::-1]
    np.testing.assert_array_equal(img, np.round(seq.rgb[2] * 255).astype(np.uint8))
    # the data issue's `wamwarp inspect` reads the folder
    from wamwarp.cli import main

    assert main(["inspect", str(root)]) == 0


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_cli_same_seed_gives_byte_identical_files(tmp_path, capsys):
    from wamwarp.cli import main

    args = ["synth", "--frames", "3", "--size", "160x48", "--seed", "7", "--sequences", "2"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    assert main(args + ["--out", str(tmp_path / "b")]) == 0
    da, db = _tree_digest(tmp_path / "a"), _tree_digest(tmp_path / "b")
    assert da == db and len(da) > 20
    assert "training/label_02/0001.txt" in da and "training/calib/0000.txt" in da
    assert not any(".staging" in k for k in da)
    # a sequence depends on (seed, id), not on how the run was split
    assert main(args[:-2] + ["--sequences", "1", "--first-id", "1", "--out", str(tmp_path / "d")]) == 0
    dd = _tree_digest(tmp_path / "d")
    assert dd["training/image_02/0001/000002.png"] == da["training/image_02/0001/000002.png"]
    assert dd["training/label_02/0001.txt"] == da["training/label_02/0001.txt"]
    # the actor options reach SynthConfig: no pedestrians, no cyclists → no such label rows
    assert main(args[:-2] + ["--sequences", "1", "--pedestrians", "0", "--crossing-pedestrians", "0", "--cyclists",
                             "0", "--out", str(tmp_path / "e")]) == 0
    default = (tmp_path / "a" / "training" / "label_02" / "0000.txt").read_text()
    assert "Pedestrian" in default or "Cyclist" in default
    labels = (tmp_path / "e" / "training" / "label_02" / "0000.txt").read_text()
    assert "Pedestrian" not in labels and "Cyclist" not in labels and "Car" in labels
    # a different seed gives a different scene
    assert main(["synth", "--frames", "3", "--size", "160x48", "--seed", "8", "--out", str(tmp_path / "c")]) == 0
    assert _tree_digest(tmp_path / "c")["training/image_02/0000/000000.png"] != da["training/image_02/0000/000000.png"]


def test_cli_bad_input(tmp_path, capsys):
    from wamwarp.cli import main

    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "something.txt").write_text("x")
    assert main(["synth", "--out", str(tmp_path / "full"), "--frames", "2", "--size", "64x32"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path / "o"), "--frames", "0"]) == 2
    assert "--frames" in capsys.readouterr().err
    for size in ("0x10", "640", "axb", "100000x50"):
        assert main(["synth", "--out", str(tmp_path / "o"), "--size", size]) == 2
        assert "--size" in capsys.readouterr().err
    for flag in ("--pedestrians", "--crossing-pedestrians", "--vehicles"):
        assert main(["synth", "--out", str(tmp_path / "o"), flag, "-1"]) == 2
        assert flag in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_interrupted_write_leaves_no_complete_looking_sequence(seq, tmp_path, monkeypatch):
    from wamwarp.data.kitti import KittiTracking

    def boom(*a, **k):
        raise RuntimeError("simulated crash")

    monkeypatch.setattr(syn, "_calib_lines", boom)
    with pytest.raises(RuntimeError, match="simulated"):
        write_sequence(seq, tmp_path, 3)
    root = tmp_path / "training"
    assert not (root / "label_02" / "0003.txt").exists()
    assert not (root / "image_02" / "0003").exists()
    with pytest.raises(FileNotFoundError):
        KittiTracking(root)  # nothing but a hidden staging folder


@pytest.mark.parametrize("frames,size", [(1, (16, 16)), (2, (40, 24))])
def test_tiny_sequences(frames, size, tmp_path):
    s = generate_sequence(SynthConfig(frames=frames, width=size[0], height=size[1], seed=3))
    assert s.rgb.shape == (frames, size[1], size[0], 3)
    assert s.flow.shape == (frames - 1, size[1], size[0], 2)
    root = write_sequence(s, tmp_path, 12)
    assert len(list((root / "image_02" / "0012").iterdir())) == frames
    assert len(list((root / "flow_gt" / "0012").iterdir())) == frames - 1
    assert (root / "label_02" / "0012.txt").is_file()


def test_stereo_pair_matches_depth_and_baseline(seq):
    """The right image is the left one shifted by the disparity fx·0.54/z (camera 3 is 0.54 m to the right)."""
    j, i = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    d = seq.depth[0]
    ok = (d > 2.0) & (seq.instance[0] == -1)
    disp = np.where(d > 0, seq.K[0, 0] * seq.baseline_m / np.maximum(d, 1e-3), 0).astype(np.float32)
    errs = {}
    for sign in (1.0, -1.0):
        warped = cv2.remap(seq.rgb_right[0], j - sign * disp, i, cv2.INTER_LINEAR, borderValue=(-1, -1, -1))
        e = np.abs(warped - seq.rgb[0]).mean(-1)
        errs[sign] = float(np.median(e[ok & (warped[..., 0] >= 0)]))
    assert errs[1.0] < 0.02 and errs[-1.0] > 2 * errs[1.0], errs
    cam3 = seq.camera(0, right=True)
    np.testing.assert_allclose(cam3.center, [0.54, 0, 0], atol=1e-9)
    cam2 = seq.camera(1)
    np.testing.assert_allclose(cam2.world_from_cam, seq.world_from_cam[1])


def test_threaded_right_view_gives_the_same_images():
    cfgs = [SynthConfig(frames=3, width=96, height=32, seed=5, render_threads=t) for t in (1, 2)]
    a, b = (generate_sequence(c) for c in cfgs)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.rgb_right, b.rgb_right)
    np.testing.assert_array_equal(a.depth, b.depth)


# ------------------------------------------------------------------------------------------------ gait
def _rel_angle(T_parent, T_child):
    """rot_y angle of a child part relative to its parent (both object_from_part [4, 4])."""
    R = (np.linalg.inv(T_parent) @ T_child)[:3, :3]
    return float(np.arctan2(R[0, 2], R[0, 0]))


def test_walk_pose_shows_the_gait_phase():
    """The swinging leg (thigh moving forward) is the bent one: phases φ and π − φ, which straight legs show
    alike (same sin φ), differ in the knee — one pose tells where the limbs go next."""
    from wamwarp.data import _synth_scene as sc

    names, _, joints = sc.pedestrian_parts((1.75, 0.6, 0.8), np.random.default_rng(0))
    s = np.linspace(0.0, sc.STRIDE_M, 61)
    P = sc.gait_poses(s, names, joints, "Pedestrian")
    thigh = np.array([_rel_angle(np.eye(4), P[f, names.index("leg_left")]) for f in range(len(s))])
    knee = np.array([_rel_angle(P[f, names.index("leg_left")], P[f, names.index("shin_left")]) for f in range(len(s))])
    forward = np.gradient(thigh) < -1e-3            # rot_y angle decreasing: the foot moves forward
    backward = np.gradient(thigh) > 1e-3
    assert forward.sum() > 15 and backward.sum() > 15
    assert knee[forward].max() > 0.6 and knee[backward].max() < 0.1
    # φ and π − φ: same thigh angle, different knee
    f1, f2 = 5, 25                                   # φ = π/6 and 5π/6
    assert abs(thigh[f1] - thigh[f2]) < 1e-9 and abs(knee[f1] - knee[f2]) > 0.3
    # the knee hangs from the thigh's end
    seg = 0.25 * 1.75
    knee_pos = P[:, names.index("leg_left")] @ np.array([0, 0, -seg, 1.0])
    np.testing.assert_allclose(P[:, names.index("shin_left"), :, 3], knee_pos, atol=1e-12)


def test_cyclist_feet_ride_the_pedals():
    """Two-link legs: each foot is on the pedal circle at its crank angle (left and right half a turn apart)."""
    from wamwarp.data import _synth_scene as sc

    names, _, joints = sc.cyclist_parts((1.75, 0.6, 1.8), np.random.default_rng(0))
    s = np.linspace(0.0, 3.0, 31)
    P = sc.gait_poses(s, names, joints, "Cyclist")
    for side, off in (("left", 0.0), ("right", np.pi)):
        foot = P[:, names.index(f"shin_{side}")] @ np.array([0, 0, -sc.CYCLIST_SEGMENT, 1.0])
        crank = s / sc.WHEEL_R / sc.GEAR + off
        pedal = sc.CYCLIST_CRANK + sc.CRANK_M * np.stack([-np.sin(crank), -np.cos(crank)], 1)
        np.testing.assert_allclose(foot[:, [0, 2]], pedal, atol=1e-9)
