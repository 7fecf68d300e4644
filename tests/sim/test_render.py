"""Rendering the rig cameras: StereoRig projection lands on the rendered pixel (both views,
centred and off-centre / non-square intrinsics); depth is metric; segmentation names geoms."""

import mujoco
import numpy as np
import pytest

from dreamitate_jax.camera import Intrinsics, StereoRig
from dreamitate_jax.sim import render


def _scene(rig, balls):
    bodies = "\n".join(
        f'<body name="b{i}" pos="{p[0]} {p[1]} {p[2]}"><geom name="ball{i}" type="sphere" '
        f'size="0.008" rgba="1 0 0 1"/></body>'
        for i, p in enumerate(balls)
    )
    xml = f"""<mujoco>{render.visual_xml()}<worldbody>
      <geom name="table" type="plane" size="2 2 0.1" rgba="0.1 0.1 0.1 1"/>
      {render.camera_xml(rig)}
      {bodies}
    </worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d


def _rigs():
    base = StereoRig.paper_default()
    odd = StereoRig.create(
        Intrinsics(900.0, 935.0, 611.0, 377.0, 1280, 720),
        Intrinsics(925.0, 905.0, 660.0, 341.0, 1280, 720),
        np.asarray(base.T_world_cam1),
        np.asarray(base.T_world_cam2),
    )
    return [base, odd]


@pytest.mark.parametrize("rig_i", [0, 1])
def test_projection_matches_rendered_centroid(rig_i):
    rig = _rigs()[rig_i]
    balls = np.array([[0.13, 0.07, 0.05], [-0.2, -0.05, 0.02], [0.05, 0.25, 0.15]])
    m, d = _scene(rig, balls)
    with render.Renderer(m) as r:
        out = [r.render(d, c, rgb=(c == "cam1"), depth=True, seg=True) for c in ("cam1", "cam2")]
    assert out[0]["rgb"].shape == (720, 1280, 3) and out[0]["rgb"].dtype == np.uint8
    for v in (0, 1):
        T_cam_world = np.linalg.inv(np.asarray(rig.T_world_cam(v + 1), np.float64))
        for i, p in enumerate(balls):
            uv = np.asarray(rig.project(p, v + 1))
            ys, xs = np.nonzero(out[v]["seg"] == m.geom(f"ball{i}").id)
            assert xs.size > 50
            assert abs(xs.mean() - uv[0]) < 1.0 and abs(ys.mean() - uv[1]) < 1.0, (v, i, uv, xs.mean(), ys.mean())
            # depth at the ball's centre pixel = camera z of the sphere's nearest surface
            # (to within the sphere's curvature over one pixel)
            z = out[v]["depth"][int(round(uv[1])), int(round(uv[0]))]
            zc = (T_cam_world[:3, :3] @ p + T_cam_world[:3, 3])[2]
            dist = np.linalg.norm(T_cam_world[:3, :3] @ p + T_cam_world[:3, 3])
            assert abs(z - zc * (1 - 0.008 / dist)) < 1.5e-3


def test_depth_of_table_plane():
    """Depth of the plane z = 0: analytic ray / plane intersection at a grid of pixels."""
    rig = _rigs()[1]
    m, d = _scene(rig, [])
    with render.Renderer(m) as r:
        out = r.render(d, "cam2", rgb=False, depth=True, seg=True)
    intr = rig.cam2
    T = np.asarray(rig.T_world_cam2, np.float64)
    for u, v in [(100, 650), (640, 360), (1200, 100), (300, 200)]:
        ray = np.array([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, 1.0])  # camera frame, z = 1
        dw = T[:3, :3] @ ray
        z = -T[2, 3] / dw[2]  # depth along the optical axis where the ray meets z = 0
        assert abs(out["depth"][v, u] - z) < 2e-3 * z
        assert out["seg"][v, u] == m.geom("table").id
