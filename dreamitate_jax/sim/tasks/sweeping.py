"""Table-top sweeping (paper Section 4): a UR5e with the brush sweeps one of 2-4 particles to a
star-shaped target marker while avoiding 5 distractors.  Success: any particle ends within
50 mm (in the table plane) of the target centre.

Particles are small spheres (r 8 mm, "beans"); train / test particle colours are disjoint
(6 + 6, as the paper's Table 1), distractors come from disjoint train / test sets of primitive
objects.  Every scene has ``MAX_PARTICLES`` particle bodies (unused ones are parked off the
table and ignored by the metric) and exactly 5 static distractors, so all sweeping scenes share
one model structure.  The star marker is a flat visual-only decal (5 thin boxes through one
centre), never a contact.
"""

from __future__ import annotations

import copy
import math

import jax.numpy as jnp
import numpy as np

from dreamitate_jax.camera import StereoRig
from dreamitate_jax.sim import scenes
from dreamitate_jax.sim.tasks.push_shape import TOOL_DOWN, UR5E_BASE

__all__ = ["PARTICLE_R", "MAX_PARTICLES", "SUCCESS_RADIUS", "TRAIN_COLOURS", "TEST_COLOURS",
           "TRAIN_DISTRACTORS", "TEST_DISTRACTORS", "make_scene", "particle_positions", "metric",
           "expert_trajectory", "PARK", "BRUSH_HALF_T", "BRUSH_HALF_L", "BRUSH_BACK", "distractor_radius",
           "brush_hits", "clear_route_exists"]

PARTICLE_R = 0.008
MAX_PARTICLES = 4
SUCCESS_RADIUS = 0.05
PARK = np.array([0.9, -0.9])  # where unused particles wait (off the workspace)
TRAIN_COLOURS = [(0.9, 0.1, 0.1), (0.1, 0.3, 0.9), (0.95, 0.9, 0.1), (0.1, 0.8, 0.2), (0.9, 0.5, 0.0), (0.6, 0.1, 0.7)]
TEST_COLOURS = [(1.0, 0.4, 0.7), (0.3, 0.9, 0.9), (0.6, 0.4, 0.2), (0.95, 0.95, 0.95), (0.5, 0.9, 0.3), (0.3, 0.3, 0.6)]
# distractors: (type, size) of static primitive objects; train and test sets are disjoint
TRAIN_DISTRACTORS = [("box", (0.03, 0.02, 0.03)), ("box", (0.02, 0.02, 0.05)), ("capsule", (0.02, 0.03)),
                     ("sphere", (0.03,)), ("box", (0.04, 0.015, 0.02)), ("capsule", (0.015, 0.05)),
                     ("box", (0.025, 0.025, 0.025)), ("sphere", (0.025,))]
TEST_DISTRACTORS = [("box", (0.035, 0.03, 0.02)), ("capsule", (0.025, 0.02)), ("sphere", (0.035,)),
                    ("box", (0.015, 0.04, 0.04)), ("capsule", (0.018, 0.04)), ("box", (0.03, 0.03, 0.045))]


def _star_xml(x, y, rgba):
    rows = [f'<body name="target" pos="{x:.5f} {y:.5f} 0.0005">']
    col = " ".join(f"{v:.3f}" for v in rgba)
    for k in range(5):
        a = k * math.pi / 5
        rows.append(f'<geom type="box" size="0.035 0.006 0.0005" quat="{math.cos(a / 2):.6f} 0 0 {math.sin(a / 2):.6f}" '
                    f'rgba="{col}" contype="0" conaffinity="0" density="0"/>')
    rows.append("</body>")
    return "\n".join(rows)


def _distractor_xml(i, kind, size, x, y, yaw, rgba):
    col = " ".join(f"{v:.3f}" for v in rgba)
    q = scenes.quat_yaw(yaw)
    if kind == "box":
        z, s = size[2], " ".join(f"{v:.4f}" for v in size)
        g = f'type="box" size="{s}"'
    elif kind == "capsule":  # standing capsule
        z, g = size[0] + size[1], f'type="capsule" size="{size[0]:.4f} {size[1]:.4f}"'
    else:
        z, g = size[0], f'type="sphere" size="{size[0]:.4f}"'
    return (f'<body name="distractor{i}" pos="{x:.5f} {y:.5f} {z:.5f}" quat="{q[0]:.6f} 0 0 {q[3]:.6f}">'
            f'<geom name="distractor{i}" {g} rgba="{col}"/></body>')


BRUSH_HALF_T = 0.02  # brush collision half-thickness along the sweep (tool y)
BRUSH_HALF_L = 0.06  # brush half-length across the sweep (tool x)
BRUSH_BACK = PARTICLE_R + BRUSH_HALF_T + 0.004  # brush head centre behind the bean it pushes


def distractor_radius(kind: str, size) -> float:
    """Footprint radius (m) of a distractor (its bounding circle in the table plane)."""
    return float(np.hypot(size[0], size[1])) if kind == "box" else float(size[0])


def brush_hits(pts, obstacles, radii, margin: float = 0.008) -> bool:
    """Does the brush head, carried square behind a bean along the route ``pts (N, 2)`` (its
    long side across the route, ``BRUSH_BACK`` behind), come within ``margin`` of a distractor
    (centres ``(D, 2)``, footprint radii ``(D,)``)? The distractors stand taller than the head."""
    obstacles = np.asarray(obstacles, float).reshape(-1, 2)
    if len(obstacles) == 0:
        return False
    pts = np.asarray(pts, float)
    u = np.gradient(pts, axis=0)
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-9)
    perp = np.stack([-u[:, 1], u[:, 0]], 1)
    c = pts - u * BRUSH_BACK
    rel = obstacles[None] - c[:, None]  # (N, D, 2)
    along = np.clip(np.einsum("ndk,nk->nd", rel, perp), -BRUSH_HALF_L, BRUSH_HALF_L)
    d = np.linalg.norm(rel - along[..., None] * perp[:, None], axis=-1)  # to the head's long axis
    return bool(np.any(d < np.asarray(radii, float)[None] + BRUSH_HALF_T + margin))


def clear_route_exists(parts, target, obstacles, radii) -> bool:
    """Some bean of ``parts (P, 2)`` can be swept straight to ``target`` (stopping 12 mm short,
    as the demonstrator does) without the brush touching a distractor (:func:`brush_hits`)."""
    target = np.asarray(target, float)
    for p in np.asarray(parts, float):
        d = target - p
        G = target - d / max(np.linalg.norm(d), 1e-9) * 0.012
        pts = p + np.linspace(0, 1, 100)[:, None] * (G - p)
        if not brush_hits(pts, obstacles, radii):
            return True
    return False


def _sample_points(rng, n, lo, hi, min_dist, existing=()):
    pts = list(existing)
    out = []
    for _ in range(2000):
        if len(out) == n:
            break
        p = rng.uniform(lo, hi)
        if all(np.linalg.norm(p - q) >= min_dist for q in pts):
            pts.append(p)
            out.append(p)
    if len(out) < n:
        raise RuntimeError("sweeping scene: could not place objects")
    return out


def make_scene(key, split: str = "train", rig: StereoRig | None = None) -> scenes.Scene:
    """Randomised sweeping scene: 2-4 particles, the star target and 5 distractors."""
    if split not in ("train", "test"):
        raise ValueError(f"split: expected 'train' or 'test', got {split!r}")
    rng = scenes.rng_from_key(key)
    colours = TRAIN_COLOURS if split == "train" else TEST_COLOURS
    dset = TRAIN_DISTRACTORS if split == "train" else TEST_DISTRACTORS
    n = int(rng.integers(2, MAX_PARTICLES + 1))
    lo, hi = np.array([-0.2, -0.13]), np.array([0.2, 0.12])
    target = _sample_points(rng, 1, lo, hi, 0.0)[0]
    parts = _sample_points(rng, n, lo, hi, 0.04, existing=[target])
    parts = [p for p in parts]
    # keep particles at least 8 cm from the target (a sweep is needed)
    parts = [p if np.linalg.norm(p - target) > 0.08 else target + (p - target) / max(np.linalg.norm(p - target), 1e-6) * 0.09
             for p in parts]
    dpos = _sample_points(rng, 5, lo * 1.2, hi * 1.2, 0.09, existing=[target] + parts)
    # the distractors' kinds are drawn below from the main stream; their footprints are needed
    # now: peek at those draws on a copy of the stream (the main stream stays as it was)
    peek = copy.deepcopy(rng)
    for _ in range(MAX_PARTICLES):  # the particles' colours come first
        peek.integers(len(colours))
    kinds = []
    for _ in range(5):
        kinds.append(dset[int(peek.integers(len(dset)))])
        peek.uniform(0.2, 0.95, 3), peek.uniform(-math.pi, math.pi)
    radii = np.array([distractor_radius(*k) for k in kinds])
    if not clear_route_exists(parts, target, dpos, radii):
        # as a person sets up a sweep that can be done: the distractors are placed again (from a
        # stream of their own, so the rest of the scene is unchanged) until some bean has a
        # straight route to the star on which the brush touches no distractor
        rng_d = np.random.default_rng(rng.bit_generator.seed_seq.spawn(1)[0])
        for _ in range(200):
            dpos = _sample_points(rng_d, 5, lo * 1.2, hi * 1.2, 0.09, existing=[target] + parts)
            if clear_route_exists(parts, target, dpos, radii):
                break
        else:
            raise RuntimeError("sweeping scene: no placement of the distractors leaves a clear sweep")
    rows = [_star_xml(target[0], target[1], (0.95, 0.95, 0.3, 1.0))]
    for i in range(MAX_PARTICLES):
        p = parts[i] if i < n else PARK + np.array([0.05 * i, 0.0])
        c = colours[int(rng.integers(len(colours)))]
        rows.append(f'<body name="particle{i}" pos="{p[0]:.5f} {p[1]:.5f} {PARTICLE_R + 1e-4:.5f}">'
                    f'<freejoint name="particle{i}_free"/><geom name="particle{i}" type="sphere" size="{PARTICLE_R}" '
                    f'mass="0.002" rgba="{c[0]:.3f} {c[1]:.3f} {c[2]:.3f} 1" friction="0.6 0.01 0.001" '
                    f'condim="6"/></body>')
    for i, p in enumerate(dpos):
        kind, size = dset[int(rng.integers(len(dset)))]
        assert (kind, size) == kinds[i]
        rgba = tuple(rng.uniform(0.2, 0.95, 3)) + (1.0,)
        rows.append(_distractor_xml(i, kind, size, p[0], p[1], rng.uniform(-math.pi, math.pi), rgba))
    mount = scenes.ArmMount("ur5e", "brush", "", UR5E_BASE)
    rig = StereoRig.paper_default() if rig is None else rig
    xml = scenes.build_scene_xml("sweeping", [mount], "\n".join(rows), rig, light_xml=scenes.random_light(rng))
    meta = dict(n_particles=n, particles=np.array(parts), target=np.asarray(target), distractors=np.array(dpos),
                distractor_r=radii)  # distractors: (5, 2) centres; distractor_r: footprint radii (m)
    return scenes.Scene(xml, "sweeping", split, (mount,), meta, rig)


def particle_positions(qpos, qadr_particles):
    """Particle xy ``(..., P, 2)`` from qpos ``(..., nq)`` and the particles' free-joint qpos
    addresses ``(P,)``."""
    idx = jnp.asarray(qadr_particles)[:, None] + jnp.arange(2)[None]
    return qpos[..., idx]


def metric(particles_xy, target_xy, n_active):
    """dict(success, min_dist): any of the first ``n_active`` particles ``(..., P, 2)`` within
    50 mm of ``target_xy (..., 2)``."""
    d = jnp.linalg.norm(particles_xy - jnp.asarray(target_xy)[..., None, :], axis=-1)
    active = jnp.arange(d.shape[-1]) < jnp.asarray(n_active)[..., None]
    d = jnp.where(active, d, jnp.inf)
    dmin = jnp.min(d, axis=-1)
    return dict(success=dmin <= SUCCESS_RADIUS, min_dist=dmin)


def expert_trajectory(meta: dict, hz: float = 6.0, speed: float = 0.05, contact_z: float = 0.002) -> np.ndarray:
    """Scripted sweep (``(T, 4, 4)`` world tool poses): choose the particle nearest the target,
    put the brush (long side across the sweep direction) behind it, lower it, sweep the
    particle onto the target, lift."""
    parts = np.asarray(meta["particles"])[: meta["n_particles"]]
    target = np.asarray(meta["target"])
    p = parts[np.argmin(np.linalg.norm(parts - target, axis=1))]
    d = target - p
    dist = float(np.linalg.norm(d))
    u = d / max(dist, 1e-9)
    half_t = 0.02  # brush half-thickness across its long side (tool y)
    p0 = p - u * (PARTICLE_R + half_t + 0.02)
    p1 = target - u * (PARTICLE_R + half_t - 0.01)
    yaw = math.atan2(u[1], u[0]) + math.pi / 2  # tool x (long side) across the sweep
    R = scenes.yaw_pose(0, 0, 0, yaw)[:3, :3] @ TOOL_DOWN
    z_low = 0.175 + contact_z
    z_high = z_low + 0.08
    n0 = int(0.8 * hz)
    n_sw = max(int(math.ceil(np.linalg.norm(p1 - p0) / speed * hz)), 2)
    way = [(p0, z_high)] * n0
    way += [(p0, z_high + (z_low - z_high) * (k + 1) / n0) for k in range(n0)]
    way += [(p0 + (p1 - p0) * (k + 1) / n_sw, z_low) for k in range(n_sw)]
    way += [(p1, z_low + (z_high - z_low) * (k + 1) / n0) for k in range(n0)]
    T = np.zeros((len(way), 4, 4))
    for i, (q, z) in enumerate(way):
        T[i] = np.eye(4)
        T[i, :3, :3] = R
        T[i, :3, 3] = [q[0], q[1], z]
    return T
