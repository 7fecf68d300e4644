"""A skin-coloured hand and forearm that holds a free-floating tool in the demonstration videos.

The hand is a MuJoCo mocap body of visual-only primitives (``contype = conaffinity = 0``, so it
never touches anything): an ellipsoid palm wrapped round the tool's shaft, four finger capsules
curled round it, a thumb, a wrist ellipsoid and a forearm capsule.  Its pose follows the tool:
the grip point sits on the shaft ``GRIP_Z`` below the tool's mount, the palm's local z axis is
the shaft axis, and the forearm (local +x of the hand body, turned about the shaft) points
towards the demonstrator's shoulder (:data:`SHOULDER`, above the table on the far side from
the cameras), the way a person's arm stays pointed at their body while the wrist turns.

Skin colour: :data:`SKIN_RGB` lies inside the YCrCb skin box the tracker uses
(Cr 133..173, Cb 77..127); the test renders the hand and checks its pixels with OpenCV's
``cv2.cvtColor(..., COLOR_RGB2YCrCb)``.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["SKIN_RGB", "SHOULDER", "GRIP_Z", "hand_body_xml", "hand_pose", "skin_ycrcb"]

SKIN_RGB = (0.86, 0.62, 0.50)  # (219, 158, 128): Y 170, Cr 163, Cb 104
SHOULDER = np.array([0.05, 0.55, 0.45])  # world point the forearm points at
GRIP_Z = 0.045  # grip centre on the tool axis (m from the mount, tool frame)
FOREARM_LEN = 0.26
_SHAFT_R = 0.011


def skin_ycrcb(rgb) -> tuple[float, float, float]:
    """(Y, Cr, Cb) of an RGB colour in [0, 1] (OpenCV's 8-bit YCrCb formula)."""
    r, g, b = (255.0 * np.asarray(rgb, np.float64))[:3]
    y = 0.299 * r + 0.587 * g + 0.114 * b
    return y, (r - y) * 0.713 + 128.0, (b - y) * 0.564 + 128.0


def hand_body_xml(name: str = "hand", rgb=SKIN_RGB) -> str:
    """``<body mocap="true">`` of the hand in its own frame: origin at the grip centre on the
    shaft axis, z along the shaft (towards the tool head), x towards the forearm."""
    col = f"{rgb[0]:.3f} {rgb[1]:.3f} {rgb[2]:.3f} 1"
    vis = 'contype="0" conaffinity="0" group="1" density="0"'
    r = _SHAFT_R
    rows = [f'<body name="{name}" mocap="true" pos="0 0 5">']
    # palm: behind the shaft on the forearm side
    rows.append(f'<geom name="{name}_palm" type="ellipsoid" size="0.018 0.034 0.042" pos="{r + 0.014:.4f} 0 0" rgba="{col}" {vis}/>')
    # four fingers curled round the shaft (stacked along z), each a short chain of two capsules
    for k in range(4):
        z = -0.027 + 0.018 * k
        rad = 0.0085 - 0.0008 * abs(k - 1.5)
        a0 = (r + 0.012, 0.026, z)
        a1 = (-0.002, r + 0.012, z)
        a2 = (-(r + 0.008), 0.004, z)
        rows.append(f'<geom name="{name}_f{k}a" type="capsule" fromto="{a0[0]:.4f} {a0[1]:.4f} {a0[2]:.4f} {a1[0]:.4f} {a1[1]:.4f} {a1[2]:.4f}" '
                    f'size="{rad:.4f}" rgba="{col}" {vis}/>')
        rows.append(f'<geom name="{name}_f{k}b" type="capsule" fromto="{a1[0]:.4f} {a1[1]:.4f} {a1[2]:.4f} {a2[0]:.4f} {a2[1]:.4f} {a2[2]:.4f}" '
                    f'size="{rad * 0.9:.4f}" rgba="{col}" {vis}/>')
    # thumb along the other side of the shaft
    rows.append(f'<geom name="{name}_thumb" type="capsule" fromto="{r + 0.01:.4f} -0.03 -0.03 {-0.004:.4f} {-(r + 0.009):.4f} 0.0" '
                f'size="0.009" rgba="{col}" {vis}/>')
    # wrist and forearm: out along +x, rising towards the shoulder (the mocap pose tilts it)
    rows.append(f'<geom name="{name}_wrist" type="ellipsoid" size="0.03 0.03 0.024" pos="0.055 0 -0.045" rgba="{col}" {vis}/>')
    fx, fz = 0.06 + FOREARM_LEN * math.cos(math.radians(30)), -0.05 - FOREARM_LEN * math.sin(math.radians(30))
    rows.append(f'<geom name="{name}_forearm" type="capsule" fromto="0.06 0 -0.05 {fx:.4f} 0 {fz:.4f}" size="0.03" rgba="{col}" {vis}/>')
    rows.append("</body>")
    return "\n".join(rows)


def hand_pose(T_world_tool: np.ndarray, shoulder: np.ndarray = SHOULDER) -> np.ndarray:
    """World pose ``(4, 4)`` of the hand body holding a tool at ``T_world_tool (4, 4)``.

    Origin: the grip point ``T_world_tool @ (0, 0, GRIP_Z)``; z: the tool's z (shaft axis);
    x: the direction to ``shoulder`` projected perpendicular to the shaft (so the palm is on the
    body's side of the shaft and the forearm leaves towards the shoulder)."""
    T = np.asarray(T_world_tool, np.float64)
    z = T[:3, 2] / np.linalg.norm(T[:3, 2])
    p = T[:3, 3] + GRIP_Z * z
    to_s = np.asarray(shoulder, np.float64) - p
    x = to_s - (to_s @ z) * z
    if np.linalg.norm(x) < 1e-6:  # shaft pointing at the shoulder: any perpendicular
        x = np.cross(z, [1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    # z x x, written out (np.cross costs ~50 us on 3-vectors; this is called every physics step),
    # with np.cross's own operations, so the result is the same to the bit
    y = np.array([z[1] * x[2] - z[2] * x[1], z[2] * x[0] - z[0] * x[2], z[0] * x[1] - z[1] * x[0]])
    out = np.eye(4)
    out[:3, :3] = np.stack([x, y, z], 1)
    out[:3, 3] = p
    return out


def _check_skin():  # the constant must stay inside the tracker's skin box
    _, cr, cb = skin_ycrcb(SKIN_RGB)
    assert 133 <= cr <= 173 and 77 <= cb <= 127, (cr, cb)


_check_skin()
del _check_skin
