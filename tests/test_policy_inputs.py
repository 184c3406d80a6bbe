"""Policy π, second round (issue 14): the appendix's numbers pinned, bad input of every class refused by name,
resumable training that checks it resumes the same job, the evaluation groups (moving actors, ego, ADE/FDE),
dynamic-only supervision, the "motion" token features and the one heading convention."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from wamwarp import se3
from wamwarp.cli import main
from wamwarp.errors import UsageError
from wamwarp.models.policy import (FEATURE_SETS, SIGMA, ActorTrack, PolicyConfig, PolicyModel,
                                   build_scene_sample, collate_samples, teacher_targets)


def _poses(n, speed=1.0, yaw_rate=0.0):
    step = se3.action_to_matrix(np.array([0.0, 0.0, speed, 0.0, 0.0, yaw_rate]))
    P = [np.eye(4)]
    for _ in range(n - 1):
        P.append(P[-1] @ step)
    return np.stack(P)


def _perturbed(cfg=None, seed=0) -> PolicyModel:
    torch.manual_seed(seed)
    m = PolicyModel(cfg)
    with torch.no_grad():
        for p in m.head.parameters():
            p.normal_(0, 0.3)
    return m.eval()


def _kitti(root: Path, sids=("0000",), n=24, parked=False):
    """A tiny KITTI-layout folder: 2 moving cars (car 1 accelerates), optionally a parked one, a camera driving
    straight at 1 m/frame; labels in the camera frame (world z = camera z + frame)."""
    for d in ("label_02", "calib", "poses_orbslam3"):
        (root / d).mkdir(parents=True, exist_ok=True)
    P = "721.5 0 609.6 {} 0 721.5 172.9 0 0 0 1 0"
    for sid in sids:
        lines = []
        for f in range(n):
            for tid, (x0, vx, vz) in enumerate([(-3.0, 0.1, 0.5), (4.0, -0.05, 1.2)]):
                x, z = x0 + vx * f, 15 + (vz - 1.0) * f + 0.01 * tid * f * f
                lines.append(f"{f} {tid} Car 0 0 0.0 100 100 200 200 1.5 1.6 4.0 {x:.4f} 1.7 {z:.4f} 0.1")
            if parked:  # standing still in the world: its camera z shrinks by 1 m per frame
                lines.append(f"{f} 2 Car 0 0 0.0 100 100 200 200 1.5 1.6 4.0 6.0000 1.7 {40.0 - f:.4f} 0.1")
        (root / "label_02" / f"{sid}.txt").write_text("\n".join(lines) + "\n")
        (root / "calib" / f"{sid}.txt").write_text(
            f"P0: {P.format(0)}\nP1: {P.format(-387.6)}\nP2: {P.format(44.9)}\nP3: {P.format(-339.5)}\n"
            "R_rect: 1 0 0 0 1 0 0 0 1\nTr_velo_cam: 0 -1 0 0 0 0 -1 0 1 0 0 0\nTr_imu_velo: 1 0 0 0 0 1 0 0 0 0 1 0\n")
        (root / "poses_orbslam3" / f"{sid}.txt").write_text(
            "\n".join(f"1 0 0 0 0 1 0 0 0 0 1 {f * 1.0:.3f}" for f in range(n)) + "\n")
    return root


def _cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    return rc, capsys.readouterr().err


# ============================================================================ the appendix's numbers, pinned
def test_appendix_numbers_are_the_defaults_and_the_shipped_config():
    cfg = PolicyConfig()
    assert SIGMA == (0.90, 0.10, 0.90, 0.10, 0.10, 0.25) and cfg.sigma == SIGMA
    assert (cfg.knn, cfg.history, cfg.blocks, cfg.width, cfg.heads) == (4, 8, 3, 96, 4)
    m = PolicyModel(cfg)
    assert len(m.blocks) == 3 and m.interaction.k == 4 and m.token_proj.out_features == 96
    assert m.parameter_count() == 454_950  # width 96, 3 blocks, SwiGLU 256, paper tokens
    from wamwarp.models.policy import DEFAULT_POLICY_PATH

    shipped = json.loads(DEFAULT_POLICY_PATH.with_suffix(".json").read_text())["config"]
    assert (shipped["knn"], shipped["history"], shipped["blocks"], shipped["width"]) == (4, 8, 3, 96)
    assert tuple(shipped["sigma"]) == SIGMA


def test_sigma_bounds_the_per_step_residual():
    """A saturated head moves the per-step action by exactly ±σ from the CV prior."""
    m = PolicyModel()
    with torch.no_grad():
        m.head[-1].bias.fill_(50.0)
    tracks = {1: ActorTrack(frames=np.arange(6), centers=np.c_[np.arange(6) * 0.5, np.ones(6), 10 + np.arange(6)])}
    batch = collate_samples([build_scene_sample(tracks, _poses(6), 5, m.config)], [1])
    out = m(batch)
    np.testing.assert_allclose((out["per_step"] - batch["prior"])[0].detach().numpy(), np.tile(SIGMA, (2, 1)),
                               atol=1e-6)


def test_knn_sees_exactly_the_four_nearest_actors():
    m = _perturbed()
    torch.manual_seed(3)
    A, D = 7, m.config.width
    x = torch.randn(1, A, D)
    centers = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [4, 0, 0], [5, 0, 0], [6, 0, 0]]])
    valid = torch.ones(1, A, dtype=torch.bool)
    y = m.interaction(x, centers, valid)[0, 0]
    for j, seen in ((4, True), (5, False), (6, False)):  # actor 0's neighbours are 1..4
        x2 = x.clone()
        x2[0, j] += 3.0
        changed = not torch.allclose(m.interaction(x2, centers, valid)[0, 0], y, atol=1e-6)
        assert changed == seen, j


def test_history_window_is_the_latest_eight_observations():
    """The 8th-latest observation enters the tokens; the 10th-latest does not (the 9th only as the 8th's
    velocity baseline)."""
    m = _perturbed()
    frames = np.arange(14)
    centers = np.c_[0.5 * frames, np.full(14, 1.5), 12 + 0.6 * frames]
    poses = _poses(14)
    base = m.predict_actions({1: (frames, centers, None, 1.0)}, poses, 2)[1]
    for back, matters in ((8, True), (10, False)):
        c2 = centers.copy()
        c2[-back] += [0.3, 0.0, 0.2]
        moved = m.predict_actions({1: (frames, c2, None, 1.0)}, poses, 2)[1]
        assert (np.abs(moved - base).max() > 1e-6) == matters, back


# ============================================================================ checkpoint config values
@pytest.mark.parametrize("key, value, message", [
    ("width", 0, "width"), ("width", "96", "width"), ("knn", True, "knn"), ("history", 2.5, "history"),
    ("position_scale", 0, "position_scale"), ("position_scale", float("nan"), "position_scale"),
    ("sigma", [0.9, 0.1, float("nan"), 0.1, 0.1, 0.25], "sigma"), ("sigma", [0.9, 0.1], "sigma"),
    ("sigma", "wide", "sigma"), ("features", "fancy", "features"), ("token_dim", 14, "token_dim"),
    ("max_yaw_rate", -1.0, "max_yaw_rate"),
])
def test_checkpoint_config_values_are_checked(tmp_path, key, value, message):
    p, j = PolicyModel().save(tmp_path / "p.safetensors")
    meta = json.loads(j.read_text())
    meta["config"][key] = value
    j.write_text(json.dumps(meta))  # json writes NaN as NaN, which Python's reader accepts
    with pytest.raises(ValueError, match=rf"p\.json.*{message}"):
        PolicyModel.load(p)


# ============================================================================ train-policy settings
@pytest.mark.parametrize("flags, message", [
    (["--clip", "-1"], "--clip"), (["--clip", "0"], "--clip"), (["--min-lr-ratio", "-5"], "--min-lr-ratio"),
    (["--min-lr-ratio", "2"], "--min-lr-ratio"), (["--stop-after", "-1"], "--stop-after"),
    (["--epochs", "0"], "--epochs"), (["--lr", "nan"], "--lr"), (["--batch-size", "0"], "--batch-size"),
    (["--threads", "0"], "--threads"), (["--seed", "-3"], "--seed"), (["--val-every", "0"], "--val-every"),
    (["--val-sequences", "0099"], "--val-sequences"),
])
def test_train_policy_refuses_bad_settings_by_name(tmp_path, capsys, flags, message):
    data = _kitti(tmp_path / "k")
    rc, err = _cli(capsys, "train-policy", "--data", data, "--sequences", "0000", "--val-sequences", "none",
                   "--out", tmp_path / "o", "--quiet", *flags)
    assert rc == 2 and message in err and "Traceback" not in err
    assert not (tmp_path / "o" / "state.json").exists()


def test_train_policy_refuses_a_file_as_out(tmp_path, capsys):
    data = _kitti(tmp_path / "k")
    (tmp_path / "f").write_text("x")
    rc, err = _cli(capsys, "train-policy", "--data", data, "--sequences", "0000", "--val-sequences", "none",
                   "--out", tmp_path / "f", "--quiet")
    assert rc == 2 and "--out" in err and "is a file" in err


def test_negative_lr_floor_is_refused_by_the_schedule_too():
    from training.schedules import warmup_cosine

    with pytest.raises(ValueError, match="floor"):
        warmup_cosine(5, total_steps=10, warmup_steps=1, peak=1e-3, floor_ratio=-5)


# ============================================================================ resume = the same job only
@pytest.fixture(scope="module")
def _trained_once(tmp_path_factory):
    """A 2-epoch job stopped after epoch 1 (validation on a second sequence), trained once per module."""
    from training.train_policy import TrainConfig, train

    root = tmp_path_factory.mktemp("half")
    data = _kitti(root / "k", sids=("0000", "0001"))
    cfg = TrainConfig(data=str(data), out=str(root / "o"), sequences="0-1", val_sequences="1", epochs=2,
                      batch_size=4, stop_after=1, quiet=True)
    train(cfg)
    return root, cfg


@pytest.fixture()
def half_trained(_trained_once, tmp_path):
    """A private copy of that job (data and state) for a test to resume or damage."""
    import dataclasses
    import shutil

    root, cfg = _trained_once
    shutil.copytree(root, tmp_path / "job")
    return dataclasses.replace(cfg, data=str(tmp_path / "job" / "k"), out=str(tmp_path / "job" / "o"))


def _resume(cfg, **changes):
    import dataclasses

    from training.train_policy import train

    return train(dataclasses.replace(cfg, stop_after=None, resume=True, **changes))


def test_resume_refuses_other_settings_by_name(half_trained):
    with pytest.raises(UsageError, match=r"--lr \(state: 0.0003, now: 0.001\)"):
        _resume(half_trained, lr=1e-3)
    with pytest.raises(UsageError, match="--supervise"):
        _resume(half_trained, supervise="moving")
    with pytest.raises(UsageError, match="--val-sequences"):
        _resume(half_trained, val_sequences="none")


def test_resume_refuses_other_data(half_trained):
    lab = Path(half_trained.data) / "label_02" / "0000.txt"
    lab.write_text(lab.read_text().replace(" 1.7 ", " 1.8 ", 3))
    with pytest.raises(UsageError, match="training data"):
        _resume(half_trained)


@pytest.mark.parametrize("damage, message", [
    (lambda o: (o / "state.json").write_text(json.dumps({**json.loads((o / "state.json").read_text()),
                                                         "epochs_done": 99})), "epochs_done 99"),
    (lambda o: (o / "state.json").write_text("[1, 2]"), "state.json"),
    (lambda o: (o / "state.json").write_text("{trunc"), "state.json"),
    (lambda o: (o / "state.safetensors").write_bytes((o / "state.safetensors").read_bytes()[:1000]),
     "state.safetensors"),
    (lambda o: (o / "state.safetensors").unlink(), "state.safetensors"),
])
def test_resume_refuses_a_damaged_state_by_file(half_trained, damage, message):
    damage(Path(half_trained.out))
    with pytest.raises(UsageError, match=message):
        _resume(half_trained)


def test_a_new_run_does_not_overwrite_a_state(half_trained, capsys):
    rc, err = _cli(capsys, "train-policy", "--data", half_trained.data, "--sequences", "0-1", "--val-sequences",
                   "1", "--out", half_trained.out, "--quiet")
    assert rc == 2 and "--resume" in err


def test_resume_finishes_the_job_and_selects_by_validation(half_trained):
    final = _resume(half_trained)
    log = json.loads((Path(half_trained.out) / "train_log.json").read_text())["epochs"]
    assert [e["epoch"] for e in log] == [1, 2] and all("val" in e for e in log)
    best = min(log, key=lambda e: e["val"]["score"])
    assert final["selected_epoch"] == best["epoch"] and final["validation"]["score"] == best["val"]["score"]
    assert final["train_sequences"] == ["0000"] and final["val_sequences"] == ["0001"]


# ============================================================================ eval-policy input
@pytest.fixture()
def eval_setup(tmp_path):
    data = _kitti(tmp_path / "k", parked=True)
    ckpt, _ = PolicyModel().save(tmp_path / "ck" / "policy.safetensors")
    return data, ckpt


@pytest.mark.parametrize("flags, message", [
    (["--batch", "-5"], "--batch"), (["--batch", "0"], "--batch"), (["--horizons", "500"], "--horizons"),
    (["--threads", "0"], "--threads"),
])
def test_eval_policy_refuses_bad_flags_by_name(eval_setup, capsys, flags, message):
    data, ckpt = eval_setup
    rc, err = _cli(capsys, "eval-policy", "--ckpt", ckpt, "--data", data, "--sequences", "0000", "--quiet", *flags)
    assert rc == 2 and message in err and "Traceback" not in err


def test_eval_policy_refuses_a_folder_as_json(eval_setup, capsys, tmp_path):
    data, ckpt = eval_setup
    rc, err = _cli(capsys, "eval-policy", "--ckpt", ckpt, "--data", data, "--sequences", "0000", "--quiet",
                   "--json", tmp_path)
    assert rc == 2 and "--json" in err and "folder" in err


def test_eval_groups_moving_ego_ade_fde(eval_setup):
    """CV on the fake scene: car 1 accelerates (CV error 0.01·k(k+1) at k), car 0 and the parked car are exact;
    the parked car is not 'moving'; the ego drives at constant speed (CV exact, zero-motion error k)."""
    from training.eval_policy import evaluate

    data, ckpt = eval_setup
    res = evaluate(PolicyModel.load(ckpt), data, ["0000"], [1, 3])
    for h in (1, 3):
        e = res["horizons"][str(h)]
        err = [0.01 * k * (k + 1) for k in range(1, h + 1)]  # car 1
        mv, al, ego = e["cv"]["moving_objects"], e["cv"]["all_objects"], e["cv"]["ego"]
        assert mv["fde_m"] == pytest.approx(err[-1] / 2, rel=2e-3) and mv["ade_m"] == pytest.approx(
            np.mean(err) / 2, rel=2e-3)
        assert al["fde_m"] == pytest.approx(err[-1] / 3, rel=2e-3) and al["n"] == mv["n"] * 3 // 2
        assert ego["fde_m"] < 1e-6 and e["zero"]["ego"]["fde_m"] == pytest.approx(h, abs=1e-6)
        assert e["zero"]["ego"]["ade_m"] == pytest.approx((h + 1) / 2, abs=1e-6) and ego["n"] == e["cv"]["n_ego"]
        assert e["cv"]["object_ade_m"] == pytest.approx(al["fde_m"], abs=1e-5)  # the original key: error at h
        for g in ("moving_objects", "ego"):  # the untrained policy is CV
            assert e["policy"][g]["ade_m"] == pytest.approx(e["cv"][g]["ade_m"], abs=1e-5)


# ============================================================================ dynamic-only supervision
def test_supervise_moving_drops_standing_actors_but_keeps_the_ego(tmp_path):
    from training.policy_data import build_samples, load_sequence
    from training.train_policy import make_batch

    seq = load_sequence(_kitti(tmp_path / "k", parked=True), "0000")
    s = build_samples(seq, PolicyConfig())[10]
    parked = s.scene.actor_ids.index(2)
    assert not s.scene.moving()[parked] and s.scene.moving()[s.scene.actor_ids.index(0)]
    every = make_batch([s], [2])["supervised"][0]
    moving = make_batch([s], [2], supervise="moving")["supervised"][0]
    assert bool(every[parked]) and not bool(moving[parked])
    assert bool(moving[0]) and s.scene.is_ego[0]  # the ego row
    assert int(every.sum()) - int(moving.sum()) == 1


# ============================================================================ "motion" features
def _motion_cfg():
    return PolicyConfig(features="motion", token_dim=FEATURE_SETS["motion"])


def test_motion_features_velocity_change_age_and_yaw_rate():
    cfg = _motion_cfg()
    poses = _poses(12, speed=1.0, yaw_rate=0.03)
    frames = np.arange(12)
    straight = np.c_[0.4 * frames, np.full(12, 1.5), 10 + 0.8 * frames]  # constant world velocity
    sc = build_scene_sample({5: ActorTrack(frames=frames, centers=straight)}, poses, 11, cfg)
    ego, car = sc.tokens[0], sc.tokens[1]
    np.testing.assert_allclose(ego[:, 12], np.arange(7, -1, -1) / 8)  # age (t − frame) / 8
    np.testing.assert_allclose(ego[:, 13], 0.03 / cfg.yaw_rate_scale, rtol=1e-5)  # camera yaw rate
    np.testing.assert_allclose(car[:, 9:12], 0.0, atol=1e-5)  # no velocity change
    np.testing.assert_allclose(car[:, :9], build_scene_sample({5: ActorTrack(frames=frames, centers=straight)},
                                                              poses, 11, PolicyConfig()).tokens[1], atol=1e-6)
    assert PolicyModel(cfg).parameter_count() == 454_950 + 5 * 96  # only the token projection grows


@pytest.mark.parametrize("features", ["motion", "motion-fit"])
def test_motion_features_mirror_consistently(features):
    from training.policy_data import PolicySample
    from training.train_policy import make_batch

    cfg = PolicyConfig(features=features, token_dim=FEATURE_SETS[features])
    poses = _poses(14, speed=1.0, yaw_rate=0.02)
    frames = np.arange(14)
    curve = np.c_[3 * np.sin(0.08 * frames), np.full(14, 1.5), 10 + 1.1 * frames + 0.02 * frames**2]
    S = np.diag([-1.0, 1.0, 1.0, 1.0])

    def sample(c, P):
        tracks = {1: ActorTrack(frames=frames, centers=c)}
        sc = build_scene_sample(tracks, P, 9, cfg)
        tg = teacher_targets(sc, tracks, P, 9, [1, 2, 3, 4, 5], cfg)
        return PolicySample("x", 9, sc, tg["per_step"].astype(np.float32), tg["action"],
                            tg["dim_mask"].astype(np.float32), tg["supervised"], np.ones(2, np.float32), 4)

    a = make_batch([sample(curve, poses)], [3], np.array([True]))
    b = make_batch([sample(curve * [-1.0, 1, 1], S @ poses @ S)], [3])
    assert float(a["tokens"][0, :, :, 13].abs().max()) > 0.1  # the yaw-rate feature is exercised
    if features == "motion-fit":  # the fit's lateral terms are exercised (their sign flips)
        assert float(a["tokens"][0, 1, :, 20].abs().max()) > 0.01 and float(a["tokens"][0, 1, :, 14].abs().max()) > 0.01
    for k in ("tokens", "centers", "prior", "u_target"):
        torch.testing.assert_close(a[k], b[k], atol=1e-5, rtol=1e-5)


# ============================================================================ "motion-fit" features
def test_motion_fit_features_recover_velocity_acceleration_and_label_offsets():
    from wamwarp.models.policy import quadratic_fit_features

    cfg = PolicyConfig(features="motion-fit", token_dim=FEATURE_SETS["motion-fit"])
    frames = np.arange(12)
    acc = np.array([0.02, 0.0, -0.03])  # m/frame²
    v0 = np.array([0.3, 0.0, 0.9])
    quad = np.array([1.0, 1.5, 12.0]) + frames[:, None] * v0 + 0.5 * frames[:, None] ** 2 * acc
    poses = _poses(12)
    sc = build_scene_sample({3: ActorTrack(frames=frames, centers=quad)}, poses, 11, cfg)
    car = sc.tokens[1].astype(np.float64)
    np.testing.assert_allclose(car[:, 14:17], 0.0, atol=1e-4)  # on the smooth track: no label offset
    v_fit, v_last = v0 + 11 * acc, v0 + 10.5 * acc  # v(τ = 0) and the last difference quotient (midpoint)
    np.testing.assert_allclose(car[-1, 17:20] * cfg.accel_scale, v_fit - v_last, atol=1e-5)
    np.testing.assert_allclose(car[:, 20:23] * cfg.accel_scale, np.tile(acc, (8, 1)), atol=1e-5)
    np.testing.assert_allclose(car[:, :14], build_scene_sample({3: ActorTrack(frames=frames, centers=quad)}, poses,
                                                               11, _motion_cfg()).tokens[1], atol=1e-6)
    # a jittered latest label shows as its offset from the fit: its least-squares share (1 − leverage)
    jit = quad.copy()
    jit[-1] += [0.0, 0.05, 0.0]
    off = build_scene_sample({3: ActorTrack(frames=frames, centers=jit)}, poses, 11, cfg).tokens[1, -1, 14:17]
    tau = np.arange(-7.0, 1.0)
    X = np.c_[np.ones(8), tau, tau**2 / 2]
    leverage = (X @ np.linalg.solve(X.T @ X, X.T))[-1, -1]
    assert off[1] * cfg.accel_scale == pytest.approx(0.05 * (1 - leverage), rel=1e-4)
    assert abs(off[0]) < 1e-4 and abs(off[2]) < 1e-4
    # the ego's fit is of its camera centres: a camera braking at 0.05 m/frame² has a = (0, 0, −0.05)
    P = [np.eye(4)]
    for k in range(1, 12):
        step = np.eye(4)
        step[2, 3] = 1.0 - 0.05 * (k - 0.5)
        P.append(P[-1] @ step)
    ego = build_scene_sample({}, np.stack(P), 11, cfg).tokens[0]
    np.testing.assert_allclose(ego[:, 20:23] * cfg.accel_scale, np.tile([0, 0, -0.05], (8, 1)), atol=1e-5)
    # short windows: two observations fit a line (no acceleration), one has no fit
    off2, dv2, a2 = quadratic_fit_features(np.array([4, 6]), np.array([[0.0, 0, 0], [1.0, 0, 2.0]]),
                                           np.array([0.5, 0, 1.0]))
    np.testing.assert_allclose(off2, 0, atol=1e-12)
    np.testing.assert_allclose(dv2, 0, atol=1e-12)  # the line's slope (0.5, 0, 1) is the latest velocity
    assert not a2.any() and not any(x.any() for x in quadratic_fit_features(np.array([3]), np.ones((1, 3)),
                                                                            np.ones(3)))
    assert PolicyModel(cfg).parameter_count() == 454_950 + 14 * 96  # only the token projection grows
    with pytest.raises(ValueError, match="token_dim"):
        PolicyConfig(features="motion-fit", token_dim=14)


# ============================================================================ one heading convention
def test_one_heading_definition_and_callers_may_pass_headings():
    from wamwarp.perception.lifting import heading_of

    assert heading_of is se3.heading_of
    assert se3.heading_of((1.0, 0, 0)) == 0.0 and se3.heading_of((0, 0, 1.0)) == pytest.approx(-math.pi / 2)
    # a turning car: passing its rotation_y headings gives the actions of the tangent-derived ones
    m = _perturbed()
    frames = np.arange(12)
    ang = 0.05 * frames
    centers = np.c_[20 * (1 - np.cos(ang)), np.full(12, 1.5), 20 * np.sin(ang)]  # circle, 1 m/frame
    fwd = np.c_[np.sin(ang), np.zeros(12), np.cos(ang)]
    poses = _poses(12)
    derived = m.predict_actions({1: (frames, centers, None, 1.0)}, poses, 3)[1]
    passed = m.predict_actions({1: (frames, centers, se3.heading_of(fwd), 1.0)}, poses, 3)[1]
    np.testing.assert_allclose(passed, derived, atol=3e-3)  # tangent of the chord ≈ tangent of the circle
    cv_yaw = PolicyModel().predict_actions({1: (frames, centers, se3.heading_of(fwd), 1.0)}, poses, 3)[1][5]
    assert cv_yaw == pytest.approx(3 * 0.05, abs=1e-4)  # the passed headings turn it the right way
    flipped = PolicyModel().predict_actions({1: (frames, centers, -se3.heading_of(fwd), 1.0)}, poses, 3)[1][5]
    assert flipped == pytest.approx(-3 * 0.05, abs=1e-4)  # (another sense of rotation would be caught)
