"""Record the toy learner's tensors after a short seeded CPU run, to compare code versions bit for bit.

``python -m train.sac --env toy`` for 40 iterations of 16 worlds with a small network, periodic
evaluation and demonstrations on (so the runner's loop, the evaluation and the demo path all run),
then every tensor of the checkpoint (networks, optimisers, alpha, RNG states, curricula), its
counters and the settings the command line made (every config field).
A refactor that must not change behaviour writes the same file before and after:

    python -m benchmarks.learner_fingerprint --out before.npz      # on the old commit
    python -m benchmarks.learner_fingerprint --out after.npz --compare before.npz

``--compare`` exits 1 naming the first array that differs (:func:`benchmarks.rollout_fingerprint.compare`).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

import numpy as np
import torch

from benchmarks.rollout_fingerprint import compare

RUN_YAML = """
network: {width: 16, heads: 2, layers: 1, feedforward: 32, head_hidden: 16}
sac: {batch_size: 64}
replay: {capacity: 4096}
train: {warmup_steps: 4, update_ramp: 0, log_every: 10, eval_every: 20, demos: 32, updates_per_iteration: 2}
toy: {scene: {max_objects: 2}}
"""


def flatten(value, prefix: str, out: dict[str, np.ndarray]):
    """Every tensor and number under ``value`` (nested dicts and lists) as ``out[path] = array``."""
    if isinstance(value, torch.Tensor):
        out[prefix] = value.detach().cpu().numpy()
    elif isinstance(value, dict):
        for key in sorted(value, key=str):
            flatten(value[key], f"{prefix}/{key}", out)
    elif isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            flatten(item, f"{prefix}/{i}", out)
    elif isinstance(value, (bool, int, float, str)) or value is None:
        out[prefix] = np.asarray("None" if value is None else value)


def record(iterations: int = 40) -> dict[str, np.ndarray]:
    from train.cli import main

    with tempfile.TemporaryDirectory() as tmp:
        config = os.path.join(tmp, "run.yaml")
        with open(config, "w") as f:
            f.write(RUN_YAML)
        log_dir = os.path.join(tmp, "run")
        main(["--env", "toy", "--device", "cpu", "--num-envs", "16", "--seed", "3", "--max-iterations",
              str(iterations), "--log-dir", log_dir, "--config", config])
        state = torch.load(os.path.join(log_dir, "checkpoint.pt"), weights_only=False)
    out: dict[str, np.ndarray] = {}
    flatten(state["agent"], "agent", out)
    counters = {k: v for k, v in state["counters"].items() if "seconds" not in k}  # wall-clock differs
    flatten(counters, "counters", out)
    for key in ("rng", "curriculum", "curriculum_stats", "configs"):  # configs: what the command line made
        flatten(state.get(key), key, out)
    out.pop("configs/train/log_dir")  # a fresh temporary folder each run
    return {k: np.atleast_1d(v) for k, v in out.items()}


def without(data: dict[str, np.ndarray], prefixes: list[str]) -> dict[str, np.ndarray]:
    """``data`` less the arrays whose key starts with one of ``prefixes`` (e.g. a config field a
    change removed on purpose) and less the log dir of files written before it was left out."""
    drop = (*prefixes, "configs/train/log_dir")
    return {k: v for k, v in data.items() if not k.startswith(drop)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--compare", default=None, metavar="NPZ")
    parser.add_argument("--iterations", type=int, default=40)
    parser.add_argument("--ignore", nargs="*", default=[], metavar="PREFIX",
                        help="leave out arrays whose key starts with PREFIX (e.g. configs/env/task/table_split)")
    args = parser.parse_args(argv)
    data = record(args.iterations)
    np.savez(args.out, **data)
    print(f"wrote {args.out}: {len(data)} arrays after {args.iterations} iterations")
    if args.compare:
        before = {k: np.atleast_1d(v) for k, v in np.load(args.compare).items()}
        diff = compare(without(before, args.ignore), without(data, args.ignore))
        print("identical" if diff is None else f"DIFFERENT: {diff}")
        sys.exit(0 if diff is None else 1)


if __name__ == "__main__":
    main()
