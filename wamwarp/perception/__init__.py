"""Past perception: cue interfaces, offline providers, model adapters, and lifting to 3D.

Cues (``wamwarp.perception.cues``): DepthProvider → DepthMap, FlowProvider → FlowField,
MaskProvider → InstanceMasks, EgoPoseProvider → EgoPoses; every provider has a ``name`` that its outputs
carry as ``provider``.

Offline providers (work here, on KITTI):
    depth:  LidarDepth (sparse; ``dense=True`` for the completion), StereoDepth (SGBM, needs image_03),
            ExactDepth (synthetic ``depth_gt/``)
    flow:   DisFlow (OpenCV DIS forward + backward + consistency mask), ExactFlow (synthetic ``flow_gt/``)
    masks:  MotsMaskProvider (KITTI-MOTS), BoxDepthMasks (label boxes refined by depth),
            MotionSegmentation (flow unexplained by ego motion + depth, tracked instances)
    ego:    SequencePoses (pose files / oxts), LidarICP (point-to-plane ICP, Warp kernels)
Adapters (need a local package + weights, else ModelUnavailable): Sam3Masks, DepthAnything3Depth,
VggtGeometry, WaftFlow.
Lifting: lift_object_tracks, label_tracks, flow_correspondences, ego_trajectory.
"""

from __future__ import annotations

import importlib

_LAZY = {
    "DepthMap": "cues", "FlowField": "cues", "InstanceMasks": "cues", "EgoPoses": "cues",
    "DepthProvider": "cues", "FlowProvider": "cues", "MaskProvider": "cues", "EgoPoseProvider": "cues",
    "LidarDepth": "depth", "StereoDepth": "depth", "ExactDepth": "depth", "project_lidar": "depth", "complete_depth": "depth",
    "DisFlow": "flow", "ExactFlow": "flow", "consistency_mask": "flow",
    "MotsMaskProvider": "masks", "BoxDepthMasks": "masks", "MotionSegmentation": "masks",
    "SequencePoses": "ego", "LidarICP": "ego", "icp_point_to_plane": "ego",
    "ModelUnavailable": "adapters", "Sam3Masks": "adapters", "DepthAnything3Depth": "adapters",
    "VggtGeometry": "adapters", "WaftFlow": "adapters",
    "ObjectTrack": "lifting", "lift_object_tracks": "lifting", "label_tracks": "lifting",
    "FlowCorrespondences": "lifting", "flow_correspondences": "lifting", "EgoPath": "lifting",
    "ego_trajectory": "lifting",
    "rigid_flow": "geometry", "photometric_error": "geometry", "unproject_depth": "geometry",
}

__all__ = list(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
