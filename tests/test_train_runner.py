"""The runner by hand: the replay-ratio arithmetic, what is stored at episode ends, the evaluation
(early exit, curricula untouched) and a resume that restores every piece of learner state."""

from __future__ import annotations

import dataclasses
import re

import pytest
import torch

from bimanual_newton.toy import ToyEnv, scripted_actions
from train.config import TrainConfig, load_config, parse_args
from train.replay import ReplayConfig
from train.runner import build_runner
from train.schedule import update_budget, updates_for_ratio

TINY_YAML = """
network: {width: 16, heads: 2, layers: 1, feedforward: 32, head_hidden: 16}
sac: {batch_size: 32}
replay: {capacity: 2048}
train: {warmup_steps: 2, update_ramp: 0}
toy: {scene: {max_objects: 2}}
"""


def tiny_runner(tmp_path, *flags: str, name: str = "run"):
    config = tmp_path / "tiny.yaml"
    config.write_text(TINY_YAML)
    args = parse_args(["--env", "toy", "--device", "cpu", "--num-envs", "8", "--log-dir", str(tmp_path / name),
                       "--config", str(config), *flags])
    return build_runner(load_config(args))


# --- replay ratio ---------------------------------------------------------------------
def test_replay_ratio_arithmetic():
    # R = batch x updates / transitions  ->  updates = round(R x transitions / batch), at least 1.
    assert updates_for_ratio(32.0, 1024, 4096) == 8  # 32 x 1024 / 4096 = 8
    assert updates_for_ratio(32.0, 4096, 4096) == 32
    assert updates_for_ratio(22.0, 1024, 4096) == 6  # 5.5 rounds to 6 (banker's rounding: round(5.5) = 6)
    assert updates_for_ratio(1.0, 1024, 4096) == 1  # 0.25 rounds to 0: at least one update
    assert updates_for_ratio(3.0, 1000, 1024) == 3  # 2.93 -> 3
    # The ratio reported is the one the whole number of updates gives: 4096 x 6 / 1024 = 24.
    assert update_budget(TrainConfig(replay_ratio=22.0), 1024, 4096) == (6, 24.0)
    # Two steps per iteration double the transitions: 32 x 2048 / 4096 = 16 updates.
    assert update_budget(TrainConfig(replay_ratio=32.0, steps_per_iteration=2), 1024, 4096) == (16, 32.0)
    # A fixed count wins over the (default) ratio: 4096 x 3 / 1024 = 12.
    assert update_budget(TrainConfig(updates_per_iteration=3), 1024, 4096) == (3, 12.0)


def test_replay_ratio_flag_sets_the_runners_updates(tmp_path):
    # 8 worlds, batch 32: R = 12 -> 12 x 8 / 32 = 3 updates per iteration.
    runner = tiny_runner(tmp_path, "--replay-ratio", "12", "--max-iterations", "3")
    assert (runner.schedule.updates_per_iteration, runner.schedule.replay_ratio) == (3, 12.0)
    runner.run()
    # warmup_steps 2: iterations 2 and 3 update (replay.added >= 2 after the 2nd collection step).
    assert runner.agent.updates == 2 * 3


def test_conflicting_replay_ratio_and_updates_name_both_values(tmp_path):
    with pytest.raises(ValueError, match=r"replay_ratio 12.0 means 3 updates .* updates_per_iteration is 5"):
        tiny_runner(tmp_path, "--replay-ratio", "12", "--updates-per-iteration", "5")
    runner = tiny_runner(tmp_path, "--replay-ratio", "12", "--updates-per-iteration", "3")  # they agree
    assert runner.schedule.updates_per_iteration == 3
    with pytest.raises(ValueError, match="TrainConfig.replay_ratio must be in"):
        TrainConfig(replay_ratio=0.0)


def test_a_run_given_updates_per_iteration_resumes_and_its_policy_loads(tmp_path):
    """Its checkpoint records both fields (5 updates, ratio 32 by default, which would be 8): only the
    layers above the checkpoint must agree, so a resume keeps the 5 and the policy loads; a ratio given
    on the resume sets the budget instead of the saved count."""
    from train.config import load_launch
    from train.policy import load_policy

    tiny_runner(tmp_path, "--updates-per-iteration", "5", "--max-iterations", "1").run()
    path = str(tmp_path / "run" / "checkpoint.pt")
    launch = load_launch(parse_args(["--resume", path, "--log-dir", str(tmp_path / "run")]))
    assert (launch.config.train.updates_per_iteration, launch.config.train.replay_ratio) == (5, 32.0)
    assert callable(load_policy(path))
    ratio = load_launch(parse_args(["--resume", path, "--replay-ratio", "12", "--log-dir", str(tmp_path / "run")]))
    assert (ratio.config.train.updates_per_iteration, ratio.config.train.replay_ratio) == (0, 12.0), "the ratio given wins"
    with pytest.raises(ValueError, match=r"replay_ratio 12.0 means 3 updates .* updates_per_iteration is 5"):
        load_launch(parse_args(["--resume", path, "--replay-ratio", "12", "--updates-per-iteration", "5"]))


# --- evaluation -----------------------------------------------------------------------
class CurriculumToyEnv(ToyEnv):
    """The toy env whose step moves its curriculum as the sim's graph does (here: the gap grows
    1 mm per finished episode), so a test can see whether an evaluation leaves it alone."""

    def step(self, actions):
        out = super().step(actions)
        done = (self.terminated | self.truncated).float().sum()
        self.curriculum[0] += 0.001 * done
        return out


def scripted_eval_runner(tmp_path, env_class=ToyEnv, side_env=False):
    """A runner on 16 one-block toy worlds (2 slots) whose agent acts by the scripted solver on even worlds and
    stands still on odd ones (idle: truncated after 10 steps), so episodes end at many steps, some
    successes, some not. It evaluates in the training env unless ``side_env``."""
    built = tiny_runner(tmp_path)
    config = dataclasses.replace(built.env.config, num_objects=1)
    env = env_class(16, "cpu", config)
    train = dataclasses.replace(built.config.train, num_envs=env.num_envs, side_env=side_env)
    runner = build_runner(dataclasses.replace(built.config, train=train, replay=ReplayConfig(capacity=1024), env=config),
                          env=env)

    def act(tokens, mask, deterministic=False):
        actions = scripted_actions(runner.outside.get()._obs, config)
        actions[1::2] = 0.0
        return actions

    runner.agent.act = act
    env.steps_taken = 0
    step = env.step

    def counted(actions):
        env.steps_taken += 1
        return step(actions)

    env.step = counted
    return runner, env


def test_early_exit_evaluation_counts_what_the_full_one_counts(tmp_path):
    runner, env = scripted_eval_runner(tmp_path)
    tables, steps = [], []
    for check_every in (0, 4):  # 0: all max_episode_length (25) steps
        env.generator.manual_seed(11)  # the same episodes in both
        env.steps_taken = 0
        tables.append(runner.evaluation.evaluate(check_every=check_every))
        steps.append(env.steps_taken)
        assert runner.evaluation.steps == env.steps_taken
    full, early = tables
    assert steps[0] == env.max_episode_length == 25
    assert steps[1] < steps[0] and steps[1] % 4 == 0
    assert full[..., 1].sum() == 16, "each world's first episode counted once"
    assert 0 < full[..., 0].sum() < 16, "some successes, some failures"
    assert torch.equal(early, full)


def test_evaluation_leaves_curriculum_and_statistics_unchanged(tmp_path):
    runner, env = scripted_eval_runner(tmp_path, CurriculumToyEnv)
    obs = env.reset()
    for _ in range(30):  # training episodes: statistics and curriculum are not at their start values
        obs = runner.collect(obs)
    before = [t.clone() for t in (env.curriculum, env.curriculum_stats, env.episode_stats)]
    assert before[1][..., 1].sum() > 0 and before[0][0] > env.config.table_gap
    runner.evaluation.evaluate(check_every=4)
    assert env.steps_taken > 30, "the evaluation ran episodes"
    for name, saved, now in zip(("curriculum", "curriculum_stats", "episode_stats"), before,
                                (env.curriculum, env.curriculum_stats, env.episode_stats)):
        assert torch.equal(saved, now), f"evaluation changed env.{name}"
    assert env.curriculum_values["table_gap"] == pytest.approx(float(before[0][0]))


@pytest.mark.parametrize("side_env", [True, False])
def test_evaluation_in_a_side_env_leaves_the_training_worlds_running(tmp_path, side_env):
    """TrainConfig.side_env (default): the evaluation steps a second env of the same class and config,
    at the training curricula; the training worlds keep their episodes (step counters, observation) and
    the replay its open episodes. False: the training env runs it, so its worlds restart. Both count
    the same table from the same random state."""
    runner, env = scripted_eval_runner(tmp_path, CurriculumToyEnv, side_env=side_env)
    obs = env.reset()
    for _ in range(7):  # mid-episode: no world of the scripted solver or the idle ones has ended yet
        obs = runner.collect(obs)
    env.curriculum[0] = 0.123  # a training curriculum the side env must take over
    steps, tokens, open_rows = env.episode_step.clone(), obs.tokens.clone(), runner.replay._t.clone()
    eval_env = runner.outside.get()
    assert (eval_env is env) != side_env and type(eval_env) is CurriculumToyEnv
    assert float(eval_env.curriculum[0]) == pytest.approx(0.123)
    eval_env.generator.manual_seed(11)
    env.steps_taken = 0
    table = runner.evaluation.evaluate(check_every=4)
    assert table[..., 1].sum() == 16 and 0 < table[..., 0].sum() < 16
    if side_env:
        assert env.steps_taken == 0, "the training env was stepped"
        assert torch.equal(env.episode_step, steps) and torch.equal(env._obs.tokens, tokens)
        assert torch.equal(runner.replay._t, open_rows), "the replay's open episodes were cut"
        assert runner.restart_if_stepped(obs) is obs
    else:
        assert env.steps_taken > 0 and not torch.equal(env.episode_step, steps)
        env.episode_step.fill_(5)
        runner.restart_if_stepped(obs)
        assert not env.episode_step.any(), "after an evaluation in the training env its worlds restart"
    # The same episodes in the training env itself: the same table.
    (tmp_path / "reference").mkdir()
    reference, _ = scripted_eval_runner(tmp_path / "reference", CurriculumToyEnv)
    reference.env.curriculum[0] = 0.123
    reference.env.generator.manual_seed(11)
    assert torch.equal(reference.evaluation.evaluate(check_every=4), table)


# --- what is stored at episode ends ---------------------------------------------------
@pytest.mark.parametrize("overlap", [False, True], ids=["collect", "collect_while_learning"])
def test_runner_stores_the_final_observation_at_episode_ends_never_the_reset_state(tmp_path, overlap):
    runner = tiny_runner(tmp_path)  # 8 toy worlds, random actions before the first update
    env, replay = runner.env, runner.replay
    obs = env.reset()
    ends = 0
    for step in range(40):  # 1-block episodes of at most 25 steps: every world ends at least once
        before = obs.tokens.clone()
        row = replay.head
        if overlap and step >= 2:  # the updates need a warm replay
            obs, _ = runner.collect_while_learning(obs)
        else:
            obs = runner.collect(obs)
        done = env.terminated | env.truncated
        final, reset = env.info["final_observation"].tokens, obs.tokens
        assert torch.equal(replay.tokens[row], before)
        assert torch.equal(replay.next_tokens[row][done], final[done]), "s' of a finished world is its final obs"
        assert torch.equal(replay.next_tokens[row][~done], reset[~done])
        assert not torch.equal(final[done], reset[done]) or not done.any(), "the test must tell them apart"
        assert torch.equal(replay.terminated[row], env.terminated) and torch.equal(replay.truncated[row], env.truncated)
        ends += int(done.sum())
    assert ends >= 8
    assert runner.agent.updates == (38 * runner.schedule.updates_per_iteration if overlap else 0)


def test_overlapped_collection_learns_from_the_replay_before_the_step(tmp_path):
    """With --overlap-collection the updates of an iteration draw from the replay as it was before
    that iteration's step (on CUDA the step runs beside them); the first learning iteration, which
    captures or compiles the update, runs one after the other. Replay rows seen by each update:"""
    seen = {}
    for name, flags in (("sequential", ()), ("overlap", ("--overlap-collection",))):
        runner = tiny_runner(tmp_path, "--max-iterations", "6", "--updates-per-iteration", "2", *flags, name=name)
        update = runner.update
        seen[name] = []
        runner.update = lambda: seen[name].append(runner.replay.added) or update()
        runner.run()
        assert runner.replay.added == 6 and runner.agent.updates == 10
    # warmup_steps 2: iterations 1-5 learn; sequential after storing their step, overlapped before it.
    assert seen["sequential"] == [2, 2, 3, 3, 4, 4, 5, 5, 6, 6]
    assert seen["overlap"] == [2, 2, 2, 2, 3, 3, 4, 4, 5, 5]
    with pytest.raises(ValueError, match="overlap_collection needs steps_per_iteration 1.*got 2"):
        TrainConfig(overlap_collection=True, steps_per_iteration=2)


# --- resume ---------------------------------------------------------------------------
def test_resume_restores_every_piece_of_learner_state(tmp_path):
    """A run checkpointed after 3 iterations, then two more updates; a runner built with another seed
    loads the checkpoint (and, since the replay is not saved, gets a copy of the first one's): its
    next two updates must give the same losses and leave bit-equal networks, alpha and optimisers.
    Target critic, alpha, optimiser moments, the sampling generator, the torch RNG (policy noise)
    and the update counter each change them when not restored."""
    import copy

    first = tiny_runner(tmp_path, "--max-iterations", "3", "--demos", "0", name="first")
    first.run()  # saves checkpoint.pt at the end
    replay = copy.deepcopy(first.replay)
    path = tmp_path / "first" / "checkpoint.pt"
    uninterrupted = [{k: float(v) for k, v in first.update().items()} for _ in range(2)]

    resumed = tiny_runner(tmp_path, "--seed", "5", "--demos", "0", name="second")
    assert not torch.equal(next(resumed.agent.policy.parameters()), next(first.agent.policy.parameters()))
    resumed.load(str(path))
    resumed.replay = replay
    resumed.slots = first.slots  # set from the replay at each env step; no step here
    assert (resumed.iteration, resumed.env_steps) == (3, 3 * 8)
    after_resume = [{k: float(v) for k, v in resumed.update().items()} for _ in range(2)]
    assert after_resume == uninterrupted
    a, b = first.agent, resumed.agent
    assert a.updates == b.updates
    assert torch.equal(a.log_alpha, b.log_alpha)
    for name in ("policy", "critic", "target_critic"):
        for (key, x), y in zip(getattr(a, name).state_dict().items(), getattr(b, name).state_dict().values()):
            assert torch.equal(x, y), f"{name}.{key}"
    for name in ("actor_optimizer", "critic_optimizer", "alpha_optimizer"):
        sa, sb = getattr(a, name).state_dict()["state"], getattr(b, name).state_dict()["state"]
        for i in sa:
            assert torch.equal(sa[i]["exp_avg_sq"], sb[i]["exp_avg_sq"]), f"{name} moments"


def test_the_update_count_rounds_to_nearest_not_up():
    # 10 x 1000 / 4096 = 2.44: 2 updates (ceil would give 3); 0.6 x 4096 / 4096 rounds to 1.
    assert updates_for_ratio(10.0, 1000, 4096) == 2
    assert updates_for_ratio(0.6, 4096, 4096) == 1
    assert updates_for_ratio(2.6, 4096, 4096) == 3


def test_the_progress_line_says_what_has_not_happened_yet(tmp_path, capsys):
    """Before any episode ended and any update ran, the line says so ("success -", "no update yet")
    instead of printing nan; once both happened it prints the numbers."""
    runner = tiny_runner(tmp_path, "--max-iterations", "1", "--log-every", "1")
    runner.config = dataclasses.replace(runner.config, train=dataclasses.replace(runner.config.train,
                                                                                 warmup_steps=10 ** 6))  # no update
    runner.run()
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert "success - (0 ep)" in line and "| no update yet" in line and "nan" not in line, line
    runner = tiny_runner(tmp_path, "--max-iterations", "30", "--log-every", "30", name="later")
    runner.run()
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert re.search(r"success \d\.\d{3} \(\d+ ep\)", line) and re.search(r"\| q -?\d+\.\d\d alpha \d\.\d{4}", line), line


def test_the_side_env_draws_its_own_episodes(tmp_path):
    """The side env's seed is the training env's plus ``SIDE_ENV_SEED_OFFSET``: its first reset is not the
    training worlds' first episodes (with the same seed every block and goal would repeat)."""
    from train.curricula import SIDE_ENV_SEED_OFFSET

    runner, env = scripted_eval_runner(tmp_path, side_env=True)
    side = runner.outside.get()
    assert side.config.seed == env.config.seed + SIDE_ENV_SEED_OFFSET
    first = env.reset().tokens.clone()
    assert not torch.equal(side.reset().tokens, first)
    twin = type(env)(env.num_envs, "cpu", env.config)  # the same seed: the same first episodes
    assert torch.equal(twin.reset().tokens, first)


def test_a_side_env_that_cannot_be_built_falls_back_to_the_training_env(tmp_path, capsys):
    """Building the second env fails (here: a RuntimeError as from running out of device memory):
    one warning line, the evaluation runs in the training env, whose worlds then restart."""
    runner, env = scripted_eval_runner(tmp_path, side_env=True)

    class Unbuildable(ToyEnv):
        def __init__(self, *args, **kwargs):
            raise RuntimeError("CUDA out of memory. Tried to allocate 2.00 GiB\nmore detail")

    runner.outside.training_env.__class__ = Unbuildable  # type(env) is what the side env is built from
    obs = env.reset()
    env.steps_taken = 0
    table = runner.evaluation.evaluate(check_every=4)
    assert "warning: no side env for evaluation and demos (CUDA out of memory. Tried to allocate 2.00 GiB)" in capsys.readouterr().out
    assert table[..., 1].sum() == 16 and env.steps_taken > 0
    env.episode_step.fill_(5)
    runner.restart_if_stepped(obs)
    assert not env.episode_step.any()
