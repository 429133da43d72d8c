"""Tests only a CUDA device can run (marker ``gpu``; skipped without CUDA): the learner's CUDA
options, the CUDA-graph warm-up, and checkpoints written on CUDA read on the CPU.

On the GPU machine, after ``source .device/setup.sh``: ``python -m pytest -q -m gpu tests/test_gpu.py``
(the learner's tests need torch alone)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from train.networks import NetworkConfig
from train.relabel import RelabelConfig
from train.sac import SAC, SACConfig

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]

SMALL = NetworkConfig(width=32, heads=2, layers=1, feedforward=64, head_hidden=32)


def toy_replay(device):
    from tests.test_train_demos import replay_at

    replay = replay_at(0.3, rows=8, worlds=16, objects=2)
    for name, value in vars(replay).items():
        if torch.is_tensor(value):
            setattr(replay, name, value.to(device))
    replay.device = torch.device(device)
    return replay


@pytest.mark.parametrize("fields", [{"tf32": True}, {"bf16": True}, {"fused_adam": True},
                                    {"bf16": True, "fused_adam": True}])
def test_the_learners_cuda_options_update(fields):
    """TF32, bf16 and fused Adam on CUDA: updates run, losses finite, the networks move, TF32's switch set."""
    agent = SAC(SACConfig(batch_size=64, update_mode="eager", **fields), SMALL, "cuda",
                relabel=RelabelConfig(mode="none"))
    replay = toy_replay("cuda")
    before = [p.detach().clone() for p in agent.critic.parameters()]
    generator = torch.Generator(device="cuda").manual_seed(0)
    for _ in range(3):
        losses = agent.update(replay, generator)
    assert all(bool(torch.isfinite(v).all()) for v in losses.values())
    assert any(not torch.equal(a, b) for a, b in zip(before, agent.critic.parameters()))
    if fields.get("tf32"):
        assert torch.backends.cuda.matmul.allow_tf32


def test_the_cuda_graph_warm_up_leaves_the_learner_as_one_eager_update_would():
    """The same start and batch: one graphed update (after its warm-up and capture) and one eager
    update leave the same networks and Adam moments (TF32 off: fp32 both), up to fp32 rounding: the
    captured kernels may sum in another order (H200, 2026-12-25: one weight of 1024 off by 4.6e-6), so
    every difference must stay far below the step one update takes (a warm-up update left in would
    double it)."""
    agents = []
    for mode in ("eager", "cuda_graph"):
        torch.manual_seed(0)
        agents.append(SAC(SACConfig(batch_size=64, update_mode=mode, tf32=False), SMALL, "cuda",
                          relabel=RelabelConfig(mode="none")))
    eager, graphed = agents
    graphed.load_state_dict(eager.state_dict())
    start = [p.detach().clone() for p in eager.critic.parameters()]
    replay = toy_replay("cuda")
    batch = eager.make_batch(replay, torch.Generator(device="cuda").manual_seed(1))
    eager.update_batch(batch)
    graphed.update_batch(dataclasses.replace(batch))
    assert graphed.update_mode == "cuda_graph"
    for s0, a, b in zip(start, eager.critic.parameters(), graphed.critic.parameters()):
        step = float((a - s0).detach().abs().max())
        diff = float((b - a).detach().abs().max())
        assert step > 0 and diff <= 0.25 * step, (diff, step)
    sa, sb = eager.critic_optimizer.state_dict()["state"], graphed.critic_optimizer.state_dict()["state"]
    for i in sa:
        scale = float(sa[i]["exp_avg"].abs().max())
        # Atomic sums (index_add) make the gradients' rounding differ too (H200: 0.2 % of the largest moment);
        # a warm-up update left in would leave moments ~1.9x as large.
        assert float((sb[i]["exp_avg"] - sa[i]["exp_avg"]).abs().max()) <= 0.02 * scale + 1e-12
        assert float(sb[i]["step"]) == float(sa[i]["step"]) == 1.0


def test_a_checkpoint_written_on_cuda_loads_on_the_cpu(tmp_path):
    """A toy run on CUDA: its checkpoint resumes on the CPU (sampling generator of another kind,
    capturable Adam) and exports with tools.export_policy."""
    from tests.toy_runs import TINY_TOY_YAML
    from tools.export_policy import main as export_main
    from train.config import load_config, parse_args
    from train.runner import build_runner

    yaml = tmp_path / "tiny.yaml"
    yaml.write_text(TINY_TOY_YAML)
    common = ["--env", "toy", "--num-envs", "8", "--config", str(yaml)]
    runner = build_runner(load_config(parse_args(
        [*common, "--device", "cuda", "--max-iterations", "3", "--log-dir", str(tmp_path / "cuda_run")])))
    assert runner.device.type == "cuda"
    runner.run()
    path = tmp_path / "cuda_run" / "checkpoint.pt"
    args = parse_args([*common, "--device", "cpu", "--resume", str(path), "--max-iterations", "4",
                           "--log-dir", str(tmp_path / "cpu_run")])
    resumed = build_runner(load_config(args))
    resumed.load(str(path))
    resumed.run()
    assert resumed.iteration == 4
    assert export_main([str(path), "--format", "torchscript", "--out", str(tmp_path / "policy.pt")]) in (0, None)
    assert (tmp_path / "policy.pt").exists()
