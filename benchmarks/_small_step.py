"""The small model's training set-up shared by the benchmarks of its train step
(``latent_cache.py``, ``train_compile.py``): ``dreamitate train-video --config small``'s configs
(whole UNet and image encoder trained, frozen VAE, lr 2e-4, EMA 0.999) and one random loader
batch of stereo clips."""

from __future__ import annotations


def small_step_setup(config: str, width: int, height: int, batch: int, compute_dtype=None, seed: int = 0):
    """``(pcfg, tcfg, loader_batch)``: the pipeline and train configs, and a random batch as the
    clip loader gives it (uint8 frames and conditioning images, views, micro-conditioning,
    clip indices)."""
    import numpy as np

    from dreamitate_jax.video import train as T
    from dreamitate_jax.video.train_cli import model_config

    pcfg = model_config(config, width, height)
    tcfg = T.TrainConfig.paper("push_shape", width=width, height=height, batch_size=batch, trainable="all",
                               train_embedder=True, remat="none", compute_dtype=compute_dtype, lr=2e-4,
                               ema_decay=0.999)
    rng = np.random.default_rng(seed)
    b, w, h = batch, width, height
    loader_batch = {
        "frames": rng.integers(0, 256, (b, 25, h, w, 3), dtype=np.uint8),
        "cond_images": rng.integers(0, 256, (b, 2, h, w, 3), dtype=np.uint8),
        "view": np.array([[0] * 13 + [1] * 12] * b, np.int32),
        "fps_id": np.full(b, 5, np.int32),
        "motion_bucket_id": np.full(b, 200, np.int32),
        "clip_index": np.arange(b, dtype=np.int32),
    }
    return pcfg, tcfg, loader_batch
