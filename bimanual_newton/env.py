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

from dataclasses import dataclass

import torch
import warp as wp

import kernels.curriculum as curriculum_kernels
import kernels.reset as reset_kernels
from kernels.actions import apply_actions, set_target_rotation
from kernels.observations import compute_observations, update_tcp_motion
from kernels.task import begin_episodes, evaluate_task
from scenes.panda import FINGER_TRAVEL, PAD_HALF_HEIGHT
from scenes.scene import NUM_ARMS, READY_Q, build_scene

from . import spaces
from .arm_ik import ArmIK, down_rotation_in_base
from .config import EnvConfig
from .sim import Simulation, resolve_device


@dataclass
class Observation:
    """Torch views of the observation buffers (layout: :mod:`bimanual_newton.spaces`)."""

    policy: torch.Tensor
    robot: torch.Tensor
    objects: torch.Tensor
    desired_goal: torch.Tensor
    achieved_goal: torch.Tensor
    object_mask: torch.Tensor
    tokens: torch.Tensor

    def as_dict(self) -> dict[str, torch.Tensor]:
        return dict(self.__dict__)


class _ObservationBuffers:
    """The Warp arrays behind an :class:`Observation`."""

    def __init__(self, n: int, k: int, device):
        z = lambda *shape: wp.zeros(shape, dtype=wp.float32, device=device)  # noqa: E731
        self.robot = z(n, NUM_ARMS, spaces.ARM_STATE_DIM)
        self.objects = z(n, k, spaces.OBJECT_DIM)
        self.desired = z(n, k, spaces.GOAL_DIM)
        self.achieved = z(n, k, spaces.GOAL_DIM)
        self.mask = z(n, k)
        self.tokens = z(n, k, spaces.TOKEN_DIM)
        self.policy = z(n, spaces.policy_dim(k))

    def arrays(self) -> list[wp.array]:
        return [self.robot, self.objects, self.desired, self.achieved, self.mask, self.tokens, self.policy]

    def torch(self) -> Observation:
        t = wp.to_torch
        return Observation(policy=t(self.policy), robot=t(self.robot), objects=t(self.objects),
                           desired_goal=t(self.desired), achieved_goal=t(self.achieved),
                           object_mask=t(self.mask), tokens=t(self.tokens))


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
        self.sim = Simulation(build_scene(n, cfg.scene, self.device), cfg.sim)
        self.sim.use_graph = False  # the env captures its whole step instead
        self.ik = ArmIK(self.sim, cfg.ik)
        self.max_objects = k = cfg.scene.max_objects
        self.num_actions = spaces.ACTION_DIM
        self.max_episode_length = cfg.task.steps_per_object * int(cfg.curriculum.objects_final)
        dev = self.sim.device

        def zeros(shape, dtype):
            return wp.zeros(shape, dtype=dtype, device=dev)

        # Per-world episode state.
        self.actions = zeros((n, spaces.ACTION_DIM), wp.float32)
        self.tcp_target = zeros((n, NUM_ARMS), wp.vec3)
        self.tcp_target_rot = zeros((n, NUM_ARMS), wp.quat)
        self.tcp_prev = zeros((n, NUM_ARMS), wp.vec3)
        self.tcp_vel = zeros((n, NUM_ARMS), wp.vec3)
        self.goals = zeros((n, k), wp.vec3)
        self.num_objects = zeros(n, wp.int32)
        self.num_handovers = zeros(n, wp.int32)
        self.object_table = zeros((n, k), wp.int32)
        self.goal_table = zeros((n, k), wp.int32)
        self.episode_index = zeros(n, wp.int32)
        self.episode_step = zeros(n, wp.int32)
        self.success_steps = zeros(n, wp.int32)
        self.idle_count = zeros(n, wp.int32)
        self.last_object_pos = zeros((n, k), wp.vec3)
        # Step outputs.
        self.reward = zeros(n, wp.float32)
        self.success = zeros(n, wp.bool)
        self.terminated = zeros(n, wp.bool)
        self.truncated = zeros(n, wp.bool)
        self.done = zeros(n, wp.int32)
        self.episode_length = zeros(n, wp.int32)
        self.end_reason = zeros(n, wp.int32)
        self.episode_counts = wp.ones(n, dtype=wp.int32, device=dev)
        """(N,) 1: the running episode counts for the success statistics and curricula; 0 once its step
        counter was set from outside (e.g. rsl-rl's ``init_at_random_ep_len``: a cut-short episode is no
        evidence of the policy's skill)."""
        self._count_finished = zeros(n, wp.int32)
        self._no_worlds = zeros(n, wp.int32)
        self._all_worlds = wp.ones(n, dtype=wp.int32, device=dev)
        self.obs_buf = _ObservationBuffers(n, k, dev)
        self.final_obs_buf = _ObservationBuffers(n, k, dev)
        # Curricula and success statistics per (object count, handover count).
        self.curriculum = curriculum_kernels.init_curriculum(cfg.curriculum, device=dev)
        self.curriculum_stats = zeros((k + 1, k + 1, 2), wp.float32)
        self.episode_stats = zeros((k + 1, k + 1, 2), wp.float32)
        """Success/episode counts per (objects, handovers) since :meth:`clear_episode_stats`."""
        self.ready_q = wp.array(READY_Q, dtype=wp.float32, device=dev)

        self._graph = None
        self._obs = self.obs_buf.torch()
        self._final_obs = self.final_obs_buf.torch()
        self._actions_t = wp.to_torch(self.actions)
        self.info = {
            "success": wp.to_torch(self.success),
            "num_objects": wp.to_torch(self.num_objects),
            "num_handovers": wp.to_torch(self.num_handovers),
            "episode_length": wp.to_torch(self.episode_length),
            "final_observation": self._final_obs,
            "curriculum": wp.to_torch(self.curriculum),
            "table_gap": wp.to_torch(self.sim.table_gap),  # of the episode now running
            "end_reason": wp.to_torch(self.end_reason),  # kernels.task.END_REASONS[code]; 0 while running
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
        gap, opposite, objects = self.curriculum.numpy().tolist()
        return {"table_gap": gap, "opposite_goal_prob": opposite, "object_count": objects}

    def reset(self) -> Observation:
        """Start a new episode in every world."""
        with self._scoped_stream():
            self._reset_worlds(self._all_worlds, count_finished=False)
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
        t = wp.to_torch
        return self._obs, t(self.reward), t(self.terminated), t(self.truncated), self.info

    def refresh_observations(self) -> Observation:
        """Recompute TCP poses and observations from the current state (after editing it by hand)."""
        with self._scoped_stream():
            self.ik.forward()
            self._compute_observations(self.obs_buf)
        return self._obs

    def clear_episode_stats(self):
        self.episode_stats.zero_()

    # --- one control step -----------------------------------------------------------
    def _scoped_stream(self):
        return _EnvStream(self._torch_stream, self._stream) if self._stream is not None else contextlib.nullcontext()

    def _step_body(self, physics: bool = True):
        """One control step's launches; ``physics=False`` leaves out the substeps (to time the rest)."""
        cfg, sim, idx = self.config, self.sim, self.sim.scene.indices
        dev, n = sim.device, self.num_envs
        a = cfg.action
        wp.launch(apply_actions, dim=(n, NUM_ARMS), device=dev, inputs=[
            self.actions, self.ik.tcp_pose, sim.table_gap, idx.arm_q_start,
            a.max_tcp_speed * sim.config.control_dt, a.target_filter,
            wp.vec3(a.workspace_x[0], a.workspace_y[0], a.workspace_z[0]),
            wp.vec3(a.workspace_x[1], a.workspace_y[1], a.workspace_z[1]),
            cfg.scene.table_size[0], cfg.scene.table_top, FINGER_TRAVEL,
        ], outputs=[self.tcp_target, sim.control.joint_target_q])
        self.ik.solve(self.tcp_target, self.tcp_target_rot)
        if physics:
            sim.simulate()
        self.ik.forward()
        self._update_tcp_motion(self._no_worlds, update_unmasked=True)
        self._evaluate_task()
        # The observation each world ended this step with; _reset_worlds then writes obs_buf for all.
        self._compute_observations(self.final_obs_buf)
        self._reset_worlds(self.done, count_finished=True)

    def _evaluate_task(self):
        cfg, sim, idx = self.config, self.sim, self.sim.scene.indices
        t, top = cfg.task, cfg.scene.table_top
        wp.launch(evaluate_task, dim=self.num_envs, device=sim.device, inputs=[
            sim.state_0.joint_q, idx.object_q_start, sim.object_active, self.goals, self.num_objects,
            self.ik.tcp_pose, t.success_distance, t.steps_per_object, t.steps_after_success, t.idle_steps,
            t.idle_motion, top - t.fall_height, top + PAD_HALF_HEIGHT + t.table_contact_height,
            self.episode_step, self.success_steps, self.idle_count, self.last_object_pos, self.episode_counts,
        ], outputs=[self.reward, self.success, self.terminated, self.truncated, self.done, self.episode_length,
                    self.end_reason, self._count_finished])

    def _compute_observations(self, buf: _ObservationBuffers):
        sim, idx = self.sim, self.sim.scene.indices
        wp.launch(compute_observations, dim=self.num_envs, device=sim.device, inputs=[
            self.ik.tcp_pose, self.tcp_vel, sim.state_0.joint_q, idx.arm_q_start, idx.object_q_start,
            sim.object_active, self.goals, self.config.scene.table_top, int(self.config.task.hide_partner_arm),
        ], outputs=buf.arrays())

    def _update_tcp_motion(self, reset_mask: wp.array, update_unmasked: bool):
        wp.launch(update_tcp_motion, dim=(self.num_envs, NUM_ARMS), device=self.sim.device, inputs=[
            self.ik.tcp_pose, reset_mask, int(update_unmasked), 1.0 / self.sim.config.control_dt,
        ], outputs=[self.tcp_prev, self.tcp_vel, self.tcp_target])

    def _reset_worlds(self, mask: wp.array, count_finished: bool):
        """Restart the masked worlds: statistics, curriculum, new episode, layout, observations."""
        cfg, sim, idx = self.config, self.sim, self.sim.scene.indices
        if count_finished:
            for stats in (self.curriculum_stats, self.episode_stats):
                curriculum_kernels.accumulate_episode_stats(
                    count_mask=self._count_finished, success=self.success, num_objects=self.num_objects,
                    num_handovers=self.num_handovers, stats=stats)
            curriculum_kernels.advance_curriculum(
                config=cfg.curriculum, stats=self.curriculum_stats, curriculum=self.curriculum)
        reset_kernels.sample_episodes(
            reset_mask=mask, seed=cfg.seed, episode_index=self.episode_index, curriculum=self.curriculum,
            task=cfg.task, curriculum_config=cfg.curriculum, scene=cfg.scene, sim=sim, ik=self.ik,
            ready_q=self.ready_q, goals=self.goals, num_objects=self.num_objects,
            num_handovers=self.num_handovers, object_table=self.object_table, goal_table=self.goal_table,
        )
        sim.apply_layout(mask)
        wp.launch(set_target_rotation, dim=(self.num_envs, NUM_ARMS), device=sim.device,
                  inputs=[sim.model.joint_X_p, idx.arm_root_joint, down_rotation_in_base()],
                  outputs=[self.tcp_target_rot])
        reset_kernels.clear_solver_warmstart(reset_mask=mask, solver=sim.solver)
        wp.launch(begin_episodes, dim=self.num_envs, device=sim.device,
                  inputs=[mask, sim.state_0.joint_q, idx.object_q_start],
                  outputs=[self.episode_step, self.success_steps, self.idle_count, self.last_object_pos,
                           self.episode_counts])
        self.ik.forward()
        self._update_tcp_motion(mask, update_unmasked=False)
        self._compute_observations(self.obs_buf)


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
