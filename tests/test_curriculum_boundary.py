"""Curriculum rules at their boundaries: "success exceeds the threshold" is strict, and a statistic
needs ``min_episodes`` episodes (inclusive). Each rule is tried on its own statistic:

- opposite-goal probability: 1-object, 0-handover episodes, ``opposite_threshold``;
- table gap: 2-object, 1-handover episodes, ``gap_threshold``;
- object count: episodes with floor(object count) = 3 objects, over handover counts 0-2,
  ``objects_threshold`` (each bin weighs as its episodes up to 20: alike over 200 episodes, pooled over 16).

Two configurations: the defaults (0.7 / 0.3 / 0.7 over 200 episodes: 140 / 60 / 140 successes sit
exactly on the threshold) and distinct binary-exact thresholds (0.75 / 0.25 / 0.625 over 16
episodes: 12 / 4 / 10), so a rule reading another rule's threshold fails too.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

import kernels.curriculum as cur
from bimanual_newton.config import CurriculumConfig
from bimanual_newton.curriculum import curriculum_rules

K = 8
START = np.array([0.10, 0.2, 3.0], np.float32)  # gap, opposite-goal probability, object count (3 blocks)
SLOT = {"gap": 0, "opposite": 1, "objects": 2}
BINS = {"opposite": [(1, 0)], "gap": [(2, 1)], "objects": [(3, 0), (3, 1), (3, 2)]}
"""(objects, handovers) bins each rule reads; the objects rule sums its successes over all three."""

DEFAULT = CurriculumConfig()
EXACT = CurriculumConfig(opposite_threshold=0.75, gap_threshold=0.25, objects_threshold=0.625, min_episodes=16,
                         objects_next_min_episodes=0)
"""``objects_next_min_episodes=0``: the floor rule alone (the larger count's gate: test_curriculum_pacing.py)."""


def advance(config: CurriculumConfig, stats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = wp.array(START, dtype=wp.float32, device="cpu")
    s = wp.array(stats.astype(np.float32), dtype=wp.float32, device="cpu")
    cur.apply_curriculum_rules(rules=curriculum_rules(config), stats=s, curriculum=c)
    return c.numpy(), s.numpy()


def rule_stats(rule: str, successes: int, episodes: int) -> np.ndarray:
    """``successes`` of ``episodes`` spread over the rule's bins (first bins take the remainders)."""
    stats = np.zeros((K + 1, K + 1, 2), np.float32)
    bins = BINS[rule]
    for i, (n, h) in enumerate(bins):
        stats[n, h, 0] = successes // len(bins) + (i < successes % len(bins))
        stats[n, h, 1] = episodes // len(bins) + (i < episodes % len(bins))
    assert stats[..., 0].sum() == successes and stats[..., 1].sum() == episodes
    return stats


def threshold(config: CurriculumConfig, rule: str) -> float:
    return getattr(config, f"{rule}_threshold")


def step(config: CurriculumConfig, rule: str) -> float:
    return getattr(config, f"{rule}_step")


@pytest.mark.parametrize("config", [DEFAULT, EXACT], ids=["default", "exact"])
@pytest.mark.parametrize("rule", ["opposite", "gap", "objects"])
def test_success_exactly_at_the_threshold_does_not_advance(rule, config):
    episodes = config.min_episodes
    at = threshold(config, rule) * episodes
    assert abs(at - round(at)) < 1e-9, "the boundary must be a whole number of successes"
    stats = rule_stats(rule, int(round(at)), episodes)
    c, s = advance(config, stats)
    assert np.array_equal(c, START), (rule, c)
    assert np.array_equal(s, stats)  # the window goes on


@pytest.mark.parametrize("config", [DEFAULT, EXACT], ids=["default", "exact"])
@pytest.mark.parametrize("rule", ["opposite", "gap", "objects"])
def test_one_success_above_the_threshold_advances_that_rule_only(rule, config):
    episodes = config.min_episodes
    stats = rule_stats(rule, int(round(threshold(config, rule) * episodes)) + 1, episodes)
    c, s = advance(config, stats)
    expected = START.copy()
    expected[SLOT[rule]] += step(config, rule)
    np.testing.assert_allclose(c, expected, atol=1e-6)
    assert (s == 0).all()  # a change starts a new window


@pytest.mark.parametrize("rule", ["opposite", "gap", "objects"])
def test_min_episodes_is_inclusive(rule):
    """All episodes successful: min_episodes episodes advance, one fewer does not."""
    config = EXACT
    n = config.min_episodes
    c, _ = advance(config, rule_stats(rule, n, n))
    assert c[SLOT[rule]] == pytest.approx(START[SLOT[rule]] + step(config, rule))
    c, _ = advance(config, rule_stats(rule, n - 1, n - 1))
    assert np.array_equal(c, START)


def count_curriculum(count: float) -> wp.array:
    """Gap and opposite-goal probability at their finals: only the object rule can fire."""
    return wp.array(np.array([DEFAULT.gap_final, DEFAULT.opposite_final, count], np.float32), dtype=wp.float32,
                    device="cpu")


def advance_count(count: float, stats: np.ndarray) -> float:
    c = count_curriculum(count)
    cur.apply_curriculum_rules(rules=curriculum_rules(EXACT), stats=wp.array(stats, dtype=wp.float32, device="cpu"),
                           curriculum=c)
    return float(c.numpy()[SLOT["objects"]])


def count_stats(n: int, handovers=(0, 1, 2), episodes: int = EXACT.min_episodes) -> np.ndarray:
    """Every episode of ``n`` blocks with the given handover counts succeeded; nothing else ran."""
    stats = np.zeros((K + 1, K + 1, 2), np.float32)
    for h in handovers:
        stats[n, h] = episodes, episodes
    return stats


@pytest.mark.parametrize("count, gate", [(2.0, 2), (2.501, 2), (3.002, 3)])
def test_the_object_count_rule_reads_the_floor_of_the_count(count, gate):
    """All episodes at n = floor(count) blocks succeed: the count steps by objects_step. The same
    statistics one block higher (round() at 2.501 would read 3 blocks) leave it alone."""
    assert advance_count(count, count_stats(gate)) == pytest.approx(count + EXACT.objects_step, abs=1e-5)
    assert advance_count(count, count_stats(gate + 1)) == pytest.approx(count, abs=1e-6)


@pytest.mark.parametrize("count", [2.0, 2.501, 3.002])
def test_the_reference_rule_counts_an_empty_handover_bin_as_rate_0(count):
    """``objects_rule="reference"``: handover counts 0 and 1 all succeed, no 2-handover episode ran: the
    mean is 2/3 < 0.7 (default threshold), so the count stays; with the 2-handover bin filled as well it steps."""
    n = int(np.floor(count + 1e-4))
    config = CurriculumConfig(min_episodes=EXACT.min_episodes, objects_rule="reference", objects_max_handovers=2,
                              objects_next_min_episodes=0)
    c = count_curriculum(count)
    cur.apply_curriculum_rules(rules=curriculum_rules(config), curriculum=c,
                           stats=wp.array(count_stats(n, handovers=(0, 1)), dtype=wp.float32, device="cpu"))
    assert float(c.numpy()[2]) == pytest.approx(count, abs=1e-6)
    cur.apply_curriculum_rules(rules=curriculum_rules(config), curriculum=c,
                           stats=wp.array(count_stats(n), dtype=wp.float32, device="cpu"))
    assert float(c.numpy()[2]) == pytest.approx(count + config.objects_step, abs=1e-5)


@pytest.mark.parametrize("count", [2.0, 2.501, 3.002])
def test_the_capped_rule_skips_an_empty_handover_bin(count):
    """The default rule (``objects_rule="capped"``): the same statistics step the count at once, an
    empty bin weighing nothing."""
    n = int(np.floor(count + 1e-4))
    config = CurriculumConfig(min_episodes=EXACT.min_episodes, objects_next_min_episodes=0)
    c = count_curriculum(count)
    cur.apply_curriculum_rules(rules=curriculum_rules(config), curriculum=c,
                           stats=wp.array(count_stats(n, handovers=(0, 1)), dtype=wp.float32, device="cpu"))
    assert float(c.numpy()[2]) == pytest.approx(count + config.objects_step, abs=1e-5)
