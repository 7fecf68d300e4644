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

    qv, ev, sv = jax.jit(jax.vmap(trial))(d0, trajs)
    single = jax.jit(trial)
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
