"""Self-attention kernels at the spatial-attention shapes of the full SVD UNet (25 frames at
768x448, batch 1: 5,376 tokens x 5 heads and 1,344 tokens x 10 heads, head dim 64), bf16:
cuDNN's flash attention (what the UNet runs by default), XLA's attention, and jax's Mosaic GPU
flash-attention kernel (``attention_mgpu``, FA3-style; what ``UNetConfig.attention_impl="mgpu"``
runs) over a grid of its tuning configurations, each through the UNet's own wrapper
(``unet._mgpu_attention``, which scales the logits and pads the queries where asked).

Each row: median time, TFLOP/s (4 N H S^2 D), and relative L2 error against an fp32 XLA
reference on the first two frames. A configuration that fails to build is reported, not fatal.
The last lines weigh each shape by how often the UNet runs it (5 self-attentions at the top
level, 5 at the next: 2 down + 3 up transformers each) and print the saving per UNet step of the
best configuration against cuDNN. Appends one JSON line to --out.

  python benchmarks/attention_kernel.py                   # GPU
"""

from __future__ import annotations

import argparse
import datetime as _dt
import itertools
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from dreamitate_jax.video import unet as U  # noqa: E402
from geglu_kernel import _median_ms  # noqa: E402  (this folder: the script's own sys.path entry)

# (N = B*T, S tokens, heads, head dim, self-attentions per UNet step)
SVD_SHAPES = [(25, 5376, 5, 64, 5), (25, 1344, 10, 64, 5)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--block-q", type=int, nargs="+", default=[64, 128])
    ap.add_argument("--block-kv", type=int, nargs="+", default=[64, 128])
    ap.add_argument("--steps", type=int, nargs="+", default=[2, 3, 4], help="max_concurrent_steps values")
    ap.add_argument("--out", default="benchmarks/attention_kernel.jsonl")
    args = ap.parse_args(argv)
    dev = jax.devices()[0]
    print(f"device {dev.device_kind} ({dev.platform}), jax {jax.__version__}", flush=True)
    rows, best_saving = [], 0.0
    for (n, s, h, d, count) in SVD_SHAPES:
        rng = np.random.default_rng(0)
        q, k, v = (jnp.asarray(rng.standard_normal((n, s, h, d)), jnp.bfloat16) for _ in range(3))
        ref = np.asarray(jax.jit(lambda a, b, c: jax.nn.dot_product_attention(
            a.astype(jnp.float32), b.astype(jnp.float32), c.astype(jnp.float32), implementation="xla"))(
            q[:2], k[:2], v[:2]))
        flop = 4.0 * n * h * s * s * d

        def run(name, fn):
            try:
                f = jax.jit(fn)
                out = f(q, k, v)
                rel = float(np.linalg.norm(np.asarray(out[:2], np.float32) - ref) / np.linalg.norm(ref))
                ms = _median_ms(lambda: f(q, k, v), args.iters, args.warmup)
            except Exception as e:  # noqa: BLE001 -- a configuration that does not build is a row
                print(f"  {s:5d} tokens {name}: failed: {type(e).__name__}: {str(e)[:600]}", flush=True)
                rows.append(dict(tokens=s, heads=h, impl=name, error=f"{type(e).__name__}: {str(e)[:600]}"))
                return None
            print(f"  {s:5d} tokens {name}: {ms:.3f} ms, {flop / ms / 1e9:.0f} TFLOP/s, rel L2 {rel:.1e}", flush=True)
            rows.append(dict(tokens=s, heads=h, impl=name, ms=round(ms, 4), tflops=round(flop / ms / 1e9, 1),
                             rel_l2=rel))
            return ms

        base = run("cudnn", lambda a, b, c: jax.nn.dot_product_attention(a, b, c, implementation="cudnn"))
        run("xla", lambda a, b, c: jax.nn.dot_product_attention(a, b, c, implementation="xla"))
        best = None
        for bq, bkv, st in itertools.product(args.block_q, args.block_kv, args.steps):
            if s % bkv or s < 2 * bq:
                continue
            ms = run(f"mgpu q{bq} kv{bkv} steps{st}",
                     lambda a, b, c, blk=(bq, bkv), st=st: _with_steps(st, a, b, c, blk))
            if ms is not None and (best is None or ms < best[0]):
                best = (ms, bq, bkv, st)
        if base and best:
            saving = count * (base - best[0])
            best_saving += saving
            print(f"{s} tokens: best mgpu q{best[1]} kv{best[2]} steps{best[3]} {best[0]:.3f} ms vs cuDNN "
                  f"{base:.3f} ms ({base / best[0]:.2f}x); x{count} per UNet step: {saving:+.2f} ms", flush=True)
    print(f"estimated saving per UNet step (best mgpu configuration per shape vs cuDNN): {best_saving:.2f} ms",
          flush=True)
    rec = dict(bench="attention_kernel", date=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
               device=dev.device_kind, jax=jax.__version__, rows=rows, saving_ms_per_unet_step=round(best_saving, 3))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "a") as f:
        f.write(json.dumps(rec) + "\n")


def _with_steps(steps, q, k, v, blocks):
    """The UNet's wrapper with this number of pipelined key steps (a module-level setting there)."""
    saved = U.MGPU_MAX_CONCURRENT_STEPS
    U.MGPU_MAX_CONCURRENT_STEPS = steps
    try:
        return U._mgpu_attention(q, k, v, blocks)
    finally:
        U.MGPU_MAX_CONCURRENT_STEPS = saved


if __name__ == "__main__":
    main()
