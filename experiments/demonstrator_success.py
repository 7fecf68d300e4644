"""Success rate of the human-like demonstrators (task metric) on N scenes per split, and of the
scripted scooping expert executed through the xArm 7.

    python experiments/demonstrator_success.py [--tasks push_shape sweeping rotation scooping] [--n 50]
    python experiments/demonstrator_success.py --tasks push_shape --push-steps 3
    python experiments/demonstrator_success.py --tasks --scooping-expert [--n 50]

Scenes are the collect command's first-attempt scenes: seed ``episode_seed(seed, i)`` for
``i < n`` (no retries, no rendering). Prints one row per (task, split) and a JSON summary.
The scooping expert (``--scooping-expert``) runs ``scooping.expert_trajectory`` through IK and
the arm's position servos in C MuJoCo (``execute.execute_c``, the scene's own solver options)
on the same scene seeds.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from dreamitate_jax.collect import episode_seed
from dreamitate_jax.sim import demonstrator as dm


def _one(args):
    task, s, split, cfg = args
    try:
        r = dm.run_demonstration(task, s, split, cfg=cfg)
    except RuntimeError:
        return None
    return bool(r.success), {k: float(v) for k, v in r.metrics.items() if isinstance(v, (float, bool))}


def demo_rates(task: str, split: str, n: int, seed: int, push_steps: int = 1,
               workers: int = 1) -> dict:
    t0 = time.time()
    push = task == "push_shape"
    cfg = dm.DemoConfig(steps=push_steps if push else 1)
    jobs = [(task, episode_seed(seed, i), split, cfg) for i in range(n)]
    if workers > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers) as pool:
            outs = pool.map(_one, jobs, chunksize=1)
    else:
        outs = [_one(j) for j in jobs]
    ok = sum(o[0] for o in outs if o is not None)
    errors = sum(o is None for o in outs)
    extra = [o[1] for o in outs if o is not None]
    keys = extra[0].keys() if extra else []
    means = {k: float(np.mean([e[k] for e in extra])) for k in keys}
    row = dict(n=n, success=ok, rate=ok / n, no_plan=errors, seconds=round(time.time() - t0, 1), **means)
    if task == "push_shape":
        row["steps"] = push_steps
    if task == "push_shape" and extra:
        ious = np.array([e["iou"] for e in extra])
        rots = np.array([e["rot_err_deg"] for e in extra])
        for thr in (0.5, 0.7):
            row[f"rate_iou>={thr}_rot<=10"] = float(np.sum((ious >= thr) & (rots <= 10)) / n)
    return row


def scooping_expert_rates(split: str, n: int, seed: int) -> dict:
    import jax.numpy as jnp
    import mujoco

    from dreamitate_jax.sim import execute as ex
    from dreamitate_jax.sim.tasks import scooping as so

    t0 = time.time()
    ok, unreachable, moved = 0, 0, []
    for i in range(n):
        sc = so.make_scene(dm.scene_key(episode_seed(seed, i)), split)
        m = sc.compile()
        h = ex.arm_handles(m, sc)
        adr = [m.jnt_qposadr[m.joint(f"particle{k}_free").id] for k in range(so.N_PARTICLES)]
        d = ex.initial_data(m, h)
        for _ in range(300):  # let the pile settle
            mujoco.mj_step(m, d)
        q, sols = ex.execute_c(m, d, h, so.expert_trajectory(sc.meta)[None])
        met = so.metric(jnp.asarray(np.stack([q[-1][a:a + 3] for a in adr])), sc.meta)
        ok += bool(met["success"])
        unreachable += not bool(np.all(np.asarray(sols[0].reachable)))
        moved.append(int(met["n_transferred"]))
    return dict(n=n, success=ok, rate=ok / n, unreachable_trajectories=unreachable,
                n_transferred=float(np.mean(moved)), seconds=round(time.time() - t0, 1))


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--tasks", nargs="*", default=list(dm.DEMO_TASKS))
    p.add_argument("--scooping-expert", action="store_true", help="also the scripted scooping expert through the arm")
    p.add_argument("--splits", nargs="+", default=["train", "test"])
    p.add_argument("--n", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--push-steps", type=int, default=1,
                   help="push-shape: demonstration steps (clip windows) per episode (DemoConfig.steps)")
    p.add_argument("--workers", type=int, default=1, help="scenes simulated in parallel processes")
    a = p.parse_args(argv)
    summary = {}
    for task in a.tasks:
        for split in a.splits:
            row = demo_rates(task, split, a.n, a.seed, a.push_steps, a.workers)
            summary[f"{task}/{split}"] = row
            print(task, split, json.dumps(row), flush=True)
    if a.scooping_expert:
        for split in a.splits:
            row = scooping_expert_rates(split, a.n, a.seed)
            summary[f"scooping_expert/{split}"] = row
            print("scooping_expert", split, json.dumps(row), flush=True)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
