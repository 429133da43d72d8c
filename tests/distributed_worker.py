"""One rank of the 2-process gloo runs in ``test_train_distributed.py`` (spawned, so it lives in a module)."""

from __future__ import annotations

import os

import torch


def run_rank(rank: int, world_size: int, port: int, out_dir: str, iterations: int):
    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "RANK": str(rank),
                       "WORLD_SIZE": str(world_size), "LOCAL_RANK": str(rank)})
    from tests.toy_runs import tiny_toy_runner
    from train.distributed import init_distributed, shutdown_distributed

    distributed, _ = init_distributed("cpu")
    # Each rank its own log dir, so the test can see which rank wrote what (real runs share one).
    runner = tiny_toy_runner(os.path.join(out_dir, f"log{rank}"), iterations, distributed)
    runner.run()
    # A rank-specific fake outcome: rank r reports r + 1 successes of 10 one-object episodes.
    env = runner.env
    env.episode_stats.zero_()
    env.episode_stats[1, 0] = torch.tensor([rank + 1.0, 10.0])
    table = runner.logger.success_table()
    env.curriculum_stats[1, 1] += torch.tensor([2.0 * (rank + 1), 4.0])
    before = runner.curriculum_stats.clone()
    runner.curriculum_sync.sync()
    params = torch.cat([p.detach().reshape(-1) for p in runner.agent.policy.parameters()]
                       + [p.detach().reshape(-1) for p in runner.agent.critic.parameters()])
    torch.save({"params": params, "table": table, "curriculum_added": runner.curriculum_stats - before,
                "iteration": runner.iteration, "env_steps": runner.env_steps, "updates": runner.agent.updates,
                "first_obs": env.reset().tokens.clone()}, os.path.join(out_dir, f"rank{rank}.pt"))
    shutdown_distributed()
