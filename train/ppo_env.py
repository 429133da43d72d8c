"""The PPO baseline's env: rsl-rl's ``VecEnv`` over our env, with the sparse reward unchanged or
an optional dense shaping added (off by default).

Shaping (``ShapingConfig.enabled``), from the state after the step (``info["final_observation"]``,
which the env writes for every world before any reset) in the scene frame, per world::

    r = r_sparse - reach_weight * mean_{k in F} min_arm |tcp_arm - p_k|
                 - goal_weight  * mean_{k in A} |p_k - g_k|

with A the active blocks, F those of A farther than ``TaskConfig.success_distance`` from their
goal (the reach term is 0 when F is empty), p_k block k's position, g_k its goal, tcp_arm each
arm's TCP, distances in metres. r_sparse is the env's reward, -(blocks of A off their goal) / |A|.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from bimanual_newton.contract import Observation
from bimanual_newton.vecenv import RslRlVecEnv
from scenes.spaces import TCP_POS


@dataclass(frozen=True)
class ShapingConfig:
    """Dense shaping on top of the sparse reward (module docstring); off by default."""

    enabled: bool = False
    reach_weight: float = 0.5
    """Per metre of the nearest TCP's distance to the blocks not at their goal (mean over them)."""
    goal_weight: float = 1.0
    """Per metre of block-to-goal distance (mean over the active blocks)."""

    def __post_init__(self):
        for name in ("reach_weight", "goal_weight"):
            if not 0.0 <= getattr(self, name) <= 100.0:
                raise ValueError(f"ShapingConfig.{name} must be in [0, 100], got {getattr(self, name)}")


def shaping_term(obs: Observation, success_distance: float, config: ShapingConfig) -> torch.Tensor:
    """(N,) the shaping added to the sparse reward for the post-step observation ``obs`` (<= 0)."""
    blocks, goals = obs.achieved_goal, obs.desired_goal  # (N, K, 3)
    active = obs.object_mask > 0.5  # (N, K)
    to_goal = torch.linalg.vector_norm(blocks - goals, dim=-1)  # (N, K)
    tcp = obs.robot[..., TCP_POS]  # (N, 2, 3)
    to_hand = torch.linalg.vector_norm(blocks.unsqueeze(2) - tcp.unsqueeze(1), dim=-1).amin(-1)  # (N, K)
    far = active & (to_goal > success_distance)

    def masked_mean(x, mask):
        return (x * mask).sum(-1) / mask.sum(-1).clamp(min=1)

    return -config.reach_weight * masked_mean(to_hand, far) - config.goal_weight * masked_mean(to_goal, active)


class PPOVecEnv(RslRlVecEnv):
    """:class:`~bimanual_newton.vecenv.RslRlVecEnv` with optional shaping and a running reward sum.

    Args:
        env: The env to wrap.
        shaping: Dense shaping (default off: the env's own reward tensor is passed through).
    """

    def __init__(self, env, shaping: ShapingConfig | None = None):
        self.shaping = shaping or ShapingConfig()
        if self.shaping.enabled and env.config.task.hide_partner_arm:
            raise ValueError("ShapingConfig.enabled needs both TCPs in the observation: TaskConfig.hide_partner_arm "
                             "must be False")
        super().__init__(env)
        self.reward_sum = torch.zeros((), dtype=torch.float64, device=self.device)
        """Sum of the rewards returned since :meth:`take_mean_reward` (on the device, no sync)."""
        self.reward_count = 0

    def step(self, actions: torch.Tensor):
        obs, reward, dones, extras = super().step(actions)
        if self.shaping.enabled:
            after = self.env.info["final_observation"]  # every world's post-step state
            reward = reward + shaping_term(after, self.env.config.task.success_distance, self.shaping)
        self.reward_sum += reward.sum(dtype=torch.float64)
        self.reward_count += reward.numel()
        return obs, reward, dones, extras

    def take_mean_reward(self) -> float:
        """Mean reward per world-step since the last call (one host read), then restart the sum."""
        mean = float(self.reward_sum) / max(self.reward_count, 1)
        self.reward_sum.zero_()
        self.reward_count = 0
        return mean
