"""The COBRA snake robot: a serial chain of capsule links built from a config.

Geometry (docs/model.md §1): ``n_links`` rigid links of equal length ``length / n_links`` in a chain
along the body's +x axis, link 0 (the head, the tracked link) first. Link ``i`` has its body frame
at its proximal end (for i > 0 the joint to link i-1), its centre of mass and capsule at
``(L/2, 0, 0)``; the capsule's segment runs along the link, ``half_length = L/2 - radius`` so that
capsule + caps span exactly L. Joint k (k = 0..n_links-2) connects link k to link k+1 at
``(L, 0, 0)`` of link k; its hinge axis is the body y axis ("pitch", vertical bending) or z axis
("yaw", horizontal bending), alternating, with even k pitch by default.

Inertia: each link is a solid capsule of uniform density (analytic formula below), written
explicitly into both the MJCF and the URDF so both loaders produce the same model.

Servos (Dynamixel XH540-W270): MuJoCo position actuators with gain ``kp``, torque saturation
``±torque_limit`` (actuator force range) and joint damping ``joint_damping`` (integrated
implicitly by MuJoCo's Euler integrator), plus reflected rotor inertia ``armature``. The no-load
speed bound is enforced on the command: the servo set-point moves toward the gait command at
most ``speed_limit`` rad/s (see :func:`cobrax.rollout`), as the servo's profile generator does.

MJX runs the multibody dynamics (mass matrix, bias forces, Jacobians, semi-implicit Euler) with
its constraint solver disabled and no ground geometry: every terrain force enters through
``xfrc_applied``. Collision is off for all robot geoms (contype = conaffinity = 0).
"""

from __future__ import annotations

import copy
import os
from dataclasses import dataclass

import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from cobrax.contact.base import LinkShape
from cobrax.io import write_text


@dataclass(frozen=True)
class RobotConfig:
    """Host-side robot description (all SI units). docs/model.md §1 defaults."""

    n_links: int = 12
    length: float = 1.7  # total body length (m)
    radius: float = 0.04  # capsule radius (m)
    mass: float = 6.0  # total mass (kg), split evenly over the links
    pitch_parity: str = "even"  # joints with this index parity bend vertically (pitch)
    kp: float = 30.0  # servo position gain (N·m/rad)
    joint_damping: float = 0.5  # servo/joint viscous damping (N·m·s/rad)
    armature: float = 0.01  # reflected rotor inertia (kg·m²)
    torque_limit: float = 10.6  # XH540 stall torque (N·m)
    speed_limit: float = 3.1  # XH540 no-load speed (rad/s)
    contact_points: int = 3  # contact spheres per capsule for the rigid/compliant laws
    dt: float = 1e-3  # integrator step (s)
    gravity: float = 9.81

    def validate(self, path: str = "robot") -> None:
        if not isinstance(self.n_links, int) or self.n_links < 2:
            raise ValueError(f"{path}.n_links: must be an integer >= 2, got {self.n_links!r}")
        for name in ("length", "radius", "mass", "kp", "torque_limit", "speed_limit", "dt"):
            v = getattr(self, name)
            if not v > 0:
                raise ValueError(f"{path}.{name}: must be > 0, got {v!r}")
        for name in ("joint_damping", "armature", "gravity"):
            v = getattr(self, name)
            if not v >= 0:
                raise ValueError(f"{path}.{name}: must be >= 0, got {v!r}")
        if self.radius * 2 > self.link_length:
            raise ValueError(
                f"{path}.radius: capsule diameter {2 * self.radius} exceeds the link "
                f"length {self.link_length:.4f}"
            )
        if self.pitch_parity not in ("even", "odd"):
            raise ValueError(
                f"{path}.pitch_parity: must be 'even' or 'odd', got {self.pitch_parity!r}"
            )
        if not isinstance(self.contact_points, int) or self.contact_points < 1:
            raise ValueError(
                f"{path}.contact_points: must be an integer >= 1, got {self.contact_points!r}"
            )

    @property
    def link_length(self) -> float:
        return self.length / self.n_links

    @property
    def link_mass(self) -> float:
        return self.mass / self.n_links

    @property
    def n_joints(self) -> int:
        return self.n_links - 1

    @property
    def half_length(self) -> float:
        return self.link_length / 2 - self.radius

    def joint_is_pitch(self) -> np.ndarray:
        """(n_joints,) bool: True for pitch (y-axis) joints."""
        k = np.arange(self.n_joints)
        return (k % 2 == 0) if self.pitch_parity == "even" else (k % 2 == 1)


def capsule_inertia(mass: float, radius: float, half_length: float) -> np.ndarray:
    """Principal inertia (I_axis_perp, I_axis_perp, I_axis) of a solid capsule about its centre,
    axis along local z. Cylinder of length 2h plus two hemispheres, uniform density."""
    r, h = radius, half_length
    v_cyl = np.pi * r * r * 2 * h
    v_sph = 4.0 / 3.0 * np.pi * r**3
    rho = mass / (v_cyl + v_sph)
    m_c, m_s = rho * v_cyl, rho * v_sph
    i_axis = m_c * r * r / 2 + m_s * 2 * r * r / 5
    # Hemispheres: centroid 3r/8 from the flat face, parallel axis to the capsule centre.
    i_perp_cyl = m_c * (3 * r * r + (2 * h) ** 2) / 12
    i_perp_sph = m_s * (2 * r * r / 5 + h * h + 3 * h * r / 4)
    return np.array([i_perp_cyl + i_perp_sph, i_perp_cyl + i_perp_sph, i_axis])


def _link_inertia_xyz(cfg: RobotConfig) -> np.ndarray:
    """Diagonal inertia in the link frame, capsule axis along link x."""
    ip, _, ia = capsule_inertia(cfg.link_mass, cfg.radius, cfg.half_length)
    return np.array([ia, ip, ip])


def _fmt(v) -> str:
    return " ".join(f"{x:.10g}" for x in np.atleast_1d(v))


def to_mjcf(cfg: RobotConfig) -> str:
    """MJCF text of the robot (no ground: terrain forces come through xfrc_applied)."""
    cfg.validate()
    L, r, hl = cfg.link_length, cfg.radius, cfg.half_length
    inertia = _link_inertia_xyz(cfg)
    pitch = cfg.joint_is_pitch()
    # capsule along link x: rotate geom z onto x (90° about y)
    q = _fmt([np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0])
    lines = [
        '<mujoco model="cobra">',
        '  <compiler angle="radian" inertiafromgeom="false"/>',
        f'  <option timestep="{cfg.dt:.10g}" gravity="0 0 {-cfg.gravity:.10g}" integrator="Euler">',
        '    <flag constraint="disable" contact="disable"/>',
        "  </option>",
        "  <worldbody>",
    ]
    indent = "    "
    for i in range(cfg.n_links):
        pos = "0 0 0" if i == 0 else f"{L:.10g} 0 0"
        lines.append(f'{indent}<body name="link{i}" pos="{pos}">')
        if i == 0:
            lines.append(f'{indent}  <freejoint name="root"/>')
        else:
            k = i - 1
            axis = "0 1 0" if pitch[k] else "0 0 1"
            lines.append(
                f'{indent}  <joint name="j{k}" type="hinge" axis="{axis}" '
                f'damping="{cfg.joint_damping:.10g}" armature="{cfg.armature:.10g}"/>'
            )
        lines.append(
            f'{indent}  <inertial pos="{L / 2:.10g} 0 0" mass="{cfg.link_mass:.10g}" '
            f'diaginertia="{_fmt(inertia)}"/>'
        )
        lines.append(
            f'{indent}  <geom name="g{i}" type="capsule" size="{r:.10g} {hl:.10g}" '
            f'pos="{L / 2:.10g} 0 0" quat="{q}" contype="0" conaffinity="0" mass="0"/>'
        )
        indent += "  "
    for _ in range(cfg.n_links):
        indent = indent[:-2]
        lines.append(f"{indent}</body>")
    lines.append("  </worldbody>")
    lines.append("  <actuator>")
    for k in range(cfg.n_joints):
        lines.append(
            f'    <position name="servo{k}" joint="j{k}" kp="{cfg.kp:.10g}" forcelimited="true" '
            f'forcerange="{-cfg.torque_limit:.10g} {cfg.torque_limit:.10g}"/>'
        )
    lines.append("  </actuator>")
    lines.append("</mujoco>")
    return "\n".join(lines) + "\n"


def to_urdf(cfg: RobotConfig) -> str:
    """URDF text of the same robot (the seed's Chrono pipeline loaded a URDF).

    URDF has no capsule, free joint or actuator: collision is written as a cylinder of the capsule's
    full length (informational only, cobrax's terrain uses the config's capsules), and
    :func:`model_from_urdf` adds the floating base, servos, armature and options when loading.
    """
    cfg.validate()
    L, r = cfg.link_length, cfg.radius
    ixx, iyy, izz = _link_inertia_xyz(cfg)
    pitch = cfg.joint_is_pitch()
    out = [
        '<?xml version="1.0"?>',
        '<robot name="cobra">',
        '  <mujoco><compiler fusestatic="false" discardvisual="true"/></mujoco>',
    ]
    for i in range(cfg.n_links):
        out += [
            f'  <link name="link{i}">',
            "    <inertial>",
            f'      <origin xyz="{L / 2:.10g} 0 0" rpy="0 0 0"/>',
            f'      <mass value="{cfg.link_mass:.10g}"/>',
            f'      <inertia ixx="{ixx:.10g}" iyy="{iyy:.10g}" izz="{izz:.10g}" ixy="0" ixz="0" '
            'iyz="0"/>',
            "    </inertial>",
            "    <collision>",
            f'      <origin xyz="{L / 2:.10g} 0 0" rpy="0 {np.pi / 2:.10g} 0"/>',
            f'      <geometry><cylinder radius="{r:.10g}" length="{L:.10g}"/></geometry>',
            "    </collision>",
            "  </link>",
        ]
    for k in range(cfg.n_joints):
        axis = "0 1 0" if pitch[k] else "0 0 1"
        out += [
            f'  <joint name="j{k}" type="continuous">',
            f'    <parent link="link{k}"/>',
            f'    <child link="link{k + 1}"/>',
            f'    <origin xyz="{L:.10g} 0 0" rpy="0 0 0"/>',
            f'    <axis xyz="{axis}"/>',
            f'    <dynamics damping="{cfg.joint_damping:.10g}"/>',
            "  </joint>",
        ]
    out.append("</robot>")
    return "\n".join(out) + "\n"


def model_from_config(cfg: RobotConfig) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(to_mjcf(cfg))


def model_from_urdf(path: str, cfg: RobotConfig) -> mujoco.MjModel:
    """Load a URDF written by :func:`to_urdf` (or an equivalent one) and complete it: floating
    base on the root link, servo actuators, armature, options. Collision is disabled (the terrain
    models supply all ground forces)."""
    spec = mujoco.MjSpec.from_file(os.fspath(path))
    spec.option.timestep = cfg.dt
    spec.option.gravity = [0.0, 0.0, -cfg.gravity]
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    root = spec.worldbody.first_body()
    if root is None:
        raise ValueError(f"{path}: URDF has no links")
    root.add_freejoint(name="root")
    for g in spec.geoms:
        g.contype = 0
        g.conaffinity = 0
    for j in spec.joints:
        if j.type == mujoco.mjtJoint.mjJNT_HINGE:
            j.armature = cfg.armature
    hinge_names = [j.name for j in spec.joints if j.type == mujoco.mjtJoint.mjJNT_HINGE]
    for name in hinge_names:
        a = spec.add_actuator(
            name=f"servo{name[1:]}", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT
        )
        a.set_to_position(kp=cfg.kp)
        a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.forcerange = [-cfg.torque_limit, cfg.torque_limit]
    return spec.compile()


def export_model(cfg: RobotConfig, fmt: str, out: str) -> None:
    if fmt == "mjcf":
        write_text(out, to_mjcf(cfg))
    elif fmt == "urdf":
        write_text(out, to_urdf(cfg))
    else:
        raise ValueError(f"--format: expected mjcf or urdf, got {fmt!r}")


@dataclass(frozen=True)
class Robot:
    """A built robot: the MuJoCo model (host), its MJX model (device) and static index arrays."""

    cfg: RobotConfig
    mj_model: mujoco.MjModel
    mjx_model: mjx.Model
    link_body: np.ndarray  # (n_links,) MuJoCo body ids of the links
    link_geom: np.ndarray  # (n_links,) geom ids
    root_body: np.ndarray  # (n_links,) root body id for each link (for cvel's reference point)

    @property
    def n_links(self) -> int:
        return self.cfg.n_links

    def link_shape(self, dtype=jnp.float32) -> LinkShape:
        n = self.cfg.n_links
        return LinkShape(
            radius=jnp.full((n,), self.cfg.radius, dtype),
            half_length=jnp.full((n,), self.cfg.half_length, dtype),
            mass=jnp.full((n,), self.cfg.link_mass, dtype),
        )


def fold_damping(m: mujoco.MjModel) -> mujoco.MjModel:
    """The same dynamics with one mass-matrix factorisation per step instead of two.

    MuJoCo's Euler integrator treats joint damping D implicitly: it factorises M + h·D and solves
    (M + h·D) q̈ = f_smooth, after the forward pass has already factorised M for the smooth
    acceleration M⁻¹ f_smooth, which the integrator then discards. With no constraints (the
    robot's model disables them: every ground force is applied as a body wrench), M is used for
    nothing else, so adding h·D to the armature (the diagonal of M) and disabling the
    integrator's damping step gives the same q̈ from a single factorisation. Returns a copy;
    the physical model (export, MuJoCo C references) stays as it is."""
    if not m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT):
        raise ValueError("fold_damping needs a model with constraints disabled")
    if m.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER:
        raise ValueError("fold_damping is for the Euler integrator")
    f = copy.copy(m)
    if not m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP):
        f.dof_armature[:] = m.dof_armature + m.opt.timestep * m.dof_damping
        f.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    return f


def build_robot(cfg: RobotConfig, mj_model: mujoco.MjModel | None = None) -> Robot:
    cfg.validate()
    m = mj_model if mj_model is not None else model_from_config(cfg)
    link_body = np.array(
        [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"link{i}") for i in range(cfg.n_links)]
    )
    if np.any(link_body < 0):
        raise ValueError("robot model: expected bodies named link0..link{n-1}")
    link_geom = np.array([int(np.flatnonzero(m.geom_bodyid == b)[0]) for b in link_body])
    return Robot(
        cfg=cfg,
        mj_model=m,
        mjx_model=mjx.put_model(fold_damping(m)),
        link_body=link_body,
        link_geom=link_geom,
        root_body=np.asarray(m.body_rootid)[link_body],
    )


def initial_qpos(robot: Robot, pos=(0.0, 0.0, None), yaw: float = 0.0) -> np.ndarray:
    """Straight robot lying on z = 0 along heading ``yaw``; ``pos`` is the head's proximal end,
    z defaults to the capsule radius (just touching a flat ground)."""
    q = robot.mj_model.qpos0.copy()
    x, y, z = pos
    q[0:3] = [x, y, robot.cfg.radius if z is None else z]
    q[3:7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    return q
