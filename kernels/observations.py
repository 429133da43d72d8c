"""Observations in the scene frame (origin between the tables at table-top height).

Layout: ``bimanual_newton/spaces.py``. Everything is read from joint coordinates (and the
DH forward kinematics of the TCP), so observations are current right after a reset too.
"""

from __future__ import annotations

import warp as wp

from kernels.mirror import canonical_quat  # the one sign rule that makes M an exact involution


@wp.kernel
def update_tcp_motion(
    tcp_pose: wp.array2d[wp.transform],  # (N, 2) TCP pose now
    reset_mask: wp.array[wp.int32],  # (N,) 1: the world was just reset (no velocity history)
    update_unmasked: int,  # 1: also advance the worlds that were not reset
    inv_control_dt: float,
    # outputs
    tcp_prev: wp.array2d[wp.vec3],  # (N, 2) TCP position of the previous control step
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
        tcp_vel[w, arm] = (p - tcp_prev[w, arm]) * inv_control_dt
        tcp_prev[w, arm] = p


@wp.kernel
def compute_observations(
    tcp_pose: wp.array2d[wp.transform],  # (N, 2)
    tcp_vel: wp.array2d[wp.vec3],  # (N, 2)
    joint_q: wp.array[wp.float32],
    arm_q_start: wp.array2d[wp.int32],  # (N, 2)
    object_q_start: wp.array2d[wp.int32],  # (N, K)
    object_active: wp.array2d[wp.int32],  # (N, K)
    goals: wp.array2d[wp.vec3],  # (N, K) desired positions, world frame
    table_top: float,
    hide_partner_arm: int,  # 1: arm 1's state reads as zeros (human-robot mode)
    # outputs
    robot: wp.array3d[wp.float32],  # (N, 2, 7)
    objects: wp.array3d[wp.float32],  # (N, K, 7)
    desired: wp.array3d[wp.float32],  # (N, K, 3)
    achieved: wp.array3d[wp.float32],  # (N, K, 3)
    mask: wp.array2d[wp.float32],  # (N, K)
    tokens: wp.array3d[wp.float32],  # (N, K, 24)
    policy: wp.array2d[wp.float32],  # (N, 14 + 10 K)
):
    """One thread per world: every observation buffer of that world."""
    w = wp.tid()
    num_slots = object_q_start.shape[1]
    origin = wp.vec3(0.0, 0.0, table_top)
    for arm in range(2):
        visible = float(1.0)
        if hide_partner_arm != 0 and arm == 1:
            visible = 0.0
        p = (wp.transform_get_translation(tcp_pose[w, arm]) - origin) * visible
        v = tcp_vel[w, arm] * visible
        start = arm_q_start[w, arm]
        width = (joint_q[start + 7] + joint_q[start + 8]) * visible
        for c in range(3):
            robot[w, arm, c] = p[c]
            robot[w, arm, 3 + c] = v[c]
        robot[w, arm, 6] = width
    for k in range(num_slots):
        active = float(object_active[w, k])
        q0 = object_q_start[w, k]
        pos = (wp.vec3(joint_q[q0 + 0], joint_q[q0 + 1], joint_q[q0 + 2]) - origin) * active
        quat = canonical_quat(wp.quat(joint_q[q0 + 3], joint_q[q0 + 4], joint_q[q0 + 5], joint_q[q0 + 6]))
        goal = (goals[w, k] - origin) * active
        mask[w, k] = active
        for c in range(3):
            objects[w, k, c] = pos[c]
            achieved[w, k, c] = pos[c]
            desired[w, k, c] = goal[c]
        for c in range(4):
            objects[w, k, 3 + c] = quat[c] * active
        # token = [robot (14), object (7), goal (3)]
        for arm in range(2):
            for c in range(7):
                tokens[w, k, arm * 7 + c] = robot[w, arm, c]
        for c in range(7):
            tokens[w, k, 14 + c] = objects[w, k, c]
        for c in range(3):
            tokens[w, k, 21 + c] = desired[w, k, c]
    for arm in range(2):
        for c in range(7):
            policy[w, arm * 7 + c] = robot[w, arm, c]
    for k in range(num_slots):
        for c in range(7):
            policy[w, 14 + k * 7 + c] = objects[w, k, c]
        for c in range(3):
            policy[w, 14 + num_slots * 7 + k * 3 + c] = desired[w, k, c]
