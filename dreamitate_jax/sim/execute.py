"""Execute tool trajectories in MJX: IK per waypoint, interpolated position targets, physics
stepping at the control rate; ``vmap`` over trials so one jitted call runs N scenes x
trajectories.

A trajectory is world-frame tool poses ``(T, 4, 4)`` at ``ExecConfig.waypoint_hz`` (the video
model's fps: 5-6).  For each arm, waypoints are solved by :func:`ik.solve_ik_trajectory` (warm
started from the arm's current posture, safety limit on).  Between waypoints the servo targets
are linearly interpolated in joint space at every physics step (``ctrl`` = control rate =
physics rate); the arm first moves from its current posture to waypoint 0 in
``ExecConfig.approach_s``.

``make_executor`` returns a pure function ``run(model, data0, trajs) -> ExecResult`` with
``trajs (A, T, 4, 4)`` (A arms); ``jax.vmap`` it over ``data0`` / ``trajs``.  Scenes of one
task and object differ only in their state (object poses, targets live in ``data0`` / the
metric's inputs), so N scenes x M trajectories of one object are one call; scenes with
different objects (another letter) are different models: one call per object.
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
           "put_scene", "execute_c", "contact_probe", "contact_c"]


@dataclasses.dataclass(frozen=True)
class ExecConfig:
    waypoint_hz: float = 6.0
    settle_s: float = 0.3  # extra time holding the last waypoint
    approach_s: float = 1.0  # time for the move from the current posture to waypoint 0
    ik: ik_mod.IKConfig = ik_mod.IKConfig(restarts=4)
    record_every: int = 0  # >0: record qpos every that many physics steps (else per waypoint)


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

    def __hash__(self):
        return hash((self.prefix, self.qadr, self.ctrladr))


def arm_handles(mj: mujoco.MjModel, scene: scenes.Scene) -> tuple:
    out = []
    for mnt in scene.arms:
        n = len(ik_mod.arms.arm_spec(mnt.arm).a)
        kin = ik_mod.kinematics_from_model(mj, mnt.arm, mnt.prefix, tools.tool_spec(mnt.tool).tip_points)
        out.append(ArmHandle(mnt.prefix, tuple(int(i) for i in scenes.arm_qpos_adr(mj, mnt.prefix, n)),
                             tuple(int(i) for i in scenes.arm_ctrl_adr(mj, mnt.prefix, n)), kin))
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


def make_executor(handles: Sequence[ArmHandle], timestep: float, cfg: ExecConfig = ExecConfig(),
                  probe=None):
    """Pure ``run(model, data0, trajs (A, T, 4, 4)) -> ExecResult`` for the scene's arms.

    ``handles[i].kin`` is used as data (closed over); vmap ``run`` over trials.  ``probe(model,
    data) -> pytree`` (e.g. :func:`contact_probe`) is evaluated after every segment."""
    handles = tuple(handles)
    n_sub = int(round(1.0 / (cfg.waypoint_hz * timestep)))
    n_settle = int(round(cfg.settle_s / timestep))
    n_first = max(int(round(cfg.approach_s / timestep)), n_sub)
    if n_sub < 1:
        raise ValueError(f"ExecConfig.waypoint_hz: {cfg.waypoint_hz} Hz is faster than the physics rate")
    qadr = [jnp.asarray(h.qadr) for h in handles]
    cadr = [jnp.asarray(h.ctrladr) for h in handles]

    def run(model: mjx.Model, data0: mjx.Data, trajs) -> ExecResult:
        trajs = jnp.asarray(trajs, jnp.float32)
        if trajs.ndim != 4 or trajs.shape[0] != len(handles):
            raise ValueError(f"trajs: expected ({len(handles)}, T, 4, 4), got {trajs.shape}")
        sols = []
        for h, qa, tr in zip(handles, qadr, trajs):
            sols.append(ik_mod.solve_ik_trajectory(h.kin, tr, data0.qpos[qa], cfg.ik))
        # joint targets per segment: (T + 1, sum N): current posture, then the waypoints
        q_now = jnp.concatenate([data0.qpos[qa] for qa in qadr])
        q_way = jnp.concatenate([s.q for s in sols], axis=-1)  # (T, sumN)
        q_seq = jnp.concatenate([q_now[None], q_way], 0)
        all_c = jnp.concatenate(cadr)

        # One flat schedule of physics steps (a single mjx.step in a single scan: compiled once):
        # step s drives segment seg[s] (0 = approach) at fraction alpha[s]; the state after the
        # last step of segment k is recorded in slot k, the end of the settle phase in slot T.
        T = q_seq.shape[0] - 1
        lens = [n_first] + [n_sub] * (T - 1) + ([n_settle] if n_settle else [])
        seg = np.concatenate([np.full(n, k) for k, n in enumerate(lens)])
        alpha = np.concatenate([(np.arange(n) + 1.0) / n for n in lens]).astype(np.float32)
        is_end = np.concatenate([np.arange(n) == n - 1 for n in lens])
        slot = np.minimum(seg, T).astype(np.int32)
        seg_q = np.minimum(seg, T - 1)
        alpha = np.where(seg >= T, 1.0, alpha).astype(np.float32)  # settle: hold the last target
        probe0 = None if probe is None else jax.tree_util.tree_map(
            lambda x: jnp.zeros((T + 1,) + jnp.shape(x), jnp.asarray(x).dtype), probe(model, data0))
        rec0 = (jnp.zeros((T + 1,) + data0.qpos.shape, data0.qpos.dtype), probe0)

        def step(carry, xs):
            d, rec = carry
            k, al, end, sl = xs
            ctrl = q_seq[k] + al * (q_seq[k + 1] - q_seq[k])
            d = mjx.step(model, d.replace(ctrl=d.ctrl.at[all_c].set(ctrl)))
            new = (d.qpos, None if probe is None else probe(model, d))
            rec = jax.tree_util.tree_map(lambda r, v: r.at[sl].set(jnp.where(end, v, r[sl])), rec, new)
            return (d, rec), None

        xs = (jnp.asarray(seg_q), jnp.asarray(alpha), jnp.asarray(is_end), jnp.asarray(slot))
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
    n_sub = int(round(1.0 / (cfg.waypoint_hz * mj.opt.timestep)))
    n_settle = int(round(cfg.settle_s / mj.opt.timestep))
    n_first = max(int(round(cfg.approach_s / mj.opt.timestep)), n_sub)
    sols = [_ik_traj_jit(h.kin, jnp.asarray(tr), jnp.asarray(d.qpos[list(h.qadr)], jnp.float32), cfg=cfg.ik)
            for h, tr in zip(handles, trajs)]
    cadr = np.concatenate([np.asarray(h.ctrladr) for h in handles])
    q_now = np.concatenate([d.qpos[list(h.qadr)] for h in handles])
    q_seq = np.concatenate([q_now[None], np.concatenate([np.asarray(s.q) for s in sols], -1)], 0)
    rec, probes = [], []
    for k, (a, b) in enumerate(zip(q_seq[:-1], q_seq[1:])):
        n = n_first if k == 0 else n_sub
        for j in range(n):
            d.ctrl[cadr] = a + (j + 1) / n * (b - a)
            mujoco.mj_step(mj, d)
        rec.append(d.qpos.copy())
        if probe_c is not None:
            probes.append(probe_c(mj, d))
    for _ in range(n_settle):
        mujoco.mj_step(mj, d)
    rec.append(d.qpos.copy())
    if probe_c is not None:
        return np.stack(rec), sols, np.asarray(probes)
    return np.stack(rec), sols
