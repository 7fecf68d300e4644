"""Validated mp4 reading and atomic mp4 writing with OpenCV.

Frames are ``(T, H, W, 3)`` uint8 **RGB** everywhere in this project (OpenCV's BGR order
stays inside this module).

Codec. The ``opencv-python-headless`` wheel ships FFmpeg with an MPEG-4 Part 2 encoder
(fourcc ``mp4v``) and VP9; H.264 (``avc1``) is *not* available (it only has a V4L2
hardware encoder). We write ``mp4v``: on this project's 2-core CPU machine an episode of
2 x 61 frames at 1280x720 encodes in ~2.4 s, and the decoded frames come back at ~39 dB PSNR
at 1280x720 and ~33-38 dB at 64x36..160x90 on smooth rendered content (measured; see
``tests/data/test_video_io.py``). MPEG-4 Part 2 needs even frame sizes -- OpenCV silently
crops odd sizes -- so odd sizes are refused here.

Reading validates: an mp4's top-level boxes all fit inside the file (a truncated mp4 is
refused even where FFmpeg would still decode most of it, with garbage in the cut frame), the
file opens as a video, its header frame count is > 0, every frame decodes, all frames have
the header's size, and the number of decoded frames equals the header's count (a corrupted
file decodes fewer frames). Each failure is a ``ValueError`` naming the file.

Writing is atomic: frames go to a hidden temporary file in the destination folder, which is
checked (frame count and size), fsync'ed and ``os.replace``'d onto the destination; an
exception or a kill at any point leaves either the old file or no file, never a partial one.
"""

from __future__ import annotations

import os
import tempfile
from typing import NamedTuple, Sequence

import cv2
import numpy as np

FOURCC = "mp4v"

__all__ = ["FOURCC", "VideoInfo", "Mp4Writer", "probe_video", "read_video", "write_video", "fsync_dir"]


class VideoInfo(NamedTuple):
    """Header facts of a video file (no decoding)."""

    n_frames: int
    width: int
    height: int
    fps: float


def fsync_dir(path: str | os.PathLike) -> None:
    """fsync a directory so that a rename inside it is durable (no-op where unsupported)."""
    try:
        fd = os.open(os.fspath(path), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _check_iso_boxes(path: str) -> None:
    """Walk the top-level boxes of an ISO-BMFF file (mp4/mov): each must fit inside the
    file. A truncated mp4 has its last box (``mdat``, or ``moov`` when it is written last)
    running past the end of the file -- FFmpeg may still decode most frames of it, and
    garbage in the cut one. Files that do not start with an ``ftyp`` box are not checked."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) < 8 or head[4:8] != b"ftyp":
            return
        pos = 0
        while pos < size:
            f.seek(pos)
            hdr = f.read(16)
            if len(hdr) < 8:
                raise ValueError(f"{path}: truncated mp4 (incomplete box header at byte {pos})")
            box_size = int.from_bytes(hdr[:4], "big")
            kind = hdr[4:8].decode("latin-1")
            if box_size == 1:
                if len(hdr) < 16:
                    raise ValueError(f"{path}: truncated mp4 (incomplete '{kind}' box header)")
                box_size = int.from_bytes(hdr[8:16], "big")
            elif box_size == 0:  # box runs to the end of the file
                return
            if box_size < 8:
                raise ValueError(f"{path}: corrupted mp4 (box '{kind}' at byte {pos} has size {box_size})")
            if pos + box_size > size:
                raise ValueError(
                    f"{path}: truncated mp4 (box '{kind}' at byte {pos} needs {box_size} bytes, "
                    f"only {size - pos} remain)"
                )
            pos += box_size


def _open_capture(path: str) -> cv2.VideoCapture:
    if not os.path.isfile(path):
        raise ValueError(f"{path}: video file does not exist")
    if os.path.getsize(path) == 0:
        raise ValueError(f"{path}: video file is empty")
    _check_iso_boxes(path)
    cap = cv2.VideoCapture(path, cv2.CAP_FFMPEG)
    if not cap.isOpened():
        cap.release()
        raise ValueError(
            f"{path}: cannot open as a video (truncated, corrupted or not an mp4 container)"
        )
    return cap


def _header(cap: cv2.VideoCapture, path: str) -> VideoInfo:
    n = int(round(cap.get(cv2.CAP_PROP_FRAME_COUNT)))
    w = int(round(cap.get(cv2.CAP_PROP_FRAME_WIDTH)))
    h = int(round(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    fps = float(cap.get(cv2.CAP_PROP_FPS))
    if n <= 0:
        raise ValueError(f"{path}: video has no frames (header frame count {n})")
    if w <= 0 or h <= 0:
        raise ValueError(f"{path}: video has an invalid frame size {w}x{h}")
    if not np.isfinite(fps) or fps <= 0:
        raise ValueError(f"{path}: video has an invalid frame rate {fps}")
    return VideoInfo(n_frames=n, width=w, height=h, fps=fps)


def probe_video(path: str | os.PathLike) -> VideoInfo:
    """Read a video's header: frame count, width, height, fps. Raises ValueError naming the
    file if it does not open or its header is unusable. Decodes nothing."""
    path = os.fspath(path)
    cap = _open_capture(path)
    try:
        return _header(cap, path)
    finally:
        cap.release()


def read_video(
    path: str | os.PathLike, indices: Sequence[int] | np.ndarray | None = None
) -> tuple[np.ndarray, VideoInfo]:
    """Decode a video.

    Args:
      path: an mp4 (or any container FFmpeg reads).
      indices: optional frame indices to return (any order, repeats allowed). Frames are
        decoded sequentially up to ``max(indices)`` (mp4v seeking is not frame-exact);
        without it, all frames are decoded and the decoded count must equal the header's.

    Returns:
      frames: ``(T, H, W, 3)`` uint8 RGB (``T = len(indices)`` if given).
      info: the header ``VideoInfo``.

    Raises:
      ValueError naming the file: it does not open, has no frames, a frame fails to decode
      (fewer frames than the header says), frames change size, or an index is out of range.
    """
    path = os.fspath(path)
    cap = _open_capture(path)
    try:
        info = _header(cap, path)
        if indices is None:
            wanted = None
            last = info.n_frames - 1
        else:
            wanted = np.asarray(indices, dtype=np.int64).reshape(-1)
            if wanted.size == 0:
                raise ValueError(f"{path}: no frame indices requested")
            if wanted.min() < 0 or wanted.max() >= info.n_frames:
                raise ValueError(
                    f"{path}: frame indices must lie in [0, {info.n_frames}), "
                    f"got min {int(wanted.min())} max {int(wanted.max())}"
                )
            last = int(wanted.max())
            needed = set(int(i) for i in wanted)
        decoded: dict[int, np.ndarray] = {}
        all_frames: list[np.ndarray] = []
        for i in range(last + 1):
            if wanted is None or i in needed:
                ok, bgr = cap.read()
            else:
                ok, bgr = cap.grab(), None
            if not ok:
                raise ValueError(
                    f"{path}: frame {i} failed to decode; the header says {info.n_frames} "
                    f"frames (truncated or corrupted video)"
                )
            if bgr is None:
                continue
            if bgr.ndim != 3 or bgr.shape[2] != 3:
                raise ValueError(f"{path}: frame {i} has shape {bgr.shape}, expected (H, W, 3)")
            if bgr.shape[:2] != (info.height, info.width):
                raise ValueError(
                    f"{path}: frame {i} is {bgr.shape[1]}x{bgr.shape[0]}, but the video is "
                    f"{info.width}x{info.height} (inconsistent frame sizes)"
                )
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            if wanted is None:
                all_frames.append(rgb)
            else:
                decoded[i] = rgb
        if wanted is None:
            # The whole file was requested: there must be nothing past the header's count.
            if cap.grab():
                raise ValueError(
                    f"{path}: more frames decode than the header's count {info.n_frames}"
                )
            frames = np.stack(all_frames)
        else:
            frames = np.stack([decoded[int(i)] for i in wanted])
        return frames, info
    finally:
        cap.release()


def _check_size(width: int, height: int, path: str) -> None:
    if width < 2 or height < 2 or width % 2 or height % 2:
        raise ValueError(
            f"{path}: frame size {width}x{height} must be even in both dimensions for the "
            f"{FOURCC} codec"
        )


def _check_frames(frames: np.ndarray, path: str) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.dtype != np.uint8:
        raise ValueError(f"{path}: frames must be uint8, got {frames.dtype}")
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"{path}: frames must be (T, H, W, 3) RGB, got shape {frames.shape}")
    t, h, w, _ = frames.shape
    if t == 0:
        raise ValueError(f"{path}: no frames to write")
    _check_size(w, h, path)
    return frames


class Mp4Writer:
    """Streaming mp4v writer of ``(H, W, 3)`` uint8 RGB frames straight to ``path`` (not
    atomic by itself: :func:`write_video` and ``episode.EpisodeWriter`` write into
    temporary locations and rename). ``close()`` finalises the file, checks that it reads
    back with the written frame count and size, fsyncs it, and returns the frame count."""

    def __init__(self, path: str | os.PathLike, width: int, height: int, fps: float):
        self.path = os.fspath(path)
        _check_size(int(width), int(height), self.path)
        if not np.isfinite(fps) or fps <= 0:
            raise ValueError(f"{self.path}: fps must be a positive number, got {fps}")
        self.width, self.height, self.fps = int(width), int(height), float(fps)
        self.n_frames = 0
        self._writer = cv2.VideoWriter(
            self.path, cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*FOURCC), self.fps,
            (self.width, self.height), [],
        )
        if not self._writer.isOpened():
            self._writer.release()
            raise ValueError(
                f"{self.path}: cannot open an {FOURCC} video writer "
                f"({self.width}x{self.height} @ {self.fps} fps)"
            )

    def write(self, frame: np.ndarray) -> None:
        """Append one ``(H, W, 3)`` uint8 RGB frame."""
        if self._writer is None:
            raise ValueError(f"{self.path}: writer is closed")
        frame = np.asarray(frame)
        if frame.dtype != np.uint8 or frame.shape != (self.height, self.width, 3):
            raise ValueError(
                f"{self.path}: frame {self.n_frames} must be ({self.height}, {self.width}, 3) "
                f"uint8, got {frame.shape} {frame.dtype}"
            )
        self._writer.write(np.ascontiguousarray(frame[..., ::-1]))
        self.n_frames += 1

    def abort(self) -> None:
        """Release the encoder without checking (the caller deletes the file)."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None

    def close(self) -> int:
        if self._writer is None:
            raise ValueError(f"{self.path}: writer is already closed")
        self._writer.release()
        self._writer = None
        if self.n_frames == 0:
            raise ValueError(f"{self.path}: no frames were written")
        got = probe_video(self.path)
        if (got.n_frames, got.width, got.height) != (self.n_frames, self.width, self.height):
            raise ValueError(
                f"{self.path}: written video reads back as {got.n_frames} frames of "
                f"{got.width}x{got.height}, expected {self.n_frames} of {self.width}x{self.height}"
            )
        with open(self.path, "rb+") as f:
            os.fsync(f.fileno())
        return self.n_frames


def write_video(path: str | os.PathLike, frames: np.ndarray, fps: float) -> None:
    """Atomically write ``(T, H, W, 3)`` uint8 RGB frames to ``path`` as an mp4v mp4.

    Raises ValueError (naming the file) for bad frames or an fps <= 0, and if the encoder
    cannot be opened or the written file does not read back with T frames of HxW.
    """
    path = os.fspath(path)
    frames = _check_frames(frames, path)
    if not np.isfinite(fps) or fps <= 0:
        raise ValueError(f"{path}: fps must be a positive number, got {fps}")
    t, h, w, _ = frames.shape
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ValueError(f"{path}: destination folder {folder} does not exist")
    fd, tmp = tempfile.mkstemp(
        dir=folder, prefix="." + os.path.basename(path) + ".", suffix=".tmp.mp4"
    )
    os.close(fd)
    writer = None
    try:
        from ..camera import as_created  # here: this module imports nothing of the package at load

        as_created(tmp)
        writer = Mp4Writer(tmp, w, h, fps)
        for frame in frames:
            writer.write(frame)
        writer.close()
        os.replace(tmp, path)
        fsync_dir(folder)
    except BaseException:
        if writer is not None:
            writer.abort()
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
