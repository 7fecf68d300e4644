"""Damped-least-squares inverse kinematics in JAX on the arms' MuJoCo kinematic chain.

The tool frame coincides with the arm's ``flange`` site (a tool's frame is its mount point, see
:mod:`dreamitate_jax.sim.tools`), so a tool pose target is a flange pose target.

Forward kinematics is MuJoCo's own recursion (``mj_kinematics`` / ``mjx.kinematics``) restricted
to the arm's hinge chain, on the arrays of the compiled model (``chain_from_model``): ~100x
cheaper than a full ``mjx.kinematics`` call of a scene, and equal to it (tests check against
MuJoCo's C kinematics to 1e-6 m).

``solve_ik`` works on one target and is ``vmap``-able (targets, warm starts, even arms' base
poses -- the base pose is data, not part of the compiled model).  One IK iteration:

    e   = [p* - p ; log(R* R^T)]                      (world-frame position / rotation error)
    J   = [a_j x (p - o_j) ; a_j]_j                   (geometric Jacobian: joint axes a_j, anchors o_j)
    dq  = J^T (J J^T + lambda^2 I)^-1 W e             (damped least squares, step-clipped)
    q   = clip(q + dq, lower, upper)                  (joint limits)

Several restarts (the warm start plus fixed spread-out seeds) run in parallel and the best is
kept.  The safety limit of the paper (Appendix B: "the robot end-effector height is limited to
avoid robot collision with the table top") is enforced *before* solving: the target is lifted so
that every tool point (``ArmKinematics.tool_points``, tool frame) stays at or above
``z_min`` -- the result reports ``clamped``.  The residual of the solution is returned and a
target is ``reachable`` only if it is below ``pos_tol`` / ``rot_tol``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from dreamitate_jax import geometry as geo
from dreamitate_jax.sim import arms

__all__ = ["IKConfig", "IKResult", "ArmKinematics", "chain_from_model", "make_arm_kinematics", "kinematics_from_model", "flange_pose",
           "apply_safety_limit", "solve_ik", "solve_ik_jit", "solve_ik_trajectory"]


@dataclasses.dataclass(frozen=True)
class IKConfig:
    iterations: int = 60
    damping: float = 0.03  # lambda (m-equivalent)
    max_step: float = 0.25  # max |dq| per iteration (rad)
    rot_weight: float = 0.3  # metres per radian in the error weighting
    restarts: int = 8  # extra seeds besides the warm start (0 = warm start only)
    pos_tol: float = 1e-3  # m
    rot_tol: float = float(np.radians(0.5))  # rad
    z_min: float | None = 0.005  # lowest allowed tool-point height (table z = 0); None = off
    # trajectories: a joint moving more than this (rad) between two waypoints (~10 rad/s at
    # 5-6 fps, beyond the arms' ~3 rad/s joint speeds) marks a change of IK branch; the
    # trajectory is then solved again from each restart's branch at the first waypoint
    max_joint_step: float = 2.0


class IKResult(NamedTuple):
    q: jax.Array  # (N,) joint angles
    pos_err: jax.Array  # () m
    rot_err: jax.Array  # () rad
    reachable: jax.Array  # () bool
    clamped: jax.Array  # () bool: the safety limit lifted the target
    target: jax.Array  # (4, 4) the target actually solved for (after the safety limit)


@struct.dataclass
class ArmKinematics:
    """The serial chain of one arm, read from its compiled MuJoCo model, plus what IK needs.

    body_pos (N, 3), body_rot (N, 3, 3): pose of link i in link i-1 (MuJoCo ``body_pos`` /
    ``body_quat``; link 0's parent is the arm base); axis (N, 3): hinge axes (local);
    flange_pos (3,), flange_rot (3, 3): the ``flange`` site in the last link;
    base_pose (4, 4): world pose of the arm base (data: vmap over it for several arms);
    tool_points (K, 3): tool points in the tool (= flange) frame for the safety limit;
    lower/upper/home (N,).
    """

    body_pos: jax.Array
    body_rot: jax.Array
    axis: jax.Array
    flange_pos: jax.Array
    flange_rot: jax.Array
    base_pose: jax.Array
    tool_points: jax.Array
    lower: jax.Array
    upper: jax.Array
    home: jax.Array
    name: str = struct.field(pytree_node=False)


def chain_from_model(mj: mujoco.MjModel, prefix: str = ""):
    """Serial-chain arrays of the arm ``prefix`` in a compiled model (scene or arm-only).

    Returns dict(body_pos, body_rot, axis, flange_pos, flange_rot, lower, upper, T_world_base)
    with numpy arrays; raises ValueError if joints ``{prefix}joint1..N`` are not a serial chain
    of hinges ending in the site ``{prefix}flange``.
    """
    jids = []
    i = 1
    while True:
        j = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, f"{prefix}joint{i}")
        if j < 0:
            break
        jids.append(j)
        i += 1
    if not jids:
        raise ValueError(f"model: no joints named {prefix}joint1..N")
    bids = [int(mj.jnt_bodyid[j]) for j in jids]
    for k, (j, b) in enumerate(zip(jids, bids)):
        if mj.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE or mj.body_jntnum[b] != 1:
            raise ValueError(f"model: {prefix}joint{k + 1} must be the only hinge of its body")
        if np.any(mj.jnt_pos[j] != 0):
            raise ValueError(f"model: {prefix}joint{k + 1} must sit at its body origin")
        if k and mj.body_parentid[b] != bids[k - 1]:
            raise ValueError(f"model: {prefix}joint1..N are not a serial chain")
    sid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, f"{prefix}flange")
    if sid < 0 or mj.site_bodyid[sid] != bids[-1]:
        raise ValueError(f"model: site {prefix}flange missing or not on the last link")
    d = mujoco.MjData(mj)
    mujoco.mj_kinematics(mj, d)
    base = int(mj.body_parentid[bids[0]])
    Tb = np.eye(4)
    Tb[:3, :3] = d.xmat[base].reshape(3, 3)
    Tb[:3, 3] = d.xpos[base]
    rot = np.zeros((len(bids), 3, 3))
    for k, b in enumerate(bids):
        mujoco.mju_quat2Mat(rot[k].reshape(-1), mj.body_quat[b])
    frot = np.zeros(9)
    mujoco.mju_quat2Mat(frot, mj.site_quat[sid])
    return dict(
        body_pos=mj.body_pos[bids].copy(), body_rot=rot, axis=mj.jnt_axis[jids].copy(),
        flange_pos=mj.site_pos[sid].copy(), flange_rot=frot.reshape(3, 3),
        lower=mj.jnt_range[jids, 0].copy(), upper=mj.jnt_range[jids, 1].copy(), T_world_base=Tb,
    )


def make_arm_kinematics(
    name: str,
    base_pose: np.ndarray | None = None,
    tool_points: np.ndarray | Sequence | None = None,
) -> ArmKinematics:
    """Kinematics of arm ``name`` (see :mod:`arms`) with its base at ``base_pose`` (world)."""
    mj = mujoco.MjModel.from_xml_string(arms.arm_xml(name))
    c = chain_from_model(mj)
    spec = arms.arm_spec(name)
    tp = np.zeros((1, 3)) if tool_points is None else np.asarray(tool_points, np.float64).reshape(-1, 3)
    bp = np.eye(4) if base_pose is None else np.asarray(base_pose, np.float64)
    if bp.shape != (4, 4):
        raise ValueError(f"base_pose: expected (4, 4), got {bp.shape}")
    f = lambda a: jnp.asarray(a, jnp.float32)
    return ArmKinematics(
        body_pos=f(c["body_pos"]), body_rot=f(c["body_rot"]), axis=f(c["axis"]),
        flange_pos=f(c["flange_pos"]), flange_rot=f(c["flange_rot"]), base_pose=f(bp),
        tool_points=f(tp), lower=f(c["lower"]), upper=f(c["upper"]), home=f(spec.home), name=name,
    )


def kinematics_from_model(
    mj: mujoco.MjModel, arm: str, prefix: str = "", tool_points=None,
) -> ArmKinematics:
    """Kinematics of the arm ``prefix`` inside a compiled scene (base pose read from the model),
    so IK and the scene agree exactly."""
    c = chain_from_model(mj, prefix)
    spec = arms.arm_spec(arm)
    if c["axis"].shape[0] != spec.n:
        raise ValueError(f"model: arm {prefix!r} has {c['axis'].shape[0]} joints, {arm} has {spec.n}")
    tp = np.zeros((1, 3)) if tool_points is None else np.asarray(tool_points, np.float64).reshape(-1, 3)
    f = lambda a: jnp.asarray(a, jnp.float32)
    return ArmKinematics(
        body_pos=f(c["body_pos"]), body_rot=f(c["body_rot"]), axis=f(c["axis"]),
        flange_pos=f(c["flange_pos"]), flange_rot=f(c["flange_rot"]), base_pose=f(c["T_world_base"]),
        tool_points=f(tp), lower=f(c["lower"]), upper=f(c["upper"]), home=f(spec.home), name=arm,
    )


def _fk_local(kin: ArmKinematics, q):
    """Flange position/rotation and joint axes/anchors in the arm-base frame: same recursion as
    MuJoCo's ``mj_kinematics`` for a hinge chain (xpos = xpos_parent + R_parent pos,
    R = R_parent R_body R_hinge(q))."""
    eye = jnp.eye(3, dtype=jnp.float32)
    K = geo.hat(kin.axis)  # (N, 3, 3); MuJoCo normalises joint axes, so Rodrigues needs no angle
    K2 = K @ K
    s, c = jnp.sin(q), jnp.cos(q)
    R, p = eye, jnp.zeros(3, jnp.float32)
    axes, anchors = [], []
    for i in range(kin.axis.shape[0]):
        p = p + R @ kin.body_pos[i]
        R = R @ kin.body_rot[i]
        axes.append(R @ kin.axis[i])
        anchors.append(p)
        R = R @ (eye + s[i] * K[i] + (1.0 - c[i]) * K2[i])
    pf = p + R @ kin.flange_pos
    Rf = R @ kin.flange_rot
    return pf, Rf, jnp.stack(axes), jnp.stack(anchors)


def flange_pose(kin: ArmKinematics, q) -> jax.Array:
    """World pose ``(4, 4)`` of the flange (= tool frame) at joint angles ``q (N,)``."""
    p, R, _, _ = _fk_local(kin, q)
    return kin.base_pose @ geo.make_pose(R, p)


def apply_safety_limit(T_target, tool_points, z_min):
    """Lift ``T_target (4, 4)`` along world z so all ``tool_points (K, 3)`` are >= ``z_min``.

    Returns ``(T, clamped)``."""
    if z_min is None:
        return T_target, jnp.asarray(False)
    z = geo.transform_points(T_target, tool_points)[:, 2]
    lift = jnp.maximum(z_min - jnp.min(z), 0.0)
    T = T_target.at[2, 3].add(lift)
    return T, lift > 0


def _restart_seeds(kin: ArmKinematics, n: int):
    """Deterministic spread of seeds around home (within limits, |q| <= pi)."""
    if n == 0:
        return jnp.zeros((0,) + kin.home.shape)
    key = jax.random.PRNGKey(1234)
    lo = jnp.maximum(kin.lower, -jnp.pi)
    hi = jnp.minimum(kin.upper, jnp.pi)
    u = jax.random.uniform(key, (n,) + kin.home.shape)
    rand = lo + u * (hi - lo)
    seeds = rand.at[0].set(kin.home)
    return seeds


def _dls(kin: ArmKinematics, T_local, q0, cfg: IKConfig):
    p_t, R_t = T_local[:3, 3], T_local[:3, :3]
    w = jnp.concatenate([jnp.ones(3), jnp.full(3, cfg.rot_weight)])
    lam2 = cfg.damping**2

    def err(q):
        p, R, ax, anc = _fk_local(kin, q)
        e = jnp.concatenate([p_t - p, geo.so3_log(R_t @ R.T)])
        return e, p, ax, anc

    def body(_, carry):
        q, best_q, best_c = carry
        e, p, ax, anc = err(q)
        c = jnp.linalg.norm(e * w)
        better = c < best_c
        best_q = jnp.where(better, q, best_q)
        best_c = jnp.where(better, c, best_c)
        Jp = jnp.cross(ax, p[None, :] - anc)  # (N, 3)
        J = jnp.concatenate([Jp, ax], -1).T * w[:, None]  # (6, N)
        # damping shrinks near the solution (Levenberg-Marquardt-like) for fast final
        # convergence; the best iterate is kept, so a bad undamped step cannot lose it
        A = J @ J.T + lam2 * jnp.clip(c / 0.05, 1e-4, 1.0) * jnp.eye(6)
        dq = J.T @ jnp.linalg.solve(A, e * w)
        n = jnp.linalg.norm(dq)
        dq = dq * jnp.minimum(1.0, cfg.max_step / jnp.maximum(n, 1e-9))
        return jnp.clip(q + dq, kin.lower, kin.upper), best_q, best_c

    _, q, _ = jax.lax.fori_loop(0, cfg.iterations, body, (q0, q0, jnp.asarray(jnp.inf, jnp.float32)))
    e, _, _, _ = err(q)
    return q, jnp.linalg.norm(e[:3]), jnp.linalg.norm(e[3:])


def _solve_seeds(kin: ArmKinematics, T_world_tool, q_init, cfg: IKConfig):
    """DLS from the warm start and each restart seed: per-seed ``(q (S, N), pos_err (S,),
    rot_err (S,), ok (S,))``, the target after the safety limit, ``clamped`` and the index of
    the seed :func:`solve_ik` keeps."""
    T_world_tool = jnp.asarray(T_world_tool, jnp.float32)
    T, clamped = apply_safety_limit(T_world_tool, kin.tool_points, cfg.z_min)
    T_local = geo.pose_inverse(kin.base_pose) @ T
    seeds = jnp.concatenate([q_init[None], _restart_seeds(kin, cfg.restarts)], 0)
    qs, pe, re = jax.vmap(lambda s: _dls(kin, T_local, s, cfg))(seeds)
    ok = (pe < cfg.pos_tol) & (re < cfg.rot_tol)
    # prefer the warm start's branch when it converged (continuity along trajectories)
    cost = jnp.where(ok, 0.0, pe + cfg.rot_weight * re) + jnp.arange(pe.shape[0]) * 1e-9
    return qs, pe, re, ok, T, clamped, jnp.argmin(cost)


def solve_ik(kin: ArmKinematics, T_world_tool, q_init=None, cfg: IKConfig = IKConfig()) -> IKResult:
    """Joint angles placing the tool frame at ``T_world_tool (4, 4)``.

    ``q_init (N,)`` warm start (default: home).  ``vmap`` over targets / warm starts / ``kin``.
    """
    q_init = kin.home if q_init is None else jnp.asarray(q_init, jnp.float32)
    qs, pe, re, ok, T, clamped, i = _solve_seeds(kin, T_world_tool, q_init, cfg)
    return IKResult(qs[i], pe[i], re[i], ok[i], clamped, T)


def solve_ik_trajectory(kin: ArmKinematics, T_traj, q_init=None, cfg: IKConfig = IKConfig()):
    """IK along a trajectory ``(T, 4, 4)``, each waypoint warm-started from the previous solution.

    The first waypoint uses ``cfg.restarts`` seeds, later ones only the warm start plus two seeds.
    Where the warm start fails (a joint at its limit) a seed of another IK branch takes over and
    some joint swings by several radians between two waypoints -- more than the arm can move
    in a waypoint interval. When the largest joint step along the trajectory exceeds
    ``cfg.max_joint_step``, the trajectory is also solved from each other seed's branch at the
    first waypoint, and of those reaching every waypoint the one with the smallest largest step
    is taken (the scooping demonstrations' pours: 4.8 rad -> see experiments/RESULTS.md).
    Returns an :class:`IKResult` with leading dim T.

    The branches are tried one after another in a ``while_loop`` around a single copy of the
    waypoint scan, stopping after the first when it is smooth: a quarter of the program a
    ``cond`` between one branch and all of them in a batch compiles to, and under ``vmap`` (a
    ``cond`` there computes both sides) only as many passes as the worst trial needs.
    """
    q0 = kin.home if q_init is None else jnp.asarray(q_init, jnp.float32)
    qs, pe, re, ok, T0, clamped0, i_best = _solve_seeds(kin, T_traj[0], q0, cfg)
    cfg_rest = dataclasses.replace(cfg, restarts=min(cfg.restarts, 2))

    def step(q, T):
        r = solve_ik(kin, T, q, cfg_rest)
        return r.q, r

    def along(i):
        first = IKResult(qs[i], pe[i], re[i], ok[i], clamped0, T0)
        if T_traj.shape[0] == 1:
            return jax.tree_util.tree_map(lambda a: a[None], first)
        _, rest = jax.lax.scan(step, first.q, T_traj[1:])
        return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b], 0), first, rest)

    if cfg.restarts == 0 or T_traj.shape[0] < 2:
        return along(i_best)

    n = qs.shape[0]
    idx = jnp.arange(n)
    order = jnp.argsort(jnp.where(idx == i_best, -1, idx))  # the chosen seed first, then the rest

    def body(carry):
        k, best, best_key, need = carry
        r = along(order[k])
        step_max = jnp.max(jnp.abs(jnp.diff(r.q, axis=0)))  # the largest joint step
        kr = jnp.where(jnp.all(r.reachable), step_max, jnp.inf)  # smallest among those reaching all
        take = (k == 0) | (kr < best_key)  # the first branch is the fallback when none reaches all
        best = jax.tree_util.tree_map(lambda a, b: jnp.where(take, b, a), best, r)
        need = jnp.where(k == 0, step_max > cfg.max_joint_step, need)
        return k + 1, best, jnp.where(take, kr, best_key), need

    def cond(carry):
        k, _, _, need = carry
        return (k == 0) | (need & (k < n))

    Tn, N = T_traj.shape[0], q0.shape[0]
    blank = IKResult(jnp.zeros((Tn, N), jnp.float32), jnp.zeros(Tn, jnp.float32), jnp.zeros(Tn, jnp.float32),
                     jnp.zeros(Tn, bool), jnp.zeros(Tn, bool), jnp.zeros((Tn, 4, 4), jnp.float32))
    init = (jnp.asarray(0), blank, jnp.asarray(jnp.inf, jnp.float32), jnp.asarray(False))
    return jax.lax.while_loop(cond, body, init)[1]


solve_ik_jit = jax.jit(solve_ik, static_argnames=("cfg",))
solve_ik_jit.__doc__ = "``jax.jit`` of :func:`solve_ik` (``cfg`` static)."
