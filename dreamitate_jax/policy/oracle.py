"""Oracle dreams: the human-like demonstrator's own video of a scene, packed as the video model
packs its output -- the upper bound of the pipeline behind the generator.

Feeding these clips to :class:`dreamitate_jax.policy.dreamitate.DreamitatePolicy` (as its
``generate_fn``) measures everything the policy does after generation -- tracking, fusion, the
camera-to-world transform, the checks, IK and execution -- on the video a perfect generator
would dream (the demonstrator's push of that very scene). It is an ablation, not the policy:
results from it are reported as "oracle dreams", never as the model's.
"""
from __future__ import annotations

import numpy as np

from ..camera import StereoRig

__all__ = ["demonstration_clip", "oracle_generate_fn"]


def demonstration_clip(scene_seed: int, width: int, height: int, split: str = "test", task: str = "push_shape",
                       hand: bool = False, scene=None):
    """The demonstrator on the scene of ``scene_seed`` / ``split``, rendered by MuJoCo at the
    task's clip rate (6 fps push-shape / rotation, 5 fps scooping / sweeping) at ``width x
    height`` and packed (frame 0 = camera-1 empty scene, 12 camera-1 frames, 12 camera-2 frames;
    a 12-frame recording -- 2 s at 6 fps -- repeats its last frame, as the clip pipeline pads it).
    Returns ``(video (25, H, W, 3) uint8, T_world_tool (12, 4, 4) -- (12, K, 4, 4) for K tools --,
    DemoResult)``. ``scene``: demonstrate on this scene (built with the ``width x height`` rig)
    instead of the one of ``scene_seed`` (:func:`dreamitate_jax.sim.demonstrator.run_demonstration`)."""
    from ..data.clips import N_VIEW_FRAMES, task_spec
    from ..sim import demonstrator as dm
    from ..sim import render

    rig = StereoRig.paper_default().crop_resize(width, height) if scene is None else scene.rig
    state, v1, v2 = {}, [], []

    def hook(m):
        state["r"] = render.Renderer(m, width, height)

    def on_frame(m, d, i):
        v1.append(state["r"].render(d, "cam1", depth=False, seg=False)["rgb"])
        v2.append(state["r"].render(d, "cam2", depth=False, seg=False)["rgb"])

    fps = float(task_spec(task).fps)
    try:
        res = dm.run_demonstration(task, scene_seed, split, rig=rig, cfg=dm.DemoConfig(fps=fps, hand=hand),
                                   on_frame=on_frame, model_hook=hook, scene=scene)
    finally:
        if "r" in state:
            state["r"].close()
    n = N_VIEW_FRAMES
    if res.n_frames < n:
        raise ValueError(f"demonstration_clip: expected at least {n} frames at {fps:g} fps, got {res.n_frames}")
    pad = lambda v: (v[1:] + v[-1:])[:n]
    video = np.stack([v1[0]] + pad(v1) + pad(v2))
    T = np.concatenate([res.T_world_tool[1:], res.T_world_tool[-1:]], 0)[:n]
    return video, T, res


def oracle_generate_fn(video: np.ndarray):
    """A ``generate_fn`` (images1, images2, keys) -> (B, 25, H, W, 3) that returns ``video`` for
    every clip of the batch (one scene's oracle dream)."""
    video = np.asarray(video)

    def generate_fn(images1, images2, keys):
        if tuple(np.shape(images1)[1:3]) != video.shape[1:3]:
            raise ValueError(f"oracle: observation {np.shape(images1)[1:3]} vs dream {video.shape[1:3]} size")
        return np.repeat(video[None], len(images1), 0)

    return generate_fn
