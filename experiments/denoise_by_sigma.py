"""Where a video model's denoiser errs, noise level by noise level.

For N push-shape clips (test or training episodes, the loader's exact packing), the clean
latents x0 are noised at each sigma of a grid with fixed noise, denoised once by the model
(``edm.denoise``, the same call the sampler makes), and the relative error
``||D(x0 + sigma n; sigma) - x0||^2 / ||x0||^2`` is reported beside two predictors that need
no UNet:

- ``skip``: ``c_skip * x`` alone (the network's output set to zero); at high sigma this is the
  all-zeros prediction, the floor any trained model must beat;
- ``static``: every frame of a view equals that view's conditioning latent (the scene does
  not move). The dataset's clips differ from it only where the tool and the shape move, so a
  model that has learnt the conditioning should beat it at every sigma, and one that has
  learnt the motion should beat it clearly at the middle sigmas.

Errors are split into the view-1 first frame (a copy of the conditioning frame, discarded at
test time), and the other 24 frames (what the tracker sees). The sampler starts at
sigma_max = 700 while training draws ``ln sigma ~ N(1.0, 1.6)``; the grid spans both.

    python experiments/denoise_by_sigma.py --checkpoint PACK --data data/push_test --n 16 --out out/sigma

Writes ``OUT/denoise_by_sigma.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DEFAULT_SIGMAS = (0.02, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 700.0)


def relative_errors(d, x0) -> dict:
    """``d, x0 (B, T, h, w, C)`` -> relative squared errors: ``first`` (frame 0), ``rest``
    (frames 1..T-1) and ``all``, each summed over the batch before dividing."""
    d = np.asarray(d, np.float64)
    x0 = np.asarray(x0, np.float64)
    if d.shape != x0.shape:
        raise ValueError(f"relative_errors: shapes differ, {d.shape} vs {x0.shape}")

    def rel(a, b):
        den = float(np.sum(b ** 2))
        return float(np.sum((a - b) ** 2) / den) if den > 0 else float("nan")

    return dict(all=rel(d, x0), first=rel(d[:, :1], x0[:, :1]), rest=rel(d[:, 1:], x0[:, 1:]))


def static_prediction(concat, scaling_factor: float):
    """The 'scene does not move' predictor: each frame's (unscaled) conditioning latent,
    scaled like the diffusion latents."""
    return np.asarray(concat, np.float32) * np.float32(scaling_factor)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="model pack")
    p.add_argument("--data", required=True, help="push-shape episodes (test or training)")
    p.add_argument("--n", type=int, default=16)
    p.add_argument("--sigmas", type=float, nargs="+", default=list(DEFAULT_SIGMAS))
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    if a.n < 1 or a.batch < 1:
        raise ValueError("--n and --batch must be >= 1")
    if any(not (s > 0 and np.isfinite(s)) for s in a.sigmas):
        raise ValueError(f"--sigmas must be positive and finite, got {a.sigmas}")

    from dreamitate_jax.jaxcache import enable_compilation_cache

    enable_compilation_cache()
    import jax
    import jax.numpy as jnp

    from dreamitate_jax.camera import atomic_write_text
    from dreamitate_jax.data import episode as ep
    from dreamitate_jax.data.clips import task_spec
    from dreamitate_jax.data.loader import ClipLoader
    from dreamitate_jax.video import edm
    from dreamitate_jax.video import modelpack as MP
    from dreamitate_jax.video import train as TR

    cfg, params, info = MP.load_model(a.checkpoint)
    w, h = int(info["width"]), int(info["height"])
    infos = list(ep.list_episodes(a.data).infos[: a.n])  # validated headers: the loader opens nothing again
    if not infos:
        raise ValueError(f"{a.data}: no complete episodes")
    loader = ClipLoader(infos, width=w, height=h, batch_size=len(infos), seed=0, spec=task_spec("push_shape"),
                        shuffle=False, workers=4, success_only=False)
    arr = loader.make_batch(0).arrays
    loader.close()
    n = len(arr["frames"])
    # the conditioning exactly as at test time: no CFG dropout, latents = posterior mode
    tcfg = TR.TrainConfig(sample_latents=False, edm=dataclasses.replace(edm.EDMConfig(), ucg_rate_context=0.0,
                                                                       ucg_rate_concat=0.0))
    keys = ("frames", "cond_images", "view", "fps_id", "motion_bucket_id")
    # params are arguments, not constants folded into the compiled programs
    enc = jax.jit(lambda p, b, k: TR.encode_batch(p, cfg, tcfg, b, k))
    apply_fn = edm.unet_apply_fn(cfg.unet)
    den = jax.jit(lambda p, x, s, c: edm.denoise(apply_fn, p, x, s, c))
    params = jax.tree_util.tree_map(jnp.asarray, params)

    t0 = time.time()
    x0s, conds = [], []
    for i in range(0, n, a.batch):
        b = {k: jnp.asarray(arr[k][i:i + a.batch]) for k in keys}
        x0, c = enc(params, b, jax.random.fold_in(jax.random.PRNGKey(a.seed), i))
        x0s.append(np.asarray(x0))
        conds.append(c)
    x0_all = np.concatenate(x0s)
    static = static_prediction(np.concatenate([np.asarray(c.concat) for c in conds]), cfg.vae.scaling_factor)

    def per_frame(d):
        return [round(float(v), 5) for v in np.sum((d - x0_all) ** 2, axis=(0, 2, 3, 4)) / np.sum(x0_all ** 2, axis=(0, 2, 3, 4))]

    noise = np.asarray(jax.random.normal(jax.random.PRNGKey(a.seed + 1), x0_all.shape, jnp.float32))  # one draw, every sigma
    rows = []
    for sigma in a.sigmas:
        x = x0_all + np.float32(sigma) * noise
        d = np.concatenate([np.asarray(den(params["unet"], jnp.asarray(x[i:i + a.batch]), jnp.float32(sigma), c))
                            for i, c in zip(range(0, n, a.batch), conds)])
        if not np.isfinite(d).all():
            raise FloatingPointError(f"denoiser output not finite at sigma {sigma}")
        skip = float(edm.c_skip(sigma)) * x
        rows.append(dict(sigma=float(sigma), model=relative_errors(d, x0_all), skip=relative_errors(skip, x0_all),
                         static=relative_errors(static, x0_all),
                         model_per_frame=per_frame(d)))
    res = dict(checkpoint=str(a.checkpoint), data=str(a.data), n=n, train_steps=info.get("train_steps"),
               seconds=round(time.time() - t0, 1), device=jax.devices()[0].device_kind,
               latent_rms=float(np.sqrt(np.mean(x0_all ** 2))), static_per_frame=per_frame(static),
               view=[int(v) for v in np.asarray(arr["view"][0])], rows=rows)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "denoise_by_sigma.json", json.dumps(res, indent=1))
    print(f"{n} clips of {a.data}, latent rms {res['latent_rms']:.3f}; relative squared error of x0 "
          "(frames 1..24 | frame 0)")
    print(f"{'sigma':>7} {'model':>15} {'static':>15} {'skip':>15}")
    for r in rows:
        print(f"{r['sigma']:7.3g} " + " ".join(f"{r[k]['rest']:7.4f}|{r[k]['first']:7.4f}" for k in ("model", "static", "skip")))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
