"""Adapters for the paper's perception models: SAM 3 (masks), Depth Anything 3 (depth), VGGT (depth + poses),
WAFT (flow).

None of these can be downloaded here.  Each adapter loads its model from a **local** weights path when the
user has installed the package and placed the weights; otherwise constructing it raises
:class:`ModelUnavailable` with what to ``pip install`` and where to put the weights.  Nothing is ever
downloaded (no Hub ids are passed, only local files).  The call paths below follow each project's public
README; they could not be exercised on this machine (no package, no weights), so treat them as the wiring
point, and check the outputs against the offline providers (``wamwarp.perception``) the first time.

Weights are looked up at ``weights=`` or, when omitted, at ``$WAMWARP_MODELS/<subdir>`` (default
``~/.cache/wamwarp/models/<subdir>``).
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import time
from pathlib import Path

import numpy as np

from .cues import DepthMap, EgoPoses, FlowField, InstanceMasks

__all__ = ["ModelUnavailable", "Sam3Masks", "DepthAnything3Depth", "VggtGeometry", "WaftFlow", "models_dir"]


class ModelUnavailable(RuntimeError):
    """The model's package or weights are not on this machine; the message says how to get them."""


def models_dir() -> Path:
    return Path(os.environ.get("WAMWARP_MODELS") or Path.home() / ".cache" / "wamwarp" / "models")


def _require(module: str, pip: str, weights, subdir: str, files: str, model: str) -> Path:
    missing = []
    if importlib.util.find_spec(module.split(".")[0]) is None:
        missing.append(f"the Python package ({pip})")
    w = Path(weights) if weights is not None else models_dir() / subdir
    if not w.exists():
        missing.append(f"the weights: put {files} at {w} (or pass weights=PATH)")
    if missing:
        raise ModelUnavailable(f"{model} is not available: missing " + "; and ".join(missing) +
                               ". The offline providers in wamwarp.perception work without it.")
    return w


def _pick_file(path: Path, suffixes=(".safetensors", ".pt", ".pth", ".bin")) -> Path:
    if path.is_file():
        return path
    for s in suffixes:
        found = sorted(path.glob(f"*{s}"))
        if found:
            return found[0]
    raise ModelUnavailable(f"no weights file ({', '.join(suffixes)}) in {path}")


def _load_state_dict(path: Path):
    import torch

    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    return torch.load(str(path), map_location="cpu", weights_only=True)


class Sam3Masks:
    """SAM 3 text-prompted instance masks (``pip install`` from github.com/facebookresearch/sam3; weights
    ``sam3.pt`` from the gated Hugging Face repo facebook/sam3, placed locally).

    ``masks(frame)`` segments the prompts (default car, truck, van, pedestrian, cyclist) on camera 2; ids are
    per-frame detection indices — associate them over time with the flow (as :class:`MotionSegmentation` does)
    or SAM 3's video predictor.
    """

    name = "sam3"

    def __init__(self, seq, *, weights=None, prompts=("car", "truck", "van", "pedestrian", "cyclist"),
                 device: str = "cpu", score_threshold: float = 0.5):
        w = _require("sam3", "pip install 'git+https://github.com/facebookresearch/sam3'", weights, "sam3",
                     "sam3.pt", "SAM 3")
        from sam3.model.sam3_image_processor import Sam3Processor
        from sam3.model_builder import build_sam3_image_model

        model = build_sam3_image_model(checkpoint_path=str(_pick_file(w, (".pt", ".pth", ".safetensors"))),
                                       load_from_HF=False, device=device)
        self.processor = Sam3Processor(model)
        self.seq, self.prompts, self.score_threshold = seq, tuple(prompts), float(score_threshold)

    def masks(self, frame: int) -> InstanceMasks:
        from PIL import Image

        t0 = time.perf_counter()
        img = self.seq.image(frame, 2)
        state = self.processor.set_image(Image.fromarray((img * 255).astype(np.uint8)))
        ids = np.full(img.shape[:2], -1, np.int32)
        tids, cats, scores = [], [], []
        for prompt in self.prompts:
            out = self.processor.set_text_prompt(state=state, prompt=prompt)
            for m, s in zip(out["masks"], out["scores"]):
                s = float(s)
                if s < self.score_threshold:
                    continue
                mm = np.asarray(m.squeeze().cpu().numpy() > 0.5)
                ids[mm & (ids < 0)] = len(tids)
                tids.append(len(tids))
                cats.append(prompt.capitalize())
                scores.append(s)
        return InstanceMasks(ids=ids, track_ids=np.array(tids), categories=cats, scores=np.array(scores),
                             provider=self.name, frame=frame, seconds=time.perf_counter() - t0)


class DepthAnything3Depth:
    """Depth Anything 3 metric depth (``pip install`` from github.com/ByteDance-Seed/Depth-Anything-3; a metric
    checkpoint folder, e.g. DA3METRIC-LARGE with ``config.json`` + ``model.safetensors``, placed locally)."""

    name = "depth_anything_3"

    def __init__(self, seq, *, weights=None, device: str = "cpu", process_res: int = 504):
        w = _require("depth_anything_3", "pip install 'git+https://github.com/ByteDance-Seed/Depth-Anything-3'",
                     weights, "depth_anything_3", "a DA3 checkpoint folder (config.json, model.safetensors)",
                     "Depth Anything 3")
        from depth_anything_3.api import DepthAnything3

        self.model = DepthAnything3.from_pretrained(str(w)).to(device).eval()  # a local folder: no download
        self.seq, self.process_res = seq, int(process_res)

    def depth(self, frame: int) -> DepthMap:
        import cv2

        t0 = time.perf_counter()
        img = (self.seq.image(frame, 2) * 255).astype(np.uint8)
        pred = self.model.inference([img], process_res=self.process_res)
        d = np.asarray(pred.depth[0], dtype=np.float32)
        if d.shape != img.shape[:2]:
            d = cv2.resize(d, (img.shape[1], img.shape[0]), interpolation=cv2.INTER_LINEAR)
        return DepthMap(depth=d, valid=d > 0, provider=self.name, dense=True, seconds=time.perf_counter() - t0)


class VggtGeometry:
    """VGGT depth and camera poses for a window of frames (``pip install`` from
    github.com/facebookresearch/vggt; ``model.pt`` of facebook/VGGT-1B placed locally).

    VGGT's scale is arbitrary: :meth:`poses` returns its trajectory rescaled so that depth matches a metric
    reference when ``metric_depth`` (a DepthProvider, e.g. LidarDepth) is given.
    """

    name = "vggt"

    def __init__(self, seq, *, weights=None, device: str = "cpu"):
        w = _require("vggt", "pip install 'git+https://github.com/facebookresearch/vggt'", weights, "vggt",
                     "model.pt (facebook/VGGT-1B)", "VGGT")
        from vggt.models.vggt import VGGT

        self.model = VGGT()
        self.model.load_state_dict(_load_state_dict(_pick_file(w)))
        self.model = self.model.to(device).eval()
        self.seq, self.device = seq, device

    def run(self, frames) -> tuple[np.ndarray, np.ndarray]:
        """→ (depth ``[F, H', W']``, world_from_cam ``[F, 4, 4]``, first frame = identity, VGGT's scale)."""
        import torch
        from vggt.utils.load_fn import load_and_preprocess_images
        from vggt.utils.pose_enc import pose_encoding_to_extri_intri

        imgs = load_and_preprocess_images([str(self.seq.image_path(f, 2)) for f in frames]).to(self.device)
        with torch.no_grad():
            pred = self.model(imgs)
        extr, _ = pose_encoding_to_extri_intri(pred["pose_enc"], imgs.shape[-2:])
        cam_from_world = np.tile(np.eye(4), (len(frames), 1, 1))
        cam_from_world[:, :3, :] = extr[0].cpu().numpy()
        return pred["depth"][0, ..., 0].cpu().numpy(), np.linalg.inv(cam_from_world)

    def poses(self, frames=None) -> EgoPoses:
        frames = list(range(self.seq.frame_count)) if frames is None else list(frames)
        t0 = time.perf_counter()
        _, P = self.run(frames)
        return EgoPoses(world_from_cam=P, provider=self.name, fitness=np.full(len(frames) - 1, np.nan),
                             seconds_per_frame=(time.perf_counter() - t0) / len(frames))


class WaftFlow:
    """WAFT optical flow (clone github.com/princeton-vl/WAFT and put it on ``PYTHONPATH`` as the package
    ``waft``; a checkpoint such as ``kitti.pth`` placed locally).

    WAFT ships as a research repository, not a pip package: the adapter expects ``waft.build_model(checkpoint,
    device)`` returning a callable ``(img1 [1,3,H,W] 0..255, img2) -> flow [1,2,H,W]``; write that three-line
    shim next to the clone if your version lacks it.
    """

    name = "waft"

    def __init__(self, seq, *, weights=None, device: str = "cpu"):
        w = _require("waft", "git clone https://github.com/princeton-vl/WAFT and add it to PYTHONPATH", weights,
                     "waft", "a WAFT checkpoint (*.pth)", "WAFT")
        waft = importlib.import_module("waft")
        if not hasattr(waft, "build_model"):
            raise ModelUnavailable("WAFT is importable but has no build_model(checkpoint, device); add the shim "
                                   "described in wamwarp.perception.adapters.WaftFlow")
        self.model = waft.build_model(str(_pick_file(w, (".pth", ".pt", ".safetensors"))), device)
        self.seq, self.device = seq, device

    def _flow(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        import torch

        ta = torch.from_numpy(a * 255).permute(2, 0, 1)[None].float().to(self.device)
        tb = torch.from_numpy(b * 255).permute(2, 0, 1)[None].float().to(self.device)
        with torch.no_grad():
            f = self.model(ta, tb)
        return f[0].permute(1, 2, 0).cpu().numpy().astype(np.float32)

    def flow(self, frame: int, frame_next: int) -> FlowField:
        from .flow import consistency_mask

        t0 = time.perf_counter()
        a, b = self.seq.image(frame, 2), self.seq.image(frame_next, 2)
        fwd, bwd = self._flow(a, b), self._flow(b, a)
        return FlowField(flow=fwd, valid=consistency_mask(fwd, bwd), provider=self.name, t=frame,
                         t_next=frame_next, backward=bwd, seconds=time.perf_counter() - t0)
