"""Procedural street layout, actor motion profiles and the Newton model of a synthetic driving sequence.

Everything here lives in the **road frame** (Newton's Z-up world): x along the main road (the ego drives
towards +x), y to the left, z up, ground at z = 0, metres. Object-local frames of this module ("Newton object
frames") are x forward, y left, z up with the origin at the bottom centre of the object's box; the public
module :mod:`wamwarp.data.synthetic` converts them to the KITTI box convention and the sequence world frame.

Layout (y bands, mirrored on both sides): lanes 3.5 m wide at |y| < 7 (ego direction on y < 0), a bike lane
7–8.5 m, a parking strip 8.5–10.7 m, a 0.15 m kerb 10.7–11 m, sidewalk 11–14.5 m, buildings from 15 m. One cross street (12 m wide) cuts
the blocks at ``x = layout.x_intersection``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

LANE_W = 3.5
BIKE_OUT = 8.5           # bike lane 7–8.5 m (cyclists ride at |y| = BIKE_Y)
BIKE_Y = 7.75
ROAD_HALF = 10.7         # lanes + bike lane + parking strip
KERB_OUT = 11.0
WALK_OUT = 14.5
BUILD_IN = 15.0
POLE_Y = KERB_OUT + 0.35     # street lights and signs
TREE_Y = KERB_OUT + 0.7
WALK_Y = (KERB_OUT + 1.3, WALK_OUT - 0.6)   # pedestrians, clear of poles and trunks
KERB_H = 0.15
CROSS_HALF = 6.0         # half width of the cross street
CAM_HEIGHT = 1.65        # KITTI camera height above the road (m)
DT = 0.1                 # KITTI frame period (10 Hz)
EGO_FOOTPRINT = (-2.7, 1.8, 0.95)   # ego car extent behind/ahead of the camera and half width (m)

CATEGORY_DIMS = {        # nominal (h, w, l) metres, KITTI-like means
    "Car": (1.52, 1.70, 4.10),
    "Van": (2.10, 1.90, 5.00),
    "Truck": (3.20, 2.50, 9.00),
    "Cyclist": (1.75, 0.60, 1.80),
    "Pedestrian": (1.75, 0.60, 0.80),
}

CAR_PAINTS = [(0.75, 0.08, 0.08), (0.10, 0.25, 0.65), (0.85, 0.85, 0.82), (0.12, 0.12, 0.13), (0.55, 0.57, 0.60),
              (0.10, 0.45, 0.20), (0.90, 0.60, 0.10), (0.35, 0.20, 0.45), (0.60, 0.75, 0.90), (0.45, 0.28, 0.15)]
CLOTHES = [(0.15, 0.2, 0.5), (0.6, 0.1, 0.1), (0.1, 0.1, 0.1), (0.85, 0.8, 0.3), (0.2, 0.5, 0.3), (0.9, 0.9, 0.9),
           (0.5, 0.3, 0.6), (0.3, 0.3, 0.35)]
SKIN = [(0.93, 0.76, 0.62), (0.72, 0.52, 0.38), (0.45, 0.30, 0.20), (0.98, 0.85, 0.72)]


# ================================================================================================ textures
def smooth_noise(rng: np.random.Generator, size: int, feature_px: float, channels: int = 1) -> np.ndarray:
    """Periodic (tileable) band-limited noise ``[size, size, channels]`` in [0, 1]: white noise low-passed with
    a Gaussian of ``feature_px`` texels in the Fourier domain, so WRAP sampling has no seams and texels never
    alias into single-pixel speckle."""
    f = np.fft.fftfreq(size)
    g = np.exp(-0.5 * (np.hypot(*np.meshgrid(f, f)) * feature_px * 2 * math.pi / 4) ** 2)
    out = np.empty((size, size, channels))
    for c in range(channels):
        n = np.real(np.fft.ifft2(np.fft.fft2(rng.standard_normal((size, size))) * g))
        out[..., c] = (n - n.min()) / max(n.max() - n.min(), 1e-9)
    return out


def _wrap_blur(img: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian blur of a tileable texture (periodic in both axes), so hard edges stay band-limited."""
    f = np.fft.fftfreq(img.shape[0])
    g = np.exp(-0.5 * (np.hypot(*np.meshgrid(f, f)) * 2 * math.pi * sigma_px) ** 2)
    return np.stack([np.real(np.fft.ifft2(np.fft.fft2(img[..., c]) * g)) for c in range(img.shape[2])], -1)


def _u8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


def make_textures(rng: np.random.Generator) -> dict[str, tuple[np.ndarray, float]]:
    """Named RGB textures ``uint8 [S, S, 3]`` with the metres one texture tile covers."""
    tex: dict[str, tuple[np.ndarray, float]] = {}
    S = 128
    # asphalt: grey with blotches and fine grain
    n1 = smooth_noise(rng, S, 10.0)
    n2 = smooth_noise(rng, S, 2.5)
    a = 0.30 + 0.22 * n1 + 0.12 * n2
    tex["asphalt"] = (_u8(np.repeat(a, 3, axis=2) * np.array([1.0, 1.0, 1.04])), 8.0)
    # paving slabs: large tiles with soft joints, slight per-tile tint
    y, x = np.mgrid[0:S, 0:S] / S * 4.0
    joint = np.minimum(np.abs(x - np.round(x)), np.abs(y - np.round(y)))
    tile_tint = rng.uniform(0.85, 1.1, size=(4, 4))[np.minimum(y.astype(int), 3), np.minimum(x.astype(int), 3)]
    base = (0.62 + 0.15 * smooth_noise(rng, S, 6.0)[..., 0]) * tile_tint
    base = base * (0.75 + 0.25 * np.clip(joint / 0.06, 0, 1))
    tex["paving"] = (_u8(np.stack([base * 1.02, base, base * 0.93], -1)), 4.8)
    # grass verge / tree canopy
    g = smooth_noise(rng, S, 4.0, 2)
    tex["foliage"] = (_u8(np.stack([0.15 + 0.2 * g[..., 0], 0.35 + 0.3 * g[..., 1], 0.1 + 0.1 * g[..., 0]], -1)), 3.0)
    # facades: wall noise with a window grid (one tile = one 3 m bay × one 3 m storey)
    for k in range(4):
        wall_col = np.array(rng.uniform([0.45, 0.35, 0.30], [0.95, 0.85, 0.75]))
        wall = (0.8 + 0.2 * smooth_noise(rng, S, 8.0)) * wall_col
        yy, xx = np.mgrid[0:S, 0:S] / S
        win = (np.abs(xx - 0.5) < 0.22 + 0.08 * (k % 2)) & (yy > 0.25) & (yy < 0.75)
        frame = (np.abs(xx - 0.5) < 0.26 + 0.08 * (k % 2)) & (yy > 0.21) & (yy < 0.79)
        glass = np.array([0.12, 0.16, 0.22]) + 0.25 * smooth_noise(rng, S, 12.0) * np.array([0.6, 0.8, 1.0])
        img = np.where(frame[..., None], np.array([0.85, 0.85, 0.82]), wall)
        img = np.where(win[..., None], glass, img)
        tex[f"facade{k}"] = (_u8(_wrap_blur(img, 1.5)), 3.0)
    # subtle paint mottling for vehicles (multiplies the shape colour)
    m = 0.78 + 0.22 * smooth_noise(rng, 64, 5.0)
    tex["paint"] = (_u8(np.repeat(m, 3, axis=2)), 1.5)
    return tex


# ================================================================================================ geometry
def box_mesh_arrays(half: np.ndarray, tile_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A box ``[-half, half]`` as 24 vertices / 12 outward-facing triangles with UVs = face coordinates in
    metres divided by ``tile_m`` (so a texture tile covers ``tile_m`` metres on every face)."""
    verts, uvs, idx = [], [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            n = np.zeros(3)
            n[axis] = sign
            a_ax, b_ax = (axis + 1) % 3, (axis + 2) % 3
            a = np.zeros(3)
            a[a_ax] = 1.0
            b = np.zeros(3)
            b[b_ax] = 1.0
            if sign < 0:
                a, b, a_ax, b_ax = b, a, b_ax, a_ax   # keep a × b = n (counter-clockwise seen from outside)
            base = len(verts)
            for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = n * half + sa * a * half + sb * b * half
                verts.append(p)
                uvs.append((sa * half[a_ax] / tile_m, sb * half[b_ax] / tile_m))
            idx += [base, base + 1, base + 2, base, base + 2, base + 3]
    return np.asarray(verts, np.float32), np.asarray(idx, np.int32), np.asarray(uvs, np.float32)


def rot_z(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def rot_y(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_x(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def transform(R: np.ndarray | None = None, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


@dataclass
class ShapeSpec:
    """One render primitive in its part's frame: ``kind`` box (``size`` = half extents), cylinder (``size`` =
    radius, half height; axis = local z), sphere (``size`` = radius); ``texture`` names a texture (boxes only,
    rendered as a UV-mapped mesh)."""

    kind: str
    pose: np.ndarray              # [4, 4] part_from_shape
    size: tuple
    color: tuple
    texture: str | None = None


def _box(center, half, color, R=None, texture=None) -> ShapeSpec:
    return ShapeSpec("box", transform(R, center), tuple(float(h) for h in half), tuple(color), texture)


def _cyl_y(center, radius, half_len, color) -> ShapeSpec:
    """Cylinder whose axis is the part's y axis (wheels)."""
    return ShapeSpec("cylinder", transform(rot_x(math.pi / 2), center), (radius, half_len), tuple(color))


def _sphere(center, radius, color) -> ShapeSpec:
    return ShapeSpec("sphere", transform(None, center), (radius,), tuple(color))


# ================================================================================================ actors
@dataclass
class Actor:
    """One labelled object. Poses are road_from_object (Newton object frame) ``[F, 4, 4]``; parts have poses
    relative to the object, ``object_from_part [F, P, 4, 4]``, and their own shapes."""

    track_id: int
    category: str
    dims: tuple[float, float, float]          # (h, w, l) metres
    moving: bool
    profile: str
    poses: np.ndarray                          # [F, 4, 4] road_from_object
    part_names: list[str]
    part_shapes: list[list[ShapeSpec]]
    object_from_part: np.ndarray               # [F, P, 4, 4]


def vehicle_shapes(category: str, dims, rng: np.random.Generator) -> list[ShapeSpec]:
    """Boxes and wheels of a car / van / truck inside its (h, w, l) box, origin bottom centre, x forward."""
    h, w, l = dims
    paint = CAR_PAINTS[rng.integers(len(CAR_PAINTS))]
    paint = tuple(float(np.clip(c * rng.uniform(0.85, 1.15), 0, 1)) for c in paint)
    glass = (0.10, 0.13, 0.17)
    dark = (0.06, 0.06, 0.06)
    grey = (0.25, 0.25, 0.27)
    out: list[ShapeSpec] = []
    r = 0.31 if category == "Car" else (0.36 if category == "Van" else 0.48)
    clear = 0.04
    if category == "Truck":
        cab_len = 2.2
        out.append(_box((l / 2 - cab_len / 2, 0, r + 0.2 + (0.75 * h - r - 0.2) / 2),
                        (cab_len / 2, w / 2 - 0.02, (0.75 * h - r - 0.2) / 2), paint, texture="paint"))
        out.append(_box((l / 2 - 0.03, 0, 0.62 * h), (0.03, w / 2 - 0.15, 0.09 * h), glass))   # windscreen
        box_len = l - cab_len - 0.3
        out.append(_box((-l / 2 + box_len / 2, 0, 0.95 + (h - 0.95) / 2), (box_len / 2, w / 2, (h - 0.95) / 2),
                        CAR_PAINTS[rng.integers(len(CAR_PAINTS))], texture="paint"))
        out.append(_box((-0.3, 0, r + 0.1), (l / 2 - 0.4, w / 2 - 0.3, 0.12), dark))              # chassis
        axles = [l / 2 - 1.3, -l / 2 + 2.2, -l / 2 + 1.2]
    else:
        low_top = 0.58 * h if category == "Car" else 0.45 * h
        out.append(_box((0, 0, (r * 0.8 + low_top) / 2), (l / 2, w / 2 - clear, (low_top - r * 0.8) / 2), paint,
                        texture="paint"))
        if category == "Car":
            cab_x0, cab_x1, cab_hw = -0.33 * l, 0.18 * l, 0.42 * w
        else:
            cab_x0, cab_x1, cab_hw = -0.5 * l, 0.30 * l, w / 2 - clear
        out.append(_box(((cab_x0 + cab_x1) / 2, 0, (low_top + h) / 2),
                        ((cab_x1 - cab_x0) / 2, cab_hw, (h - low_top) / 2), paint, texture="paint"))
        # windows: slightly proud of the cabin so the paint does not z-fight
        wz = (low_top + h) / 2 + 0.02
        whh = (h - low_top) / 2 * 0.62
        out.append(_box((cab_x1 + 0.01, 0, wz), (0.02, 0.36 * w, whh), glass))                      # windscreen
        out.append(_box((cab_x0 - 0.01 if category == "Car" else cab_x0 + 0.02, 0, wz), (0.02, 0.34 * w, whh), glass))
        side_y = (0.42 * w if category == "Car" else w / 2 - clear) + 0.01
        for sy in (-1, 1):
            out.append(_box(((cab_x0 + cab_x1) / 2, sy * side_y, wz), ((cab_x1 - cab_x0) / 2 * 0.8, 0.012, whh), glass))
        axles = [0.33 * l, -0.32 * l]
    # lights and bumpers
    lz = 0.5 * r + 0.45 if category != "Truck" else r + 0.45
    for sy in (-1, 1):
        out.append(_box((l / 2 - 0.02, sy * (w / 2 - 0.25), lz), (0.02, 0.14, 0.06), (0.95, 0.92, 0.75)))
        out.append(_box((-l / 2 + 0.02, sy * (w / 2 - 0.22), lz), (0.02, 0.12, 0.07), (0.75, 0.05, 0.05)))
    out.append(_box((l / 2 - 0.06, 0, r * 0.8 + 0.05), (0.06, w / 2 - clear - 0.01, 0.07), grey))
    out.append(_box((-l / 2 + 0.06, 0, r * 0.8 + 0.05), (0.06, w / 2 - clear - 0.01, 0.07), grey))
    for ax in axles:
        for sy in (-1, 1):
            out.append(_cyl_y((ax, sy * (w / 2 - 0.13), r), r, 0.11, dark))
            out.append(_cyl_y((ax, sy * (w / 2 - 0.018), r), 0.55 * r, 0.004, (0.7, 0.7, 0.72)))  # hub cap
    return out


STRIDE_M = 1.5                              # pedestrians: one gait cycle per 1.5 m walked
CYCLIST_HIP = np.array([-0.22, 0.0, 0.98])  # rider's hip in the cyclist's object frame (x forward, z up)
CYCLIST_CRANK = np.array([-0.10, 0.36])     # bottom bracket (x, z)
CRANK_M, CYCLIST_SEGMENT = 0.17, 0.41       # crank arm; thigh = shin length
WHEEL_R, GEAR = 0.34, 2.2                   # the crank turns 1/GEAR as fast as the wheels


def pedestrian_parts(dims, rng) -> tuple[list[str], list[list[ShapeSpec]], dict]:
    """Torso(+head), two thighs swinging about the hips with a shin each bending at the knee, two arms swinging
    about the shoulders. The knees make the gait phase visible in one pose (the swinging leg is the bent one),
    as in a real walk; with straight legs sin φ would show but not the sign of cos φ."""
    h, w, l = dims
    shirt = CLOTHES[rng.integers(len(CLOTHES))]
    trousers = CLOTHES[rng.integers(len(CLOTHES))]
    skin = SKIN[rng.integers(len(SKIN))]
    hip_z, shoulder_z = 0.50 * h, 0.80 * h
    head_r = 0.065 * h
    torso = [_box((0, 0, (hip_z + shoulder_z) / 2 + 0.02), (0.11, 0.19, (shoulder_z - hip_z) / 2 + 0.03), shirt),
             _sphere((0, 0, h - head_r), head_r, skin),
             _box((0, 0, shoulder_z + 0.05), (0.05, 0.05, 0.05), skin)]
    seg = hip_z / 2   # thigh = shin length
    limb = lambda length, half_w, col: [_box((0, 0, -length / 2), (half_w, half_w, length / 2), col)]  # noqa: E731
    arm_len = shoulder_z - hip_z + 0.1
    joints = {"leg_left": (0, 0.1, hip_z), "leg_right": (0, -0.1, hip_z),
              "arm_left": (0, 0.23, shoulder_z), "arm_right": (0, -0.23, shoulder_z),
              "shin_left": ("leg_left", (0, 0, -seg)), "shin_right": ("leg_right", (0, 0, -seg))}
    names = ["torso", "leg_left", "leg_right", "arm_left", "arm_right", "shin_left", "shin_right"]
    shapes = [torso, limb(seg, 0.075, trousers), limb(seg, 0.075, trousers), limb(arm_len, 0.04, shirt),
              limb(arm_len, 0.04, shirt), limb(seg, 0.07, trousers), limb(seg, 0.07, trousers)]
    return names, shapes, joints


def cyclist_parts(dims, rng) -> tuple[list[str], list[list[ShapeSpec]], dict]:
    """Bicycle frame with the rider's torso and head, two spoked wheels spinning, two pedalling legs."""
    h, w, l = dims
    r = WHEEL_R
    frame_col = CAR_PAINTS[rng.integers(len(CAR_PAINTS))]
    shirt = CLOTHES[rng.integers(len(CLOTHES))]
    trousers = CLOTHES[rng.integers(len(CLOTHES))]
    skin = SKIN[rng.integers(len(SKIN))]
    ax = l / 2 - r - 0.02
    hip = CYCLIST_HIP
    frame = [
        _box((0.0, 0, 0.62), (0.30, 0.02, 0.02), frame_col, R=rot_y(0.15)),        # top tube
        _box((0.05, 0, 0.48), (0.34, 0.02, 0.02), frame_col, R=rot_y(0.75)),       # down tube
        _box((-0.22, 0, 0.62), (0.02, 0.02, 0.25), frame_col, R=rot_y(-0.2)),      # seat tube
        _box((-ax / 2 - 0.1, 0, r + 0.02), (ax / 2, 0.02, 0.02), frame_col),       # chain stay
        _box((ax - 0.05, 0, 0.66), (0.02, 0.02, 0.30), frame_col, R=rot_y(-0.3)),  # fork
        _box((ax - 0.15, 0, 0.98), (0.03, 0.26, 0.02), (0.1, 0.1, 0.1)),           # handlebar
        _box((-0.24, 0, 0.90), (0.12, 0.06, 0.03), (0.1, 0.1, 0.1)),               # saddle
        _box((0.02, 0, 1.22), (0.12, 0.17, 0.26), shirt, R=rot_y(0.65)),           # torso leaning forward
        _sphere((0.24, 0, h - 0.115), 0.115, skin),                               # head
        _box((0.26, 0.16, 1.12), (0.22, 0.04, 0.04), shirt, R=rot_y(0.55)),        # arms to the bar
        _box((0.26, -0.16, 1.12), (0.22, 0.04, 0.04), shirt, R=rot_y(0.55)),
    ]
    spoke = (0.75, 0.75, 0.78)

    def wheel():
        return [_cyl_y((0, 0, 0), r, 0.02, (0.05, 0.05, 0.05)),
                _box((0, 0, 0), (r * 0.8, 0.025, 0.015), spoke), _box((0, 0, 0), (0.015, 0.025, r * 0.8), spoke)]

    seg = CYCLIST_SEGMENT
    leg = lambda: [_box((0, 0, -seg / 2), (0.07, 0.07, seg / 2), trousers)]  # noqa: E731
    joints = {"wheel_front": (ax, 0, r), "wheel_rear": (-ax, 0, r),
              "leg_left": (hip[0], 0.12, hip[2]), "leg_right": (hip[0], -0.12, hip[2]),
              "shin_left": ("leg_left", (0, 0, -seg)), "shin_right": ("leg_right", (0, 0, -seg))}
    names = ["frame", "wheel_front", "wheel_rear", "leg_left", "leg_right", "shin_left", "shin_right"]
    return names, [frame, wheel(), wheel(), leg(), leg(), leg(), leg()], joints


# ================================================================================================ motion
def _integrate_speed(v0: float, accel_fn, t: np.ndarray) -> np.ndarray:
    """Arc length s(t) ``[T]`` from a speed profile (speed clamped ≥ 0), fine explicit integration."""
    sub = 20
    tf = np.linspace(0.0, t[-1], (len(t) - 1) * sub + 1) if len(t) > 1 else np.zeros(1)
    v = np.maximum(v0 + np.concatenate([[0.0], np.cumsum(accel_fn(tf[:-1]) * np.diff(tf))]), 0.0)
    v = np.minimum(v, 20.0)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(tf))])
    return s[::sub]


def _heading_from_path(xy: np.ndarray, fallback: float) -> np.ndarray:
    """Yaw ``[T]`` of a sampled path's tangent; frames without motion keep the previous heading."""
    T = len(xy)
    yaw = np.full(T, fallback, dtype=np.float64)
    d = np.gradient(xy, axis=0) if T > 1 else np.zeros((1, 2))
    last = fallback
    for k in range(T):
        if np.hypot(*d[k]) > 1e-4:
            last = math.atan2(d[k, 1], d[k, 0])
        yaw[k] = last
    return yaw


def planar_poses(x, y, yaw, z=0.0) -> np.ndarray:
    """Road-frame poses ``[T, 4, 4]`` from x, y, yaw ``[T]`` at height z (scalar or ``[T]``; 0 = road)."""
    T = len(x)
    P = np.tile(np.eye(4), (T, 1, 1))
    c, s = np.cos(yaw), np.sin(yaw)
    P[:, 0, 0], P[:, 0, 1], P[:, 1, 0], P[:, 1, 1] = c, -s, s, c
    P[:, 0, 3], P[:, 1, 3], P[:, 2, 3] = x, y, z
    return P


@dataclass
class Layout:
    x_min: float
    x_max: float
    x_intersection: float
    ego_xy: np.ndarray = field(default=None)    # [F, 2]
    ego_yaw: np.ndarray = field(default=None)   # [F]


def ego_motion(rng, frames: int, speed_range) -> tuple[np.ndarray, np.ndarray, str]:
    """Ego camera path on the ground (camera position x, y ``[F, 2]``, yaw ``[F]``) and its profile name."""
    t = np.arange(frames) * DT
    v0 = rng.uniform(*speed_range)
    kind = rng.choice(["cruise", "accelerate", "brake", "lane_change"], p=[0.35, 0.2, 0.2, 0.25])
    t0 = rng.uniform(0.2, 0.5) * max(t[-1], DT)
    acc = {"accelerate": rng.uniform(0.5, 1.5), "brake": -rng.uniform(0.8, 2.0)}.get(kind, 0.0)
    s = _integrate_speed(v0, lambda tt: np.where(tt > t0, acc, 0.0), t)
    lane = -LANE_W / 2 if rng.random() < 0.5 else -1.5 * LANE_W
    y = np.full(frames, lane)
    if kind == "lane_change":
        dur = rng.uniform(3.0, 5.0)
        target = -1.5 * LANE_W if lane > -LANE_W else -LANE_W / 2
        y = lane + (target - lane) * _smoothstep((t - t0) / dur)
    xy = np.stack([s, y], -1)
    return xy, _heading_from_path(xy, 0.0), str(kind)


def _smoothstep(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


def vehicle_motion(rng, frames: int, layout: Layout, ego_x0: float, ego_speed: float):
    """A moving vehicle: lane, start position, and one of the profiles cruise / accelerate / brake /
    lane_change / turn. Returns (x, y, yaw ``[F]``, profile)."""
    t = np.arange(frames) * DT
    T = max(t[-1], DT)
    lane_idx = int(rng.integers(4))                       # 0,1: ego direction (y<0); 2,3: oncoming
    direction = 1.0 if lane_idx < 2 else -1.0
    y_lane = [-LANE_W / 2, -1.5 * LANE_W, LANE_W / 2, 1.5 * LANE_W][lane_idx]
    kind = str(rng.choice(["cruise", "accelerate", "brake", "lane_change", "turn"], p=[0.35, 0.15, 0.15, 0.2, 0.15]))
    t0 = rng.uniform(0.0, 0.6) * T
    if direction > 0:
        v0 = float(np.clip(ego_speed + rng.normal(0, 2.0), 2.0, 16.0))
        x0 = ego_x0 + rng.uniform(8.0, 60.0) * (1 if rng.random() < 0.8 else -0.5)
    else:
        v0 = rng.uniform(5.0, 13.0)
        x0 = ego_x0 + rng.uniform(25.0, 70.0) + v0 * T * rng.uniform(0.2, 0.8)
    acc = {"accelerate": rng.uniform(0.8, 2.0), "brake": -rng.uniform(1.5, 3.5)}.get(kind, 0.0)
    if kind == "turn":
        # drive to the cross street, slow down and take a quarter circle into it
        xi = layout.x_intersection
        turn_left = bool(rng.random() < 0.5)
        side = 1.0 if turn_left else -1.0
        h0 = 0.0 if direction > 0 else math.pi
        h1 = h0 + side * math.pi / 2
        # right-hand traffic: the vehicle ends in the cross-street lane on the right of its new heading
        x_end = xi + (LANE_W / 2) * math.sin(h1)
        r_turn = rng.uniform(7.0, 10.0) if turn_left else rng.uniform(5.0, 7.5)
        v0 = rng.uniform(4.0, 7.0)
        s_turn_start = rng.uniform(0.1, 0.6) * v0 * T + 2.0
        x_turn_start = x_end - direction * r_turn
        x0 = x_turn_start - direction * s_turn_start
        s = _integrate_speed(v0, lambda tt: np.zeros_like(tt), t)
        path = _turn_path(x0, y_lane, direction, s_turn_start, r_turn, turn_left, s[-1] + 1.0)
        xy = np.stack([np.interp(s, path[:, 2], path[:, 0]), np.interp(s, path[:, 2], path[:, 1])], -1)
        return xy[:, 0], xy[:, 1], _heading_from_path(xy, 0.0 if direction > 0 else math.pi), "turn"
    s = _integrate_speed(v0, lambda tt: np.where(tt > t0, acc, 0.0), t)
    y = np.full(frames, y_lane)
    if kind == "lane_change":
        other = {0: 1, 1: 0, 2: 3, 3: 2}[lane_idx]
        y_target = [-LANE_W / 2, -1.5 * LANE_W, LANE_W / 2, 1.5 * LANE_W][other]
        y = y_lane + (y_target - y_lane) * _smoothstep((t - t0) / rng.uniform(2.5, 4.5))
    xy = np.stack([x0 + direction * s, y], -1)
    return xy[:, 0], xy[:, 1], _heading_from_path(xy, 0.0 if direction > 0 else math.pi), kind


def _turn_path(x0, y_lane, direction, s_straight, radius, turn_left, s_total) -> np.ndarray:
    """Dense polyline ``[N, 3]`` (x, y, arc length): straight, quarter circle, straight into the cross street."""
    ds = 0.05
    pts = []
    heading = 0.0 if direction > 0 else math.pi
    side = 1.0 if turn_left else -1.0
    s = 0.0
    x, y = x0, y_lane
    while s <= s_total + ds:
        pts.append((x, y, s))
        if s < s_straight or s > s_straight + radius * math.pi / 2:
            pass
        else:
            heading += side * ds / radius
        x += ds * math.cos(heading)
        y += ds * math.sin(heading)
        s += ds
    return np.asarray(pts)


def _walk_angles(phase: float, side: float) -> tuple[float, float, float]:
    """Thigh, knee and arm angles (rad, rot_y: positive = the limb's end moves backward) of a walker.

    The thigh swings ±0.32 sin φ; the knee flexes in the swing phase (the thigh moving forward, i.e.
    side·cos φ < 0), 0.05 rad in stance, up to 0.75 rad at mid-swing; the arm swings against the leg."""
    thigh = side * 0.32 * math.sin(phase)
    knee = 0.05 + 0.7 * max(0.0, -side * math.cos(phase)) ** 2
    arm = -side * 0.28 * math.sin(phase)
    return thigh, knee, arm


def _pedal_angles(crank: float) -> tuple[float, float]:
    """Thigh and knee angles (rad, rot_y convention) of a leg whose foot rides the pedal at crank angle c.

    Two-link inverse kinematics in the x-z plane: pedal = bracket + CRANK_M·(−sin c, −cos c) (c = 0 at the
    bottom, turning backward there as a forward-riding crank does), the knee in front of the hip–pedal line."""
    hip = CYCLIST_HIP[[0, 2]]
    pedal = CYCLIST_CRANK + CRANK_M * np.array([-math.sin(crank), -math.cos(crank)])
    d = pedal - hip
    dist = float(np.hypot(*d))
    L = CYCLIST_SEGMENT
    bend = math.acos(min(1.0, dist / (2 * L)))          # equal segments: angle between thigh and hip→pedal
    toward = math.atan2(-d[0], -d[1])                   # rot_y angle of the hip→pedal direction
    thigh = toward - bend
    return thigh, 2 * bend


def gait_poses(s: np.ndarray, part_names, joints, category: str) -> np.ndarray:
    """Per-part poses relative to the object ``[F, P, 4, 4]`` driven by the travelled distance s ``[F]`` (m).

    ``joints[name]`` is the joint's position in the object frame, or ``(parent, offset)`` for a part hanging
    from another part's frame (shins from thighs, at the knee); parents come before children in
    ``part_names``."""
    F, P = len(s), len(part_names)
    out = np.tile(np.eye(4), (F, P, 1, 1))
    index = {n: i for i, n in enumerate(part_names)}
    for f in range(F):
        if category == "Pedestrian":
            angles = {}
            for side_name, side in (("left", 1.0), ("right", -1.0)):
                thigh, knee, arm = _walk_angles(2 * math.pi * s[f] / STRIDE_M, side)
                angles.update({f"leg_{side_name}": thigh, f"shin_{side_name}": knee, f"arm_{side_name}": arm})
        else:  # cyclist
            crank = s[f] / WHEEL_R / GEAR
            angles = {"wheel_front": s[f] / WHEEL_R, "wheel_rear": s[f] / WHEEL_R}
            for side_name, off in (("left", 0.0), ("right", math.pi)):
                thigh, knee = _pedal_angles(crank + off)
                angles.update({f"leg_{side_name}": thigh, f"shin_{side_name}": knee})
        for p, name in enumerate(part_names):
            if name not in joints:
                continue
            j = joints[name]
            if isinstance(j[0], str):   # (parent, offset in the parent's frame)
                out[f, p] = out[f, index[j[0]]] @ transform(rot_y(angles[name]), j[1])
            else:
                out[f, p] = transform(rot_y(angles[name]), j)
    return out


# ================================================================================================ scene
@dataclass
class StaticScene:
    shapes: list[ShapeSpec]      # road frame (part = world)


def build_static(rng, layout: Layout) -> StaticScene:
    """Road, markings, kerbs, sidewalks, buildings, poles, trees and signs along [x_min, x_max]."""
    x0, x1, xi = layout.x_min, layout.x_max, layout.x_intersection
    L, cx = x1 - x0, (x0 + x1) / 2
    S: list[ShapeSpec] = []
    # road surface (top at z = 0) and the cross street
    S.append(_box((cx, 0, -0.1), (L / 2, ROAD_HALF, 0.1), (1, 1, 1), texture="asphalt"))
    S.append(_box((xi, 0, -0.101), (CROSS_HALF, 80.0, 0.1), (0.95, 0.95, 0.95), texture="asphalt"))
    white, yellow = (0.92, 0.92, 0.90), (0.90, 0.75, 0.20)
    mz, mh = 0.004, 0.004

    def outside_cross(a, b):
        return b < xi - CROSS_HALF or a > xi + CROSS_HALF

    # dashed lane lines at |y| = 3.5, double centre line, solid edge lines at |y| = 7
    for y_line in (-LANE_W, LANE_W):
        x = x0 + rng.uniform(0, 9)
        while x < x1:
            if outside_cross(x, x + 3):
                S.append(_box((x + 1.5, y_line, mz), (1.5, 0.075, mh), white))
            x += 9.0
    for seg in ((x0, xi - CROSS_HALF), (xi + CROSS_HALF, x1)):
        a, b = seg
        if b - a < 0.5:
            continue
        for y_line, col in ((0.12, yellow), (-0.12, yellow), (2 * LANE_W, white), (-2 * LANE_W, white),
                            (BIKE_OUT, white), (-BIKE_OUT, white)):
            S.append(_box(((a + b) / 2, y_line, mz), ((b - a) / 2, 0.07, mh), col))
    # zebra crossings on both sides of the intersection
    for k in range(9):
        for side in (-1, 1):
            S.append(_box((xi + side * (CROSS_HALF + 2.2), -8.0 + 2.0 * k, mz), (1.5, 0.25, mh), white))
    # kerbs, sidewalks, buildings, poles per side and block
    for side in (-1.0, 1.0):
        for a, b in ((x0, xi - CROSS_HALF), (xi + CROSS_HALF, x1)):
            if b - a < 1.0:
                continue
            m, hl = (a + b) / 2, (b - a) / 2
            S.append(_box((m, side * (ROAD_HALF + KERB_OUT) / 2, KERB_H / 2),
                          (hl, (KERB_OUT - ROAD_HALF) / 2, KERB_H / 2), (0.72, 0.72, 0.70)))
            S.append(_box((m, side * (KERB_OUT + WALK_OUT) / 2, KERB_H / 2 - 0.001),
                          (hl, (WALK_OUT - KERB_OUT) / 2, KERB_H / 2), (1, 1, 1), texture="paving"))
            S.append(_box((m, side * (WALK_OUT + BUILD_IN + 6) / 2, 0.05), (hl, (BUILD_IN + 6 - WALK_OUT) / 2, 0.05),
                          (1, 1, 1), texture="foliage"))
            # buildings: blocks of varied width, height and facade, small gaps between some
            x = a + rng.uniform(0.0, 2.0)
            while x < b - 3.0:
                bw = min(rng.uniform(8.0, 22.0), b - x)
                bh = rng.uniform(6.0, 18.0)
                depth = rng.uniform(6.0, 12.0)
                setback = BUILD_IN + rng.uniform(0.0, 1.5)
                S.append(_box((x + bw / 2, side * (setback + depth / 2), bh / 2), (bw / 2, depth / 2, bh / 2),
                              (1, 1, 1), texture=f"facade{rng.integers(4)}"))
                x += bw + (rng.uniform(1.0, 4.0) if rng.random() < 0.4 else 0.05)
            # street lights and trees on the sidewalk
            x = a + rng.uniform(2.0, 10.0)
            while x < b - 1.0:
                if rng.random() < 0.5:
                    S.append(ShapeSpec("cylinder", transform(None, (x, side * POLE_Y, 3.2)), (0.09, 3.2),
                                       (0.35, 0.36, 0.38)))
                    S.append(_box((x, side * (POLE_Y - 0.75), 6.35), (0.25, 0.8, 0.06), (0.35, 0.36, 0.38)))
                else:
                    S.append(ShapeSpec("cylinder", transform(None, (x, side * TREE_Y, 1.4)), (0.14, 1.4),
                                       (0.35, 0.24, 0.15)))
                    rr = rng.uniform(1.3, 2.0)
                    S.append(ShapeSpec("sphere", transform(None, (x, side * TREE_Y, 2.6 + rr)), (rr,),
                                       (0.35, 0.55, 0.25)))
                x += rng.uniform(9.0, 18.0)
    # a traffic sign and a bollard pair near the intersection
    for side in (-1.0, 1.0):
        S.append(ShapeSpec("cylinder", transform(None, (xi - side * (CROSS_HALF + 1.0), side * POLE_Y, 1.2)), (0.04, 1.2),
                           (0.6, 0.6, 0.6)))
        S.append(_box((xi - side * (CROSS_HALF + 1.0), side * POLE_Y, 2.6), (0.02, 0.35, 0.35), (0.85, 0.1, 0.1)))
        S.append(_box((xi - side * (CROSS_HALF + 1.0) - side * 0.025, side * POLE_Y, 2.6), (0.005, 0.25, 0.25),
                      (0.95, 0.95, 0.95)))
    return StaticScene(S)


# ================================================================================================ collisions
def _footprint_corners(x, y, yaw, l, w) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    pts = np.array([[l / 2, w / 2], [l / 2, -w / 2], [-l / 2, -w / 2], [-l / 2, w / 2]])
    return pts @ np.array([[c, s], [-s, c]]) + (x, y)


def _polys_overlap(A: np.ndarray, B: np.ndarray) -> bool:
    """Separating-axis test for two convex quads ``[4, 2]``."""
    for P in (A, B):
        for k in range(4):
            e = P[(k + 1) % 4] - P[k]
            n = np.array([-e[1], e[0]])
            pa, pb = A @ n, B @ n
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def footprints(x, y, yaw, l, w, margin: float) -> list[np.ndarray]:
    return [_footprint_corners(x[f], y[f], yaw[f], l + 2 * margin, w + 2 * margin) for f in range(len(x))]


def collides(fp_a: list[np.ndarray], fp_b: list[np.ndarray]) -> bool:
    for A, B in zip(fp_a, fp_b):
        if np.abs(A.mean(0) - B.mean(0)).max() > 15.0:
            continue
        if _polys_overlap(A, B):
            return True
    return False
