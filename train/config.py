"""The settings of one SAC run: :class:`RunConfig`, a frozen tree of the section configs, and
:func:`load_config`, the one loader that layers them.

Sections: ``train`` (:class:`TrainConfig`), ``sac``, ``network``, ``replay``, ``relabel`` and the
env's, ``env`` (:class:`bimanual_newton.EnvConfig`) or with ``--env toy`` ``toy``
(:class:`bimanual_newton.toy.ToyConfig`, its seed ``train.seed``). Every field is a flag
``--<section>.<field>`` (:func:`bimanual_newton.config_flags.add_config_flags`); the short flags of
:data:`ALIASES` are the same flags. Layers, later ones winning: the dataclass defaults, the
checkpoint's configs (``--resume``, ``--init-from``), ``--preset``, the YAML file (``--config``, the
same sections, unknown keys rejected by name), the flags typed. Errors name the flag.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
from dataclasses import dataclass, field

from bimanual_newton import config_flags as flags
from bimanual_newton.cli import ArgumentParser, check_device
from bimanual_newton.config import EnvConfig, config_from_dict  # the project's one config loader
from bimanual_newton.toy import ToyConfig

from .checkpoint import check_resumable, read_checkpoint, saved_defaults
from .distributed import torchrun_world_size
from .networks import NetworkConfig
from .relabel import RelabelConfig
from .replay import ReplayConfig
from .sac import SACConfig, check_one_process
from .schedule import updates_for_ratio

CHECKPOINT_NAME = "checkpoint.pt"
BEST_NAME = "best.pt"
"""The checkpoint of the best evaluation so far (see :meth:`PeriodicEvaluation.keep_best`)."""


@dataclass(frozen=True)
class TrainConfig:
    """The run: env, scale, limits, logging."""

    env: str = "sim"
    """sim (the Newton env) or toy (bimanual_newton.toy, pure torch)."""
    num_envs: int = 1024
    """Parallel worlds of the training env."""
    device: str | None = None
    """cpu, cuda, cuda:N; None: CUDA when available."""
    seed: int = 0
    """Seeds the env's episodes, the networks' initialisation and the replay sampling: one seed, one run."""
    max_minutes: float = 0.0
    """Stop after this much training wall-clock (0: no limit)."""
    max_iterations: int = 0
    """Stop at this iteration count, counted over resumes (0: no limit)."""
    log_dir: str = "runs/sac"
    """Where metrics.jsonl, TensorBoard scalars, checkpoint.pt and best.pt are written."""
    steps_per_iteration: int = 1
    """Env steps of every world per iteration."""
    replay_ratio: float = 32.0
    """Times each collected transition is drawn into a batch, on average: R = batch_size x updates
    per iteration / (num_envs x steps_per_iteration). Sets the updates per iteration
    (:func:`updates_for_ratio`) unless ``updates_per_iteration`` is given. The reference draws each
    transition 22-100 times; 32 at 1024 worlds and batch 4096 is 8 updates per iteration."""
    updates_per_iteration: int = 0
    """Gradient updates per iteration; 0: from ``replay_ratio``."""
    warmup_steps: int = 10
    """Env steps stored before the first update (also after a resume: the replay starts empty)."""
    update_ramp: float = 0.25
    """No cold start: until the replay holds this share of its rows, an iteration runs only
    ``fill / update_ramp`` of its updates (the fraction carried over, so the count is exact on
    average), so early transitions are not drawn far more often than later ones (also after a
    resume: the replay starts empty). 0: every update from ``warmup_steps`` on."""
    log_every: int = 50
    """Iterations between host reads: progress line, TensorBoard scalars."""
    checkpoint_minutes: float = 10.0
    """Minutes between periodic checkpoints (0: only the one at the end of the run)."""
    eval_every: int = 0
    """Iterations between evaluations (0: none): one deterministic episode per world, success by
    object count x handover count (``PeriodicEvaluation.evaluate``), logged and on the progress line."""
    eval_objects: int = 0
    """Periodic evaluation at this many blocks (0: the object curriculum's current count), so a
    learning curve at one fixed task exists while the curricula move."""
    eval_gap: float = -1.0
    """Periodic evaluation at this table gap [m] (negative: the gap curriculum's current value)."""
    eval_opposite: float = -1.0
    """Periodic evaluation at this opposite-goal probability (negative: the curriculum's current value)."""
    demos: int = -1
    """Expert demonstrations (:mod:`train.demos`): before training (and after every resume) the
    scripted expert stores at least this many transitions at the current curricula into a demo
    replay, running until its episodes at the current count can finish (one time limit); with
    ``demo_follow`` again at every curriculum change. ``SACConfig.demo_fraction`` of every batch
    comes from it. -1 (default): one time limit of every world per collection (at 4096 worlds and
    1 block 409,600 transitions); 0: none (the paper's from-scratch recipe)."""
    demo_follow: bool = True
    """With demos: top the demo replay up at the new values whenever a curriculum value changes (the
    curricula held still meanwhile); the ring keeps the last collections (:func:`train.demos.demo_replay`)."""
    demo_refresh: int = 0
    """With demos: also collect them every this many iterations (the oldest replaced; 0: never)."""
    side_env: bool = True
    """Evaluate and collect demonstrations in a second env of the training env's class, size and
    config (built on first use, at the training curricula), so the training worlds never restart
    mid-run: a restart of every world hands the success statistics and the curricula a cohort of
    quick episodes first (at 4096 worlds the window after each evaluation logged success 1.000).
    False: in the training env, restarted afterwards (no second env's memory)."""
    torch_threads: int = 1
    """CPU threads for torch ops (1: no spin-waiting on a shared CPU; 0: torch's default)."""
    max_nonfinite_streak: int = 20
    """Stop the run (checkpoint kept, ``NonFiniteLosses``) once this many updates in a row had a
    non-finite loss or result (each one skipped: nothing changes); read at logging points. 0: never."""
    overlap_collection: bool = False
    """Step the env while the iteration's updates run (:meth:`Runner.collect_while_learning`): on
    CUDA the env step is queued on a side stream, so the env's graph and the learner share the GPU.
    The action comes from the policy of the previous iteration, as without it; the updates draw
    from the replay before this iteration's transitions. Needs ``steps_per_iteration`` 1."""

    def __post_init__(self):
        if self.env not in ("sim", "toy"):
            raise ValueError(f"TrainConfig.env must be 'sim' or 'toy', got {self.env!r}")
        for name in ("num_envs", "steps_per_iteration", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.demos < -1:
            raise ValueError(f"TrainConfig.demos must be >= 0, or -1 for one time limit of every world, got {self.demos}")
        for name in ("max_minutes", "max_iterations", "updates_per_iteration", "warmup_steps", "checkpoint_minutes",
                     "torch_threads", "eval_every", "max_nonfinite_streak", "demo_refresh"):
            if not 0 <= getattr(self, name) < math.inf:
                raise ValueError(f"TrainConfig.{name} must be >= 0 and finite, got {getattr(self, name)}")
        if not 0 <= self.eval_objects <= 8:
            raise ValueError(f"TrainConfig.eval_objects must be in [0, 8] (0: the curriculum's), got {self.eval_objects}")
        if not (self.eval_gap < 0.0 or 0.0 <= self.eval_gap <= 1.0):
            raise ValueError(f"TrainConfig.eval_gap must be in [0, 1] m (negative: the curriculum's), got {self.eval_gap}")
        if not (self.eval_opposite < 0.0 or 0.0 <= self.eval_opposite <= 1.0):
            raise ValueError(f"TrainConfig.eval_opposite must be in [0, 1] (negative: the curriculum's), "
                             f"got {self.eval_opposite}")
        if not 0.0 <= self.update_ramp <= 1.0:
            raise ValueError(f"TrainConfig.update_ramp must be in [0, 1] (a share of the replay), got {self.update_ramp}")
        if not 0.0 < self.replay_ratio <= 1e6:
            raise ValueError(f"TrainConfig.replay_ratio must be in (0, 1e6], got {self.replay_ratio}")
        if self.overlap_collection and self.steps_per_iteration != 1:
            raise ValueError(f"TrainConfig.overlap_collection needs steps_per_iteration 1 (the next step's action "
                             f"waits for the updates), got {self.steps_per_iteration}")


class ConfigTree:
    """A frozen root of section configs (a dataclass whose fields are config dataclasses)."""

    def sections(self) -> dict[str, dict]:
        """{section: its fields as plain data}: what a checkpoint records."""
        return {f.name: dataclasses.asdict(getattr(self, f.name)) for f in dataclasses.fields(self)}


@dataclass(frozen=True)
class RunConfig(ConfigTree):
    """Every setting of one run, checked across sections; ``env`` is an :class:`EnvConfig` for
    ``train.env`` sim and a :class:`ToyConfig` for toy. A checkpoint stores its :meth:`~ConfigTree.sections`."""

    train: TrainConfig = field(default_factory=TrainConfig)
    sac: SACConfig = field(default_factory=SACConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    relabel: RelabelConfig = field(default_factory=RelabelConfig)
    env: EnvConfig | ToyConfig = field(default_factory=EnvConfig)

    def __post_init__(self):
        kind = ENV_SECTIONS["env" if self.train.env == "sim" else "toy"]
        if not isinstance(self.env, kind):
            raise TypeError(f"RunConfig.env must be a {kind.__name__} for train.env {self.train.env!r}, "
                            f"got {type(self.env).__name__}")
        transitions = self.train.num_envs * self.train.steps_per_iteration
        if self.replay.capacity < transitions:  # the ring holds one iteration of every world
            raise ValueError(f"ReplayConfig.capacity must be >= {transitions} (one iteration: num_envs "
                             f"{self.train.num_envs} x steps_per_iteration {self.train.steps_per_iteration}), "
                             f"got {self.replay.capacity}")
        # hide_partner_arm zeroes arm 1 before any mirror map: a mirrored pass would see its own arm zeroed.
        task = getattr(self.env, "task", None)
        if task is not None and task.hide_partner_arm and self.network.symmetry != "none":
            raise ValueError(f"TaskConfig.hide_partner_arm needs --symmetry none (got {self.network.symmetry}): it "
                             f"hides arm 1 before the mirror map; use network.hide_partner for the human-robot "
                             f"mode under symmetry")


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


@dataclass(frozen=True)
class Launch:
    """A run as the command line asks for it: its settings and where it starts."""

    config: RunConfig
    resume: str | None = None
    """The checkpoint a resumed run continues (``--resume``)."""
    init_from: str | None = None
    """The checkpoint a fine-tuning run starts from (``--init-from``)."""
    checkpoint: dict | None = None
    """That checkpoint, read once and checked against ``config``."""
    preset: str | None = None
    """``--preset``, for the CPU estimate's advice."""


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


def load_launch(args: argparse.Namespace) -> Launch:
    """The run the parsed command line asks for, every input checked before anything is built or
    written: the checkpoint read once (``--resume`` / ``--init-from``), the settings layered on it
    (:func:`load_config`), the device, what a resume may change, one process for a CUDA-graph
    update, and the log folder made last. ValueError / TypeError name the flag."""
    try:
        if args.resume and args.init_from:
            raise ValueError(f"--resume {args.resume} and --init-from {args.init_from}: give one (--resume "
                             "continues a run, --init-from starts a fine-tuning run from one)")
        start = args.resume or args.init_from
        saved = read_checkpoint(start) if start else None
        config = load_config(args, saved_defaults(saved) if saved else None)
        if args.init_from:
            config = dataclasses.replace(config, train=fine_tuning_log_dir(
                args.init_from, config.train, "log_dir" in flags.config_values(args, "train")))
        check_device(config.train.device)
        if saved:
            check_resumable(start, saved, config.sections())  # before the env is built
        check_one_process(config.sac, torchrun_world_size() > 1)  # before the process group too
        make_log_dir(config.train.log_dir)  # last: any other bad input writes nothing
    except (ValueError, TypeError) as e:
        raise (TypeError if isinstance(e, TypeError) else ValueError)(with_flag(str(e), args)) from None
    return Launch(config, args.resume, args.init_from, saved, args.preset)


def load_config(args: argparse.Namespace, saved: dict | None = None) -> RunConfig:
    """The run's settings from the layers: defaults, ``saved`` (a checkpoint's sections), the
    preset, the YAML file, the flags. ValueError / TypeError name the field, the value and the range."""
    data = dict(saved or {})
    if (data.get("train") or {}).get("env") == "toy" and "env" in data:
        data["toy"] = data.pop("env")  # a toy run keeps its ToyConfig as RunConfig.env
    given = flags.config_values(args)
    layers = (PRESETS.get(getattr(args, "preset", None)) or {}, read_yaml(args.config) if args.config else {})
    for layer in layers:
        data = flags.merge(data, layer)
    for section, cls in SECTIONS.items():
        check_types(cls, data.get(section) or {}, section)  # the YAML's kinds; the flags' are typed by argparse
    data = flags.merge(data, given)
    asked = {name for layer in (*layers, given) for name in layer.get("train") or {}}  # not the checkpoint's
    if "replay_ratio" in asked and "updates_per_iteration" not in asked and "train" in (saved or {}):
        data["train"] = {**data["train"], "updates_per_iteration": 0}  # the ratio given sets the budget, not the saved count
    sections = {name: config_from_dict(cls, {k: v for k, v in (data.get(name) or {}).items()
                                             if not saved or k in known_fields(cls)}, cls.__name__)
                for name, cls in SECTIONS.items()}
    train = sections["train"]
    if {"replay_ratio", "updates_per_iteration"} <= asked and train.updates_per_iteration:
        check_update_budget(train, sections["sac"].batch_size)  # both given (0: from the ratio): they must agree
    section, unused = ("env", "toy") if train.env == "sim" else ("toy", "env")
    if given.get(unused):
        typed = [flag for dest, flag in flags.typed_flags(args).items() if dest.startswith(unused + flags.SECTION_SEP)]
        raise ValueError(f"{', '.join(typed)}: {ENV_SECTIONS[unused].__name__} settings, for the "
                         f"{'sim' if unused == 'env' else 'toy'} env, not --env {train.env}")
    try:
        env = config_from_dict(ENV_SECTIONS[section], {"seed": train.seed, **(data.get(section) or {})},
                               ENV_SECTIONS[section].__name__)
    except (ValueError, TypeError) as e:  # a field of a class both env configs hold names this env's flag
        raise type(e)(with_flag(str(e), args, env=section)) from None
    return RunConfig(**sections, env=env)


def saved_config(state: dict) -> RunConfig:
    """The settings a checkpoint (as :func:`~train.checkpoint.read_checkpoint` returns it) ran with,
    less what a resume does not carry (the device; the env's seed follows ``train.seed``)."""
    return load_config(argparse.Namespace(preset=None, config=None), saved_defaults(state))  # no flags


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


def check_update_budget(train: TrainConfig, batch_size: int):
    """Both the replay ratio and the updates per iteration given: they must agree."""
    derived = updates_for_ratio(train.replay_ratio, train.num_envs * train.steps_per_iteration, batch_size)
    if derived != train.updates_per_iteration:
        raise ValueError(
            f"replay_ratio {train.replay_ratio} means {derived} updates per iteration at batch_size {batch_size} and "
            f"num_envs {train.num_envs} x steps_per_iteration {train.steps_per_iteration}, but updates_per_iteration "
            f"is {train.updates_per_iteration}: give one of the two")


def fine_tuning_log_dir(path: str, train: TrainConfig, given: bool) -> TrainConfig:
    """A fine-tuning run writes beside the checkpoint it starts from (``<its dir>/finetune``) unless
    ``--log-dir`` was given; never over that checkpoint."""
    log_dir = train.log_dir if given else os.path.join(os.path.dirname(os.path.abspath(path)), "finetune")
    if os.path.abspath(os.path.join(log_dir, CHECKPOINT_NAME)) == os.path.abspath(path):
        raise ValueError(f"--log-dir {log_dir}: the fine-tuning run would overwrite --init-from {path}; "
                         "give another --log-dir")
    return dataclasses.replace(train, log_dir=log_dir)


def describe_preset(name: str) -> str:
    return ", ".join(f"{section}.{k} {v}" for section, values in PRESETS[name].items() for k, v in values.items())
