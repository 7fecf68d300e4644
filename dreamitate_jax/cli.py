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

    return run_demo(out_dir=args.out, seed=args.seed)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dreamitate", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="run the end-to-end pipeline that exists on an embedded default (CPU, minutes)")
    d.add_argument("--out", default="out/demo", help="folder for the demo's outputs")
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(fn=_cmd_demo)

    r = sub.add_parser("rig", help="inspect / validate a rig.json, or write the paper's default rig")
    rs = r.add_subparsers(dest="action", required=True)
    rv = rs.add_parser("show", help="validate a rig file and print its geometry")
    rv.add_argument("path")
    rd = rs.add_parser("default", help="write StereoRig.paper_default() to a file")
    rd.add_argument("--out", required=True)
    r.set_defaults(fn=_cmd_rig)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.fn(args) or 0)
    except ValueError as e:  # boundary errors: one clear line, no traceback
        print(f"dreamitate {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
