"""Host side of a training step: how fast the clip loader makes batches, with and without frames.

``dreamitate train-video`` keeps every clip's latents (``video.train.LatentCache``); once they
all fit, its loader runs with ``frames=False`` and serves each clip's conditioning images from
memory. Before, every batch still carried the 25 packed frames of each clip: decoded from the
videos, or read back from the ``--cache-dir`` .npz files in later epochs. This measures clips per
second of the loader alone (``make_batch`` on ``--workers`` threads, after one warm-up epoch)
for the three ways:

    python benchmarks/loader_host.py --data data/push_ov_192 --batch 32 --batches 20 --workers 2

Prints one JSON line per way (``--json FILE`` appends them).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _rate(loader, first: int, batches: int, pool) -> float:
    """Clips per second of batches ``first .. first + batches - 1``, the clips of each packed on
    ``pool``'s threads as the loader's producer thread does (``make_batch`` maps over its pool)."""
    loader._pool = pool
    try:
        t0 = time.perf_counter()
        for s in range(first, first + batches):
            loader.make_batch(s)
        return batches * loader.batch_size / (time.perf_counter() - t0)
    finally:
        loader._pool = None


def main(argv=None) -> int:
    from dreamitate_jax.data import ClipLoader, list_episodes

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="training episodes")
    p.add_argument("--size", default="192x112")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--batches", type=int, default=20, help="batches timed per way")
    p.add_argument("--workers", type=int, default=max(os.cpu_count() or 2, 2))
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    w, h = (int(v) for v in a.size.lower().split("x"))
    eps = list_episodes(a.data).complete
    rows = []
    with tempfile.TemporaryDirectory() as cache, ThreadPoolExecutor(a.workers) as pool:
        kw = dict(width=w, height=h, batch_size=a.batch, seed=0, workers=a.workers, process_index=0, process_count=1)
        ways = [("decode every clip (no cache)", ClipLoader(eps, **kw)),
                ("frames from the .npz clip cache", ClipLoader(eps, cache_dir=cache, **kw)),
                ("no frames (clips kept in memory)", ClipLoader(eps, frames=False, **kw))]
        n_clips = ways[0][1].n_clips
        warm = -(-n_clips // a.batch)  # one epoch fills the .npz cache / the in-memory clips
        for name, loader in ways:
            t0 = time.perf_counter()
            if name != ways[0][0]:
                _rate(loader, 0, warm, pool)
            warm_s = time.perf_counter() - t0
            rate = _rate(loader, warm, a.batches, pool)  # batches of a later epoch
            row = dict(bench="loader_host", way=name, clips_per_s=round(rate, 1), warm_epoch_s=round(warm_s, 1),
                       clips=n_clips, batch=a.batch, workers=a.workers, size=a.size,
                       date=time.strftime("%Y-%m-%d"))
            print(json.dumps(row), flush=True)
            rows.append(row)
    if a.json:
        with open(a.json, "a") as f:
            for r in rows:
                f.write(json.dumps(r) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
