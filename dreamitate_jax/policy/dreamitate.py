"""The Dreamitate policy: stereo image pair -> generated stereo video -> tracked tool -> world trajectory.

:meth:`DreamitatePolicy.act` runs the paper's loop (Sections 3-4) on one or several
observations, each as a batch of ``samples`` plans:

1. **prepare** -- both camera images are centre-cropped to the model's aspect and resized
   (``cv2.INTER_AREA``), and the rig follows (:func:`dreamitate_jax.realrig.prepare_stereo_pair`);
2. **generate** -- one batched call of the video model over observations x samples
   (:func:`make_generate_fn`: ``vmap`` of the pipeline over per-clip PRNG keys, so a clip's
   video depends only on its own key, not on what else is in the batch);
3. **unpack** -- packed frame 0 is the camera-1 input (discarded), frames ``1..split-1`` are
   camera 1 and ``split..T-1`` camera 2 at the same times (:func:`unpack_stereo`);
4. **track** -- each stereo clip is tracked with the tool's CAD mesh; the background for the
   tracker's subtraction is each view's *input image* (the empty scene, as frame 0 of the
   training videos); the two views are fused (:mod:`dreamitate_jax.tracking.track`);
5. **to the world** -- ``T_world_tool = T_world_cam1 @ T_cam1_tool`` with the rig's camera-1
   extrinsic (:func:`camera_to_world`). The IK of :mod:`dreamitate_jax.sim.execute` takes
   *tool* poses: our tool frame is the robot flange frame (the tool's mount point,
   :mod:`dreamitate_jax.sim.tools`), so the mount offset ``T_flange_tool`` is the identity; it
   is applied anyway (``PolicyConfig.T_flange_tool``) for a tool mounted with an offset;
6. **symmetry** -- a tracked tool that is symmetric (the pusher: 180 deg about its axis) may
   flip between its equivalent poses from frame to frame; the trajectory is made continuous
   (:func:`unwrap_symmetry`);
7. **check** -- single-frame outliers (a frame far from both its neighbours, which agree) are
   dropped from the valid frames (:func:`reject_outliers`); a plan is ``usable`` only if enough frames were tracked, every pose is finite,
   consecutive poses do not jump implausibly, and no tool point goes below the table
   (:func:`check_plan`); the reason is recorded otherwise. Invalid frames of a usable plan are
   filled from their valid neighbours, untracked first frames as a descent from above onto the
   first tracked pose (:func:`fill_invalid`). An unusable plan is never
   executed: the caller re-samples or skips it (:mod:`dreamitate_jax.evaluate` does both).

Generation and tracking are injectable (``generate_fn``, ``track_fn``), so tests and
researchers can feed a known video or a different tracker; every step is also a plain
function that can be called on its own.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .. import geometry as geo
from ..camera import StereoRig

__all__ = ["PolicyConfig", "StereoObs", "ActionPlan", "PlanCheck", "DreamitatePolicy", "make_generate_fn",
           "make_track_fn", "default_track_config", "tool_rgb", "unwrap_symmetry", "symmetry_rotations",
           "TOOL_SYMMETRIES", "unpack_stereo", "camera_to_world", "check_plan", "fill_invalid", "prepare_observation",
           "plan_tool_trajectory", "make_tools_track_fn", "reject_outliers", "padded_rows", "batch_bucket"]


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Static settings of the policy.

    width, height: model resolution; num_frames / split: the stereo packing (25 = 13 + 12);
    fps: frame rate of the generated video = waypoint rate of the trajectory;
    fps_id, motion_bucket_id, num_steps, guidance, cond_aug: the sampler's conditioning;
    samples: plans per observation; max_batch: clips per generation call;
    tool: the tool's name (:mod:`dreamitate_jax.sim.tools`; its mesh, colour and tip points);
    several tools (bimanual rotation) joined with "+" in the scene's arm order
    ("gripper_left+gripper_right"): each is tracked in the video on its own (its own mesh and
    colour), and a plan is usable only if every tool's trajectory is;
    T_flange_tool: (4, 4) tool frame in the robot flange frame (identity for our tools);
    min_valid: tracked frames (of ``split - 1``) a plan needs; max_step_m / max_step_deg:
    largest plausible motion between consecutive frames (the push-shape demonstrator's re-grip
    between two pushes turns the tool by up to 65 deg in one 6-fps frame); table_z /
    table_margin: a tool point below ``table_z - table_margin`` makes a plan implausible; approach_lift_m: untracked
    leading / trailing frames descend onto / retreat up from the first / last tracked pose
    over this height (:func:`fill_invalid`).
    """

    width: int = 192
    height: int = 112
    num_frames: int = 25
    split: int = 13
    fps: float = 6.0
    fps_id: int = 6
    motion_bucket_id: int = 200
    num_steps: int = 30
    guidance: float = 1.0
    cond_aug: float = 0.02
    samples: int = 4
    max_batch: int = 16
    tool: str = "pusher"
    T_flange_tool: tuple = tuple(map(tuple, np.eye(4).tolist()))
    min_valid: int = 8
    max_step_m: float = 0.12
    max_step_deg: float = 90.0
    table_z: float = 0.0
    table_margin: float = 0.03
    approach_lift_m: float = 0.05

    @property
    def n_steps_per_view(self) -> int:
        return self.split - 1

    @property
    def tools(self) -> tuple:
        """The tools' names, one per arm."""
        return tuple(self.tool.split("+"))

    def __post_init__(self):
        if not 0 < self.split < self.num_frames or self.num_frames - self.split != self.split - 1:
            raise ValueError(f"PolicyConfig: split {self.split} must give equal views: num_frames = 2 * split - 1 "
                             f"(got num_frames {self.num_frames})")
        if self.samples < 1 or self.max_batch < 1:
            raise ValueError(f"PolicyConfig: samples ({self.samples}) and max_batch ({self.max_batch}) must be >= 1")
        if not 0 < self.min_valid <= self.split - 1:
            raise ValueError(f"PolicyConfig: min_valid {self.min_valid} must be in [1, {self.split - 1}]")
        if np.asarray(self.T_flange_tool).shape != (4, 4):
            raise ValueError("PolicyConfig: T_flange_tool must be 4x4")
        from ..sim.tools import TOOLS

        bad = [t for t in self.tools if t not in TOOLS]
        if bad:
            raise ValueError(f"PolicyConfig: unknown tool(s) {bad} in {self.tool!r}; expected names of {sorted(TOOLS)} "
                             f"joined with '+'")


class StereoObs(NamedTuple):
    """One stereo observation at camera resolution: image1, image2 (H, W, 3) uint8 RGB from
    cameras 1 and 2 of ``rig`` (a :class:`StereoRig` whose intrinsics match the images)."""

    image1: np.ndarray
    image2: np.ndarray
    rig: StereoRig


class PlanCheck(NamedTuple):
    usable: bool
    reason: str  # "" when usable


class ActionPlan(NamedTuple):
    """``S`` plans for one observation (``T = split - 1`` time steps at ``fps``). With K > 1
    tools (``PolicyConfig.tools``) the pose arrays carry a tool axis after time: ``(S, T, K, 4, 4)``,
    and ``score`` / ``valid`` are ``(S, T, K)``.

    video (S, num_frames, h, w, 3) uint8: the generated packed stereo videos;
    inputs (2, h, w, 3) uint8: the two conditioning images (model resolution);
    rig: the rig at model resolution;
    T_cam1_tool (S, T, 4, 4): tracked, fused tool poses in camera 1 (raw, invalid frames included);
    T_world_tool (S, T, 4, 4): the executable trajectory -- world tool poses with the mount
    offset applied and invalid frames filled (meaningful only where ``usable``);
    score (S, T), valid (S, T): the tracker's per-frame IoU score and validity;
    usable (S,) bool; reason: S strings ("" when usable); fps: the trajectory's waypoint rate.
    """

    video: np.ndarray
    inputs: np.ndarray
    rig: StereoRig
    T_cam1_tool: np.ndarray
    T_world_tool: np.ndarray
    score: np.ndarray
    valid: np.ndarray
    usable: np.ndarray
    reason: tuple
    fps: float


# ----------------------------------------------------------------------------- pure steps


def prepare_observation(obs: StereoObs, size: tuple[int, int]):
    """Check a camera-resolution observation and crop/resize it to the model's ``size = (w, h)``:
    -> (image1, image2, rig at model resolution) (:func:`dreamitate_jax.realrig.prepare_stereo_pair`)."""
    from ..realrig import prepare_stereo_pair

    im1, im2 = np.asarray(obs.image1), np.asarray(obs.image2)
    for name, im in (("image1", im1), ("image2", im2)):
        if im.ndim != 3 or im.shape[-1] != 3 or im.dtype != np.uint8:
            raise ValueError(f"StereoObs.{name}: expected (H, W, 3) uint8 RGB, got {im.shape} {im.dtype}")
    return prepare_stereo_pair(im1, im2, obs.rig, size, sources=("StereoObs.image1", "StereoObs.image2"))


def unpack_stereo(video, split: int = 13):
    """Packed video ``(..., T, H, W, 3)`` -> ``(frames1, frames2)``, each ``(..., split - 1, H, W, 3)``:
    camera-1 frames ``1..split-1`` and camera-2 frames ``split..T-1`` (same times). Frame 0,
    the copy of the camera-1 input, is dropped."""
    video = np.asarray(video)
    n = video.shape[-4]
    if n != 2 * split - 1:
        raise ValueError(f"unpack_stereo: a packed video with split {split} has {2 * split - 1} frames, got {n}")
    return video[..., 1:split, :, :, :], video[..., split:, :, :, :]


def camera_to_world(T_cam1_tool, T_world_cam1, T_flange_tool=None):
    """Tool poses in camera 1 ``(..., 4, 4)`` -> the IK target in the world ``(..., 4, 4)``.

    ``T_world_tool = T_world_cam1 @ T_cam1_tool``; with a mount offset ``T_flange_tool`` (the
    tool frame in the flange frame) the returned target is the flange pose
    ``T_world_tool @ inv(T_flange_tool)``. Our IK solves for the tool (= flange) frame, so the
    default is no offset."""
    T = jnp.asarray(T_world_cam1, jnp.float32) @ jnp.asarray(T_cam1_tool, jnp.float32)
    if T_flange_tool is not None:
        T = T @ geo.pose_inverse(jnp.asarray(T_flange_tool, jnp.float32))
    return T


def _nearest_valid(valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    idx = np.arange(len(valid))
    vi = idx[valid]
    prev = np.array([vi[vi <= i].max() if np.any(vi <= i) else -1 for i in idx])
    nxt = np.array([vi[vi >= i].min() if np.any(vi >= i) else -1 for i in idx])
    return prev, nxt


def fill_invalid(T_world_tool, valid, lift: float = 0.0):
    """Fill invalid frames of one trajectory ``(T, 4, 4)`` from the valid ones (``valid (T,)``).

    Inside the trajectory: translation interpolated linearly between the nearest valid frames
    before and after, rotation of the nearer one. Before the first valid frame ``a``: its pose
    raised by ``lift`` (world z, metres) at frame 0 and lowered linearly onto it, so the tool
    comes down onto the first tracked pose from above rather than sideways through the scene;
    after the last valid frame ``b``: raised linearly from it to ``lift`` at the end (a
    retreat). Returns a new ``(T, 4, 4)`` float64 array; all frames invalid -> unchanged."""
    T = np.array(T_world_tool, np.float64)
    valid = np.asarray(valid, bool)
    if valid.all() or not valid.any():
        return T
    prev, nxt = _nearest_valid(valid)
    n = len(valid)
    first, last = int(np.argmax(valid)), int(n - 1 - np.argmax(valid[::-1]))
    out = T.copy()
    for i in np.nonzero(~valid)[0]:
        a, b = prev[i], nxt[i]
        if a < 0:  # before the first valid frame: descend onto it
            out[i] = T[b]
            out[i, 2, 3] += lift * (first - i) / first
        elif b < 0:  # after the last valid frame: retreat up
            out[i] = T[a]
            out[i, 2, 3] += lift * (i - last) / (n - 1 - last)
        else:
            w = (i - a) / (b - a)
            out[i] = T[a] if w <= 0.5 else T[b]
            out[i, :3, 3] = (1 - w) * T[a, :3, 3] + w * T[b, :3, 3]
    return out


TOOL_SYMMETRIES = {"pusher": 2, "brush": 2}
"""Rotational symmetry order about the tool's z axis of tools whose geometry (visual and
collision) maps onto itself under a turn of 360/n deg about z (the pusher's paddle and the
brush's head: 180 deg; checked against the meshes in the tests)."""


def symmetry_rotations(tool: str) -> np.ndarray:
    """``(n, 3, 3)`` rotations (tool frame) under which the tool looks and acts the same."""
    n = TOOL_SYMMETRIES.get(tool, 1)
    a = 2 * np.pi * np.arange(n) / n
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((n, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


def unwrap_symmetry(T_world_tool, valid, symmetries):
    """Make a tracked trajectory ``(T, 4, 4)`` continuous across the tool's symmetries: a
    silhouette tracker cannot tell a 180 deg-symmetric tool from its turned copy and may flip
    between them from frame to frame; each valid frame takes, of ``R @ S_k`` (``symmetries
    (K, 3, 3)``, tool frame), the rotation nearest the previous valid frame's. The same tool
    pose physically, without the wrist turning half a revolution between waypoints."""
    T = np.array(T_world_tool, np.float64)
    S = np.asarray(symmetries, np.float64)
    if len(S) <= 1:
        return T
    prev = None
    for i in np.nonzero(np.asarray(valid, bool))[0]:
        if not np.all(np.isfinite(T[i])):
            continue
        cands = T[i, :3, :3][None] @ S  # (K, 3, 3)
        if prev is not None:
            tr = np.einsum("ij,kij->k", prev, cands)  # trace(prev^T C_k): larger = closer
            T[i, :3, :3] = cands[int(np.argmax(tr))]
        prev = T[i, :3, :3]
    return T


def _step_ok(Ta, Tb, gap, cfg: PolicyConfig) -> bool:
    """Is the motion from pose ``Ta`` to ``Tb`` over ``gap`` frames within the plan limits?"""
    dp = np.linalg.norm(Tb[:3, 3] - Ta[:3, 3]) / gap
    c = (np.trace(Ta[:3, :3].T @ Tb[:3, :3]) - 1) / 2
    return bool(dp <= cfg.max_step_m and np.degrees(np.arccos(np.clip(c, -1, 1))) / gap <= cfg.max_step_deg)


def reject_outliers(T_world_tool, valid, cfg: PolicyConfig) -> np.ndarray:
    """``valid (T,)`` with single-frame outliers removed: a valid frame that moves implausibly
    (beyond ``cfg.max_step_m`` / ``cfg.max_step_deg`` per frame) from *both* its nearest valid
    neighbours while they agree with each other (an end frame: from the next one, while the next
    two agree). At the small models' resolution the tracker sometimes returns, for one frame, an
    asymmetric tool turned ~180 deg about its axis (the scooper and the grippers at 192x112,
    ``experiments/oracle_tasks.py``); such a frame is then filled from its neighbours like an
    untracked one (:func:`fill_invalid`) instead of flagging the whole plan. Runs of wrong frames
    are not outliers and still fail :func:`check_plan`."""
    T = np.asarray(T_world_tool, np.float64)
    v = np.asarray(valid, bool).copy()
    idx = [int(i) for i in np.nonzero(v)[0] if np.all(np.isfinite(T[i]))]
    out = []
    for j, i in enumerate(idx):
        if 0 < j < len(idx) - 1:
            a, b = idx[j - 1], idx[j + 1]
            if not _step_ok(T[a], T[i], i - a, cfg) and not _step_ok(T[i], T[b], b - i, cfg) \
                    and _step_ok(T[a], T[b], b - a, cfg):
                out.append(i)
        elif len(idx) >= 3:
            n1, n2 = (idx[1], idx[2]) if j == 0 else (idx[-2], idx[-3])
            if not _step_ok(T[i], T[n1], abs(n1 - i), cfg) and _step_ok(T[n1], T[n2], abs(n2 - n1), cfg):
                out.append(i)
    v[out] = False
    return v


def check_plan(T_world_tool, valid, cfg: PolicyConfig, tip_points=None) -> PlanCheck:
    """Is one tracked trajectory ``(T, 4, 4)`` (world) with ``valid (T,)`` safe to execute?

    Refused (with the reason) when: fewer than ``cfg.min_valid`` frames are valid; a valid
    pose is non-finite; consecutive valid frames move more than ``cfg.max_step_m`` /
    ``cfg.max_step_deg`` per frame; a tool point (``tip_points (K, 3)``, tool frame) of a
    valid frame lies below ``table_z - table_margin``."""
    T = np.asarray(T_world_tool, np.float64)
    valid = np.asarray(valid, bool)
    n = int(valid.sum())
    if n < cfg.min_valid:
        return PlanCheck(False, f"tracking: {n} of {len(valid)} frames valid (< {cfg.min_valid})")
    Tv = T[valid]
    if not np.all(np.isfinite(Tv)):
        return PlanCheck(False, "tracking: non-finite pose")
    fi = np.nonzero(valid)[0]
    gaps = np.diff(fi).astype(np.float64)
    if len(fi) > 1:
        step = np.linalg.norm(np.diff(Tv[:, :3, 3], axis=0), axis=-1) / gaps
        if step.max() > cfg.max_step_m:
            k = int(step.argmax())
            return PlanCheck(False, f"implausible jump: {step.max() * 1000:.0f} mm/frame between frames "
                                    f"{fi[k] + 1} and {fi[k + 1] + 1}")
        R_rel = np.einsum("tji,tjk->tik", Tv[:-1, :3, :3], Tv[1:, :3, :3])
        ang = np.degrees(np.arccos(np.clip((np.trace(R_rel, axis1=1, axis2=2) - 1) / 2, -1, 1))) / gaps
        if ang.max() > cfg.max_step_deg:
            k = int(ang.argmax())
            return PlanCheck(False, f"implausible jump: {ang.max():.0f} deg/frame between frames {fi[k] + 1} and {fi[k + 1] + 1}")
    pts = np.zeros((1, 3)) if tip_points is None else np.asarray(tip_points, np.float64).reshape(-1, 3)
    z = np.einsum("tj,kj->tk", Tv[:, 2, :3], pts) + Tv[:, 2, 3:4]
    if z.min() < cfg.table_z - cfg.table_margin:
        return PlanCheck(False, f"below the table: a tool point at z = {z.min() * 1000:.0f} mm")
    return PlanCheck(True, "")


def plan_tool_trajectory(res, rig_m: StereoRig, cfg: PolicyConfig, tool: str):
    """One tool's tracking result (``TrackResult`` of ``split - 1`` frames) -> (T_cam1_tool
    (T, 4, 4), executable T_world_tool (T, 4, 4), score (T,), valid (T,), PlanCheck): to the
    world (:func:`camera_to_world`), made continuous across the tool's symmetry, checked
    (:func:`check_plan` with the tool's tip points) and, when usable, gaps filled (:func:`fill_invalid`)."""
    from ..sim import tools

    T_c1 = np.asarray(res.T_cam1_tool, np.float64)
    valid = np.asarray(res.valid, bool)
    T_w = np.asarray(camera_to_world(T_c1, rig_m.T_world_cam1, cfg.T_flange_tool), np.float64)
    T_w = unwrap_symmetry(T_w, valid, symmetry_rotations(tool))
    valid = reject_outliers(T_w, valid, cfg)
    chk = check_plan(T_w, valid, cfg, tools.tool_spec(tool).tip_points)
    T_exec = fill_invalid(T_w, valid, cfg.approach_lift_m) if chk.usable else T_w
    return T_c1, T_exec, np.asarray(res.score, np.float32), valid, chk


# ----------------------------------------------------------------------------- injectable stages


def make_generate_fn(pipeline_cfg, params, cfg: PolicyConfig) -> Callable:
    """``generate_fn(images1 (B, h, w, 3) uint8, images2, keys (B, 2)) -> (B, T, h, w, 3) uint8``.

    One compiled program per batch size: the pipeline ``vmap``-ped over clips, each with its
    own PRNG key (a clip's video does not depend on the batch it is generated in)."""
    from ..video import pipeline as pl

    def one(im1, im2, k):
        return pl.generate(params, pipeline_cfg, im1, im2, k, num_steps=cfg.num_steps, guidance=cfg.guidance,
                           fps_id=cfg.fps_id, motion_bucket_id=cfg.motion_bucket_id, cond_aug=cfg.cond_aug)

    fn = jax.jit(jax.vmap(one))

    def generate_fn(images1, images2, keys):
        return np.asarray(fn(jnp.asarray(images1), jnp.asarray(images2), jnp.asarray(keys)))

    return generate_fn


# TrackConfig.color_select for a tool with parts of other colours (the two-tone scooper's lining)
ACCENT_COLOR_SELECT = 0.5


def default_track_config(width: int, height: int, tool: Optional[str] = None, symmetry: Optional[int] = None,
                         accents: Optional[bool] = None):
    """The tracker's settings for frames of ``width x height``.

    Up to 256 px (the small models' 192x112) a lighter budget than the tracker's defaults
    (tuned at 768x448): 48 px refinement crops, 256 rotation hypotheses (top 4 refined), two
    stereo hypotheses per frame for the joint refinement, re-detection below IoU 0.5 and
    validity from IoU 0.5 (a tool ~20 px long does not reach the full-size IoUs). Measured on
    the demonstrator's push of test scene ``trial_seed(6, 0)`` rendered at 192x112 (no hand):
    12 of 12 frames valid, translation error 1.2-2.6 mm; with 128 hypotheses and no stereo
    hypotheses, 9 of 12 valid (the first three lost, 39-66 mm off). At this size a thin
    tool's heading is weakly seen, so the joint winner is also tried turned about the tool's
    axis in 30-deg steps up to its ``symmetry`` order n about that axis (default: the ``tool``'s
    in ``TOOL_SYMMETRIES``, else 1), i.e. 30 .. 360/n - 30 deg (30..150 for the pusher); and
    the neighbouring frames' poses are tried twice (``TrackConfig.axis_turns_deg``, ``neighbour_rounds``; measured on the oracle dreams
    of ``experiments/oracle_gap.py``, experiments/RESULTS.md). The pusher seen this small also
    fits both silhouettes about as well flipped end to end (z axis up, frame ~15 cm lower): the
    winner's flips are tried too and the candidates are chosen over the whole clip with a cost of
    0.5 (summed IoU) per 180 deg the tool's axis turns between frames, after a forward and a
    backward pass that carry each frame's pose to the next (``flip_hypotheses``,
    ``axis_smoothing``, ``sweeps``); without them 2 of the 32 test clips (as the loader packs them) and 4 of
    their VAE round trips ended ~15 cm off, flagged valid; with them all 32 clips end within
    6 mm and all 32 round trips within 15 mm (experiments/RESULTS.md, sessions 14-15). Larger
    frames: the tracker's defaults. A tool with parts of another colour (``tools.ToolSpec.accents``;
    ``tool`` may be a ``ToolSpec``, e.g. ``tools.two_tone_scooper()``) is also chosen by its
    colours (``TrackConfig.color_select = ACCENT_COLOR_SELECT``; ``accents`` says so for a tool
    that is not one of ours, e.g. a real one given several colours): seen at 192x112 the scooper's
    cup, nearly symmetric about the handle, was tracked pouring the wrong way, -80 deg for +100
    (experiments/RESULTS.md, which also has why the default scooper stays one colour)."""
    from ..sim import tools
    from ..tracking.refine import RefineConfig
    from ..tracking.track import TrackConfig

    n_sym = int(symmetry) if symmetry is not None else TOOL_SYMMETRIES.get(tool, 1)
    if n_sym < 1:
        raise ValueError(f"default_track_config: symmetry order must be >= 1, got {symmetry}")
    if accents is None:
        accents = (isinstance(tool, tools.ToolSpec) or tool in tools.TOOLS) and bool(tools.tool_spec(tool).accents)
    color_select = ACCENT_COLOR_SELECT if accents else 0.0
    if max(int(width), int(height)) <= 256:
        return TrackConfig(refine=RefineConfig(coarse_size=24, fine_size=48, n_hypotheses=256, top_k=4, coarse_iters=4,
                                               fine_iters=8), coarse_faces=100, fine_faces=200, joint_top_k=2,
                           joint_iters=6, redetect_thresh=0.5, valid_thresh=0.5,
                           axis_turns_deg=tuple(float(a) for a in range(30, 360 // n_sym, 30)),
                           neighbour_rounds=2, flip_hypotheses=True, axis_smoothing=0.5, smoothing_order=0, sweeps=2,
                           color_select=color_select)
    return TrackConfig(color_select=color_select)


def make_tools_track_fn(tool: str, size, config=None) -> Callable:
    """The tracker of :meth:`DreamitatePolicy.from_parts` for ``tool`` (one name, or several
    joined with "+"): each tool's CAD mesh and colour; for several tools ``track_fn`` returns
    one ``TrackResult`` per tool, each tracked on its own in the same frames."""
    from ..sim import tools
    from ..tracking.mesh import load_mesh

    names = tool.split("+")
    fns = [make_track_fn(load_mesh(tools.tool_mesh_path(n), "m"), tool_rgb(n), config, size=size, tool=n) for n in names]
    if len(fns) == 1:
        return fns[0]

    def track_fn(frames1, frames2, rig, background1, background2):
        return tuple(f(frames1, frames2, rig, background1, background2) for f in fns)

    return track_fn


def make_track_fn(mesh, tool_rgb=None, config=None, size=None, tool: Optional[str] = None) -> Callable:
    """``track_fn(frames1 (T, h, w, 3), frames2, rig, background1, background2) -> TrackResult``
    (:func:`dreamitate_jax.tracking.track.track_stereo_video` with the meshes prepared once).
    ``config`` default: :func:`default_track_config` of ``size = (w, h)`` and ``tool`` (else the tracker's own)."""
    from ..tracking.track import TrackConfig, prepare_meshes, track_stereo_video

    tc = config if config is not None else (default_track_config(*size, tool) if size is not None else TrackConfig())
    meshes = prepare_meshes(mesh, tc)

    def track_fn(frames1, frames2, rig, background1, background2):
        return track_stereo_video(frames1, frames2, rig, mesh, tool_rgb, config=tc, background1=background1,
                                  background2=background2, meshes=meshes)

    return track_fn


# ----------------------------------------------------------------------------- the policy


@dataclasses.dataclass(frozen=True, eq=False)
class DreamitatePolicy:
    """Frozen policy: its config plus the two stages as functions (see the module doc).

    Build with :meth:`from_checkpoint` (a model pack or diffusers folder) or directly with
    ``generate_fn`` / ``track_fn`` (tests, other trackers)."""

    cfg: PolicyConfig
    generate_fn: Callable
    track_fn: Callable
    # Pad every generation call up to a power of two clips (at most ``cfg.max_batch``; the last
    # clip repeated), so that a few compiled programs serve all batch sizes: re-sampling the
    # flagged plans would otherwise compile the sampler anew for each new count (~60 s each for
    # the small model on an H100, where 16 clips take ~1 s). A power of two, not max_batch: a
    # full-size SVD clip costs seconds and memory, so padding costs at most 2x. None: pad on
    # accelerators, not on a CPU, where each padded clip costs as much as a real one.
    pad_batches: Optional[bool] = None

    @classmethod
    def from_checkpoint(cls, path, tool: str = "pusher", track_config=None, **overrides) -> "DreamitatePolicy":
        """Load a checkpoint folder (``modelpack.load_model``); its ``info`` sets the model
        resolution, fps and conditioning unless ``overrides`` (PolicyConfig fields) say otherwise."""
        from ..video.modelpack import load_model

        pcfg, params, info = load_model(path)
        kw = dict(width=int(info["width"]), height=int(info["height"]), fps=float(info.get("fps", 6)),
                  fps_id=int(info.get("fps_id", 6)), motion_bucket_id=int(info.get("motion_bucket_id", 200)),
                  num_steps=int(info.get("num_steps", 30)), num_frames=pcfg.num_frames, split=pcfg.split, tool=tool)
        kw.update({k: v for k, v in overrides.items() if v is not None})
        cfg = PolicyConfig(**kw)
        f = pcfg.vae.downsample_factor
        if cfg.width % f or cfg.height % f:
            raise ValueError(f"{path}: model size {cfg.width}x{cfg.height} is not divisible by the VAE factor {f}")
        return cls.from_parts(cfg, pcfg, params, track_config=track_config)

    @classmethod
    def from_parts(cls, cfg: PolicyConfig, pipeline_cfg, params, mesh=None, track_config=None) -> "DreamitatePolicy":
        """Policy from a pipeline config + params and the tool's mesh (default: the tool's CAD
        mesh; each tool's own for several tools, where ``mesh`` must be None)."""
        if pipeline_cfg.num_frames != cfg.num_frames or pipeline_cfg.split != cfg.split:
            raise ValueError(f"PolicyConfig packing {cfg.num_frames}/{cfg.split} differs from the model's "
                             f"{pipeline_cfg.num_frames}/{pipeline_cfg.split}")
        size = (cfg.width, cfg.height)
        if mesh is None:
            track = make_tools_track_fn(cfg.tool, size, track_config)
        elif len(cfg.tools) == 1:
            track = make_track_fn(mesh, tool_rgb(cfg.tool), track_config, size=size, tool=cfg.tool)
        else:
            raise ValueError(f"DreamitatePolicy.from_parts: one mesh given for the {len(cfg.tools)} tools {cfg.tools}")
        return cls(cfg, make_generate_fn(pipeline_cfg, params, cfg), track)

    # ---- stages one by one

    def prepare(self, obs: StereoObs):
        """Observation at camera resolution -> (image1, image2 at model resolution, rig at model resolution)."""
        return prepare_observation(obs, (self.cfg.width, self.cfg.height))

    def generate(self, images1, images2, keys) -> np.ndarray:
        """Model-resolution images ``(B, h, w, 3)`` and keys ``(B, 2)`` -> videos ``(B, T, h, w, 3)`` uint8
        (in chunks of ``cfg.max_batch``)."""
        out = []
        B, mb = len(images1), self.cfg.max_batch
        pad = self.pad_batches if self.pad_batches is not None else jax.default_backend() != "cpu"
        for s in range(0, B, mb):
            e = min(B, s + mb)
            rows = padded_rows(s, e, batch_bucket(e - s, mb) if pad else e - s)
            v = np.asarray(self.generate_fn(images1[rows], images2[rows], keys[rows]))[: e - s]
            exp = (e - s, self.cfg.num_frames, self.cfg.height, self.cfg.width, 3)
            if v.shape != exp or v.dtype != np.uint8:
                raise ValueError(f"generate_fn: expected {exp} uint8 videos, got {v.shape} {v.dtype}")
            out.append(v)
        return np.concatenate(out, 0)

    def plan_from_video(self, video, image1, image2, rig_m: StereoRig):
        """One packed video ``(T, h, w, 3)`` -> (T_cam1_tool, T_world_tool, score, valid, PlanCheck)
        (with several tools: a tool axis after time, see :class:`ActionPlan`)."""
        f1, f2 = unpack_stereo(video, self.cfg.split)
        res = self.track_fn(f1, f2, rig_m, image1, image2)
        names = self.cfg.tools
        results = (res,) if hasattr(res, "T_cam1_tool") else tuple(res)  # one TrackResult, or one per tool
        if len(results) != len(names):
            raise ValueError(f"track_fn: {len(results)} tracking results for the {len(names)} tools {names}")
        outs = [plan_tool_trajectory(r, rig_m, self.cfg, name) for r, name in zip(results, names)]
        if len(outs) == 1:
            return outs[0]
        bad = [f"{name}: {o[4].reason}" for name, o in zip(names, outs) if not o[4].usable]
        chk = PlanCheck(not bad, "; ".join(bad))
        return tuple(np.stack([o[i] for o in outs], 1) for i in range(4)) + (chk,)

    # ---- the whole loop

    def act_many(self, observations: Sequence[StereoObs], keys, samples: Optional[int] = None,
                 timings: Optional[dict] = None) -> list:
        """Plans for several observations, generated in one batch: ``keys (N, 2)`` (one per
        observation; sample ``s`` uses ``fold_in(key, s)``). Returns N :class:`ActionPlan`.
        ``timings``: a dict whose "generate" / "track" entries get the seconds spent added."""
        import time

        S = self.cfg.samples if samples is None else int(samples)
        prepped = [self.prepare(o) for o in observations]
        keys = np.asarray(keys)
        if keys.shape[0] != len(observations):
            raise ValueError(f"act_many: {len(observations)} observations but {keys.shape[0]} keys")
        ims1 = np.stack([p[0] for p in prepped for _ in range(S)])
        ims2 = np.stack([p[1] for p in prepped for _ in range(S)])
        ks = np.stack([np.asarray(jax.random.fold_in(jnp.asarray(k), s)) for k in keys for s in range(S)])
        t0 = time.time()
        videos = self.generate(ims1, ims2, ks).reshape((len(observations), S) + (self.cfg.num_frames,
                                                                                   self.cfg.height, self.cfg.width, 3))
        t1 = time.time()
        plans = []
        for (im1, im2, rig_m), vids in zip(prepped, videos):
            outs = [self.plan_from_video(v, im1, im2, rig_m) for v in vids]
            plans.append(ActionPlan(
                video=vids, inputs=np.stack([im1, im2]), rig=rig_m,
                T_cam1_tool=np.stack([o[0] for o in outs]), T_world_tool=np.stack([o[1] for o in outs]),
                score=np.stack([o[2] for o in outs]), valid=np.stack([o[3] for o in outs]),
                usable=np.array([o[4].usable for o in outs]), reason=tuple(o[4].reason for o in outs),
                fps=self.cfg.fps))
        if timings is not None:
            timings["generate"] = timings.get("generate", 0.0) + (t1 - t0)
            timings["track"] = timings.get("track", 0.0) + (time.time() - t1)
        return plans

    def act(self, stereo_obs: StereoObs, key, samples: Optional[int] = None) -> ActionPlan:
        """``samples`` (default ``cfg.samples``) plans for one observation (see the module doc)."""
        return self.act_many([stereo_obs], np.asarray(key)[None], samples)[0]


def batch_bucket(n: int, max_batch: int) -> int:
    """The padded size of a batch of ``n``: the next power of two, at most ``max_batch``."""
    if not 1 <= n <= max_batch:
        raise ValueError(f"batch_bucket: {n} clips for a batch of at most {max_batch}")
    return min(max_batch, 1 << (n - 1).bit_length())


def padded_rows(start: int, stop: int, size: int) -> np.ndarray:
    """Row indices ``start .. stop - 1`` padded to ``size`` rows by repeating the last one (a
    batch of fixed shape whose first ``stop - start`` outputs are the real ones)."""
    n = stop - start
    if n < 1 or size < n:
        raise ValueError(f"padded_rows: {n} rows do not fit a batch of {size}")
    return np.concatenate([np.arange(start, stop), np.full(size - n, stop - 1)])


def tool_rgb(tool: str) -> tuple:
    """The tool's colour as 0..255 ints -- with accent parts (the two-tone scooper's lining), a tuple of
    such triples, the main colour first: what the tracker's colour segmentation takes."""
    from ..sim import tools

    spec = tools.tool_spec(tool)
    cols = [tuple(int(round(255 * c)) for c in rgba[:3]) for rgba in [spec.rgba] + [a for _, a in spec.accents]]
    cols = list(dict.fromkeys(cols))
    return cols[0] if len(cols) == 1 else tuple(cols)
