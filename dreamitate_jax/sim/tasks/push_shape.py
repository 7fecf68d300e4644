"""Push-shape (paper Section 4, "Push-Shape Task (Long Horizon)"): a UR5e with the pusher pushes
a flat foam shape onto a target pose over several steps.

Shapes are unions of flat boxes ("strokes", 25 mm wide, 20 mm thick foam): training set = the
26 capital letters (box-stroke glyphs on a 4 x 6 grid of 20 mm cells), test set = 8 unseen
shapes: the digits 1 2 3 4 7 and the polygons square, hexagon (3 boxes at 0/60/120 deg: exactly a
regular hexagon) and cross.  Every shape is padded to ``MAX_BOXES`` boxes (unused ones are
1 mm cubes buried inside the first stroke), so all push-shape scenes share one model structure
and can be stacked and ``vmap``-ped as models.

Metrics (paper, Appendix B): IoU of the object's silhouette with the target's silhouette in the
camera-1 view, and the rotation error (deg, modulo the shape's rotational symmetry) of the
object from the target; a trial scores the rollout of highest IoU among 4 (``best_of``).  The
silhouettes are rasterised in JAX (``silhouette``: union of the projected box faces, batched),
checked against MuJoCo's rendered segmentation in the tests.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from dreamitate_jax.camera import StereoRig
from dreamitate_jax.sim import scenes

__all__ = ["LETTERS", "TEST_SHAPES", "TRAIN_SHAPES", "MAX_BOXES", "THICKNESS", "shape_boxes",
           "symmetry_order", "make_scene", "silhouette", "target_overlay", "iou", "yaw_from_quat", "object_pose",
           "metric", "best_of", "expert_trajectory", "UR5E_BASE", "TOOL_DOWN"]

CELL = 0.02  # m per glyph grid unit
STROKE = 0.025  # stroke width (m)
THICKNESS = 0.02  # foam thickness (m)
MAX_BOXES = 5
UR5E_BASE = scenes.yaw_pose(0.0, 0.45, 0.0, -math.pi / 2)
# The push-shape world's physics, for the demonstrations and the robot alike: elliptic friction
# cones (impratio 10) and a Newton solver run to convergence.  With pyramidal cones a foam shape
# under the paddle slides sideways along it (median 9-14 mm per 5-20 cm push, up to 5 cm), and
# the robot replaying a demonstration, tracking it to 1 mm, ended elsewhere: mean IoU 0.62 with
# pyramidal cones vs 0.83 with these, the demonstrations' own 0.89 (20 test scenes, 2026-12-15).
# Elliptic cones need the iterations: with 4 (or 10) the replay fell to 0.04 (0.15); 20 gives the
# same as 50.  Line-search iterations are another matter: MJX runs all ``ls_iterations`` of every
# Newton iteration under vmap (a scan of conds), so they cost MJX time whether needed or not
# (its solve: 172 -> 116 ms for 256 scenes on a CPU, 20 -> 10), while C MuJoCo stops early.
# 10 is enough: the robot's replay of 32 test demonstrations (C) ended bit-identical in 30 and
# within 0.005 IoU in the other 2 (mean 0.8123 -> 0.8121; 8: 22 identical, 0.023; 6: one off by
# 0.95), and 8 MJX executions of expert pushes ended within 0.42 mm (2026-12-17).  The other
# tasks keep ``scenes.DEFAULT_OPTION`` (scooping adds MJX's contact cap to it).
OPTION_XML = (
    '<option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10" solver="Newton" '
    'iterations="20" ls_iterations="10"><flag eulerdamp="disable"/></option>'
)
TOOL_DOWN = np.diag([1.0, -1.0, -1.0])  # tool z pointing at the table

LETTERS = {  # glyph strokes (x0, y0, x1, y1) on the 4 x 6 grid
    "A": [(0, 0, 2, 6), (2, 6, 4, 0), (1, 2.5, 3, 2.5)],
    "B": [(0, 0, 0, 6), (0, 6, 3, 6), (0, 3, 3, 3), (0, 0, 3, 0), (3.5, 0.5, 3.5, 5.5)],
    "C": [(0, 0, 0, 6), (0, 6, 4, 6), (0, 0, 4, 0)],
    "D": [(0, 0, 0, 6), (0, 6, 3, 6), (0, 0, 3, 0), (4, 1, 4, 5)],
    "E": [(0, 0, 0, 6), (0, 6, 4, 6), (0, 3, 3, 3), (0, 0, 4, 0)],
    "F": [(0, 0, 0, 6), (0, 6, 4, 6), (0, 3, 3, 3)],
    "G": [(0, 0, 0, 6), (0, 6, 4, 6), (0, 0, 4, 0), (4, 0, 4, 3), (2, 3, 4, 3)],
    "H": [(0, 0, 0, 6), (4, 0, 4, 6), (0, 3, 4, 3)],
    "I": [(2, 0, 2, 6), (0, 6, 4, 6), (0, 0, 4, 0)],
    "J": [(3, 0, 3, 6), (0, 0, 3, 0), (0, 0, 0, 2), (1, 6, 4, 6)],
    "K": [(0, 0, 0, 6), (0, 3, 4, 6), (0, 3, 4, 0)],
    "L": [(0, 0, 0, 6), (0, 0, 4, 0)],
    "M": [(0, 0, 0, 6), (4, 0, 4, 6), (0, 6, 2, 3), (2, 3, 4, 6)],
    "N": [(0, 0, 0, 6), (4, 0, 4, 6), (0, 6, 4, 0)],
    "O": [(0, 0, 0, 6), (4, 0, 4, 6), (0, 6, 4, 6), (0, 0, 4, 0)],
    "P": [(0, 0, 0, 6), (0, 6, 4, 6), (4, 6, 4, 3), (0, 3, 4, 3)],
    "Q": [(0, 0, 0, 6), (4, 0, 4, 6), (0, 6, 4, 6), (0, 0, 4, 0), (2.5, 1.5, 4.5, -0.5)],
    "R": [(0, 0, 0, 6), (0, 6, 4, 6), (4, 6, 4, 3), (0, 3, 4, 3), (1.5, 3, 4, 0)],
    "S": [(0, 6, 4, 6), (0, 6, 0, 3), (0, 3, 4, 3), (4, 3, 4, 0), (0, 0, 4, 0)],
    "T": [(0, 6, 4, 6), (2, 0, 2, 6)],
    "U": [(0, 0, 0, 6), (4, 0, 4, 6), (0, 0, 4, 0)],
    "V": [(0, 6, 2, 0), (2, 0, 4, 6)],
    "W": [(0, 6, 1, 0), (1, 0, 2, 4), (2, 4, 3, 0), (3, 0, 4, 6)],
    "X": [(0, 0, 4, 6), (0, 6, 4, 0)],
    "Y": [(0, 6, 2, 3), (4, 6, 2, 3), (2, 3, 2, 0)],
    "Z": [(0, 6, 4, 6), (4, 6, 0, 0), (0, 0, 4, 0)],
}
DIGITS = {
    "1": [(2, 0, 2, 6), (1, 5, 2, 6), (1, 0, 3, 0)],
    "2": [(0, 6, 4, 6), (4, 6, 4, 3), (4, 3, 0, 3), (0, 3, 0, 0), (0, 0, 4, 0)],
    "3": [(0, 6, 4, 6), (4, 6, 4, 0), (0, 0, 4, 0), (1, 3, 4, 3)],
    "4": [(0, 6, 0, 3), (0, 3, 4, 3), (3, 0, 3, 6)],
    "7": [(0, 6, 4, 6), (4, 6, 1, 0)],
}
_HEX_SIDE = 0.05
POLYGONS = {  # boxes (cx, cy, length, width, angle) in metres / rad
    "square": [(0.0, 0.0, 0.09, 0.09, 0.0)],
    "hexagon": [(0.0, 0.0, _HEX_SIDE, _HEX_SIDE * math.sqrt(3), a) for a in (0.0, math.pi / 3, 2 * math.pi / 3)],
    "cross": [(0.0, 0.0, 0.12, 0.03, 0.0), (0.0, 0.0, 0.12, 0.03, math.pi / 2)],
}
TRAIN_SHAPES = tuple(LETTERS)
TEST_SHAPES = tuple(DIGITS) + tuple(POLYGONS)

# foam colours; none within the tracker's hue tolerance of a tool colour (an orange foam was mistaken for
# the yellow pusher, so it became brown)
_FOAM = [(0.9, 0.2, 0.2), (0.2, 0.5, 0.95), (0.55, 0.35, 0.2), (0.2, 0.8, 0.3), (0.85, 0.85, 0.85),
         (0.6, 0.3, 0.8), (0.95, 0.45, 0.6), (0.3, 0.85, 0.85)]


def _raw_boxes(name: str) -> np.ndarray:
    if name in LETTERS or name in DIGITS:
        strokes = (LETTERS.get(name) or DIGITS[name])
        out = []
        for x0, y0, x1, y1 in strokes:
            p0, p1 = np.array([x0, y0]) * CELL, np.array([x1, y1]) * CELL
            d = p1 - p0
            L = float(np.linalg.norm(d))
            c = (p0 + p1) / 2
            out.append((c[0], c[1], L + STROKE, STROKE, math.atan2(d[1], d[0])))
        return np.array(out)
    if name in POLYGONS:
        return np.array(POLYGONS[name], np.float64)
    raise ValueError(f"shape: unknown push-shape object {name!r}")


def _footprint_grid(boxes: np.ndarray, res: float = 0.0015, half: float = 0.16):
    n = 2 * int(round(half / res))
    g = (np.arange(n) - (n - 1) / 2) * res  # symmetric about 0
    X, Y = np.meshgrid(g, g, indexing="xy")
    P = np.stack([X, Y], -1)
    inside = np.zeros(X.shape, bool)
    for cx, cy, L, W, a in boxes:
        c, s = math.cos(a), math.sin(a)
        dx, dy = P[..., 0] - cx, P[..., 1] - cy
        u, v = c * dx + s * dy, -s * dx + c * dy
        inside |= (np.abs(u) <= L / 2) & (np.abs(v) <= W / 2)
    return P, inside


def shape_boxes(name: str) -> np.ndarray:
    """Boxes ``(MAX_BOXES, 5)`` = (cx, cy, length, width, angle) of shape ``name`` in its object
    frame (origin = footprint centroid); padding boxes have length = width = 0. (A fresh copy:
    the centroid's 1000 x 1000 grid is computed once per shape and process.)"""
    return _shape_boxes(name).copy()


@functools.lru_cache(maxsize=None)
def _shape_boxes(name: str) -> np.ndarray:
    b = _raw_boxes(name)
    P, inside = _footprint_grid(b, res=0.0004, half=0.2)
    cen = P[inside].mean(0)
    b = b.copy()
    b[:, :2] -= cen
    if len(b) > MAX_BOXES:
        raise ValueError(f"shape {name}: {len(b)} boxes > MAX_BOXES={MAX_BOXES}")
    pad = np.zeros((MAX_BOXES - len(b), 5))
    pad[:, :2] = b[0, :2]
    return np.concatenate([b, pad], 0)


@functools.lru_cache(maxsize=None)
def symmetry_order(name: str) -> int:
    """Largest n in (6, 4, 3, 2) such that the footprint is invariant under a 360/n deg turn."""
    b = shape_boxes(name)
    b = b[b[:, 2] > 0]
    P, inside = _footprint_grid(b)
    for n in (6, 4, 3, 2):
        a = 2 * math.pi / n
        c, s = math.cos(a), math.sin(a)
        rb = b.copy()
        rb[:, 0], rb[:, 1] = c * b[:, 0] - s * b[:, 1], s * b[:, 0] + c * b[:, 1]
        rb[:, 4] = b[:, 4] + a
        _, ins2 = _footprint_grid(rb)
        if (inside & ins2).sum() / max((inside | ins2).sum(), 1) > 0.95:
            return n
    return 1


def _shape_xml(name: str, boxes: np.ndarray, rgba, pose) -> str:
    x, y, yaw = pose
    q = scenes.quat_yaw(yaw)
    rows = [f'<body name="shape" pos="{x:.5f} {y:.5f} {THICKNESS / 2 + 1e-4:.5f}" '
            f'quat="{q[0]:.6f} {q[1]:.6f} {q[2]:.6f} {q[3]:.6f}">',
            '<freejoint name="shape_free"/>']
    col = " ".join(f"{v:.3f}" for v in rgba)
    for i, (cx, cy, L, W, a) in enumerate(boxes):
        qa = scenes.quat_yaw(a)
        if L > 0:
            size = f"{L / 2:.5f} {W / 2:.5f} {THICKNESS / 2:.5f}"
            extra = 'density="150"'
        else:  # padding: a 1 mm cube inside the first stroke, touching nothing
            size = "0.0005 0.0005 0.0005"
            extra = 'density="0" contype="0" conaffinity="0"'
        rows.append(f'<geom name="shape_box{i}" type="box" pos="{cx:.5f} {cy:.5f} 0" '
                    f'quat="{qa[0]:.6f} 0 0 {qa[3]:.6f}" size="{size}" rgba="{col}" friction="0.5 0.005 0.0001" {extra}/>')
    rows.append("</body>")
    return "\n".join(rows)


_TARGET_TRIES = 500


@functools.lru_cache(maxsize=None)
def _faces(name: str) -> tuple:
    from dreamitate_jax.sim.demonstrator import push_faces

    return tuple(push_faces(np.asarray(shape_boxes(name))))


def target_reachable(name: str, start, target) -> bool:
    """Whether a plan of at most two pushes with the 80 mm paddle on the shape's stable faces
    (:func:`dreamitate_jax.sim.demonstrator.push_faces`) takes shape ``name`` from pose
    ``start (3,)`` to ``target (3,)`` -- the demonstrator's planner, without execution."""
    from dreamitate_jax.sim.demonstrator import _plan_pushes

    plans = _plan_pushes(np.asarray(start, float), np.asarray(target, float), list(_faces(name)),
                         symmetry_order(name), None, 2)
    return len(plans) > 0


def _draw_target(rng: np.random.Generator, start: np.ndarray) -> np.ndarray:
    """A target pose 6-12 cm from ``start`` in any direction, yaw within +-30 deg, on the table."""
    ang = rng.uniform(-math.pi, math.pi)
    dist = rng.uniform(0.06, 0.12)
    target = np.array([start[0] + dist * math.cos(ang), start[1] + dist * math.sin(ang),
                       start[2] + rng.uniform(-math.pi / 6, math.pi / 6)])
    target[:2] = np.clip(target[:2], [-0.16, -0.12], [0.16, 0.1])
    return target


def make_scene(key, split: str = "train", shape: str | None = None, rig: StereoRig | None = None,
               reachable_only: bool = True) -> scenes.Scene:
    """A randomised push-shape scene: shape from ``split`` ("train": letters, "test": digits and
    polygons) unless given, its initial pose and a target pose 6-12 cm away (yaw change up to
    +-30 deg), foam colour and light from ``key``.

    ``reachable_only`` (default): the target is one a person can push the shape to -- a plan of
    at most two pushes on its stable faces exists (:func:`target_reachable`); otherwise it is
    drawn again.  A flat 80 mm paddle has one or two stable faces on some shapes (I, T, K, L,
    Z, 1, 7), so an unrestricted draw often asks for a sideways move no push makes.  In the
    paper the demonstrator chooses where to push (the final pose becomes the goal) and the
    experimenter places the evaluation targets; both are targets the tool can reach."""
    if split not in ("train", "test"):
        raise ValueError(f"split: expected 'train' or 'test', got {split!r}")
    pool = TRAIN_SHAPES if split == "train" else TEST_SHAPES
    rng = scenes.rng_from_key(key)
    name = shape if shape is not None else pool[int(rng.integers(len(pool)))]
    if name not in pool:
        raise ValueError(f"shape: {name!r} is not in the {split} set")
    boxes = shape_boxes(name)
    start = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.06), rng.uniform(-math.pi, math.pi)])
    target = _draw_target(rng, start)
    if reachable_only and not target_reachable(name, start, target):
        # a target the paddle cannot push the shape to is drawn again (from a stream of its own,
        # so the rest of the scene is the same as without the check)
        rng_t = np.random.default_rng(rng.bit_generator.seed_seq.spawn(1)[0])
        for _ in range(_TARGET_TRIES):
            target = _draw_target(rng_t, start)
            if target_reachable(name, start, target):
                break
        else:
            raise RuntimeError(f"push-shape scene: no reachable target for {name!r} in {_TARGET_TRIES} draws")
    rgba = tuple(_FOAM[int(rng.integers(len(_FOAM)))]) + (1.0,)
    mount = scenes.ArmMount("ur5e", "pusher", "", UR5E_BASE)
    rig = StereoRig.paper_default() if rig is None else rig
    xml = scenes.build_scene_xml("push_shape", [mount], _shape_xml(name, boxes, rgba, start), rig,
                                 light_xml=scenes.random_light(rng), option_xml=OPTION_XML)
    meta = dict(shape=name, boxes=boxes, start=start, target=target, symmetry=symmetry_order(name),
                rgba=rgba, thickness=THICKNESS)
    return scenes.Scene(xml, "push_shape", split, (mount,), meta, rig)


# ---------------------------------------------------------------- silhouettes and metrics

_FACES = np.array([[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]])


def _box_corners(boxes, pose, thickness):
    """boxes (K, 5), pose (3,) = (x, y, yaw) -> world corners (K, 8, 3)."""
    cx, cy, L, W, a = [boxes[:, i] for i in range(5)]
    s = jnp.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (0, 1)], jnp.float32)
    # local corner offsets (K, 8, 2) rotated by each box's angle
    ox, oy = s[None, :, 0] * L[:, None] / 2, s[None, :, 1] * W[:, None] / 2
    ca, sa = jnp.cos(a)[:, None], jnp.sin(a)[:, None]
    lx, ly = cx[:, None] + ca * ox - sa * oy, cy[:, None] + sa * ox + ca * oy
    cy_, sy_ = jnp.cos(pose[2]), jnp.sin(pose[2])
    wx = pose[0] + cy_ * lx - sy_ * ly
    wy = pose[1] + sy_ * lx + cy_ * ly
    wz = jnp.broadcast_to(s[None, :, 2] * thickness, wx.shape)
    return jnp.stack([wx, wy, wz], -1)


@functools.partial(jax.jit, static_argnames=("view", "stride", "thickness"))
def silhouette(boxes, pose, rig: StereoRig, view: int = 1, stride: int = 4, thickness: float = THICKNESS):
    """Mask ``(H / stride, W / stride)`` float32 of the shape at ``pose = (x, y, yaw)`` (world,
    resting on the table) seen by camera ``view``: union of the projected faces of its boxes,
    sampled at pixel centres ``(stride * i + (stride - 1) / 2)``.  Padding boxes (zero size) are
    ignored.  ``vmap`` over ``pose`` / ``boxes`` for batches. Jitted (``view``, ``stride`` and
    ``thickness`` static): called eagerly, its scan over faces would be compiled on every call."""
    boxes = jnp.asarray(boxes, jnp.float32)
    corners = _box_corners(boxes, jnp.asarray(pose, jnp.float32), thickness)  # (K, 8, 3)
    uv = rig.project(corners, view)  # (K, 8, 2)
    quads = uv[:, _FACES]  # (K, 6, 4, 2)
    intr = rig.intrinsics(view)
    h, w = intr.height // stride, intr.width // stride
    vs = jnp.arange(h, dtype=jnp.float32) * stride + (stride - 1) / 2
    us = jnp.arange(w, dtype=jnp.float32) * stride + (stride - 1) / 2
    P = jnp.stack(jnp.meshgrid(us, vs, indexing="xy"), -1)  # (h, w, 2)
    valid = jnp.repeat(boxes[:, 2] > 0, 6)  # (K * 6,)
    faces = quads.reshape(-1, 4, 2)  # (F, 4, 2)

    def add_face(mask, xs):
        q, ok = xs
        e = jnp.roll(q, -1, axis=0) - q  # (4, 2) edges
        rel = P[None] - q[:, None, None, :]  # (4, h, w, 2)
        cr = e[:, None, None, 0] * rel[..., 1] - e[:, None, None, 1] * rel[..., 0]
        inside = jnp.all(cr >= 0, axis=0) | jnp.all(cr <= 0, axis=0)
        return mask | (inside & ok), None

    # one face at a time: memory O(h w) per trial, so thousands of trials can be vmapped
    mask, _ = jax.lax.scan(add_face, jnp.zeros((h, w), bool), (faces, valid))
    return mask.astype(jnp.float32)


TARGET_ALPHA = 0.5  # the target overlay: 50 % grey (the paper's "gray overlay", Fig. 6)
TARGET_GREY = 128.0


def target_overlay(images, boxes, pose, rig: StereoRig, view: int, alpha: float = TARGET_ALPHA,
                   grey: float = TARGET_GREY) -> np.ndarray:
    """The paper's push-shape goal encoding (Appendix C: "the final position of the object is
    used as a mask and blended with the entire video"): the shape's silhouette at ``pose`` (x, y,
    yaw) in camera ``view`` of ``rig`` blended ``alpha`` with ``grey`` into ``images (..., H, W,
    3) uint8`` (one image or a video; H, W = the rig's). Demonstrations are blended with their
    final object pose; a policy's observation with the trial's target pose."""
    images = np.asarray(images)
    intr = rig.intrinsics(view)
    if images.shape[-3:-1] != (intr.height, intr.width) or images.dtype != np.uint8:
        raise ValueError(f"target_overlay: images {images.shape} {images.dtype} must be uint8 "
                         f"(..., {intr.height}, {intr.width}, 3) for view {view}")
    m = np.asarray(silhouette(boxes, np.asarray(pose, np.float32), rig, view, stride=1)) > 0.5
    out = images.astype(np.float32)
    out[..., m, :] = (1.0 - alpha) * out[..., m, :] + alpha * grey
    return np.round(out).astype(np.uint8)


def iou(mask_a, mask_b):
    """IoU of two masks ``(..., H, W)`` in [0, 1]."""
    inter = jnp.sum(mask_a * mask_b, axis=(-2, -1))
    union = jnp.sum(jnp.maximum(mask_a, mask_b), axis=(-2, -1))
    return inter / jnp.maximum(union, 1.0)


def yaw_from_quat(q):
    """Yaw (rad) of quaternions ``(..., 4)`` (w, x, y, z) about world z."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def object_pose(qpos_free):
    """Free-joint qpos ``(..., 7)`` -> planar pose ``(..., 3)`` = (x, y, yaw)."""
    return jnp.concatenate([qpos_free[..., :2], yaw_from_quat(qpos_free[..., 3:7])[..., None]], -1)


@functools.partial(jax.jit, static_argnames=("stride",))
def metric(boxes, pose, target, symmetry: int, rig: StereoRig, stride: int = 4):
    """dict(iou, rot_err_deg) of the shape at ``pose (3,)`` vs ``target (3,)`` (camera-1 view).

    Rotation error is the yaw difference modulo 360/symmetry deg, in [0, 180/symmetry]. Jitted
    (``stride`` static; ``symmetry`` traced, so shapes of any symmetry share one program)."""
    m = silhouette(boxes, pose, rig, 1, stride)
    t = silhouette(boxes, target, rig, 1, stride)
    period = 2 * jnp.pi / symmetry
    d = jnp.mod(pose[2] - target[2] + period / 2, period) - period / 2
    return dict(iou=iou(m, t), rot_err_deg=jnp.degrees(jnp.abs(d)))


def best_of(iou_r, rot_err_r):
    """Paper scoring over rollouts (last axis): the rollout of highest IoU gives both numbers."""
    i = jnp.argmax(iou_r, axis=-1)
    take = lambda a: jnp.take_along_axis(a, i[..., None], axis=-1)[..., 0]
    return take(iou_r), take(rot_err_r)


# ---------------------------------------------------------------- scripted expert

def expert_trajectory(meta: dict, hz: float = 6.0, push_speed: float = 0.05, contact_z: float = 0.002) -> np.ndarray:
    """Scripted push (world tool poses ``(T, 4, 4)`` at ``hz``): hover behind the shape on the
    line from its start to the target, paddle face (tool x) along that line, descend, push in a
    straight line until the shape's centroid would be at the target position, retreat up.

    The pusher bottom (tool z = 0.18 m) is held ``contact_z`` above the table."""
    start, target = np.asarray(meta["start"]), np.asarray(meta["target"])
    d = target[:2] - start[:2]
    dist = float(np.linalg.norm(d))
    u = d / max(dist, 1e-9)
    boxes = np.asarray(meta["boxes"])
    # how far the footprint extends behind the centroid along -u
    P, inside = _footprint_grid(boxes[boxes[:, 2] > 0])
    c, s = math.cos(start[2]), math.sin(start[2])
    pts = P[inside] @ np.array([[c, s], [-s, c]])  # rotate object-frame points to world
    back = float(np.max(-(pts @ u)))
    r_push = 0.01  # half-thickness of the pusher paddle along its push direction (tool x)
    p0 = start[:2] - u * (back + r_push + 0.015)
    p1 = p0 + u * (dist + 0.015)
    z_low = 0.18 + contact_z
    z_high = z_low + 0.08
    yaw = math.atan2(u[1], u[0])
    R = scenes.yaw_pose(0, 0, 0, yaw)[:3, :3] @ TOOL_DOWN
    n_push = max(int(math.ceil(np.linalg.norm(p1 - p0) / push_speed * hz)), 2)
    pts_xy = [p0 + (p1 - p0) * (k + 1) / n_push for k in range(n_push)]
    out = []
    n0 = int(0.8 * hz)
    out += [(p0, z_high)] * n0
    out += [(p0, z_high + (z_low - z_high) * (k + 1) / n0) for k in range(n0)]
    out += [(p, z_low) for p in pts_xy]
    out += [(p1, z_low + (z_high - z_low) * (k + 1) / n0) for k in range(n0)]
    T = np.zeros((len(out), 4, 4))
    for i, (p, z) in enumerate(out):
        T[i] = np.eye(4)
        T[i, :3, :3] = R
        T[i, :3, 3] = [p[0], p[1], z]
    return T
