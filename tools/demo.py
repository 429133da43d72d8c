"""Run the scripted expert (``bimanual_newton.expert``) on a fixed task and report every episode.

Proves the task is solvable in our physics: the expert picks blocks, hands them over above the
gap and places them at their goals, in the policy's own action space. ``--task`` fixes the
curriculum: ``local`` (every goal on the block's own table), ``handover`` (every goal on the
other table) or ``mixed`` (opposite-goal probability ``CurriculumConfig.opposite_initial``);
``--objects`` blocks per episode, ``--gap`` the table gap (+ up to 1 cm jitter per world).
Runs ``--episodes`` episodes (default: one per world; each world contributes its first
episodes) and prints one line per episode (world, success, control steps, blocks, handovers
in the episode, handovers the expert completed, goals too high to be met by a block set on the
table, why it ended), then the success rate, the failures by end reason, the mean length of the
successes and the solver's health (capacity overflows, worlds that hit an iteration limit, peak
constraint rows and contacts).
``--export-usd PATH`` records the rollout of ``--usd-worlds`` with ``bimanual_newton.usd.UsdRecorder``
(one frame per control step) and writes it when done.

Success: every episode line says ``success 1``; a 1-block local episode takes ~25 control steps,
a 1-block handover ~47 (the time limit is 100 per block; CPU, 2 worlds: ~0.2-0.35 s per step);
the last line names the USD file and its prim count when ``--export-usd`` is given.

    python -m tools.demo --device cpu --num-envs 2 --task handover --export-usd demo.usda
    python -m tools.demo --device cpu --num-envs 2 --task local --objects 2 --episodes 4
    python -m tools.demo --device cuda --num-envs 256 --task mixed --objects 4 --gap 0.2
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass

import torch

from bimanual_newton import CurriculumConfig, EnvConfig, make_env
from bimanual_newton.expert import ExpertConfig, ScriptedExpert
from bimanual_newton.cli import (
    ArgumentParser, add_common_args, add_scene_args, add_sim_args, check_device, configure_warp, one_line_errors, scene_config,
    sim_config, usage_error,
)
from bimanual_newton.config import SimConfig
from scenes.config import SceneConfig
from scenes.layout import END_REASONS, resting_height

OPPOSITE = {"local": 0.0, "handover": 1.0, "mixed": CurriculumConfig().opposite_initial}
"""Opposite-goal probability of each ``--task``."""


@dataclass
class Episode:
    world: int
    success: bool
    length: int
    objects: int
    handovers: int
    """Blocks whose goal is on the other table."""
    expert_handovers: int
    """Handovers the expert completed."""
    end: str
    """Why it ended (``scenes.layout.END_REASONS``)."""
    high_goals: int
    """Goals higher above the resting height than d_eps: only a hand holding the block there reaches
    them (at most one per table, see ``TaskConfig.air_goal_prob``)."""


def high_goals(env, obs) -> torch.Tensor:
    """(N,) number of goals more than d_eps above the resting height."""
    rest_z = resting_height(env.config.scene.object_size)
    high = (obs.object_mask > 0.5) & (obs.desired_goal[..., 2] > rest_z + env.config.task.success_distance)
    return high.sum(-1).cpu()


def task_config(task: str, objects: int, gap: float, seed: int = 0, sim: SimConfig | None = None,
                scene: SceneConfig | None = None) -> EnvConfig:
    """EnvConfig of a fixed curriculum (``CurriculumConfig.fixed``): ``objects`` blocks, ``task``'s
    opposite-goal probability, ``gap``."""
    if task not in OPPOSITE:
        raise ValueError(f"task must be one of {sorted(OPPOSITE)}, got {task!r}")
    curriculum = CurriculumConfig.fixed(gap=gap, objects=objects, opposite=OPPOSITE[task])
    return EnvConfig(curriculum=curriculum, sim=sim or SimConfig(), scene=scene or SceneConfig(), seed=seed)


def run_episodes(env, expert: ScriptedExpert, episodes: int, recorder=None) -> list[Episode]:
    """Step ``env`` with ``expert`` from a reset until each world finished ceil(episodes / N) episodes.

    Returns the first ``episodes`` episodes (world-major within each round). ``recorder.record``
    gets ``env.sim.state_0`` after every step.
    """
    n = env.num_envs
    per_world = math.ceil(episodes / n)
    obs = env.reset()
    expert.reset()
    if recorder is not None:
        recorder.record(env.sim.state_0)
    high = high_goals(env, obs)
    finished = torch.zeros(n, dtype=torch.long)
    results: list[list[Episode]] = [[] for _ in range(n)]
    while int(finished.min()) < per_world:
        # The info views hold the new episode's counts once a world has reset: read them first.
        objects = env.info["num_objects"].cpu().clone()
        handovers = env.info["num_handovers"].cpu().clone()
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        if recorder is not None:
            recorder.record(env.sim.state_0)
        done = (terminated | truncated).cpu()
        if bool(done.any()):
            length = info["episode_length"].cpu()
            end = info["end_reason"].cpu()
            moved = expert.handovers_done.cpu()
            for w in torch.nonzero(done).flatten().tolist():
                if finished[w] < per_world:
                    results[w].append(Episode(w, bool(terminated[w]), int(length[w]), int(objects[w]),
                                              int(handovers[w]), int(moved[w]), END_REASONS[int(end[w])], int(high[w])))
                finished[w] += 1
            high = torch.where(done, high_goals(env, obs), high)  # the episodes that just started
        expert.reset(terminated | truncated)
    rounds = [results[w][r] for r in range(per_world) for w in range(n)]
    return rounds[:episodes]


def check_arguments(args):
    """The flags' ranges before anything is built (:func:`bimanual_newton.cli.usage_error` otherwise)."""
    max_objects = SceneConfig().max_objects
    if args.num_envs < 1:
        raise usage_error(f"--num-envs must be >= 1, got {args.num_envs}")
    if not 1 <= args.objects <= max_objects:
        raise usage_error(f"--objects must be in [1, {max_objects}], got {args.objects}")
    if not 0.0 <= args.gap < math.inf:
        raise usage_error(f"--gap must be >= 0 m and finite, got {args.gap}")
    if args.episodes is not None and args.episodes < 1:
        raise usage_error(f"--episodes must be >= 1, got {args.episodes}")
    if args.usd_worlds != "all":
        try:
            worlds = [int(w) for w in args.usd_worlds.split(",")]
        except ValueError:
            worlds = [-1]
        if not all(0 <= w < args.num_envs for w in worlds):
            raise usage_error(f"--usd-worlds must be 'all' or indices in [0, {args.num_envs}), got {args.usd_worlds!r}")


def main(argv: list[str] | None = None):
    parser = ArgumentParser(description=__doc__.split("\n\n")[0])
    add_common_args(parser)
    parser.add_argument("--num-envs", type=int, default=2)
    parser.add_argument("--task", choices=sorted(OPPOSITE), default="handover")
    parser.add_argument("--objects", type=int, default=1, help="blocks per episode")
    parser.add_argument("--gap", type=float, default=CurriculumConfig.gap_initial,
                        help=f"table gap [m] (default {CurriculumConfig.gap_initial:g}: CurriculumConfig.gap_initial)")
    parser.add_argument("--episodes", type=int, default=None, help="episodes to run (default: one per world)")
    parser.add_argument("--seed", type=int, default=EnvConfig.seed, help="EnvConfig.seed of the episodes")
    parser.add_argument("--handover-first", action="store_true", help="expert: handover blocks before local ones")
    parser.add_argument("--export-usd", default=None, metavar="PATH", help="write the rollout to this USD file")
    parser.add_argument("--usd-worlds", default="0", help="comma-separated worlds to record, or 'all'")
    parser.add_argument("--quiet", action="store_true", help="no line per episode")
    add_sim_args(parser)
    add_scene_args(parser)
    args = parser.parse_args(argv)
    configure_warp(args)
    check_arguments(args)

    t0 = time.perf_counter()
    with one_line_errors(parser.prog):  # the configs' range checks: one line, exit 2
        check_device(args.device)
        config = task_config(args.task, args.objects, args.gap, args.seed, sim_config(args), scene_config(args))
        env = make_env(args.num_envs, args.device, config)
    expert = ScriptedExpert(env, ExpertConfig(handover_first=args.handover_first))
    recorder = None
    if args.export_usd:
        from bimanual_newton.usd import UsdRecorder

        worlds = None if args.usd_worlds == "all" else [int(w) for w in args.usd_worlds.split(",")]
        recorder = UsdRecorder(env.sim.model, worlds=worlds, fps=1.0 / env.config.sim.control_dt)
    t1 = time.perf_counter()
    episodes = run_episodes(env, expert, args.episodes or args.num_envs, recorder)
    t2 = time.perf_counter()
    if not args.quiet:
        for e in episodes:
            print(f"world {e.world:4d}  success {int(e.success)}  steps {e.length:4d}  objects {e.objects}  "
                  f"handovers {e.handovers}  expert handovers {e.expert_handovers}  high goals {e.high_goals}  "
                  f"end: {e.end}")
    wins = [e for e in episodes if e.success]
    mean_len = sum(e.length for e in wins) / max(len(wins), 1)
    steps = len(recorder.frames) - 1 if recorder is not None else None
    print(f"task {args.task}, {args.objects} objects, gap {args.gap:.2f} m: success {len(wins)}/{len(episodes)} "
          f"= {len(wins) / len(episodes):.2f}, "
          f"mean steps of successes {mean_len:.1f}; "
          f"build {t1 - t0:.1f} s, rollout {t2 - t1:.1f} s" + (f" ({steps} control steps)" if steps else ""))
    failures = Counter(e.end for e in episodes if not e.success)
    if failures:
        print("failures by end reason: " + ", ".join(f"{reason} {count}" for reason, count in failures.most_common()))
    h = env.sim.read_health()
    print(f"solver: capacity overflow in {len(h.overflow)} worlds, iteration limit hit in {h.unconverged_worlds} "
          f"worlds, peak {h.peak_rows}/{env.config.sim.constraints_per_world} constraint rows in a world, peak "
          f"{h.peak_contacts / env.num_envs:.1f}/{env.config.sim.contacts_per_world} contacts per world (mean)")
    if recorder is not None:
        prims = recorder.save(args.export_usd)
        print(f"wrote {args.export_usd}: {len(recorder.frames)} frames, {prims} prims")


if __name__ == "__main__":
    main()
