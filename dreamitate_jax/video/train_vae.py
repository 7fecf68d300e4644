"""Train a small KL-f8 VAE with SVD's temporal decoder on task videos (then freeze it).

Dreamitate fine-tunes SVD and keeps its VAE frozen. A small config trained from scratch has no
pretrained VAE, so one is trained first on the task's own frames, then frozen while the UNet
trains -- the same division of labour at a size one GPU trains in minutes.

Objective per clip ``x (T, H, W, 3)`` in [-1, 1] (the packed 25-frame clips of the loader, so
the temporal decoder sees the view switch at frame 13 exactly as at generation time):

    z ~ q(z | x) (reparameterised),  x_hat = decode(z, chunk)          (temporal decoder)
    loss = |x_hat - x|_1 + grad_weight * |grad x_hat - grad x|_1 + kl_weight * KL(q || N(0, I))

(``fg_weight > 0``: both L1 terms are means weighted per pixel by ``1 + fg_weight * chroma(x)``,
so the small colourful tool is not drowned by the dark table; see :func:`fg_chroma`)

with ``grad`` the forward differences along H and W (an edge term: without an adversarial or
perceptual loss, L1 alone blurs the thin tool outlines the tracker needs) and KL summed over
latent elements and averaged over frames (LDM's convention; ``kl_weight`` 1e-6 as LDM's f8
autoencoders). After training, :func:`latent_scale` sets ``VAEConfig.scaling_factor`` to
``1 / std`` of the posterior means, as SD / SVD chose 0.18215 for theirs, so the UNet sees
unit-variance latents.

Pure core: :func:`vae_loss`, :func:`make_vae_step` (jitted, donating), :func:`latent_scale`;
:func:`train_vae` is the loop over a :class:`dreamitate_jax.data.ClipLoader`.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import signal
import threading
import time
from typing import Any, Callable, Iterable

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import vae as vae_lib

__all__ = ["VAETrainConfig", "VAEState", "vae_loss", "fg_chroma", "frame_window", "init_vae_state", "make_vae_step",
           "center_output_bias", "latent_scale", "vae_checkpoint_config", "train_vae"]


@dataclasses.dataclass(frozen=True)
class VAETrainConfig:
    lr: float = 2e-4
    warmup_steps: int = 100
    steps: int = 2000
    kl_weight: float = 1e-6
    grad_weight: float = 1.0
    grad_clip: float | None = 1.0
    b1: float = 0.5  # Adam moments (LDM's autoencoders use 0.5 / 0.9)
    b2: float = 0.9
    decode_chunk: int | None = 14  # the pipeline's decode_chunk: train the decoder as it is used
    # train on a window of this many consecutive frames of each clip (cheaper; CPU), its start
    # drawn per step from the step number (so a resumed run sees the same windows); None: all
    max_frames: int | None = None
    init_output_mean: bool = True  # from scratch: start the decoder's output at the data's mean colour
    # reconstruction weight 1 + fg_weight * chroma per pixel (:func:`fg_chroma`; 0 = plain L1): the
    # tool is <1% of a 192x112 frame (~150 px) and colourful on a dark table; unweighted, the
    # L1 spends >99% of its weight elsewhere and a young VAE drops it (experiments/RESULTS.md)
    fg_weight: float = 0.0

    def __post_init__(self):
        if self.lr <= 0 or self.steps < 1 or self.warmup_steps < 0:
            raise ValueError(f"VAETrainConfig: lr > 0, steps >= 1, warmup_steps >= 0 required, got {self}")
        if self.kl_weight < 0 or self.grad_weight < 0 or self.fg_weight < 0:
            raise ValueError("VAETrainConfig: kl_weight, grad_weight and fg_weight must be >= 0")
        if not (0.0 <= self.b1 < 1.0 and 0.0 <= self.b2 < 1.0):
            raise ValueError(f"VAETrainConfig: Adam b1, b2 must lie in [0, 1), got {self.b1}, {self.b2}")


@flax.struct.dataclass
class VAEState:
    step: jax.Array
    params: Any
    opt_state: Any


def _tx(cfg: VAETrainConfig):
    sched = optax.constant_schedule(cfg.lr) if cfg.warmup_steps == 0 else optax.join_schedules(
        [optax.linear_schedule(0.0, cfg.lr, cfg.warmup_steps), optax.constant_schedule(cfg.lr)], [cfg.warmup_steps])
    parts = [optax.clip_by_global_norm(cfg.grad_clip)] if cfg.grad_clip else []
    return optax.chain(*parts, optax.adam(sched, b1=cfg.b1, b2=cfg.b2))


def _to_unit(frames):
    frames = jnp.asarray(frames)
    return frames.astype(jnp.float32) / 127.5 - 1.0 if frames.dtype == jnp.uint8 else frames.astype(jnp.float32)


def vae_loss(params, vcfg: vae_lib.VAEConfig, frames, key, cfg: VAETrainConfig = VAETrainConfig()):
    """frames (B, T, H, W, 3) uint8 or [-1, 1] -> (loss, metrics dict). See the module docstring."""
    x = _to_unit(frames)
    b, t = x.shape[:2]
    mean, logvar = vae_lib.encode(params, vcfg, x.reshape((b * t,) + x.shape[2:]))
    z = vae_lib.posterior_sample(key, mean, logvar)
    xh = vae_lib.decode(params, vcfg, z.reshape((b, t) + z.shape[1:]), chunk=cfg.decode_chunk).astype(jnp.float32)
    dh = lambda a: a[:, :, 1:] - a[:, :, :-1]
    dw = lambda a: a[:, :, :, 1:] - a[:, :, :, :-1]
    e = jnp.abs(xh - x)
    eh, ew = jnp.abs(dh(xh) - dh(x)), jnp.abs(dw(xh) - dw(x))
    l1 = jnp.mean(e)
    gl = 0.5 * (jnp.mean(eh) + jnp.mean(ew))
    if cfg.fg_weight > 0:  # colourful pixels (tool, object, hand) weigh more; each term a weighted mean
        w = (1.0 + cfg.fg_weight * fg_chroma(x))[..., None]  # (B, T, H, W, 1)
        wh, ww = jnp.maximum(w[:, :, 1:], w[:, :, :-1]), jnp.maximum(w[:, :, :, 1:], w[:, :, :, :-1])
        wmean = lambda w, a: jnp.sum(w * a) / (jnp.sum(w) * a.shape[-1])
        rec, rec_g = wmean(w, e), 0.5 * (wmean(wh, eh) + wmean(ww, ew))
    else:
        rec, rec_g = l1, gl
    kl = 0.5 * jnp.sum(mean ** 2 + jnp.exp(logvar) - 1.0 - logvar) / (b * t)
    loss = rec + cfg.grad_weight * rec_g + cfg.kl_weight * kl
    psnr = -10.0 * jnp.log10(jnp.mean(((xh - x) / 2.0) ** 2) + 1e-12)
    return loss, {"loss": loss, "l1": l1, "grad_l1": gl, "kl": kl, "psnr": psnr, "l1_weighted": rec}


def frame_window(frames, n: int | None, step: int):
    """``frames (B, T, ...)[:, o : o + n]`` with the window start ``o`` in [0, T - n] drawn from
    ``step`` alone (all of ``frames`` when ``n`` is None or >= T): a window anywhere in the packed
    clip, so the VAE also sees the second view and the view switch, not only frames 0..n-1."""
    t = frames.shape[1]
    if n is None or n >= t:
        return frames
    o = int(np.random.default_rng([int(step), 0x7A3]).integers(0, t - n + 1))
    return frames[:, o: o + n]


def fg_chroma(x):
    """Per-pixel chroma ``(max - min) / 2`` of RGB in [-1, 1], in [0, 1]: 0 on the grey / black
    table, ~1 on a saturated tool colour. :func:`vae_loss`'s foreground weight."""
    return (jnp.max(x, -1) - jnp.min(x, -1)) / 2.0


def init_vae_state(vcfg: vae_lib.VAEConfig, key, cfg: VAETrainConfig = VAETrainConfig(), params=None) -> VAEState:
    if params is None:
        params = vae_lib.init_params(vcfg, key, image_hw=(2 * vcfg.downsample_factor,) * 2, frames=1)
    return VAEState(jnp.zeros((), jnp.int32), params, _tx(cfg).init(params))


def make_vae_step(vcfg: vae_lib.VAEConfig, cfg: VAETrainConfig = VAETrainConfig(), jit: bool = True) -> Callable:
    """``step(state, frames, key) -> (state, metrics)``; metrics add ``grad_norm``."""
    tx = _tx(cfg)

    def step(state: VAEState, frames, key):
        (_, m), g = jax.value_and_grad(vae_loss, has_aux=True)(state.params, vcfg, frames, key, cfg)
        upd, opt = tx.update(g, state.opt_state, state.params)
        m = dict(m, grad_norm=optax.tree.norm(g))
        return VAEState(state.step + 1, optax.apply_updates(state.params, upd), opt), m

    return jax.jit(step, donate_argnums=(0,)) if jit else step


@functools.lru_cache(maxsize=8)
def _cached_step(vcfg: vae_lib.VAEConfig, cfg: VAETrainConfig):
    return make_vae_step(vcfg, cfg)


def _step_for(vcfg: vae_lib.VAEConfig, cfg: VAETrainConfig):
    """One jitted step per (model, optimiser, loss) across :func:`train_vae` calls (a resumed or
    repeated run in the same process compiles once); the fields the step does not read are
    normalised out of the cache key."""
    return _cached_step(vcfg, dataclasses.replace(cfg, steps=1, max_frames=None, init_output_mean=False))


def center_output_bias(params, vcfg: vae_lib.VAEConfig, frames, decode_chunk: int | None = None):
    """Data-dependent init: shift the decoder's last bias (``time_conv_out``, nothing follows it)
    so that the mean colour it decodes from ``frames (B, T, H, W, 3)``' posterior means equals
    their mean colour. From scratch, the early steps otherwise go to moving the output's
    brightness: on a black table (-0.9 in [-1, 1]), 25 steps at lr 1e-3 gave 14.4 dB from one
    random init and 7.0 dB from another. Returns new params (the input is not modified)."""
    x = _to_unit(frames)
    b, t = x.shape[:2]
    mean, _ = vae_lib.encode(params, vcfg, x.reshape((b * t,) + x.shape[2:]))
    xh = vae_lib.decode(params, vcfg, mean.reshape((b, t) + mean.shape[1:]), chunk=decode_chunk)
    shift = jnp.mean(x, axis=(0, 1, 2, 3)) - jnp.mean(xh.astype(jnp.float32), axis=(0, 1, 2, 3))
    dec = dict(params["decoder"])
    dec["time_conv_out"] = dict(dec["time_conv_out"], bias=dec["time_conv_out"]["bias"] + shift.astype(
        dec["time_conv_out"]["bias"].dtype))
    return dict(params, decoder=dec)


_center_jit = jax.jit(center_output_bias, static_argnums=(1, 3))
_encode_mean = jax.jit(lambda p, vcfg, x: vae_lib.encode(p, vcfg, x)[0], static_argnums=1)


def latent_scale(params, vcfg: vae_lib.VAEConfig, frames_batches: Iterable) -> float:
    """``1 / std`` of the posterior means over the given batches of frames (B, T, H, W, 3)."""
    s1 = s2 = n = 0.0
    for fr in frames_batches:
        x = _to_unit(fr)
        m = np.asarray(_encode_mean(params, vcfg, x.reshape((-1,) + x.shape[2:])), np.float64)
        s1, s2, n = s1 + m.sum(), s2 + (m ** 2).sum(), n + m.size
    if n == 0:
        raise ValueError("latent_scale: no frames")
    var = s2 / n - (s1 / n) ** 2
    return float(1.0 / np.sqrt(max(var, 1e-12)))


def vae_checkpoint_config(vcfg: vae_lib.VAEConfig) -> dict:
    """What a VAE checkpoint must agree on to be resumed: the model (its config but the latent
    scale, which is fitted after training). The training settings may change between runs
    (more steps, another lr, other frames); the run is then no longer the uninterrupted one."""
    model = {k: v for k, v in dataclasses.asdict(vcfg).items() if k != "scaling_factor"}
    return {"pipeline": json.loads(json.dumps({"vae": model}, default=str))}


class _StopOnSigint:
    """While active (main thread only), the first SIGINT sets ``self.stop`` instead of raising, so
    the loop ends between steps (nothing donated is lost) and saves; a second one raises."""

    def __init__(self):
        self.stop = False
        self._old = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._old = signal.getsignal(signal.SIGINT)

            def handler(signum, frame):
                if self.stop:
                    raise KeyboardInterrupt
                self.stop = True

            signal.signal(signal.SIGINT, handler)
        return self

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


def train_vae(loader, vcfg: vae_lib.VAEConfig, cfg: VAETrainConfig, key, *, max_seconds: float | None = None,
              log: Callable[[str], None] = print, log_every: int = 50, params=None, checkpointer=None,
              checkpoint_seconds: float | None = None, scale_batches: Iterable | None = None):
    """Train on ``loader`` batches (``batch.arrays["frames"]``) until step ``cfg.steps`` or
    ``max_seconds`` (or a SIGINT: the loop stops between steps). Returns ``(params, VAEConfig with
    the fitted scaling_factor, history)``; the history's last entry has ``stopped`` = "steps",
    "seconds", "sigint" or "data".

    ``checkpointer`` (a :class:`.checkpoint.Checkpointer`): the whole :class:`VAEState` is saved
    every ``checkpointer.every`` steps, every ``checkpoint_seconds`` and when the loop ends; if it
    holds a checkpoint, training resumes from its latest, exactly (the step's key is
    ``fold_in(key, step)`` and one batch is one step) provided ``loader`` starts at that step
    (``ClipLoader(start_step=...)``; a loader with ``next_step`` is checked). A checkpoint of
    another model is refused (:func:`vae_checkpoint_config`).

    ``scale_batches``: the frames batches the latent scale is fitted on (default: this call's
    first four batches; pass fixed ones, e.g. ``loader.make_batch(k)`` for k < 4, to make it
    independent of where a run resumed)."""
    k_init, k_run = jax.random.split(key)
    start = 0
    state = None
    ck_cfg = vae_checkpoint_config(vcfg)
    if checkpointer is not None and checkpointer.latest_step() is not None:
        template = jax.eval_shape(lambda k: init_vae_state(vcfg, k, cfg, params), k_init)
        state, meta = checkpointer.restore(template, check_config=ck_cfg)
        start = int(meta["step"])
        got = getattr(loader, "next_step", start)
        if got != start:
            raise ValueError(f"train_vae: the checkpoint is at step {start} but the loader starts at step {got}; "
                             f"build it with start_step={start}")
        log(f"vae: resumed from {checkpointer.directory}/{start}")
    batches = iter(loader)
    first = next(batches, None) if start < cfg.steps else None
    if state is None:
        state = init_vae_state(vcfg, k_init, cfg, params)
        if params is None and first is not None and cfg.init_output_mean:  # from scratch: data-dependent init
            fr0 = frame_window(first.arrays["frames"], cfg.max_frames, start)  # the frames step `start` trains on
            p0 = _center_jit(state.params, vcfg, jnp.asarray(fr0), cfg.decode_chunk)
            state = init_vae_state(vcfg, k_init, cfg, p0)
        # committed to the device, as a restored state is: the step compiles once per process for
        # a fresh and a resumed run alike (an uncommitted state compiled it a second time)
        state = jax.device_put(state, jax.devices()[0])
    step_fn = _step_for(vcfg, cfg)
    t0 = t_saved = time.time()
    hist, held = [], []
    m, step, saved = None, start, start if checkpointer is not None and start else None

    def record(m, step):
        m = {k: float(v) for k, v in jax.device_get(m).items()}
        m["step"], m["seconds"] = step, time.time() - t0
        hist.append(m)
        log("vae step {step} loss={loss:.4f} l1={l1:.4f} psnr={psnr:.2f} kl={kl:.1f} ({seconds:.0f} s)".format(**m))

    def save():
        nonlocal saved, t_saved
        if checkpointer is not None and saved != step:
            checkpointer.save(step, state, loader_step=step, config=ck_cfg)
            saved, t_saved = step, time.time()

    stopped = "data"
    with _StopOnSigint() as sig:
        for batch in itertools.chain([first] if first is not None else [], batches):
            if step >= cfg.steps:
                stopped = "steps"
                break
            if max_seconds is not None and time.time() - t0 > max_seconds:
                stopped = "seconds"
                break
            if sig.stop:
                stopped = "sigint"
                break
            fr = frame_window(batch.arrays["frames"], cfg.max_frames, step)
            if len(held) < 4:
                held.append(np.asarray(fr))
            state, m = step_fn(state, jnp.asarray(fr), jax.random.fold_in(k_run, step))
            step += 1
            if step % log_every == 0:
                record(m, step)
            if checkpointer is not None and (step % checkpointer.every == 0 or (
                    checkpoint_seconds is not None and time.time() - t_saved > checkpoint_seconds)):
                save()
        else:
            stopped = "steps" if step >= cfg.steps else stopped
        if m is not None and (not hist or hist[-1]["step"] != step):  # the last step is always in the history
            record(m, step)
        save()
        if checkpointer is not None:
            checkpointer.wait()
    if stopped == "sigint":
        log(f"vae: SIGINT, stopped at step {step}" + (" (checkpoint saved)" if checkpointer is not None else ""))
    if hist:
        hist[-1]["stopped"] = stopped
    params = jax.device_get(state.params)
    if not all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(params)):
        raise FloatingPointError("train_vae: non-finite params after training (lower lr?)")
    if scale_batches is not None:
        held = [frame_window(np.asarray(fr), cfg.max_frames, k) for k, fr in enumerate(scale_batches)]
    if not held:
        raise ValueError("train_vae: no frames to fit the latent scale on (no training step ran and no "
                         "scale_batches were given)")
    scale = latent_scale(params, vcfg, held)
    return params, dataclasses.replace(vcfg, scaling_factor=scale), hist
