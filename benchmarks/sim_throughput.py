"""Physics throughput of the task scenes: MuJoCo C on one CPU core and MJX at N parallel scenes.

    python benchmarks/sim_throughput.py                 # GPU: N = 1024, 4096, 16384
    python benchmarks/sim_throughput.py --small         # CPU smoke run: N = 8, few steps
    python benchmarks/sim_throughput.py --tasks push_shape --batch 4096 --steps 200
    python benchmarks/sim_throughput.py --tasks push_shape --batch 4096 --opt ls_iterations=20  # what-if

For each task scene (arm(s) holding at home, servo targets held, objects resting/colliding):
* ``mujoco_c``: ``mj_step`` steps/s on one thread;
* ``mjx``: ``jit(vmap(scan(mjx.step)))`` over N scenes with per-scene perturbed initial states;
  compile time (first call) and steady-state physics steps/s (N * steps / wall time), the best
  and the median of ``--reps`` timed rollouts (each continuing from the last one's state).
``--opt NAME=VALUE`` overrides ``MjModel.opt`` fields of every scene (e.g. ``ls_iterations=20``) to
time a variant of the scenes' physics options beside the shipped one.
Prints one JSON line per measurement (device, task, N, compile_s, steps_per_s, ...).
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
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402

from dreamitate_jax.sim import execute as ex  # noqa: E402
from dreamitate_jax.sim import tasks  # noqa: E402


def _scene(task: str, opt: dict):
    mod = tasks.TASKS[task]
    sc = mod.make_scene(jax.random.PRNGKey(0), "train")
    mj = sc.compile()
    for k, v in opt.items():
        setattr(mj.opt, k, type(getattr(mj.opt, k))(v))
    h = ex.arm_handles(mj, sc)
    d = ex.initial_data(mj, h)
    return mj, d


def bench_c(mj, d, steps: int) -> float:
    d = mujoco.MjData(mj) if d is None else d
    for _ in range(20):
        mujoco.mj_step(mj, d)
    t = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(mj, d)
    return steps / (time.perf_counter() - t)


def bench_mjx(mj, d, n: int, steps: int, reps: int = 3, rep_cap_s: float = 15.0):
    mx = mjx.put_model(mj, impl="jax")
    dx = mjx.put_data(mj, d, impl="jax")
    key = jax.random.PRNGKey(0)
    noise = 1e-3 * jax.random.normal(key, (n, mj.nv))
    batch = jax.vmap(lambda dq: dx.replace(qvel=dx.qvel + dq))(noise)

    @ex.jit_mjx
    def rollout(b):
        def one(d):
            def body(d, _):
                return mjx.step(mx, d), None

            d, _ = jax.lax.scan(body, d, None, length=steps)
            return d

        return jax.vmap(one)(b)

    t = time.perf_counter()
    out = rollout(batch)
    jax.block_until_ready(out.qpos)
    compile_s = time.perf_counter() - t
    rates = []
    for _ in range(reps):
        t = time.perf_counter()
        out = rollout(out)
        jax.block_until_ready(out.qpos)
        dt = time.perf_counter() - t
        rates.append(n * steps / dt)
        if dt > rep_cap_s:  # a slow scene at a large N: one timed rollout is the figure (reps says so)
            break
    ok = bool(jnp.all(jnp.isfinite(out.qpos)))
    return compile_s, max(rates), float(np.median(rates)), ok, len(rates)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="*", default=list(tasks.TASKS))
    ap.add_argument("--batch", nargs="*", type=int, default=[1024, 4096, 16384])
    ap.add_argument("--steps", type=int, default=500, help="physics steps per MJX rollout")
    ap.add_argument("--c-steps", type=int, default=5000)
    ap.add_argument("--reps", type=int, default=3, help="timed MJX rollouts per N (best and median reported)")
    ap.add_argument("--rep-cap-s", type=float, default=15.0,
                    help="stop the timed rollouts of an N after one that took longer than this")
    ap.add_argument("--opt", nargs="*", default=[], metavar="NAME=VALUE",
                    help="override MjModel.opt fields (e.g. ls_iterations=20 iterations=50)")
    ap.add_argument("--small", action="store_true", help="CPU smoke run (N = 8, 20 steps)")
    a = ap.parse_args(argv)
    opt = {}
    for kv in a.opt:
        k, sep, v = kv.partition("=")
        if not sep or not hasattr(mujoco.MjOption(), k) or k.startswith("_"):
            raise SystemExit(f"--opt: expected NAME=VALUE with NAME a field of MjOption, got {kv!r}")
        opt[k] = float(v) if "." in v or "e" in v.lower() else int(v)
    if a.small:
        a.batch, a.steps, a.c_steps = [8], 20, 500
    for t in a.tasks:
        if t not in tasks.TASKS:
            raise SystemExit(f"--tasks: unknown task {t!r}; expected {sorted(tasks.TASKS)}")
    dev = str(jax.devices()[0].device_kind)
    for task in a.tasks:
        mj, d = _scene(task, opt)
        c = bench_c(mj, d, a.c_steps)
        opts = dict(iterations=int(mj.opt.iterations), ls_iterations=int(mj.opt.ls_iterations),
                    cone=int(mj.opt.cone), overrides=opt)
        print(json.dumps(dict(task=task, backend="mujoco_c", threads=1, steps_per_s=round(c, 1),
                              nbody=mj.nbody, ngeom=mj.ngeom, nv=mj.nv, **opts)), flush=True)
        for n in a.batch:
            mj, d = _scene(task, opt)
            try:
                comp, best, med, ok, reps = bench_mjx(mj, d, n, a.steps, a.reps, a.rep_cap_s)
            except Exception as e:  # noqa: BLE001 -- e.g. out of device memory at a large N: say so, go on
                print(json.dumps(dict(task=task, backend="mjx", device=dev, n=n, steps=a.steps,
                                      error=f"{type(e).__name__}: {str(e)[:300]}")), flush=True)
                continue
            print(json.dumps(dict(task=task, backend="mjx", device=dev, n=n, steps=a.steps, reps=reps,
                                  compile_s=round(comp, 2), steps_per_s=round(best, 1),
                                  steps_per_s_median=round(med, 1), finite=ok, **opts)), flush=True)


if __name__ == "__main__":
    main()
