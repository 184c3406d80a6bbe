"""The engine: ``step(state, actions, h)`` like a simulator step, plus render / predict / rollout.

Action semantics (the one definition every part of the project uses; paper appendix "Action convention"):

* **Object** ``o`` with current centre ``c`` (its trajectory's last centre): ``a = (dx, dy, dz, roll, pitch,
  yaw)`` is a world-frame transform about ``c``: splats move as ``μ̂ = c + R(a)·(μ − c) + t(a)`` and their
  quaternions become ``q(R) ⊗ r``; the new centre is ``c + t(a)``, the heading grows by ``yaw`` (rotation about
  the world's vertical y axis).
* **Ego** (:data:`~wamwarp.scene.EGO`): the relative camera motion in the current camera frame,
  ``P_{t+h} = P_t · M(a)`` with ``P = world_from_cam`` and ``M = action_to_matrix(a)``.

Actions are **target-horizon** (cumulative over the ``h`` frames, i.e. already Φ_h-mapped). An actor without
an action keeps its pose (identity action).

The pivot ``c`` of an object's splats is the mean of its active splats (paper Eq. centered-splats, the world
model's centre; :func:`wamwarp.models.world_model.object_centers`), for the rigid path and W alike; an object
without splats uses its trajectory's last centre. The trajectory itself is extended with its last centre
``+ t(a)``.

**World model.** ``Engine()`` uses the world model shipped in ``wamwarp/assets/world_model/`` when one is
there (rigid transport otherwise); ``Engine(world_model=None)`` is always rigid; any object implementing
:class:`WorldModel` may be passed. When W's outputs require grad (training), the next state keeps them as
torch tensors in ``state.meta["dynamic_torch"]`` and :meth:`Engine.render` renders those, so
``engine.render(engine.step(state, a, h))`` back-propagates into W.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Mapping, Protocol

import numpy as np
import torch
import warp as wp

from . import se3
from .camera import Camera
from .gaussians import GaussianState
from .scene import EGO, SceneState
from kernels._threads import one_torch_thread
from kernels.transport import transport_kernel

__all__ = ["Engine", "WorldModel", "validate_actions", "validate_horizon"]


class WorldModel(Protocol):
    """What the engine needs from a world model W: per-splat transforms (and optional appearance changes).

    ``splat_transforms(state, actions, h)`` returns ``(rot_q [N, 4] (w,x,y,z), trans [N, 3], pivots [N, 3])``
    float32 numpy arrays or tensors for the N dynamic splats of ``state`` (the composed g_i = Exp(δ_i)∘g_a),
    and ``appearance(state, actions, h)`` returns a dict of replaced pre-activation fields (``sh``,
    ``opacity_logits``, ``log_scales``) or ``{}``.
    """

    def splat_transforms(self, state: SceneState, actions: Mapping, h: float) -> tuple: ...

    def appearance(self, state: SceneState, actions: Mapping, h: float) -> dict: ...


def validate_horizon(h) -> float:
    """Return ``h`` as a float; raise ``ValueError`` unless it is a finite number > 0 (frames)."""
    try:
        hf = float(h)
    except (TypeError, ValueError):
        raise ValueError(f"h: the horizon must be a number of frames > 0, got {h!r}") from None
    if not np.isfinite(hf) or hf <= 0:
        raise ValueError(f"h: the horizon must be finite and > 0 frames, got {h!r}")
    return hf


def validate_actions(state: SceneState, actions: Mapping) -> dict[Any, np.ndarray]:
    """Check ``actions`` (actor id → 6-vector) against the state's actors; return float64 arrays."""
    if not isinstance(actions, Mapping):
        raise TypeError(f"actions: expected a mapping actor id → 6-vector, got {type(actions).__name__}")
    known = set(state.actor_ids)
    out = {}
    for key, a in actions.items():
        k = key if key == EGO else _as_object_id(key)
        if k not in known:
            raise ValueError(f"actions: unknown actor {key!r} (actors of this state: {state.actor_ids})")
        arr = a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)
        arr = arr.astype(np.float64)
        if arr.shape != (6,):
            raise ValueError(f"actions[{key!r}]: expected shape (6,) = (dx, dy, dz, roll, pitch, yaw), got {arr.shape}")
        if not np.isfinite(arr).all():
            raise ValueError(f"actions[{key!r}]: contains NaN or inf: {arr}")
        out[k] = arr
    return out


def _as_object_id(key) -> int:
    if isinstance(key, (bool, np.bool_)):
        raise ValueError(f"actions: {key!r} is not an actor id")
    if isinstance(key, (int, np.integer)):
        return int(key)
    raise ValueError(f"actions: unknown actor {key!r} (object ids are integers; the ego is {EGO!r})")


class Engine:
    """Steps a :class:`SceneState` forward given per-actor target-horizon actions.

    Args:
        world_model: ``None`` for rigid transport (each object moves exactly by its action; this is what the
            world model does at initialisation), or an object implementing :class:`WorldModel`.
        device: Warp device for the transport kernel (defaults to the state's device).
    """

    def __init__(self, world_model: WorldModel | None | str = "default", *, device=None):
        if isinstance(world_model, str):
            if world_model != "default":
                raise ValueError(f"world_model: expected None, 'default' or a WorldModel, got {world_model!r}")
            from .models.world_model import load_default_world_model

            world_model = load_default_world_model()
        self.world_model = world_model
        self.device = device
        self.timings: dict[str, float] = {}

    # ------------------------------------------------------------------ the step
    def step(self, state: SceneState, actions: Mapping, h) -> SceneState:
        """Return the state at frame ``t + h``; ``state`` is never modified.

        Object splats are transported by one Warp launch (per-splat SE(3) about the object centres); the
        static bank is shared as is; object trajectories get the new centre (and heading), the ego trajectory
        the new camera pose.
        """
        t0 = time.perf_counter()
        hf = validate_horizon(h)
        acts = validate_actions(state, actions)
        new_frame = state.frame + hf
        dyn = state.dynamic
        device = self.device or dyn.device

        # Per-object transform (R, t) about the current centre c.
        n_obj = len(state.objects)
        mats = np.tile(np.eye(4), (max(n_obj, 1), 1, 1))
        for k, o in enumerate(state.objects):
            if o.id in acts:
                mats[k] = se3.action_to_matrix(acts[o.id])

        meta = {k: v for k, v in state.meta.items() if k != "dynamic_torch"}
        if self.world_model is None:
            pivots = _object_pivots(state)  # W computes its own (the same numbers)
            rot_q = se3.matrix_to_quat(mats[:, :3, :3])
            index = state.splat_object_index()
            new_dyn = _transport(dyn, index, pivots, rot_q, mats[:, :3, 3], device)
        elif hasattr(self.world_model, "predict_state"):
            pred = self.world_model.predict_state(state, acts, hf)
            with one_torch_thread():  # detached copies: small ops, which torch's OpenMP workers only slow down
                new_dyn = dyn if pred is None else _apply_prediction(dyn, pred)
            if pred is not None and pred.means.requires_grad:
                sh = dyn.torch()["sh"]
                sh = torch.cat([pred.sh_dc.to(sh.dtype)[:, None, :], sh[:, 1:]], 1)
                meta["dynamic_torch"] = {"means": pred.means, "rotations": pred.rotations,
                                         "log_scales": pred.log_scales, "opacity_logits": pred.opacity_logits,
                                         "sh": sh}
        else:
            rq, tr, pv = (np.asarray(x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else x, np.float64)
                          for x in self.world_model.splat_transforms(state, acts, hf))
            new_dyn = _transport(dyn, np.arange(dyn.count, dtype=np.int32), pv, rq, tr, device)
            changes = self.world_model.appearance(state, acts, hf)
            if changes:
                new_dyn = new_dyn.replace(**changes)
        new_dyn = _retime(new_dyn, new_frame)

        trajectories = dict(state.trajectories)
        for k, o in enumerate(state.objects):
            traj = trajectories.get(o.id)
            if traj is None:
                continue
            a = acts.get(o.id, np.zeros(6))
            heading = None if traj.headings is None else float(traj.headings[-1] + a[5])
            trajectories[o.id] = traj.extended(new_frame, traj.last_center + mats[k, :3, 3], heading)
        ego_pose = state.world_from_cam
        if EGO in acts:
            ego_pose = ego_pose @ se3.action_to_matrix(acts[EGO])
            # re-orthonormalise against drift over long rollouts
            ego_pose[:3, :3] = se3.so3_exp(se3.so3_log(ego_pose[:3, :3]))
        ego = state.ego.extended(new_frame, ego_pose)
        out = state.evolve(dynamic=new_dyn, trajectories=trajectories, ego=ego, frame=new_frame, meta=meta)
        self.timings["step_s"] = time.perf_counter() - t0
        return out

    # ------------------------------------------------------------------ conveniences
    def render(self, state: SceneState, camera: Camera | None = None, **kwargs):
        """Render the state at ``camera`` (default: the state's current ego camera). See :func:`wamwarp.render`."""
        from .rendering import render

        return render(self.render_inputs(state), camera or state.camera_at(), **kwargs)

    @staticmethod
    def render_inputs(state: SceneState):
        """What :meth:`render` rasterizes: ``state.gaussians()``, or — after a differentiable W step — a
        mapping of torch tensors (static bank, then the object splats with their autograd graph)."""
        dyn_t = state.meta.get("dynamic_torch")
        if dyn_t is None:
            return state.gaussians()
        st = state.static.torch()
        object_id = torch.cat([st["object_id"], state.dynamic.torch()["object_id"]])
        out = {}
        for name in ("means", "rotations", "log_scales", "opacity_logits", "sh"):
            a, b = st[name], dyn_t[name]
            if name == "sh" and a.shape[1] != b.shape[1]:  # pad SH to the larger degree
                k = max(a.shape[1], b.shape[1])
                a = torch.nn.functional.pad(a, (0, 0, 0, k - a.shape[1]))
                b = torch.nn.functional.pad(b, (0, 0, 0, k - b.shape[1]))
            out[name] = torch.cat([a.to(b.dtype), b])
        out["object_id"] = object_id
        return out

    def predict(self, state: SceneState, h, policy: Callable[[SceneState, float], Mapping]) -> SceneState:
        """``step(state, policy(state, h), h)``: the policy's actions for every actor, then the step."""
        hf = validate_horizon(h)
        return self.step(state, policy(state, hf), hf)

    def rollout(self, state: SceneState, horizons, policy, *, on_step=None) -> list[SceneState]:
        """Chain predictions: for each ``h`` in ``horizons`` (frames), predict from the previous state.

        ``on_step(k, state_k)`` is called after each step (e.g. to log to rerun). Returns the states after
        every step.
        """
        states, cur = [], state
        for k, h in enumerate(horizons):
            cur = self.predict(cur, h, policy)
            states.append(cur)
            if on_step is not None:
                on_step(k, cur)
        return states


def _object_pivots(state: SceneState) -> np.ndarray:
    """``[max(n_objects, 1), 3]`` float64: mean of each object's active splats (W's centre, the same numbers),
    the trajectory's last centre for an object without splats, else 0."""
    from .models.world_model import object_centers

    n_obj = len(state.objects)
    pivots = np.zeros((max(n_obj, 1), 3), np.float64)
    if state.dynamic.count:
        means = state.dynamic.torch()["means"]
        index = torch.from_numpy(state.splat_object_index()).to(means.device)
        active = torch.from_numpy(state.dynamic.active_mask(state.frame)).to(means.device)
        centres = object_centers(means, index, n_obj, active).to(torch.float64).cpu().numpy()
    for k, o in enumerate(state.objects):
        if o.splat_count:
            pivots[k] = centres[k]
        elif o.id in state.trajectories:
            pivots[k] = state.trajectories[o.id].last_center
    return pivots


def _apply_prediction(dyn: GaussianState, pred) -> GaussianState:
    """A new GaussianState with W's predicted fields (detached copies; SH DC replaced, higher bands kept)."""
    sh = dyn.torch()["sh"].clone()
    sh[:, 0, :] = pred.sh_dc.detach().to(sh.dtype)
    return dyn.replace(means=pred.means.detach().to(torch.float32).clone(),
                       rotations=pred.rotations.detach().to(torch.float32).clone(),
                       log_scales=pred.log_scales.detach().to(torch.float32).clone(),
                       opacity_logits=pred.opacity_logits.detach().to(torch.float32).clone(), sh=sh)


def _transport(dyn: GaussianState, index: np.ndarray, pivots, rot_q, trans, device) -> GaussianState:
    """New means/rotations for ``dyn`` (other fields shared) via the transport kernel, no autograd."""
    n = dyn.count
    means_out = wp.empty(n, dtype=wp.vec3, device=device)
    rot_out = wp.empty(n, dtype=wp.vec4, device=device)
    if n:
        wp.launch(
            transport_kernel,
            dim=n,
            inputs=[dyn.means, dyn.rotations, wp.array(np.asarray(index, np.int32), dtype=wp.int32, device=device),
                    wp.array(np.asarray(pivots, np.float32), dtype=wp.vec3, device=device),
                    wp.array(np.asarray(rot_q, np.float32), dtype=wp.vec4, device=device),
                    wp.array(np.asarray(trans, np.float32), dtype=wp.vec3, device=device)],
            outputs=[means_out, rot_out],
            device=device,
        )
    return dyn.replace(means=means_out, rotations=rot_out)


def _retime(dyn: GaussianState, frame: float) -> GaussianState:
    """The predicted splats are a snapshot at ``frame``: t_ref = frame and lifespans reaching it."""
    if dyn.count == 0:
        return dyn
    life = dyn.lifespan.numpy().copy()
    life[:, 1] = np.maximum(life[:, 1], frame)
    return dyn.replace(t_ref=np.full(dyn.count, frame, np.float32), lifespan=life)
