"""The streaming reconstruction (:mod:`wamwarp.reconstruction`, issue 10) as a :class:`~.sources.StateSource`.

Frames arrive one at a time: :meth:`ReconstructionSource.observe` adds each to the reconstructor
(``add_frame``: its unexplained pixels are lifted from the depth cue into the static bank, the far field and the
tracked objects), optionally followed by ``frame_iterations`` warm-started refinement iterations; before a
prediction, :meth:`ReconstructionSource.state` refines ``iterations`` more (``streaming=True``: half of the samples
on the newest frame) and exports s_t. Nothing from frames after t enters the Gaussians, the poses or the
trajectories at t (the cue providers' own look-ahead is the provider's: see ``providers``).

For scoring at a target frame the source gives the cues there: the moving objects' mask is the mask provider's
instances at t + h (motion segmentation on raw drives and odometry, exact instances on synthetic folders); the
"true" object centre is the median of the mask's pixels lifted by the depth cue at t + h (the estimator the
reconstruction initialises object centres with).
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import time
from pathlib import Path

import numpy as np

from .._io import atomic_write_bytes, atomic_write_json
from ..errors import UsageError

__all__ = ["ReconstructionSource", "open_reconstruction_source", "reconstruction_available", "streaming_config"]


def streaming_config(**overrides):
    """The reconstruction settings of a state streamed for prediction (a few tens of iterations per point).

    The batch defaults (one Gaussian per pixel, σ 0.3 footprint, opacity 0.9, no colour test for "already
    covered") suit a fit of ~1500 iterations; streamed with 60 iterations per point they leave the newest frame
    poorly explained. Measured (raw drive, 621×188, `eval-future --horizons 1 --iterations 60`, points 7 / 11):
    render of the state at t 19.4 / 19.7 dB with the batch defaults, 21.9 / 22.0 with the colour test (0.1)
    back, **24.4 / 23.0** with it and the earlier initialisation (stride 2, σ 0.45 footprint, opacity 0.8), which
    also halves the seconds per point (~230 k → ~60–110 k static Gaussians); h = 1 PSNR 17.5 / 18.9 / 20.6 dB at
    t = 7 (copy-last 18.6).

    The refinement fits the newest 4 frames only (``recent_frames``; half of the draws on the newest): a
    prediction from t looks where the last frames looked. Measured (raw drive, points 7 / 19 / 31, 150 iterations
    per point, gain over copy-last at h = 1 / h = 3): every frame +1.17 / +1.69 dB (state at t 26.1 dB), the newest
    8 +2.36 / +2.23 (29.2 dB), the newest 4 **+2.82 / +2.36** (31.2 dB); a per-frame exposure fit on top of the
    newest 8: level (+2.35 / +2.23)."""
    from ..reconstruction import ReconstructionConfig

    settings = dict(stride=2, scale_factor=0.45, init_opacity=0.8, covered_colour_error=0.1, recent_frames=4)
    settings.update(overrides)
    return ReconstructionConfig(**settings)


def reconstruction_available() -> bool:
    return importlib.util.find_spec("wamwarp.reconstruction") is not None


class ReconstructionSource:
    """s_t from the streaming reconstruction of an :class:`~wamwarp.reconstruction.ObservedSequence`.

    Args:
        seq: from :func:`wamwarp.reconstruction.open_sequence`.
        iterations: refinement iterations run before each exported state (warm start).
        frame_iterations: refinement iterations after each added frame.
        config: a :class:`~wamwarp.reconstruction.ReconstructionConfig` (default: :func:`streaming_config`).
    """

    def __init__(self, seq, *, iterations: int = 20, frame_iterations: int = 0, config=None):
        from ..reconstruction import Reconstructor

        if iterations < 0 or frame_iterations < 0:
            raise UsageError(f"iterations: must be ≥ 0, got {iterations} / {frame_iterations}")
        self.seq = seq
        self.rec = Reconstructor(seq, config or streaming_config())
        self.config = self.rec.config
        self.iterations, self.frame_iterations = int(iterations), int(frame_iterations)
        self.frames = tuple(seq.frames)
        self.K = np.asarray(seq.K, np.float64)
        self.width, self.height = (int(x) for x in seq.size)
        self.providers = dict(seq.providers)
        pose = "on" if (self.config.lr_pose_t or self.config.lr_pose_r) else "off"
        self.name = (f"streaming reconstruction (wamwarp.reconstruction; {seq.kind} {seq.name}; {self.frame_iterations} "
                     f"iterations per frame + {self.iterations} before each prediction; object pose refinement "
                     f"{pose})")
        self.timings = {"add_frame": 0.0, "refine": 0.0}
        self._refined_at: int | None = None

    def image(self, t: int) -> np.ndarray:
        return self.seq.image(t)

    def camera_pose(self, t: int) -> np.ndarray:
        return self.rec.camera(t).world_from_cam  # the refined pose where camera_refine set one

    def depth(self, t: int) -> np.ndarray:
        return np.asarray(self.seq.depth(t).depth, np.float32)

    def observe(self, t: int) -> None:
        t0 = time.perf_counter()
        self.rec.add_frame(int(t))
        t1 = time.perf_counter()
        if self.frame_iterations:
            self.rec.refine(self.frame_iterations, streaming=True)
        self.timings["add_frame"] += t1 - t0
        self.timings["refine"] += time.perf_counter() - t1

    def state(self, t: int):
        if not self.rec.frames or self.rec.frames[-1] != t:
            raise ValueError(f"state: frame {t} is not the newest observed frame "
                             f"({self.rec.frames[-1] if self.rec.frames else 'none yet'})")
        if self.iterations and self._refined_at != t:
            t0 = time.perf_counter()
            self.rec.refine(self.iterations, streaming=True)
            self.timings["refine"] += time.perf_counter() - t0
            self._refined_at = t
        return self.rec.state(t)

    # ------------------------------------------------------------------ checkpoints (resume without re-observing)
    def checkpoint(self, folder: Path, *, tag: str) -> None:
        """Write the streamed state (:func:`wamwarp.reconstruction.reconstructor.checkpoint_data`) to ``folder``:
        ``stream.safetensors`` then ``stream.json`` (each atomically; the JSON holds the tensors' sha256, so a
        kill between the two writes leaves a pair that :meth:`restore` refuses, never a mixed one). ``tag``
        names the job (a checkpoint of another job is never restored)."""
        from safetensors.torch import save

        from ..reconstruction.reconstructor import checkpoint_data

        tensors, doc = checkpoint_data(self.rec)
        blob = save(tensors)
        folder = Path(folder)
        atomic_write_bytes(folder / "stream.safetensors", blob)
        atomic_write_json(folder / "stream.json", {
            "tag": tag, "frame": self.rec.frames[-1], "refined_at": self._refined_at,
            "sha256": hashlib.sha256(blob).hexdigest(), "timings": self.timings, "reconstructor": doc})

    def restore(self, folder: Path, *, tag: str, frame: int) -> bool:
        """Load the checkpoint in ``folder`` if it is this job's (``tag``) at ``frame`` and intact; → whether it
        was loaded (otherwise nothing changed and the frames are observed again)."""
        from safetensors.torch import load

        from ..reconstruction.reconstructor import restore_checkpoint

        folder = Path(folder)
        try:
            doc = json.loads((folder / "stream.json").read_text())
            blob = (folder / "stream.safetensors").read_bytes()
        except (OSError, ValueError):
            return False
        if doc.get("tag") != tag or doc.get("frame") != frame or hashlib.sha256(blob).hexdigest() != doc.get("sha256"):
            return False
        restore_checkpoint(self.rec, load(blob), doc["reconstructor"])
        self._refined_at = doc["refined_at"]
        self.timings = {k: float(v) for k, v in doc["timings"].items()}
        return True

    def moving_mask(self, t: int) -> np.ndarray:
        return np.asarray(self.seq.masks(t).ids) >= 0

    def object_centers(self, t: int) -> dict:
        m, dm, cam = self.seq.masks(t), self.seq.depth(t), self.seq.camera(t)
        out = {}
        for tid in m.track_ids:
            sel = (m.ids == tid) & dm.valid
            if sel.sum() < 20:
                continue
            vs, us = np.nonzero(sel)
            pts = cam.unproject(np.stack([us + 0.5, vs + 0.5], -1), dm.depth[vs, us])
            out[int(tid)] = np.median(pts, 0)
        return out


def open_reconstruction_source(root, *, drive=None, sequence=None, frames, size=None, iterations=None,
                               frame_iterations=0, min_object_pixels=None):
    """Open the data with :func:`wamwarp.reconstruction.open_sequence` (clear errors for missing frames,
    calibration, scans) and wrap it in a :class:`ReconstructionSource` (:func:`streaming_config`; its
    ``min_object_pixels`` replaced when given)."""
    if not reconstruction_available():
        raise UsageError(f"--data {root}: real frames need the streaming reconstruction (wamwarp.reconstruction), "
                         "which this checkout does not have; a `wamwarp synth` folder (with depth_gt/) is evaluated "
                         "with the ground-truth lift")
    import warnings

    from ..reconstruction import open_sequence

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # causal: the masks of an observed frame never read a later one (the prediction at t sees frames ≤ t only)
        seq = open_sequence(root, drive=drive, sequence=sequence, frames=frames, size=size, causal_masks=True)
    overrides = {} if min_object_pixels is None else {"min_object_pixels": int(min_object_pixels)}
    src = ReconstructionSource(seq, iterations=150 if iterations is None else iterations,
                               frame_iterations=frame_iterations, config=streaming_config(**overrides))
    src.warnings = [str(w.message) for w in caught]
    return src
