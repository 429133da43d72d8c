"""The command line generated from the config dataclasses (``bimanual_newton.config_flags.add_config_flags``):
every field a flag ``--<section>.<field>`` typed, documented and defaulted from its dataclass; the
short flags users type are aliases with their old syntax; settings layer defaults < checkpoint <
preset < YAML < flags; errors name the flag. The expected configs are written by hand."""

from __future__ import annotations

import argparse
import dataclasses

import pytest

from bimanual_newton import cli as tool_cli
from bimanual_newton import config_flags as flags
from bimanual_newton.config import CurriculumConfig, EnvConfig, TaskConfig
from bimanual_newton.toy import ToyConfig
from scenes.config import PandaConfig
from train import cli, ppo
from train.config import load_config, parse_args
from train import config as run_config
from train.networks import NetworkConfig, SYMMETRY_MODES
from train.relabel import RelabelConfig
from train.replay import ReplayConfig
from train.config import TrainConfig
from train.sac import SACConfig

DEFAULTS = {"train": TrainConfig(), "sac": SACConfig(), "network": NetworkConfig(), "replay": ReplayConfig(),
            "relabel": RelabelConfig()}

CASES = {  # id: (argv, {"section.field": value} by hand; every other field at its default)
    "nothing": ([], {}),
    "readme_gpu": (["--num-envs", "4096", "--log-dir", "runs/sac"],
                   {"train.num_envs": 4096, "train.log_dir": "runs/sac"}),
    "readme_cpu_smoke": (["--device", "cpu", "--num-envs", "4", "--max-iterations", "2", "--log-dir", "runs/smoke"],
                         {"train.device": "cpu", "train.num_envs": 4, "train.max_iterations": 2,
                          "train.log_dir": "runs/smoke"}),
    "toy": (["--env", "toy", "--seed", "3", "--max-minutes", "5"],
            {"train.env": "toy", "train.seed": 3, "train.max_minutes": 5.0, "env.seed": 3}),
    "learner_modes": (["--symmetry", "none", "--attention", "matmul", "--relabel", "future", "--moved-rule", "step",
                       "--fresh-air-prob", "0.25"],
                      {"network.symmetry": "none", "network.attention": "matmul", "relabel.mode": "future",
                       "relabel.moved_rule": "step", "relabel.fresh_air_prob": 0.25}),
    "precision": (["--tf32", "off", "--bf16", "--fused-adam", "--compile", "--compile-mode", "max-autotune",
                   "--update-mode", "eager"],
                  {"sac.tf32": False, "sac.bf16": True, "sac.fused_adam": True, "sac.compile": True,
                   "sac.compile_mode": "max-autotune", "sac.update_mode": "eager"}),
    "reference_entropy": (["--target-entropy", "2.0794", "--log-alpha-clamp", "-20", "2"],
                          {"sac.target_entropy": 2.0794, "sac.log_alpha_clamp": (-20.0, 2.0)}),
    "evaluation": (["--eval-every", "200", "--eval-objects", "1", "--eval-gap", "0.30", "--eval-opposite", "0.8"],
                   {"train.eval_every": 200, "train.eval_objects": 1, "train.eval_gap": 0.30,
                    "train.eval_opposite": 0.8}),
    "demos": (["--demos", "409600", "--demo-fraction", "0.25", "--demo-refresh", "50"],
              {"train.demos": 409600, "sac.demo_fraction": 0.25, "train.demo_refresh": 50}),
    "budget": (["--replay-ratio", "16", "--batch-size", "2048", "--capacity", "2000000",
                "--updates-per-iteration", "0"],
               {"train.replay_ratio": 16.0, "sac.batch_size": 2048, "replay.capacity": 2_000_000}),
    "run_limits": (["--log-every", "10", "--checkpoint-minutes", "5", "--max-nonfinite-streak", "0",
                    "--overlap-collection"],
                   {"train.log_every": 10, "train.checkpoint_minutes": 5.0, "train.max_nonfinite_streak": 0,
                    "train.overlap_collection": True}),
    "safety": (["--safety", "--finger-force-limit", "12", "--force-penalty", "0.05"],
               {"env.safety.enabled": True, "env.safety.finger_force_limit": 12.0, "env.safety.force_penalty": 0.05,
                "env.action.workspace_y": (-0.18, 0.18), "env.action.workspace_z": (0.02, 0.25)}),  # the safe box
    "preset_and_flag": (["--preset", "cpu", "--batch-size", "128"],
                        {"train.num_envs": 16, "train.log_every": 5, "sac.batch_size": 128, "network.width": 64,
                         "network.layers": 2, "network.feedforward": 128, "network.head_hidden": 64,
                         "replay.capacity": 160_000}),
    "field_flags": (["--sac.gamma", "0.99", "--train.warmup-steps", "4", "--env.task.steps-after-success", "3",
                     "--env.curriculum.gap-final", "0.25", "--network.log-std-range", "-4", "1",
                     "--env.curriculum.objects-max-handovers", "2", "--env.scene.panda.link-collisions", "off"],
                    {"sac.gamma": 0.99, "train.warmup_steps": 4, "env.task.steps_after_success": 3,
                     "env.curriculum.gap_final": 0.25, "network.log_std_range": (-4.0, 1.0),
                     "env.curriculum.objects_max_handovers": 2, "env.scene.panda.link_collisions": False}),
    "toy_fields": (["--env", "toy", "--toy.num-objects", "2", "--toy.scene.max-objects", "2",
                    "--toy.grasp-box", "0.1", "0.05", "0.05"],
                   {"train.env": "toy", "env.num_objects": 2, "env.scene.max_objects": 2,
                    "env.grasp_box": (0.1, 0.05, 0.05)}),
    "alias_then_field_flag": (["--num-envs", "8", "--train.num-envs", "16", "--bf16", "--sac.bf16", "off"],
                              {"train.num_envs": 16, "sac.bf16": False}),
    "abbreviations": (["--rep", "16", "--rel", "future", "--sa", "--en", "sim"],  # argparse's prefixes, as before
                      {"train.replay_ratio": 16.0, "relabel.mode": "future", "env.safety.enabled": True,
                       "env.action.workspace_y": (-0.18, 0.18), "env.action.workspace_z": (0.02, 0.25)}),
    "none_and_true_false": (["--train.device", "none", "--sac.tf32", "false", "--sac.fused-adam", "true"],
                            {"sac.tf32": False, "sac.fused_adam": True}),
}


def expected_configs(changes: dict) -> dict:
    toy = changes.get("train.env") == "toy"
    out = {name: dataclasses.asdict(config) for name, config in DEFAULTS.items()}
    out["env"] = dataclasses.asdict(ToyConfig() if toy else EnvConfig())
    for path, value in changes.items():
        *keys, name = path.split(".")
        node = out
        for key in keys:
            node = node[key]
        assert name in node, path  # a typo in the table, not a parser fault
        node[name] = value
    return out


@pytest.mark.parametrize("case", sorted(CASES))
def test_representative_command_lines_give_the_configs_written_by_hand(case):
    argv, changes = CASES[case]
    assert load_config(parse_args(argv)).sections() == expected_configs(changes)


def help_text(capsys, parse=parse_args) -> str:
    with pytest.raises(SystemExit) as exit_info:
        parse(["--help"])
    assert exit_info.value.code == 0
    return capsys.readouterr().out


def option_help(parser_text: str, flag: str) -> str:
    """The help of ``flag`` in an argparse help text, on one line."""
    lines = parser_text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.lstrip().startswith(flag) and
                 (line.lstrip()[len(flag):][:1] in (" ", ",", "")))
    block = [lines[start]]
    for line in lines[start + 1:]:
        if not line.startswith(" " * 10) or line.lstrip().startswith("--"):
            break
        block.append(line)
    return " ".join(" ".join(block).split())


def test_help_is_grouped_by_section_with_docstrings_and_the_dataclass_defaults(capsys):
    text = help_text(capsys)
    assert text.startswith("usage: python -m train.sac ")
    for title in ("train (TrainConfig):", "sac (SACConfig):", "network (NetworkConfig):", "replay (ReplayConfig):",
                  "relabel (RelabelConfig):", "env (EnvConfig):", "env.task (TaskConfig):",
                  "env.curriculum (CurriculumConfig):", "env.scene.panda (PandaConfig):", "toy (ToyConfig):",
                  "toy.task (TaskConfig):"):
        assert f"\n{title}\n" in text, title
    # by hand: each flag's first docstring sentence and its default
    assert option_help(text, "--moved-rule").endswith("or step (Alg. 1 as written: moved in step t, or at its goal "
                                                      "after it). (default window)")
    assert option_help(text, "--batch-size") == ("--batch-size N, --sac.batch-size N Transitions per update, drawn from "
                                                 "the replay (the demo share included). (default 4096)")
    assert option_help(text, "--env.curriculum.gap-initial").endswith("(scenes.config.TABLE_GAP, the one "
                                                                      "default). (default 0.1)")  # reST markup out
    assert option_help(text, "--toy.task.steps-per-object").endswith("(default 25)")  # ToyConfig's own TaskConfig
    assert option_help(text, "--env.task.steps-per-object").endswith("(default 100)")
    assert option_help(text, "--tf32").endswith("(default on)")
    assert option_help(text, "--log-alpha-clamp").endswith("(default none)")
    assert option_help(text, "--env.action.workspace-x").endswith("(default -0.33 0.33)")
    assert option_help(text, "--bf16") == "--bf16 --sac.bf16 on"


OPTIONAL = {"device": ("cuda", ["cuda"]), "log_alpha_clamp": ((-1.0, 1.0), ["-1", "1"]),
            "joint_speed_fraction": (0.5, ["0.5"]), "objects_max_handovers": (2, ["2"]),
            "demo_relabel_fraction": (0.25, ["0.25"])}
"""Fields whose default is None: a value and how it is typed."""


def unlike_default(name: str, default, choices: tuple | None) -> tuple[object, list[str]]:
    """(a value unlike ``default``, the words that type it on the command line)."""
    if choices:
        value = next(c for c in choices if c != default)
        return value, [value]
    if isinstance(default, bool):
        return not default, ["off" if default else "on"]
    if isinstance(default, tuple):
        value = tuple(v + 1 for v in default)
        return value, [str(v) for v in value]
    if isinstance(default, (int, float)):
        return default + 3, [str(default + 3)]
    if isinstance(default, str):
        return default + "x", [default + "x"]
    return OPTIONAL[name]  # KeyError: a new optional field needs a line in OPTIONAL


def test_every_field_of_every_section_has_a_flag_that_sets_it():
    """For each leaf field: a value unlike its default, typed as the command line types it, comes back."""
    parser = tool_cli.ArgumentParser(prog="t")
    sections = {**run_config.SECTIONS, **run_config.ENV_SECTIONS}
    flags.add_config_flags(parser, sections)
    count = 0
    for section, cls in sections.items():
        for item in flags.walk_fields(cls, cls(), section):
            if item[0] != "field":
                continue
            _, dest, owner, (name, _, default) = item
            value, words = unlike_default(name, default, flags.field_choices(owner).get(name))
            args = parser.parse_args([flags.field_flag(dest), *words])
            assert flags.config_values(args) == nested(dest, value), dest
            count += 1
    assert count > 200  # the learner's five sections, EnvConfig's ~130 fields and ToyConfig's


def nested(dest: str, value) -> dict:
    *keys, name = dest.split(".")
    out = node = {}
    for key in keys:
        node = node.setdefault(key, {})
    node[name] = value
    return out


def test_short_flags_keep_their_syntax():
    """Switches take no value, --tf32 takes on|off, --log-alpha-clamp two numbers; each is its field's flag."""
    for switch in run_config.SWITCHES:
        dest = run_config.ALIASES[switch]
        assert flags.config_values(parse_args([switch])) == nested(dest, True)
        with pytest.raises(SystemExit):
            parse_args([switch, "on"])  # no value: "on" is an unrecognised argument
    assert flags.config_values(parse_args(["--tf32", "off"])) == {"sac": {"tf32": False}}
    with pytest.raises(SystemExit):
        parse_args(["--tf32"])
    with pytest.raises(SystemExit):
        parse_args(["--log-alpha-clamp", "-20"])
    assert sorted(run_config.ALIASES) == sorted(SHORT_FLAGS)  # each one's field: CASES


SHORT_FLAGS = ("--num-envs", "--device", "--seed", "--max-minutes", "--max-iterations", "--log-dir", "--symmetry",
               "--attention", "--relabel", "--moved-rule", "--fresh-air-prob", "--replay-ratio",
               "--updates-per-iteration", "--batch-size", "--capacity", "--log-every", "--eval-every", "--eval-objects",
               "--eval-gap", "--eval-opposite", "--demos", "--demo-fraction", "--demo-refresh", "--checkpoint-minutes",
               "--compile", "--compile-mode", "--bf16", "--tf32", "--fused-adam", "--update-mode", "--target-entropy",
               "--log-alpha-clamp", "--max-nonfinite-streak", "--overlap-collection", "--safety",
               "--finger-force-limit", "--force-penalty", "--env")
"""The short flags of config fields that users and the README type (besides --resume, --init-from,
--config, --preset and --verbose), written by hand."""


def test_docstrings_and_choices_are_read_from_the_dataclasses():
    assert flags.field_docs(RelabelConfig)["moved_rule"].startswith("Which objects keep hindsight goals")
    assert "scene" not in flags.field_docs(EnvConfig)  # a field without a docstring has none
    assert flags.field_docs(TrainConfig)["num_envs"] == "Parallel worlds of the training env."
    assert flags.first_sentence("A (Alg. 1. x) b, e.g. c. Second. Third") == "A (Alg. 1. x) b, e.g. c."
    assert flags.field_choices(NetworkConfig)["symmetry"] == SYMMETRY_MODES
    assert flags.field_choices(TrainConfig)["env"] == ("sim", "toy")  # a literal tuple in the check
    assert flags.field_choices(PandaConfig)["arm_drive"] == ("step", "ramp")  # a dict's keys (ARM_GAINS)


def test_settings_layer_defaults_checkpoint_preset_yaml_flags(tmp_path):
    saved = {"train": {"log_every": 7, "eval_every": 3, "env": "sim"}, "sac": {"batch_size": 111, "lr": 1e-3},
             "network": {"width": 32, "heads": 4}, "env": {"task": {"idle_steps": 11}}}  # a checkpoint's sections
    yaml = tmp_path / "run.yaml"
    yaml.write_text("train: {log_every: 9}\nsac: {lr: 0.002}\nenv: {task: {idle_steps: 12, fall_height: 0.06}}\n")
    args = parse_args(["--preset", "cpu", "--config", str(yaml), "--batch-size", "128", "--env.task.fall-height",
                           "0.07"])
    config = load_config(args, saved)
    train, sac, net, task = config.train, config.sac, config.network, config.env.task
    assert (train.eval_every, train.log_every, train.num_envs) == (3, 9, 16)  # checkpoint, YAML over preset, preset
    assert (sac.batch_size, sac.lr, net.width, net.layers) == (128, 0.002, 64, 2)  # flag, YAML, preset over checkpoint
    assert (task.idle_steps, task.fall_height, task.steps_per_object) == (12, 0.07, 100)  # YAML, flag, default


ERRORS = {  # argv: the one line's start after "python -m train.sac: error: "
    ("--train.num-envs", "-3"): "--train.num-envs: TrainConfig.num_envs must be >= 1",
    ("--num-envs", "-3"): "--num-envs: TrainConfig.num_envs must be >= 1",
    ("--env.task.steps-after-success", "-1"): "--env.task.steps-after-success: TaskConfig.steps_after_success",
    ("--env", "toy", "--toy.task.success-distance", "2"): "--toy.task.success-distance: TaskConfig.success_distance",
    ("--env", "toy", "--env.task.idle-steps", "3", "--safety"): "--env.task.idle-steps, --safety: EnvConfig settings, "
                                                                 "for the sim env, not --env toy",
    ("--toy.num-objects", "2",): "--toy.num-objects: ToyConfig settings, for the toy env, not --env sim",
    ("--network.symmetry", "sideways"): "argument --symmetry/--network.symmetry: invalid choice: 'sideways'",
    ("--sac.tf32", "maybe"): "argument --tf32/--sac.tf32: expected on or off",
}


@pytest.mark.parametrize("argv", sorted(ERRORS))
def test_errors_are_one_line_naming_the_flag_typed(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(list(argv))
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and len(err.splitlines()) == 1, err
    assert err.startswith(f"python -m train.sac: error: {ERRORS[argv]}"), err


def test_ppo_reads_the_shared_settings_from_their_homes(capsys):
    assert ppo.PPOConfig().gamma == SACConfig().gamma
    train = ppo.PPOTrainConfig()
    shared = ("device", "seed", "max_minutes", "max_iterations", "checkpoint_minutes")
    assert [getattr(train, k) for k in shared] == [getattr(TrainConfig(), k) for k in shared]
    config = ppo.load_config(ppo.parse_args(["--device", "cpu", "--num-envs", "4", "--steps-per-env", "2",
                                                "--shaping", "--ppo.learning-rate", "0.0005",
                                                "--network.hidden-dims", "64", "32", "--env.task.idle-steps", "9"]))
    assert (config.train.device, config.train.num_envs, config.train.num_steps_per_env) == ("cpu", 4, 2)
    assert config.shaping.enabled and config.ppo.learning_rate == 0.0005 and config.ppo.gamma == 0.98
    assert config.network.hidden_dims == (64, 32) and config.env.task.idle_steps == 9
    text = help_text(capsys, ppo.parse_args)
    assert text.startswith("usage: python -m train.ppo ") and "\nppo (PPOConfig):\n" in text
    assert option_help(text, "--ppo.gamma").endswith(f"(default {SACConfig().gamma})")


def test_tools_read_their_defaults_and_physics_flags_from_the_fields():
    from train import evaluate

    assert evaluate.parse_args(["--expert"]).gap == CurriculumConfig().gap_final
    parser = argparse.ArgumentParser()
    tool_cli.add_common_args(parser)
    tool_cli.add_sim_args(parser)
    tool_cli.add_scene_args(parser)
    for argv in (["--iterations", "10", "--link-collisions", "off"],
                 ["--sim.solver-iterations", "10", "--scene.panda.link-collisions", "off"]):
        args = parser.parse_args(argv)
        assert tool_cli.sim_config(args).solver_iterations == 10 and not tool_cli.scene_config(args).panda.link_collisions
    args = parser.parse_args([])
    assert tool_cli.sim_config(args) == EnvConfig().sim and tool_cli.scene_config(args) == EnvConfig().scene
    assert TaskConfig().steps_per_object == 100


def test_the_demo_gap_is_the_curriculum_start(monkeypatch):
    from tools import demo

    seen = {}

    def stop(args):  # before anything is built
        seen["gap"] = args.gap
        raise SystemExit(0)

    monkeypatch.setattr(demo, "check_arguments", stop)
    with pytest.raises(SystemExit):
        demo.main([])
    assert seen["gap"] == CurriculumConfig().gap_initial
