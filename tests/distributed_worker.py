"""One rank of the 2-process gloo runs in ``test_train_distributed.py`` (spawned, so it lives in a module)."""

from __future__ import annotations

import os

import torch

TOY_YAML = ("network: {width: 16, heads: 2, layers: 1, feedforward: 16, head_hidden: 16}\n"
            "sac: {batch_size: 32}\nreplay: {capacity: 4096}\n"
            "train: {warmup_steps: 2, log_every: 2}\ntoy: {scene: {max_objects: 2}}\n")


def run_rank(rank: int, world_size: int, port: int, out_dir: str, iterations: int):
    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "RANK": str(rank),
                       "WORLD_SIZE": str(world_size), "LOCAL_RANK": str(rank)})
    from train import cli
    from train.distributed import init_distributed, shutdown_distributed

    yaml = os.path.join(out_dir, "toy.yaml")
    if rank == 0:
        with open(yaml, "w") as f:
            f.write(TOY_YAML)
    distributed, _ = init_distributed("cpu")
    torch.distributed.barrier()
    # Each rank its own log dir, so the test can see which rank wrote what (real runs share one).
    args = cli.parse_args(["--env", "toy", "--device", "cpu", "--num-envs", "8", "--max-iterations", str(iterations),
                           "--log-dir", os.path.join(out_dir, f"log{rank}"), "--config", yaml])
    runner = cli.build_runner(cli.build_configs(args), distributed)
    runner.run()
    # A rank-specific fake outcome: rank r reports r + 1 successes of 10 one-object episodes.
    env = runner.env
    env.episode_stats.zero_()
    env.episode_stats[1, 0] = torch.tensor([rank + 1.0, 10.0])
    table = runner.success_table()
    env.curriculum_stats[1, 1] += torch.tensor([2.0 * (rank + 1), 4.0])
    before = runner.curriculum_stats.clone()
    runner.sync_curriculum()
    params = torch.cat([p.detach().reshape(-1) for p in runner.agent.policy.parameters()]
                       + [p.detach().reshape(-1) for p in runner.agent.critic.parameters()])
    torch.save({"params": params, "table": table, "curriculum_added": runner.curriculum_stats - before,
                "iteration": runner.iteration, "env_steps": runner.env_steps, "updates": runner.agent.updates,
                "first_obs": env.reset().tokens.clone()}, os.path.join(out_dir, f"rank{rank}.pt"))
    shutdown_distributed()
