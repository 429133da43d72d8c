"""Observations in the scene frame (origin between the tables at table-top height).

Layout: ``bimanual_newton/spaces.py``. Everything is read from joint coordinates (and the
DH forward kinematics of the TCP), so observations are current right after a reset too.
"""

from __future__ import annotations

from dataclasses import dataclass

import warp as wp

from kernels.ik import tcp_poses
from scenes import spaces
from scenes.layout import FINGER_Q, NUM_ARMS

# The layout of scenes.spaces as kernel constants (offsets into the rows written below).
ROBOT_DIM = wp.constant(spaces.ROBOT_DIM)
ARM_STATE_DIM = wp.constant(spaces.ARM_STATE_DIM)
OBJECT_DIM = wp.constant(spaces.OBJECT_DIM)
GOAL_DIM = wp.constant(spaces.GOAL_DIM)
TCP_POS = wp.constant(spaces.TCP_POS.start)
TCP_VEL = wp.constant(spaces.TCP_VEL.start)
FINGER_WIDTH = wp.constant(spaces.FINGER_WIDTH)
OBJ_POS = wp.constant(spaces.OBJ_POS.start)
OBJ_QUAT = wp.constant(spaces.OBJ_QUAT.start)
TOKEN_ROBOT = wp.constant(spaces.TOKEN_ROBOT.start)
TOKEN_OBJECT = wp.constant(spaces.TOKEN_OBJECT.start)
TOKEN_GOAL = wp.constant(spaces.TOKEN_GOAL.start)
FINGER_0 = wp.constant(FINGER_Q)


@wp.func
def canonical_quat(q: wp.quat) -> wp.quat:
    """Of ``q`` and ``-q`` (x y z w) the one whose first nonzero of (w, z, y, x) is positive.

    The sign rule of ``bimanual_newton.mirror.canonical_quat``: with it the mirror map is an
    exact involution on observed orientations.
    """
    flip = q[3] < 0.0 or (
        q[3] == 0.0 and (q[2] < 0.0 or (q[2] == 0.0 and (q[1] < 0.0 or (q[1] == 0.0 and q[0] < 0.0))))
    )
    if flip:
        return wp.quat(-q[0], -q[1], -q[2], -q[3])
    return q


@wp.kernel
def update_tcp_motion_kernel(
    tcp_pose: wp.array2d[wp.transform],  # (N, 2) TCP pose now
    reset_mask: wp.array[wp.int32],  # (N,) 1: the world was just reset (no velocity history)
    update_unmasked: int,  # 1: also advance the worlds that were not reset
    inv_control_dt: float,
    tcp_prev_in: wp.array2d[wp.vec3],  # (N, 2) TCP position of the previous control step
    # outputs
    tcp_prev: wp.array2d[wp.vec3],  # (N, 2) TCP position now, for the next step (the env passes tcp_prev_in itself)
    tcp_vel: wp.array2d[wp.vec3],  # (N, 2) finite-difference TCP velocity [m/s]
    tcp_target: wp.array2d[wp.vec3],  # (N, 2) reset worlds: the action filter restarts at the TCP
):
    """One thread per (world, arm): TCP velocity over the last control step, or a fresh start after a reset."""
    w, arm = wp.tid()
    p = wp.transform_get_translation(tcp_pose[w, arm])
    if reset_mask[w] != 0:
        tcp_vel[w, arm] = wp.vec3(0.0)
        tcp_prev[w, arm] = p
        tcp_target[w, arm] = p
    elif update_unmasked != 0:
        tcp_vel[w, arm] = (p - tcp_prev_in[w, arm]) * inv_control_dt
        tcp_prev[w, arm] = p


@wp.struct
class ObservationLayout:
    """Where the observation reads the arms and blocks, and its frame; built once by the env. Holds
    none of the differentiable inputs (``bimanual_newton.diff``)."""

    arm_q_start: wp.array2d[wp.int32]  # (N, 2)
    object_q_start: wp.array2d[wp.int32]  # (N, K)
    object_active: wp.array2d[wp.int32]  # (N, K)
    table_top: float  # height of the scene frame's origin [m]
    hide_partner_arm: int  # 1: arm 1's state reads as zeros (human-robot mode)


@wp.struct
class Observations:
    """The observation buffers of every world (layout ``scenes.spaces``; ``bimanual_newton.buffers.ObservationBuffers``)."""

    robot: wp.array3d[wp.float32]  # (N, 2, 7)
    objects: wp.array3d[wp.float32]  # (N, K, 7)
    desired: wp.array3d[wp.float32]  # (N, K, 3)
    achieved: wp.array3d[wp.float32]  # (N, K, 3)
    mask: wp.array2d[wp.float32]  # (N, K)
    tokens: wp.array3d[wp.float32]  # (N, K, 24)
    policy: wp.array2d[wp.float32]  # (N, 14 + 10 K)


@wp.kernel
def compute_observations_kernel(
    tcp_pose: wp.array2d[wp.transform],  # (N, 2)
    tcp_vel: wp.array2d[wp.vec3],  # (N, 2)
    joint_q: wp.array[wp.float32],
    goals: wp.array2d[wp.vec3],  # (N, K) desired positions, world frame
    layout: ObservationLayout,
    # outputs
    out: Observations,
):
    """One thread per world: every observation buffer of that world."""
    w = wp.tid()
    arm_q_start = layout.arm_q_start
    object_q_start = layout.object_q_start
    object_active = layout.object_active
    table_top = layout.table_top
    hide_partner_arm = layout.hide_partner_arm
    robot = out.robot
    objects = out.objects
    desired = out.desired
    achieved = out.achieved
    mask = out.mask
    tokens = out.tokens
    policy = out.policy
    num_slots = object_q_start.shape[1]
    origin = wp.vec3(0.0, 0.0, table_top)
    for arm in range(NUM_ARMS):
        visible = float(1.0)
        if hide_partner_arm != 0 and arm == 1:
            visible = 0.0
        p = (wp.transform_get_translation(tcp_pose[w, arm]) - origin) * visible
        v = tcp_vel[w, arm] * visible
        start = arm_q_start[w, arm]
        width = (joint_q[start + FINGER_0] + joint_q[start + FINGER_0 + 1]) * visible
        for c in range(3):
            robot[w, arm, TCP_POS + c] = p[c]
            robot[w, arm, TCP_VEL + c] = v[c]
        robot[w, arm, FINGER_WIDTH] = width
    for k in range(num_slots):
        active = float(object_active[w, k])
        q0 = object_q_start[w, k]
        pos = (wp.vec3(joint_q[q0 + 0], joint_q[q0 + 1], joint_q[q0 + 2]) - origin) * active
        quat = canonical_quat(wp.quat(joint_q[q0 + 3], joint_q[q0 + 4], joint_q[q0 + 5], joint_q[q0 + 6]))
        goal = (goals[w, k] - origin) * active
        mask[w, k] = active
        for c in range(3):
            objects[w, k, OBJ_POS + c] = pos[c]
            achieved[w, k, c] = pos[c]
            desired[w, k, c] = goal[c]
        for c in range(4):
            objects[w, k, OBJ_QUAT + c] = quat[c] * active
        # token = [robot (14), object (7), goal (3)]
        for arm in range(NUM_ARMS):
            for c in range(ARM_STATE_DIM):
                tokens[w, k, TOKEN_ROBOT + arm * ARM_STATE_DIM + c] = robot[w, arm, c]
        for c in range(OBJECT_DIM):
            tokens[w, k, TOKEN_OBJECT + c] = objects[w, k, c]
        for c in range(GOAL_DIM):
            tokens[w, k, TOKEN_GOAL + c] = desired[w, k, c]
    # policy = [robot (14), objects (7 K), goals (3 K)]
    for arm in range(NUM_ARMS):
        for c in range(ARM_STATE_DIM):
            policy[w, arm * ARM_STATE_DIM + c] = robot[w, arm, c]
    goals_start = ROBOT_DIM + num_slots * OBJECT_DIM
    for k in range(num_slots):
        for c in range(OBJECT_DIM):
            policy[w, ROBOT_DIM + k * OBJECT_DIM + c] = objects[w, k, c]
        for c in range(GOAL_DIM):
            policy[w, goals_start + k * GOAL_DIM + c] = desired[w, k, c]


# --- host side ----------------------------------------------------------------------------
def update_tcp_motion(
    *, tcp_pose: wp.array, reset_mask: wp.array, update_unmasked: bool, inv_control_dt: float,
    tcp_prev: wp.array, tcp_vel: wp.array, tcp_target: wp.array, tcp_prev_in: wp.array | None = None,
):
    """TCP velocities over the last control step; reset worlds restart their history (and action filter) at the TCP.

    ``tcp_prev_in`` (default: ``tcp_prev``, updated in place) is the previous position; pass a separate
    array to record the launch on a ``wp.Tape``."""
    prev = tcp_prev if tcp_prev_in is None else tcp_prev_in
    wp.launch(update_tcp_motion_kernel, dim=tcp_pose.shape, device=tcp_pose.device,
              inputs=[tcp_pose, reset_mask, int(update_unmasked), inv_control_dt, prev], outputs=[tcp_prev, tcp_vel, tcp_target])


def compute_observations(*, tcp_pose: wp.array, tcp_vel: wp.array, joint_q: wp.array, goals: wp.array,
                         layout: ObservationLayout, out: Observations):
    """Write every observation buffer (layout ``scenes.spaces``) of every world."""
    wp.launch(compute_observations_kernel, dim=out.robot.shape[0], device=out.robot.device,
              inputs=[tcp_pose, tcp_vel, joint_q, goals, layout], outputs=[out])


def observation_layout(*, arm_q_start: wp.array, object_q_start: wp.array, object_active: wp.array, table_top: float,
                       hide_partner_arm: bool) -> ObservationLayout:
    """The index arrays, the slots in play and the frame as one :class:`ObservationLayout`."""
    layout = ObservationLayout()
    layout.arm_q_start, layout.object_q_start, layout.object_active = arm_q_start, object_q_start, object_active
    layout.table_top, layout.hide_partner_arm = table_top, int(hide_partner_arm)
    return layout


def observations(*, robot: wp.array, objects: wp.array, desired: wp.array, achieved: wp.array, mask: wp.array,
                 tokens: wp.array, policy: wp.array) -> Observations:
    """The observation buffers as one :class:`Observations`."""
    out = Observations()
    out.robot, out.objects, out.desired, out.achieved = robot, objects, desired, achieved
    out.mask, out.tokens, out.policy = mask, tokens, policy
    return out


@dataclass(frozen=True)
class ObserveStage:
    """What :func:`observe_worlds` reads and writes besides the joint angles: the env's arrays and
    structs, built once (none is ever reassigned)."""

    arm_q_start: wp.array  # (N, 2)
    arm_root_joint: wp.array  # (N, 2)
    joint_X_p: wp.array  # the model's joint frames (the arm bases' poses)
    dh: wp.array  # the Panda's DH table
    tcp_in_link7: wp.transform
    tcp_pose: wp.array  # (N, 2) out
    inv_control_dt: float
    tcp_prev: wp.array  # (N, 2)
    tcp_vel: wp.array  # (N, 2)
    tcp_target: wp.array  # (N, 2)
    goals: wp.array  # (N, K)
    layout: ObservationLayout


def observe_tcp_motion(*, stage: ObserveStage, reset_mask: wp.array, update_unmasked: bool):
    """:func:`update_tcp_motion` on the stage's arrays (TCP poses already current)."""
    s = stage
    update_tcp_motion(tcp_pose=s.tcp_pose, reset_mask=reset_mask, update_unmasked=update_unmasked,
                      inv_control_dt=s.inv_control_dt, tcp_prev=s.tcp_prev, tcp_vel=s.tcp_vel, tcp_target=s.tcp_target)


def observe_state(*, joint_q: wp.array, stage: ObserveStage, out: Observations):
    """:func:`compute_observations` of every world from the stage's arrays into ``out``."""
    s = stage
    compute_observations(tcp_pose=s.tcp_pose, tcp_vel=s.tcp_vel, joint_q=joint_q, goals=s.goals, layout=s.layout,
                         out=out)


def observe_worlds(*, joint_q: wp.array, reset_mask: wp.array, stage: ObserveStage, out: Observations):
    """After a reset of the worlds in ``reset_mask``: TCP poses (forward kinematics), their motion
    history restarted there, and every world's observations into ``out``."""
    s = stage
    tcp_poses(joint_q=joint_q, arm_q_start=s.arm_q_start, arm_root_joint=s.arm_root_joint, joint_X_p=s.joint_X_p,
              dh=s.dh, tcp_in_link7=s.tcp_in_link7, tcp_pose=s.tcp_pose)
    observe_tcp_motion(stage=s, reset_mask=reset_mask, update_unmasked=False)
    observe_state(joint_q=joint_q, stage=s, out=out)
