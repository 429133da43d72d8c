"""The curricula's configuration on the device: initial values and the advance rules."""

from __future__ import annotations

import warp as wp

from kernels.curriculum import (
    CURRICULUM_GAP, CURRICULUM_NAMES, CURRICULUM_OBJECTS, CURRICULUM_OPPOSITE, CurriculumRules, advance_curriculum,
)

from kernels.structs import struct_from

from .config import GAP_RULES, OBJECTS_RULES, CurriculumConfig


def initial_curriculum(config: CurriculumConfig, device=None) -> wp.array:
    """(3,) float32 curriculum values at the start (slots ``kernels.curriculum.CURRICULUM_*``)."""
    values = [0.0] * len(CURRICULUM_NAMES)
    values[CURRICULUM_GAP] = config.gap_initial
    values[CURRICULUM_OPPOSITE] = config.opposite_initial
    values[CURRICULUM_OBJECTS] = config.objects_initial
    return wp.array(values, dtype=wp.float32, device=device)


def curriculum_rules(config: CurriculumConfig) -> CurriculumRules:
    """The advance rules of ``config`` as the kernel's struct: its same-named fields, the rule names as
    their codes and the episode counts as floats (the statistics' type)."""
    counts = ("objects_bin_episodes", "objects_next_min_episodes", "min_episodes", "cohort_steps", "cohort_episodes",
              "cohort_max_steps")
    return struct_from(CurriculumRules, config, **{name: float(getattr(config, name)) for name in counts},
                       objects_max_handovers=-1 if config.objects_max_handovers is None else config.objects_max_handovers,
                       objects_rule=OBJECTS_RULES.index(config.objects_rule), gap_rule=GAP_RULES.index(config.gap_rule))


def curriculum_dict(values) -> dict[str, float]:
    """{slot name: value} of a (3,) sequence of curriculum values."""
    return {name: float(values[i]) for i, name in enumerate(CURRICULUM_NAMES)}


def advance_curricula(config: CurriculumConfig, *, rules: CurriculumRules, stats: wp.array, curriculum: wp.array,
                      pacing: wp.array):
    """One step of the cohort pacing and the success rules (``mode="success"``); ``mode="fixed"``
    holds every value."""
    if config.mode == "success":
        advance_curriculum(rules=rules, stats=stats, curriculum=curriculum, pacing=pacing)
