"""Scooping: object sets, metric, the scoop geometry, the drag headings the arm reaches; the
scripted expert through the xArm 7 transfers beans on a train and a test scene without touching a
wall or distractor; the same motion beside the bowl transfers none."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from dreamitate_jax.sim import execute as ex
from dreamitate_jax.sim import tools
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


def test_heading_window():
    lo_r, hi_r = so.HEADING_RANGE
    r = np.radians
    np.testing.assert_allclose(so.heading_window(r(-90), r(50)), (r(-140), r(-40)), atol=1e-12)
    np.testing.assert_allclose(so.heading_window(r(-30), r(50)), (r(-80), hi_r), atol=1e-12)  # clipped
    np.testing.assert_allclose(so.heading_window(r(10), r(50)), (r(-40), hi_r), atol=1e-12)  # partly reachable
    np.testing.assert_allclose(so.heading_window(r(60), r(50)), (hi_r - r(100), hi_r), atol=1e-12)  # none: nearest
    np.testing.assert_allclose(so.heading_window(r(170), r(50)), (lo_r, r(-140)), atol=1e-12)  # across +-180
    np.testing.assert_allclose(so.heading_window(r(-170), 0.0), (lo_r, lo_r), atol=1e-12)


def test_scoop_pose_puts_the_blade_tip_where_asked():
    tip = np.array([0.05, -0.02, 0.011])
    for heading, pitch, roll in ((0.3, 0.6, 0.0), (-2.0, -0.4, 2.2)):
        T = so.scoop_pose(tip, heading, pitch, roll)
        R = T[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert abs(np.linalg.det(R) - 1) < 1e-12
        z = R[:, 2]  # shaft -> far end: along the heading, tilted down by the pitch
        np.testing.assert_allclose(z, [np.cos(pitch) * np.cos(heading), np.cos(pitch) * np.sin(heading), -np.sin(pitch)],
                                   atol=1e-12)
        # the blade's centre at its far end, taken from the tool spec's blade box (independent
        # of the module's constant): (blade centre x, 0, far end z)
        blade = tools.tool_spec("scooper").collision[0]
        local = np.array([blade[1][0], 0.0, blade[1][2] + blade[2][2]])
        np.testing.assert_allclose(T[:3, :3] @ local + T[:3, 3], tip, atol=1e-12)


def _run_expert(m, sc, h, traj, probe=None):
    adr = [m.jnt_qposadr[m.joint(f"particle{i}_free").id] for i in range(so.N_PARTICLES)]
    d = ex.initial_data(m, h)
    for _ in range(300):  # let the pile settle
        mujoco.mj_step(m, d)
    out = ex.execute_c(m, d, h, traj[None], probe_c=probe)
    q = out[0]
    met = so.metric(jnp.asarray(np.stack([q[-1][a:a + 3] for a in adr])), sc.meta)
    return met, out


def test_expert_scoop_transfers_and_shifted_fails():
    for seed, split in ((1, "train"), (4, "test")):
        sc = so.make_scene(jax.random.PRNGKey(seed), split)
        m = sc.compile()
        h = ex.arm_handles(m, sc)
        traj = so.expert_trajectory(sc.meta)
        tool = [m.geom(f"tool_col{i}").id for i in range(4)]
        walls = [g for g in range(m.ngeom) if m.geom(g).name.startswith(("bowl_full_wall", "bowl_empty_wall", "distractor"))]
        good, (q, sols, hit) = _run_expert(m, sc, h, traj, probe=lambda mm, dd: ex.contact_c(mm, dd, tool, walls))
        assert bool(np.all(np.asarray(sols[0].reachable)))
        assert bool(good["success"]) and int(good["n_transferred"]) >= 1, (seed, split, good)
        assert not np.any(hit)  # the scooper never pushes into a bowl wall or a distractor (MuJoCo's contacts)
        lo, hi = so.HEADING_RANGE
        z = traj[0, :3, 2]
        assert lo - 1e-6 <= np.arctan2(z[1], z[0]) <= hi + 1e-6  # a heading the arm reaches
    bad_traj = traj.copy()
    bad_traj[:, 0, 3] += 0.15  # the same scoop 15 cm beside the full bowl
    bad, _ = _run_expert(m, sc, h, bad_traj)
    assert not bool(bad["success"])


def test_mjx_contact_cap_keeps_every_contact(monkeypatch):
    """MJX keeps the MAX_CONTACTS most penetrating contacts per condim group (scooping.OPTION_XML).
    During a scripted scoop MuJoCo C (which ignores the cap) never has more than half that many of
    one condim at once, and at its most crowded state every contact C finds is among MJX's capped
    contacts, at the same depth."""
    sc = so.make_scene(jax.random.PRNGKey(4), "test")
    m = sc.compile()
    h = ex.arm_handles(m, sc)
    most = {"n": -1}
    step = mujoco.mj_step

    def recording_step(mm, dd):
        step(mm, dd)
        dims = dd.contact.dim[:dd.ncon]
        worst = max((int((dims == c).sum()) for c in np.unique(dims)), default=0)
        assert worst <= so.MAX_CONTACTS // 2, worst
        if dd.ncon > most["n"]:
            most.update(n=dd.ncon, qpos=dd.qpos.copy())

    monkeypatch.setattr(mujoco, "mj_step", recording_step)
    met, _ = _run_expert(m, sc, h, so.expert_trajectory(sc.meta))
    monkeypatch.undo()
    assert bool(met["success"]) and most["n"] >= 20  # beans on the bowl's floor at least

    d = mujoco.MjData(m)
    d.qpos[:] = most["qpos"]
    mujoco.mj_forward(m, d)
    ref = {}
    for c in d.contact[:d.ncon]:
        pair = tuple(sorted((int(c.geom1), int(c.geom2))))
        ref[pair] = min(ref.get(pair, np.inf), float(c.dist))
    mx, dx = mjx.put_model(m, impl="jax"), mjx.put_data(m, d, impl="jax")
    con = jax.jit(lambda dx: mjx.collision(mx, mjx.kinematics(mx, dx))._impl.contact)(dx)
    dist, geom = np.asarray(con.dist), np.asarray(con.geom)
    assert dist.shape == (2 * so.MAX_CONTACTS,)  # two condim groups (beans' 6, the rest 3), capped
    got = {}
    for g, x in zip(geom.tolist(), dist.tolist()):
        pair = tuple(sorted(g))
        got[pair] = min(got.get(pair, np.inf), x)
    for pair, x in ref.items():
        assert pair in got, (pair, x)
        assert abs(got[pair] - x) < 2e-5, (pair, got[pair], x)


def test_bowl_hues_keep_away_from_the_scooper():
    """Every training and test bowl's hue (colorsys, from its RGB) is at least BOWL_HUE_MARGIN deg
    from the scooper's hue on the circle; the sets keep their sizes and share no colour; the free
    arcs match a brute-force scan of the circle, also for bands that wrap past 0 deg or merge."""
    import colorsys

    tool_h = 360.0 * colorsys.rgb_to_hsv(*tools.tool_spec("scooper").rgba[:3])[0]
    hues = {}
    for name, bowls in (("train", so.TRAIN_BOWLS), ("test", so.TEST_BOWLS)):
        h = np.array([360.0 * colorsys.rgb_to_hsv(*c)[0] for _, _, c in bowls])
        d = np.abs((h - tool_h + 180.0) % 360.0 - 180.0)
        assert d.min() >= so.BOWL_HUE_MARGIN - 0.5, (name, h, d)
        hues[name] = h
    assert len(hues["train"]) == 17 and len(hues["test"]) == 8
    assert not {tuple(c) for _, _, c in so.TRAIN_BOWLS} & {tuple(c) for _, _, c in so.TEST_BOWLS}
    grid = np.arange(0.0, 360.0, 0.25)
    for avoid, margin in (([129.2], 35.0), ([10.0, 350.0], 35.0), ([0.0], 10.0), ([100.0, 225.0], 35.0)):
        arcs = so._free_arcs(avoid, margin)
        free = np.min([np.abs((grid - a + 180.0) % 360.0 - 180.0) for a in avoid], 0) > margin
        got = np.zeros_like(free)
        for a, b in arcs:
            got |= ((grid / 360.0 - a) % 1.0) < (b - a)
        interior = np.min([np.abs(np.abs((grid - a + 180.0) % 360.0 - 180.0) - margin) for a in avoid], 0) > 0.3
        np.testing.assert_array_equal(got[interior], free[interior])
