"""Expert demonstrations: what the demo replay holds is what the expert did in the real
sim, collection moves no curriculum, a batch takes exactly its share of demo rows, each part is
relabelled from its own replay by the same rule, and a resumed run refills the demos."""

from __future__ import annotations

import pytest
import torch

from bimanual_newton import CurriculumConfig, EnvConfig, TaskConfig, make_env
from tests.toy_runs import tiny_toy_runner
from train.demos import collect_demos, demo_replay, expert_for
from train.networks import NetworkConfig
from train.relabel import RelabelConfig
from train.replay import ReplayBuffer, ReplayConfig
from train.sac import SAC, SACConfig

POS, GOAL = slice(14, 17), slice(21, 24)  # object position and goal inside a token


@pytest.fixture(scope="module")
def sim_env():
    """Two CPU worlds, one block, 3-step episodes (an end every 3 steps); the curricula may move."""
    cfg = EnvConfig(task=TaskConfig(steps_per_object=3), seed=3)
    return make_env(2, device="cpu", config=cfg)


class Recording:
    """The expert, recording what it saw and did, and the env's answers."""

    def __init__(self, env):
        self.env, self.expert = env, expert_for(env)
        self.actions, self.curricula = [], []
        self._step = env.step
        self.results = []

        def step(action):
            result = self._step(action)
            self.results.append([x.clone() if torch.is_tensor(x) else x for x in result[1:4]]
                                + [result[4]["final_observation"].tokens.clone()])
            return result

        env.step = step

    def __call__(self, obs):
        self.curricula.append(self.env.curriculum.clone())
        action = self.expert(obs)
        self.actions.append(action.clone())
        return action

    def reset(self, mask=None):
        self.expert.reset(mask)


def test_demos_are_what_the_expert_did_and_move_no_curriculum(sim_env):
    env = sim_env
    # Statistics at which every curriculum rule fires on the next count: collection must hold them.
    env.curriculum_stats[..., 0] = env.curriculum_stats[..., 1] = 1000.0
    before = [t.clone() for t in (env.curriculum, env.curriculum_stats, env.episode_stats)]
    replay = demo_replay(16, env, "cpu")
    recording = Recording(env)
    try:
        steps = collect_demos(env, replay, recording, 8)
    finally:
        del env.step
    assert steps == 8 and replay.added == 8 and len(replay) == 16 and replay.rows >= 8
    for t, b in zip((env.curriculum, env.curriculum_stats, env.episode_stats), before):
        assert torch.equal(t, b), "collection changed the curricula or their statistics"
    assert all(torch.equal(c, before[0]) for c in recording.curricula), "a curriculum moved during collection"
    ends = 0
    for r, (action, (reward, terminated, truncated, final)) in enumerate(zip(recording.actions, recording.results)):
        assert torch.equal(replay.action[r], action)
        assert torch.equal(replay.reward[r], reward)
        assert torch.equal(replay.terminated[r], terminated) and torch.equal(replay.truncated[r], truncated)
        done = terminated | truncated
        assert torch.equal(replay.next_tokens[r][done], final[done]), "s' at an end is the final observation"
        ends += int(done.sum())
        if r + 1 < steps:  # s of the next step is the observation the expert acted on
            assert torch.equal(replay.tokens[r + 1][~done], replay.next_tokens[r][~done])
    assert ends >= 4  # 3-step episodes: every world ended at least twice
    assert bool((replay.step[:steps] < 3).all()), "episode bookkeeping: each step's t within its episode"


def replay_at(x: float, rows: int = 6, worlds: int = 4, objects: int = 2) -> ReplayBuffer:
    """A replay of ``rows`` steps whose blocks sit near ``x`` (moving 1 cm a step), goals far away."""
    replay = ReplayBuffer(ReplayConfig(capacity=rows * worlds), worlds, objects, "cpu")
    no = torch.zeros(worlds, dtype=torch.bool)
    for t in range(rows):
        def tokens(t):
            out = torch.zeros(worlds, objects, 24)
            out[..., POS] = torch.tensor([x + 0.01 * t, 0.0, 0.42])
            out[..., GOAL] = torch.tensor([-x, 0.0, 0.42])
            return out

        replay.add(tokens(t), torch.ones(worlds, objects), torch.zeros(worlds, 8), torch.full((worlds,), -1.0),
                   tokens(t + 1), no, no, torch.zeros(worlds, dtype=torch.int32), torch.full((worlds,), 0.3))
    return replay


@pytest.mark.parametrize("fraction", [0.0, 0.25, 0.5, 1.0])
def test_a_batch_takes_exactly_its_share_of_demo_rows(fraction):
    online, demos = replay_at(0.3), replay_at(-0.3)
    agent = SAC(SACConfig(batch_size=64, demo_fraction=fraction), NetworkConfig(width=16, heads=2, layers=1),
                "cpu", relabel=RelabelConfig(mode="none"))
    batch = agent.make_batch(online, torch.Generator().manual_seed(0), demos)
    from_demos = batch.tokens[:, 0, 14] < 0.0  # the demo replay's blocks are at negative x
    assert int(from_demos.sum()) == round(64 * fraction) == agent.demo_rows()
    assert bool(from_demos[64 - agent.demo_rows():].all()) and not bool(from_demos[: 64 - agent.demo_rows()].any())
    assert batch.reward.shape == (64,)
    with pytest.raises(ValueError, match="SACConfig.demo_fraction must be in"):
        SACConfig(demo_fraction=1.5)


def test_each_part_is_relabelled_from_its_own_replay_by_the_same_rule():
    """Hindsight goals are achieved positions of later steps of the same episode: a demo row's must
    be one of the demo replay's (negative x), an online row's one of the online replay's; and both
    parts are relabelled at the configured fraction (binomial: 1000 rows each at 0.8, within 5 sd)."""
    online, demos = replay_at(0.3), replay_at(-0.3)
    agent = SAC(SACConfig(batch_size=2000, demo_fraction=0.5), NetworkConfig(width=16, heads=2, layers=1), "cpu",
                relabel=RelabelConfig(mode="future", fraction=0.8))
    batch = agent.make_batch(online, torch.Generator().manual_seed(1), demos)
    goal_x = batch.tokens[:, 0, 21]
    relabelled = batch.relabelled
    part = torch.arange(2000) >= 1000
    for rows, sign in ((~part, 1.0), (part, -1.0)):
        share = float(relabelled[rows].float().mean())
        assert abs(share - 0.8) < 5 * (0.8 * 0.2 / 1000) ** 0.5
        assert bool((sign * goal_x[rows & relabelled] > 0.2).all()), "a hindsight goal from the other replay"
        assert bool((sign * goal_x[rows & ~relabelled] < 0.0).all()), "a kept goal changed"


def test_a_resumed_run_refills_its_demos(tmp_path):
    """Demos 40 on 8 toy worlds: each collection runs the toy's 25-step time limit (more than the 5
    steps 40 transitions need), before training and again after the resume (the ring starts empty)."""
    first = tiny_toy_runner(tmp_path / "run", 3, flags=("--demos", "40"))
    first.run()
    assert len(first.demos) == 8 * 25
    stats_before = first.env.episode_stats.clone()
    resumed = tiny_toy_runner(tmp_path / "run", 5, flags=("--demos", "40"))
    resumed.load(str(tmp_path / "run" / "checkpoint.pt"))
    assert len(resumed.demos) == 0
    resumed.run()
    assert resumed.iteration == 5 and len(resumed.demos) == 8 * 25 and resumed.demos.added == 25
    assert stats_before.shape == resumed.env.episode_stats.shape


@pytest.mark.slow
@pytest.mark.parametrize("follow", [True, False])
def test_after_a_count_change_the_next_demo_batch_holds_rows_of_the_new_count(tmp_path, follow):
    """Two CPU worlds of up to 2 blocks (3 steps per block). The run starts at 1 block (the first
    collection runs one time limit: 3 steps); after its first iteration the count becomes 2 as a
    decision of the rule writes it. With ``demo_follow`` the demo replay is topped up at 2 blocks
    (6 steps: the 2-block time limit) and the next demo batch holds 2-block rows; without, none."""
    from scenes.config import SceneConfig
    from scenes.layout import PACING
    from train.replay import ReplayConfig
    from train.config import RunConfig, TrainConfig
    from train.runner import build_runner

    cfg = EnvConfig(task=TaskConfig(steps_per_object=3), scene=SceneConfig(max_objects=2),
                    curriculum=CurriculumConfig(objects_final=2.0, mode="fixed"), seed=5)
    train = TrainConfig(num_envs=2, device="cpu", max_iterations=3, warmup_steps=1, update_ramp=0.0,
                        updates_per_iteration=1, log_every=50, side_env=False, demo_follow=follow,
                        log_dir=str(tmp_path / "run"))
    runner = build_runner(RunConfig(train=train, sac=SACConfig(batch_size=64, demo_fraction=0.5),
                                    network=NetworkConfig(width=16, heads=2, layers=1, feedforward=16, head_hidden=16),
                                    replay=ReplayConfig(capacity=256), env=cfg))
    env, agent, replay = runner.env, runner.agent, runner.replay
    steps = []
    collect = runner.collect_demos

    def counted(obs):
        before = runner.demos.added
        obs = collect(obs)
        steps.append(runner.demos.added - before)
        return obs

    runner.collect_demos = counted
    learn = runner.learn

    def learn_then_change():
        losses = learn()
        if runner.iteration == 0:  # what a decision of the count rule writes
            env.curriculum[2] = 2.0
            env.curriculum_pacing[PACING["changes"]] += 1.0
        return losses

    runner.learn = learn_then_change
    runner.run()
    assert steps == ([3, 6] if follow else [3]), steps
    blocks = agent.make_batch(replay, torch.Generator().manual_seed(0), runner.demos).mask[-agent.demo_rows():].sum(-1)
    assert bool((blocks == 2).any()) == follow and bool((blocks == 1).any()), blocks.unique()


def test_demo_rows_have_their_own_relabel_fraction():
    """``demo_relabel_fraction`` 0: no demo row relabelled, the online rows still at 0.8 (1000 rows each)."""
    online, demos = replay_at(0.3), replay_at(-0.3)
    for fraction, expected in ((0.0, 0.0), (None, 0.8), (1.0, 1.0)):
        agent = SAC(SACConfig(batch_size=2000, demo_fraction=0.5, demo_relabel_fraction=fraction),
                    NetworkConfig(width=16, heads=2, layers=1), "cpu", relabel=RelabelConfig(mode="future", fraction=0.8))
        relabelled = agent.make_batch(online, torch.Generator().manual_seed(2), demos).relabelled
        assert abs(float(relabelled[1000:].float().mean()) - expected) < 0.07, fraction
        assert abs(float(relabelled[:1000].float().mean()) - 0.8) < 0.07
    with pytest.raises(ValueError, match="demo_relabel_fraction must be in"):
        SACConfig(demo_relabel_fraction=1.5)


def test_the_learners_slots_cover_demo_rows_with_more_blocks_than_any_online_row(tmp_path):
    """Online rows of 1 block, demo rows of 2 (of 2 slots): the learner runs 2 slots, and an update
    on that batch runs (on the CPU a row with an active slot past ``slots`` is refused)."""
    runner = tiny_toy_runner(tmp_path / "run", 1)
    online, demos = replay_at(0.3, worlds=8, objects=2), replay_at(-0.3, worlds=8, objects=2)
    online.mask[..., 1] = 0.0  # 1 block online
    online.slot_extent.fill_(1)
    runner.replay, runner.demos = online, demos
    obs_mask = torch.zeros(8, 2)
    obs_mask[:, 0] = 1.0
    assert runner.slots.cover(obs_mask, runner.replay, runner.demos) == 2
    losses = runner.update()
    assert all(torch.isfinite(v).all() for v in losses.values())
    runner.demos = None
    assert runner.slots.cover(obs_mask, runner.replay, runner.demos) == 1
