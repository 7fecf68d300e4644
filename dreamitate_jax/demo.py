"""``dreamitate demo``: the main job on an embedded default.

It runs the longest end-to-end path the package has: here, the paper's camera rig, a tool
trajectory over the table, per-view monocular pose estimates with the error profile of a
single-view tracker (mostly along the viewing ray), and the paper's stereo fusion, reporting the
fused error against either view alone. Later stages (simulation, video generation, tracking)
extend this path as they land.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np


def _tool_trajectory(n: int) -> np.ndarray:
    """A push-like tool path over the table (world frame, (n, 4, 4)): approach, push, lift."""
    from . import geometry as geo

    s = np.linspace(0.0, 1.0, n)
    x = -0.12 + 0.24 * s
    y = 0.05 * np.sin(np.pi * s)
    z = 0.02 + 0.06 * (1 - np.sin(np.pi * s))
    yaw = np.radians(-20 + 40 * s)
    rv = np.stack([np.zeros(n), np.zeros(n), yaw], -1)
    down = np.asarray(geo.so3_exp(np.array([np.pi, 0.0, 0.0])))  # tool z pointing down
    R = np.asarray(geo.so3_exp(rv)) @ down
    return np.asarray(geo.make_pose(R, np.stack([x, y, z], -1)))


def run_demo(out_dir: str = "out/demo", seed: int = 0, frames: int = 24) -> int:
    import jax
    import jax.numpy as jnp

    from . import geometry as geo
    from .camera import StereoRig
    from .stereo import fuse_stereo_poses

    t0 = time.time()
    out = Path(out_dir)
    rig = StereoRig.paper_default()
    print(f"[rig] paper default: baseline {float(rig.baseline) * 1000:.0f} mm, "
          f"{float(rig.axis_angle_deg):.1f} deg between optical axes, cameras {rig.cam1.width}x{rig.cam1.height}")
    rig_m = rig.crop_resize(768, 448)
    print(f"[rig] model resolution 768x448: fx {float(rig_m.cam1.fx):.1f}, cx {float(rig_m.cam1.cx):.1f}, cy {float(rig_m.cam1.cy):.1f}")

    T_world_tool = jnp.asarray(_tool_trajectory(frames), jnp.float32)
    T_c1 = geo.pose_inverse(rig.T_world_cam1) @ T_world_tool
    T_c2 = geo.pose_inverse(rig.T_world_cam2) @ T_world_tool

    def noisy(T, key, depth_sigma=0.02, lateral_sigma=0.001, rot_sigma_deg=2.0):
        k1, k2, k3 = jax.random.split(key, 3)
        t = T[..., :3, 3]
        ray = geo.normalize(t)
        dt = depth_sigma * jax.random.normal(k1, t.shape[:-1] + (1,)) * ray + lateral_sigma * jax.random.normal(k2, t.shape)
        dR = geo.so3_exp(np.radians(rot_sigma_deg) * jax.random.normal(k3, t.shape))
        return geo.make_pose(T[..., :3, :3] @ dR, t + dt)

    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    E1, E2 = noisy(T_c1, k1), noisy(T_c2, k2)
    fused = jax.jit(fuse_stereo_poses)(E1, E2, rig)
    T12 = rig.T_cam1_cam2
    E2_in_1 = T12 @ E2

    def errs(E):
        te = jnp.linalg.norm(E[..., :3, 3] - T_c1[..., :3, 3], axis=-1) * 1000
        re = jnp.degrees(geo.rotation_angle(E[..., :3, :3], T_c1[..., :3, :3]))
        return float(jnp.median(te)), float(jnp.median(re))

    res = {"view1_only": errs(E1), "view2_only": errs(E2_in_1), "paper_stereo_fusion": errs(fused)}
    print(f"[fusion] {frames} frames, per-view depth noise 20 mm, 2 deg rotation noise")
    for k, (te, re) in res.items():
        print(f"  {k:20s} median translation error {te:6.1f} mm, rotation error {re:5.2f} deg")
    # The executed trajectory projected into camera 1 (pixels at model resolution), the plan one looks at.
    uv = np.asarray(rig_m.project(jnp.asarray(T_world_tool[:, :3, 3]), 1))
    out.mkdir(parents=True, exist_ok=True)
    summary = {"frames": frames, "median_errors_mm_deg": res, "trajectory_px_cam1_768x448": uv.round(2).tolist(),
               "seconds": round(time.time() - t0, 2)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"[done] {time.time() - t0:.1f} s; summary in {out / 'summary.json'}")
    print("       (simulation, video generation and tracking join this path as they land; see README)")
    return 0
