"""The rsl-rl adapter: VecEnv contract (types, shapes, dtypes, views) and two PPO iterations on the CPU.

Episodes are short here (3 control steps per object, 2 objects: 6 steps), so time limits,
auto-resets and the episode metrics all happen within the few steps these tests take.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from rsl_rl.env import VecEnv
from rsl_rl.runners import OnPolicyRunner
from rsl_rl.utils import check_nan
from rsl_rl.utils.log_writer import LogWriter
from tensordict import TensorDict

from bimanual_newton import CurriculumConfig, EnvConfig, TaskConfig, make_env
from bimanual_newton.vecenv import OBS_GROUPS, RslRlVecEnv
from scenes.spaces import ACTION_DIM, policy_dim

NUM_ENVS = 2
OBJECTS = 2
STEPS_PER_OBJECT = 3
EPISODE = OBJECTS * STEPS_PER_OBJECT  # 6 control steps; idle and fall limits are longer


@pytest.fixture(scope="module")
def vec_env() -> RslRlVecEnv:
    """Two CPU worlds with two blocks each and 6-step episodes; shared, append only."""
    cfg = EnvConfig(
        task=TaskConfig(steps_per_object=STEPS_PER_OBJECT),
        curriculum=CurriculumConfig(mode="fixed", objects_initial=OBJECTS, objects_final=OBJECTS),
        seed=5,
    )
    return RslRlVecEnv(make_env(NUM_ENVS, device="cpu", config=cfg))


def random_actions() -> torch.Tensor:
    return torch.rand(NUM_ENVS, ACTION_DIM) * 2 - 1


def test_attributes(vec_env):
    assert isinstance(vec_env, VecEnv)
    assert (vec_env.num_envs, vec_env.num_actions, vec_env.max_episode_length) == (NUM_ENVS, ACTION_DIM, EPISODE)
    assert isinstance(vec_env.max_episode_length, int)
    assert torch.device(vec_env.device) == torch.device("cpu")
    assert vec_env.cfg is vec_env.env.config
    buf = vec_env.episode_length_buf
    assert isinstance(buf, torch.Tensor) and buf.shape == (NUM_ENVS,) and not buf.is_floating_point()


def test_observations_are_snapshots_of_the_policy_observation(vec_env):
    obs = vec_env.get_observations()
    k = vec_env.env.max_objects
    assert isinstance(obs, TensorDict) and tuple(obs.batch_size) == (NUM_ENVS,)
    assert set(obs.keys()) == set(OBS_GROUPS)
    for group in OBS_GROUPS:
        assert obs[group].shape == (NUM_ENVS, policy_dim(k)) and obs[group].dtype == torch.float32
        assert obs[group].device == torch.device("cpu")
    assert torch.equal(obs["policy"], torch.from_numpy(vec_env.env.obs_buf.policy.numpy()))
    before = obs["policy"].clone()
    vec_env.step(random_actions())
    # The runner keeps `obs` until after the next step: the step must not overwrite it.
    assert torch.equal(obs["policy"], before)
    assert obs["policy"].data_ptr() != vec_env.env.obs_buf.policy.ptr


def test_step_types_shapes_views(vec_env):
    obs, rewards, dones, extras = vec_env.step(random_actions())
    env = vec_env.env
    assert isinstance(obs, TensorDict) and set(obs.keys()) == set(OBS_GROUPS)
    assert rewards.shape == (NUM_ENVS,) and rewards.dtype == torch.float32
    assert dones.shape == (NUM_ENVS,) and dones.dtype == torch.int32
    time_outs = extras["time_outs"]
    assert time_outs.shape == (NUM_ENVS,) and time_outs.dtype == torch.bool
    # Zero-copy views of the env's step outputs.
    assert rewards.data_ptr() == env.outputs.reward.ptr and dones.data_ptr() == env.outputs.done.ptr
    assert time_outs.data_ptr() == env.outputs.truncated.ptr
    terminated = torch.from_numpy(env.outputs.terminated.numpy())
    assert torch.equal(dones.bool(), terminated | time_outs)
    check_nan(obs, rewards, dones)
    log = extras["log"]
    assert {"Task/success_rate", "Task/episodes_finished", "Curriculum/object_count"} <= set(log)
    for key, value in log.items():
        assert "/" in key and isinstance(value, torch.Tensor) and value.shape == () and torch.isfinite(value), key
    assert log["Curriculum/object_count"].item() == OBJECTS


def test_episode_length_buf_drives_the_time_limit(vec_env):
    """What learn(init_at_random_ep_len=True) does: assign the attribute; the env must see it."""
    env = vec_env.env
    stats_before = env.curriculum_stats.cpu().numpy().copy()
    vec_env.episode_length_buf = torch.full((NUM_ENVS,), EPISODE - 1, dtype=torch.int32)
    assert vec_env.episode_length_buf.data_ptr() == env.episode.episode_step.ptr
    assert (env.episode.episode_step.numpy() == EPISODE - 1).all()
    assert (env.episode.episode_counts.numpy() == 0).all()  # cut short: no evidence for the curricula
    _, _, dones, extras = vec_env.step(random_actions())
    assert np.array_equal(env.curriculum_stats.cpu().numpy(), stats_before)
    assert (env.episode.episode_counts.numpy() == 1).all()  # the new episodes count again
    # Step EPISODE of every world: the time limit truncates both (reward -1 or 0, never success-terminated
    # from a fresh random layout), and both restart at step 0.
    assert dones.tolist() == [1] * NUM_ENVS
    assert extras["time_outs"].tolist() == [True] * NUM_ENVS
    assert vec_env.episode_length_buf.tolist() == [0] * NUM_ENVS
    log = extras["log"]
    assert log["Task/episodes_finished"].item() == NUM_ENVS
    assert 0.0 <= log["Task/success_rate"].item() <= 1.0
    assert log["Task/success_rate"].item() == log["Task/episodes_succeeded"].item() / NUM_ENVS
    _, _, dones, _ = vec_env.step(random_actions())
    assert torch.equal(vec_env.episode_length_buf, 1 - dones)  # 1, or 0 where another limit ended it
    finished = int(dones.sum())
    for _ in range(EPISODE):  # full-length episodes end now and count
        _, _, dones, _ = vec_env.step(random_actions())
        finished += int(dones.sum())
    assert finished >= NUM_ENVS
    assert env.curriculum_stats.cpu().numpy()[..., 1].sum() == stats_before[..., 1].sum() + finished


def test_reset_returns_a_tensordict(vec_env):
    obs, extras = vec_env.reset()
    assert isinstance(obs, TensorDict) and set(obs.keys()) == set(OBS_GROUPS) and isinstance(extras, dict)
    assert vec_env.episode_length_buf.tolist() == [0] * NUM_ENVS


class RecordingWriter(LogWriter):
    """rsl-rl log writer that keeps every scalar in memory (no tensorboard, no files)."""

    def __init__(self, log_dir: str):
        self.log_dir = log_dir
        self.scalars: dict[str, list[tuple[int, float]]] = {}

    def add_scalar(self, tag: str, scalar_value, global_step: int) -> None:
        self.scalars.setdefault(tag, []).append((global_step, float(scalar_value)))


def ppo_config(num_steps_per_env: int = 4) -> dict:
    """A small rsl-rl 5.5 PPO configuration: MLP actor (Gaussian) and critic, 2 x 32 units."""
    mlp = {"class_name": "MLPModel", "hidden_dims": [32, 32], "activation": "elu", "obs_normalization": True}
    return {
        "num_steps_per_env": num_steps_per_env,
        "save_interval": 50,
        "obs_groups": {"actor": ["policy"], "critic": ["critic"]},
        "algorithm": {
            "class_name": "PPO",
            "num_learning_epochs": 2,
            "num_mini_batches": 2,
            "clip_param": 0.2,
            "gamma": 0.99,
            "lam": 0.95,
            "value_loss_coef": 1.0,
            "entropy_coef": 0.01,
            "learning_rate": 1e-3,
            "max_grad_norm": 1.0,
            "schedule": "adaptive",
            "desired_kl": 0.01,
        },
        "actor": {**mlp, "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": 0.5}},
        "critic": mlp,
        "logger": {"class_name": RecordingWriter},
    }


def test_ppo_two_iterations(vec_env, tmp_path):
    runner = OnPolicyRunner(vec_env, ppo_config(num_steps_per_env=4), log_dir=str(tmp_path), device="cpu")
    runner.learn(2, init_at_random_ep_len=True)
    scalars = runner.logger.writer.scalars
    for loss in ("Loss/value", "Loss/surrogate", "Loss/entropy"):
        values = [v for _, v in scalars[loss]]
        assert len(values) == 2 and all(math.isfinite(v) for v in values), (loss, values)
    # 8 steps of 6-step episodes: episodes ended, so the runner logged rewards and our metrics.
    assert "Train/mean_reward" in scalars and "Task/episodes_finished" in scalars
    assert [v for _, v in scalars["Curriculum/object_count"]] == [OBJECTS, OBJECTS]
    assert all(math.isfinite(p.sum().item()) for p in runner.alg.get_policy().parameters())
    assert (tmp_path / "model_1.pt").exists()
