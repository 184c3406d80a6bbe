"""wamwarp's rasterizer side by side with OpenSplat's CPU rasterizer, on the same scene and image.

OpenSplat (https://github.com/pierotofy/OpenSplat, AGPL-3.0) is the 3DGS trainer CPU users actually have; its CPU
path projects with torch ops and rasterizes with ``rasterizer/gsplat-cpu/gsplat_cpu.cpp``. This script fetches
nothing: point it at a local OpenSplat checkout and it builds that file as a torch C++ extension
(``torch.utils.cpp_extension.load``, into ``--build-dir``, reused by later runs) behind a thin binding of its own, then times

* forward: projection + SH colour + rasterization of one image;
* forward + backward: the same plus ``loss.backward()`` of a fixed random-weighted loss on the image, down to the
  means, scales, rotations, opacities and SH coefficients (OpenSplat: its C++ backward + torch autograd through
  its projection; wamwarp: its hand-written backward).

Same Gaussians, same camera, same image size. OpenSplat samples pixel j at the integer coordinate j (wamwarp at
j + ½), so its principal point is shifted by half a pixel; its depth sort reads the depth tensor's raw memory,
so it is given a contiguous one. Its rules differ a little (α clamp 0.999 in its forward, a box of 3σ + 2 px, no
tiles), so the two images agree closely but not exactly; the script prints how closely.

    python examples/bench_opensplat.py --opensplat ~/src/OpenSplat [--scene a] [--repeats 5] [--json out.json]

Skips (exit 0, with the reason) when the checkout, a C++ compiler or ninja is missing.
"""

import argparse
import importlib.util
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import wamwarp

HERE = Path(__file__).resolve().parent
SOURCES = ("rasterizer/gsplat-cpu/gsplat_cpu.cpp", "rasterizer/gsplat-cpu/bindings.h", "rasterizer/gsplat/config.h")

# Our binding: exposes OpenSplat's CPU functions to Python (its per-pixel lists cross as an opaque handle).
BINDING = r"""
#include <torch/extension.h>
#include "bindings.h"

static std::tuple<torch::Tensor, torch::Tensor, torch::Tensor, torch::Tensor, torch::Tensor> project(
        torch::Tensor means, torch::Tensor scales, torch::Tensor quats, torch::Tensor viewmat, torch::Tensor projmat,
        double fx, double fy, double cx, double cy, int64_t height, int64_t width) {
    return project_gaussians_forward_tensor_cpu((int)means.size(0), means, scales, 1.0f, quats, viewmat, projmat,
                                                (float)fx, (float)fy, (float)cx, (float)cy, (unsigned)height,
                                                (unsigned)width, 0.01f);
}

static std::tuple<torch::Tensor, torch::Tensor, int64_t> raster_forward(
        int64_t width, int64_t height, torch::Tensor xys, torch::Tensor conics, torch::Tensor colors,
        torch::Tensor opacity, torch::Tensor background, torch::Tensor cov2d, torch::Tensor depths) {
    auto out = rasterize_forward_tensor_cpu((int)width, (int)height, xys, conics, colors, opacity, background,
                                            cov2d, depths.contiguous());
    return {std::get<0>(out), std::get<1>(out), reinterpret_cast<int64_t>(std::get<2>(out))};
}

static std::tuple<torch::Tensor, torch::Tensor, torch::Tensor, torch::Tensor> raster_backward(
        int64_t height, int64_t width, torch::Tensor xys, torch::Tensor conics, torch::Tensor colors,
        torch::Tensor opacity, torch::Tensor background, torch::Tensor cov2d, torch::Tensor depths,
        torch::Tensor final_ts, int64_t handle, torch::Tensor v_out, torch::Tensor v_alpha) {
    auto lists = reinterpret_cast<std::vector<int32_t> *>(handle);
    auto out = rasterize_backward_tensor_cpu((int)height, (int)width, xys, conics, colors, opacity, background,
                                             cov2d, depths, final_ts, lists, v_out, v_alpha);
    delete[] lists;
    return out;
}

static void raster_free(int64_t handle) { delete[] reinterpret_cast<std::vector<int32_t> *>(handle); }

static torch::Tensor sh(int64_t degree, torch::Tensor viewdirs, torch::Tensor coeffs) {
    return compute_sh_forward_tensor_cpu((int)viewdirs.size(0), (int)degree, (int)degree, viewdirs, coeffs);
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
    m.def("project", &project);
    m.def("raster_forward", &raster_forward);
    m.def("raster_backward", &raster_backward);
    m.def("raster_free", &raster_free);
    m.def("sh", &sh);
}
"""


def skip(reason: str) -> dict:
    print(f"skipped: {reason}")
    return {"skipped": reason}


def missing_prerequisite(opensplat: Path | None) -> str | None:
    """Why the benchmark cannot run here, or None."""
    if opensplat is None:
        return "no OpenSplat checkout given (--opensplat DIR)"
    absent = [s for s in SOURCES if not (opensplat / s).is_file()]
    if absent:
        return f"{opensplat}: missing {', '.join(absent)} (not an OpenSplat checkout?)"
    if not (shutil.which(os.environ.get("CXX", "c++")) or shutil.which("g++")):
        return "no C++ compiler (c++ / g++ / $CXX) on PATH"
    try:
        from torch.utils.cpp_extension import verify_ninja_availability

        verify_ninja_availability()
    except RuntimeError:
        return "ninja is not installed (torch.utils.cpp_extension.load needs it)"
    return None


def build_extension(opensplat: Path, build_dir: Path, verbose: bool = False):
    from torch.utils.cpp_extension import load

    binding = build_dir / "opensplat_binding.cpp"
    binding.write_text(BINDING)
    return load(name="opensplat_cpu_bench", sources=[str(binding), str(opensplat / SOURCES[0])],
                extra_include_paths=[str(opensplat / "rasterizer" / "gsplat-cpu")],
                extra_cflags=["-O3", "-march=native"], build_directory=str(build_dir), verbose=verbose)


class OpenSplatRasterize(torch.autograd.Function):
    """OpenSplat's CPU forward / backward as a torch op (the per-pixel lists live between the two)."""

    @staticmethod
    def forward(ctx, ext, xys, conics, colors, opacity, cov2d, depths, background, width, height):
        img, final_ts, handle = ext.raster_forward(width, height, xys, conics, colors, opacity, background,
                                                   cov2d, depths)
        ctx.ext, ctx.handle, ctx.size = ext, handle, (width, height)
        ctx.save_for_backward(xys, conics, colors, opacity, background, cov2d, depths, final_ts)
        return img

    @staticmethod
    def backward(ctx, v_img):
        xys, conics, colors, opacity, background, cov2d, depths, final_ts = ctx.saved_tensors
        width, height = ctx.size
        v_img = v_img.contiguous()
        v_xy, v_conic, v_colors, v_opacity = ctx.ext.raster_backward(
            height, width, xys, conics, colors, opacity, background, cov2d, depths, final_ts, ctx.handle, v_img,
            torch.zeros_like(v_img[..., 0]))
        ctx.handle = None
        return None, v_xy, v_conic, v_colors, v_opacity.view_as(opacity), None, None, None, None, None


def opensplat_render(ext, leaves: dict, cam, background: torch.Tensor, *, backward_ready: bool):
    """OpenSplat's CPU pipeline on wamwarp's Gaussians: torch-op projection and SH, C++ rasterization.
    Returns the [H, W, 3] image and, when not ``backward_ready``, frees the per-pixel lists."""
    W, H = cam.width, cam.height
    fx, fy, cx, cy = cam.fx, cam.fy, cam.cx - 0.5, cam.cy - 0.5  # pixel j sampled at j (wamwarp: j + ½)
    viewmat = torch.as_tensor(cam.cam_from_world, dtype=torch.float32)
    near, far = 0.01, 1000.0
    ndc = torch.tensor([[2 * fx / W, 0, (2 * cx + 1) / W - 1, 0],  # u = ½((ndc_x + 1)·W − 1) = fx·x/z + cx
                        [0, 2 * fy / H, (2 * cy + 1) / H - 1, 0],
                        [0, 0, far / (far - near), -far * near / (far - near)],  # depth key, increasing in z
                        [0, 0, 1, 0]], dtype=torch.float32)
    projmat = ndc @ viewmat
    xys, _radii, conics, cov2d, depths = ext.project(leaves["means"], torch.exp(leaves["log_scales"]),
                                                     leaves["rotations"], viewmat, projmat, fx, fy, cx, cy, H, W)
    campos = -viewmat[:3, :3].T @ viewmat[:3, 3]
    dirs = leaves["means"] - campos
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    colors = torch.clamp_min(ext.sh(3, dirs, leaves["sh"]) + 0.5, 0.0)
    opacity = torch.sigmoid(leaves["opacity_logits"])[:, None]
    if backward_ready:
        return OpenSplatRasterize.apply(ext, xys, conics, colors.contiguous(), opacity.contiguous(), cov2d,
                                        depths, background, W, H)
    with torch.no_grad():
        img, _, handle = ext.raster_forward(W, H, xys, conics, colors.contiguous(), opacity.contiguous(),
                                            background, cov2d, depths)
    ext.raster_free(handle)
    return img


def _median_ms(fn, repeats: int) -> tuple[float, float]:
    """Median wall and process-CPU milliseconds of ``fn()`` after one warm-up call."""
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return 1e3 * statistics.median(wall), 1e3 * statistics.median(cpu)


def run(opensplat: Path, scene_key: str, repeats: int, verbose: bool = False, build_dir: Path | None = None) -> dict:
    spec = importlib.util.spec_from_file_location("_bench_raster", HERE / "bench_raster.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    n, w, h = {"a": (100_000, 621, 188), "b": (300_000, 1242, 375)}[scene_key]
    scene, cam, source = bench.build_scene(n, w, h)
    build_dir = Path(build_dir) if build_dir else Path(tempfile.mkdtemp(prefix="wamwarp-opensplat-"))
    build_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        ext = build_extension(opensplat, build_dir, verbose)
    except Exception as exc:  # compiler errors: report, don't trace back
        return skip(f"building {opensplat / SOURCES[0]} failed: {str(exc).splitlines()[-1] if str(exc) else exc}")
    build_s = time.perf_counter() - t0
    background = torch.zeros(3)
    weight = torch.randn(h, w, 3, generator=torch.Generator().manual_seed(0))
    leaves_os = {k: v.clone().requires_grad_(True) for k, v in scene.items()}
    leaves_ww = {k: v.clone().requires_grad_(True) for k, v in scene.items()}
    frozen = {k: v.clone() for k, v in scene.items()}

    def os_forward():
        with torch.no_grad():
            return opensplat_render(ext, frozen, cam, background, backward_ready=False)

    def os_forward_backward():
        for v in leaves_os.values():
            v.grad = None
        (opensplat_render(ext, leaves_os, cam, background, backward_ready=True) * weight).sum().backward()

    def ww_forward():
        with torch.no_grad():
            return wamwarp.render(frozen, cam, background=background).rgb

    def ww_forward_backward():
        for v in leaves_ww.values():
            v.grad = None
        (wamwarp.render(leaves_ww, cam, background=background).rgb * weight).sum().backward()

    img_os, img_ww = os_forward(), ww_forward()
    diff = (img_os - img_ww).abs()
    res = {"scene": scene_key, "source": source, "gaussians": n, "width": w, "height": h,
           "opensplat_build_s": round(build_s, 1), "threads": {"torch": torch.get_num_threads(), "wamwarp": 2},
           "image_mean_abs_diff": round(diff.mean().item(), 5),
           "image_pixels_within_0.01": round(float((diff.amax(-1) <= 0.01).float().mean()), 4)}
    # alternate the two so that load drift hits both alike
    times = {k: [] for k in ("os_f", "ww_f", "os_fb", "ww_fb")}
    for fn, key in ((os_forward, "os_f"), (ww_forward, "ww_f"), (os_forward_backward, "os_fb"),
                    (ww_forward_backward, "ww_fb")):
        fn()  # warm-up
    for _ in range(repeats):
        for fn, key in ((os_forward, "os_f"), (ww_forward, "ww_f"), (os_forward_backward, "os_fb"),
                        (ww_forward_backward, "ww_fb")):
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            times[key].append((time.perf_counter() - t0, time.process_time() - c0))
    for key, label in (("os_f", "opensplat_forward"), ("ww_f", "wamwarp_forward"),
                       ("os_fb", "opensplat_forward_backward"), ("ww_fb", "wamwarp_forward_backward")):
        res[label + "_ms"] = round(1e3 * statistics.median(t[0] for t in times[key]), 1)
        res[label + "_cpu_ms"] = round(1e3 * statistics.median(t[1] for t in times[key]), 1)
    for kind in ("forward", "forward_backward"):
        res[f"speedup_{kind}"] = round(res[f"opensplat_{kind}_ms"] / res[f"wamwarp_{kind}_ms"], 2)
        res[f"speedup_{kind}_cpu"] = round(res[f"opensplat_{kind}_cpu_ms"] / res[f"wamwarp_{kind}_cpu_ms"], 2)
    # gradients agree in direction where the two rules coincide (a sanity check, not a test)
    cos = {}
    for k in ("means", "opacity_logits", "sh"):
        a, b = leaves_os[k].grad.flatten(), leaves_ww[k].grad.flatten()
        cos[k] = round((a @ b / (a.norm() * b.norm()).clamp_min(1e-30)).item(), 4)
    res["gradient_cosine"] = cos
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--opensplat", type=Path, help="a local OpenSplat checkout (nothing is downloaded)")
    ap.add_argument("--scene", choices=("a", "b"), default="a", help="bench_raster.py's scene (a: 100k, b: 300k)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--verbose", action="store_true", help="show the extension build")
    ap.add_argument("--build-dir", type=Path, default=Path.home() / ".cache" / "wamwarp" / "opensplat-ext",
                    help="where the extension is built (reused by later runs; default %(default)s)")
    ap.add_argument("--torch-threads", type=int, default=2,
                    help="torch's intra-op threads for both sides (default 2: OpenSplat projects with torch ops; "
                         "with 2, torch's OpenMP threads spin after each op and take a core from wamwarp's second "
                         "thread, see docs/rasterizer.md; 1 is what bench_raster.py and a 2-core training loop use)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.torch_threads)
    reason = missing_prerequisite(args.opensplat.expanduser().resolve() if args.opensplat else None)
    uptime = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    if reason:
        res = skip(reason)
    else:
        res = run(args.opensplat.expanduser().resolve(), args.scene, args.repeats, args.verbose, args.build_dir)
        if "skipped" not in res:
            print(f"[{res['scene']}] {res['gaussians']} Gaussians {res['width']}×{res['height']} ({res['source']})")
            print(f"     forward:            OpenSplat {res['opensplat_forward_ms']} ms, wamwarp "
                  f"{res['wamwarp_forward_ms']} ms wall: ×{res['speedup_forward']} "
                  f"(CPU time {res['opensplat_forward_cpu_ms']} vs {res['wamwarp_forward_cpu_ms']} ms: "
                  f"×{res['speedup_forward_cpu']})")
            print(f"     forward + backward: OpenSplat {res['opensplat_forward_backward_ms']} ms, wamwarp "
                  f"{res['wamwarp_forward_backward_ms']} ms wall: ×{res['speedup_forward_backward']} "
                  f"(CPU time {res['opensplat_forward_backward_cpu_ms']} vs "
                  f"{res['wamwarp_forward_backward_cpu_ms']} ms: ×{res['speedup_forward_backward_cpu']})")
            print(f"     same image: mean |Δrgb| {res['image_mean_abs_diff']}, "
                  f"{100 * res['image_pixels_within_0.01']:.1f} % of pixels within 0.01; gradient cosines "
                  f"{res['gradient_cosine']}; OpenSplat built in {res['opensplat_build_s']} s")
    res["uptime"] = uptime
    print(uptime)
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
