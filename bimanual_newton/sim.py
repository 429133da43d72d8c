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
from kernels.diagnostics import accumulate_solver_health
from kernels.drive import ARM_JOINTS, begin_arm_profile, follow_arm_profile
from kernels.layout import TableLayout, apply_world_layout, hold_parked_objects
from scenes.panda import ARM_PROFILE_ACCELERATION, ARM_PROFILE_RESYNC, JOINT_VELOCITY_LIMIT
from scenes.scene import NUM_ARMS, Scene, SceneConfig


def table_layout(config: SceneConfig) -> TableLayout:
    """The layout kernels' view of the scene geometry (``kernels.layout.TableLayout``)."""
    layout = TableLayout()
    layout.table_width = config.table_size[0]
    layout.table_top = config.table_top
    layout.region_x = config.region_x
    layout.bases_on_tables = 1 if config.bases_on_tables else 0
    layout.arm_mount = wp.vec2(*config.arm_mount)
    return layout


@dataclass(frozen=True)
class SimConfig:
    """Physics settings. Times in seconds."""

    dt: float = 0.005
    """Physics substep."""
    substeps: int = 20
    """Substeps per control step (0.1 s = the paper's 10 Hz policy with the defaults)."""
    solver_iterations: int = 6
    """Newton-solver iteration cap per substep. Under motion the slowest of all worlds sets every
    substep's count; 6 instead of 20: env +27 % at 4096 worlds, scripted expert as good (RESULTS.md)."""
    ls_iterations: int = 20
    tolerance: float = 1e-8
    """Solver stops when the relative cost improvement or gradient falls below this (MuJoCo's default)."""
    ls_tolerance: float = 0.01
    """Line-search stopping tolerance (MuJoCo's default)."""
    cone: str = "elliptic"
    """Friction cone, "elliptic" (grasp-stable) or "pyramidal" (cheaper)."""
    impratio: float = 10.0
    """Frictional-to-normal impedance ratio; higher keeps grasped blocks from creeping."""
    box_collider: str = "primitive"
    """Box-box pairs (blocks, tables, finger pads): "primitive" (MuJoCo's box-box routine, ~6x
    cheaper on the GPU than the general one) or "ccd" (MuJoCo's native convex CCD, fewer points)."""
    contacts_per_world: int = 160
    """MuJoCo contact capacity per world (nconmax)."""
    constraints_per_world: int = 720
    """MuJoCo constraint-row capacity per world (njmax)."""
    use_cuda_graph: bool = True
    """Capture the control step's substep loop in a CUDA graph (CUDA devices only)."""

    def __post_init__(self):
        if not 0.0 < self.dt <= 0.02:
            raise ValueError(f"SimConfig.dt must be in (0, 0.02] s, got {self.dt}")
        if self.substeps < 2 or self.substeps % 2:
            raise ValueError(
                f"SimConfig.substeps must be even and >= 2 (the double-buffered state must end where it "
                f"started for graph replays), got {self.substeps}"
            )
        if self.box_collider not in ("primitive", "ccd"):
            raise ValueError(f"SimConfig.box_collider must be 'primitive' or 'ccd', got {self.box_collider!r}")
        if self.cone not in ("elliptic", "pyramidal"):
            raise ValueError(f"SimConfig.cone must be 'elliptic' or 'pyramidal', got {self.cone!r}")
        for name in ("solver_iterations", "ls_iterations", "contacts_per_world", "constraints_per_world"):
            if getattr(self, name) < 1:
                raise ValueError(f"SimConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("tolerance", "ls_tolerance"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ValueError(f"SimConfig.{name} must be in (0, 1), got {getattr(self, name)}")
        if self.impratio < 1.0:
            raise ValueError(f"SimConfig.impratio must be >= 1, got {self.impratio}")

    @property
    def control_dt(self) -> float:
        return self.dt * self.substeps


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

    def __init__(self, scene: Scene, config: SimConfig | None = None):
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

        cfg = scene.config
        n, k = self.num_worlds, cfg.max_objects
        self.layout = table_layout(cfg)
        self.table_gap = wp.full(n, cfg.table_gap, dtype=wp.float32, device=self.device)
        """(N,) table gap of each world [m]; applied by :meth:`apply_layout`."""
        self.base_offset = wp.zeros((n, NUM_ARMS), dtype=wp.vec3, device=self.device)
        """(N, 2) base offset (forward, left [m], yaw [rad]) of each arm in its own frame."""
        self.object_active = wp.zeros((n, k), dtype=wp.int32, device=self.device)
        """(N, K) 1 for blocks in play; 0 parks the slot."""
        self.park_position = wp.array([cfg.park_position(s) for s in range(k)], dtype=wp.vec3, device=self.device)
        self._all_worlds = wp.ones(n, dtype=wp.int32, device=self.device)
        self.ramp_drive = cfg.panda.arm_drive == "ramp"
        """Arm joint targets follow a profile over the substeps (``kernels.drive``)."""
        self.max_joint_step = wp.array([v * config.control_dt for v in JOINT_VELOCITY_LIMIT], dtype=wp.float32,
                                       device=self.device)
        """(7,) joint speed cap x control period [rad] of the ramp drive's profile (``ArmIK`` sets its own)."""
        self.arm_line = wp.zeros((n, NUM_ARMS, ARM_JOINTS), dtype=wp.vec2, device=self.device)
        """(N, 2, 7) this control step's joint-space line (start, end angle) of the ramp drive."""
        self.arm_path = wp.zeros((n, NUM_ARMS), dtype=wp.vec4, device=self.device)
        """(N, 2) the ramp drive's place on the line: s, ds/dt, top ds/dt, top d2s/dt2."""
        self._arm_max_accel = wp.array(ARM_PROFILE_ACCELERATION, dtype=wp.float32, device=self.device)
        self._graph = None
        self.use_graph = config.use_cuda_graph and wp.get_device(self.device).is_cuda
        newton.eval_fk(model, self.state_0.joint_q, self.state_0.joint_qd, self.state_0)

    # --- layout -------------------------------------------------------------------------
    def apply_layout(self, world_mask: wp.array | None = None):
        """Pose tables and arm bases of the masked worlds (all if None) from ``table_gap``/``base_offset``."""
        cfg = self.scene.config
        idx = self.scene.indices
        wp.launch(
            apply_world_layout,
            dim=(self.num_worlds, NUM_ARMS),
            inputs=[
                world_mask if world_mask is not None else self._all_worlds,
                self.table_gap,
                self.base_offset,
                idx.table_joint,
                idx.arm_root_joint,
                self.layout,
            ],
            outputs=[self.model.joint_X_p],
            device=self.device,
        )

    def hold_parked_objects(self):
        """Return every inactive block to its parking spot, at rest."""
        idx = self.scene.indices
        wp.launch(
            hold_parked_objects,
            dim=(self.num_worlds, idx.max_objects),
            inputs=[self.object_active, idx.object_q_start, idx.object_dof_start, self.park_position],
            outputs=[self.state_0.joint_q, self.state_0.joint_qd],
            device=self.device,
        )

    # --- stepping -----------------------------------------------------------------------
    def simulate(self):
        """One control step of physics as plain launches (what the CUDA graph replays)."""
        self.hold_parked_objects()
        if self.ramp_drive:
            self._begin_arm_profile()
        for _ in range(self.config.substeps):
            if self.ramp_drive:
                self._follow_arm_profile()
            self.solver.step(self.state_0, self.state_1, self.control, None, self.config.dt, observables=self.observables)
            d = self.solver.mjw_data
            wp.launch(accumulate_solver_health, dim=self.num_worlds, inputs=[self.observables.overflow, d.nefc, d.nacon],
                      outputs=[self.overflow_seen, self.peak_rows, self.peak_contacts], device=self.device)
            self.state_0, self.state_1 = self.state_1, self.state_0

    def _begin_arm_profile(self):
        idx = self.scene.indices
        wp.launch(begin_arm_profile, dim=(self.num_worlds, NUM_ARMS), device=self.device,
                  inputs=[self.state_0.joint_q, self.state_0.joint_qd, self.control.joint_target_q, idx.arm_q_start,
                          idx.arm_dof_start, self.max_joint_step, self._arm_max_accel, self.config.control_dt,
                          *ARM_PROFILE_RESYNC],
                  outputs=[self.arm_line, self.arm_path])

    def _follow_arm_profile(self):
        idx, cfg = self.scene.indices, self.config
        wp.launch(follow_arm_profile, dim=(self.num_worlds, NUM_ARMS), device=self.device,
                  inputs=[self.arm_line, self.arm_path, idx.arm_q_start, idx.arm_dof_start, cfg.dt],
                  outputs=[self.control.joint_target_q, self.control.joint_target_qd])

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
