"""Episode sampling on the device: table gap, base offsets, object count, block poses, goals.

One thread per reset world draws a whole episode from ``wp.rand_init(seed, episode_index * N + w)``,
so world ``w``'s ``k``-th episode depends only on (seed, w, k) and the curriculum values.

Blocks and goals are uniform over their region on each table, redrawn until they are spaced
from the others of their table: |dx| > sx or |dy| > sy for every other one (the reference
code's rule, ``TaskConfig.goal_spacing``/``object_spacing``), with a bounded number of tries,
table restarts and a recorded fallback (``EpisodeSampling.placement_fallbacks``).
"""

from __future__ import annotations

import warp as wp

from kernels.curriculum import COUNT_EPS, CURRICULUM_GAP, CURRICULUM_OBJECTS, CURRICULUM_OPPOSITE
from kernels.ik import panda_tcp, vec7
from kernels.layout import TableLayout, arm_base_transform, arm_sign, region_centre_x, region_cut
from scenes.layout import ARM_COORDS, ARM_JOINTS, FINGER_JOINTS, FINGER_Q, NUM_ARMS

MAX_OBJECTS = 16
"""Largest SceneConfig.max_objects (size of the per-thread lists)."""
ivec16 = wp.types.vector(length=MAX_OBJECTS, dtype=wp.int32)
fvec16 = wp.types.vector(length=MAX_OBJECTS, dtype=wp.float32)

AIR_PER_EPISODE = wp.constant(0)
"""``EpisodeSampling.air_goal_rule``: reference, air goals decided once per episode."""
AIR_PER_OBJECT = wp.constant(1)
"""``EpisodeSampling.air_goal_rule``: every local goal draws "air"; the first per table takes it."""
FALLBACK_GOAL = wp.constant(0)
FALLBACK_OBJECT = wp.constant(1)
"""Slots of ``EpisodeSampling.placement_fallbacks``."""


@wp.func
def symmetric(u: float, half_range: float) -> float:
    """Map u in [0, 1) to [-half_range, half_range).

    Draws stay in the kernel or in a func that owns its stream: a wp.func gets the RNG state by
    value, so draws inside it would not advance the caller's state.
    """
    return half_range * (2.0 * u - 1.0)


@wp.func
def separation(c: wp.vec2, xs: fvec16, ys: fvec16, tables: ivec16, count: int, table: int, spacing: wp.vec2) -> float:
    """min over the first ``count`` points on ``table`` of max(|dx| / sx, |dy| / sy); > 1: spaced (1e6 if none)."""
    s = float(1.0e6)
    for j in range(count):
        if tables[j] == table:
            s = wp.min(s, wp.max(wp.abs(c[0] - xs[j]) / spacing[0], wp.abs(c[1] - ys[j]) / spacing[1]))
    return s


@wp.func
def draw_spaced(stream: wp.uint32, xs: fvec16, ys: fvec16, tables: ivec16, count: int, table: int, extent: wp.vec2,
                spacing: wp.vec2, tries: int) -> wp.vec3:
    """(x, y, separation) of the first of ``tries`` candidates uniform over ``extent`` (offsets from the
    region centre) that is spaced from the points on ``table``, else the best candidate seen."""
    state = stream
    best = wp.vec3(0.0, 0.0, -1.0)
    for i in range(tries):
        x = symmetric(wp.randf(state), 0.5 * extent[0])
        y = symmetric(wp.randf(state), 0.5 * extent[1])
        sep = separation(wp.vec2(x, y), xs, ys, tables, count, table, spacing)
        if sep > best[2]:
            best = wp.vec3(x, y, sep)
        if sep > 1.0:
            break
    return best


@wp.func
def replace_table(stream: wp.uint32, xs: fvec16, ys: fvec16, tables: ivec16, k: int, table: int, extent: wp.vec2,
                  spacing: wp.vec2, tries: int):
    """Redraw, in order, the points 0..k-1 on ``table`` and point k there, each spaced from the ones
    redrawn before it. Returns (xs, ys, tables, 1) when all were spaced (point k on ``table``), else
    the inputs unchanged and 0."""
    new_tables = tables
    for j in range(k):
        if tables[j] == table:
            new_tables[j] = -1
    new_tables[k] = -1
    new_xs = xs
    new_ys = ys
    ok = int(1)
    for j in range(k + 1):
        if ok == 1 and (j == k or tables[j] == table):
            c = draw_spaced(wp.uint32(wp.rand_init(int(stream), j)), new_xs, new_ys, new_tables, k + 1, table,
                            extent, spacing, tries)
            if c[2] > 1.0:
                new_xs[j] = c[0]
                new_ys[j] = c[1]
                new_tables[j] = table
            else:
                ok = 0
    if ok == 1:
        return new_xs, new_ys, new_tables, 1
    return xs, ys, tables, 0


@wp.struct
class EpisodeSampling:
    """What an episode is drawn from; built once from the configs (``bimanual_newton.episodes``)."""

    gap_jitter: float  # each world's gap = curriculum gap + U(0, gap_jitter) [m]
    base_position_noise: float  # base offset (forward, left) uniform in +-this [m]
    base_yaw_noise: float  # [rad]
    object_yaw_flip: int  # 1: block yaw 0 or pi; 0: uniform in +-object_yaw_noise
    object_yaw_noise: float  # [rad]
    air_goal_rule: int  # AIR_PER_EPISODE or AIR_PER_OBJECT
    air_goal_prob: float
    air_goal_max_objects: int  # AIR_PER_EPISODE: no air goal with more blocks than this
    start_in_hand_prob: float
    object_region: wp.vec2  # (x, y) extent of block centres [m]
    edge_margin: float  # regions are cut to stay this far inside the table's inner edge [m]
    object_spacing: wp.vec2  # (sx, sy): blocks of one table |dx| > sx or |dy| > sy apart [m]
    goal_region: wp.vec3  # (x, y) extent and air height range [m]
    goal_spacing: wp.vec2  # (sx, sy) for the goals of one table [m]
    placement_tries: int  # candidates per point before a table restarts
    placement_restarts: int  # redraws of a table's points before the other table is tried
    placement_fallbacks: wp.array[wp.int32]  # (2,) FALLBACK_* counts of points kept unspaced (atomic, cumulative)
    layout: TableLayout
    rest_height: float  # resting block centre above the table top [m]
    object_extent: wp.vec3  # block extent in its body frame (long side along x) [m]
    park_position: wp.array[wp.vec3]  # (K,)
    finger_open: float  # finger coordinate of an empty hand at the start (READY_Q's) [m]
    start_poses: wp.array2d[wp.float32]  # (S, 7) arm angles an episode starts from, one row drawn per arm
    dh: wp.array[wp.vec3]  # (7,) modified DH rows
    tcp_in_link7: wp.transform


@wp.func
def place_spaced(stream: int, xs: fvec16, ys: fvec16, tables: ivec16, k: int, table: int, extent: wp.vec2,
                 spacing: wp.vec2, tries: int, restarts: int):
    """Place point k by the spacing rule: up to ``tries`` candidates on ``table``; then up to
    ``restarts`` redraws of all of that table's points (:func:`replace_table`); then ``tries`` on the
    other table; else the best first candidate, unspaced.

    Returns (xs, ys, tables, table used, 1 if spaced else 0); points of a restarted table move too.
    """
    c = draw_spaced(wp.rand_init(stream, k), xs, ys, tables, k, table, extent, spacing, tries)
    if c[2] > 1.0:
        xs[k] = c[0]
        ys[k] = c[1]
        tables[k] = table
        return xs, ys, tables, table, 1
    for r in range(restarts):
        nx, ny, nt, ok = replace_table(wp.rand_init(stream, (r + 2) * MAX_OBJECTS + k), xs, ys, tables, k, table,
                                       extent, spacing, tries)
        if ok == 1:
            return nx, ny, nt, table, 1
    other = 1 - table
    c2 = draw_spaced(wp.rand_init(stream, MAX_OBJECTS + k), xs, ys, tables, k, other, extent, spacing, tries)
    if c2[2] > 1.0:
        xs[k] = c2[0]
        ys[k] = c2[1]
        tables[k] = other
        return xs, ys, tables, other, 1
    xs[k] = c[0]
    ys[k] = c[1]
    tables[k] = table
    return xs, ys, tables, table, 0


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
    """One thread per world: draw a new episode for a reset world and write its start state.

    Start table of each block: a fair coin; goal table: the other one with the opposite-goal
    probability. Blocks, then goals, are placed one by one by the spacing rule
    (:func:`place_spaced`; a table that cannot take one more moves it to the other table). Then the
    air goals (``air_goal_rule``) and yaws.
    """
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
    object_stream = wp.randi(state)
    goal_stream = wp.randi(state)
    start_pose = wp.vec2i(0, 0)
    if p.start_poses.shape[0] > 1:  # a single row (the ready pose) draws nothing
        for arm in range(NUM_ARMS):
            start_pose[arm] = wp.randi(state, 0, p.start_poses.shape[0])

    # Tables, then spaced positions (offsets from the regions' centres, cut at the tables' inner edges).
    object_cut = region_cut(gap, p.object_region[0], p.edge_margin, p.layout)
    goal_cut = region_cut(gap, p.goal_region[0], p.edge_margin, p.layout)
    object_xy = wp.vec2(object_cut[1], p.object_region[1])
    goal_xy = wp.vec2(goal_cut[1], p.goal_region[1])
    ox = fvec16()
    oy = fvec16()
    ot = ivec16()
    gx = fvec16()
    gy = fvec16()
    gt = ivec16()
    opposite = ivec16()
    for k in range(MAX_OBJECTS):
        ot[k] = -1
        gt[k] = -1
    for k in range(n):
        t = wp.randi(state, 0, 2)
        opposite[k] = wp.where(wp.randf(state) < curriculum[CURRICULUM_OPPOSITE], 1, 0)
        if in_hand and k == 0:
            ot[k] = -2  # in the hand of arm t: outside every table's spacing check
            object_table[w, k] = t
        else:
            ox, oy, ot, t_used, spaced = place_spaced(object_stream, ox, oy, ot, k, t, object_xy,
                                                      p.object_spacing, p.placement_tries, p.placement_restarts)
            object_table[w, k] = t_used
            if spaced == 0:
                wp.atomic_add(p.placement_fallbacks, FALLBACK_OBJECT, 1)
    handovers = int(0)
    for k in range(n):
        t = object_table[w, k]
        g = wp.where(opposite[k] == 1, 1 - t, t)
        gx, gy, gt, g_used, spaced = place_spaced(goal_stream, gx, gy, gt, k, g, goal_xy, p.goal_spacing,
                                                  p.placement_tries, p.placement_restarts)
        g = g_used
        if spaced == 0:
            wp.atomic_add(p.placement_fallbacks, FALLBACK_GOAL, 1)
        goal_table[w, k] = g
        handovers += wp.where(g != t, 1, 0)
    num_objects[w] = n
    num_handovers[w] = handovers

    # Air goals: at most one per table (its arm must still hold the block at the end).
    air_height = fvec16()
    air_used = wp.vec2i(0, 0)
    air_episode = wp.randf(state) < p.air_goal_prob
    eligible = handovers == 0 and n <= p.air_goal_max_objects
    for k in range(n):
        g = goal_table[w, k]
        draw = wp.randf(state) < p.air_goal_prob
        height = p.goal_region[2] * wp.randf(state)
        if p.air_goal_rule == AIR_PER_EPISODE:
            air = air_episode and eligible and air_used[g] == 0
        else:
            air = draw and g == object_table[w, k] and air_used[g] == 0
        air_height[k] = wp.where(air, height, 0.0)
        air_used[g] = air_used[g] + wp.where(air, 1, 0)

    rest_z = p.layout.table_top + p.rest_height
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
            yaw_draw = wp.randf(state)
            if in_hand and k == 0:
                base = arm_base_transform(t, gap, p.layout, base_offset[w, t])
                q7 = vec7()
                for i in range(7):
                    q7[i] = p.start_poses[start_pose[t], i]
                tcp = panda_tcp(base, q7, p.dh, p.tcp_in_link7)
                pos = wp.transform_get_translation(tcp)
                # Body x along the TCP x (across the gap), body z up: a half turn about the TCP x.
                rot = wp.transform_get_rotation(tcp) * wp.quat(1.0, 0.0, 0.0, 0.0)
            else:
                pos = wp.vec3(region_centre_x(t, gap, p.layout) + arm_sign(t) * object_cut[0] + ox[k], oy[k], rest_z)
                yaw = wp.where(yaw_draw < 0.5, 0.0, wp.PI)
                if p.object_yaw_flip == 0:
                    yaw = symmetric(yaw_draw, p.object_yaw_noise)
                rot = wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), yaw)
            g = goal_table[w, k]
            goals[w, k] = wp.vec3(region_centre_x(g, gap, p.layout) + arm_sign(g) * goal_cut[0] + gx[k], gy[k], rest_z + air_height[k])
        for i in range(3):
            joint_q[q + i] = pos[i]
        for i in range(4):
            joint_q[q + 3 + i] = rot[i]

    for arm in range(NUM_ARMS):
        q = arm_q_start[w, arm]
        d = arm_dof_start[w, arm]
        for i in range(ARM_JOINTS):
            joint_q[q + i] = p.start_poses[start_pose[arm], i]
            joint_target_q[q + i] = p.start_poses[start_pose[arm], i]
        held = in_hand and object_table[w, 0] == arm
        finger = wp.where(held, 0.5 * p.object_extent[1], p.finger_open)
        target = wp.where(held, 0.0, p.finger_open)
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
    start state (arms at a drawn start pose, blocks, all at rest; arm and finger targets). Does not pose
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
