"""Save or compare the rasterizer's images and gradients on fixed scenes: the check that a rasterizer change is
bit-identical (or within a tolerance) to the code before it.

    python examples/raster_fingerprint.py save before.pt          # on the old code
    python examples/raster_fingerprint.py compare before.pt [--tol 1e-6]   # on the new code
    python examples/raster_fingerprint.py accuracy [--json out.json]       # float32 against float64, same code

Scenes: the test suite's random scenes (float32 and float64, 1 and 2 threads, scatter and radix binning, with
attribution and a pose gradient) and the two benchmark scenes of ``bench_raster.py`` (100k Gaussians at 621×188,
300k at 1242×375). Compared: rgb, alpha, depth, depth_sum, attribution and the gradients of every input.
``--tol`` is relative to each array's largest magnitude (at least 1); 0 asks for bit-identical arrays.

``accuracy`` renders the two benchmark scenes in float32 and in float64 (same kernels, same Gaussians) and prints
how far the float32 images and gradients are from the float64 ones: the pixels off by more than 1e-6, the mean
and the largest error. A change to the float32 arithmetic (an exp, an order of sums) cannot be bit-identical at
the few pixels whose stop decision (T ≤ 1e-4) sits within rounding of the threshold; these figures, run before
and after such a change, show whether it moved the image away from the exact one.
"""

import argparse
import importlib.util
from pathlib import Path

import torch

import wamwarp

HERE = Path(__file__).resolve().parent
PARAMS = ("means", "rotations", "log_scales", "opacity_logits", "sh")


def _module(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def render_and_grads(scene, cam, ids=None, threads=2, binning=None) -> dict:
    """Images and input gradients of a fixed random-weighted loss over every output."""
    leaves = {k: scene[k].clone().requires_grad_(True) for k in PARAMS}
    dt = scene["means"].dtype
    pose = torch.tensor(cam.world_from_cam, dtype=dt, requires_grad=True)
    bg = torch.tensor([0.3, 0.1, 0.6], dtype=dt, requires_grad=True)
    out = wamwarp.render(dict(leaves, object_id=scene.get("object_id")), cam, world_from_cam=pose, background=bg,
                         attribution_ids=ids, threads=threads, binning=binning)
    gen = torch.Generator().manual_seed(0)
    loss = (out.rgb * torch.randn(out.rgb.shape, generator=gen, dtype=dt)).sum()
    loss = loss + (out.alpha * torch.randn(out.alpha.shape, generator=gen, dtype=dt)).sum()
    loss = loss + 0.1 * (out.depth_sum * torch.randn(out.depth_sum.shape, generator=gen, dtype=dt)).sum()
    loss = loss + 0.01 * (out.depth * (out.alpha.detach() > 0.2)).sum()
    if ids is not None:
        loss = loss + (out.attribution * torch.randn(out.attribution.shape, generator=gen, dtype=dt)).sum()
    loss.backward()
    res = dict(rgb=out.rgb, alpha=out.alpha, depth=out.depth, depth_sum=out.depth_sum)
    if ids is not None:
        res["attribution"] = out.attribution
    res.update({"grad_" + k: v.grad for k, v in leaves.items()})
    res.update(grad_pose=pose.grad, grad_background=bg.grad)
    return {k: v.detach().clone() for k, v in res.items()}


def fingerprint(with_bench_scenes: bool = True) -> dict:
    tests = _module(HERE.parent / "tests" / "test_raster.py", "_raster_tests")
    out = {}
    for n, seed, kind, deg, dt in [(2000, 2, "mixed", 3, torch.float32), (1500, 11, "overlap", 1, torch.float32),
                                   (1000, 12, "aniso", 2, torch.float32), (40, 20, "overlap", 2, torch.float64)]:
        scene, cam = tests.make_scene(n, seed, kind=kind, sh_degree=deg, n_objects=2, dtype=dt)
        for threads in (1, 2):
            for binning in ("scatter", "radix"):
                out[f"test{seed}_{threads}threads_{binning}"] = render_and_grads(scene, cam, [-1, 0, 1], threads,
                                                                                   binning)
    if with_bench_scenes:
        bench = _module(HERE / "bench_raster.py", "_bench_raster")
        for key, n, w, h in (("a", 100_000, 621, 188), ("b", 300_000, 1242, 375)):
            scene, cam, _ = bench.build_scene(n, w, h)
            out[f"bench_{key}"] = render_and_grads(scene, cam)
    return out


def compare(before: dict, after: dict, tol: float) -> int:
    bad = 0
    for case, arrays in before.items():
        for name, x in arrays.items():
            y = after[case][name]
            diff = (x - y).abs().max().item() if x.numel() else 0.0
            ok = torch.equal(x, y) if tol == 0 else diff <= tol * max(1.0, x.abs().max().item())
            if not ok:
                bad += 1
                limit = tol * max(1.0, x.abs().max().item())
                over = int(((x - y).abs() > limit).sum()) if x.numel() else 0
                print(f"differs: {case}.{name}: max |Δ| {diff:.3g} (max |x| {x.abs().max().item():.3g}); "
                      f"{over} of {x.numel()} elements beyond {limit:.3g}")
    print(f"{sum(len(a) for a in before.values())} arrays compared, {bad} differ "
          f"({'bit-identical required' if tol == 0 else f'relative tolerance {tol:g}'})")
    return bad


def accuracy() -> dict:
    """float32 against float64 on the benchmark scenes: per image, the pixels off by more than 1e-6 (largest
    channel), the mean and max |Δ|; per gradient, the max |Δ| relative to the float64 array's largest magnitude
    (large for single Gaussians at a stop flip, and for the pose and background, sums of random-signed terms)."""
    bench = _module(HERE / "bench_raster.py", "_bench_raster")
    out = {}
    for key, n, w, h in (("a", 100_000, 621, 188), ("b", 300_000, 1242, 375)):
        scene, cam, _ = bench.build_scene(n, w, h)
        f32 = render_and_grads(scene, cam)
        f64 = render_and_grads({k: v.double() for k, v in scene.items()}, cam)
        res = {}
        for name in ("rgb", "alpha", "depth_sum"):
            err = (f32[name].double() - f64[name]).abs().reshape(h * w, -1).amax(1)
            res[name] = {"pixels_over_1e-6": int((err > 1e-6).sum()), "mean_abs": float(err.mean()),
                         "max_abs": float(err.max())}
        for name in [k for k in f32 if k.startswith("grad_")]:
            scale = max(f64[name].abs().max().item(), 1e-30)
            res[name] = {"max_rel": (f32[name].double() - f64[name]).abs().max().item() / scale}
        out[f"bench_{key}"] = res
        for name, r in res.items():
            print(f"bench_{key} {name}: " + ", ".join(f"{k} {v}" if isinstance(v, int) else f"{k} {v:.3g}"
                                                     for k, v in r.items()))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", choices=("save", "compare", "accuracy"))
    ap.add_argument("path", type=Path, nargs="?", help="fingerprint file (save, compare)")
    ap.add_argument("--json", type=Path, help="accuracy: write the figures here")
    ap.add_argument("--tol", type=float, default=0.0)
    ap.add_argument("--quick", action="store_true", help="test scenes only (no benchmark scenes)")
    args = ap.parse_args(argv)
    if args.mode == "accuracy":
        res = accuracy()
        if args.json:
            import json

            args.json.write_text(json.dumps(res, indent=2))
        return 0
    if args.path is None:
        ap.error(f"{args.mode}: the fingerprint file is required")
    fp = fingerprint(not args.quick)
    if args.mode == "save":
        torch.save(fp, args.path)
        print(f"wrote {args.path} ({len(fp)} cases)")
        return 0
    before = torch.load(args.path)
    if args.quick:
        before = {k: v for k, v in before.items() if k in fp}
    return 1 if compare(before, fp, args.tol) else 0


if __name__ == "__main__":
    raise SystemExit(main())
