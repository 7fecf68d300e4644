"""A whole stereo-video generation on the GPU: 30 Euler steps of the full SVD-XT UNet + the
temporal VAE decode of 25 frames at 768x448 (+ CLIP and VAE encoding of the two conditioning
images), random weights, bf16 compute. Target (issue P4): <= 4 s after compilation.

  python benchmarks/generate.py                 # full size, GPU
  python benchmarks/generate.py --small         # tiny configs, CPU smoke run
  python benchmarks/generate.py --torch         # + diffusers' StableVideoDiffusionPipeline, same sizes, same run

The PyTorch reference is diffusers' own pipeline built from the same configs with random weights
(no download): one conditioning image (diffusers has no stereo conditioning; ours encodes two, a
negligible difference), the same 30 Euler steps at CFG 1.0 (``max_guidance_scale=1.0`` skips the
unconditional pass there too), the same decode chunk, bf16 weights on a GPU, the video left on the
device (``output_type="pt"``), timed between CUDA synchronisations.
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
    ap.add_argument("--torch", action="store_true", help="also time diffusers' pipeline in this run")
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
    torch_rec = None
    if a.torch:
        # diffusers first, before JAX touches the GPU: JAX's allocator takes 75% of the card's
        # memory at its first use and keeps it (the other order ran out of memory on an H100)
        try:
            torch_rec = bench_torch_pipeline(cfg, h, w, a.steps, a.iters, a.decode_chunk)
        except Exception as e:  # noqa: BLE001 -- reported, ours is still timed
            torch_rec = {"error": f"{type(e).__name__}: {str(e)[:300]}"}
            print(f"diffusers pipeline failed: {torch_rec['error']}", flush=True)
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
    if torch_rec is not None:
        rec["torch"] = torch_rec
        if "generate_s_median" in torch_rec:
            rec["speedup_vs_diffusers"] = round(torch_rec["generate_s_median"] / med, 3)
    print(json.dumps(rec))
    if "speedup_vs_diffusers" in rec:
        t = rec["torch"]
        print(f"diffusers pipeline: {t['generate_s_median']:.3f} s median over {a.iters} (first call "
              f"{t['first_call_s']:.1f} s); ours {rec['speedup_vs_diffusers']:.2f}x faster")
    print(f"generate: {med:.3f} s median over {a.iters} ({a.steps} steps + decode of {cfg.num_frames} frames at {w}x{h}); "
          f"first call (compile) {t_compile:.1f} s")
    with open(a.out, "a") as f:
        f.write(json.dumps(rec) + "\n")


def bench_torch_pipeline(cfg, h, w, steps, iters, decode_chunk):
    """diffusers' StableVideoDiffusionPipeline from our configs, random weights; median seconds."""
    import diffusers
    import torch
    import transformers
    from PIL import Image

    from _diffusers_ref import diffusers_modules, svd_scheduler

    dev = "cuda" if torch.cuda.is_available() else "cpu"
    dtype = torch.bfloat16 if dev == "cuda" else torch.float32
    torch.manual_seed(0)
    t0 = time.perf_counter()
    with torch.device(dev):  # initialise on the GPU: 2.2e9 params on the host take minutes
        unet, vae, clip = diffusers_modules(cfg.unet, cfg.vae, cfg.embedder, clip_image_size=224)
    pipe = diffusers.StableVideoDiffusionPipeline(vae=vae.eval(), image_encoder=clip.eval(), unet=unet.eval(),
                                                  scheduler=svd_scheduler(),
                                                  feature_extractor=transformers.CLIPImageProcessor())
    pipe = pipe.to(dev, dtype)
    t_init = time.perf_counter() - t0
    pipe.set_progress_bar_config(disable=True)
    img = Image.fromarray(np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8))

    def run(seed):
        if dev == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        with torch.no_grad():
            frames = pipe(img, height=h, width=w, num_frames=cfg.num_frames, num_inference_steps=steps,
                          min_guidance_scale=1.0, max_guidance_scale=1.0, fps=7, motion_bucket_id=200,
                          noise_aug_strength=0.02, decode_chunk_size=decode_chunk, output_type="pt",
                          generator=torch.Generator(dev).manual_seed(seed)).frames
        if dev == "cuda":
            torch.cuda.synchronize()
        return time.perf_counter() - t0, tuple(frames.shape)

    first, shape = run(0)
    times = [run(1 + i)[0] for i in range(iters)]
    res = {"framework": f"diffusers {diffusers.__version__} / torch {torch.__version__}", "dtype": str(dtype),
           "init_s": round(t_init, 2), "first_call_s": round(first, 2), "generate_s_median": round(statistics.median(times), 4),
           "generate_s_all": [round(t, 4) for t in times], "output_shape": list(shape)}
    if dev == "cuda":
        res["peak_bytes"] = int(torch.cuda.max_memory_allocated())
    del pipe, unet, vae, clip
    if dev == "cuda":
        torch.cuda.empty_cache()
    return res


if __name__ == "__main__":
    main()
