"""Helpers for the data tests: tiny synthetic stereo recordings, rigs, poses."""

import numpy as np

from dreamitate_jax.camera import StereoRig


def synthetic_frames(n: int, height: int, width: int, view: int = 1, seed: int = 0) -> np.ndarray:
    """(n, height, width, 3) uint8 RGB: smooth moving gradients and a moving disc, so that
    every frame differs from its neighbours and mp4v codes it well."""
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, 3)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    out = np.empty((n, height, width, 3), np.uint8)
    for t in range(n):
        img = np.empty((height, width, 3), np.float32)
        img[..., 0] = 110 + 70 * np.sin(2 * np.pi * xx / width + 0.35 * t + phase[0])
        img[..., 1] = 100 + 60 * np.cos(2 * np.pi * yy / height + 0.2 * t * view + phase[1])
        img[..., 2] = 90 + 50 * np.sin(2 * np.pi * (xx + yy) / (width + height) + phase[2])
        cx = width * (0.2 + 0.6 * t / max(n - 1, 1))
        cy = height * (0.5 + 0.25 * np.sin(0.5 * t + view))
        disc = (xx - cx) ** 2 + (yy - cy) ** 2 < (0.12 * height) ** 2
        img[disc] = (230, 200, 60) if view == 1 else (60, 200, 230)
        out[t] = np.clip(img, 0, 255).astype(np.uint8)
    return out


def small_rig(width: int, height: int) -> StereoRig:
    """The paper's rig with both cameras rescaled to width x height."""
    rig = StereoRig.paper_default()
    return rig.replace(cam1=rig.cam1.resize(width, height), cam2=rig.cam2.resize(width, height))


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0**2 / max(mse, 1e-12)))


def world_tool_poses(n: int, k: int = 1, seed: int = 0) -> np.ndarray:
    """(n, k, 4, 4) smooth valid tool poses (rotation about a drifting axis, moving origin)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    out = np.zeros((n, k, 4, 4))
    for j in range(k):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        for t in range(n):
            out[t, j, :3, :3] = Rotation.from_rotvec(axis * 0.05 * t + rng.normal(size=3) * 0.01).as_matrix()
            out[t, j, :3, 3] = [0.1 * j + 0.003 * t, -0.05 + 0.002 * t, 0.05 + 0.001 * t]
            out[t, j, 3, 3] = 1.0
    return out
