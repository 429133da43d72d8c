"""Episode sampling on the device: table gap, base offsets, object count, block poses, goals.

One thread per reset world draws a whole episode from ``wp.rand_init(seed, episode_index * N + w)``,
so world ``w``'s ``k``-th episode depends only on (seed, w, k) and the curriculum values.

Blocks and goals are placed on a per-table slot grid of ``cols x rows`` slots: distinct
random slots, then positions spread uniformly over the region with the occupied rows at
least one row pitch apart in y and the blocks of one row at least one column pitch apart in
x (uniform spacings, see :func:`spaced_offset`). Pitches are rotated block footprints, so
resting blocks never overlap; a single block is uniform over the whole region.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import warp as wp

from kernels.ik import panda_tcp, vec7
from kernels.layout import arm_base_transform

if TYPE_CHECKING:
    from bimanual_newton.config import CurriculumConfig, TaskConfig
    from scenes.scene import SceneConfig

MAX_OBJECTS = 16
"""Largest SceneConfig.max_objects (size of the per-thread slot lists)."""
MAX_SLOTS = 30
"""Slots per table grid (bits of an int32 occupancy mask)."""
OBJECT_MARGIN = 0.005
"""Clearance between the rotated footprints of two initial blocks [m]."""
GOAL_MARGIN = 0.01
"""Clearance between two goal blocks side by side (along y) [m]."""

ivec16 = wp.types.vector(length=MAX_OBJECTS, dtype=wp.int32)
fvec16 = wp.types.vector(length=MAX_OBJECTS, dtype=wp.float32)


@wp.func
def popcount(bits: int) -> int:
    c = int(0)
    for i in range(MAX_SLOTS):
        c += (bits >> i) & 1
    return c


@wp.func
def pick_free_slot(u: float, occupied: int, slots: int) -> int:
    """The free slot (bit clear in ``occupied``) of rank floor(u * free slots), u in [0, 1)."""
    free = slots - popcount(occupied)
    r = wp.min(int(u * float(free)), free - 1)
    chosen = int(-1)
    seen = int(0)
    for s in range(slots):
        if ((occupied >> s) & 1) == 0:
            if seen == r and chosen < 0:
                chosen = s
            seen += 1
    return chosen


@wp.func
def spaced_offset(stream: wp.uint32, count: int, rank: int, extent: float, pitch: float) -> float:
    """Offset from the region centre of the ``rank``-th of ``count`` points spread uniformly
    over ``extent`` with neighbours at least ``pitch`` apart (exponential spacings of a
    stream shared by all ``count`` points)."""
    s = stream
    total = float(0.0)
    prefix = float(0.0)
    for j in range(count + 1):
        e = -wp.log(1.0 - wp.randf(s))
        total += e
        if j <= rank:
            prefix += e
    slack = wp.max(extent - float(count - 1) * pitch, 0.0)
    return -0.5 * extent + float(rank) * pitch + slack * prefix / wp.max(total, 1.0e-12)


@wp.func
def slot_offset(occupied: int, slot: int, cols: int, rows: int, pitch: wp.vec2, extent: wp.vec2, stream_seed: int) -> wp.vec2:
    """(x, y) offset from the table centre of the block in ``slot`` of one table's grid."""
    row = slot // cols
    col = slot - row * cols
    row_mask = (1 << cols) - 1
    rows_used = int(0)
    row_rank = int(0)
    for r in range(rows):
        if ((occupied >> (r * cols)) & row_mask) != 0:
            if r < row:
                row_rank += 1
            rows_used += 1
    bits = (occupied >> (row * cols)) & row_mask
    x = spaced_offset(wp.rand_init(stream_seed, row), popcount(bits), popcount(bits & ((1 << col) - 1)), extent[0], pitch[0])
    y = spaced_offset(wp.rand_init(stream_seed, rows), rows_used, row_rank, extent[1], pitch[1])
    return wp.vec2(x, y)


@wp.func
def symmetric(u: float, half_range: float) -> float:
    """Map u in [0, 1) to [-half_range, half_range).

    Draws stay in the kernel: a wp.func gets the RNG state by value, so draws inside it
    would not advance the caller's state (every call would repeat the same number).
    """
    return half_range * (2.0 * u - 1.0)


@wp.kernel
def sample_episodes_kernel(
    reset_mask: wp.array[wp.int32],  # (N,) nonzero: start a new episode in this world
    seed: int,
    curriculum: wp.array[wp.float32],  # (3,) table gap [m], opposite-goal probability, object count
    gap_jitter: float,
    base_position_noise: float,
    base_yaw_noise: float,
    object_yaw_noise: float,
    air_goal_prob: float,
    start_in_hand_prob: float,
    object_grid: wp.vec2i,  # (cols, rows) per table
    object_pitch: wp.vec2,  # (x, y) [m]
    object_region: wp.vec2,  # (x, y) extent of block centres [m]
    goal_grid: wp.vec2i,
    goal_pitch: wp.vec2,
    goal_region: wp.vec3,  # (x, y) extent and air height range [m]
    table_width: float,
    table_top: float,
    arm_mount: wp.vec2,
    object_extent: wp.vec3,  # block extent in its body frame (long side along x) [m]
    park_position: wp.array[wp.vec3],  # (K,)
    ready_q: wp.array[wp.float32],  # (8,) READY_Q: 7 arm angles, finger coordinate
    dh: wp.array[wp.vec3],  # (7,) modified DH rows
    tcp_in_link7: wp.transform,
    arm_q_start: wp.array2d[wp.int32],  # (N, 2)
    arm_dof_start: wp.array2d[wp.int32],  # (N, 2)
    object_q_start: wp.array2d[wp.int32],  # (N, K)
    object_dof_start: wp.array2d[wp.int32],  # (N, K)
    # outputs
    episode_index: wp.array[wp.int32],  # (N,) episodes started so far; read for the RNG, then incremented
    table_gap: wp.array[wp.float32],  # (N,) [m]
    base_offset: wp.array2d[wp.vec3],  # (N, 2) (forward, left [m], yaw [rad]) in each arm's frame
    num_objects: wp.array[wp.int32],  # (N,)
    object_active: wp.array2d[wp.int32],  # (N, K) 1 for k < num_objects
    goals: wp.array2d[wp.vec3],  # (N, K) world frame; parked slots: their park position
    num_handovers: wp.array[wp.int32],  # (N,) objects whose goal is on the other table
    object_table: wp.array2d[wp.int32],  # (N, K) start table, -1 parked
    goal_table: wp.array2d[wp.int32],  # (N, K) goal table, -1 parked
    joint_q: wp.array[wp.float32],  # model coordinates (state)
    joint_qd: wp.array[wp.float32],  # model dofs (state)
    joint_target_q: wp.array[wp.float32],  # model coordinates (control)
):
    """One thread per world: draw a new episode for a reset world and write its start state."""
    w = wp.tid()
    if reset_mask[w] == 0:
        return
    K = object_active.shape[1]
    state = wp.rand_init(seed, episode_index[w] * reset_mask.shape[0] + w)
    gap = curriculum[0] + gap_jitter * wp.randf(state)
    table_gap[w] = gap
    for arm in range(2):
        forward = symmetric(wp.randf(state), base_position_noise)
        left = symmetric(wp.randf(state), base_position_noise)
        base_offset[w, arm] = wp.vec3(forward, left, symmetric(wp.randf(state), base_yaw_noise))
    c = curriculum[2]
    n = int(wp.floor(c + 1.0e-4))
    if wp.randf(state) < c - float(n):
        n += 1
    n = wp.clamp(n, 1, K)
    in_hand = wp.randf(state) < start_in_hand_prob
    object_slots = object_grid[0] * object_grid[1]
    goal_slots = goal_grid[0] * goal_grid[1]

    # Tables and distinct slots (bit masks per table), then positions from the final masks.
    object_mask = wp.vec2i(0, 0)
    goal_mask = wp.vec2i(0, 0)
    start_slot = ivec16()
    goal_slot = ivec16()
    air_height = fvec16()
    air_used = wp.vec2i(0, 0)
    handovers = int(0)
    for k in range(n):
        t = wp.randi(state, 0, 2)
        if in_hand and k == 0:
            start_slot[k] = -1
        else:
            if popcount(object_mask[t]) >= object_slots:
                t = 1 - t
            s = pick_free_slot(wp.randf(state), object_mask[t], object_slots)
            object_mask[t] = object_mask[t] | (1 << s)
            start_slot[k] = s
        g = wp.where(wp.randf(state) < curriculum[1], 1 - t, t)
        if popcount(goal_mask[g]) >= goal_slots:
            g = 1 - g
        s = pick_free_slot(wp.randf(state), goal_mask[g], goal_slots)
        goal_mask[g] = goal_mask[g] | (1 << s)
        goal_slot[k] = s
        # At most one goal in the air per table: its arm must still hold the block at the end.
        air = wp.randf(state) < air_goal_prob and g == t and air_used[g] == 0
        height = goal_region[2] * wp.randf(state)
        air_height[k] = wp.where(air, height, 0.0)
        air_used[g] = air_used[g] + wp.where(air, 1, 0)
        handovers += wp.where(g != t, 1, 0)
        object_table[w, k] = t
        goal_table[w, k] = g
    num_objects[w] = n
    num_handovers[w] = handovers

    object_streams = wp.vec2i(wp.randi(state), wp.randi(state))
    goal_streams = wp.vec2i(wp.randi(state), wp.randi(state))
    rest_z = table_top + 0.5 * object_extent[2]
    for k in range(K):
        q = object_q_start[w, k]
        d = object_dof_start[w, k]
        for i in range(6):
            joint_qd[d + i] = 0.0
        if k >= n:
            p = park_position[k]
            object_active[w, k] = 0
            object_table[w, k] = -1
            goal_table[w, k] = -1
            goals[w, k] = p
            rot = wp.quat_identity()
        else:
            object_active[w, k] = 1
            t = object_table[w, k]
            base = arm_base_transform(t, gap, table_width, table_top, arm_mount, base_offset[w, t])
            sign = wp.where(t == 0, -1.0, 1.0)
            table_x = sign * (0.5 * gap + 0.5 * table_width)
            if start_slot[k] < 0:
                q7 = vec7()
                for i in range(7):
                    q7[i] = ready_q[i]
                tcp = panda_tcp(base, q7, dh, tcp_in_link7)
                p = wp.transform_get_translation(tcp)
                # Body x along the TCP x (across the gap), body z up: a half turn about the TCP x.
                rot = wp.transform_get_rotation(tcp) * wp.quat(1.0, 0.0, 0.0, 0.0)
            else:
                xy = slot_offset(object_mask[t], start_slot[k], object_grid[0], object_grid[1], object_pitch,
                                 object_region, object_streams[t])
                p = wp.vec3(table_x + xy[0], xy[1], rest_z)
                rot = wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), symmetric(wp.randf(state), object_yaw_noise))
            g = goal_table[w, k]
            goal_x = wp.where(g == 0, -1.0, 1.0) * (0.5 * gap + 0.5 * table_width)
            gxy = slot_offset(goal_mask[g], goal_slot[k], goal_grid[0], goal_grid[1], goal_pitch,
                              wp.vec2(goal_region[0], goal_region[1]), goal_streams[g])
            goals[w, k] = wp.vec3(goal_x + gxy[0], gxy[1], rest_z + air_height[k])
        for i in range(3):
            joint_q[q + i] = p[i]
        for i in range(4):
            joint_q[q + 3 + i] = rot[i]

    for arm in range(2):
        q = arm_q_start[w, arm]
        d = arm_dof_start[w, arm]
        for i in range(7):
            joint_q[q + i] = ready_q[i]
            joint_target_q[q + i] = ready_q[i]
        held = in_hand and object_table[w, 0] == arm
        finger = wp.where(held, 0.5 * object_extent[1], ready_q[7])
        target = wp.where(held, 0.0, ready_q[7])
        for i in range(2):
            joint_q[q + 7 + i] = finger
            joint_target_q[q + 7 + i] = target
        for i in range(9):
            joint_qd[d + i] = 0.0
    episode_index[w] = episode_index[w] + 1


@wp.kernel
def clear_solver_warmstart_kernel(
    reset_mask: wp.array[wp.int32],  # (N,)
    # outputs
    qacc_warmstart: wp.array2d[wp.float32],  # (N, nv) MuJoCo Warp's warm-start accelerations
):
    """One thread per (world, dof): forget the previous episode's warm start in reset worlds."""
    w, i = wp.tid()
    if reset_mask[w] != 0:
        qacc_warmstart[w, i] = 0.0


# --- host side ----------------------------------------------------------------------------
def block_extent(scene: SceneConfig) -> tuple[float, float, float]:
    """Block extent in its body frame: (long side along x, side closed on by the fingers, height).

    ``scenes.scene._build_world`` builds the box with hx = size[2] / 2, hy = size[0] / 2, hz = size[1] / 2.
    """
    s = scene.object_size
    return (s[2], s[0], s[1])


def _grid(region: tuple[float, float], pitch: tuple[float, float]) -> tuple[int, int]:
    # Centres span the region, so n points fit when (n - 1) * pitch <= extent.
    cols = min(int(math.floor(region[0] / pitch[0] + 1e-6)) + 1, MAX_SLOTS)
    rows = max(1, min(int(math.floor(region[1] / pitch[1] + 1e-6)) + 1, MAX_SLOTS // cols))
    return cols, rows


def object_slot_grid(scene: SceneConfig, task: TaskConfig) -> tuple[tuple[int, int], tuple[float, float]]:
    """((cols, rows), (pitch_x, pitch_y)) of the initial-block grid on each table.

    The pitch is the axis-aligned footprint of a block at any yaw in +-object_yaw_noise, plus
    ``OBJECT_MARGIN``.
    """
    length, width, _ = block_extent(scene)
    yaw = np.linspace(-task.object_yaw_noise, task.object_yaw_noise, 721)
    fx = np.max(length * np.abs(np.cos(yaw)) + width * np.abs(np.sin(yaw)))
    fy = np.max(length * np.abs(np.sin(yaw)) + width * np.abs(np.cos(yaw)))
    pitch = (float(fx) + OBJECT_MARGIN, float(fy) + OBJECT_MARGIN)
    grid = _grid(task.object_region, pitch)
    if 2 * grid[0] * grid[1] < scene.max_objects:
        raise ValueError(f"TaskConfig.object_region {task.object_region} holds {2 * grid[0] * grid[1]} blocks on two "
                         f"tables at yaw noise {task.object_yaw_noise}; SceneConfig.max_objects is {scene.max_objects}")
    return grid, pitch


def goal_slot_grid(scene: SceneConfig, task: TaskConfig) -> tuple[tuple[int, int], tuple[float, float]]:
    """((cols, rows), (pitch_x, pitch_y)) of the goal grid: blocks resting at two goals, long
    side across the gap, never overlap (end to end in x, ``GOAL_MARGIN`` apart side by side)."""
    length, width, _ = block_extent(scene)
    pitch = (length, width + GOAL_MARGIN)
    grid = _grid(task.goal_region[:2], pitch)
    if 2 * grid[0] * grid[1] < scene.max_objects:
        raise ValueError(f"TaskConfig.goal_region {task.goal_region} holds {2 * grid[0] * grid[1]} goals on two "
                         f"tables; SceneConfig.max_objects is {scene.max_objects}")
    return grid, pitch


def sample_episodes(
    *, reset_mask: wp.array, seed: int, episode_index: wp.array, curriculum: wp.array,
    task: TaskConfig, curriculum_config: CurriculumConfig, scene: SceneConfig, sim, ik, ready_q: wp.array,
    goals: wp.array, num_objects: wp.array, num_handovers: wp.array, object_table: wp.array, goal_table: wp.array,
):
    """Draw new episodes for the worlds in ``reset_mask`` and write their start state.

    Writes ``sim.table_gap``, ``sim.base_offset``, ``sim.object_active``, ``sim.state_0.joint_q``/``joint_qd``
    (arms at READY_Q, blocks, all at rest) and ``sim.control.joint_target_q`` (arms and fingers),
    plus the episode arrays passed here. ``sim`` needs ``scene.indices``, ``park_position``,
    ``state_0``, ``control``; ``ik`` needs ``dh`` and ``tcp_in_link7``. Does not pose tables
    and bases (``sim.apply_layout``) nor recompute ``body_q``.
    """
    if scene.max_objects > MAX_OBJECTS:
        raise ValueError(f"SceneConfig.max_objects must be <= {MAX_OBJECTS}, got {scene.max_objects}")
    idx = sim.scene.indices
    (ocols, orows), opitch = object_slot_grid(scene, task)
    (gcols, grows), gpitch = goal_slot_grid(scene, task)
    wp.launch(sample_episodes_kernel, dim=idx.num_worlds, device=reset_mask.device, inputs=[
        reset_mask, int(seed), curriculum, curriculum_config.gap_jitter, task.base_position_noise,
        task.base_yaw_noise, task.object_yaw_noise, task.air_goal_prob, task.start_in_hand_prob,
        wp.vec2i(ocols, orows), wp.vec2(*opitch), wp.vec2(*task.object_region),
        wp.vec2i(gcols, grows), wp.vec2(*gpitch), wp.vec3(*task.goal_region),
        scene.table_size[0], scene.table_top, wp.vec2(*scene.arm_mount), wp.vec3(*block_extent(scene)),
        sim.park_position, ready_q, ik.dh, ik.tcp_in_link7,
        idx.arm_q_start, idx.arm_dof_start, idx.object_q_start, idx.object_dof_start,
    ], outputs=[
        episode_index, sim.table_gap, sim.base_offset, num_objects, sim.object_active, goals, num_handovers,
        object_table, goal_table, sim.state_0.joint_q, sim.state_0.joint_qd, sim.control.joint_target_q,
    ])


def clear_solver_warmstart(*, reset_mask: wp.array, solver=None, qacc_warmstart: wp.array | None = None):
    """Zero ``solver.mjw_data.qacc_warmstart`` (float32, (N, nv), nv = dofs per world) of reset worlds."""
    qacc = qacc_warmstart if qacc_warmstart is not None else solver.mjw_data.qacc_warmstart
    wp.launch(clear_solver_warmstart_kernel, dim=qacc.shape, device=qacc.device, inputs=[reset_mask], outputs=[qacc])
