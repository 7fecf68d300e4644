"""Where the loop behind the generator loses the demonstrator's push: tracking, or execution.

For each test scene (``evaluate.trial_seed(seed + i, 0)``, as ``dreamitate demo`` numbers them)
the demonstrator's own 2-s push is rendered as an oracle dream at the model's resolution
(:func:`dreamitate_jax.policy.oracle.demonstration_clip`) and goes through the evaluation
harness (:func:`dreamitate_jax.evaluate.evaluate`, one rollout, one chunk, C MuJoCo) twice:

- **tracked**: the policy's real tracker, fusion, symmetry unwrap, checks and fill;
- **true poses**: the same policy path with the tracker replaced by the demonstrator's true tool
  poses of the same frames (so everything but tracking is identical).

The per-frame tracking error of the first run against the true poses (translation in mm;
rotation in deg, the smaller over the tool's symmetries; yaw of the tool about the world
vertical) is written beside both scores, so the gap between the two runs is attributed.

    python experiments/oracle_gap.py [--n 32] [--seed 0] [--size 192x112] [--out out/oracle_gap]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def pose_errors(T_est, T_true, symmetries):
    """Per-frame (translation mm, rotation deg, heading deg) of ``T_est (T, 4, 4)`` against
    ``T_true``; rotation and heading (the yaw of an axis-down tool,
    :func:`dreamitate_jax.tracking.metrics.heading_error_deg`) the smaller over the tool's
    symmetries ``(K, 3, 3)`` (tool frame)."""
    from dreamitate_jax.tracking.metrics import heading_error_deg

    T_est, T_true = np.asarray(T_est, np.float64), np.asarray(T_true, np.float64)
    dt = np.linalg.norm(T_est[:, :3, 3] - T_true[:, :3, 3], axis=-1) * 1000
    c = (np.einsum("tkij,tij->tk", T_est[:, None, :3, :3] @ np.asarray(symmetries), T_true[:, :3, :3]) - 1) / 2
    rot = np.degrees(np.arccos(np.clip(c, -1, 1))).min(-1)
    return dt, rot, heading_error_deg(T_est, T_true, symmetries)


def run_scene(s: int, width: int, height: int, out: Path, track_real) -> dict:
    from dreamitate_jax import evaluate as ev
    from dreamitate_jax import geometry as geo
    from dreamitate_jax.camera import atomic_write_npz
    from dreamitate_jax.policy import dreamitate as dp
    from dreamitate_jax.policy.oracle import demonstration_clip, oracle_generate_fn
    from dreamitate_jax.tracking.track import TrackResult

    video, T_true, demo = demonstration_clip(ev.trial_seed(s, 0), width, height)
    cfg = dp.PolicyConfig(width=width, height=height, samples=1)
    rec = {}

    def tracked(f1, f2, rig, b1, b2):
        rec["res"] = track_real(f1, f2, rig, b1, b2)
        rec["rig"] = rig
        (out / f"seed_{s}").mkdir(parents=True, exist_ok=True)  # what the tracker saw, for diagnosis
        atomic_write_npz(out / f"seed_{s}" / "track_inputs.npz", frames1=f1, frames2=f2, background1=b1, background2=b2,
                    T_world_tool_true=T_true, T_world_cam1=np.asarray(rig.T_world_cam1))
        return rec["res"]

    def truth(f1, f2, rig, b1, b2):
        Tc = np.asarray(geo.pose_inverse(np.asarray(rig.T_world_cam1, np.float64)) @ T_true, np.float32)
        n = len(Tc)
        one = np.ones(n, np.float32)
        return TrackResult(Tc, Tc, Tc, Tc, one, np.ones((n, 2), np.float32), np.ones((n, 2), bool), np.ones(n, bool))

    row = dict(seed=s, demo_iou=float(demo.metrics["iou"]))
    for name, tf in (("tracked", tracked), ("true_poses", truth)):
        pol = dp.DreamitatePolicy(cfg, oracle_generate_fn(video), tf)
        ecfg = ev.EvalConfig(task="push_shape", split="test", trials=1, seed=s, samples=1, chunks=1, resample=0,
                             backend="c", camera_size=(width, height), target_overlay=False, figures=0, videos=0,
                             progress=False)
        res = ev.evaluate(pol, ecfg, out / f"seed_{s}" / name, checkpoint="oracle:demonstrator", log=lambda *a: None)
        t = res["per_trial"][0]
        row.update(shape=t["shape"], start_iou=float(t["start_iou"]))
        row[f"{name}_iou"] = float(t["iou"])
        row[f"{name}_rot_err_deg"] = float(t["rot_err_deg"])
        row[f"{name}_flagged"] = res["flagged"][0]["reason"] if res["flagged"] else ""
    r = rec["res"]
    valid = np.asarray(r.valid, bool)
    T_w = np.asarray(dp.camera_to_world(np.asarray(r.T_cam1_tool), rec["rig"].T_world_cam1), np.float64)
    dt, dr, dy = pose_errors(T_w, T_true, dp.symmetry_rotations("pusher"))
    row.update(valid=int(valid.sum()), frames=len(valid),
               trans_err_mm=[round(float(x), 2) for x in dt], rot_err_deg=[round(float(x), 2) for x in dr],
               yaw_err_deg=[round(float(x), 2) for x in dy], valid_mask=valid.astype(int).tolist())
    return row


def summarise(rows):
    def cat(k):
        return np.concatenate([np.asarray(r[k])[np.asarray(r["valid_mask"], bool)] for r in rows]) if rows else np.zeros(0)

    dt, dr, dy = cat("trans_err_mm"), cat("rot_err_deg"), cat("yaw_err_deg")
    m = lambda k: float(np.mean([r[k] for r in rows]))
    q = lambda x, p: float(np.percentile(x, p)) if len(x) else float("nan")
    return dict(scenes=len(rows), mean_start_iou=m("start_iou"), mean_demo_iou=m("demo_iou"),
                mean_tracked_iou=m("tracked_iou"), mean_true_poses_iou=m("true_poses_iou"),
                median_tracked_rot_err_deg=float(np.median([r["tracked_rot_err_deg"] for r in rows])),
                median_true_poses_rot_err_deg=float(np.median([r["true_poses_rot_err_deg"] for r in rows])),
                flagged_tracked=sum(bool(r["tracked_flagged"]) for r in rows),
                valid_frames=f"{sum(r['valid'] for r in rows)} of {sum(r['frames'] for r in rows)}",
                trans_err_mm_median_p90=[q(dt, 50), q(dt, 90)], rot_err_deg_median_p90=[q(dr, 50), q(dr, 90)],
                yaw_err_deg_median_p90=[q(dy, 50), q(dy, 90)])


def main(argv=None):
    import os

    os.environ.setdefault("MUJOCO_GL", "osmesa")
    from dreamitate_jax.camera import atomic_write_text
    from dreamitate_jax.policy import dreamitate as dp
    from dreamitate_jax.sim import tools
    from dreamitate_jax.tracking.mesh import load_mesh

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=32)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", default="192x112")
    p.add_argument("--out", default="out/oracle_gap")
    a = p.parse_args(argv)
    from dreamitate_jax.jaxcache import enable_compilation_cache

    enable_compilation_cache()  # the tracker compiles for ~1 min on a CPU; reruns load it
    W, H = (int(v) for v in a.size.split("x"))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    track_real = dp.make_track_fn(load_mesh(tools.tool_mesh_path("pusher"), "m"), dp.tool_rgb("pusher"),
                                  dp.default_track_config(W, H, "pusher"))
    res_path = out / "oracle_gap.json"
    rows = json.loads(res_path.read_text())["rows"] if res_path.exists() else []
    done = {r["seed"] for r in rows}
    t0 = time.time()
    for s in range(a.seed, a.seed + a.n):
        if s in done:
            continue
        try:
            row = run_scene(s, W, H, out, track_real)
        except RuntimeError as e:  # the demonstrator has no one-clip plan for this scene
            print(f"seed {s}: skipped ({e})", flush=True)
            continue
        rows.append(row)
        print(f"seed {s} {row['shape']}: start {row['start_iou']:.3f} tracked {row['tracked_iou']:.3f} "
              f"true poses {row['true_poses_iou']:.3f} (demo {row['demo_iou']:.3f}); valid {row['valid']}/"
              f"{row['frames']}, trans median {np.median(row['trans_err_mm']):.1f} mm, yaw median "
              f"{np.median(row['yaw_err_deg']):.1f} deg {row['tracked_flagged']}  [{time.time() - t0:.0f} s]", flush=True)
        atomic_write_text(res_path, json.dumps(dict(size=a.size, summary=summarise(rows), rows=rows), indent=1))
    print(json.dumps(summarise(rows), indent=1))


if __name__ == "__main__":
    main()
