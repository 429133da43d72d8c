"""The toy env keeps the env's contract; the learner learns it (about 3.5 minutes of both cores)."""

from __future__ import annotations

import json
import os

import pytest
import torch

from bimanual_newton.reward import compute_reward
from bimanual_newton.toy import ToyConfig, ToyEnv, scripted_actions
from scenes import spaces
from scenes.config import SceneConfig
from scenes.layout import END_REASONS


def test_toy_env_keeps_the_env_contract():
    env = ToyEnv(64, "cpu", ToyConfig(num_objects=2, seed=1))
    obs = env.reset()
    k = env.max_objects
    assert obs.tokens.shape == (64, k, spaces.TOKEN_DIM) and obs.policy.shape == (64, spaces.policy_dim(k))
    g = torch.Generator().manual_seed(0)
    ended = torch.zeros(64, dtype=torch.bool)
    for _ in range(env.max_episode_length + 2):
        before = obs.tokens.clone()
        obs, reward, terminated, truncated, info = env.step(2 * torch.rand(64, 8, generator=g) - 1)
        final = info["final_observation"]
        twin, success = compute_reward(final.achieved_goal, final.desired_goal, final.object_mask, env.config.task)
        assert torch.equal(twin, reward) and torch.equal(success, info["success"])
        # Tokens are [robot (14), object (7), goal (3)] of the same observation.
        assert torch.equal(obs.tokens[..., :14], obs.robot.flatten(1)[:, None].expand(-1, k, -1))
        assert torch.equal(obs.tokens[..., 14:21], obs.objects) and torch.equal(obs.tokens[..., 21:], obs.desired_goal)
        assert (obs.object_mask.sum(-1) == 2).all()
        done = terminated | truncated
        assert not (terminated & truncated).any()
        names = [END_REASONS[int(c)] for c in info["end_reason"][done]]
        assert all(n != "running" for n in names)
        assert all((n == "success") == bool(t) for n, t in zip(names, terminated[done]))
        # A finished world restarted: its new observation is not its final one.
        if done.any():
            assert not torch.equal(obs.tokens[done], final.tokens[done])
        assert not torch.equal(before, obs.tokens)
        ended |= done
    assert ended.all(), "the time limit ends every episode"
    stats = env.episode_stats
    assert stats[..., 1].sum() >= 64 and stats[2, :, 1].sum() == stats[..., 1].sum()


def test_toy_starts_a_block_in_hand_at_the_configured_rate_and_carries_it():
    """As the env: block 0 starts closed in the hand over its table with start_in_hand_prob; a held
    block rises with its hand, the others stay on the table."""
    from bimanual_newton.config import TaskConfig

    n, p = 2000, 0.5
    env = ToyEnv(n, "cpu", ToyConfig(task=TaskConfig(steps_per_object=50, start_in_hand_prob=p), seed=2))
    obs = env.reset()
    tcp, width = obs.robot[..., spaces.TCP_POS].clone(), obs.robot[..., spaces.FINGER_WIDTH].clone()
    block = obs.achieved_goal[:, 0].clone()  # the env writes its observation in place
    arm = (block[:, 0] > 0).long()  # arm 0 works the table at negative x
    rows = torch.arange(n)
    in_hand = (block - tcp[rows, arm]).norm(dim=-1) < 1e-6
    rate = in_hand.float().mean().item()
    assert abs(rate - p) < 4 * (p * (1 - p) / n) ** 0.5, rate
    assert torch.allclose(width[rows, arm][in_hand], torch.tensor(0.04))  # closed on a block
    assert (width[in_hand.logical_not()] == 0.08).all()  # every other hand starts open
    up = torch.tensor([0.0, 0.0, 1.0, -1.0]).repeat(2)  # both hands up, fingers closed
    obs, *_ = env.step(up.expand(n, 8).clone())
    rise = obs.achieved_goal[:, 0, 2] - block[:, 2]
    hand_rise = obs.robot[rows, arm][:, spaces.TCP_POS][:, 2] - tcp[rows, arm, 2]
    assert (hand_rise > 0.05).all()  # up to the workspace's ceiling
    assert torch.allclose(rise[in_hand], hand_rise[in_hand], atol=1e-6)
    assert (rise[~in_hand] == 0).all()


def test_toy_truncates_idle_episodes_as_the_env():
    """No block moved more than idle_motion for idle_steps steps: truncated with end reason "idle";
    a world carrying its block keeps going."""
    from bimanual_newton.config import TaskConfig

    task = TaskConfig(steps_per_object=50, idle_steps=4, start_in_hand_prob=1.0)
    env = ToyEnv(2, "cpu", ToyConfig(task=task, opposite_goal_prob=0.0, seed=4))
    env.reset()
    still = torch.tensor([0.0, 0.0, 0.0, 1.0]).repeat(2)  # open: world 0 drops its block, then nothing moves
    carry = torch.tensor([0.0, 0.0, 0.0, -1.0]).repeat(2)
    sway = 1.0
    for step in range(1, 6):
        sway = -sway  # world 1 carries its block back and forth across y
        carry[1] = carry[5] = 0.5 * sway
        obs, _, terminated, truncated, info = env.step(torch.stack((still, carry)))
        ended_idle = END_REASONS[int(info["end_reason"][0])] == "idle"
        # Step 1 drops the block (it moves); steps 2..5 are still: the 4th still step ends it.
        assert bool(truncated[0]) == ended_idle == (step == 5), step
        assert not (terminated[1] or truncated[1]), step


def toy_success(policy, config: ToyConfig, worlds: int = 256) -> float:
    """Deterministic success rate over one episode per world on a fresh toy env."""
    env = ToyEnv(worlds, "cpu", config)
    obs = env.reset()
    finished = torch.zeros(worlds, dtype=torch.bool)
    succeeded = torch.zeros(worlds, dtype=torch.bool)
    for _ in range(env.max_episode_length):
        obs, _, terminated, truncated, _ = env.step(policy(obs))
        new = (terminated | truncated) & ~finished
        succeeded |= new & terminated
        finished |= new
    return float(succeeded.float().mean())


@pytest.mark.parametrize("opposite", [0.0, 0.8, 1.0])
def test_scripted_solver_solves_the_toy_task(opposite):
    """The toy task is solvable from the observation alone (pick, hand over the gap, place)."""
    config = ToyConfig(table_gap=0.30, opposite_goal_prob=opposite, seed=3)
    assert toy_success(lambda obs: scripted_actions(obs, config), config, worlds=256) >= 0.95


LEARNING_YAML = (
    # Best measured (benchmarks/notebook/2026-12.md, "Toy task, 7th session"): lr 2e-3, gamma 0.9, tau 0.01,
    # batch 512, 512 worlds, n-step 3, a small network; one object slot (K = 1: attention short-cut).
    "network: {width: 48, heads: 2, layers: 1, feedforward: 96, head_hidden: 48}\n"
    "sac: {batch_size: 512, lr: 0.002, tau: 0.01, gamma: 0.9, initial_alpha: 0.05, n_step: 3}\n"
    "replay: {capacity: 200000}\n"
    "train: {num_envs: 512, warmup_steps: 100, updates_per_iteration: 2, log_every: 100, eval_every: 100}\n"
    "toy: {scene: {max_objects: 1}}\n"
    # The window moved rule (the default, written out): with the paper's per-step rule object relabelling
    # reached only 0.13-0.16 evaluation success at 2400 iterations vs 0.91-0.93 with this one.
    "relabel: {moved_rule: window}\n")
LEARNING_ITERATIONS = 2400
"""About 3 minutes of training per run on one core of the 2-core dev box (RESULTS.md); an iteration
budget, not a clock, so a slower machine runs the same training."""


@pytest.mark.slow
def test_learner_solves_the_toy_task_and_relabelling_matters(tmp_path):
    """1 block, handover goals in 0.8 of the episodes: object relabelling and none train side by
    side (one core each) for the same iterations; the best evaluation's policy of each then runs on
    512 fresh worlds. Object relabelling must solve the task, none must do clearly worse. Measured on
    the 2-core box with the reference's incremental gripper and the window moved rule: object 0.87-0.93
    over replay sampling streams (0.871 with exact valid-row sampling), none 0.02."""
    import subprocess
    import sys

    from train.policy import load_policy

    yaml = tmp_path / "toy.yaml"
    yaml.write_text(LEARNING_YAML)
    runs = {mode: subprocess.Popen([sys.executable, "-m", "train.sac", "--env", "toy", "--device", "cpu",
                                    "--max-iterations", str(LEARNING_ITERATIONS), "--relabel", mode,
                                    "--log-dir", str(tmp_path / mode), "--config", str(yaml)],
                                   env={**os.environ, "OMP_NUM_THREADS": "1"}, stdout=subprocess.DEVNULL)
            for mode in ("object", "none")}
    assert all(run.wait() == 0 for run in runs.values())
    config = ToyConfig(scene=SceneConfig(max_objects=1), seed=11)
    results = {mode: toy_success(load_policy(str(tmp_path / mode / "best.pt")), config, worlds=512) for mode in runs}
    seconds = {mode: torch.load(tmp_path / mode / "checkpoint.pt", weights_only=False)["counters"]["train_seconds"]
               for mode in runs}
    print("toy learning", results, "training seconds", seconds)
    assert results["object"] >= 0.85, results
    assert results["object"] > results["none"] + 0.2, results


def test_evaluation_counts_each_world_once_by_objects_and_handovers(tmp_path):
    """PeriodicEvaluation.evaluate: one deterministic episode per world, tabled by (objects, handovers); with the
    scripted solver as the policy every world succeeds; training statistics are left as they were."""
    from train.config import load_config, parse_args
    from train.runner import build_runner

    yaml = tmp_path / "toy.yaml"
    yaml.write_text("network: {width: 16, heads: 2, layers: 1, feedforward: 16, head_hidden: 16}\n"
                    "sac: {batch_size: 32}\nreplay: {capacity: 4096}\ntrain: {warmup_steps: 2, update_ramp: 0, log_every: 1, eval_every: 2}\n"
                    "toy: {scene: {max_objects: 2}}\n")
    args = parse_args(["--env", "toy", "--device", "cpu", "--num-envs", "32", "--max-iterations", "4",
                       "--log-dir", str(tmp_path), "--config", str(yaml)])
    runner = build_runner(load_config(args))
    scalars = runner.run()
    assert "eval/success" in scalars and ("eval/n1_h0" in scalars or "eval/n1_h1" in scalars)
    # best.pt holds the better of the two evaluations (iterations 2 and 4), as logged.
    logged = [json.loads(line) for line in open(tmp_path / "metrics.jsonl")]
    evals = [(d["eval/success"], d["env_steps"]) for d in logged if "eval/success" in d]
    best = torch.load(tmp_path / "best.pt", weights_only=False)
    assert len(evals) == 2 and best["best"]["success"] == pytest.approx(max(e for e, _ in evals))
    assert best["counters"]["env_steps"] == max(evals, key=lambda e: e[0])[1]
    env = runner.env
    stats = env.episode_stats.clone()
    steps = env.episode_step.clone()
    runner.agent.act = lambda tokens, mask, deterministic=False: scripted_actions(runner.outside.get()._obs, env.config)
    table = runner.evaluation.evaluate()
    assert table[..., 1].sum() == 32 and table[..., 0].sum() == 32
    assert table[1, :2, 1].sum() == 32 and table[1, 1, 1] > table[1, 0, 1] > 0  # opposite goals at 0.8
    assert torch.equal(env.episode_stats, stats)
    # It ran in the side env (TrainConfig.side_env): the training worlds are mid-episode as they were.
    assert torch.equal(env.episode_step, steps) and steps.any()


def test_best_checkpoint_keeps_the_best_evaluation_of_each_curriculum_stage(tmp_path):
    """PeriodicEvaluation.keep_best: a better evaluation replaces best.pt, a worse one does not, and once
    the curricula moved on any evaluation replaces it (the task got harder); best.pt loads as a policy."""
    from tests.toy_runs import tiny_toy_runner
    from train.policy import load_policy
    from train.config import BEST_NAME

    runner = tiny_toy_runner(tmp_path / "run", iterations=1)
    os.makedirs(runner.config.train.log_dir)
    first = next(runner.agent.policy.parameters())

    def evaluation(successes: int, marker: float) -> bool:
        with torch.no_grad():
            first.fill_(marker)  # tells the saved networks apart
        table = torch.zeros(3, 3, 2)
        table[1, 1] = torch.tensor([successes, 10.0])
        kept = runner.evaluation.keep_best(table, runner.iteration)
        if kept:  # as Runner.run does
            runner.save(os.path.join(runner.config.train.log_dir, BEST_NAME))
        return kept

    def saved() -> tuple[float, float]:
        state = torch.load(tmp_path / "run" / "best.pt", weights_only=False)
        return state["best"]["success"], float(next(iter(state["agent"]["policy"].values())).flatten()[0])

    assert evaluation(5, 1.0) and saved() == (0.5, 1.0)
    assert not evaluation(3, 2.0) and saved() == (0.5, 1.0)
    assert not evaluation(5, 2.5) and saved() == (0.5, 1.0)  # a tie keeps the earlier policy
    assert evaluation(7, 3.0) and saved() == (pytest.approx(0.7), 3.0)
    runner.env.curriculum[1] = 0.9  # the opposite-goal curriculum advanced
    assert evaluation(2, 4.0) and saved() == (pytest.approx(0.2), 4.0)
    env = ToyEnv(4, config=runner.env.config)
    assert load_policy(str(tmp_path / "run" / "best.pt"))(env.reset()).shape == (4, spaces.ACTION_DIM)
