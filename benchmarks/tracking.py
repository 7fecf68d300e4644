"""Benchmark: end-to-end stereo tool tracking of a 24-frame clip (48 images) at 768x448.

The clip is rendered by MuJoCo (``experiments/tracking_accuracy.py``'s scene: the tool on a mocap
body with a skin-coloured hand, shadows, distractors; ``--renderer mujoco``, needs an OpenGL
backend: ``MUJOCO_GL=egl`` on a GPU host, ``osmesa`` on CPU) or by the independent numpy/cv2
painter of the tests (``--renderer painter``); the empty scene is passed as the background so
all 24 frames hold the tool. ``track_stereo_video`` runs once to compile, then ``--repeats``
times; we report the best wall time of the whole call (host detection + device tracking + the
transfer back), that call's host and device parts, the detection time alone, and the accuracy of the same run (BOP errors of the
fused poses against the ground truth).

    python benchmarks/tracking.py                 # full size (GPU)
    python benchmarks/tracking.py --small         # 4 frames at 384x224, tiny config (CPU)
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from dreamitate_jax.camera import StereoRig  # noqa: E402
from dreamitate_jax.tracking.detect import detect_video  # noqa: E402
from dreamitate_jax.tracking.mesh import make_mesh, sample_surface  # noqa: E402
from dreamitate_jax.tracking.refine import RefineConfig  # noqa: E402
from dreamitate_jax.tracking.track import TrackConfig, _track_core, prepare_meshes, track_inputs  # noqa: E402


def _painter_clip(rig, T_world):
    sys.path.insert(0, str(ROOT / "tests" / "tracking"))
    import painter

    tool = painter.tool_mesh()
    W, H = rig.cam1.width, rig.cam1.height
    views = []
    for v, (cam, Twc) in enumerate([(rig.cam1, rig.T_world_cam1), (rig.cam2, rig.T_world_cam2)]):
        bg = painter.table_background(W, H, seed=v)
        Tc = np.linalg.inv(np.asarray(Twc, np.float64))[None] @ T_world
        k = (cam.fx, cam.fy, cam.cx, cam.cy)
        views.append(np.stack([bg] + [painter.render_scene(T, tool, k, W, H, bg)[0] for T in Tc]))
    return views[0], views[1], make_mesh(*tool, name="painter_tool")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--small", action="store_true", help="4 frames at 384x224 with a tiny config (CPU)")
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--tool", default="brush")
    ap.add_argument("--renderer", default="mujoco", choices=["mujoco", "painter"])
    ap.add_argument("--fusion", default="joint", choices=["joint", "midpoint"])
    ap.add_argument("--hypotheses", type=int, default=1024)
    ap.add_argument("--fine-size", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--compile-only", action="store_true", help="time lowering and XLA compilation, then stop")
    ap.add_argument("--out", default=None, help="write the numbers as JSON here")
    args = ap.parse_args(argv)

    import tracking_accuracy as TA  # the MuJoCo scene and the trajectory

    W, H, n = (384, 224, 4) if args.small else (768, 448, args.frames)
    rig = StereoRig.paper_default().crop_resize(768, 448)
    if (W, H) != (768, 448):
        rig = rig.replace(cam1=rig.cam1.resize(W, H), cam2=rig.cam2.resize(W, H))
    if args.small:
        rc = RefineConfig(coarse_size=24, fine_size=40, n_hypotheses=96, top_k=3, coarse_iters=4, fine_iters=8)
        cfg = TrackConfig(refine=rc, coarse_faces=80, fine_faces=160, joint_iters=6, fusion=args.fusion)
    else:
        S = args.fine_size
        rc = RefineConfig(n_hypotheses=args.hypotheses, fine_size=S, tile=S * S)  # one tile: no pixel loop on GPU
        cfg = TrackConfig(refine=rc, fusion=args.fusion)
    T_world = TA.trajectory(n, seed=7)
    t0 = time.time()
    if args.renderer == "mujoco":
        from dreamitate_jax.sim.tools import tool_mesh as sim_tool_mesh

        f1, f2 = TA.render_clip(args.tool, rig, T_world)
        tm = sim_tool_mesh(args.tool)
        mesh = make_mesh(tm.vertices, tm.faces, np.asarray(tm.visual.face_colors)[:, :3], name=args.tool)
    else:
        f1, f2, mesh = _painter_clip(rig, T_world)
    t_render = time.time() - t0
    bg1, bg2, f1, f2 = f1[0], f2[0], f1[1:], f2[1:]  # frame 0 = the empty scene, given as background
    meshes = prepare_meshes(mesh, cfg)

    # the compile on its own (lower + XLA), then the whole call (detection + device) with it
    inputs = track_inputs(f1, f2, rig, mesh, None, cfg, bg1, bg2, meshes)
    t0 = time.time()
    lowered = _track_core.lower(*inputs)
    t_lower = time.time() - t0
    print(f"lowered in {t_lower:.1f} s; compiling", flush=True)
    t0 = time.time()
    compiled = lowered.compile()
    t_compile = time.time() - t0
    print(f"compiled in {t_compile:.1f} s", flush=True)
    try:  # XLA's own figure for the program's scratch memory (None where the backend gives none)
        temp_gb = compiled.memory_analysis().temp_size_in_bytes / 1e9
    except Exception:  # noqa: BLE001 -- an optional diagnostic
        temp_gb = None
    edges = inputs[-1].refine.max_contour_edges
    if args.compile_only:
        out = {"device": str(jax.devices()[0]), "frames": n, "size": [W, H], "hypotheses": rc.n_hypotheses,
               "fine_size": rc.fine_size, "lower_s": t_lower, "compile_s": t_compile, "temp_gb": temp_gb,
               "contour_edges": edges}
        print(json.dumps(out, indent=1))
        return 0

    split = []  # per call: (host side: detection + observations, device side: tracking + transfer back)

    def run():
        t0 = time.time()
        a = track_inputs(f1, f2, rig, mesh, None, cfg, bg1, bg2, meshes)
        t1 = time.time()
        r = jax.tree.map(np.asarray, compiled(*a[:-1]))
        split.append((t1 - t0, time.time() - t1))
        return r

    for _ in range(1 + args.repeats):
        res = run()
    t_first = sum(split[0])
    times = [h + d for h, d in split[1:]]  # the whole call: host + device
    best = 1 + int(np.argmin(times))
    t0 = time.time()
    detect_video(f1, bg1, None, cfg.detect), detect_video(f2, bg2, None, cfg.detect)
    t_detect = time.time() - t0

    T_gt = jnp.asarray(np.linalg.inv(np.asarray(rig.T_world_cam1, np.float64))[None] @ T_world, jnp.float32)
    # tracking_accuracy's BOP errors, rotation also modulo the tool's exact visual symmetries
    syms = TA.symmetries(mesh)
    pts = sample_surface(mesh, 2000, seed=0)
    ev = {k: TA.evaluate(T, T_gt, pts, syms) for k, T in (("fused", res.T_cam1_tool), ("midpoint", res.T_cam1_tool_midpoint))}

    def mp(k, m):
        return [ev[k][m]["median"], ev[k][m]["p90"]]

    out = {
        "device": str(jax.devices()[0]), "frames": n, "images": 2 * n, "size": [W, H], "renderer": args.renderer,
        "tool": args.tool if args.renderer == "mujoco" else "painter_tool", "fusion": args.fusion,
        "faces_coarse_fine": [meshes[0].num_faces, meshes[1].num_faces], "hypotheses": rc.n_hypotheses,
        "fine_size": rc.fine_size, "render_s": t_render, "lower_s": t_lower, "compile_s": t_compile,
        "temp_gb": temp_gb, "contour_edges": edges,
        "first_call_s": t_first,
        "track_s_best": min(times), "track_s_all": times, "detect_s": t_detect,
        "host_s_of_best": split[best][0], "device_s_of_best": split[best][1],
        "valid": int(np.asarray(res.valid).sum()),
        "n_symmetries": len(syms),
        **{f"{k}_{name}_median_p90": mp(k, m) for k in ev
           for name, m in (("re_deg", "re_deg"), ("re_sym_deg", "re_sym_deg"), ("te_mm", "te_mm"), ("adds_mm", "adds_mm"))},
    }
    print(json.dumps(out, indent=1))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
