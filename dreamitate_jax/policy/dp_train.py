"""Training the Diffusion Policy baseline on the demonstrations the video model learns from.

``dreamitate train-policy --data DIR --out RUN`` (and :func:`train`):

1. **dataset** (:func:`load_dataset`) -- every clip of every episode (one per recorded push for
   multi-step push-shape episodes, :func:`dreamitate_jax.data.clips.clip_starts`), at the
   policy's input size: the observation is the clip's first stereo pair (what the video model is
   conditioned on) and the target the camera-1 tool poses of its next ``horizon`` frames at the
   task's fps (the 12 camera-1 frames of the packed clip). ``targets="recorded"`` takes the
   poses the simulator recorded; ``targets="tracked"`` tracks the tool in the clip's two views
   with our tracker and fuses them, as the paper obtains the baseline's trajectories from its
   demonstration videos (frames the tracker misses are filled from their neighbours; a clip
   with too few tracked frames is left out and counted).
2. **training** -- :func:`dreamitate_jax.policy.diffusion_policy.train_step` on minibatches
   drawn from the in-memory dataset by a pure function of (seed, step), so a run killed and
   resumed from its last checkpoint (orbax, atomic, keep-last-k) replays exactly the batches of
   an uninterrupted one. Loss, lr and clips/s go to stdout and a TensorBoard event file.
3. **export** -- the EMA params with the action normaliser fitted on the dataset as a policy
   folder (``RUN/policy``, :func:`~dreamitate_jax.policy.diffusion_policy.save_policy`),
   which ``dreamitate evaluate --policy diffusion_policy --checkpoint RUN/policy`` runs.

The paper trains for 200 epochs; ``--epochs`` sets the step count from the dataset size.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import time
from pathlib import Path
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import diffusion_policy as dp

__all__ = ["PolicyDataset", "load_dataset", "batch_indices", "train", "main", "PRESETS"]

# The paper's baseline (384x224, the original's real-robot widths) and a small one for CPU runs and tests.
PRESETS = {
    "paper": dict(),
    "small": dict(width=192, height=112, stem_width=32, resnet_widths=(32, 64, 128, 256), down_dims=(128, 256, 512),
                  step_embed_dim=64, num_inference_steps=16),
}


@dataclasses.dataclass(frozen=True)
class PolicyDataset:
    """images (N, 2, H, W, 3) uint8; T_cam1_tool (N, horizon, K, 4, 4); sources: N "episode@start_s"."""

    images: np.ndarray
    T_cam1_tool: np.ndarray
    sources: tuple
    dropped: tuple = ()  # (source, reason) of clips left out
    target_overlay: bool = False
    task: Optional[str] = None
    tool: Optional[str] = None

    def __len__(self) -> int:
        return len(self.images)


@functools.lru_cache(maxsize=2)
def _clip_tracker(tool: str, width: int, height: int):
    """The policy's tracker for ``tool`` at ``width x height`` (mesh loaded and prepared once)."""
    from ..sim import tools
    from ..tracking.mesh import load_mesh
    from .dreamitate import make_track_fn, tool_rgb

    return make_track_fn(load_mesh(tools.tool_mesh_path(tool), "m"), tool_rgb(tool), size=(width, height), tool=tool)


def _track_clip(clip, horizon: int, tool: str, width: int, height: int):
    """Tracked, fused camera-1 tool poses ``(horizon, K, 4, 4)`` of a packed clip's first
    ``horizon`` frames for ``tool`` (K names joined with "+", each tracked on its own), or
    ``(None, reason)`` when fewer than half of a tool's frames were tracked."""
    names = tool.split("+")
    if len(names) > 1:
        out = []
        for n in names:
            T, why = _track_clip(clip, horizon, n, width, height)
            if T is None:
                return None, f"{n}: {why}"
            out.append(T)
        return np.concatenate(out, 1), ""
    from ..camera import StereoRig
    from ..data.clips import clip_intrinsics
    from .dreamitate import fill_invalid, symmetry_rotations, unpack_stereo, unwrap_symmetry

    split = (len(clip.frames) + 1) // 2
    f1, f2 = unpack_stereo(clip.frames, split)
    rig = StereoRig(clip_intrinsics(clip, 1), clip_intrinsics(clip, 2), jnp.asarray(clip.T_world_cam[0], jnp.float32),
                    jnp.asarray(clip.T_world_cam[1], jnp.float32))
    res = _clip_tracker(tool, width, height)(f1[:horizon], f2[:horizon], rig, clip.cond_images[0], clip.cond_images[1])
    valid = np.asarray(res.valid, bool)
    if valid.sum() < max(1, horizon // 2):
        return None, f"tracking: {int(valid.sum())} of {horizon} frames"
    # a symmetric tool (the pusher) may come back as its turned copy: continuous within the clip,
    # and the same convention in every clip (of the equivalent poses, the one whose x axis points
    # most along camera 1's x at the first tracked frame), so that targets do not flip between clips
    S = symmetry_rotations(tool)
    T = unwrap_symmetry(np.asarray(res.T_cam1_tool, np.float64), valid, S)
    R0 = T[int(np.argmax(valid)), :3, :3]
    k = int(np.argmax((R0[None] @ S)[:, 0, 0]))
    T[:, :3, :3] = T[:, :3, :3] @ S[k]
    return fill_invalid(T, valid, 0.0)[:, None], ""


def load_dataset(root, cfg: dp.DPConfig, targets: str = "recorded", max_episodes: Optional[int] = None,
                 progress: bool = False) -> PolicyDataset:
    """Observations and target trajectories of every clip under ``root`` (see the module doc)."""
    from ..data import episode as ep
    from ..data.clips import clip_from_episode, clip_starts

    if targets not in ("recorded", "tracked"):
        raise ValueError(f"targets: 'recorded' or 'tracked', got {targets!r}")
    listing = ep.list_episodes(root)
    paths = listing.complete[:max_episodes] if max_episodes else listing.complete
    if not paths:
        raise ValueError(f"--data: no complete episodes in {root} ({len(listing.incomplete)} incomplete)")
    ims, poses, srcs, dropped = [], [], [], []
    overlay, task, tool = True, None, None
    it = paths
    if progress:
        from tqdm import tqdm

        it = tqdm(paths, desc="clips", unit="episode")
    for p in it:
        info = ep.open_episode(p)
        if info.meta is not None:
            task = task or info.meta.task
            if info.meta.task != task:
                raise ValueError(f"{p}: task {info.meta.task!r}, but the other episodes are {task!r}")
            overlay = overlay and info.meta.extra.get("target_overlay") is not None
        else:
            overlay = False
        if info.tool_poses is not None:
            tool = tool or "+".join(info.tool_poses.names)
        for s in clip_starts(info):
            clip = clip_from_episode(info, None, cfg.width, cfg.height, start_s=s)
            src = f"{p.name}@{s:g}"
            if targets == "recorded":
                if clip.tool_T_cam1 is None:
                    raise ValueError(f"{p}: no recorded tool poses (tool_poses.npz); use targets='tracked'")
                T = np.asarray(clip.tool_T_cam1[1:1 + cfg.horizon], np.float64)
            else:
                if tool is None:
                    raise ValueError(f"{p}: tracking needs the tool's name (tool_poses.npz names it)")
                T, why = _track_clip(clip, cfg.horizon, tool, cfg.width, cfg.height)
                if T is None:
                    dropped.append((src, why))
                    continue
            if T.shape[0] != cfg.horizon or T.shape[1] != cfg.n_tools:
                raise ValueError(f"{p}: clip has {T.shape[0]} frames x {T.shape[1]} tools; the policy predicts "
                                 f"{cfg.horizon} x {cfg.n_tools}")
            if not np.all(np.isfinite(T)):
                dropped.append((src, "non-finite pose"))
                continue
            ims.append(np.asarray(clip.cond_images, np.uint8))
            poses.append(T.astype(np.float32))
            srcs.append(src)
    if not ims:
        raise ValueError(f"--data: no usable clip in {root} ({len(dropped)} left out: {dropped[:3]})")
    return PolicyDataset(np.stack(ims), np.stack(poses), tuple(srcs), tuple(dropped), bool(overlay), task, tool)


def batch_indices(seed: int, step: int, n: int, batch: int) -> np.ndarray:
    """The dataset rows of minibatch ``step``: an epoch-wise permutation, a pure function of
    (seed, step) (so a resumed run draws the same batches)."""
    per_epoch = max(n // batch, 1)
    epoch, k = divmod(int(step), per_epoch)
    perm = np.random.default_rng([int(seed), int(epoch)]).permutation(n)
    if n < batch:
        perm = np.resize(perm, batch)
    return perm[k * batch:(k + 1) * batch]


def train(data, out, cfg: dp.DPConfig, *, steps: int, batch: int = 64, lr: float = 1e-4, warmup: int = 500,
          seed: int = 0, every: int = 1000, keep: int = 2, log_every: int = 50, targets: str = "recorded",
          max_episodes: Optional[int] = None, dataset: Optional[PolicyDataset] = None, progress: bool = True,
          log=print) -> Path:
    """Train (or resume) a run in ``out``; returns the exported policy folder ``out/policy``."""
    from ..video.checkpoint import Checkpointer
    from ..video.train import EventWriter

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ds = dataset if dataset is not None else load_dataset(data, cfg, targets, max_episodes, progress=progress)
    actions = np.asarray(dp.encode_poses(ds.T_cam1_tool))
    nz = dp.Normalizer.fit(actions)
    acts_n = np.asarray(nz.normalize(actions), np.float32)
    run_cfg = dict(dp=cfg.to_dict(), steps=int(steps), batch=int(batch), lr=float(lr), warmup=int(warmup),
                   seed=int(seed), targets=targets, clips=len(ds), task=ds.task)
    cj = out / "run.json"
    if cj.exists():
        old = json.loads(cj.read_text())
        if old.get("dp") != run_cfg["dp"] or old.get("seed") != seed or old.get("clips") != len(ds):
            raise ValueError(f"{cj}: this folder holds a run of another model, seed or dataset; "
                             "use a new --out to start another")
    tmp = cj.with_name(".run.json.tmp")
    tmp.write_text(json.dumps(run_cfg, indent=1))
    os.replace(tmp, cj)
    log(f"[train-policy] {len(ds)} clips ({len(ds.dropped)} left out), {ds.task}, targets {targets}; "
        f"{cfg.width}x{cfg.height}, {steps} steps of {batch}")

    tx, step_fn = _jitted_step(cfg, float(lr), int(steps), int(warmup))
    sched = dp.lr_schedule(lr, steps, warmup)
    # committed to the device, as a restored state is: the step then compiles once per process
    # for a fresh and a resumed run alike (an uncommitted state compiled it a second time)
    state = jax.device_put(dp.init_train_state(cfg, jax.random.PRNGKey(seed), tx), jax.devices()[0])
    ck = Checkpointer(out / "checkpoints", every=every, keep=keep, async_save=False)
    start = 0
    if ck.latest_step() is not None:
        state, meta = ck.restore(state)
        start = int(meta["step"])
        log(f"[train-policy] resumed at step {start}")
    base = jax.random.PRNGKey(seed + 1)
    t0, n0 = time.time(), start
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps, initial=start, desc="train-policy", unit="step")
    with EventWriter(out / "events") as ev:
        for s in range(start, steps):
            idx = batch_indices(seed, s, len(ds), batch)
            b = dict(images=jnp.asarray(ds.images[idx]), actions=jnp.asarray(acts_n[idx]))
            state, m = step_fn(state, b, jax.random.fold_in(base, s))
            if bar is not None:
                bar.update(1)
            if (s + 1) % log_every == 0 or (s + 1) % every == 0 or s + 1 == steps:
                loss = float(m["loss"])
                if not np.isfinite(loss):
                    raise FloatingPointError(f"[train-policy] loss is {loss} at step {s + 1}; not saving this state")
                ck.maybe_save(s + 1, state, loader_step=s + 1, config=dict(run_cfg))
                rate = (s + 1 - n0) * batch / max(time.time() - t0, 1e-9)
                lr_now = float(sched(s))
                ev.scalars(s + 1, {"loss": loss, "lr": lr_now, "clips_per_s": rate})
                ev.flush()
                log(f"[train-policy] step {s + 1}: loss {loss:.4f}, lr {lr_now:.2e}, {rate:.0f} clips/s")
    if bar is not None:
        bar.close()
    if ck.latest_step() != steps:
        ck.save(steps, state, loader_step=steps, config=dict(run_cfg))
    ck.close()
    from ..data.clips import task_spec

    info = dict(task=ds.task, tool=ds.tool, fps=float(task_spec(ds.task).fps) if ds.task else 6.0, target_overlay=ds.target_overlay, steps=int(steps),
                clips=len(ds), targets=targets)
    path = dp.save_policy(out / "policy", cfg, jax.device_get(state.ema_params), nz, info=info)
    log(f"[train-policy] wrote {path}")
    return path


@functools.lru_cache(maxsize=4)
def _jitted_step(cfg: dp.DPConfig, lr: float, steps: int, warmup: int):
    """The optimiser and the jitted train step of a run (cached: a resumed run in the same
    process does not compile again)."""
    tx = dp.make_optimizer(lr=lr, total_steps=steps, warmup_steps=warmup)
    return tx, jax.jit(functools.partial(dp.train_step, cfg=cfg, tx=tx, ema=True), donate_argnums=(0,))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dreamitate train-policy",
                                description="train the Diffusion Policy baseline on recorded demonstrations")
    p.add_argument("--data", required=True, help="episode folder (dreamitate collect)")
    p.add_argument("--out", required=True, help="run folder (checkpoints, events, policy/); reruns resume")
    p.add_argument("--config", choices=sorted(PRESETS), default="paper",
                   help="paper: 384x224, the original's widths; small: 192x112, narrower (CPU)")
    p.add_argument("--pool", choices=("avg", "none"), default=None,
                   help="encoder pooling (default as the paper: none for sweeping, else avg)")
    p.add_argument("--steps", type=int, default=None, help="optimisation steps (default: --epochs x clips / batch)")
    p.add_argument("--epochs", type=float, default=200, help="the paper trains 200 epochs")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--warmup", type=int, default=500)
    p.add_argument("--targets", choices=("recorded", "tracked"), default="recorded",
                   help="trajectories: the simulator's recorded tool poses, or tracked in the clips (the paper)")
    p.add_argument("--max-episodes", type=int, default=None)
    p.add_argument("--every", type=int, default=1000, help="checkpoint every N steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    return p


def data_task(root) -> tuple:
    """(task, tool names) of the first complete episode under ``root`` (None, ()) when unknown."""
    from ..data import episode as ep

    listing = ep.list_episodes(root)
    if not listing.complete:
        return None, ()
    info = ep.open_episode(listing.complete[0])
    task = info.meta.task if info.meta is not None else None
    names = tuple(info.tool_poses.names) if info.tool_poses is not None else ()
    return task, names


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    kw = dict(PRESETS[args.config])
    task, names = data_task(args.data)
    if names:  # one pose per tool and frame (bimanual rotation: two)
        kw["n_tools"] = len(names)
    # the paper drops the encoders' last pooling for sweeping (small particles)
    kw["pool"] = args.pool or ("none" if task == "sweeping" else kw.get("pool", "avg"))
    cfg = dp.DPConfig(**kw)
    ds = load_dataset(args.data, cfg, args.targets, args.max_episodes, progress=not args.no_progress)
    steps = args.steps if args.steps is not None else max(1, int(round(args.epochs * len(ds) / args.batch)))
    try:
        train(args.data, args.out, cfg, steps=steps, batch=args.batch, lr=args.lr, warmup=min(args.warmup, steps // 2),
              seed=args.seed, every=args.every, dataset=ds, progress=not args.no_progress)
    except FloatingPointError as e:  # a diverged run: its last good checkpoint stays, nothing is exported
        print(f"dreamitate train-policy: {e} (the last checkpoint in {args.out}/checkpoints is kept)")
        return 3
    return 0
