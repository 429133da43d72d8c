"""The end rules of ``kernels.task.evaluate_task`` on hand-made buffers (no scene, no solver): the
success end's step and the time limit per block or per slot.

Two worlds, 8 object slots; world 0's two blocks sit on their goals from step 1, world 1's are 30 cm
from theirs. Nothing moves, but the idle and early-end rules are pushed out of reach, so only success
and the time limit can end an episode. Step numbers below are counted by hand from step 1.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import warp as wp

from bimanual_newton.buffers import EpisodeState, StepOutputs
from bimanual_newton.config import TaskConfig
from kernels.task import END_NONE, END_SUCCESS, END_TIME_LIMIT, block_goals, evaluate_task, task_rule

N, K, BLOCKS = 2, 8, 2


def make_rule(task: TaskConfig):
    return task_rule(task, fall_z=-1.0, table_hit_z=-1.0, idle_steps=10 ** 6, early_end_start=10 ** 6)


def run(task: TaskConfig, steps: int) -> list[tuple[int, int]]:
    """(end reason of world 0, of world 1) for each of ``steps`` control steps; a world that ended stops
    (its later steps read END_NONE)."""
    dev = "cpu"
    positions = np.zeros((N, K, 3), np.float32)
    positions[:, :, 0] = np.arange(K) * 0.3
    positions[:, :, 2] = 0.42
    goals = positions.copy()
    goals[1, :, 1] += 0.3  # world 1: every goal 30 cm along the table
    joint_q = np.zeros((N, K, 7), np.float32)
    joint_q[..., :3] = positions
    joint_q[..., 6] = 1.0
    q = wp.array(joint_q.ravel(), dtype=wp.float32, device=dev)
    q_start = wp.array(np.arange(N * K, dtype=np.int32).reshape(N, K) * 7, dtype=wp.int32, device=dev)
    tcp = wp.array(np.tile(np.array([0, 0, 1.0, 0, 0, 0, 1], np.float32), (N, 2, 1)), dtype=wp.transform, device=dev)
    active = np.zeros((N, K), np.int32)
    active[:, :BLOCKS] = 1
    blocks = block_goals(object_active=wp.array(active, dtype=wp.int32, device=dev),
                         goals=wp.array(goals, dtype=wp.vec3, device=dev),
                         num_objects=wp.array(np.full(N, BLOCKS, np.int32), dtype=wp.int32, device=dev))
    episode = EpisodeState.allocate(N, K, dev)
    episode.last_object_pos.assign(positions)
    outputs = StepOutputs.allocate(N, dev)
    counters, report, rule = episode.counters(), outputs.report(), make_rule(task)
    reasons, ended = [], np.zeros(N, bool)
    for _ in range(steps):
        evaluate_task(joint_q=q, tcp_pose=tcp, object_q_start=q_start, blocks=blocks, rule=rule, counters=counters,
                      report=report)
        r = np.where(ended, END_NONE, outputs.end_reason.numpy())
        ended |= outputs.done.numpy() != 0
        reasons.append(tuple(int(v) for v in r))
    return reasons


def end_step(reasons, world: int, code: int) -> int | None:
    """The step (from 1) on which ``world`` ended with ``code``, else None."""
    for i, r in enumerate(reasons):
        if r[world] != END_NONE:
            return i + 1 if r[world] == code else None
    return None


@pytest.mark.parametrize("after, expected", [(5, 5), (3, 3), (1, 1), (0, 1)])
def test_success_ends_on_the_nth_step_in_a_row_at_the_goal(after, expected):
    """Default steps_after_success = 5 (the reference's extra_steps): at the goal on steps 1, 2, 3, 4, 5,
    terminated on step 5 (not 6); 0 and 1 both end on step 1."""
    reasons = run(TaskConfig(steps_after_success=after, steps_per_object=100), 8)
    assert end_step(reasons, 0, END_SUCCESS) == expected, reasons
    assert all(r[1] == END_NONE for r in reasons)  # world 1 never at its goals
    if after == 5:
        assert TaskConfig().steps_after_success == 5


@pytest.mark.parametrize("per_slot, limit", [(False, 3 * BLOCKS), (True, 3 * K)])
def test_time_limit_counts_blocks_or_slots(per_slot, limit):
    """steps_per_object = 3, 2 blocks in 8 slots: truncated on step 3 x 2 = 6 (ours) or 3 x 8 = 24
    (``time_limit_per_slot``, the reference's), not a step earlier."""
    task = TaskConfig(steps_per_object=3, time_limit_per_slot=per_slot, steps_after_success=1)
    reasons = run(task, 3 * K + 2)
    assert end_step(reasons, 1, END_TIME_LIMIT) == limit, [r[1] for r in reasons]


def toy_end_steps(task: TaskConfig, steps: int) -> list[tuple[bool, bool, float, bool]]:
    """(terminated, success, reward, final observation at its goals) of world 0 of a 2-block toy env for each
    of ``steps`` zero-action steps, world 0's goals set onto its blocks (at the goal from step 1); stops
    after world 0's first end, which must be a success. World 1 (goals 30 cm away) must not end meanwhile."""
    from bimanual_newton.toy import END_SUCCESS as TOY_SUCCESS
    from bimanual_newton.toy import ToyConfig, ToyEnv

    task = dataclasses.replace(task, idle_steps=10 ** 6, start_in_hand_prob=0.0)
    env = ToyEnv(2, "cpu", ToyConfig(num_objects=BLOCKS, task=task, seed=1))
    env.reset()
    env.goal[0] = env.block[0]
    env.goal[1] = env.block[1] + torch.tensor([0.0, 0.3, 0.0])
    rows = []
    for _ in range(steps):
        _, reward, terminated, truncated, info = env.step(torch.zeros(2, 8))
        final = info["final_observation"]
        there = bool(((final.achieved_goal[0] - final.desired_goal[0]).norm(dim=-1) <= task.success_distance).all())
        rows.append((bool(terminated[0]), bool(info["success"][0]), float(reward[0]), there))
        assert not (terminated[1] or truncated[1] or truncated[0])
        if terminated[0]:
            assert int(info["end_reason"][0]) == TOY_SUCCESS == END_SUCCESS
            break
    return rows


@pytest.mark.parametrize("after, expected", [(5, 5), (3, 3), (1, 1), (0, 1)])
def test_the_toy_env_ends_success_on_the_env_step(after, expected):
    """The toy's success end is the env's: held at its goals from step 1, terminated on the
    steps_after_success-th step in a row, the step ``kernels.task.evaluate_task`` ends it on (counted
    above: 5, 3, 1, 1), with end reason success; each step up to it reports success, reward 0 and a
    final observation at the goals (no flag set on a step whose reward or observation says not there)."""
    task = TaskConfig(steps_after_success=after, steps_per_object=100)
    env_step = end_step(run(task, 8), 0, END_SUCCESS)
    rows = toy_end_steps(task, 8)
    assert [t for t, *_ in rows].index(True) + 1 == env_step == expected, rows
    assert all(success and reward == 0.0 and there for _, success, reward, there in rows), rows


@pytest.mark.parametrize("per_slot", [False, True])
def test_the_toy_env_time_limit_counts_blocks_or_slots(per_slot):
    """``bimanual_newton.toy`` reads the same TaskConfig fields: the time limit counts blocks (25 x 2) or
    slots (25 x 8)."""
    from bimanual_newton.toy import ToyConfig, ToyEnv

    task = TaskConfig(steps_per_object=25, idle_steps=10 ** 6, start_in_hand_prob=0.0, time_limit_per_slot=per_slot)
    env = ToyEnv(2, "cpu", ToyConfig(num_objects=BLOCKS, task=task, seed=1))
    env.reset()
    assert env.max_episode_length == 25 * (K if per_slot else BLOCKS)
    # World 1 (far from its goals) one step before 25 x 2: truncated there by blocks, not by slots.
    env.episode_step[1] = 25 * BLOCKS - 1
    env.step(torch.zeros(2, 8))
    assert bool(env.truncated[1]) == (not per_slot)
    if per_slot:
        env.episode_step[1] = 25 * K - 1
        env.step(torch.zeros(2, 8))
        assert bool(env.truncated[1])
