"""camera.py against OpenCV (projectPoints, resize, stereoCalibrate) and the rig file's validation."""
import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dreamitate_jax import geometry as geo
from dreamitate_jax.camera import Intrinsics, StereoRig, center_crop_box, crop_resize_image


def _points_in_front(rng, n, T_world_cam):
    p_cam = np.stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-0.2, 0.2, n), rng.uniform(0.4, 1.5, n)], -1)
    return p_cam, (T_world_cam[:3, :3] @ p_cam.T).T + T_world_cam[:3, 3]


def test_project_vs_cv2():
    rng = np.random.default_rng(0)
    rig = StereoRig.paper_default()
    for view in (1, 2):
        T_wc = np.asarray(rig.T_world_cam(view), np.float64)
        _, p_world = _points_in_front(rng, 1000, T_wc)
        T_cw = np.linalg.inv(T_wc)
        rvec, _ = cv2.Rodrigues(T_cw[:3, :3])
        ref, _ = cv2.projectPoints(p_world, rvec, T_cw[:3, 3], rig.intrinsics(view).K_np(), None)
        ours = np.asarray(rig.project(p_world, view))
        np.testing.assert_allclose(ours, ref[:, 0], atol=2e-3)  # float32 pixels
    intr = Intrinsics(600.0, 610.0, 330.5, 241.0, 640, 480)
    p_cam, _ = _points_in_front(rng, 1000, np.eye(4))
    ref, _ = cv2.projectPoints(p_cam, np.zeros(3), np.zeros(3), intr.K_np(), None)
    np.testing.assert_allclose(np.asarray(intr.project(p_cam)), ref[:, 0], atol=1e-3)


def test_unproject_and_rays():
    rng = np.random.default_rng(1)
    intr = Intrinsics(910.0, 905.0, 641.0, 359.0, 1280, 720)
    p_cam, _ = _points_in_front(rng, 500, np.eye(4))
    uv = np.asarray(intr.project(p_cam))
    np.testing.assert_allclose(np.asarray(intr.unproject(uv, p_cam[:, 2])), p_cam, atol=1e-5)
    rays = np.asarray(intr.pixel_rays(uv))
    np.testing.assert_allclose(rays, p_cam / np.linalg.norm(p_cam, axis=1, keepdims=True), atol=1e-6)
    np.testing.assert_allclose(np.asarray(intr.K), intr.K_np(), atol=0)


def test_center_crop_box_paper():
    assert center_crop_box(1280, 720, 768, 448) == (23, 0, 1234, 720)
    assert center_crop_box(720, 1280, 448, 768) == (0, 23, 720, 1234)
    assert center_crop_box(768, 448, 768, 448) == (0, 0, 768, 448)


def _render_blobs(uv, size, sigma=2.5):
    w, h = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.zeros((h, w), np.float64)
    for u, v in uv:
        img += np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma**2))
    return img


def _centroids(img, uv_guess, r=7):
    out = []
    for u, v in uv_guess:
        x0, y0 = int(round(u)), int(round(v))
        win = img[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1]
        yy, xx = np.mgrid[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1]
        out.append([(win * xx).sum() / win.sum(), (win * yy).sum() / win.sum()])
    return np.array(out)


@pytest.mark.parametrize("interp", [cv2.INTER_AREA, cv2.INTER_LINEAR])
def test_crop_resize_keeps_projected_pixel(interp):
    """A 3D point's projection lands on the same image content after cv2's crop + resize."""
    rng = np.random.default_rng(2)
    rig = StereoRig.paper_default()
    intr = rig.cam1
    T_wc = np.asarray(rig.T_world_cam1, np.float64)
    p_cam = np.stack([rng.uniform(-0.25, 0.25, 12), rng.uniform(-0.15, 0.15, 12), rng.uniform(0.7, 1.0, 12)], -1)
    uv = np.asarray(intr.project(p_cam), np.float64)
    img = (255 * np.clip(_render_blobs(uv, (1280, 720)), 0, 1)).astype(np.uint8)
    img = np.repeat(img[..., None], 3, -1)  # a real 8-bit RGB image
    for size in [(768, 448), (192, 112)]:
        small = crop_resize_image(img, *size, interpolation=interp)
        assert small.shape == (size[1], size[0], 3)
        intr_s = intr.crop_resize(*size)
        uv_s = np.asarray(intr_s.project(p_cam), np.float64)
        found = _centroids(small[..., 0].astype(np.float64), uv_s, r=max(3, int(7 * size[0] / 768)))
        err = np.abs(found - uv_s).max()
        assert err < 0.06 * 1280 / size[0] * 0.25 + 0.03, (size, err)
        # and the rig-level helper agrees with the per-camera one
        np.testing.assert_allclose(np.asarray(rig.crop_resize(*size).cam1.K), np.asarray(intr_s.K), atol=1e-4)


def test_crop_resize_formula():
    intr = Intrinsics(910.0, 910.0, 640.0, 360.0, 1280, 720)
    s = intr.crop_resize(768, 448)
    sx, sy = 768 / 1234, 448 / 720
    assert (s.width, s.height) == (768, 448)
    np.testing.assert_allclose([s.fx, s.fy], [910 * sx, 910 * sy])
    np.testing.assert_allclose([s.cx, s.cy], [(640 - 23 + 0.5) * sx - 0.5, (360 + 0.5) * sy - 0.5])


def test_paper_default_geometry():
    rig = StereoRig.paper_default()
    assert float(rig.baseline) == pytest.approx(0.66, abs=1e-5)
    assert float(rig.axis_angle_deg) == pytest.approx(45.0, abs=1e-3)
    for v in (1, 2):
        T = np.asarray(rig.T_world_cam(v))
        assert T[2, 3] == pytest.approx(0.76, abs=1e-6)
        np.testing.assert_allclose(np.asarray(rig.project(np.zeros(3), v)), [640, 360], atol=1e-3)
        assert rig.intrinsics(v).width == 1280 and rig.intrinsics(v).height == 720


def test_json_round_trip(tmp_path):
    rig = StereoRig.from_opencv(
        np.array([[905.0, 0, 641.2], [0, 903.5, 358.7], [0, 0, 1]]), [0.01, -0.02, 0, 0, 0.001],
        np.array([[912.0, 0, 637.9], [0, 911.0, 362.1], [0, 0, 1]]), None,
        Rotation.from_rotvec([0.1, -0.7, 0.05]).as_matrix(), [0.45, 0.02, 0.21])
    path = tmp_path / "rig.json"
    rig.save(path)
    back = StereoRig.load(path)
    assert back.to_dict() == json.loads(path.read_text())
    np.testing.assert_array_equal(np.asarray(back.T_world_cam2), np.asarray(rig.T_world_cam2))
    assert back.cam1 == rig.cam1 and back.cam2 == rig.cam2 and back.dist1 == rig.dist1
    assert not list(tmp_path.glob("*.tmp"))  # atomic write leaves no temporary file


def test_from_opencv_matches_stereo_calibrate():
    """Synthetic checkerboard views -> cv2.stereoCalibrate -> from_opencv recovers the rig."""
    rig = StereoRig.paper_default()
    K = rig.cam1.K_np()
    board = np.array([[x, y, 0.0] for y in range(6) for x in range(9)], np.float64) * 0.03
    rng = np.random.default_rng(3)
    obj, img1, img2 = [], [], []
    T_w1, T_w2 = (np.asarray(rig.T_world_cam(v), np.float64) for v in (1, 2))
    for _ in range(8):
        R_b = Rotation.from_rotvec(rng.normal(size=3) * 0.25).as_matrix()
        t_b = np.array([rng.uniform(-0.1, 0.0), rng.uniform(-0.1, 0.0), rng.uniform(0.0, 0.05)])
        pw = board @ R_b.T + t_b
        views = []
        for T in (T_w1, T_w2):
            Tcw = np.linalg.inv(T)
            rv, _ = cv2.Rodrigues(Tcw[:3, :3])
            views.append(cv2.projectPoints(pw, rv, Tcw[:3, 3], K, None)[0].astype(np.float32))
        obj.append(board.astype(np.float32))
        img1.append(views[0])
        img2.append(views[1])
    ret = cv2.stereoCalibrate(obj, img1, img2, K.copy(), np.zeros(5), K.copy(), np.zeros(5), (1280, 720),
                              flags=cv2.CALIB_FIX_INTRINSIC)
    R, T = ret[5], ret[6]
    got = StereoRig.from_opencv(K, ret[2], K, ret[4], R, T, (1280, 720), T_world_cam1=T_w1)
    np.testing.assert_allclose(np.asarray(got.T_world_cam2), T_w2, atol=1e-4)
    got_mm = StereoRig.from_opencv(K, None, K, None, R, T * 1000.0, (1280, 720), T_world_cam1=T_w1, units="mm")
    np.testing.assert_allclose(np.asarray(got_mm.T_world_cam2), T_w2, atol=1e-4)
    # camera 1 at the origin by default
    default = StereoRig.from_opencv(K, None, K, None, R, T)
    np.testing.assert_allclose(np.asarray(default.T_world_cam1), np.eye(4), atol=1e-7)
    np.testing.assert_allclose(np.asarray(default.T_cam1_cam2), np.linalg.inv(T_w1) @ T_w2, atol=1e-4)


def _mutations():
    bad_R = np.eye(4)
    bad_R[:3, :3] = [[1, 0.1, 0], [0, 1, 0], [0, 0, 1]]
    refl = np.diag([1.0, 1.0, -1.0, 1.0])
    last = np.eye(4)
    last[3] = [0, 0, 1, 1]
    yield "cam1.fx", lambda d: d["cam1"].__setitem__("fx", -910.0)
    yield "cam2.fy", lambda d: d["cam2"].__setitem__("fy", 0.0)
    yield "cam1.cx", lambda d: d["cam1"].__setitem__("cx", 1500.0)
    yield "cam2.cy", lambda d: d["cam2"].__setitem__("cy", -3.0)
    yield "cam1.width", lambda d: d["cam1"].__setitem__("width", 12.5)
    yield "cam2.height", lambda d: d["cam2"].pop("height")
    yield "cam1.fx", lambda d: d["cam1"].__setitem__("fx", float("nan"))
    yield "cam1.fy", lambda d: d["cam1"].__setitem__("fy", "910")
    yield "cam1.dist", lambda d: d["cam1"].__setitem__("dist", [0.1, 0.2, 0.3])
    yield "T_world_cam1", lambda d: d.__setitem__("T_world_cam1", bad_R.tolist())
    yield "T_world_cam2", lambda d: d.__setitem__("T_world_cam2", refl.tolist())
    yield "T_world_cam1", lambda d: d.__setitem__("T_world_cam1", last.tolist())
    yield "T_world_cam2", lambda d: d.__setitem__("T_world_cam2", np.eye(3).tolist())
    yield "T_world_cam1", lambda d: d["T_world_cam1"][0].__setitem__(3, float("inf"))
    yield "T_world_cam2", lambda d: d["T_world_cam2"][1].__setitem__(0, "x")
    yield "cam2", lambda d: d.pop("cam2")
    yield "version", lambda d: d.__setitem__("version", 7)


@pytest.mark.parametrize("field,mutate", list(_mutations()), ids=[f"{f}-{i}" for i, (f, _) in enumerate(_mutations())])
def test_invalid_rig_fields(tmp_path, field, mutate):
    d = StereoRig.paper_default().to_dict()
    mutate(d)
    path = tmp_path / "rig.json"
    path.write_text(json.dumps(d))
    with pytest.raises(ValueError) as e:
        StereoRig.load(path)
    msg = str(e.value)
    assert str(path) in msg, msg
    assert field.split(".")[0] in msg and field.split(".")[-1] in msg, msg


def test_broken_and_missing_files(tmp_path):
    p = tmp_path / "rig.json"
    p.write_text('{"cam1": {"fx": 1,,}')
    with pytest.raises(ValueError, match="invalid JSON") as e:
        StereoRig.load(p)
    assert str(p) in str(e.value)
    with pytest.raises(ValueError, match="cannot read"):
        StereoRig.load(tmp_path / "nope.json")
    p.write_text("[1, 2]")
    with pytest.raises(ValueError, match="JSON object"):
        StereoRig.load(p)


def test_cli_rig(tmp_path, capsys):
    from dreamitate_jax.cli import main

    path = tmp_path / "rig.json"
    assert main(["rig", "default", "--out", str(path)]) == 0
    assert main(["rig", "show", str(path)]) == 0
    out = json.loads(capsys.readouterr().out.split("\n", 1)[1])
    assert out["baseline_m"] == pytest.approx(0.66, abs=1e-4)
    d = json.loads(path.read_text())
    d["cam1"]["fx"] = -1
    path.write_text(json.dumps(d))
    assert main(["rig", "show", str(path)]) == 2
    assert "cam1.fx" in capsys.readouterr().err


def test_atomic_write_npz_round_trip_and_failure_leaves_old_file(tmp_path, monkeypatch):
    import os

    from dreamitate_jax.camera import atomic_write_npz

    p = tmp_path / "a.npz"
    atomic_write_npz(p, x=np.arange(4), y=np.eye(2, dtype=np.float32))
    with np.load(p) as z:
        np.testing.assert_array_equal(z["x"], np.arange(4))
        assert z["y"].dtype == np.float32
    def broken_replace(*a):
        raise OSError("disk gone")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk gone"):
        atomic_write_npz(p, x=np.zeros(9))  # the rename fails: the old file stays whole
    monkeypatch.undo()
    with np.load(p) as z:
        np.testing.assert_array_equal(z["x"], np.arange(4))
    assert sorted(f.name for f in tmp_path.iterdir()) == ["a.npz"]


@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_atomic_writes_have_the_modes_of_plain_writes(tmp_path, umask):
    """Files and folders written through a temporary sibling get the mode ``open`` / ``mkdir``
    would give them under the umask (mkstemp / mkdtemp make them private: 0600 / 0700)."""
    import os
    import stat

    from dreamitate_jax.camera import _umask, atomic_write_bytes, atomic_write_folder
    from dreamitate_jax.data.episode import write_episode
    from dreamitate_jax.data.video_io import write_video
    from dreamitate_jax.video.weights import save_safetensors

    old = os.umask(umask)
    try:
        assert _umask() == umask
        mode = lambda p: stat.S_IMODE(os.stat(p).st_mode)
        atomic_write_bytes(tmp_path / "a.bin", b"x")
        atomic_write_folder(tmp_path / "pack", lambda d: (d / "f.txt").write_text("y"))
        frames = np.zeros((3, 16, 16, 3), np.uint8)
        write_video(tmp_path / "v.mp4", frames, fps=6.0)
        save_safetensors({"w": np.zeros(3, np.float32)}, tmp_path / "w.safetensors")
        write_episode(tmp_path / "ep", frames, frames, StereoRig.paper_default().crop_resize(16, 16), fps=6.0)
        (tmp_path / "plain.txt").write_text("z")
        os.mkdir(tmp_path / "plain_dir")
        f_mode, d_mode = mode(tmp_path / "plain.txt"), mode(tmp_path / "plain_dir")
        assert (f_mode, d_mode) == (0o666 & ~umask, 0o777 & ~umask)
        for f in ("a.bin", "pack/f.txt", "v.mp4", "w.safetensors"):
            assert mode(tmp_path / f) == f_mode, f
        for d in ("pack", "ep"):
            assert mode(tmp_path / d) == d_mode, d
    finally:
        os.umask(old)
