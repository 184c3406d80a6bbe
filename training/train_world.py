"""``wamwarp train-world``: train the world model W on synthetic Newton sequences and on real frames (paper
appendix "Training Objectives", implementation details).

One example = one observed prefix (sequence, frame t) with its horizons h ∈ ``--horizons`` (default 1,2,3;
``training.world_data``; on real frames the prefixes of a ``wamwarp world-data`` folder,
``training.world_data_real``: reconstruction states, flow + depth correspondences). Per prefix, through the
differentiable engine step and the rasterizer::

    L_W = E_h[ L_photo + 0.2·L_miss + 0.5·L_splat + 0.5·L_center ] + 0.05·L_anchor

* L_photo: mean absolute RGB error (÷3) over the ground-truth object-mask pixels at t+h, the full state
  (static bank + W's objects) rendered at the true camera of t+h;
* L_miss: mean over the same pixels of 1 − the rendered alpha attribution of the pixel's object;
* L_splat: confidence-weighted ρ_W(x̂_j − x_j − f_j) over every object splat (exact part correspondences),
  each object's correspondences weighted to the same total (:func:`splat_loss`);
* L_center: object-confidence-weighted ρ_W(mean_j(x̂_j − x_j) − t_a) per object;
* L_anchor: Σ ||θ − θ₀||² over the geometry parameters (all but the appearance branch);
* ρ_W(z) = Σ_d sqrt(z_d² + ε²), ε = 1e-6 (the paper's stabiliser).

Optimiser (paper): Adam, lr 3e-5 on all parameters, batch 4 prefixes, 10 epochs, cosine decay (to 0 at the
last step), gradient-norm clip 5. Epoch order from ``numpy.random.default_rng([seed, epoch])``.

Data parallel: ``python -m torch.distributed.run --nproc-per-node N -m training.train_world ...`` (gloo on
CPU, nccl on CUDA). Every rank builds the same prefixes, takes the ``rank``-th share of each global batch,
and the gradients are summed with one all-reduce of a flat buffer, so all ranks apply the same update and
hold the same weights. Each rank uses one torch thread and one raster thread.

Writes into ``--out`` (atomically): ``world_model.safetensors`` + ``.json`` (final model, ``WorldModel.load``),
``state.safetensors`` + ``state.json`` (model, anchor, optimiser after the last finished epoch, with the
job's fingerprint for ``--resume``), ``train_log.json``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from wamwarp.errors import UsageError

__all__ = ["add_arguments", "run", "prefix_loss", "splat_loss", "charbonnier_w", "localise_attention", "LOSS_WEIGHTS"]

LOSS_WEIGHTS = {"photo": 1.0, "miss": 0.2, "splat": 0.5, "center": 0.5, "anchor": 0.05}
EPS = 1e-6


def add_arguments(p) -> None:
    p.add_argument("--data", required=True, help="folder written by `wamwarp synth --out` (training sequences) or "
                                                  "by `wamwarp world-data --out` (real frames)")
    p.add_argument("--extra-data", default=None, help="a second such folder whose prefixes are added")
    p.add_argument("--out", required=True, help="output folder (checkpoints, log)")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--batch-size", type=int, default=4, help="prefixes per optimiser step (all ranks together)")
    p.add_argument("--lr", type=float, default=3e-5)
    p.add_argument("--clip", type=float, default=5.0, help="gradient-norm clip")
    p.add_argument("--horizons", default="1,2,3", help="horizons per prefix, frames")
    p.add_argument("--stride", type=int, default=2, help="pixel block per lifted Gaussian")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-object-splats", type=int, default=None,
                   help="train on a seeded random subset of at most N splats per object (CPU time)")
    p.add_argument("--every", type=int, default=1, help="observed frames t = 1, 1 + every, … (prefix spacing)")
    p.add_argument("--max-prefixes", type=int, default=None, help="use only the first N prefixes (smoke runs)")
    p.add_argument("--stop-after", type=int, default=None, metavar="STEPS",
                   help="stop (resumably, at the end of the epoch that reaches it) after this many optimiser steps")
    p.add_argument("--anchor-weight", type=float, default=LOSS_WEIGHTS["anchor"],
                   help="weight of L_anchor = Σ ||θ − θ₀||² over the geometry parameters (paper: 0.05)")
    p.add_argument("--center-weight", type=float, default=LOSS_WEIGHTS["center"],
                   help="weight of L_center (paper: 0.5). Its ρ_W (ε = 1e-6) has a kink where an object's mean "
                        "displacement equals t_a, i.e. at rigid transport: it holds W's part twists at zero (see "
                        "docs/world_model.md, sixth session)")
    p.add_argument("--geometry-only", action="store_true",
                   help="train on L_splat, L_center and L_anchor only: no rendering, so no L_photo/L_miss, and the "
                        "appearance branch keeps its identity initialisation (a CPU-budget mode)")
    p.add_argument("--local-attention", type=float, default=0.0, metavar="PER_M",
                   help="initialise every layer's attention with a distance preference of PER_M logits per metre "
                        "(0 = the plain random initialisation; see localise_attention)")
    p.add_argument("--splat-eps", type=float, default=EPS, metavar="M",
                   help="Charbonnier ε of L_splat in metres (paper 1e-6, ≈ L1; a few cm makes it quadratic for "
                        "small errors: the conditional mean of a two-way ambiguous limb swing, see docs)")
    p.add_argument("--one-horizon", action="store_true",
                   help="each step, each prefix is trained on one of its --horizons drawn at random (seeded by step "
                        "and example) instead of all of them: 1/len(horizons) of the CPU time per step")
    p.add_argument("--init", default=None, metavar="CKPT",
                   help="start from this world-model checkpoint's weights and config (fine-tuning, e.g. on more "
                        "horizons); --local-attention is then not applied")
    p.add_argument("--resume", action="store_true", help="continue from --out/state.safetensors")


def _parse_horizons(text: str) -> tuple[int, ...]:
    try:
        hs = tuple(int(x) for x in str(text).split(",") if x.strip())
    except ValueError:
        raise UsageError(f"--horizons: expected comma-separated integers, got {text!r}") from None
    if not hs or min(hs) < 1:
        raise UsageError(f"--horizons: horizons must be integers ≥ 1, got {text!r}")
    return hs


def charbonnier_w(z: torch.Tensor, eps: float = EPS) -> torch.Tensor:
    """ρ_W(z) = Σ_d sqrt(z_d² + ε²) over the last axis (the paper's ε = 1e-6 unless given)."""
    return torch.sqrt(z * z + eps * eps).sum(-1)


def splat_loss(pred: torch.Tensor, dest: torch.Tensor, conf: torch.Tensor, splat_object: torch.Tensor,
               eps: float = EPS) -> torch.Tensor:
    """L_splat with the correspondences of each object weighted to the same total: the mean over objects of
    Σ_{j∈o} q_j ρ_W(x̂_j − x_j − f_j) / Σ_{j∈o} q_j. (The appendix's Eq. flow-loss-exact normalises over all
    correspondences together; with one correspondence per splat a car's thousands of splats then drown the
    handful of articulated objects — docs/world_model.md, "Deviations".) pred/dest ``[N, 3]`` m, conf ``[N]``,
    splat_object ``[N]`` object index; ``eps`` the Charbonnier ε in metres (``--splat-eps``)."""
    n_obj = int(splat_object.max()) + 1 if splat_object.numel() else 0
    num = torch.zeros(n_obj, dtype=pred.dtype).index_add(0, splat_object, conf * charbonnier_w(pred - dest, eps))
    den = torch.zeros(n_obj, dtype=pred.dtype).index_add(0, splat_object, conf)
    has = den > 0
    if not bool(has.any()):
        return pred.sum() * 0
    return (num[has] / den[has]).mean()


def prefix_loss(model, prefix, *, engine=None, photometric: bool = True, splat_eps: float = EPS,
                center_weight: float = LOSS_WEIGHTS["center"]) -> tuple[torch.Tensor, dict]:
    """L_W of one prefix (module docstring); returns the loss and its terms (floats). ``photometric=False``
    leaves out L_photo and L_miss (no rendering); ``splat_eps`` is L_splat's Charbonnier ε (m);
    ``center_weight`` L_center's weight (the paper's 0.5 unless given)."""
    from wamwarp import Engine

    engine = engine or Engine(world_model=model)
    state = prefix.state
    bg = torch.tensor(state.meta.get("background", [0, 0, 0]), dtype=torch.float32)
    ids = [o.id for o in state.objects]
    obj_index = torch.from_numpy(state.splat_object_index()).long()
    total = torch.zeros(())
    terms = {k: 0.0 for k in ("photo", "miss", "splat", "center")}
    for tg in prefix.targets:
        nxt = engine.step(state, tg.actions, tg.h)
        pred = nxt.meta["dynamic_torch"]["means"]
        src = state.dynamic.torch()["means"]
        dest = torch.as_tensor(tg.dest, dtype=torch.float32)
        q = torch.as_tensor(tg.conf, dtype=torch.float32)
        l_splat = splat_loss(pred, dest, q, obj_index, splat_eps)
        disp = pred - src
        centre_terms, weights = [], []
        for o in state.objects:
            sl = slice(o.splat_start, o.splat_start + o.splat_count)
            t_a = torch.as_tensor(tg.actions[o.id][:3], dtype=torch.float32)
            centre_terms.append(charbonnier_w(disp[sl].mean(0) - t_a))
            weights.append(o.confidence)
        w = torch.tensor(weights, dtype=torch.float32)
        l_center = (w * torch.stack(centre_terms)).sum() / w.sum().clamp(min=1e-12)
        lw = {**LOSS_WEIGHTS, "center": center_weight}
        if not photometric:
            total = total + lw["splat"] * l_splat + lw["center"] * l_center
            for name, v in (("splat", l_splat), ("center", l_center)):
                terms[name] += float(v.detach()) / len(prefix.targets)
            continue
        cam = state.camera_at(tg.world_from_cam)
        img = engine.render(nxt, cam, background=bg, attribution_ids=ids, threads=1)
        inst = torch.from_numpy(tg.instance)
        target = torch.from_numpy(tg.image)
        slot_of = {oid: k for k, oid in enumerate(ids)}
        mask_any = torch.zeros(inst.shape, dtype=torch.bool)
        miss_sum, n_pix = torch.zeros(()), 0
        for oid, k in slot_of.items():
            m = inst == oid
            cnt = int(m.sum())
            if cnt:
                mask_any |= m
                miss_sum = miss_sum + (1 - img.attribution[k][m]).sum()
                n_pix += cnt
        if n_pix:
            l_photo = (img.rgb - target).abs()[mask_any].sum() / (3 * n_pix)
            l_miss = miss_sum / n_pix
        else:
            l_photo = l_miss = torch.zeros(())
        total = total + lw["photo"] * l_photo + lw["miss"] * l_miss + lw["splat"] * l_splat + lw["center"] * l_center
        for name, v in (("photo", l_photo), ("miss", l_miss), ("splat", l_splat), ("center", l_center)):
            terms[name] += float(v.detach()) / len(prefix.targets)
    return total / len(prefix.targets), terms


def localise_attention(model, per_metre: float, *, unit: int = 0, pre_scale: float = 20.0) -> None:
    """Initialise each layer's edge attention to prefer near neighbours: logits += −per_metre·d_ij (approx.).

    Why: with the random initialisation the splat←part attention is uniform (max w_ik 0.21 for K = 5, 0.35 for
    K = 3, measured), so at the start every splat gets the *mean* of its object's part twists, and with the
    zero-initialised decoder the gradient that would make w_ik local (∝ δ_k − mean δ) is exactly zero: W sits on
    a saddle where it can only move whole objects, which it does not need to (rigid transport is exact for the
    body). Part tokens likewise pool their whole object instead of their limb. This sets one hidden unit of
    MLP_attn per layer to read only d_ij (``silu(pre_scale·d)``, monotone for d ≥ 0) and its output weight
    to ``−per_metre / pre_scale`` on every head, so w_ik starts as a soft nearest-seed assignment. Only the
    initial weights change (all of them stay trainable, the function class is the paper's; invariances hold).
    """
    if per_metre < 0 or not math.isfinite(per_metre):
        raise UsageError(f"--local-attention: must be a finite number ≥ 0, got {per_metre}")
    if per_metre == 0:
        return
    with torch.no_grad():
        for layer in model.layers:
            layer.attn_dst.weight[unit].zero_()
            layer.attn_dst.bias[unit] = 0.0
            layer.attn_src.weight[unit].zero_()
            layer.attn_edge.weight[unit].zero_()
            layer.attn_edge.weight[unit, 0] = pre_scale  # column 0 of e_ij is d_ij (metres)
            layer.attn_out.weight[:, unit] = -per_metre / pre_scale


def _anchor(model, anchor: dict) -> torch.Tensor:
    return sum(((p - anchor[n]) ** 2).sum() for n, p in model.geometry_parameters())


def _initial_model(args) -> "WorldModel":
    """A fresh W (with ``--local-attention``), or the weights and config of ``--init``."""
    from wamwarp.models.world_model import WorldModel

    if args.init is None:
        model = WorldModel()
        localise_attention(model, args.local_attention)
        return model
    try:
        return WorldModel.load(args.init).requires_grad_(True)
    except (FileNotFoundError, ValueError, OSError) as exc:
        raise UsageError(f"--init: {exc}") from None


def _init_digest(path) -> str | None:
    """SHA-256 of the ``--init`` checkpoint's weights (a resumed run must start from the same ones)."""
    return None if path is None else hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def _fingerprint(args, prefixes, world_size: int) -> str:
    job = {"data": [str(Path(args.data).resolve())] + ([str(Path(args.extra_data).resolve())] if args.extra_data else []),
           "prefixes": [(p.sid, p.t, p.state.dynamic.count) for p in prefixes], "epochs": args.epochs,
           "batch": args.batch_size, "lr": args.lr, "clip": args.clip, "horizons": args.horizons,
           "stride": args.stride, "every": args.every, "max_object_splats": args.max_object_splats,
           "seed": args.seed, "world_size": world_size,
           **({"geometry_only": True} if getattr(args, "geometry_only", False) else {}),
           **({"anchor_weight": args.anchor_weight} if getattr(args, "anchor_weight", 0.05) != LOSS_WEIGHTS["anchor"]
              else {}),
           **({"local_attention": args.local_attention} if getattr(args, "local_attention", 0.0) else {}),
           **({"splat_eps": args.splat_eps} if getattr(args, "splat_eps", EPS) != EPS else {}),
           **({"center_weight": args.center_weight}
              if getattr(args, "center_weight", LOSS_WEIGHTS["center"]) != LOSS_WEIGHTS["center"] else {}),
           **({"one_horizon": True} if getattr(args, "one_horizon", False) else {}),
           **({"init": _init_digest(args.init)} if getattr(args, "init", None) else {})}
    return hashlib.sha256(json.dumps(job, sort_keys=True).encode()).hexdigest()[:16]


def _save_state(out: Path, model, anchor, opt, meta: dict) -> None:
    from safetensors.torch import save

    from wamwarp._io import atomic_write_bytes, atomic_write_json

    tensors = {f"model/{k}": v.detach().contiguous() for k, v in model.state_dict().items()}
    tensors.update({f"anchor/{k}": v.contiguous() for k, v in anchor.items()})
    for pid, st in opt.state_dict()["state"].items():
        for name, v in st.items():
            tensors[f"opt/{pid}.{name}"] = torch.as_tensor(v).contiguous()
    atomic_write_bytes(out / "state.safetensors", save(tensors))
    atomic_write_json(out / "state.json", meta)


def _load_state(out: Path, model, anchor, opt, fingerprint: str) -> dict:
    from safetensors.torch import load_file

    sp, jp = out / "state.safetensors", out / "state.json"
    if not sp.is_file() or not jp.is_file():
        raise UsageError(f"--resume: no training state in {out} (state.safetensors + state.json)")
    meta = json.loads(jp.read_text())
    if meta.get("fingerprint") != fingerprint:
        raise UsageError(f"--resume: {out} holds another job (fingerprint {meta.get('fingerprint')} ≠ {fingerprint}: "
                         "same data, prefixes, optimiser settings and process count are needed)")
    tensors = load_file(str(sp))
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model/")})
    for k, v in tensors.items():
        if k.startswith("anchor/"):
            anchor[k[7:]].copy_(v)
    sd = opt.state_dict()
    state = {}
    for k, v in tensors.items():
        if k.startswith("opt/"):
            pid, name = k[4:].split(".", 1)
            state.setdefault(int(pid), {})[name] = v
    sd["state"] = state
    opt.load_state_dict(sd)
    return meta


def _lr_at(step: int, total: int, peak: float) -> float:
    """Cosine decay from ``peak`` at step 0 to 0 after the last step."""
    return 0.5 * peak * (1 + math.cos(math.pi * min(step, total) / max(total, 1)))


def run(args) -> int:
    import torch.distributed as dist

    from wamwarp import Engine
    from wamwarp.models.world_model import WorldModel

    from .world_data import load_sequences, make_prefix
    from .world_data_real import is_real_data, load_real_prefixes

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("gloo")
    torch.set_num_threads(1)
    horizons = _parse_horizons(args.horizons)
    for name in ("epochs", "batch_size", "stride", "every"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')}: must be ≥ 1, got {getattr(args, name)}")
    if not (args.anchor_weight >= 0 and math.isfinite(args.anchor_weight)):
        raise UsageError(f"--anchor-weight: must be a finite number ≥ 0, got {args.anchor_weight}")
    if not (args.center_weight >= 0 and math.isfinite(args.center_weight)):
        raise UsageError(f"--center-weight: must be a finite number ≥ 0, got {args.center_weight}")
    if not (args.splat_eps > 0 and math.isfinite(args.splat_eps)):
        raise UsageError(f"--splat-eps: must be a finite number > 0, got {args.splat_eps}")
    if not (args.lr > 0 and math.isfinite(args.lr)) or not args.clip > 0:
        raise UsageError(f"--lr/--clip: must be > 0, got {args.lr}, {args.clip}")
    if args.batch_size % world:
        raise UsageError(f"--batch-size: {args.batch_size} is not a multiple of the {world} processes")
    out = Path(args.out)
    for d in [args.data] + ([args.extra_data] if args.extra_data else []):
        if not Path(d).is_dir():
            raise UsageError(f"--data: {d} is not a folder")

    t_start = time.time()
    seqs, real = [], []
    for d in [args.data] + ([args.extra_data] if args.extra_data else []):
        if is_real_data(d):  # a `wamwarp world-data` folder: prefixes of real frames, built once
            real += load_real_prefixes(d, horizons)
        else:
            seqs += load_sequences(d)
    wanted = [(s, t) for s in seqs for t in range(1, s.frames - max(horizons), args.every)]
    if args.max_prefixes:  # build only the prefixes that are used (each costs a lift and its targets)
        wanted = wanted[: args.max_prefixes]
    prefixes = [make_prefix(s, t, horizons, stride=args.stride, max_object_splats=args.max_object_splats)
                for s, t in wanted] + real
    if args.max_prefixes:
        prefixes = prefixes[: args.max_prefixes]
    if not prefixes:
        raise UsageError(f"--data: no prefix fits horizons {horizons} (sequences need > {max(horizons) + 1} frames)")
    t_data = time.time() - t_start

    torch.manual_seed(args.seed)
    model = _initial_model(args)
    model.train()
    anchor = {n: p.detach().clone() for n, p in model.geometry_parameters()}
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    steps_per_epoch = math.ceil(len(prefixes) / args.batch_size)
    total_steps = steps_per_epoch * args.epochs
    fingerprint = _fingerprint(args, prefixes, world)
    log = {"fingerprint": fingerprint, "epochs": [], "prefixes": len(prefixes), "world_size": world,
           "data_s": round(t_data, 2)}
    start_epoch = 0
    if args.resume:
        meta = _load_state(out, model, anchor, opt, fingerprint)
        start_epoch = int(meta["epochs_done"])
        log = meta.get("log", log)
    engine = Engine(world_model=model)
    params = [p for p in model.parameters()]
    step = start_epoch * steps_per_epoch
    t_train = time.time()
    for epoch in range(start_epoch, args.epochs):
        order = np.random.default_rng([args.seed, epoch]).permutation(len(prefixes))
        sums = {k: 0.0 for k in ("loss", "photo", "miss", "splat", "center", "anchor")}
        for b in range(steps_per_epoch):
            batch = order[b * args.batch_size:(b + 1) * args.batch_size]
            mine = batch[rank::world]
            opt.zero_grad(set_to_none=False)
            for p in params:  # every rank all-reduces a full gradient, used or not
                if p.grad is None:
                    p.grad = torch.zeros_like(p)
            local = torch.zeros(())
            for i in mine:
                # dropout masks depend on (seed, step, example) only: reproducible on resume, same for any N ranks
                torch.manual_seed(args.seed * 1_000_003 + step * 1009 + int(i))
                pf = prefixes[i]
                if args.one_horizon:
                    pick = np.random.default_rng([args.seed, step, int(i)]).integers(len(pf.targets))
                    pf = dataclasses.replace(pf, targets=[pf.targets[pick]])
                loss, terms = prefix_loss(model, pf, engine=engine, photometric=not args.geometry_only,
                                          splat_eps=args.splat_eps, center_weight=args.center_weight)
                (loss / len(batch)).backward()
                local = local + float(loss.detach())
                for k, v in terms.items():
                    sums[k] += v
            if rank == 0:  # the anchor once per step (every rank holds the same weights)
                a = args.anchor_weight * _anchor(model, anchor)
                a.backward()
                sums["anchor"] += float(a.detach())
            if world > 1:
                flat = torch.cat([p.grad.reshape(-1) for p in params] + [local.reshape(1)])
                dist.all_reduce(flat)
                off = 0
                for p in params:
                    p.grad.copy_(flat[off:off + p.numel()].view_as(p.grad))
                    off += p.numel()
                local = flat[-1]
            sums["loss"] += float(local)
            torch.nn.utils.clip_grad_norm_(params, args.clip)
            for g in opt.param_groups:
                g["lr"] = _lr_at(step, total_steps, args.lr)
            opt.step()
            step += 1
        if world > 1:  # the loss terms were summed on each rank's share: add them up
            keys = ("photo", "miss", "splat", "center")
            vec = torch.tensor([sums[k] for k in keys], dtype=torch.float64)
            dist.all_reduce(vec)
            sums.update({k: float(v) for k, v in zip(keys, vec)})
        entry = {"epoch": epoch + 1, "steps": step, "wall_s": round(time.time() - t_train, 1),
                 **{k: v / len(prefixes) for k, v in sums.items() if k != "anchor"},
                 "anchor": sums["anchor"] / steps_per_epoch}
        log["epochs"].append(entry)
        if rank == 0:
            print(f"epoch {epoch + 1}/{args.epochs}: loss {entry['loss']:.4f} (photo {entry['photo']:.4f}, "
                  f"splat {entry['splat']:.4f}, center {entry['center']:.4f}) {entry['wall_s']} s", file=sys.stderr)
            _save_state(out, model, anchor, opt, {"fingerprint": fingerprint, "epochs_done": epoch + 1, "log": log})
        if args.stop_after is not None and step >= args.stop_after and epoch + 1 < args.epochs:
            break
    done = len(log["epochs"]) == args.epochs
    if world > 1:  # every rank must hold the same weights: record the largest difference to rank 0's
        flat = torch.cat([p.detach().reshape(-1) for p in params])
        gathered = [torch.empty_like(flat) for _ in range(world)]
        dist.all_gather(gathered, flat)
        log["rank_max_weight_diff"] = float(max((g - gathered[0]).abs().max() for g in gathered))
    if rank == 0:
        from wamwarp._io import atomic_write_json

        n_params = sum(p.numel() for p in model.parameters())
        info = {"training": {"epochs_done": len(log["epochs"]), "complete": done, "prefixes": len(prefixes),
                             "lr": args.lr, "batch_size": args.batch_size, "clip": args.clip, "horizons": horizons,
                             "stride": args.stride, "every": args.every, "max_object_splats": args.max_object_splats,
                             "seed": args.seed, "world_size": world, "geometry_only": args.geometry_only,
                             "anchor_weight": args.anchor_weight, "local_attention": args.local_attention,
                             "splat_eps": args.splat_eps, "center_weight": args.center_weight,
                             "init": None if args.init is None else str(args.init),
                             "one_horizon": args.one_horizon,
                             "train_wall_s": round(time.time() - t_train, 1), "parameters": n_params,
                             "data": [str(args.data)] + ([str(args.extra_data)] if args.extra_data else [])}}
        model.eval()
        model.save(out / "world_model.safetensors", extra=info)
        atomic_write_json(out / "train_log.json", {**log, **info})
        print(f"{'trained' if done else 'stopped after'} {len(log['epochs'])} epochs, {n_params} parameters, "
              f"{info['training']['train_wall_s']} s → {out / 'world_model.safetensors'}", file=sys.stderr)
    if world > 1:
        dist.barrier()
    return 0


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m training.train_world", description=__doc__.splitlines()[0])
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return run(args)
    except UsageError as exc:
        print(f"train-world: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
