"""Metrics against independent references, LPIPS weight loading, and rerun recordings read back."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from wamwarp.metrics import LPIPS, psnr, ssim
from wamwarp.viz.rerun_log import RolloutRecorder, recording_entities

from helpers_scene import random_scene


def _ssim_brute_force(a, b):
    """SSIM by explicit 11×11 Gaussian windows at every valid position (slow, obviously right)."""
    c1, c2 = 0.01**2, 0.03**2
    x = np.arange(11) - 5.0
    g = np.exp(-(x**2) / (2 * 1.5**2))
    w = np.outer(g, g) / np.outer(g, g).sum()
    vals = []
    for ch in range(3):
        for i in range(a.shape[0] - 10):
            for j in range(a.shape[1] - 10):
                pa, pb = a[i:i + 11, j:j + 11, ch], b[i:i + 11, j:j + 11, ch]
                mx, my = (w * pa).sum(), (w * pb).sum()
                sxx, syy = (w * pa * pa).sum() - mx**2, (w * pb * pb).sum() - my**2
                sxy = (w * pa * pb).sum() - mx * my
                vals.append(((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sxx + syy + c2)))
    return float(np.mean(vals))


def test_psnr_and_ssim_against_references():
    rng = np.random.default_rng(0)
    a = rng.uniform(size=(24, 30, 3))
    b = np.clip(a + rng.normal(0, 0.05, a.shape), 0, 1)
    mse = np.mean((a - b) ** 2)
    assert psnr(a, b) == pytest.approx(10 * np.log10(1 / mse))
    assert psnr(a, a) == float("inf")
    assert ssim(a, a) == pytest.approx(1.0)
    assert ssim(a, b) == pytest.approx(_ssim_brute_force(a, b), abs=1e-9)
    with pytest.raises(ValueError, match="shapes differ"):
        psnr(a, b[:10])
    with pytest.raises(ValueError, match="NaN"):
        ssim(a, np.full_like(a, np.nan))


def test_lpips_requires_a_local_weights_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="LPIPS weights file not found"):
        LPIPS(tmp_path / "alex.safetensors")
    from safetensors.torch import save_file

    g = torch.Generator().manual_seed(0)
    sd = {}
    for idx, (i, o, k, _, _) in zip(LPIPS._FEATURE_IDX, LPIPS._CONV):
        sd[f"features.{idx}.weight"] = torch.randn(o, i, k, k, generator=g) * 0.05
        sd[f"features.{idx}.bias"] = torch.zeros(o)
    partial = dict(sd)
    save_file(partial, str(tmp_path / "partial.safetensors"))
    with pytest.raises(ValueError, match="lacks"):
        LPIPS(tmp_path / "partial.safetensors")
    for k, (_, o, _, _, _) in enumerate(LPIPS._CONV):
        sd[f"lin{k}.model.1.weight"] = torch.rand(1, o, 1, 1, generator=g)
    save_file(sd, str(tmp_path / "alex.safetensors"))
    m = LPIPS(tmp_path / "alex.safetensors")
    rng = np.random.default_rng(0)
    a = rng.uniform(size=(64, 64, 3))
    assert m(a, a) == pytest.approx(0.0, abs=1e-9)
    assert m(a, np.clip(a + 0.2, 0, 1)) > m(a, np.clip(a + 0.02, 0, 1)) > 0


def test_rerun_recording_round_trip(tmp_path):
    s = random_scene()
    path = tmp_path / "r.rrd"
    with RolloutRecorder(path) as r:
        r.set_time(5, 0)
        r.log_gaussians("world/static", s.static, static=True)
        r.log_camera("world/cameras/observed", s.camera.K, 64, 48, s.world_from_cam, np.zeros((48, 64, 3)))
        r.log_trajectory("world/trajectories/10/past", s.trajectories[10].centers)
        r.log_scalar("metrics/wamwarp/psnr", 20.0)
    ents = recording_entities(path)
    assert "Ellipsoids3D:quaternions" in ents["/world/static"]
    assert {"Pinhole:image_from_camera", "Transform3D:translation", "Image:buffer"} <= ents["/world/cameras/observed"]
    assert "LineStrips3D:strips" in ents["/world/trajectories/10/past"]
    assert "Scalars:scalars" in ents["/metrics/wamwarp/psnr"]
    rerun_cli = Path(sys.executable).with_name("rerun")
    if rerun_cli.exists():
        res = subprocess.run([str(rerun_cli), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr


def test_recorder_leaves_no_file_on_error(tmp_path):
    path = tmp_path / "r.rrd"
    with pytest.raises(RuntimeError):
        with RolloutRecorder(path) as r:
            r.set_time(0)
            raise RuntimeError("boom")
    assert not path.exists() and not list(tmp_path.iterdir())
