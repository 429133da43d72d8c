"""The reference's action rules on the real env: an incremental gripper and targets re-issued
from the hand every step.

- A zero finger action keeps a block in the hand (physics: the block stays at the TCP for 2 s),
  where the old absolute rule (0 = a 4 cm opening) drops it.
- The first full-action step commands a TCP target the whole 0.2 m from the hand (no filter
  memory across steps), where the old filter (0.5) asked for 0.1 m.
- Under the ramp arm drive, a hand sent down at full speed stops on the workspace floor.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from bimanual_newton import ActionConfig, CurriculumConfig, EnvConfig, TaskConfig, make_env

from scenes.config import PandaConfig, SceneConfig
from scenes.layout import END_REASONS, FINGER_Q

from .env_access import read

HOLD_STEPS = 20


def held_block_env(action: ActionConfig):
    task = replace(TaskConfig(), start_in_hand_prob=1.0, start_second_in_hand_prob=0.0, steps_per_object=1000,
                   idle_steps=1000)
    cfg = EnvConfig(task=task, action=action, seed=11,
                    curriculum=CurriculumConfig.fixed(gap=0.3, objects=1, opposite=0.2, objects_final=1.0))
    return make_env(2, device="cpu", config=cfg)


@pytest.mark.parametrize("finger_mode", ["incremental", "absolute"])
def test_a_zero_finger_action_keeps_a_held_block_for_20_steps(finger_mode):
    """Block 0 starts in a hand; the finger actions are zero for 20 steps (2 s) while both hands
    rise for the first 5 steps and then stay still. Incremental: the holding fingers' targets stay
    a lead inside the block (they squeeze) and the block is still between the pads, lifted off the
    table. Absolute: zero is a 4 cm opening, the block's own width: no squeeze is left, so holding
    is down to luck (the block slipped out in some worlds when this was written)."""
    env = held_block_env(ActionConfig(finger_mode=finger_mode))
    obs = env.reset()
    arm = (obs.objects[:, 0, 0] > 0).long()  # the holding arm: arm 0 at negative x
    tcp = obs.robot[torch.arange(2), arm, :3]
    assert ((obs.objects[:, 0, :3] - tcp).norm(dim=-1) < 0.1).all(), "block 0 starts in a hand"
    rise = torch.zeros(2, 8)
    rise[:, [2, 6]] = 0.5  # dz of both arms; the finger actions (3, 7) stay zero
    for k in range(HOLD_STEPS):
        obs, _, terminated, truncated, _ = env.step(rise if k < 5 else torch.zeros(2, 8))
        assert not (terminated | truncated).any()
    block = obs.objects[:, 0, :3]
    tcp = obs.robot[torch.arange(2), arm, :3]
    assert (tcp[:, 2] > 0.15).all(), tcp  # scene frame: z above the table top
    held = ((block - tcp).norm(dim=-1) < 0.1) & (block[:, 2] > 0.1)
    finger = env.sim.scene.indices.arm_q_start.numpy()[np.arange(2), arm.numpy()] + FINGER_Q
    squeeze = env.sim.state_0.joint_q.numpy()[finger] - env.sim.control.joint_target_q.numpy()[finger]
    if finger_mode == "incremental":
        assert held.all(), (block, tcp)
        np.testing.assert_allclose(squeeze, ActionConfig().finger_lead, atol=2e-3)
    else:
        assert (np.abs(squeeze) < 2e-3).all(), squeeze


@pytest.mark.parametrize("target_filter, expected", [(1.0, 0.2), (0.5, 0.1)])
def test_the_first_full_action_commands_a_target_0p2m_from_the_hand(target_filter, expected):
    """From rest, a full action towards the gap for both arms: the step's TCP target lies
    max_tcp_speed x control period = 0.2 m from where the hand was (0.1 m with the old filter)."""
    cfg = EnvConfig(action=ActionConfig(target_filter=target_filter), seed=3,
                    task=replace(TaskConfig(), start_pose="ready", start_in_hand_prob=0.0))
    env = make_env(2, device="cpu", config=cfg)
    env.reset()
    hand = env.ik.tcp_pose.numpy()[..., :3].copy()
    actions = torch.zeros(2, 8)
    actions[:, 0] = 1.0  # arm 0 towards +x (the gap)
    actions[:, 4] = -1.0  # arm 1 towards -x
    env.step(actions)
    target = read(env, "tcp_target")
    step = np.linalg.norm(target - hand, axis=-1)
    np.testing.assert_allclose(step, expected, atol=1e-4)


@pytest.mark.parametrize("brake_decel, hits", [(ActionConfig().ramp_brake_decel, False), (100.0, True)])
def test_a_full_down_action_under_the_ramp_drive_never_puts_a_pad_on_the_table(brake_decel, hits):
    """Ramp arm drive, ready pose, both hands driven down at full action for 15 steps (ends checked
    from step 1). With the braking margin the hands settle on the 0.02 m workspace floor and no
    episode ends; without it (a 100 m/s^2 margin is ~0) they arrive at speed, overshoot to ~0.016 m
    and every world ends with "pad hit table"."""
    cfg = EnvConfig(scene=SceneConfig(panda=PandaConfig(arm_drive="ramp")), seed=1,
                    action=ActionConfig(ramp_brake_decel=brake_decel),
                    task=replace(TaskConfig(), start_pose="ready", start_in_hand_prob=0.0, early_end_start=0,
                                 steps_per_object=1000, idle_steps=1000))
    env = make_env(2, device="cpu", config=cfg)
    env.reset()
    down = torch.zeros(2, 8)
    down[:, [2, 6]] = -1.0
    ended = np.zeros(2, bool)
    for _ in range(15):
        _, _, _, truncated, info = env.step(down)
        ended |= (info["end_reason"] == END_REASONS.index("pad hit table")).numpy()
    assert ended.tolist() == [hits, hits]
