"""The persistent compilation cache switch (environment, fallbacks, and that it does persist)."""
import os
import subprocess
import sys
from pathlib import Path

from dreamitate_jax import jaxcache


def test_cache_dir_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(jaxcache.ENV, str(tmp_path / "c"))
    assert jaxcache.default_cache_dir() == tmp_path / "c"
    for off in ("0", "off", "", "False"):
        monkeypatch.setenv(jaxcache.ENV, off)
        assert jaxcache.default_cache_dir() is None
        assert jaxcache.enable_compilation_cache() is None
    monkeypatch.delenv(jaxcache.ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert jaxcache.default_cache_dir() == tmp_path / "xdg" / "dreamitate_jax" / "xla"
    (tmp_path / "file").write_text("x")  # a folder that cannot be made: the run goes on uncached
    assert jaxcache.enable_compilation_cache(tmp_path / "file" / "sub") is None


def test_compilations_persist_across_processes(tmp_path):
    code = ("import jax, jax.numpy as jnp\n"
            "from dreamitate_jax.jaxcache import enable_compilation_cache\n"
            "print(enable_compilation_cache(min_compile_s=0))\n"
            "print(float(jax.jit(lambda x: jnp.sin(x) @ x.T)(jnp.ones((8, 8))).sum()))\n")
    env = dict(os.environ, DREAMITATE_JAX_CACHE=str(tmp_path / "cache"), JAX_PLATFORMS="cpu")
    root = Path(__file__).resolve().parents[1]
    outs = [subprocess.run([sys.executable, "-c", code], env=env, cwd=root, capture_output=True, text=True, check=True)
            for _ in range(2)]
    assert outs[0].stdout == outs[1].stdout and str(tmp_path / "cache") in outs[0].stdout
    assert any((tmp_path / "cache").iterdir())
