"""Portable checkpoints (:mod:`train.portable`): parts no larger than asked, a resume from the
manifest that restores what the checkpoint held (the curricula's pacing included), Adam's moments
only when asked, and a clear error for a missing or altered part."""

from __future__ import annotations

import json
import os

import pytest
import torch

from scenes.layout import PACING
from tests.toy_runs import tiny_toy_runner
from train.checkpoint import CheckpointError, read_checkpoint
from train.portable import main, write_portable


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A 3-iteration toy run whose pacing state was written by hand (the toy has no rule to pace)."""
    log_dir = tmp_path_factory.mktemp("portable") / "run"
    runner = tiny_toy_runner(log_dir, 3)
    runner.run()
    runner.curriculum_pacing[PACING["decisions"]] = 7.0
    runner.curriculum_pacing[PACING["changes"]] = 3.0
    runner.curriculum_stats[1, 1] = torch.tensor([4.0, 5.0])
    runner.save()
    return log_dir / "checkpoint.pt"


def test_parts_join_to_the_checkpoint_and_resume_with_the_pacing(saved, tmp_path):
    manifest = write_portable(str(saved), str(tmp_path / "p"), part_bytes=64 * 1024)
    parts = json.load(open(manifest))["parts"]
    assert len(parts) >= 2 and all(os.path.getsize(tmp_path / "p" / p["name"]) <= 64 * 1024 for p in parts)
    original, joined = read_checkpoint(str(saved)), read_checkpoint(str(tmp_path / "p"))  # the folder works too
    assert torch.equal(joined["curriculum_pacing"], original["curriculum_pacing"])
    for name in ("policy", "critic", "target_critic"):
        for key, value in original["agent"][name].items():
            assert torch.equal(joined["agent"][name][key], value), (name, key)
    resumed = tiny_toy_runner(tmp_path / "resumed", 5)  # its own log dir: the fixture's checkpoint stays
    resumed.load(manifest)
    assert resumed.iteration == 3
    assert resumed.curriculum_pacing[PACING["decisions"]] == 7.0 and resumed.curriculum_pacing[PACING["changes"]] == 3.0
    assert torch.equal(resumed.curriculum_stats[1, 1], torch.tensor([4.0, 5.0]))
    assert resumed.agent.actor_optimizer.state_dict()["state"] == {}, "moments travelled without --optimiser"
    resumed.run()
    assert resumed.iteration == 5 and resumed.curriculum_pacing[PACING["decisions"]] == 7.0


def test_moments_travel_when_asked(saved, tmp_path):
    original = read_checkpoint(str(saved))["agent"]["critic_optimizer"]["state"]
    joined = read_checkpoint(write_portable(str(saved), str(tmp_path / "q"), optimiser=True))
    moments = joined["agent"]["critic_optimizer"]["state"]
    assert moments.keys() == original.keys() and len(moments) > 0
    assert all(torch.equal(moments[k]["exp_avg"], original[k]["exp_avg"]) for k in moments)


def test_a_missing_or_altered_part_is_named(saved, tmp_path):
    manifest = write_portable(str(saved), str(tmp_path / "r"), part_bytes=64 * 1024)
    first = tmp_path / "r" / "portable.pt.001"
    data = bytearray(first.read_bytes())
    data[10] ^= 0xFF
    first.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="part portable.pt.001 is .* or its contents changed"):
        read_checkpoint(manifest)
    first.unlink()
    with pytest.raises(CheckpointError, match="part portable.pt.001 is missing"):
        read_checkpoint(manifest)


def test_the_command_line(saved, tmp_path, capsys):
    assert main([str(saved), str(tmp_path / "s"), "--part-mib", "0.1"]) == 0
    assert "parts" in capsys.readouterr().out and (tmp_path / "s" / "portable.json").exists()
    assert main([str(tmp_path / "nothing.pt"), str(tmp_path / "t")]) == 2
    assert "no such file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(saved), str(tmp_path / "u"), "--part-mib", "0"])


def test_a_checkpoint_written_on_cuda_resumes_on_the_cpu(saved, tmp_path, capsys):
    """A CUDA run's sampling generator state is 16 bytes (a CPU one's 5056): the resume says so and
    starts this run's generator from its seed; everything else is restored (the H200 climb's
    checkpoint resumed on the CPU failed on this before)."""
    state = torch.load(saved, weights_only=True)
    state["rng"]["generator"] = torch.zeros(16, dtype=torch.uint8)  # the size of a CUDA generator's state
    torch.save(state, tmp_path / "from_cuda.pt")
    resumed = tiny_toy_runner(tmp_path / "resumed", 5)
    seeded = resumed.generator.get_state().clone()
    resumed.load(str(tmp_path / "from_cuda.pt"))
    assert "sampling generator is of another device kind" in capsys.readouterr().out
    assert torch.equal(resumed.generator.get_state(), seeded) and resumed.iteration == 3


def test_a_cuda_runs_capturable_adam_steps_on_the_cpu(saved, tmp_path):
    """A CUDA run's Adam is capturable (its step count on the device); on the CPU that setting cannot
    step, so a resume keeps this process's own setting (the optimiser state itself is loaded)."""
    state = torch.load(saved, weights_only=True)
    for name in ("actor_optimizer", "critic_optimizer", "alpha_optimizer"):
        for group in state["agent"][name]["param_groups"]:
            group["capturable"] = True
    torch.save(state, tmp_path / "capturable.pt")
    resumed = tiny_toy_runner(tmp_path / "resumed", 5)
    resumed.load(str(tmp_path / "capturable.pt"))
    assert all(not g["capturable"] for g in resumed.agent.critic_optimizer.param_groups)
    resumed.run()  # its updates step Adam on the CPU
    assert resumed.iteration == 5 and resumed.agent.updates > state["agent"]["updates"]
