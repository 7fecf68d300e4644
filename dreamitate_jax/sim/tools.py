"""The four tools of the paper's Figure 3, as CAD meshes we generate and as MJCF bodies.

Tools: ``gripper_left`` / ``gripper_right`` (rotation, one per xArm 7, bimanual), ``scooper``
(scooping, xArm 7), ``brush`` (sweeping, UR5e), ``pusher`` (push-shape, UR5e).

Tool frame (all tools): origin at the **mount point** -- the centre of the mount disc's face
that bolts onto the robot flange --, +z along the tool axis away from the flange (the flange's
own z), x / y as drawn below.  The tool frame equals the arm's ``flange`` site frame, so a
tracked tool pose is directly an IK target.  Units: metres.

* ``pusher``: disc, shaft, a flat paddle (80 mm wide along y, 20 mm thick along x: it pushes
  along +x) ending 180 mm from the mount.
* ``brush``: disc, shaft, head block and bristle block (110 x 32 mm footprint, x = long side)
  ending 175 mm from the mount.
* ``scooper``: disc, shaft, a shovel-like scoop at the shaft's end: a 60 x 60 mm blade (its
  back face at x = -23 mm) with side walls and a back wall at the shaft end, open towards +x
  and at the far end (+z): drag it along +z, blade down, and particles ride onto it.
* ``gripper_left`` / ``gripper_right``: disc, shaft, a finger block with a rubber pad on its +x
  (left) / -x (right) face and a tab on its back, off-centre towards +y (it breaks the block's
  180 deg symmetry about the tool axis, so that the tracker can tell the pad side); two arms
  pinch an object between their pads.

Each tool is a union of primitives (``ToolSpec.parts``).  ``tool_mesh`` fuses them with
manifold3d into one watertight mesh (the CAD model the tracker uses, exported by
``python -m dreamitate_jax.sim.tools`` to ``assets/tools/<name>.obj`` and ``.stl``); the MJCF
body renders exactly these primitives (visual, group 2) and collides with a few boxes /
capsules (``ToolSpec.collision``: MJX-friendly, no meshes).
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import numpy as np

__all__ = ["ToolSpec", "TOOLS", "tool_spec", "tool_mesh", "tool_body_xml", "export_tool_meshes",
           "ASSET_DIR", "tool_mesh_path"]

ASSET_DIR = Path(__file__).resolve().parents[2] / "assets" / "tools"


@dataclasses.dataclass(frozen=True)
class ToolSpec:
    """parts / collision: tuples of primitives in the tool frame:
    ("box", centre (3,), half-sizes (3,)), ("cyl", z0, z1, radius) (a cylinder on the z axis),
    ("capsule", p0 (3,), p1 (3,), radius).
    rgba: the tool's colour; tip_points (K, 3): lowest points (safety limit);
    tracked: the part the paper tracks (Appendix D: scooper handle; brush/pusher without
    handle); mass (kg); friction (sliding); accents: ``(primitive, rgba)`` pairs, visual-only
    parts in a colour of their own (the scooper's cup lining), carried by the CAD mesh as
    per-face colours, so a tracker can tell the tool from its near-symmetric turned copy."""

    name: str
    arm: str
    rgba: tuple
    parts: tuple
    collision: tuple
    tip_points: tuple
    tracked: str
    mass: float = 0.25
    friction: float = 0.8
    accents: tuple = ()


def _ring(r, z, n=8, x0=0.0):
    return tuple((x0 + r * math.cos(2 * math.pi * k / n), r * math.sin(2 * math.pi * k / n), z) for k in range(n))


def _corners(hx, hy, z, cx=0.0):
    return tuple((cx + sx * hx, sy * hy, z) for sx in (-1, 1) for sy in (-1, 1))


_MOUNT = ("cyl", 0.0, 0.01, 0.032)
SCOOPER_LINING = (0.15, 0.35, 0.95, 1.0)
# a blue lining, 1 mm thick, on the scooper's inner cup faces (its opening is towards +x): the
# accents of the two-tone scooper (:func:`two_tone_scooper`), not the default tool. Seen small
# (192x112) the cup is nearly symmetric about the handle and the tracker can pour the wrong way
# round (-80 deg for +100 deg); the lining's colour shows which way the cup opens, but left
# unknown to the silhouette it costs more than its colour gives back (experiments/RESULTS.md)
SCOOPER_LINING_PARTS = (
    ("box", (-0.0165, 0.0, 0.1715), (0.0005, 0.027, 0.0285)),  # on the cup bottom
    ("box", (0.002, 0.0265, 0.1715), (0.018, 0.0005, 0.0285)),  # on the side walls
    ("box", (0.002, -0.0265, 0.1715), (0.018, 0.0005, 0.0285)),
    ("box", (0.002, 0.0, 0.1435), (0.018, 0.026, 0.0005)),  # on the back wall
)


def _gripper(name, side, rgba):
    pad_x = side * 0.0175
    # a tab on the back of the finger block, off the tool axis: without it the tool differs from
    # its own 180 deg turn about its axis only by the 5 mm pad, which the tracker could not tell
    # apart when the hand hid part of the pad
    tab = ("box", (-side * 0.025, 0.012, 0.132), (0.01, 0.013, 0.012))
    return ToolSpec(
        name=name,
        arm="xarm7",
        rgba=rgba,
        parts=(
            _MOUNT,
            ("cyl", 0.01, 0.12, 0.01),
            ("box", (0.0, 0.0, 0.14), (0.015, 0.025, 0.02)),
            ("box", (pad_x, 0.0, 0.14), (0.0025, 0.025, 0.02)),
            tab,
        ),
        collision=(("box", (side * 0.0025, 0.0, 0.14), (0.0175, 0.025, 0.02)), tab),
        tip_points=_corners(0.02, 0.025, 0.16),
        tracked="whole tool",
        friction=1.5,
    )


TOOLS = {
    "pusher": ToolSpec(
        name="pusher",
        arm="ur5e",
        rgba=(0.95, 0.85, 0.1, 1.0),
        parts=(_MOUNT, ("cyl", 0.01, 0.14, 0.01), ("box", (0.0, 0.0, 0.16), (0.01, 0.04, 0.02))),
        collision=(("box", (0.0, 0.0, 0.16), (0.01, 0.04, 0.02)),),
        tip_points=_corners(0.01, 0.04, 0.18),
        tracked="head (without the handle)",
        friction=0.5,
    ),
    "brush": ToolSpec(
        name="brush",
        arm="ur5e",
        rgba=(0.85, 0.2, 0.75, 1.0),
        parts=(
            _MOUNT,
            ("cyl", 0.01, 0.12, 0.01),
            ("box", (0.0, 0.0, 0.135), (0.06, 0.02, 0.015)),
            ("box", (0.0, 0.0, 0.1625), (0.055, 0.016, 0.0125)),
        ),
        collision=(("box", (0.0, 0.0, 0.1475), (0.06, 0.02, 0.0275)),),
        tip_points=_corners(0.055, 0.016, 0.175),
        tracked="head (without the handle)",
        friction=0.6,
    ),
    "scooper": ToolSpec(
        name="scooper",
        arm="xarm7",
        rgba=(0.15, 0.8, 0.25, 1.0),
        parts=(
            _MOUNT,
            ("cyl", 0.01, 0.142, 0.008),
            ("box", (-0.02, 0.0, 0.17), (0.003, 0.03, 0.03)),  # cup bottom
            ("box", (0.0, 0.0285, 0.17), (0.02, 0.0015, 0.03)),  # side walls
            ("box", (0.0, -0.0285, 0.17), (0.02, 0.0015, 0.03)),
            ("box", (0.0, 0.0, 0.1415), (0.02, 0.03, 0.0015)),  # back wall (shaft end)
        ),
        collision=(
            ("box", (-0.02, 0.0, 0.17), (0.003, 0.03, 0.03)),
            ("box", (0.0, 0.0285, 0.17), (0.02, 0.0015, 0.03)),
            ("box", (0.0, -0.0285, 0.17), (0.02, 0.0015, 0.03)),
            ("box", (0.0, 0.0, 0.1415), (0.02, 0.03, 0.0015)),
        ),
        tip_points=_corners(0.023, 0.03, 0.2) + _corners(0.023, 0.03, 0.14),
        tracked="handle",
        mass=0.15,
        friction=0.6,
    ),
    "gripper_left": _gripper("gripper_left", 1.0, (1.0, 0.5, 0.05, 1.0)),
    "gripper_right": _gripper("gripper_right", -1.0, (0.05, 0.75, 0.85, 1.0)),
}


def two_tone_scooper() -> ToolSpec:
    """The scooper with its cup lined in blue (``SCOOPER_LINING_PARTS``): a tool with accents, for
    the tracker's colour check (``tracking.track.TrackConfig.color_select``)."""
    return dataclasses.replace(TOOLS["scooper"], name="scooper_two_tone",
                               accents=tuple((p, SCOOPER_LINING) for p in SCOOPER_LINING_PARTS))


def tool_spec(name) -> ToolSpec:
    """The :class:`ToolSpec` of tool ``name`` (a spec given instead is returned as it is: the
    mesh and MJCF builders take either)."""
    if isinstance(name, ToolSpec):
        return name
    if name not in TOOLS:
        raise ValueError(f"tool name: unknown tool {name!r}; expected one of {sorted(TOOLS)}")
    return TOOLS[name]


def tool_mesh_path(name: str, ext: str = "obj") -> Path:
    tool_spec(name)
    return ASSET_DIR / f"{name}.{ext}"


def _part_mesh(part, sections: int = 32):
    import trimesh

    kind = part[0]
    if kind == "box":
        _, c, h = part
        return trimesh.creation.box(extents=2 * np.asarray(h), transform=trimesh.transformations.translation_matrix(c))
    if kind == "cyl":
        _, z0, z1, r = part
        return trimesh.creation.cylinder(
            radius=r, height=z1 - z0, sections=sections,
            transform=trimesh.transformations.translation_matrix((0, 0, (z0 + z1) / 2)),
        )
    if kind == "capsule":
        _, p0, p1, r = part
        p0, p1 = np.asarray(p0), np.asarray(p1)
        h = float(np.linalg.norm(p1 - p0))
        m = trimesh.creation.capsule(height=h, radius=r, count=[sections, sections // 2])
        m.apply_translation((p0 + p1) / 2)
        return m
    raise ValueError(f"tool part: unknown primitive {kind!r}")


def _inside(part, pts, tol):
    """``(N,) bool``: points ``(N, 3)`` inside primitive ``part`` grown by ``tol`` (boxes only)."""
    if part[0] != "box":
        raise ValueError(f"tool accent: only boxes are supported, got {part[0]!r}")
    _, c, h = part
    return np.all(np.abs(pts - np.asarray(c)) <= np.asarray(h) + tol, axis=-1)


def tool_mesh(name):
    """Watertight ``trimesh.Trimesh`` of tool ``name`` (tool frame, metres, face colour = rgba)."""
    import trimesh

    spec = tool_spec(name)
    parts = [_part_mesh(p) for p in spec.parts] + [_part_mesh(p) for p, _ in spec.accents]
    mesh = trimesh.boolean.union(parts, engine="manifold")
    mesh.merge_vertices()
    colours = np.tile((np.asarray(spec.rgba) * 255).astype(np.uint8), (len(mesh.faces), 1))
    centres = mesh.triangles_center
    for part, rgba in spec.accents:  # a face on an accent's surface takes its colour
        colours[_inside(part, centres, 1e-6)] = (np.asarray(rgba) * 255).astype(np.uint8)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, face_colors=colours)
    if not mesh.is_watertight:
        raise RuntimeError(f"tool {spec.name}: generated mesh is not watertight")
    return mesh


def export_tool_meshes(out_dir: str | os.PathLike = ASSET_DIR, names=None) -> list[Path]:
    """Write ``<name>.obj`` (vertex colours) and ``<name>.stl`` for every tool (or those in
    ``names``: tool names or :class:`ToolSpec` s); returns paths. OBJ colours are per vertex: a
    tool with accents is written with its vertices split along the colour seams, so every face
    reads back its own colour exactly (readers that merge coincident vertices, as
    :func:`tracking.mesh.load_mesh` does, get the watertight mesh back)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for spec in (tool_spec(n) for n in (TOOLS if names is None else names)):
        name = spec.name
        mesh = tool_mesh(spec)
        for ext in ("obj", "stl"):
            p = out / f"{name}.{ext}"
            tmp = out / f".{name}.tmp.{ext}"
            if ext == "obj":
                m = mesh
                if spec.accents:
                    m = mesh.copy()
                    m.unmerge_vertices()
                text = m.export(file_type="obj", include_color=True, include_normals=False)
                tmp.write_text(text)
            else:
                tmp.write_bytes(mesh.export(file_type="stl"))
            os.replace(tmp, p)
            paths.append(p)
    return paths


def _fmt(v):
    return " ".join(f"{float(x):.6g}" for x in v)


def _geom_xml(part, name, rgba, extra):
    kind = part[0]
    if kind == "box":
        _, c, h = part
        return f'<geom name="{name}" type="box" pos="{_fmt(c)}" size="{_fmt(h)}" rgba="{rgba}" {extra}/>'
    if kind == "cyl":
        _, z0, z1, r = part
        return (f'<geom name="{name}" type="cylinder" pos="0 0 {(z0 + z1) / 2:.6g}" '
                f'size="{r:.6g} {(z1 - z0) / 2:.6g}" rgba="{rgba}" {extra}/>')
    if kind == "capsule":
        _, p0, p1, r = part
        return f'<geom name="{name}" type="capsule" fromto="{_fmt(p0)} {_fmt(p1)}" size="{r:.6g}" rgba="{rgba}" {extra}/>'
    raise ValueError(f"tool part: unknown primitive {kind!r}")


def tool_body_xml(name, prefix: str = "") -> str:
    """Geoms of tool ``name`` in the tool frame, to go inside the arm's ``tool_mount`` body.

    Visual geoms ``{prefix}tool_vis<i>`` (group 2, no contacts) draw the CAD primitives;
    collision geoms ``{prefix}tool_col<i>`` (group 3, invisible) carry the tool's mass and
    friction.  A site ``{prefix}tool_site`` marks the tool frame."""
    spec = tool_spec(name)
    rgba = _fmt(spec.rgba)
    rows = [f'<site name="{prefix}tool_site" pos="0 0 0" size="0.005" rgba="{rgba}"/>']
    vis = [(p, rgba) for p in spec.parts] + [(p, _fmt(c)) for p, c in spec.accents]
    for i, (p, col) in enumerate(vis):
        rows.append(_geom_xml(p, f"{prefix}tool_vis{i}", col, 'contype="0" conaffinity="0" density="0" group="2"'))
    mass = spec.mass / len(spec.collision)
    for i, p in enumerate(spec.collision):
        rows.append(_geom_xml(
            p, f"{prefix}tool_col{i}", "0 0 0 0",
            f'contype="1" conaffinity="1" mass="{mass:.6g}" friction="{spec.friction} 0.005 0.0001" group="3"',
        ))
    return "\n".join(rows)


if __name__ == "__main__":
    for p in export_tool_meshes():
        print(p, p.stat().st_size, "bytes")
