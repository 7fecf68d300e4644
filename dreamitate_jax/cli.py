"""The ``dreamitate`` command. Subcommands validate their arguments and files at the boundary."""
from __future__ import annotations

import argparse
import json
import sys
import time


def _cmd_rig(args) -> int:
    from .camera import StereoRig

    if args.action == "default":
        rig = StereoRig.paper_default()
        rig.save(args.out)
        print(f"wrote the paper's default rig to {args.out}")
        return 0
    rig = StereoRig.load(args.path)  # ValueError names the file and field
    T12 = rig.T_cam1_cam2
    print(json.dumps({
        "file": args.path,
        "cam1": rig.cam1.to_dict(), "cam2": rig.cam2.to_dict(),
        "baseline_m": round(float(rig.baseline), 4),
        "axis_angle_deg": round(float(rig.axis_angle_deg), 3),
        "T_cam1_cam2": [[round(float(x), 6) for x in row] for row in T12.tolist()],
    }, indent=2))
    return 0


def _cmd_demo(args) -> int:
    from .demo import run_demo

    return run_demo(out_dir=args.out, seed=args.seed, checkpoint=args.checkpoint, trials=args.trials,
                    samples=args.samples, chunks=args.chunks, steps=args.steps, oracle=args.oracle)


def _cmd_track(args) -> int:
    from .realrig import parse_rgb, track_video

    doc = track_video(args.video, args.rig, args.mesh, args.units, args.out, tool_rgb=parse_rgb(args.tool_rgb),
                      base_extrinsic=args.base_extrinsic, symmetry=args.symmetry)
    frames = "robot base and camera 1" if "T_base_tool" in doc else "camera 1"
    print(f"wrote {args.out} and its .json: {doc['frames']} tool poses at {doc['fps']:g} fps in {frames}, "
          f"{doc['n_valid']} valid")
    return 0


def _cmd_generate(args) -> int:
    from .realrig import generate_from_images, parse_size

    info = generate_from_images(args.cam1, args.cam2, args.rig, args.checkpoint, args.out,
                                size=parse_size(args.size) if args.size else None,
                                steps=args.steps, guidance=args.guidance, seed=args.seed, fps=args.fps,
                                motion_bucket_id=args.motion_bucket_id)
    print(f"wrote {args.out} ({info['num_frames']} frames: camera 1 then camera 2 from frame {info['split']}), "
          f"its rig {info['rig']} and {info['video'].rsplit('.', 1)[0]}.json")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dreamitate", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="the whole loop on a few held-out push-shape scenes with the shipped small "
                                    "model (CPU, minutes)")
    d.add_argument("--out", default="out/demo", help="folder for the demo's outputs")
    d.add_argument("--checkpoint", default=None, help="model folder (default: assets/checkpoints/push_shape_small, "
                                                      "else the shipped push_shape_small_wip)")
    d.add_argument("--oracle", action="store_true", help="no model: the loop behind the generator on oracle dreams "
                                                         "(each scene's own demonstration as the dream)")
    d.add_argument("--trials", type=int, default=2, help="held-out test scenes")
    d.add_argument("--samples", type=int, default=1, help="rollouts per scene (the paper scores the best of 4; 1 keeps a CPU run short)")
    d.add_argument("--chunks", type=int, default=1, help="executed plans per rollout (re-planning in between)")
    d.add_argument("--steps", type=int, default=None, help="sampler steps (default: the checkpoint's)")
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(fn=_cmd_demo)

    t = sub.add_parser("track", help="track the tool through a packed stereo video (real rig)")
    t.add_argument("--video", required=True, help="packed stereo video written by dreamitate generate")
    t.add_argument("--rig", required=True, help="rig.json at the video's resolution (generate writes VIDEO.rig.json)")
    t.add_argument("--mesh", required=True, help="the tool's CAD mesh (OBJ, STL, PLY)")
    t.add_argument("--units", required=True, choices=("m", "mm"), help="units of the mesh file's coordinates")
    t.add_argument("--out", required=True, help="output .npz (a .json with the same content is written beside it)")
    t.add_argument("--tool-rgb", default=None, help="the tool's colour R,G,B (0..255) for colour segmentation; a tool "
                   "with parts of other colours: its own first, then the others, separated by ; "
                   "(those parts are then unknown to the silhouette and the poses are also chosen by colour)")
    t.add_argument("--base-extrinsic", default=None,
                   help="JSON with T_base_cam1 (camera 1 in the robot base frame): also writes T_base_tool")
    t.add_argument("--symmetry", type=int, default=1,
                   help="the tool's n-fold rotational symmetry about its z axis (2: looks the same turned 180 deg)")
    t.set_defaults(fn=_cmd_track)

    sub.add_parser("evaluate", add_help=False,
                   help="closed-loop evaluation in simulation (dreamitate evaluate --help for its flags)")

    g = sub.add_parser("generate", help="generate a stereo video of the task from two camera images (real rig)")
    g.add_argument("--cam1", required=True, help="camera-1 image (the rig's cam1 resolution)")
    g.add_argument("--cam2", required=True, help="camera-2 image")
    g.add_argument("--rig", required=True, help="rig.json of the two cameras")
    g.add_argument("--checkpoint", required=True,
                   help="model folder: a model pack (e.g. assets/checkpoints/push_shape_small) or a diffusers SVD pipeline")
    g.add_argument("--out", required=True, help="output mp4 (a .rig.json and a .json are written beside it)")
    g.add_argument("--size", default=None, help="model resolution WxH (default: the checkpoint's; paper 768x448)")
    g.add_argument("--steps", type=int, default=None, help="sampler steps (default: the checkpoint's; paper 30)")
    g.add_argument("--guidance", type=float, default=1.0, help="classifier-free guidance (paper 1.0: no unconditional pass)")
    g.add_argument("--fps", type=int, default=None, help="fps_id micro-conditioning (default: the checkpoint's)")
    g.add_argument("--motion-bucket-id", type=int, default=None, help="default: the checkpoint's (paper 200)")
    g.add_argument("--seed", type=int, default=0)
    g.set_defaults(fn=_cmd_generate)

    sub.add_parser("train-video", add_help=False,
                   help="fine-tune / train the stereo video model (dreamitate train-video --help for its flags)")

    sub.add_parser("train-policy", add_help=False,
                   help="train the Diffusion Policy baseline (dreamitate train-policy --help for its flags)")

    sub.add_parser("collect", add_help=False,
                   help="record simulated stereo demonstrations (dreamitate collect --help for its flags)")

    r = sub.add_parser("rig", help="inspect / validate a rig.json, or write the paper's default rig")
    rs = r.add_subparsers(dest="action", required=True)
    rv = rs.add_parser("show", help="validate a rig file and print its geometry")
    rv.add_argument("path")
    rd = rs.add_parser("default", help="write StereoRig.paper_default() to a file")
    rd.add_argument("--out", required=True)
    r.set_defaults(fn=_cmd_rig)
    return p


_DELEGATED = {"train-video": ".video.train_cli", "train-policy": ".policy.dp_train", "collect": ".collect",
              "evaluate": ".evaluate"}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    from .jaxcache import enable_compilation_cache

    enable_compilation_cache()  # $DREAMITATE_JAX_CACHE (0: off); train-video's --compilation-cache wins
    if argv and argv[0] in _DELEGATED:  # commands with their own parsers
        import importlib

        mod = importlib.import_module(_DELEGATED[argv[0]], __package__)
        try:
            return int(mod.main(argv[1:]) or 0)
        except ValueError as e:
            print(f"dreamitate {argv[0]}: error: {e}", file=sys.stderr)
            return 2
    args = build_parser().parse_args(argv)
    try:
        return int(args.fn(args) or 0)
    except ValueError as e:  # boundary errors: one clear line, no traceback
        print(f"dreamitate {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
