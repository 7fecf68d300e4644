"""Copy a folder of episodes at a smaller size (the clip pipeline's crop/resize), resumably.

The GPU machine takes at most 64 MiB per call. The push-shape training set at 384x224 (600
episodes, ~52 MB) leaves no room for a checkpoint beside it; at the model's 192x112 it is about
half that, and the clip loader sees the same frames up to one more mp4 encoding (36.9 dB PSNR on
a training clip; the intrinsics are exact). Episodes already in DST are skipped.

    python experiments/resize_episodes.py data/push_ov data/push_ov_192 --size 192x112
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("src")
    p.add_argument("dst")
    p.add_argument("--size", default="192x112", help="WIDTHxHEIGHT")
    p.add_argument("--workers", type=int, default=1, help="processes (each episode is resized by one)")
    a = p.parse_args(argv)
    from dreamitate_jax.data import episode as ep

    try:
        w, h = (int(v) for v in a.size.lower().split("x"))
    except ValueError:
        raise SystemExit(f"--size: expected WIDTHxHEIGHT, got {a.size!r}")
    listing = ep.list_episodes(a.src)
    if not listing.complete:
        raise SystemExit(f"{a.src}: no complete episodes")
    dst = Path(a.dst)
    dst.mkdir(parents=True, exist_ok=True)
    ep.remove_stale_tmp(dst)
    todo = [(src, dst / Path(src).name) for src in listing.complete if not (dst / Path(src).name).exists()]
    skipped = len(listing.complete) - len(todo)
    if a.workers > 1 and len(todo) > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(a.workers) as pool:
            pool.starmap(ep.resize_episode, [(s, o, w, h) for s, o in todo], chunksize=4)
    else:
        for src, out in todo:
            ep.resize_episode(src, out, w, h)
    done = len(todo)
    print(f"{done} episodes resized to {w}x{h} in {dst} ({skipped} already there)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
