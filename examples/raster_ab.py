"""Paired A/B of the rasterizer against an older revision, in one process: scene (a) (or ``--scene b``) of
``bench_raster.py``.

    python examples/raster_ab.py --base f4dab26 [--pairs 20] [--scene b]

The ``kernels`` package of revision ``--base`` is extracted (``git archive``) into a temporary folder as the
package ``kernels_base`` (its Warp modules renamed, so both builds coexist), and the two rasterizers run
alternately, pair by pair, so that a machine's changing load hits both alike. Per pair and per side: the
2-thread forward and backward (``loss.backward()``) in wall time and as critical paths in per-thread CPU time
(the main thread's serial part plus each parallel section's slowest job, as ``bench_raster.py`` computes them),
and the 1-thread forward and backward in wall and per-thread CPU time. The forward alone runs as a forward that
no backward follows (``RasterPlan(backward=False)`` where the revision has it: no row blend masks, as
``wamwarp.render`` under ``no_grad``); the backward's forward writes them. Printed: medians per side and the median of
the per-pair ratios new/base (robust to load drifting between pairs), and whether the gradients of the two
sides are bit-identical. Wall figures mean something only on a quiet machine; the CPU ones hold under load.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import io
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
FIELDS = ("means", "rotations", "log_scales", "opacity_logits", "sh")


def load_base(rev: str, into: Path):
    """Import revision ``rev``'s ``kernels`` package as ``kernels_base`` (Warp modules ``kernels_base.raster.*``)."""
    blob = subprocess.run(["git", "-C", str(REPO), "archive", rev, "kernels"], check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
        tar.extractall(into, filter="data")
    (into / "kernels").rename(into / "kernels_base")
    common = into / "kernels_base" / "raster_common.py"
    common.write_text(common.read_text().replace('f"kernels.raster.{suffix}.{stage}"',
                                                 'f"kernels_base.raster.{suffix}.{stage}"'))
    package = into / "kernels_base"
    spec = importlib.util.spec_from_file_location("kernels_base", package / "__init__.py",
                                                  submodule_search_locations=[str(package)])
    module = importlib.util.module_from_spec(spec)
    sys.modules["kernels_base"] = module  # the package's relative imports resolve through it
    spec.loader.exec_module(module)
    return importlib.import_module("kernels_base.raster")


def _measure(mod, prepare, timed):
    """(wall s, critical path s, serial s) of ``timed(prepare())`` with ``mod``'s parallel sections instrumented."""
    orig = mod._run_parallel
    sections = []

    def run_parallel(jobs):
        cpu = [0.0] * len(jobs)

        def wrap(i, job):
            def run():
                t = time.thread_time()
                job()
                cpu[i] = time.thread_time() - t
            return run
        orig([wrap(i, j) for i, j in enumerate(jobs)])
        sections.append(cpu)

    arg = prepare()
    mod._run_parallel = run_parallel
    try:
        w0, t0 = time.perf_counter(), time.thread_time()
        timed(arg)
        wall, main = time.perf_counter() - w0, time.thread_time() - t0
    finally:
        mod._run_parallel = orig
    serial = main - sum(c[0] for c in sections)
    return wall, serial + sum(max(c) for c in sections), serial


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", required=True, help="git revision to compare with (e.g. f4dab26)")
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--scene", choices=("a", "b"), default="a", help="(a) 100k Gaussians 621×188, (b) 300k 1242×375")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    spec = importlib.util.spec_from_file_location("bench_raster", REPO / "examples" / "bench_raster.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    import wamwarp
    import kernels.raster as new

    with tempfile.TemporaryDirectory() as tmp:
        base = load_base(args.base, Path(tmp))
        scene, cam, _ = bench.build_scene(*{"a": (100_000, 621, 188), "b": (300_000, 1242, 375)}[args.scene])
        n = scene["means"].shape[0]
        leaves = {k: v.clone().requires_grad_(True) for k, v in scene.items()}
        gen = torch.Generator().manual_seed(0)
        w_rgb = torch.randn(cam.height, cam.width, 3, generator=gen)
        w_alpha = torch.randn(cam.height, cam.width, generator=gen)
        dev = wamwarp._warp.resolve_device("cpu")
        vm = torch.as_tensor(cam.cam_from_world, dtype=torch.float32)
        bg, slot = torch.zeros(3), torch.full((n,), -1, dtype=torch.int32)

        def render(mod, src, threads, backward=True):
            # a forward that no backward follows says so where the revision's plan can (no row masks then, as in
            # wamwarp.render under no_grad)
            extra = {} if "backward" not in getattr(mod.RasterPlan, "__dataclass_fields__", {}) else {"backward": backward}
            plan = mod.RasterPlan(width=cam.width, height=cam.height, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy,
                                  near=cam.near, far=cam.far, sh_count=scene["sh"].shape[1], device=dev,
                                  threads=threads, **extra)
            out = mod.Rasterize.apply(plan, *(src[k] for k in FIELDS), vm, bg, slot)
            plan.saved = None
            return out

        def loss(mod, threads):
            for v in leaves.values():
                v.grad = None
            rgb, alpha, _, depth, _ = render(mod, leaves, threads)
            return (rgb * w_rgb).sum() + (alpha * w_alpha).sum() + 1e-2 * depth.sum()

        sides = {"base": base, "new": new}
        grads = {}
        for name, mod in sides.items():  # warm-up (compile / load) and the gradients to compare
            render(mod, scene, 2)
            loss(mod, 2).backward()
            grads[name] = [leaves[k].grad.clone() for k in FIELDS]
        same = all(torch.equal(a, b) for a, b in zip(grads["base"], grads["new"]))
        rows = {name: {key: [] for key in ("fwd_wall", "fwd_crit", "fwd_serial", "bwd_wall", "bwd_crit",
                                           "bwd_serial", "fwd_1thread", "bwd_1thread", "fwd_1thread_wall",
                                           "bwd_1thread_wall")} for name in sides}
        for i in range(args.pairs):
            for name in (("base", "new") if i % 2 == 0 else ("new", "base")):
                mod, r = sides[name], rows[name]
                for part, prepare, timed in (("fwd", lambda: None, lambda _: render(mod, scene, 2, False)),
                                             ("bwd", lambda: loss(mod, 2), lambda lo: lo.backward())):
                    wall, crit, serial = _measure(mod, prepare, timed)
                    r[part + "_wall"].append(wall)
                    r[part + "_crit"].append(crit)
                    r[part + "_serial"].append(serial)
                for part, prepare, timed in (("fwd", lambda: None, lambda _: render(mod, scene, 1, False)),
                                             ("bwd", lambda: loss(mod, 1), lambda lo: lo.backward())):
                    wall, cpu, _ = _measure(mod, prepare, timed)
                    r[part + "_1thread"].append(cpu)
                    r[part + "_1thread_wall"].append(wall)
        print(f"scene ({args.scene}), {args.pairs} pairs, base {args.base} vs the working tree; gradients (2 threads) "
              f"bit-identical: {same}")
        for key in rows["base"]:
            b, w = rows["base"][key], rows["new"][key]
            ratio = statistics.median(y / x for x, y in zip(b, w) if x > 0)
            print(f"  {key:12s} median base {1e3 * statistics.median(b):8.2f} ms, new {1e3 * statistics.median(w):8.2f} ms;"
                  f" fastest {1e3 * min(b):8.2f} / {1e3 * min(w):8.2f} ms; median paired ratio new/base {ratio:.3f}")
        med = {name: {k: statistics.median(v) for k, v in rows[name].items()} for name in sides}
        for name in sides:
            m = med[name]
            print(f"  {name}: 2-thread speed-up from the medians: forward {m['fwd_1thread_wall'] / m['fwd_wall']:.2f} "
                  f"wall, {m['fwd_1thread'] / m['fwd_crit']:.2f} critical path; backward "
                  f"{m['bwd_1thread_wall'] / m['bwd_wall']:.2f} wall, {m['bwd_1thread'] / m['bwd_crit']:.2f} critical path; "
                  f"(forward + backward) / forward {(m['fwd_wall'] + m['bwd_wall']) / m['fwd_wall']:.2f} wall, "
                  f"{(m['fwd_crit'] + m['bwd_crit']) / m['fwd_crit']:.2f} critical path")

if __name__ == "__main__":
    main()
