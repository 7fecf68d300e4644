"""Benchmark: the contour silhouette render and its forward-mode Jacobian (one LM step's work).

Times, on a batch of poses of a shipped tool, (a) the render alone and (b) ``jax.linearize`` plus
six JVPs (what ``refine.lm_refine_multi`` does per iteration), for our renderer
(``raster.render``, ``aggregation="contour"``, with and without the tracker's edge budget) and for
the reference formulation measured in the same run: the plain minimum over every edge's distance
(JAX differentiates the min itself) and the point-in-face test on a ``(P, F, 3)`` array -- the
rasteriser as it was before 2026-12-17. Also checks that the silhouettes agree.

    python benchmarks/raster.py                       # the tracker's small-frame settings: 48 px, 200 faces
    python benchmarks/raster.py --size 96 --faces 400 # its full-size settings
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "tracking"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from dreamitate_jax import geometry as geo  # noqa: E402
from dreamitate_jax.sim import tools  # noqa: E402
from dreamitate_jax.tracking import raster as R  # noqa: E402
from dreamitate_jax.tracking.mesh import decimate, load_mesh  # noqa: E402
from dreamitate_jax.tracking.refine import apply_increment, super_fibonacci_rotations  # noqa: E402
from dreamitate_jax.tracking.track import contour_edge_budget  # noqa: E402
from contour_ref import reference_contour_sil  # noqa: E402  (tests/tracking: the definition)


def _best(fn, x, repeats):
    jax.block_until_ready(fn(x))
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(x))
        ts.append(time.perf_counter() - t)
    return min(ts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tool", default="pusher")
    ap.add_argument("--size", type=int, default=48, help="render side (px)")
    ap.add_argument("--faces", type=int, default=200)
    ap.add_argument("--poses", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)

    mesh = decimate(load_mesh(tools.tool_mesh_path(a.tool), "m"), a.faces)
    S, sigma = a.size, 1.0
    cam = jnp.array([160.0, 160.0, 96.0, 56.0])
    rng = np.random.default_rng(0)
    q = rng.normal(size=(a.poses, 4))
    Rs = geo.quat_to_matrix(jnp.asarray(q / np.linalg.norm(q, axis=1, keepdims=True), jnp.float32))
    Ts = jax.vmap(lambda r: geo.make_pose(r, jnp.array([0.0, 0.0, 0.5])))(Rs)
    k = contour_edge_budget((mesh,), jnp.asarray(super_fibonacci_rotations(256)), 2.0)

    def ours(max_edges):
        def sil(T):
            crop = R.crop_from_bbox(R.projected_bbox(mesh, jax.lax.stop_gradient(T), cam), S, 1.3)
            cfg = R.RasterConfig(size=S, tile=S * S, with_color=False, aggregation="contour", max_edges=max_edges)
            return R.render(mesh, T, cam, crop, sigma, cfg).sil
        return sil

    def ref(T):
        crop = R.crop_from_bbox(R.projected_bbox(mesh, jax.lax.stop_gradient(T), cam), S, 1.3)
        return reference_contour_sil(mesh, T, cam, crop, S, sigma)

    def lin(f):
        def one(T):
            r0, jvp = jax.linearize(lambda xi: f(apply_increment(T, xi)).reshape(-1), jnp.zeros(6))
            return r0, jax.vmap(jvp)(jnp.eye(6))
        return jax.jit(jax.vmap(one))

    variants = {"reference (plain min)": ref, "ours, all edges": ours(None), f"ours, {k} edges": ours(k)}
    rows, sil_ref = {}, None
    for name, f in variants.items():
        fwd = jax.jit(jax.vmap(f))
        s = np.asarray(fwd(Ts))
        sil_ref = s if sil_ref is None else sil_ref
        rows[name] = dict(render_ms=1e3 * _best(fwd, Ts, a.repeats) / a.poses,
                          linearize_6jvp_ms=1e3 * _best(lin(f), Ts, a.repeats) / a.poses,
                          max_abs_sil_diff=float(np.abs(s - sil_ref).max()))
    base = rows["reference (plain min)"]
    for name, r in rows.items():
        r["render_speedup"] = base["render_ms"] / r["render_ms"]
        r["linearize_speedup"] = base["linearize_6jvp_ms"] / r["linearize_6jvp_ms"]
        print(f"{name:24s} render {r['render_ms']:7.2f} ms ({r['render_speedup']:4.1f}x)  linearize+6 JVPs "
              f"{r['linearize_6jvp_ms']:7.2f} ms ({r['linearize_speedup']:4.1f}x)  |sil diff| {r['max_abs_sil_diff']:.1e}")
    info = dict(device=jax.devices()[0].device_kind, tool=a.tool, size=S, faces=int(mesh.faces.shape[0]),
                edges=int(mesh.edge_faces.shape[0]), edge_budget=k, poses=a.poses, rows=rows)
    print(json.dumps(info))
    if a.out:
        Path(a.out).write_text(json.dumps(info, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
