"""``wamwarp train-policy``: train π on KITTI-tracking trajectories (paper, implementation details).

AdamW, lr 3e-4, batch 16 samples, 40 epochs, 1.5 epochs of linear warm-up, cosine decay to 0.1 × lr, gradient
clipping at 5. An *epoch* is one pass over every (sequence, frame t) sample of the training sequences
(``training.policy_data``), in an order and with one horizon h ∈ {1, …, min(5, N−1−t)} per sample drawn from
``numpy.random.default_rng([seed, epoch])`` — so each epoch is reproducible on its own and a resumed run follows the
same path. Seeded, deterministic torch kernels, a fixed thread count.

**Model selection** (issue 14): the validation sequences (``--val-sequences``, default 0004 and 0011, taken out of
``--sequences``) are never trained on; after every ``--val-every`` epochs the model is evaluated on them
(``eval_policy.evaluate``, h = 1, 3, 5) and the epoch with the lowest :func:`eval_policy.selection_score` (mean of
policy ADE / CV ADE over h and the groups all objects, moving objects, ego) is the one written as the final policy.
The test sequences are not touched by training.

Writes into ``--out``: ``policy.safetensors`` + ``policy.json`` (the selected model, loadable with
``PolicyModel.load``), ``state.safetensors`` + ``state.json`` (model + optimiser after the last finished epoch, the
best model so far and the fingerprint of the job, for ``--resume``), ``train_log.json``; all written atomically.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from wamwarp.errors import UsageError
from wamwarp.models.policy import (FEATURE_SETS, PolicyConfig, PolicyModel, collate_samples, policy_loss,
                                   residual_targets)

from .schedules import warmup_cosine

__all__ = ["add_arguments", "run", "make_batch", "train", "TrainConfig", "DEFAULT_VAL_SEQUENCES", "SUPERVISE"]

DEFAULT_VAL_SEQUENCES = "0004,0011"  # fixed, sequence-level validation split inside 0000-0012
SUPERVISE = ("all", "moving")  # which object rows the loss sees ("moving": the paper's dynamic objects O_t)
STATE_VERSION = 2


@dataclass(frozen=True)
class TrainConfig:
    """Every setting of a training run (the CLI flags). ``fingerprint()`` of the settings that shape the result
    is stored with the training state; ``--resume`` refuses a run whose settings or data differ."""

    data: str
    out: str
    sequences: str = "0000-0012"  # training pool; the validation sequences are taken out of it
    val_sequences: str = DEFAULT_VAL_SEQUENCES  # "none": no validation (the last epoch is the result)
    val_every: int = 1  # epochs between validations
    epochs: int = 40
    batch_size: int = 16
    lr: float = 3e-4
    weight_decay: float = 0.01
    warmup_epochs: float = 1.5
    min_lr_ratio: float = 0.1
    clip: float = 5.0  # gradient-norm clip
    seed: int = 0
    threads: int = 1
    mirror: bool = False
    supervise: str = "all"
    features: str = "paper"  # PolicyConfig.features
    extra_data: str | None = None
    extra_sequences: str | None = None
    stop_after: int | None = None  # run options below: not part of the fingerprint
    resume: bool = False
    quiet: bool = False

    RUN_OPTIONS = ("out", "threads", "stop_after", "resume", "quiet")

    def __post_init__(self):
        _check_settings(self)

    @classmethod
    def from_args(cls, args) -> "TrainConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k.replace("-", "_"): v for k, v in vars(args).items() if k in names})

    def policy_config(self) -> PolicyConfig:
        return PolicyConfig(features=self.features, token_dim=FEATURE_SETS[self.features])

    def settings(self) -> dict:
        """The settings that shape the trained model (everything but the run options), JSON-ready."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in self.RUN_OPTIONS}


def _check_settings(c: TrainConfig) -> None:
    """Range checks of every setting: UsageError naming the flag."""
    def positive_int(name, v, lo=1):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise UsageError(f"--{name}: must be an integer ≥ {lo}, got {v!r}")

    def number(name, v, lo, hi=math.inf, lo_open=False):
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        ok = ok and (v > lo if lo_open else v >= lo) and v <= hi
        if not ok:
            rng = f"{'>' if lo_open else '≥'} {lo}" + (f" and ≤ {hi}" if hi < math.inf else "")
            raise UsageError(f"--{name}: must be a finite number {rng}, got {v!r}")

    positive_int("epochs", c.epochs)
    positive_int("batch-size", c.batch_size)
    positive_int("threads", c.threads)
    positive_int("val-every", c.val_every)
    positive_int("seed", c.seed, lo=0)
    number("lr", c.lr, 0, lo_open=True)
    number("weight-decay", c.weight_decay, 0)
    number("warmup-epochs", c.warmup_epochs, 0)
    number("min-lr-ratio", c.min_lr_ratio, 0, hi=1)
    number("clip", c.clip, 0, lo_open=True)
    if c.stop_after is not None:
        positive_int("stop-after", c.stop_after)
    if c.supervise not in SUPERVISE:
        raise UsageError(f"--supervise: one of {list(SUPERVISE)}, got {c.supervise!r}")
    if c.features not in FEATURE_SETS:
        raise UsageError(f"--features: one of {sorted(FEATURE_SETS)}, got {c.features!r}")


def add_arguments(p) -> None:
    d = TrainConfig(data="", out="")
    p.add_argument("--data", required=True, help="KITTI tracking 'training' folder (label_02, calib, poses_orbslam3)")
    p.add_argument("--sequences", default=d.sequences, help="training sequences, e.g. 0000-0012 or 0,2,5-7 "
                                                            "(the validation sequences are taken out of them)")
    p.add_argument("--val-sequences", default=d.val_sequences,
                   help="validation sequences inside --sequences, never trained on, used to select the epoch "
                        "(default %(default)s; 'none' = no validation, the last epoch is the result)")
    p.add_argument("--val-every", type=int, default=d.val_every, help="epochs between validations")
    p.add_argument("--out", required=True, help="output folder for checkpoints and the log")
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--weight-decay", type=float, default=d.weight_decay)
    p.add_argument("--warmup-epochs", type=float, default=d.warmup_epochs)
    p.add_argument("--min-lr-ratio", type=float, default=d.min_lr_ratio, help="cosine floor as a fraction of --lr")
    p.add_argument("--clip", type=float, default=d.clip, help="gradient-norm clip (> 0)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--threads", type=int, default=d.threads, help="torch CPU threads")
    p.add_argument("--supervise", default=d.supervise, choices=SUPERVISE,
                   help="object rows the loss supervises: all actors, or only moving ones (mean speed over the "
                        "observed window ≥ 0.5 m/s; the paper's dynamic objects); the ego is always supervised")
    p.add_argument("--features", default=d.features, choices=sorted(FEATURE_SETS),
                   help="token features: 'paper' [c; Δc; ν], 'motion' (+ velocity change, age, yaw rate) or "
                        "'motion-fit' (+ a least-squares quadratic fit of the window: label offsets, smoothed "
                        "velocity change, acceleration)")
    p.add_argument("--resume", action="store_true", help="continue from --out/state.safetensors (same job only)")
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


def _mirror_dims(token_dim: int) -> list[int]:
    """Token dims that change sign under x ↦ −x: x of the centre and velocity ("motion": also of the velocity
    change, and the yaw rate; "motion-fit": also of the fit's offsets, velocity change and acceleration); ν is a
    magnitude and the age a time."""
    if token_dim == 9:
        return [0, 3]
    return [0, 3, 9, 13] if token_dim == 14 else [0, 3, 9, 13, 14, 17, 20]  # "motion-fit": + the fit's x


_MIRROR_ACTION_DIMS = [0, 3, 5]  # S·M·S with S = diag(−1, 1, 1): dx, roll and yaw change sign


def make_batch(samples, horizons, mirror=None, *, supervise: str = "all") -> dict[str, torch.Tensor]:
    """Collate samples with one horizon each and attach the teacher: ``u_target``, ``dim_mask``, ``confidence``,
    ``supervised`` ([B, A, ...], the residual of Φ_h⁻¹(teacher) against the CV prior, paper Eq. normalized-action).

    ``mirror`` [B] bool (optional): reflect those samples left↔right (x ↦ −x in the canonical / camera frame),
    which maps a scene and its teacher to another physically valid scene and teacher (the augmentation).
    ``supervise="moving"``: object rows count only when moving (``SceneSample.moving``); the ego always counts."""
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
        rows = torch.from_numpy(s.supervised[h - 1])
        if supervise == "moving":
            rows = rows & torch.from_numpy(s.scene.moving() | s.scene.is_ego)
        sup[b, :n] = rows
        conf[b, :n] = torch.from_numpy(s.confidence)
    sup &= batch["has_prior"]  # single-observation actors take the CV fallback: nothing to learn
    if mirror is not None and bool(np.any(mirror)):
        Z = batch["tokens"].shape[-1]
        sgn = torch.where(torch.as_tensor(np.asarray(mirror, dtype=bool)), -1.0, 1.0)
        tok = torch.ones(Z)
        tok[_mirror_dims(Z)] = -1
        act = torch.ones(6)
        act[_MIRROR_ACTION_DIMS] = -1
        flip_t = torch.where(sgn[:, None] < 0, tok, torch.ones(Z))  # [B, Z]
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


# ------------------------------------------------------------------------------------------- job identity
def _data_fingerprint(samples) -> str:
    """sha256 of every training sample's inputs and teacher (so other data, or other features, are detected)."""
    h = hashlib.sha256()
    for s in samples:
        h.update(f"{s.sid}:{s.t}:{s.max_h}".encode())
        for a in (s.scene.tokens, s.scene.token_valid, s.scene.prior, s.per_step, s.dim_mask, s.supervised,
                  s.confidence):
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _job_identity(cfg: TrainConfig, pcfg: PolicyConfig, data_fp: str, val_fp: str | None) -> dict:
    return {"settings": cfg.settings(), "policy_config": pcfg.to_dict(), "data_sha256": data_fp,
            "val_data_sha256": val_fp}


def _identity_mismatch(stored: dict, now: dict) -> list[str]:
    """Names of what differs between a stored job identity and this run's."""
    diffs = []
    s_set, n_set = stored.get("settings", {}), now["settings"]
    for k in sorted(set(s_set) | set(n_set)):
        if s_set.get(k) != n_set.get(k) and k not in ("data", "extra_data"):  # paths may move; content is hashed
            diffs.append(f"--{k.replace('_', '-')} (state: {s_set.get(k)!r}, now: {n_set.get(k)!r})")
    if stored.get("policy_config") != now["policy_config"]:
        diffs.append("the policy config")
    if stored.get("data_sha256") != now["data_sha256"]:
        diffs.append("the training data (sample fingerprint)")
    if stored.get("val_data_sha256") != now["val_data_sha256"]:
        diffs.append("the validation data (sample fingerprint)")
    return diffs


# ------------------------------------------------------------------------------------------- state files
def _optimizer_tensors(opt) -> dict[str, torch.Tensor]:
    out = {}
    for pid, st in opt.state_dict()["state"].items():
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
        raise UsageError(f"{path}: optimiser state does not match the model")
    sd["state"] = state
    opt.load_state_dict(sd)


def _save_state(out: Path, model, opt, best_state, meta: dict) -> None:
    from safetensors.torch import save as safetensors_bytes

    from wamwarp._io import atomic_write_bytes, atomic_write_text

    tensors = {f"model/{k}": v.detach().contiguous() for k, v in model.state_dict().items()}
    tensors.update({f"opt/{k}": v.contiguous() for k, v in _optimizer_tensors(opt).items()})
    if best_state is not None:
        tensors.update({f"best/{k}": v.detach().contiguous() for k, v in best_state.items()})
    atomic_write_bytes(out / "state.safetensors", safetensors_bytes(tensors))
    atomic_write_text(out / "state.json", json.dumps(meta, indent=2) + "\n")


def _read_state(out: Path, model, opt, identity: dict, epochs: int):
    """Load a resumable state: (epochs_done, best_state or None, state meta). UsageError naming the file on a
    missing, corrupt or foreign state."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    sp, jp = out / "state.safetensors", out / "state.json"
    for p in (sp, jp):
        if not p.is_file():
            raise UsageError(f"--resume: no training state in {out} ({p.name} missing)")
    try:
        st = json.loads(jp.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"--resume: {jp} is not valid JSON ({exc})") from None
    if not isinstance(st, dict) or st.get("state_version") != STATE_VERSION:
        raise UsageError(f"--resume: {jp} is not a train-policy state of version {STATE_VERSION}")
    done = st.get("epochs_done")
    if isinstance(done, bool) or not isinstance(done, int) or not 0 <= done <= epochs:
        raise UsageError(f"--resume: {jp} has epochs_done {done!r}, expected an integer in 0..{epochs} (--epochs)")
    diffs = _identity_mismatch(st.get("identity", {}), identity)
    if diffs:
        raise UsageError(f"--resume: {out} holds another training job; it differs in " + "; ".join(diffs))
    try:
        tensors = load_file(str(sp))
    except (SafetensorError, OSError, ValueError) as exc:
        raise UsageError(f"--resume: {sp} is not a readable safetensors file ({exc})") from None
    sd = model.state_dict()
    weights = {k[6:]: v for k, v in tensors.items() if k.startswith("model/")}
    if set(weights) != set(sd) or any(weights[k].shape != sd[k].shape for k in sd):
        raise UsageError(f"--resume: {sp} does not hold this policy's weights")
    model.load_state_dict(weights)
    _load_optimizer(opt, tensors, sp)
    best = {k[5:]: v for k, v in tensors.items() if k.startswith("best/")} or None
    if best is not None and set(best) != set(sd):
        raise UsageError(f"--resume: {sp} holds an incomplete best model")
    return done, best, st


# ------------------------------------------------------------------------------------------- training
def _load_data(cfg: TrainConfig, pcfg: PolicyConfig):
    """(training samples, validation SequenceTracks by sid, training sids, validation sids, extra sids)."""
    from wamwarp.data.kitti import KittiTracking

    from .policy_data import load_samples, load_sequence, parse_sequences

    pool = parse_sequences(cfg.sequences)
    val = [] if str(cfg.val_sequences).strip().lower() == "none" else parse_sequences(cfg.val_sequences)
    outside = [s for s in val if s not in pool]
    if outside:
        raise UsageError(f"--val-sequences: {outside} are not among --sequences {cfg.sequences} (the validation "
                         "split lies inside the training sequences)")
    train_ids = [s for s in pool if s not in val]
    if not train_ids:
        raise UsageError("--val-sequences: no training sequence is left")
    samples, _ = load_samples(cfg.data, train_ids, pcfg)
    extra_ids = []
    if cfg.extra_data:
        try:
            extra_ids = (parse_sequences(cfg.extra_sequences) if cfg.extra_sequences
                         else KittiTracking(cfg.extra_data).sequence_ids())
        except FileNotFoundError as exc:
            raise UsageError(f"--extra-data: {exc}") from None
        extra, _ = load_samples(cfg.extra_data, extra_ids, pcfg)
        samples = samples + extra
    val_seqs = {sid: load_sequence(cfg.data, sid) for sid in val}
    return samples, val_seqs, train_ids, val, extra_ids


def _validate(model, cfg: TrainConfig, val_seqs, val_samples) -> dict | None:
    from .eval_policy import evaluate, selection_score

    if not val_seqs:
        return None
    model.eval()
    res = evaluate(model, cfg.data, list(val_seqs), [1, 3, 5], sequences=val_seqs, samples=val_samples,
                   groups_only=True)
    model.train()
    row = {"score": round(selection_score(res), 6)}
    for h in ("1", "3", "5"):
        for g in ("ego", "all_objects", "moving_objects"):
            p, c = res["horizons"][h]["policy"][g]["ade_m"], res["horizons"][h]["cv"][g]["ade_m"]
            row[f"{g}_h{h}_ratio"] = round(p / c, 4) if p is not None and c else None
    return row


def _check_out(cfg: TrainConfig) -> Path:
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} is a file; give a folder for the checkpoints")
    if not cfg.resume and (out / "state.json").exists():
        raise UsageError(f"--out: {out} already holds a training state; pass --resume to continue it or choose "
                         "another folder")
    out.mkdir(parents=True, exist_ok=True)
    return out


def train(cfg: TrainConfig | object) -> dict:
    """Run (or resume) one training job; returns the final ``training`` metadata (also stored in policy.json).
    ``cfg`` is a :class:`TrainConfig` (an argparse Namespace of the CLI flags is converted)."""
    from tqdm import tqdm

    from wamwarp._io import atomic_write_text

    if not isinstance(cfg, TrainConfig):
        cfg = TrainConfig.from_args(cfg)
    if not Path(cfg.data).is_dir():
        raise UsageError(f"--data: folder not found: {cfg.data}")
    out = _check_out(cfg)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    torch.use_deterministic_algorithms(True)
    pcfg = cfg.policy_config()
    t_load = time.time()
    samples, val_seqs, train_ids, val_ids, extra_ids = _load_data(cfg, pcfg)
    val_fp, val_samples = None, {}
    if val_seqs:
        from .policy_data import build_samples

        val_samples = {sid: build_samples(sq, pcfg) for sid, sq in val_seqs.items()}
        val_fp = _data_fingerprint([s for sid in val_seqs for s in val_samples[sid]])
    identity = _job_identity(cfg, pcfg, _data_fingerprint(samples), val_fp)
    n_actor = sum(int(s.supervised.any(0).sum()) for s in samples)
    print(f"train-policy: {len(samples)} samples from {len(train_ids)} sequences + {len(extra_ids)} extra "
          f"({n_actor} supervised actor rows), validation on {val_ids or 'nothing'}, built in "
          f"{time.time() - t_load:.1f}s", file=sys.stderr)
    model = PolicyModel(pcfg)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = math.ceil(len(samples) / cfg.batch_size)
    total = steps_per_epoch * cfg.epochs
    warmup = int(round(cfg.warmup_epochs * steps_per_epoch))
    meta = {**cfg.settings(), "train_sequences": train_ids, "val_sequences": val_ids, "extra_sequences": extra_ids,
            "samples": len(samples), "steps_per_epoch": steps_per_epoch, "selection": "min mean(policy ADE / CV "
            "ADE) over h = 1, 3, 5 and {ego, all objects, moving objects} on the validation sequences",
            "data_sha256": identity["data_sha256"]}
    log = {"epochs": []}
    start_epoch, train_seconds, best, best_state = 0, 0.0, None, None
    if cfg.resume:
        start_epoch, best_state, st = _read_state(out, model, opt, identity, cfg.epochs)
        train_seconds, best = float(st.get("train_seconds", 0.0)), st.get("best")
        lp = out / "train_log.json"
        if lp.is_file():
            try:
                log = json.loads(lp.read_text(encoding="utf-8"))
                log["epochs"] = list(log["epochs"])[:start_epoch]
            except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError):
                raise UsageError(f"--resume: {lp} is not a train-policy log") from None
        print(f"train-policy: resumed after epoch {start_epoch}", file=sys.stderr)

    step = start_epoch * steps_per_epoch
    bar = tqdm(total=total, initial=step, desc="train-policy", unit="step", disable=cfg.quiet, file=sys.stderr)
    model.train()
    lr = None
    for epoch in range(start_epoch, cfg.epochs):
        t_ep = time.time()
        losses = []
        for idx, hs, flips in _epoch_plan(samples, cfg.seed, epoch, cfg.batch_size, cfg.mirror):
            lr = warmup_cosine(step, total_steps=total, warmup_steps=warmup, peak=cfg.lr,
                               floor_ratio=cfg.min_lr_ratio)
            for g in opt.param_groups:
                g["lr"] = lr
            batch = make_batch([samples[i] for i in idx], [int(h) for h in hs], flips, supervise=cfg.supervise)
            out_m = model(batch)
            loss = policy_loss(out_m["u_hat"], batch["u_target"], batch["dim_mask"], batch["confidence"],
                               batch["supervised"])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip)
            opt.step()
            losses.append(float(loss.detach()))
            step += 1
            bar.update(1)
            bar.set_postfix_str(f"ep {epoch + 1}/{cfg.epochs} loss {np.mean(losses[-50:]):.4f} lr {lr:.2e}")
        train_seconds += time.time() - t_ep
        row = {"epoch": epoch + 1, "loss": float(np.mean(losses)), "lr_end": lr, "grad_norm_last": float(gnorm),
               "seconds": round(time.time() - t_ep, 2)}
        if val_seqs and ((epoch + 1) % cfg.val_every == 0 or epoch + 1 == cfg.epochs):
            t_val = time.time()
            row["val"] = _validate(model, cfg, val_seqs, val_samples)
            row["val_seconds"] = round(time.time() - t_val, 2)
            if best is None or row["val"]["score"] < best["score"]:
                best = {"epoch": epoch + 1, **row["val"]}
                best_state = copy.deepcopy(model.state_dict())
            bar.write(f"train-policy: epoch {epoch + 1} validation score {row['val']['score']:.4f} "
                      f"(best {best['score']:.4f} at epoch {best['epoch']})", file=sys.stderr)
        log["epochs"].append(row)
        _save_state(out, model, opt, best_state, {"state_version": STATE_VERSION, "identity": identity,
                                                  "epochs_done": epoch + 1, "train_seconds": train_seconds,
                                                  "best": best})
        atomic_write_text(out / "train_log.json", json.dumps(log, indent=2) + "\n")
        if cfg.stop_after is not None and epoch + 1 >= cfg.stop_after and epoch + 1 < cfg.epochs:
            bar.close()
            print(f"train-policy: stopped after epoch {epoch + 1}; continue with --resume", file=sys.stderr)
            return {**meta, "train_seconds": train_seconds, "stopped_after": epoch + 1}
    bar.close()
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    final = {**meta, "train_seconds": round(train_seconds, 1), "parameters": model.parameter_count(),
             "final_loss": log["epochs"][-1]["loss"] if log["epochs"] else None,
             "selected_epoch": best["epoch"] if best else cfg.epochs, "validation": best}
    model.save(out / "policy.safetensors", extra={"training": final})
    print(f"train-policy: done, {train_seconds:.0f}s of training, {model.parameter_count()} parameters, "
          f"epoch {final['selected_epoch']} selected"
          + (f" (validation score {best['score']:.4f})" if best else "") + f" → {out / 'policy.safetensors'}",
          file=sys.stderr)
    return final


def run(args) -> int:
    train(TrainConfig.from_args(args))
    return 0
