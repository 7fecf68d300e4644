"""Does JAX's default float32 matmul precision (TF32 on recent NVIDIA GPUs) cost the IK accuracy?

    python experiments/matmul_precision.py [--n 1024] [--out out/matmul_precision.json]

For each arm (UR5e, xArm 7), ``n`` random reachable flange poses (forward kinematics of random
joint angles inside the limits) are solved with ``ik.solve_ik`` vmapped, once under the default
precision and once under ``jax.default_matmul_precision("highest")``. Each returned solution is
checked with MuJoCo C's forward kinematics in float64, which is independent of JAX. The report
gives the median, p99 and worst position (mm) and rotation (deg) residuals, and the share within
the issue's 1 mm / 0.5 deg. It also gives how often the IK's own float32 residual says
"reachable" while the float64 check disagrees, and the wall time of the vmapped call.

On a CPU both settings compute float32 exactly, so the two rows should match. On a GPU the
difference is what TF32 costs.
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
from scipy.spatial.transform import Rotation  # noqa: E402

from dreamitate_jax.sim import arms, ik  # noqa: E402

POS_TOL_MM, ROT_TOL_DEG = 1.0, 0.5


def _base_pose():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 0.7).as_matrix()
    T[:3, 3] = [0.1, 0.5, 0.02]
    return T


def _targets(name: str, n: int, seed: int = 0):
    spec = arms.arm_spec(name)
    lo = np.maximum(np.array(spec.lower), -np.pi) + 0.1
    hi = np.minimum(np.array(spec.upper), np.pi) - 0.1
    if name == "ur5e":  # beyond ~145 deg the UR elbow folds the arm onto itself
        lo[2], hi[2] = -2.5, 2.5
    return np.random.default_rng(seed).uniform(lo, hi, (n, len(lo)))


def _fk_c(name: str, qs) -> np.ndarray:
    """World flange poses ``(n, 4, 4)`` of joint angles ``qs (n, N)`` by MuJoCo C, in float64."""
    m = mujoco.MjModel.from_xml_string(arms.arm_xml(name))
    d = mujoco.MjData(m)
    Tb = _base_pose()
    T = np.tile(np.eye(4), (len(qs), 1, 1))
    for i, q in enumerate(np.asarray(qs, np.float64)):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        T[i, :3, :3] = Tb[:3, :3] @ d.site_xmat[0].reshape(3, 3)
        T[i, :3, 3] = Tb[:3, :3] @ d.site_xpos[0] + Tb[:3, 3]
    return T


def _residuals(T, T_target):
    """Position (mm) and rotation (deg) residuals of poses ``T`` against ``T_target``."""
    pe = 1000.0 * np.linalg.norm(T[:, :3, 3] - T_target[:, :3, 3], axis=-1)
    rel = np.einsum("nji,njk->nik", T[:, :3, :3], T_target[:, :3, :3])  # R^T R_target
    return pe, np.degrees(Rotation.from_matrix(rel).magnitude())


def _stats(x):
    return {"median": float(np.median(x)), "p99": float(np.percentile(x, 99)), "max": float(np.max(x))}


def run_arm(name: str, n: int, cfg: ik.IKConfig) -> dict:
    kin = ik.make_arm_kinematics(name, _base_pose())
    # the targets in float64 from MuJoCo C, so that neither precision setting shapes them
    T = _fk_c(name, _targets(name, n))
    Tj = jnp.asarray(T, jnp.float32)
    out = {}
    for prec in ("default", "highest"):
        with jax.default_matmul_precision(None if prec == "default" else "highest"):
            f = jax.jit(jax.vmap(lambda t: ik.solve_ik(kin, t, None, cfg)))
            t0 = time.perf_counter()
            r = f(Tj)
            jax.block_until_ready(r.q)
            first = time.perf_counter() - t0
            t0 = time.perf_counter()
            r = f(Tj)
            jax.block_until_ready(r.q)
            wall = time.perf_counter() - t0
        pe, re = _residuals(_fk_c(name, r.q), T)
        ok64 = (pe < POS_TOL_MM) & (re < ROT_TOL_DEG)
        claimed = np.asarray(r.reachable)
        out[prec] = {"pos_mm": _stats(pe), "rot_deg": _stats(re), "within_tol": float(ok64.mean()),
                     "claimed_reachable": float(claimed.mean()),
                     "claimed_but_not_within_tol": int((claimed & ~ok64).sum()),
                     "first_call_s": round(first, 3), "call_s": round(wall, 4)}
        print(f"{name} {prec:8s}: pos median {np.median(pe):.4f} mm, worst {pe.max():.3f} mm; rot median "
              f"{np.median(re):.4f} deg, worst {re.max():.3f} deg; within 1 mm / 0.5 deg {ok64.mean():.4f}; "
              f"claimed-but-off {int((claimed & ~ok64).sum())}; call {wall * 1000:.1f} ms", flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=1024, help="random reachable poses per arm")
    ap.add_argument("--iterations", type=int, default=80)
    ap.add_argument("--restarts", type=int, default=12)
    ap.add_argument("--out", default="out/matmul_precision.json")
    a = ap.parse_args(argv)
    cfg = ik.IKConfig(z_min=None, iterations=a.iterations, restarts=a.restarts)
    dev = jax.devices()[0]
    res = {"device": f"{dev.platform}:{dev.device_kind}", "jax": jax.__version__, "n": a.n,
           "ik": {"iterations": a.iterations, "restarts": a.restarts}}
    for name in ("ur5e", "xarm7"):
        res[name] = run_arm(name, a.n, cfg)
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    tmp = a.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(res, f, indent=1)
    os.replace(tmp, a.out)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
