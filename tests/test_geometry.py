"""geometry.py against scipy.spatial.transform.Rotation, scipy.linalg.expm and finite differences."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation

from dreamitate_jax import geometry as geo

N = 1000


def wxyz(r):
    q = r.as_quat()  # scipy: (x, y, z, w)
    return q[..., [3, 0, 1, 2]]


def canon(q):
    return np.where(q[..., :1] < 0, -q, q)


@pytest.fixture(scope="module")
def rots():
    return Rotation.random(N, random_state=0)


def test_quaternion_matrix_round_trip(rots):
    q = wxyz(rots)
    R = np.asarray(geo.quat_to_matrix(q))
    np.testing.assert_allclose(R, rots.as_matrix(), atol=2e-6)
    q2 = np.asarray(geo.matrix_to_quat(rots.as_matrix()))
    np.testing.assert_allclose(q2, canon(q), atol=2e-6)
    assert np.all(q2[:, 0] >= 0)
    # un-normalised quaternions are normalised first
    np.testing.assert_allclose(np.asarray(geo.quat_to_matrix(3.0 * q)), rots.as_matrix(), atol=2e-6)


def test_matrix_to_quat_at_pi_and_identity():
    axes = Rotation.random(50, random_state=1).as_rotvec()
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    r = Rotation.from_rotvec(np.pi * axes)
    q = np.asarray(geo.matrix_to_quat(r.as_matrix()))
    # at pi, q = (0, axis) up to sign
    np.testing.assert_allclose(np.abs(q[:, 0]), 0, atol=1e-6)
    np.testing.assert_allclose(np.abs(np.sum(q[:, 1:] * axes, 1)), 1, atol=1e-6)
    np.testing.assert_allclose(np.asarray(geo.matrix_to_quat(np.eye(3))), [1, 0, 0, 0], atol=1e-7)


def test_rotvec_round_trip(rots):
    rv = rots.as_rotvec()
    np.testing.assert_allclose(np.asarray(geo.so3_exp(rv)), rots.as_matrix(), atol=2e-6)
    ours = np.asarray(geo.so3_log(rots.as_matrix()))
    ang = np.linalg.norm(rv, axis=1)
    away = ang < np.pi - 1e-2  # at pi, +-axis are both correct
    np.testing.assert_allclose(ours[away], rv[away], atol=2e-5)
    np.testing.assert_allclose(np.asarray(geo.so3_exp(ours)), rots.as_matrix(), atol=3e-6)
    # tiny angles use the series branch
    small = Rotation.from_rotvec(1e-8 * np.array([[1.0, -2.0, 0.5]]))
    np.testing.assert_allclose(np.asarray(geo.so3_log(small.as_matrix()), np.float64), small.as_rotvec(), atol=1e-12, rtol=1e-3)
    np.testing.assert_allclose(np.asarray(geo.axis_angle_to_quat(rv)), canon(wxyz(rots)), atol=2e-6)
    np.testing.assert_allclose(np.asarray(geo.quat_to_axis_angle(wxyz(rots)))[away], rv[away], atol=2e-5)


def test_rot6d(rots):
    R = rots.as_matrix()
    d6 = np.asarray(geo.matrix_to_rot6d(R))
    np.testing.assert_allclose(np.asarray(geo.rot6d_to_matrix(d6)), R, atol=2e-6)
    # Gram-Schmidt of a non-orthogonal input: first column is the normalised a1, result is a rotation.
    a = np.random.default_rng(0).normal(size=(N, 6))
    M = np.asarray(geo.rot6d_to_matrix(a))
    np.testing.assert_allclose(M[:, :, 0], a[:, :3] / np.linalg.norm(a[:, :3], axis=1, keepdims=True), atol=2e-6)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", M, M), np.broadcast_to(np.eye(3), (N, 3, 3)), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(M), 1, atol=1e-5)


def test_geodesic_angle(rots):
    r2 = Rotation.random(N, random_state=3)
    ref = (rots.inv() * r2).magnitude()
    ours = np.asarray(geo.rotation_angle(rots.as_matrix(), r2.as_matrix()))
    np.testing.assert_allclose(ours, ref, atol=2e-5)
    np.testing.assert_allclose(np.asarray(geo.rotation_angle(rots.as_matrix())), rots.magnitude(), atol=2e-5)


def _hat4(xi):
    W = np.zeros((4, 4))
    W[:3, :3] = np.array([[0, -xi[5], xi[4]], [xi[5], 0, -xi[3]], [-xi[4], xi[3], 0]])
    W[:3, 3] = xi[:3]
    return W


def test_se3_exp_log_vs_expm():
    rng = np.random.default_rng(4)
    xi = rng.normal(size=(200, 6))
    xi[:, 3:] *= 3.0 / np.maximum(np.linalg.norm(xi[:, 3:], axis=1, keepdims=True), 3.0)  # angles < pi
    xi[:5, 3:] *= 1e-9  # near-zero rotations
    ref = np.stack([scipy.linalg.expm(_hat4(x)) for x in xi])
    T = np.asarray(geo.se3_exp(xi))
    np.testing.assert_allclose(T, ref, atol=1e-5)
    np.testing.assert_allclose(np.asarray(geo.se3_log(ref)), xi, atol=5e-5)


def test_se3_compose_inverse_apply():
    rng = np.random.default_rng(5)
    R = Rotation.random(2 * 3 * 7, random_state=6).as_matrix().reshape(2, 3, 7, 3, 3)
    t = rng.normal(size=(2, 3, 7, 3))
    T = np.asarray(geo.make_pose(R, t))
    p = rng.normal(size=(2, 3, 7, 3))
    np.testing.assert_allclose(np.asarray(geo.pose_inverse(T)), np.linalg.inv(T), atol=1e-5)
    np.testing.assert_allclose(np.asarray(geo.transform_points(T, p)), np.einsum("...ij,...j->...i", R, p) + t, atol=1e-5)
    T2 = np.asarray(geo.make_pose(Rotation.random(7, random_state=7).as_matrix(), rng.normal(size=(7, 3))))
    np.testing.assert_allclose(np.asarray(geo.pose_compose(T, T2)), T @ T2, atol=1e-5)


@pytest.mark.parametrize("spread_deg", [5.0, 40.0, 120.0])
def test_weighted_mean_vs_scipy(spread_deg):
    rng = np.random.default_rng(int(spread_deg))
    n_sets, k = N, 5
    centre = Rotation.random(n_sets, random_state=8)
    noise = Rotation.from_rotvec(np.radians(spread_deg) * rng.uniform(-1, 1, size=(n_sets * k, 3)) / np.sqrt(3))
    sets = (Rotation.from_quat(np.repeat(centre.as_quat(), k, 0)) * noise).as_matrix().reshape(n_sets, k, 3, 3)
    w = rng.uniform(0.1, 2.0, size=(n_sets, k))
    ours = np.asarray(geo.average_rotations(sets, w))
    ref = np.stack([Rotation.from_matrix(sets[i]).mean(weights=w[i]).as_matrix() for i in range(n_sets)])
    err = (Rotation.from_matrix(ours).inv() * Rotation.from_matrix(ref)).magnitude()
    assert np.max(err) < 1e-4, np.max(err)
    # unweighted
    ours_u = np.asarray(geo.average_rotations(sets[:50]))
    ref_u = np.stack([Rotation.from_matrix(sets[i]).mean().as_matrix() for i in range(50)])
    np.testing.assert_allclose(ours_u, ref_u, atol=1e-4)


def test_mean_is_chordal_minimiser():
    # The mean minimises sum_i w_i ||X - R_i||_F^2 over SO(3): no nearby rotation does better.
    rng = np.random.default_rng(9)
    R = Rotation.random(6, random_state=10).as_matrix()
    w = rng.uniform(0.2, 1.0, 6)
    X = np.asarray(geo.average_rotations(R, w), np.float64)
    cost = lambda Y: np.sum(w * np.sum((Y[None] - R) ** 2, axis=(1, 2)))
    c0 = cost(X)
    for d in Rotation.from_rotvec(rng.normal(size=(200, 3)) * 0.05).as_matrix():
        assert cost(X @ d) >= c0 - 1e-5


def _finite(tree):
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(tree))


SINGULAR = np.array([np.zeros(3), [1e-9, 0, 0], [np.pi - 1e-5, 0, 0], [0, 0, np.pi],
                     np.array([np.pi, np.pi, 0]) / np.sqrt(2)], np.float32)


def test_gradients_finite_at_singularities():
    """Gradients at the identity, near it, near pi and at pi are finite (one vmapped jit per function)."""
    fns = {
        "angle": lambda v: geo.rotation_angle(geo.so3_exp(v)),
        "log": lambda v: jnp.sum(geo.so3_log(geo.so3_exp(v))),
        "quat": lambda v: jnp.sum(geo.matrix_to_quat(geo.so3_exp(v)) * jnp.array([1.0, 2, 3, 4])),
        "se3log": lambda v: jnp.sum(geo.se3_log(geo.se3_exp(jnp.concatenate([jnp.ones(3), v])))),
        "axis_angle_quat": lambda v: jnp.sum(geo.axis_angle_to_quat(v)),
        "mean_identical": lambda v: jnp.sum(geo.average_rotations(jnp.stack([geo.so3_exp(v)] * 3))),
        "rot6d": lambda v: jnp.sum(geo.rot6d_to_matrix(geo.matrix_to_rot6d(geo.so3_exp(v)))),
    }
    for name, f in fns.items():
        g = jax.jit(jax.vmap(jax.grad(f)))(jnp.asarray(SINGULAR))
        assert _finite(g), (name, g)


def test_so3_exp_gradient_at_identity_is_analytic():
    # d/dw (exp(w) @ p) at w=0 is -hat(p)
    p = jnp.array([0.3, -1.2, 0.7])
    J = jax.jacfwd(lambda w: geo.so3_exp(w) @ p)(jnp.zeros(3))
    np.testing.assert_allclose(np.asarray(J), -np.asarray(geo.hat(p)), atol=1e-6)


def test_gradients_match_finite_differences():
    from jax.test_util import check_grads

    with jax.enable_x64(True):
        rng = np.random.default_rng(11)
        Rs = Rotation.from_rotvec(rng.normal(size=(4, 3)) * 0.4).as_matrix()
        w = jnp.asarray(rng.uniform(0.2, 1.0, 4))
        tgt = jnp.asarray(rng.normal(size=(3, 3)))
        check_grads(jax.jit(lambda W: jnp.sum(geo.average_rotations(jnp.asarray(Rs), W) * tgt)), (w,), order=1, modes=["fwd", "rev"], atol=1e-5, rtol=1e-5)
        v = jnp.asarray(rng.normal(size=3))
        check_grads(jax.jit(lambda v: geo.so3_log(geo.so3_exp(v) @ jnp.asarray(Rs[0]))), (v,), order=1, modes=["fwd", "rev"], atol=1e-5, rtol=1e-5)
        xi = jnp.asarray(rng.normal(size=6))
        check_grads(jax.jit(lambda x: geo.se3_log(geo.se3_exp(x) @ geo.se3_exp(xi))), (xi,), order=1, modes=["fwd", "rev"], atol=1e-5, rtol=1e-5)


def test_jit_vmap_batched():
    r = Rotation.random(12, random_state=12).as_matrix().reshape(3, 4, 3, 3)
    f = jax.jit(jax.vmap(geo.matrix_to_quat))
    np.testing.assert_allclose(np.asarray(f(r)), np.asarray(geo.matrix_to_quat(r)), atol=1e-7)
    assert geo.average_rotations(r).shape == (3, 3, 3)


def test_look_at():
    T = np.asarray(geo.look_at(np.array([1.0, -1.0, 1.0]), np.zeros(3)))
    np.testing.assert_allclose(T[:3, 2], -np.array([1.0, -1, 1]) / np.sqrt(3), atol=1e-6)
    assert T[2, 0] == pytest.approx(0, abs=1e-7)  # x axis horizontal
    assert T[2, 1] < 0  # image y points down in the world
    np.testing.assert_allclose(np.linalg.det(T[:3, :3]), 1, atol=1e-6)
