"""Serial-chain multibody dynamics for COBRA: a drop-in for MJX's forward pass.

COBRA is a floating base (link 0, free joint) followed by a serial chain of links, each hinged to
the previous one. MJX steps any kinematic tree by unrolling it level by level in Python, so its
program holds one copy of the tree's kinematics per level and its trace and XLA compile time
grow with the number of links. For a chain, every tree pass is a prefix sum over links:

* poses: ``X_k = X_{k-1} · T_k(q_k)`` (position, quaternion), one ``lax.scan`` over the hinged
  links, parent to child;
* spatial velocities, velocity-product accelerations: ``cvel_k = Σ_{j ≤ k} cdof_j q̇_j``, a
  cumulative sum parent to child;
* composite inertias, RNE body forces, external wrenches: ``Σ_{j ≥ k}``, a cumulative sum child
  to parent.

All spatial quantities are MuJoCo's: world-frame 6-vectors ``[angular; linear]`` at the
subtree centre of mass of the root body (``subtree_com[body_rootid]``), inertias and motion
dofs (``cdof``) in that frame. With every dof on one path from the root, the mass matrix
``M_ij = cdof_i · Ic[max(body_i, body_j)] cdof_j + δ_ij armature_i`` of the 6 + n_joints dofs is
dense; it is solved by a dense Cholesky factorisation.

:func:`kinematics` is ``mjx.fwd_velocity(m, mjx.fwd_position(m, d))`` and :func:`dynamics` is
``mjx.fwd_actuation`` + ``mjx.fwd_acceleration`` then ``qacc = qacc_smooth`` (no constraints,
joint damping folded into the armature: :func:`cobrax.robot.fold_damping`), for models that
:func:`check_chain` accepts. Every parameter is read from the MJX model arrays (masses,
inertias, body and inertial frames, joint axes and anchors, armature, damping, stiffness,
actuator gain / bias / gear / ranges, gravity, geom frames), so models edited by
:func:`cobrax.rollout.robot_model` act as they do in MJX.

Filled ``mjx.Data`` fields (the others are left as they were): by :func:`kinematics` ``qpos``
(free-joint quaternion normalised, as MJX does), ``xpos``, ``xquat``, ``xmat``, ``xipos``,
``ximat``, ``xanchor``, ``xaxis``, ``geom_xpos``, ``geom_xmat``, ``subtree_com``, ``cdof``,
``cvel``, ``cdof_dot``, ``qfrc_passive``, ``qfrc_bias``, ``actuator_length``; by
:func:`dynamics` ``actuator_force``, ``qfrc_actuator``, ``qfrc_smooth``, ``qacc_smooth`` and
``qacc``. ``mjx.euler`` then integrates (it reads ``qacc``, ``qvel``, ``qpos``, ``act``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.scipy.linalg import cho_factor, cho_solve
from mujoco import mjx

_FREE = int(mujoco.mjtJoint.mjJNT_FREE)
_HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)
_DSBL = mujoco.mjtDisableBit


def check_chain(m: mjx.Model | mujoco.MjModel) -> None:
    """Raise ``ValueError`` unless ``m`` is a COBRA-like serial chain that :func:`kinematics` and
    :func:`dynamics` simulate exactly: bodies 1..n each the child of the previous one, a free
    joint on body 1 and one hinge on each later body, joint-transmission actuators with fixed
    gain and affine (or no) bias and no activation, no tendons, mocap bodies, gravity
    compensation or fluid forces, no stiffness on the free joint, constraints disabled and the
    Euler damping folded into the armature (:func:`cobrax.robot.fold_damping`)."""
    problems = []
    nb = int(m.nbody)
    n = nb - 1
    parent = np.asarray(m.body_parentid)
    if n < 1 or not np.array_equal(parent, np.r_[0, np.arange(n)]):
        problems.append(f"bodies are not one serial chain (body_parentid {parent.tolist()})")
    jt, jb = np.asarray(m.jnt_type), np.asarray(m.jnt_bodyid)
    want_t = np.r_[_FREE, np.full(max(n - 1, 0), _HINGE)]
    if not (np.array_equal(jt, want_t) and np.array_equal(jb, np.arange(1, nb))):
        problems.append(
            "joints must be a free joint on body 1 and one hinge on each later body "
            f"(jnt_type {jt.tolist()}, jnt_bodyid {jb.tolist()})"
        )
    tr = np.asarray(m.actuator_trntype)
    trnid = np.asarray(m.actuator_trnid)[:, 0] if m.nu else np.zeros(0, int)
    if m.nu and (
        np.any(tr != int(mujoco.mjtTrn.mjTRN_JOINT))
        or np.any(trnid < 1)
        or np.any(trnid >= len(jt))
    ):
        problems.append("every actuator must drive a hinge joint (trntype joint)")
    if m.nu and np.any(np.asarray(m.actuator_dyntype) != int(mujoco.mjtDyn.mjDYN_NONE)):
        problems.append("actuators must have no activation dynamics (dyntype none)")
    if m.nu and np.any(np.asarray(m.actuator_gaintype) != int(mujoco.mjtGain.mjGAIN_FIXED)):
        problems.append("actuator gains must be fixed (gaintype fixed)")
    bias_ok = (int(mujoco.mjtBias.mjBIAS_NONE), int(mujoco.mjtBias.mjBIAS_AFFINE))
    if m.nu and not np.all(np.isin(np.asarray(m.actuator_biastype), bias_ok)):
        problems.append("actuator biases must be affine or none")
    for name in ("na", "ntendon", "nmocap"):
        if int(getattr(m, name)):
            problems.append(f"{name} must be 0, got {int(getattr(m, name))}")
    if np.any(np.asarray(m.body_gravcomp) != 0):
        problems.append("gravity compensation (body_gravcomp) is not modelled")
    opt = m.opt
    if (
        float(np.asarray(opt.density)) != 0
        or float(np.asarray(opt.viscosity)) != 0
        or np.any(np.asarray(opt.wind) != 0)
    ):
        problems.append("fluid forces (opt.density, viscosity, wind) are not modelled")
    if len(jt) and float(np.asarray(m.jnt_stiffness)[0]) != 0:
        problems.append("the free joint must have no stiffness")
    flags = int(opt.disableflags)
    if not flags & int(_DSBL.mjDSBL_CONSTRAINT):
        problems.append("constraints must be disabled")
    if not flags & int(_DSBL.mjDSBL_EULERDAMP):
        problems.append("Euler damping must be folded into the armature (robot.fold_damping)")
    if problems:
        raise ValueError(
            "robot.dynamics=chain: the model is not a COBRA-like serial chain: "
            + "; ".join(problems)
        )


# ----------------------------------------------------------------------------- small algebra


def _quat_mul(u, v):
    """Hamilton product of (..., 4) quaternions (w, x, y, z)."""
    uw, ux, uy, uz = jnp.moveaxis(u, -1, 0)
    vw, vx, vy, vz = jnp.moveaxis(v, -1, 0)
    return jnp.stack(
        [
            uw * vw - ux * vx - uy * vy - uz * vz,
            uw * vx + ux * vw + uy * vz - uz * vy,
            uw * vy - ux * vz + uy * vw + uz * vx,
            uw * vz + ux * vy - uy * vx + uz * vw,
        ],
        -1,
    )


def _rotate(v, q):
    """(..., 3) vectors rotated by (..., 4) unit quaternions."""
    s, u = q[..., :1], q[..., 1:]
    r = 2 * jnp.sum(u * v, -1, keepdims=True) * u + (s * s - jnp.sum(u * u, -1, keepdims=True)) * v
    return r + 2 * s * jnp.cross(u, v)


def _quat_to_mat(q):
    """(..., 3, 3) rotation matrices of (..., 4) unit quaternions."""
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    return jnp.stack(
        [
            jnp.stack(
                [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1
            ),
            jnp.stack(
                [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1
            ),
            jnp.stack(
                [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1
            ),
        ],
        -2,
    )


def _skew(v):
    """(..., 3, 3) matrices S with S @ u = v × u."""
    x, y, z = jnp.moveaxis(v, -1, 0)
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def _motion_cross(u, v):
    """Spatial motion cross product ``u ×ₘ v`` of (..., 6) motions [angular; linear]."""
    ang = jnp.cross(u[..., :3], v[..., :3])
    lin = jnp.cross(u[..., 3:], v[..., :3]) + jnp.cross(u[..., :3], v[..., 3:])
    return jnp.concatenate([ang, lin], -1)


def _force_cross(v, f):
    """Spatial force cross product ``v ×_f f`` of a (..., 6) motion and a (..., 6) force."""
    ang = jnp.cross(v[..., :3], f[..., :3]) + jnp.cross(v[..., 3:], f[..., 3:])
    lin = jnp.cross(v[..., :3], f[..., 3:])
    return jnp.concatenate([ang, lin], -1)


def _rev_cumsum(x):
    """Σ_{j ≥ k} x_j along axis 0 (child-to-parent accumulation over a chain)."""
    return jnp.flip(jnp.cumsum(jnp.flip(x, 0), 0), 0)


def _spatial_inertia(m: mjx.Model, d: mjx.Data):
    """(n, 6, 6) inertias of bodies 1..n in the world frame at the root's subtree COM (MuJoCo's
    ``cinert``): ``[[I_c, S(h)], [-S(h), m 1]]`` with ``h = m (xipos - c)`` and ``I_c`` the
    rotational inertia about c."""
    mass = m.body_mass[1:]
    R = d.ximat[1:]
    off = d.xipos[1:] - d.subtree_com[1]
    i_com = jnp.einsum("nij,nj,nkj->nik", R, m.body_inertia[1:], R)
    eye = jnp.eye(3, dtype=R.dtype)
    oo = jnp.sum(off * off, -1)[:, None, None] * eye - off[:, :, None] * off[:, None, :]
    i_c = i_com + mass[:, None, None] * oo
    sh = _skew(mass[:, None] * off)
    top = jnp.concatenate([i_c, sh], -1)
    bot = jnp.concatenate([-sh, mass[:, None, None] * eye], -1)
    return jnp.concatenate([top, bot], -2)


def _per_body(m: mjx.Model, x):
    """Sum (nv, ...) per-dof values into (n, ...) per body (bodies 1..n; dofs 0..5 on body 1)."""
    return jnp.concatenate([jnp.sum(x[:6], 0, keepdims=True), x[6:]], 0)


def _dof_body_index(m: mjx.Model) -> np.ndarray:
    """(nv,) chain index (body id - 1) of each dof's body."""
    return np.asarray(m.dof_bodyid) - 1


# ----------------------------------------------------------------------------- forward pass


def kinematics(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """``mjx.fwd_velocity(m, mjx.fwd_position(m, d))`` for a chain (see the module docstring for
    the fields it fills)."""
    dt = d.qpos.dtype
    qadr = np.asarray(m.jnt_qposadr)
    qpos = d.qpos
    quat0 = qpos[3:7] / jnp.linalg.norm(qpos[3:7])
    qpos = qpos.at[3:7].set(quat0)
    pos0 = qpos[0:3]

    # hinged bodies 2..n: the transform from the parent's frame, X_k = [p_k + R_k a_k - R'_k a_k]
    # with a_k the joint anchor in the body frame and R'_k = R_k · rot(axis_k, q_k - q0_k)
    jpos, jaxis = m.jnt_pos[1:], m.jnt_axis[1:]
    angle = qpos[qadr[1:]] - m.qpos0[qadr[1:]]
    qloc = jnp.concatenate([jnp.cos(angle / 2)[:, None], jaxis * jnp.sin(angle / 2)[:, None]], -1)
    bquat = m.body_quat[2:]
    rel_quat = _quat_mul(bquat, qloc)
    rel_pos = m.body_pos[2:] + _rotate(jpos, bquat) - _rotate(jpos, rel_quat)

    def link(carry, x):
        p, q = carry
        rp, rq = x
        new = (p + _rotate(rp, q), _quat_mul(q, rq))
        return new, new

    _, (hpos, hquat) = jax.lax.scan(link, (pos0, quat0), (rel_pos, rel_quat))
    bpos = jnp.concatenate([pos0[None], hpos], 0)  # (n, 3) bodies 1..n
    bq = jnp.concatenate([quat0[None], hquat], 0)
    # a hinge's anchor and axis in the world, from its parent's frame (the axis is unchanged by
    # the rotation about it)
    ppos, pq = bpos[:-1], bq[:-1]
    pre_q = _quat_mul(pq, bquat)
    anchor = ppos + _rotate(m.body_pos[2:], pq) + _rotate(jpos, pre_q)
    axis = _rotate(jaxis, pre_q)
    xanchor = jnp.concatenate([pos0[None], anchor], 0)
    xaxis = jnp.concatenate([jnp.array([[0.0, 0.0, 1.0]], dt), axis], 0)

    zero3 = jnp.zeros((1, 3), dt)
    xpos = jnp.concatenate([zero3, bpos], 0)
    xquat = jnp.concatenate([jnp.array([[1.0, 0.0, 0.0, 0.0]], dt), bq], 0)
    xmat = _quat_to_mat(xquat)
    xipos = xpos + _rotate(m.body_ipos, xquat)
    ximat = _quat_to_mat(_quat_mul(xquat, m.body_iquat))
    gb = np.asarray(m.geom_bodyid)
    if m.ngeom:
        gq = xquat[gb]
        d = d.replace(
            geom_xpos=xpos[gb] + _rotate(m.geom_pos, gq),
            geom_xmat=_quat_to_mat(_quat_mul(gq, m.geom_quat)),
        )

    # subtree centres of mass (the world body's is the whole model's)
    mass = m.body_mass
    msum = _rev_cumsum(mass[1:])
    mpos = _rev_cumsum(mass[1:, None] * xipos[1:])
    stc = jnp.where(
        (msum < mujoco.mjMINVAL)[:, None],
        xipos[1:],
        mpos / jnp.maximum(msum, mujoco.mjMINVAL)[:, None],
    )
    subtree_com = jnp.concatenate([stc[:1], stc], 0)
    c = stc[0]

    # motion dofs at c: free translation, free rotation about the body axes, hinges
    R1 = xmat[1]
    o1 = c - pos0
    rot = R1.T  # rows: the body's axes in the world
    cdof = jnp.concatenate(
        [
            jnp.concatenate([jnp.zeros((3, 3), dt), jnp.eye(3, dtype=dt)], 1),
            jnp.concatenate([rot, jnp.cross(rot, o1)], 1),
            jnp.concatenate([axis, jnp.cross(axis, c - anchor)], 1),
        ],
        0,
    )

    qvel = d.qvel
    cdq = cdof * qvel[:, None]
    cvel_b = jnp.cumsum(_per_body(m, cdq), 0)  # (n, 6)
    cvel = jnp.concatenate([jnp.zeros((1, 6), dt), cvel_b], 0)
    # cdof_dot = (velocity of the dof's parent) ×ₘ cdof; the free rotation's parent velocity is
    # the free translation's
    v_trans = jnp.sum(cdq[:3], 0)
    cdof_dot = jnp.concatenate(
        [
            jnp.zeros((3, 6), dt),
            _motion_cross(v_trans[None], cdof[3:6]),
            _motion_cross(cvel_b[:-1], cdof[6:]),
        ],
        0,
    )

    # RNE without acceleration: bias forces of gravity and velocity products
    grav = jnp.zeros((3,), dt) if m.opt.disableflags & _DSBL.mjDSBL_GRAVITY else m.opt.gravity
    cacc = jnp.concatenate([jnp.zeros((3,), dt), -grav]) + jnp.cumsum(
        _per_body(m, cdof_dot * qvel[:, None]), 0
    )
    d = d.replace(xipos=xipos, ximat=ximat, subtree_com=subtree_com)
    inert = _spatial_inertia(m, d)
    f_loc = jnp.einsum("nij,nj->ni", inert, cacc) + _force_cross(
        cvel_b, jnp.einsum("nij,nj->ni", inert, cvel_b)
    )
    cfrc = _rev_cumsum(f_loc)
    qfrc_bias = jnp.sum(cdof * cfrc[_dof_body_index(m)], -1)

    qfrc_passive = jnp.zeros_like(qvel)
    if not m.opt.disableflags & _DSBL.mjDSBL_SPRING:
        qh = qpos[qadr[1:]]
        spring = -m.jnt_stiffness[1:] * (qh - m.qpos_spring[qadr[1:]])
        qfrc_passive = qfrc_passive.at[6:].add(spring)
    if not m.opt.disableflags & _DSBL.mjDSBL_DAMPER:
        qfrc_passive = qfrc_passive - m.dof_damping * qvel

    d = d.replace(
        qpos=qpos,
        xpos=xpos,
        xquat=xquat,
        xmat=xmat,
        xanchor=xanchor,
        xaxis=xaxis,
        cdof=cdof,
        cvel=cvel,
        cdof_dot=cdof_dot,
        qfrc_bias=qfrc_bias,
        qfrc_passive=qfrc_passive,
    )
    if m.nu:
        d = d.replace(actuator_length=m.actuator_gear[:, 0] * qpos[_actuator_qadr(m)])
    return d


def _actuator_qadr(m: mjx.Model) -> np.ndarray:
    return np.asarray(m.jnt_qposadr)[np.asarray(m.actuator_trnid)[:, 0]]


def _actuator_dadr(m: mjx.Model) -> np.ndarray:
    return np.asarray(m.jnt_dofadr)[np.asarray(m.actuator_trnid)[:, 0]]


def mass_matrix(m: mjx.Model, d: mjx.Data) -> jax.Array:
    """(nv, nv) joint-space inertia ``M`` (armature on the diagonal) at the kinematics in ``d``:
    ``M_ij = cdof_i · Ic[max(b_i, b_j)] cdof_j`` with ``Ic`` the composite inertia of the
    subchain from a body to the tail."""
    ic = _rev_cumsum(_spatial_inertia(m, d))
    b = _dof_body_index(m)
    f = jnp.einsum("vij,vj->vi", ic[b], d.cdof)  # Ic[b_j] cdof_j
    full = d.cdof @ f.T  # [i, j] = cdof_i · Ic[b_j] cdof_j
    upper = b[None, :] >= b[:, None]
    return jnp.where(upper, full, full.T) + jnp.diag(m.dof_armature)


def dynamics(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """``mjx.fwd_actuation`` + ``mjx.fwd_acceleration`` for a chain, then ``qacc =
    qacc_smooth`` (no constraints; the folded armature holds the implicit damping). ``d`` must
    hold :func:`kinematics` of its state."""
    dt = d.qpos.dtype
    qfrc_actuator = jnp.zeros_like(d.qvel)
    if m.nu and not m.opt.disableflags & _DSBL.mjDSBL_ACTUATION:
        ctrl = d.ctrl
        lim = np.asarray(m.actuator_ctrllimited, bool)
        if not m.opt.disableflags & _DSBL.mjDSBL_CLAMPCTRL and lim.any():
            r = m.actuator_ctrlrange
            ctrl = jnp.where(lim, jnp.clip(ctrl, r[:, 0], r[:, 1]), ctrl)
        gear = m.actuator_gear[:, 0]
        dadr = _actuator_dadr(m)
        length = gear * d.qpos[_actuator_qadr(m)]
        vel = gear * d.qvel[dadr]
        affine = np.asarray(m.actuator_biastype) == int(mujoco.mjtBias.mjBIAS_AFFINE)
        bp = m.actuator_biasprm
        bias = jnp.where(affine, bp[:, 0] + bp[:, 1] * length + bp[:, 2] * vel, 0.0)
        force = m.actuator_gainprm[:, 0] * ctrl + bias
        flim = np.asarray(m.actuator_forcelimited, bool)
        if flim.any():
            r = m.actuator_forcerange
            force = jnp.where(flim, jnp.clip(force, r[:, 0], r[:, 1]), force)
        qfrc_actuator = qfrc_actuator.at[dadr].add(gear * force)
        jlim = np.asarray(m.jnt_actfrclimited, bool)[np.asarray(m.dof_jntid)]
        if jlim.any():
            r = m.jnt_actfrcrange[np.asarray(m.dof_jntid)]
            qfrc_actuator = jnp.where(
                jlim, jnp.clip(qfrc_actuator, r[:, 0], r[:, 1]), qfrc_actuator
            )
        d = d.replace(actuator_force=force)

    # body wrenches (world force, torque at xipos) as spatial forces at c, summed tail to body
    f, t = d.xfrc_applied[1:, :3], d.xfrc_applied[1:, 3:]
    c = d.subtree_com[1]
    fx = jnp.concatenate([t + jnp.cross(d.xipos[1:] - c, f), f], -1)
    qfrc_xfrc = jnp.sum(d.cdof * _rev_cumsum(fx)[_dof_body_index(m)], -1)

    qfrc_smooth = d.qfrc_passive - d.qfrc_bias + qfrc_actuator + d.qfrc_applied + qfrc_xfrc
    factor = cho_factor(mass_matrix(m, d))
    qacc = cho_solve(factor, qfrc_smooth).astype(dt)
    return d.replace(
        qfrc_actuator=qfrc_actuator, qfrc_smooth=qfrc_smooth, qacc_smooth=qacc, qacc=qacc
    )


#: the two pieces jitted on their own, as :func:`cobrax.rollout.advance` uses MJX's
kinematics_jit = jax.jit(kinematics)
dynamics_jit = jax.jit(dynamics)
