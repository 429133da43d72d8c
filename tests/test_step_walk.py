"""The reset runs as one stage behind one wrapper, its observations as one more: a CPU env step,
followed with ``sys.setprofile`` (``benchmarks.step_walk``), enters ``kernels/`` from outside at
most twice while the masked worlds restart, and the restart really happened (the step's counters)."""

from __future__ import annotations

import sys

import torch

from benchmarks.step_walk import Walk
from bimanual_newton import EnvConfig, make_env


def test_a_reset_enters_the_kernels_through_two_wrappers():
    env = make_env(num_envs=2, device="cpu", config=EnvConfig(seed=0))
    env.reset()
    action = torch.zeros(env.num_envs, env.num_actions)
    env.step(action)
    walk = Walk()
    sys.setprofile(walk)
    try:
        env.step(action)
    finally:
        sys.setprofile(None)
    summary = walk.summary()
    assert summary["reset_kernel_files"] == ["kernels/observations.py", "kernels/reset.py"]
    assert summary["reset_calls"] == 2
    assert "bimanual_newton/env.py" in summary["file_order"] and summary["files"] >= 5  # the walk saw the step
