"""End-to-end stereo tracking on a tiny clip rendered by the independent painter renderer
(``painter.py``: numpy + cv2.fillConvexPoly), with a skin-coloured hand occluding the tool."""
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import painter  # noqa: E402

from dreamitate_jax import geometry as geo  # noqa: E402
from dreamitate_jax.camera import StereoRig  # noqa: E402
from dreamitate_jax.tracking.mesh import make_mesh  # noqa: E402
from dreamitate_jax.tracking.metrics import rotation_error_deg, translation_error_mm  # noqa: E402
from dreamitate_jax.tracking.refine import RefineConfig, super_fibonacci_rotations  # noqa: E402
from dreamitate_jax.tracking.track import TrackConfig, track_stereo_video  # noqa: E402

# the whole module compiles at full optimisation (tests/conftest.py): the tracker's clips run
# 3-6x slower at -O0; the module took 95 s at full optimisation, 127 s at -O0 (cold, 2-core CPU)
pytestmark = pytest.mark.xla_opt

W, H = 256, 150

TINY = TrackConfig(
    refine=RefineConfig(coarse_size=24, fine_size=40, n_hypotheses=96, top_k=3, coarse_iters=4, fine_iters=8,
                        tile=4096),
    coarse_faces=80, fine_faces=160, joint_iters=6, joint_top_k=2,
)


def _rig():
    r = StereoRig.paper_default().crop_resize(768, 448)
    return r.replace(cam1=r.cam1.resize(W, H), cam2=r.cam2.resize(W, H))


@pytest.fixture(scope="module")
def clip():
    rig = _rig()
    tool = painter.tool_mesh(scale=1.3)
    T_w = []
    for i in range(3):  # frame 0: empty scene; frames 1, 2: tool moving and turning
        R = geo.so3_exp(jnp.array([0.2, -0.15 + 0.05 * i, 0.5 + 0.1 * i]))  # lying almost flat, turning
        T_w.append(np.asarray(geo.make_pose(R, jnp.array([0.01 * i, -0.005 * i, 0.06])), np.float64))
    T_w = np.stack(T_w)
    out = []
    for view, (cam, Twc) in enumerate([(rig.cam1, rig.T_world_cam1), (rig.cam2, rig.T_world_cam2)]):
        bg = painter.table_background(W, H, seed=view)
        T_c = np.linalg.inv(np.asarray(Twc, np.float64))[None] @ T_w
        k = (cam.fx, cam.fy, cam.cx, cam.cy)
        frames = [bg] + [painter.render_scene(T, tool, k, W, H, bg, hand_offset=(-0.04, 0.0, 0.03))[0] for T in T_c[1:]]
        out.append((np.stack(frames), T_c))
    mesh = make_mesh(*tool)
    res = track_stereo_video(out[0][0], out[1][0], rig, mesh, config=TINY)
    return rig, mesh, out, res


@pytest.mark.slow
def test_shapes_and_empty_frame(clip):
    _, _, out, res = clip
    assert res.T_cam1_tool.shape == (3, 4, 4) and res.T_cam1_tool_view1.shape == (3, 4, 4)
    assert res.T_cam2_tool_view2.shape == (3, 4, 4) and res.score.shape == (3,) and res.valid.shape == (3,)
    assert not bool(res.valid[0])  # frame 0 is the empty scene: flagged, never passed on
    assert not np.asarray(res.found[0]).any()
    assert np.asarray(res.valid[1:]).all()
    assert np.all(np.asarray(res.score[1:]) > 0.7)


@pytest.mark.slow
def test_fused_pose_accuracy(clip):
    _, _, out, res = clip
    T_gt = jnp.asarray(out[0][1][1:], jnp.float32)
    re = np.asarray(rotation_error_deg(res.T_cam1_tool[1:], T_gt))
    te = np.asarray(translation_error_mm(res.T_cam1_tool[1:], T_gt))
    # tiny config (40 px crops, 160 faces, 256x150 images): loose bounds; the full-size
    # evaluation is experiments/tracking_accuracy.py
    assert re.max() < 4.0, re
    assert te.max() < 6.0, te


@pytest.mark.slow
def test_input_validation(clip):
    rig, mesh, out, _ = clip
    f1, f2 = out[0][0], out[1][0]
    with pytest.raises(ValueError, match="uint8"):
        track_stereo_video(f1.astype(np.float32), f2, rig, mesh, config=TINY)
    with pytest.raises(ValueError, match="differ"):
        track_stereo_video(f1, f2[:2], rig, mesh, config=TINY)
    small = rig.replace(cam1=rig.cam1.resize(128, 75))
    with pytest.raises(ValueError, match="rig.cam1"):
        track_stereo_video(f1, f2, small, mesh, config=TINY)


def test_super_fibonacci_rotations_are_near_uniform():
    R = super_fibonacci_rotations(256)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    # covering radius: every one of 2000 random rotations (scipy) has a hypothesis within 40 deg (measured 36)
    from scipy.spatial.transform import Rotation

    Q = Rotation.random(2000, random_state=0).as_matrix()
    tr = np.einsum("qij,hij->qh", Q, R)
    nearest = np.degrees(np.arccos(np.clip((tr.max(1) - 1) / 2, -1, 1)))
    assert nearest.max() < 40.0


def _random_candidates(seed, T=5, C=3):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    Tc = np.tile(np.eye(4), (T, C, 1, 1))
    Tc[..., :3, :3] = Rotation.random(T * C, random_state=seed).as_matrix().reshape(T, C, 3, 3)
    Tc[..., :3, 3] = rng.normal(size=(T, C, 3))
    return Tc, rng.uniform(0, 1, (T, C, 2)), rng.uniform(size=(T, 2)) > 0.25


def _chosen(T_sel, Tc):
    d = np.nan_to_num(np.abs(Tc - np.asarray(T_sel)[:, None]).max((-1, -2)), nan=np.inf)
    return tuple(int(i) for i in np.argmin(d, 1))


@pytest.mark.parametrize("seed", range(6))
def test_select_smooth_is_the_exhaustive_optimum(seed):
    """The Viterbi choice equals brute force over all C^T paths of the stated objective: summed
    IoU of the views that found the tool, minus weight x the z-axis angle / pi between frames
    that both saw it, written here independently with numpy."""
    import itertools

    from dreamitate_jax.tracking.track import _select, select_smooth

    Tc, iou, found = _random_candidates(seed)
    w = 0.7
    seen = found.any(-1)

    def objective(path):
        u = sum(float((iou[t, c] * found[t]).sum()) for t, c in enumerate(path))
        turn = sum(np.arccos(np.clip(Tc[t - 1, path[t - 1], :3, 2] @ Tc[t, path[t], :3, 2], -1, 1)) / np.pi
                   for t in range(1, len(path)) if seen[t - 1] and seen[t])
        return u - w * turn

    best = max(itertools.product(range(Tc.shape[1]), repeat=len(Tc)), key=objective)
    T_sel, iou_sel = select_smooth(jnp.asarray(Tc, jnp.float32), jnp.asarray(iou, jnp.float32), jnp.asarray(found), w)
    assert _chosen(T_sel, Tc) == best
    np.testing.assert_allclose(iou_sel, iou[np.arange(len(Tc)), list(best)], rtol=1e-6)
    # weight 0: the per-frame choice
    T0, _ = select_smooth(jnp.asarray(Tc, jnp.float32), jnp.asarray(iou, jnp.float32), jnp.asarray(found), 0.0)
    T1, _ = _select(jnp.asarray(Tc, jnp.float32), jnp.asarray(iou, jnp.float32), jnp.asarray(found))
    np.testing.assert_allclose(T0, T1)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_select_smooth_with_whole_rotation_turns_is_the_exhaustive_optimum(order):
    """``order`` n >= 1 charges the whole rotation's turn between frames, the least over n-fold
    turns about the tool's z axis: the Viterbi choice equals brute force over all paths, with the
    turn from scipy (magnitude of the relative rotation vector)."""
    import itertools

    from scipy.spatial.transform import Rotation

    from dreamitate_jax.tracking.track import select_smooth

    Tc, iou, found = _random_candidates(10 + order, T=5, C=3)
    # candidate 2 is candidate 1 turned about its z axis: by 360/n (a free turn) for n > 1, by
    # 1 rad for n = 1 (charged, though the z axis is the same)
    turn_z = 2 * np.pi / order if order > 1 else 1.0
    Tc[:, 2, :3, :3] = Tc[:, 1, :3, :3] @ Rotation.from_rotvec([0, 0, turn_z]).as_matrix()
    w = 0.9
    seen = found.any(-1)

    def turn(Ra, Rb):
        return min(np.linalg.norm(Rotation.from_matrix(Ra.T @ Rb @ Rotation.from_rotvec([0, 0, 2 * np.pi * k / order])
                                                       .as_matrix()).as_rotvec()) for k in range(order))

    def objective(path):
        u = sum(float((iou[t, c] * found[t]).sum()) for t, c in enumerate(path))
        cost = sum(turn(Tc[t - 1, path[t - 1], :3, :3], Tc[t, path[t], :3, :3]) / np.pi
                   for t in range(1, len(path)) if seen[t - 1] and seen[t])
        return u - w * cost

    best = max(itertools.product(range(Tc.shape[1]), repeat=len(Tc)), key=objective)
    got = select_smooth(jnp.asarray(Tc, jnp.float32), jnp.asarray(iou, jnp.float32), jnp.asarray(found), w,
                        order=order)[0]
    assert _chosen(got, Tc) == best
    if order == 1:  # not the z-axis objective's choice here (the test tells the two apart)
        z_only = select_smooth(jnp.asarray(Tc, jnp.float32), jnp.asarray(iou, jnp.float32), jnp.asarray(found), w)[0]
        assert _chosen(z_only, Tc) != best
    with pytest.raises(ValueError, match="smoothing_order"):
        TrackConfig(smoothing_order=-1)


def test_select_smooth_rejects_a_short_flip_and_never_a_non_finite_pose():
    """A flipped candidate (z axis reversed) that fits two middle frames slightly better than the
    right pose is taken frame by frame but not over the clip; a NaN candidate is never chosen."""
    from dreamitate_jax.tracking.track import _flips_about_centre, _select, select_smooth

    T = 6
    right = np.tile(np.eye(4), (T, 1, 1))
    right[:, :3, 3] = np.linspace([0, 0, 0.5], [0.1, 0, 0.5], T)
    flipped = right @ np.asarray(_flips_about_centre(np.array([0.0, 0.0, 0.09])))[0]
    # the flip turns about the centre: the centre stays, the z axis reverses
    np.testing.assert_allclose(flipped[:, :3, :3] @ [0, 0, 0.09] + flipped[:, :3, 3],
                               right[:, :3, :3] @ [0, 0, 0.09] + right[:, :3, 3], atol=1e-6)
    np.testing.assert_allclose(flipped[:, :3, 2], -right[:, :3, 2], atol=1e-6)
    bad = np.full_like(right, np.nan)
    Tc = np.stack([right, flipped, bad], 1)
    iou = np.zeros((T, 3, 2)) + 0.80
    iou[:, 1] = 0.75
    iou[2:4, 1] = 0.83  # the flip wins frames 2 and 3 by 0.06 summed over the views, loses the rest
    iou[:, 2] = 0.99  # the NaN candidate "scores" best everywhere
    found = np.ones((T, 2), bool)
    args = (jnp.asarray(Tc, jnp.float32), jnp.asarray(iou, jnp.float32), jnp.asarray(found))
    assert _chosen(_select(*args)[0], Tc) == (0, 0, 1, 1, 0, 0)
    assert _chosen(select_smooth(*args, 0.5)[0], Tc) == (0,) * T
    # the flip over the whole second half, clearly better there, is kept: one turn costs 0.5
    iou[:, 1] = 0.60
    iou[3:, 1] = 0.95
    args = (jnp.asarray(Tc, jnp.float32), jnp.asarray(iou, jnp.float32), jnp.asarray(found))
    assert _chosen(select_smooth(*args, 0.5)[0], Tc) == (0, 0, 0, 1, 1, 1)
    # a frame with no detection in either view breaks the link: no turn is charged across it
    found[3] = False
    iou[3:, 1] = 0.82
    args = (jnp.asarray(Tc, jnp.float32), jnp.asarray(iou, jnp.float32), jnp.asarray(found))
    path = _chosen(select_smooth(*args, 0.5)[0], Tc)
    assert path[:3] == (0, 0, 0) and path[4:] == (1, 1), path


def test_box_centre_triangulates_the_boxes_like_opencv():
    """The sweeps move a propagated pose by how far the stereo box centre moved: that centre is
    the point both boxes' centres are projections of. Reference: cv2.triangulatePoints on the
    two boxes' centres with the rig's projection matrices; a box missing in a view is not usable."""
    import cv2

    from dreamitate_jax.tracking.refine import make_view_obs
    from dreamitate_jax.tracking.track import _box_centre

    rig = _rig()
    T_c1_c2 = np.asarray(rig.T_cam1_cam2, np.float64)
    p1 = np.array([0.03, -0.02, 0.55])  # camera 1
    p2 = np.linalg.inv(T_c1_c2)[:3] @ np.append(p1, 1.0)
    obs = []
    for cam, p in ((rig.cam1, p1), (rig.cam2, p2)):
        u, v = cam.fx * p[0] / p[2] + cam.cx, cam.fy * p[1] / p[2] + cam.cy
        z = np.zeros((4, 4), bool)
        obs.append(make_view_obs(z, z, np.zeros((4, 4, 3), np.uint8), np.array([u - 7, v - 3, u + 7, v + 3]), True,
                                 np.array([cam.fx, cam.fy, cam.cx, cam.cy])))
    p, ok = _box_centre(obs[0], obs[1], jnp.asarray(T_c1_c2, jnp.float32))
    K = [np.array([[c.fx, 0, c.cx], [0, c.fy, c.cy], [0, 0, 1.0]]) for c in (rig.cam1, rig.cam2)]
    P1, P2 = K[0] @ np.eye(4)[:3], K[1] @ np.linalg.inv(T_c1_c2)[:3]
    c = [0.5 * (o.bbox[:2] + o.bbox[2:]) for o in obs]
    X = cv2.triangulatePoints(P1, P2, np.asarray(c[0], np.float64)[:, None], np.asarray(c[1], np.float64)[:, None])
    assert bool(ok)
    np.testing.assert_allclose(np.asarray(p), X[:3, 0] / X[3, 0], atol=1e-4)
    np.testing.assert_allclose(np.asarray(p), p1, atol=1e-4)
    lost = obs[1]._replace(found=jnp.asarray(False))
    assert not bool(_box_centre(obs[0], lost, jnp.asarray(T_c1_c2, jnp.float32))[1])


@pytest.mark.parametrize("tool", ["pusher", "scooper", "brush", "gripper_left"])
def test_contour_edge_budget_covers_the_tools_seen_anywhere(tool):
    """The edge budget the tracker sets per mesh (from the rotation hypotheses seen at two fixed
    distances) covers the active contour edges at random poses across the paper rig's image,
    near and far, for each tool at both face budgets of the small-frame settings; and it is
    well below all the edges (what makes it pay)."""
    import jax

    from dreamitate_jax.sim import tools
    from dreamitate_jax.tracking.mesh import decimate, load_mesh
    from dreamitate_jax.tracking.raster import contour_edge_count
    from dreamitate_jax.tracking.track import contour_edge_budget

    rng = np.random.default_rng(3)
    mesh = load_mesh(tools.tool_mesh_path(tool), "m")
    meshes = (decimate(mesh, 100), decimate(mesh, 200))
    k = contour_edge_budget(meshes, jnp.asarray(super_fibonacci_rotations(256)), 2.0)
    cam = StereoRig.paper_default().crop_resize(192, 112).cam1
    K = np.array([cam.fx, cam.fy, cam.cx, cam.cy], np.float32)
    q = rng.normal(size=(500, 4))
    R = geo.quat_to_matrix(jnp.asarray(q / np.linalg.norm(q, axis=1, keepdims=True), jnp.float32))
    z = rng.uniform(0.3, 1.2, 500)
    t = np.stack([rng.uniform(-0.4, 0.4, 500) * z, rng.uniform(-0.3, 0.3, 500) * z, z], -1)
    Ts = jax.vmap(geo.make_pose)(R, jnp.asarray(t, jnp.float32))
    count = jax.jit(lambda m: jnp.max(jax.vmap(lambda T: contour_edge_count(m, T, K))(Ts)))
    worst = max(int(count(m)) for m in meshes)
    assert worst <= k < max(int(m.edge_faces.shape[0]) for m in meshes) // 2, (worst, k)


def _mujoco_views(tool, rig, T_world_tool):
    """MuJoCo's renders (camera 1, camera 2) of ``tool``'s MJCF body (primitives, the lining as
    visual geoms: independent of the CAD mesh and of our rasteriser) at ``T_world_tool`` over a
    dark table, and the empty scene's."""
    import mujoco
    from scipy.spatial.transform import Rotation

    from dreamitate_jax.sim.render import Renderer, camera_xml, visual_xml
    from dreamitate_jax.sim.tools import tool_body_xml

    xml = f"""<mujoco>{visual_xml(rig.cam1.width, rig.cam1.height)}<worldbody>
      <light pos="0.2 -0.4 1.6" dir="-0.1 0.25 -1" diffuse="0.7 0.7 0.7"/>
      <geom type="plane" size="0.8 0.8 0.01" rgba="0.05 0.05 0.05 1"/>{camera_xml(rig)}
      <body name="tool" mocap="true" pos="0 0 -1">{tool_body_xml(tool)}</body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    out = []
    with Renderer(model, rig.cam1.width, rig.cam1.height) as r:
        for T in (None, T_world_tool):
            if T is not None:
                data.mocap_pos[0] = T[:3, 3]
                data.mocap_quat[0] = Rotation.from_matrix(T[:3, :3]).as_quat()[[3, 0, 1, 2]]
            mujoco.mj_forward(model, data)
            out.append([r.render(data, c, depth=False, seg=False)["rgb"] for c in ("cam1", "cam2")])
    return out[1], out[0]


def test_colour_tells_the_two_tone_scooper_from_its_turned_copy(tmp_path):
    """The two-tone scooper (its cup lined in blue) at the small models' size with the cup opening
    towards camera 1, rendered by MuJoCo: turned half a revolution about the handle it fits the
    silhouettes almost as well, but not the colours (the lining faces away). The candidates'
    colour cost (``TrackConfig.color_select``) is far lower for the truth, the selection with it
    picks the truth even when the turned copy is listed first with equal IoU (which the IoU
    alone keeps), and so does the colour part of the LM residual (``RefineConfig.color_weight``)."""
    from dataclasses import replace

    from dreamitate_jax.policy import dreamitate as dp
    from dreamitate_jax.sim import tools
    from dreamitate_jax.tracking import refine as rf
    from dreamitate_jax.tracking.mesh import load_mesh
    from dreamitate_jax.tracking.track import _select, _turns_about_z, candidate_color_costs, track_inputs

    Wm, Hm = 192, 112
    rig = StereoRig.paper_default().crop_resize(Wm, Hm)
    spec = tools.two_tone_scooper()
    mesh = load_mesh([p for p in tools.export_tool_meshes(tmp_path, names=[spec]) if p.suffix == ".obj"][0], "m")
    assert len(np.unique(np.asarray(mesh.face_colors), axis=0)) == 2  # green and the lining's blue
    # camera 1: the handle (tool z) across the image, the cup's opening (tool +x) towards the camera
    R = np.stack([[0.0, 0.35, -0.94], [1.0, 0.0, 0.0], [0.0, -0.94, -0.35]], 1)
    R, r = np.linalg.qr(R)
    R = R * np.sign(np.diag(r))
    T1 = np.eye(4)
    T1[:3, :3], T1[:3, 3] = R, [-0.02, 0.0, 0.62] - R @ np.array([0.0, 0.0, 0.12])
    (f1, f2), (b1, b2) = _mujoco_views(spec, rig, np.asarray(rig.T_world_cam1, np.float64) @ T1)
    cfg = dp.default_track_config(Wm, Hm, spec)
    assert cfg.color_select > 0 and dp.default_track_config(Wm, Hm, "scooper").color_select == 0
    _, mesh_f, obs, _, _, cfg = track_inputs(f1[None], f2[None], rig, mesh, dp.tool_rgb(spec), cfg, b1, b2)
    o1, o2 = (jax.tree.map(lambda x: x[k, 0], obs) for k in (0, 1))
    assert bool(o1.found) and bool(o2.found)
    assert float(jnp.sum(o1.cmask - o1.mask)) > 20  # the lining is seen in camera 1, as accent
    T_true = jnp.asarray(T1, jnp.float32)
    T_turn = T_true @ jnp.asarray(_turns_about_z([180.0])[0])
    cands = jnp.stack([T_turn, T_true])
    T_c2_c1 = jnp.asarray(np.linalg.inv(np.asarray(rig.T_cam1_cam2, np.float64)), jnp.float32)
    cost = np.asarray(candidate_color_costs(cands, rf.chroma_mesh(mesh_f), o1, o2, T_c2_c1, cfg))
    print("colour costs (turned, true):", cost)
    assert cost[1] < 0.5 * cost[0], cost
    found = jnp.ones((1, 2), bool)
    iou = jnp.full((1, 2, 2), 0.7)
    assert np.allclose(_select(cands[None], iou, found)[0][0], T_turn)  # IoU alone: a tie, the first
    picked = _select(cands[None], iou, found, penalty=cfg.color_select * jnp.asarray(cost)[None])[0][0]
    np.testing.assert_allclose(picked, T_true)
    rc = replace(cfg.refine, color_weight=1.0)
    S = rc.fine_size
    co = rf.crop_obs(o1, rf.view_crop(o1, T_true, mesh_f, S, rc.crop_margin), S, True)
    col = [float(jnp.sum(rf.residuals(T, mesh_f, o1.cam, co, 0.5, rc, S)[S * S:] ** 2)) for T in (T_true, T_turn)]
    assert col[0] < 0.5 * col[1], col


def test_a_tool_leaving_the_image_is_fitted_to_what_is_seen():
    """A tool 46% of whose vertices lie beyond the image's right edge (painted by the
    independent renderer), against the same tool in full view: the pixels outside the image
    carry no evidence, so the true pose scores as well as in full view and the refinement from a
    4 mm / 3 deg start comes back as close. (While those pixels counted as background, the true
    pose of the cut view scored 0.43 and refinement ended 71 mm off, pulling the tool into the
    image; at 768x448, frames with the tool partly out of view were tracked 50-160 deg off:
    experiments/RESULTS.md.)"""
    from dreamitate_jax.tracking.refine import crop_obs, iou_score, make_view_obs, refine_from, view_crop

    W, H = 160, 120
    cam = np.array([300.0, 300.0, 79.5, 59.5], np.float32)
    tool = painter.tool_mesh()
    mesh = make_mesh(*tool)
    cfg = RefineConfig(fine_size=64, fine_iters=8)
    S = cfg.fine_size
    R = geo.so3_exp(jnp.array([0.35, -0.25, 0.4]))
    got = {}
    for x in (0.0, 0.075):  # in full view; cut by the right edge
        T = np.asarray(geo.make_pose(R, jnp.array([x, 0.0, 0.35])), np.float64)
        out = np.mean(painter.project(painter.transform(T, tool[0]), cam)[:, 0] >= W)
        img, (cov,) = painter.render_scene(T, tool, cam, W, H, painter.table_background(W, H), with_hand=False)
        mask = cov > 0.5
        ys, xs = np.nonzero(mask)
        bbox = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float32)
        obs = make_view_obs(mask, np.zeros_like(mask), img, bbox, np.array(True), cam)
        Tj = jnp.asarray(T, jnp.float32)
        crop = view_crop(obs, Tj, mesh, S, cfg.crop_margin)
        iou = float(iou_score(Tj, mesh, obs.cam, crop_obs(obs, crop, S, False), cfg, S))
        T0 = geo.make_pose(geo.so3_exp(jnp.array([0.03, -0.03, 0.03])) @ Tj[:3, :3], Tj[:3, 3] + jnp.array([0.004, 0.0, 0.0]))
        T_ref, score = refine_from(T0, mesh, obs, cfg)
        got[x] = dict(out=out, reach=float(crop.x0 + S * crop.scale), iou=iou, score=float(score),
                      te=float(translation_error_mm(T_ref[None], Tj[None])[0]),
                      re=float(rotation_error_deg(T_ref[None], Tj[None])[0]))
    full, cut = got[0.0], got[0.075]
    assert full["out"] == 0.0 or full["out"] < 0.05, full  # (a corner of the handle may touch the edge)
    assert 0.3 < cut["out"] < 0.6 and cut["reach"] > W, cut  # the crop reaches past the edge
    # measured: IoU 0.878 / 0.874, score 0.878 / 0.871, 1.5 / 0.9 mm, 1.5 / 1.4 deg (full / cut)
    assert cut["iou"] > full["iou"] - 0.02 and cut["score"] > full["score"] - 0.02, got
    assert full["te"] < 2.0 and full["re"] < 2.0, full
    assert cut["te"] < 2.0 and cut["re"] < 2.0, cut
