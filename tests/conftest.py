import os

# MuJoCo's CPU renderer; keep JAX on the CPU and quiet.
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# compiled programs persist in the (ignored) .pytest_cache: a worker or a rerun that compiles what
# another already did loads it (the tracker takes ~1 min to compile on 2 cores); the CLI under test
# uses the same folder rather than the user's ~/.cache
os.environ.setdefault("DREAMITATE_JAX_CACHE", os.path.join(os.path.dirname(os.path.dirname(__file__)), ".pytest_cache", "xla"))

from dreamitate_jax.jaxcache import enable_compilation_cache  # noqa: E402

enable_compilation_cache()

try:  # the PyTorch references run far faster single-threaded on this 2-core machine
    import torch

    torch.set_num_threads(1)
except ImportError:
    pass
