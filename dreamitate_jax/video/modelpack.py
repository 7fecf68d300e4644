"""A trained video model as one folder: configs + params, loadable without the training code.

Layout of a *model pack* (what ``experiments/train_small_push.py`` ships in
``assets/checkpoints/``, and what ``dreamitate generate / evaluate / demo --checkpoint`` read)::

    DIR/pipeline.json                 format tag, PipelineConfig (all three networks), info, files
    DIR/params-00000-of-0000N.safetensors   flat params ``unet/...``, ``vae/...``, ``embedder/...``

``info`` is free metadata the consumers use: ``task``, ``width``, ``height`` (model
resolution), ``fps`` (frame rate of the packed video), ``fps_id`` / ``motion_bucket_id``
(micro-conditioning it was trained with), ``num_steps`` (sampler steps), ``train_steps``.

Params are stored in ``dtype`` (bfloat16 by default: half the bytes; the model computes in
fp32 after loading, which the tests bound) and split into files of at most
``max_file_bytes``. Saving is atomic: everything is written into a temporary sibling folder
that is renamed into place, so a reader never sees half a pack.

:func:`load_model` also accepts a diffusers SVD folder (``unet/``, ``vae/``,
``image_encoder/``), with the paper's defaults as ``info``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from ..camera import atomic_write_folder
from . import embedder as emb_lib
from . import pipeline as pl
from . import vae as vae_lib
from .weights import flatten_params, load_safetensors, save_safetensors, unflatten_params

__all__ = ["FORMAT", "config_to_dict", "config_from_dict", "save_pack", "load_pack", "load_model", "is_pack"]

FORMAT = "dreamitate-jax-model-pack"
VERSION = 1
PAPER_INFO = dict(task=None, width=768, height=448, fps=6, fps_id=6, motion_bucket_id=200, num_steps=30)


def _classes():
    from .unet import UNetConfig

    return {c.__name__: c for c in (pl.PipelineConfig, UNetConfig, vae_lib.VAEConfig,
                                    emb_lib.SmallImageEncoderConfig, emb_lib.CLIPVisionConfig)}


def config_to_dict(cfg) -> dict:
    """A config dataclass (nested) -> JSON-ready dict with ``__class__`` tags; dtypes as names."""

    def enc(v):
        if dataclasses.is_dataclass(v):
            d = {f.name: enc(getattr(v, f.name)) for f in dataclasses.fields(v)}
            d["__class__"] = type(v).__name__
            return d
        if isinstance(v, (tuple, list)):
            return [enc(x) for x in v]
        if v is None or isinstance(v, (bool, int, float, str)):
            return v
        try:
            return {"__dtype__": str(jnp.dtype(v))}
        except TypeError:
            raise ValueError(f"config_to_dict: cannot encode {v!r} ({type(v).__name__})") from None

    return enc(cfg)


def config_from_dict(d: Mapping[str, Any], source: str = "config"):
    """Inverse of :func:`config_to_dict` (lists become tuples, as the dataclasses hold them)."""
    classes = _classes()

    def dec(v, where):
        if isinstance(v, Mapping):
            if "__dtype__" in v:
                return jnp.dtype(v["__dtype__"]).type
            name = v.get("__class__")
            if name not in classes:
                raise ValueError(f"{source}: {where}: unknown config class {name!r}")
            cls = classes[name]
            names = {f.name for f in dataclasses.fields(cls)}
            unknown = sorted(set(v) - names - {"__class__"})
            if unknown:
                raise ValueError(f"{source}: {where}: unknown fields {unknown} for {name}")
            kw = {k: dec(x, f"{where}.{k}") for k, x in v.items() if k != "__class__"}
            try:
                return cls(**kw)
            except (TypeError, ValueError) as e:
                raise ValueError(f"{source}: {where}: {e}") from None
        if isinstance(v, list):
            return tuple(dec(x, where) for x in v)
        return v

    return dec(d, "pipeline")


def is_pack(path) -> bool:
    return (Path(path) / "pipeline.json").is_file()


def save_pack(path, cfg: pl.PipelineConfig, params: Mapping, *, info: Mapping[str, Any] | None = None,
              dtype: Any = "bfloat16", max_file_bytes: int = 32 * 1024 * 1024) -> list[Path]:
    """Write ``params`` ({"unet", "vae", "embedder"}) and ``cfg`` as a model pack at ``path``
    (replacing an existing pack there atomically). Returns the files written."""
    path = Path(path)
    if max_file_bytes < 1024:
        raise ValueError(f"save_pack: max_file_bytes must be >= 1024, got {max_file_bytes}")
    parts = [k for k in ("unet", "vae", "embedder") if k in params]
    if not parts or set(params) - set(parts):
        raise ValueError(f"save_pack: params must hold some of unet / vae / embedder, got {sorted(params)}")
    np_dtype = np.dtype(jnp.dtype(dtype))
    flat = flatten_params(jax.device_get(dict(params)))
    arrays = {}
    for k, v in flat.items():
        a = np.asarray(v)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"save_pack: param {k} is not finite")
        arrays[k] = a.astype(np_dtype) if np.issubdtype(a.dtype, np.floating) else a
    # greedy split into files of <= max_file_bytes (a single larger tensor gets its own file)
    shards, cur, size = [], {}, 0
    for k in sorted(arrays):
        n = arrays[k].nbytes
        if cur and size + n > max_file_bytes:
            shards.append(cur)
            cur, size = {}, 0
        cur[k] = arrays[k]
        size += n
    shards.append(cur)
    names = [f"params-{i:05d}-of-{len(shards):05d}.safetensors" for i in range(len(shards))]
    meta = dict(format=FORMAT, version=VERSION, pipeline=config_to_dict(cfg), info=dict(info or {}),
                params=dict(files=names, dtype=str(np_dtype), parts=parts,
                                                                     count=int(sum(a.size for a in arrays.values()))))
    def fill(tmp: Path) -> None:
        for name, shard in zip(names, shards):
            save_safetensors(shard, tmp / name, metadata={"format": FORMAT})
        (tmp / "pipeline.json").write_text(json.dumps(meta, indent=1, sort_keys=True))

    atomic_write_folder(path, fill)
    return [path / "pipeline.json"] + [path / n for n in names]


def load_pack(path, dtype: Any = jnp.float32):
    """Read a model pack -> ``(PipelineConfig, params, info)``; params as ``dtype`` numpy arrays,
    checked against the config's parameter shapes. A pack may hold only some networks
    (e.g. a trained VAE: ``params`` then has only that key)."""
    path = Path(path)
    mf = path / "pipeline.json"
    if not mf.is_file():
        raise ValueError(f"{path}: not a model pack (no pipeline.json)")
    try:
        meta = json.loads(mf.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{mf}: not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(f"{mf}: field 'format' is not {FORMAT!r}")
    if int(meta.get("version", -1)) > VERSION:
        raise ValueError(f"{mf}: pack version {meta.get('version')} is newer than this code ({VERSION})")
    cfg = config_from_dict(meta.get("pipeline") or {}, source=str(mf))
    if not isinstance(cfg, pl.PipelineConfig):
        raise ValueError(f"{mf}: field 'pipeline' is not a PipelineConfig")
    flat = {}
    for name in meta.get("params", {}).get("files", []):
        f = path / name
        if not f.is_file():
            raise ValueError(f"{mf}: params file {name} is missing")
        flat.update(load_safetensors(f, copy=True))
    np_dtype = np.dtype(jnp.dtype(dtype))
    flat = {k: (v.astype(np_dtype) if np.issubdtype(v.dtype, np.floating) or v.dtype.kind == "V" or
                str(v.dtype) == "bfloat16" else v) for k, v in flat.items()}
    params = unflatten_params(flat)
    parts = meta.get("params", {}).get("parts", ["unet", "vae", "embedder"])
    full = jax.eval_shape(lambda k: pl.init_pipeline_params(cfg, k), jax.random.PRNGKey(0))
    expect = flatten_params({k: full[k] for k in parts})
    missing = [k for k in expect if k not in flat]
    extra = [k for k in flat if k not in expect]
    bad = [k for k in expect if k in flat and tuple(flat[k].shape) != tuple(expect[k].shape)]
    if missing or extra or bad:
        raise ValueError(f"{path}: params do not match pipeline.json's model: missing {missing[:3]}, "
                         f"unexpected {extra[:3]}, wrong shape {bad[:3]}")
    info = dict(PAPER_INFO)
    info.update(meta.get("info") or {})
    return cfg, params, info


def load_model(path, **diffusers_kw):
    """A model pack or a diffusers SVD folder -> ``(PipelineConfig, params, info)`` (all three networks)."""
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"{path}: checkpoint must be a folder (a model pack or a diffusers SVD pipeline)")
    if is_pack(path):
        cfg, params, info = load_pack(path)
        if set(params) != {"unet", "vae", "embedder"}:
            raise ValueError(f"{path}: the pack holds only {sorted(params)}, not a whole video model")
        return cfg, params, info
    cfg, params = pl.load_pipeline(str(path), **diffusers_kw)
    return cfg, params, dict(PAPER_INFO)
