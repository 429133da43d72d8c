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

import warp as wp

from kernels.curriculum import COUNT_EPS, CURRICULUM_GAP, CURRICULUM_OBJECTS, CURRICULUM_OPPOSITE
from kernels.ik import panda_tcp, vec7
from kernels.layout import arm_base_transform, region_centre_x
from scenes.layout import ARM_COORDS, ARM_JOINTS, FINGER_JOINTS, FINGER_Q, NUM_ARMS

MAX_OBJECTS = 16
"""Largest SceneConfig.max_objects (size of the per-thread slot lists)."""
MAX_SLOTS = 30
"""Slots per table grid (bits of an int32 occupancy mask)."""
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


@wp.struct
class EpisodeSampling:
    """What an episode is drawn from; built once from the configs (``bimanual_newton.episodes``)."""

    gap_jitter: float  # each world's gap = curriculum gap + U(0, gap_jitter) [m]
    base_position_noise: float  # base offset (forward, left) uniform in +-this [m]
    base_yaw_noise: float  # [rad]
    object_yaw_noise: float  # [rad]
    air_goal_prob: float
    start_in_hand_prob: float
    object_grid: wp.vec2i  # (cols, rows) per table
    object_pitch: wp.vec2  # (x, y) [m]
    object_region: wp.vec2  # (x, y) extent of block centres [m]
    goal_grid: wp.vec2i
    goal_pitch: wp.vec2
    goal_region: wp.vec3  # (x, y) extent and air height range [m]
    table_width: float
    table_top: float
    rest_height: float  # resting block centre above the table top [m]
    arm_mount: wp.vec2
    object_extent: wp.vec3  # block extent in its body frame (long side along x) [m]
    park_position: wp.array[wp.vec3]  # (K,)
    ready_q: wp.array[wp.float32]  # (ARM_COORDS - 1,) READY_Q: 7 arm angles, finger coordinate
    dh: wp.array[wp.vec3]  # (7,) modified DH rows
    tcp_in_link7: wp.transform


@wp.kernel
def sample_episodes_kernel(
    reset_mask: wp.array[wp.int32],  # (N,) nonzero: start a new episode in this world
    seed: int,
    curriculum: wp.array[wp.float32],  # (3,) CURRICULUM_* slots: table gap [m], opposite-goal probability, object count
    p: EpisodeSampling,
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
    gap = curriculum[CURRICULUM_GAP] + p.gap_jitter * wp.randf(state)
    table_gap[w] = gap
    for arm in range(NUM_ARMS):
        forward = symmetric(wp.randf(state), p.base_position_noise)
        left = symmetric(wp.randf(state), p.base_position_noise)
        base_offset[w, arm] = wp.vec3(forward, left, symmetric(wp.randf(state), p.base_yaw_noise))
    c = curriculum[CURRICULUM_OBJECTS]
    n = int(wp.floor(c + COUNT_EPS))
    if wp.randf(state) < c - float(n):
        n += 1
    n = wp.clamp(n, 1, K)
    in_hand = wp.randf(state) < p.start_in_hand_prob
    object_slots = p.object_grid[0] * p.object_grid[1]
    goal_slots = p.goal_grid[0] * p.goal_grid[1]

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
        g = wp.where(wp.randf(state) < curriculum[CURRICULUM_OPPOSITE], 1 - t, t)
        if popcount(goal_mask[g]) >= goal_slots:
            g = 1 - g
        s = pick_free_slot(wp.randf(state), goal_mask[g], goal_slots)
        goal_mask[g] = goal_mask[g] | (1 << s)
        goal_slot[k] = s
        # At most one goal in the air per table: its arm must still hold the block at the end.
        air = wp.randf(state) < p.air_goal_prob and g == t and air_used[g] == 0
        height = p.goal_region[2] * wp.randf(state)
        air_height[k] = wp.where(air, height, 0.0)
        air_used[g] = air_used[g] + wp.where(air, 1, 0)
        handovers += wp.where(g != t, 1, 0)
        object_table[w, k] = t
        goal_table[w, k] = g
    num_objects[w] = n
    num_handovers[w] = handovers

    object_streams = wp.vec2i(wp.randi(state), wp.randi(state))
    goal_streams = wp.vec2i(wp.randi(state), wp.randi(state))
    rest_z = p.table_top + p.rest_height
    for k in range(K):
        q = object_q_start[w, k]
        d = object_dof_start[w, k]
        for i in range(6):
            joint_qd[d + i] = 0.0
        if k >= n:
            pos = p.park_position[k]
            object_active[w, k] = 0
            object_table[w, k] = -1
            goal_table[w, k] = -1
            goals[w, k] = pos
            rot = wp.quat_identity()
        else:
            object_active[w, k] = 1
            t = object_table[w, k]
            base = arm_base_transform(t, gap, p.table_width, p.table_top, p.arm_mount, base_offset[w, t])
            region_x = region_centre_x(t, gap, p.table_width)
            if start_slot[k] < 0:
                q7 = vec7()
                for i in range(7):
                    q7[i] = p.ready_q[i]
                tcp = panda_tcp(base, q7, p.dh, p.tcp_in_link7)
                pos = wp.transform_get_translation(tcp)
                # Body x along the TCP x (across the gap), body z up: a half turn about the TCP x.
                rot = wp.transform_get_rotation(tcp) * wp.quat(1.0, 0.0, 0.0, 0.0)
            else:
                xy = slot_offset(object_mask[t], start_slot[k], p.object_grid[0], p.object_grid[1], p.object_pitch,
                                 p.object_region, object_streams[t])
                pos = wp.vec3(region_x + xy[0], xy[1], rest_z)
                rot = wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), symmetric(wp.randf(state), p.object_yaw_noise))
            g = goal_table[w, k]
            goal_x = region_centre_x(g, gap, p.table_width)
            gxy = slot_offset(goal_mask[g], goal_slot[k], p.goal_grid[0], p.goal_grid[1], p.goal_pitch,
                              wp.vec2(p.goal_region[0], p.goal_region[1]), goal_streams[g])
            goals[w, k] = wp.vec3(goal_x + gxy[0], gxy[1], rest_z + air_height[k])
        for i in range(3):
            joint_q[q + i] = pos[i]
        for i in range(4):
            joint_q[q + 3 + i] = rot[i]

    for arm in range(NUM_ARMS):
        q = arm_q_start[w, arm]
        d = arm_dof_start[w, arm]
        for i in range(ARM_JOINTS):
            joint_q[q + i] = p.ready_q[i]
            joint_target_q[q + i] = p.ready_q[i]
        held = in_hand and object_table[w, 0] == arm
        finger = wp.where(held, 0.5 * p.object_extent[1], p.ready_q[FINGER_Q])
        target = wp.where(held, 0.0, p.ready_q[FINGER_Q])
        for i in range(FINGER_JOINTS):
            joint_q[q + FINGER_Q + i] = finger
            joint_target_q[q + FINGER_Q + i] = target
        for i in range(ARM_COORDS):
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
def sample_episodes(
    *, reset_mask: wp.array, seed: int, curriculum: wp.array, sampling: EpisodeSampling, arm_q_start: wp.array,
    arm_dof_start: wp.array, object_q_start: wp.array, object_dof_start: wp.array,
    episode_index: wp.array, table_gap: wp.array, base_offset: wp.array, num_objects: wp.array,
    object_active: wp.array, goals: wp.array, num_handovers: wp.array, object_table: wp.array, goal_table: wp.array,
    joint_q: wp.array, joint_qd: wp.array, joint_target_q: wp.array,
):
    """Draw new episodes for the worlds in ``reset_mask`` and write their start state.

    Writes the layout (``table_gap``, ``base_offset``, ``object_active``), the episode arrays and the
    start state (arms at READY_Q, blocks, all at rest; arm and finger targets). Does not pose
    tables and bases nor recompute ``body_q``.
    """
    wp.launch(sample_episodes_kernel, dim=reset_mask.shape[0], device=reset_mask.device, inputs=[
        reset_mask, int(seed), curriculum, sampling, arm_q_start, arm_dof_start, object_q_start, object_dof_start,
    ], outputs=[
        episode_index, table_gap, base_offset, num_objects, object_active, goals, num_handovers,
        object_table, goal_table, joint_q, joint_qd, joint_target_q,
    ])


def clear_solver_warmstart(*, reset_mask: wp.array, qacc_warmstart: wp.array):
    """Zero the warm start (float32, (N, nv), nv = dofs per world; MuJoCo Warp's ``qacc_warmstart``) of reset worlds."""
    wp.launch(clear_solver_warmstart_kernel, dim=qacc_warmstart.shape, device=qacc_warmstart.device,
              inputs=[reset_mask], outputs=[qacc_warmstart])
