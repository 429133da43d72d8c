"""Differentiable rollouts of the two Pandas: gradients of a task loss w.r.t. actions and model parameters.

:class:`DiffRollout` builds the env's two-Panda scene (``scenes.scene.build_scene``) with gradient
buffers, steps it with Newton's :class:`~newton.solvers.SolverFeatherstone` for a short horizon
under a ``wp.Tape``, and returns the gradient of a per-world loss w.r.t. the action sequence and
the bodies' masses (system identification). :class:`RolloutLoss` is the same as a
``torch.autograd.Function`` (zero-copy: ``wp.from_torch`` / ``wp.to_torch``)::

    rollout = DiffRollout(num_worlds=1, device="cpu")
    rollout.set_tcp_goals(goals)                        # (N, 2, 3) world frame [m]
    actions = torch.zeros(16, 1, 8, requires_grad=True)  # (steps, N, 8), the env's action layout
    loss = RolloutLoss.apply(rollout, actions, rollout.body_mass_torch()).sum()
    loss.backward()                                     # actions.grad

One control step is the env's: actions (per arm dx, dy, dz, finger in [-1, 1]) -> filtered,
clipped TCP target (``kernels.actions``, the filter state in one array per step) -> DLS IK joint
targets (``kernels.ik.tape_tcp_ik_kernel``, its loop unrolled) -> ``DiffConfig.substeps``
physics steps -> TCP poses (DH forward kinematics); the loss (``kernels.loss``, pseudo-Huber
distances of the TCPs to their goals) is taken on the last step.

Solver: Featherstone, not SemiImplicit. Featherstone integrates the arms in joint coordinates
and supports what the arms use: revolute and prismatic joints, joint-space PD targets
(``joint_target_ke/kd``), rotor armature and joint limits. SemiImplicit keeps every link a free
body held by penalty joints: the 15 g fingers on the 87 N m drives would need ~10 us steps.
MuJoCo (the env's solver) has no adjoint. How this physics differs from the env's:

- explicit PD: stable at ``dt`` 1 ms (2 ms diverges with the wrist's kd / armature), not 5 ms;
- no gravity compensation (MuJoCo's ``gravcomp``): the arms sag ~5 mrad under their gains;
- effort and velocity limits are not enforced; joint limits are Newton's penalty (limit_ke 1e4),
  and a joint past its limit loses its PD drive (so keep the fingers inside: ``finger_start``);
- blocks are kinematic (held where they are) and nothing collides. Block contacts would need
  Newton's CollisionPipeline and Featherstone's penalty contacts, whose kernel rewrites its
  external-force input in place (``eval_rigid_tau``), so their adjoint is not trustworthy; a
  push-a-block example is not built.

Featherstone keeps its mass matrix, Jacobian and Cholesky factor (``M, J, P, H, L``) in one set
of solver buffers that each step overwrites; on a tape the backward pass would read the last
step's values and adjoints would leak between steps. With ``DiffConfig.private_matrices`` every
substep gets a set of its own (~45 KB per world per substep, twice that with gradients).

Differentiable here: actions -> TCP targets -> IK joint targets -> physics -> TCP poses -> loss,
and ``model.body_mass`` (through the solver's spatial inertias, recomputed on the tape). Also
tape-ready, though not used by the rollout: observations (``kernels.observations``: TCP
velocity with its previous position in its own array, every observation buffer) and the mirror
map (torch, ``bimanual_newton.mirror``). Not differentiable: episode resets (sampling, layout,
start poses), curricula, the sparse reward, success and end reasons, step counters and every
other integer bookkeeping, the observation mask, and the env itself (MuJoCo); the env allocates
no gradient buffers (tests/test_diff.py checks every array it owns).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import numpy as np
import torch
import warp as wp

import newton
from kernels.actions import action_inputs, action_rule, apply_actions, set_target_rotation
from kernels.ik import tcp_ik_targets, tcp_poses
from kernels.layout import table_layout
from kernels.loss import accumulate_task_loss
from scenes.config import PandaConfig, SceneConfig
from scenes.panda import FINGER_TRAVEL
from scenes.scene import Scene, build_scene

from .arm_ik import TcpKinematics, down_rotation_in_base
from .config import ActionConfig, IKConfig

__all__ = ["DiffConfig", "DiffRollout", "RolloutLoss"]

_SOLVER_MATRICES = ("M", "J", "P", "H", "L")
"""SolverFeatherstone's per-step matrix buffers (Newton 1.8, ``use_tile_gemm=False``)."""


def _no_tape():
    return contextlib.nullcontext()


@dataclass(frozen=True)
class DiffConfig:
    """Horizon, physics step and loss of a differentiable rollout."""

    steps: int = 16
    """Control steps in the horizon (one action per step)."""
    substeps: int = 20
    """Physics steps per control step (control period = substeps x dt)."""
    dt: float = 0.001
    """Physics step [s]; Featherstone's explicit PD diverges at 2 ms with the wrist's gains."""
    finger_start: float = 0.03
    """Finger coordinate at the start [m], inside (0, FINGER_TRAVEL): at the limit the drive switches off."""
    tcp_weight: float = 1.0
    """Weight of the TCP-to-goal distances in the loss."""
    loss_delta: float = 0.05
    """Pseudo-Huber scale of the loss [m]: quadratic within it, linear beyond."""
    private_matrices: bool = True
    """One set of the solver's matrix buffers per substep (exact adjoints); off: shared (approximate, less memory)."""

    def __post_init__(self):
        for name, lo, hi in (("steps", 1, 1000), ("substeps", 1, 1000)):
            if not lo <= getattr(self, name) <= hi:
                raise ValueError(f"DiffConfig.{name} must be in [{lo}, {hi}], got {getattr(self, name)}")
        if not 0.0 < self.dt <= 0.002:
            raise ValueError(f"DiffConfig.dt must be in (0, 0.002] s, got {self.dt}")
        if not 0.0 < self.finger_start < FINGER_TRAVEL:
            raise ValueError(f"DiffConfig.finger_start must be in (0, {FINGER_TRAVEL}) m, got {self.finger_start}")
        if self.tcp_weight < 0.0:
            raise ValueError(f"DiffConfig.tcp_weight must be >= 0, got {self.tcp_weight}")
        if self.loss_delta <= 0.0:
            raise ValueError(f"DiffConfig.loss_delta must be > 0, got {self.loss_delta}")

    @property
    def control_dt(self) -> float:
        return self.dt * self.substeps


@dataclass
class _Trajectory:
    """Per-step arrays of one rollout; each is written once, so the tape can replay it."""

    states: list  # steps * substeps + 1 newton.State
    controls: list  # steps newton.Control (joint targets held over a control step)
    tcp_pose: list  # steps + 1 (N, 2) transform
    tcp_target: list  # steps + 1 (N, 2) vec3: the action filter's state
    matrices: list = field(default_factory=list)  # steps * substeps {name: array} (private_matrices)


class DiffRollout:
    """Differentiable rollouts of ``num_worlds`` two-Panda worlds (see the module docstring).

    Args:
        num_worlds: Worlds rolled out together (each its own actions, goals and loss).
        device: Warp device.
        config: Horizon, physics step and loss.
        scene: Scene geometry (default: one block slot; blocks are kinematic here; the arms' drive must
            be "step": Featherstone gets one joint target per control step).
        action: How actions become TCP targets (the env's ``ActionConfig``).
        ik: DLS settings (the env's ``IKConfig``).
    """

    def __init__(self, num_worlds: int, device: str = "cpu", config: DiffConfig | None = None,
                 scene: SceneConfig | None = None, action: ActionConfig | None = None, ik: IKConfig | None = None):
        if num_worlds < 1:
            raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
        self.config = cfg = config or DiffConfig()
        self.action = action or ActionConfig(finger_mode="absolute")
        if self.action.finger_mode != "absolute":
            raise ValueError(f"DiffRollout differentiates the finger command as an absolute target: pass "
                             f"ActionConfig(finger_mode='absolute'), got finger_mode {self.action.finger_mode!r}")
        self.ik = ik or IKConfig()
        self.num_worlds = n = num_worlds
        scene = scene or SceneConfig(max_objects=1, panda=PandaConfig(arm_drive="step"))
        if scene.panda.arm_drive != "step":
            raise ValueError(f"DiffRollout steps the arms with one joint target per control step (no ramp): pass "
                             f"SceneConfig(panda=PandaConfig(arm_drive='step')), got arm_drive {scene.panda.arm_drive!r}")
        self.scene: Scene = build_scene(n, scene, device, requires_grad=True)
        self.model = model = self.scene.model
        self.device = model.device
        self._hold_blocks_and_open_fingers()
        self.solver = newton.solvers.SolverFeatherstone(model)
        if cfg.private_matrices and any(getattr(self.solver, m, None) is None for m in _SOLVER_MATRICES):
            raise RuntimeError(f"SolverFeatherstone has no {_SOLVER_MATRICES} buffers (Newton version?)")
        self.kinematics = TcpKinematics.build(cfg.control_dt, self.device, self.ik.speed_fraction(scene.panda.arm_drive))
        self.layout = table_layout(self.scene.config)
        self.action_rule = action_rule(self.action, cfg.control_dt)  # the step drive: no braking margin
        self.no_tcp_vel = wp.zeros((n, 2), dtype=wp.vec3, device=self.device)
        self.table_gap = wp.full(n, self.scene.gap, dtype=wp.float32, device=self.device)
        self.action_inputs = action_inputs(rule=self.action_rule, layout=self.layout, table_gap=self.table_gap,
                                           tcp_vel=self.no_tcp_vel, arm_q_start=self.scene.indices.arm_q_start)
        self.ik_solver = self.kinematics.solver(self.ik)
        self.tcp_target_rot = wp.zeros((n, 2), dtype=wp.quat, device=self.device)
        set_target_rotation(joint_X_p=model.joint_X_p, arm_root_joint=self.scene.indices.arm_root_joint,
                            rot_in_base=down_rotation_in_base(), tcp_target_rot=self.tcp_target_rot)
        self.tcp_goal = wp.zeros((n, 2), dtype=wp.vec3, device=self.device)
        """(N, 2) goal of each TCP (world frame [m]); :meth:`set_tcp_goals`."""
        self.object_goal = wp.zeros((n, self.scene.config.max_objects), dtype=wp.vec3, device=self.device)
        self.object_active = wp.zeros((n, self.scene.config.max_objects), dtype=wp.int32, device=self.device)
        self.actions = wp.zeros((cfg.steps, n, 8), dtype=wp.float32, device=self.device, requires_grad=True)
        """(steps, N, 8) the action sequence; its ``grad`` after :meth:`backward`."""
        self.loss = wp.zeros(n, dtype=wp.float32, device=self.device, requires_grad=True)
        """(N,) loss of each world, written by :meth:`forward`."""
        self.traj = self._allocate()
        self.tape: wp.Tape | None = None
        self.generation = 0
        """Rollouts recorded so far (:class:`RolloutLoss` re-records one that a later rollout replaced)."""
        start = self.traj.states[0]
        newton.eval_fk(model, start.joint_q, start.joint_qd, start)
        self._tcp_poses(start, self.traj.tcp_pose[0])
        p = self.traj.tcp_pose[0].numpy()[..., :3]
        self.start_tcp = p.copy()
        """(N, 2, 3) TCP positions at the start [m]."""
        self.traj.tcp_target[0].assign(p)  # the filter starts at the TCP, as after an env reset

    # --- set-up ---------------------------------------------------------------------------
    def _hold_blocks_and_open_fingers(self):
        model, idx, cfg = self.model, self.scene.indices, self.config
        flags = model.body_flags.numpy()
        flags[idx.object_body.numpy().ravel()] |= int(newton.BodyFlags.KINEMATIC)
        model.body_flags.assign(flags)
        q, target = model.joint_q.numpy(), model.joint_target_q.numpy()
        fingers = (idx.arm_q_start.numpy()[..., None] + 7 + np.arange(2)).ravel()
        q[fingers] = target[fingers] = cfg.finger_start
        model.joint_q.assign(q)
        model.joint_target_q.assign(target)

    def _allocate(self) -> _Trajectory:
        cfg, model, n = self.config, self.model, self.num_worlds
        count = cfg.steps * cfg.substeps
        controls = []
        for _ in range(cfg.steps):
            c = model.control(clone_variables=True)  # every target not written below keeps the model's
            c.joint_target_q.requires_grad = True
            controls.append(c)

        def poses(dtype):
            return [wp.zeros((n, 2), dtype=dtype, device=self.device, requires_grad=True) for _ in range(cfg.steps + 1)]

        traj = _Trajectory(states=[model.state(requires_grad=True) for _ in range(count + 1)], controls=controls,
                           tcp_pose=poses(wp.transform), tcp_target=poses(wp.vec3))
        if cfg.private_matrices:
            traj.matrices = [{m: wp.zeros_like(getattr(self.solver, m)) for m in _SOLVER_MATRICES} for _ in range(count)]
        return traj

    def set_tcp_goals(self, goals):
        """(N, 2, 3) goal positions of the TCPs, world frame [m]."""
        self.tcp_goal.assign(np.asarray(goals, np.float32).reshape(self.num_worlds, 2, 3))

    def body_mass_torch(self) -> torch.Tensor:
        """A copy of the model's body masses (body_count,) [kg], for :class:`RolloutLoss`."""
        return wp.to_torch(self.model.body_mass).detach().clone()

    # --- rollout ----------------------------------------------------------------------------
    def forward(self, record: bool = True) -> wp.array:
        """Roll out ``self.actions`` on a fresh tape (``record=False``: none, no backward possible);
        returns the (N,) loss (``self.loss``)."""
        if self.tape is not None:
            self.tape.zero()  # gradients of the previous rollout
        self.loss.zero_()
        self.generation += 1
        self.tape = wp.Tape() if record else None
        with self.tape if record else _no_tape():
            self._record()
        return self.loss

    def backward(self, loss_grad: wp.array | None = None):
        """Gradients of ``sum(loss_grad * loss)`` (default: the summed loss) into ``actions.grad`` and
        ``model.body_mass.grad``."""
        if self.tape is None:
            raise RuntimeError("call forward() before backward()")
        if loss_grad is None:
            loss_grad = wp.ones(self.num_worlds, dtype=wp.float32, device=self.device)
        self.tape.zero()  # a second backward of the same rollout starts from zero, too
        self.tape.backward(grads={self.loss: loss_grad})

    def _record(self):
        cfg, traj = self.config, self.traj
        # body_mass -> the solver's spatial inertias, on the tape (the mass gradient flows through it).
        self.solver.notify_model_changed(newton.ModelFlags.BODY_INERTIAL_PROPERTIES)
        k = 0
        for t in range(cfg.steps):
            self._control(t, traj.states[k])
            for _ in range(cfg.substeps):
                if traj.matrices:
                    for name, buffer in traj.matrices[k].items():
                        setattr(self.solver, name, buffer)
                self.solver.step(traj.states[k], traj.states[k + 1], traj.controls[t], None, cfg.dt)
                k += 1
            self._tcp_poses(traj.states[k], traj.tcp_pose[t + 1])
        idx = self.scene.indices
        accumulate_task_loss(
            tcp_pose=traj.tcp_pose[-1], tcp_goal=self.tcp_goal, tcp_weight=cfg.tcp_weight,
            joint_q=traj.states[-1].joint_q, object_q_start=idx.object_q_start, object_active=self.object_active,
            object_goal=self.object_goal, object_weight=0.0, delta=cfg.loss_delta, loss=self.loss,
        )

    def _control(self, t: int, state: newton.State):
        """Actions of step t -> TCP targets, finger targets and IK arm targets in ``controls[t]``."""
        idx, traj = self.scene.indices, self.traj
        joint_target_q = traj.controls[t].joint_target_q
        apply_actions(actions=self.actions[t], tcp_pose=traj.tcp_pose[t], inputs=self.action_inputs,
                      joint_q=state.joint_q, tcp_target=traj.tcp_target[t + 1], joint_target_q=joint_target_q,
                      tcp_target_prev=traj.tcp_target[t], finger_target_prev=joint_target_q)
        tcp_ik_targets(
            joint_q=state.joint_q, arm_q_start=idx.arm_q_start, arm_root_joint=idx.arm_root_joint,
            joint_X_p=self.model.joint_X_p, tcp_target_pos=traj.tcp_target[t + 1], tcp_target_rot=self.tcp_target_rot,
            solver=self.ik_solver, joint_target_q=joint_target_q,
        )

    def _tcp_poses(self, state: newton.State, out: wp.array):
        idx, kin = self.scene.indices, self.kinematics
        tcp_poses(joint_q=state.joint_q, arm_q_start=idx.arm_q_start, arm_root_joint=idx.arm_root_joint,
                  joint_X_p=self.model.joint_X_p, dh=kin.dh, tcp_in_link7=kin.tcp_in_link7, tcp_pose=out)

    def final_tcp(self) -> np.ndarray:
        """(N, 2, 3) TCP positions at the end of the last rollout [m]."""
        return self.traj.tcp_pose[-1].numpy()[..., :3]


class RolloutLoss(torch.autograd.Function):
    """``loss (N,) = rollout(actions (steps, N, 8), body_mass (body_count,))`` with gradients for both.

    float32 tensors on the rollout's device. The actions are used in place (``wp.from_torch``,
    no copy); the masses are written into ``model.body_mass``; the gradients come back as
    ``wp.to_torch`` views of the rollout's gradient arrays (cloned, as the next rollout reuses them).
    """

    @staticmethod
    def forward(ctx, rollout: DiffRollout, actions: torch.Tensor, body_mass: torch.Tensor) -> torch.Tensor:
        expected = (rollout.config.steps, rollout.num_worlds, 8)
        if tuple(actions.shape) != expected or actions.dtype != torch.float32:
            raise ValueError(f"actions must be float32 of shape {expected}, got {actions.dtype} {tuple(actions.shape)}")
        ctx.rollout = rollout
        ctx.save_for_backward(actions, body_mass)
        loss = RolloutLoss._record(rollout, actions, body_mass)
        ctx.generation = rollout.generation
        return wp.to_torch(loss).clone()

    @staticmethod
    def _record(rollout: DiffRollout, actions: torch.Tensor, body_mass: torch.Tensor) -> wp.array:
        with torch.no_grad():
            wp.to_torch(rollout.model.body_mass).copy_(body_mass)
        rollout.actions = wp.from_torch(actions.detach().contiguous(), requires_grad=True)
        return rollout.forward()

    @staticmethod
    def backward(ctx, loss_grad: torch.Tensor):
        rollout = ctx.rollout
        if rollout.generation != ctx.generation:  # the rollout ran again since: record this one anew
            RolloutLoss._record(rollout, *ctx.saved_tensors)
            ctx.generation = rollout.generation
        rollout.backward(wp.from_torch(loss_grad.detach().float().contiguous()))
        return None, wp.to_torch(rollout.actions.grad).clone(), wp.to_torch(rollout.model.body_mass.grad).clone()
