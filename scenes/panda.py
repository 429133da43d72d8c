"""Our own Franka Emika Panda model, written from published parameters.

Kinematics: Franka's modified Denavit-Hartenberg (Craig) table from the datasheet.
Inertials: the identified link masses, centres of mass and inertia tensors of
Gaz et al., "Dynamic Identification of the Franka Emika Panda Robot With Retrieval of
Feasible Parameters Using Penalty-Based Optimization", IEEE RA-L 2019 (values in the
DH link frames; inertia about the centre of mass). Gripper values from the Franka
Hand datasheet (0.73 kg, 0-0.04 m travel per finger, 70 N continuous force).

Each link's body frame is its modified-DH frame, so joint ``i`` rotates about the
local z axis of link ``i``. Collision geometry is primitive: one capsule per link 1-7
(``LINK_COLLIDERS``; with ``PandaConfig.link_collisions`` off the links carry the older
visual-only capsules instead), a box for the hand, and box pads with high friction and
torsional friction (MuJoCo condim 4) on the fingers. All shapes of one arm share a negative
collision group: an arm collides with the other arm, the tables and the blocks, never itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

import newton

from .config import ARM_GAINS, PandaConfig

# Modified DH rows (a_{i-1} [m], d_i [m], alpha_{i-1} [rad]) for joints 1..7, then the flange.
PANDA_DH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
FLANGE_D = 0.107
"""Flange offset along link 7's z axis [m]."""
HAND_YAW = -math.pi / 4
"""Hand rotation about the flange z axis [rad] (Franka Hand mounting)."""
TCP_OFFSET = 0.1034
"""Tool centre point past the flange, between the fingertips [m]."""
FINGER_JOINT_OFFSET = 0.0584
"""Finger joint origins past the flange along the hand z axis [m]."""

JOINT_LOWER = (-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973)
JOINT_UPPER = (2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973)
JOINT_VELOCITY_LIMIT = (2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100)
"""Joint velocity limits [rad/s] (datasheet)."""
JOINT_EFFORT_LIMIT = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
"""Joint torque limits [N m] (datasheet)."""
PAD_HALF_HEIGHT = 0.012
"""Half height of a finger pad along the hand axis [m]; the pads are centred on the TCP."""
FINGER_TRAVEL = 0.04
"""Travel of each finger [m]; the opening width is twice the finger coordinate."""

# Identified inertials (Gaz et al. 2019): mass [kg], com [m], (Ixx, Ixy, Ixz, Iyy, Iyz, Izz) [kg m^2].
LINK_INERTIALS = (
    (4.970684, (3.875e-03, 2.081e-03, -4.762e-02), (7.0337e-01, -1.3900e-04, 6.7720e-03, 7.0661e-01, 1.9169e-02, 9.1170e-03)),
    (0.646926, (-3.141e-03, -2.872e-02, 3.495e-03), (7.9620e-03, -3.9250e-03, 1.0254e-02, 2.8110e-02, 7.0400e-04, 2.5995e-02)),
    (3.228604, (2.7518e-02, 3.9252e-02, -6.6502e-02), (3.7242e-02, -4.7610e-03, -1.1396e-02, 3.6155e-02, -1.2805e-02, 1.0830e-02)),
    (3.587895, (-5.317e-02, 1.04419e-01, 2.7454e-02), (2.5853e-02, 7.7960e-03, -1.3320e-03, 1.9552e-02, 8.6410e-03, 2.8323e-02)),
    (1.225946, (-1.1953e-02, 4.1065e-02, -3.8437e-02), (3.5549e-02, -2.1170e-03, -4.0370e-03, 2.9474e-02, 2.2900e-04, 8.6270e-03)),
    (1.666555, (6.0149e-02, -1.4117e-02, -1.0517e-02), (1.9640e-03, 1.0900e-04, -1.1580e-03, 4.3540e-03, 3.4100e-04, 5.4330e-03)),
    (7.35522e-01, (1.0517e-02, -4.252e-03, 6.1597e-02), (1.2516e-02, -4.2800e-04, -1.1960e-03, 1.0027e-02, -7.4100e-04, 4.8150e-03)),
)
HAND_MASS = 0.73
FINGER_MASS = 0.015

ARM_PROFILE_ACCELERATION = (10.0, 10.0, 10.0, 10.0, 20.0, 20.0, 20.0)
"""Joint accelerations of the ramp drive's profile [rad/s^2] (``kernels.drive``), near the datasheet's
(7.5-20). The soft ramp gains lag an accelerating command by ~I a / kp: at 30 / 60 the TCP overshot a
stop by ~1 cm and the scripted expert's grasps hit the table."""
ARM_PROFILE_RESYNC = (0.05, 1.0)
"""The ramp drive re-plans from the measured state when a joint is this far from its command in angle
[rad] or speed [rad/s] (after a reset, or an arm held up by contact); it tracks within ~0.01 / 0.3."""
ARM_ACTUATOR = {"step": newton.JointTargetMode.POSITION, "ramp": newton.JointTargetMode.POSITION_VELOCITY}
ARM_ARMATURE = (0.3, 0.3, 0.3, 0.3, 0.11, 0.11, 0.11)

# Joint limits as MuJoCo's stiff default limit constraint (solref 0.01 s = 2 substeps, critically damped), raw
# mode, instead of Newton's force-space limit gains, which are soft for 87 N m drives.
HARD_LIMITS = {
    "mujoco:solreflimit": wp.vec2(0.01, 1.0),
    "mujoco:solreflimit_mode": 1,
    "mujoco:solimplimit": wp.types.vector(5, wp.float32)(0.99, 0.999, 0.001, 0.5, 2.0),
}


@dataclass(frozen=True)
class PandaIndices:
    """Builder-local indices of one Panda added by :func:`add_panda`."""

    root_joint: int
    """Fixed joint that mounts link 0 on the world (its ``joint_X_p`` is the base pose)."""
    arm_joints: tuple[int, ...]
    finger_joints: tuple[int, int]
    bodies: tuple[int, ...]
    """link0..link7, hand, left finger, right finger."""
    hand_body: int
    tcp_site: int
    shapes: tuple[int, ...]


def _quat_about(axis, angle: float) -> wp.quat:
    return wp.quat_from_axis_angle(wp.vec3(*axis), float(angle))


def _dh_parent_xform(a: float, d: float, alpha: float) -> wp.transform:
    """Joint frame in its parent link's frame for a modified-DH row at theta = 0."""
    return wp.transform(wp.vec3(a, -d * math.sin(alpha), d * math.cos(alpha)), _quat_about((1, 0, 0), alpha))


def _inertia_matrix(ixx, ixy, ixz, iyy, iyz, izz) -> wp.mat33:
    return wp.mat33(ixx, ixy, ixz, ixy, iyy, iyz, ixz, iyz, izz)


def _capsule_between(builder, body, p0, p1, radius, cfg, label, custom_attributes=None):
    """Capsule along the segment p0-p1 (link frame); a sphere-like capsule when they coincide."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    seg = p1 - p0
    length = float(np.linalg.norm(seg))
    centre = wp.vec3(*((p0 + p1) * 0.5))
    if length < 1e-6:
        q = wp.quat_identity()
    else:
        q = wp.quat_between_vectors(wp.vec3(0.0, 0.0, 1.0), wp.vec3(*(seg / length)))
    return builder.add_shape_capsule(
        body, xform=wp.transform(centre, q), radius=radius, half_height=max(0.5 * length, 1e-3), cfg=cfg, label=label,
        custom_attributes=custom_attributes,
    )


# Collision capsules of links 1-7: (start, end, radius) in the link's modified-DH frame [m].
# Approximations of the real Panda's housings, sized from Franka's published drawings (link
# housings ~12 cm across at the shoulder and elbow, ~11 cm along the forearm, ~10 cm at the
# wrist, ~9 cm at the flange), not from any mesh; each capsule follows a joint axis or the
# segment between two joint axes, so it turns with the link the real housing belongs to.
# Slightly generous rather than short: a capsule reaching into its neighbour of the same arm
# costs nothing (an arm never collides with itself).
LINK_COLLIDERS = (
    # link 1: column of joint 1 from the base housing (0.14 m above the base) up to the
    # shoulder, whose top is the capsule's upper cap (6 cm above the joint-2 axis).
    ((0.0, 0.0, -0.19), (0.0, 0.0, 0.0), 0.06),
    # link 2: shoulder knuckle (cap around the joint-2 axis) and the whole upper arm, coaxial
    # with joint 3, to the elbow level (joint 3's origin, 0.316 m on).
    ((0.0, 0.0, 0.0), (0.0, -0.316, 0.0), 0.06),
    # link 3: elbow, from the top of the upper arm to the joint-4 axis 8.25 cm forward; the
    # cap there is the joint-4 knuckle.
    ((0.0, 0.0, 0.0), (0.0825, 0.0, 0.0), 0.06),
    # link 4: from the joint-4 knuckle back to the forearm axis (8.25 cm behind it) and 10 cm
    # along it, where link 5's housing begins.
    ((0.0, 0.0, 0.0), (-0.0825, 0.10, 0.0), 0.06),
    # link 5: forearm, coaxial with joint 5, from the elbow end (0.29 m before the wrist) to
    # the joint-6 knuckle.
    ((0.0, 0.0, -0.29), (0.0, 0.0, -0.07), 0.055),
    # link 6: wrist knuckle around the joint-6 axis and its arm to the joint-7 axis 8.8 cm on.
    ((0.0, 0.0, 0.0), (0.088, 0.0, 0.0), 0.05),
    # link 7: flange housing, coaxial with joint 7, up to the flange face (0.107 m) where the
    # hand mounts.
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.062), 0.045),
)

LINK_CONTACT = {"mujoco:solref": wp.vec2(0.01, 1.0), "mujoco:solref_mode": 1}
"""Link capsule contacts: MuJoCo solref time constant 0.01 s (2 substeps, critically damped, raw
mode) instead of the default 0.02 s, which lets two arms meeting at their joint speed limits
(~1.5 m/s closing) sink ~1 cm into each other before the contact stops them."""

# Visual capsules per link (link 0 always; links 1-7 with link_collisions off): (start, end,
# radius) in the link frame. Ends are the next joint origins.
_LINK_CAPSULES = (
    ((0.0, 0.0, 0.05), (0.0, 0.0, 0.26), 0.065),
    ((0.0, 0.0, -0.12), (0.0, 0.0, 0.0), 0.065),
    ((0.0, 0.0, 0.0), (0.0, -0.25, 0.0), 0.06),
    ((0.0, 0.0, -0.06), (0.0825, 0.0, 0.0), 0.06),
    ((0.0, 0.0, 0.0), (-0.0825, 0.30, 0.0), 0.06),
    ((0.0, 0.0, -0.22), (0.0, 0.0, -0.05), 0.05),
    ((0.0, 0.0, 0.0), (0.088, 0.0, 0.0), 0.05),
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.08), 0.045),
)


def add_panda(
    builder: newton.ModelBuilder,
    base_xform: wp.transform,
    *,
    config: PandaConfig,
    collision_group: int,
    joint_q: tuple[float, ...],
    prefix: str,
) -> PandaIndices:
    """Add one Panda (fixed to the world at ``base_xform``) to ``builder``.

    Args:
        builder: Builder with SolverMuJoCo's custom attributes registered.
        base_xform: Pose of link 0 in the world [m, xyzw quaternion].
        config: Gripper and contact settings.
        collision_group: Negative Newton collision group shared by all shapes of this arm,
            so the arm never collides with itself but does with everything else.
        joint_q: Initial 7 arm joint angles [rad] followed by the finger coordinate [m].
        prefix: Label prefix (e.g. ``"arm0"``).
    """
    if collision_group >= 0:
        raise ValueError(f"collision_group must be negative (no self collisions), got {collision_group}")
    if len(joint_q) != 8:
        raise ValueError(f"joint_q needs 7 arm angles and 1 finger coordinate, got {len(joint_q)} values")
    gravcomp = {"mujoco:gravcomp": 1.0}
    visual = newton.ModelBuilder.ShapeConfig(density=0.0, collision_group=0, has_shape_collision=False)
    # gap 0: a link pair enters MuJoCo's contact buffer only when it touches (Newton's default
    # 0.1 m detection gap would fill it with inactive entries; a pair takes the larger gap).
    link_cfg = newton.ModelBuilder.ShapeConfig(density=0.0, collision_group=collision_group, mu=0.8, gap=0.0)
    hand_cfg = newton.ModelBuilder.ShapeConfig(density=0.0, collision_group=collision_group, mu=0.8)
    pad_cfg = newton.ModelBuilder.ShapeConfig(
        density=0.0,
        collision_group=collision_group,
        mu=config.pad_friction,
        mu_torsional=config.pad_torsional_friction,
        mu_rolling=0.0,
    )
    pad_attrs = {"mujoco:condim": 4}

    bodies, shapes, joints = [], [], []
    link0 = builder.add_link(xform=base_xform, mass=3.0, inertia=_inertia_matrix(0.02, 0, 0, 0.02, 0, 0.02), label=f"{prefix}/link0")
    bodies.append(link0)
    root_joint = builder.add_joint_fixed(-1, link0, parent_xform=base_xform, label=f"{prefix}/mount")
    joints.append(root_joint)
    shapes.append(_capsule_between(builder, link0, *_LINK_CAPSULES[0][:2], _LINK_CAPSULES[0][2], visual, f"{prefix}/link0_vis"))

    parent = link0
    arm_joints = []
    arm_ke, arm_kd = ARM_GAINS[config.arm_drive]
    for i, ((a, d, alpha), (mass, com, inertia)) in enumerate(zip(PANDA_DH, LINK_INERTIALS)):
        link = builder.add_link(
            mass=mass, com=wp.vec3(*com), inertia=_inertia_matrix(*inertia), lock_inertia=True,
            label=f"{prefix}/link{i + 1}", custom_attributes=gravcomp,
        )
        j = builder.add_joint_revolute(
            parent, link, parent_xform=_dh_parent_xform(a, d, alpha), axis=(0.0, 0.0, 1.0),
            limit_lower=JOINT_LOWER[i], limit_upper=JOINT_UPPER[i],
            target_ke=arm_ke[i], target_kd=arm_kd[i], armature=ARM_ARMATURE[i],
            effort_limit=JOINT_EFFORT_LIMIT[i], velocity_limit=JOINT_VELOCITY_LIMIT[i],
            actuator_mode=ARM_ACTUATOR[config.arm_drive], target_q=joint_q[i],
            label=f"{prefix}/joint{i + 1}", custom_attributes={"mujoco:jnt_actgravcomp": True, **HARD_LIMITS},
        )
        if config.link_collisions:
            p0, p1, radius = LINK_COLLIDERS[i]
            shapes.append(_capsule_between(builder, link, p0, p1, radius, link_cfg, f"{prefix}/link{i + 1}_geom",
                                           custom_attributes=LINK_CONTACT))
        else:
            p0, p1, radius = _LINK_CAPSULES[i + 1]
            shapes.append(_capsule_between(builder, link, p0, p1, radius, visual, f"{prefix}/link{i + 1}_geom"))
        bodies.append(link)
        joints.append(j)
        arm_joints.append(j)
        parent = link

    hand_frame = wp.transform(wp.vec3(0.0, 0.0, FLANGE_D), _quat_about((0, 0, 1), HAND_YAW))
    hand = builder.add_link(
        mass=HAND_MASS, com=wp.vec3(-0.01, 0.0, 0.03), inertia=_inertia_matrix(0.001, 0, 0, 0.0025, 0, 0.0017),
        lock_inertia=True, label=f"{prefix}/hand", custom_attributes=gravcomp,
    )
    joints.append(builder.add_joint_fixed(parent, hand, parent_xform=hand_frame, label=f"{prefix}/hand_mount"))
    bodies.append(hand)
    # Hand housing: 20 cm wide along the finger axis (y), stops short of the finger joints.
    shapes.append(builder.add_shape_box(hand, xform=wp.transform(wp.vec3(0.0, 0.0, 0.03), wp.quat_identity()),
                                        hx=0.03, hy=0.1, hz=0.028, cfg=hand_cfg, label=f"{prefix}/hand_geom"))
    tcp_site = builder.add_site(hand, xform=wp.transform(wp.vec3(0.0, 0.0, TCP_OFFSET), wp.quat_identity()),
                                label=f"{prefix}/tcp")

    finger_joints = []
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = builder.add_link(
            mass=FINGER_MASS, com=wp.vec3(0.0, sign * 0.01, 0.03), inertia=_inertia_matrix(2.4e-6, 0, 0, 2.4e-6, 0, 1.0e-6),
            lock_inertia=True, label=f"{prefix}/{side}_finger", custom_attributes=gravcomp,
        )
        j = builder.add_joint_prismatic(
            hand, finger, parent_xform=wp.transform(wp.vec3(0.0, 0.0, FINGER_JOINT_OFFSET), wp.quat_identity()),
            axis=(0.0, sign, 0.0), limit_lower=0.0, limit_upper=FINGER_TRAVEL,
            target_ke=config.finger_ke, target_kd=config.finger_kd, armature=config.finger_armature,
            effort_limit=config.finger_force_limit, velocity_limit=0.2,
            actuator_mode=newton.JointTargetMode.POSITION, target_q=joint_q[7],
            label=f"{prefix}/{side}_finger_joint", custom_attributes=HARD_LIMITS,
        )
        # Finger body (visual) and the pad whose inner face sits on the finger's joint plane.
        shapes.append(builder.add_shape_box(finger, xform=wp.transform(wp.vec3(0.0, sign * 0.012, 0.022), wp.quat_identity()),
                                            hx=0.01, hy=0.008, hz=0.022, cfg=visual, label=f"{prefix}/{side}_finger_vis"))
        shapes.append(builder.add_shape_box(finger, xform=wp.transform(wp.vec3(0.0, sign * 0.005, TCP_OFFSET - FINGER_JOINT_OFFSET), wp.quat_identity()),
                                            hx=0.0105, hy=0.005, hz=PAD_HALF_HEIGHT, cfg=pad_cfg, label=f"{prefix}/{side}_pad",
                                            custom_attributes=pad_attrs))
        bodies.append(finger)
        joints.append(j)
        finger_joints.append(j)

    builder.add_articulation(joints, label=f"{prefix}")
    q_start = builder.joint_q_start[arm_joints[0]]
    for i in range(7):
        builder.joint_q[q_start + i] = joint_q[i]
    for j in finger_joints:
        builder.joint_q[builder.joint_q_start[j]] = joint_q[7]
    return PandaIndices(
        root_joint=root_joint, arm_joints=tuple(arm_joints), finger_joints=tuple(finger_joints),
        bodies=tuple(bodies), hand_body=hand, tcp_site=tcp_site, shapes=tuple(shapes),
    )
