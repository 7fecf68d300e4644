"""Scooping: object sets, metric, a scripted scoop transfers beans; the same motion beside the
bowl transfers none."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from dreamitate_jax.sim import execute as ex
from dreamitate_jax.sim.tasks import scooping as so


def test_sets_and_scene():
    assert len(so.TRAIN_BOWLS) == 17 and len(so.TEST_BOWLS) == 8
    assert not set(so.TRAIN_BOWLS) & set(so.TEST_BOWLS)  # (radius, height, colour): no shared bowl
    assert len(so.TRAIN_COLOURS) == 8 and len(so.TEST_COLOURS) == 4
    assert not set(so.TRAIN_COLOURS) & set(so.TEST_COLOURS)
    for split, n_dis in (("train", 1), ("test", 5)):
        sc = so.make_scene(jax.random.PRNGKey(0), split)
        m = sc.compile()
        assert sum(m.body(b).name.startswith("distractor") for b in range(m.nbody)) == n_dis
        assert sum(m.body(b).name.startswith("particle") for b in range(m.nbody)) == so.N_PARTICLES


def test_metric():
    meta = dict(empty=np.array([0.1, 0.0]), r_empty=0.06, h_empty=0.03)
    p = jnp.array([[0.1, 0.05, 0.02], [0.3, 0.0, 0.01]])
    assert bool(so.metric(p, meta)["success"])
    assert not bool(so.metric(p.at[0, 1].set(0.07), meta)["success"])  # outside the rim radius
    assert not bool(so.metric(p.at[0, 2].set(0.2), meta)["success"])  # above the bowl


def test_expert_scoop_transfers_and_shifted_fails():
    sc = so.make_scene(jax.random.PRNGKey(1), "train")
    m = sc.compile()
    h = ex.arm_handles(m, sc)
    adr = [m.jnt_qposadr[m.joint(f"particle{i}_free").id] for i in range(so.N_PARTICLES)]
    traj = so.expert_trajectory(sc.meta)

    def run(tr):
        d = ex.initial_data(m, h)
        for _ in range(300):  # let the pile settle
            mujoco.mj_step(m, d)
        q, _ = ex.execute_c(m, d, h, tr[None])
        return so.metric(jnp.asarray(np.stack([q[-1][a:a + 3] for a in adr])), sc.meta)

    good = run(traj)
    assert bool(good["success"]) and int(good["n_transferred"]) >= 2
    bad_traj = traj.copy()
    bad_traj[:, 0, 3] += 0.15  # the same scoop 15 cm beside the full bowl
    assert not bool(run(bad_traj)["success"])
