"""The train CLI's one entry point (issue 24 item 3): ``python -m train`` and ``python -m train.sac``
run the same ``train.cli.main``, which saves the final checkpoint once and is quiet like the tools
(Warp's "Module ... load" lines only with ``--verbose``)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tests.toy_runs import TINY_TOY_YAML
from train import cli
from train.runner import Runner

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_main_saves_the_final_checkpoint_once(tmp_path, monkeypatch):
    (tmp_path / "tiny.yaml").write_text(TINY_TOY_YAML)
    saved = []
    real_save = Runner.save
    monkeypatch.setattr(Runner, "save", lambda self, path=None: saved.append(path) or real_save(self, path))
    runner = cli.main(["--env", "toy", "--device", "cpu", "--num-envs", "8", "--max-iterations", "2",
                       "--log-dir", str(tmp_path / "run"), "--config", str(tmp_path / "tiny.yaml")])
    assert saved == [None]  # run()'s own save on the way out; main() adds none
    assert runner.iteration == 2 and (tmp_path / "run" / "checkpoint.pt").exists()


@pytest.mark.parametrize("start", ["--resume", "--init-from"])
def test_a_resume_reads_its_checkpoint_once(tmp_path, monkeypatch, start):
    """``--resume`` / ``--init-from``: the file is read (and checked) once, before the env is built, and
    that state is what the runner restores: its counters come back."""
    from train import checkpoint, config as run_config, runner as runner_module

    (tmp_path / "tiny.yaml").write_text(TINY_TOY_YAML)
    base = ["--env", "toy", "--device", "cpu", "--num-envs", "8", "--config", str(tmp_path / "tiny.yaml")]
    first = cli.main(base + ["--max-iterations", "2", "--log-dir", str(tmp_path / "run")])
    reads = []
    real_read = checkpoint.read_checkpoint
    counting = lambda path, device="cpu": reads.append(path) or real_read(path, device)  # noqa: E731
    monkeypatch.setattr(run_config, "read_checkpoint", counting)
    monkeypatch.setattr(runner_module, "read_checkpoint", counting)
    path = str(tmp_path / "run" / "checkpoint.pt")
    again = cli.main(base + [start, path, "--max-iterations", "3", "--log-dir", str(tmp_path / "again")])
    assert reads == [path]
    assert again.agent.updates >= first.agent.updates
    if start == "--resume":
        assert again.iteration == 3 and again.env_steps > first.env_steps


@pytest.mark.slow
def test_the_sim_run_prints_warp_module_lines_only_with_verbose(tmp_path):
    """Both spellings on the CPU sim env (Warp loads its modules there; the toy loads no Warp)."""
    env = {**os.environ, "PYTHONPATH": REPO}
    argv = ["--device", "cpu", "--preset", "cpu", "--num-envs", "2", "--max-iterations", "1"]
    runs = {name: subprocess.Popen([sys.executable, "-m", module, *argv, "--log-dir", str(tmp_path / name), *extra],
                                   cwd=REPO, env=env, text=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
            for name, module, extra in (("quiet", "train.sac", []), ("verbose", "train", ["--verbose"]))}
    lines = {}
    for name, run in runs.items():
        out, _ = run.communicate(timeout=900)
        assert run.returncode == 0, out[-3000:]
        lines[name] = out.splitlines()
        assert any(line.startswith(f"checkpoint {tmp_path / name}") for line in lines[name]), out[-3000:]
    module_lines = {name: [line for line in out if line.startswith("Module ")] for name, out in lines.items()}
    assert module_lines["quiet"] == [], module_lines["quiet"][:5]
    assert len(module_lines["verbose"]) > 10


def test_the_root_config_checks_across_sections_and_comes_back_from_a_checkpoint():
    """``RunConfig``: the env's config must be the kind ``train.env`` names, the replay must hold one
    iteration, and a checkpoint's sections read back as the same tree (less the device, not carried)."""
    import dataclasses

    from bimanual_newton.toy import ToyConfig
    from train.config import RunConfig, TrainConfig, saved_config
    from train.replay import ReplayConfig

    with pytest.raises(TypeError, match="RunConfig.env must be a ToyConfig for train.env 'toy', got EnvConfig"):
        RunConfig(train=TrainConfig(env="toy"))
    with pytest.raises(ValueError, match=r"ReplayConfig.capacity must be >= 2048 .* got 2000"):
        RunConfig(train=TrainConfig(num_envs=1024, steps_per_iteration=2), replay=ReplayConfig(capacity=2000))
    config = RunConfig(train=TrainConfig(env="toy", seed=3, device="cpu", log_every=7),
                       env=ToyConfig(seed=3, num_objects=2))
    back = saved_config({"configs": config.sections()})
    assert back == dataclasses.replace(config, train=dataclasses.replace(config.train, device=None))
    assert isinstance(back.env, ToyConfig) and back.sections()["train"]["log_every"] == 7
