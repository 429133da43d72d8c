"""Data-parallel training (train.distributed) with 2 gloo processes on the CPU, on the toy env."""

from __future__ import annotations

import socket

import pytest
import torch
import torch.multiprocessing as mp

from scenes.layout import PACING

from tests.distributed_worker import run_rank
from tests.toy_runs import tiny_toy_runner

ITERATIONS = 6


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory):
    out = tmp_path_factory.mktemp("ddp")
    mp.spawn(run_rank, args=(2, free_port(), str(out), ITERATIONS), nprocs=2, join=True)
    return out, [torch.load(out / f"rank{r}.pt", weights_only=False) for r in range(2)]


@pytest.mark.slow  # two spawned ranks (the module's fixture)
def test_ranks_see_different_worlds_but_keep_identical_networks(two_ranks):
    _, (r0, r1) = two_ranks
    assert not torch.equal(r0["first_obs"], r1["first_obs"])  # episodes seeded per rank
    assert r0["updates"] == r1["updates"] > 0
    # Averaged gradients: after updates on different data the parameters are still bit-equal.
    assert torch.equal(r0["params"], r1["params"])


@pytest.mark.slow  # two spawned ranks (the module's fixture)
def test_success_and_curriculum_statistics_are_summed_over_ranks(two_ranks):
    _, (r0, r1) = two_ranks
    for r in (r0, r1):
        # Rank 0 reported 1 of 10, rank 1 2 of 10: every rank sees 3 of 20.
        assert r["table"][1, 0].tolist() == [3.0, 20.0]
        assert r["table"].sum() == 23.0
        # Curriculum window: rank r added (2 (r + 1), 4) at (1, 1): both ranks add (6, 8).
        assert r["curriculum_added"][1, 1].tolist() == [6.0, 8.0]
        assert r["curriculum_added"].sum() == 14.0


@pytest.mark.slow  # two spawned ranks (the module's fixture)
def test_only_rank_0_writes_logs_and_checkpoints(two_ranks):
    out, _ = two_ranks
    written = sorted(p.name for p in (out / "log0").iterdir())
    assert "checkpoint.pt" in written and any(n.startswith("events.out.tfevents") for n in written)
    assert not (out / "log1").exists()


@pytest.mark.slow  # two spawned ranks (the module's fixture)
def test_a_two_rank_checkpoint_resumes_in_one_process(two_ranks, tmp_path):
    out, (r0, _) = two_ranks
    runner = tiny_toy_runner(tmp_path / "resumed", ITERATIONS + 2)
    runner.load(str(out / "log0" / "checkpoint.pt"))
    assert runner.iteration == r0["iteration"] == ITERATIONS
    assert runner.env_steps == r0["env_steps"] == 2 * 8 * ITERATIONS  # counted over both ranks
    a = runner.agent
    params = torch.cat([p.detach().reshape(-1) for p in a.policy.parameters()]
                       + [p.detach().reshape(-1) for p in a.critic.parameters()])
    assert torch.equal(params, r0["params"])
    runner.run()
    assert runner.iteration == ITERATIONS + 2 and a.updates > r0["updates"]


def test_the_sim_env_advances_its_curricula_on_given_statistics_only_when_told():
    """With ``advance_curriculum_in_step = False`` a step only counts episodes; the rules then fire
    on the statistics passed to ``advance_curriculum`` (the ranks' sum), not on the env's own."""
    from bimanual_newton import EnvConfig, make_env

    env = make_env(2, device="cpu", config=EnvConfig(seed=1))
    env.advance_curriculum_in_step = False
    opposite = env.curriculum_values["opposite_goal_prob"]
    own = torch.zeros(tuple(env.curriculum_stats.shape))
    own[1, 0] = torch.tensor([190.0, 200.0])  # 1 object, 0 handovers: 0.95 > the 0.7 threshold
    env.reset()
    env.curriculum_stats.copy_(own)
    env.curriculum_pacing.zero_()  # the env's own cohort complete: its rule would decide now
    env.step(torch.zeros(2, 8))
    assert env.curriculum_values["opposite_goal_prob"] == opposite
    assert (env.curriculum_stats.cpu().numpy()[1, 0] >= [190.0, 200.0]).all()  # counted, not consumed
    summed, pacing = torch.zeros_like(own), torch.zeros(tuple(env.curriculum_pacing.shape))  # a complete cohort
    summed[1, 0] = torch.tensor([100.0, 200.0])  # 0.5: below the threshold
    env.advance_curriculum(summed, pacing)
    assert env.curriculum_values["opposite_goal_prob"] == opposite
    assert summed.sum() == 0.0 and pacing[PACING["open"]] == 1.0  # decided: the next window opened
    summed[1, 0] = torch.tensor([150.0, 200.0])  # 0.75: above
    pacing.zero_()
    env.advance_curriculum(summed, pacing)
    step = env.config.curriculum.opposite_step
    assert env.curriculum_values["opposite_goal_prob"] == pytest.approx(opposite + step)
    assert pacing[PACING["changes"]] == 1.0
    assert summed.sum() == 0.0  # a new window starts on the statistics that fired


def test_curriculum_sync_hands_the_window_back_to_the_env():
    """Under ranks the env only counts; :class:`CurriculumSync` decides on the sums and hands the
    window's state (open, steps, decisions) back to the env, whose resets admit by it. One process
    (the sums are its own counts), 2 CPU worlds, 3-step episodes, cohorts of 2 episodes."""
    from bimanual_newton import CurriculumConfig, EnvConfig, TaskConfig, make_env
    from train.distributed import CurriculumSync, Distributed

    config = EnvConfig(seed=2, task=TaskConfig(steps_per_object=3),
                       curriculum=CurriculumConfig(cohort_episodes=2, cohort_steps=1, min_episodes=1))
    env = make_env(2, device="cpu", config=config)
    sync = CurriculumSync(env, Distributed())
    env.reset()
    sync.restart()
    for _ in range(12):
        env.step(torch.zeros(2, 8))
        sync.sync()
        for name in ("open", "steps", "decisions", "changes"):
            assert env.curriculum_pacing[PACING[name]] == sync.pacing[PACING[name]], name
    assert sync.pacing[PACING["decisions"]] >= 2  # cohorts completed and were judged on the sums
