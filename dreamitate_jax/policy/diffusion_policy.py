"""The paper's baseline: a CNN Diffusion Policy (Chi et al., RSS 2023) on the stereo pair.

Dreamitate (Section 4 and Appendix "Diffusion Policy Baseline") compares against a CNN-based
Diffusion Policy with two ImageNet-pretrained ResNet-18 image encoders, one per camera, on
384x224 inputs, trained on the same demonstrations (the tool trajectories tracked in them) to
predict the next 12 tool poses open loop, as the video model does. For sweeping the paper
removes the encoders' final pooling. This module is that policy in Flax, as pure functions
around two modules:

* :class:`ResNet18` -- torchvision's ``resnet18`` without its ``fc`` layer, every BatchNorm
  replaced by a GroupNorm of ``channels // 16`` groups (the Diffusion Policy recipe
  ``replace_bn_with_gn``; EMA and BatchNorm do not mix). ``pool="avg"`` gives the 512-d
  global average; ``pool="none"`` flattens the last feature map in torch's (C, H, W) order
  (the paper's sweeping variant). Param names mirror torchvision's (``layer2_0/downsample_0``)
  so a torchvision ``state_dict`` converts by rename + transpose (:func:`convert_resnet_state_dict`).
* :class:`ConditionalUnet1D` -- the temporal 1-D conv UNet over the action sequence, FiLM
  conditioned on the diffusion-step embedding concatenated with the observation features
  (per-channel scale and bias, ``cond_predict_scale``). Param names mirror the original
  module's (``down_modules_0_0/blocks_0/block_0``); :func:`convert_unet1d_state_dict` reads
  the original layout and LeRobot's port of it.
* the noise schedule: DDPM training with the ``squaredcos_cap_v2`` betas over 100 steps and
  epsilon prediction; deterministic DDIM sampling (eta 0, ``set_alpha_to_one``, "leading"
  timesteps, the predicted sample clipped to [-1, 1]) as diffusers' ``DDIMScheduler`` does it,
  jitted as one ``lax.scan``.

Actions: per future frame and tool, the tool pose in the camera-1 frame as position (m) and the
6-D rotation (first two columns), ``9 K`` numbers (:func:`encode_poses`), min-max normalised
to [-1, 1] per dimension from the training set (:class:`Normalizer`, the ``limits`` mode of the
original). Observations: the two camera images at model resolution, random-cropped
(``crop_frac``) while training and centre-cropped at inference, ImageNet-normalised.

:class:`DiffusionPolicy` has the interface of :class:`~dreamitate_jax.policy.dreamitate.DreamitatePolicy`
(``act`` / ``act_many`` -> :class:`~dreamitate_jax.policy.dreamitate.ActionPlan`, the same
plausibility checks), so the evaluation harness runs either. Its plans carry no video: the
baseline dreams none.

Defaults follow the original's real-robot image config (``train_diffusion_unet_real_image``):
down dims (512, 1024, 2048), kernel 5, 8 groups, a 128-d step embedding, AdamW lr 1e-4,
betas (0.95, 0.999), weight decay 1e-6, cosine schedule with 500 warm-up steps, EMA with
power 0.75 up to 0.9999, 100 DDIM inference steps.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import geometry as geo

__all__ = [
    "DPConfig", "ResNet18", "ConditionalUnet1D", "DiffusionPolicyNet", "Normalizer",
    "squaredcos_betas", "alphas_cumprod", "add_noise", "ddim_timesteps", "ddim_step", "ddim_sample",
    "encode_poses", "decode_poses", "preprocess_images", "init_params", "DPTrainState", "lr_schedule", "make_optimizer",
    "init_train_state", "ema_decay", "loss_fn", "train_step", "predict_actions",
    "convert_resnet_state_dict", "convert_unet1d_state_dict", "save_policy", "load_policy", "DiffusionPolicy",
    "IMAGENET_MEAN", "IMAGENET_STD",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
POSE_DIM = 9  # position (3) + 6-D rotation (6) per tool


# ----------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class DPConfig:
    """Static settings of the baseline.

    width, height: the model's input size (the paper: 384x224); crop_frac: random crop
    (training) / centre crop (inference) as a fraction of each side; imagenet_norm: normalise
    with the ImageNet mean/std (pretrained encoders); resnet_widths: the four stages' channels
    (ResNet-18: 64..512); stem_width: channels of the 7x7 stem (ResNet-18: 64); pool: "avg" or
    "none" (flatten the last feature map; the paper's sweeping); horizon: predicted frames
    (12); n_tools: tools per frame (2 for bimanual rotation); down_dims, kernel_size, n_groups,
    step_embed_dim, film_scale: the 1-D UNet; num_train_timesteps, num_inference_steps,
    clip_sample: the schedule.
    """

    width: int = 384
    height: int = 224
    crop_frac: float = 0.9
    imagenet_norm: bool = True
    stem_width: int = 64
    resnet_widths: tuple = (64, 128, 256, 512)
    pool: str = "avg"
    horizon: int = 12
    n_tools: int = 1
    down_dims: tuple = (512, 1024, 2048)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 128
    film_scale: bool = True
    num_train_timesteps: int = 100
    num_inference_steps: int = 100
    clip_sample: bool = True

    def __post_init__(self):
        object.__setattr__(self, "resnet_widths", tuple(int(w) for w in self.resnet_widths))
        object.__setattr__(self, "down_dims", tuple(int(d) for d in self.down_dims))
        if self.pool not in ("avg", "none"):
            raise ValueError(f"DPConfig.pool: 'avg' or 'none', got {self.pool!r}")
        if len(self.resnet_widths) != 4:
            raise ValueError(f"DPConfig.resnet_widths: four stages, got {self.resnet_widths}")
        for c in (self.stem_width,) + self.resnet_widths:
            if c < 16 or c % (c // 16):
                raise ValueError(f"DPConfig: ResNet width {c} must be >= 16 and divisible by its {c // 16} "
                                 f"GroupNorm groups (channels // 16)")
        for d in self.down_dims:
            if d % self.n_groups:
                raise ValueError(f"DPConfig: UNet width {d} is not divisible by n_groups {self.n_groups}")
        f = 2 ** (len(self.down_dims) - 1)
        if self.horizon % f:
            raise ValueError(f"DPConfig.horizon {self.horizon} must be divisible by {f} "
                             f"(the UNet halves it {len(self.down_dims) - 1} times)")
        if not 0.0 < self.crop_frac <= 1.0:
            raise ValueError(f"DPConfig.crop_frac must be in (0, 1], got {self.crop_frac}")
        if not 0 < self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError(f"DPConfig: num_inference_steps {self.num_inference_steps} must be in "
                             f"[1, {self.num_train_timesteps}]")
        if self.n_tools < 1 or self.step_embed_dim % 2:
            raise ValueError("DPConfig: n_tools >= 1 and an even step_embed_dim are required")

    @property
    def action_dim(self) -> int:
        return POSE_DIM * self.n_tools

    @property
    def crop_size(self) -> tuple[int, int]:
        """(height, width) of the crop fed to the encoders."""
        return (max(1, int(round(self.height * self.crop_frac))), max(1, int(round(self.width * self.crop_frac))))

    @property
    def feature_dim(self) -> int:
        """Features of one camera."""
        if self.pool == "avg":
            return self.resnet_widths[-1]
        h, w = self.crop_size
        for _ in range(5):  # stem conv, max-pool, three strided stages
            h, w = (h + 1) // 2, (w + 1) // 2
        return self.resnet_widths[-1] * h * w

    @classmethod
    def small(cls, **kw) -> "DPConfig":
        """A small config for tests and CPU runs (same structure, fewer channels)."""
        base = dict(width=64, height=48, stem_width=16, resnet_widths=(16, 32, 32, 64), down_dims=(32, 64, 128),
                    step_embed_dim=32, num_inference_steps=10)
        base.update(kw)
        return cls(**base)

    def to_dict(self) -> dict:
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "config") -> "DPConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        extra = sorted(set(d) - names)
        if extra:
            raise ValueError(f"{source}: unknown DPConfig field(s) {extra}")
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})


# ----------------------------------------------------------------------------- networks


def _mish(x):
    return x * jnp.tanh(jax.nn.softplus(x))


def _gn(name: str, channels: int, groups: Optional[int] = None):
    # torch's GroupNorm eps (1e-5); the ResNet's groups are channels // 16 (replace_bn_with_gn)
    return nn.GroupNorm(num_groups=groups or channels // 16, epsilon=1e-5, name=name)


class _BasicBlock(nn.Module):
    features: int
    stride: int
    downsample: bool

    @nn.compact
    def __call__(self, x):
        s = (self.stride, self.stride)
        y = nn.Conv(self.features, (3, 3), s, padding=((1, 1), (1, 1)), use_bias=False, name="conv1")(x)
        y = nn.relu(_gn("bn1", self.features)(y))
        y = nn.Conv(self.features, (3, 3), padding=((1, 1), (1, 1)), use_bias=False, name="conv2")(y)
        y = _gn("bn2", self.features)(y)
        if self.downsample:
            x = nn.Conv(self.features, (1, 1), s, padding=((0, 0), (0, 0)), use_bias=False, name="downsample_0")(x)
            x = _gn("downsample_1", self.features)(x)
        return nn.relu(x + y)


class ResNet18(nn.Module):
    """ResNet-18 trunk with GroupNorm. ``x (N, H, W, 3)`` normalised -> ``(N, F)`` features."""

    stem_width: int = 64
    widths: tuple = (64, 128, 256, 512)
    pool: str = "avg"

    @nn.compact
    def __call__(self, x):
        x = nn.Conv(self.stem_width, (7, 7), (2, 2), padding=((3, 3), (3, 3)), use_bias=False, name="conv1")(x)
        x = nn.relu(_gn("bn1", self.stem_width)(x))
        x = nn.max_pool(x, (3, 3), (2, 2), padding=((1, 1), (1, 1)))
        cin = self.stem_width
        for i, c in enumerate(self.widths):
            for j in range(2):
                stride = 2 if (i > 0 and j == 0) else 1
                x = _BasicBlock(c, stride, j == 0 and (stride != 1 or cin != c), name=f"layer{i + 1}_{j}")(x)
                cin = c
        if self.pool == "avg":
            return jnp.mean(x, axis=(1, 2))
        return jnp.transpose(x, (0, 3, 1, 2)).reshape(x.shape[0], -1)  # torch's flatten order (C, H, W)


def _sinusoidal(t, dim: int):
    half = dim // 2
    freqs = jnp.exp(jnp.arange(half, dtype=jnp.float32) * -(math.log(10000.0) / (half - 1)))
    e = jnp.asarray(t, jnp.float32)[:, None] * freqs[None]
    return jnp.concatenate([jnp.sin(e), jnp.cos(e)], -1)


class _Conv1dBlock(nn.Module):
    features: int
    kernel_size: int
    groups: int

    @nn.compact
    def __call__(self, x):
        p = self.kernel_size // 2
        x = nn.Conv(self.features, (self.kernel_size,), padding=((p, p),), name="block_0")(x)
        return _mish(_gn("block_1", self.features, self.groups)(x))


class _CondResBlock1D(nn.Module):
    features: int
    kernel_size: int
    groups: int
    film_scale: bool

    @nn.compact
    def __call__(self, x, cond):
        out = _Conv1dBlock(self.features, self.kernel_size, self.groups, name="blocks_0")(x)
        e = nn.Dense(self.features * (2 if self.film_scale else 1), name="cond_encoder_1")(_mish(cond))[:, None, :]
        out = e[..., :self.features] * out + e[..., self.features:] if self.film_scale else out + e
        out = _Conv1dBlock(self.features, self.kernel_size, self.groups, name="blocks_1")(out)
        res = x if x.shape[-1] == self.features else nn.Conv(self.features, (1,), name="residual_conv")(x)
        return out + res


class _Downsample1D(nn.Module):
    features: int

    @nn.compact
    def __call__(self, x):
        return nn.Conv(self.features, (3,), (2,), padding=((1, 1),), name="conv")(x)


class _ConvTranspose1D(nn.Module):
    """torch's ``ConvTranspose1d(c, c, 4, 2, 1)`` (doubles the length). The kernel is kept in the
    layout ``torch_to_flax_kernel`` gives a rank-3 torch weight: ``(k, out, in)`` from ``(in, out, k)``."""

    features: int
    kernel_size: int = 4
    stride: int = 2
    padding: int = 1

    @nn.compact
    def __call__(self, x):
        cin = x.shape[-1]
        k = self.param("kernel", nn.initializers.lecun_normal(in_axis=2, out_axis=1),
                       (self.kernel_size, self.features, cin))
        b = self.param("bias", nn.initializers.zeros, (self.features,))
        rhs = jnp.transpose(k[::-1], (0, 2, 1)).astype(x.dtype)  # (k, in, out), flipped
        q = self.kernel_size - 1 - self.padding
        y = jax.lax.conv_general_dilated(x, rhs, (1,), [(q, q)], lhs_dilation=(self.stride,),
                                         dimension_numbers=("NWC", "WIO", "NWC"))
        return y + b


class _Upsample1D(nn.Module):
    features: int

    @nn.compact
    def __call__(self, x):
        return _ConvTranspose1D(self.features, name="conv")(x)


class ConditionalUnet1D(nn.Module):
    """``x (B, T, D)``, integer diffusion steps ``t (B,)``, ``global_cond (B, G)`` -> ``(B, T, D)``."""

    input_dim: int
    down_dims: tuple = (512, 1024, 2048)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 128
    film_scale: bool = True

    @nn.compact
    def __call__(self, x, t, global_cond):
        e = _sinusoidal(t, self.step_embed_dim)
        e = nn.Dense(self.step_embed_dim * 4, name="diffusion_step_encoder_1")(e)
        e = nn.Dense(self.step_embed_dim, name="diffusion_step_encoder_3")(_mish(e))
        cond = jnp.concatenate([e, global_cond.astype(e.dtype)], -1)
        block = lambda c, name: _CondResBlock1D(c, self.kernel_size, self.n_groups, self.film_scale, name=name)
        dims = list(self.down_dims)
        skips = []
        for i, c in enumerate(dims):
            x = block(c, f"down_modules_{i}_0")(x, cond)
            x = block(c, f"down_modules_{i}_1")(x, cond)
            skips.append(x)
            if i < len(dims) - 1:
                x = _Downsample1D(c, name=f"down_modules_{i}_2")(x)
        x = block(dims[-1], "mid_modules_0")(x, cond)
        x = block(dims[-1], "mid_modules_1")(x, cond)
        # the decoder upsamples after each of its len(dims) - 1 stages (as the original does), so the
        # sequence comes back to T and the first encoder stage's features are not used as a skip
        for i, c in enumerate(reversed(dims[:-1])):
            x = jnp.concatenate([x, skips.pop()], -1)
            x = block(c, f"up_modules_{i}_0")(x, cond)
            x = block(c, f"up_modules_{i}_1")(x, cond)
            x = _Upsample1D(c, name=f"up_modules_{i}_2")(x)
        x = _Conv1dBlock(dims[0], self.kernel_size, self.n_groups, name="final_conv_0")(x)
        return nn.Conv(self.input_dim, (1,), name="final_conv_1")(x)


class DiffusionPolicyNet(nn.Module):
    """Two camera encoders (``cam1``, ``cam2``; not shared) and the UNet (``unet``)."""

    cfg: DPConfig

    def setup(self):
        c = self.cfg
        self.cam1 = ResNet18(c.stem_width, c.resnet_widths, c.pool)
        self.cam2 = ResNet18(c.stem_width, c.resnet_widths, c.pool)
        self.unet = ConditionalUnet1D(c.action_dim, c.down_dims, c.kernel_size, c.n_groups, c.step_embed_dim,
                                      c.film_scale)

    def encode(self, images):
        """``images (B, 2, h, w, 3)`` preprocessed (:func:`preprocess_images`) -> ``(B, 2 F)``."""
        return jnp.concatenate([self.cam1(images[:, 0]), self.cam2(images[:, 1])], -1)

    def denoise(self, x, t, global_cond):
        return self.unet(x, t, global_cond)

    def __call__(self, images, x, t):
        return self.denoise(x, t, self.encode(images))


# ----------------------------------------------------------------------------- schedule


def squaredcos_betas(T: int, max_beta: float = 0.999) -> np.ndarray:
    """The ``squaredcos_cap_v2`` betas (Nichol & Dhariwal's cosine schedule, capped), ``(T,)`` float32."""
    ab = lambda s: math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2
    return np.array([min(1.0 - ab((i + 1) / T) / ab(i / T), max_beta) for i in range(T)], np.float32)


def alphas_cumprod(T: int) -> np.ndarray:
    """``prod(1 - beta)`` per step, ``(T,)`` float32 (accumulated in float32, as diffusers does)."""
    return np.cumprod(1.0 - squaredcos_betas(T), dtype=np.float32)


def add_noise(x0, eps, t, ac):
    """Forward diffusion ``sqrt(ac_t) x0 + sqrt(1 - ac_t) eps``; ``t (B,)`` int, ``x0, eps (B, ...)``."""
    a = jnp.asarray(ac)[t].reshape((-1,) + (1,) * (x0.ndim - 1))
    return jnp.sqrt(a) * x0 + jnp.sqrt(1.0 - a) * eps


def ddim_timesteps(num_train: int, num_inference: int) -> np.ndarray:
    """diffusers' "leading" spacing: ``arange(n) * (T // n)`` reversed, steps_offset 0."""
    return (np.arange(num_inference) * (num_train // num_inference))[::-1].astype(np.int32)


def ddim_step(eps, t, x, ac, num_train: int, num_inference: int, clip_sample: bool = True):
    """One deterministic DDIM step (eta 0, ``set_alpha_to_one``) from step ``t`` (a scalar)."""
    ac = jnp.asarray(ac)
    prev = t - num_train // num_inference
    a_t = ac[t]
    a_prev = jnp.where(prev >= 0, ac[jnp.maximum(prev, 0)], 1.0)
    x0 = (x - jnp.sqrt(1.0 - a_t) * eps) / jnp.sqrt(a_t)
    if clip_sample:
        x0 = jnp.clip(x0, -1.0, 1.0)
    return jnp.sqrt(a_prev) * x0 + jnp.sqrt(1.0 - a_prev) * eps


def ddim_sample(eps_fn: Callable, noise, cfg: DPConfig):
    """Run the sampler from ``noise (B, T, D)``; ``eps_fn(x, t (B,)) -> eps``. One ``lax.scan``."""
    ac = jnp.asarray(alphas_cumprod(cfg.num_train_timesteps))
    ts = jnp.asarray(ddim_timesteps(cfg.num_train_timesteps, cfg.num_inference_steps))

    def body(x, t):
        eps = eps_fn(x, jnp.full((x.shape[0],), t, jnp.int32))
        return ddim_step(eps, t, x, ac, cfg.num_train_timesteps, cfg.num_inference_steps, cfg.clip_sample), None

    x, _ = jax.lax.scan(body, noise, ts)
    return x


# ----------------------------------------------------------------------------- data transforms


def encode_poses(T_cam1_tool):
    """``(..., T, K, 4, 4)`` tool poses (camera 1) -> ``(..., T, 9 K)`` actions: per tool the
    position (m) then the 6-D rotation."""
    T = jnp.asarray(T_cam1_tool)
    a = jnp.concatenate([T[..., :3, 3], geo.matrix_to_rot6d(T[..., :3, :3])], -1)
    return a.reshape(a.shape[:-2] + (-1,))


def decode_poses(actions, n_tools: int = 1):
    """Inverse of :func:`encode_poses` (rotations re-orthonormalised): ``(..., T, 9 K)`` -> ``(..., T, K, 4, 4)``."""
    a = jnp.asarray(actions)
    a = a.reshape(a.shape[:-1] + (n_tools, POSE_DIM))
    return geo.make_pose(geo.rot6d_to_matrix(a[..., 3:]), a[..., :3])


class Normalizer(NamedTuple):
    """Per-dimension min-max map of actions to [-1, 1] (``lo``, ``hi``: ``(D,)``). A dimension whose
    range is below ``1e-4`` is only centred (the original's ``limits`` mode)."""

    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def fit(cls, actions) -> "Normalizer":
        a = np.asarray(actions, np.float64).reshape(-1, np.shape(actions)[-1])
        if not np.all(np.isfinite(a)):
            raise ValueError("Normalizer.fit: the training actions hold non-finite values")
        return cls(a.min(0).astype(np.float32), a.max(0).astype(np.float32))

    def _scale_offset(self):
        lo, hi = jnp.asarray(self.lo), jnp.asarray(self.hi)
        rng = hi - lo
        small = rng < 1e-4
        scale = jnp.where(small, 1.0, 2.0 / jnp.where(small, 1.0, rng))
        offset = jnp.where(small, -lo, -1.0 - scale * lo)
        return scale, offset

    def normalize(self, a):
        s, o = self._scale_offset()
        return a * s + o

    def unnormalize(self, a):
        s, o = self._scale_offset()
        return (a - o) / s


def preprocess_images(images, cfg: DPConfig, key=None):
    """``(B, 2, H, W, 3)`` uint8 at model size -> float32 crops ``(B, 2, h, w, 3)``: random crops
    (one per image) given ``key``, else the centre crop; scaled to [0, 1], ImageNet-normalised."""
    x = jnp.asarray(images)
    B, V, H, W, _ = x.shape
    if (W, H) != (cfg.width, cfg.height):
        raise ValueError(f"preprocess_images: images are {W}x{H}, the policy expects {cfg.width}x{cfg.height}")
    ch, cw = cfg.crop_size
    x = x.astype(jnp.float32) / 255.0
    if key is None:
        y0, x0 = (H - ch) // 2, (W - cw) // 2
        x = x[:, :, y0:y0 + ch, x0:x0 + cw]
    else:
        ky, kx = jax.random.split(key)
        ys = jax.random.randint(ky, (B, V), 0, H - ch + 1)
        xs = jax.random.randint(kx, (B, V), 0, W - cw + 1)
        crop = lambda im, y, xx: jax.lax.dynamic_slice(im, (y, xx, 0), (ch, cw, 3))
        x = jax.vmap(jax.vmap(crop))(x, ys, xs)
    if cfg.imagenet_norm:
        x = (x - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)
    return x


# ----------------------------------------------------------------------------- training


class DPTrainState(NamedTuple):
    step: jnp.ndarray
    params: Any
    opt_state: Any
    ema_params: Any


def init_params(cfg: DPConfig, key) -> dict:
    ch, cw = cfg.crop_size
    net = DiffusionPolicyNet(cfg)
    ims = jnp.zeros((1, 2, ch, cw, 3), jnp.float32)
    x = jnp.zeros((1, cfg.horizon, cfg.action_dim), jnp.float32)
    return net.init(key, ims, x, jnp.zeros((1,), jnp.int32))["params"]


def lr_schedule(lr: float, total_steps: int, warmup_steps: int) -> optax.Schedule:
    """Linear warm-up from 0, then cosine decay to 0 at ``total_steps``."""
    return optax.warmup_cosine_decay_schedule(0.0, lr, max(warmup_steps, 1), max(total_steps, warmup_steps + 1), 0.0)


def make_optimizer(lr: float = 1e-4, total_steps: int = 100_000, warmup_steps: int = 500,
                   weight_decay: float = 1e-6, b1: float = 0.95, b2: float = 0.999) -> optax.GradientTransformation:
    """AdamW on :func:`lr_schedule` (the original's recipe)."""
    return optax.adamw(lr_schedule(lr, total_steps, warmup_steps), b1=b1, b2=b2, eps=1e-8, weight_decay=weight_decay)


def init_train_state(cfg: DPConfig, key, tx: optax.GradientTransformation, params=None) -> DPTrainState:
    params = jax.jit(init_params, static_argnums=0)(cfg, key) if params is None else params
    # the EMA copy gets its own buffers (a jitted step may donate the state)
    return DPTrainState(jnp.zeros((), jnp.int32), params, tx.init(params), jax.tree.map(jnp.array, params))


def ema_decay(step, power: float = 0.75, inv_gamma: float = 1.0, max_value: float = 0.9999, min_value: float = 0.0):
    """The original EMA's decay at optimisation step ``step`` (0 at the first update, so the
    average starts at the params): ``1 - (1 + (step - 1) / inv_gamma) ** -power``, clamped."""
    s = jnp.asarray(step, jnp.float32) - 1.0
    d = 1.0 - (1.0 + s / inv_gamma) ** (-power)
    return jnp.where(s <= 0, 0.0, jnp.clip(d, min_value, max_value))


def loss_fn(params, cfg: DPConfig, images, actions, key):
    """Epsilon-prediction MSE. ``images (B, 2, H, W, 3)`` uint8, ``actions (B, T, D)`` normalised."""
    net = DiffusionPolicyNet(cfg)
    kc, kn, kt = jax.random.split(key, 3)
    ims = preprocess_images(images, cfg, kc)
    eps = jax.random.normal(kn, actions.shape, jnp.float32)
    t = jax.random.randint(kt, (actions.shape[0],), 0, cfg.num_train_timesteps)
    ac = alphas_cumprod(cfg.num_train_timesteps)
    pred = net.apply({"params": params}, ims, add_noise(actions, eps, t, ac), t)
    return jnp.mean((pred - eps) ** 2)


def train_step(state: DPTrainState, batch: Mapping[str, Any], key, *, cfg: DPConfig,
               tx: optax.GradientTransformation, ema: bool = True):
    """One optimisation step: ``batch`` holds ``images (B, 2, H, W, 3)`` uint8 and normalised
    ``actions (B, T, D)``. Pure; jit with ``cfg`` / ``tx`` / ``ema`` bound (e.g. ``functools.partial``)."""
    loss, grads = jax.value_and_grad(loss_fn)(state.params, cfg, batch["images"], batch["actions"], key)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    if ema:
        d = ema_decay(state.step)
        ema_params = jax.tree.map(lambda e, p: d * e + (1.0 - d) * p, state.ema_params, params)
    else:
        ema_params = params
    metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads)}
    return DPTrainState(state.step + 1, params, opt_state, ema_params), metrics


def predict_actions(params, cfg: DPConfig, images, key):
    """Sample normalised action sequences ``(B, T, D)`` for ``images (B, 2, H, W, 3)`` uint8."""
    net = DiffusionPolicyNet(cfg)
    cond = net.apply({"params": params}, preprocess_images(images, cfg), method=DiffusionPolicyNet.encode)
    noise = jax.random.normal(key, (images.shape[0], cfg.horizon, cfg.action_dim), jnp.float32)
    eps_fn = lambda x, t: net.apply({"params": params}, x, t, cond, method=DiffusionPolicyNet.denoise)
    return ddim_sample(eps_fn, noise, cfg)


# ----------------------------------------------------------------------------- torch checkpoints


def _torch_path(key: str) -> tuple[str, ...]:
    from ..video.weights import torch_key_to_flax_path

    return torch_key_to_flax_path(key)


def convert_resnet_state_dict(state_dict: Mapping[str, np.ndarray], cfg: DPConfig, source: str = "resnet") -> dict:
    """A torchvision ``resnet18`` state dict -> our :class:`ResNet18` params.

    With BatchNorm statistics in the file (``*.running_mean``: an ImageNet checkpoint), the
    convolutions are taken and every norm starts fresh (scale 1, bias 0), as the original's
    ``replace_bn_with_gn`` does after loading; without them (a GroupNorm checkpoint), the norms'
    ``weight`` / ``bias`` are its GroupNorm affine params. ``fc.*`` is dropped."""
    from ..video.weights import convert_state_dict

    has_bn_stats = any(k.endswith("running_mean") for k in state_dict)
    tmpl = jax.eval_shape(lambda: ResNet18(cfg.stem_width, cfg.resnet_widths, cfg.pool).init(
        jax.random.PRNGKey(0), jnp.zeros((1,) + cfg.crop_size + (3,)))["params"])

    def is_norm(k):
        parts = k.split(".")
        return len(parts) >= 2 and (parts[-2].startswith("bn") or (parts[-3:-1] == ["downsample", "1"]))

    def ignore(k):
        return (k.startswith("fc.") or k.endswith(("running_mean", "running_var", "num_batches_tracked"))
                or (has_bn_stats and is_norm(k)))

    out = convert_state_dict(state_dict, _drop_norms(tmpl) if has_bn_stats else tmpl, ignore=ignore, source=source)
    return _with_fresh_norms(tmpl, out) if has_bn_stats else out


def _drop_norms(tmpl):
    return {k: _drop_norms(v) if isinstance(v, Mapping) else v for k, v in tmpl.items()
            if not (isinstance(v, Mapping) and (k.startswith("bn") or k == "downsample_1"))}


def _with_fresh_norms(tmpl, loaded):
    """``loaded`` (no norm params) completed from ``tmpl`` with GroupNorms at scale 1, bias 0."""
    out = {}
    for k, v in tmpl.items():
        if isinstance(v, Mapping):
            out[k] = _with_fresh_norms(v, loaded.get(k, {}))
        else:
            out[k] = loaded[k] if k in loaded else (np.ones if k == "scale" else np.zeros)(v.shape, np.float32)
    return out


def convert_unet1d_state_dict(state_dict: Mapping[str, np.ndarray], cfg: DPConfig, source: str = "unet") -> dict:
    """A ``ConditionalUnet1D`` state dict (the original's keys, or LeRobot's port:
    ``conv1``/``conv2`` for ``blocks.0``/``blocks.1`` and bare down/up-sampling convolutions)
    -> our :class:`ConditionalUnet1D` params."""
    from ..video.weights import convert_state_dict

    tmpl = jax.eval_shape(lambda: ConditionalUnet1D(cfg.action_dim, cfg.down_dims, cfg.kernel_size, cfg.n_groups,
                                                    cfg.step_embed_dim, cfg.film_scale).init(
        jax.random.PRNGKey(0), jnp.zeros((1, cfg.horizon, cfg.action_dim)), jnp.zeros((1,), jnp.int32),
        jnp.zeros((1, 2 * cfg.feature_dim))))["params"]

    def rename(k: str):
        k = k.replace(".conv1.", ".blocks.0.").replace(".conv2.", ".blocks.1.")
        parts = k.split(".")
        # LeRobot: down_modules.i.2.weight (a bare Conv1d); the original: down_modules.i.2.conv.weight
        if len(parts) == 4 and parts[0] in ("down_modules", "up_modules") and parts[2] == "2":
            k = ".".join(parts[:3] + ["conv", parts[3]])
        return _torch_path(k)

    return convert_state_dict(state_dict, tmpl, rename=rename, source=source)


# ----------------------------------------------------------------------------- saving


def save_policy(path, cfg: DPConfig, params, normalizer: Normalizer, info: Optional[Mapping] = None) -> Path:
    """Write a policy folder atomically: ``config.json`` (the DPConfig, the normaliser, ``info``)
    and ``params.safetensors``."""
    from ..camera import atomic_write_folder
    from ..video.weights import save_params_safetensors

    def fill(tmp: Path) -> None:
        save_params_safetensors(jax.device_get(params), tmp / "params.safetensors")
        doc = dict(format="dreamitate_jax.diffusion_policy", version=1, config=cfg.to_dict(),
                   normalizer=dict(lo=np.asarray(normalizer.lo).tolist(), hi=np.asarray(normalizer.hi).tolist()),
                   info=dict(info or {}))
        (tmp / "config.json").write_text(json.dumps(doc, indent=1))

    return atomic_write_folder(path, fill)


def load_policy(path):
    """Read a folder written by :func:`save_policy` -> ``(DPConfig, params, Normalizer, info)``."""
    from ..video.weights import load_params_safetensors

    path = Path(path)
    cj = path / "config.json"
    if not cj.is_file() or not (path / "params.safetensors").is_file():
        raise ValueError(f"{path}: not a diffusion-policy folder (config.json and params.safetensors expected)")
    try:
        doc = json.loads(cj.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{cj}: not valid JSON ({e})") from None
    if doc.get("format") != "dreamitate_jax.diffusion_policy":
        raise ValueError(f"{cj}: format {doc.get('format')!r} is not 'dreamitate_jax.diffusion_policy'")
    cfg = DPConfig.from_dict(doc["config"], str(cj))
    nz = doc.get("normalizer", {})
    lo, hi = np.asarray(nz.get("lo", []), np.float32), np.asarray(nz.get("hi", []), np.float32)
    if lo.shape != (cfg.action_dim,) or hi.shape != (cfg.action_dim,) or not np.all(np.isfinite(lo)) \
            or not np.all(np.isfinite(hi)) or np.any(hi < lo):
        raise ValueError(f"{cj}: normalizer must hold finite lo <= hi of length {cfg.action_dim}")
    template = jax.eval_shape(lambda: init_params(cfg, jax.random.PRNGKey(0)))
    params = load_params_safetensors(path / "params.safetensors", template)
    return cfg, jax.tree.map(jnp.asarray, params), Normalizer(lo, hi), dict(doc.get("info", {}))


# ----------------------------------------------------------------------------- the policy


@dataclasses.dataclass(frozen=True, eq=False)
class DiffusionPolicy:
    """The baseline behind the :class:`~dreamitate_jax.policy.dreamitate.DreamitatePolicy` interface.

    ``cfg`` is a :class:`~dreamitate_jax.policy.dreamitate.PolicyConfig` (model size, tool, fps and
    the plan checks the harness reads), ``dp`` the network's :class:`DPConfig`."""

    cfg: Any
    dp: DPConfig
    params: Any
    normalizer: Normalizer

    @classmethod
    def from_parts(cls, dp: DPConfig, params, normalizer: Normalizer, tool: str = "pusher", fps: float = 6.0,
                   **policy_overrides) -> "DiffusionPolicy":
        from .dreamitate import PolicyConfig

        if len(tool.split("+")) != dp.n_tools:
            raise ValueError(f"DiffusionPolicy: the model predicts {dp.n_tools} tool(s), the task has "
                             f"{len(tool.split('+'))} ({tool!r})")
        kw = dict(width=dp.width, height=dp.height, tool=tool, fps=fps, num_steps=dp.num_inference_steps,
                  split=dp.horizon + 1, num_frames=2 * dp.horizon + 1, min_valid=dp.horizon)
        kw.update({k: v for k, v in policy_overrides.items() if v is not None})
        return cls(PolicyConfig(**kw), dp, params, normalizer)

    @classmethod
    def from_checkpoint(cls, path, tool: Optional[str] = None, **policy_overrides) -> "DiffusionPolicy":
        dp, params, nz, info = load_policy(path)
        return cls.from_parts(dp, params, nz, tool=tool or info.get("tool", "pusher"),
                              fps=float(info.get("fps", 6.0)), **policy_overrides)

    @property
    def name(self) -> str:
        return "diffusion_policy"

    def __post_init__(self):
        dp = self.dp

        def one(params, im, k):  # one sample: its noise depends on its own key only
            return predict_actions(params, dp, im[None], k)[0]

        object.__setattr__(self, "_sample", jax.jit(jax.vmap(one, in_axes=(None, 0, 0))))

    def prepare(self, obs):
        from .dreamitate import prepare_observation

        return prepare_observation(obs, (self.cfg.width, self.cfg.height))

    def predict(self, images, keys) -> np.ndarray:
        """``images (B, 2, h, w, 3)`` uint8 at model size, ``keys (B, 2)`` -> camera-1 tool poses
        ``(B, T, 4, 4)`` for one tool, ``(B, T, K, 4, 4)`` for K (one sample per key, in chunks of
        ``cfg.max_batch``)."""
        out = []
        K = self.dp.n_tools
        for s in range(0, len(images), self.cfg.max_batch):
            ims = jnp.asarray(images[s:s + self.cfg.max_batch])
            ks = jnp.asarray(keys[s:s + self.cfg.max_batch])
            a = self._sample(self.params, ims, ks)
            T = np.asarray(decode_poses(self.normalizer.unnormalize(a), K), np.float64)
            out.append(T[..., 0, :, :] if K == 1 else T)
        return np.concatenate(out, 0)

    def act_many(self, observations: Sequence, keys, samples: Optional[int] = None,
                 timings: Optional[dict] = None) -> list:
        """``samples`` plans per observation (sample ``s`` of observation ``i`` uses
        ``fold_in(keys[i], s)``), as :meth:`DreamitatePolicy.act_many`."""
        import time

        from ..sim import tools
        from .dreamitate import ActionPlan, PlanCheck, camera_to_world, check_plan

        S = self.cfg.samples if samples is None else int(samples)
        keys = np.asarray(keys)
        if keys.shape[0] != len(observations):
            raise ValueError(f"act_many: {len(observations)} observations but {keys.shape[0]} keys")
        prepped = [self.prepare(o) for o in observations]
        ims = np.stack([np.stack([p[0], p[1]]) for p in prepped for _ in range(S)])
        ks = np.stack([np.asarray(jax.random.fold_in(jnp.asarray(k), s)) for k in keys for s in range(S)])
        t0 = time.time()
        names = self.cfg.tools
        tool_axis = () if len(names) == 1 else (len(names),)
        T_c1 = self.predict(ims, ks).reshape((len(observations), S, self.dp.horizon) + tool_axis + (4, 4))
        plans = []

        def check(T_w, valid):  # every tool's trajectory (T, [K,] 4, 4) must pass
            per = T_w[:, None] if not tool_axis else T_w
            bad = [c.reason if len(names) == 1 else f"{n}: {c.reason}"
                   for k, n in enumerate(names)
                   for c in [check_plan(per[:, k], valid, self.cfg, tools.tool_spec(n).tip_points)] if not c.usable]
            return PlanCheck(not bad, "; ".join(bad))

        for (im1, im2, rig_m), Tc in zip(prepped, T_c1):
            T_w = np.asarray(camera_to_world(Tc, rig_m.T_world_cam1, self.cfg.T_flange_tool), np.float64)
            valid = np.ones(Tc.shape[:-2], bool)
            checks = [check(T_w[s], np.ones(self.dp.horizon, bool)) for s in range(S)]
            plans.append(ActionPlan(
                video=np.zeros((S, 0, self.cfg.height, self.cfg.width, 3), np.uint8), inputs=np.stack([im1, im2]),
                rig=rig_m, T_cam1_tool=Tc, T_world_tool=T_w, score=np.ones(Tc.shape[:-2], np.float32), valid=valid,
                usable=np.array([c.usable for c in checks]), reason=tuple(c.reason for c in checks), fps=self.cfg.fps))
        if timings is not None:
            timings["generate"] = timings.get("generate", 0.0) + (time.time() - t0)
        return plans

    def act(self, stereo_obs, key, samples: Optional[int] = None):
        return self.act_many([stereo_obs], np.asarray(key)[None], samples)[0]
