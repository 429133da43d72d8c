"""The torch reward twin equals the env's kernel rule; the goal sampler stays in the goal region."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp

from bimanual_newton import CurriculumConfig, EnvConfig, TaskConfig, make_env
from bimanual_newton.reward import compute_reward, goal_resting_height, sample_goals
from scenes.config import SceneConfig


def reference_reward(achieved, desired, mask, d_eps):
    """Plain loops, written from the rule's words: -(active objects farther than d_eps) / m."""
    n = achieved.shape[0]
    reward, success = np.zeros(n), np.zeros(n, bool)
    for w in range(n):
        active = [k for k in range(mask.shape[1]) if mask[w, k] > 0.5]
        far = sum(1 for k in active if np.sqrt(((achieved[w, k] - desired[w, k]) ** 2).sum()) > d_eps)
        reward[w] = -far / max(len(active), 1)
        success[w] = far == 0
    return reward, success


def test_reward_matches_hand_computed_cases():
    task = TaskConfig(success_distance=0.05)
    achieved = torch.zeros(3, 4, 3)
    desired = torch.zeros(3, 4, 3)
    mask = torch.tensor([[1, 1, 1, 0], [1, 0, 0, 0], [1, 1, 0, 0]], dtype=torch.float32)
    desired[0, 0, 0] = 0.06   # far
    desired[0, 1, 1] = 0.04   # near
    desired[0, 3, 2] = 1.00   # far but inactive: ignored
    desired[2, :2, 2] = 0.3   # both far
    reward, success = compute_reward(achieved, desired, mask, task)
    # world 0: 1 far of 3 active -> -1/3; world 1: 0 of 1 -> 0, success; world 2: 2 of 2 -> -1.
    assert torch.allclose(reward, torch.tensor([-1 / 3, 0.0, -1.0]))
    assert success.tolist() == [False, True, False]


@pytest.fixture(scope="module")
def env3():
    wp.config.quiet = True
    config = EnvConfig(seed=3, curriculum=CurriculumConfig(mode="fixed", objects_initial=3.0))
    env = make_env(2, "cpu", config)
    env.reset()
    return env


def test_twin_equals_env_reward_on_real_steps(env3):
    env, d_eps = env3, env3.config.task.success_distance
    gen = torch.Generator().manual_seed(0)
    top = env.config.scene.table_top
    # (N, K, 3) world frame, written in place: moves the env's goals (no public setter; the
    # attribute moved from env.goals to env.episode.goals in the env refactor).
    goals = wp.to_torch(env.goals if hasattr(env, "goals") else env.episode.goals)
    obs = env.reset()
    seen_far = seen_near = 0
    for step in range(6):
        if step >= 2:
            # Goals 3 cm (inside d_eps) or 7.5 cm (outside, but inside 2 d_eps) from the blocks: both branches hit.
            pos = obs.achieved_goal + torch.tensor([0.0, 0.0, top])
            offset = torch.where(torch.rand(2, env.max_objects, 1, generator=gen) < 0.5, 0.03, 0.075)
            goals.copy_(pos + offset * torch.tensor([1.0, 0.0, 0.0]))
        actions = 0.3 * (2 * torch.rand(2, 8, generator=gen) - 1)
        obs, reward, _, _, info = env.step(actions)
        final = info["final_observation"]  # what each world ended this step with (reward's state)
        mask = final.object_mask.clone()
        twin, twin_success = compute_reward(final.achieved_goal, final.desired_goal, mask, env.config.task)
        ref, ref_success = reference_reward(final.achieved_goal.numpy(), final.desired_goal.numpy(), mask.numpy(), d_eps)
        assert torch.allclose(twin, reward, atol=1e-6), (step, twin, reward)
        assert np.allclose(ref, reward.numpy(), atol=1e-6)
        assert twin_success.tolist() == info["success"].tolist() == ref_success.tolist()
        far = (torch.linalg.vector_norm(final.achieved_goal - final.desired_goal, dim=-1) > d_eps) & (mask > 0)
        seen_far += int(far.sum())
        seen_near += int(((~far) & (mask > 0)).sum())
    assert seen_far > 0 and seen_near > 0


def test_sampled_goals_lie_in_goal_region():
    task, scene = TaskConfig(), SceneConfig()
    gen = torch.Generator().manual_seed(1)
    n, k = 500, 8
    gap = 0.1 + 0.3 * torch.rand(n, generator=gen)
    table = torch.randint(0, 2, (n, k), generator=gen)
    air = torch.rand(n, k, generator=gen) < 0.5
    goals = sample_goals(table, gap, task, scene, air=air, generator=gen)
    rx, ry, rz = task.goal_region
    # Reference region written out independently: centred at x = +-0.35, cut 3 cm inside the table edge.
    sign = torch.where(table == 0, -1.0, 1.0)
    inner = torch.full((n, k), 0.35 - rx / 2).maximum(gap[:, None] / 2 + 0.03)
    rest = scene.object_size[1] / 2  # blocks lie on a 4 cm side: centre 2 cm above the top
    assert abs(goal_resting_height(scene) - rest) < 1e-9
    assert (torch.sign(goals[..., 0]) == sign).all()
    assert ((goals[..., 0].abs() >= inner - 1e-6) & (goals[..., 0].abs() <= 0.35 + rx / 2 + 1e-6)).all()
    centre = sign * 0.35
    assert (goals[..., 1].abs() <= ry / 2 + 1e-6).all()
    assert torch.allclose(goals[..., 2][~air], torch.full_like(goals[..., 2][~air], rest))
    assert ((goals[..., 2][air] >= rest) & (goals[..., 2][air] <= rest + rz + 1e-6)).all()
    # Spread over the whole region, not a point.
    assert (goals[..., 0] - centre).std() > rx / 5


def test_a_block_exactly_at_the_success_distance_is_at_its_goal():
    """Kernel and torch twin agree at the boundary: a block exactly ``success_distance`` (1/16 m: every
    coordinate below is a float32-exact multiple of 1/1024) from its goal is at the goal (reward 0,
    success), 1 mm farther it is not. The env's task kernel runs on positions written by hand."""
    from bimanual_newton import TaskConfig

    d = 0.0625
    env = make_env(2, "cpu", EnvConfig(seed=4, task=TaskConfig(success_distance=d),
                                       curriculum=CurriculumConfig(mode="fixed", objects_initial=1.0)))
    env.reset()
    goals = wp.to_torch(env.episode.goals)
    joint_q = wp.to_torch(env.sim.state_0.joint_q)
    q0 = env.sim.scene.indices.object_q_start.numpy()[:, 0]
    goal = torch.tensor([0.25, 0.0, 0.4375])
    for w, offset in ((0, d), (1, d + 1.0 / 1024)):
        goals[w, 0] = goal
        joint_q[q0[w]:q0[w] + 3] = goal + torch.tensor([offset, 0.0, 0.0])
    env.ik.forward()
    env._evaluate_task()
    reward, success = wp.to_torch(env.outputs.reward), wp.to_torch(env.outputs.success)
    assert success.tolist() == [True, False] and reward.tolist() == [0.0, -1.0]
    position = torch.stack([joint_q[q0[w]:q0[w] + 3] for w in range(2)]).unsqueeze(1)
    twin, twin_success = compute_reward(position, goals[:, :1].clone(), torch.ones(2, 1), env.config.task)
    assert twin_success.tolist() == [True, False] and twin.tolist() == [0.0, -1.0]
