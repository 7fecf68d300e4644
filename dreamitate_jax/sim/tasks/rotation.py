"""Object rotation (paper Section 4): two xArm 7s with the gripper tools pinch one object and turn
it counter-clockwise about the vertical.  Success: both tools make and keep contact with the
object throughout the rotation, and it turns >= 25 deg CCW.

Objects: 41 generated objects -- boxes, lying capsules ("cylinders" without the MJX-unsupported
cylinder-box pair), and two-part composites (L / T shapes) -- of varied sizes and colours; the
first 31 are the training set, the last 10 the held-out test set (disjoint by construction:
different generator streams; the test checks no two objects coincide).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from dreamitate_jax.camera import StereoRig
from dreamitate_jax.sim import scenes

__all__ = ["OBJECTS", "TRAIN_OBJECTS", "TEST_OBJECTS", "LEFT_BASE", "RIGHT_BASE", "make_scene", "metric",
           "expert_trajectory", "MIN_TURN_DEG"]

MIN_TURN_DEG = 25.0
LEFT_BASE = scenes.yaw_pose(-0.42, 0.3, 0.0, -math.pi / 4)
RIGHT_BASE = scenes.yaw_pose(0.42, 0.3, 0.0, -3 * math.pi / 4)


def _make_objects():
    out = []
    for split, seed, n in (("train", 31, 31), ("test", 10, 10)):
        g = np.random.default_rng(1000 + seed)
        for i in range(n):
            kind = ("box", "capsule", "composite")[i % 3]
            rgba = tuple(float(c) for c in g.uniform(0.15, 0.95, 3)) + (1.0,)
            if kind == "box":
                L, W, H = g.uniform(0.05, 0.07), g.uniform(0.025, 0.04), g.uniform(0.025, 0.04)
                parts = [("box", (0.0, 0.0, H), (L, W, H))]
                half_y, height = W, 2 * H
            elif kind == "capsule":
                r, hl = g.uniform(0.022, 0.035), g.uniform(0.03, 0.06)
                parts = [("capsule", (0.0, 0.0, r), (r, hl))]
                half_y, height = r, 2 * r
            else:
                L, W, H = g.uniform(0.05, 0.07), g.uniform(0.025, 0.035), g.uniform(0.025, 0.035)
                w2 = g.uniform(0.015, 0.025)
                off = g.uniform(-0.6, 0.6) * L
                # a bar and a stub sticking out along +x/-x at an offset (T or L look)
                parts = [("box", (0.0, 0.0, H), (L, W, H)), ("box", (off, 0.0, H * 0.6), (w2, W, H * 0.6))]
                half_y, height = W, 2 * H
            out.append(dict(name=f"{split}_{kind}_{i}", split=split, kind=kind, parts=parts, rgba=rgba,
                            half_y=float(half_y), height=float(height)))
    return out


OBJECTS = _make_objects()
TRAIN_OBJECTS = [o for o in OBJECTS if o["split"] == "train"]
TEST_OBJECTS = [o for o in OBJECTS if o["split"] == "test"]


def _object_xml(obj, x, y, yaw):
    q = scenes.quat_yaw(yaw)
    col = " ".join(f"{v:.3f}" for v in obj["rgba"])
    rows = [f'<body name="object" pos="{x:.5f} {y:.5f} 0.0005" quat="{q[0]:.6f} 0 0 {q[3]:.6f}">',
            '<freejoint name="object_free"/>']
    for k, (kind, pos, size) in enumerate(obj["parts"]):
        p = " ".join(f"{v:.5f}" for v in pos)
        if kind == "box":
            s = " ".join(f"{v:.5f}" for v in size)
            rows.append(f'<geom name="object{k}" type="box" pos="{p}" size="{s}" rgba="{col}" density="300" friction="0.8 0.005 0.0001"/>')
        else:  # capsule lying along x
            r, hl = size
            rows.append(f'<geom name="object{k}" type="capsule" pos="{p}" size="{r:.5f} {hl:.5f}" quat="0.707107 0 0.707107 0" '
                        f'rgba="{col}" density="300" friction="0.8 0.005 0.0001"/>')
    rows.append("</body>")
    return "\n".join(rows)


def make_scene(key, split: str = "train", rig: StereoRig | None = None, object_index: int | None = None) -> scenes.Scene:
    if split not in ("train", "test"):
        raise ValueError(f"split: expected 'train' or 'test', got {split!r}")
    rng = scenes.rng_from_key(key)
    pool = TRAIN_OBJECTS if split == "train" else TEST_OBJECTS
    obj = pool[int(rng.integers(len(pool))) if object_index is None else object_index]
    x, y = rng.uniform(-0.06, 0.06), rng.uniform(-0.06, 0.04)
    yaw = rng.uniform(-math.pi / 6, math.pi / 6)  # grasp axis (object y) roughly left-right... see expert
    yaw += math.pi / 2  # object y along world x: the two arms stand left and right
    mounts = [scenes.ArmMount("xarm7", "gripper_left", "left_", LEFT_BASE),
              scenes.ArmMount("xarm7", "gripper_right", "right_", RIGHT_BASE)]
    rig = StereoRig.paper_default() if rig is None else rig
    xml = scenes.build_scene_xml("rotation", mounts, _object_xml(obj, x, y, yaw), rig, light_xml=scenes.random_light(rng))
    meta = dict(object=obj["name"], half_y=obj["half_y"], height=obj["height"], start=np.array([x, y, yaw]))
    return scenes.Scene(xml, "rotation", split, tuple(mounts), meta, rig)


def metric(yaw_wp, contact_left, contact_right, still_deg: float = 0.5):
    """dict(success, turn_deg, kept_contact).

    yaw_wp (..., T + 1): object yaw at the start and after each waypoint segment;
    contact_left / contact_right (..., T): tool-object contact after each segment.  The
    rotation spans the segments in which the object turns by more than ``still_deg``, first
    ``a`` to last ``b``; contact is "kept throughout" when both tools touch the object at every
    state inside that span -- the ends of segments ``a .. b - 1`` (a single moving segment:
    its start). The end of the last moving segment is not required: letting go is part of the
    task, and at a coarse sampling rate (the clip's 5-6 fps) the segment in which the pads
    open also holds the object's last degree of turn."""
    dy = jnp.diff(jnp.unwrap(yaw_wp, axis=-1), axis=-1)
    moving = jnp.abs(jnp.degrees(dy)) > still_deg
    n = moving.shape[-1]
    t = jnp.arange(n)
    a = jnp.argmax(moving, axis=-1)[..., None]
    b = (n - 1 - jnp.argmax(moving[..., ::-1], axis=-1))[..., None]
    required = jnp.any(moving, -1, keepdims=True) & (((t >= a) & (t < b)) | ((a == b) & (t == a - 1)))
    kept = jnp.all(~required | (contact_left & contact_right), axis=-1)
    turn = jnp.degrees(jnp.sum(dy, -1))
    return dict(success=kept & (turn >= MIN_TURN_DEG), turn_deg=turn, kept_contact=kept)


def _tool_pose(p_xy, z, x_dir):
    """Tool pointing down (z = -world z) with tool x along ``x_dir`` (horizontal)."""
    x = np.array([x_dir[0], x_dir[1], 0.0])
    x /= np.linalg.norm(x)
    zc = np.array([0.0, 0.0, -1.0])
    y = np.cross(zc, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, zc], 1)
    T[:3, 3] = [p_xy[0], p_xy[1], z]
    return T


def expert_trajectory(meta: dict, hz: float = 6.0, turn_deg: float = 45.0, squeeze: float = 0.008,
                      squeeze_right: float | None = None):
    """Scripted bimanual rotation ``(2, T, 4, 4)`` (left, right): both grippers come down on
    either side of the object along its y axis, squeeze it between their pads, carry it round
    ``turn_deg`` CCW (negative: clockwise) about its centre, hold one waypoint, let go and lift.  ``squeeze``:
    how far (m) each pad's target lies inside the object's face (the arms' servos give);
    ``squeeze_right``: the right pad's, if different (negative: it stops short of the face)."""
    x, y, yaw = meta["start"]
    c = np.array([x, y])
    n = np.array([-math.sin(yaw), math.cos(yaw)])  # object +-y in the world, pointing to +x:
    if n[0] < 0:  # towards the right arm, so that the arms do not cross
        n = -n
    pad = 0.02  # pad face distance from the tool axis
    z = 0.16 + 0.008  # finger block bottom 8 mm above the table
    hy = meta["half_y"]
    out = []

    def poses(theta, dist, zz):
        cth, sth = math.cos(theta), math.sin(theta)
        nn = np.array([cth * n[0] - sth * n[1], sth * n[0] + cth * n[1]])
        # left arm on the -n side, its pad (+x) facing +n; right on +n, its pad (-x) facing -n
        L = _tool_pose(c - nn * (dist[0] + pad), zz, nn)
        R = _tool_pose(c + nn * (dist[1] + pad), zz, nn)
        return L, R

    def seg(f, sec):
        k = max(int(round(sec * hz)), 1)
        for i in range(k):
            out.append(f((i + 1) / k))

    sq_r = squeeze if squeeze_right is None else squeeze_right
    open_d = np.array([hy + 0.03, max(hy + 0.03, hy - sq_r)])
    grip_d = np.array([hy - squeeze, hy - sq_r])
    seg(lambda a: poses(0.0, open_d, z + 0.1), 1.0)
    seg(lambda a: poses(0.0, open_d, z + 0.1 * (1 - a)), 1.0)
    seg(lambda a: poses(0.0, open_d + (grip_d - open_d) * a, z), 1.0)
    seg(lambda a: poses(math.radians(turn_deg) * a, grip_d, z), 2.5)
    seg(lambda a: poses(math.radians(turn_deg), grip_d, z), 1.0 / hz)  # hold: the object stops before the pads open
    seg(lambda a: poses(math.radians(turn_deg), grip_d + (open_d - grip_d) * a, z), 0.8)
    seg(lambda a: poses(math.radians(turn_deg), open_d, z + 0.1 * a), 0.8)
    L = np.stack([p[0] for p in out])
    R = np.stack([p[1] for p in out])
    return np.stack([L, R])
