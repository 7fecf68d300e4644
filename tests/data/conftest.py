"""Fixtures for the data tests."""

import pytest

from _data_helpers import small_rig, synthetic_frames, world_tool_poses


@pytest.fixture
def make_episode(tmp_path):
    """Factory writing a synthetic episode; returns (path, frames1, frames2, rig, poses)."""
    from dreamitate_jax.data import episode as ep

    def _make(name="ep0", n=20, width=64, height=36, fps=12.0, task="push_shape", seed=0,
              n_tools=1, success=True, root=None, with_poses=True, extra=None):
        root = tmp_path if root is None else root
        rig = small_rig(width, height)
        f1 = synthetic_frames(n, height, width, view=1, seed=seed)
        f2 = synthetic_frames(n, height, width, view=2, seed=seed + 1000)
        poses = None
        if with_poses:
            names = [f"tool{j}" for j in range(n_tools)]
            poses = ep.make_tool_poses(names, world_tool_poses(n, n_tools, seed), rig)
        path = ep.write_episode(
            root / name, f1, f2, rig, fps=fps, task=task, objects=["A", "B"], seed=seed,
            success=success, tool_poses=poses, extra={"split": "train", **(extra or {})},
        )
        return path, f1, f2, rig, poses

    return _make
