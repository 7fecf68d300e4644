"""vmap over 64 trials (4 scene states x 16 trajectories) equals a Python loop over single
trials; IK residuals and the safety flag come back per waypoint."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from dreamitate_jax.sim import execute as ex
from dreamitate_jax.sim import ik
from dreamitate_jax.sim.tasks import push_shape as ps


def test_vmap_equals_loop():
    scs = [ps.make_scene(jax.random.PRNGKey(i), "train", shape="L") for i in range(4)]
    mj = scs[0].compile()
    h = ex.arm_handles(mj, scs[0])
    adr = mj.jnt_qposadr[mj.joint("shape_free").id]
    datas = []
    for sc in scs:
        d = ex.initial_data(mj, h)
        x, y, yaw = sc.meta["start"]
        d.qpos[adr:adr + 7] = [x, y, ps.THICKNESS / 2 + 1e-4, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        mujoco.mj_forward(mj, d)
        datas.append(mjx.put_data(mj, d, impl="jax"))
    mx = ex.put_scene(mj)
    # 16 short trajectories per scene: tool down, above the table, random offsets
    rng = np.random.default_rng(0)
    trajs = []
    for _ in range(64):
        T = np.tile(np.eye(4), (3, 1, 1))
        T[:, :3, :3] = ps.TOOL_DOWN
        T[:, :3, 3] = rng.uniform([-0.15, -0.1, 0.2], [0.15, 0.1, 0.3]) + np.linspace(0, 0.02, 3)[:, None]
        trajs.append(T[None])
    trajs = jnp.asarray(np.stack(trajs), jnp.float32)  # (64, 1, 3, 4, 4)
    d0 = jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *[datas[i // 16] for i in range(64)])
    cfg = ex.ExecConfig(waypoint_hz=50.0, settle_s=0.0, approach_s=0.02, ik=ik.IKConfig(iterations=30, restarts=0))
    run = ex.make_executor(h, mj.opt.timestep, cfg)

    def trial(d, tr):
        r = run(mx, d, tr)
        pose = ps.object_pose(r.data.qpos[adr:adr + 7])
        return r.data.qpos, r.ik_pos_err, ps.silhouette(scs[0].meta["boxes"], pose, scs[0].rig, 1, stride=8).sum()

    qv, ev, sv = ex.jit_mjx(jax.vmap(trial))(d0, trajs)
    single = ex.jit_mjx(trial)
    # the trials are sliced on the host (d0 is numpy): indexing device arrays eagerly compiles a
    # gather per leaf shape (~140 tiny programs); ``single`` sees the same shapes and dtypes
    trajs_np = np.asarray(trajs)
    for i in range(64):
        q1, e1, s1 = single(jax.tree_util.tree_map(lambda a: a[i], d0), trajs_np[i])
        np.testing.assert_allclose(np.asarray(qv[i]), np.asarray(q1), atol=2e-5)
        np.testing.assert_allclose(np.asarray(ev[i]), np.asarray(e1), atol=1e-6)
        assert float(sv[i]) == float(s1)
    # the arm actually moved towards the targets (30 physics steps = 60 ms per trial)
    q_arm = np.asarray(qv)[:, list(h[0].qadr)]
    assert np.abs(q_arm - np.asarray(h[0].kin.home)).max() > 1e-3


def test_servo_targets_spline_through_the_waypoints():
    """The cubic targets pass through every knot, are C1 there, and the Catmull-Rom velocities
    are exact for a quadratic motion; the linear targets are the straight segments."""
    dt, n_first, n_sub = 0.002, 50, 20
    h = np.array([n_first] + [n_sub] * 5) * dt
    t = np.concatenate([[0.0], np.cumsum(h)])  # knot times
    a, b = np.array([0.3, -1.2]), np.array([0.5, 0.1])
    q = a[None] * t[:, None] ** 2 + b[None] * t[:, None] + 0.2  # (7, 2)
    v = ex.knot_velocities(q, h)
    np.testing.assert_allclose(v[0], 0.0)
    np.testing.assert_allclose(v[-1], 0.0)
    np.testing.assert_allclose(v[2:-1], (2 * a[None] * t[2:-1, None] + b[None]), atol=1e-9)  # exact for quadratics
    np.testing.assert_allclose(v[1], (q[2] - q[1]) / h[1])
    steps = [n_first] + [n_sub] * 5
    c = ex.servo_targets(q, steps, dt)
    ends = np.cumsum(steps) - 1
    np.testing.assert_allclose(c[ends], q[1:], atol=1e-12)
    # C1: the slope jump across a knot shrinks with the step (O(dt)); the linear one's does not
    def jumps(interp, k):
        cc = ex.servo_targets(q, [n * k for n in steps], dt / k, interp=interp)
        dq, ee = np.diff(cc, axis=0) / (dt / k), np.cumsum([n * k for n in steps])[:-1] - 1
        return np.array([np.abs(dq[e] - dq[e - 1]).max() for e in ee])
    np.testing.assert_allclose(jumps("cubic", 2) / jumps("cubic", 1), 0.5, atol=0.05)
    np.testing.assert_allclose(jumps("linear", 2) / jumps("linear", 1), 1.0, atol=0.05)
    lin = ex.servo_targets(q, steps, dt, interp="linear")
    seg = np.repeat(np.arange(6), steps)
    s = np.concatenate([(np.arange(n) + 1.0) / n for n in steps])[:, None]
    np.testing.assert_allclose(lin, q[seg] + s * (q[seg + 1] - q[seg]), atol=1e-12)
    # feed-forward: (kv / kp) times the spline's own velocity; the JAX version is the same function
    kp, kv = np.array([2000.0, 500.0]), np.array([200.0, 30.0])
    ff = ex.servo_targets(q, steps, dt, kp, kv)
    qd = (ff - c) / (kv / kp)
    # segments 2-4 have exact tangents at both ends: there the spline is the quadratic itself
    i = np.arange(ends[1] + 1, ends[4] + 1)
    ts = (i + 1) * dt
    np.testing.assert_allclose(c[i], a[None] * ts[:, None] ** 2 + b[None] * ts[:, None] + 0.2, atol=1e-12)
    np.testing.assert_allclose(qd[i], 2 * a[None] * ts[:, None] + b[None], atol=1e-9)
    np.testing.assert_allclose(np.asarray(jax.jit(lambda x: ex.servo_targets(x, steps, dt, kp, kv))(jnp.asarray(q, jnp.float32))),
                               ff, atol=1e-5)


def test_velocity_feed_forward_removes_the_servo_lag():
    """A 20 cm sideways sweep in 1 s (6 waypoints per second): with velocity feed-forward the
    UR5e's flange stays within a few millimetres of the spline, without it about kv / kp = 0.1 s
    (~2 cm) behind; the gains come from the model's <position> servos."""
    sc = ps.make_scene(jax.random.PRNGKey(0), "train", shape="L")
    mj = sc.compile()
    h = ex.arm_handles(mj, sc)
    kp, kv = ex.servo_gains(mj, h[0].ctrladr)
    np.testing.assert_allclose(kv / kp, [0.1, 0.1, 0.06, 0.06, 0.06, 0.06])
    T = np.tile(np.eye(4), (7, 1, 1))
    T[:, :3, :3] = ps.TOOL_DOWN
    T[:, :3, 3] = np.stack([np.linspace(-0.1, 0.1, 7), np.zeros(7), np.full(7, 0.12)], -1)
    fk = jax.jit(jax.vmap(lambda q: ik.flange_pose(h[0].kin, q)))
    errs = {}
    for ff in (True, False):
        cfg = ex.ExecConfig(waypoint_hz=6.0, velocity_ff=ff, settle_s=0.0)
        d = ex.initial_data(mj, h)
        sols = ex._ik_traj_jit(h[0].kin, jnp.asarray(T, jnp.float32), jnp.asarray(d.qpos[list(h[0].qadr)], jnp.float32), cfg=cfg.ik)
        q_knots = np.concatenate([d.qpos[list(h[0].qadr)][None], np.asarray(sols.q, np.float64)])
        n_sub = int(round(1.0 / (cfg.waypoint_hz * mj.opt.timestep)))  # as the executor schedules it
        steps = [int(round(cfg.approach_s / mj.opt.timestep))] + [n_sub] * 6
        ref = ex.servo_targets(q_knots, steps, mj.opt.timestep)
        ctrl = ex.servo_targets(q_knots, steps, mj.opt.timestep, kp if ff else None, kv)
        q_act, q_ref = [], []
        for i, c in enumerate(ctrl):
            d.ctrl[list(h[0].ctrladr)] = c
            mujoco.mj_step(mj, d)
            if i >= steps[0] + steps[1]:  # in the sweep
                q_act.append(d.qpos[list(h[0].qadr)].copy())
                q_ref.append(ref[i])
        # the flange of the servoed and of the planned joints, all sweep steps in one jitted call
        fa, fr = (fk(jnp.asarray(np.stack(q), jnp.float32)) for q in (q_act, q_ref))
        errs[ff] = float(np.median(np.linalg.norm(np.asarray(fa[:, :3, 3] - fr[:, :3, 3]), axis=-1)))
    assert errs[True] < 3e-3 < 1e-2 < errs[False], errs


def test_servo_gains_reject_other_actuators():
    m = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body><joint name="j"/><geom size=".1"/></body></worldbody>'
        '<actuator><motor joint="j"/><position joint="j" kp="10" kv="2"/></actuator></mujoco>')
    kp, kv = ex.servo_gains(m, [1])
    assert kp[0] == 10.0 and kv[0] == 2.0
    import pytest

    with pytest.raises(ValueError, match="position"):
        ex.servo_gains(m, [0])


def test_jit_mjx_kinematics_match_mujoco_c():
    """MJX programs jitted with :func:`execute.jit_mjx` (on a CPU: without XLA's CPU fusion
    emitters) compute MuJoCo's kinematics: body positions and orientations of 8 random arm
    postures and shape poses equal C MuJoCo's ``mj_kinematics``."""
    from mujoco.mjx._src import smooth

    assert ex.mjx_compiler_options("cpu") == {"xla_cpu_use_fusion_emitters": False}
    assert ex.mjx_compiler_options("gpu") is None
    sc = ps.make_scene(jax.random.PRNGKey(0), "train", shape="L")
    mj = sc.compile()
    h = ex.arm_handles(mj, sc)
    adr = mj.jnt_qposadr[mj.joint("shape_free").id]
    rng = np.random.default_rng(1)
    d = ex.initial_data(mj, h)
    qs = np.tile(d.qpos, (8, 1))
    qs[:, list(h[0].qadr)] += rng.uniform(-0.5, 0.5, (8, len(h[0].qadr)))
    qs[:, adr:adr + 3] += rng.uniform(-0.1, 0.1, (8, 3))
    quat = rng.normal(size=(8, 4))
    qs[:, adr + 3:adr + 7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    mx = ex.put_scene(mj)
    dx = mjx.put_data(mj, d, impl="jax")
    kin = ex.jit_mjx(jax.vmap(lambda q: smooth.kinematics(mx, dx.replace(qpos=q))))(jnp.asarray(qs, jnp.float32))
    for i in range(8):
        d.qpos[:] = qs[i]
        mujoco.mj_kinematics(mj, d)
        np.testing.assert_allclose(np.asarray(kin.xpos[i]), d.xpos, atol=2e-5)
        np.testing.assert_allclose(np.abs(np.sum(np.asarray(kin.xquat[i]) * d.xquat, -1)), 1.0, atol=2e-5)
