"""Cue interfaces: one small protocol per cue, each provider carrying a ``name`` reported in every output.

The paper's past perception needs, per frame t: depth D_t, optical flow F_{t→t±1}, object masks with
identities M_t, and camera poses T_t.  Every provider of a cue returns the same record type, so the
reconstruction and lifting code never knows which model produced it (``record.provider`` says).

Frames, units: camera-2 rectified frame, OpenCV axes; depth = z in metres (0 where unknown); flow in pixels
(u right, v down) from frame t to frame t'; poses ``world_from_cam`` [N, 4, 4] with world = camera frame of
frame 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = [
    "DepthMap", "FlowField", "InstanceMasks", "EgoPoses",
    "DepthProvider", "FlowProvider", "MaskProvider", "EgoPoseProvider",
]


@dataclass
class DepthMap:
    """Per-pixel z-depth of one frame.

    depth ``[H, W] float32`` metres, 0 where unknown; valid ``[H, W] bool``; provider: the cue's name;
    dense: True when holes were filled (completion / a dense model); seconds: cost of computing it.
    """

    depth: np.ndarray
    valid: np.ndarray
    provider: str
    dense: bool = False
    seconds: float = 0.0


@dataclass
class FlowField:
    """Optical flow from frame t to frame t' (pixels): flow ``[H, W, 2] float32`` with pixel p of t landing at
    p + flow[p] in t'; valid ``[H, W] bool`` (forward–backward consistent, in the image); backward: the flow
    t'→t ``[H, W, 2]`` when computed; provider; seconds."""

    flow: np.ndarray
    valid: np.ndarray
    provider: str
    t: int = 0
    t_next: int = 1
    backward: np.ndarray | None = None
    seconds: float = 0.0


@dataclass
class InstanceMasks:
    """Object masks with identities for one frame.

    ids ``[H, W] int32`` track id per pixel, −1 = none; track_ids ``[K]``; categories: K class names;
    scores ``[K]`` confidence in [0, 1]; provider; seconds.
    """

    ids: np.ndarray
    track_ids: np.ndarray
    categories: list
    scores: np.ndarray
    provider: str
    frame: int = 0
    seconds: float = 0.0

    def mask(self, track_id: int) -> np.ndarray:
        return self.ids == track_id


@dataclass
class EgoPoses:
    """Camera-2 poses of a sequence: world_from_cam ``[N, 4, 4]`` (pose 0 = identity); provider; per-step
    quality ``fitness [N−1]`` (ICP: inlier fraction; NaN where not measured); seconds per frame."""

    world_from_cam: np.ndarray
    provider: str
    fitness: np.ndarray = field(default_factory=lambda: np.zeros(0))
    seconds_per_frame: float = 0.0


@runtime_checkable
class DepthProvider(Protocol):
    name: str

    def depth(self, frame: int) -> DepthMap: ...


@runtime_checkable
class FlowProvider(Protocol):
    name: str

    def flow(self, frame: int, frame_next: int) -> FlowField: ...


@runtime_checkable
class MaskProvider(Protocol):
    name: str

    def masks(self, frame: int) -> InstanceMasks: ...


@runtime_checkable
class EgoPoseProvider(Protocol):
    name: str

    def poses(self) -> EgoPoses: ...
