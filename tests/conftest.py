import os

# MuJoCo's CPU renderer; keep JAX on the CPU and quiet.
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

try:  # the PyTorch references run far faster single-threaded on this 2-core machine
    import torch

    torch.set_num_threads(1)
except ImportError:
    pass
