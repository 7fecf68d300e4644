"""The latent cache's gain: the train step on cached VAE latents vs the step that encodes the
clips' frames itself, same config, same device, one run.

    python benchmarks/latent_cache.py                                   # the shipped small model, batch 32
    python benchmarks/latent_cache.py --batch 2 --steps 3 --warmup 1    # CPU-sized

The step is ``dreamitate train-video``'s for ``--config small`` (the whole UNet and the image
encoder trained, frozen VAE; ``--compute-dtype bfloat16`` as the GPU runs use). For both
forms it prints the compiled program's FLOPs (XLA's cost analysis) and the median step time
after ``--warmup`` steps, and the time of the cache's encode program on a batch of new clips
(the cost that each clip pays once, the first time it is drawn). One JSON line at the end
(``--json FILE`` appends it).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _flops(compiled) -> float:
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else None
    return float(ca.get("flops", float("nan"))) if ca else float("nan")


def _time_steps(step, state, batch, key, steps, warmup):
    import jax

    times = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        state, m = step(state, batch, key)
        jax.block_until_ready(m)
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    return state, statistics.median(times)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="small", choices=("small", "micro", "tiny"))
    p.add_argument("--width", type=int, default=192)
    p.add_argument("--height", type=int, default=112)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--compute-dtype", default="auto", help="UNet compute dtype (auto: bfloat16 on GPU, fp32 on CPU)")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)

    import jax
    import numpy as np

    from dreamitate_jax.video import pipeline as P
    from dreamitate_jax.video import train as T
    from _small_step import small_step_setup

    dtype = a.compute_dtype
    if dtype == "auto":
        dtype = "bfloat16" if jax.default_backend() == "gpu" else None
    pcfg, tcfg, loader_batch = small_step_setup(a.config, a.width, a.height, a.batch, dtype)
    b, w, h = a.batch, a.width, a.height
    state = T.init_train_state(P.init_pipeline_params(pcfg, jax.random.PRNGKey(0)), tcfg, jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(2)
    step = T.make_train_step(pcfg, tcfg)
    frames_batch = {k: loader_batch[k] for k in ("frames", "cond_images", "view", "fps_id", "motion_bucket_id")}

    cache = T.LatentCache(pcfg, tcfg)
    t0 = time.perf_counter()
    cache.latents(state.frozen["vae"], loader_batch)  # compile + first encode
    t_enc_first = time.perf_counter() - t0
    enc_times = []
    for i in range(3):  # new clips each time (misses): what a clip costs once
        nb = dict(loader_batch, clip_index=np.arange(b, dtype=np.int32) + (i + 1) * b)
        t0 = time.perf_counter()
        cache.latents(state.frozen["vae"], nb)
        enc_times.append(time.perf_counter() - t0)
    cached_batch = cache.batch(state.frozen["vae"], loader_batch)  # all hits

    res = {"bench": "latent_cache", "device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
           "config": a.config, "size": f"{w}x{h}", "batch": b, "compute_dtype": dtype or "float32"}
    for name, batch in (("frames", frames_batch), ("cached", cached_batch)):
        t0 = time.perf_counter()
        compiled = step.lower(state, batch, key).compile()
        res[f"{name}_compile_s"] = round(time.perf_counter() - t0, 2)
        res[f"{name}_gflop"] = round(_flops(compiled) / 1e9, 3)
        state, med = _time_steps(step, state, batch, key, a.steps, a.warmup)
        res[f"{name}_step_ms"] = round(1e3 * med, 2)
        print(f"{name:7s} step: {res[f'{name}_gflop']:.1f} GFLOP, {res[f'{name}_step_ms']:.1f} ms "
              f"(median of {a.steps}), compile {res[f'{name}_compile_s']:.1f} s", flush=True)
    res["encode_first_s"] = round(t_enc_first, 2)
    res["encode_batch_ms"] = round(1e3 * statistics.median(enc_times), 2)
    res["flop_ratio"] = round(res["cached_gflop"] / res["frames_gflop"], 4)
    res["speedup"] = round(res["frames_step_ms"] / res["cached_step_ms"], 3)
    print(f"cache encode of {b} new clips: {res['encode_batch_ms']:.1f} ms (compile + first: {t_enc_first:.1f} s); "
          f"cached / frames FLOPs {res['flop_ratio']:.3f}, step speed-up x{res['speedup']:.3f}", flush=True)
    print(json.dumps(res), flush=True)
    if a.json:
        with open(a.json, "a") as f:
            f.write(json.dumps(res) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
