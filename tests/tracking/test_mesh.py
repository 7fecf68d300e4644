"""Mesh loading/validation/decimation/sampling against trimesh, scipy and analytic values."""
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from dreamitate_jax.tracking.mesh import decimate, load_mesh, make_mesh, sample_surface


def _box_mm():
    return trimesh.creation.box((120.0, 30.0, 20.0))  # millimetres


@pytest.mark.parametrize("ext", ["obj", "stl", "ply"])
def test_load_units_and_diameter(tmp_path, ext):
    p = tmp_path / f"tool.{ext}"
    _box_mm().export(p)
    m = load_mesh(p, "mm")
    v = np.asarray(m.verts)
    np.testing.assert_allclose(v.max(0) - v.min(0), [0.12, 0.03, 0.02], atol=1e-6)
    assert float(m.diameter) == pytest.approx(np.sqrt(0.12**2 + 0.03**2 + 0.02**2), rel=1e-5)
    assert m.num_faces == 12
    # closed box: Euler V - E + F = 2, every edge has two faces (trimesh's unique edges as reference)
    ef = np.asarray(m.edge_faces)
    assert len(ef) == len(_box_mm().edges_unique) == 18 and (ef[:, 1] >= 0).all()
    m_m = load_mesh(p, "m")
    np.testing.assert_allclose(np.asarray(m_m.verts), v * 1000.0, rtol=1e-5)


def test_units_required(tmp_path):
    p = tmp_path / "tool.obj"
    _box_mm().export(p)
    for bad in ("cm", None, "", "meters"):
        with pytest.raises(ValueError, match="tool.obj.*units"):
            load_mesh(p, bad)


@pytest.mark.parametrize(
    "text,what",
    [
        ("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", "non-finite"),
        ("", "empty|could not|does not"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\n", "empty|does not|faces"),
    ],
)
def test_bad_files_name_the_file(tmp_path, text, what):
    p = tmp_path / "broken.obj"
    p.write_text(text)
    with pytest.raises(ValueError, match="broken.obj") as e:
        load_mesh(p, "m")
    assert any(w in str(e.value) for w in what.split("|"))


def test_missing_file_and_format(tmp_path):
    with pytest.raises(ValueError, match="nothere.obj"):
        load_mesh(tmp_path / "nothere.obj", "m")
    p = tmp_path / "x.txt"
    p.write_text("hello")
    with pytest.raises(ValueError, match="x.txt"):
        load_mesh(p, "m")


def test_array_validation_and_degenerate_faces():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [0, 0, 1]], float)
    with pytest.raises(ValueError, match="outside"):
        make_mesh(v, [[0, 1, 7]], name="arr")
    with pytest.raises(ValueError, match="non-finite"):
        make_mesh(np.where(v == 2, np.inf, v), [[0, 1, 2]])
    faces = [[0, 1, 2], [0, 0, 1], [0, 1, 3], [0, 2, 4]]  # repeated index; collinear (zero area)
    with pytest.warns(UserWarning, match="removed 2 degenerate"):
        m = make_mesh(v, faces)
    assert m.num_faces == 2 and m.num_verts == 4  # the unused vertex 3 is dropped
    with pytest.raises(ValueError, match="all 1 faces are degenerate"):
        make_mesh(v, [[0, 1, 3]])


def test_face_colors_from_ply(tmp_path):
    box = _box_mm()
    cols = np.zeros((12, 4), np.uint8)
    cols[:, 3] = 255
    cols[:6, 0] = 255
    cols[6:, 2] = 200
    box.visual.face_colors = cols
    p = tmp_path / "c.ply"
    box.export(p)
    m = load_mesh(p, "mm")
    ref = trimesh.load(p, process=False).visual.face_colors[:, :3] / 255.0
    np.testing.assert_allclose(np.asarray(m.face_colors), ref, atol=1e-6)


def test_decimate_vertex_clustering():
    sph = trimesh.creation.icosphere(subdivisions=4, radius=0.05)  # 5120 faces
    m = make_mesh(sph.vertices, sph.faces)
    d = decimate(m, 400, method="cluster")
    assert 100 <= d.num_faces <= 400
    ref = trimesh.Trimesh(np.asarray(d.verts), np.asarray(d.faces), process=False)
    assert ref.area == pytest.approx(sph.area, rel=0.1)
    # every decimated vertex stays near the sphere surface
    r = np.linalg.norm(np.asarray(d.verts), axis=-1)
    assert np.abs(r - 0.05).max() < 0.006
    # and the decimated surface covers the original one (dense samples, nearest neighbour)
    s_orig = np.asarray(sample_surface(m, 4000, seed=0))
    s_dec = np.asarray(sample_surface(d, 4000, seed=1))
    assert cKDTree(s_dec).query(s_orig)[0].max() < 0.01


def test_sample_surface_area_weighted():
    # two squares: 1x1 at z=0 and 2x2 at z=1 -> 4/5 of the samples on the big one
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [2, 0, 1], [2, 2, 1], [0, 2, 1]], float)
    f = [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]]
    m = make_mesh(v, f)
    p = np.asarray(sample_surface(m, 20000, seed=3))
    frac = np.mean(p[:, 2] > 0.5)
    assert abs(frac - 0.8) < 4 * np.sqrt(0.8 * 0.2 / 20000)
    small = p[p[:, 2] < 0.5]
    assert np.all((small[:, :2] >= -1e-6) & (small[:, :2] <= 1 + 1e-6))
    # uniform within a face: mean of the unit square's samples is its centre
    np.testing.assert_allclose(small[:, :2].mean(0), [0.5, 0.5], atol=0.02)
    np.testing.assert_array_equal(p, np.asarray(sample_surface(m, 20000, seed=3)))


def test_closed_mesh_wound_inwards_is_turned_outwards():
    """A cube whose faces all wind inwards (trimesh's volume negative) is loaded wound outwards:
    its faces' normals point away from the centre, as trimesh's own fix_normals orients them; an
    outward cube is left as it is."""
    box = trimesh.creation.box((0.02, 0.03, 0.04))
    inward = box.faces[:, ::-1]
    assert trimesh.Trimesh(box.vertices, inward, process=False).volume < 0
    for faces in (inward, box.faces):
        m = make_mesh(box.vertices, faces)
        t = trimesh.Trimesh(np.asarray(m.verts), np.asarray(m.faces), process=False)
        assert t.volume > 0
        ref = t.copy()
        trimesh.repair.fix_normals(ref)
        np.testing.assert_array_equal(np.asarray(m.faces), ref.faces)
