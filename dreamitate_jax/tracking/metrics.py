"""6-DoF pose errors as the BOP toolkit (``bop_toolkit_lib/pose_error.py``) defines them.

* ``rotation_error_deg`` (BOP ``re``): ``arccos((tr(R_est R_gt^T) - 1) / 2)`` in degrees, the
  cosine clipped to [-1, 1].
* ``translation_error_mm`` (BOP ``te``): ``|t_est - t_gt|`` (our poses are in metres, reported in mm).
* ``add`` (BOP ``add``, Hinterstoisser et al.): mean over model points ``x`` of
  ``|(R_est x + t_est) - (R_gt x + t_gt)|``.
* ``add_s`` (BOP ``adi``, the symmetric variant): mean over the ground-truth-transformed points of
  the distance to the *nearest* estimate-transformed point. BOP uses a KD-tree; here it is an
  exact brute-force min in jnp over explicit differences (no matmul, so no reduced-precision
  dot on a GPU), chunked over the query points so memory is ``chunk x N x 3``.

All take poses ``(..., 4, 4)`` (leading batch dims broadcast) and points ``(N, 3)`` in metres;
``add``/``add_s`` return metres.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["rotation_error_deg", "translation_error_mm", "add", "add_s", "pose_errors", "heading_error_deg"]


def rotation_error_deg(T_est, T_gt):
    """BOP ``re``: angle of ``R_est R_gt^T`` in degrees, ``(...)``."""
    R_e, R_g = T_est[..., :3, :3], T_gt[..., :3, :3]
    tr = jnp.einsum("...ij,...ij->...", R_e, R_g)  # tr(R_e R_g^T)
    c = jnp.clip(0.5 * (tr - 1.0), -1.0, 1.0)
    return jnp.degrees(jnp.arccos(c))


def translation_error_mm(T_est, T_gt):
    """BOP ``te`` in millimetres, ``(...)``."""
    return 1000.0 * jnp.linalg.norm(T_est[..., :3, 3] - T_gt[..., :3, 3], axis=-1)


def _apply(T, pts):
    return jnp.einsum("...ij,nj->...ni", T[..., :3, :3], pts) + T[..., None, :3, 3]


def add(T_est, T_gt, pts):
    """BOP ``add`` (metres): mean point distance under the two poses, ``(...)``."""
    pts = jnp.asarray(pts, jnp.float32)
    return jnp.mean(jnp.linalg.norm(_apply(T_est, pts) - _apply(T_gt, pts), axis=-1), -1)


def _adi_single(T_est, T_gt, pts, chunk):
    pe = _apply(T_est, pts)  # (N, 3)
    pg = _apply(T_gt, pts)
    N = pts.shape[0]
    n_chunks = -(-N // chunk)
    pad = n_chunks * chunk - N
    q = jnp.concatenate([pg, jnp.broadcast_to(pg[:1], (pad, 3))], 0).reshape(n_chunks, chunk, 3)

    def nearest(qc):
        # squared distances from the differences themselves, not |q|^2 - 2 q.p + |p|^2: that form
        # cancels catastrophically for points a metre from the camera, and its q.p is a matmul,
        # which XLA runs in TF32 on recent NVIDIA GPUs (10-bit mantissa) -- on an H100 it put
        # ADD-S at ~6 mm for poses 0.4 mm / 0.7 deg off (benchmarks/RESULTS.md, 2026-12-22)
        d2 = jnp.sum(jnp.square(qc[:, None, :] - pe[None, :, :]), -1)  # (chunk, N), exact in f32
        return jnp.sqrt(jnp.min(d2, -1))

    d = jax.lax.map(nearest, q).reshape(-1)[:N]
    return jnp.mean(d)


def add_s(T_est, T_gt, pts, chunk: int = 256):
    """BOP ``adi`` / ADD-S (metres): mean over ``T_gt``-transformed points of the distance to the
    nearest ``T_est``-transformed point, ``(...)``. Exact brute force, chunked over queries."""
    pts = jnp.asarray(pts, jnp.float32)
    T_est, T_gt = jnp.broadcast_arrays(jnp.asarray(T_est, jnp.float32), jnp.asarray(T_gt, jnp.float32))
    batch = T_est.shape[:-2]
    fe, fg = T_est.reshape((-1, 4, 4)), T_gt.reshape((-1, 4, 4))
    out = jax.vmap(lambda a, b: _adi_single(a, b, pts, min(chunk, pts.shape[0])))(fe, fg)
    return out.reshape(batch)


def pose_errors(T_est, T_gt, pts=None) -> dict:
    """Dict of ``re_deg``, ``te_mm`` (and ``add_mm``, ``adds_mm`` given model points)."""
    out = {"re_deg": rotation_error_deg(T_est, T_gt), "te_mm": translation_error_mm(T_est, T_gt)}
    if pts is not None:
        out["add_mm"] = 1000.0 * add(T_est, T_gt, pts)
        out["adds_mm"] = 1000.0 * add_s(T_est, T_gt, pts)
    return out


def heading_error_deg(T_est, T_gt, symmetries=None):
    """Per pose, the angle (deg) between the estimated and the true heading of the tool's x axis
    in the world's horizontal plane (``T (..., 4, 4)`` in a z-up frame), the smallest over the
    tool's ``symmetries (K, 3, 3)`` (tool-frame rotations under which it looks the same; default
    none). For a tool held axis-down (the pusher) this is its yaw error."""
    import numpy as np

    Re = np.asarray(T_est, np.float64)[..., :3, :3]
    Rt = np.asarray(T_gt, np.float64)[..., :3, :3]
    S = np.eye(3)[None] if symmetries is None else np.asarray(symmetries, np.float64)
    xe = np.einsum("...ij,kj->...ki", Re, S[:, :, 0])[..., :2]  # (..., K, 2): x axis of R @ S_k
    xt = Rt[..., None, :2, 0]
    ang = np.degrees(np.abs(np.arctan2(xe[..., 0] * xt[..., 1] - xe[..., 1] * xt[..., 0], np.sum(xe * xt, -1))))
    return ang.min(-1)
