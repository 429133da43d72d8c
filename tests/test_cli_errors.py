"""Bad input to every CLI: one line on stderr naming the flag or field, the value and what is
allowed, exit status 2, no traceback (issue 23 item 4).

The parametrised cases run ``main`` in-process (a bad value is found before any env is built);
two subprocesses check the real exit status and stderr of ``python -m train.sac`` and of a tool."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys

import pytest

from tests.toy_runs import TINY_TOY_YAML
from train import cli
from train.config import load_config, parse_args
from train.runner import build_runner

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """YAML files and checkpoints (a real one from a 1-iteration toy run, truncated, garbage)."""
    d = tmp_path_factory.mktemp("bad_inputs")
    (d / "tiny.yaml").write_text(TINY_TOY_YAML)
    (d / "kinds.yaml").write_text("train: {num_envs: many}\n")
    (d / "sections.yaml").write_text("bogus: {a: 1}\n")
    (d / "syntax.yaml").write_text("train: {num_envs: [1,\n")
    (d / "list.yaml").write_text("- 1\n- 2\n")
    runner = build_runner(load_config(parse_args(
        ["--env", "toy", "--device", "cpu", "--num-envs", "8", "--config", str(d / "tiny.yaml"),
         "--log-dir", str(d / "run")])))
    (d / "run").mkdir()
    good = runner.save()
    data = open(good, "rb").read()
    (d / "truncated.pt").write_bytes(data[: len(data) // 2])
    (d / "garbage.pt").write_bytes(os.urandom(4096))
    (d / "binary.yaml").write_bytes(bytes(range(128, 256)) * 4)
    with open(d / "plain.pkl", "wb") as f:
        pickle.dump({"agent": {}, "counters": {}}, f)
    return d


TOY = ["--env", "toy", "--device", "cpu", "--num-envs", "8"]
CASES = {  # id: (argv, fragments the one line must hold; "{d}" is the files' folder)
    "num_envs_negative": (["--num-envs", "-3"], ["--num-envs", "TrainConfig.num_envs", ">= 1", "-3"]),
    "batch_size_zero": (["--batch-size", "0"], ["--batch-size", "SACConfig.batch_size", ">= 1", "got 0"]),
    "max_minutes_negative": (["--max-minutes", "-1"], ["--max-minutes", "max_minutes", ">= 0", "-1.0"]),
    "max_minutes_nan": (["--max-minutes", "nan"], ["max_minutes", "finite", "nan"]),
    "max_iterations_negative": (["--max-iterations", "-5"], ["max_iterations", ">= 0", "-5"]),
    "log_every_zero": (["--log-every", "0"], ["--log-every", "log_every", ">= 1", "got 0"]),
    "eval_every_negative": (["--eval-every", "-2"], ["eval_every", ">= 0", "-2"]),
    "nonfinite_streak_negative": (["--max-nonfinite-streak", "-1"], ["max_nonfinite_streak", ">= 0", "-1"]),
    "replay_ratio_zero": (["--replay-ratio", "0"], ["replay_ratio", "(0, 1e6]", "0.0"]),
    "fresh_air_prob": (["--fresh-air-prob", "1.5"], ["fresh_air_prob", "[0, 1]", "1.5"]),
    "target_entropy": (["--target-entropy", "1000"], ["target_entropy", "[-100, 100]", "1000"]),
    "alpha_clamp_order": (["--log-alpha-clamp", "2", "-20"], ["log_alpha_clamp", "low < high", "(2.0, -20.0)"]),
    "capacity_below_one_iteration": (["--capacity", "10"], ["ReplayConfig.capacity", ">= 1024", "got 10"]),
    "budget_conflict": ([*TOY, "--batch-size", "32", "--replay-ratio", "12", "--updates-per-iteration", "5"],
                        ["replay_ratio 12.0 means 3 updates", "updates_per_iteration is 5"]),
    "num_envs_not_int": (["--num-envs", "abc"], ["--num-envs", "invalid int value", "'abc'"]),
    "symmetry_choice": (["--symmetry", "sideways"], ["--symmetry", "invalid choice", "'sideways'"]),
    "unknown_flag": (["--speed", "4"], ["unrecognized arguments", "--speed 4"]),
    "device_missing_gpu": (["--device", "cuda:7"], ["--device cuda:7", "CUDA device(s)", "allowed"]),
    "device_unknown": (["--device", "tpu"], ["--device", "cpu, cuda or cuda:N", "'tpu'"]),
    "config_missing": (["--config", "/missing.yaml"], ["--config /missing.yaml", "no such file"]),
    "config_kind": ([*TOY, "--config", "{d}/kinds.yaml"], ["TrainConfig.num_envs", "must be a int", "'many'"]),
    "config_section": ([*TOY, "--config", "{d}/sections.yaml"], ["unknown config sections", "'bogus'"]),
    "config_syntax": ([*TOY, "--config", "{d}/syntax.yaml"], ["syntax.yaml is not readable YAML"]),
    "config_not_mapping": ([*TOY, "--config", "{d}/list.yaml"], ["list.yaml must be a mapping", "list"]),
    "resume_missing": (["--resume", "/missing.pt"], ["/missing.pt", "no such file"]),
    "resume_truncated": ([*TOY, "--resume", "{d}/truncated.pt"], ["truncated.pt is truncated or corrupt", "bytes"]),
    "resume_garbage": ([*TOY, "--resume", "{d}/garbage.pt"], ["garbage.pt is truncated or corrupt", "4096 bytes"]),
    "resume_other_network": ([*TOY, "--resume", "{d}/run/checkpoint.pt", "--preset", "cpu"],
                             ["cannot resume", "network.width 16 -> 64"]),
    "eval_objects_above_slots": (["--eval-objects", "9"], ["--eval-objects", "TrainConfig.eval_objects", "[0, 8]", "9"]),
    "eval_gap": (["--eval-gap", "2"], ["--eval-gap", "TrainConfig.eval_gap", "[0, 1]", "2.0"]),
    "eval_opposite": (["--eval-opposite", "1.5"], ["--eval-opposite", "eval_opposite", "1.5"]),
    "demos_negative": (["--demos", "-2"], ["--demos", "TrainConfig.demos", ">= 0", "-2"]),
    "demo_fraction": (["--demo-fraction", "1.5"], ["--demo-fraction", "SACConfig.demo_fraction", "[0, 1]", "1.5"]),
    "tf32_value": (["--tf32", "maybe"], ["--tf32", "expected on or off", "'maybe'"]),
    "update_mode_choice": (["--update-mode", "graph"], ["--update-mode", "invalid choice", "'graph'"]),
    "log_dir_below_a_file": ([*TOY, "--log-dir", "{d}/tiny.yaml/run"], ["--log-dir", "tiny.yaml/run",
                                                                         "cannot make the folder", "Not a directory"]),
    "log_dir_in_proc": ([*TOY, "--log-dir", "/proc/forbidden/x"], ["--log-dir /proc/forbidden/x", "cannot make"]),
    "config_binary": (["--config", "{d}/binary.yaml"], ["--config", "binary.yaml", "not a text YAML file",
                                                        "0x80 at offset 0"]),
    "checkpoint_plain_pickle": ([*TOY, "--resume", "{d}/plain.pkl"], ["plain.pkl", "plain pickle",
                                                                      "not a weights-only torch checkpoint",
                                                                      "not unpickled"]),
}


def one_line_exit(capsys, main, argv):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


@pytest.mark.parametrize("case", sorted(CASES))
def test_train_sac_bad_input_is_one_line_and_exit_2(case, files, capsys):
    argv, fragments = CASES[case]
    line = one_line_exit(capsys, cli.main, [a.replace("{d}", str(files)) for a in argv])
    assert line.startswith("python -m train.sac: error: ")
    for fragment in fragments:
        assert fragment in line, f"{fragment!r} not in {line!r}"


TOOL_CASES = {  # id: (module, argv, fragments)
    "demo_num_envs": ("demo", ["--num-envs", "-3"], ["--num-envs", ">= 1", "-3"]),
    "demo_objects": ("demo", ["--objects", "9"], ["--objects", "[1, 8]", "9"]),
    "demo_usd_worlds": ("demo", ["--usd-worlds", "5"], ["--usd-worlds", "[0, 2)", "'5'"]),
    "demo_device": ("demo", ["--device", "cuda:7"], ["--device cuda:7", "allowed"]),
    "demo_task": ("demo", ["--task", "juggle"], ["--task", "invalid choice", "'juggle'"]),
    "demo_substeps": ("demo", ["--device", "cpu", "--substeps", "3"], ["substeps", "even", "3"]),
    "export_seconds": ("export_usd", ["--out", "x.usda", "--seconds", "0"], ["--seconds", "> 0", "got 0"]),
    "export_worlds": ("export_usd", ["--out", "x.usda", "--worlds", "0,x"], ["--worlds", "[0, 2)", "'0,x'"]),
    "export_out_missing": ("export_usd", [], ["--out"]),
    "bench_sim_steps": ("bench_sim", ["--device", "cpu", "--steps", "0"], ["--steps", ">= 1", "got 0"]),
    "bench_sim_worlds": ("bench_sim", ["--device", "cpu", "--num-envs", "0,4"], ["--num-envs", ">= 1", "'0,4'"]),
    "bench_env_objects": ("bench_env", ["--device", "cpu", "--objects", "0"], ["--objects", "[1, 8]", "got 0"]),
    "bench_sim_field_flag": ("bench_sim", ["--device", "cpu", "--sim.substeps", "3"], ["--sim.substeps: ", "even", "3"]),
    "demo_scene_field_flag": ("demo", ["--device", "cpu", "--scene.max-objects", "0"],
                              ["--scene.max-objects: SceneConfig.max_objects", "[1, 16]", "got 0"]),
    "bench_env_safety_field": ("bench_env", ["--device", "cpu", "--safety.force-penalty", "-1"],
                               ["--safety.force-penalty: SafetyConfig.force_penalty", "-1.0"]),
}


@pytest.mark.parametrize("case", sorted(TOOL_CASES))
def test_tool_bad_input_is_one_line_and_exit_2(case, capsys):
    import importlib

    module, argv, fragments = TOOL_CASES[case]
    line = one_line_exit(capsys, importlib.import_module(f"tools.{module}").main, argv)
    assert ": error: " in line
    for fragment in fragments:
        assert fragment in line, f"{fragment!r} not in {line!r}"


PPO_CASES = {  # id: (argv, fragments)
    "num_envs": (["--num-envs", "0"], ["--num-envs: PPOTrainConfig.num_envs", "got 0"]),
    "learning_rate": (["--ppo.learning-rate", "2"], ["--ppo.learning-rate: PPOConfig.learning_rate", "2.0"]),
    "schedule": (["--ppo.schedule", "linear"], ["--ppo.schedule", "invalid choice", "'linear'"]),
    "env_field": (["--env.task.idle-steps", "0"], ["--env.task.idle-steps: TaskConfig", "idle_steps >= 1"]),
}


@pytest.mark.parametrize("case", sorted(PPO_CASES))
def test_train_ppo_bad_input_is_one_line_and_exit_2(case, capsys):
    from train import ppo

    argv, fragments = PPO_CASES[case]
    line = one_line_exit(capsys, ppo.main, argv)
    assert line.startswith("python -m train.ppo: error: ")
    for fragment in fragments:
        assert fragment in line, f"{fragment!r} not in {line!r}"


EVALUATE_CASES = {  # id: (argv, fragments)
    "missing": (["/missing.pt"], ["checkpoint /missing.pt: no such file"]),
    "garbage": (["{d}/garbage.pt"], ["garbage.pt is truncated or corrupt"]),
    "truncated": (["{d}/truncated.pt"], ["truncated.pt is truncated or corrupt"]),
    "toy_checkpoint": (["{d}/run/checkpoint.pt"], ["trained on the toy env", "sim env only"]),
    "yaml_not_checkpoint": (["{d}/tiny.yaml"], ["tiny.yaml is truncated or corrupt"]),
    "nothing": ([], ["nothing to evaluate"]),
    "gap": (["--expert", "--gap", "2"], ["--gap", "[0, 1]", "2.0"]),
    "objects": (["--expert", "--objects", "1,9"], ["--objects", "9", "1..8"]),
    "episodes": (["--expert", "--episodes", "0"], ["--episodes", "0", ">= 1"]),
}


@pytest.mark.parametrize("case", sorted(EVALUATE_CASES))
def test_train_evaluate_bad_input_is_one_line_and_exit_2(case, files, capsys):
    """Every checkpoint is checked before any env is built: one line, exit 2, no traceback."""
    from train import evaluate

    argv, fragments = EVALUATE_CASES[case]
    line = one_line_exit(capsys, evaluate.main, [a.replace("{d}", str(files)) for a in argv])
    assert ": error: " in line
    for fragment in fragments:
        assert fragment in line, f"{fragment!r} not in {line!r}"


@pytest.mark.slow
def test_real_processes_exit_2_with_one_line():
    env = {**os.environ, "PYTHONPATH": REPO}
    runs = [subprocess.Popen([sys.executable, "-m", module, *argv], cwd=REPO, env=env, text=True,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
            for module, argv in (("train.sac", ["--num-envs", "-3"]), ("tools.demo", ["--objects", "99"]))]
    for run, expected in zip(runs, ("python -m train.sac: error: --num-envs: TrainConfig.num_envs must be >= 1",
                                    "python -m tools.demo: error: --objects must be in [1, 8], got 99")):
        out, err = run.communicate(timeout=300)
        assert run.returncode == 2, err
        assert err.strip().splitlines() == [err.strip()] and err.startswith(expected), err
        assert "Traceback" not in err
