"""The actor policy π(s_t, h) of 4DGS-WAM (paper Sec. "Future Prediction", appendix "Policy Network").

For every actor — each tracked dynamic object and the ego camera — π reads the actor's recent centre trajectory
and a queried horizon ``h`` (frames, integer ≥ 1) and returns one target-horizon SE(3) action in one evaluation::

    z_n = [c_n ; c_n − c_{n−1} ; ν_n] ∈ R⁹           latest 8 observations per actor (fewer: masked)
                                                     (features="motion": + [v_n − v_t ; age ; yaw rate] ∈ R¹⁴;
                                                      "motion-fit": + a quadratic fit's [offset ; Δv ; a] ∈ R²³)
    x_n = W_z z_n + W_h h,   m' = m + W_h h           width 96, learned memory token m appended last
    3 × causal temporal block (4 heads, RMSNorm, SwiGLU)   m sees every valid observation, history never sees m
    3D kNN interaction (k = 4) among the actors of a scene, on the memory features
    û = head(RMSNorm(m'))                            the normalised memory feature is the head's only input
    â = Φ_h(a_CV + σ ⊙ tanh(û)),  σ = (0.90, 0.10, 0.90, 0.10, 0.10, 0.25)

The residual head's last layer is zero-initialised, so an untrained policy returns exactly Φ_h(a_CV), the
constant-velocity prior.

Action frames (what the engine applies; ``a = (dx, dy, dz, roll, pitch, yaw)``, metres / radians,
``R(a) = Rz(roll)·Rx(pitch)·Ry(yaw)`` from :mod:`wamwarp.se3`):

* **Objects** — a *world-frame* motion about the object centre ``c`` (its box / splat centre at time t):
  splat means move as ``μ̂ = c + R(a)(μ − c) + t`` with ``t = (dx, dy, dz)`` in world coordinates, so the centre
  moves to ``c + t``. Yaw turns about the world vertical (the world ``y`` axis; KITTI ``y`` points down, so a
  positive yaw turns ``+z`` towards ``+x``). Roll and pitch are predicted (and supervised to zero).
* **Ego** — the relative camera motion ``M = inv(P_t) · P_{t+h}`` expressed in camera-t coordinates, with
  ``P = world_from_cam`` (4×4); the predicted camera is ``P_{t+h} = P_t · action_to_matrix(a)``. The action is
  relative to whatever camera the poses describe (for KITTI tracking with the ORB-SLAM3 poses: the rectified
  camera 0, the frame of the labels).

Internally the network works in a per-scene *canonical frame*: the world frame translated to the ego camera
centre at t and turned about the world vertical by the camera's heading (roll/pitch of the camera are not
removed, so "up" stays the world's up). Object centres, velocities, CV priors and residuals live in that frame and
are conjugated back to world coordinates on output; the ego lives in its camera-t frame, which the canonical
frame matches up to the camera's small pitch/roll. Positions enter the tokens divided by ``position_scale`` (20 m),
velocities (per frame) divided by σ[:3] = (0.9, 0.1, 0.9), the residual's units. This makes π invariant to the arbitrary world frame of a sequence.

Object heading θ (for the yaw prior and the yaw teacher) is *tangent-derived*: θ_n = se3.heading_of(Δ) — the
project's one heading definition, KITTI's ``rotation_y`` convention, forward = (cos θ, 0, −sin θ) — of the
ground-plane displacement Δ from the latest earlier observation at least ``heading_baseline`` (1 m) away, within
``heading_max_lag`` (10) frames; invalid otherwise. A caller may pass measured headings (same convention, e.g.
``Trajectory.headings``) instead; only heading differences enter π.

Public API::

    PolicyModel.load(path) / model.save(path)          safetensors weights + JSON config, no code execution
    load_default_policy()                               the checkpoint shipped in wamwarp/assets/policy/
    model.predict_actions(trajectories, ego_poses, h)  -> {actor_id: action[6]} (objects world, ego camera-t)
    build_scene_sample / collate_samples / policy_loss / teacher_targets   (training and evaluation)
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from wamwarp import se3
from wamwarp.scene import EGO
from wamwarp._io import atomic_write_bytes, atomic_write_text
from wamwarp.models._layers import RMSNorm

__all__ = [
    "state_policy",
    "EGO_ID",
    "SIGMA",
    "PolicyConfig",
    "PolicyModel",
    "ActorTrack",
    "SceneSample",
    "build_scene_sample",
    "collate_samples",
    "teacher_targets",
    "policy_loss",
    "track_headings",
    "canonical_to_world_actions",
    "load_default_policy",
    "DEFAULT_POLICY_PATH",
    "FEATURE_SETS",
    "FRAME_RATE_HZ",
    "MOVING_SPEED_MPS",
    "quadratic_fit_features",
]

EGO_ID = EGO  # the one ego actor id, wamwarp.scene.EGO
SIGMA = (0.90, 0.10, 0.90, 0.10, 0.10, 0.25)  # residual scales: metres ×3, radians ×3 (paper Eq. action-scales)
FORMAT_NAME = "wamwarp-policy"
FORMAT_VERSION = 1
DEFAULT_POLICY_PATH = Path(__file__).resolve().parents[1] / "assets" / "policy" / "policy.safetensors"
_EPS = 1e-6  # Charbonnier stabiliser ε (paper)
FEATURE_SETS = {"paper": 9, "motion": 14, "motion-fit": 23}  # token feature set → token_dim (PolicyConfig.features)
FRAME_RATE_HZ = 10.0  # KITTI frame rate: speeds in m/s = m/frame × 10
MOVING_SPEED_MPS = 0.5  # an actor "moves" when its mean speed over the observed window is at least this


@dataclass(frozen=True)
class PolicyConfig:
    """Architecture and input-normalisation constants (stored in the checkpoint's JSON)."""

    width: int = 96
    heads: int = 4
    blocks: int = 3
    history: int = 8  # latest observations per actor
    knn: int = 4
    token_dim: int = 9  # [c; c − c_prev; ν]
    ffn_hidden: int = 256  # SwiGLU hidden width (≈ 8/3 · width)
    sigma: tuple = SIGMA
    position_scale: float = 20.0  # metres; token centres are divided by this
    horizon_scale: float = 5.0  # frames; the horizon enters the projection as h / horizon_scale
    velocity_scale: tuple = SIGMA[:3]  # m/frame; token velocities are divided by these (the residual units)
    heading_baseline: float = 1.0  # metres of ground-plane displacement for a tangent heading
    heading_max_lag: int = 10  # frames searched back for that displacement
    max_yaw_rate: float = 0.15  # rad/frame; clamp of the tangent-derived CV yaw rate (noise guard)
    # "paper": z_n = [c; c − c_prev; ν] (9). "motion" (issue 14, an option chosen by validation) appends
    # [(v_n − v_t) / accel_scale (3); (t − frame_n) / history (1); yaw rate / yaw_rate_scale (1)] (14): the
    # velocity change against the latest one, the observation's age and its yaw rate (ego: camera, objects:
    # tangent headings), which the attention cannot form precisely from raw centres. "motion-fit" (issue 14,
    # second round) appends a least-squares quadratic fit ĉ(τ) = p + v τ + a τ²/2 of the window's centres
    # (τ = frame − latest frame): [(c_n − ĉ(τ_n)) (3); v(0) − v_t (3); a (3)], each / accel_scale (23): a
    # smoothed velocity and acceleration and how far each label lies off the smooth track (label jitter).
    features: str = "paper"
    accel_scale: float = 0.05  # m/frame; velocity changes are divided by this ("motion" features)
    yaw_rate_scale: float = 0.05  # rad/frame; yaw rates are divided by this ("motion" features)

    def __post_init__(self):
        _validate_config(self)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["sigma"] = list(self.sigma)
        d["velocity_scale"] = list(self.velocity_scale)
        return d

    @classmethod
    def from_dict(cls, d: Mapping, *, source: str = "config") -> "PolicyConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"{source}: unknown policy config keys {unknown} (this wamwarp knows {sorted(known)})")
        kw = dict(d)
        for key in ("sigma", "velocity_scale"):
            if key in kw:
                if not isinstance(kw[key], (list, tuple)):
                    raise ValueError(f"{source}: config {key} must be a list of numbers, got {kw[key]!r}")
                kw[key] = tuple(kw[key])
        try:
            return cls(**kw)
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from None


_INT_FIELDS = ("width", "heads", "blocks", "history", "knn", "token_dim", "ffn_hidden", "heading_max_lag")
_FLOAT_FIELDS = ("position_scale", "horizon_scale", "heading_baseline", "max_yaw_rate", "accel_scale",
                 "yaw_rate_scale")


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _validate_config(cfg: PolicyConfig) -> None:
    """Every config value of the right type and range (a checkpoint's JSON is user input): ValueError naming it."""
    for name in _INT_FIELDS:
        v = getattr(cfg, name)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ValueError(f"config {name} must be an integer ≥ 1, got {v!r}")
    for name in _FLOAT_FIELDS:
        v = getattr(cfg, name)
        if not _is_number(v) or not math.isfinite(v) or v <= 0:
            raise ValueError(f"config {name} must be a finite number > 0, got {v!r}")
    for name, n in (("sigma", 6), ("velocity_scale", 3)):
        v = getattr(cfg, name)
        if not isinstance(v, (tuple, list)) or len(v) != n:
            raise ValueError(f"config {name} must have {n} entries, got {v!r}")
        if not all(_is_number(x) and math.isfinite(x) and x > 0 for x in v):
            raise ValueError(f"config {name} entries must be finite numbers > 0, got {list(v)!r}")
    if cfg.features not in FEATURE_SETS:
        raise ValueError(f"config features must be one of {sorted(FEATURE_SETS)}, got {cfg.features!r}")
    if cfg.token_dim != FEATURE_SETS[cfg.features]:
        raise ValueError(f"config token_dim must be {FEATURE_SETS[cfg.features]} for features "
                         f"{cfg.features!r}, got {cfg.token_dim}")
    if cfg.width % cfg.heads:
        raise ValueError(f"config width {cfg.width} is not divisible by heads {cfg.heads}")


# ============================================================================================ feature building
@dataclass
class ActorTrack:
    """One actor's observed trajectory (world frame, metres).

    frames [T] int (strictly increasing), centers [T, 3] world-frame centres, headings [T] optional world headings
    (radians, the project's ``rotation_y`` convention of :func:`wamwarp.se3.heading_of`, forward = (cos θ, 0, −sin θ);
    NaN = unknown), confidence q ≥ 0 (loss weight), uncertainty [T, 3] optional ν.
    """

    frames: np.ndarray
    centers: np.ndarray
    headings: np.ndarray | None = None
    confidence: float = 1.0
    uncertainty: np.ndarray | None = None

    def __post_init__(self):
        self.frames = np.asarray(self.frames)
        self.centers = np.asarray(self.centers, dtype=np.float64)


def _check_track(track: ActorTrack, name: str) -> None:
    f, c = track.frames, track.centers
    if f.ndim != 1 or f.size == 0:
        raise ValueError(f"{name}: frames must be a non-empty 1-D array, got shape {list(f.shape)}")
    if not np.issubdtype(f.dtype, np.integer):
        if not np.all(np.isfinite(f)) or np.any(f != np.round(f)):
            raise ValueError(f"{name}: frames must be integers, got {f[:5]}...")
    if c.shape != (f.size, 3):
        raise ValueError(f"{name}: centers must have shape [{f.size}, 3], got {list(c.shape)}")
    if not np.all(np.isfinite(c)):
        raise ValueError(f"{name}: centers contain NaN or inf")
    if np.any(np.diff(f) <= 0):
        raise ValueError(f"{name}: frames must be strictly increasing")
    if track.headings is not None and np.asarray(track.headings).shape != (f.size,):
        raise ValueError(f"{name}: yaw/headings must have shape [{f.size}], got {list(np.asarray(track.headings).shape)}")
    if track.uncertainty is not None and np.asarray(track.uncertainty).shape != (f.size, 3):
        raise ValueError(f"{name}: uncertainty must have shape [{f.size}, 3]")
    if not (np.isfinite(track.confidence) and track.confidence >= 0):
        raise ValueError(f"{name}: confidence must be finite and ≥ 0, got {track.confidence!r}")


def _wrap(x):
    return (np.asarray(x) + math.pi) % (2 * math.pi) - math.pi


def track_headings(frames: np.ndarray, centers: np.ndarray, min_baseline: float,
                   max_lag: int) -> tuple[np.ndarray, np.ndarray]:
    """Tangent-derived world headings of a trajectory (causal: observation k uses k and earlier ones).

    frames [T] int, centers [T, 3] world (y down) → (psi [T] radians with Ry(psi)·x̂ along the motion, valid [T]
    bool). ψ_k = :func:`wamwarp.se3.heading_of` (the ``rotation_y`` convention) of the ground-plane (x, z)
    displacement c_k − c_j from the latest earlier
    observation j that lies at least ``min_baseline`` metres away, searched within ``max_lag`` frames; invalid when
    there is none (slow or static actors). The baseline keeps label jitter (a few cm) from dominating the tangent.
    """
    T = len(frames)
    psi = np.zeros(T)
    valid = np.zeros(T, dtype=bool)
    for k in range(1, T):
        psi[k], valid[k] = _tangent_heading(frames, centers, k, min_baseline, max_lag)
    return psi, valid


def _tangent_heading(frames, centers, k: int, min_baseline: float, max_lag: int) -> tuple[float, bool]:
    """Heading of observation k (see :func:`track_headings`): (psi, valid)."""
    j = k - 1
    while j >= 0 and frames[k] - frames[j] <= max_lag:
        dx, dz = centers[k, 0] - centers[j, 0], centers[k, 2] - centers[j, 2]
        if dx * dx + dz * dz >= min_baseline * min_baseline:
            return float(se3.heading_of((dx, 0.0, dz))), True
        j -= 1
    return 0.0, False


def _heading_at(track: ActorTrack, k: int, cfg: PolicyConfig) -> tuple[float, bool]:
    """World heading of observation k of a track: the caller's measured heading when given, else tangent-derived."""
    if track.headings is not None:
        v = float(np.asarray(track.headings, dtype=np.float64)[k])
        return (v, True) if math.isfinite(v) else (0.0, False)
    key = (cfg.heading_baseline, cfg.heading_max_lag)
    cache = track.__dict__.setdefault("_tangent_cache", {})  # a track is read by many samples: derive once
    if key not in cache:
        cache[key] = track_headings(track.frames, track.centers, *key)
    psi, valid = cache[key]
    return float(psi[k]), bool(valid[k])


def _rot_y(psi: float) -> np.ndarray:
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@dataclass
class SceneSample:
    """The policy's input for one scene at one time t (numpy; row 0 is the ego when ``has_ego``).

    tokens [A, H, 9], token_valid [A, H] bool (latest observation in the last slot), centers [A, 3] canonical-frame
    centre at each actor's latest observation (metres, for the kNN), prior [A, 6] per-step CV prior in the model
    frame (objects: canonical; ego: camera-t), has_prior [A] bool (False: one observation only → zero prior),
    is_ego [A] bool, canon_R [3, 3] world_from_canonical rotation, canon_origin [3] (world), actor_ids [A],
    latest_frame [A] int, speed [A] mean speed over the observed window (net displacement of the latest ≤ H
    observations ≤ t over their frame span, m/frame; 0 for one observation).
    """

    tokens: np.ndarray
    token_valid: np.ndarray
    centers: np.ndarray
    prior: np.ndarray
    has_prior: np.ndarray
    is_ego: np.ndarray
    canon_R: np.ndarray
    canon_origin: np.ndarray
    actor_ids: list = field(default_factory=list)
    latest_frame: np.ndarray | None = None
    speed: np.ndarray | None = None

    def moving(self) -> np.ndarray:
        """[A] bool: mean speed over the observed window ≥ MOVING_SPEED_MPS (0.5 m/s at 10 Hz)."""
        return self.speed * FRAME_RATE_HZ >= MOVING_SPEED_MPS


def _actor_tokens(frames, centers_can, uncertainty, t, cfg, yaw_rate_fn=None):
    """Tokens of the latest ≤ H observations with frame ≤ t.

    Returns (tokens [H, token_dim], valid [H], n_used, idx_last, speed m/frame). ``yaw_rate_fn(k)`` gives the yaw
    rate (rad/frame) of observation k for the "motion" features (0 when not known)."""
    H = cfg.history
    keep = np.nonzero(frames <= t)[0]
    tok = np.zeros((H, cfg.token_dim))
    valid = np.zeros(H, dtype=bool)
    if keep.size == 0:
        return tok, valid, 0, -1, 0.0
    sel = keep[-H:]
    n = sel.size
    c = centers_can[sel]
    # velocity per frame from the previous observation (also the one before the window, when there is one)
    vel = np.zeros((n, 3))
    for j, k in enumerate(sel):
        if k > 0:
            vel[j] = (centers_can[k] - centers_can[k - 1]) / float(frames[k] - frames[k - 1])
    tok[H - n:, 0:3] = c / cfg.position_scale
    tok[H - n:, 3:6] = vel / np.asarray(cfg.velocity_scale)
    if uncertainty is not None:
        tok[H - n:, 6:9] = np.nan_to_num(np.asarray(uncertainty, dtype=np.float64)[sel])
    if cfg.features in ("motion", "motion-fit"):
        tok[H - n:, 9:12] = (vel - vel[-1]) / cfg.accel_scale
        tok[H - n:, 12] = (t - frames[sel]) / float(H)
        if yaw_rate_fn is not None:
            tok[H - n:, 13] = [yaw_rate_fn(int(k)) / cfg.yaw_rate_scale for k in sel]
    if cfg.features == "motion-fit":
        off, dv, acc = quadratic_fit_features(frames[sel], c, vel[-1])
        tok[H - n:, 14:17] = off / cfg.accel_scale
        tok[H - n:, 17:20] = dv / cfg.accel_scale
        tok[H - n:, 20:23] = acc / cfg.accel_scale
    valid[H - n:] = True
    span = float(frames[sel[-1]] - frames[sel[0]])
    speed = float(np.linalg.norm(c[-1] - c[0]) / span) if span > 0 else 0.0
    return tok, valid, n, int(sel[-1]), speed


def quadratic_fit_features(frames: np.ndarray, centers: np.ndarray,
                           latest_velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares fit ĉ(τ) = p + v τ + a τ²/2 of a window of centres ("motion-fit" token features).

    frames [n] int (increasing), centers [n, 3] metres, latest_velocity [3] m/frame (the token velocity v_t of the
    latest observation). τ = frame − latest frame (≤ 0). Returns (offsets [n, 3] = c_n − ĉ(τ_n) in metres,
    dv [3] = v − v_t in m/frame, a [3] in m/frame²). Fewer than 3 distinct frames: a straight-line fit (a = 0);
    one observation: all zero (no fit, dv = 0). Why: a fixed quadratic extrapolation of the ego's last 8 centres
    is 0.78 / 0.71 / 0.67 × the CV error at h = 1 / 3 / 5 on the validation split, and CV doubles the jitter of
    the latest label that the offsets expose.
    """
    n = len(frames)
    offsets = np.zeros((n, 3))
    if n < 2:
        return offsets, np.zeros(3), np.zeros(3)
    tau = (np.asarray(frames, dtype=np.float64) - float(frames[-1]))
    degree = 2 if n >= 3 else 1
    design = np.stack([tau ** p / (2.0 if p == 2 else 1.0) for p in range(degree + 1)], 1)  # [n, degree + 1]
    coef, *_ = np.linalg.lstsq(design, centers, rcond=None)  # [degree + 1, 3]
    offsets = centers - design @ coef
    acc = coef[2] if degree == 2 else np.zeros(3)
    return offsets, coef[1] - np.asarray(latest_velocity, dtype=np.float64), acc


def _object_yaw_rate(track: "ActorTrack", k: int, cfg: PolicyConfig) -> float:
    """Yaw rate (rad/frame) of observation k of a track from its headings at k and k−1, clamped to
    ±max_yaw_rate; 0 when either heading is unknown (static actors)."""
    if k <= 0:
        return 0.0
    (p1, ok1), (p0, ok0) = _heading_at(track, k, cfg), _heading_at(track, k - 1, cfg)
    if not (ok1 and ok0):
        return 0.0
    rate = float(_wrap(p1 - p0)) / float(track.frames[k] - track.frames[k - 1])
    return float(np.clip(rate, -cfg.max_yaw_rate, cfg.max_yaw_rate))


def build_scene_sample(
    tracks: Mapping[object, ActorTrack],
    ego_poses: np.ndarray,
    t: int,
    cfg: PolicyConfig,
    *,
    ego_frames: np.ndarray | None = None,
) -> SceneSample:
    """Policy input for one scene at frame t from world-frame tracks and camera poses.

    tracks: {actor_id: ActorTrack}; only observations with frame ≤ t are read. ego_poses [N, 4, 4] world_from_cam
    at ``ego_frames`` (default 0..N−1); the ego row uses the camera centres of the latest ≤ 8 frames ≤ t and, as its
    CV prior, the last relative camera motion inv(P_prev)·P_t. Requires a pose at frame t.
    """
    ego_poses = np.asarray(ego_poses, dtype=np.float64)
    if ego_poses.ndim != 3 or ego_poses.shape[1:] != (4, 4):
        raise ValueError(f"ego_poses: expected shape [N, 4, 4], got {list(ego_poses.shape)}")
    if not np.all(np.isfinite(ego_poses)):
        raise ValueError("ego_poses: contain NaN or inf")
    ego_frames = np.arange(len(ego_poses)) if ego_frames is None else np.asarray(ego_frames)
    if ego_frames.shape != (len(ego_poses),) or np.any(np.diff(ego_frames) <= 0):
        raise ValueError("ego_frames: must be strictly increasing, one per ego pose")
    hits = np.nonzero(ego_frames == t)[0]
    if hits.size == 0:
        raise ValueError(f"ego_poses: no camera pose at the current frame t={t}")
    P_t = ego_poses[hits[0]]
    fwd = P_t[:3, 2]
    canon_R = _rot_y(math.atan2(fwd[0], fwd[2]))
    origin = P_t[:3, 3].copy()

    def to_canon(p):
        return (p - origin) @ canon_R  # R^T (p − o), row vectors

    def ego_yaw_rate(k):  # camera yaw rate of ego observation k (rad/frame), from inv(P_{k−1}) P_k
        if k <= 0:
            return 0.0
        M = se3.invert_transform(ego_poses[k - 1]) @ ego_poses[k]
        return float(se3.matrix_to_action(M)[5]) / float(ego_frames[k] - ego_frames[k - 1])

    rows_tok, rows_valid, rows_c, rows_prior, rows_hp, rows_ego, ids, latest = [], [], [], [], [], [], [], []
    speeds = []
    # --- ego
    e_can = to_canon(ego_poses[:, :3, 3])
    tok, valid, n, last, speed = _actor_tokens(ego_frames, e_can, None, t, cfg, ego_yaw_rate)
    speeds.append(speed)
    prior = np.zeros(6)
    if last > 0:
        M = se3.invert_transform(ego_poses[last - 1]) @ ego_poses[last]
        prior = se3.matrix_to_action(M) / float(ego_frames[last] - ego_frames[last - 1])
    rows_tok.append(tok), rows_valid.append(valid), rows_c.append(e_can[last]), rows_prior.append(prior)
    rows_hp.append(last > 0), rows_ego.append(True), ids.append(EGO_ID), latest.append(int(ego_frames[last]))
    # --- objects
    for aid, tr in tracks.items():
        c_can = to_canon(tr.centers)
        tok, valid, n, last, speed = _actor_tokens(tr.frames, c_can, tr.uncertainty, t, cfg,
                                                   lambda k, tr=tr: _object_yaw_rate(tr, k, cfg))
        if n == 0:
            continue
        speeds.append(speed)
        prior = np.zeros(6)
        if last > 0:
            gap = float(tr.frames[last] - tr.frames[last - 1])
            prior[:3] = (c_can[last] - c_can[last - 1]) / gap
            prior[5] = _object_yaw_rate(tr, last, cfg)
        rows_tok.append(tok), rows_valid.append(valid), rows_c.append(c_can[last]), rows_prior.append(prior)
        rows_hp.append(last > 0), rows_ego.append(False), ids.append(aid), latest.append(int(tr.frames[last]))
    return SceneSample(
        tokens=np.stack(rows_tok).astype(np.float32),
        token_valid=np.stack(rows_valid),
        centers=np.stack(rows_c).astype(np.float32),
        prior=np.stack(rows_prior).astype(np.float32),
        has_prior=np.array(rows_hp),
        is_ego=np.array(rows_ego),
        canon_R=canon_R,
        canon_origin=origin,
        actor_ids=ids,
        latest_frame=np.array(latest),
        speed=np.array(speeds),
    )


def teacher_targets(
    sample: SceneSample,
    tracks: Mapping[object, ActorTrack],
    ego_poses: np.ndarray,
    t: int,
    horizons: Sequence[int],
    cfg: PolicyConfig,
) -> dict[str, np.ndarray]:
    """Teacher target-horizon actions of every row of ``sample`` (ego poses indexed by frame 0..N−1).

    Objects: translation = centre displacement c_{t+h} − c_t (canonical frame), yaw = tangent-derived heading change
    ψ_{t+h} − ψ_t (masked when either heading is invalid), roll = pitch = 0 (supervised). Ego: matrix_to_action of
    inv(P_t)·P_{t+h}. Rows supervised only when observed at t and at t+h.

    Returns per horizon index k: ``action [K, A, 6]`` (cumulative, model frame), ``per_step [K, A, 6]`` = Φ_h⁻¹(action),
    ``dim_mask [K, A, 6]`` χ, ``supervised [K, A]`` bool.
    """
    A, K = len(sample.actor_ids), len(horizons)
    action = np.zeros((K, A, 6))
    mask = np.zeros((K, A, 6))
    sup = np.zeros((K, A), dtype=bool)
    hs = np.ones((K, A))
    N = len(ego_poses)
    for i, aid in enumerate(sample.actor_ids):
        for k, h in enumerate(horizons):
            hs[k, i] = h
            if sample.is_ego[i]:
                if t + h < N:
                    M = se3.invert_transform(ego_poses[t]) @ ego_poses[t + h]
                    action[k, i] = se3.matrix_to_action(M)
                    mask[k, i] = 1.0
                    sup[k, i] = True
                continue
            tr = tracks[aid]
            at = np.nonzero(tr.frames == t)[0]
            ah = np.nonzero(tr.frames == t + h)[0]
            if at.size == 0 or ah.size == 0:
                continue
            a, b = at[0], ah[0]
            action[k, i, :3] = (tr.centers[b] - tr.centers[a]) @ sample.canon_R
            mask[k, i, :5] = 1.0
            (pa, oka), (pb, okb) = _heading_at(tr, a, cfg), _heading_at(tr, b, cfg)
            if oka and okb:
                action[k, i, 5] = float(_wrap(pb - pa))
                mask[k, i, 5] = 1.0
            sup[k, i] = True
    per_step = se3.horizon_unmap(action, hs)
    return {"action": action, "per_step": per_step, "dim_mask": mask * sup[..., None], "supervised": sup}


def collate_samples(samples: Sequence[SceneSample], horizons: Sequence[float]) -> dict[str, torch.Tensor]:
    """Pad a list of scene samples into one batch (B samples, A = max actors).

    Returns float32 tensors tokens [B, A, H, token_dim], token_valid [B, A, H] bool, centers [B, A, 3], prior [B, A, 6],
    actor_valid [B, A] bool, has_prior [B, A] bool, is_ego [B, A] bool, horizon [B].
    """
    B = len(samples)
    A = max(len(s.actor_ids) for s in samples)
    H, Z = samples[0].tokens.shape[1:]
    out = {
        "tokens": torch.zeros(B, A, H, Z),
        "token_valid": torch.zeros(B, A, H, dtype=torch.bool),
        "centers": torch.zeros(B, A, 3),
        "prior": torch.zeros(B, A, 6),
        "actor_valid": torch.zeros(B, A, dtype=torch.bool),
        "has_prior": torch.zeros(B, A, dtype=torch.bool),
        "is_ego": torch.zeros(B, A, dtype=torch.bool),
        "horizon": torch.as_tensor(np.asarray(horizons, dtype=np.float32)),
    }
    for b, s in enumerate(samples):
        n = len(s.actor_ids)
        out["tokens"][b, :n] = torch.from_numpy(s.tokens)
        out["token_valid"][b, :n] = torch.from_numpy(s.token_valid)
        out["centers"][b, :n] = torch.from_numpy(s.centers)
        out["prior"][b, :n] = torch.from_numpy(s.prior)
        out["actor_valid"][b, :n] = True
        out["has_prior"][b, :n] = torch.from_numpy(s.has_prior)
        out["is_ego"][b, :n] = torch.from_numpy(s.is_ego)
    return out


def canonical_to_world_actions(actions: np.ndarray, canon_R: np.ndarray) -> np.ndarray:
    """Object actions from the canonical frame to world: t ↦ R t, R(a) ↦ R·R(a)·Rᵀ. actions [..., 6], canon_R [3, 3]."""
    M = se3.action_to_matrix(np.asarray(actions, dtype=np.float64))
    C = np.eye(4)
    C[:3, :3] = canon_R
    return se3.matrix_to_action(C @ M @ se3.invert_transform(C))


# ============================================================================================ loss
def policy_loss(
    u_hat: torch.Tensor,
    u_target: torch.Tensor,
    dim_mask: torch.Tensor,
    confidence: torch.Tensor,
    supervised: torch.Tensor,
    eps: float = _EPS,
) -> torch.Tensor:
    """Normalised residual Charbonnier loss (paper Eq. policy-loss-exact).

    u_hat [B, A, 6] raw head output û; u_target [B, A, 6] teacher residual u = (Φ_h⁻¹(a) − a_CV) ⊘ σ;
    dim_mask [B, A, 6] χ; confidence [B, A] q ≥ 0; supervised [B, A] bool.
    ℓ_o = sqrt(Σ_d χ_od (tanh û_od − u_od)² + ε²); per sample Σ q_o ℓ_o / Σ q_o over supervised actors; mean over
    samples with positive total weight. Returns a scalar (0 when nothing is supervised).
    """
    diff = (torch.tanh(u_hat) - u_target) * dim_mask
    per_actor = torch.sqrt((diff * diff).sum(-1) + eps * eps)  # [B, A]
    w = confidence * supervised.to(confidence.dtype)
    wsum = w.sum(-1)  # [B]
    active = wsum > 0
    if not bool(active.any()):
        return u_hat.sum() * 0.0
    per_sample = (w * per_actor).sum(-1)[active] / wsum[active]
    return per_sample.mean()


def residual_targets(per_step: torch.Tensor, prior: torch.Tensor, sigma: Sequence[float]) -> torch.Tensor:
    """u = (Φ_h⁻¹(a) − a_CV) ⊘ σ with the angle differences wrapped to (−π, π]. Shapes [..., 6]."""
    d = per_step - prior
    d = torch.cat([d[..., :3], torch.remainder(d[..., 3:] + math.pi, 2 * math.pi) - math.pi], -1)
    return d / torch.as_tensor(sigma, dtype=d.dtype)


# ============================================================================================ network
class SwiGLU(nn.Module):
    """W2 (SiLU(W1 x) ⊙ W3 x)."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.w1 = nn.Linear(dim, hidden, bias=False)
        self.w3 = nn.Linear(dim, hidden, bias=False)
        self.w2 = nn.Linear(hidden, dim, bias=False)

    def forward(self, x):
        return self.w2(F.silu(self.w1(x)) * self.w3(x))


class TemporalBlock(nn.Module):
    """Pre-norm masked self-attention + SwiGLU over one actor's token sequence. x [N, L, D], allowed [N, L, L]."""

    def __init__(self, dim: int, heads: int, hidden: int):
        super().__init__()
        self.heads = heads
        self.norm1 = RMSNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim, bias=False)
        self.proj = nn.Linear(dim, dim, bias=False)
        self.norm2 = RMSNorm(dim)
        self.ffn = SwiGLU(dim, hidden)

    def forward(self, x, allowed):
        N, L, D = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(N, L, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        att = F.scaled_dot_product_attention(q, k, v, attn_mask=allowed[:, None])
        x = x + self.proj(att.transpose(1, 2).reshape(N, L, D))
        return x + self.ffn(self.norm2(x))


class KnnInteraction(nn.Module):
    """3D kNN attention among the actors of each scene (k nearest other actors by centre distance).

    x [B, A, D] memory features, centers [B, A, 3] metres, valid [B, A] → x + Δx (equivariant to actor order).
    Keys/values carry the neighbour's feature plus a projection of the relative position (c_j − c_i) / scale.
    """

    def __init__(self, dim: int, heads: int, hidden: int, k: int, position_scale: float):
        super().__init__()
        self.k, self.heads, self.scale = k, heads, position_scale
        self.norm = RMSNorm(dim)
        self.q = nn.Linear(dim, dim, bias=False)
        self.kv = nn.Linear(dim, 2 * dim, bias=False)
        self.rel = nn.Linear(3, 2 * dim, bias=False)
        self.proj = nn.Linear(dim, dim, bias=False)
        self.norm2 = RMSNorm(dim)
        self.ffn = SwiGLU(dim, hidden)

    def neighbours(self, centers, valid):
        """Indices [B, A, k'] of the k' = min(k, A−1) nearest other valid actors and their validity mask."""
        B, A, _ = centers.shape
        kk = min(self.k, A - 1)
        if kk <= 0:
            return None, None
        d = torch.cdist(centers, centers)
        bad = ~valid[:, None, :] | torch.eye(A, dtype=torch.bool, device=centers.device)[None]
        d = d.masked_fill(bad, float("inf"))
        dist, idx = torch.topk(d, kk, dim=-1, largest=False)
        return idx, torch.isfinite(dist) & valid[:, :, None]

    def forward(self, x, centers, valid):
        B, A, D = x.shape
        idx, nb_ok = self.neighbours(centers, valid)
        if idx is None:
            return x + self.ffn(self.norm2(x))
        kk = idx.shape[-1]
        hN = self.norm(x)
        gather = lambda t: torch.gather(t[:, None].expand(B, A, A, t.shape[-1]), 2,  # noqa: E731
                                        idx[..., None].expand(B, A, kk, t.shape[-1]))
        rel = (gather(centers) - centers[:, :, None]) / self.scale  # [B, A, k, 3]
        kv = gather(self.kv(hN)) + self.rel(rel)  # [B, A, k, 2D]
        key, val = kv.split(D, -1)
        hd = D // self.heads
        q = self.q(hN).view(B, A, self.heads, hd)
        key = key.view(B, A, kk, self.heads, hd)
        val = val.view(B, A, kk, self.heads, hd)
        logits = torch.einsum("bahd,bakhd->bahk", q, key) / math.sqrt(hd)
        logits = logits.masked_fill(~nb_ok[:, :, None, :], float("-inf"))
        any_nb = nb_ok.any(-1)  # [B, A]
        attn = torch.softmax(logits.masked_fill(~any_nb[:, :, None, None], 0.0), -1)
        out = torch.einsum("bahk,bakhd->bahd", attn, val).reshape(B, A, D)
        out = out * any_nb[..., None].to(out.dtype)  # no neighbour: no message
        x = x + self.proj(out)
        return x + self.ffn(self.norm2(x))


class PolicyModel(nn.Module):
    """π(s_t, h): per-actor target-horizon actions from centre histories (see the module docstring)."""

    def __init__(self, config: PolicyConfig | None = None):
        super().__init__()
        cfg = config or PolicyConfig()
        self.config = cfg
        D = cfg.width
        self.token_proj = nn.Linear(cfg.token_dim, D)
        self.horizon_proj = nn.Linear(1, D)
        self.memory = nn.Parameter(torch.randn(D) * 0.02)
        self.blocks = nn.ModuleList(TemporalBlock(D, cfg.heads, cfg.ffn_hidden) for _ in range(cfg.blocks))
        self.interaction = KnnInteraction(D, cfg.heads, cfg.ffn_hidden, cfg.knn, cfg.position_scale)
        self.out_norm = RMSNorm(D)
        self.head = nn.Sequential(nn.Linear(D, D), nn.SiLU(), nn.Linear(D, 6))
        nn.init.zeros_(self.head[-1].weight)  # zero residual: the untrained policy is the CV prior exactly
        nn.init.zeros_(self.head[-1].bias)
        self.register_buffer("sigma", torch.tensor(cfg.sigma, dtype=torch.float32), persistent=False)

    # ------------------------------------------------------------------ core
    @staticmethod
    def attention_mask(token_valid: torch.Tensor) -> torch.Tensor:
        """Allowed-attention mask [N, H+1, H+1] for history slots [N, H] + the memory token last.

        Query i may see key j iff j ≤ i (causal, so history never sees m, which is last) and j is a valid
        observation (or j = i, so padded rows stay finite). The memory row sees every valid observation and itself.
        """
        N, H = token_valid.shape
        L = H + 1
        valid = torch.cat([token_valid, torch.ones(N, 1, dtype=torch.bool, device=token_valid.device)], 1)
        causal = torch.ones(L, L, dtype=torch.bool, device=token_valid.device).tril()
        eye = torch.eye(L, dtype=torch.bool, device=token_valid.device)
        return (causal[None] & valid[:, None, :]) | eye[None]

    def residual(self, tokens, token_valid, centers, actor_valid, horizon) -> torch.Tensor:
        """Raw head output û [B, A, 6]. tokens [B, A, H, 9], token_valid [B, A, H], centers [B, A, 3],
        actor_valid [B, A], horizon [B] frames."""
        B, A, H, _ = tokens.shape
        D = self.config.width
        hemb = self.horizon_proj((horizon.to(tokens.dtype) / self.config.horizon_scale)[:, None])  # [B, D]
        x = self.token_proj(tokens) + hemb[:, None, None]
        m = (self.memory + hemb)[:, None, None].expand(B, A, 1, D)
        x = torch.cat([x, m], 2).reshape(B * A, H + 1, D)
        allowed = self.attention_mask(token_valid.reshape(B * A, H))
        for blk in self.blocks:
            x = blk(x, allowed)
        mem = x[:, -1].reshape(B, A, D)
        mem = self.interaction(mem, centers, actor_valid)
        return self.head(self.out_norm(mem))

    def forward(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Batch from :func:`collate_samples` → ``u_hat`` [B, A, 6], ``per_step`` = a_CV + σ tanh û, ``action`` =
        Φ_h(per_step) [B, A, 6] in the model frame (objects canonical, ego camera-t). Actors without a prior
        (single observation) get the CV fallback: zero residual, zero prior."""
        u_hat = self.residual(batch["tokens"], batch["token_valid"], batch["centers"], batch["actor_valid"],
                              batch["horizon"])
        gate = batch["has_prior"].to(u_hat.dtype)[..., None]
        per_step = batch["prior"] + self.sigma * torch.tanh(u_hat) * gate
        h = batch["horizon"].to(per_step.dtype)[:, None].expand(per_step.shape[:-1])
        return {"u_hat": u_hat, "per_step": per_step, "action": se3.horizon_map(per_step, h)}

    # ------------------------------------------------------------------ inference API
    @torch.no_grad()
    def predict_actions(
        self,
        trajectories: Mapping[object, tuple],
        ego_poses: np.ndarray,
        h: int,
        *,
        ego_frames: np.ndarray | None = None,
    ) -> dict[object, np.ndarray]:
        """One target-horizon action per actor for horizon ``h`` (integer frames ≥ 1), in one evaluation.

        trajectories: {actor_id: (frames [T] int, centers [T, 3] world metres, yaw [T] world headings in the
        ``rotation_y`` convention of :func:`wamwarp.se3.heading_of` (NaN = unknown) or None, confidence)};
        ego_poses [N, 4, 4] world_from_cam at ``ego_frames`` (default 0..N−1); the current time t is
        the last ego frame. Returns {actor_id: float64 action [6]} — objects in the world frame about their centre,
        ``EGO_ID`` ("ego") as inv(P_t)·P_{t+h} in camera-t coordinates (module docstring). Fallbacks: an actor with
        a single observation ≤ t gets the CV prior with zero velocity (the zero action); an actor last seen before t
        is predicted from its latest observation over the horizon h + (t − t_last) with its CV prior.
        """
        if isinstance(h, bool) or not float(h).is_integer() or int(h) < 1:
            raise ValueError(f"h: the horizon must be an integer number of frames ≥ 1, got {h!r}")
        h = int(h)
        if EGO_ID in trajectories:
            raise ValueError(f"trajectories: actor id {EGO_ID!r} is reserved for the ego camera")
        ego_poses = np.asarray(ego_poses, dtype=np.float64)
        if ego_poses.ndim != 3 or ego_poses.shape[1:] != (4, 4) or len(ego_poses) == 0:
            raise ValueError(f"ego_poses: expected shape [N, 4, 4] with N ≥ 1, got {list(ego_poses.shape)}")
        frames_e = np.arange(len(ego_poses)) if ego_frames is None else np.asarray(ego_frames)
        t = int(frames_e[-1])
        tracks = {}
        for aid, tup in trajectories.items():
            if not isinstance(tup, (tuple, list)) or len(tup) != 4:
                raise ValueError(f"trajectories[{aid!r}]: expected (frames, centers, yaw or None, confidence)")
            frames, centers, yaw, conf = tup
            tr = ActorTrack(frames=np.asarray(frames), centers=np.asarray(centers, dtype=np.float64),
                            headings=None if yaw is None else np.asarray(yaw, dtype=np.float64),
                            confidence=float(conf))
            _check_track(tr, f"trajectories[{aid!r}]")
            tracks[aid] = tr
        sample = build_scene_sample(tracks, ego_poses, t, self.config, ego_frames=frames_e)
        # per-actor horizon: actors last seen before t are carried over the extra frames
        horizons = [float(h + t - lf) for lf in sample.latest_frame]
        stale = [i for i, hh in enumerate(horizons) if hh != h]
        batch = collate_samples([sample], [h])
        out = self.forward(batch)
        actions = out["action"][0].double().numpy()
        for i in stale:  # CV over the longer horizon for actors not observed at t
            actions[i] = se3.horizon_map(sample.prior[i].astype(np.float64), horizons[i])
        result = {}
        for i, aid in enumerate(sample.actor_ids):
            a = actions[i]
            result[aid] = a if sample.is_ego[i] else canonical_to_world_actions(a, sample.canon_R)
        return result

    # ------------------------------------------------------------------ checkpoints
    def save(self, path, *, extra: Mapping | None = None) -> tuple[Path, Path]:
        """Write ``path`` (.safetensors) and its JSON sibling atomically. Returns both paths."""
        from safetensors.torch import save as safetensors_bytes

        path = Path(path)
        tensors = {k: v.detach().contiguous().cpu() for k, v in self.state_dict().items()}
        meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "config": self.config.to_dict(),
                **(dict(extra) if extra else {})}
        atomic_write_bytes(path, safetensors_bytes(tensors, metadata={"format": FORMAT_NAME}))
        jpath = path.with_suffix(".json")
        atomic_write_text(jpath, json.dumps(meta, indent=2, sort_keys=True) + "\n")
        return path, jpath

    @classmethod
    def load(cls, path) -> "PolicyModel":
        """Load a checkpoint written by :meth:`save` (``X.safetensors`` + ``X.json``, or a folder holding
        ``policy.safetensors``). No code is executed; a config or tensor of another shape raises ValueError."""
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        path = Path(path)
        if path.is_dir():
            path = path / "policy.safetensors"
        if not path.is_file():
            raise FileNotFoundError(f"policy checkpoint: file not found: {path}")
        jpath = path.with_suffix(".json")
        if not jpath.is_file():
            raise FileNotFoundError(f"policy checkpoint: config file not found: {jpath}")
        try:
            meta = json.loads(jpath.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{jpath}: not a valid JSON policy config ({exc})") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
            raise ValueError(f"{jpath}: not a wamwarp policy config (format {meta.get('format') if isinstance(meta, dict) else None!r})")
        if meta.get("version") != FORMAT_VERSION:
            raise ValueError(f"{jpath}: policy format version {meta.get('version')!r}, this wamwarp reads {FORMAT_VERSION}")
        cfg = PolicyConfig.from_dict(meta.get("config", {}), source=str(jpath))
        try:
            tensors = load_file(str(path))
        except (SafetensorError, OSError, ValueError) as exc:
            raise ValueError(f"{path}: not a readable safetensors file ({exc})") from None
        model = cls(cfg)
        expected = model.state_dict()
        missing = sorted(set(expected) - set(tensors))
        unexpected = sorted(set(tensors) - set(expected))
        if missing or unexpected:
            raise ValueError(f"{path}: tensors do not match the policy config in {jpath.name} "
                             f"(missing {missing[:4]}, unexpected {unexpected[:4]})")
        for k, v in expected.items():
            if tuple(tensors[k].shape) != tuple(v.shape):
                raise ValueError(f"{path}: tensor {k!r} has shape {list(tensors[k].shape)}, the config in "
                                 f"{jpath.name} needs {list(v.shape)}")
            if not bool(torch.isfinite(tensors[k]).all()):
                raise ValueError(f"{path}: tensor {k!r} contains NaN or inf")
        model.load_state_dict({k: tensors[k].to(v.dtype) for k, v in expected.items()})
        model.eval()
        model.meta = meta
        return model

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.parameters())




def state_policy(model: PolicyModel):
    """Adapt a :class:`PolicyModel` to the engine's ``policy(state, h) -> {actor: action}`` (``Engine.predict``).

    Headings are left to the policy (``yaw=None``): it derives them from the trajectory tangent, as it was
    trained. ``Trajectory.headings`` share the policy's convention (``rotation_y``, :func:`wamwarp.se3.heading_of`),
    so a caller may pass them, but box headings of standing cars would feed it yaw-rate noise it never saw.
    """

    def policy(state, h):
        trajs = {oid: (tr.frames, tr.centers, None, float(np.mean(tr.confidence)))
                 for oid, tr in state.trajectories.items()}
        return model.predict_actions(trajs, state.ego.world_from_cam, int(round(h)), ego_frames=state.ego.frames)

    return policy


def load_default_policy() -> PolicyModel:
    """The trained checkpoint shipped with wamwarp (``wamwarp/assets/policy/policy.safetensors``)."""
    if not DEFAULT_POLICY_PATH.is_file():
        raise FileNotFoundError(f"default policy checkpoint not found: {DEFAULT_POLICY_PATH} "
                                "(train one with `wamwarp train-policy`, see docs/policy.md)")
    return PolicyModel.load(DEFAULT_POLICY_PATH)
