"""The curricula's pacing on streams of episodes fed through the env's own rule kernels
(``kernels.curriculum``: admission at a reset, counting at an end, the one-thread advance).

A :class:`Fleet` stands in for the env's worlds: each world runs episodes whose block count,
handover count, start-at-goal, success and length are drawn from the curricula (read back from
the device each step) and a scripted policy; the kernels decide as they do inside the env's step.
Success episodes last 20-40 steps, failures the time limit (100 steps per block), as in the sim.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import warp as wp

import kernels.curriculum as cur
from bimanual_newton.config import CurriculumConfig
from bimanual_newton.curriculum import curriculum_rules, initial_curriculum
from kernels.task import BlockGoals

K = 8
STEPS_PER_OBJECT = 100


def perfect_at_one(n, h):
    return 1.0 if n == 1 else 0.0


def perfect_up_to_three(n, h):
    return 1.0 if n <= 3 else 0.0


def handovers_fail(n, h):
    return 1.0 if h == 0 else 0.0


class Fleet:
    """``worlds`` worlds of episodes drawn from the device curricula, through the env's kernels."""

    def __init__(self, worlds: int, policy, config: CurriculumConfig | None = None, seed: int = 0,
                 start_at_goal: float = 0.0, start=None):
        self.config = config or CurriculumConfig()
        self.rules = curriculum_rules(self.config)
        self.policy, self.start_at_goal, self.n = policy, start_at_goal, worlds
        self.rng = np.random.default_rng(seed)
        dev = "cpu"
        self.curriculum = initial_curriculum(self.config, device=dev)
        if start is not None:
            self.curriculum.assign(np.asarray(start, np.float32))
        self.stats = wp.zeros((K + 1, K + 1, 2), dtype=wp.float32, device=dev)
        self.pacing = cur.opened_pacing(dev)
        self.in_cohort = wp.zeros(worlds, dtype=wp.int32, device=dev)
        self.object_q_start = wp.array((np.arange(worlds * K, dtype=np.int32) * 7).reshape(worlds, K), device=dev)
        self.joint_q = np.zeros(worlds * K * 7, np.float32)
        self.goals = np.zeros((worlds, K, 3), np.float32)
        self.active = np.zeros((worlds, K), np.int32)
        self.num_objects = np.zeros(worlds, np.int32)
        self.num_handovers = np.zeros(worlds, np.int32)
        self.success = np.zeros(worlds, bool)
        self.remaining = np.zeros(worlds, np.int32)
        self.decisions: list[int] = []  # the step of each decision
        self.history: list[np.ndarray] = []  # the curriculum after each step
        self.step_count = 0
        self._begin(np.ones(worlds, bool))

    def _begin(self, mask: np.ndarray):
        gap, opposite, objects = self.curriculum.numpy()
        whole = math.floor(objects + cur.COUNT_EPS)
        m = int(mask.sum())
        n = np.minimum(whole + (self.rng.random(m) < objects - whole), K).astype(np.int32)
        h = self.rng.binomial(n, opposite).astype(np.int32)
        at_goal = self.rng.random(m) < self.start_at_goal
        p = np.array([self.policy(a, b) for a, b in zip(n, h)])
        success = at_goal | (self.rng.random(m) < p)
        length = np.where(success, self.rng.integers(20, 41, m), STEPS_PER_OBJECT * n)
        idx = np.flatnonzero(mask)
        self.num_objects[idx], self.num_handovers[idx] = n, h
        self.success[idx], self.remaining[idx] = success, length
        self.active[idx] = np.arange(K)[None, :] < n[:, None]
        q = self.joint_q.reshape(self.n, K, 7)
        q[idx, :, :3] = np.where(at_goal[:, None, None], 0.0, 1.0)  # goals at the origin
        self.goals[idx] = 0.0
        arr = lambda x, dtype=wp.int32: wp.array(x, dtype=dtype, device="cpu")  # noqa: E731
        blocks = BlockGoals()
        blocks.object_active, blocks.goals = arr(self.active), arr(self.goals, wp.vec3)
        blocks.num_objects = arr(self.num_objects)
        cur.admit_episodes(reset_mask=arr(mask.astype(np.int32)), joint_q=arr(self.joint_q, wp.float32),
                           object_q_start=self.object_q_start, blocks=blocks, success_distance=0.05,
                           curriculum=self.curriculum, in_cohort=self.in_cohort, pacing=self.pacing)

    def step(self):
        self.remaining -= 1
        done = self.remaining <= 0
        arr = lambda x, dtype=wp.int32: wp.array(x, dtype=dtype, device="cpu")  # noqa: E731
        d = arr(done.astype(np.int32))
        cur.count_cohort_episodes(done=d, count_mask=d, success=arr(self.success, wp.bool),
                                  num_objects=arr(self.num_objects), num_handovers=arr(self.num_handovers),
                                  in_cohort=self.in_cohort, stats=self.stats, pacing=self.pacing)
        before = self.pacing.numpy()[cur.PACING_DECISIONS]
        cur.advance_curriculum(rules=self.rules, stats=self.stats, curriculum=self.curriculum, pacing=self.pacing)
        self.step_count += 1
        if self.pacing.numpy()[cur.PACING_DECISIONS] > before:
            self.decisions.append(self.step_count)
        if done.any():
            self._begin(done)
        self.history.append(self.curriculum.numpy().copy())

    def run(self, steps: int) -> Fleet:
        for _ in range(steps):
            self.step()
        return self


FINAL_GAP_OPPOSITE = (0.30, 0.8)


@pytest.mark.slow
def test_a_policy_failing_every_two_block_episode_keeps_the_count_below_two():
    """Perfect at 1 block, every 2-block episode fails: the count rises to 1.1 and stays there for
    2,000 steps (the 2-block bins of its cohorts never pass 0.7 x 0.1). Without the gate of the
    larger count the ten 1 -> 2 decisions fit in ~1,200 steps."""
    fleet = Fleet(1024, perfect_at_one, start=(*FINAL_GAP_OPPOSITE, 1.0)).run(2000)
    counts = np.array(fleet.history)[:, 2]
    assert counts.max() < 2.0 - 1e-3, counts.max()
    assert counts[-1] == pytest.approx(1.1, abs=1e-5)  # it did climb the first step
    assert len(fleet.decisions) >= 10  # decisions were made all along, none moved the count further


@pytest.mark.slow
def test_a_policy_good_at_two_and_three_blocks_climbs():
    """From the very start (gap 0.10, opposite 0.2, 1 block), perfect up to 3 blocks: every rule
    fires in turn, one per decision (opposite, gap, count), and the count passes 2 in 2,000 steps."""
    fleet = Fleet(1024, perfect_up_to_three).run(2000)
    history = np.array(fleet.history)
    assert history[-1, 0] == pytest.approx(0.30, abs=1e-5) and history[-1, 1] == pytest.approx(0.8, abs=1e-5)
    assert history[-1, 2] > 2.0, history[-1]
    changes = np.abs(np.diff(history, axis=0)) > 1e-6
    assert changes.sum(axis=1).max() == 1, "two values changed in one decision"
    # the gap reached its final value before the count left 1 (one rule per decision, gap first)
    first_count_step = int(np.argmax(history[:, 2] > 1.0 + 1e-5))
    assert history[first_count_step, 0] == pytest.approx(0.30, abs=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("policy", [perfect_at_one, handovers_fail], ids=["perfect", "local-only"])
def test_decisions_fall_on_the_same_steps_at_1024_and_4096_worlds(policy):
    """The same stream at 1024 and 4096 worlds: the first eight decisions within +-10 % of each other's
    step (a window of 10 steps admits >= 200 episodes at both sizes, and the cohort ends with its
    slowest episode). At 16 worlds a window needs ~13 episode ends per world to admit 200 episodes:
    its decisions come more than twice as late."""
    steps = 1000
    small, large = (Fleet(n, policy, seed=n).run(steps) for n in (1024, 4096))
    assert len(small.decisions) >= 8 and len(large.decisions) >= 8, (small.decisions, large.decisions)
    for a, b in zip(small.decisions[:8], large.decisions[:8]):
        assert abs(a - b) <= 0.1 * max(a, b), (small.decisions, large.decisions)
    tiny = Fleet(16, policy, seed=16).run(steps)
    assert not tiny.decisions or tiny.decisions[0] > 2 * small.decisions[0], (tiny.decisions, small.decisions)


def test_chance_successes_move_nothing():
    """Every episode fails except those that start with their block at its goal (90 % of them here):
    they never join a cohort, so no rule sees a success, however many there are."""
    fleet = Fleet(256, lambda n, h: 0.0, start_at_goal=0.9,
                  config=CurriculumConfig(cohort_episodes=20, min_episodes=10)).run(400)
    history = np.array(fleet.history)
    assert np.allclose(history, history[0]), "a chance success moved a curriculum"
    assert len(fleet.decisions) >= 2  # cohorts of the failing 10 % completed and were judged


def test_the_gap_advances_at_one_block_on_the_one_block_handover_bin():
    """One block, every episode succeeds: the first decisions raise the gap (1-block handovers pass
    0.3) before the count (which waits for the gap, one rule per decision)."""
    fleet = Fleet(512, perfect_at_one, start=(0.10, 0.8, 1.0)).run(300)
    history = np.array(fleet.history)
    assert history[-1, 0] > 0.10 + 1e-3, "the gap did not move at 1 block"
    assert np.allclose(history[history[:, 0] < 0.30 - 1e-5, 2], 1.0), "the count moved before the gap was final"


def test_a_decision_waits_for_every_episode_of_its_cohort():
    """A cohort whose failures last the time limit: no decision before its slowest episode ended,
    although its successes (20-40 steps) fill every bin long before."""
    fleet = Fleet(512, lambda n, h: 0.9).run(150)
    assert fleet.decisions and fleet.decisions[0] >= STEPS_PER_OBJECT, fleet.decisions


def test_hold_stops_the_pacing():
    fleet = Fleet(64, perfect_at_one, config=CurriculumConfig(cohort_episodes=10, min_episodes=5))
    pacing = fleet.pacing.numpy()
    pacing[cur.PACING_HOLD] = 1.0
    fleet.pacing.assign(pacing)
    fleet.run(200)
    assert not fleet.decisions and fleet.pacing.numpy()[cur.PACING_STEPS] == 0.0


@pytest.mark.parametrize("count, larger, expected", [
    (1.5, (0.36, 40), 1.6),  # 2-block success 0.36 > 0.7 x 0.5
    (1.5, (0.34, 40), 1.5),  # 0.34: below
    (1.5, (1.0, 19), 1.5),  # 19 of the 20 episodes the larger count needs
    (1.0, (0.0, 0), 1.1),  # a whole count needs nothing of the next
    (2.501, (0.36, 40), 3.002),  # 3-block 0.36 > 0.7 x 0.501
    (2.501, (0.34, 40), 2.501),
])
def test_the_larger_count_gate(count, larger, expected):
    """At n + f blocks, the (n + 1)-block episodes must number ``objects_next_min_episodes`` (20) and
    succeed more often than ``objects_next_threshold`` (0.7) x f; the smaller count passes its rule."""
    stats = np.zeros((K + 1, K + 1, 2), np.float32)
    n = math.floor(count + 1e-4)
    for h in range(n + 1):
        stats[n, h] = 200, 200
    rate, episodes = larger
    stats[n + 1, 1] = rate * episodes, episodes
    c = wp.array([0.30, 0.8, count], dtype=wp.float32, device="cpu")
    cur.apply_curriculum_rules(rules=curriculum_rules(CurriculumConfig()), curriculum=c,
                               stats=wp.array(stats, dtype=wp.float32, device="cpu"))
    assert float(c.numpy()[2]) == pytest.approx(expected, abs=1e-5)


def test_the_window_stays_open_for_the_larger_count():
    """At 1.1 blocks a window closes only once 20 two-block episodes have begun in it (or after
    ``cohort_max_steps``), even when it admitted ``cohort_episodes`` long before."""
    config = CurriculumConfig(cohort_steps=1, cohort_episodes=1)
    fleet = Fleet(64, lambda n, h: 1.0, config=config, start=(0.30, 0.8, 1.1))
    while fleet.pacing.numpy()[cur.PACING_OPEN] != 0.0:
        fleet.step()
    assert fleet.pacing.numpy()[cur.PACING_LARGER] >= 20
    capped = Fleet(64, lambda n, h: 1.0, config=replace(config, cohort_max_steps=3), start=(0.30, 0.8, 1.1))
    capped.run(3)
    assert capped.pacing.numpy()[cur.PACING_OPEN] == 0.0 and capped.pacing.numpy()[cur.PACING_LARGER] < 20
