"""Parts of the full SVD UNet step at their real shapes (25 frames at 768x448, batch 1, bf16), each
form the UNet can run, timed alone: the leads for #5's last milliseconds.

- temporal self-attention (the temporal transformers' attn1 core, q/k/v given): XLA's attention on
  the (B * H*W, T, heads, D) layout the UNet hands it (``temporal_attention="xla"``, the default),
  against the Pallas kernel on the frames-major (B, T, H*W, C) layout (``"pallas"``) over a grid
  of its blocks;
- temporal 3x1x1 convolution: cuDNN's (3, 1) convolution (``temporal_conv="conv2d"``, default)
  against one GEMM to the three taps' outputs (``"gemm"``);
- GroupNorm (the spatial ResBlocks' norm1): flax's two-pass statistics against
  ``ShiftedGroupNorm`` (``fast_norm``).

Each row: median ms per call (host-synchronised; the dispatch floor, a one-element jit, is printed
first), the relative L2 difference from the default form, and the count per UNet step, so that the
last lines give each alternative's saving per step. Appends one JSON line to --out.

  python benchmarks/unet_parts.py                 # GPU
  python benchmarks/unet_parts.py --small         # CPU smoke run (small shapes, Pallas interpreter)
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import flax.linen as nn  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from dreamitate_jax.video import kernels  # noqa: E402
from dreamitate_jax.video import unet as U  # noqa: E402
from geglu_kernel import _median_ms  # noqa: E402  (this folder: the script's own sys.path entry)

# (name, H, W, C, heads, count per step): latents 56x96 at the top level of 768x448
LEVELS = [("l1", 56, 96, 320, 5), ("l2", 28, 48, 640, 10), ("l3", 14, 24, 1280, 20), ("l4", 7, 12, 1280, 20)]
TATTN_COUNT = {"l1": 5, "l2": 5, "l3": 5, "l4": 1}      # transformers: 2 down + 3 up; the mid block's
TCONV_COUNT = {"l1": 10, "l2": 10, "l3": 10, "l4": 14}  # temporal ResBlocks x 2 convs
GN_COUNT = {"l1": 10, "l2": 10, "l3": 10, "l4": 14}     # spatial ResBlocks x 2 norms (norm1's shape)


def _rel(a, b):
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--small", action="store_true")
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--parts", nargs="+", default=["tattn", "tconv", "gn"])
    ap.add_argument("--tattn-blocks", nargs="+", default=["16x4x2", "16x2x2", "32x4x3", "16x4x2x2", "16x4x2x4", "16x8x2x4", "32x8x3x4"],
                    metavar="BSxWARPSxSTAGES[xGROUP]")
    ap.add_argument("--out", default="benchmarks/unet_parts.jsonl")
    args = ap.parse_args(argv)
    T, dt = 25, jnp.bfloat16
    levels = LEVELS
    if args.small:
        T, levels, args.iters, args.warmup = 5, [("s1", 4, 8, 64, 2)], 2, 1
        args.tattn_blocks = args.tattn_blocks[:1]
    dev = jax.devices()[0]
    print(f"device {dev.device_kind} ({dev.platform}), jax {jax.__version__}; T={T}, bf16", flush=True)
    one, inc = jnp.zeros((1,), jnp.float32), jax.jit(lambda a: a + 1)
    floor = _median_ms(lambda: inc(one), args.iters, args.warmup)
    print(f"dispatch floor (one-element jit): {floor:.3f} ms", flush=True)
    rows, savings = [], {}
    rng = np.random.default_rng(0)

    def timed(part, level, form, fn, inputs, ref=None, count=1):
        try:
            f = jax.jit(fn)
            out = f(*inputs)
            rel = None if ref is None else _rel(out, ref)
            ms = _median_ms(lambda: f(*inputs), args.iters, args.warmup)
        except Exception as e:  # noqa: BLE001 -- a form that does not build is a row, not the end
            print(f"  {part} {level} {form}: failed: {type(e).__name__}: {str(e)[:500]}", flush=True)
            rows.append(dict(part=part, level=level, form=form, error=f"{type(e).__name__}: {str(e)[:500]}"))
            return None, None
        print(f"  {part} {level} {form}: {ms:.3f} ms" + ("" if rel is None else f", rel L2 vs default {rel:.1e}")
              + f"  (x{count} per step)", flush=True)
        rows.append(dict(part=part, level=level, form=form, ms=round(ms, 4), rel_l2=rel, count=count))
        return ms, out

    def note_saving(part, level, base, best, count):
        if base is not None and best is not None:
            s = count * (base - best[0])
            savings[(part, level)] = (s, best[1])
            print(f"  -> {part} {level}: best {best[1]} {best[0]:.3f} ms vs default {base:.3f}; "
                  f"x{count}: {s:+.2f} ms per step", flush=True)

    for name, H, W, C, heads in levels:
        S, D = H * W, C // heads
        if "tattn" in args.parts:
            q, k, v = (jnp.asarray(rng.standard_normal((1, T, S, C)), dt) for _ in range(3))
            n = TATTN_COUNT.get(name, 1)

            def xla_form(q, k, v, S=S, heads=heads, D=D):  # the UNet's default: q, k, v are (B, S, T, C) there
                sw = lambda a: jnp.swapaxes(a, 1, 2).reshape(S, T, heads, D)  # noqa: E731
                o = jax.nn.dot_product_attention(sw(q), sw(k), sw(v), implementation="xla")
                return jnp.swapaxes(o.reshape(1, S, T, C), 1, 2)

            # the default's own layout: q, k, v made (B*S, T, heads, D) by the producers, as in the UNet
            q4, k4, v4 = (jnp.swapaxes(a, 1, 2).reshape(S, T, heads, D) for a in (q, k, v))
            base, ref4 = timed("tattn", name, "xla (B*S, T, heads, D) in and out", lambda a, b, c: jax.nn.dot_product_attention(
                a, b, c, implementation="xla"), (q4, k4, v4), count=n)
            ref = None if ref4 is None else jnp.swapaxes(ref4.reshape(1, S, T, C), 1, 2)
            timed("tattn", name, "xla with the layout transposes", xla_form, (q, k, v), ref, count=n)
            best = None
            for blk in args.tattn_blocks:
                b = tuple(int(x) for x in blk.split("x"))
                if S % b[0]:
                    continue
                ms, _ = timed("tattn", name, f"pallas {blk}", lambda a, bb, c, b=b, heads=heads: kernels.temporal_attention(
                    a, bb, c, heads, blocks=b), (q, k, v), ref, count=n)
                if ms is not None and (best is None or ms < best[0]):
                    best = (ms, f"pallas {blk}")
            note_saving("tattn", name, base, best, n)
        if "tconv" in args.parts:
            x = jnp.asarray(rng.standard_normal((1, T, H, W, C)), dt)
            n = TCONV_COUNT.get(name, 1)
            conv2d, gemm = U.TemporalConv2D(C, dt, jnp.bfloat16), U.TemporalConvGemm(C, dt, jnp.bfloat16)
            p = conv2d.init(jax.random.PRNGKey(1), x)
            base, ref = timed("tconv", name, "conv2d (cuDNN)", lambda p, x: conv2d.apply(p, x), (p, x), count=n)
            ms, _ = timed("tconv", name, "gemm", lambda p, x: gemm.apply(p, x), (p, x), ref, count=n)
            note_saving("tconv", name, base, None if ms is None else (ms, "gemm"), n)
        if "gn" in args.parts:
            x = jnp.asarray(rng.standard_normal((T, H, W, C)) * 2 + 0.5, dt)
            n = GN_COUNT.get(name, 1)
            two = U.ShiftedGroupNorm(32, 1e-5)  # params are the same for both forms
            p = two.init(jax.random.PRNGKey(2), x)
            flax_gn = nn.GroupNorm(num_groups=32, epsilon=1e-5, dtype=jnp.float32, use_fast_variance=False)
            base, ref = timed("gn", name, "two-pass (flax)", lambda p, x: flax_gn.apply(
                p, x.astype(jnp.float32)).astype(dt), (p, x), count=n)
            ms, _ = timed("gn", name, "shifted one-pass", lambda p, x: two.apply(p, x).astype(dt), (p, x), ref, count=n)
            note_saving("gn", name, base, None if ms is None else (ms, "shifted"), n)
    by_part = {}
    for (part, _), (s, _) in savings.items():
        by_part[part] = by_part.get(part, 0.0) + s
    print("saving per UNet step, best alternative per level against the default: "
          + ", ".join(f"{k} {v:+.2f} ms" for k, v in by_part.items()), flush=True)
    rec = dict(bench="unet_parts", date=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
               device=dev.device_kind, jax=jax.__version__, frames=T, floor_ms=round(floor, 4), rows=rows,
               saving_ms_per_step={k: round(v, 3) for k, v in by_part.items()},
               best_per_level={f"{p}:{lv}": b for (p, lv), (_, b) in savings.items()})
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "a") as f:
        f.write(json.dumps(rec) + "\n")


if __name__ == "__main__":
    main()
