"""`dreamitate collect`: loadable episodes whose ground-truth poses project onto the rendered
tool (checked against an OpenCV rasterisation of the tool's CAD mesh), and an interrupted run
that leaves no loadable partial episode and resumes to the same episodes."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from dreamitate_jax import collect as col
from dreamitate_jax.data import list_episodes, read_episode
from dreamitate_jax.sim import tools

REPO = Path(__file__).resolve().parents[1]


def _yellow_mask(rgb):
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)  # pusher (0.95, 0.85, 0.1): hue ~ 26 of 180
    return (hsv[..., 0] >= 18) & (hsv[..., 0] <= 34) & (hsv[..., 1] >= 110) & (hsv[..., 2] >= 35)


def _mesh_silhouette(mesh, T_cam_tool, intr):
    """Rasterise the projected triangles of ``mesh`` (tool frame) with OpenCV."""
    p = mesh.vertices @ T_cam_tool[:3, :3].T + T_cam_tool[:3, 3]
    uv = np.stack([intr.fx * p[:, 0] / p[:, 2] + intr.cx, intr.fy * p[:, 1] / p[:, 2] + intr.cy], -1)
    mask = np.zeros((intr.height, intr.width), np.uint8)
    tri = np.round(uv[mesh.faces] * 16).astype(np.int32)  # 4 bits of sub-pixel precision
    cv2.fillPoly(mask, list(tri), 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def test_collect_writes_episodes_whose_poses_project_onto_the_tool(tmp_path):
    out = tmp_path / "ps"
    res = col.collect("push_shape", "train", 2, out, seed=3, workers=1, fps=10, size=(192, 112),
                      progress=False, hand=False)
    assert [r["index"] for r in res] == [0, 1] and not any(r["skipped"] for r in res)
    listing = list_episodes(out)
    assert [p.name for p in listing.complete] == ["ep_000000", "ep_000001"] and not listing.incomplete
    mesh = trimesh.load(tools.tool_mesh_path("pusher"), force="mesh")
    checked = 0
    for r in res:
        ep = read_episode(r["path"])
        meta = ep.meta
        assert meta.task == "push_shape" and meta.fps == 10 and meta.n_frames == 20
        assert meta.seed == col.episode_seed(3, r["index"], meta.extra["attempt"]) == r["seed"]
        assert meta.success == r["success"] and meta.objects[0] in "ABCDEFGHIJKLMNOPQRSTUVWXYZ"
        assert ep.frames1.shape == (20, 112, 192, 3) and ep.rig.cam1.width == 192
        poses = ep.tool_poses
        assert poses.names == ("pusher",) and poses.T_world_tool.shape == (20, 1, 4, 4)
        assert not _yellow_mask(ep.frames1[0]).any()  # frame 0: the empty scene
        for view, frames in ((1, ep.frames1), (2, ep.frames2)):
            intr = ep.rig.intrinsics(view)
            T_cam_world = np.linalg.inv(np.asarray(ep.rig.T_world_cam(view), np.float64))
            for i in range(1, 20, 3):
                T = T_cam_world @ poses.T_world_tool[i, 0]
                ref = _mesh_silhouette(mesh, T, intr)
                got = _yellow_mask(frames[i])
                if ref.sum() < 40:
                    continue
                iou = (ref & got).sum() / (ref | got).sum()
                c_ref = np.argwhere(ref).mean(0)
                c_got = np.argwhere(got).mean(0)
                assert iou > 0.5, (r["index"], view, i, iou)
                assert np.linalg.norm(c_ref - c_got) < 2.0, (r["index"], view, i, c_ref, c_got)
                checked += 1
    assert checked >= 20


def _frames_equal(a, b):
    ea, eb = read_episode(a), read_episode(b)
    np.testing.assert_array_equal(ea.frames1, eb.frames1)
    np.testing.assert_array_equal(ea.frames2, eb.frames2)
    np.testing.assert_array_equal(ea.tool_poses.T_world_tool, eb.tool_poses.T_world_tool)
    assert ea.meta.to_dict() == eb.meta.to_dict()


def test_interrupted_collect_resumes_to_the_same_episodes(tmp_path):
    out = tmp_path / "sw"
    args = [sys.executable, "-m", "dreamitate_jax.collect", "--task", "sweeping", "--episodes", "3", "--out",
            str(out), "--size", "96x56", "--fps", "10", "--workers", "1", "--no-progress", "--seed", "5"]
    env = dict(os.environ, MUJOCO_GL="osmesa", JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    err = tmp_path / "collect.err"  # a file, not a pipe nobody reads (a full pipe stalls the run)
    with open(err, "wb") as fh:
        proc = subprocess.Popen(args, env=env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=fh)
    try:
        deadline = time.time() + 120
        # kill it while episode 1 is being written (its temporary folder exists)
        while time.time() < deadline and proc.poll() is None:
            if (out / "ep_000000").exists() and any(p.name.startswith("ep_000001.tmp-") for p in out.iterdir()):
                break
            time.sleep(0.02)
        assert proc.poll() is None, err.read_text(errors="replace")[-2000:]
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    listing = list_episodes(out)
    assert [p.name for p in listing.complete] == ["ep_000000"]
    assert any("tmp" in p.name for p, _ in listing.incomplete)  # the partial episode is never listed
    for p in out.iterdir():  # and no folder but the finished one loads
        if p.name != "ep_000000":
            with pytest.raises(ValueError):
                read_episode(p)
    res = col.collect("sweeping", "train", 3, out, seed=5, workers=1, fps=10, size=(96, 56), progress=False)
    assert [r["skipped"] for r in res] == [True, False, False]
    assert sorted(p.name for p in out.iterdir()) == ["ep_000000", "ep_000001", "ep_000002"]  # stale tmp removed
    ref = tmp_path / "ref"
    col.collect("sweeping", "train", 2, ref, seed=5, workers=1, fps=10, size=(96, 56), progress=False)
    for name in ("ep_000000", "ep_000001"):  # the killed run's episode and a resumed one
        _frames_equal(out / name, ref / name)


def test_cli_arguments():
    assert col.parse_size("384x224") == (384, 224)
    with pytest.raises(ValueError, match="--size"):
        col.parse_size("384")
    assert col.main(["--task", "push-shape", "--episodes", "1", "--out", "/nonexistent/x", "--size", "7x7"]) == 2
    assert col.PAPER_SIZES == {"rotation": 371, "scooping": 368, "sweeping": 356, "push_shape": 727}
    assert col.episode_seed(0, 1) != col.episode_seed(0, 2) and col.episode_seed(0, 1) == col.episode_seed(0, 1)


def test_multi_step_push_collect_gives_one_clip_per_step(tmp_path):
    from dreamitate_jax.data import clips, loader as ld
    from dreamitate_jax.data.episode import open_episode

    out = tmp_path / "ms"
    (r,) = col.collect("push_shape", "train", 1, out, seed=3, workers=1, fps=6, size=(96, 56), progress=False,
                       hand=False, steps=3)
    e = read_episode(r["path"])
    starts = e.meta.extra["clip_starts_s"]
    assert len(starts) >= 2 and starts == [2.0 * k for k in range(len(starts))]
    assert e.meta.n_frames > 12 * (len(starts) - 1)  # every listed step was recorded
    assert e.meta.extra["choices"] and {c["step"] for c in e.meta.extra["choices"]} <= set(range(len(starts)))
    for s in starts:  # each step's first frame shows the scene without the tool (a clip's frame 0)
        assert not _yellow_mask(e.frames1[int(round(s * 6))]).any(), s
    lo = ld.ClipLoader([r["path"]], width=48, height=28, batch_size=1, process_index=0, process_count=1)
    assert lo.n_clips == len(starts)
    c = clips.clip_from_episode(open_episode(r["path"]), None, 48, 28, start_s=starts[-1])
    assert c.source_index[0] == int(round(starts[-1] * 6))
    with pytest.raises(ValueError, match="--steps"):
        col.collect("sweeping", "train", 1, tmp_path / "sw", steps=2, progress=False)


def test_collection_workers_run_jax_on_the_cpu(monkeypatch):
    # spawned workers copy the parent's environment: inside the context JAX_PLATFORMS is cpu
    # (a GPU machine's workers must not each preallocate the GPU), a user's setting is kept,
    # and the parent's environment is restored on exit
    import os

    from dreamitate_jax.collect import worker_environment

    monkeypatch.delenv("JAX_PLATFORMS", raising=False)
    with worker_environment():
        assert os.environ["JAX_PLATFORMS"] == "cpu"
        # what a spawned worker of the collection's pool sees
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(1) as pool:
            assert pool.apply(os.getenv, ("JAX_PLATFORMS",)) == "cpu"
    assert "JAX_PLATFORMS" not in os.environ
    monkeypatch.setenv("JAX_PLATFORMS", "cuda")
    with worker_environment():
        assert os.environ["JAX_PLATFORMS"] == "cuda"
    assert os.environ["JAX_PLATFORMS"] == "cuda"


def test_failed_attempts_leave_nothing_and_the_kept_attempt_is_its_own_demonstration(tmp_path, monkeypatch):
    """Each attempt is rendered as it runs, into its own writer. Attempt 0 finds no plan and
    attempt 1 fails its metric, attempt 2 succeeds (all three forced here); attempt 2 is kept: its frames, poses and seed
    are attempt 2's demonstration alone (nothing of the failed attempts' frames leaks in), and no
    temporary folder is left. When every attempt fails, the last one is kept, marked failed; when
    none runs, nothing is written."""
    from dreamitate_jax.sim import demonstrator as dm

    real = col._record_attempt
    size, fps, seed = (96, 56), 6.0, 4

    def forced(fail):
        def rec(task, eseed, *a, **k):
            i = [col.episode_seed(seed, 0, j) for j in range(3)].index(eseed)
            if fail[i] == "plan":
                raise RuntimeError("no feasible plan (forced)")
            res, held = real(task, eseed, *a, **k)
            return res._replace(success=fail[i] != "metric"), held
        return rec

    monkeypatch.setattr(col, "_record_attempt", forced(["plan", "metric", None]))
    # without the goal overlay, each attempt streams its frames into its writer as they render
    r = col.collect_one("push_shape", "train", 0, tmp_path / "a", seed=seed, fps=fps, size=size, hand=False,
                        target_overlay=False)
    assert r["attempts"] == 3 and r["seed"] == col.episode_seed(seed, 0, 2) and r["success"]
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["ep_000000"]  # no *.tmp-* left
    ep = read_episode(tmp_path / "a" / "ep_000000")
    ref = dm.run_demonstration("push_shape", r["seed"], "train", rig=col._rig(size),
                               cfg=dm.DemoConfig(fps=fps, hand=False))
    assert ep.meta.seed == r["seed"] and ep.meta.extra["attempt"] == 2 and ep.meta.success
    assert len(ep.frames1) == len(ep.frames2) == ref.n_frames
    np.testing.assert_array_equal(ep.tool_poses.T_world_tool[:, 0], ref.T_world_tool)

    monkeypatch.setattr(col, "_record_attempt", forced(["metric", "metric", "metric"]))
    r = col.collect_one("push_shape", "train", 0, tmp_path / "b", seed=seed, fps=fps, size=size, hand=False,
                        max_attempts=2)
    assert r["attempts"] == 2 and not r["success"]
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == ["ep_000000"]
    assert read_episode(tmp_path / "b" / "ep_000000").meta.extra["attempt"] == 1

    monkeypatch.setattr(col, "_record_attempt", forced(["plan", "plan", "plan"]))
    with pytest.raises(RuntimeError, match="no demonstration after 3 attempts"):
        col.collect_one("push_shape", "train", 0, tmp_path / "c", seed=seed, fps=fps, size=size, hand=False,
                        max_attempts=3)
    assert not (tmp_path / "c").exists() or not list((tmp_path / "c").iterdir())


def test_a_broken_renderer_is_raised_at_once_not_retried(tmp_path, monkeypatch):
    """The demonstrator's RuntimeError ("no feasible plan") means: try the next attempt. A renderer
    that fails, with whatever error, must not be taken for one: the first attempt raises
    RecordingError, no further attempt is simulated, and nothing is left in the folder."""
    from dreamitate_jax.sim import render

    made = []

    def broken(*a, **k):
        made.append(1)
        raise RuntimeError("no GL context (forced)")

    monkeypatch.setattr(render, "Renderer", broken)
    with pytest.raises(col.RecordingError, match="renderer .*no GL context"):
        col.collect_one("push_shape", "train", 0, tmp_path / "a", seed=4, fps=6.0, size=(96, 56), hand=False)
    assert made == [1]
    assert not list((tmp_path / "a").iterdir())
