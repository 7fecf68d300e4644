"""Train the small push-shape video model that the demo and the evaluations use.

Two stages, each resumable, in one run folder:

1. **VAE** (``OUT/vae``, a model pack holding only the VAE): the small KL-f8 VAE with SVD's
   temporal decoder, trained from scratch on the packed training clips
   (:mod:`dreamitate_jax.video.train_vae`), then frozen; its latent scale is fitted so the
   UNet sees unit-variance latents. Checkpointed in ``OUT/vae_ckpt`` (every
   ``--vae-checkpoint-every`` steps / ``--vae-checkpoint-seconds``, at its budget and on
   SIGINT) and resumed exactly from there; the folder is small (params + Adam state, ~13 MB
   for the small config) and device-independent, so a VAE begun on one machine continues on
   another. Skipped when ``OUT/vae`` exists, except under ``--stage vae``, which continues
   the checkpoint to ``--vae-steps`` and rewrites the pack.
2. **UNet + image encoder** through ``dreamitate train-video --config small`` (the same code
   path as the paper-size fine-tuning: orbax checkpoints in ``OUT/unet``, exact resume when
   rerun with the same ``--out``), with the VAE of stage 1 frozen; at the end the weights
   (EMA) are exported as a bf16 model pack (``--export``, default ``OUT/pack``).

Across machines (the GPU lent here keeps nothing between calls, and only 64 MiB travel back)
the optimizer state does not come along: ``--init-pack PACK`` continues from an exported pack's
weights with a fresh optimizer.

Data: ``dreamitate collect --task push_shape --split train --episodes N --out DATA --size
384x224 --fps 6 --steps 3`` (each recorded step of 2.0 s is one clip the model sees).

Example, one 10-minute GPU job (no checkpoint is shipped yet; see experiments/RESULTS.md)::

    python experiments/train_small_push.py --data data/push_ov --out runs/push_small \\
        --total-seconds 530 --vae-seconds 110 --export assets/checkpoints/push_shape_small

Over several GPU calls (what travels is limited to 64 MiB): the VAE in one call (``--stage vae
--vae-seconds 480``, on the 192x112 copy of the data from ``experiments/resize_episodes.py``),
then the UNet with ``--vae-pack`` and, from the second call on, ``--init-pack``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="push-shape training episodes")
    p.add_argument("--out", required=True, help="run folder (resumed if present)")
    p.add_argument("--width", type=int, default=192)
    p.add_argument("--height", type=int, default=112)
    p.add_argument("--vae-steps", type=int, default=4000)
    p.add_argument("--vae-seconds", type=float, default=None, help="wall-clock budget of the VAE stage")
    p.add_argument("--vae-batch", type=int, default=8)
    # from scratch in a few thousand steps: lr 1e-3, Adam (0.9, 0.99), 20-step warm-up (session 8's 2e-4 / (0.5, 0.9),
    # LDM's fine-tuning setting, reached 13.9 dB in 441 GPU steps; experiments/RESULTS.md)
    p.add_argument("--vae-lr", type=float, default=1e-3)
    p.add_argument("--vae-b1", type=float, default=0.9, help="Adam b1 of the VAE stage")
    p.add_argument("--vae-b2", type=float, default=0.99, help="Adam b2 of the VAE stage")
    p.add_argument("--vae-warmup", type=int, default=20, help="VAE learning-rate warm-up steps")
    # 125 CPU steps from one checkpoint: held-out tool-mask IoU 0.165 with W = 20, 0.001 without
    # (whole-frame PSNR 23.2 vs 22.8 dB; experiments/RESULTS.md)
    p.add_argument("--vae-fg-weight", type=float, default=20.0,
                   help="VAE reconstruction weight 1 + W * chroma per pixel (0: plain L1)")
    p.add_argument("--vae-checkpoint-every", type=int, default=500, help="VAE checkpoint every N steps")
    p.add_argument("--vae-checkpoint-seconds", type=float, default=300.0, help="... and every N seconds")
    p.add_argument("--steps", type=int, default=20000, help="UNet steps in total")
    p.add_argument("--unet-seconds", type=float, default=None, help="wall-clock budget of this run's UNet stage")
    p.add_argument("--total-seconds", type=float, default=None,
                   help="wall-clock budget of this whole run, start-up and compiles included; the UNet stage stops "
                        "--export-margin seconds before it so that the checkpoint and the export are written in time")
    p.add_argument("--export-margin", type=float, default=45.0)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=2e-4)
    p.add_argument("--ema-decay", type=float, default=0.999)
    p.add_argument("--schedule", choices=("constant", "cosine"), default="constant",
                   help="UNet learning rate after the warm-up: constant, or cosine to 0 at --steps (set --steps to the steps the budget allows)")
    p.add_argument("--warmup-steps", type=int, default=200, help="UNet learning-rate warm-up steps")
    p.add_argument("--compute-dtype", default=None,
                   help="UNet compute dtype of the UNet stage, e.g. bfloat16 (params and Adam stay fp32; default fp32)")
    p.add_argument("--init-pack", default=None, help="start the UNet stage from this pack's weights")
    p.add_argument("--p-mean", type=float, default=None,
                   help="UNet training noise levels, ln sigma ~ N(p_mean, p_std^2) (train-video's; default 1.0)")
    p.add_argument("--p-std", type=float, default=None, help="see --p-mean (default 1.6)")
    p.add_argument("--vae-pack", default=None, help="a trained VAE pack to freeze (skips the VAE stage; e.g. one "
                                                   "brought back from an earlier GPU call)")
    p.add_argument("--vae-init", default=None,
                   help="start the VAE stage from this pack's VAE weights, with a fresh optimiser (e.g. a VAE "
                        "trained in an earlier session whose checkpoint is gone); a checkpoint in OUT/vae_ckpt "
                        "takes precedence")
    p.add_argument("--export", default=None, help="model pack to write at the end (default OUT/pack)")
    p.add_argument("--export-every", type=int, default=0,
                   help="also write that pack every N UNet steps, for a machine that may be taken back mid-run")
    p.add_argument("--workers", type=int, default=max(os.cpu_count() or 2, 2))
    p.add_argument("--cache-dir", default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--config", choices=("small", "micro", "tiny"), default="small",
                   help="small (GPU; the shipped model), micro (trainable on a CPU) or tiny (tests)")
    p.add_argument("--vae-frames", type=int, default=None, help="train the VAE on N-frame windows of each clip")
    p.add_argument("--log-every", type=int, default=100)
    p.add_argument("--stage", choices=("all", "vae", "unet"), default="all", help="run only this stage")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    t_run = time.time()
    deadline = None if a.total_seconds is None else t_run + a.total_seconds - a.export_margin

    import jax

    from dreamitate_jax.camera import atomic_write_text
    from dreamitate_jax.data import episode as ep
    from dreamitate_jax.data.clips import task_spec
    from dreamitate_jax.data.loader import ClipLoader
    from dreamitate_jax.video import modelpack as MP
    from dreamitate_jax.video import train_cli
    from dreamitate_jax.video import train_vae as TV
    from dreamitate_jax.video.checkpoint import Checkpointer

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    spec = task_spec("push_shape")
    if a.stage == "unet":
        # train-video lists and checks the episodes itself; checking them here as well cost
        # ~40 s for 5,400 episodes on a 2-core CPU (session 41)
        n = len(ep.list_episodes(a.data, validate=False).complete)
        print(f"{n} episode folders in {a.data} (train-video checks them); device {jax.devices()[0].device_kind}",
              flush=True)
    else:
        episodes, _ = train_cli._select_episodes(a.data, "train")
        print(f"{len(episodes)} training episodes in {a.data}; device {jax.devices()[0].device_kind}", flush=True)
    cache = a.cache_dir or str(out / "clip_cache")

    vae_dir = out / "vae" if a.vae_pack is None else Path(a.vae_pack)
    vae_ckpt_dir = out / "vae_ckpt"
    if a.vae_pack is not None and not MP.is_pack(vae_dir):
        raise ValueError(f"--vae-pack: {vae_dir} is not a model pack")
    if a.stage == "unet" and not MP.is_pack(vae_dir):
        raise ValueError(f"--stage unet: no trained VAE at {vae_dir} (run --stage vae first)")
    # the VAE stage runs when there is no VAE pack yet, and under --stage vae also to continue a
    # checkpointed VAE (the pack is then rewritten; a UNet trained on the old one is not redone)
    run_vae = a.vae_pack is None and a.stage != "unet" and (
        not MP.is_pack(vae_dir) or (a.stage == "vae" and vae_ckpt_dir.is_dir()))
    if run_vae:
        t0 = time.time()
        pcfg = train_cli.model_config(a.config, a.width, a.height)
        vae_seconds = a.vae_seconds
        if deadline is not None and a.stage != "vae":
            # without --vae-seconds the UNet stage keeps 2/3 of what is left; with it, the VAE
            # gets what was asked as long as the UNet stage keeps at least 2 minutes
            left = deadline - time.time()
            vae_seconds = left / 3 if vae_seconds is None else min(vae_seconds, left - 120.0)
            if vae_seconds <= 0:
                raise ValueError(f"--total-seconds: {left:.0f} s left before the export margin, too little "
                                 "for a VAE stage and 2 minutes of UNet training")
        elif deadline is not None:
            vae_seconds = deadline - time.time() if vae_seconds is None else min(vae_seconds, deadline - time.time())
        vcfg = TV.VAETrainConfig(lr=a.vae_lr, steps=a.vae_steps, decode_chunk=pcfg.decode_chunk,
                                 max_frames=a.vae_frames, b1=a.vae_b1, b2=a.vae_b2, warmup_steps=a.vae_warmup,
                                 fg_weight=a.vae_fg_weight)
        ckpt = Checkpointer(vae_ckpt_dir, every=a.vae_checkpoint_every, keep=2, async_save=False)
        latest = ckpt.latest_step()
        start = latest or 0
        # --vae-init: the pack's weights seed this run. The steps behind them (the pack's own total,
        # so that seeding can chain across sessions) are recorded in OUT/vae_init.json, which a
        # resumed run reads; a checkpoint, when there is one, wins; a run from scratch drops it
        init_params, init_rec = None, out / "vae_init.json"
        if latest is None and a.vae_init is not None:
            icfg, iparams, iinfo = MP.load_pack(a.vae_init)
            if "vae" not in iparams:
                raise ValueError(f"--vae-init: {a.vae_init} holds no VAE")
            same = lambda c: dataclasses.replace(c, scaling_factor=1.0)
            if same(icfg.vae) != same(pcfg.vae):
                raise ValueError(f"--vae-init: {a.vae_init}'s VAE is not the --config {a.config} VAE")
            init_params = iparams["vae"]
            behind = int(iinfo.get("vae_total_steps", iinfo.get("vae_steps", 0)))
            atomic_write_text(init_rec, json.dumps(dict(pack=str(a.vae_init), steps=behind)))
            print(f"VAE: starting from {a.vae_init} ({behind} steps)", flush=True)
        elif latest is None:
            init_rec.unlink(missing_ok=True)
        elif a.vae_init is not None:
            print(f"VAE: --vae-init ignored, continuing the checkpoint in {vae_ckpt_dir}", flush=True)
        init_steps = json.loads(init_rec.read_text())["steps"] if init_rec.is_file() else 0
        loader = ClipLoader(episodes, width=a.width, height=a.height, batch_size=a.vae_batch, seed=a.seed + 17,
                            spec=spec, start_step=start, max_steps=max(a.vae_steps, start), workers=a.workers,
                            prefetch=4, cache_dir=cache)
        try:
            # the latent scale is fitted on the batches of steps 0-3, wherever this run resumed
            scale_batches = (loader.make_batch(k).arrays["frames"] for k in range(4))
            vparams, vae_cfg, hist = TV.train_vae(loader, pcfg.vae, vcfg, jax.random.PRNGKey(a.seed + 17),
                                                  max_seconds=vae_seconds, log_every=min(a.log_every, 50),
                                                  checkpointer=ckpt, checkpoint_seconds=a.vae_checkpoint_seconds,
                                                  scale_batches=scale_batches, params=init_params)
        finally:
            loader.close()
            ckpt.close()
        pcfg = pcfg.__class__(pcfg.unet, vae_cfg, pcfg.embedder, pcfg.num_frames, pcfg.split, pcfg.decode_chunk,
                              pcfg.sigma_min, pcfg.sigma_max, pcfg.rho)
        last = hist[-1] if hist else {}
        MP.save_pack(vae_dir, pcfg, {"vae": vparams}, dtype="float32",
                     info=dict(task="push_shape", width=a.width, height=a.height, vae_steps=last.get("step", start),
                               vae_init_steps=init_steps, vae_total_steps=init_steps + last.get("step", start),
                               vae_psnr=last.get("psnr"), vae_l1=last.get("l1"), scaling_factor=vae_cfg.scaling_factor))
        psnr = last.get("psnr")
        psnr_s = f"PSNR {psnr:.2f} dB" if psnr is not None and psnr == psnr else "no step run, no PSNR"
        print(f"VAE: steps {start}-{last.get('step', start)} in {time.time() - t0:.0f} s "
              f"({last.get('stopped', 'steps')}), {psnr_s}, "
              f"latent scale {vae_cfg.scaling_factor:.4f} -> {vae_dir} (checkpoint {vae_ckpt_dir})", flush=True)
        if last.get("stopped") == "sigint":
            print("VAE: interrupted; rerun with the same --out to continue", flush=True)
            return 130
    else:
        print(f"VAE: using {vae_dir}", flush=True)

    if a.stage == "vae":
        return 0
    export = a.export or str(out / "pack")
    argv_t = ["--task", "push_shape", "--config", a.config, "--data", a.data, "--out", str(out / "unet"),
              "--vae", str(vae_dir), "--steps", str(a.steps), "--batch-size", str(a.batch_size), "--lr", str(a.lr),
              "--warmup-steps", str(a.warmup_steps), "--schedule", a.schedule, "--ema-decay", str(a.ema_decay), "--width", str(a.width),
              "--height", str(a.height), "--seed", str(a.seed), "--workers", str(a.workers), "--prefetch", "6",
              "--cache-dir", cache, "--log-every", str(a.log_every), "--checkpoint-every", "1000", "--keep", "1",
              "--sample-every", "0", "--export", export, "--sync-checkpoints"]
    if a.unet_seconds is not None:
        argv_t += ["--max-seconds", str(a.unet_seconds)]
    if deadline is not None:
        argv_t += ["--deadline", f"{deadline:.1f}"]
    if a.init_pack is not None:
        argv_t += ["--init-pack", a.init_pack]
    if a.compute_dtype is not None:
        argv_t += ["--compute-dtype", a.compute_dtype]
    for flag, v in (("--p-mean", a.p_mean), ("--p-std", a.p_std)):
        if v is not None:
            argv_t += [flag, str(v)]
    if a.export_every > 0:
        argv_t += ["--export-every", str(a.export_every)]
    if a.no_progress:
        argv_t.append("--no-progress")
    rc = train_cli.main(argv_t)
    info = json.loads((Path(export) / "pipeline.json").read_text())["info"] if MP.is_pack(export) else {}
    print(json.dumps({"export": export, "info": info}), flush=True)
    return rc


if __name__ == "__main__":
    sys.exit(main())
