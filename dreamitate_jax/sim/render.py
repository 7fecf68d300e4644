"""Render the rig's two cameras with MuJoCo's OpenGL renderer: RGB, metric depth, segmentation.

Backend: ``$MUJOCO_GL`` (``osmesa`` on CPU -- needs ``libosmesa6`` --, ``egl`` on GPU); when
unset we use ``osmesa``.  The GL context is created here explicitly, so it does not matter
whether ``mujoco`` was imported before ``MUJOCO_GL`` was set.

Camera conversion.  :class:`dreamitate_jax.camera.StereoRig` uses OpenCV cameras (x right,
y down, z forward); MuJoCo cameras look along -z with y up, so
``T_world_mjcam = T_world_cvcam @ diag(1, -1, -1, 1)``.  The intrinsics go into MuJoCo's
camera-intrinsics attributes (``resolution``, ``focalpixel``, ``principalpixel``,
``sensorsize``), so ``fx != fy`` and an off-centre principal point are rendered exactly.
MuJoCo's principal offset is measured from the image centre, which in OpenCV's pixel-centre
convention is ``((W - 1) / 2, (H - 1) / 2)``; MuJoCo's y offset points up.  The projection test
(``tests/sim/test_render.py``) checks that a world point projected with ``StereoRig`` lands on
its rendered pixel in both views.
"""

from __future__ import annotations

import os
from typing import Sequence

import mujoco
import numpy as np

__all__ = ["camera_xml", "mj_camera_pose", "visual_xml", "Renderer", "render_rig"]

_PIXEL_PITCH = 1e-6  # m per pixel of the virtual sensor (any value works: only ratios matter)


def mj_camera_pose(T_world_cvcam: np.ndarray):
    """(pos (3,), quat (4,) wxyz) of the MuJoCo camera equal to an OpenCV camera-to-world pose."""
    T = np.asarray(T_world_cvcam, np.float64) @ np.diag([1.0, -1.0, -1.0, 1.0])
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, T[:3, :3].reshape(-1))
    return T[:3, 3].copy(), q


def camera_xml(rig, names: Sequence[str] = ("cam1", "cam2")) -> str:
    """``<camera>`` elements (for ``<worldbody>``) of both rig cameras."""
    out = []
    for view, name in zip((1, 2), names):
        intr = rig.intrinsics(view)
        pos, quat = mj_camera_pose(np.asarray(rig.T_world_cam(view), np.float64))
        W, H = int(intr.width), int(intr.height)
        px = (W - 1) / 2.0 - float(intr.cx)  # (sign found by rendering: see the module doc)
        py = (H - 1) / 2.0 - float(intr.cy)  # MuJoCo's image y points up
        out.append(
            f'<camera name="{name}" mode="fixed" pos="{pos[0]:.9g} {pos[1]:.9g} {pos[2]:.9g}" '
            f'quat="{quat[0]:.9g} {quat[1]:.9g} {quat[2]:.9g} {quat[3]:.9g}" '
            f'resolution="{W} {H}" sensorsize="{W * _PIXEL_PITCH:.9g} {H * _PIXEL_PITCH:.9g}" '
            f'focalpixel="{float(intr.fx):.9g} {float(intr.fy):.9g}" '
            f'principalpixel="{px:.9g} {py:.9g}"/>'
        )
    return "\n".join(out)


def visual_xml(width: int = 1280, height: int = 720) -> str:
    """``<visual>`` block: offscreen buffer of the camera size, clip planes suited to a table."""
    return (
        f'<visual><global offwidth="{width}" offheight="{height}"/>'
        '<quality shadowsize="2048"/><map znear="0.01" zfar="50"/>'
        '<headlight ambient="0.3 0.3 0.3" diffuse="0.4 0.4 0.4" specular="0.1 0.1 0.1"/></visual>'
    )


def _gl_context(width: int, height: int):
    backend = os.environ.get("MUJOCO_GL", "").lower().strip() or "osmesa"
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    elif backend in ("glfw", "glx", "1", "on", "true", "enable", "enabled"):
        from mujoco.glfw import GLContext
    else:
        raise ValueError(f"MUJOCO_GL: unsupported rendering backend {backend!r} (osmesa, egl, glfw)")
    ctx = GLContext(width, height)
    ctx.make_current()
    return ctx


class Renderer:
    """Offscreen renderer of one compiled model at ``width x height``.

    ``render(data, camera) -> dict(rgb (H, W, 3) uint8, depth (H, W) float32 metres along the
    optical axis, seg (H, W) int32 geom id or -1 for background)``.
    """

    def __init__(self, model: mujoco.MjModel, width: int = 1280, height: int = 720, max_geom: int = 5000):
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(
                f"model <visual><global offwidth/offheight>: {model.vis.global_.offwidth}x"
                f"{model.vis.global_.offheight} is smaller than the requested {width}x{height}"
            )
        self.model, self.width, self.height = model, width, height
        self._ctx = _gl_context(width, height)
        self._scene = mujoco.MjvScene(model, maxgeom=max_geom)
        self._opt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._rect = mujoco.MjrRect(0, 0, width, height)

    def _camera_id(self, camera) -> int:
        if isinstance(camera, str):
            cid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
            if cid < 0:
                raise ValueError(f"camera: no camera named {camera!r} in the model")
            return cid
        return int(camera)

    def render(self, data: mujoco.MjData, camera, rgb: bool = True, depth: bool = True, seg: bool = True) -> dict:
        self._ctx.make_current()
        self._cam.fixedcamid = self._camera_id(camera)
        mujoco.mjv_updateScene(self.model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        H, W = self.height, self.width
        out = {}
        if rgb:
            img = np.empty((H, W, 3), np.uint8)
            mujoco.mjr_render(self._rect, self._scene, self._con)
            mujoco.mjr_readPixels(img, None, self._rect, self._con)
            out["rgb"] = np.flipud(img).copy()
        if depth or seg:
            flags = self._scene.flags.copy()
            self._scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
            self._scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
            try:
                ids = np.empty((H, W, 3), np.uint8)
                zbuf = np.empty((H, W), np.float32)
                mujoco.mjr_render(self._rect, self._scene, self._con)
                mujoco.mjr_readPixels(ids, zbuf, self._rect, self._con)
            finally:
                np.copyto(self._scene.flags, flags)
            if depth:
                out["depth"] = np.flipud(self._metric_depth(zbuf)).copy()
            if seg:
                code = ids[..., 0].astype(np.int64) + (ids[..., 1].astype(np.int64) << 8) + (
                    ids[..., 2].astype(np.int64) << 16
                )
                lut = np.full(self._scene.ngeom + 2, -1, np.int32)
                for g in self._scene.geoms[: self._scene.ngeom]:
                    if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                        lut[g.segid + 1] = g.objid
                code = np.clip(code, 0, lut.shape[0] - 1)
                out["seg"] = np.flipud(lut[code]).copy()
        return out

    def _metric_depth(self, zbuf: np.ndarray) -> np.ndarray:
        # Window depth of a perspective frustum with clip planes n, f: d = f (z - n) / (z (f - n))
        # (depth 0 at the near plane), or 1 - that with reversed Z (mjDEPTH_ZEROFAR, used
        # where the GL supports it; OSMesa does not).  Inverted to z along the optical axis.
        extent = self.model.stat.extent
        n = float(self.model.vis.map.znear * extent)
        f = float(self.model.vis.map.zfar * extent)
        dz = zbuf.astype(np.float64)
        if self._con.readDepthMap == mujoco.mjtDepthMap.mjDEPTH_ZEROFAR:
            dz = 1.0 - dz
        z = n * f / (f - dz * (f - n))
        z[dz >= 1.0] = np.inf  # background: nothing before the far plane
        return z.astype(np.float32)

    def close(self):
        if self._ctx is not None:
            self._ctx.make_current()
            self._con.free()
            self._ctx.free()
            self._ctx = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown: GL libraries may already be unloaded
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def render_rig(model: mujoco.MjModel, data: mujoco.MjData, renderer: Renderer | None = None,
               cameras: Sequence[str] = ("cam1", "cam2")) -> dict:
    """Render both rig cameras: ``dict(rgb (2, H, W, 3) uint8, depth (2, H, W) float32,
    seg (2, H, W) int32)``."""
    own = renderer is None
    r = Renderer(model) if own else renderer
    try:
        views = [r.render(data, c) for c in cameras]
    finally:
        if own:
            r.close()
    return {k: np.stack([v[k] for v in views]) for k in views[0]}
