"""Success-driven curricula on the device: episode statistics and the advance rules.

``stats[n, h, 0]`` sums the successes and ``stats[n, h, 1]`` counts the finished episodes
with ``n`` objects and ``h`` handovers since the last curriculum change. Every reset step
adds the finished episodes (:func:`accumulate_episode_stats`), then one thread applies at
most one rule (:func:`advance_curriculum`; the rules: :func:`advance_curriculum_kernel`) and, when it changed a
value, starts a new statistics window. Nothing leaves the device, so both run inside the
env's CUDA graph.

``curriculum`` (3,) float32, slots ``CURRICULUM_GAP`` (table gap [m]), ``CURRICULUM_OPPOSITE``
(opposite-goal probability) and ``CURRICULUM_OBJECTS`` (object count; its fractional part is
the chance of one more object).
"""

from __future__ import annotations

from typing import Any

import warp as wp

CURRICULUM_GAP = wp.constant(0)
CURRICULUM_OPPOSITE = wp.constant(1)
CURRICULUM_OBJECTS = wp.constant(2)
CURRICULUM_NAMES = ("table_gap", "opposite_goal_prob", "object_count")
"""Name of each curriculum slot (index = slot)."""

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


OBJECTS_CAPPED = wp.constant(0)
"""``CurriculumRules.objects_rule``: the mean over the handover bins weighted by their episodes, each
weight capped at ``objects_bin_episodes`` (empty bins weigh nothing)."""
OBJECTS_REFERENCE = wp.constant(1)
"""``CurriculumRules.objects_rule``: the reference's plain mean over the handover bins, an empty bin as rate 0
(codes in the order of ``bimanual_newton.config.OBJECTS_RULES``)."""

RATE_EPS = 1.0e-6
"""A success rate must exceed its threshold by more than this (float32 rounding of exact ties)."""

@wp.func
def rule_fires(successes: float, episodes: float, min_episodes: float, threshold: float, value: float, final: float) -> bool:
    """``episodes`` >= ``min_episodes``, success rate > ``threshold`` and ``value`` below ``final``."""
    return episodes >= min_episodes and successes / wp.max(episodes, 1.0) > threshold + RATE_EPS and value < final


@wp.struct
class CurriculumRules:
    """Step, final value and success threshold of each rule; built from ``CurriculumConfig``."""

    gap_step: float
    gap_final: float
    gap_threshold: float
    opposite_step: float
    opposite_final: float
    opposite_threshold: float
    objects_first_step: float  # reference: step below 2 objects
    objects_first_threshold: float  # reference: 1-object, 1-handover success threshold below 2 objects
    objects_step: float
    objects_final: float
    objects_threshold: float
    objects_max_handovers: int  # handover counts 0..this enter the mean (-1: every count, 0..n)
    objects_rule: int  # OBJECTS_CAPPED or OBJECTS_REFERENCE
    objects_bin_episodes: float  # OBJECTS_CAPPED: a handover bin weighs as its episodes, up to this many
    min_episodes: float


@wp.func
def bin_weight(r: CurriculumRules, episodes: float) -> float:
    """Weight of a handover bin holding ``episodes`` in the count rule's mean (see ``objects_rule``)."""
    if r.objects_rule == OBJECTS_REFERENCE:
        return 1.0  # the reference's: every bin alike, an empty one too (as rate 0)
    # Frequent bins weigh alike (local and handover tasks as one), rare ones as the few episodes they
    # hold, empty ones not at all: no bin that the opposite-goal rate leaves (nearly) empty can stall it.
    return wp.min(episodes, r.objects_bin_episodes)


@wp.func
def advance_objects(r: CurriculumRules, objects: float, stats: wp.array3d[wp.float32]) -> float:
    """The new object count (``objects`` when no rule fires); see ``CurriculumConfig.objects_first_step``
    and ``objects_rule``."""
    K = stats.shape[0] - 1
    if objects < 2.0 - COUNT_EPS and K >= 1 and stats.shape[1] > 1:
        final = wp.min(2.0, r.objects_final)
        if rule_fires(stats[1, 1, 0], stats[1, 1, 1], r.min_episodes, r.objects_first_threshold, objects, final):
            return wp.min(objects + r.objects_first_step, final)
        return objects
    # The gate is the floor of the count (at 2.501, the 2-block episodes decide), as the reference's.
    n = wp.clamp(int(wp.floor(objects + COUNT_EPS)), 0, K)
    last = wp.min(n, stats.shape[1] - 1)
    if r.objects_max_handovers >= 0:
        last = wp.min(last, r.objects_max_handovers)
    rate_sum = float(0.0)
    weights = float(0.0)
    episodes = float(0.0)
    for h in range(last + 1):
        e = stats[n, h, 1]
        weight = bin_weight(r, e)
        if e > 0.0:
            rate_sum += weight * stats[n, h, 0] / e
            episodes += e
        weights += weight
    mean = rate_sum / wp.max(weights, 1.0e-6)
    if rule_fires(mean, 1.0, 1.0, r.objects_threshold, objects, r.objects_final) and episodes >= r.min_episodes:
        return wp.min(objects + r.objects_step, r.objects_final)
    return objects


@wp.kernel
def advance_curriculum_kernel(
    r: CurriculumRules,
    # outputs
    curriculum: wp.array[wp.float32],  # (3,) CURRICULUM_* slots
    stats: wp.array3d[wp.float32],  # (K+1, K+1, 2) read; zeroed after a change
):
    """One thread: apply at most one curriculum rule (opposite, gap, objects) and reset the window.

    Opposite-goal probability += step when 1-object, 0-handover success > its threshold;
    gap += step when 2-object, 1-handover success > its threshold; object count by
    :func:`advance_objects`. "Success > threshold" means the rate exceeds
    it by more than ``RATE_EPS``. Each rule needs ``min_episodes`` episodes in its statistic; values
    are clamped to their final values, and a value at its final value never fires.
    """
    gap = curriculum[CURRICULUM_GAP]
    opposite = curriculum[CURRICULUM_OPPOSITE]
    objects = curriculum[CURRICULUM_OBJECTS]
    changed = False
    if rule_fires(stats[1, 0, 0], stats[1, 0, 1], r.min_episodes, r.opposite_threshold, opposite, r.opposite_final):
        curriculum[CURRICULUM_OPPOSITE] = wp.min(opposite + r.opposite_step, r.opposite_final)
        changed = True
    elif stats.shape[0] > 2 and rule_fires(stats[2, 1, 0], stats[2, 1, 1], r.min_episodes, r.gap_threshold, gap, r.gap_final):
        curriculum[CURRICULUM_GAP] = wp.min(gap + r.gap_step, r.gap_final)
        changed = True
    else:
        new_objects = advance_objects(r, objects, stats)
        if new_objects != objects:
            curriculum[CURRICULUM_OBJECTS] = new_objects
            changed = True
    if changed:
        for i in range(stats.shape[0]):
            for j in range(stats.shape[1]):
                stats[i, j, 0] = 0.0
                stats[i, j, 1] = 0.0


# --- host side ----------------------------------------------------------------------------
def accumulate_episode_stats(
    *, count_mask: wp.array, success: wp.array, num_objects: wp.array, num_handovers: wp.array, stats: wp.array
):
    """Add the episodes flagged in ``count_mask`` to ``stats``; call before new episodes overwrite
    ``num_objects``/``num_handovers``."""
    wp.launch(accumulate_episode_stats_kernel, dim=count_mask.shape[0], device=stats.device,
              inputs=[count_mask, success, num_objects, num_handovers], outputs=[stats])


def advance_curriculum(*, rules: CurriculumRules, stats: wp.array, curriculum: wp.array):
    """Apply the success rules once: at most one value advances, and its statistics window restarts."""
    wp.launch(advance_curriculum_kernel, dim=1, device=stats.device, inputs=[rules], outputs=[curriculum, stats])
