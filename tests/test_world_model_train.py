"""train-world / eval-world on a tiny synthetic sequence: the loss terms, 2-process data parallel (identical
weights on both ranks, equal to one process), resume with a fingerprint check, the eval JSON schema, bad input."""

import argparse
import json
import math
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from wamwarp.errors import UsageError
from wamwarp.models.world_model import WorldModel

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory):
    from wamwarp.data.synthetic import SynthConfig, generate_sequence, write_sequence

    out = tmp_path_factory.mktemp("synth")
    seq = generate_sequence(SynthConfig(frames=4, width=320, height=96, seed=7, vehicles=3, parked=2,
                                        antialias_samples=1))
    write_sequence(seq, out, 0)
    return out


def _args(data, out, **kw):
    from training.train_world import add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    argv = ["--data", str(data), "--out", str(out), "--epochs", "1", "--max-prefixes", "2", "--batch-size", "2",
            "--horizons", "1,2", "--stride", "4", "--lr", "1e-3"]
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}"] + ([] if v is True else [str(v)])
    return p.parse_args(argv)


def _weights(path):
    return WorldModel.load(path).state_dict()


def test_prefix_targets_and_loss_terms(synth_dir):
    from training.train_world import LOSS_WEIGHTS, prefix_loss
    from training.world_data import category_group, load_sequences, make_prefix

    assert LOSS_WEIGHTS == {"photo": 1.0, "miss": 0.2, "splat": 0.5, "center": 0.5, "anchor": 0.05}
    seq = load_sequences(synth_dir)[0]
    pre = make_prefix(seq, 1, (1, 2), stride=2)
    assert pre.state.objects and all(o.splat_count >= 2 for o in pre.state.objects)
    assert any(category_group(o.category) != "vehicle" for o in pre.state.objects)  # W's twists get a gradient
    torch.manual_seed(0)
    model = WorldModel()
    loss, terms = prefix_loss(model, pre)
    assert torch.isfinite(loss) and loss.requires_grad
    # at init W is the rigid step: its mean displacement is exactly the teacher translation
    assert terms["center"] < 1e-4 and terms["photo"] > 0 and 0 <= terms["miss"] <= 1
    loss.backward()
    assert model.twist_mlp[-1].weight.grad.abs().max() > 0


def test_two_process_data_parallel_matches_one_process(synth_dir, tmp_path):
    from training.train_world import run

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out2 = tmp_path / "two"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-addr", "127.0.0.1",
           "--master-port", str(port), "-m", "training.train_world", "--data", str(synth_dir), "--out", str(out2),
           "--epochs", "1", "--max-prefixes", "2", "--batch-size", "2", "--horizons", "1,2", "--stride", "4",
           "--lr", "1e-3"]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    log = json.loads((out2 / "train_log.json").read_text())
    assert log["world_size"] == 2 and log["rank_max_weight_diff"] == 0.0
    run(_args(synth_dir, tmp_path / "one"))
    w1, w2 = _weights(tmp_path / "one"), _weights(out2)
    init = WorldModel().state_dict()
    moved = max(float((w1[k] - init[k]).abs().max()) for k in w1)
    assert moved > 1e-4  # the step did change the weights
    for k in w1:  # same update up to the summation order of the gradients (dropout differs per rank: off here)
        assert torch.allclose(w1[k], w2[k], atol=2e-4), k


def test_resume_continues_the_same_job_and_refuses_another(synth_dir, tmp_path):
    from training.train_world import run

    full, part = tmp_path / "full", tmp_path / "part"
    run(_args(synth_dir, full, epochs=2))
    run(_args(synth_dir, part, epochs=2, stop_after=1))
    assert json.loads((part / "state.json").read_text())["epochs_done"] == 1
    run(_args(synth_dir, part, epochs=2, resume=True))
    a, b = _weights(full), _weights(part)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    with pytest.raises(UsageError, match="another job"):
        run(_args(synth_dir, part, epochs=2, resume=True, lr=2e-3))
    with pytest.raises(UsageError, match="no training state"):
        run(_args(synth_dir, tmp_path / "empty", resume=True))


def test_eval_world_schema_and_identity_model(synth_dir, tmp_path):
    from training.eval_world import evaluate

    torch.manual_seed(0)
    res = evaluate(WorldModel(), synth_dir, (1, 2), stride=4)
    assert set(res["horizons"]) == {"1", "2"}
    keys = {"world_model_epe_m", "rigid_epe_m", "world_model_psnr", "rigid_psnr", "center_error_m", "n_splats",
            "n_objects"}
    for h in ("1", "2"):
        assert set(res["horizons"][h]) == {"vehicle", "two_wheeler", "person"}
        for g, r in res["horizons"][h].items():
            assert keys <= set(r)
            if r["n_splats"]:  # an untrained W is the rigid step: identical numbers
                assert r["world_model_epe_m"] == r["rigid_epe_m"] and r["world_model_psnr"] == r["rigid_psnr"]


def test_cli_bad_input(tmp_path):
    from wamwarp.cli import main

    assert main(["train-world", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert main(["eval-world", "--ckpt", str(tmp_path / "nope"), "--data", str(tmp_path), "--json",
                 str(tmp_path / "x.json")]) == 2
    (tmp_path / "d").mkdir()
    assert main(["train-world", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"),
                 "--horizons", "0"]) == 2
    assert main(["train-world", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"),
                 "--anchor-weight", "-1"]) == 2
    assert main(["train-world", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"),
                 "--center-weight", "nan"]) == 2


def test_center_weight_scales_only_the_centre_term(synth_dir):
    from training.train_world import LOSS_WEIGHTS, prefix_loss
    from training.world_data import load_sequences, make_prefix

    pre = make_prefix(load_sequences(synth_dir)[0], 1, (2,), stride=2)
    torch.manual_seed(0)
    model = WorldModel().eval()  # no dropout: the two evaluations see the same function
    with torch.no_grad():
        model.twist_mlp[-1].bias.fill_(0.5)  # non-zero part twists: the articulated objects' centres move off t_a
    loss, terms = prefix_loss(model, pre, photometric=False)
    loss0, terms0 = prefix_loss(model, pre, photometric=False, center_weight=0.0)
    assert terms["center"] > 1e-3 and terms0 == terms
    assert abs(float(loss - loss0) - LOSS_WEIGHTS["center"] * terms["center"]) < 1e-6


def test_splat_loss_weights_each_object_equally():
    from training.train_world import charbonnier_w, splat_loss

    # object 0: 3 splats off by 1 m; object 1: 1 splat exact → mean over objects (1·3 + 0)/2 per splat-sum
    pred = torch.tensor([[1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [0, 0, 0]], dtype=torch.float64)
    dest = torch.zeros(4, 3, dtype=torch.float64)
    conf = torch.tensor([1.0, 1.0, 0.5, 1.0], dtype=torch.float64)
    obj = torch.tensor([0, 0, 0, 1])
    rho = charbonnier_w(pred - dest)
    want = 0.5 * ((conf[:3] * rho[:3]).sum() / conf[:3].sum() + rho[3])
    assert torch.allclose(splat_loss(pred, dest, conf, obj), want)
    # all correspondences pooled (the appendix's formula) would weigh object 0 three times as much
    pooled = (conf * rho).sum() / conf.sum()
    assert not torch.allclose(splat_loss(pred, dest, conf, obj), pooled)
    # an object with no confident correspondence does not count
    conf0 = torch.tensor([1.0, 1.0, 1.0, 0.0], dtype=torch.float64)
    assert torch.allclose(splat_loss(pred, dest, conf0, obj), rho[:3].mean())


def test_wheel_splats_follow_the_hub_not_the_spin():
    from training.world_data import SequenceData, symmetric_target_part

    seq = SequenceData("0000", Path("."), None, np.zeros((0, 1, 1, 2)), {}, {},
                       {3: ["frame", "wheel_front", "wheel_rear", "leg_left", "leg_right"], 4: ["torso", "leg_left"]})
    assert [symmetric_target_part(seq, 3, k) for k in range(5)] == [0, 0, 0, 3, 4]
    assert [symmetric_target_part(seq, 4, k) for k in range(2)] == [0, 1]


def test_part_images_label_every_articulated_splat_exactly(synth_dir):
    """With the rendered part images the splats of an articulated object get their block's part (q = 1 for all
    but blocks on a part boundary), and that label agrees with the flow match wherever both are unambiguous;
    without them (a folder written before part images) the flow match leaves many splats ambiguous."""
    from training.world_data import _part_labels, category_group, load_sequences, make_prefix

    seq = load_sequences(synth_dir)[0]
    assert seq.part_image is not None and seq.part_image.shape == seq.folder.depth.shape
    pre = make_prefix(seq, 1, (1,), stride=2)
    exact = _part_labels(seq, pre.state, 1, 2)
    images, seq.part_image = seq.part_image, None
    by_flow = _part_labels(seq, pre.state, 1, 2)
    seq.part_image = images
    n_art = n_sure = n_flow_sure = 0
    for o in pre.state.objects:
        if category_group(o.category) == "vehicle":
            continue
        (label, q), (flow_label, flow_q) = exact[o.id], by_flow[o.id]
        both = (flow_q == 1) & (q == 1)
        assert (label[both] == flow_label[both]).all()
        n_art, n_sure, n_flow_sure = n_art + len(q), n_sure + int((q == 1).sum()), n_flow_sure + int((flow_q == 1).sum())
    print("articulated splats", n_art, "unambiguous: part images", n_sure, "flow match", n_flow_sure)
    assert n_art > 0 and n_sure > 1.5 * n_flow_sure


def test_block_parts_takes_the_majority_of_the_splats_own_block():
    from training.world_data import _block_parts

    part = np.array([[0, 0, 1, 1, 2, 2],
                     [0, 0, 1, 2, 2, 2],
                     [3, 3, -1, -1, 1, 1],
                     [3, 0, -1, -1, 1, 1]], np.int16)
    own = np.ones(part.shape, bool)
    own[2:, 4:] = False  # another object in front
    # the lift's stride-2 block centres are pixel corners: (bx + 0.5)·2, (by + 0.5)·2
    uv = np.array([[1.0, 1.0], [3.0, 1.0], [5.0, 1.0], [1.0, 3.0], [3.0, 3.0], [5.0, 3.0]])
    label, q = _block_parts(part, own, uv, 2, 4)
    np.testing.assert_array_equal(label, [0, 1, 2, 3, -1, -1])
    np.testing.assert_array_equal(q, [1.0, 0.5, 1.0, 0.5, 1.0, 1.0])
    label, q = _block_parts(part, own, uv, 2, 3)  # a part index beyond the object's parts is not a vote
    np.testing.assert_array_equal(label[3], 0)
    label, q = _block_parts(part, own, np.array([[0.4, 0.2], [5.9, 3.9]]), 1, 4)  # stride 1: the pixel itself
    np.testing.assert_array_equal(label, [0, -1])


def test_teacher_action_moves_rigid_bodies_exactly_and_geometry_only_loss(synth_dir):
    from training.train_world import LOSS_WEIGHTS, prefix_loss
    from training.world_data import category_group, load_sequences, make_prefix
    from wamwarp import Engine

    seq = load_sequences(synth_dir)[0]
    vid = next(k for k, c in seq.categories.items() if c == "Car" and k in seq.parts)
    c, s_ = np.cos(0.3), np.sin(0.3)
    turn = np.array([[c, 0, s_], [0, 1, 0], [-s_, 0, c]])  # yaw about the world's vertical y axis
    seq.parts[vid] = seq.parts[vid].copy()
    seq.parts[vid][3, 0, :3, :3] = turn @ seq.parts[vid][3, 0, :3, :3]  # the car turns 0.3 rad from t = 1 to 3
    pre = make_prefix(seq, 1, (2,), stride=4)
    tg = pre.targets[0]
    assert abs(tg.actions[vid][5]) > 0.2
    moved = Engine(world_model=None).step(pre.state, tg.actions, 2).dynamic.means.numpy().astype(np.float64)
    vehicles = [o for o in pre.state.objects if category_group(o.category) == "vehicle"]
    assert vehicles
    for o in vehicles:  # the teacher is the centre's motion under the body's: rigid transport is exact
        sl = slice(o.splat_start, o.splat_start + o.splat_count)
        assert np.abs(moved[sl] - tg.dest[sl]).max() < 1e-4
    assert any(np.abs(tg.dest - pre.state.dynamic.means.numpy()).max(1) > 0.05)  # things do move
    torch.manual_seed(0)
    model = WorldModel()
    loss, terms = prefix_loss(model, pre, photometric=False)
    assert terms["photo"] == 0 and terms["miss"] == 0
    assert abs(float(loss.detach()) - LOSS_WEIGHTS["splat"] * terms["splat"] - LOSS_WEIGHTS["center"] * terms["center"]) < 1e-6
    loss.backward()
    # only vehicles at this stride: K = 1 is the rigid fallback, so the twist decoder learns nothing from them
    assert all(category_group(o.category) == "vehicle" for o in pre.state.objects)
    assert model.twist_mlp[-1].weight.grad is None or model.twist_mlp[-1].weight.grad.abs().max() == 0
    assert model.appearance_head[-1].weight.grad is None or model.appearance_head[-1].weight.grad.abs().max() == 0


def test_local_attention_init_makes_part_assignment_local_and_keeps_identity():
    """At the plain random init w_ik is near uniform (the saddle the docs describe); localise_attention makes
    each splat prefer its nearest part seed while the zero decoder still gives exactly the action."""
    from training.train_world import localise_attention
    from wamwarp import se3
    from wamwarp.models.world_model import ObjectBatch

    g = torch.Generator().manual_seed(3)
    n = 120
    means = torch.randn(n, 3, generator=g, dtype=torch.float64) * torch.tensor([0.2, 0.8, 0.15], dtype=torch.float64)
    a = torch.tensor([[0.3, 0.0, 0.1, 0.0, 0.0, 0.05]], dtype=torch.float64)
    M = se3.action_to_matrix(a)
    bt = ObjectBatch(means=means, rotations=torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64).expand(n, 4),
                     log_scales=torch.full((n, 3), -3.0, dtype=torch.float64),
                     opacity_logits=torch.zeros(n, dtype=torch.float64), sh_dc=torch.zeros(n, 3, dtype=torch.float64),
                     splat_object=torch.zeros(n, dtype=torch.long), action_R=M[:, :3, :3], action_t=M[:, :3, 3],
                     h=torch.tensor([3.0], dtype=torch.float64), n_parts=torch.tensor([5]))
    sharp = []
    for per_m in (0.0, 10.0):
        torch.manual_seed(0)
        m = WorldModel().double()
        localise_attention(m, per_m)
        m.eval()
        with torch.no_grad():
            out = m(bt)
        w = out.part_weights[:, :5]
        assert torch.allclose(w.sum(1), torch.ones(n, dtype=torch.float64))
        d = torch.cdist(means - means.mean(0), out.part_seeds)  # [n, 5]
        sharp.append(float(w.max(1).values.mean()))
        if per_m:
            # the heaviest part is the nearest seed for most splats
            assert float((w.argmax(1) == d.argmin(1)).double().mean()) > 0.8
        assert torch.allclose(out.trans, bt.action_t.expand(n, 3), atol=1e-12)  # identity residual at init
    assert sharp[0] < 0.35 < 0.6 < sharp[1]
    with pytest.raises(UsageError):
        localise_attention(WorldModel(), -1.0)


def test_splat_eps_and_one_horizon_options(synth_dir, tmp_path):
    from training.train_world import charbonnier_w, run

    z = torch.tensor([[0.01, 0.0, 0.0]], dtype=torch.float64)
    # the paper's ε ≈ L1; a 0.1 m ε is quadratic for a 1 cm error
    assert abs(float(charbonnier_w(z)) - (0.01 + 2e-6)) < 1e-9
    assert abs(float(charbonnier_w(z, 0.1)) - (math.sqrt(0.01 ** 2 + 0.01) + 0.2)) < 1e-12
    run(_args(synth_dir, tmp_path / "oh", geometry_only=True, one_horizon=True, splat_eps=0.1, local_attention=10))
    log = json.loads((tmp_path / "oh" / "train_log.json").read_text())
    assert log["training"]["one_horizon"] and log["training"]["splat_eps"] == 0.1
    assert log["training"]["local_attention"] == 10
    with pytest.raises(UsageError):
        run(_args(synth_dir, tmp_path / "bad", splat_eps=0))


def test_init_starts_from_a_checkpoint_and_is_part_of_the_job(synth_dir, tmp_path):
    from training.train_world import run

    torch.manual_seed(3)
    start = WorldModel()
    with torch.no_grad():
        start.twist_mlp[-1].bias.fill_(0.05)
    start.save(tmp_path / "start.safetensors")
    run(_args(synth_dir, tmp_path / "ft", geometry_only=True, init=tmp_path / "start.safetensors", lr=1e-12))
    tuned = _weights(tmp_path / "ft" / "world_model.safetensors")
    for k, v in start.state_dict().items():  # a vanishing learning rate: the start's weights, not a fresh W's
        assert torch.allclose(tuned[k], v, atol=1e-6), k
    log = json.loads((tmp_path / "ft" / "train_log.json").read_text())
    assert log["training"]["init"] == str(tmp_path / "start.safetensors")
    # resuming the job from another starting checkpoint is another job: refused
    with torch.no_grad():
        start.twist_mlp[-1].bias.fill_(0.06)
    start.save(tmp_path / "start.safetensors")
    with pytest.raises(UsageError, match="another job"):
        run(_args(synth_dir, tmp_path / "ft", geometry_only=True, init=tmp_path / "start.safetensors", lr=1e-12,
                  resume=True))
    with pytest.raises(UsageError, match="--init"):
        run(_args(synth_dir, tmp_path / "bad", init=tmp_path / "missing.safetensors"))
