"""Fine-tune (or train from scratch) the stereo video model on demonstration episodes.

``dreamitate train-video`` calls :func:`main`. One run lives in ``--out``::

    out/config.json           both configs (pipeline + training), written at start
    out/checkpoints/<step>/   orbax checkpoints (TrainState + loader step + configs), keep-last-k
    out/tb/events.out.tfevents.*   TensorBoard scalars: loss, grad_norm, lr, clips_per_s
    out/samples/step_<s>.mp4 / .png   generated stereo videos (mp4) and PNG strips

Starting again with the same ``--out`` resumes from the latest committed checkpoint
(the state, the PRNG stream and the data order continue exactly). Presets: the paper's
Appendix A per task (768x448, lr 1e-5, batch 4, 16384 / 17408 steps, fps 5-6, motion bucket
200) for ``--config svd``; ``small`` (192x112, trained from scratch with its small image
encoder) and ``tiny`` (tests) configs share the code path.

The frozen VAE encodes every clip's frames once, before the first step; their latents are
kept in host memory (``--latent-cache-gb``, :class:`..train.LatentCache`) and the steps skip
the encoder. When they all fit, the batches carry no frames at all: the loader packs each clip
once and keeps only its conditioning images, so no step decodes a video. This is exact: the
clips are not augmented, and a resumed run encodes them again to the same values. While
they are encoded, the train step compiles on a thread beside them into the persistent
compilation cache (when one is on), so the first step reads it instead of compiling after the
fill (``--no-compile-ahead``: one after the other).

Examples::

    dreamitate train-video --task push_shape --config svd --init SVD_XT_DIR \\
        --data data/push_shape --out runs/push_svd --trainable attention
    dreamitate train-video --task push_shape --config small --data data/push_shape \\
        --out runs/push_small --steps 20000 --batch-size 8 --lr 1e-4
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from pathlib import Path

CONFIGS = ("tiny", "micro", "small", "svd")
DEFAULT_SIZE = {"tiny": (8, 8), "micro": (192, 112), "small": (192, 112), "svd": (768, 448)}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dreamitate train-video", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, help="rotation | scooping | sweeping | push_shape (paper presets)")
    p.add_argument("--config", choices=CONFIGS, default="svd", help="model size (default svd)")
    p.add_argument("--init", default=None, help="diffusers SVD folder (unet/, vae/, image_encoder/) to fine-tune")
    p.add_argument("--init-pack", default=None,
                   help="model pack (dreamitate_jax.video.modelpack) whose params start a new run (warm start; fresh optimizer)")
    p.add_argument("--vae", default=None,
                   help="model pack whose (trained) VAE replaces the config's and stays frozen (small configs)")
    p.add_argument("--max-seconds", type=float, default=None,
                   help="stop after this many seconds of training (a checkpoint is written; rerun to resume)")
    p.add_argument("--deadline", type=float, default=None,
                   help="stop once the clock passes this Unix time, start-up included (batch-queue jobs; "
                        "a checkpoint is written as for --max-seconds)")
    p.add_argument("--export", default=None,
                   help="write the final weights (EMA if enabled) as a model pack here (bf16 params)")
    p.add_argument("--export-every", type=int, default=0,
                   help="also write the --export pack every N steps (atomically replaced), so that a run cut off "
                        "with its machine leaves recent weights to fetch (0: only at the end)")
    p.add_argument("--random-init", action="store_true", help="allow --config svd without --init (benchmarks)")
    p.add_argument("--data", required=True, help="folder of episodes (dreamitate episode format)")
    p.add_argument("--split", default="train", help="use episodes whose meta extra.split is this (or unset); 'all' for every episode")
    p.add_argument("--out", required=True, help="run folder (created; resumed if it has checkpoints)")
    p.add_argument("--steps", type=int, default=None, help="total training steps (default: the task's paper preset)")
    p.add_argument("--trainable", choices=("attention", "transformer", "temporal", "all"), default=None,
                   help="trained UNet subset (default: attention for svd, all for small/tiny)")
    p.add_argument("--train-embedder", choices=("auto", "yes", "no"), default="auto",
                   help="train the image embedder (auto: yes for small/tiny, no for svd's CLIP)")
    p.add_argument("--batch-size", type=int, default=None, help="global batch (paper: 4)")
    p.add_argument("--lr", type=float, default=None, help="learning rate (paper: 1e-5)")
    p.add_argument("--warmup-steps", type=int, default=0)
    p.add_argument("--schedule", choices=("constant", "cosine"), default="constant")
    p.add_argument("--optimizer", choices=("adam", "adamw"), default="adam")
    p.add_argument("--weight-decay", type=float, default=0.0)
    p.add_argument("--grad-clip", type=float, default=1.0, help="global-norm clip; <= 0 disables")
    p.add_argument("--ema-decay", type=float, default=None)
    p.add_argument("--p-mean", type=float, default=None,
                   help="training noise levels ln sigma ~ N(p_mean, p_std^2) (default: the paper's SVD setting, 1.0)")
    p.add_argument("--p-std", type=float, default=None, help="see --p-mean (default 1.6)")
    p.add_argument("--remat", default=None, help="none | blocks | a jax.checkpoint_policies name (default: blocks for svd)")
    p.add_argument("--compute-dtype", default=None, help="UNet compute dtype, e.g. bfloat16 (default: bfloat16 on GPU for svd)")
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--checkpoint-every", type=int, default=500)
    p.add_argument("--keep", type=int, default=3, help="checkpoints kept")
    p.add_argument("--sample-every", type=int, default=2000, help="write sample videos every K steps (0: never)")
    p.add_argument("--sample-steps", type=int, default=30, help="Euler steps of the sample videos")
    p.add_argument("--num-samples", type=int, default=2, help="clips of the first batch used as sample scenes")
    p.add_argument("--fsdp", type=int, default=1, help="shard params / optimizer state over this many devices")
    p.add_argument("--devices", type=int, default=None,
                   help="use the first N devices (default: all; scaling measurements)")
    p.add_argument("--workers", type=int, default=2, help="clip-decoding threads")
    p.add_argument("--prefetch", type=int, default=2)
    p.add_argument("--cache-dir", default=None, help="cache packed clips as .npz here")
    p.add_argument("--latent-cache-gb", type=float, default=8.0,
                   help="keep the frozen VAE's latents of each clip after its first encode, up to this many GB "
                        "of host memory, so later steps skip the VAE encoder (0: off; one process only)")
    p.add_argument("--compilation-cache", default=None, help="JAX persistent compilation cache folder")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    p.add_argument("--no-compile-ahead", action="store_true",
                   help="do not compile the train step beside the latent cache's fill (it needs the persistent "
                        "compilation cache, which carries the program over to the first step)")
    p.add_argument("--sync-checkpoints", action="store_true", help="write checkpoints synchronously")
    p.add_argument("--debug-step-sleep", type=float, default=0.0, help=argparse.SUPPRESS)
    return p


# ----------------------------------------------------------------------------- model configs


def model_config(name: str, width: int, height: int):
    """PipelineConfig of ``tiny`` / ``small`` / ``svd`` (svd: SVD-XT, 25 frames, CLIP ViT-H/14)."""
    from dreamitate_jax.video import embedder as E, pipeline as P, vae as V
    from dreamitate_jax.video.unet import DOWN_CROSS, UP_CROSS, UNetConfig

    if name == "svd":
        return P.PipelineConfig.svd_xt()
    if name == "small":
        # SVD's structure at 1/10 the width: 15.5 M UNet params, so the shipped bf16 model pack
        # (UNet + VAE + encoder) stays under 40 MB; 192x112 frames -> 24x14 latents
        return P.PipelineConfig(
            UNetConfig.small(num_frames=25, block_out_channels=(64, 128, 128, 128), num_attention_heads=(2, 4, 4, 4),
                             cross_attention_dim=128, norm_num_groups=16),
            V.VAEConfig.small(),
            E.SmallImageEncoderConfig(channels=(32, 64, 128), context_dim=128, grid=2, image_size=64),
        )
    if name == "micro":
        # trainable on a 2-core CPU in tens of minutes (when no GPU is lent): 3 levels, 2 M UNet params
        return P.PipelineConfig(
            UNetConfig.small(num_frames=25, down_block_types=(DOWN_CROSS, DOWN_CROSS, "DownBlockSpatioTemporal"),
                             up_block_types=("UpBlockSpatioTemporal", UP_CROSS, UP_CROSS),
                             block_out_channels=(32, 64, 64), layers_per_block=(1, 1, 1),
                             transformer_layers_per_block=(1, 1, 1), num_attention_heads=(1, 2, 2),
                             cross_attention_dim=64, norm_num_groups=16, addition_time_embed_dim=32,
                             projection_class_embeddings_input_dim=96),
            V.VAEConfig(block_out_channels=(16, 16, 32, 32), layers_per_block=1, latent_channels=4, norm_num_groups=16),
            E.SmallImageEncoderConfig(channels=(16, 32), context_dim=64, grid=2, image_size=32, groups=8),
        )
    if name == "tiny":
        ucfg = UNetConfig.tiny(
            down_block_types=(DOWN_CROSS,), up_block_types=(UP_CROSS,), block_out_channels=(32,),
            layers_per_block=(1,), transformer_layers_per_block=(1,), num_attention_heads=(2,),
            cross_attention_dim=8, num_frames=25,
        )
        vcfg = V.VAEConfig(block_out_channels=(8,), layers_per_block=1, latent_channels=4, norm_num_groups=8)
        ecfg = E.SmallImageEncoderConfig(channels=(8,), context_dim=8, image_size=8, groups=8)
        # one VAE block: no downsampling, so the VAE's mid-block attention spans every pixel of a
        # frame (at 192x112 XLA asked for 278 GB and failed deep in the first VAE step)
        n = (width // vcfg.downsample_factor) * (height // vcfg.downsample_factor)
        if n > 64 * 64:
            raise ValueError(f"--config tiny is a test config for frames of at most 4096 pixels (64x64): its VAE does not "
                             f"downsample, so at {width}x{height} its attention spans {n} latent pixels "
                             f"({n * n * 4 / 1e9:.1f} GB per frame in fp32); use --config micro or small")
        return P.PipelineConfig(ucfg, vcfg, ecfg)
    raise ValueError(f"--config: unknown {name!r}, expected one of {CONFIGS}")


# ----------------------------------------------------------------------------- helpers


def _select_episodes(root: str, split: str):
    """The complete episodes under ``root`` of ``split`` ("all": every one), as the listing's
    validated :class:`~dreamitate_jax.data.episode.EpisodeInfo` s (ClipLoader takes them
    without opening them again), and the listing."""
    from dreamitate_jax.data import episode as ep

    if not os.path.isdir(root):
        raise ValueError(f"--data: {root} is not a folder")
    listing = ep.list_episodes(root)
    eps = []
    for info in listing.infos:  # validated by the listing: no episode is opened twice
        s = None if info.meta is None else info.meta.extra.get("split")
        if split == "all" or s is None or s == split:
            eps.append(info)
    if not eps:
        raise ValueError(
            f"--data: no complete episodes with split {split!r} in {root} "
            f"({len(listing.complete)} complete, {len(listing.incomplete)} incomplete)"
        )
    return eps, listing


def _has_target_overlay(episodes) -> bool:
    """Whether the training videos carry push-shape's goal overlay (``meta.extra.target_overlay``,
    written by ``dreamitate collect``): a model trained on them expects it in its input."""
    from dreamitate_jax.data import episode as ep

    metas = [(p if isinstance(p, ep.EpisodeInfo) else ep.open_episode(p)).meta for p in episodes[:8]]
    return bool(metas) and all(m is not None and m.extra.get("target_overlay") is not None for m in metas)


def _strip(cond_images, video, split: int):
    """PNG strip (uint8): row 1 = view-1 conditioning image + frames [0, split), row 2 = view 2's."""
    import numpy as np

    t, h, w, _ = video.shape
    n = max(split, t - split)
    rows = []
    for v, frames in ((0, video[:split]), (1, video[split:])):
        row = np.zeros((h, (n + 1) * w + 4, 3), np.uint8)
        row[:, :w] = cond_images[v]
        for i, f in enumerate(frames):
            row[:, w + 4 + i * w: w + 4 + (i + 1) * w] = f
        rows.append(row)
    return np.concatenate([rows[0], np.zeros((4, rows[0].shape[1], 3), np.uint8), rows[1]], axis=0)


def _write_png(path: Path, img) -> None:
    import cv2

    tmp = path.with_name("." + path.name + ".tmp.png")
    if not cv2.imwrite(str(tmp), img[..., ::-1]):
        raise ValueError(f"{path}: cannot write PNG")
    os.replace(tmp, path)


def write_samples(out_dir: Path, step: int, params, pcfg, cond_images, fps: float, key, num_steps: int,
                  fps_id: int, motion_bucket_id: int) -> list[Path]:
    """Generate one stereo video per conditioning pair (N, 2, H, W, 3) and write mp4 + PNG strip."""
    import jax
    import numpy as np

    from dreamitate_jax.data.video_io import write_video
    from dreamitate_jax.video import pipeline as P

    out_dir.mkdir(parents=True, exist_ok=True)
    videos = P.generate_jit(params, pcfg, cond_images[:, 0], cond_images[:, 1], key, num_steps=num_steps,
                            fps_id=fps_id, motion_bucket_id=motion_bucket_id)
    videos = np.asarray(jax.device_get(videos))  # (N, T, H, W, 3) uint8
    paths = []
    for i, vid in enumerate(videos):
        mp4 = out_dir / f"step_{step:07d}_{i}.mp4"
        write_video(mp4, vid, fps)
        png = out_dir / f"step_{step:07d}_{i}.png"
        _write_png(png, _strip(np.asarray(cond_images[i]), vid, pcfg.split))
        paths += [mp4, png]
    return paths


# ----------------------------------------------------------------------------- main


def _check_finite(metrics: dict, step: int, ckpt) -> None:
    """Stop before a non-finite loss or gradient norm reaches a checkpoint or the export."""
    import numpy as np

    bad = [k for k in ("loss", "grad_norm") if k in metrics and not np.isfinite(metrics[k])]
    if bad:
        last = ckpt.latest_step()
        raise FloatingPointError(
            f"train-video: {', '.join(f'{k}={metrics[k]}' for k in bad)} at step {step}; nothing saved from this "
            f"state. The last checkpoint is {'step ' + str(last) if last is not None else 'none'} (rerun with the "
            "same --out to resume from it, e.g. with a lower --lr)")


def _compile_ahead(step_fn, state, batch, key):
    """Compile ``step_fn`` for these arguments on a thread of its own (started; ``join()`` it):
    nothing runs and nothing is donated, the program only goes to the persistent compilation
    cache, from which the first real step loads it. XLA compiles without the GIL, so the
    caller's work (the latent cache's fill: decoding on threads, encoding on the device) goes on
    meanwhile. ``.result`` says how long it took, or what failed (the first step then compiles
    as usual)."""
    import threading

    def run():
        t0 = time.time()
        try:
            step_fn.lower(state, batch, key).compile()
            th.result = f"{time.time() - t0:.1f} s"
        except Exception as e:  # noqa: BLE001 -- a failed ahead compile costs only its time
            th.result = f"failed after {time.time() - t0:.1f} s ({type(e).__name__}: {e}); the first step compiles it"

    th = threading.Thread(target=run, name="compile-ahead", daemon=True)
    th.result = "not finished"
    th.start()
    return th


def edm_config_from_args(args):
    """``--p-mean`` / ``--p-std`` -> the training's :class:`~dreamitate_jax.video.edm.EDMConfig`
    (the other fields at their defaults), or None when neither is given."""
    if args.p_mean is None and args.p_std is None:
        return None
    from dreamitate_jax.video import edm as E

    base = E.EDMConfig()
    p_mean = base.p_mean if args.p_mean is None else float(args.p_mean)
    p_std = base.p_std if args.p_std is None else float(args.p_std)
    if not (math.isfinite(p_mean) and math.isfinite(p_std) and p_std > 0):
        raise ValueError(f"--p-mean / --p-std: need finite values and p_std > 0, got {p_mean}, {p_std}")
    return dataclasses.replace(base, p_mean=p_mean, p_std=p_std)


def main(argv=None) -> int:
    t_proc = time.time()
    args = build_parser().parse_args(argv)
    if args.compilation_cache:
        import jax

        jax.config.update("jax_compilation_cache_dir", os.path.abspath(args.compilation_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

    from dreamitate_jax.video import sharding as S

    S.maybe_initialize_distributed()

    import jax
    import numpy as np

    from dreamitate_jax.camera import atomic_write_text
    from dreamitate_jax.data.clips import task_spec
    from dreamitate_jax.data.loader import ClipLoader
    from dreamitate_jax.video import checkpoint as C
    from dreamitate_jax.video import pipeline as P
    from dreamitate_jax.video import train as T

    spec = task_spec(args.task)  # ValueError for an unknown task
    if args.init is not None and args.config != "svd":
        raise ValueError("--init: only --config svd loads diffusers SVD weights")
    if args.config == "svd" and args.init is None and not args.random_init:
        raise ValueError("--init: --config svd fine-tunes SVD weights; pass --init DIR (or --random-init)")
    w0, h0 = DEFAULT_SIZE[args.config]
    width, height = args.width or w0, args.height or h0
    on_gpu = jax.default_backend() == "gpu"
    trainable = args.trainable or ("attention" if args.config == "svd" else "all")
    train_embedder = args.train_embedder == "yes" or (args.train_embedder == "auto" and args.config != "svd")
    remat = args.remat or ("blocks" if args.config == "svd" else "none")
    compute_dtype = args.compute_dtype or ("bfloat16" if (on_gpu and args.config == "svd") else None)
    overrides = dict(
        width=width, height=height, trainable=trainable, train_embedder=train_embedder, remat=remat,
        compute_dtype=compute_dtype, warmup_steps=args.warmup_steps, schedule=args.schedule,
        optimizer=args.optimizer, weight_decay=args.weight_decay,
        grad_clip=args.grad_clip if args.grad_clip > 0 else None, ema_decay=args.ema_decay, seed=args.seed,
        log_every=args.log_every, checkpoint_every=args.checkpoint_every, keep_checkpoints=args.keep,
        sample_every=max(args.sample_every, 1),
    )
    for k in ("steps", "batch_size", "lr"):
        if getattr(args, k) is not None:
            overrides[k] = getattr(args, k)
    edm_cfg = edm_config_from_args(args)
    if edm_cfg is not None:
        overrides["edm"] = edm_cfg
    tcfg = T.TrainConfig.paper(args.task, **overrides)

    # model (+ params unless a checkpoint will replace them)
    out = Path(args.out)
    ckpt_dir = out / "checkpoints"
    params = None
    if args.init is not None:
        if not os.path.isdir(args.init):
            raise ValueError(f"--init: {args.init} is not a folder")
        pcfg, params = P.load_pipeline(args.init)
    else:
        pcfg = model_config(args.config, width, height)
    if args.init_pack is not None and args.init is not None:
        raise ValueError("--init-pack: give either --init or --init-pack")
    vae_params = None
    if args.vae is not None:
        from dreamitate_jax.video import modelpack as MP

        vcfg_p, vp, _ = MP.load_pack(args.vae)
        pcfg = dataclasses.replace(pcfg, vae=vcfg_p.vae)
        vae_params = vp["vae"]
    if args.init_pack is not None:
        from dreamitate_jax.video import modelpack as MP

        pcfg_p, params, _ = MP.load_pack(args.init_pack)
        if vae_params is not None:
            pcfg_p = dataclasses.replace(pcfg_p, vae=pcfg.vae)
            params = dict(params, vae=vae_params)
        if pcfg_p != pcfg:
            raise ValueError(f"--init-pack: {args.init_pack} holds a different model than --config {args.config}")
        params = jax.tree_util.tree_map(np.asarray, params)
    f = pcfg.vae.downsample_factor
    if width % f or height % f:
        raise ValueError(f"--width/--height: {width}x{height} must be divisible by the VAE factor {f}")

    episodes, listing = _select_episodes(args.data, args.split)
    out.mkdir(parents=True, exist_ok=True)
    cfg_json = T.config_json(pcfg, tcfg)
    is_main = jax.process_index() == 0

    devs = jax.devices()
    if args.devices is not None:
        if not 1 <= args.devices <= len(devs):
            raise ValueError(f"--devices: {args.devices} is not in [1, {len(devs)}] (devices present)")
        devs = devs[: args.devices]
    mesh = S.make_mesh(fsdp=args.fsdp, devices=devs)
    if tcfg.batch_size % mesh.devices.size:
        raise ValueError(f"--batch-size: {tcfg.batch_size} does not divide over {mesh.devices.size} devices")
    ckpt = C.Checkpointer(ckpt_dir, every=tcfg.checkpoint_every, keep=tcfg.keep_checkpoints,
                          async_save=not args.sync_checkpoints)
    loader_step = 0
    latest = ckpt.latest_step()
    if latest is not None:
        abstract = T.abstract_train_state(pcfg, tcfg)
        shardings = S.tree_shardings(abstract, mesh)
        target = jax.tree_util.tree_map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
                                        abstract, shardings)
        state, meta = ckpt.restore(target, latest, check_config=cfg_json)
        loader_step = int(meta["loader_step"])
        del params
        print(f"resumed from {ckpt_dir / str(latest)} (step {latest}, loader step {loader_step})", flush=True)
    else:
        if params is None:
            params = P.init_pipeline_params(pcfg, jax.random.PRNGKey(args.seed))
            if vae_params is not None:
                params = dict(params, vae=jax.tree_util.tree_map(np.asarray, vae_params))
        state = T.init_train_state(params, tcfg, jax.random.PRNGKey(args.seed))
        del params
        state = S.shard_tree(state, mesh)
    start = int(jax.device_get(state.step))
    if is_main:
        atomic_write_text(out / "config.json", cfg_json)
        n_tr, n_fr = T.count_leaves(state.params), T.count_leaves(state.frozen)
        print(f"train-video: task={tcfg.task} config={args.config} {width}x{height} batch={tcfg.batch_size} "
              f"lr={tcfg.lr} steps={tcfg.steps} trainable={trainable} ({n_tr:,} trainable / {n_fr:,} frozen params) "
              f"episodes={len(episodes)} devices={mesh.devices.size} (fsdp {args.fsdp})", flush=True)
    if start >= tcfg.steps:
        print(f"nothing to do: step {start} >= --steps {tcfg.steps}", flush=True)
        ckpt.close()
        return 0

    step_fn = T.make_train_step(
        pcfg, tcfg, out_shardings=(S.tree_shardings(state, mesh), S.replicated(mesh)),
    )
    writer = T.EventWriter(out / "tb") if is_main else None
    use_cache = args.latent_cache_gb > 0 and jax.process_count() == 1
    if args.latent_cache_gb > 0 and not use_cache and is_main:
        print("latent cache: off (several processes)", flush=True)
    loader = ClipLoader(
        episodes, width=width, height=height, batch_size=tcfg.batch_size, seed=args.seed, spec=spec,
        start_step=loader_step, max_steps=loader_step + (tcfg.steps - start), prefetch=args.prefetch,
        workers=args.workers, cache_dir=args.cache_dir, frames=not use_cache,
    )
    lcache = None
    if use_cache:
        # every clip's latents now, before the first step: when they all fit, the batches need
        # no frames and no step packs a clip again (the loader keeps the clips' small parts)
        t_fill = time.time()
        lcache = T.LatentCache(pcfg, tcfg, max_bytes=args.latent_cache_gb * 1e9)
        ahead = None
        if not args.no_compile_ahead and getattr(jax.config, "jax_compilation_cache_dir", None):
            mb0 = lcache.placeholder_batch(state.frozen["vae"], loader.make_batch(loader_step).arrays, (height, width))
            ahead = _compile_ahead(step_fn, state, S.shard_batch(mb0, mesh), T.step_key(state))
        if not lcache.fill(state.frozen["vae"], loader):
            loader.use_frames()
        if is_main:
            st = lcache.stats()
            print(f"latent cache: {st['clips']} of {loader.n_clips} clips encoded in {time.time() - t_fill:.1f} s "
                  f"({st['mbytes']:.0f} MB)" + ("; the rest are encoded when drawn" if loader.frames else
                                                "; batches carry no frames"), flush=True)
        if ahead is not None:
            ahead.join()
            if is_main:
                print(f"train step compiled beside the fill: {ahead.result} "
                      f"({time.time() - t_fill:.1f} s after the fill began)", flush=True)
    bar = None
    if is_main and not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=tcfg.steps, initial=start, desc="train-video", dynamic_ncols=True)
    sample_cond = None
    if args.sample_every > 0 and is_main:
        # fixed sample scenes: the conditioning pairs of global batch 0 (the same after a resume)
        sample_cond = np.asarray(loader.make_batch(0).arrays["cond_images"][: max(args.num_samples, 1)])

    # what a pack records besides its step (the same for every export of this run)
    export_info = None if args.export is None else dict(
        task=tcfg.task, width=width, height=height, fps=spec.fps, fps_id=tcfg.fps_id,
        motion_bucket_id=tcfg.motion_bucket_id, num_steps=args.sample_steps, ema=tcfg.ema_decay is not None,
        target_overlay=_has_target_overlay(episodes))

    def _export(path: str, at_step: int):
        """The current weights (EMA if enabled) as a bf16 model pack at ``path`` (atomic)."""
        from dreamitate_jax.video import modelpack as MP

        return MP.save_pack(path, pcfg, T.full_params(state, ema=tcfg.ema_decay is not None),
                            info=dict(export_info, train_steps=int(at_step)))

    step = start
    t_last, clips_since = time.time(), 0
    t_start = time.time()
    stopped_early = False
    try:
        for batch in loader:
            arrays = batch.arrays
            mb = lcache.batch(state.frozen["vae"], arrays) if lcache is not None else S.model_batch(arrays)
            gb = S.shard_batch(mb, mesh)
            state, metrics = step_fn(state, gb, T.step_key(state))
            step += 1
            clips_since += tcfg.batch_size
            if step == start + 1 and is_main:
                jax.block_until_ready(metrics)
                print(f"step {step}: first step (compile included) after {time.time() - t_start:.1f} s, "
                      f"{time.time() - t_proc:.1f} s since start-up", flush=True)
            if bar is not None:
                bar.update(1)
            saving = step % tcfg.checkpoint_every == 0 or step == tcfg.steps
            exporting = (args.export is not None and args.export_every > 0 and step % args.export_every == 0
                         and step < tcfg.steps and is_main)
            if step % tcfg.log_every == 0 or step == tcfg.steps or saving or exporting:
                m = {k: float(v) for k, v in jax.device_get(metrics).items()}
                _check_finite(m, step, ckpt)
            if step % tcfg.log_every == 0 or step == tcfg.steps:
                now = time.time()
                m["clips_per_s"] = clips_since / max(now - t_last, 1e-9)
                t_last, clips_since = now, 0
                if is_main:
                    line = " ".join(f"{k}={v:.4g}" for k, v in m.items())
                    (bar.write if bar is not None else print)(f"step {step} {line}")
                    writer.scalars(step, m)
                    writer.flush()
            if saving:
                ckpt.save(step, state, loader_step=loader.next_step, config=cfg_json)
            if exporting:  # the weights were checked finite above
                _export(args.export, step)
                (bar.write if bar is not None else print)(f"step {step}: exported {args.export}")
            if args.sample_every > 0 and step % args.sample_every == 0 and is_main:
                key = jax.random.fold_in(jax.random.PRNGKey(args.seed + 1), step)
                paths = write_samples(out / "samples", step, T.full_params(state, ema=tcfg.ema_decay is not None),
                                      pcfg, sample_cond, spec.fps, key, args.sample_steps, tcfg.fps_id,
                                      tcfg.motion_bucket_id)
                (bar.write if bar is not None else print)(f"step {step} samples: {paths[0]} ...")
            if args.debug_step_sleep > 0:
                time.sleep(args.debug_step_sleep)
            now = time.time()
            over = ("--max-seconds" if args.max_seconds is not None and now - t_start > args.max_seconds else
                    "--deadline" if args.deadline is not None and now > args.deadline else None)
            if over is not None and step < tcfg.steps:
                if step % tcfg.checkpoint_every:
                    _check_finite({k: float(v) for k, v in jax.device_get(metrics).items()}, step, ckpt)
                    ckpt.save(step, state, loader_step=loader.next_step, config=cfg_json)
                stopped_early = True
                (bar.write if bar is not None else print)(f"step {step}: {over} reached, "
                                                          "stopping (rerun with the same --out to resume)")
                break
    finally:
        loader.close()
        ckpt.close()
        saved = ckpt.all_steps()
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
    if is_main and lcache is not None:
        st = lcache.stats()
        print(f"latent cache: {st['clips']} clips ({st['mbytes']:.0f} MB), {st['hits']} clips read from it, "
              f"{st['misses']} encoded" + (f", {st['overflow']} did not fit" if st["overflow"] else ""), flush=True)
    if is_main:
        print(f"{'stopped' if stopped_early else 'done'}: step {step}, checkpoints {saved} in {out / 'checkpoints'}",
              flush=True)
    if args.export is not None and is_main:
        files = _export(args.export, step)
        print(f"exported model pack {args.export} ({sum(f.stat().st_size for f in files) / 1e6:.1f} MB)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
