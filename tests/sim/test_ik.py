"""DLS IK: reaches random reachable poses, reports unreachable ones, honours limits and the
safety height; its forward kinematics equals MuJoCo's C kinematics."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dreamitate_jax.sim import arms, ik


def _base_pose():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 0.7).as_matrix()
    T[:3, 3] = [0.1, 0.5, 0.02]
    return T


@pytest.mark.parametrize("name", ["ur5e", "xarm7"])
def test_chain_fk_equals_mujoco_c(name):
    Tb = _base_pose()
    kin = ik.make_arm_kinematics(name, Tb)
    m = mujoco.MjModel.from_xml_string(arms.arm_xml(name))
    d = mujoco.MjData(m)
    rng = np.random.default_rng(1)
    qs = rng.uniform(-3, 3, (10, m.nq)).clip(m.jnt_range[:, 0], m.jnt_range[:, 1])
    T = np.asarray(jax.vmap(lambda q: ik.flange_pose(kin, q))(jnp.asarray(qs, jnp.float32)))
    for q, Tq in zip(qs, T):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        p = Tb[:3, :3] @ d.site_xpos[0] + Tb[:3, 3]
        R = Tb[:3, :3] @ d.site_xmat[0].reshape(3, 3)
        np.testing.assert_allclose(Tq[:3, 3], p, atol=2e-6)
        np.testing.assert_allclose(Tq[:3, :3], R, atol=2e-6)


@pytest.mark.parametrize("name", ["ur5e", "xarm7"])
def test_ik_reaches_random_reachable_poses(name):
    kin = ik.make_arm_kinematics(name, _base_pose())
    spec = arms.arm_spec(name)
    lo = np.maximum(np.array(spec.lower), -np.pi) + 0.1
    hi = np.minimum(np.array(spec.upper), np.pi) - 0.1
    if name == "ur5e":  # beyond ~145 deg the UR elbow folds the arm onto itself
        lo[2], hi[2] = -2.5, 2.5
    qs = np.random.default_rng(0).uniform(lo, hi, (24, len(lo)))
    T = jax.vmap(lambda q: ik.flange_pose(kin, q))(jnp.asarray(qs, jnp.float32))
    cfg = ik.IKConfig(z_min=None, iterations=80, restarts=12)
    r = jax.jit(jax.vmap(lambda t: ik.solve_ik(kin, t, None, cfg)))(T)
    # independent check of the residual: MuJoCo C forward kinematics of the returned angles
    m = mujoco.MjModel.from_xml_string(arms.arm_xml(name))
    d = mujoco.MjData(m)
    Tb = _base_pose()
    for q, t in zip(np.asarray(r.q, np.float64), np.asarray(T, np.float64)):
        assert np.all(q >= m.jnt_range[:, 0] - 1e-6) and np.all(q <= m.jnt_range[:, 1] + 1e-6)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        p = Tb[:3, :3] @ d.site_xpos[0] + Tb[:3, 3]
        R = Tb[:3, :3] @ d.site_xmat[0].reshape(3, 3)
        assert np.linalg.norm(p - t[:3, 3]) < 1e-3
        ang = np.degrees(Rotation.from_matrix(R.T @ t[:3, :3]).magnitude())
        assert ang < 0.5
    assert bool(np.all(r.reachable))


def test_unreachable_pose_is_reported():
    kin = ik.make_arm_kinematics("ur5e", _base_pose())
    T = np.eye(4)
    T[:3, 3] = [0.1 + 1.5, 0.5, 0.4]  # 1.5 m from the base: beyond the UR5e's 0.85 m reach
    r = ik.solve_ik_jit(kin, jnp.asarray(T), None, cfg=ik.IKConfig(z_min=0.01, restarts=4))
    assert not bool(r.reachable)
    assert float(r.pos_err) > 0.5


def test_safety_limit_lifts_tool_above_table():
    pts = np.array([[0, 0, 0.15], [0.02, 0, 0.15]])  # tool tip 15 cm below the flange along z
    kin = ik.make_arm_kinematics("ur5e", _base_pose(), pts)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # tool pointing down
    T[:3, 3] = [0.0, 0.0, 0.05]  # would put the tip 10 cm into the table
    cfg = ik.IKConfig(z_min=0.01, restarts=4)
    r = ik.solve_ik_jit(kin, jnp.asarray(T), None, cfg=cfg)
    assert bool(r.clamped)
    Tq = np.asarray(ik.flange_pose(kin, r.q))
    tip_z = (Tq[:3, :3] @ pts.T + Tq[:3, 3:]).T[:, 2]
    assert tip_z.min() > 0.01 - 1e-3
    np.testing.assert_allclose(Tq[2, 3], 0.16, atol=1e-3)


def test_trajectory_ik_stays_on_one_branch_through_a_pour():
    """The demonstrator's scoop of test scene trial_seed(0, 25): warm-started waypoint by
    waypoint from home, the pour drives the xArm 7's warm start into a joint limit and a restart
    of another branch takes over (one joint swings ~4.8 rad between two 5-fps waypoints, beyond
    the arm's ~3 rad/s). The trajectory solver then re-solves from the other branches at the
    first waypoint: every waypoint reached, no step above max_joint_step; FK of the solution
    checked against MuJoCo's own kinematics."""
    import dataclasses

    from dreamitate_jax import evaluate as ev
    from dreamitate_jax.sim import demonstrator as dm
    from dreamitate_jax.sim import execute as ex

    r = dm.run_demonstration("scooping", ev.trial_seed(0, 25), "test", cfg=dm.DemoConfig(fps=5.0, hand=False))
    T = jnp.asarray(np.asarray(r.T_world_tool[1:13]), jnp.float32)
    m = r.scene.compile()
    h = ex.arm_handles(m, r.scene)
    d = ex.initial_data(m, h)
    kin = h[0].kin
    q0 = jnp.asarray(d.qpos[list(h[0].qadr)], jnp.float32)
    cfg = ex.ExecConfig().ik
    one_branch = ik.solve_ik_trajectory(kin, T, q0, dataclasses.replace(cfg, max_joint_step=np.inf))
    assert np.abs(np.diff(np.asarray(one_branch.q), axis=0)).max() > 4.0  # the branch change
    sol = ik.solve_ik_trajectory(kin, T, q0, cfg)
    assert bool(np.all(np.asarray(sol.reachable)))
    assert np.abs(np.diff(np.asarray(sol.q), axis=0)).max() <= 2.2
    # vmapped beside a trajectory that needs no search (the branch loop runs on for one trial
    # only): each trial gets what it gets alone
    T_still = jnp.broadcast_to(T[:1], T.shape)
    both = jax.vmap(lambda tr: ik.solve_ik_trajectory(kin, tr, q0, cfg))(jnp.stack([T, T_still]))
    still = ik.solve_ik_trajectory(kin, T_still, q0, cfg)
    np.testing.assert_allclose(np.asarray(both.q[0]), np.asarray(sol.q), atol=1e-5)
    np.testing.assert_allclose(np.asarray(both.q[1]), np.asarray(still.q), atol=1e-5)
    assert np.abs(np.diff(np.asarray(still.q), axis=0)).max() < 1e-3
    site = m.site("tool_site").id
    for q, Tk in zip(np.asarray(sol.q), np.asarray(T)):
        d.qpos[list(h[0].qadr)] = q
        mujoco.mj_kinematics(m, d)
        assert np.linalg.norm(d.site_xpos[site] - Tk[:3, 3]) < 2e-3
