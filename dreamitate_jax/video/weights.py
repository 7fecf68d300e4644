"""Checkpoint IO: safetensors reading/writing and torch -> flax conversion.

Generic machinery (used by every converter in ``dreamitate_jax.video``):

* ``load_safetensors(path)`` -- one ``.safetensors`` file -> ``{key: np.ndarray}``
  (memory-mapped, zero-copy; every safetensors dtype incl. BF16 / F8 via ml_dtypes).
* ``load_state_dict(path_or_dir, weights_name)`` -- a single file, a folder holding one
  ``<weights_name>.safetensors`` or a sharded folder with ``<weights_name>.safetensors.index.json``.
* ``read_config(dir)`` -- ``config.json`` as a dict.
* ``torch_key_to_flax_path(key)`` -- the naming rule of our ports: split on ``.``, glue each
  list index to the list name (``down_blocks.0`` -> ``down_blocks_0``, ``to_out.0`` ->
  ``to_out_0``, ``ff.net.0.proj`` -> ``ff/net_0/proj``); the final ``weight`` is renamed
  to whatever the flax template has there (``kernel`` for Dense/Conv, ``scale`` for
  norms, ``embedding`` for nn.Embed) by ``convert_state_dict``.
* ``torch_to_flax_kernel(w)`` -- Linear (out, in) -> Dense (in, out); Conv1d OIW -> WIO;
  Conv2d OIHW -> HWIO; Conv3d OIDHW -> DHWIO. ``flax_to_torch_kernel`` is its inverse.
* ``convert_state_dict(state_dict, template, ...)`` -- rename + transpose a whole state dict
  against a flax param template (arrays or ``jax.ShapeDtypeStruct``, e.g. from
  ``jax.eval_shape``); missing keys, unexpected keys and shape mismatches raise one
  ``ValueError`` that names the first few offending keys.
* ``save_params_safetensors`` / ``load_params_safetensors`` -- our own flat param files
  (keys ``a/b/c``), written atomically (tmp file + ``os.replace``).

UNet specific: ``load_unet(path_or_dir) -> (UNetConfig, params)`` for a diffusers
``UNetSpatioTemporalConditionModel`` folder (``config.json`` +
``diffusion_pytorch_model*.safetensors``), or an SVD pipeline root containing ``unet/``;
``unet_to_torch_state_dict(params)`` is the inverse.

UNet param tree (``dreamitate_jax.video.unet``; each name is the diffusers module name, list
entries ``<list>_<i>``; kernels in flax layout)::

  conv_in, conv_norm_out, conv_out                      Conv / GroupNorm
  time_embedding/{linear_1,linear_2}                    TimestepEmbedding (timestep)
  add_embedding/{linear_1,linear_2}                     TimestepEmbedding (added_time_ids)
  down_blocks_<i>/resnets_<j>                           SpatioTemporalResBlock:
      spatial_res_block/{norm1,conv1,time_emb_proj,norm2,conv2[,conv_shortcut]}
      temporal_res_block/{norm1,conv1,time_emb_proj,norm2,conv2}   (3x1x1 Conv3d kernels)
      time_mixer/mix_factor                                        (AlphaBlender, shape (1,))
  down_blocks_<i>/attentions_<j>                        TransformerSpatioTemporalModel:
      norm, proj_in, proj_out, time_pos_embed/{linear_1,linear_2}, time_mixer/mix_factor
      transformer_blocks_<k>/{norm1,attn1,norm2,attn2,norm3,ff}
      temporal_transformer_blocks_<k>/{norm_in,ff_in,norm1,attn1,norm2,attn2,norm3,ff}
        attn*: to_q, to_k, to_v (no bias), to_out_0;  ff*: net_0/proj (GEGLU), net_2
  down_blocks_<i>/downsamplers_0/conv                   3x3 stride-2 Conv
  mid_block/{resnets_0,attentions_0,resnets_1}
  up_blocks_<i>/{resnets_<j>,attentions_<j>,upsamplers_0/conv}
"""

from __future__ import annotations

import json
import os
import re
import struct
import tempfile
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from ..camera import as_created

__all__ = [
    "load_safetensors",
    "save_safetensors",
    "load_state_dict",
    "read_config",
    "torch_key_to_flax_path",
    "torch_to_flax_kernel",
    "flax_to_torch_kernel",
    "convert_state_dict",
    "flatten_params",
    "unflatten_params",
    "save_params_safetensors",
    "load_params_safetensors",
    "load_unet",
    "load_diffusers_unet",
    "unet_to_torch_state_dict",
]


# ---------------------------------------------------------------------------------------
# safetensors format (https://github.com/huggingface/safetensors: u64 LE header size,
# JSON header {key: {dtype, shape, data_offsets}, "__metadata__": {...}}, raw LE bytes)
# ---------------------------------------------------------------------------------------


def _dtype_table() -> dict[str, np.dtype]:
    import ml_dtypes

    return {
        "F64": np.dtype("<f8"), "F32": np.dtype("<f4"), "F16": np.dtype("<f2"),
        "BF16": np.dtype(ml_dtypes.bfloat16),
        "F8_E4M3": np.dtype(ml_dtypes.float8_e4m3fn), "F8_E5M2": np.dtype(ml_dtypes.float8_e5m2),
        "I64": np.dtype("<i8"), "I32": np.dtype("<i4"), "I16": np.dtype("<i2"), "I8": np.dtype("i1"),
        "U64": np.dtype("<u8"), "U32": np.dtype("<u4"), "U16": np.dtype("<u2"), "U8": np.dtype("u1"),
        "BOOL": np.dtype("bool"),
    }


_MAX_HEADER = 100 * 1024 * 1024


def _read_header(path: str) -> tuple[dict, int]:
    try:
        with open(path, "rb") as f:
            raw = f.read(8)
            if len(raw) != 8:
                raise ValueError(f"{path}: not a safetensors file (shorter than 8 bytes)")
            (n,) = struct.unpack("<Q", raw)
            if n > _MAX_HEADER:
                raise ValueError(f"{path}: not a safetensors file (header size {n} is implausible)")
            hdr = f.read(n)
    except OSError as e:
        raise ValueError(f"{path}: cannot read safetensors file: {e}") from e
    if len(hdr) != n:
        raise ValueError(f"{path}: truncated safetensors header")
    try:
        header = json.loads(hdr.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: safetensors header is not valid JSON: {e}") from e
    if not isinstance(header, dict):
        raise ValueError(f"{path}: safetensors header is not a JSON object")
    return header, 8 + n


def load_safetensors(path: str | os.PathLike, *, copy: bool = False) -> dict[str, np.ndarray]:
    """Read one ``.safetensors`` file into ``{key: np.ndarray}`` (memory-mapped unless copy)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"{path}: no such safetensors file")
    header, start = _read_header(path)
    size = os.path.getsize(path)
    table = _dtype_table()
    header.pop("__metadata__", None)
    if not header:
        return {}
    mm = np.memmap(path, dtype=np.uint8, mode="r")
    out = {}
    for key, info in header.items():
        try:
            dt = table[info["dtype"]]
            shape = tuple(int(s) for s in info["shape"])
            b, e = (int(o) for o in info["data_offsets"])
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{path}: tensor '{key}': malformed header entry {info!r}") from err
        nbytes = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
        if e - b != nbytes or b < 0 or start + e > size:
            raise ValueError(
                f"{path}: tensor '{key}': data_offsets {[b, e]} do not fit dtype {info['dtype']} shape {list(shape)}"
                f" in a file of {size} bytes")
        arr = mm[start + b:start + e].view(dt).reshape(shape)
        out[key] = np.array(arr) if copy else arr
    return out


def save_safetensors(tensors: Mapping[str, np.ndarray], path: str | os.PathLike,
                     metadata: Mapping[str, str] | None = None) -> None:
    """Write ``{key: array}`` as a safetensors file, atomically (tmp file + os.replace)."""
    path = os.fspath(path)
    inv = {v: k for k, v in _dtype_table().items()}
    header: dict[str, Any] = {}
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    arrays = []
    off = 0
    for key in sorted(tensors):
        a = np.ascontiguousarray(np.asarray(tensors[key]))
        if a.dtype.byteorder == ">":
            a = a.astype(a.dtype.newbyteorder("<"))
        code = inv.get(a.dtype)
        if code is None:
            raise ValueError(f"{path}: tensor '{key}': dtype {a.dtype} cannot be stored in safetensors")
        header[key] = {"dtype": code, "shape": list(a.shape), "data_offsets": [off, off + a.nbytes]}
        arrays.append(a)
        off += a.nbytes
    hdr = json.dumps(header, separators=(",", ":")).encode("utf-8")
    hdr += b" " * ((-len(hdr)) % 8)
    d = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(d):
        raise ValueError(f"{path}: directory {d} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".safetensors", dir=d)
    try:
        as_created(fd)
        with os.fdopen(fd, "wb") as f:
            f.write(struct.pack("<Q", len(hdr)))
            f.write(hdr)
            for a in arrays:
                f.write(a.tobytes())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def read_config(path_or_dir: str | os.PathLike) -> dict:
    """``config.json`` of a diffusers/transformers model folder (or the file itself)."""
    p = os.fspath(path_or_dir)
    if os.path.isdir(p):
        p = os.path.join(p, "config.json")
    if not os.path.isfile(p):
        raise ValueError(f"{p}: no config.json")
    try:
        with open(p) as f:
            cfg = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{p}: cannot parse config.json: {e}") from e
    if not isinstance(cfg, dict):
        raise ValueError(f"{p}: config.json is not a JSON object")
    return cfg


def load_state_dict(path_or_dir: str | os.PathLike, weights_name: str = "diffusion_pytorch_model",
                    *, variant: str | None = None, copy: bool = False) -> dict[str, np.ndarray]:
    """A torch state dict from safetensors: a file, a folder with ``<weights_name>.safetensors``,
    or a sharded folder with ``<weights_name>.safetensors.index.json`` (+ its shards).

    ``variant`` (e.g. ``"fp16"``) selects diffusers' ``<weights_name>.<variant>.safetensors``.
    Without it, a folder holding only one variant (e.g. just the ``.fp16`` file, as the SVD
    hub repos offer) is read from that variant.
    """
    p = os.fspath(path_or_dir)
    if variant:
        weights_name = f"{weights_name}.{variant}"
    elif os.path.isdir(p) and not any(
            os.path.isfile(os.path.join(p, f"{weights_name}{ext}"))
            for ext in (".safetensors", ".safetensors.index.json")):
        pat = re.compile(re.escape(weights_name) + r"\.([A-Za-z0-9_-]+)\.safetensors(\.index\.json)?$")
        variants = sorted({m.group(1) for f in os.listdir(p) if (m := pat.match(f))})
        if len(variants) == 1:
            weights_name = f"{weights_name}.{variants[0]}"
    if os.path.isfile(p):
        if p.endswith(".index.json"):
            return _load_sharded(p, copy)
        return load_safetensors(p, copy=copy)
    if not os.path.isdir(p):
        raise ValueError(f"{p}: no such file or directory")
    single = os.path.join(p, f"{weights_name}.safetensors")
    index = os.path.join(p, f"{weights_name}.safetensors.index.json")
    if os.path.isfile(single):
        return load_safetensors(single, copy=copy)
    if os.path.isfile(index):
        return _load_sharded(index, copy)
    found = sorted(f for f in os.listdir(p) if f.endswith(".safetensors") or f.endswith(".index.json"))
    raise ValueError(
        f"{p}: neither {weights_name}.safetensors nor {weights_name}.safetensors.index.json found"
        + (f" (found: {', '.join(found[:5])})" if found else " (no safetensors files; .bin checkpoints are not supported)"))


def _load_sharded(index_path: str, copy: bool) -> dict[str, np.ndarray]:
    try:
        with open(index_path) as f:
            index = json.load(f)
        weight_map = index["weight_map"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{index_path}: not a safetensors index (needs a 'weight_map'): {e}") from e
    if not isinstance(weight_map, dict):
        raise ValueError(f"{index_path}: field 'weight_map' is not an object")
    d = os.path.dirname(index_path)
    out: dict[str, np.ndarray] = {}
    for shard in sorted(set(weight_map.values())):
        if os.path.basename(shard) != shard:
            raise ValueError(f"{index_path}: field 'weight_map': shard name {shard!r} must be a plain file name")
        out.update(load_safetensors(os.path.join(d, shard), copy=copy))
    missing = [k for k in weight_map if k not in out]
    if missing:
        raise ValueError(f"{index_path}: {len(missing)} keys of 'weight_map' are not in their shards, "
                         f"e.g. {missing[:5]}")
    return out


# ---------------------------------------------------------------------------------------
# Renaming and transposition
# ---------------------------------------------------------------------------------------


def torch_key_to_flax_path(key: str) -> tuple[str, ...]:
    """``a.b.0.c.weight`` -> ``("a", "b_0", "c", "weight")`` (indices glued to the list name)."""
    out: list[str] = []
    for part in key.split("."):
        if part.isdigit() and out:
            out[-1] = f"{out[-1]}_{part}"
        else:
            out.append(part)
    return tuple(out)


def torch_to_flax_kernel(w: np.ndarray) -> np.ndarray:
    """Torch weight layout -> flax kernel layout, by rank.

    Linear (out, in) -> (in, out); Conv1d (O, I, W) -> (W, I, O); Conv2d (O, I, H, W) ->
    (H, W, I, O); Conv3d (O, I, D, H, W) -> (D, H, W, I, O).
    """
    w = np.asarray(w)
    if w.ndim == 2:
        return w.T
    if w.ndim in (3, 4, 5):
        return np.transpose(w, tuple(range(2, w.ndim)) + (1, 0))
    raise ValueError(f"torch_to_flax_kernel: cannot convert a weight of rank {w.ndim} (shape {w.shape})")


def flax_to_torch_kernel(k: np.ndarray) -> np.ndarray:
    """Inverse of ``torch_to_flax_kernel``."""
    k = np.asarray(k)
    if k.ndim == 2:
        return k.T
    if k.ndim in (3, 4, 5):
        n = k.ndim
        return np.transpose(k, (n - 1, n - 2) + tuple(range(n - 2)))
    raise ValueError(f"flax_to_torch_kernel: cannot convert a kernel of rank {k.ndim} (shape {k.shape})")


def flatten_params(tree: Mapping, sep: str = "/") -> dict[str, Any]:
    """Nested dict -> ``{"a/b/c": leaf}``."""
    out: dict[str, Any] = {}

    def rec(node, prefix):
        for k, v in node.items():
            name = f"{prefix}{sep}{k}" if prefix else str(k)
            if isinstance(v, Mapping):
                rec(v, name)
            else:
                out[name] = v

    rec(tree, "")
    return out


def unflatten_params(flat: Mapping[str, Any], sep: str = "/") -> dict:
    out: dict = {}
    for k, v in flat.items():
        parts = k.split(sep)
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"params: key '{k}' collides with a leaf at '{p}'")
        node[parts[-1]] = v
    return out


def _few(keys: Iterable[str], n: int = 5) -> str:
    keys = list(keys)
    s = ", ".join(repr(k) for k in keys[:n])
    return s + (f", ... ({len(keys)} in all)" if len(keys) > n else "")


def convert_state_dict(
    state_dict: Mapping[str, np.ndarray],
    template: Mapping,
    *,
    rename: Callable[[str], tuple[str, ...] | str | None] | None = None,
    transforms: Mapping[str, Callable[[np.ndarray], np.ndarray]] | None = None,
    ignore: Callable[[str], bool] | None = None,
    dtype=None,
    source: str = "checkpoint",
) -> dict:
    """Rename + transpose a torch state dict into a flax params pytree shaped like ``template``.

    Args:
      state_dict: ``{torch_key: array}``.
      template: nested dict whose leaves have ``.shape`` (arrays or ShapeDtypeStruct).
      rename: torch key -> flax path (tuple or "/"-joined str); return None to drop the key.
        Default ``torch_key_to_flax_path``. A final ``weight`` is matched to the template's
        ``kernel`` / ``scale`` / ``embedding`` leaf, whichever exists.
      transforms: ``{"/"-joined flax path: fn}`` custom per-leaf transforms (e.g. reshape a
        fused qkv); default: ``torch_to_flax_kernel`` for ``kernel`` leaves, identity else.
      ignore: torch keys for which it returns True are skipped (e.g. buffers).
      dtype: cast every leaf to this dtype (default: the template leaf's dtype).
      source: file/folder name used in error messages.
    Raises:
      ValueError naming the first few missing keys, unexpected keys or shape mismatches.
    """
    tmpl = flatten_params(template)
    rename = rename or torch_key_to_flax_path
    transforms = dict(transforms or {})
    out: dict[str, np.ndarray] = {}
    origin: dict[str, str] = {}
    unexpected: list[str] = []
    mismatched: list[str] = []
    mismatched_names: set[str] = set()
    for key in state_dict:
        if ignore is not None and ignore(key):
            continue
        path = rename(key)
        if path is None:
            continue
        parts = tuple(path.split("/")) if isinstance(path, str) else tuple(path)
        name = "/".join(parts)
        if name not in tmpl and parts[-1] == "weight":
            for alt in ("kernel", "scale", "embedding"):
                cand = "/".join(parts[:-1] + (alt,))
                if cand in tmpl:
                    name = cand
                    break
        if name not in tmpl:
            unexpected.append(key)
            continue
        if name in out:
            raise ValueError(f"{source}: keys '{origin[name]}' and '{key}' both map to param '{name}'")
        w = np.asarray(state_dict[key])
        fn = transforms.get(name)
        if fn is not None:
            w = fn(w)
        elif name.endswith("/kernel") or name == "kernel":
            w = torch_to_flax_kernel(w) if w.ndim >= 2 else w
        want = tuple(tmpl[name].shape)
        if tuple(w.shape) != want:
            mismatched.append(f"'{key}' -> '{name}': checkpoint {tuple(np.shape(state_dict[key]))}"
                              f" (converted {tuple(w.shape)}) vs expected {want}")
            mismatched_names.add(name)
            continue
        target = np.dtype(dtype) if dtype is not None else np.dtype(getattr(tmpl[name], "dtype", w.dtype))
        out[name] = w.astype(target, copy=False) if w.dtype != target else w
        origin[name] = key
    missing = [k for k in tmpl if k not in out and k not in mismatched_names]
    problems = []
    if mismatched:
        problems.append(f"{len(mismatched)} shape mismatch(es): " + "; ".join(mismatched[:5]))
    if missing:
        problems.append(f"{len(missing)} missing param(s) (no checkpoint key maps to them): {_few(missing)}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected checkpoint key(s): {_few(unexpected)}")
    if problems:
        raise ValueError(f"{source}: cannot convert: " + " | ".join(problems))
    return unflatten_params(out)


# ---------------------------------------------------------------------------------------
# Our own param files
# ---------------------------------------------------------------------------------------


def save_params_safetensors(params: Mapping, path: str | os.PathLike,
                            metadata: Mapping[str, str] | None = None) -> None:
    """Save a params pytree as a flat safetensors file (keys ``a/b/c``), atomically."""
    flat = {k: np.asarray(v) for k, v in flatten_params(params).items()}
    save_safetensors(flat, path, metadata={"format": "dreamitate_jax.params", **(metadata or {})})


def load_params_safetensors(path: str | os.PathLike, template: Mapping | None = None) -> dict:
    """Load a file written by ``save_params_safetensors`` (numpy arrays, copied into memory).

    With ``template``, also check that the keys and shapes match it exactly.
    """
    flat = load_safetensors(path, copy=True)
    if template is not None:
        tmpl = flatten_params(template)
        missing = [k for k in tmpl if k not in flat]
        extra = [k for k in flat if k not in tmpl]
        bad = [f"'{k}': file {flat[k].shape} vs expected {tuple(tmpl[k].shape)}"
               for k in tmpl if k in flat and tuple(flat[k].shape) != tuple(tmpl[k].shape)]
        problems = []
        if bad:
            problems.append("shape mismatch: " + "; ".join(bad[:5]))
        if missing:
            problems.append(f"missing: {_few(missing)}")
        if extra:
            problems.append(f"unexpected: {_few(extra)}")
        if problems:
            raise ValueError(f"{os.fspath(path)}: params do not match the model: " + " | ".join(problems))
    return unflatten_params(flat)


# ---------------------------------------------------------------------------------------
# UNet
# ---------------------------------------------------------------------------------------


def _unet_dir(path_or_dir: str) -> str:
    p = os.fspath(path_or_dir)
    if os.path.isdir(os.path.join(p, "unet")) and not os.path.isfile(os.path.join(p, "config.json")):
        return os.path.join(p, "unet")
    return p


def load_unet(path_or_dir: str | os.PathLike, *, variant: str | None = None, as_numpy: bool = False,
              **config_overrides):
    """Load a diffusers ``UNetSpatioTemporalConditionModel`` folder into ``(UNetConfig, params)``.

    ``path_or_dir``: the UNet folder (``config.json`` + ``diffusion_pytorch_model.safetensors``
    or a sharded ``diffusion_pytorch_model.safetensors.index.json``), or an SVD pipeline
    root containing ``unet/``. ``variant="fp16"`` reads ``diffusion_pytorch_model.fp16.safetensors``
    (picked automatically when it is the only one there). ``config_overrides`` go to ``UNetConfig`` (e.g.
    ``dtype="bfloat16"``, ``remat=True``). Params are fp32 (``param_dtype``) jax arrays on
    the default device (numpy arrays with ``as_numpy=True``).
    """
    import jax

    from dreamitate_jax.video import unet as unet_lib

    d = _unet_dir(os.fspath(path_or_dir))
    if not os.path.isdir(d):
        raise ValueError(f"{d}: not a directory (expected a diffusers UNet folder)")
    cfg = unet_lib.UNetConfig.from_diffusers_config(read_config(d), **config_overrides)
    sd = load_state_dict(d, "diffusion_pytorch_model", variant=variant)
    params = convert_state_dict(sd, unet_lib.param_shapes(cfg), source=d)
    if not as_numpy:
        params = jax.device_put(params)
    return cfg, params


def unet_to_torch_state_dict(params: Mapping) -> dict[str, np.ndarray]:
    """Our UNet params -> diffusers state dict (inverse of the conversion; for export/tests)."""
    out = {}
    for name, v in flatten_params(params).items():
        parts = name.split("/")
        leaf = parts[-1]
        v = np.asarray(v)
        if leaf == "kernel":
            v = flax_to_torch_kernel(v)
            leaf = "weight"
        elif leaf == "scale":
            leaf = "weight"
        key = ".".join(re.sub(r"_(\d+)$", r".\1", p) if p not in ("linear_1", "linear_2") else p
                       for p in parts[:-1])
        out[f"{key}.{leaf}" if key else leaf] = v
    return out


# the name for it
load_diffusers_unet = load_unet
