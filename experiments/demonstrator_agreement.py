"""How often the demonstrator agrees with itself: the ceiling of P5's 2-cm measure.

P5 scores a dream as a hit when its tool ends within 2 cm of where *one* recorded
demonstration's tool was at that time. The demonstrator is not deterministic given what the
model sees: it draws its speed (``v_pref``, 0.09-0.15 m/s), its tremor, and its plan among the
near-cheapest pushes (softmax choices; push-shape's foresight). So even a perfect model, one
that samples the demonstrations' own distribution, would not hit every scene. This script
measures that ceiling: for each test episode it rebuilds the recorded scene (the episode's
seed), runs the demonstrator on it again with other seeds for its own noise
(``run_demonstration(scene=...)``), and compares each re-run's tool with the recorded tool at
the frame P5 compares (the last camera-1 frame of the clip, as ``small_model_generations.py``
packs it, where the recorded tool is in the scene).

The re-run with the episode's own seed must reproduce the recorded poses (checked on the first
``--check`` episodes; a mismatch is an error, since then the scene or the settings differ).

    python experiments/demonstrator_agreement.py --data data/push_test --n 32 --reruns 4 \\
        --out out/demo_agreement

Writes ``OUT/agreement.json`` (per episode: the recorded and re-run end points, distances, and
how far the recorded tool moved from its first visible frame) and prints the summary. With
``--generations G`` (a ``small_model_generations.py`` output, one or more), each dream is also
scored against every demonstration of its scene (the recorded one and the re-runs): the nearest
one's distance says whether the dream landed on one of the demonstrator's outcomes; with two
or more dreams of a scene, their distances from each other say how spread the model's dreams are
beside the demonstrator's re-runs.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

RERUN_SEED0 = 1_000_003  # re-run j of an episode seeds the demonstrator with RERUN_SEED0 + 7919 * j + index


def compare_frames(paths, width: int, height: int) -> list[dict]:
    """For each episode: the source frame P5 compares (the last camera-1 frame of the packed clip
    where the recorded tool is in the scene) and the first frame of the clip, as
    ``small_model_generations.py`` packs them (the loader's exact clip)."""
    from dreamitate_jax.data.clips import task_spec
    from dreamitate_jax.data.loader import ClipLoader
    from dreamitate_jax.data import episode as ep
    from dreamitate_jax.sim.demonstrator import PARK_POS
    from dreamitate_jax.video import pipeline as P

    s = P.PipelineConfig.split
    loader = ClipLoader(list(paths), width=width, height=height, batch_size=len(paths), seed=0,
                        spec=task_spec("push_shape"), shuffle=False, workers=2, success_only=False)
    arr = loader.make_batch(0).arrays
    infos = [loader.infos[int(k)] for k in arr["episode_index"]]
    loader.close()
    out = []
    for i, info in enumerate(infos):
        e = ep.open_episode(info.path)  # meta, rig and poses; no frames
        idx = np.asarray(arr["source_index"][i, 1:s], int)
        T = e.tool_poses.T_world_tool[idx, 0]
        present = T[:, 2, 3] < PARK_POS[2] - 1.0
        if not present.any():
            raise ValueError(f"{info.path}: the recorded tool is never in the scene in the packed clip")
        k = int(np.nonzero(present)[0][-1])
        out.append(dict(path=str(info.path), episode=Path(info.path).name, seed=int(e.meta.seed),
                        fps=float(e.meta.fps), frame=int(idx[k]), first_frame=int(idx[np.nonzero(present)[0][0]]),
                        demo_xyz=T[k, :3, 3].tolist(), first_xyz=T[np.nonzero(present)[0][0], :3, 3].tolist(),
                        clip_frames=idx.tolist(), n_frames=int(e.meta.n_frames), rig_size=[int(e.rig.cam1.width), int(e.rig.cam1.height)]))
    return out


def _rerun(job: dict) -> dict:
    """One episode: its re-runs' tool positions at the compared frame (worker process)."""
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    from dreamitate_jax.camera import StereoRig
    from dreamitate_jax.sim import demonstrator as dm
    from dreamitate_jax.sim.tasks import push_shape as ps

    rig = StereoRig.paper_default().crop_resize(*job["rig_size"])
    cfg = dm.DemoConfig(fps=job["fps"], hand=True, steps=1)
    scene = ps.make_scene(dm.scene_key(job["seed"]), "test", rig=rig)
    res = dict(episode=job["episode"], reruns=[])
    if job["check"]:
        r = dm.run_demonstration("push_shape", job["seed"], "test", rig=rig, cfg=cfg, scene=scene)
        got = np.asarray(r.T_world_tool)[job["frame"], :3, 3]
        err = float(np.linalg.norm(got - np.asarray(job["demo_xyz"])))
        if err > 1e-6:
            raise RuntimeError(f"{job['episode']}: the re-run with the episode's own seed {job['seed']} ends "
                               f"{err * 1e3:.3f} mm from the recorded tool; the scene or the settings differ")
        res["self_check_m"] = err
    for j, s in enumerate(job["rerun_seeds"]):
        t0 = time.time()
        try:
            r = dm.run_demonstration("push_shape", s, "test", rig=rig, cfg=cfg, scene=scene)
        except RuntimeError as e:  # no feasible plan with this draw: recorded, not fatal
            res["reruns"].append(dict(seed=s, error=str(e)[:200]))
            continue
        T = np.asarray(r.T_world_tool)
        xyz = T[min(job["frame"], len(T) - 1), :3, 3]
        clip = T[np.minimum(np.asarray(job["clip_frames"], int), len(T) - 1), :3, 3]  # every compared-able frame
        res["reruns"].append(dict(seed=s, xyz=[round(float(v), 5) for v in xyz], success=bool(r.success),
                                  xyz_clip=np.round(clip, 5).tolist(),
                                  dist_m=float(np.linalg.norm(xyz - np.asarray(job["demo_xyz"]))),
                                  seconds=round(time.time() - t0, 2)))
    return res


def _load_generations(paths) -> dict[str, list[dict]]:
    """episode name -> its dreams (one per generations.json that tracked it): the dream's end
    point, the packed clip position P5 compared it at (``frame``) and P5's recorded tool there.
    A dream that was never tracked counts as a miss (``xyz`` None)."""
    by_ep: dict[str, list[dict]] = {}
    for g in paths:
        rec = json.loads(Path(g).read_text())
        for row in rec["per_episode"]:
            d = dict(xyz=None)
            if "dream_xyz" in row:
                d = dict(xyz=np.asarray(row["dream_xyz"], float), frame=int(row["frame"]),
                         demo_xyz=np.asarray(row["demo_xyz"], float))
            by_ep.setdefault(row["episode"], []).append(d)
    return by_ep


def summarise(rows: list[dict], radius: float, generations: dict | None = None) -> dict:
    d = np.array([r["dist_m"] for row in rows for r in row["reruns"] if "dist_m" in r])
    per_scene = np.array([np.mean([r["dist_m"] <= radius for r in row["reruns"] if "dist_m" in r])
                          for row in rows if any("dist_m" in r for r in row["reruns"])])
    moved = np.array([row["moved_m"] for row in rows])
    boot = np.random.default_rng(0).integers(0, len(per_scene), (10000, len(per_scene))) if len(per_scene) else None
    out = dict(scenes=len(rows), reruns=int(d.size), radius_m=radius,
               errors=sum(1 for row in rows for r in row["reruns"] if "error" in r),
               hit_fraction=float(np.mean(d <= radius)) if d.size else None,
               within_5cm=float(np.mean(d <= 0.05)) if d.size else None,
               median_dist_m=float(np.median(d)) if d.size else None,
               p90_dist_m=float(np.percentile(d, 90)) if d.size else None,
               hit_fraction_scene_mean=float(per_scene.mean()) if per_scene.size else None,
               hit_fraction_ci95=[float(v) for v in np.percentile(per_scene[boot].mean(1), [2.5, 97.5])]
               if boot is not None else None,  # bootstrap over the scenes
               scenes_all_hit=int(np.sum(per_scene == 1.0)), scenes_none_hit=int(np.sum(per_scene == 0.0)),
               median_moved_m=float(np.median(moved)))
    if generations:
        near, rec, per_scene_near = [], [], {}
        for row in rows:
            for g in generations.get(row["episode"], []):
                if g["xyz"] is None:  # untracked: a miss, as in P5
                    near.append(np.inf), rec.append(np.inf)
                    continue
                # every demonstration at the frame P5 compared this dream at (its last tracked
                # frame: clip position ``frame`` = clip_frames[frame - 1])
                k = g["frame"] - 1
                ends = [g["demo_xyz"]] + [np.asarray(r["xyz_clip"][k] if "xyz_clip" in r else r["xyz"])
                                          for r in row["reruns"] if "xyz" in r]
                near.append(min(float(np.linalg.norm(g["xyz"] - e)) for e in ends))
                per_scene_near.setdefault(row["episode"], []).append(near[-1])
                rec.append(float(np.linalg.norm(g["xyz"] - g["demo_xyz"])))
        near, rec = np.array(near), np.array(rec)
        # the dreams' own spread: pairs of tracked dreams of one scene, and how far each dream's
        # tool ends from where the recorded tool first appears (the demonstrator: median_moved_m)
        pairs, moved = [], []
        for row in rows:
            pts = [g["xyz"] for g in generations.get(row["episode"], []) if g["xyz"] is not None]
            pairs += [float(np.linalg.norm(p - q)) for i, p in enumerate(pts) for q in pts[i + 1:]]
            moved += [float(np.linalg.norm(p - np.asarray(row["first_xyz"]))) for p in pts]
        if near.size:
            out["dreams"] = dict(n=int(near.size), hit_recorded=float(np.mean(rec <= radius)),
                                 median_recorded_m=float(np.median(rec)),
                                 hit_any_demonstration=float(np.mean(near <= radius)),
                                 median_nearest_demonstration_m=float(np.median(near)),
                                 scenes_any_dream_hits_any_demonstration=int(sum(
                                     any(min_d <= radius for min_d in per) for per in per_scene_near.values())),
                                 median_moved_m=float(np.median(moved)) if moved else None,
                                 pairs=len(pairs), median_pair_dist_m=float(np.median(pairs)) if pairs else None,
                                 pairs_within_radius=float(np.mean(np.array(pairs) <= radius)) if pairs else None)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", help="test episodes (dreamitate collect --split test); not needed with --report")
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--reruns", type=int, default=4, help="re-runs of the demonstrator per scene")
    ap.add_argument("--size", default="192x112", help="the clip size P5 packs (the compared frame comes from it)")
    ap.add_argument("--radius", type=float, default=0.02)
    ap.add_argument("--check", type=int, default=4, help="episodes whose own-seed re-run must reproduce the record")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--generations", nargs="*", default=[], help="small_model_generations.py outputs to score too")
    ap.add_argument("--out", required=True)
    ap.add_argument("--report", action="store_true",
                    help="no re-runs: summarise OUT/agreement.json again (with --generations: score those dreams)")
    a = ap.parse_args(argv)
    if a.report:
        rec = json.loads((Path(a.out) / "agreement.json").read_text())
        summary = summarise(rec["per_episode"], a.radius, _load_generations(a.generations) if a.generations else None)
        print(json.dumps(summary, indent=1))
        return 0
    if not a.data:
        ap.error("--data is needed (except with --report)")
    from dreamitate_jax.camera import atomic_write_text
    from dreamitate_jax.data import episode as ep

    try:
        w, h = (int(v) for v in a.size.lower().split("x"))
    except ValueError:
        raise ValueError(f"--size: expected WxH, got {a.size!r}") from None
    if a.reruns < 1 or a.n < 1:
        raise ValueError("--n and --reruns must be at least 1")
    paths = ep.list_episodes(a.data).complete[: a.n]
    if not paths:
        raise ValueError(f"{a.data}: no complete episodes")
    frames = compare_frames(paths, w, h)
    # the scene is rebuilt with the rig the episode was recorded with (its size: 384x224 or so)
    jobs = [dict(episode=f["episode"], seed=f["seed"], fps=f["fps"], frame=f["frame"], demo_xyz=f["demo_xyz"],
                 clip_frames=f["clip_frames"], rig_size=f["rig_size"], check=i < a.check,
                 rerun_seeds=[RERUN_SEED0 + 7919 * j + i for j in range(a.reruns)]) for i, f in enumerate(frames)]
    t0 = time.time()
    # spawned, not forked: the parent has JAX (threads) loaded by the clip loader
    with ProcessPoolExecutor(max_workers=a.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        results = list(pool.map(_rerun, jobs))
    rows = []
    for f, r in zip(frames, results):
        rows.append(dict(f, moved_m=float(np.linalg.norm(np.asarray(f["demo_xyz"]) - np.asarray(f["first_xyz"]))),
                         **{k: v for k, v in r.items() if k != "episode"}))
    summary = summarise(rows, a.radius, _load_generations(a.generations) if a.generations else None)
    summary["seconds"] = round(time.time() - t0, 1)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "agreement.json", json.dumps(dict(summary=summary, per_episode=rows)))
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
