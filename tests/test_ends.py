"""Episode ends on the env's own buffers: success (the ``steps_after_success`` boundary), time limit,
idling, a fallen block, a pad on the table and a non-finite hand; rsl-rl's view of them.

Two CPU worlds with one block each. Every test starts from ``env.reset()`` and sets up its end
by hand (a goal put on its block, a block moved off the table, a counter moved on), so each end
happens on a step the test names in advance. Only success terminates; every other end
truncates, and rsl-rl's ``time_outs`` is exactly the truncation.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from bimanual_newton import ActionConfig, CurriculumConfig, EnvConfig, TaskConfig, make_env
from bimanual_newton.vecenv import RslRlVecEnv
from kernels.task import END_FELL, END_IDLE, END_NONE, END_NONFINITE, END_SUCCESS, END_TIME_LIMIT
from scenes.layout import END_REASONS
from scenes.spaces import ACTION_DIM

from .env_access import read, write

N = 2
AFTER_SUCCESS = 3
"""TaskConfig.steps_after_success here (not the default 5): success seen on steps 1, 2, 3 ends the episode on step 3."""
IDLE_STEPS = 8
STEPS_PER_OBJECT = 1000
PAD_HALF_HEIGHT = 0.012
"""Half height of a finger pad, centred on the TCP [m] (scenes/panda.py geometry)."""
CONTACT_HEIGHT = 0.005
"""TaskConfig.table_contact_height (default)."""

CONFIG = EnvConfig(
    # early_end_start=0: each end condition is checked from step 1 (the step-30 gate has its own test).
    task=TaskConfig(steps_per_object=STEPS_PER_OBJECT, steps_after_success=AFTER_SUCCESS, idle_steps=IDLE_STEPS,
                    table_contact_height=CONTACT_HEIGHT, early_end_start=0),
    # The TCP may be asked below the table top, so a hand can be driven onto it.
    action=ActionConfig(workspace_z=(-0.05, 0.32)),
    curriculum=CurriculumConfig(mode="fixed", objects_initial=1.0, objects_final=1.0),
    seed=1,
)


@pytest.fixture(scope="module")
def vec_env() -> RslRlVecEnv:
    """The adapter over a 2-world env (it resets the env once); every test resets again."""
    return RslRlVecEnv(make_env(N, device="cpu", config=CONFIG))


def zeros() -> torch.Tensor:
    return torch.zeros(N, ACTION_DIM)


def block_q(env) -> np.ndarray:
    """(N, 7) joint coordinates (position, quaternion xyzw) of block 0 of every world."""
    starts = env.sim.scene.indices.object_q_start.numpy()[:, 0]
    return env.sim.state_0.joint_q.numpy()[starts[:, None] + np.arange(7)]


def set_block_q(env, world: int, pose) -> None:
    idx = env.sim.scene.indices
    q, qd = env.sim.state_0.joint_q.numpy(), env.sim.state_0.joint_qd.numpy()
    q[idx.object_q_start.numpy()[world, 0] + np.arange(7)] = pose
    qd[idx.object_dof_start.numpy()[world, 0] + np.arange(6)] = 0.0
    env.sim.state_0.joint_q.assign(q)
    env.sim.state_0.joint_qd.assign(qd)
    env.sim.forward_kinematics()
    env.refresh_observations()


def reset_far_from_goals(env):
    """``env.reset()``, then every goal 30 cm along the table from its block: no world succeeds by chance."""
    env.reset()
    goals = read(env, "goals")
    goals[:, 0] = block_q(env)[:, :3] + np.array([0.0, 0.3, 0.0])
    write(env, "goals", goals)
    env.refresh_observations()


def step(env):
    """One env step; returns host copies of what the test checks."""
    obs, reward, terminated, truncated, info = env.step(zeros())
    return dict(reward=reward.numpy().copy(), terminated=terminated.numpy().copy(), truncated=truncated.numpy().copy(),
                success=info["success"].numpy().copy(), reason=info["end_reason"].numpy().copy(),
                length=info["episode_length"].numpy().copy(), done=read(env, "done"))


def reasons(codes) -> list[str]:
    return [END_REASONS[c] for c in codes]


def test_success_terminates_on_the_steps_after_success_th_step_at_the_goal(vec_env):
    """World 0's goal is put on its block: success from step 1, so the episode terminates on the
    steps_after_success-th step in a row at the goal, step 3 (not 2, not 4; the reference's rule),
    with terminated and not truncated. World 1 hits its time limit on that same step: truncated, not
    terminated. rsl-rl's time_outs = [False, True], dones = [1, 1], and the adapter counts 2 finished
    episodes of which 1 succeeded."""
    env = vec_env.env
    reset_far_from_goals(env)
    goals = read(env, "goals")
    goals[0, 0] = block_q(env)[0, :3]
    write(env, "goals", goals)
    steps = read(env, "episode_step")
    steps[1] = STEPS_PER_OBJECT - AFTER_SUCCESS  # world 1's last step is step 3 from now
    write(env, "episode_step", steps)
    stats_before = env.episode_stats.cpu().numpy().copy()

    for k in range(1, AFTER_SUCCESS):  # steps 1, 2: world 0 succeeds, nothing ends yet
        _, reward, dones, extras = vec_env.step(zeros())
        assert read(env, "success").tolist() == [True, False], k
        assert read(env, "terminated").tolist() == [False, False], k
        assert read(env, "truncated").tolist() == [False, False], k
        assert dones.tolist() == [0, 0] and extras["time_outs"].tolist() == [False, False], k
        assert reward[0].item() == 0.0 and reward[1].item() == -1.0
        assert extras["log"]["Task/episodes_finished"].item() == 0.0
        assert extras["log"]["Task/episodes_succeeded"].item() == 0.0  # success, but not finished
        assert read(env, "episode_length").tolist() == [k, STEPS_PER_OBJECT - AFTER_SUCCESS + k]
    _, reward, dones, extras = vec_env.step(zeros())  # step 3
    assert read(env, "terminated").tolist() == [True, False]
    assert read(env, "truncated").tolist() == [False, True]
    assert reasons(read(env, "end_reason")) == ["success", "time limit"]
    assert read(env, "episode_length").tolist() == [AFTER_SUCCESS, STEPS_PER_OBJECT]
    assert dones.tolist() == [1, 1]
    assert extras["time_outs"].tolist() == [False, True]
    log = extras["log"]
    assert log["Task/episodes_finished"].item() == 2.0
    assert log["Task/episodes_succeeded"].item() == 1.0
    assert log["Task/success_rate"].item() == 0.5
    assert read(env, "episode_step").tolist() == [0, 0]  # both restarted inside the step
    stats = env.episode_stats.cpu().numpy() - stats_before
    assert stats[..., 1].sum() == 2.0 and stats[..., 0].sum() == 1.0  # episodes, successes
    assert stats[1, :, :].sum(axis=0).tolist() == [1.0, 2.0]  # both one-block episodes

    # The next step ends nothing: the success rate of the latest finishing step stays.
    _, _, dones, extras = vec_env.step(zeros())
    assert dones.tolist() == [0, 0] and extras["log"]["Task/success_rate"].item() == 0.5


def test_success_after_zero_steps_after_success_is_at_once():
    """The boundary at its low end: steps_after_success = 0 terminates on the first successful step."""
    cfg = EnvConfig(task=TaskConfig(steps_per_object=STEPS_PER_OBJECT, steps_after_success=0, idle_steps=IDLE_STEPS),
                    curriculum=CONFIG.curriculum, seed=CONFIG.seed)
    env = make_env(N, device="cpu", config=cfg)
    reset_far_from_goals(env)
    goals = read(env, "goals")
    goals[0, 0] = block_q(env)[0, :3]
    write(env, "goals", goals)
    out = step(env)
    assert out["terminated"].tolist() == [True, False] and out["truncated"].tolist() == [False, False]
    assert out["reason"].tolist() == [END_SUCCESS, END_NONE] and out["length"][0] == 1


def test_idle_truncates_once_the_blocks_were_still_for_more_than_idle_steps(vec_env):
    """Arms still, blocks at rest: every step is idle, so both worlds truncate on step IDLE_STEPS + 1
    (still for more than IDLE_STEPS steps), not before. World 1's block is slid 1 cm before step 3,
    so its idle count starts again."""
    env = vec_env.env
    reset_far_from_goals(env)
    for k in range(1, IDLE_STEPS + 1):
        if k == 3:
            pose = block_q(env)[1]
            pose[1] += 0.01  # slid 1 cm along the table, still resting
            set_block_q(env, 1, pose)
        out = step(env)
        assert not out["done"].any(), (k, reasons(out["reason"]))
        assert read(env, "idle_count").tolist() == [k, k if k < 3 else k - 3], k
    out = step(env)
    assert out["truncated"].tolist() == [True, False] and not out["terminated"].any()
    assert out["reason"].tolist() == [END_IDLE, END_NONE] and out["length"][0] == IDLE_STEPS + 1


def test_reference_early_ends_start_at_step_30_and_a_block_at_its_goal_is_not_idle():
    """Default idle rule (idle_steps 25, early_end_start 30), two blocks per world, arms still.
    World 0: both blocks far from their goals, so idle from step 1; the idle end waits for step 30
    (still 26 steps by step 26) and comes exactly then. World 1: block 0 sits on its goal, block 1 is
    far and still: not idle while a block is at its goal, so it runs past step 30 (success needs both)."""
    defaults = TaskConfig()
    assert (defaults.idle_steps, defaults.early_end_start) == (25, 30)
    cfg = EnvConfig(task=replace(defaults, steps_per_object=STEPS_PER_OBJECT, start_in_hand_prob=0.0),
                    curriculum=CurriculumConfig(mode="fixed", objects_initial=2.0, objects_final=2.0), seed=3)
    env = make_env(N, device="cpu", config=cfg)
    env.reset()
    assert read(env, "num_objects").tolist() == [2, 2]
    starts = env.sim.scene.indices.object_q_start.numpy()
    q = env.sim.state_0.joint_q.numpy()
    goals = read(env, "goals")
    goals[:, :2] = q[starts[:, :2, None] + np.arange(3)] + np.array([0.0, 0.3, 0.0])
    goals[1, 0] = q[starts[1, 0] + np.arange(3)]  # world 1's block 0 on its goal
    write(env, "goals", goals)
    env.refresh_observations()
    for k in range(1, defaults.early_end_start):
        out = step(env)
        assert not out["done"].any(), (k, reasons(out["reason"]))
    assert read(env, "idle_count").tolist() == [defaults.early_end_start - 1, 0]
    out = step(env)  # step 30
    assert out["reason"].tolist() == [END_IDLE, END_NONE] and out["length"][0] == defaults.early_end_start
    assert out["truncated"].tolist() == [True, False]
    for _ in range(5):
        assert not step(env)["done"][1]


def test_a_block_off_the_table_truncates_its_world(vec_env):
    """World 0's block is moved beside its table, below the top: that step truncates world 0 with
    "block fell"; world 1 goes on."""
    env = vec_env.env
    reset_far_from_goals(env)
    top = CONFIG.scene.table_top
    pose = block_q(env)[0]
    pose[1] = 0.5 * CONFIG.scene.table_size[1] + 0.3  # 30 cm past the table's end: free fall
    pose[2] = top - CONFIG.task.fall_height - 0.01
    set_block_q(env, 0, pose)
    out = step(env)
    assert out["truncated"].tolist() == [True, False] and not out["terminated"].any()
    assert out["reason"].tolist() == [END_FELL, END_NONE]
    out = step(env)
    assert not out["done"].any()  # the new episode's block is back on the table


def test_a_pad_on_the_table_truncates_on_the_step_it_comes_within_contact_height(vec_env):
    """Arm 0 of world 0 is lowered onto its table (fingers closed, its block moved out of the way),
    the last few millimetres at about 1 mm per step. The step whose final TCP height is below pad
    half height + table_contact_height is the step that truncates with "pad hit table"; every step
    before it goes on. World 1 never ends (idle counters are held at zero)."""
    env = vec_env.env
    reset_far_from_goals(env)
    pose = block_q(env)[0]
    tcp = env.ik.tcp_pose.numpy()[0, 0, :3]
    pose[1] = tcp[1] + (0.25 if tcp[1] < 0 else -0.25)  # 25 cm along the table from the hand
    set_block_q(env, 0, pose)
    top = CONFIG.scene.table_top
    limit = PAD_HALF_HEIGHT + CONTACT_HEIGHT  # TCP height above the table top at contact
    step_size = CONFIG.action.max_tcp_speed * env.sim.config.control_dt
    w = CONFIG.action.target_filter
    heights = []
    for k in range(1, 40):
        height = env.ik.tcp_pose.numpy()[0, 0, 2] - top
        aim = height - (0.03 if height > limit + 0.02 else 0.001)  # fast, then 1 mm per step
        previous = read(env, "tcp_target")[0, 0, 2] - top
        actions = zeros()
        actions[0, 2] = float(np.clip(((aim - w * height - (1 - w) * previous) / w) / step_size, -1.0, 1.0))
        actions[0, 3] = -1.0
        write(env, "idle_count", np.zeros(N))
        _, _, terminated, truncated, info = env.step(actions)
        heights.append(info["final_observation"].robot[0, 0, 2].item())  # scene frame: above the table top
        reason = reasons(info["end_reason"].tolist())
        assert reason[1] == "running", k
        if heights[-1] < limit:
            assert reason[0] == "pad hit table" and truncated[0] and not terminated[0], (k, heights)
            break
        assert reason[0] == "running", (k, heights[-3:], reason)
    else:
        pytest.fail(f"the hand never came down to the table: {heights}")
    assert heights[-2] - limit < 0.003, f"the last step before contact must be within 3 mm of it: {heights[-4:]}"


def test_a_non_finite_hand_ends_that_world_alone():
    """NaN in an arm joint of world 0 (a solver blow-up of the arm): with world 0's block slots
    parked, only the hand's TCP can show it. World 0 ends with "non-finite state" (truncated, reward
    -1, uncounted), restarts finite; world 1 goes on; nothing non-finite leaks."""
    env = make_env(N, device="cpu", config=CONFIG)
    reset_far_from_goals(env)
    env.step(zeros())
    sim, idx = env.sim, env.sim.scene.indices
    active = sim.object_active.numpy()
    active[0] = 0
    sim.object_active.assign(active)
    sim.hold_parked_objects()
    q = sim.state_0.joint_q.numpy()
    q[idx.arm_q_start.numpy()[0, 1] + 3] = np.nan  # arm 1's elbow
    sim.state_0.joint_q.assign(q)
    steps_before = read(env, "episode_step")
    stats_before = env.curriculum_stats.cpu().numpy().copy()
    out = step(env)
    assert out["reason"].tolist() == [END_NONFINITE, END_NONE]
    assert out["truncated"].tolist() == [True, False] and not out["terminated"].any()
    assert out["reward"][0] == -1.0 and not out["success"][0]
    assert read(env, "episode_step").tolist() == [0, steps_before[1] + 1]
    assert np.array_equal(env.curriculum_stats.cpu().numpy(), stats_before)
    g = torch.Generator().manual_seed(5)
    for _ in range(3):
        # Small seeded moves: full random actions could drive a pad into the table (a truncation
        # this test is not about), and the global RNG depends on the tests run before.
        obs, _, _, truncated, info = env.step(0.6 * torch.rand(N, ACTION_DIM, generator=g) - 0.3)
        assert torch.isfinite(obs.policy).all() and not truncated.any(), info["end_reason"]
    assert np.isfinite(sim.state_0.joint_q.numpy()).all()


def test_time_limit_is_steps_per_object_times_objects(vec_env):
    """The time limit truncates on step steps_per_object x objects exactly (one step earlier it does not)."""
    env = vec_env.env
    reset_far_from_goals(env)
    limit = STEPS_PER_OBJECT * int(read(env, "num_objects")[0])
    steps = read(env, "episode_step")
    steps[0] = limit - 2
    write(env, "episode_step", steps)
    out = step(env)
    assert not out["done"].any() and out["length"][0] == limit - 1
    out = step(env)
    assert out["truncated"].tolist() == [True, False] and not out["terminated"].any()
    assert out["reason"].tolist() == [END_TIME_LIMIT, END_NONE] and out["length"][0] == limit


def test_time_limit_per_slot_counts_every_slot():
    """``TaskConfig.time_limit_per_slot`` (the reference's): one block in 8 slots runs past
    steps_per_object x 1 and truncates on step steps_per_object x 8 exactly; ``max_episode_length`` says so."""
    cfg = replace(CONFIG, task=replace(CONFIG.task, time_limit_per_slot=True))
    env = make_env(N, device="cpu", config=cfg)
    slots = cfg.scene.max_objects
    assert env.max_episode_length == RslRlVecEnv(env).max_episode_length == STEPS_PER_OBJECT * slots
    reset_far_from_goals(env)
    assert read(env, "num_objects").tolist() == [1, 1]
    for limit, ends in ((STEPS_PER_OBJECT, False), (STEPS_PER_OBJECT * slots, True)):
        write(env, "episode_step", np.full(N, limit - 1))
        write(env, "idle_count", np.zeros(N))
        out = step(env)
        assert out["length"].tolist() == [limit, limit]
        assert out["truncated"].tolist() == [ends, ends], limit
        assert reasons(out["reason"]) == (["time limit"] * N if ends else ["running"] * N), limit
