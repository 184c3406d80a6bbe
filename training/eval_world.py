"""``wamwarp eval-world``: the world model W against rigid transport on synthetic sequences, per category.

For every prefix (sequence, frame t) of ``--data`` and every horizon h, both W and rigid transport step the
same ground-truth state with the same teacher actions (``training.world_data``); per category group
(``vehicle`` K = 1, ``two_wheeler`` K = 3, ``person`` K = 5)::

    world_model_epe_m / rigid_epe_m   mean 3D endpoint error of the splats vs their exact destinations (m)
    world_model_psnr / rigid_psnr      PSNR on the ground-truth masks at t+h of the group's objects, the full
                                       state rendered at the true camera of t+h, averaged over frames (dB)
    center_error_m                     mean over objects of |mean_j x̂_j − mean_j x_j^{t+h}| for W (m)
    rigid_center_error_m               the same for rigid transport
    n_splats, n_objects                splats and objects scored (summed over prefixes)

The JSON is ``{"horizons": {"3": {"person": {...}, ...}}, "meta": {...}}``.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from wamwarp.errors import UsageError

__all__ = ["add_arguments", "run", "evaluate", "GROUPS"]

GROUPS = ("vehicle", "two_wheeler", "person")


def add_arguments(p) -> None:
    p.add_argument("--ckpt", required=True, help="world-model checkpoint (.safetensors or folder), or 'default'")
    p.add_argument("--data", required=True, help="folder written by `wamwarp synth --out` (held-out seeds) or by "
                                                  "`wamwarp world-data --out` (real frames: the splats with a "
                                                  "correspondence are scored)")
    p.add_argument("--horizons", default="1,3", help="comma-separated horizons, frames")
    p.add_argument("--json", required=True, help="output JSON file")
    p.add_argument("--stride", type=int, default=2, help="pixel block per lifted Gaussian")


def _load_model(spec: str):
    from wamwarp.models.world_model import WorldModel, load_default_world_model

    if spec == "default":
        m = load_default_world_model()
        if m is None:
            raise UsageError("--ckpt default: no world model is shipped in wamwarp/assets/world_model/")
        return m
    if not Path(spec).exists():
        raise UsageError(f"--ckpt: {spec} not found")
    return WorldModel.load(spec)


def _psnr(img: np.ndarray, ref: np.ndarray, mask: np.ndarray) -> float:
    mse = float(((img - ref) ** 2)[mask].mean())
    return 10 * math.log10(1.0 / max(mse, 1e-10))


def _prefixes(data, horizons, stride: int):
    """(sequence names, prefixes): the prefixes of a `wamwarp world-data` folder, or those of every frame of a
    `wamwarp synth` folder's sequences (built lazily)."""
    from .world_data import load_sequences, make_prefix
    from .world_data_real import is_real_data, load_real_prefixes

    if is_real_data(data):
        pres = load_real_prefixes(data, horizons)
        return sorted({p.sid for p in pres}), pres
    seqs = load_sequences(data)
    return [s.sid for s in seqs], (make_prefix(s, t, horizons, stride=stride)
                                   for s in seqs for t in range(1, s.frames - max(horizons)))


def evaluate(model, data, horizons, *, stride: int = 2) -> dict:
    """The metrics dict (module docstring) of ``model`` on the sequences under ``data`` (a `wamwarp synth` folder,
    or a `wamwarp world-data` folder of real frames, where only the splats with a correspondence are scored)."""
    from wamwarp import Engine

    from .world_data import category_group

    sids, prefixes = _prefixes(data, horizons, stride)
    model.eval()
    rigid, world = Engine(world_model=None), Engine(world_model=model)
    acc = {h: {g: {"w": [], "r": [], "wp": [], "rp": [], "wc": [], "rc": [], "n_obj": 0} for g in GROUPS}
           for h in horizons}
    step_s = []
    for pre in prefixes:
        st = pre.state
        if not st.objects:
            continue
        bg = torch.tensor(st.meta.get("background", [0, 0, 0]), dtype=torch.float32)  # as train-world
        groups = np.empty(st.dynamic.count, dtype=object)
        for o in st.objects:
            groups[o.splat_start:o.splat_start + o.splat_count] = category_group(o.category)
        for tg in pre.targets:
            with torch.no_grad():
                t0 = time.perf_counter()
                sw = world.step(st, tg.actions, tg.h)
                step_s.append(time.perf_counter() - t0)
                sr = rigid.step(st, tg.actions, tg.h)
                cam = st.camera_at(tg.world_from_cam)
                iw = world.render(sw, cam, background=bg).rgb.numpy()
                ir = rigid.render(sr, cam, background=bg).rgb.numpy()
            mw, mr = sw.dynamic.means.numpy().astype(np.float64), sr.dynamic.means.numpy().astype(np.float64)
            ew, er = np.linalg.norm(mw - tg.dest, axis=1), np.linalg.norm(mr - tg.dest, axis=1)
            # only the splats with a correspondence (q > 0) are scored: on real frames those the cues carried to
            # t + h; a synthetic splat always has one (q = 1 or 0.5)
            scored = tg.conf > 0
            a = acc[tg.h]
            for g in GROUPS:
                sel = (groups == g) & scored
                if not sel.any():
                    continue
                a[g]["w"].append(ew[sel]); a[g]["r"].append(er[sel])
                ids = [o.id for o in st.objects if category_group(o.category) == g]
                mask = np.isin(tg.instance, ids)
                if mask.any():
                    a[g]["wp"].append(_psnr(iw, tg.image, mask)); a[g]["rp"].append(_psnr(ir, tg.image, mask))
            for o in st.objects:
                rows = np.arange(o.splat_start, o.splat_start + o.splat_count)
                rows = rows[scored[rows]]
                if not len(rows):
                    continue
                g = category_group(o.category)
                true_c = tg.dest[rows].mean(0)
                a[g]["wc"].append(float(np.linalg.norm(mw[rows].mean(0) - true_c)))
                a[g]["rc"].append(float(np.linalg.norm(mr[rows].mean(0) - true_c)))
                a[g]["n_obj"] += 1
    out = {"horizons": {}, "meta": {"sequences": sids, "data": str(data), "stride": stride,
                                    "world_step_s_mean": float(np.mean(step_s)) if step_s else None}}
    for h in horizons:
        res = {}
        for g in GROUPS:
            a = acc[h][g]
            if not a["w"]:
                res[g] = {"world_model_epe_m": None, "rigid_epe_m": None, "world_model_psnr": None, "rigid_psnr": None,
                          "center_error_m": None, "rigid_center_error_m": None, "n_splats": 0, "n_objects": 0}
                continue
            ew, er = np.concatenate(a["w"]), np.concatenate(a["r"])
            res[g] = {"world_model_epe_m": float(ew.mean()), "rigid_epe_m": float(er.mean()),
                      "epe_ratio": float(ew.mean() / max(er.mean(), 1e-12)),
                      "world_model_psnr": float(np.mean(a["wp"])) if a["wp"] else None,
                      "rigid_psnr": float(np.mean(a["rp"])) if a["rp"] else None,
                      "center_error_m": float(np.mean(a["wc"])), "rigid_center_error_m": float(np.mean(a["rc"])),
                      "n_splats": int(len(ew)), "n_objects": int(a["n_obj"])}
        out["horizons"][str(h)] = res
    return out


def run(args) -> int:
    from wamwarp._io import atomic_write_json

    from .train_world import _parse_horizons

    horizons = _parse_horizons(args.horizons)
    if args.stride < 1:
        raise UsageError(f"--stride: must be ≥ 1, got {args.stride}")
    if not Path(args.data).is_dir():
        raise UsageError(f"--data: {args.data} is not a folder")
    torch.set_num_threads(1)
    model = _load_model(args.ckpt)
    res = evaluate(model, args.data, horizons, stride=args.stride)
    res["meta"]["ckpt"] = str(args.ckpt)
    atomic_write_json(args.json, res)
    for h, per in res["horizons"].items():
        for g, r in per.items():
            if r["n_splats"]:
                print(f"h={h} {g:12s} EPE W {r['world_model_epe_m']:.4f} m vs rigid {r['rigid_epe_m']:.4f} m "
                      f"(×{r['epe_ratio']:.3f}); PSNR W {r['world_model_psnr']} vs rigid {r['rigid_psnr']}; "
                      f"{r['n_objects']} objects, {r['n_splats']} splats", file=sys.stderr)
    return 0
