"""One evaluation round: every world runs its first episode with a deterministic policy.

The one place that counts "success by blocks x handovers": the trainer's periodic evaluation
(:meth:`train.evaluation.periodic.PeriodicEvaluation.evaluate`) and ``python -m train.evaluate`` both call
:func:`first_episodes` and bin its episodes with :func:`stratum_table`.

Nothing syncs with the host per step (the running episode's block and handover counts are read
on the device before the step, whose auto-reset overwrites them for finished worlds), except the
``finished.all()`` check every ``check_every`` steps and, when asked, the body poses of a few
recorded worlds.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from bimanual_newton.config import finger_force_limit
from bimanual_newton.contract import VecEnv


@dataclass
class Round:
    """Each world's first episode of one round (all (N,) or (N, K, ...) tensors on the env's device)."""

    objects: torch.Tensor
    """(N,) int64 blocks in play."""
    handovers: torch.Tensor
    """(N,) int64 blocks whose goal is on the other table (the env's ``num_handovers``)."""
    success: torch.Tensor
    """(N,) bool every active block within d_eps of its goal at the episode's last step."""
    length: torch.Tensor
    """(N,) int64 control steps of the episode."""
    end_reason: torch.Tensor
    """(N,) int64 ``scenes.layout.END_REASONS`` code."""
    start_positions: torch.Tensor
    """(N, K, 3) block positions of the first observation (scene frame)."""
    start_goals: torch.Tensor
    """(N, K, 3) goals of the first observation."""
    final_positions: torch.Tensor
    """(N, K, 3) block positions of the episode's final observation."""
    final_goals: torch.Tensor
    """(N, K, 3) goals of the final observation."""
    mask: torch.Tensor
    """(N, K) 1.0 for the slots in play."""
    finished: torch.Tensor
    """(N,) bool the world finished its first episode within ``env.max_episode_length`` steps (only
    those are counted)."""
    steps: int
    """Env steps the round took."""
    frames: np.ndarray | None = None
    """(steps, B, 7) poses of the recorded bodies before each step (``record_bodies``), or None."""
    record_bodies: np.ndarray | None = None
    """(B,) model body indices of ``frames``' columns."""
    over_force_steps: torch.Tensor | None = None
    """(N,) int64 steps of the episode with a finger pressing past ``SafetyConfig.finger_force_limit``
    (None: the env measures no finger forces)."""


Policy = Callable[[object], torch.Tensor]
"""``policy(obs) -> (N, 8)`` actions; may have ``reset(mask=None)`` (a scripted expert's state)."""


@torch.no_grad()
def first_episodes(env: VecEnv, policy: Policy, check_every: int = 16, record_bodies: np.ndarray | None = None) -> Round:
    """Reset every world, step until each has finished its first episode (at most
    ``env.max_episode_length`` steps) and return those episodes.

    ``finished.all()`` is read every ``check_every`` steps (one host sync each; 0: always the full
    length): later steps would count nothing. ``record_bodies`` (model body indices) records
    the poses of those bodies before every step (forward kinematics of ``env.sim.state_0.joint_q``,
    one copy each): frame t is the state the policy acted on at step t + 1, so an episode of length
    L is frames[:L].
    """
    obs = env.reset()
    reset = getattr(policy, "reset", None)
    if reset is not None:
        reset()
    n, dev = env.num_envs, obs.tokens.device
    info = env.info
    long = dict(dtype=torch.long, device=dev)
    objects, handovers, length, ends = (torch.zeros(n, **long) for _ in range(4))
    success = torch.zeros(n, dtype=torch.bool, device=dev)
    finished = torch.zeros(n, dtype=torch.bool, device=dev)
    start_positions, start_goals = obs.achieved_goal.clone(), obs.desired_goal.clone()
    mask = obs.object_mask.clone()
    final_positions, final_goals = torch.zeros_like(start_positions), torch.zeros_like(start_goals)
    force_limit = finger_force_limit(env.config)
    over_force = torch.zeros(n, **long) if force_limit is not None else None
    frames = []
    step = 0
    for step in range(1, int(env.max_episode_length) + 1):
        if record_bodies is not None:  # body_q from joint_q: a reset writes joint coordinates only
            env.sim.forward_kinematics()
            frames.append(env.sim.state_0.body_q.numpy()[record_bodies].copy())
        # The running episode's counts (the step's auto-reset overwrites them for finished worlds).
        num_objects = info["num_objects"].long().clone()
        num_handovers = info["num_handovers"].long().clone()
        obs, _, terminated, truncated, info = env.step(policy(obs))
        done = terminated | truncated
        if over_force is not None:  # this step belongs to the first episode of every world not finished before it
            over_force += (~finished & (info["pressing_force"] > force_limit)).long()
        new = done & ~finished
        objects = torch.where(new, num_objects, objects)
        handovers = torch.where(new, num_handovers, handovers)
        success = torch.where(new, info["success"].bool(), success)
        length = torch.where(new, info["episode_length"].long(), length)
        ends = torch.where(new, info["end_reason"].long(), ends)
        final = info["final_observation"]
        final_positions = torch.where(new.view(-1, 1, 1), final.achieved_goal, final_positions)
        final_goals = torch.where(new.view(-1, 1, 1), final.desired_goal, final_goals)
        finished |= new
        if reset is not None:
            reset(done)
        if check_every > 0 and step % check_every == 0 and bool(finished.all()):
            break
    return Round(objects, handovers, success, length, ends, start_positions, start_goals, final_positions,
                 final_goals, mask, finished, step, np.stack(frames) if frames else None, record_bodies, over_force)


def stratum_table(episodes: Round, max_objects: int) -> torch.Tensor:
    """(K+1, K+1, 2) [objects, handovers] = (successes, episodes) of a round's finished episodes."""
    k = max_objects
    table = torch.zeros(k + 1, k + 1, 2, device=episodes.objects.device)
    index = (episodes.objects.clamp(0, k), episodes.handovers.clamp(0, k))
    values = torch.stack((episodes.success.float(), torch.ones_like(episodes.success, dtype=torch.float32)), -1)
    table.index_put_(index, values * episodes.finished.unsqueeze(-1), accumulate=True)
    return table
