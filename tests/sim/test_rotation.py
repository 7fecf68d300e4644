"""Rotation: object sets, metric; the scripted bimanual turn succeeds through the two xArm 7s,
the same grasp turned clockwise fails, and turning with one hand (the other pad short of the
object) fails the both-in-contact criterion."""

import jax
import jax.numpy as jnp
import numpy as np

from dreamitate_jax.sim import execute as ex
from dreamitate_jax.sim.tasks import push_shape as ps
from dreamitate_jax.sim.tasks import rotation as ro


def test_object_sets():
    assert len(ro.TRAIN_OBJECTS) == 31 and len(ro.TEST_OBJECTS) == 10
    sig = lambda o: (o["kind"], tuple(np.round(np.concatenate([np.ravel(p[1]) for p in o["parts"]] +
                                                                [np.ravel(p[2]) for p in o["parts"]]), 4)))
    assert not {sig(o) for o in ro.TRAIN_OBJECTS} & {sig(o) for o in ro.TEST_OBJECTS}
    for split in ("train", "test"):
        sc = ro.make_scene(jax.random.PRNGKey(3), split)
        m = sc.compile()
        assert m.nu == 14 and sc.meta["object"].startswith(split)


def test_metric():
    yaw = jnp.radians(jnp.array([10.0, 10.0, 20.0, 30.0, 40.0, 40.0]))
    both = jnp.array([True, True, True, True, False])
    r = ro.metric(yaw, both, both)
    assert bool(r["success"]) and abs(float(r["turn_deg"]) - 30.0) < 1e-4
    r = ro.metric(yaw, both.at[2].set(False), both)  # lost contact while turning
    assert not bool(r["success"]) and not bool(r["kept_contact"])
    r = ro.metric(-yaw, both, both)  # clockwise
    assert not bool(r["success"])
    r = ro.metric(jnp.radians(jnp.array([170.0, -175.0, -160.0])), jnp.array([True, True]), jnp.array([True, True]))
    assert abs(float(r["turn_deg"]) - 30.0) < 1e-4  # across the +-180 deg wrap
    # letting go in the last moving segment (the pads open while the object still turns a
    # little): kept; losing the contact before it: not
    yaw2 = jnp.radians(jnp.array([0.0, 0.0, 10.0, 20.0, 30.0, 31.0, 31.0]))
    held = jnp.array([True, True, True, True, False, False])
    assert bool(ro.metric(yaw2, held, held)["success"])
    assert not bool(ro.metric(yaw2, held.at[3].set(False), held)["kept_contact"])
    assert not bool(ro.metric(yaw2, held, held.at[2].set(False))["kept_contact"])
    # one moving segment: the object must be held at its start
    yaw1 = jnp.radians(jnp.array([0.0, 0.0, 30.0, 30.0]))
    assert bool(ro.metric(yaw1, jnp.array([True, False, False]), jnp.array([True, False, False]))["success"])
    assert not bool(ro.metric(yaw1, jnp.array([False, True, True]), jnp.array([True, True, True]))["kept_contact"])
    # batched: the same answers row by row
    Y = jnp.stack([yaw2, yaw2])
    L = jnp.stack([held, held.at[3].set(False)])
    np.testing.assert_array_equal(np.asarray(ro.metric(Y, L, jnp.stack([held, held]))["kept_contact"]), [True, False])


def test_expert_turns_and_perturbed_experts_fail():
    sc = ro.make_scene(jax.random.PRNGKey(2), "train")
    m = sc.compile()
    h = ex.arm_handles(m, sc)
    obj = [g for g in range(m.ngeom) if m.geom(g).name.startswith("object")]
    gl, gr = [m.geom("left_tool_col0").id], [m.geom("right_tool_col0").id]
    adr = m.jnt_qposadr[m.joint("object_free").id]

    def run(traj):
        d = ex.initial_data(m, h)
        q, sols, pr = ex.execute_c(m, d, h, traj, probe_c=lambda mm, dd: np.array(
            [ex.contact_c(mm, dd, gl, obj), ex.contact_c(mm, dd, gr, obj)]))
        assert all(bool(np.all(s.reachable)) for s in sols)
        yaws = np.concatenate([[sc.meta["start"][2]], np.asarray(ps.yaw_from_quat(jnp.asarray(q[:-1, adr + 3:adr + 7])))])
        return ro.metric(jnp.asarray(yaws), jnp.asarray(pr[:, 0]), jnp.asarray(pr[:, 1]))

    good = run(ro.expert_trajectory(sc.meta))
    assert bool(good["success"]) and abs(float(good["turn_deg"]) - 45.0) < 5.0  # the object follows the pads
    # clockwise: the same grasp, the turn the wrong way (fails by ~70 deg of margin)
    cw = run(ro.expert_trajectory(sc.meta, turn_deg=-45.0))
    assert not bool(cw["success"]) and float(cw["turn_deg"]) < -30.0 and bool(cw["kept_contact"])
    # one hand: the right pad stops 30 mm short of the object, the left pushes and turns alone
    one = run(ro.expert_trajectory(sc.meta, squeeze_right=-0.03))
    assert not bool(one["success"]) and not bool(one["kept_contact"])
