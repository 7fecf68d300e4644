"""EDM preconditioning, conditioning helpers and the training loss, as SVD / Dreamitate use them.

Preconditioning (sgm ``VScalingWithEDMcNoise``, = EDM with sigma_data = 1 and a
v-prediction network; diffusers ``EulerDiscreteScheduler(prediction_type="v_prediction",
timestep_type="continuous")`` encodes the same numbers)::

    c_skip  = 1 / (sigma^2 + 1)
    c_out   = -sigma / sqrt(sigma^2 + 1)
    c_in    = 1 / sqrt(sigma^2 + 1)
    c_noise = ln(sigma) / 4
    D(x; sigma) = c_skip * x + c_out * F(c_in * x (+) concat, c_noise, context, added_time_ids)

where ``(+)`` concatenates the (unscaled) conditioning latent along channels (sgm
``OpenAIWrapper``) and F is the UNet.

Training (Dreamitate's released config ``video_model/configs/basile_svd_finetune.yaml``,
taken from the SVD paper, appendix D.4): ``ln sigma ~ N(P_mean = 1.0, P_std = 1.6)``
(sgm ``EDMSampling``), one sigma per clip shared by all its frames
(``harmonize_sigmas: True``), loss ``w(sigma) * ||D(x0 + sigma n; sigma) - x0||^2`` with
sgm ``EDMWeighting(sigma_data=1)``: ``w = (sigma^2 + 1) / sigma^2``. Since
``D - x0 = c_out * (F - v)`` with ``v = (x0 - c_skip x) / c_out`` and
``c_out^2 * w = 1``, this is exactly the unit-weight MSE of the v-prediction.

Conditioning (sgm ``GeneralConditioner`` in the same config): the concat latent is the VAE
posterior mode of the *noise-augmented* conditioning frame (``frame + cond_aug * n``,
cond_aug = 0.02 in the data config), the cross-attention tokens are the image embedding of
the *clean* frame; for classifier-free guidance training each is zeroed independently per
clip with probability ``ucg_rate`` = 0.1. Stereo (DESIGN.md, paper appendix): output frames
``[0, split)`` are conditioned on view 1, ``[split, T)`` on view 2 (13 / 12 of 25).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp

__all__ = [
    "EDMConfig",
    "Conditioning",
    "c_skip",
    "c_out",
    "c_in",
    "c_noise",
    "preconditioning",
    "denoise",
    "unet_apply_fn",
    "sample_sigmas",
    "loss_weight",
    "edm_loss",
    "view_of_frame",
    "per_frame_views",
    "stereo_conditioning",
    "noise_augment",
    "conditioning_dropout",
    "unconditional",
    "added_time_ids",
]

ApplyFn = Callable[..., jax.Array]  # apply_fn(params, sample, timesteps, context, added_time_ids) -> out


@dataclasses.dataclass(frozen=True)
class EDMConfig:
    """Training-side constants (defaults: Dreamitate's released SVD fine-tuning config)."""

    p_mean: float = 1.0
    p_std: float = 1.6
    sigma_data: float = 1.0
    cond_aug: float = 0.02
    ucg_rate_context: float = 0.1  # cond_frames_without_noise (image embedding)
    ucg_rate_concat: float = 0.1  # cond_frames (concat latent)


class Conditioning(NamedTuple):
    """Per-clip conditioning of the denoiser.

    concat: (B, T, h, w, Cc) unscaled VAE latent(s) concatenated to the UNet input.
    context: (B, T, L, D) per-frame or (B, L, D) shared cross-attention tokens.
    added_time_ids: (B, 3) = (fps_id, motion_bucket_id, cond_aug).
    """

    concat: jax.Array
    context: jax.Array
    added_time_ids: jax.Array


# --------------------------------------------------------------------------- preconditioning


def c_skip(sigma, sigma_data: float = 1.0):
    return sigma_data**2 / (sigma**2 + sigma_data**2)


def c_out(sigma, sigma_data: float = 1.0):
    return -sigma * sigma_data / jnp.sqrt(sigma**2 + sigma_data**2)


def c_in(sigma, sigma_data: float = 1.0):
    return 1.0 / jnp.sqrt(sigma**2 + sigma_data**2)


def c_noise(sigma):
    return 0.25 * jnp.log(sigma)


def preconditioning(sigma, sigma_data: float = 1.0):
    """(c_skip, c_out, c_in, c_noise) for sigma of any shape."""
    sigma = jnp.asarray(sigma, jnp.float32)
    return c_skip(sigma, sigma_data), c_out(sigma, sigma_data), c_in(sigma, sigma_data), c_noise(sigma)


def _bcast(v, ndim):
    return v.reshape(v.shape + (1,) * (ndim - v.ndim))


def denoise(apply_fn: ApplyFn, params, x, sigma, cond: Conditioning, sigma_data: float = 1.0):
    """The EDM denoiser D(x; sigma).

    x: (B, T, h, w, C) noisy scaled latents; sigma: (B,) one noise level per clip (or scalar).
    Returns the x0 estimate (B, T, h, w, C) float32.
    """
    b = x.shape[0]
    sigma = jnp.broadcast_to(jnp.asarray(sigma, jnp.float32), (b,))
    cs, co, ci, cn = preconditioning(sigma, sigma_data)
    inp = x * _bcast(ci, x.ndim)
    if cond.concat is not None:
        inp = jnp.concatenate([inp, cond.concat.astype(inp.dtype)], axis=-1)
    out = apply_fn(params, inp, cn, cond.context, cond.added_time_ids).astype(jnp.float32)
    return _bcast(cs, x.ndim) * x.astype(jnp.float32) + _bcast(co, x.ndim) * out


def unet_apply_fn(unet_cfg) -> ApplyFn:
    """``apply_fn`` for :class:`dreamitate_jax.video.unet.SpatioTemporalUNet`."""
    from .unet import SpatioTemporalUNet

    model = SpatioTemporalUNet(unet_cfg)

    def apply_fn(params, sample, timesteps, context, added_time_ids):
        return model.apply({"params": params}, sample, timesteps, context, added_time_ids)

    return apply_fn


# --------------------------------------------------------------------------- training


def sample_sigmas(key, shape, p_mean: float = 1.0, p_std: float = 1.6):
    """``exp(p_mean + p_std * N(0, 1))`` (sgm ``EDMSampling``)."""
    return jnp.exp(p_mean + p_std * jax.random.normal(key, shape, jnp.float32))


def loss_weight(sigma, sigma_data: float = 1.0):
    """sgm ``EDMWeighting``: ``(sigma^2 + sigma_data^2) / (sigma * sigma_data)^2``."""
    return (sigma**2 + sigma_data**2) / (sigma * sigma_data) ** 2


def edm_loss(
    apply_fn: ApplyFn,
    params,
    x0,
    cond: Conditioning,
    key,
    cfg: EDMConfig = EDMConfig(),
    *,
    return_per_clip: bool = False,
):
    """EDM training loss (sgm ``StandardDiffusionLoss`` with ``harmonize_sigmas``).

    x0: (B, T, h, w, C) clean **scaled** latents; cond: the (already augmented / dropped-out)
    conditioning -- see :func:`noise_augment`, :func:`conditioning_dropout`,
    :func:`stereo_conditioning`. One sigma per clip. Returns the batch mean (or (B,) per clip).
    """
    b = x0.shape[0]
    k_sig, k_noise = jax.random.split(key)
    sigma = sample_sigmas(k_sig, (b,), cfg.p_mean, cfg.p_std)
    noise = jax.random.normal(k_noise, x0.shape, jnp.float32)
    x = x0.astype(jnp.float32) + _bcast(sigma, x0.ndim) * noise
    d = denoise(apply_fn, params, x, sigma, cond, cfg.sigma_data)
    w = _bcast(loss_weight(sigma, cfg.sigma_data), x0.ndim)
    per = jnp.mean((w * (d - x0) ** 2).reshape(b, -1), axis=1)
    return per if return_per_clip else jnp.mean(per)


# --------------------------------------------------------------------------- conditioning


def view_of_frame(num_frames: int, boundaries: Sequence[int]) -> jax.Array:
    """(T,) int view index of each output frame: frame t has view ``#{b in boundaries : b <= t}``.

    ``boundaries`` are the first frames of views 1, 2, ... (increasing, in (0, T)).
    Dreamitate: ``view_of_frame(25, (13,))`` -> 13 zeros, 12 ones.
    """
    bs = tuple(int(b) for b in boundaries)
    if any(not 0 < b < num_frames for b in bs) or list(bs) != sorted(set(bs)):
        raise ValueError(f"view boundaries {bs} must be strictly increasing within (0, {num_frames})")
    t = jnp.arange(num_frames)
    return jnp.sum(t[:, None] >= jnp.asarray(bs, jnp.int32)[None, :], axis=1) if bs else jnp.zeros(num_frames, jnp.int32)


def per_frame_views(per_view, num_frames: int, boundaries: Sequence[int]):
    """per_view (B, V, ...) -> (B, T, ...): frame t takes view ``view_of_frame(T, boundaries)[t]``."""
    v = len(tuple(boundaries)) + 1
    if per_view.shape[1] != v:
        raise ValueError(f"per_frame_views: {len(tuple(boundaries))} boundaries need {v} views, got {per_view.shape[1]}")
    return jnp.take(per_view, view_of_frame(num_frames, boundaries), axis=1)


def stereo_conditioning(view1, view2, num_frames: int = 25, split: int = 13):
    """Stereo packing of any per-view conditioning (latents (B, h, w, C) or tokens (B, L, D)).

    Returns (B, T, ...): frames ``[0, split)`` get ``view1``, frames ``[split, T)`` get ``view2``.
    """
    if view1.shape != view2.shape:
        raise ValueError(f"stereo_conditioning: view shapes differ, {view1.shape} vs {view2.shape}")
    return per_frame_views(jnp.stack([view1, view2], axis=1), num_frames, (split,))


def noise_augment(key, frames, cond_aug: float):
    """``frames + cond_aug * N(0, 1)`` (pixel space, before the VAE; sgm ``cond_frames``)."""
    return frames + cond_aug * jax.random.normal(key, frames.shape, frames.dtype)


def conditioning_dropout(key, cond: Conditioning, rate_context: float = 0.1, rate_concat: float = 0.1) -> Conditioning:
    """Zero the context and the concat latent independently per clip (CFG training)."""
    b = cond.concat.shape[0]
    kc, kl = jax.random.split(key)
    keep_ctx = jax.random.bernoulli(kc, 1.0 - rate_context, (b,)).astype(cond.context.dtype)
    keep_cat = jax.random.bernoulli(kl, 1.0 - rate_concat, (b,)).astype(cond.concat.dtype)
    return Conditioning(
        concat=cond.concat * _bcast(keep_cat, cond.concat.ndim),
        context=cond.context * _bcast(keep_ctx, cond.context.ndim),
        added_time_ids=cond.added_time_ids,
    )


def unconditional(cond: Conditioning) -> Conditioning:
    """The unconditional branch of CFG: zero image embedding and zero concat latent (SVD)."""
    return Conditioning(jnp.zeros_like(cond.concat), jnp.zeros_like(cond.context), cond.added_time_ids)


def added_time_ids(batch: int, fps_id, motion_bucket_id, cond_aug) -> jax.Array:
    """(B, 3) micro-conditioning ``(fps_id, motion_bucket_id, cond_aug)``.

    ``fps_id`` is what the UNet sees; diffusers' pipeline argument ``fps`` is ``fps_id + 1``.
    """
    row = jnp.stack([jnp.asarray(v, jnp.float32).reshape(()) for v in (fps_id, motion_bucket_id, cond_aug)])
    return jnp.broadcast_to(row, (batch, 3))
