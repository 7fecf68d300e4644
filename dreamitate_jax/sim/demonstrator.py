"""Human-like demonstrators: a free-floating tool (no robot arm) moved the way a person moves it.

A demonstration scene is the task's scene (:mod:`dreamitate_jax.sim.tasks`) with the arm(s) and
their actuators removed and, per arm, two mocap bodies added: the task's tool (``demo_tool``;
bimanual rotation: ``demo_tool_left`` / ``demo_tool_right``), with the same visual and collision
primitives as on the robot, pushing the objects physically (a mocap body is kinematic and
infinitely heavy), and a hand (``hand`` / ``hand_left`` / ``hand_right``,
:mod:`dreamitate_jax.sim.hand`, visual only).  C MuJoCo steps the physics at the scene's
timestep; at every step the mocap poses are set from the demonstrator's plan, so the objects
respond to the tool as they would to a person's.

How it moves like a person:

* motion is a queue of **minimum-jerk** segments (``10 t^3 - 15 t^4 + 6 t^5``) between poses;
* **varied speed**: each episode draws a speed factor, each segment a duration jitter, and the
  plan is time-scaled to finish inside the clip the video model sees
  (:attr:`dreamitate_jax.data.clips.ClipSpec.covered_s`: 2.0 s for push-shape and rotation,
  2.4 s for sweeping and scooping, counted from frame 0, which is the empty scene);
* **tremor**: a sum of 6-11 Hz sinusoids (~0.4 mm, ~0.3 deg) on top of the plan, one per hand;
* **multi-modal choices**, drawn per episode: push-shape -- which face of the shape to push,
  one or two pushes, which of the two pushes turns it; sweeping -- which particle, and which
  way round an obstacle (a left or right detour); rotation -- where along the object's faces
  the two pads pinch and how high, how hard, how far it turns (30-60 deg) and how fast;
  scooping -- the drag heading (entry side), the dig angle, the carry route round / over the
  distractors, which way the wrist turns to pour;
* **closed loop** like a person watching the scene: push-shape replans its next push from the
  shape's actual pose after each push; sweeping steers the brush sideways to keep the particle
  in front of its centre; rotation and scooping plan from the scene's state when the hand comes
  in (the object's actual pose; the settled pile).

Multi-step push-shape (``DemoConfig(steps=N)``): consecutive clip-long windows, each starting
with the tool out of view, as the paper's push-shape recordings are ("pushed to a location in
multiple steps"); see :class:`DemoConfig`.

Frame 0 (``t = 0``) shows the scene without tool or hand (both parked far above the cameras);
the tool appears at its first pose at frame 1.

Entry point: :func:`run_demonstration(task, seed, split, ...)`; ``on_frame(model, data, i)`` is
called at every video frame time (``i / fps``), which is where :mod:`dreamitate_jax.collect`
renders.
"""

from __future__ import annotations

import dataclasses
import math
import xml.etree.ElementTree as ET
from typing import Callable, NamedTuple

import mujoco
import numpy as np

from dreamitate_jax.camera import StereoRig
from dreamitate_jax.data.clips import task_spec
from dreamitate_jax.sim import hand as hand_mod
from dreamitate_jax.sim import scenes, tools
from dreamitate_jax.sim.tasks import sweeping as sw

__all__ = ["DEMO_TASKS", "DemoConfig", "DemoResult", "scene_key", "demo_scene_xml", "min_jerk", "tool_body_names",
           "hand_body_names", "tool_geom_prefixes", "object_extents", "ROT_SHOULDERS",
           "run_demonstration", "PARK_POS", "push_faces", "PUSH_SUCCESS_IOU", "PUSH_SUCCESS_ROT_DEG"]

DEMO_TASKS = ("push_shape", "sweeping", "rotation", "scooping")
PARK_POS = np.array([0.0, 0.0, 5.0])  # tool / hand position while not in the scene (out of view)
TOOL_DOWN = np.diag([1.0, -1.0, -1.0])  # tool z pointing at the table (as the tasks' experts)
TOOL_BODY = "demo_tool"
HAND_BODY = "hand"


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """fps: video frame rate; duration_s: recording length (None: the task's clip duration,
    times ``steps``); motion_s: the motion must be finished by then (None: the clip's covered
    time minus 0.1 s; per step); tremor_mm / tremor_deg: tremor amplitudes; hand: add the hand
    and forearm.

    steps (push-shape only): a multi-step demonstration, as the paper's push-shape recordings
    ("an object is pushed to a location in multiple steps"): up to ``steps`` consecutive
    windows of one clip duration each; every window starts with the tool out of view (its first
    frame shows the scene, as a clip's frame 0 must), the person pushes inside the window's
    covered time, replanning from the shape's pose, and withdraws.  The recording stops at the
    first window boundary where the shape sits on its target (IoU >= 0.85 and yaw error <= 7
    deg: the person sees it is done) or after the last window; success is the task metric at the
    end of the episode, as for one step.

    push_lookahead (push-shape only): the person's foresight -- before each push, this many of
    the planner's cheapest plans (and variants of them, short corrective pushes with the
    paddle's end, and stopping) are played out in a copy of the world and one of those with
    the best outcome is taken (``_PushShapeDemo._choose_imagined``); 0 -- the planner's choice
    alone (how the demonstrations were made before 2026-12-15's session 5)."""

    fps: float = 30.0
    duration_s: float | None = None
    motion_s: float | None = None
    tremor_mm: float = 0.4
    tremor_deg: float = 0.3
    hand: bool = True
    steps: int = 1
    push_lookahead: int = 12


class DemoResult(NamedTuple):
    T_world_tool: np.ndarray  # (T, 4, 4) tool pose at each video frame (frame 0: parked); (T, K, 4, 4) for K tools
    success: bool
    metrics: dict  # task metric numbers (floats) + the demonstrator's choices
    objects: tuple  # the scene's object ids
    n_frames: int
    fps: float
    scene: scenes.Scene


def scene_key(seed: int) -> np.ndarray:
    """The raw PRNG key ``(2,) uint32`` for ``seed`` (= ``jax.random.PRNGKey(seed)``'s data)."""
    seed = int(seed)
    if seed < 0:
        raise ValueError(f"seed: must be non-negative, got {seed}")
    return np.array([(seed >> 32) & 0xFFFFFFFF, seed & 0xFFFFFFFF], np.uint32)


def min_jerk(tau):
    """Minimum-jerk position profile ``s(tau)`` on [0, 1] (clipped outside)."""
    if isinstance(tau, float):  # the per-physics-step call: np.clip costs ~6 us a scalar
        t = 0.0 if tau < 0.0 else (1.0 if tau > 1.0 else tau)  # NaN stays NaN, as with np.clip
    else:
        t = np.clip(tau, 0.0, 1.0)
    return t * t * t * (10.0 - 15.0 * t + 6.0 * t * t)


def _tool_R(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ TOOL_DOWN


def _dir(a: float) -> np.ndarray:
    return np.array([math.cos(a), math.sin(a)])


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


# ---------------------------------------------------------------- scene


def tool_body_names(scene: scenes.Scene) -> tuple:
    """Mocap body names of the scene's tools: ``("demo_tool",)`` for one tool, else
    ``("demo_tool_<prefix>", ...)`` (e.g. ``demo_tool_left``, ``demo_tool_right``)."""
    if len(scene.arms) == 1:
        return (TOOL_BODY,)
    return tuple(f"{TOOL_BODY}_{mnt.prefix.rstrip('_')}" for mnt in scene.arms)


def hand_body_names(scene: scenes.Scene) -> tuple:
    """Mocap body names of the hands (one per tool): ``("hand",)`` or ``("hand_<prefix>", ...)``."""
    if len(scene.arms) == 1:
        return (HAND_BODY,)
    return tuple(f"{HAND_BODY}_{mnt.prefix.rstrip('_')}" for mnt in scene.arms)


def tool_geom_prefixes(scene: scenes.Scene) -> tuple:
    """Geom-name prefixes of the demonstration tools (``demo_`` or ``demo_<prefix>``)."""
    if len(scene.arms) == 1:
        return ("demo_",)
    return tuple(f"demo_{mnt.prefix}" for mnt in scene.arms)


def demo_scene_xml(scene: scenes.Scene, hand: bool = True) -> str:
    """The task scene's MJCF without arms and actuators, plus a mocap tool (and hand) per arm."""
    root = ET.fromstring(scene.xml)
    world = root.find("worldbody")
    if world is None or len(scene.arms) not in (1, 2):
        raise ValueError(f"scene {scene.task}: demonstrations support one or two tools, got {len(scene.arms)} arms")
    for mnt in scene.arms:
        for b in list(world):
            if b.tag == "body" and b.get("name") == f"{mnt.prefix}base":
                world.remove(b)
    for act in root.findall("actuator"):
        root.remove(act)
    frag = "<root>"
    for k, (mnt, body, gp, hb) in enumerate(zip(scene.arms, tool_body_names(scene), tool_geom_prefixes(scene),
                                                hand_body_names(scene))):
        pp = PARK_POS + np.array([0.4 * k, 0.0, 0.0])
        frag += (f'<body name="{body}" mocap="true" pos="{pp[0]} {pp[1]} {pp[2]}">'
                 f'{tools.tool_body_xml(mnt.tool, gp)}</body>')
        if hand:
            frag += hand_mod.hand_body_xml(hb)
    frag += "</root>"
    for el in ET.fromstring(frag):
        world.append(el)
    return ET.tostring(root, encoding="unicode")


# ---------------------------------------------------------------- motion primitives


@dataclasses.dataclass
class _Seg:
    """A motion segment of ``dur`` seconds: ``fn(s, data) -> (pos (3,), yaw)`` with ``s`` the
    min-jerk progress in [0, 1] (or the raw time fraction when ``raw``)."""

    dur: float
    fn: Callable
    raw: bool = False


def _line(p0, y0, p1, y1):
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    dy = _wrap(y1 - y0)
    return lambda s, d=None: (p0 + s * (p1 - p0), y0 + s * dy)


class _Tremor:
    def __init__(self, rng: np.random.Generator, mm: float, deg: float):
        k = 3
        self.f = rng.uniform(6.0, 11.0, (4, k))
        self.ph = rng.uniform(0, 2 * np.pi, (4, k))
        self.a = np.concatenate([np.full((3, k), mm * 1e-3 / math.sqrt(k)), np.full((1, k), math.radians(deg) / math.sqrt(k))])
        self.a[2] *= 0.5  # less vertical tremor (the tool rests near the table)

    def __call__(self, t):
        v = np.sum(self.a * np.sin(2 * np.pi * self.f * t + self.ph), axis=1)
        return v[:3], v[3]


# ---------------------------------------------------------------- push-shape


_PADDLE_HALF = 0.01  # pusher paddle half-thickness along its push direction (tool x)
_PADDLE_HALF_W = 0.037  # usable half-width of the 80 mm paddle (tool y)
_PUSH_Z = 0.18 + 0.002  # tool origin height with the paddle 2 mm above the table
_PRE = 0.02  # pre-contact standoff behind the face (m)
_FACE_MIN_LEN = 0.015  # a pushable face is at least this long (m) ...
_FACE_SLACK = 0.004  # ... and the centroid's line of push passes this far inside its contact
_V_MAX = 0.35  # fastest push (m/s)
_NUDGE_HALF = 0.04  # the paddle's half-width: its end face is this far from the tool axis (tool y)
_NUDGE_MAX = 0.04  # longest nudge (m)
_IMAGINE_TEMP = 0.1  # outcome-error scale of the choice among imagined plans (see _error)


def _box_corners2d(boxes: np.ndarray) -> np.ndarray:
    out = []
    for cx, cy, L, W, a in boxes[boxes[:, 2] > 0]:
        c, s = math.cos(a), math.sin(a)
        for sx in (-1, 1):
            for sy in (-1, 1):
                u, v = sx * L / 2, sy * W / 2
                out.append((cx + c * u - s * v, cy + s * u + c * v))
    return np.array(out)


def _convex_hull(pts: np.ndarray) -> np.ndarray:
    """Vertices ``(H, 2)`` of the convex hull of ``pts (N, 2)``, counter-clockwise, collinear
    points dropped (Andrew's monotone chain)."""
    P = sorted(set(map(tuple, np.round(pts, 12))))
    cross = lambda o, a, b: (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    lower, upper = [], []
    for p in P:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 1e-12:
            lower.pop()
        lower.append(p)
    for p in reversed(P):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 1e-12:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def push_faces(boxes: np.ndarray) -> list:
    """Faces of a push-shape footprint a flat paddle can push stably: the edges of the
    footprint's convex hull (a flat paddle pressed against a shape settles on one), each
    returned as (push angle alpha in the object frame, distance m of the edge from the
    centroid).  An edge is usable when it is >= 15 mm long and the centroid projects onto it
    with 4 mm to spare (a paddle centred on the centroid line then pushes without turning).
    ``boxes`` (K, 5) are in the object frame, whose origin is the footprint centroid."""
    pts = _box_corners2d(np.asarray(boxes, np.float64))
    v = _convex_hull(pts)  # counter-clockwise
    out = []
    for k in range(len(v)):
        p0, p1 = v[k], v[(k + 1) % len(v)]
        e = p1 - p0
        length = float(np.linalg.norm(e))
        if length < _FACE_MIN_LEN:
            continue
        e = e / length
        n = np.array([e[1], -e[0]])  # outward for a counter-clockwise hull
        t = float(-p0 @ e)
        if not _FACE_SLACK <= t <= length - _FACE_SLACK:
            continue
        m = float(p0 @ n)
        # the material the paddle (80 mm wide) actually touches: a hull edge may bridge a
        # concavity (the open side of an L, the ends of an I's bars); within 4 mm of the edge
        # counts (the shape turns that little to sit flush).  The paddle centre may sit off the
        # centroid line by ``o`` as long as the touched material straddles the line.
        sv = np.linspace(-0.1, 0.1, 201)
        touch = np.zeros(len(sv), bool)
        for depth in (0.001, 0.0025, 0.004):
            touch |= _inside_boxes(boxes, m * n[None] + sv[:, None] * e[None] - depth * n[None])
        best = None
        for o in np.linspace(-0.03, 0.03, 61)[np.argsort(np.abs(np.linspace(-0.03, 0.03, 61)))]:
            win = touch & (np.abs(sv - o) <= _PADDLE_HALF_W)
            if win.any() and sv[win].min() <= -_FACE_SLACK and sv[win].max() >= _FACE_SLACK:  # (5 mm before 2026-12-15: Y lacked its arm ends)
                best = float(o)
                break
        if best is not None:
            out.append((float(math.atan2(-n[1], -n[0])), m, best))
    return out


def _inside_boxes(boxes: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Points ``q (N, 2)`` (object frame) inside the union of ``boxes (K, 5)``."""
    inside = np.zeros(len(q), bool)
    for cx, cy, L, W, a in np.asarray(boxes)[np.asarray(boxes)[:, 2] > 0]:
        c, s = math.cos(a), math.sin(a)
        dx, dy = q[:, 0] - cx, q[:, 1] - cy
        inside |= (np.abs(c * dx + s * dy) <= L / 2) & (np.abs(-s * dx + c * dy) <= W / 2)
    return inside


def _sinc(x):
    return 1.0 if abs(x) < 1e-9 else math.sin(x) / x


def _plan_pushes(cur, tgt, faces, sym: int, rng, max_pushes: int = 2):
    """Candidate push plans from object pose ``cur (3,)`` to ``tgt (3,)``; returns a list of
    (cost, [(alpha, m, S, dtheta), ...]) -- each push: face, arc length, turn during it."""
    period = 2 * math.pi / sym
    dth = float((tgt[2] - cur[2] + period / 2) % period - period / 2)
    dp = np.asarray(tgt[:2], float) - np.asarray(cur[:2], float)
    plans = []
    for a_face in faces:
        th0 = cur[2] + a_face[0]
        c = _sinc(dth / 2) * _dir(th0 + dth / 2)
        # single arc push
        S = float(np.linalg.norm(dp)) / _sinc(dth / 2)
        ang_err = abs(_wrap(math.atan2(dp[1], dp[0]) - (th0 + dth / 2)))
        if ang_err < math.radians(8 if max_pushes > 1 else 25) and S >= max(0.01, abs(dth) * 0.06):
            plans.append((S + 0.5 * S * ang_err, [(a_face[0], a_face[1], S, dth, a_face[2])]))
        if max_pushes < 2:
            # a correcting push: straight along this face's direction, by the projection of the
            # remaining offset (its sideways remainder costs 3x)
            dA = _dir(cur[2] + dth / 2 + a_face[0])
            S = float(dp @ dA)
            lat = abs(float(dp[0] * dA[1] - dp[1] * dA[0]))
            if S > 0.004:
                plans.append((S + 3 * lat + 0.01, [(a_face[0], a_face[1], S, dth, a_face[2])]))
            continue
        for b_face in faces:
            # (1) arc with A, then straight with B at the final yaw
            dB = _dir(cur[2] + dth + b_face[0])
            # (2) straight with B at the current yaw, then arc with A (which starts at that yaw)
            dB2 = _dir(cur[2] + b_face[0])
            for order, M in ((0, np.stack([c, dB], 1)), (1, np.stack([dB2, c], 1))):
                if abs(np.linalg.det(M)) < 0.15:
                    continue
                S1, S2 = np.linalg.solve(M, dp)
                S_arc, S_str = (S1, S2) if order == 0 else (S2, S1)
                if S_arc < max(0.02, abs(dth) * 0.06) or S_str < 0.012:
                    continue
                arc = (a_face[0], a_face[1], float(S_arc), dth, a_face[2])
                st = (b_face[0], b_face[1], float(S_str), 0.0, b_face[2])
                plans.append((S_arc + S_str + 0.04, [arc, st] if order == 0 else [st, arc]))
    return plans


def _push_segments(obj_pose, push, v: float, jitter: Callable[[], float]):
    """Segments of one push from object pose ``obj_pose (3,)``: go above the pre-contact pose,
    descend, push (min-jerk along the arc), back off and lift."""
    alpha, m, S, dth, o = push
    th0 = obj_pose[2] + alpha
    c0 = np.asarray(obj_pose[:2], float)
    off = m + _PADDLE_HALF + 0.001

    def centroid(sig):  # virtual centroid after arc length sig (arc with total turn dth over S)
        if sig <= 0:
            return c0 + sig * _dir(th0), th0
        k = dth / S
        h = th0 + k * sig
        if abs(k) < 1e-9:
            return c0 + sig * _dir(th0), th0
        # integral of dir(th0 + k s) ds
        return c0 + np.array([math.sin(h) - math.sin(th0), math.cos(th0) - math.cos(h)]) / k, h

    def paddle(sig):
        c, h = centroid(sig)
        side = np.array([-math.sin(h), math.cos(h)])  # the paddle's long axis (lateral offset o)
        return np.array([*(c - _dir(h) * off + o * side), _PUSH_Z]), h

    p_pre, y_pre = paddle(-_PRE)
    up = np.array([0, 0, 0.035])
    segs = [
        _Seg(0.12 * jitter(), _line(p_pre + up, y_pre, p_pre, y_pre)),
        _Seg((S + _PRE) / v * jitter(), lambda s, d=None: paddle(-_PRE + s * (S + _PRE))),
    ]
    p_end, y_end = paddle(S)
    p_back = p_end - np.array([*(_dir(y_end) * 0.012), 0.0])
    segs.append(_Seg(0.12 * jitter(), _line(p_end, y_end, p_back + up, y_end)))
    return segs, (p_pre + up, y_pre)


def _footprint_points(boxes, res: float = 0.0015):
    """A ``res`` grid over the footprint's extent (object frame) and which points lie inside."""
    from dreamitate_jax.sim.tasks import push_shape as ps

    return ps._footprint_grid(np.asarray(boxes)[np.asarray(boxes)[:, 2] > 0], res=res)


def _footprint_iou(pts, boxes, a, b) -> float:
    """Top-down IoU of a footprint at poses ``a`` and ``b`` (x, y, yaw) from ``pts (N, 2)``,
    points spread evenly over it (object frame): with f the fraction of the points at ``a``
    that fall inside the footprint at ``b``, IoU = f / (2 - f) (both have the same area)."""
    ca, sa = math.cos(a[2]), math.sin(a[2])
    cb, sb = math.cos(b[2]), math.sin(b[2])
    w = pts @ np.array([[ca, sa], [-sa, ca]]) + np.asarray(a[:2], float)  # to the world
    q = (w - np.asarray(b[:2], float)) @ np.array([[cb, -sb], [sb, cb]])  # into b's frame
    f = float(np.mean(_inside_boxes(boxes, q)))
    return f / (2.0 - f)


def _first_material(boxes, q, n, reach: float = 0.045):
    """The first point of the footprint on the line from hull point ``q`` inwards (along
    ``-n``), within ``reach`` (a hull edge may bridge a concavity); None if there is none."""
    depth = np.linspace(0.0, reach, int(round(reach / 0.0005)) + 1)
    hit = _inside_boxes(boxes, q[None] - (depth[:, None] + 0.001) * n[None])
    return q - depth[int(np.argmax(hit))] * n if hit.any() else None


def _hull_edges(hull, min_len: float = 1e-6):
    """The edges of a counter-clockwise hull ``(H, 2)`` at least ``min_len`` long, as
    ``(p0, unit direction e, length L, outward normal n, t0)`` with ``t0`` the parameter of the
    origin's (the centroid's) foot on the edge's line, ``p0 + t0 e``."""
    for k in range(len(hull)):
        p0, p1 = hull[k], hull[(k + 1) % len(hull)]
        L = float(np.linalg.norm(p1 - p0))
        if L < min_len:
            continue
        e = (p1 - p0) / L
        yield p0, e, L, np.array([e[1], -e[0]]), float(-p0 @ e)


_NUDGE_FLAT = math.radians(15.0)  # a hull corner this blunt counts as flat for the paddle's end


def _turn(e0, e1) -> float:
    """The angle (rad) between consecutive unit edge directions ``e0``, ``e1``."""
    return math.acos(max(-1.0, min(1.0, float(e0 @ e1))))


def _nudge_contacts(hull, boxes) -> list:
    """The hull edges the paddle's end can push through the centroid: those the centroid
    projects onto (up to an end where the hull turns by less than ``_NUDGE_FLAT``: the 20 mm
    end pushes a nearly flat side there; at a sharper corner ``_FACE_SLACK`` inside, as for a
    face), as ``(alpha, contact (2,))`` in the object frame (``alpha``: the push direction)."""
    edges = list(_hull_edges(hull))
    out = []
    for k, (p0, e, L, n, t) in enumerate(edges):
        lo = 0.0 if _turn(edges[k - 1][1], e) < _NUDGE_FLAT else _FACE_SLACK
        hi = L if _turn(e, edges[(k + 1) % len(edges)][1]) < _NUDGE_FLAT else L - _FACE_SLACK
        if not lo <= t <= hi:
            continue
        contact = _first_material(boxes, p0 + t * e, n)  # on the centroid's line
        if contact is not None:
            out.append((math.atan2(-n[1], -n[0]), (float(contact[0]), float(contact[1]))))
    return out


def _nudges(contacts, cur, tgt) -> list:
    """Short corrective pushes with the paddle's end (its 20 mm side, so any hull edge will do,
    not only the faces a flat paddle can push stably), through the centroid from ``contacts``
    (:func:`_nudge_contacts` of the shape): along each such direction within 35 deg of the remaining offset,
    by the offset's projection (from 3 mm; at most ``_NUDGE_MAX``) and by half of it. Returned as push tuples
    ``(alpha, 0, S, 0, 0, "nudge", (cx, cy))`` (object frame contact)."""
    dp = np.asarray(tgt[:2], float) - np.asarray(cur[:2], float)
    out = []
    for alpha, contact in contacts:
        a = cur[2] + alpha
        u = np.array([math.cos(a), math.sin(a)])
        S = float(dp @ u)
        if S < 0.003 or abs(float(dp[0] * u[1] - dp[1] * u[0])) > S * math.tan(math.radians(35)):
            continue
        S = min(S, _NUDGE_MAX)
        # and half of it: the end meets a slanted side of some shapes (Z's diagonal), whose push
        # drifts sideways and turns the shape; a shorter one can still help
        out += [(alpha, 0.0, S_, 0.0, 0.0, "nudge", contact) for S_ in (S, 0.5 * S) if S_ >= 0.003]
    return out


def _nudge_pairs(contacts, cur, tgt, k: int = 6) -> list:
    """Two nudges whose sum is the remaining offset, for an offset no single nudge direction
    points along: each pair of directions 40-140 deg apart in ``contacts`` (:func:`_nudge_contacts`) that
    spans it with both lengths in 3 mm .. ``_NUDGE_MAX``; the ``k`` shortest pairs, as
    two-push plans of :func:`_nudges` tuples."""
    dp = np.asarray(tgt[:2], float) - np.asarray(cur[:2], float)
    nc = contacts
    pairs = []
    for i in range(len(nc)):
        for j in range(len(nc)):
            if i == j:
                continue
            a1, a2 = cur[2] + nc[i][0], cur[2] + nc[j][0]
            sep = abs((a2 - a1 + math.pi) % (2 * math.pi) - math.pi)
            if not math.radians(40) <= sep <= math.radians(140):
                continue
            U = np.array([[math.cos(a1), math.cos(a2)], [math.sin(a1), math.sin(a2)]])
            s1, s2 = np.linalg.solve(U, dp)
            if 0.003 <= s1 <= _NUDGE_MAX and 0.003 <= s2 <= _NUDGE_MAX:
                pairs.append((s1 + s2, [(nc[i][0], 0.0, float(s1), 0.0, 0.0, "nudge", nc[i][1]),
                                        (nc[j][0], 0.0, float(s2), 0.0, 0.0, "nudge", nc[j][1])]))
    pairs.sort(key=lambda p: p[0])
    return [p[1] for p in pairs[:k]]


def _twists(hull, boxes, cur, tgt, sym: int) -> list:
    """Short pushes with the paddle's end off the centroid's line, which turn the shape the way
    its yaw error asks (the torque's sign), for a yaw error > 2 deg: on every hull edge, contact
    20 or 35 mm either side of the centroid's foot, pushed 4, 8 or 12 mm. Same tuples as
    :func:`_nudges`."""
    period = 2 * math.pi / sym
    dth = float((tgt[2] - cur[2] + period / 2) % period - period / 2)
    if abs(dth) < math.radians(2.0):
        return []
    out = []
    for p0, e, L, n, t0 in _hull_edges(hull, 0.02):
        alpha = math.atan2(-n[1], -n[0])
        u = -n
        for off in (-0.035, -0.02, 0.02, 0.035):
            t = t0 + off
            if not 0.005 <= t <= L - 0.005:
                continue
            q = _first_material(boxes, p0 + t * e, n)
            if q is None:
                continue
            if math.copysign(1.0, q[0] * u[1] - q[1] * u[0]) != math.copysign(1.0, dth):
                continue
            out += [(alpha, 0.0, S, 0.0, 0.0, "nudge", (float(q[0]), float(q[1]))) for S in (0.004, 0.008, 0.012)]
    return out


def _nudge_segments(obj_pose, nudge, v: float):
    """Segments of a nudge (see :func:`_nudges`): the paddle turned 90 deg, its end face on the
    contact point, pushed straight by S, backed off and lifted."""
    alpha, S, (px, py) = nudge[0], nudge[2], nudge[6]
    th = obj_pose[2]
    h = th + alpha
    c, s_ = math.cos(th), math.sin(th)
    contact = np.asarray(obj_pose[:2], float) + np.array([c * px - s_ * py, s_ * px + c * py])
    yaw = h - math.pi / 2  # tool +y (the paddle's end) leads

    def tool(sig):
        return np.array([*(contact + (sig - _NUDGE_HALF - 0.001) * _dir(h)), _PUSH_Z]), yaw

    p_pre, _ = tool(-_PRE)
    up = np.array([0, 0, 0.035])
    p_end, _ = tool(S)
    p_back = p_end - np.array([*(_dir(h) * 0.012), 0.0])
    segs = [_Seg(0.12, _line(p_pre + up, yaw, p_pre, yaw)),
            _Seg((S + _PRE) / v, lambda s, d=None: tool(-_PRE + s * (S + _PRE))),
            _Seg(0.12, _line(p_end, yaw, p_back + up, yaw))]
    return segs, (p_pre + up, yaw)


def _segments(obj_pose, push, v: float):
    return _nudge_segments(obj_pose, push, v) if len(push) > 5 else _push_segments(obj_pose, push, v, lambda: 1.0)


class _PushShapeDemo:
    # The scene carries the push-shape physics (elliptic cones, ``push_shape.OPTION_XML``).  They
    # made the demonstrator's plans hit too (3-step episodes: 68% -> 80% of 50 training scenes,
    # 78% -> 84% of 50 test scenes, before foresight).  Rotation and scooping did worse with
    # them (50%, 92% of 50 training scenes), so they keep the scene's pyramidal cones.

    def __init__(self, m, scene, rng, t_end):
        self.m, self.meta, self.rng, self.t_end = m, scene.meta, rng, t_end
        self.qadr = m.jnt_qposadr[m.joint("shape_free").id]
        self.faces = push_faces(np.asarray(self.meta["boxes"]))
        P, inside = _footprint_points(np.asarray(self.meta["boxes"]))
        self._pts = P[inside]
        self.hull = _convex_hull(_box_corners2d(np.asarray(self.meta["boxes"], np.float64)))
        self._contacts = _nudge_contacts(self.hull, np.asarray(self.meta["boxes"]))  # the shape's nudge sides
        self.sym = int(self.meta["symmetry"])
        self.v_pref = rng.uniform(0.09, 0.15)
        self.n_pushes = 0
        self.step, self.step_pushes = 0, 0
        self.n_steps = 1  # demonstration steps of the episode (set by the runner)
        self.choices = []
        self.lookahead = 0  # plans played out before each push (set by the runner; 0: none)
        self._d_sim = mujoco.MjData(m)
        self._tool_mocap = m.body_mocapid[m.body(tool_body_names(scene)[0]).id]
        hb = hand_body_names(scene)[0]
        self._hand_mocap = [m.body_mocapid[m.body(hb).id]] if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, hb) >= 0 else []

    def begin_step(self, k: int, t_end: float):
        """Start demonstration step ``k`` (multi-step episodes), its motion ending by ``t_end``."""
        self.step, self.t_end, self.step_pushes = int(k), float(t_end), 0

    def done(self, d, rig) -> bool:
        """The shape visibly sits on its target (a margin inside the success criterion)."""
        from dreamitate_jax.sim.tasks import push_shape as ps

        met = ps.metric(np.asarray(self.meta["boxes"], np.float32), self.pose(d).astype(np.float32),
                        np.asarray(self.meta["target"], np.float32), self.sym, rig)
        return float(met["iou"]) >= 0.85 and float(met["rot_err_deg"]) <= 7.0

    def pose(self, d):
        q = d.qpos[self.qadr:self.qadr + 7]
        w, x, y, z = q[3:]
        return np.array([q[0], q[1], math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))])

    def _choose(self, cur, max_pushes, d=None, left=None, first=True, allow_none=False):
        plans = _plan_pushes(cur, self.meta["target"], self.faces, self.sym, self.rng, max_pushes)
        if d is not None and self.lookahead > 0 and (plans or allow_none):  # (nudges need no plan)
            return self._choose_imagined(d, plans, np.array([p[0] for p in plans]), left, first, allow_none)
        if not plans:
            return None
        costs = np.array([p[0] for p in plans])
        w = np.exp(-(costs - costs.min()) / 0.015)
        return plans[int(self.rng.choice(len(plans), p=w / w.sum()))][1]

    def _choose_imagined(self, d, plans, costs, left, first, allow_none):
        """The person's foresight. Candidates: the ``lookahead`` cheapest plans; their first
        push with a 1.6x sharper turn (arcs under-turn some faces); short pushes with the paddle's end (:func:`_nudges`,
        :func:`_twists`: the corrections a flat face cannot make on shapes with one or two
        stable faces); with ``allow_none``, pushing no more (``[]``). Each is played out in a
        copy of the world (:meth:`_imagine`), and one is drawn among those whose outcome is
        near the best (softmax over :meth:`_error`, ``_IMAGINE_TEMP``)."""
        cands = [plans[i][1] for i in np.argsort(costs, kind="stable")[: self.lookahead]]
        for pushes in list(cands):
            a, m_, S, dth, o = pushes[0]
            if abs(dth) > math.radians(3.0):
                cands.append([(a, m_, S, 1.6 * dth, o)] + pushes[1:])
        cur = self.pose(d)
        boxes = np.asarray(self.meta["boxes"])
        cands += [[nd] for nd in _nudges(self._contacts, cur, self.meta["target"])
                  + _twists(self.hull, boxes, cur, self.meta["target"], self.sym)]
        cands += _nudge_pairs(self._contacts, cur, self.meta["target"])
        outcome, kept = [], []
        for pushes in cands:
            # played as the runner will execute it in the time left (or not at all)
            fit = (pushes, self.v_pref) if left is None else self._fit_plan(pushes, left, first)
            if fit is None:
                continue
            kept.append(fit[0])
            outcome.append(self._imagine(d, *fit))
        cands = kept
        if allow_none:  # [] = push no more
            cands.append([])
            outcome.append(self._error(self.pose(d)))
        if not cands:  # nothing fits the time left
            return None
        outcome = np.array(outcome)
        w = np.exp(-(outcome - outcome.min()) / _IMAGINE_TEMP)
        return cands[int(self.rng.choice(len(cands), p=w / w.sum()))]

    def _error(self, pose) -> float:
        """How far ``pose (3,)`` is from success, in the task's terms: (1 - IoU) / 0.05 + yaw
        error / 10 deg, + 1 per deg of yaw error beyond 8 deg, + 1 per 2 cm of distance (which
        ranks outcomes that do not overlap the target at all, where the IoU is flat); the IoU of
        the footprints seen from above (:func:`_footprint_iou`; the task's camera-1 IoU costs
        ~0.2 s a call)."""
        tgt = np.asarray(self.meta["target"], float)
        period = 2 * math.pi / self.sym
        rot = math.degrees(abs((pose[2] - tgt[2] + period / 2) % period - period / 2))
        iou = _footprint_iou(self._pts, np.asarray(self.meta["boxes"]), pose, tgt)
        dist = float(np.hypot(*(np.asarray(pose[:2], float) - tgt[:2])))
        return (1.0 - iou) / 0.05 + rot / 10.0 + max(0.0, rot - 8.0) + dist / 0.02

    def _imagine(self, d, pushes, v) -> float:
        """Play ``pushes`` out from state ``d`` in a scratch copy of the world (the hand out of
        the way, no tremor; pushes after the first replanned from the imagined state, as the
        runner will) and let it settle; returns :meth:`_error` of where the shape ends."""
        m, ds = self.m, self._d_sim
        mujoco.mj_copyData(ds, m, d)
        for h in self._hand_mocap:
            ds.mocap_pos[h] = PARK_POS + np.array([0.2, 0.0, 0.0])
        q = np.zeros(4)

        def put(p, yaw):
            mujoco.mju_mat2Quat(q, _tool_R(yaw).reshape(-1))
            ds.mocap_pos[self._tool_mocap] = p
            ds.mocap_quat[self._tool_mocap] = q

        dt = m.opt.timestep
        tgt = np.asarray(self.meta["target"], float)
        cur = self.pose(ds)
        for j, push in enumerate(pushes):
            if j > 0 and len(push) <= 5:  # a face push: replanned from the imagined state, as the runner will
                nxt = _plan_pushes(cur, tgt, self.faces, self.sym, self.rng, 1)
                if not nxt:
                    break
                push = min(nxt, key=lambda c: c[0])[1][0]
            segs, start = _segments(cur, push, v)
            put(*start)
            for seg in segs:
                n = max(1, int(round(seg.dur / dt)))
                for k in range(1, n + 1):
                    put(*seg.fn(k / n if seg.raw else float(min_jerk(k / n)), ds))
                    mujoco.mj_step(m, ds)
            cur = self.pose(ds)
        ds.mocap_pos[self._tool_mocap] = PARK_POS
        for _ in range(int(0.25 / dt)):  # let it come to rest
            mujoco.mj_step(m, ds)
        return self._error(self.pose(ds))

    @staticmethod
    def _plan_time(pushes, v, transfer_first: bool):
        """Seconds a plan takes at push speed ``v``: per push descend + push + lift (0.24 s +
        length / v) and a transfer (<= ~0.36 s) before every push but the very first."""
        n_tr = len(pushes) - (0 if transfer_first else 1)
        return sum(0.24 + (p[2] + _PRE) / v for p in pushes) + 0.36 * n_tr

    def _fit_speed(self, pushes, left, first):
        """The preferred push speed, or faster to fit the time left (as a person hurries, up to
        0.35 m/s); None if the plan cannot fit."""
        length = sum(p[2] + _PRE for p in pushes)
        fixed = self._plan_time(pushes, 1e9, not first)
        if fixed + length / self.v_pref <= left:
            return self.v_pref
        if left - fixed <= 0 or length / (left - fixed) > _V_MAX:
            return None
        return length / (left - fixed)

    def _part_push(self, push, left, first):
        """The first part of ``push`` that fits the time ``left`` at the fastest speed (its
        turn scaled with its length), or None if less than 1 cm would."""
        a_, m_, S_, dth_, o_ = push[:5]
        # (0.999: the part's speed, fitted back by _fit_speed, stays within _V_MAX after rounding)
        S_fit = 0.999 * _V_MAX * (left - self._plan_time([push], 1e9, not first)) - _PRE
        if S_fit < 0.01:
            return None
        return (a_, m_, min(S_fit, S_), dth_ * min(S_fit, S_) / S_, o_) + tuple(push[5:])

    def _fit_plan(self, pushes, left, first, part: bool = True):
        """``(pushes, v)`` as the runner executes a plan in the time ``left``: whole at the
        speed that fits; else its first push alone, when a later step can finish the plan;
        else (``part``, multi-step episodes) the part of its first push that fits
        (:meth:`_part_push`). None if nothing fits."""
        v = self._fit_speed(pushes, left, first)
        if v is None and len(pushes) > 1 and self.step < self.n_steps - 1:
            v = self._fit_speed(pushes[:1], left, first)
        if v is None and part and self.n_steps > 1:
            p = self._part_push(pushes[0], left, first)
            if p is not None:
                pushes, v = [p], self._fit_speed([p], left, first)
        return None if v is None else (pushes, v)

    def plan(self, d, t, first: bool):
        """Segments of the next push from the current state (None: done)."""
        cur = self.pose(d)
        tgt = np.asarray(self.meta["target"])
        period = 2 * math.pi / self.sym
        rot_err = abs((cur[2] - tgt[2] + period / 2) % period - period / 2)
        later = not first or self.step > 0  # a step after the first may find nothing left to do
        if later and (np.linalg.norm(cur[:2] - tgt[:2]) < 0.003 and rot_err < math.radians(2.0) or self.step_pushes >= 4):
            return None
        must = first and self.step == 0  # the episode's first push must exist (else: no demonstration)
        left = self.t_end - t
        pushes = self._choose(cur, 2 if first else 1, d, left, first, allow_none=not must)
        if pushes == []:  # foresight: any push would leave the shape worse off
            return None
        if pushes is None and first:  # no two-push plan: start with the best correcting push
            pushes = self._choose(cur, 1, d, left, first)
        if pushes is None:
            if must:
                raise RuntimeError("push-shape demonstrator: no push plan reaches the target")
            return None
        # too long for this step: the plan's first push when a later step can finish it
        fit = self._fit_plan(pushes, left, first, part=False)
        if fit is None and first and len(pushes) > 1:  # else start with one correcting push
            pushes = self._choose(cur, 1, d, left, first)
        if fit is None and pushes is not None:
            # else push part of the way (at the fastest speed); the next step carries on from
            # where it leaves the shape
            fit = self._fit_plan(pushes, left, first)
        if fit is None:
            if must:
                raise RuntimeError("push-shape demonstrator: the plan cannot finish inside the clip")
            return None
        pushes, v = fit
        self.v_pref = v
        push = pushes[0]  # a plan's later pushes are replanned from the state it leaves
        segs, start = _segments(cur, push, v)
        self.n_pushes += 1
        self.step_pushes += 1
        self.choices.append(dict(step=self.step, face_deg=round(math.degrees(push[0]), 1), length_m=round(push[2], 4),
                                 turn_deg=round(math.degrees(push[3]), 1), planned_pushes=len(pushes),
                                 kind="nudge" if len(push) > 5 else "face", paddle_offset_m=round(push[4], 4),
                                 pose=[round(float(x), 4) for x in cur]))  # the shape's pose when planned
        return segs, start

    def result(self, d, rig):
        from dreamitate_jax.sim.tasks import push_shape as ps

        pose = self.pose(d)
        met = ps.metric(np.asarray(self.meta["boxes"], np.float32), pose.astype(np.float32),
                        np.asarray(self.meta["target"], np.float32), self.sym, rig)
        iou, rot = float(met["iou"]), float(met["rot_err_deg"])
        ok = iou >= PUSH_SUCCESS_IOU and rot <= PUSH_SUCCESS_ROT_DEG
        return ok, dict(iou=iou, rot_err_deg=rot, n_pushes=self.n_pushes,
                        pos_err_m=float(np.linalg.norm(pose[:2] - np.asarray(self.meta["target"])[:2])),
                        final_pose=[float(v) for v in pose], choices=self.choices), (self.meta["shape"],)


PUSH_SUCCESS_IOU = 0.8  # a push-shape demonstration succeeds with IoU >= 0.8 and yaw error <= 10 deg
PUSH_SUCCESS_ROT_DEG = 10.0


# ---------------------------------------------------------------- sweeping

_SWEEP_Z = 0.175 + 0.002
_DISTRACTOR_R = 0.045  # bound on a distractor's footprint radius


def _bezier(P0, W, G, n=200):
    t = np.linspace(0, 1, n)[:, None]
    if W is None:
        pts = P0 + t * (G - P0)
    else:
        pts = (1 - t) ** 2 * P0 + 2 * (1 - t) * t * W + t ** 2 * G
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    return pts, np.concatenate([[0.0], np.cumsum(seg)])


def _clearance(pts, obstacles):
    if len(obstacles) == 0:
        return np.inf
    return float(np.min(np.linalg.norm(pts[:, None] - obstacles[None], axis=-1)))


_SWEEP_MEAN_V_MAX = 0.21  # m/s: the fastest mean sweep speed a route may need
_SWEEP_A_LAT = 0.6  # m/s^2: the lateral acceleration a bean on the brush takes on a turn
_SWEEP_LOOKAHEAD = 0.04  # m: the brush face turns towards the route this far ahead of the bean


def _sweep_v_curve(pts, s) -> float:
    """The mean speed allowed on a route (points ``pts``, arc length ``s``): its peak speed
    (~1.7x the mean, `_speed_table`) keeps the lateral acceleration on its sharpest turn
    under ``_SWEEP_A_LAT``."""
    h = np.unwrap(np.arctan2(*np.gradient(pts, axis=0).T[::-1]))
    kappa = np.abs(np.gradient(h)) / np.maximum(np.gradient(s), 1e-9)
    k_max = float(np.max(kappa[5:-5])) if len(kappa) > 10 else 0.0
    v_peak = math.sqrt(_SWEEP_A_LAT / k_max) if k_max > 1e-6 else np.inf
    return min(_SWEEP_MEAN_V_MAX, v_peak / 1.7)


def _speed_table(L: float, T: float, a_up: float = 0.35, a_down: float = 0.45):
    """Progress ``sigma(tau)`` (tau in [0, 1] over ``T`` s) of a smooth ramp-cruise-ramp speed
    profile covering ``L``: smoothstep ramps taking ``a_up`` / ``a_down`` of the time (a slow
    stop, so a rolling particle stays against the brush)."""
    tau = np.linspace(0, 1, 401)
    ramp = lambda x: min_jerk(x)
    v = np.minimum(ramp(tau / a_up), ramp((1 - tau) / a_down))
    sig = np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) / 2 * np.diff(tau))])
    return tau, sig / sig[-1] * L


class _SweepDemo:
    def __init__(self, m, scene, rng, t_end):
        self.m, self.meta, self.rng, self.t_end = m, scene.meta, rng, t_end
        self.n = int(self.meta["n_particles"])
        self.qadr = [m.jnt_qposadr[m.joint(f"particle{i}_free").id] for i in range(4)]
        self.done = False
        self.choices = {}
        self.lat = 0.0
        self.last_t = None

    def particles(self, d):
        return np.array([d.qpos[a:a + 2] for a in self.qadr[: self.n]])

    def _routes(self, parts, target, obstacles, radii=None):
        out = []
        for i, p in enumerate(parts):
            d = target - p
            L0 = float(np.linalg.norm(d))
            u = d / max(L0, 1e-9)
            perp = np.array([-u[1], u[0]])
            cands = [(None, "straight")]
            for side, sgn in (("left", 1.0), ("right", -1.0)):
                for off in (0.25 * L0, 0.4 * L0):  # gentle detours: the particle must stay on the brush
                    cands.append((p + d / 2 + sgn * off * perp, side))
            for W, side in cands:
                G = target - u * 0.012 if W is None else target - (target - W) / np.linalg.norm(target - W) * 0.012
                pts, s = _bezier(p, W, G)
                cl_part = _clearance(pts, obstacles) - _DISTRACTOR_R - 0.008
                # the brush sweeps a corridor of its half-length either side of the path
                cl_brush = _clearance(pts[:-20], obstacles) - _DISTRACTOR_R - sw.BRUSH_HALF_L
                inb = np.all(np.abs(pts) < [0.3, 0.2])
                if cl_part < 0.004 or not inb:
                    continue
                # a route on which the brush head would run into a distractor is not taken: the
                # person's brush is stopped by it, as the robot's is (the mocap brush of this world
                # passes through the static distractors unnoticed: a demonstration no robot repeats)
                if radii is not None and sw.brush_hits(pts, obstacles, radii):
                    continue
                cost = s[-1] + 0.03 * max(0.0, -cl_brush) + (0.0 if W is None else 0.03)
                out.append((cost, i, side, pts, s))
        return out

    def plan(self, d, t, first: bool):
        """One stroke: a chosen particle along a chosen route (straight, or round a distractor
        on either side), the brush face steered towards the route ahead of the particle."""
        if not first:
            return None
        parts = self.particles(d)
        target = np.asarray(self.meta["target"], float)
        obstacles = np.asarray(self.meta["distractors"], float).reshape(-1, 2)
        radii = self.meta.get("distractor_r")
        routes = self._routes(parts, target, obstacles, None if radii is None else np.asarray(radii, float))
        left = self.t_end - t - 0.16 - 0.14
        routes = [r for r in routes if r[4][-1] / _sweep_v_curve(r[3], r[4]) <= left]
        if not routes:
            raise RuntimeError("sweeping demonstrator: no particle can be swept to the target in time")
        costs = np.array([r[0] for r in routes])
        w = np.exp(-(costs - costs.min()) / 0.04)
        _, i, side, pts, s = routes[int(self.rng.choice(len(routes), p=w / w.sum()))]
        L = float(s[-1])
        # slow, steady sweeps (a rolling bean launched by a fast brush leaves it): most of the
        # time left, at a speed drawn per episode, and slower on a curved route (the bean slides
        # off the brush's end on a fast turn)
        T = min(left, max(L / 0.08, L / _sweep_v_curve(pts, s), left * self.rng.uniform(0.75, 1.0)))
        tau_tab, sig_tab = _speed_table(L, T)
        heads = np.arctan2(*np.gradient(pts, axis=0).T[::-1])
        back = sw.BRUSH_BACK  # the head's centre behind the bean (sweeping.brush_hits assumes the same)
        self.choices = dict(particle=int(i), route=side, length_m=round(L, 4))
        self.path = (pts, s, heads)

        u_end = _dir(heads[-1])
        self.steer = 0.0

        def sweep(tau, dd=None):
            sig = float(np.interp(tau, tau_tab, sig_tab))
            j = min(int(np.searchsorted(s, sig)), len(s) - 1)
            h = heads[j]
            if dd is not None:  # closed loop, smoothed: follow the particle sideways and turn
                # the brush face towards a point a little ahead on the route, so a bean that
                # drifts off the line is pushed back onto it
                p = dd.qpos[self.qadr[i]:self.qadr[i] + 2]
                e = float((p - pts[j]) @ np.array([-math.sin(h), math.cos(h)]))
                dt = 0.0 if self.last_t is None else max(dd.time - self.last_t, 0.0)
                self.last_t = dd.time
                a = min(1.0, dt / 0.12)
                self.lat += (np.clip(e, -0.03, 0.03) - self.lat) * a
                la = sig + _SWEEP_LOOKAHEAD
                q = pts[min(int(np.searchsorted(s, la)), len(s) - 1)] + u_end * max(la - L, 0.0)
                v = q - p
                err = _wrap(math.atan2(v[1], v[0]) - h) if np.linalg.norm(v) > 1e-3 else 0.0
                self.steer += (np.clip(err, -0.6, 0.6) - self.steer) * a
            hh = h + self.steer
            c = pts[j] + self.lat * np.array([-math.sin(h), math.cos(h)]) - _dir(hh) * back
            self.last_pose = (np.array([c[0], c[1], _SWEEP_Z]), hh + math.pi / 2)
            return self.last_pose

        p0, y0 = sweep(0.0)  # steer 0: the brush square behind the bean, on the route
        up = np.array([0, 0, 0.035])
        jit = lambda: float(self.rng.uniform(0.9, 1.1))
        # the lift starts where the (steered) sweep ended
        segs = [_Seg(0.16 * jit(), _line(p0 + up, y0, p0, y0)), _Seg(T, sweep, raw=True),
                _Seg(0.14, lambda s_, dd=None: (self.last_pose[0] + s_ * up, self.last_pose[1]))]
        return segs, (p0 + up, y0)

    def result(self, d, rig):
        parts = np.array([d.qpos[a:a + 2] for a in self.qadr])
        met = sw.metric(parts, np.asarray(self.meta["target"]), self.n)
        return bool(met["success"]), dict(min_dist_m=float(met["min_dist"]), choices=self.choices), \
            tuple(f"particle{i}" for i in range(self.n))


# ---------------------------------------------------------------- rotation (bimanual)

_PAD = 0.02  # gripper tool: pad face distance from the tool axis (tool x)
_FINGER_BOTTOM = 0.16  # finger block bottom along the tool axis (m from the mount)
ROT_SHOULDERS = (np.array([-0.2, 0.55, 0.45]), np.array([0.2, 0.55, 0.45]))  # the person's two shoulders


def object_extents(parts) -> np.ndarray:
    """Axis-aligned extents ``[[xmin, xmax], [ymin, ymax]]`` (object frame) of a rotation
    object's primitives (boxes; capsules lying along x)."""
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    for kind, pos, size in parts:
        if kind == "box":
            h = np.asarray(size[:2], float)
        else:  # capsule along x
            r, hl = size
            h = np.array([hl + r, r])
        lo = np.minimum(lo, np.asarray(pos[:2], float) - h)
        hi = np.maximum(hi, np.asarray(pos[:2], float) + h)
    return np.stack([lo, hi], 1)


class _RotationDemo:
    """Two hands, one gripper tool each, pinch the object from opposite faces and turn it
    counter-clockwise about the vertical through the grasp, hold, let go and lift.  Choices per
    episode: where along the object's long faces the pads pinch (anywhere that keeps both 50 mm
    pads on it) and how high, how hard to squeeze (1.5-3 mm into the object, 2 mm of
    penetration is ~20 N with these contacts), how far to turn (30-60 deg) and how fast (70-120
    deg/s).  The person pinches across the object's narrow width; pinching its long axis (the
    x faces, ``params["p_xfaces"]`` > 0) is supported but off: measured on 25 training scenes
    it failed 4 (the object lags the pads, wedges between them and lifts off the table).
    Closed loop: the grasp is planned from the object's pose when the hands appear."""

    def __init__(self, m, scene, rng, t_end):
        from dreamitate_jax.sim.tasks import rotation as ro

        self.m, self.meta, self.rng, self.t_end = m, scene.meta, rng, t_end
        self.obj = next(o for o in ro.OBJECTS if o["name"] == self.meta["object"])
        self.qadr = m.jnt_qposadr[m.joint("object_free").id]
        obj_body = m.body("object").id
        self.obj_geoms = {g for g in range(m.ngeom) if m.geom_bodyid[g] == obj_body}
        self.tool_geoms = [{g for g in range(m.ngeom) if m.geom(g).name.startswith(f"{gp}tool_col")}
                           for gp in tool_geom_prefixes(scene)]
        self.shoulders = list(ROT_SHOULDERS)
        self.yaws, self.contacts = [], []
        self.choices = {}
        self.params = dict(p_xfaces=0.0, squeeze=(0.0015, 0.003), squeeze_x=(0.0015, 0.003), omega=(70.0, 120.0),
                           omega_x=(70.0, 120.0))

    def pose(self, d):
        q = d.qpos[self.qadr:self.qadr + 7]
        w, x, y, z = q[3:]
        return np.array([q[0], q[1], math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))])

    def plan(self, d, t, first: bool):
        if not first:
            return None
        rng = self.rng
        cx, cy, yaw = self.pose(d)
        ext = object_extents(self.obj["parts"])
        half = (ext[:, 1] - ext[:, 0]) / 2
        mid = (ext[:, 1] + ext[:, 0]) / 2
        # which pair of faces: the object's y faces (across its narrow width), or -- when
        # enabled -- its x faces for a box-like object short enough to span with the pads
        axis = 1
        P = self.params
        if self.obj["kind"] != "capsule" and half[0] <= 0.065 and rng.uniform() < P["p_xfaces"]:
            axis = 0
        other = 1 - axis
        a_obj = yaw + (math.pi / 2 if axis == 1 else 0.0)  # world angle of the squeeze axis
        n = _dir(a_obj)
        if n[0] < 0:  # the hand on the -x side takes the -n face (the hands do not cross)
            n = -n
        e = float(half[axis])
        # where along the faces: the pads (50 mm wide) anywhere that keeps them on the object
        slack = max(float(half[other]) - 0.02, 0.0)
        g_off = np.zeros(2)
        g_off[axis] = mid[axis]
        g_off[other] = mid[other] + rng.uniform(-0.6, 0.6) * slack
        c, s_ = math.cos(yaw), math.sin(yaw)
        centre = np.array([cx, cy]) + np.array([c * g_off[0] - s_ * g_off[1], s_ * g_off[0] + c * g_off[1]])
        bottom = rng.uniform(0.004, 0.012)  # finger block bottom above the table
        z = _FINGER_BOTTOM + bottom
        squeeze = rng.uniform(*P["squeeze" if axis == 1 else "squeeze_x"])
        turn = math.radians(rng.uniform(30.0, 60.0))
        omega = math.radians(rng.uniform(*P["omega" if axis == 1 else "omega_x"]))
        jit = lambda: float(rng.uniform(0.85, 1.15))
        t_desc, t_close, t_hold, t_open, t_lift = 0.25 * jit(), 0.2 * jit(), 0.1, 0.15, 0.15
        left = self.t_end - t - 0.02
        t_turn = min(turn / omega, left - (t_desc + t_close + t_hold + t_open + t_lift))
        if t_turn < turn / math.radians(200.0):
            raise RuntimeError("rotation demonstrator: the turn cannot fit inside the clip")
        open_d, grip_d = e + 0.025, e - squeeze
        up = 0.06

        def poses(theta, dist, zz):
            nn = _dir(math.atan2(n[1], n[0]) + theta)
            h = math.atan2(nn[1], nn[0])
            return [(np.array([*(centre - nn * (dist + _PAD)), zz]), h),
                    (np.array([*(centre + nn * (dist + _PAD)), zz]), h)]

        segs = [
            _Seg(t_desc, lambda s, d=None: poses(0.0, open_d, z + up * (1 - s))),
            _Seg(t_close, lambda s, d=None: poses(0.0, open_d + (grip_d - open_d) * s, z)),
            _Seg(t_turn, lambda s, d=None: poses(turn * s, grip_d, z)),
            _Seg(t_hold, lambda s, d=None: poses(turn, grip_d, z)),  # let the object come to rest
            _Seg(t_open, lambda s, d=None: poses(turn, grip_d + (open_d - grip_d) * s, z)),
            _Seg(t_lift, lambda s, d=None: poses(turn, open_d, z + up * s)),
        ]
        self.choices = dict(faces="y" if axis == 1 else "x", grasp_offset_m=round(float(g_off[other] - mid[other]), 4),
                            pad_bottom_m=round(float(bottom), 4), squeeze_m=round(float(squeeze), 4),
                            turn_deg=round(math.degrees(turn), 1), turn_s=round(t_turn, 3))
        return segs, poses(0.0, open_d, z + up)

    def _touch(self, d, k):
        for i in range(d.ncon):
            c = d.contact[i]
            g0, g1 = int(c.geom[0]), int(c.geom[1])
            if c.dist <= 1e-3 and ((g0 in self.tool_geoms[k] and g1 in self.obj_geoms)
                                   or (g1 in self.tool_geoms[k] and g0 in self.obj_geoms)):
                return True
        return False

    def observe(self, d, i):
        self.yaws.append(float(self.pose(d)[2]))
        self.contacts.append((self._touch(d, 0), self._touch(d, 1)))

    def result(self, d, rig):
        from dreamitate_jax.sim.tasks import rotation as ro

        # the task metric on the recorded frames: yaw at frame 0, after every frame and at rest;
        # contacts after every frame and at rest
        yaws = np.array(self.yaws[:] + [float(self.pose(d)[2])])
        con = np.array(self.contacts[1:] + [(self._touch(d, 0), self._touch(d, 1))])
        met = ro.metric(yaws, con[:, 0], con[:, 1])
        return bool(met["success"]), dict(turn_deg=float(met["turn_deg"]), kept_contact=bool(met["kept_contact"]),
                                          choices=self.choices), (self.meta["object"],)


# ---------------------------------------------------------------- scooping

_SCOOP_SHOULDER = np.array([0.05, 0.55, 0.5])


def _key_seg(k0, k1, dur):
    """Segment between scoop keyframes ``(tip (3,), heading, pitch)`` (tip and pitch blended)."""
    from dreamitate_jax.sim.tasks.scooping import scoop_pose

    p0, p1 = np.asarray(k0[0], float), np.asarray(k1[0], float)
    return _Seg(dur, lambda s, d=None: scoop_pose(p0 + s * (p1 - p0), k0[1], k0[2] + s * (k1[2] - k0[2])))


class _ScoopDemo:
    """One hand scoops beans from the full bowl and tips them into the empty one
    (:func:`dreamitate_jax.sim.tasks.scooping.plan_scoop`'s keyframes): lower the blade, tilted
    down, just inside the full bowl's wall, drag it through the pile, tilt it back and raise it,
    carry it over the empty bowl in one smooth curve (round or over the distractors), turn the
    wrist to tip the beans out.  Choices per episode: the drag heading (entry side; within 50 deg of the
    direction to the empty bowl, and within the headings the robot's arm reaches,
    ``scooping.HEADING_RANGE``, so that the demonstration is executable), the dig angle
    (50-65 deg, easing to a quarter of it along the drag), the carry route (straight / left /
    right, by clearance and length), which way the wrist turns to pour (110-140 deg either way),
    the speed (+-10 %)."""

    def __init__(self, m, scene, rng, t_end):
        self.m, self.meta, self.rng, self.t_end = m, scene.meta, rng, t_end
        self.qadr = [m.jnt_qposadr[m.joint(f"particle{i}_free").id] for i in range(int(self.meta["n_particles"]))]
        self.shoulders = [_SCOOP_SHOULDER]
        self.choices = {}
        self.params = dict(dig_pitch=(50.0, 65.0), carry_pitch=-20.0, pour_roll=(110.0, 140.0), spread_deg=50.0)

    def particles(self, d):
        return np.array([d.qpos[a:a + 3] for a in self.qadr])

    def plan(self, d, t, first: bool):
        from dreamitate_jax.sim.tasks import scooping as so

        if not first:
            return None
        rng, P = self.rng, self.params
        full, empty = np.asarray(self.meta["full"], float), np.asarray(self.meta["empty"], float)
        to_empty = math.atan2(*(empty - full)[::-1])
        lo, hi = so.heading_window(to_empty, math.radians(P["spread_deg"]))
        heading = rng.uniform(lo, hi)
        p_dig = math.radians(rng.uniform(*P["dig_pitch"]))
        side = 1.0 if rng.uniform() < 0.5 else -1.0  # which way the wrist turns to tip the cup
        roll = side * math.radians(rng.uniform(*P["pour_roll"]))
        plan = so.plan_scoop(self.meta, heading, p_dig, math.radians(P["carry_pitch"]), roll, rng=rng)
        k = plan["keys"]
        curve = so.bezier_path(plan["carry"])
        T_over = so.scoop_pose(*k["over"])
        p_c = k["tilt"][2]
        v = rng.uniform(0.9, 1.1)
        # lower, drag, tilt, carry, pour (s); squeezed to the motion budget if needed
        durs = np.array([0.22, 0.42, 0.28, 0.8, 0.3]) * v
        left = self.t_end - t - 0.05
        if durs.sum() > left:
            durs *= left / durs.sum()
        segs = [_key_seg(k["above"], k["start"], float(durs[0])), _key_seg(k["start"], k["end"], float(durs[1])),
                _key_seg(k["end"], k["tilt"], float(durs[2])),
                _Seg(float(durs[3]), lambda s, d=None: so.scoop_pose(curve(s), heading, p_c)),
                _Seg(float(durs[4]), lambda s, d=None: so.roll_blend(T_over, k["pour"], s))]
        self.choices = dict(heading_deg=round(math.degrees(heading), 1),
                            heading_from_empty_deg=round(math.degrees(_wrap(heading - to_empty)), 1),
                            dig_pitch_deg=round(math.degrees(p_dig), 1), route=plan["route"],
                            pour_roll_deg=round(math.degrees(roll), 1),
                            carry_height_m=round(plan["z_carry"], 3))
        return segs, so.scoop_pose(*k["above"])

    def result(self, d, rig):
        from dreamitate_jax.sim.tasks import scooping as so

        p = self.particles(d)
        met = so.metric(p, self.meta)
        return bool(met["success"]), dict(n_transferred=float(met["n_transferred"]), choices=self.choices), \
            tuple(f"particle{i}" for i in range(len(self.qadr)))


_DEMOS = {"push_shape": _PushShapeDemo, "sweeping": _SweepDemo, "rotation": _RotationDemo, "scooping": _ScoopDemo}


# ---------------------------------------------------------------- runner


def _make_scene(task: str, seed: int, split: str, rig: StereoRig | None):
    from dreamitate_jax.sim.tasks import TASKS

    if task not in TASKS:
        raise ValueError(f"task: unknown task {task!r}; expected one of {sorted(TASKS)}")
    if task not in DEMO_TASKS:
        raise ValueError(f"task: no demonstrator for {task!r} yet (available: {', '.join(DEMO_TASKS)})")
    return TASKS[task].make_scene(scene_key(seed), split, rig=rig)


def _pose_T(entry) -> np.ndarray:
    """A plan pose -- ``(pos (3,), yaw)`` of a tool pointing down, or a ``(4, 4)`` matrix -- as
    a (4, 4) world pose."""
    if isinstance(entry, np.ndarray) and entry.shape == (4, 4):
        return entry
    T = np.eye(4)
    T[:3, :3] = _tool_R(entry[1])
    T[:3, 3] = entry[0]
    return T


def demo_model(task: str, scene: scenes.Scene, hand: bool = True) -> mujoco.MjModel:
    """The demonstrator's world for ``scene``: its MJCF (and physics options) with the
    free-floating tool (and the hand), and a converged solver."""
    m = mujoco.MjModel.from_xml_string(demo_scene_xml(scene, hand=hand))
    # the tasks' options are tuned for MJX speed (4-20 Newton iterations); a kinematic tool pushing
    # light objects needs a converged solver, and C MuJoCo affords it
    m.opt.iterations, m.opt.ls_iterations = 50, 20
    return m


def run_demonstration(task: str, seed: int, split: str = "train", rig: StereoRig | None = None,
                      cfg: DemoConfig = DemoConfig(),
                      on_frame: Callable[[mujoco.MjModel, mujoco.MjData, int], None] | None = None,
                      model_hook: Callable[[mujoco.MjModel], None] | None = None,
                      scene: scenes.Scene | None = None) -> DemoResult:
    """Simulate one human-like demonstration of ``task`` on the scene of ``seed`` / ``split``
    (or on ``scene``, built by the caller -- e.g. with its target moved --, with ``seed`` still
    seeding the demonstrator's own noise).

    ``rig``: the cameras (default paper rig; pass ``StereoRig.paper_default().crop_resize(w, h)``
    for small videos). ``model_hook(model)`` is called once on the compiled model (the
    collector creates its renderer there); ``on_frame(model, data, i)`` at every frame.

    ``DemoResult.T_world_tool`` is ``(T, 4, 4)`` for one tool and ``(T, K, 4, 4)`` for K tools
    (rotation: K = 2, left then right, the order of ``scene.arms``)."""
    task = task.replace("-", "_")
    spec = task_spec(task)
    if scene is None:
        scene = _make_scene(task, seed, split, rig)
    elif scene.task != task:
        raise ValueError(f"run_demonstration: a {scene.task} scene given for task {task}")
    rig = scene.rig
    m = demo_model(task, scene, hand=cfg.hand)
    if model_hook is not None:
        model_hook(m)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    rng = np.random.default_rng([int(seed), 0x5EED])
    fps = float(cfg.fps)
    n_steps = int(cfg.steps)
    if n_steps < 1 or (n_steps > 1 and task != "push_shape"):
        raise ValueError(f"DemoConfig.steps: expected 1 (or >= 1 for push_shape), got {cfg.steps} for {task}")
    window = spec.clip_duration_s  # one demonstration step
    duration = cfg.duration_s if cfg.duration_s is not None else window * n_steps
    n_frames = int(round(duration * fps))
    t_end = cfg.motion_s if cfg.motion_s is not None else spec.covered_s - 0.1
    demo = _DEMOS[task](m, scene, rng, t_end)
    if n_steps > 1:
        demo.n_steps = n_steps
    if task == "push_shape":
        demo.lookahead = int(cfg.push_lookahead)
    n_tools = len(scene.arms)
    tremors = [_Tremor(rng, cfg.tremor_mm, cfg.tremor_deg) for _ in range(n_tools)]
    tool_mocap = [m.body_mocapid[m.body(b).id] for b in tool_body_names(scene)]
    hand_mocap = [m.body_mocapid[m.body(b).id] for b in hand_body_names(scene)] if cfg.hand else []
    shoulders = getattr(demo, "shoulders", [hand_mod.SHOULDER] * n_tools)
    parks = [PARK_POS + np.array([0.4 * k, 0.0, 0.0]) for k in range(n_tools)]
    t_appear = 1.0 / fps

    queue: list = []
    seg_t0 = t_appear
    cur_pose = None  # the plan's pose(s) (without tremor): one entry, or a list of one per tool
    finished = False
    first = True
    step = 0

    frozen = False  # after the recording: the hand holds still while the scene settles

    def pose_at(t):
        nonlocal queue, seg_t0, cur_pose, finished, first, step
        if frozen:
            return cur_pose
        k = min(int((t + 1e-9) // window), n_steps - 1) if n_steps > 1 else 0
        if k != step:  # a new demonstration step: the tool is withdrawn and comes back
            step, queue, finished, first, cur_pose = k, [], False, True, None
            demo.begin_step(k, k * window + t_end)
        if t - k * window < t_appear - 1e-9:
            return None
        while True:
            if not queue and not finished:
                r = demo.plan(d, t, first)
                if r is None:
                    finished = True
                else:
                    segs, start = r
                    if first:
                        cur_pose = start
                    elif isinstance(start, tuple) and np.linalg.norm(np.asarray(start[0]) - cur_pose[0]) > 1e-6:
                        dist = float(np.linalg.norm(np.asarray(start[0]) - cur_pose[0]))
                        segs = [_Seg(0.1 + dist / 0.45, _line(cur_pose[0], cur_pose[1], start[0], start[1]))] + segs
                    first = False
                    total = sum(sg.dur for sg in segs)
                    t_stop = step * window + t_end  # this step's motion budget
                    if t + total > t_stop and t_stop > t:  # squeeze the plan into the motion budget
                        k = max((t_stop - t) / total, 0.7)
                        segs = [dataclasses.replace(sg, dur=sg.dur * k) for sg in segs]
                    queue = list(segs)
                    seg_t0 = t
            if not queue:
                return cur_pose
            seg = queue[0]
            tau = (t - seg_t0) / seg.dur
            if tau >= 1.0:
                cur_pose = seg.fn(1.0, None)
                seg_t0 += seg.dur
                queue.pop(0)
                continue
            s = tau if seg.raw else float(min_jerk(tau))
            cur_pose = seg.fn(s, d)
            return cur_pose

    def set_mocap(t):
        pz = pose_at(t)
        q = np.zeros(4)
        if pz is None:
            for k in range(n_tools):
                d.mocap_pos[tool_mocap[k]] = parks[k]
                d.mocap_quat[tool_mocap[k]] = [1, 0, 0, 0]
                if hand_mocap:
                    d.mocap_pos[hand_mocap[k]] = parks[k] + [0.2, 0, 0]
            return None
        entries = pz if isinstance(pz, list) else [pz]
        out = []
        for k, e in enumerate(entries):
            dp, dyaw = tremors[k](t)
            T = _pose_T(e).copy()
            c, s_ = math.cos(dyaw), math.sin(dyaw)
            T[:3, :3] = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]]) @ T[:3, :3]
            T[:3, 3] = T[:3, 3] + dp
            mujoco.mju_mat2Quat(q, T[:3, :3].reshape(-1))
            d.mocap_pos[tool_mocap[k]] = T[:3, 3]
            d.mocap_quat[tool_mocap[k]] = q
            if hand_mocap:
                H = hand_mod.hand_pose(T, shoulders[k])
                mujoco.mju_mat2Quat(q, H[:3, :3].reshape(-1))
                d.mocap_pos[hand_mocap[k]] = H[:3, 3]
                d.mocap_quat[hand_mocap[k]] = q
            out.append(T)
        return out

    dt = m.opt.timestep
    poses = np.zeros((n_frames, n_tools, 4, 4))
    observe = getattr(demo, "observe", None)
    for i in range(n_frames):
        t_frame = i / fps
        if n_steps > 1 and i > 0 and abs(t_frame / window - round(t_frame / window)) < 1e-9 \
                and demo.done(d, rig):  # a step boundary with the task visibly done: stop
            poses = poses[:i]
            break
        while d.time < t_frame - 1e-9:
            set_mocap(d.time + dt)
            mujoco.mj_step(m, d)
        Ts = set_mocap(d.time)
        mujoco.mj_forward(m, d)
        for k in range(n_tools):
            if Ts is None:
                poses[i, k] = np.eye(4)
                poses[i, k, :3, 3] = parks[k]
            else:
                poses[i, k] = Ts[k]
        if observe is not None:
            observe(d, i)
        if on_frame is not None:
            on_frame(m, d, i)
    # let the scene come to rest (tool held still) before scoring, so a still-moving object
    # is not scored where it happens to be at the last frame
    t_stop = d.time + 0.5
    queue.clear()
    finished = True
    frozen = True
    while d.time < t_stop:
        set_mocap(d.time + dt)
        mujoco.mj_step(m, d)
    success, metrics, objects = demo.result(d, rig)
    if n_tools == 1:
        poses = poses[:, 0]
    return DemoResult(poses, bool(success), metrics, objects, len(poses), fps, scene)
