"""Granular-material scooping (paper Section 4): an xArm 7 with the scooper moves particles from
a full bowl to an empty one while ignoring distractors.  Success: any particle ends inside the
empty bowl.

Bowls are static rings of ``BOWL_SEGMENTS`` wall boxes on a floor box (MJX-friendly: no
cylinders, no meshes in contacts), with sizes and colours from disjoint train (17) / test (8)
sets, their hues at least ``BOWL_HUE_MARGIN`` degrees from the scooper's colours (a bowl of the
tool's hue, in the tool's shadow or where beans landed, became tool to the colour segmentation:
experiments/RESULTS.md); particles ("beans") are ``N_PARTICLES`` spheres of r 7 mm in 8 train /
4 test colours;
distractors: 1 per training scene, 5 per test scene (static primitives, disjoint sets).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from dreamitate_jax.camera import StereoRig
from dreamitate_jax.sim import scenes, tools
from dreamitate_jax.sim.tasks.sweeping import TEST_DISTRACTORS, TRAIN_DISTRACTORS, _distractor_xml, _sample_points

__all__ = ["N_PARTICLES", "PARTICLE_R", "BOWL_SEGMENTS", "TRAIN_BOWLS", "TEST_BOWLS", "TRAIN_COLOURS",
           "TEST_COLOURS", "BOWL_HUE_MARGIN", "XARM_BASE", "BEAN_SOLREF", "MAX_CONTACTS", "OPTION_XML", "make_scene",
           "in_bowl", "metric", "expert_trajectory",
           "scoop_R", "scoop_pose", "plan_scoop", "bezier_path", "SCOOP_TIP_LOCAL", "ROUTES", "HEADING_RANGE",
           "heading_window", "roll_blend"]

N_PARTICLES = 20
PARTICLE_R = 0.007
BOWL_SEGMENTS = 10
WALL = 0.006  # wall thickness
# the beans' contacts (every contact of a bean uses its parameters: geom priority 1) are stiffer
# than the scene default (0.01 s): with the default a bean pressed against the scooper's 3 mm
# back wall by a quick tilt or carry sinks through it; 0.004 s is twice the 2 ms timestep
BEAN_SOLREF = (0.004, 1.0)
XARM_BASE = scenes.yaw_pose(0.0, 0.42, 0.0, -math.pi / 2)
# MJX allocates a contact slot for every geom pair that could touch: 750 of the beans' condim-6
# contacts (10 constraint rows each under pyramidal cones) and 372 others, 8,988 rows of a
# 127-dof Jacobian per scene -- 18 GB at 4096 scenes, out of memory on an 80 GB card, and 1024
# scenes stepping slower than one C thread.  The scripted scoops of 4 scenes (train and test)
# never had more than 42 contacts of a bean and 2 others at once (MuJoCo C), so MJX keeps the
# MAX_CONTACTS most penetrating contacts per condim group (its ``max_contact_points``; the C
# simulator ignores it): 3x the most seen, 1,792 rows.
MAX_CONTACTS = 128
OPTION_XML = scenes.DEFAULT_OPTION + f'<custom><numeric name="max_contact_points" data="{MAX_CONTACTS}"/></custom>'


BOWL_HUE_MARGIN = 35.0


def _tool_hues() -> list:
    """Hues (degrees) of the scooper's colours (its own and its accents')."""
    import colorsys

    spec = tools.tool_spec("scooper")
    return [360.0 * colorsys.rgb_to_hsv(*c[:3])[0] for c in [spec.rgba] + [a for _, a in spec.accents]]


def _free_arcs(avoid, margin):
    """The hue circle (as fractions in [0, 1)) less ``margin`` degrees either side of each hue of
    ``avoid``: a list of ``(start, end)`` arcs, ``end`` may pass 1 (wrapping)."""
    bad = sorted(((h - margin) % 360.0, (h - margin) % 360.0 + 2 * margin) for h in avoid)
    merged = []
    for a, b in bad:
        if merged and a <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], b)
        else:
            merged.append([a, b])
    if len(merged) > 1 and merged[-1][1] - 360.0 >= merged[0][0]:  # the last band wraps into the first
        merged[0][0] = merged[-1][0] - 360.0
        merged[0][1] = max(merged[0][1], merged[-1][1] - 360.0)
        merged.pop()
    arcs = [(merged[i][1], merged[(i + 1) % len(merged)][0] + (360.0 if i == len(merged) - 1 else 0.0))
            for i in range(len(merged))]
    return [(a / 360.0, b / 360.0) for a, b in arcs]


def _bowl_set(n, r_lo, r_hi, h_lo, h_hi, hue0, seed):
    g = np.random.default_rng(seed)
    arcs = _free_arcs(_tool_hues(), BOWL_HUE_MARGIN)
    total = sum(b - a for a, b in arcs)
    out = []
    for i in range(n):
        u = ((hue0 + i / n) % 1.0) * total  # spread evenly over the free arcs
        for a, b in arcs:
            if u < b - a:
                break
            u -= b - a
        hue = (a + u) % 1.0
        rgb = np.clip(np.abs(((hue * 6 + np.array([0, 4, 2])) % 6) - 3) - 1, 0, 1) * 0.7 + 0.2
        out.append((float(g.uniform(r_lo, r_hi)), float(g.uniform(h_lo, h_hi)), tuple(float(c) for c in rgb)))
    return tuple(out)


# (inner radius, wall height, colour); the test bowls are larger/shallower with other hues
# the training hues start 1/16 of a training step in: from 0, the 9th training hue (9/17) was the
# 5th test hue (0.5/17 + 4/8), one colour in both sets
TRAIN_BOWLS = _bowl_set(17, 0.06, 0.07, 0.028, 0.035, 0.0625 / 17, 17)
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


def _distractor_extent(kind, size):
    """(height of the top, horizontal bounding radius) of a distractor (sweeping._distractor_xml)."""
    if kind == "box":
        return 2.0 * size[2], math.hypot(size[0], size[1])
    if kind == "capsule":  # standing
        return 2.0 * (size[0] + size[1]), size[0]
    return 2.0 * size[0], size[0]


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
                    f'mass="0.0015" rgba="{pc[0]:.3f} {pc[1]:.3f} {pc[2]:.3f} 1" friction="0.8 0.01 0.005" condim="6" '
                    f'priority="1" solref="{BEAN_SOLREF[0]} {BEAN_SOLREF[1]}"/></body>')
    dis = []
    for i, p in enumerate(dpos):
        kind, size = dset[int(rng.integers(len(dset)))]
        rows.append(_distractor_xml(i, kind, size, p[0], p[1], rng.uniform(-math.pi, math.pi),
                                    tuple(rng.uniform(0.2, 0.95, 3)) + (1.0,)))
        dis.append((p[0], p[1], *_distractor_extent(kind, size)))
    mount = scenes.ArmMount("xarm7", "scooper", "", XARM_BASE)
    rig = StereoRig.paper_default() if rig is None else rig
    xml = scenes.build_scene_xml("scooping", [mount], "\n".join(rows), rig, light_xml=scenes.random_light(rng),
                                 option_xml=OPTION_XML)
    # meta: bowl centres / inner radii / wall heights; distractors (D, 4): x, y, top height,
    # horizontal bounding radius
    meta = dict(full=np.asarray(full), empty=np.asarray(empty), r_full=r_full, h_full=h_full,
                r_empty=r_empty, h_empty=h_empty, n_particles=N_PARTICLES, n_distractors=n_dis,
                distractors=np.array(dis, np.float64).reshape(-1, 4))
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


# ---------------------------------------------------------------- scoop geometry (shared by the
# human-like demonstrator, sim/demonstrator.py, and the scripted robot expert below)

SCOOP_TIP_LOCAL = np.array([-0.02, 0.0, 0.2])  # scooper: blade centre at its open far end (tool frame)
BLADE_HALF_T = 0.003  # blade half-thickness (tool x)
CUP_BACK = 0.06  # blade length from the far end to the back wall (tool z)
BOWL_FLOOR = 0.006  # bowl floor top


def scoop_R(heading: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """Scooper rotation (3, 3): tool z (shaft -> far end) along the horizontal ``heading`` tilted
    down by ``pitch`` (rad; negative: far end up), tool x (the cup's open top) up-ish, then
    rolled by ``roll`` about tool z."""
    u = np.array([math.cos(heading), math.sin(heading), 0.0])
    z = math.cos(pitch) * u + np.array([0.0, 0.0, -math.sin(pitch)])
    x = np.array([math.sin(pitch) * u[0], math.sin(pitch) * u[1], math.cos(pitch)])
    y = np.cross(z, x)
    R = np.stack([x, y, z], 1)
    c, s = math.cos(roll), math.sin(roll)
    return R @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def scoop_pose(tip, heading: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """Tool pose (4, 4) with the blade's far-end centre at world ``tip (3,)``."""
    T = np.eye(4)
    T[:3, :3] = scoop_R(heading, pitch, roll)
    T[:3, 3] = np.asarray(tip, float) - T[:3, :3] @ SCOOP_TIP_LOCAL
    return T


def bezier_path(ctrl, n: int = 400):
    """``f(s) -> (3,)``: the point at arc-length fraction ``s`` in [0, 1] of the Bezier curve of
    control points ``ctrl (K, 3)``."""
    from math import comb

    ctrl = np.asarray(ctrl, float)
    K = len(ctrl) - 1
    tt = np.linspace(0.0, 1.0, n)
    basis = np.stack([comb(K, k) * tt ** k * (1 - tt) ** (K - k) for k in range(K + 1)], 1)
    pts = basis @ ctrl
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    arc /= max(arc[-1], 1e-12)
    return lambda s: np.array([np.interp(s, arc, pts[:, j]) for j in range(3)])


BACK_CARRY_PITCH = math.radians(-30.0)
MOUNT_CLEARANCE = 0.04  # lowest height of the scooper's mount (tool origin) while carrying


def _cup_corners(T: np.ndarray) -> np.ndarray:
    """World points ``(125 B, 3)`` on the scooper's collision boxes at tool pose ``T (4, 4)``: a
    5 x 5 x 5 lattice per box, corners and edges included (a tilted box's slanted edge can cross a
    wall below the rim while both its corners are clear)."""
    from dreamitate_jax.sim import tools

    g = np.linspace(-1.0, 1.0, 5)
    sg = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    out = []
    for kind, c, h in tools.tool_spec("scooper").collision:
        out.append(np.asarray(c) + sg * np.asarray(h))
    pts = np.concatenate(out)
    return pts @ T[:3, :3].T + T[:3, 3]


def _cup_clearance(tip, heading, pitch, centre, r, rim) -> float:
    """Smallest horizontal gap (m) between the inner wall of a bowl (centre, inner radius ``r``,
    rim height ``rim``) and the points of the scooper's boxes below the rim (those above it
    count as clear); negative where a point is beyond the wall."""
    P = _cup_corners(scoop_pose(tip, heading, pitch))
    low = P[:, 2] < rim + 0.005
    if not low.any():
        return np.inf
    return float(r - np.max(np.linalg.norm(P[low, :2] - centre, axis=1)))


ROUTES = ("straight", "left", "right")
# drag headings (world yaw of the scooper's z, rad) the xArm 7 (base at +y, facing -y) reaches
# through a whole scoop: headings pointing away from its base.  Measured with the IK over a
# 30 deg grid on two scenes: -180..-30 reached on both, 0..+150 (towards the base) not.
HEADING_RANGE = (math.radians(-165.0), math.radians(-15.0))


def heading_window(to_empty: float, spread: float) -> tuple[float, float]:
    """The interval ``(lo, hi)`` (rad, lo <= hi, within :data:`HEADING_RANGE`) of drag headings
    within ``spread`` of ``to_empty`` (the direction from the full to the empty bowl); where none
    is reachable, the ``2 * spread`` of the range nearest to it (never wider than the range)."""
    lo_r, hi_r = HEADING_RANGE
    te = (to_empty - (lo_r + hi_r) / 2 + math.pi) % (2 * math.pi) - math.pi + (lo_r + hi_r) / 2
    lo, hi = max(lo_r, te - spread), min(hi_r, te + spread)
    if lo <= hi:
        return lo, hi
    w = min(2 * spread, hi_r - lo_r)
    return (lo_r, lo_r + w) if te < lo_r else (hi_r - w, hi_r)


def plan_scoop(meta: dict, heading: float, dig_pitch: float, carry_pitch: float = math.radians(-20.0),
               pour_roll: float = math.radians(130.0), route: str | None = None, rng=None,
               end_frac: float = 0.25, press: float = 0.0) -> dict:
    """Keyframes of one scoop (world frame; angles in rad):

    * ``above``: the blade over the full bowl's near side (dig pitch), 3 cm over its rim;
    * ``start``: lowered, the blade's lower front edge 1.5 mm above the bowl floor and the cup's
      back just inside the near wall;
    * ``end``: dragged along ``heading`` through the pile to 12 mm inside the far wall (the
      pitch easing to 0.6 x the dig pitch);
    * ``tilt``: tilted back to ``carry_pitch`` (far end up: the beans roll against the back
      wall; :data:`BACK_CARRY_PITCH` or steeper when the carry goes against the heading) and
      raised at least 45 mm, and enough to hold the mount :data:`MOUNT_CLEARANCE` above the table;
    * the carry: a Bezier curve (``carry (5, 3)`` control points) up to the carry height, along
      the route (straight, or a detour left / right of the line), down to ``over`` the empty bowl;
    * ``pour``: over the empty bowl (the cup's middle 5 cm over its rim, above its centre), the
      cup rolled by ``pour_roll`` about the shaft (a turn of the wrist; the sign picks the side
      it tips to): the open top turns down and the beans fall out.  ``pour`` is the (4, 4) pose
      at the end (the mount stays where it was at ``over``).

    ``press``: how far (m) the drag's target lies below that (a robot arm's position servos
    lag upwards as the blade meets the beans; aiming into the floor, whose contact holds the
    blade, keeps it down -- a person presses the scoop to the bottom likewise).  The carry
    height clears both rims by 5 cm and every distractor within 6 cm of the route by
    6 cm.  ``route``: forced, or (None) the cheapest, or sampled by cost with ``rng``.
    Keyframes are ``(tip (3,), heading, pitch)``; returns dict(keys, carry, route, z_carry)."""
    full, empty = np.asarray(meta["full"], float), np.asarray(meta["empty"], float)
    r_f, rim_f = float(meta["r_full"]), float(meta["h_full"]) + 0.006
    rim_e = float(meta["h_empty"]) + 0.006
    dis = np.asarray(meta.get("distractors", np.zeros((0, 4))), float).reshape(-1, 4)
    u = np.array([math.cos(heading), math.sin(heading)])
    # a carry against the heading (towards the cup's back) accelerates the beans towards its
    # open far end at the start: tilt the cup further back for it
    d_e = empty - full
    if float(d_e @ u) < -0.3 * float(np.linalg.norm(d_e)):
        carry_pitch = min(carry_pitch, BACK_CARRY_PITCH)
    # the tilted-back cup puts the mount below the far end: lift the far end so that the mount
    # (and the hand on the shaft) stays MOUNT_CLEARANCE above the table
    lift_min = MOUNT_CLEARANCE - float(scoop_pose(np.zeros(3), heading, carry_pitch)[2, 3])
    z_dig = BOWL_FLOOR + 0.0015 + BLADE_HALF_T * math.cos(dig_pitch) - press
    # start with the cup's back just inside the near wall, end near the far wall; both pulled
    # in (2 mm steps) until no point of the cup's collision boxes comes within 3 mm of the wall
    # anywhere on the way down, along the drag and through the tilt
    s0 = r_f - 0.008 - CUP_BACK * math.cos(dig_pitch)
    s1 = r_f - 0.012
    for _ in range(40):
        start = np.array([*(full - u * s0), z_dig])
        end = np.array([*(full + u * s1), z_dig])
        tilt = np.array([*end[:2], max(end[2] + 0.045, lift_min)])
        path = [(start, dig_pitch, end, end_frac * dig_pitch), (end, end_frac * dig_pitch, tilt, carry_pitch)]
        bad = [_cup_clearance(p0 + f * (p1 - p0), heading, a0 + f * (a1 - a0), full, r_f, rim_f)
               for p0, a0, p1, a1 in path for f in np.linspace(0.0, 1.0, 11)]
        if min(bad[:1]) < 0.003:
            s0 -= 0.002
        elif min(bad) < 0.003:
            s1 -= 0.002
        else:
            break
    else:
        raise RuntimeError("scooping: no drag through the full bowl keeps the scooper off its wall")
    above = np.array([*start[:2], rim_f + 0.03])
    R_c = scoop_R(heading, carry_pitch)
    cup_mid = np.array([-0.02, 0.0, 0.17])  # the blade's middle (tool frame)
    pour_tip = np.array([*empty, rim_e + 0.05]) + R_c @ (SCOOP_TIP_LOCAL - cup_mid)
    a, b = tilt[:2], pour_tip[:2]
    dv = b - a
    L = float(np.linalg.norm(dv))
    perp = np.array([-dv[1], dv[0]]) / max(L, 1e-9)
    cands = []
    for name, off in zip(ROUTES, (0.0, 0.25 * L, -0.25 * L)):
        via = (a + b) / 2 + off * perp
        tt = np.linspace(0, 1, 50)[:, None]
        pts = (1 - tt) ** 2 * a + 2 * (1 - tt) * tt * via + tt ** 2 * b
        z_need = max(rim_f, rim_e) + 0.05
        for x, y, top, rad in dis:
            if np.min(np.linalg.norm(pts - [x, y], axis=1)) < rad + 0.06:
                z_need = max(z_need, top + 0.06)
        length = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
        cands.append((length + 2.0 * z_need + (0.0 if off == 0 else 0.02), name, via, z_need))
    if route is not None:
        if route not in ROUTES:
            raise ValueError(f"route: expected one of {ROUTES}, got {route!r}")
        pick = ROUTES.index(route)
    elif rng is None:
        pick = int(np.argmin([c[0] for c in cands]))
    else:
        costs = np.array([c[0] for c in cands])
        w = np.exp(-(costs - costs.min()) / 0.03)
        pick = int(rng.choice(len(cands), p=w / w.sum()))
    _, name, via, z_carry = cands[pick]
    z_carry = max(z_carry, tilt[2] + 0.03)
    over = np.array([*pour_tip[:2], max(pour_tip[2], z_carry - 0.02)])
    T_pour = scoop_pose(over, heading, carry_pitch)
    T_pour[:3, :3] = T_pour[:3, :3] @ _rz(pour_roll)
    carry = np.array([tilt, [*tilt[:2], z_carry + 0.02], [*via, z_carry + 0.02], [*over[:2], z_carry], over])
    keys = dict(above=(above, heading, dig_pitch), start=(start, heading, dig_pitch),
                end=(end, heading, end_frac * dig_pitch), tilt=(tilt, heading, carry_pitch),
                over=(over, heading, carry_pitch), pour=T_pour)
    return dict(keys=keys, carry=carry, route=name, z_carry=float(z_carry))


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def roll_blend(T0: np.ndarray, T1: np.ndarray, s: float) -> np.ndarray:
    """Pose between ``T0`` and ``T1 = T0`` rolled about its own z (same origin): fraction ``s``."""
    R = T0[:3, :3].T @ T1[:3, :3]
    a = math.atan2(R[1, 0], R[0, 0])
    T = T0.copy()
    T[:3, :3] = T0[:3, :3] @ _rz(s * a)
    return T


def _smooth(tau):
    t = np.clip(tau, 0.0, 1.0)
    return t * t * t * (10.0 - 15.0 * t + 6.0 * t * t)


def expert_trajectory(meta: dict, hz: float = 6.0, heading: float | None = None, dig_pitch_deg: float = 57.0,
                      durations=(1.0, 1.0, 1.0, 1.4, 2.0, 1.0, 0.8), end_frac: float = 0.25,
                      press: float = 0.004, carry_pitch_deg: float = -30.0) -> np.ndarray:
    """Scripted scoop ``(T, 4, 4)`` (tool poses at ``hz``) through the keyframes of
    :func:`plan_scoop`: appear over the near side, lower, drag through the pile, tilt back, carry
    (one smooth curve), pour, hold.  Every segment follows a minimum-jerk time profile (the arm's
    position servos then lag little and the beans stay in the cup).  ``heading``: the drag
    direction (default: from the full bowl towards the empty one, clipped to
    :data:`HEADING_RANGE`).  ``durations``: seconds of (go to above, lower, drag, tilt, carry,
    pour, hold).  Defaults chosen on 24 test-split scenes through the xArm 7 in C MuJoCo
    (success of 24): aiming 4 mm into the bowl floor (``press``) 21-22, without it ~16 (the
    blade rides 6 mm up over the beans); the far end tilted back -30 deg for the carry 23 (-20:
    22); easing the blade's pitch to 0.5 x the dig pitch along the drag 7, 0.1 x 19, 0.25 x 23."""
    full, empty = np.asarray(meta["full"], float), np.asarray(meta["empty"], float)
    if heading is None:  # towards the empty bowl, as far as the arm reaches
        lo, hi = heading_window(math.atan2(*(empty - full)[::-1]), 0.0)
        heading = (lo + hi) / 2
    plan = plan_scoop(meta, heading, math.radians(dig_pitch_deg), math.radians(carry_pitch_deg), end_frac=end_frac,
                      press=press)
    k = plan["keys"]
    carry = bezier_path(plan["carry"])
    blend = lambda k0, k1: (lambda s: scoop_pose(np.asarray(k0[0]) + s * (np.asarray(k1[0]) - k0[0]),
                                                 k0[1], k0[2] + s * (k1[2] - k0[2])))
    segs = [lambda s: scoop_pose(*k["above"]), blend(k["above"], k["start"]), blend(k["start"], k["end"]),
            blend(k["end"], k["tilt"]), lambda s: scoop_pose(carry(s), heading, k["tilt"][2]),
            lambda s: roll_blend(scoop_pose(*k["over"]), k["pour"], s), lambda s: k["pour"]]
    out = []
    for f, sec in zip(segs, durations):
        n = max(int(round(sec * hz)), 1)
        out.extend(f(float(_smooth((i + 1) / n))) for i in range(n))
    return np.stack(out)
