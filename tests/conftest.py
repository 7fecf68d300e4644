import os

# MuJoCo's CPU renderer; keep JAX on the CPU and quiet.
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# compiled programs persist in the (ignored) .pytest_cache: a worker or a rerun that compiles what
# another already did loads it (the tracker takes ~1 min to compile on 2 cores); the CLI under test
# uses the same folder rather than the user's ~/.cache
os.environ.setdefault("DREAMITATE_JAX_CACHE", os.path.join(os.path.dirname(os.path.dirname(__file__)), ".pytest_cache", "xla"))

# XLA's CPU backend spends about half of a cold run of this suite compiling (2 cores): tests
# compile with most optimisations off (2-3x faster compiles), except those marked ``xla_opt``,
# whose compiled programs do the work (the tracker: at -O0 its clips take 3-6x longer); see
# pytest_runtest_setup. DREAMITATE_TEST_XLA_OPT=1 compiles every test at full optimisation.
FULL_OPT = os.environ.get("DREAMITATE_TEST_XLA_OPT", "0") not in ("0", "", "no", "false")

import jax  # noqa: E402
import pytest  # noqa: E402

from dreamitate_jax.jaxcache import enable_compilation_cache  # noqa: E402

enable_compilation_cache()


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    """Before the test's fixtures (a module fixture is set up with its first test): the test's
    optimisation level. The flag is read at each compilation (and is part of the persistent
    cache's key); a program compiled earlier in the process is reused whatever it was compiled
    with."""
    fast = not FULL_OPT and item.get_closest_marker("xla_opt") is None
    jax.config.update("jax_disable_most_optimizations", fast)
    os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1" if fast else "0"  # for the test's subprocesses

try:  # the PyTorch references run far faster single-threaded on this 2-core machine
    import torch

    torch.set_num_threads(1)
except ImportError:
    pass


# The suite is CPU-bound on the 2-core machine (`make test`: -n 2 --dist loadfile
# --no-loadscope-reorder: each module runs whole on one worker, handed out in collection order;
# xdist's own reorder sorts by the number of tests, which put a one-test 80-s module last). The
# longest modules go first, so that the last ones to start are short and the two workers end
# together (longest-first scheduling). Cold durations measured on 2026-12-20 (session 29),
# longest first; a module not listed keeps its place after these, and a stale list only costs
# balance, never a test.
LONGEST_FIRST = [
    "tests/video/test_checkpoint.py", "tests/policy/test_dreamitate.py", "tests/video/test_train_vae.py",
    "tests/tracking/test_track.py", "tests/policy/test_diffusion_policy.py", "tests/policy/test_dp_train.py",
    "tests/policy/test_dreamitate_random_model.py", "tests/video/test_sharding.py", "tests/sim/test_execute.py",
    "tests/sim/test_ik.py", "tests/test_geometry.py", "tests/video/test_unet.py", "tests/video/test_pipeline.py",
    "tests/video/test_train_small_push.py", "tests/tracking/test_raster.py", "tests/test_collect.py",
]


def pytest_collection_modifyitems(session, config, items):
    rank = {m: i for i, m in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda it: rank.get(it.nodeid.split("::")[0], len(rank)))  # stable: the rest keep their order
