"""How far below constant velocity can a predictor of the observed history go? (issue 14, docs/policy.md)

Two reference points for π on KITTI tracking, in the evaluation's terms (ADE over k = 1..h, ratio to CV,
groups ego / all objects / moving objects, as ``wamwarp eval-policy``):

* **ridge** — a linear predictor of the residual over CV, c_{t+k} − c_t − k·v_t, from the latest 8 per-step
  velocities (minus v_t), their validity and v_t, one ridge regression per k = 1..5 and per actor kind (ego:
  camera-t frame; objects: the policy's canonical frame, fitted on moving objects). Fitted on the training
  sequences (0000–0012 without 0004, 0011), its strength chosen on the validation split, reported on validation and
  test. A causal predictor: what the history linearly holds.
* **gated ridge** — all objects with two fits, one on moving and one on standing actors, picked per actor by the
  causal moving flag (mean speed over the observed window ≥ 0.5 m/s): a piecewise-linear predictor.
* **in-sample ridge on test** — the same regressions fitted on the test sequences themselves, strengths chosen on
  them too: no predictor one could select honestly, but the most any (gated) linear predictor of these features
  reaches on those pairs (with ~2,000 rows per kind and 36 features its optimism over a held-out fit is small).
* **oracle floor** (h = 1) — c_{t+1} from a quadratic least-squares fit through t−4..t *and* t+2..t+5: it knows
  the future track but not the label jitter at t+1, so no causal predictor should beat it.

Run from the repository root (about 5 minutes on one core)::

    .venv/bin/python examples/policy_ceilings.py --data ../shared/data/kitti_tracking/training
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np

from training.policy_data import build_samples, load_sequence
from wamwarp.models.policy import FEATURE_SETS, PolicyConfig

TRAIN = [f"{i:04d}" for i in range(13) if i not in (4, 11)]
VAL = ["0004", "0011"]
TEST = ["0013", "0014", "0015"]
HORIZONS = (1, 3, 5)
LAMBDAS = (0.001, 0.01, 0.1, 0.3, 1.0, 3.0)


def actor_rows(seq, samples, history: int):
    """One row per evaluated actor and t: (group, features [F], {k: residual over CV [3]}, {k: CV error})."""
    P = seq.poses
    rows = []
    for s in samples:
        sc, t = s.scene, s.t
        moving = sc.moving()
        for i, aid in enumerate(sc.actor_ids):
            if sc.is_ego[i]:  # camera-t frame, like the ego's prior and teacher
                R = P[t, :3, :3]
                vel, valid = np.zeros((history, 3)), np.zeros(history)
                for j, n in enumerate(range(t, max(0, t - history), -1)):
                    vel[history - 1 - j] = R.T @ (P[n, :3, 3] - P[n - 1, :3, 3])
                    valid[history - 1 - j] = 1.0
                prior = sc.prior[i, :3].astype(np.float64)
                future = {k: R.T @ (P[t + k, :3, 3] - P[t, :3, 3]) for k in range(1, 6) if t + k < len(P)}
                group = "ego"
            else:
                tr = seq.tracks[aid]
                f = tr.frames
                if not (np.any(f == t - 1) and np.any(f == t)):
                    continue  # the evaluation's pairs: observed at t − 1 and t
                it = int(np.nonzero(f == t)[0][0])
                vel = sc.tokens[i, :, 3:6].astype(np.float64) * np.asarray(PolicyConfig().velocity_scale)
                valid = sc.token_valid[i].astype(np.float64)
                if it - history + 1 <= 0:  # the track starts inside the window: its first slot has no velocity
                    first = int(np.nonzero(valid)[0][0])
                    vel[first], valid[first] = 0.0, 0.0
                prior = sc.prior[i, :3].astype(np.float64)
                future = {}
                for k in range(1, 6):  # every frame t+1..t+k observed, as the evaluation's ADE needs
                    if not all(np.any(f == t + q) for q in range(1, k + 1)):
                        break
                    future[k] = (tr.centers[int(np.nonzero(f == t + k)[0][0])] - tr.centers[it]) @ sc.canon_R
                group = "moving" if moving[i] else "standing"
            x = np.concatenate([((vel - prior) * valid[:, None]).ravel(), valid, prior, [1.0]])
            rows.append((group, x, {k: future[k] - k * prior for k in future}))
    return rows


def fit(rows, kind: str, lam: float) -> dict:
    """Ridge weights {k: [F, 3]} on the rows of one kind ("ego" or "moving")."""
    weights = {}
    for k in range(1, 6):
        X = np.array([x for g, x, r in rows if g == kind and k in r])
        Y = np.array([r[k] for g, x, r in rows if g == kind and k in r])
        weights[k] = np.linalg.solve(X.T @ X + lam * 1e-3 * len(X) * np.eye(X.shape[1]), X.T @ Y)
    return weights


def ratios(rows, weights: dict, groups) -> dict:
    """{group: [ridge ADE / CV ADE at h for h in HORIZONS]} (ADE over k = 1..h).

    ``weights`` is one {k: [F, 3]} for every row, or a mapping {row group: {k: [F, 3]}} (the gated fit)."""
    out = {}
    for group in groups:
        members = {"all": ("moving", "standing")}.get(group, (group,))
        line = []
        for h in HORIZONS:
            err, cv = [], []
            for g, x, r in rows:
                if g in members and all(k in r for k in range(1, h + 1)):
                    w = weights[g] if g in weights else weights  # gated: keyed by group; else by k
                    err.append(np.mean([np.linalg.norm(x @ w[k] - r[k]) for k in range(1, h + 1)]))
                    cv.append(np.mean([np.linalg.norm(r[k]) for k in range(1, h + 1)]))
            line.append(float(np.mean(err) / np.mean(cv)))
        out[group] = line
    return out


def best_fit(fit_rows, select_rows, kinds, groups):
    """Ridge per kind in ``kinds`` (one kind: its weights for every row; several: gated by the row's causal
    group), strengths chosen by the mean ratio on ``select_rows``; returns (strengths, {group: line})."""
    scored = []
    for lams in itertools.product(LAMBDAS, repeat=len(kinds)):
        fits = {kind: fit(fit_rows, kind, lam) for kind, lam in zip(kinds, lams)}
        weights = fits[kinds[0]] if len(kinds) == 1 else fits
        got = ratios(select_rows, weights, groups)
        scored.append((float(np.mean([v for line in got.values() for v in line])), lams, weights))
    _, lams, weights = min(scored, key=lambda s: s[0])
    return lams, weights


def report(title: str, lines) -> None:
    print(title)
    for split, group, lams, line in lines:
        strengths = ", ".join(f"{lam:g}" for lam in lams)
        print(f"  {split:4s} {group:7s} (λ {strengths}): " + " / ".join(f"{v:.3f}" for v in line))


def oracle_pairs(seq, samples, acc: dict) -> None:
    """Append (oracle error, CV error) at h = 1, in metres, per group to ``acc`` (module docstring)."""
    for s in samples:
        sc, t = s.scene, s.t
        moving = sc.moving()
        for i, aid in enumerate(sc.actor_ids):
            if sc.is_ego[i]:
                frames, C, group = np.arange(len(seq.poses)), seq.poses[:, :3, 3], "ego"
            else:
                tr = seq.tracks[aid]
                frames, C, group = tr.frames, tr.centers, "moving" if moving[i] else "standing"
            idx = {int(q): j for j, q in enumerate(frames)}
            if not all(q in idx for q in (t - 1, t, t + 1)):
                continue
            use = [q for q in (*range(t - 4, t + 1), *range(t + 2, t + 6)) if q in idx]
            if sum(q > t + 1 for q in use) < 2 or sum(q <= t for q in use) < 3:
                continue
            tau = np.array(use, dtype=np.float64) - (t + 1)
            coef = np.linalg.lstsq(np.c_[np.ones(len(use)), tau, tau**2], C[[idx[q] for q in use]], rcond=None)[0]
            true = C[idx[t + 1]]
            cv = 2 * C[idx[t]] - C[idx[t - 1]]
            for g in (group, "all") if group != "ego" else (group,):
                acc.setdefault(g, []).append((np.linalg.norm(coef[0] - true), np.linalg.norm(cv - true)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="KITTI tracking 'training' folder")
    args = ap.parse_args()
    cfg = PolicyConfig(features="motion", token_dim=FEATURE_SETS["motion"])
    data = {}
    for sid in TRAIN + VAL + TEST:
        seq = load_sequence(args.data, sid)
        samples = build_samples(seq, cfg)
        data[sid] = (seq, samples, actor_rows(seq, samples, cfg.history))
    rows = {name: [r for sid in sids for r in data[sid][2]] for name, sids in
            (("train", TRAIN), ("val", VAL), ("test", TEST))}
    held_out, in_sample = [], []
    for kinds, groups in ((("ego",), ("ego",)), (("moving",), ("all", "moving")), (("moving", "standing"), ("all",))):
        label = "gated" if len(kinds) > 1 else None
        lams, w = best_fit(rows["train"], rows["val"], kinds, groups)
        for split in ("val", "test"):
            for g, line in ratios(rows[split], w, groups).items():
                held_out.append((split, label or g, lams, line))
        lams, w = best_fit(rows["test"], rows["test"], kinds, groups)
        for g, line in ratios(rows["test"], w, groups).items():
            in_sample.append(("test", label or g, lams, line))
    report("ridge / CV ADE at h = " + " / ".join(map(str, HORIZONS)) + " (fitted on train, strength chosen on "
           "validation; 'gated': all objects with one fit for moving and one for standing actors)", held_out)
    report("in-sample ridge on test (fitted and its strength chosen on the test pairs themselves: a bound for "
           "linear predictors of these features, not a predictor one could select)", in_sample)
    print("oracle floor at h = 1 (knows t+2..t+5, not the jitter at t+1): oracle / CV")
    for split, sids in (("val", VAL), ("test", TEST)):
        acc = {}
        for sid in sids:
            oracle_pairs(data[sid][0], data[sid][1], acc)
        floor = {g: np.mean([a for a, _ in v]) / np.mean([b for _, b in v]) for g, v in acc.items()}
        print(f"  {split:4s} " + "  ".join(f"{g} {floor[g]:.3f}" for g in ("ego", "all", "moving")))


if __name__ == "__main__":
    main()
