"""SVD's KL-f8 autoencoder with the temporal decoder, in flax.linen (NHWC).

Port of diffusers' ``AutoencoderKLTemporalDecoder`` (the VAE of Stable Video
Diffusion, sgm ``AutoencodingEngine`` with ``temporal_ae.VideoDecoder``):

* encoder: diffusers ``Encoder`` (conv_in, ``DownEncoderBlock2D`` x N with
  ResnetBlock2D + a stride-2 conv after asymmetric (0, 1, 0, 1) padding, a mid
  block ResNet / single-head self-attention / ResNet, GroupNorm-SiLU-conv_out to
  2 * latent channels) followed by the 1x1 ``quant_conv``; the moments are a
  diagonal Gaussian (mean, logvar clipped to [-30, 20]).
* decoder: diffusers ``TemporalDecoder``: conv_in, ``MidBlockTemporalDecoder``
  (spatio-temporal ResNets around one spatial self-attention), ``UpBlockTemporalDecoder``
  x N (``layers_per_block + 1`` spatio-temporal ResNets, nearest-2x + conv), norm,
  conv_out to RGB and a final (3, 1, 1) temporal conv ``time_conv_out``.
  A spatio-temporal ResNet = a 2-D ResNet per frame, then a (3, 1, 1) temporal
  ResNet, blended ``a * spatial + (1 - a) * temporal`` with ``a = 1 - sigmoid(mix_factor)``
  (diffusers' ``AlphaBlender`` with ``merge_strategy="learned"`` and
  ``switch_spatial_to_temporal_mix=True``).

Parameter names mirror the diffusers module names (``down_blocks.0.resnets.1.norm1``
becomes ``down_blocks_0/resnets_1/norm1``) so a checkpoint converts by rename and
transpose (:func:`convert_vae_state_dict`).

Latent spaces (both as in SVD / diffusers ``StableVideoDiffusionPipeline``):

* the **concat-conditioning latent** (the one concatenated to the UNet input along
  channels) is the encoder's posterior *mode* (mean), **unscaled**;
* the **diffusion latent** (what the UNet denoises) is the VAE latent **multiplied by
  ``scaling_factor`` = 0.18215**; :func:`decode_diffusion_latents` divides by it
  before decoding (:func:`to_diffusion_latent` / :func:`from_diffusion_latent`).
"""

from __future__ import annotations

import dataclasses
import os
import re
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import flax.linen as nn
import numpy as np

from . import weights as W
from .unet import TemporalConv2D

__all__ = [
    "VAEConfig",
    "AutoencoderKLTemporalDecoder",
    "encode",
    "encode_moments",
    "posterior_mode",
    "posterior_sample",
    "decode",
    "decode_diffusion_latents",
    "to_diffusion_latent",
    "from_diffusion_latent",
    "convert_vae_state_dict",
    "load_vae",
    "vae_param_shapes",
    "init_params",
]


# --------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    """Sizes of the KL-f8 VAE with temporal decoder (diffusers ``AutoencoderKLTemporalDecoder``).

    ``len(block_out_channels)`` blocks; the encoder downsamples by 2 after every block
    but the last, so the latent is ``2 ** (len - 1)`` times smaller (8 for SVD).
    Every GroupNorm uses 32 groups (hard-coded in diffusers), so every channel count
    must be a multiple of ``norm_num_groups``.
    """

    in_channels: int = 3
    out_channels: int = 3
    block_out_channels: tuple[int, ...] = (128, 256, 512, 512)
    layers_per_block: int = 2
    latent_channels: int = 4
    scaling_factor: float = 0.18215
    norm_num_groups: int = 32
    dtype: Any = jnp.float32  # compute dtype (params stay fp32)

    def __post_init__(self):
        object.__setattr__(self, "block_out_channels", tuple(int(c) for c in self.block_out_channels))
        if len(self.block_out_channels) < 1:
            raise ValueError("VAEConfig.block_out_channels must have at least one entry")
        for c in self.block_out_channels:
            if c % self.norm_num_groups:
                raise ValueError(
                    f"VAEConfig.block_out_channels entry {c} is not a multiple of norm_num_groups={self.norm_num_groups}"
                )
        if self.layers_per_block < 1:
            raise ValueError("VAEConfig.layers_per_block must be >= 1")

    @property
    def downsample_factor(self) -> int:
        return 2 ** (len(self.block_out_channels) - 1)

    @classmethod
    def svd(cls) -> "VAEConfig":
        """The VAE of stabilityai/stable-video-diffusion-img2vid(-xt) (``vae/config.json``)."""
        return cls(
            in_channels=3,
            out_channels=3,
            block_out_channels=(128, 256, 512, 512),
            layers_per_block=2,
            latent_channels=4,
            scaling_factor=0.18215,
        )

    @classmethod
    def tiny(cls) -> "VAEConfig":
        """A small config for tests: 2 blocks (f2), 32/64 channels."""
        return cls(block_out_channels=(32, 64), layers_per_block=2, latent_channels=4)

    @classmethod
    def small(cls) -> "VAEConfig":
        """A small f8 config (4 blocks, 32..64 channels) for quick experiments."""
        return cls(block_out_channels=(32, 32, 64, 64), layers_per_block=1, latent_channels=4)

    @classmethod
    def from_diffusers_config(cls, cfg: Mapping[str, Any], source: str = "config") -> "VAEConfig":
        """Build from a diffusers ``AutoencoderKLTemporalDecoder`` ``config.json`` dict."""
        cls_name = cfg.get("_class_name", "AutoencoderKLTemporalDecoder")
        if cls_name != "AutoencoderKLTemporalDecoder":
            raise ValueError(f"{source}: _class_name is {cls_name!r}, expected 'AutoencoderKLTemporalDecoder'")
        boc = tuple(cfg.get("block_out_channels", (64,)))
        dbt = tuple(cfg.get("down_block_types", ("DownEncoderBlock2D",) * len(boc)))
        if len(dbt) != len(boc) or any(t != "DownEncoderBlock2D" for t in dbt):
            raise ValueError(
                f"{source}: down_block_types must be {len(boc)} x 'DownEncoderBlock2D' (one per block_out_channels), got {dbt}"
            )
        try:
            return cls(
                in_channels=int(cfg.get("in_channels", 3)),
                out_channels=int(cfg.get("out_channels", 3)),
                block_out_channels=boc,
                layers_per_block=int(cfg.get("layers_per_block", 1)),
                latent_channels=int(cfg.get("latent_channels", 4)),
                scaling_factor=float(cfg.get("scaling_factor", 0.18215)),
            )
        except ValueError as e:
            raise ValueError(f"{source}: {e}") from None


# --------------------------------------------------------------------------- layers


def _gn(cfg: VAEConfig, eps: float, name: str) -> nn.GroupNorm:
    # Over (spatial/temporal axes, channels of a group) per sample, like torch GroupNorm.
    return nn.GroupNorm(
        num_groups=cfg.norm_num_groups, epsilon=eps, use_fast_variance=False, dtype=cfg.dtype, name=name
    )


def _conv(cfg: VAEConfig, feats: int, k: int, name: str, stride: int = 1, padding: Any = "SAME") -> nn.Conv:
    return nn.Conv(feats, (k, k), strides=(stride, stride), padding=padding, dtype=cfg.dtype, name=name)


class ResnetBlock2D(nn.Module):
    """diffusers ``ResnetBlock2D`` without time embedding: (N, H, W, Cin) -> (N, H, W, Cout)."""

    cfg: VAEConfig
    out_channels: int
    eps: float = 1e-6

    @nn.compact
    def __call__(self, x):
        h = nn.silu(_gn(self.cfg, self.eps, "norm1")(x))
        h = _conv(self.cfg, self.out_channels, 3, "conv1")(h)
        h = nn.silu(_gn(self.cfg, self.eps, "norm2")(h))
        h = _conv(self.cfg, self.out_channels, 3, "conv2")(h)
        if x.shape[-1] != self.out_channels:
            x = _conv(self.cfg, self.out_channels, 1, "conv_shortcut")(x)
        return x + h


class TemporalResnetBlock(nn.Module):
    """diffusers ``TemporalResnetBlock`` (kernel (3, 1, 1)): (B, T, H, W, Cin) -> (B, T, H, W, Cout)."""

    cfg: VAEConfig
    out_channels: int
    eps: float = 1e-5

    @nn.compact
    def __call__(self, x):
        def conv(feats, k, name):
            if k == 3:  # (3, 1, 1) along T, channels last (unet.TemporalConv2D)
                return TemporalConv2D(feats, dtype=self.cfg.dtype, name=name)
            return nn.Conv(feats, (k, 1, 1), dtype=self.cfg.dtype, name=name)

        h = nn.silu(_gn(self.cfg, self.eps, "norm1")(x))
        h = conv(self.out_channels, 3, "conv1")(h)
        h = nn.silu(_gn(self.cfg, self.eps, "norm2")(h))
        h = conv(self.out_channels, 3, "conv2")(h)
        if x.shape[-1] != self.out_channels:
            x = conv(self.out_channels, 1, "conv_shortcut")(x)
        return x + h


class AlphaBlender(nn.Module):
    """``merge_strategy="learned"`` with ``switch_spatial_to_temporal_mix=True`` (the VAE's mixer)."""

    init_alpha: float = 0.0

    @nn.compact
    def __call__(self, x_spatial, x_temporal):
        mix = self.param("mix_factor", nn.initializers.constant(self.init_alpha), (1,), jnp.float32)
        alpha = (1.0 - jax.nn.sigmoid(mix)).astype(x_spatial.dtype)
        return alpha * x_spatial + (1.0 - alpha) * x_temporal


class SpatioTemporalResBlock(nn.Module):
    """diffusers ``SpatioTemporalResBlock`` (no time embedding): (B, T, H, W, Cin) -> (B, T, H, W, Cout)."""

    cfg: VAEConfig
    out_channels: int

    @nn.compact
    def __call__(self, x):
        b, t = x.shape[:2]
        hs = ResnetBlock2D(self.cfg, self.out_channels, eps=1e-6, name="spatial_res_block")(
            x.reshape((b * t,) + x.shape[2:])
        )
        hs = hs.reshape((b, t) + hs.shape[1:])
        ht = TemporalResnetBlock(self.cfg, self.out_channels, eps=1e-5, name="temporal_res_block")(hs)
        return AlphaBlender(0.0, name="time_mixer")(hs, ht)


class SpatialSelfAttention(nn.Module):
    """diffusers ``Attention`` as the VAE uses it: GroupNorm, one head of dim C, residual.

    (N, H, W, C) -> (N, H, W, C).
    """

    cfg: VAEConfig
    eps: float = 1e-6

    @nn.compact
    def __call__(self, x):
        n, h, w, c = x.shape
        y = _gn(self.cfg, self.eps, "group_norm")(x).reshape(n, h * w, c)
        dense = lambda name: nn.Dense(c, dtype=self.cfg.dtype, name=name)
        q, k, v = (dense(nm)(y)[:, :, None, :] for nm in ("to_q", "to_k", "to_v"))
        o = jax.nn.dot_product_attention(q, k, v).reshape(n, h * w, c)
        o = dense("to_out_0")(o)
        return x + o.reshape(n, h, w, c)


# --------------------------------------------------------------------------- encoder / decoder


class UNetMidBlock2D(nn.Module):
    """Encoder mid block: ResNet, single-head self-attention, ResNet (N, H, W, C)."""

    cfg: VAEConfig

    @nn.compact
    def __call__(self, x):
        c = x.shape[-1]
        x = ResnetBlock2D(self.cfg, c, name="resnets_0")(x)
        x = SpatialSelfAttention(self.cfg, name="attentions_0")(x)
        return ResnetBlock2D(self.cfg, c, name="resnets_1")(x)


class Encoder(nn.Module):
    """diffusers ``Encoder`` (double_z): (N, H, W, Cin) -> (N, H/f, W/f, 2 * latent_channels)."""

    cfg: VAEConfig

    @nn.compact
    def __call__(self, x):
        cfg = self.cfg
        boc = cfg.block_out_channels
        x = _conv(cfg, boc[0], 3, "conv_in")(x)
        for i, ch in enumerate(boc):
            x = _DownBlock(cfg, ch, i < len(boc) - 1, name=f"down_blocks_{i}")(x)
        x = UNetMidBlock2D(cfg, name="mid_block")(x)
        x = nn.silu(_gn(cfg, 1e-6, "conv_norm_out")(x))
        return _conv(cfg, 2 * cfg.latent_channels, 3, "conv_out")(x)


class _DownBlock(nn.Module):
    """``down_blocks_i``: resnets_j + ``downsamplers_0/conv`` (diffusers names)."""

    cfg: VAEConfig
    out_channels: int
    add_downsample: bool

    @nn.compact
    def __call__(self, x):
        for j in range(self.cfg.layers_per_block):
            x = ResnetBlock2D(self.cfg, self.out_channels, name=f"resnets_{j}")(x)
        if self.add_downsample:
            x = _Downsample2D(self.cfg, self.out_channels, name="downsamplers_0")(x)
        return x


class _Downsample2D(nn.Module):
    cfg: VAEConfig
    out_channels: int

    @nn.compact
    def __call__(self, x):
        # diffusers Downsample2D with padding=0: pad right/bottom by one, stride-2 3x3 conv.
        x = jnp.pad(x, ((0, 0), (0, 1), (0, 1), (0, 0)))
        return _conv(self.cfg, self.out_channels, 3, "conv", stride=2, padding="VALID")(x)


class _Upsample2D(nn.Module):
    cfg: VAEConfig
    out_channels: int

    @nn.compact
    def __call__(self, x):
        # nearest-neighbour 2x, then 3x3 conv (diffusers Upsample2D(use_conv=True)).
        x = jnp.repeat(jnp.repeat(x, 2, axis=-3), 2, axis=-2)
        return _conv(self.cfg, self.out_channels, 3, "conv")(x)


class MidBlockTemporalDecoder(nn.Module):
    """resnets_0, then (if layers_per_block >= 2) attentions_0 + resnets_1, as diffusers runs it.

    (B, T, H, W, C) -> (B, T, H, W, C).  diffusers also *creates* resnets_2.. (and
    attentions_0 when layers_per_block == 1) but never calls them; the converter drops
    those weights.
    """

    cfg: VAEConfig

    @nn.compact
    def __call__(self, x):
        b, t = x.shape[:2]
        c = x.shape[-1]
        x = SpatioTemporalResBlock(self.cfg, c, name="resnets_0")(x)
        if self.cfg.layers_per_block >= 2:
            y = SpatialSelfAttention(self.cfg, name="attentions_0")(x.reshape((b * t,) + x.shape[2:]))
            x = y.reshape(x.shape)
            x = SpatioTemporalResBlock(self.cfg, c, name="resnets_1")(x)
        return x


class UpBlockTemporalDecoder(nn.Module):
    """``layers_per_block + 1`` spatio-temporal ResNets, then (unless last) nearest-2x + conv."""

    cfg: VAEConfig
    out_channels: int
    add_upsample: bool

    @nn.compact
    def __call__(self, x):
        for j in range(self.cfg.layers_per_block + 1):
            x = SpatioTemporalResBlock(self.cfg, self.out_channels, name=f"resnets_{j}")(x)
        if self.add_upsample:
            b, t = x.shape[:2]
            y = _Upsample2D(self.cfg, self.out_channels, name="upsamplers_0")(x.reshape((b * t,) + x.shape[2:]))
            x = y.reshape((b, t) + y.shape[1:])
        return x


class TemporalDecoder(nn.Module):
    """diffusers ``TemporalDecoder``: (B, T, h, w, latent) -> (B, T, H, W, out_channels).

    The temporal convolutions see the T frames given (one decode chunk).
    """

    cfg: VAEConfig

    @nn.compact
    def __call__(self, z):
        cfg = self.cfg
        boc = cfg.block_out_channels
        b, t = z.shape[:2]
        flat = lambda a: a.reshape((b * t,) + a.shape[2:])
        unflat = lambda a: a.reshape((b, t) + a.shape[1:])
        x = unflat(_conv(cfg, boc[-1], 3, "conv_in")(flat(z)))
        x = MidBlockTemporalDecoder(cfg, name="mid_block")(x)
        rev = list(reversed(boc))
        for i, ch in enumerate(rev):
            x = UpBlockTemporalDecoder(cfg, ch, i < len(rev) - 1, name=f"up_blocks_{i}")(x)
        y = nn.silu(_gn(cfg, 1e-6, "conv_norm_out")(flat(x)))
        y = unflat(_conv(cfg, cfg.out_channels, 3, "conv_out")(y))
        return TemporalConv2D(cfg.out_channels, dtype=cfg.dtype, name="time_conv_out")(y)


class AutoencoderKLTemporalDecoder(nn.Module):
    """The whole VAE; use :func:`encode_moments` / :func:`decode` (or ``apply(..., method=...)``).

    ``init`` through ``__call__`` (encode then decode the mode) creates every parameter.
    """

    cfg: VAEConfig

    def setup(self):
        self.encoder = Encoder(self.cfg)
        self.quant_conv = nn.Conv(2 * self.cfg.latent_channels, (1, 1), dtype=self.cfg.dtype)
        self.decoder = TemporalDecoder(self.cfg)

    def encode_moments(self, frames):
        """frames (N, H, W, Cin) in [-1, 1] -> moments (N, H/f, W/f, 2 * latent) (mean | logvar)."""
        return self.quant_conv(self.encoder(frames))

    def decode(self, z):
        """z (B, T, h, w, latent) unscaled -> (B, T, H, W, out_channels)."""
        return self.decoder(z)

    def __call__(self, frames):
        """frames (B, T, H, W, Cin) -> reconstruction from the posterior mode."""
        b, t = frames.shape[:2]
        mom = self.encode_moments(frames.reshape((b * t,) + frames.shape[2:]))
        mean = mom[..., : self.cfg.latent_channels]
        return self.decode(mean.reshape((b, t) + mean.shape[1:]))


# --------------------------------------------------------------------------- functional API


def init_params(cfg: VAEConfig, key, image_hw: tuple[int, int] = (32, 32), frames: int = 2):
    """Random params (for tests / small configs)."""
    f = cfg.downsample_factor
    h, w = image_hw
    x = jnp.zeros((1, frames, h, w, cfg.in_channels), jnp.float32)
    if h % f or w % f:
        raise ValueError(f"init_params: image_hw {image_hw} must be divisible by the downsample factor {f}")
    return jax.jit(AutoencoderKLTemporalDecoder(cfg).init)(key, x)["params"]


def encode_moments(params, cfg: VAEConfig, frames):
    """frames (N, H, W, Cin) in [-1, 1] -> moments (N, H/f, W/f, 2 * latent_channels)."""
    if frames.ndim != 4 or frames.shape[-1] != cfg.in_channels:
        raise ValueError(f"vae.encode: frames must be (N, H, W, {cfg.in_channels}), got {frames.shape}")
    f = cfg.downsample_factor
    if frames.shape[1] % f or frames.shape[2] % f:
        raise ValueError(f"vae.encode: H, W = {frames.shape[1:3]} must be divisible by {f}")
    return AutoencoderKLTemporalDecoder(cfg).apply({"params": params}, frames, method="encode_moments")


def encode(params, cfg: VAEConfig, frames):
    """frames (N, H, W, Cin) in [-1, 1] -> diagonal Gaussian ``(mean, logvar)``, each (N, h, w, latent).

    ``logvar`` is clipped to [-30, 20] (diffusers ``DiagonalGaussianDistribution``).
    The mean is the (unscaled) concat-conditioning latent of SVD.
    """
    mom = encode_moments(params, cfg, frames).astype(jnp.float32)
    mean, logvar = jnp.split(mom, 2, axis=-1)
    return mean, jnp.clip(logvar, -30.0, 20.0)


def posterior_mode(mean, logvar):
    """The posterior mode (= mean), shape of ``mean``."""
    del logvar
    return mean


def posterior_sample(key, mean, logvar):
    """``mean + exp(logvar / 2) * N(0, 1)`` with an explicit PRNG key."""
    return mean + jnp.exp(0.5 * logvar) * jax.random.normal(key, mean.shape, mean.dtype)


def to_diffusion_latent(z, cfg: VAEConfig):
    """VAE latent -> diffusion latent (``z * scaling_factor``)."""
    return z * cfg.scaling_factor


def from_diffusion_latent(latents, cfg: VAEConfig):
    """Diffusion latent -> VAE latent (``latents / scaling_factor``)."""
    return latents / cfg.scaling_factor


def decode(params, cfg: VAEConfig, z, chunk: int | None = None):
    """Decode **unscaled** latents z (B, T, h, w, latent) -> frames (B, T, H, W, out) (about [-1, 1]).

    ``chunk`` frames are decoded at a time (diffusers' ``decode_chunk_size``; sgm's
    ``decoding_t``): each chunk is an independent call of the temporal decoder, so its
    temporal convolutions see only that chunk (frames [0:chunk], [chunk:2 chunk], ...;
    the last chunk may be shorter). ``None`` decodes all T frames at once. Full chunks
    run sequentially under ``lax.map`` (one compiled decoder, bounded memory).
    """
    if z.ndim != 5 or z.shape[-1] != cfg.latent_channels:
        raise ValueError(f"vae.decode: z must be (B, T, h, w, {cfg.latent_channels}), got {z.shape}")
    b, t = z.shape[:2]
    model = AutoencoderKLTemporalDecoder(cfg)
    run = lambda zz: model.apply({"params": params}, zz, method="decode")
    if chunk is None or chunk >= t:
        return run(z)
    if chunk < 1:
        raise ValueError(f"vae.decode: chunk must be >= 1, got {chunk}")
    n_full = t // chunk
    rem = t - n_full * chunk
    zf = z[:, : n_full * chunk].reshape((b, n_full, chunk) + z.shape[2:]).swapaxes(0, 1)
    out = jax.lax.map(run, zf).swapaxes(0, 1)
    out = out.reshape((b, n_full * chunk) + out.shape[3:])
    if rem:
        out = jnp.concatenate([out, run(z[:, n_full * chunk :])], axis=1)
    return out


def reconstruct_uint8(params, cfg: VAEConfig, frames, chunk: int | None = None):
    """Round trip ``frames (B, T, H, W, 3) uint8`` through the VAE: the posterior means of each
    frame, decoded as clips (``chunk`` as in :func:`decode`), rounded back to uint8. This is the
    ceiling of what a diffusion model on this VAE can show: its samples pass the same decoder."""
    if frames.ndim != 5:
        raise ValueError(f"vae.reconstruct_uint8: frames must be (B, T, H, W, C), got {frames.shape}")
    x = frames.astype(jnp.float32) / 127.5 - 1.0
    b, t = x.shape[:2]
    mean, _ = encode(params, cfg, x.reshape((b * t,) + x.shape[2:]))
    y = decode(params, cfg, mean.reshape((b, t) + mean.shape[1:]), chunk=chunk)
    return jnp.clip(jnp.round((y.astype(jnp.float32) + 1.0) * 127.5), 0, 255).astype(jnp.uint8)


def decode_diffusion_latents(params, cfg: VAEConfig, latents, chunk: int | None = None):
    """Decode **scaled** diffusion latents (B, T, h, w, latent): divides by ``scaling_factor`` first."""
    return decode(params, cfg, from_diffusion_latent(latents, cfg), chunk=chunk)


# --------------------------------------------------------------------------- checkpoint conversion


_OLD_ATTN = {"query": "to_q", "key": "to_k", "value": "to_v", "proj_attn": "to_out.0"}


def _vae_key_fn(key: str) -> str:
    # pre-0.14 diffusers attention names (query/key/value/proj_attn) -> to_q/to_k/to_v/to_out.0
    parts = key.split(".")
    if len(parts) >= 2 and parts[-2] in _OLD_ATTN:
        return ".".join(parts[:-2] + [_OLD_ATTN[parts[-2]], parts[-1]])
    return key


def _vae_skip(cfg: VAEConfig):
    lpb = cfg.layers_per_block
    pat = re.compile(r"^decoder\.mid_block\.(resnets\.(\d+)|attentions\.0)\.")

    def skip(key: str) -> bool:
        # modules diffusers' MidBlockTemporalDecoder creates but its forward never calls
        m = pat.match(key)
        if not m:
            return False
        if m.group(2) is not None:
            return int(m.group(2)) >= 2 or (lpb == 1 and int(m.group(2)) >= 1)
        return lpb == 1

    return skip


def vae_param_shapes(cfg: VAEConfig):
    """The flax param tree as ``ShapeDtypeStruct`` (no compute)."""
    f = cfg.downsample_factor
    x = jax.ShapeDtypeStruct((1, 1, 2 * f, 2 * f, cfg.in_channels), jnp.float32)
    return jax.eval_shape(lambda a: AutoencoderKLTemporalDecoder(cfg).init(jax.random.PRNGKey(0), a), x)["params"]


def convert_vae_state_dict(sd: Mapping[str, Any], cfg: VAEConfig, source: str = "vae state dict") -> dict:
    """diffusers ``AutoencoderKLTemporalDecoder`` state dict (numpy / torch arrays) -> our params.

    Rename + transpose through :func:`dreamitate_jax.video.weights.convert_state_dict`; also
    accepts pre-0.14 attention names (query/key/value/proj_attn, 1x1-conv shaped). A missing
    key, an extra key or a shape mismatch raises ``ValueError`` naming the first few.
    """
    sd = {k: (v.detach().cpu().float().numpy() if hasattr(v, "detach") else v) for k, v in sd.items()}
    template = vae_param_shapes(cfg)
    transforms = {}
    for path in W.flatten_params(template):
        parts = path.split("/")
        if len(parts) >= 2 and parts[-2] in ("to_q", "to_k", "to_v", "to_out_0") and parts[-1] == "kernel":
            transforms[path] = lambda w: W.torch_to_flax_kernel(w[:, :, 0, 0] if np.ndim(w) == 4 else w)
    return W.convert_state_dict(
        sd,
        template,
        rename=lambda k: W.torch_key_to_flax_path(_vae_key_fn(k)),
        transforms=transforms,
        ignore=_vae_skip(cfg),
        source=source,
    )


def load_vae(path: str, dtype: Any = None) -> tuple[VAEConfig, dict]:
    """Load a diffusers ``vae/`` folder (config.json + diffusion_pytorch_model(.safetensors | sharded)).

    Also accepts an SVD pipeline root holding ``vae/``. ``dtype``: compute dtype of the
    returned config (params stay fp32).
    """
    path = os.fspath(path)
    if os.path.isdir(os.path.join(path, "vae")) and not os.path.isfile(os.path.join(path, "config.json")):
        path = os.path.join(path, "vae")
    config = W.read_config(path)
    cfg = VAEConfig.from_diffusers_config(config, source=os.path.join(path, "config.json"))
    if dtype is not None:
        cfg = dataclasses.replace(cfg, dtype=dtype)
    sd = load_state_dict_variants(path, "diffusion_pytorch_model")
    return cfg, convert_vae_state_dict(sd, cfg, source=path)


def load_state_dict_variants(path: str, weights_name: str) -> dict:
    """``weights.load_state_dict`` trying ``<name>``, then the ``<name>.fp16`` / ``.bf16`` variants
    (diffusers' ``variant=`` files, e.g. SVD's ``diffusion_pytorch_model.fp16.safetensors``)."""
    names = (weights_name, f"{weights_name}.fp16", f"{weights_name}.bf16")
    for name in names:
        if os.path.isfile(os.path.join(path, f"{name}.safetensors")) or os.path.isfile(
            os.path.join(path, f"{name}.safetensors.index.json")
        ):
            return W.load_state_dict(path, name)
    return W.load_state_dict(path, weights_name)  # raises the descriptive error
