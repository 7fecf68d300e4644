"""An independent reference renderer for the tracking tests (numpy + OpenCV, no JAX).

Painter's algorithm: faces sorted far-to-near by mean depth and filled with
``cv2.fillConvexPoly`` at ``ss``-times supersampling with sub-pixel vertex positions
(``shift`` bits), then area-averaged down to the output size -- anti-aliased edges as a camera
would see them. Two-sided Lambertian shading with an ambient term. Shares no code with
``dreamitate_jax.tracking.raster``; the tracker is never evaluated on its own rasteriser's images.

Also builds the test fixtures: an asymmetric two-colour tool mesh and a skin-coloured "hand"
(an ellipsoid) and a textured table background.
"""
from __future__ import annotations

import cv2
import numpy as np

SKIN_RGB = (224, 172, 140)  # YCrCb ~ (184, 156, 103): inside the Cr/Cb skin box


def project(p_cam, cam):
    fx, fy, cx, cy = cam
    z = p_cam[..., 2]
    return np.stack([fx * p_cam[..., 0] / z + cx, fy * p_cam[..., 1] / z + cy], -1)


def paint(objects, cam, width, height, background, ss=4, light=(0.3, -0.5, -1.0), ambient=0.45):
    """Render ``objects``: list of ``(verts_cam (V,3), faces (F,3), face_rgb (F,3) uint8-valued)``
    into ``background (H, W, 3) uint8``. Returns ``(image uint8, coverage list per object (H,W) float)``."""
    L = np.asarray(light, np.float64)
    L = L / np.linalg.norm(L)
    big = cv2.resize(background, (width * ss, height * ss), interpolation=cv2.INTER_NEAREST)
    labels = np.zeros((height * ss, width * ss), np.int32)
    allf = []
    for oi, (v, f, c) in enumerate(objects):
        v = np.asarray(v, np.float64)
        f = np.asarray(f, np.int64)
        tri = v[f]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        shade = ambient + (1 - ambient) * np.abs(n @ L)
        col = np.clip(np.asarray(c, np.float64) * shade[:, None], 0, 255)
        uv = project(tri, cam)
        for k in range(len(f)):
            allf.append((tri[k, :, 2].mean(), uv[k], col[k], oi + 1))
    allf.sort(key=lambda x: -x[0])
    for _, uv, col, lab in allf:
        pts = np.round(((uv + 0.5) * ss - 0.5) * 16).astype(np.int32)
        cv2.fillConvexPoly(big, pts, tuple(float(x) for x in col), lineType=cv2.LINE_8, shift=4)
        cv2.fillConvexPoly(labels, pts, int(lab), lineType=cv2.LINE_8, shift=4)
    img = cv2.resize(big, (width, height), interpolation=cv2.INTER_AREA)
    covs = []
    for oi in range(len(objects)):
        m = (labels == oi + 1).astype(np.float32)
        covs.append(cv2.resize(m, (width, height), interpolation=cv2.INTER_AREA))
    return img, covs


def tool_mesh(scale=1.0):
    """An asymmetric spatula-like tool (metres, tool origin at the handle's centre): a box handle
    (blue) and a tilted blade (orange) at one end. Returns (verts (V,3), faces (F,3), face_rgb (F,3))."""
    import trimesh

    handle = trimesh.creation.box((0.12 * scale, 0.022 * scale, 0.016 * scale))
    blade = trimesh.creation.box((0.05 * scale, 0.045 * scale, 0.006 * scale))
    M = trimesh.transformations.rotation_matrix(np.radians(25), [0, 1, 0])
    M[:3, 3] = [0.08 * scale, 0.005 * scale, -0.006 * scale]
    blade.apply_transform(M)
    knob = trimesh.creation.box((0.02 * scale, 0.03 * scale, 0.03 * scale))
    knob.apply_translation([-0.05 * scale, 0.0, 0.012 * scale])
    parts = [(handle, (40, 70, 200)), (blade, (230, 120, 30)), (knob, (40, 170, 60))]
    verts, faces, cols, off = [], [], [], 0
    for m, c in parts:
        # subdivide so the mesh has enough faces for the decimation path to matter
        mm = m.subdivide().subdivide()
        verts.append(np.asarray(mm.vertices))
        faces.append(np.asarray(mm.faces) + off)
        cols.append(np.tile(np.asarray(c, np.float64), (len(mm.faces), 1)))
        off += len(mm.vertices)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(cols)


def hand_mesh(radii=(0.045, 0.03, 0.022)):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=2)
    v = np.asarray(s.vertices) * np.asarray(radii)
    return v, np.asarray(s.faces), np.tile(np.asarray(SKIN_RGB, np.float64), (len(s.faces), 1))


def table_background(width, height, seed=0):
    """A wood-ish table with a few objects: smooth noise + rectangles, uint8 RGB (H, W, 3)."""
    rng = np.random.default_rng(seed)
    base = np.array([150, 140, 128], np.float64)
    noise = cv2.GaussianBlur(rng.normal(0, 1, (height, width)).astype(np.float32), (0, 0), max(width / 60, 1.0))
    noise = noise / (np.abs(noise).max() + 1e-6)
    img = base[None, None] + 18.0 * noise[..., None]
    for _ in range(3):
        x0, y0 = rng.integers(0, width - 10), rng.integers(0, height - 10)
        w, h = rng.integers(width // 20 + 2, width // 8 + 3), rng.integers(height // 20 + 2, height // 8 + 3)
        col = rng.integers(60, 200, 3)
        img[y0:y0 + h, x0:x0 + w] = col
    return np.clip(img, 0, 255).astype(np.uint8)


def transform(T, v):
    return v @ T[:3, :3].T + T[:3, 3]


def render_scene(T_cam_tool, tool, cam, width, height, background, hand_offset=(-0.03, 0.0, 0.025),
                 with_hand=True, ss=4):
    """Tool at ``T_cam_tool (4,4)`` plus the hand attached in the tool frame at ``hand_offset``."""
    v, f, c = tool
    objs = [(transform(T_cam_tool, v), f, c)]
    if with_hand:
        hv, hf, hc = hand_mesh()
        objs.append((transform(T_cam_tool, hv + np.asarray(hand_offset)), hf, hc))
    return paint(objs, cam, width, height, background, ss=ss)
