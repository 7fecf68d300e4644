"""The robot replaying the demonstrator's own push-shape trajectories, sampled as a clip samples
them: the bound on the whole policy behind a perfect generator *and* a perfect tracker.

For each evaluation scene (``evaluate.trial_seed(seed, i)``, test split by default) the
human-like demonstrator makes one 2-s step (one clip: a push, or a few pushes and nudges); its
tool poses at the clip's 6 fps (frames 1..12, as the policy would get them from a perfectly
tracked dream) go through IK and the UR5e's position servos in C MuJoCo (``execute.execute_c``
with its default spline and velocity feed-forward unless ``--interp`` / ``--no-velocity-ff``
say otherwise; the evaluation's own scene options), and the
shape's end pose is scored with the task metric.  The demonstration's own score is reported
beside it: the gap is what executing a 6-fps tool trajectory with a robot, in the evaluation's
physics, loses.

    python experiments/replay_demonstrations.py [--n 32] [--split test] [--seed 0] [--hz 6] [--interp cubic|linear] [--no-velocity-ff] [--ls-iterations N] [--out out/replay.json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def replay(scene_seed: int, split: str, hz: float = 6.0, interp: str = "cubic", velocity_ff: bool = True,
           ls_iterations: int | None = None) -> dict:
    import jax.numpy as jnp

    from dreamitate_jax.camera import StereoRig
    from dreamitate_jax.sim import demonstrator as dm
    from dreamitate_jax.sim import execute as ex
    from dreamitate_jax.sim.tasks import push_shape as ps

    r = dm.run_demonstration("push_shape", scene_seed, split, cfg=dm.DemoConfig(fps=hz, hand=False))
    n = int(round(2.0 * hz))  # the clip's tool frames (12 at 6 fps)
    T = np.concatenate([r.T_world_tool[1:], r.T_world_tool[-1:]], 0)[:n]
    sc = r.scene
    m = sc.compile()
    if ls_iterations is not None:  # the robot's world only; the demonstration has its own solver
        m.opt.ls_iterations = int(ls_iterations)
    h = ex.arm_handles(m, sc)
    adr = m.jnt_qposadr[m.joint("shape_free").id]
    q, sols = ex.execute_c(m, ex.initial_data(m, h), h, T[None],
                            ex.ExecConfig(waypoint_hz=hz, interp=interp, velocity_ff=velocity_ff))
    pose = ps.object_pose(jnp.asarray(q[-1][adr:adr + 7], jnp.float32))
    met = ps.metric(sc.meta["boxes"], pose, jnp.asarray(sc.meta["target"]), sc.meta["symmetry"],
                    StereoRig.paper_default())
    start = ps.metric(sc.meta["boxes"], jnp.asarray(sc.meta["start"], jnp.float32), jnp.asarray(sc.meta["target"]),
                      sc.meta["symmetry"], StereoRig.paper_default())
    return dict(shape=sc.meta["shape"], pushes=len(r.metrics["choices"]), start_iou=float(start["iou"]),
                demo_iou=float(r.metrics["iou"]), demo_rot_err_deg=float(r.metrics["rot_err_deg"]),
                robot_iou=float(met["iou"]), robot_rot_err_deg=float(met["rot_err_deg"]),
                reachable=bool(np.all(np.asarray(sols[0].reachable))))


def main(argv=None):
    from dreamitate_jax import evaluate as ev

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=32)
    p.add_argument("--split", default="test", choices=("train", "test"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--hz", type=float, default=6.0,
                   help="tool poses per second handed to the robot (6: the clip's; more: what finer sampling would recover)")
    p.add_argument("--interp", default="cubic", choices=("cubic", "linear"), help="servo targets between waypoints")
    p.add_argument("--no-velocity-ff", action="store_true", help="no velocity feed-forward (the arm lags kv/kp behind)")
    p.add_argument("--ls-iterations", type=int, default=None,
                   help="override the scene's line-search iterations for the robot (default: the scene's)")
    p.add_argument("--out", default="out/replay_demonstrations.json")
    a = p.parse_args(argv)
    t0 = time.time()
    rows, no_plan = [], 0
    for i in range(a.n):
        try:
            row = replay(ev.trial_seed(a.seed, i), a.split, a.hz, a.interp, not a.no_velocity_ff, a.ls_iterations)
        except RuntimeError:  # the demonstrator finds no one-clip plan on this scene
            no_plan += 1
            continue
        rows.append(row)
        print(i, json.dumps(row), flush=True)
    R = {k: np.array([r[k] for r in rows], float) for k in ("start_iou", "demo_iou", "robot_iou", "robot_rot_err_deg")}
    summary = dict(n=a.n, hz=a.hz, interp=a.interp, velocity_ff=not a.no_velocity_ff, ls_iterations=a.ls_iterations, replayed=len(rows), no_plan=no_plan, seconds=round(time.time() - t0, 1),
                   mean_start_iou=float(R["start_iou"].mean()), mean_demo_iou=float(R["demo_iou"].mean()),
                   mean_robot_iou=float(R["robot_iou"].mean()),
                   median_robot_rot_err_deg=float(np.median(R["robot_rot_err_deg"])),
                   robot_closer_than_demo_minus_0p1=float(np.mean(R["robot_iou"] >= R["demo_iou"] - 0.1)))
    print(json.dumps(summary, indent=1))
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from dreamitate_jax.camera import atomic_write_text

    atomic_write_text(out, json.dumps(dict(summary=summary, rows=rows), indent=1))


if __name__ == "__main__":
    main()
