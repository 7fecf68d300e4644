"""Two-view triangulation and the paper's stereo fusion of per-view tool poses (batched jnp)."""
from __future__ import annotations

import jax.numpy as jnp

from . import geometry as geo


def triangulate_midpoint(o1, d1, o2, d2, min_angle: float = 1e-3):
    """Midpoint of the closest approach of rays ``o1 + s d1`` and ``o2 + t d2``.

    ``o*, d* (..., 3)`` (directions need not be unit). Returns ``(points (..., 3), valid (...))``.
    Rays closer to parallel than ``min_angle`` (rad) have no well-defined closest point: they
    give NaN and ``valid = False`` rather than a silently wrong point.
    """
    o1, d1, o2, d2 = (jnp.asarray(x) for x in (o1, d1, o2, d2))
    w0 = o1 - o2
    a = jnp.sum(d1 * d1, -1)
    b = jnp.sum(d1 * d2, -1)
    c = jnp.sum(d2 * d2, -1)
    d = jnp.sum(d1 * w0, -1)
    e = jnp.sum(d2 * w0, -1)
    denom = a * c - b * b  # = |d1|^2 |d2|^2 sin^2(angle)
    valid = (denom > (min_angle**2) * a * c) & jnp.isfinite(denom)
    safe = jnp.where(valid, denom, 1.0)
    s = (b * e - c * d) / safe
    t = (a * e - b * d) / safe
    p = 0.5 * ((o1 + s[..., None] * d1) + (o2 + t[..., None] * d2))
    return jnp.where(valid[..., None], p, jnp.nan), valid


def triangulate_dlt(P1, P2, x1, x2):
    """Linear (DLT) triangulation, the method of ``cv2.triangulatePoints``.

    ``P1, P2 (..., 3, 4)`` projection matrices, ``x1, x2 (..., 2)`` pixels -> points ``(..., 3)``.
    """
    P1, P2, x1, x2 = (jnp.asarray(v) for v in (P1, P2, x1, x2))
    A = jnp.stack(
        [
            x1[..., 0:1] * P1[..., 2, :] - P1[..., 0, :],
            x1[..., 1:2] * P1[..., 2, :] - P1[..., 1, :],
            x2[..., 0:1] * P2[..., 2, :] - P2[..., 0, :],
            x2[..., 1:2] * P2[..., 2, :] - P2[..., 1, :],
        ],
        -2,
    )  # (..., 4, 4)
    # One global scale per system for float32 conditioning; unlike row normalisation it leaves the
    # least-squares solution (and so cv2's result on noisy points) unchanged.
    A = A / jnp.max(jnp.abs(A), axis=(-2, -1), keepdims=True)
    _, _, Vt = jnp.linalg.svd(A)
    X = Vt[..., -1, :]
    return X[..., :3] / X[..., 3:4]


def fuse_stereo_poses(T_cam1_tool, T_cam2_tool, rig, weights=None):
    """The paper's stereo fusion (Appendix D) of two per-view tool pose estimates.

    ``T_cam1_tool`` is view 1's estimate in camera 1, ``T_cam2_tool`` view 2's in camera 2, both
    ``(..., 4, 4)``. Translation: midpoint of closest approach of the ray from camera 1's centre
    through view 1's tool origin and the ray from camera 2's centre through view 2's (each view's
    own depth is discarded, only its direction is kept). Rotation: chordal mean of the two rotations
    expressed in camera 1 (``weights (..., 2)`` optional). Returns ``T_cam1_tool (..., 4, 4)``;
    the translation is NaN where the two rays are (near) parallel.
    """
    T_c1_c2 = rig.T_cam1_cam2
    t1 = T_cam1_tool[..., :3, 3]
    T2_in_1 = T_c1_c2 @ T_cam2_tool
    o2 = jnp.broadcast_to(T_c1_c2[..., :3, 3], T2_in_1[..., :3, 3].shape)
    d2 = T2_in_1[..., :3, 3] - o2
    t, _ = triangulate_midpoint(jnp.zeros_like(t1), t1, o2, d2)
    R = geo.average_rotations(jnp.stack([T_cam1_tool[..., :3, :3], T2_in_1[..., :3, :3]], -3), weights)
    return geo.make_pose(R, t)
