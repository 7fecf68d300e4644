"""JAX's persistent compilation cache for the command line and the experiment scripts.

On a CPU, XLA spends longer compiling the tracker (~60 s on 2 cores at 192x112) than running it
on a clip (~8 s); kept on disk, a second process loads the compiled program in ~3 s (its ~14 s
of tracing remain). The
library itself never turns this on (importing it has no side effects); ``dreamitate`` commands,
``experiments/`` scripts and the test suite do, through :func:`enable_compilation_cache`.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

__all__ = ["ENV", "default_cache_dir", "enable_compilation_cache"]

ENV = "DREAMITATE_JAX_CACHE"  # a folder, or "0" / "off" / "" to turn the cache off


def default_cache_dir() -> Optional[Path]:
    """``$DREAMITATE_JAX_CACHE`` if set (``None`` when it says off), else
    ``$XDG_CACHE_HOME/dreamitate_jax/xla`` (``~/.cache/dreamitate_jax/xla``)."""
    v = os.environ.get(ENV)
    if v is not None:
        return None if v.strip().lower() in ("", "0", "off", "false", "no") else Path(v).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "dreamitate_jax" / "xla"


def enable_compilation_cache(path=None, min_compile_s: float = 1.0) -> Optional[str]:
    """Persist compilations that took at least ``min_compile_s`` under ``path`` (default
    :func:`default_cache_dir`). Call before the first compilation. Returns the folder used, or
    ``None`` when turned off or when the folder cannot be created (a read-only home: the run
    goes on uncached)."""
    d = Path(path).expanduser() if path is not None else default_cache_dir()
    if d is None:
        return None
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", str(d.resolve()))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_s))
    return str(d.resolve())
