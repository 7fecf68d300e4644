"""How much of the P7 push-shape score comes from knowing the goal: competent pushes towards the
*wrong* target, through the same harness, on the same test scenes.

Each rollout's "dream" is the human-like demonstrator's own video (an oracle dream, as in
``dreamitate demo --oracle``) of the test scene with its target replaced by another one drawn from
the task's own target distribution (6-12 cm from the start, yaw within +-30 deg, reachable with at
most two pushes: ``push_shape.make_scene``). The policy tracks it, checks it, executes it on the
robot and is scored against the scene's *true* target, best of ``--samples`` rollouts, one chunk
(an oracle dream cannot re-plan from the new state). ``--target true`` runs the true target's
oracle dream instead (the loop's upper bound on these scenes).

The same scenes' model figure with the same settings (best of 4, the first chunk only) comes
from a P7 run's trial files: ``--model-trials DIR`` (e.g.
``experiments/runs/p7_small_wip_2026-12-25/trials``) prints it beside.

    python experiments/goal_baseline.py --trials 32 --samples 4 --out out/goal_wrong
    python experiments/goal_baseline.py --trials 32 --samples 1 --target true --out out/goal_true \
        --model-trials experiments/runs/p7_small_wip_2026-12-25/trials

Trials are finished and kept one at a time (``dreamitate evaluate``'s trial files), so a stopped
run resumes. ``--report DIR...`` prints the runs side by side with the goal-direction statistics
(:func:`goal_direction`: does the push move the shape towards the target at all?).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def wrong_target(scene, seed: int, rollout: int, attempt: int, tries: int = 64) -> np.ndarray:
    """A target drawn as ``make_scene`` draws them (around the scene's start), from a stream of
    ``(seed, rollout, attempt)``, reachable with at most two pushes."""
    from dreamitate_jax.sim.tasks import push_shape as ps

    rng = np.random.default_rng([int(seed), int(rollout), int(attempt), 0x60A1])
    start = np.asarray(scene.meta["start"], float)
    for _ in range(tries):
        t = ps._draw_target(rng, start)
        if ps.target_reachable(scene.meta["shape"], start, t):
            return t
    raise RuntimeError(f"no reachable target for {scene.meta['shape']!r} in {tries} draws")


def dream_table(trials: int, seed: int, samples: int, resample: int, width: int, height: int, mode: str):
    """{sample key bytes: (trial, rollout, attempt)} for every key the harness draws for the first
    chunk (``evaluate._trial_key``, folded as ``act_many`` folds it), and a function making the
    dream of one entry."""
    import jax

    from dreamitate_jax import evaluate as ev
    from dreamitate_jax.camera import StereoRig
    from dreamitate_jax.policy.oracle import demonstration_clip
    from dreamitate_jax.sim.demonstrator import scene_key
    from dreamitate_jax.sim.tasks import push_shape as ps

    table = {}
    for i in range(trials):
        for r in range(samples):
            k = jax.random.fold_in(jax.numpy.asarray(ev._trial_key(seed, i, 0, 0)), r)
            table[np.asarray(k).tobytes()] = (i, r, 0)
            for a in range(1, resample + 1):  # a flagged plan's re-sample: one observation, sample 0
                k = jax.random.fold_in(jax.random.fold_in(jax.numpy.asarray(ev._trial_key(seed, i, 0, a)), r), 0)
                table[np.asarray(k).tobytes()] = (i, r, a)
    rig = StereoRig.paper_default().crop_resize(width, height)
    cache = {}

    def dream(i, r, a):
        if (i, r, a) not in cache:
            s = ev.trial_seed(seed, i)
            scene = ps.make_scene(scene_key(s), "test", rig=rig)
            target = scene.meta["target"] if mode == "true" else wrong_target(scene, s, r, a)
            scene = dataclasses.replace(scene, meta=dict(scene.meta, target=np.asarray(target, float)))
            try:
                video, _, res = demonstration_clip(s, width, height, scene=scene)
                metrics = dict(res.metrics)
            except (RuntimeError, ValueError) as e:  # no push plan: a dream without the tool, flagged
                video, metrics = np.zeros((25, height, width, 3), np.uint8), dict(iou=float("nan"), error=str(e))
            cache.clear()  # one clip at a time: videos are 25 x H x W x 3
            cache[(i, r, a)] = (video, np.asarray(target, float), metrics)
        return cache[(i, r, a)]

    return table, dream


def model_first_chunk(trial_dir: Path, n: int) -> dict:
    """A P7 run's push-shape score with the first chunk only (best of its rollouts), per trial."""
    from dreamitate_jax import evaluate as ev

    out = {}
    for i in range(n):
        p = trial_dir / f"trial_{i:05d}.json"
        if not p.is_file():
            continue
        rec = json.loads(p.read_text())
        first = [dict(r, chunks=r["chunks"][:1]) for r in rec["rollouts"]]
        out[i] = dict(ev._push_best(first), both=rec["iou"], start=rec["start"]["iou"])
    return out


def goal_direction(trial_dir: Path, n: int, chunk: int = 0) -> dict:
    """Where the first ``chunk + 1`` chunks moved each rollout's shape, against the goal: the
    cosine between the shape's displacement and the start-to-target direction (rollouts that moved
    it more than 1 cm), and the progress along that direction as a fraction of the distance (all
    rollouts). A goal-blind pusher has a mean cosine near 0."""
    cos, prog, moved, total, per_scene = [], [], 0, 0, {}
    for i in range(n):
        p = trial_dir / f"trial_{i:05d}.json"
        if not p.is_file():
            continue
        rec = json.loads(p.read_text())
        s, g = np.asarray(rec["meta"]["start"][:2], float), np.asarray(rec["meta"]["target"][:2], float)
        u = (g - s) / np.linalg.norm(g - s)
        scene_cos = []
        for ro in rec["rollouts"]:
            d = np.asarray(ro["chunks"][min(chunk, len(ro["chunks"]) - 1)]["pose"][:2], float) - s
            total += 1
            prog.append(float(d @ u / np.linalg.norm(g - s)))
            if np.linalg.norm(d) > 0.01:
                moved += 1
                cos.append(float(d @ u / np.linalg.norm(d)))
                scene_cos.append(cos[-1])
        if scene_cos:
            per_scene[i] = float(np.mean(scene_cos))
    cos = np.asarray(cos)
    return dict(rollouts=total, moved=moved, mean_cos=float(cos.mean()) if moved else float("nan"),
                median_cos=float(np.median(cos)) if moved else float("nan"),
                frac_within_45deg=float(np.mean(cos > np.cos(np.pi / 4))) if moved else float("nan"),
                median_progress=float(np.median(prog)) if prog else float("nan"), per_scene_cos=per_scene)


def paired(a: dict, b: dict, n_boot: int = 10000) -> dict:
    """``a`` against ``b`` (per-scene values keyed by trial) over the scenes both have: how often
    ``a`` is higher, the mean difference with a bootstrap 95% interval over scenes, and the
    two-sided Wilcoxon signed-rank p (scipy)."""
    from scipy.stats import wilcoxon

    keys = sorted(set(a) & set(b))
    x, y = np.array([a[k] for k in keys]), np.array([b[k] for k in keys])
    d = x - y
    boot = d[np.random.default_rng(0).integers(0, len(d), (n_boot, len(d)))].mean(1)
    return dict(scenes=len(keys), higher=int((d > 0).sum()), mean_diff=float(d.mean()),
                ci95=[float(v) for v in np.percentile(boot, [2.5, 97.5])], wilcoxon_p=float(wilcoxon(x, y).pvalue))


def report(folders, model_trials, n: int) -> None:
    """One line per run folder (and the model's first chunk): best-of-rollouts mIoU and the
    goal-direction statistics of :func:`goal_direction`; with the model, each folder's paired
    comparison with it (:func:`paired`: IoU, and the per-scene mean cosine to the goal)."""
    rows = []
    if model_trials:
        m = model_first_chunk(Path(model_trials), n)
        rows.append((f"model {model_trials} (first chunk)", {i: v["iou"] for i, v in m.items()},
                     goal_direction(Path(model_trials), n)))
    for f in folders:
        recs = [json.loads(p.read_text()) for p in sorted((Path(f) / "trials").glob("trial_*.json"))]
        rows.append((str(f), {r["trial"]: r["iou"] for r in recs if r["trial"] < n}, goal_direction(Path(f) / "trials", n)))
    for name, iou, gd in rows:
        print(f"{name}: {len(iou)} scenes, mIoU {np.mean(list(iou.values())):.3f}; moved {gd['moved']}/{gd['rollouts']} "
              f"rollouts; cosine to the goal mean {gd['mean_cos']:.2f}, median {gd['median_cos']:.2f}, within 45 deg "
              f"{gd['frac_within_45deg']:.2f}; progress median {gd['median_progress']:.2f}")
    if model_trials:
        _, m_iou, m_gd = rows[0]
        for name, iou, gd in rows[1:]:
            for what, a, b in (("IoU", m_iou, iou), ("per-scene mean cosine", m_gd["per_scene_cos"], gd["per_scene_cos"])):
                c = paired(a, b)
                print(f"  model vs {name}, {what}: higher in {c['higher']} of {c['scenes']}, mean difference "
                      f"{c['mean_diff']:+.3f} (95% {c['ci95'][0]:+.3f} to {c['ci95'][1]:+.3f}), Wilcoxon p = "
                      f"{c['wilcoxon_p']:.3f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=32)
    ap.add_argument("--samples", type=int, default=4, help="rollouts per scene (best of)")
    ap.add_argument("--resample", type=int, default=1, help="new dreams for a flagged plan (another wrong target)")
    ap.add_argument("--target", choices=["wrong", "true"], default="wrong")
    ap.add_argument("--seed", type=int, default=0, help="the evaluation's seed (P7: 0)")
    ap.add_argument("--camera-size", default="384x224", help="observation size (P7's)")
    ap.add_argument("--size", default="192x112", help="dream / model size")
    ap.add_argument("--block", type=int, default=4)
    ap.add_argument("--out", default=None, help="the run's folder (required unless --report)")
    ap.add_argument("--model-trials", default=None, help="a P7 run's trials folder: its first-chunk score beside")
    ap.add_argument("--report", nargs="*", default=None, metavar="DIR",
                    help="no run: the table of these finished runs' folders (and --model-trials)")
    args = ap.parse_args(argv)
    if args.report is not None:
        report(args.report, args.model_trials, args.trials)
        return 0
    if args.out is None:
        ap.error("--out is required")
    os.environ.setdefault("MUJOCO_GL", "osmesa")

    from dreamitate_jax import evaluate as ev
    from dreamitate_jax.policy import dreamitate as dp

    W, H = (int(v) for v in args.size.split("x"))
    cam = tuple(int(v) for v in args.camera_size.split("x"))
    table, dream = dream_table(args.trials, args.seed, args.samples, args.resample, W, H, args.target)
    used = {}

    def generate_fn(images1, images2, keys):
        vids = []
        for k in np.asarray(keys):
            entry = table.get(np.asarray(k, np.uint32).tobytes())
            if entry is None:
                raise KeyError("goal_baseline: a sample key the harness was not expected to draw")
            video, target, metrics = dream(*entry)
            used[entry] = dict(target=target.tolist(), demo_iou_to_its_target=float(metrics["iou"]))
            vids.append(video)
        return np.stack(vids)

    cfg = dp.PolicyConfig(width=W, height=H, samples=args.samples)
    # the model policy's own tracker (DreamitatePolicy.from_parts)
    policy = dp.DreamitatePolicy(cfg, generate_fn, dp.make_tools_track_fn("pusher", (W, H)), pad_batches=False)
    ecfg = ev.EvalConfig(task="push_shape", split="test", trials=args.trials, seed=args.seed, samples=args.samples,
                         chunks=1, resample=args.resample, backend="c", camera_size=cam, target_overlay=True,
                         block=args.block, figures=2, videos=1, progress=False)
    res = ev.evaluate(policy, ecfg, args.out, checkpoint=None)
    ev.print_results(res, Path(args.out))
    doc = dict(mode=args.target, trials=args.trials, samples=args.samples, chunks=1, resample=args.resample,
               mIoU=res["mIoU"], mean_rot_err_deg=res["mean_rot_err_deg"], start_mIoU=res["start_mIoU"],
               per_trial=res["per_trial"], dreams=[dict(trial=k[0], rollout=k[1], attempt=k[2], **v)
                                                   for k, v in sorted(used.items())])
    if args.model_trials:
        m = model_first_chunk(Path(args.model_trials), args.trials)
        common = [t["trial"] for t in res["per_trial"] if t["trial"] in m]
        if common:
            doc["model_first_chunk"] = dict(
                trials=len(common), mIoU=float(np.mean([m[i]["iou"] for i in common])),
                mean_rot_err_deg=float(np.mean([m[i]["rot_err_deg"] for i in common])),
                mIoU_both_chunks=float(np.mean([m[i]["both"] for i in common])))
            print(f"[goal] model ({args.model_trials}), same scenes, first chunk, best of its rollouts: mIoU "
                  f"{doc['model_first_chunk']['mIoU']:.3f}, rotation error "
                  f"{doc['model_first_chunk']['mean_rot_err_deg']:.1f} deg (both chunks: "
                  f"{doc['model_first_chunk']['mIoU_both_chunks']:.3f})")
    ev._atomic_json(Path(args.out) / "goal_baseline.json", doc)
    print(f"[goal] {args.target} target, best of {args.samples}, 1 chunk: mIoU {res['mIoU']:.3f} "
          f"(start {res['start_mIoU']:.3f}), rotation error {res['mean_rot_err_deg']:.1f} deg")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
