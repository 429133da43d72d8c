"""Success-driven curricula on the device: cohorts of episodes, their statistics and the advance rules.

A rule decides on a *cohort*: the episodes begun in a window that opens right after the last
decision and stays open for at least ``cohort_steps`` env steps and until ``cohort_episodes``
episodes at floor(count) blocks (and, at a fractional count, ``objects_next_min_episodes`` of the
larger count) have begun, or for ``cohort_max_steps``. The decision waits until every one of them has ended, so short successes ending
first bias nothing, and episodes begun before a change are never read. Episodes that start with
every block at its goal are not admitted (their success is chance). The pacing is in env steps,
so it does not change with the world count once a window admits ``cohort_episodes`` within
``cohort_steps`` steps (fewer worlds: longer windows).

``stats[n, h, 0]`` sums the successes and ``stats[n, h, 1]`` counts the ended cohort episodes
with ``n`` objects and ``h`` handovers. At a reset :func:`admit_episodes` tags the new episodes
of an open window; as they end :func:`count_cohort_episodes` adds them to ``stats``; once per step
one thread (:func:`advance_curriculum`) closes the window or, when the cohort is complete, applies
at most one rule (:func:`apply_curriculum_rules`, order: opposite, gap, count), then zeroes
``stats`` and opens the next window. Nothing leaves the device, so all run inside the env's CUDA graph.

``curriculum`` (3,) float32, slots ``CURRICULUM_GAP`` (table gap [m]), ``CURRICULUM_OPPOSITE``
(opposite-goal probability) and ``CURRICULUM_OBJECTS`` (object count; its fractional part is
the chance of one more object).

``pacing`` (``PACING_SIZE``,) float32, the cohort's state (slots ``PACING_*``).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from scenes.layout import CURRICULUM_SLOTS, OBJECT_COUNT_EPS, PACING, PACING_COUNTED, PACING_SLOTS

from .task import BlockGoals

CURRICULUM_NAMES = CURRICULUM_SLOTS
"""Name of each curriculum slot (index = slot)."""
CURRICULUM_GAP = wp.constant(CURRICULUM_SLOTS.index("table_gap"))
CURRICULUM_OPPOSITE = wp.constant(CURRICULUM_SLOTS.index("opposite_goal_prob"))
CURRICULUM_OBJECTS = wp.constant(CURRICULUM_SLOTS.index("object_count"))

PACING_NAMES = PACING_SLOTS
PACING_SIZE = len(PACING_SLOTS)
PACING_HOLD = wp.constant(PACING["hold"])  # 1: no window closes and no rule fires (evaluation, demo collection)
PACING_OPEN = wp.constant(PACING["open"])  # 1: new episodes join the cohort
PACING_STEPS = wp.constant(PACING["steps"])  # env steps since the window opened
PACING_ADMITTED = wp.constant(PACING["admitted"])  # episodes in the cohort
PACING_LARGER = wp.constant(PACING["larger"])  # of those, with more blocks than floor(object count)
PACING_ENDED = wp.constant(PACING["ended"])  # of those, ended (counted in ``stats``)
PACING_DECISIONS = wp.constant(PACING["decisions"])  # decisions made (a rule fired or not)
PACING_CHANGES = wp.constant(PACING["changes"])  # decisions that changed a value
PACING_COUNTS = tuple(PACING[name] for name in PACING_COUNTED)
"""Slots that count this process's episodes (summed over ranks); the others are the rule's state."""

COUNT_EPS = OBJECT_COUNT_EPS
LARGER_MIN_FRACTION = 0.05
"""A count's fractional part below this is whole for the gate of the larger count (the 0.501 steps
leave 3.002, 4.004, ...: 1 episode in 500 with another block is no cohort to wait for)."""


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


@wp.kernel
def admit_episodes_kernel(
    reset_mask: wp.array[wp.int32],  # (N,) 1: this world begins an episode now
    joint_q: wp.array[wp.float32],
    object_q_start: wp.array2d[wp.int32],  # (N, K)
    blocks: BlockGoals,  # of the new episode
    success_distance: float,
    curriculum: wp.array[wp.float32],
    # outputs
    in_cohort: wp.array[wp.int32],  # (N,) 1: the running episode belongs to the cohort
    pacing: wp.array[wp.float32],
):
    """One thread per world: a beginning episode joins an open window's cohort, unless every block
    already starts at its goal (a success by chance)."""
    w = wp.tid()
    if reset_mask[w] == 0:
        return
    at_goal = bool(True)
    for k in range(object_q_start.shape[1]):
        if blocks.object_active[w, k] != 0:
            q0 = object_q_start[w, k]
            p = wp.vec3(joint_q[q0 + 0], joint_q[q0 + 1], joint_q[q0 + 2])
            if wp.length(p - blocks.goals[w, k]) > success_distance:
                at_goal = False
    joins = pacing[PACING_OPEN] != 0.0 and pacing[PACING_HOLD] == 0.0 and not at_goal
    in_cohort[w] = wp.where(joins, 1, 0)
    if joins:
        wp.atomic_add(pacing, PACING_ADMITTED, 1.0)
        whole = int(wp.floor(curriculum[CURRICULUM_OBJECTS] + COUNT_EPS))
        if blocks.num_objects[w] > whole:
            wp.atomic_add(pacing, PACING_LARGER, 1.0)


@wp.kernel
def count_cohort_episodes_kernel(
    done: wp.array[wp.int32],  # (N,) 1: this world's episode ended this step
    count_mask: wp.array[wp.int32],  # (N,) 1: ... and counts (finite, not cut short by hand)
    success: wp.array(dtype=Any),  # (N,) bool, int32 or float32
    num_objects: wp.array[wp.int32],  # (N,) of the finished episode
    num_handovers: wp.array[wp.int32],  # (N,) of the finished episode
    # outputs
    in_cohort: wp.array[wp.int32],  # (N,) read, cleared as the episode ends
    stats: wp.array3d[wp.float32],
    pacing: wp.array[wp.float32],
):
    """One thread per world: a finished cohort episode adds to ``stats`` and ``PACING_ENDED``; one
    that ends without counting leaves the cohort (``PACING_ADMITTED`` - 1)."""
    w = wp.tid()
    if in_cohort[w] == 0 or done[w] == 0:
        return
    in_cohort[w] = 0
    if count_mask[w] == 0:
        wp.atomic_add(pacing, PACING_ADMITTED, -1.0)
        return
    n = wp.clamp(num_objects[w], 0, stats.shape[0] - 1)
    h = wp.clamp(num_handovers[w], 0, stats.shape[1] - 1)
    wp.atomic_add(stats, n, h, 0, as_float(success[w]))
    wp.atomic_add(stats, n, h, 1, 1.0)
    wp.atomic_add(pacing, PACING_ENDED, 1.0)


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


GAP_NHO = wp.constant(0)
"""``CurriculumRules.gap_rule`` from 2 blocks: the 2-block, 1-handover bin (the reference's nho stage)."""
GAP_2HO = wp.constant(1)
"""``CurriculumRules.gap_rule`` from 2 blocks: every 2-block handover episode (the reference's 2ho stage;
codes in the order of ``bimanual_newton.config.GAP_RULES``)."""


@wp.struct
class CurriculumRules:
    """Step, final value and success threshold of each rule, and the cohort's size; built from
    ``CurriculumConfig``."""

    gap_step: float
    gap_final: float
    gap_threshold: float
    gap_rule: int  # GAP_NHO or GAP_2HO (from 2 blocks; below 2 the 1-block handover bin)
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
    objects_next_min_episodes: float  # at a fractional count: episodes of the larger count a cohort needs
    objects_next_threshold: float  # ... and their mean success must exceed this x the fractional part
    min_episodes: float  # episodes a rule's statistic needs
    cohort_steps: float  # env steps a window stays open at least
    cohort_episodes: float  # episodes a cohort admits at least
    cohort_max_steps: float  # a window closes by then even without objects_next_min_episodes


@wp.func
def bin_weight(r: CurriculumRules, episodes: float) -> float:
    """Weight of a handover bin holding ``episodes`` in the count rule's mean (see ``objects_rule``)."""
    if r.objects_rule == OBJECTS_REFERENCE:
        return 1.0  # the reference's: every bin alike, an empty one too (as rate 0)
    # Frequent bins weigh alike (local and handover tasks as one), rare ones as the few episodes they
    # hold, empty ones not at all: no bin that the opposite-goal rate leaves (nearly) empty can stall it.
    return wp.min(episodes, r.objects_bin_episodes)


@wp.func
def whole_objects(objects: float) -> int:
    """floor of the object count (2.00001 counts as 2)."""
    return int(wp.floor(objects + COUNT_EPS))


@wp.func
def count_success(r: CurriculumRules, n: int, stats: wp.array3d[wp.float32]) -> wp.vec2:
    """(mean success over the handover bins at ``n`` blocks weighted by ``objects_rule``, their
    episodes); handover counts 0..min(n, ``objects_max_handovers``)."""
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
    return wp.vec2(rate_sum / wp.max(weights, 1.0e-6), episodes)


@wp.func
def larger_count_ready(r: CurriculumRules, objects: float, stats: wp.array3d[wp.float32]) -> bool:
    """At a fractional count n + f (f > 0) the (n + 1)-block episodes of the cohort must number
    ``objects_next_min_episodes`` and succeed more often than ``objects_next_threshold`` x f, so the
    count climbs only as fast as the policy follows it; a whole count (f < ``LARGER_MIN_FRACTION``)
    needs nothing, and neither does
    any count with ``objects_next_min_episodes`` 0 (the gate off)."""
    n = whole_objects(objects)
    fraction = objects - float(n)
    if r.objects_next_min_episodes <= 0.0 or fraction < LARGER_MIN_FRACTION or n + 1 > stats.shape[0] - 1:
        return True
    larger = count_success(r, n + 1, stats)
    return larger[1] >= r.objects_next_min_episodes and larger[0] > r.objects_next_threshold * fraction + RATE_EPS


@wp.func
def advance_objects(r: CurriculumRules, objects: float, stats: wp.array3d[wp.float32]) -> float:
    """The new object count (``objects`` when no rule fires); see ``CurriculumConfig.objects_first_step``,
    ``objects_rule`` and :func:`larger_count_ready`."""
    K = stats.shape[0] - 1
    if not larger_count_ready(r, objects, stats):
        return objects
    if objects < 2.0 - COUNT_EPS and K >= 1 and stats.shape[1] > 1:
        final = wp.min(2.0, r.objects_final)
        if rule_fires(stats[1, 1, 0], stats[1, 1, 1], r.min_episodes, r.objects_first_threshold, objects, final):
            return wp.min(objects + r.objects_first_step, final)
        return objects
    # The gate is the floor of the count (at 2.501, the 2-block episodes decide), as the reference's.
    n = wp.clamp(whole_objects(objects), 0, K)
    mean = count_success(r, n, stats)
    if rule_fires(mean[0], 1.0, 1.0, r.objects_threshold, objects, r.objects_final) and mean[1] >= r.min_episodes:
        return wp.min(objects + r.objects_step, r.objects_final)
    return objects


@wp.func
def gap_statistic(r: CurriculumRules, objects: float, stats: wp.array3d[wp.float32]) -> wp.vec2:
    """(successes, episodes) the gap rule reads: below 2 blocks the 1-block handover bin (the
    reference's 1ho stage); from 2 the 2-block, 1-handover bin (``GAP_NHO``) or every 2-block
    handover episode (``GAP_2HO``)."""
    if whole_objects(objects) < 2 or stats.shape[0] < 3:
        return wp.vec2(stats[1, 1, 0], stats[1, 1, 1])
    if r.gap_rule == GAP_2HO:
        successes = float(0.0)
        episodes = float(0.0)
        for h in range(1, wp.min(3, stats.shape[1])):
            successes += stats[2, h, 0]
            episodes += stats[2, h, 1]
        return wp.vec2(successes, episodes)
    return wp.vec2(stats[2, 1, 0], stats[2, 1, 1])


@wp.func
def apply_rules(r: CurriculumRules, curriculum: wp.array[wp.float32], stats: wp.array3d[wp.float32]) -> bool:
    """Apply at most one rule, the first that fires of opposite, gap, count; True when a value changed.

    Opposite-goal probability += step when 1-object, 0-handover success > its threshold; gap +=
    step on :func:`gap_statistic`; object count by :func:`advance_objects`. "Success > threshold"
    means the rate exceeds it by more than ``RATE_EPS``. Each rule needs ``min_episodes`` episodes
    in its statistic; values are clamped to their final values, and a value at its final value never fires.
    """
    gap = curriculum[CURRICULUM_GAP]
    opposite = curriculum[CURRICULUM_OPPOSITE]
    objects = curriculum[CURRICULUM_OBJECTS]
    gap_stat = gap_statistic(r, objects, stats)
    if rule_fires(stats[1, 0, 0], stats[1, 0, 1], r.min_episodes, r.opposite_threshold, opposite, r.opposite_final):
        curriculum[CURRICULUM_OPPOSITE] = wp.min(opposite + r.opposite_step, r.opposite_final)
        return True
    if rule_fires(gap_stat[0], gap_stat[1], r.min_episodes, r.gap_threshold, gap, r.gap_final):
        curriculum[CURRICULUM_GAP] = wp.min(gap + r.gap_step, r.gap_final)
        return True
    new_objects = advance_objects(r, objects, stats)
    if new_objects != objects:
        curriculum[CURRICULUM_OBJECTS] = new_objects
        return True
    return False


@wp.func
def zero_stats(stats: wp.array3d[wp.float32]):
    for i in range(stats.shape[0]):
        for j in range(stats.shape[1]):
            stats[i, j, 0] = 0.0
            stats[i, j, 1] = 0.0


@wp.kernel
def apply_curriculum_rules_kernel(
    r: CurriculumRules,
    # outputs
    curriculum: wp.array[wp.float32],  # (3,) CURRICULUM_* slots
    stats: wp.array3d[wp.float32],  # (K+1, K+1, 2) read; zeroed after a change
):
    """One thread: :func:`apply_rules` on ``stats`` now; zeroes them when a value changed."""
    if apply_rules(r, curriculum, stats):
        zero_stats(stats)


@wp.kernel
def advance_curriculum_kernel(
    r: CurriculumRules,
    # outputs
    curriculum: wp.array[wp.float32],  # (3,) CURRICULUM_* slots
    stats: wp.array3d[wp.float32],  # (K+1, K+1, 2) the cohort's; zeroed at each decision
    pacing: wp.array[wp.float32],  # (PACING_SIZE,)
):
    """One thread, once per env step: count the step; close an open window once it has run
    ``cohort_steps`` steps and admitted ``cohort_episodes`` episodes at floor(count) blocks (at a fractional count also
    ``objects_next_min_episodes`` of the larger count, or ``cohort_max_steps`` steps have passed);
    once every episode of a closed window has ended, decide (:func:`apply_rules`), then zero the
    statistics and open the next window."""
    if pacing[PACING_HOLD] != 0.0:
        return
    steps = pacing[PACING_STEPS] + 1.0
    pacing[PACING_STEPS] = steps
    if pacing[PACING_OPEN] != 0.0:
        objects = curriculum[CURRICULUM_OBJECTS]
        fractional = objects - float(whole_objects(objects)) >= LARGER_MIN_FRACTION and objects < r.objects_final
        larger_short = fractional and pacing[PACING_LARGER] < r.objects_next_min_episodes
        at_whole = pacing[PACING_ADMITTED] - pacing[PACING_LARGER]  # the count rule's own bins need them
        if steps >= r.cohort_max_steps or (steps >= r.cohort_steps and at_whole >= r.cohort_episodes
                                           and not larger_short):
            pacing[PACING_OPEN] = 0.0
        return
    if pacing[PACING_ENDED] < pacing[PACING_ADMITTED]:
        return
    if apply_rules(r, curriculum, stats):
        pacing[PACING_CHANGES] = pacing[PACING_CHANGES] + 1.0
    pacing[PACING_DECISIONS] = pacing[PACING_DECISIONS] + 1.0
    zero_stats(stats)
    pacing[PACING_OPEN] = 1.0
    pacing[PACING_STEPS] = 0.0
    pacing[PACING_ADMITTED] = 0.0
    pacing[PACING_LARGER] = 0.0
    pacing[PACING_ENDED] = 0.0


# --- host side ----------------------------------------------------------------------------
def accumulate_episode_stats(
    *, count_mask: wp.array, success: wp.array, num_objects: wp.array, num_handovers: wp.array, stats: wp.array
):
    """Add the episodes flagged in ``count_mask`` to ``stats``; call before new episodes overwrite
    ``num_objects``/``num_handovers``."""
    wp.launch(accumulate_episode_stats_kernel, dim=count_mask.shape[0], device=stats.device,
              inputs=[count_mask, success, num_objects, num_handovers], outputs=[stats])


def admit_episodes(*, reset_mask: wp.array, joint_q: wp.array, object_q_start: wp.array, blocks: BlockGoals,
                   success_distance: float, curriculum: wp.array, in_cohort: wp.array, pacing: wp.array):
    """Tag the episodes that begin in ``reset_mask`` as the cohort's while its window is open."""
    wp.launch(admit_episodes_kernel, dim=reset_mask.shape[0], device=pacing.device,
              inputs=[reset_mask, joint_q, object_q_start, blocks, success_distance, curriculum],
              outputs=[in_cohort, pacing])


def count_cohort_episodes(*, done: wp.array, count_mask: wp.array, success: wp.array, num_objects: wp.array,
                          num_handovers: wp.array, in_cohort: wp.array, stats: wp.array, pacing: wp.array):
    """Add the cohort's episodes that ended this step to ``stats``; call before a reset overwrites
    ``num_objects``/``num_handovers``."""
    wp.launch(count_cohort_episodes_kernel, dim=done.shape[0], device=stats.device,
              inputs=[done, count_mask, success, num_objects, num_handovers], outputs=[in_cohort, stats, pacing])


def advance_curriculum(*, rules: CurriculumRules, stats: wp.array, curriculum: wp.array, pacing: wp.array):
    """One env step of the pacing: close the window, or decide on a complete cohort (at most one value
    advances) and open the next window."""
    wp.launch(advance_curriculum_kernel, dim=1, device=stats.device, inputs=[rules],
              outputs=[curriculum, stats, pacing])


def apply_curriculum_rules(*, rules: CurriculumRules, stats: wp.array, curriculum: wp.array):
    """Decide on ``stats`` now, whatever the pacing: at most one value advances, and ``stats`` are
    zeroed when one did."""
    wp.launch(apply_curriculum_rules_kernel, dim=1, device=stats.device, inputs=[rules], outputs=[curriculum, stats])


def opened_pacing(device=None) -> wp.array:
    """A fresh pacing state: a window open from now, nothing admitted."""
    values = [0.0] * PACING_SIZE
    values[PACING_OPEN] = 1.0
    return wp.array(values, dtype=wp.float32, device=device)
