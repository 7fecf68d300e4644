"""Sweeping: scene sets, metric, scripted sweep succeeds and a perturbed one fails (C MuJoCo)."""

import jax
import jax.numpy as jnp
import numpy as np

from dreamitate_jax.sim import execute as ex
from dreamitate_jax.sim.tasks import sweeping as sw


def test_scene_contents():
    for split in ("train", "test"):
        for i in range(4):
            sc = sw.make_scene(jax.random.PRNGKey(i), split)
            m = sc.compile()
            assert 2 <= sc.meta["n_particles"] <= 4
            assert sum(m.body(b).name.startswith("distractor") for b in range(m.nbody)) == 5
            assert m.body("target").id > 0
            pool = np.array(sw.TRAIN_COLOURS if split == "train" else sw.TEST_COLOURS)
            for k in range(sc.meta["n_particles"]):
                c = m.geom_rgba[m.geom(f"particle{k}").id][:3]
                assert np.abs(pool - c).max(1).min() < 1e-3
    assert not {tuple(c) for c in sw.TRAIN_COLOURS} & {tuple(c) for c in sw.TEST_COLOURS}


def test_metric_threshold():
    parts = jnp.array([[0.1, 0.0], [0.0, 0.049], [0.0, 0.0], [0.0, 0.0]])
    r = sw.metric(parts, jnp.zeros(2), 2)  # particle 1 is 49 mm away, particles 2-3 inactive
    assert bool(r["success"]) and abs(float(r["min_dist"]) - 0.049) < 1e-6
    r = sw.metric(parts.at[1].set(jnp.array([0.0, 0.051])), jnp.zeros(2), 2)
    assert not bool(r["success"])


def test_expert_sweep_succeeds_and_perturbed_fails():
    sc = sw.make_scene(jax.random.PRNGKey(1), "test")
    m = sc.compile()
    h = ex.arm_handles(m, sc)
    adr = [m.jnt_qposadr[m.joint(f"particle{i}_free").id] for i in range(sw.MAX_PARTICLES)]
    traj = sw.expert_trajectory(sc.meta)

    def run(tr):
        d = ex.initial_data(m, h)
        q, _ = ex.execute_c(m, d, h, tr[None])
        return sw.metric(sw.particle_positions(jnp.asarray(q[-1]), adr), sc.meta["target"], sc.meta["n_particles"])

    good = run(traj)
    bad_traj = traj.copy()
    bad_traj[:, 1, 3] += 0.12  # same sweep shifted 12 cm
    bad = run(bad_traj)
    assert bool(good["success"]) and float(good["min_dist"]) < 0.03
    assert not bool(bad["success"])
