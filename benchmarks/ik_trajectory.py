"""Trajectory IK (``sim.ik.solve_ik_trajectory``): lowering, compile and run time, one trajectory
and ``vmap``ped over trials, on whatever device JAX picks.

    python benchmarks/ik_trajectory.py                       # xarm7 + ur5e, T = 12, B = 64
    python benchmarks/ik_trajectory.py --arms ur5e --steps 24 --batch 4096

The trajectories are smooth joint-space sweeps between random postures (each joint uniform in
+-1.5 rad, then up to +-0.8 rad more), mapped to flange poses by the arm's forward kinematics,
each trial warm-started at its first posture. Not every waypoint is feasible: a posture may pass
a joint limit (the xArm 7's joint 4 stops at -0.19 rad) or put the flange below the safety height,
where the target is lifted (``clamped``). Every call is a fresh ``jax.jit`` (no compilation
cache). Prints one JSON line per arm: lower_s, compile_s, the best of ``--reps`` calls for the
single trajectory and the batch, the fraction of waypoints reached, the fractions whose
posture is within the joint limits and whose target was clamped, the fraction reached among the
feasible ones (posture within limits, not clamped: reachable by construction) and the HLO text size.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from dreamitate_jax.sim import ik  # noqa: E402


def _trajectories(kin, n_joints, batch, steps, seed):
    rng = np.random.default_rng(seed)
    qa = rng.uniform(-1.5, 1.5, (batch, n_joints))
    qb = qa + rng.uniform(-0.8, 0.8, (batch, n_joints))
    t = np.linspace(0.0, 1.0, steps)
    q = jnp.asarray(qa[:, None] + t[None, :, None] * (qb - qa)[:, None], jnp.float32)
    T = jax.jit(jax.vmap(jax.vmap(lambda x: ik.flange_pose(kin, x))))(q)
    return T, jnp.asarray(qa, jnp.float32), np.asarray(q)


def _best(f, args, reps):
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        out.append(time.perf_counter() - t0)
    return min(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arms", nargs="+", default=["xarm7", "ur5e"])
    ap.add_argument("--steps", type=int, default=12, help="waypoints per trajectory")
    ap.add_argument("--batch", type=int, default=64, help="trials in the vmapped call")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    cfg = ik.IKConfig()
    for arm in a.arms:
        kin = ik.make_arm_kinematics(arm, tool_points=np.zeros((4, 3)))
        n = kin.home.shape[0]
        T, q0, q_gen = _trajectories(kin, n, a.batch, a.steps, a.seed)
        in_limits = np.all((q_gen >= np.asarray(kin.lower)) & (q_gen <= np.asarray(kin.upper)), -1)
        one = jax.jit(lambda tr, q: ik.solve_ik_trajectory(kin, tr, q, cfg))
        t0 = time.perf_counter()
        lowered = one.lower(T[0], q0[0])
        t1 = time.perf_counter()
        compiled = lowered.compile()
        t2 = time.perf_counter()
        t_one = _best(compiled, (T[0], q0[0]), a.reps)
        many = jax.jit(jax.vmap(lambda tr, q: ik.solve_ik_trajectory(kin, tr, q, cfg)))
        t3 = time.perf_counter()
        r = jax.block_until_ready(many(T, q0))
        first_batch = time.perf_counter() - t3
        t_many = _best(many, (T, q0), a.reps)
        print(json.dumps(dict(
            device=jax.devices()[0].device_kind, arm=arm, steps=a.steps, batch=a.batch,
            lower_s=round(t1 - t0, 2), compile_s=round(t2 - t1, 2), hlo_chars=len(lowered.as_text()),
            one_s=round(t_one, 4), batch_first_call_s=round(first_batch, 2), batch_s=round(t_many, 4),
            reached=float(np.mean(np.asarray(r.reachable))),
            in_limits=float(np.mean(in_limits)), clamped=float(np.mean(np.asarray(r.clamped))),
            reached_feasible=float(np.mean(np.asarray(r.reachable)[in_limits & ~np.asarray(r.clamped)])),
        )), flush=True)


if __name__ == "__main__":
    main()
