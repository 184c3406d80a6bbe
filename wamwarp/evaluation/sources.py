"""State sources: where the scene state at frame t comes from, behind one small seam.

The evaluation never knows how s_t was built. A source streams a sequence: frames arrive one at a time through
:meth:`StateSource.observe`, and :meth:`StateSource.state` returns s_t from what has been observed so far.
Besides the state, a source provides what scoring needs at a target frame: the image, the given camera pose,
the mask of moving objects and their centres (for dyn-PSNR / dyn-LPIPS and the object position error), and the
depth of an observed frame (for the ``last-frame`` underlay).

Sources here:

* :class:`GroundTruthLiftSource` — a sequence with exact depth, instance ids and poses (the synthetic Newton
  generator, or a folder written by ``wamwarp synth``), lifted by :func:`wamwarp.lift.lift_ground_truth_state`.
  It is **not** reconstruction from cues; every output names it (``source.name``).
* :class:`ReconstructionSource` (``wamwarp.evaluation.reconstruction_source``) — the streaming reconstruction
  of ``wamwarp.reconstruction`` (issue 10) on real KITTI or synthetic cues, when that package is present.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from ..lift import box_center, lift_ground_truth_state
from ..scene import SceneState

__all__ = ["StateSource", "GroundTruthLiftSource", "ScoredAgainstTruth", "MOVING_SPEED_M_PER_FRAME"]

MOVING_SPEED_M_PER_FRAME = 0.05
"""An object counts as moving at frame t when its centre moved more than this between t − 1 and t (0.5 m/s)."""


@runtime_checkable
class StateSource(Protocol):
    """A streamed sequence and the state built from its observed prefix.

    Attributes:
        name: what builds the state (reported in every output, e.g. ``"ground-truth lift (synthetic)"``).
        frames: the frame indices available, increasing.
        K: ``[3, 3]`` intrinsics at the evaluation size; width, height: that size (pixels).
        providers: cue → provider name (depth, masks, ego poses, …).
    """

    name: str
    frames: tuple
    K: np.ndarray
    width: int
    height: int
    providers: dict

    def image(self, t: int) -> np.ndarray:
        """``[H, W, 3] float32`` in [0, 1]: the frame as observed (and the target of a prediction)."""

    def camera_pose(self, t: int) -> np.ndarray:
        """``[4, 4]`` world_from_cam of frame t: the *given* camera of a prediction at t."""

    def depth(self, t: int) -> np.ndarray:
        """``[H, W] float32`` z-depth (m, 0 = unknown) of an observed frame (the ``last-frame`` underlay)."""

    def observe(self, t: int) -> None:
        """Frame t arrives (called once per frame, in increasing order)."""

    def state(self, t: int) -> SceneState:
        """s_t from the frames observed so far (t must have been observed)."""

    def moving_mask(self, t: int) -> np.ndarray | None:
        """``[H, W] bool`` pixels of the objects moving at t (``None`` when the source cannot tell)."""

    def object_centers(self, t: int) -> dict:
        """object id → world centre ``[3]`` at frame t, for the objects the source knows there."""


class GroundTruthLiftSource:
    """s_t from a sequence's exact ground truth (module docstring).

    Args:
        seq: a :class:`~wamwarp.data.synthetic.SynthSequence` or anything with its fields (``K``,
            ``world_from_cam [F, 4, 4]``, ``rgb [F, H, W, 3]``, ``depth [F, H, W]``, ``instance [F, H, W]``,
            ``objects`` with ``track_id``, ``dims``, ``world_from_object [F, 4, 4]``).
        stride: pixel block per lifted Gaussian.
        label: a description of the sequence for the outputs.
    """

    name = "ground-truth lift (synthetic: exact depth, instance ids and poses; not reconstruction)"

    def __init__(self, seq, *, stride: int = 1, label: str = ""):
        self.seq = seq
        self.stride = int(stride)
        self.label = label
        F, H, W = seq.depth.shape
        self.frames = tuple(range(F))
        self.K = np.asarray(seq.K, np.float64)
        self.width, self.height = W, H
        self.providers = {"depth": "exact (synthetic ground truth)", "masks": "exact instance ids",
                          "ego_poses": "exact (synthetic ground truth)", "object_poses": "exact"}
        self._observed: set[int] = set()
        self._objects = {o.track_id: o for o in seq.objects}

    def image(self, t: int) -> np.ndarray:
        return np.asarray(self.seq.rgb[t], np.float32)

    def camera_pose(self, t: int) -> np.ndarray:
        return np.asarray(self.seq.world_from_cam[t], np.float64)

    def depth(self, t: int) -> np.ndarray:
        return np.asarray(self.seq.depth[t], np.float32)

    def observe(self, t: int) -> None:
        self._observed.add(int(t))

    def state(self, t: int) -> SceneState:
        if t not in self._observed:
            raise ValueError(f"state: frame {t} has not been observed yet")
        return lift_ground_truth_state(self.seq, t, stride=self.stride)

    def _center(self, oid: int, t: int) -> np.ndarray | None:
        o = self._objects.get(oid)
        if o is None or not 0 <= t < len(o.world_from_object) or not np.isfinite(o.world_from_object[t]).all():
            return None
        return box_center(o.world_from_object[t], o.dims[0])

    def moving_mask(self, t: int) -> np.ndarray:
        inst = self.seq.instance[t]
        mask = np.zeros(inst.shape, bool)
        for oid in np.unique(inst[inst >= 0]):
            a, b = self._center(int(oid), t - 1 if t > 0 else t), self._center(int(oid), t if t > 0 else t + 1)
            if a is not None and b is not None and np.linalg.norm(b - a) > MOVING_SPEED_M_PER_FRAME:
                mask |= inst == oid
        return mask

    def object_centers(self, t: int) -> dict:
        out = {}
        for oid in self._objects:
            c = self._center(oid, t)
            if c is not None:
                out[int(oid)] = c
        return out


class ScoredAgainstTruth:
    """A state source whose *state* comes from ``state_source`` (e.g. the reconstruction from cues) while what
    scoring needs at the target frames — images, given cameras, the moving objects' masks and their centres —
    comes from ``truth`` (a :class:`GroundTruthLiftSource` of the same synthetic sequence)."""

    def __init__(self, state_source, truth: GroundTruthLiftSource):
        if (state_source.width, state_source.height) != (truth.width, truth.height):
            raise ValueError(f"sizes differ: state {state_source.width}x{state_source.height}, "
                             f"truth {truth.width}x{truth.height}")
        self.inner, self.truth = state_source, truth
        self.name = state_source.name
        self.frames, self.K = state_source.frames, state_source.K
        self.width, self.height = state_source.width, state_source.height
        self.providers = dict(state_source.providers, scoring="synthetic ground truth (masks, object centres)")

    def __getattr__(self, name):  # timings, warnings, … of the state source
        if name in ("inner", "truth"):
            raise AttributeError(name)
        return getattr(self.inner, name)

    def observe(self, t: int) -> None:
        self.inner.observe(t)

    def state(self, t: int) -> SceneState:
        return self.inner.state(t)

    def depth(self, t: int) -> np.ndarray:
        return self.inner.depth(t)

    def image(self, t: int) -> np.ndarray:
        return self.truth.image(t)

    def camera_pose(self, t: int) -> np.ndarray:
        return self.truth.camera_pose(t)

    def moving_mask(self, t: int) -> np.ndarray:
        return self.truth.moving_mask(t)

    def object_centers(self, t: int) -> dict:
        return self.truth.object_centers(t)
