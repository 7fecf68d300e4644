"""Human-like demonstrator: minimum-jerk profile, stable push faces, arm-free demo scenes, the
skin-coloured hand (OpenCV YCrCb), and demonstrations of all four tasks that succeed in C
MuJoCo (checked with the tasks' metrics on states recorded here), are deterministic per seed,
finish inside the clip and keep the tools above the table (rotation: both tools in contact while
the object turns; scooping: the scooper never cuts through the bowls or distractors)."""

import math

import cv2
import mujoco
import numpy as np
import pytest

from dreamitate_jax.camera import StereoRig
from dreamitate_jax.data.clips import task_spec
from dreamitate_jax.sim import demonstrator as dm
from dreamitate_jax.sim import execute as ex
from dreamitate_jax.sim import hand, render, tools
from dreamitate_jax.sim.tasks import push_shape as ps
from dreamitate_jax.sim.tasks import rotation as ro
from dreamitate_jax.sim.tasks import scooping as so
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


def test_nudges_and_twists_of_a_square():
    """The paddle-end pushes on a 90 mm square at the origin: a nudge straight along the
    offset from the opposite edge's centre; twists only where the push turns the shape the
    way the yaw error asks (torque sign), 20 / 35 mm off the centre, 4 / 8 / 12 mm long."""
    boxes = ps.shape_boxes("square")
    hull = dm._convex_hull(dm._box_corners2d(np.asarray(boxes, np.float64)))
    nd = dm._nudges(dm._nudge_contacts(hull, boxes), np.zeros(3), np.array([0.02, 0.003, 0.0]))
    assert [n[2] for n in nd] == pytest.approx([0.02, 0.01])  # the offset's projection and half of it
    alpha, _, S, _, _, kind, contact = nd[0]
    assert kind == "nudge" and abs(alpha) < 1e-9
    np.testing.assert_allclose(contact, (-0.045, 0.0), atol=1e-9)
    # the shape turned by 90 deg: the same world offset is pushed from another edge
    nd = dm._nudges(dm._nudge_contacts(hull, boxes), np.array([0.0, 0.0, math.pi / 2]), np.array([0.02, 0.003, 0.0]))
    assert len(nd) == 2 and abs(abs(nd[0][0]) - math.pi / 2) < 1e-9
    assert dm._nudges(dm._nudge_contacts(hull, boxes), np.zeros(3), np.array([0.001, 0.0, 0.0])) == []  # < 3 mm: nothing
    assert dm._nudges(dm._nudge_contacts(hull, boxes), np.zeros(3), np.array([0.1, 0.0, 0.0]))[0][2] == dm._NUDGE_MAX  # far: 4 cm of it
    # a diagonal offset no edge points along: two nudges, along +x and +y, 20 mm each
    assert dm._nudges(dm._nudge_contacts(hull, boxes), np.zeros(3), np.array([0.02, 0.02, 0.0])) == []
    pairs = dm._nudge_pairs(dm._nudge_contacts(hull, boxes), np.zeros(3), np.array([0.02, 0.02, 0.0]))
    assert len(pairs) == 2  # either order
    for pr in pairs:
        dirs = sorted(round(math.degrees(p[0])) for p in pr)
        assert dirs == [0, 90] and all(abs(p[2] - 0.02) < 1e-9 for p in pr)
    tw = dm._twists(hull, boxes, np.zeros(3), np.array([0.0, 0.0, math.radians(10)]), 4)
    assert len(tw) == 4 * 2 * 3
    for alpha, _, S, _, _, _, (qx, qy) in tw:
        u = (math.cos(alpha), math.sin(alpha))
        assert qx * u[1] - qy * u[0] > 0 and S in (0.004, 0.008, 0.012)  # counter-clockwise torque
        assert abs(abs(qx * u[1] - qy * u[0]) - 0.02) < 1e-9 or abs(abs(qx * u[1] - qy * u[0]) - 0.035) < 1e-9
    assert dm._twists(hull, boxes, np.zeros(3), np.array([0.0, 0.0, math.radians(1)]), 4) == []
    # the foresight's top-down IoU: the square moved by 1 cm overlaps (90 - 10) / (90 + 10)
    P, inside = dm._footprint_points(boxes)
    iou = dm._footprint_iou(P[inside], boxes, np.zeros(3), np.array([0.01, 0.0, 0.0]))
    assert abs(iou - 0.8) < 0.02 and dm._footprint_iou(P[inside], boxes, np.zeros(3), np.array([0, 0, math.pi / 2])) > 0.99


@pytest.mark.parametrize("bend_deg, pushable", [(6.0, True), (40.0, False)])
def test_nudge_at_a_blunt_hull_corner(bend_deg, pushable):
    """The centroid's foot at the very end of a hull edge: the paddle's 20 mm end pushes there
    where the hull is nearly flat (it bends on by less than 15 deg), not at a sharp corner. The
    hull of a 90 mm square whose bottom side is flat up to x = 0 (right below the centroid) and
    rises by ``bend_deg`` from there."""
    boxes = ps.shape_boxes("square")
    k = 0.045 * math.tan(math.radians(bend_deg))
    hull = np.array([[-0.045, -0.045], [0.0, -0.045], [0.045, -0.045 + k], [0.045, 0.045], [-0.045, 0.045]])
    up = [q for a, q in dm._nudge_contacts(hull, boxes) if abs(math.degrees(a) - 90) < 0.5]
    assert bool(up) == pushable
    if pushable:
        np.testing.assert_allclose(up[0], (0.0, -0.045), atol=1e-9)


def test_push_foresight_leaves_the_world_untouched():
    """Imagining a push plays it in a scratch copy: the real state is unchanged, and imagining
    no push gives the error of the shape where it rests."""
    sc = ps.make_scene(dm.scene_key(3), "train")
    m = dm.demo_model("push_shape", sc)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    demo = dm._PushShapeDemo(m, sc, np.random.default_rng(0), 1.9)
    before = (d.qpos.copy(), d.qvel.copy(), d.mocap_pos.copy(), d.time)
    cur = demo.pose(d)
    plans = dm._plan_pushes(cur, sc.meta["target"], demo.faces, demo.sym, demo.rng, 2)
    e_push = demo._imagine(d, plans[0][1], 0.12)
    e_none = demo._imagine(d, [], 0.12)
    after = (d.qpos, d.qvel, d.mocap_pos, d.time)
    for a, b in zip(before, after):
        np.testing.assert_array_equal(a, b)
    assert abs(e_none - demo._error(cur)) < 0.2 and e_push < e_none


def test_push_foresight_only_chooses_what_fits_the_time_left():
    """Foresight plays a candidate as the runner will execute it: with too little of the step
    left for any push (a later push needs 0.6 s of transfer and approach) it chooses to stop;
    with 0.9 s left it chooses a push whose first part the runner can fit (``_part_push``
    shortens a long one to the time left, at the fastest speed)."""
    sc = ps.make_scene(dm.scene_key(3), "train")
    m = dm.demo_model("push_shape", sc)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    demo = dm._PushShapeDemo(m, sc, np.random.default_rng(0), 1.9)
    demo.lookahead, demo.n_steps, demo.step = 4, 3, 1
    cur = demo.pose(d)
    plans = dm._plan_pushes(cur, sc.meta["target"], demo.faces, demo.sym, demo.rng, 1)
    costs = np.array([p[0] for p in plans])
    assert demo._choose_imagined(d, plans, costs, 0.3, False, True) == []
    assert demo._choose_imagined(d, plans, costs, 0.3, False, False) is None
    long_push = max(plans, key=lambda p: p[1][0][2])[1][0]  # 90 mm on this scene: too long for 0.9 s
    assert demo._fit_speed([long_push], 0.9, False) is None
    part = demo._part_push(long_push, 0.9, False)
    assert part[2] < long_push[2] and demo._fit_speed([part], 0.9, False) is not None
    got = demo._choose_imagined(d, plans, costs, 0.9, False, True)
    assert got != [] and demo._fit_speed(got[:1], 0.9, False) is not None


def test_demo_scene_has_no_arm_and_a_mocap_tool():
    sc = ps.make_scene(dm.scene_key(3), "train")
    m = mujoco.MjModel.from_xml_string(dm.demo_scene_xml(sc))
    assert m.nu == 0 and m.nmocap == 2
    assert all(m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE for j in range(m.njnt))  # only the shape's free joint
    assert m.body_mocapid[m.body("demo_tool").id] >= 0
    with pytest.raises(ValueError, match="unknown task"):
        dm.run_demonstration("juggling", 0)
    # bimanual rotation: two tools, two hands, no arm
    sc = ro.make_scene(dm.scene_key(3), "train")
    m = mujoco.MjModel.from_xml_string(dm.demo_scene_xml(sc))
    assert m.nu == 0 and m.nmocap == 4 and m.njnt == 1
    assert dm.tool_body_names(sc) == ("demo_tool_left", "demo_tool_right")
    assert m.geom("demo_left_tool_col0").id != m.geom("demo_right_tool_col0").id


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
    T = res.T_world_tool if res.T_world_tool.ndim == 4 else res.T_world_tool[:, None]
    k = int(math.ceil((spec.covered_s - 0.1) * res.fps))  # the demonstrator's motion budget
    for j in range(T.shape[1]):
        p = T[1:, j, :3, 3]  # frame 0: tool parked out of view
        v = np.linalg.norm(np.diff(p, axis=0), axis=1) * res.fps
        assert v.max() < 0.8  # m/s: a quick hand, no jumps (a teleport of 5 cm between frames is 1.5 m/s)
        # still after the clip's covered time (the motion is inside what the video model sees)
        # (only tremor is left: the tool stays within 3 mm of where it stopped)
        rest = p[k - 1:]
        assert len(rest) >= 2
        assert np.abs(rest - rest.mean(0)).max() < 0.003, rest
        assert np.allclose(T[0, j, :3, 3], dm.PARK_POS + [0.4 * j, 0, 0])
    # every tool point stays above the table (the tools' lowest points, tool frame)
    for j, mnt in enumerate(res.scene.arms):
        pts = np.c_[np.asarray(tools.tool_spec(mnt.tool).tip_points), np.ones(len(tools.tool_spec(mnt.tool).tip_points))]
        z = np.einsum("tij,kj->tki", T[1:, j], pts)[..., 2]
        assert z.min() > 0.001, (mnt.tool, z.min())
        assert T[1:, j, 2, 3].min() > 0.03  # and the mount (the hand holds the shaft above it)


@pytest.mark.parametrize("seed", [1, 7])
def test_push_shape_demonstration_succeeds(seed):
    res = dm.run_demonstration("push_shape", seed, "train")
    assert res.success, res.metrics
    # independent check of the metric: the shape's final pose from MuJoCo against the target
    assert res.metrics["pos_err_m"] < 0.006 and res.metrics["rot_err_deg"] < 5
    _check_smooth_and_in_clip("push_shape", res)


def test_push_shape_demonstration_on_a_given_scene_pushes_to_its_target():
    """``run_demonstration(scene=...)`` demonstrates on the caller's scene: seed 1's scene with
    its target moved to another reachable pose (the goal baseline's wrong target) ends at the new
    target, which the result's metrics score; a scene of another task is refused."""
    import dataclasses

    seed = 1
    sc = ps.make_scene(dm.scene_key(seed), "train")
    start, target = np.asarray(sc.meta["start"]), np.asarray(sc.meta["target"])
    rng = np.random.default_rng(3)
    for _ in range(64):
        new = ps._draw_target(rng, start)
        if np.linalg.norm(new[:2] - target[:2]) > 0.05 and ps.target_reachable(sc.meta["shape"], start, new):
            break
    else:
        pytest.fail("no reachable target 5 cm from the scene's own")
    moved = dataclasses.replace(sc, meta=dict(sc.meta, target=new))
    last = {}

    def on_frame(m, d, i):
        adr = m.jnt_qposadr[m.joint("shape_free").id]
        last["xy"] = d.qpos[adr:adr + 2].copy()

    res = dm.run_demonstration("push_shape", seed, "train", scene=moved, on_frame=on_frame)
    assert np.allclose(res.scene.meta["target"], new)
    assert res.success and res.metrics["pos_err_m"] < 0.006, res.metrics
    # independent of the demonstrator's metric: MuJoCo's last recorded shape position
    assert np.linalg.norm(last["xy"] - new[:2]) < 0.01
    assert np.linalg.norm(last["xy"] - target[:2]) > 0.04
    with pytest.raises(ValueError, match="sweeping"):
        dm.run_demonstration("push_shape", seed, "train", scene=dataclasses.replace(sc, task="sweeping"))


def _max_turn_per_frame_deg(res):
    T = res.T_world_tool[1:]
    R = np.einsum("tji,tjk->tik", T[:-1, :3, :3], T[1:, :3, :3])
    return float(np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))).max())


@pytest.mark.parametrize("seed,split", [(0, "train"), (3, "test")])
def test_sweeping_demonstration_succeeds(seed, split):
    res = dm.run_demonstration("sweeping", seed, split)
    assert res.success, res.metrics
    assert res.metrics["min_dist_m"] <= sw.SUCCESS_RADIUS
    assert res.metrics["choices"]["route"] in ("straight", "left", "right")
    _check_smooth_and_in_clip("sweeping", res)
    # the brush turns smoothly, the lift included (it starts from the steered pose: seed 0's
    # lift once snapped back 34 deg in one 30-fps frame)
    assert _max_turn_per_frame_deg(res) < 8.0


@pytest.mark.parametrize("seed", [1915600865, 408751236])
def test_sweeping_steers_a_drifting_bean_back_onto_its_route(seed):
    # episode_seed(0, 1) and (0, 15): with the brush face held along the route, the bean rolled
    # off on a turn (1) or drifted sideways and stopped 50.2 mm from the target (15); steering
    # the face towards the route ahead of the bean (and a turn-radius speed cap) brings it in
    res = dm.run_demonstration("sweeping", seed, "train")
    assert res.success and res.metrics["min_dist_m"] < 0.035, res.metrics
    _check_smooth_and_in_clip("sweeping", res)
    assert _max_turn_per_frame_deg(res) < 8.0


def test_sweep_speed_cap_follows_the_turn_radius():
    # a straight route keeps the mean-speed cap; a quarter circle of radius r caps the peak
    # lateral acceleration v^2 / r at the bean's limit
    t = np.linspace(0, 1, 200)
    line = np.c_[0.2 * t, 0 * t]
    s_line = np.r_[0, np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))]
    assert dm._sweep_v_curve(line, s_line) == dm._SWEEP_MEAN_V_MAX
    r = 0.05
    arc = r * np.c_[np.cos(t * np.pi / 2), np.sin(t * np.pi / 2)]
    s_arc = np.r_[0, np.cumsum(np.linalg.norm(np.diff(arc, axis=0), axis=1))]
    v = dm._sweep_v_curve(arc, s_arc)
    np.testing.assert_allclose((v * 1.7) ** 2 / r, dm._SWEEP_A_LAT, rtol=0.02)


def test_convex_hull_matches_scipy():
    from scipy.spatial import ConvexHull

    for name in ps.TRAIN_SHAPES + ps.TEST_SHAPES:
        pts = dm._box_corners2d(ps.shape_boxes(name))
        ours, ref = dm._convex_hull(pts), ConvexHull(pts)
        area = 0.5 * np.sum(ours[:, 0] * np.roll(ours[:, 1], -1) - ours[:, 1] * np.roll(ours[:, 0], -1))
        assert area > 0  # counter-clockwise
        np.testing.assert_allclose(area, ref.volume, rtol=1e-9)
        assert sorted(map(tuple, np.round(ours, 9))) == sorted(map(tuple, np.round(pts[ref.vertices], 9)))


def _recorder(names_a, names_b):
    """on_frame hook recording, per frame, the object yaw and each tool's contact with it, with
    execute.contact_c (an implementation independent of the demonstrator's own check)."""
    rec = dict(yaw=[], contact=[])

    def on_frame(m, d, i):
        adr = m.jnt_qposadr[m.joint("object_free").id]
        rec["yaw"].append(float(ps.yaw_from_quat(d.qpos[adr + 3:adr + 7])))
        obj = [g for g in range(m.ngeom) if m.geom(g).name.startswith("object")]
        rec["contact"].append([ex.contact_c(m, d, [m.geom(n).id], obj) for n in names_a + names_b])

    return rec, on_frame


@pytest.mark.parametrize("seed,split", [(0, "train"), (5, "test")])
def test_rotation_demonstration_turns_with_both_tools_in_contact(seed, split):
    rec, on_frame = _recorder(["demo_left_tool_col0"], ["demo_right_tool_col0"])
    res = dm.run_demonstration("rotation", seed, split, on_frame=on_frame)
    assert res.success, res.metrics
    assert res.T_world_tool.shape == (res.n_frames, 2, 4, 4)
    yaw = np.array(rec["yaw"])
    con = np.array(rec["contact"])
    met = ro.metric(yaw, con[1:, 0], con[1:, 1])  # the task's metric on the recorded frames
    assert bool(met["success"]) and bool(met["kept_contact"]) and float(met["turn_deg"]) >= ro.MIN_TURN_DEG
    assert con.all(axis=1).sum() >= 5  # both pads on the object for a real stretch of frames
    # the object turned with the pads: its turn matches the tools' turn (yaw of tool x)
    tx = res.T_world_tool[1:, 0, :2, 0]
    tool_turn = np.degrees(np.ptp(np.unwrap(np.arctan2(tx[:, 1], tx[:, 0]))))
    assert abs(float(met["turn_deg"]) - tool_turn) < 6.0, (float(met["turn_deg"]), tool_turn)
    assert 30.0 - 1.0 <= tool_turn <= 60.0 + 1.0
    _check_smooth_and_in_clip("rotation", res)


def test_demonstrations_are_deterministic_per_seed():
    a = dm.run_demonstration("rotation", 4, "train")
    b = dm.run_demonstration("rotation", 4, "train")
    np.testing.assert_array_equal(a.T_world_tool, b.T_world_tool)
    assert a.metrics == b.metrics
    c = dm.run_demonstration("rotation", 6, "train")
    assert not np.array_equal(a.T_world_tool, c.T_world_tool)


def _static_geoms(m):
    return [g for g in range(m.ngeom) if m.geom(g).name.startswith(("bowl_", "distractor"))]


@pytest.mark.parametrize("seed,split", [(1, "train"), (2, "test")])
def test_scooping_demonstration_pours_beans_into_the_empty_bowl(seed, split):
    state = {}

    def on_frame(m, d, i):
        if "tool" not in state:
            state["tool"] = [g for g in range(m.ngeom) if m.geom(g).name.startswith("demo_tool_col")]
            state["static"] = _static_geoms(m)
            state["adr"] = [m.jnt_qposadr[m.joint(f"particle{k}_free").id] for k in range(so.N_PARTICLES)]
            state["min_d"] = np.inf
        fromto = np.zeros(6)
        for g1 in state["tool"]:  # the scooper never cuts into a bowl or a distractor
            for g2 in state["static"]:
                state["min_d"] = min(state["min_d"], mujoco.mj_geomDistance(m, d, g1, g2, 0.01, fromto))
        state["p"] = np.array([d.qpos[a:a + 3] for a in state["adr"]])

    res = dm.run_demonstration("scooping", seed, split, on_frame=on_frame)
    assert res.success, res.metrics
    meta = res.scene.meta
    p = state["p"]  # the beans at the last frame, checked with plain geometry
    r = np.linalg.norm(p[:, :2] - meta["empty"], axis=1)
    inside = (r < meta["r_empty"]) & (p[:, 2] < meta["h_empty"] + 0.006 + so.PARTICLE_R)
    assert inside.sum() >= 1 and inside.sum() == int(so.metric(p, meta)["n_transferred"])
    assert state["min_d"] > -0.001, state["min_d"]
    assert res.metrics["choices"]["route"] in so.ROUTES
    lo, hi = so.HEADING_RANGE
    assert lo - 1e-9 <= math.radians(res.metrics["choices"]["heading_deg"]) <= hi + 1e-9
    _check_smooth_and_in_clip("scooping", res)


def test_multi_step_push_shape_episode():
    """steps=3: each 2-s window starts with the tool out of view and ends with it still; the
    shape, left short of the target by the first step (IoU 0.76 with one step on this scene),
    reaches it in the second; the recording stops at that window's end."""
    state = {}

    def on_frame(m, d, i):
        adr = m.jnt_qposadr[m.joint("shape_free").id]
        state["pose"] = np.asarray(ps.object_pose(d.qpos[adr:adr + 7]))

    one = dm.run_demonstration("push_shape", 4, "train")
    res = dm.run_demonstration("push_shape", 4, "train", cfg=dm.DemoConfig(steps=3), on_frame=on_frame)
    assert not one.success and res.success, (one.metrics, res.metrics)
    w = int(round(task_spec("push_shape").clip_duration_s * res.fps))
    assert res.n_frames % w == 0 and res.n_frames // w == 2 == len({c["step"] for c in res.metrics["choices"]})
    meta = res.scene.meta
    met = ps.metric(np.asarray(meta["boxes"], np.float32), state["pose"].astype(np.float32),
                    np.asarray(meta["target"], np.float32), int(meta["symmetry"]), res.scene.rig)
    assert float(met["iou"]) >= dm.PUSH_SUCCESS_IOU and float(met["rot_err_deg"]) <= dm.PUSH_SUCCESS_ROT_DEG
    k_end = int(math.ceil((task_spec("push_shape").covered_s - 0.1) * res.fps))
    for k in range(res.n_frames // w):
        win = res.T_world_tool[k * w:(k + 1) * w]
        assert np.allclose(win[0, :3, 3], dm.PARK_POS)  # a clip's frame 0: the scene alone
        p = win[1:, :3, 3]
        assert np.linalg.norm(np.diff(p, axis=0), axis=1).max() * res.fps < 0.8
        rest = p[k_end - 1:]
        assert np.abs(rest - rest.mean(0)).max() < 0.003
