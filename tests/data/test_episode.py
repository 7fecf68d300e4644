import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from dreamitate_jax.camera import StereoRig
from dreamitate_jax.data import episode as ep
from dreamitate_jax.data import video_io

from _data_helpers import psnr, small_rig, synthetic_frames, world_tool_poses

REPO = Path(__file__).resolve().parents[2]


def test_round_trip_frames_poses_rig_meta(make_episode):
    path, f1, f2, rig, poses = make_episode(n=18, width=64, height=36, fps=12.0, n_tools=2, seed=3)
    e = ep.read_episode(path)
    assert sorted(os.listdir(path)) == sorted(
        ["cam1.mp4", "cam2.mp4", "rig.json", "meta.json", "tool_poses.npz"]
    )
    # frames: within codec tolerance of what was written, and equal to an independent decode
    assert e.frames1.shape == f1.shape and e.frames2.shape == f2.shape
    q1, q2 = psnr(e.frames1, f1), psnr(e.frames2, f2)
    assert q1 > 30 and q2 > 30, (q1, q2)
    cap = cv2.VideoCapture(str(path / "cam2.mp4"))
    raw = []
    while True:
        ok, fr = cap.read()
        if not ok:
            break
        raw.append(cv2.cvtColor(fr, cv2.COLOR_BGR2RGB))
    np.testing.assert_array_equal(e.frames2, np.stack(raw))
    # poses: bit-exact; camera-1 poses are inv(T_world_cam1) @ T_world_tool
    assert e.tool_poses.names == ("tool0", "tool1")
    np.testing.assert_array_equal(e.tool_poses.T_world_tool, poses.T_world_tool)
    np.testing.assert_array_equal(e.tool_poses.T_cam1_tool, poses.T_cam1_tool)
    Tw1 = np.asarray(rig.T_world_cam1, np.float64)
    ref = np.linalg.solve(Tw1[None, None], world_tool_poses(18, 2, 3))
    np.testing.assert_allclose(e.tool_poses.T_cam1_tool, ref, atol=1e-12)
    # rig: exact
    assert e.rig.to_dict() == rig.to_dict()
    np.testing.assert_array_equal(np.asarray(e.rig.T_world_cam2), np.asarray(rig.T_world_cam2))
    # meta
    m = e.meta
    assert (m.task, m.objects, m.seed, m.fps, m.success) == ("push_shape", ("A", "B"), 3, 12.0, True)
    assert m.n_frames == 18 and m.duration == pytest.approx(18 / 12.0)
    assert m.format_version == ep.FORMAT_VERSION and m.extra == {"split": "train"}
    assert e.info.fps == 12.0 and e.info.size == (64, 36)


def test_real_recording_layout_loads(tmp_path):
    """A user's recording: two mp4s + rig.json, no meta, no poses."""
    d = tmp_path / "my_demo"
    d.mkdir()
    rig = small_rig(160, 90)
    video_io.write_video(d / "cam1.mp4", synthetic_frames(8, 90, 160, 1), 15.0)
    video_io.write_video(d / "cam2.mp4", synthetic_frames(8, 90, 160, 2), 15.0)
    rig.save(d / "rig.json")
    e = ep.read_episode(d)
    assert e.meta is None and e.tool_poses is None
    assert e.info.fps == 15.0 and e.info.n_frames == 8 and e.frames1.shape == (8, 90, 160, 3)
    assert ep.list_episodes(tmp_path).complete == [d]


def _write_views(d, n1, n2, size1=(64, 36), size2=(64, 36)):
    d.mkdir()
    video_io.write_video(d / "cam1.mp4", synthetic_frames(n1, size1[1], size1[0], 1), 12.0)
    video_io.write_video(d / "cam2.mp4", synthetic_frames(n2, size2[1], size2[0], 2), 12.0)
    small_rig(*size1).save(d / "rig.json")


def test_mismatched_views_raise_naming_the_file(tmp_path):
    _write_views(tmp_path / "counts", 10, 9)
    with pytest.raises(ValueError, match=r"counts/cam2\.mp4: has 9 frames.*cam1\.mp4 has 10"):
        ep.read_episode(tmp_path / "counts")
    _write_views(tmp_path / "sizes", 10, 10, size2=(80, 36))
    with pytest.raises(ValueError, match=r"sizes/cam2\.mp4: is 80x36.*64x36"):
        ep.read_episode(tmp_path / "sizes")


def test_frames_of_different_views_refused_at_write(tmp_path):
    rig = small_rig(64, 36)
    with pytest.raises(ValueError, match="same shape"):
        ep.write_episode(tmp_path / "e", synthetic_frames(5, 36, 64), synthetic_frames(4, 36, 64), rig, fps=10)
    with pytest.raises(ValueError, match="rig cam1 is 64x36"):
        ep.write_episode(tmp_path / "e", synthetic_frames(5, 90, 160), synthetic_frames(5, 90, 160), rig, fps=10)
    assert os.listdir(tmp_path) == []


def _edit_rig(path, fn):
    d = json.loads((path / "rig.json").read_text())
    fn(d)
    (path / "rig.json").write_text(json.dumps(d))


def test_broken_rig_raises_naming_the_file(make_episode):
    path = make_episode()[0]
    good = (path / "rig.json").read_text()

    (path / "rig.json").write_text(good[:-20])  # bad JSON
    with pytest.raises(ValueError, match=r"rig\.json: invalid JSON"):
        ep.read_episode(path)

    (path / "rig.json").write_text(good)
    _edit_rig(path, lambda d: d.pop("T_world_cam2"))  # missing field
    with pytest.raises(ValueError, match=r"rig\.json: T_world_cam2: missing"):
        ep.read_episode(path)

    (path / "rig.json").write_text(good)

    def shear(d):
        d["T_world_cam1"][0][1] += 0.2  # rotation no longer orthonormal

    _edit_rig(path, shear)
    with pytest.raises(ValueError, match=r"rig\.json: T_world_cam1: rotation is not orthonormal"):
        ep.read_episode(path)

    (path / "rig.json").write_text(good)
    _edit_rig(path, lambda d: d["cam2"].update(width=1280, height=720, cx=640.0, cy=360.0))
    with pytest.raises(ValueError, match=r"rig\.json: cam2: width x height is 1280x720 but cam2\.mp4 is 64x36"):
        ep.read_episode(path)

    (path / "rig.json").write_text(good)
    _edit_rig(path, lambda d: d["cam1"].pop("fx"))
    with pytest.raises(ValueError, match=r"rig\.json: cam1\.fx: missing"):
        ep.open_episode(path)
    listing = ep.list_episodes(path.parent)
    assert listing.complete == [] and "cam1.fx" in listing.incomplete[0][1]


def test_truncated_video_in_episode_raises_naming_the_file(make_episode):
    path = make_episode()[0]
    data = (path / "cam1.mp4").read_bytes()
    (path / "cam1.mp4").write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(ValueError, match=r"ep0/cam1\.mp4: truncated mp4"):
        ep.read_episode(path)


def test_bad_meta_and_poses_raise_naming_file_and_field(make_episode):
    path = make_episode(n=12)[0]
    meta = json.loads((path / "meta.json").read_text())

    def write_meta(**changes):
        d = dict(meta)
        for k, v in changes.items():
            if v is None:
                d.pop(k)
            else:
                d[k] = v
        (path / "meta.json").write_text(json.dumps(d))

    write_meta(seed=None)
    with pytest.raises(ValueError, match=r"meta\.json: seed: missing"):
        ep.open_episode(path)
    write_meta(success="yes")
    with pytest.raises(ValueError, match=r"meta\.json: success: expected true or false"):
        ep.open_episode(path)
    write_meta(objects="A")
    with pytest.raises(ValueError, match=r"meta\.json: objects: expected a list"):
        ep.open_episode(path)
    write_meta(n_frames=13, duration=13 / 12.0)
    with pytest.raises(ValueError, match=r"meta\.json: n_frames: is 13 but the videos have 12"):
        ep.open_episode(path)
    write_meta(fps=30.0, duration=12 / 30.0)
    with pytest.raises(ValueError, match=r"meta\.json: fps: is 30.0 but the videos run at 12.0"):
        ep.open_episode(path)
    write_meta(format_version=99)
    with pytest.raises(ValueError, match=r"meta\.json: format_version: unsupported"):
        ep.open_episode(path)
    write_meta()
    ep.open_episode(path)

    with np.load(path / "tool_poses.npz") as z:
        d = {k: z[k] for k in z.files}
    np.savez(path / "tool_poses.npz", **{**d, "T_world_tool": d["T_world_tool"][:-1], "T_cam1_tool": d["T_cam1_tool"][:-1]})
    with pytest.raises(ValueError, match=r"tool_poses\.npz: T_world_tool: has 11 frames, the videos have 12"):
        ep.open_episode(path)
    bad = d["T_cam1_tool"].copy()
    bad[5, 0, 0, 3] += 0.01
    np.savez(path / "tool_poses.npz", **{**d, "T_cam1_tool": bad})
    with pytest.raises(ValueError, match=r"tool_poses\.npz: T_cam1_tool: disagrees"):
        ep.open_episode(path)
    (path / "tool_poses.npz").write_bytes(b"garbage")
    with pytest.raises(ValueError, match=r"tool_poses\.npz: cannot read"):
        ep.open_episode(path)


def test_exception_inside_writer_leaves_nothing_loadable(tmp_path, monkeypatch):
    rig = small_rig(64, 36)
    f = synthetic_frames(6, 36, 64)
    calls = []
    real = video_io.Mp4Writer.write

    def failing(self, frame):
        calls.append(Path(self.path).name)
        if len(calls) == 8:  # 4 frame pairs encoded, then camera 1's 5th frame fails
            raise OSError("disk full")
        real(self, frame)

    monkeypatch.setattr(video_io.Mp4Writer, "write", failing)
    with pytest.raises(OSError, match="disk full"):
        ep.write_episode(tmp_path / "ep", f, f, rig, fps=10, task="rotation")
    assert calls[:2] == ["cam1.mp4", "cam2.mp4"] and len(calls) == 8
    assert os.listdir(tmp_path) == []  # neither the episode nor its temporary folder
    with pytest.raises(ValueError, match="does not exist"):
        ep.open_episode(tmp_path / "ep")

    # the streaming writer: an exception in the with-block drops the episode
    monkeypatch.setattr(video_io.Mp4Writer, "write", real)
    with pytest.raises(RuntimeError, match="simulation diverged"):
        with ep.EpisodeWriter(tmp_path / "ep2", rig, fps=10) as w:
            w.add(f[0], f[0])
            raise RuntimeError("simulation diverged")
    # leaving without commit drops it too; a bad commit (poses of the wrong length) as well
    with ep.EpisodeWriter(tmp_path / "ep3", rig, fps=10) as w:
        w.add(f[0], f[0])
    with ep.EpisodeWriter(tmp_path / "ep4", rig, fps=10) as w:
        w.add_many(f, f)
        poses = ep.make_tool_poses(["t"], world_tool_poses(5), rig)
        with pytest.raises(ValueError, match="tool_poses: T_world_tool: has 5 frames, the videos have 6"):
            w.commit(task="rotation", tool_poses=poses)
    assert os.listdir(tmp_path) == []
    with ep.EpisodeWriter(tmp_path / "ep5", rig, fps=10) as w:
        w.add_many(f, f)
        w.commit(task="rotation", seed=1, success=True)
    e = ep.read_episode(tmp_path / "ep5")
    assert e.meta.n_frames == 6 and psnr(e.frames1, f) > 30
    assert os.listdir(tmp_path) == ["ep5"]


def test_killed_writer_leaves_no_loadable_episode(tmp_path):
    """SIGKILL a subprocess inside write_episode, once every file is in the temporary folder
    but before the final rename (the last moment a kill can hit)."""
    ready = tmp_path / "ready"
    root = tmp_path / "out"
    root.mkdir()
    script = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(REPO / 'tests' / 'data')!r})
        from _data_helpers import small_rig, synthetic_frames
        from dreamitate_jax.data import episode as ep, video_io
        real = video_io.fsync_dir
        def slow(path):
            real(path)
            if ".tmp-" in str(path):  # the episode's temporary folder, just before the rename
                open({str(ready)!r}, "w").close()
                time.sleep(60)
        video_io.fsync_dir = slow
        f = synthetic_frames(6, 36, 64)
        ep.write_episode({str(root / 'ep_000')!r}, f, f, small_rig(64, 36), fps=10, task="sweeping",
                         success=True)
    """)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, env=env)
    try:
        t0 = time.time()
        while not ready.exists():
            assert proc.poll() is None, "writer exited early"
            assert time.time() - t0 < 60, "writer never got going"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert not (root / "ep_000").exists()
    leftovers = os.listdir(root)
    assert len(leftovers) == 1 and leftovers[0].startswith("ep_000.tmp-")
    tmp = root / leftovers[0]
    # it really was at the end: every file is there, complete
    assert sorted(os.listdir(tmp)) == ["cam1.mp4", "cam2.mp4", "meta.json", "rig.json"]
    listing = ep.list_episodes(root)
    assert listing.complete == []
    assert listing.incomplete[0][0] == tmp and "interrupted" in listing.incomplete[0][1]
    assert ep.remove_stale_tmp(root) == [tmp]
    assert os.listdir(root) == []


def test_list_episodes_and_overwrite(make_episode, tmp_path):
    root = tmp_path / "root"
    root.mkdir()
    a = make_episode("ep_a", root=root)[0]
    b = make_episode("ep_b", root=root, seed=1)[0]
    (root / "ep_c").mkdir()  # folder without files
    (root / "ep_d.tmp-xyz").mkdir()
    (root / "notes.txt").write_text("hi")
    listing = ep.list_episodes(root)
    assert listing.complete == [a, b]
    assert [p.name for p, _ in listing.incomplete] == ["ep_c", "ep_d.tmp-xyz"]
    assert "missing cam1.mp4, cam2.mp4, rig.json" in listing.incomplete[0][1]
    # the validated headers come with the listing, in its order, equal to a fresh open
    assert [i.path for i in listing.infos] == [a, b]
    for i in listing.infos:
        fresh = ep.open_episode(i.path)
        assert (i.video1, i.video2, i.meta) == (fresh.video1, fresh.video2, fresh.meta)
        assert np.array_equal(i.rig.T_world_cam1, fresh.rig.T_world_cam1)
    assert ep.list_episodes(root, validate=False).infos == ()

    with pytest.raises(ValueError, match="already exists"):
        make_episode("ep_a", root=root, seed=5)
    rig = small_rig(64, 36)
    f = synthetic_frames(7, 36, 64, seed=9)
    ep.write_episode(a, f, f, rig, fps=7.0, task="scooping", seed=42, overwrite=True)
    e = ep.read_episode(a)
    assert e.meta.seed == 42 and e.meta.n_frames == 7 and e.tool_poses is None
    assert not (a / "tool_poses.npz").exists()
    assert sorted(p.name for p in root.iterdir()) == ["ep_a", "ep_b", "ep_c", "ep_d.tmp-xyz", "notes.txt"]


def test_resize_episode_is_the_clip_preprocessing(make_episode, tmp_path):
    from dreamitate_jax.data.clips import crop_resize_frames

    src, f1, f2, rig, poses = make_episode(n=8, width=128, height=72, extra={"note": "x"})
    dst = ep.resize_episode(src, tmp_path / "small", 48, 28)
    a, b = ep.read_episode(src), ep.read_episode(dst)
    assert b.info.size == (48, 28) and b.info.n_frames == 8 and b.info.fps == a.info.fps
    # the intrinsics are the paper's crop/resize of the source's; camera poses unchanged
    want = rig.crop_resize(48, 28)
    for got, exp in ((b.rig.cam1, want.cam1), (b.rig.cam2, want.cam2)):
        np.testing.assert_allclose(got.K_np(), exp.K_np(), rtol=1e-12)
    np.testing.assert_allclose(b.rig.T_world_cam1, rig.T_world_cam1, atol=1e-12)
    # the frames are the crop/resize of the source's decoded frames, up to one more mp4 encoding
    assert psnr(b.frames1, crop_resize_frames(a.frames1, 48, 28)) > 30
    assert psnr(b.frames2, crop_resize_frames(a.frames2, 48, 28)) > 30
    assert b.meta.to_dict() == a.meta.to_dict()
    np.testing.assert_array_equal(b.tool_poses.T_world_tool, a.tool_poses.T_world_tool)
    np.testing.assert_array_equal(b.tool_poses.T_cam1_tool, a.tool_poses.T_cam1_tool)
    # independent reference: an exact 2x shrink (same aspect, no crop) is cv2's INTER_AREA, with
    # fx/2 and the pixel-centre shift (c + 0.5) / 2 - 0.5 (the cv2 grid)
    src2, _, _, rig2, _ = make_episode(name="ep2", n=4, width=96, height=56)
    c = ep.read_episode(ep.resize_episode(src2, tmp_path / "half", 48, 28))
    a2 = ep.read_episode(src2)
    ref = np.stack([cv2.resize(f, (48, 28), interpolation=cv2.INTER_AREA) for f in a2.frames1])
    assert psnr(c.frames1, ref) > 30
    k0, k1 = rig2.cam1, c.rig.cam1
    np.testing.assert_allclose([k1.fx, k1.fy, k1.cx, k1.cy],
                               [k0.fx / 2, k0.fy / 2, (k0.cx + 0.5) / 2 - 0.5, (k0.cy + 0.5) / 2 - 0.5], rtol=1e-12)
    with pytest.raises(ValueError, match="only shrinks"):
        ep.resize_episode(src, tmp_path / "big", 256, 144)
    with pytest.raises(ValueError, match="exists|already"):
        ep.resize_episode(src, dst, 48, 28)
    # a rig with lens distortion is refused, and nothing is left behind
    d_rig = rig.replace(dist1=np.asarray([0.1, 0, 0, 0, 0], np.float64))
    d_src = ep.write_episode(tmp_path / "dist", f1, f2, d_rig, fps=12.0, task="push_shape")
    with pytest.raises(ValueError, match="distortion"):
        ep.resize_episode(d_src, tmp_path / "dist_small", 48, 28)
    assert not (tmp_path / "dist_small").exists()
