"""Evaluate checkpoints (and the scripted expert) the way the paper reports: Table II (success by
number of blocks) and Table I (episode length by number of handovers), beside its numbers.

For each block count of ``--objects`` and each handover count 0..n, fixed-curriculum rounds of one
episode per world (deterministic policy, no host sync per step) run until every (blocks, handovers)
stratum has ``--episodes`` episodes (``train.evaluation.strata``); each episode's own goals decide
its stratum. Several checkpoints (seeds) give mean ± std over checkpoints; ``--phasic`` checkpoints
(the phasic-mask variant) are a group of their own, shown beside them in Table I. ``--expert``
evaluates ``bimanual_newton.expert.ScriptedExpert`` through the same code.

Writes into ``--out``: ``table2.md``/``.csv``, ``table1.md``/``.csv``, ``results.json`` (every count of
every checkpoint, the summaries, the settings), ``table2.png``/``table1.png``. ``--usd DIR`` and
``--video DIR`` write the first success and first failure of every stratum among the first
``--record-worlds`` worlds of each target's first round as USD stages and GIF animations.

Each checkpoint is read once; SAC actors come from ``train.policy.policy_from_state``, a checkpoint
with ``"algorithm": "ppo"`` from ``train.ppo.ppo_policy_from_state``. The env is built from the checkpoint's env config (the
expert: defaults and the scene/sim flags), with the fixed curriculum at ``--gap``.

    python -m train.evaluate --expert --device cpu --num-envs 2 --episodes 2 --objects 1 --out runs/eval_cpu
    python -m train.evaluate --expert --num-envs 4096 --episodes 4096 --objects 1,2,3,4,5,6,7,8 --gap 0.30 \\
        --out runs/eval_expert --video runs/eval_expert/video
    python -m train.evaluate runs/sac_s0/best.pt runs/sac_s1/best.pt --num-envs 4096 --episodes 4096 --out runs/eval_sac
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from bimanual_newton import EnvConfig, make_env
from bimanual_newton.cli import ArgumentParser, one_line_errors
from bimanual_newton.cli import add_common_args, add_scene_args, add_sim_args, configure_warp, scene_config, sim_config
from bimanual_newton import config as env_config  # defaults read as env_config.X (tests patch EnvConfig)
from scenes.config import SceneConfig

from .checkpoint import load_checkpoint_file, upgrade_configs
from .demos import expert_for
from .evaluation.clips import pick_clips, recorded_bodies, save_clips
from .evaluation.plots import plot_tables
from .evaluation.strata import Counts, evaluate_strata
from .evaluation.tables import load_paper, summarize, write_json, write_tables
from .policy import policy_from_state

PROG = "python -m train.evaluate"
PPO_MODULE = "train.ppo"
"""Reads checkpoints with ``"algorithm": "ppo"``: ``ppo_policy_from_state(state, device, path) -> policy(obs)``."""


def read_evaluated_checkpoint(path: str) -> tuple[dict, dict | None]:
    """(the checkpoint read once onto the CPU, its env config as plain data or None), checked for what
    :func:`checkpoint_policy` needs: a known ``"algorithm"`` (absent: SAC), an importable PPO reader,
    a sim-env run."""
    state = load_checkpoint_file(path, "cpu")
    algorithm = state.get("algorithm", "sac")
    if algorithm == "sac":
        upgrade_configs(state.get("configs") or {})
    env = (state.get("configs") or {}).get("env")
    if algorithm == "ppo":
        try:
            importlib.import_module(PPO_MODULE)
        except ImportError as e:
            raise RuntimeError(f"{path} is a PPO checkpoint (\"algorithm\": \"ppo\"); reading it needs "
                               f"{PPO_MODULE}.ppo_policy_from_state, but {PPO_MODULE} could not be imported: {e}") from e
    elif algorithm != "sac":
        raise ValueError(f"{path}: unknown checkpoint algorithm {algorithm!r} (known: sac, ppo)")
    elif (state.get("configs") or {}).get("train", {}).get("env", "sim") != "sim":
        raise ValueError(f"{path} was trained on the toy env; train.evaluate evaluates on the sim env only")
    return state, env


def checkpoint_policy(path: str, state: dict, device) -> Callable:
    """``policy(obs) -> (N, 8)`` on ``device`` from a checkpoint :func:`read_evaluated_checkpoint` read."""
    if state.get("algorithm", "sac") == "ppo":
        return importlib.import_module(PPO_MODULE).ppo_policy_from_state(state, device, path)
    return policy_from_state(state, device)


def expert_policy(env) -> Callable:
    """The scripted expert as ``policy(obs)`` with its ``reset(mask=None)`` (:func:`train.demos.expert_for`)."""
    return expert_for(env)


def evaluation_config(base: EnvConfig, objects: list[int], gap: float, seed: int) -> EnvConfig:
    """``base`` with a fixed curriculum at ``gap`` whose time limits fit ``max(objects)`` blocks (the
    evaluation writes the block count and opposite-goal probability before each round)."""
    most = float(max(objects))
    curriculum = dataclasses.replace(base.curriculum, mode="fixed", gap_initial=gap, gap_final=max(gap, base.curriculum.gap_final),
                                     opposite_initial=0.0, opposite_final=1.0, objects_initial=most, objects_final=most)
    return dataclasses.replace(base, curriculum=curriculum, seed=seed)


def time_limit_note(config: EnvConfig) -> str:
    """The table header's note on the time limit: none for ours (``steps_per_object`` x blocks), the
    reference's (x slots) named when ``TaskConfig.time_limit_per_slot`` is set, episode lengths then
    comparable with the paper's."""
    task = config.task
    if not task.time_limit_per_slot:
        return ""
    return (f" Time limit {task.steps_per_object} steps x {config.scene.max_objects} slots, the reference's "
            f"(TaskConfig.time_limit_per_slot).")


@dataclass
class Report:
    counts: dict[str, dict[str, Counts]]
    """{group: {checkpoint: counts}}."""
    summaries: dict[str, dict]
    written: list[Path]


def parse_objects(parser: argparse.ArgumentParser, text: str, most: int) -> list[int]:
    try:
        values = sorted({int(v) for v in text.split(",") if v.strip()})
    except ValueError:
        parser.error(f"--objects: {text!r} is not a comma-separated list of integers (allowed: 1..{most})")
    if not values:
        parser.error(f"--objects: {text!r} names no block count (allowed: 1..{most})")
    for v in values:
        if not 1 <= v <= most:
            parser.error(f"--objects: {v} is out of range, allowed 1..{most} (SceneConfig.max_objects)")
    return values


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(parser)
    parser.add_argument("checkpoints", nargs="*", help="SAC or PPO checkpoints (seeds of one method: mean ± std)")
    parser.add_argument("--expert", action="store_true", help="evaluate the scripted expert")
    parser.add_argument("--phasic", nargs="+", default=[], metavar="CHECKPOINT",
                        help="checkpoints of the phasic-mask variant, shown beside ours in Table I")
    parser.add_argument("--num-envs", type=int, default=64, help="worlds (one episode each per round)")
    parser.add_argument("--episodes", type=int, default=64, help="episodes per (blocks, handovers) stratum")
    parser.add_argument("--objects", default="1,2,4,8", help="comma-separated block counts")
    gap = env_config.CurriculumConfig.gap_final  # the widest gap trained
    parser.add_argument("--gap", type=float, default=gap,
                        help=f"table gap [m] (default {gap:g}: CurriculumConfig.gap_final)")
    parser.add_argument("--seed", type=int, default=env_config.EnvConfig.seed,
                        help="EnvConfig.seed of the evaluation episodes")
    parser.add_argument("--max-minutes", type=float, default=0.0,
                        help="per policy: start no round after this (0: none); short strata keep what they have")
    parser.add_argument("--check-every", type=int, default=16, help="steps between 'all worlds finished?' reads")
    parser.add_argument("--out", default="runs/eval", help="directory of the tables, JSON and plots")
    parser.add_argument("--usd", default=None, metavar="DIR", help="write chosen episodes as USD here")
    parser.add_argument("--video", default=None, metavar="DIR", help="write chosen episodes as GIF here")
    parser.add_argument("--safety", action="store_true", help="evaluate under the safety constraints "
                        "(SafetyConfig: the safe TCP box and the finger force measurement); a checkpoint "
                        "fine-tuned with them has them already")
    parser.add_argument("--record-worlds", type=int, default=4, help="worlds recorded for --usd/--video")
    add_sim_args(parser)
    add_scene_args(parser)
    args = parser.parse_args(argv)
    if not args.checkpoints and not args.phasic and not args.expert:
        parser.error("nothing to evaluate: give checkpoints, --phasic checkpoints or --expert")
    for name, low in (("num_envs", 1), ("episodes", 1), ("check_every", 0), ("record_worlds", 1)):
        if getattr(args, name) < low:
            parser.error(f"--{name.replace('_', '-')}: {getattr(args, name)} is out of range, allowed >= {low}")
    if args.max_minutes < 0:
        parser.error(f"--max-minutes: {args.max_minutes} is out of range, allowed >= 0")
    if not 0.0 <= args.gap <= 1.0:
        parser.error(f"--gap: {args.gap} is out of range, allowed [0, 1] m (CurriculumConfig.gap_initial)")
    args.objects = parse_objects(parser, args.objects, SceneConfig().max_objects)
    return args


def main(argv: list[str] | None = None, on_round: Callable | None = None) -> Report:
    """Run the evaluation; ``on_round(group, name, blocks, handovers, round)`` sees every round (tests)."""
    args = parse_args(argv)
    configure_warp(args)
    with one_line_errors(PROG):  # every checkpoint checked before any env is built: one line, exit 2
        checked = {name: read_evaluated_checkpoint(name) for name in dict.fromkeys(args.checkpoints + args.phasic)}
    jobs = [("expert", "expert")] * args.expert + [("ours", c) for c in args.checkpoints] + [("phasic", c) for c in args.phasic]
    envs: dict[str, object] = {}
    counts: dict[str, dict[str, Counts]] = {}
    written: list[Path] = []
    device_name = None
    notes: dict[str, None] = {}  # the time-limit notes of the configs evaluated, once each
    for group, name in jobs:
        if group == "expert":
            base = EnvConfig(sim=sim_config(args), scene=scene_config(args))
        else:
            state, data = checked[name]
            base = EnvConfig.from_dict(data) if data is not None else EnvConfig()
        if args.safety:
            base = dataclasses.replace(base, safety=dataclasses.replace(base.safety, enabled=True))
        config = evaluation_config(base, args.objects, args.gap, args.seed)
        notes[time_limit_note(config)] = None
        key = json.dumps(dataclasses.asdict(config), sort_keys=True, default=str)
        if key not in envs:
            t0 = time.perf_counter()
            envs[key] = make_env(args.num_envs, args.device, config)
            print(f"env: {args.num_envs} worlds on {envs[key].torch_device} in {time.perf_counter() - t0:.1f} s", flush=True)
        env = envs[key]
        policy = expert_policy(env) if group == "expert" else checkpoint_policy(name, state, env.torch_device)
        if torch.device(env.torch_device).type == "cuda":
            device_name = torch.cuda.get_device_name(torch.device(env.torch_device))
        model, clips = env.sim.model, {}
        record = recorded_bodies(model, args.record_worlds) if (args.usd or args.video) else None

        def seen(n, h, episodes, group=group, name=name, model=model, clips=clips):
            pick_clips(model, episodes, clips)
            if on_round is not None:
                on_round(group, name, n, h, episodes)

        print(f"{group}: {name}", flush=True)
        counts.setdefault(group, {})[name] = evaluate_strata(env, policy, args.objects, args.episodes, args.gap,
                                                             args.max_minutes, args.check_every, record, seen)
        c = counts[group][name]
        if config.safety.enabled:
            print(f"finger force over {config.safety.finger_force_limit:g} N in {c.over_force_steps}/{c.episode_steps} "
                  f"episode steps ({c.over_force_steps / max(c.episode_steps, 1):.4f})", flush=True)
        prefix = f"{group}_" if group == "expert" else f"{group}_{Path(name).parent.name}_{Path(name).stem}_"
        written += save_clips(model, clips, 1.0 / env.config.sim.control_dt, args.usd, args.video, prefix)

    paper = load_paper()
    summaries = {g: summarize(list(by.values()), args.objects) for g, by in counts.items()}
    header = (f"Fixed curriculum at gap {args.gap:.2f} m, {args.num_envs} worlds, {args.episodes} episodes asked per "
              f"(blocks, handovers) stratum, deterministic policy, seed {args.seed}, device "
              f"{device_name or args.device or 'default'}; groups: "
              + "; ".join(f"{g}: {', '.join(by)}" for g, by in counts.items()) + ". Mean ± std over checkpoints."
              + "".join(notes))
    out = Path(args.out)
    written += write_tables(out, summaries, args.objects, paper, header)
    settings = {k: v for k, v in vars(args).items() if "." not in k and k != "flags_typed"}
    settings.update(sim=dataclasses.asdict(sim_config(args)), scene=dataclasses.asdict(scene_config(args)))
    write_json(out / "results.json", counts, summaries, {**settings, "device_name": device_name})
    written.append(out / "results.json")
    written += plot_tables(out, summaries, args.objects, paper)
    print((out / "table2.md").read_text())
    print((out / "table1.md").read_text())
    print("wrote " + ", ".join(str(p) for p in written))
    return Report(counts, summaries, written)


if __name__ == "__main__":
    main()
