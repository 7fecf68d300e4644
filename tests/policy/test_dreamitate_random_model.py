"""The Dreamitate policy end to end with a tiny random model (split from ``test_dreamitate.py``
so that the two slow end-to-end cases run on different pytest-xdist workers): its video cannot
be tracked, so the plan is flagged and never executed."""
import jax
import jax.numpy as jnp
import pytest

from dreamitate_jax.camera import StereoRig
from dreamitate_jax.policy import dreamitate as dp
from dreamitate_jax.tracking.refine import RefineConfig
from dreamitate_jax.tracking.track import TrackConfig

# the tracker runs here: compiled at full optimisation (tests/conftest.py)
pytestmark = pytest.mark.xla_opt


@pytest.mark.slow
def test_end_to_end_random_model_is_flagged_not_executed(tmp_path):
    """Every stage with the tiny config: random weights -> a video with no tool -> tracking
    fails -> the plan is flagged, re-sampled, flagged again and never executed: the shape stays
    where the scene put it (the scene's own metric at its start pose)."""
    from dreamitate_jax import evaluate as ev
    from dreamitate_jax.sim.demonstrator import scene_key
    from dreamitate_jax.sim.tasks import push_shape as ps
    from dreamitate_jax.video import pipeline as pl
    from dreamitate_jax.video.train_cli import model_config

    W, H = 48, 32
    pcfg = model_config("tiny", W, H)
    # jitted init (one XLA program instead of op-by-op dispatch; the weights are just random),
    # compiled with most optimisations off (10 -> 3 s; the module's marker is for the tracker)
    jax.config.update("jax_disable_most_optimizations", True)
    try:
        params = jax.jit(pl.init_pipeline_params, static_argnums=0)(pcfg, jax.random.PRNGKey(0))
    finally:
        jax.config.update("jax_disable_most_optimizations", False)
    cfg = dp.PolicyConfig(width=W, height=H, num_steps=2, samples=1)
    tc = TrackConfig(refine=RefineConfig(coarse_size=16, fine_size=24, n_hypotheses=32, top_k=1, coarse_iters=2,
                                         fine_iters=2), coarse_faces=60, fine_faces=80, joint_top_k=0, joint_iters=2)
    policy = dp.DreamitatePolicy.from_parts(cfg, pcfg, params, track_config=tc)
    ecfg = ev.EvalConfig(trials=1, samples=1, chunks=1, resample=1, backend="c", figures=1, videos=1,
                         progress=False)
    res = ev.evaluate(policy, ecfg, tmp_path, log=lambda *a: None)
    assert res["plans"] == 1 and res["skipped_plans"] == 1 and res["flagged_plans"] == 1
    assert res["flagged_tries"] == 2  # first try + resample
    assert all("tracking" in f["reason"] or "jump" in f["reason"] or "table" in f["reason"] for f in res["flagged"])
    trial = res["per_trial"][0]
    sc = ps.make_scene(scene_key(ev.trial_seed(0, 0)), "test", rig=StereoRig.paper_default().crop_resize(2 * W, 2 * H))
    ref = ps.metric(sc.meta["boxes"], jnp.asarray(sc.meta["start"], jnp.float32), jnp.asarray(sc.meta["target"]),
                    sc.meta["symmetry"], StereoRig.paper_default())
    assert trial["shape"] == sc.meta["shape"]
    assert abs(trial["iou"] - float(ref["iou"])) < 1e-3  # nothing was executed
    assert (tmp_path / "figures" / "trial_00000.png").is_file()
    assert not (tmp_path / "videos").exists() or not list((tmp_path / "videos").glob("*.mp4"))
