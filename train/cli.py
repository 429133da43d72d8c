"""``python -m train`` (or ``python -m train.sac``): flags and YAML into config dataclasses, then env,
agent and runner. Quiet like the tools: Warp's module-load lines only with ``--verbose``.

A YAML file (``--config``) has one optional section per config: ``train``, ``sac``, ``network``,
``replay``, ``relabel``, ``env`` (:class:`bimanual_newton.EnvConfig`) and ``toy``
(:class:`bimanual_newton.toy.ToyConfig`); unknown keys are rejected by name. Settings layer, later ones
winning: the dataclass defaults, the checkpoint's configs (``--resume``), ``--preset``, the YAML
file, the flags given on the command line.

Bad input (a value out of range, a missing file, a device this machine lacks, a corrupt or
mismatching checkpoint) ends the program with one line on stderr and exit status 2
(:mod:`bimanual_newton.cli`); a run stopped by non-finite losses exits with status 1.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import os
import sys
import time

import torch

from bimanual_newton.cli import ArgumentParser, check_device, configure_warp, one_line_errors, usage_error
from bimanual_newton.config import EnvConfig, config_from_dict  # the project's one config loader

from .checkpoint import CheckpointError, check_resumable, config_changes, describe, read_checkpoint, saved_defaults
from .distributed import Distributed, init_distributed, shutdown_distributed
from .networks import ATTENTION_MODES, NetworkConfig
from .relabel import MOVED_RULES, RELABEL_MODES, RelabelConfig
from .replay import Batch, ReplayBuffer, ReplayConfig
from .runner import BEST_NAME, CHECKPOINT_NAME, NonFiniteLosses, Runner, TrainConfig, update_budget, updates_for_ratio
from .sac import COMPILE_MODES, SAC, UPDATE_MODES, SACConfig, check_one_process
from .symmetry import SYMMETRY_MODES

SECTIONS = {"train": TrainConfig, "sac": SACConfig, "network": NetworkConfig, "replay": ReplayConfig,
            "relabel": RelabelConfig}
PROG = "python -m train.sac"
FLAGS = {  # section -> {config field: flag}; the flag's argparse dest is its name less "--", "-" as "_"
    "train": {"env": "--env", "num_envs": "--num-envs", "device": "--device", "seed": "--seed",
              "max_minutes": "--max-minutes", "max_iterations": "--max-iterations", "log_dir": "--log-dir",
              "updates_per_iteration": "--updates-per-iteration",
              "replay_ratio": "--replay-ratio", "log_every": "--log-every",
              "checkpoint_minutes": "--checkpoint-minutes", "eval_every": "--eval-every",
              "eval_objects": "--eval-objects", "eval_gap": "--eval-gap", "eval_opposite": "--eval-opposite",
              "demos": "--demos", "demo_refresh": "--demo-refresh",
              "max_nonfinite_streak": "--max-nonfinite-streak", "overlap_collection": "--overlap-collection"},
    "sac": {"batch_size": "--batch-size", "compile": "--compile", "bf16": "--bf16", "tf32": "--tf32",
            "demo_fraction": "--demo-fraction", "compile_mode": "--compile-mode", "fused_adam": "--fused-adam", "update_mode": "--update-mode", "target_entropy": "--target-entropy",
            "log_alpha_clamp": "--log-alpha-clamp"},
    "network": {"symmetry": "--symmetry", "attention": "--attention"},
    "replay": {"capacity": "--capacity"},
    "relabel": {"mode": "--relabel", "moved_rule": "--moved-rule", "fresh_air_prob": "--fresh-air-prob"},
}
SAFETY_FLAGS = {"enabled": "--safety", "finger_force_limit": "--finger-force-limit", "force_penalty": "--force-penalty"}
"""``EnvConfig.safety`` fields set by flags."""
PRESETS = {
    "cpu": {"train": {"num_envs": 16, "log_every": 5},
            "sac": {"batch_size": 256},
            "network": {"width": 64, "heads": 4, "layers": 2, "feedforward": 128, "head_hidden": 64},
            "replay": {"capacity": 160_000}},
}
"""``--preset``: CPU-sized settings (16 worlds, batch 256, width-64 networks of 2 blocks, a
progress line every 5 iterations); the YAML and flags still override them."""


def parse_args(argv=None) -> argparse.Namespace:
    p = ArgumentParser(prog=PROG, description=__doc__.split("\n")[0] + " Symmetry-aware "
                       "SAC with object-centric relabelling (Li et al., ICRA 2023).")
    p.add_argument("--preset", choices=sorted(PRESETS), help="cpu: 16 worlds, batch 256, networks of width 64 with 2 "
                   "blocks, a progress line every 5 iterations (under the YAML and flags)")
    p.add_argument("--verbose", action="store_true", help="show Warp's module-load lines")
    p.add_argument("--max-nonfinite-streak", type=int, help="stop after this many updates in a row with a non-finite "
                   "loss, each skipped (default 20; 0: never)")
    p.add_argument("--env", choices=("sim", "toy"), help="sim: the Newton env (default); toy: bimanual_newton.toy")
    p.add_argument("--num-envs", type=int, help="parallel worlds (default 1024)")
    p.add_argument("--device", help="cpu, cuda, cuda:N (default: CUDA when available)")
    p.add_argument("--seed", type=int, help="seeds env episodes, network init and sampling (default 0)")
    p.add_argument("--max-minutes", type=float, help="training wall-clock limit (0: none)")
    p.add_argument("--max-iterations", type=int, help="iteration limit, counted over resumes (0: none)")
    p.add_argument("--log-dir", help=f"metrics.jsonl, TensorBoard scalars, {CHECKPOINT_NAME} and {BEST_NAME} "
                   "(the best evaluation's; default runs/sac)")
    p.add_argument("--resume", metavar="PATH", help="continue from a checkpoint (networks, optimisers, alpha, "
                   "curriculum, RNG, counters; the replay refills)")
    p.add_argument("--symmetry", choices=SYMMETRY_MODES, help="default both")
    p.add_argument("--attention", choices=ATTENTION_MODES, help="auto (default: the softmax by hand up to 8 "
                   "slots, fused above), sdpa or matmul: how attention is computed (a speed choice, the same function)")
    p.add_argument("--relabel", choices=RELABEL_MODES, help="default object")
    p.add_argument("--moved-rule", choices=MOVED_RULES, help="object relabelling keeps hindsight goals of objects that "
                   "moved from t to t' (window, default) or moved in step t or are at their goal (step)")
    p.add_argument("--fresh-air-prob", type=float, help="chance a fresh relabelled goal is in the air (default 0)")
    p.add_argument("--init-from", metavar="PATH", help="fine-tune: start from a trained checkpoint's networks, "
                   "optimisers and alpha with fresh counters in a log dir of its own (its settings are the defaults)")
    p.add_argument("--safety", action="store_true", default=None, help="safety-constrained fine-tuning: the safe TCP "
                   "box and the finger force cost (bimanual_newton.config.SafetyConfig)")
    p.add_argument("--finger-force-limit", type=float, help="with --safety: upward force on one finger allowed free "
                   "[N] (default 10)")
    p.add_argument("--force-penalty", type=float, help="with --safety: reward lost per N over the limit (default 0.02)")
    p.add_argument("--config", metavar="YAML", help="sections train, sac, network, replay, relabel, env, toy")
    p.add_argument("--batch-size", type=int, help="SAC batch (default 4096)")
    p.add_argument("--replay-ratio", type=float, help="draws per collected transition: batch x updates per iteration "
                   "/ (worlds x steps per iteration); sets the updates per iteration (default 32)")
    p.add_argument("--updates-per-iteration", type=int, help="gradient updates per env step of all worlds "
                   "(instead of --replay-ratio)")
    p.add_argument("--overlap-collection", action="store_true", default=None, help="step the env while the "
                   "iteration's updates run (CUDA: on a side stream; the updates see the replay before this step)")
    p.add_argument("--capacity", type=int, help="replay transitions (default 4e6)")
    p.add_argument("--log-every", type=int, help="iterations between progress lines")
    p.add_argument("--eval-every", type=int, help="iterations between deterministic evaluation episodes (0: none)")
    p.add_argument("--eval-objects", type=int, help="evaluate at this many blocks (default: the curriculum's count)")
    p.add_argument("--eval-gap", type=float, help="evaluate at this table gap [m] (default: the curriculum's)")
    p.add_argument("--eval-opposite", type=float, help="evaluate at this opposite-goal probability "
                   "(default: the curriculum's)")
    p.add_argument("--demos", type=int, metavar="N", help="seed the learner with the scripted expert: N transitions "
                   "collected in the training env before training (and on resume) into a demo replay (default 0: none)")
    p.add_argument("--demo-fraction", type=float, metavar="F", help="with --demos: share of every batch from the "
                   "demo replay (default 0.5)")
    p.add_argument("--demo-refresh", type=int, metavar="K", help="with --demos: collect them again every K iterations, "
                   "at the curricula of then (default 0: once)")
    p.add_argument("--checkpoint-minutes", type=float, help="minutes between checkpoints (default 10)")
    p.add_argument("--compile", action="store_true", default=None, help="torch.compile the networks")
    p.add_argument("--compile-mode", choices=COMPILE_MODES, help="torch.compile mode with --compile (default: default)")
    p.add_argument("--bf16", action="store_true", default=None, help="bf16 autocast (CUDA)")
    p.add_argument("--tf32", type=on_off, metavar="on|off", help="TF32 matmuls on CUDA (default on)")
    p.add_argument("--fused-adam", action="store_true", default=None, help="fused Adam kernels (CUDA)")
    p.add_argument("--update-mode", choices=UPDATE_MODES, help="auto (default: cuda_graph on one CUDA device, "
                   "else eager), eager, or cuda_graph: the update replayed from a captured CUDA graph")
    p.add_argument("--target-entropy", type=float, help="target entropy of the whole 8-dim action (default -8; "
                   "the reference: ln 8 = 2.0794 with --log-alpha-clamp -20 2)")
    p.add_argument("--log-alpha-clamp", type=float, nargs=2, metavar=("LOW", "HIGH"), help="clamp log alpha "
                   "after each alpha step (default: none)")
    return p.parse_args(argv)


def build_configs(args: argparse.Namespace, saved: dict | None = None) -> dict:
    """Every config dataclass from the layers: defaults, ``saved`` (a checkpoint's sections), the
    preset, the YAML file, the flags. ValueError / TypeError name the field, the value and the range."""
    data = dict(saved or {})
    if (data.get("train") or {}).get("env") == "toy" and "env" in data:
        data["toy"] = data.pop("env")  # a toy run keeps its ToyConfig as configs["env"]
    for layer in (PRESETS.get(getattr(args, "preset", None)) or {}, read_yaml(args.config) if args.config else {}):
        data = merge(data, layer)
    flags = {section: flag_values(args, fields) for section, fields in FLAGS.items()}
    if flags["sac"]["log_alpha_clamp"] is not None:
        flags["sac"]["log_alpha_clamp"] = tuple(flags["sac"]["log_alpha_clamp"])
    configs = {}
    for name, cls in SECTIONS.items():
        values = {k: v for k, v in (data.get(name) or {}).items() if not saved or k in known_fields(cls)}
        check_types(cls, values, name)
        values.update({k: v for k, v in flags.get(name, {}).items() if v is not None})
        configs[name] = config_from_dict(cls, values, cls.__name__)
    given = {key for key in ("replay_ratio", "updates_per_iteration")
             if key in {**(data.get("train") or {}), **{k: v for k, v in flags["train"].items() if v is not None}}}
    if len(given) == 2 and configs["train"].updates_per_iteration:  # 0: from the ratio
        check_update_budget(configs["train"], configs["sac"].batch_size)
    check_capacity(configs["train"], configs["replay"])
    seed = configs["train"].seed
    safety = {k: v for k, v in flag_values(args, SAFETY_FLAGS).items() if v is not None}
    if safety and configs["train"].env != "sim":
        given = ", ".join(SAFETY_FLAGS[k] for k in safety)
        raise ValueError(f"{given}: the safety constraints are the sim env's (--env sim), not --env {configs['train'].env}")
    if configs["train"].env == "sim":
        env = dict(data.get("env") or {})
        if safety:
            env["safety"] = {**(env.get("safety") or {}), **safety}
        configs["env"] = EnvConfig.from_dict({"seed": seed, **env})
    else:
        from bimanual_newton.toy import ToyConfig

        configs["env"] = config_from_dict(ToyConfig, {"seed": seed, **(data.get("toy") or {})}, "ToyConfig")
    check_partner_hiding(configs)
    return configs


def on_off(text: str) -> bool:
    """argparse type of an on|off flag."""
    if text not in ("on", "off"):
        raise argparse.ArgumentTypeError(f"expected on or off, got {text!r}")
    return text == "on"


def flag_values(args: argparse.Namespace, fields: dict[str, str]) -> dict:
    """{config field: the value of its flag (None: not given)} for ``fields`` (field -> flag)."""
    return {field: getattr(args, flag[2:].replace("-", "_"), None) for field, flag in fields.items()}


def merge(base: dict, layer: dict) -> dict:
    """``base`` with ``layer``'s values on top, nested mappings merged key by key."""
    out = dict(base)
    for key, value in layer.items():
        out[key] = merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def read_yaml(path: str) -> dict:
    """The sections of a ``--config`` file (ValueError naming the file for a missing or bad one)."""
    import yaml

    if not os.path.isfile(path):
        raise ValueError(f"--config {path}: no such file")
    try:
        with open(path) as f:
            data = yaml.safe_load(f) or {}
    except (OSError, yaml.YAMLError) as e:
        raise ValueError(f"--config {path} is not readable YAML: {e}") from None
    if not isinstance(data, dict):
        raise ValueError(f"--config {path} must be a mapping of sections, got {type(data).__name__}")
    unknown = sorted(set(data) - set(SECTIONS) - {"env", "toy"})
    if unknown:
        raise ValueError(f"unknown config sections {unknown}; known: {sorted(SECTIONS) + ['env', 'toy']}")
    return data


def known_fields(cls) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


def check_types(cls, values: dict, section: str):
    """A YAML value of the wrong kind for its field (``num_envs: many``) as one clear TypeError."""
    defaults = cls()
    for name, value in values.items():
        default = getattr(defaults, name, None)
        if isinstance(default, bool):
            ok = isinstance(value, bool)
        elif isinstance(default, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(default, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        elif isinstance(default, str):
            ok = isinstance(value, str)
        else:
            continue
        if not ok:
            raise TypeError(f"{cls.__name__}.{name} ({section}.{name}) must be a {type(default).__name__}, got {value!r}")


def check_partner_hiding(configs: dict):
    """``TaskConfig.hide_partner_arm`` zeroes arm 1 in the env's observation, before any mirror map: a
    mirrored pass would see its own arm zeroed. Under symmetry the networks' own
    ``NetworkConfig.hide_partner`` is the human-robot mode."""
    task = getattr(configs.get("env"), "task", None)
    symmetry = configs["network"].symmetry
    if task is not None and task.hide_partner_arm and symmetry != "none":
        raise ValueError(f"TaskConfig.hide_partner_arm needs --symmetry none (got {symmetry}): it hides arm 1 before "
                         f"the mirror map; use network.hide_partner for the human-robot mode under symmetry")


def check_capacity(train: TrainConfig, replay: ReplayConfig):
    """The replay ring must hold at least one iteration of every world."""
    transitions = train.num_envs * train.steps_per_iteration
    if replay.capacity < transitions:
        raise ValueError(f"ReplayConfig.capacity must be >= {transitions} (one iteration: num_envs {train.num_envs} x "
                         f"steps_per_iteration {train.steps_per_iteration}), got {replay.capacity}")


def with_flag(message: str) -> str:
    """Prefix a config error with the flag of the field it names (``TrainConfig.num_envs`` -> ``--num-envs``)."""
    for section, fields in FLAGS.items():
        for field, flag in fields.items():
            if f"{SECTIONS[section].__name__}.{field} " in message:
                return f"{flag}: {message}"
    return message


def check_update_budget(train: TrainConfig, batch_size: int):
    """Both the replay ratio and the updates per iteration given: they must agree."""
    derived = updates_for_ratio(train.replay_ratio, train.num_envs * train.steps_per_iteration, batch_size)
    if derived != train.updates_per_iteration:
        raise ValueError(
            f"replay_ratio {train.replay_ratio} means {derived} updates per iteration at batch_size {batch_size} and "
            f"num_envs {train.num_envs} x steps_per_iteration {train.steps_per_iteration}, but updates_per_iteration "
            f"is {train.updates_per_iteration}: give one of the two")


def make_training_env(configs: dict, device: str):
    train = configs["train"]
    if train.env == "toy":
        from bimanual_newton.toy import ToyEnv

        return ToyEnv(train.num_envs, device, configs["env"])
    from bimanual_newton import make_env

    return make_env(train.num_envs, device, configs["env"])


def build_runner(configs: dict, distributed: Distributed | None = None) -> Runner:
    """Env, agent, replay and runner from configs; seeds torch first, so one seed is one run.

    Under ``torchrun`` (``distributed``) every rank builds the same networks (same seed) and its
    own env, whose episodes are seeded ``seed + rank``."""
    train = configs["train"]
    d = distributed or Distributed()
    check_one_process(configs["sac"], d.active)  # before the env is built
    torch.manual_seed(train.seed)
    if train.torch_threads > 0:
        torch.set_num_threads(train.torch_threads)
    device = train.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if d.active:
        configs = {**configs, "env": dataclasses.replace(configs["env"], seed=configs["env"].seed + d.rank)}
    env = make_training_env(configs, device)
    device = env.torch_device
    agent = SAC(configs["sac"], configs["network"], device, relabel=configs["relabel"], task=env.config.task,
                scene=env.config.scene, distributed=d)
    replay = ReplayBuffer(configs["replay"], env.num_envs, env.max_objects, device)
    return Runner(env, agent, replay, train, configs, d)


def main(argv=None):
    """``python -m train.sac``; bad input exits with status 2 and one line (see the module docstring)."""
    args = parse_args(argv)
    configure_warp(args)  # Warp's module-load lines only with --verbose
    with one_line_errors(PROG):
        try:
            if args.resume and args.init_from:
                raise ValueError(f"--resume {args.resume} and --init-from {args.init_from}: give one (--resume "
                                 "continues a run, --init-from starts a fine-tuning run from one)")
            start = args.resume or args.init_from
            saved = read_checkpoint(start) if start else None
            configs = build_configs(args, saved_defaults(saved) if saved else None)
            if args.init_from:
                configs["train"] = fine_tuning_log_dir(args.init_from, configs["train"], args.log_dir is not None)
            check_device(configs["train"].device)
            if saved:
                check_resumable(start, saved, configs)  # before the env is built
        except (ValueError, TypeError) as e:
            raise type(e)(with_flag(str(e))) from None
    distributed, device = init_distributed(configs["train"].device)
    with one_line_errors(PROG):
        try:
            check_one_process(configs["sac"], distributed.active)
        except ValueError as e:
            raise ValueError(with_flag(str(e))) from None
    if device is not None:
        configs["train"] = dataclasses.replace(configs["train"], device=device)
    try:
        with one_line_errors(PROG, (CheckpointError,)):
            runner = build_runner(configs, distributed)
            if args.resume:
                report_resume(args.resume, saved, configs, runner.load(args.resume), distributed.is_main)
            elif args.init_from and distributed.is_main:
                provenance = runner.init_from(args.init_from)
                print(f"fine-tuning from {args.init_from} ({saved['agent']['updates']:,} updates, written with "
                      f"{describe(provenance)}) into {runner.train.log_dir}"
                      f"{'; safety constraints on' if configs['env'].safety.enabled else ''}", flush=True)
            elif args.init_from:
                runner.init_from(args.init_from)
        if distributed.is_main:
            print(learner_line(runner), flush=True)
        if runner.device.type == "cpu" and distributed.is_main:
            print(cpu_estimate(runner, args.preset), flush=True)
        try:
            runner.run()
        except NonFiniteLosses as e:
            print(f"{PROG}: {e}; checkpoint {os.path.join(runner.train.log_dir, CHECKPOINT_NAME)}", file=sys.stderr,
                  flush=True)
            raise SystemExit(1) from None
        path = os.path.join(runner.train.log_dir, CHECKPOINT_NAME)  # run() saved it on the way out
        if distributed.is_main:
            print(f"checkpoint {path} at iteration {runner.iteration}"
                  f"{f' ({distributed.world_size} ranks)' if distributed.active else ''}", flush=True)
    finally:
        shutdown_distributed()
    return runner


def learner_line(runner: Runner) -> str:
    """How the updates will run: mode (and why), precision, batch and budget."""
    agent, sac = runner.agent, runner.agent.config
    cuda = runner.device.type == "cuda"
    precision = "bf16 autocast" if sac.bf16 and cuda else ("TF32" if sac.tf32 and cuda else "fp32")
    return (f"learner: {agent.update_mode} updates ({agent.update_mode_reason}), {precision}, batch {sac.batch_size}, "
            f"{runner.updates_per_iteration} per iteration (replay ratio {runner.replay_ratio:g}); the active token "
            f"slots only (of {runner.env.max_objects})")


def fine_tuning_log_dir(path: str, train: TrainConfig, given: bool) -> TrainConfig:
    """A fine-tuning run writes beside the checkpoint it starts from (``<its dir>/finetune``) unless
    ``--log-dir`` was given; never over that checkpoint."""
    log_dir = train.log_dir if given else os.path.join(os.path.dirname(os.path.abspath(path)), "finetune")
    if os.path.abspath(os.path.join(log_dir, CHECKPOINT_NAME)) == os.path.abspath(path):
        raise ValueError(f"--log-dir {log_dir}: the fine-tuning run would overwrite --init-from {path}; "
                         "give another --log-dir")
    return dataclasses.replace(train, log_dir=log_dir)


def report_resume(path: str, saved: dict, configs: dict, provenance: dict | None, main_rank: bool):
    """Say where the run resumes, what wrote the checkpoint, and which saved settings the flags changed."""
    if not main_rank:
        return
    current = {k: dataclasses.asdict(v) for k, v in configs.items()}
    _, changed = config_changes(saved.get("configs") or {}, current)
    c = saved["counters"]
    print(f"resumed {path} at iteration {c['iteration']}, {c['env_steps']:,} env steps (written with "
          f"{describe(provenance)})", flush=True)
    if changed:
        print(f"resume: the flags and YAML change {len(changed)} of the checkpoint's settings: {', '.join(changed)}",
              flush=True)


def cpu_estimate(runner: Runner, preset: str | None, probe_batch: int = 64) -> str:
    """What each iteration will cost on the CPU, measured before the run: two env steps (the run
    resets the env afterwards) and one update of a copy of the learner on a random batch of
    ``probe_batch`` rows, scaled to the batch size (an update's cost is about linear in it)."""
    env, agent = runner.env, runner.agent
    if agent.config.compile:
        return "CPU estimate: not measured under --compile"
    rng = torch.get_rng_state()
    action = torch.zeros(env.num_envs, env.num_actions, device=runner.device)
    env.reset()
    env.step(action)  # the first step may load modules
    start = time.perf_counter()
    env.step(action)
    env_s = time.perf_counter() - start
    probe = copy.deepcopy(agent)
    rows = min(probe_batch, agent.config.batch_size)
    batch = random_batch(rows, env.max_objects, runner.device)
    probe.update_batch(batch)  # Adam's state and first-call overheads
    start = time.perf_counter()
    probe.update_batch(batch)
    update_s = (time.perf_counter() - start) * agent.config.batch_size / rows
    torch.set_rng_state(rng)
    train = runner.train
    updates, _ = update_budget(train, env.num_envs, agent.config.batch_size)
    iteration_s = train.steps_per_iteration * env_s + updates * update_s
    net = agent.network_config
    line = (f"CPU estimate: {iteration_s:.2f} s per iteration once updates start (env step {env_s:.2f} s x "
            f"{train.steps_per_iteration} + {updates} updates x {update_s:.2f} s at batch {agent.config.batch_size}, "
            f"width {net.width}, {net.layers} blocks); a progress line every {train.log_every} iterations, "
            f"~{train.log_every * iteration_s:.0f} s")
    if preset is None and train.log_every * iteration_s > 60:
        line += f"; --preset cpu sets CPU-sized ones ({describe_preset('cpu')})"
    return line


def describe_preset(name: str) -> str:
    return ", ".join(f"{section}.{k} {v}" for section, values in PRESETS[name].items() for k, v in values.items())


def random_batch(rows: int, max_objects: int, device) -> Batch:
    """A batch of random transitions (for timing only)."""
    from bimanual_newton import spaces

    z = lambda *shape: torch.zeros(*shape, device=device)  # noqa: E731
    tokens = torch.randn(2, rows, max_objects, spaces.TOKEN_DIM, device=device)
    return Batch(tokens=tokens[0], next_tokens=tokens[1], mask=torch.ones(rows, max_objects, device=device),
                 action=torch.rand(rows, spaces.ACTION_DIM, device=device) * 2 - 1, reward=z(rows),
                 terminated=z(rows), truncated=z(rows), gap=z(rows),
                 row=torch.zeros(rows, dtype=torch.long, device=device),
                 world=torch.zeros(rows, dtype=torch.long, device=device))


if __name__ == "__main__":
    main()
