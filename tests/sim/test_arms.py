"""Forward kinematics of the generated arms vs the published DH tables (independent numpy)."""

import math

import mujoco
import numpy as np
import pytest

from dreamitate_jax.sim import arms

H = math.pi / 2
# Published tables, written out here independently of arms.py.
UR5E_DH = dict(  # standard DH (Universal Robots)
    a=[0, -0.425, -0.3922, 0, 0, 0],
    d=[0.1625, 0, 0, 0.1333, 0.0997, 0.0996],
    alpha=[H, 0, 0, H, -H, 0],
)
XARM7_MDH = dict(  # modified DH (UFACTORY), rows: (d_i, alpha_{i-1}, a_{i-1}) in mm
    d=[267, 0, 293, 0, 342.5, 0, 97],
    alpha=[0, -H, H, H, H, H, -H],
    a=[0, 0, 0, 52.5, 77.5, 0, 76],
)


def _rz(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _rx(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _tr(x, y, z):
    T = np.eye(4)
    T[:3, 3] = [x, y, z]
    return T


def fk_dh(q):
    T = np.eye(4)
    for i, qi in enumerate(q):
        T = T @ _rz(qi) @ _tr(0, 0, UR5E_DH["d"][i]) @ _tr(UR5E_DH["a"][i], 0, 0) @ _rx(UR5E_DH["alpha"][i])
    return T


def fk_mdh(q):
    T = np.eye(4)
    for i, qi in enumerate(q):
        a, d = XARM7_MDH["a"][i] / 1000, XARM7_MDH["d"][i] / 1000
        T = T @ _rx(XARM7_MDH["alpha"][i]) @ _tr(a, 0, 0) @ _rz(qi) @ _tr(0, 0, d)
    return T


@pytest.mark.parametrize("name,fk,n", [("ur5e", fk_dh, 6), ("xarm7", fk_mdh, 7)])
def test_flange_fk_matches_published_dh(name, fk, n):
    m = mujoco.MjModel.from_xml_string(arms.arm_xml(name))
    d = mujoco.MjData(m)
    assert m.nq == n and m.nu == n
    assert [m.joint(i).name for i in range(n)] == [f"joint{i + 1}" for i in range(n)]
    sid = m.site("flange").id
    rng = np.random.default_rng(0)
    lo, hi = m.jnt_range[:, 0], m.jnt_range[:, 1]
    for _ in range(50):
        q = rng.uniform(np.maximum(lo, -math.pi), np.minimum(hi, math.pi))
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        T = fk(q)
        np.testing.assert_allclose(d.site_xpos[sid], T[:3, 3], atol=1e-6)
        np.testing.assert_allclose(d.site_xmat[sid].reshape(3, 3), T[:3, :3], atol=1e-6)


def test_joint_limits_and_masses():
    m = mujoco.MjModel.from_xml_string(arms.arm_xml("xarm7"))
    # xArm 7 spec sheet: J2 -118..120 deg, J4 -11..225 deg, J6 -97..180 deg
    np.testing.assert_allclose(np.degrees(m.jnt_range[1]), [-118, 120], atol=0.1)
    np.testing.assert_allclose(np.degrees(m.jnt_range[3]), [-11, 225], atol=0.1)
    np.testing.assert_allclose(np.degrees(m.jnt_range[5]), [-97, 180], atol=0.1)
    m2 = mujoco.MjModel.from_xml_string(arms.arm_xml("ur5e"))
    # UR5e moving mass ~ 17.8 kg (UR datasheet: 20.6 kg incl. base)
    assert 17.0 < m2.body_mass.sum() < 18.5
    np.testing.assert_allclose(m2.actuator_forcerange[:, 1], [150, 150, 150, 28, 28, 28])


def test_servo_holds_home_posture():
    """Position servos + gravity compensation hold the home posture (C MuJoCo, 1 s)."""
    for name in ("ur5e", "xarm7"):
        m = mujoco.MjModel.from_xml_string(arms.arm_xml(name))
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0)
        for _ in range(500):
            mujoco.mj_step(m, d)
        np.testing.assert_allclose(d.qpos, m.key_qpos[0], atol=2e-3)


def test_unknown_arm_raises():
    with pytest.raises(ValueError, match="arm name"):
        arms.arm_xml("panda")
