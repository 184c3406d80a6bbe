"""KITTI readers and ``wamwarp inspect``: real files (skipped without ../shared/data), synthetic folders and
malformed copies."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from wamwarp.data import kitti
from wamwarp.data._mots import rle_counts
from wamwarp.data.inspect import inspect_folder

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
TRACKING = DATA / "kitti_tracking" / "training"
RAW = DATA / "kitti_raw"


def need_data():
    if not TRACKING.is_dir() or not RAW.is_dir():
        pytest.skip(f"real KITTI files not found: {DATA} (../shared/data beside the checkout)")


CALIB_TEXT = """P0: 700 0 600 0 0 700 180 0 0 0 1 0
P1: 700 0 600 -378 0 700 180 0 0 0 1 0
P2: 700 0 600 42 0 700 180 0.2 0 0 1 0.003
P3: 700 0 600 -336 0 700 180 2.2 0 0 1 0.003
R_rect 1 0 0 0 1 0 0 0 1
Tr_velo_cam 0 -1 0 0 0 0 -1 -0.08 1 0 0 -0.27
Tr_imu_velo 1 0 0 -0.8 0 1 0 0.3 0 0 1 -0.8
"""


def _brute_force_decode(rle: str, h: int, w: int) -> np.ndarray:
    """Reference COCO RLE decoder: one character at a time, then one pixel at a time."""
    counts, p = [], 0
    while p < len(rle):
        x, k, more = 0, 0, True
        while more:
            c = ord(rle[p]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    flat = []
    val = 0
    for c in counts:
        flat.extend([val] * c)
        val = 1 - val
    return np.array(flat, dtype=bool).reshape(w, h).T


def _write_sequence(root: Path, sid="0000", frames=4, size=(40, 24), labels=True, poses=True, mots=True):
    """A tiny KITTI tracking layout (images, calib, labels, poses, MOTS) under root/training."""
    tr = root / "training"
    W, H = size
    (tr / "calib").mkdir(parents=True, exist_ok=True)
    (tr / "calib" / f"{sid}.txt").write_text(CALIB_TEXT)
    img_dir = tr / "image_02" / sid
    img_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for f in range(frames):
        cv2.imwrite(str(img_dir / f"{f:06d}.png"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
    if poses:
        (tr / "poses").mkdir(exist_ok=True)
        lines = [" ".join(f"{v:.6f}" for v in np.hstack([np.eye(3), [[0], [0], [0.5 * f]]]).ravel())
                 for f in range(frames)]
        (tr / "poses" / f"{sid}.txt").write_text("\n".join(lines) + "\n")
    if labels:
        (tr / "label_02").mkdir(exist_ok=True)
        rows = []
        for f in range(frames):
            rows.append(f"{f} 0 Car 0 0 -1.57 5 5 20 15 1.5 1.6 3.9 1.0 1.6 {10 + f} -1.57")
            rows.append(f"{f} 1 Pedestrian 0 1 0.1 22 4 26 16 1.7 0.6 0.8 -2.0 1.7 12 0.2")
            rows.append(f"{f} -1 DontCare -1 -1 -10 30 2 38 9 -1000 -1000 -1000 -10 -1 -1 -1")
        (tr / "label_02" / f"{sid}.txt").write_text("\n".join(rows) + "\n")
    if mots:
        (tr / "instances_txt").mkdir(exist_ok=True)
        rows = []
        for f in range(frames):
            m = np.zeros((H, W), bool)
            m[5:15, 5:20] = True
            rows.append(f"{f} 1000 1 {H} {W} {kitti.encode_rle(m)}")
            ign = np.zeros((H, W), bool)
            ign[0:3, 30:38] = True
            rows.append(f"{f} 10000 10 {H} {W} {kitti.encode_rle(ign)}")
        (tr / "instances_txt" / f"{sid}.txt").write_text("\n".join(rows) + "\n")
    return tr


# ============================================================================ real files
def test_real_tracking_all_sequences_read():
    need_data()
    ds = kitti.KittiTracking(TRACKING.parent)
    assert ds.sequence_ids() == [f"{i:04d}" for i in range(16)]
    for seq in ds:
        lab, cal, poses, mots = seq.labels, seq.calib, seq.poses, seq.mots
        assert len(lab) > 0 and lab.bbox.shape == (len(lab), 4) and lab.dims.shape == (len(lab), 3)
        assert np.isnan(lab.score).all()
        assert set(lab.cls) <= set(kitti.KITTI_CLASSES) | {"Person"}
        assert (lab.track_id[lab.is_dontcare] == -1).all()
        assert cal.P2.shape == (3, 4) and cal.R_rect.shape == (3, 3) and cal.Tr_velo_cam.shape == (3, 4)
        assert poses.shape == (seq.frame_count, 4, 4)
        np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-6)
        assert lab.frame.max() < seq.frame_count and mots.frame.max() < seq.frame_count
        assert len(mots) > 0
    s = ds.sequence("0001")
    assert s.image_frames(2) == [10, 15, 20]
    img = s.image(10)
    assert img.shape == (375, 1242, 3) and img.dtype == np.float32 and 0 <= img.min() and img.max() <= 1
    # calib values from the file (object-benchmark spelling R0_rect / Tr_velo_to_cam)
    assert s.calib.P2[0, 0] == pytest.approx(721.5377) and s.calib.K2[1, 2] == pytest.approx(172.854)
    assert s.calib.baseline_23 == pytest.approx(0.5327, abs=1e-3)
    # camera 2 sits t = K⁻¹·P2[:, 3] from rectified camera 0: ≈ 6 cm to the left of it
    assert s.calib.cam2_from_rect()[0, 3] == pytest.approx((44.85728 - 609.5593 * 2.745884e-03) / 721.5377)
    assert s.calib.cam2_from_rect()[2, 3] == pytest.approx(2.745884e-03)


def test_real_mots_rle_against_brute_force():
    need_data()
    mots = kitti.read_mots_txt(TRACKING / "instances_txt" / "0001.txt")
    mots.validate()
    rows = np.linspace(0, len(mots) - 1, 12).astype(int)
    for r in rows:
        m = mots.mask(r)
        ref = _brute_force_decode(mots.rle[r], int(mots.height[r]), int(mots.width[r]))
        assert m.shape == (375, 1242)
        np.testing.assert_array_equal(m, ref)
        assert kitti.encode_rle(m) == mots.rle[r]  # the encoder reproduces the file's string


def test_rle_roundtrip_random_masks():
    rng = np.random.default_rng(1)
    for h, w, p in [(7, 5, 0.5), (30, 41, 0.05), (64, 64, 0.95), (1, 1, 1.0), (3, 4, 0.0)]:
        m = rng.random((h, w)) < p
        m = cv2.dilate(m.astype(np.uint8), np.ones((2, 2), np.uint8)).astype(bool) if h > 5 else m
        s = kitti.encode_rle(m)
        np.testing.assert_array_equal(kitti.decode_rle(s, h, w), m)
        np.testing.assert_array_equal(_brute_force_decode(s, h, w), m)
    big = np.zeros((375, 1242), bool)
    big[100:300, 50:1200] = True  # runs longer than 2^15 need 4+ groups, differences go negative
    s = kitti.encode_rle(big)
    np.testing.assert_array_equal(kitti.decode_rle(s, 375, 1242), big)
    np.testing.assert_array_equal(_brute_force_decode(s, 375, 1242), big)


def test_real_raw_drive():
    need_data()
    raw = kitti.KittiRaw(RAW)
    assert raw.drive_ids() == ["2011_09_26_drive_sfnd_sync"]
    d = raw.drive("2011_09_26_drive_sfnd_sync")
    assert d.frame_count == 48 and d.poses is None and d.oxts is None and d.labels is None
    scan = d.velodyne(0)
    assert scan.dtype == np.float32 and scan.shape[1] == 4 and len(scan) > 100_000
    c = d.calib
    assert c.P2[0, 3] == pytest.approx(44.85728) and c.imu_to_velo[0, 3] == pytest.approx(-0.8086759)
    # the raw calibration of the same day equals the tracking calib of 0001 (same rig)
    t = kitti.read_tracking_calib(TRACKING / "calib" / "0001.txt")
    np.testing.assert_allclose(c.velo_to_rect, t.velo_to_rect, atol=1e-6)
    assert kitti.KittiRaw(RAW / "2011_09_26" / "2011_09_26_drive_sfnd_sync").drive_ids() == [d.did]


def test_real_inspect(tmp_path):
    need_data()
    from wamwarp.cli import main

    js = tmp_path / "inspect.json"
    assert main(["inspect", str(TRACKING.parent), "--json", str(js)]) == 0
    rep = json.loads(js.read_text())
    assert rep["kind"] == "kitti_tracking" and len(rep["sequences"]) == 16
    s = rep["sequences"]["0001"]
    assert set(s) == {"frames", "images", "labels", "tracks", "mots_masks", "poses", "velodyne", "calib",
                      "complete", "problems"}
    assert s["complete"] is True and s["problems"] == []
    assert s["frames"] == 447 and s["poses"] == 447 and s["images"] == 3 and s["calib"] is True
    lab = kitti.read_tracking_labels(TRACKING / "label_02" / "0001.txt")
    assert s["labels"] == int((~lab.is_dontcare).sum())
    assert s["tracks"]["Car"] == np.unique(lab.track_id[lab.cls == "Car"]).size
    mots = kitti.read_mots_txt(TRACKING / "instances_txt" / "0001.txt")
    assert s["mots_masks"] == int((mots.class_id != 10).sum())
    raw = inspect_folder(RAW)
    assert raw == {"kind": "kitti_raw", "sequences": {"2011_09_26_drive_sfnd_sync": {
        "frames": 48, "images": 48, "labels": 0, "tracks": {}, "mots_masks": 0, "poses": 0, "velodyne": 48,
        "calib": True, "complete": True, "problems": []}}}


# ============================================================================ synthetic folders
def test_synthetic_layout_and_inspect(tmp_path):
    tr = _write_sequence(tmp_path, frames=4)
    ds = kitti.KittiTracking(tmp_path)
    assert ds.root == tr and ds.sequence_ids() == ["0000"]
    s = ds.sequence(0)
    assert s.frame_count == 4 and s.pose_source.parent.name == "poses"
    np.testing.assert_allclose(s.poses[3][:3, 3], [0, 0, 1.5])
    assert len(s.labels) == 12 and len(s.labels.without_dontcare()) == 8
    m = s.mots.masks_at(2)
    assert list(m) == [1000] and m[1000].sum() == 150
    rep = inspect_folder(tmp_path)
    assert rep == {"kind": "kitti_tracking", "sequences": {"0000": {
        "frames": 4, "images": 4, "labels": 8, "tracks": {"Car": 1, "Pedestrian": 1}, "mots_masks": 4,
        "poses": 4, "velodyne": 0, "calib": True, "complete": True, "problems": []}}}
    # centres and corners: the bottom centre raised by h/2, 8 corners around it
    lab = s.labels.at_frame(0).without_dontcare()
    np.testing.assert_allclose(lab.centers()[0], [1.0, 1.6 - 0.75, 10])
    np.testing.assert_allclose(lab.corners()[0].mean(0), lab.centers()[0], atol=1e-9)


def test_calib_spellings_and_helpers(tmp_path):
    p1 = tmp_path / "a.txt"
    p1.write_text(CALIB_TEXT)
    p2 = tmp_path / "b.txt"
    p2.write_text(CALIB_TEXT.replace("R_rect ", "R0_rect: ").replace("Tr_velo_cam ", "Tr_velo_to_cam: ")
                  .replace("Tr_imu_velo ", "Tr_imu_to_velo: "))
    a, b = kitti.read_tracking_calib(p1), kitti.read_tracking_calib(p2)
    for k in ("P0", "P1", "P2", "P3", "R_rect", "Tr_velo_cam", "Tr_imu_velo"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert a.K2[0, 0] == 700 and a.velo_to_rect.shape == (4, 4)
    # velo x forward → camera z forward
    np.testing.assert_allclose((a.velo_to_rect @ [10, 0, 0, 1])[:3], [0, -0.08, 9.73])
    np.testing.assert_allclose(a.cam2_from_rect()[:3, 3], [(42 - 600 * 0.003) / 700, (0.2 - 180 * 0.003) / 700, 0.003],
                               atol=1e-12)
    np.testing.assert_allclose(a.P2 @ [1, 2, 10, 1], a.K2 @ (a.cam2_from_rect() @ [1, 2, 10, 1])[:3])


def test_oxts_to_poses_straight_drive(tmp_path):
    # 5 packets driving 1 m/frame due east at the equator-ish latitude 49°: devkit mercator → x metres
    lat0, r = 49.0, 6378137.0
    scale = np.cos(np.radians(lat0))
    rows = []
    for f in range(5):
        lon = np.degrees(f / (scale * r))
        rows.append([lat0, 8.0 + lon, 110.0, 0, 0, 0] + [0] * 24)
    p = tmp_path / "oxts.txt"
    p.write_text("\n".join(" ".join(f"{v:.12f}" for v in row) for row in rows) + "\n")
    ox = kitti.read_oxts(p)
    P = kitti.oxts_to_poses(ox, np.eye(4))
    np.testing.assert_allclose(P[:, 0, 3], np.arange(5), atol=2e-3)
    np.testing.assert_allclose(P[:, 1:3, 3], 0, atol=1e-6)
    # with an IMU→camera rotation (x forward → z forward), the camera moves along its +z
    C = np.eye(4)
    C[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    Pc = kitti.oxts_to_poses(ox, C)
    np.testing.assert_allclose(Pc[:, 2, 3], np.arange(5), atol=2e-3)


# ============================================================================ malformed copies
def test_bad_labels(tmp_path):
    p = tmp_path / "l.txt"
    p.write_text("0 1 Car 0 0 0 1 2 3 4 1 1 1 0 0 5 0\n0 1 Car 0 0 0 1 2 3\n")
    with pytest.raises(ValueError, match=r"l\.txt:2: expected 17 or 18 fields"):
        kitti.read_tracking_labels(p)
    p.write_text("0 1 Car 0 0 0 1 2 3 4 1 1 1 0 zero 5 0\n")
    with pytest.raises(ValueError, match=r"l\.txt:1: .*'zero' is not a number"):
        kitti.read_tracking_labels(p)
    p.write_text("x 1 Car 0 0 0 1 2 3 4 1 1 1 0 0 5 0\n")
    with pytest.raises(ValueError, match=r"l\.txt:1: frame: 'x' is not an integer"):
        kitti.read_tracking_labels(p)
    with pytest.raises(FileNotFoundError, match="missing.txt"):
        kitti.read_tracking_labels(tmp_path / "missing.txt")
    p.write_text("0 1 Car 0 0 0 1 2 3 4 1 1 1 0 0 5 0 0.75\n\n")
    lab = kitti.read_tracking_labels(p)
    assert len(lab) == 1 and lab.score[0] == 0.75


def test_bad_calib(tmp_path):
    p = tmp_path / "c.txt"
    p.write_text("\n".join(l for l in CALIB_TEXT.splitlines() if not l.startswith("P2")))
    with pytest.raises(ValueError, match=r"c\.txt: calibration has no P2"):
        kitti.read_tracking_calib(p)
    p.write_text(CALIB_TEXT.replace("R_rect 1 0 0 0 1 0 0 0 1", "R_rect 1 0 0 0 1 0 0 0"))
    with pytest.raises(ValueError, match=r"c\.txt:5: R_rect: expected 9 numbers, got 8"):
        kitti.read_tracking_calib(p)
    p.write_text(CALIB_TEXT.replace("P3: 700", "P3: abc"))
    with pytest.raises(ValueError, match=r"c\.txt:4: P3: 'abc' is not a number"):
        kitti.read_tracking_calib(p)


def test_bad_poses(tmp_path):
    p = tmp_path / "p.txt"
    p.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"p\.txt:2: expected 12 numbers"):
        kitti.read_pose_file(p)
    p.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n2 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(ValueError, match=r"p\.txt:2: pose rotation is not a rotation"):
        kitti.read_pose_file(p)
    p.write_text("1 0 0 0 0 1 0 0 0 0 1 nan\n")
    with pytest.raises(ValueError, match=r"p\.txt:1: pose holds NaN"):
        kitti.read_pose_file(p)
    p.write_text("")
    with pytest.raises(ValueError, match="empty"):
        kitti.read_pose_file(p)
    # normalisation: a file not starting at the identity is re-expressed in the first camera's frame
    p.write_text("1 0 0 5 0 1 0 0 0 0 1 2\n1 0 0 5 0 1 0 0 0 0 1 3\n")
    P = kitti.read_pose_file(p)
    np.testing.assert_allclose(P[0], np.eye(4))
    np.testing.assert_allclose(P[1][:3, 3], [0, 0, 1])


def test_bad_mots(tmp_path):
    p = tmp_path / "m.txt"
    good = kitti.encode_rle(np.ones((4, 5), bool))
    p.write_text(f"0 1000 1 4 5 {good}\n0 1001 1 4 6 {good}\n")
    m = kitti.read_mots_txt(p)
    m.mask(0)
    with pytest.raises(ValueError, match=r"m\.txt:2: RLE covers 20 pixels but the mask is 4×6"):
        m.mask(1)
    with pytest.raises(ValueError, match=r"m\.txt:2: RLE covers 20 pixels"):
        m.validate()
    with pytest.raises(ValueError, match=r"m\.txt:1: RLE size 4×5 disagrees with the image size 375×1242"):
        m.check_size(375, 1242)
    p.write_text(f"0 1000 1 4 {good}\n")
    with pytest.raises(ValueError, match=r"m\.txt:1: expected 6 fields"):
        kitti.read_mots_txt(p)
    p.write_text("0 1000 1 4 5 ~~~\n")
    with pytest.raises(ValueError, match=r"m\.txt:1: RLE string holds characters outside"):
        kitti.read_mots_txt(p).mask(0)


def test_frame_count_disagreement(tmp_path):
    tr = _write_sequence(tmp_path, frames=4)
    # a label beyond the pose file
    with open(tr / "label_02" / "0000.txt", "a") as fh:
        fh.write("7 0 Car 0 0 -1.57 5 5 20 15 1.5 1.6 3.9 1.0 1.6 10 -1.57\n")
    with pytest.raises(ValueError, match=r"label_02/0000\.txt references frame 7 but .*poses/0000\.txt holds only 4"):
        kitti.KittiTracking(tmp_path).sequence("0000").frame_count
    # a complete image folder with fewer frames than poses
    tr = _write_sequence(tmp_path / "b", frames=4)
    (tr / "image_02" / "0000" / "000003.png").unlink()
    with pytest.raises(ValueError, match=r"image_02/0000 holds 3 frames but .*poses/0000\.txt holds 4"):
        kitti.KittiTracking(tmp_path / "b").sequence("0000").frame_count
    # the raw drive: image and scan counts must agree
    need_data()
    drive = tmp_path / "raw" / "2011_09_26"
    shutil.copytree(RAW / "2011_09_26", drive, ignore=shutil.ignore_patterns("00000000[1-4]*"))
    (drive / "2011_09_26_drive_sfnd_sync" / "velodyne_points" / "data" / "0000000005.bin").unlink()
    d = kitti.KittiRaw(drive).drive("2011_09_26_drive_sfnd_sync")
    with pytest.raises(ValueError, match="frame counts disagree"):
        d.frame_count


def test_bad_inputs_misc(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a KITTI tracking folder"):
        kitti.KittiTracking(tmp_path)
    with pytest.raises(FileNotFoundError, match="neither a KITTI tracking folder"):
        inspect_folder(tmp_path)
    tr = _write_sequence(tmp_path, frames=2)
    with pytest.raises(KeyError, match="no sequence '0042'"):
        kitti.KittiTracking(tmp_path).sequence("0042")
    b = tmp_path / "scan.bin"
    b.write_bytes(np.zeros(7, np.float32).tobytes())
    with pytest.raises(ValueError, match="not a multiple of 16"):
        kitti.read_velodyne(b)
    bad_png = tr / "image_02" / "0000" / "000000.png"
    bad_png.write_bytes(b"not a png")
    with pytest.raises(ValueError, match="cannot decode image"):
        kitti.KittiTracking(tmp_path).sequence("0000").image(0)
    o = tmp_path / "o.txt"
    o.write_text("1 2 3\n")
    with pytest.raises(ValueError, match=r"o\.txt:1: expected 30 oxts fields"):
        kitti.read_oxts(o)
    assert rle_counts("").size == 0


def test_exact_depth_and_flow_pngs(tmp_path):
    """The synthetic generator's depth_gt/ (uint16 m × 256) and flow_gt/ (KITTI flow png) folders."""
    from wamwarp.perception.depth import ExactDepth
    from wamwarp.perception.flow import ExactFlow

    tr = _write_sequence(tmp_path, frames=2, size=(40, 24))
    rng = np.random.default_rng(3)
    depth = rng.uniform(1, 80, (24, 40)).astype(np.float32)
    depth[0, 0] = 0
    (tr / "depth_gt" / "0000").mkdir(parents=True)
    cv2.imwrite(str(tr / "depth_gt" / "0000" / "000000.png"), np.round(depth * 256).astype(np.uint16))
    flow = rng.uniform(-30, 30, (24, 40, 2))
    valid = rng.random((24, 40)) > 0.2
    enc = np.clip(flow * 64 + 32768, 0, 65535)
    png = np.stack([valid.astype(np.uint16), np.round(enc[..., 1]).astype(np.uint16),
                    np.round(enc[..., 0]).astype(np.uint16)], -1)
    (tr / "flow_gt" / "0000").mkdir(parents=True)
    cv2.imwrite(str(tr / "flow_gt" / "0000" / "000000.png"), png)
    seq = kitti.KittiTracking(tmp_path).sequence("0000")
    dm = ExactDepth(seq).depth(0)
    np.testing.assert_allclose(dm.depth, depth, atol=1 / 512)
    assert dm.provider == "depth_gt" and not dm.valid[0, 0] and dm.valid.sum() == 24 * 40 - 1
    ff = ExactFlow(seq).flow(0, 1)
    np.testing.assert_allclose(ff.flow, flow, atol=1 / 128)
    np.testing.assert_array_equal(ff.valid, valid)
    with pytest.raises(FileNotFoundError, match="no exact depth for frame 1"):
        ExactDepth(seq).depth(1)
    with pytest.raises(ValueError, match="consecutive"):
        ExactFlow(seq).flow(0, 2)
    with pytest.raises(ValueError, match="uint16 depth png"):
        kitti.read_depth_png(tr / "image_02" / "0000" / "000000.png")


def test_mots_png_folder_and_timestamps(tmp_path):
    from wamwarp.data._kitti_raw import read_timestamps

    tr = _write_sequence(tmp_path, frames=2, mots=False)
    d = tr / "instances" / "0000"
    d.mkdir(parents=True)
    ids = np.zeros((24, 40), np.uint16)
    ids[2:10, 3:9] = 1005
    ids[12:20, 20:30] = 2007
    ids[0:2, 0:40] = 10000
    for f in range(2):
        cv2.imwrite(str(d / f"{f:06d}.png"), ids)
    m = kitti.KittiTracking(tmp_path).sequence("0000").mots
    assert len(m) == 6 and sorted(m.track_id[m.frame == 1].tolist()) == [0, 5, 7]
    got = m.masks_at(1)
    np.testing.assert_array_equal(got[1005], ids == 1005)
    np.testing.assert_array_equal(got[2007], ids == 2007)
    assert 10000 in m.masks_at(1, include_ignore=True) and 10000 not in got
    np.testing.assert_array_equal(kitti.read_mots_png(d / "000000.png"), ids.astype(np.int64))
    assert inspect_folder(tmp_path)["sequences"]["0000"]["mots_masks"] == 4
    ts = tmp_path / "timestamps.txt"
    ts.write_text("2011-09-26 13:02:25.964389445\n2011-09-26 13:02:26.068036083\n2011-09-26 13:02:26.171677480\n")
    np.testing.assert_allclose(read_timestamps(ts), [0, 0.103646638, 0.207288035], atol=1e-6)
    ts.write_text("2011-09-26 13:02:25.9\nyesterday\n")
    with pytest.raises(ValueError, match=r"timestamps\.txt:2: 'yesterday'"):
        read_timestamps(ts)


def test_raw_oxts_folder_poses(tmp_path):
    """A raw drive with oxts/data: poses by the devkit, moved to camera 2 with the date's calibration."""
    need_data()
    date = tmp_path / "2011_09_26"
    drive = date / "2011_09_26_drive_0001_sync"
    (drive / "oxts" / "data").mkdir(parents=True)
    for f in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        shutil.copy(RAW / "2011_09_26" / f, date / f)
    lat0, r = 49.0, 6378137.0
    scale = np.cos(np.radians(lat0))
    for f in range(3):  # heading north-east (yaw 45°), 1 m per frame along the heading
        e, n = f * np.cos(np.pi / 4), f * np.sin(np.pi / 4)
        lon = 8.0 + np.degrees(e / (scale * r))
        lat = np.degrees(2 * np.arctan(np.exp((n + scale * r * np.log(np.tan(np.radians(90 + lat0) / 2))) / (scale * r)))) - 90
        row = [lat, lon, 110.0, 0, 0, np.pi / 4] + [0] * 24
        (drive / "oxts" / "data" / f"{f:010d}.txt").write_text(" ".join(f"{v:.12f}" for v in row) + "\n")
    d = kitti.KittiRaw(date).drive("2011_09_26_drive_0001_sync")
    assert d.frame_count == 3
    P = d.poses
    np.testing.assert_allclose(P[0], np.eye(4), atol=1e-9)
    # the IMU drives along its own x axis: the camera (z forward) moves ≈ 1 m/frame along its +z
    steps = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    np.testing.assert_allclose(steps, 1.0, atol=5e-3)
    assert P[2, 2, 3] == pytest.approx(2.0, abs=0.03)
