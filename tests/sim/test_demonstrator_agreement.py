"""experiments/demonstrator_agreement.py: the P5 ceiling (the demonstrator against itself)."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
spec = importlib.util.spec_from_file_location("demonstrator_agreement", ROOT / "experiments" / "demonstrator_agreement.py")
da = importlib.util.module_from_spec(spec)
spec.loader.exec_module(da)


def _row(name, demo, reruns, first=(0.0, 0.0, 0.0)):
    # each re-run's tool over the clip's 12 compared-able frames: at rest on its end point from
    # position 9 on, 5 cm short of it before
    clip = lambda x: [list(np.subtract(x, (0.05, 0, 0)))] * 9 + [list(x)] * 3
    return dict(episode=name, demo_xyz=list(demo), first_xyz=list(first),
                moved_m=float(np.linalg.norm(np.subtract(demo, first))),
                reruns=[dict(xyz=list(x), xyz_clip=clip(x), dist_m=float(np.linalg.norm(np.subtract(x, demo))))
                        for x in reruns])


def test_summary_counts_hits_per_rerun_and_scores_dreams_against_every_demonstration():
    rows = [_row("a", (0.1, 0, 0), [(0.1, 0.01, 0), (0.1, 0.1, 0)]),      # 1 cm (hit), 10 cm
            _row("b", (0, 0.2, 0), [(0, 0.2, 0.001), (0, 0.2, 0.003)])]   # 1 mm, 3 mm: both hit
    s = da.summarise(rows, 0.02)
    assert s["reruns"] == 4 and s["hit_fraction"] == 0.75 and s["scenes_all_hit"] == 1
    assert s["scenes_none_hit"] == 0 and s["hit_fraction_scene_mean"] == pytest.approx(0.75)
    assert s["median_moved_m"] == pytest.approx(0.15)
    # a dream at (0.1, 0.1, 0) at the clip's last position misses the recorded demonstration of "a"
    # by 10 cm but is the second re-run's outcome exactly; one at (0, 0.3, 0) is 10 cm from all of
    # "b"'s; one compared at position 5 (its last tracked frame) is matched against the re-runs
    # there (5 cm short of their end); an untracked dream is a miss
    g = lambda xyz, frame, demo: dict(xyz=np.asarray(xyz, float), frame=frame, demo_xyz=np.asarray(demo, float))
    gens = {"a": [g((0.1, 0.1, 0), 12, (0.1, 0, 0)), g((0.05, 0.01, 0), 5, (0.1, 0, 0))],
            "b": [g((0, 0.3, 0), 12, (0, 0.2, 0)), dict(xyz=None)]}
    d = da.summarise(rows, 0.02, gens)["dreams"]
    assert d["n"] == 4 and d["hit_recorded"] == 0.0 and d["hit_any_demonstration"] == 0.5
    assert d["median_recorded_m"] == pytest.approx(0.1, abs=1e-3)  # 5.01, 10, 10 cm and a miss
    assert d["scenes_any_dream_hits_any_demonstration"] == 1
    # the dreams' spread: one pair of tracked dreams (scene "a"), 5.0 + 9 cm apart
    assert d["pairs"] == 1 and d["median_pair_dist_m"] == pytest.approx(np.hypot(0.05, 0.09))
    assert d["median_moved_m"] == pytest.approx(np.median([np.hypot(0.1, 0.1), np.hypot(0.05, 0.01), 0.3]))


def test_rerun_with_the_episode_seed_reproduces_it_and_other_seeds_are_measured():
    """The ceiling rests on rebuilding the recorded scene from its seed: the re-run with that seed
    must give the same tool poses, and a mismatch must be refused."""
    from dreamitate_jax.camera import StereoRig
    from dreamitate_jax.sim import demonstrator as dm
    from dreamitate_jax.sim.tasks import push_shape as ps

    size, seed, frame = (192, 112), 3, 10
    rig = StereoRig.paper_default().crop_resize(*size)
    scene = ps.make_scene(dm.scene_key(seed), "test", rig=rig)
    rec = dm.run_demonstration("push_shape", seed, "test", rig=rig, cfg=dm.DemoConfig(fps=6.0, steps=1), scene=scene)
    xyz = np.asarray(rec.T_world_tool)[frame, :3, 3]
    job = dict(episode="ep", seed=seed, fps=6.0, frame=frame, demo_xyz=xyz.tolist(), rig_size=list(size),
               clip_frames=list(range(1, frame + 1)),
               check=True, rerun_seeds=[11])
    out = da._rerun(job)
    assert out["self_check_m"] == 0.0
    (r,) = out["reruns"]
    assert r["dist_m"] == pytest.approx(float(np.linalg.norm(np.asarray(r["xyz"]) - xyz)), abs=1e-4)
    assert len(r["xyz_clip"]) == frame and r["xyz_clip"][-1] == r["xyz"]
    with pytest.raises(RuntimeError, match="own seed"):
        da._rerun(dict(job, demo_xyz=(xyz + 0.01).tolist(), rerun_seeds=[]))
