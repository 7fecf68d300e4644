"""End-to-end stereo tracking on a tiny clip rendered by the independent painter renderer
(``painter.py``: numpy + cv2.fillConvexPoly), with a skin-coloured hand occluding the tool."""
import sys
from pathlib import Path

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
