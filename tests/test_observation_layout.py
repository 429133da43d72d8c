"""The env's own observation buffers against an independent reading of the state.

Expected values come from the simulator's joint coordinates and the datasheet DH forward
kinematics in NumPy (``tests.test_panda.numpy_tcp``), not from the observation kernel, and the
layout is written out here: ``policy`` = robot (2 x 7) | objects (K x 7) | desired goals (K x 3);
``tokens[k]`` = robot (14) | object k (7) | goal k (3); per arm [tcp position, tcp velocity, finger
opening]; per object [position, quaternion x y z w with w >= 0]; positions in the scene frame
(origin on the table tops' plane, midway between the tables); parked slots all zero.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bimanual_newton import CurriculumConfig, EnvConfig, TaskConfig, make_env
from scenes.spaces import ACTION_DIM

from .env_access import read, write
from .test_panda import _pose_matrix, numpy_tcp

N = 2
OBJECTS = 3
K = 8  # SceneConfig.max_objects (default): slots 3..7 parked


def config(hide_partner_arm: bool) -> EnvConfig:
    return EnvConfig(
        task=TaskConfig(steps_per_object=1000, idle_steps=1000, hide_partner_arm=hide_partner_arm),
        curriculum=CurriculumConfig(mode="fixed", objects_initial=float(OBJECTS), objects_final=float(OBJECTS)),
        seed=4,
    )


def numpy_tcp_positions(env) -> np.ndarray:
    """(N, 2, 3) TCP positions (world frame) by NumPy DH from the joint angles and base poses."""
    idx = env.sim.scene.indices
    q = env.sim.state_0.joint_q.numpy().astype(np.float64)
    bases = env.sim.model.joint_X_p.numpy()[idx.arm_root_joint.numpy()]
    starts = idx.arm_q_start.numpy()
    return np.array([[numpy_tcp(_pose_matrix(bases[w, a]), q[starts[w, a]:starts[w, a] + 7])[:3, 3]
                      for a in range(2)] for w in range(N)])


@pytest.mark.parametrize("hide_partner_arm", [False, True])
def test_observation_buffers_read_the_state(hide_partner_arm):
    env = make_env(N, device="cpu", config=config(hide_partner_arm))
    env.reset()
    top = env.config.scene.table_top
    origin = np.array([0.0, 0.0, top])
    dt = env.sim.config.control_dt
    idx = env.sim.scene.indices
    assert env.max_objects == K

    gen = torch.Generator().manual_seed(1)
    tcp_before = numpy_tcp_positions(env)
    env.step(torch.rand(N, ACTION_DIM, generator=gen) * 2 - 1)
    tcp_after = numpy_tcp_positions(env)
    assert np.abs(tcp_after - tcp_before).max() > 0.01, "the hands should have moved"

    # Goals of our own (any point will do), and one block's quaternion stored with w < 0.
    rng = np.random.default_rng(2)
    goals = read(env, "goals")
    goals[:, :OBJECTS] = rng.uniform([-0.6, -0.3, top], [0.6, 0.3, top + 0.3], size=(N, OBJECTS, 3))
    write(env, "goals", goals)
    q = env.sim.state_0.joint_q.numpy()
    flip = idx.object_q_start.numpy()[1, 2] + np.arange(3, 7)
    q[flip] = -np.abs(q[flip])  # a rotation stored with w < 0 (a yaw-0 or yaw-pi block: |qz| or |qw| is 1)
    env.sim.state_0.joint_q.assign(q)
    obs = env.refresh_observations()

    # Independent reading.
    q = env.sim.state_0.joint_q.numpy().astype(np.float64)
    arm_start, obj_start = idx.arm_q_start.numpy(), idx.object_q_start.numpy()
    robot = np.zeros((N, 2, 7))
    robot[..., 0:3] = tcp_after - origin
    robot[..., 3:6] = (tcp_after - tcp_before) / dt
    robot[..., 6] = q[arm_start + 7] + q[arm_start + 8]  # both fingers' travel = the opening
    if hide_partner_arm:
        robot[:, 1] = 0.0
    objects = np.zeros((N, K, 7))
    desired = np.zeros((N, K, 3))
    for w in range(N):
        for k in range(OBJECTS):
            pose = q[obj_start[w, k] + np.arange(7)]
            quat = pose[3:] if pose[6] >= 0 else -pose[3:]
            objects[w, k] = [*(pose[:3] - origin), *quat]
            desired[w, k] = goals[w, k] - origin
    assert q[flip][3] < 0 and objects[1, 2, 6] > 0

    got = {name: t.numpy() for name, t in obs.as_dict().items()}
    np.testing.assert_allclose(got["robot"][..., 0:3], robot[..., 0:3], atol=2e-5)
    np.testing.assert_allclose(got["robot"][..., 3:6], robot[..., 3:6], atol=5e-4)  # 2e-5 m / 0.1 s
    np.testing.assert_allclose(got["robot"][..., 6], robot[..., 6], atol=1e-6)
    np.testing.assert_allclose(got["objects"], objects, atol=1e-6)
    np.testing.assert_allclose(got["achieved_goal"], objects[..., :3], atol=1e-6)
    np.testing.assert_allclose(got["desired_goal"], desired, atol=1e-6)
    assert got["object_mask"].tolist() == [[1.0] * OBJECTS + [0.0] * (K - OBJECTS)] * N

    # The flat and the token layout, built here from the independent reading.
    policy = np.concatenate([robot.reshape(N, 14), objects.reshape(N, 7 * K), desired.reshape(N, 3 * K)], axis=1)
    tokens = np.concatenate([np.repeat(robot.reshape(N, 1, 14), K, axis=1), objects, desired], axis=2)
    assert got["policy"].shape == (N, 14 + 10 * K) and got["tokens"].shape == (N, K, 24)
    np.testing.assert_allclose(got["policy"], policy, atol=5e-4)
    np.testing.assert_allclose(got["tokens"], tokens, atol=5e-4)
    # Velocities aside, the three copies agree exactly: one reading, three layouts.
    assert np.array_equal(got["policy"][:, :14], got["robot"].reshape(N, 14))
    assert np.array_equal(got["tokens"][:, :, :14], np.repeat(got["robot"].reshape(N, 1, 14), K, axis=1))
    if hide_partner_arm:
        assert (got["robot"][:, 1] == 0).all() and (got["policy"][:, 7:14] == 0).all()
        assert (np.abs(got["robot"][:, 0, :3]) > 1e-3).any()  # arm 0 stays visible
