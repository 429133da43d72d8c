"""Host-side wrapper of the TCP kinematics kernels: forward kinematics and DLS IK per arm."""

from __future__ import annotations

import math
from dataclasses import dataclass

import warp as wp

from kernels.ik import IKSolver, ik_solver, tcp_ik_targets, tcp_poses
from scenes.panda import FLANGE_D, HAND_YAW, JOINT_LOWER, JOINT_UPPER, JOINT_VELOCITY_LIMIT, PANDA_DH, TCP_OFFSET
from scenes.layout import NUM_ARMS

from .config import IKConfig
from .sim import Simulation


UNCAPPED_JOINT_STEP = 10.0
"""The IK's joint step cap [rad] under the ramp arm drive: none in effect (joint limits still clip)."""


@dataclass
class TcpKinematics:
    """The Panda's DH table, TCP offset and joint limits as the IK kernels take them."""

    dh: wp.array  # (7,) vec3 modified-DH rows (a, d, alpha)
    tcp_in_link7: wp.transform
    joint_lower: wp.array  # (7,) [rad]
    joint_upper: wp.array  # (7,) [rad]
    max_joint_step: wp.array  # (7,) speed fraction x velocity limit x control period [rad]

    @classmethod
    def build(cls, control_dt: float, device, speed_fraction: float = 1.0) -> TcpKinematics:
        return cls(
            dh=wp.array([wp.vec3(*row) for row in PANDA_DH], dtype=wp.vec3, device=device),
            tcp_in_link7=wp.transform(wp.vec3(0.0, 0.0, FLANGE_D + TCP_OFFSET),
                                      wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), HAND_YAW)),
            joint_lower=wp.array(JOINT_LOWER, dtype=wp.float32, device=device),
            joint_upper=wp.array(JOINT_UPPER, dtype=wp.float32, device=device),
            max_joint_step=wp.array([speed_fraction * v * control_dt for v in JOINT_VELOCITY_LIMIT], dtype=wp.float32, device=device),
        )

    def solver(self, config: IKConfig, max_joint_step: wp.array | None = None) -> IKSolver:
        """The IK kernels' :class:`~kernels.ik.IKSolver` with ``config``'s DLS settings (and another step cap)."""
        return ik_solver(dh=self.dh, tcp_in_link7=self.tcp_in_link7, joint_lower=self.joint_lower,
                         joint_upper=self.joint_upper,
                         max_joint_step=self.max_joint_step if max_joint_step is None else max_joint_step,
                         damping=config.damping, iterations=config.iterations)


class ArmIK:
    """TCP forward kinematics and damped-least-squares IK for both arms of every world."""

    def __init__(self, sim: Simulation, config: IKConfig | None = None):
        self.sim = sim
        self.config = config or IKConfig()
        dev = sim.device
        drive = sim.scene.config.panda.arm_drive
        k = TcpKinematics.build(sim.config.control_dt, dev, self.config.speed_fraction(drive))
        self.dh, self.tcp_in_link7 = k.dh, k.tcp_in_link7
        self.joint_lower, self.joint_upper, self.max_joint_step = k.joint_lower, k.joint_upper, k.max_joint_step
        """``max_joint_step``: (7,) the IK's cap on a control step's joint step [rad]."""
        if drive == "ramp":  # the drive's profile caps the joint speeds; the IK solves for the whole TCP step
            sim.max_joint_step = k.max_joint_step
            self.max_joint_step = wp.full(7, UNCAPPED_JOINT_STEP, dtype=wp.float32, device=dev)
        self.tcp_pose = wp.zeros((sim.num_worlds, NUM_ARMS), dtype=wp.transform, device=dev)
        """(N, 2) TCP pose of each arm, written by :meth:`forward`."""
        self.ik_solver = k.solver(self.config, self.max_joint_step)
        """What :meth:`solve` runs on (``kernels.ik.IKSolver``: the arrays above and ``config``'s settings)."""


    def forward(self, joint_q: wp.array | None = None) -> wp.array:
        """TCP poses from joint angles (default: the current state); returns ``self.tcp_pose``."""
        idx = self.sim.scene.indices
        tcp_poses(joint_q=joint_q if joint_q is not None else self.sim.state_0.joint_q, arm_q_start=idx.arm_q_start,
                  arm_root_joint=idx.arm_root_joint, joint_X_p=self.sim.model.joint_X_p, dh=self.dh,
                  tcp_in_link7=self.tcp_in_link7, tcp_pose=self.tcp_pose)
        return self.tcp_pose

    def solve(self, target_pos: wp.array, target_rot: wp.array):
        """Write arm joint targets (``control.joint_target_q``) reaching the TCP targets (N, 2), from the
        current state (also once per substep under ``ActionConfig.substep_ik``)."""
        idx = self.sim.scene.indices
        tcp_ik_targets(joint_q=self.sim.state_0.joint_q, arm_q_start=idx.arm_q_start, arm_root_joint=idx.arm_root_joint,
                       joint_X_p=self.sim.model.joint_X_p, tcp_target_pos=target_pos, tcp_target_rot=target_rot,
                       solver=self.ik_solver, joint_target_q=self.sim.control.joint_target_q, unrolled=False)


def down_rotation_in_base() -> wp.quat:
    """TCP orientation, in the arm's base frame, that points the hand down with the fingers
    closing along the base's forward axis (along the tables, y, for the default mounting).

    Blocks then lie, and are handed over, with their 20 cm side across the gap: a block held
    at one end reaches over the gap to the other arm. Columns: x_tcp = y_base,
    y_tcp = x_base, z_tcp = -z_base (a half turn about (1, 1, 0) / sqrt 2).
    """
    return wp.quat(math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0)
