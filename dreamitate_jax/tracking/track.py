"""Stereo video tracking of a known tool: detection -> per-view tracking -> stereo fusion.

:func:`track_stereo_video` is the public entry point. Per view, frame by frame (``lax.scan``),
the previous pose warm-starts a fine Levenberg-Marquardt refinement (:mod:`.refine`); when its IoU
score drops below ``redetect_thresh`` (0.8, the released code's re-detection threshold) in either
view, both views are re-initialised from scratch (rotation hypotheses + box) inside a
``lax.cond`` and the better of the two candidates is kept per view. The two views are vmapped.

Fusion (``TrackConfig.fusion``):

* ``"midpoint"`` -- the paper's (Appendix D): :func:`dreamitate_jax.stereo.fuse_stereo_poses`
  (translation = midpoint of the rays through each view's tool origin, rotation = mean).
* ``"joint"`` -- ours: one pose in camera 1 is refined by LM against both views at once
  (rendered into camera 2 through the rig), so the depth comes from both silhouettes rather
  than from two rays. Starts per frame: the midpoint fusion and each view's own estimate (one
  view is often ambiguous -- the hand hides the tool, or it is seen end-on), plus
  ``joint_top_k`` stereo hypotheses (tool centre triangulated from the two boxes, rotation
  hypotheses scored by the IoU summed over both views, refined jointly at the coarse size);
  all are refined and the one with the highest summed IoU is kept (or, with
  ``TrackConfig.axis_smoothing``, the sequence of candidates that best trades the summed IoU
  against turns of the tool's axis between frames: :func:`select_smooth`). Parallel over frames
  and starts (vmapped).

Frames where a view finds no tool, where the pose is non-finite or where the final IoU in
either view is below ``valid_thresh`` are flagged ``valid = False`` (their poses are still
returned, never silently passed off as good).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace
from functools import partial, reduce
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .. import geometry as geo
from .. import stereo
from .detect import DetectConfig, detect_video
from .mesh import Mesh, decimate
from .raster import contour_edge_count, crop_from_bbox
from .refine import (
    RefineConfig,
    ViewObs,
    chroma_mesh,
    color_cost,
    crop_obs,
    estimate_pose,
    iou_score,
    lm_refine_multi,
    make_view_obs,
    refine_from,
    residuals,
    super_fibonacci_rotations,
    view_crop,
)

__all__ = ["TrackConfig", "TrackResult", "track_stereo_video", "track_views", "detect_stereo", "track_inputs",
           "select_smooth", "contour_edge_budget", "candidate_color_costs"]


@dataclass(frozen=True)
class TrackConfig:
    """refine: per-view estimator settings; detect: detection settings;
    coarse_faces / fine_faces: face budgets of the scoring / refinement meshes;
    redetect_thresh: IoU below which a view is re-initialised; valid_thresh: final IoU a frame
    needs in both views to be valid; fusion: "joint" or "midpoint"; joint_iters/joint_sigma:
    the joint refinement's LM iterations and softness schedule (crop px, geometric);
    axis_turns_deg: after the joint refinement, the winner turned about the tool's own z axis
    by each of these angles is refined jointly once more and kept if it fits both views better
    (a thin tool seen small -- the pusher's paddle at 192x112 -- is often refined into a pose
    that fits its shaft and not the paddle's heading, 45-90 deg off; the turns reach the right
    basin). Empty: no second round; neighbour_rounds: then, this many times, each frame's
    neighbours' poses (frames t - 1 and t + 1) are refined jointly against frame t and kept if
    they fit better (a heading found in some frames spreads to the frames that missed it);
    flip_hypotheses: also try the joint winner flipped end to end (turned 180 deg about its own
    x and y axes through the mesh's box centre): a rod-like tool seen small fits its silhouettes
    about as well either way round (the pusher at 192x112, IoU within 0.05), and plain refinement
    never crosses over; axis_smoothing: if > 0, the candidates are chosen jointly over the clip
    (:func:`select_smooth`, a Viterbi pass) to maximise the summed IoU minus ``axis_smoothing``
    times the angle (in units of pi) the tool's z axis turns between consecutive frames, instead
    of frame by frame (used by the neighbour rounds too): a flip is then taken only where the
    silhouettes clearly ask for it. 0: per frame (:func:`_select`); smoothing_order: what
    ``axis_smoothing`` charges: 0, the turn of the z axis alone (turns about the axis are free: a
    rod seen small); n >= 1, the turn of the whole rotation, less any multiple of 360/n deg about
    the tool's z axis (a tool with n-fold symmetry about its axis; 1: none) -- a flip about the
    axis of an asymmetric tool is charged too. The defaults (full-size frames) charge 0.5 per
    180 deg of whole rotation and run one neighbour round: on 24 held-out poses per tool at
    768x448 (``experiments/tracking_accuracy.py --clips 4``) the worst valid frame went from
    178.6 to 0.8 deg (scooper; a half turn about its shaft fitted both views) and from 95.3 to
    23.3 deg (gripper_right), every median and p90 the same or lower (experiments/RESULTS.md);
    sweeps: then this many
    sequential passes through the clip, alternately forwards and backwards (:func:`_sweep`), each
    refining the pose kept at the frame before, moved by how far the triangulated centre of the
    two detection boxes moved, against the next frame: a pose right in some frames reaches all
    of them (the neighbour rounds reach one frame further per round, unmoved);
    contour_edge_margin: where ``refine.max_contour_edges`` is None, :func:`track_inputs` sets it
    to this many times the most active contour edges either mesh shows over the rotation
    hypotheses (:func:`contour_edge_budget`): each render then measures distances to that many
    edges instead of all (~2x faster at 200 faces). 0: all edges; color_select: if > 0, every
    choice among candidates (the selections and the sweeps' comparisons) also charges this
    weight times each candidate's colour cost summed over the views that found the tool
    (:func:`refine.color_cost` at the fine size: rendered chromaticity against the image's, over
    the tool's and its accent's pixels; :func:`candidate_color_costs`). A tool with parts of
    another colour (the two-tone scooper's lining) seen small fits its silhouettes about as
    well turned half a revolution about its axis; its colours tell which way round it is."""

    refine: RefineConfig = field(default_factory=RefineConfig)
    detect: DetectConfig = field(default_factory=DetectConfig)
    coarse_faces: int = 150
    fine_faces: int = 400
    redetect_thresh: float = 0.8
    valid_thresh: float = 0.6
    fusion: str = "joint"
    joint_iters: int = 8
    joint_top_k: int = 8
    joint_sigma: tuple = (1.0, 0.5)
    axis_turns_deg: tuple = ()
    neighbour_rounds: int = 1
    flip_hypotheses: bool = False
    axis_smoothing: float = 0.5
    smoothing_order: int = 1
    sweeps: int = 0
    contour_edge_margin: float = 2.0
    color_select: float = 0.0

    def __post_init__(self):
        if isinstance(self.smoothing_order, bool) or not isinstance(self.smoothing_order, (int, np.integer)) \
                or self.smoothing_order < 0:
            raise ValueError(f"TrackConfig.smoothing_order: must be an int >= 0, got {self.smoothing_order!r}")


class TrackResult(NamedTuple):
    """Tracking output for a ``T``-frame stereo clip.

    T_cam1_tool (T, 4, 4): the fused pose (``TrackConfig.fusion``) in camera 1 -- the action.
    T_cam1_tool_view1 (T, 4, 4): view 1's own estimate (camera 1).
    T_cam2_tool_view2 (T, 4, 4): view 2's own estimate (camera 2).
    T_cam1_tool_midpoint (T, 4, 4): the paper's midpoint fusion of the two (camera 1).
    score (T,): mean over views of the IoU of the fused pose's render with the mask.
    score_views (T, 2): those per-view IoUs; found (T, 2): a tool was detected in the view.
    valid (T,): found in both views, finite, and IoU >= valid_thresh in both.
    """

    T_cam1_tool: jnp.ndarray
    T_cam1_tool_view1: jnp.ndarray
    T_cam2_tool_view2: jnp.ndarray
    T_cam1_tool_midpoint: jnp.ndarray
    score: jnp.ndarray
    score_views: jnp.ndarray
    found: jnp.ndarray
    valid: jnp.ndarray


def _check_frames(frames, name):
    f = np.asarray(frames)
    if f.ndim != 4 or f.shape[-1] != 3 or f.dtype != np.uint8:
        raise ValueError(f"track_stereo_video: {name} must be (T, H, W, 3) uint8 RGB, got {f.shape} {f.dtype}")
    if f.shape[0] == 0:
        raise ValueError(f"track_stereo_video: {name} has no frames")
    return f


def detect_stereo(frames1, frames2, tool_rgb=None, cfg: DetectConfig = DetectConfig(),
                  background1=None, background2=None):
    """Host-side (OpenCV) detection for both views -> list of two detection tuples."""
    return [detect_video(frames1, background1, tool_rgb, cfg), detect_video(frames2, background2, tool_rgb, cfg)]


def _default_pose(cam):
    """A placeholder pose 0.5 m along the optical axis (score 0: triggers initialisation)."""
    del cam
    return geo.make_pose(jnp.eye(3), jnp.array([0.0, 0.0, 0.5]))


def track_views(mesh_c: Mesh, mesh_f: Mesh, obs: ViewObs, rotations, cfg: TrackConfig):
    """Per-view video tracking. ``obs`` fields have leading dims ``(V, T)``; returns
    ``T (V, T, 4, 4)`` and ``score (V, T)``. Jittable (``cfg`` static)."""
    rc = cfg.refine
    V = obs.mask.shape[0]
    obs_t = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), obs)  # (T, V, ...)

    def step(carry, o):
        T_prev, s_prev = carry
        T_w, s_w = jax.vmap(refine_from, in_axes=(0, None, 0, None))(T_prev, mesh_f, o, rc)
        need = jnp.any((s_w < cfg.redetect_thresh) & o.found)

        def reinit(_):
            T_r, s_r = jax.vmap(estimate_pose, in_axes=(None, None, 0, None, None))(mesh_c, mesh_f, o, rotations, rc)
            better = s_r > s_w
            return jnp.where(better[:, None, None], T_r, T_w), jnp.where(better, s_r, s_w)

        T_n, s_n = jax.lax.cond(need, reinit, lambda _: (T_w, s_w), None)
        # a view without a detection keeps the previous pose as its warm start (output flagged)
        T_c = jnp.where(o.found[:, None, None], T_n, T_prev)
        s_c = jnp.where(o.found, s_n, 0.0)
        return (T_c, s_c), (T_n, jnp.where(o.found, s_n, 0.0))

    T0 = jax.vmap(_default_pose)(obs.cam[:, 0])
    _, (T_all, s_all) = jax.lax.scan(step, (T0, jnp.zeros((V,), jnp.float32)), obs_t)
    return jnp.swapaxes(T_all, 0, 1), jnp.swapaxes(s_all, 0, 1)


@partial(jax.jit, static_argnames=("cfg", "size", "crop_bbox"))
def _joint_refine(T_init, mesh_f: Mesh, o1: ViewObs, o2: ViewObs, T_c2_c1, cfg: TrackConfig, size=None,
                  sigmas=None, crop_bbox: bool = False):
    """Refine one camera-1 pose ``(4, 4)`` against both views; returns ``(T, iou (2,))``.
    Defaults: the fine size and the joint schedule; ``crop_bbox`` crops around the detections
    only (coarse stage, where the start can be far off)."""
    rc = cfg.refine
    S = rc.fine_size if size is None else size
    with_color = rc.color_weight > 0
    if crop_bbox:
        c1, c2 = crop_from_bbox(o1.bbox, S, rc.crop_margin), crop_from_bbox(o2.bbox, S, rc.crop_margin)
    else:
        c1 = view_crop(o1, T_init, mesh_f, S, rc.crop_margin)
        c2 = view_crop(o2, T_c2_c1 @ T_init, mesh_f, S, rc.crop_margin)
    co1, co2 = crop_obs(o1, c1, S, with_color), crop_obs(o2, c2, S, with_color)
    w1 = o1.found.astype(jnp.float32)
    w2 = o2.found.astype(jnp.float32)

    def res(T, s):
        r1 = residuals(T, mesh_f, o1.cam, co1, s, rc, S)
        r2 = residuals(T_c2_c1 @ T, mesh_f, o2.cam, co2, s, rc, S)
        return jnp.concatenate([w1 * r1, w2 * r2])

    if sigmas is None:
        sigmas = jnp.asarray(np.geomspace(cfg.joint_sigma[0], cfg.joint_sigma[1], cfg.joint_iters), jnp.float32)
    T = lm_refine_multi(T_init, res, sigmas, rc.lm_lambda0, rc.max_step_rel * mesh_f.diameter, rc.max_step_rot)
    T = jnp.where(jnp.all(jnp.isfinite(T)), T, T_init)
    ious = jnp.stack([iou_score(T, mesh_f, o1.cam, co1, rc, S), iou_score(T_c2_c1 @ T, mesh_f, o2.cam, co2, rc, S)])
    return T, ious


def _ray(o: ViewObs):
    """Camera-frame direction (z = 1) through the centre of the view's detection box."""
    cu, cv = 0.5 * (o.bbox[0] + o.bbox[2]), 0.5 * (o.bbox[1] + o.bbox[3])
    return jnp.array([(cu - o.cam[2]) / o.cam[0], (cv - o.cam[3]) / o.cam[1], 1.0])


def _box_centre(o1: ViewObs, o2: ViewObs, T_c1_c2):
    """The point (camera 1) nearest the rays through both detection boxes' centres and whether it
    is usable (rays not parallel, the tool found in both views): ``(p (3,), ok)``."""
    p, ok = stereo.triangulate_midpoint(jnp.zeros(3), _ray(o1), T_c1_c2[:3, 3], T_c1_c2[:3, :3] @ _ray(o2))
    return p, ok & o1.found & o2.found


def _joint_hypotheses(mesh_c: Mesh, o1: ViewObs, o2: ViewObs, rotations, T_c1_c2, cfg: TrackConfig):
    """Stereo initialisation: the tool centre triangulated from the two boxes' centres (midpoint
    of the rays), every rotation hypothesis placed there and scored by the summed IoU in both
    views; the ``joint_top_k`` best, refined jointly at the coarse size. Returns ``(K, 4, 4)``."""
    rc = cfg.refine
    S = rc.coarse_size
    p, ok = _box_centre(o1, o2, T_c1_c2)
    p = jnp.where(ok, p, _ray(o1) * o1.cam[0] * mesh_c.diameter / jnp.maximum(o1.bbox[2] - o1.bbox[0], 2.0))
    c_obj = 0.5 * (mesh_c.verts.min(0) + mesh_c.verts.max(0))
    poses = jax.vmap(lambda R: geo.make_pose(R, p - R @ c_obj))(rotations)
    T_c2_c1 = geo.pose_inverse(T_c1_c2)
    co1 = crop_obs(o1, crop_from_bbox(o1.bbox, S, rc.crop_margin), S, False)
    co2 = crop_obs(o2, crop_from_bbox(o2.bbox, S, rc.crop_margin), S, False)

    def score(T):
        return iou_score(T, mesh_c, o1.cam, co1, rc, S) + iou_score(T_c2_c1 @ T, mesh_c, o2.cam, co2, rc, S)

    sc = jax.lax.map(score, poses, batch_size=min(rc.hyp_batch, poses.shape[0]))
    sc = jnp.where(jnp.isfinite(sc), sc, -1.0)
    _, idx = jax.lax.top_k(sc, cfg.joint_top_k)
    sig = jnp.full((rc.coarse_iters,), rc.sigma_coarse, jnp.float32)
    T_k, _ = jax.vmap(lambda T: _joint_refine(T, mesh_c, o1, o2, T_c2_c1, cfg, S, sig, True))(poses[idx])
    return T_k


def _scores_at(T_c1, mesh_f, o1, o2, T_c2_c1, rc):
    S = rc.fine_size
    co1 = crop_obs(o1, view_crop(o1, T_c1, mesh_f, S, rc.crop_margin), S, False)
    co2 = crop_obs(o2, view_crop(o2, T_c2_c1 @ T_c1, mesh_f, S, rc.crop_margin), S, False)
    return jnp.stack([iou_score(T_c1, mesh_f, o1.cam, co1, rc, S), iou_score(T_c2_c1 @ T_c1, mesh_f, o2.cam, co2, rc, S)])


def _turns_about_z(angles_deg) -> np.ndarray:
    """``(A, 4, 4)`` float32 rotations about z by ``angles_deg`` (right-multiplied: the tool's own axis)."""
    a = np.radians(np.asarray(angles_deg, np.float64))
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = np.cos(a), -np.sin(a), np.sin(a), np.cos(a)
    return T.astype(np.float32)


def _fit(T, iou, found):
    """A candidate's score: its IoUs ``iou (..., 2)`` summed over the views that found the tool
    (``found (..., 2)``); -1e3 for a non-finite pose ``T (..., 4, 4)`` (never chosen over a finite one)."""
    u = jnp.sum(jnp.where(found, iou, 0.0), -1)
    return jnp.where(jnp.all(jnp.isfinite(T), (-1, -2)), u, -1e3)


def candidate_color_costs(T_c, mesh_ch: Mesh, o1: ViewObs, o2: ViewObs, T_c2_c1, cfg: TrackConfig):
    """``(C,)`` colour costs of one frame's candidates ``T_c (C, 4, 4)`` (camera 1):
    :func:`refine.color_cost` at the fine size and the joint schedule's last softness, summed
    over the views that found the tool; 1e3 where it is not finite. ``mesh_ch``: the fine mesh
    with chromaticity colours (:func:`refine.chroma_mesh`). Candidates are rendered one at a
    time (``lax.map``): a colour render holds every crop pixel against every face."""
    rc = cfg.refine
    S = rc.fine_size
    sigma = float(cfg.joint_sigma[-1])

    def view(T, o):
        co = crop_obs(o, view_crop(o, T, mesh_ch, S, rc.crop_margin), S, True)
        return jnp.where(o.found, color_cost(T, mesh_ch, o.cam, co, sigma, rc, S), 0.0)

    out = jax.lax.map(lambda T: view(T, o1) + view(T_c2_c1 @ T, o2), T_c)
    return jnp.where(jnp.isfinite(out), out, 1e3)


def _select(T_c, iou_c, found, penalty=None):
    """Per frame, the candidate ``(T, C, 4, 4)`` with the highest IoU ``(T, C, 2)`` summed over
    the views that found the tool, less ``penalty (T, C)`` if given (a non-finite candidate
    never); returns ``(T (T, 4, 4), iou (T, 2))``."""
    u = _fit(T_c, iou_c, found[:, None, :])
    best = jnp.argmax(u if penalty is None else u - penalty, -1)
    return (jnp.take_along_axis(T_c, best[:, None, None, None], 1)[:, 0],
            jnp.take_along_axis(iou_c, best[:, None, None], 1)[:, 0])


def _flips_about_centre(centre) -> jnp.ndarray:
    """``(2, 4, 4)``: 180-deg turns about the tool's x and y axes through ``centre`` (3,), right-multiplied."""
    Rs = jnp.asarray(np.stack([np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0])]), jnp.float32)
    c = jnp.asarray(centre, jnp.float32)
    return jax.vmap(lambda R: geo.make_pose(R, c - R @ c))(Rs)


def _turn_angle(Ra, Rb, order: int = 0):
    """Angle (rad) between rotations ``Ra (..., 3, 3)`` and ``Rb`` (broadcast): ``order`` 0, of
    their z axes; n >= 1, of the whole rotations, the least over ``Rb`` turned by k 360/n deg
    about its own z axis (k = 0 .. n - 1)."""
    if order == 0:  # unit z axes (a refined rotation may be slightly off orthonormal)
        za, zb = Ra[..., :, 2], Rb[..., :, 2]
        norms = jnp.maximum(jnp.linalg.norm(za, axis=-1) * jnp.linalg.norm(zb, axis=-1), 1e-9)
        return jnp.arccos(jnp.clip(jnp.sum(za * zb, -1) / norms, -1.0, 1.0))
    angs = []
    for k in range(int(order)):
        a = 2.0 * np.pi * k / order
        Rz = jnp.asarray([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]], Rb.dtype)
        angs.append(geo.rotation_angle(Ra, Rb @ Rz))
    return reduce(jnp.minimum, angs)


def select_smooth(T_c, iou_c, found, weight: float, penalty=None, order: int = 0):
    """Candidates chosen jointly over the clip by dynamic programming (Viterbi).

    ``T_c (T, C, 4, 4)`` candidate poses, ``iou_c (T, C, 2)`` their IoUs, ``found (T, 2)``.
    Maximises ``sum_t u_t(c_t) - weight * sum_t angle(z(c_{t-1}), z(c_t)) / pi`` where ``u`` is
    the IoU summed over the views that found the tool and ``z`` a candidate's z axis (turns about
    that axis, which symmetric tools make ambiguous, cost nothing). Links into or out of a frame
    with no detection in either view cost nothing (nothing is known there); a non-finite
    candidate is never chosen where a finite one exists. Returns ``(T (T, 4, 4), iou (T, 2))``
    like :func:`_select`; with ``weight = 0`` the same choice. ``penalty (T, C)``: subtracted
    from ``u`` (the colour costs of ``TrackConfig.color_select``). ``order`` >= 1 charges the turn
    of the whole rotation instead of the z axis's, modulo ``order``-fold turns about z
    (:func:`_turn_angle`; ``TrackConfig.smoothing_order``)."""
    finite = jnp.all(jnp.isfinite(T_c), (-1, -2))
    u = _fit(T_c, iou_c, found[:, None, :])  # (T, C)
    if penalty is not None:
        u = u - penalty
    R = jnp.where(finite[..., None, None], T_c[..., :3, :3], jnp.eye(3, dtype=T_c.dtype))
    turn = _turn_angle(R[:-1, :, None], R[1:, None, :], order)  # (T-1, C_prev, C)
    seen = jnp.any(found, -1)
    link = (seen[:-1] & seen[1:]).astype(jnp.float32)[:, None, None]
    pair = weight * link * turn / jnp.pi

    def fwd(acc, xs):
        p, ut = xs
        tot = acc[:, None] - p  # (C_prev, C)
        back = jnp.argmax(tot, 0)
        return jnp.max(tot, 0) + ut, back

    acc, backs = jax.lax.scan(fwd, u[0], (pair, u[1:]))  # backs (T-1, C)
    last = jnp.argmax(acc)

    def bwd(j, b):
        i = b[j]
        return i, i

    _, prev = jax.lax.scan(bwd, last, backs, reverse=True)  # prev[t] = choice at frame t
    best = jnp.concatenate([prev, last[None]])
    return (jnp.take_along_axis(T_c, best[:, None, None, None], 1)[:, 0],
            jnp.take_along_axis(iou_c, best[:, None, None], 1)[:, 0])


def _sweep(T_s, iou_s, mesh_f: Mesh, o1: ViewObs, o2: ViewObs, found, box, box_ok, T_c2_c1, cfg: TrackConfig,
           reverse=False, mesh_ch=None):
    """One sequential pass through the clip (backwards if ``reverse``).

    At each frame, the pose kept at the frame before is moved by how far the stereo box centre
    moved between the two frames (``box (T, 3)``, where both are usable, ``box_ok (T,)``;
    :func:`_box_centre`), refined jointly against this frame, and kept instead of this frame's
    selection ``T_s (T, 4, 4)`` (IoUs ``iou_s (T, 2)``) if it scores better: summed IoU less
    ``axis_smoothing`` x the z-axis turn from the frame before / pi. A pose found anywhere thus
    reaches every frame, not only the neighbours (across frames without the tool too). Returns
    the propagated poses and their IoUs ``(T, 4, 4), (T, 2)``: candidates for the final selection.
    With ``cfg.color_select``, both poses' colour costs (``mesh_ch``) are charged too."""
    seen = jnp.any(found, -1)

    def gain(T, iou, f, T_prev, link, a, b):
        g = _fit(T, iou, f) - cfg.axis_smoothing * link * _turn_angle(T_prev[:3, :3], T[:3, :3],
                                                                       cfg.smoothing_order) / jnp.pi
        if cfg.color_select > 0:
            g = g - cfg.color_select * candidate_color_costs(T[None], mesh_ch, a, b, T_c2_c1, cfg)[0]
        return g

    def step(carry, xs):
        T_prev, has_prev, b_prev, ok_prev = carry  # the pose kept at the last frame that saw the tool
        T_k, iou_k, a, b, f, seen_t, b_t, ok_t = xs
        # started where the detections moved to (the tool can move ~0.4 of its length a frame)
        shift = jnp.where(ok_prev & ok_t, b_t - b_prev, 0.0)
        T_start = T_prev.at[:3, 3].add(shift)
        T_p, iou_p = _joint_refine(T_start, mesh_f, a, b, T_c2_c1, cfg)
        link = has_prev.astype(jnp.float32)
        take = gain(T_p, iou_p, f, T_prev, link, a, b) > gain(T_k, iou_k, f, T_prev, link, a, b)
        T_keep = jnp.where(take, T_p, T_k)
        # a frame without the tool in either view passes the last pose on unchanged
        carry = (jnp.where(seen_t, T_keep, T_prev), has_prev | seen_t, jnp.where(seen_t, b_t, b_prev),
                 jnp.where(seen_t, ok_t, ok_prev))
        return carry, (T_p, iou_p)

    xs = (T_s, iou_s, o1, o2, found, seen, box, box_ok)
    init = (T_s[-1] if reverse else T_s[0], jnp.array(False), jnp.zeros(3), jnp.array(False))
    _, (T_p, iou_p) = jax.lax.scan(step, init, xs, reverse=reverse)
    return T_p, iou_p


@partial(jax.jit, static_argnames=("cfg",))
def _track_core(mesh_c, mesh_f, obs, rotations, rig, cfg: TrackConfig):
    T_views, s_views = track_views(mesh_c, mesh_f, obs, rotations, cfg)
    T1, T2 = T_views[0], T_views[1]
    T_mid = stereo.fuse_stereo_poses(T1, T2, rig)
    T_c1_c2 = rig.T_cam1_cam2
    T_c2_c1 = geo.pose_inverse(T_c1_c2)
    found = jnp.swapaxes(obs.found, 0, 1)  # (T, 2)
    # a frame seen in one view only: fall back to that view's pose for the fused estimate
    T_single = jnp.where(found[:, :1, None], T1, T_c1_c2 @ T2)
    mid_ok = jnp.all(jnp.isfinite(T_mid), axis=(-1, -2)) & found[:, 0] & found[:, 1]
    T_mid = jnp.where(mid_ok[:, None, None], T_mid, T_single)
    o1 = jax.tree.map(lambda x: x[0], obs)
    o2 = jax.tree.map(lambda x: x[1], obs)
    if cfg.fusion == "joint":
        # candidates: the midpoint fusion and each view's own estimate (one view is often
        # ambiguous -- the hand hides the tool, or it is seen end-on); refined jointly, best kept
        cands = jnp.stack([T_mid, T1, T_c1_c2 @ T2], 1)  # (T, 3, 4, 4)
        if cfg.joint_top_k > 0:
            T_h = jax.vmap(_joint_hypotheses, in_axes=(None, 0, 0, None, None, None))(
                mesh_c, o1, o2, rotations, T_c1_c2, cfg)  # (T, K, 4, 4)
            cands = jnp.concatenate([cands, T_h], 1)
        joint = jax.vmap(jax.vmap(_joint_refine, in_axes=(0, None, None, None, None, None)),
                         in_axes=(0, None, 0, 0, None, None))
        T_c, iou_c = joint(cands, mesh_f, o1, o2, T_c2_c1, cfg)  # (T, C, 4, 4), (T, C, 2)
        if cfg.axis_smoothing > 0:
            choose = partial(select_smooth, found=found, weight=cfg.axis_smoothing, order=cfg.smoothing_order)
        else:
            choose = partial(_select, found=found)
        mesh_ch = chroma_mesh(mesh_f)
        colour = jax.vmap(candidate_color_costs, in_axes=(0, None, 0, 0, None, None))
        pens = []  # the candidates' colour costs, (T, C) in pieces as candidates are added

        def select(T_c, iou_c):
            if cfg.color_select <= 0:
                return choose(T_c, iou_c)
            done = sum(p.shape[1] for p in pens)
            if done < T_c.shape[1]:
                pens.append(colour(T_c[:, done:], mesh_ch, o1, o2, T_c2_c1, cfg))
            return choose(T_c, iou_c, penalty=cfg.color_select * jnp.concatenate(pens, 1))
        extra = []
        if cfg.axis_turns_deg:
            extra.append(jnp.asarray(_turns_about_z(cfg.axis_turns_deg)))  # (A, 4, 4)
        if cfg.flip_hypotheses:
            extra.append(_flips_about_centre(0.5 * (mesh_f.verts.min(0) + mesh_f.verts.max(0))))
        if extra:
            moves = jnp.concatenate(extra)
            T_t, iou_t = joint(select(T_c, iou_c)[0][:, None] @ moves[None], mesh_f, o1, o2, T_c2_c1, cfg)
            T_c, iou_c = jnp.concatenate([T_c, T_t], 1), jnp.concatenate([iou_c, iou_t], 1)
        for _ in range(cfg.neighbour_rounds):
            T_s = select(T_c, iou_c)[0]
            nb = jnp.stack([jnp.concatenate([T_s[:1], T_s[:-1]]), jnp.concatenate([T_s[1:], T_s[-1:]])], 1)
            T_n, iou_n = joint(nb, mesh_f, o1, o2, T_c2_c1, cfg)
            T_c, iou_c = jnp.concatenate([T_c, T_n], 1), jnp.concatenate([iou_c, iou_n], 1)
        if cfg.sweeps:
            box, box_ok = jax.vmap(_box_centre, in_axes=(0, 0, None))(o1, o2, T_c1_c2)
        for k in range(cfg.sweeps):
            T_n, iou_n = _sweep(*select(T_c, iou_c), mesh_f, o1, o2, found, box, box_ok, T_c2_c1, cfg,
                                reverse=k % 2 == 1, mesh_ch=mesh_ch)
            T_c, iou_c = jnp.concatenate([T_c, T_n[:, None]], 1), jnp.concatenate([iou_c, iou_n[:, None]], 1)
        T_fused, ious = select(T_c, iou_c)
    elif cfg.fusion == "midpoint":
        T_fused = T_mid
        ious = jax.vmap(_scores_at, in_axes=(0, None, 0, 0, None, None))(T_mid, mesh_f, o1, o2, T_c2_c1, cfg.refine)
    else:
        raise ValueError(f"TrackConfig.fusion must be 'joint' or 'midpoint', got {cfg.fusion!r}")
    ious = jnp.where(found, ious, 0.0)
    finite = jnp.all(jnp.isfinite(T_fused), axis=(-1, -2))
    valid = finite & jnp.all(found, -1) & jnp.all(ious >= cfg.valid_thresh, -1) & (T_fused[:, 2, 3] > 0)
    return TrackResult(
        T_cam1_tool=T_fused,
        T_cam1_tool_view1=T1,
        T_cam2_tool_view2=T2,
        T_cam1_tool_midpoint=T_mid,
        score=jnp.mean(ious, -1),
        score_views=ious,
        found=found,
        valid=valid,
    )


def prepare_meshes(mesh: Mesh, cfg: TrackConfig):
    """The scoring and refinement meshes (decimated to the config's face budgets)."""
    return decimate(mesh, cfg.coarse_faces), decimate(mesh, cfg.fine_faces)


@jax.jit
def _max_contour_edges(mesh: Mesh, rotations):
    """The most active contour edges of ``mesh`` over ``rotations (N, 3, 3)``, each seen from 3
    and 12 diameters away (strong and weak perspective), the mesh ~100 px across."""
    c_obj = 0.5 * (mesh.verts.min(0) + mesh.verts.max(0))

    def count(R, dist):
        z = dist * mesh.diameter
        cam = jnp.stack([100.0 * dist, 100.0 * dist, 0.0, 0.0])
        return contour_edge_count(mesh, geo.make_pose(R, jnp.array([0.0, 0.0, z]) - R @ c_obj), cam)

    return jnp.maximum(jnp.max(jax.vmap(count, (0, None))(rotations, 3.0)),
                       jnp.max(jax.vmap(count, (0, None))(rotations, 12.0)))


_BUDGETS: dict = {}  # content hash of (meshes, rotations) -> most active contour edges


def contour_edge_budget(meshes, rotations, margin: float) -> int:
    """``RefineConfig.max_contour_edges`` for ``meshes`` (the scoring and refinement meshes):
    ``margin`` times the most active contour edges any of them shows over ``rotations``, rounded
    up to a multiple of 8 (at most all the edges of the largest). The count is remembered per
    content of the meshes and rotations (~1 s on a CPU for the full-size settings' 1024)."""
    h = hashlib.sha1()
    for a in [x for m in meshes for x in (m.verts, m.faces)] + [rotations]:
        a = np.ascontiguousarray(np.asarray(a))
        h.update(str((a.shape, a.dtype)).encode())
        h.update(a.tobytes())
    key = h.hexdigest()
    if key not in _BUDGETS:
        _BUDGETS[key] = max(int(_max_contour_edges(m, rotations)) for m in meshes)
    n_max = max(int(m.edge_faces.shape[0]) for m in meshes)
    return int(min(n_max, 8 * -(-int(np.ceil(margin * max(_BUDGETS[key], 1))) // 8)))


def track_stereo_video(frames1, frames2, rig, mesh: Mesh, tool_rgb=None, *, config: Optional[TrackConfig] = None,
                       background1=None, background2=None, meshes=None) -> TrackResult:
    """Track ``mesh`` through a stereo clip.

    ``frames1, frames2 (T, H, W, 3) uint8`` RGB from cameras 1 and 2 of ``rig`` (a
    ``StereoRig`` whose intrinsics match the frames' size); ``tool_rgb`` the tool's colour
    (0..255 or [0, 1] floats) enables colour segmentation. The empty scene for background
    subtraction is each view's frame 0 unless ``background1/2`` are given. ``meshes`` may pass
    precomputed ``prepare_meshes(mesh, config)``. Returns a :class:`TrackResult`.
    """
    cfg = TrackConfig() if config is None else config
    f1, f2 = _check_frames(frames1, "frames1"), _check_frames(frames2, "frames2")
    if f1.shape != f2.shape:
        raise ValueError(f"track_stereo_video: frames1 {f1.shape} and frames2 {f2.shape} differ in shape")
    H, W = f1.shape[1:3]
    for name, cam in (("rig.cam1", rig.cam1), ("rig.cam2", rig.cam2)):
        if (int(cam.width), int(cam.height)) != (W, H):
            raise ValueError(f"track_stereo_video: {name} is {cam.width}x{cam.height} but the frames are {W}x{H}"
                             " (resize the rig with StereoRig.crop_resize)")
    if not isinstance(mesh, Mesh):
        raise ValueError("track_stereo_video: mesh must be a tracking.mesh.Mesh (use load_mesh)")
    if cfg.fusion not in ("joint", "midpoint"):
        raise ValueError(f"TrackConfig.fusion must be 'joint' or 'midpoint', got {cfg.fusion!r}")
    return _track_core(*track_inputs(f1, f2, rig, mesh, tool_rgb, cfg, background1, background2, meshes))


def track_inputs(frames1, frames2, rig, mesh: Mesh, tool_rgb=None, cfg: TrackConfig = TrackConfig(),
                 background1=None, background2=None, meshes=None):
    """Host side of :func:`track_stereo_video` (mesh decimation, detection, observations):
    the arguments ``(mesh_c, mesh_f, obs, rotations, rig, cfg)`` of its jitted core, e.g. to
    time the compile on its own (``_track_core.lower(*args).compile()``)."""
    f1, f2 = np.asarray(frames1), np.asarray(frames2)
    mesh_c, mesh_f = prepare_meshes(mesh, cfg) if meshes is None else meshes
    dets = detect_stereo(f1, f2, tool_rgb, cfg.detect, background1, background2)
    cams = [np.array([c.fx, c.fy, c.cx, c.cy], np.float32) for c in (rig.cam1, rig.cam2)]
    T_len = f1.shape[0]
    obs = make_view_obs(
        mask=np.stack([d.mask for d in dets]),
        ignore=np.stack([d.ignore for d in dets]),
        image=np.stack([f1, f2]),
        bbox=np.stack([d.bbox for d in dets]),
        found=np.stack([d.found for d in dets]),
        cam=np.stack([np.broadcast_to(c, (T_len, 4)) for c in cams]),
        accent=np.stack([d.accent for d in dets]),
    )
    rotations = jnp.asarray(super_fibonacci_rotations(cfg.refine.n_hypotheses))
    if cfg.refine.max_contour_edges is None and cfg.contour_edge_margin > 0:
        k = contour_edge_budget((mesh_c, mesh_f), rotations, cfg.contour_edge_margin)
        cfg = replace(cfg, refine=replace(cfg.refine, max_contour_edges=k))
    return mesh_c, mesh_f, obs, rotations, rig, cfg
