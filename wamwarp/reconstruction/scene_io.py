"""Save / load a reconstructed :class:`~wamwarp.scene.SceneState` as a folder (exact round trip).

Layout::

    DIR/static.ply                 the static bank (3DGS binary PLY + the 4D properties, wamwarp.gaussians.write_ply)
    DIR/objects/object_<id>.ply    one PLY per object (its world-frame splats at the state's frame)
    DIR/scene.json                 frame, camera (K, size, near, far), objects (id, category, confidence),
                                   providers, meta (lifespans, object poses, config, ...), array index
    DIR/arrays.safetensors         ego poses, trajectories, 3D flow correspondences (float64/float32/int64)

Every file is written atomically and ``scene.json`` last, so a folder without it is incomplete; loading checks
every file exists and parses, naming the one that does not. Nothing executes code on load (JSON +
safetensors + PLY).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .._io import atomic_write_bytes, atomic_write_json
from ..camera import Camera
from ..errors import UsageError
from ..gaussians import GaussianState, read_ply, write_ply
from ..scene import EgoTrajectory, ObjectInfo, SceneState, Trajectory

__all__ = ["save_scene", "load_scene", "FORMAT"]

FORMAT = "wamwarp-scene/1"


def save_scene(state_or_rec, out_dir) -> Path:
    """Write a SceneState (or a Reconstructor's last state) to ``out_dir`` (created)."""
    state = state_or_rec if isinstance(state_or_rec, SceneState) else state_or_rec.state()
    from safetensors.numpy import save

    out = Path(out_dir)
    try:
        (out / "objects").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{out}: cannot create the scene folder ({exc.strerror})") from None
    write_ply(state.static, out / "static.ply", include_4d=True)
    arrays: dict[str, np.ndarray] = {"ego_frames": state.ego.frames.astype(np.int64),
                                     "ego_world_from_cam": state.ego.world_from_cam.astype(np.float64)}
    objects = []
    for o in state.objects:
        block = state.dynamic.subset(np.arange(o.splat_start, o.splat_start + o.splat_count))
        name = f"objects/object_{o.id}.ply"
        write_ply(block, out / name, include_4d=True)
        objects.append({"id": int(o.id), "category": o.category, "confidence": float(o.confidence), "ply": name})
    trajectories = []
    for oid, tr in state.trajectories.items():
        key = f"traj_{oid}"
        arrays[f"{key}_frames"] = tr.frames.astype(np.int64)
        arrays[f"{key}_centers"] = tr.centers.astype(np.float64)
        arrays[f"{key}_confidence"] = tr.confidence.astype(np.float64)
        if tr.headings is not None:
            arrays[f"{key}_headings"] = tr.headings.astype(np.float64)
        trajectories.append({"id": int(oid), "key": key, "headings": tr.headings is not None})
    meta = dict(state.meta)
    flows = meta.pop("flow_correspondences", [])
    flow_index = []
    for k, fc in enumerate(flows):
        for name in ("x", "f", "track", "confidence"):
            arrays[f"flow{k}_{name}"] = np.ascontiguousarray(fc[name])
        flow_index.append({"t": int(fc["t"]), "t2": int(fc["t2"]), "provider": fc["provider"], "key": f"flow{k}"})
    atomic_write_bytes(out / "arrays.safetensors", save({k: np.ascontiguousarray(v) for k, v in arrays.items()}))
    cam = state.camera
    doc = {"format": FORMAT, "frame": float(state.frame),
           "camera": {"K": cam.K.tolist(), "width": cam.width, "height": cam.height, "near": cam.near,
                      "far": cam.far, "world_from_cam": cam.world_from_cam.tolist()},
           "objects": objects, "trajectories": trajectories, "flow_correspondences": flow_index,
           "meta": _jsonable(meta)}
    atomic_write_json(out / "scene.json", doc)
    return out


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return str(x)
    return x


def load_scene(scene_dir, *, device=None) -> SceneState:
    """Read a folder written by :func:`save_scene` back into the identical SceneState.

    Raises :class:`~wamwarp.errors.UsageError` naming the missing or corrupt file."""
    from safetensors.numpy import load_file

    d = Path(scene_dir)
    doc_path = d / "scene.json"
    if not doc_path.is_file():
        raise UsageError(f"{doc_path}: missing (not a scene folder, or an interrupted save)")
    try:
        doc = json.loads(doc_path.read_text())
        if doc.get("format") != FORMAT:
            raise ValueError(f"format {doc.get('format')!r}, expected {FORMAT!r}")
    except (ValueError, UnicodeDecodeError) as exc:
        raise UsageError(f"{doc_path}: corrupt scene description ({exc})") from None
    arr_path = d / "arrays.safetensors"
    if not arr_path.is_file():
        raise UsageError(f"{arr_path}: missing")
    try:
        arrays = load_file(str(arr_path))
    except Exception as exc:  # safetensors raises its own error types for a damaged header/body
        raise UsageError(f"{arr_path}: corrupt ({exc})") from None

    def array(key):
        if key not in arrays:
            raise UsageError(f"{arr_path}: lacks the array {key!r}")
        return arrays[key]

    def ply(name):
        p = d / name
        try:
            return read_ply(p, device=device)
        except (FileNotFoundError, ValueError) as exc:
            raise UsageError(f"{p}: {exc}") from None

    try:
        static = ply("static.ply")
        blocks, infos, start = [], [], 0
        for o in doc["objects"]:
            g = ply(o["ply"])
            blocks.append(g)
            infos.append(ObjectInfo(int(o["id"]), o["category"], float(o["confidence"]), start, g.count))
            start += g.count
        dynamic = GaussianState.concat(blocks) if blocks else GaussianState.empty(device=device)
        trajs = {}
        for tr in doc["trajectories"]:
            k = tr["key"]
            trajs[int(tr["id"])] = Trajectory(array(f"{k}_frames"), array(f"{k}_centers"),
                                              array(f"{k}_headings") if tr["headings"] else None,
                                              array(f"{k}_confidence"))
        c = doc["camera"]
        camera = Camera(K=np.array(c["K"]), width=c["width"], height=c["height"],
                        world_from_cam=np.array(c["world_from_cam"]), near=c["near"], far=c["far"])
        meta = dict(doc["meta"])
        meta["flow_correspondences"] = [{"t": f["t"], "t2": f["t2"], "provider": f["provider"],
                                         **{n: array(f"{f['key']}_{n}") for n in ("x", "f", "track", "confidence")}}
                                        for f in doc["flow_correspondences"]]
        ego = EgoTrajectory(array("ego_frames"), array("ego_world_from_cam"))
        frame = doc["frame"]
        return SceneState(static=static, dynamic=dynamic, objects=infos, trajectories=trajs, ego=ego,
                          frame=int(frame) if float(frame).is_integer() else frame, camera=camera, meta=meta)
    except (KeyError, TypeError) as exc:
        raise UsageError(f"{doc_path}: corrupt scene description (missing or malformed {exc})") from None
    except ValueError as exc:
        raise UsageError(f"{d}: inconsistent scene ({exc})") from None
