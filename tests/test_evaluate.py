"""``python -m train.evaluate`` by hand on the CPU: strata, success and handover counts against
independent counts from the observations, mean ± std over checkpoints, the expert's 1-block tables,
the plots, the animations and the command line's errors."""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest
import torch

from bimanual_newton import EnvConfig, make_env
from bimanual_newton.usd import select_bodies, shape_colour
from train import evaluate
from train.evaluation import first_episodes, stratum_table
from train.evaluation.strata import Counts, set_task
from train.evaluation.tables import summarize, write_tables, load_paper
from train.evaluation.video import render_episode

N = 2


@pytest.fixture(scope="module")
def cli(tmp_path_factory):
    """The expert through the command line: 2 CPU worlds, 1 block, local and handover strata, every round kept."""
    out = tmp_path_factory.mktemp("eval")
    rounds = []
    report = evaluate.main(["--expert", "--device", "cpu", "--num-envs", str(N), "--episodes", "1", "--objects", "1",
                            "--gap", "0.30", "--out", str(out), "--usd", str(out / "usd"), "--video", str(out / "video"),
                            "--record-worlds", str(N)], on_round=lambda *a: rounds.append(a))
    return report, rounds, out


@pytest.fixture(scope="module")
def mixed():
    """One round of 2 one-block worlds: the expert acts in world 0, world 1 stands still (idles out)."""
    config = evaluate.evaluation_config(EnvConfig(), [1], 0.30, seed=3)
    env = make_env(N, "cpu", config)
    set_task(env, 1, 0.5, 0.30)
    expert = evaluate.expert_policy(env)

    def policy(obs):
        actions = expert(obs)
        actions[1] = 0.0
        return actions

    policy.reset = expert.reset
    bodies = select_bodies(env.sim.model, [0])
    return env, first_episodes(env, policy, check_every=4, record_bodies=bodies)


def handovers_from_positions(positions, goals, mask):
    """Blocks whose goal lies on the other table (the tables are split by the sign of x)."""
    return (((positions[..., 0] > 0) != (goals[..., 0] > 0)) & (mask > 0.5)).sum(-1)


@pytest.mark.slow
def test_every_episode_lands_in_exactly_one_stratum_and_counts_add_up(cli, mixed):
    report, rounds, _ = cli
    counts = report.counts["expert"]["expert"]
    total = np.zeros_like(counts.episodes)
    for _, _, n, h, episodes in rounds + [(None, None, 1, None, mixed[1])]:
        assert bool(episodes.finished.all())
        table = stratum_table(episodes, 8)
        assert float(table[..., 1].sum()) == N, "each world's first episode in one stratum"
        for w in range(N):
            o, k = int(episodes.objects[w]), int(episodes.handovers[w])
            assert 1 <= o <= 8 and 0 <= k <= o
            assert float(table[o, k, 1]) >= 1
        if h is not None:
            total += table[..., 1].numpy()
    assert np.array_equal(total, counts.episodes), "the counts are the rounds' strata summed"
    assert counts.episodes.sum() == N * counts.rounds == N * len(rounds)
    assert counts.episodes[1, 0] >= 1 and counts.episodes[1, 1] >= 1
    assert sum(e.sum() for e in counts.ends.values()) == counts.episodes.sum(), "every episode has one end reason"


@pytest.mark.slow
def test_success_equals_an_independent_count_from_final_observations(cli, mixed):
    env, episodes = mixed
    d_eps = env.config.task.success_distance
    seen = set()
    for e in [r[-1] for r in cli[1]] + [episodes]:
        far = (e.final_positions - e.final_goals).norm(dim=-1) > d_eps
        at_goal = ~(far & (e.mask > 0.5)).any(-1)
        assert torch.equal(at_goal, e.success)
        seen |= set(e.success.tolist())
    assert seen == {True, False}, "the test needs successes and failures"
    assert bool(episodes.success[0]) and not bool(episodes.success[1])


@pytest.mark.slow
def test_handover_count_equals_goals_on_the_other_table(cli, mixed):
    seen = set()
    for e in [r[-1] for r in cli[1]] + [mixed[1]]:
        independent = handovers_from_positions(e.start_positions, e.start_goals, e.mask)
        assert torch.equal(independent.long(), e.handovers)
        seen |= set(e.handovers.tolist())
    assert seen == {0, 1}


def fake_counts(successes, episodes, length_sum):
    c = Counts.zeros(8)
    for (n, h), s, e, total in zip([(1, 0), (1, 1), (2, 0)], successes, episodes, length_sum):
        c.successes[n, h], c.episodes[n, h], c.length_sum[n, h] = s, e, total
    return c


def test_mean_and_std_over_two_checkpoints_by_hand(tmp_path):
    a = fake_counts([3, 2, 1], [4, 2, 2], [30, 40, 7])  # rates 0.75, 1.0, 0.5; lengths 10, 20, 7
    b = fake_counts([1, 4, 2], [4, 4, 2], [20, 100, 10])  # rates 0.25, 1.0, 1.0; lengths 20, 25, 5
    s = summarize([a, b], [1, 2])
    assert s["strata"][(1, 0)]["success"] == pytest.approx((0.5, np.sqrt(2 * 0.25 ** 2)))  # std with n - 1 = 1
    assert s["strata"][(1, 1)]["success"] == pytest.approx((1.0, 0.0))
    # Blocks: the mean over handover strata per checkpoint (a: 0.875, not its pooled 5/6; b: 0.625), then
    # mean and std over the checkpoints.
    assert s["blocks"][1]["success"] == pytest.approx((0.75, np.sqrt(2 * 0.125 ** 2)))
    assert s["blocks"][1]["episodes"] == 14
    # 2 blocks: only h = 0 evaluated: a 0.5, b 1.0.
    assert s["blocks"][2]["success"] == pytest.approx((0.75, np.sqrt(2 * 0.25 ** 2)))
    assert np.isnan(s["strata"][(2, 1)]["success"][0]), "unevaluated stratum stays empty"
    assert s["strata"][(1, 0)]["length"] == pytest.approx((15.0, np.sqrt(2 * 5.0 ** 2)))
    assert s["strata"][(1, 1)]["length"] == pytest.approx((22.5, np.sqrt(2 * 2.5 ** 2)))
    assert s["strata"][(2, 0)]["length"] == pytest.approx((6.0, np.sqrt(2.0)))
    one = summarize([a], [1])
    assert one["strata"][(1, 0)]["success"][0] == 0.75 and np.isnan(one["strata"][(1, 0)]["success"][1])
    write_tables(tmp_path, {"ours": s}, [1, 2], load_paper())
    table2 = (tmp_path / "table2.md").read_text()
    assert "| 1 | 0.750 ± 0.177 (14) | 0.97 |" in table2 and "| 2 | 0.750 ± 0.354 (4) | 0.93 |" in table2
    assert "| 1 | 0 | 15.0 ± 7.1 (4) |" in (tmp_path / "table1.md").read_text()


@pytest.mark.slow
def test_expert_solves_one_block_local_and_handover(cli):
    report, _, out = cli
    strata = report.summaries["expert"]["strata"]
    for h in (0, 1):
        assert strata[(1, h)]["episodes"] >= 1
        assert strata[(1, h)]["success"][0] == 1.0
    assert report.summaries["expert"]["blocks"][1]["success"][0] == 1.0
    assert "| 1 | 1.000 (" in (out / "table2.md").read_text()
    assert (out / "results.json").stat().st_size > 0 and (out / "table1.csv").read_text().startswith("group,")


@pytest.mark.slow
def test_plots_are_nonempty_pngs(cli):
    from PIL import Image

    _, _, out = cli
    for name in ("table2.png", "table1.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000
        rgb = np.asarray(Image.open(out / name).convert("RGB")).astype(int)
        coloured = (rgb.max(-1) - rgb.min(-1)) > 60  # bars; axes, text and background are grey
        assert coloured.sum() > 500, f"{name} has no bars"


def block_pixels(image: np.ndarray) -> np.ndarray:
    colour = np.array(shape_colour("object")) * 255
    return np.abs(image.astype(float) - colour).max(-1) < 30


@pytest.mark.slow
def test_animation_has_one_frame_per_step_and_shows_the_blocks_moving(cli, mixed, tmp_path):
    from PIL import Image

    env, episodes = mixed
    length = int(episodes.length[0])
    assert episodes.frames.shape[0] == episodes.steps, "one recorded frame per step"
    frames = episodes.frames[:length, np.searchsorted(episodes.record_bodies, select_bodies(env.sim.model, [0]))]
    path = render_episode(env.sim.model, select_bodies(env.sim.model, [0]), frames, tmp_path / "w0.gif", 10.0)
    gif = Image.open(path)
    assert gif.n_frames == length == len(frames)
    gif.seek(0)
    first = block_pixels(np.asarray(gif.convert("RGB")))
    gif.seek(gif.n_frames - 1)
    last = block_pixels(np.asarray(gif.convert("RGB")))
    assert first.sum() > 20 and last.sum() > 20, "the block is drawn"
    assert (first ^ last).sum() > 20, "the block moved between the first and the last frame"
    # The command line's clips: one USD and one GIF per stratum and outcome seen.
    written = {p.name for p in cli[0].written}
    for h in (0, 1):
        assert f"expert_blocks1_handovers{h}_success.usda" in written
        assert f"expert_blocks1_handovers{h}_success.gif" in written


def test_ppo_checkpoints_dispatch_to_train_ppo(tmp_path, monkeypatch):
    path = tmp_path / "ppo.pt"
    torch.save({"algorithm": "ppo", "model": {}}, path)
    monkeypatch.setitem(sys.modules, "train.ppo", None)  # as if train/ppo.py did not exist
    with pytest.raises(RuntimeError, match=r"PPO checkpoint .*train\.ppo\.ppo_policy_from_state.*could not be imported"):
        evaluate.read_evaluated_checkpoint(str(path))
    fake = types.ModuleType("train.ppo")
    fake.ppo_policy_from_state = lambda state, device, p: ("ppo policy", state["model"], device, p)
    monkeypatch.setitem(sys.modules, "train.ppo", fake)
    state, env = evaluate.read_evaluated_checkpoint(str(path))
    assert env is None
    assert evaluate.checkpoint_policy(str(path), state, "cpu") == ("ppo policy", {}, "cpu", str(path))
    torch.save({"algorithm": "dqn"}, path)
    with pytest.raises(ValueError, match="unknown checkpoint algorithm 'dqn'"):
        evaluate.read_evaluated_checkpoint(str(path))


@pytest.mark.parametrize("flags, message", [
    (["--num-envs", "0"], "--num-envs: 0 is out of range, allowed >= 1"),
    (["--episodes", "-3"], "--episodes: -3 is out of range, allowed >= 1"),
    (["--objects", "1,9"], "--objects: 9 is out of range, allowed 1..8"),
    (["--objects", "two"], "--objects: 'two' is not a comma-separated list"),
    (["--gap", "1.5"], "--gap: 1.5 is out of range, allowed [0, 1] m"),
    (["--max-minutes", "-1"], "--max-minutes: -1.0 is out of range, allowed >= 0"),
    (["--record-worlds", "0"], "--record-worlds: 0 is out of range, allowed >= 1"),
])
def test_bad_values_name_the_field_value_and_range(flags, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        evaluate.parse_args(["--expert", *flags])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert message in err
    with pytest.raises(SystemExit):
        evaluate.parse_args([])
    assert "nothing to evaluate" in capsys.readouterr().err


@pytest.mark.parametrize("per_slot", [False, True])
def test_table_header_names_the_per_slot_time_limit(tmp_path, monkeypatch, per_slot):
    """``TaskConfig.time_limit_per_slot`` (the reference's time limit) is named in the tables' header,
    and only then. No sim: the env, the expert and the strata are stand-ins."""
    from bimanual_newton import TaskConfig

    def base(**fields):
        return EnvConfig(task=TaskConfig(time_limit_per_slot=per_slot), **fields)

    def fake_env(num_envs, device, config):
        return types.SimpleNamespace(torch_device="cpu", sim=types.SimpleNamespace(model=None), config=config)

    monkeypatch.setattr(evaluate, "EnvConfig", base)
    monkeypatch.setattr(evaluate, "make_env", fake_env)
    monkeypatch.setattr(evaluate, "expert_policy", lambda env: None)
    monkeypatch.setattr(evaluate, "evaluate_strata", lambda *a: fake_counts([3, 2, 1], [4, 2, 2], [30, 40, 7]))
    evaluate.main(["--expert", "--device", "cpu", "--objects", "1,2", "--out", str(tmp_path)])
    header = (tmp_path / "table2.md").read_text()
    note = "Time limit 100 steps x 8 slots, the reference's (TaskConfig.time_limit_per_slot)."
    assert (note in header) == per_slot, header[:600]
    assert (note in (tmp_path / "table1.md").read_text()) == per_slot
