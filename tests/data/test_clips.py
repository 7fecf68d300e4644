import cv2
import numpy as np
import pytest

from dreamitate_jax.camera import Intrinsics, StereoRig
from dreamitate_jax.data import clips, episode as ep, video_io

from _data_helpers import small_rig, synthetic_frames


def _decode_all(path):
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        out.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
    return np.stack(out)


def _reference_crop_resize(frame, width, height):
    """The released code's preprocessing, written out: centre crop the width to
    H * width / height columns, then INTER_AREA resize. (The released code truncates the
    column count with int(); we round to nearest -- identical for 1280x720 sources, where
    both give 1234 columns, but 62 vs 61 for the 64x36 test videos.)"""
    h0, w0 = frame.shape[:2]
    new_w = int(round(h0 * (width / height)))
    x0 = (w0 - new_w) // 2
    return cv2.resize(frame[:, x0:x0 + new_w], (width, height), interpolation=cv2.INTER_AREA)


def test_presets_follow_the_paper_table():
    t = clips.TASK_PRESETS
    assert (t["rotation"].clip_duration_s, t["rotation"].fps) == (2.0, 6)
    assert (t["scooping"].clip_duration_s, t["scooping"].fps) == (3.0, 5)
    assert (t["sweeping"].clip_duration_s, t["sweeping"].fps) == (3.0, 5)
    assert (t["push_shape"].clip_duration_s, t["push_shape"].fps) == (2.0, 6)
    assert all(s.motion_bucket_id == 200 for s in t.values())
    assert clips.task_spec("push-shape") is t["push_shape"]
    with pytest.raises(ValueError, match="unknown task"):
        clips.task_spec("juggling")


def test_subsample_indices():
    idx, valid = clips.subsample_indices(90, 30.0, 6)  # released code: stride round(30/6)=5
    np.testing.assert_array_equal(idx, np.arange(13) * 5)
    assert valid.all()
    idx, _ = clips.subsample_indices(90, 30.0, 5)
    np.testing.assert_array_equal(idx, np.arange(13) * 6)
    # 25 fps -> 6 fps: the frame nearest each 1/6 s timestamp (k * 25/6 rounded half up)
    idx, _ = clips.subsample_indices(60, 25.0, 6)
    np.testing.assert_array_equal(idx, [0, 4, 8, 13, 17, 21, 25, 29, 33, 38, 42, 46, 50])
    # short video: the last frame repeats, marked invalid
    idx, valid = clips.subsample_indices(31, 30.0, 6)
    np.testing.assert_array_equal(idx, [0, 5, 10, 15, 20, 25, 30, 30, 30, 30, 30, 30, 30])
    np.testing.assert_array_equal(valid, [True] * 7 + [False] * 6)
    with pytest.raises(ValueError, match="exceeds the recording fps"):
        clips.subsample_indices(90, 5.0, 6)
    with pytest.raises(ValueError, match="at least 2"):
        clips.subsample_indices(1, 30.0, 6)
    # a later step of a multi-step recording: the same stride from its start frame
    idx, valid = clips.subsample_indices(150, 30.0, 6, start=60)
    np.testing.assert_array_equal(idx, 60 + np.arange(13) * 5)
    assert valid.all()
    idx, valid = clips.subsample_indices(100, 30.0, 6, start=60)
    np.testing.assert_array_equal(idx, [60, 65, 70, 75, 80, 85, 90, 95] + [99] * 5)
    assert valid.sum() == 8
    with pytest.raises(ValueError, match="start"):
        clips.subsample_indices(100, 30.0, 6, start=99)


def test_multi_step_episode_gives_one_clip_per_step(make_episode, tmp_path):
    from dreamitate_jax.data import loader as ld

    # push-shape (2-s clips at 6 fps) recorded at 30 fps in three 2-s steps
    root = tmp_path / "multi"
    path = make_episode(name="ep_multi", n=150, width=64, height=36, fps=30.0, task="push_shape", root=root,
                        extra={"clip_starts_s": [0.0, 2.0, 4.0]})[0]
    make_episode(name="ep_single", n=70, width=64, height=36, fps=30.0, task="push_shape", root=root, seed=7)
    info = ep.open_episode(path)
    assert clips.clip_starts(info) == [0.0, 2.0, 4.0]
    assert clips.clip_starts(ep.open_episode(root / "ep_single")) == [0.0]
    src1, src2 = _decode_all(path / "cam1.mp4"), _decode_all(path / "cam2.mp4")
    W, H = 24, 14
    for start_s in (2.0, 4.0):
        clip = clips.clip_from_episode(info, None, W, H, start_s=start_s)
        sel = [min(int(start_s * 30) + 5 * k, 149) for k in range(13)]
        np.testing.assert_array_equal(clip.source_index, sel + sel[1:])
        exp = [_reference_crop_resize(src1[i], W, H) for i in sel] + [_reference_crop_resize(src2[i], W, H) for i in sel[1:]]
        np.testing.assert_array_equal(clip.frames, np.stack(exp))
        np.testing.assert_array_equal(clip.cond_images[1], _reference_crop_resize(src2[sel[0]], W, H))
    # 4 s + 12 frames at 6 fps runs past the end (frame 149): padded and marked invalid
    assert clip.valid[:13].sum() == 6
    # the loader numbers the clips episode by episode: 3 + 1
    lo = ld.ClipLoader([path, root / "ep_single"], width=W, height=H, batch_size=4, shuffle=False,
                       process_index=0, process_count=1)
    assert lo.n_clips == 4 and lo.clips == [(0, 0.0), (0, 2.0), (0, 4.0), (1, 0.0)]
    b = lo.make_batch(0).arrays
    np.testing.assert_array_equal(b["episode_index"], [0, 0, 0, 1])
    np.testing.assert_array_equal(b["clip_start_s"], [0.0, 2.0, 4.0, 0.0])
    np.testing.assert_array_equal(b["source_index"][1, 0], 60)
    np.testing.assert_array_equal(b["frames"][2], clips.clip_from_episode(info, None, W, H, start_s=4.0).frames)
    # a start outside the recording is refused, naming the episode
    bad = make_episode(name="ep_bad", n=70, width=64, height=36, fps=30.0, task="push_shape", root=tmp_path / "bad",
                       extra={"clip_starts_s": [0.0, 5.0]})[0]
    with pytest.raises(ValueError, match="ep_bad.*clip_starts_s"):
        ld.ClipLoader([bad], width=W, height=H, batch_size=1, process_index=0, process_count=1)


def test_packed_clip_equals_the_right_source_frames(make_episode):
    # a 30 fps recording, rotation preset (6 fps): view frames 0, 5, ..., 60
    n, w, h = 64, 160, 90
    path, f1, f2, rig, poses = make_episode(n=n, width=w, height=h, fps=30.0, task="rotation", n_tools=2)
    W, H = 48, 28  # the paper's 768:448 aspect, small
    clip = clips.clip_from_episode(path, None, W, H)

    src1, src2 = _decode_all(path / "cam1.mp4"), _decode_all(path / "cam2.mp4")
    sel = [5 * k for k in range(13)]
    expected = [_reference_crop_resize(src1[i], W, H) for i in sel]  # frames 0..12: camera 1
    expected += [_reference_crop_resize(src2[i], W, H) for i in sel[1:]]  # 13..24: camera 2
    assert clip.frames.shape == (25, H, W, 3) and clip.frames.dtype == np.uint8
    np.testing.assert_array_equal(clip.frames, np.stack(expected))
    # the check is sharp: neighbouring source frames differ visibly
    assert np.abs(_reference_crop_resize(src1[6], W, H).astype(int) - clip.frames[1]).mean() > 2

    np.testing.assert_array_equal(clip.cond_images[0], _reference_crop_resize(src1[0], W, H))
    np.testing.assert_array_equal(clip.cond_images[1], _reference_crop_resize(src2[0], W, H))
    cond = clips.expand_cond(clip.cond_images, clip.view)
    assert cond.shape == (25, H, W, 3)
    assert all((cond[j] == clip.cond_images[0]).all() for j in range(13))
    assert all((cond[j] == clip.cond_images[1]).all() for j in range(13, 25))
    np.testing.assert_array_equal(clip.view, [0] * 13 + [1] * 12)
    np.testing.assert_array_equal(clip.source_index, sel + sel[1:])
    np.testing.assert_allclose(clip.time_s, np.array(sel + sel[1:]) / 30.0, rtol=1e-6)
    assert clip.valid.all() and clip.fps_id == 6 and clip.motion_bucket_id == 200
    np.testing.assert_allclose(clip.tool_T_cam1, poses.T_cam1_tool[sel + sel[1:]].astype(np.float32))
    np.testing.assert_allclose(clip.T_world_cam[1], np.asarray(rig.T_world_cam2), rtol=0, atol=0)

    import jax.numpy as jnp

    cond_j = clips.expand_cond(jnp.asarray(clip.cond_images)[None], jnp.asarray(clip.view)[None])
    np.testing.assert_array_equal(np.asarray(cond_j[0]), cond)


def test_short_recording_is_padded_with_its_last_frame(make_episode):
    path = make_episode(n=20, width=64, height=36, fps=30.0, task="push_shape", with_poses=False)[0]
    clip = clips.clip_from_episode(path, None, 24, 14)
    src = _decode_all(path / "cam1.mp4")
    np.testing.assert_array_equal(clip.source_index[:13], [0, 5, 10, 15] + [19] * 9)
    np.testing.assert_array_equal(clip.frames[12], _reference_crop_resize(src[19], 24, 14))
    assert clip.valid[:4].all() and not clip.valid[4:13].any() and clip.tool_T_cam1 is None


def _blob_image(width, height, u, v, sigma):
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma**2)).astype(np.float32)


def _centroid(img):
    yy, xx = np.mgrid[0:img.shape[0], 0:img.shape[1]].astype(np.float64)
    m = img.astype(np.float64)
    return np.array([(m * xx).sum() / m.sum(), (m * yy).sum() / m.sum()])


def test_clip_intrinsics_follow_the_crop_and_resize():
    """Project a world point with the full-resolution camera, paint a blob there, crop and
    resize the image with cv2; the blob's centroid must land where the clip's intrinsics
    project the same point. 1280x720 -> 768x448 (the paper) and -> 192x112."""

    rig = StereoRig.paper_default()
    p_world = np.array([0.05, -0.03, 0.02])
    for view in (1, 2):
        T = np.asarray(rig.T_world_cam(view), np.float64)
        K = rig.intrinsics(view).K_np()
        rvec, _ = cv2.Rodrigues(np.linalg.inv(T)[:3, :3])
        uv, _ = cv2.projectPoints(p_world[None], rvec, np.linalg.inv(T)[:3, 3], K, None)
        u, v = uv.reshape(2)
        src = _blob_image(1280, 720, u, v, sigma=14.0)
        for W, H in ((768, 448), (192, 112)):
            frames = np.repeat(np.round(src * 255).astype(np.uint8)[None, ..., None], 3, -1)
            frames13 = np.repeat(frames, 13, 0)
            clip = clips.pack_clip(frames13, frames13, np.arange(13), np.ones(13, bool), rig,
                                   clips.task_spec("rotation"), W, H, rec_fps=30.0)
            intr = clips.clip_intrinsics(clip, view)
            assert (intr.width, intr.height) == (W, H)
            ref = cv2.resize(src[:, 23:23 + 1234], (W, H), interpolation=cv2.INTER_AREA)
            c = _centroid(ref)
            p_cam = (np.linalg.inv(T) @ np.append(p_world, 1.0))[:3]
            proj = np.array([intr.fx * p_cam[0] / p_cam[2] + intr.cx, intr.fy * p_cam[1] / p_cam[2] + intr.cy])
            np.testing.assert_allclose(proj, c, atol=0.02)
            # and the uint8 frames in the clip show the blob at the same place
            np.testing.assert_allclose(_centroid(clip.frames[0, ..., 0]), c, atol=0.1)
    # the paper's crop box, as the released code computes it
    assert int(720 * 768 / 448) == 1234 and (1280 - 1234) // 2 == 23


def test_distorted_rig_is_undistorted_before_the_crop(tmp_path):
    d = tmp_path / "rec"
    d.mkdir()
    w, h = 160, 90
    rig = small_rig(w, h)
    dist = (-0.2, 0.05, 0.001, -0.001, 0.0)
    rig = rig.replace(dist1=dist, dist2=dist)
    video_io.write_video(d / "cam1.mp4", synthetic_frames(13, h, w, 1), 6.0)
    video_io.write_video(d / "cam2.mp4", synthetic_frames(13, h, w, 2), 6.0)
    rig.save(d / "rig.json")
    clip = clips.clip_from_episode(d, clips.task_spec("rotation"), 48, 28)
    src = _decode_all(d / "cam1.mp4")
    K = rig.cam1.K_np()
    und = cv2.undistort(src[3], K, np.array(dist))
    np.testing.assert_array_equal(clip.frames[3], _reference_crop_resize(und, 48, 28))
    assert not np.array_equal(clip.frames[3], _reference_crop_resize(src[3], 48, 28))


def test_clip_needs_a_spec_without_meta(tmp_path):
    d = tmp_path / "rec"
    d.mkdir()
    video_io.write_video(d / "cam1.mp4", synthetic_frames(13, 36, 64, 1), 6.0)
    video_io.write_video(d / "cam2.mp4", synthetic_frames(13, 36, 64, 2), 6.0)
    small_rig(64, 36).save(d / "rig.json")
    with pytest.raises(ValueError, match="no meta.json"):
        clips.clip_from_episode(d, None, 24, 14)
    info = ep.open_episode(d)
    clip = clips.clip_from_episode(info, clips.ClipSpec(2.0, 6), 24, 14)
    np.testing.assert_array_equal(clip.source_index[:13], np.arange(13))
