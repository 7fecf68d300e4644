"""A deterministic, shuffled, batched, prefetching iterator over episodes -> packed clips.

Order. Each episode gives one clip (the paper's: from its frame 0, see ``clips.py``), or one
per step of a multi-step recording (``meta.extra.clip_starts_s``, :func:`clips.clip_starts`).
The loader walks an endless stream of clip positions; position ``j`` belongs to epoch
``e = j // N`` (N clips) and reads clip ``perm_e[j % N]`` where ``perm_e`` is a
permutation drawn from ``numpy.random.default_rng([seed, e])`` (identity without shuffle);
clips are numbered episode by episode, in order of start time.
Global batch ``s`` holds positions ``s*B .. s*B + B - 1`` (batches may straddle an epoch
boundary, so nothing is dropped and ``B > N`` works). Everything is a pure function of
``(seed, step)``: a loader started at ``start_step=k`` yields exactly the batches a loader
started at 0 yields from step k on, which is how training resumes.

Several processes (``jax.distributed``): process ``p`` of ``P`` loads the ``B / P`` positions
``s*B + p*B/P + i`` of each global batch; :func:`shard_batch` assembles the global
``jax.Array`` sharded over the mesh's ``'data'`` axis with
``jax.make_array_from_process_local_data`` (on one process that is a plain sharded
``device_put``).

Threads. A background producer thread builds batches into a bounded queue (``prefetch``
batches); within a batch, clips decode on ``workers`` threads (OpenCV releases the GIL).
``close()`` (or leaving the ``with`` block, or exhausting ``max_steps``) stops and joins the
thread; an exception in the producer is re-raised in the consumer.
"""

from __future__ import annotations

import hashlib
import os
import queue
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from ..camera import as_created
from . import clips as clips_mod
from . import episode as ep

__all__ = ["Batch", "ClipLoader", "batch_positions", "shard_batch", "collate"]


class Batch(NamedTuple):
    """One (process-local) batch. ``arrays`` holds numpy arrays with leading dim ``B_local``:

    frames (B, 25, H, W, 3) uint8 (absent with ``ClipLoader(frames=False)``),
    cond_images (B, 2, H, W, 3) uint8, view (B, 25) int32,
    source_index (B, 25) int32, time_s (B, 25) float32, valid (B, 25) bool, fps_id (B,) int32,
    motion_bucket_id (B,) int32, K (B, 2, 3, 3) float32, T_world_cam (B, 2, 4, 4) float32,
    clip_index (B,) int32 (the clip's number in ``ClipLoader.clips``), episode_index (B,) int32,
    clip_start_s (B,) float32 (the clip's start in its episode),
    epoch (B,) int32, and with ``with_poses`` tool_T_cam1
    (B, 25, K, 4, 4) float32.
    """

    step: int
    arrays: dict


def batch_positions(
    step: int, batch_size: int, n_episodes: int, seed: int, shuffle: bool = True,
    process_index: int = 0, process_count: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """Episode indices ``(B_local,)`` and their epochs ``(B_local,)`` of global batch ``step``
    for process ``process_index`` (see the module docstring for the order)."""
    if batch_size % process_count:
        raise ValueError(
            f"batch_size: {batch_size} is not divisible by the process count {process_count}"
        )
    local = batch_size // process_count
    pos = step * batch_size + process_index * local + np.arange(local, dtype=np.int64)
    epochs = pos // n_episodes
    within = pos % n_episodes
    out = np.empty(local, np.int64)
    for e in np.unique(epochs):
        if shuffle:
            perm = np.random.default_rng([int(seed), int(e)]).permutation(n_episodes)
        else:
            perm = np.arange(n_episodes)
        m = epochs == e
        out[m] = perm[within[m]]
    return out.astype(np.int32), epochs.astype(np.int32)


def collate(clip_list: Sequence[clips_mod.Clip], with_poses: bool = False) -> dict:
    """Stack clips into the batch arrays of :class:`Batch` (without episode_index/epoch).
    Clips without frames (``frames`` None, all of them) give a batch without ``frames``."""
    has = [c.frames is not None for c in clip_list]
    if any(has) and not all(has):
        raise ValueError("collate: some clips have frames and some do not")
    out = {"frames": np.stack([c.frames for c in clip_list])} if all(has) else {}
    out.update({
        "cond_images": np.stack([c.cond_images for c in clip_list]),
        "view": np.stack([c.view for c in clip_list]).astype(np.int32),
        "source_index": np.stack([c.source_index for c in clip_list]).astype(np.int32),
        "time_s": np.stack([c.time_s for c in clip_list]).astype(np.float32),
        "valid": np.stack([c.valid for c in clip_list]).astype(bool),
        "fps_id": np.asarray([c.fps_id for c in clip_list], np.int32),
        "motion_bucket_id": np.asarray([c.motion_bucket_id for c in clip_list], np.int32),
        "K": np.stack([c.K for c in clip_list]).astype(np.float32),
        "T_world_cam": np.stack([c.T_world_cam for c in clip_list]).astype(np.float32),
    })
    if with_poses:
        out["tool_T_cam1"] = np.stack([c.tool_T_cam1 for c in clip_list]).astype(np.float32)
    return out


def shard_batch(arrays: dict, mesh, axis: str = "data") -> dict:
    """Place a process-local batch on ``mesh``, sharded over ``axis`` along the batch dim.

    Returns a dict of global ``jax.Array`` s whose leading dim is the global batch
    (``B_local * process_count``); the global batch must divide evenly over ``axis``.
    """
    import jax
    from jax.sharding import NamedSharding, PartitionSpec

    n_shards = mesh.shape[axis]
    out = {}
    for k, v in arrays.items():
        v = np.asarray(v)
        global_b = v.shape[0] * jax.process_count()
        if global_b % n_shards:
            raise ValueError(
                f"batch: global batch {global_b} ({k}) does not divide over the {n_shards} "
                f"devices of mesh axis {axis!r}"
            )
        spec = PartitionSpec(axis, *([None] * (v.ndim - 1)))
        out[k] = jax.make_array_from_process_local_data(NamedSharding(mesh, spec), v)
    return out


class _Failure(NamedTuple):
    exc: BaseException


_DONE = object()


class ClipLoader:
    """Iterator of :class:`Batch` es over a fixed list of episode folders.

    Args:
      episodes: episode folders (e.g. ``list_episodes(root).complete``); each is validated
        (headers, rig, meta, poses) once here, so a broken episode fails at construction.
        An :class:`~dreamitate_jax.data.episode.EpisodeInfo` (``list_episodes(root).infos``)
        counts as validated already and is not opened again.
      width, height: the model resolution (768x448 for the paper config).
      batch_size: the *global* batch size.
      seed: shuffling seed.
      spec: the clip spec for every episode; None takes each episode's task preset.
      start_step: the first global step to produce (resume).
      max_steps: stop after global step ``max_steps - 1`` (None: endless).
      shuffle: shuffle within every epoch.
      prefetch: bounded queue length (batches prepared ahead).
      workers: clip-decoding threads per batch.
      success_only: drop episodes whose meta.json says ``success: false``.
      with_poses: add ``tool_T_cam1``; every episode must then have tool_poses.npz with the
        same number of tools.
      cache_dir: optional folder caching each packed clip as .npz (keyed by the episode's
        files, the spec and the resolution), so later epochs skip video decoding.
      frames: False: batches carry no ``frames`` (a trainer whose latents are cached, see
        ``video.train.LatentCache.fill``, needs only the conditioning images); each clip is
        then packed once and kept in memory without its frames (cond_images and the small
        arrays: 0.13 MB a clip at 192x112), so later epochs decode nothing.
      process_index, process_count: this process's slice of the global batch (defaults:
        ``jax.process_index()`` / ``jax.process_count()``).
    """

    def __init__(
        self,
        episodes: Sequence[str | os.PathLike],
        *,
        width: int,
        height: int,
        batch_size: int,
        seed: int = 0,
        spec: clips_mod.ClipSpec | None = None,
        start_step: int = 0,
        max_steps: int | None = None,
        shuffle: bool = True,
        prefetch: int = 2,
        workers: int = 1,
        success_only: bool = True,
        with_poses: bool = False,
        cache_dir: str | os.PathLike | None = None,
        process_index: int | None = None,
        process_count: int | None = None,
        frames: bool = True,
    ):
        if batch_size <= 0:
            raise ValueError(f"batch_size: must be positive, got {batch_size}")
        if width <= 0 or height <= 0:
            raise ValueError(f"size: width and height must be positive, got {width}x{height}")
        if start_step < 0:
            raise ValueError(f"start_step: must be >= 0, got {start_step}")
        if prefetch < 1 or workers < 1:
            raise ValueError(f"prefetch and workers must be >= 1, got {prefetch}, {workers}")
        if process_index is None or process_count is None:
            import jax

            process_index = jax.process_index() if process_index is None else process_index
            process_count = jax.process_count() if process_count is None else process_count
        if batch_size % process_count:
            raise ValueError(
                f"batch_size: {batch_size} is not divisible by the process count {process_count}"
            )
        infos = []
        for p in episodes:
            info = p if isinstance(p, ep.EpisodeInfo) else ep.open_episode(p)
            if success_only and info.meta is not None and not info.meta.success:
                continue
            if spec is None and info.meta is None:
                raise ValueError(f"{info.path}: no meta.json (task unknown): pass spec=")
            if spec is None:
                clips_mod.task_spec(info.meta.task)  # unknown task -> ValueError now
            infos.append(info)
        if not infos:
            raise ValueError("episodes: no usable episodes")
        if with_poses:
            k = None
            for info in infos:
                if info.tool_poses is None:
                    raise ValueError(f"{info.path / ep.POSES_FILE}: missing (with_poses=True)")
                kk = len(info.tool_poses.names)
                if k is not None and kk != k:
                    raise ValueError(
                        f"{info.path / ep.POSES_FILE}: names: {kk} tools, other episodes have {k}"
                    )
                k = kk
        self.infos = infos
        self.episodes = [i.path for i in infos]
        # (episode index, start s) of every clip: one per episode, or one per recorded step
        self.clips = [(k, t) for k, info in enumerate(infos) for t in clips_mod.clip_starts(info)]
        self.width, self.height = int(width), int(height)
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.spec = spec
        self.shuffle = shuffle
        self.prefetch = int(prefetch)
        self.workers = int(workers)
        self.with_poses = with_poses
        self.frames = bool(frames)
        self._light: dict[int, clips_mod.Clip] = {}  # frames=False: packed clips without frames
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        if self.cache_dir is not None:
            self.cache_dir.mkdir(parents=True, exist_ok=True)
        self.process_index, self.process_count = int(process_index), int(process_count)
        self.max_steps = max_steps
        self._next_step = int(start_step)
        self._thread: threading.Thread | None = None
        self._queue: queue.Queue | None = None
        self._stop = threading.Event()
        self._pool: ThreadPoolExecutor | None = None
        self._finished = False

    # ------------------------------------------------------------ deterministic pieces

    @property
    def n_episodes(self) -> int:
        return len(self.infos)

    @property
    def n_clips(self) -> int:
        return len(self.clips)

    @property
    def steps_per_epoch(self) -> float:
        """Global steps per pass over the data (N clips / B; batches straddle epochs)."""
        return self.n_clips / self.batch_size

    def positions(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """(clip indices into ``self.clips``, epochs) of this process's part of global batch
        ``step`` (a clip index equals the episode index when every episode holds one clip)."""
        return batch_positions(
            step, self.batch_size, self.n_clips, self.seed, self.shuffle,
            self.process_index, self.process_count,
        )

    def _cache_path(self, info: ep.EpisodeInfo, spec: clips_mod.ClipSpec, start_s: float = 0.0) -> Path:
        parts = [str(info.path.resolve()), f"{self.width}x{self.height}", repr(spec)]
        if start_s:
            parts.append(f"start={start_s!r}")
        for name in (ep.CAM1_FILE, ep.CAM2_FILE, ep.RIG_FILE, ep.POSES_FILE):
            f = info.path / name
            if f.exists():
                st = f.stat()
                parts.append(f"{name}:{st.st_size}:{st.st_mtime_ns}")
        key = hashlib.sha1("|".join(parts).encode()).hexdigest()[:20]
        return self.cache_dir / f"{info.path.name}-{key}.npz"

    def load_clip(self, clip_index: int) -> clips_mod.Clip:
        """Packed clip ``clip_index`` of ``self.clips`` (through the cache if enabled; with
        ``frames=False`` without its frames, from memory after its first load)."""
        if not self.frames:
            clip = self._light.get(clip_index)
            return clip if clip is not None else self.load_full(clip_index)._replace(frames=None)
        return self.load_full(clip_index)

    def load_full(self, clip_index: int) -> clips_mod.Clip:
        """Packed clip ``clip_index`` with its frames, whatever ``frames`` says; with
        ``frames=False`` its frameless part is kept, so no batch packs this clip again (how
        ``LatentCache.fill`` reads every clip once, for the encoder and the batches both)."""
        clip = self._pack(clip_index)
        if not self.frames:
            self._light[clip_index] = clip._replace(frames=None)  # a race only packs a clip twice
        return clip

    def use_frames(self) -> None:
        """Switch a ``frames=False`` loader to batches with frames (before iterating; e.g. when
        not every clip's latents fit the cache), dropping the clips it kept."""
        if self._thread is not None:
            raise RuntimeError("ClipLoader.use_frames: the loader is already iterating")
        self.frames = True
        self._light.clear()

    def _pack(self, clip_index: int) -> clips_mod.Clip:
        episode_index, start_s = self.clips[clip_index]
        info = self.infos[episode_index]
        spec = self.spec if self.spec is not None else clips_mod.task_spec(info.meta.task)
        cache = self._cache_path(info, spec, start_s) if self.cache_dir is not None else None
        if cache is not None and cache.exists():
            try:
                with np.load(cache, allow_pickle=False) as z:
                    d = {k: z[k] for k in z.files}
                return clips_mod.Clip(
                    frames=d["frames"], cond_images=d["cond_images"], view=d["view"],
                    source_index=d["source_index"], time_s=d["time_s"], valid=d["valid"],
                    fps_id=int(d["fps_id"]), motion_bucket_id=int(d["motion_bucket_id"]),
                    K=d["K"], T_world_cam=d["T_world_cam"], tool_T_cam1=d.get("tool_T_cam1"),
                )
            except Exception:  # a damaged cache entry is rebuilt
                pass
        clip = clips_mod.clip_from_episode(info, spec, self.width, self.height, start_s=start_s)
        if cache is not None:
            d = {k: np.asarray(v) for k, v in clip._asdict().items() if v is not None}
            fd, tmp = tempfile.mkstemp(dir=cache.parent, prefix="." + cache.name, suffix=".tmp")
            try:
                as_created(fd)
                with os.fdopen(fd, "wb") as f:
                    np.savez(f, **d)
                os.replace(tmp, cache)
            except BaseException:
                if os.path.exists(tmp):
                    os.remove(tmp)
                raise
        return clip

    def make_batch(self, step: int) -> Batch:
        """Build global step ``step``'s (process-local) batch synchronously."""
        idx, epochs = self.positions(step)
        if self._pool is not None and self.workers > 1:
            clip_list = list(self._pool.map(self.load_clip, [int(i) for i in idx]))
        else:
            clip_list = [self.load_clip(int(i)) for i in idx]
        arrays = collate(clip_list, self.with_poses)
        arrays["clip_index"] = np.asarray(idx, np.int32)
        arrays["episode_index"] = np.asarray([self.clips[int(i)][0] for i in idx], np.int32)
        arrays["clip_start_s"] = np.asarray([self.clips[int(i)][1] for i in idx], np.float32)
        arrays["epoch"] = epochs
        return Batch(step, arrays)

    # ------------------------------------------------------------ background iteration

    def _produce(self, start: int) -> None:
        step = start
        try:
            while not self._stop.is_set():
                if self.max_steps is not None and step >= self.max_steps:
                    self._put(_DONE)
                    return
                batch = self.make_batch(step)
                if not self._put(batch):
                    return
                step += 1
        except BaseException as e:  # handed to the consumer
            self._put(_Failure(e))

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def _start(self) -> None:
        self._stop.clear()
        self._queue = queue.Queue(maxsize=self.prefetch)
        if self.workers > 1:
            self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="clip-decode")
        self._thread = threading.Thread(
            target=self._produce, args=(self._next_step,), name="clip-loader", daemon=True
        )
        self._thread.start()

    def __iter__(self) -> "ClipLoader":
        return self

    def __next__(self) -> Batch:
        if self._finished:
            raise StopIteration
        if self._thread is None:
            self._start()
        while True:
            try:
                item = self._queue.get(timeout=0.1)
                break
            except queue.Empty:
                if not self._thread.is_alive() and self._queue.empty():
                    self.close()
                    raise RuntimeError("clip loader thread stopped unexpectedly") from None
        if item is _DONE:
            self.close()
            self._finished = True
            raise StopIteration
        if isinstance(item, _Failure):
            self.close()
            self._finished = True
            raise item.exc
        self._next_step = item.step + 1
        return item

    @property
    def next_step(self) -> int:
        """The global step the next batch will have (save it to resume)."""
        return self._next_step

    def close(self) -> None:
        """Stop the producer thread and wait for it (idempotent)."""
        self._stop.set()
        if self._queue is not None:
            try:
                while True:
                    self._queue.get_nowait()
            except queue.Empty:
                pass
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        self._queue = None

    def __enter__(self) -> "ClipLoader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass
