"""Public entry points work in a fresh interpreter where nothing has started Warp yet.

The test session's conftest starts Warp for every test, so a call that needs Warp's runtime before starting it
(``wp.device_from_torch`` on an uninitialised Warp) passes in-process yet fails on a user's first call; each
entry point here runs in its own subprocess instead.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

_PROGRAMS = {
    "render": """
import numpy as np, torch, wamwarp
from wamwarp import Camera
g = dict(means=torch.tensor([[0.0, 0.0, 4.0]]), rotations=torch.tensor([[1.0, 0, 0, 0]]),
         log_scales=torch.full((1, 3), -1.0), opacity_logits=torch.tensor([2.0]), sh=torch.ones(1, 1, 3))
cam = Camera(K=np.array([[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]]), width=16, height=16)
assert float(wamwarp.render(g, cam).rgb.sum()) > 0, "nothing rendered"
""",
    "knn_graph": """
import torch
from kernels.knn_graph import knn_graph
nbr = knn_graph(torch.rand(40, 3), torch.zeros(40, dtype=torch.long), k=4)
assert nbr.shape == (40, 4)
""",
    "transport": """
import torch
from kernels.transport import transport_splats
q = torch.tensor([[1.0, 0, 0, 0]])
m, r = transport_splats(torch.rand(5, 3), q.repeat(5, 1), torch.zeros(5, dtype=torch.long), torch.zeros(1, 3),
                        q, torch.ones(1, 3))
assert m.shape == (5, 3)
""",
}


@pytest.mark.parametrize("name", sorted(_PROGRAMS))
def test_entry_point_starts_warp_itself(name):
    r = subprocess.run([sys.executable, "-c", _PROGRAMS[name]], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
