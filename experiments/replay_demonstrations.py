"""The robot replaying the demonstrator's own tool trajectories, sampled as a clip samples them:
the bound on the whole policy behind a perfect generator *and* a perfect tracker, per task.

For each evaluation scene (``evaluate.trial_seed(seed, i)``, test split by default) the
human-like demonstrator does the task once (one clip; push-shape: one 2-s step -- a push, or a
few pushes and nudges); its tool poses at the task's clip rate (frames 1..12 at 6 fps for
rotation / push-shape, 5 fps for scooping / sweeping, as the policy would get them from a
perfectly tracked dream; both grippers for rotation) go through IK and the arms' position servos
in C MuJoCo (``execute.execute_c`` with its default spline and velocity feed-forward unless
``--interp`` / ``--no-velocity-ff`` say otherwise; the evaluation's own scene options), and the
result is scored with the evaluation harness's task metric (``evaluate.task_adapter(task).score``:
push-shape IoU / rotation error; success for the others). The demonstration's own score is
reported beside it: the gap is what executing a clip-rate tool trajectory with a robot, in the
evaluation's physics, loses.

    python experiments/replay_demonstrations.py [--task push_shape] [--n 32] [--split test] [--seed 0] [--hz F] [--interp cubic|linear] [--no-velocity-ff] [--ls-iterations N] [--out out/replay_<task>.json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def replay(task: str, scene_seed: int, split: str, hz: float | None = None, interp: str = "cubic",
           velocity_ff: bool = True, ls_iterations: int | None = None) -> dict:
    from dreamitate_jax import evaluate as ev
    from dreamitate_jax.data.clips import N_VIEW_FRAMES, task_spec
    from dreamitate_jax.sim import demonstrator as dm
    from dreamitate_jax.sim import execute as ex

    adapter = ev.task_adapter(task)
    hz = float(task_spec(adapter.name).fps if hz is None else hz)
    r = dm.run_demonstration(adapter.name, scene_seed, split, cfg=dm.DemoConfig(fps=hz, hand=False))
    n = int(round(N_VIEW_FRAMES * hz / task_spec(adapter.name).fps))  # the clip's tool frames (12 at the clip rate)
    T = np.concatenate([r.T_world_tool[1:], r.T_world_tool[-1:]], 0)[:n]
    sc = r.scene
    m = sc.compile()
    if ls_iterations is not None:  # the robot's world only; the demonstration has its own solver
        m.opt.ls_iterations = int(ls_iterations)
    h = ex.arm_handles(m, sc)
    d = ex.initial_data(m, h)
    q0 = d.qpos.copy()
    q, sols = ex.execute_c(m, d, h, ev.arm_trajectories(T, len(h)),
                           ex.ExecConfig(waypoint_hz=hz, interp=interp, velocity_ff=velocity_ff))
    robot = adapter.score(sc, m, q0, q)
    start = adapter.score(sc, m, q0, q0[None])
    row = dict(object=sc.meta.get("shape", sc.meta.get("object")), demo_success=bool(r.success),
               reachable=bool(all(np.all(np.asarray(s.reachable)) for s in sols)))
    row.update({f"start_{k}": v for k, v in start.items() if k != "pose"})
    row.update({f"demo_{k}": float(v) for k, v in r.metrics.items() if isinstance(v, (int, float, bool))})
    row.update({f"robot_{k}": v for k, v in robot.items() if k != "pose"})
    if adapter.kind == "push":
        row["pushes"] = len(r.metrics["choices"])
    return row


def main(argv=None):
    from dreamitate_jax import evaluate as ev

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="push_shape", help="push_shape | rotation | scooping | sweeping")
    p.add_argument("--n", type=int, default=None, help="scenes (default: the paper's test trials, 32 / 40)")
    p.add_argument("--split", default="test", choices=("train", "test"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--hz", type=float, default=None,
                   help="tool poses per second handed to the robot (default: the clip's; more: what finer sampling would recover)")
    p.add_argument("--interp", default="cubic", choices=("cubic", "linear"), help="servo targets between waypoints")
    p.add_argument("--no-velocity-ff", action="store_true", help="no velocity feed-forward (the arm lags kv/kp behind)")
    p.add_argument("--ls-iterations", type=int, default=None,
                   help="override the scene's line-search iterations for the robot (default: the scene's)")
    p.add_argument("--out", default=None, help="default out/replay_<task>.json")
    a = p.parse_args(argv)
    adapter = ev.task_adapter(a.task)
    n = a.n if a.n is not None else adapter.trials
    t0 = time.time()
    rows, no_plan = [], 0
    for i in range(n):
        try:
            row = replay(adapter.name, ev.trial_seed(a.seed, i), a.split, a.hz, a.interp, not a.no_velocity_ff,
                         a.ls_iterations)
        except RuntimeError as e:  # the demonstrator finds no plan that fits one clip on this scene
            print(i, "no plan:", e, flush=True)
            no_plan += 1
            continue
        rows.append(row)
        print(i, json.dumps(row), flush=True)
    summary = dict(task=adapter.name, n=n, split=a.split, hz=a.hz, interp=a.interp, velocity_ff=not a.no_velocity_ff,
                   ls_iterations=a.ls_iterations, replayed=len(rows), no_plan=no_plan, seconds=round(time.time() - t0, 1),
                   reachable=float(np.mean([r["reachable"] for r in rows])))
    if adapter.kind == "push":
        R = {k: np.array([r[k] for r in rows], float) for k in ("start_iou", "demo_iou", "robot_iou", "robot_rot_err_deg")}
        summary.update(mean_start_iou=float(R["start_iou"].mean()), mean_demo_iou=float(R["demo_iou"].mean()),
                       mean_robot_iou=float(R["robot_iou"].mean()),
                       median_robot_rot_err_deg=float(np.median(R["robot_rot_err_deg"])),
                       robot_closer_than_demo_minus_0p1=float(np.mean(R["robot_iou"] >= R["demo_iou"] - 0.1)))
    else:
        demo = np.array([r["demo_success"] for r in rows], bool)
        robot = np.array([r["robot_success"] > 0 for r in rows], bool)
        summary.update(demo_success=float(demo.mean()), robot_success=float(robot.mean()),
                       robot_success_of_demo_successes=float(robot[demo].mean()) if demo.any() else None,
                       robot_successes=int(robot.sum()))
        for h in adapter.headline[1:]:
            summary[f"mean_robot_{h}"] = float(np.mean([r[f"robot_{h}"] for r in rows]))
    print(json.dumps(summary, indent=1))
    out = Path(a.out or f"out/replay_{adapter.name}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    from dreamitate_jax.camera import atomic_write_text

    atomic_write_text(out, json.dumps(dict(summary=summary, rows=rows), indent=1))


if __name__ == "__main__":
    main()
