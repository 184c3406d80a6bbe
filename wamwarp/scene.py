"""The abstract scene state s_t: Gaussians with object associations, actor trajectories, frame and camera.

Frames and units: world = the camera frame of the sequence's first frame (OpenCV axes, y down, metres);
time = integer frame index (KITTI: 10 Hz); camera poses are ``world_from_cam`` 4×4.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Mapping

import numpy as np

from .camera import Camera
from .gaussians import STATIC_ID, GaussianState

__all__ = ["EGO", "ObjectInfo", "Trajectory", "EgoTrajectory", "SceneState"]

EGO = "ego"
"""Actor id of the ego vehicle (its trajectory is the camera trajectory)."""


@dataclass(frozen=True)
class ObjectInfo:
    """One dynamic object of the state.

    ``splat_start``/``splat_count`` address its contiguous block in ``SceneState.dynamic`` (whose
    ``object_id`` equals ``id`` there). ``category`` is a KITTI class name ("Car", "Van", "Truck", "Cyclist",
    "Pedestrian", ...); ``confidence`` ∈ [0, 1] weights it in losses.
    """

    id: int
    category: str
    confidence: float = 1.0
    splat_start: int = 0
    splat_count: int = 0


@dataclass(frozen=True)
class Trajectory:
    """World-frame centre trajectory of one object up to the current frame.

    Args:
        frames: ``[T]`` int frame indices, strictly increasing.
        centers: ``[T, 3]`` object centres (metres, world frame).
        headings: ``[T]`` orientation about the vertical (rad) in KITTI's ``rotation_y`` convention: the object's
            forward axis is ``Ry(θ)·x̂ = (cos θ, 0, −sin θ)`` in the world (y down); ``None`` if unknown. An
            action's yaw adds to it (``Ry(yaw)·Ry(θ) = Ry(θ + yaw)``).
        confidence: ``[T]`` per-observation confidence in [0, 1] (defaults to ones).
    """

    frames: np.ndarray
    centers: np.ndarray
    headings: np.ndarray | None = None
    confidence: np.ndarray | None = None

    def __post_init__(self):
        f = np.asarray(self.frames, dtype=np.int64).reshape(-1)
        c = np.asarray(self.centers, dtype=np.float64)
        if c.shape != (f.shape[0], 3):
            raise ValueError(f"centers: expected shape [{f.shape[0]}, 3] to match frames, got {list(c.shape)}")
        if f.shape[0] == 0:
            raise ValueError("frames: a trajectory needs at least one observation")
        if (np.diff(f) <= 0).any():
            raise ValueError("frames: must be strictly increasing")
        if not np.isfinite(c).all():
            raise ValueError("centers: contains NaN or inf")
        h = None if self.headings is None else np.asarray(self.headings, dtype=np.float64).reshape(-1)
        if h is not None and h.shape != f.shape:
            raise ValueError(f"headings: expected shape [{f.shape[0]}], got {list(h.shape)}")
        q = np.ones(f.shape[0]) if self.confidence is None else np.asarray(self.confidence, np.float64).reshape(-1)
        if q.shape != f.shape:
            raise ValueError(f"confidence: expected shape [{f.shape[0]}], got {list(q.shape)}")
        object.__setattr__(self, "frames", f)
        object.__setattr__(self, "centers", c)
        object.__setattr__(self, "headings", h)
        object.__setattr__(self, "confidence", q)

    @property
    def last_center(self) -> np.ndarray:
        return self.centers[-1].copy()

    def extended(self, frame: int | float, center: np.ndarray, heading: float | None = None,
                 confidence: float = 1.0) -> "Trajectory":
        """A new trajectory with one more observation appended."""
        heads = None
        if self.headings is not None:
            heads = np.append(self.headings, np.nan if heading is None else heading)
        return Trajectory(np.append(self.frames, int(round(frame))), np.vstack([self.centers, center]), heads,
                          np.append(self.confidence, confidence))


@dataclass(frozen=True)
class EgoTrajectory:
    """Camera trajectory: ``frames [T]`` and ``world_from_cam [T, 4, 4]``."""

    frames: np.ndarray
    world_from_cam: np.ndarray

    def __post_init__(self):
        f = np.asarray(self.frames, dtype=np.int64).reshape(-1)
        p = np.asarray(self.world_from_cam, dtype=np.float64)
        if p.shape != (f.shape[0], 4, 4):
            raise ValueError(f"world_from_cam: expected shape [{f.shape[0]}, 4, 4], got {list(p.shape)}")
        if f.shape[0] == 0:
            raise ValueError("frames: the ego trajectory needs at least one pose")
        if (np.diff(f) <= 0).any():
            raise ValueError("frames: must be strictly increasing")
        if not np.isfinite(p).all():
            raise ValueError("world_from_cam: contains NaN or inf")
        object.__setattr__(self, "frames", f)
        object.__setattr__(self, "world_from_cam", p)

    @property
    def centers(self) -> np.ndarray:
        """Camera centres ``[T, 3]`` (the ego's centre trajectory for the policy)."""
        return self.world_from_cam[:, :3, 3].copy()

    def extended(self, frame, pose: np.ndarray) -> "EgoTrajectory":
        return EgoTrajectory(np.append(self.frames, int(round(frame))), np.concatenate([self.world_from_cam, pose[None]]))


@dataclass(frozen=True)
class SceneState:
    """The paper's s_t.

    Attributes:
        static: the static background bank (reused unchanged across steps; ``object_id == -1``).
        dynamic: the object splats as a snapshot at ``frame`` (world frame), grouped by object in the order of
            ``objects``.
        objects: the dynamic objects O_t, with their splat blocks.
        trajectories: object id → centre trajectory up to ``frame``.
        ego: the camera trajectory up to ``frame`` (its last pose is the current camera).
        frame: the current frame t.
        camera: intrinsics and image size (its pose is the current ego pose).
    """

    static: GaussianState
    dynamic: GaussianState
    objects: tuple[ObjectInfo, ...]
    trajectories: Mapping[int, Trajectory]
    ego: EgoTrajectory
    frame: float
    camera: Camera
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "objects", tuple(self.objects))
        object.__setattr__(self, "trajectories", dict(self.trajectories))
        self.validate()

    # ------------------------------------------------------------------ checks
    def validate(self) -> None:
        """Raise ``ValueError`` if objects, splat blocks and trajectories disagree."""
        if self.static.count and (self.static.object_id.numpy() != STATIC_ID).any():
            raise ValueError("static: the static bank must have object_id == -1 everywhere")
        ids = [o.id for o in self.objects]
        if len(set(ids)) != len(ids):
            raise ValueError(f"objects: duplicate object ids {sorted(i for i in ids if ids.count(i) > 1)}")
        if EGO in ids:
            raise ValueError(f"objects: {EGO!r} is reserved for the ego actor")
        n = self.dynamic.count
        obj_ids = self.dynamic.object_id.numpy()
        covered = 0
        for o in self.objects:
            if o.splat_start < 0 or o.splat_count < 0 or o.splat_start + o.splat_count > n:
                raise ValueError(f"objects: splat block of object {o.id} [{o.splat_start}, +{o.splat_count}) "
                                 f"is outside the {n} dynamic splats")
            block = obj_ids[o.splat_start:o.splat_start + o.splat_count]
            if (block != o.id).any():
                raise ValueError(f"objects: splats of object {o.id} carry other object ids in dynamic.object_id")
            covered += o.splat_count
        if covered != n:
            raise ValueError(f"dynamic: {n} splats but the objects' blocks cover {covered}")
        for oid in self.trajectories:
            if oid not in ids:
                raise ValueError(f"trajectories: object {oid} is not among the state's objects")
        if self.ego.frames[-1] != int(round(self.frame)):
            raise ValueError(f"ego: last pose is at frame {self.ego.frames[-1]}, state is at frame {self.frame}")

    # ------------------------------------------------------------------ accessors
    @property
    def actor_ids(self) -> list:
        """Policy actors A_t = O_t ∪ {ego}: object ids then :data:`EGO`."""
        return [o.id for o in self.objects] + [EGO]

    def object(self, oid: int) -> ObjectInfo:
        for o in self.objects:
            if o.id == oid:
                return o
        raise KeyError(f"object {oid} is not in the state (objects: {[o.id for o in self.objects]})")

    @property
    def world_from_cam(self) -> np.ndarray:
        """Current ego camera pose ``[4, 4]``."""
        return self.ego.world_from_cam[-1].copy()

    def camera_at(self, world_from_cam: np.ndarray | None = None) -> Camera:
        """The state's camera at its current pose, or at another pose."""
        return self.camera.with_pose(self.world_from_cam if world_from_cam is None else world_from_cam)

    def object_center(self, oid: int) -> np.ndarray:
        """Current centre of an object: its trajectory's last centre, else the mean of its splats."""
        traj = self.trajectories.get(oid)
        if traj is not None:
            return traj.last_center
        o = self.object(oid)
        if o.splat_count == 0:
            raise ValueError(f"object {oid}: no trajectory and no splats, its centre is undefined")
        return self.dynamic.means.numpy()[o.splat_start:o.splat_start + o.splat_count].astype(np.float64).mean(0)

    def splat_object_index(self) -> np.ndarray:
        """``[N_dynamic]`` int32: index into ``objects`` of each dynamic splat."""
        idx = np.empty(self.dynamic.count, np.int32)
        for k, o in enumerate(self.objects):
            idx[o.splat_start:o.splat_start + o.splat_count] = k
        return idx

    def gaussians(self) -> GaussianState:
        """Static bank and object splats as one GaussianState (for rendering)."""
        if self.dynamic.count == 0:
            return self.static
        if self.static.count == 0:
            return self.dynamic
        return GaussianState.concat([self.static, self.dynamic])

    def evolve(self, **changes) -> "SceneState":
        """A new state with some fields replaced (the others shared, never copied)."""
        return replace(self, **changes)

    def __repr__(self) -> str:
        return (f"SceneState(frame={self.frame}, static={self.static.count}, dynamic={self.dynamic.count}, "
                f"objects={[o.id for o in self.objects]})")
