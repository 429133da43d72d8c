"""The object-count curriculum on the env's own episode distribution.

Episodes come from the reset kernel (``kernels.reset``, 256 worlds per reset, default task, opposite-goal
probability 0.8, gap 0.30) at the count the curriculum holds; their (blocks, handovers) go through the
env's own statistics and rule (``kernels.curriculum.accumulate_episode_stats``,
``kernels.curriculum.apply_curriculum_rules``) after every batch: each batch decides as one cohort.
Gap and opposite-goal probability sit at their finals, so only the count rule can fire.

- A perfect policy (every episode a success) climbs from 2 to 8 blocks, each value within one batch
  (256 episodes) near a whole count and two at x.5. The reference's rule (empty handover bins as rate 0) cannot: from 6 blocks on the
  0-handover bin stays (nearly) empty at opposite-goal 0.8 (P = 0.2^n), so its mean stays <= 2/3.
- A policy that fails every handover episode stays where it starts, over 10,240 episodes.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import warp as wp

import kernels.curriculum as cur
from bimanual_newton.config import CurriculumConfig
from bimanual_newton.curriculum import curriculum_rules

from .test_reset_curriculum import K, N, SCENE, Harness

GAP, OPPOSITE = 0.30, 0.8
WINDOW_BATCHES = 4
"""An ordinary window: 4 resets of 256 worlds (1,024 episodes) per curriculum value."""
FAIL_BATCHES = 40
"""10,240 episodes of the failing policy per starting count."""


@pytest.fixture(scope="module")
def harness():
    from scenes.scene import build_scene

    return Harness(build_scene(N, SCENE, device="cpu"))


def perfect(n: np.ndarray, h: np.ndarray) -> np.ndarray:
    return np.ones_like(n)


def fails_handovers(n: np.ndarray, h: np.ndarray) -> np.ndarray:
    return (h == 0).astype(np.int32)


def feed(harness, config: CurriculumConfig, count: float, policy, batches: int, seed: int) -> list[tuple[float, int]]:
    """Reset all worlds ``batches`` times at the curriculum's current count; after each batch its episodes
    enter the statistics (success by ``policy``) and the rules run. Returns the (count, batches it held)
    of every value visited."""
    curriculum = wp.array([GAP, OPPOSITE, count], dtype=wp.float32, device="cpu")
    stats = wp.zeros((K + 1, K + 1, 2), dtype=wp.float32, device="cpu")
    rules = curriculum_rules(config)
    arr = lambda v: wp.array(v.astype(np.int32), dtype=wp.int32, device="cpu")  # noqa: E731
    visited = [(count, 0)]
    for b in range(batches):
        value = float(curriculum.numpy()[2])
        r = harness.reset(curriculum=(GAP, OPPOSITE, value), seed=seed * 1000 + b)
        n, h = r["num_objects"], r["num_handovers"]
        cur.accumulate_episode_stats(count_mask=arr(np.ones(N)), success=arr(policy(n, h)), num_objects=arr(n),
                                     num_handovers=arr(h), stats=stats)
        cur.apply_curriculum_rules(rules=rules, stats=stats, curriculum=curriculum)
        visited[-1] = (visited[-1][0], visited[-1][1] + 1)
        new = float(curriculum.numpy()[2])
        if new != value:
            visited.append((new, 0))
        if new >= config.objects_final:
            break
    return visited


def climb(harness, config: CurriculumConfig) -> list[tuple[float, int]]:
    """A perfect policy from 2 blocks; each value gets at most WINDOW_BATCHES batches."""
    visited = [(2.0, 0)]
    while visited[-1][0] < config.objects_final:
        count = visited[-1][0]
        step = feed(harness, config, count, perfect, WINDOW_BATCHES, seed=int(round(count * 1000)))
        visited[-1:] = step
        if len(step) == 1:  # the window ran out at this value: stalled
            break
    return visited


def test_a_perfect_policy_climbs_to_8_blocks_in_ordinary_windows(harness):
    config = CurriculumConfig()
    visited = climb(harness, config)
    assert visited[-1][0] == pytest.approx(config.objects_final), f"stalled: (count, batches) {visited}"
    floors = {math.floor(c + 1e-4) for c, _ in visited}
    assert {2, 3, 4, 5, 6, 7, 8} <= floors, visited
    # Near a whole count nearly every episode sits at the gate: one batch (256 >= min_episodes) passes
    # it; at x.5 about half do, and two batches pass it.
    for c, batches in visited[:-1]:
        assert batches <= (1 if c - math.floor(c + 1e-4) < 0.1 else 2), visited


@pytest.mark.parametrize("start", [2.0, 3.0, 6.0, 7.0])
def test_a_policy_failing_every_handover_stays_at_the_gate(harness, start):
    visited = feed(harness, CurriculumConfig(), start, fails_handovers, FAIL_BATCHES, seed=int(start) + 7)
    assert visited == [(start, FAIL_BATCHES)], visited

