"""Tiny training runs on the toy env, for the tests of the trainer's plumbing (not of learning)."""

from __future__ import annotations

TINY_TOY_YAML = ("network: {width: 16, heads: 2, layers: 1, feedforward: 16, head_hidden: 16}\n"
                 "sac: {batch_size: 32}\nreplay: {capacity: 4096}\n"
                 "train: {warmup_steps: 2, update_ramp: 0, log_every: 2}\ntoy: {scene: {max_objects: 2}}\n")
"""A small network and replay, 8 worlds, a log line every 2 iterations (8 x 2 env steps)."""


def tiny_toy_runner(log_dir, iterations: int, distributed=None, flags: tuple[str, ...] = ()):
    """A runner of ``iterations`` iterations on 8 toy worlds on the CPU, logging to ``log_dir``
    (its YAML is written beside it, as ``<log_dir>.yaml``); ``flags``: more of the command line."""
    from train.config import load_config, parse_args
    from train.runner import build_runner

    yaml = f"{log_dir}.yaml"
    with open(yaml, "w") as f:
        f.write(TINY_TOY_YAML)
    args = parse_args(["--env", "toy", "--device", "cpu", "--num-envs", "8", "--max-iterations", str(iterations),
                           "--log-dir", str(log_dir), "--config", yaml, *flags])
    return build_runner(load_config(args), distributed)
