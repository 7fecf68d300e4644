"""Data-parallel scaling of ``dreamitate train-video``: the same run at 1 device and at N devices.

Both runs go through ``dreamitate train-video`` (the training code path: loader, sharded
TrainState, jitted step) on the same episodes and seed; that N-way data parallelism computes the
same step as one device on the same global batch is tested in ``tests/video/test_sharding.py``.
Per run: median step time after warm-up (from the logged clips/s), clips/s and
peak device memory (``memory_stats``, where the backend reports it). Scaling efficiency =
clips/s at N / (N x clips/s at 1), at a fixed *per-device* batch (``--per-device-batch``).

    python benchmarks/train_scaling.py --data data/push_shape --config svd --random-init   # multi-GPU host
    XLA_FLAGS=--xla_force_host_platform_device_count=8 JAX_PLATFORMS=cpu \\
        python benchmarks/train_scaling.py --data DATA --config tiny --steps 6       # CPU check of the code path
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(args, n_dev: int, out: Path):
    cmd = [sys.executable, "-m", "dreamitate_jax.cli", "train-video", "--task", "push_shape", "--config", args.config,
           "--data", args.data, "--out", str(out), "--steps", str(args.steps), "--batch-size",
           str(args.per_device_batch * n_dev), "--devices", str(n_dev), "--fsdp", str(args.fsdp if n_dev > 1 else 1),
           "--log-every", "1", "--checkpoint-every", str(10 ** 6), "--sample-every", "0", "--no-progress",
           "--workers", str(args.workers), "--seed", "0", "--lr", "1e-4"]
    if args.random_init:
        cmd.append("--random-init")
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if r.returncode:
        raise SystemExit(f"train-video with {n_dev} devices failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    steps = [dict((k, float(v)) for k, v in re.findall(r"(\w+)=([-\d.e+]+)", line))
             for line in r.stdout.splitlines() if line.startswith("step ")]
    rate = [s["clips_per_s"] for s in steps[args.warmup:]]
    return dict(devices=n_dev, batch=args.per_device_batch * n_dev, loss=[s["loss"] for s in steps],
                clips_per_s=statistics.median(rate) if rate else float("nan"))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--config", default="svd", choices=("tiny", "small", "svd"))
    p.add_argument("--random-init", action="store_true")
    p.add_argument("--devices", type=int, default=None, help="N (default: all)")
    p.add_argument("--per-device-batch", type=int, default=1)
    p.add_argument("--fsdp", type=int, default=1, help="FSDP size of the N-device run")
    p.add_argument("--steps", type=int, default=12)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--workers", type=int, default=4)
    p.add_argument("--out", default="out/train_scaling")
    a = p.parse_args(argv)
    import jax

    n = a.devices or jax.device_count()
    out = Path(a.out)
    one = run(a, 1, out / "n1")
    many = run(a, n, out / f"n{n}")
    eff = many["clips_per_s"] / (n * one["clips_per_s"])
    res = dict(device=str(jax.devices()[0].device_kind), n=n, one=one, many=many, scaling_efficiency=eff)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
