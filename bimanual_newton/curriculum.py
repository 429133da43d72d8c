"""The curricula's configuration on the device: initial values and the advance rules."""

from __future__ import annotations

import warp as wp

from kernels.curriculum import (
    CURRICULUM_GAP, CURRICULUM_NAMES, CURRICULUM_OBJECTS, CURRICULUM_OPPOSITE, CurriculumRules, advance_curriculum,
)

from .config import GAP_RULES, OBJECTS_RULES, CurriculumConfig


def initial_curriculum(config: CurriculumConfig, device=None) -> wp.array:
    """(3,) float32 curriculum values at the start (slots ``kernels.curriculum.CURRICULUM_*``)."""
    values = [0.0] * len(CURRICULUM_NAMES)
    values[CURRICULUM_GAP] = config.gap_initial
    values[CURRICULUM_OPPOSITE] = config.opposite_initial
    values[CURRICULUM_OBJECTS] = config.objects_initial
    return wp.array(values, dtype=wp.float32, device=device)


def curriculum_rules(config: CurriculumConfig) -> CurriculumRules:
    """The advance rules of ``config`` as the kernel's struct."""
    r = CurriculumRules()
    r.gap_step, r.gap_final, r.gap_threshold = config.gap_step, config.gap_final, config.gap_threshold
    r.opposite_step, r.opposite_final = config.opposite_step, config.opposite_final
    r.opposite_threshold = config.opposite_threshold
    r.objects_first_step, r.objects_first_threshold = config.objects_first_step, config.objects_first_threshold
    r.objects_step, r.objects_final = config.objects_step, config.objects_final
    r.objects_max_handovers = -1 if config.objects_max_handovers is None else config.objects_max_handovers
    r.objects_rule = OBJECTS_RULES.index(config.objects_rule)
    r.objects_bin_episodes = float(config.objects_bin_episodes)
    r.objects_threshold = config.objects_threshold
    r.gap_rule = GAP_RULES.index(config.gap_rule)
    r.objects_next_min_episodes = float(config.objects_next_min_episodes)
    r.objects_next_threshold = config.objects_next_threshold
    r.min_episodes = float(config.min_episodes)
    r.cohort_steps = float(config.cohort_steps)
    r.cohort_episodes = float(config.cohort_episodes)
    r.cohort_max_steps = float(config.cohort_max_steps)
    return r


def curriculum_dict(values) -> dict[str, float]:
    """{slot name: value} of a (3,) sequence of curriculum values."""
    return {name: float(values[i]) for i, name in enumerate(CURRICULUM_NAMES)}


def advance_curricula(config: CurriculumConfig, *, rules: CurriculumRules, stats: wp.array, curriculum: wp.array,
                      pacing: wp.array):
    """One step of the cohort pacing and the success rules (``mode="success"``); ``mode="fixed"``
    holds every value."""
    if config.mode == "success":
        advance_curriculum(rules=rules, stats=stats, curriculum=curriculum, pacing=pacing)
