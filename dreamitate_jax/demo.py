"""``dreamitate demo``: the whole Dreamitate loop on a few held-out push-shape scenes.

With the shipped small model (``assets/checkpoints/push_shape_small`` when a better model is
put there, else the work-in-progress ``push_shape_small_wip``: 192x112, trained on our simulated
human-like demonstrations; on the 32 test scenes of P7 it reaches an mIoU of 0.397 against the
paper's 0.731, no better than competent pushes to wrong targets, experiments/RESULTS.md) it runs
the evaluation harness
(:mod:`dreamitate_jax.evaluate`) on ``--trials`` test scenes (unseen shapes: digits and
polygons): render the stereo pair without the robot, generate stereo videos of the tool doing
the task, track the tool in both views and fuse them, execute the trajectory with the
simulated UR5e, score the push (IoU with the target, rotation error; the best of the
rollouts). It prints the metrics and where the pictures and the video are. On a CPU the
defaults (2 scenes, 1 rollout each, re-sampled once if its tracking fails, 1 chunk) are sized
for a few minutes; the paper-size evaluation is ``dreamitate evaluate --trials 32 --samples 4``
on a GPU. ``oracle=True`` (``--oracle``), or no model in the repository, runs the loop behind
the generator on oracle dreams instead (:func:`run_oracle_demo`).
"""
from __future__ import annotations

import os
import time
from pathlib import Path

DEFAULT_CHECKPOINT = Path("assets") / "checkpoints" / "push_shape_small"
# shipped until a model that reaches the paper's figures replaces it as DEFAULT_CHECKPOINT
WIP_CHECKPOINT = Path("assets") / "checkpoints" / "push_shape_small_wip"


def default_checkpoint() -> Path:
    """The shipped model: ``assets/checkpoints/push_shape_small`` of the repository (or of the
    current folder), else ``push_shape_small_wip``; the first candidate if neither exists."""
    root = Path(__file__).resolve().parents[1]
    cands = [p for rel in (DEFAULT_CHECKPOINT, WIP_CHECKPOINT) for p in (root / rel, rel)]
    return next((p for p in cands if p.is_dir()), cands[0])


def run_demo(out_dir: str = "out/demo", seed: int = 0, checkpoint: str | None = None, trials: int = 2,
             samples: int = 1, chunks: int = 1, steps: int | None = None, progress: bool = True,
             oracle: bool = False) -> int:
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    from .evaluate import EvalConfig, _overlay_setting, evaluate, load_policy, print_results

    if oracle:
        if checkpoint is not None:
            raise ValueError("--oracle runs without a model: leave out --checkpoint")
        return run_oracle_demo(out_dir, seed, trials, progress)
    ck = Path(checkpoint) if checkpoint is not None else default_checkpoint()
    if not ck.is_dir():
        if checkpoint is not None:
            raise ValueError(f"--checkpoint: folder {ck} is missing")
        print(f"[demo] no trained video model at {DEFAULT_CHECKPOINT} or {WIP_CHECKPOINT}")
        return run_oracle_demo(out_dir, seed, trials, progress)
    t0 = time.time()
    print(f"[demo] loading {ck}")
    policy, info = load_policy(str(ck), "push_shape", steps=steps)
    print(f"[demo] model {policy.cfg.width}x{policy.cfg.height}, {policy.cfg.num_steps} sampler steps, "
          f"steps of its last training run: {info.get('train_steps', '?')} (pipeline.json's train_steps)")
    if ck.name == WIP_CHECKPOINT.name:
        print(f"[demo] {ck.name} is a work-in-progress model: its pushes point at the goal more often than "
              "chance, but its push-shape score is not yet better than goal-blind pushes' (its README.md, "
              "experiments/RESULTS.md); `dreamitate demo --oracle` runs the loop on oracle dreams")
    cfg = EvalConfig(task="push_shape", split="test", trials=trials, seed=seed, samples=samples, chunks=chunks,
                     resample=1, backend="auto", target_overlay=_overlay_setting("auto", info), block=trials,
                     figures=trials, videos=1, progress=progress)
    res = evaluate(policy, cfg, out_dir, checkpoint=str(ck))
    print_results(res, out_dir)
    for t in res["per_trial"]:
        print(f"  trial {t['trial']} ({t['shape']}): IoU {t['start_iou']:.3f} -> {t['iou']:.3f}, "
              f"rotation error {t['rot_err_deg']:.1f} deg")
    for f in res["flagged"][:8]:
        print(f"  flagged plan: trial {f['trial']} rollout {f['rollout']} chunk {f['chunk']}: {f['reason']}")
    out = Path(out_dir)
    figs = sorted((out / "figures").glob("*.png"))
    vids = sorted((out / "videos").glob("*.mp4"))
    print(f"[demo] pictures: {', '.join(str(p) for p in figs) or 'none'}")
    print(f"[demo] videos: {', '.join(str(p) for p in vids) or 'none'}")
    print(f"[demo] done in {time.time() - t0:.0f} s")
    return 0


def run_oracle_demo(out_dir: str, seed: int, trials: int, progress: bool = True, width: int = 192,
                    height: int = 112) -> int:
    """The loop behind the generator when no trained model is present: each test scene's oracle
    dream (the demonstrator's own video of it, :mod:`dreamitate_jax.policy.oracle`) goes through
    the policy's tracking, fusion, checks and the robot's execution, scored by the task metric.
    Printed and written as "oracle dreams" -- an ablation, not the model's result."""
    from . import evaluate as ev
    from .policy import dreamitate as dp
    from .policy.oracle import demonstration_clip, oracle_generate_fn

    t0 = time.time()
    print("[demo] Running the loop behind the generator with ORACLE DREAMS: each "
          "scene's stereo video is the human-like demonstrator's own push, rendered by MuJoCo; tracking, fusion, "
          "IK, execution and scoring are the real ones.")
    cfg = dp.PolicyConfig(width=width, height=height, samples=1)
    track = dp.make_tools_track_fn("pusher", (width, height))  # the model policy's own tracker
    out, done, s = Path(out_dir), 0, seed
    while done < trials and s < seed + 4 * trials:  # scenes the demonstrator can solve (some have no push plan)
        try:
            video, _, demo = demonstration_clip(ev.trial_seed(s, 0), width, height)
        except RuntimeError as e:
            print(f"  scene of seed {s}: skipped, no oracle dream ({e})")
            s += 1
            continue
        policy = dp.DreamitatePolicy(cfg, oracle_generate_fn(video), track)
        ecfg = ev.EvalConfig(task="push_shape", split="test", trials=1, seed=s, samples=1, chunks=1,
                             resample=0, backend="c", camera_size=(width, height), target_overlay=False,
                             figures=1, videos=1, progress=progress)
        # no checkpoint: the trials' fingerprint is that of the scene, the loop and the policy
        # (the harness digests a checkpoint's files, and an oracle has none)
        res = ev.evaluate(policy, ecfg, out / f"seed_{s}", checkpoint=None)
        t = res["per_trial"][0]
        print(f"  seed {s} ({t['shape']}; the demonstrator itself reached IoU {demo.metrics['iou']:.3f}): robot IoU "
              f"{t['start_iou']:.3f} -> {t['iou']:.3f}, rotation error {t['rot_err_deg']:.1f} deg"
              + ("" if not res["flagged"] else f", flagged: {res['flagged'][0]['reason']}"))
        done, s = done + 1, s + 1
    print(f"[demo] pictures: {', '.join(str(p) for p in sorted(out.glob('seed_*/figures/*.png'))) or 'none'}")
    print(f"[demo] videos: {', '.join(str(p) for p in sorted(out.glob('seed_*/videos/*.mp4'))) or 'none'}")
    print(f"[demo] done in {time.time() - t0:.0f} s (oracle dreams: not the video model's result)")
    return 0
