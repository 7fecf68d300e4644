import os

import cv2
import numpy as np
import pytest

from dreamitate_jax.data import video_io

from _data_helpers import psnr, synthetic_frames


def _raw_decode(path):
    """Independent reference: plain cv2.VideoCapture, BGR -> RGB."""
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        out.append(f[..., ::-1])
    cap.release()
    return np.stack(out)


def _boxes(data):
    out, i = [], 0
    while i < len(data):
        n = int.from_bytes(data[i:i + 4], "big")
        out.append((data[i + 4:i + 8], data[i:i + n]))
        i += n
    return out


def _faststart(data):
    """Re-layout an mp4 as ftyp, moov, free, mdat (shifting the 32-bit chunk offsets)."""
    boxes = dict(_boxes(data))
    assert set(boxes) == {b"ftyp", b"free", b"mdat", b"moov"}
    moov = bytearray(boxes[b"moov"])
    j = moov.find(b"stco")
    for k in range(int.from_bytes(moov[j + 8:j + 12], "big")):
        o = j + 12 + 4 * k
        moov[o:o + 4] = (int.from_bytes(moov[o:o + 4], "big") + len(moov)).to_bytes(4, "big")
    return boxes[b"ftyp"] + bytes(moov) + boxes[b"free"] + boxes[b"mdat"]


@pytest.mark.parametrize("size", [(64, 36), (160, 90)])
def test_round_trip_psnr_and_header(tmp_path, size):
    w, h = size
    frames = synthetic_frames(15, h, w)
    p = tmp_path / "v.mp4"
    video_io.write_video(p, frames, fps=12.0)
    got, info = video_io.read_video(p)
    assert info == video_io.VideoInfo(15, w, h, 12.0)
    assert got.shape == frames.shape and got.dtype == np.uint8
    # our RGB frames equal an independent BGR decode flipped to RGB, exactly
    np.testing.assert_array_equal(got, _raw_decode(p))
    # mp4v quality on smooth content (measured ~33-38 dB); colour order must be RGB:
    # swapping channels would drop PSNR far below this.
    q = psnr(got, frames)
    assert q > 30.0, q
    assert psnr(got[..., ::-1], frames) < 20.0
    # no temporary files left next to the video
    assert sorted(os.listdir(tmp_path)) == ["v.mp4"]


def test_read_selected_indices(tmp_path):
    frames = synthetic_frames(12, 36, 64)
    p = tmp_path / "v.mp4"
    video_io.write_video(p, frames, fps=30)
    full, _ = video_io.read_video(p)
    idx = [7, 0, 3, 3, 11]
    part, _ = video_io.read_video(p, idx)
    np.testing.assert_array_equal(part, full[idx])
    with pytest.raises(ValueError, match="frame indices"):
        video_io.read_video(p, [12])


def test_write_rejects_bad_frames(tmp_path):
    p = tmp_path / "v.mp4"
    with pytest.raises(ValueError, match="even"):
        video_io.write_video(p, np.zeros((3, 37, 64, 3), np.uint8), 30)
    with pytest.raises(ValueError, match="uint8"):
        video_io.write_video(p, np.zeros((3, 36, 64, 3), np.float32), 30)
    with pytest.raises(ValueError, match=r"\(T, H, W, 3\)"):
        video_io.write_video(p, np.zeros((3, 36, 64), np.uint8), 30)
    with pytest.raises(ValueError, match="fps"):
        video_io.write_video(p, np.zeros((3, 36, 64, 3), np.uint8), 0)
    assert not p.exists()


def test_truncated_and_corrupted_videos_raise_naming_the_file(tmp_path):
    frames = synthetic_frames(12, 36, 64)
    good = tmp_path / "good.mp4"
    video_io.write_video(good, frames, fps=30)
    data = good.read_bytes()

    for frac in (0.5, 0.99):  # a recorder killed mid-file (the moov box is written last)
        cut = tmp_path / "cut.mp4"
        cut.write_bytes(data[: int(len(data) * frac)])
        with pytest.raises(ValueError, match="cut.mp4: truncated mp4"):
            video_io.read_video(cut)
        with pytest.raises(ValueError, match="cut.mp4: truncated mp4"):
            video_io.probe_video(cut)

    # "faststart" layout (moov before mdat, as many recorders write): cutting the end of the
    # frame data keeps the header intact; FFmpeg then decodes 20 frames, the last one partly
    # garbage -- the box check refuses it, and without that check the decode count catches
    # shorter cuts.
    fast = _faststart(data)
    (tmp_path / "fast.mp4").write_bytes(fast)
    np.testing.assert_array_equal(video_io.read_video(tmp_path / "fast.mp4")[0], _raw_decode(good))
    for frac in (0.6, 0.995):
        (tmp_path / "fastcut.mp4").write_bytes(fast[: int(len(fast) * frac)])
        with pytest.raises(ValueError, match="fastcut.mp4: truncated mp4.*'mdat'"):
            video_io.read_video(tmp_path / "fastcut.mp4")
    orig = video_io._check_iso_boxes
    video_io._check_iso_boxes = lambda path: None
    try:
        (tmp_path / "fastcut.mp4").write_bytes(fast[: int(len(fast) * 0.6)])
        with pytest.raises(ValueError, match=r"fastcut.mp4: frame \d+ failed to decode"):
            video_io.read_video(tmp_path / "fastcut.mp4")
    finally:
        video_io._check_iso_boxes = orig

    # intact container, damaged frame data: decodes fewer frames than the header says
    bad = bytearray(data)
    mdat = data.index(b"mdat")
    bad[mdat + 60: mdat + 60 + len(data) // 3] = bytes(len(data) // 3)
    corrupt = tmp_path / "corrupt.mp4"
    corrupt.write_bytes(bytes(bad))
    with pytest.raises(ValueError, match="corrupt.mp4.*(decode|frames)"):
        video_io.read_video(corrupt)

    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="empty.mp4.*empty"):
        video_io.read_video(empty)
    text = tmp_path / "notes.mp4"
    text.write_text("not a video\n" * 50)
    with pytest.raises(ValueError, match="notes.mp4"):
        video_io.read_video(text)
    with pytest.raises(ValueError, match="missing.mp4.*does not exist"):
        video_io.read_video(tmp_path / "missing.mp4")


def test_failed_write_leaves_old_file_and_no_temporaries(tmp_path):
    p = tmp_path / "v.mp4"
    first = synthetic_frames(6, 36, 64, seed=1)
    video_io.write_video(p, first, fps=30)
    before = p.read_bytes()

    class Boom(Exception):
        pass

    class ExplodingFrames(np.ndarray):
        """Frames that fail half-way through encoding."""

        def __iter__(self):
            for i in range(self.shape[0]):
                if i == 3:
                    raise Boom()
                yield np.asarray(self[i])

    frames = synthetic_frames(6, 36, 64, seed=2).view(ExplodingFrames)
    orig = video_io._check_frames
    video_io._check_frames = lambda f, path: f  # keep the subclass
    try:
        with pytest.raises(Boom):
            video_io.write_video(p, frames, fps=30)
    finally:
        video_io._check_frames = orig
    assert p.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["v.mp4"]
