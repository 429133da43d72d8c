"""Per-world scene layout on the device: table gap and robot base poses.

Tables and arm bases are fixed-root bodies; SolverMuJoCo reads their root joints'
``joint_X_p`` into MuJoCo mocap poses at every step, so writing ``joint_X_p`` moves them
in that world only, with no rebuild and no host round trip (CUDA-graph safe).
"""

from __future__ import annotations

import warp as wp


@wp.func
def table_centre_x(arm: int, gap: float, table_width: float) -> float:
    """x of arm ``arm``'s table centre; the same formula as ``scenes.scene.SceneConfig.table_centre_x``."""
    return wp.where(arm == 0, -1.0, 1.0) * (0.5 * gap + 0.5 * table_width)


@wp.func
def region_centre_x(arm: int, gap: float, table_width: float) -> float:
    """x of the centre of arm ``arm``'s object and goal regions and TCP workspace
    (``scenes.scene.SceneConfig.region_centre_x``)."""
    return table_centre_x(arm, gap, table_width)


@wp.func
def arm_base_transform(
    arm: int, gap: float, table_width: float, table_top: float, mount: wp.vec2, offset: wp.vec3
) -> wp.transform:
    """Arm ``arm``'s link-0 pose; ``offset`` = (forward, left [m], yaw [rad]) in the arm's own frame.

    Same formula as ``scenes.scene.arm_base_xform``.
    """
    sign = wp.where(arm == 0, -1.0, 1.0)
    yaw = -sign * wp.HALF_PI + offset[2]
    c = wp.cos(yaw)
    s = wp.sin(yaw)
    table_x = table_centre_x(arm, gap, table_width)
    x = table_x - sign * mount[0] + offset[0] * c - offset[1] * s
    y = -sign * mount[1] + offset[0] * s + offset[1] * c
    return wp.transform(wp.vec3(x, y, table_top), wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), yaw))


@wp.kernel
def apply_world_layout(
    world_mask: wp.array[wp.int32],  # (N,) nonzero: apply to this world
    table_gap: wp.array[wp.float32],  # (N,) gap between the tables' inner edges [m]
    base_offset: wp.array2d[wp.vec3],  # (N, 2) per-arm base offset (forward, left, yaw)
    table_joint: wp.array2d[wp.int32],  # (N, 2)
    arm_root_joint: wp.array2d[wp.int32],  # (N, 2)
    table_width: float,
    table_top: float,
    mount: wp.vec2,
    # outputs
    joint_X_p: wp.array[wp.transform],
):
    """One thread per (world, arm): pose that arm's table and base from the world's layout."""
    w, arm = wp.tid()
    if world_mask[w] == 0:
        return
    gap = table_gap[w]
    table_x = table_centre_x(arm, gap, table_width)
    joint_X_p[table_joint[w, arm]] = wp.transform(wp.vec3(table_x, 0.0, 0.5 * table_top), wp.quat_identity())
    joint_X_p[arm_root_joint[w, arm]] = arm_base_transform(arm, gap, table_width, table_top, mount, base_offset[w, arm])


@wp.kernel
def hold_parked_objects(
    object_active: wp.array2d[wp.int32],  # (N, K) 1: block in play, 0: parked
    object_q_start: wp.array2d[wp.int32],  # (N, K)
    object_dof_start: wp.array2d[wp.int32],  # (N, K)
    park_position: wp.array[wp.vec3],  # (K,) parking spot of each slot
    # outputs
    joint_q: wp.array[wp.float32],
    joint_qd: wp.array[wp.float32],
):
    """One thread per (world, slot): put an inactive block back on its parking spot at rest.

    Parked blocks sit far above everything, so they never touch anything while they fall
    for one control step; this puts them back before the next one.
    """
    w, k = wp.tid()
    if object_active[w, k] != 0:
        return
    q = object_q_start[w, k]
    d = object_dof_start[w, k]
    p = park_position[k]
    joint_q[q + 0] = p[0]
    joint_q[q + 1] = p[1]
    joint_q[q + 2] = p[2]
    joint_q[q + 3] = 0.0
    joint_q[q + 4] = 0.0
    joint_q[q + 5] = 0.0
    joint_q[q + 6] = 1.0
    for i in range(6):
        joint_qd[d + i] = 0.0
