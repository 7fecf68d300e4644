"""Fine-tuning the video model: trainable masks, optimizer, TrainState and a pure train step.

What one step computes (Dreamitate's released ``basile_svd_finetune.yaml``, i.e. sgm's
``DiffusionEngine`` with ``StandardDiffusionLoss``; EDM maths in :mod:`.edm`):

1. frames (B, T, H, W, 3) uint8 -> [-1, 1] -> **frozen** VAE encoder -> a sample of the
   posterior (sgm's ``AutoencodingEngine`` + ``DiagonalGaussianRegularizer(sample=True)``)
   times ``scaling_factor`` (0.18215) = ``x0`` (B, T, h, w, 4);
2. the two conditioning frames (B, 2, H, W, 3): the clean ones through the **frozen** image
   embedder -> tokens (B, 2, L, D); the noise-augmented ones (``+ cond_aug * N(0, 1)``,
   cond_aug = 0.02) through the VAE encoder, posterior **mode**, unscaled
   (``AutoencoderKLModeOnly``) -> concat latents (B, 2, h, w, 4); frame ``t`` takes view
   ``batch["view"][b, t]`` of both (Dreamitate's stereo packing: 13 frames view 1, 12 view 2);
3. both conditionings dropped to zero per clip with probability 0.1 (CFG training);
4. ``added_time_ids = (fps_id, motion_bucket_id, cond_aug)`` per clip;
5. :func:`.edm.edm_loss` (one log-normal sigma per clip, v-scaling EDM preconditioning);
6. gradients **only of the trainable params**, global-norm clipping, Adam(W), optional EMA.

Step 1's encoder output (the posterior's mean and log-variance) never changes for a clip,
so ``dreamitate train-video`` keeps it per clip in a :class:`LatentCache` and hands the step
``latent_mean`` / ``latent_logvar`` in place of the frames after a clip's first draw (the
posterior sample and the rest of steps 1-4 stay per step).

Steps 1-4 run outside ``value_and_grad`` (nothing is differentiated through the frozen
encoders) and the UNet's params are split into two trees, ``state.params`` (trainable) and
``state.frozen`` (the rest, plus VAE and embedder): gradients, the gradient norm, Adam's
moments and the EMA exist only for the trainable leaves, and the backward pass computes no
weight gradient for a frozen leaf (only the activation gradients that flow through it).
``benchmarks/train_step.py --small`` measures it from the compiled programs (XLA:CPU, tiny
2-level UNet, 25 x 32 x 32): ``attention`` 21.80 GFLOP vs ``all`` 27.57 GFLOP per step (a
naive full-tree gradient + ``optax.multi_transform`` mask compiles to the same 21.79 GFLOP:
XLA dead-code-eliminates gradients that are zeroed, so the split's gain is the optimizer
state and the pytree bookkeeping, not FLOPs).

Trainable subsets (:func:`trainable_mask`, over the UNet param tree of :mod:`.unet`, whose
names mirror diffusers' ``UNetSpatioTemporalConditionModel``):

* ``"attention"`` -- the paper (method section: "the encoder and decoder are frozen such that
  only the spatial/temporal attention layers are fine-tuned", following Generative Camera Dolly): the ``attn1`` (self-attention) and
  ``attn2`` (cross-attention) modules -- ``to_q``, ``to_k``, ``to_v``, ``to_out_0`` -- of
  every spatial ``transformer_blocks_*`` and temporal ``temporal_transformer_blocks_*``
  block inside every ``attentions_*`` (``TransformerSpatioTemporalModel``) of the down, mid
  and up blocks. Norms, feed-forwards, ``proj_in``/``proj_out``, ``time_pos_embed`` and the
  ``time_mixer`` are frozen. (SVD-XT: 64 attention modules in 16 transformers, 199.9 M
  of the UNet's 1,524.6 M params.)
* ``"transformer"`` -- every param under an ``attentions_*`` module (the whole spatial +
  temporal transformers: attention, feed-forwards, norms, projections, mixers; SVD-XT 770.4 M).
* ``"temporal"`` -- the layers SVD adds to the image model: ``temporal_res_block``,
  ``temporal_transformer_blocks_*``, ``time_pos_embed`` and every ``time_mixer`` (656.1 M).
* ``"all"`` -- the whole UNet (what the released code trains: sgm optimises every
  ``model.diffusion_model`` param).

The VAE is always frozen; the image embedder is frozen unless ``TrainConfig.train_embedder``
(for small configs trained from scratch with :class:`.embedder.SmallImageEncoder`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import struct
import time
from typing import Any, Callable, Mapping

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import traverse_util

from . import edm
from . import embedder as emb_lib
from . import vae as vae_lib
from .sharding import MODEL_BATCH_KEYS

__all__ = [
    "TRAINABLE",
    "REMAT_POLICIES",
    "TASK_STEPS",
    "TrainConfig",
    "TrainState",
    "trainable_mask",
    "pipeline_mask",
    "split_params",
    "merge_params",
    "make_schedule",
    "make_optimizer",
    "init_train_state",
    "abstract_train_state",
    "step_key",
    "encode_batch",
    "encode_clip_latents",
    "LatentCache",
    "make_loss_fn",
    "make_train_step",
    "ema_decay_at",
    "full_params",
    "EventWriter",
    "count_leaves",
]

TRAINABLE = ("attention", "transformer", "temporal", "all")
# "none": no rematerialisation; "blocks": nn.remat around every ResBlock / transformer of the
# UNet (UNetConfig.remat); other names: jax.checkpoint around the whole UNet with that
# jax.checkpoint_policies policy.
REMAT_POLICIES = (
    "none",
    "blocks",
    "dots_saveable",
    "dots_with_no_batch_dims_saveable",
    "checkpoint_dots",
    "checkpoint_dots_with_no_batch_dims",
)

# Appendix A, "Hyperparameters for Video Model Training" (full data sets): training steps of
# the evaluation checkpoint. Resolution 768x448, lr 1e-5, batch 4 for every task; fps and
# motion bucket live in dreamitate_jax.data.clips.TASK_PRESETS.
TASK_STEPS = {"rotation": 16384, "scooping": 16384, "sweeping": 16384, "push_shape": 17408}


def _task_key(task: str) -> str:
    key = task.replace("-", "_").lower()
    if key not in TASK_STEPS:
        raise ValueError(f"task: unknown task {task!r}; known: {sorted(TASK_STEPS)}")
    return key


# --------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything about a fine-tuning run except the networks' sizes (PipelineConfig).

    Defaults: the paper's full config (Appendix A; the released yaml: ``torch.optim.Adam``,
    constant lr 1e-5, no EMA). ``warmup_steps`` ramps the lr linearly from 0 (0 = none);
    ``schedule`` "constant" or "cosine" (to ``lr * end_lr_factor`` at ``steps``).
    ``grad_clip`` is the global-norm clip (None: off; the released code does not clip).
    ``ema_decay`` None disables the EMA copy; ``ema_warmup`` ramps the decay of step t as
    ``min(ema_decay, (1 + t) / (10 + t))`` (the convention of diffusers' EMAModel and timm), so a
    short run's EMA is not dominated by the random init: at a constant 0.999 the init still
    weighs 0.999^1000 = 37% after 1000 steps. ``compute_dtype`` overrides the UNet's compute
    dtype ("bfloat16" on GPU); params and optimizer state stay fp32.
    ``vae_encode_chunk``: frames encoded at a time by the frozen VAE (lax.map; bounds memory).
    """

    task: str = "push_shape"
    width: int = 768
    height: int = 448
    batch_size: int = 4
    steps: int = 17408
    lr: float = 1e-5
    warmup_steps: int = 0
    schedule: str = "constant"
    end_lr_factor: float = 0.0
    optimizer: str = "adam"
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    weight_decay: float = 0.0
    grad_clip: float | None = 1.0
    ema_decay: float | None = None
    ema_warmup: bool = True
    trainable: str = "attention"
    train_embedder: bool = False
    remat: str = "none"
    compute_dtype: str | None = None
    vae_encode_chunk: int | None = None
    sample_latents: bool = True
    edm: edm.EDMConfig = edm.EDMConfig()
    seed: int = 0
    # run bookkeeping (used by experiments/train_video.py)
    log_every: int = 10
    checkpoint_every: int = 500
    keep_checkpoints: int = 3
    sample_every: int = 2000

    def __post_init__(self):
        _task_key(self.task)
        for name in ("width", "height", "batch_size", "steps"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"TrainConfig.{name}: must be positive, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"TrainConfig.lr: must be positive, got {self.lr}")
        if self.warmup_steps < 0:
            raise ValueError(f"TrainConfig.warmup_steps: must be >= 0, got {self.warmup_steps}")
        if self.schedule not in ("constant", "cosine"):
            raise ValueError(f"TrainConfig.schedule: {self.schedule!r}, expected 'constant' or 'cosine'")
        if self.optimizer not in ("adam", "adamw"):
            raise ValueError(f"TrainConfig.optimizer: {self.optimizer!r}, expected 'adam' or 'adamw'")
        if self.trainable not in TRAINABLE:
            raise ValueError(f"TrainConfig.trainable: {self.trainable!r}, expected one of {TRAINABLE}")
        if self.remat not in REMAT_POLICIES:
            raise ValueError(f"TrainConfig.remat: {self.remat!r}, expected one of {REMAT_POLICIES}")
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise ValueError(f"TrainConfig.grad_clip: must be positive or None, got {self.grad_clip}")
        if self.ema_decay is not None and not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"TrainConfig.ema_decay: must be in [0, 1) or None, got {self.ema_decay}")
        if self.compute_dtype is not None:
            try:
                jnp.dtype(self.compute_dtype)
            except TypeError as e:
                raise ValueError(f"TrainConfig.compute_dtype: not a dtype: {self.compute_dtype!r}") from e
        if self.vae_encode_chunk is not None and self.vae_encode_chunk < 1:
            raise ValueError(f"TrainConfig.vae_encode_chunk: must be >= 1 or None, got {self.vae_encode_chunk}")
        for name in ("log_every", "checkpoint_every", "keep_checkpoints", "sample_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"TrainConfig.{name}: must be >= 1, got {getattr(self, name)}")

    @classmethod
    def paper(cls, task: str, **overrides) -> "TrainConfig":
        """The paper's per-task preset (Appendix A): 768x448, lr 1e-5, batch 4, the table's steps."""
        key = _task_key(task)
        kw = dict(task=key, width=768, height=448, batch_size=4, steps=TASK_STEPS[key], lr=1e-5)
        kw.update(overrides)
        return cls(**kw)

    @property
    def fps_id(self) -> int:
        from ..data.clips import task_spec

        return int(task_spec(self.task).fps)

    @property
    def motion_bucket_id(self) -> int:
        from ..data.clips import task_spec

        return int(task_spec(self.task).motion_bucket_id)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        return d

    @classmethod
    def from_json(cls, d: Mapping[str, Any], source: str = "train config") -> "TrainConfig":
        d = dict(d)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"{source}: unknown TrainConfig fields {unknown}")
        if "edm" in d and isinstance(d["edm"], Mapping):
            d["edm"] = edm.EDMConfig(**d["edm"])
        try:
            return cls(**d)
        except TypeError as e:
            raise ValueError(f"{source}: {e}") from None


# --------------------------------------------------------------------------- masks


def _is_attention_path(path: tuple[str, ...]) -> bool:
    for i, k in enumerate(path):
        if k in ("attn1", "attn2") and i >= 1 and (
            path[i - 1].startswith("transformer_blocks_") or path[i - 1].startswith("temporal_transformer_blocks_")
        ):
            return any(p.startswith("attentions_") for p in path[: i - 1])
    return False


def _is_transformer_path(path: tuple[str, ...]) -> bool:
    return any(p.startswith("attentions_") for p in path)


def _is_temporal_path(path: tuple[str, ...]) -> bool:
    return any(
        p in ("temporal_res_block", "time_pos_embed", "time_mixer") or p.startswith("temporal_transformer_blocks_")
        for p in path
    )


_MASK_FNS = {
    "attention": _is_attention_path,
    "transformer": _is_transformer_path,
    "temporal": _is_temporal_path,
    "all": lambda path: True,
}


def trainable_mask(unet_params, which: str):
    """Bool pytree (the structure of ``unet_params``): True where ``which`` trains the leaf.

    ``which`` in :data:`TRAINABLE` (see the module docstring for exactly what each covers).
    """
    if which not in _MASK_FNS:
        raise ValueError(f"trainable_mask: which={which!r}, expected one of {TRAINABLE}")
    flat = traverse_util.flatten_dict(flax.core.unfreeze(unet_params))
    fn = _MASK_FNS[which]
    mask = {k: bool(fn(tuple(str(p) for p in k))) for k in flat}
    if not any(mask.values()):
        raise ValueError(f"trainable_mask: {which!r} selects no parameter of this UNet")
    return traverse_util.unflatten_dict(mask)


def pipeline_mask(params, which: str, train_embedder: bool = False):
    """Mask over pipeline params ``{"unet", "vae", "embedder"}``: the UNet by ``which``, the
    VAE never, the embedder iff ``train_embedder``."""
    for k in ("unet", "vae", "embedder"):
        if k not in params:
            raise ValueError(f"pipeline params: missing {k!r} (have {sorted(params)})")
    out = {"unet": trainable_mask(params["unet"], which)}
    out["vae"] = jax.tree_util.tree_map(lambda _: False, flax.core.unfreeze(params["vae"]))
    out["embedder"] = jax.tree_util.tree_map(lambda _: bool(train_embedder), flax.core.unfreeze(params["embedder"]))
    for k in params:
        if k not in out:
            out[k] = jax.tree_util.tree_map(lambda _: False, flax.core.unfreeze(params[k]))
    return out


def split_params(params, mask):
    """(trainable, frozen): two nested dicts holding the leaves where mask is True / False."""
    flat = traverse_util.flatten_dict(flax.core.unfreeze(params))
    fm = traverse_util.flatten_dict(flax.core.unfreeze(mask))
    if set(flat) != set(fm):
        raise ValueError("split_params: mask and params have different structures")
    a = {k: v for k, v in flat.items() if fm[k]}
    b = {k: v for k, v in flat.items() if not fm[k]}
    return traverse_util.unflatten_dict(a), traverse_util.unflatten_dict(b)


def merge_params(trainable, frozen):
    """Inverse of :func:`split_params`."""
    fa = traverse_util.flatten_dict(trainable)
    fb = traverse_util.flatten_dict(frozen)
    both = set(fa) & set(fb)
    if both:
        raise ValueError(f"merge_params: {len(both)} leaves in both trees, e.g. {'/'.join(next(iter(both)))}")
    return traverse_util.unflatten_dict({**fa, **fb})


def count_leaves(tree) -> int:
    """Number of scalars in a pytree."""
    return int(sum(int(np.prod(np.shape(x))) for x in jax.tree_util.tree_leaves(tree)))


# --------------------------------------------------------------------------- optimizer


def make_schedule(cfg: TrainConfig) -> optax.Schedule:
    """Learning rate per step: linear warmup from 0 over ``warmup_steps``, then constant or cosine."""
    if cfg.schedule == "constant":
        main = optax.constant_schedule(cfg.lr)
    else:
        main = optax.cosine_decay_schedule(cfg.lr, max(cfg.steps - cfg.warmup_steps, 1), alpha=cfg.end_lr_factor)
    if cfg.warmup_steps == 0:
        return main
    warm = optax.linear_schedule(0.0, cfg.lr, cfg.warmup_steps)
    return optax.join_schedules([warm, main], [cfg.warmup_steps])


def make_optimizer(cfg: TrainConfig, mask=None) -> optax.GradientTransformation:
    """Global-norm clipping + Adam / AdamW with :func:`make_schedule`.

    ``mask`` None: the transformation for a tree that holds only trainable leaves (what the
    train step uses, see :func:`split_params`). With a bool ``mask`` of a full param tree,
    ``optax.multi_transform`` applies it to the True leaves and zeroes the updates of the
    rest (``optax.set_to_zero``; no optimizer state is kept for them) -- for callers that
    keep one tree.
    """
    sched = make_schedule(cfg)
    parts = []
    if cfg.grad_clip is not None:
        parts.append(optax.clip_by_global_norm(cfg.grad_clip))
    if cfg.optimizer == "adam":
        parts.append(optax.adam(sched, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps))
    else:
        parts.append(optax.adamw(sched, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay))
    tx = optax.chain(*parts)
    if mask is None:
        return tx
    labels = jax.tree_util.tree_map(lambda m: "train" if m else "freeze", mask)
    return optax.multi_transform({"train": tx, "freeze": optax.set_to_zero()}, labels)


# --------------------------------------------------------------------------- state


@flax.struct.dataclass
class TrainState:
    """Everything that changes during training (a pytree; what a checkpoint holds).

    step: () int32, the number of updates applied.
    params: trainable leaves of the pipeline params (nested dict, see :func:`split_params`).
    frozen: the other leaves (frozen UNet part, VAE, frozen embedder).
    opt_state: optax state of ``params``.
    ema_params: EMA of ``params`` (same structure) or None.
    rng: (2,) uint32 base PRNG key; step ``s`` uses :func:`step_key` = fold_in(rng, s).
    """

    step: jax.Array
    params: Any
    frozen: Any
    opt_state: Any
    ema_params: Any
    rng: jax.Array


def init_train_state(params, cfg: TrainConfig, key=None) -> TrainState:
    """Split pipeline ``params`` ({"unet", "vae", "embedder"}) by the config's mask and
    initialise the optimizer (and the EMA copy). One jitted program (no per-leaf dispatch);
    works under ``jax.eval_shape`` for an abstract restore target.

    The state holds ``params``' arrays themselves (no copy: the full SVD model is large), and
    :func:`make_train_step` donates its input state -- after the first step the arrays of
    ``params`` are deleted; pass a copy to keep using them."""
    mask = pipeline_mask(params, cfg.trainable, cfg.train_embedder)
    trainable, frozen = split_params(params, mask)
    tx = make_optimizer(cfg)
    key = jax.random.PRNGKey(cfg.seed) if key is None else key

    @jax.jit
    def build(trainable, key):
        ema = jax.tree_util.tree_map(lambda x: x + 0, trainable) if cfg.ema_decay is not None else None
        return jnp.zeros((), jnp.int32), tx.init(trainable), ema, jnp.asarray(key, jnp.uint32)

    step, opt_state, ema, rng = build(trainable, key)
    return TrainState(step=step, params=trainable, frozen=frozen, opt_state=opt_state, ema_params=ema, rng=rng)


def abstract_train_state(pcfg, cfg: TrainConfig):
    """``jax.ShapeDtypeStruct`` pytree of the TrainState of a fresh run (nothing computed):
    the target to restore a checkpoint into without initialising the networks."""
    from . import pipeline as pipe

    def fresh(key):
        return init_train_state(pipe.init_pipeline_params(pcfg, key), cfg, key)

    return jax.eval_shape(fresh, jax.random.PRNGKey(0))


def ema_decay_at(tcfg: TrainConfig, step):
    """The EMA decay applied at (0-based) ``step``: ``ema_decay``, ramped up by ``ema_warmup``."""
    if tcfg.ema_decay is None:
        raise ValueError("ema_decay_at: TrainConfig.ema_decay is None (no EMA)")
    if not tcfg.ema_warmup:
        return jnp.asarray(tcfg.ema_decay, jnp.float32)
    t = jnp.asarray(step, jnp.float32)
    return jnp.minimum(jnp.float32(tcfg.ema_decay), (1.0 + t) / (10.0 + t))


def full_params(state: TrainState, ema: bool = False):
    """The pipeline params {"unet", "vae", "embedder"} (with the EMA weights if ``ema``)."""
    p = state.ema_params if (ema and state.ema_params is not None) else state.params
    return merge_params(p, state.frozen)


def step_key(state: TrainState):
    """The PRNG key of the step that ``state`` is about to take (a pure function of the state)."""
    return jax.random.fold_in(state.rng, state.step)


# --------------------------------------------------------------------------- the step


def _unit(images):
    images = jnp.asarray(images)
    if images.dtype == jnp.uint8:
        return images.astype(jnp.float32) / 127.5 - 1.0
    return images.astype(jnp.float32)


def _encode_frames(vae_params, vcfg, frames, chunk):
    """frames (N, H, W, 3) in [-1, 1] -> (mean, logvar) each (N, h, w, C); ``chunk`` frames at a time."""
    n = frames.shape[0]
    if chunk is None or chunk >= n:
        return vae_lib.encode(vae_params, vcfg, frames)
    pad = (-n) % chunk
    fp = jnp.concatenate([frames, jnp.zeros((pad,) + frames.shape[1:], frames.dtype)]) if pad else frames
    fp = fp.reshape((-1, chunk) + frames.shape[1:])
    mean, logvar = jax.lax.map(lambda f: vae_lib.encode(vae_params, vcfg, f), fp)
    rs = lambda a: a.reshape((-1,) + a.shape[2:])[:n]  # noqa: E731
    return rs(mean), rs(logvar)


_COND_KEYS = tuple(k for k in MODEL_BATCH_KEYS if k != "frames")  # what the step reads besides the frames


def encode_clip_latents(vae_params, vcfg, frames, chunk=None):
    """The frozen VAE's posterior of whole clips: ``frames (B, T, H, W, 3)`` (uint8, or floats
    in [-1, 1]) -> ``(mean, logvar)`` each ``(B, T, h, w, C)``, ``chunk`` frames at a time."""
    f = _unit(frames)
    b, t = f.shape[:2]
    mean, logvar = _encode_frames(vae_params, vcfg, f.reshape((b * t,) + f.shape[2:]), chunk)
    return mean.reshape((b, t) + mean.shape[1:]), logvar.reshape((b, t) + logvar.shape[1:])


def encode_batch(params, pcfg, tcfg: TrainConfig, batch: Mapping[str, Any], key):
    """Frozen encoders: a loader batch -> ``(x0, cond)`` for :func:`.edm.edm_loss`.

    params: pipeline params (or at least "vae", and "embedder" unless it is trained).
    batch: frames (B, T, H, W, 3) uint8 -- or, in their place, the VAE posterior of those
    frames as ``latent_mean`` / ``latent_logvar`` (B, T, h, w, C) (:class:`LatentCache`) --,
    cond_images (B, 2, H, W, 3) uint8, view (B, T) int, fps_id (B,), motion_bucket_id (B,).
    Returns x0 (B, T, h, w, C) scaled latents and :class:`.edm.Conditioning` (concat
    (B, T, h, w, C), context (B, T, L, D) -- or, when the embedder is trained, its CFG keep
    mask (B, T, 1, 1) and the loss computes the tokens -- added_time_ids (B, 3)), CFG
    dropout applied.
    The returned arrays carry ``stop_gradient``.
    """
    cached = "latent_mean" in batch
    need = (("latent_mean", "latent_logvar") if cached else ("frames",)) + _COND_KEYS
    for k in need:
        if k not in batch:
            raise ValueError(f"batch: missing {k!r} (have {sorted(batch)})")
    cond_images = _unit(batch["cond_images"])
    if cond_images.ndim != 5 or cond_images.shape[1] < 1:
        raise ValueError(f"batch: cond_images {cond_images.shape} must be (B, V, H, W, 3)")
    vcfg = pcfg.vae
    if cached:
        mean = jnp.asarray(batch["latent_mean"], jnp.float32)
        logvar = jnp.asarray(batch["latent_logvar"], jnp.float32)
        if mean.ndim != 5 or logvar.shape != mean.shape:
            raise ValueError(f"batch: latent_mean {mean.shape} / latent_logvar {logvar.shape} must both be "
                             "(B, T, h, w, C)")
    else:
        frames = jnp.asarray(batch["frames"])
        if frames.ndim != 5:
            raise ValueError(f"batch: frames {frames.shape} must be (B, T, H, W, 3)")
        mean, logvar = encode_clip_latents(params["vae"], vcfg, frames, tcfg.vae_encode_chunk)
    b, nv, h, w = cond_images.shape[:4]
    k_lat, k_aug, k_drop = jax.random.split(key, 3)
    t = mean.shape[1]
    z = vae_lib.posterior_sample(k_lat, mean, logvar) if tcfg.sample_latents else mean
    x0 = vae_lib.to_diffusion_latent(z, vcfg)

    cond_flat = cond_images.reshape(b * nv, h, w, 3)
    aug = edm.noise_augment(k_aug, cond_flat, tcfg.edm.cond_aug)
    cmean, _ = _encode_frames(params["vae"], vcfg, aug, tcfg.vae_encode_chunk)
    lat = vae_lib.posterior_mode(cmean, None).reshape((b, nv) + cmean.shape[1:])
    view = jnp.asarray(batch["view"], jnp.int32)
    concat = jnp.take_along_axis(lat, view.reshape(b, t, 1, 1, 1), axis=1)  # (B, T, h, w, C)

    if tcfg.train_embedder:
        # placeholder of ones: after the CFG dropout below it is the per-clip keep mask
        # (B, T, 1, 1) that make_loss_fn multiplies the trained embedder's tokens by
        ctx = jnp.ones((b, t, 1, 1), jnp.float32)
    else:
        tokens = emb_lib.embed_images(params["embedder"], pcfg.embedder, cond_flat)
        tokens = tokens.reshape((b, nv) + tokens.shape[1:])
        ctx = jnp.take_along_axis(tokens, view.reshape(b, t, 1, 1), axis=1)  # (B, T, L, D)
    ids = jnp.stack(
        [
            jnp.asarray(batch["fps_id"], jnp.float32).reshape(b),
            jnp.asarray(batch["motion_bucket_id"], jnp.float32).reshape(b),
            jnp.full((b,), tcfg.edm.cond_aug, jnp.float32),
        ],
        axis=1,
    )
    cond = edm.Conditioning(concat.astype(jnp.float32), ctx.astype(jnp.float32), ids)
    cond = edm.conditioning_dropout(k_drop, cond, tcfg.edm.ucg_rate_context, tcfg.edm.ucg_rate_concat)
    return jax.lax.stop_gradient(x0.astype(jnp.float32)), jax.tree_util.tree_map(jax.lax.stop_gradient, cond)


class LatentCache:
    """The frozen VAE's posterior (mean, log-variance) of each training clip, encoded the first
    time the clip is drawn and kept on the host, so that later steps skip the VAE encoder.

    The VAE is frozen and the clips are not augmented (``dreamitate_jax.data``: a clip is a
    pure function of its episode and start), so a clip's latents never change; only the
    posterior *sample* and the noise-augmented conditioning frames are drawn anew each step
    (:func:`encode_batch` does both from the cached posterior). Clips are encoded one at a
    time inside one program (``lax.map``), so a clip's latents do not depend on the batch it
    first came in: a resumed run rebuilds the cache to the same values.

    ``batch(vae_params, arrays) -> dict`` returns the step's model batch (``frames`` replaced
    by ``latent_mean`` / ``latent_logvar``) from a loader batch (its ``clip_index`` names the
    clips). At most ``max_bytes`` are kept; a clip that does not fit is encoded again each
    time it is drawn (``stats()`` counts them). One process only (a multi-host run gathers no
    latents to its hosts; leave the cache off there).
    """

    def __init__(self, pcfg, tcfg: TrainConfig, max_bytes: float = 8e9):
        if max_bytes < 0:
            raise ValueError(f"LatentCache: max_bytes must be >= 0, got {max_bytes}")
        vcfg, chunk = pcfg.vae, tcfg.vae_encode_chunk

        def encode(vae_params, frames):  # (B, T, H, W, 3) uint8, one clip at a time
            one = lambda f: encode_clip_latents(vae_params, vcfg, f[None], chunk)  # noqa: E731
            mean, logvar = jax.lax.map(one, frames)
            return mean[:, 0], logvar[:, 0]

        self._encode = jax.jit(encode)
        self.max_bytes = float(max_bytes)
        self._store: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.nbytes = 0
        self.hits = self.misses = self.overflow = 0

    def __len__(self) -> int:
        return len(self._store)

    def stats(self) -> dict:
        return dict(clips=len(self._store), mbytes=self.nbytes / 1e6, hits=self.hits, misses=self.misses,
                    overflow=self.overflow)

    def _put(self, c: int, m1: np.ndarray, lv1: np.ndarray) -> None:
        size = m1.nbytes + lv1.nbytes
        if self.nbytes + size <= self.max_bytes:
            self._store[c] = (m1, lv1)
            self.nbytes += size
        else:
            self.overflow += 1

    def latents(self, vae_params, arrays: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """``(mean, logvar)`` float32 ``(B, T, h, w, C)`` of the batch's clips."""
        if "clip_index" not in arrays:
            raise ValueError(f"LatentCache: the batch needs 'clip_index' (have {sorted(arrays)})")
        ids = [int(i) for i in np.asarray(arrays["clip_index"]).reshape(-1)]
        todo = [j for j, c in enumerate(ids) if c not in self._store]
        fresh = {}
        if todo and "frames" not in arrays:
            raise ValueError(f"LatentCache: clips {[ids[j] for j in todo][:5]} are not cached and the batch has no "
                             "'frames' to encode them from (fill() the cache first, or load frames)")
        if todo:
            # the missing clips, padded to the batch's size with its first (one program shape)
            pick = np.asarray(todo + [todo[0]] * (len(ids) - len(todo)))
            m, lv = jax.device_get(self._encode(vae_params, np.asarray(arrays["frames"])[pick]))
            for n, j in enumerate(todo):
                fresh[ids[j]] = (np.asarray(m[n], np.float32), np.asarray(lv[n], np.float32))
        self.hits += len(ids) - len(todo)
        self.misses += len(todo)
        for c, (m1, lv1) in fresh.items():
            self._put(c, m1, lv1)
        get = lambda c: self._store[c] if c in self._store else fresh[c]  # noqa: E731
        return (np.stack([get(c)[0] for c in ids]), np.stack([get(c)[1] for c in ids]))

    def fill(self, vae_params, loader, workers: int | None = None) -> bool:
        """Encode every clip of ``loader`` now, ``loader.batch_size`` at a time, the clips packed
        on ``workers`` threads (``loader.load_full``). True when all of them fit: a loader made
        with ``frames=False`` has then kept every clip's frameless part, and no step packs or
        decodes a clip again. Clips already cached are skipped."""
        from concurrent.futures import ThreadPoolExecutor

        todo = [c for c in range(loader.n_clips) if c not in self._store]
        bs = max(int(loader.batch_size), 1)
        with ThreadPoolExecutor(max(int(workers or loader.workers), 1)) as pool:
            for i in range(0, len(todo), bs):
                ids = todo[i:i + bs]
                frames = np.stack([c.frames for c in pool.map(loader.load_full, ids)])
                if len(ids) < bs:  # the encoder's one program shape: pad with the first clip
                    frames = np.concatenate([frames, np.repeat(frames[:1], bs - len(ids), 0)])
                m, lv = jax.device_get(self._encode(vae_params, frames))
                self.misses += len(ids)
                for n, c in enumerate(ids):
                    self._put(c, np.asarray(m[n], np.float32), np.asarray(lv[n], np.float32))
                if any(c not in self._store for c in ids):
                    break  # full: the rest would be encoded for nothing
        return all(c in self._store for c in range(loader.n_clips))

    def placeholder_batch(self, vae_params, arrays: Mapping[str, Any], frame_hw: tuple[int, int]) -> dict:
        """What :meth:`batch` returns for the loader batch ``arrays`` (no frames needed), with
        zero latents of the shapes and dtypes the encoder gives ``frame_hw`` = (H, W) frames:
        a batch to compile the train step with before the cache is filled."""
        b, t = np.asarray(arrays["view"]).shape[:2]
        m, lv = jax.eval_shape(self._encode, vae_params, jax.ShapeDtypeStruct((b, t) + tuple(frame_hw) + (3,), jnp.uint8))
        out = {k: arrays[k] for k in _COND_KEYS}
        out["latent_mean"], out["latent_logvar"] = np.zeros(m.shape, np.float32), np.zeros(lv.shape, np.float32)
        return out

    def batch(self, vae_params, arrays: Mapping[str, Any]) -> dict:
        """The train step's batch: ``arrays``' model entries with the frames' cached latents."""
        mean, logvar = self.latents(vae_params, arrays)
        out = {k: arrays[k] for k in _COND_KEYS}
        out["latent_mean"], out["latent_logvar"] = mean, logvar
        return out


def _unet_cfg(pcfg, tcfg: TrainConfig):
    ucfg = pcfg.unet
    kw = {}
    if ucfg.temporal_attention == "auto":
        # the Pallas temporal-attention kernel is an inference speed-up: its backward pass is XLA's
        # attention anyway, and GSPMD cannot partition a Pallas call over the data mesh
        kw["temporal_attention"] = "xla"
    if tcfg.remat == "blocks":
        kw["remat"] = True
    if tcfg.compute_dtype is not None:
        kw["dtype"] = tcfg.compute_dtype
    return dataclasses.replace(ucfg, **kw) if kw else ucfg


def make_loss_fn(pcfg, tcfg: TrainConfig) -> Callable:
    """``loss_fn(trainable, frozen, x0, cond, batch, key) -> loss``: the EDM loss of the UNet
    with ``merge_params(trainable, frozen)``; differentiate w.r.t. ``trainable`` only."""
    apply_fn = edm.unet_apply_fn(_unet_cfg(pcfg, tcfg))
    if tcfg.remat not in ("none", "blocks"):
        policy = getattr(jax.checkpoint_policies, tcfg.remat)
        apply_fn = jax.checkpoint(apply_fn, policy=policy)

    def loss_fn(trainable, frozen, x0, cond, batch, key):
        params = merge_params(trainable, frozen)
        if tcfg.train_embedder:
            # the embedder learns: tokens of the clean conditioning frames, computed here
            # (inside the gradient); cond.context is encode_batch's keep mask (B, T, 1, 1)
            ci = _unit(batch["cond_images"])
            b, nv = ci.shape[:2]
            t = x0.shape[1]
            tokens = emb_lib.embed_images(params["embedder"], pcfg.embedder, ci.reshape((b * nv,) + ci.shape[2:]))
            tokens = tokens.reshape((b, nv) + tokens.shape[1:])
            view = jnp.asarray(batch["view"], jnp.int32)
            ctx = jnp.take_along_axis(tokens, view.reshape(b, t, 1, 1), axis=1)
            cond = cond._replace(context=ctx * cond.context.astype(ctx.dtype))
        return edm.edm_loss(apply_fn, params["unet"], x0, cond, key, tcfg.edm)

    return loss_fn


def make_train_step(pcfg, tcfg: TrainConfig, *, jit: bool = True, donate: bool = True,
                    in_shardings=None, out_shardings=None) -> Callable:
    """``train_step(state, batch, key) -> (state, metrics)``, pure (jitted unless ``jit=False``).

    ``key`` is the step's PRNG key (use :func:`step_key`); metrics: loss, grad_norm (before
    clipping), lr (of this step), param_norm. ``in_shardings`` / ``out_shardings`` pass
    through to ``jax.jit`` (see :mod:`.sharding`).
    """
    tx = make_optimizer(tcfg)
    sched = make_schedule(tcfg)
    loss_fn = make_loss_fn(pcfg, tcfg)
    grad_fn = jax.value_and_grad(loss_fn)

    def train_step(state: TrainState, batch, key):
        k_enc, k_loss = jax.random.split(key)
        x0, cond = encode_batch(state.frozen, pcfg, tcfg, batch, k_enc)
        loss, grads = grad_fn(state.params, state.frozen, x0, cond, batch, k_loss)
        gnorm = optax.tree.norm(grads)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        ema = state.ema_params
        if ema is not None:
            ema = optax.incremental_update(params, ema, 1.0 - ema_decay_at(tcfg, state.step))
        metrics = {
            "loss": loss,
            "grad_norm": gnorm,
            "lr": jnp.asarray(sched(state.step), jnp.float32),
            "param_norm": optax.tree.norm(params),
        }
        new = state.replace(step=state.step + 1, params=params, opt_state=opt_state, ema_params=ema)
        return new, metrics

    if not jit:
        return train_step
    kw = {}
    if in_shardings is not None:
        kw["in_shardings"] = in_shardings
    if out_shardings is not None:
        kw["out_shardings"] = out_shardings
    return jax.jit(train_step, donate_argnums=(0,) if donate else (), **kw)


# --------------------------------------------------------------------------- TensorBoard events


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _field(num: int, wire: int, payload: bytes) -> bytes:
    return _varint((num << 3) | wire) + payload


def _len_field(num: int, data: bytes) -> bytes:
    return _field(num, 2, _varint(len(data)) + data)


_CRC_TABLE = None


def _crc32c(data: bytes) -> int:
    try:
        import google_crc32c

        return int(google_crc32c.value(data))
    except ImportError:  # pure-python Castagnoli CRC
        global _CRC_TABLE
        if _CRC_TABLE is None:
            tab = []
            for i in range(256):
                c = i
                for _ in range(8):
                    c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
                tab.append(c)
            _CRC_TABLE = tab
        c = 0xFFFFFFFF
        for byte in data:
            c = _CRC_TABLE[(c ^ byte) & 0xFF] ^ (c >> 8)
        return c ^ 0xFFFFFFFF


def _masked_crc(data: bytes) -> int:
    c = _crc32c(data)
    return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _event(wall_time: float, step: int, *, file_version: str | None = None, scalars=None) -> bytes:
    msg = _field(1, 1, struct.pack("<d", wall_time)) + _field(2, 0, _varint(int(step) & ((1 << 64) - 1)))
    if file_version is not None:
        msg += _len_field(3, file_version.encode())
    if scalars:
        values = b"".join(
            _len_field(1, _len_field(1, str(tag).encode()) + _field(2, 5, struct.pack("<f", float(v))))
            for tag, v in scalars.items()
        )
        msg += _len_field(5, values)
    return msg


class EventWriter:
    """Minimal TensorBoard event-file writer (scalars only), no TensorFlow needed.

    Writes ``events.out.tfevents.<time>.<host>`` records (TFRecord framing with masked
    CRC-32C) of ``tensorflow.Event`` protos carrying ``Summary.Value.simple_value``.
    """

    def __init__(self, logdir: str | os.PathLike):
        os.makedirs(logdir, exist_ok=True)
        host = os.uname().nodename if hasattr(os, "uname") else "host"
        self.path = os.path.join(os.fspath(logdir), f"events.out.tfevents.{int(time.time())}.{host}.{os.getpid()}")
        self._f = open(self.path, "ab")
        self._write(_event(time.time(), 0, file_version="brain.Event:2"))

    def _write(self, data: bytes) -> None:
        header = struct.pack("<Q", len(data))
        self._f.write(header + struct.pack("<I", _masked_crc(header)) + data + struct.pack("<I", _masked_crc(data)))

    def scalars(self, step: int, values: Mapping[str, float], wall_time: float | None = None) -> None:
        self._write(_event(time.time() if wall_time is None else wall_time, step, scalars=values))

    def flush(self) -> None:
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        if not self._f.closed:
            self.flush()
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def config_json(pcfg, tcfg: TrainConfig) -> str:
    """JSON of both configs (dtypes as strings), stored with every checkpoint."""

    def enc(o):
        if dataclasses.is_dataclass(o):
            d = {f.name: getattr(o, f.name) for f in dataclasses.fields(o)}
            d["__class__"] = type(o).__name__
            return d
        try:
            return str(jnp.dtype(o))
        except TypeError:
            return str(o)

    return json.dumps({"pipeline": pcfg, "train": tcfg}, default=enc, sort_keys=True, indent=1)
