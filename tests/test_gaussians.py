"""GaussianState: construction checks, zero-copy views, snapshot(t) semantics, 3DGS PLY round trip."""

import numpy as np
import pytest
import torch

from wamwarp import se3
from wamwarp.gaussians import SH_C0, GaussianState, read_ply, rgb_to_sh_dc, write_ply


def _random_state(n=50, k=16, seed=0, with_4d=True):
    rng = np.random.default_rng(seed)
    kw = dict(
        means=rng.normal(size=(n, 3)).astype(np.float32),
        rotations=rng.normal(size=(n, 4)).astype(np.float32),
        log_scales=rng.normal(-3, 0.5, size=(n, 3)).astype(np.float32),
        opacity_logits=rng.normal(size=n).astype(np.float32),
        sh=rng.normal(size=(n, k, 3)).astype(np.float32),
    )
    if with_4d:
        start = rng.integers(0, 5, n).astype(np.float32)
        kw.update(lifespan=np.stack([start, start + rng.integers(0, 10, n)], 1).astype(np.float32),
                  t_ref=start + 1, twist_fwd=rng.normal(0, 0.1, (n, 6)).astype(np.float32),
                  twist_bwd=rng.normal(0, 0.1, (n, 6)).astype(np.float32),
                  object_id=rng.integers(-1, 4, n).astype(np.int32))
    return GaussianState.from_numpy(**kw)


def test_defaults_and_counts():
    g = GaussianState.from_numpy(means=np.zeros((3, 3)))
    d = g.numpy()
    assert g.count == 3 and g.sh_degree == 0
    assert np.array_equal(d["rotations"], np.tile([1, 0, 0, 0], (3, 1)))
    assert np.all(d["object_id"] == -1) and np.all(np.isinf(d["lifespan"]))
    assert SH_C0 * rgb_to_sh_dc(0.8) + 0.5 == pytest.approx(0.8)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(means=np.zeros((3, 2))), "means: expected shape"),
        (dict(means=np.zeros((3, 3)), rotations=np.zeros((3, 4))), "zero quaternion"),
        (dict(means=np.array([[0, 0, np.nan]] * 2)), "means: contains NaN"),
        (dict(means=np.zeros((2, 3)), sh=np.zeros((2, 5, 3))), "sh: expected shape"),
        (dict(means=np.zeros((2, 3)), opacity_logits=np.array([0.0, np.inf])), "opacity_logits: contains NaN or inf"),
        (dict(means=np.zeros((2, 3)), lifespan=np.array([[3, 1], [0, 1]])), "τ_start > τ_end"),
    ],
)
def test_bad_input_is_rejected_with_the_argument_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GaussianState.from_numpy(**kwargs)


def test_torch_views_are_zero_copy():
    g = _random_state()
    t = g.torch()
    t["means"][0, 0] = 123.0
    assert g.means.numpy()[0, 0] == 123.0
    assert t["sh"].shape == (50, 16, 3)


def test_snapshot_selects_active_and_applies_forward_and_backward_twists():
    means = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [5.0, 5.0, 5.0]], np.float32)
    fwd = np.array([[0.5, 0, 0, 0, 0.2, 0], [0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]], np.float32)
    bwd = np.array([[0, -1.0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]], np.float32)
    life = np.array([[0, 10], [0, 1], [4, 6]], np.float32)
    g = GaussianState.from_numpy(means=means, twist_fwd=fwd, twist_bwd=bwd, lifespan=life, t_ref=np.full(3, 2.0))
    # frame 5: Gaussian 1 has died, 2 is alive; Gaussian 0 moved by Exp(3·ξ⁺)
    s5 = g.snapshot(5)
    assert s5.count == 2
    T = se3.se3_exp(np.array([1.5, 0, 0, 0, 0.6, 0]))
    assert np.allclose(s5.means.numpy()[0], means[0] + T[:3, 3], atol=1e-5)
    q = se3.matrix_to_quat(T[:3, :3])
    assert np.allclose(s5.rotations.numpy()[0], q, atol=1e-6)
    assert np.allclose(s5.means.numpy()[1], means[2])
    assert np.all(s5.t_ref.numpy() == 5.0)
    # frame 0 (before t_ref = 2): backward twist ξ⁻ over 2 frames
    s0 = g.snapshot(0)
    assert s0.count == 2
    assert np.allclose(s0.means.numpy()[0], means[0] + [0, -2.0, 0], atol=1e-6)
    # at t_ref nothing moves and the input state is untouched
    assert np.array_equal(g.snapshot(2).means.numpy()[0], means[0])
    assert np.array_equal(g.means.numpy(), means)
    with pytest.raises(ValueError, match="t: frame must be finite"):
        g.snapshot(float("nan"))


def test_ply_round_trip_is_bit_exact(tmp_path):
    g = _random_state()
    p = write_ply(g, tmp_path / "g.ply", include_4d=True)
    h = read_ply(p)
    a, b = g.numpy(), h.numpy()
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    # standard layout only: 3DGS fields bit-exact, 4D fields default
    p2 = write_ply(g, tmp_path / "std.ply")
    c = read_ply(p2).numpy()
    for k in ("means", "rotations", "log_scales", "opacity_logits", "sh"):
        assert np.array_equal(a[k], c[k]), k


def test_ply_header_is_the_3dgs_layout(tmp_path):
    g = _random_state(n=2, k=4, with_4d=False)
    raw = write_ply(g, tmp_path / "g.ply").read_bytes()
    header = raw[: raw.index(b"end_header\n")].decode().splitlines()
    props = [line.split()[2] for line in header if line.startswith("property")]
    assert props == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(9)] + \
        ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    assert header[1] == "format binary_little_endian 1.0" and header[2] == "element vertex 2"
    # f_rest channel-major: f_rest_0..2 are red coefficients 1..3
    body = np.frombuffer(raw[raw.index(b"end_header\n") + 11:], dtype="<f4").reshape(2, -1)
    assert np.array_equal(body[:, 9:12], g.sh.numpy()[:, 1:, 0])


def test_ply_opens_in_newton_when_open3d_is_present(tmp_path):
    pytest.importorskip("open3d", reason="newton.Gaussian.create_from_ply needs open3d, not a dependency here")
    import newton

    g = _random_state(n=10, k=1, with_4d=False)
    ng = newton.Gaussian.create_from_ply(str(write_ply(g, tmp_path / "g.ply")))
    assert ng.count == 10


def test_bad_ply_files_raise_naming_the_file(tmp_path):
    g = _random_state(n=10, with_4d=False)
    p = write_ply(g, tmp_path / "g.ply")
    raw = p.read_bytes()
    (tmp_path / "trunc.ply").write_bytes(raw[:-7])
    with pytest.raises(ValueError, match=r"trunc\.ply: truncated"):
        read_ply(tmp_path / "trunc.ply")
    (tmp_path / "junk.ply").write_bytes(b"hello")
    with pytest.raises(ValueError, match=r"junk\.ply: not a PLY"):
        read_ply(tmp_path / "junk.ply")
    (tmp_path / "ascii.ply").write_bytes(raw.replace(b"binary_little_endian", b"ascii", 1))
    with pytest.raises(ValueError, match="binary_little_endian"):
        read_ply(tmp_path / "ascii.ply")
    (tmp_path / "noscale.ply").write_bytes(raw.replace(b"property float scale_2\n", b"property float other_2\n"))
    with pytest.raises(ValueError, match="missing 3DGS properties"):
        read_ply(tmp_path / "noscale.ply")
    with pytest.raises(FileNotFoundError, match="missing.ply"):
        read_ply(tmp_path / "missing.ply")


def test_write_ply_is_atomic(tmp_path, monkeypatch):
    g = _random_state(n=5, with_4d=False)
    target = tmp_path / "g.ply"
    target.write_bytes(b"previous")
    import wamwarp._io as io

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(io.os, "replace", boom)
    with pytest.raises(OSError):
        write_ply(g, target)
    assert target.read_bytes() == b"previous"
    assert [p.name for p in tmp_path.iterdir()] == ["g.ply"]


def test_subset_concat_and_replace():
    g = _random_state(n=20)
    a, b = g.subset(np.arange(5)), g.subset(np.arange(5, 20))
    c = GaussianState.concat([a, b])
    for k, v in g.numpy().items():
        assert np.array_equal(c.numpy()[k], v)
    r = g.replace(opacity_logits=torch.zeros(20))
    assert np.all(r.opacity_logits.numpy() == 0) and not np.all(g.opacity_logits.numpy() == 0)
    with pytest.raises(ValueError, match="opacity_logits: expected shape"):
        g.replace(opacity_logits=np.zeros(3, np.float32))


def test_snapshot_composes_motion_after_the_source_rotation():
    """rotation(t) = Exp(ω·dt) ⊗ r: with a non-identity source rotation r about another axis, the order matters
    (r ⊗ Exp(ω·dt) would pass a test that starts from the identity)."""
    Rx = se3.rot_x(torch.tensor(0.9, dtype=torch.float64)).numpy()
    r = se3.matrix_to_quat(Rx)
    omega = np.array([0.0, 0.0, 0.35])
    g = GaussianState.from_numpy(means=np.zeros((1, 3), np.float32), rotations=r[None].astype(np.float32),
                                 twist_fwd=np.concatenate([[0.0, 0.0, 0.0], omega])[None].astype(np.float32))
    got = g.snapshot(2.0).rotations.numpy()[0].astype(np.float64)
    R_motion = se3.so3_exp(2.0 * omega)
    want = se3.matrix_to_quat(R_motion @ Rx)
    wrong = se3.matrix_to_quat(Rx @ R_motion)
    assert min(np.abs(got - want).max(), np.abs(got + want).max()) < 1e-5
    assert min(np.abs(got - wrong).max(), np.abs(got + wrong).max()) > 1e-2
