"""TCP step response in free space (issue 10 item 5): full actions along x, y and -z for 3 control
steps, then none. Guards what the arm meets today: no overshoot past 1 cm, joint speeds within the
datasheet, and at least 3 cm per full-action step on every axis (0.15 m, the issue's target, is
not reached: benchmarks/RESULTS.md, "Fast arm")."""

from __future__ import annotations

import numpy as np
import torch

import scenes.panda as panda
from bimanual_newton import CurriculumConfig, EnvConfig, TaskConfig, make_env
from bimanual_newton.spaces import TCP_POS


def test_full_action_step_response_has_no_overshoot_and_keeps_joint_speeds_within_limits():
    cfg = EnvConfig(task=TaskConfig(steps_per_object=1000, idle_steps=1000, start_pose="ready", start_in_hand_prob=0.0),
                    curriculum=CurriculumConfig(mode="fixed", objects_initial=1.0, objects_final=1.0))
    env = make_env(3, device="cpu", config=cfg)
    obs = env.reset()
    axes = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])  # world w moves along axis w
    mirror = np.array([-1.0, -1.0, 1.0])  # arm 1 moves as arm 0's mirror image
    dofs = env.sim.scene.indices.arm_dof_start.numpy()[..., None] + np.arange(7)
    limit = np.array(panda.JOINT_VELOCITY_LIMIT)
    path, peak_speed = [obs.robot[..., TCP_POS].numpy().copy()], 0.0
    for i in range(8):
        a = np.zeros((3, 2, 4), np.float32)
        if i < 3:
            a[:, 0, :3], a[:, 1, :3] = axes, axes * mirror
        obs, *_ = env.step(torch.from_numpy(a.reshape(3, 8)))
        path.append(obs.robot[..., TCP_POS].numpy().copy())
        peak_speed = max(peak_speed, float((np.abs(env.sim.state_0.joint_qd.numpy()[dofs]) / limit).max()))
    path = np.array(path)  # (9, world, arm, 3)
    for w in range(3):
        for arm, sign in ((0, 1.0), (1, mirror)):
            along = (path[:, w, arm] - path[0, w, arm]) @ (axes[w] * sign)
            steps = np.diff(along)
            assert (steps[:3] >= 0.03).all(), (w, arm, steps)
            assert along.max() - along[-1] <= 0.01, (w, arm, along)  # overshoot at the end of the move
            assert abs(steps[-1]) < 0.002, (w, arm, steps)  # it has come to rest
    assert peak_speed <= 1.0, peak_speed
