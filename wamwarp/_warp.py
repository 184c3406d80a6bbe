"""One place that configures and initialises Warp for the whole project.

Importing this module only sets Warp's configuration (cache directory, log level); it does not start Warp's
runtime, so ``import wamwarp`` stays cheap.  Every module that launches Warp kernels imports it first (Warp
initialises itself on first use, and then reads this configuration); :func:`init_warp` / :func:`resolve_device`
start the runtime explicitly.  The kernel cache lives in ``$WAMWARP_CACHE`` (default ``~/.cache/wamwarp/warp``), one place per machine, so
every clone, the CLI, the tests and CI reuse compiled modules instead of paying the 4–7 s first compile of
every module again.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import threading
from pathlib import Path

import warp as wp

_initialised = False


def cache_dir() -> Path:
    """The project's Warp kernel cache folder (``$WAMWARP_CACHE``, default ``~/.cache/wamwarp/warp``)."""
    return Path(os.environ.get("WAMWARP_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "wamwarp", "warp"))


def _configure() -> None:
    """Point Warp's kernel cache at the project's cache directory and set its log level (no runtime start)."""
    cache = cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    wp.config.kernel_cache_dir = str(cache)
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


def device_of(tensor) -> "wp.context.Device":
    """The Warp device of a torch tensor (starting Warp's runtime first: ``wp.device_from_torch`` needs it)."""
    init_warp()
    return wp.device_from_torch(tensor.device)


@contextlib.contextmanager
def compiler_output_captured(message: str, *, announce_poll_s: float = 0.25, log_name: str = "compile.log"):
    """Run a block that may compile kernels (a first use of Newton's renderer) with the process's stdout and
    stderr (file descriptors 1 and 2, where Warp's native compiler prints its warnings) sent to a temporary file.

    ``message`` is shown as one line as soon as this process starts compiling into Warp's kernel cache (once per
    machine; a warm cache shows nothing).  Afterwards the captured text goes to ``<cache dir>/<log_name>``; if the block
    raised, it is replayed on stderr so nothing that explains the failure is lost.
    """
    sys.stdout.flush()
    sys.stderr.flush()
    saved_out, saved_err = os.dup(1), os.dup(2)
    announced, finished = threading.Event(), threading.Event()
    cache = Path(wp.config.kernel_cache_dir or cache_dir())
    # Warp builds each module in a folder named ``…_p<pid>_t<thread>`` under ``<cache>/<warp version>/``: one
    # carrying this process's id means this process is compiling (other processes' compiles do not count).
    tag = f"_p{os.getpid()}_"

    def compiling() -> bool:
        with contextlib.suppress(OSError):
            return any(tag in e.name for sub in (cache, cache / wp.config.version) if sub.is_dir()
                       for e in os.scandir(sub))
        return False

    def announce():
        while not finished.wait(announce_poll_s):
            if compiling():
                announced.set()
                os.write(saved_err, (message + "\n").encode())
                return

    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 1)
        os.dup2(captured.fileno(), 2)
        watcher = threading.Thread(target=announce, daemon=True)
        watcher.start()
        ok = False
        try:
            yield
            ok = True
        finally:
            finished.set()
            watcher.join()
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved_out, 1)
            os.dup2(saved_err, 2)
            os.close(saved_out)
            os.close(saved_err)
            captured.seek(0)
            text = captured.read()
            if text and not ok:
                os.write(2, text)
            elif text:
                log = cache_dir() / log_name
                with contextlib.suppress(OSError):
                    log.parent.mkdir(parents=True, exist_ok=True)
                    log.write_bytes(text)
                if announced.is_set():
                    print(f"  done; compiler messages kept in {log}", file=sys.stderr)


# Configuration only: cheap, and in place before any kernel of the project can launch.
_configure()
