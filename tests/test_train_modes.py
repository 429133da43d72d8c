"""How the learner runs: the auto update mode and its fallback, the refusals
made before any env is built, an overlapped run that resumes, act()'s output owned by the caller,
and the periodic evaluation at a fixed task while the curricula move."""

from __future__ import annotations

import pytest
import torch

from tests.test_train_slots import SMALL, prefix_batch
from tests.toy_runs import tiny_toy_runner
from train import cli
from train.config import load_config, parse_args
from train.runner import build_runner
from train.distributed import Distributed
from train.relabel import RelabelConfig
from train.sac import SAC, SACConfig, resolve_update_mode

CPU, CUDA = torch.device("cpu"), torch.device("cuda")


def test_auto_picks_the_cuda_graph_on_one_cuda_device_only():
    auto = SACConfig()
    assert auto.update_mode == "auto"
    assert resolve_update_mode(auto, CUDA, distributed=False)[0] == "cuda_graph"
    assert resolve_update_mode(auto, CPU, distributed=False)[0] == "eager"
    assert resolve_update_mode(auto, CUDA, distributed=True)[0] == "eager"
    overhead = SACConfig(compile=True, compile_mode="reduce-overhead")
    assert resolve_update_mode(overhead, CUDA, distributed=False) == (
        "eager", "auto: compile mode reduce-overhead makes CUDA graphs of its own")
    assert resolve_update_mode(SACConfig(update_mode="eager"), CUDA, distributed=False) == ("eager", "asked")
    assert resolve_update_mode(SACConfig(update_mode="cuda_graph"), CPU, distributed=False) == ("cuda_graph", "asked")
    with pytest.raises(ValueError, match="'cuda_graph' is for one process"):
        resolve_update_mode(SACConfig(update_mode="cuda_graph"), CUDA, distributed=True)


class FailingCapture:
    def __call__(self, batch, with_actor):
        raise RuntimeError("operation not permitted when stream is capturing\nmore detail")


@pytest.mark.parametrize("mode", ["auto", "cuda_graph"])
def test_a_failed_capture_falls_back_to_eager_under_auto_only(mode, capsys):
    torch.manual_seed(0)
    agent = SAC(SACConfig(batch_size=64, update_mode=mode), SMALL, "cpu")
    agent._graphed, agent.update_mode = FailingCapture(), "cuda_graph"  # as on CUDA
    batch = prefix_batch(0, 2)
    if mode == "cuda_graph":
        with pytest.raises(RuntimeError, match="stream is capturing"):
            agent.update_batch(batch)
        return
    before = [p.detach().clone() for p in agent.critic.parameters()]
    out = agent.update_batch(batch)
    assert "capture failed (operation not permitted when stream is capturing); updates run eager" in capsys.readouterr().out
    assert (agent.update_mode, agent._graphed, agent.updates) == ("eager", None, 1)
    assert bool(out["nonfinite/ok"]) and any(not torch.equal(a, b) for a, b in zip(before, agent.critic.parameters()))


def test_cuda_graph_under_torchrun_is_refused_by_the_agent_a_library_caller_builds(tmp_path):
    """The command line refuses it before the process group (next test); a caller of build_runner
    is refused by the agent itself."""
    config = load_config(parse_args(["--env", "toy", "--device", "cpu", "--update-mode", "cuda_graph",
                                     "--log-dir", str(tmp_path)]))
    with pytest.raises(ValueError, match="SACConfig.update_mode 'cuda_graph' is for one process; use 'eager' or "
                                         "'auto' under torchrun"):
        build_runner(config, Distributed(rank=0, world_size=2))


def test_main_refuses_cuda_graph_under_torchrun_before_joining_the_process_group(tmp_path, monkeypatch, capsys):
    """``torchrun ... -m train.sac --update-mode cuda_graph``: one line naming the flag, exit 2, and
    neither the process group nor the env was started."""
    joined = []
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setattr(cli, "init_distributed", lambda *a: joined.append(a))
    with pytest.raises(SystemExit) as stop:
        cli.main(["--env", "toy", "--device", "cpu", "--update-mode", "cuda_graph", "--log-dir", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert stop.value.code == 2 and joined == [] and len(err.splitlines()) == 1, err
    assert "--update-mode: SACConfig.update_mode 'cuda_graph' is for one process" in err, err


def test_hiding_the_partner_arm_in_the_env_is_refused_under_symmetry(tmp_path):
    yaml = tmp_path / "hide.yaml"
    yaml.write_text("env: {task: {hide_partner_arm: true}}\n")
    for symmetry in ("actor", "critic", "both"):
        with pytest.raises(ValueError, match=f"hide_partner_arm needs --symmetry none \\(got {symmetry}\\)"):
            load_config(parse_args(["--config", str(yaml), "--symmetry", symmetry]))
    config = load_config(parse_args(["--config", str(yaml), "--symmetry", "none"]))
    assert config.env.task.hide_partner_arm


def test_the_help_names_the_default_moved_rule(capsys):
    with pytest.raises(SystemExit):
        parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"(default {RelabelConfig().moved_rule})" in text


def test_act_returns_a_tensor_of_its_own():
    agent = SAC(SACConfig(batch_size=64), SMALL, "cpu")
    fixed = torch.zeros(4, 8)
    agent._policy = lambda tokens, mask, deterministic=False: (fixed, torch.zeros(4))  # a graph's output buffer
    action = agent.act(torch.zeros(4, 3, 24), torch.ones(4, 3))
    fixed.fill_(1.0)  # the next replay overwrites it
    assert torch.equal(action, torch.zeros(4, 8))


def test_an_overlapped_run_resumes(tmp_path):
    """After a resume the replay starts empty: overlap waits until it holds warmup_steps and one
    learning iteration has run (it drew from the empty replay before)."""
    first = tiny_toy_runner(tmp_path / "run", 4, flags=("--overlap-collection",))
    first.run()
    resumed = tiny_toy_runner(tmp_path / "run", 8, flags=("--overlap-collection",))
    resumed.load(str(tmp_path / "run" / "checkpoint.pt"))
    assert resumed.agent.updates > 0 and resumed.replay.added == 0
    seen = []
    update = resumed.update
    resumed.update = lambda: seen.append(resumed.replay.added) or update()
    resumed.run()
    assert resumed.iteration == 8 and seen and min(seen) >= resumed.config.train.warmup_steps


def test_the_periodic_evaluation_runs_at_the_fixed_task(tmp_path, monkeypatch):
    from train.evaluation import periodic
    runner = tiny_toy_runner(tmp_path / "run", 1, flags=("--eval-gap", "0.25", "--eval-objects", "2"))
    seen = {}

    def first_episodes(env, policy, check_every):
        seen["curriculum"] = env.curriculum.tolist()
        return original(env, policy, check_every)

    original = periodic.first_episodes
    monkeypatch.setattr(periodic, "first_episodes", first_episodes)
    curriculum = runner.env.curriculum.clone()
    runner.evaluation.evaluate()
    assert seen["curriculum"] == pytest.approx([0.25, float(curriculum[1]), 2.0])
    assert torch.equal(runner.env.curriculum, curriculum), "the training curricula come back"
    with pytest.raises(ValueError, match="TrainConfig.eval_gap must be in"):
        type(runner.config.train)(eval_gap=1.5)


RAMP_YAML = ("network: {width: 16, heads: 2, layers: 1, feedforward: 16, head_hidden: 16}\n"
             "sac: {batch_size: 32}\nreplay: {capacity: 160}\n"
             "train: {warmup_steps: 2, update_ramp: 0.5, updates_per_iteration: 4, log_every: 50}\n"
             "toy: {scene: {max_objects: 2}}\n")
"""8 worlds, a 20-row replay: the ramp ends at 10 rows (0.5 of it)."""


def ramp_runner(log_dir, iterations, *flags):
    yaml = f"{log_dir}.yaml"
    with open(yaml, "w") as f:
        f.write(RAMP_YAML)
    return build_runner(load_config(parse_args(
        ["--env", "toy", "--device", "cpu", "--num-envs", "8", "--max-iterations", str(iterations), "--log-dir",
         str(log_dir), "--config", yaml, *flags])))


def expected_updates(fills: list[int], per_iteration: int = 4, ramp_rows: int = 10) -> list[int]:
    """The rule by hand, in exact fractions: an iteration owes per_iteration x min(1, fill / ramp_rows)."""
    from fractions import Fraction

    credit, out = Fraction(0), []
    for fill in fills:
        credit += per_iteration * min(Fraction(1), Fraction(fill, ramp_rows))
        out.append(int(credit))
        credit -= int(credit)
    return out


@pytest.mark.parametrize("flags", [(), ("--overlap-collection",)])
def test_updates_grow_with_the_replays_fill_after_a_start_and_a_resume(tmp_path, flags):
    """Each learning iteration's updates equal the rule applied to the replay's fill at that moment
    (computed here in exact fractions), from a start and again from a resume (empty replay), with the
    env stepped before or beside the updates."""
    def record(runner):
        fills, ran = [], []
        update, due = runner.update, runner.schedule.due
        runner.update = lambda: ran.append(runner.replay.filled) or update()
        runner.schedule.due = lambda replay: fills.append(replay.filled) or due(replay)
        return fills, ran

    first = ramp_runner(tmp_path / "run", 14, *flags)
    start = record(first)
    first.run()
    resumed = ramp_runner(tmp_path / "run", 28, *flags)
    resumed.load(str(tmp_path / "run" / "checkpoint.pt"))
    after_resume = record(resumed)
    resumed.run()
    for fills, ran in (start, after_resume):
        assert fills[0] == 2, "learning starts at warmup_steps rows (the replay is refilled after a resume)"
        expected = expected_updates(fills)
        assert ran == [fill for fill, n in zip(fills, expected) for _ in range(n)], (fills, expected)
        assert expected[0] == 0 and expected[-1] == 4 and sum(expected) < 4 * len(fills)
