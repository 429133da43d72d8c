"""The env's device buffers, grouped by what they hold: observations, episode state, step outputs.

Every field is a Warp array with one row per world (N); K = object slots. The env's kernels
read and write only these (and the simulation's model, state and control).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import warp as wp

from kernels.observations import Observations, observations
from kernels.reset import EpisodeStart
from kernels.structs import struct_from
from kernels.task import EpisodeCounters, StepReport
from scenes import spaces
from scenes.layout import NUM_ARMS

from .contract import Observation


class ObservationBuffers:
    """The Warp arrays behind an :class:`Observation`."""

    def __init__(self, n: int, k: int, device):
        def z(*shape):
            return wp.zeros(shape, dtype=wp.float32, device=device)

        self.robot = z(n, NUM_ARMS, spaces.ARM_STATE_DIM)
        self.objects = z(n, k, spaces.OBJECT_DIM)
        self.desired = z(n, k, spaces.GOAL_DIM)
        self.achieved = z(n, k, spaces.GOAL_DIM)
        self.mask = z(n, k)
        self.tokens = z(n, k, spaces.TOKEN_DIM)
        self.policy = z(n, spaces.policy_dim(k))
        self.arrays: Observations = observations(**self.outputs())
        """The same arrays as the observation kernel's one argument (``kernels.observations.Observations``)."""

    def outputs(self) -> dict[str, wp.array]:
        """The arrays by their names in ``kernels.observations.Observations``."""
        return dict(robot=self.robot, objects=self.objects, desired=self.desired, achieved=self.achieved,
                    mask=self.mask, tokens=self.tokens, policy=self.policy)

    def torch(self) -> Observation:
        t = wp.to_torch
        return Observation(policy=t(self.policy), robot=t(self.robot), objects=t(self.objects),
                           desired_goal=t(self.desired), achieved_goal=t(self.achieved),
                           object_mask=t(self.mask), tokens=t(self.tokens))


@dataclass
class EpisodeState:
    """Per-world state of the running episodes (besides the physics state)."""

    actions: wp.array  # (N, 8) float32 last actions
    tcp_target: wp.array  # (N, 2) vec3 filtered TCP target (world) = the action filter's state
    tcp_target_rot: wp.array  # (N, 2) quat held TCP orientation (world)
    tcp_prev: wp.array  # (N, 2) vec3 TCP position of the previous control step
    tcp_vel: wp.array  # (N, 2) vec3 TCP velocity over the last control step [m/s]
    goals: wp.array  # (N, K) vec3 goal positions (world); parked slots: their park position
    num_objects: wp.array  # (N,) int32 blocks in play
    num_handovers: wp.array  # (N,) int32 blocks whose goal is on the other table
    object_table: wp.array  # (N, K) int32 start table, -1 parked
    goal_table: wp.array  # (N, K) int32 goal table, -1 parked
    episode_index: wp.array  # (N,) int32 episodes started so far (the reset RNG counter)
    episode_step: wp.array  # (N,) int32 control steps in the episode
    success_steps: wp.array  # (N,) int32 consecutive steps with every block at its goal
    idle_count: wp.array  # (N,) int32 consecutive steps in which no block moved
    last_object_pos: wp.array  # (N, K) vec3 block positions at the previous step
    episode_counts: wp.array
    """(N,) int32 1: the running episode counts for the success statistics and curricula; 0 once its step
    counter was set from outside (e.g. rsl-rl's ``init_at_random_ep_len``: a cut-short episode is no
    evidence of the policy's skill)."""
    table_gap: wp.array  # (N,) float32 the episode's gap between the tables [m] (the simulation poses it)
    base_offset: wp.array  # (N, 2) vec3 each arm's base offset (forward, left [m], yaw [rad]) in its own frame
    object_active: wp.array  # (N, K) int32 1: the block is in play, 0: its slot is parked

    def counters(self) -> EpisodeCounters:
        """The episode counters as the task kernels' one argument (``kernels.task.EpisodeCounters``)."""
        return struct_from(EpisodeCounters, self)

    def episode_start(self) -> EpisodeStart:
        """The arrays a reset writes as its one argument (``kernels.reset.EpisodeStart``)."""
        return struct_from(EpisodeStart, self)

    @classmethod
    def allocate(cls, n: int, k: int, device, gap: float = 0.0) -> EpisodeState:
        """Zeroed state of ``n`` worlds of ``k`` slots, every table gap ``gap`` [m] until a reset draws one."""
        def z(shape, dtype):
            return wp.zeros(shape, dtype=dtype, device=device)

        return cls(
            actions=z((n, spaces.ACTION_DIM), wp.float32), tcp_target=z((n, NUM_ARMS), wp.vec3),
            tcp_target_rot=z((n, NUM_ARMS), wp.quat), tcp_prev=z((n, NUM_ARMS), wp.vec3),
            tcp_vel=z((n, NUM_ARMS), wp.vec3), goals=z((n, k), wp.vec3), num_objects=z(n, wp.int32),
            num_handovers=z(n, wp.int32), object_table=z((n, k), wp.int32), goal_table=z((n, k), wp.int32),
            episode_index=z(n, wp.int32), episode_step=z(n, wp.int32), success_steps=z(n, wp.int32),
            idle_count=z(n, wp.int32), last_object_pos=z((n, k), wp.vec3),
            episode_counts=wp.ones(n, dtype=wp.int32, device=device),
            table_gap=wp.full(n, gap, dtype=wp.float32, device=device), base_offset=z((n, NUM_ARMS), wp.vec3),
            object_active=z((n, k), wp.int32),
        )


@dataclass
class StepOutputs:
    """What one control step reports per world (overwritten by the next step)."""

    reward: wp.array  # (N,) float32
    success: wp.array  # (N,) bool every block at its goal
    terminated: wp.array  # (N,) bool
    truncated: wp.array  # (N,) bool
    done: wp.array  # (N,) int32 1: reset this world now
    episode_length: wp.array  # (N,) int32 steps in the episode so far, including this one
    end_reason: wp.array  # (N,) int32 kernels.task.END_* code (END_NONE: the episode goes on)
    count_finished: wp.array  # (N,) int32 1: an episode that counts for the statistics ended
    pressing_force: wp.array  # (N,) float32 largest upward contact force on a finger [N] (SafetyConfig on; else 0)
    safety_cost: wp.array  # (N,) float32 force cost taken off this step's reward (SafetyConfig on; else 0)

    def report(self) -> StepReport:
        """The task kernel's outputs as its one argument (``kernels.task.StepReport``)."""
        return struct_from(StepReport, self)

    @classmethod
    def allocate(cls, n: int, device) -> StepOutputs:
        dtypes = {"reward": wp.float32, "success": wp.bool, "terminated": wp.bool, "truncated": wp.bool,
                  "pressing_force": wp.float32, "safety_cost": wp.float32}
        return cls(**{f.name: wp.zeros(n, dtype=dtypes.get(f.name, wp.int32), device=device) for f in fields(cls)})
