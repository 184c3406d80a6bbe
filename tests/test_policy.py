"""Policy π: attention mask, CV prior at init, Φ_h consistency, kNN equivariance, loss, I/O, bad input, training."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from wamwarp import se3
from wamwarp.models.policy import (
    EGO_ID,
    SIGMA,
    ActorTrack,
    PolicyConfig,
    PolicyModel,
    build_scene_sample,
    canonical_to_world_actions,
    collate_samples,
    policy_loss,
    residual_targets,
    teacher_targets,
)
from training.schedules import warmup_cosine

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_tracking" / "training"


def _ego_poses(n: int, speed=1.0, yaw_rate=0.0, heading=0.3) -> np.ndarray:
    """Camera driving forward with a constant per-step motion (yaw about y)."""
    step = se3.action_to_matrix(np.array([0.0, 0.0, speed, 0.0, 0.0, yaw_rate]))
    P = [se3.action_to_matrix(np.array([2.0, 0.1, -1.0, 0.0, 0.0, heading]))]
    for _ in range(n - 1):
        P.append(P[-1] @ step)
    return np.stack(P)


def _random_scene(rng, n_actors=6, T=12, noise=0.02, accel=0.0):
    trajs = {}
    for i in range(n_actors):
        start = int(rng.integers(0, T - 2))
        frames = np.arange(start, T)
        v = rng.normal(size=3) * np.array([0.8, 0.02, 0.8])
        c0 = rng.normal(size=3) * np.array([10, 0.5, 10]) + np.array([0, 1, 15])
        n = (frames - start)[:, None]
        centers = c0 + n * v + 0.5 * accel * n**2 * v + rng.normal(size=(len(frames), 3)) * noise
        trajs[i] = (frames, centers, None, 1.0)
    return trajs


def _model(seed=0, perturb_head=False) -> PolicyModel:
    torch.manual_seed(seed)
    m = PolicyModel()
    if perturb_head:  # a non-trivial residual, to test the paths that the zero head hides
        with torch.no_grad():
            for p in m.head.parameters():
                p.normal_(0, 0.3)
    return m.eval()


# ------------------------------------------------------------------------------------------- attention mask
def test_attention_mask_history_never_sees_memory():
    valid = torch.tensor([[False, False, False, True, True, True, True, True]])
    allowed = PolicyModel.attention_mask(valid)[0]  # [9, 9], memory last
    H = 8
    assert not allowed[:H, H].any(), "a history token attends to the memory token"
    assert torch.equal(allowed[H, :H], valid[0]) and allowed[H, H]  # memory sees all valid observations
    for i in range(H):
        for j in range(H):
            expect = (j <= i and bool(valid[0, j])) or i == j
            assert bool(allowed[i, j]) == expect


def test_causal_blocks_functionally():
    """Changing the memory token leaves every history output unchanged; changing a padded slot changes nothing."""
    m = _model(perturb_head=True)
    torch.manual_seed(1)
    N, H, D = 3, 8, m.config.width
    x = torch.randn(N, H + 1, D)
    valid = torch.ones(N, H, dtype=torch.bool)
    valid[:, :3] = False
    allowed = m.attention_mask(valid)

    def run(x):
        for blk in m.blocks:
            x = blk(x, allowed)
        return x

    y0 = run(x)
    x1 = x.clone()
    x1[:, -1] += torch.randn(N, D)
    y1 = run(x1)
    assert torch.allclose(y0[:, :H], y1[:, :H], atol=0, rtol=0)
    assert not torch.allclose(y0[:, H], y1[:, H])
    x2 = x.clone()
    x2[:, 1] += torch.randn(N, D)  # padded slot
    y2 = run(x2)
    assert torch.allclose(y0[:, H], y2[:, H], atol=1e-6)
    x3 = x.clone()
    x3[:, 5] += torch.randn(N, D)  # valid slot: the memory must see it, earlier tokens must not
    y3 = run(x3)
    assert not torch.allclose(y0[:, H], y3[:, H])
    assert torch.allclose(y0[:, 3:5], y3[:, 3:5], atol=0, rtol=0)


# ------------------------------------------------------------------------------------------- CV prior at init
def test_zero_initialised_head_gives_cv_prior_exactly():
    rng = np.random.default_rng(0)
    poses = _ego_poses(12, speed=0.9, yaw_rate=0.02)
    trajs = _random_scene(rng)
    m = _model()
    cfg = m.config
    tracks = {k: ActorTrack(frames=f, centers=c) for k, (f, c, _, _) in trajs.items()}
    sample = build_scene_sample(tracks, poses, 11, cfg)
    for h in (1, 2, 5):
        out = m(collate_samples([sample], [h]))
        cv = se3.horizon_map(torch.from_numpy(sample.prior)[None], float(h))
        assert torch.equal(out["action"], cv)
        assert torch.equal(out["u_hat"], torch.zeros_like(out["u_hat"]))
    acts = m.predict_actions(trajs, poses, 3)
    # objects: CV translation h·(c_t − c_{t−1}) in world; ego: Φ_3 of the last relative camera motion
    for k, (f, c, _, _) in trajs.items():
        np.testing.assert_allclose(acts[k][:3], 3 * (c[-1] - c[-2]), atol=1e-5)
    last = se3.matrix_to_action(se3.invert_transform(poses[-2]) @ poses[-1])
    np.testing.assert_allclose(acts[EGO_ID], se3.horizon_map(last, 3), atol=1e-5)


def test_cv_prior_reproduces_constant_motion_through_the_engine_convention():
    """A car moving straight at constant velocity and a camera translating: the CV action, applied as the engine
    does (objects μ̂ = c + R(μ − c) + t in world; camera P_t · M), lands exactly on the true future."""
    m = _model()
    frames = np.arange(0, 10)
    v = np.array([0.6, 0.0, 0.8])
    centers = np.array([1.0, 1.5, 12.0]) + frames[:, None] * v
    poses = _ego_poses(10, speed=1.2, yaw_rate=0.0)
    h = 4
    acts = m.predict_actions({"car": (frames, centers, None, 1.0)}, poses, h)
    a = acts["car"]
    M = se3.action_to_matrix(a)
    corners = centers[-1] + np.array([[1.0, 0.0, 2.0], [-1.0, -0.7, 2.0], [1.0, 0.0, -2.0]])
    moved = centers[-1] + (corners - centers[-1]) @ M[:3, :3].T + M[:3, 3]
    np.testing.assert_allclose(moved, corners + h * v, atol=1e-5)  # heading constant → pure translation
    future_cam = poses[-1] @ se3.action_to_matrix(acts[EGO_ID])
    true_future = poses[-1] @ np.linalg.matrix_power(se3.invert_transform(poses[-2]) @ poses[-1], h)
    np.testing.assert_allclose(future_cam, true_future, atol=1e-5)


# ------------------------------------------------------------------------------------------- Φ_h consistency
def test_phi_h_consistency_between_teacher_target_and_policy_output():
    """If the head outputs the teacher residual exactly (û = atanh u), the policy's action equals the teacher's
    cumulative action — the quantity the engine consumes — for every horizon; Φ_h⁻¹ of the output is the per-step
    action a_CV + σ tanh û."""
    rng = np.random.default_rng(3)
    poses = _ego_poses(20, speed=1.0, yaw_rate=0.03)
    trajs = _random_scene(rng, n_actors=5, T=20)
    cfg = PolicyConfig()
    tracks = {k: ActorTrack(frames=f, centers=c) for k, (f, c, _, _) in trajs.items()}
    t = 12
    tracks_t = {k: tr for k, tr in tracks.items() if t in tr.frames}
    sample = build_scene_sample(tracks_t, poses, t, cfg)
    hs = [1, 2, 3, 4, 5]
    tg = teacher_targets(sample, tracks_t, poses, t, hs, cfg)
    prior = torch.from_numpy(sample.prior).double()
    for k, h in enumerate(hs):
        u = residual_targets(torch.from_numpy(tg["per_step"][k]), prior, SIGMA)
        assert float(u.abs().max()) < 1  # reachable by tanh
        per_step = prior + torch.tensor(SIGMA, dtype=torch.float64) * torch.tanh(torch.atanh(u))
        action = se3.horizon_map(per_step, float(h))
        sup = torch.from_numpy(tg["supervised"][k])
        np.testing.assert_allclose(action[sup].numpy(), tg["action"][k][sup.numpy()], atol=1e-6)
        np.testing.assert_allclose(se3.horizon_unmap(action, float(h)).numpy(), per_step.numpy(), atol=1e-9)
    # world conversion of an object action: the centre displacement is the true world displacement
    i = sample.actor_ids.index(next(k for k in tracks_t if t + 3 in tracks_t[k].frames))
    world = canonical_to_world_actions(tg["action"][2, i], sample.canon_R)
    tr = tracks_t[sample.actor_ids[i]]
    np.testing.assert_allclose(world[:3], tr.centers[tr.frames == t + 3][0] - tr.centers[tr.frames == t][0], atol=1e-9)


# ------------------------------------------------------------------------------------------- kNN equivariance
def test_knn_interaction_is_permutation_equivariant():
    m = _model()
    torch.manual_seed(0)
    B, A, D = 2, 9, m.config.width
    x = torch.randn(B, A, D)
    c = torch.randn(B, A, 3) * 10
    valid = torch.ones(B, A, dtype=torch.bool)
    valid[1, 6:] = False
    y = m.interaction(x, c, valid)
    perm = torch.randperm(A)
    yp = m.interaction(x[:, perm], c[:, perm], valid[:, perm])
    torch.testing.assert_close(yp, y[:, perm], atol=1e-5, rtol=1e-5)
    # the layer really mixes actors: moving one actor's feature changes its neighbours' outputs
    x2 = x.clone()
    x2[0, 0] += 5
    assert not torch.allclose(m.interaction(x2, c, valid)[0, 1:], y[0, 1:])


def test_full_policy_is_permutation_equivariant_over_actors():
    m = _model(perturb_head=True)
    rng = np.random.default_rng(5)
    poses = _ego_poses(12)
    trajs = _random_scene(rng, n_actors=7)
    a = m.predict_actions(trajs, poses, 3)
    keys = list(trajs)[::-1]
    b = m.predict_actions({k: trajs[k] for k in keys}, poses, 3)
    for k in trajs:
        np.testing.assert_allclose(a[k], b[k], atol=1e-5)
    assert any(np.abs(a[k] - m.predict_actions(trajs, poses, 1)[k] * 3).max() > 1e-3 for k in trajs)


# ------------------------------------------------------------------------------------------- loss
def test_loss_matches_hand_computed_example():
    eps = 1e-6
    u_hat = torch.tensor([[[0.5, 0.0, 0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [9, 9, 9, 9, 9, 9]],
                          [[0.0] * 6, [0.0] * 6, [0.0] * 6]])
    u_tgt = torch.tensor([[[0.2, 0.1, 0.0, 0.0, 0.0, -0.3], [0.3, 0.0, 0.4, 0.0, 0.0, 0.0], [0.0] * 6],
                          [[1.0] * 6, [0.0] * 6, [0.0] * 6]])
    chi = torch.ones(2, 3, 6)
    chi[0, 0, 1] = 0  # masked dimension
    conf = torch.tensor([[1.0, 3.0, 1.0], [1.0, 1.0, 1.0]])
    sup = torch.tensor([[True, True, False], [False, False, False]])  # sample 2 inactive
    loss = policy_loss(u_hat, u_tgt, chi, conf, sup, eps=eps)
    l0 = math.sqrt((math.tanh(0.5) - 0.2) ** 2 + (math.tanh(1.0) + 0.3) ** 2 + eps**2)
    l1 = math.sqrt(0.3**2 + 0.4**2 + eps**2)
    expect = (1.0 * l0 + 3.0 * l1) / 4.0
    assert abs(float(loss) - expect) < 1e-6
    # residual target with wrapped angle
    u = residual_targets(torch.tensor([1.0, 0, 0, 0, 0, math.pi - 0.05], dtype=torch.float64),
                          torch.tensor([0.1, 0, 0, 0, 0, -math.pi + 0.05], dtype=torch.float64), SIGMA)
    np.testing.assert_allclose(u.numpy(), [0.9 / 0.9, 0, 0, 0, 0, -0.1 / 0.25], atol=1e-6)


def test_loss_gradient_flows_and_training_step_reduces_loss():
    from training.train_policy import make_batch
    from training.policy_data import PolicySample

    rng = np.random.default_rng(7)
    poses = _ego_poses(16, speed=1.0, yaw_rate=0.02)
    trajs = _random_scene(rng, n_actors=4, T=16, noise=0.0, accel=-0.1)  # decelerating: CV is off, learnable
    cfg = PolicyConfig()
    tracks = {k: ActorTrack(frames=f, centers=c) for k, (f, c, _, _) in trajs.items()}
    samples = []
    for t in range(2, 10):
        tt = {k: tr for k, tr in tracks.items() if t in tr.frames}
        sc = build_scene_sample(tt, poses, t, cfg)
        tg = teacher_targets(sc, tt, poses, t, [1, 2, 3, 4, 5], cfg)
        samples.append(PolicySample("x", t, sc, tg["per_step"].astype(np.float32), tg["action"],
                                    tg["dim_mask"].astype(np.float32), tg["supervised"],
                                    np.ones(len(sc.actor_ids), np.float32), 5))
    torch.manual_seed(0)
    m = PolicyModel()
    opt = torch.optim.AdamW(m.parameters(), lr=3e-3)
    batch = make_batch(samples, [3] * len(samples))
    losses = []
    for _ in range(30):
        o = m(batch)
        loss = policy_loss(o["u_hat"], batch["u_target"], batch["dim_mask"], batch["confidence"], batch["supervised"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.8 * losses[0]


# ------------------------------------------------------------------------------------------- schedule
def test_warmup_cosine_schedule():
    kw = dict(total_steps=100, warmup_steps=10, peak=3e-4, floor_ratio=0.1)
    assert warmup_cosine(0, **kw) == pytest.approx(3e-5)
    assert warmup_cosine(9, **kw) == pytest.approx(3e-4)
    assert warmup_cosine(10, **kw) == pytest.approx(3e-4)
    assert warmup_cosine(99, **kw) == pytest.approx(3e-5)
    mid = warmup_cosine(10 + 89 // 2, **kw)
    assert 1.5e-4 < mid < 1.8e-4
    lrs = [warmup_cosine(s, **kw) for s in range(10, 100)]
    assert all(a >= b for a, b in zip(lrs, lrs[1:]))


# ------------------------------------------------------------------------------------------- checkpoints
def test_save_load_roundtrip_and_other_config_rejected(tmp_path):
    m = _model(perturb_head=True)
    p, j = m.save(tmp_path / "p.safetensors")
    m2 = PolicyModel.load(p)
    rng = np.random.default_rng(1)
    trajs, poses = _random_scene(rng), _ego_poses(12)
    a, b = m.predict_actions(trajs, poses, 2), m2.predict_actions(trajs, poses, 2)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert sorted(p.parent.iterdir()) == sorted([p, j])  # no temporary files left
    # a config of another shape than the stored tensors
    meta = json.loads(j.read_text())
    meta["config"]["width"] = 128
    j.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="shape"):
        PolicyModel.load(p)
    meta["config"]["width"] = 96
    meta["config"]["mystery"] = 1
    j.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="unknown policy config"):
        PolicyModel.load(p)
    j.write_text("{not json")
    with pytest.raises(ValueError, match="JSON"):
        PolicyModel.load(p)
    with pytest.raises(FileNotFoundError):
        PolicyModel.load(tmp_path / "missing.safetensors")
    (tmp_path / "bad.safetensors").write_bytes(b"\x00" * 20)
    (tmp_path / "bad.json").write_text(j.read_text() if False else json.dumps({**meta, "config": {}}))
    with pytest.raises(ValueError):
        PolicyModel.load(tmp_path / "bad.safetensors")


# ------------------------------------------------------------------------------------------- bad input
def test_bad_inputs_and_fallbacks():
    m = _model(perturb_head=True)
    rng = np.random.default_rng(2)
    poses = _ego_poses(12)
    trajs = _random_scene(rng, n_actors=3)
    for h in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="h"):
            m.predict_actions(trajs, poses, h)
    bad = dict(trajs)
    f, c, _, q = trajs[0]
    c = c.copy()
    c[3, 1] = np.nan
    bad[0] = (f, c, None, q)
    with pytest.raises(ValueError, match=r"trajectories\[0\].*NaN"):
        m.predict_actions(bad, poses, 1)
    with pytest.raises(ValueError, match="shape"):
        m.predict_actions({0: (f, c[:, :2], None, q)}, poses, 1)
    with pytest.raises(ValueError, match="increasing"):
        m.predict_actions({0: (f[::-1], trajs[0][1], None, q)}, poses, 1)
    with pytest.raises(ValueError, match="ego_poses"):
        m.predict_actions(trajs, poses[:, :3], 1)
    with pytest.raises(ValueError, match="reserved"):
        m.predict_actions({EGO_ID: trajs[0]}, poses, 1)
    # one observation → CV fallback with zero velocity (zero action), even with a non-zero residual head
    acts = m.predict_actions({**trajs, "new": (np.array([11]), np.array([[3.0, 1.0, 20.0]]), None, 1.0)}, poses, 3)
    np.testing.assert_allclose(acts["new"], np.zeros(6), atol=1e-12)
    # last seen before t → CV from its last observation over the longer horizon
    fr = np.arange(3, 9)
    cc = np.array([0.0, 1.0, 10.0]) + (fr - 3)[:, None] * np.array([0.5, 0, 0])
    acts = m.predict_actions({"old": (fr, cc, None, 1.0)}, poses, 2)
    np.testing.assert_allclose(acts["old"][:3], [0.5 * (2 + 11 - 8), 0, 0], atol=1e-6)


def test_parse_sequences_and_horizons():
    from training.eval_policy import _parse_horizons
    from training.policy_data import parse_sequences

    assert parse_sequences("0013-0015") == ["0013", "0014", "0015"]
    assert parse_sequences("0,2,5-6") == ["0000", "0002", "0005", "0006"]
    for bad in ("a-b", "5-3", ""):
        with pytest.raises(ValueError):
            parse_sequences(bad)
    assert _parse_horizons("5,1,3") == [1, 3, 5]
    for bad in ("0", "1.5", "x"):
        with pytest.raises(ValueError):
            _parse_horizons(bad)


# ------------------------------------------------------------------------------------------- training loop
def _fake_kitti(root: Path, n=24):
    """A tiny KITTI-layout tracking folder (synthetic numbers): 2 cars, a straight-driving camera."""
    for d in ("label_02", "calib", "poses_orbslam3"):
        (root / d).mkdir(parents=True)
    lines = []
    for f in range(n):
        for tid, (x0, vx, vz) in enumerate([(-3.0, 0.1, 0.5), (4.0, -0.05, 1.2)]):
            x, z = x0 + vx * f, 15 + (vz - 1.0) * f + 0.01 * tid * f * f  # car 1 accelerates
            lines.append(f"{f} {tid} Car 0 0 0.0 100 100 200 200 1.5 1.6 4.0 {x:.4f} 1.7 {z:.4f} 0.1")
        lines.append(f"{f} -1 DontCare -1 -1 -10 1 1 5 5 -1 -1 -1 -1000 -1000 -1000 -10")
    (root / "label_02" / "0000.txt").write_text("\n".join(lines) + "\n")
    P = "721.5 0 609.6 {} 0 721.5 172.9 0 0 0 1 0"
    (root / "calib" / "0000.txt").write_text(
        f"P0: {P.format(0)}\nP1: {P.format(-387.6)}\nP2: {P.format(44.9)}\nP3: {P.format(-339.5)}\n"
        "R_rect: 1 0 0 0 1 0 0 0 1\nTr_velo_cam: 0 -1 0 0 0 0 -1 0 1 0 0 0\nTr_imu_velo: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    (root / "poses_orbslam3" / "0000.txt").write_text(
        "\n".join(f"1 0 0 0 0 1 0 0 0 0 1 {f * 1.0:.3f}" for f in range(n)) + "\n")


def _train_args(data, out, **kw):
    from training.train_policy import add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    argv = ["--data", str(data), "--sequences", "0000", "--out", str(out), "--epochs", "2", "--batch-size", "4",
            "--quiet", "--val-sequences", "none"]
    for k, v in kw.items():
        argv += [f"--{k}"] if v is True else [f"--{k}", str(v)]
    return p.parse_args(argv)


def test_training_is_deterministic_and_resumable(tmp_path):
    from training.train_policy import train

    _fake_kitti(tmp_path / "kitti")
    train(_train_args(tmp_path / "kitti", tmp_path / "a"))
    train(_train_args(tmp_path / "kitti", tmp_path / "b", **{"stop-after": 1}))
    assert not (tmp_path / "b" / "policy.safetensors").exists() and (tmp_path / "b" / "state.safetensors").is_file()
    train(_train_args(tmp_path / "kitti", tmp_path / "b", resume=True))
    ta = PolicyModel.load(tmp_path / "a").state_dict()
    tb = PolicyModel.load(tmp_path / "b").state_dict()
    for k in ta:
        assert torch.equal(ta[k], tb[k]), k
    assert any(float(v.abs().sum()) > 0 for k, v in ta.items() if k.startswith("head.2"))  # it trained
    meta = json.loads((tmp_path / "a" / "policy.json").read_text())
    assert meta["training"]["epochs"] == 2 and meta["training"]["train_sequences"] == ["0000"]
    with pytest.raises(ValueError, match="sequence"):
        train(_train_args(tmp_path / "kitti", tmp_path / "c", sequences="0007"))


def test_extra_data_adds_its_sequences_to_the_training_samples(tmp_path):
    from training.train_policy import train

    _fake_kitti(tmp_path / "kitti")
    _fake_kitti(tmp_path / "extra")
    base = train(_train_args(tmp_path / "kitti", tmp_path / "a", epochs=1))
    both = train(_train_args(tmp_path / "kitti", tmp_path / "b", epochs=1, **{"extra-data": str(tmp_path / "extra")}))
    assert both["samples"] == 2 * base["samples"] and both["extra_sequences"] == ["0000"]
    assert base["extra_data"] is None


def test_eval_json_layout(tmp_path):
    from training.eval_policy import evaluate

    _fake_kitti(tmp_path / "kitti")
    res = evaluate(_model(), tmp_path / "kitti", ["0000"], [1, 3])
    assert {"horizons", "sequences", "moving_speed_mps"} == set(res) and set(res["horizons"]) == {"1", "3"}
    for h, e in res["horizons"].items():
        assert set(e) == {"policy", "cv", "ca", "zero"}
        for m in e.values():  # the first six keys are the original schema; the groups were added (issue 14)
            assert set(m) == {"object_ade_m", "object_yaw_deg", "ego_ade_m", "ego_yaw_deg", "n_objects", "n_ego",
                              "all_objects", "moving_objects", "ego"}
            for g in ("all_objects", "moving_objects", "ego"):
                assert set(m[g]) == {"ade_m", "fde_m", "n"}
        # untrained policy = CV; on constant-acceleration data CA is exact, CV lags by 0.01·h(h+1)/2 for one car
        assert e["policy"]["object_ade_m"] == pytest.approx(e["cv"]["object_ade_m"], abs=1e-5)
        hh = int(h)
        assert e["cv"]["object_ade_m"] == pytest.approx(0.5 * 0.01 * hh * (hh + 1), rel=1e-3)
        assert e["ca"]["object_ade_m"] < 0.2 * e["cv"]["object_ade_m"]  # exact except at t = 1 (no t − 2)
        assert e["zero"]["object_ade_m"] > 0.1 * int(h)
        assert e["cv"]["ego_ade_m"] < 1e-6 and e["zero"]["ego_ade_m"] == pytest.approx(int(h), abs=1e-6)


# ------------------------------------------------------------------------------------------- real data
def _need_data():
    if not DATA.is_dir():
        pytest.skip(f"KITTI tracking data not found: {DATA} (../shared/data beside the checkout)")


def test_kitti_world_centres_project_into_their_boxes():
    """Frame check on real data: world box centres, taken back through the camera-2 pose, project inside the
    labelled 2D boxes of image 2."""
    _need_data()
    from wamwarp.data.kitti import KittiTracking
    from training.policy_data import load_sequence

    seq = load_sequence(DATA, "0000")
    ks = KittiTracking(DATA).sequence("0000")
    K = ks.calib.K2
    lab = ks.labels.without_dontcare()
    inside, n = 0, 0
    for tid, tr in list(seq.tracks.items())[:6]:
        for f, c in zip(tr.frames[::10], tr.centers[::10]):
            cam = se3.invert_transform(seq.poses[f]) @ np.append(c, 1.0)
            uv = K @ cam[:3]
            uv = uv[:2] / uv[2]
            box = lab.bbox[(lab.frame == f) & (lab.track_id == tid)][0]
            n += 1
            inside += box[0] - 2 <= uv[0] <= box[2] + 2 and box[1] - 2 <= uv[1] <= box[3] + 2
    assert n > 10 and inside / n > 0.95


def test_shipped_policy_loads_and_beats_cv_on_a_held_out_sequence():
    _need_data()
    from wamwarp.models.policy import DEFAULT_POLICY_PATH, load_default_policy
    from training.eval_policy import evaluate

    if not DEFAULT_POLICY_PATH.is_file():
        pytest.skip("no shipped checkpoint in wamwarp/assets/policy")
    m = load_default_policy()
    assert m.parameter_count() < 1_000_000
    tr = m.meta["training"]
    assert tr["val_sequences"] == ["0004", "0011"]  # selected on the validation split, never on 0013-0015
    assert tr["train_sequences"] == [f"{i:04d}" for i in range(13) if i not in (4, 11)]
    res = evaluate(m, DATA, ["0014"], [3])["horizons"]["3"]  # held out (trained on 0000-0012 minus validation)
    assert res["policy"]["object_ade_m"] < 0.9 * res["cv"]["object_ade_m"]  # measured 0.71 (motion-fit, 20 epochs)
    assert res["policy"]["ego"]["ade_m"] < 0.9 * res["cv"]["ego"]["ade_m"]  # measured 0.63


def test_tangent_headings_use_a_metre_baseline():
    from wamwarp.models.policy import track_headings

    frames = np.arange(12)
    v = np.array([0.3 * math.sin(0.4), 0.0, 0.3 * math.cos(0.4)])  # 0.3 m/frame at heading 0.4 rad
    c = np.array([1.0, 1.5, 10.0]) + frames[:, None] * v
    psi, ok = track_headings(frames, c, 1.0, 10)
    assert not ok[:4].any() and ok[4:].all()  # 4 frames = 1.2 m is the first baseline ≥ 1 m
    # the project's rotation_y convention (se3.heading_of): forward (sin 0.4, 0, cos 0.4) is θ = 0.4 − π/2
    np.testing.assert_allclose(psi[ok], 0.4 - math.pi / 2, atol=1e-12)
    np.testing.assert_allclose(psi[ok], se3.heading_of(v), atol=1e-12)
    jitter = np.random.default_rng(0).normal(size=(12, 3)) * 0.05 + np.array([3.0, 1.5, 20.0])
    assert not track_headings(frames, jitter, 1.0, 10)[1].any()  # a parked car has no heading
    gap = np.array([0, 1, 20, 21])  # a baseline never spans more than max_lag frames
    far = np.array([[0, 0, 0], [0, 0, 0.5], [0, 0, 10.0], [0, 0, 10.5]])
    assert track_headings(gap, far, 1.0, 10)[1].tolist() == [False, False, False, False]


def test_mirror_augmentation_maps_teacher_consistently():
    """A scene reflected x ↦ −x by hand gives the same batch as the mirror flag (tokens, prior, teacher residual)."""
    from training.policy_data import PolicySample
    from training.train_policy import make_batch

    rng = np.random.default_rng(11)
    poses = _ego_poses(14, speed=1.0, yaw_rate=0.0, heading=0.0)  # camera along world z: canonical = world
    trajs = _random_scene(rng, n_actors=4, T=14, noise=0.0, accel=0.05)
    cfg = PolicyConfig()
    S = np.diag([-1.0, 1.0, 1.0, 1.0])

    def sample(tr_dict, P):
        tracks = {k: ActorTrack(frames=f, centers=c) for k, (f, c, _, _) in tr_dict.items()}
        tt = {k: v for k, v in tracks.items() if 8 in v.frames}
        sc = build_scene_sample(tt, P, 8, cfg)
        tg = teacher_targets(sc, tt, P, 8, [1, 2, 3, 4, 5], cfg)
        return PolicySample("x", 8, sc, tg["per_step"].astype(np.float32), tg["action"],
                            tg["dim_mask"].astype(np.float32), tg["supervised"], np.ones(len(sc.actor_ids), np.float32), 5)

    a = sample(trajs, poses)
    mirrored = {k: (f, c * np.array([-1.0, 1, 1]), y, q) for k, (f, c, y, q) in trajs.items()}
    b = sample(mirrored, S @ poses @ S)
    ba = make_batch([a], [3], np.array([True]))
    bb = make_batch([b], [3])
    for k in ("tokens", "centers", "prior", "u_target"):
        torch.testing.assert_close(ba[k], bb[k], atol=1e-5, rtol=1e-5)
