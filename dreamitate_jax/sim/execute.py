"""Execute tool trajectories in MJX: IK per waypoint, servo targets along a joint-space spline,
physics stepping at the control rate; ``vmap`` over trials so one jitted call runs N scenes x
trajectories.

A trajectory is world-frame tool poses ``(T, 4, 4)`` at ``ExecConfig.waypoint_hz`` (the video
model's fps: 5-6).  For each arm, waypoints are solved by :func:`ik.solve_ik_trajectory` (warm
started from the arm's current posture, safety limit on).  The arm first moves from its current
posture (at rest) to waypoint 0 in ``ExecConfig.approach_s``, then through the waypoints, and
holds the last one for ``settle_s``.  The servo targets are set at every physics step (control
rate = physics rate) from :func:`servo_targets`:

* ``interp="cubic"`` (default): a C1 cubic Hermite spline through the waypoints in joint space,
  with finite-difference (Catmull-Rom) velocities at the waypoints, zero at the start posture and
  at the last waypoint; ``"linear"``: straight segments (velocity jumps at every waypoint).
* ``velocity_ff=True`` (default): velocity feed-forward through the position servos.  A MuJoCo
  ``<position>`` servo applies ``kp (ctrl - q) - kv qdot``; commanding ``ctrl = q_ref + (kv / kp)
  qdot_ref`` turns that into ``kp (q_ref - q) + kv (qdot_ref - qdot)``, a PD tracker, as a real
  arm's joint controller with feed-forward is.  Without it the arm lags ``kv / kp`` (0.06-0.1 s
  for the UR5e's gains) behind a moving target: 15-20 mm median, 80-110 mm at the fastest moments
  of a push-shape demonstration (``experiments/RESULTS.md``, 2026-12-15).

``make_executor`` returns a pure function ``run(model, data0, trajs) -> ExecResult`` with
``trajs (A, T, 4, 4)`` (A arms); ``jax.vmap`` it over ``data0`` / ``trajs``.  Scenes of one
task and object differ only in their state (object poses, targets live in ``data0`` / the
metric's inputs), so N scenes x M trajectories of one object are one call; scenes with
different objects (another letter) are different models: one call per object.

Jit MJX programs with :func:`jit_mjx` (``jax.jit`` plus :func:`mjx_compiler_options`): on a CPU
it compiles them without XLA's new CPU fusion emitters, which run MJX's kinematics -- chains of
quaternion products down the body tree, fused into single loops -- 100x slower (jax 0.10.2:
one ``mjx.step`` of 256 push-shape scenes 284 -> 17.5 ms).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from dreamitate_jax.sim import ik as ik_mod
from dreamitate_jax.sim import scenes, tools

__all__ = ["ExecConfig", "ExecResult", "ArmHandle", "arm_handles", "make_executor", "initial_data",
           "put_scene", "jit_mjx", "mjx_compiler_options", "execute_c", "contact_probe", "contact_c", "touching_c", "servo_gains", "servo_targets", "knot_velocities"]


@dataclasses.dataclass(frozen=True)
class ExecConfig:
    waypoint_hz: float = 6.0
    settle_s: float = 0.3  # extra time holding the last waypoint
    approach_s: float = 1.0  # time for the move from the current posture to waypoint 0
    ik: ik_mod.IKConfig = ik_mod.IKConfig(restarts=4)
    interp: str = "cubic"  # servo targets between waypoints: "cubic" (C1 Hermite spline) or "linear"
    velocity_ff: bool = True  # velocity feed-forward through the position servos (see the module doc)

    def __post_init__(self):
        if self.interp not in ("cubic", "linear"):
            raise ValueError(f"ExecConfig.interp: expected 'cubic' or 'linear', got {self.interp!r}")


class ExecResult(NamedTuple):
    data: mjx.Data  # final state
    qpos_wp: jax.Array  # (T + 1, nq) qpos at the end of each segment (+ settle)
    ik_pos_err: jax.Array  # (A, T)
    ik_rot_err: jax.Array  # (A, T)
    reachable: jax.Array  # (A, T) bool
    clamped: jax.Array  # (A, T) bool (safety limit)
    probes: object = None  # pytree with leading dim T: ``probe(model, data)`` after each segment


@dataclasses.dataclass(frozen=True)
class ArmHandle:
    """Static addresses of one arm in a compiled scene, plus its kinematics."""

    prefix: str
    qadr: tuple
    ctrladr: tuple
    kin: ik_mod.ArmKinematics
    kp: tuple = ()  # the servos' position gains [Nm/rad] (from the model)
    kv: tuple = ()  # their velocity gains [Nm s/rad]

    def __hash__(self):
        return hash((self.prefix, self.qadr, self.ctrladr))


def arm_handles(mj: mujoco.MjModel, scene: scenes.Scene) -> tuple:
    out = []
    for mnt in scene.arms:
        n = len(ik_mod.arms.arm_spec(mnt.arm).a)
        kin = ik_mod.kinematics_from_model(mj, mnt.arm, mnt.prefix, tools.tool_spec(mnt.tool).tip_points)
        cadr = [int(i) for i in scenes.arm_ctrl_adr(mj, mnt.prefix, n)]
        kp, kv = servo_gains(mj, cadr)
        out.append(ArmHandle(mnt.prefix, tuple(int(i) for i in scenes.arm_qpos_adr(mj, mnt.prefix, n)),
                             tuple(cadr), kin, tuple(kp), tuple(kv)))
    return tuple(out)


def initial_data(mj: mujoco.MjModel, handles: Sequence[ArmHandle], arm_q=None) -> mujoco.MjData:
    """C MjData with every arm at ``arm_q[i]`` (default: home) and servos holding it."""
    d = mujoco.MjData(mj)
    for i, h in enumerate(handles):
        q = np.asarray(h.kin.home if arm_q is None else arm_q[i], np.float64)
        d.qpos[list(h.qadr)] = q
        d.ctrl[list(h.ctrladr)] = q
    mujoco.mj_forward(mj, d)
    return d


def put_scene(mj: mujoco.MjModel):
    return mjx.put_model(mj, impl="jax")


def mjx_compiler_options(backend: str | None = None) -> dict | None:
    """XLA compiler options for MJX programs on ``backend`` (default: JAX's default backend).

    On the CPU: ``xla_cpu_use_fusion_emitters=False``. XLA's CPU fusion emitters (on by default
    in jax 0.10.2, which we use) fuse MJX's kinematics -- each body's quaternion the product of its parent's
    and its joints', down the tree -- into loop fusions that recompute every upstream product
    for every output element: ``smooth.kinematics`` of 256 push-shape scenes took 257 ms, 2.4 ms
    without them; a whole ``mjx.step`` 284 -> 17.5 ms, compile 28 -> 15 s (this repository's
    2-core CPU, 2026-12-17). Our own FK and IK, and the tracker, gain nothing or lose from it,
    so it is set per program, not process-wide. Elsewhere ``None`` (XLA's defaults)."""
    backend = jax.default_backend() if backend is None else backend
    return {"xla_cpu_use_fusion_emitters": False} if backend == "cpu" else None


def jit_mjx(fn, **kwargs):
    """``jax.jit(fn, **kwargs)`` with :func:`mjx_compiler_options` for the default backend: the
    way to jit anything that steps MJX (e.g. ``jit_mjx(jax.vmap(make_executor(...)))``)."""
    return jax.jit(fn, compiler_options=mjx_compiler_options(), **kwargs)


def servo_gains(mj: mujoco.MjModel, ctrladr: Sequence[int]):
    """``(kp, kv)`` arrays of the ``<position>`` servos at ``ctrladr`` (``ctrl`` is a joint angle:
    force = kp (ctrl - q) - kv qdot).  Other actuator types raise ``ValueError``."""
    c = np.asarray(list(ctrladr), int)
    kp, bias = mj.actuator_gainprm[c, 0], mj.actuator_biasprm[c, :3]
    ok = ((mj.actuator_gaintype[c] == mujoco.mjtGain.mjGAIN_FIXED) & (mj.actuator_biastype[c] == mujoco.mjtBias.mjBIAS_AFFINE)
          & (kp > 0) & np.isclose(bias[:, 0], 0.0) & np.isclose(bias[:, 1], -kp))
    if not np.all(ok):
        raise ValueError(f"actuators {c[~ok].tolist()}: expected <position> servos (fixed gain kp, bias -kp q - kv qdot)")
    return kp.astype(float), (-bias[:, 2]).astype(float)


def knot_velocities(q_knots, durations):
    """Joint velocities at the knots of the execution spline: ``q_knots (K + 1, N)`` = the start
    posture then K waypoints, ``durations (K,)`` seconds of each segment (the approach first).
    Zero at the start (the arm is at rest) and at the last waypoint (it is held); a forward
    difference at the first waypoint (the approach does not set the motion's direction);
    central differences (Catmull-Rom) in between.  numpy or JAX arrays."""
    xp = jnp if isinstance(q_knots, jax.Array) else np
    q, h = q_knots, np.asarray(durations, float)
    K = q.shape[0] - 1
    z = xp.zeros_like(q[:1])
    if K < 2:
        return xp.concatenate([z] * (K + 1), 0)
    first = (q[2:3] - q[1:2]) / h[1]
    mid = (q[3:] - q[1:-2]) / (h[1:-1] + h[2:])[:, None]
    return xp.concatenate([z, first, mid, z], 0)


def servo_targets(q_knots, seg_steps: Sequence[int], dt: float, kp=None, kv=None, interp: str = "cubic"):
    """Servo targets ``(sum(seg_steps), N)`` for every physics step of the motion: segment k runs
    from knot k to knot k + 1 of ``q_knots (K + 1, N)`` in ``seg_steps[k]`` steps of ``dt``; step
    j of it targets the spline at fraction (j + 1) / n.  With ``kp`` / ``kv`` (the servos' gains)
    the velocity feed-forward ``(kv / kp) qdot_ref`` is added.  numpy or JAX (traceable)."""
    xp = jnp if isinstance(q_knots, jax.Array) else np
    n = np.asarray(seg_steps, int)
    h = n * float(dt)
    seg = np.repeat(np.arange(len(n)), n)
    s = np.concatenate([(np.arange(k) + 1.0) / k for k in n])[:, None]
    hs = h[seg][:, None]
    q0, q1 = q_knots[seg], q_knots[seg + 1]
    if interp == "linear":
        q, qd = q0 + s * (q1 - q0), (q1 - q0) / hs
    elif interp == "cubic":
        v = knot_velocities(q_knots, h)
        v0, v1 = v[seg] * hs, v[seg + 1] * hs  # tangents scaled to the unit parameter
        s2, s3 = s * s, s * s * s
        q = (2 * s3 - 3 * s2 + 1) * q0 + (s3 - 2 * s2 + s) * v0 + (3 * s2 - 2 * s3) * q1 + (s3 - s2) * v1
        qd = ((6 * s2 - 6 * s) * q0 + (3 * s2 - 4 * s + 1) * v0 + (6 * s - 6 * s2) * q1 + (3 * s2 - 2 * s) * v1) / hs
    else:
        raise ValueError(f"interp: expected 'cubic' or 'linear', got {interp!r}")
    if kp is not None:
        q = q + xp.asarray(np.asarray(kv, float) / np.asarray(kp, float), q.dtype) * qd
    return q


def _schedule(handles, timestep: float, cfg: ExecConfig):
    n_sub = int(round(1.0 / (cfg.waypoint_hz * timestep)))
    if n_sub < 1:
        raise ValueError(f"ExecConfig.waypoint_hz: {cfg.waypoint_hz} Hz is faster than the physics rate")
    n_settle = int(round(cfg.settle_s / timestep))
    n_first = max(int(round(cfg.approach_s / timestep)), n_sub)
    if cfg.velocity_ff:
        if any(len(h.kp) != len(h.ctrladr) for h in handles):
            raise ValueError("ExecConfig.velocity_ff: the arm handles carry no servo gains (build them with arm_handles)")
        kp = np.concatenate([np.asarray(h.kp, float) for h in handles])
        kv = np.concatenate([np.asarray(h.kv, float) for h in handles])
    else:
        kp = kv = None
    return n_sub, n_first, n_settle, kp, kv


def make_executor(handles: Sequence[ArmHandle], timestep: float, cfg: ExecConfig = ExecConfig(),
                  probe=None):
    """Pure ``run(model, data0, trajs (A, T, 4, 4)) -> ExecResult`` for the scene's arms.

    ``handles[i].kin`` is used as data (closed over); vmap ``run`` over trials.  ``probe(model,
    data) -> pytree`` (e.g. :func:`contact_probe`) is evaluated after every segment."""
    handles = tuple(handles)
    n_sub, n_first, n_settle, kp, kv = _schedule(handles, timestep, cfg)
    qadr = [jnp.asarray(h.qadr) for h in handles]
    cadr = [jnp.asarray(h.ctrladr) for h in handles]

    def run(model: mjx.Model, data0: mjx.Data, trajs) -> ExecResult:
        trajs = jnp.asarray(trajs, jnp.float32)
        if trajs.ndim != 4 or trajs.shape[0] != len(handles):
            raise ValueError(f"trajs: expected ({len(handles)}, T, 4, 4), got {trajs.shape}")
        sols = []
        for h, qa, tr in zip(handles, qadr, trajs):
            sols.append(ik_mod.solve_ik_trajectory(h.kin, tr, data0.qpos[qa], cfg.ik))
        # knots of the joint-space spline (T + 1, sum N): current posture, then the waypoints
        q_now = jnp.concatenate([data0.qpos[qa] for qa in qadr])
        q_way = jnp.concatenate([s.q for s in sols], axis=-1)  # (T, sumN)
        q_seq = jnp.concatenate([q_now[None], q_way], 0).astype(jnp.float32)
        all_c = jnp.concatenate(cadr)

        # One flat schedule of physics steps (a single mjx.step in a single scan: compiled once):
        # step s sets the servo targets ctrl[s]; the state after the last step of segment k is
        # recorded in slot k, the end of the settle phase in slot T.
        T = q_seq.shape[0] - 1
        motion = [n_first] + [n_sub] * (T - 1)
        lens = motion + ([n_settle] if n_settle else [])
        seg = np.concatenate([np.full(n, k) for k, n in enumerate(lens)])
        is_end = np.concatenate([np.arange(n) == n - 1 for n in lens])
        slot = np.minimum(seg, T).astype(np.int32)
        ctrl = servo_targets(q_seq, motion, timestep, kp, kv, cfg.interp)
        if n_settle:  # hold the last waypoint
            ctrl = jnp.concatenate([ctrl, jnp.broadcast_to(q_seq[-1], (n_settle, q_seq.shape[1]))], 0)
        probe0 = None if probe is None else jax.tree_util.tree_map(
            lambda x: jnp.zeros((T + 1,) + jnp.shape(x), jnp.asarray(x).dtype), probe(model, data0))
        rec0 = (jnp.zeros((T + 1,) + data0.qpos.shape, data0.qpos.dtype), probe0)

        def step(carry, xs):
            d, rec = carry
            c, end, sl = xs
            d = mjx.step(model, d.replace(ctrl=d.ctrl.at[all_c].set(c.astype(d.ctrl.dtype))))
            new = (d.qpos, None if probe is None else probe(model, d))
            rec = jax.tree_util.tree_map(lambda r, v: r.at[sl].set(jnp.where(end, v, r[sl])), rec, new)
            return (d, rec), None

        xs = (ctrl, jnp.asarray(is_end), jnp.asarray(slot))
        (d, (qpos_wp, probes)), _ = jax.lax.scan(step, (data0, rec0), xs)
        if not n_settle:
            qpos_wp = qpos_wp.at[T].set(d.qpos)
        if probes is not None:
            probes = jax.tree_util.tree_map(lambda r: r[:T], probes)
        stack = lambda f: jnp.stack([f(s) for s in sols])
        return ExecResult(d, qpos_wp, stack(lambda s: s.pos_err), stack(lambda s: s.rot_err),
                          stack(lambda s: s.reachable), stack(lambda s: s.clamped), probes)

    return run


def contact_probe(geoms_a: Sequence[int], geoms_b: Sequence[int], tol: float = 1e-3):
    """``probe(model, data) -> bool``: some active contact (distance <= tol) between a geom of
    ``geoms_a`` and one of ``geoms_b`` (MJX contact list)."""
    ga, gb = jnp.asarray(list(geoms_a)), jnp.asarray(list(geoms_b))

    def probe(model, d):
        c = d._impl.contact
        g0, g1 = c.geom[:, 0], c.geom[:, 1]
        ina = lambda g: jnp.any(g[:, None] == ga[None], -1)
        inb = lambda g: jnp.any(g[:, None] == gb[None], -1)
        pair = (ina(g0) & inb(g1)) | (inb(g0) & ina(g1))
        return jnp.any(pair & (c.dist <= tol))

    return probe


def contact_c(m: mujoco.MjModel, d: mujoco.MjData, geoms_a, geoms_b, tol: float = 1e-3) -> bool:
    """C-MuJoCo counterpart of :func:`contact_probe`."""
    a, b = set(int(g) for g in geoms_a), set(int(g) for g in geoms_b)
    for i in range(d.ncon):
        c = d.contact[i]
        g0, g1 = int(c.geom[0]), int(c.geom[1])
        if ((g0 in a and g1 in b) or (g0 in b and g1 in a)) and c.dist <= tol:
            return True
    return False


def touching_c(m: mujoco.MjModel, d: mujoco.MjData, geoms_a, geoms_b, tol: float = 1e-3) -> bool:
    """Some geom of ``geoms_a`` within ``tol`` (m) of one of ``geoms_b`` in ``d``'s current
    kinematics (``mj_geomDistance``: exact, whatever the geoms' contact margins -- with margin
    0 MuJoCo lists no contact for two geoms 0.05 mm apart; after ``mj_step`` run ``mj_forward``
    (or ``mj_kinematics``) first, the step leaves the kinematics of the state before it)."""
    for a in geoms_a:
        for b in geoms_b:
            if mujoco.mj_geomDistance(m, d, int(a), int(b), 2 * tol + 0.01, None) <= tol:
                return True
    return False


_ik_traj_jit = jax.jit(ik_mod.solve_ik_trajectory, static_argnames=("cfg",))


def execute_c(mj: mujoco.MjModel, d: mujoco.MjData, handles: Sequence[ArmHandle], trajs,
              cfg: ExecConfig = ExecConfig(), probe_c=None):
    """The same execution with MuJoCo's C simulator on one trial (in place on ``d``): IK in JAX,
    identical joint-space interpolation, ``mj_step``.  Returns ``(qpos_wp (T + 1, nq), ik)``
    where ``ik`` is a list of per-arm :class:`ik.IKResult`; with ``probe_c(m, d)`` it returns
    ``(qpos_wp, ik, probes (T,))``.  The reference / fast path for single trials on CPU."""
    trajs = np.asarray(trajs, np.float32)
    if trajs.ndim != 4 or trajs.shape[0] != len(handles):
        raise ValueError(f"trajs: expected ({len(handles)}, T, 4, 4), got {trajs.shape}")
    n_sub, n_first, n_settle, kp, kv = _schedule(handles, mj.opt.timestep, cfg)
    sols = [_ik_traj_jit(h.kin, jnp.asarray(tr), jnp.asarray(d.qpos[list(h.qadr)], jnp.float32), cfg=cfg.ik)
            for h, tr in zip(handles, trajs)]
    cadr = np.concatenate([np.asarray(h.ctrladr) for h in handles])
    q_now = np.concatenate([d.qpos[list(h.qadr)] for h in handles])
    q_seq = np.concatenate([q_now[None], np.concatenate([np.asarray(s.q, np.float64) for s in sols], -1)], 0)
    motion = [n_first] + [n_sub] * (len(q_seq) - 2)
    ctrl = servo_targets(q_seq, motion, mj.opt.timestep, kp, kv, cfg.interp)
    rec, probes = [], []
    i = 0
    for n in motion:
        for _ in range(n):
            d.ctrl[cadr] = ctrl[i]
            mujoco.mj_step(mj, d)
            i += 1
        rec.append(d.qpos.copy())
        if probe_c is not None:
            probes.append(probe_c(mj, d))
    d.ctrl[cadr] = q_seq[-1]  # hold the last waypoint
    for _ in range(n_settle):
        mujoco.mj_step(mj, d)
    rec.append(d.qpos.copy())
    if probe_c is not None:
        return np.stack(rec), sols, np.asarray(probes)
    return np.stack(rec), sols
