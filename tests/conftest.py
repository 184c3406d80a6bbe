"""Test configuration shared by the whole suite."""

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# Warp's kernel cache: $WAMWARP_CACHE or ~/.cache/wamwarp/warp (wamwarp._warp), shared with the CLI and CI.
SHARED_DATA = REPO.parent / "shared" / "data"
