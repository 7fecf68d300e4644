"""Scene assembly shared by the four tasks: table, rig cameras, light, arms holding tools.

A :class:`Scene` is an MJCF string plus metadata (arms, their base poses and tools, task
objects, targets).  Scenes are randomised from a PRNG key by the task modules
(:mod:`dreamitate_jax.sim.tasks`); this module only assembles.

World frame = :meth:`StereoRig.paper_default`'s: z up, the table surface at z = 0, the workspace
centre at the origin, the cameras on the -y side, the robots on the +y side.  The table is a
dark plane (the paper's black cloth).

Contacts (MJX speed): arm links collide with nothing (see :mod:`arms`); tools, objects and the
table use ``contype = conaffinity = 1``.  Physics options: ``implicitfast``, pyramidal friction
cones, Newton solver with few iterations, ``eulerdamp`` off.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import mujoco
import numpy as np

from dreamitate_jax.camera import StereoRig
from dreamitate_jax.sim import arms, render, tools

__all__ = ["ArmMount", "Scene", "build_scene_xml", "yaw_pose", "quat_yaw", "DEFAULT_OPTION",
           "compile_scene", "arm_qpos_adr", "arm_ctrl_adr", "random_light", "rng_from_key"]

DEFAULT_OPTION = (
    '<option timestep="0.002" integrator="implicitfast" cone="pyramidal" solver="Newton" '
    'iterations="4" ls_iterations="8"><flag eulerdamp="disable"/></option>'
)


@dataclasses.dataclass(frozen=True)
class ArmMount:
    """One arm in a scene: ``arm`` name, ``tool`` name, name ``prefix`` and base pose (4, 4)."""

    arm: str
    tool: str
    prefix: str
    base_pose: np.ndarray

    def __post_init__(self):
        arms.arm_spec(self.arm)
        tools.tool_spec(self.tool)
        if np.asarray(self.base_pose).shape != (4, 4):
            raise ValueError(f"ArmMount.base_pose: expected (4, 4), got {np.asarray(self.base_pose).shape}")

    def __hash__(self):
        return hash((self.arm, self.tool, self.prefix, np.asarray(self.base_pose).tobytes()))

    def __eq__(self, other):
        return (isinstance(other, ArmMount) and (self.arm, self.tool, self.prefix) == (other.arm, other.tool, other.prefix)
                and np.array_equal(self.base_pose, other.base_pose))


@dataclasses.dataclass(frozen=True)
class Scene:
    """xml: the MJCF document; task / split: e.g. "push_shape", "train"; arms: the arm mounts;
    meta: task metadata (object names, target, ...); rig: the cameras rendered into the xml."""

    xml: str
    task: str
    split: str
    arms: tuple
    meta: dict
    rig: Any

    def compile(self) -> mujoco.MjModel:
        return compile_scene(self.xml)


def compile_scene(xml: str) -> mujoco.MjModel:
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as e:
        raise ValueError(f"scene MJCF: {e}") from None


def rng_from_key(key) -> np.random.Generator:
    """numpy Generator seeded from a JAX PRNG key (typed or raw uint32), for host-side scene
    randomisation (scene building is not traced)."""
    import jax

    k = key
    if hasattr(k, "dtype") and jax.dtypes.issubdtype(k.dtype, jax.dtypes.prng_key):
        k = jax.random.key_data(k)
    arr = np.asarray(k).astype(np.uint64).ravel()
    if arr.size == 0:
        raise ValueError("key: empty PRNG key")
    return np.random.default_rng([int(v) for v in arr])


def quat_yaw(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def yaw_pose(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [x, y, z]
    return T


def random_light(rng: np.random.Generator) -> str:
    """A randomised directional key light (position, direction, intensity)."""
    pos = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.8, 0.2), rng.uniform(1.5, 2.5)])
    dirn = -pos / np.linalg.norm(pos)
    k = rng.uniform(0.5, 0.9)
    return (f'<light name="key" directional="true" pos="{pos[0]:.3f} {pos[1]:.3f} {pos[2]:.3f}" '
            f'dir="{dirn[0]:.3f} {dirn[1]:.3f} {dirn[2]:.3f}" diffuse="{k:.3f} {k:.3f} {k:.3f}" castshadow="true"/>')


def _quat_of(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, np.float64).reshape(-1))
    return q


def build_scene_xml(
    name: str,
    mounts: Sequence[ArmMount],
    objects_xml: str,
    rig: StereoRig | None = None,
    light_xml: str | None = None,
    table_rgba: Sequence[float] = (0.04, 0.04, 0.045, 1.0),
    option_xml: str = DEFAULT_OPTION,
    table_friction: float = 0.5,
) -> str:
    rig = StereoRig.paper_default() if rig is None else rig
    bodies, acts, key_q = [], [], []
    for mnt in mounts:
        T = np.asarray(mnt.base_pose, np.float64)
        bodies.append(arms.arm_body_xml(
            mnt.arm, mnt.prefix, T[:3, 3], _quat_of(T[:3, :3]),
            tool_xml=tools.tool_body_xml(mnt.tool, mnt.prefix),
        ))
        acts.append(arms.arm_actuator_xml(mnt.arm, mnt.prefix))
    light = light_xml if light_xml is not None else (
        '<light name="key" directional="true" pos="0 -0.3 2" dir="0 0.15 -1" diffuse="0.7 0.7 0.7"/>')
    tr = " ".join(f"{v:.3f}" for v in table_rgba)
    return f"""<mujoco model="{name}">
  <compiler angle="radian" autolimits="true"/>
  {option_xml}
  {render.visual_xml()}
  <default><geom solref="0.01 1" solimp="0.9 0.95 0.001"/></default>
  <worldbody>
    {light}
    <geom name="table" type="plane" size="1.2 1.2 0.05" rgba="{tr}" friction="{table_friction} 0.005 0.0001" contype="1" conaffinity="1"/>
    {render.camera_xml(rig)}
    {chr(10).join(bodies)}
    {objects_xml}
  </worldbody>
  <actuator>
    {chr(10).join(acts)}
  </actuator>
</mujoco>
"""


def arm_qpos_adr(m: mujoco.MjModel, prefix: str, n: int) -> np.ndarray:
    """qpos addresses of ``{prefix}joint1..n`` (n,) int."""
    return np.array([m.jnt_qposadr[m.joint(f"{prefix}joint{i + 1}").id] for i in range(n)])


def arm_ctrl_adr(m: mujoco.MjModel, prefix: str, n: int) -> np.ndarray:
    return np.array([m.actuator(f"{prefix}act{i + 1}").id for i in range(n)])
