"""Every config option's non-default value runs and does what it says: for the
options of ``SACConfig``, ``RelabelConfig``, ``ActionConfig`` and ``TrainConfig`` that no other
fast test ran away from its default, a test that sets it and checks the behaviour against numbers
worked out here by hand (or a property), never against a second call of the same code path.

Options already covered elsewhere are listed in the issue's closing note; the ones here:

- SACConfig: actor_every, grad_clip, huber_delta (0 and 0.1), n_step (through ``SAC.make_batch``),
  compile (the wrapping), fused_adam (its CPU fallback); tf32 / bf16 / fused_adam on CUDA (skipped
  without one).
- RelabelConfig: moved_distance, mode "none" and fraction 0.
- ActionConfig: max_tcp_speed, workspace_x / _y / _z, finger_step != finger_lead, finger_mode
  "absolute" by hand, substep_smoothing.
- TrainConfig: steps_per_iteration, checkpoint_minutes, torch_threads, max_minutes, log_every,
  eval_opposite, demo_refresh.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
import warp as wp

from bimanual_newton import ActionConfig, CurriculumConfig, EnvConfig, TaskConfig
from kernels.actions import action_rule
from kernels.actions import action_inputs, apply_actions
from kernels.layout import table_layout
from scenes.layout import END_REASONS
from scenes.layout import FINGER_Q
from scenes.panda import FINGER_TRAVEL
from scenes.config import SceneConfig
from tests.test_train_fast_update import random_batch
from tests.test_train_sac_terms import batch_of_two, fake_sac
from train.config import load_config, parse_args
from train.runner import build_runner
from train.networks import NetworkConfig
from train.relabel import RelabelConfig, keeps_hindsight_goal, relabel
from train.replay import Batch, ReplayBuffer, ReplayConfig
from train.sac import SAC, SACConfig

TINY = NetworkConfig(width=16, heads=2, layers=1, feedforward=16, head_hidden=16)
RUNNING = END_REASONS.index("running")


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread, as the trainer's default (``TrainConfig.torch_threads``): no spin-waiting on a
    shared CPU (the tiny updates here ran 4-40x slower with two threads on a loaded 2-core box)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def changed(before: list[torch.Tensor], module_or_tensors) -> bool:
    now = list(module_or_tensors.parameters()) if hasattr(module_or_tensors, "parameters") else module_or_tensors
    return any(not torch.equal(a, b) for a, b in zip(before, now))


def snapshot(module_or_tensors) -> list[torch.Tensor]:
    src = module_or_tensors.parameters() if hasattr(module_or_tensors, "parameters") else module_or_tensors
    return [p.detach().clone() for p in src]


# --- SACConfig ----------------------------------------------------------------------------
def test_actor_every_3_steps_actor_and_alpha_on_updates_0_3_6_only_and_the_critic_every_update():
    torch.manual_seed(0)
    agent = SAC(SACConfig(batch_size=32, actor_every=3), TINY, "cpu")
    steps = {"actor": [], "alpha": [], "critic": [], "actor loss": []}
    for i in range(7):
        policy, critic, alpha = snapshot(agent.policy), snapshot(agent.critic), snapshot([agent.log_alpha])
        out = agent.update_batch(random_batch(i))
        assert bool(out["nonfinite/ok"])
        for name, before, now in (("actor", policy, agent.policy), ("critic", critic, agent.critic),
                                  ("alpha", alpha, [agent.log_alpha])):
            if changed(before, now):
                steps[name].append(i)
        if "loss/actor" in out:
            steps["actor loss"].append(i)
    assert steps["actor"] == steps["alpha"] == steps["actor loss"] == [0, 3, 6]
    assert steps["critic"] == list(range(7))


def grad_norms(agent: SAC) -> dict[str, list[float]]:
    """The total gradient norm each optimiser steps with (a hook just before every ``step``)."""
    norms = {"critic": [], "actor": [], "alpha": []}
    for name in norms:
        optimizer = getattr(agent, f"{name}_optimizer")

        def hook(opt, args, kwargs, name=name):
            grads = [p.grad for g in opt.param_groups for p in g["params"] if p.grad is not None]
            norms[name].append(float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))))

        optimizer.register_step_pre_hook(hook)
    return norms


def test_grad_clip_caps_every_optimisers_gradient_norm():
    """grad_clip 0.05: every step's gradient norm (critic, actor and alpha alike) is at most 0.05;
    the same updates without the clip step with norms above it, so the clip is what bounds them."""
    seen = {}
    for clip in (0.0, 0.05):
        torch.manual_seed(0)
        agent = SAC(SACConfig(batch_size=32, grad_clip=clip), TINY, "cpu")
        seen[clip] = grad_norms(agent)
        for i in range(3):
            batch = random_batch(i)
            agent.update_batch(replace(batch, reward=10.0 * batch.reward))  # large TD errors: large gradients
    for name in ("critic", "actor", "alpha"):
        assert len(seen[0.05][name]) == 3
        assert max(seen[0.0][name]) > 0.05, f"{name}: the test needs gradients above the clip"
        assert max(seen[0.05][name]) <= 0.05 * (1 + 1e-4), (name, seen[0.05][name])


@pytest.mark.parametrize("delta, expected", [
    # Errors q - y of the fakes (tests/test_train_sac_terms.py): twin 1 (0.35, -0.15), twin 2 (-0.15, 0.35).
    (0.0, 2 * (0.35**2 + 0.15**2) / 2),  # plain squared error: mean e^2 per twin, both twins: 0.145
    (0.1, 2 * (0.1 * (0.35 - 0.05) + 0.1 * (0.15 - 0.05)) / 2),  # |e| > delta: delta (|e| - delta / 2): 0.04
])
def test_huber_delta_zero_is_the_squared_error_and_a_small_delta_the_linear_part(delta, expected):
    agent = fake_sac(huber_delta=delta)
    out = agent.update_batch(batch_of_two())
    assert float(out["loss/critic"]) == pytest.approx(expected, abs=1e-6)
    assert expected != pytest.approx(0.0725)  # the default delta 1 gives 0.0725 (all |e| < 1: e^2 / 2)


def hand_replay(x_after: list[float], ends: dict[int, str]) -> ReplayBuffer:
    """One world, one block whose goal is x = 1; the block's x after each step s is x_after[s];
    ends: {step: "terminated" or "truncated"}. Reward 0 when the block ends the step at its goal, else -1."""
    replay = ReplayBuffer(ReplayConfig(capacity=len(x_after)), num_envs=1, max_objects=1, device="cpu")
    for s, x in enumerate(x_after):
        tokens, next_tokens = torch.zeros(1, 1, 24), torch.zeros(1, 1, 24)
        tokens[..., 21] = next_tokens[..., 21] = 1.0
        tokens[..., 14] = x_after[s - 1] if s > 0 else 0.0
        next_tokens[..., 14] = x
        replay.add(tokens, torch.ones(1, 1), torch.zeros(1, 8), torch.tensor([0.0 if x == 1.0 else -1.0]), next_tokens,
                   torch.tensor([ends.get(s) == "terminated"]), torch.tensor([ends.get(s) == "truncated"]),
                   torch.tensor([RUNNING], dtype=torch.int32), torch.tensor([0.3]))
    return replay


def test_n_step_3_makes_batches_of_k_step_returns_discounted_gamma_to_the_k():
    """SACConfig.n_step 3, gamma 0.5, through SAC.make_batch: episode A is steps 0-3 (terminated
    after 3), B steps 4-7 (truncated after 7). Every sampled row t takes k = min(3, steps to its
    episode's end) steps: return sum_j 0.5^j r_{t+j}, discount 0.5^k, s' after step t + k - 1,
    terminated only when A's last step was taken."""
    x_after = [0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0]
    reward = [0.0 if x == 1.0 else -1.0 for x in x_after]
    replay = hand_replay(x_after, {3: "terminated", 7: "truncated"})
    agent = SAC(SACConfig(batch_size=256, n_step=3, gamma=0.5), TINY, "cpu", relabel=RelabelConfig(mode="none"))
    batch = agent.make_batch(replay, torch.Generator().manual_seed(0))
    rows = batch.row.tolist()
    assert set(rows) == set(range(8)), "every step sampled"
    for i, t in enumerate(rows):
        end = 3 if t <= 3 else 7
        k = min(3, end - t + 1)
        assert float(batch.discount[i]) == pytest.approx(0.5**k), (t, k)
        assert float(batch.reward[i]) == pytest.approx(sum(0.5**j * reward[t + j] for j in range(k))), t
        assert float(batch.next_tokens[i, 0, 14]) == x_after[t + k - 1], t
        assert float(batch.terminated[i]) == float(t + k - 1 == 3), t
    one = SAC(SACConfig(batch_size=64, n_step=1, gamma=0.5), TINY, "cpu", relabel=RelabelConfig(mode="none"))
    single = one.make_batch(replay, torch.Generator().manual_seed(0))
    assert torch.equal(single.discount, torch.full((64,), 0.5))
    assert torch.equal(single.reward, torch.tensor([reward[t] for t in single.row.tolist()]))


def test_compile_wraps_the_networks_and_keeps_the_parameters_on_the_plain_modules():
    agent = SAC(SACConfig(batch_size=32, compile=True, compile_mode="max-autotune-no-cudagraphs"), TINY, "cpu")
    for compiled, plain in ((agent._policy, agent.policy), (agent._critic, agent.critic), (agent._target, agent.target_critic)):
        assert isinstance(compiled, torch._dynamo.eval_frame.OptimizedModule)
        assert compiled._orig_mod is plain
    plain = SAC(SACConfig(batch_size=32), TINY, "cpu")
    assert plain._policy is plain.policy and plain._critic is plain.critic


def test_fused_adam_falls_back_to_the_multi_tensor_adam_on_the_cpu():
    agent = SAC(SACConfig(batch_size=32, fused_adam=True), TINY, "cpu")
    for optimizer in (agent.actor_optimizer, agent.critic_optimizer):
        assert not optimizer.defaults.get("fused") and optimizer.defaults.get("foreach")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA only (run in a GPU session)")
def test_cuda_only_options_tf32_fused_adam_and_bf16():
    old = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    try:
        agent = SAC(SACConfig(batch_size=32, tf32=False, fused_adam=True, bf16=True, update_mode="eager"), TINY, "cuda")
        assert not torch.backends.cuda.matmul.allow_tf32 and not torch.backends.cudnn.allow_tf32
        assert agent.actor_optimizer.defaults.get("fused") and agent.critic_optimizer.defaults.get("fused")
        dtypes = []
        hook = next(m for m in agent.critic.modules() if isinstance(m, torch.nn.Linear)).register_forward_hook(
            lambda m, i, o: dtypes.append(o.dtype))
        batch = random_batch(0)
        agent.update_batch(Batch(**{k: (v.cuda() if torch.is_tensor(v) else v) for k, v in batch.__dict__.items()}))
        hook.remove()
        assert torch.bfloat16 in dtypes
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = old


# --- RelabelConfig ------------------------------------------------------------------------
def test_moved_distance_2cm_moves_the_threshold_of_both_rules():
    """The four blocks of tests/test_train_relabel.py's hand example, with moved_distance 2 cm instead
    of 2 mm: step rule |s' - s| = 1 cm, 0, 0, 1 mm -> none moved (only block 2, at its goal, keeps);
    window |achieved(t') - s| = 3 cm, 5 mm, 0, 1 mm -> block 0 only. (2 mm: T F T F and T T F F.)"""
    from tests.test_train_relabel import four_blocks

    batch, at_future, task = four_blocks()
    step = keeps_hindsight_goal(batch, at_future, RelabelConfig(moved_rule="step", moved_distance=0.02), task)
    window = keeps_hindsight_goal(batch, at_future, RelabelConfig(moved_rule="window", moved_distance=0.02), task)
    assert step[0].tolist() == [False, False, True, False]
    assert window[0].tolist() == [True, False, False, False]


@pytest.mark.parametrize("config", [RelabelConfig(mode="none", fraction=1.0), RelabelConfig(mode="object", fraction=0.0)])
def test_relabel_mode_none_and_fraction_0_leave_every_goal_and_reward(config):
    replay = hand_replay([0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0], {3: "terminated", 7: "truncated"})
    batch = replay.sample(200, torch.Generator().manual_seed(0))
    out = relabel(batch, replay, config, TaskConfig(), SceneConfig(max_objects=1), torch.Generator().manual_seed(1))
    for name in ("tokens", "next_tokens", "reward", "terminated"):
        assert torch.equal(getattr(out, name), getattr(batch, name)), name
    assert out.relabelled is None or not out.relabelled.any()
    # The same rows at fraction 1 (object mode) do change goals: the test can see a relabelling.
    full = relabel(batch, replay, RelabelConfig(mode="object", fraction=1.0), TaskConfig(), SceneConfig(max_objects=1),
                   torch.Generator().manual_seed(1))
    assert not torch.equal(full.tokens[..., 21:], batch.tokens[..., 21:])


# --- ActionConfig: the action kernel by hand ------------------------------------------------
CENTRE_X, TABLE_TOP = 0.35, 0.4
"""|x| of each arm's region centre and the table top's height of the default scene (tests/test_geometry.py)."""


def run_action_kernel(action: ActionConfig, actions, tcp, finger_q=None, finger_prev=None, control_dt=0.1, gap=0.3):
    """(TCP targets (N, 2, 3), finger targets (N, 2, 2)) of one ``apply_actions`` launch on the CPU:
    TCP positions ``tcp`` (N, 2, 3) at rest; measured finger coordinates ``finger_q`` and last
    targets ``finger_prev`` (N, 2) (both fingers of an arm alike)."""
    n = len(actions)
    dev = "cpu"
    pose = np.zeros((n, 2, 7), np.float32)
    pose[..., :3] = tcp
    pose[..., 6] = 1.0
    per_arm = 9
    starts = np.arange(2 * n, dtype=np.int32).reshape(n, 2) * per_arm
    joint_q, joint_target = np.zeros(2 * n * per_arm, np.float32), np.zeros(2 * n * per_arm, np.float32)
    for w in range(n):
        for arm in range(2):
            f = starts[w, arm] + FINGER_Q
            joint_q[f:f + 2] = 0.0 if finger_q is None else finger_q[w][arm]
            joint_target[f:f + 2] = 0.0 if finger_prev is None else finger_prev[w][arm]
    target = wp.array(np.asarray(tcp, np.float32), dtype=wp.vec3, device=dev)
    joint_target_q = wp.array(joint_target, dtype=wp.float32, device=dev)
    apply_actions(
        actions=wp.array(np.asarray(actions, np.float32), dtype=wp.float32, device=dev),
        tcp_pose=wp.array(pose, dtype=wp.transform, device=dev),
        inputs=action_inputs(rule=action_rule(action, control_dt=control_dt), layout=table_layout(SceneConfig()),
                             table_gap=wp.full(n, gap, dtype=wp.float32, device=dev),
                             tcp_vel=wp.zeros((n, 2), dtype=wp.vec3, device=dev),
                             arm_q_start=wp.array(starts, dtype=wp.int32, device=dev)),
        joint_q=wp.array(joint_q, dtype=wp.float32, device=dev), tcp_target=target, joint_target_q=joint_target_q)
    q = joint_target_q.numpy()
    fingers = np.array([[q[starts[w, arm] + FINGER_Q: starts[w, arm] + FINGER_Q + 2] for arm in range(2)] for w in range(n)])
    return target.numpy(), fingers


def test_max_tcp_speed_and_a_non_default_workspace_box_by_hand():
    """max_tcp_speed 0.5 m/s at a 0.1 s control step: a full action moves the target 5 cm. Box
    (arm-local, towards the gap / along the table / up): x (-0.1, 0.2), y (-0.05, 0.15), z (0.1, 0.25):
    arm 0 (negative x, facing +x): world x in [-0.45, -0.15], y in [-0.05, 0.15]; arm 1 (mirrored):
    x in [0.15, 0.45], y in [-0.15, 0.05]; z in [0.5, 0.65] for both."""
    cfg = ActionConfig(max_tcp_speed=0.5, workspace_x=(-0.1, 0.2), workspace_y=(-0.05, 0.15), workspace_z=(0.1, 0.25))
    z = TABLE_TOP + 0.15
    tcp = [[[-CENTRE_X, 0.0, z], [CENTRE_X, 0.0, z]],  # world 0: inside, small actions
           [[-0.17, 0.14, 0.64], [0.44, 0.04, 0.64]],  # world 1: near the upper bounds, full + actions
           [[-0.43, -0.04, 0.51], [0.16, -0.14, 0.51]]]  # world 2: near the lower bounds, full - actions
    actions = [[0.6, -0.4, 0.2, 0, -0.2, 0.8, -1.0, 0], [1, 1, 1, 0, 1, 1, 1, 0], [-1, -1, -1, 0, -1, -1, -1, 0]]
    got, _ = run_action_kernel(cfg, actions, tcp)
    expected = [[[-CENTRE_X + 0.03, -0.02, z + 0.01], [CENTRE_X - 0.01, 0.04, z - 0.05]],
                [[-0.15, 0.15, 0.65], [0.45, 0.05, 0.65]],  # raw (-0.12, 0.19, 0.69), (0.49, 0.09, 0.69): clipped
                [[-0.45, -0.05, 0.50], [0.15, -0.15, 0.50]]]  # raw (-0.48, -0.09, 0.46), (0.11, -0.19, 0.46)
    np.testing.assert_allclose(got, expected, atol=1e-6)


def test_finger_step_and_finger_lead_act_apart():
    """finger_step 4 mm, finger_lead 2 cm (incremental): target = clamp(clamp(prev, q - lead, q + lead)
    + a step, 0, travel), per (world, arm) with (action, prev, measured q):
    (1, 0, 0.03) -> 0.01 + 0.004; (-0.5, 0.035, 0.02) -> 0.035 - 0.002; (0, 0.005, 0.03) -> 0.01;
    (1, 0.039, 0.039) -> travel. (Swapped, step 2 cm / lead 4 mm: 0.04, 0.024, 0.026, 0.04.)"""
    cfg = ActionConfig(finger_step=0.004, finger_lead=0.02)
    actions = [[0, 0, 0, 1.0, 0, 0, 0, -0.5], [0, 0, 0, 0.0, 0, 0, 0, 1.0]]
    tcp = [[[-CENTRE_X, 0.0, 0.55], [CENTRE_X, 0.0, 0.55]]] * 2
    _, fingers = run_action_kernel(cfg, actions, tcp, finger_q=[[0.03, 0.02], [0.03, 0.039]],
                                   finger_prev=[[0.0, 0.035], [0.005, 0.039]])
    expected = [[0.014, 0.033], [0.01, FINGER_TRAVEL]]
    np.testing.assert_allclose(fingers, np.repeat(np.array(expected)[..., None], 2, -1), atol=1e-6)


def test_absolute_finger_mode_maps_the_action_to_the_opening_by_hand():
    """Absolute: -1 closed, 0 half, +1 fully open, whatever the previous target and the measured fingers."""
    actions = [[0, 0, 0, -1.0, 0, 0, 0, 0.0], [0, 0, 0, 0.5, 0, 0, 0, 1.0]]
    tcp = [[[-CENTRE_X, 0.0, 0.55], [CENTRE_X, 0.0, 0.55]]] * 2
    _, fingers = run_action_kernel(ActionConfig(finger_mode="absolute"), actions, tcp,
                                   finger_q=[[0.03, 0.01], [0.0, 0.02]], finger_prev=[[0.03, 0.0], [0.04, 0.01]])
    expected = np.array([[0.0, 0.5], [0.75, 1.0]]) * FINGER_TRAVEL
    np.testing.assert_allclose(fingers, np.repeat(expected[..., None], 2, -1), atol=1e-6)


def test_substep_smoothing_0p7_gives_its_own_closed_form():
    """substep_ik with substep_smoothing 0.7: after k substeps the target is c + (hand - c) 0.3^k
    (tests/test_substep_ik.py checks the default 0.4 the same way), one control step, 2 CPU worlds."""
    from bimanual_newton import make_env

    w = 0.7
    cfg = EnvConfig(action=ActionConfig(substep_ik=True, substep_smoothing=w),
                    task=TaskConfig(start_pose="ready", start_in_hand_prob=0.0, early_end_start=1000),
                    curriculum=CurriculumConfig.fixed(gap=0.30, objects=1, opposite=0.0), seed=1)
    env = make_env(2, "cpu", cfg)
    env.reset()
    seen = []
    solve = env._substep_ik

    def recording_solve():
        solve()
        seen.append(env.substep_target.numpy().copy())

    env._substep_ik = recording_solve
    tcp0 = env.ik.tcp_pose.numpy()[..., :3].copy()
    action = torch.zeros(2, 8)
    action[:, 0] = action[:, 4] = 1.0
    env.step(action)
    command = env.episode.tcp_target.numpy().copy()
    k = np.arange(1, env.sim.config.substeps + 1)[:, None, None, None]
    expected = command + (tcp0 - command) * (1.0 - w) ** k
    np.testing.assert_allclose(np.stack(seen), expected, atol=1e-5)
    assert np.abs(command - tcp0).max() > 0.05


# --- TrainConfig: tiny toy runs -------------------------------------------------------------
def yaml_flow(options: dict) -> str:
    """``options`` as a YAML flow mapping (1e-07 written as 1.0e-07: YAML 1.1 reads the former as a string)."""
    import yaml

    return yaml.safe_dump(options, default_flow_style=True).strip()


def toy_runner(tmp_path, iterations: int, name: str = "run", **train):
    """8 toy worlds, a width-16 network, batch 32; ``train`` options written into the run's YAML."""
    options = {"warmup_steps": 2, "update_ramp": 0, "log_every": 50, "updates_per_iteration": 1, **train}
    yaml = tmp_path / f"{name}.yaml"
    yaml.write_text("network: {width: 16, heads: 2, layers: 1, feedforward: 16, head_hidden: 16}\n"
                    "sac: {batch_size: 32}\nreplay: {capacity: 4096}\n"
                    f"train: {yaml_flow(options)}\ntoy: {{scene: {{max_objects: 2}}}}\n")
    args = parse_args(["--env", "toy", "--device", "cpu", "--num-envs", "8", "--max-iterations", str(iterations),
                           "--log-dir", str(tmp_path / name), "--config", str(yaml)])
    return build_runner(load_config(args))


def count_calls(obj, name: str) -> list:
    calls, original = [], getattr(obj, name)

    def wrapped(*args, **kwargs):
        calls.append(args)
        return original(*args, **kwargs)

    setattr(obj, name, wrapped)
    return calls


def test_steps_per_iteration_2_steps_every_world_twice_per_iteration(tmp_path):
    """3 iterations x 2 env steps x 8 worlds; warmup 2 rows: the first iteration's two steps already
    allow its update, so every iteration learns once (with one step per iteration: 2 updates)."""
    runner = toy_runner(tmp_path, 3, steps_per_iteration=2)
    steps = count_calls(runner.env, "step")
    runner.run()
    assert len(steps) == 6 and runner.replay.added == 6 and runner.env_steps == 3 * 2 * 8
    assert runner.iteration == 3 and runner.agent.updates == 3
    # The replay ratio counts both steps: 32 x 1 / (8 x 2) = 2.
    assert runner.schedule.replay_ratio == 2.0


@pytest.mark.parametrize("minutes, saves", [(1e-7, 3 + 1), (0.0, 1)])
def test_checkpoint_minutes_saves_during_the_run(tmp_path, minutes, saves):
    """1e-7 minutes (6 us) is past after every iteration: 3 periodic checkpoints and the final one;
    0 turns the periodic ones off (the default 10 minutes would too, in a run this short)."""
    runner = toy_runner(tmp_path, 3, checkpoint_minutes=minutes)
    calls = count_calls(runner, "save")
    runner.run()
    assert len(calls) == saves and all(args == () for args in calls)


def test_torch_threads_sets_the_process_thread_count_and_0_leaves_it(tmp_path):
    before = torch.get_num_threads()
    try:
        toy_runner(tmp_path, 1, torch_threads=2)
        assert torch.get_num_threads() == 2
        torch.set_num_threads(3)
        toy_runner(tmp_path, 1, name="zero", torch_threads=0)
        assert torch.get_num_threads() == 3, "0: torch's own count is left alone"
        toy_runner(tmp_path, 1, name="one")
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_max_minutes_stops_a_run_without_an_iteration_limit(tmp_path):
    """0.002 minutes = 0.12 s of training and no iteration limit: the run stops on its own (a guard
    raises after 300 env steps instead of hanging when the limit is ignored)."""
    runner = toy_runner(tmp_path, 0, max_minutes=0.002, warmup_steps=1000)  # no updates: cheap iterations
    step = runner.env.step

    def guarded(action):
        if runner.iteration >= 300:
            raise RuntimeError("max_minutes did not stop the run")
        return step(action)

    runner.env.step = guarded
    runner.run()
    assert 1 <= runner.iteration < 300 and 0.12 <= runner.train_seconds < 5.0


def test_log_every_3_logs_at_iterations_3_and_6_and_at_the_end(tmp_path):
    runner = toy_runner(tmp_path, 7, log_every=3)
    runner.run()
    lines = [json.loads(line) for line in open(tmp_path / "run" / "metrics.jsonl")]
    assert [d["env_steps"] for d in lines] == [3 * 8, 6 * 8, 7 * 8]


def test_eval_opposite_fixes_the_opposite_goal_probability_of_the_evaluation(tmp_path, monkeypatch):
    from train.evaluation import periodic

    runner = toy_runner(tmp_path, 1, eval_opposite=0.3)
    curriculum = runner.env.curriculum.clone()
    assert float(curriculum[1]) != pytest.approx(0.3)
    seen = {}
    original = periodic.first_episodes

    def first_episodes(env, policy, check_every):
        seen["curriculum"] = env.curriculum.tolist()
        return original(env, policy, check_every)

    monkeypatch.setattr(periodic, "first_episodes", first_episodes)
    runner.evaluation.evaluate()
    assert seen["curriculum"] == pytest.approx([float(curriculum[0]), 0.3, float(curriculum[2])])
    assert torch.equal(runner.env.curriculum, curriculum), "the training curricula come back"


@pytest.mark.parametrize("refresh, collections", [(2, 1 + 2), (0, 1)])
def test_demo_refresh_collects_the_demos_again_every_k_iterations(tmp_path, refresh, collections):
    """5 iterations, demos 16 (two steps of 8 worlds, less than the toy's 25-step time limit, so each
    collection runs 25 steps): collected before training and, with demo_refresh 2, again after
    iterations 2 and 4."""
    from train.demos import demo_collection_steps

    runner = toy_runner(tmp_path, 5, demos=16, demo_refresh=refresh)
    calls = count_calls(runner, "collect_demos")
    runner.run()
    assert len(calls) == collections
    assert demo_collection_steps(16, runner.env) == runner.env.max_episode_length == 25
    assert runner.demos.added == 25 * collections
