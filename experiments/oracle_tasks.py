"""Oracle dreams on the success-rate tasks (rotation, scooping, sweeping): does the policy's
tracker, at the small models' resolution, recover what the demonstrator did well enough for the
robot to do the task?

For each test scene (``evaluate.trial_seed(seed + i, 0)``) the demonstrator's own clip is
rendered at the model's resolution and packed as the video model packs its output
(:func:`dreamitate_jax.policy.oracle.demonstration_clip`); it goes through the evaluation harness
(one rollout, one chunk, C MuJoCo) twice: with the policy's real tracker (each tool tracked on
its own, fused, checked with the task's plan limits) and with the true tool poses of the same
frames. Written per scene: both outcomes, the flag reason if any, and per tool the tracked
frames and the median / worst translation and rotation error of the valid ones.

    python experiments/oracle_tasks.py --task sweeping [--n 8] [--seed 0] [--size 192x112] [--out out/oracle_<task>]
        [--color-select W] [--color-weight W]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def run_scene(task: str, s: int, width: int, height: int, out: Path, track_real) -> dict:
    from dreamitate_jax import evaluate as ev
    from dreamitate_jax.data.clips import task_spec
    from dreamitate_jax.policy import dreamitate as dp
    from dreamitate_jax.policy.oracle import demonstration_clip, oracle_generate_fn
    from dreamitate_jax.tracking.track import TrackResult
    from oracle_gap import pose_errors

    adapter = ev.task_adapter(task)
    video, T_true, demo = demonstration_clip(ev.trial_seed(s, 0), width, height, task=adapter.name)
    K = len(adapter.tools)
    T_true_k = T_true[:, None] if K == 1 else T_true
    cfg = dp.PolicyConfig(width=width, height=height, samples=1, tool=adapter.tool, fps=float(task_spec(task).fps),
                          **adapter.plan_limits)
    rec = {}

    def tracked(f1, f2, rig, b1, b2):
        rec["res"] = track_real(f1, f2, rig, b1, b2)
        rec["rig"] = rig
        return rec["res"]

    def truth(f1, f2, rig, b1, b2):
        Tc = np.linalg.inv(np.asarray(rig.T_world_cam1, np.float64)) @ T_true_k
        n = len(Tc)
        one = lambda T: TrackResult(T, T, T, T, np.ones(n), np.ones((n, 2)), np.ones((n, 2), bool), np.ones(n, bool))
        res = tuple(one(Tc[:, k]) for k in range(K))
        return res[0] if K == 1 else res

    row = dict(seed=s, demo_success=bool(demo.success))
    for name, tf in (("tracked", tracked), ("true_poses", truth)):
        pol = dp.DreamitatePolicy(cfg, oracle_generate_fn(video), tf)
        ecfg = ev.EvalConfig(task=adapter.name, split="test", trials=1, seed=s, resample=0, backend="c",
                             camera_size=(width, height), figures=0, videos=0, progress=False)
        res = ev.evaluate(pol, ecfg, out / f"seed_{s}" / name, checkpoint="oracle:demonstrator", log=lambda *a: None)
        t = res["per_trial"][0]
        row[f"{name}_success"] = bool(t["success"])
        for h in adapter.headline[1:]:
            row[f"{name}_{h}"] = float(t[h])
        row[f"{name}_flagged"] = res["flagged"][0]["reason"] if res["flagged"] else ""
    results = rec["res"] if K > 1 else (rec["res"],)
    for k, (tool, r) in enumerate(zip(adapter.tools, results)):
        valid = np.asarray(r.valid, bool)
        T_w = np.asarray(dp.camera_to_world(np.asarray(r.T_cam1_tool), rec["rig"].T_world_cam1), np.float64)
        dt, dr, _ = pose_errors(T_w, T_true_k[:, k], dp.symmetry_rotations(tool))
        row[tool] = dict(valid=int(valid.sum()), frames=len(valid),
                         trans_mm_median_max=[round(float(np.median(dt[valid])), 2), round(float(dt[valid].max()), 2)]
                         if valid.any() else None,
                         rot_deg_median_max=[round(float(np.median(dr[valid])), 2), round(float(dr[valid].max()), 2)]
                         if valid.any() else None)
    return row


def main(argv=None):
    import os

    os.environ.setdefault("MUJOCO_GL", "osmesa")
    from dreamitate_jax import evaluate as ev
    from dreamitate_jax.camera import atomic_write_text
    from dreamitate_jax.jaxcache import enable_compilation_cache
    from dreamitate_jax.policy import dreamitate as dp

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, help="rotation | scooping | sweeping")
    p.add_argument("--n", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", default="192x112")
    p.add_argument("--out", default=None)
    p.add_argument("--color-select", type=float, default=None,
                   help="the weight of the candidates' colour cost (TrackConfig.color_select); default: "
                        "default_track_config's (0.5 for a tool with accents, the scooper)")
    p.add_argument("--color-weight", type=float, default=None,
                   help="the LM's chromaticity residual weight (RefineConfig.color_weight); default: 0")
    a = p.parse_args(argv)
    enable_compilation_cache()  # the tracker compiles for ~1 min on a CPU; reruns load it
    adapter = ev.task_adapter(a.task)
    W, H = (int(v) for v in a.size.split("x"))
    out = Path(a.out or f"out/oracle_{adapter.name}")
    out.mkdir(parents=True, exist_ok=True)
    config = None
    if a.color_weight is not None or a.color_select is not None:
        import dataclasses

        if len(adapter.tools) > 1:
            raise SystemExit("--color-select / --color-weight: one tool only")
        config = dp.default_track_config(W, H, adapter.tool)
        if a.color_weight is not None:
            config = dataclasses.replace(config, refine=dataclasses.replace(config.refine, color_weight=a.color_weight))
        if a.color_select is not None:
            config = dataclasses.replace(config, color_select=a.color_select)
    track_real = dp.make_tools_track_fn(adapter.tool, (W, H), config)
    res_path = out / "oracle_tasks.json"
    rows = json.loads(res_path.read_text())["rows"] if res_path.exists() else []
    done = {r["seed"] for r in rows}
    t0 = time.time()
    for s in range(a.seed, a.seed + a.n):
        if s in done:
            continue
        try:
            row = run_scene(adapter.name, s, W, H, out, track_real)
        except RuntimeError as e:
            print(f"seed {s}: skipped ({e})", flush=True)
            continue
        rows.append(row)
        print(json.dumps(row), f"[{time.time() - t0:.0f} s]", flush=True)
        summary = dict(task=adapter.name, size=a.size, scenes=len(rows),
                       tracked_successes=sum(r["tracked_success"] for r in rows),
                       true_poses_successes=sum(r["true_poses_success"] for r in rows),
                       flagged=sum(bool(r["tracked_flagged"]) for r in rows))
        atomic_write_text(res_path, json.dumps(dict(summary=summary, rows=rows), indent=1))
    print(json.dumps(json.loads(res_path.read_text())["summary"], indent=1))


if __name__ == "__main__":
    main()
