"""One place that configures and initialises Warp for the whole project.

Importing this module only sets Warp's configuration (cache directory, log level); it does not start Warp's
runtime, so ``import wamwarp`` stays cheap.  Every module that launches Warp kernels imports it first (Warp
initialises itself on first use, and then reads this configuration); :func:`init_warp` / :func:`resolve_device`
start the runtime explicitly.  The kernel cache lives in ``$WAMWARP_CACHE`` (default ``~/.cache/wamwarp/warp``), one place per machine, so
every clone, the CLI, the tests and CI reuse compiled modules instead of paying the 4–7 s first compile of
every module again.
"""

from __future__ import annotations

import os

import warp as wp

_initialised = False


def _configure() -> None:
    """Point Warp's kernel cache at the project's cache directory and set its log level (no runtime start)."""
    cache = os.environ.get("WAMWARP_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "wamwarp", "warp")
    os.makedirs(cache, exist_ok=True)
    wp.config.kernel_cache_dir = cache
    # Warp's start-up banner at INFO level is noise in CLI output; WAMWARP_WARP_LOG=info brings it back.
    level = os.environ.get("WAMWARP_WARP_LOG", "warning").upper()
    wp.config.log_level = {"DEBUG": 10, "INFO": 20, "WARNING": 30, "ERROR": 40}.get(level, 30)


def init_warp() -> None:
    """Configure Warp (see :func:`_configure`) and start its runtime once."""
    global _initialised
    if _initialised:
        return
    _configure()
    wp.init()
    _initialised = True


def resolve_device(device=None) -> "wp.context.Device":
    """``None`` → Warp's default device (CPU here, CUDA where present); strings like ``"cpu"``/``"cuda:0"`` accepted."""
    init_warp()
    return wp.get_device(device)


# Configuration only: cheap, and in place before any kernel of the project can launch.
_configure()
