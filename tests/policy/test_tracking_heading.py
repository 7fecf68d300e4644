"""The tracker at the small model's resolution on an oracle dream, through the evaluation
harness: the pusher's heading. A file of its own so that pytest-xdist's ``--dist loadfile`` runs
it on another worker than ``test_dreamitate.py``'s known-good fixture (each takes minutes)."""
import jax
import numpy as np
import pytest

from dreamitate_jax.policy import dreamitate as dp

# the tracker runs here: compiled at full optimisation (tests/conftest.py)
pytestmark = pytest.mark.xla_opt

# the policy's tracker settings at 192x112
TRACK = dp.default_track_config(192, 112, "pusher")


def demonstration_clip(scene_seed, W, H):
    from dreamitate_jax.policy.oracle import demonstration_clip as clip

    video, T, res = clip(scene_seed, W, H)
    assert res.n_frames == 12
    return video, T, res


@pytest.mark.slow
def test_tracker_finds_the_paddle_heading_at_model_resolution(tmp_path):
    """The oracle dream of evaluation seed 10 (a cross) at 192x112, through the harness: the
    pusher's paddle is ~12 x 3 px there, and without ``axis_turns_deg`` / ``neighbour_rounds``
    the tracker fitted the shaft but not the paddle, 46-89 deg off in all of its 10 valid frames
    (median 72 deg; experiments/oracle_gap.py). With the small-frame defaults it finds the
    heading in part of the clip (see the bounds below; the rest stays ambiguous at this size)."""
    from dreamitate_jax import evaluate as ev
    from dreamitate_jax.policy.oracle import oracle_generate_fn
    from dreamitate_jax.sim import tools
    from dreamitate_jax.tracking.mesh import load_mesh
    from dreamitate_jax.tracking.metrics import heading_error_deg

    W, H, SEED = 192, 112, 10
    video, T_true, _ = demonstration_clip(ev.trial_seed(SEED, 0), W, H)
    track = dp.make_track_fn(load_mesh(tools.tool_mesh_path("pusher"), "m"), dp.tool_rgb("pusher"), TRACK)
    got = []

    def track_fn(*a):
        got.append(jax.tree_util.tree_map(np.asarray, track(*a)))
        got.append(a[2])
        return got[0]

    policy = dp.DreamitatePolicy(dp.PolicyConfig(width=W, height=H, samples=1), oracle_generate_fn(video), track_fn)
    ecfg = ev.EvalConfig(trials=1, seed=SEED, samples=1, chunks=1, resample=0, backend="c", camera_size=(W, H),
                         target_overlay=False, figures=0, videos=0, progress=False)
    ev.evaluate(policy, ecfg, tmp_path / "eval", log=lambda *a: None)
    res, rig = got
    valid = np.asarray(res.valid, bool)
    T_w = np.asarray(dp.camera_to_world(res.T_cam1_tool, rig.T_world_cam1), np.float64)
    err = heading_error_deg(T_w, T_true, dp.symmetry_rotations("pusher"))[valid]
    assert valid.sum() >= 10, res.score_views
    # the ambiguous frames fall either way with the XLA build: median 6.6 deg in the development
    # venv, 24.6 deg (5 of 12 frames within 15 deg) in a fresh install; before: 72 deg, none within 15
    assert np.median(err) < 35.0, err
    assert np.sum(err < 15.0) >= 4, err
