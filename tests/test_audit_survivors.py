"""Tests for bugs an audit found no test catching: the guard must judge the updated
tensors, not only the losses; a resume's --seed seeds the env too; a stratum's mean length counts
successful episodes only."""

from __future__ import annotations

import numpy as np
import torch

from tests.test_train_slots import SMALL, prefix_batch
from train.config import load_config, parse_args
from train.checkpoint import read_checkpoint, saved_defaults
from train.evaluation.rounds import Round
from train.evaluation.strata import Counts
from train.sac import SAC, SACConfig


def test_the_guard_undoes_an_update_whose_losses_are_finite_but_a_parameter_is_not():
    agent = SAC(SACConfig(batch_size=64), SMALL, "cpu")
    batch = prefix_batch(0, 2)
    agent.update_batch(batch)  # Adam's state exists
    before = [t.detach().clone() for t in agent.guard.tensors()]
    step = agent.alpha_optimizer.step  # the update's last step: every loss is computed (and finite) by then

    def step_then_overflow(*args, **kwargs):
        out = step(*args, **kwargs)
        with torch.no_grad():
            next(agent.critic.parameters()).view(-1)[0] = float("inf")
        return out

    agent.alpha_optimizer.step = step_then_overflow
    out = agent.update_batch(batch)
    assert all(torch.isfinite(out[k]) for k in ("loss/critic", "loss/actor", "loss/alpha"))
    assert not bool(out["nonfinite/ok"])
    after = agent.guard.tensors()
    assert all(torch.equal(a, b) for a, b in zip(after, before)), "the non-finite update was kept"
    assert int(agent.guard.skipped) == 1


def test_a_resume_seeds_the_env_with_the_new_seed(tmp_path):
    from tests.toy_runs import tiny_toy_runner

    runner = tiny_toy_runner(tmp_path / "run", 1)
    runner.run()
    path = str(tmp_path / "run" / "checkpoint.pt")
    saved = read_checkpoint(path)
    config = load_config(parse_args(["--resume", path, "--seed", "5"]), saved_defaults(saved))
    assert config.train.seed == 5 and config.env.seed == 5, "the saved env seed was kept"
    assert saved["configs"]["env"]["seed"] == 0


def test_a_strata_mean_length_counts_successful_episodes_only():
    n = 4
    z3 = torch.zeros(n, 1, 3)
    episodes = Round(objects=torch.ones(n, dtype=torch.long), handovers=torch.zeros(n, dtype=torch.long),
                     success=torch.tensor([True, False, True, False]), length=torch.tensor([10, 100, 30, 100]),
                     end_reason=torch.zeros(n, dtype=torch.long), start_positions=z3, start_goals=z3,
                     final_positions=z3, final_goals=z3, mask=torch.ones(n, 1),
                     finished=torch.ones(n, dtype=torch.bool), steps=100)
    counts = Counts.zeros(1)
    counts.add(episodes)
    assert counts.successes[1, 0] == 2 and counts.episodes[1, 0] == 4
    assert counts.length_sum[1, 0] / counts.successes[1, 0] == 20.0  # (10 + 30) / 2; failures would give 60
    assert counts.episode_steps == 240
    assert np.isclose(counts.length_sum.sum(), 40.0)
