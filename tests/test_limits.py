"""Limits against numbers written out here: the Panda's joint and velocity limits (Franka datasheet)
in the model, the solver and the IK; the IK's speed limit scales a joint step as a whole; actions
outside [-1, 1] act as their clipped values.
"""

from __future__ import annotations

from types import SimpleNamespace

import mujoco
import numpy as np
import pytest
import torch
import warp as wp

from bimanual_newton import ActionConfig, EnvConfig, TaskConfig, make_env
from bimanual_newton.arm_ik import ArmIK
from bimanual_newton.config import SimConfig

from .env_access import read
from .helpers import down_targets

# Franka datasheet (Panda, joints 1-7): position limits [rad] and velocity limits [rad/s].
DATASHEET_LOWER = (-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973)
DATASHEET_UPPER = (2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973)
DATASHEET_VELOCITY = (2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100)
FINGER_TRAVEL = 0.04
"""Franka Hand: 0-0.04 m per finger."""
CONTROL_DT = 0.1
"""Default control period: 20 substeps of 5 ms."""


def test_model_and_solver_limits_are_the_datasheet(cpu_sim_2):
    """Newton's model (per dof) and the MuJoCo model the solver steps (per world, per joint by name)."""
    sim = cpu_sim_2
    model, idx = sim.model, sim.scene.indices
    lower, upper = model.joint_limit_lower.numpy(), model.joint_limit_upper.numpy()
    velocity = model.joint_velocity_limit.numpy()
    for start in idx.arm_dof_start.numpy().ravel():
        arm = slice(start, start + 7)
        np.testing.assert_allclose(lower[arm], DATASHEET_LOWER, atol=1e-6)
        np.testing.assert_allclose(upper[arm], DATASHEET_UPPER, atol=1e-6)
        np.testing.assert_allclose(velocity[arm], DATASHEET_VELOCITY, atol=1e-6)
        np.testing.assert_allclose(lower[start + 7:start + 9], 0.0, atol=1e-9)
        np.testing.assert_allclose(upper[start + 7:start + 9], FINGER_TRAVEL, atol=1e-6)

    mj = sim.solver.mj_model
    ranges = sim.solver.mjw_model.jnt_range.numpy()  # (worlds, joints, 2)
    assert ranges.shape[0] == sim.num_worlds
    for arm in range(2):
        for i in range(7):
            j = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, f"arm{arm}_joint{i + 1}")
            assert j >= 0 and mj.jnt_limited[j]
            np.testing.assert_allclose(ranges[:, j], [[DATASHEET_LOWER[i], DATASHEET_UPPER[i]]] * sim.num_worlds, atol=1e-6)


@pytest.fixture(scope="module")
def kinematics(cpu_scene_2):
    """What ArmIK needs of a simulation, without a solver: the model's state at the ready pose."""
    model = cpu_scene_2.model
    return SimpleNamespace(scene=cpu_scene_2, model=model, device=model.device, num_worlds=cpu_scene_2.indices.num_worlds,
                           config=SimConfig(), state_0=model.state(), control=model.control())


def test_ik_limits_are_the_datasheet(kinematics):
    ik = ArmIK(kinematics)
    assert kinematics.config.control_dt == pytest.approx(CONTROL_DT)
    np.testing.assert_allclose(ik.joint_lower.numpy(), DATASHEET_LOWER, atol=1e-6)
    np.testing.assert_allclose(ik.joint_upper.numpy(), DATASHEET_UPPER, atol=1e-6)
    np.testing.assert_allclose(ik.max_joint_step.numpy(), np.array(DATASHEET_VELOCITY) * CONTROL_DT, atol=1e-6)


def test_ik_speed_limit_scales_the_whole_joint_step(kinematics):
    """TCP targets 30-40 cm away: unlimited, the IK's joint step dq_free exceeds the velocity limit
    (datasheet v x 0.1 s); limited, it must be dq_free / r with r = max_i |dq_free_i| / (v_i dt):
    the same direction, the binding joint exactly at its limit, no joint over."""
    sim = kinematics
    idx = sim.scene.indices
    starts = idx.arm_q_start.numpy()
    arm = starts[..., None] + np.arange(7)
    ik = ArmIK(sim)
    free = ArmIK(SimpleNamespace(**{**vars(sim), "config": SimpleNamespace(control_dt=1.0e4)}))  # no speed limit
    tcp = ik.forward().numpy()[..., :3]
    offsets = np.array([[[0.30, 0.10, -0.15], [-0.25, -0.20, -0.10]], [[0.0, 0.30, -0.20], [0.15, 0.0, -0.30]]])
    target = wp.array((tcp + offsets).astype(np.float32), dtype=wp.vec3, device=sim.device)
    rot = down_targets(sim)
    q0 = sim.state_0.joint_q.numpy()[arm].astype(np.float64)

    free.solve(target, rot)
    dq_free = sim.control.joint_target_q.numpy()[arm] - q0
    ik.solve(target, rot)
    dq = sim.control.joint_target_q.numpy()[arm] - q0

    limit = np.array(DATASHEET_VELOCITY) * CONTROL_DT
    lower, upper = np.array(DATASHEET_LOWER), np.array(DATASHEET_UPPER)
    q_free = q0 + dq_free
    assert ((q_free > lower + 0.05) & (q_free < upper - 0.05)).all(), "the position limits must not interfere"
    ratio = np.abs(dq_free / limit).max(axis=-1)  # (N, 2)
    assert (ratio > 1.5).all(), ratio
    np.testing.assert_allclose(dq, dq_free / ratio[..., None], atol=2e-6)
    assert (np.abs(dq) <= limit + 1e-6).all()
    binding = np.abs(dq_free / limit).argmax(axis=-1)
    np.testing.assert_allclose(np.take_along_axis(np.abs(dq), binding[..., None], -1)[..., 0], limit[binding], atol=1e-6)


def test_out_of_range_actions_move_exactly_like_their_clipped_values():
    """Two envs alike: one gets actions of magnitude 5 (and -7, 3), the other the same clipped to
    [-1, 1]. After two steps both are bit-identical (TCP targets, joint targets, state, observations).
    The clipped actions themselves are not clipped again by the workspace (first step: target =
    TCP + filter x 0.2 m x a; the ready pose and a 0.5 filter keep those targets inside the workspace
    box), so a missing clip would show."""
    cfg = EnvConfig(task=TaskConfig(steps_per_object=1000, idle_steps=1000, start_pose="ready"),
                    action=ActionConfig(target_filter=0.5), seed=2)
    a, b = make_env(2, device="cpu", config=cfg), make_env(2, device="cpu", config=cfg)
    a.reset()
    b.reset()
    big = torch.tensor([[5.0, -7.0, -5.0, 3.0, -5.0, 5.0, -3.0, -9.0], [-5.0, 5.0, -6.0, -5.0, 7.0, -5.0, -5.0, 4.0]])
    clipped = big.clamp(-1.0, 1.0)
    tcp0 = b.ik.tcp_pose.numpy()[..., :3].copy()
    for k in range(2):
        a.step(big)
        b.step(clipped)
        if k == 0:
            step = cfg.action.max_tcp_speed * b.sim.config.control_dt * cfg.action.target_filter
            want = tcp0 + step * clipped.numpy().reshape(2, 2, 4)[..., :3]
            np.testing.assert_allclose(read(b, "tcp_target"), want, atol=1e-6)
        for name in ("tcp_target", "tcp_prev", "tcp_vel"):
            assert np.array_equal(read(a, name), read(b, name)), (k, name)
        assert np.array_equal(a.sim.control.joint_target_q.numpy(), b.sim.control.joint_target_q.numpy()), k
        assert np.array_equal(a.sim.state_0.joint_q.numpy(), b.sim.state_0.joint_q.numpy()), k
        assert np.array_equal(a.obs_buf.policy.numpy(), b.obs_buf.policy.numpy()), k
