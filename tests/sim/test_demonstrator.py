"""Human-like demonstrator: minimum-jerk profile, stable push faces, arm-free demo scenes, the
skin-coloured hand (OpenCV YCrCb), and scripted demonstrations that succeed in C MuJoCo."""

import math

import cv2
import mujoco
import numpy as np
import pytest

from dreamitate_jax.camera import StereoRig
from dreamitate_jax.data.clips import task_spec
from dreamitate_jax.sim import demonstrator as dm
from dreamitate_jax.sim import hand, render
from dreamitate_jax.sim.tasks import push_shape as ps
from dreamitate_jax.sim.tasks import sweeping as sw


def test_min_jerk_profile_analytic():
    t = np.linspace(0, 1, 10001)
    s = dm.min_jerk(t)
    v = np.gradient(s, t)
    a = np.gradient(v, t)
    assert s[0] == 0 and s[-1] == 1 and abs(dm.min_jerk(0.5) - 0.5) < 1e-12
    assert abs(v[0]) < 1e-3 and abs(v[-1]) < 1e-3 and abs(a[1]) < 1e-2 and abs(a[-2]) < 1e-2
    assert abs(v.max() - 1.875) < 1e-3  # peak speed of 10t^3 - 15t^4 + 6t^5 is 15/8


def test_push_faces_of_square_and_L():
    faces = sorted(dm.push_faces(ps.shape_boxes("square")))
    # a 90 mm square: four faces 45 mm from the centre, push directions every 90 deg
    assert len(faces) == 4
    np.testing.assert_allclose([f[1] for f in faces], 0.045, atol=1e-9)
    np.testing.assert_allclose([f[2] for f in faces], 0.0, atol=1e-12)  # paddle centred
    ang = np.sort(np.mod(np.degrees([f[0] for f in faces]), 360))
    np.testing.assert_allclose(ang, [0, 90, 180, 270], atol=1e-6)
    # L (strokes along +x and +y from the corner): its hull's hypotenuse bridges the open side,
    # where a paddle touches only the two stroke ends -- not a stable face; the two outer faces
    # are (pushed along +y from the bottom stroke, along +x from the left stroke)
    faces = dm.push_faces(ps.shape_boxes("L"))
    assert sorted(round(np.degrees(f[0])) for f in faces) == [0, 90]


def test_demo_scene_has_no_arm_and_a_mocap_tool():
    sc = ps.make_scene(dm.scene_key(3), "train")
    m = mujoco.MjModel.from_xml_string(dm.demo_scene_xml(sc))
    assert m.nu == 0 and m.nmocap == 2
    assert all(m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE for j in range(m.njnt))  # only the shape's free joint
    assert m.body_mocapid[m.body("demo_tool").id] >= 0
    with pytest.raises(ValueError, match="no demonstrator"):
        dm.run_demonstration("scooping", 0)


def test_hand_is_skin_coloured_in_rendered_frames():
    _, cr, cb = hand.skin_ycrcb(hand.SKIN_RGB)
    rgb8 = np.uint8(np.round(np.array(hand.SKIN_RGB) * 255))[None, None]
    ycc = cv2.cvtColor(rgb8, cv2.COLOR_RGB2YCrCb)[0, 0]  # OpenCV as the reference formula
    assert abs(ycc[1] - cr) <= 1 and abs(ycc[2] - cb) <= 1
    rig = StereoRig.paper_default().crop_resize(384, 224)
    sc = ps.make_scene(dm.scene_key(1), "train", rig=rig)
    m = mujoco.MjModel.from_xml_string(dm.demo_scene_xml(sc))
    d = mujoco.MjData(m)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.0, -0.02, 0.25]
    H = hand.hand_pose(T)
    for body, P in (("demo_tool", T), ("hand", H)):
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, P[:3, :3].reshape(-1))
        mid = m.body_mocapid[m.body(body).id]
        d.mocap_pos[mid], d.mocap_quat[mid] = P[:3, 3], q
    mujoco.mj_forward(m, d)
    hand_geoms = {g for g in range(m.ngeom) if m.geom_bodyid[g] == m.body("hand").id}
    with render.Renderer(m, 384, 224) as r:
        for cam in ("cam1", "cam2"):
            out = r.render(d, cam, depth=False)
            sel = np.isin(out["seg"], list(hand_geoms))
            assert sel.sum() > 300, cam  # the hand and forearm are in view
            ycc = cv2.cvtColor(out["rgb"], cv2.COLOR_RGB2YCrCb)[sel]
            skin = (ycc[:, 1] >= 133) & (ycc[:, 1] <= 173) & (ycc[:, 2] >= 77) & (ycc[:, 2] <= 127)
            assert skin.mean() > 0.9, (cam, skin.mean())


def _check_smooth_and_in_clip(task, res):
    spec = task_spec(task)
    p = res.T_world_tool[1:, :3, 3]  # frame 0: tool parked out of view
    v = np.linalg.norm(np.diff(p, axis=0), axis=1) * res.fps
    assert v.max() < 0.8  # m/s: a quick hand, no jumps (a teleport of 5 cm between frames is 1.5 m/s)
    # still after the clip's covered time (the motion is inside what the video model sees)
    # (only tremor is left: the tool stays within 3 mm of where it stopped)
    k = int(math.ceil((spec.covered_s - 0.1) * res.fps))  # the demonstrator's motion budget
    rest = p[k - 1:]
    assert len(rest) >= 2
    assert np.abs(rest - rest.mean(0)).max() < 0.003, rest
    assert np.allclose(res.T_world_tool[0, :3, 3], dm.PARK_POS)


@pytest.mark.parametrize("seed", [1, 7])
def test_push_shape_demonstration_succeeds(seed):
    res = dm.run_demonstration("push_shape", seed, "train")
    assert res.success, res.metrics
    # independent check of the metric: the shape's final pose from MuJoCo against the target
    assert res.metrics["pos_err_m"] < 0.006 and res.metrics["rot_err_deg"] < 5
    _check_smooth_and_in_clip("push_shape", res)


@pytest.mark.parametrize("seed,split", [(0, "train"), (3, "test")])
def test_sweeping_demonstration_succeeds(seed, split):
    res = dm.run_demonstration("sweeping", seed, split)
    assert res.success, res.metrics
    assert res.metrics["min_dist_m"] <= sw.SUCCESS_RADIUS
    assert res.metrics["choices"]["route"] in ("straight", "left", "right")
    _check_smooth_and_in_clip("sweeping", res)


def test_convex_hull_matches_scipy():
    from scipy.spatial import ConvexHull

    for name in ps.TRAIN_SHAPES + ps.TEST_SHAPES:
        pts = dm._box_corners2d(ps.shape_boxes(name))
        ours, ref = dm._convex_hull(pts), ConvexHull(pts)
        area = 0.5 * np.sum(ours[:, 0] * np.roll(ours[:, 1], -1) - ours[:, 1] * np.roll(ours[:, 0], -1))
        assert area > 0  # counter-clockwise
        np.testing.assert_allclose(area, ref.volume, rtol=1e-9)
        assert sorted(map(tuple, np.round(ours, 9))) == sorted(map(tuple, np.round(pts[ref.vertices], 9)))
