"""The scripted expert as the policy of a training-style run: how far it drives the curricula.

One env at today's defaults (the curricula move on success, from 1 block at gap 0.10) stepped by
``bimanual_newton.expert.ScriptedExpert`` until ``--max-minutes`` or every curriculum reached its
final value (gap ``gap_final``, opposite-goal ``opposite_final``, ``objects_final`` blocks). A
perfect-enough policy must climb all the way, so this shows whether the rules (above all the
object-count rule) let a policy that succeeds pass every count. Every ``--progress-s`` seconds
one line (minutes, env steps, gap, opposite-goal probability, object count, success of the
episodes since the last line) and, with ``--out``, one JSON line per progress point; ``--png``
draws the curriculum values against minutes and env steps.

    python -m benchmarks.expert_curriculum --device cuda --num-envs 4096 --max-minutes 8.5 --out curr.jsonl --png curr.png
    python -m benchmarks.expert_curriculum --device cpu --num-envs 4 --max-steps 60 --min-episodes 2
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

import torch

from kernels.curriculum import CURRICULUM_NAMES as CURRICULUM_KEYS  # gap, opposite-goal probability, object count


def finished(values: dict[str, float], curriculum) -> bool:
    """Every curriculum at its final value."""
    return (values["table_gap"] >= curriculum.gap_final - 1e-6
            and values["opposite_goal_prob"] >= curriculum.opposite_final - 1e-6
            and values["object_count"] >= curriculum.objects_final - 1e-6)


def drive(env, expert, max_minutes: float, max_steps: int, progress_s: float, read_every: int = 10, out=None):
    """Step ``env`` with ``expert`` from a reset; returns the progress rows (one per progress point,
    the last at the end). Curriculum values and success are read every ``read_every`` steps (one
    host sync each), a row is written when ``progress_s`` seconds passed since the last."""
    curriculum = env.config.curriculum
    obs = env.reset()
    expert.reset()
    env.clear_episode_stats()
    start = last = time.perf_counter()
    rows, steps = [], 0
    while True:
        obs, _, terminated, truncated, _ = env.step(expert.act(obs))
        expert.reset(terminated | truncated)
        steps += 1
        if steps % read_every and steps < max_steps:
            continue
        now = time.perf_counter()
        values = env.curriculum_values
        done = finished(values, curriculum) or steps >= max_steps or now - start >= 60.0 * max_minutes
        if now - last >= progress_s or done:
            stats = env.episode_stats.sum(dim=(0, 1)).tolist()  # (successes, episodes) since the last row
            env.clear_episode_stats()
            row = {"minutes": (now - start) / 60.0, "env_steps": steps * env.num_envs,
                   **{k: values[k] for k in CURRICULUM_KEYS},
                   "success": stats[0] / stats[1] if stats[1] else None, "episodes": int(stats[1])}
            rows.append(row)
            success = "-" if row["success"] is None else f"{row['success']:.3f}"
            print(f"[expert_curriculum] {row['minutes']:6.2f} min | {row['env_steps']:>12,} env steps | gap "
                  f"{row['table_gap']:.3f} opp {row['opposite_goal_prob']:.2f} obj {row['object_count']:.3f} | "
                  f"success {success} ({row['episodes']} ep)", flush=True)
            if out is not None:
                out.write(json.dumps(row) + "\n")
                out.flush()
            last = now
        if done:
            return rows


def plot(rows: list[dict], path: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    for ax, x_key, x_label in zip(axes, ("minutes", "env_steps"), ("minutes", "env steps")):
        x = [r[x_key] for r in rows]
        ax.plot(x, [r["object_count"] for r in rows], label="object count")
        ax.plot(x, [10 * r["table_gap"] for r in rows], label="table gap [dm]")
        ax.plot(x, [r["opposite_goal_prob"] for r in rows], label="opposite-goal probability")
        ax.set_xlabel(x_label)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle("curricula driven by the scripted expert")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None):
    from bimanual_newton import EnvConfig, make_env
    from bimanual_newton.cli import ArgumentParser, check_device, configure_warp, one_line_errors, usage_error
    from bimanual_newton.expert import ScriptedExpert

    p = ArgumentParser(prog="python -m benchmarks.expert_curriculum", description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:N (default: CUDA when available)")
    p.add_argument("--num-envs", type=int, default=4096)
    p.add_argument("--max-minutes", type=float, default=8.5, help="wall-clock limit, build excluded")
    p.add_argument("--max-steps", type=int, default=10 ** 9, help="control-step limit")
    p.add_argument("--progress-s", type=float, default=30.0, help="seconds between progress lines")
    p.add_argument("--min-episodes", type=int, default=None,
                   help="CurriculumConfig.min_episodes (default: the config's; small for tiny CPU runs)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="append one JSON line per progress point here")
    p.add_argument("--png", default=None, help="draw the curricula against minutes and env steps here")
    p.add_argument("--verbose", action="store_true", help="show Warp's module-load lines")
    args = p.parse_args(argv)
    configure_warp(args)
    with one_line_errors(p.prog):
        if args.num_envs < 1 or args.max_steps < 1 or args.max_minutes <= 0 or args.progress_s < 0:
            raise usage_error(f"--num-envs and --max-steps must be >= 1, --max-minutes > 0 and --progress-s >= 0, got "
                              f"{args.num_envs}, {args.max_steps}, {args.max_minutes}, {args.progress_s}")
        check_device(args.device)
        config = EnvConfig(seed=args.seed)
        if args.min_episodes is not None:
            config = replace(config, curriculum=replace(config.curriculum, min_episodes=args.min_episodes))
        env = make_env(args.num_envs, args.device, config)
    expert = ScriptedExpert(env)
    out = open(args.out, "a") if args.out else None
    try:
        with torch.no_grad():
            rows = drive(env, expert, args.max_minutes, args.max_steps, args.progress_s, out=out)
    finally:
        if out is not None:
            out.close()
    if args.png:
        print(f"wrote {plot(rows, args.png)}")
    return rows


if __name__ == "__main__":
    main()
