"""World-model examples from real frames (training.world_data_real): flow + depth correspondences chained over
h frames, the rigid-fit teacher, the folder format (all or nothing) and train-world reading it."""

import argparse

import numpy as np
import pytest

from wamwarp import Camera
from wamwarp.errors import UsageError
from wamwarp.gaussians import GaussianState
from wamwarp.perception.cues import DepthMap, FlowField, InstanceMasks
from wamwarp.scene import EgoTrajectory, ObjectInfo, SceneState, Trajectory

from training.world_data_real import (build_real_prefixes, chain_correspondences, load_real_prefixes, rigid_fit,
                                      robust_rigid_fit, save_real_prefixes)

K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
W, H, Z, SHIFT, TID = 64, 48, 10.0, 2, 7  # a fronto-parallel patch 10 m away moving 2 px per frame to the right


class PlaneSequence:
    """Cues of a static camera watching a textured patch (track 7) slide right by SHIFT px per frame in front of a
    wall at 30 m: exact depth, masks, flow; ``bright_step`` changes the patch's colour from that frame on."""

    kind, name, size, frames = "test", "plane", (W, H), list(range(6))

    def __init__(self, flow_sign=1.0, bright_step=None):
        self.flow_sign, self.bright_step = flow_sign, bright_step

    def _patch(self, t):
        m = np.zeros((H, W), bool)
        m[16:32, 16 + SHIFT * t:32 + SHIFT * t] = True
        return m

    def camera(self, t):
        return Camera(K=K, width=W, height=H, world_from_cam=np.eye(4))

    def world_from_cam(self, t):
        return np.eye(4)

    def depth(self, t):
        return DepthMap(depth=np.where(self._patch(t), Z, 30.0).astype(np.float32), valid=np.ones((H, W), bool),
                        provider="exact")

    def masks(self, t):
        return InstanceMasks(ids=np.where(self._patch(t), TID, -1).astype(np.int32), track_ids=np.array([TID]),
                             categories=["Car"], scores=np.ones(1), provider="exact", frame=t)

    def flow(self, t, t2):
        f = np.zeros((H, W, 2), np.float32)
        f[self._patch(t), 0] = self.flow_sign * SHIFT * (t2 - t)
        return FlowField(flow=f, valid=np.ones((H, W), bool), provider="exact", t=t, t_next=t2)

    def image(self, t):
        img = np.full((H, W, 3), 0.3, np.float32)
        img[self._patch(t)] = 0.6 if self.bright_step is not None and t >= self.bright_step else 0.5
        return img


def _surface_points(t=0):
    cam = Camera(K=K, width=W, height=H)
    vs, us = np.mgrid[18:30, 18 + SHIFT * t:28 + SHIFT * t]
    uv = np.stack([us.ravel() + 0.5, vs.ravel() + 0.5], -1)
    return cam.unproject(uv, np.full(len(uv), Z)), uv


def test_chained_flow_carries_visible_points_and_drops_occluded_and_foreign_ones():
    seq = PlaneSequence()
    pts, uv = _surface_points()
    cam = seq.camera(0)
    behind = cam.unproject(np.array([[20.5, 20.5]]), np.array([20.0]))  # inside the patch's pixels, behind it
    wall = cam.unproject(np.array([[5.5, 5.5]]), np.array([30.0]))  # the static wall: not track 7
    x = np.concatenate([pts, behind, wall])
    for h in (1, 3):
        dest, q = chain_correspondences(seq, x, TID, 0, h)
        truth = cam.unproject(uv + [SHIFT * h, 0], np.full(len(uv), Z))
        np.testing.assert_allclose(dest[:len(pts)], truth, atol=1e-9)
        np.testing.assert_allclose(q[:len(pts)], 1.0)
        assert q[-2] == 0 and q[-1] == 0
        np.testing.assert_array_equal(dest[-2:], x[-2:])  # failed points stay where they were
    # flow of the wrong sign: the points follow it, and those it carries out of the object's mask are dropped
    d_wrong, q_wrong = chain_correspondences(PlaneSequence(flow_sign=-1.0), pts, TID, 0, 1)
    leaves = uv[:, 0] - SHIFT < 16 + SHIFT  # the patch's left edge at frame 1
    assert leaves.any() and (q_wrong[leaves] == 0).all() and (q_wrong[~leaves] == 1).all()
    np.testing.assert_allclose(d_wrong[~leaves], cam.unproject(uv[~leaves] - [SHIFT, 0], np.full((~leaves).sum(), Z)),
                               atol=1e-9)
    # a colour change between the ends lowers the confidence by the reconstruction's exp(−|ΔI| / 0.05)
    _, q_photo = chain_correspondences(PlaneSequence(bright_step=2), pts, TID, 0, 3)
    np.testing.assert_allclose(q_photo, np.exp(-0.1 / 0.05), rtol=1e-6)
    with pytest.raises(ValueError, match="h"):
        chain_correspondences(seq, pts, TID, 0, 0)


def test_rigid_fit_recovers_the_motion_and_ignores_zero_weights():
    rng = np.random.default_rng(0)
    a = rng.normal(size=3)
    R = _rot(a)
    t = np.array([0.4, -1.0, 2.5])
    src = rng.normal(size=(50, 3))
    dst = src @ R.T + t
    dst[:5] += 10.0  # outliers with zero weight
    w = np.ones(50)
    w[:5] = 0
    R_fit, t_fit = rigid_fit(src, dst, w)
    np.testing.assert_allclose(R_fit, R, atol=1e-10)
    np.testing.assert_allclose(t_fit, t, atol=1e-10)
    assert abs(np.linalg.det(R_fit) - 1) < 1e-12
    with pytest.raises(ValueError, match="positive"):
        rigid_fit(src, dst, np.zeros(50))
    # with the outliers weighted like the rest, the plain fit is pulled off; the robust one drops them
    R_plain, _ = rigid_fit(src, dst, np.ones(50))
    assert np.abs(R_plain - R).max() > 1e-2
    R_rob, t_rob, inlier = robust_rigid_fit(src, dst + rng.normal(0, 1e-3, dst.shape), np.ones(50))
    assert not inlier[:5].any() and inlier[5:].all()
    np.testing.assert_allclose(R_rob, R, atol=1e-2)
    np.testing.assert_allclose(t_rob, t, atol=1e-2)


def _rot(a):
    th = np.linalg.norm(a)
    k = a / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx


class PlaneSource:
    """A ReconstructionSource stand-in: state(t) = the patch's surface points at frame t as object 7 (and a
    few static splats); records what was observed."""

    def __init__(self, seq):
        self.seq, self.frames, self.observed = seq, seq.frames, []

    def observe(self, t):
        self.observed.append(t)

    def state(self, t):
        assert self.observed[-1] == t  # nothing after t was observed
        pts, _ = _surface_points(t)
        n = len(pts)
        rng = np.random.default_rng(t)
        static = GaussianState.from_numpy(means=rng.uniform([-3, -2, 25], [3, 2, 30], (20, 3)),
                                          rotations=np.tile([1.0, 0, 0, 0], (20, 1)),
                                          log_scales=np.full((20, 3), np.log(0.3)), sh=np.full((20, 1, 3), 0.2))
        ghost = rng.uniform([-3, -2, 29], [3, 2, 30], (12, 3))  # object 9: no mask of it anywhere, no teacher
        dyn = GaussianState.from_numpy(means=np.concatenate([ghost, pts]), rotations=np.tile([1.0, 0, 0, 0], (n + 12, 1)),
                                       log_scales=np.full((n + 12, 3), np.log(0.1)),
                                       object_id=np.r_[np.full(12, 9), np.full(n, TID)], sh=np.zeros((n + 12, 1, 3)))
        frames = np.arange(max(0, t - 2), t + 1)
        track = lambda x: Trajectory(frames, np.tile(x.mean(0), (len(frames), 1)))  # noqa: E731
        return SceneState(static=static, dynamic=dyn,
                          objects=[ObjectInfo(9, "Car", 1.0, 0, 12), ObjectInfo(TID, "Car", 1.0, 12, n)],
                          trajectories={9: track(ghost), TID: track(pts)},
                          ego=EgoTrajectory(frames, np.tile(np.eye(4), (len(frames), 1, 1))), frame=t,
                          camera=self.seq.camera(t))


def test_prefixes_teacher_save_load_and_train_world(tmp_path):
    seq = PlaneSequence()
    source = PlaneSource(seq)
    prefixes = build_real_prefixes(source, [1, 2], horizons=(1, 3))
    assert source.observed == [0, 1, 2] and [p.t for p in prefixes] == [1, 2]
    assert all([o.id for o in p.state.objects] == [TID] for p in prefixes)  # object 9 had no teacher: left out
    step = SHIFT * Z / K[0, 0]  # metres per frame
    for p in prefixes:
        for tg in p.targets:
            np.testing.assert_allclose(tg.actions[TID], [step * tg.h, 0, 0, 0, 0, 0], atol=1e-9)
            assert (tg.conf == 1).all()
            shift = tg.dest - p.state.dynamic.means.numpy()
            np.testing.assert_allclose(shift, np.tile([step * tg.h, 0, 0], (len(shift), 1)), atol=1e-5)
            np.testing.assert_array_equal(tg.instance, seq.masks(p.t + tg.h).ids)
    with pytest.raises(UsageError, match="points"):
        build_real_prefixes(PlaneSource(seq), [4], horizons=(1, 3))  # 4 + 3 is past the last frame

    out = tmp_path / "wd"
    save_real_prefixes(prefixes, out, description={"data": "plane"})
    back = load_real_prefixes(out, horizons=(3,))
    assert [p.t for p in back] == [1, 2] and [tg.h for tg in back[0].targets] == [3]
    np.testing.assert_array_equal(back[0].targets[0].dest, prefixes[0].targets[1].dest)
    np.testing.assert_array_equal(back[1].state.dynamic.means.numpy(), prefixes[1].state.dynamic.means.numpy())
    with pytest.raises(UsageError, match="h = "):
        load_real_prefixes(out, horizons=(2,))

    # all or nothing: a failure half-way leaves neither the folder nor a temporary one
    import wamwarp.reconstruction.scene_io as scene_io

    calls = []

    def failing(state, d):  # the second prefix's scene cannot be written
        calls.append(d)
        if len(calls) > 1:
            raise OSError("disk full")
        return orig(state, d)

    orig = scene_io.save_scene
    scene_io.save_scene = failing
    try:
        with pytest.raises(OSError, match="disk full"):
            save_real_prefixes(prefixes, tmp_path / "wd2", description={})
    finally:
        scene_io.save_scene = orig
    assert sorted(p.name for p in tmp_path.iterdir()) == ["wd"]
    (tmp_path / "other").mkdir()
    with pytest.raises(UsageError, match="not a world-data folder"):
        save_real_prefixes(prefixes, tmp_path / "other", description={})

    # eval-world scores it: the rigid patch's teacher is exact, so rigid transport (and W at init) land on the
    # correspondences
    from training.eval_world import evaluate
    from wamwarp.models.world_model import WorldModel

    res = evaluate(WorldModel(), out, (1, 3))["horizons"]
    for h in ("1", "3"):
        v = res[h]["vehicle"]
        assert v["n_splats"] == 2 * 120 and v["rigid_epe_m"] < 1e-5 and v["world_model_epe_m"] < 1e-5
        assert res[h]["person"]["n_splats"] == 0

    # train-world takes the folder as --data (one step, the photometric losses through the rasterizer)
    from training.train_world import add_arguments, run

    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args(["--data", str(out), "--out", str(tmp_path / "w"), "--epochs", "1", "--batch-size", "2",
                         "--horizons", "1,3", "--lr", "1e-3"])
    assert run(args) == 0
    import json

    log = json.loads((tmp_path / "w" / "train_log.json").read_text())
    assert log["prefixes"] == 2 and np.isfinite(log["epochs"][0]["loss"])


def test_world_data_command_bad_input(tmp_path, capsys):
    from wamwarp.cli import main

    base = ["world-data", "--data", str(tmp_path / "nope"), "--drive", "d", "--out", str(tmp_path / "o")]
    assert main(base + ["--frames", "0-20", "--min-matches", "2"]) == 2
    assert "--min-matches" in capsys.readouterr().err
    assert main(base + ["--frames", "0-3", "--warmup", "2", "--horizons", "1,3"]) == 2  # too few frames
    assert "--frames" in capsys.readouterr().err
    assert main(base + ["--frames", "0-20", "--horizons", "0"]) == 2
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "f.txt").write_text("x")
    assert main(["world-data", "--data", str(tmp_path), "--drive", "d", "--frames", "0-20",
                 "--out", str(tmp_path / "taken")]) == 2
    assert "not a world-data folder" in capsys.readouterr().err
    assert main(base + ["--frames", "0-20"]) == 2  # the data folder does not exist: named, no traceback
    assert "Traceback" not in capsys.readouterr().err
    (tmp_path / "wd").mkdir()
    (tmp_path / "wd" / "world_data.json").write_text("{not json")
    assert main(["train-world", "--data", str(tmp_path / "wd"), "--out", str(tmp_path / "o2")]) == 2
    assert "world_data.json" in capsys.readouterr().err


def test_teacher_cuts_gross_errors_but_keeps_articulation():
    import training.world_data_real as wdr

    rng = np.random.default_rng(1)
    means = rng.normal(0, 0.5, (60, 3))
    dest = means + [0.3, 0, 0.1]  # the body moves rigidly ...
    dest[:6] += [0.4, 0, 0]  # ... a limb 0.4 m further (articulation: kept)
    dest[6:9] += [0, 3.0, 0]  # ... three correspondences across the silhouette (gross: cut)
    centre = means.mean(0)
    d, q, action = wdr._object_target(means, dest, np.ones(60), centre, 8)
    assert (q[6:9] == 0).all() and (q[:6] == 1).all() and (q[9:] == 1).all()
    np.testing.assert_allclose(action, [0.3, 0, 0.1, 0, 0, 0], atol=1e-9)  # the robust fit follows the body
    assert wdr._object_target(means[:7], dest[:7], np.ones(7), centre, 8) is None  # fewer than min_matches
