"""The reset runs as one stage behind one wrapper, its observations as one more: a CPU ``env.reset()``,
followed with ``sys.setprofile`` (``benchmarks.step_walk``), enters ``kernels/`` from outside twice
while the worlds restart, and the restart really happened (fresh episodes: step counters at 0)."""

from __future__ import annotations

import sys

import torch
import warp as wp

from benchmarks.step_walk import Walk
from bimanual_newton import EnvConfig, make_env


def test_a_reset_enters_the_kernels_through_two_wrappers():
    env = make_env(num_envs=2, device="cpu", config=EnvConfig(seed=0))
    env.reset()
    env.step(torch.zeros(env.num_envs, env.num_actions))
    assert int(wp.to_torch(env.episode.episode_step).max()) > 0
    walk = Walk()
    sys.setprofile(walk)
    try:
        env.reset()
    finally:
        sys.setprofile(None)
    summary = walk.summary()
    assert summary["reset_kernel_files"] == ["kernels/observations.py", "kernels/reset.py"]
    assert summary["reset_calls"] == 2
    assert int(wp.to_torch(env.episode.episode_step).max()) == 0
    # The layout a reset draws is the episode's; the simulation poses the same arrays (no copy).
    for name in ("table_gap", "base_offset", "object_active"):
        assert getattr(env.sim, name) is getattr(env.episode, name)
