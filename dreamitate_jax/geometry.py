"""Rotations and rigid transforms in pure jax.numpy.

Conventions
-----------
* Quaternions are ``(..., 4)`` in **(w, x, y, z)** order (MuJoCo's), unit norm, and are
  returned canonicalised to ``w >= 0``.
* Rotation matrices are ``(..., 3, 3)`` and act on column vectors: ``p' = R @ p``.
* Axis-angle / so(3) vectors are ``(..., 3)``: direction = axis, norm = angle (rad).
* The 6D representation (Zhou et al., CVPR 2019) is the first two **columns** of ``R``
  concatenated, ``(..., 6) = (R[:, 0], R[:, 1])``.
* Poses are ``(..., 4, 4)`` homogeneous matrices ``T_a_b`` mapping points in frame ``b`` to
  frame ``a``; se(3) twists are ``(..., 6) = (rho, phi)``: translation part first.

Every function accepts arbitrary leading batch dimensions and is safe under ``jit``, ``vmap``
and ``grad``: the singular points (zero angle, angle pi) use series expansions or guarded
branches so that gradients are finite there.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

_EPS_SMALL = 1e-6  # below this angle (rad) the exp/log series expansions are used


def _safe_norm(v, axis=-1, keepdims=False):
    """Euclidean norm whose gradient is 0 (not NaN) at v == 0."""
    sq = jnp.sum(v * v, axis=axis, keepdims=keepdims)
    pos = sq > 1e-30
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def normalize(v, axis=-1):
    """``v / |v|`` with a zero-safe norm."""
    n = _safe_norm(v, axis=axis, keepdims=True)
    return v / jnp.where(n > 0, n, 1.0)


def hat(w):
    """so(3) hat operator: ``(..., 3) -> (..., 3, 3)`` skew-symmetric with ``hat(w) @ v = w x v``."""
    w = jnp.asarray(w)
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def vee(W):
    """Inverse of :func:`hat` on the skew part: ``(..., 3, 3) -> (..., 3)``."""
    return 0.5 * jnp.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]], -1
    )


# ---------------------------------------------------------------- quaternions


def quat_multiply(q1, q2):
    """Hamilton product ``q1 * q2`` of (w, x, y, z) quaternions; ``R(q1*q2) = R(q1) @ R(q2)``."""
    w1, x1, y1, z1 = jnp.moveaxis(q1, -1, 0)
    w2, x2, y2, z2 = jnp.moveaxis(q2, -1, 0)
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        -1,
    )


def quat_conjugate(q):
    """Conjugate (= inverse for unit quaternions)."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_canonical(q):
    """Sign-canonical unit quaternion (w >= 0)."""
    q = normalize(q)
    return jnp.where(q[..., :1] < 0, -q, q)


def quat_to_matrix(q):
    """(w, x, y, z) quaternion ``(..., 4)`` -> rotation matrix ``(..., 3, 3)``. Input is normalised."""
    q = normalize(jnp.asarray(q))
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)], -1),
            jnp.stack([2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)], -1),
            jnp.stack([2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)], -1),
        ],
        -2,
    )


def matrix_to_quat(R):
    """Rotation matrix ``(..., 3, 3)`` -> unit (w, x, y, z) quaternion ``(..., 4)`` with w >= 0.

    Shepperd's method: of the four algebraically equivalent formulas the one with the largest
    pivot is used, so the result is accurate at every angle including pi. The other branches are
    evaluated with clamped square roots so their (discarded) gradients stay finite.
    """
    R = jnp.asarray(R)
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    piv = jnp.stack([tr, m00, m11, m22], -1)
    k = jnp.argmax(piv, -1)

    def branch(s_arg, make):
        s = 2.0 * jnp.sqrt(jnp.maximum(s_arg, 1e-12))  # s = 4 * (pivot component)
        return make(s)

    qw = branch(1 + tr, lambda s: jnp.stack([s / 4, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s], -1))
    qx = branch(1 + m00 - m11 - m22, lambda s: jnp.stack([(m21 - m12) / s, s / 4, (m01 + m10) / s, (m02 + m20) / s], -1))
    qy = branch(1 - m00 + m11 - m22, lambda s: jnp.stack([(m02 - m20) / s, (m01 + m10) / s, s / 4, (m12 + m21) / s], -1))
    qz = branch(1 - m00 - m11 + m22, lambda s: jnp.stack([(m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, s / 4], -1))
    cand = jnp.stack([qw, qx, qy, qz], -2)  # (..., 4 branches, 4)
    q = jnp.take_along_axis(cand, k[..., None, None], axis=-2)[..., 0, :]
    return quat_canonical(q)


def quat_to_axis_angle(q):
    """Unit quaternion -> rotation vector ``(..., 3)`` with angle in [0, pi]."""
    q = quat_canonical(q)
    w, v = q[..., 0], q[..., 1:]
    n = _safe_norm(v)
    small = n < _EPS_SMALL
    # angle = 2 atan2(|v|, w); rotvec = angle * v / |v|. Series for small |v|: 2 v / w (1 - |v|^2 / (3 w^2)).
    n_safe = jnp.where(small, 1.0, n)
    scale_big = 2.0 * jnp.arctan2(n_safe, w) / n_safe
    w_safe = jnp.where(small, w, 1.0)
    scale_small = 2.0 / w_safe * (1.0 - n * n / (3.0 * w_safe * w_safe))
    return jnp.where(small, scale_small, scale_big)[..., None] * v


def axis_angle_to_quat(rotvec):
    """Rotation vector ``(..., 3)`` -> unit (w, x, y, z) quaternion."""
    rotvec = jnp.asarray(rotvec)
    th = _safe_norm(rotvec)
    small = th < _EPS_SMALL
    th_safe = jnp.where(small, 1.0, th)
    # sin(th/2)/th, series 1/2 - th^2/48
    k = jnp.where(small, 0.5 - th * th / 48.0, jnp.sin(th_safe / 2) / th_safe)
    return jnp.concatenate([jnp.cos(th / 2)[..., None], k[..., None] * rotvec], -1)


# ---------------------------------------------------------------- so(3)


def so3_exp(rotvec):
    """Exponential map so(3) -> SO(3) (Rodrigues): ``(..., 3) -> (..., 3, 3)``."""
    rotvec = jnp.asarray(rotvec)
    th2 = jnp.sum(rotvec * rotvec, -1)
    small = th2 < _EPS_SMALL**2
    th = jnp.sqrt(jnp.where(small, 1.0, th2))
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)  # sin(t)/t
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / (th * th))  # (1-cos t)/t^2
    K = hat(rotvec)
    eye = jnp.eye(3, dtype=rotvec.dtype)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


axis_angle_to_matrix = so3_exp


def so3_log(R):
    """Logarithm SO(3) -> so(3): ``(..., 3, 3) -> (..., 3)``, angle in [0, pi], finite gradients at 0 and pi."""
    return quat_to_axis_angle(matrix_to_quat(R))


matrix_to_axis_angle = so3_log


def rot6d_to_matrix(d6):
    """6D representation ``(..., 6)`` (first two columns) -> rotation matrix by Gram-Schmidt."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = normalize(a1)
    b2 = normalize(a2 - jnp.sum(b1 * a2, -1, keepdims=True) * b1)
    b3 = jnp.cross(b1, b2)
    return jnp.stack([b1, b2, b3], -1)


def matrix_to_rot6d(R):
    """Rotation matrix -> 6D representation ``(..., 6)`` = ``(R[:, 0], R[:, 1])``."""
    return jnp.concatenate([R[..., :, 0], R[..., :, 1]], -1)


def rotation_angle(R1, R2=None):
    """Geodesic angle (rad, in [0, pi]) of ``R1`` or, given ``R2``, of ``R1^T R2``. Shapes ``(..., 3, 3)``."""
    R = R1 if R2 is None else jnp.swapaxes(R1, -1, -2) @ R2
    q = matrix_to_quat(R)
    return 2.0 * jnp.arctan2(_safe_norm(q[..., 1:]), jnp.abs(q[..., 0]))


def project_to_so3(M):
    """Nearest rotation (Frobenius) to ``M (..., 3, 3)`` via SVD with the determinant fixed to +1."""
    U, _, Vt = jnp.linalg.svd(M)
    d = jnp.sign(jnp.linalg.det(U @ Vt))
    D = jnp.concatenate([jnp.ones(d.shape + (2,), M.dtype), d[..., None]], -1)
    return (U * D[..., None, :]) @ Vt


# ---------------------------------------------------------------- rotation averaging


@jax.custom_jvp
def _top_eigvec(M):
    """Unit eigenvector of the largest eigenvalue of symmetric ``M (..., n, n)``."""
    _, v = jnp.linalg.eigh(M)
    return v[..., -1]


@_top_eigvec.defjvp
def _top_eigvec_jvp(primals, tangents):
    # First-order perturbation of the top eigenvector only: dv = sum_i v_i (v_i^T dM v) / (lam - lam_i).
    # Unlike the full eigh derivative this stays finite when the *other* eigenvalues are degenerate.
    (M,), (dM,) = primals, tangents
    lam, V = jnp.linalg.eigh(M)
    v = V[..., -1]
    gap = lam[..., -1:] - lam  # (..., n), 0 for the top itself
    proj = jnp.einsum("...ji,...jk,...k->...i", V, dM, v)  # v_i^T dM v
    ok = gap > 1e-12 * jnp.maximum(jnp.abs(lam[..., -1:]), 1.0)
    coef = jnp.where(ok, proj / jnp.where(ok, gap, 1.0), 0.0)
    return v, jnp.einsum("...ji,...i->...j", V, coef)


def average_rotations(R, weights=None):
    """Weighted chordal L2 mean of rotations.

    ``R (..., N, 3, 3)``, ``weights (..., N)`` (non-negative, default uniform) -> ``(..., 3, 3)``:
    ``argmin_X sum_i w_i ||X - R_i||_F^2`` over SO(3), the definition scipy's ``Rotation.mean``
    uses. Computed as Markley's quaternion method: the top eigenvector of ``sum_i w_i q_i q_i^T``
    (independent of the quaternions' signs). Differentiable with a gradient that is finite as long
    as the mean is unique.
    """
    q = matrix_to_quat(R)
    if weights is None:
        weights = jnp.ones(q.shape[:-1], q.dtype)
    M = jnp.einsum("...n,...ni,...nj->...ij", weights, q, q)
    return quat_to_matrix(_top_eigvec(M))


# ---------------------------------------------------------------- SE(3)


def make_pose(R, t):
    """``R (..., 3, 3)``, ``t (..., 3)`` -> homogeneous ``(..., 4, 4)`` (batch dims broadcast)."""
    R = jnp.asarray(R)
    t = jnp.asarray(t, dtype=R.dtype)
    batch = jnp.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    R = jnp.broadcast_to(R, batch + (3, 3))
    t = jnp.broadcast_to(t, batch + (3,))
    top = jnp.concatenate([R, t[..., None]], -1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], R.dtype), batch + (1, 4))
    return jnp.concatenate([top, bottom], -2)


def pose_inverse(T):
    """Inverse of rigid transforms ``(..., 4, 4)`` (uses R^T, never a general inverse)."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    Rt = jnp.swapaxes(R, -1, -2)
    return make_pose(Rt, -jnp.einsum("...ij,...j->...i", Rt, t))


def pose_compose(T_ab, T_bc):
    """``T_ac = T_ab @ T_bc`` with broadcasting batch dims."""
    return jnp.asarray(T_ab) @ jnp.asarray(T_bc)


def transform_points(T, p):
    """Apply ``T (..., 4, 4)`` to points ``p (..., 3)`` (broadcasting), returns ``(..., 3)``."""
    T = jnp.asarray(T)
    p = jnp.asarray(p)
    return jnp.einsum("...ij,...j->...i", T[..., :3, :3], p) + T[..., :3, 3]


def _so3_left_jacobian_coeffs(th2):
    small = th2 < _EPS_SMALL**2
    th = jnp.sqrt(jnp.where(small, 1.0, th2))
    s, c = jnp.sin(th), jnp.cos(th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - c) / (th * th))
    cc = jnp.where(small, 1.0 / 6.0 - th2 / 120.0, (th - s) / (th * th * th))
    return b, cc


def se3_exp(xi):
    """Exponential map se(3) -> SE(3): twist ``(..., 6) = (rho, phi)`` -> ``(..., 4, 4)``."""
    xi = jnp.asarray(xi)
    rho, phi = xi[..., :3], xi[..., 3:]
    R = so3_exp(phi)
    b, c = _so3_left_jacobian_coeffs(jnp.sum(phi * phi, -1))
    K = hat(phi)
    V = jnp.eye(3, dtype=xi.dtype) + b[..., None, None] * K + c[..., None, None] * (K @ K)
    return make_pose(R, jnp.einsum("...ij,...j->...i", V, rho))


def se3_log(T):
    """Logarithm SE(3) -> se(3): ``(..., 4, 4)`` -> twist ``(..., 6) = (rho, phi)``."""
    T = jnp.asarray(T)
    phi = so3_log(T[..., :3, :3])
    th2 = jnp.sum(phi * phi, -1)
    small = th2 < 1e-8
    th = jnp.sqrt(jnp.where(small, 1.0, th2))
    # V^-1 = I - K/2 + k K^2, k = (1 - (th sin th) / (2 (1 - cos th))) / th^2, series 1/12 + th^2/720
    big = (1.0 - th * jnp.sin(th) / (2.0 * (1.0 - jnp.cos(th)))) / (th * th)
    k = jnp.where(small, 1.0 / 12.0 + th2 / 720.0, big)
    K = hat(phi)
    Vinv = jnp.eye(3, dtype=T.dtype) - 0.5 * K + k[..., None, None] * (K @ K)
    rho = jnp.einsum("...ij,...j->...i", Vinv, T[..., :3, 3])
    return jnp.concatenate([rho, phi], -1)


def look_at(eye, target, up=(0.0, 0.0, 1.0)):
    """Camera-to-world pose ``(4, 4)`` of an OpenCV camera (x right, y down, z forward) at ``eye``
    looking at ``target``, with image "up" towards world ``up``. Batched over leading dims."""
    eye = jnp.asarray(eye, jnp.float32)
    target = jnp.asarray(target, eye.dtype)
    z = normalize(target - eye)
    x = normalize(jnp.cross(z, jnp.broadcast_to(jnp.asarray(up, eye.dtype), z.shape)))
    y = jnp.cross(z, x)
    return make_pose(jnp.stack([x, y, z], -1), eye)
