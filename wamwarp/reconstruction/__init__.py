"""Past 4DGS reconstruction from observed frames (the paper's "Past Perception"): a persistent static bank,
per-object Gaussians with lifespans and per-frame poses, trajectories and 3D flow correspondences, fitted to
the images with the project's differentiable rasterizer.

Streaming API (names stable)::

    from wamwarp.reconstruction import open_sequence, Reconstructor, ReconstructionConfig, save_scene, load_scene

    seq = open_sequence(data_root, drive="2011_09_26_drive_sfnd_sync" | None, sequence="0000" | "91" | None,
                        frames=(a, b), size=(W, H))
    #   KITTI raw / tracking / odometry / ``wamwarp synth`` folders. Per frame t: seq.image(t) [H, W, 3] float32
    #   in [0, 1]; seq.camera(t) -> wamwarp.Camera at the evaluation size (pixel centres at integer + 0.5,
    #   converted from KITTI's integer centres); seq.depth(t) / seq.masks(t) / seq.flow(t, t2) the cues;
    #   seq.frames; seq.providers {cue: provider name}.
    rec = Reconstructor(seq, ReconstructionConfig(...))
    rec.add_frame(t)            # lift + initialise the new frame's unexplained pixels (static bank, objects)
    rec.refine(iterations)      # warm-started fitting over the frames added so far (streaming=True: newest first)
    state = rec.state(t=None)   # wamwarp.SceneState at frame t (default: the last added), for wamwarp.Engine.step
    save_scene(state_or_rec, DIR); state = load_scene(DIR)   # exact round trip (wamwarp.load_scene re-exports it)

Modules: :mod:`.sequence` (data + cues + pixel convention), :mod:`.reconstructor` (init, fit, export),
:mod:`.strategy` (densify/prune), :mod:`.losses` (L1 + D-SSIM), :mod:`.scene_io` (save/load),
:mod:`.command` (``wamwarp reconstruct``). See docs/reconstruction.md.
"""

from __future__ import annotations

import importlib

_LAZY = {
    "open_sequence": "sequence", "ObservedSequence": "sequence", "pixel_centre_calib": "sequence",
    "Reconstructor": "reconstructor", "ReconstructionConfig": "reconstructor",
    "DensifyPrune": "strategy", "ssim_torch": "losses", "photometric_loss": "losses",
    "save_scene": "scene_io", "load_scene": "scene_io",
}

__all__ = list(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
