"""The task env: zero-copy views, reward against numpy, IK tracking of actions, final observations.

Masked resets: tests/test_masked_reset.py; episode ends: tests/test_ends.py.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bimanual_newton import ActionConfig, CurriculumConfig, EnvConfig, TaskConfig, make_env
from kernels.task import END_NONE, END_NONFINITE, END_TIME_LIMIT
from scenes.spaces import ACTION_DIM

LONG_EPISODES = TaskConfig(steps_per_object=1000, idle_steps=1000, start_pose="ready", start_in_hand_prob=0.0)


@pytest.fixture(scope="module")
def env():
    """Two worlds, two blocks each, no auto-reset during the tests; the action filter off (w = 1)."""
    cfg = EnvConfig(
        task=LONG_EPISODES,
        action=ActionConfig(target_filter=1.0),
        curriculum=CurriculumConfig(mode="fixed", objects_initial=2.0, objects_final=2.0),
        seed=3,
    )
    e = make_env(2, device="cpu", config=cfg)
    e.reset()
    return e


def test_returned_tensors_are_views_of_warp_buffers(env):
    obs = env.reset()
    pairs = [(obs.policy, env.obs_buf.policy), (obs.tokens, env.obs_buf.tokens), (obs.robot, env.obs_buf.robot),
             (obs.object_mask, env.obs_buf.mask), (obs.desired_goal, env.obs_buf.desired)]
    obs2, reward, terminated, truncated, info = env.step(torch.zeros(2, ACTION_DIM))
    pairs += [(reward, env.outputs.reward), (terminated, env.outputs.terminated), (truncated, env.outputs.truncated),
              (info["success"], env.outputs.success), (info["num_objects"], env.episode.num_objects), (obs2.policy, env.obs_buf.policy)]
    for tensor, array in pairs:
        assert tensor.data_ptr() == array.ptr
    assert obs2.policy.data_ptr() == obs.policy.data_ptr()  # the same buffer, written in place


def test_reward_and_success_match_numpy_from_body_poses(env):
    env.reset()
    idx = env.sim.scene.indices
    # World 0: move its goals onto the blocks' current positions (all within d_eps -> success).
    goals = env.episode.goals.numpy()
    body_q = env.sim.state_0.joint_q.numpy()
    starts = idx.object_q_start.numpy()
    for k in range(2):
        goals[0, k] = body_q[starts[0, k]:starts[0, k] + 3]
    env.episode.goals.assign(goals)
    for _ in range(3):
        _, reward, _, _, info = env.step(torch.zeros(2, ACTION_DIM))
        body = env.sim.state_0.body_q.numpy()[idx.object_body.numpy()][..., :3]  # (N, K, 3) solver output
        active = env.sim.object_active.numpy().astype(bool)
        far = (np.linalg.norm(body - env.episode.goals.numpy(), axis=-1) > env.config.task.success_distance) & active
        expected = -far.sum(axis=1) / active.sum(axis=1)
        assert np.allclose(reward.numpy(), expected, atol=1e-6)
        assert np.array_equal(info["success"].numpy(), far.sum(axis=1) == 0)
    assert info["success"].numpy()[0] and reward.numpy()[0] == 0.0


def test_ik_moves_tcp_by_the_commanded_displacement(env):
    """Command a TCP displacement d (actions = remaining offset / 0.2 m each step): within a few
    control steps the TCP (DH forward kinematics of the simulated joints) is at start + d within 5 mm."""
    env.reset()
    step = env.config.action.max_tcp_speed * env.sim.config.control_dt
    start = env.ik.forward().numpy()[..., :3].copy()
    d = np.array([[0.06, -0.08, 0.10], [-0.06, 0.05, -0.12]])  # per arm; arm 1 towards the gap is -x
    target = start + d[None]
    for _ in range(5):
        tcp = env.ik.forward().numpy()[..., :3]
        action = np.zeros((2, 2, 4), dtype=np.float32)
        action[..., :3] = np.clip((target - tcp) / step, -1.0, 1.0)
        env.step(torch.from_numpy(action.reshape(2, ACTION_DIM)))
    # Newton's own FK of the simulated joints agrees with the kernel's TCP.
    hands = env.sim.state_0.body_q.numpy()[env.sim.scene.indices.hand_body.numpy()]
    tcp = env.ik.forward().numpy()[..., :3]
    assert np.abs(tcp - target).max() < 5e-3, np.abs(tcp - target).max(axis=-1)
    assert np.abs(hands[..., 2] - (tcp[..., 2] + 0.1034)).max() < 2e-3  # hand points down, TCP 10.34 cm below


def test_final_observation_is_the_state_each_world_ended_in(env):
    """World 0 hits its time limit and restarts inside ``step``: ``final_observation`` holds the
    state it ended in (the solver's body poses, which a reset does not rewrite), while ``obs``
    already shows the new episode. World 1 goes on, so its final and current observations agree."""
    env.reset()
    env.step(torch.rand(2, ACTION_DIM) * 2 - 1)
    limit = env.config.task.steps_per_object * int(env.episode.num_objects.numpy()[0])
    steps = env.episode.episode_step.numpy()
    steps[0] = limit - 1
    env.episode.episode_step.assign(steps)
    goals_before = env.episode.goals.numpy().copy()
    obs, _, terminated, truncated, info = env.step(torch.zeros(2, ACTION_DIM))
    assert truncated.tolist() == [True, False] and not terminated.any()
    assert info["episode_length"][0] == limit
    assert info["end_reason"].tolist() == [END_TIME_LIMIT, END_NONE]
    final = info["final_observation"]
    for name, tensor in final.as_dict().items():
        assert torch.equal(tensor[1], getattr(obs, name)[1]), name

    idx, top = env.sim.scene.indices, env.config.scene.table_top
    origin = np.array([0.0, 0.0, top])
    body_q = env.sim.state_0.body_q.numpy()
    active = final.object_mask[0].numpy().astype(bool)
    blocks = body_q[idx.object_body.numpy()[0]][:, :3] - origin
    assert np.allclose(final.achieved_goal[0].numpy()[active], blocks[active], atol=1e-5)
    assert np.allclose(final.desired_goal[0].numpy()[active], (goals_before[0] - origin)[active], atol=1e-6)
    hands = body_q[idx.hand_body.numpy()[0]][:, :3] - origin
    assert np.abs(final.robot[0, :, 2].numpy() - (hands[:, 2] - 0.1034)).max() < 2e-3
    new_goals = env.episode.goals.numpy()[0] - origin
    assert np.allclose(obs.desired_goal[0].numpy()[active], new_goals[active], atol=1e-6)
    assert not np.allclose(obs.desired_goal[0].numpy(), final.desired_goal[0].numpy())
    assert info["table_gap"].data_ptr() == env.sim.table_gap.ptr


def test_a_world_gone_non_finite_restarts_alone(env):
    """NaN in one block of world 0 (a solver blow-up): world 0 ends with END_NONFINITE and restarts
    from a finite state, uncounted by the curricula; world 1 goes on; nothing non-finite leaks."""
    env.reset()
    env.step(torch.zeros(2, ACTION_DIM))
    idx = env.sim.scene.indices
    q, qd = env.sim.state_0.joint_q.numpy(), env.sim.state_0.joint_qd.numpy()
    q[idx.object_q_start.numpy()[0, 0]] = np.nan
    qd[idx.object_dof_start.numpy()[0, 0]] = np.inf
    env.sim.state_0.joint_q.assign(q)
    env.sim.state_0.joint_qd.assign(qd)
    steps_before = env.episode.episode_step.numpy().copy()
    stats_before = env.curriculum_stats.cpu().numpy().copy()
    obs, reward, terminated, truncated, info = env.step(torch.zeros(2, ACTION_DIM))
    assert info["end_reason"].tolist() == [END_NONFINITE, END_NONE]
    assert truncated.tolist() == [True, False] and not terminated.any() and reward[0] == -1.0
    assert env.episode.episode_step.numpy().tolist() == [0, steps_before[1] + 1]
    assert np.array_equal(env.curriculum_stats.cpu().numpy(), stats_before)
    for _ in range(3):
        obs, _, _, truncated, info = env.step(torch.rand(2, ACTION_DIM) * 2 - 1)
        assert torch.isfinite(obs.policy).all() and not truncated.any()
    assert np.isfinite(env.sim.state_0.joint_q.numpy()).all() and np.isfinite(env.sim.state_0.body_q.numpy()).all()
