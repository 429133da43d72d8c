"""``python -m train.sac`` (or ``python -m train``): flags and YAML into config dataclasses, then env,
agent and runner. Quiet like the tools: Warp's module-load lines only with ``--verbose``.

Every field of every config is a flag, generated from the dataclass (:func:`bimanual_newton.config_flags.add_config_flags`):
``--<section>.<field>`` for the sections ``train``, ``sac``, ``network``, ``replay``, ``relabel``,
``env`` (:class:`bimanual_newton.EnvConfig`, nested: ``--env.task.steps-after-success``) and ``toy``
(:class:`bimanual_newton.toy.ToyConfig`, with ``--env toy``); its help is the field's docstring and
its default the dataclass's. The short flags of :data:`ALIASES` (``--num-envs``, ``--relabel``, ...)
are the same flags. A YAML file (``--config``) has the same sections; unknown keys are rejected by
name. Settings layer, later ones winning: the dataclass defaults, the checkpoint's configs
(``--resume``, ``--init-from``), ``--preset``, the YAML file, the flags given on the command line.

Bad input (a value out of range, a missing file, a device this machine lacks, a corrupt or
mismatching checkpoint) ends the program with one line on stderr naming the flag and exit status 2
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

from bimanual_newton import config_flags as flags
from bimanual_newton.cli import ArgumentParser, check_device, configure_warp, one_line_errors
from bimanual_newton.config import EnvConfig, config_from_dict, finger_force_limit  # the project's one config loader
from bimanual_newton.toy import ToyConfig

from .checkpoint import CheckpointError, check_resumable, config_changes, describe, read_checkpoint, saved_defaults
from .distributed import Distributed, init_distributed, shutdown_distributed, torchrun_world_size
from .networks import NetworkConfig
from .relabel import RelabelConfig
from .replay import Batch, ReplayBuffer, ReplayConfig
from .runner import BEST_NAME, CHECKPOINT_NAME, NonFiniteLosses, Runner, TrainConfig, update_budget, updates_for_ratio
from .sac import SAC, SACConfig, check_one_process

SECTIONS = {"train": TrainConfig, "sac": SACConfig, "network": NetworkConfig, "replay": ReplayConfig,
            "relabel": RelabelConfig}
ENV_SECTIONS = {"env": EnvConfig, "toy": ToyConfig}
"""The env's config: ``env`` with ``--env sim``, ``toy`` with ``--env toy`` (its seed is ``train.seed``)."""
PROG = "python -m train.sac"
ALIASES = {  # short flag: the field it sets (the same flag as --<field>; spelling and syntax kept from before)
    "--env": "train.env", "--num-envs": "train.num_envs", "--device": "train.device", "--seed": "train.seed",
    "--max-minutes": "train.max_minutes", "--max-iterations": "train.max_iterations", "--log-dir": "train.log_dir",
    "--updates-per-iteration": "train.updates_per_iteration", "--replay-ratio": "train.replay_ratio",
    "--log-every": "train.log_every", "--checkpoint-minutes": "train.checkpoint_minutes",
    "--eval-every": "train.eval_every", "--eval-objects": "train.eval_objects", "--eval-gap": "train.eval_gap",
    "--eval-opposite": "train.eval_opposite", "--demos": "train.demos", "--demo-refresh": "train.demo_refresh",
    "--max-nonfinite-streak": "train.max_nonfinite_streak", "--overlap-collection": "train.overlap_collection",
    "--batch-size": "sac.batch_size", "--compile": "sac.compile", "--compile-mode": "sac.compile_mode",
    "--bf16": "sac.bf16", "--tf32": "sac.tf32", "--fused-adam": "sac.fused_adam", "--update-mode": "sac.update_mode",
    "--demo-fraction": "sac.demo_fraction", "--target-entropy": "sac.target_entropy",
    "--log-alpha-clamp": "sac.log_alpha_clamp",
    "--symmetry": "network.symmetry", "--attention": "network.attention",
    "--capacity": "replay.capacity",
    "--relabel": "relabel.mode", "--moved-rule": "relabel.moved_rule", "--fresh-air-prob": "relabel.fresh_air_prob",
    "--safety": "env.safety.enabled", "--finger-force-limit": "env.safety.finger_force_limit",
    "--force-penalty": "env.safety.force_penalty",
}
SWITCHES = ("--overlap-collection", "--compile", "--bf16", "--fused-adam", "--safety")
"""Aliases of bool fields that take no value (store_true: on); ``--tf32`` takes on|off."""
PRESETS = {
    "cpu": {"train": {"num_envs": 16, "log_every": 5},
            "sac": {"batch_size": 256},
            "network": {"width": 64, "heads": 4, "layers": 2, "feedforward": 128, "head_hidden": 64},
            "replay": {"capacity": 160_000}},
}
"""``--preset``: CPU-sized settings (``--help`` lists them, :func:`describe_preset`); the YAML and
flags still override them."""


def parse_args(argv=None) -> argparse.Namespace:
    """The command line; the config fields given land as ``args.<section>.<field>``
    (:func:`bimanual_newton.config_flags.config_values`)."""
    p = ArgumentParser(prog=PROG, description="Symmetry-aware SAC with object-centric relabelling (Li et al., "
                       "ICRA 2023): flags and YAML into config dataclasses, then env, agent and runner. Every "
                       "config field is a flag --SECTION.FIELD, grouped by section below; the short flags are "
                       "the same flags.",
                       epilog=f"A run writes metrics.jsonl, TensorBoard scalars, {CHECKPOINT_NAME} and {BEST_NAME} (the "
                       "best evaluation's) into --log-dir.")
    p.add_argument("--preset", choices=sorted(PRESETS), help="; ".join(f"{name}: {describe_preset(name)}"
                   for name in sorted(PRESETS)) + " (under the YAML and flags)")
    p.add_argument("--config", metavar="YAML", help=f"sections {', '.join([*SECTIONS, *ENV_SECTIONS])}")
    p.add_argument("--resume", metavar="PATH", help="continue from a checkpoint (networks, optimisers, alpha, "
                   "curriculum, RNG, counters; the replay refills); its settings are the defaults")
    p.add_argument("--init-from", metavar="PATH", help="fine-tune: start from a trained checkpoint's networks, "
                   "optimisers and alpha with fresh counters in a log dir of its own (its settings are the defaults)")
    p.add_argument("--verbose", action="store_true", help="show Warp's module-load lines")
    flags.add_config_flags(p, {**SECTIONS, **ENV_SECTIONS}, ALIASES, SWITCHES)
    return p.parse_args(argv)


def build_configs(args: argparse.Namespace, saved: dict | None = None) -> dict:
    """Every config dataclass from the layers: defaults, ``saved`` (a checkpoint's sections), the
    preset, the YAML file, the flags. ValueError / TypeError name the field, the value and the range."""
    data = dict(saved or {})
    if (data.get("train") or {}).get("env") == "toy" and "env" in data:
        data["toy"] = data.pop("env")  # a toy run keeps its ToyConfig as configs["env"]
    given = flags.config_values(args)
    for layer in (PRESETS.get(getattr(args, "preset", None)) or {}, read_yaml(args.config) if args.config else {}):
        data = flags.merge(data, layer)
    for section, cls in SECTIONS.items():
        check_types(cls, data.get(section) or {}, section)  # the YAML's kinds; the flags' are typed by argparse
    data = flags.merge(data, given)
    configs = {}
    for name, cls in SECTIONS.items():
        values = {k: v for k, v in (data.get(name) or {}).items() if not saved or k in known_fields(cls)}
        configs[name] = config_from_dict(cls, values, cls.__name__)
    both = {"replay_ratio", "updates_per_iteration"} <= set(data.get("train") or {})
    if both and configs["train"].updates_per_iteration:  # 0: from the ratio
        check_update_budget(configs["train"], configs["sac"].batch_size)
    check_capacity(configs["train"], configs["replay"])
    seed, kind = configs["train"].seed, configs["train"].env
    section, unused = ("env", "toy") if kind == "sim" else ("toy", "env")
    if given.get(unused):
        typed = [flag for dest, flag in flags.typed_flags(args).items() if dest.startswith(unused + flags.SECTION_SEP)]
        raise ValueError(f"{', '.join(typed)}: {ENV_SECTIONS[unused].__name__} settings, for the "
                         f"{'sim' if unused == 'env' else 'toy'} env, not --env {kind}")
    try:
        configs["env"] = config_from_dict(ENV_SECTIONS[section], {"seed": seed, **(data.get(section) or {})},
                                          ENV_SECTIONS[section].__name__)
    except (ValueError, TypeError) as e:  # a field of a class both env configs hold names this env's flag
        raise type(e)(with_flag(str(e), args, env=section)) from None
    check_partner_hiding(configs)
    return configs


def make_log_dir(path: str):
    """Make the run's log folder now, before anything is built: ValueError naming ``--log-dir`` and the
    reason when it cannot be made (a parent that is a file, a folder that refuses it)."""
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        raise ValueError(f"--log-dir {path}: cannot make the folder ({e.strerror or type(e).__name__})") from None


def read_yaml(path: str) -> dict:
    """The sections of a ``--config`` file (ValueError naming the file for a missing or bad one)."""
    import yaml

    if not os.path.isfile(path):
        raise ValueError(f"--config {path}: no such file")
    try:
        with open(path) as f:
            data = yaml.safe_load(f) or {}
    except UnicodeDecodeError as e:  # a ValueError that cannot be rebuilt from its message: say it here
        raise ValueError(f"--config {path} is not a text YAML file (byte {e.object[e.start]:#04x} at offset {e.start} "
                         f"is not UTF-8)") from None
    except (OSError, yaml.YAMLError) as e:
        raise ValueError(f"--config {path} is not readable YAML: {e}") from None
    if not isinstance(data, dict):
        raise ValueError(f"--config {path} must be a mapping of sections, got {type(data).__name__}")
    unknown = sorted(set(data) - set(SECTIONS) - set(ENV_SECTIONS))
    if unknown:
        raise ValueError(f"unknown config sections {unknown}; known: {sorted(SECTIONS) + sorted(ENV_SECTIONS)}")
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
            raise TypeError(f"{cls.__name__}.{name} ({section}.{name}) must be a {type(default).__name__}, "
                            f"got {value!r}")


def with_flag(message: str, args: argparse.Namespace | None = None, env: str = "sim") -> str:
    """Prefix a config error with the flag of the field it names (``TrainConfig.num_envs`` ->
    ``--num-envs``): the spelling typed, else the short alias, else ``--<section>.<field>``; a class
    both env configs hold (``TaskConfig``) names ``env``'s (``"sim"``/``"env"`` or ``"toy"``)."""
    envs = ["toy", "env"] if env == "toy" else ["env", "toy"]
    names = flags.field_names({**SECTIONS, **{name: ENV_SECTIONS[name] for name in envs}})
    named = {dest: flag for flag, dest in ALIASES.items()}
    return flags.with_flag(message, names, named, flags.typed_flags(args) if args is not None else None)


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
    if getattr(args, "train.env", None) != "toy":  # a toy run never loads the simulator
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
                configs["train"] = fine_tuning_log_dir(args.init_from, configs["train"],
                                                       "log_dir" in flags.config_values(args, "train"))
            check_device(configs["train"].device)
            if saved:
                check_resumable(start, saved, configs)  # before the env is built
            check_one_process(configs["sac"], torchrun_world_size() > 1)  # before the process group too
            make_log_dir(configs["train"].log_dir)  # last: any other bad input writes nothing
        except (ValueError, TypeError) as e:
            raise (TypeError if isinstance(e, TypeError) else ValueError)(with_flag(str(e), args)) from None
    distributed, device = init_distributed(configs["train"].device)
    if device is not None:
        configs["train"] = dataclasses.replace(configs["train"], device=device)
    try:
        with one_line_errors(PROG, (CheckpointError,)):
            runner = build_runner(configs, distributed)
            if args.resume:
                report_resume(args.resume, saved, configs, runner.load(args.resume, saved), distributed.is_main)
            elif args.init_from and distributed.is_main:
                provenance = runner.init_from(args.init_from, saved)
                print(f"fine-tuning from {args.init_from} ({saved['agent']['updates']:,} updates, written with "
                      f"{describe(provenance)}) into {runner.train.log_dir}"
                      f"{'; safety constraints on' if finger_force_limit(configs['env']) is not None else ''}", flush=True)
            elif args.init_from:
                runner.init_from(args.init_from, saved)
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
    from scenes import spaces

    z = lambda *shape: torch.zeros(*shape, device=device)  # noqa: E731
    tokens = torch.randn(2, rows, max_objects, spaces.TOKEN_DIM, device=device)
    return Batch(tokens=tokens[0], next_tokens=tokens[1], mask=torch.ones(rows, max_objects, device=device),
                 action=torch.rand(rows, spaces.ACTION_DIM, device=device) * 2 - 1, reward=z(rows),
                 terminated=z(rows), truncated=z(rows), gap=z(rows),
                 row=torch.zeros(rows, dtype=torch.long, device=device),
                 world=torch.zeros(rows, dtype=torch.long, device=device))


if __name__ == "__main__":
    main()
