"""Safety-constrained fine-tuning: the finger force cost and the safe TCP box.

The cost kernel is checked against NumPy arithmetic on forces written by hand, and on the real
simulator against the forces Newton's contact sensor measured: twin CPU envs, one with the
safety config and one without, get the same actions (hold a block in the air, then drive both
hands down onto the table), so the physics must agree and the rewards differ by the cost alone.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
import warp as wp

from bimanual_newton import ActionConfig, CurriculumConfig, EnvConfig, TaskConfig, make_env
from bimanual_newton.config import SafetyConfig
from kernels.safety import force_rule
from kernels.safety import penalise_finger_forces
from scenes.spaces import ACTION_DIM

N = 2
GRAVITY = 9.81
HOLD_STEPS, PRESS_STEPS = 6, 8
SAFETY = SafetyConfig(enabled=True, finger_force_limit=10.0, force_penalty=0.05, max_penalty=0.6,
                      workspace_z=(-0.05, 0.25))
CONFIG = EnvConfig(
    # Block 0 starts in a hand, high enough to hang free; the TCP may be asked below the table top
    # so the hands press onto it; no early end interrupts the script.
    task=TaskConfig(start_in_hand_prob=1.0, start_tcp_height=(0.15, 0.20), steps_per_object=1000,
                    early_end_start=1000),
    action=ActionConfig(workspace_z=(-0.05, 0.32)),
    curriculum=CurriculumConfig(mode="fixed", objects_initial=1.0, objects_final=1.0),
    seed=3,
)


def expected_cost(forces_z: np.ndarray, safety: SafetyConfig) -> np.ndarray:
    """(N,) the cost rule by hand from (N, 4) upward finger forces."""
    excess = np.clip(forces_z - safety.finger_force_limit, 0.0, None).sum(axis=1)
    return np.minimum(safety.force_penalty * excess, safety.max_penalty)


def test_cost_kernel_matches_the_rule_by_hand():
    # world 0: all under the limit; 1: one finger just over; 2: exactly at the limit (not harder);
    # 3: a finger carrying a weight (negative f_z) and one far over (capped); 4: two over.
    fz = np.array([[9.9, 0.0, 3.0, 9.99], [10.5, 0.0, 0.0, 0.0], [10.0, 10.0, 10.0, 10.0],
                   [-2.0, 0.0, 50.0, 0.0], [12.0, 0.0, 0.0, 14.0]], dtype=np.float32)
    n = fz.shape[0]
    forces = np.zeros((n * 4, 3), dtype=np.float32)
    forces[:, 0] = 7.0  # sideways (grasp) force costs nothing
    forces[:, 2] = fz.reshape(-1)
    reward = np.full(n, -0.5, dtype=np.float32)
    out = {k: wp.zeros(n, dtype=wp.float32, device="cpu") for k in ("pressing_force", "safety_cost")}
    reward_wp = wp.array(reward, dtype=wp.float32, device="cpu")
    penalise_finger_forces(finger_force=wp.array(forces, dtype=wp.vec3, device="cpu"), rule=force_rule(SAFETY),
                           reward=reward_wp, **out)
    cost = out["safety_cost"].numpy()
    np.testing.assert_allclose(cost, expected_cost(fz, SAFETY), atol=1e-6)
    assert (cost > 0).tolist() == [False, True, False, True, True]  # exactly the worlds with a finger over
    assert cost[3] == pytest.approx(SAFETY.max_penalty)
    np.testing.assert_allclose(out["pressing_force"].numpy(), fz.max(axis=1))
    np.testing.assert_allclose(reward_wp.numpy(), reward - cost, atol=1e-7)


def test_safe_box_cuts_the_action_workspace():
    config = EnvConfig(safety=SafetyConfig(enabled=True, workspace_y=(-0.1, 0.3)))
    assert config.action.workspace_y == (-0.1, 0.2)  # ActionConfig's (-0.2, 0.2) cut by the safe box
    assert config.action.workspace_z == (0.02, 0.25)
    assert EnvConfig(safety=SafetyConfig(workspace_y=(-0.1, 0.1))).action.workspace_y == (-0.2, 0.2)  # off
    assert EnvConfig.from_dict({"safety": {"enabled": True}}).action.workspace_z == (0.02, 0.25)
    with pytest.raises(ValueError, match="SafetyConfig.workspace_x .* does not overlap"):
        EnvConfig(safety=SafetyConfig(enabled=True, workspace_x=(0.5, 0.6)))
    with pytest.raises(ValueError, match="SafetyConfig.finger_force_limit"):
        SafetyConfig(finger_force_limit=-1.0)


@pytest.fixture(scope="module")
def twin_rollout():
    """Both envs stepped with the same script; per step: observations, rewards, costs, finger forces."""
    plain = make_env(N, "cpu", CONFIG)
    safe = make_env(N, "cpu", replace(CONFIG, safety=SAFETY))
    plain.reset(), safe.reset()
    rows = []
    for t in range(HOLD_STEPS + PRESS_STEPS):
        action = torch.zeros(N, ACTION_DIM)
        if t >= HOLD_STEPS:
            action[:, 2] = action[:, 6] = -1.0  # both hands straight down
        obs_p, reward_p, *_ = plain.step(action)
        obs_s, reward_s, _, _, info = safe.step(action)
        rows.append(dict(policy_plain=obs_p.policy.clone(), policy_safe=obs_s.policy.clone(),
                         reward_plain=reward_p.clone(), reward_safe=reward_s.clone(),
                         cost=info["safety_cost"].clone(), pressing=info["pressing_force"].clone(),
                         forces=safe.sim.finger_force.numpy().reshape(N, 4, 3).copy()))
    block_mass = float(safe.sim.model.body_mass.numpy()[safe.sim.scene.indices.object_body.numpy()[0, 0]])
    return rows, block_mass


def test_measuring_forces_leaves_the_physics_alone_and_costs_only_the_penalty(twin_rollout):
    rows, _ = twin_rollout
    for t, row in enumerate(rows):
        torch.testing.assert_close(row["policy_safe"], row["policy_plain"], rtol=0, atol=0, msg=f"step {t}")
        torch.testing.assert_close(row["reward_safe"], row["reward_plain"] - row["cost"], rtol=0, atol=1e-7)


def test_cost_is_nonzero_exactly_when_a_finger_presses_past_the_limit(twin_rollout):
    rows, _ = twin_rollout
    pressed = free = 0
    for t, row in enumerate(rows):
        fz = row["forces"][..., 2]
        np.testing.assert_allclose(row["cost"].numpy(), expected_cost(fz, SAFETY), atol=1e-5, err_msg=f"step {t}")
        over = fz.max(axis=1) > SAFETY.finger_force_limit
        assert (row["cost"].numpy() > 0).tolist() == over.tolist(), f"step {t}"
        pressed, free = pressed + int(over.sum()), free + int((~over).sum())
    assert pressed > 0 and free > 0  # the script produced both cases
    # Hands driven down onto the table press past the limit at the end.
    assert (rows[-1]["pressing"].numpy() > SAFETY.finger_force_limit).all()


def test_a_held_block_pulls_the_fingers_down_by_its_weight(twin_rollout):
    """Physical sign and size: hanging in the closed hand, the block's weight is the fingers' net f_z."""
    rows, block_mass = twin_rollout
    row = rows[HOLD_STEPS - 1]
    net_z = row["forces"][..., 2].sum(axis=1)  # all four fingers of each world: one hand holds the block
    np.testing.assert_allclose(net_z, -block_mass * GRAVITY, rtol=0.25)
    assert (row["cost"].numpy() == 0).all()


def test_relabelled_and_n_step_rewards_keep_the_stored_cost():
    """One world, one block, a 3-step episode with costs 0.3, 0, 0.2 stored; every goal relabelled
    (mode future) onto the block's final position, which it reaches after step 1 (rewards by hand)."""
    from bimanual_newton.reward import goal_resting_height
    from scenes.config import SceneConfig
    from train.relabel import RelabelConfig, n_step, relabel
    from train.replay import ReplayBuffer, ReplayConfig

    task, scene = TaskConfig(success_distance=0.05), SceneConfig(max_objects=1)
    z = goal_resting_height(scene)
    x = [0.40, 0.30, 0.20, 0.20]  # block x before step 0 and after steps 0, 1, 2
    cost = [0.3, 0.0, 0.2]

    def tok(xi):
        t = torch.zeros(1, 1, 24)
        t[0, 0, 14:17] = torch.tensor([xi, 0.0, z])
        t[0, 0, 21:24] = torch.tensor([-0.3, 0.0, z])
        return t

    replay = ReplayBuffer(ReplayConfig(capacity=8), num_envs=1, max_objects=1, device="cpu")
    for t in range(3):
        done = torch.tensor([t == 2])
        replay.add(tok(x[t]), torch.ones(1, 1), torch.zeros(1, 8), torch.tensor([-1.0 - cost[t]]), tok(x[t + 1]),
                   torch.zeros(1, dtype=torch.bool), done, torch.zeros(1, dtype=torch.int32), torch.full((1,), 0.3),
                   cost=torch.tensor([cost[t]]))
    batch = replay.gather(torch.tensor([0, 1, 2]), torch.zeros(3, dtype=torch.long))
    out = relabel(batch, replay, RelabelConfig(mode="future", fraction=1.0), task, scene, torch.Generator().manual_seed(0))
    goals = out.tokens[:, 0, 21:24]
    # The future goal of step t is the block after a step t' >= t: x 0.30 (t'=0) or 0.20 (t'=1, 2).
    # Step reward: 0 if the block after the step is within 5 cm of that goal, else -1; minus the cost.
    after = torch.tensor(x[1:])
    reached = (after - goals[:, 0]).abs() < 0.05
    torch.testing.assert_close(out.reward, torch.where(reached, 0.0, -1.0) - torch.tensor(cost))
    # Two-step returns (gamma 0.5) from step 0 add 0.5 x (r_1 - cost_1) under step 0's goal.
    two = n_step(out, replay, n=2, gamma=0.5, task=task)
    r1 = torch.where((torch.tensor(x[2]) - goals[0, 0]).abs() < 0.05, 0.0, -1.0) - cost[1]
    torch.testing.assert_close(two.reward[0], out.reward[0] + 0.5 * r1)
    r2 = torch.where((torch.tensor(x[3]) - goals[1, 0]).abs() < 0.05, 0.0, -1.0) - cost[2]
    torch.testing.assert_close(two.reward[1], out.reward[1] + 0.5 * r2)


SIM_YAML = ("network: {width: 16, heads: 2, layers: 1, feedforward: 16, head_hidden: 16}\n"
            "sac: {batch_size: 32}\nreplay: {capacity: 4096}\ntrain: {warmup_steps: 2, update_ramp: 0, log_every: 1}\n"
            "env: {scene: {max_objects: 2}, curriculum: {mode: fixed, objects_initial: 1.0, objects_final: 1.0}}\n")
"""The real env on 2 CPU worlds, a tiny learner, a log line per iteration."""


def sim_argv(tmp_path, *flags):
    yaml = tmp_path / "sim.yaml"
    yaml.write_text(SIM_YAML)
    return ["--env", "sim", "--device", "cpu", "--num-envs", "2", "--config", str(yaml), *flags]


@pytest.mark.slow
def test_fine_tuning_starts_from_a_trained_checkpoint_with_the_constraints_and_resumes(tmp_path, capsys):
    import json

    from train import cli

    trained = cli.main(sim_argv(tmp_path, "--log-dir", str(tmp_path / "run"), "--max-iterations", "3"))
    ckpt = tmp_path / "run" / "checkpoint.pt"
    saved = torch.load(ckpt, weights_only=False)
    assert saved["agent"]["updates"] == trained.agent.updates > 0
    assert not saved["configs"]["env"]["safety"]["enabled"]
    capsys.readouterr()

    tuned = cli.main(sim_argv(tmp_path, "--init-from", str(ckpt), "--safety", "--finger-force-limit", "12",
                              "--max-iterations", "2"))
    out = capsys.readouterr().out
    log_dir = tmp_path / "run" / "finetune"  # beside the trained run: never over it
    assert f"fine-tuning from {ckpt} ({saved['agent']['updates']:,} updates" in out and "safety constraints on" in out
    assert tuned.config.train.log_dir == str(log_dir) and tuned.iteration == 2 and tuned.env_steps == 2 * 2
    # The learner carried over: its update count goes on (the replay refills: iteration 1 only collects).
    assert tuned.agent.updates == saved["agent"]["updates"] + tuned.schedule.updates_per_iteration
    env = tuned.env.config
    assert env.safety.enabled and env.safety.finger_force_limit == 12.0 and env.action.workspace_y == (-0.18, 0.18)
    rows = [json.loads(line) for line in (log_dir / "metrics.jsonl").read_text().splitlines()]
    assert all(0.0 <= r["safety/over_force_share"] <= 1.0 and r["safety/cost_per_step"] >= 0.0 for r in rows)
    assert "force>12N" in out
    assert torch.load(ckpt, weights_only=False)["counters"] == saved["counters"]  # the trained checkpoint untouched

    resumed = cli.main(sim_argv(tmp_path, "--resume", str(log_dir / "checkpoint.pt"), "--max-iterations", "3"))
    assert resumed.iteration == 3 and resumed.env.config.safety.enabled  # the saved settings are the defaults


@pytest.mark.parametrize("flags, message", [
    (["--log-dir", "{run}"], "would overwrite --init-from"),
    (["--resume", "{ckpt}"], "give one"),
])
def test_fine_tuning_refuses_to_overwrite_or_mix_with_resume(tmp_path, capsys, flags, message):
    from train import cli

    cli.main(sim_argv(tmp_path, "--log-dir", str(tmp_path / "run"), "--max-iterations", "1"))
    capsys.readouterr()
    ckpt = tmp_path / "run" / "checkpoint.pt"
    flags = [f.format(run=tmp_path / "run", ckpt=ckpt) for f in flags]
    with pytest.raises(SystemExit) as exit_info:
        cli.main(sim_argv(tmp_path, "--init-from", str(ckpt), "--safety", *flags))
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and message in err and len(err.splitlines()) == 1, err


def test_safety_flags_need_the_sim_env(tmp_path, capsys):
    from train import cli

    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--env", "toy", "--device", "cpu", "--num-envs", "8", "--safety", "--log-dir", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and "--safety" in err and "sim" in err, err


class RecordingEnv:
    """The env as it is, with every step's pressing forces and ends kept (an independent tally)."""

    def __init__(self, env):
        self.env, self.pressing, self.done = env, [], []

    def __getattr__(self, name):
        return getattr(self.env, name)

    def step(self, actions):
        out = self.env.step(actions)
        self.pressing.append(out[4]["pressing_force"].clone())
        self.done.append((out[2] | out[3]).clone())
        return out


def test_evaluation_counts_the_steps_over_the_force_limit_of_each_first_episode():
    from train.evaluation import first_episodes

    # Early ends on: a pad on the table ends a world's first episode, the next one presses on until
    # the other world's first episode ends, and those later steps must not count.
    config = replace(CONFIG, safety=SAFETY, task=replace(CONFIG.task, steps_per_object=12, early_end_start=0))
    env = RecordingEnv(make_env(N, "cpu", config))

    def press_down(obs):
        action = torch.zeros(N, ACTION_DIM)
        action[:, 2] = action[:, 6] = -1.0
        return action

    result = first_episodes(env, press_down, check_every=4)
    pressing, done = torch.stack(env.pressing), torch.stack(env.done)  # (steps, N)
    first_end = done.float().argmax(0)  # the step index of each world's first end
    steps = torch.arange(pressing.shape[0]).unsqueeze(1)
    expected = ((pressing > SAFETY.finger_force_limit) & (steps <= first_end)).sum(0)
    assert result.finished.all() and torch.equal(result.over_force_steps, expected)
    assert 0 < int(expected.sum()) < int(result.length.sum())  # pressing starts once the hands reach the table
    assert not torch.equal((pressing > SAFETY.finger_force_limit).sum(0), expected), "no step after a first end pressed"


def test_counts_add_the_force_steps_of_finished_episodes_only():
    from train.evaluation.rounds import Round
    from train.evaluation.strata import Counts

    n, k = 3, 2
    z = torch.zeros(n, k, 3)
    episodes = Round(objects=torch.tensor([1, 1, 2]), handovers=torch.tensor([0, 1, 1]),
                     success=torch.tensor([True, False, True]), length=torch.tensor([10, 20, 30]),
                     end_reason=torch.tensor([1, 2, 1]), start_positions=z, start_goals=z, final_positions=z,
                     final_goals=z, mask=torch.ones(n, k), finished=torch.tensor([True, True, False]), steps=30,
                     over_force_steps=torch.tensor([4, 0, 7]))
    counts = Counts.zeros(k)
    counts.add(episodes)
    counts.add(episodes)
    # World 2 did not finish: neither its 30 steps nor its 7 pressing steps count.
    assert (counts.episode_steps, counts.over_force_steps) == (2 * 30, 2 * 4)
    assert counts.as_dict()["over_force_steps"] == 8
