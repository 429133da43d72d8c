"""SAC pieces by hand, determinism, and the CLI smoke run with --resume on the real env."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
from torch import nn

from train.config import load_config, parse_args

from train.runner import build_runner
from train.replay import Batch
from train.sac import critic_loss, critic_target


class ConstantPolicy(nn.Module):
    """a' = 0, log pi(a'|s') = -1.5 for every state."""

    def forward(self, tokens, mask, deterministic=False):
        return torch.zeros(tokens.shape[0], 8), torch.full((tokens.shape[0],), -1.5)


class ConstantCritic(nn.Module):
    def __init__(self, q1, q2):
        super().__init__()
        self.q1, self.q2 = torch.tensor(q1), torch.tensor(q2)

    def forward(self, tokens, mask, action):
        return self.q1, self.q2


def two_transitions() -> Batch:
    z = torch.zeros(2, 1, 24)
    return Batch(tokens=z, next_tokens=z, mask=torch.ones(2, 1), action=torch.zeros(2, 8),
                 reward=torch.tensor([-1.0, -0.5]), terminated=torch.tensor([1.0, 0.0]),
                 truncated=torch.tensor([0.0, 1.0]), gap=torch.zeros(2), row=torch.zeros(2, dtype=torch.long),
                 world=torch.zeros(2, dtype=torch.long))


def test_critic_target_uses_terminated_not_truncated():
    batch = two_transitions()
    target_critic = ConstantCritic([-2.0, -2.0], [-3.0, -3.0])
    alpha, gamma = torch.tensor(0.1), 0.98
    target = critic_target(batch, ConstantPolicy(), target_critic, alpha, gamma)
    # Transition 0 terminated: y = r = -1 (no bootstrap).
    # Transition 1 truncated only: y = r + γ (min(-2, -3) - α log π) = -0.5 + 0.98 (-3 + 0.1 * 1.5)
    #                                = -0.5 + 0.98 * (-2.85) = -0.5 - 2.793 = -3.293.
    assert torch.allclose(target, torch.tensor([-1.0, -3.293]), atol=1e-6)
    # Eq. 1 with Huber (δ = 1): online Q = (-1.5, -3.0) for both twins.
    # |e| = 0.5 -> 0.5 * 0.5² = 0.125;  |e| = 0.293 -> 0.5 * 0.293² = 0.0429245; mean 0.08396225; two twins.
    loss, _ = critic_loss(batch, ConstantPolicy(), ConstantCritic([-1.5, -3.0], [-1.5, -3.0]), target_critic,
                          alpha, gamma, huber_delta=1.0)
    assert abs(float(loss) - 2 * 0.08396225) < 1e-6


TOY_YAML = """
network: {width: 32, heads: 2, layers: 1, feedforward: 64, head_hidden: 32}
sac: {batch_size: 64}
replay: {capacity: 4096}
train: {warmup_steps: 2, update_ramp: 0}
toy: {scene: {max_objects: 2}}
"""


def test_same_seed_gives_identical_first_losses(tmp_path):
    config = tmp_path / "toy.yaml"
    config.write_text(TOY_YAML)
    losses = []
    for run in range(2):
        args = parse_args(["--env", "toy", "--device", "cpu", "--num-envs", "8", "--max-iterations", "4",
                           "--log-dir", str(tmp_path / f"run{run}"), "--config", str(config), "--seed", "7"])
        runner = build_runner(load_config(args))
        runner.run()
        losses.append(runner.first_losses)
    assert losses[0] is not None and set(losses[0]) >= {"loss/critic", "loss/actor", "loss/alpha"}
    assert losses[0] == losses[1]
    args = parse_args(["--env", "toy", "--device", "cpu", "--num-envs", "8", "--max-iterations", "4",
                       "--log-dir", str(tmp_path / "run2"), "--config", str(config), "--seed", "8"])
    runner = build_runner(load_config(args))
    runner.run()
    assert runner.first_losses != losses[0]  # the seed matters


@pytest.mark.slow
def test_smoke_run_on_the_sim_writes_a_checkpoint_and_resumes(tmp_path):
    log_dir = str(tmp_path / "D")
    cmd = [sys.executable, "-m", "train.sac", "--device", "cpu", "--num-envs", "4", "--log-dir", log_dir]
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    first = subprocess.run(cmd + ["--max-iterations", "2"], capture_output=True, text=True, env=env, timeout=600)
    assert first.returncode == 0, first.stderr[-3000:]
    path = os.path.join(log_dir, "checkpoint.pt")
    state = torch.load(path, weights_only=False)
    assert state["counters"]["iteration"] == 2 and state["counters"]["env_steps"] == 8
    assert state["configs"]["train"]["env"] == "sim"
    # Resume: the counters go on from 2, and the restored networks are the saved ones.
    second = subprocess.run(cmd + ["--max-iterations", "4", "--resume", path], capture_output=True, text=True,
                            env=env, timeout=600)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "resumed" in second.stdout and "at iteration 2" in second.stdout
    resumed = torch.load(path, weights_only=False)
    assert resumed["counters"]["iteration"] == 4 and resumed["counters"]["env_steps"] == 16
    assert torch.equal(resumed["curriculum"], state["curriculum"])
    for key, value in state["agent"]["policy"].items():
        assert torch.equal(value, resumed["agent"]["policy"][key])  # no update yet (warmup): unchanged
