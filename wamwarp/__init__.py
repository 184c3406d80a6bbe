"""wamwarp — an object-centric world action model on a 4D Gaussian Splatting state (4DGS-WAM), on Warp.

Public entry points (imported lazily so ``import wamwarp`` stays cheap)::

    wamwarp.se3                       SO(3)/SE(3), the action convention, the horizon map
    wamwarp.Camera                    pinhole camera, OpenCV axes
    wamwarp.GaussianState             4DGS attributes in Warp arrays; snapshot(t); read_ply / write_ply
    wamwarp.SceneState                the paper's s_t: static bank, object splats, trajectories, frame, camera
    wamwarp.Engine                    step(state, actions, h) -> next SceneState; render
    wamwarp.render                    differentiable tile rasterizer
    wamwarp.load_scene                a reconstructed scene folder -> SceneState (wamwarp.reconstruction)
"""

from __future__ import annotations

import importlib

from . import _warp  # noqa: F401  (sets Warp's kernel cache before anything compiles)
from . import se3
from .camera import Camera

__version__ = "0.1.0"

_LAZY = {
    "GaussianState": "wamwarp.gaussians",
    "read_ply": "wamwarp.gaussians",
    "write_ply": "wamwarp.gaussians",
    "SceneState": "wamwarp.scene",
    "ObjectInfo": "wamwarp.scene",
    "Trajectory": "wamwarp.scene",
    "EGO": "wamwarp.scene",
    "Engine": "wamwarp.engine",
    "render": "wamwarp.rendering",
    "RenderOutput": "wamwarp.rendering",
    "load_scene": "wamwarp.reconstruction.scene_io",
}

__all__ = ["se3", "Camera", *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'wamwarp' has no attribute {name!r}")
