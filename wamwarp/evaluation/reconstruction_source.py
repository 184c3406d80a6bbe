"""The streaming reconstruction (``wamwarp.reconstruction``, issue 10) as a :class:`StateSource`.

Until that package is part of the checkout, real KITTI cannot be evaluated: :func:`open_reconstruction_source`
says so with a clear error (the ground-truth lift of synthetic folders works without it).
"""

from __future__ import annotations

import importlib.util

from ..errors import UsageError

__all__ = ["open_reconstruction_source", "reconstruction_available"]


def reconstruction_available() -> bool:
    return importlib.util.find_spec("wamwarp.reconstruction") is not None


def open_reconstruction_source(root, *, drive=None, sequence=None, frames, size=None, iterations=None):
    if not reconstruction_available():
        raise UsageError(f"--data {root}: real frames need the streaming reconstruction (wamwarp.reconstruction), "
                         "which this checkout does not have; a `wamwarp synth` folder (with depth_gt/) is evaluated "
                         "with the ground-truth lift")
    raise UsageError("the streaming reconstruction adapter is not wired in this checkout")
