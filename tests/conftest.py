"""Test configuration shared by the whole suite."""

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# One kernel cache for the suite (./dev sets the same default), so compiled Warp modules are reused.
os.environ.setdefault("WAMWARP_CACHE", str(REPO / ".cache" / "warp"))
SHARED_DATA = REPO.parent / "shared" / "data"
