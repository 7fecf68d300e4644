"""The evaluation harness: the observation hides the robot, the target overlay, task
registry errors, and the closed loop's bookkeeping (scenes from seeds, re-planning with the
arm sent home, scoring, reruns) against a plain script of the same physics."""
import json

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from dreamitate_jax import evaluate as ev
from dreamitate_jax.camera import StereoRig
from dreamitate_jax.policy import dreamitate as dp
from dreamitate_jax.sim import execute as ex
from dreamitate_jax.sim import render
from dreamitate_jax.sim.demonstrator import scene_key
from dreamitate_jax.sim.tasks import push_shape as ps
from dreamitate_jax.tracking.track import TrackResult

W, H = 192, 112


def _scene(i=0, seed=0, size=(W, H)):
    rig = StereoRig.paper_default().crop_resize(*size)
    return ps.make_scene(scene_key(ev.trial_seed(seed, i)), "test", rig=rig)


def test_observation_hides_the_arm():
    sc = _scene()
    m = sc.compile()
    m_obs = sc.compile()
    hidden = ev.hide_arm_geoms(m_obs, sc)
    shape_ids = [m.geom(f"shape_box{i}").id for i in range(ps.MAX_BOXES)]
    assert set(hidden) & set(shape_ids) == set()
    assert m.geom("tool_vis0").id in hidden and m.geom("pedestal").id in hidden
    assert m.geom("table").id not in hidden
    h = ex.arm_handles(m, sc)
    d = ex.initial_data(m, h)
    # a posture reaching over the table, so the arm is in both views of the full model
    d.qpos[list(h[0].qadr)] = [-1.2, -1.2, 1.5, -1.8, -1.571, 0.0]
    mujoco.mj_forward(m, d)
    with render.Renderer(m, W, H) as r:
        full = [r.render(d, c, rgb=False, depth=False, seg=True)["seg"] for c in ("cam1", "cam2")]
    with render.Renderer(m_obs, W, H) as r:
        obs = [r.render(d, c, rgb=False, depth=False, seg=True)["seg"] for c in ("cam1", "cam2")]
    seen_full = sum(int(np.isin(s, hidden).sum()) for s in full)
    assert seen_full > 50  # the arm is in view without hiding
    assert all(int(np.isin(s, hidden).sum()) == 0 for s in obs)
    # the shape is still seen (where the arm does not cover it in the full render, the same pixels)
    for sf, so in zip(full, obs):
        vis = np.isin(sf, shape_ids)
        assert vis.sum() > 0 and np.all(np.isin(so[vis], shape_ids))


def test_target_overlay_blends_grey_inside_the_target_only():
    sc = _scene()
    img = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    out = ev.push_target_overlay(img, sc, sc.rig, 1)
    m = np.asarray(ps.silhouette(sc.meta["boxes"], np.asarray(sc.meta["target"], np.float32), sc.rig, 1, stride=1)) > 0.5
    assert m.sum() > 20
    np.testing.assert_array_equal(out[~m], img[~m])
    np.testing.assert_allclose(out[m].astype(float), np.round(0.5 * img[m] + 64.0), atol=0.5)


def _true_traj(sc):
    T = ps.expert_trajectory(sc.meta, hz=3.0, push_speed=0.1)[:12]
    return np.concatenate([T, np.repeat(T[-1:], 12 - len(T), 0)], 0)


class _TruthTracker:
    """A 'perfect tracker' for harness tests: returns the scene's true push, in camera 1."""

    def __init__(self, sc):
        self.calls = 0
        self.sc = sc

    def __call__(self, f1, f2, rig, bg1, bg2):
        self.calls += 1
        sc = self.sc
        T_c1 = np.linalg.inv(np.asarray(rig.T_world_cam1, np.float64))[None] @ _true_traj(sc)
        n = len(T_c1)
        return TrackResult(T_c1, T_c1, T_c1, T_c1, np.full(n, 0.9), np.full((n, 2), 0.9), np.ones((n, 2), bool),
                           np.ones(n, bool))


@pytest.mark.xla_opt  # tracks clips (tests/conftest.py)
def test_closed_loop_bookkeeping_and_rerun(tmp_path):
    sc = _scene(0, size=(2 * W, 2 * H))
    tracker = _TruthTracker(sc)
    gen_calls = []

    def generate_fn(im1, im2, keys):
        gen_calls.append(len(im1))
        return np.zeros((len(im1), 25, H, W, 3), np.uint8)

    policy = dp.DreamitatePolicy(dp.PolicyConfig(width=W, height=H, samples=2), generate_fn, tracker)
    cfg = ev.EvalConfig(trials=1, samples=2, chunks=2, resample=0, backend="c", figures=1, videos=1, progress=False)
    logs = []
    res = ev.evaluate(policy, cfg, tmp_path, log=logs.append)
    # generation: chunk 0 one batch of 2 samples (one observation), chunk 1 one per rollout
    assert gen_calls == [2, 2] and tracker.calls == 4
    # without the bar, a line per chunk says where the run is
    chunk_lines = [m for m in logs if ", chunk " in m]
    assert [m.split(";")[0] for m in chunk_lines] == [
        f"[evaluate] trial 0, chunk {c}/2: 2 plans, 0 flagged, 0 re-sampled, 0 skipped" for c in (1, 2)]
    assert all("generate" in m and "track" in m and "execute" in m for m in chunk_lines)
    # reference: a plain script of the same loop -- execute, send the arm home, execute again.
    # The pushes are chaotic (a 5e-8 m change of the waypoints moves the IoU by 0.1), so the
    # reference executes exactly what the policy hands over: the truth through camera 1 and back
    T_exec = np.asarray(dp.camera_to_world(np.linalg.inv(np.asarray(sc.rig.T_world_cam1, np.float64))[None]
                                           @ _true_traj(sc), sc.rig.T_world_cam1), np.float64)
    m = sc.compile()
    h = ex.arm_handles(m, sc)
    d = ex.initial_data(m, h)
    adr = m.jnt_qposadr[m.joint("shape_free").id]
    ious = []
    for _ in range(2):
        ex.execute_c(m, d, h, T_exec[None], ex.ExecConfig(waypoint_hz=6.0))
        pose = ps.object_pose(jnp.asarray(d.qpos[adr:adr + 7], jnp.float32))
        ious.append(float(ps.metric(sc.meta["boxes"], pose, jnp.asarray(sc.meta["target"]), sc.meta["symmetry"],
                                    StereoRig.paper_default())["iou"]))
        q = np.asarray(h[0].kin.home)
        d.qpos[list(h[0].qadr)] = q
        d.qvel[:6] = 0.0
        d.ctrl[list(h[0].ctrladr)] = q
        mujoco.mj_forward(m, d)
    rec = json.loads((tmp_path / "trials" / "trial_00000.json").read_text())
    for ro in rec["rollouts"]:  # both rollouts got the same (true) plan: same physics
        np.testing.assert_allclose([c["iou"] for c in ro["chunks"]], ious, atol=2e-3)
    assert abs(res["mIoU"] - max(ious)) < 2e-3  # best step of the best rollout
    assert res["trials"] == 1 and res["flagged_plans"] == 0 and res["plans"] == 4
    assert (tmp_path / "figures" / "trial_00000.png").is_file() and (tmp_path / "videos" / "trial_00000.mp4").is_file()
    assert json.loads((tmp_path / "results.json").read_text())["mIoU"] == res["mIoU"]

    # a rerun skips the finished trial (nothing generated, nothing tracked) and reports the same
    n_gen, n_track = len(gen_calls), tracker.calls
    res2 = ev.evaluate(policy, cfg, tmp_path, log=lambda *a: None)
    assert len(gen_calls) == n_gen and tracker.calls == n_track
    assert res2["mIoU"] == res["mIoU"] and res2["per_trial"] == res["per_trial"]
    # ... but not under another configuration
    with pytest.raises(ValueError, match="different configuration"):
        ev.evaluate(policy, ev.EvalConfig(trials=1, samples=3, chunks=2, backend="c", progress=False), tmp_path,
                    log=lambda *a: None)


@pytest.mark.xla_opt  # tracks clips (tests/conftest.py)
def test_results_after_every_block_and_a_stopped_run_resumes(tmp_path):
    """results.json holds the finished trials' scores after every block (``complete`` false), so a
    run stopped between blocks still has its scores, and the rerun goes on from there."""
    sc = _scene(0, size=(2 * W, 2 * H))
    tracker = _TruthTracker(sc)
    gen_calls = []

    def generate_fn(im1, im2, keys):
        gen_calls.append(len(im1))
        if len(gen_calls) == 2:  # the second block's planning: the run is "killed" here
            raise KeyboardInterrupt
        return np.zeros((len(im1), 25, H, W, 3), np.uint8)

    policy = dp.DreamitatePolicy(dp.PolicyConfig(width=W, height=H, samples=1), generate_fn, tracker)
    cfg = ev.EvalConfig(trials=2, samples=1, chunks=1, resample=0, backend="c", block=1, figures=0, videos=0,
                        progress=False)
    with pytest.raises(KeyboardInterrupt):
        ev.evaluate(policy, cfg, tmp_path, log=lambda *a: None)
    part = json.loads((tmp_path / "results.json").read_text())
    assert part["complete"] is False and part["trials"] == 1 and [t["trial"] for t in part["per_trial"]] == [0]
    rec0 = json.loads((tmp_path / "trials" / "trial_00000.json").read_text())
    assert part["mIoU"] == rec0["iou"] and not (tmp_path / "trials" / "trial_00001.json").exists()
    res = ev.evaluate(policy, cfg, tmp_path, log=lambda *a: None)  # goes on with trial 1 only
    assert len(gen_calls) == 3 and res["complete"] is True and res["trials"] == 2
    assert res["per_trial"][0] == part["per_trial"][0]
    assert json.loads((tmp_path / "results.json").read_text())["complete"] is True


def test_cli_errors(tmp_path, capsys):
    from dreamitate_jax import cli

    rc = cli.main(["evaluate", "--checkpoint", str(tmp_path / "none"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "is not a folder" in err and "none" in err and len(err.strip().splitlines()) == 1
    rc = cli.main(["evaluate", "--task", "juggling", "--checkpoint", str(tmp_path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "juggling" in err and "unknown task" in err


def test_checkpoint_digest_follows_content_not_path(tmp_path, monkeypatch):
    """Finished trials are reused for the same checkpoint content wherever it lies, never for a
    checkpoint retrained in place (the fingerprint once held the folder's path)."""
    a, b = tmp_path / "a", tmp_path / "elsewhere" / "b"
    for d in (a, b):
        (d / "sub").mkdir(parents=True)
        (d / "pipeline.json").write_text('{"x": 1}')
        (d / "sub" / "params.safetensors").write_bytes(bytes(range(256)) * 40)
    (b / "README.md").write_text("a note")  # notes do not count
    da = ev.checkpoint_digest(a)
    assert da == ev.checkpoint_digest(b) == ev.checkpoint_digest(str(a))
    cfg, pcfg = ev.EvalConfig(trials=1), dp.PolicyConfig(width=W, height=H)
    assert cfg.fingerprint(pcfg, a) == cfg.fingerprint(pcfg, b) != cfg.fingerprint(pcfg, None)
    raw = bytearray((b / "sub" / "params.safetensors").read_bytes())
    raw[5000] ^= 1  # one bit of the weights
    (b / "sub" / "params.safetensors").write_bytes(bytes(raw))
    assert ev.checkpoint_digest(b) != da and cfg.fingerprint(pcfg, b) != cfg.fingerprint(pcfg, a)
    (a / "sub" / "params.safetensors").rename(a / "sub" / "other.safetensors")  # a renamed file counts
    assert ev.checkpoint_digest(a) != da
    # a large file is sampled at its start, middle and end: a change in each is seen
    monkeypatch.setattr(ev, "_DIGEST_WHOLE", 1000)
    monkeypatch.setattr(ev, "_DIGEST_PIECE", 100)
    big = tmp_path / "big.bin"
    data = bytearray(10_000)
    big.write_bytes(bytes(data))
    d0 = ev.checkpoint_digest(big)
    for at in (10, 5000, 9990):
        changed = bytearray(data)
        changed[at] = 1
        big.write_bytes(bytes(changed))
        assert ev.checkpoint_digest(big) != d0
    with pytest.raises(ValueError, match="does not exist"):
        ev.checkpoint_digest(tmp_path / "missing")
