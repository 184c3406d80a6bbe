"""Test configuration shared by the whole suite."""

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# Warp's kernel cache: $WAMWARP_CACHE or ~/.cache/wamwarp/warp (wamwarp._warp), shared with the CLI and CI.
SHARED_DATA = REPO.parent / "shared" / "data"

import pytest


def _devices() -> list[str]:
    """CPU always; every CUDA device Warp sees (none on the CPU machines)."""
    from wamwarp._warp import init_warp
    import warp as wp

    init_warp()
    return ["cpu"] + [str(d) for d in wp.get_cuda_devices()]


@pytest.fixture(params=_devices())
def device(request) -> str:
    """A Warp device name ("cpu", "cuda:0", ...): ops under test must allocate on their inputs' device."""
    return request.param
