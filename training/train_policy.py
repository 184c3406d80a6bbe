"""``wamwarp train-policy``: train π on KITTI-tracking trajectories (paper, implementation details).

AdamW, lr 3e-4, batch 16 samples, 40 epochs, 1.5 epochs of linear warm-up, cosine decay to 0.1 × lr, gradient
clipping at 5. An *epoch* is one pass over every (sequence, frame t) sample of the training sequences
(``training.policy_data``), in an order and with one horizon h ∈ {1, …, min(5, N−1−t)} per sample drawn from
``numpy.random.default_rng([seed, epoch])`` — so each epoch is reproducible on its own and a resumed run follows the
same path. Seeded, deterministic torch kernels, a fixed thread count.

Writes into ``--out``: ``policy.safetensors`` + ``policy.json`` (the final model, loadable with
``PolicyModel.load``), ``state.safetensors`` + ``state.json`` (model + optimiser after the last finished epoch, for
``--resume``), ``train_log.json``; all written atomically.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from wamwarp.models.policy import PolicyConfig, PolicyModel, collate_samples, policy_loss, residual_targets

from .schedules import warmup_cosine

__all__ = ["add_arguments", "run", "make_batch", "train"]


def add_arguments(p) -> None:
    p.add_argument("--data", required=True, help="KITTI tracking 'training' folder (label_02, calib, poses_orbslam3)")
    p.add_argument("--sequences", default="0000-0012", help="training sequences, e.g. 0000-0012 or 0,2,5-7")
    p.add_argument("--out", required=True, help="output folder for checkpoints and the log")
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--weight-decay", type=float, default=0.01)
    p.add_argument("--warmup-epochs", type=float, default=1.5)
    p.add_argument("--min-lr-ratio", type=float, default=0.1)
    p.add_argument("--clip", type=float, default=5.0, help="gradient-norm clip")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--resume", action="store_true", help="continue from --out/state.safetensors")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--mirror", action="store_true",
                   help="left-right mirror augmentation (each sample reflected x ↦ −x with probability 1/2); off by "
                        "default: on 0013-0015 it left objects unchanged and made the ego worse")
    p.add_argument("--extra-data", default=None, metavar="ROOT",
                   help="an optional second KITTI-layout 'training' folder, e.g. written by `wamwarp synth` "
                        "(labels, calib, poses/), whose sequences are added to the training samples")
    p.add_argument("--extra-sequences", default=None, metavar="SPEC",
                   help="sequences of --extra-data (default: all it holds)")
    p.add_argument("--stop-after", type=int, default=None, metavar="EPOCHS",
                   help="stop (resumably) once this many epochs are done, e.g. to train in chunks with --resume")


_MIRROR_TOKEN_DIMS = [0, 3]  # x of the centre and of the velocity (ν is a magnitude: unchanged)
_MIRROR_ACTION_DIMS = [0, 3, 5]  # S·M·S with S = diag(−1, 1, 1): dx, roll and yaw change sign


def make_batch(samples, horizons, mirror=None) -> dict[str, torch.Tensor]:
    """Collate samples with one horizon each and attach the teacher: ``u_target``, ``dim_mask``, ``confidence``,
    ``supervised`` ([B, A, ...], the residual of Φ_h⁻¹(teacher) against the CV prior, paper Eq. normalized-action).

    ``mirror`` [B] bool (optional): reflect those samples left↔right (x ↦ −x in the canonical / camera frame),
    which maps a scene and its teacher to another physically valid scene and teacher (the augmentation)."""
    batch = collate_samples([s.scene for s in samples], horizons)
    B, A = batch["actor_valid"].shape
    per_step = torch.zeros(B, A, 6)
    dim_mask = torch.zeros(B, A, 6)
    sup = torch.zeros(B, A, dtype=torch.bool)
    conf = torch.zeros(B, A)
    for b, (s, h) in enumerate(zip(samples, horizons)):
        n = len(s.scene.actor_ids)
        per_step[b, :n] = torch.from_numpy(s.per_step[h - 1])
        dim_mask[b, :n] = torch.from_numpy(s.dim_mask[h - 1])
        sup[b, :n] = torch.from_numpy(s.supervised[h - 1])
        conf[b, :n] = torch.from_numpy(s.confidence)
    sup &= batch["has_prior"]  # single-observation actors take the CV fallback: nothing to learn
    if mirror is not None and bool(np.any(mirror)):
        sgn = torch.where(torch.as_tensor(np.asarray(mirror, dtype=bool)), -1.0, 1.0)
        tok = torch.ones(9)
        tok[_MIRROR_TOKEN_DIMS] = -1
        act = torch.ones(6)
        act[_MIRROR_ACTION_DIMS] = -1
        flip_t = torch.where(sgn[:, None] < 0, tok, torch.ones(9))  # [B, 9]
        flip_a = torch.where(sgn[:, None] < 0, act, torch.ones(6))  # [B, 6]
        batch["tokens"] = batch["tokens"] * flip_t[:, None, None]
        batch["centers"] = batch["centers"] * flip_t[:, None, :3]
        batch["prior"] = batch["prior"] * flip_a[:, None]
        per_step = per_step * flip_a[:, None]
    batch["u_target"] = residual_targets(per_step, batch["prior"], PolicyConfig().sigma)
    batch["dim_mask"] = dim_mask
    batch["supervised"] = sup
    batch["confidence"] = conf
    return batch


def _epoch_plan(samples, seed: int, epoch: int, batch_size: int, mirror: bool):
    rng = np.random.default_rng([seed, epoch])
    order = rng.permutation(len(samples))
    hs = np.array([rng.integers(1, samples[i].max_h + 1) for i in order])
    flips = rng.random(len(order)) < 0.5 if mirror else np.zeros(len(order), dtype=bool)
    return [(order[i:i + batch_size], hs[i:i + batch_size], flips[i:i + batch_size])
            for i in range(0, len(order), batch_size)]


def _optimizer_tensors(opt) -> dict[str, torch.Tensor]:
    sd = opt.state_dict()
    out = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            out[f"state.{pid}.{k}"] = torch.as_tensor(v).clone()
    return out


def _load_optimizer(opt, tensors, path):
    sd = opt.state_dict()
    state = {}
    for key, v in tensors.items():
        if not key.startswith("opt/"):
            continue
        _, pid, name = key[4:].split(".", 2)
        state.setdefault(int(pid), {})[name] = v
    if set(state) != set(range(len(sd["param_groups"][0]["params"]))):
        raise ValueError(f"{path}: optimiser state does not match the model")
    sd["state"] = state
    opt.load_state_dict(sd)


def _save_state(out: Path, model, opt, epoch: int, meta: dict) -> None:
    from safetensors.torch import save_file

    from wamwarp._io import atomic_write_text

    tensors = {f"model/{k}": v.detach().contiguous() for k, v in model.state_dict().items()}
    tensors.update({f"opt/{k}": v.contiguous() for k, v in _optimizer_tensors(opt).items()})
    tmp = out / "state.safetensors.tmp"
    save_file(tensors, str(tmp))
    tmp.replace(out / "state.safetensors")
    atomic_write_text(out / "state.json", json.dumps({**meta, "epochs_done": epoch}, indent=2) + "\n")


class _Progress:
    """A one-line progress bar on stderr (no dependency)."""

    def __init__(self, total: int, quiet: bool):
        self.total, self.quiet, self.t0 = total, quiet, time.time()

    def update(self, done: int, text: str) -> None:
        if self.quiet:
            return
        frac = done / max(1, self.total)
        bar = "#" * int(30 * frac)
        el = time.time() - self.t0
        eta = el / max(frac, 1e-9) - el
        sys.stderr.write(f"\r[{bar:<30}] {done}/{self.total} {text} {el:5.0f}s eta {eta:4.0f}s ")
        sys.stderr.flush()

    def close(self):
        if not self.quiet:
            sys.stderr.write("\n")


def train(args) -> dict:
    from .policy_data import load_samples, parse_sequences

    torch.manual_seed(args.seed)
    torch.set_num_threads(max(1, args.threads))
    torch.use_deterministic_algorithms(True)
    if args.epochs < 1 or args.batch_size < 1:
        raise ValueError("--epochs and --batch-size must be ≥ 1")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sids = parse_sequences(args.sequences)
    cfg = PolicyConfig()
    t_load = time.time()
    samples, _ = load_samples(args.data, sids, cfg)
    extra_sids = []
    if getattr(args, "extra_data", None):
        from wamwarp.data.kitti import KittiTracking

        extra_sids = (parse_sequences(args.extra_sequences) if args.extra_sequences
                      else KittiTracking(args.extra_data).sequence_ids())
        extra, _ = load_samples(args.extra_data, extra_sids, cfg)
        print(f"train-policy: + {len(extra)} samples from {len(extra_sids)} sequences of {args.extra_data}",
              file=sys.stderr)
        samples = samples + extra
    n_actor = sum(int(s.supervised.any(0).sum()) for s in samples)
    print(f"train-policy: {len(samples)} samples from {len(sids)} sequences ({n_actor} supervised actor rows), "
          f"built in {time.time() - t_load:.1f}s", file=sys.stderr)
    model = PolicyModel(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    steps_per_epoch = math.ceil(len(samples) / args.batch_size)
    total = steps_per_epoch * args.epochs
    warmup = int(round(args.warmup_epochs * steps_per_epoch))
    meta = {"sequences": sids, "data": str(args.data), "epochs": args.epochs, "batch_size": args.batch_size,
            "lr": args.lr, "weight_decay": args.weight_decay, "warmup_epochs": args.warmup_epochs,
            "min_lr_ratio": args.min_lr_ratio, "clip": args.clip, "seed": args.seed, "samples": len(samples),
            "steps_per_epoch": steps_per_epoch, "mirror": bool(args.mirror),
            "extra_data": str(args.extra_data) if getattr(args, "extra_data", None) else None,
            "extra_sequences": extra_sids}
    log = {"epochs": []}
    start_epoch, train_seconds = 0, 0.0
    if args.resume:
        from safetensors.torch import load_file

        sp = out / "state.safetensors"
        if not sp.is_file():
            raise FileNotFoundError(f"--resume: no training state in {out} (state.safetensors)")
        st = json.loads((out / "state.json").read_text())
        for k in ("sequences", "epochs", "batch_size", "lr", "seed", "samples", "mirror", "extra_sequences"):
            if st.get(k) != meta[k]:
                raise ValueError(f"--resume: {out}/state.json was trained with {k}={st.get(k)!r}, now {meta[k]!r}")
        tensors = load_file(str(sp))
        model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model/")})
        _load_optimizer(opt, tensors, sp)
        start_epoch = int(st["epochs_done"])
        train_seconds = float(st.get("train_seconds", 0.0))
        if (out / "train_log.json").is_file():
            log = json.loads((out / "train_log.json").read_text())
            log["epochs"] = log["epochs"][:start_epoch]
        print(f"train-policy: resumed after epoch {start_epoch}", file=sys.stderr)
    from wamwarp._io import atomic_write_text

    bar = _Progress(total, args.quiet)
    step = start_epoch * steps_per_epoch
    model.train()
    for epoch in range(start_epoch, args.epochs):
        t_ep = time.time()
        losses = []
        for idx, hs, flips in _epoch_plan(samples, args.seed, epoch, args.batch_size, args.mirror):
            lr = warmup_cosine(step, total_steps=total, warmup_steps=warmup, peak=args.lr,
                               floor_ratio=args.min_lr_ratio)
            for g in opt.param_groups:
                g["lr"] = lr
            batch = make_batch([samples[i] for i in idx], [int(h) for h in hs], flips)
            out_m = model(batch)
            loss = policy_loss(out_m["u_hat"], batch["u_target"], batch["dim_mask"], batch["confidence"],
                               batch["supervised"])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), args.clip)
            opt.step()
            losses.append(float(loss.detach()))
            step += 1
            bar.update(step, f"ep {epoch + 1}/{args.epochs} loss {np.mean(losses[-50:]):.4f} lr {lr:.2e}")
        train_seconds += time.time() - t_ep
        log["epochs"].append({"epoch": epoch + 1, "loss": float(np.mean(losses)), "lr_end": lr,
                              "grad_norm_last": float(gnorm), "seconds": time.time() - t_ep})
        _save_state(out, model, opt, epoch + 1, {**meta, "train_seconds": train_seconds})
        atomic_write_text(out / "train_log.json", json.dumps(log, indent=2) + "\n")
        if args.stop_after is not None and epoch + 1 >= args.stop_after and epoch + 1 < args.epochs:
            bar.close()
            print(f"train-policy: stopped after epoch {epoch + 1}; continue with --resume", file=sys.stderr)
            return {**meta, "train_seconds": train_seconds, "stopped_after": epoch + 1}
    bar.close()
    model.eval()
    final = {**meta, "train_seconds": round(train_seconds, 1), "parameters": model.parameter_count(),
             "final_loss": log["epochs"][-1]["loss"] if log["epochs"] else None}
    model.save(out / "policy.safetensors", extra={"training": final})
    print(f"train-policy: done, {train_seconds:.0f}s of training, {model.parameter_count()} parameters, "
          f"final epoch loss {final['final_loss']:.4f} → {out / 'policy.safetensors'}", file=sys.stderr)
    return final


def run(args) -> int:
    train(args)
    return 0
