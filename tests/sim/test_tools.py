"""Tool meshes: watertight, metric, match the MJCF primitives and the spec; assets on disk are
the generator's output; tools mount at the flange."""

import math

import mujoco
import numpy as np
import pytest
import trimesh

from dreamitate_jax.sim import arms, tools


def _analytic_volume(spec, sections=32):
    """Volume of the union of a tool's parts for the tools whose parts do not overlap except
    along shared faces (mount / shaft / head stacked along z), from primitive formulas."""
    v = 0.0
    for p in spec.parts:
        if p[0] == "box":
            v += 8 * np.prod(p[2])
        elif p[0] == "cyl":
            _, z0, z1, r = p
            v += 0.5 * sections * r * r * math.sin(2 * math.pi / sections) * (z1 - z0)  # 32-gon prism
    return v


@pytest.mark.parametrize("name", sorted(tools.TOOLS))
def test_mesh_watertight_and_metric(name):
    spec = tools.tool_spec(name)
    mesh = tools.tool_mesh(name)
    assert mesh.is_watertight and mesh.is_volume
    lo, hi = mesh.bounds
    assert abs(lo[2]) < 1e-9  # the mount face is the tool frame's z = 0
    tip_z = max(p[2] for p in spec.tip_points)
    assert abs(hi[2] - tip_z) < 1e-6  # tip points are the far end of the tool
    assert 0.1 < hi[2] < 0.25 and np.all(hi[:2] < 0.07) and np.all(lo[:2] > -0.07)  # metres, tool-sized
    if name in ("pusher", "brush"):
        np.testing.assert_allclose(mesh.volume, _analytic_volume(spec), rtol=1e-6)


@pytest.mark.parametrize("name", sorted(tools.TOOLS))
def test_exported_assets_are_generator_output(name):
    for ext in ("obj", "stl"):
        path = tools.tool_mesh_path(name, ext)
        assert path.is_file() and path.stat().st_size < 200_000
        m = trimesh.load(path, force="mesh")
        ref = tools.tool_mesh(name)
        assert m.is_watertight
        np.testing.assert_allclose(m.bounds, ref.bounds, atol=1e-6)
        np.testing.assert_allclose(m.volume, ref.volume, rtol=1e-5)


def test_colours_distinct():
    cols = np.array([tools.tool_spec(n).rgba[:3] for n in tools.TOOLS])
    d = np.linalg.norm(cols[:, None] - cols[None], axis=-1) + np.eye(len(cols))
    assert d.min() > 0.3


@pytest.mark.parametrize("name", sorted(tools.TOOLS))
def test_tool_mounts_at_flange(name):
    spec = tools.tool_spec(name)
    m = mujoco.MjModel.from_xml_string(arms.arm_xml(spec.arm, tool_xml=tools.tool_body_xml(name)))
    d = mujoco.MjData(m)
    d.qpos[:] = m.key_qpos[0]
    mujoco.mj_kinematics(m, d)
    f, s = m.site("flange").id, m.site("tool_site").id
    np.testing.assert_allclose(d.site_xpos[s], d.site_xpos[f], atol=1e-9)
    np.testing.assert_allclose(d.site_xmat[s], d.site_xmat[f], atol=1e-9)
    # collision primitives lie inside the CAD mesh's bounding box (+1 mm)
    lo, hi = tools.tool_mesh(name).bounds
    for g in range(m.ngeom):
        if m.geom(g).name.startswith("tool_col"):
            c = m.geom_pos[g]
            ext = m.geom_size[g] if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX else m.geom_size[g][0]
            assert np.all(c - ext >= lo - 1e-3) and np.all(c + ext <= hi + 1e-3)


def test_unknown_tool():
    with pytest.raises(ValueError, match="tool name"):
        tools.tool_spec("hammer")


def test_two_tone_scooper_colours_read_back_face_by_face(tmp_path):
    """The two-tone scooper's accent (its cup's blue lining) is carried by the CAD mesh as
    per-face colours: its OBJ, exported and read back with ``load_mesh``, has the generator's
    colour on every face (matched by face centre), the lining's faces lie on the accent boxes
    (the cup's inside, its opening towards +x), and its MJCF body renders them as visual geoms
    of the lining colour. The default scooper has no accent."""
    from scipy.spatial import cKDTree

    from dreamitate_jax.tracking.mesh import load_mesh, to_numpy

    assert not tools.tool_spec("scooper").accents
    spec = tools.two_tone_scooper()
    assert spec.accents and all(a == tools.SCOOPER_LINING for _, a in spec.accents)
    assert spec.parts == tools.tool_spec("scooper").parts
    ref = tools.tool_mesh(spec)
    assert ref.is_watertight
    obj = [p for p in tools.export_tool_meshes(tmp_path, names=[spec]) if p.suffix == ".obj"][0]
    assert obj.name == "scooper_two_tone.obj"
    v, f, c = to_numpy(load_mesh(obj, "m"))
    d, idx = cKDTree(ref.triangles_center).query(v[f].mean(1))
    assert d.max() < 1e-6 and len(f) == len(ref.faces)
    np.testing.assert_allclose(c, np.asarray(ref.visual.face_colors)[idx, :3] / 255.0, atol=1e-6)
    blue = np.all(np.abs(c - np.asarray(tools.SCOOPER_LINING[:3])) < 0.01, -1)
    assert 0 < blue.sum() < len(f) // 2
    on_accent = np.zeros(len(f), bool)
    for (_, ctr, h), _ in spec.accents:
        on_accent |= np.all(np.abs(v[f].mean(1) - ctr) <= np.asarray(h) + 1e-6, -1)
    np.testing.assert_array_equal(blue, on_accent)
    xml = tools.tool_body_xml(spec)
    m = mujoco.MjModel.from_xml_string(f"<mujoco><worldbody><body>{xml}</body></worldbody></mujoco>")
    rgba = np.asarray(m.geom_rgba)
    assert np.sum(np.all(np.abs(rgba - np.asarray(tools.SCOOPER_LINING)) < 1e-3, -1)) == len(spec.accents)
