"""The evaluation harness on the paper's three success-rate tasks (rotation, scooping, sweeping):
a perfect tracker hands the policy the demonstrator's own tool trajectory (both grippers for
the bimanual rotation); the harness executes it and scores it. Reference: the same plan
executed directly with C MuJoCo and scored with the task's metric functions (for rotation the
contacts come from MuJoCo's contact list *during* the stepping, ``execute_c``'s probe, where the
harness recomputes them from the recorded states)."""
import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from dreamitate_jax import evaluate as ev
from dreamitate_jax.data.clips import N_VIEW_FRAMES, task_spec
from dreamitate_jax.policy import dreamitate as dp
from dreamitate_jax.sim import demonstrator as dm
from dreamitate_jax.sim import execute as ex
from dreamitate_jax.sim.tasks import push_shape as ps
from dreamitate_jax.sim.tasks import rotation as ro
from dreamitate_jax.sim.tasks import scooping as so
from dreamitate_jax.sim.tasks import sweeping as sw
from dreamitate_jax.tracking.track import TrackResult

W, H = 96, 56  # model size (nothing is generated); observations at twice that
SEED = 0


def _demo_traj(task):
    """The demonstrator's tool poses at the clip's frames 1..12 (world; (12, 4, 4) or (12, K, 4, 4))."""
    r = dm.run_demonstration(task, ev.trial_seed(SEED, 0), "test", cfg=dm.DemoConfig(fps=task_spec(task).fps, hand=False))
    assert r.success
    T = np.asarray(r.T_world_tool, np.float64)
    # a 2-s clip at 6 fps records frames 0..11; its 12th tool frame holds the last pose (the
    # motion ends before it), as the replay experiment pads it
    return np.concatenate([T[1:], T[-1:]], 0)[:N_VIEW_FRAMES]


class _Truth:
    def __init__(self, T_world, n_tools):
        self.T, self.n = T_world, n_tools

    def __call__(self, f1, f2, rig, bg1, bg2):
        T_c1 = np.linalg.inv(np.asarray(rig.T_world_cam1, np.float64)) @ self.T  # broadcasts over tools
        n = len(T_c1)
        one = lambda T: TrackResult(T, T, T, T, np.full(n, 0.9), np.full((n, 2), 0.9), np.ones((n, 2), bool),
                                    np.ones(n, bool))
        return one(T_c1) if self.n == 1 else tuple(one(T_c1[:, k]) for k in range(self.n))


def _reference(task, sc, T_plan):
    """Execute ``T_plan`` (as the harness stored it) with C MuJoCo; the task metric of the result."""
    m = sc.compile()
    h = ex.arm_handles(m, sc)
    d = ex.initial_data(m, h)
    trajs = np.swapaxes(T_plan[:, None] if T_plan.ndim == 3 else T_plan, 0, 1)
    cfg = ex.ExecConfig(waypoint_hz=task_spec(task).fps)
    if task == "rotation":
        obj = [g for g in range(m.ngeom) if m.geom_bodyid[g] == m.body("object").id]
        pads = [[g for g in range(m.ngeom) if m.geom(g).name.startswith(f"{p}tool_col")] for p in ("left_", "right_")]
        adr = m.jnt_qposadr[m.joint("object_free").id]
        yaw0 = float(ps.yaw_from_quat(jnp.asarray(d.qpos[adr + 3:adr + 7])))
        scratch = mujoco.MjData(m)

        def touching(mm, dd):
            # after mj_step, dd.contact belongs to the state *before* the step: the contacts of
            # the live state come from a forward pass on a copy of it (the stepping is untouched)
            scratch.qpos[:], scratch.qvel[:] = dd.qpos, dd.qvel
            mujoco.mj_forward(mm, scratch)
            return np.array([ex.touching_c(mm, scratch, pads[0], obj), ex.touching_c(mm, scratch, pads[1], obj)])

        q, _, pr = ex.execute_c(m, d, h, trajs, cfg, probe_c=touching)
        pr = np.concatenate([pr, touching(m, d)[None]], 0)  # the probe runs after each motion segment; + at rest
        yaws = np.concatenate([[yaw0], np.asarray(ps.yaw_from_quat(jnp.asarray(q[:, adr + 3:adr + 7])))])
        met = ro.metric(jnp.asarray(yaws), jnp.asarray(pr[:, 0]), jnp.asarray(pr[:, 1]))
        return bool(met["success"]), dict(turn_deg=float(met["turn_deg"]))
    q, _ = ex.execute_c(m, d, h, trajs, cfg)
    if task == "sweeping":
        adr = [m.jnt_qposadr[m.joint(f"particle{i}_free").id] for i in range(sw.MAX_PARTICLES)]
        met = sw.metric(sw.particle_positions(jnp.asarray(q[-1]), adr), sc.meta["target"], sc.meta["n_particles"])
        return bool(met["success"]), dict(min_dist_m=float(met["min_dist"]))
    adr = [m.jnt_qposadr[m.joint(f"particle{i}_free").id] for i in range(so.N_PARTICLES)]
    p = np.stack([q[-1][a:a + 3] for a in adr])
    met = so.metric(jnp.asarray(p), sc.meta)
    return bool(met["success"]), dict(n_transferred=float(met["n_transferred"]))


@pytest.mark.parametrize("task", ["sweeping", "scooping", "rotation"])
def test_success_task_with_the_demonstrators_trajectory(task, tmp_path):
    adapter = ev.task_adapter(task)
    T = _demo_traj(task)
    K = len(adapter.tools)
    assert T.shape == ((N_VIEW_FRAMES, 4, 4) if K == 1 else (N_VIEW_FRAMES, K, 4, 4))
    gen = []

    def generate_fn(im1, im2, keys):
        gen.append(len(im1))
        return np.zeros((len(im1), 25, H, W, 3), np.uint8)

    cfg = dp.PolicyConfig(width=W, height=H, samples=1, tool=adapter.tool, fps=float(task_spec(task).fps),
                          **adapter.plan_limits)
    assert cfg.tools == adapter.tools
    policy = dp.DreamitatePolicy(cfg, generate_fn, _Truth(T, K))
    ecfg = ev.EvalConfig(task=task, trials=1, seed=SEED, backend="c", figures=1, videos=1, progress=False)
    assert (ecfg.resolved().samples, ecfg.resolved().chunks, ev.EvalConfig(task=task).resolved().trials) == (1, 1, 40)
    res = ev.evaluate(policy, ecfg, tmp_path, log=lambda *a: None)
    assert gen == [1] and res["plans"] == 1 and res["flagged_plans"] == 0

    z = np.load(tmp_path / "trials" / "trial_00000.npz")
    T_plan = z["r0_c0_T_world_tool"]
    assert T_plan.shape == T.shape and bool(z["r0_c0_usable"])
    np.testing.assert_allclose(T_plan, T, atol=1e-5)  # through camera 1 and back
    ok, ref = _reference(task, adapter.make_scene(dm.scene_key(ev.trial_seed(SEED, 0)), "test", None), T_plan)
    rec = json.loads((tmp_path / "trials" / "trial_00000.json").read_text())
    chunk = rec["rollouts"][0]["chunks"][0]
    assert bool(chunk["success"]) == ok and rec["success"] == float(ok)
    for k, v in ref.items():
        assert chunk[k] == pytest.approx(v, abs=1e-6), (k, chunk[k], v)
    assert ok  # the demonstrator's own trajectory does the task on the robot (experiments/RESULTS.md: replay)
    assert rec["start"]["success"] == 0.0
    assert res["success_rate"] == 1.0 and res["successes"] == 1 and res["trials"] == 1
    assert res["paper"]["trials"] == 40 and 0 < res["paper"]["success_rate"] < 1
    assert (tmp_path / "figures" / "trial_00000.png").is_file() and (tmp_path / "videos" / "trial_00000.mp4").is_file()
    # a flagged plan (one tool lost) is never executed; the trial fails with the state untouched
    lost = _Truth(T, K)

    def broken(*a):
        out = lost(*a)
        outs = list(out) if K > 1 else [out]
        outs[-1] = outs[-1]._replace(valid=np.zeros(N_VIEW_FRAMES, bool))
        return tuple(outs) if K > 1 else outs[0]

    logs = []
    res2 = ev.evaluate(dp.DreamitatePolicy(cfg, generate_fn, broken),
                       ev.EvalConfig(task=task, trials=1, seed=SEED, backend="c", resample=1, figures=0, videos=0,
                                     progress=False), tmp_path / "flagged", log=logs.append)
    assert res2["skipped_plans"] == 1 and res2["successes"] == 0
    assert [m.split(";")[0] for m in logs if ", chunk " in m] == [
        "[evaluate] trial 0, chunk 1/1: 1 plans, 1 flagged, 1 re-sampled, 1 skipped"]
    reason = res2["flagged"][0]["reason"]
    assert "0 of 12 frames valid" in reason and (K == 1 or reason.startswith(adapter.tools[-1] + ":"))


def test_task_registry():
    assert sorted(ev.TASK_ADAPTERS) == ["push_shape", "rotation", "scooping", "sweeping"]
    assert ev.task_adapter("push-shape").tool == "pusher"
    assert ev.task_adapter("rotation").tool == "gripper_left+gripper_right"
    with pytest.raises(ValueError, match="unknown task"):
        ev.task_adapter("juggling")
    with pytest.raises(ValueError, match="unknown tool"):
        dp.PolicyConfig(tool="gripper_left+spoon")
    with pytest.raises(ValueError, match=r"\(T, 2, 4, 4\)"):
        ev.arm_trajectories(np.zeros((12, 4, 4)), 2)


def test_baseline_plans_both_grippers():
    """The Diffusion Policy's plan for two tools: its actions (9 per tool and frame) decode into a
    (samples, T, 2, 4, 4) world trajectory the harness executes; a model for one tool is refused."""
    from dreamitate_jax.camera import StereoRig
    from dreamitate_jax.policy import diffusion_policy as dpol

    cfg = dpol.DPConfig.small(n_tools=2)
    sc = ro.make_scene(dm.scene_key(ev.trial_seed(SEED, 0)), "test")
    T_world = np.swapaxes(ro.expert_trajectory(sc.meta), 0, 1)[:cfg.horizon]  # (12, 2, 4, 4)
    rig = StereoRig.paper_default().crop_resize(2 * cfg.width, 2 * cfg.height)
    T_c1 = np.linalg.inv(np.asarray(rig.T_world_cam1, np.float64)) @ T_world
    acts = np.asarray(dpol.encode_poses(jnp.asarray(T_c1[None], jnp.float32)))  # (1, 12, 18)
    assert acts.shape == (1, cfg.horizon, 18)
    nz = dpol.Normalizer.fit(np.concatenate([acts, acts + 0.05]))
    adapter = ev.task_adapter("rotation")
    pol = dpol.DiffusionPolicy.from_parts(cfg, None, nz, tool=adapter.tool, fps=6.0, **adapter.plan_limits)
    a_n = np.asarray(nz.normalize(jnp.asarray(acts)))[0]
    object.__setattr__(pol, "_sample", lambda params, ims, ks: jnp.broadcast_to(a_n, (len(ims),) + a_n.shape))
    img = np.zeros((2 * cfg.height, 2 * cfg.width, 3), np.uint8)
    plan = pol.act(dp.StereoObs(img, img, rig), np.asarray(jax.random.PRNGKey(0)), samples=2)
    assert plan.T_world_tool.shape == (2, cfg.horizon, 2, 4, 4) and plan.valid.shape == (2, cfg.horizon, 2)
    assert plan.usable.all(), plan.reason
    np.testing.assert_allclose(plan.T_world_tool[1], T_world, atol=2e-4)
    np.testing.assert_allclose(ev.arm_trajectories(plan.T_world_tool[0], 2), np.swapaxes(T_world, 0, 1), atol=2e-4)
    with pytest.raises(ValueError, match="predicts 1 tool"):
        dpol.DiffusionPolicy.from_parts(dpol.DPConfig.small(), None, nz, tool=adapter.tool)
