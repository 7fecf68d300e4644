"""The contour silhouette written as its definition, for the rasteriser's test and
``benchmarks/raster.py``: every active contour edge's distance and their plain minimum (JAX
differentiates the min itself), inside/outside from a per-face point-in-triangle test on a
``(P, F, 3)`` array. This is how ``raster.render`` computed it before 2026-12-17."""
import jax
import jax.numpy as jnp

from dreamitate_jax.tracking import raster as R


def reference_contour_sil(mesh, T, cam, crop, S, sigma):
    """``(S, S)`` contour silhouette of ``mesh`` at ``T`` in ``crop`` (softness ``sigma`` crop px)."""
    uv, _ = R.project_verts(R._to_cam(mesh, T), cam)
    tri = uv[mesh.faces]
    fs = R._face_setup(tri)
    es = R._contour_edges(mesh, tri, fs)
    pix = R.crop_pixel_centers(crop, S).reshape(-1, 2)
    px, py = pix[:, :1], pix[:, 1:]
    t = jnp.clip(es["D"] * px + es["E"] * py + es["G"], 0.0, 1.0)
    ex, ey = es["D"] / es["il"], es["E"] / es["il"]
    d2 = (px - es["ax"] - t * ex) ** 2 + (py - es["ay"] - t * ey) ** 2
    d = jnp.sqrt(jnp.min(jnp.where(es["active"][None], d2, 1e12), -1) + 1e-12)
    w = fs["A"] * px[..., None] + fs["B"] * py[..., None] + fs["C"]  # (P, F, 3)
    inside = jnp.any(jnp.all(w >= 0, -1) & (fs["area"] > 1e-9), -1)
    return jax.nn.sigmoid(jnp.where(inside, d, -d) / (sigma * crop.scale)).reshape(S, S)
