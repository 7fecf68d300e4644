"""Stereo image pair -> generated stereo video: encode, sample, decode (one jit-able function).

What :func:`generate` computes (SVD image-to-video, diffusers ``StableVideoDiffusionPipeline``
/ sgm ``simple_video_sample``, with Dreamitate's stereo packing):

1. each conditioning image (in [-1, 1]) is embedded for cross-attention from the *clean*
   image (CLIP ``image_embeds`` -> (B, 1, D), or the small encoder's (B, L, D));
2. each image is noise-augmented, ``image + cond_aug * N(0, 1)``, and VAE-encoded; the
   posterior mode, **unscaled**, is the concat latent;
3. per output frame, the concat latent and the tokens of that frame's view:
   frames ``[0, split)`` view 1, ``[split, T)`` view 2 (25 = 13 + 12 by default);
4. ``added_time_ids = (fps_id, motion_bucket_id, cond_aug)`` (diffusers' ``fps`` argument is
   ``fps_id + 1``);
5. Euler EDM sampling from ``N(0, 1) * sqrt(1 + sigma_max^2)`` with Karras sigmas
   (:mod:`.sampler`), guidance 1.0 (no unconditional pass), constant or per-frame linear;
6. the **scaled** diffusion latents are divided by 0.18215 and decoded by the temporal
   decoder ``decode_chunk`` frames at a time; frames -> [0, 1] -> uint8.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any, Union

import jax
import jax.numpy as jnp

from . import edm
from . import embedder as emb_lib
from . import sampler as sampler_lib
from . import vae as vae_lib

__all__ = [
    "PipelineConfig",
    "init_pipeline_params",
    "pipeline_param_shapes",
    "random_pipeline_params",
    "load_pipeline",
    "images_to_unit_range",
    "build_conditioning",
    "encode_video",
    "training_conditioning",
    "generate",
    "generate_jit",
    "frames_to_uint8",
]

EmbedderConfig = Union[emb_lib.CLIPVisionConfig, emb_lib.SmallImageEncoderConfig]


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """The three networks' configs and the stereo packing.

    ``params`` of the pipeline are ``{"unet": ..., "vae": ..., "embedder": ...}``.
    """

    unet: Any  # dreamitate_jax.video.unet.UNetConfig
    vae: vae_lib.VAEConfig
    embedder: EmbedderConfig
    num_frames: int = 25
    split: int = 13
    decode_chunk: int | None = 14
    sigma_min: float = 0.002
    sigma_max: float = 700.0
    rho: float = 7.0

    def __post_init__(self):
        lc = self.vae.latent_channels
        if self.unet.in_channels != 2 * lc or self.unet.out_channels != lc:
            raise ValueError(
                f"PipelineConfig: unet in/out channels ({self.unet.in_channels}, {self.unet.out_channels}) must be "
                f"(2 * vae.latent_channels, vae.latent_channels) = ({2 * lc}, {lc})"
            )
        cd = emb_lib.context_dim(self.embedder)
        if self.unet.cross_attention_dim != cd:
            raise ValueError(
                f"PipelineConfig: unet.cross_attention_dim {self.unet.cross_attention_dim} != embedder token width {cd}"
            )
        if not 0 < self.split < self.num_frames:
            raise ValueError(f"PipelineConfig: split {self.split} must be in (0, num_frames={self.num_frames})")
        if self.unet.num_added_time_ids != 3:
            raise ValueError(f"PipelineConfig: unet expects {self.unet.num_added_time_ids} added_time_ids, SVD uses 3")

    @classmethod
    def svd_xt(cls, **kw) -> "PipelineConfig":
        """SVD-XT (25 frames) with CLIP ViT-H/14, Dreamitate's 13 / 12 split."""
        from .unet import UNetConfig

        return cls(UNetConfig.svd_xt(), vae_lib.VAEConfig.svd(), emb_lib.CLIPVisionConfig.vit_h14(), **kw)


def init_pipeline_params(cfg: PipelineConfig, key) -> dict:
    """Random params of the three networks (small configs / tests)."""
    from . import unet as unet_lib

    ku, kv, ke = jax.random.split(key, 3)
    f = cfg.vae.downsample_factor
    return {
        "unet": unet_lib.init_params(cfg.unet, ku),
        "vae": vae_lib.init_params(cfg.vae, kv, image_hw=(2 * f, 2 * f), frames=1),
        "embedder": emb_lib.init_embedder(cfg.embedder, ke),
    }


def pipeline_param_shapes(cfg: PipelineConfig) -> dict:
    """The three networks' param pytrees as ``jax.ShapeDtypeStruct`` (nothing computed or compiled)."""
    from . import unet as unet_lib

    return {"unet": unet_lib.param_shapes(cfg.unet), **_frozen_shapes(cfg)}


def _frozen_shapes(cfg: PipelineConfig) -> dict:
    f = cfg.vae.downsample_factor
    key = jax.random.PRNGKey(0)
    return {
        "vae": jax.eval_shape(lambda k: vae_lib.init_params(cfg.vae, k, image_hw=(2 * f, 2 * f), frames=1), key),
        "embedder": jax.eval_shape(lambda k: emb_lib.init_embedder(cfg.embedder, k), key),
    }


def _fill_random(shapes, key):
    """Params of these shapes in one jitted program, the scheme of :func:`.unet.init_params`
    (one normal draw, sliced): ``kernel`` ~ N(0, 1/fan_in), ``scale`` 1, ``mix_factor`` 0.5,
    ``bias`` 0; any other float leaf (embeddings, CLIP's class token) ~ N(0, 0.02^2); integer
    leaves 0. Every drawn leaf is cast from the one float32 draw."""
    flat, treedef = jax.tree_util.tree_flatten_with_path(shapes)
    names = [jax.tree_util.keystr(p) for p, _ in flat]
    leaves = [x for _, x in flat]
    consts = {"['scale']": 1.0, "['mix_factor']": 0.5, "['bias']": 0.0}

    def std(name, x):  # None: a constant leaf
        if not jnp.issubdtype(x.dtype, jnp.floating) or any(name.endswith(k) for k in consts):
            return None
        return 1.0 / math.sqrt(max(math.prod(x.shape[:-1]), 1)) if name.endswith("['kernel']") else 0.02

    stds = [std(n, x) for n, x in zip(names, leaves)]
    total = sum(math.prod(x.shape) for x, sd in zip(leaves, stds) if sd is not None)

    def build(key):
        noise = jax.random.normal(key, (max(total, 1),), jnp.float32)
        out, off = [], 0
        for name, x, sd in zip(names, leaves, stds):
            if sd is None:
                val = next((v for k, v in consts.items() if name.endswith(k)), 0.0)
                out.append(jnp.full(x.shape, val, x.dtype))
            else:
                size = math.prod(x.shape)
                out.append((noise[off:off + size].reshape(x.shape) * sd).astype(x.dtype))
                off += size
        return jax.tree_util.tree_unflatten(treedef, out)

    from .unet import build_on_host

    return build_on_host(build, key)


def random_pipeline_params(cfg: PipelineConfig, key) -> dict:
    """Random params of the three networks for benchmarks at any size, without compiling any
    ``Module.init`` (:func:`init_pipeline_params` does: 28 s for the tiny VAE on a 2-core CPU,
    minutes for the full config). The UNet's are :func:`.unet.init_params` (already one
    program); the VAE's and the image encoder's follow its scheme on the shapes of
    :func:`pipeline_param_shapes`, but are not those modules' own initialisers."""
    from . import unet as unet_lib

    ku, kv, ke = jax.random.split(key, 3)
    shapes = _frozen_shapes(cfg)
    return {"unet": unet_lib.init_params(cfg.unet, ku), "vae": _fill_random(shapes["vae"], kv),
            "embedder": _fill_random(shapes["embedder"], ke)}


def load_pipeline(path: str, num_frames: int = 25, split: int = 13, decode_chunk: int | None = 14,
                  vae_dtype: Any = None, clip_dtype: Any = None, **unet_overrides):
    """Load a diffusers SVD folder (``unet/``, ``vae/``, ``image_encoder/``) -> ``(PipelineConfig, params)``.

    ``unet_overrides`` go to ``UNetConfig`` (e.g. ``dtype="bfloat16"``); ``vae_dtype`` /
    ``clip_dtype`` set those networks' compute dtype (params stay fp32).
    """
    from .weights import load_unet

    for sub in ("unet", "vae", "image_encoder"):
        if not os.path.isdir(os.path.join(path, sub)):
            raise ValueError(f"{path}: missing sub-folder '{sub}/' of a diffusers SVD pipeline")
    ucfg, up = load_unet(os.path.join(path, "unet"), **unet_overrides)
    vcfg, vp = vae_lib.load_vae(os.path.join(path, "vae"), dtype=vae_dtype)
    ecfg, ep = emb_lib.load_clip_vision(os.path.join(path, "image_encoder"), dtype=clip_dtype)
    cfg = PipelineConfig(ucfg, vcfg, ecfg, num_frames=num_frames, split=split, decode_chunk=decode_chunk)
    return cfg, {"unet": up, "vae": vp, "embedder": ep}


def images_to_unit_range(images):
    """uint8 [0, 255] -> float32 [-1, 1]; float input is taken to be in [-1, 1] already."""
    images = jnp.asarray(images)
    if images.dtype == jnp.uint8:
        return images.astype(jnp.float32) / 127.5 - 1.0
    return images.astype(jnp.float32)


def _batched(img, name):
    if img.ndim == 3:
        return img[None], False
    if img.ndim == 4:
        return img, True
    raise ValueError(f"generate: {name} must be (H, W, 3) or (B, H, W, 3), got {img.shape}")


def build_conditioning(params, cfg: PipelineConfig, image1, image2, key, *, fps_id=6, motion_bucket_id=127,
                       cond_aug=0.02) -> edm.Conditioning:
    """Per-frame conditioning for two views: images (B, H, W, 3) in [-1, 1].

    Returns :class:`edm.Conditioning` with concat (B, T, h, w, 4) unscaled latents, context
    (B, T, L, D) and added_time_ids (B, 3).
    """
    b = image1.shape[0]
    both = jnp.concatenate([image1, image2], axis=0)  # (2B, H, W, 3)
    tokens = emb_lib.embed_images(params["embedder"], cfg.embedder, both)  # clean images
    aug = edm.noise_augment(key, both, cond_aug)
    mean, _ = vae_lib.encode(params["vae"], cfg.vae, aug)
    lat = vae_lib.posterior_mode(mean, None)
    t, s = cfg.num_frames, cfg.split
    concat = edm.stereo_conditioning(lat[:b], lat[b:], t, s)
    context = edm.stereo_conditioning(tokens[:b], tokens[b:], t, s)
    ids = edm.added_time_ids(b, fps_id, motion_bucket_id, cond_aug)
    return edm.Conditioning(concat, context, ids)


def encode_video(params, cfg: PipelineConfig, frames, key=None):
    """Target clip (B, T, H, W, 3) in [-1, 1] -> **scaled** diffusion latents (B, T, h, w, 4).

    With ``key`` a posterior sample (what sgm's ``encode_first_stage`` trains on), else the mode.
    """
    b, t = frames.shape[:2]
    mean, logvar = vae_lib.encode(params["vae"], cfg.vae, frames.reshape((b * t,) + frames.shape[2:]))
    z = vae_lib.posterior_mode(mean, logvar) if key is None else vae_lib.posterior_sample(key, mean, logvar)
    return vae_lib.to_diffusion_latent(z.reshape((b, t) + z.shape[1:]), cfg.vae)


def training_conditioning(params, cfg: PipelineConfig, image1, image2, key, edm_cfg: edm.EDMConfig = edm.EDMConfig(),
                          *, fps_id=6, motion_bucket_id=127) -> edm.Conditioning:
    """Conditioning for one training step: cond_aug noise on the conditioning frames (images
    (B, H, W, 3) in [-1, 1], camera 1 / camera 2 first frames), stereo packing, then CFG
    dropout of the embedding and of the concat latent (``edm_cfg.ucg_rate_*``), per clip.
    The frozen encoders get no gradient (``stop_gradient``)."""
    k_aug, k_drop = jax.random.split(key)
    cond = build_conditioning(params, cfg, image1, image2, k_aug, fps_id=fps_id, motion_bucket_id=motion_bucket_id,
                              cond_aug=edm_cfg.cond_aug)
    cond = jax.tree_util.tree_map(jax.lax.stop_gradient, cond)
    return edm.conditioning_dropout(k_drop, cond, edm_cfg.ucg_rate_context, edm_cfg.ucg_rate_concat)


def generate(
    params,
    cfg: PipelineConfig,
    image1,
    image2,
    key,
    num_steps: int = 30,
    guidance: sampler_lib.Guidance = 1.0,
    fps_id=6,
    motion_bucket_id=127,
    cond_aug=0.02,
    *,
    noise=None,
    output: str = "uint8",
):
    """Generate a stereo video from an image pair.

    image1, image2: (H, W, 3) or (B, H, W, 3), uint8 or float in [-1, 1]; H, W divisible by
    the VAE factor (8 for SVD; 768 x 448 in Dreamitate). ``key``: PRNG key (cond_aug noise
    and the initial latent noise; or pass ``noise`` (B, T, h, w, 4) standard normal).
    ``num_steps``, ``guidance``, ``output`` are static under jit (see :data:`generate_jit`).
    Returns (T, H, W, 3) -- or (B, T, H, W, 3) for batched input -- uint8, or float32 in
    [0, 1] with ``output="float"``.
    """
    if output not in ("uint8", "float"):
        raise ValueError(f"generate: output must be 'uint8' or 'float', got {output!r}")
    x1, batched = _batched(images_to_unit_range(image1), "image1")
    x2, _ = _batched(images_to_unit_range(image2), "image2")
    if x1.shape != x2.shape:
        raise ValueError(f"generate: image1 {x1.shape} and image2 {x2.shape} differ in shape")
    b, h, w, _ = x1.shape
    f = cfg.vae.downsample_factor
    if h % f or w % f:
        raise ValueError(f"generate: image size {(h, w)} must be divisible by the VAE factor {f}")
    k_aug, k_noise = jax.random.split(key)
    cond = build_conditioning(params, cfg, x1, x2, k_aug, fps_id=fps_id, motion_bucket_id=motion_bucket_id,
                              cond_aug=cond_aug)
    lat_shape = (b, cfg.num_frames, h // f, w // f, cfg.vae.latent_channels)
    if noise is None:
        noise = jax.random.normal(k_noise, lat_shape, jnp.float32)
    elif tuple(noise.shape) != lat_shape:
        raise ValueError(f"generate: noise must be {lat_shape}, got {tuple(noise.shape)}")
    apply_fn = edm.unet_apply_fn(cfg.unet)
    latents = sampler_lib.sample(
        apply_fn, params["unet"], noise, cond, num_steps=num_steps, guidance=guidance,
        sigma_min=cfg.sigma_min, sigma_max=cfg.sigma_max, rho=cfg.rho,
    )
    frames = vae_lib.decode_diffusion_latents(params["vae"], cfg.vae, latents, chunk=cfg.decode_chunk)
    frames = jnp.clip(frames.astype(jnp.float32) / 2.0 + 0.5, 0.0, 1.0)  # (B, T, H, W, 3)
    if output == "uint8":
        frames = frames_to_uint8(frames)
    return frames if batched else frames[0]


def frames_to_uint8(frames01):
    """float frames in [0, 1] -> uint8 ``round(255 x)`` (diffusers' ``numpy_to_pil``)."""
    return jnp.round(jnp.clip(frames01, 0.0, 1.0) * 255.0).astype(jnp.uint8)


generate_jit = jax.jit(generate, static_argnames=("cfg", "num_steps", "guidance", "output"))
"""``generate`` compiled as one program (cfg, num_steps, guidance, output static)."""
