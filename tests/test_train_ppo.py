"""train.ppo: the CPU smoke run writes a checkpoint that load_ppo_policy reads; resume; the reward
is the env's sparse one unless shaping is on, then it differs by the documented formula; bad values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bimanual_newton import CurriculumConfig, EnvConfig, TaskConfig, make_env
from bimanual_newton.contract import Observation
from scenes.spaces import ACTION_DIM
from train import ppo
from train.ppo_env import PPOVecEnv, ShapingConfig, shaping_term


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    """Exactly `python -m train.ppo --device cpu --num-envs 4 --max-iterations 2` (in-process)."""
    log_dir = tmp_path_factory.mktemp("ppo") / "run"
    trainer = ppo.main(["--device", "cpu", "--num-envs", "4", "--max-iterations", "2", "--log-dir", str(log_dir)])
    return trainer, log_dir


@pytest.mark.slow
def test_the_smoke_run_writes_a_checkpoint_and_the_sac_metric_names(smoke_run):
    from tools.plot_training import derived_scalars, read_scalars

    trainer, log_dir = smoke_run
    assert sorted(p.name for p in log_dir.iterdir() if not p.name.startswith("events.out")) == [
        "checkpoint.pt", "metrics.jsonl"]  # no half-written .tmp left behind
    state = torch.load(log_dir / "checkpoint.pt", weights_only=False)
    assert state["algorithm"] == "ppo"
    assert set(state["configs"]) == {"train", "ppo", "network", "shaping", "env"}
    assert state["configs"]["shaping"]["enabled"] is False and state["configs"]["train"]["num_envs"] == 4
    steps = 4 * trainer.train.num_steps_per_env * 2
    assert state["counters"]["iteration"] == 2 and state["counters"]["env_steps"] == steps
    scalars = read_scalars(str(log_dir))
    for tag in ("success/all", "curriculum/object_count", "curriculum/table_gap", "perf/env_steps_per_s",
                "time/train_seconds", "loss/value", "loss/surrogate", "reward/mean_per_step"):
        assert scalars[tag][0].tolist() == [steps], tag
    assert all(math.isfinite(scalars[t][1][0]) for t in ("loss/value", "perf/env_steps_per_s"))
    if any(t.startswith("success/n") for t in scalars):  # episodes ended: the plot's series exist
        assert "blocks/rearranged" in derived_scalars(scalars)


@pytest.mark.slow
def test_load_ppo_policy_acts_on_a_fresh_env(smoke_run, tmp_path):
    trainer, log_dir = smoke_run
    env = make_env(3, device="cpu", config=EnvConfig(seed=11))
    obs = env.reset()
    policy = ppo.load_ppo_policy(str(log_dir / "checkpoint.pt"), "cpu")
    actions = policy(obs)
    assert actions.shape == (3, ACTION_DIM) and actions.dtype == torch.float32
    assert actions.abs().max() <= 1.0 and torch.equal(actions, policy(obs))  # deterministic
    # The trained actor's own deterministic output (Gaussian mean), same observation normaliser.
    trainer.runner.alg.eval_mode()
    with torch.no_grad():
        mean = trainer.runner.alg.get_policy()(ppo.observation_dict(obs.policy.clone()))
    torch.testing.assert_close(actions, mean.clamp(-1, 1))
    env.step(actions)
    # An actor whose mean leaves [-1, 1]: the actions are clipped.
    state = torch.load(log_dir / "checkpoint.pt", weights_only=False)
    actor = state["rsl_rl"]["actor_state_dict"]
    last = max((k for k in actor if k.startswith("mlp.") and k.endswith(".bias")), key=lambda k: int(k.split(".")[1]))
    actor[last] = torch.tensor([5.0, -5.0] * (ACTION_DIM // 2))
    torch.save(state, tmp_path / "wide.pt")
    wide = ppo.load_ppo_policy(str(tmp_path / "wide.pt"), "cpu")(obs)
    assert wide.abs().max() == 1.0 and (wide[:, 0] == 1.0).all() and (wide[:, 1] == -1.0).all()
    torch.save({**state, "algorithm": None}, tmp_path / "sac_like.pt")
    with pytest.raises(ValueError, match="not a train.ppo checkpoint"):
        ppo.load_ppo_policy(str(tmp_path / "sac_like.pt"))


@pytest.mark.slow
def test_resume_restores_the_learner_and_counts_on(smoke_run, tmp_path):
    _, log_dir = smoke_run
    saved = torch.load(log_dir / "checkpoint.pt", weights_only=False)
    args = ppo.parse_args(["--device", "cpu", "--num-envs", "4", "--max-iterations", "3", "--steps-per-env", "2",
                           "--seed", "7", "--log-dir", str(tmp_path / "resumed")])
    trainer = ppo.PPOTrainer(ppo.load_config(args))
    trainer.load(str(log_dir / "checkpoint.pt"))
    alg = trainer.runner.alg
    for name, value in saved["rsl_rl"]["actor_state_dict"].items():
        assert torch.equal(alg.actor.state_dict()[name], value), name
    for name, value in saved["rsl_rl"]["critic_state_dict"].items():
        assert torch.equal(alg.critic.state_dict()[name], value), name
    assert alg.learning_rate == saved["rsl_rl"]["optimizer_state_dict"]["param_groups"][0]["lr"]
    assert torch.equal(torch.as_tensor(trainer.env.curriculum.cpu().numpy()), saved["curriculum"])
    assert torch.equal(torch.as_tensor(trainer.env.curriculum_stats.cpu().numpy()), saved["curriculum_stats"])
    trainer.run()  # one more iteration: 3 counted over the resume
    state = torch.load(tmp_path / "resumed" / "checkpoint.pt", weights_only=False)
    assert state["counters"]["iteration"] == 3
    assert state["counters"]["env_steps"] == saved["counters"]["env_steps"] + 4 * 2
    assert state["counters"]["train_seconds"] > saved["counters"]["train_seconds"]


# --- reward ------------------------------------------------------------------------------
def hand_observation() -> Observation:
    """One world, three slots: block 0 at its goal, block 1 off it, slot 2 parked (inactive)."""
    robot = torch.zeros(1, 2, 7)
    robot[0, 0, :3] = torch.tensor([0.0, 0.0, 0.3])
    robot[0, 1, :3] = torch.tensor([0.4, 0.0, 0.1])
    achieved = torch.tensor([[[0.1, 0.0, 0.0], [0.4, 0.3, 0.1], [9.0, 9.0, 9.0]]])
    desired = torch.tensor([[[0.1, 0.01, 0.0], [0.4, -0.1, 0.1], [0.0, 0.0, 0.0]]])
    mask = torch.tensor([[1.0, 1.0, 0.0]])
    z = torch.zeros(1)
    return Observation(policy=z, robot=robot, objects=z, desired_goal=desired, achieved_goal=achieved,
                       object_mask=mask, tokens=z)


def test_shaping_by_hand():
    cfg = ShapingConfig(enabled=True, reach_weight=0.5, goal_weight=2.0)
    # Far blocks (> 0.02 m from goal): block 1 only (block 0 is 0.01 m off). Its nearest TCP: arm 1,
    # |(0.4, 0, 0.1) - (0.4, 0.3, 0.1)| = 0.3 (arm 0: |(0.4, 0.3, -0.2)| = 0.539).
    # Goal term over the two active blocks: (0.01 + 0.4) / 2 = 0.205. Parked slot 2 counts nowhere.
    expected = -0.5 * 0.3 - 2.0 * 0.205
    torch.testing.assert_close(shaping_term(hand_observation(), 0.02, cfg), torch.tensor([expected]))
    # Every active block at its goal: the reach term vanishes.
    obs = hand_observation()
    obs.achieved_goal[0, 1] = obs.desired_goal[0, 1]
    torch.testing.assert_close(shaping_term(obs, 0.02, cfg), torch.tensor([-2.0 * 0.01 / 2]))


@pytest.fixture(scope="module")
def two_block_env():
    """Two worlds, two blocks, 4-step episodes: resets happen within the test's steps."""
    cfg = EnvConfig(task=TaskConfig(steps_per_object=2), seed=3,
                    curriculum=CurriculumConfig(mode="fixed", objects_initial=2, objects_final=2))
    return make_env(2, device="cpu", config=cfg)


def independent_reward(obs: Observation, d_eps: float, shaping: ShapingConfig | None = None) -> np.ndarray:
    """Sparse reward -(active blocks off goal) / (active blocks), plus the shaping, world by world."""
    out = []
    robot, blocks, goals, mask = (obs.robot.numpy(), obs.achieved_goal.numpy(), obs.desired_goal.numpy(),
                                  obs.object_mask.numpy())
    for w in range(blocks.shape[0]):
        active = [k for k in range(blocks.shape[1]) if mask[w, k] > 0.5]
        far = [k for k in active if np.linalg.norm(blocks[w, k] - goals[w, k]) > d_eps]
        r = -len(far) / max(len(active), 1)
        if shaping is not None:
            reach = [min(np.linalg.norm(robot[w, a, :3] - blocks[w, k]) for a in range(2)) for k in far]
            to_goal = [np.linalg.norm(blocks[w, k] - goals[w, k]) for k in active]
            r -= shaping.reach_weight * (np.mean(reach) if reach else 0.0)
            r -= shaping.goal_weight * (np.mean(to_goal) if to_goal else 0.0)
        out.append(r)
    return np.array(out, np.float32)


def test_the_reward_is_the_envs_sparse_one_unless_shaping_is_on(two_block_env):
    env = two_block_env
    d_eps = env.config.task.success_distance
    torch.manual_seed(0)
    sparse = PPOVecEnv(env)  # default: no shaping
    for _ in range(3):
        _, reward, _, _ = sparse.step(torch.rand(2, ACTION_DIM) * 2 - 1)
        assert reward.data_ptr() == env.outputs.reward.ptr  # the env's own tensor, untouched
        after = env.info["final_observation"]
        np.testing.assert_allclose(reward.numpy(), independent_reward(after, d_eps), atol=1e-6)
    shaping = ShapingConfig(enabled=True, reach_weight=0.7, goal_weight=1.3)
    shaped = PPOVecEnv(env, shaping)
    resets = 0
    for _ in range(5):  # the reward is of the state after the step, not of the next episode's start
        _, reward, dones, _ = shaped.step(torch.rand(2, ACTION_DIM) * 2 - 1)
        resets += int(dones.sum())
        after = env.info["final_observation"]
        env_reward = torch.from_numpy(env.outputs.reward.numpy())
        np.testing.assert_allclose(env_reward.numpy(), independent_reward(after, d_eps), atol=1e-6)
        np.testing.assert_allclose(reward.numpy(), independent_reward(after, d_eps, shaping), atol=1e-5)
        assert (reward < env_reward).all()  # blocks are never all exactly at their goals here
    assert resets >= 2


# --- command line ------------------------------------------------------------------------
@pytest.mark.parametrize("argv, field, value", [
    (["--num-envs", "0"], "PPOTrainConfig.num_envs", "0"),
    (["--steps-per-env", "-3"], "PPOTrainConfig.num_steps_per_env", "-3"),
    (["--max-minutes", "-1"], "PPOTrainConfig.max_minutes", "-1"),
])
def test_bad_values_name_the_field_and_exit_2(argv, field, value, capsys):
    with pytest.raises(SystemExit) as exit_:
        ppo.main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and field in err[0] and value in err[0] and "must be in [" in err[0], err


def test_bad_yaml_values_exit_2(tmp_path, capsys):
    yaml = tmp_path / "bad.yaml"
    yaml.write_text("ppo: {gamma: 1.5}\n")
    with pytest.raises(SystemExit) as exit_:
        ppo.main(["--config", str(yaml)])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "PPOConfig.gamma must be in [0.0, 1.0], got 1.5" in err[0]


@pytest.mark.slow
def test_train_evaluate_reads_the_smoke_runs_checkpoint(smoke_run, tmp_path, monkeypatch):
    """The smoke run's checkpoint through `python -m train.evaluate` (1 block, 2 CPU worlds): every
    stratum's episodes are counted, the tables name the checkpoint, and the file is read once."""
    from train import evaluate

    _, log_dir = smoke_run
    checkpoint = str(log_dir / "checkpoint.pt")
    reads, torch_load = [], torch.load
    monkeypatch.setattr(torch, "load", lambda f, *a, **k: reads.append(str(f)) or torch_load(f, *a, **k))
    report = evaluate.main([checkpoint, "--device", "cpu", "--num-envs", "2", "--episodes", "1", "--objects", "1",
                            "--gap", "0.30", "--out", str(tmp_path / "eval")])
    counts = report.counts
    assert counts and all(checkpoint in group for group in counts.values()), counts.keys()
    assert (tmp_path / "eval" / "table2.md").read_text().strip()
    assert reads.count(checkpoint) == 1, reads
