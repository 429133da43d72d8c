"""The bimanual handover-and-rearrangement environment: N worlds, all on the device.

``reset()`` and ``step(actions)`` only launch Warp kernels on the env's buffers; every
returned tensor is a zero-copy torch view (``wp.to_torch``) of a Warp array that those
kernels write in place. On CUDA one control step (actions, IK, physics substeps, task,
observations, auto-reset of finished worlds, curriculum) is one CUDA graph replay, with no
host synchronisation. Finished worlds restart inside ``step``; the observation they ended
with is in ``info["final_observation"]``.
"""

from __future__ import annotations

import contextlib

import torch
import warp as wp

from kernels.actions import action_inputs, action_rule, apply_actions, smooth_tcp_targets, start_substep_targets
from kernels.curriculum import (PACING_COUNTS, PACING_OPEN, PACING_STEPS, accumulate_episode_stats,
                                count_cohort_episodes, opened_pacing)
from kernels.observations import ObserveStage, observation_layout, observe_state, observe_tcp_motion, observe_worlds
from kernels.reset import ResetStage, restart_worlds
from kernels.safety import force_rule, penalise_finger_forces
from kernels.task import block_goals, evaluate_task, task_rule
from scenes import spaces
from scenes.panda import PAD_HALF_HEIGHT
from scenes.scene import build_scene

from .arm_ik import ArmIK, down_rotation_in_base
from .buffers import EpisodeState, ObservationBuffers, StepOutputs
from .config import EnvConfig
from .contract import Observation
from .curriculum import advance_curricula, curriculum_dict, curriculum_rules, initial_curriculum
from .episodes import episode_sampling
from .sim import Simulation, resolve_device

__all__ = ["BimanualEnv", "Observation", "make_env"]


class BimanualEnv:
    """N worlds of the two-Panda handover and rearrangement task.

    Args:
        num_envs: Number of worlds.
        device: ``"cpu"``, ``"cuda"``/``"cuda:N"``, or None for CUDA when available.
        config: Everything else; defaults follow the paper.
    """

    def __init__(self, num_envs: int, device: str | None = None, config: EnvConfig | None = None):
        self.config = cfg = config or EnvConfig()
        self.device = resolve_device(device)
        self.num_envs = n = int(num_envs)
        scene = build_scene(n, cfg.scene, self.device)
        self.episode = EpisodeState.allocate(n, cfg.scene.max_objects, scene.model.device, gap=scene.gap)
        """Per-world episode state (actions, TCP targets, goals, counters, the layout the simulation poses)."""
        self.sim = Simulation(scene, cfg.sim, measure_finger_forces=cfg.safety.enabled, episode=self.episode)
        self.sim.use_graph = False  # the env captures its whole step instead
        self.ik = ArmIK(self.sim, cfg.ik)
        self.max_objects = k = cfg.scene.max_objects
        self.num_actions = spaces.ACTION_DIM
        limit_objects = k if cfg.task.time_limit_per_slot else int(cfg.curriculum.objects_final)
        self.max_episode_length = cfg.task.steps_per_object * limit_objects
        dev = self.sim.device

        self.outputs = StepOutputs.allocate(n, dev)
        """What the last control step reported per world."""
        self.obs_buf = ObservationBuffers(n, k, dev)
        self.final_obs_buf = ObservationBuffers(n, k, dev)
        """The observation each world ended the last step with (before a reset overwrote ``obs_buf``)."""
        # Curricula and success statistics per (object count, handover count).
        self.curriculum_buf = initial_curriculum(cfg.curriculum, device=dev)
        self.curriculum_stats_buf = wp.zeros((k + 1, k + 1, 2), dtype=wp.float32, device=dev)
        self.episode_stats_buf = wp.zeros((k + 1, k + 1, 2), dtype=wp.float32, device=dev)
        """Success/episode counts per (objects, handovers) since :meth:`clear_episode_stats`."""
        self.curriculum_pacing_buf = opened_pacing(dev)
        """The curricula's cohort window (``kernels.curriculum.PACING_*``)."""
        self.in_cohort = wp.zeros(n, dtype=wp.int32, device=dev)
        """(N,) 1: the world's running episode belongs to the curricula's cohort."""
        # The contract's torch views of the three (``bimanual_newton.contract.VecEnv``).
        self.curriculum = wp.to_torch(self.curriculum_buf)
        self.curriculum_stats = wp.to_torch(self.curriculum_stats_buf)
        self.episode_stats = wp.to_torch(self.episode_stats_buf)
        self.curriculum_pacing = wp.to_torch(self.curriculum_pacing_buf)
        self._curriculum_rules = curriculum_rules(cfg.curriculum)
        self._force_rule = force_rule(cfg.safety)
        self._action_rule = action_rule(cfg.action, self.sim.config.control_dt, cfg.scene.panda.arm_drive)
        self.advance_curriculum_in_step = True
        """False: the step only counts episodes; :meth:`advance_curriculum` moves the curricula."""
        self._sampling = episode_sampling(cfg, park_position=self.sim.park_position, dh=self.ik.dh,
                                          tcp_in_link7=self.ik.tcp_in_link7, device=dev)
        self.substep_target = (wp.zeros((n, 2), dtype=wp.vec3, device=dev) if cfg.action.substep_ik else None)
        """(N, 2) this substep's TCP target under ``ActionConfig.substep_ik`` (None: one IK per control step)."""
        self._no_worlds = wp.zeros(n, dtype=wp.int32, device=dev)
        self._all_worlds = wp.ones(n, dtype=wp.int32, device=dev)
        self._build_kernel_arguments()

        self._graph = None
        self._obs = self.obs_buf.torch()
        self._final_obs = self.final_obs_buf.torch()
        self._actions_t = wp.to_torch(self.episode.actions)
        out = self.outputs
        self.info = {
            "success": wp.to_torch(out.success),
            "num_objects": wp.to_torch(self.episode.num_objects),
            "num_handovers": wp.to_torch(self.episode.num_handovers),
            "episode_length": wp.to_torch(out.episode_length),
            "final_observation": self._final_obs,
            "curriculum": self.curriculum,
            "table_gap": wp.to_torch(self.episode.table_gap),  # of the episode now running
            "end_reason": wp.to_torch(out.end_reason),  # scenes.layout.END_REASONS[code]; 0 while running
            "safety_cost": wp.to_torch(out.safety_cost),  # taken off the reward (SafetyConfig); 0 when off
            "pressing_force": wp.to_torch(out.pressing_force),  # largest upward finger force [N]; 0 when off
        }
        # On CUDA the env works on a stream of its own: CUDA cannot capture a graph on torch's
        # legacy default stream. Device-side waits order it with the caller's stream (no host sync).
        self._torch_stream = None
        self._stream = None
        if wp.get_device(dev).is_cuda:
            self._torch_stream = torch.cuda.Stream(device=wp.device_to_torch(dev))
            self._stream = wp.stream_from_torch(self._torch_stream)
        self.use_graph = cfg.sim.use_cuda_graph and self._stream is not None
        """Replay one CUDA graph per step (set False to launch kernels one by one, e.g. to profile)."""

    # --- public API -----------------------------------------------------------------
    @property
    def torch_device(self) -> torch.device:
        return wp.device_to_torch(self.sim.device)

    @property
    def curriculum_values(self) -> dict[str, float]:
        """Current table gap, opposite-goal probability and object count (reads the device)."""
        return curriculum_dict(self.curriculum_buf.numpy().tolist())

    def reset(self) -> Observation:
        """Start a new episode in every world; the curricula's cohort restarts with them."""
        self.restart_cohort()
        with self._scoped_stream():
            self._reset_worlds(self._all_worlds)
        return self._obs

    def step(self, actions: torch.Tensor):
        """Apply ``actions`` (N, 8) in [-1, 1] for one control step.

        Returns:
            (observation, reward (N,), terminated (N,), truncated (N,), info); all torch views
            that the next call overwrites.
        """
        if actions.shape != (self.num_envs, self.num_actions):
            raise ValueError(f"actions must have shape ({self.num_envs}, {self.num_actions}), got {tuple(actions.shape)}")
        with torch.no_grad():
            self._actions_t.copy_(actions)
        with self._scoped_stream():
            if not self.use_graph:
                self._step_body()
            else:
                if self._graph is None:
                    with wp.ScopedCapture(device=self.sim.device, stream=self._stream) as capture:
                        self._step_body()
                    self._graph = capture.graph
                wp.capture_launch(self._graph, stream=self._stream)
        t, out = wp.to_torch, self.outputs
        return self._obs, t(out.reward), t(out.terminated), t(out.truncated), self.info

    def refresh_observations(self) -> Observation:
        """Recompute TCP poses and observations from the current state (after editing it by hand)."""
        with self._scoped_stream():
            self.ik.forward()
            self._compute_observations(self.obs_buf)
        return self._obs

    def clear_episode_stats(self):
        self.episode_stats_buf.zero_()

    def restart_cohort(self):
        """Open a new cohort window now, with empty statistics: the running episodes leave the
        cohort (a full reset cuts them, so they could never end as counted). Decision counts stay."""
        with torch.no_grad():
            wp.to_torch(self.in_cohort).zero_()
            self.curriculum_stats.zero_()
            self.curriculum_pacing[list(PACING_COUNTS)] = 0.0
            self.curriculum_pacing[PACING_STEPS] = 0.0
            self.curriculum_pacing[PACING_OPEN] = 1.0

    def advance_curriculum(self, stats: wp.array | torch.Tensor, pacing: wp.array | torch.Tensor):
        """One pacing step of the curriculum rules on ``stats`` and ``pacing`` (e.g. summed over
        training processes) instead of the env's own; they change as the in-step rule changes its own.

        Set ``advance_curriculum_in_step = False`` before the first :meth:`step` (the CUDA graph
        freezes it) so that only these calls move the curricula."""
        if isinstance(stats, torch.Tensor):
            stats = wp.from_torch(stats)
        if isinstance(pacing, torch.Tensor):
            pacing = wp.from_torch(pacing)
        with self._scoped_stream():
            advance_curricula(self.config.curriculum, rules=self._curriculum_rules, stats=stats,
                              curriculum=self.curriculum_buf, pacing=pacing)

    # --- one control step -----------------------------------------------------------
    def _scoped_stream(self):
        return _EnvStream(self._torch_stream, self._stream) if self._stream is not None else contextlib.nullcontext()

    def _step_body(self, physics: bool = True):
        """One control step's launches; ``physics=False`` leaves out the substeps (to time the rest)."""
        self._apply_actions()
        if physics and self.substep_target is not None:
            start_substep_targets(tcp_pose=self.ik.tcp_pose, substep_target=self.substep_target)
            self.sim.simulate(before_substep=self._substep_ik)
        else:
            self.ik.solve(self.episode.tcp_target, self.episode.tcp_target_rot)
            if physics:
                self.sim.simulate()
        self.ik.forward()
        self._update_tcp_motion(self._no_worlds, update_unmasked=True)
        self._evaluate_task()
        if physics and self.config.safety.enabled:
            penalise_finger_forces(finger_force=self.sim.finger_force, rule=self._force_rule,
                                   pressing_force=self.outputs.pressing_force, safety_cost=self.outputs.safety_cost,
                                   reward=self.outputs.reward)
        # The observation each world ended this step with; the reset then writes obs_buf for all.
        self._compute_observations(self.final_obs_buf)
        self._count_finished_episodes()
        self._reset_worlds(self.outputs.done)

    def _build_kernel_arguments(self):
        """The kernels' structs, built once from the configs and the env's buffers (none of which is ever
        reassigned; the physics state, double-buffered, is passed to each launch instead)."""
        sim, idx, ep, t, top = self.sim, self.sim.scene.indices, self.episode, self.config.task, self.config.scene.table_top
        self._action_inputs = action_inputs(rule=self._action_rule, layout=sim.layout, table_gap=ep.table_gap,
                                            tcp_vel=ep.tcp_vel, arm_q_start=idx.arm_q_start)
        self._task_rule = task_rule(t, fall_z=top - t.fall_height, table_hit_z=top + PAD_HALF_HEIGHT + t.table_contact_height)
        self._blocks = block_goals(object_active=ep.object_active, goals=ep.goals, num_objects=ep.num_objects)
        self._counters = ep.counters()
        self._report = self.outputs.report()
        self._episode_start = ep.episode_start()
        self._reset_stage = ResetStage(
            curriculum=self.curriculum_buf, sampling=self._sampling, index=sim.world_indices, episode=self._episode_start,
            joint_target_q=sim.control.joint_target_q, layout=sim.layout, joint_X_p=sim.model.joint_X_p,
            arm_root_joint=idx.arm_root_joint, rot_in_base=down_rotation_in_base(), tcp_target_rot=ep.tcp_target_rot,
            object_q_start=idx.object_q_start, counters=self._counters, blocks=self._blocks,
            success_distance=t.success_distance, in_cohort=self.in_cohort, pacing=self.curriculum_pacing_buf)
        observations = observation_layout(
            arm_q_start=idx.arm_q_start, object_q_start=idx.object_q_start, object_active=ep.object_active,
            table_top=top, hide_partner_arm=t.hide_partner_arm)
        self._observe_stage = ObserveStage(
            arm_q_start=idx.arm_q_start, arm_root_joint=idx.arm_root_joint, joint_X_p=sim.model.joint_X_p, dh=self.ik.dh,
            tcp_in_link7=self.ik.tcp_in_link7, tcp_pose=self.ik.tcp_pose, inv_control_dt=1.0 / sim.config.control_dt,
            tcp_prev=ep.tcp_prev, tcp_vel=ep.tcp_vel, tcp_target=ep.tcp_target, goals=ep.goals, layout=observations)

    def _substep_ik(self):
        """Before each substep (``ActionConfig.substep_ik``): the target a share closer to the command, then its IK."""
        smooth_tcp_targets(tcp_target=self.episode.tcp_target, weight=self.config.action.substep_smoothing,
                           substep_target=self.substep_target)
        self.ik.solve(self.substep_target, self.episode.tcp_target_rot)

    def _apply_actions(self):
        sim, ep = self.sim, self.episode
        apply_actions(actions=ep.actions, tcp_pose=self.ik.tcp_pose, inputs=self._action_inputs,
                      joint_q=sim.state_0.joint_q, tcp_target=ep.tcp_target, joint_target_q=sim.control.joint_target_q)

    def _evaluate_task(self):
        evaluate_task(joint_q=self.sim.state_0.joint_q, tcp_pose=self.ik.tcp_pose,
                      object_q_start=self.sim.scene.indices.object_q_start, blocks=self._blocks, rule=self._task_rule,
                      counters=self._counters, report=self._report)

    def _compute_observations(self, buf: ObservationBuffers):
        observe_state(joint_q=self.sim.state_0.joint_q, stage=self._observe_stage, out=buf.arrays)

    def _update_tcp_motion(self, reset_mask: wp.array, update_unmasked: bool):
        observe_tcp_motion(stage=self._observe_stage, reset_mask=reset_mask, update_unmasked=update_unmasked)

    def _count_finished_episodes(self):
        """Add the episodes that ended this step to the statistics, then let the curricula advance."""
        ep, out = self.episode, self.outputs
        accumulate_episode_stats(count_mask=out.count_finished, success=out.success, num_objects=ep.num_objects,
                                 num_handovers=ep.num_handovers, stats=self.episode_stats_buf)
        count_cohort_episodes(done=out.done, count_mask=out.count_finished, success=out.success,
                              num_objects=ep.num_objects, num_handovers=ep.num_handovers, in_cohort=self.in_cohort,
                              stats=self.curriculum_stats_buf, pacing=self.curriculum_pacing_buf)
        if self.advance_curriculum_in_step:
            advance_curricula(self.config.curriculum, rules=self._curriculum_rules, stats=self.curriculum_stats_buf,
                              curriculum=self.curriculum_buf, pacing=self.curriculum_pacing_buf)

    def _reset_worlds(self, mask: wp.array):
        """Restart the masked worlds: new episode, layout, TCP targets, counters, observations."""
        state = self.sim.state_0
        restart_worlds(reset_mask=mask, joint_q=state.joint_q, joint_qd=state.joint_qd,
                       qacc_warmstart=self.sim.solver.mjw_data.qacc_warmstart, stage=self._reset_stage)
        observe_worlds(joint_q=state.joint_q, reset_mask=mask, stage=self._observe_stage, out=self.obs_buf.arrays)


class _EnvStream:
    """Run Warp work on the env's stream, ordered after and before the caller's torch stream."""

    def __init__(self, torch_stream: torch.cuda.Stream, stream: wp.Stream):
        self.torch_stream, self.scoped = torch_stream, wp.ScopedStream(stream)

    def __enter__(self):
        self.caller = torch.cuda.current_stream(self.torch_stream.device)
        self.torch_stream.wait_stream(self.caller)
        self.scoped.__enter__()
        return self

    def __exit__(self, *exc):
        self.scoped.__exit__(*exc)
        self.caller.wait_stream(self.torch_stream)
        return False


def make_env(num_envs: int, device: str | None = None, config: EnvConfig | None = None) -> BimanualEnv:
    """Build a :class:`BimanualEnv` (the public entry point)."""
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    return BimanualEnv(num_envs, device=device, config=config)
