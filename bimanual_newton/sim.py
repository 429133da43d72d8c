"""Stepping N worlds with SolverMuJoCo: substeps per control step, CUDA graph, layout, overflow.

The simulator owns the physics buffers (model, double-buffered state, control) and the
per-world layout (table gap, robot base offsets, which object slots are in play). It knows
nothing about tasks or rewards; the env drives it through these buffers.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import mujoco_warp
import numpy as np
import warp as wp

import newton
from newton.sensors import SensorContact
from kernels.diagnostics import accumulate_solver_health
from kernels.drive import ARM_JOINTS, ProfileLimits, begin_arm_profile, follow_arm_profile
from kernels.layout import apply_world_layout, hold_parked_objects, table_layout, world_indices
from scenes.panda import ARM_PROFILE_ACCELERATION, ARM_PROFILE_RESYNC, JOINT_VELOCITY_LIMIT
from scenes.layout import NUM_ARMS
from scenes.scene import Scene

from .buffers import EpisodeState
from .config import SimConfig


_OVERFLOW = mujoco_warp.OverflowType
CONVERGENCE_BITS = int(_OVERFLOW.ITERATIONS | _OVERFLOW.LS_ITERATIONS)
"""Solver or line-search iteration limit reached: the step is approximate, not invalid."""
CAPACITY_BITS = ~CONVERGENCE_BITS & ~int(_OVERFLOW.CONTACT_MATCH | _OVERFLOW.TACTILE)
"""A buffer was too small (constraint rows, contacts, broad/narrow phase, ...): results are not physical."""


@dataclass
class SolverHealth:
    """What the solver went through since the last read (:meth:`Simulation.read_health`)."""

    overflow: dict[int, int] = field(default_factory=dict)
    """Worlds whose capacity overflowed: {world: bits} (``CAPACITY_BITS`` only)."""
    unconverged_worlds: int = 0
    """Worlds that hit the solver or line-search iteration limit at least once."""
    peak_rows: int = 0
    """Most constraint rows in one world at one substep (capacity ``constraints_per_world``)."""
    peak_contacts: int = 0
    """Most contacts in all worlds together at one substep (capacity N x ``contacts_per_world``)."""


def resolve_device(device: str | None) -> str:
    """``"cuda"`` when a GPU is there and nothing was asked for, else what was asked for."""
    if device in (None, "auto"):
        return "cuda" if wp.is_cuda_available() else "cpu"
    if device.startswith("cuda") and not wp.is_cuda_available():
        raise RuntimeError(f"device {device!r} asked for, but Warp finds no CUDA device; use --device cpu")
    if device != "cpu" and not device.startswith("cuda"):
        raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    return device


class Simulation:
    """Physics of all worlds of a :class:`~scenes.scene.Scene`."""

    def __init__(self, scene: Scene, config: SimConfig | None = None, measure_finger_forces: bool = False,
                 episode=None):
        self.scene = scene
        self.config = config = config or SimConfig()
        self.model = model = scene.model
        self.device = model.device
        idx = scene.indices
        self.num_worlds = idx.num_worlds
        self.solver = newton.solvers.SolverMuJoCo(
            model,
            solver="newton",
            integrator="implicitfast",
            cone=config.cone,
            impratio=config.impratio,
            iterations=config.solver_iterations,
            tolerance=config.tolerance,
            ls_tolerance=config.ls_tolerance,
            ls_iterations=config.ls_iterations,
            nconmax=config.contacts_per_world,
            njmax=config.constraints_per_world,
            use_mujoco_contacts=True,
            kinematic_switchable_roots=False,
        )
        self.state_0 = model.state()
        self.state_1 = model.state()
        self.control = model.control()
        wp.copy(self.control.joint_target_q, model.joint_target_q)
        # Overflows are accumulated on the device and reported by read_health(); per-thread
        # printf warnings from thousands of worlds would flood the log and slow the step.
        self.solver.mjw_model.opt.warn_overflow = 0
        if config.box_collider == "primitive":  # MuJoCo Warp reads this flag when it launches the narrow phase
            opt = self.solver.mjw_model.opt
            opt.disableflags = int(opt.disableflags) | int(mujoco.mjtDisableBit.mjDSBL_NATIVECCD)
        self.observables = self.solver.observables({self.solver.ObservableKind.OVERFLOW})
        self.overflow_seen = wp.zeros(self.num_worlds, dtype=wp.int32, device=self.device)
        self.peak_rows = wp.zeros(self.num_worlds, dtype=wp.int32, device=self.device)
        self.peak_contacts = wp.zeros(1, dtype=wp.int32, device=self.device)
        self.finger_sensor = None
        """Contact forces on the four fingers of each world at the last substep (``finger_force``)."""
        if measure_finger_forces:
            self._init_finger_sensor()

        cfg = scene.config
        n, k = self.num_worlds, cfg.max_objects
        self.layout = table_layout(cfg)
        if episode is None:  # a simulation on its own keeps its worlds' layout itself
            episode = EpisodeState.allocate(n, k, self.device, gap=scene.gap)
        self.table_gap = episode.table_gap
        """(N,) table gap of each world [m], the episode's (``EpisodeState``); applied by :meth:`apply_layout`."""
        self.base_offset = episode.base_offset
        """(N, 2) base offset (forward, left [m], yaw [rad]) of each arm in its own frame, the episode's."""
        self.object_active = episode.object_active
        """(N, K) 1 for blocks in play; 0 parks the slot (the episode's)."""
        self.park_position = wp.array([cfg.park_position(s) for s in range(k)], dtype=wp.vec3, device=self.device)
        self._all_worlds = wp.ones(n, dtype=wp.int32, device=self.device)
        self.ramp_drive = cfg.panda.arm_drive == "ramp"
        """Arm joint targets follow a profile over the substeps (``kernels.drive``)."""
        self.world_indices = world_indices(
            table_joint=idx.table_joint, arm_root_joint=idx.arm_root_joint, arm_q_start=idx.arm_q_start,
            arm_dof_start=idx.arm_dof_start, object_q_start=idx.object_q_start, object_dof_start=idx.object_dof_start)
        """``scene.indices`` as the kernels take them (``kernels.layout.WorldIndices``)."""
        self.profile_limits = ProfileLimits()
        """The ramp drive's bounds (``kernels.drive.ProfileLimits``); ``max_joint_step`` lives here."""
        self.profile_limits.max_accel = wp.array(ARM_PROFILE_ACCELERATION, dtype=wp.float32, device=self.device)
        self.profile_limits.control_dt = config.control_dt
        self.profile_limits.resync_angle, self.profile_limits.resync_speed = ARM_PROFILE_RESYNC
        self.max_joint_step = wp.array([v * config.control_dt for v in JOINT_VELOCITY_LIMIT], dtype=wp.float32,
                                       device=self.device)
        self.arm_line = wp.zeros((n, NUM_ARMS, ARM_JOINTS), dtype=wp.vec2, device=self.device)
        """(N, 2, 7) this control step's joint-space line (start, end angle) of the ramp drive."""
        self.arm_path = wp.zeros((n, NUM_ARMS), dtype=wp.vec4, device=self.device)
        """(N, 2) the ramp drive's place on the line: s, ds/dt, top ds/dt, top d2s/dt2."""
        self._graph = None
        self.use_graph = config.use_cuda_graph and wp.get_device(self.device).is_cuda
        newton.eval_fk(model, self.state_0.joint_q, self.state_0.joint_qd, self.state_0)

    def _init_finger_sensor(self):
        # MuJoCo finds the contacts; Newton exports them with their forces into ``contacts`` when a
        # step is given observables that ask for CONTACT_F (only the last substep's, so the others stay cheap).
        fingers = self.scene.indices.finger_body.numpy().reshape(-1).tolist()
        self.finger_sensor = SensorContact(self.model, sensing_bodies=fingers, request_contact_attributes=False)
        self.contacts = newton.Contacts(self.solver.get_max_contact_count(), 0, device=self.device)
        kinds = {self.solver.ObservableKind.OVERFLOW} | set(self.finger_sensor.solver_observable_kinds)
        self.force_observables = self.solver.observables(kinds, contacts=self.contacts)

    @property
    def finger_force(self) -> wp.array:
        """(N * 4,) contact force on each finger [N], world-major (world, arm, left/right finger)."""
        if self.finger_sensor is None:
            raise RuntimeError("finger forces are measured only with Simulation(..., measure_finger_forces=True)")
        return self.finger_sensor.total_force

    # --- layout -------------------------------------------------------------------------
    def apply_layout(self, world_mask: wp.array | None = None):
        """Pose tables and arm bases of the masked worlds (all if None) from ``table_gap``/``base_offset``."""
        apply_world_layout(world_mask=world_mask if world_mask is not None else self._all_worlds,
                           table_gap=self.table_gap, base_offset=self.base_offset, index=self.world_indices,
                           layout=self.layout, joint_X_p=self.model.joint_X_p)

    def hold_parked_objects(self):
        """Return every inactive block to its parking spot, at rest."""
        hold_parked_objects(object_active=self.object_active, index=self.world_indices,
                            park_position=self.park_position, joint_q=self.state_0.joint_q,
                            joint_qd=self.state_0.joint_qd)

    # --- stepping -----------------------------------------------------------------------
    def simulate(self, before_substep=None):
        """One control step of physics as plain launches (what the CUDA graph replays);
        ``before_substep()`` launches its own work before every substep (e.g. a per-substep IK)."""
        self.hold_parked_objects()
        if self.ramp_drive:
            self._begin_arm_profile()
        for substep in range(self.config.substeps):
            if self.ramp_drive:
                self._follow_arm_profile()
            if before_substep is not None:
                before_substep()
            last = substep == self.config.substeps - 1
            contacts, observables = (self.contacts, self.force_observables) if self.finger_sensor is not None and last else (
                None, self.observables)
            self.solver.step(self.state_0, self.state_1, self.control, contacts, self.config.dt, observables=observables)
            d = self.solver.mjw_data
            accumulate_solver_health(step_overflow=observables.overflow, nefc=d.nefc, nacon=d.nacon,
                                     overflow_seen=self.overflow_seen, peak_rows=self.peak_rows,
                                     peak_contacts=self.peak_contacts)
            self.state_0, self.state_1 = self.state_1, self.state_0
        if self.finger_sensor is not None:
            self.finger_sensor.update(self.state_0, self.contacts, observables=self.force_observables)

    @property
    def max_joint_step(self) -> wp.array:
        """(7,) joint speed cap x control period [rad] of the ramp drive's profile (``ArmIK`` sets its own)."""
        return self.profile_limits.max_joint_step

    @max_joint_step.setter
    def max_joint_step(self, value: wp.array):
        self.profile_limits.max_joint_step = value

    def _begin_arm_profile(self):
        idx = self.scene.indices
        begin_arm_profile(joint_q=self.state_0.joint_q, joint_qd=self.state_0.joint_qd,
                          joint_target_q=self.control.joint_target_q, arm_q_start=idx.arm_q_start,
                          arm_dof_start=idx.arm_dof_start, limits=self.profile_limits, line=self.arm_line,
                          path=self.arm_path)

    def _follow_arm_profile(self):
        idx = self.scene.indices
        follow_arm_profile(line=self.arm_line, path=self.arm_path, arm_q_start=idx.arm_q_start,
                           arm_dof_start=idx.arm_dof_start, substep_dt=self.config.dt,
                           joint_target_q=self.control.joint_target_q, joint_target_qd=self.control.joint_target_qd)

    def step(self):
        """Advance all worlds by one control step (``substeps`` physics steps)."""
        if not self.use_graph:
            self.simulate()
            return
        if self._graph is None:
            with wp.ScopedCapture(device=self.device) as capture:
                self.simulate()
            self._graph = capture.graph
        wp.capture_launch(self._graph)

    def place_blocks(self, poses: np.ndarray):
        """Host-side setup (tools, tests): blocks 0..len(poses)-1 of every world in play at rest at
        ``poses`` (count, 7) or (N, count, 7) (x, y, z, qx, qy, qz, qw); the other slots parked."""
        idx = self.scene.indices
        poses = np.broadcast_to(np.asarray(poses, dtype=np.float32), (self.num_worlds, *np.shape(poses)[-2:]))
        count = poses.shape[1]
        if poses.shape[2] != 7 or not 0 <= count <= idx.max_objects:
            raise ValueError(f"poses must be (count <= {idx.max_objects}, 7), got shape {np.shape(poses)}")
        q, qd = self.state_0.joint_q.numpy(), self.state_0.joint_qd.numpy()
        q_start, dof_start = idx.object_q_start.numpy()[:, :count], idx.object_dof_start.numpy()[:, :count]
        q[q_start[..., None] + np.arange(7)] = poses
        qd[dof_start[..., None] + np.arange(6)] = 0.0
        active = np.zeros((self.num_worlds, idx.max_objects), dtype=np.int32)
        active[:, :count] = 1
        self.state_0.joint_q.assign(q)
        self.state_0.joint_qd.assign(qd)
        self.object_active.assign(active)
        self.hold_parked_objects()
        self.forward_kinematics()

    def forward_kinematics(self):
        """Recompute ``state_0.body_q`` from ``state_0.joint_q`` (after writing joint coordinates)."""
        newton.eval_fk(self.model, self.state_0.joint_q, self.state_0.joint_qd, self.state_0)

    # --- diagnostics --------------------------------------------------------------------
    def read_health(self, clear: bool = True) -> SolverHealth:
        """Overflows, iteration limits and peak buffer use since the last call.

        Reads small arrays from the device (a sync); call it between rollouts, not per step.
        """
        bits = self.overflow_seen.numpy()
        health = SolverHealth(
            overflow={int(w): int(bits[w] & CAPACITY_BITS) for w in np.flatnonzero(bits & CAPACITY_BITS)},
            unconverged_worlds=int(np.count_nonzero(bits & CONVERGENCE_BITS)),
            peak_rows=int(self.peak_rows.numpy().max()),
            peak_contacts=int(self.peak_contacts.numpy()[0]),
        )
        if clear:
            for a in (self.overflow_seen, self.peak_rows, self.peak_contacts):
                a.zero_()
        return health

    def overflowed_worlds(self, clear: bool = True) -> dict[int, int]:
        """Worlds whose contact/constraint capacity overflowed since the last read: {world: bits}."""
        return self.read_health(clear).overflow

    def check_capacity(self):
        """Raise if any world overflowed (results of overflowing steps are not physical)."""
        bad = self.overflowed_worlds()
        if bad:
            w, bits = next(iter(bad.items()))
            raise RuntimeError(
                f"MuJoCo capacity overflow in {len(bad)} worlds (first: world {w}, bits {bits:#x}); raise "
                f"SimConfig.contacts_per_world ({self.config.contacts_per_world}) or constraints_per_world "
                f"({self.config.constraints_per_world})"
            )
