"""Replay ring: wrapping, future steps inside one episode, non-finite transitions dropped;
relabelled goals and rewards against independent computations."""

from __future__ import annotations

import numpy as np
import torch

from bimanual_newton import TaskConfig
from scenes.config import SceneConfig
from scenes.layout import END_REASONS
from train.relabel import RelabelConfig, relabel
from train.replay import ReplayBuffer, ReplayConfig

RUNNING, NONFINITE, TIME_LIMIT = (END_REASONS.index(r) for r in ("running", "non-finite state", "time limit"))


def fill(replay: ReplayBuffer, ends: dict, steps: int, k: int = 2, nonfinite: set = frozenset()):
    """Feed ``steps`` collection steps; world w's episode ends at the global steps in ends[w]
    (auto-reset: the next step starts a new episode). Feature 0 of every token = episode id,
    feature 1 = global step: the test reads them back to check what was sampled."""
    n = replay.num_envs
    episode = torch.zeros(n)
    for s in range(steps):
        tokens = torch.zeros(n, k, 24)
        tokens[..., 0] = episode[:, None] * 100 + torch.arange(n)[:, None]
        tokens[..., 1] = s
        next_tokens = tokens.clone()
        done = torch.tensor([s in ends.get(w, ()) for w in range(n)])
        reason = torch.where(done, TIME_LIMIT, RUNNING)
        for w, step in nonfinite:
            if step == s:
                done[w], reason[w] = True, NONFINITE
        replay.add(tokens, torch.ones(n, k), torch.zeros(n, 8), torch.full((n,), float(s)), next_tokens,
                   torch.zeros(n, dtype=torch.bool), done & (reason != NONFINITE), reason.int(), torch.full((n,), 0.3))
        episode += done.float()


def test_ring_wraps_and_keeps_the_newest_rows():
    replay = ReplayBuffer(ReplayConfig(capacity=3 * 5), num_envs=3, max_objects=2, device="cpu")
    assert replay.rows == 5
    fill(replay, {}, steps=8)
    # 8 adds into 5 rows: global steps 3..7 remain, step s in row s % 5.
    assert replay.filled == 5 and len(replay) == 15
    assert sorted(replay.tokens[:, 0, 0, 1].tolist()) == [3, 4, 5, 6, 7]
    for s in range(3, 8):
        assert replay.tokens[s % 5, 0, 0, 1] == s
    row, world = replay.sample_indices(2000, torch.Generator().manual_seed(0))
    assert set(replay.tokens[row, world, 0, 1].long().tolist()) == {3, 4, 5, 6, 7}


def test_future_steps_never_cross_an_episode_boundary():
    replay = ReplayBuffer(ReplayConfig(capacity=4 * 7), num_envs=4, max_objects=2, device="cpu")
    # World 0 never ends, world 1 ends every 2 steps (auto-reset), world 2 ends once,
    # world 3 goes non-finite at step 12 (that transition must never be drawn).
    ends = {1: set(range(1, 40, 2)), 2: {10}}
    fill(replay, ends, steps=17, nonfinite={(3, 12)})  # wraps more than twice
    g = torch.Generator().manual_seed(1)
    row, world = replay.sample_indices(4000, g)
    future = replay.future_rows(row, world, g)
    now, later = replay.tokens[row, world, 0], replay.next_tokens[future, world, 0]
    assert torch.equal(now[:, 0], later[:, 0]), "future step from another episode"
    assert (later[:, 1] >= now[:, 1]).all(), "future step before the transition"
    # Every stored step is a global step still in the ring (10..16), none from an overwritten row.
    assert later[:, 1].min() >= 10 and later[:, 1].max() <= 16
    nonfinite = (world == 3) & (now[:, 1] == 12)
    assert not nonfinite.any()
    assert not ((world == 3) & (later[:, 1] == 12)).any()
    # Futures really reach later steps (not always t' = t), incl. across the ring's wrap.
    assert (later[:, 1] > now[:, 1]).float().mean() > 0.3
    # World 1's two-step episodes: from an episode's first step the future is that step or the next.
    w1 = world == 1
    assert ((later[w1, 1] - now[w1, 1]) <= 1).all()


def reference_reward(achieved, desired, mask, d_eps):
    out = []
    for a, g, m in zip(achieved, desired, mask):
        active = [k for k in range(len(m)) if m[k] > 0.5]
        far = sum(np.linalg.norm(a[k] - g[k]) > d_eps for k in active)
        out.append(-far / max(len(active), 1))
    return np.array(out)


def moving_replay(k: int = 3, n: int = 4, steps: int = 12):
    """Block 0 slides 4 cm per step in x, block 1 never moves, slot 2 is inactive; episodes of 4 steps."""
    replay = ReplayBuffer(ReplayConfig(capacity=n * 64), num_envs=n, max_objects=k, device="cpu")
    mask = torch.tensor([1.0, 1.0, 0.0]).expand(n, k)
    goal = torch.tensor([[0.4, 0.0, 0.02], [-0.5, 0.1, 0.02], [0.0, 0.0, 0.0]])
    for s in range(steps):
        t = s % 4

        def tokens_at(step):
            tok = torch.zeros(n, k, 24)
            tok[:, 0, 14:17] = torch.tensor([-0.5 + 0.04 * step, 0.0, 0.02])
            tok[:, 1, 14:17] = torch.tensor([-0.4, -0.1, 0.02])
            tok[:, :, 21:24] = goal
            tok[:, :, 0] = s - t  # episode id
            return tok * mask.unsqueeze(-1)

        done = torch.full((n,), t == 3)
        replay.add(tokens_at(t), mask, torch.zeros(n, 8), torch.full((n,), -1.0), tokens_at(t + 1),
                   torch.zeros(n, dtype=torch.bool), done, torch.where(done, TIME_LIMIT, RUNNING).int(),
                   torch.full((n,), 0.25))
    return replay


def test_relabelled_rewards_follow_the_reward_rule_on_relabelled_goals():
    task, scene = TaskConfig(), SceneConfig(max_objects=3)
    replay = moving_replay()
    g = torch.Generator().manual_seed(2)
    for mode in ("future", "object"):
        batch = replay.sample(512, g)
        out = relabel(batch, replay, RelabelConfig(mode=mode, fraction=0.8), task, scene, g)
        goals = out.tokens[..., 21:24]
        assert torch.equal(goals, out.next_tokens[..., 21:24])
        assert (goals[:, 2] == 0).all(), "inactive slot got a goal"
        achieved = out.next_tokens[..., 14:17]
        ref = reference_reward(achieved.numpy(), goals.numpy(), out.mask.numpy(), task.success_distance)
        assert np.allclose(out.reward.numpy(), ref, atol=1e-6)
        changed = (goals != batch.tokens[..., 21:24]).any(-1).any(-1)
        assert 0.6 < changed.float().mean() < 0.95  # about 80 % relabelled
        # Relabelled goals on the moving block are its position at a later step of the same episode:
        # x = -0.5 + 0.04 t' with t + 1 <= t' <= 4 (positions after the step).
        t_now = torch.round((batch.tokens[:, 0, 14] + 0.5) / 0.04)
        t_goal = torch.round((goals[changed, 0, 0] + 0.5) / 0.04)
        assert ((t_goal >= t_now[changed] + 1) & (t_goal <= 4)).all()
        assert (out.reward > -1).any(), "some relabelled goals are achieved"


def test_unmoved_objects_get_goals_inside_the_goal_region():
    task, scene = TaskConfig(), SceneConfig(max_objects=3)
    replay = moving_replay()
    g = torch.Generator().manual_seed(3)
    batch = replay.sample(1024, g)
    out = relabel(batch, replay, RelabelConfig(mode="object", fraction=1.0), task, scene, g)
    unmoved = out.tokens[:, 1, 21:24]
    rx, ry, rz = task.goal_region
    centre = 0.35  # |x| of the reference's fixed region centre; at gap 0.25 the region is not cut
    assert ((unmoved[:, 0].abs() - centre).abs() <= rx / 2 + 1e-6).all()
    assert (unmoved[:, 1].abs() <= ry / 2 + 1e-6).all()
    assert ((unmoved[:, 2] >= 0.02 - 1e-6) & (unmoved[:, 2] <= 0.02 + rz + 1e-6)).all()
    assert (unmoved[:, 0] > 0).any() and (unmoved[:, 0] < 0).any()  # both tables
    assert unmoved[:, :2].std(0).min() > 0.05  # fresh draws, not the stored goal
    # The moving block keeps hindsight goals (its own later positions, on table 0's x range).
    moved = out.tokens[:, 0, 21:24]
    assert ((moved[:, 0] > -0.5) & (moved[:, 0] <= -0.34 + 1e-6)).all()
    # "future" gives the unmoved block its own position instead.
    fut = relabel(batch, replay, RelabelConfig(mode="future", fraction=1.0), task, scene, g)
    assert torch.allclose(fut.tokens[:, 1, 21:24], torch.tensor([-0.4, -0.1, 0.02]).expand(1024, 3))


def test_n_step_returns_by_hand():
    """n = 3, γ = 0.5 on a 1-block episode (goal x = 1) of 4 steps, the env terminating after the
    last; a relabelled transition gets rewards of its own goal and never terminates; a truncated
    episode still bootstraps; nothing is summed across an episode boundary."""
    from dataclasses import replace

    from train.relabel import n_step, with_goals

    task = TaskConfig(success_distance=0.05)
    replay = ReplayBuffer(ReplayConfig(capacity=2 * 8), num_envs=2, max_objects=1, device="cpu")
    x_after = [[0.0, 0.0, 1.0, 1.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0, 0.0, 0.0]]  # object x after step s, per world
    ends = [{3: "terminated"}, {1: "truncated"}]
    for s in range(6):
        tokens, next_tokens = torch.zeros(2, 1, 24), torch.zeros(2, 1, 24)
        tokens[..., 21], next_tokens[..., 21] = 1.0, 1.0  # goal x = 1
        tokens[..., 0] = s  # tag
        for w in range(2):
            next_tokens[w, 0, 14] = x_after[w][s]
        term = torch.tensor([ends[w].get(s) == "terminated" for w in range(2)])
        trunc = torch.tensor([ends[w].get(s) == "truncated" for w in range(2)])
        reward = torch.tensor([0.0 if x_after[w][s] == 1.0 else -1.0 for w in range(2)])
        replay.add(tokens, torch.ones(2, 1), torch.zeros(2, 8), reward, next_tokens, term, trunc,
                   torch.full((2,), RUNNING, dtype=torch.int32), torch.full((2,), 0.3))
    batch = replay.gather(torch.tensor([0, 2, 1, 0]), torch.tensor([0, 0, 0, 1]))
    # Transition 2 (world 0, t = 1) relabelled to goal x = 0: rewards 0 (s=1), -1 (s=2), -1 (s=3).
    goals = batch.tokens[..., 21:].clone()
    goals[2] = 0.0
    relabelled = torch.tensor([False, False, True, False])
    batch = replace(batch, tokens=with_goals(batch.tokens, goals, batch.mask),
                    next_tokens=with_goals(batch.next_tokens, goals, batch.mask),
                    reward=torch.tensor([-1.0, 0.0, 0.0, -1.0]), relabelled=relabelled)
    out = n_step(batch, replay, 3, 0.5, task)
    # t=0, world 0: -1 + 0.5 (-1) + 0.25 (0) = -1.5, s' after step 2, γ^3.
    # t=2, world 0: 0 + 0.5 (0), terminated at step 3: stop there (step 4 is the next episode).
    # t=1, world 0, relabelled: 0 + 0.5 (-1) + 0.25 (-1) = -0.75, never terminal.
    # t=0, world 1: -1 + 0.5 (0), truncated after step 1: bootstrap from its final obs, γ^2.
    assert torch.allclose(out.reward, torch.tensor([-1.5, 0.0, -0.75, -1.0]))
    assert torch.equal(out.terminated, torch.tensor([0.0, 1.0, 0.0, 0.0]))
    assert torch.allclose(out.discount, torch.tensor([0.125, 0.25, 0.125, 0.25]))
    assert out.next_tokens[:, 0, 14].tolist() == [1.0, 1.0, 1.0, 1.0]
    assert torch.equal(out.next_tokens[2, 0, 21:], torch.zeros(3)), "s' keeps the relabelled goal"
    one = n_step(batch, replay, 1, 0.5, task)  # one step: the batch as it is, its discount γ set
    assert one.reward is batch.reward and one.next_tokens is batch.next_tokens and one.terminated is batch.terminated
    assert torch.equal(one.discount, torch.full((4,), 0.5))
