"""Damaged-input harness (issue 15): copies of real files, damaged one way each, in tmp folders.

Every case must end in one of two outcome classes:

* ``refused`` — a clear error: one line, naming the file (and line where there is one) or the argument; through
  the CLI: exit status 2 (1 for ``inspect`` findings), no traceback;
* ``correct`` — the input is valid (an intact copy, or a damage that does not matter) and the output is right.

Nothing under ``../shared`` is modified: each case copies what it damages into ``tmp_path``.  Run as a script
(``python tests/test_bad_input.py``) to print the counts by outcome class.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from wamwarp.errors import UsageError

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
TRACKING = DATA / "kitti_tracking" / "training"
RAW_DATE = DATA / "kitti_raw" / "2011_09_26"
SCAN = RAW_DATE / "2011_09_26_drive_sfnd_sync" / "velodyne_points" / "data" / "0000000000.bin"

CASES: list[tuple[str, str, object]] = []   # (id, outcome class, fn(tmp_path))


def case(outcome: str, *ids: str):
    """Register ``fn(tmp_path, arg)`` once per id (``id`` or ``id=arg``)."""
    def wrap(fn):
        for cid in ids:
            arg = cid.split("=", 1)[1] if "=" in cid else None
            CASES.append((cid, outcome, (lambda tmp, *, _fn=fn, _a=arg: _fn(tmp, _a))))
        return fn
    return wrap


def refused(fn, *must_name: str, exc=(ValueError, FileNotFoundError, UsageError)) -> str:
    """``fn()`` must raise a one-line error whose text names each of ``must_name``."""
    with pytest.raises(exc) as info:
        fn()
    msg = str(info.value)
    assert "\n" not in msg.strip(), f"not one line: {msg!r}"
    for name in must_name:
        assert str(name) in msg, f"{name!r} not named in {msg!r}"
    return msg


def copy_of(src: Path, tmp: Path, name: str | None = None) -> Path:
    if not src.is_file():
        pytest.skip(f"real file not found: {src} (../shared/data beside the checkout)")
    dst = tmp / (name or src.name)
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)
    return dst


def edit_line(path: Path, lineno: int, fn) -> None:
    lines = path.read_text().splitlines()
    lines[lineno - 1] = fn(lines[lineno - 1])
    path.write_text("\n".join(lines) + "\n")


def set_field(path: Path, lineno: int, index: int, value: str) -> None:
    def f(line):
        tok = line.split()
        tok[index] = value
        return " ".join(tok)
    edit_line(path, lineno, f)


def set_key(path: Path, key: str, values) -> int:
    """Replace the numbers of calib line ``key`` (``key:`` or ``key``); returns its line number."""
    lines = path.read_text().splitlines()
    for no, line in enumerate(lines, 1):
        if line.split() and line.split()[0].rstrip(":") == key:
            head = line.split()[0]
            lines[no - 1] = head + " " + " ".join(f"{v:.9e}" for v in np.ravel(values))
            path.write_text("\n".join(lines) + "\n")
            return no
    raise AssertionError(f"{key} not in {path}")


def numbers(path: Path, key: str) -> np.ndarray:
    for line in path.read_text().splitlines():
        if line.split() and line.split()[0].rstrip(":") == key:
            return np.array([float(t) for t in line.split(":", 1)[-1].split()[(0 if ":" in line else 1):]])
    raise AssertionError(key)


# ============================================================================================ labels
@case("refused", "label=frame:inf", "label=frame:1e20", "label=frame:nan", "label=frame:1.5", "label=frame:-3",
      "label=track:nan", "label=track:inf", "label=track:1e20", "label=track:-7")
def _label_int_field(tmp, arg):
    from wamwarp.data.kitti import read_tracking_labels

    field, value = arg.split(":")
    p = copy_of(TRACKING / "label_02" / "0000.txt", tmp)
    set_field(p, 5, 0 if field == "frame" else 1, value)
    refused(lambda: read_tracking_labels(p), f"{p}:5")


@case("refused", "label-float=nan", "label-float=inf", "label-fields=16")
def _label_float_field(tmp, arg):
    from wamwarp.data.kitti import read_tracking_labels

    p = copy_of(TRACKING / "label_02" / "0000.txt", tmp)
    if arg == "16":
        edit_line(p, 3, lambda line: " ".join(line.split()[:16]))
        refused(lambda: read_tracking_labels(p), f"{p}:3")
    else:
        set_field(p, 3, 14, arg)
        refused(lambda: read_tracking_labels(p), str(p))


@case("correct", "label-intact")
def _label_intact(tmp, _):
    from wamwarp.data.kitti import read_tracking_labels

    p = copy_of(TRACKING / "label_02" / "0000.txt", tmp)
    lab = read_tracking_labels(p)
    first = p.read_text().split("\n", 1)[0].split()
    assert len(lab) == sum(1 for line in p.read_text().splitlines() if line.strip())
    assert lab.frame[0] == int(first[0]) and lab.track_id[0] == int(first[1]) and lab.cls[0] == first[2]


# ============================================================================================ tracking calib
def _calib_copy(tmp):
    return copy_of(TRACKING / "calib" / "0000.txt", tmp)


@case("refused", "calib=P2-fx-1e-9", "calib=P2-skew", "calib=P2-bottom-zero", "calib=P2-singular",
      "calib=R0-5I", "calib=R0-reflection", "calib=velo-scaled", "calib=imu-nan", "calib=P2-missing")
def _calib_bad(tmp, arg):
    from wamwarp.data.kitti import read_tracking_calib

    p = _calib_copy(tmp)
    P2 = numbers(p, "P2").reshape(3, 4)
    if arg == "P2-fx-1e-9":
        P2[0, 0] = 1e-9
    elif arg == "P2-skew":
        P2[0, 1] = 3.0
    elif arg == "P2-bottom-zero":
        P2[2] = 0
    elif arg == "P2-singular":
        P2[:, :3] = [[700, 0, 600], [700, 0, 600], [0, 0, 1]]
    if arg.startswith("P2-") and arg != "P2-missing":
        no = set_key(p, "P2", P2)
    elif arg == "R0-5I":
        no = set_key(p, "R0_rect", 5 * np.eye(3))
    elif arg == "R0-reflection":
        no = set_key(p, "R0_rect", np.diag([1.0, 1.0, -1.0]))
    elif arg == "velo-scaled":
        T = numbers(p, "Tr_velo_to_cam").reshape(3, 4)
        T[:, :3] *= 2
        no = set_key(p, "Tr_velo_to_cam", T)
    elif arg == "imu-nan":
        no = set_key(p, "Tr_imu_to_velo", np.full(12, np.nan))
    else:  # P2 missing
        p.write_text("".join(line + "\n" for line in p.read_text().splitlines() if not line.startswith("P2")))
        refused(lambda: read_tracking_calib(p), str(p), "P2")
        return
    refused(lambda: read_tracking_calib(p), f"{p}:{no}")


@case("correct", "calib-intact")
def _calib_intact(tmp, _):
    from wamwarp.data.kitti import read_tracking_calib

    p = _calib_copy(tmp)
    c = read_tracking_calib(p)
    assert np.allclose(c.P2, numbers(p, "P2").reshape(3, 4))
    assert 0.05 < c.cam2_from_rect()[0, 3] < 0.07   # KITTI's camera 2 sits ~6 cm beside camera 0


# ============================================================================================ poses
@case("refused", "pose=3I", "pose=reflection", "pose=nan", "pose=11-fields")
def _pose_bad(tmp, arg):
    from wamwarp.data.kitti import read_pose_file

    p = copy_of(TRACKING / "poses_orbslam3" / "0000.txt", tmp)
    if arg == "3I":
        edit_line(p, 4, lambda line: " ".join(str(3.0 * float(v)) if i in (0, 5, 10) else v
                                              for i, v in enumerate(line.split())))
    elif arg == "reflection":
        edit_line(p, 4, lambda line: " ".join(str(-float(v)) if i in (0, 1, 2) else v
                                              for i, v in enumerate(line.split())))
    elif arg == "nan":
        set_field(p, 4, 3, "nan")
    else:
        edit_line(p, 4, lambda line: " ".join(line.split()[:11]))
    refused(lambda: read_pose_file(p), f"{p}:4")


# ============================================================================================ velodyne
@case("refused", "velodyne-trailing=1", "velodyne-trailing=2", "velodyne-trailing=3", "velodyne-trailing=15")
def _velodyne_trailing(tmp, arg):
    from wamwarp.data.kitti import read_velodyne

    p = copy_of(SCAN, tmp)
    with open(p, "ab") as f:
        f.write(b"\x00" * int(arg))
    refused(lambda: read_velodyne(p), str(p), "multiple of 16")


@case("correct", "velodyne-intact")
def _velodyne_intact(tmp, _):
    from wamwarp.data.kitti import read_velodyne

    p = copy_of(SCAN, tmp)
    pts = read_velodyne(p)
    assert pts.shape == (p.stat().st_size // 16, 4) and np.isfinite(pts).all()


# ============================================================================================ raw calib
def _raw_copy(tmp) -> Path:
    d = tmp / "2011_09_26"
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        copy_of(RAW_DATE / name, d)
    return d


@case("refused", "raw=R_rect_00-5I", "raw=K_02-skew", "raw=P_rect_02-fx-1e-9", "raw=velo-R-scaled",
      "raw=imu-R-reflection")
def _raw_bad(tmp, arg):
    from wamwarp.data.kitti import read_raw_calib

    d = _raw_copy(tmp)
    c2c = d / "calib_cam_to_cam.txt"
    if arg == "R_rect_00-5I":
        f, key, val = c2c, "R_rect_00", 5 * np.eye(3)
    elif arg == "K_02-skew":
        K = numbers(c2c, "K_02").reshape(3, 3)
        K[0, 1] = 2.0
        f, key, val = c2c, "K_02", K
    elif arg == "P_rect_02-fx-1e-9":
        P = numbers(c2c, "P_rect_02").reshape(3, 4)
        P[0, 0] = 1e-9
        f, key, val = c2c, "P_rect_02", P
    elif arg == "velo-R-scaled":
        f = d / "calib_velo_to_cam.txt"
        key, val = "R", 2 * numbers(f, "R")
    else:
        f = d / "calib_imu_to_velo.txt"
        key, val = "R", (numbers(f, "R").reshape(3, 3) @ np.diag([1, 1, -1.0]))
    no = set_key(f, key, val)
    refused(lambda: read_raw_calib(d), f"{f}:{no}", key)


@case("correct", "raw-intact")
def _raw_intact(tmp, _):
    from wamwarp.data.kitti import read_raw_calib

    c = read_raw_calib(_raw_copy(tmp))
    assert c.P_rect[2].shape == (3, 4) and np.allclose(np.linalg.det(c.velo_to_cam[:3, :3]), 1, atol=1e-4)


# ============================================================================================ MOTS
@case("refused", "mots-obj=nan", "mots-frame=1e20", "mots-rle-cut")
def _mots_bad(tmp, arg):
    from wamwarp.data.kitti import read_mots_txt

    p = copy_of(TRACKING / "instances_txt" / "0000.txt", tmp)
    if arg == "1e20":
        set_field(p, 2, 0, "1e20")
        refused(lambda: read_mots_txt(p), f"{p}:2")
    elif arg == "nan":
        set_field(p, 2, 1, "nan")
        refused(lambda: read_mots_txt(p), f"{p}:2")
    else:
        edit_line(p, 2, lambda line: line[: len(line) - 6])
        m = read_mots_txt(p)            # parsing is lazy; decoding names the line
        refused(m.validate, f"{p}:2")


# ============================================================================================ Camera
@case("refused", "camera=fx-1e-9", "camera=K-bottom-zero", "camera=K-skew", "camera=pose-3I",
      "camera=pose-bottom", "camera=pose-reflection")
def _camera_bad(tmp, arg):
    from wamwarp.camera import Camera

    K = np.array([[700.0, 0, 320], [0, 700, 240], [0, 0, 1]])
    T = np.eye(4)
    if arg == "fx-1e-9":
        K[0, 0] = 1e-9
    elif arg == "K-bottom-zero":
        K[2] = 0
    elif arg == "K-skew":
        K[0, 1] = 5
    elif arg == "pose-3I":
        T[:3, :3] *= 3
    elif arg == "pose-bottom":
        T[3] = [0, 0, 1, 1]
    else:
        T[:3, :3] = np.diag([1, 1, -1.0])
    name = "world_from_cam" if arg.startswith("pose") else "K"
    refused(lambda: Camera(K=K, width=640, height=480, world_from_cam=T), name)


# ============================================================================================ PLY
def _ply(tmp, n=6):
    from wamwarp.gaussians import GaussianState, write_ply

    rng = np.random.default_rng(0)
    g = GaussianState.from_numpy(means=rng.normal(size=(n, 3)).astype(np.float32),
                                 object_id=np.array([-1, 3, 3, 7, -1, 7][:n], np.int32))
    return write_ply(g, tmp / "g.ply", include_4d=True), g


def _split_ply(path: Path):
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    return raw[:end].decode().splitlines(), raw[end:]


def _props(header):
    return [line.split()[2] for line in header if line.startswith("property")]


@case("refused", "ply=one-property-fewer", "ply=count-smaller", "ply=count-larger", "ply=object_id-nan",
      "ply=object_id-1.5", "ply=object_id-huge", "ply=one-4d-missing", "ply=count-negative")
def _ply_bad(tmp, arg):
    from wamwarp.gaussians import read_ply

    p, g = _ply(tmp)
    header, body = _split_ply(p)
    names = _props(header)
    rec = np.frombuffer(body, dtype=np.dtype([(nm, "<f4") for nm in names])).copy()
    if arg == "one-property-fewer":
        header = [line for line in header if line != "property float opacity"]
    elif arg in ("count-smaller", "count-larger", "count-negative"):
        new = {"count-smaller": g.count - 1, "count-larger": g.count + 1, "count-negative": -1}[arg]
        header = [f"element vertex {new}" if line.startswith("element vertex") else line for line in header]
    elif arg.startswith("object_id"):
        rec["object_id"][2] = {"object_id-nan": np.nan, "object_id-1.5": 1.5, "object_id-huge": 3e9}[arg]
        body = rec.tobytes()
    elif arg == "one-4d-missing":
        keep = [nm for nm in names if nm != "twist_bwd_3"]
        header = [line for line in header if line != "property float twist_bwd_3"]
        body = np.ascontiguousarray(np.stack([rec[nm] for nm in keep], 1)).tobytes()
    p.write_bytes(("\n".join(header) + "\n").encode() + body)
    refused(lambda: read_ply(p), str(p))


@case("correct", "ply-intact")
def _ply_intact(tmp, _):
    from wamwarp.gaussians import read_ply

    p, g = _ply(tmp)
    back = read_ply(p)
    assert np.array_equal(back.object_id.numpy(), g.object_id.numpy())
    assert np.array_equal(back.means.numpy(), g.means.numpy())


# ============================================================================================ metrics
@case("refused", "metrics=uint8", "metrics=0-255", "metrics=empty", "metrics=shape", "metrics=negative")
def _metrics_bad(tmp, arg):
    from wamwarp.metrics import image_metrics, psnr, ssim

    rng = np.random.default_rng(0)
    a = rng.random((32, 40, 3)).astype(np.float32)
    b = a.copy()
    if arg == "uint8":
        b = (a > 0.5).astype(np.uint8)          # 0/1 values: in range, still not a float image
    elif arg == "0-255":
        b = a * 255
    elif arg == "empty":
        a = b = np.zeros((0, 0, 3), np.float32)
    elif arg == "shape":
        b = a[:30]
    else:
        b = a - 0.5
    for fn in (psnr, ssim, image_metrics):
        refused(lambda: fn(a, b), "pred" if arg == "empty" else ("pred/target" if arg == "shape" else "target"))


@case("correct", "metrics-float01")
def _metrics_ok(tmp, _):
    from wamwarp.metrics import psnr

    a = np.full((16, 16, 3), 0.5, np.float32)
    assert psnr(a, a + 0.1) == pytest.approx(20.0, abs=1e-4)


# ============================================================================================ lift
class _FakeSeq:
    def __init__(self, depth_value=0.0, instance=-1):
        F, H, W = 2, 12, 16
        self.K = np.array([[20.0, 0, 8], [0, 20, 6], [0, 0, 1]])
        self.world_from_cam = np.tile(np.eye(4), (F, 1, 1))
        self.rgb = np.full((F, H, W, 3), 0.5, np.float32)
        self.depth = np.full((F, H, W), depth_value, np.float32)
        self.instance = np.full((F, H, W), instance, np.int32)
        self.objects = []


@case("refused", "lift-all-zero-depth")
def _lift_zero_depth(tmp, _):
    from wamwarp.lift import lift_ground_truth_state

    refused(lambda: lift_ground_truth_state(_FakeSeq(0.0), 1, past=1), "depth")


@case("correct", "lift-no-object-warns")
def _lift_no_objects(tmp, _):
    from wamwarp.lift import lift_ground_truth_state

    with pytest.warns(UserWarning, match="no object is visible"):
        s = lift_ground_truth_state(_FakeSeq(5.0), 1, past=1)
    assert s.static.count > 0 and s.dynamic.count == 0


@case("correct", "tracks-empty-masks-warn")
def _tracks_empty(tmp, _):
    from wamwarp.perception.cues import DepthMap, InstanceMasks
    from wamwarp.perception.lifting import lift_object_tracks

    H, W = 12, 16
    K = np.array([[20.0, 0, 8], [0, 20, 6], [0, 0, 1]])
    masks = {0: InstanceMasks(ids=np.full((H, W), -1, np.int32), track_ids=np.zeros(0, np.int64),
                              scores=np.zeros(0), categories=[], frame=0, provider="test")}
    depths = {0: DepthMap(depth=np.full((H, W), 5.0, np.float32), valid=np.ones((H, W), bool),
                          provider="test")}
    with pytest.warns(UserWarning, match="no object track"):
        assert lift_object_tracks(masks, depths, K, np.eye(4)[None]) == {}


# ============================================================================================ CLI
def _cli(argv, capsys):
    from wamwarp.cli import main

    rc = main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return rc, err


@case("refused", "cli-synth-out-proc")
def _synth_out_proc(tmp, _):
    # a job that would render for hours: only a check before rendering can answer within the timeout
    r = subprocess.run([sys.executable, "-m", "wamwarp.cli", "synth", "--out", "/proc/wamwarp_xx", "--frames", "9999",
                        "--size", "4096x4096"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "--out" in r.stderr and "/proc/wamwarp_xx" in r.stderr


@case("refused", "cli-inspect-json-dir")
def _inspect_json_dir(tmp, _):
    r = subprocess.run([sys.executable, "-m", "wamwarp.cli", "inspect", str(tmp), "--json", str(tmp)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "--json" in r.stderr


@case("refused", "inspect-broken-calib")
def _inspect_broken_calib(tmp, _):
    from wamwarp.data.inspect import inspect_folder

    tr = tmp / "training"
    for part in ("calib", "label_02", "poses_orbslam3", "instances_txt"):
        copy_of(TRACKING / part / "0000.txt", tr / part)
    no = set_key(tr / "calib" / "0000.txt", "R0_rect", 5 * np.eye(3))
    s = inspect_folder(tmp)["sequences"]["0000"]
    assert s["calib"] is False and s["complete"] is False
    assert any(f"{tr / 'calib' / '0000.txt'}:{no}" in m for m in s["problems"])
    assert s["labels"] > 0 and s["poses"] == 154      # the rest still counted


@case("refused", "inspect-deep-rle")
def _inspect_deep_rle(tmp, _):
    from wamwarp.data.inspect import inspect_folder

    tr = tmp / "training"
    for part in ("calib", "label_02", "poses_orbslam3", "instances_txt"):
        copy_of(TRACKING / part / "0000.txt", tr / part)
    edit_line(tr / "instances_txt" / "0000.txt", 7, lambda line: line[:-4])
    assert inspect_folder(tmp)["sequences"]["0000"]["complete"] is True     # shallow: RLE not decoded
    deep = inspect_folder(tmp, deep=True)["sequences"]["0000"]
    assert deep["complete"] is False and any(":7:" in m for m in deep["problems"])


@case("refused", "inspect-deep-scan")
def _inspect_deep_scan(tmp, _):
    from wamwarp.data.inspect import inspect_folder

    date = tmp / "2011_09_26"
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        copy_of(RAW_DATE / name, date)
    scans = date / "d_sync" / "velodyne_points" / "data"
    copy_of(SCAN, scans)
    with open(copy_of(SCAN, scans, "0000000001.bin"), "ab") as f:
        f.write(b"\x01\x02")
    deep = inspect_folder(date, deep=True)["sequences"]["d_sync"]
    assert deep["velodyne"] == 2 and not deep["complete"]
    assert any("0000000001.bin" in m for m in deep["problems"])


@case("correct", "cli-ctrl-c")
def _ctrl_c(tmp, _):
    """Ctrl-C in a subcommand: exit 130, one line saying what was kept, no traceback."""
    import io
    from contextlib import redirect_stderr

    from wamwarp.cli import main
    from wamwarp.data import inspect as insp

    def interrupted(args):
        raise KeyboardInterrupt

    old, insp.run = insp.run, interrupted
    err = io.StringIO()
    try:
        with redirect_stderr(err):
            rc = main(["inspect", str(tmp)])
    except KeyboardInterrupt:                      # escaping main() would stop pytest itself: fail instead
        rc = None
    finally:
        insp.run = old
    lines = [line for line in err.getvalue().splitlines() if line.strip()]
    assert rc == 130 and len(lines) == 1 and "interrupted" in lines[0] and "kept" in lines[0]
    assert "Traceback" not in err.getvalue()


@case("correct", "cli-help-imports-nothing-heavy")
def _help_is_lazy(tmp, _):
    code = ("import sys; from wamwarp.cli import main; rc = main(['--help']) if False else None; "
            "import wamwarp.cli as c; p = c.build_parser(); "
            "print(sorted(m for m in ('torch', 'warp', 'wamwarp.demo', 'wamwarp.data.synthetic', 'training.train_policy')"
            " if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr
    r = subprocess.run([sys.executable, "-m", "wamwarp.cli", "synth", "--help"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0 and "--overwrite" in r.stdout     # the chosen subcommand's arguments are registered


@case("correct", "import-wamwarp-is-cheap")
def _import_is_cheap(tmp, _):
    code = ("import sys, wamwarp; heavy = [m for m in ('torch', 'warp') if m in sys.modules]; "
            "import warp as wp, wamwarp._warp as w; "
            "print(heavy, wp.config.kernel_cache_dir == str(w.cache_dir()))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "[] True", r.stdout + r.stderr


# ============================================================================================ synthetic writer
@pytest.fixture(scope="module")
def small_seq():
    """One 310x94 frame (seed 2) holding an object seen on too few pixels for a label row (the shape of the
    ``synth --seed 3 --size 310x94`` sequences that broke ``demo --data``)."""
    from wamwarp.data.synthetic import SynthConfig, generate_sequence

    return generate_sequence(SynthConfig(frames=1, width=310, height=94, seed=2))


def test_synth_masks_only_for_labelled_objects(small_seq, tmp_path):
    """The demo --data NaN: masks in frames without a label row.  Every written mask must have its label row."""
    from wamwarp.data.kitti import KittiTracking, read_mots_png
    from wamwarp.data.synthetic import write_sequence

    inst = small_seq.instance[0]
    labelled = {int(r.split()[1]) for r in small_seq.labels_for(0)}
    assert set(np.unique(inst[inst >= 0]).tolist()) - labelled, "the case needs an object too small to label"
    root = write_sequence(small_seq, tmp_path, 0)
    seq = KittiTracking(root).sequence(0)
    ids = read_mots_png(root / "instances" / "0000" / "000000.png")
    in_png = set((np.unique(ids[ids > 0]) % 1000).tolist())
    in_txt = set(seq.mots.track_id.tolist())
    assert in_png == in_txt == set(seq.labels.at_frame(0).track_ids().tolist()) == labelled


@pytest.mark.parametrize("cut_after", [1, 7, 11])
def test_synth_interrupted_overwrite_never_leaves_an_unmarked_mix(small_seq, tmp_path, monkeypatch, cut_after):
    """Ctrl-C in the middle of replacing a sequence: the folder is marked, the reader refuses, inspect reports."""
    import os as _os
    from dataclasses import replace

    from wamwarp.data import synthetic as syn
    from wamwarp.data.inspect import inspect_folder
    from wamwarp.data.kitti import KittiTracking

    root = syn.write_sequence(small_seq, tmp_path, 0)
    assert inspect_folder(tmp_path)["sequences"]["0000"]["complete"]
    other = replace(small_seq, rgb=np.clip(small_seq.rgb[::-1, ::-1] * 0.5, 0, 1))   # "another seed"
    calls = {"n": 0}
    real_replace = _os.replace

    def cut(src, dst):
        calls["n"] += 1
        if calls["n"] > cut_after:
            raise KeyboardInterrupt
        real_replace(src, dst)

    monkeypatch.setattr(syn.os, "replace", cut)
    with pytest.raises(KeyboardInterrupt):
        syn.write_sequence(other, tmp_path, 0)
    monkeypatch.undo()
    rep = inspect_folder(tmp_path)["sequences"]["0000"]
    assert not rep["complete"] and any("incomplete" in m for m in rep["problems"])
    if (root / "label_02" / "0000.txt").exists():
        with pytest.raises(ValueError, match="incomplete"):
            KittiTracking(root).sequence(0)
    syn.write_sequence(other, tmp_path, 0)                      # writing again repairs it
    assert inspect_folder(tmp_path, deep=True)["sequences"]["0000"]["complete"]


def test_reader_refuses_a_marked_sequence(small_seq, tmp_path):
    """A commit cut after the labels moved but before the marker went: complete-looking files, still refused."""
    from wamwarp.data.kitti import KittiTracking, incomplete_marker
    from wamwarp.data.synthetic import write_sequence

    root = write_sequence(small_seq, tmp_path, 0)
    assert KittiTracking(root).sequence(0).labels is not None
    incomplete_marker(root, "0000").write_text("")
    with pytest.raises(ValueError, match=r"sequence 0000 is incomplete.*--overwrite"):
        KittiTracking(root).sequence(0)
    assert KittiTracking(root).sequence(0, allow_incomplete=True).sid == "0000"


def test_synth_manifest_catches_a_file_of_another_run(small_seq, tmp_path):
    from wamwarp.data.inspect import inspect_folder
    from wamwarp.data.synthetic import write_sequence

    root = write_sequence(small_seq, tmp_path, 0)
    img = root / "image_02" / "0000" / "000000.png"
    shutil.copyfile(root / "image_03" / "0000" / "000000.png", img)       # same size class, other content
    deep = inspect_folder(tmp_path, deep=True)["sequences"]["0000"]
    assert not deep["complete"] and any(str(img) in m for m in deep["problems"])
    (root / "image_02" / "0000" / "000001.png").write_bytes(img.read_bytes())   # a frame of a longer run
    assert any("not in" in m for m in inspect_folder(tmp_path)["sequences"]["0000"]["problems"])


# ============================================================================================ runner
@pytest.mark.parametrize("cid,outcome,fn", CASES, ids=[c[0] for c in CASES])
def test_case(cid, outcome, fn, tmp_path, capsys):
    fn(tmp_path)


def test_harness_covers_both_outcome_classes():
    kinds = {o for _, o, _ in CASES}
    assert kinds == {"refused", "correct"} and len(CASES) >= 60


if __name__ == "__main__":          # counts by outcome class
    import tempfile
    from collections import Counter

    counts: Counter = Counter()
    for cid, outcome, fn in CASES:
        with tempfile.TemporaryDirectory() as d, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                fn(Path(d))
                counts[outcome] += 1
            except pytest.skip.Exception:
                counts["skipped (no data)"] += 1
            except BaseException as exc:   # noqa: BLE001 - the harness reports, it does not stop
                counts["WRONG"] += 1
                print(f"WRONG {cid}: {type(exc).__name__}: {exc}")
    print(f"{len(CASES)} cases: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
