"""Pinhole cameras and the calibrated stereo rig.

Camera frames follow OpenCV: x right, y down, z forward (optical axis). Pixel coordinates
``(u, v)`` put the *centre* of pixel ``(i, j)`` (column i, row j) at ``(u, v) = (i, j)``, as
``cv2.projectPoints`` and ``cv2.resize`` do; the image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``.
Under that convention a resize by ``s`` maps ``u -> (u + 0.5) s - 0.5`` (exactly cv2's
sampling grid for INTER_LINEAR and INTER_AREA), and a crop at ``(x0, y0)`` maps ``u -> u - x0``.

Poses ``T_world_cam`` are 4x4 camera-to-world transforms. Lengths are metres.

A rig file (``rig.json``) is JSON::

    {"format": "dreamitate-rig", "version": 1,
     "cam1": {"fx": ..., "fy": ..., "cx": ..., "cy": ..., "width": 1280, "height": 720,
              "dist": [k1, k2, p1, p2, k3]},          # "dist" optional, OpenCV order
     "cam2": {...},
     "T_world_cam1": [[4 x 4]], "T_world_cam2": [[4 x 4]]}

The pipeline works on undistorted images; ``dist`` is carried so that a rig converted with
:meth:`StereoRig.from_opencv` keeps what the calibration found (undistort with
:func:`undistort_image`).
"""
from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import field
from pathlib import Path
from typing import Sequence

import numpy as np
import jax.numpy as jnp
from flax import struct

from . import geometry as geo

PAPER_IMAGE_SIZE = (1280, 720)  # recorded resolution (width, height)
PAPER_MODEL_SIZE = (768, 448)  # model resolution (width, height)


def center_crop_box(width: int, height: int, aspect_w: float, aspect_h: float):
    """Largest centred crop of a ``width x height`` image with aspect ``aspect_w:aspect_h``.

    Returns integer ``(x0, y0, w, h)``. For 1280x720 and 768:448 this is ``(23, 0, 1234, 720)``
    (720 * 768 / 448 = 1234.3 columns, rounded to the nearest integer, centred by floor).
    """
    target = aspect_w / aspect_h
    if width / height > target:  # too wide: crop columns
        w, h = int(round(height * target)), height
    else:
        w, h = width, int(round(width / target))
    return (width - w) // 2, (height - h) // 2, w, h


@struct.dataclass
class Intrinsics:
    """Pinhole intrinsics. ``fx, fy, cx, cy`` in pixels (may be traced arrays); ``width, height`` static ints."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = struct.field(pytree_node=False, default=1280)
    height: int = struct.field(pytree_node=False, default=720)

    @property
    def K(self):
        """3x3 camera matrix."""
        z = jnp.zeros_like(jnp.asarray(self.fx, jnp.float32))
        return jnp.stack(
            [
                jnp.stack([z + self.fx, z, z + self.cx]),
                jnp.stack([z, z + self.fy, z + self.cy]),
                jnp.stack([z, z, z + 1.0]),
            ]
        )

    def K_np(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], np.float64)

    @property
    def size(self):
        return (self.width, self.height)

    def project(self, p_cam):
        """Points in the camera frame ``(..., 3)`` -> pixels ``(..., 2)``. Points at z <= 0 give inf/NaN."""
        p_cam = jnp.asarray(p_cam)
        z = p_cam[..., 2]
        return jnp.stack([self.fx * p_cam[..., 0] / z + self.cx, self.fy * p_cam[..., 1] / z + self.cy], -1)

    def unproject(self, uv, depth):
        """Pixels ``(..., 2)`` and depths (z, metres) ``(...)`` -> camera-frame points ``(..., 3)``."""
        uv = jnp.asarray(uv)
        depth = jnp.asarray(depth)
        x = (uv[..., 0] - self.cx) / self.fx
        y = (uv[..., 1] - self.cy) / self.fy
        return jnp.stack([x * depth, y * depth, jnp.broadcast_to(depth, x.shape)], -1)

    def pixel_rays(self, uv):
        """Unit ray directions in the camera frame ``(..., 3)`` through pixels ``(..., 2)``."""
        return geo.normalize(self.unproject(uv, jnp.ones(jnp.shape(uv)[:-1])))

    def pixel_grid(self):
        """``(H, W, 2)`` pixel-centre coordinates ``(u, v)``."""
        v, u = jnp.meshgrid(jnp.arange(self.height, dtype=jnp.float32), jnp.arange(self.width, dtype=jnp.float32), indexing="ij")
        return jnp.stack([u, v], -1)

    def crop(self, x0: int, y0: int, w: int, h: int) -> "Intrinsics":
        """Intrinsics of the sub-image ``[x0, x0 + w) x [y0, y0 + h)``."""
        return Intrinsics(self.fx, self.fy, self.cx - x0, self.cy - y0, int(w), int(h))

    def resize(self, width: int, height: int) -> "Intrinsics":
        """Intrinsics after resizing the whole image to ``width x height`` (cv2 pixel-centre grid)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, int(width), int(height)
        )

    def crop_resize(self, width: int, height: int, crop: Sequence[int] | None = None) -> "Intrinsics":
        """The paper's preprocessing: centre crop to the ``width:height`` aspect (or the given
        ``crop = (x0, y0, w, h)``), then resize to ``width x height``. Matches
        :func:`crop_resize_image` pixel for pixel."""
        box = crop if crop is not None else center_crop_box(self.width, self.height, width, height)
        return self.crop(*box).resize(width, height)

    def to_dict(self) -> dict:
        return {"fx": float(self.fx), "fy": float(self.fy), "cx": float(self.cx), "cy": float(self.cy),
                "width": int(self.width), "height": int(self.height)}


def crop_resize_image(image: np.ndarray, width: int, height: int, crop: Sequence[int] | None = None,
                      interpolation: int | None = None) -> np.ndarray:
    """Crop and resize an image ``(H, W, C)`` exactly as :meth:`Intrinsics.crop_resize` models it.

    Default interpolation is ``cv2.INTER_AREA`` (the paper's downscale)."""
    import cv2

    h0, w0 = image.shape[:2]
    x0, y0, w, h = crop if crop is not None else center_crop_box(w0, h0, width, height)
    if x0 < 0 or y0 < 0 or x0 + w > w0 or y0 + h > h0:
        raise ValueError(f"crop {(x0, y0, w, h)} outside image {w0}x{h0}")
    sub = image[y0:y0 + h, x0:x0 + w]
    if (w, h) == (width, height):
        return np.ascontiguousarray(sub)
    return cv2.resize(sub, (width, height), interpolation=cv2.INTER_AREA if interpolation is None else interpolation)


def undistort_image(image: np.ndarray, intr: Intrinsics, dist) -> np.ndarray:
    """Remove lens distortion (OpenCV model) keeping the same camera matrix."""
    import cv2

    return cv2.undistort(image, intr.K_np(), np.asarray(dist, np.float64))


# ---------------------------------------------------------------- stereo rig


def _check_pose(T, where: str, tol: float = 1e-4) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{where}: expected a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{where}: contains non-finite numbers")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise ValueError(f"{where}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > tol:
        raise ValueError(f"{where}: rotation is not orthonormal (max |R^T R - I| = {err:.3g})")
    if np.linalg.det(R) < 0:
        raise ValueError(f"{where}: rotation has determinant {np.linalg.det(R):.3g} (a reflection)")
    return T


def _check_intrinsics(d, where: str) -> tuple[Intrinsics, np.ndarray]:
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected an object with fx, fy, cx, cy, width, height")
    vals = {}
    for k in ("fx", "fy", "cx", "cy", "width", "height"):
        if k not in d:
            raise ValueError(f"{where}.{k}: missing")
        v = d[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{where}.{k}: expected a number, got {v!r}")
        if not math.isfinite(v):
            raise ValueError(f"{where}.{k}: not finite ({v})")
        vals[k] = v
    for k in ("width", "height"):
        if vals[k] != int(vals[k]) or vals[k] <= 0:
            raise ValueError(f"{where}.{k}: expected a positive integer, got {vals[k]!r}")
    for k in ("fx", "fy"):
        if vals[k] <= 0:
            raise ValueError(f"{where}.{k}: focal length must be positive, got {vals[k]}")
    if not (0 <= vals["cx"] <= vals["width"]):
        raise ValueError(f"{where}.cx: principal point {vals['cx']} outside the image width {vals['width']}")
    if not (0 <= vals["cy"] <= vals["height"]):
        raise ValueError(f"{where}.cy: principal point {vals['cy']} outside the image height {vals['height']}")
    dist = np.zeros(5)
    if "dist" in d:
        try:
            dist = np.asarray(d["dist"], dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"{where}.dist: expected a list of numbers") from None
        if dist.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
            raise ValueError(f"{where}.dist: expected 4, 5, 8, 12 or 14 finite OpenCV coefficients, got {dist.tolist()}")
    intr = Intrinsics(float(vals["fx"]), float(vals["fy"]), float(vals["cx"]), float(vals["cy"]),
                      int(vals["width"]), int(vals["height"]))
    return intr, dist


@struct.dataclass
class StereoRig:
    """Two calibrated cameras. ``T_world_cam1/2`` are ``(4, 4)`` camera-to-world transforms.

    A pytree (so it can be passed into jitted functions); ``dist1/dist2`` are static OpenCV
    distortion coefficients kept for reference (the pipeline assumes undistorted images).
    """

    cam1: Intrinsics
    cam2: Intrinsics
    T_world_cam1: jnp.ndarray
    T_world_cam2: jnp.ndarray
    dist1: tuple = struct.field(pytree_node=False, default=(0.0, 0.0, 0.0, 0.0, 0.0))
    dist2: tuple = struct.field(pytree_node=False, default=(0.0, 0.0, 0.0, 0.0, 0.0))

    # ---- derived quantities
    @property
    def T_cam1_cam2(self):
        """Camera-2 frame expressed in camera 1 ``(4, 4)``."""
        return geo.pose_inverse(self.T_world_cam1) @ self.T_world_cam2

    @property
    def baseline(self):
        """Distance between the camera centres (m)."""
        return jnp.linalg.norm(self.T_world_cam1[..., :3, 3] - self.T_world_cam2[..., :3, 3], axis=-1)

    @property
    def axis_angle_deg(self):
        """Angle between the two optical axes (deg)."""
        z1, z2 = self.T_world_cam1[..., :3, 2], self.T_world_cam2[..., :3, 2]
        return jnp.degrees(jnp.arccos(jnp.clip(jnp.sum(z1 * z2, -1), -1.0, 1.0)))

    def intrinsics(self, view: int) -> Intrinsics:
        return {1: self.cam1, 2: self.cam2}[view]

    def T_world_cam(self, view: int):
        return {1: self.T_world_cam1, 2: self.T_world_cam2}[view]

    def projection_matrix(self, view: int, frame: str = "world"):
        """3x4 ``K [R | t]`` mapping homogeneous points of ``frame`` ("world" or "cam1") to pixels."""
        T_cam_world = geo.pose_inverse(self.T_world_cam(view))
        if frame == "cam1":
            T_cam_world = T_cam_world @ self.T_world_cam1
        elif frame != "world":
            raise ValueError(f"frame must be 'world' or 'cam1', got {frame!r}")
        return self.intrinsics(view).K @ T_cam_world[:3, :]

    def project(self, p_world, view: int):
        """World points ``(..., 3)`` -> pixels of camera ``view`` ``(..., 2)``."""
        p_cam = geo.transform_points(geo.pose_inverse(self.T_world_cam(view)), p_world)
        return self.intrinsics(view).project(p_cam)

    def crop_resize(self, width: int, height: int) -> "StereoRig":
        """The rig seen through the paper's preprocessing (both views centre-cropped and resized)."""
        return self.replace(cam1=self.cam1.crop_resize(width, height), cam2=self.cam2.crop_resize(width, height))

    # ---- construction
    @classmethod
    def create(cls, cam1: Intrinsics, cam2: Intrinsics, T_world_cam1, T_world_cam2, dist1=None, dist2=None,
               source: str = "StereoRig") -> "StereoRig":
        """Validated constructor (raises ``ValueError`` naming ``source`` and the field)."""
        _check_intrinsics(cam1.to_dict(), f"{source}: cam1")
        _check_intrinsics(cam2.to_dict(), f"{source}: cam2")
        T1 = _check_pose(T_world_cam1, f"{source}: T_world_cam1")
        T2 = _check_pose(T_world_cam2, f"{source}: T_world_cam2")
        d1 = tuple(float(x) for x in (np.zeros(5) if dist1 is None else np.asarray(dist1).reshape(-1)))
        d2 = tuple(float(x) for x in (np.zeros(5) if dist2 is None else np.asarray(dist2).reshape(-1)))
        return cls(cam1, cam2, jnp.asarray(T1, jnp.float32), jnp.asarray(T2, jnp.float32), d1, d2)

    @classmethod
    def paper_default(cls) -> "StereoRig":
        """The paper's rig (Appendix B), as a canonical layout.

        World: z up, the table surface at z = 0, the workspace centre at the origin. Two
        RealSense-D435i-like colour cameras (1280x720, fx = fy = 910, principal point at the image
        centre) 0.76 m above the table, both aimed at the workspace centre, 0.66 m apart with 45 deg
        between their optical axes. They stand symmetrically on the -y side of the table (the
        demonstrator's side; the robots are placed on the +y side), 108.2 deg apart in azimuth:
        camera 1 on the left (-x), camera 2 on the right (+x). Each is 0.862 m from the workspace
        centre at 61.8 deg elevation.
        """
        height, baseline, angle = 0.76, 0.66, math.radians(45.0)
        r = baseline / 2 / math.sin(angle / 2)  # distance camera -> target
        rho = math.sqrt(r * r - height * height)  # horizontal radius
        half_az = math.asin(baseline / 2 / rho)  # half the azimuth gap
        poses = []
        for sgn in (-1.0, 1.0):
            az = -math.pi / 2 + sgn * half_az
            eye = np.array([rho * math.cos(az), rho * math.sin(az), height])
            poses.append(np.asarray(geo.look_at(eye, np.zeros(3)), np.float64))
        intr = Intrinsics(910.0, 910.0, 640.0, 360.0, 1280, 720)
        return cls.create(intr, intr, poses[0], poses[1], source="paper_default")

    @classmethod
    def from_opencv(cls, K1, dist1, K2, dist2, R, T, image_size=PAPER_IMAGE_SIZE, T_world_cam1=None,
                    units: str = "m", image_size2=None) -> "StereoRig":
        """From ``cv2.stereoCalibrate`` outputs, where ``x_cam2 = R @ x_cam1 + T``.

        ``image_size = (width, height)`` of camera 1 (camera 2 too unless ``image_size2``). ``units``
        of ``T`` ("m" or "mm"; OpenCV returns the units of the calibration target). Camera 1 is
        at the world origin unless ``T_world_cam1`` is given.
        """
        if units not in ("m", "mm"):
            raise ValueError(f"units must be 'm' or 'mm', got {units!r}")
        scale = 1e-3 if units == "mm" else 1.0
        K1, K2 = np.asarray(K1, np.float64), np.asarray(K2, np.float64)
        w2, h2 = image_size2 if image_size2 is not None else image_size
        c1 = Intrinsics(K1[0, 0], K1[1, 1], K1[0, 2], K1[1, 2], int(image_size[0]), int(image_size[1]))
        c2 = Intrinsics(K2[0, 0], K2[1, 1], K2[0, 2], K2[1, 2], int(w2), int(h2))
        T_c2_c1 = np.eye(4)
        T_c2_c1[:3, :3] = np.asarray(R, np.float64)
        T_c2_c1[:3, 3] = np.asarray(T, np.float64).reshape(3) * scale
        _check_pose(T_c2_c1, "from_opencv: R, T")
        Tw1 = np.eye(4) if T_world_cam1 is None else _check_pose(T_world_cam1, "from_opencv: T_world_cam1")
        Tw2 = Tw1 @ np.linalg.inv(T_c2_c1)
        return cls.create(c1, c2, Tw1, Tw2, dist1, dist2, source="from_opencv")

    # ---- IO
    def to_dict(self) -> dict:
        d1, d2 = self.cam1.to_dict(), self.cam2.to_dict()
        d1["dist"], d2["dist"] = list(self.dist1), list(self.dist2)
        return {"format": "dreamitate-rig", "version": 1, "cam1": d1, "cam2": d2,
                "T_world_cam1": np.asarray(self.T_world_cam1, np.float64).tolist(),
                "T_world_cam2": np.asarray(self.T_world_cam2, np.float64).tolist()}

    @classmethod
    def from_dict(cls, d: dict, source: str = "rig") -> "StereoRig":
        if not isinstance(d, dict):
            raise ValueError(f"{source}: expected a JSON object")
        if "version" in d and d["version"] != 1:
            raise ValueError(f"{source}: version: unsupported rig format version {d['version']!r} (expected 1)")
        for k in ("cam1", "cam2", "T_world_cam1", "T_world_cam2"):
            if k not in d:
                raise ValueError(f"{source}: {k}: missing")
        c1, dist1 = _check_intrinsics(d["cam1"], f"{source}: cam1")
        c2, dist2 = _check_intrinsics(d["cam2"], f"{source}: cam2")
        poses = []
        for k in ("T_world_cam1", "T_world_cam2"):
            try:
                arr = np.asarray(d[k], dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"{source}: {k}: expected a 4x4 array of numbers") from None
            poses.append(_check_pose(arr, f"{source}: {k}"))
        return cls.create(c1, c2, poses[0], poses[1], dist1, dist2, source=source)

    @classmethod
    def load(cls, path) -> "StereoRig":
        """Read and validate a ``rig.json``; every problem is a ``ValueError`` naming the file and field."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as e:
            raise ValueError(f"{path}: cannot read rig file ({e.strerror})") from None
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: invalid JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
        return cls.from_dict(d, source=str(path))

    def save(self, path) -> None:
        """Write ``rig.json`` atomically (temporary file in the same folder, then rename)."""
        atomic_write_text(path, json.dumps(self.to_dict(), indent=2))


def _umask() -> int:
    """The process's umask, read without changing it (``os.umask`` can only be read by setting it,
    which would race with other threads creating files); Linux's /proc, else the set-and-restore."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    m = os.umask(0o022)
    os.umask(m)
    return m


def as_created(path_or_fd, directory: bool = False) -> None:
    """Give a temporary file or folder (``tempfile.mkstemp`` / ``mkdtemp`` make them 0600 / 0700)
    the mode a plain ``open`` / ``mkdir`` would have given it, before it is renamed into place: the
    files this package writes atomically are as readable as the user's umask allows, not private."""
    mode = (0o777 if directory else 0o666) & ~_umask()
    if isinstance(path_or_fd, int):
        os.fchmod(path_or_fd, mode)
    else:
        os.chmod(path_or_fd, mode)


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` to ``path`` so that readers see the old file or the whole new one, never a part."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_npz(path, **arrays) -> None:
    """``np.savez_compressed`` of ``arrays`` to ``path``, written atomically (:func:`atomic_write_bytes`)."""
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def atomic_write_folder(path, fill) -> Path:
    """Create or replace the folder ``path`` atomically: ``fill(tmp)`` writes its contents into a
    temporary sibling, which is then renamed onto ``path`` (an existing folder is moved aside
    first and deleted after). On any exception the temporary folder is removed and ``path`` is
    left as it was."""
    import shutil

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    try:
        as_created(tmp, directory=True)
        fill(tmp)
        old = None
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, old)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        as_created(fd)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
