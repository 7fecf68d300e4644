"""The paper's robot arms as MJCF generated from their published kinematics.

Two arms (paper, Appendix B): the Universal Robots **UR5e** (sweeping, push-shape) and the
UFACTORY **xArm 7** (rotation -- bimanual -- and scooping).

* UR5e: standard Denavit-Hartenberg table published by Universal Robots
  (d1 = 0.1625, a2 = -0.425, a3 = -0.3922, d4 = 0.1333, d5 = 0.0997, d6 = 0.0996 m,
  alpha = (pi/2, 0, 0, pi/2, -pi/2, 0)); link masses from UR's published dynamics sheet.
* xArm 7: modified (Craig) DH table published by UFACTORY ("Kinematic and Dynamic Parameters
  of xArm 7": d1 = 267, d3 = 293, a4 = 52.5, d5 = 342.5, a5 = 77.5, d7 = 97, a7 = 76 mm,
  alpha = (0, -pi/2, pi/2, pi/2, pi/2, pi/2, -pi/2)); joint limits of the xArm 7 spec sheet.

Frames.  Body ``link<i>`` carries hinge ``joint<i>`` about its local z axis, located so that
MuJoCo's forward kinematics reproduces the DH product exactly.  The site ``flange`` sits on the
last link at the DH end frame (z out of the flange face).  The arm's base frame is the DH base
frame (z up, joint 1 about z).

Collision.  Every link has one capsule (or a sphere for a zero-length link) with the link's
mass; it is both the visual and the collision primitive.  By default link geoms collide with
nothing (``contype=2 conaffinity=0``: MJX speed -- a trial's contacts are only tool/object/table);
``arm_collisions=True`` makes them collide with the world (``contype=conaffinity=1``).
The tool mounted at the flange always collides.

Actuators.  One position servo per joint (``act<i>``), ``kp`` / ``kv`` per joint, force limits
of the real drives, control range = joint range.  Bodies use ``gravcomp=1`` (the real
controllers compensate gravity), so a commanded posture is held without sag.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Sequence

import numpy as np

__all__ = [
    "ArmSpec",
    "ARMS",
    "arm_spec",
    "arm_body_xml",
    "arm_actuator_xml",
    "arm_xml",
    "menagerie_xml_path",
]

TWO_PI = 2.0 * math.pi


@dataclasses.dataclass(frozen=True)
class ArmSpec:
    """Kinematic and actuation table of one arm.

    convention: "dh" (standard: T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)) or
      "mdh" (Craig: T_i = Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_i) Tz(d_i)); for "mdh" row i holds
      (a_{i-1}, alpha_{i-1}, d_i) as in UFACTORY's table.
    a, d, alpha, theta_offset: (N,) metres / radians.
    lower, upper: (N,) joint limits [rad].
    masses: (N,) link masses [kg]; radii: (N,) capsule radii [m].
    kp, kv: (N,) servo gains [Nm/rad], [Nm s/rad]; force: (N,) torque limits [Nm].
    home: (N,) a comfortable working posture (tool pointing down in front of the base).
    """

    name: str
    convention: str
    a: tuple
    d: tuple
    alpha: tuple
    theta_offset: tuple
    lower: tuple
    upper: tuple
    masses: tuple
    radii: tuple
    kp: tuple
    kv: tuple
    force: tuple
    home: tuple
    armature: float = 0.1
    damping: float = 1.0

    @property
    def n(self) -> int:
        return len(self.a)

    @property
    def joint_names(self) -> tuple:
        return tuple(f"joint{i + 1}" for i in range(self.n))


_H = math.pi / 2

ARMS = {
    "ur5e": ArmSpec(
        name="ur5e",
        convention="dh",
        a=(0.0, -0.425, -0.3922, 0.0, 0.0, 0.0),
        d=(0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996),
        alpha=(_H, 0.0, 0.0, _H, -_H, 0.0),
        theta_offset=(0.0,) * 6,
        # UR5e: +-360 deg on every joint; the elbow is limited to +-180 deg (self-collision),
        # as UR's own software and the MuJoCo Menagerie model do.
        lower=(-TWO_PI, -TWO_PI, -math.pi, -TWO_PI, -TWO_PI, -TWO_PI),
        upper=(TWO_PI, TWO_PI, math.pi, TWO_PI, TWO_PI, TWO_PI),
        masses=(3.761, 8.058, 2.846, 1.37, 1.3, 0.365),
        radii=(0.06, 0.06, 0.05, 0.045, 0.045, 0.04),
        kp=(2000.0, 2000.0, 2000.0, 500.0, 500.0, 500.0),
        kv=(200.0, 200.0, 120.0, 30.0, 30.0, 30.0),
        force=(150.0, 150.0, 150.0, 28.0, 28.0, 28.0),
        home=(0.0, -1.9, 1.9, -1.571, -1.571, 0.0),
    ),
    "xarm7": ArmSpec(
        name="xarm7",
        convention="mdh",
        a=(0.0, 0.0, 0.0, 0.0525, 0.0775, 0.0, 0.076),
        d=(0.267, 0.0, 0.293, 0.0, 0.3425, 0.0, 0.097),
        alpha=(0.0, -_H, _H, _H, _H, _H, -_H),
        theta_offset=(0.0,) * 7,
        lower=(-TWO_PI, -2.059, -TWO_PI, -0.19198, -TWO_PI, -1.69297, -TWO_PI),
        upper=(TWO_PI, 2.0944, TWO_PI, 3.927, TWO_PI, math.pi, TWO_PI),
        masses=(2.382, 1.869, 1.638, 1.727, 1.6, 1.137, 0.2),
        radii=(0.055, 0.05, 0.05, 0.045, 0.045, 0.04, 0.04),
        kp=(1500.0, 1500.0, 1000.0, 1000.0, 500.0, 500.0, 500.0),
        kv=(120.0, 120.0, 60.0, 60.0, 25.0, 25.0, 15.0),
        force=(50.0, 50.0, 30.0, 30.0, 30.0, 20.0, 20.0),
        home=(0.0, 0.0, 0.0, 1.2, 0.0, 1.2, 0.0),
    ),
}


def arm_spec(name: str) -> ArmSpec:
    if name not in ARMS:
        raise ValueError(f"arm name: unknown arm {name!r}; expected one of {sorted(ARMS)}")
    return ARMS[name]


def _rotx_quat(alpha: float) -> np.ndarray:
    return np.array([math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0])


def _rotx(alpha: float) -> np.ndarray:
    c, s = math.cos(alpha), math.sin(alpha)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _fmt(v: Sequence[float]) -> str:
    return " ".join(f"{float(x):.10g}" for x in v)


def _link_frames(spec: ArmSpec):
    """Per body i: (pos, quat) of body i in body i-1 (i = 0 is relative to the base), plus the
    flange (pos, quat) in the last body.  Joint i rotates body i about its local z."""
    n = spec.n
    frames = []
    if spec.convention == "dh":
        # Joint i rotates about z_{i-1}; body i's frame = DH frame i-1 before the rotation.
        for i in range(n):
            if i == 0:
                frames.append((np.zeros(3), np.array([1.0, 0, 0, 0])))
            else:
                frames.append(
                    (np.array([spec.a[i - 1], 0.0, spec.d[i - 1]]), _rotx_quat(spec.alpha[i - 1]))
                )
        flange = (np.array([spec.a[-1], 0.0, spec.d[-1]]), _rotx_quat(spec.alpha[-1]))
    elif spec.convention == "mdh":
        for i in range(n):
            pos = np.array([spec.a[i], 0.0, 0.0]) + _rotx(spec.alpha[i]) @ np.array(
                [0.0, 0.0, spec.d[i]]
            )
            frames.append((pos, _rotx_quat(spec.alpha[i])))
        flange = (np.zeros(3), np.array([1.0, 0, 0, 0]))
    else:
        raise ValueError(f"ArmSpec.convention: {spec.convention!r} is not 'dh' or 'mdh'")
    return frames, flange


def arm_body_xml(
    name: str,
    prefix: str = "",
    pos: Sequence[float] = (0.0, 0.0, 0.0),
    quat: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
    tool_xml: str = "",
    arm_collisions: bool = False,
    rgba: str = "0.75 0.77 0.8 1",
) -> str:
    """MJCF ``<body>`` tree of arm ``name`` with base at (pos, quat) in its parent.

    Names get ``prefix``: ``{prefix}base``, ``{prefix}link<i>``, ``{prefix}joint<i>``,
    ``{prefix}flange`` (site).  ``tool_xml`` (bodies/geoms in the flange frame) is placed in a
    body ``{prefix}tool_mount`` whose frame equals the flange frame.
    """
    spec = arm_spec(name)
    frames, (fpos, fquat) = _link_frames(spec)
    ct, ca = ("1", "1") if arm_collisions else ("2", "0")
    out = [f'<body name="{prefix}base" pos="{_fmt(pos)}" quat="{_fmt(quat)}">']
    # fixed pedestal (visual + inertia irrelevant: base is welded to the world)
    out.append(
        f'<geom name="{prefix}pedestal" type="cylinder" size="0.075 0.02" pos="0 0 0.02" '
        f'rgba="0.2 0.2 0.22 1" contype="0" conaffinity="0" density="0" group="1"/>'
    )
    depth = 0
    for i in range(spec.n):
        p, q = frames[i]
        child = frames[i + 1][0] if i + 1 < spec.n else fpos
        jn = f"{prefix}joint{i + 1}"
        out.append(
            f'<body name="{prefix}link{i + 1}" pos="{_fmt(p)}" quat="{_fmt(q)}" gravcomp="1">'
        )
        out.append(
            f'<joint name="{jn}" type="hinge" axis="0 0 1" range="{spec.lower[i]:.6f} '
            f'{spec.upper[i]:.6f}" limited="true" armature="{spec.armature}" '
            f'damping="{spec.damping}" ref="0"/>'
        )
        seg = np.asarray(child, dtype=float)
        r = spec.radii[i]
        if np.linalg.norm(seg) < 1e-3:
            out.append(
                f'<geom name="{prefix}link{i + 1}_col" type="sphere" size="{r}" '
                f'mass="{spec.masses[i]}" rgba="{rgba}" contype="{ct}" conaffinity="{ca}" group="1"/>'
            )
        else:
            out.append(
                f'<geom name="{prefix}link{i + 1}_col" type="capsule" size="{r}" '
                f'fromto="0 0 0 {_fmt(seg)}" mass="{spec.masses[i]}" rgba="{rgba}" '
                f'contype="{ct}" conaffinity="{ca}" group="1"/>'
            )
        # joint housing (visual only)
        out.append(
            f'<geom type="cylinder" size="{r * 1.08:.4f} {r * 1.1:.4f}" rgba="0.25 0.45 0.75 1" '
            f'contype="0" conaffinity="0" density="0" group="2"/>'
        )
        depth += 1
    out.append(f'<site name="{prefix}flange" pos="{_fmt(fpos)}" quat="{_fmt(fquat)}" size="0.01"/>')
    if tool_xml:
        out.append(f'<body name="{prefix}tool_mount" pos="{_fmt(fpos)}" quat="{_fmt(fquat)}" gravcomp="1">')
        out.append(tool_xml)
        out.append("</body>")
    out.append("</body>" * depth)
    out.append("</body>")
    return "\n".join(out)


def arm_actuator_xml(name: str, prefix: str = "") -> str:
    """``<position>`` servos ``{prefix}act<i>`` for arm ``name`` (goes inside ``<actuator>``)."""
    spec = arm_spec(name)
    rows = []
    for i in range(spec.n):
        rows.append(
            f'<position name="{prefix}act{i + 1}" joint="{prefix}joint{i + 1}" kp="{spec.kp[i]}" '
            f'kv="{spec.kv[i]}" ctrlrange="{spec.lower[i]:.6f} {spec.upper[i]:.6f}" '
            f'ctrllimited="true" forcerange="{-spec.force[i]} {spec.force[i]}" forcelimited="true"/>'
        )
    return "\n".join(rows)


def home_keyframe(name: str) -> np.ndarray:
    return np.asarray(arm_spec(name).home, dtype=np.float64)


def arm_xml(
    name: str,
    arm_collisions: bool = False,
    tool_xml: str = "",
    base_pos: Sequence[float] = (0.0, 0.0, 0.0),
    base_quat: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
    timestep: float = 0.002,
) -> str:
    """A complete MJCF document with arm ``name`` alone (base welded to the world at the origin
    unless given), joints ``joint1..N``, servos ``act1..N``, site ``flange``, keyframe ``home``."""
    spec = arm_spec(name)
    body = arm_body_xml(
        name, "", base_pos, base_quat, tool_xml=tool_xml, arm_collisions=arm_collisions
    )
    return f"""<mujoco model="{name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" integrator="implicitfast"/>
  <worldbody>
{body}
  </worldbody>
  <actuator>
{arm_actuator_xml(name)}
  </actuator>
  <keyframe>
    <key name="home" qpos="{_fmt(spec.home)}" ctrl="{_fmt(spec.home)}"/>
  </keyframe>
</mujoco>
"""


def menagerie_xml_path(name: str) -> str | None:
    """Path of the MuJoCo Menagerie model of ``name`` when ``$MENAGERIE_ROOT`` holds it locally
    (``universal_robots_ur5e/ur5e.xml``, ``ufactory_xarm7/xarm7.xml``), else ``None``.

    Optional only: Menagerie models use mesh / cylinder collision (MJX's slow path) and their
    joint names differ; our generated models are the default everywhere.
    """
    root = os.environ.get("MENAGERIE_ROOT")
    if not root:
        return None
    rel = {"ur5e": "universal_robots_ur5e/ur5e.xml", "xarm7": "ufactory_xarm7/xarm7.xml"}
    if name not in rel:
        raise ValueError(f"arm name: unknown arm {name!r}; expected one of {sorted(rel)}")
    path = os.path.join(root, rel[name])
    return path if os.path.isfile(path) else None
