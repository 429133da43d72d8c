"""The reference's smoothing inside a control step (``ActionConfig.substep_ik``):
the substep targets follow the closed form of the 0.4-per-substep filter from the hand to the
command, the arm tracks a full action faster than with one IK per step, and stays within the
Panda's datasheet joint speeds over every step. Four CPU worlds from the ready pose."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bimanual_newton import ActionConfig, CurriculumConfig, EnvConfig, TaskConfig, make_env
from scenes.config import PandaConfig, SceneConfig
from scenes.panda import JOINT_VELOCITY_LIMIT
from scenes.spaces import ACTION_DIM

N, STEPS = 4, 3


def config(substep_ik: bool) -> EnvConfig:
    return EnvConfig(action=ActionConfig(substep_ik=substep_ik),
                     task=TaskConfig(start_pose="ready", start_in_hand_prob=0.0, early_end_start=1000),
                     curriculum=CurriculumConfig.fixed(gap=0.30, objects=1, opposite=0.0), seed=1)


def full_action(axis: int, sign: float = 1.0) -> torch.Tensor:
    action = torch.zeros(N, ACTION_DIM)
    action[:, axis] = action[:, 4 + axis] = sign
    return action


@pytest.fixture(scope="module")
def rollouts():
    """Per mode and step: TCP before and after, the command, the substep target, joints before and after."""
    out = {}
    for mode in (False, True):
        env = make_env(N, "cpu", config(mode))
        env.reset()
        starts = env.sim.scene.indices.arm_q_start.numpy()[..., None] + np.arange(7)
        rows, seen = [], []
        if mode:  # record every substep's target (the CPU env launches the substeps one by one)
            solve = env._substep_ik

            def recording_solve():
                solve()
                seen.append(env.substep_target.numpy().copy())

            env._substep_ik = recording_solve
        for _ in range(STEPS):
            seen.clear()
            tcp0 = env.ik.tcp_pose.numpy()[..., :3].copy()
            q0 = env.sim.state_0.joint_q.numpy()[starts].copy()
            env.step(full_action(0))
            rows.append(dict(tcp0=tcp0, tcp1=env.ik.tcp_pose.numpy()[..., :3].copy(),
                             command=env.episode.tcp_target.numpy().copy(),
                             targets=np.stack(seen) if seen else None,
                             q0=q0, q1=env.sim.state_0.joint_q.numpy()[starts].copy()))
        out[mode] = (rows, env.sim.config)
    return out


def test_substep_targets_follow_the_filter_from_the_hand_to_the_command(rollouts):
    rows, sim = rollouts[True]
    w = ActionConfig().substep_smoothing
    k = np.arange(1, sim.substeps + 1)[:, None, None, None]
    for t, r in enumerate(rows):
        # x_k = c + (hand - c)(1 - w)^k after k substeps of x <- x + w (c - x) from x_0 = hand.
        expected = r["command"] + (r["tcp0"] - r["command"]) * (1.0 - w) ** k
        assert r["targets"].shape == expected.shape  # one target per substep
        np.testing.assert_allclose(r["targets"], expected, atol=1e-5, err_msg=f"step {t}")
        assert np.abs(r["command"] - r["tcp0"]).max() > 0.05  # a real command: the hand had far to go


def test_the_arm_tracks_faster_and_stays_within_the_datasheet_joint_speeds(rollouts):
    moved = {mode: np.mean([np.abs(r["tcp1"] - r["tcp0"])[..., 0].mean() for r in rows[1:]])
             for mode, (rows, _) in rollouts.items()}
    assert moved[True] > 1.15 * moved[False], moved  # measured 0.088 vs 0.066 m per step
    limit = np.asarray(JOINT_VELOCITY_LIMIT)
    rows, sim = rollouts[True]
    for t, r in enumerate(rows):
        mean_speed = np.abs(r["q1"] - r["q0"]) / sim.control_dt  # (N, 2, 7) over the step [rad/s]
        assert (mean_speed <= 1.02 * limit).all(), f"step {t}: {(mean_speed / limit).max():.2f} of the limit"


def test_substep_ik_needs_the_step_drive():
    with pytest.raises(ValueError, match="ActionConfig.substep_ik needs PandaConfig.arm_drive 'step', got 'ramp'"):
        EnvConfig(action=ActionConfig(substep_ik=True), scene=SceneConfig(panda=PandaConfig(arm_drive="ramp")))
    with pytest.raises(ValueError, match="ActionConfig.substep_smoothing"):
        ActionConfig(substep_smoothing=0.0)
