"""Differentiable soft rasteriser in pure jax.numpy (SoftRas-style).

For a pixel ``p`` and a projected triangle ``j`` let ``d_j(p)`` be the Euclidean distance (image
pixels) from ``p`` to the triangle's boundary, signed positive inside. The triangle's coverage of
the pixel is ``D_j = sigmoid(d_j / s)`` with ``s = sigma * crop.scale`` (``sigma`` is given in
*crop* pixels, so the softness follows the render resolution), and the soft silhouette is

    sil(p) = 1 - prod_j (1 - D_j(p))        (computed as 1 - exp(-sum_j softplus(d_j / s)))

(the SoftRas aggregation, ``RasterConfig.aggregation="prod"``), or ``"contour"``: the sigmoid
of the signed distance to the silhouette's external contour edges (see :class:`RasterConfig`). Depth and colour use a soft z-buffer: per pixel the faces (plus the background) are weighted by
``softmax_j(log D_j + zn_j / gamma)`` with ``zn_j`` the face's perspective-correct inverse depth at
the pixel (from clamped screen-space barycentrics), normalised to [0, 1] over the mesh's own
depth range (near = 1). ``gamma -> 0`` gives the hard z-buffer, ``sigma -> 0`` hard edges.

Pixel convention (OpenCV): the centre of pixel column ``c`` is at ``u = c``, so an image of width
``W`` covers ``u in [-0.5, W - 0.5]``. A :class:`Crop` ``(x0, y0, scale)`` is a square window in
those coordinates whose top-left corner is ``(x0, y0)``; crop pixel ``(r, c)`` of an ``S x S``
render has its centre at ``u = x0 + (c + 0.5) scale``, ``v = y0 + (r + 0.5) scale`` (so
``Crop(-0.5, -0.5, 1)`` renders the image's own pixel grid).
The render size ``S`` is static (jit shapes), the window is traced (it can follow the pose).

Memory is bounded by chunking over pixel tiles with ``lax.map``: one tile materialises
``tile x F`` pixel-face pairs, never all pixels x all faces.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from .mesh import Mesh

__all__ = [
    "RasterConfig",
    "Crop",
    "Render",
    "cam_params",
    "project_verts",
    "projected_bbox",
    "crop_from_bbox",
    "crop_pixel_centers",
    "crop_image",
    "render",
    "contour_edge_count",
]


@dataclass(frozen=True)
class RasterConfig:
    """Static settings of the rasteriser.

    size: crop side S (the render is S x S pixels).
    tile: pixels per chunk of the ``lax.map`` (memory ~ tile x faces x 20 floats).
    gamma: soft z-buffer temperature on the normalised inverse depth (SoftRas' gamma): a face
      behind the nearest one covering the pixel loses ``|zn - zn*| / gamma`` of log weight.
    with_color: also compute depth and colour (the silhouette alone is ~2x cheaper); these come
      from the faces seen from the front only (outward winding: :mod:`.mesh` orients closed
      meshes so), the silhouette from all.
    aggregation: "prod" -- SoftRas' ``1 - prod_j (1 - D_j)``; "contour" -- ``sigmoid(d / s)`` with
      ``d`` the signed distance of the pixel to the silhouette's external contour (edges whose
      two faces face opposite ways in the projection and that have empty space on one side;
      positive inside the union of the triangles). The product compounds the soft tails of the
      k faces that share a silhouette edge (a closed mesh has at least two there, a finely
      tessellated one many), which moves its 0.5 level outwards by up to ``s log k`` and makes
      the render of a thin tool fatter the softer it is; "contour" keeps the 0.5 level on the
      true boundary for any sigma, which is what the tracker fits.
    max_edges: "contour" only: the pixels' distances are taken to at most this many edges, the
      active contour edges first (a mesh's contour is ~10% of its edges: at most 14% for the
      four tools, 100-400 faces, 2,000 poses; :func:`contour_edge_count`). ``None``: all edges.
      When more edges are active than kept, inside/outside stays exact and only the soft
      distance near a dropped edge is too large.
    """

    size: int = 64
    tile: int = 1024
    gamma: float = 1e-2
    with_color: bool = True
    aggregation: str = "prod"
    max_edges: Optional[int] = None


class Crop(NamedTuple):
    """Square render window: top-left ``(x0, y0)`` in image coords, ``scale`` image px per crop px."""

    x0: jnp.ndarray
    y0: jnp.ndarray
    scale: jnp.ndarray


class Render(NamedTuple):
    """Outputs of :func:`render` for one view: ``sil (S, S)``, ``depth (S, S)`` (metres, 0 where
    empty), ``rgb (S, S, 3)`` (background colour where empty)."""

    sil: jnp.ndarray
    depth: jnp.ndarray
    rgb: jnp.ndarray


def cam_params(cam) -> jnp.ndarray:
    """``(4,) = (fx, fy, cx, cy)`` from an ``Intrinsics``-like object or a ``(..., 4)`` array."""
    if hasattr(cam, "fx"):
        return jnp.asarray([cam.fx, cam.fy, cam.cx, cam.cy], jnp.float32)
    return jnp.asarray(cam, jnp.float32)


def project_verts(verts_cam, cam):
    """OpenCV pinhole projection of camera-frame points ``(..., 3)`` -> ``uv (..., 2)``, ``z (...)``.
    Depths are clamped to >= 1 mm so points behind the camera stay finite."""
    k = cam_params(cam)
    z = jnp.maximum(verts_cam[..., 2], 1e-3)
    u = k[0] * verts_cam[..., 0] / z + k[2]
    v = k[1] * verts_cam[..., 1] / z + k[3]
    return jnp.stack([u, v], -1), z


def _to_cam(mesh: Mesh, T_cam_obj):
    R, t = T_cam_obj[:3, :3], T_cam_obj[:3, 3]
    return mesh.verts @ R.T + t


def projected_bbox(mesh: Mesh, T_cam_obj, cam):
    """Image-space box ``(4,) = (u0, v0, u1, v1)`` of the projected vertices at pose ``T (4, 4)``."""
    uv, _ = project_verts(_to_cam(mesh, T_cam_obj), cam)
    return jnp.concatenate([uv.min(0), uv.max(0)])


def crop_from_bbox(bbox, size: int, margin: float = 1.25, min_side: float = 8.0) -> Crop:
    """Square :class:`Crop` centred on ``bbox (4,) = (u0, v0, u1, v1)`` with side
    ``margin * max(w, h)`` (at least ``min_side`` image px), for an ``size x size`` render."""
    bbox = jnp.asarray(bbox, jnp.float32)
    cu, cv = 0.5 * (bbox[0] + bbox[2]), 0.5 * (bbox[1] + bbox[3])
    side = jnp.maximum(margin * jnp.maximum(bbox[2] - bbox[0], bbox[3] - bbox[1]), min_side)
    return Crop(x0=cu - 0.5 * side, y0=cv - 0.5 * side, scale=side / size)


def crop_pixel_centers(crop: Crop, size: int):
    """Image coordinates of the crop's pixel centres: ``(size, size, 2)`` as (u, v)."""
    c = (jnp.arange(size, dtype=jnp.float32) + 0.5) * crop.scale
    u = crop.x0 + c
    v = crop.y0 + c
    uu, vv = jnp.meshgrid(u, v, indexing="xy")
    return jnp.stack([uu, vv], -1)


def crop_image(image, crop: Crop, size: int, order: int = 1, cval: float = 0.0):
    """Resample ``image (H, W)`` or ``(H, W, C)`` at the crop's pixel centres -> ``(S, S[, C])``
    (bilinear for ``order=1``; outside the image -> ``cval``)."""
    pc = crop_pixel_centers(crop, size)
    coords = [pc[..., 1], pc[..., 0]]  # (row, col) = (v, u) since pixel centre c sits at u = c
    image = jnp.asarray(image, jnp.float32)
    if image.ndim == 2:
        return jax.scipy.ndimage.map_coordinates(image, coords, order=order, mode="constant", cval=cval)
    chans = [
        jax.scipy.ndimage.map_coordinates(image[..., k], coords, order=order, mode="constant", cval=cval)
        for k in range(image.shape[-1])
    ]
    return jnp.stack(chans, -1)


def _face_setup(tri):
    """Per-face linear forms of the three edges (all ``(F, 3)``) for ``tri (F, 3, 2)``.

    Edge k runs from vertex k to vertex k+1. With the face's orientation folded in, the edge
    function ``w_k = A px + B py + C`` is >= 0 on the inner side of every edge; the parameter of
    the pixel's projection onto the edge is ``t_k = D px + E py + G``."""
    ax, ay = tri[..., 0], tri[..., 1]
    ex = jnp.roll(ax, -1, axis=1) - ax
    ey = jnp.roll(ay, -1, axis=1) - ay
    area2 = ex[:, 0] * (ay[:, 2] - ay[:, 0]) - ey[:, 0] * (ax[:, 2] - ax[:, 0])  # twice the signed area
    orient = jnp.where(area2 >= 0, 1.0, -1.0)[:, None]
    A = -ey * orient
    B = ex * orient
    C = (ey * ax - ex * ay) * orient
    il = 1.0 / jnp.maximum(ex * ex + ey * ey, 1e-12)
    D, E = ex * il, ey * il
    G = -(ax * ex + ay * ey) * il
    return dict(A=A, B=B, C=C, D=D, E=E, G=G, il=il, ax=ax, ay=ay, area=jnp.abs(area2), area_signed=area2)


def _edge_terms(px, py, ax, ay, il, D, E, G):
    """Squared distance from pixels ``(P, 1[, 1])`` to segments given by linear forms ``(..., K)``."""
    t = jnp.clip(D * px + E * py + G, 0.0, 1.0)
    ex, ey = D / il, E / il
    dx = px - ax - t * ex
    dy = py - ay - t * ey
    return dx * dx + dy * dy


def _contour_edges(mesh: Mesh, tri, fs, delta: float = 0.5, max_edges: Optional[int] = None):
    """Per-edge setup of the silhouette contour at this pose.

    An edge is a contour edge when its two faces face opposite ways in the projection (or it
    borders a hole); it is *external* when one of the two points ``delta`` px either side of its
    midpoint is covered by no face (an edge partly hidden by another part is all-or-nothing: a
    known approximation). Returns the edges' linear forms ``(E,)`` and ``active (E,)``."""
    uv = tri.reshape(-1, 2)  # (3F, 2): face-corner projections
    fsgn = jnp.where(fs["area_signed"] >= 0, 1.0, -1.0)
    ef = mesh.edge_faces
    e0 = mesh.edge_corners[:, 0]
    e1 = mesh.edge_corners[:, 1]
    p0, p1 = uv[e0], uv[e1]
    s0 = fsgn[ef[:, 0]]
    s1 = jnp.where(ef[:, 1] >= 0, fsgn[jnp.maximum(ef[:, 1], 0)], -s0)
    contour = s0 != s1
    ex, ey = p1[:, 0] - p0[:, 0], p1[:, 1] - p0[:, 1]
    L = jnp.sqrt(ex * ex + ey * ey + 1e-12)
    nx, ny = -ey / L, ex / L
    mx, my = 0.5 * (p0[:, 0] + p1[:, 0]), 0.5 * (p0[:, 1] + p1[:, 1])
    qx = jnp.concatenate([mx + delta * nx, mx - delta * nx])
    qy = jnp.concatenate([my + delta * ny, my - delta * ny])
    covered = _covered(qx, qy, fs)  # (2E,)
    n_e = ex.shape[0]
    external = ~(covered[:n_e] & covered[n_e:])
    active = jax.lax.stop_gradient(contour & external)
    il = 1.0 / jnp.maximum(ex * ex + ey * ey, 1e-12)
    D, E = ex * il, ey * il
    G = -(p0[:, 0] * ex + p0[:, 1] * ey) * il
    es = dict(ax=p0[:, 0], ay=p0[:, 1], il=il, D=D, E=E, G=G, active=active)
    if max_edges is not None and max_edges < n_e:
        # the active edges first (lowest index first among equals), the rest dropped
        _, keep = jax.lax.top_k(active.astype(jnp.float32) - jnp.arange(n_e) / (2.0 * n_e), int(max_edges))
        es = {k: v[keep] for k, v in es.items()}
    return es


_EDGE_KEYS = ("ax", "ay", "il", "D", "E", "G")


def _covered(px, py, fs):
    """Whether each point ``(px, py) (P,)`` lies in some non-degenerate face of ``fs``: ``(P,)``.
    The three edge functions are formed as separate ``(P, F)`` arrays (a trailing axis of 3
    and a min over it made XLA's CPU code ~8x slower); no derivatives flow through it."""
    px, py = jax.lax.stop_gradient(px)[:, None], jax.lax.stop_gradient(py)[:, None]
    A, B, C = (jax.lax.stop_gradient(fs[k]).T for k in ("A", "B", "C"))  # (3, F)
    w = [A[k] * px + B[k] * py + C[k] for k in range(3)]
    return jnp.any((jnp.minimum(jnp.minimum(w[0], w[1]), w[2]) >= 0.0) & (fs["area"] > 1e-9), -1)


def _contour_distance(pix, es, inside):
    """Signed distance ``(P,)`` of pixels ``pix (P, 2)`` to the nearest active contour edge of
    ``es`` (positive where ``inside (P,)``; +-1e6 when no edge is active).

    The nearest edge is found without derivatives and the distance is then recomputed to that
    edge alone: the value and every derivative equal those of the minimum over all edges (the
    derivative of a minimum is that of its argument at the arg-min, ties aside), but forward-mode
    tangents -- the tracker's Levenberg-Marquardt takes six per step -- cost O(P), not O(P x E)."""
    px, py = pix[:, 0], pix[:, 1]
    sg = {k: jax.lax.stop_gradient(es[k]) for k in _EDGE_KEYS}
    d2e = _edge_terms(jax.lax.stop_gradient(px)[:, None], jax.lax.stop_gradient(py)[:, None],
                      *(sg[k] for k in _EDGE_KEYS))  # (P, E), no tangents
    d2e = jnp.where(es["active"][None], d2e, jnp.inf)
    k = jnp.argmin(d2e, -1)  # (P,)
    d2 = _edge_terms(px, py, *(es[n][k] for n in _EDGE_KEYS))
    de = jnp.where(es["active"][k], jnp.sqrt(d2 + 1e-12), 1e6)
    return jnp.where(inside, de, -de)


def _tile_render(pix, fs, es, zinv, zn_lo, zn_hi, colors, bg_rgb, inv_s, cfg: RasterConfig):
    """pix (P, 2); fs: :func:`_face_setup`; es: :func:`_contour_edges` (or None); zinv (F, 3).
    Returns sil (P,), depth (P,), rgb (P, 3)."""
    px = pix[:, 0][:, None, None]  # (P, 1, 1)
    py = pix[:, 1][:, None, None]
    nondeg = fs["area"] > 1e-9  # (F,)
    need_face_sd = cfg.aggregation == "prod" or cfg.with_color
    if need_face_sd:
        w = fs["A"] * px + fs["B"] * py + fs["C"]  # (P, F, 3) oriented edge functions
        inside = (jnp.min(w, -1) >= 0.0) & nondeg  # (P, F)
        d2 = _edge_terms(px, py, fs["ax"], fs["ay"], fs["il"], fs["D"], fs["E"], fs["G"])
        dist = jnp.sqrt(jnp.min(d2, -1) + 1e-12)  # (P, F) distance to the face's boundary
        sd = jnp.where(inside, dist, -dist) * inv_s  # signed distance / softness
    if cfg.aggregation == "prod":
        sil = -jnp.expm1(-jnp.sum(jax.nn.softplus(sd), axis=-1))  # 1 - prod(1 - sigmoid(sd))
    else:  # sigmoid of the signed distance to the silhouette's external contour
        covered = jnp.any(inside, -1) if need_face_sd else _covered(pix[:, 0], pix[:, 1], fs)
        sil = jax.nn.sigmoid(_contour_distance(pix, es, covered) * inv_s)
    if not cfg.with_color:
        z = jnp.zeros_like(sil)
        return sil, z, jnp.zeros(sil.shape + (3,), sil.dtype)
    # perspective-correct inverse depth from clamped barycentrics (vertex k <-> edge k + 1)
    bary = jnp.roll(w, -1, axis=-1) / jnp.where(nondeg, fs["area"], 1.0)[None, :, None]
    bary = jnp.clip(bary, 0.0, 1.0)
    bary = bary / jnp.maximum(jnp.sum(bary, -1, keepdims=True), 1e-6)
    zinv_p = jnp.sum(bary * zinv[None], -1)  # (P, F)
    zn = (zinv_p - zn_lo) / (zn_hi - zn_lo)  # near -> 1, far -> 0
    # the weights of colour and depth: SoftRas' coverage term log sigmoid(sd), less |zn - zn*| /
    # gamma, with zn* the inverse depth of the nearest front face covering the pixel (else of the
    # front face nearest to covering it; not differentiated). SoftRas' + zn / gamma let a nearer
    # face a few pixels away outweigh the face covering the pixel (the scooper's green rim was
    # painted over its lining); back faces take no part (behind a thin wall -- the cup's 3 mm wall
    # and its lining -- the inner side's colour came through). Front faces project clockwise in
    # the image (y down) for outward winding, which closed meshes get at load (:mod:`.mesh`)
    usable = nondeg & (fs["area_signed"] < 0.0)  # (F,)
    cov = inside & usable[None]
    zn_cov = jnp.max(jnp.where(cov, zn, -jnp.inf), -1)
    nearest = jnp.argmax(jnp.where(usable[None], sd, -jnp.inf), -1)
    zn_star = jnp.where(jnp.any(cov, -1), zn_cov, jnp.take_along_axis(zn, nearest[:, None], -1)[:, 0])
    zn_star = jax.lax.stop_gradient(zn_star)
    logit = jax.nn.log_sigmoid(sd) - jnp.abs(zn - zn_star[:, None]) / cfg.gamma
    logit = jnp.where(usable[None], logit, -1e30)
    # the faces share the silhouette's coverage, the background the rest: an edge between two
    # faces of one surface is not a gap (per-face terms there gave the background a third)
    wf = sil[:, None] * jax.nn.softmax(logit, axis=-1) * jnp.any(usable)  # (P, F)
    rgb = wf @ colors + (1.0 - jnp.sum(wf, -1))[:, None] * bg_rgb[None]
    depth = jnp.sum(wf / zinv_p, -1) / jnp.maximum(jnp.sum(wf, -1), 1e-12)
    depth = jnp.where(jnp.sum(wf, -1) > 1e-6, depth, 0.0)
    return sil, depth, rgb


def render(mesh: Mesh, T_cam_obj, cam, crop: Crop, sigma, cfg: RasterConfig = RasterConfig(),
           bg_rgb=(0.0, 0.0, 0.0)) -> Render:
    """Soft-render ``mesh`` at pose ``T_cam_obj (4, 4)`` (object -> OpenCV camera) into the
    ``cfg.size x cfg.size`` window ``crop`` of a camera with intrinsics ``cam`` (``Intrinsics``
    or ``(4,) = (fx, fy, cx, cy)``). ``sigma``: edge softness in crop pixels (traced).
    Differentiable in the pose, the crop and sigma. Returns a :class:`Render`."""
    S, tile = cfg.size, cfg.tile
    vc = _to_cam(mesh, T_cam_obj)
    uv, z = project_verts(vc, cam)
    f = mesh.faces
    tri = uv[f]  # (F, 3, 2)
    zinv = (1.0 / z)[f]  # (F, 3)
    zmin = jax.lax.stop_gradient(z.min())
    zmax = jax.lax.stop_gradient(z.max())
    zn_hi = 1.0 / (0.9 * zmin)
    zn_lo = 1.0 / (1.1 * zmax)
    pix = crop_pixel_centers(crop, S).reshape(-1, 2)
    P = S * S
    n_tiles = -(-P // tile)
    pad = n_tiles * tile - P
    pix = jnp.concatenate([pix, jnp.broadcast_to(pix[:1], (pad, 2))], 0).reshape(n_tiles, tile, 2)
    inv_s = 1.0 / (jnp.asarray(sigma, jnp.float32) * crop.scale)
    bg = jnp.asarray(bg_rgb, jnp.float32)
    colors = mesh.face_colors.astype(jnp.float32)

    fs = _face_setup(tri)
    es = _contour_edges(mesh, tri, fs, max_edges=cfg.max_edges) if cfg.aggregation == "contour" else None

    def one(p):
        return _tile_render(p, fs, es, zinv, zn_lo, zn_hi, colors, bg, inv_s, cfg)

    if n_tiles == 1:
        sil, depth, rgb = jax.tree.map(lambda x: x[None], one(pix[0]))
    else:
        sil, depth, rgb = jax.lax.map(one, pix)
    sil = sil.reshape(-1)[:P].reshape(S, S)
    depth = depth.reshape(-1)[:P].reshape(S, S)
    rgb = rgb.reshape(-1, 3)[:P].reshape(S, S, 3)
    return Render(sil=sil, depth=depth, rgb=rgb)


def contour_edge_count(mesh: Mesh, T_cam_obj, cam):
    """How many of ``mesh``'s edges are active contour edges (``aggregation="contour"``) at pose
    ``T_cam_obj (4, 4)`` seen by ``cam``: ``()`` int32 (what ``RasterConfig.max_edges`` must cover)."""
    uv, _ = project_verts(_to_cam(mesh, T_cam_obj), cam)
    tri = uv[mesh.faces]
    return jnp.sum(_contour_edges(mesh, tri, _face_setup(tri))["active"].astype(jnp.int32))
