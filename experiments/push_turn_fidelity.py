"""Do the push-shape demonstrator's arc pushes turn the shape as planned?

The demonstrator plans pushes with a kinematic model: the shape follows the paddle, so an arc
push of length S that turns the paddle by dtheta turns the shape by dtheta.  Two measurements:

1. ``--demos N``: the first-attempt demonstrations of N training scenes (up to 3 steps, as
   collected).  For every push the shape's pose when it was planned is recorded
   (``metrics.choices[k].pose``); the next push's pose (or the final pose) gives what the push
   did.  Reported per arc push (|planned turn| > 5 deg, S > 2 cm): turn done / turn planned, and
   the same split by whether the episode succeeded.
2. ``--probe``: every stable face of every shape, pushed alone in the demonstrator's world (an
   8 cm arc turning +20 and -20 deg at 0.12 m/s, from one fixed pose), the turn done / planned.

    python experiments/push_turn_fidelity.py --demos 50 --probe --out out/push_turn_fidelity.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _wrap_deg(a: float) -> float:
    return math.degrees((a + math.pi) % (2 * math.pi) - math.pi)


def demo_pushes(n: int, split: str = "train", steps: int = 3) -> list:
    from dreamitate_jax.collect import episode_seed
    from dreamitate_jax.sim import demonstrator as dm

    rows = []
    for i in range(n):
        try:
            r = dm.run_demonstration("push_shape", episode_seed(0, i), split, cfg=dm.DemoConfig(steps=steps))
        except RuntimeError:
            continue
        ch = r.metrics["choices"]
        poses = [c["pose"] for c in ch] + [r.metrics["final_pose"]]
        for k, c in enumerate(ch):
            done = _wrap_deg(poses[k + 1][2] - poses[k][2])
            rows.append(dict(scene=i, shape=r.scene.meta["shape"], face_deg=c["face_deg"], length_m=c["length_m"],
                             planned_deg=c["turn_deg"], done_deg=round(done, 2), success=bool(r.success)))
    return rows


def probe(name: str, face, turn: float, S: float = 0.08, v: float = 0.12, start=(0.0, -0.02, 0.3)) -> float:
    """One arc push on ``face`` of shape ``name`` alone in the demonstrator's world; returns the
    turn done over the turn planned."""
    import mujoco

    from dreamitate_jax.sim import demonstrator as dm
    from dreamitate_jax.sim.tasks import push_shape as ps

    split = "train" if name in ps.TRAIN_SHAPES else "test"
    sc = ps.make_scene(dm.scene_key(0), split, shape=name, reachable_only=False)
    m = dm.demo_model("push_shape", sc, hand=False)
    d = mujoco.MjData(m)
    adr = m.jnt_qposadr[m.joint("shape_free").id]
    mujoco.mj_forward(m, d)
    d.qpos[adr:adr + 2] = start[:2]
    d.qpos[adr + 3:adr + 7] = [math.cos(start[2] / 2), 0.0, 0.0, math.sin(start[2] / 2)]
    mujoco.mj_forward(m, d)
    tool = m.body_mocapid[m.body(dm.tool_body_names(sc)[0]).id]
    q4 = np.zeros(4)

    def yaw():
        return float(ps.object_pose(d.qpos[adr:adr + 7])[2])

    def put(entry):
        T = dm._pose_T(entry)
        mujoco.mju_mat2Quat(q4, T[:3, :3].reshape(-1))
        d.mocap_pos[tool], d.mocap_quat[tool] = T[:3, 3], q4

    cur = np.array([d.qpos[adr], d.qpos[adr + 1], yaw()])
    segs, first = dm._push_segments(cur, (face[0], face[1], S, turn, face[2]), v, lambda: 1.0)
    put(first)
    for seg in segs:
        t0 = d.time
        while d.time < t0 + seg.dur:
            tau = min((d.time - t0) / seg.dur, 1.0)
            put(seg.fn(tau if seg.raw else float(dm.min_jerk(tau)), d))
            mujoco.mj_step(m, d)
    t_rest = d.time + 0.4
    while d.time < t_rest:
        mujoco.mj_step(m, d)
    return _wrap_deg(yaw() - cur[2]) / math.degrees(turn)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--demos", type=int, default=50, help="training scenes to demonstrate (0: none)")
    p.add_argument("--probe", action="store_true", help="also probe every face of every shape alone")
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    a = p.parse_args(argv)
    from dreamitate_jax.sim import demonstrator as dm
    from dreamitate_jax.sim.tasks import push_shape as ps

    res = {}
    t0 = time.time()
    if a.demos:
        rows = demo_pushes(a.demos)
        arcs = [r for r in rows if abs(r["planned_deg"]) > 5 and r["length_m"] > 0.02]
        ratio = np.array([r["done_deg"] / r["planned_deg"] for r in arcs])
        ok = np.array([r["success"] for r in arcs])
        res["demos"] = dict(
            scenes=a.demos, pushes=len(rows), arcs=len(arcs),
            arcs_within_30pct=int(np.sum(np.abs(ratio - 1) <= 0.3)), arcs_under_half=int(np.sum(ratio < 0.5)),
            failed_episodes_arcs=int(np.sum(~ok)), failed_episodes_arcs_under_half=int(np.sum(~ok & (ratio < 0.5))),
            ok_episodes_arcs=int(np.sum(ok)), ok_episodes_arcs_under_half=int(np.sum(ok & (ratio < 0.5))),
            seconds=round(time.time() - t0, 1))
        print(json.dumps(res["demos"]), flush=True)
        res["demo_pushes"] = rows
    if a.probe:
        t1 = time.time()
        gains = {}
        for name in list(ps.TRAIN_SHAPES) + list(ps.TEST_SHAPES):
            faces = dm.push_faces(np.asarray(ps.shape_boxes(name)))
            gains[name] = [dict(face_deg=round(math.degrees(f[0]), 1),
                                ccw=round(probe(name, f, math.radians(20.0)), 2),
                                cw=round(probe(name, f, math.radians(-20.0)), 2)) for f in faces]
        flat = [g for v in gains.values() for g in v for g in (g["ccw"], g["cw"])]
        bad = {k: [g["face_deg"] for g in v if min(g["ccw"], g["cw"]) < 0.5] for k, v in gains.items()}
        res["probe"] = dict(shapes=len(gains), face_directions=len(flat),
                            within_30pct=int(np.sum(np.abs(np.array(flat) - 1) <= 0.3)),
                            under_half=int(np.sum(np.array(flat) < 0.5)),
                            faces_under_half={k: v for k, v in bad.items() if v}, seconds=round(time.time() - t1, 1))
        print(json.dumps(res["probe"]), flush=True)
        res["probe_faces"] = gains
    if a.out:
        from dreamitate_jax.camera import atomic_write_text

        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(a.out, json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
