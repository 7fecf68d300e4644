"""Push-shape: object sets, JAX silhouettes vs MuJoCo's renderer, metrics, and the scripted
push succeeds where a perturbed one fails (C MuJoCo physics)."""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from dreamitate_jax.sim import execute as ex
from dreamitate_jax.sim import render
from dreamitate_jax.sim.tasks import push_shape as ps


def test_object_sets():
    assert len(ps.TRAIN_SHAPES) == 26 and "".join(ps.TRAIN_SHAPES) == "ABCDEFGHIJKLMNOPQRSTUVWXYZ"
    assert len(ps.TEST_SHAPES) == 8 and not set(ps.TRAIN_SHAPES) & set(ps.TEST_SHAPES)
    for split, pool in (("train", ps.TRAIN_SHAPES), ("test", ps.TEST_SHAPES)):
        for i in range(3):
            sc = ps.make_scene(jax.random.PRNGKey(i), split)
            assert sc.meta["shape"] in pool
    with pytest.raises(ValueError, match="split"):
        ps.make_scene(jax.random.PRNGKey(0), "val")
    with pytest.raises(ValueError, match="shape"):
        ps.make_scene(jax.random.PRNGKey(0), "test", shape="A")
    # symmetry orders from the footprints (H: 2-fold, hexagon: 6, square / cross: 4, F: none)
    assert [ps.symmetry_order(s) for s in ("H", "hexagon", "square", "cross", "F")] == [2, 6, 4, 4, 1]


@pytest.mark.parametrize("seed,split", [(3, "train"), (5, "test")])
def test_silhouette_matches_rendered_segmentation(seed, split):
    sc = ps.make_scene(jax.random.PRNGKey(seed), split)
    m = sc.compile()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    with render.Renderer(m) as r:
        seg = r.render(d, "cam1", rgb=False, depth=False, seg=True)["seg"]
    ids = [m.geom(f"shape_box{i}").id for i in range(ps.MAX_BOXES)]
    full = np.isin(seg, ids).astype(np.float32)
    ref = full.reshape(180, 4, 320, 4).mean((1, 3)) > 0.5
    q = d.qpos[m.jnt_qposadr[m.joint("shape_free").id]:][:7]
    pose = ps.object_pose(jnp.asarray(q, jnp.float32))
    np.testing.assert_allclose(np.asarray(pose), sc.meta["start"][:2].tolist() + [sc.meta["start"][2]], atol=1e-4)
    mask = np.asarray(ps.silhouette(sc.meta["boxes"], pose, sc.rig, 1, stride=4)) > 0.5
    inter, union = (mask & ref).sum(), (mask | ref).sum()
    assert ref.sum() > 100
    assert inter / union > 0.93


def test_metrics_analytic():
    rig = ps.make_scene(jax.random.PRNGKey(0), "train").rig
    b = ps.shape_boxes("F")
    t = jnp.array([0.02, -0.01, 0.3])
    m = ps.metric(b, t, t, 1, rig)
    assert float(m["iou"]) == 1.0 and float(m["rot_err_deg"]) == 0.0
    far = ps.metric(b, t + jnp.array([0.3, 0.0, math.radians(60)]), t, 1, rig)
    assert float(far["iou"]) == 0.0
    np.testing.assert_allclose(float(far["rot_err_deg"]), 60.0, atol=1e-3)
    hexb = ps.shape_boxes("hexagon")
    h = ps.metric(hexb, t.at[2].add(math.radians(60)), t, 6, rig)
    assert float(h["rot_err_deg"]) < 1e-3 and float(h["iou"]) > 0.97
    i4, r4 = ps.best_of(jnp.array([[0.2, 0.7, 0.5, 0.1]]), jnp.array([[5.0, 9.0, 1.0, 2.0]]))
    assert abs(float(i4[0]) - 0.7) < 1e-6 and float(r4[0]) == 9.0


def test_expert_push_succeeds_and_perturbed_fails():
    sc = ps.make_scene(jax.random.PRNGKey(0), "test")
    m = sc.compile()
    h = ex.arm_handles(m, sc)
    traj = ps.expert_trajectory(sc.meta)
    adr = m.jnt_qposadr[m.joint("shape_free").id]

    def score(tr):
        d = ex.initial_data(m, h)
        q, sols = ex.execute_c(m, d, h, tr[None])
        assert bool(np.all(sols[0].reachable))
        pose = ps.object_pose(jnp.asarray(q[-1][adr:adr + 7], jnp.float32))
        return {k: float(v) for k, v in ps.metric(sc.meta["boxes"], pose, jnp.asarray(sc.meta["target"]),
                                                   sc.meta["symmetry"], sc.rig).items()}

    good = score(traj)
    bad_traj = traj.copy()
    n = np.array([-np.sin(sc.meta["start"][2]), np.cos(sc.meta["start"][2])])
    bad_traj[:, :2, 3] += 0.15 * n  # the same push, 15 cm to the side: misses the shape
    bad = score(bad_traj)
    start = ps.metric(sc.meta["boxes"], jnp.asarray(sc.meta["start"]), jnp.asarray(sc.meta["target"]),
                      sc.meta["symmetry"], sc.rig)
    assert good["iou"] > 0.6 and good["rot_err_deg"] < 20
    assert bad["iou"] < 0.35 and bad["iou"] < good["iou"] - 0.3
    assert float(start["iou"]) < 0.35


def test_target_overlay_blends_grey_inside_the_opencv_hull():
    """The goal overlay: 50 % grey exactly where the square's box projects (reference: OpenCV's
    convex hull fill of the 8 projected corners -- a single box is convex), untouched elsewhere."""
    import cv2

    from dreamitate_jax.camera import StereoRig

    rig = StereoRig.paper_default().crop_resize(384, 224)
    boxes = ps.shape_boxes("square")
    pose = np.array([0.03, -0.02, 0.4])
    img = np.full((2, 224, 384, 3), 40, np.uint8)  # a 2-frame "video"
    for view in (1, 2):
        out = ps.target_overlay(img, boxes, pose, rig, view)
        L, W = boxes[0, 2], boxes[0, 3]
        c, s = np.cos(pose[2]), np.sin(pose[2])
        pts = np.array([[pose[0] + c * x - s * y, pose[1] + s * x + c * y, z]
                        for x in (-L / 2 + boxes[0, 0], L / 2 + boxes[0, 0]) for y in (-W / 2 + boxes[0, 1], W / 2 + boxes[0, 1])
                        for z in (0.0, ps.THICKNESS)])
        uv = np.asarray(rig.project(pts, view), np.float32)
        hull = cv2.convexHull(uv)
        got = out[0, ..., 0] != 40
        # signed distance of every pixel centre to the hull (OpenCV), > 0 inside
        vv, uu = np.mgrid[0:224, 0:384]
        near = np.abs(uv[:, 1].mean() - vv) + np.abs(uv[:, 0].mean() - uu) < 60
        for v_, u_ in zip(vv[near], uu[near]):
            d = cv2.pointPolygonTest(hull, (float(u_), float(v_)), True)
            if abs(d) > 0.5:  # away from the edge the two must agree exactly
                assert got[v_, u_] == (d > 0), (view, u_, v_, d)
        assert got.sum() > 300 and not got[~near].any()
        assert np.all(out[:, got] == 84)  # round(0.5 * 40 + 0.5 * 128)
        np.testing.assert_array_equal(out[1], out[0])
    with pytest.raises(ValueError, match="must be uint8"):
        ps.target_overlay(img[0, :100], boxes, pose, rig, 1)


def test_targets_are_reachable_and_the_rest_of_the_scene_unchanged():
    # a T is pushed along its stem only: straight ahead is reachable, sideways is not
    start = np.array([0.0, 0.0, 0.0])
    fwd = dm_faces_dir("T", start)
    assert ps.target_reachable("T", start, [*(start[:2] + 0.08 * fwd), 0.0])
    side = np.array([-fwd[1], fwd[0]])
    assert not ps.target_reachable("T", start, [*(start[:2] + 0.08 * side), 0.0])
    changed = 0
    for i in range(16):
        key = jax.random.PRNGKey(i)
        split = ("train", "test")[i % 2]
        a, b = ps.make_scene(key, split), ps.make_scene(key, split, reachable_only=False)
        assert ps.target_reachable(a.meta["shape"], a.meta["start"], a.meta["target"])
        assert a.meta["shape"] == b.meta["shape"] and a.meta["rgba"] == b.meta["rgba"]
        np.testing.assert_array_equal(a.meta["start"], b.meta["start"])
        if not np.array_equal(a.meta["target"], b.meta["target"]):
            changed += 1
            assert not ps.target_reachable(b.meta["shape"], b.meta["start"], b.meta["target"])
            d = np.linalg.norm(a.meta["target"][:2] - a.meta["start"][:2])
            assert 0.0 < d <= 0.12 + 1e-9 and abs(a.meta["target"][2] - a.meta["start"][2]) <= math.pi / 6 + 1e-9
    assert changed > 0  # the check does redraw some targets


def dm_faces_dir(name, start):
    """World direction of the push on the first stable face of ``name`` at pose ``start``."""
    from dreamitate_jax.sim import demonstrator as dm

    a = dm.push_faces(np.asarray(ps.shape_boxes(name)))[0][0]
    return np.array([math.cos(start[2] + a), math.sin(start[2] + a)])
