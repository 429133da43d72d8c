"""Record a short CPU rollout (observations, rewards, ends) to compare code versions bit for bit.

Two worlds, 30 control steps of seeded random actions, then a fresh env stepped 30 times by the
scripted expert (2 blocks, mixed goals). A refactor that must not change behaviour writes the
same file before and after:

    python -m benchmarks.rollout_fingerprint --out before.npz      # on the old commit
    python -m benchmarks.rollout_fingerprint --out after.npz --compare before.npz

``--compare`` exits 1 naming the first array and step that differ.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

KEYS = ("policy", "tokens", "object_mask", "reward", "terminated", "truncated", "end_reason", "final_policy")


def _record(env, act, steps: int) -> dict[str, np.ndarray]:
    rows: dict[str, list[np.ndarray]] = {k: [] for k in KEYS}
    obs = env.reset()
    for t in range(steps):
        obs, reward, terminated, truncated, info = env.step(act(obs, t))
        rows["policy"].append(obs.policy.cpu().numpy().copy())
        rows["tokens"].append(obs.tokens.cpu().numpy().copy())
        rows["object_mask"].append(obs.object_mask.cpu().numpy().copy())
        rows["reward"].append(reward.cpu().numpy().copy())
        rows["terminated"].append(terminated.cpu().numpy().copy())
        rows["truncated"].append(truncated.cpu().numpy().copy())
        rows["end_reason"].append(info["end_reason"].cpu().numpy().copy())
        rows["final_policy"].append(info["final_observation"].policy.cpu().numpy().copy())
    return {k: np.stack(v) for k, v in rows.items()}


def record(steps: int = 30, link_collisions: bool | None = None, ready_starts: bool = False) -> dict[str, np.ndarray]:
    """``link_collisions`` overrides ``PandaConfig.link_collisions`` (None: the default);
    ``ready_starts``: every episode starts at READY_Q with no block in a hand (the older starts)."""
    from dataclasses import replace

    from bimanual_newton import EnvConfig, make_env
    from bimanual_newton.expert.scripted import ScriptedExpert
    from tools.demo import task_config

    def scene(config):
        if ready_starts:
            config = replace(config, task=replace(config.task, start_pose="ready", start_in_hand_prob=0.0))
        if link_collisions is None:
            return config
        return replace(config, scene=replace(config.scene, panda=replace(config.scene.panda, link_collisions=link_collisions)))

    out = {}
    env = make_env(2, "cpu", scene(EnvConfig()))
    gen = torch.Generator().manual_seed(0)
    random = torch.rand(steps, 2, 8, generator=gen) * 2 - 1
    out.update({f"random/{k}": v for k, v in _record(env, lambda obs, t: random[t], steps).items()})
    env = make_env(2, "cpu", scene(task_config("mixed", 2, 0.10, seed=1)))
    expert = ScriptedExpert(env)

    def act(obs, t):
        if t == 0:
            expert.reset()
        return expert.act(obs)

    out.update({f"expert/{k}": v for k, v in _record(env, act, steps).items()})
    return out


def compare(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> str | None:
    """None if every array is bit-identical (NaNs equal), else a line naming the first difference."""
    for key in sorted(set(a) | set(b)):
        if key not in a or key not in b:
            return f"{key}: present in only one file"
        x, y = a[key], b[key]
        if x.shape != y.shape:
            return f"{key}: shape {x.shape} vs {y.shape}"
        same = (x == y) | (np.isnan(x) & np.isnan(y)) if x.dtype.kind == "f" else x == y
        if not same.all():
            step = int(np.argwhere(~same)[0][0])
            return f"{key}: first difference at step {step}, max |diff| {np.nanmax(np.abs(x.astype(float) - y.astype(float))):.3g}"
    return None


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--compare", default=None, metavar="NPZ")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--link-collisions", choices=("on", "off"), default=None,
                        help="override PandaConfig.link_collisions (compare versions with different defaults)")
    parser.add_argument("--starts", choices=("reference", "ready"), default="reference",
                        help="ready: READY_Q starts, none in the hand (compare with commits before the random and in-hand starts)")
    args = parser.parse_args(argv)
    data = record(args.steps, None if args.link_collisions is None else args.link_collisions == "on",
                  ready_starts=args.starts == "ready")
    np.savez(args.out, **data)
    print(f"wrote {args.out}: {len(data)} arrays, {args.steps} steps each")
    if args.compare:
        diff = compare(dict(np.load(args.compare)), data)
        print("identical" if diff is None else f"DIFFERENT: {diff}")
        sys.exit(0 if diff is None else 1)


if __name__ == "__main__":
    main()
