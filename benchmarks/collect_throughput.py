"""Collection throughput: episodes per minute of `dreamitate collect`.

    MUJOCO_GL=osmesa python benchmarks/collect_throughput.py --task sweeping --n 4 [--size 1280x720] [--workers W]
    MUJOCO_GL=osmesa python benchmarks/collect_throughput.py --task push_shape --n 8 --size 384x224 --fps 6 --steps 3
    MUJOCO_GL=egl    python benchmarks/collect_throughput.py ...      # on the GPU machine

Collects ``n`` fresh episodes into a temporary folder (deleted afterwards) and prints
episodes/minute, seconds per episode (wall and per worker), attempts, the backend and cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--task", default="sweeping")
    p.add_argument("--n", type=int, default=4)
    p.add_argument("--size", default="1280x720")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--steps", type=int, default=1, help="push-shape: pushes (2-s steps) per episode")
    a = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    from dreamitate_jax.collect import collect, parse_size

    size = parse_size(a.size)
    out = tempfile.mkdtemp(prefix="collect_bench_")
    try:
        t0 = time.time()
        res = collect(a.task, "train", a.n, out, seed=a.seed, workers=a.workers, size=size, progress=False,
                      fps=a.fps, steps=a.steps)
        wall = time.time() - t0
        mb = sum(f.stat().st_size for f in __import__("pathlib").Path(out).rglob("*") if f.is_file()) / 1e6
    finally:
        shutil.rmtree(out, ignore_errors=True)
    row = dict(task=a.task, n=a.n, size=a.size, fps=a.fps, steps=a.steps, workers=a.workers or os.cpu_count(), cores=os.cpu_count(),
               backend=os.environ["MUJOCO_GL"], host=platform.node(), wall_s=round(wall, 1),
               episodes_per_min=round(a.n / wall * 60, 2),
               mean_episode_s_per_worker=round(sum(r["seconds"] for r in res) / a.n, 1),
               attempts=sum(r["attempts"] for r in res), success=sum(bool(r["success"]) for r in res),
               mb_written=round(mb, 1))
    print(json.dumps(row))


if __name__ == "__main__":
    main()
