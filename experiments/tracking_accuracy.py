"""Tracking accuracy on MuJoCo-rendered stereo clips of the four tools, with a hand in view.

For each tool (``dreamitate_jax.sim.tools``) we build a small MJCF scene -- a textured table, a few
distractor objects, a shadow-casting light, the paper's stereo rig (``StereoRig.paper_default``
seen through the 768x448 preprocessing, or a scaled-down version) -- and a mocap body carrying
the tool's visual primitives plus a skin-coloured ellipsoid "hand" gripping its shaft. The tool
follows a smooth held-out trajectory (random seed per tool) above the table; frame 0 of each
clip is the empty scene (tool below the table), as in a generated video.

The clips are rendered by MuJoCo's own OpenGL renderer (``dreamitate_jax.sim.render``, OSMesa on
CPU), never by our rasteriser, and tracked with ``track_stereo_video`` using the tool's CAD mesh
(``sim.tools.tool_mesh``). Errors (BOP definitions, ``tracking.metrics``) are reported per tool
for the fused pose (joint refinement and the paper's midpoint fusion) and for the single views:
median and 90th percentile of the rotation error (deg), translation error (mm) and ADD-S (mm).

Rotation errors are also given modulo the tool's exact visual symmetries (rotations S of the tool
frame under which the mesh maps onto itself, found numerically: ADD-S(S) ~ 0 while the rotation
is not the identity -- e.g. the pusher's flat paddle is symmetric under 180 deg about its axis):
a silhouette tracker cannot tell those poses apart, and neither can MegaPose.

Usage::

    python experiments/tracking_accuracy.py [--frames 6] [--clips 1] [--span 1.0] [--scale 1.0]
        [--tools brush,pusher] [--fusion joint|midpoint|both] [--out out/tracking_accuracy.json]

Each cell pools the frames of ``--clips`` trajectories per tool; errors are over every frame and,
separately, over the frames the tracker flags valid (what the policy passes on).
"""
from __future__ import annotations

import argparse
import ast
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from dreamitate_jax import geometry as geo  # noqa: E402
from dreamitate_jax.camera import StereoRig  # noqa: E402
from dreamitate_jax.tracking.mesh import make_mesh, sample_surface  # noqa: E402
from dreamitate_jax.tracking.metrics import add_s, rotation_error_deg, translation_error_mm  # noqa: E402
from dreamitate_jax.tracking.refine import RefineConfig  # noqa: E402
from dreamitate_jax.tracking.track import TrackConfig, prepare_meshes, track_stereo_video  # noqa: E402

SKIN_RGBA = "0.88 0.67 0.55 1"


def scene_xml(tool: str, rig: StereoRig) -> str:
    from dreamitate_jax.sim.render import camera_xml, visual_xml
    from dreamitate_jax.sim.tools import tool_body_xml

    W, H = rig.cam1.width, rig.cam1.height
    return f"""<mujoco model="track_{tool}">
  {visual_xml(W, H)}
  <asset>
    <texture name="wood" type="2d" builtin="flat" rgb1="0.62 0.55 0.47" rgb2="0.5 0.44 0.38" mark="random"
             random="0.08" markrgb="0.55 0.5 0.43" width="256" height="256"/>
    <material name="table" texture="wood" texrepeat="4 4"/>
  </asset>
  <worldbody>
    <light pos="0.2 -0.4 1.6" dir="-0.1 0.25 -1" diffuse="0.7 0.7 0.7" castshadow="true"/>
    <geom name="table" type="plane" size="0.8 0.8 0.01" material="table"/>
    <geom type="box" pos="0.18 0.12 0.02" size="0.03 0.04 0.02" rgba="0.2 0.6 0.3 1"/>
    <geom type="cylinder" pos="-0.17 0.1 0.03" size="0.03 0.03" rgba="0.7 0.2 0.2 1"/>
    <geom type="box" pos="-0.05 0.2 0.01" size="0.06 0.02 0.01" rgba="0.3 0.3 0.6 1"/>
    {camera_xml(rig)}
    <body name="tool" mocap="true" pos="0 0 -1">
      {tool_body_xml(tool)}
      <geom name="hand" type="ellipsoid" pos="0.035 0 0.07" size="0.03 0.045 0.05" rgba="{SKIN_RGBA}"
            contype="0" conaffinity="0" group="2"/>
    </body>
  </worldbody>
</mujoco>"""


# the clip seed of each tool (its first clip; clip j adds 10 j): the seeds the published tables
# used (the tools' positions in the default --tools list; gripper_right was run on its own)
TOOL_SEEDS = {"gripper_left": 100, "scooper": 101, "brush": 102, "pusher": 103, "gripper_right": 100}


def trajectory(n: int, seed: int, span: float = 1.0) -> np.ndarray:
    """Smooth held-out tool poses ``(n, 4, 4)`` in the world: the tool axis (+z, away from the
    flange) points down-ish, the tool sweeps ~10 cm over the clip and turns by up to ~40 deg
    whatever ``n`` (the path of 6 frames, sampled more densely for more; ``span`` scales it: at
    4.6 a 24-frame clip takes its 6-frame steps and runs out of both views)."""
    rng = np.random.default_rng(seed)
    p0 = np.array([rng.uniform(-0.06, 0.06), rng.uniform(-0.06, 0.06), rng.uniform(0.2, 0.26)])
    v = rng.normal(size=3) * np.array([0.012, 0.012, 0.004])
    r0 = Rotation.from_euler("xyz", [np.pi + rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(-np.pi, np.pi)])
    w = rng.normal(size=3) * 0.06
    step = span * 5.0 / max(n - 1, 1)  # 1 for the 6-frame clip: its poses are unchanged
    out = []
    for i in range(n):
        R = (Rotation.from_rotvec(w * (i * step)) * r0).as_matrix()
        out.append(np.asarray(geo.make_pose(jnp.asarray(R), jnp.asarray(p0 + v * (i * step))), np.float64))
    return np.stack(out)


def out_of_view(mesh, T_cam, cam) -> np.ndarray:
    """``(T,)`` the fraction of the tool's vertices that project outside the image (or behind
    the camera) at each camera-frame pose ``T_cam (T, 4, 4)``."""
    V = np.asarray(mesh.verts, np.float64)
    P = np.einsum("tij,nj->tni", T_cam[:, :3, :3], V) + T_cam[:, None, :3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.asarray(cam.project(P))
    u, v = uv[..., 0], uv[..., 1]
    inside = (P[..., 2] > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    return 1.0 - inside.mean(1)


def render_clip(tool: str, rig: StereoRig, T_world_tool: np.ndarray):
    import mujoco

    from dreamitate_jax.sim.render import Renderer

    model = mujoco.MjModel.from_xml_string(scene_xml(tool, rig))
    data = mujoco.MjData(model)
    W, H = rig.cam1.width, rig.cam1.height
    frames = []
    with Renderer(model, W, H) as r:
        poses = [None] + list(T_world_tool)  # frame 0: the empty scene
        for T in poses:
            if T is None:
                data.mocap_pos[0] = [0.0, 0.0, -1.0]
                data.mocap_quat[0] = [1.0, 0.0, 0.0, 0.0]
            else:
                data.mocap_pos[0] = T[:3, 3]
                data.mocap_quat[0] = Rotation.from_matrix(T[:3, :3]).as_quat()[[3, 0, 1, 2]]
            mujoco.mj_forward(model, data)
            frames.append(np.stack([r.render(data, c, depth=False, seg=False)["rgb"] for c in ("cam1", "cam2")]))
    frames = np.stack(frames)  # (T + 1, 2, H, W, 3)
    return frames[:, 0], frames[:, 1]


def symmetries(mesh, n: int = 4000) -> list:
    """Rotations ``(3, 3)`` (quarter and half turns about the tool axes) that map the tool's
    surface onto itself: the ADD-S between the rotated samples and an independent sample set is
    no larger than 1.15x that of the unrotated ones (the sampling's own nearest-neighbour gap)."""
    a = sample_surface(mesh, n, seed=11)
    b = sample_surface(mesh, n, seed=12)
    I = jnp.eye(4)

    def gap(R):
        T = np.eye(4)
        T[:3, :3] = R
        pa = jnp.asarray(np.asarray(a) @ R.T, jnp.float32)
        d = jnp.min(jnp.sum((b[:, None, :] - pa[None, :, :]) ** 2, -1), -1)  # b -> nearest rotated a
        return float(jnp.mean(jnp.sqrt(d)))

    base = gap(np.eye(3))
    out = [np.eye(3)]
    for axis in np.eye(3):
        for ang in (np.pi / 2, np.pi, 3 * np.pi / 2):
            R = Rotation.from_rotvec(axis * ang).as_matrix()
            if gap(R) < 1.15 * base:
                out.append(R)
    del I
    return out


def stats(x):
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return {"median": None, "p90": None}
    return {"median": float(np.median(x)), "p90": float(np.percentile(x, 90))}


def evaluate(T_est, T_gt, pts, syms):
    T_est = jnp.asarray(T_est, jnp.float32)
    T_gt = jnp.asarray(T_gt, jnp.float32)
    re = np.asarray(rotation_error_deg(T_est, T_gt))
    re_sym = np.min(np.stack([np.asarray(rotation_error_deg(
        T_est, T_gt @ jnp.asarray(np.block([[S, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]), jnp.float32)))
        for S in syms]), 0)
    te = np.asarray(translation_error_mm(T_est, T_gt))
    ads = 1000.0 * np.asarray(add_s(T_est, T_gt, pts))
    return {"re_deg": stats(re), "re_sym_deg": stats(re_sym), "te_mm": stats(te), "adds_mm": stats(ads),
            "per_frame": {"re_deg": re.tolist(), "re_sym_deg": re_sym.tolist(), "te_mm": te.tolist()},
            "T_est": np.asarray(T_est).tolist(), "T_gt": np.asarray(T_gt).tolist()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=6, help="tool frames per clip (plus the empty frame 0)")
    ap.add_argument("--clips", type=int, default=1, help="clips per tool (independent trajectories), pooled")
    ap.add_argument("--span", type=float, default=1.0, help="scale of each clip's motion (see trajectory)")
    ap.add_argument("--scale", type=float, default=1.0, help="image scale relative to 768x448")
    ap.add_argument("--tools", default="gripper_left,scooper,brush,pusher")
    ap.add_argument("--fusion", default="both", choices=["joint", "midpoint", "both"])
    ap.add_argument("--hypotheses", type=int, default=1024)
    ap.add_argument("--fine-size", type=int, default=96)
    ap.add_argument("--opt", action="append", default=[], metavar="FIELD=VALUE",
                    help="a TrackConfig field to override (repeatable), e.g. axis_smoothing=0.5")
    ap.add_argument("--out", default="out/tracking_accuracy.json")
    args = ap.parse_args(argv)
    overrides = {}
    for o in args.opt:
        k, sep, v = o.partition("=")
        if not sep or k not in TrackConfig.__dataclass_fields__ or k in ("refine", "detect", "fusion"):
            ap.error(f"--opt {o!r}: expected FIELD=VALUE with FIELD a plain TrackConfig field")
        overrides[k] = ast.literal_eval(v)
    from dreamitate_jax.jaxcache import enable_compilation_cache

    enable_compilation_cache()  # the tracker compiles for ~1 min on a CPU; reruns load it
    os.environ.setdefault("MUJOCO_GL", "osmesa")

    from dreamitate_jax.sim.tools import tool_mesh as sim_tool_mesh, tool_spec

    W, H = int(round(768 * args.scale)), int(round(448 * args.scale))
    rig = StereoRig.paper_default().crop_resize(768, 448)
    if (W, H) != (768, 448):
        rig = rig.replace(cam1=rig.cam1.resize(W, H), cam2=rig.cam2.resize(W, H))
    fusions = ["joint", "midpoint"] if args.fusion == "both" else [args.fusion]
    report = {"image_size": [W, H], "frames_per_clip": args.frames, "clips": args.clips, "span": args.span,
              "device": str(jax.devices()[0]),
              "hypotheses": args.hypotheses, "fine_size": args.fine_size, "track_opts": overrides, "tools": {}}
    for tool in args.tools.split(","):
        tm = sim_tool_mesh(tool)
        mesh = make_mesh(tm.vertices, tm.faces, np.asarray(tm.visual.face_colors)[:, :3], name=tool)
        pts = sample_surface(mesh, 2000, seed=0)
        syms = symmetries(mesh)
        entry = {"faces": mesh.num_faces, "n_symmetries": len(syms), "tool_rgb": list(tool_spec(tool).rgba[:3]),
                 "clips": []}
        runs = {f: [] for f in fusions}
        cfgs = {f: TrackConfig(refine=RefineConfig(n_hypotheses=args.hypotheses, fine_size=args.fine_size), fusion=f,
                               **overrides) for f in fusions}
        meshes = {f: prepare_meshes(mesh, cfgs[f]) for f in fusions}  # decimated once per tool
        for j in range(args.clips):
            seed = TOOL_SEEDS.get(tool, 100) + 10 * j
            T_world = trajectory(args.frames, seed=seed, span=args.span)
            t0 = time.time()
            f1, f2 = render_clip(tool, rig, T_world)
            T1_gt = np.linalg.inv(np.asarray(rig.T_world_cam1, np.float64))[None] @ T_world
            T2_gt = np.linalg.inv(np.asarray(rig.T_world_cam2, np.float64))[None] @ T_world
            clip = {"seed": seed, "render_s": time.time() - t0,
                    "out_of_view": [out_of_view(mesh, T1_gt, rig.cam1).tolist(), out_of_view(mesh, T2_gt, rig.cam2).tolist()]}
            for fusion in fusions:
                t0 = time.time()
                res = track_stereo_video(f1, f2, rig, mesh, config=cfgs[fusion], meshes=meshes[fusion])
                jax.block_until_ready(res)
                sl = slice(1, None)  # frame 0 is the empty scene
                r = {"T1": np.asarray(res.T_cam1_tool[sl]), "V1": np.asarray(res.T_cam1_tool_view1[sl]),
                     "V2": np.asarray(res.T_cam2_tool_view2[sl]), "M": np.asarray(res.T_cam1_tool_midpoint[sl]),
                     "gt1": T1_gt, "gt2": T2_gt, "valid": np.asarray(res.valid[sl]), "score": np.asarray(res.score[sl]),
                     "frame0_valid": bool(res.valid[0]), "s": time.time() - t0}
                runs[fusion].append(r)
                clip[fusion] = {"valid": r["valid"].tolist(), "score": r["score"].tolist(), "frame0_valid": r["frame0_valid"],
                                "track_s_incl_compile": r["s"]}
            entry["clips"].append(clip)
        for fusion in fusions:
            cat = {k: np.concatenate([r[k] for r in runs[fusion]]) for k in ("T1", "V1", "V2", "M", "gt1", "gt2", "valid", "score")}
            entry[fusion] = {
                "fused": evaluate(cat["T1"], cat["gt1"], pts, syms),
                "view1": evaluate(cat["V1"], cat["gt1"], pts, syms),
                "view2": evaluate(cat["V2"], cat["gt2"], pts, syms),
                "valid": cat["valid"].tolist(),
                "score": cat["score"].tolist(),
                "frame0_valid": [r["frame0_valid"] for r in runs[fusion]],
                "track_s_incl_compile": [r["s"] for r in runs[fusion]],
            }
            if fusion == "joint":
                entry["midpoint_of_same_run"] = evaluate(cat["M"], cat["gt1"], pts, syms)
            e = entry[fusion]["fused"]
            n = len(cat["valid"])
            # the valid frames alone: what the policy passes on (it drops the flagged ones)
            ok = cat["valid"]
            ev_ok = evaluate(cat["T1"][ok], cat["gt1"][ok], pts, syms) if ok.any() else None
            entry[fusion]["fused_valid_only"] = ev_ok
            tail = "" if ev_ok is None else (f"; valid frames: re {ev_ok['re_sym_deg']['median']:.2f}/"
                                              f"{ev_ok['re_sym_deg']['p90']:.2f} (max {max(ev_ok['per_frame']['re_sym_deg']):.1f}) "
                                              f"te {ev_ok['te_mm']['median']:.2f}/{ev_ok['te_mm']['p90']:.2f} "
                                              f"(max {max(ev_ok['per_frame']['te_mm']):.1f})")
            print(f"{tool:14s} {fusion:8s} re {e['re_deg']['median']:.2f}/{e['re_deg']['p90']:.2f} deg "
                  f"(sym {e['re_sym_deg']['median']:.2f}/{e['re_sym_deg']['p90']:.2f}) "
                  f"te {e['te_mm']['median']:.2f}/{e['te_mm']['p90']:.2f} mm  valid {int(ok.sum())}/{n}{tail}  "
                  f"({sum(r['s'] for r in runs[fusion]):.0f} s)", flush=True)
        report["tools"][tool] = entry
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(args.out).with_suffix(".json.tmp")
        tmp.write_text(json.dumps(report, indent=1))
        tmp.replace(args.out)
    print(json.dumps({t: {f: v[f]["fused"]["re_sym_deg"] | {"te": v[f]["fused"]["te_mm"]} for f in fusions}
                      for t, v in report["tools"].items()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
