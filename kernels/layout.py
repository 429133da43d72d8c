"""Per-world scene layout on the device: table gap and robot base poses.

Tables and arm bases are fixed-root bodies; SolverMuJoCo reads their root joints'
``joint_X_p`` into MuJoCo mocap poses at every step, so writing ``joint_X_p`` moves them
in that world only, with no rebuild and no host round trip (CUDA-graph safe).
"""

from __future__ import annotations

import warp as wp

from .structs import struct_from


@wp.struct
class TableLayout:
    """The scene geometry the layout formulas read; built once from ``scenes.config.SceneConfig``
    (:func:`table_layout`)."""

    table_width: float  # x extent of a table [m]
    table_top: float  # table height [m]
    region_x: float  # |x| of the fixed bases, regions and workspace [m]
    arm_mount: wp.vec2  # arm 0's base relative to its region centre (x, y) [m]


def table_layout(scene) -> TableLayout:
    """The layout formulas' view of ``scene`` (a ``scenes.config.SceneConfig``)."""
    return struct_from(TableLayout, scene, table_width=scene.table_size[0], arm_mount=wp.vec2(*scene.arm_mount))


@wp.struct
class WorldIndices:
    """Every world's joint, coordinate and dof indices (``scenes.scene.SceneIndices`` as one kernel
    argument); built once with :func:`world_indices`."""

    table_joint: wp.array2d[wp.int32]  # (N, 2) fixed root joint of each arm's table
    arm_root_joint: wp.array2d[wp.int32]  # (N, 2) fixed root joint mounting each arm's link 0
    arm_q_start: wp.array2d[wp.int32]  # (N, 2) coordinate of joint 1 of each arm (7 arm, 2 finger follow)
    arm_dof_start: wp.array2d[wp.int32]  # (N, 2) dof of joint 1 of each arm
    object_q_start: wp.array2d[wp.int32]  # (N, K) first coordinate (x y z qx qy qz qw) of each block's free joint
    object_dof_start: wp.array2d[wp.int32]  # (N, K) first dof of each block's free joint


@wp.func
def arm_sign(arm: int) -> float:
    """-1 for arm 0 (its table at -x), +1 for arm 1."""
    return wp.where(arm == 0, -1.0, 1.0)


@wp.func
def table_centre_x(arm: int, gap: float, layout: TableLayout) -> float:
    """x of arm ``arm``'s table centre; the same formula as ``scenes.config.SceneConfig.table_centre_x``."""
    return arm_sign(arm) * (0.5 * gap + 0.5 * layout.table_width)


@wp.func
def region_centre_x(arm: int, gap: float, layout: TableLayout) -> float:
    """x of the centre of arm ``arm``'s object and goal regions, TCP workspace and base
    (``scenes.config.SceneConfig.region_centre_x``)."""
    return arm_sign(arm) * layout.region_x


@wp.func
def region_cut(gap: float, extent_x: float, edge_margin: float, layout: TableLayout) -> wp.vec2:
    """(outward shift of the centre, x extent) of a region ``extent_x`` wide at ``region_centre_x``,
    cut to stay ``edge_margin`` inside the table's inner edge (``scenes.config.SceneConfig.region_cut``)."""
    cut = wp.max(0.5 * gap + edge_margin - (region_centre_x(1, gap, layout) - 0.5 * extent_x), 0.0)
    return wp.vec2(0.5 * cut, extent_x - cut)


@wp.func
def cut_region_centre_x(arm: int, gap: float, shift: float, layout: TableLayout) -> float:
    """x of the centre of a cut region: ``region_centre_x`` moved outwards by ``shift`` (``region_cut``'s
    first number; ``scenes.config.SceneConfig.cut_region_centre_x``)."""
    return region_centre_x(arm, gap, layout) + arm_sign(arm) * shift


@wp.func
def arm_base_transform(arm: int, gap: float, layout: TableLayout, offset: wp.vec3) -> wp.transform:
    """Arm ``arm``'s link-0 pose; ``offset`` = (forward, left [m], yaw [rad]) in the arm's own frame.

    Same formula as ``scenes.scene.arm_base_xform``.
    """
    sign = arm_sign(arm)
    yaw = -sign * wp.HALF_PI + offset[2]
    c = wp.cos(yaw)
    s = wp.sin(yaw)
    mount = layout.arm_mount
    x = region_centre_x(arm, gap, layout) - sign * mount[0] + offset[0] * c - offset[1] * s
    y = -sign * mount[1] + offset[0] * s + offset[1] * c
    return wp.transform(wp.vec3(x, y, layout.table_top), wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), yaw))


@wp.kernel
def apply_world_layout_kernel(
    world_mask: wp.array[wp.int32],  # (N,) nonzero: apply to this world
    table_gap: wp.array[wp.float32],  # (N,) gap between the tables' inner edges [m]
    base_offset: wp.array2d[wp.vec3],  # (N, 2) per-arm base offset (forward, left, yaw)
    table_joint: wp.array2d[wp.int32],  # (N, 2)
    arm_root_joint: wp.array2d[wp.int32],  # (N, 2)
    layout: TableLayout,
    # outputs
    joint_X_p: wp.array[wp.transform],
):
    """One thread per (world, arm): pose that arm's table and base from the world's layout."""
    w, arm = wp.tid()
    if world_mask[w] == 0:
        return
    gap = table_gap[w]
    table_x = table_centre_x(arm, gap, layout)
    joint_X_p[table_joint[w, arm]] = wp.transform(wp.vec3(table_x, 0.0, 0.5 * layout.table_top), wp.quat_identity())
    joint_X_p[arm_root_joint[w, arm]] = arm_base_transform(arm, gap, layout, base_offset[w, arm])


@wp.kernel
def hold_parked_objects_kernel(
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


# --- host side ----------------------------------------------------------------------------
def world_indices(*, table_joint=None, arm_root_joint=None, arm_q_start=None, arm_dof_start=None,
                  object_q_start=None, object_dof_start=None) -> WorldIndices:
    """The index arrays as one :class:`WorldIndices` (fields left out stay empty: for kernels that do not read them)."""
    index = WorldIndices()
    for name, value in (("table_joint", table_joint), ("arm_root_joint", arm_root_joint), ("arm_q_start", arm_q_start),
                        ("arm_dof_start", arm_dof_start), ("object_q_start", object_q_start),
                        ("object_dof_start", object_dof_start)):
        if value is not None:
            setattr(index, name, value)
    return index


def apply_world_layout(*, world_mask: wp.array, table_gap: wp.array, base_offset: wp.array, index: WorldIndices,
                       layout: TableLayout, joint_X_p: wp.array):
    """Pose the tables and arm bases (``joint_X_p``) of the worlds in ``world_mask`` from their gap and base offsets."""
    wp.launch(apply_world_layout_kernel, dim=base_offset.shape, device=base_offset.device,
              inputs=[world_mask, table_gap, base_offset, index.table_joint, index.arm_root_joint, layout],
              outputs=[joint_X_p])


def hold_parked_objects(*, object_active: wp.array, index: WorldIndices, park_position: wp.array, joint_q: wp.array,
                        joint_qd: wp.array):
    """Put every inactive block (``object_active`` 0) back on its parking spot, at rest."""
    wp.launch(hold_parked_objects_kernel, dim=object_active.shape, device=object_active.device,
              inputs=[object_active, index.object_q_start, index.object_dof_start, park_position],
              outputs=[joint_q, joint_qd])
