"""Training checkpoints (orbax): periodic, atomic, keep-last-k, exact resume.

A checkpoint of step ``s`` is the folder ``<dir>/<s>/`` holding

* ``state/`` -- the whole :class:`.train.TrainState` (step, trainable and frozen params,
  optimizer state, EMA copy, base PRNG key), written by orbax's ``StandardSave``
  (tensorstore / OCDBT; sharded arrays are written by the processes that own their shards);
* ``meta/`` -- JSON: the step, the data loader's next step (``loader_step``), the configs.

Atomicity is orbax's: a checkpoint is written into a temporary folder and renamed to
``<s>`` only once every array (and every process) has finished, so a process killed
mid-save (SIGKILL included) leaves at most an uncommitted temporary folder, which
``latest_step`` ignores and orbax removes. ``keep`` bounds the number of committed
checkpoints (the oldest are deleted after a newer one commits).

Exact resume: the train step is a pure function of (state, batch, step_key(state)) and the
loader is a pure function of (seed, step), so restoring the state and restarting the loader
at ``loader_step`` replays exactly the batches and the randomness an uninterrupted run sees.
"""

from __future__ import annotations

import json
import os
from typing import Any, Mapping

import jax

__all__ = ["Checkpointer", "abstract_like"]


def _ocp():
    import orbax.checkpoint as ocp

    return ocp


def abstract_like(tree):
    """``jax.ShapeDtypeStruct`` s (with the shardings of jax.Arrays) of a pytree: a restore target."""
    ocp = _ocp()

    def one(x):
        return x if isinstance(x, jax.ShapeDtypeStruct) else ocp.utils.to_shape_dtype_struct(x)

    return jax.tree_util.tree_map(one, tree)


class Checkpointer:
    """Periodic keep-last-k checkpoints of a TrainState under ``directory``.

    Args:
      directory: the run's checkpoint folder (created).
      every: :meth:`maybe_save` saves when ``step % every == 0``.
      keep: committed checkpoints kept (the newest ``keep``).
      async_save: write in a background thread (the train loop goes on; call
        :meth:`wait` before reading the files or exiting).
    """

    def __init__(self, directory: str | os.PathLike, *, every: int = 500, keep: int = 3, async_save: bool = True):
        if every < 1 or keep < 1:
            raise ValueError(f"Checkpointer: every and keep must be >= 1, got {every}, {keep}")
        ocp = _ocp()
        self.directory = os.path.abspath(os.fspath(directory))
        if os.path.exists(self.directory) and not os.path.isdir(self.directory):
            raise ValueError(f"{self.directory}: checkpoint directory is a file")
        self.every = int(every)
        self.keep = int(keep)
        options = ocp.CheckpointManagerOptions(
            max_to_keep=self.keep,
            create=True,
            enable_async_checkpointing=async_save,
        )
        self._mgr = ocp.CheckpointManager(self.directory, options=options)

    # ------------------------------------------------------------------ queries

    def all_steps(self) -> list[int]:
        """Committed checkpoint steps, ascending."""
        self._mgr.reload()
        return sorted(int(s) for s in self._mgr.all_steps())

    def latest_step(self) -> int | None:
        steps = self.all_steps()
        return steps[-1] if steps else None

    # ------------------------------------------------------------------ save

    def save(self, step: int, state, *, loader_step: int, config: Mapping[str, Any] | str | None = None,
             extra: Mapping[str, Any] | None = None) -> None:
        """Save ``state`` as checkpoint ``step`` (asynchronously unless ``async_save=False``)."""
        ocp = _ocp()
        meta = {"step": int(step), "loader_step": int(loader_step)}
        if config is not None:
            meta["config"] = json.loads(config) if isinstance(config, str) else dict(config)
        if extra:
            meta["extra"] = dict(extra)
        ok = self._mgr.save(
            int(step),
            args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
            force=True,
        )
        if not ok:
            raise RuntimeError(f"{self.directory}: orbax refused to save step {step}")

    def maybe_save(self, step: int, state, **kw) -> bool:
        """Save when ``step`` is a multiple of ``every`` (and not saved yet); returns whether it did."""
        if step % self.every or step in self._mgr.all_steps():
            return False
        self.save(step, state, **kw)
        return True

    def wait(self) -> None:
        """Block until a pending asynchronous save has committed."""
        self._mgr.wait_until_finished()

    def close(self) -> None:
        self._mgr.wait_until_finished()
        self._mgr.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ restore

    def restore(self, template_state, step: int | None = None, *, check_config: Mapping[str, Any] | str | None = None):
        """Restore checkpoint ``step`` (default: the latest) into the structure, shapes, dtypes
        and shardings of ``template_state``. Returns ``(state, meta)``.

        ``check_config``: if given, its ``"pipeline"`` entry must equal the stored one
        (a checkpoint of another model cannot be resumed) -- ValueError otherwise.
        """
        ocp = _ocp()
        if step is None:
            step = self.latest_step()
            if step is None:
                raise ValueError(f"{self.directory}: no committed checkpoint to restore")
        elif step not in self.all_steps():
            raise ValueError(f"{self.directory}: no checkpoint of step {step} (have {self.all_steps()})")
        meta = self._mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        if check_config is not None:
            want = json.loads(check_config) if isinstance(check_config, str) else dict(check_config)
            have = meta.get("config", {})
            if "pipeline" in want and have.get("pipeline") != want["pipeline"]:
                raise ValueError(
                    f"{os.path.join(self.directory, str(step))}: meta.config.pipeline differs from this run's model "
                    "config; refusing to resume a different model"
                )
        try:
            out = self._mgr.restore(
                step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_like(template_state)))
            )
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(
                f"{os.path.join(self.directory, str(step))}: state does not match this run's TrainState ({e})"
            ) from None
        return out["state"], meta
