"""``dreamitate collect``: record simulated stereo demonstrations as episode folders.

Each episode: the human-like demonstrator (:mod:`dreamitate_jax.sim.demonstrator`) runs on the
scene of its seed; both rig cameras are rendered with MuJoCo at every frame and streamed into
an :class:`dreamitate_jax.data.EpisodeWriter` (``cam1.mp4``, ``cam2.mp4``, ``rig.json``,
``meta.json``, ``tool_poses.npz``; atomic: the folder appears only when complete).

Layout: ``OUT/ep_000000``, ``OUT/ep_000001``, ...  Determinism and resuming: episode ``i``'s
seed is a hash of ``(seed, i)`` (:func:`episode_seed`), so a resumed run writes exactly what
an uninterrupted run would.  A demonstration that fails its task metric is retried with the
next attempt's seed (``(seed, i, attempt)``, up to ``max_attempts``: the paper's data are
successful demonstrations); if every attempt fails the last one that ran is kept with
``success: false``.  Each attempt is rendered as it runs (one pass of the physics per attempt;
until 2026-12-25 every attempt ran once unrendered and the chosen one again with rendering,
which gave the same episodes at about twice the simulation cost).  On start, stale ``*.tmp-*``
folders of an interrupted run are removed and finished episodes are skipped.

Parallelism: one process per core (``multiprocessing`` with the ``spawn`` start method --
OSMesa / EGL contexts do not survive ``fork``), each with its own MuJoCo renderer.
``MUJOCO_GL`` selects the backend (default ``osmesa``; ``egl`` on a GPU machine).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["PAPER_SIZES", "RecordingError", "episode_seed", "episode_name", "collect", "collect_one", "parse_size", "main"]

PAPER_SIZES = {"rotation": 371, "scooping": 368, "sweeping": 356, "push_shape": 727}  # Table 1
FULL_SIZE = (1280, 720)


def episode_seed(seed: int, index: int, attempt: int = 0) -> int:
    """Deterministic 31-bit scene seed of episode ``index`` (attempt ``attempt``) of a run."""
    words = [int(seed) & 0xFFFFFFFF, int(seed) >> 32, int(index), int(attempt)]
    return int(np.random.SeedSequence(words).generate_state(1, np.uint32)[0] >> 1)


def episode_name(index: int) -> str:
    return f"ep_{int(index):06d}"


def parse_size(text: str) -> tuple[int, int]:
    """``"384x224"`` -> (384, 224)."""
    try:
        w, h = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise ValueError(f"--size: expected WIDTHxHEIGHT (e.g. 384x224), got {text!r}") from None
    if w < 16 or h < 16 or w > FULL_SIZE[0] or h > FULL_SIZE[1] or w % 2 or h % 2:
        raise ValueError(f"--size: {w}x{h} must be even and between 16x16 and {FULL_SIZE[0]}x{FULL_SIZE[1]}")
    return w, h


def _rig(size):
    from dreamitate_jax.camera import StereoRig

    rig = StereoRig.paper_default()
    if tuple(size) != (rig.cam1.width, rig.cam1.height):
        rig = rig.crop_resize(int(size[0]), int(size[1]))
    return rig


class RecordingError(Exception):
    """Rendering or writing a frame failed (not a RuntimeError: those are the demonstrator's "no
    feasible plan", after which the next attempt is tried; a broken renderer must not be)."""


def _record_attempt(task, eseed, split, rig, cfg, size, writer, hold: bool):
    """One demonstration of scene seed ``eseed``, both views rendered at every frame: streamed
    into ``writer``, or, with ``hold`` (push-shape's goal overlay, known only at the end), kept
    in memory and returned. Returns ``(DemoResult, held frame pairs)``; a failure of the renderer
    or the writer is raised as :class:`RecordingError`."""
    from dreamitate_jax.sim import demonstrator as dm
    from dreamitate_jax.sim import render

    w, h = int(size[0]), int(size[1])
    state, held = {}, []

    def hook(m):
        try:
            state["r"] = render.Renderer(m, w, h)
        except Exception as e:
            raise RecordingError(f"renderer ({os.environ.get('MUJOCO_GL')}, {w}x{h}): {e}") from e

    def on_frame(m, d, i):
        try:
            r = state["r"]
            pair = (r.render(d, "cam1", depth=False, seg=False)["rgb"],
                    r.render(d, "cam2", depth=False, seg=False)["rgb"])
            if hold:
                held.append(pair)
            else:
                writer.add(*pair)
        except Exception as e:
            raise RecordingError(f"frame {i}: {e}") from e

    try:
        res = dm.run_demonstration(task, eseed, split, rig=rig, cfg=cfg, on_frame=on_frame, model_hook=hook)
    finally:
        if "r" in state:
            state["r"].close()
    return res, held


def collect_one(task: str, split: str, index: int, out: str | os.PathLike, seed: int = 0, fps: float = 30.0,
                size: Sequence[int] = FULL_SIZE, max_attempts: int = 10, hand: bool = True,
                target_overlay: bool = True, steps: int = 1) -> dict:
    """Record episode ``index`` into ``out/ep_<index>`` (skipped if it exists). Returns a summary
    dict(index, path, success, attempts, seed, seconds, skipped).

    push-shape: with ``target_overlay`` (default, the paper's Appendix C) the object's final
    pose is blended as a grey mask into every frame of both views
    (:func:`dreamitate_jax.sim.tasks.push_shape.target_overlay`) -- how the model learns where
    the goal is; ``extra.target_overlay`` records the pose.

    ``steps`` > 1 (push-shape): a multi-step demonstration (``DemoConfig.steps``): up to
    ``steps`` pushes of one clip duration each, re-planned from where the shape lies;
    ``extra.clip_starts_s`` lists each recorded step's start, and the clip pipeline makes one
    training clip per step (:func:`dreamitate_jax.data.clips.clip_starts`)."""
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    from dreamitate_jax.data.episode import EpisodeWriter, make_tool_poses
    from dreamitate_jax.sim import demonstrator as dm

    t0 = time.time()
    path = Path(out) / episode_name(index)
    if path.exists():
        return dict(index=index, path=str(path), skipped=True, success=None, attempts=0, seed=None, seconds=0.0)
    rig = _rig(size)
    cfg = dm.DemoConfig(fps=float(fps), hand=hand, steps=int(steps))
    overlay = task == "push_shape" and target_overlay
    # Each attempt is rendered as it runs, into its own writer (one pass over the physics: the
    # demonstrations almost always succeed at the first attempt, so rendering the few that fail
    # costs less than simulating every recorded one twice). The first success is kept; if none
    # succeeds, the last attempt that ran.
    kept, kept_writer, err = None, None, None
    try:
        for attempt in range(max_attempts):
            eseed = episode_seed(seed, index, attempt)
            writer = EpisodeWriter(path, rig, fps)
            try:
                res, held = _record_attempt(task, eseed, split, rig, cfg, size, writer, hold=overlay)
            except RuntimeError as e:  # no feasible plan on this scene: next attempt
                writer.abort()
                err = e
                continue
            except BaseException:
                writer.abort()
                raise
            if kept_writer is not None:
                kept_writer.abort()
            kept, kept_writer = (attempt, eseed, res, held), writer
            if res.success:
                break
        if kept is None:
            raise RuntimeError(f"{path}: no demonstration after {max_attempts} attempts ({err})")
        (attempt, eseed, res, held), writer = kept, kept_writer
        if overlay:
            from dreamitate_jax.sim.tasks import push_shape as ps

            goal = res.metrics["final_pose"]
            boxes = res.scene.meta["boxes"]
            f1 = ps.target_overlay(np.stack([a for a, _ in held]), boxes, goal, rig, 1)
            f2 = ps.target_overlay(np.stack([b for _, b in held]), boxes, goal, rig, 2)
            writer.add_many(f1, f2)
        names = [mnt.tool for mnt in res.scene.arms]  # rotation: gripper_left, gripper_right
        tool = names[0] if len(names) == 1 else names
        poses = make_tool_poses(names, res.T_world_tool, rig)
        extra = dict(split=split, index=int(index), attempt=attempt, run_seed=int(seed),
                     demonstrator="human-like v1 (free-floating tool, hand)" if hand else "free-floating tool",
                     tool=tool, tool_visible_from_frame=1,
                     metrics={k: v for k, v in res.metrics.items() if k != "choices"},
                     choices=res.metrics.get("choices"))
        if int(steps) > 1:
            from dreamitate_jax.data.clips import task_spec

            window = task_spec(task).clip_duration_s
            extra["clip_starts_s"] = [round(k * window, 6) for k in range(int(steps))
                                      if round(k * window * fps) <= res.n_frames - 2]
        if overlay:
            extra["target_overlay"] = dict(pose=[float(v) for v in res.metrics["final_pose"]],
                                           alpha=ps.TARGET_ALPHA, grey=ps.TARGET_GREY, source="final object pose")
        writer.commit(task=task, objects=list(res.objects), seed=eseed, success=res.success,
                      tool_poses=poses, extra=json.loads(json.dumps(extra, default=float)))
    finally:
        if kept_writer is not None:
            kept_writer.abort()  # a no-op once committed
    return dict(index=index, path=str(path), skipped=False, success=res.success, attempts=attempt + 1,
                seed=eseed, seconds=time.time() - t0)


def _worker(args):
    return collect_one(**args)


@contextlib.contextmanager
def worker_environment():
    """The environment the collection's worker processes start with (spawned processes copy it):
    JAX on the CPU, unless ``JAX_PLATFORMS`` is set. Their JAX work is a few small arrays per
    episode (the rig, the poses). On a GPU machine each worker had initialised the GPU and
    preallocated most of its free memory, the workers after the first ran out of it, and the
    collection ended with no episode (2026-12-23, H100, 13 workers). Restored on exit."""
    old = os.environ.get("JAX_PLATFORMS")
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("JAX_PLATFORMS", None)
        else:
            os.environ["JAX_PLATFORMS"] = old


def collect(task: str, split: str, episodes: int, out: str | os.PathLike, seed: int = 0, workers: int | None = None,
            fps: float = 30.0, size: Sequence[int] = FULL_SIZE, max_attempts: int = 10, progress: bool = True,
            hand: bool = True, target_overlay: bool = True, steps: int = 1) -> list[dict]:
    """Record episodes ``0 .. episodes - 1`` of ``task`` / ``split`` into ``out`` (see the module
    docstring). ``workers``: processes (default: the cores; 0 or 1 runs in this process).
    Returns the per-episode summaries (sorted by index)."""
    from dreamitate_jax.data.episode import remove_stale_tmp
    from dreamitate_jax.sim import demonstrator as dm

    task = task.replace("-", "_")
    if task not in PAPER_SIZES:
        raise ValueError(f"--task: unknown task {task!r}; expected one of {sorted(PAPER_SIZES)}")
    if task not in dm.DEMO_TASKS:
        raise ValueError(f"--task: no demonstrator for {task!r} yet (available: {', '.join(dm.DEMO_TASKS)})")
    if split not in ("train", "test"):
        raise ValueError(f"--split: expected train or test, got {split!r}")
    if int(episodes) < 1:
        raise ValueError(f"--episodes: must be >= 1, got {episodes}")
    if int(steps) < 1 or (int(steps) > 1 and task != "push_shape"):
        raise ValueError(f"--steps: expected 1 (or >= 1 for push_shape), got {steps} for {task}")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"--fps: must be positive, got {fps}")
    size = parse_size(f"{size[0]}x{size[1]}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_tmp(out)
    todo = [i for i in range(int(episodes)) if not (out / episode_name(i)).exists()]
    done = [dict(index=i, path=str(out / episode_name(i)), skipped=True, success=None, attempts=0, seed=None,
                 seconds=0.0) for i in range(int(episodes)) if i not in set(todo)]
    jobs = [dict(task=task, split=split, index=i, out=str(out), seed=seed, fps=fps, size=size,
                 max_attempts=max_attempts, hand=hand, target_overlay=target_overlay, steps=int(steps))
            for i in todo]
    n_workers = (os.cpu_count() or 1) if workers is None else int(workers)
    n_workers = max(1, min(n_workers, len(jobs))) if jobs else 1
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=int(episodes), initial=len(done), desc=f"collect {task}/{split}", unit="ep")
    results = list(done)
    try:
        if n_workers <= 1:
            for j in jobs:
                results.append(collect_one(**j))
                if bar is not None:
                    bar.update(1)
        else:
            ctx = mp.get_context("spawn")
            with worker_environment(), ctx.Pool(n_workers, maxtasksperchild=16) as pool:
                for r in pool.imap_unordered(_worker, jobs):
                    results.append(r)
                    if bar is not None:
                        bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return sorted(results, key=lambda r: r["index"])


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dreamitate collect", description="Record simulated stereo demonstrations.")
    p.add_argument("--task", required=True, help="rotation | scooping | sweeping | push_shape")
    p.add_argument("--split", default="train", choices=("train", "test"))
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--episodes", type=int, help="number of episodes")
    g.add_argument("--paper-size", action="store_true",
                   help="the paper's dataset size of the task (rotation 371, scooping 368, sweeping 356, push-shape 727)")
    p.add_argument("--out", required=True, help="output folder (episodes ep_000000, ...)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--size", default="1280x720", help="frame size WxH (default 1280x720; e.g. 384x224 for quick runs)")
    p.add_argument("--max-attempts", type=int, default=10)
    p.add_argument("--no-hand", action="store_true", help="render without the hand and forearm")
    p.add_argument("--no-target-overlay", action="store_true",
                   help="push-shape: do not blend the final object pose as a grey target mask into the videos")
    p.add_argument("--steps", type=int, default=1,
                   help="push-shape: up to this many pushes of one clip duration per episode (multi-step "
                        "demonstrations, one training clip per step; default 1)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    task = a.task.replace("-", "_")
    try:
        size = parse_size(a.size)
        if task not in PAPER_SIZES:
            raise ValueError(f"--task: unknown task {a.task!r}; expected one of {sorted(PAPER_SIZES)}")
        n = PAPER_SIZES[task] if a.paper_size else a.episodes
        res = collect(task, a.split, n, a.out, seed=a.seed, workers=a.workers, fps=a.fps, size=size,
                      max_attempts=a.max_attempts, progress=not a.no_progress, hand=not a.no_hand,
                      target_overlay=not a.no_target_overlay, steps=a.steps)
    except ValueError as e:
        print(f"dreamitate collect: error: {e}", file=sys.stderr)
        return 2
    new = [r for r in res if not r["skipped"]]
    ok = sum(1 for r in new if r["success"])
    print(f"{len(res)} episodes in {a.out}: {len(new)} new ({ok} successful), {len(res) - len(new)} already there")
    return 0


if __name__ == "__main__":
    sys.exit(main())
