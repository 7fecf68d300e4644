"""Image embedders for the UNet's cross-attention: CLIP ViT-H/14 (real SVD) and a small trainable one.

* :class:`CLIPVisionModelWithProjection` -- port of transformers'
  ``CLIPVisionModelWithProjection`` (the ``image_encoder/`` of SVD; sgm's
  ``FrozenOpenCLIPImageEmbedder``): patch conv (no bias), class token, learned position
  embedding, ``pre_layrnorm``, pre-LN encoder layers (``self_attn.{q,k,v,out}_proj``,
  ``layer_norm1/2``, ``mlp.fc1/fc2`` with ``hidden_act``), ``post_layernorm`` on the class
  token (the pooled output) and the bias-free ``visual_projection``. Param names mirror
  the transformers module names (:func:`convert_clip_state_dict`).
* :func:`preprocess_for_clip` -- SVD's preprocessing as a pure function (diffusers
  ``StableVideoDiffusionPipeline._encode_image`` / sgm ``FrozenOpenCLIPImageEmbedder``,
  both following kornia): frames in [-1, 1] are low-passed with a separable Gaussian
  (``sigma = max((in / out - 1) / 2, 0.001)`` per axis, kernel ``int(max(4 sigma, 3))``
  rounded up to odd, reflect padding), then resized to 224 x 224 by **bicubic
  interpolation (a = -0.75) with align_corners=True** (PyTorch's ``F.interpolate``), mapped
  to [0, 1] and normalised with the CLIP mean/std.
* :class:`SmallImageEncoder` -- a small trainable conv encoder for small configs,
  (N, H, W, 3) in [-1, 1] -> tokens (N, L, D); the same interface as CLIP's
  ``image_embeds[:, None]`` (L = 1) that SVD feeds its UNet.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import flax.linen as nn
import numpy as np

from . import weights as W
from .vae import load_state_dict_variants

__all__ = [
    "CLIPVisionConfig",
    "CLIPVisionModelWithProjection",
    "CLIP_MEAN",
    "CLIP_STD",
    "antialiased_resize",
    "preprocess_for_clip",
    "clip_forward",
    "clip_image_embeds",
    "convert_clip_state_dict",
    "load_clip_vision",
    "SmallImageEncoderConfig",
    "SmallImageEncoder",
    "embed_images",
    "init_embedder",
]

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)  # OpenAI CLIP (CLIPImageProcessor defaults)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


# --------------------------------------------------------------------------- CLIP config


@dataclasses.dataclass(frozen=True)
class CLIPVisionConfig:
    """transformers ``CLIPVisionConfig`` fields the vision tower uses."""

    hidden_size: int = 1280
    intermediate_size: int = 5120
    num_hidden_layers: int = 32
    num_attention_heads: int = 16
    image_size: int = 224
    patch_size: int = 14
    projection_dim: int = 1024
    hidden_act: str = "gelu"
    layer_norm_eps: float = 1e-5
    num_channels: int = 3
    dtype: Any = jnp.float32  # compute dtype

    def __post_init__(self):
        if self.hidden_size % self.num_attention_heads:
            raise ValueError(
                f"CLIPVisionConfig: hidden_size {self.hidden_size} not divisible by num_attention_heads {self.num_attention_heads}"
            )
        if self.image_size % self.patch_size:
            raise ValueError(f"CLIPVisionConfig: image_size {self.image_size} not divisible by patch_size {self.patch_size}")
        if self.hidden_act not in _ACTS:
            raise ValueError(f"CLIPVisionConfig: hidden_act {self.hidden_act!r} not one of {sorted(_ACTS)}")

    @property
    def num_positions(self) -> int:
        return (self.image_size // self.patch_size) ** 2 + 1

    @property
    def context_dim(self) -> int:
        """Width of the tokens handed to the UNet (``image_embeds``)."""
        return self.projection_dim

    @classmethod
    def vit_h14(cls) -> "CLIPVisionConfig":
        """OpenCLIP ViT-H/14 image tower as in SVD's ``image_encoder/config.json``."""
        return cls()

    @classmethod
    def tiny(cls, hidden_act: str = "gelu") -> "CLIPVisionConfig":
        return cls(
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=2,
            num_attention_heads=4,
            image_size=28,
            patch_size=14,
            projection_dim=16,
            hidden_act=hidden_act,
        )

    @classmethod
    def from_hf_config(cls, cfg: Mapping[str, Any], source: str = "config") -> "CLIPVisionConfig":
        """From a transformers ``config.json`` (``clip_vision_model`` or a full ``clip`` config)."""
        if cfg.get("model_type") == "clip" and "vision_config" in cfg:
            proj = cfg.get("projection_dim")
            cfg = dict(cfg["vision_config"])
            if proj is not None:
                cfg.setdefault("projection_dim", proj)
        names = {f.name for f in dataclasses.fields(cls)} - {"dtype"}
        kw = {k: cfg[k] for k in names if k in cfg}
        try:
            return cls(**kw)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{source}: {e}") from None


def _quick_gelu(x):
    return x * jax.nn.sigmoid(1.702 * x)


_ACTS = {
    "gelu": lambda x: jax.nn.gelu(x, approximate=False),
    "quick_gelu": _quick_gelu,
    "gelu_new": lambda x: jax.nn.gelu(x, approximate=True),
    "gelu_pytorch_tanh": lambda x: jax.nn.gelu(x, approximate=True),
}


# --------------------------------------------------------------------------- CLIP modules


class CLIPVisionEmbeddings(nn.Module):
    cfg: CLIPVisionConfig

    @nn.compact
    def __call__(self, pixels):
        """pixels (N, S, S, C) normalised -> (N, 1 + (S/p)^2, D)."""
        cfg = self.cfg
        d = cfg.hidden_size
        cls_tok = self.param("class_embedding", nn.initializers.normal(0.02), (d,), jnp.float32)
        p = cfg.patch_size
        x = nn.Conv(d, (p, p), strides=(p, p), padding="VALID", use_bias=False, dtype=cfg.dtype, name="patch_embedding")(
            pixels
        )
        n = x.shape[0]
        x = x.reshape(n, -1, d)
        cls_tok = jnp.broadcast_to(cls_tok.astype(x.dtype), (n, 1, d))
        x = jnp.concatenate([cls_tok, x], axis=1)
        pos = nn.Embed(cfg.num_positions, d, dtype=cfg.dtype, name="position_embedding")(jnp.arange(cfg.num_positions))
        return x + pos[None]


class CLIPAttention(nn.Module):
    cfg: CLIPVisionConfig

    @nn.compact
    def __call__(self, x):
        cfg = self.cfg
        n, l, d = x.shape
        h = cfg.num_attention_heads
        dense = lambda name: nn.Dense(d, dtype=cfg.dtype, name=name)
        q, k, v = (dense(nm)(x).reshape(n, l, h, d // h) for nm in ("q_proj", "k_proj", "v_proj"))
        o = jax.nn.dot_product_attention(q, k, v).reshape(n, l, d)
        return dense("out_proj")(o)


class CLIPMLP(nn.Module):
    cfg: CLIPVisionConfig

    @nn.compact
    def __call__(self, x):
        cfg = self.cfg
        x = nn.Dense(cfg.intermediate_size, dtype=cfg.dtype, name="fc1")(x)
        x = _ACTS[cfg.hidden_act](x)
        return nn.Dense(cfg.hidden_size, dtype=cfg.dtype, name="fc2")(x)


class CLIPEncoderLayer(nn.Module):
    cfg: CLIPVisionConfig

    @nn.compact
    def __call__(self, x):
        ln = lambda name: nn.LayerNorm(self.cfg.layer_norm_eps, use_fast_variance=False, dtype=self.cfg.dtype, name=name)
        x = x + CLIPAttention(self.cfg, name="self_attn")(ln("layer_norm1")(x))
        return x + CLIPMLP(self.cfg, name="mlp")(ln("layer_norm2")(x))


class CLIPEncoder(nn.Module):
    cfg: CLIPVisionConfig

    @nn.compact
    def __call__(self, x):
        for i in range(self.cfg.num_hidden_layers):
            x = CLIPEncoderLayer(self.cfg, name=f"layers_{i}")(x)
        return x


class CLIPVisionTransformer(nn.Module):
    cfg: CLIPVisionConfig

    @nn.compact
    def __call__(self, pixels):
        cfg = self.cfg
        ln = lambda name: nn.LayerNorm(cfg.layer_norm_eps, use_fast_variance=False, dtype=cfg.dtype, name=name)
        x = CLIPVisionEmbeddings(cfg, name="embeddings")(pixels)
        x = ln("pre_layrnorm")(x)  # (sic) transformers' name
        last = CLIPEncoder(cfg, name="encoder")(x)
        pooled = ln("post_layernorm")(last[:, 0])
        return last, pooled


class CLIPVisionModelWithProjection(nn.Module):
    """pixels (N, S, S, 3), already preprocessed -> dict(image_embeds (N, P),
    last_hidden_state (N, 1 + (S/p)^2, D), pooler_output (N, D))."""

    cfg: CLIPVisionConfig

    @nn.compact
    def __call__(self, pixels):
        cfg = self.cfg
        last, pooled = CLIPVisionTransformer(cfg, name="vision_model")(pixels)
        embeds = nn.Dense(cfg.projection_dim, use_bias=False, dtype=cfg.dtype, name="visual_projection")(pooled)
        return {"image_embeds": embeds, "last_hidden_state": last, "pooler_output": pooled}


# --------------------------------------------------------------------------- preprocessing


def _gaussian_taps(sigma: float) -> np.ndarray:
    ks = int(max(2.0 * 2 * sigma, 3))
    if ks % 2 == 0:
        ks += 1
    x = np.arange(ks, dtype=np.float64) - ks // 2
    g = np.exp(-(x**2) / (2.0 * sigma**2))
    return g / g.sum()


def _bicubic_matrix(n_in: int, n_out: int, a: float = -0.75) -> np.ndarray:
    """(n_out, n_in) matrix of PyTorch bicubic interpolation with align_corners=True.

    Source positions ``i * (n_in - 1) / (n_out - 1)`` and the cubic weights are computed in
    float32 like PyTorch's CPU kernel (that rounding is visible at ~1e-5 on 768-px inputs).
    """
    f32 = np.float32
    m = np.zeros((n_out, n_in), np.float64)
    scale = f32(n_in - 1) / f32(n_out - 1) if n_out > 1 else f32(0.0)
    a = f32(a)

    def w(d):
        d = abs(d)
        if d <= 1:
            return ((a + f32(2)) * d - (a + f32(3))) * d * d + f32(1)
        if d < 2:
            return ((a * d - f32(5) * a) * d + f32(8) * a) * d - f32(4) * a
        return f32(0.0)

    for i in range(n_out):
        src = f32(scale * f32(i))
        x0 = int(np.floor(src))
        t = f32(src - f32(x0))
        for k in range(-1, 3):
            idx = min(max(x0 + k, 0), n_in - 1)  # border clamp, like torch
            m[i, idx] += float(w(f32(t - f32(k))))
    return m


def _blur_axis(x, taps: np.ndarray, axis: int):
    r = (len(taps) - 1) // 2
    pad = [(0, 0)] * x.ndim
    pad[axis] = (r, r)
    xp = jnp.pad(x, pad, mode="reflect")
    n = x.shape[axis]
    out = 0.0
    for j, tj in enumerate(taps):
        out = out + float(tj) * jax.lax.slice_in_dim(xp, j, j + n, axis=axis)
    return out


def antialiased_resize(images, size: tuple[int, int] = (224, 224)):
    """images (N, H, W, C) -> (N, size[0], size[1], C): Gaussian low-pass + bicubic (align_corners=True).

    Same arithmetic as diffusers' ``_resize_with_antialiasing`` (kornia's ``resize(antialias=True)``).
    """
    if images.ndim != 4:
        raise ValueError(f"antialiased_resize: images must be (N, H, W, C), got {images.shape}")
    h, w = images.shape[1:3]
    oh, ow = size
    sig_h = max((h / oh - 1.0) / 2.0, 0.001)
    sig_w = max((w / ow - 1.0) / 2.0, 0.001)
    x = images.astype(jnp.float32)
    x = _blur_axis(x, _gaussian_taps(sig_w), axis=2)  # width first, then height (as the reference)
    x = _blur_axis(x, _gaussian_taps(sig_h), axis=1)
    mh = jnp.asarray(_bicubic_matrix(h, oh), jnp.float32)
    mw = jnp.asarray(_bicubic_matrix(w, ow), jnp.float32)
    hp = jax.lax.Precision.HIGHEST
    x = jnp.einsum("oh,nhwc->nowc", mh, x, precision=hp)
    return jnp.einsum("pw,nowc->nopc", mw, x, precision=hp)


def preprocess_for_clip(images, image_size: int = 224):
    """frames (N, H, W, 3) in [-1, 1] -> CLIP pixels (N, S, S, 3) as SVD prepares them.

    Antialiased resize in [-1, 1] (see module doc), back to [0, 1], then
    ``(x - CLIP_MEAN) / CLIP_STD``.
    """
    x = antialiased_resize(images, (image_size, image_size))
    x = (x + 1.0) / 2.0
    return (x - jnp.asarray(CLIP_MEAN, jnp.float32)) / jnp.asarray(CLIP_STD, jnp.float32)


def clip_forward(params, cfg: CLIPVisionConfig, pixels):
    """Preprocessed pixels (N, S, S, 3) -> dict(image_embeds, last_hidden_state, pooler_output)."""
    s = cfg.image_size
    if pixels.ndim != 4 or pixels.shape[1:] != (s, s, cfg.num_channels):
        raise ValueError(f"clip_forward: pixels must be (N, {s}, {s}, {cfg.num_channels}), got {pixels.shape}")
    return CLIPVisionModelWithProjection(cfg).apply({"params": params}, pixels)


def clip_image_embeds(params, cfg: CLIPVisionConfig, images):
    """frames (N, H, W, 3) in [-1, 1] -> SVD's cross-attention tokens (N, 1, projection_dim)."""
    out = clip_forward(params, cfg, preprocess_for_clip(images, cfg.image_size))
    return out["image_embeds"][:, None, :]


# --------------------------------------------------------------------------- CLIP checkpoints


def clip_param_shapes(cfg: CLIPVisionConfig):
    x = jax.ShapeDtypeStruct((1, cfg.image_size, cfg.image_size, cfg.num_channels), jnp.float32)
    return jax.eval_shape(lambda a: CLIPVisionModelWithProjection(cfg).init(jax.random.PRNGKey(0), a), x)["params"]


def convert_clip_state_dict(sd: Mapping[str, Any], cfg: CLIPVisionConfig, source: str = "clip state dict") -> dict:
    """transformers ``CLIPVisionModelWithProjection`` state dict -> our params (rename + transpose).

    Keys of a full ``CLIPModel`` are accepted too (the text tower is ignored).
    """
    sd = {k: (v.detach().cpu().float().numpy() if hasattr(v, "detach") else v) for k, v in sd.items()}
    skip = lambda k: (
        k.endswith("position_ids")
        or k.startswith("text_model.")
        or k.startswith("text_projection.")
        or k == "logit_scale"
    )
    return W.convert_state_dict(sd, clip_param_shapes(cfg), ignore=skip, source=source)


def load_clip_vision(path: str, dtype: Any = None) -> tuple[CLIPVisionConfig, dict]:
    """Load a transformers ``image_encoder/`` folder (config.json + model.safetensors), or an SVD root."""
    path = os.fspath(path)
    if os.path.isdir(os.path.join(path, "image_encoder")) and not os.path.isfile(os.path.join(path, "config.json")):
        path = os.path.join(path, "image_encoder")
    config = W.read_config(path)
    cfg = CLIPVisionConfig.from_hf_config(config, source=os.path.join(path, "config.json"))
    if dtype is not None:
        cfg = dataclasses.replace(cfg, dtype=dtype)
    sd = load_state_dict_variants(path, "model")
    return cfg, convert_clip_state_dict(sd, cfg, source=path)


# --------------------------------------------------------------------------- small trainable encoder


@dataclasses.dataclass(frozen=True)
class SmallImageEncoderConfig:
    """Small conv encoder: stride-2 conv stages, then a ``grid x grid`` average pool -> L = grid^2 tokens.

    ``image_size``: frames are resized (antialiased, as for CLIP) to this square first.
    """

    channels: tuple[int, ...] = (32, 64, 128)
    context_dim: int = 64
    grid: int = 1
    image_size: int = 64
    groups: int = 8
    dtype: Any = jnp.float32

    def __post_init__(self):
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))
        if any(c % self.groups for c in self.channels):
            raise ValueError(f"SmallImageEncoderConfig: channels {self.channels} must be multiples of groups={self.groups}")
        if self.image_size % (2 ** len(self.channels) * self.grid):
            raise ValueError(
                f"SmallImageEncoderConfig: image_size {self.image_size} must be divisible by 2**{len(self.channels)} * grid"
            )

    @property
    def num_tokens(self) -> int:
        return self.grid * self.grid


class SmallImageEncoder(nn.Module):
    """frames (N, H, W, 3) in [-1, 1] -> tokens (N, grid^2, context_dim)."""

    cfg: SmallImageEncoderConfig

    @nn.compact
    def __call__(self, images):
        cfg = self.cfg
        s = cfg.image_size
        x = images if images.shape[1:3] == (s, s) else antialiased_resize(images, (s, s))
        x = x.astype(cfg.dtype)
        for i, c in enumerate(cfg.channels):
            x = nn.Conv(c, (3, 3), strides=(2, 2), padding="SAME", dtype=cfg.dtype, name=f"conv_{i}")(x)
            x = nn.silu(nn.GroupNorm(cfg.groups, dtype=cfg.dtype, name=f"norm_{i}")(x))
        n, h, w, c = x.shape
        g = cfg.grid
        x = x.reshape(n, g, h // g, g, w // g, c).mean(axis=(2, 4)).reshape(n, g * g, c)
        x = nn.LayerNorm(dtype=cfg.dtype, name="norm_out")(x)
        return nn.Dense(cfg.context_dim, dtype=cfg.dtype, name="proj")(x)


# --------------------------------------------------------------------------- one interface


def embed_images(params, cfg, images):
    """frames (N, H, W, 3) in [-1, 1] -> cross-attention tokens (N, L, D) for either embedder."""
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"embed_images: images must be (N, H, W, 3), got {images.shape}")
    if isinstance(cfg, CLIPVisionConfig):
        return clip_image_embeds(params, cfg, images)
    if isinstance(cfg, SmallImageEncoderConfig):
        return SmallImageEncoder(cfg).apply({"params": params}, images)
    raise ValueError(f"embed_images: unknown embedder config {type(cfg).__name__}")


def init_embedder(cfg, key):
    """Random params for either embedder config."""
    if isinstance(cfg, CLIPVisionConfig):
        x = jnp.zeros((1, cfg.image_size, cfg.image_size, cfg.num_channels), jnp.float32)
        return jax.jit(CLIPVisionModelWithProjection(cfg).init)(key, x)["params"]
    if isinstance(cfg, SmallImageEncoderConfig):
        x = jnp.zeros((1, cfg.image_size, cfg.image_size, 3), jnp.float32)
        return jax.jit(SmallImageEncoder(cfg).init)(key, x)["params"]
    raise ValueError(f"init_embedder: unknown embedder config {type(cfg).__name__}")


def context_dim(cfg) -> int:
    """Token width D produced by :func:`embed_images`."""
    return cfg.projection_dim if isinstance(cfg, CLIPVisionConfig) else cfg.context_dim
