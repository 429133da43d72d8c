"""Success-driven curricula on the device: episode statistics and the advance rules.

``stats[n, h, 0]`` sums the successes and ``stats[n, h, 1]`` counts the finished episodes
with ``n`` objects and ``h`` handovers since the last curriculum change. Every reset step
adds the finished episodes (:func:`accumulate_episode_stats`), then one thread applies at
most one rule (:func:`advance_curriculum`, TASK.md "Curricula") and, when it changed a
value, starts a new statistics window. Nothing leaves the device, so both run inside the
env's CUDA graph.

``curriculum`` (3,) float32 = [table gap [m], opposite-goal probability, object count];
the fractional part of the object count is the chance of one more object.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import warp as wp

if TYPE_CHECKING:
    from bimanual_newton.config import CurriculumConfig

COUNT_EPS = 1.0e-4
"""Tolerance on the object count: 2.00001 counts as 2 (float sums of the step)."""


@wp.func
def as_float(x: wp.bool) -> float:
    return wp.where(x, 1.0, 0.0)


@wp.func
def as_float(x: wp.int32) -> float:
    return float(x)


@wp.func
def as_float(x: wp.float32) -> float:
    return x


@wp.kernel
def accumulate_episode_stats_kernel(
    count_mask: wp.array[wp.int32],  # (N,) 1: this world's episode just finished and counts
    success: wp.array(dtype=Any),  # (N,) bool, int32 or float32: the finished episode succeeded
    num_objects: wp.array[wp.int32],  # (N,) of the finished episode
    num_handovers: wp.array[wp.int32],  # (N,) of the finished episode
    # outputs
    stats: wp.array3d[wp.float32],  # (K+1, K+1, 2) [n, h] = (successes, episodes)
):
    """One thread per world: add a finished episode's success and count to its (n, h) bin."""
    w = wp.tid()
    if count_mask[w] == 0:
        return
    n = wp.clamp(num_objects[w], 0, stats.shape[0] - 1)
    h = wp.clamp(num_handovers[w], 0, stats.shape[1] - 1)
    wp.atomic_add(stats, n, h, 0, as_float(success[w]))
    wp.atomic_add(stats, n, h, 1, 1.0)


@wp.func
def rule_fires(successes: float, episodes: float, min_episodes: float, threshold: float, value: float, final: float) -> bool:
    return episodes >= min_episodes and successes > threshold * episodes and value < final


@wp.kernel
def advance_curriculum_kernel(
    gap_step: float,
    gap_final: float,
    gap_threshold: float,
    opposite_step: float,
    opposite_final: float,
    opposite_threshold: float,
    objects_step: float,
    objects_final: float,
    objects_threshold: float,
    min_episodes: float,
    # outputs
    curriculum: wp.array[wp.float32],  # (3,) [gap, opposite-goal probability, object count]
    stats: wp.array3d[wp.float32],  # (K+1, K+1, 2) read; zeroed after a change
):
    """One thread: apply at most one curriculum rule (opposite, gap, objects) and reset the window.

    Opposite-goal probability += step when 1-object, 0-handover success > its threshold;
    gap += step when 2-object, 1-handover success > its threshold; object count += step when
    the episodes with n = ceil(object count) objects (any handovers) succeed more often than
    its threshold. Each rule needs ``min_episodes`` episodes in its statistic; values are
    clamped to their final values, and a value at its final value never fires.
    """
    gap = curriculum[0]
    opposite = curriculum[1]
    objects = curriculum[2]
    changed = False
    if rule_fires(stats[1, 0, 0], stats[1, 0, 1], min_episodes, opposite_threshold, opposite, opposite_final):
        curriculum[1] = wp.min(opposite + opposite_step, opposite_final)
        changed = True
    elif stats.shape[0] > 2 and rule_fires(stats[2, 1, 0], stats[2, 1, 1], min_episodes, gap_threshold, gap, gap_final):
        curriculum[0] = wp.min(gap + gap_step, gap_final)
        changed = True
    else:
        n = wp.clamp(int(wp.ceil(objects - COUNT_EPS)), 0, stats.shape[0] - 1)
        successes = float(0.0)
        episodes = float(0.0)
        for h in range(stats.shape[1]):
            successes += stats[n, h, 0]
            episodes += stats[n, h, 1]
        if rule_fires(successes, episodes, min_episodes, objects_threshold, objects, objects_final):
            curriculum[2] = wp.min(objects + objects_step, objects_final)
            changed = True
    if changed:
        for i in range(stats.shape[0]):
            for j in range(stats.shape[1]):
                stats[i, j, 0] = 0.0
                stats[i, j, 1] = 0.0


# --- host side ----------------------------------------------------------------------------
def init_curriculum(config: CurriculumConfig, device=None) -> wp.array:
    """(3,) float32 [gap_initial, opposite_initial, objects_initial] on ``device``."""
    values = [config.gap_initial, config.opposite_initial, config.objects_initial]
    return wp.array(values, dtype=wp.float32, device=device)


def accumulate_episode_stats(
    *, count_mask: wp.array, success: wp.array, num_objects: wp.array, num_handovers: wp.array, stats: wp.array
):
    """Add the episodes flagged in ``count_mask`` to ``stats``; call before new episodes overwrite
    ``num_objects``/``num_handovers``."""
    wp.launch(accumulate_episode_stats_kernel, dim=count_mask.shape[0], device=stats.device,
              inputs=[count_mask, success, num_objects, num_handovers], outputs=[stats])


def advance_curriculum(*, config: CurriculumConfig, stats: wp.array, curriculum: wp.array):
    """Apply the success rules once (``mode="success"``); ``mode="fixed"`` leaves everything as is."""
    if config.mode == "fixed":
        return
    c = config
    wp.launch(advance_curriculum_kernel, dim=1, device=stats.device, inputs=[
        c.gap_step, c.gap_final, c.gap_threshold, c.opposite_step, c.opposite_final, c.opposite_threshold,
        c.objects_step, c.objects_final, c.objects_threshold, float(c.min_episodes),
    ], outputs=[curriculum, stats])
