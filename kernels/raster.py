"""Differentiable tile rasterizer for 3D Gaussians (3DGS / gsplat conventions) in Warp.

Stages, each a Warp kernel (built per float type by :func:`get_kernels`, float32 for rendering and float64 for
finite-difference tests), composed by :func:`rasterize_forward` / :func:`rasterize_backward`:

1. **projection + SH** (``project_fwd``, one thread per Gaussian): world → camera (``p = R·μ + t``), near/far
   culling, 3D covariance ``Σ = R(q) S Sᵀ R(q)ᵀ``, EWA Jacobian with gsplat's 1.3×FOV clamp, 2D covariance
   ``J W Σ Wᵀ Jᵀ + 0.3·I``, conic, opacity ``σ(logit)``, colour ``Σ_k sh_k Y_k(d) + 0.5`` clamped at 0 with
   ``d`` the unit direction from the camera centre, the pixel box radius and its 16×16-tile rectangle.
2. **binning**: per-tile counts (``bin_count``) over each Gaussian's tile rectangle (the α ≥ 1/255 ellipse's
   bounding box ∩ its pixel box) and an exclusive scan (``tile_scan``) give each tile its range; the per-tile
   lists, front to back, come either from a stable depth sort of the N Gaussians (two halves sorted by the jobs
   that projected them, merged stably by ``merge_runs``) followed by a stable scatter into the tiles
   (``bin_scatter``, the CPU default: linear in the number of pairs) or from one radix sort of int64
   ``tile << 32 | depth`` keys (``emit_keys`` + ``wp.utils.radix_sort_pairs``, the CUDA default).
   ``pack_splats`` then gathers what compositing reads, one 64-byte struct per Gaussian (``project_fwd`` writes
   it by Gaussian index), in depth order on the scatter path (the lists hold depth ranks, so a tile's walk
   moves forwards through memory).
3. **compositing** (``composite_fwd``, one thread per tile, :mod:`kernels.raster_composite`): one walk of the
   tile's list; for each Gaussian the rows of its α ≥ 1/255 ellipse inside the tile, each row's 16 pixels at
   once in a native snippet the compiler turns into masked SIMD (one 512-bit register of float32 per row where
   the CPU has AVX-512; on AVX2, 8-lane vectors over the window of the row's lanes that take part, the same
   per-lane arithmetic): the exact per-pixel footprint test, ``exp(power)`` per lane (a vectorised Cephes
   ``expf``, ≤ ~1 ulp), the α clamp, the stop test and the blend as selects. A cheap first pass skips a row
   whose footprint holds no running pixel.
4. **backward** (``composite_bwd`` back to front per tile over the same footprints and α values, then
   ``project_bwd`` per Gaussian, :mod:`kernels.raster_backward`), written by hand: Warp's generated adjoint is
   not trustworthy through the dynamic, early-terminating compositing loop (and Warp's adjoints are disabled
   for these modules). Each (Gaussian, tile) pair keeps its gradient sums per SIMD lane and adds them once,
   into its tile class's buffer (even / odd tiles) at the Gaussian's index, the class's owner job going through
   its tiles in order; an idle job steals tiles from the back into per-entry slots that the owner adds in tile
   order afterwards: no atomics on the CPU, and the same bits for any thread count and schedule.

Warp arrays come from :data:`POOL` (an :class:`ArrayPool`): a training loop allocates none per iteration.

Conventions (identical in the torch twin, :mod:`kernels.raster_reference`):

* Pixel ``(px, py)`` (integer column, row) is evaluated at its centre ``(px + 0.5, py + 0.5)``; a camera point
  projects to ``u = fx·x/z + cx, v = fy·y/z + cy`` on that continuous axis (gsplat).
* A Gaussian touches pixel ``p`` iff the pixel centre lies in its box ``|u − pu| ≤ r, |v − pv| ≤ r`` with
  ``r = min(3, sqrt(2 ln(255 o)))·sqrt(λ_max(Σ₂ᴅ))`` (the 3σ radius, shrunk where the α ≥ 1/255 region is smaller)
  and ``α = min(0.99, o·exp(−½ dᵀ Σ₂ᴅ⁻¹ d)) ≥ 1/255``.  Front to back, a Gaussian whose blend would bring the
  transmittance to ``T ≤ 1e-4`` is not blended and the pixel stops (gsplat).
* Culled (no contribution, zero gradient): ``z < near`` or ``z > far``, non-positive / non-finite 2D
  determinant, ``o < 1/255``, box outside the image.
* Outputs: ``rgb = Σ wᵢ cᵢ + T·background``, ``alpha = 1 − T``, ``depth_sum = Σ wᵢ zᵢ`` (camera z of the
  Gaussian centre, not normalised), ``attribution[k] = Σ_{i: slot_i = k} wᵢ`` with ``wᵢ = αᵢ Tᵢ``.

CPU parallelism: Warp runs a CPU launch on one thread and releases the GIL, so each stage is launched on
disjoint index ranges (Gaussians, depth ranks) or tile sets (bands of tile rows) from ``threads`` Python threads, with
the stages that need no barrier between them fused into one job (three parallel sections forward); the backward
accumulates per-Gaussian 2D gradients into one buffer per tile class (even / odd tiles, each written by one job
at a time: no races), summed in ``project_bwd``; its tile schedule is dynamic (stealing) and deterministic.
"""

import math
import threading
import weakref
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import torch
import warp as wp

from wamwarp import _warp  # noqa: F401  (kernel cache)

from ._threads import run_parallel, split_range

from .raster_common import (ALPHA_MAX, ALPHA_MIN, COV2D_EPS, SH_C0, SIGMA_EXTENT, T_MIN, TILE_SIZE,  # noqa: F401
                             common)

__all__ = [
    "TILE_SIZE", "ALPHA_MIN", "ALPHA_MAX", "T_MIN", "COV2D_EPS", "SIGMA_EXTENT", "SH_C0",
    "get_kernels", "RasterPlan", "rasterize_forward", "rasterize_backward", "Rasterize",
    "plain_composite_forward", "ArrayPool", "POOL", "TensorPool", "GRADIENTS", "OUTPUTS",
]

# ---------------------------------------------------------------------------------------------- kernels
_KERNEL_CACHE: dict = {}
_KERNEL_LOCK = threading.Lock()


def get_kernels(real=wp.float32) -> SimpleNamespace:
    """The rasterizer kernels for scalar type ``real`` (``wp.float32`` or ``wp.float64``), built once per process:
    the types of :mod:`kernels.raster_common` and the kernels of the stage modules (:mod:`kernels.raster_project`,
    :mod:`kernels.raster_bin`, :mod:`kernels.raster_composite`, :mod:`kernels.raster_backward`).

    Each (stage, float type) is its own Warp module (``kernels.raster.f32.composite``, ...), so rendering never
    compiles the float64 variant and a change to one stage recompiles only that stage; compiled modules load
    from the kernel cache in ~ms.
    """
    from . import raster_backward, raster_bin, raster_composite, raster_project

    with _KERNEL_LOCK:
        if real not in _KERNEL_CACHE:
            C = common(real)
            ns = SimpleNamespace(real=real, vec2=C.vec2, vec3=C.vec3, vec4=C.vec4, vec5=C.vec5, vec8=C.vec8,
                                 vec10=C.vec10, mat33=C.mat33, Splat=C.Splat)
            for stage in (raster_project, raster_bin, raster_composite, raster_backward):
                ns.__dict__.update(stage.build(real).__dict__)
            _KERNEL_CACHE[real] = ns
        return _KERNEL_CACHE[real]


# ---------------------------------------------------------------------------------------------- host side
# The compositing snippets' AVX2 bodies (8-lane windows, kernels.raster_common.ROW8_COND: float32 on AVX2 CPUs
# without AVX-512), and composite_fwd's per-tile set-up and finish as C lane loops on any CPU (TILE_INIT_SNIPPET,
# TILE_FINISH_SNIPPET). False runs their 16-lane loops / Warp loops there too: the same images and gradients, bit for
# bit (the test of the AVX2 bodies compares the two), only slower.
ROW8 = True
# project_bwd 8 Gaussians at a time on the same CPUs (kernels.raster_backward.PROJECT_BWD8_SNIPPET). False runs the
# scalar Warp kernel everywhere: the same gradients, bit for bit (tested). It also switches project_fwd's 8-lane body
# (kernels.raster_project.PROJECT_FWD8_SNIPPET: the same outputs, bit for bit, tested).
PROJECT8 = True
# CPU compositing keeps its per-pixel running state in one scratch block per launch thread, reused tile after tile
# (it stays in L1); False gives every tile a block of its own, as on CUDA: the same images and gradients, bit for
# bit (tested), only more memory traffic (on scene (b) of the bench 9.6 MB forward, 15 MB backward).
SCRATCH_PER_JOB = True
_PROJECT8_COMPILED = None  # whether the 8-lane body is compiled in on this CPU (known after its first launch)
_PROJECT8_FWD_COMPILED = None  # the same for project_fwd8 (kernels.raster_project.PROJECT_FWD8_SNIPPET)
_FWD8_DONE = {}  # device → project_fwd8's done flag (1 element; read after the first launch only)
# the shared launch pool (kernels._threads); module-level names so that examples/raster_ab.py can wrap them
_run_parallel = run_parallel
_split = split_range


class ArrayPool:
    """Warp arrays reused across render calls, so that a training loop allocates none per iteration.

    ``take(held, name, count, dtype, device)`` hands out a view of ``count`` elements of a free array of that
    (name, dtype, device) with room enough (allocating one with 25 % headroom when none has), and records it
    in the list ``held``; ``give(held)`` returns them. A render's scratch goes back at the end of the call; the
    arrays its backward reads (projection, lists, stop indices, ...) when the autograd graph / RenderOutput that
    holds them is freed. So a loop that renders, steps and renders again cycles between two sets of arrays.
    ``allocations`` counts the arrays ever allocated (the tests check that it stops growing).
    """

    def __init__(self, keep: int = 3):
        self._free: dict = {}
        self._lock = threading.Lock()
        self._keep = keep
        self.allocations = 0

    def take(self, held: list, name: str, count: int, dtype, device, zero: bool = False):
        key = (name, dtype, str(device))
        count = max(int(count), 1)
        with self._lock:
            free = self._free.get(key, [])
            fits = [i for i, a in enumerate(free) if a.shape[0] >= count]
            arr = free.pop(min(fits, key=lambda i: free[i].shape[0])) if fits else None
            if arr is None:
                self.allocations += 1
        if arr is None:
            arr = wp.empty(count + count // 4, dtype=dtype, device=device)
        held.append((key, arr))
        view = getattr(arr, "_pool_view", None)  # the last view of this array (a view costs ~12 µs to make)
        if view is None or view.shape[0] != count:
            view = arr[:count]
            arr._pool_view = view  # a cycle through view._ref, collected with the array
        if zero:
            view.zero_()
        return view

    def give(self, held: list) -> None:
        with self._lock:
            for key, arr in held:
                free = self._free.setdefault(key, [])
                free.append(arr)
                if len(free) > self._keep:
                    free.sort(key=lambda a: a.shape[0])
                    free.pop(0)  # keep the largest
        held.clear()

    def clear(self) -> None:
        with self._lock:
            self._free.clear()


POOL = ArrayPool()


class TensorPool:
    """Memory for the gradient tensors the backward returns, reused once nothing references it any more.

    Autograd hands a fresh gradient tensor to the leaf's ``.grad`` and a training loop drops it again
    (``zero_grad(set_to_none=True)``); each new one is fresh memory, and its pages fault in when project_bwd
    first writes them (the [N, 16, 3] SH gradient is above glibc's 32 MB mmap limit on scene (b): ~15 ms of
    faults per backward). ``take(name, shape, dtype, device)`` returns a new tensor on a kept storage whose only
    reference is this pool's (``torch._C._storage_Use_Count``), so a gradient the caller still holds (or
    accumulates into) is never handed out twice; otherwise a fresh storage (kept, up to ``keep`` per key).
    The returned tensor is a plain tensor of its own, so autograd still takes it as ``.grad`` without a copy.
    """

    def __init__(self, keep: int = 2):
        self._free: dict = {}
        self._lock = threading.Lock()
        self._keep = keep

    def take(self, name: str, shape, dtype: torch.dtype, device) -> torch.Tensor:
        shape = tuple(int(d) for d in shape)
        key = (name, shape, dtype, str(device))
        with self._lock:
            kept = self._free.setdefault(key, [])
            storage = next((st for st in kept if torch._C._storage_Use_Count(st._cdata) == 1), None)
            if storage is None:
                storage = torch.empty(shape, dtype=dtype, device=device).untyped_storage()
                if len(kept) < self._keep:
                    kept.append(storage)
        stride = torch.empty(shape, dtype=dtype, device="meta").stride()
        return torch.empty(0, dtype=dtype, device=device).set_(storage, 0, shape, stride)

    def clear(self) -> None:
        with self._lock:
            self._free.clear()


GRADIENTS = TensorPool()
# the forward's large output images (rgb, alpha, depth_sum, depth, trans, attribution of ≥ OUTPUTS_MIN_BYTES), on
# the same rule: a training loop drops last iteration's images, and glibc serves an allocation as large as the
# largest one freed with fresh pages (mmap) every time: ~1000 page faults per forward on scene (b) (~3 ms of system
# time, in the compositing jobs' first writes). Smaller images come from malloc's free lists without faults, and
# pooling those measured no gain on scene (a) (its freshly reused heap memory is warmer in the caches)
OUTPUTS = TensorPool()
OUTPUTS_MIN_BYTES = 4 << 20


class SavedForward(SimpleNamespace):
    """What the backward needs of one forward (Warp arrays from :data:`POOL`, returned to it when this is freed)."""


_DUMMY: dict = {}


def _dummy_2d(dtype, device):
    """A cached [1, 1] array standing in for an absent attribution input (never read)."""
    key = (dtype, str(device), 2)
    if key not in _DUMMY:
        _DUMMY[key] = wp.zeros((1, 1), dtype=dtype, device=device)
    return _DUMMY[key]


def _dummy_1d(dtype, device):
    """A cached [1] array standing in for an absent output gradient (never read: a flag says it is absent)."""
    key = (dtype, str(device), 1)
    if key not in _DUMMY:
        _DUMMY[key] = wp.zeros(1, dtype=dtype, device=device)
    return _DUMMY[key]


@dataclass
class RasterPlan:
    """Everything about one render call that is not a differentiable tensor.

    ``threads`` is the number of CPU launch threads (1 on CUDA, where one launch covers every tile);
    ``binning`` is ``"scatter"`` (depth sort + stable counting-sort scatter; CPU default) or ``"radix"``
    (int64 tile|depth keys through ``wp.utils.radix_sort_pairs``; CUDA default).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    near: float
    far: float
    sh_count: int
    device: object  # wp.context.Device
    threads: int = 2
    binning: str = "scatter"
    attr_count: int = 0
    timings: dict | None = field(default=None)  # when a dict, per-stage wall times (s) are written into it
    # False: no backward will follow this plan's forward (inference): composite_fwd's AVX2 body then writes no
    # per-entry row blend masks (32 bytes per live list entry, ~4 % of a forward); a backward run anyway takes
    # its lanes from its own first pass (the 16-lane body: the same bits, slower)
    backward: bool = True

    @property
    def tiles_x(self) -> int:
        return (self.width + TILE_SIZE - 1) // TILE_SIZE

    @property
    def tiles_y(self) -> int:
        return (self.height + TILE_SIZE - 1) // TILE_SIZE

    @property
    def tile_count(self) -> int:
        return self.tiles_x * self.tiles_y

    @property
    def launch_threads(self) -> int:
        return 1 if self.device.is_cuda else max(1, int(self.threads))


def _kernels_for(dtype: torch.dtype) -> SimpleNamespace:
    if dtype == torch.float32:
        return get_kernels(wp.float32)
    if dtype == torch.float64:
        return get_kernels(wp.float64)
    raise TypeError(f"render: float32 or float64 Gaussian tensors required, got {dtype}")


_WP_VIEWS: dict = {}  # (address, shape, torch dtype, device, Warp dtype) -> non-owning Warp array
_WP_VIEWS_MAX = 128
_WP_VIEWS_LOCK = threading.Lock()


def _wp(t: torch.Tensor, dtype=None):
    """A Warp array over the memory of the contiguous tensor ``t`` (``dtype`` folds trailing dimensions as in
    ``wp.from_torch``), for the duration of a launch: the caller keeps ``t`` alive.

    The arrays are cached by address, shape and types, and do not reference the tensor (so the gradient pool's
    reference counts stay exact): a training loop passes the same parameter tensors every iteration, and
    same-sized outputs mostly come back at the same addresses, so most calls skip ``wp.from_torch`` (~20 µs of
    the serial main thread each, ~30 per forward + backward). An entry is valid for any tensor of that layout at
    that address, whatever happened to the memory in between."""
    if not t.is_contiguous():  # a copy made here would die on return: give it an owning array instead
        return wp.from_torch(t.contiguous(), dtype=dtype, requires_grad=False)
    key = (t.data_ptr(), t.shape, t.dtype, t.device, dtype)
    a = _WP_VIEWS.get(key)
    if a is None:
        w = wp.from_torch(t, dtype=dtype, requires_grad=False)
        a = wp.array(ptr=w.ptr, dtype=w.dtype, shape=w.shape, strides=w.strides, device=w.device)
        with _WP_VIEWS_LOCK:
            if len(_WP_VIEWS) >= _WP_VIEWS_MAX:
                _WP_VIEWS.pop(next(iter(_WP_VIEWS)))  # the oldest entry
            _WP_VIEWS[key] = a
    return a


class _Timer:
    """Accumulates per-stage times into ``plan.timings`` (wall clock; process CPU time when the dict holds
    ``"_clock": "cpu"``, which is what to compare on a loaded machine).

    ``lap(name)``: the time since the last lap, under ``name`` (a whole parallel section and the serial work
    before it). ``step(name, fn)``: runs ``fn`` inside a parallel job and records the step under ``name``:
    with the wall clock the slowest job's wall time of that step (what the step adds to its section when the
    jobs run side by side), with the CPU clock the sum over the jobs of their thread CPU times (a step's CPU
    time, whatever else its section fuses). Steps are added in at the next ``lap``."""

    def __init__(self, plan: RasterPlan):
        self.out = plan.timings
        self.device = plan.device
        self.clock = None
        if self.out is not None:
            import time

            self.cpu = self.out.get("_clock") == "cpu"
            self.clock = time.process_time if self.cpu else time.perf_counter
            self.step_clock = time.thread_time if self.cpu else time.perf_counter
            self.steps: dict = {}
            self.lock = threading.Lock()
            self.t = self.clock()

    def step(self, name: str, fn) -> None:
        if self.out is None:
            fn()
            return
        t = self.step_clock()
        fn()
        if self.device.is_cuda:
            wp.synchronize_device(self.device)
        dt = self.step_clock() - t
        with self.lock:
            self.steps[name] = self.steps.get(name, 0.0) + dt if self.cpu else max(self.steps.get(name, 0.0), dt)

    def lap(self, name: str) -> None:
        if self.out is not None:
            if self.device.is_cuda:
                wp.synchronize_device(self.device)
            t = self.clock()
            self.out[name] = self.out.get(name, 0.0) + (t - self.t)
            for key, dt in self.steps.items():
                self.out[key] = self.out.get(key, 0.0) + dt
            self.steps.clear()
            self.t = t


def _camera_args(K, rot_cw: np.ndarray, trans_cw: np.ndarray):
    rot = K.mat33(*[float(v) for v in np.asarray(rot_cw, np.float64).reshape(-1)])
    trans = K.vec3(*[float(v) for v in np.asarray(trans_cw, np.float64).reshape(-1)])
    campos_np = -np.asarray(rot_cw, np.float64).T @ np.asarray(trans_cw, np.float64)
    return rot, trans, K.vec3(*[float(v) for v in campos_np])


def _launch(kernel, dim, inputs, outputs=(), device=None):
    """``wp.launch`` that never records on an active ``wp.Tape``: the internal kernels' adjoints are not used
    (the hand-written backward is recorded as one ``Tape.record_func`` entry by :func:`wamwarp.render_warp`)."""
    wp.launch(kernel, dim=dim, inputs=inputs, outputs=list(outputs), device=device, record_tape=False)


def _output(name: str, shape, dtype: torch.dtype, device) -> torch.Tensor:
    """An uninitialised output image: from :data:`OUTPUTS` when it is at least ``OUTPUTS_MIN_BYTES``."""
    if math.prod(shape) * dtype.itemsize >= OUTPUTS_MIN_BYTES:
        return OUTPUTS.take(name, shape, dtype, device)
    return torch.empty(shape, dtype=dtype, device=device)


def _project_fwd(K, dev, common, outs, b, e, m, w_slot) -> None:
    """project_fwd of Gaussians [b, e): 8 at a time where the AVX2 body is compiled in (PROJECT8), else the scalar
    kernel (the same outputs, bit for bit)."""
    global _PROJECT8_FWD_COMPILED
    if PROJECT8 and K.project_fwd8 is not None and not dev.is_cuda and _PROJECT8_FWD_COMPILED is not False:
        done = _FWD8_DONE.get(str(dev))
        if done is None:
            done = _FWD8_DONE.setdefault(str(dev), wp.zeros(1, dtype=wp.int32, device=dev))
        _launch(K.project_fwd8, dim=(e - b + 7) // 8, inputs=common + [b, e, m, w_slot], outputs=outs + [done],
                device=dev)
        if _PROJECT8_FWD_COMPILED is None:
            _PROJECT8_FWD_COMPILED = bool(done.numpy()[0])
            if not _PROJECT8_FWD_COMPILED:  # nothing written: the scalar kernel does this range
                _launch(K.project_fwd, dim=e - b, inputs=common + [b, m, w_slot], outputs=outs, device=dev)
        return
    _launch(K.project_fwd, dim=e - b, inputs=common + [b, m, w_slot], outputs=outs, device=dev)


def rasterize_forward(
    plan: RasterPlan,
    means: torch.Tensor,  # [N, 3]
    quats: torch.Tensor,  # [N, 4] (w, x, y, z)
    log_scales: torch.Tensor,  # [N, 3]
    opacity_logits: torch.Tensor,  # [N]
    sh: torch.Tensor,  # [N, K, 3]
    viewmat: np.ndarray,  # [4, 4] camera_from_world
    background: torch.Tensor,  # [3]
    slot: torch.Tensor,  # [N] int32 attribution channel, −1 = none
):
    """Project, bin and composite. Returns ``(outputs, saved)``: ``outputs`` = torch tensors ``rgb [H, W, 3]``,
    ``alpha [H, W]``, ``depth_sum [H, W]``, ``depth [H, W]``, ``attribution [A, H, W]``, ``trans [H, W]``;
    ``saved`` holds what the backward needs (Warp arrays of the projection, packed splats, tile lists, per-pixel stop index, stats).
    Raises ``ValueError`` naming the field of the first non-finite input / zero quaternion."""
    K = _kernels_for(means.dtype)
    dev = plan.device
    n = means.shape[0]
    H, W = plan.height, plan.width
    P = H * W
    T = plan.tile_count
    nthreads = plan.launch_threads
    timer = _Timer(plan)
    tdev = means.device
    dtype = means.dtype

    rot, trans, campos = _camera_args(K, viewmat[:3, :3], viewmat[:3, 3])
    bg = K.vec3(*[float(v) for v in background.detach().cpu().reshape(-1).tolist()])
    real = K.real
    n_alloc = max(n, 1)
    keep: list = []  # pooled arrays the backward reads (returned when `saved` is freed)
    tmp: list = []  # pooled scratch of this call (returned at its end)

    def take(held, name, count, dt, zero=False):
        return POOL.take(held, name, count, dt, dev, zero)

    mean2d = take(keep, "mean2d", n_alloc, K.vec2)
    conic = take(keep, "conic", n_alloc, K.vec3)
    opacity = take(keep, "opacity", n_alloc, real)
    color = take(keep, "color", n_alloc, K.vec3)
    depth = take(keep, "depth", n_alloc, real)
    radius = take(keep, "radius", n_alloc, real)  # project_fwd writes every entry of these
    rect = take(tmp, "rect", n_alloc, wp.vec4i)
    g_tiles = take(tmp, "g_tiles", n_alloc, wp.int32)
    depth_key = take(tmp, "depth_key", 2 * n_alloc, wp.float32)
    # sort values: Gaussian ids (depth-sorted in place with one thread; with two the sorted halves are merged
    # into `sorted_order`; the identity on the radix path)
    order = take(keep, "order", 2 * n_alloc, wp.int32)
    depth_key_q = take(tmp, "depth_key_q", n_alloc, wp.int64)
    bad = take(tmp, "bad", 3, wp.int32, zero=True)  # [0], [1]: bad-input flags of project_fwd; [2]: pairs
    splat_g = take(tmp, "splat_g", n_alloc, K.Splat)  # project_fwd's packed Splats by Gaussian index
    slot = slot.to(torch.int32)  # held by this frame while the launches read it (_wp's view does not own it)
    w_slot = _wp(slot) if n else None

    scatter = plan.binning == "scatter"
    if not scatter and plan.binning != "radix":
        raise ValueError(f"binning: expected 'scatter' or 'radix', got {plan.binning!r}")
    # One Gaussian range per job. On the scatter path the depth sort runs on the halves [0, m) and [m, N) (one
    # run with one thread), each sorted in place (project_fwd lays the keys out for that), and merge_runs merges
    # them stably: the order of one stable sort of all N keys. With two threads the job that
    # projects a half sorts it right away, so the sort needs no section of its own.
    ranges = _split(n, nthreads) if n else []
    sort_runs = _split(n, min(nthreads, 2)) if n else []
    m = sort_runs[0][1] if scatter and n else n
    R = len(ranges)
    tile_counts = take(tmp, "tile_counts", max(R, 1) * (T + 1), wp.int32)  # one set per job, no shared writes
    tile_start = take(keep, "tile_start", T + 1, wp.int32)

    def sort_run(b, e):
        lo = b if b < m else b + m  # where the run's keys were written
        timer.step("depth_sort", lambda: wp.utils.radix_sort_pairs(depth_key[lo:lo + 2 * (e - b)],
                                                                   order[lo:lo + 2 * (e - b)], e - b))
        if len(sort_runs) == 2:  # merge_runs' sentinel after the run (in its radix scratch half)
            depth_key[lo + e - b:lo + e - b + 1].fill_(float("inf"))

    sort_in_jobs = scatter and ranges == sort_runs
    if n:
        w_means, w_quats, w_scales = _wp(means, K.vec3), _wp(quats, K.vec4), _wp(log_scales, K.vec3)
        w_logits, w_sh = _wp(opacity_logits), _wp(sh, K.vec3)
        common = [w_means, w_quats, w_scales, w_logits, w_sh, plan.sh_count, rot, trans, campos,
                  real(plan.fx), real(plan.fy), real(plan.cx), real(plan.cy), W, H, real(plan.near), real(plan.far),
                  plan.tiles_x, plan.tiles_y, float(4.0e9 / plan.far)]
        outs = [mean2d, conic, opacity, color, depth, radius, rect, g_tiles, depth_key, order, depth_key_q, bad,
                splat_g]

        def project_job(r, b, e):
            counts = tile_counts[r * (T + 1):(r + 1) * (T + 1)]
            timer.step("project", lambda: _project_fwd(K, dev, common, outs, b, e, m, w_slot))

            def count():
                counts.zero_()
                _launch(K.bin_count, dim=e - b, inputs=[rect, plan.tiles_x, b, counts], device=dev)
            timer.step("bin_count", count)
            if sort_in_jobs:
                sort_run(b, e)

        _run_parallel([(lambda r=r, b=b, e=e: project_job(r, b, e)) for r, (b, e) in enumerate(ranges)])
        if scatter and not sort_in_jobs:  # more than two threads: the halves straddle the projection ranges
            _run_parallel([(lambda b=b, e=e: sort_run(b, e)) for b, e in sort_runs])
        _launch(K.tile_scan, dim=1, inputs=[tile_counts, R, T, tile_start, bad, 2], device=dev)
        flags = bad.numpy()
        if flags[0]:
            i = int(flags[0]) - 1
            raise ValueError(f"gaussians: non-finite value (NaN/inf) in means, rotations, log_scales, opacity_logits "
                             f"or sh of Gaussian {i}")
        if flags[1]:
            raise ValueError(f"rotations: zero quaternion at Gaussian {int(flags[1]) - 1}")
        total = int(flags[2])
    else:
        tile_start.zero_()
        total = 0
    timer.lap("project+count+sort" if scatter else "project+count")

    # -- pack the projected Gaussians in list order (depth order on the scatter path)
    splats = take(keep, "splats", n_alloc, K.Splat)
    rect_sorted = take(tmp, "rect_sorted", n_alloc, wp.vec4i)
    lists_len = max(total, 1)
    pack_inputs = [splat_g, rect]
    if scatter:
        lists = take(keep, "lists", lists_len, wp.int32)
        if len(sort_runs) == 2:
            sorted_order = take(keep, "sorted_order", n_alloc, wp.int32)

            def merge_and_pack(b, e):
                timer.step("merge", lambda: _launch(K.merge_runs, dim=1, inputs=[depth_key, order, m, 2 * m, n - m, b, e],
                                                    outputs=[sorted_order], device=dev))
                timer.step("pack", lambda: _launch(K.pack_splats, dim=e - b, inputs=[sorted_order] + pack_inputs + [b],
                                                   outputs=[splats, rect_sorted], device=dev))

            _run_parallel([(lambda b=b, e=e: merge_and_pack(b, e)) for b, e in ranges])
            order = sorted_order
        elif n:  # one run, sorted in place
            _run_parallel([lambda: timer.step("pack", lambda: _launch(
                K.pack_splats, dim=n, inputs=[order] + pack_inputs + [0], outputs=[splats, rect_sorted], device=dev))])
        timer.lap("merge+pack")
    else:
        keys = take(tmp, "keys", 2 * lists_len, wp.int64)
        values = take(keep, "values", 2 * lists_len, wp.int32)
        if total:
            offsets = take(tmp, "offsets", n, wp.int32)
            wp.utils.array_scan(g_tiles[:n], offsets, inclusive=False)
            _run_parallel([
                (lambda b=b, e=e: _launch(K.emit_keys, dim=e - b,
                                            inputs=[rect, offsets, depth_key_q, plan.tiles_x, b, keys, values],
                                            device=dev))
                for b, e in ranges
            ])
            timer.lap("emit_keys")
            wp.utils.radix_sort_pairs(keys, values, total)
        lists = values
        timer.lap("radix_sort")
        if n:  # order is the identity here: splat slot = Gaussian id
            _run_parallel([
                (lambda b=b, e=e: _launch(K.pack_splats, dim=e - b, inputs=[order] + pack_inputs + [b],
                                            outputs=[splats, rect_sorted], device=dev))
                for b, e in ranges
            ])
        timer.lap("pack")

    # -- compositing: tile sets of whole tile rows (job j's band, see TILE_TAKE); on the scatter path each job first
    # scatters the lists of its own set (stable, in depth order), so no barrier separates the scatter from
    # compositing. Each job composites its own set and then takes over what is left of the others (a tile queue
    # with atomic counters; a tile's pixels are its own, so the images do not depend on who composites it):
    # the jobs end together even when one thread loses its core for a while
    rgb = _output("rgb", (H, W, 3), dtype, tdev)
    alpha = _output("alpha", (H, W), dtype, tdev)
    depth_sum = _output("depth_sum", (H, W), dtype, tdev)
    trans_t = _output("trans", (H, W), dtype, tdev)
    attribution = _output("attribution", (plan.attr_count, H, W), dtype, tdev)
    stop = take(keep, "stop", P, wp.int32)
    tile_stats = take(keep, "tile_stats", T, wp.vec2i)
    jobs_n = min(nthreads, T)
    per_job = int(SCRATCH_PER_JOB and dev.is_cpu)
    blocks = jobs_n if per_job else T
    pixel_state = take(tmp, "pixel_state", max(blocks, 1) * 5 * TILE_SIZE * TILE_SIZE, real)  # SoA planes
    row_live = take(tmp, "row_live", max(blocks, 1) * TILE_SIZE, wp.int32)
    entry_live = take(keep, "entry_live", lists_len, wp.uint8)  # the backward skips the entries marked 0
    # the AVX2 bodies' per-entry row blend masks (composite_fwd writes, composite_bwd reads; 32 bytes per entry)
    row_masks = (take(keep, "row_masks", 16 * lists_len, wp.uint16) if ROW8 and dev.is_cpu and real == wp.float32
                 and lists_len and plan.backward else _dummy_1d(wp.uint16, dev))
    cursor = take(tmp, "cursor", T + 1, wp.int32) if scatter and total else None
    w_attr = (_wp(attribution.view(plan.attr_count, P)) if plan.attr_count
              else _dummy_2d(real, dev))
    depth_n = _output("depth", (H, W), dtype, tdev)
    w_rgb, w_alpha, w_depth, w_trans = _wp(rgb.view(P, 3), K.vec3), _wp(alpha.view(P)), _wp(depth_sum.view(P)), \
        _wp(trans_t.view(P))
    w_depth_n = _wp(depth_n.view(P))
    args_head = [tile_start, lists, splats, W, H, plan.tiles_x]

    # the compositing tile queue (TILE_TAKE): counters zero; each tile set ready once its lists are (the
    # scatter marks its own set; without a scatter, every set is ready from the start)
    queue = take(tmp, "tile_queue", 2 * jobs_n, wp.int32)
    queue.assign(np.array([0] * jobs_n + [0 if cursor is not None else 1] * jobs_n, np.int32))

    def composite_job(j):
        if cursor is not None:
            timer.step("scatter", lambda: _launch(
                K.bin_scatter, dim=1,
                inputs=[rect_sorted, n, plan.tiles_x, T, j, jobs_n, tile_start, cursor, lists, queue], device=dev))
        timer.step("composite", lambda: _launch(
            K.composite_fwd, dim=T, inputs=args_head + [j, jobs_n, queue, T, per_job, int(ROW8), bg],
            outputs=[w_rgb, w_trans, w_alpha, w_depth, w_depth_n, stop, w_attr, plan.attr_count, tile_stats,
                     pixel_state, row_live, entry_live, row_masks],
            device=dev))

    _run_parallel([(lambda j=j: composite_job(j)) for j in range(jobs_n)])
    timer.lap("scatter+composite" if scatter else "composite")
    POOL.give(tmp)
    saved = SavedForward(mean2d=mean2d, conic=conic, opacity=opacity, color=color, depth=depth, radius=radius,
                          tile_start=tile_start, lists=lists, stop=stop, splats=splats, order=order, n=n,
                          total=total, tile_stats=tile_stats, bg=bg, binning=plan.binning, trans=trans_t,
                          viewmat=viewmat, camera=(rot, trans, campos), entry_live=entry_live,
                          row_masks=row_masks, row8=bool(ROW8 and row_masks.shape[0] > 1))
    weakref.finalize(saved, POOL.give, keep)
    outputs = dict(rgb=rgb, alpha=alpha, depth_sum=depth_sum, depth=depth_n, attribution=attribution, trans=trans_t)
    return outputs, saved


def rasterize_backward(
    plan: RasterPlan,
    saved: SimpleNamespace,
    trans: torch.Tensor,  # [H, W] forward final transmittance
    means: torch.Tensor, quats: torch.Tensor, log_scales: torch.Tensor, opacity_logits: torch.Tensor,
    sh: torch.Tensor, viewmat: np.ndarray,
    v_rgb: torch.Tensor | None,  # [H, W, 3] (None: zero)
    v_alpha: torch.Tensor | None,  # [H, W]
    v_depth_sum: torch.Tensor | None,  # [H, W]
    v_attr: torch.Tensor | None,  # [A, H, W]
    pose_grad: bool,
    v_depth: torch.Tensor | None = None,  # [H, W] ∂L/∂depth, depth = depth_sum / max(alpha, 1e-10)
    depth_sum: torch.Tensor | None = None,  # [H, W] forward depth_sum (needed with v_depth)
):
    """Hand-written backward: per-tile back-to-front compositing adjoint, then the per-Gaussian projection/SH
    adjoint. Returns a dict of torch gradients (means, quats, log_scales, opacity_logits, sh, and when
    ``pose_grad`` rot_cw [3, 3], trans_cw [3], campos [3])."""
    K = _kernels_for(means.dtype)
    dev = plan.device
    n = saved.n
    H, W = plan.height, plan.width
    P = H * W
    T = plan.tile_count
    nthreads = plan.launch_threads
    real = K.real
    timer = _Timer(plan)
    if n == 0 or saved.total == 0:
        grads = dict(means=torch.zeros_like(means), quats=torch.zeros_like(quats),
                     log_scales=torch.zeros_like(log_scales), opacity_logits=torch.zeros_like(opacity_logits),
                     sh=torch.zeros_like(sh))
        if pose_grad:
            z = means.new_zeros(3)
            grads.update(rot_cw=means.new_zeros(3, 3), trans_cw=z, campos=z.clone())
        return grads
    if getattr(saved, "viewmat", None) is viewmat:  # the forward's camera (the torch op passes the same array)
        rot, trans_cw, campos = saved.camera
    else:
        rot, trans_cw, campos = _camera_args(K, viewmat[:3, :3], viewmat[:3, 3])
    # project_bwd writes every entry (zeros for culled Gaussians and unused SH coefficients): no memset here
    # (contiguous, so that the Warp views below write into these very tensors)
    grads = {k: GRADIENTS.take(k, x.shape, x.dtype, x.device) for k, x in
             (("means", means), ("quats", quats), ("log_scales", log_scales), ("opacity_logits", opacity_logits),
              ("sh", sh))}
    tmp: list = []  # pooled scratch of this call
    # composite_bwd's schedule (kernels.raster_common.TILE_TAKE_BWD): tile classes even / odd, each summed into its
    # own buffer in ascending tile order by its owner job; a job out of work steals tiles of the other class from the
    # back into per-entry slots, which the owner then adds in tile order: the same bits for any thread count and
    # schedule (those of the earlier static split over two threads)
    n_jobs = 1 if dev.is_cuda else min(nthreads, T)
    stolen_at = 2 * n
    grad2d = POOL.take(tmp, "grad2d", 2 * n + (saved.total if n_jobs > 1 else 0), K.vec10, dev)
    queue = POOL.take(tmp, "bwd_queue", 16, wp.int32, dev, zero=True)
    claims = POOL.take(tmp, "bwd_claims", T, wp.int32, dev, zero=True)
    per_job = bool(SCRATCH_PER_JOB and not dev.is_cuda)
    blocks = n_jobs if per_job else T  # scratch blocks: one per launch (reused tile after tile) or one per tile
    scratch = [POOL.take(tmp, "bwd_state", blocks * 7 * TILE_SIZE * TILE_SIZE, real, dev),  # SoA planes
               POOL.take(tmp, "bwd_stop", blocks * TILE_SIZE * TILE_SIZE, wp.int32, dev),
               POOL.take(tmp, "bwd_row_stop", blocks * TILE_SIZE, wp.int32, dev)]
    dummy = _dummy_1d(real, dev)
    flags = sum(bit for bit, g in ((1, v_rgb), (2, v_alpha), (4, v_depth_sum), (8, v_depth)) if g is not None)
    w_vrgb = _wp(v_rgb.reshape(P, 3), K.vec3) if v_rgb is not None else _dummy_1d(K.vec3, dev)
    w_valpha = _wp(v_alpha.reshape(P)) if v_alpha is not None else dummy
    w_vdepth = _wp(v_depth_sum.reshape(P)) if v_depth_sum is not None else dummy
    w_vdepth_n = _wp(v_depth.reshape(P)) if v_depth is not None else dummy
    w_depth_sum = _wp(depth_sum.reshape(P)) if v_depth is not None else dummy
    w_vattr = _wp(v_attr.reshape(plan.attr_count, P)) if plan.attr_count else _dummy_2d(real, dev)
    w_trans = _wp(trans.reshape(P))
    head = [saved.tile_start, saved.lists, saved.splats, saved.entry_live, W, H, plan.tiles_x, T, queue, claims]
    tail = [n, stolen_at, saved.bg, w_trans, saved.stop, w_vrgb, w_valpha, w_vdepth, w_vdepth_n, w_depth_sum, flags,
            w_vattr] + scratch + [grad2d, int(ROW8 and saved.row8), saved.row_masks]

    def composite(own, steal, job=0):
        _launch(K.composite_bwd, dim=T, inputs=head + [own, steal, job if per_job else -1] + tail, device=dev)

    def composite_job(j):
        if j < 2:
            grad2d[j * n:(j + 1) * n].zero_()
        composite(j if j < 2 else -1, 1, j)
        if j < 2:
            _launch(K.merge_stolen, dim=1, inputs=[saved.tile_start, saved.lists, saved.splats, queue, T, j, n,
                                                  stolen_at, grad2d], device=dev)

    if dev.is_cuda:
        grad2d.zero_()
        composite(-2, 0)
    elif n_jobs == 1:  # all tiles in order on this thread, each into its class's buffer: the same sums, nothing to
        # steal, and neighbouring tiles (which share Gaussians) one after the other
        _run_parallel([lambda: (grad2d.zero_(), composite(-2, 0))])
    else:
        _run_parallel([(lambda j=j: composite_job(j)) for j in range(n_jobs)])
    timer.lap("composite_bwd")

    m_alloc = n if pose_grad else 1
    v_rot = POOL.take(tmp, "v_rot", m_alloc, K.mat33, dev, zero=True)
    v_trans = POOL.take(tmp, "v_trans", m_alloc, K.vec3, dev, zero=True)
    v_campos = POOL.take(tmp, "v_campos", m_alloc, K.vec3, dev, zero=True)
    inputs = [_wp(means, K.vec3), _wp(quats, K.vec4), _wp(log_scales, K.vec3), _wp(opacity_logits), _wp(sh, K.vec3),
              plan.sh_count, rot, trans_cw, campos, real(plan.fx), real(plan.fy), real(plan.cx), real(plan.cy),
              W, H, saved.radius, saved.color, grad2d, 2, int(pose_grad)]
    outs = [_wp(grads["means"], K.vec3), _wp(grads["quats"], K.vec4), _wp(grads["log_scales"], K.vec3),
            _wp(grads["opacity_logits"]), _wp(grads["sh"], K.vec3), v_rot, v_trans, v_campos]
    global _PROJECT8_COMPILED
    ranges = _split(n, nthreads)
    if PROJECT8 and K.project_bwd8 is not None and not dev.is_cuda and _PROJECT8_COMPILED is not False:
        done = POOL.take(tmp, "pbwd8_done", 1, wp.int32, dev, zero=True)
        _run_parallel([
            (lambda b=b, e=e: _launch(K.project_bwd8, dim=(e - b + 7) // 8, inputs=inputs + [b, e],
                                      outputs=outs + [done], device=dev))
            for b, e in ranges
        ])
        if _PROJECT8_COMPILED is None:
            _PROJECT8_COMPILED = bool(done.numpy()[0])
        use_scalar = not _PROJECT8_COMPILED
    else:
        use_scalar = True
    if use_scalar:
        _run_parallel([
            (lambda b=b, e=e: _launch(K.project_bwd, dim=e - b, inputs=inputs + [b], outputs=outs, device=dev))
            for b, e in ranges
        ])
    if pose_grad:
        grads["rot_cw"] = wp.to_torch(v_rot).sum(0)
        grads["trans_cw"] = wp.to_torch(v_trans).sum(0)
        grads["campos"] = wp.to_torch(v_campos).sum(0)
    POOL.give(tmp)
    timer.lap("project_bwd")
    return grads


class Rasterize(torch.autograd.Function):
    """``(means, quats, log_scales, opacity_logits, sh, viewmat, background, slot) → (rgb, alpha, depth_sum, depth,
    attribution)`` through the Warp kernels, with the hand-written backward. ``viewmat`` is the [4, 4]
    camera_from_world tensor; its gradient (when it requires grad) includes the SH view-direction term through
    the camera centre −Rᵀt. ``depth = depth_sum / max(alpha, 1e-10)`` is computed in the compositing kernel
    (no extra torch pass on the hot path) and differentiated here."""

    @staticmethod
    def forward(ctx, plan, means, quats, log_scales, opacity_logits, sh, viewmat, background, slot):
        vm = viewmat.detach().to("cpu", torch.float64).numpy()
        outputs, saved = rasterize_forward(plan, means.detach(), quats.detach(), log_scales.detach(),
                                           opacity_logits.detach(), sh.detach(), vm, background.detach(), slot)
        ctx.plan, ctx.saved, ctx.vm = plan, saved, vm
        plan.saved = saved  # for RenderOutput.stats
        saved.plan = plan
        ctx.save_for_backward(means, quats, log_scales, opacity_logits, sh, viewmat, outputs["trans"],
                              outputs["depth_sum"])
        return outputs["rgb"], outputs["alpha"], outputs["depth_sum"], outputs["depth"], outputs["attribution"]

    @staticmethod
    def backward(ctx, v_rgb, v_alpha, v_depth_sum, v_depth, v_attr):
        means, quats, log_scales, opacity_logits, sh, viewmat, trans, depth_sum = ctx.saved_tensors
        plan = ctx.plan
        H, W = plan.height, plan.width

        # absent output gradients stay None (zero) and ∂depth is chained inside composite_bwd: no dense zero
        # images and no per-pixel torch temporaries on this (serial) path
        v_rgb, v_alpha, v_depth_sum, v_depth = (None if g is None else g.contiguous()
                                                for g in (v_rgb, v_alpha, v_depth_sum, v_depth))
        if plan.attr_count:
            v_attr = (torch.zeros((plan.attr_count, H, W), dtype=means.dtype, device=means.device)
                      if v_attr is None else v_attr.contiguous())
        else:
            v_attr = None
        pose_grad = bool(ctx.needs_input_grad[6])
        g = rasterize_backward(plan, ctx.saved, trans, means.detach(), quats.detach(), log_scales.detach(),
                               opacity_logits.detach(), sh.detach(), ctx.vm, v_rgb, v_alpha, v_depth_sum, v_attr,
                               pose_grad, v_depth, depth_sum)
        v_viewmat = None
        if pose_grad:
            vm = viewmat.detach()
            R, t = vm[:3, :3], vm[:3, 3]
            v_c = g["campos"].to(vm.dtype)
            v_viewmat = torch.zeros_like(vm)
            # campos = −Rᵀ t
            v_viewmat[:3, :3] = g["rot_cw"].to(vm.dtype) - torch.outer(t, v_c)
            v_viewmat[:3, 3] = g["trans_cw"].to(vm.dtype) - R @ v_c
        v_bg = None
        if ctx.needs_input_grad[7]:
            v_bg = (trans[..., None] * v_rgb).sum((0, 1)) if v_rgb is not None else trans.new_zeros(3)
        return None, g["means"], g["quats"], g["log_scales"], g["opacity_logits"], g["sh"], v_viewmat, v_bg, None


def plain_composite_forward(plan: RasterPlan, saved: SimpleNamespace, dtype=torch.float32):
    """Benchmark baseline: composite an already binned frame with the plain per-tile kernel (rgb only)."""
    K = _kernels_for(dtype)
    H, W = plan.height, plan.width
    P = H * W
    T = plan.tile_count
    nthreads = plan.launch_threads
    rgb = wp.empty(P, dtype=K.vec3, device=plan.device)
    trans = wp.empty(P, dtype=K.real, device=plan.device)
    lists = saved.lists
    if saved.binning == "scatter" and saved.total:  # lists hold depth ranks there: map back to Gaussian ids
        ids = wp.to_torch(saved.order)[: saved.n].long()[wp.to_torch(saved.lists)[: saved.total].long()]
        lists = wp.from_torch(ids.to(torch.int32).contiguous())
    head = [saved.tile_start, lists, saved.mean2d, saved.conic, saved.opacity, saved.color, saved.radius,
            W, H, plan.tiles_x]
    jobs = []
    for j in range(min(nthreads, T)):
        count = (T - j + nthreads - 1) // nthreads
        jobs.append(lambda j=j, count=count: _launch(K.composite_plain, dim=count,
                                                       inputs=head + [j, nthreads, rgb, trans], device=plan.device))
    _run_parallel(jobs)
    return rgb, trans
