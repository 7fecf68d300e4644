"""Deterministic Euler EDM sampler with Karras sigmas and classifier-free guidance.

Same algorithm as sgm ``EulerEDMSampler`` (s_churn = 0) with ``EDMDiscretization`` and as
diffusers ``EulerDiscreteScheduler`` configured like SVD (``use_karras_sigmas=True``,
``prediction_type="v_prediction"``, ``timestep_type="continuous"``, sigma_min 0.002,
sigma_max 700, final sigma 0):

    sigma_i = (sigma_max^(1/rho) + i / (N - 1) * (sigma_min^(1/rho) - sigma_max^(1/rho)))^rho,
    i = 0..N-1, then sigma_N = 0
    x_0 = noise * sqrt(1 + sigma_0^2)
    x_{i+1} = x_i + (x_i - D(x_i; sigma_i)) / sigma_i * (sigma_{i+1} - sigma_i)

The loop is one ``jax.lax.scan`` (no host round trips). Guidance (on the denoised output,
equivalent to guiding the v-prediction since D is affine in it):

* ``1.0`` / ``None``: the conditional model only -- **no unconditional pass is traced**
  (decided in Python from the static guidance value);
* a float ``g`` != 1: constant CFG ``D_u + g (D_c - D_u)`` (the released Dreamitate code: 2.0);
* ``(min, max)`` or :class:`LinearGuidance`: per-frame scale ``linspace(min, max, T)``
  (sgm ``LinearPredictionGuider``, diffusers' SVD ``min/max_guidance_scale``).

With guidance the conditional and unconditional branches run as one batched call (2B).
"""

from __future__ import annotations

import dataclasses
from typing import Union

import jax
import jax.numpy as jnp
import numpy as np

from .edm import ApplyFn, Conditioning, denoise, unconditional

__all__ = [
    "karras_sigmas",
    "LinearGuidance",
    "ConstantGuidance",
    "as_guidance",
    "needs_unconditional",
    "guidance_scales",
    "sample",
]


def karras_sigmas(num_steps: int = 30, sigma_min: float = 0.002, sigma_max: float = 700.0, rho: float = 7.0) -> np.ndarray:
    """(num_steps + 1,) float32 Karras et al. noise levels, decreasing, with a trailing 0."""
    if num_steps < 1:
        raise ValueError(f"karras_sigmas: num_steps must be >= 1, got {num_steps}")
    if not 0 < sigma_min < sigma_max:
        raise ValueError(f"karras_sigmas: need 0 < sigma_min < sigma_max, got {sigma_min}, {sigma_max}")
    ramp = np.linspace(0.0, 1.0, num_steps)
    lo, hi = sigma_min ** (1.0 / rho), sigma_max ** (1.0 / rho)
    s = (hi + ramp * (lo - hi)) ** rho
    return np.concatenate([s, [0.0]]).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class ConstantGuidance:
    scale: float = 1.0


@dataclasses.dataclass(frozen=True)
class LinearGuidance:
    """Per-frame scale ``linspace(min_scale, max_scale, T)`` (SVD default 1.0 -> 3.0)."""

    min_scale: float = 1.0
    max_scale: float = 3.0


Guidance = Union[None, float, int, tuple, ConstantGuidance, LinearGuidance]


def as_guidance(g: Guidance):
    if g is None:
        return ConstantGuidance(1.0)
    if isinstance(g, (ConstantGuidance, LinearGuidance)):
        return g
    if isinstance(g, (int, float)):
        return ConstantGuidance(float(g))
    if isinstance(g, tuple) and len(g) == 2:
        return LinearGuidance(float(g[0]), float(g[1]))
    raise ValueError(f"guidance must be None, a float, (min, max) or a Guidance object, got {g!r}")


def needs_unconditional(g: Guidance) -> bool:
    """Static: does this guidance need the unconditional branch at all?"""
    g = as_guidance(g)
    if isinstance(g, ConstantGuidance):
        return g.scale != 1.0
    return not (g.min_scale == 1.0 and g.max_scale == 1.0)


def guidance_scales(g: Guidance, num_frames: int) -> np.ndarray:
    """(T,) float32 per-frame guidance scale."""
    g = as_guidance(g)
    if isinstance(g, ConstantGuidance):
        return np.full((num_frames,), g.scale, np.float32)
    return np.linspace(g.min_scale, g.max_scale, num_frames).astype(np.float32)


def _cat_cond(c: Conditioning, u: Conditioning) -> Conditioning:
    return Conditioning(*(jnp.concatenate([a, b], axis=0) for a, b in zip(u, c)))


def sample(
    apply_fn: ApplyFn,
    params,
    noise,
    cond: Conditioning,
    *,
    num_steps: int = 30,
    guidance: Guidance = 1.0,
    uncond: Conditioning | None = None,
    sigma_min: float = 0.002,
    sigma_max: float = 700.0,
    rho: float = 7.0,
    sigmas=None,
    return_trajectory: bool = False,
):
    """Euler EDM sampling.

    noise: (B, T, h, w, C) standard normal; cond: :class:`Conditioning` (per-frame context
    (B, T, L, D) makes each frame follow its view); uncond: the unconditional branch
    (default :func:`unconditional` of ``cond``: zero embedding and concat latent).
    ``sigmas`` overrides the Karras schedule ((N + 1,) ending in 0).
    Returns the scaled clean latents (B, T, h, w, C) float32, or with ``return_trajectory``
    ``(x_final, xs)`` where ``xs`` (N, B, T, h, w, C) holds the sample after every step.
    """
    if sigmas is None:
        sig = karras_sigmas(num_steps, sigma_min, sigma_max, rho)
    else:
        sig = np.asarray(sigmas, np.float32)
        if sig.ndim != 1 or sig.shape[0] < 2:
            raise ValueError(f"sample: sigmas must be (N + 1,), got shape {sig.shape}")
    sig = jnp.asarray(sig)
    b, t = noise.shape[:2]
    x = noise.astype(jnp.float32) * jnp.sqrt(1.0 + sig[0] ** 2)
    use_cfg = needs_unconditional(guidance)  # static Python branch
    if use_cfg:
        scale = jnp.asarray(guidance_scales(guidance, t)).reshape(1, t, 1, 1, 1)
        both = _cat_cond(cond, unconditional(cond) if uncond is None else uncond)

        def d_fn(xx, s):
            d = denoise(apply_fn, params, jnp.concatenate([xx, xx], axis=0), s, both)
            d_u, d_c = d[:b], d[b:]
            return d_u + scale * (d_c - d_u)

    else:

        def d_fn(xx, s):
            return denoise(apply_fn, params, xx, s, cond)

    def step(xx, s_pair):
        s, s_next = s_pair[0], s_pair[1]
        d = d_fn(xx, s)
        xx = xx + (xx - d) / s * (s_next - s)
        return xx, (xx if return_trajectory else None)

    pairs = jnp.stack([sig[:-1], sig[1:]], axis=1)
    x, xs = jax.lax.scan(step, x, pairs)
    return (x, xs) if return_trajectory else x
