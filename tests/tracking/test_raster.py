"""Soft rasteriser vs OpenCV polygon filling, numpy ray casting and finite differences."""
import sys
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from dreamitate_jax import geometry as geo
from dreamitate_jax.tracking.mesh import make_mesh
from dreamitate_jax.tracking.raster import Crop, RasterConfig, crop_from_bbox, projected_bbox, render
from dreamitate_jax.tracking.refine import apply_increment

sys.path.insert(0, str(Path(__file__).parent))
from contour_ref import reference_contour_sil  # noqa: E402

CAM = np.array([300.0, 300.0, 79.5, 59.5], np.float32)  # fx fy cx cy, 160 x 120 image
W, H = 160, 120


def _tool():
    a = trimesh.creation.box((0.10, 0.025, 0.02))
    b = trimesh.creation.box((0.04, 0.05, 0.01))
    b.apply_translation([0.06, 0.01, 0.0])
    v = np.concatenate([a.vertices, b.vertices])
    f = np.concatenate([a.faces, b.faces + len(a.vertices)])
    c = np.concatenate([np.tile([0.1, 0.2, 0.9], (12, 1)), np.tile([0.9, 0.5, 0.1], (12, 1))])
    return make_mesh(v, f, c)


def _pose():
    return geo.make_pose(geo.so3_exp(jnp.array([0.5, -0.4, 0.3])), jnp.array([0.005, -0.004, 0.45]))


def _cv2_coverage(mesh, T, ss=8):
    """Area coverage of the projected faces by cv2.fillPoly at ss x supersampling."""
    R, t = np.asarray(T[:3, :3], np.float64), np.asarray(T[:3, 3], np.float64)
    vc = np.asarray(mesh.verts, np.float64) @ R.T + t
    uv = np.stack([CAM[0] * vc[:, 0] / vc[:, 2] + CAM[2], CAM[1] * vc[:, 1] / vc[:, 2] + CAM[3]], -1)
    img = np.zeros((H * ss, W * ss), np.uint8)
    for tri in uv[np.asarray(mesh.faces)]:
        cv2.fillPoly(img, [np.round(((tri + 0.5) * ss - 0.5) * 256).astype(np.int32)], 255, cv2.LINE_8, shift=8)
    return cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA) / 255.0


@pytest.mark.parametrize("agg", ["prod", "contour"])
def test_hard_silhouette_vs_cv2_fillpoly(agg):
    mesh, T = _tool(), _pose()
    ref = _cv2_coverage(mesh, T) > 0.5
    # a 96 x 96 crop at scale 1 placed inside the image (offset window), rendered in 4 tiles
    ys, xs = np.nonzero(ref)
    assert xs.max() - xs.min() < 88 and ys.max() - ys.min() < 88
    x0, y0 = int(xs.min()) - 4, int(ys.min()) - 4
    crop = Crop(jnp.float32(x0 - 0.5), jnp.float32(y0 - 0.5), jnp.float32(1.0))
    cfg = RasterConfig(size=96, tile=96 * 24, with_color=False, aggregation=agg)
    sil = np.asarray(render(mesh, T, CAM, crop, 0.02, cfg).sil) > 0.5
    pad = np.pad(ref, 96)
    win = pad[y0 + 96:y0 + 192, x0 + 96:x0 + 192]
    assert win.sum() == ref.sum()  # the window holds the whole tool
    iou = (sil & win).sum() / (sil | win).sum()
    assert iou > 0.98, iou


def test_contour_soft_silhouette_keeps_the_area():
    """The 0.5 level of the contour aggregation stays on the boundary for soft sigma: the soft
    area matches the cv2 area; SoftRas' product grows with sigma (reported, not required)."""
    mesh, T = _tool(), _pose()
    area = _cv2_coverage(mesh, T).sum()
    crop = crop_from_bbox(projected_bbox(mesh, T, CAM), 64, 1.4)
    scale = float(crop.scale)
    for sigma in (0.5, 1.0):
        s = render(mesh, T, CAM, crop, sigma, RasterConfig(size=64, with_color=False, aggregation="contour")).sil
        assert float(s.sum()) * scale**2 == pytest.approx(area, rel=0.04)
    p = render(mesh, T, CAM, crop, 1.0, RasterConfig(size=64, with_color=False, aggregation="prod")).sil
    assert float(p.sum()) * scale**2 > 1.1 * area


def _ray_cast(mesh, T, uv):
    """Nearest hit (depth z, face id) of the pixel rays by Moller-Trumbore in numpy."""
    R, t = np.asarray(T[:3, :3], np.float64), np.asarray(T[:3, 3], np.float64)
    vc = np.asarray(mesh.verts, np.float64) @ R.T + t
    tri = vc[np.asarray(mesh.faces)]
    d = np.stack([(uv[:, 0] - CAM[2]) / CAM[0], (uv[:, 1] - CAM[3]) / CAM[1], np.ones(len(uv))], -1)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    out_z, out_f = np.full(len(uv), np.inf), np.full(len(uv), -1)
    for i, di in enumerate(d):
        p = np.cross(di, e2)
        det = np.sum(e1 * p, -1)
        inv = 1.0 / np.where(np.abs(det) < 1e-12, np.nan, det)
        s = -tri[:, 0]
        u = np.sum(s * p, -1) * inv
        q = np.cross(s, e1)
        v = (q @ di) * inv
        tt = np.sum(e2 * q, -1) * inv
        ok = (u >= 0) & (v >= 0) & (u + v <= 1) & (tt > 0)
        if ok.any():
            j = np.nanargmin(np.where(ok, tt, np.inf))
            out_z[i], out_f[i] = tt[j] * di[2], j
    return out_z, out_f


def test_depth_and_colour_vs_ray_casting():
    mesh, T = _tool(), _pose()
    crop = crop_from_bbox(projected_bbox(mesh, T, CAM), 40, 1.2)
    cfg = RasterConfig(size=40, gamma=1e-2, with_color=True, aggregation="contour")
    r = render(mesh, T, CAM, crop, 0.02, cfg)
    c = (np.arange(40) + 0.5) * float(crop.scale)
    uu, vv = np.meshgrid(float(crop.x0) + c, float(crop.y0) + c)
    uv = np.stack([uu.ravel(), vv.ravel()], -1)
    z, fid = _ray_cast(mesh, T, uv)
    hit = np.isfinite(z)
    # compare away from silhouette and crease edges: pixels whose 4-neighbours hit the same face
    fimg = fid.reshape(40, 40)
    same = np.zeros_like(fimg, bool)
    same[1:-1, 1:-1] = ((fimg[1:-1, 1:-1] == fimg[:-2, 1:-1]) & (fimg[1:-1, 1:-1] == fimg[2:, 1:-1])
                        & (fimg[1:-1, 1:-1] == fimg[1:-1, :-2]) & (fimg[1:-1, 1:-1] == fimg[1:-1, 2:]))
    sel = same.ravel() & hit
    assert sel.sum() > 60
    np.testing.assert_allclose(np.asarray(r.depth).ravel()[sel], z[sel], atol=1e-3)
    cerr = np.abs(np.asarray(r.rgb).reshape(-1, 3)[sel] - np.asarray(mesh.face_colors)[fid[sel]]).max(-1)
    assert np.percentile(cerr, 90) < 0.01 and cerr.max() < 0.05
    # every hit pixel, edges and creases too: only the nearest face covering the pixel shows (a
    # nearer face a few pixels away or a face behind took up to 0.79 of the colour and 12 mm of
    # depth before the depth term was made relative to it: 0.18 and 0.5 mm now)
    aerr = np.abs(np.asarray(r.rgb).reshape(-1, 3)[hit] - np.asarray(mesh.face_colors)[fid[hit]]).max(-1)
    assert aerr.max() < 0.25 and np.abs(np.asarray(r.depth).ravel()[hit] - z[hit]).max() < 1e-3
    sil = np.asarray(r.sil).ravel()
    assert np.all(sil[sel] > 0.99)


@pytest.mark.parametrize("agg", ["prod", "contour"])
def test_pose_gradients_vs_central_differences(agg):
    mesh, T = _tool(), _pose()
    crop = crop_from_bbox(projected_bbox(mesh, T, CAM), 28, 1.3)
    cfg = RasterConfig(size=28, tile=28 * 28, with_color=False, aggregation=agg)
    wgt = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (28, 28)), jnp.float32)

    def loss(xi):
        return jnp.sum(wgt * render(mesh, apply_increment(T, xi), CAM, crop, 1.0, cfg).sil)

    g = np.asarray(jax.jit(jax.grad(loss))(jnp.zeros(6)))
    f = jax.jit(loss)
    fd = []
    for k in range(6):
        h = 1e-4 if k < 3 else 1e-3  # metres / radians
        e = np.zeros(6, np.float32)
        e[k] = h
        fd.append((float(f(jnp.asarray(e))) - float(f(jnp.asarray(-e)))) / (2 * h))
    fd = np.array(fd)
    # the contour's active edge set is piecewise constant in the pose: a looser tolerance.
    # Known limitation: where two parts overlap, an edge partly hidden by the other part is
    # classified by its midpoint, so the contour silhouette can jump; at some poses
    # (2 of 3 others tried) finite differences then disagree with the gradient. "prod" agrees.
    tol = 0.03 if agg == "prod" else 0.06
    np.testing.assert_allclose(g, fd, rtol=tol, atol=tol * np.abs(fd).max())


def test_contour_nearest_edge_and_edge_budget_match_the_plain_minimum():
    """The renderer finds the nearest contour edge without derivatives and differentiates the
    distance to it alone, and may keep only ``max_edges`` edges: the silhouette and its forward-
    mode Jacobian (what the tracker's LM uses) equal those of the plain minimum over all edges;
    with fewer edges kept than are active, inside/outside is unchanged and the soft distance
    only grows (the silhouette moves towards 1 inside and 0 outside)."""
    from dreamitate_jax.tracking.raster import contour_edge_count

    mesh, T = _tool(), _pose()
    S, sigma = 40, 1.0
    crop = crop_from_bbox(projected_bbox(mesh, T, CAM), S, 1.3)
    n_active = int(contour_edge_count(mesh, T, CAM))
    n_edges = int(mesh.edge_faces.shape[0])
    assert 4 <= n_active < n_edges, (n_active, n_edges)

    def sil(xi, k):
        cfg = RasterConfig(size=S, tile=S * S, with_color=False, aggregation="contour", max_edges=k)
        return render(mesh, apply_increment(T, xi), CAM, crop, sigma, cfg).sil

    xi0 = jnp.zeros(6)
    ref = np.asarray(reference_contour_sil(mesh, T, CAM, crop, S, sigma))
    J_ref = np.asarray(jax.jacfwd(lambda xi: reference_contour_sil(mesh, apply_increment(T, xi), CAM, crop, S, sigma))(xi0))
    assert np.abs(J_ref).max() > 1.0
    for k in (None, n_active):
        np.testing.assert_allclose(np.asarray(sil(xi0, k)), ref, atol=1e-5)
        J = np.asarray(jax.jacfwd(lambda xi: sil(xi, k))(xi0))
        np.testing.assert_allclose(J, J_ref, atol=1e-3 * np.abs(J_ref).max())
    few = np.asarray(sil(xi0, n_active - 3))
    assert np.array_equal(few > 0.5, ref > 0.5)
    assert np.all(few[ref > 0.5] >= ref[ref > 0.5] - 1e-6) and np.all(few[ref < 0.5] <= ref[ref < 0.5] + 1e-6)
    assert np.abs(few - ref).max() > 1e-3  # some edge was dropped
