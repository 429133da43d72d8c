"""The Panda model against an independent modified-DH computation, its limits and a grasp."""

from __future__ import annotations

import numpy as np
import pytest

import newton
from bimanual_newton.arm_ik import ArmIK
from bimanual_newton.sim import Simulation
from scenes.scene import READY_Q, build_scene, resting_block_poses

from .helpers import drive_tcp, tcp_positions
from .test_limits import DATASHEET_LOWER, DATASHEET_UPPER, DATASHEET_VELOCITY

# Franka datasheet, modified DH (a_{i-1}, d_i, alpha_{i-1}); flange d = 0.107, TCP 0.1034 past it,
# the hand turned -45 degrees about the flange axis. Written out here, independent of scenes.panda.
DH = [(0, 0.333, 0), (0, 0, -np.pi / 2), (0, 0.316, np.pi / 2), (0.0825, 0, np.pi / 2),
      (-0.0825, 0.384, -np.pi / 2), (0, 0, np.pi / 2), (0.088, 0, np.pi / 2)]


def _rot_x(t):
    c, s = np.cos(t), np.sin(t)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rot_z(t):
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _trans(x, y, z):
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def numpy_tcp(base: np.ndarray, q: np.ndarray) -> np.ndarray:
    """4x4 TCP pose: base @ prod_i RotX(alpha) TransX(a) RotZ(q_i) TransZ(d) @ flange @ hand."""
    T = base.copy()
    for (a, d, alpha), qi in zip(DH, q):
        T = T @ _rot_x(alpha) @ _trans(a, 0, 0) @ _rot_z(qi) @ _trans(0, 0, d)
    return T @ _trans(0, 0, 0.107) @ _rot_z(-np.pi / 4) @ _trans(0, 0, 0.1034)


def _pose_matrix(xform: np.ndarray) -> np.ndarray:
    x, y, z, w = xform[3:]
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = R, xform[:3]
    return m


def test_forward_kinematics_matches_modified_dh(cpu_scene_2):
    """Newton's FK of our model and the IK kernel's FK both match the datasheet DH within 1 mm."""
    model, idx = cpu_scene_2.model, cpu_scene_2.indices
    state = model.state()
    rng = np.random.default_rng(7)
    starts, hands = idx.arm_q_start.numpy(), idx.hand_body.numpy()
    bases = model.joint_X_p.numpy()[idx.arm_root_joint.numpy()]
    ik = ArmIK(Simulation(cpu_scene_2))
    for trial in range(6):  # 6 trials x 2 worlds x 2 arms = 24 random configurations
        q = state.joint_q.numpy()
        sample = rng.uniform(DATASHEET_LOWER, DATASHEET_UPPER, size=(*starts.shape, 7))
        q[starts[..., None] + np.arange(7)] = sample
        state.joint_q.assign(q)
        newton.eval_fk(model, state.joint_q, state.joint_qd, state)
        body_q = state.body_q.numpy()
        kernel_tcp = ik.forward(state.joint_q).numpy()
        for w in range(starts.shape[0]):
            for a in range(2):
                expected = numpy_tcp(_pose_matrix(bases[w, a]), sample[w, a])
                hand = _pose_matrix(body_q[hands[w, a]])
                newton_tcp = hand @ _trans(0, 0, 0.1034)
                assert np.abs(newton_tcp[:3, 3] - expected[:3, 3]).max() < 1e-3
                assert np.abs(newton_tcp[:3, :3] - expected[:3, :3]).max() < 1e-3
                assert np.abs(kernel_tcp[w, a, :3] - expected[:3, 3]).max() < 1e-3
                assert np.abs(_pose_matrix(kernel_tcp[w, a])[:3, :3] - expected[:3, :3]).max() < 1e-3


@pytest.fixture(scope="module")
def one_world_sim():
    return Simulation(build_scene(1, device="cpu"))


def test_joint_limits_enforced(one_world_sim):
    """Targets ramped at the velocity limits to 0.3 rad past the limits: the joints stop there.

    Arm 0 drives joints 1, 4, 5, 7 up, arm 1 drives joints 1, 5, 7 down (its elbow's lower
    limit would fold it into the table). MuJoCo limits are stiff constraints, not exact:
    the allowed violation is 5 mrad at rest and 0.06 rad in transit for the 12 N m wrist.
    """
    sim = one_world_sim
    starts = sim.scene.indices.arm_q_start.numpy()[0]
    lower, upper, vmax = np.array(DATASHEET_LOWER), np.array(DATASHEET_UPPER), np.array(DATASHEET_VELOCITY)
    goal = np.tile(np.array(READY_Q[:7]), (2, 1))
    pushed = [[0, 3, 4, 6], [0, 4, 6]]
    goal[0, pushed[0]] = upper[pushed[0]] + 0.3
    goal[1, pushed[1]] = lower[pushed[1]] - 0.3
    ramp = np.tile(np.array(READY_Q[:7]), (2, 1))
    worst = np.full((2, 7), -np.inf)
    for _ in range(25):
        ramp += np.clip(goal - ramp, -vmax * sim.config.control_dt, vmax * sim.config.control_dt)
        tq = sim.control.joint_target_q.numpy()
        tq[starts[:, None] + np.arange(7)] = ramp
        sim.control.joint_target_q.assign(tq)
        sim.step()
        q = sim.state_0.joint_q.numpy()[starts[:, None] + np.arange(7)]
        worst = np.maximum(worst, np.stack([q[0] - upper, lower - q[1]]))
    q = sim.state_0.joint_q.numpy()
    final = np.stack([q[starts[0]:starts[0] + 7] - upper, lower - q[starts[1]:starts[1] + 7]])
    for a in range(2):
        assert np.all(np.abs(final[a, pushed[a]]) < 5e-3), final[a]  # resting on the limit
        assert np.all(worst[a] < 0.06), worst[a]
    assert np.isfinite(q).all()


@pytest.mark.slow
def test_grasp_lift_and_hold_block():
    """Close the gripper on a block, lift 10 cm, hold 2 s: the block rises with the hand and stays."""
    sim = Simulation(build_scene(1, device="cpu"))
    ik = ArmIK(sim)
    cfg = sim.scene.config
    tcp0 = tcp_positions(ik)[0]
    block = resting_block_poses(cfg, 1)[0]
    block[:2] = tcp0[0, :2]  # right under arm 0's TCP, long side across the fingers' closing axis
    sim.place_blocks(block[None])
    grip_z = cfg.table_top + 0.5 * cfg.object_size[1]
    open_, closed = np.full((1, 2), 0.04), np.zeros((1, 2))
    target = tcp0[None].copy()
    for z in np.linspace(tcp0[0, 2], grip_z, 6)[1:]:
        target[0, 0, 2] = z
        drive_tcp(sim, ik, target, 1, open_)
    drive_tcp(sim, ik, target, 3, open_)
    drive_tcp(sim, ik, target, 5, closed)
    q_start = sim.scene.indices.object_q_start.numpy()[0, 0]
    z_before = sim.state_0.joint_q.numpy()[q_start + 2]
    for dz in np.linspace(0.0, 0.10, 5)[1:]:
        target[0, 0, 2] = grip_z + dz
        drive_tcp(sim, ik, target, 1, closed)
    heights = []
    for _ in range(20):  # 2 s
        drive_tcp(sim, ik, target, 1, closed)
        heights.append(sim.state_0.joint_q.numpy()[q_start + 2])
    q = sim.state_0.joint_q.numpy()
    tcp = tcp_positions(ik)[0, 0]
    assert np.isfinite(q).all()
    assert abs(z_before - grip_z) < 0.005, "block should rest on the table before the lift"
    assert min(heights) > z_before + 0.09, f"block lifted to {min(heights) - z_before:.3f} m, expected 0.10"
    assert np.linalg.norm(q[q_start:q_start + 3] - tcp) < 0.015, "block slipped out of the hand"
