"""``wamwarp eval-policy``: π against the zero-motion, constant-velocity and constant-acceleration baselines.

For each horizon h and each evaluation sequence, every frame t with 1 ≤ t and t + h ≤ N−1 is a query:

* objects: every labelled actor observed at t−1, t and t+h is one evaluated pair; its error is the world-frame
  distance between the predicted centre c_t + t(â) and the true box centre c_{t+h} (``object_ade_m``), and, where
  the tangent-derived headings at t and t+h are valid, |wrap(ŷaw − Δψ)| in degrees (``object_yaw_deg``);
* ego: the predicted camera centre P_t · t(â) against P_{t+h}[:3, 3] (``ego_ade_m``), and the yaw component of
  â against that of inv(P_t)·P_{t+h} (``ego_yaw_deg``).

Baselines share the inputs: ``zero`` (no motion), ``cv`` = Φ_h(a_CV) (the policy's own prior), ``ca`` (per-step
translation and angles extrapolated with the last change of the per-step action: h·a_t + h(h+1)/2·(a_t − a_{t−1}),
componentwise; CV when t−2 is not observed). Means are over all pairs of all sequences. The model is evaluated in
batches over samples (all actors of a scene in one row).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

from wamwarp import se3
from wamwarp.models.policy import PolicyModel, collate_samples, track_headings, canonical_to_world_actions

__all__ = ["add_arguments", "run", "evaluate"]

METHODS = ("policy", "cv", "ca", "zero")


def add_arguments(p) -> None:
    p.add_argument("--ckpt", default=None, help="policy checkpoint (.safetensors or its folder); default: shipped one")
    p.add_argument("--data", required=True, help="KITTI tracking 'training' folder")
    p.add_argument("--sequences", default="0013-0015", help="evaluation sequences, e.g. 0013-0015")
    p.add_argument("--horizons", default="1,3,5", help="comma-separated integer horizons in frames")
    p.add_argument("--json", default=None, help="write the metrics JSON here (atomically)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--batch", type=int, default=256, help="samples per model evaluation")


def _parse_horizons(text: str) -> list[int]:
    out = []
    for tok in str(text).split(","):
        tok = tok.strip()
        if not tok:
            continue
        try:
            v = float(tok)
        except ValueError:
            raise ValueError(f"--horizons: {tok!r} is not a number") from None
        if not v.is_integer() or v < 1:
            raise ValueError(f"--horizons: {tok!r} must be an integer ≥ 1 (frames)")
        out.append(int(v))
    if not out:
        raise ValueError("--horizons: no horizon given")
    return sorted(set(out))


def _wrap(x):
    return (np.asarray(x) + math.pi) % (2 * math.pi) - math.pi


def _prev_step(tr_frames, centers, headings, hvalid, t, canon_R, cfg):
    """Per-step object action (canonical frame) from t−2 → t−1, or None when t−2 is not observed."""
    i2 = np.nonzero(tr_frames == t - 2)[0]
    i1 = np.nonzero(tr_frames == t - 1)[0]
    if i2.size == 0 or i1.size == 0:
        return None
    a = np.zeros(6)
    a[:3] = (centers[i1[0]] - centers[i2[0]]) @ canon_R
    if hvalid[i1[0]] and hvalid[i2[0]]:
        a[5] = np.clip(_wrap(headings[i1[0]] - headings[i2[0]]), -cfg.max_yaw_rate, cfg.max_yaw_rate)
    return a


def _ca(prior, prev, h):
    if prev is None:
        return se3.horizon_map(prior.astype(np.float64), float(h))
    return h * prior + 0.5 * h * (h + 1) * (prior - prev)


def evaluate(model: PolicyModel, root, sids, horizons, *, batch: int = 256) -> dict:
    from .policy_data import build_samples, load_sequence

    cfg = model.config
    sums = {h: {m: {"obj": [], "obj_yaw": [], "ego": [], "ego_yaw": []} for m in METHODS} for h in horizons}
    for sid in sids:
        seq = load_sequence(root, sid)
        N = len(seq.poses)
        samples = build_samples(seq, cfg)
        heads = {tid: track_headings(tr.frames, tr.centers, cfg.heading_baseline, cfg.heading_max_lag) for tid, tr in seq.tracks.items()}
        for h in horizons:
            todo = [s for s in samples if s.t + h <= N - 1]
            for b0 in range(0, len(todo), batch):
                chunk = todo[b0:b0 + batch]
                with torch.no_grad():
                    pred = model(collate_samples([s.scene for s in chunk], [h] * len(chunk)))["action"]
                pred = pred.double().numpy()
                for s, p in zip(chunk, pred):
                    _score_sample(s, p[: len(s.scene.actor_ids)], seq, heads, h, cfg, sums[h])
    result = {"horizons": {}}
    for h in horizons:
        entry = {}
        for m in METHODS:
            d = sums[h][m]
            entry[m] = {
                "object_ade_m": _mean(d["obj"]),
                "object_yaw_deg": _mean(d["obj_yaw"], deg=True),
                "ego_ade_m": _mean(d["ego"]),
                "ego_yaw_deg": _mean(d["ego_yaw"], deg=True),
                "n_objects": len(d["obj"]),
                "n_ego": len(d["ego"]),
            }
        result["horizons"][str(h)] = entry
    return result


def _mean(v, deg=False):
    if not v:
        return None
    m = float(np.mean(v))
    return round(math.degrees(m) if deg else m, 5)


def _score_sample(s, pred, seq, heads, h, cfg, acc) -> None:
    sc = s.scene
    t = s.t
    P = seq.poses
    k = h - 1
    for i, aid in enumerate(sc.actor_ids):
        prior = sc.prior[i].astype(np.float64)
        if sc.is_ego[i]:
            true = s.action[k, i]
            prev = None
            if t >= 2:
                prev = se3.matrix_to_action(se3.invert_transform(P[t - 2]) @ P[t - 1])
            cands = {"policy": pred[i], "cv": se3.horizon_map(prior, float(h)), "ca": _ca(prior, prev, h),
                     "zero": np.zeros(6)}
            for m, a in cands.items():
                c_pred = P[t, :3, :3] @ a[:3] + P[t, :3, 3]
                acc[m]["ego"].append(float(np.linalg.norm(c_pred - P[t + h, :3, 3])))
                acc[m]["ego_yaw"].append(abs(float(_wrap(a[5] - true[5]))))
            continue
        tr = seq.tracks[aid]
        f = tr.frames
        if not (np.any(f == t - 1) and np.any(f == t) and np.any(f == t + h)):
            continue
        it, ih = int(np.nonzero(f == t)[0][0]), int(np.nonzero(f == t + h)[0][0])
        psi, pv = heads[aid]
        prev = _prev_step(f, tr.centers, psi, pv, t, sc.canon_R, cfg)
        cands = {"policy": pred[i], "cv": se3.horizon_map(prior, float(h)), "ca": _ca(prior, prev, h),
                 "zero": np.zeros(6)}
        names = list(cands)
        world = canonical_to_world_actions(np.stack([cands[m] for m in names]), sc.canon_R)
        yaw_ok = bool(pv[it] and pv[ih])
        true_yaw = float(_wrap(psi[ih] - psi[it]))
        for m, a in zip(names, world):
            c_pred = tr.centers[it] + a[:3]
            acc[m]["obj"].append(float(np.linalg.norm(c_pred - tr.centers[ih])))
            if yaw_ok:
                acc[m]["obj_yaw"].append(abs(float(_wrap(a[5] - true_yaw))))


def run(args) -> int:
    from .policy_data import parse_sequences

    torch.set_num_threads(max(1, args.threads))
    sids = parse_sequences(args.sequences)
    horizons = _parse_horizons(args.horizons)
    root = Path(args.data)
    if not root.is_dir():
        raise FileNotFoundError(f"--data: folder not found: {root}")
    if args.ckpt is None:
        from wamwarp.models.policy import load_default_policy

        model = load_default_policy()
    else:
        model = PolicyModel.load(args.ckpt)
    result = evaluate(model, root, sids, horizons, batch=args.batch)
    text = json.dumps(result, indent=2) + "\n"
    if args.json:
        from wamwarp._io import atomic_write_text

        jp = Path(args.json)
        jp.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(jp, text)
    sys.stdout.write(text)
    return 0
