"""Object relabelling's moved rule by hand: the paper's per-step rule against the window rule."""

from __future__ import annotations

import pytest
import torch

from bimanual_newton import TaskConfig
from bimanual_newton.reward import goal_resting_height
from scenes.config import SceneConfig
from scenes.layout import END_REASONS
from train.relabel import RelabelConfig, keeps_hindsight_goal, relabel
from train.replay import Batch, ReplayBuffer, ReplayConfig

RUNNING, TIME_LIMIT = END_REASONS.index("running"), END_REASONS.index("time limit")
POS, GOAL = slice(14, 17), slice(21, 24)  # object position and goal inside a token


def tokens(positions, goals) -> torch.Tensor:
    t = torch.zeros(1, len(positions), 24)
    t[0, :, POS] = torch.tensor(positions)
    t[0, :, GOAL] = torch.tensor(goals)
    return t


def four_blocks() -> tuple[Batch, torch.Tensor, TaskConfig]:
    """(batch, achieved positions at t', task) of four blocks (x in metres), stored goals far away
    except block 2's (1 cm off: within d_eps 5 cm): block 0 moves 1 cm in step t (s -> s') and is
    3 cm from s at t'; block 1 is still in step t and nudged 5 mm after it (at t'); block 2 is still,
    at its goal; block 3 creeps 1 mm in step t, still at t'."""
    s = [[0.30, 0.0, 0.02], [0.40, 0.0, 0.02], [0.50, 0.0, 0.02], [0.60, 0.0, 0.02]]
    s_next = [[0.31, 0.0, 0.02], [0.40, 0.0, 0.02], [0.50, 0.0, 0.02], [0.601, 0.0, 0.02]]
    at_future = torch.tensor([[[0.33, 0.0, 0.02], [0.405, 0.0, 0.02], [0.50, 0.0, 0.02], [0.601, 0.0, 0.02]]])
    goals = [[-0.3, 0.0, 0.02], [-0.3, 0.0, 0.02], [0.51, 0.0, 0.02], [-0.3, 0.0, 0.02]]
    z = torch.zeros(1)
    batch = Batch(tokens=tokens(s, goals), next_tokens=tokens(s_next, goals), mask=torch.ones(1, 4),
                  action=torch.zeros(1, 8), reward=z, terminated=z, truncated=z, gap=torch.full((1,), 0.3),
                  row=z.long(), world=z.long())
    return batch, at_future, TaskConfig(success_distance=0.05)


def test_moved_rule_by_hand():
    # moved_distance 2 mm: block 3's 1 mm creep is below it.
    batch, at_future, task = four_blocks()
    step = keeps_hindsight_goal(batch, at_future, RelabelConfig(moved_rule="step", moved_distance=0.002), task)
    window = keeps_hindsight_goal(batch, at_future, RelabelConfig(moved_rule="window", moved_distance=0.002), task)
    # step:   |s' - s| = 0.01, 0, 0, 0.001 -> moved T F F F; at goal (|s' - g| <= 0.05): F F T F.
    assert step[0].tolist() == [True, False, True, False]
    # window: |achieved(t') - s| = 0.03, 0.005, 0, 0.001 -> T T F F.
    assert window[0].tolist() == [True, True, False, False]


def nudged_replay() -> ReplayBuffer:
    """One world, one 3-step episode, one block: still in step 0, nudged 5 mm in step 1, still in step 2."""
    replay = ReplayBuffer(ReplayConfig(capacity=8), num_envs=1, max_objects=1, device="cpu")
    x = [0.40, 0.40, 0.405, 0.405]  # block x before step 0 and after steps 0, 1, 2
    goal = [[-0.35, 0.0, 0.02]]
    for t in range(3):
        done = torch.tensor([t == 2])
        replay.add(tokens([[x[t], 0.0, 0.02]], goal), torch.ones(1, 1), torch.zeros(1, 8), torch.full((1,), -1.0),
                   tokens([[x[t + 1], 0.0, 0.02]], goal), torch.zeros(1, dtype=torch.bool), done,
                   torch.where(done, TIME_LIMIT, RUNNING).int(), torch.full((1,), 0.3))
    return replay


@pytest.mark.parametrize("rule", ["step", "window"])
def test_a_block_nudged_after_t_keeps_its_fresh_goal_under_the_step_rule(rule):
    task, scene = TaskConfig(), SceneConfig(max_objects=1)
    replay = nudged_replay()
    batch = replay.gather(torch.zeros(600, dtype=torch.long), torch.zeros(600, dtype=torch.long))  # t = 0, 600 times
    out = relabel(batch, replay, RelabelConfig(mode="object", fraction=1.0, moved_rule=rule), task, scene,
                  torch.Generator().manual_seed(0))
    goal = out.tokens[:, 0, GOAL]
    hindsight = torch.isclose(goal, torch.tensor([0.405, 0.0, 0.02])).all(-1)  # its position after step 1 or 2
    if rule == "step":
        # Still in step 0 and 0.75 m from its goal: a fresh goal every time.
        assert not hindsight.any()
        assert (goal[:, 0] > 0).any() and (goal[:, 0] < 0).any(), "fresh goals on both tables"
    else:
        # t' uniform in {0, 1, 2}: t' = 1, 2 (about 2/3) see the nudge; t' = 0 (no motion) a fresh goal.
        assert 0.55 < hindsight.float().mean() < 0.78
    assert (out.terminated == 0).all() and torch.equal(out.relabelled, torch.ones(600, dtype=torch.bool))


def test_fresh_goals_in_the_air_with_fresh_air_prob():
    """Under the step rule the nudged block (unmoved in step t) always gets a fresh goal."""
    task, scene = TaskConfig(), SceneConfig(max_objects=1)
    replay = nudged_replay()
    batch = replay.gather(torch.zeros(400, dtype=torch.long), torch.zeros(400, dtype=torch.long))
    rest, height = goal_resting_height(scene), task.goal_region[2]
    for prob, share in ((0.0, 0.0), (0.5, 0.5), (1.0, 1.0)):
        out = relabel(batch, replay, RelabelConfig(fraction=1.0, fresh_air_prob=prob, moved_rule="step"), task, scene,
                      torch.Generator().manual_seed(1))
        z = out.tokens[:, 0, 23]
        assert ((z >= rest - 1e-6) & (z <= rest + height + 1e-6)).all()
        assert abs(float((z > rest + 1e-6).float().mean()) - share) < 0.08


def test_relabelled_transitions_are_never_terminal():
    """The env terminated (its own goals held); under a replaced goal the episode would go on."""
    from dataclasses import replace

    task, scene = TaskConfig(), SceneConfig(max_objects=1)
    replay = nudged_replay()
    batch = replay.gather(torch.full((400,), 2, dtype=torch.long), torch.zeros(400, dtype=torch.long))
    batch = replace(batch, terminated=torch.ones(400))
    for mode in ("object", "future"):
        out = relabel(batch, replay, RelabelConfig(mode=mode, fraction=0.5), task, scene, torch.Generator().manual_seed(2))
        assert 0.4 < out.relabelled.float().mean() < 0.6
        assert torch.equal(out.terminated, (~out.relabelled).float()), "relabelled: 0, kept: 1"
