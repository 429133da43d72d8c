"""Small test utilities: scripted TCP motions through the real IK and physics."""

from __future__ import annotations

import numpy as np
import warp as wp

from bimanual_newton.arm_ik import ArmIK, down_rotation_in_base
from bimanual_newton.sim import Simulation


def down_targets(sim: Simulation) -> wp.array:
    """(N, 2) TCP orientations pointing down for every arm, from the current base poses."""
    idx = sim.scene.indices
    base = sim.model.joint_X_p.numpy()[idx.arm_root_joint.numpy()]
    rots = [[wp.quat(*base[w, a, 3:]) * down_rotation_in_base() for a in range(2)] for w in range(sim.num_worlds)]
    return wp.array(rots, dtype=wp.quat, device=sim.device)


def set_fingers(sim: Simulation, width_each: np.ndarray):
    """Finger position targets (N, 2) [m per finger]."""
    idx = sim.scene.indices
    tq = sim.control.joint_target_q.numpy()
    starts = idx.arm_q_start.numpy()
    for w in range(sim.num_worlds):
        for a in range(2):
            tq[starts[w, a] + 7: starts[w, a] + 9] = width_each[w, a]
    sim.control.joint_target_q.assign(tq)


def drive_tcp(sim: Simulation, ik: ArmIK, targets: np.ndarray, steps: int, fingers: np.ndarray | None = None):
    """Hold TCP targets (N, 2, 3) for ``steps`` control steps (IK every step), optional finger targets."""
    rot = down_targets(sim)
    pos = wp.array(targets.astype(np.float32), dtype=wp.vec3, device=sim.device)
    for _ in range(steps):
        ik.solve(pos, rot)
        if fingers is not None:
            set_fingers(sim, fingers)
        sim.step()


def tcp_positions(ik: ArmIK) -> np.ndarray:
    return ik.forward().numpy()[..., :3]
