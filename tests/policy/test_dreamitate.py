"""The Dreamitate policy's pure steps (analytic cases) and the policy end to end on a known-good
video of the tool rendered by MuJoCo along a true push: tracked and executed, scored against
executing the true trajectory directly with C MuJoCo; ``dreamitate track`` on that same video
recovering the true poses; and the pusher's heading in another scene's oracle dream (the same
tracker program, compiled once for the file). (The tiny random model whose video cannot be
tracked -- plan flagged, never executed -- is ``test_dreamitate_random_model.py``, a file of
its own so that pytest-xdist's ``--dist loadfile`` runs it on another worker than the
known-good fixture.)"""
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dreamitate_jax.camera import StereoRig
from dreamitate_jax.policy import dreamitate as dp

# the tracker runs here: compiled at full optimisation (tests/conftest.py)
pytestmark = pytest.mark.xla_opt


# ----------------------------------------------------------------------------- pure steps


def test_camera_to_world_analytic():
    # camera 1 1 m above the world origin looking straight down: x_cam = x_world, y_cam = -y_world
    T_wc = np.eye(4)
    T_wc[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T_wc[:3, 3] = [0.0, 0.0, 1.0]
    T_ct = np.eye(4)
    T_ct[:3, 3] = [0.1, 0.2, 0.7]  # 0.7 m in front of the camera, rotated like the camera
    T = np.asarray(dp.camera_to_world(T_ct, T_wc))
    np.testing.assert_allclose(T[:3, 3], [0.1, -0.2, 0.3], atol=1e-6)
    np.testing.assert_allclose(T[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-6)
    # a tool mounted 5 cm out along the flange z: the flange sits 5 cm behind the tool frame
    # along the tool's z (which points down here), i.e. 5 cm higher
    off = np.eye(4)
    off[:3, 3] = [0.0, 0.0, 0.05]
    F = np.asarray(dp.camera_to_world(T_ct, T_wc, off))
    np.testing.assert_allclose(F[:3, 3], [0.1, -0.2, 0.35], atol=1e-6)
    # batched (T, 4, 4), against the plain matrix product in float64
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation

    Ts = np.tile(np.eye(4), (5, 1, 1))
    Ts[:, :3, :3] = Rotation.random(5, random_state=1).as_matrix()
    Ts[:, :3, 3] = rng.normal(size=(5, 3))
    np.testing.assert_allclose(np.asarray(dp.camera_to_world(Ts, T_wc)), T_wc[None] @ Ts, atol=1e-5)


def test_unpack_stereo_layout():
    v = np.zeros((25, 2, 2, 3), np.uint8)
    v[:, 0, 0, 0] = np.arange(25)
    f1, f2 = dp.unpack_stereo(v, 13)
    assert f1.shape == f2.shape == (12, 2, 2, 3)
    assert f1[:, 0, 0, 0].tolist() == list(range(1, 13))
    assert f2[:, 0, 0, 0].tolist() == list(range(13, 25))
    with pytest.raises(ValueError, match="25 frames"):
        dp.unpack_stereo(v[:24], 13)


def _line(n=12, z=0.2):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = np.diag([1.0, -1.0, -1.0])  # tool z down
    T[:, 0, 3] = np.linspace(0.0, 0.11, n)  # 10 mm per frame
    T[:, 2, 3] = z
    return T


def test_check_plan_flags():
    cfg = dp.PolicyConfig()
    tips = [(0.0, 0.0, 0.18)]  # tool point 18 cm along the tool z (pointing down)
    ok = np.ones(12, bool)
    assert dp.check_plan(_line(), ok, cfg, tips) == (True, "")
    few = ok.copy()
    few[:5] = False  # 7 of 12 < min_valid 8
    chk = dp.check_plan(_line(), few, cfg, tips)
    assert not chk.usable and "7 of 12" in chk.reason
    bad = _line()
    bad[4, 0, 3] = np.nan
    assert "non-finite" in dp.check_plan(bad, ok, cfg, tips).reason
    jump = _line()
    jump[6:, 1, 3] += 0.2  # 20 cm sideways between frames 6 and 7 (1-based)
    chk = dp.check_plan(jump, ok, cfg, tips)
    assert not chk.usable and "jump" in chk.reason and "frames 6 and 7" in chk.reason
    # a gap of invalid frames divides the jump: 20 cm over 4 frames = 50 mm/frame is plausible
    gap = ok.copy()
    gap[5:8] = False
    jump2 = _line()
    jump2[8:, 1, 3] += 0.2
    assert dp.check_plan(jump2, gap, cfg, tips).usable
    spin = _line()
    rz = lambda a: np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    spin[6:, :3, :3] = rz(math.radians(120)) @ spin[6:, :3, :3]  # 120 deg in one frame
    assert "deg/frame" in dp.check_plan(spin, ok, cfg, tips).reason
    regrip = _line()  # a quick re-grip between two pushes (the demonstrator's: up to 65 deg)
    regrip[6:, :3, :3] = rz(math.radians(70)) @ regrip[6:, :3, :3]
    assert dp.check_plan(regrip, ok, cfg, tips).usable
    # tool point at z = 0.2 - 0.18 = 0.02 (fine); at 0.14 - 0.18 = -0.04 (below the table)
    low = _line(z=0.14)
    chk = dp.check_plan(low, ok, cfg, tips)
    assert not chk.usable and "below the table" in chk.reason and "-40 mm" in chk.reason


def test_reject_outliers_drops_single_frames_not_runs():
    cfg = dp.PolicyConfig()
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])  # 180 deg about the tool axis
    T = _line()
    ok = np.ones(12, bool)
    assert dp.reject_outliers(T, ok, cfg).all()
    one = T.copy()
    one[5] = one[5] @ flip
    v = dp.reject_outliers(one, ok, cfg)
    assert v.tolist() == [i != 5 for i in range(12)]
    assert not dp.check_plan(one, ok, cfg).usable and dp.check_plan(one, v, cfg).usable
    np.testing.assert_allclose(dp.fill_invalid(one, v)[5, :3, 3], T[5, :3, 3], atol=1e-12)  # filled between 4 and 6
    ends = T.copy()
    ends[0] = ends[0] @ flip
    ends[11, 1, 3] += 0.3  # 30 cm off, in the last frame
    assert dp.reject_outliers(ends, ok, cfg).tolist() == [False] + [True] * 10 + [False]
    run = T.copy()
    run[8:] = run[8:] @ flip  # the last four frames turned: a run, not an outlier
    assert dp.reject_outliers(run, ok, cfg).all() and not dp.check_plan(run, ok, cfg).usable
    gap = ok.copy()
    gap[4] = False  # neighbours are the nearest *valid* frames, the limits per frame of the gap
    far = T.copy()
    far[5, 1, 3] += 0.3  # 150 mm/frame from frame 3, 300 from frame 6
    assert dp.reject_outliers(far, gap, cfg).tolist() == [i not in (4, 5) for i in range(12)]
    assert dp.reject_outliers(one, gap, cfg).tolist() == gap.tolist()  # 180 deg over 2 frames: 90 deg/frame, plausible


def test_fill_invalid_interpolates():
    T = _line()
    valid = np.ones(12, bool)
    valid[[0, 4, 5, 11]] = False
    broken = T.copy()
    broken[~valid, :3, 3] = 9.0
    F = dp.fill_invalid(broken, valid)
    # frames 4, 5 lie on the straight line between 3 and 6: exact linear interpolation
    np.testing.assert_allclose(F[4:6, :3, 3], T[4:6, :3, 3], atol=1e-12)
    np.testing.assert_allclose(F[0, :3, 3], T[1, :3, 3])  # held from the first valid frame
    np.testing.assert_allclose(F[11, :3, 3], T[10, :3, 3])  # held from the last valid one
    np.testing.assert_allclose(F[valid], T[valid])
    # with a lift: untracked first frames come down onto the first tracked pose from above,
    # untracked last frames go up from the last one
    first = np.ones(12, bool)
    first[:3] = False
    first[10:] = False
    L = dp.fill_invalid(T, first, lift=0.06)
    np.testing.assert_allclose(L[:3, 2, 3], T[3, 2, 3] + 0.06 * np.array([3, 2, 1]) / 3)
    np.testing.assert_allclose(L[:3, :2, 3], np.broadcast_to(T[3, :2, 3], (3, 2)))
    np.testing.assert_allclose(L[10:, 2, 3], T[9, 2, 3] + 0.06 * np.array([1, 2]) / 2)


def test_symmetry_unwrap_and_the_tools_symmetry():
    T = _line()
    flip = np.diag([-1.0, -1.0, 1.0])  # 180 deg about the tool z
    F = T.copy()
    F[[2, 5, 6, 9], :3, :3] = F[[2, 5, 6, 9], :3, :3] @ flip
    valid = np.ones(12, bool)
    cfg = dp.PolicyConfig()
    assert "deg/frame" in dp.check_plan(F, valid, cfg).reason  # the flips look like jumps
    U = dp.unwrap_symmetry(F, valid, dp.symmetry_rotations("pusher"))
    np.testing.assert_allclose(U, T, atol=1e-12)
    assert dp.check_plan(U, valid, cfg).usable
    np.testing.assert_allclose(dp.unwrap_symmetry(F, valid, dp.symmetry_rotations("scooper")), F)
    # the claimed symmetry holds for the CAD meshes (trimesh, nearest vertex after the turn)
    import trimesh
    from scipy.spatial import cKDTree

    from dreamitate_jax.sim import tools

    for name in ("pusher", "brush"):
        v = np.asarray(trimesh.load(tools.tool_mesh_path(name), force="mesh").vertices)
        d, _ = cKDTree(v).query(v @ flip.T)
        assert d.max() < 1e-6, (name, d.max())
    v = np.asarray(trimesh.load(tools.tool_mesh_path("scooper"), force="mesh").vertices)
    assert cKDTree(v).query(v @ flip.T)[0].max() > 1e-3  # the scooper is not symmetric


# ----------------------------------------------------------------------------- end to end


def test_policy_config_validation():
    with pytest.raises(ValueError, match="split"):
        dp.PolicyConfig(num_frames=25, split=10)
    with pytest.raises(ValueError, match="min_valid"):
        dp.PolicyConfig(min_valid=13)



def test_generate_pads_to_power_of_two_batches():
    """Padded, every call to ``generate_fn`` has a power of two rows (at most ``max_batch``) and
    each clip still comes back in its place (a clip here encodes its key); unpadded, the last
    call has the remainder."""
    W, H, T = 16, 8, 25
    shapes = []

    def generate_fn(im1, im2, keys):
        shapes.append(len(keys))
        v = np.zeros((len(keys), T, H, W, 3), np.uint8)
        v[:, :, 0, 0, 0] = np.asarray(keys)[:, 1, None] % 251
        v[:, :, 0, 0, 1] = im1[:, 0, 0, 0, None]
        return v

    B = 7
    im = np.zeros((B, H, W, 3), np.uint8)
    im[:, 0, 0, 0] = np.arange(B) * 10
    keys = np.stack([np.array([0, 100 + i], np.uint32) for i in range(B)])
    cfg = dp.PolicyConfig(width=W, height=H, max_batch=4)
    for pad, want in ((True, [4, 4]), (False, [4, 3])):
        shapes.clear()
        v = dp.DreamitatePolicy(cfg, generate_fn, None, pad_batches=pad).generate(im, im, keys)
        assert shapes == want
        assert v.shape == (B, T, H, W, 3)
        np.testing.assert_array_equal(v[:, 0, 0, 0, 0], (100 + np.arange(B)) % 251)
        np.testing.assert_array_equal(v[:, 0, 0, 0, 1], np.arange(B) * 10)
    np.testing.assert_array_equal(dp.padded_rows(4, 6, 4), [4, 5, 5, 5])
    np.testing.assert_array_equal(dp.padded_rows(0, 3, 3), [0, 1, 2])
    with pytest.raises(ValueError, match="do not fit"):
        dp.padded_rows(0, 5, 4)
    assert [dp.batch_bucket(n, 16) for n in (1, 2, 3, 4, 5, 9, 16)] == [1, 2, 4, 4, 8, 16, 16]
    assert [dp.batch_bucket(n, 12) for n in (5, 9, 12)] == [8, 12, 12]
    with pytest.raises(ValueError, match="at most"):
        dp.batch_bucket(17, 16)
    shapes.clear()  # two clips: a power of two already, nothing padded
    dp.DreamitatePolicy(cfg, generate_fn, None, pad_batches=True).generate(im[:2], im[:2], keys[:2])
    assert shapes == [2]
    # the default: padding on accelerators only (this suite runs on a CPU)
    shapes.clear()
    dp.DreamitatePolicy(cfg, generate_fn, None).generate(im, im, keys)
    assert shapes == ([4, 3] if jax.default_backend() == "cpu" else [4, 4])

# the tracker settings of the known-good-video tests (those of the policy at 192x112)
TRACK = dp.default_track_config(192, 112, "pusher")


def demonstration_clip(scene_seed, W, H):
    from dreamitate_jax.policy.oracle import demonstration_clip as clip

    video, T, res = clip(scene_seed, W, H)
    assert res.n_frames == 12
    return video, T, res


def _same_inputs(a, b) -> bool:
    """Exact equality of two tracker inputs (arrays, pytrees such as the rig or mesh, tuples, configs)."""
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    if ta != tb or len(la) != len(lb):
        return False
    for x, y in zip(la, lb):
        if isinstance(x, (np.ndarray, jax.Array)) or isinstance(y, (np.ndarray, jax.Array)):
            x, y = np.asarray(x), np.asarray(y)
            if x.shape != y.shape or x.dtype != y.dtype or not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True


@pytest.fixture(scope="module")
def known_good(tmp_path_factory):
    """The demonstrator's push on the trial-0 scene of evaluation seed 5, rendered by MuJoCo at
    the model resolution, written as the packed mp4 ``dreamitate generate`` writes and decoded
    back; that decoded video is injected as the generated video and the evaluation harness runs
    the policy on it (tracks, executes on the robot with C MuJoCo, scores). The one tracker call
    is recorded with its exact inputs, so that ``dreamitate track`` on the same files (the same
    arrays, bit for bit) can reuse its result instead of tracking the clip a second time."""
    from dreamitate_jax import evaluate as ev
    from dreamitate_jax.data.video_io import read_video, write_video
    from dreamitate_jax.sim import tools
    from dreamitate_jax.tracking.mesh import load_mesh

    W, H = 192, 112
    # evaluation seed whose trial-0 scene has a successful demonstration and a foam colour unlike
    # the yellow pusher (seed 1: an orange hexagon, which the colour segmentation takes for the tool)
    SEED = 5
    root = tmp_path_factory.mktemp("known_good")
    raw, T_true, demo = demonstration_clip(ev.trial_seed(SEED, 0), W, H)
    (root / "gen").mkdir()
    vp = root / "gen" / "video.mp4"
    write_video(vp, raw, fps=6)
    video, _ = read_video(vp)
    assert video.shape == raw.shape and np.abs(video.astype(int) - raw.astype(int)).mean() < 4.0  # measured 2.8
    calls, tracked = [], []

    def generate_fn(im1, im2, keys):
        calls.append(len(im1))
        # the observation the harness rendered is the scene without the arm: the clip's frame 0
        # (as MuJoCo rendered it, before the mp4 round trip)
        assert np.abs(im1[0].astype(int) - raw[0].astype(int)).mean() < 2.0
        return np.repeat(video[None], len(im1), 0)

    mesh = load_mesh(tools.tool_mesh_path("pusher"), "m")
    track = dp.make_track_fn(mesh, dp.tool_rgb("pusher"), TRACK)

    def track_fn(frames1, frames2, rig, background1, background2):
        res = track(frames1, frames2, rig, background1, background2)
        inputs = dict(frames1=np.array(frames1), frames2=np.array(frames2), rig=rig, mesh=mesh,
                      tool_rgb=dp.tool_rgb("pusher"), config=TRACK, background1=np.array(background1),
                      background2=np.array(background2))
        tracked.append((inputs, jax.tree_util.tree_map(np.asarray, res)))
        return res

    cfg = dp.PolicyConfig(width=W, height=H, samples=1)
    policy = dp.DreamitatePolicy(cfg, generate_fn, track_fn)
    ecfg = ev.EvalConfig(trials=1, seed=SEED, samples=1, chunks=1, resample=0, backend="c", camera_size=(W, H),
                         figures=1, videos=1, progress=False)
    res = ev.evaluate(policy, ecfg, root / "eval", log=lambda *a: None)
    return dict(W=W, H=H, seed=SEED, video=video, T_true=T_true, demo=demo, calls=calls, tracked=tracked, res=res,
                out=root / "eval", video_path=vp)


@pytest.mark.slow
def test_known_good_video_is_tracked_and_executed(known_good):
    """The demonstrator's own push, rendered by MuJoCo at the model resolution (through mp4), is
    injected as the generated video; the policy tracks it, the harness executes it on the robot
    (C MuJoCo) and scores it. Reference: the true (demonstrated) trajectory executed directly on
    the robot (``execute_c``) and scored with the scene's metric."""
    from dreamitate_jax import evaluate as ev
    from dreamitate_jax.sim import execute as ex
    from dreamitate_jax.sim.demonstrator import scene_key
    from dreamitate_jax.sim.tasks import push_shape as ps

    kg = known_good
    W, H, SEED, T_true, demo, res, out = kg["W"], kg["H"], kg["seed"], kg["T_true"], kg["demo"], kg["res"], kg["out"]
    rig = StereoRig.paper_default().crop_resize(W, H)
    assert demo.success
    sc = ps.make_scene(scene_key(ev.trial_seed(SEED, 0)), "test", rig=rig)
    assert sc.meta["shape"] == demo.scene.meta["shape"]
    assert kg["calls"] == [1] and len(kg["tracked"]) == 1
    assert res["skipped_plans"] == 0, res["flagged"]
    # the plan itself: the tracked world trajectory (as executed) against the truth
    plan = np.load(out / "trials" / "trial_00000.npz")
    assert bool(plan["r0_c0_usable"])
    err = np.linalg.norm(plan["r0_c0_T_world_tool"][:, :3, 3] - T_true[:, :3, 3], axis=-1)
    assert np.median(err) < 0.01, err

    # reference: the true trajectory through C MuJoCo, scored by the scene's metric. Pushes are
    # chaotic (5e-8 m on the waypoints moves the IoU by ~0.1), so the reference is the spread
    # over the truth shifted by up to the tracker's error (+-4 mm)
    m = sc.compile()
    h = ex.arm_handles(m, sc)
    adr = m.jnt_qposadr[m.joint("shape_free").id]
    ref = []
    for dx, dy in [(0, 0), (0.004, 0), (-0.004, 0), (0, 0.004), (0, -0.004)]:
        T = T_true.copy()
        T[:, 0, 3] += dx
        T[:, 1, 3] += dy
        d = ex.initial_data(m, h)
        q, _ = ex.execute_c(m, d, h, T[None], ex.ExecConfig(waypoint_hz=6.0))
        pose = ps.object_pose(jnp.asarray(q[-1][adr:adr + 7], jnp.float32))
        met = ps.metric(sc.meta["boxes"], pose, jnp.asarray(sc.meta["target"]), sc.meta["symmetry"],
                        StereoRig.paper_default())
        ref.append((float(met["iou"]), float(met["rot_err_deg"])))
    ref = np.array(ref)
    start = res["per_trial"][0]["start_iou"]
    got = res["per_trial"][0]
    assert ref[:, 0].min() > start + 0.2  # the true push does move the shape towards the target
    assert ref[:, 0].min() - 0.1 < got["iou"] < ref[:, 0].max() + 0.1, (got, ref)
    assert got["rot_err_deg"] < ref[:, 1].max() + 6.0, (got, ref)
    assert (out / "videos" / "trial_00000.mp4").is_file()
    assert (out / "figures" / "trial_00000.png").is_file()


@pytest.mark.slow
def test_track_cli_recovers_known_poses(known_good, tmp_path, capsys, monkeypatch):
    """``dreamitate track`` on the known-good packed video (the mp4 above, with its rig,
    video.json and the two input images the harness observed) recovers the demonstrated poses,
    in camera 1 and in the robot base. Tracking is a pure function of its inputs: when the CLI
    hands the tracker exactly (bit for bit) the arrays the policy's tracker call above got, that
    call's result is reused; any difference in what the CLI reads makes it track for real."""
    import cv2

    from dreamitate_jax import cli
    from dreamitate_jax.sim import tools
    from dreamitate_jax.sim.tasks import push_shape as ps
    from dreamitate_jax.tracking import track as track_mod

    kg = known_good
    T_world = kg["T_true"]
    inputs, result = kg["tracked"][0]
    rig = inputs["rig"]  # the model-resolution rig the harness gave the policy
    gen = tmp_path / "gen"
    gen.mkdir()
    vp = gen / "video.mp4"
    vp.write_bytes(kg["video_path"].read_bytes())
    rig.save(gen / "video.rig.json")
    names = ["video.cam1.png", "video.cam2.png"]
    for name, im in zip(names, (inputs["background1"], inputs["background2"])):
        cv2.imwrite(str(gen / name), im[..., ::-1])
    (gen / "video.json").write_text(json.dumps(dict(num_frames=25, split=13, fps=6, inputs=names)))

    real = track_mod.track_stereo_video
    reused = []

    def track_stereo_video(frames1, frames2, rig, mesh, tool_rgb=None, *, config=None, background1=None,
                           background2=None, meshes=None):
        got = dict(frames1=frames1, frames2=frames2, rig=rig, mesh=mesh, tool_rgb=tool_rgb, config=config,
                   background1=background1, background2=background2)
        if meshes is None and all(_same_inputs(got[k], inputs[k]) for k in inputs):
            reused.append(True)
            return result
        return real(frames1, frames2, rig, mesh, tool_rgb, config=config, background1=background1,
                    background2=background2, meshes=meshes)

    monkeypatch.setattr(track_mod, "track_stereo_video", track_stereo_video)
    # camera 1 in the UR5e base frame: T_base_cam1 = inv(T_world_base) @ T_world_cam1
    T_base_cam1 = np.linalg.inv(ps.UR5E_BASE) @ np.asarray(rig.T_world_cam1, np.float64)
    (tmp_path / "base.json").write_text(json.dumps({"T_base_cam1": T_base_cam1.tolist()}))
    out = tmp_path / "traj.npz"
    rgb = ",".join(str(int(round(255 * c))) for c in tools.tool_spec("pusher").rgba[:3])
    rc = cli.main(["track", "--video", str(vp), "--rig", str(gen / "video.rig.json"),
                   "--mesh", str(tools.tool_mesh_path("pusher")), "--units", "m", "--out", str(out),
                   "--tool-rgb", rgb, "--symmetry", "2", "--base-extrinsic", str(tmp_path / "base.json")])
    assert rc == 0, capsys.readouterr().err
    print("tracker result reused:", bool(reused))
    z = np.load(out)
    doc = json.loads(out.with_suffix(".json").read_text())
    assert z["T_cam1_tool"].shape == (12, 4, 4) and z["valid"].shape == (12,) and doc["frames"] == 12
    np.testing.assert_allclose(z["time_s"], (np.arange(12) + 1) / 6.0)
    valid = z["valid"]
    assert valid.sum() >= 8, z["score"]
    T_c1_true = np.linalg.inv(np.asarray(rig.T_world_cam1, np.float64))[None] @ T_world
    err_c1 = np.linalg.norm(z["T_cam1_tool"][valid, :3, 3] - T_c1_true[valid, :3, 3], axis=-1)
    assert np.median(err_c1) < 0.008, err_c1
    # the base-frame trajectory against the truth expressed in the robot base directly
    T_base_true = np.linalg.inv(ps.UR5E_BASE)[None] @ T_world
    err_b = np.linalg.norm(z["T_base_tool"][valid, :3, 3] - T_base_true[valid, :3, 3], axis=-1)
    np.testing.assert_allclose(err_b, err_c1, atol=1e-6)  # a rigid change of frame keeps the errors
    np.testing.assert_allclose(np.asarray(doc["T_base_tool"]), z["T_base_tool"], atol=1e-5)
    assert doc["background2"] == "input image"


@pytest.mark.slow
def test_tracker_finds_the_paddle_heading_at_model_resolution(tmp_path):
    """The oracle dream of evaluation seed 10 (a cross) at 192x112, through the harness: the
    pusher's paddle is ~12 x 3 px there, and without ``axis_turns_deg`` / ``neighbour_rounds``
    the tracker fitted the shaft but not the paddle, 46-89 deg off in all of its 10 valid frames
    (median 72 deg; experiments/oracle_gap.py). With the small-frame defaults it finds the
    heading in part of the clip (see the bounds below; the rest stays ambiguous at this size)."""
    from dreamitate_jax import evaluate as ev
    from dreamitate_jax.policy.oracle import oracle_generate_fn
    from dreamitate_jax.sim import tools
    from dreamitate_jax.tracking.mesh import load_mesh
    from dreamitate_jax.tracking.metrics import heading_error_deg

    W, H, SEED = 192, 112, 10
    video, T_true, _ = demonstration_clip(ev.trial_seed(SEED, 0), W, H)
    track = dp.make_track_fn(load_mesh(tools.tool_mesh_path("pusher"), "m"), dp.tool_rgb("pusher"), TRACK)
    got = []

    def track_fn(*a):
        got.append(jax.tree_util.tree_map(np.asarray, track(*a)))
        got.append(a[2])
        return got[0]

    policy = dp.DreamitatePolicy(dp.PolicyConfig(width=W, height=H, samples=1), oracle_generate_fn(video), track_fn)
    ecfg = ev.EvalConfig(trials=1, seed=SEED, samples=1, chunks=1, resample=0, backend="c", camera_size=(W, H),
                         target_overlay=False, figures=0, videos=0, progress=False)
    ev.evaluate(policy, ecfg, tmp_path / "eval", log=lambda *a: None)
    res, rig = got
    valid = np.asarray(res.valid, bool)
    T_w = np.asarray(dp.camera_to_world(res.T_cam1_tool, rig.T_world_cam1), np.float64)
    err = heading_error_deg(T_w, T_true, dp.symmetry_rotations("pusher"))[valid]
    assert valid.sum() >= 10, res.score_views
    # the ambiguous frames fall either way with the XLA build: median 6.6 deg in the development
    # venv, 24.6 deg (5 of 12 frames within 15 deg) in a fresh install; before: 72 deg, none within 15
    assert np.median(err) < 35.0, err
    assert np.sum(err < 15.0) >= 4, err
