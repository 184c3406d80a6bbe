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

Beside those keys every method reports trajectory errors per group (issue 14), each ``{"ade_m", "fde_m", "n"}``:
``all_objects`` (labelled actors observed at t−1, t and every frame t+1..t+h), ``moving_objects`` (those of them
whose mean speed over the observed window — the latest ≤ 8 observations ≤ t — is ≥ 0.5 m/s) and ``ego``.
ADE = mean over k = 1..h of the centre error of the prediction queried at horizon k; FDE = the error at h (the
policy is queried once per k: it predicts target-horizon actions, no roll-out).
"""

from __future__ import annotations

import json
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from wamwarp import se3
from wamwarp.errors import UsageError
from wamwarp.models.policy import (MOVING_SPEED_MPS, PolicyModel, canonical_to_world_actions, collate_samples,
                                   track_headings)

__all__ = ["add_arguments", "run", "evaluate", "selection_score", "GROUPS"]

METHODS = ("policy", "cv", "ca", "zero")
GROUPS = ("all_objects", "moving_objects", "ego")


def add_arguments(p) -> None:
    p.add_argument("--ckpt", default=None, help="policy checkpoint (.safetensors or its folder); default: shipped one")
    p.add_argument("--data", required=True, help="KITTI tracking 'training' folder")
    p.add_argument("--sequences", default="0013-0015", help="evaluation sequences, e.g. 0013-0015")
    p.add_argument("--horizons", default="1,3,5", help="comma-separated integer horizons in frames")
    p.add_argument("--json", default=None, help="write the metrics JSON to this file (atomically)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--batch", type=int, default=256, help="samples per model evaluation (≥ 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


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


def evaluate(model: PolicyModel, root, sids, horizons, *, batch: int = 256, progress: bool = False,
             sequences: dict | None = None, samples: dict | None = None, groups_only: bool = False) -> dict:
    """Metrics JSON (module docstring) of ``model`` on sequences ``sids`` of ``root`` at ``horizons`` (frames).

    ``sequences`` / ``samples`` (optional) map sid → already loaded ``policy_data.SequenceTracks`` / its
    ``build_samples`` list (validation during training reuses them); ``groups_only`` computes only the group
    errors (the selection score's inputs; the original keys are then None). Raises ValueError when ``batch`` < 1
    or a horizon leaves no query in any sequence.
    """
    from tqdm import tqdm

    from .policy_data import build_samples, load_sequence

    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"--batch: samples per model evaluation must be an integer ≥ 1, got {batch!r}")
    horizons = sorted(set(int(h) for h in horizons))
    cfg = model.config
    samples_by_sid = samples
    seqs = {sid: (sequences or {}).get(sid) or load_sequence(root, sid) for sid in sids}
    longest = max(len(sq.poses) for sq in seqs.values())
    too_long = [h for h in horizons if h > longest - 2]
    if too_long:
        raise ValueError(f"--horizons: h = {too_long} leaves no query in sequences {list(sids)} (the longest has "
                         f"{longest} frames: a query needs 1 ≤ t and t + h ≤ N − 1, so h ≤ {longest - 2})")
    hmax = max(horizons)
    sums = {h: {m: {"obj": [], "obj_yaw": [], "ego": [], "ego_yaw": []} for m in METHODS} for h in horizons}
    traj = {h: {m: defaultdict(list) for m in METHODS} for h in horizons}
    bar = tqdm(total=len(sids) * hmax, desc="eval-policy", unit="horizon", disable=not progress, file=sys.stderr)
    for sid in sids:
        seq = seqs[sid]
        N = len(seq.poses)
        samples = (samples_by_sid or {}).get(sid) or build_samples(seq, cfg)
        heads = {tid: track_headings(tr.frames, tr.centers, cfg.heading_baseline, cfg.heading_max_lag)
                 for tid, tr in seq.tracks.items()}
        preds = {}  # (t, k) -> policy actions [A, 6] (model frame)
        for k in range(1, hmax + 1):
            todo = [s for s in samples if s.t + k <= N - 1]
            for b0 in range(0, len(todo), batch):
                chunk = todo[b0:b0 + batch]
                with torch.no_grad():
                    out = model(collate_samples([s.scene for s in chunk], [k] * len(chunk)))["action"]
                for s, p in zip(chunk, out.double().numpy()):
                    preds[(s.t, k)] = p[: len(s.scene.actor_ids)]
            bar.update(1)
        for s in samples:
            errs = _centre_errors(s, preds, seq, heads, hmax, cfg)
            for h in horizons:
                if s.t + h <= N - 1:
                    if not groups_only:
                        _score_sample(s, preds[(s.t, h)], seq, heads, h, cfg, sums[h])
                    _score_trajectories(s, errs, seq, h, traj[h])
    bar.close()
    result = {"horizons": {}, "sequences": list(sids), "moving_speed_mps": MOVING_SPEED_MPS}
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
            for g in GROUPS:
                rows = traj[h][m][g]
                entry[m][g] = {"ade_m": _mean([r[0] for r in rows]), "fde_m": _mean([r[1] for r in rows]),
                               "n": len(rows)}
        result["horizons"][str(h)] = entry
    return result


def selection_score(result: dict, horizons=(1, 3, 5)) -> float:
    """Model-selection score (lower is better; the CV prior scores 1): the mean over ``horizons`` and the three
    groups (all objects, moving objects, ego) of policy ADE / CV ADE. Groups without pairs are left out."""
    ratios = []
    for h in horizons:
        e = result["horizons"][str(h)]
        for g in GROUPS:
            p, c = e["policy"][g]["ade_m"], e["cv"][g]["ade_m"]
            if p is not None and c:
                ratios.append(p / c)
    if not ratios:
        raise ValueError("validation: no evaluated pair in the validation sequences")
    return float(np.mean(ratios))


def _mean(v, deg=False):
    if not v:
        return None
    m = float(np.mean(v))
    return round(math.degrees(m) if deg else m, 5)


def _centre_errors(s, preds, seq, heads, hmax, cfg) -> dict:
    """Centre errors (m) of every method at every horizon k = 1..min(hmax, N−1−t) for the rows of sample s:
    {(row, k): {method: error}} for the ego and for objects observed at t−1, t and t+k."""
    sc, t, P = s.scene, s.t, seq.poses
    N = len(P)
    A = len(sc.actor_ids)
    prior = sc.prior.astype(np.float64)  # [A, 6]
    ego_prev = se3.matrix_to_action(se3.invert_transform(P[t - 2]) @ P[t - 1]) if t >= 2 else None
    rows = []  # (row, it, track, prev-step action or None)
    for i, aid in enumerate(sc.actor_ids):
        if sc.is_ego[i]:
            rows.append((i, None, None, ego_prev))
            continue
        tr = seq.tracks[aid]
        f = tr.frames
        if not (np.any(f == t - 1) and np.any(f == t)):
            continue
        psi, pv = heads[aid]
        rows.append((i, int(np.nonzero(f == t)[0][0]), tr, _prev_step(f, tr.centers, psi, pv, t, sc.canon_R, cfg)))
    out = {}
    for k in range(1, min(hmax, N - 1 - t) + 1):
        cv = se3.horizon_map(prior, float(k))  # [A, 6], one call for the scene
        pol = preds[(t, k)]
        for i, it, tr, prev in rows:
            ca = cv[i] if prev is None else k * prior[i] + 0.5 * k * (k + 1) * (prior[i] - prev)
            cands = (("policy", pol[i]), ("cv", cv[i]), ("ca", ca), ("zero", np.zeros(6)))
            if tr is None:  # ego: camera-t translation → world through P_t
                true = P[t + k, :3, 3]
                out[(i, k)] = {m: float(np.linalg.norm(P[t, :3, :3] @ a[:3] + P[t, :3, 3] - true)) for m, a in cands}
                continue
            ik = np.nonzero(tr.frames == t + k)[0]
            if ik.size == 0:
                continue
            true = tr.centers[int(ik[0])]
            # object translations are canonical-frame: world = canon_R · t (canonical_to_world_actions' t-part)
            out[(i, k)] = {m: float(np.linalg.norm(tr.centers[it] + sc.canon_R @ a[:3] - true)) for m, a in cands}
    return out


def _score_trajectories(s, errs, seq, h, acc) -> None:
    """ADE over k = 1..h and FDE at h per group, for the rows of s that have an error at every k ≤ h."""
    sc = s.scene
    moving = sc.moving()
    for i in range(len(sc.actor_ids)):
        if not all((i, k) in errs for k in range(1, h + 1)):
            continue
        groups = ["ego"] if sc.is_ego[i] else (["all_objects", "moving_objects"] if moving[i] else ["all_objects"])
        for m in METHODS:
            e = [errs[(i, k)][m] for k in range(1, h + 1)]
            for g in groups:
                acc[m][g].append((float(np.mean(e)), e[-1]))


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


def _check_json_path(text) -> Path:
    jp = Path(text)
    if jp.is_dir():
        raise UsageError(f"--json: {jp} is a folder; give the path of the JSON file to write")
    for parent in jp.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UsageError(f"--json: {parent} is a file, so {jp} cannot be written")
            break
    return jp


def run(args) -> int:
    from .policy_data import parse_sequences

    if args.threads < 1:
        raise UsageError(f"--threads: must be ≥ 1, got {args.threads}")
    if args.batch < 1:
        raise UsageError(f"--batch: samples per model evaluation must be ≥ 1, got {args.batch}")
    jp = _check_json_path(args.json) if args.json else None
    torch.set_num_threads(args.threads)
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
    result = evaluate(model, root, sids, horizons, batch=args.batch, progress=not args.quiet)
    text = json.dumps(result, indent=2) + "\n"
    if jp is not None:
        from wamwarp._io import atomic_write_text

        atomic_write_text(jp, text)
    sys.stdout.write(text)
    return 0
