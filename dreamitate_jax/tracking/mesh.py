"""Tool meshes for render-and-compare tracking.

A :class:`Mesh` is a NamedTuple of jnp arrays (a pytree, so it passes through ``jit``/``vmap``):

* ``verts (V, 3) float32`` -- vertex positions in **metres**, in the tool's own frame;
* ``faces (F, 3) int32`` -- triangle vertex indices (no degenerate faces);
* ``face_colors (F, 3) float32`` -- per-face albedo RGB in [0, 1];
* ``diameter () float32`` -- the largest distance between two vertices (metres);
* ``edge_faces (E, 2) int32`` -- the two faces of each unique edge (-1: a border edge);
* ``edge_corners (E, 2) int32`` -- the edge's endpoints as face corners ``3 f + k`` of its first
  face (the rasteriser uses them to find the silhouette contour).

Vertices at the same position are merged (files often split them per face for normals or UVs),
so that faces share edges.

Meshes enter through :func:`load_mesh` (files, via trimesh) or :func:`make_mesh` (arrays). Both
validate: non-empty, finite vertices, faces that index existing vertices; degenerate faces
(repeated indices or zero area) are removed with a warning; a closed mesh wound inwards is
turned outwards (the rasteriser takes its colours from the faces seen from the front). Units are
always stated by the caller ("m" or "mm"), never guessed from the extent.

:func:`decimate` reduces a mesh to a face budget (trimesh's quadric decimation when the optional
``fast_simplification`` package is installed, else our own vertex clustering), and
:func:`sample_surface` draws area-weighted surface points (explicit seed) for the pose metrics.
"""
from __future__ import annotations

import os
import warnings
from typing import NamedTuple, Optional, Sequence

import jax.numpy as jnp
import numpy as np

__all__ = [
    "Mesh",
    "load_mesh",
    "make_mesh",
    "decimate",
    "sample_surface",
    "mesh_diameter",
    "to_numpy",
]

_UNITS = {"m": 1.0, "mm": 1e-3}
DEFAULT_RGB = (0.7, 0.7, 0.7)


class Mesh(NamedTuple):
    """Triangle mesh in metres (see module docstring for shapes)."""

    verts: jnp.ndarray  # (V, 3) float32, metres, tool frame
    faces: jnp.ndarray  # (F, 3) int32
    face_colors: jnp.ndarray  # (F, 3) float32 in [0, 1]
    diameter: jnp.ndarray  # () float32, metres
    edge_faces: jnp.ndarray  # (E, 2) int32, -1 = border
    edge_corners: jnp.ndarray  # (E, 2) int32, corner indices 3 f + k

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def num_verts(self) -> int:
        return int(self.verts.shape[0])


def to_numpy(mesh: Mesh):
    """``(verts (V,3) float64, faces (F,3) int64, face_colors (F,3) float64)`` as numpy arrays."""
    return (
        np.asarray(mesh.verts, np.float64),
        np.asarray(mesh.faces, np.int64),
        np.asarray(mesh.face_colors, np.float64),
    )


def mesh_diameter(verts: np.ndarray) -> float:
    """Largest pairwise vertex distance of ``verts (V, 3)`` (on the convex hull when V is large)."""
    v = np.asarray(verts, np.float64)
    if len(v) > 2000:
        try:
            from scipy.spatial import ConvexHull

            v = v[ConvexHull(v).vertices]
        except Exception:  # flat or degenerate point sets: fall back to all points
            pass
    best = 0.0
    for i in range(0, len(v), 1024):  # chunked all-pairs, O(V^2) time, O(1024 V) memory
        d2 = np.sum((v[i : i + 1024, None, :] - v[None, :, :]) ** 2, -1)
        best = max(best, float(d2.max()))
    return float(np.sqrt(best))


def _face_areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=-1)


def _validate_colors(face_colors, n_faces: int, name: str) -> np.ndarray:
    if face_colors is None:
        return np.tile(np.asarray(DEFAULT_RGB, np.float64), (n_faces, 1))
    c = np.asarray(face_colors, np.float64)
    if c.shape == (3,):
        c = np.tile(c, (n_faces, 1))
    if c.ndim != 2 or c.shape[0] != n_faces or c.shape[1] not in (3, 4):
        raise ValueError(f"{name}: face_colors must be (3,) or ({n_faces}, 3), got {c.shape}")
    c = c[:, :3]
    if not np.all(np.isfinite(c)):
        raise ValueError(f"{name}: face_colors contain non-finite values")
    if c.max() > 1.0 + 1e-6:  # 0..255 colours
        if c.max() > 255.0 + 1e-6:
            raise ValueError(f"{name}: face_colors out of range (max {c.max()})")
        c = c / 255.0
    if c.min() < -1e-6:
        raise ValueError(f"{name}: face_colors must be non-negative")
    return np.clip(c, 0.0, 1.0)


def _clean(verts, faces, face_colors, name: str, warn: bool = True):
    """Validate arrays and drop degenerate faces. Returns numpy (v, f, c)."""
    v = np.asarray(verts, np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
        raise ValueError(f"{name}: vertices must be a non-empty (V, 3) array, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: vertices contain non-finite values (NaN/inf)")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        raise ValueError(f"{name}: faces must be a non-empty (F, 3) array of triangles, got shape {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        if not np.all(np.isfinite(f)) or not np.all(f == np.round(f)):
            raise ValueError(f"{name}: faces must hold integer vertex indices")
        f = f.astype(np.int64)
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise ValueError(
            f"{name}: faces index vertices outside [0, {v.shape[0]}) (min {f.min()}, max {f.max()})"
        )
    c = _validate_colors(face_colors, f.shape[0], name)
    # merge coincident vertices so that faces share edges
    extent0 = float(np.max(v.max(0) - v.min(0)))
    q = np.round((v - v.min(0)) / max(extent0 * 1e-7, 1e-12)).astype(np.int64)
    _, first, inv = np.unique(q, axis=0, return_index=True, return_inverse=True)
    v, f = v[first], inv.reshape(-1)[f]
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    extent = float(np.max(v.max(0) - v.min(0)))
    area = _face_areas(v, f)
    tiny = area <= 1e-12 * max(extent, 1e-30) ** 2
    bad = repeated | tiny
    if bad.all():
        raise ValueError(f"{name}: all {f.shape[0]} faces are degenerate (zero area)")
    if bad.any():
        if warn:
            warnings.warn(f"{name}: removed {int(bad.sum())} degenerate face(s) of {f.shape[0]}")
        f, c = f[~bad], c[~bad]
    # outward winding (what the rasteriser's colour takes as front faces): a closed mesh with a
    # negative signed volume is wound inwards throughout, so every face is flipped
    a = np.sort(np.stack([f, np.roll(f, -1, 1)], -1).reshape(-1, 2), -1)
    _, counts = np.unique(a, axis=0, return_counts=True)
    if np.all(counts == 2) and np.einsum("fi,fi->f", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() < 0:
        f = f[:, ::-1].copy()
    # drop unreferenced vertices, keep order
    used = np.unique(f)
    if len(used) < len(v):
        remap = -np.ones(len(v), np.int64)
        remap[used] = np.arange(len(used))
        v, f = v[used], remap[f]
    return v, f, c


def edge_topology(f: np.ndarray):
    """Unique edges of faces ``f (F, 3)``: ``(edge_faces (E, 2), edge_corners (E, 2))`` (see Mesh).
    Edges with more than two faces keep the first two."""
    F = len(f)
    a = f.reshape(-1)  # corner 3 i + k -> vertex
    b = np.roll(f, -1, axis=1).reshape(-1)  # next corner's vertex
    key = np.stack([np.minimum(a, b), np.maximum(a, b)], -1)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    order = np.argsort(inv, kind="stable")
    inv_s = inv[order]
    starts = np.nonzero(np.r_[True, inv_s[1:] != inv_s[:-1]])[0]
    counts = np.diff(np.r_[starts, len(inv_s)])
    c0 = order[starts]  # first corner of each edge
    has2 = counts >= 2
    c1 = np.where(has2, order[np.minimum(starts + 1, len(order) - 1)], -1)
    face0 = c0 // 3
    face1 = np.where(has2, c1 // 3, -1)
    k0 = c0 % 3
    corners = np.stack([c0, 3 * face0 + (k0 + 1) % 3], -1)
    del F
    return np.stack([face0, face1], -1).astype(np.int32), corners.astype(np.int32)


def _pack(v, f, c) -> Mesh:
    ef, ec = edge_topology(f)
    return Mesh(
        verts=jnp.asarray(v, jnp.float32),
        faces=jnp.asarray(f, jnp.int32),
        face_colors=jnp.asarray(c, jnp.float32),
        diameter=jnp.asarray(mesh_diameter(v), jnp.float32),
        edge_faces=jnp.asarray(ef),
        edge_corners=jnp.asarray(ec),
    )


def make_mesh(verts, faces, face_colors=None, *, units: str = "m", name: str = "<arrays>",
              max_faces: Optional[int] = None) -> Mesh:
    """Build a validated :class:`Mesh` from arrays.

    ``verts (V, 3)`` in ``units`` ("m" or "mm"), ``faces (F, 3)`` integer indices,
    ``face_colors`` None (grey), an RGB triple, or ``(F, 3)`` (floats in [0, 1] or 0..255).
    """
    if units not in _UNITS:
        raise ValueError(f"{name}: units must be 'm' or 'mm', got {units!r}")
    v, f, c = _clean(verts, faces, face_colors, name)
    v = v * _UNITS[units]
    mesh = _pack(v, f, c)
    if max_faces is not None and mesh.num_faces > max_faces:
        mesh = decimate(mesh, max_faces)
    return mesh


def _trimesh_face_colors(tm) -> Optional[np.ndarray]:
    """Per-face RGB in [0, 1] from a trimesh's visual, or None when it carries no colour."""
    vis = getattr(tm, "visual", None)
    if vis is None:
        return None
    try:
        kind = vis.kind
    except Exception:
        kind = None
    if kind is None:
        return None
    try:
        if kind == "texture":
            vis = vis.to_color()
        fc = np.asarray(vis.face_colors, np.float64)  # (F, 4) uint8-valued (vertex colours averaged)
    except Exception:
        return None
    if fc.ndim != 2 or fc.shape[0] != len(tm.faces):
        return None
    return fc[:, :3] / 255.0


def load_mesh(path, units: str, *, max_faces: Optional[int] = None,
              default_rgb: Sequence[float] = DEFAULT_RGB) -> Mesh:
    """Load an OBJ/STL/PLY (anything trimesh reads as one mesh) into a validated :class:`Mesh`.

    ``units`` is the unit of the file's coordinates, "m" or "mm" (required; never guessed).
    ``max_faces`` decimates to at most that many faces. Faces without colour in the file get
    ``default_rgb`` (floats in [0, 1]). Raises ``ValueError`` naming the file on any problem.
    """
    import trimesh

    name = os.fspath(path)
    if units not in _UNITS:
        raise ValueError(f"{name}: units must be 'm' or 'mm' (the unit of the file's coordinates), got {units!r}")
    if not os.path.isfile(name):
        raise ValueError(f"{name}: mesh file does not exist")
    ext = os.path.splitext(name)[1].lower()
    if ext not in (".obj", ".stl", ".ply", ".off", ".glb", ".gltf"):
        raise ValueError(f"{name}: unsupported mesh format {ext!r} (use OBJ, STL or PLY)")
    try:
        tm = trimesh.load(name, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types on malformed files
        raise ValueError(f"{name}: could not be read as a mesh ({type(e).__name__}: {e})") from None
    if not isinstance(tm, trimesh.Trimesh):
        raise ValueError(f"{name}: does not contain a triangle mesh")
    verts = np.asarray(tm.vertices, np.float64)
    faces = np.asarray(tm.faces)
    if verts.size == 0 or faces.size == 0:
        raise ValueError(f"{name}: mesh is empty ({len(verts)} vertices, {len(faces)} faces)")
    colors = _trimesh_face_colors(tm)
    if colors is None:
        colors = _validate_colors(default_rgb, len(faces), name)
    return make_mesh(verts, faces, colors, units=units, name=name, max_faces=max_faces)


# ---------------------------------------------------------------- decimation


def _cluster(v, f, c, cell):
    """Vertex clustering on a grid of ``cell`` metres: returns (v, f, c) with degenerate faces removed."""
    lo = v.min(0)
    key = np.floor((v - lo) / cell).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    n = inv.max() + 1
    cnt = np.bincount(inv, minlength=n).astype(np.float64)
    nv = np.stack([np.bincount(inv, weights=v[:, k], minlength=n) for k in range(3)], -1) / cnt[:, None]
    nf = inv[f]
    keep = (nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])
    nf, nc = nf[keep], c[keep]
    if len(nf) == 0:
        return nv, nf, nc
    # remove duplicate triangles (same vertex set), keep the first
    _, first = np.unique(np.sort(nf, 1), axis=0, return_index=True)
    first = np.sort(first)
    nf, nc = nf[first], nc[first]
    area = _face_areas(nv, nf)
    ok = area > 1e-14
    return nv, nf[ok], nc[ok]


def _vertex_cluster_decimate(v, f, c, max_faces):
    """Bisection over the grid cell size for the finest clustering within ``max_faces``."""
    extent = float(np.max(v.max(0) - v.min(0)))
    lo, hi = extent * 1e-4, extent  # lo: (almost) no merge, hi: everything in ~1 cell
    best = None
    for _ in range(30):
        mid = np.sqrt(lo * hi)
        nv, nf, nc = _cluster(v, f, c, mid)
        if 0 < len(nf) <= max_faces:
            best = (nv, nf, nc)
            hi = mid
        else:
            if len(nf) == 0:
                hi = mid
            else:
                lo = mid
        if hi / lo < 1.02:
            break
    if best is None:
        raise ValueError(f"vertex clustering could not reach {max_faces} faces")
    return best


def decimate(mesh: Mesh, max_faces: int, *, method: str = "auto") -> Mesh:
    """Reduce ``mesh`` to at most ``max_faces`` faces.

    ``method``: "quadric" (trimesh + fast_simplification), "cluster" (our vertex clustering:
    vertices merged on a uniform grid whose cell size is bisected to meet the budget; face colours
    follow their faces), or "auto" (quadric when available and able to meet the budget, else
    cluster).
    """
    if max_faces < 4:
        raise ValueError(f"max_faces must be >= 4, got {max_faces}")
    v, f, c = to_numpy(mesh)
    if len(f) <= max_faces:
        return mesh
    if method not in ("auto", "quadric", "cluster"):
        raise ValueError(f"decimate: method must be auto/quadric/cluster, got {method!r}")
    if method in ("auto", "quadric"):
        try:
            import fast_simplification  # noqa: F401  (trimesh's backend)
            have_quadric = True
        except ImportError:
            have_quadric = False
        if method == "quadric" and not have_quadric:
            raise ValueError("decimate: method='quadric' needs the fast_simplification package")
        if have_quadric:
            import trimesh
            from scipy.spatial import cKDTree

            tm = trimesh.Trimesh(v, f, process=False)
            out = tm.simplify_quadric_decimation(face_count=max_faces)
            nv, nf = np.asarray(out.vertices), np.asarray(out.faces)
            # colours: nearest original face centroid
            cent = v[f].mean(1)
            _, idx = cKDTree(cent).query(nv[nf].mean(1))
            nv, nf, nc = _clean(nv, nf, c[idx], "<decimated>", warn=False)
            if len(nf) <= max_faces:
                return _pack(nv, nf, nc)
            if method == "quadric":
                raise ValueError(f"decimate: quadric decimation stopped at {len(nf)} > {max_faces} faces")
            # the quadric decimator can stall above small budgets: vertex clustering then
    nv, nf, nc = _vertex_cluster_decimate(v, f, c, max_faces)
    nv, nf, nc = _clean(nv, nf, nc, "<decimated>", warn=False)
    return _pack(nv, nf, nc)


# ---------------------------------------------------------------- surface samples


def sample_surface(mesh: Mesh, n: int, seed: int) -> jnp.ndarray:
    """``n`` area-weighted uniform surface points ``(n, 3)`` (metres) drawn with ``numpy`` seed ``seed``."""
    if n <= 0:
        raise ValueError(f"sample_surface: n must be positive, got {n}")
    v, f, _ = to_numpy(mesh)
    area = _face_areas(v, f)
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(f), size=n, p=area / area.sum())
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    a, b, c = v[f[idx, 0]], v[f[idx, 1]], v[f[idx, 2]]
    p = (1 - r1)[:, None] * a + (r1 * (1 - r2))[:, None] * b + (r1 * r2)[:, None] * c
    return jnp.asarray(p, jnp.float32)
