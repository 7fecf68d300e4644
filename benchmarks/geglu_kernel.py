"""The fused Pallas GEGLU (``video.kernels.geglu_matmul``) against XLA's GEMM + elementwise GELU, at
the feed-forward shapes of the full SVD UNet (25 frames at 768x448, batch 1), bf16.

For each (M tokens, K channels, F = 4K) shape: XLA's time for the UNet's own form (what
``UNetConfig.geglu="xla"`` runs: ``nn.Dense`` in bf16, so the GEMM writes the (M, 2F) projection
in bf16, then the fp32 GELU and product), XLA's time for ``geglu_reference`` (fp32 accumulation
and fp32 projection, the kernel's numerics), the kernel's time for each block configuration,
and each one's relative L2 error against the fp32 reference. Savings are counted against the
UNet's form. (The first GPU run, 2026-12-23, had only the fp32 form, which writes twice the
bytes: it overstated the kernel's gain, see benchmarks/RESULTS.md.) The last line weighs each shape by how many
feed-forwards the UNet runs at it (15 per level, 3 in the mid block) and prints the estimated
saving per UNet step for the best configuration. Appends one JSON line to --out.

  python benchmarks/geglu_kernel.py                       # GPU
  python benchmarks/geglu_kernel.py --small               # small shapes, Pallas interpreter (CPU)
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from dreamitate_jax.video.kernels import geglu_matmul, geglu_reference, gelu_exact  # noqa: E402

# (M, K, F, count per UNet step): SVD-XT at 25 x 56 x 96 latents; each spatio-temporal transformer
# has three feed-forwards (spatial ff, temporal ff_in and ff); 5 transformers per level, 1 mid.
SVD_SHAPES = [(134400, 320, 1280, 15), (33600, 640, 2560, 15), (8400, 1280, 5120, 15), (2100, 1280, 5120, 3)]
SMALL_SHAPES = [(300, 64, 256, 1), (96, 128, 512, 1)]
# 2026-12-23 (H100): 128x128x64x8x3 best at three of four shapes; 128x256x64x8x3 over the shared
# memory; 4 warps with two 128x128 accumulators, and 256-row tiles, slow. With three stages a
# 128x128x64 program takes 147 KB of shared memory, one program per SM: fewer stages (two per SM)
# and a smaller k-step are the next to try.
DEFAULT_BLOCKS = ["128x128x64x8x3", "128x128x64x8x2", "128x128x32x8x3", "128x64x64x8x2", "128x64x64x4x2",
                  "64x128x64x4x2", "128x64x64x4x3"]


def unet_form(x, w, b):
    """The UNet's XLA GEGLU: the projection in x's dtype (bf16), then h * gelu(gate) in fp32."""
    hg = jnp.dot(x, w.astype(x.dtype)) + b.astype(x.dtype)
    h, g = jnp.split(hg, 2, axis=-1)
    return (h.astype(jnp.float32) * gelu_exact(g)).astype(x.dtype)


def _median_ms(fn, iters, warmup):
    for _ in range(warmup):
        fn().block_until_ready()
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn().block_until_ready()
        ts.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ts)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--small", action="store_true", help="small shapes in Pallas' interpreter (CPU smoke run)")
    ap.add_argument("--blocks", nargs="*", default=None, metavar="BMxBNxBKxWxS")
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "geglu_kernel.jsonl"))
    args = ap.parse_args(argv)
    shapes = SMALL_SHAPES if args.small else SVD_SHAPES
    blocks = args.blocks or (["32x64x32x4x1"] if args.small else DEFAULT_BLOCKS)
    iters, warmup = (2, 1) if args.small else (args.iters, args.warmup)
    dev = jax.devices()[0]
    print(f"jax {jax.__version__} on {dev.platform}:{dev.device_kind}", flush=True)

    rows = []
    rng = np.random.default_rng(0)
    for M, K, F, count in shapes:
        x = jnp.asarray(rng.standard_normal((M, K)), jnp.bfloat16)
        w = jnp.asarray(rng.standard_normal((K, 2 * F)) / np.sqrt(K), jnp.bfloat16)
        b = jnp.asarray(0.1 * rng.standard_normal((2 * F,)), jnp.bfloat16)
        ref = np.asarray(geglu_reference(x.astype(jnp.float32), w.astype(jnp.float32), b.astype(jnp.float32)))
        rel = lambda o: float(np.linalg.norm(np.asarray(o, np.float32) - ref) / np.linalg.norm(ref))  # noqa: E731
        xla = jax.jit(unet_form)
        xla_ms = _median_ms(lambda: xla(x, w, b), iters, warmup)
        xla32 = jax.jit(geglu_reference)
        xla32_ms = _median_ms(lambda: xla32(x, w, b), iters, warmup)
        row = dict(M=M, K=K, F=F, count=count, xla_ms=round(xla_ms, 4), xla_rel_l2=rel(xla(x, w, b)),
                   xla_fp32_ms=round(xla32_ms, 4), xla_fp32_rel_l2=rel(xla32(x, w, b)), pallas={})
        print(f"M={M} K={K} F={F} (x{count}): xla (UNet form) {xla_ms:.3f} ms (rel L2 {row['xla_rel_l2']:.1e}); "
              f"xla fp32 projection {xla32_ms:.3f} ms (rel L2 {row['xla_fp32_rel_l2']:.1e})", flush=True)
        for blk in blocks:
            cfg = tuple(int(n) for n in blk.split("x"))
            fn = jax.jit(lambda x, w, b, cfg=cfg: geglu_matmul(x, w, b, blocks=cfg))
            try:
                out = fn(x, w, b)
                ms = _median_ms(lambda: fn(x, w, b), iters, warmup)
            except Exception as e:  # a block configuration the compiler refuses (shared memory, shape)
                print(f"  pallas {blk}: failed: {type(e).__name__}: {str(e)[:300]}", flush=True)
                row["pallas"][blk] = dict(error=f"{type(e).__name__}: {str(e)[:300]}")
                continue
            row["pallas"][blk] = dict(ms=round(ms, 4), rel_l2=rel(out))
            print(f"  pallas {blk}: {ms:.3f} ms (x{xla_ms / ms:.2f} vs xla; rel L2 {rel(out):.1e})", flush=True)
        rows.append(row)

    # the best single configuration over the UNet's mix of shapes (one GEGLU_BLOCKS for all)
    total_xla = sum(r["xla_ms"] * r["count"] for r in rows)
    best = None
    for blk in blocks:
        if all("ms" in r["pallas"].get(blk, {}) for r in rows):
            t = sum(r["pallas"][blk]["ms"] * r["count"] for r in rows)
            best = min(best or (t, blk), (t, blk))
    per_shape_best = sum(min([r["xla_ms"]] + [v["ms"] for v in r["pallas"].values() if "ms" in v]) * r["count"]
                         for r in rows)
    summary = dict(unet_geglu_xla_ms=round(total_xla, 3),
                   best_blocks=best[1] if best else None, unet_geglu_best_ms=round(best[0], 3) if best else None,
                   unet_geglu_per_shape_best_ms=round(per_shape_best, 3))
    print(f"per UNet step, all GEGLUs: xla {total_xla:.2f} ms; pallas {best[1]} {best[0]:.2f} ms "
          f"(saves {total_xla - best[0]:.2f} ms); best per shape {per_shape_best:.2f} ms" if best else
          f"per UNet step, all GEGLUs: xla {total_xla:.2f} ms; no block configuration ran at every shape", flush=True)
    rec = dict(bench="geglu_kernel", date=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
               device=f"{dev.platform}:{dev.device_kind}", jax=jax.__version__, small=args.small, shapes=rows,
               **summary)
    with open(args.out, "a") as f:
        f.write(json.dumps(rec) + "\n")
    return rec


if __name__ == "__main__":
    main()
