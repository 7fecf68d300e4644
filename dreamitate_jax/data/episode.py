"""The episode folder: one stereo demonstration on disk, written atomically, read validated.

Layout (``FORMAT_VERSION = 1``)::

    <episode>/
      cam1.mp4         camera 1 ("top" in the released code), (T, H, W, 3) RGB, mp4v
      cam2.mp4         camera 2 ("side"), same T, H, W and fps as cam1
      rig.json         the calibrated rig, ``StereoRig.save`` format; cam1/cam2 width x height
                       equal the videos' frame size
      meta.json        see below; optional for a user's real recordings
      tool_poses.npz   ground-truth tool poses per frame; optional

``meta.json``::

    {"format": "dreamitate-episode", "format_version": 1,
     "task": "push_shape",            # str, a TASK_PRESETS key for the four paper tasks
     "objects": ["A"],                # list of str: the scene's object ids
     "seed": 12,                      # int: the scene / demonstrator seed
     "fps": 30.0,                     # float: recording frame rate (equals the videos' fps)
     "success": true,                 # bool: the task metric of the demonstration
     "duration": 3.0,                 # float seconds = n_frames / fps
     "n_frames": 90,                  # int: frames per video
     "extra": {...}}                  # optional free-form JSON object (split, metrics, ...)

``tool_poses.npz`` (``np.load(..., allow_pickle=False)`` reads it)::

    names        (K,) str               the tools (rotation has two: one per arm)
    T_world_tool (T, K, 4, 4) float64   tool frame -> world, per video frame
    T_cam1_tool  (T, K, 4, 4) float64   tool frame -> camera 1 = inv(T_world_cam1) @ T_world_tool

A user's real recording is the same folder with only ``cam1.mp4``, ``cam2.mp4`` and
``rig.json``; its fps then comes from the video header.

Atomicity: :func:`write_episode` and :class:`EpisodeWriter` write every file into a sibling folder
``<episode>.tmp-XXXX`` and renames it onto ``<episode>`` only once everything is written and
fsync'ed, so an interrupted write leaves at most a ``*.tmp-*`` folder, which
:func:`list_episodes` skips (and reports) and :func:`remove_stale_tmp` deletes.
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np

from ..camera import StereoRig, as_created
from . import video_io
from .video_io import VideoInfo

FORMAT = "dreamitate-episode"
FORMAT_VERSION = 1
CAM1_FILE = "cam1.mp4"
CAM2_FILE = "cam2.mp4"
RIG_FILE = "rig.json"
META_FILE = "meta.json"
POSES_FILE = "tool_poses.npz"
TMP_MARK = ".tmp-"
REQUIRED_FILES = (CAM1_FILE, CAM2_FILE, RIG_FILE)

# Relative tolerance between meta/video header frame rates (mp4 stores a rational timebase).
_FPS_RTOL = 1e-3
_POSE_TOL = 1e-6

__all__ = [
    "FORMAT_VERSION", "CAM1_FILE", "CAM2_FILE", "RIG_FILE", "META_FILE", "POSES_FILE",
    "EpisodeMeta", "ToolPoses", "EpisodeInfo", "Episode", "make_tool_poses", "EpisodeWriter",
    "write_episode",
    "open_episode", "read_episode", "read_episode_frames", "list_episodes", "EpisodeListing",
    "remove_stale_tmp", "resize_episode",
]


# ---------------------------------------------------------------- records


@dataclass(frozen=True)
class EpisodeMeta:
    """Contents of ``meta.json``."""

    task: str
    objects: tuple[str, ...]
    seed: int
    fps: float
    success: bool
    duration: float
    n_frames: int
    format_version: int = FORMAT_VERSION
    extra: Mapping[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "format": FORMAT, "format_version": int(self.format_version), "task": self.task,
            "objects": list(self.objects), "seed": int(self.seed), "fps": float(self.fps),
            "success": bool(self.success), "duration": float(self.duration),
            "n_frames": int(self.n_frames), "extra": dict(self.extra),
        }

    @classmethod
    def from_dict(cls, d: Any, source: str) -> "EpisodeMeta":
        """Validate a parsed ``meta.json``; errors name ``source`` and the field."""
        if not isinstance(d, dict):
            raise ValueError(f"{source}: expected a JSON object, got {type(d).__name__}")
        if d.get("format", FORMAT) != FORMAT:
            raise ValueError(f"{source}: format: expected {FORMAT!r}, got {d.get('format')!r}")

        def get(key: str):
            if key not in d:
                raise ValueError(f"{source}: {key}: missing")
            return d[key]

        def integer(key: str) -> int:
            v = get(key)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ValueError(f"{source}: {key}: expected an integer, got {v!r}")
            return v

        def number(key: str) -> float:
            v = get(key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{source}: {key}: expected a finite number, got {v!r}")
            return float(v)

        version = integer("format_version")
        if version != FORMAT_VERSION:
            raise ValueError(
                f"{source}: format_version: unsupported version {version} (expected {FORMAT_VERSION})"
            )
        task = get("task")
        if not isinstance(task, str) or not task:
            raise ValueError(f"{source}: task: expected a non-empty string, got {task!r}")
        objects = get("objects")
        if not isinstance(objects, list) or not all(isinstance(o, str) for o in objects):
            raise ValueError(f"{source}: objects: expected a list of strings, got {objects!r}")
        seed = integer("seed")
        fps = number("fps")
        if fps <= 0:
            raise ValueError(f"{source}: fps: must be positive, got {fps}")
        success = get("success")
        if not isinstance(success, bool):
            raise ValueError(f"{source}: success: expected true or false, got {success!r}")
        duration = number("duration")
        n_frames = integer("n_frames")
        if n_frames <= 0:
            raise ValueError(f"{source}: n_frames: must be positive, got {n_frames}")
        if abs(duration - n_frames / fps) > 1e-6 * max(1.0, duration):
            raise ValueError(
                f"{source}: duration: {duration} s does not equal n_frames / fps = "
                f"{n_frames} / {fps} = {n_frames / fps} s"
            )
        extra = d.get("extra", {})
        if not isinstance(extra, dict):
            raise ValueError(f"{source}: extra: expected a JSON object, got {extra!r}")
        return cls(task, tuple(objects), seed, fps, success, duration, n_frames, version, extra)


class ToolPoses(NamedTuple):
    """Ground-truth tool poses per video frame. ``T`` frames, ``K`` tools."""

    names: tuple[str, ...]
    T_world_tool: np.ndarray  # (T, K, 4, 4) float64
    T_cam1_tool: np.ndarray  # (T, K, 4, 4) float64


class EpisodeInfo(NamedTuple):
    """A header-validated episode: everything but the decoded frames."""

    path: Path
    rig: StereoRig
    video1: VideoInfo
    video2: VideoInfo
    meta: EpisodeMeta | None  # None for a user's real recording
    tool_poses: ToolPoses | None

    @property
    def fps(self) -> float:
        """Recording frame rate (meta if present, else the cam1 header)."""
        return self.meta.fps if self.meta is not None else self.video1.fps

    @property
    def n_frames(self) -> int:
        return self.video1.n_frames

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of both videos."""
        return (self.video1.width, self.video1.height)


class Episode(NamedTuple):
    """A fully read episode."""

    info: EpisodeInfo
    frames1: np.ndarray  # (T, H, W, 3) uint8 RGB, camera 1
    frames2: np.ndarray  # (T, H, W, 3) uint8 RGB, camera 2

    @property
    def path(self) -> Path:
        return self.info.path

    @property
    def rig(self) -> StereoRig:
        return self.info.rig

    @property
    def meta(self) -> EpisodeMeta | None:
        return self.info.meta

    @property
    def tool_poses(self) -> ToolPoses | None:
        return self.info.tool_poses


# ---------------------------------------------------------------- poses


def _rig_pose(rig: StereoRig, view: int) -> np.ndarray:
    return np.asarray(rig.T_world_cam(view), dtype=np.float64)


def make_tool_poses(names: Sequence[str], T_world_tool: np.ndarray, rig: StereoRig) -> ToolPoses:
    """Build :class:`ToolPoses` from world poses ``(T, K, 4, 4)`` (or ``(T, 4, 4)`` for one
    tool); the camera-1 poses are computed from the rig in float64."""
    T_world_tool = np.asarray(T_world_tool, dtype=np.float64)
    if T_world_tool.ndim == 3:
        T_world_tool = T_world_tool[:, None]
    names = tuple(str(n) for n in names)
    T_cam1_world = np.linalg.inv(_rig_pose(rig, 1))
    T_cam1_tool = np.einsum("ij,tkjl->tkil", T_cam1_world, T_world_tool)
    poses = ToolPoses(names, T_world_tool, T_cam1_tool)
    _check_tool_poses(poses, rig, None, "make_tool_poses")
    return poses


def _check_poses_array(T: np.ndarray, where: str) -> None:
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{where}: contains non-finite numbers")
    bottom = T[..., 3, :]
    if np.abs(bottom - np.array([0.0, 0.0, 0.0, 1.0])).max(initial=0.0) > 1e-9:
        raise ValueError(f"{where}: last row of every pose must be [0, 0, 0, 1]")
    R = T[..., :3, :3]
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(initial=0.0)
    if err > 1e-5:
        raise ValueError(f"{where}: rotations are not orthonormal (max |R^T R - I| = {err:.3g})")
    if R.size and np.linalg.det(R).min() < 0:
        raise ValueError(f"{where}: a rotation has negative determinant (a reflection)")


def _check_tool_poses(poses: ToolPoses, rig: StereoRig, n_frames: int | None, source: str) -> None:
    names = poses.names
    if len(names) == 0 or len(set(names)) != len(names) or not all(n for n in names):
        raise ValueError(f"{source}: names: expected distinct non-empty tool names, got {list(names)}")
    k = len(names)
    for key in ("T_world_tool", "T_cam1_tool"):
        arr = getattr(poses, key)
        if arr.ndim != 4 or arr.shape[1:] != (k, 4, 4):
            raise ValueError(f"{source}: {key}: expected shape (T, {k}, 4, 4), got {arr.shape}")
        if n_frames is not None and arr.shape[0] != n_frames:
            raise ValueError(
                f"{source}: {key}: has {arr.shape[0]} frames, the videos have {n_frames}"
            )
        _check_poses_array(arr, f"{source}: {key}")
    expected = np.einsum("ij,tkjl->tkil", np.linalg.inv(_rig_pose(rig, 1)), poses.T_world_tool)
    err = np.abs(expected - poses.T_cam1_tool).max(initial=0.0)
    if err > _POSE_TOL * max(1.0, np.abs(poses.T_world_tool).max(initial=0.0)):
        raise ValueError(
            f"{source}: T_cam1_tool: disagrees with inv(rig T_world_cam1) @ T_world_tool "
            f"(max abs difference {err:.3g})"
        )


def _load_tool_poses(path: Path, rig: StereoRig, n_frames: int) -> ToolPoses:
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile.BadZipFile, OSError, ValueError (pickled object arrays)
        raise ValueError(f"{path}: cannot read tool poses ({type(e).__name__}: {e})") from None
    for key in ("names", "T_world_tool", "T_cam1_tool"):
        if key not in data:
            raise ValueError(f"{path}: {key}: missing")
    names = data["names"]
    if names.ndim != 1 or names.dtype.kind != "U":
        raise ValueError(f"{path}: names: expected a 1-D array of strings, got {names.dtype} {names.shape}")
    poses = ToolPoses(
        tuple(str(n) for n in names),
        np.asarray(data["T_world_tool"], dtype=np.float64),
        np.asarray(data["T_cam1_tool"], dtype=np.float64),
    )
    _check_tool_poses(poses, rig, n_frames, str(path))
    return poses


# ---------------------------------------------------------------- writing


def _write_bytes_synced(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


class EpisodeWriter:
    """Stream an episode to disk frame pair by frame pair; nothing appears at ``path`` until
    :meth:`commit`.

    ::

        with EpisodeWriter(out / "ep_000012", rig, fps=30.0) as w:
            for f1, f2 in frames:          # (H, W, 3) uint8 RGB each
                w.add(f1, f2)
            w.commit(task="push_shape", objects=["A"], seed=12, success=True, tool_poses=poses)

    Frames go into ``<path>.tmp-XXXX/`` (mp4v, encoded on the fly, so a long recording never
    sits in memory); ``commit`` closes and checks both videos, writes rig.json, meta.json and
    tool_poses.npz, fsyncs, and renames the folder onto ``path``. Leaving the ``with`` block
    without committing (an exception, an early return) deletes the temporary folder; a killed
    process leaves only the ``*.tmp-*`` folder, which :func:`list_episodes` never lists.
    """

    def __init__(self, path: str | os.PathLike, rig: StereoRig, fps: float, overwrite: bool = False):
        self.path = Path(path)
        self.rig = rig
        self.fps = float(fps)
        self.overwrite = overwrite
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"{self.path}: fps must be a positive number, got {fps}")
        if (rig.cam1.width, rig.cam1.height) != (rig.cam2.width, rig.cam2.height):
            raise ValueError(
                f"{self.path}: rig cam1 is {rig.cam1.width}x{rig.cam1.height} but cam2 is "
                f"{rig.cam2.width}x{rig.cam2.height}; both views must have the same size"
            )
        self.width, self.height = int(rig.cam1.width), int(rig.cam1.height)
        video_io._check_size(self.width, self.height, str(self.path))
        if self.path.exists() and not overwrite:
            raise ValueError(f"{self.path}: episode already exists (pass overwrite=True to replace it)")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp: Path | None = Path(tempfile.mkdtemp(dir=self.path.parent, prefix=self.path.name + TMP_MARK))
        as_created(self.tmp, directory=True)
        self._writers: list[video_io.Mp4Writer] = []
        try:
            for name in (CAM1_FILE, CAM2_FILE):
                self._writers.append(video_io.Mp4Writer(self.tmp / name, self.width, self.height, self.fps))
        except BaseException:
            self.abort()
            raise
        self.n_frames = 0

    def add(self, frame1: np.ndarray, frame2: np.ndarray) -> None:
        """Append one synchronised pair of ``(H, W, 3)`` uint8 RGB frames."""
        if self.tmp is None:
            raise ValueError(f"{self.path}: writer is closed")
        self._writers[0].write(frame1)
        self._writers[1].write(frame2)
        self.n_frames += 1

    def add_many(self, frames1: np.ndarray, frames2: np.ndarray) -> None:
        """Append ``(N, H, W, 3)`` frames of both views."""
        frames1, frames2 = np.asarray(frames1), np.asarray(frames2)
        if frames1.shape != frames2.shape:
            raise ValueError(
                f"{self.path}: frames1 {frames1.shape} and frames2 {frames2.shape} must have the same shape"
            )
        for a, b in zip(frames1, frames2):
            self.add(a, b)

    def commit(
        self,
        *,
        task: str | None = None,
        objects: Sequence[str] = (),
        seed: int = 0,
        success: bool = False,
        tool_poses: ToolPoses | None = None,
        extra: Mapping[str, Any] | None = None,
    ) -> Path:
        """Finish the episode (see the class docstring); ``task=None`` writes no meta.json
        (a real-recording-style episode). Returns ``path``."""
        if self.tmp is None:
            raise ValueError(f"{self.path}: writer is closed")
        try:
            n = self.n_frames
            if n == 0:
                raise ValueError(f"{self.path}: no frames were added")
            if tool_poses is not None:
                _check_tool_poses(tool_poses, self.rig, n, f"{self.path}: tool_poses")
            meta = None
            if task is not None:
                meta = EpisodeMeta(
                    task=task, objects=tuple(objects), seed=int(seed), fps=self.fps,
                    success=bool(success), duration=n / self.fps, n_frames=n,
                    extra=dict(extra or {}),
                )
                meta = EpisodeMeta.from_dict(json.loads(json.dumps(meta.to_dict())), f"{self.path}: meta")
            for w in self._writers:
                w.close()
            self._writers = []
            self.rig.save(self.tmp / RIG_FILE)
            if meta is not None:
                _write_bytes_synced(self.tmp / META_FILE, json.dumps(meta.to_dict(), indent=2).encode())
            if tool_poses is not None:
                buf = io.BytesIO()
                np.savez(
                    buf,
                    names=np.asarray(tool_poses.names, dtype=np.str_),
                    T_world_tool=np.asarray(tool_poses.T_world_tool, np.float64),
                    T_cam1_tool=np.asarray(tool_poses.T_cam1_tool, np.float64),
                )
                _write_bytes_synced(self.tmp / POSES_FILE, buf.getvalue())
            video_io.fsync_dir(self.tmp)
            if self.path.exists():
                if not self.overwrite:
                    raise ValueError(f"{self.path}: episode appeared while writing (another writer?)")
                # move the old episode aside first, then swap the new one in
                old = Path(tempfile.mkdtemp(dir=self.path.parent, prefix=self.path.name + TMP_MARK + "old-"))
                os.replace(self.path, old / "episode")
                os.replace(self.tmp, self.path)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(self.tmp, self.path)
            self.tmp = None
            video_io.fsync_dir(self.path.parent)
        except BaseException:
            self.abort()
            raise
        return self.path

    def abort(self) -> None:
        """Drop everything written so far (idempotent)."""
        for w in self._writers:
            w.abort()
        self._writers = []
        if self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp = None

    def __enter__(self) -> "EpisodeWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.abort()


def write_episode(
    path: str | os.PathLike,
    frames1: np.ndarray,
    frames2: np.ndarray,
    rig: StereoRig,
    *,
    fps: float,
    task: str | None = None,
    objects: Sequence[str] = (),
    seed: int = 0,
    success: bool = False,
    tool_poses: ToolPoses | None = None,
    extra: Mapping[str, Any] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write one episode folder atomically from in-memory frames (see :class:`EpisodeWriter`
    to stream long recordings).

    Args:
      path: the episode folder to create (its parent is created if needed).
      frames1, frames2: ``(T, H, W, 3)`` uint8 RGB of camera 1 and camera 2 (same shape).
      rig: the calibration; its intrinsics' width/height must equal ``W, H``.
      fps: recording frame rate.
      task: the task name; ``None`` writes a real-recording-style episode without meta.json.
      objects, seed, success, extra: meta.json fields (``duration``/``n_frames`` are derived).
      tool_poses: optional ground truth (see :func:`make_tool_poses`), ``T`` frames.
      overwrite: replace an existing episode (else an existing ``path`` is a ValueError).

    Everything is written into ``<path>.tmp-XXXX`` first and renamed onto ``path`` at the end;
    on any exception the temporary folder is removed.
    """
    path = Path(path)
    frames1, frames2 = np.asarray(frames1), np.asarray(frames2)
    if frames1.shape != frames2.shape:
        raise ValueError(
            f"{path}: frames1 {frames1.shape} and frames2 {frames2.shape} must have the same shape"
        )
    if frames1.ndim != 4 or frames1.shape[-1] != 3 or frames1.dtype != np.uint8:
        raise ValueError(f"{path}: frames must be (T, H, W, 3) uint8, got {frames1.shape} {frames1.dtype}")
    n, h, w, _ = frames1.shape
    for view, intr in ((1, rig.cam1), (2, rig.cam2)):
        if (intr.width, intr.height) != (w, h):
            raise ValueError(
                f"{path}: rig cam{view} is {intr.width}x{intr.height} but the frames are {w}x{h}"
            )
    if tool_poses is not None:
        _check_tool_poses(tool_poses, rig, n, f"{path}: tool_poses")
    with EpisodeWriter(path, rig, fps, overwrite=overwrite) as writer:
        writer.add_many(frames1, frames2)
        return writer.commit(
            task=task, objects=objects, seed=seed, success=success, tool_poses=tool_poses, extra=extra
        )


# ---------------------------------------------------------------- reading


def open_episode(path: str | os.PathLike) -> EpisodeInfo:
    """Validate an episode folder without decoding its frames.

    Checks: both videos open with a positive frame count, equal frame counts, sizes and fps;
    ``rig.json`` is valid and its cam1/cam2 width x height equal the video size;
    ``meta.json`` (if present) has every field with the right type, and its fps / n_frames
    agree with the videos; ``tool_poses.npz`` (if present) has the right shapes, frame count,
    valid SE(3) matrices consistent with the rig. Each failure is a ValueError naming the
    file and field.
    """
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"{path}: episode folder does not exist")
    for name in REQUIRED_FILES:
        if not (path / name).is_file():
            raise ValueError(f"{path / name}: missing (an episode needs {', '.join(REQUIRED_FILES)})")
    v1 = video_io.probe_video(path / CAM1_FILE)
    v2 = video_io.probe_video(path / CAM2_FILE)
    if v1.n_frames != v2.n_frames:
        raise ValueError(
            f"{path / CAM2_FILE}: has {v2.n_frames} frames but {path / CAM1_FILE} has {v1.n_frames} "
            f"(the two views must be synchronised frame for frame)"
        )
    if (v1.width, v1.height) != (v2.width, v2.height):
        raise ValueError(
            f"{path / CAM2_FILE}: is {v2.width}x{v2.height} but {path / CAM1_FILE} is "
            f"{v1.width}x{v1.height} (both views must have the same size)"
        )
    if abs(v1.fps - v2.fps) > _FPS_RTOL * v1.fps:
        raise ValueError(
            f"{path / CAM2_FILE}: runs at {v2.fps} fps but {path / CAM1_FILE} at {v1.fps} fps"
        )
    rig = StereoRig.load(path / RIG_FILE)
    for view, intr, v in ((1, rig.cam1, v1), (2, rig.cam2, v2)):
        if (intr.width, intr.height) != (v.width, v.height):
            raise ValueError(
                f"{path / RIG_FILE}: cam{view}: width x height is {intr.width}x{intr.height} but "
                f"cam{view}.mp4 is {v.width}x{v.height}"
            )
    meta = None
    meta_path = path / META_FILE
    if meta_path.exists():
        try:
            d = json.loads(meta_path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{meta_path}: invalid JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
        except (OSError, UnicodeDecodeError) as e:
            raise ValueError(f"{meta_path}: cannot read ({e})") from None
        meta = EpisodeMeta.from_dict(d, str(meta_path))
        if meta.n_frames != v1.n_frames:
            raise ValueError(
                f"{meta_path}: n_frames: is {meta.n_frames} but the videos have {v1.n_frames} frames"
            )
        if abs(meta.fps - v1.fps) > _FPS_RTOL * meta.fps:
            raise ValueError(f"{meta_path}: fps: is {meta.fps} but the videos run at {v1.fps} fps")
    poses = None
    if (path / POSES_FILE).exists():
        poses = _load_tool_poses(path / POSES_FILE, rig, v1.n_frames)
    return EpisodeInfo(path, rig, v1, v2, meta, poses)


def read_episode(path: str | os.PathLike, validate: bool = True) -> Episode:
    """Read a whole episode (both videos decoded).

    With ``validate`` (default) every check of :func:`open_episode` runs and every frame of
    both videos must decode; errors are ValueErrors naming the file and field. Without it the
    files are read as they are (for trusted, already validated data).
    """
    path = Path(path)
    if validate:
        info = open_episode(path)
    else:
        rig = StereoRig.load(path / RIG_FILE)
        meta = None
        if (path / META_FILE).exists():
            meta = EpisodeMeta.from_dict(json.loads((path / META_FILE).read_text()), str(path / META_FILE))
        v1 = video_io.probe_video(path / CAM1_FILE)
        v2 = video_io.probe_video(path / CAM2_FILE)
        poses = None
        if (path / POSES_FILE).exists():
            with np.load(path / POSES_FILE, allow_pickle=False) as z:
                poses = ToolPoses(tuple(str(n) for n in z["names"]), z["T_world_tool"], z["T_cam1_tool"])
        info = EpisodeInfo(path, rig, v1, v2, meta, poses)
    frames1, _ = video_io.read_video(path / CAM1_FILE)
    frames2, _ = video_io.read_video(path / CAM2_FILE)
    return Episode(info, frames1, frames2)


def read_episode_frames(info: EpisodeInfo, indices: Sequence[int] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Decode only ``indices`` of both views: ``((N, H, W, 3), (N, H, W, 3))`` uint8 RGB."""
    f1, _ = video_io.read_video(info.path / CAM1_FILE, indices)
    f2, _ = video_io.read_video(info.path / CAM2_FILE, indices)
    return f1, f2


def resize_episode(src: str | os.PathLike, dst: str | os.PathLike, width: int, height: int,
                   overwrite: bool = False) -> Path:
    """Write a copy of episode ``src`` at ``dst`` with both videos put through the paper's
    preprocessing (centre crop to ``width:height``, ``cv2.INTER_AREA`` resize) and the rig's
    intrinsics changed to match (:meth:`StereoRig.crop_resize`); meta and tool poses are kept
    (the camera poses do not change). The clip pipeline at ``width x height`` then sees the same
    frames as from ``src``, up to the second video encoding -- a training set that is 3-4x
    smaller where it must travel. Undistortion is not folded in: a rig with lens distortion is
    refused. The copy is written atomically (:func:`write_episode`)."""
    from .clips import _has_distortion, crop_resize_frames

    ep = read_episode(src)
    rig = ep.rig
    if _has_distortion(rig.dist1) or _has_distortion(rig.dist2):
        raise ValueError(f"{src}: resize_episode keeps no lens distortion model; the rig has distortion "
                         "(undistort the videos first)")
    w0, h0 = ep.info.size
    if width > w0 or height > h0:
        raise ValueError(f"{src}: resize_episode only shrinks: {w0}x{h0} -> {width}x{height}")
    meta = ep.meta
    kw = {} if meta is None else dict(task=meta.task, objects=meta.objects, seed=meta.seed, success=meta.success,
                                      extra=meta.extra)
    return write_episode(dst, crop_resize_frames(ep.frames1, width, height), crop_resize_frames(ep.frames2, width, height),
                         rig.crop_resize(width, height), fps=ep.info.fps, tool_poses=ep.tool_poses, overwrite=overwrite,
                         **kw)


# ---------------------------------------------------------------- listing


class EpisodeListing(NamedTuple):
    complete: list[Path]  # sorted episode folders that passed the check
    incomplete: list[tuple[Path, str]]  # (folder, reason): partial writes, broken episodes
    # the validated headers of ``complete``, in the same order (empty when listed without
    # validation): pass them on (ClipLoader takes them) instead of opening every episode again
    infos: tuple = ()


def list_episodes(root: str | os.PathLike, validate: bool = True) -> EpisodeListing:
    """The episode folders directly under ``root``, sorted by name.

    ``*.tmp-*`` folders (interrupted writes) and folders missing a required file are reported
    as incomplete. With ``validate`` (default) each remaining folder also goes through
    :func:`open_episode` (headers, rig, meta, poses; no frame decoding) and a failing one is
    reported with its error message instead of listed; the headers of the listed ones are
    kept in ``infos``. Hidden entries and plain files are ignored.
    """
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"{root}: episode root folder does not exist")
    complete: list[Path] = []
    incomplete: list[tuple[Path, str]] = []
    infos: list[EpisodeInfo] = []
    for p in sorted(root.iterdir()):
        if not p.is_dir() or p.name.startswith("."):
            continue
        if TMP_MARK in p.name:
            incomplete.append((p, "interrupted write (temporary folder)"))
            continue
        missing = [n for n in REQUIRED_FILES if not (p / n).is_file()]
        if missing:
            incomplete.append((p, f"missing {', '.join(missing)}"))
            continue
        if validate:
            try:
                infos.append(open_episode(p))
            except ValueError as e:
                incomplete.append((p, str(e)))
                continue
        complete.append(p)
    return EpisodeListing(complete, incomplete, tuple(infos))


def remove_stale_tmp(root: str | os.PathLike) -> list[Path]:
    """Delete the ``*.tmp-*`` folders an interrupted :func:`write_episode` left under ``root``
    (only call this when no writer is running). Returns the removed paths."""
    root = Path(root)
    removed = []
    for p in sorted(root.iterdir()):
        if p.is_dir() and TMP_MARK in p.name:
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed
