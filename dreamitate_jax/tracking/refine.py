"""Render-and-compare pose estimation for one view: coarse initialisation + Levenberg-Marquardt.

Observation of one view (:class:`ViewObs`): the tool mask, a validity mask (0 on the hand and
other non-tool foreground: unknown pixels do not vote), the image's chromaticity
``rgb / (r + g + b)`` (shading-invariant colour), the pixels whose colour is evidence (the
tool's and its accent's: a part of another colour, unknown for the silhouette), the detected
box and the intrinsics.

* **Residuals** on a fixed-size crop (static shapes): ``valid * (sil - mask)`` (soft silhouette
  vs the mask resampled into the crop), plus, with ``color_weight > 0``,
  ``sqrt(color_weight) * cmask * (render_chroma - sil * obs_chroma)`` from the per-face colours
  made chromaticities (what separates the ends of a two-coloured tool whose silhouette is
  ambiguous); :func:`color_cost` is its mean over the rendered evidence pixels.
* **Levenberg-Marquardt** on a 6-vector increment ``(rho, phi)``: ``R <- exp(phi) R``,
  ``t <- t + rho`` (rotation about the tool origin, camera axes). The Jacobian comes from one
  ``jax.linearize`` and six JVPs (forward mode: 6 parameters, thousands of residuals); Marquardt
  scaling ``(J^T J + lam diag(J^T J)) d = -J^T r``; a step is kept only if it lowers the cost
  (``lam /= 3``), else ``lam *= 4``. The edge softness follows a coarse-to-fine schedule.
* **Coarse initialisation**: a deterministic near-uniform set of rotations (super-Fibonacci
  spirals, Alexa CVPR 2022), each placed on the ray through the box centre at the depth where the
  projected mesh matches the box size, scored by the IoU of a low-resolution render against the
  mask; the ``top_k`` are refined, the best by IoU wins.
* **Score**: soft IoU of the render (small sigma) with the mask over valid crop pixels.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .. import geometry as geo
from .mesh import Mesh
from .raster import Crop, RasterConfig, crop_from_bbox, crop_image, projected_bbox, render

__all__ = [
    "RefineConfig",
    "ViewObs",
    "CropObs",
    "super_fibonacci_rotations",
    "init_translation",
    "apply_increment",
    "make_view_obs",
    "chroma_mesh",
    "color_cost",
    "crop_obs",
    "residuals",
    "iou_score",
    "lm_refine",
    "lm_refine_multi",
    "coarse_hypotheses",
    "estimate_pose",
    "union_bbox",
]


@dataclass(frozen=True)
class RefineConfig:
    """Settings of the per-view estimator (all static).

    coarse_size / fine_size: crop render sides (pixels) for hypothesis scoring / refinement.
    n_hypotheses, top_k: rotation hypotheses scored, and refined.
    coarse_iters / fine_iters: LM iterations at the coarse / fine size.
    sigma_coarse, sigma_fine: edge softness schedule (crop pixels; fine goes geometrically
      from sigma_fine[0] to sigma_fine[1]).
    score_sigma: softness of the render used for the IoU score.
    color_weight: weight of the chromaticity residual (0 disables colour rendering).
    crop_margin: crop side / box side.
    hyp_batch: hypotheses rendered at once (memory bound of the scoring).
    tile: pixels per rasteriser chunk; aggregation: the rasteriser's silhouette aggregation
      ("contour" keeps the soft boundary on the true one, see ``RasterConfig``);
      max_contour_edges: ``RasterConfig.max_edges`` of every render (``None``: all edges; the
      tracker sets it per mesh, ``TrackConfig.contour_edge_margin``).
    lm_lambda0: initial Marquardt damping; max_step_rel / max_step_rot: trust region of one LM
      step (translation as a fraction of the mesh diameter, rotation in rad).
    """

    coarse_size: int = 32
    fine_size: int = 96
    n_hypotheses: int = 1024
    top_k: int = 4
    coarse_iters: int = 6
    fine_iters: int = 12
    sigma_coarse: float = 1.5
    sigma_fine: tuple = (2.0, 0.5)
    score_sigma: float = 0.35
    color_weight: float = 0.0
    crop_margin: float = 1.3
    hyp_batch: int = 64
    tile: int = 1024
    lm_lambda0: float = 1e-2
    aggregation: str = "contour"
    max_step_rel: float = 0.1
    max_step_rot: float = 0.15
    max_contour_edges: Optional[int] = None


class ViewObs(NamedTuple):
    """One view's observation: ``mask (H, W)``, ``valid (H, W)`` floats in [0, 1],
    ``chroma (H, W, 3)``, ``bbox (4,)``, ``found ()`` bool, ``cam (4,) = (fx, fy, cx, cy)``,
    ``cmask (H, W)`` in [0, 1]: the pixels whose colour is evidence (the mask and the accent)."""

    mask: jnp.ndarray
    valid: jnp.ndarray
    chroma: jnp.ndarray
    bbox: jnp.ndarray
    found: jnp.ndarray
    cam: jnp.ndarray
    cmask: jnp.ndarray


class CropObs(NamedTuple):
    """A :class:`ViewObs` resampled into a crop: ``mask, valid (S, S)``, ``chroma (S, S, 3)``,
    ``cmask (S, S)`` (zeros when cropped without colour)."""

    crop: Crop
    mask: jnp.ndarray
    valid: jnp.ndarray
    chroma: jnp.ndarray
    cmask: jnp.ndarray


def make_view_obs(mask, ignore, image, bbox, found, cam, accent=None) -> ViewObs:
    """Build a :class:`ViewObs` from a detection (``mask, ignore (..., H, W)`` bool,
    ``image (..., H, W, 3)`` uint8 RGB, ``bbox (..., 4)``, ``found (...)``, ``cam (..., 4)``,
    ``accent (..., H, W)`` bool or None: pixels of the tool's other colours)."""
    # sent as they are (uint8 images, bool masks: a quarter of the bytes of float32) and converted
    # on the device in one jitted program; converting on the host took ~0.8 s for a 24-frame
    # stereo clip at 768x448 on a 2-core CPU
    if accent is None:
        accent = np.zeros(np.shape(mask), bool)
    return _view_obs_on_device(*(jnp.asarray(x) for x in (mask, ignore, image, bbox, found, cam, accent)))


@jax.jit
def _view_obs_on_device(mask, ignore, image, bbox, found, cam, accent) -> ViewObs:
    img = image.astype(jnp.float32)
    total = img[..., 0] + img[..., 1] + img[..., 2]
    return ViewObs(
        mask=mask.astype(jnp.float32),
        valid=1.0 - ignore.astype(jnp.float32),
        chroma=img / jnp.maximum(total, 1.0)[..., None],
        bbox=bbox.astype(jnp.float32),
        found=found.astype(bool),
        cam=cam.astype(jnp.float32),
        cmask=(mask | accent).astype(jnp.float32),
    )


def super_fibonacci_rotations(n: int) -> np.ndarray:
    """``n`` near-uniform rotations ``(n, 3, 3)`` from super-Fibonacci spirals (Alexa 2022):
    ``s = i + 1/2``, ``r = sqrt(s/n)``, ``R = sqrt(1 - s/n)``, ``a = 2 pi s / sqrt(2)``,
    ``b = 2 pi s / psi`` (``psi^4 = psi + 4``), ``q = (r sin a, r cos a, R sin b, R cos b)``."""
    psi = 1.533751168755204288118041
    s = np.arange(n, dtype=np.float64) + 0.5
    r, R = np.sqrt(s / n), np.sqrt(1.0 - s / n)
    a, b = 2 * np.pi * s / np.sqrt(2.0), 2 * np.pi * s / psi
    q = np.stack([r * np.sin(a), r * np.cos(a), R * np.sin(b), R * np.cos(b)], -1)  # (x, y, z, w) any order is uniform
    return np.asarray(geo.quat_to_matrix(jnp.asarray(q[:, [3, 0, 1, 2]], jnp.float32)))


def apply_increment(T, xi):
    """``T (4, 4)``, ``xi (6,) = (rho, phi)`` -> ``[exp(phi) R | t + rho]``."""
    R = geo.so3_exp(xi[3:]) @ T[:3, :3]
    return geo.make_pose(R, T[:3, 3] + xi[:3])


def union_bbox(a, b):
    return jnp.concatenate([jnp.minimum(a[:2], b[:2]), jnp.maximum(a[2:], b[2:])])


def init_translation(R, mesh: Mesh, cam, bbox, n_iter: int = 3):
    """Pose ``(4, 4)`` with rotation ``R`` whose projection has the size and centre of ``bbox``
    (depth from the size ratio, lateral position from the box centre ray), by fixed-point steps."""
    k = cam
    cu, cv = 0.5 * (bbox[0] + bbox[2]), 0.5 * (bbox[1] + bbox[3])
    side = jnp.maximum(jnp.maximum(bbox[2] - bbox[0], bbox[3] - bbox[1]), 2.0)
    c_obj = 0.5 * (mesh.verts.min(0) + mesh.verts.max(0))
    z = k[0] * mesh.diameter / side
    ray = jnp.array([(cu - k[2]) / k[0], (cv - k[3]) / k[1], 1.0])
    t = ray * z - R @ c_obj
    for _ in range(n_iter):
        T = geo.make_pose(R, t)
        bb = projected_bbox(mesh, T, k)
        s_h = jnp.maximum(jnp.maximum(bb[2] - bb[0], bb[3] - bb[1]), 1e-3)
        pc = R @ c_obj + t  # object centre in camera
        zc = pc[2] * s_h / side  # scale the depth so the size matches
        # keep the direction of the centre, move it along its ray, then re-centre the box
        pc = pc * (zc / pc[2])
        t = pc - R @ c_obj
        bb = projected_bbox(mesh, geo.make_pose(R, t), k)
        du = cu - 0.5 * (bb[0] + bb[2])
        dv = cv - 0.5 * (bb[1] + bb[3])
        t = t + jnp.array([du * zc / k[0], dv * zc / k[1], 0.0])
    return geo.make_pose(R, t)


def crop_obs(obs: ViewObs, crop: Crop, size: int, with_color: bool) -> CropObs:
    mask = crop_image(obs.mask, crop, size)
    # crop pixels beyond the image carry no evidence (valid 0): a tool leaving the frame is fitted
    # to what is seen; counted as background they pulled it back inside (50-160 deg off at
    # 768x448 with a third of it out of view, experiments/RESULTS.md)
    valid = crop_image(obs.valid, crop, size, cval=0.0)
    if with_color:
        chroma, cmask = crop_image(obs.chroma, crop, size), crop_image(obs.cmask, crop, size)
    else:
        chroma, cmask = jnp.zeros((size, size, 3)), jnp.zeros((size, size))
    return CropObs(crop=crop, mask=mask, valid=valid, chroma=chroma, cmask=cmask)


def _rcfg(cfg: RefineConfig, size: int, color: bool) -> RasterConfig:
    return RasterConfig(size=size, tile=min(cfg.tile, size * size), with_color=color, aggregation=cfg.aggregation,
                        max_edges=cfg.max_contour_edges)


def chroma_mesh(mesh: Mesh) -> Mesh:
    """``mesh`` with its face colours made chromaticities ``rgb / (r + g + b)``: what a render
    compares with the image's chromaticity (shading scales a face's RGB, not its chromaticity)."""
    c = mesh.face_colors
    return mesh._replace(face_colors=c / jnp.maximum(jnp.sum(c, -1, keepdims=True), 1e-3))


def residuals(T, mesh: Mesh, cam, co: CropObs, sigma, cfg: RefineConfig, size: int):
    """Residual vector ``(S*S,)`` (or ``(4*S*S,)`` with colour) of pose ``T`` against ``co``."""
    color = cfg.color_weight > 0
    r = render(chroma_mesh(mesh) if color else mesh, T, cam, co.crop, sigma, _rcfg(cfg, size, color))
    res = (co.valid * (r.sil - co.mask)).reshape(-1)
    if color:
        rc = jnp.sqrt(cfg.color_weight) * co.cmask[..., None] * (r.rgb - r.sil[..., None] * co.chroma)
        res = jnp.concatenate([res, rc.reshape(-1)])
    return res


def color_cost(T, mesh_ch: Mesh, cam, co: CropObs, sigma, cfg: RefineConfig, size: int):
    """``()`` how badly the colours of pose ``T`` fit: the squared difference between the rendered
    chromaticity of ``mesh_ch`` (:func:`chroma_mesh`) and the image's, over the evidence pixels
    ``co.cmask`` (cropped with colour), divided by the rendered coverage of those pixels. It
    tells a two-coloured tool from its turned copy when both silhouettes fit about as well."""
    r = render(mesh_ch, T, cam, co.crop, sigma, _rcfg(cfg, size, True))
    w = co.cmask
    e = jnp.sum(w[..., None] * (r.rgb - r.sil[..., None] * co.chroma) ** 2)
    return e / jnp.maximum(jnp.sum(w * r.sil), 1e-3)


def iou_score(T, mesh: Mesh, cam, co: CropObs, cfg: RefineConfig, size: int):
    """Soft IoU of the render (``score_sigma``) with the mask over valid crop pixels, ``()``."""
    r = render(mesh, T, cam, co.crop, cfg.score_sigma, _rcfg(cfg, size, False))
    s, m, v = r.sil, co.mask, co.valid
    inter = jnp.sum(v * s * m)
    union = jnp.sum(v * (s + m - s * m))
    return inter / jnp.maximum(union, 1e-6)


def lm_refine_multi(T0, res_fn, sigmas, lam0: float = 1e-3, max_rho=0.02, max_phi: float = 0.2):
    """Levenberg-Marquardt over ``res_fn(T, sigma) -> (N,)`` from ``T0 (4, 4)`` with one
    iteration per entry of ``sigmas (n_iter,)``. Each step is scaled down (trust region) so that
    ``|rho| <= max_rho`` (m) and ``|phi| <= max_phi`` (rad). Returns the refined pose ``(4, 4)``."""
    eye6 = jnp.eye(6, dtype=jnp.float32)

    def step(carry, sigma):
        T, lam = carry
        f = lambda xi: res_fn(apply_increment(T, xi), sigma)
        r0, jvp = jax.linearize(f, jnp.zeros(6, jnp.float32))
        J = jax.vmap(jvp)(eye6)  # (6, N)
        A = J @ J.T
        g = J @ r0
        dA = jnp.diag(A)
        M = A + lam * jnp.diag(dA) + 1e-9 * (1.0 + jnp.max(dA)) * eye6
        delta = -jnp.linalg.solve(M, g)
        delta = jnp.where(jnp.all(jnp.isfinite(delta)), delta, 0.0)
        shrink = jnp.minimum(1.0, jnp.minimum(max_rho / (jnp.linalg.norm(delta[:3]) + 1e-12),
                                               max_phi / (jnp.linalg.norm(delta[3:]) + 1e-12)))
        delta = delta * shrink
        c0 = jnp.sum(r0 * r0)
        c1 = jnp.sum(f(delta) ** 2)
        ok = (c1 < c0) & jnp.isfinite(c1)
        T_new = jnp.where(ok, apply_increment(T, delta), T)
        lam = jnp.clip(jnp.where(ok, lam / 3.0, lam * 4.0), 1e-6, 1e6)
        return (T_new, lam), None

    (T, _), _ = jax.lax.scan(step, (T0, jnp.float32(lam0)), jnp.asarray(sigmas, jnp.float32))
    return T


def lm_refine(T0, mesh: Mesh, cam, co: CropObs, sigmas, cfg: RefineConfig, size: int):
    """LM refinement of ``T0 (4, 4)`` against one view's :class:`CropObs`."""
    return lm_refine_multi(T0, lambda T, s: residuals(T, mesh, cam, co, s, cfg, size), sigmas, cfg.lm_lambda0,
                           cfg.max_step_rel * mesh.diameter, cfg.max_step_rot)


def fine_sigmas(cfg: RefineConfig):
    return jnp.asarray(np.geomspace(cfg.sigma_fine[0], cfg.sigma_fine[1], cfg.fine_iters), jnp.float32)


def coarse_hypotheses(mesh_c: Mesh, obs: ViewObs, rotations, cfg: RefineConfig):
    """Score every rotation hypothesis ``(N, 3, 3)`` placed by :func:`init_translation`;
    returns the ``top_k`` poses ``(K, 4, 4)`` and their IoUs ``(K,)``."""
    S = cfg.coarse_size
    crop = crop_from_bbox(obs.bbox, S, cfg.crop_margin)
    co = crop_obs(obs, crop, S, False)
    poses = jax.vmap(lambda R: init_translation(R, mesh_c, obs.cam, obs.bbox))(rotations)
    score = lambda T: iou_score(T, mesh_c, obs.cam, co, cfg, S)
    scores = jax.lax.map(score, poses, batch_size=min(cfg.hyp_batch, poses.shape[0]))
    scores = jnp.where(jnp.isfinite(scores), scores, -1.0)
    top, idx = jax.lax.top_k(scores, cfg.top_k)
    return poses[idx], top


def view_crop(obs: ViewObs, T, mesh: Mesh, size: int, margin: float) -> Crop:
    """Crop around the union of the detected box and the projection at ``T`` (``T`` not differentiated)."""
    bb = projected_bbox(mesh, jax.lax.stop_gradient(T), obs.cam)
    bb = jnp.where(jnp.all(jnp.isfinite(bb)), bb, obs.bbox)
    bb = jnp.where(obs.found, union_bbox(obs.bbox, bb), bb)
    return crop_from_bbox(bb, size, margin)


def refine_from(T0, mesh_f: Mesh, obs: ViewObs, cfg: RefineConfig):
    """Fine LM from ``T0`` on the crop around box and projection; returns ``(T, score)``."""
    S = cfg.fine_size
    crop = view_crop(obs, T0, mesh_f, S, cfg.crop_margin)
    co = crop_obs(obs, crop, S, cfg.color_weight > 0)
    T = lm_refine(T0, mesh_f, obs.cam, co, fine_sigmas(cfg), cfg, S)
    s = iou_score(T, mesh_f, obs.cam, co, cfg, S)
    ok = jnp.all(jnp.isfinite(T)) & jnp.isfinite(s)
    return jnp.where(ok, T, T0), jnp.where(ok, s, 0.0)


def estimate_pose(mesh_c: Mesh, mesh_f: Mesh, obs: ViewObs, rotations, cfg: RefineConfig):
    """Pose from scratch for one view: coarse hypotheses -> coarse LM on the ``top_k`` -> fine LM;
    the best by IoU. Returns ``(T (4, 4), score ())``."""
    T_k, _ = coarse_hypotheses(mesh_c, obs, rotations, cfg)
    S = cfg.coarse_size
    crop = crop_from_bbox(obs.bbox, S, cfg.crop_margin)
    co = crop_obs(obs, crop, S, cfg.color_weight > 0)
    sig_c = jnp.full((cfg.coarse_iters,), cfg.sigma_coarse, jnp.float32)
    T_k = jax.vmap(lambda T: lm_refine(T, mesh_c, obs.cam, co, sig_c, cfg, S))(T_k)
    T_k, s_k = jax.vmap(lambda T: refine_from(T, mesh_f, obs, cfg))(T_k)
    s_k = jnp.where(jnp.isfinite(s_k), s_k, -1.0)
    i = jnp.argmax(s_k)
    return T_k[i], s_k[i]
