"""The task's sparse reward and its goal sampler in torch, for the learner (relabelling, toy env).

The torch twin of the rule in :func:`kernels.task.evaluate_task`: after each step
``r = -#(active objects farther than d_eps from their goal) / m`` with ``m`` the number of
active objects (at least 1), and success when every active object is within ``d_eps``. The
distance ``d_eps`` is read from :class:`~bimanual_newton.config.TaskConfig` and the goal
regions from :class:`~scenes.config.SceneConfig`, so neither is written down a second time.

Positions are in the observation's scene frame (``spaces``: origin between the tables at
table-top height); distances are frame-independent, so world-frame positions work as well.
"""

from __future__ import annotations

import torch

from scenes.config import SceneConfig
from scenes.layout import resting_height

from .config import TaskConfig


def far_objects(achieved: torch.Tensor, desired: torch.Tensor, mask: torch.Tensor,
                success_distance: float) -> torch.Tensor:
    """(..., K) bool: active slots whose object is farther than ``success_distance`` [m] from its goal.

    Args:
        achieved: (..., K, 3) object positions [m].
        desired: (..., K, 3) goal positions [m], same frame.
        mask: (..., K) 1.0 for active slots.
    """
    distance = torch.linalg.vector_norm(achieved - desired, dim=-1)
    return (distance > success_distance) & (mask > 0.5)


def compute_reward(achieved: torch.Tensor, desired: torch.Tensor, mask: torch.Tensor,
                   task: TaskConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The env's reward and success for object positions against goals.

    Args:
        achieved: (..., K, 3) object positions after the step [m].
        desired: (..., K, 3) goals [m].
        mask: (..., K) 1.0 for active slots.
        task: the env's task config (``success_distance`` is d_eps).

    Returns:
        reward (...,) float in [-1, 0] and success (...,) bool.
    """
    far = far_objects(achieved, desired, mask, task.success_distance).sum(-1)
    m = (mask > 0.5).sum(-1).clamp(min=1)
    return -far.to(achieved.dtype) / m.to(achieved.dtype), far == 0


def goal_resting_height(scene: SceneConfig) -> float:
    """Height of a block's centre resting on a table, above the table top [m] (the scene frame's z)."""
    return float(resting_height(scene.object_size))


def sample_goals(table: torch.Tensor, gap: torch.Tensor, task: TaskConfig, scene: SceneConfig,
                 air: torch.Tensor | None = None, generator: torch.Generator | None = None) -> torch.Tensor:
    """Goals drawn uniformly in the goal region of the given tables, in the scene frame.

    The region is ``TaskConfig.goal_region`` (x, y extent, air height range) centred at
    ``SceneConfig.region_centre_x(table, gap)``, y = 0, resting height above the table top, cut at
    the table's inner edge (``SceneConfig.region_cut``), as the env's sampler does.
    Unlike the env's sampler it keeps no spacing between goals (relabelled goals need none).

    Args:
        table: (..., K) int, 0 or 1: the table (arm) each goal lies on.
        gap: (...,) table gap of each world [m].
        air: optional (..., K) bool: lift those goals by U(0, goal_region[2]); default on the table.
        generator: torch RNG on ``table``'s device.

    Returns:
        (..., K, 3) goal positions [m].
    """
    rx, ry, rz = task.goal_region
    gap = gap.unsqueeze(-1).to(torch.float32)
    shift, extent_x = scene.region_cut(gap, rx, task.table_edge_margin)
    centre = torch.where(table == 0, scene.cut_region_centre_x(0, gap, shift), scene.cut_region_centre_x(1, gap, shift))
    u = torch.rand(*table.shape, 3, device=table.device, generator=generator)
    x = centre + extent_x * (u[..., 0] - 0.5)
    y = ry * (u[..., 1] - 0.5)
    z = torch.full_like(x, goal_resting_height(scene))
    if air is not None:
        z = z + torch.where(air, rz * u[..., 2], torch.zeros_like(z))
    return torch.stack((x, y, z), dim=-1)
