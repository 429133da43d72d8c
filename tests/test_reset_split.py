"""How blocks and goals split between the tables (kernels.reset), against an
independent numpy copy of the reference code's sampling *rule* (not its code).

The rule (reference envs/franka_cube.py, step()): every goal's table is a fair coin and its position
uniform over the goal region; the whole set is redrawn until every pair of goals on one table is spaced
(|dx| > sx or |dy| > sy). The blocks' start tables are their goal tables, each flipped with the
opposite-goal probability, redrawn with uniform positions until the blocks are spaced likewise. The
copy below draws exactly that (candidates rejected early, as soon as one pair fails); the env's kernel
instead draws the split from weights estimated on the host. Kernels only (no solver): 256 worlds per
reset, many resets. Agreement: every bin within 4 sigma of the two-sample binomial difference.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from bimanual_newton import episodes
from bimanual_newton.config import CurriculumConfig, TaskConfig

from .test_reset_curriculum import K, N, SCENE, Harness

TASK = replace(TaskConfig(), start_in_hand_prob=0.0)  # every block on a table
FIXED_GAP = dict(mode="fixed", gap_jitter=0.0)


@pytest.fixture(scope="module")
def harness():
    from scenes.scene import build_scene

    return Harness(build_scene(N, SCENE, device="cpu"))


def all_spaced(tables: np.ndarray, x: np.ndarray, y: np.ndarray, spacing) -> np.ndarray:
    """(C,) True where every pair of the n points (C, n) on one table is spaced; points are checked in
    order and a candidate is dropped at its first close pair."""
    sx, sy = spacing
    ok = np.ones(len(tables), bool)
    for j in range(1, tables.shape[1]):
        idx = np.nonzero(ok)[0]
        for i in range(j):
            close = ((tables[idx, i] == tables[idx, j]) & (np.abs(x[idx, i] - x[idx, j]) <= sx)
                     & (np.abs(y[idx, i] - y[idx, j]) <= sy))
            ok[idx[close]] = False
            idx = idx[~close]
    return ok


def reference_rule(n: int, opposite: float, extent, spacing, episodes_wanted: int, rng, chunk: int = 1 << 19):
    """(goal tables, start tables), each (E, n) of 0/1, drawn by the reference's rule in a region of
    ``extent`` (x, y) (the same for goals and blocks, as in the defaults)."""
    ex, ey = extent
    goals = []
    while sum(len(g) for g in goals) < episodes_wanted:
        t = rng.integers(0, 2, (chunk, n))
        ok = all_spaced(t, rng.random((chunk, n)) * ex, rng.random((chunk, n)) * ey, spacing)
        goals.append(t[ok])
    goal_tables = np.concatenate(goals)[:episodes_wanted]
    # Blocks: per episode, flips and positions redrawn until spaced (acceptance depends on the goals).
    start = np.full_like(goal_tables, -1)
    todo = np.arange(episodes_wanted)
    while len(todo):
        per = max(1, chunk // len(todo))
        e = np.repeat(todo, per)
        t = goal_tables[e] ^ (rng.random((len(e), n)) < opposite)
        ok = all_spaced(t, rng.random((len(e), n)) * ex, rng.random((len(e), n)) * ey, spacing)
        first = np.unique(e[ok], return_index=True)
        start[first[0]] = t[ok][first[1]]
        todo = np.setdiff1d(todo, first[0])
    return goal_tables, start


def ours(harness, n: int, opposite: float, gap: float, rounds: int):
    cur = CurriculumConfig(gap_initial=gap, gap_final=gap, **FIXED_GAP)
    goal, start = [], []
    for seed in range(rounds):
        r = harness.reset(curriculum=(gap, opposite, float(n)), task=TASK, seed=seed, curriculum_config=cur)
        assert (r["num_objects"] == n).all()
        goal.append(r["goal_table"][:, :n])
        start.append(r["object_table"][:, :n])
    counts = episodes.placement_fallbacks(harness.sampling)
    assert counts["goals"] == 0 and counts["objects"] == 0, counts
    return np.concatenate(goal), np.concatenate(start)


def statistics(goal: np.ndarray, start: np.ndarray) -> dict[str, np.ndarray]:
    """Per-episode counts: goals on table 0, blocks starting on table 0, handovers."""
    return {"goal split": (goal == 0).sum(1), "start split": (start == 0).sum(1), "handovers": (goal != start).sum(1)}


def assert_same_distribution(a: np.ndarray, b: np.ndarray, what: str, sigmas: float = 4.0):
    bins = max(a.max(), b.max()) + 1
    pa, pb = np.bincount(a, minlength=bins) / len(a), np.bincount(b, minlength=bins) / len(b)
    pooled = (pa * len(a) + pb * len(b)) / (len(a) + len(b))
    band = sigmas * np.sqrt(pooled * (1 - pooled) * (1 / len(a) + 1 / len(b))) + 1e-9
    assert (np.abs(pa - pb) <= band).all(), f"{what}: ours {np.round(pa, 3)} vs reference rule {np.round(pb, 3)}"


@pytest.mark.parametrize("n, opposite, gap, rounds", [(2, 0.2, 0.10, 16), (4, 0.5, 0.30, 16), (8, 0.8, 0.10, 16)])
def test_split_matches_the_reference_rule(harness, n, opposite, gap, rounds):
    """n = 2: same table 38 %; n = 8: 4-4 ~53 %, 2-6 or worse ~3 % (a fair coin per block: 50 %, 27 %, 29 %)."""
    task = TASK
    extent = (SCENE.region_cut(gap, task.goal_region[0], task.table_edge_margin)[1], task.goal_region[1])
    goal, start = ours(harness, n, opposite, gap, rounds)
    ref_goal, ref_start = reference_rule(n, opposite, extent, task.goal_spacing, 4096, np.random.default_rng(n))
    mine, ref = statistics(goal, start), statistics(ref_goal, ref_start)
    for key in mine:
        assert_same_distribution(mine[key], ref[key], f"n={n} {key}")
    # Blocks within an episode are exchangeable: each slot's table is a fair coin.
    assert np.abs((start == 0).mean(0) - 0.5).max() < 4 * np.sqrt(0.25 / len(start))


def test_spaced_probabilities_match_plain_monte_carlo():
    """The host's P(m) (sequential importance sampling) against plain rejection of m uniform points."""
    task = TaskConfig()
    extent = tuple(task.goal_region[:2])
    p = episodes.spaced_probabilities(extent, task.goal_spacing, K)
    rng = np.random.default_rng(1)
    for m in (2, 3, 4):
        c = 1 << 20
        ok = all_spaced(np.zeros((c, m), int), rng.random((c, m)) * extent[0], rng.random((c, m)) * extent[1],
                        task.goal_spacing)
        q = ok.mean()
        assert abs(p[m] - q) < 4 * np.sqrt(q * (1 - q) / c) + 0.02 * q, (m, p[m], q)
    assert p[0] == p[1] == 1.0 and (np.diff(p[1:]) < 0).all()
