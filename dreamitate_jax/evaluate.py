"""``dreamitate evaluate``: closed-loop evaluation of a policy on held-out simulated scenes.

For each trial (a test scene built from ``(seed, trial index)``):

1. **observe** -- both rig cameras are rendered with MuJoCo with the robot arm *and its tool*
   hidden (their geoms are moved to a geom group the renderer does not draw): the paper moves
   the robot out of view before taking the image, and the training videos show the scene
   without the robot (frame 0 is the empty scene). Between chunks the arm is moved back to its
   home posture (out of the way) before the next image is taken;
2. **plan** -- the policy (:class:`dreamitate_jax.policy.DreamitatePolicy`) turns the stereo
   pair into ``--samples`` plans; generation is batched across the trials of a block and their
   rollouts (one compiled program per batch size);
3. **check** -- a plan whose tracking failed is never executed: it is re-sampled up to
   ``--resample`` times, then skipped (the scene is left as it is for that chunk); every
   flagged plan and its reason goes to ``results.json``;
4. **execute** -- the plans run in MJX (``--backend mjx``: one ``jit(vmap(...))`` per object
   shape -- trials sharing a shape share a model and are one batched call; different shapes
   are different models) or MuJoCo's C simulator (``--backend c``: the same IK, joint-space
   interpolation and physics step, one trial at a time; the fast path on a CPU);
   ``--backend auto`` picks MJX on a GPU and C on a CPU;
5. **re-plan** -- multi-step tasks re-observe after every executed chunk (``--chunks``; the
   paper's push-shape is multi-step), each rollout from its own state;
6. **score** -- push-shape (paper, Section 4 and Appendix B): after every chunk, the IoU of the
   object's camera-1 silhouette with the target's (at the paper's 1280x720 camera 1) and the
   rotation error; a rollout scores the step of highest IoU; a trial scores the best of its
   rollouts (``push_shape.best_of``; the paper: best of 4). The other tasks: success of the
   executed chunk (a trial succeeds if any rollout did).

Outputs in ``--out``: ``trials/trial_<i>.json`` (+ ``.npz`` with plans and recorded states;
a rerun skips finished trials), ``results.json`` (mIoU, mean rotation error, per trial,
flagged plans, seconds; rewritten after every block with ``complete: false`` until the last),
``figures/trial_<i>.png`` (the input image with the target overlay and the executed tool
trajectory projected, above a strip of the generated stereo video), and
``videos/trial_<i>.mp4`` (the best rollout's execution rendered from the recorded states).

Tasks plug in through :class:`TaskAdapter` (scene, metric, tools, shared-model key, the
paper's trial counts and Table 2 figures). All four are registered: push-shape (mIoU and
rotation error over 32 trials, best of 4 rollouts of 2 chunks) and the success-rate tasks over
40 trials of one rollout -- sweeping (a particle within 50 mm of the star), scooping (a particle
in the empty bowl) and bimanual rotation (both grippers, each tracked on its own; both pads on
the object throughout the turn, >= 25 deg counter-clockwise).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from .camera import atomic_write_bytes, atomic_write_npz

__all__ = ["TaskAdapter", "TASK_ADAPTERS", "task_adapter", "EvalConfig", "evaluate", "checkpoint_digest",
           "hide_arm_geoms", "push_target_overlay",
           "render_observation", "render_tool_clip", "trial_seed", "build_parser", "main"]

HIDDEN_GROUP = 5  # MjvOption shows geom groups 0-2 by default


# ----------------------------------------------------------------------------- task adapters


@dataclasses.dataclass(frozen=True)
class TaskAdapter:
    """What the harness needs to know about a task.

    make_scene(key, split, rig) -> Scene; model_key(scene) -> str (trials with equal keys
    share one MuJoCo model structure: batched together in MJX); score(scene, mj, q0 (nq,),
    qpos_wp (N, nq)) -> dict of floats: the task metric of one executed chunk from its start
    state ``q0`` and the states after each waypoint segment (the last one at rest; final-state
    metrics read only that one, rotation's contact-throughout reads them all); best(records)
    -> dict: a trial's score from its rollouts' per-chunk records; overlay(image, scene, rig,
    view) -> image: what the policy is shown besides the scene (e.g. a target mask), applied
    when enabled. tools: the tools' names, one per arm (in the scene's arm order); kind:
    "success" (the paper's success rate over trials) or "push" (mIoU and rotation error);
    samples / chunks: the paper's rollouts per trial and executed plans per rollout; trials:
    the paper's number of test trials; paper: Table 2's figures per policy; plan_limits: the
    :class:`~dreamitate_jax.policy.dreamitate.PolicyConfig` plausibility limits for the task's
    plans (``max_step_m`` / ``max_step_deg`` per frame at the clip rate: the demonstrators'
    fastest motion with a margin -- measured on 30 training demonstrations per task, the largest
    steps are 115 mm / 116 deg (push-shape, a re-grip of the symmetric pusher), 60 mm / 32 deg
    (rotation), 150 mm / 128 deg (scooping: the carry and the pour), 63 mm / 28 deg (sweeping))."""

    name: str
    tools: tuple
    make_scene: Callable
    model_key: Callable
    score: Callable
    best: Callable
    overlay: Optional[Callable] = None
    headline: tuple = ()
    kind: str = "success"
    samples: int = 1
    chunks: int = 1
    trials: int = 40
    paper: dict = dataclasses.field(default_factory=dict)
    plan_limits: dict = dataclasses.field(default_factory=dict)

    @property
    def tool(self) -> str:
        """The tool of a one-arm task; for several arms, their names joined with '+'."""
        return "+".join(self.tools)


def _push_score(scene, mj, q0, qpos_wp, metric_rig=None):
    import jax.numpy as jnp

    from .camera import StereoRig
    from .sim.tasks import push_shape as ps

    rig = StereoRig.paper_default() if metric_rig is None else metric_rig
    adr = mj.jnt_qposadr[mj.joint("shape_free").id]
    pose = ps.object_pose(jnp.asarray(np.asarray(qpos_wp)[-1, adr:adr + 7], jnp.float32))
    m = ps.metric(np.asarray(scene.meta["boxes"], np.float32), pose, jnp.asarray(scene.meta["target"], jnp.float32),
                  int(scene.meta["symmetry"]), rig)
    return dict(iou=float(m["iou"]), rot_err_deg=float(m["rot_err_deg"]),
                pose=[float(v) for v in np.asarray(pose)])


def _push_best(rollouts: list) -> dict:
    """Paper scoring: within a rollout the step (state after a chunk) of highest IoU; across the
    rollouts the best of them (``push_shape.best_of``)."""
    import jax.numpy as jnp

    from .sim.tasks import push_shape as ps

    ious = np.array([[c["iou"] for c in r["chunks"]] for r in rollouts], np.float32)  # (R, K)
    rots = np.array([[c["rot_err_deg"] for c in r["chunks"]] for r in rollouts], np.float32)
    step_iou, step_rot = ps.best_of(jnp.asarray(ious), jnp.asarray(rots))  # per rollout (R,)
    iou, rot = ps.best_of(jnp.asarray(step_iou)[None], jnp.asarray(step_rot)[None])
    return dict(iou=float(iou[0]), rot_err_deg=float(rot[0]), rollout_iou=[float(v) for v in np.asarray(step_iou)],
                rollout_rot_err_deg=[float(v) for v in np.asarray(step_rot)],
                final_iou=float(max(r["chunks"][-1]["iou"] for r in rollouts)))


def push_target_overlay(image, scene, rig, view):
    """The paper's push-shape input (Appendix C: "the final position of the object is used as
    a mask and blended with the entire video"): the target silhouette in view ``view`` blended
    50 % with grey (128) into ``image (H, W, 3) uint8``. Training videos must carry the same
    overlay for a model to know the target (``info["target_overlay"]`` of the checkpoint)."""
    from .sim.tasks import push_shape as ps

    return ps.target_overlay(image, scene.meta["boxes"], scene.meta["target"], rig, view)


def _task_scene(task):
    def make(key, split, rig):
        from .sim.tasks import TASKS

        return TASKS[task].make_scene(key, split, rig=rig)

    return make


def _free_adr(mj, names) -> list:
    return [int(mj.jnt_qposadr[mj.joint(n).id]) for n in names]


def _sweep_score(scene, mj, q0, qpos_wp):
    """Sweeping (paper Section 4): any particle within 50 mm of the star's centre at the end."""
    import jax.numpy as jnp

    from .sim.tasks import sweeping as sw

    adr = _free_adr(mj, [f"particle{i}_free" for i in range(sw.MAX_PARTICLES)])
    xy = sw.particle_positions(jnp.asarray(np.asarray(qpos_wp)[-1]), adr)
    m = sw.metric(xy, jnp.asarray(scene.meta["target"]), int(scene.meta["n_particles"]))
    return dict(success=float(bool(m["success"])), min_dist_m=float(m["min_dist"]))


def _scoop_score(scene, mj, q0, qpos_wp):
    """Scooping (paper Section 4): any particle inside the empty bowl at the end."""
    import jax.numpy as jnp

    from .sim.tasks import scooping as so

    adr = np.asarray(_free_adr(mj, [f"particle{i}_free" for i in range(int(scene.meta["n_particles"]))]))
    p = np.asarray(qpos_wp)[-1][adr[:, None] + np.arange(3)[None]]
    m = so.metric(jnp.asarray(p), scene.meta)
    return dict(success=float(bool(m["success"])), n_transferred=float(m["n_transferred"]))


def _rotation_score(scene, mj, q0, qpos_wp):
    """Rotation (paper Section 4): both tools touch the object (a pad geom within 1 mm of it,
    ``execute.touching_c``) at every recorded state inside the turn, and it turned >= 25 deg
    counter-clockwise (``rotation.metric``)."""
    import jax.numpy as jnp
    import mujoco

    from .sim import execute as ex
    from .sim.tasks import push_shape as ps
    from .sim.tasks import rotation as ro

    adr = mj.jnt_qposadr[mj.joint("object_free").id]
    states = np.concatenate([np.asarray(q0)[None], np.asarray(qpos_wp)], 0)
    yaws = np.asarray(ps.yaw_from_quat(jnp.asarray(states[:, adr + 3:adr + 7])), np.float64)
    obj_body = mj.body("object").id
    obj = [g for g in range(mj.ngeom) if mj.geom_bodyid[g] == obj_body]
    tools = [[g for g in range(mj.ngeom) if mj.geom(g).name.startswith(f"{mnt.prefix}tool_col")] for mnt in scene.arms]
    d = mujoco.MjData(mj)
    con = []
    for q in states[1:]:
        d.qpos[:] = q
        mujoco.mj_forward(mj, d)
        con.append([ex.touching_c(mj, d, t, obj) for t in tools])
    con = np.asarray(con, bool).reshape(-1, 2)
    m = ro.metric(jnp.asarray(yaws), jnp.asarray(con[:, 0]), jnp.asarray(con[:, 1]))
    return dict(success=float(bool(m["success"])), turn_deg=float(m["turn_deg"]), kept_contact=float(bool(m["kept_contact"])))


def _success_best(rollouts: list) -> dict:
    """A trial succeeds when any of its rollouts reached success after any of its chunks (one
    rollout of one chunk in the paper's success-rate tasks)."""
    per = [float(max(c.get("success", 0.0) for c in r["chunks"])) for r in rollouts]
    return dict(success=float(max(per)), rollout_success=per)


_SUCCESS_PAPER = {  # Table 2: successes / 40 test trials
    "rotation": dict(dreamitate=37, diffusion_policy=22),
    "scooping": dict(dreamitate=34, diffusion_policy=22),
    "sweeping": dict(dreamitate=37, diffusion_policy=5),
}


def _success_adapter(task, tools, score, headline, max_step_m, max_step_deg):
    paper = {k: dict(success_rate=v / 40, successes=v, trials=40) for k, v in _SUCCESS_PAPER[task].items()}
    return TaskAdapter(task, tuple(tools), _task_scene(task), lambda sc: task, score, _success_best,
                       headline=("success",) + tuple(headline), paper=paper,
                       plan_limits=dict(max_step_m=max_step_m, max_step_deg=max_step_deg))


TASK_ADAPTERS = {
    "push_shape": TaskAdapter("push_shape", ("pusher",), _task_scene("push_shape"), lambda sc: str(sc.meta["shape"]),
                              _push_score, _push_best, push_target_overlay, headline=("iou", "rot_err_deg"),
                              kind="push", samples=4, chunks=2, trials=32,
                              paper=dict(dreamitate=dict(mIoU=0.731, rot_err_deg=8.0),
                                         diffusion_policy=dict(mIoU=0.550, rot_err_deg=48.2)),
                              plan_limits=dict(max_step_m=0.12, max_step_deg=90.0)),
    "rotation": _success_adapter("rotation", ("gripper_left", "gripper_right"), _rotation_score, ("turn_deg",),
                                 0.09, 50.0),
    "scooping": _success_adapter("scooping", ("scooper",), _scoop_score, ("n_transferred",), 0.2, 160.0),
    "sweeping": _success_adapter("sweeping", ("brush",), _sweep_score, ("min_dist_m",), 0.09, 45.0),
}


def task_adapter(task: str) -> TaskAdapter:
    key = task.replace("-", "_")
    if key not in TASK_ADAPTERS:
        raise ValueError(f"--task: unknown task {task!r}; expected one of {sorted(TASK_ADAPTERS)}")
    return TASK_ADAPTERS[key]


def trial_seed(seed: int, index: int) -> int:
    """Scene seed of trial ``index`` (31 bits, a hash of ``(seed, index)``, disjoint from
    ``dreamitate collect``'s (which hashes 4 words))."""
    ss = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(index), 0xE7A1])
    return int(ss.generate_state(1, np.uint32)[0] >> 1)


# ----------------------------------------------------------------------------- scene helpers


def hide_arm_geoms(mj, scene) -> list:
    """Move every geom of the scene's arms (links, pedestal, tool) to ``HIDDEN_GROUP`` in place
    (the renderer does not draw it) and make it transparent. Returns the geom ids hidden."""
    roots = {mj.body(f"{mnt.prefix}base").id for mnt in scene.arms}
    hidden = []
    for g in range(mj.ngeom):
        b = int(mj.geom_bodyid[g])
        while b != 0 and b not in roots:
            b = int(mj.body_parentid[b])
        if b in roots:
            mj.geom_group[g] = HIDDEN_GROUP
            mj.geom_rgba[g, 3] = 0.0
            hidden.append(g)
    return hidden


def render_observation(mj_obs, data, renderer, overlay=None):
    """Both rig cameras' RGB ``(2, H, W, 3)`` uint8 of ``data`` with the observation model
    (arm hidden); ``overlay(image, view)`` is applied per view when given."""
    import mujoco

    mujoco.mj_forward(mj_obs, data)
    out = []
    for view, cam in ((1, "cam1"), (2, "cam2")):
        img = renderer.render(data, cam, depth=False, seg=False)["rgb"]
        out.append(img if overlay is None else overlay(img, view))
    return np.stack(out)


def render_tool_clip(scene, T_world_tool, split: int = 13):
    """A packed stereo video of the task's tool moving along ``T_world_tool (split - 1, 4, 4)``
    over the scene (no arm, no hand): frame 0 = camera-1 empty scene, then ``split - 1``
    camera-1 frames and the same times in camera 2, at the scene rig's resolution.
    Rendered by MuJoCo (the tool's visual primitives) with the objects held still -- the
    known-good video of the tests and of ``--policy oracle-video`` style checks."""
    import mujoco

    from .sim import demonstrator as dm
    from .sim import render

    T_world_tool = np.asarray(T_world_tool, np.float64)
    if T_world_tool.shape != (split - 1, 4, 4):
        raise ValueError(f"render_tool_clip: expected ({split - 1}, 4, 4) poses, got {T_world_tool.shape}")
    m = mujoco.MjModel.from_xml_string(dm.demo_scene_xml(scene, hand=False))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    mid = m.body_mocapid[m.body(dm.TOOL_BODY).id]
    W, H = int(scene.rig.cam1.width), int(scene.rig.cam1.height)
    with render.Renderer(m, W, H) as r:
        shot = lambda cam: r.render(d, cam, depth=False, seg=False)["rgb"]
        bg = [shot("cam1"), shot("cam2")]
        v1, v2 = [], []
        for T in T_world_tool:
            q = np.zeros(4)
            mujoco.mju_mat2Quat(q, T[:3, :3].reshape(-1))
            d.mocap_pos[mid], d.mocap_quat[mid] = T[:3, 3], q
            mujoco.mj_forward(m, d)
            v1.append(shot("cam1"))
            v2.append(shot("cam2"))
    return np.stack([bg[0]] + v1 + v2), np.stack(bg)




def _atomic_json(path: Path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1, default=_json_default) + "\n").encode())


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# ----------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """task / split / trials / seed: which scenes; samples: rollouts per trial (plans per
    observation); chunks: executed plans per rollout (re-planning in between); resample:
    extra attempts for a flagged plan; backend: "mjx", "c" or "auto"; camera_size: (w, h) of
    the rendered observation (the rig is the paper's, cropped/resized to it; None: twice the
    model size, as the training data); target_overlay: draw the target into the observation
    (None: the checkpoint's ``info["target_overlay"]``, else off); block: trials per batched
    block; figures / videos: how many trials get a PNG / mp4; progress: tqdm bar."""

    task: str = "push_shape"
    split: str = "test"
    trials: Optional[int] = None
    seed: int = 0
    samples: Optional[int] = None
    chunks: Optional[int] = None
    resample: int = 1
    backend: str = "auto"
    camera_size: Optional[tuple] = None
    target_overlay: Optional[bool] = None
    block: int = 8
    figures: int = 4
    videos: int = 1
    progress: bool = True

    def resolved(self) -> "EvalConfig":
        """trials / samples / chunks left None take the task's paper settings (push-shape: 32
        trials, best of 4 rollouts, 2 chunks; the success-rate tasks: 40 trials, 1 rollout, 1 chunk)."""
        a = task_adapter(self.task)
        pick = lambda v, d: d if v is None else int(v)
        return dataclasses.replace(self, task=a.name, trials=pick(self.trials, a.trials),
                                   samples=pick(self.samples, a.samples), chunks=pick(self.chunks, a.chunks))

    def fingerprint(self, policy_cfg, checkpoint=None) -> str:
        """What a finished trial must match to be reused: the scenes, the loop's settings, the
        policy's config and the checkpoint's *content* (:func:`checkpoint_digest`), so that a
        checkpoint moved elsewhere keeps its trials and one retrained in place does not."""
        d = dict(checkpoint=None if checkpoint is None else checkpoint_digest(checkpoint), task=self.task,
                 split=self.split, seed=self.seed, samples=self.samples, chunks=self.chunks, resample=self.resample, camera_size=self.camera_size, target_overlay=self.target_overlay,
                 policy=dataclasses.asdict(policy_cfg))
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


_DIGEST_WHOLE = 64 << 20  # files up to this size are hashed whole, larger ones sampled
_DIGEST_PIECE = 4 << 20


def checkpoint_digest(path) -> str:
    """A content digest of a checkpoint (a folder, recursively, or one file): each file's
    relative name, size and SHA-256 -- of the whole file up to 64 MiB, of its first, middle and
    last 4 MiB beyond (a retrained weight file differs throughout). Notes (``*.md``) are left
    out. Raises ``ValueError`` for a missing path."""
    root = Path(path)
    if not root.exists():
        raise ValueError(f"{root}: checkpoint does not exist")
    files = [root] if root.is_file() else sorted(f for f in root.rglob("*") if f.is_file() and f.suffix != ".md")
    h = hashlib.sha256()
    for f in files:
        n = f.stat().st_size
        fh = hashlib.sha256()
        with open(f, "rb") as fp:
            if n <= _DIGEST_WHOLE:
                for block in iter(lambda: fp.read(1 << 20), b""):
                    fh.update(block)
            else:
                for start in (0, n // 2 - _DIGEST_PIECE // 2, n - _DIGEST_PIECE):
                    fp.seek(start)
                    fh.update(fp.read(_DIGEST_PIECE))
        name = f.name if f == root else f.relative_to(root).as_posix()
        h.update(f"{name}\0{n}\0{fh.hexdigest()}\n".encode())
    return h.hexdigest()[:16]


# ----------------------------------------------------------------------------- execution


class _Trial:
    """Host-side state of one trial: its scene, models, rollout states and records."""

    def __init__(self, index, scene, adapter, overlay_on: bool):
        from .sim import execute as ex

        self.index, self.scene = index, scene
        self.mj = scene.compile()
        self.mj_obs = scene.compile()
        hide_arm_geoms(self.mj_obs, scene)
        self.handles = ex.arm_handles(self.mj, scene)
        self.adapter = adapter
        self.overlay_on = overlay_on
        self.datas: list = []
        self.records: list = []  # per rollout: dict(chunks=[...])
        self.qpos_chunks: list = []  # per rollout: list of (T + 1, nq) arrays
        self.plans: list = []  # per rollout: list of per-chunk dicts of arrays
        self.videos: list = []  # (chunk 0) generated videos per rollout
        self.inputs0 = None  # (2, H, W, 3) first observation (camera resolution)
        self.t0 = time.time()

    def reset(self, n_rollouts):
        from .sim import execute as ex

        d0 = ex.initial_data(self.mj, self.handles)
        self.datas = [_copy_data(self.mj, d0) for _ in range(n_rollouts)]
        self.records = [dict(chunks=[]) for _ in range(n_rollouts)]
        self.qpos_chunks = [[] for _ in range(n_rollouts)]
        self.plans = [[] for _ in range(n_rollouts)]
        start = self.adapter.score(self.scene, self.mj, d0.qpos, d0.qpos[None])
        self.start_score = start

    def overlay(self, img, view):
        if not self.overlay_on or self.adapter.overlay is None:
            return img
        return self.adapter.overlay(img, self.scene, self.scene.rig, view)

    def observe(self, r, renderer):
        return render_observation(self.mj_obs, _copy_data(self.mj_obs, self.datas[r]), renderer, self.overlay)

    def home_arms(self, r):
        import mujoco

        d = self.datas[r]
        for h in self.handles:
            q = np.asarray(h.kin.home, np.float64)
            d.qpos[list(h.qadr)] = q
            d.qvel[[self.mj.jnt_dofadr[self.mj.joint(f"{h.prefix}joint{i + 1}").id] for i in range(len(q))]] = 0.0
            d.ctrl[list(h.ctrladr)] = q
        mujoco.mj_forward(self.mj, d)


def _copy_data(mj, d):
    import mujoco

    out = mujoco.MjData(mj)
    out.qpos[:], out.qvel[:], out.ctrl[:] = d.qpos, d.qvel, d.ctrl
    if mj.na:
        out.act[:] = d.act
    out.time = d.time
    mujoco.mj_forward(mj, out)
    return out


class _Executor:
    """Runs (trial, rollout, trajectory) jobs with the chosen backend; MJX jits once per model key."""

    def __init__(self, backend: str, fps: float):
        from .sim import execute as ex

        self.backend = backend
        self.cfg = ex.ExecConfig(waypoint_hz=float(fps))
        self._jit: dict = {}

    def run(self, jobs: Sequence[tuple]) -> list:
        """jobs: (trial, rollout, T_world_tool (T, 4, 4)); updates the rollouts' states in place.
        Returns per job dict(qpos_wp (T + 1, nq), reachable (T,), clamped (T,))."""
        if self.backend == "c":
            return [self._run_c(*j) for j in jobs]
        out = [None] * len(jobs)
        groups: dict = {}
        for i, (tr, _, _) in enumerate(jobs):
            groups.setdefault(tr.adapter.model_key(tr.scene), []).append(i)
        for key, idx in groups.items():
            res = self._run_mjx(key, [jobs[i] for i in idx])
            for i, r in zip(idx, res):
                out[i] = r
        return out

    def _run_c(self, tr, r, traj):
        from .sim import execute as ex

        q, sols = ex.execute_c(tr.mj, tr.datas[r], tr.handles, arm_trajectories(traj, len(tr.handles)), self.cfg)
        return dict(qpos_wp=q, reachable=np.all([np.asarray(s.reachable) for s in sols], 0),
                    clamped=np.any([np.asarray(s.clamped) for s in sols], 0))

    def _run_mjx(self, key, jobs):
        import jax
        import jax.numpy as jnp
        import mujoco
        from mujoco import mjx

        from .sim import execute as ex

        tr0 = jobs[0][0]
        if key not in self._jit:
            mx = ex.put_scene(tr0.mj)
            run = ex.make_executor(tr0.handles, tr0.mj.opt.timestep, self.cfg)
            self._jit[key] = (mx, ex.jit_mjx(jax.vmap(run, in_axes=(None, 0, 0))))
        mx, fn = self._jit[key]
        d0 = [mjx.put_data(tr.mj, tr.datas[r], impl="jax") for tr, r, _ in jobs]
        d0 = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *d0)
        trajs = jnp.asarray(np.stack([arm_trajectories(t, len(tr.handles)) for tr, _, t in jobs]), jnp.float32)
        res = fn(mx, d0, trajs)
        qpos, qvel, ctrl = (np.asarray(a, np.float64) for a in (res.data.qpos, res.data.qvel, res.data.ctrl))
        act = np.asarray(res.data.act, np.float64)
        tt = np.asarray(res.data.time, np.float64)
        out = []
        for i, (tr, r, _) in enumerate(jobs):
            d = tr.datas[r]
            d.qpos[:], d.qvel[:], d.ctrl[:] = qpos[i], qvel[i], ctrl[i]
            if tr.mj.na:
                d.act[:] = act[i]
            d.time = float(tt[i])
            mujoco.mj_forward(tr.mj, d)
            out.append(dict(qpos_wp=np.asarray(res.qpos_wp[i], np.float64), reachable=np.asarray(res.reachable[i]).all(0),
                            clamped=np.asarray(res.clamped[i]).any(0)))
        return out


def arm_trajectories(T_world_tool, n_arms: int) -> np.ndarray:
    """A plan's trajectory -- ``(T, 4, 4)`` for one tool, ``(T, K, 4, 4)`` for K (the scene's arm
    order) -- as the executor's ``(K, T, 4, 4)``."""
    T = np.asarray(T_world_tool)
    if T.ndim == 3:
        T = T[:, None]
    if T.ndim != 4 or T.shape[1] != n_arms or T.shape[-2:] != (4, 4):
        raise ValueError(f"plan trajectory: expected (T, {n_arms}, 4, 4) poses for {n_arms} arm(s)"
                         + (" or (T, 4, 4)" if n_arms == 1 else "") + f", got {T.shape}")
    return np.swapaxes(T, 0, 1)


def resolve_backend(backend: str) -> str:
    if backend not in ("auto", "mjx", "c"):
        raise ValueError(f"--backend: expected auto, mjx or c, got {backend!r}")
    if backend == "auto":
        import jax

        return "mjx" if jax.default_backend() == "gpu" else "c"
    return backend


# ----------------------------------------------------------------------------- the loop


def _trial_key(seed: int, index: int, chunk: int, attempt: int):
    import jax

    k = jax.random.fold_in(jax.random.PRNGKey(int(seed) + 1), index)
    return np.asarray(jax.random.fold_in(jax.random.fold_in(k, chunk), attempt))


def _run_block(trials: list, policy, cfg: EvalConfig, executor: _Executor, timers: dict, renderers: dict,
               note: Callable = lambda msg, done: None):
    """One block of trials through every chunk. ``note(msg, done)`` hears where the block is:
    before each chunk's planning (``done`` False) and after its execution (True, with the
    chunk's plan counts and stage times)."""
    import jax

    from .policy.dreamitate import StereoObs

    R = cfg.samples
    for tr in trials:
        tr.reset(R)
    span = f"trials {trials[0].index}-{trials[-1].index}" if len(trials) > 1 else f"trial {trials[0].index}"
    for chunk in range(cfg.chunks):
        t_chunk, before = time.time(), dict(timers)
        n_obs = len(trials) if chunk == 0 else len(trials) * R
        note(f"{span}, chunk {chunk + 1}/{cfg.chunks}: planning from {n_obs} observations", False)
        # ---- observe + plan (chunk 0: one observation per trial, R samples; later: one per rollout)
        t = time.time()
        obs, keys, owners = [], [], []
        for tr in trials:
            ren = renderers[tr.index]
            if chunk == 0:
                im = tr.observe(0, ren)
                tr.inputs0 = im
                obs.append(StereoObs(im[0], im[1], tr.scene.rig))
                keys.append(_trial_key(cfg.seed, tr.index, chunk, 0))
                owners.append((tr, list(range(R))))
            else:
                for r in range(R):
                    im = tr.observe(r, ren)
                    obs.append(StereoObs(im[0], im[1], tr.scene.rig))
                    keys.append(np.asarray(jax.random.fold_in(_trial_key(cfg.seed, tr.index, chunk, 0), r)))
                    owners.append((tr, [r]))
        timers["render"] += time.time() - t
        n_samples = R if chunk == 0 else 1
        plans = _timed_act(policy, obs, keys, n_samples, timers)
        chosen = {}  # (trial index, rollout) -> (plan, sample index, attempts)
        retry = []
        for (tr, rolls), ob, plan in zip(owners, obs, plans):
            for s, r in enumerate(rolls):
                chosen[(tr.index, r)] = (plan, s, 1, ob, tr)
                if not plan.usable[s]:
                    retry.append((tr, r, ob))
        n_flagged, n_resampled = len(retry), 0
        for attempt in range(1, cfg.resample + 1):
            if not retry:
                break
            n_resampled += len(retry)
            for tr, r, _ in retry:
                p, s, a, ob, _ = chosen[(tr.index, r)]
                tr.records[r].setdefault("flagged", []).append(dict(chunk=chunk, attempt=a - 1, reason=p.reason[s]))
            ks = [np.asarray(jax.random.fold_in(_trial_key(cfg.seed, tr.index, chunk, attempt), r))
                  for tr, r, _ in retry]
            new = _timed_act(policy, [ob for _, _, ob in retry], ks, 1, timers)
            nxt = []
            for (tr, r, ob), plan in zip(retry, new):
                chosen[(tr.index, r)] = (plan, 0, attempt + 1, ob, tr)
                if not plan.usable[0]:
                    nxt.append((tr, r, ob))
            retry = nxt
        # ---- execute the usable plans; flagged ones are skipped (the state stays)
        jobs = []
        for (ti, r), (plan, s, attempts, _, tr) in chosen.items():
            ok = bool(plan.usable[s])
            tr.plans[r].append(dict(T_world_tool=plan.T_world_tool[s], T_cam1_tool=plan.T_cam1_tool[s],
                                    valid=plan.valid[s], score=plan.score[s], usable=ok))
            if chunk == 0 and plan.video.shape[1] > 0:  # the first plan's video (the baseline dreams none)
                tr.videos.append(plan.video[s])
            rec = dict(chunk=chunk, usable=ok, attempts=attempts, reason=plan.reason[s],
                       n_valid=int(plan.valid[s].sum()), mean_score=float(np.mean(plan.score[s])))
            if not ok:
                tr.records[r].setdefault("flagged", []).append(dict(chunk=chunk, attempt=attempts - 1,
                                                                    reason=plan.reason[s], skipped=True))
            tr.records[r]["chunks"].append(rec)
            if ok:
                jobs.append((tr, r, plan.T_world_tool[s]))
        q_before = {(tr.index, r): tr.datas[r].qpos.copy() for tr in trials for r in range(R)}
        t = time.time()
        results = executor.run([(tr, r, T) for tr, r, T in jobs])
        timers["execute"] += time.time() - t
        done = {(tr.index, r): res for (tr, r, _), res in zip(jobs, results)}
        for tr in trials:
            for r in range(R):
                rec = tr.records[r]["chunks"][-1]
                res = done.get((tr.index, r))
                q0 = q_before[(tr.index, r)]
                if res is not None:
                    tr.qpos_chunks[r].append(res["qpos_wp"])
                    rec["ik_reachable_frac"] = float(np.mean(res["reachable"]))
                    rec["safety_clamped_frac"] = float(np.mean(res["clamped"]))
                    rec.update(tr.adapter.score(tr.scene, tr.mj, q0, res["qpos_wp"]))
                else:  # a skipped plan: the state stays
                    rec.update(tr.adapter.score(tr.scene, tr.mj, q0, q0[None]))
                tr.home_arms(r)
        dt = {k: timers[k] - before.get(k, 0.0) for k in ("generate", "track", "execute") if k in timers}
        note(f"{span}, chunk {chunk + 1}/{cfg.chunks}: {len(chosen)} plans, {n_flagged} flagged, "
             f"{n_resampled} re-sampled, {len(chosen) - len(jobs)} skipped; {time.time() - t_chunk:.1f} s ("
             + ", ".join(f"{k} {v:.1f} s" for k, v in dt.items()) + ")", True)


def _timed_act(policy, obs, keys, samples, timers):
    return policy.act_many(obs, np.stack(keys), samples=samples, timings=timers)


def evaluate(policy, cfg: EvalConfig, out_dir, checkpoint: Optional[str] = None, log=print) -> dict:
    """Run the evaluation (see the module doc) and write ``out_dir``; returns ``results.json``'s dict."""
    import jax
    from tqdm import tqdm

    from .camera import StereoRig
    from .sim import render
    from .sim.demonstrator import scene_key

    cfg = cfg.resolved()
    adapter = task_adapter(cfg.task)
    if cfg.split not in ("train", "test"):
        raise ValueError(f"--split: expected train or test, got {cfg.split!r}")
    if cfg.trials < 1 or cfg.samples < 1 or cfg.chunks < 1 or cfg.resample < 0 or cfg.block < 1:
        raise ValueError("--trials, --samples, --chunks, --block must be >= 1 and --resample >= 0")
    if policy.cfg.tool != adapter.tool:
        raise ValueError(f"policy tool {policy.cfg.tool!r} is not the task's tool {adapter.tool!r}")
    backend = resolve_backend(cfg.backend)
    out = Path(out_dir)
    (out / "trials").mkdir(parents=True, exist_ok=True)
    cam = cfg.camera_size or (2 * policy.cfg.width, 2 * policy.cfg.height)
    rig = StereoRig.paper_default().crop_resize(int(cam[0]), int(cam[1]))
    overlay_on = bool(cfg.target_overlay)
    fp = cfg.fingerprint(policy.cfg, checkpoint)
    t_start = time.time()
    timers = dict(render=0.0, generate=0.0, track=0.0, execute=0.0)
    executor = _Executor(backend, policy.cfg.fps)

    finished, pending = {}, []
    for i in range(cfg.trials):
        p = out / "trials" / f"trial_{i:05d}.json"
        if p.is_file():
            try:
                rec = json.loads(p.read_text())
            except json.JSONDecodeError:
                rec = None
            if rec is not None and rec.get("fingerprint") == fp:
                finished[i] = rec
                continue
            if rec is not None:
                raise ValueError(f"{p}: a finished trial of a different configuration (fingerprint "
                                 f"{rec.get('fingerprint')} != {fp}); use another --out")
        pending.append(i)
    log(f"[evaluate] {cfg.task} / {cfg.split}: {cfg.trials} trials x {cfg.samples} rollouts x {cfg.chunks} chunks; "
        f"{len(finished)} already done; backend {backend}; JAX on {jax.default_backend()}; camera {cam[0]}x{cam[1]}, "
        f"model {policy.cfg.width}x{policy.cfg.height}, {policy.cfg.num_steps} sampler steps")
    bar = tqdm(total=cfg.trials, initial=len(finished), desc="trials", unit="trial", disable=not cfg.progress,
               file=sys.stderr)
    shown = dict(stage="", score="")  # the bar's postfix

    def note(msg, done):
        """Where a block is: the bar's postfix while a chunk runs (a block of push-shape trials
        can take most of an hour on a CPU), one line when a chunk is done (the log alone
        without the bar)."""
        if cfg.progress:
            shown["stage"] = msg.split(": ", 1)[0] + ("" if done else " ...")
            bar.set_postfix_str(", ".join(v for v in shown.values() if v))
            if done:
                bar.write(f"[evaluate] {msg}", file=sys.stderr)
        elif done:
            log(f"[evaluate] {msg}")

    for b in range(0, len(pending), cfg.block):
        idx = pending[b:b + cfg.block]
        trials = []
        for i in idx:
            seed_i = trial_seed(cfg.seed, i)
            scene = adapter.make_scene(scene_key(seed_i), cfg.split, rig)
            tr = _Trial(i, scene, adapter, overlay_on)
            tr.seed = seed_i
            trials.append(tr)
        renderers = {tr.index: render.Renderer(tr.mj_obs, int(cam[0]), int(cam[1])) for tr in trials}
        try:
            _run_block(trials, policy, cfg, executor, timers, renderers, note)
        finally:
            for r in renderers.values():
                r.close()
        for tr in trials:
            rec = _finish_trial(tr, cfg, fp, out, policy)
            finished[tr.index] = rec
            bar.update(1)
            h = adapter.headline[0]
            shown["score"] = f"{h}={np.mean([finished[k][h] for k in finished]):.3f}"
            bar.set_postfix_str(", ".join(v for v in shown.values() if v))
        if len(finished) < cfg.trials:  # the scores so far, should the run be stopped here
            partial = _summarise(finished, cfg, policy, backend, checkpoint, time.time() - t_start, timers, cam, fp)
            _atomic_json(out / "results.json", dict(partial, complete=False))
    bar.close()
    results = _summarise(finished, cfg, policy, backend, checkpoint, time.time() - t_start, timers, cam, fp)
    results["complete"] = True
    _atomic_json(out / "results.json", results)
    return results


_META_KEYS = ("shape", "start", "target", "symmetry", "object", "n_particles", "full", "empty")


def _finish_trial(tr: _Trial, cfg: EvalConfig, fp: str, out: Path, policy) -> dict:
    best = tr.adapter.best(tr.records)
    rec = dict(fingerprint=fp, trial=tr.index, scene_seed=tr.seed, task=cfg.task, split=cfg.split,
               meta={k: v for k, v in tr.scene.meta.items() if k in _META_KEYS},
               start=tr.start_score, rollouts=tr.records, seconds=round(time.time() - tr.t0, 2), **best)
    rec = json.loads(json.dumps(rec, default=_json_default))
    base = out / "trials" / f"trial_{tr.index:05d}"
    arrays = {}
    for r, plans in enumerate(tr.plans):
        for c, p in enumerate(plans):
            for k, v in p.items():
                arrays[f"r{r}_c{c}_{k}"] = np.asarray(v)
        for c, q in enumerate(tr.qpos_chunks[r]):
            arrays[f"r{r}_c{c}_qpos"] = q
    atomic_write_npz(base.with_suffix(".npz"), **arrays)
    best_r = int(np.argmax(rec.get("rollout_iou", rec.get("rollout_success", [0.0]))))
    if tr.index < cfg.figures:
        png = make_figure(tr, best_r, policy)
        atomic_write_bytes(out / "figures" / f"trial_{tr.index:05d}.png", png)
        rec["figure"] = f"figures/trial_{tr.index:05d}.png"
    if tr.index < cfg.videos and tr.qpos_chunks[best_r]:
        from .data.video_io import write_video

        (out / "videos").mkdir(parents=True, exist_ok=True)
        frames = execution_frames(tr, best_r)
        write_video(out / "videos" / f"trial_{tr.index:05d}.mp4", frames, fps=policy.cfg.fps)
        rec["video"] = f"videos/trial_{tr.index:05d}.mp4"
    _atomic_json(base.with_suffix(".json"), rec)  # last: its presence marks the trial finished
    return rec


def _summarise(finished, cfg, policy, backend, checkpoint, seconds, timers, cam, fp) -> dict:
    import jax

    adapter = task_adapter(cfg.task)
    keys = sorted(finished)
    recs = [finished[k] for k in keys]
    flagged = []
    for rec in recs:
        for r, ro in enumerate(rec["rollouts"]):
            for f in ro.get("flagged", []):
                flagged.append(dict(trial=rec["trial"], rollout=r, **f))
    n_plans = sum(len(ro["chunks"]) for rec in recs for ro in rec["rollouts"])
    n_skipped = sum(1 for f in flagged if f.get("skipped"))
    pname = getattr(policy, "name", "dreamitate")
    if adapter.kind == "push":
        scores = dict(mIoU=float(np.mean([r["iou"] for r in recs])),
                      mean_rot_err_deg=float(np.mean([r["rot_err_deg"] for r in recs])),
                      start_mIoU=float(np.mean([r["start"]["iou"] for r in recs])))
        per_trial = [dict(trial=r["trial"], shape=r["meta"].get("shape"), iou=r["iou"], rot_err_deg=r["rot_err_deg"],
                          start_iou=r["start"]["iou"]) for r in recs]
    else:
        n_ok = int(sum(r["success"] > 0 for r in recs))
        scores = dict(success_rate=n_ok / len(recs), successes=n_ok)
        per_trial = []
        for r in recs:
            last = [ro["chunks"][-1] for ro in r["rollouts"]]
            row = dict(trial=r["trial"], object=r["meta"].get("object"), success=r["success"])
            for h in adapter.headline[1:]:
                row[h] = float(np.mean([c[h] for c in last]))
            per_trial.append(row)
        for h in adapter.headline[1:]:
            scores[f"mean_{h}"] = float(np.mean([row[h] for row in per_trial]))
    paper = dict(adapter.paper.get(pname, {}))
    if paper:
        paper["note"] = f"Dreamitate, Table 2 ({pname}; real robot, {adapter.trials} test trials)"
    return dict(
        task=cfg.task, policy=pname, split=cfg.split, trials=len(recs), samples=cfg.samples, chunks=cfg.chunks,
        seed=cfg.seed, checkpoint=checkpoint, fingerprint=fp, **scores, paper=paper, per_trial=per_trial,
        plans=n_plans, flagged=flagged, flagged_tries=len(flagged),
        flagged_plans=len({(f["trial"], f["rollout"], f["chunk"]) for f in flagged}), skipped_plans=n_skipped,
        seconds=dict(total_this_run=round(seconds, 1), **{k: round(v, 1) for k, v in timers.items()}),
        settings=dict(backend=backend, jax_backend=jax.default_backend(), devices=[str(d) for d in jax.devices()],
                      camera_size=list(cam), model_size=[policy.cfg.width, policy.cfg.height],
                      num_steps=policy.cfg.num_steps, guidance=policy.cfg.guidance, fps=policy.cfg.fps,
                      resample=cfg.resample, target_overlay=bool(cfg.target_overlay)),
    )


# ----------------------------------------------------------------------------- pictures


def _tool_points_world(T_world_tool, tool: str):
    from .sim import tools

    tip = np.asarray(tools.tool_spec(tool).tip_points, np.float64).mean(0)  # the working end's centre
    T = np.asarray(T_world_tool, np.float64)
    return T[..., :3, :3] @ tip + T[..., :3, 3]


def executed_tool_poses(tr: _Trial, r: int, arm: int = 0) -> np.ndarray:
    """World poses ``(N, 4, 4)`` of arm ``arm``'s tool reached in the recorded states of rollout
    ``r`` (FK of the recorded qpos with MuJoCo)."""
    import mujoco

    d = mujoco.MjData(tr.mj)
    site = tr.mj.site(f"{tr.handles[arm].prefix}tool_site").id
    out = []
    for q in tr.qpos_chunks[r]:
        for qq in q[:-1]:
            d.qpos[:] = qq
            mujoco.mj_kinematics(tr.mj, d)
            T = np.eye(4)
            T[:3, :3] = d.site_xmat[site].reshape(3, 3)
            T[:3, 3] = d.site_xpos[site]
            out.append(T)
    return np.asarray(out).reshape(-1, 4, 4)


def make_figure(tr: _Trial, r: int, policy) -> bytes:
    """PNG: left, the first camera-1 observation (with the target overlay drawn in grey) with
    the planned (blue) and executed (green) tool paths of rollout ``r`` projected; right, the
    generated stereo video of its first plan (camera 1 top, camera 2 bottom, every 3rd step)."""
    import cv2

    rig = tr.scene.rig
    img = tr.inputs0[0].copy()
    if tr.adapter.overlay is not None:
        img = tr.adapter.overlay(img, tr.scene, rig, 1)
    scale = max(1, int(round(448 / img.shape[0])))
    big = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)

    def draw(T, color, tool):
        if len(T) == 0:
            return
        p = _tool_points_world(T, tool)
        uv = np.asarray(rig.project(p.astype(np.float32), 1), np.float64)
        uv = (uv + 0.5) * scale - 0.5
        pts = np.round(uv * 4).astype(np.int32)
        ok = np.all(np.isfinite(uv), -1)
        for a, b, oa, ob in zip(pts[:-1], pts[1:], ok[:-1], ok[1:]):
            if oa and ob:
                cv2.line(big, tuple(a), tuple(b), color, 2, cv2.LINE_AA, shift=2)
        for a, o in zip(pts, ok):
            if o:
                cv2.circle(big, tuple(a), 3 * 4, color, -1, cv2.LINE_AA, shift=2)

    plans = tr.plans[r]
    tools = tr.adapter.tools
    for p in plans:
        if p["usable"]:
            arms = arm_trajectories(p["T_world_tool"], len(tools))
            for k, tool in enumerate(tools):
                draw(arms[k], (60, 140, 255), tool)
    if tr.qpos_chunks[r]:
        for k, tool in enumerate(tools):
            draw(executed_tool_poses(tr, r, k), (40, 220, 80), tool)
    panels = [big]
    if tr.videos:
        v = tr.videos[min(r, len(tr.videos) - 1)]
        split = policy.cfg.split
        steps = list(range(1, split, 3))
        row1 = np.concatenate([v[k] for k in steps], 1)
        row2 = np.concatenate([v[split - 1 + k] for k in steps], 1)
        strip = np.concatenate([row1, row2], 0)
        s = big.shape[0] / strip.shape[0]
        strip = cv2.resize(strip, (int(round(strip.shape[1] * s)), big.shape[0]), interpolation=cv2.INTER_AREA)
        panels.append(np.full((big.shape[0], 8, 3), 255, np.uint8))
        panels.append(strip)
    fig = np.concatenate(panels, 1)
    rec = tr.records[r]["chunks"]
    if tr.adapter.kind == "push":
        text = (f"trial {tr.index} ({tr.scene.meta.get('shape')}) rollout {r}: IoU "
                + ", ".join(f"{c['iou']:.2f}" for c in rec) + f" (start {tr.start_score['iou']:.2f})")
    else:
        what = tr.scene.meta.get("object", tr.adapter.name)
        text = (f"trial {tr.index} ({what}) rollout {r}: "
                + ", ".join("success" if c.get("success") else "failure" for c in rec)
                + "".join(f", {h} {rec[-1][h]:.3g}" for h in tr.adapter.headline[1:] if h in rec[-1]))
    cv2.putText(fig, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", fig[..., ::-1])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def execution_frames(tr: _Trial, r: int) -> np.ndarray:
    """Camera-1 frames (arm visible) of rollout ``r``'s recorded states, one per waypoint."""
    import mujoco

    from .sim import render

    W, H = int(tr.scene.rig.cam1.width), int(tr.scene.rig.cam1.height)
    W, H = W - W % 2, H - H % 2
    d = mujoco.MjData(tr.mj)
    frames = []
    with render.Renderer(tr.mj, W, H) as ren:
        for q in tr.qpos_chunks[r]:
            for qq in q:
                d.qpos[:] = qq
                mujoco.mj_forward(tr.mj, d)
                img = ren.render(d, "cam1", depth=False, seg=False)["rgb"]
                if tr.adapter.overlay is not None:
                    img = tr.adapter.overlay(img, tr.scene, tr.scene.rig, 1)
                frames.append(img)
    return np.stack(frames)


# ----------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dreamitate evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="push_shape", help="push_shape | rotation | scooping | sweeping")
    p.add_argument("--policy", default="dreamitate", choices=("dreamitate", "diffusion_policy"),
                   help="dreamitate (a video-model pack) or diffusion_policy (the baseline, dreamitate train-policy)")
    p.add_argument("--split", default="test", help="scene split: test (held-out objects) or train")
    p.add_argument("--trials", type=int, default=None, help="number of scenes (default: the paper's, 32 push-shape, 40 others)")
    p.add_argument("--checkpoint", required=True,
                   help="model folder: a model pack or diffusers SVD pipeline; for diffusion_policy, RUN/policy")
    p.add_argument("--out", required=True, help="output folder (reruns skip finished trials)")
    p.add_argument("--samples", type=int, default=None,
                   help="rollouts per trial, best of them scored (default: the paper's, 4 push-shape, 1 others)")
    p.add_argument("--chunks", type=int, default=None,
                   help="executed plans per rollout, re-planning in between (default: 2 push-shape, 1 others)")
    p.add_argument("--resample", type=int, default=1, help="new samples for a plan whose tracking failed")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=None, help="sampler steps (default: the checkpoint's)")
    p.add_argument("--guidance", type=float, default=None, help="classifier-free guidance (default 1.0)")
    p.add_argument("--backend", default="auto", help="execution: mjx, c or auto (mjx on a GPU)")
    p.add_argument("--camera-size", default=None, help="observation WxH (default: twice the model size)")
    p.add_argument("--target-overlay", choices=("auto", "on", "off"), default="auto",
                   help="draw the target mask into the observation (auto: as the checkpoint was trained)")
    p.add_argument("--block", type=int, default=8, help="trials batched together")
    p.add_argument("--max-batch", type=int, default=16, help="clips per generation call")
    p.add_argument("--figures", type=int, default=4, help="trials with a PNG figure")
    p.add_argument("--videos", type=int, default=1, help="trials with an mp4 of the execution")
    p.add_argument("--no-progress", action="store_true")
    return p


def _overlay_setting(flag: str, info: dict) -> bool:
    if flag == "auto":
        return bool(info.get("target_overlay", False))
    return flag == "on"


def load_policy(checkpoint: str, task: str, steps=None, guidance=None, max_batch=None):
    """DreamitatePolicy for ``task`` from a checkpoint folder, and the checkpoint's info."""
    from .policy.dreamitate import DreamitatePolicy
    from .video.modelpack import load_model

    adapter = task_adapter(task)
    ck = Path(checkpoint)
    if not ck.is_dir():
        raise ValueError(f"--checkpoint: {ck} is not a folder (a model pack such as assets/checkpoints/push_shape_small)")
    pcfg, params, info = load_model(ck)
    if info.get("task") not in (None, adapter.name):
        raise ValueError(f"{ck}: trained for task {info.get('task')!r}, not {adapter.name!r}")
    from .policy.dreamitate import PolicyConfig

    kw = dict(width=int(info["width"]), height=int(info["height"]), fps=float(info.get("fps", 6)),
              fps_id=int(info.get("fps_id", 6)), motion_bucket_id=int(info.get("motion_bucket_id", 200)),
              num_steps=int(steps if steps is not None else info.get("num_steps", 30)),
              guidance=float(guidance if guidance is not None else 1.0), num_frames=pcfg.num_frames, split=pcfg.split,
              tool=adapter.tool, **adapter.plan_limits)
    if max_batch is not None:
        kw["max_batch"] = int(max_batch)
    return DreamitatePolicy.from_parts(PolicyConfig(**kw), pcfg, params), info


def load_baseline(checkpoint: str, task: str, steps=None, max_batch=None):
    """The Diffusion Policy baseline for ``task`` from a folder written by ``dreamitate
    train-policy`` (``RUN/policy``), and its info. ``steps``: DDIM steps (default: the model's)."""
    import dataclasses as dc

    from .policy.diffusion_policy import DiffusionPolicy, load_policy as load_dp

    adapter = task_adapter(task)
    ck = Path(checkpoint)
    if not ck.is_dir():
        raise ValueError(f"--checkpoint: {ck} is not a folder (RUN/policy of dreamitate train-policy)")
    dcfg, params, nz, info = load_dp(ck)
    if info.get("task") not in (None, adapter.name):
        raise ValueError(f"{ck}: trained for task {info.get('task')!r}, not {adapter.name!r}")
    if steps is not None:
        dcfg = dc.replace(dcfg, num_inference_steps=int(steps))
    pol = DiffusionPolicy.from_parts(dcfg, params, nz, tool=adapter.tool, fps=float(info.get("fps", 6.0)),
                                     **adapter.plan_limits,
                                     max_batch=None if max_batch is None else int(max_batch))
    return pol, info


def main(argv: Sequence[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    args = build_parser().parse_args(argv)
    cam = None
    if args.camera_size:
        from .realrig import parse_size

        cam = parse_size(args.camera_size)
    adapter = task_adapter(args.task)
    if args.policy == "diffusion_policy":
        policy, info = load_baseline(args.checkpoint, adapter.name, args.steps, args.max_batch)
    else:
        policy, info = load_policy(args.checkpoint, adapter.name, args.steps, args.guidance, args.max_batch)
    cfg = EvalConfig(task=adapter.name, split=args.split, trials=args.trials, seed=args.seed, samples=args.samples,
                     chunks=args.chunks, resample=args.resample, backend=args.backend, camera_size=cam,
                     target_overlay=_overlay_setting(args.target_overlay, info), block=args.block,
                     figures=args.figures, videos=args.videos, progress=not args.no_progress)
    res = evaluate(policy, cfg, args.out, checkpoint=args.checkpoint)
    print_results(res, args.out)
    return 0


def print_results(res: dict, out) -> None:
    out = Path(out)
    head = f"[evaluate] {res['task']} ({res['split']}), {res['trials']} trials, best of {res['samples']} rollouts, " \
           f"{res['chunks']} chunks: "
    pp = res.get("paper") or {}
    if "mIoU" in res:
        ref = f"  [paper: {pp['mIoU']:.3f} / {pp['rot_err_deg']:.1f} deg]" if pp else ""
        print(head + f"mIoU {res['mIoU']:.3f} (start {res['start_mIoU']:.3f}), "
              f"rotation error {res['mean_rot_err_deg']:.1f} deg" + ref)
    else:
        ref = f"  [paper: {pp['successes']} / {pp['trials']} = {pp['success_rate']:.3f}]" if pp else ""
        extra = "".join(f", {k[5:]} {v:.3g}" for k, v in res.items() if k.startswith("mean_"))
        print(head + f"success {res['successes']} / {res['trials']} = {res['success_rate']:.3f}{extra}" + ref)
    print(f"[evaluate] plans: {res['plans']}, flagged {res['flagged_plans']} ({res['flagged_tries']} flagged samples, "
          f"re-samples included), skipped {res['skipped_plans']}; "
          f"{res['seconds']['total_this_run']:.0f} s this run")
    print(f"[evaluate] results: {out / 'results.json'}; figures: {out / 'figures'}; videos: {out / 'videos'}")


if __name__ == "__main__":
    try:
        sys.exit(main())
    except ValueError as e:
        print(f"dreamitate evaluate: error: {e}", file=sys.stderr)
        sys.exit(2)
