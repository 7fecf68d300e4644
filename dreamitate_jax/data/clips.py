"""The paper's clip pipeline: frame selection, crop/resize and the 25-frame stereo packing.

What the paper says (Appendix A) and what the released code does
----------------------------------------------------------------
SVD generates 25 frames. Dreamitate packs a stereo pair of videos into them: "the first 13
frames correspond to the stereo view 1, and the last 12 frames correspond to the stereo view
2"; "the first frame of the video model output is always the same as the input and discarded
at test time". Appendix C: the first frame of every demonstration is an image of the scene
(before the tool moves). The released data loader (``video_model/sgm/data/video.py`` of
cvlab-columbia/dreamitate, read as reference) makes this exact:

* each view's video is sub-sampled from frame 0 with ``stride = round(rec_fps / task_fps)``,
  keeping 13 frames: source frames ``0, s, 2s, ..., 12s``;
* the target is ``[cam1[0], cam1[s], ..., cam1[12s], cam2[s], ..., cam2[12s]]``
  (1 + 12 + 12 = 25): camera 1's frame 0 is the scene image, followed by 12 camera-1 frames
  and the *time-aligned* 12 camera-2 frames (camera 2's frame 0 is not in the target);
* the conditioning frames are camera 1's frame 0 repeated 13 times, then camera 2's frame 0
  repeated 12 times (each output frame is conditioned on the first frame of its own view);
* every frame is centre-cropped to the 768:448 aspect and resized with ``cv2.INTER_AREA``;
* a video shorter than ``12 s + 1`` frames is padded by repeating its last kept frame;
* ``fps_id`` = the task fps (sgm convention; diffusers' pipeline passes ``fps - 1``) and
  ``motion_bucket_id`` = 200.

So the packed frame ``j`` shows source frame ``idx[j]`` of view ``view[j]`` with
``idx = [0, s, ..., 12s, s, ..., 12s]`` and ``view = [1]*13 + [2]*12``, at time
``t = idx / rec_fps``. For a 30 fps recording: rotation / push-shape (6 fps) use frames 0..60
in steps of 5 (2.0 s, the table's clip duration); scooping / sweeping (5 fps) use frames
0..72 in steps of 6 (2.4 s of the table's 3.0 s demonstration length -- with 12 frames per
view at 5 fps the packed clip covers 2.4 s; the remaining 0.6 s of each 3.0 s demonstration is
not seen by the model, exactly as in the released code).

Where ``rec_fps / task_fps`` is not an integer we take the frame nearest to each ideal
timestamp, ``idx_k = floor(k rec_fps / task_fps + 1/2)`` (equal to ``k * stride`` whenever the
ratio is an integer), so the packed clip really runs at the task fps that ``fps_id`` claims.

Crop and resize follow :func:`dreamitate_jax.camera.center_crop_box` (1280x720 ->
``(x0, y0, w, h) = (23, 0, 1234, 720)`` for 768:448, as the released code's
``int(720 * 768 / 448)``) and the intrinsics follow with
:meth:`dreamitate_jax.camera.Intrinsics.crop_resize`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np

from ..camera import Intrinsics, StereoRig, crop_resize_image, undistort_image

N_FRAMES = 25  # SVD's video length
N_VIEW_FRAMES = 12  # frames per view after the shared first frame
PAPER_RESOLUTION = (768, 448)  # (width, height)

__all__ = [
    "N_FRAMES", "N_VIEW_FRAMES", "PAPER_RESOLUTION", "ClipSpec", "TASK_PRESETS", "task_spec",
    "Clip", "subsample_indices", "packing_layout", "crop_resize_frames", "pack_clip",
    "clip_from_episode", "clip_starts", "clip_intrinsics", "expand_cond",
]


@dataclass(frozen=True)
class ClipSpec:
    """One row of the paper's Appendix A table (the clip part of it).

    clip_duration_s: the demonstration length in seconds (the table's "Clip Duration").
    fps: the sub-sampling frame rate, also the model's fps conditioning.
    motion_bucket_id: the model's motion-score conditioning ("MotScr").
    """

    clip_duration_s: float
    fps: float
    motion_bucket_id: int = 200

    @property
    def covered_s(self) -> float:
        """Seconds of video the 12 packed frames per view span (12 / fps)."""
        return N_VIEW_FRAMES / self.fps


# Appendix A, Table "Hyperparameters for Video Model Training".
TASK_PRESETS: dict[str, ClipSpec] = {
    "rotation": ClipSpec(clip_duration_s=2.0, fps=6, motion_bucket_id=200),
    "scooping": ClipSpec(clip_duration_s=3.0, fps=5, motion_bucket_id=200),
    "sweeping": ClipSpec(clip_duration_s=3.0, fps=5, motion_bucket_id=200),
    "push_shape": ClipSpec(clip_duration_s=2.0, fps=6, motion_bucket_id=200),
}


def task_spec(task: str) -> ClipSpec:
    """The preset of a task (``push-shape`` and ``push_shape`` both accepted)."""
    key = task.replace("-", "_").lower()
    if key not in TASK_PRESETS:
        raise ValueError(f"task: unknown task {task!r}; known: {sorted(TASK_PRESETS)}")
    return TASK_PRESETS[key]


class Clip(NamedTuple):
    """One packed stereo training clip at ``H x W``.

    frames:          (25, H, W, 3) uint8  [cam1 frame 0, 12 cam1 frames, 12 cam2 frames]
    cond_images:     (2, H, W, 3) uint8   first frame of camera 1 and of camera 2
    view:            (25,) int32          0 = camera 1 (frames 0..12), 1 = camera 2 (13..24);
                                          frame j's conditioning image is cond_images[view[j]]
    source_index:    (25,) int32          frame index in that view's source video
    time_s:          (25,) float32        source_index / recording fps
    valid:           (25,) bool           False where a short video was padded with its last frame
    fps_id:          int                  task fps (sgm convention)
    motion_bucket_id:int
    K:               (2, 3, 3) float32    intrinsics of camera 1 / camera 2 after crop/resize
    T_world_cam:     (2, 4, 4) float32    camera-to-world poses from the rig
    tool_T_cam1:     (25, K, 4, 4) float32 or None  ground-truth tool poses (camera-1 frame)
                                          at each packed frame's time
    """

    frames: np.ndarray
    cond_images: np.ndarray
    view: np.ndarray
    source_index: np.ndarray
    time_s: np.ndarray
    valid: np.ndarray
    fps_id: int
    motion_bucket_id: int
    K: np.ndarray
    T_world_cam: np.ndarray
    tool_T_cam1: np.ndarray | None = None


def subsample_indices(
    n_source: int, rec_fps: float, task_fps: float, n_view_frames: int = N_VIEW_FRAMES,
    start: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Source frames of one view: ``(n_view_frames + 1,)`` indices from frame ``start`` (0: the
    paper's clip; a multi-step recording's later step starts later) at ``task_fps`` and a
    validity mask (False where the video ended and the last frame is repeated).

    ``idx_k = start + floor(k * rec_fps / task_fps + 0.5)``, k = 0..n_view_frames.
    """
    if n_source < 2:
        raise ValueError(f"n_source: a clip needs at least 2 source frames, got {n_source}")
    start = int(start)
    if not 0 <= start <= n_source - 2:
        raise ValueError(f"start: a clip must start in frames 0..{n_source - 2}, got {start}")
    if not (np.isfinite(rec_fps) and rec_fps > 0 and np.isfinite(task_fps) and task_fps > 0):
        raise ValueError(f"fps: rec_fps ({rec_fps}) and task_fps ({task_fps}) must be positive")
    if task_fps > rec_fps * (1 + 1e-9):
        raise ValueError(
            f"fps: the task fps {task_fps} exceeds the recording fps {rec_fps}; cannot sub-sample"
        )
    k = np.arange(n_view_frames + 1, dtype=np.float64)
    ideal = start + np.floor(k * (float(rec_fps) / float(task_fps)) + 0.5).astype(np.int64)
    valid = ideal <= n_source - 1
    return np.minimum(ideal, n_source - 1), valid


def packing_layout(view_indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """From one view's ``(13,)`` source indices, the 25 packed frames' ``(view, source_index)``:
    view 0 for frames 0..12 (``view_indices[0..12]``), view 1 for 13..24 (``view_indices[1..12]``)."""
    view_indices = np.asarray(view_indices)
    n = view_indices.shape[0] - 1
    view = np.concatenate([np.zeros(n + 1, np.int32), np.ones(n, np.int32)])
    src = np.concatenate([view_indices, view_indices[1:]]).astype(np.int32)
    return view, src


def crop_resize_frames(
    frames: np.ndarray, width: int, height: int, crop: Sequence[int] | None = None
) -> np.ndarray:
    """``(N, H0, W0, 3)`` -> ``(N, height, width, 3)``: centre crop to ``width:height`` (or the
    given ``crop = (x0, y0, w, h)``) then ``cv2.INTER_AREA`` resize, frame by frame."""
    frames = np.asarray(frames)
    if frames.ndim != 4:
        raise ValueError(f"frames: expected (N, H, W, C), got shape {frames.shape}")
    if width <= 0 or height <= 0:
        raise ValueError(f"size: width and height must be positive, got {width}x{height}")
    out = np.empty((frames.shape[0], height, width, frames.shape[3]), frames.dtype)
    for i, f in enumerate(frames):
        out[i] = crop_resize_image(f, width, height, crop)
    return out


def pack_clip(
    view1: np.ndarray,
    view2: np.ndarray,
    view_indices: np.ndarray,
    valid: np.ndarray,
    rig: StereoRig,
    spec: ClipSpec,
    width: int,
    height: int,
    rec_fps: float,
    tool_T_cam1: np.ndarray | None = None,
) -> Clip:
    """Pack the 13 selected frames of each view into a :class:`Clip`.

    Args:
      view1, view2: ``(13, H0, W0, 3)`` uint8, the source frames ``view_indices`` of camera
        1 / camera 2 at the recording resolution (``H0 x W0`` = the rig's image size).
      view_indices, valid: from :func:`subsample_indices`.
      rig: the recording's rig (its intrinsics are at ``W0 x H0``).
      spec: the task's clip spec; width, height: the model resolution.
      rec_fps: the recording fps (for ``time_s``).
      tool_T_cam1: optional ``(T_source, K, 4, 4)`` ground-truth poses of the whole recording.
    """
    view1, view2 = np.asarray(view1), np.asarray(view2)
    n = N_VIEW_FRAMES + 1
    if view1.shape != view2.shape or view1.ndim != 4 or view1.shape[0] != n:
        raise ValueError(
            f"frames: expected two ({n}, H, W, 3) arrays, got {view1.shape} and {view2.shape}"
        )
    h0, w0 = view1.shape[1:3]
    for v, intr in ((1, rig.cam1), (2, rig.cam2)):
        if (intr.width, intr.height) != (w0, h0):
            raise ValueError(f"rig: cam{v} is {intr.width}x{intr.height}, frames are {w0}x{h0}")
    v1 = crop_resize_frames(view1, width, height)
    v2 = crop_resize_frames(view2, width, height)
    frames = np.concatenate([v1, v2[1:]], axis=0)
    cond = np.stack([v1[0], v2[0]])
    view, src = packing_layout(view_indices)
    valid = np.asarray(valid, bool)
    valid25 = np.concatenate([valid, valid[1:]])
    K = np.stack(
        [np.asarray(rig.cam1.crop_resize(width, height).K_np(), np.float32),
         np.asarray(rig.cam2.crop_resize(width, height).K_np(), np.float32)]
    )
    T = np.stack([np.asarray(rig.T_world_cam1, np.float32), np.asarray(rig.T_world_cam2, np.float32)])
    poses = None
    if tool_T_cam1 is not None:
        poses = np.asarray(tool_T_cam1, np.float32)[src]
    return Clip(
        frames=frames, cond_images=cond, view=view, source_index=src,
        time_s=(src / float(rec_fps)).astype(np.float32), valid=valid25,
        fps_id=int(round(spec.fps)), motion_bucket_id=int(spec.motion_bucket_id), K=K,
        T_world_cam=T, tool_T_cam1=poses,
    )


def _has_distortion(dist) -> bool:
    return bool(np.any(np.abs(np.asarray(dist, np.float64)) > 0))


def clip_starts(info) -> list[float]:
    """Start times (s) of the clips an episode holds: ``meta.extra.clip_starts_s`` (a multi-step
    push-shape recording: one clip per step, each starting with the tool out of view), else
    ``[0.0]`` (the paper's one clip from frame 0)."""
    extra = getattr(getattr(info, "meta", None), "extra", None) or {}
    starts = extra.get("clip_starts_s", [0.0])
    try:
        out = [float(v) for v in starts]
    except (TypeError, ValueError):
        raise ValueError(f"{info.path}: meta.json extra.clip_starts_s must be a list of seconds, got {starts!r}")
    dur = (info.n_frames - 1) / info.fps
    if not out or any(not (0.0 <= v < dur) for v in out):
        raise ValueError(f"{info.path}: meta.json extra.clip_starts_s {out} must lie in [0, {dur:.3f}) s")
    return out


def clip_from_episode(info, spec: ClipSpec | None, width: int, height: int, undistort: bool = True,
                      start_s: float = 0.0) -> Clip:
    """Decode the frames a clip needs from an episode (an :class:`episode.EpisodeInfo` or a
    folder path) and pack them. ``spec=None`` takes the preset of the episode's task.
    With ``undistort`` (default), a rig with non-zero distortion has its frames undistorted
    (OpenCV model, same camera matrix) before the crop.  ``start_s``: the clip's first frame
    (one of :func:`clip_starts`; 0 is the paper's clip)."""
    from . import episode as ep

    if not isinstance(info, ep.EpisodeInfo):
        info = ep.open_episode(info)
    if spec is None:
        if info.meta is None:
            raise ValueError(f"{info.path}: no meta.json, so the task's clip spec must be given")
        spec = task_spec(info.meta.task)
    start = int(round(float(start_s) * info.fps))
    idx, valid = subsample_indices(info.n_frames, info.fps, spec.fps, start=start)
    f1, f2 = ep.read_episode_frames(info, idx)
    rig = info.rig
    if undistort:
        if _has_distortion(rig.dist1):
            f1 = np.stack([undistort_image(f, rig.cam1, rig.dist1) for f in f1])
        if _has_distortion(rig.dist2):
            f2 = np.stack([undistort_image(f, rig.cam2, rig.dist2) for f in f2])
    poses = info.tool_poses.T_cam1_tool if info.tool_poses is not None else None
    return pack_clip(f1, f2, idx, valid, rig, spec, width, height, info.fps, poses)


def clip_intrinsics(clip: Clip, view: int) -> Intrinsics:
    """The :class:`Intrinsics` of camera ``view`` (1 or 2) at the clip's resolution."""
    if view not in (1, 2):
        raise ValueError(f"view: expected 1 or 2, got {view}")
    K = np.asarray(clip.K[view - 1], np.float64)
    h, w = clip.frames.shape[-3:-1]
    return Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(w), int(h))


def expand_cond(cond_images: np.ndarray, view: np.ndarray) -> np.ndarray:
    """Per-frame conditioning frames: ``(..., 2, H, W, 3)`` and ``(..., 25)`` ->
    ``(..., 25, H, W, 3)`` (camera 1's first frame for frames 0..12, camera 2's for 13..24).
    Works on numpy and jax arrays alike."""
    xp = np
    try:  # keep jax arrays on device
        import jax.numpy as jnp

        if not isinstance(cond_images, np.ndarray):
            xp = jnp
    except ImportError:  # pragma: no cover
        pass
    idx = xp.asarray(view)[..., None, None, None]
    return xp.take_along_axis(xp.asarray(cond_images), idx.astype(xp.int32), axis=-4)
