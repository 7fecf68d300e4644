"""The Stable Video Diffusion denoiser: a spatio-temporal UNet in flax.linen.

Mirrors diffusers' ``UNetSpatioTemporalConditionModel`` (= sgm's ``VideoUNet``): every
spatial ResBlock is followed by a temporal (3x1x1) ResBlock and the two are mixed by a
learned alpha; every spatial transformer block is followed by a temporal transformer block
(self-attention over frames, with a sinusoidal frame-index position embedding) mixed by a
learned alpha; the timestep embedding gets the micro-conditioning (fps_id, motion_bucket_id,
cond_aug; each a sinusoidal embedding) added to it.

Parameter names follow the diffusers module names so that a checkpoint converts by rename +
transpose (see ``dreamitate_jax.video.weights``): a diffusers key
``down_blocks.0.attentions.1.transformer_blocks.0.attn1.to_q.weight`` is the flax param
``down_blocks_0/attentions_1/transformer_blocks_0/attn1/to_q/kernel`` (list indices are
glued to the list name with ``_``; ``weight`` becomes ``kernel`` for Dense/Conv and
``scale`` for GroupNorm/LayerNorm; kernels are transposed to flax layout).

Layout: activations are ``(B, T, H, W, C)`` (NHWC frames) throughout; spatial layers fold
``B*T`` into their batch, temporal layers act along ``T``.

Cross-attention context
-----------------------
``context`` is either shared, ``(B, L, D)`` (diffusers' case: one image embedding for the
whole clip, broadcast to every frame), or per frame, ``(B, T, L, D)`` (Dreamitate's stereo
packing: each output frame attends to the embedding of its own camera view).

* Spatial transformer blocks: frame ``t`` cross-attends to ``context[:, t]``.
* Temporal transformer blocks (``UNetConfig.temporal_context``):

  - ``"first_frame"`` (default): every token cross-attends to the *first frame's* context
    ``context[:, 0]``. This is exactly what diffusers / sgm compute when given per-frame
    context (``TransformerSpatioTemporalModel`` takes ``time_context[::num_frames]``), i.e.
    what the released Dreamitate model was trained with.
  - ``"per_frame"``: the token of frame ``t`` cross-attends to ``context[:, t]``.

  With a shared context both modes equal diffusers exactly.

Speed: ``UNetConfig.dtype`` is the compute dtype (bf16 on GPU), params stay in
``param_dtype`` (fp32); GroupNorm / LayerNorm statistics and the small embedding MLPs run in
fp32; attention goes through ``jax.nn.dot_product_attention`` (cuDNN flash attention on GPU
with bf16/fp16, see ``attention_impl``); ``remat=True`` wraps every ResBlock and transformer
in ``nn.remat`` (gradient checkpointing) for training.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np
import flax.linen as nn

from .kernels import geglu_matmul, gelu_exact, temporal_attention

__all__ = [
    "UNetConfig",
    "SpatioTemporalUNet",
    "timestep_embedding",
    "init_params",
    "param_shapes",
    "count_params",
]

DOWN_CROSS = "CrossAttnDownBlockSpatioTemporal"
DOWN_PLAIN = "DownBlockSpatioTemporal"
UP_CROSS = "CrossAttnUpBlockSpatioTemporal"
UP_PLAIN = "UpBlockSpatioTemporal"
_DOWN_TYPES = (DOWN_CROSS, DOWN_PLAIN)
_UP_TYPES = (UP_CROSS, UP_PLAIN)
_TEMPORAL_CONTEXT_MODES = ("first_frame", "per_frame")
_ATTENTION_IMPLS = (None, "auto", "xla", "cudnn", "mgpu")


# ---------------------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------------------


def _per_block(value, n: int, field: str) -> tuple:
    if isinstance(value, (int, np.integer)):
        return (int(value),) * n
    value = tuple(int(v) for v in value)
    if len(value) != n:
        raise ValueError(f"UNetConfig.{field}: expected {n} entries (one per block), got {len(value)}")
    return value


@dataclasses.dataclass(frozen=True)
class UNetConfig:
    """Architecture + numerics of the spatio-temporal UNet.

    Architecture fields have diffusers' names and meaning; per-block fields are tuples with
    one entry per down block (up blocks use them reversed, the mid block the last entry).
    ``num_frames`` / ``sample_size`` are informational (the network runs at any T, H, W).

    Execution fields:
      temporal_context: "first_frame" | "per_frame" -- what the temporal transformer's
        cross-attention sees with a per-frame context (module docstring).
      dtype: compute dtype ("float32"; "bfloat16" on GPU). Norm statistics, embedding MLPs
        and the output stay fp32.
      param_dtype: dtype params are created in (fp32).
      remat: wrap every SpatioTemporalResBlock / TransformerSpatioTemporalModel in
        ``nn.remat`` (recompute activations in the backward pass; for training).
      attention_impl: passed to ``jax.nn.dot_product_attention``; None / "auto" picks
        "cudnn" on GPU for bf16/fp16 with a supported head dim (falling back to "xla" if
        cuDNN refuses the shape) and "xla" elsewhere (jax's own None means XLA). "mgpu"
        (experimental, inference only): jax's Mosaic GPU flash-attention kernel for Hopper
        where :func:`mgpu_attention_blocks` admits the shapes, "auto" elsewhere.
      fast_norm: GroupNorm statistics in one pass over x (:class:`ShiftedGroupNorm`: the
        shifted-data variance, exact where flax's one-pass ``use_fast_variance`` cancels)
        instead of flax's two passes (False). Same params. The default since session 47
        (2026-12-25): 0.8-1.4 ms of the full step on an H100 (benchmarks/RESULTS.md). Model
        packs written before then say ``fast_norm: false`` and keep the two-pass form.
      temporal_conv: "conv" -- the temporal ResBlocks' 3x1x1 kernels as 3-D convolutions;
        "conv2d" (default) -- as 2-D (3, 1) convolutions of the (B, T, H*W, C) view, channels
        last (``TemporalConv2D``: no layout transposes around cuDNN on GPU);
        "matmul" -- as three (C_in x C_out) matmuls over frame-shifted inputs summed in fp32
        (same params, same result); "gemm" -- as one (C_in x 3 C_out) GEMM giving the three
        taps' outputs of every frame in the compute dtype, then summed frame-shifted in fp32
        (``TemporalConvGemm``; same params; in bf16 the taps are rounded before the sum).
      temporal_attention: "xla" -- the temporal transformer's self-attention through
        ``jax.nn.dot_product_attention`` on (B * H * W, T, heads, D) (XLA transposes q, k, v and
        the output between the frames-major activations and that layout); "pallas" -- one Pallas
        kernel that attends over T in the (B, T, H*W, C) layout itself
        (``kernels.temporal_attention``; Pallas' interpreter off GPU); "auto" (default) -- the
        kernel on GPU, XLA elsewhere. Same params. The kernel took 2.8-3.1 ms off the full step
        on an H100 (2026-12-25). Training runs "auto" as "xla" (``video.train``): the kernel's
        backward pass is XLA's anyway, and GSPMD cannot split a Pallas call over a data mesh.
      geglu: "xla" (default) -- the feed-forwards' GEGLU as a GEMM then an elementwise kernel;
        "pallas" -- one fused Pallas kernel (``kernels.geglu_matmul``: the (M, 2F) projection never
        reaches memory; fp32 epilogue; Pallas' interpreter off GPU). Same params. Slower on an H100
        (117.9 against 109.1 ms for the full step, 2026-12-23): not the default;
        "split" -- the projection as two GEMMs on the two halves of the same kernel (``h`` and
        ``gate``), so that no (M, 2F) tensor is sliced and the product ``h * gelu(gate)`` is a
        plain elementwise consumer of the gate's GEMM, which XLA's Triton GEMM fusion
        (``--xla_gpu_triton_gemm_any=true``) can take into that GEMM's epilogue. Same params.
    """

    in_channels: int = 8
    out_channels: int = 4
    down_block_types: tuple[str, ...] = (DOWN_CROSS, DOWN_CROSS, DOWN_CROSS, DOWN_PLAIN)
    up_block_types: tuple[str, ...] = (UP_PLAIN, UP_CROSS, UP_CROSS, UP_CROSS)
    block_out_channels: tuple[int, ...] = (320, 640, 1280, 1280)
    layers_per_block: tuple[int, ...] = (2, 2, 2, 2)
    transformer_layers_per_block: tuple[int, ...] = (1, 1, 1, 1)
    num_attention_heads: tuple[int, ...] = (5, 10, 20, 20)
    cross_attention_dim: int = 1024
    addition_time_embed_dim: int = 256
    projection_class_embeddings_input_dim: int = 768
    norm_num_groups: int = 32
    num_frames: int = 25
    sample_size: int | None = 96
    # numerics / execution
    temporal_context: str = "first_frame"
    dtype: Any = "float32"
    param_dtype: Any = "float32"
    remat: bool = False
    attention_impl: str | None = "auto"
    fast_norm: bool = True
    temporal_conv: str = "conv2d"
    geglu: str = "xla"
    temporal_attention: str = "auto"

    def __post_init__(self):
        n = len(self.block_out_channels)
        if n < 1:
            raise ValueError("UNetConfig.block_out_channels: need at least one block")
        for name in ("down_block_types", "up_block_types"):
            if len(getattr(self, name)) != n:
                raise ValueError(
                    f"UNetConfig.{name}: expected {n} entries (len(block_out_channels)), "
                    f"got {len(getattr(self, name))}"
                )
        for t in self.down_block_types:
            if t not in _DOWN_TYPES:
                raise ValueError(f"UNetConfig.down_block_types: unsupported block {t!r}; expected one of {_DOWN_TYPES}")
        for t in self.up_block_types:
            if t not in _UP_TYPES:
                raise ValueError(f"UNetConfig.up_block_types: unsupported block {t!r}; expected one of {_UP_TYPES}")
        for name in ("block_out_channels", "layers_per_block", "transformer_layers_per_block", "num_attention_heads"):
            object.__setattr__(self, name, _per_block(getattr(self, name), n, name))
        for c, h in zip(self.block_out_channels, self.num_attention_heads):
            if c % h:
                raise ValueError(f"UNetConfig.num_attention_heads: {h} heads do not divide {c} channels")
            if c % self.norm_num_groups:
                raise ValueError(
                    f"UNetConfig.block_out_channels: {c} channels not divisible by norm_num_groups={self.norm_num_groups}"
                )
        if self.projection_class_embeddings_input_dim % self.addition_time_embed_dim:
            raise ValueError(
                "UNetConfig.projection_class_embeddings_input_dim must be a multiple of addition_time_embed_dim "
                f"({self.projection_class_embeddings_input_dim} vs {self.addition_time_embed_dim})"
            )
        if self.temporal_context not in _TEMPORAL_CONTEXT_MODES:
            raise ValueError(
                f"UNetConfig.temporal_context: {self.temporal_context!r}, expected one of {_TEMPORAL_CONTEXT_MODES}"
            )
        if self.temporal_conv not in ("conv", "conv2d", "matmul", "gemm"):
            raise ValueError(
                f"UNetConfig.temporal_conv: {self.temporal_conv!r}, expected 'conv', 'conv2d', 'matmul' or 'gemm'")
        if self.temporal_attention not in ("xla", "pallas", "auto"):
            raise ValueError(
                f"UNetConfig.temporal_attention: {self.temporal_attention!r}, expected 'xla', 'pallas' or 'auto'")
        if self.geglu not in ("xla", "pallas", "split"):
            raise ValueError(f"UNetConfig.geglu: {self.geglu!r}, expected 'xla', 'pallas' or 'split'")
        if self.attention_impl not in _ATTENTION_IMPLS:
            raise ValueError(f"UNetConfig.attention_impl: {self.attention_impl!r}, expected one of {_ATTENTION_IMPLS}")
        for name in ("dtype", "param_dtype"):
            try:
                jnp.dtype(getattr(self, name))
            except TypeError as e:
                raise ValueError(f"UNetConfig.{name}: not a dtype: {getattr(self, name)!r}") from e

    # -- derived -----------------------------------------------------------------------
    @property
    def num_added_time_ids(self) -> int:
        return self.projection_class_embeddings_input_dim // self.addition_time_embed_dim

    @property
    def time_embed_dim(self) -> int:
        return 4 * self.block_out_channels[0]

    # -- presets -----------------------------------------------------------------------
    @classmethod
    def svd(cls, **overrides) -> "UNetConfig":
        """stabilityai/stable-video-diffusion-img2vid (14 frames): 1,524,623,082 params."""
        return cls(num_frames=14, **overrides)

    @classmethod
    def svd_xt(cls, **overrides) -> "UNetConfig":
        """stabilityai/stable-video-diffusion-img2vid-xt (25 frames): same architecture."""
        return cls(num_frames=25, **overrides)

    @classmethod
    def tiny(cls, **overrides) -> "UNetConfig":
        """Two-level toy config for CPU tests (a few hundred thousand params)."""
        kw = dict(
            in_channels=8,
            out_channels=4,
            down_block_types=(DOWN_CROSS, DOWN_PLAIN),
            up_block_types=(UP_PLAIN, UP_CROSS),
            block_out_channels=(32, 64),
            layers_per_block=(1, 1),
            transformer_layers_per_block=(1, 1),
            num_attention_heads=(2, 4),
            cross_attention_dim=32,
            addition_time_embed_dim=8,
            projection_class_embeddings_input_dim=24,
            num_frames=4,
            sample_size=8,
        )
        kw.update(overrides)
        return cls(**kw)

    @classmethod
    def small(cls, **overrides) -> "UNetConfig":
        """A trainable-on-one-GPU config with SVD's structure (4 levels, narrower)."""
        kw = dict(
            block_out_channels=(64, 128, 256, 256),
            layers_per_block=(1, 1, 1, 1),
            num_attention_heads=(2, 4, 8, 8),
            cross_attention_dim=256,
            addition_time_embed_dim=64,
            projection_class_embeddings_input_dim=192,
            sample_size=32,
        )
        kw.update(overrides)
        return cls(**kw)

    # -- diffusers interop -------------------------------------------------------------
    @classmethod
    def from_diffusers_config(cls, config: Mapping[str, Any], **overrides) -> "UNetConfig":
        """Build from a diffusers ``UNetSpatioTemporalConditionModel`` ``config.json`` dict."""
        if not isinstance(config, Mapping):
            raise ValueError(f"UNet config: expected a dict, got {type(config).__name__}")
        cname = config.get("_class_name", "UNetSpatioTemporalConditionModel")
        if cname != "UNetSpatioTemporalConditionModel":
            raise ValueError(f"UNet config field '_class_name': {cname!r} is not UNetSpatioTemporalConditionModel")
        defaults = cls.svd_xt()
        down = tuple(config.get("down_block_types", defaults.down_block_types))
        n = len(down)

        def get(key, default):
            return config[key] if config.get(key) is not None else default

        cad = get("cross_attention_dim", defaults.cross_attention_dim)
        if not isinstance(cad, (int, np.integer)):
            cad = tuple(cad)
            if len(set(cad)) != 1:
                raise ValueError(
                    f"UNet config field 'cross_attention_dim': per-block dims {cad} are not supported "
                    "(one context tensor feeds every block)"
                )
            cad = cad[0]
        tl = get("transformer_layers_per_block", 1)
        if not isinstance(tl, (int, np.integer)) and any(not isinstance(v, (int, np.integer)) for v in tl):
            raise ValueError("UNet config field 'transformer_layers_per_block': nested tuples are not supported")
        sample_size = config.get("sample_size")
        if isinstance(sample_size, (list, tuple)):
            sample_size = int(sample_size[0])
        kw = dict(
            in_channels=int(get("in_channels", 8)),
            out_channels=int(get("out_channels", 4)),
            down_block_types=down,
            up_block_types=tuple(get("up_block_types", defaults.up_block_types)),
            block_out_channels=tuple(get("block_out_channels", defaults.block_out_channels)),
            layers_per_block=_per_block(get("layers_per_block", 2), n, "layers_per_block"),
            transformer_layers_per_block=_per_block(tl, n, "transformer_layers_per_block"),
            num_attention_heads=_per_block(get("num_attention_heads", defaults.num_attention_heads), n,
                                           "num_attention_heads"),
            cross_attention_dim=int(cad),
            addition_time_embed_dim=int(get("addition_time_embed_dim", 256)),
            projection_class_embeddings_input_dim=int(get("projection_class_embeddings_input_dim", 768)),
            num_frames=int(get("num_frames", 25)),
            sample_size=sample_size,
        )
        kw.update(overrides)
        try:
            return cls(**kw)
        except TypeError as e:  # unknown override
            raise ValueError(f"UNet config: {e}") from e

    def to_diffusers_config(self) -> dict:
        """The kwargs of the equivalent diffusers ``UNetSpatioTemporalConditionModel``."""
        return dict(
            sample_size=self.sample_size,
            in_channels=self.in_channels,
            out_channels=self.out_channels,
            down_block_types=tuple(self.down_block_types),
            up_block_types=tuple(self.up_block_types),
            block_out_channels=tuple(self.block_out_channels),
            addition_time_embed_dim=self.addition_time_embed_dim,
            projection_class_embeddings_input_dim=self.projection_class_embeddings_input_dim,
            layers_per_block=tuple(self.layers_per_block),
            cross_attention_dim=self.cross_attention_dim,
            transformer_layers_per_block=tuple(self.transformer_layers_per_block),
            num_attention_heads=tuple(self.num_attention_heads),
            num_frames=self.num_frames,
        )


# ---------------------------------------------------------------------------------------
# Small functional pieces
# ---------------------------------------------------------------------------------------


def timestep_embedding(t, dim: int, max_period: float = 10000.0):
    """Sinusoidal embedding, diffusers ``Timesteps(dim, flip_sin_to_cos=True, shift=0)``.

    t: (N,) -> (N, dim) float32, ``[cos(t f_k), sin(t f_k)]`` with
    ``f_k = exp(-ln(max_period) k / (dim/2))``, k < dim/2 (zero-padded if dim is odd).
    """
    t = jnp.asarray(t, jnp.float32)
    half = dim // 2
    freqs = jnp.exp(-np.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = t[:, None] * freqs[None, :]
    emb = jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)
    if dim % 2:
        emb = jnp.pad(emb, ((0, 0), (0, 1)))
    return emb


class ShiftedGroupNorm(nn.Module):
    """GroupNorm whose statistics take one pass over x, and stay exact: the mean and the
    variance of ``x - c``, with ``c`` one element of each (sample, group) (the shifted-data
    algorithm), so E[d^2] - E[d]^2 does not cancel catastrophically when |mean| >> std, as the
    plain one-pass E[x^2] - E[x]^2 (flax's ``use_fast_variance``) does. The same params as
    ``nn.GroupNorm`` (``scale``, ``bias``), fp32. x (N, ..., C); stats over all axes but N, per
    group. The shift cancels in the output, so it carries no gradient."""

    groups: int
    eps: float
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        C = x.shape[-1]
        if C % self.groups:
            raise ValueError(f"GroupNorm: {C} channels do not split into {self.groups} groups")
        scale = self.param("scale", nn.initializers.ones_init(), (C,), self.param_dtype)
        bias = self.param("bias", nn.initializers.zeros_init(), (C,), self.param_dtype)
        xs = x.astype(jnp.float32).reshape(x.shape[0], -1, self.groups, C // self.groups)
        d = xs - jax.lax.stop_gradient(xs[:, :1, :, :1])
        m1 = jnp.mean(d, axis=(1, 3), keepdims=True)
        var = jnp.maximum(jnp.mean(d * d, axis=(1, 3), keepdims=True) - m1 * m1, 0.0)
        y = ((d - m1) * jax.lax.rsqrt(var + self.eps)).reshape(x.shape)
        return y * scale.astype(jnp.float32) + bias.astype(jnp.float32)


def _group_norm(x, name: str, groups: int, eps: float, param_dtype, out_dtype, fast: bool = False):
    """GroupNorm with fp32 statistics. x (N, ..., C): stats over all axes but N, per group
    (``fast``: one pass over x for the statistics, :class:`ShiftedGroupNorm`; see
    ``UNetConfig.fast_norm``)."""
    if fast:
        return ShiftedGroupNorm(groups, eps, param_dtype, name=name)(x).astype(out_dtype)
    y = nn.GroupNorm(
        num_groups=groups, epsilon=eps, dtype=jnp.float32, param_dtype=param_dtype,
        use_fast_variance=False, name=name,
    )(x.astype(jnp.float32))
    return y.astype(out_dtype)


def _layer_norm(x, name: str, param_dtype, out_dtype, eps: float = 1e-5):
    y = nn.LayerNorm(epsilon=eps, dtype=jnp.float32, param_dtype=param_dtype, use_fast_variance=False,
                     name=name)(x.astype(jnp.float32))
    return y.astype(out_dtype)


def _upsample_nearest(x, size: tuple[int, int]):
    """Nearest-neighbour resize of (B, T, H, W, C) to (B, T, *size, C), torch's index rule."""
    B, T, H, W, C = x.shape
    Ho, Wo = size
    if (Ho, Wo) == (2 * H, 2 * W):
        x = jnp.broadcast_to(x[:, :, :, None, :, None, :], (B, T, H, 2, W, 2, C))
        return x.reshape(B, T, Ho, Wo, C)
    # torch: src = min(floor(dst * (in / out)), in - 1), computed in float32
    ih = np.minimum(np.floor(np.arange(Ho, dtype=np.float32) * np.float32(H / Ho)), H - 1).astype(np.int32)
    iw = np.minimum(np.floor(np.arange(Wo, dtype=np.float32) * np.float32(W / Wo)), W - 1).astype(np.int32)
    return jnp.take(jnp.take(x, ih, axis=2), iw, axis=3)


# Experimental, for benchmarks/unet_step.py (variant "fused_qkv"), not measured on a GPU yet:
# self-attention's q, k and v as one matmul against the three kernels side by side. The params
# stay ``to_q`` / ``to_k`` / ``to_v``. XLA's GPU dot merger merges only small dots (16-32 MB,
# by version), so at SVD's top level (134,400 tokens x 320 channels, 86 MB in bf16) each
# projection reads the activations on its own. Read at trace time.
FUSED_QKV = False

# "auto" attention keeps XLA's for key sequences shorter than this: the temporal attention,
# over T = 14-25 frames (cuDNN's flash kernels tile keys by 64-128). Measured on an H100, full
# SVD step with fast_norm: 109.77 ms against 110.54 with cuDNN for all (2026-12-22). 0: cuDNN
# wherever it applies (odd lengths still excepted, below).
CUDNN_MIN_KV_LEN = 64


# "mgpu" attention (experimental, for benchmarks/unet_step.py's variant "mgpu_attn", inference
# only): jax's Mosaic GPU flash-attention kernel for Hopper
# (``jax.experimental.pallas.ops.gpu.attention_mgpu``, FA3-style: TMA loads, wgmma, two compute
# warpgroups). Session 34's profile put cuDNN's flash attention at 15.8 ms of the SVD step, ~330
# TFLOP/s for the 5.3 TFLOP of its spatial self-attention (head dim 64). Measured 2026-12-25
# (H200, benchmarks/attention_kernel.py): at best cuDNN's speed (2.666 against 2.652 ms at 5,376
# tokens), and the step 1.7-2.0 ms slower with it, so it stays an option, not the default.
# Its blocks: queries by MGPU_BLOCK_Q per warpgroup, keys by 128 where they divide, else 64.
MGPU_BLOCK_Q = 64
MGPU_BLOCK_KV = None  # None: 128 where it divides the keys, else 64
MGPU_MAX_CONCURRENT_STEPS = 2
# Pad the queries up to a multiple of two query blocks (the padded rows are computed and
# dropped): admits the 1,344-token level (to 1,408, +4.8%). Off by default (H200, 2026-12-25:
# the step 108.91 ms with it, 109.18 without, 107.19 with cuDNN throughout).
MGPU_PAD_Q = False


def mgpu_attention_blocks(q_len: int, kv_len: int, head_dim: int, dtype) -> tuple | None:
    """(block_q, block_kv) of the Mosaic GPU kernel for these shapes, or None where it does not
    apply: bf16 / fp16, head dim a multiple of 64 up to 128, queries a multiple of two query
    blocks (any length of at least that with ``MGPU_PAD_Q``), keys of a key block (SVD at
    768x448: the 5,376-token level, which holds ~88% of the spatial attention's FLOPs; 1,344 is
    10.5 pairs of query blocks)."""
    if jnp.dtype(dtype) not in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16)):
        return None
    pair = 2 * MGPU_BLOCK_Q
    if head_dim % 64 or head_dim > 128 or (q_len % pair if not MGPU_PAD_Q else q_len < pair):
        return None
    kv_blocks = (MGPU_BLOCK_KV,) if MGPU_BLOCK_KV else (128, 64)
    block_kv = next((b for b in kv_blocks if kv_len % b == 0), None)
    return None if block_kv is None else (MGPU_BLOCK_Q, block_kv)


def _mgpu_attention(q4, k4, v4, blocks):
    """(N, S, H, D) attention through the Mosaic GPU kernel (which does not scale the logits);
    queries padded to a multiple of two query blocks where needed (``MGPU_PAD_Q``)."""
    from jax.experimental.pallas.ops.gpu import attention_mgpu

    cfg = attention_mgpu.TuningConfig(block_q=blocks[0], block_kv=blocks[1],
                                      max_concurrent_steps=MGPU_MAX_CONCURRENT_STEPS)
    dtype = q4.dtype
    # jax 0.11.2's kernel allocates its shared-memory buffers as float16 whatever the inputs
    # (bf16 fails to build: "src had type bfloat16 and dst had type float16"; H200, 2026-12-25),
    # so it runs in float16: q (scaled), k and v cast, the output cast back. (float16 overflows
    # past 65,504, where bf16 does not: one more reason this is not the default.)
    scale = 1.0 / np.sqrt(q4.shape[-1])
    q4, k4, v4 = (q4 * scale).astype(jnp.float16), k4.astype(jnp.float16), v4.astype(jnp.float16)
    sq = q4.shape[1]
    pad = -sq % (2 * blocks[0])
    if pad:
        q4 = jnp.pad(q4, ((0, 0), (0, pad), (0, 0), (0, 0)))
    return attention_mgpu.attention(q4, k4, v4, cfg)[:, :sq].astype(dtype)


def _resolve_attention_impl(impl: str | None, dtype, head_dim: int, kv_len: int = 1 << 30,
                            q_len: int = 1 << 30) -> str:
    if impl in ("xla", "cudnn"):
        return impl
    if impl == "mgpu":
        if jax.default_backend() == "gpu" and mgpu_attention_blocks(q_len, kv_len, head_dim, dtype):
            return "mgpu"
        impl = "auto"  # the other shapes (and any CPU) as "auto"
    # None / "auto": cuDNN flash attention where it applies, else XLA. (jax's own
    # implementation=None currently always means XLA.) Odd lengths go to XLA: cuDNN's training
    # path refuses them ("Unsupported sequence length Q 25, KV 25", jax 0.11.2), and under
    # jax.checkpoint that refusal comes when the backward pass is built, past the fallback below.
    if (
        jax.default_backend() == "gpu"
        and kv_len >= CUDNN_MIN_KV_LEN
        and kv_len % 2 == 0
        and q_len % 2 == 0
        and jnp.dtype(dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))
        and head_dim % 8 == 0
        and head_dim <= 128
    ):
        return "cudnn"
    return "xla"


# ---------------------------------------------------------------------------------------
# Modules
# ---------------------------------------------------------------------------------------


class TimestepEmbedding(nn.Module):
    """diffusers ``TimestepEmbedding``: linear_1 -> SiLU -> linear_2 (run in fp32)."""

    features: int
    out_features: int | None = None
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        x = nn.Dense(self.features, dtype=jnp.float32, param_dtype=self.param_dtype, name="linear_1")(x)
        x = nn.silu(x)
        return nn.Dense(self.out_features or self.features, dtype=jnp.float32, param_dtype=self.param_dtype,
                        name="linear_2")(x)


class AlphaBlender(nn.Module):
    """Learned mix ``a * x_spatial + (1 - a) * x_temporal`` with ``a = sigmoid(mix_factor)``.

    (diffusers' ``learned_with_images`` strategy; the UNet's image_only_indicator is all
    zeros, so the sigmoid branch is the only one taken.)
    """

    init_value: float = 0.5
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x_spatial, x_temporal):
        mix = self.param("mix_factor", nn.initializers.constant(self.init_value), (1,), self.param_dtype)
        a = jax.nn.sigmoid(mix.astype(jnp.float32)).astype(x_spatial.dtype)
        return a * x_spatial + (1 - a) * x_temporal


class ResnetBlock2D(nn.Module):
    """Spatial ResBlock (diffusers ``ResnetBlock2D``), per frame. (B,T,H,W,Cin) -> (B,T,H,W,Cout)."""

    out_channels: int
    eps: float
    groups: int = 32
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    fast_norm: bool = False

    @nn.compact
    def __call__(self, x, temb):
        B, T, H, W, C = x.shape
        conv = lambda feats, k, name: nn.Conv(  # noqa: E731
            feats, (k, k), padding=((k // 2, k // 2),) * 2, dtype=self.dtype, param_dtype=self.param_dtype, name=name)
        h = _group_norm(x.reshape(B * T, H, W, C), "norm1", self.groups, self.eps, self.param_dtype, self.dtype,
                        self.fast_norm)
        h = conv(self.out_channels, 3, "conv1")(nn.silu(h)).reshape(B, T, H, W, self.out_channels)
        t = nn.Dense(self.out_channels, dtype=self.dtype, param_dtype=self.param_dtype,
                     name="time_emb_proj")(nn.silu(temb).astype(self.dtype))
        h = h + t[:, None, None, None, :]
        h = _group_norm(h.reshape(B * T, H, W, self.out_channels), "norm2", self.groups, self.eps,
                        self.param_dtype, self.dtype, self.fast_norm)
        h = conv(self.out_channels, 3, "conv2")(nn.silu(h)).reshape(B, T, H, W, self.out_channels)
        if C != self.out_channels:
            x = conv(self.out_channels, 1, "conv_shortcut")(x.astype(self.dtype))
        return x.astype(self.dtype) + h


class TemporalResnetBlock(nn.Module):
    """Temporal ResBlock (diffusers ``TemporalResnetBlock``): 3x1x1 convs along T.

    GroupNorm statistics span all frames (the reference norms a (B, C, T, H, W) tensor).
    """

    out_channels: int
    eps: float
    groups: int = 32
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    fast_norm: bool = False
    temporal_conv: str = "conv2d"

    @nn.compact
    def __call__(self, x, temb):
        C = x.shape[-1]

        def conv(feats, k, name):
            if k == 3 and self.temporal_conv == "matmul":
                return _TemporalConv3(feats, self.dtype, self.param_dtype, name=name)
            if k == 3 and self.temporal_conv == "conv2d":
                return TemporalConv2D(feats, self.dtype, self.param_dtype, name=name)
            if k == 3 and self.temporal_conv == "gemm":
                return TemporalConvGemm(feats, self.dtype, self.param_dtype, name=name)
            return nn.Conv(feats, (k, 1, 1), padding=((k // 2, k // 2), (0, 0), (0, 0)), dtype=self.dtype,
                           param_dtype=self.param_dtype, name=name)

        h = _group_norm(x, "norm1", self.groups, self.eps, self.param_dtype, self.dtype, self.fast_norm)
        h = conv(self.out_channels, 3, "conv1")(nn.silu(h))
        t = nn.Dense(self.out_channels, dtype=self.dtype, param_dtype=self.param_dtype,
                     name="time_emb_proj")(nn.silu(temb).astype(self.dtype))
        h = h + t[:, None, None, None, :]
        h = _group_norm(h, "norm2", self.groups, self.eps, self.param_dtype, self.dtype, self.fast_norm)
        h = conv(self.out_channels, 3, "conv2")(nn.silu(h))
        if C != self.out_channels:
            x = conv(self.out_channels, 1, "conv_shortcut")(x.astype(self.dtype))
        return x.astype(self.dtype) + h


class _TemporalConv3(nn.Module):
    """A 3x1x1 convolution along T (padding 1) as three matmuls over frame-shifted inputs,
    summed in fp32. Params as ``nn.Conv``'s: ``kernel (3, 1, 1, C_in, C_out)``, ``bias``."""

    features: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):  # (B, T, H, W, C_in) -> (B, T, H, W, C_out)
        T, C = x.shape[1], x.shape[-1]
        k = self.param("kernel", nn.initializers.lecun_normal(), (3, 1, 1, C, self.features), self.param_dtype)
        b = self.param("bias", nn.initializers.zeros_init(), (self.features,), self.param_dtype)
        x = x.astype(self.dtype)
        xp = jnp.pad(x, ((0, 0), (1, 1), (0, 0), (0, 0), (0, 0)))
        y = sum(jnp.einsum("bthwc,co->bthwo", xp[:, j:j + T], k[j, 0, 0].astype(self.dtype),
                           preferred_element_type=jnp.float32) for j in range(3))
        return (y + b.astype(jnp.float32)).astype(self.dtype)


class TemporalConvGemm(nn.Module):
    """A 3x1x1 convolution along T (padding 1) as one GEMM and one elementwise pass: every frame's
    outputs for the three taps, ``z_j = x W_j`` (the (C_in, 3 C_out) matrix ``[W_0 | W_1 | W_2]``,
    written in the compute dtype), then ``y_t = z_0[t-1] + z_1[t] + z_2[t+1] + b`` in fp32 (zero
    beyond the ends). A cuBLAS GEMM at the GEMM rate instead of cuDNN's (3, 1) convolution, whose
    three-tap reduction (K = 3 C_in) ran at about half the rate of the 3x3 convolutions (~310
    against ~600 TFLOP/s, H100, benchmarks/RESULTS.md); the cost is the (M, 3 C_out) intermediate.
    Same params as ``nn.Conv(features, (3, 1, 1))``: ``kernel (3, 1, 1, C_in, C_out)``, ``bias``."""

    features: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):  # (B, T, H, W, C_in) -> (B, T, H, W, C_out)
        C, O = x.shape[-1], self.features
        k = self.param("kernel", nn.initializers.lecun_normal(), (3, 1, 1, C, O), self.param_dtype)
        b = self.param("bias", nn.initializers.zeros_init(), (O,), self.param_dtype)
        w = jnp.concatenate([k[0, 0, 0], k[1, 0, 0], k[2, 0, 0]], axis=1).astype(self.dtype)  # (C, 3 O)
        z = jax.lax.dot_general(x.astype(self.dtype), w, (((x.ndim - 1,), (0,)), ((), ())))
        z = z.astype(jnp.float32)
        z0, z1, z2 = z[..., :O], z[..., O:2 * O], z[..., 2 * O:]
        zero = jnp.zeros_like(z1[:, :1])
        y = (z1 + jnp.concatenate([zero, z0[:, :-1]], axis=1) + jnp.concatenate([z2[:, 1:], zero], axis=1)
             + b.astype(jnp.float32))
        return y.astype(self.dtype)


class TemporalConv2D(nn.Module):
    """A 3x1x1 convolution along T (padding 1) as a 2-D (3, 1) convolution of the
    (B, T, H*W, C) view, channels last; the same result as ``nn.Conv(features, (3, 1, 1))``
    and the same params (``kernel (3, 1, 1, C_in, C_out)``, ``bias``). XLA's GPU layout
    assignment puts the 3-D form channels first (``bf012``), and cuDNN then transposed the
    activations in and out of each temporal conv of the SVD UNet: ~7 ms of transposes in a
    118.7-ms step on an H100; the step took 111.3 ms this way against 119.3 in the same run
    (benchmarks/RESULTS.md). Used by the UNet and the VAE's temporal decoder."""

    features: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):  # (B, T, H, W, C_in) -> (B, T, H, W, C_out)
        B, T, H, W, C = x.shape
        k = self.param("kernel", nn.initializers.lecun_normal(), (3, 1, 1, C, self.features), self.param_dtype)
        b = self.param("bias", nn.initializers.zeros_init(), (self.features,), self.param_dtype)
        y = jax.lax.conv_general_dilated(
            x.astype(self.dtype).reshape(B, T, H * W, C), k.reshape(3, 1, C, self.features).astype(self.dtype),
            window_strides=(1, 1), padding=((1, 1), (0, 0)), dimension_numbers=("NHWC", "HWIO", "NHWC"))
        return (y + b.astype(self.dtype)).reshape(B, T, H, W, self.features)


class SpatioTemporalResBlock(nn.Module):
    """diffusers ``SpatioTemporalResBlock``: spatial block, temporal block, alpha mix."""

    out_channels: int
    eps: float
    groups: int = 32
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    fast_norm: bool = False
    temporal_conv: str = "conv2d"

    @nn.compact
    def __call__(self, x, temb):  # x (B,T,H,W,Cin), temb (B, D) -> (B,T,H,W,Cout)
        kw = dict(out_channels=self.out_channels, eps=self.eps, groups=self.groups, dtype=self.dtype,
                  param_dtype=self.param_dtype, fast_norm=self.fast_norm)
        h = ResnetBlock2D(name="spatial_res_block", **kw)(x, temb)
        ht = TemporalResnetBlock(name="temporal_res_block", temporal_conv=self.temporal_conv, **kw)(h, temb)
        return AlphaBlender(0.5, self.param_dtype, name="time_mixer")(h, ht)


class Attention(nn.Module):
    """Multi-head attention (diffusers ``Attention``: to_q/to_k/to_v without bias, to_out.0).

    x: (*lead, Sq, C) queries; context: (*lead_c, Sk, D) keys/values (None: self-attention),
    ``lead_c`` broadcastable to ``lead``. Returns (*lead, Sq, C).
    """

    heads: int
    dim_head: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    impl: str | None = "auto"
    frames_kernel: bool = False  # x (B, T, S, C), self-attention over T: kernels.temporal_attention

    @nn.compact
    def __call__(self, x, context=None):
        inner = self.heads * self.dim_head
        if self.frames_kernel:
            if context is not None or x.ndim != 4 or self.dim_head & (self.dim_head - 1):
                raise ValueError("Attention(frames_kernel=True): self-attention of a (B, T, S, C) tensor with a "
                                 f"power-of-two head dim only (got x {x.shape}, head dim {self.dim_head})")
            dense = lambda feats, name, bias=False: nn.Dense(  # noqa: E731
                feats, use_bias=bias, dtype=self.dtype, param_dtype=self.param_dtype, name=name)
            q, k, v = (dense(inner, n)(x) for n in ("to_q", "to_k", "to_v"))
            return dense(x.shape[-1], "to_out_0", bias=True)(temporal_attention(q, k, v, self.heads))
        dense = lambda feats, name, bias=False: nn.Dense(  # noqa: E731
            feats, use_bias=bias, dtype=self.dtype, param_dtype=self.param_dtype, name=name)
        ctx = x if context is None else context.astype(self.dtype)
        lead, Sq, C = x.shape[:-2], x.shape[-2], x.shape[-1]
        if context is None and FUSED_QKV:
            kernels = [_Kernel(inner, self.param_dtype, name=n)(C) for n in ("to_q", "to_k", "to_v")]
            qkv = jax.lax.dot_general(x.astype(self.dtype), jnp.concatenate(kernels, 1).astype(self.dtype),
                                      (((x.ndim - 1,), (0,)), ((), ())))
            q, k, v = jnp.split(qkv, 3, axis=-1)
        else:
            q = dense(inner, "to_q")(x)
            k = dense(inner, "to_k")(ctx)
            v = dense(inner, "to_v")(ctx)
        Sk = k.shape[-2]
        if Sk == 1:
            # softmax over a single key is exactly 1: every query's output is that key's value, so
            # to_out runs on the one row and is broadcast afterwards (not a GEMM over Sq identical
            # rows; q and its LayerNorm are then dead code for XLA).
            out = dense(C, "to_out_0", bias=True)(v)
            return jnp.broadcast_to(out, lead + (Sq, out.shape[-1]))
        else:
            k = jnp.broadcast_to(k, lead + (Sk, inner))
            v = jnp.broadcast_to(v, lead + (Sk, inner))
            n = int(np.prod(lead)) if lead else 1
            q4 = q.reshape(n, Sq, self.heads, self.dim_head)
            k4 = k.reshape(n, Sk, self.heads, self.dim_head)
            v4 = v.reshape(n, Sk, self.heads, self.dim_head)
            impl = _resolve_attention_impl(self.impl, self.dtype, self.dim_head, Sk, Sq)
            try:
                if impl == "mgpu":
                    o = _mgpu_attention(q4.astype(self.dtype), k4.astype(self.dtype), v4.astype(self.dtype),
                                        mgpu_attention_blocks(Sq, Sk, self.dim_head, self.dtype))
                else:
                    o = jax.nn.dot_product_attention(q4, k4, v4, implementation=impl)
            except NotImplementedError:
                if self.impl == "cudnn":  # asked for explicitly: let it fail loudly
                    raise
                o = jax.nn.dot_product_attention(q4, k4, v4, implementation="xla")
            o = o.reshape(lead + (Sq, inner))
        return dense(C, "to_out_0", bias=True)(o)


class _Kernel(nn.Module):
    """The ``kernel`` (and with ``use_bias`` the ``bias``) of an ``nn.Dense`` (same paths, shapes
    and initialisers), returned rather than applied: lets :class:`Attention` concatenate ``to_q`` /
    ``to_k`` / ``to_v`` and :class:`GEGLU` hand its projection to the fused kernel."""

    features: int
    param_dtype: Any = jnp.float32
    use_bias: bool = False

    @nn.compact
    def __call__(self, fan_in: int):
        w = self.param("kernel", nn.initializers.lecun_normal(), (fan_in, self.features), self.param_dtype)
        if not self.use_bias:
            return w
        return w, self.param("bias", nn.initializers.zeros_init(), (self.features,), self.param_dtype)


class GEGLU(nn.Module):
    """diffusers ``GEGLU``: proj to 2*features, split (h, gate), h * gelu(gate) (exact erf gelu)."""

    features: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    impl: str = "xla"

    @nn.compact
    def __call__(self, x):
        if self.impl == "pallas":
            w, b = _Kernel(2 * self.features, self.param_dtype, use_bias=True, name="proj")(x.shape[-1])
            return geglu_matmul(x.astype(self.dtype), w, b)
        if self.impl == "split":
            w, b = _Kernel(2 * self.features, self.param_dtype, use_bias=True, name="proj")(x.shape[-1])
            xd, F = x.astype(self.dtype), self.features
            h = xd @ w[:, :F].astype(self.dtype) + b[:F].astype(self.dtype)
            gate = xd @ w[:, F:].astype(self.dtype) + b[F:].astype(self.dtype)
            return (h.astype(jnp.float32) * gelu_exact(gate)).astype(self.dtype)
        h = nn.Dense(2 * self.features, dtype=self.dtype, param_dtype=self.param_dtype, name="proj")(x)
        h, gate = jnp.split(h, 2, axis=-1)
        return (h.astype(jnp.float32) * gelu_exact(gate)).astype(self.dtype)


class FeedForward(nn.Module):
    """diffusers ``FeedForward`` with GEGLU: net.0.proj (2 x inner) -> h * gelu(gate) -> net.2."""

    dim_out: int
    mult: int = 4
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    geglu: str = "xla"

    @nn.compact
    def __call__(self, x):
        inner = x.shape[-1] * self.mult
        h = GEGLU(inner, self.dtype, self.param_dtype, self.geglu, name="net_0")(x)
        return nn.Dense(self.dim_out, dtype=self.dtype, param_dtype=self.param_dtype, name="net_2")(h)


class BasicTransformerBlock(nn.Module):
    """Spatial transformer block: self-attn over H*W, cross-attn to the frame's context, FF.

    x (B, T, HW, C); context (B, Tc, L, D) with Tc in {1, T}.
    """

    heads: int
    dim_head: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    impl: str | None = "auto"
    geglu: str = "xla"

    @nn.compact
    def __call__(self, x, context):
        C = x.shape[-1]
        att = dict(heads=self.heads, dim_head=self.dim_head, dtype=self.dtype, param_dtype=self.param_dtype,
                   impl=self.impl)
        ln = lambda h, name: _layer_norm(h, name, self.param_dtype, self.dtype)  # noqa: E731
        x = x + Attention(name="attn1", **att)(ln(x, "norm1"))
        x = x + Attention(name="attn2", **att)(ln(x, "norm2"), context)
        x = x + FeedForward(C, dtype=self.dtype, param_dtype=self.param_dtype, geglu=self.geglu,
                            name="ff")(ln(x, "norm3"))
        return x


class TemporalBasicTransformerBlock(nn.Module):
    """Temporal transformer block: ff_in, self-attn over T, cross-attn, FF.

    x (B, T, HW, C); context (B, Tc, L, D). ``temporal_context`` picks which context a
    token attends to (module docstring).
    """

    heads: int
    dim_head: int
    temporal_context: str = "first_frame"
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    impl: str | None = "auto"
    geglu: str = "xla"
    temporal_attention: str = "xla"

    @nn.compact
    def __call__(self, x, context):
        B, T, S, C = x.shape
        att = dict(heads=self.heads, dim_head=self.dim_head, dtype=self.dtype, param_dtype=self.param_dtype,
                   impl=self.impl)
        ln = lambda h, name: _layer_norm(h, name, self.param_dtype, self.dtype)  # noqa: E731
        ff = lambda name: FeedForward(C, dtype=self.dtype, param_dtype=self.param_dtype,  # noqa: E731
                                      geglu=self.geglu, name=name)
        # time_mix_inner_dim == dim in SVD, so ff_in and ff are residual
        x = x + ff("ff_in")(ln(x, "norm_in"))
        kernel = self.temporal_attention == "pallas" or (self.temporal_attention == "auto"
                                                          and jax.default_backend() == "gpu")
        if kernel and self.dim_head & (self.dim_head - 1) == 0:
            # attends over T in this layout (kernels.temporal_attention; head dims 2^k only)
            x = x + Attention(name="attn1", frames_kernel=True, **att)(ln(x, "norm1"))
        else:
            h = jnp.swapaxes(ln(x, "norm1"), 1, 2)                  # (B, HW, T, C)
            x = x + jnp.swapaxes(Attention(name="attn1", **att)(h), 1, 2)
        h = ln(x, "norm2")
        if self.temporal_context == "first_frame":
            a = Attention(name="attn2", **att)(h.reshape(B, T * S, C), context[:, 0]).reshape(B, T, S, C)
        else:
            a = Attention(name="attn2", **att)(h, context)
        x = x + a
        return x + ff("ff")(ln(x, "norm3"))


class TransformerSpatioTemporalModel(nn.Module):
    """diffusers ``TransformerSpatioTemporalModel``. x (B,T,H,W,C), context (B,Tc,L,D)."""

    heads: int
    num_layers: int = 1
    temporal_context: str = "first_frame"
    groups: int = 32
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    impl: str | None = "auto"
    fast_norm: bool = False
    geglu: str = "xla"
    temporal_attention: str = "xla"

    @nn.compact
    def __call__(self, x, context):
        B, T, H, W, C = x.shape
        dim_head = C // self.heads
        inner = self.heads * dim_head
        dense = lambda feats, name: nn.Dense(feats, dtype=self.dtype, param_dtype=self.param_dtype,  # noqa: E731
                                             name=name)
        residual = x
        h = _group_norm(x.reshape(B * T, H, W, C), "norm", self.groups, 1e-6, self.param_dtype, self.dtype,
                        self.fast_norm)
        h = dense(inner, "proj_in")(h.reshape(B, T, H * W, C))
        # frame-index position embedding, (T, C)
        pos = TimestepEmbedding(4 * C, C, self.param_dtype, name="time_pos_embed")(
            timestep_embedding(jnp.arange(T), C)).astype(self.dtype)
        mixer = AlphaBlender(0.5, self.param_dtype, name="time_mixer")
        blk = dict(heads=self.heads, dim_head=dim_head, dtype=self.dtype, param_dtype=self.param_dtype,
                   impl=self.impl, geglu=self.geglu)
        for i in range(self.num_layers):
            h = BasicTransformerBlock(name=f"transformer_blocks_{i}", **blk)(h, context)
            hm = TemporalBasicTransformerBlock(temporal_context=self.temporal_context,
                                               temporal_attention=self.temporal_attention,
                                               name=f"temporal_transformer_blocks_{i}", **blk)(
                h + pos[None, :, None, :], context)
            h = mixer(h, hm)
        h = dense(C, "proj_out")(h).reshape(B, T, H, W, C)
        return h + residual.astype(self.dtype)


class Downsample2D(nn.Module):
    """3x3 stride-2 conv (padding 1). (B,T,H,W,C) -> (B,T,ceil(H/2),ceil(W/2),C)."""

    channels: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        return nn.Conv(self.channels, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)), dtype=self.dtype,
                       param_dtype=self.param_dtype, name="conv")(x)


class Upsample2D(nn.Module):
    """Nearest resize to ``size`` (2x unless the skip says otherwise) then a 3x3 conv."""

    channels: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, size):
        x = _upsample_nearest(x, size)
        return nn.Conv(self.channels, (3, 3), padding=((1, 1), (1, 1)), dtype=self.dtype,
                       param_dtype=self.param_dtype, name="conv")(x)


class _Block(nn.Module):
    """A down / mid / up stage: resnets_i (+ attentions_i) (+ down/upsamplers_0)."""

    cfg: UNetConfig
    kind: str              # "down" | "mid" | "up"
    out_channels: int
    num_layers: int
    has_attention: bool
    heads: int
    transformer_layers: int
    eps: float
    resample: bool

    def _factories(self):
        cfg = self.cfg
        dt, pdt = jnp.dtype(cfg.dtype), jnp.dtype(cfg.param_dtype)
        Res = nn.remat(SpatioTemporalResBlock) if cfg.remat else SpatioTemporalResBlock
        Tr = nn.remat(TransformerSpatioTemporalModel) if cfg.remat else TransformerSpatioTemporalModel
        res = lambda i: Res(self.out_channels, self.eps, cfg.norm_num_groups, dt, pdt,  # noqa: E731
                            cfg.fast_norm, cfg.temporal_conv, name=f"resnets_{i}")
        attn = lambda i: Tr(self.heads, self.transformer_layers, cfg.temporal_context,  # noqa: E731
                            cfg.norm_num_groups, dt, pdt, cfg.attention_impl, cfg.fast_norm,
                            cfg.geglu, cfg.temporal_attention, name=f"attentions_{i}")
        return res, attn, dt, pdt

    @nn.compact
    def __call__(self, x, temb, context, skips=None, upsample_size=None):
        res, attn, dt, pdt = self._factories()
        if self.kind == "down":
            outs = []
            for i in range(self.num_layers):
                x = res(i)(x, temb)
                if self.has_attention:
                    x = attn(i)(x, context)
                outs.append(x)
            if self.resample:
                x = Downsample2D(self.out_channels, dt, pdt, name="downsamplers_0")(x)
                outs.append(x)
            return x, outs
        if self.kind == "mid":
            x = res(0)(x, temb)
            for i in range(self.num_layers):
                x = attn(i)(x, context)
                x = res(i + 1)(x, temb)
            return x
        # up
        skips = list(skips)
        for i in range(self.num_layers):
            s = skips.pop()
            x = jnp.concatenate([x.astype(dt), s.astype(dt)], axis=-1)
            x = res(i)(x, temb)
            if self.has_attention:
                x = attn(i)(x, context)
        if self.resample:
            x = Upsample2D(self.out_channels, dt, pdt, name="upsamplers_0")(x, upsample_size)
        return x


class SpatioTemporalUNet(nn.Module):
    """SVD's denoiser.

    ``SpatioTemporalUNet(cfg).apply({"params": p}, sample, timesteps, context, added_time_ids)``

    Args:
      sample: (B, T, H, W, in_channels) NHWC frames (noisy latents, already scaled by c_in,
        concatenated with the conditioning latent along C).
      timesteps: (B,) or scalar: what diffusers' UNet receives as ``timestep`` (c_noise).
      context: (B, L, D) shared or (B, T, L, D) per-frame cross-attention context.
      added_time_ids: (B, n_ids) micro-conditioning (fps_id, motion_bucket_id, cond_aug).
    Returns:
      (B, T, H, W, out_channels) float32.
    """

    cfg: UNetConfig

    @nn.compact
    def __call__(self, sample, timesteps, context, added_time_ids):
        cfg = self.cfg
        dt, pdt = jnp.dtype(cfg.dtype), jnp.dtype(cfg.param_dtype)
        sample = jnp.asarray(sample)
        if sample.ndim != 5 or sample.shape[-1] != cfg.in_channels:
            raise ValueError(f"sample: expected (B, T, H, W, {cfg.in_channels}), got {sample.shape}")
        B, T, H, W, _ = sample.shape
        timesteps = jnp.asarray(timesteps)
        if timesteps.ndim == 0:
            timesteps = jnp.broadcast_to(timesteps, (B,))
        if timesteps.shape not in ((B,), (1,)):
            raise ValueError(f"timesteps: expected shape ({B},) or (), got {timesteps.shape}")
        timesteps = jnp.broadcast_to(timesteps, (B,))
        context = jnp.asarray(context)
        if context.ndim == 3:
            context = context[:, None]
        if context.ndim != 4 or context.shape[0] != B or context.shape[1] not in (1, T) \
                or context.shape[-1] != cfg.cross_attention_dim:
            raise ValueError(
                f"context: expected (B={B}, L, {cfg.cross_attention_dim}) or (B, T={T}, L, "
                f"{cfg.cross_attention_dim}), got {context.shape}")
        added_time_ids = jnp.asarray(added_time_ids)
        if added_time_ids.shape != (B, cfg.num_added_time_ids):
            raise ValueError(f"added_time_ids: expected ({B}, {cfg.num_added_time_ids}), got {added_time_ids.shape}")

        # 1. time embedding + micro-conditioning, (B, 4*C0), fp32
        c0 = cfg.block_out_channels[0]
        emb = TimestepEmbedding(cfg.time_embed_dim, param_dtype=pdt, name="time_embedding")(
            timestep_embedding(timesteps, c0))
        ids = timestep_embedding(added_time_ids.reshape(-1), cfg.addition_time_embed_dim).reshape(B, -1)
        emb = emb + TimestepEmbedding(cfg.time_embed_dim, param_dtype=pdt, name="add_embedding")(ids)

        # 2. down
        x = nn.Conv(c0, (3, 3), padding=((1, 1), (1, 1)), dtype=dt, param_dtype=pdt, name="conv_in")(sample)
        skips = [x]
        n = len(cfg.block_out_channels)
        for i, btype in enumerate(cfg.down_block_types):
            blk = _Block(cfg, "down", cfg.block_out_channels[i], cfg.layers_per_block[i], btype == DOWN_CROSS,
                         cfg.num_attention_heads[i], cfg.transformer_layers_per_block[i],
                         1e-6 if btype == DOWN_CROSS else 1e-5, i < n - 1, name=f"down_blocks_{i}")
            x, outs = blk(x, emb, context)
            skips.extend(outs)

        # 3. mid
        x = _Block(cfg, "mid", cfg.block_out_channels[-1], 1, True, cfg.num_attention_heads[-1],
                   cfg.transformer_layers_per_block[-1], 1e-5, False, name="mid_block")(x, emb, context)

        # 4. up
        rev = lambda t: tuple(reversed(t))  # noqa: E731
        for i, btype in enumerate(cfg.up_block_types):
            nl = rev(cfg.layers_per_block)[i] + 1
            mine, skips = skips[-nl:], skips[:-nl]
            final = i == n - 1
            size = None if final else tuple(skips[-1].shape[2:4])
            x = _Block(cfg, "up", rev(cfg.block_out_channels)[i], nl, btype == UP_CROSS,
                       rev(cfg.num_attention_heads)[i], rev(cfg.transformer_layers_per_block)[i], 1e-6,
                       not final, name=f"up_blocks_{i}")(x, emb, context, mine, size)

        # 5. out
        x = _group_norm(x.reshape(B * T, H, W, c0), "conv_norm_out", cfg.norm_num_groups, 1e-5, pdt, dt,
                        cfg.fast_norm)
        x = nn.Conv(cfg.out_channels, (3, 3), padding=((1, 1), (1, 1)), dtype=dt, param_dtype=pdt,
                    name="conv_out")(nn.silu(x))
        return x.reshape(B, T, H, W, cfg.out_channels).astype(jnp.float32)


# ---------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------


def _dummy_inputs(cfg: UNetConfig, batch: int = 1, frames: int = 2):
    f = 2 ** (len(cfg.block_out_channels) - 1)
    s = jax.ShapeDtypeStruct
    return (
        s((batch, frames, 2 * f, 2 * f, cfg.in_channels), jnp.float32),
        s((batch,), jnp.float32),
        s((batch, 1, cfg.cross_attention_dim), jnp.float32),
        s((batch, cfg.num_added_time_ids), jnp.float32),
    )


def init_params(cfg: UNetConfig, key) -> dict:
    """Random params: kernels ~ N(0, 1/fan_in) (LeCun normal), biases 0, norm scales 1, mix
    factors 0.5 (the reference's initial alpha).

    Built from one normal draw sliced into leaves inside a single jit: ``model.init`` would
    compile one truncated-normal program per distinct shape (minutes for the full model).
    """
    shapes = param_shapes(cfg)
    flat, treedef = jax.tree_util.tree_flatten_with_path(shapes)
    names = [jax.tree_util.keystr(p) for p, _ in flat]
    leaves = [x for _, x in flat]
    pdt = jnp.dtype(cfg.param_dtype)
    is_kernel = [n.endswith("['kernel']") for n in names]
    total = sum(int(np.prod(x.shape)) for x, k in zip(leaves, is_kernel) if k)

    def build(key):
        noise = jax.random.normal(key, (total,), pdt)
        out, off = [], 0
        for name, x, kern in zip(names, leaves, is_kernel):
            size = int(np.prod(x.shape))
            if kern:
                fan_in = int(np.prod(x.shape[:-1]))
                out.append((noise[off:off + size] / np.sqrt(fan_in)).reshape(x.shape).astype(pdt))
                off += size
            elif name.endswith("['scale']"):
                out.append(jnp.ones(x.shape, pdt))
            elif name.endswith("['mix_factor']"):
                out.append(jnp.full(x.shape, 0.5, pdt))
            else:
                out.append(jnp.zeros(x.shape, pdt))
        return jax.tree_util.tree_unflatten(treedef, out)

    return build_on_host(build, key)


def build_on_host(build, key):
    """``jax.jit(build)(key)`` compiled for and run on the host CPU, the result placed on the
    default device. The one-draw init programs slice one normal vector into hundreds of leaves;
    XLA's GPU compiler fuses those slices into one kernel with that many outputs: for the full
    SVD UNet it compiled for 5 min 54 s on an H100 and then ptxas failed (2026-12-23). The CPU
    backend compiles the same program in seconds; threefry gives the same bits on any backend."""
    dev = jax.devices()[0]
    if dev.platform == "cpu":
        return jax.jit(build)(key)
    cpu = jax.devices("cpu")[0]
    with jax.default_device(cpu):
        out = jax.jit(build)(jax.device_put(key, cpu))
    return jax.device_put(out, dev)


def param_shapes(cfg: UNetConfig) -> dict:
    """Param pytree of ``jax.ShapeDtypeStruct`` (nothing materialised)."""
    model = SpatioTemporalUNet(cfg)
    return jax.eval_shape(model.init, jax.random.PRNGKey(0), *_dummy_inputs(cfg))["params"]


def count_params(tree) -> int:
    return int(sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(tree)))
