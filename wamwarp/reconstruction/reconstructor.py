"""The past-4DGS reconstructor: initialise Gaussians from depth-lifted pixels frame by frame, fit them to the
observed images with ``wamwarp.render`` (forward + backward through torch), and export a
:class:`~wamwarp.scene.SceneState` at any reconstructed frame.

Representation during the fit:

* **static bank** — world-frame Gaussians (``owner == STATIC``), plus the **far field** (``owner == FAR``):
  pixels no depth covers (sky, the image above the Velodyne's field of view, stereo holes) lifted to
  ``far_depth`` metres, so they render instead of leaving black holes; and a learned background colour.
* **objects** — one block of Gaussians per tracked instance in its own local frame (origin: the robust centre
  of its first lifted pixels, world-aligned axes) and a pose ``world_from_object[t]`` per frame of its
  lifespan (first to last frame its mask is observed): initialised from the median 3D flow of its pixels
  (flow + depth at both ends) and refined by the photometric loss (a per-frame se(3) correction).

``add_frame(t)`` renders the current model at frame ``t``; pixel blocks the model already explains (alpha ≥ 0.6,
depth within 10 %, colour error ≤ ``covered_colour_error``) spawn nothing; the others are lifted, deduplicated in space against existing Gaussians
(Warp HashGrid, radius half the block's footprint) and appended. ``refine(n)`` runs ``n`` Adam iterations on
``(1 − 0.2)·L1 + 0.2·(1 − SSIM)`` (+ an optional depth term), sampling the frames added so far (in streaming
half of the samples go to the newest frame), with the SH degree ramp and the densify/prune strategy.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from .. import se3
from ..camera import Camera
from ..errors import UsageError
from ..gaussians import GaussianState, rgb_to_sh_dc
from ..rendering import render
from ..scene import EgoTrajectory, ObjectInfo, SceneState, Trajectory
from ._dedup import has_neighbour
from .losses import photometric_loss
from .frame_adjust import FrameAdjustments
from .strategy import DensifyPrune

__all__ = ["ReconstructionConfig", "Reconstructor", "STATIC", "FAR"]

STATIC = -1
FAR = -2
_PARAMS = ("means", "quats", "log_scales", "opacity", "sh0", "shN")
# a flow correspondence's confidence: exp(−|I_t − I_t2| / PHOTO_SCALE), the mean absolute colour difference of
# its two ends (training.world_data_real uses the same for its chained correspondences)
PHOTO_SCALE = 0.05


@dataclass
class ReconstructionConfig:
    """Settings of a reconstruction (all keyword; defaults tuned on KITTI raw at 621×188).

    Attributes:
        stride: one Gaussian per ``stride × stride`` pixel block at initialisation.
        scale_factor: initial σ = scale_factor · footprint (footprint = stride · z / f metres).
        init_opacity: initial opacity of lifted Gaussians.
        far_depth: depth (m) at which pixels without depth are lifted (far field).
        sh_degree: final SH degree; the degree grows by one every ``sh_ramp`` iterations.
        lr_means: position learning rate ×  scene extent (3DGS 1.6e-4), decayed to ``lr_means_final``.
        lr_sh0, lr_shN, lr_opacity, lr_scales, lr_quats: per-parameter rates (3DGS: 2.5e-3, 2.5e-3/20, 0.025,
            5e-3, 1e-3; SH DC, opacity and scales here ×4, ×2, ×2 for fits of a few hundred iterations per frame).
        lr_pose_t, lr_pose_r: object pose refinement (m, rad per step); lr_background.
        ssim_lambda: D-SSIM weight (0.2); depth_weight: weight of the relative depth L1 (0 = off).
        densify: run the densify/prune strategy; densify_every, densify_grad (per NDC unit, 3DGS 2e-4),
            max_gaussians.
        objects: False = the static-3DGS ablation (no object decomposition, everything in the static bank).
        min_object_pixels: smaller masks are ignored (static).
        covered_colour_error: a new frame's pixel counts as explained by the model (spawns no Gaussian) when
            the render's alpha ≥ 0.6, its depth is within 10 % and its mean colour error ≤ this.
        newest_share: share of iterations on the newest frame in streaming refinement.
        recent_frames: streaming refinement deals the other draws from the newest ``recent_frames`` frames only
            (0 = every added frame): a prediction from t looks at what the last frames saw.
        carve_margin: lifespans from visibility — a Gaussian is in free space at a frame whose measured depth
            at its pixel exceeds its depth / (1 − carve_margin) (0 = off).
        flow_depth: where the depth cue has none, triangulate depth from the flow to another frame and the
            ego motion (:mod:`.flow_depth`): ``"previous"`` (the previous added frame; causal, the first frame
            gets none), ``"neighbour"`` (any frame of the sequence, before or after: the batch fit) or
            ``"off"``; what stays without depth is far field. flow_depth_parallax: minimum parallax (degrees);
            flow_depth_span: the other frame is the one of widest baseline within this many frames.
        camera_fit: fit each frame's camera pose with the Gaussians (every frame but the first, through the
            rasterizer's pose gradient; :mod:`.frame_adjust`); lr_camera_t, lr_camera_r: its steps (m, rad).
        exposure_fit: fit each frame's per-channel gain and bias (every frame but the first); lr_exposure.
        camera_refine: align each new frame's camera photometrically with the previous frame's lidar points
            (measured: no gain at initialisation; off).
        object_align: refine each object's frame-to-frame motion photometrically (measured: +0.1 dB at
            initialisation for +175 s; off).
        seed: frame sampling and split sampling.
        threads: rasterizer CPU threads; torch_threads: torch's intra-op threads during refine (the loss).
    """

    stride: int = 1
    scale_factor: float = 0.3
    init_opacity: float = 0.9
    far_depth: float = 300.0
    sh_degree: int = 1
    sh_ramp: int = 250
    lr_means: float = 1.6e-4
    lr_means_final: float = 1.6e-6
    lr_sh0: float = 1e-2
    lr_shN: float = 2.5e-3 / 20
    lr_opacity: float = 0.05
    lr_scales: float = 1e-2
    lr_quats: float = 1e-3
    lr_pose_t: float = 2e-3
    lr_pose_r: float = 5e-4
    lr_background: float = 1e-2
    ssim_lambda: float = 0.2
    depth_weight: float = 0.05
    densify: bool = True
    densify_every: int = 100
    densify_start: int = 100
    densify_grad: float = 2e-4
    max_gaussians: int = 200_000
    objects: bool = True
    min_object_pixels: int = 150
    covered_colour_error: float = 1.0
    flow_depth: str = "previous"
    flow_depth_parallax: float = 0.3
    flow_depth_span: int = 5
    camera_fit: bool = False
    lr_camera_t: float = 1e-3
    lr_camera_r: float = 2e-4
    exposure_fit: bool = False
    lr_exposure: float = 5e-3
    camera_refine: bool = False
    object_align: bool = False
    carve_margin: float = 0.15
    newest_share: float = 0.5
    recent_frames: int = 0
    seed: int = 0
    threads: int = 2
    torch_threads: int = 1

    def validate(self) -> "ReconstructionConfig":
        checks = [("stride", self.stride >= 1), ("scale_factor", self.scale_factor > 0),
                  ("init_opacity", 0 < self.init_opacity < 1), ("far_depth", self.far_depth > 0),
                  ("sh_degree", self.sh_degree in (0, 1, 2, 3)), ("sh_ramp", self.sh_ramp >= 1),
                  ("ssim_lambda", 0 <= self.ssim_lambda <= 1), ("depth_weight", self.depth_weight >= 0),
                  ("max_gaussians", self.max_gaussians >= 1), ("newest_share", 0 <= self.newest_share <= 1),
                  ("recent_frames", self.recent_frames >= 0),
                  ("threads", self.threads >= 1), ("torch_threads", self.torch_threads >= 1), ("min_object_pixels", self.min_object_pixels >= 1),
                  ("carve_margin", 0 <= self.carve_margin < 1),
                  ("flow_depth", self.flow_depth in ("previous", "neighbour", "off")),
                  ("flow_depth_parallax", self.flow_depth_parallax > 0),
                  ("flow_depth_span", self.flow_depth_span >= 1)]
        for name, ok in checks:
            if not ok:
                raise UsageError(f"ReconstructionConfig.{name}: out of range ({getattr(self, name)!r})")
        for name in ("lr_means", "lr_sh0", "lr_shN", "lr_opacity", "lr_scales", "lr_quats", "lr_pose_t",
                     "lr_pose_r", "lr_background", "lr_means_final", "lr_camera_t", "lr_camera_r", "lr_exposure"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise UsageError(f"ReconstructionConfig.{name}: learning rates must be finite and ≥ 0, got {v}")
        return self


# ------------------------------------------------------------------------------------ Adam with row state
class _RowAdam:
    """Adam over a dict of tensors whose rows (Gaussians) are appended and pruned; state follows the rows."""

    def __init__(self, params: dict, lrs: dict, betas=(0.9, 0.999), eps=1e-15):
        self.params, self.lrs, self.betas, self.eps = params, lrs, betas, eps
        self.m = {k: torch.zeros_like(v) for k, v in params.items()}
        self.v = {k: torch.zeros_like(v) for k, v in params.items()}
        self.t = 0

    @torch.no_grad()
    def step(self):
        self.t += 1
        b1, b2 = self.betas
        c1, c2 = 1 - b1 ** self.t, 1 - b2 ** self.t
        for k, p in self.params.items():
            g = p.grad
            if g is None:
                continue
            self.m[k].mul_(b1).add_(g, alpha=1 - b1)
            self.v[k].mul_(b2).addcmul_(g, g, value=1 - b2)
            p.add_(-(self.lrs[k] / c1) * self.m[k] / ((self.v[k] / c2).sqrt() + self.eps))

    def zero_grad(self):
        for p in self.params.values():
            p.grad = None

    def remap(self, params: dict, index: torch.Tensor):
        """New parameter tensors whose rows came from old rows ``index`` (−1 = new row: zero state)."""
        for k in params:
            for store in (self.m, self.v):
                old = store[k]
                new = torch.zeros_like(params[k])
                ok = index >= 0
                new[ok] = old[index[ok]]
                store[k] = new
        self.params = params


# ------------------------------------------------------------------------------------ objects
@dataclass
class _Object:
    track_id: int
    category: str
    index: int
    observed: dict = field(default_factory=dict)  # frame -> mask pixel count
    poses: dict = field(default_factory=dict)     # frame -> [4, 4] base world_from_object
    scores: list = field(default_factory=list)

    @property
    def first(self) -> int:
        return min(self.observed)

    @property
    def last(self) -> int:
        return max(self.observed)

    def alive(self, t: int) -> bool:
        return bool(self.observed) and self.first <= t <= self.last

    def base_pose(self, t: int) -> np.ndarray:
        """Pose at ``t``: the stored one, else translation interpolated between the neighbouring ones."""
        if t in self.poses:
            return self.poses[t]
        keys = sorted(self.poses)
        lo = [k for k in keys if k < t]
        hi = [k for k in keys if k > t]
        if not lo:
            return self.poses[hi[0]]
        if not hi:
            return self.poses[lo[-1]]
        a, b = lo[-1], hi[0]
        w = (t - a) / (b - a)
        out = self.poses[a].copy()
        out[:3, 3] = (1 - w) * self.poses[a][:3, 3] + w * self.poses[b][:3, 3]
        return out


def _translation(p: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, 3] = p
    return out


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


# ------------------------------------------------------------------------------------ the reconstructor
class Reconstructor:
    """Past 4DGS reconstruction of an :class:`~wamwarp.reconstruction.sequence.ObservedSequence`
    (module docstring). Use :meth:`add_frame`, :meth:`refine`, :meth:`state`."""

    def __init__(self, seq, config: ReconstructionConfig | None = None):
        self.seq = seq
        self.config = (config or ReconstructionConfig()).validate()
        self.rng = np.random.default_rng(self.config.seed)
        self.torch_gen = torch.Generator().manual_seed(self.config.seed)
        self.frames: list[int] = []
        self.objects: dict[int, _Object] = {}
        self.owner = torch.zeros(0, dtype=torch.int64)
        # per row: the frame it was lifted from and its lifespan [lo, hi] in frames (static rows: ends where a
        # frame's measured depth shows it in free space, see _end_lifespans / _start_lifespans; far field unbounded)
        self.born = torch.zeros(0, dtype=torch.int64)
        self.life = torch.zeros(0, 2, dtype=torch.float32)
        self._adding = -1
        self._deck: list[int] = []  # frames left in the current sampling round (_sample_frame)
        self.camera_poses: dict[int, np.ndarray] = {}  # frame -> refined world_from_cam (camera_refine)
        self.p = self._empty_params()
        self.background = torch.zeros(3, dtype=torch.float32, requires_grad=True)
        self._background_set = False
        self.pose_delta: dict[tuple, torch.Tensor] = {}
        self.iteration = 0
        self.sh_active = 0
        cams = np.stack([seq.world_from_cam(t)[:3, 3] for t in seq.frames])
        self.extent = float(max(1.1 * np.linalg.norm(cams - cams.mean(0), axis=1).max(), 10.0))
        self.strategy = DensifyPrune(grad_threshold=self.config.densify_grad, every=self.config.densify_every,
                                     start=self.config.densify_start, max_count=self.config.max_gaussians)
        self.adam = _RowAdam(self.p, self._lrs())
        self.pose_adam: torch.optim.Optimizer | None = None
        self._pose_scale = torch.tensor([self.config.lr_pose_t] * 3 + [self.config.lr_pose_r] * 3)
        self.adjust = FrameAdjustments(camera=self.config.camera_fit, exposure=self.config.exposure_fit,
                                       lr_t=self.config.lr_camera_t, lr_r=self.config.lr_camera_r,
                                       lr_exposure=self.config.lr_exposure)
        self.flow_correspondences: list = []
        self.flow_depth_pixels: dict[int, int] = {}  # frame -> pixels given depth by flow triangulation
        self.timings: dict[str, float] = {"init": 0.0, "fit": 0.0, "cues": 0.0}
        self.history: list[dict] = []
        self._schedule = None  # (start iteration, length) of the means learning-rate decay

    # ---------------------------------------------------------------- parameters
    def _empty_params(self) -> dict:
        k = (self.config.sh_degree + 1) ** 2
        shapes = {"means": (0, 3), "quats": (0, 4), "log_scales": (0, 3), "opacity": (0,), "sh0": (0, 1, 3),
                  "shN": (0, k - 1, 3)}
        return {n: torch.zeros(s, dtype=torch.float32, requires_grad=True) for n, s in shapes.items()}

    def _lrs(self) -> dict:
        c = self.config
        return {"means": c.lr_means * self.extent, "quats": c.lr_quats, "log_scales": c.lr_scales,
                "opacity": c.lr_opacity, "sh0": c.lr_sh0, "shN": c.lr_shN}

    @property
    def count(self) -> int:
        return int(self.owner.shape[0])

    def _set_rows(self, new: dict, owner: torch.Tensor, index: torch.Tensor,
                  meta_index: torch.Tensor | None = None) -> None:
        """Replace the rows: ``index [M]`` old row of each new row (−1 = new: zero Adam state);
        ``meta_index`` where birth frame and lifespan come from (default ``index``; −1 = lifted now at
        frame ``self._adding`` with an unbounded lifespan; a split/clone child inherits its parent's)."""
        meta_index = index if meta_index is None else meta_index
        ok = meta_index >= 0
        born = torch.full((len(meta_index),), self._adding, dtype=torch.int64)
        life = torch.tensor([-math.inf, math.inf]).repeat(len(meta_index), 1)
        born[ok], life[ok] = self.born[meta_index[ok]], self.life[meta_index[ok]]
        self.p = {k: v.detach().contiguous().requires_grad_(True) for k, v in new.items()}
        self.owner, self.born, self.life = owner, born, life
        self.adam.remap(self.p, index)
        self.strategy.reset(self.count)

    def _alive_rows(self, t: int) -> torch.Tensor:
        """Boolean [N]: rows whose own lifespan (from visibility) contains frame ``t``."""
        return (self.life[:, 0] <= t) & (self.life[:, 1] >= t)

    def _alive_static(self, t: int) -> torch.Tensor:
        """Boolean [N]: static-bank rows (static + far field) whose lifespan contains frame ``t``."""
        return (self.owner < 0) & (self.life[:, 0] <= t) & (self.life[:, 1] >= t)

    def _append(self, rows: dict, owner: int) -> None:
        n = rows["means"].shape[0]
        if n == 0:
            return
        new = {k: torch.cat([self.p[k].detach(), rows[k]]) for k in _PARAMS}
        index = torch.cat([torch.arange(self.count), torch.full((n,), -1, dtype=torch.int64)])
        self._set_rows(new, torch.cat([self.owner, torch.full((n,), owner, dtype=torch.int64)]), index)

    def _new_rows(self, points, rgb, sigma) -> dict:
        n = len(points)
        k = (self.config.sh_degree + 1) ** 2
        logit = math.log(self.config.init_opacity / (1 - self.config.init_opacity))
        return {"means": torch.as_tensor(points, dtype=torch.float32),
                "quats": torch.tensor([1.0, 0, 0, 0]).repeat(n, 1),
                "log_scales": torch.as_tensor(np.log(np.maximum(sigma, 1e-4)), dtype=torch.float32)[:, None].repeat(1, 3),
                "opacity": torch.full((n,), logit),
                "sh0": torch.as_tensor(rgb_to_sh_dc(np.clip(rgb, 0.0, 1.0)), dtype=torch.float32)[:, None, :],
                "shN": torch.zeros(n, k - 1, 3)}

    # ---------------------------------------------------------------- object poses
    def _pose_tensor(self, obj: _Object, t: int) -> torch.Tensor:
        """world_from_object at ``t`` as a torch [4, 4] with the refinement delta applied (differentiable)."""
        base = torch.as_tensor(obj.base_pose(t), dtype=torch.float32)
        delta = self.pose_delta.get((obj.track_id, t))
        if delta is None:
            return base
        return base @ se3.se3_exp(delta * self._pose_scale)

    def _ensure_delta(self, obj: _Object, t: int) -> None:
        key = (obj.track_id, t)
        if key not in self.pose_delta:
            self.pose_delta[key] = torch.zeros(6, dtype=torch.float32, requires_grad=True)
            self._rebuild_pose_adam()

    def _rebuild_pose_adam(self) -> None:
        old = self.pose_adam.state if self.pose_adam is not None else {}
        groups = []
        for delta in self.pose_delta.values():
            groups.append({"params": [delta], "lr": 1.0})
        # Adam's step is ~lr whatever the gradient's scale, so the per-component rates enter as a scaling of the
        # parameter: delta · (lr_t, lr_t, lr_t, lr_r, lr_r, lr_r) is the se(3) correction, stepped at lr 1
        self.pose_adam = torch.optim.Adam(groups, lr=1.0, eps=1e-15)
        for g in self.pose_adam.param_groups:
            p = g["params"][0]
            if p in old:
                self.pose_adam.state[p] = old[p]

    # ---------------------------------------------------------------- cameras
    def _base_pose(self, t: int) -> np.ndarray:
        """world_from_cam of frame ``t`` before the fitted correction: ``camera_refine``'s pose or the sequence's."""
        pose = self.camera_poses.get(int(t))
        return self.seq.world_from_cam(t) if pose is None else pose

    def camera(self, t: int) -> Camera:
        """The camera of frame ``t``: the sequence's, with the refined pose once ``camera_refine`` set one and
        the fitted correction once ``camera_fit`` has one."""
        cam = self.seq.camera(t)
        if int(t) not in self.camera_poses and int(t) not in self.adjust.delta:
            return cam
        pose = self.adjust.pose(t, self._base_pose(t))
        return Camera(K=cam.K, width=cam.width, height=cam.height, world_from_cam=pose)

    def _lifted_static(self, t: int):
        """World points ``[N, 3]`` and pixel centres ``[N, 2]`` of frame ``t``'s measured depth (the target cue)
        outside every object mask."""
        dt = self.seq.target_depth(t)
        ids = self.seq.masks(t).ids if self.config.objects else np.full(dt.depth.shape, -1)
        vs, us = np.nonzero(dt.valid & (ids < 0))
        uv = np.stack([us + 0.5, vs + 0.5], -1).astype(np.float64)
        return self.camera(t).unproject(uv, dt.depth[vs, us]), uv

    def _refine_camera(self, t: int) -> dict:
        """Camera pose refinement: frame ``t``'s pose = the previous frame's refined pose moved by the
        sequence's relative motion, then aligned photometrically (:func:`~.align.refine_camera`) with the
        previous frame's depth-lifted static points; kept when the robust colour loss went down."""
        from .align import refine_camera

        prev = self.frames[-1]
        rel = _inv(self.seq.world_from_cam(prev)) @ self.seq.world_from_cam(t)
        init = self.camera(prev).world_from_cam @ rel
        cam0 = self.seq.camera(t)
        cam = Camera(K=cam0.K, width=cam0.width, height=cam0.height, world_from_cam=init)
        X, uv = self._lifted_static(prev)
        if len(X) < 100:
            self.camera_poses[t] = init
            return {"kept": False}
        pose, info = refine_camera(X, None, self.seq.image(t), cam, source_image=self.seq.image(prev),
                                   source_uv=uv)
        info["kept"] = info["loss"] < info["loss_init"]
        self.camera_poses[t] = pose if info["kept"] else init
        return info

    # ---------------------------------------------------------------- rendering the model at a frame
    def _assemble(self, t: int, *, objects: bool = True):
        """Tensors to render frame ``t``: static + far rows, and each object alive at ``t`` moved to its pose.
        Returns (dict of render tensors, row index [M] into the parameters)."""
        owner = self.owner
        parts_idx = [torch.nonzero(self._alive_static(t)).flatten()]
        means = [self.p["means"][parts_idx[0]]]
        quats = [self.p["quats"][parts_idx[0]]]
        if objects:
            for obj in self.objects.values():
                if not obj.alive(t):
                    continue
                idx = torch.nonzero((owner == obj.index) & self._alive_rows(t)).flatten()
                if idx.numel() == 0:
                    continue
                T = self._pose_tensor(obj, t)
                R, p = T[:3, :3], T[:3, 3]
                means.append(self.p["means"][idx] @ R.T + p)
                q = se3.matrix_to_quat(R)
                quats.append(se3.quat_multiply(q.expand(idx.numel(), 4), self.p["quats"][idx]))
                parts_idx.append(idx)
        index = torch.cat(parts_idx)
        sh = torch.cat([self.p["sh0"][index], self.p["shN"][index]], 1)
        g = {"means": torch.cat(means), "rotations": torch.cat(quats), "log_scales": self.p["log_scales"][index],
             "opacity_logits": self.p["opacity"][index], "sh": sh}
        return g, index

    def render_frame(self, t: int, *, grad: bool = False, objects: bool | None = None):
        """Render the model at frame ``t`` (evaluation size) → (RenderOutput, assembled tensors, row index).

        At an observed frame the fitted exposure is applied to ``rgb``; with ``grad`` the fitted camera
        correction is differentiable too."""
        objects = self.config.objects if objects is None else objects
        cam = self.camera(t)
        with torch.set_grad_enabled(grad):
            g, index = self._assemble(t, objects=objects)
            if index.numel() == 0:
                return None, g, index
            pose = self.adjust.pose_tensor(t, self._base_pose(t)) if grad else None
            out = render(g, cam, background=self.background, sh_degree=self.sh_active, threads=self.config.threads,
                         world_from_cam=pose)
            if int(t) in self.adjust.colour:
                out = dataclasses.replace(out, rgb=self.adjust.apply_exposure(t, out.rgb))
        return out, g, index

    # ---------------------------------------------------------------- adding a frame
    def add_frame(self, t: int) -> dict:
        """Lift frame ``t``'s unexplained pixels into new Gaussians (static bank, far field, objects).

        Returns counts of what was added. Frames must be added in increasing order."""
        t = int(t)
        if t not in self.seq.frames:
            raise UsageError(f"add_frame: frame {t} is not among the sequence's frames "
                             f"{self.seq.frames[0]}–{self.seq.frames[-1]}")
        if self.frames and t <= self.frames[-1]:
            raise UsageError(f"add_frame: frames are added in increasing order; {t} after {self.frames[-1]}")
        t0 = time.perf_counter()
        seq, c = self.seq, self.config
        self.adjust.add_frame(t)
        img = seq.image(t)
        ids = seq.masks(t).ids if c.objects else np.full(img.shape[:2], -1, np.int32)
        dm = self._depth_with_flow(t, seq.depth(t), ids)
        tc = time.perf_counter()
        self.timings["cues"] += tc - t0
        H, W = img.shape[:2]
        if c.camera_refine and self.frames:
            self._refine_camera(t)
        cam = self.camera(t)
        if not self._background_set:
            sky = img[~dm.valid]
            bg = np.median(sky, 0) if len(sky) > 100 else np.median(img.reshape(-1, 3), 0)
            with torch.no_grad():
                self.background.copy_(torch.as_tensor(bg, dtype=torch.float32))
            self._background_set = True
        # objects observed at t (ids of the mask provider → objects)
        if c.objects:
            self._observe_objects(t, ids)
            # masks too small to become objects are static scenery here (else their pixels would spawn nothing)
            tracked = [o.track_id for o in self.objects.values() if t in o.observed]
            ids = np.where(np.isin(ids, tracked), ids, -1)
        self._adding = t
        if self.count:  # lifespans of the existing static rows end where frame t sees free space
            self._end_lifespans(t)
        # what the current model already explains
        covered = np.zeros((H, W), bool)
        if self.count:
            out, _, _ = self.render_frame(t)
            if out is not None:
                a = out.alpha.detach().numpy()
                d = out.depth.detach().numpy()
                zt = dm.depth
                ok_depth = np.where(zt > 0, np.abs(d - zt) <= 0.1 * np.maximum(zt, 1e-3), d > 0.5 * c.far_depth)
                ok_colour = np.abs(out.rgb.detach().numpy() - img).mean(-1) <= c.covered_colour_error
                covered = (a >= 0.6) & ok_depth & ok_colour
        s = c.stride
        hb, wb = H // s, W // s
        blk = lambda x: x[:hb * s, :wb * s].reshape(hb, s, wb, s, *x.shape[2:])  # noqa: E731
        rgb = blk(img).mean(axis=(1, 3))
        z = blk(dm.depth).transpose(0, 2, 1, 3).reshape(hb, wb, s * s)
        nvalid = (z > 0).sum(-1)
        zsorted = np.sort(np.where(z > 0, z, np.inf), -1)  # median of the valid depths of each block
        zmed = np.take_along_axis(zsorted, np.maximum((nvalid - 1) // 2, 0)[..., None], -1)[..., 0]
        zmed = np.where(nvalid > 0, zmed, 0.0)
        inst = blk(ids)[:, s // 2, :, s // 2]
        cov = blk(covered).mean(axis=(1, 3)) > 0.5
        by, bx = np.mgrid[0:hb, 0:wb]
        uv = np.stack([(bx + 0.5) * s, (by + 0.5) * s], -1).reshape(-1, 2).astype(np.float64)
        f = 0.5 * (cam.fx + cam.fy)
        has_depth = (nvalid * 2 >= s * s).reshape(-1)
        zb = zmed.reshape(-1)
        inst = inst.reshape(-1)
        fresh = ~cov.reshape(-1)
        rgbb = rgb.reshape(-1, 3)
        added = {"static": 0, "far": 0, "objects": 0}
        # static surface
        sel = fresh & has_depth & (inst < 0)
        added["static"] = self._add_static(cam.unproject(uv[sel], zb[sel]), rgbb[sel], s * zb[sel] / f, STATIC)
        # far field: no depth, not an object
        sel = fresh & ~has_depth & (inst < 0)
        zf = np.full(int(sel.sum()), c.far_depth)
        added["far"] = self._add_static(cam.unproject(uv[sel], zf), rgbb[sel], s * zf / f, FAR)
        # objects
        for obj in self.objects.values():
            if t not in obj.observed:
                continue
            sel = fresh & has_depth & (inst == obj.track_id)
            if not sel.any():
                continue
            world = cam.unproject(uv[sel], zb[sel])
            T = obj.base_pose(t)
            Ti = _inv(T)
            local = world @ Ti[:3, :3].T + Ti[:3, 3]
            fp = s * zb[sel] / f
            idx = torch.nonzero(self.owner == obj.index).flatten()
            if idx.numel():
                dup = has_neighbour(self.p["means"][idx].detach().numpy(), local, 0.5 * fp)
                local, fp, col = local[~dup], fp[~dup], rgbb[sel][~dup]
            else:
                col = rgbb[sel]
            self._append(self._new_rows(local, col, c.scale_factor * fp), obj.index)
            added["objects"] += len(local)
        self._start_lifespans(t)
        self.frames.append(t)
        if c.objects and self.frames.index(t) > 0:
            self._store_flow_correspondences(self.frames[-2], t)
        self.timings["init"] += time.perf_counter() - tc
        return added

    def _depth_with_flow(self, t: int, dm, ids: np.ndarray):
        """Frame ``t``'s depth cue with the pixels it leaves empty (outside the object masks) filled by
        triangulating the flow to another frame (``flow_depth``); → a DepthMap (the cue itself when off or when
        no frame pair has flow both ways)."""
        from ..perception.cues import DepthMap
        from .flow_depth import triangulate_flow_depth

        c = self.config
        if c.flow_depth == "off" or dm.valid.all():
            return dm
        pair = self._flow_depth_pair(t)
        if pair is None:
            return dm
        other, flow, valid = pair
        want = valid & ~dm.valid & (ids < 0)
        z = triangulate_flow_depth(flow, want, self.camera(t), self.camera(other),
                                   min_parallax_deg=c.flow_depth_parallax, max_depth=0.5 * c.far_depth)
        filled = z > 0
        self.flow_depth_pixels[int(t)] = int(filled.sum())
        if not filled.any():
            return dm
        return DepthMap(depth=np.where(dm.valid, dm.depth, z).astype(np.float32), valid=dm.valid | filled,
                        provider=f"{dm.provider} + flow triangulation", dense=dm.dense, seconds=dm.seconds)

    def _flow_depth_pair(self, t: int):
        """The frame to triangulate frame ``t``'s empty pixels against: of the frames within ``flow_depth_span``
        (``"previous"``: added ones, before t; ``"neighbour"``: the sequence's, before or after), the one farthest
        from t's camera (the widest baseline). → ``(frame, flow t → frame [H, W, 2], valid
        [H, W])`` or ``None`` (no candidate, or a flow provider without that pair)."""
        c = self.config
        if c.flow_depth == "neighbour":  # the batch fit: every frame of the sequence is known
            cands = [f for f in self.seq.frames if f != t and abs(f - t) <= c.flow_depth_span]
        else:  # causal: frames already added
            cands = [f for f in self.frames if t - c.flow_depth_span <= f < t]
        if not cands:
            return None
        here = self.camera(t).world_from_cam[:3, 3]
        other = max(cands, key=lambda f: float(np.linalg.norm(self.camera(f).world_from_cam[:3, 3] - here)))
        try:
            if other < t:
                ff = self.seq.flow(other, t)
                if ff.backward is None:
                    return None
                from ..perception.flow import consistency_mask

                return other, ff.backward, consistency_mask(ff.backward, ff.flow)
            ff = self.seq.flow(t, other)
            return other, ff.flow, ff.valid
        except ValueError:  # exact flow exists for consecutive frames only
            return None

    def _free_space(self, t: int, rows: torch.Tensor) -> torch.Tensor:
        """Boolean over ``rows``: Gaussians frame ``t``'s measured depth (the sparse target cue: lidar where
        present) shows to be in free space (an object's at its pose at ``t``) — the centre projects onto a pixel whose 3×3 neighbourhood
        holds returns, all farther than its camera depth / (1 − carve_margin)."""
        import cv2

        dt = self.seq.target_depth(t)
        if rows.numel() == 0 or not dt.valid.any():
            return torch.zeros(rows.numel(), dtype=torch.bool)
        # nearest return around each pixel (conservative at depth edges; no return = unknown)
        near = cv2.erode(np.where(dt.valid, dt.depth, np.inf).astype(np.float32), np.ones((3, 3), np.uint8))
        cam = self.camera(t)
        uv, z = cam.project(self._world_means(rows, t))
        H, W = near.shape
        with np.errstate(invalid="ignore"):
            u, v = np.floor(uv[:, 0]), np.floor(uv[:, 1])
            inside = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        k = np.nonzero(inside)[0]
        zt = near[v[k].astype(np.int64), u[k].astype(np.int64)]
        free = np.zeros(len(z), bool)
        free[k] = np.isfinite(zt) & (z[k] < (1 - self.config.carve_margin) * zt)
        return torch.as_tensor(free)

    def _world_means(self, rows: torch.Tensor, t: int) -> np.ndarray:
        """World positions ``[len(rows), 3]`` of parameter ``rows`` at frame ``t`` (object rows at their pose;
        NaN for rows of an object not alive at ``t``)."""
        out = self.p["means"].detach()[rows].numpy().astype(np.float64)
        own = self.owner[rows].numpy()
        for obj in self.objects.values():
            k = own == obj.index
            if k.any() and obj.alive(t):
                T = self.object_pose(obj, t)
                out[k] = out[k] @ T[:3, :3].T + T[:3, 3]
            elif k.any():
                out[k] = np.nan
        return out

    def _end_lifespans(self, t: int) -> int:
        """Lifespans from visibility, forward: a static Gaussian lifted before ``t`` that frame ``t``'s measured
        depth shows in free space (:meth:`_free_space`) no longer exists at ``t``: its lifespan ends at t − 1.
        This handles what moves without a mask (an unsegmented car) and points that depth or pose errors put
        in front of a surface a later frame sees. Returns the number of lifespans cut."""
        if self.config.carve_margin <= 0:
            return 0
        old = torch.nonzero((self.owner != FAR) & (self.born < t)).flatten()
        rows = old[self._free_space(t, old)]
        self.life[rows, 1] = torch.clamp(self.life[rows, 1], max=float(t - 1))
        return int(rows.numel())

    def _start_lifespans(self, t: int) -> int:
        """Lifespans from visibility, backward: a static Gaussian lifted at ``t`` that an earlier frame ``t0``'s
        measured depth shows in free space did not exist then: its lifespan starts after the latest such t0."""
        if self.config.carve_margin <= 0:
            return 0
        new = torch.nonzero((self.owner != FAR) & (self.born == t)).flatten()
        cut = torch.zeros(self.count, dtype=torch.bool)
        for t0 in [f for f in self.frames if f < t]:
            rows = new[self._free_space(t0, new)]
            self.life[rows, 0] = torch.clamp(self.life[rows, 0], min=float(t0 + 1))
            cut[rows] = True
        return int(cut.sum())

    def _add_static(self, points, rgb, footprint, owner) -> int:
        if len(points) == 0:
            return 0
        idx = torch.nonzero(self.owner < 0).flatten()
        if idx.numel():
            dup = has_neighbour(self.p["means"][idx].detach().numpy(), points, 0.5 * footprint)
            points, rgb, footprint = points[~dup], rgb[~dup], footprint[~dup]
        self._append(self._new_rows(points, rgb, self.config.scale_factor * footprint), owner)
        return len(points)

    def _observe_objects(self, t: int, ids: np.ndarray) -> None:
        """Register the instances seen at ``t`` and initialise their pose at ``t``."""
        m = self.seq.masks(t)
        dm = self.seq.depth(t)
        cam = self.camera(t)
        for k, tid in enumerate(m.track_ids):
            tid = int(tid)
            sel = (ids == tid) & dm.valid
            n = int((ids == tid).sum())
            if n < self.config.min_object_pixels or sel.sum() < 20:
                continue
            vs, us = np.nonzero(sel)
            pts = cam.unproject(np.stack([us + 0.5, vs + 0.5], -1), dm.depth[vs, us])
            centre = np.median(pts, 0)
            obj = self.objects.get(tid)
            if obj is None:
                obj = _Object(track_id=tid, category=m.categories[k] if k < len(m.categories) else "Car",
                              index=len(self.objects))
                self.objects[tid] = obj
                obj.poses[t] = _translation(centre)
            else:
                obj.poses[t] = self._propagate_pose(obj, t, centre)
            obj.observed[t] = n
            obj.scores.append(float(m.scores[k]) if k < len(m.scores) else 1.0)
            self._ensure_delta(obj, t)

    def _propagate_pose(self, obj: _Object, t: int, centre: np.ndarray) -> np.ndarray:
        """Pose at ``t`` from the last observed pose: translated by the median 3D flow of the object's pixels
        (flow t_prev→t lifted by depth at both ends), else by the displacement of the mask's robust centre."""
        from ..perception.lifting import flow_correspondences

        prev = max(k for k in obj.poses if k < t)
        base = obj.base_pose(prev)
        if (obj.track_id, prev) in self.pose_delta:
            base = self.object_pose(obj, prev)
        shift = None
        if prev == t - 1:
            seq = self.seq
            try:
                corr = flow_correspondences([seq.flow(prev, t)], seq.depth(prev), seq.depth(t), seq.K,
                                            seq._poses, masks=seq.masks(prev), stride=2)
                sel = corr.track == obj.track_id
                if sel.sum() >= 20:
                    shift = np.median(corr.f[sel], 0)
            except ValueError:
                shift = None
        if shift is None:
            last_c = self._object_centre_world(obj, prev, base)
            shift = centre - last_c
        motion = _translation(shift)
        if self.config.object_align:
            motion = self._align_object(obj, prev, t, motion)
        return motion @ base

    def _align_object(self, obj: _Object, prev: int, t: int, motion: np.ndarray) -> np.ndarray:
        """The object's world motion ``prev → t`` refined photometrically from ``motion`` (:func:`~.align.align_points`):
        its depth-lifted pixels at ``prev`` (mask eroded by one pixel, away from its outline) carried into
        frame ``t``; kept when the robust colour loss went down."""
        import cv2

        from .align import align_points

        dm = self.seq.depth(prev)
        mask = (self.seq.masks(prev).ids == obj.track_id).astype(np.uint8)
        mask = cv2.erode(mask, np.ones((3, 3), np.uint8)).astype(bool) & dm.valid
        if mask.sum() < 50:
            return motion
        vs, us = np.nonzero(mask)
        uv = np.stack([us + 0.5, vs + 0.5], -1).astype(np.float64)
        X = self.camera(prev).unproject(uv, dm.depth[vs, us])
        M, info = align_points(X, None, self.seq.image(t), self.camera(t), init=motion,
                               source_image=self.seq.image(prev), source_uv=uv)
        return M if info["loss"] < info["loss_init"] else motion

    def _object_centre_world(self, obj: _Object, t: int, pose: np.ndarray) -> np.ndarray:
        idx = torch.nonzero(self.owner == obj.index).flatten()
        local = self.p["means"][idx].detach().numpy().astype(np.float64).mean(0) if idx.numel() else np.zeros(3)
        return pose[:3, :3] @ local + pose[:3, 3]

    def _store_flow_correspondences(self, t0: int, t1: int) -> None:
        """3D flow correspondences t0 → t1 (flow + depth, occlusion-checked) with per-sample confidence."""
        from ..perception.lifting import flow_correspondences

        seq = self.seq
        try:
            corr = flow_correspondences([seq.flow(t0, t1)] if t1 == t0 + 1 else
                                        [seq.flow(k, k + 1) for k in range(t0, t1)],
                                        seq.depth(t0), seq.depth(t1), seq.K, seq._poses, masks=seq.masks(t0), stride=4)
        except ValueError:
            return
        # confidence: 1 for a consistent two-sided depth, lowered with the photometric mismatch of the ends
        a = seq.image(t0)[np.clip(corr.uv_t[:, 1].round().astype(int), 0, seq.size[1] - 1),
                          np.clip(corr.uv_t[:, 0].round().astype(int), 0, seq.size[0] - 1)]
        b = seq.image(t1)[np.clip(corr.uv_t2[:, 1].round().astype(int), 0, seq.size[1] - 1),
                          np.clip(corr.uv_t2[:, 0].round().astype(int), 0, seq.size[0] - 1)]
        conf = np.exp(-np.abs(a - b).mean(1) / PHOTO_SCALE).astype(np.float32)
        self.flow_correspondences.append({"t": t0, "t2": t1, "x": corr.x.astype(np.float32),
                                          "f": corr.f.astype(np.float32), "track": corr.track.astype(np.int64),
                                          "confidence": conf, "provider": corr.provider})

    # ---------------------------------------------------------------- fitting
    def _sample_frame(self, newest: bool) -> int:
        """The next frame to fit: frames are dealt from shuffled decks of all added frames, so over any
        ``len(frames)`` iterations each frame is fitted once (random draws leave some frames with half as many
        iterations in a short fit); in streaming, ``newest_share`` of the draws go to the newest frame."""
        if newest and len(self.frames) > 1 and self.rng.random() < self.config.newest_share:
            return self.frames[-1]
        window = self.frames[-self.config.recent_frames:] if newest and self.config.recent_frames else self.frames
        if not self._deck or set(self._deck) - set(window):
            self._deck = [int(f) for f in self.rng.permutation(window)]
        return self._deck.pop()

    def refine(self, iterations: int, *, streaming: bool = False, time_budget_s: float | None = None,
               progress=None) -> dict:
        """Run ``iterations`` warm-started fitting iterations over the frames added so far.

        ``streaming`` puts ``newest_share`` of the samples on the newest frame; ``time_budget_s`` stops
        early; ``progress`` is called as ``progress(iteration, loss)``. Returns ``{"iterations", "loss"}``."""
        if not self.frames:
            raise UsageError("refine: add a frame first (add_frame)")
        if iterations < 0:
            raise UsageError(f"refine: iterations must be ≥ 0, got {iterations}")
        c = self.config
        t_start = time.perf_counter()
        self._schedule = (self.iteration, max(int(iterations), 1))
        loss_v = float("nan")
        done = 0
        threads = torch.get_num_threads()
        torch.set_num_threads(c.torch_threads)  # image-sized torch ops: extra threads mostly spin on a busy machine
        try:
            for _ in range(int(iterations)):
                if time_budget_s is not None and time.perf_counter() - t_start > time_budget_s:
                    break
                loss_v = self._iterate(self._sample_frame(streaming))
                done += 1
                if progress is not None:
                    progress(self.iteration, loss_v)
        finally:
            torch.set_num_threads(threads)
        self.timings["fit"] += time.perf_counter() - t_start
        return {"iterations": done, "loss": loss_v}

    def _sh_degree_now(self) -> int:
        """The SH degree of the ramp at the current iteration (one more every ``sh_ramp``)."""
        return min(self.config.sh_degree, self.iteration // self.config.sh_ramp)

    def _means_lr(self) -> float:
        c = self.config
        start, length = self._schedule or (0, 1)
        frac = min(max((self.iteration - start) / length, 0.0), 1.0)
        lr0, lr1 = c.lr_means * self.extent, max(c.lr_means_final, 1e-12) * self.extent
        return float(math.exp((1 - frac) * math.log(lr0) + frac * math.log(lr1)))

    def _iterate(self, t: int) -> float:
        c = self.config
        self.sh_active = self._sh_degree_now()
        cam = self.camera(t)
        target = torch.as_tensor(self.seq.image(t))
        out, g, index = self.render_frame(t, grad=True)
        if out is None:
            return float("nan")
        g["means"].retain_grad()
        pred = out.rgb
        loss = photometric_loss(pred, target, ssim_lambda=c.ssim_lambda)
        if c.depth_weight > 0:
            dt = self.seq.target_depth(t)
            zt = torch.as_tensor(dt.depth)
            m = torch.as_tensor(dt.valid) & (out.alpha.detach() > 0.5)
            if bool(m.any()):
                loss = loss + c.depth_weight * ((out.depth[m] - zt[m]).abs() / zt[m]).mean()
        self.adam.zero_grad()
        self.adjust.zero_grad(t)
        if self.pose_adam is not None:
            self.pose_adam.zero_grad(set_to_none=True)
        self.background.grad = None
        loss.backward()
        self.adam.lrs["means"] = self._means_lr()
        self.adam.step()
        with torch.no_grad():
            if self.background.grad is not None:
                self.background -= c.lr_background * torch.sign(self.background.grad)
                self.background.clamp_(0, 1)
            if self.pose_adam is not None:
                self.pose_adam.step()
        self.adjust.step(t)
        # densification statistics: screen-space gradient ≈ |∂L/∂μ_world| · z / f (per pixel), × W/2 to
        # express it per NDC unit as 3DGS's threshold is
        if c.densify and g["means"].grad is not None:
            with torch.no_grad():
                gw = g["means"].grad
                Rcw = torch.as_tensor(cam.cam_from_world[:3, :3], dtype=torch.float32)
                tcw = torch.as_tensor(cam.cam_from_world[:3, 3], dtype=torch.float32)
                z = (g["means"].detach() @ Rcw[2] + tcw[2]).clamp_min(1e-3)
                screen = gw.norm(dim=1) * z / (0.5 * (cam.fx + cam.fy)) * (0.5 * cam.width)
                full = torch.zeros(self.count)
                vis = torch.zeros(self.count, dtype=torch.bool)
                full[index] = screen
                vis[index] = gw.abs().sum(1) > 0
                self.strategy.accumulate(full, vis)
        self.iteration += 1
        if c.densify and self.strategy.due(self.iteration):
            self._densify()
        return float(loss.detach())

    @torch.no_grad()
    def _densify(self) -> None:
        scales = self.p["log_scales"].detach().exp()
        opacity = torch.sigmoid(self.p["opacity"].detach())
        dec = self.strategy.step(scales=scales, opacity=opacity, extent=self.extent, protect=self.owner == FAR)
        keep_idx = torch.nonzero(dec.keep).flatten()
        rows = {k: [v.detach()[keep_idx]] for k, v in self.p.items()}
        owner = [self.owner[keep_idx]]
        index = [keep_idx]
        parent = [keep_idx]
        if dec.clone.numel():
            for k, v in self.p.items():
                rows[k].append(v.detach()[dec.clone])
            owner.append(self.owner[dec.clone])
            index.append(torch.full((dec.clone.numel(),), -1, dtype=torch.int64))
            parent.append(dec.clone)
        if dec.split.numel():
            sp = dec.split
            q = self.p["quats"].detach()[sp]
            R = se3.quat_to_matrix(q)
            s = scales[sp]
            for _ in range(2):
                noise = torch.randn(sp.numel(), 3, generator=self.torch_gen) * s
                rows["means"].append(self.p["means"].detach()[sp] + (R @ noise[:, :, None])[:, :, 0])
                rows["log_scales"].append(torch.log(s / self.strategy.split_factor))
                for k in ("quats", "opacity", "sh0", "shN"):
                    rows[k].append(self.p[k].detach()[sp])
                owner.append(self.owner[sp])
                index.append(torch.full((sp.numel(),), -1, dtype=torch.int64))
                parent.append(sp)
        self._set_rows({k: torch.cat(v) for k, v in rows.items()}, torch.cat(owner), torch.cat(index),
                       torch.cat(parent))

    # ---------------------------------------------------------------- export
    def gaussians_of(self, rows: torch.Tensor, *, world_from: np.ndarray | None = None, object_id: int = -1,
                     lifespan=(-np.inf, np.inf), t_ref: float = 0.0, twist_fwd=None, twist_bwd=None,
                     exposure=None) -> GaussianState:
        """The Gaussians of parameter ``rows`` as a GaussianState (moved by ``world_from`` [4, 4] if given).

        ``exposure = (gain [3], bias [3])`` bakes a frame's fitted exposure into the colours: every SH
        coefficient × gain and the DC term shifted so that the colour c becomes gain · c + bias (exact for the
        composite where alpha = 1, with the background mapped the same way)."""
        p = {k: v.detach()[rows].numpy() for k, v in self.p.items()}
        means, quats = p["means"].astype(np.float64), p["quats"].astype(np.float64)
        if world_from is not None:
            R = world_from[:3, :3]
            means = means @ R.T + world_from[:3, 3]
            qR = se3.matrix_to_quat(torch.as_tensor(R)).numpy()
            quats = se3.quat_multiply(torch.as_tensor(np.broadcast_to(qR, quats.shape).copy()),
                                      torch.as_tensor(quats)).numpy()
        n = len(means)
        sh = np.concatenate([p["sh0"], p["shN"]], 1)
        if exposure is not None:
            gain, bias = (np.asarray(x, np.float64) for x in exposure)
            sh = sh * gain.astype(np.float32)
            sh[:, 0] += rgb_to_sh_dc(0.5 * gain + bias).astype(np.float32)  # colour 0.5 ↦ 0.5·gain + bias
        life = np.tile(np.array(lifespan, np.float32), (n, 1))
        kw = {}
        if twist_fwd is not None:
            kw["twist_fwd"] = np.asarray(twist_fwd, np.float32).reshape(n, 6)
            kw["twist_bwd"] = np.asarray(twist_bwd, np.float32).reshape(n, 6)
        return GaussianState.from_numpy(means=means.astype(np.float32), rotations=quats.astype(np.float32),
                                        log_scales=p["log_scales"], opacity_logits=p["opacity"], sh=sh,
                                        lifespan=life, t_ref=np.full(n, t_ref, np.float32),
                                        object_id=np.full(n, object_id, np.int32), **kw)

    def object_pose(self, obj: _Object, t: int) -> np.ndarray:
        """Refined world_from_object ``[4, 4]`` float64 at ``t``."""
        with torch.no_grad():
            return self._pose_tensor(obj, t).double().numpy()

    def state(self, t: int | None = None) -> SceneState:
        """The :class:`~wamwarp.scene.SceneState` at reconstructed frame ``t`` (default: the last added).

        Static bank = the static + far-field Gaussians alive at ``t``, each with its lifespan from visibility
        (unbounded unless a frame's measured depth showed it in free space, :meth:`_end_lifespans`). Each object alive at ``t`` is a block of
        world-frame splats at its pose at ``t`` with lifespan = [first, last] observed frame, t_ref = t and
        per-splat twists from its motion (forward: t→t+1 extrapolated from t−1→t; backward: t→t−1).
        Trajectories: the object's centre (its splats' mean) at every observed frame ≤ t; headings unknown
        (None). ``meta`` carries providers, background, lifespans, config and the 3D flow correspondences."""
        if not self.frames:
            raise UsageError("state: no frame added yet")
        t = self.frames[-1] if t is None else int(t)
        if t not in self.frames:
            raise UsageError(f"state: frame {t} was not reconstructed (frames: {self.frames})")
        alive = torch.nonzero(self._alive_static(t)).flatten()
        exposure = self.adjust.exposure_of(t)  # the state at t renders as frame t's camera recorded it
        static = self.gaussians_of(alive, exposure=exposure)
        static = static.replace(lifespan=self.life[alive].numpy())
        blocks, infos, trajs, start = [], [], {}, 0
        for obj in sorted(self.objects.values(), key=lambda o: o.track_id):
            if not (self.config.objects and obj.alive(t)):
                continue
            rows = torch.nonzero((self.owner == obj.index) & self._alive_rows(t)).flatten()
            if rows.numel() == 0:
                continue
            T = self.object_pose(obj, t)
            fwd, bwd = self._splat_twists(obj, t, rows, T)
            g = self.gaussians_of(rows, world_from=T, object_id=obj.track_id,
                                  lifespan=(obj.first, obj.last), t_ref=float(t), twist_fwd=fwd, twist_bwd=bwd,
                                  exposure=exposure)
            blocks.append(g)
            conf = float(np.mean(obj.scores)) if obj.scores else 1.0
            infos.append(ObjectInfo(obj.track_id, obj.category, float(np.clip(conf, 0, 1)), start, g.count))
            start += g.count
            local_c = self.p["means"][rows].detach().numpy().astype(np.float64).mean(0)
            seen = [f for f in sorted(obj.observed) if f <= t] or [t]
            centres = np.stack([self.object_pose(obj, f)[:3, :3] @ local_c + self.object_pose(obj, f)[:3, 3]
                                for f in seen])
            trajs[obj.track_id] = Trajectory(np.array(seen), centres,
                                             confidence=np.array([min(1.0, obj.observed.get(f, 0) / 500.0)
                                                                  for f in seen]))
        dynamic = GaussianState.concat(blocks) if blocks else GaussianState.empty(sh_degree=self.config.sh_degree)
        ego_frames = [f for f in self.frames if f <= t]
        ego = EgoTrajectory(np.array(ego_frames), np.stack([self.camera(f).world_from_cam for f in ego_frames]))
        meta = {"source": "reconstruction (wamwarp.reconstruction)", "providers": dict(self.seq.providers),
                "background": self._background_at(exposure),
                "exposure": None if exposure is None else {"frame": t, "gain": exposure[0].tolist(),
                                                           "bias": exposure[1].tolist()},
                "sequence": {"kind": self.seq.kind, "name": self.seq.name, "frames": list(self.frames),
                             "size": list(self.seq.size)},
                "lifespans": {str(o.track_id): [o.first, o.last] for o in self.objects.values() if o.observed},
                "object_poses": {str(o.track_id): {str(f): self.object_pose(o, f).tolist()
                                                   for f in range(o.first, min(o.last, t) + 1) if f in self.frames}
                                 for o in self.objects.values() if o.observed and o.first <= t},
                "flow_correspondences": [fc for fc in self.flow_correspondences if fc["t2"] <= t],
                "config": asdict(self.config), "sh_degree": self.config.sh_degree}
        return SceneState(static=static, dynamic=dynamic, objects=infos, trajectories=trajs, ego=ego, frame=t,
                          camera=self.camera(t), meta=meta)

    def _background_at(self, exposure) -> list:
        bg = self.background.detach().numpy().astype(np.float64)
        if exposure is not None:
            bg = np.clip(exposure[0] * bg + exposure[1], 0.0, 1.0)
        return bg.tolist()

    def _splat_twists(self, obj: _Object, t: int, rows: torch.Tensor, T: np.ndarray):
        """Per-splat twists (ρ, ω) per frame in the Gaussian-centred world-aligned frame of
        :mod:`wamwarp.gaussians`: forward from the motion t−1→t (constant velocity), backward t→t−1."""
        n = rows.numel()
        means = (self.p["means"][rows].detach().numpy().astype(np.float64) @ T[:3, :3].T) + T[:3, 3]

        def twist(T_other):  # motion that takes the object from pose T to pose T_other in one frame
            M = T_other @ _inv(T)
            omega = se3.so3_log(torch.as_tensor(M[:3, :3])).numpy()
            disp = means @ M[:3, :3].T + M[:3, 3] - means
            return np.concatenate([disp, np.broadcast_to(omega, (n, 3))], 1)

        prev = t - 1 if obj.alive(t - 1) else None
        nxt = t + 1 if obj.alive(t + 1) and (t + 1) in self.frames else None
        bwd = twist(self.object_pose(obj, prev)) if prev is not None else np.zeros((n, 6))
        if nxt is not None:
            fwd = twist(self.object_pose(obj, nxt))
        elif prev is not None:  # constant velocity: the inverse of the backward motion
            Mb = self.object_pose(obj, prev) @ _inv(T)
            fwd = twist(_inv(Mb) @ T)
        else:
            fwd = np.zeros((n, 6))
        return fwd, bwd


# ------------------------------------------------------------------------------------ checkpoints
def checkpoint_data(rec: Reconstructor) -> tuple[dict, dict]:
    """Everything needed to continue a fit: ``(tensors, doc)`` for safetensors + JSON (no pickling).

    Holds the Gaussian parameters and their owners, Adam's moments, the objects with their base poses and
    refinement deltas (the pose optimiser's moments are not kept: it restarts, a small perturbation), the
    background, the iteration, the frames added, the flow correspondences and the frame sampler's state."""
    tensors = {f"p_{k}": v.detach().contiguous() for k, v in rec.p.items()}
    tensors.update({f"m_{k}": v.contiguous() for k, v in rec.adam.m.items()})
    tensors.update({f"v_{k}": v.contiguous() for k, v in rec.adam.v.items()})
    tensors["owner"] = rec.owner.contiguous()
    tensors["born"] = rec.born.contiguous()
    tensors["life"] = rec.life.contiguous()
    tensors["background"] = rec.background.detach().contiguous()
    deltas = []
    for k, (key, d) in enumerate(rec.pose_delta.items()):
        tensors[f"delta_{k}"] = d.detach().contiguous()
        deltas.append([int(key[0]), int(key[1])])
    for k, fc in enumerate(rec.flow_correspondences):
        for name in ("x", "f", "track", "confidence"):
            tensors[f"flow{k}_{name}"] = torch.as_tensor(fc[name]).contiguous()
    objects = [{"track_id": o.track_id, "category": o.category, "index": o.index,
                "observed": {str(f): n for f, n in o.observed.items()},
                "poses": {str(f): p.tolist() for f, p in o.poses.items()}, "scores": o.scores}
               for o in rec.objects.values()]
    doc = {"frames": rec.frames, "iteration": rec.iteration, "adam_t": rec.adam.t, "objects": objects,
           "deltas": deltas, "background_set": rec._background_set, "timings": rec.timings,
           "flows": [{"t": fc["t"], "t2": fc["t2"], "provider": fc["provider"]} for fc in rec.flow_correspondences],
           "rng": rec.rng.bit_generator.state, "torch_rng": rec.torch_gen.get_state().tolist(),
           "history": rec.history, "camera_poses": {str(t): p.tolist() for t, p in rec.camera_poses.items()},
           "deck": list(rec._deck)}
    adj_tensors, doc["frame_adjust"] = rec.adjust.state_tensors()
    tensors.update({f"adjust_{k}": v for k, v in adj_tensors.items()})
    return tensors, doc


def restore_checkpoint(rec: Reconstructor, tensors: dict, doc: dict) -> Reconstructor:
    """Load :func:`checkpoint_data` output into a fresh Reconstructor of the same sequence and config."""
    try:
        rec.p = {k: tensors[f"p_{k}"].clone().requires_grad_(True) for k in _PARAMS}
        rec.adam = _RowAdam(rec.p, rec._lrs())
        rec.adam.m = {k: tensors[f"m_{k}"].clone() for k in _PARAMS}
        rec.adam.v = {k: tensors[f"v_{k}"].clone() for k in _PARAMS}
        rec.adam.t = int(doc["adam_t"])
        rec.owner = tensors["owner"].clone()
        rec.born = tensors["born"].clone()
        rec.life = tensors["life"].clone()
        with torch.no_grad():
            rec.background.copy_(tensors["background"])
        rec._background_set = bool(doc["background_set"])
        rec.frames = [int(f) for f in doc["frames"]]
        rec.iteration = int(doc["iteration"])
        rec.sh_active = rec._sh_degree_now()  # renders as before the save
        rec.objects = {}
        for o in doc["objects"]:
            rec.objects[int(o["track_id"])] = _Object(
                track_id=int(o["track_id"]), category=o["category"], index=int(o["index"]),
                observed={int(f): int(n) for f, n in o["observed"].items()},
                poses={int(f): np.array(p) for f, p in o["poses"].items()}, scores=list(o["scores"]))
        rec.pose_delta = {}
        for k, (tid, f) in enumerate(doc["deltas"]):
            rec.pose_delta[(int(tid), int(f))] = tensors[f"delta_{k}"].clone().requires_grad_(True)
        rec.pose_adam = None
        if rec.pose_delta:
            rec._rebuild_pose_adam()
        rec.flow_correspondences = [{**fc, **{n: tensors[f"flow{k}_{n}"].numpy() for n in
                                              ("x", "f", "track", "confidence")}} for k, fc in enumerate(doc["flows"])]
        rec.timings = {k: float(v) for k, v in doc["timings"].items()}
        rec.rng.bit_generator.state = doc["rng"]
        rec.torch_gen.set_state(torch.tensor(doc["torch_rng"], dtype=torch.uint8))
        rec.history = list(doc.get("history", []))
        rec.camera_poses = {int(t): np.array(p) for t, p in doc["camera_poses"].items()}
        rec._deck = [int(f) for f in doc["deck"]]
        rec.adjust.load({k[len("adjust_"):]: v for k, v in tensors.items() if k.startswith("adjust_")},
                        doc.get("frame_adjust", {}))
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise UsageError(f"checkpoint: incomplete or corrupt ({exc})") from None
    rec.strategy.reset(rec.count)
    return rec
