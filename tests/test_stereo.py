"""stereo.py against cv2.triangulatePoints, the least-squares closed form, and ground-truth poses."""
import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dreamitate_jax import geometry as geo
from dreamitate_jax.camera import StereoRig
from dreamitate_jax.stereo import fuse_stereo_poses, triangulate_dlt, triangulate_midpoint


def test_dlt_vs_cv2():
    rig = StereoRig.paper_default()
    rng = np.random.default_rng(0)
    pw = np.stack([rng.uniform(-0.2, 0.2, 500), rng.uniform(-0.2, 0.2, 500), rng.uniform(0, 0.2, 500)], -1)
    P1 = np.asarray(rig.projection_matrix(1), np.float64)
    P2 = np.asarray(rig.projection_matrix(2), np.float64)
    x1 = np.asarray(rig.project(pw, 1), np.float64) + rng.normal(scale=1.0, size=(500, 2))  # noisy: not just the truth
    x2 = np.asarray(rig.project(pw, 2), np.float64) + rng.normal(scale=1.0, size=(500, 2))
    X = cv2.triangulatePoints(P1, P2, x1.T, x2.T)
    ref = (X[:3] / X[3]).T
    with jax.enable_x64(True):
        ours = np.asarray(triangulate_dlt(P1, P2, x1, x2))
    np.testing.assert_allclose(ours, ref, atol=1e-7)
    ours32 = np.asarray(triangulate_dlt(P1, P2, x1, x2))
    np.testing.assert_allclose(ours32, ref, atol=5e-4)  # float32: sub-millimetre
    # batched over extra leading dims
    assert triangulate_dlt(P1, P2, x1.reshape(5, 100, 2), x2.reshape(5, 100, 2)).shape == (5, 100, 3)


def test_midpoint_vs_least_squares():
    rng = np.random.default_rng(1)
    o1, o2 = rng.normal(size=(300, 3)), rng.normal(size=(300, 3))
    d1, d2 = rng.normal(size=(300, 3)), rng.normal(size=(300, 3)) * 3.0  # non-unit directions
    p, valid = triangulate_midpoint(o1, d1, o2, d2)
    ref = []
    for i in range(300):  # min |o1 + s d1 - (o2 + t d2)|^2 by lstsq
        A = np.stack([d1[i], -d2[i]], 1)
        (s, t), *_ = np.linalg.lstsq(A, o2[i] - o1[i], rcond=None)
        ref.append(0.5 * (o1[i] + s * d1[i] + o2[i] + t * d2[i]))
    assert bool(np.all(valid))
    np.testing.assert_allclose(np.asarray(p), np.array(ref), atol=2e-4, rtol=1e-4)
    # intersecting rays meet at their intersection
    X = rng.normal(size=(50, 3))
    p, _ = triangulate_midpoint(o1[:50], X - o1[:50], o2[:50], 2.0 * (X - o2[:50]))
    np.testing.assert_allclose(np.asarray(p), X, atol=2e-5)


def test_midpoint_parallel_rays_flagged():
    o1 = np.zeros((3, 3))
    o2 = np.array([[1.0, 0, 0]] * 3)
    d = np.array([[0, 0, 1.0], [0, 0, 1.0], [0, 0, 1.0]])
    d2 = d + np.array([[0, 0, 0], [1e-6, 0, 0], [0.1, 0, 0]])
    p, valid = triangulate_midpoint(o1, d, o2, d2)
    assert valid.tolist() == [False, False, True]
    assert np.all(np.isnan(np.asarray(p[:2]))) and np.all(np.isfinite(np.asarray(p[2])))


def _random_tool_poses(rng, n):
    R = Rotation.random(n, random_state=int(rng.integers(1 << 30))).as_matrix()
    t = np.stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-0.15, 0.15, n), rng.uniform(0.0, 0.25, n)], -1)
    return np.asarray(geo.make_pose(R, t), np.float64)


def test_fusion_exact_without_noise_and_with_depth_only_noise():
    rig = StereoRig.paper_default()
    rng = np.random.default_rng(2)
    Tw = _random_tool_poses(rng, 100)
    Tc1 = np.linalg.inv(np.asarray(rig.T_world_cam1, np.float64)) @ Tw
    Tc2 = np.linalg.inv(np.asarray(rig.T_world_cam2, np.float64)) @ Tw
    fused = np.asarray(fuse_stereo_poses(Tc1, Tc2, rig))
    np.testing.assert_allclose(fused, Tc1, atol=1e-5)
    # Each view's depth is discarded: scaling each view's translation along its own ray changes nothing.
    s1, s2 = rng.uniform(0.7, 1.3, (100, 1)), rng.uniform(0.7, 1.3, (100, 1))
    Tc1n, Tc2n = Tc1.copy(), Tc2.copy()
    Tc1n[:, :3, 3] *= s1
    Tc2n[:, :3, 3] *= s2
    fused = np.asarray(fuse_stereo_poses(Tc1n, Tc2n, rig))
    np.testing.assert_allclose(fused[:, :3, 3], Tc1[:, :3, 3], atol=2e-5)


def test_fusion_beats_either_view():
    """Monocular estimates err mostly along their camera's depth axis; fusion is better than both."""
    rig = StereoRig.paper_default()
    rng = np.random.default_rng(3)
    n = 400
    Tw = _random_tool_poses(rng, n)
    Tw1, Tw2 = (np.asarray(rig.T_world_cam(v), np.float64) for v in (1, 2))
    Tc1, Tc2 = np.linalg.inv(Tw1) @ Tw, np.linalg.inv(Tw2) @ Tw

    def noisy(T):
        T = T.copy()
        t = T[:, :3, 3]
        ray = t / np.linalg.norm(t, axis=1, keepdims=True)
        T[:, :3, 3] = t + rng.normal(scale=0.02, size=(n, 1)) * ray + rng.normal(scale=0.0015, size=(n, 3))
        T[:, :3, :3] = T[:, :3, :3] @ Rotation.from_rotvec(rng.normal(scale=np.radians(2.0), size=(n, 3))).as_matrix()
        return T

    E1, E2 = noisy(Tc1), noisy(Tc2)
    fused = np.asarray(jax.jit(fuse_stereo_poses)(E1, E2, rig), np.float64)
    E2in1 = np.asarray(rig.T_cam1_cam2, np.float64) @ E2

    def terr(E):
        return np.linalg.norm(E[:, :3, 3] - Tc1[:, :3, 3], axis=1)

    def rerr(E):
        return (Rotation.from_matrix(E[:, :3, :3]).inv() * Rotation.from_matrix(Tc1[:, :3, :3])).magnitude()

    assert np.median(terr(fused)) < 0.5 * min(np.median(terr(E1)), np.median(terr(E2in1)))
    assert np.median(rerr(fused)) < min(np.median(rerr(E1)), np.median(rerr(E2in1)))
    # rotation is the chordal mean of the two (scipy reference)
    ref = Rotation.from_matrix(np.stack([E1[:, :3, :3], E2in1[:, :3, :3]], 1).reshape(-1, 3, 3))
    ref = np.stack([Rotation.from_matrix(np.stack([E1[i, :3, :3], E2in1[i, :3, :3]])).mean().as_matrix() for i in range(n)])
    np.testing.assert_allclose(fused[:, :3, :3], ref, atol=1e-4)


def test_fusion_batched_shapes_and_invalid():
    rig = StereoRig.paper_default()
    T = jnp.broadcast_to(jnp.eye(4), (2, 3, 4, 4)).at[..., 2, 3].set(0.8)
    assert fuse_stereo_poses(T, T, rig).shape == (2, 3, 4, 4)
    # camera 2's ray parallel to camera 1's: flagged as NaN, not a silent wrong point
    T1 = np.eye(4)
    T1[:3, 3] = np.asarray(rig.T_cam1_cam2)[:3, 3]  # view 1 says "the tool is on camera 2's centre line"...
    T2 = np.linalg.inv(np.asarray(rig.T_cam1_cam2, np.float64)) @ (T1 + np.diag([0, 0, 0, 0]))
    T2[:3, 3] = np.asarray(np.linalg.inv(np.asarray(rig.T_cam1_cam2, np.float64))[:3, :3] @ T1[:3, 3]) * 2.0
    out = np.asarray(fuse_stereo_poses(T1, T2, rig))
    assert np.all(np.isnan(out[:3, 3]))
