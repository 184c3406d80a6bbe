"""The 4DGS Gaussian state (paper Eq. 4dgs) in Warp arrays, its time snapshot, and 3DGS PLY I/O.

Storage is **pre-activation**, as in 3DGS: log-scales, opacity logits, SH coefficients (DC = (rgb − 0.5)/C0 with
C0 = 0.28209479177387814). Activations: ``exp`` (scales), ``sigmoid`` (opacity), normalise (rotations).

Temporal semantics (the paper leaves them to the reconstructor; this is the project's definition):

* ``t_ref[i]`` is the frame at which ``means[i]`` / ``rotations[i]`` are given.
* ``lifespan[i] = (τ_start, τ_end)`` in frames, inclusive: Gaussian ``i`` is *active* at frame ``t`` iff
  ``τ_start ≤ t ≤ τ_end`` (``±inf`` for unbounded; the static bank uses ``(-inf, inf)``).
* ``twist_fwd[i] = ξ⁺`` and ``twist_bwd[i] = ξ⁻`` are per-frame twists ``(ρ, ω)`` (metres/frame, rad/frame).
  The motion from ``t_ref`` to ``t`` is ``g = Exp(Δ·ξ⁺)`` with ``Δ = t − t_ref`` when ``t ≥ t_ref`` and
  ``g = Exp(Δ·ξ⁻)`` with ``Δ = t_ref − t`` when ``t < t_ref``. ``g = (R, p)`` acts in a frame centred on the
  Gaussian with world-aligned axes: ``μ(t) = μ + p``, ``r(t) = q(R) ⊗ r`` (so a pure-rotation twist spins a
  Gaussian in place, and a pure-translation twist moves it along a straight line at constant speed).

``object_id[i]`` is the owning object (track id), ``-1`` for the static bank.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np
import torch
import warp as wp

from . import _warp
from ._io import atomic_write_bytes as _atomic_write
from kernels.se3 import quat_wp_to_wxyz, quat_wxyz_to_wp, se3_exp_translation, so3_exp, vec6

__all__ = ["GaussianState", "read_ply", "write_ply", "SH_C0", "sh_coeff_count", "rgb_to_sh_dc", "sh_dc_to_rgb"]

SH_C0 = 0.28209479177387814
STATIC_ID = -1


def sh_coeff_count(degree: int) -> int:
    """Number of SH basis functions per colour channel for ``degree`` ∈ {0, 1, 2, 3}."""
    if degree not in (0, 1, 2, 3):
        raise ValueError(f"sh_degree: must be 0..3, got {degree}")
    return (degree + 1) ** 2


def rgb_to_sh_dc(rgb):
    """Colour in [0, 1] → DC SH coefficient (numpy or torch)."""
    return (rgb - 0.5) / SH_C0


def sh_dc_to_rgb(dc):
    return dc * SH_C0 + 0.5


# Field name -> (per-Gaussian trailing shape, numpy dtype, Warp dtype of the array)
_FIELDS: dict[str, tuple[tuple[int, ...], type, object]] = {
    "means": ((3,), np.float32, wp.vec3),
    "rotations": ((4,), np.float32, wp.vec4),
    "log_scales": ((3,), np.float32, wp.vec3),
    "opacity_logits": ((), np.float32, wp.float32),
    "sh": (None, np.float32, wp.float32),  # [N, K, 3], 3-D float array
    "lifespan": ((2,), np.float32, wp.vec2),
    "t_ref": ((), np.float32, wp.float32),
    "twist_fwd": ((6,), np.float32, vec6),
    "twist_bwd": ((6,), np.float32, vec6),
    "object_id": ((), np.int32, wp.int32),
}


class GaussianState:
    """4DGS attributes of ``N`` Gaussians in Warp arrays on one device.

    Attributes (all Warp arrays, length ``N``):
        means ``vec3`` [N] world metres; rotations ``vec4`` [N] (w, x, y, z), any non-zero norm;
        log_scales ``vec3`` [N]; opacity_logits ``float32`` [N]; sh ``float32`` [N, K, 3] with
        K = (sh_degree+1)², channel-last; lifespan ``vec2`` [N] frames; t_ref ``float32`` [N] frames;
        twist_fwd / twist_bwd ``vec6`` [N] per-frame twists (ρ, ω); object_id ``int32`` [N] (−1 = static).

    Build with :meth:`from_numpy` / :meth:`from_torch`, which validate shapes and values. :meth:`torch` gives
    zero-copy torch views; :meth:`numpy` gives copies.
    """

    def __init__(self, arrays: dict[str, wp.array], device):
        self._arrays = arrays
        self.device = device

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_numpy(
        cls,
        *,
        means,
        rotations=None,
        log_scales=None,
        opacity_logits=None,
        sh=None,
        lifespan=None,
        t_ref=None,
        twist_fwd=None,
        twist_bwd=None,
        object_id=None,
        device=None,
        validate: bool = True,
    ) -> "GaussianState":
        """Create from arrays (numpy, torch or lists); omitted fields get neutral defaults.

        Defaults: identity rotations, log-scale log(0.01), opacity logit 0 (α = 0.5), grey DC-only SH,
        lifespan (−inf, inf), t_ref 0, zero twists, object_id −1.
        """
        means = _to_np(means, "means")
        if means.ndim != 2 or means.shape[1] != 3:
            raise ValueError(f"means: expected shape [N, 3], got {list(means.shape)}")
        n = means.shape[0]
        defaults = {
            "rotations": lambda: np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)),
            "log_scales": lambda: np.full((n, 3), np.log(0.01), np.float32),
            "opacity_logits": lambda: np.zeros(n, np.float32),
            "sh": lambda: np.zeros((n, 1, 3), np.float32),
            "lifespan": lambda: np.tile(np.array([-np.inf, np.inf], np.float32), (n, 1)),
            "t_ref": lambda: np.zeros(n, np.float32),
            "twist_fwd": lambda: np.zeros((n, 6), np.float32),
            "twist_bwd": lambda: np.zeros((n, 6), np.float32),
            "object_id": lambda: np.full(n, STATIC_ID, np.int32),
        }
        given = dict(rotations=rotations, log_scales=log_scales, opacity_logits=opacity_logits, sh=sh,
                     lifespan=lifespan, t_ref=t_ref, twist_fwd=twist_fwd, twist_bwd=twist_bwd, object_id=object_id)
        data = {"means": means}
        for name, value in given.items():
            data[name] = defaults[name]() if value is None else _to_np(value, name)
        if validate:
            _validate(data)
        dev = _warp.resolve_device(device)
        arrays = {}
        for name, (_, np_dtype, wp_dtype) in _FIELDS.items():
            arr = np.ascontiguousarray(data[name], dtype=np_dtype)
            arrays[name] = wp.array(arr, dtype=wp_dtype, device=dev) if name != "sh" else wp.array(arr, dtype=wp.float32, device=dev)
        return cls(arrays, dev)

    @classmethod
    def from_torch(cls, device=None, validate: bool = True, **tensors) -> "GaussianState":
        """Like :meth:`from_numpy` from torch tensors (copied to the target device)."""
        return cls.from_numpy(device=device, validate=validate,
                              **{k: (v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else v) for k, v in tensors.items()})

    @classmethod
    def empty(cls, sh_degree: int = 0, device=None) -> "GaussianState":
        return cls.from_numpy(means=np.zeros((0, 3), np.float32), sh=np.zeros((0, sh_coeff_count(sh_degree), 3)),
                              device=device)

    @classmethod
    def concat(cls, states: Iterable["GaussianState"], device=None) -> "GaussianState":
        """Concatenate states (SH padded with zeros to the largest degree)."""
        states = list(states)
        if not states:
            raise ValueError("states: need at least one GaussianState to concatenate")
        k = max(s.sh_coeffs for s in states)
        parts = [s.numpy() for s in states]
        out = {}
        for name in _FIELDS:
            if name == "sh":
                out[name] = np.concatenate([np.pad(p["sh"], ((0, 0), (0, k - p["sh"].shape[1]), (0, 0))) for p in parts])
            else:
                out[name] = np.concatenate([p[name] for p in parts])
        return cls.from_numpy(**out, device=device or states[0].device, validate=False)

    # ------------------------------------------------------------------ properties
    def __getattr__(self, name):
        arrays = self.__dict__.get("_arrays")
        if arrays is not None and name in arrays:
            return arrays[name]
        raise AttributeError(f"GaussianState has no attribute {name!r}")

    @property
    def count(self) -> int:
        return self._arrays["means"].shape[0]

    def __len__(self) -> int:
        return self.count

    @property
    def sh_coeffs(self) -> int:
        return self._arrays["sh"].shape[1]

    @property
    def sh_degree(self) -> int:
        return int(round(np.sqrt(self.sh_coeffs))) - 1

    def torch(self) -> dict[str, torch.Tensor]:
        """Zero-copy torch views of every field (``means`` → [N, 3] float32 etc.). Writing to them writes the state."""
        out = {}
        for name, arr in self._arrays.items():
            t = wp.to_torch(arr, requires_grad=False)
            out[name] = t
        return out

    def numpy(self) -> dict[str, np.ndarray]:
        """Copies of every field as numpy arrays ([N, 3], [N, 4], ..., sh [N, K, 3])."""
        return {name: np.array(arr.numpy(), copy=True) for name, arr in self._arrays.items()}

    def clone(self) -> "GaussianState":
        return GaussianState({k: wp.clone(v) for k, v in self._arrays.items()}, self.device)

    def replace(self, **fields) -> "GaussianState":
        """A new state sharing every array but the ones given (numpy/torch/Warp arrays of the same shape)."""
        arrays = dict(self._arrays)
        for name, value in fields.items():
            if name not in _FIELDS:
                raise ValueError(f"replace: unknown field {name!r}")
            old = arrays[name]
            if isinstance(value, wp.array):
                arr = value
            else:
                v = value.detach() if isinstance(value, torch.Tensor) else value
                if isinstance(v, torch.Tensor) and v.device.type == "cpu" and self.device.is_cpu:
                    v = v.contiguous()
                    arr = wp.from_torch(v, dtype=old.dtype) if name != "sh" else wp.from_torch(v)
                else:
                    arr = wp.array(np.ascontiguousarray(_to_np(v, name), dtype=_FIELDS[name][1]), dtype=old.dtype, device=self.device)
            if arr.shape != old.shape:
                raise ValueError(f"{name}: expected shape {old.shape}, got {arr.shape}")
            arrays[name] = arr
        return GaussianState(arrays, self.device)

    def subset(self, index) -> "GaussianState":
        """Gaussians selected by a boolean mask [N] or integer indices (copies)."""
        idx = np.asarray(index)
        if idx.dtype == bool:
            if idx.shape != (self.count,):
                raise ValueError(f"index: boolean mask must have shape [{self.count}], got {idx.shape}")
            idx = np.nonzero(idx)[0]
        data = {k: v[idx] for k, v in self.numpy().items()}
        return GaussianState.from_numpy(**data, device=self.device, validate=False)

    def active_mask(self, t: float) -> np.ndarray:
        """Boolean [N]: Gaussians whose lifespan contains frame ``t``."""
        life = self._arrays["lifespan"].numpy()
        return (life[:, 0] <= t) & (t <= life[:, 1])

    def snapshot(self, t: float) -> "GaussianState":
        """The active Gaussians at frame ``t`` with their motion applied (module docstring); ``t_ref`` becomes t."""
        if not np.isfinite(t):
            raise ValueError(f"t: frame must be finite, got {t}")
        sub = self.subset(self.active_mask(t))
        if sub.count:
            wp.launch(_apply_twist_motion, dim=sub.count,
                      inputs=[sub.means, sub.rotations, sub.t_ref, sub.twist_fwd, sub.twist_bwd, float(t)],
                      device=sub.device)
            sub.t_ref.fill_(float(t))
        return sub

    def __repr__(self) -> str:
        n_static = int((self._arrays["object_id"].numpy() == STATIC_ID).sum())
        return f"GaussianState(count={self.count}, static={n_static}, sh_degree={self.sh_degree}, device={self.device})"


@wp.kernel
def _apply_twist_motion(
    means: wp.array(dtype=wp.vec3),
    rotations: wp.array(dtype=wp.vec4),
    t_ref: wp.array(dtype=wp.float32),
    twist_fwd: wp.array(dtype=vec6),
    twist_bwd: wp.array(dtype=vec6),
    t: wp.float32,
):
    i = wp.tid()
    dt = t - t_ref[i]
    xi = twist_fwd[i]
    if dt < 0.0:
        xi = twist_bwd[i]
        dt = -dt
    rho = wp.vec3(xi[0], xi[1], xi[2]) * dt
    omega = wp.vec3(xi[3], xi[4], xi[5]) * dt
    means[i] = means[i] + se3_exp_translation(rho, omega)
    q = wp.quat_from_matrix(so3_exp(omega))
    rotations[i] = quat_wp_to_wxyz(q * quat_wxyz_to_wp(rotations[i]))


# ---------------------------------------------------------------------------------------------- validation
def _to_np(x, name) -> np.ndarray:
    if isinstance(x, wp.array):
        return np.array(x.numpy(), copy=True)
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    try:
        return np.asarray(x)
    except Exception as exc:  # pragma: no cover - exotic input
        raise TypeError(f"{name}: cannot convert {type(x).__name__} to an array") from exc


def _validate(data: dict[str, np.ndarray]) -> None:
    n = data["means"].shape[0]
    for name, (tail, _, _) in _FIELDS.items():
        arr = data[name]
        if name == "sh":
            if arr.ndim != 3 or arr.shape[0] != n or arr.shape[2] != 3 or arr.shape[1] not in (1, 4, 9, 16):
                raise ValueError(f"sh: expected shape [{n}, K, 3] with K in (1, 4, 9, 16), got {list(arr.shape)}")
        elif arr.shape != (n, *tail):
            raise ValueError(f"{name}: expected shape {[n, *tail]}, got {list(arr.shape)}")
        if name in ("lifespan",):
            if np.isnan(arr).any():
                raise ValueError("lifespan: contains NaN")
        elif name != "object_id" and not np.isfinite(arr).all():
            bad = int(np.argwhere((~np.isfinite(arr.reshape(n, -1))).any(1))[0, 0]) if n else 0
            raise ValueError(f"{name}: contains NaN or inf (first at Gaussian {bad})")
    norms = np.linalg.norm(data["rotations"].astype(np.float64), axis=1)
    if n and (norms < 1e-8).any():
        raise ValueError(f"rotations: zero quaternion at Gaussian {int(np.argmax(norms < 1e-8))}")
    life = data["lifespan"]
    if n and (life[:, 0] > life[:, 1]).any():
        raise ValueError(f"lifespan: τ_start > τ_end at Gaussian {int(np.argmax(life[:, 0] > life[:, 1]))}")


# ---------------------------------------------------------------------------------------------- PLY I/O
_PLY_TYPES = {"float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8", "uchar": "u1", "uint8": "u1",
              "char": "i1", "int8": "i1", "short": "<i2", "int16": "<i2", "ushort": "<u2", "uint16": "<u2",
              "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4"}

# Extra per-Gaussian 4D properties written after the 3DGS ones when ``include_4d=True``. Viewers ignore them.
_PLY_4D = ["t_ref", "life_start", "life_end"] + [f"twist_fwd_{i}" for i in range(6)] + \
          [f"twist_bwd_{i}" for i in range(6)] + ["object_id"]


def _ply_property_names(k: int, include_4d: bool) -> list[str]:
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * (k - 1))]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    return names + (_PLY_4D if include_4d else [])


def write_ply(gaussians: GaussianState, path, *, include_4d: bool = False) -> Path:
    """Write the standard 3DGS binary PLY (x,y,z,nx,ny,nz,f_dc_0..2,f_rest_* channel-major,opacity,scale_0..2,
    rot_0..3 in w,x,y,z; all float32, pre-activation), atomically. ``include_4d`` appends the lifespan,
    reference time, twists and object id as extra float properties (common viewers ignore extra properties)."""
    path = Path(path)
    d = gaussians.numpy()
    n, k = d["means"].shape[0], d["sh"].shape[1]
    cols = [d["means"], np.zeros((n, 3), np.float32), d["sh"][:, 0, :]]
    # f_rest is channel-major: all coefficients 1..K-1 of red, then green, then blue.
    cols.append(d["sh"][:, 1:, :].transpose(0, 2, 1).reshape(n, 3 * (k - 1)))
    cols += [d["opacity_logits"][:, None], d["log_scales"], d["rotations"]]
    if include_4d:
        cols += [d["t_ref"][:, None], d["lifespan"], d["twist_fwd"], d["twist_bwd"], d["object_id"][:, None].astype(np.float32)]
    body = np.ascontiguousarray(np.concatenate(cols, axis=1).astype("<f4"))
    names = _ply_property_names(k, include_4d)
    assert body.shape[1] == len(names)
    header = "ply\nformat binary_little_endian 1.0\n" + f"element vertex {n}\n" + \
        "".join(f"property float {p}\n" for p in names) + "end_header\n"
    _atomic_write(path, header.encode("ascii") + body.tobytes())
    return path


def read_ply(path, *, device=None) -> GaussianState:
    """Read a 3DGS binary little-endian PLY (as written by 3DGS, gsplat, :func:`write_ply`).

    A file without any 4D property gets the static defaults; one with only some of them is refused (it would
    silently lose its 4D data).  Raises ``ValueError`` naming the file for a malformed header, missing
    properties, a body whose length is not exactly the header's (vertex count × record size: a property
    missing from the header or a wrong count would misalign or truncate the data), or an ``object_id`` that is
    not an exact integer in −1…2²⁴ (float32 stores integers exactly up to 2²⁴).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such PLY file")
    raw = path.read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply\n") or end < 0:
        raise ValueError(f"{path}: not a PLY file (missing 'ply' magic or 'end_header')")
    header = raw[:end].decode("ascii", errors="replace").splitlines()
    fmt, count, props, in_vertex = None, None, [], False
    for lineno, line in enumerate(header, 1):
        tok = line.split()
        if not tok or tok[0] in ("ply", "comment", "obj_info"):
            continue
        if tok[0] == "format":
            fmt = tok[1] if len(tok) > 1 else None
        elif tok[0] == "element":
            in_vertex = len(tok) == 3 and tok[1] == "vertex"
            if in_vertex:
                try:
                    count = int(tok[2])
                except ValueError:
                    raise ValueError(f"{path}:{lineno}: bad vertex count {tok[2]!r}") from None
                if count < 0:
                    raise ValueError(f"{path}:{lineno}: negative vertex count {count}")
            elif count is not None:
                raise ValueError(f"{path}:{lineno}: elements after 'vertex' are not supported ({line!r})")
        elif tok[0] == "property" and in_vertex:
            if len(tok) != 3 or tok[1] not in _PLY_TYPES:
                raise ValueError(f"{path}:{lineno}: unsupported property line {line!r}")
            props.append((tok[2], _PLY_TYPES[tok[1]]))
    if fmt != "binary_little_endian":
        raise ValueError(f"{path}: only 'format binary_little_endian 1.0' is supported, got {fmt!r}")
    if count is None:
        raise ValueError(f"{path}: no 'element vertex' in the header")
    try:
        dtype = np.dtype(props)
    except ValueError as exc:   # e.g. a property named twice
        raise ValueError(f"{path}: bad vertex properties: {exc}") from None
    body = raw[end + len(b"end_header\n"):]
    if len(body) != count * dtype.itemsize:
        what = "truncated" if len(body) < count * dtype.itemsize else "body longer than the header says"
        raise ValueError(f"{path}: {what}: header declares {count} vertices × {dtype.itemsize} bytes "
                         f"({len(props)} properties) = {count * dtype.itemsize} bytes, body has {len(body)} bytes")
    rec = np.frombuffer(body, dtype=dtype, count=count)
    names = set(dtype.names)
    required = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
                "rot_0", "rot_1", "rot_2", "rot_3"]
    missing = [p for p in required if p not in names]
    if missing:
        raise ValueError(f"{path}: missing 3DGS properties {missing}")
    n_rest = sum(1 for p in names if p.startswith("f_rest_"))
    if n_rest % 3 or (n_rest // 3 + 1) not in (1, 4, 9, 16):
        raise ValueError(f"{path}: {n_rest} f_rest properties do not form an SH degree 0..3")
    k = n_rest // 3 + 1

    def cols(ps):
        return np.stack([rec[p].astype(np.float32) for p in ps], axis=1)

    sh = np.zeros((count, k, 3), np.float32)
    sh[:, 0, :] = cols(["f_dc_0", "f_dc_1", "f_dc_2"])
    if k > 1:
        sh[:, 1:, :] = cols([f"f_rest_{i}" for i in range(3 * (k - 1))]).reshape(count, 3, k - 1).transpose(0, 2, 1)
    fields = dict(means=cols(["x", "y", "z"]), rotations=cols(["rot_0", "rot_1", "rot_2", "rot_3"]),
                  log_scales=cols(["scale_0", "scale_1", "scale_2"]), opacity_logits=rec["opacity"].astype(np.float32),
                  sh=sh)
    present_4d = [p for p in _PLY_4D if p in names]
    if present_4d and len(present_4d) != len(_PLY_4D):
        raise ValueError(f"{path}: has 4D properties {present_4d[:3]}… but lacks "
                         f"{[p for p in _PLY_4D if p not in names]}; write all of them (write_ply include_4d=True)")
    if present_4d:
        fields.update(t_ref=rec["t_ref"].astype(np.float32), lifespan=cols(["life_start", "life_end"]),
                      twist_fwd=cols([f"twist_fwd_{i}" for i in range(6)]),
                      twist_bwd=cols([f"twist_bwd_{i}" for i in range(6)]),
                      object_id=_exact_object_ids(rec["object_id"], path))
    try:
        return GaussianState.from_numpy(**fields, device=device)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


_MAX_PLY_OBJECT_ID = 2**24   # float32 holds every integer up to here exactly


def _exact_object_ids(col: np.ndarray, path) -> np.ndarray:
    """The PLY ``object_id`` column (float or int) → int32, refusing NaN, fractions and ids beyond 2²⁴."""
    v = col.astype(np.float64)
    bad = ~np.isfinite(v) | (v != np.round(v)) | (v < STATIC_ID) | (v > _MAX_PLY_OBJECT_ID)
    if bad.any():
        i = int(np.nonzero(bad)[0][0])
        raise ValueError(f"{path}: object_id of vertex {i} is {col[i]!r}: need an exact integer in "
                         f"{STATIC_ID}…{_MAX_PLY_OBJECT_ID} ({int(bad.sum())} bad vertices)")
    return v.astype(np.int32)
