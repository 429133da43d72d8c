"""Sparse object-level reward, success and episode ends, one thread per world."""

from __future__ import annotations

import warp as wp

from scenes.layout import NUM_ARMS

from .structs import struct_from


END_NONE = wp.constant(0)
END_SUCCESS = wp.constant(1)
END_TIME_LIMIT = wp.constant(2)
END_IDLE = wp.constant(3)
END_FELL = wp.constant(4)
END_TABLE_HIT = wp.constant(5)
END_NONFINITE = wp.constant(6)


@wp.struct
class TaskRule:
    """When an episode succeeds or ends; built once from ``TaskConfig`` by :func:`task_rule` (in the env)."""

    success_distance: float  # a block within this of its goal is there [m]
    steps_per_object: int  # time limit = this x blocks in play (or x slots) [control steps]
    time_limit_per_slot: int  # 1: the time limit counts every object slot (the reference's), 0: blocks in play
    steps_after_success: int  # success terminates on this many consecutive successful steps (0: the first)
    idle_steps: int  # truncate after this many steps with no block moving (none at its goal)
    idle_motion: float  # a block moving less than this in a step is still [m]
    early_end_start: int  # no idle, fallen-block or pad-on-table end before this step
    fall_z: float  # an object below this height fell off [m]
    table_hit_z: float  # a TCP below this height means the pads hit the table [m]


@wp.struct
class BlockGoals:
    """Which blocks are in play in each world and where they must go; built once from the env's buffers."""

    object_active: wp.array2d[wp.int32]  # (N, K) 1: the block is in play
    goals: wp.array2d[wp.vec3]  # (N, K) world frame [m]
    num_objects: wp.array[wp.int32]  # (N,) blocks in play


@wp.struct
class EpisodeCounters:
    """Per-world counters of the running episodes (``bimanual_newton.buffers.EpisodeState``), read and advanced."""

    episode_step: wp.array[wp.int32]  # (N,)
    success_steps: wp.array[wp.int32]  # (N,) consecutive successful steps
    idle_count: wp.array[wp.int32]  # (N,) steps since a block last moved or sat at its goal
    last_object_pos: wp.array2d[wp.vec3]  # (N, K)
    episode_counts: wp.array[wp.int32]  # (N,) 1: the running episode counts for the statistics


@wp.struct
class StepReport:
    """What a control step reports per world (``bimanual_newton.buffers.StepOutputs``)."""

    reward: wp.array[wp.float32]  # (N,)
    success: wp.array[wp.bool]  # (N,)
    terminated: wp.array[wp.bool]  # (N,)
    truncated: wp.array[wp.bool]  # (N,)
    done: wp.array[wp.int32]  # (N,) 1: reset this world now
    episode_length: wp.array[wp.int32]  # (N,) steps in the episode so far, including this one
    end_reason: wp.array[wp.int32]  # (N,) END_* code of this step (END_NONE: the episode goes on)
    count_finished: wp.array[wp.int32]  # (N,) 1: an episode that counts ended this step


@wp.kernel
def evaluate_task_kernel(
    joint_q: wp.array[wp.float32],
    tcp_pose: wp.array2d[wp.transform],  # (N, 2)
    object_q_start: wp.array2d[wp.int32],  # (N, K)
    blocks: BlockGoals,
    rule: TaskRule,
    # in/out: the episode counters; outputs: the report
    counters: EpisodeCounters,
    report: StepReport,
):
    """One thread per world: r = -#(objects farther than d_eps from their goal) / m, and episode ends.

    Only success terminates (the goal state is absorbing, reward 0 from there on). Time limit,
    idling, a fallen object and a pad on the table truncate: their value is not zero, so the
    learner bootstraps through them and gains nothing by ending an episode on purpose. A world
    whose blocks or hands went non-finite truncates too (reward -1, ``END_NONFINITE``); its final
    observation is not finite, so a learner must drop that transition.
    """
    w = wp.tid()
    num_slots = object_q_start.shape[1]
    far = int(0)
    at_goal = int(0)
    moved = float(0.0)
    fell = bool(False)
    finite = bool(True)
    for k in range(num_slots):
        if blocks.object_active[w, k] != 0:
            q0 = object_q_start[w, k]
            p = wp.vec3(joint_q[q0 + 0], joint_q[q0 + 1], joint_q[q0 + 2])
            for c in range(7):
                finite = finite and wp.isfinite(joint_q[q0 + c])
            if wp.length(p - blocks.goals[w, k]) > rule.success_distance:
                far += 1
            else:
                at_goal += 1
            moved = wp.max(moved, wp.length(p - counters.last_object_pos[w, k]))
            counters.last_object_pos[w, k] = p
            if p[2] < rule.fall_z:
                fell = True
    hit = bool(False)
    for arm in range(NUM_ARMS):
        tcp = wp.transform_get_translation(tcp_pose[w, arm])
        finite = finite and wp.isfinite(tcp[0]) and wp.isfinite(tcp[1]) and wp.isfinite(tcp[2])
        if tcp[2] < rule.table_hit_z:
            hit = True
    # A world whose state went non-finite (solver blow-up) ends now and restarts; the others go on.
    m = wp.max(blocks.num_objects[w], 1)
    report.reward[w] = wp.where(finite, -float(far) / float(m), -1.0)
    ok = far == 0 and finite
    report.success[w] = ok
    step = counters.episode_step[w] + 1
    counters.episode_step[w] = step
    report.episode_length[w] = step
    if ok:
        counters.success_steps[w] = counters.success_steps[w] + 1
    else:
        counters.success_steps[w] = 0
    # One counter for "every block still for > idle_steps": the steps since any block last moved or
    # sat at its goal is the minimum of the per-block counters (a block at its goal is not idle).
    if moved < rule.idle_motion and at_goal == 0:
        counters.idle_count[w] = counters.idle_count[w] + 1
    else:
        counters.idle_count[w] = 0
    checked = step >= rule.early_end_start
    idle = checked and counters.idle_count[w] > rule.idle_steps
    fell = checked and fell
    hit = checked and hit
    # The n-th step in a row at the goal ends it (reference: progress >= last unsuccessful step + extra_steps).
    term = ok and counters.success_steps[w] >= rule.steps_after_success
    limit = rule.steps_per_object * wp.where(rule.time_limit_per_slot != 0, num_slots, m)
    trunc = (not term) and (step >= limit or idle or fell or hit or not finite)
    report.terminated[w] = term
    report.truncated[w] = trunc
    report.done[w] = wp.where(term or trunc, 1, 0)
    report.count_finished[w] = wp.where((term or trunc) and counters.episode_counts[w] != 0 and finite, 1, 0)
    reason = END_NONE
    if not finite:
        reason = END_NONFINITE
    elif term:
        reason = END_SUCCESS
    elif fell:
        reason = END_FELL
    elif hit:
        reason = END_TABLE_HIT
    elif idle:
        reason = END_IDLE
    elif trunc:
        reason = END_TIME_LIMIT
    report.end_reason[w] = reason


@wp.kernel
def begin_episodes_kernel(
    reset_mask: wp.array[wp.int32],  # (N,)
    joint_q: wp.array[wp.float32],
    object_q_start: wp.array2d[wp.int32],  # (N, K)
    # outputs
    counters: EpisodeCounters,  # zeroed; episode_counts set to 1 (a fresh episode counts)
):
    """One thread per world: zero the episode counters of a freshly reset world."""
    w = wp.tid()
    if reset_mask[w] == 0:
        return
    counters.episode_step[w] = 0
    counters.success_steps[w] = 0
    counters.idle_count[w] = 0
    counters.episode_counts[w] = 1
    for k in range(object_q_start.shape[1]):
        q0 = object_q_start[w, k]
        counters.last_object_pos[w, k] = wp.vec3(joint_q[q0 + 0], joint_q[q0 + 1], joint_q[q0 + 2])


# --- host side ----------------------------------------------------------------------------
def evaluate_task(*, joint_q: wp.array, tcp_pose: wp.array, object_q_start: wp.array, blocks: BlockGoals,
                  rule: TaskRule, counters: EpisodeCounters, report: StepReport):
    """Reward, success and episode ends of every world after a control step (advances the episode counters)."""
    wp.launch(evaluate_task_kernel, dim=report.reward.shape[0], device=report.reward.device,
              inputs=[joint_q, tcp_pose, object_q_start, blocks, rule],
              outputs=[counters, report])


def begin_episodes(*, reset_mask: wp.array, joint_q: wp.array, object_q_start: wp.array, counters: EpisodeCounters):
    """Zero the episode counters of the worlds in ``reset_mask`` (their blocks' start positions recorded)."""
    wp.launch(begin_episodes_kernel, dim=reset_mask.shape[0], device=reset_mask.device,
              inputs=[reset_mask, joint_q, object_q_start], outputs=[counters])


def task_rule(config, *, fall_z: float, table_hit_z: float, **values) -> TaskRule:
    """The end rules as one :class:`TaskRule`: ``config``'s (a ``TaskConfig``) same-named fields,
    the heights ``fall_z`` and ``table_hit_z`` [m] derived from the scene, and ``values`` in place of
    any other field."""
    values.setdefault("time_limit_per_slot", 1 if config.time_limit_per_slot else 0)
    return struct_from(TaskRule, config, fall_z=fall_z, table_hit_z=table_hit_z, **values)


def block_goals(*, object_active: wp.array, goals: wp.array, num_objects: wp.array) -> BlockGoals:
    """The blocks in play and their goals as one :class:`BlockGoals`."""
    return struct_from(BlockGoals, object_active=object_active, goals=goals, num_objects=num_objects)
