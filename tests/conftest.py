import os

import pytest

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


# `make test` distributes whole groups to its two xdist workers (`--dist loadgroup`); a group is a
# test file, except that files compiling the same large program share one, so they run on one
# worker one after the other and the later ones reuse the program (in memory, or from the
# compilation cache) instead of compiling it at the same time on the other worker
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED_GROUPS = {
    # the policy's 192x112 pusher tracker (~40 s to compile on 2 cores)
    "tests/policy/test_dreamitate.py": "pusher_tracker_192x112",
    "tests/policy/test_tracking_heading.py": "pusher_tracker_192x112",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        rel = os.path.relpath(str(item.path), _ROOT).replace(os.sep, "/")
        item.add_marker(pytest.mark.xdist_group(SHARED_GROUPS.get(rel, rel)))
