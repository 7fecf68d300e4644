"""Device meshes for training: data parallel, optionally with FSDP-sharded params / optimizer state.

The mesh has two axes, ``("data", "fsdp")``:

* the batch is split over **both** axes (every device gets ``B / n_devices`` clips);
* params and optimizer state (and the EMA copy) are split over ``"fsdp"`` along their
  largest dimension divisible by the ``fsdp`` size (leaves smaller than ``min_shard_size``
  scalars, and leaves with no divisible dim, are replicated); with ``fsdp = 1`` everything
  is replicated (plain data parallelism).

The same code runs on 1 to N devices: the train step is one ``jax.jit`` whose inputs carry
these shardings; XLA's SPMD partitioner inserts the all-gathers of sharded params and the
reduce-scatter / all-reduce of gradients. On several hosts call
:func:`maybe_initialize_distributed` first (it runs ``jax.distributed.initialize()`` when the
environment describes a multi-process launch); ``jax.devices()`` is then the global device
list and :func:`shard_batch` assembles each process's local rows into global arrays.
"""

from __future__ import annotations

import os
from typing import Any, Mapping, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

__all__ = [
    "AXES",
    "BATCH_AXES",
    "maybe_initialize_distributed",
    "make_mesh",
    "batch_sharding",
    "shard_batch",
    "param_spec",
    "tree_shardings",
    "shard_tree",
    "replicated",
    "MODEL_BATCH_KEYS",
    "model_batch",
]

AXES = ("data", "fsdp")
BATCH_AXES = ("data", "fsdp")
MODEL_BATCH_KEYS = ("frames", "cond_images", "view", "fps_id", "motion_bucket_id")

_MULTI_ENV = ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS")


def maybe_initialize_distributed() -> bool:
    """Call ``jax.distributed.initialize()`` for a multi-process launch; return whether it did.

    Detected from the environment: ``JAX_COORDINATOR_ADDRESS`` (+ ``JAX_NUM_PROCESSES``,
    ``JAX_PROCESS_ID``, read by JAX itself), or a SLURM / Open MPI job with more than one
    task (JAX's cluster auto-detection fills in the rest). A single-process run does nothing.
    Must run before anything touches the devices.
    """
    env = os.environ
    multi = any(env.get(k) for k in _MULTI_ENV)
    multi = multi or int(env.get("SLURM_NTASKS", "1") or 1) > 1
    multi = multi or int(env.get("OMPI_COMM_WORLD_SIZE", "1") or 1) > 1
    if not multi:
        return False
    kw = {}
    addr = env.get("JAX_COORDINATOR_ADDRESS") or env.get("COORDINATOR_ADDRESS")
    if addr:
        kw["coordinator_address"] = addr
        if env.get("JAX_NUM_PROCESSES"):
            kw["num_processes"] = int(env["JAX_NUM_PROCESSES"])
        if env.get("JAX_PROCESS_ID"):
            kw["process_id"] = int(env["JAX_PROCESS_ID"])
    jax.distributed.initialize(**kw)
    return True


def make_mesh(data: int | None = None, fsdp: int = 1, devices: Sequence | None = None) -> Mesh:
    """A ``(data, fsdp)`` mesh over ``devices`` (default: all, across processes).

    ``data`` None takes ``n_devices // fsdp``; ``data * fsdp`` must equal the device count.
    """
    devs = list(jax.devices() if devices is None else devices)
    n = len(devs)
    if fsdp < 1 or n % fsdp:
        raise ValueError(f"mesh: fsdp={fsdp} must be >= 1 and divide the {n} devices")
    if data is None:
        data = n // fsdp
    if data * fsdp != n:
        raise ValueError(f"mesh: data={data} x fsdp={fsdp} != {n} devices")
    return Mesh(np.asarray(devs, dtype=object).reshape(data, fsdp), AXES)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def batch_sharding(mesh: Mesh, ndim: int) -> NamedSharding:
    """Leading (batch) dim split over ``("data", "fsdp")``, the rest replicated."""
    return NamedSharding(mesh, P(BATCH_AXES, *([None] * (ndim - 1))))


def model_batch(arrays: Mapping[str, Any]) -> dict:
    """The entries of a loader batch the train step reads (:data:`MODEL_BATCH_KEYS`)."""
    missing = [k for k in MODEL_BATCH_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"batch: missing {missing} (have {sorted(arrays)})")
    return {k: arrays[k] for k in MODEL_BATCH_KEYS}


def shard_batch(arrays: Mapping[str, Any], mesh: Mesh) -> dict:
    """Process-local numpy batch -> global ``jax.Array`` s split over the mesh's batch axes.

    The global batch (``B_local * process_count``) must divide over all mesh devices.
    """
    n = mesh.devices.size
    out = {}
    for k, v in arrays.items():
        v = np.asarray(v)
        gb = v.shape[0] * jax.process_count()
        if gb % n:
            raise ValueError(f"batch: global batch {gb} ({k}) does not divide over the {n} devices of the mesh")
        out[k] = jax.make_array_from_process_local_data(batch_sharding(mesh, v.ndim), v)
    return out


def param_spec(shape: Sequence[int], fsdp: int, min_shard_size: int = 2**14) -> P:
    """PartitionSpec of one param / optimizer-state leaf: its largest dim divisible by
    ``fsdp`` over the ``"fsdp"`` axis (ties: the last such dim), or replicated."""
    shape = tuple(int(s) for s in shape)
    if fsdp <= 1 or not shape or int(np.prod(shape)) < min_shard_size:
        return P()
    best = None
    for i, s in enumerate(shape):
        if s % fsdp == 0 and (best is None or s >= shape[best]):
            best = i
    if best is None:
        return P()
    spec = [None] * len(shape)
    spec[best] = "fsdp"
    return P(*spec)


def tree_shardings(tree, mesh: Mesh, min_shard_size: int = 2**14):
    """NamedSharding per leaf of ``tree`` (params, optimizer state, a whole TrainState)."""
    fsdp = mesh.shape["fsdp"]

    def one(x):
        return NamedSharding(mesh, param_spec(np.shape(x), fsdp, min_shard_size))

    return jax.tree_util.tree_map(one, tree)


def shard_tree(tree, mesh: Mesh, min_shard_size: int = 2**14):
    """``device_put`` every leaf with :func:`tree_shardings` (returns the placed tree)."""
    return jax.device_put(tree, tree_shardings(tree, mesh, min_shard_size))
