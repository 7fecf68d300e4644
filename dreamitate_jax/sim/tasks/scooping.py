"""Granular-material scooping (paper Section 4): an xArm 7 with the scooper moves particles from
a full bowl to an empty one while ignoring distractors.  Success: any particle ends inside the
empty bowl.

Bowls are static rings of ``BOWL_SEGMENTS`` wall boxes on a floor box (MJX-friendly: no
cylinders, no meshes in contacts), with sizes and colours from disjoint train (17) / test (8)
sets; particles ("beans") are ``N_PARTICLES`` spheres of r 7 mm in 8 train / 4 test colours;
distractors: 1 per training scene, 5 per test scene (static primitives, disjoint sets).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from dreamitate_jax.camera import StereoRig
from dreamitate_jax.sim import scenes
from dreamitate_jax.sim.tasks.sweeping import TEST_DISTRACTORS, TRAIN_DISTRACTORS, _distractor_xml, _sample_points

__all__ = ["N_PARTICLES", "PARTICLE_R", "BOWL_SEGMENTS", "TRAIN_BOWLS", "TEST_BOWLS", "TRAIN_COLOURS",
           "TEST_COLOURS", "XARM_BASE", "make_scene", "in_bowl", "metric", "expert_trajectory"]

N_PARTICLES = 20
PARTICLE_R = 0.007
BOWL_SEGMENTS = 10
WALL = 0.006  # wall thickness
XARM_BASE = scenes.yaw_pose(0.0, 0.42, 0.0, -math.pi / 2)


def _bowl_set(n, r_lo, r_hi, h_lo, h_hi, hue0, seed):
    g = np.random.default_rng(seed)
    out = []
    for i in range(n):
        hue = (hue0 + i / n) % 1.0
        rgb = np.clip(np.abs(((hue * 6 + np.array([0, 4, 2])) % 6) - 3) - 1, 0, 1) * 0.7 + 0.2
        out.append((float(g.uniform(r_lo, r_hi)), float(g.uniform(h_lo, h_hi)), tuple(float(c) for c in rgb)))
    return tuple(out)


# (inner radius, wall height, colour); the test bowls are larger/shallower with other hues
TRAIN_BOWLS = _bowl_set(17, 0.06, 0.07, 0.028, 0.035, 0.0, 17)
TEST_BOWLS = _bowl_set(8, 0.07, 0.075, 0.025, 0.03, 0.5 / 17, 8)
TRAIN_COLOURS = [(0.55, 0.3, 0.1), (0.9, 0.85, 0.6), (0.2, 0.6, 0.2), (0.8, 0.1, 0.1), (0.95, 0.6, 0.1),
                 (0.3, 0.2, 0.15), (0.95, 0.95, 0.9), (0.6, 0.5, 0.2)]
TEST_COLOURS = [(0.1, 0.1, 0.6), (0.9, 0.3, 0.6), (0.4, 0.9, 0.9), (0.6, 0.2, 0.8)]


def _bowl_xml(name, x, y, r, h, rgba):
    col = " ".join(f"{v:.3f}" for v in rgba)
    rows = [f'<body name="{name}" pos="{x:.5f} {y:.5f} 0">',
            f'<geom name="{name}_floor" type="box" pos="0 0 0.003" size="{r + WALL:.4f} {r + WALL:.4f} 0.003" rgba="{col}"/>']
    seg = 2 * (r + WALL / 2) * math.tan(math.pi / BOWL_SEGMENTS) + WALL
    for k in range(BOWL_SEGMENTS):
        a = 2 * math.pi * k / BOWL_SEGMENTS
        cx, cy = (r + WALL / 2) * math.cos(a), (r + WALL / 2) * math.sin(a)
        rows.append(f'<geom name="{name}_wall{k}" type="box" pos="{cx:.5f} {cy:.5f} {h / 2 + 0.006:.5f}" '
                    f'quat="{math.cos(a / 2):.6f} 0 0 {math.sin(a / 2):.6f}" size="{WALL / 2:.4f} {seg / 2:.4f} {h / 2:.4f}" rgba="{col}"/>')
    rows.append("</body>")
    return "\n".join(rows)


def make_scene(key, split: str = "train", rig: StereoRig | None = None) -> scenes.Scene:
    if split not in ("train", "test"):
        raise ValueError(f"split: expected 'train' or 'test', got {split!r}")
    rng = scenes.rng_from_key(key)
    bowls = TRAIN_BOWLS if split == "train" else TEST_BOWLS
    cols = TRAIN_COLOURS if split == "train" else TEST_COLOURS
    dset = TRAIN_DISTRACTORS if split == "train" else TEST_DISTRACTORS
    n_dis = 1 if split == "train" else 5
    bi = rng.choice(len(bowls), 2, replace=False)
    (r_full, h_full, c_full), (r_empty, h_empty, c_empty) = bowls[bi[0]], bowls[bi[1]]
    lo, hi = np.array([-0.2, -0.12]), np.array([0.2, 0.1])
    full, empty = _sample_points(rng, 2, lo, hi, 0.22)
    # distractors away from both bowls
    pts, dpos = [full, empty], []
    for _ in range(4000):
        if len(dpos) == n_dis:
            break
        p = rng.uniform(lo * 1.4, hi * 1.4)
        if all(np.linalg.norm(p - q) > 0.13 for q in pts[:2]) and all(np.linalg.norm(p - q) > 0.07 for q in dpos):
            dpos.append(p)
    if len(dpos) < n_dis:
        raise RuntimeError("scooping scene: could not place the distractors")
    rows = [_bowl_xml("bowl_full", full[0], full[1], r_full, h_full, c_full + (1.0,)),
            _bowl_xml("bowl_empty", empty[0], empty[1], r_empty, h_empty, c_empty + (1.0,))]
    pc = cols[int(rng.integers(len(cols)))]
    # particles: a loose pile (two layers) in the full bowl
    k = 0
    ring = []
    for layer in range(2):
        for rr, n in ((0.0, 1), (0.018, 6), (0.036, 12)):
            for j in range(n):
                a = 2 * math.pi * j / n + layer * 0.3
                ring.append((rr * math.cos(a), rr * math.sin(a), 0.006 + PARTICLE_R + 0.001 + layer * (2 * PARTICLE_R + 0.002)))
    for k in range(N_PARTICLES):
        dx, dy, z = ring[k]
        rows.append(f'<body name="particle{k}" pos="{full[0] + dx:.5f} {full[1] + dy:.5f} {z:.5f}">'
                    f'<freejoint name="particle{k}_free"/><geom name="particle{k}" type="sphere" size="{PARTICLE_R}" '
                    f'mass="0.0015" rgba="{pc[0]:.3f} {pc[1]:.3f} {pc[2]:.3f} 1" friction="0.8 0.01 0.005" condim="6"/></body>')
    for i, p in enumerate(dpos):
        kind, size = dset[int(rng.integers(len(dset)))]
        rows.append(_distractor_xml(i, kind, size, p[0], p[1], rng.uniform(-math.pi, math.pi),
                                    tuple(rng.uniform(0.2, 0.95, 3)) + (1.0,)))
    mount = scenes.ArmMount("xarm7", "scooper", "", XARM_BASE)
    rig = StereoRig.paper_default() if rig is None else rig
    xml = scenes.build_scene_xml("scooping", [mount], "\n".join(rows), rig, light_xml=scenes.random_light(rng))
    meta = dict(full=np.asarray(full), empty=np.asarray(empty), r_full=r_full, h_full=h_full,
                r_empty=r_empty, h_empty=h_empty, n_particles=N_PARTICLES, n_distractors=n_dis)
    return scenes.Scene(xml, "scooping", split, (mount,), meta, rig)


def in_bowl(p_xyz, centre_xy, r_inner, h):
    """Particles ``(..., P, 3)`` inside a bowl (inner cylinder, up to its rim + one radius)."""
    d = jnp.linalg.norm(p_xyz[..., :2] - jnp.asarray(centre_xy)[..., None, :], axis=-1)
    return (d < r_inner) & (p_xyz[..., 2] < h + 0.006 + PARTICLE_R)


def metric(p_xyz, meta: dict):
    """dict(success, n_transferred): any particle ``(..., P, 3)`` inside the empty bowl."""
    inside = in_bowl(p_xyz, meta["empty"], meta["r_empty"], meta["h_empty"])
    n = jnp.sum(inside, -1)
    return dict(success=n > 0, n_transferred=n)


def _tool_R(u, pitch, roll=0.0):
    """Tool rotation: tool z along the horizontal direction u tilted down by ``pitch``; tool x
    (the scoop's opening) up-ish; then rolled by ``roll`` about tool z."""
    u3 = np.array([u[0], u[1], 0.0])
    z = math.cos(pitch) * u3 + np.array([0, 0, -math.sin(pitch)])
    x = np.cross(z, np.cross(np.array([0, 0, 1.0]), z))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], 1)
    c, s = math.cos(roll), math.sin(roll)
    return R @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _flange_for_tip(tip, R, tip_local=np.array([-0.02, 0.0, 0.2])):
    return tip - R @ tip_local


def expert_trajectory(meta: dict, hz: float = 6.0) -> np.ndarray:
    """Scripted scoop: from above the full bowl's near side, lower the blade (tilted 20 deg) to
    the bowl floor, drag it across the pile, tip it back and lift, carry it over the empty bowl,
    roll it over to pour."""
    full, empty = np.asarray(meta["full"]), np.asarray(meta["empty"])
    r = meta["r_full"]
    # drag direction: from the side facing the robot base (+y) through the pile
    u = np.array([0.0, -1.0])
    pitch = math.radians(20)
    R_dig = _tool_R(u, pitch)
    # the shaft must clear the near wall: start the blade ~5 cm inside it
    s0 = max(r - 0.055, 0.0)
    z_tip = 0.0095  # blade centre plane at the far edge; its lower face ~7 mm: below bean centres
    start_tip = np.array([full[0] - u[0] * s0, full[1] - u[1] * s0, z_tip])
    end_tip = np.array([full[0] + u[0] * (r - 0.015), full[1] + u[1] * (r - 0.015), z_tip])
    above = start_tip + np.array([0, 0, 0.12])
    R_carry = _tool_R(u, math.radians(-15))
    lift_tip = end_tip + np.array([0, 0, 0.15])
    over_empty = np.array([empty[0], empty[1], 0.16])
    R_pour = _tool_R(u, math.radians(-15), roll=math.radians(150))
    keys = [  # (tip position, rotation, seconds to get there)
        (above, R_dig, 1.0), (start_tip, R_dig, 1.0), (end_tip, R_dig, 1.6), (end_tip + [0, 0, 0.04], R_carry, 1.2),
        (lift_tip, R_carry, 1.0), (over_empty, R_carry, 1.5), (over_empty, R_pour, 1.2), (over_empty, R_pour, 0.8),
    ]
    from scipy.spatial.transform import Rotation, Slerp

    out = []
    prev_p, prev_R = keys[0][0], keys[0][1]
    for p, R, sec in keys:
        n = max(int(round(sec * hz)), 1)
        sl = Slerp([0, 1], Rotation.from_matrix(np.stack([prev_R, R])))
        for k in range(n):
            a = (k + 1) / n
            Ra = sl(a).as_matrix()
            tip = prev_p + a * (np.asarray(p) - prev_p)
            T = np.eye(4)
            T[:3, :3] = Ra
            T[:3, 3] = _flange_for_tip(tip, Ra)
            out.append(T)
        prev_p, prev_R = np.asarray(p, float), R
    return np.stack(out)
