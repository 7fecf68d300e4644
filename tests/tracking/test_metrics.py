"""BOP pose errors vs scipy (Rotation for angles, cKDTree for ADD-S) and numpy."""
import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from dreamitate_jax.tracking.metrics import (add, add_s, heading_error_deg, pose_errors, rotation_error_deg,
                                             translation_error_mm)


def _poses(n, seed):
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    T[:, :3, 3] = rng.normal(size=(n, 3)) * 0.1
    return T


def test_rotation_translation_errors_vs_scipy():
    Te, Tg = _poses(16, 0), _poses(16, 1)
    Te[0] = Tg[0]  # zero error
    Te[1, :3, :3] = Tg[1, :3, :3] @ Rotation.from_rotvec([0, 0, np.pi - 1e-4]).as_matrix()  # near pi
    re = np.asarray(rotation_error_deg(jnp.asarray(Te, jnp.float32), jnp.asarray(Tg, jnp.float32)))
    ref = np.degrees((Rotation.from_matrix(Te[:, :3, :3]) * Rotation.from_matrix(Tg[:, :3, :3]).inv()).magnitude())
    np.testing.assert_allclose(re[2:], ref[2:], atol=2e-2)
    assert re[0] < 0.03 and abs(re[1] - 180.0) < 0.1
    te = np.asarray(translation_error_mm(jnp.asarray(Te), jnp.asarray(Tg)))
    np.testing.assert_allclose(te, 1000 * np.linalg.norm(Te[:, :3, 3] - Tg[:, :3, 3], axis=-1), rtol=1e-5)


def test_add_and_adds_vs_scipy_kdtree():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(1500, 3)) * np.array([0.06, 0.01, 0.01])
    Te, Tg = _poses(4, 2), _poses(4, 3)
    Te[:, :3, 3] = Tg[:, :3, 3] + 0.003  # small translation offsets
    Te[:, :3, :3] = Tg[:, :3, :3] @ Rotation.from_rotvec(rng.normal(size=(4, 3)) * 0.05).as_matrix()
    a = np.asarray(add(jnp.asarray(Te), jnp.asarray(Tg), pts))
    s = np.asarray(jax.jit(lambda a, b: add_s(a, b, pts, chunk=400))(jnp.asarray(Te), jnp.asarray(Tg)))
    for i in range(4):
        pe = pts @ Te[i, :3, :3].T + Te[i, :3, 3]
        pg = pts @ Tg[i, :3, :3].T + Tg[i, :3, 3]
        np.testing.assert_allclose(a[i], np.linalg.norm(pe - pg, axis=-1).mean(), rtol=1e-4)
        d, _ = cKDTree(pe).query(pg, k=1)  # BOP adi: nearest estimated point for each gt point
        np.testing.assert_allclose(s[i], d.mean(), rtol=1e-3, atol=1e-7)
    assert np.all(s <= a + 1e-7)
    # a symmetric object (a ring) rotated about its axis: ADD-S ~ 0, ADD large
    th = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    ring = np.stack([0.05 * np.cos(th), 0.05 * np.sin(th), np.zeros_like(th)], -1)
    Tr = np.eye(4)
    Tr[:3, :3] = Rotation.from_rotvec([0, 0, 0.7]).as_matrix()
    e = jax.jit(pose_errors)(jnp.asarray(Tr, jnp.float32), jnp.eye(4), jnp.asarray(ring, jnp.float32))
    assert float(e["adds_mm"]) < 0.25 and float(e["add_mm"]) > 30.0
    assert abs(float(e["re_deg"]) - np.degrees(0.7)) < 1e-3


def test_adds_far_from_the_origin_vs_scipy_kdtree():
    """ADD-S does not lose precision with the object far from the frame's origin (camera-frame
    poses are ~1 m away; here up to 20 m, where |q|^2 - 2 q.p + |p|^2 in f32 is off by
    centimetres), for a small error and for a symmetric flip of a box's samples."""
    rng = np.random.default_rng(4)
    pts = rng.uniform(-1, 1, size=(1200, 3)) * np.array([0.06, 0.03, 0.09])
    for z in (0.8, 20.0):
        Tg = np.eye(4)
        Tg[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
        Tg[:3, 3] = [0.05, -0.02, z]
        for dR in (Rotation.from_rotvec([0.0, 0.01, 0.0]), Rotation.from_rotvec([0.0, 0.0, np.pi])):
            Te = Tg.copy()
            Te[:3, :3] = Tg[:3, :3] @ dR.as_matrix()
            Te[:3, 3] += 4e-4
            s = float(add_s(jnp.asarray(Te, jnp.float32), jnp.asarray(Tg, jnp.float32), pts))
            pe = pts @ Te[:3, :3].T + Te[:3, 3]
            pg = pts @ Tg[:3, :3].T + Tg[:3, 3]
            ref = cKDTree(pe).query(pg, k=1)[0].mean()
            assert abs(s - ref) < 2e-5 + 1e-3 * ref, (z, s, ref)  # float32 coordinates at z: ulp ~ z * 6e-8


def test_heading_error_of_an_axis_down_tool_vs_its_yaw():
    """A tool held axis-down (scipy: intrinsic Z then X by 180 deg) with yaw psi; the estimate
    has yaw psi + delta and a small tilt, which does not change the heading's angle much.
    Reference: the wrapped yaw difference, and with a 180-deg symmetry min(|d|, 180 - |d|)."""
    rng = np.random.default_rng(0)
    psi = rng.uniform(-180, 180, 64)
    delta = rng.uniform(-179, 179, 64)
    Tg = np.tile(np.eye(4), (64, 1, 1))
    Te = Tg.copy()
    Tg[:, :3, :3] = Rotation.from_euler("ZX", np.c_[psi, np.full(64, 180.0)], degrees=True).as_matrix()
    Te[:, :3, :3] = Rotation.from_euler("ZX", np.c_[psi + delta, np.full(64, 180.0)], degrees=True).as_matrix()
    np.testing.assert_allclose(heading_error_deg(Te, Tg), np.abs(delta), atol=1e-6)
    flip = np.stack([np.eye(3), np.diag([-1.0, -1.0, 1.0])])  # 180 deg about the tool's z
    np.testing.assert_allclose(heading_error_deg(Te, Tg, flip), np.minimum(np.abs(delta), 180 - np.abs(delta)),
                               atol=1e-6)
    # a 3-deg tilt about the tool's x keeps the heading of x exactly
    Te[:, :3, :3] = Te[:, :3, :3] @ Rotation.from_rotvec([np.radians(3.0), 0, 0]).as_matrix()
    np.testing.assert_allclose(heading_error_deg(Te, Tg), np.abs(delta), atol=1e-6)
