"""TCP step response in free space: full actions along x, y and -z, then none.

Both arm drives keep the joints within the datasheet speeds, cover 5 cm in two full-action steps and
do not come back from past their stopping point by more than 1 cm. Once moving (the second step; the
first one is acceleration-limited), the "ramp" drive must reach 65 % of the kinematic ceiling: the
fastest TCP speed along the axis within the drive's joint speed cap in the ready pose (minimum-norm
joint rates of a Jacobian from an independent DH computation); the "step" drive reaches 50-60 %.
A target of 0.15 m per step lies above that ceiling along y and z (benchmarks/notebook/2026-12.md, "Fast arm").
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import scenes.panda as panda
from bimanual_newton import CurriculumConfig, EnvConfig, TaskConfig, make_env
from scenes.config import PandaConfig, SceneConfig
from scenes.scene import READY_Q
from scenes.spaces import TCP_POS

from .test_panda import _pose_matrix, numpy_tcp

AXES = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])  # world w moves arm 0 along axis w
MIRROR = np.array([-1.0, -1.0, 1.0])  # arm 1 moves as arm 0's mirror image
FULL_STEPS = 2  # a third full step down would reach the table


def kinematic_ceiling(base: np.ndarray, q: np.ndarray, direction: np.ndarray, max_rate: np.ndarray) -> float:
    """Largest TCP speed along ``direction`` (orientation held) with joint rates J^+ v within ``max_rate``."""
    tcp = numpy_tcp(base, q)
    J = np.zeros((6, 7))
    h = 1e-6
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = h
        moved = numpy_tcp(base, q + dq)
        J[:3, i] = (moved[:3, 3] - tcp[:3, 3]) / h
        dR = moved[:3, :3] @ tcp[:3, :3].T  # small rotation: skew(w h)
        J[3:, i] = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / (2 * h)
    rates = np.linalg.pinv(J) @ np.r_[direction, 0.0, 0.0, 0.0]
    return float(1.0 / np.max(np.abs(rates) / max_rate))


def step_response(arm_drive: str):
    cfg = EnvConfig(scene=SceneConfig(panda=PandaConfig(arm_drive=arm_drive)),
                    task=TaskConfig(steps_per_object=1000, idle_steps=1000, steps_after_success=1000, start_pose="ready",
                                    start_in_hand_prob=0.0, base_position_noise=0.0, base_yaw_noise=0.0),
                    curriculum=CurriculumConfig(mode="fixed", objects_initial=1.0, objects_final=1.0))
    env = make_env(3, device="cpu", config=cfg)
    obs = env.reset()
    sim = env.sim
    dofs = sim.scene.indices.arm_dof_start.numpy()[..., None] + np.arange(7)
    limit = np.array(panda.JOINT_VELOCITY_LIMIT)
    peak = []
    solver_step = sim.solver.step

    def step_and_watch(state_in, state_out, *args, **kwargs):  # joint speeds at every substep
        solver_step(state_in, state_out, *args, **kwargs)
        peak.append(float((np.abs(state_out.joint_qd.numpy()[dofs]) / limit).max()))

    sim.solver.step = step_and_watch
    path = [obs.robot[..., TCP_POS].numpy().copy()]
    for i in range(FULL_STEPS + 5):
        a = np.zeros((3, 2, 4), np.float32)
        if i < FULL_STEPS:
            a[:, 0, :3], a[:, 1, :3] = AXES, AXES * MIRROR
        obs, *_ = env.step(torch.from_numpy(a.reshape(3, 8)))
        path.append(obs.robot[..., TCP_POS].numpy().copy())
    base = _pose_matrix(sim.model.joint_X_p.numpy()[sim.scene.indices.arm_root_joint.numpy()[0, 0]])
    return np.array(path), max(peak), base, sim.max_joint_step.numpy() / sim.config.control_dt


@pytest.mark.parametrize("arm_drive", ["step", "ramp"])
def test_full_action_step_response(arm_drive):
    path, peak_speed, base, max_rate = step_response(arm_drive)
    along = np.stack([(path[:, w, 0] - path[0, w, 0]) @ AXES[w] for w in range(3)], 1)  # (steps + 1, axis)
    along_arm1 = np.stack([(path[:, w, 1] - path[0, w, 1]) @ (AXES[w] * MIRROR) for w in range(3)], 1)
    np.testing.assert_allclose(along_arm1, along, atol=2e-3)  # the mirror image moves the same
    steps = np.diff(along, axis=0)
    assert (along[FULL_STEPS] >= 0.05).all(), along  # 2 full-action steps cover at least 5 cm
    assert (along.max(0) - along[-1] <= 0.01).all(), along  # no coming back from past the stop
    assert (np.abs(steps[-1]) < 0.002).all(), steps  # at rest
    assert peak_speed <= 1.0, peak_speed
    if arm_drive == "ramp":
        ready = np.array(READY_Q[:7])
        ceiling = np.array([kinematic_ceiling(base, ready, AXES[w], max_rate) for w in range(3)]) * 0.1
        # Once moving; 0.69 of the ceiling down (z) since targets are re-issued from the hand each step.
        assert (steps[FULL_STEPS - 1] >= 0.65 * ceiling).all(), (steps[FULL_STEPS - 1], ceiling)

