"""Episode sampling on the device: table gap, base offsets, object count, block poses, goals.

One thread per reset world draws a whole episode from ``wp.rand_init(seed, episode_index * N + w)``,
so world ``w``'s ``k``-th episode depends only on (seed, w, k) and the curriculum values.

Tables: the reference code draws every goal's table with a fair coin and positions uniform over
the region, and redraws the whole set until every pair on one table is spaced (|dx| > sx or
|dy| > sy, ``TaskConfig.goal_spacing``/``object_spacing``); the blocks' start tables likewise (each
flipped from its goal table with the opposite-goal probability). A split with a of n on table 0 is
therefore accepted with weight C(n, a) P(a) P(n - a), P(m) the chance that m uniform points of one
region are mutually spaced (estimated once on the host, ``bimanual_newton.episodes.spaced_probabilities``):
the kernel draws the split from these weights, then the subset of blocks uniformly.

Positions: uniform over their region on each table, redrawn until spaced from the others of their
table, with a bounded number of tries, table restarts and a recorded fallback
(``EpisodeSampling.placement_fallbacks``). The spacing rule and the split weights are
``kernels.placement``; this module holds what an episode is drawn from, the draws in the kernel's
order, and the kernel.
"""

from __future__ import annotations

import warp as wp

from dataclasses import dataclass

from kernels.actions import set_target_rotation
from kernels.curriculum import COUNT_EPS, CURRICULUM_GAP, CURRICULUM_OBJECTS, CURRICULUM_OPPOSITE, admit_episodes
from kernels.ik import panda_tcp, vec7
from kernels.layout import (TableLayout, WorldIndices, apply_world_layout, arm_base_transform, cut_region_centre_x,
                            region_cut)
from kernels.placement import (MAX_OBJECTS, aabb_half_extent, boxes_overlap, child_stream, draw_goal_split,
                               draw_start_flips, fvec16, fvec17, ivec16, place_spaced, random_order, spaced_probability,
                               spacing_rule, symmetric)
from kernels.task import BlockGoals, EpisodeCounters, begin_episodes
from scenes.layout import ARM_COORDS, ARM_JOINTS, FINGER_JOINTS, FINGER_Q, NUM_ARMS

FALLBACK_GOAL = wp.constant(0)
FALLBACK_OBJECT = wp.constant(1)
FALLBACK_START = wp.constant(2)
EMPTY_BOX = wp.constant(1.0e9)
"""Corner of a box no box overlaps (lo at +this, hi at -this) [m]."""
"""Slots of ``EpisodeSampling.placement_fallbacks`` (FALLBACK_START: an arm's start pose kept although
its hand or held block does not clear the blocks, the table or the other hand)."""
STREAM_GOAL_ORDER = wp.constant(1)
STREAM_FLIP_ORDER = wp.constant(2)
"""Tags of :func:`kernels.placement.child_stream` for the two random orders of :func:`draw_tables`."""


@wp.struct
class EpisodeSampling:
    """What an episode is drawn from; built once from the configs (``bimanual_newton.episodes``)."""

    seed: int  # world w's k-th episode draws from wp.rand_init(seed, k * N + w)
    gap_jitter: float  # each world's gap = curriculum gap + U(0, gap_jitter), capped at gap_final [m]
    gap_final: float  # the jitter never takes a gap past this (a larger curriculum gap stays as it is) [m]
    base_position_noise: float  # base offset (forward, left) uniform in +-this [m]
    base_yaw_noise: float  # [rad]
    air_goal_prob: float
    air_goal_max_objects: int  # no air goal with more blocks than this
    start_in_hand_prob: float
    object_region: wp.vec2  # (x, y) extent of block centres [m]
    edge_margin: float  # regions are cut to stay this far inside the table's inner edge [m]
    object_spacing: wp.vec2  # (sx, sy): blocks of one table |dx| > sx or |dy| > sy apart [m]
    goal_region: wp.vec3  # (x, y) extent and air height range [m]
    goal_spacing: wp.vec2  # (sx, sy) for the goals of one table [m]
    placement_tries: int  # candidates per point before a table restarts
    placement_restarts: int  # redraws of a table's points before the other table is tried
    placement_fallbacks: wp.array[wp.int32]  # (3,) FALLBACK_* counts of points and poses kept unspaced (atomic, cumulative)
    goal_spaced: wp.array2d[wp.float32]  # (X, K + 1) P(m uniform goals of one table mutually spaced), X x extents
    goal_spaced_extent: wp.vec2  # x extents of goal_spaced's first and last row [m]
    object_spaced: wp.array2d[wp.float32]  # (X', K + 1) the same for the start blocks
    object_spaced_extent: wp.vec2  # [m]
    start_second_in_hand_prob: float  # in-hand episodes with 2+ blocks: block 1 into the other hand
    grasp_offset: float  # a held block's centre is U(+-this) from the TCP along the block [m]
    start_pose_tries: int  # start-pose rows drawn per arm until its hand clears the blocks
    start_clearance: float  # gap kept between a start hand (or held block) and blocks, table, other hand [m]
    pad_extent: wp.vec3  # finger pad (half extent along x, thickness, half height) [m]
    layout: TableLayout
    rest_height: float  # resting block centre above the table top [m]
    object_extent: wp.vec3  # block extent in its body frame (long side along x) [m]
    park_position: wp.array[wp.vec3]  # (K,)
    finger_open: float  # finger coordinate of an empty hand at the start (READY_Q's) [m]
    start_poses: wp.array2d[wp.float32]  # (S, 7) arm angles an episode starts from, one row drawn per arm
    dh: wp.array[wp.vec3]  # (7,) modified DH rows
    tcp_in_link7: wp.transform


@wp.struct
class EpisodeStart:
    """What a reset writes per world besides the physics state; built once from the env's buffers."""

    episode_index: wp.array[wp.int32]  # (N,) episodes started so far; read for the RNG, then incremented
    table_gap: wp.array[wp.float32]  # (N,) [m]
    base_offset: wp.array2d[wp.vec3]  # (N, 2) (forward, left [m], yaw [rad]) in each arm's frame
    num_objects: wp.array[wp.int32]  # (N,)
    object_active: wp.array2d[wp.int32]  # (N, K) 1 for k < num_objects
    goals: wp.array2d[wp.vec3]  # (N, K) world frame; parked slots: their park position
    num_handovers: wp.array[wp.int32]  # (N,) objects whose goal is on the other table
    object_table: wp.array2d[wp.int32]  # (N, K) start table (a held block: its arm's), -1 parked
    goal_table: wp.array2d[wp.int32]  # (N, K) goal table, -1 parked


# --- the draws of one episode, in the kernel's order ----------------------------------------
# A func that draws from the episode's RNG state takes it and returns it advanced (a wp.func gets it by value).
@wp.func
def draw_world_layout(state: wp.uint32, p: EpisodeSampling, curriculum_gap: float):
    """(gap [m], arm 0's base offset, arm 1's (forward, left [m], yaw [rad]), state): the gap jitter,
    then each arm's base offset."""
    s = state
    # Capped at the final gap as the reference's: a curriculum at its end runs at exactly that gap.
    gap = wp.min(curriculum_gap + p.gap_jitter * wp.randf(s), wp.max(p.gap_final, curriculum_gap))
    forward = symmetric(wp.randf(s), p.base_position_noise)
    left = symmetric(wp.randf(s), p.base_position_noise)
    base0 = wp.vec3(forward, left, symmetric(wp.randf(s), p.base_yaw_noise))
    forward = symmetric(wp.randf(s), p.base_position_noise)
    left = symmetric(wp.randf(s), p.base_position_noise)
    base1 = wp.vec3(forward, left, symmetric(wp.randf(s), p.base_yaw_noise))
    return gap, base0, base1, s


@wp.func
def draw_object_count(state: wp.uint32, count: float, max_objects: int):
    """(blocks in play, state): the curriculum's (fractional) count, its fraction a coin, in [1, max_objects]."""
    s = state
    n = int(wp.floor(count + COUNT_EPS))
    if wp.randf(s) < count - float(n):
        n += 1
    return wp.clamp(n, 1, max_objects), s


@wp.func
def draw_in_hand_starts(state: wp.uint32, p: EpisodeSampling, n: int):
    """(block 0 starts in a hand, block 1 in the other, state)."""
    s = state
    in_hand = wp.randf(s) < p.start_in_hand_prob
    second_in_hand = wp.randf(s) < p.start_second_in_hand_prob and n >= 2
    return in_hand, second_in_hand, s


@wp.func
def draw_tables(state: wp.uint32, p: EpisodeSampling, n: int, opposite_prob: float, goal_x_extent: float,
                object_x_extent: float):
    """(start table of each block, goal table of each block, state) by the reference's split: goal
    tables by :func:`draw_goal_split`, start tables by :func:`draw_start_flips`."""
    s = state
    st = ivec16()
    gt = ivec16()
    pg = fvec17()
    po = fvec17()
    for m in range(n + 1):
        pg[m] = spaced_probability(p.goal_spaced, p.goal_spaced_extent, goal_x_extent, m)
        po[m] = spaced_probability(p.object_spaced, p.object_spaced_extent, object_x_extent, m)
    on_0 = draw_goal_split(wp.randf(s), n, pg)
    # Each order on a stream of its own: one started at the parent's state would repeat the draws
    # after it (the flips, the holding arm) and tie which blocks go where to them.
    order = random_order(child_stream(wp.randi(s), STREAM_GOAL_ORDER), n)
    for i in range(n):
        gt[order[i]] = wp.where(i < on_0, 0, 1)
    flips = draw_start_flips(wp.randf(s), on_0, n - on_0, opposite_prob, po)
    order = random_order(child_stream(wp.randi(s), STREAM_FLIP_ORDER), n)
    for i in range(n):
        k = order[i]
        g = gt[k]
        st[k] = g
        if flips[g] > 0:
            st[k] = 1 - g
            flips[g] = flips[g] - 1
    return st, gt, s


@wp.func
def draw_held_blocks(state: wp.uint32, p: EpisodeSampling, st: ivec16, in_hand: bool, second_in_hand: bool):
    """(block held by each arm (-1: none), the arm holding block 0, start tables, grasp offsets of blocks
    0 and 1 along the TCP x [m], state). In-hand starts: block 0 into a random arm's hand, block 1
    into the other hand; a held block's start table is its arm's."""
    s = state
    tables = st
    hand_object = wp.vec2i(-1, -1)
    hand_arm = wp.randi(s, 0, 2)
    if in_hand:
        hand_object[hand_arm] = 0
        tables[0] = hand_arm
        if second_in_hand:
            hand_object[1 - hand_arm] = 1
            tables[1] = 1 - hand_arm
    grasp = fvec16()
    for k in range(2):
        grasp[k] = symmetric(wp.randf(s), p.grasp_offset)
    return hand_object, hand_arm, tables, grasp, s


@wp.func
def place_blocks(stream: int, p: EpisodeSampling, n: int, st: ivec16, hand_object: wp.vec2i, extent: wp.vec2):
    """(x, y offsets from the region centre, table (-1 parked, -2 held), table started on) of the blocks,
    placed one by one by the spacing rule (:func:`place_spaced`, its own RNG ``stream``)."""
    ox = fvec16()
    oy = fvec16()
    ot = ivec16()
    start_table = ivec16()
    for k in range(MAX_OBJECTS):
        ot[k] = -1
    rule = spacing_rule(extent, p.object_spacing, p.placement_tries, p.placement_restarts)
    for k in range(n):
        if hand_object[st[k]] == k:
            ot[k] = -2  # held: outside every table's spacing check
            start_table[k] = st[k]
        else:
            ox, oy, ot, t_used, spaced = place_spaced(stream, ox, oy, ot, k, st[k], rule)
            start_table[k] = t_used
            if spaced == 0:
                wp.atomic_add(p.placement_fallbacks, FALLBACK_OBJECT, 1)
    return ox, oy, ot, start_table


@wp.func
def place_goals(stream: int, p: EpisodeSampling, n: int, gt: ivec16, start_table: ivec16, extent: wp.vec2):
    """(x, y offsets from the region centre, goal table, handovers, goals on each table) of the goals,
    placed one by one by the spacing rule (:func:`place_spaced`, its own RNG ``stream``)."""
    gx = fvec16()
    gy = fvec16()
    gp = ivec16()
    goal_table = ivec16()
    for k in range(MAX_OBJECTS):
        gp[k] = -1
    handovers = int(0)
    goals_on = wp.vec2i(0, 0)
    rule = spacing_rule(extent, p.goal_spacing, p.placement_tries, p.placement_restarts)
    for k in range(n):
        gx, gy, gp, g, spaced = place_spaced(stream, gx, gy, gp, k, gt[k], rule)
        if spaced == 0:
            wp.atomic_add(p.placement_fallbacks, FALLBACK_GOAL, 1)
        goal_table[k] = g
        goals_on[g] = goals_on[g] + 1
        handovers += wp.where(g != start_table[k], 1, 0)
    return gx, gy, goal_table, handovers, goals_on


@wp.func
def draw_air_goals(state: wp.uint32, p: EpisodeSampling, n: int, goal_table: ivec16,
                   handovers: int, goals_on: wp.vec2i):
    """(height of each goal above the resting height [m], state): at most one air goal per table (its arm
    must still hold the block at the end), decided once per episode (the reference's rule)."""
    s = state
    air_height = fvec16()
    air_used = wp.vec2i(0, 0)
    air_episode = wp.randf(s) < p.air_goal_prob
    # Reference: none with a handover goal or with 2+ goals on one table (so none with 3+ blocks).
    eligible = handovers == 0 and n <= p.air_goal_max_objects and wp.max(goals_on[0], goals_on[1]) <= 1
    for k in range(n):
        g = goal_table[k]
        wp.randf(s)  # unused: keeps the draws after it where they were
        height = p.goal_region[2] * wp.randf(s)
        air = air_episode and eligible and air_used[g] == 0
        air_height[k] = wp.where(air, height, 0.0)
        air_used[g] = air_used[g] + wp.where(air, 1, 0)
    return air_height, s


@wp.func
def draw_block_yaws(state: wp.uint32, n: int):
    """(yaw of each block on a table [rad], state): 0 or pi with equal chance (the reference's)."""
    s = state
    yaw = fvec16()
    for k in range(n):
        yaw[k] = wp.where(wp.randf(s) < 0.5, 0.0, wp.PI)
    return yaw, s


@wp.func
def onto_tables(ox: fvec16, ot: ivec16, n: int, gap: float, shift: float, layout: TableLayout) -> fvec16:
    """World x of the blocks on the tables from their offsets (region centre moved out by ``shift`` [m])."""
    x = ox
    for k in range(n):
        if ot[k] >= 0:
            t = ot[k]
            x[k] = cut_region_centre_x(t, gap, shift, layout) + ox[k]
    return x


@wp.struct
class TableBlocks:
    """The blocks resting on the tables at an episode's start, as the start-pose check sees them."""

    n: int  # blocks drawn (the first n slots)
    x: fvec16  # world x [m]
    y: fvec16  # world y [m]
    table: ivec16  # >= 0: on that table; -1 parked, -2 held
    yaw: fvec16  # [rad]
    rest_z: float  # resting centre height [m]


@wp.func
def table_blocks(n: int, x: fvec16, y: fvec16, table: ivec16, yaw: fvec16, rest_z: float) -> TableBlocks:
    b = TableBlocks()
    b.n = n
    b.x = x
    b.y = y
    b.table = table
    b.yaw = yaw
    b.rest_z = rest_z
    return b


@wp.func
def start_pose_candidate(p: EpisodeSampling, base: wp.transform, row: int, held: int, grasp: float,
                         blocks: TableBlocks, hand_lo: wp.vec3, hand_hi: wp.vec3):
    """(clears, hand box lo, hi, held block position, rotation, TCP height) of start-pose row ``row`` on
    ``base``: does its hand (and the block it holds, ``held`` >= 0) clear the blocks on the tables, the
    table top and the other hand's box (``hand_lo``, ``hand_hi``; an empty box when there is none yet)?"""
    q7 = vec7()
    for j in range(7):
        q7[j] = p.start_poses[row, j]
    tcp = panda_tcp(base, q7, p.dh, p.tcp_in_link7)
    tcp_pos = wp.transform_get_translation(tcp)
    tcp_rot = wp.transform_get_rotation(tcp)
    # Body x along the TCP x (across the gap), body z up: a half turn about the TCP x.
    rot = tcp_rot * wp.quat(1.0, 0.0, 0.0, 0.0)
    finger = wp.where(held >= 0, 0.5 * p.object_extent[1], p.finger_open)
    pads = wp.vec3(p.pad_extent[0], finger + p.pad_extent[1], p.pad_extent[2])
    lo = tcp_pos - aabb_half_extent(tcp_rot, pads)
    hi = tcp_pos + aabb_half_extent(tcp_rot, pads)
    pos = tcp_pos
    clear = True
    if held >= 0:
        pos = tcp_pos + grasp * wp.quat_rotate(tcp_rot, wp.vec3(1.0, 0.0, 0.0))
        half = aabb_half_extent(rot, 0.5 * p.object_extent)
        lo = wp.min(lo, pos - half)
        hi = wp.max(hi, pos + half)
        clear = pos[2] - half[2] > p.layout.table_top - p.start_clearance
    for k in range(blocks.n):
        if blocks.table[k] >= 0:
            r = wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), blocks.yaw[k])
            half = aabb_half_extent(r, 0.5 * p.object_extent)
            centre = wp.vec3(blocks.x[k], blocks.y[k], blocks.rest_z)
            if boxes_overlap(lo, hi, centre - half, centre + half, p.start_clearance):
                clear = False
    if boxes_overlap(lo, hi, hand_lo, hand_hi, p.start_clearance):
        clear = False
    return clear, lo, hi, pos, rot, tcp_pos[2]


@wp.func
def draw_start_poses(state: wp.uint32, p: EpisodeSampling, gap: float, base0: wp.vec3, base1: wp.vec3,
                     hand_object: wp.vec2i, hand_arm: int, grasp: fvec16, blocks: TableBlocks):
    """(start-pose row of each arm, pose of the block in ``hand_arm``'s hand, of the one in the other
    hand, state): per arm, the first of ``start_pose_tries`` rows whose hand (and held block) clears the
    blocks on the tables, the table top and the other hand (:func:`start_pose_candidate`); else the try
    with the highest TCP."""
    s = state
    start_pose = wp.vec2i(0, 0)
    hand_lo = wp.vec3(EMPTY_BOX, EMPTY_BOX, EMPTY_BOX)  # arm 0's hand box, checked by arm 1 (arm 0 sees it empty)
    hand_hi = wp.vec3(-EMPTY_BOX, -EMPTY_BOX, -EMPTY_BOX)
    block0_pos = wp.vec3()  # in the hand of hand_arm
    block0_rot = wp.quat_identity()
    block1_pos = wp.vec3()  # in the other hand
    block1_rot = wp.quat_identity()
    rows = p.start_poses.shape[0]
    for arm in range(NUM_ARMS):
        base = arm_base_transform(arm, gap, p.layout, wp.where(arm == 0, base0, base1))
        held = hand_object[arm]
        grasp_held = float(0.0)
        if held >= 0:
            grasp_held = grasp[held]
        tries = wp.where(rows > 1, p.start_pose_tries, 1)  # a single row (the ready pose) draws nothing
        best_z = float(-1.0e6)
        found = int(0)
        for i in range(tries):
            if found == 0:
                row = int(0)
                if rows > 1:
                    row = wp.randi(s, 0, rows)
                clear, lo, hi, pos, rot, tcp_z = start_pose_candidate(p, base, row, held, grasp_held, blocks, hand_lo,
                                                                      hand_hi)
                if clear or tcp_z > best_z:
                    best_z = tcp_z
                    start_pose[arm] = row
                    if arm == 0:
                        hand_lo = lo
                        hand_hi = hi
                    if arm == hand_arm:
                        block0_pos = pos
                        block0_rot = rot
                    else:
                        block1_pos = pos
                        block1_rot = rot
                if clear:
                    found = 1
        if found == 0 and rows > 1:
            wp.atomic_add(p.placement_fallbacks, FALLBACK_START, 1)
    return start_pose, block0_pos, block0_rot, block1_pos, block1_rot, s


@wp.func
def write_block_start(pos: wp.vec3, rot: wp.quat, q: int, d: int, joint_q: wp.array[wp.float32],
                      joint_qd: wp.array[wp.float32]):
    """A block's free joint at rest at ``pos``, ``rot`` (coordinates from ``q``, dofs from ``d``)."""
    for i in range(3):
        joint_q[q + i] = pos[i]
    for i in range(4):
        joint_q[q + 3 + i] = rot[i]
    for i in range(6):
        joint_qd[d + i] = 0.0


@wp.func
def write_arm_start(p: EpisodeSampling, pose: int, holds: bool, q: int, d: int, joint_q: wp.array[wp.float32],
                    joint_qd: wp.array[wp.float32], joint_target_q: wp.array[wp.float32]):
    """An arm at rest in start pose ``pose``, its drive targets there; fingers closed on the block
    it ``holds`` (target 0: squeeze) or open."""
    for i in range(ARM_JOINTS):
        joint_q[q + i] = p.start_poses[pose, i]
        joint_target_q[q + i] = p.start_poses[pose, i]
    finger = wp.where(holds, 0.5 * p.object_extent[1], p.finger_open)
    target = wp.where(holds, 0.0, p.finger_open)
    for i in range(FINGER_JOINTS):
        joint_q[q + FINGER_Q + i] = finger
        joint_target_q[q + FINGER_Q + i] = target
    for i in range(ARM_COORDS):
        joint_qd[d + i] = 0.0


@wp.kernel
def sample_episodes_kernel(
    reset_mask: wp.array[wp.int32],  # (N,) nonzero: start a new episode in this world
    curriculum: wp.array[wp.float32],  # (3,) CURRICULUM_* slots: table gap [m], opposite-goal probability, object count
    p: EpisodeSampling,
    index: WorldIndices,
    # outputs
    episode: EpisodeStart,
    joint_q: wp.array[wp.float32],  # model coordinates (state)
    joint_qd: wp.array[wp.float32],  # model dofs (state)
    joint_target_q: wp.array[wp.float32],  # model coordinates (control)
):
    """One thread per world: draw a new episode for a reset world and write its start state.

    In this order: the layout (:func:`draw_world_layout`), the block count, in-hand starts, the start
    and goal tables (:func:`draw_tables`), the held blocks (:func:`draw_held_blocks`); blocks on the
    tables, then goals, placed one by one by the spacing rule (:func:`place_blocks`, :func:`place_goals`;
    each on an RNG stream of its own); the air goals, the blocks' yaws and each arm's start pose
    (:func:`draw_start_poses`). Then the episode's record and the start state (:func:`write_block_start`,
    :func:`write_arm_start`).
    """
    w = wp.tid()
    if reset_mask[w] == 0:
        return
    K = episode.object_active.shape[1]
    state = wp.rand_init(p.seed, episode.episode_index[w] * reset_mask.shape[0] + w)
    gap, base0, base1, state = draw_world_layout(state, p, curriculum[CURRICULUM_GAP])
    n, state = draw_object_count(state, curriculum[CURRICULUM_OBJECTS], K)
    in_hand, second_in_hand, state = draw_in_hand_starts(state, p, n)
    object_stream = wp.randi(state)
    goal_stream = wp.randi(state)

    # Regions (offsets from the regions' centres, cut at the tables' inner edges).
    object_cut = region_cut(gap, p.object_region[0], p.edge_margin, p.layout)
    goal_cut = region_cut(gap, p.goal_region[0], p.edge_margin, p.layout)
    object_xy = wp.vec2(object_cut[1], p.object_region[1])
    goal_xy = wp.vec2(goal_cut[1], p.goal_region[1])

    st, gt, state = draw_tables(state, p, n, curriculum[CURRICULUM_OPPOSITE], goal_xy[0], object_xy[0])
    hand_object, hand_arm, st, grasp, state = draw_held_blocks(state, p, st, in_hand, second_in_hand)
    ox, oy, ot, start_table = place_blocks(object_stream, p, n, st, hand_object, object_xy)
    gx, gy, goal_table, handovers, goals_on = place_goals(goal_stream, p, n, gt, start_table, goal_xy)
    air_height, state = draw_air_goals(state, p, n, goal_table, handovers, goals_on)
    yaw, state = draw_block_yaws(state, n)
    ox = onto_tables(ox, ot, n, gap, object_cut[0], p.layout)
    rest_z = p.layout.table_top + p.rest_height
    blocks = table_blocks(n, ox, oy, ot, yaw, rest_z)
    start_pose, block0_pos, block0_rot, block1_pos, block1_rot, state = draw_start_poses(
        state, p, gap, base0, base1, hand_object, hand_arm, grasp, blocks)

    # The episode's record and start state.
    episode.table_gap[w] = gap
    episode.base_offset[w, 0] = base0
    episode.base_offset[w, 1] = base1
    episode.num_objects[w] = n
    episode.num_handovers[w] = handovers
    for k in range(K):
        q = index.object_q_start[w, k]
        d = index.object_dof_start[w, k]
        if k >= n:
            pos = p.park_position[k]
            episode.object_active[w, k] = 0
            episode.object_table[w, k] = -1
            episode.goal_table[w, k] = -1
            episode.goals[w, k] = pos
            rot = wp.quat_identity()
        else:
            episode.object_active[w, k] = 1
            episode.object_table[w, k] = start_table[k]
            episode.goal_table[w, k] = goal_table[k]
            if ot[k] == -2 and hand_object[hand_arm] == k:
                pos = block0_pos
                rot = block0_rot
            elif ot[k] == -2:
                pos = block1_pos
                rot = block1_rot
            else:
                pos = wp.vec3(ox[k], oy[k], rest_z)
                rot = wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), yaw[k])
            g = goal_table[k]
            episode.goals[w, k] = wp.vec3(cut_region_centre_x(g, gap, goal_cut[0], p.layout) + gx[k], gy[k],
                                          rest_z + air_height[k])
        write_block_start(pos, rot, q, d, joint_q, joint_qd)

    for arm in range(NUM_ARMS):
        write_arm_start(p, start_pose[arm], hand_object[arm] >= 0, index.arm_q_start[w, arm],
                        index.arm_dof_start[w, arm], joint_q, joint_qd, joint_target_q)
    episode.episode_index[w] = episode.episode_index[w] + 1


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
def sample_episodes(*, reset_mask: wp.array, curriculum: wp.array, sampling: EpisodeSampling, index: WorldIndices,
                    episode: EpisodeStart, joint_q: wp.array, joint_qd: wp.array, joint_target_q: wp.array):
    """Draw new episodes for the worlds in ``reset_mask`` and write their start state.

    Writes the layout (``episode.table_gap``, ``base_offset``, ``object_active``), the episode arrays and the
    start state (arms at a drawn start pose, blocks, all at rest; arm and finger targets). Does not pose
    tables and bases nor recompute ``body_q``.
    """
    wp.launch(sample_episodes_kernel, dim=reset_mask.shape[0], device=reset_mask.device,
              inputs=[reset_mask, curriculum, sampling, index], outputs=[episode, joint_q, joint_qd, joint_target_q])


def clear_solver_warmstart(*, reset_mask: wp.array, qacc_warmstart: wp.array):
    """Zero the warm start (float32, (N, nv), nv = dofs per world; MuJoCo Warp's ``qacc_warmstart``) of reset worlds."""
    wp.launch(clear_solver_warmstart_kernel, dim=qacc_warmstart.shape, device=qacc_warmstart.device,
              inputs=[reset_mask], outputs=[qacc_warmstart])


@dataclass(frozen=True)
class ResetStage:
    """What a reset of masked worlds reads and writes besides the physics state: the env's arrays and
    structs, built once (none is ever reassigned)."""

    curriculum: wp.array  # (3,) curriculum values
    sampling: EpisodeSampling
    index: WorldIndices
    episode: EpisodeStart
    joint_target_q: wp.array
    layout: TableLayout
    joint_X_p: wp.array  # the model's joint frames: tables and arm bases posed here
    arm_root_joint: wp.array  # (N, 2) each arm's root joint
    rot_in_base: wp.quat  # the TCP target's orientation in each arm's base (pointing down)
    tcp_target_rot: wp.array  # (N, 2)
    object_q_start: wp.array  # (N, K)
    counters: EpisodeCounters
    blocks: BlockGoals
    success_distance: float
    in_cohort: wp.array  # (N,) the curricula's cohort flags
    pacing: wp.array  # the curricula's pacing slots


def restart_worlds(*, reset_mask: wp.array, joint_q: wp.array, joint_qd: wp.array, qacc_warmstart: wp.array,
                   stage: ResetStage):
    """The reset of the worlds in ``reset_mask``, one stage: new episodes and their start state
    (:func:`sample_episodes`), tables and bases posed, TCP target orientations, the solver's warm start
    cleared, the episode counters restarted and the new episodes admitted to the curricula's cohort.
    The physics state (``joint_q``, ``joint_qd``, the solver's ``qacc_warmstart``) is passed per call;
    the TCP poses and observations follow (``kernels.observations.observe_worlds``)."""
    s = stage
    sample_episodes(reset_mask=reset_mask, curriculum=s.curriculum, sampling=s.sampling, index=s.index,
                    episode=s.episode, joint_q=joint_q, joint_qd=joint_qd, joint_target_q=s.joint_target_q)
    apply_world_layout(world_mask=reset_mask, table_gap=s.episode.table_gap, base_offset=s.episode.base_offset,
                       index=s.index, layout=s.layout, joint_X_p=s.joint_X_p)
    set_target_rotation(joint_X_p=s.joint_X_p, arm_root_joint=s.arm_root_joint, rot_in_base=s.rot_in_base,
                        tcp_target_rot=s.tcp_target_rot)
    clear_solver_warmstart(reset_mask=reset_mask, qacc_warmstart=qacc_warmstart)
    begin_episodes(reset_mask=reset_mask, joint_q=joint_q, object_q_start=s.object_q_start, counters=s.counters)
    admit_episodes(reset_mask=reset_mask, joint_q=joint_q, object_q_start=s.object_q_start, blocks=s.blocks,
                   success_distance=s.success_distance, curriculum=s.curriculum, in_cohort=s.in_cohort,
                   pacing=s.pacing)
