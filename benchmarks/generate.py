"""A whole stereo-video generation on the GPU: 30 Euler steps of the full SVD-XT UNet + the
temporal VAE decode of 25 frames at 768x448 (+ CLIP and VAE encoding of the two conditioning
images), random weights, bf16 compute. Target (issue P4): <= 4 s after compilation.

  python benchmarks/generate.py                 # full size, GPU
  python benchmarks/generate.py --small         # tiny configs, CPU smoke run
"""
from __future__ import annotations

import argparse
import dataclasses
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

from dreamitate_jax.video import pipeline as pl  # noqa: E402
from dreamitate_jax.video import unet as unet_lib, vae as vae_lib, embedder as emb_lib  # noqa: E402


def _host_init(shapes, seed):
    rng = np.random.default_rng(seed)
    flat, treedef = jax.tree_util.tree_flatten_with_path(shapes)
    out = []
    for path, x in flat:
        name = jax.tree_util.keystr(path)
        if name.endswith("['kernel']") or name.endswith("['embedding']"):
            fan_in = int(np.prod(x.shape[:-1])) if name.endswith("['kernel']") else 1
            a = rng.standard_normal(x.shape, np.float32) / np.sqrt(max(fan_in, 1))
        elif name.endswith("['scale']"):
            a = np.ones(x.shape, np.float32)
        elif name.endswith("['mix_factor']"):
            a = np.full(x.shape, 0.5, np.float32)
        else:
            a = 0.02 * rng.standard_normal(x.shape, np.float32)  # biases, class/position embeddings
        out.append(jnp.asarray(a, dtype=x.dtype))
    return jax.tree_util.tree_unflatten(treedef, out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--small", action="store_true")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--guidance", type=float, default=1.0, help="1.0 = the paper (no unconditional pass); 2.0 = released code")
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--decode-chunk", type=int, default=25, help="frames per temporal-decoder call (diffusers default 14)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "generate.jsonl"))
    a = ap.parse_args(argv)

    bf16 = jnp.bfloat16
    if a.small:
        cfg = pl.PipelineConfig(unet_lib.UNetConfig.tiny(cross_attention_dim=32), vae_lib.VAEConfig.tiny(),
                                dataclasses.replace(emb_lib.CLIPVisionConfig.tiny(), projection_dim=32), num_frames=5, split=3, decode_chunk=a.decode_chunk)
        h, w = 32, 48
    else:
        cfg = pl.PipelineConfig(unet_lib.UNetConfig.svd_xt(dtype=bf16, param_dtype=bf16), dataclasses.replace(vae_lib.VAEConfig.svd(), dtype=bf16),
                                dataclasses.replace(emb_lib.CLIPVisionConfig.vit_h14(), dtype=bf16), decode_chunk=a.decode_chunk)
        h, w = 448, 768
    t0 = time.perf_counter()
    # Random weights drawn on the host (kernels ~ N(0, 1/fan_in), biases 0, norm scales 1, mixers
    # 0.5): compiling a device-side initialiser of 2.2e9 params takes minutes on XLA:GPU.
    shapes = jax.eval_shape(lambda k: pl.init_pipeline_params(cfg, k), jax.random.PRNGKey(0))
    params = jax.block_until_ready(_host_init(shapes, seed=0))
    t_init = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    im1 = jnp.asarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
    im2 = jnp.asarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8))

    def run(key):
        return pl.generate_jit(params, cfg, im1, im2, key, num_steps=a.steps, guidance=a.guidance, fps_id=6, motion_bucket_id=200)

    t0 = time.perf_counter()
    out = jax.block_until_ready(run(jax.random.PRNGKey(1)))
    t_compile = time.perf_counter() - t0
    times = []
    for i in range(a.iters):
        t0 = time.perf_counter()
        out = jax.block_until_ready(run(jax.random.PRNGKey(2 + i)))
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    dev = jax.devices()[0]
    rec = {"date": _dt.date.today().isoformat(), "device": getattr(dev, "device_kind", str(dev)), "jax": jax.__version__,
           "config": "small" if a.small else "svd_xt", "frames": cfg.num_frames, "hw": [h, w], "steps": a.steps,
           "guidance": a.guidance, "decode_chunk": a.decode_chunk, "init_s": round(t_init, 2), "first_call_s": round(t_compile, 2),
           "generate_s_median": round(med, 4), "generate_s_all": [round(t, 4) for t in times],
           "output_shape": list(out.shape), "output_dtype": str(out.dtype)}
    print(json.dumps(rec))
    print(f"generate: {med:.3f} s median over {a.iters} ({a.steps} steps + decode of {cfg.num_frames} frames at {w}x{h}); "
          f"first call (compile) {t_compile:.1f} s")
    with open(a.out, "a") as f:
        f.write(json.dumps(rec) + "\n")


if __name__ == "__main__":
    main()
