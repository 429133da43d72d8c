"""Planning: what the expert sees each step, which arms a block needs, which block comes next."""

from __future__ import annotations

import torch

from .phases import ExpertConfig


class View:
    """Per-step quantities gathered from the observation (scene frame)."""

    tcp: torch.Tensor  # (N, 2, 3)
    tcp_speed: torch.Tensor  # (N, 2)
    pos: torch.Tensor  # (N, K, 3) block centres
    axis: torch.Tensor  # (N, K, 3) unit long axis, x >= 0
    goal: torch.Tensor  # (N, K, 3)
    active: torch.Tensor  # (N, K) bool
    unfinished: torch.Tensor  # (N, K) bool: active and farther than d_eps from the goal
    table: torch.Tensor  # (N, K) owning arm (table the block is on)
    goal_table: torch.Tensor  # (N, K)
    air: torch.Tensor  # (N, K) bool: goal above the resting height
    rest: torch.Tensor  # (N, 2, 3) rest waypoint per arm
    base: torch.Tensor  # (N, 2, 2) nominal arm base xy (each world's gap)
    handover_grip: torch.Tensor  # (N,) grip distance from the block centre in a handover
    obj_pos: torch.Tensor  # (N, 3) current block of each world
    obj_axis: torch.Tensor  # (N, 3)
    obj_goal: torch.Tensor  # (N, 3)


def needs_arm(v: View) -> torch.Tensor:
    """(N, K, 2) bool: the block needs that arm (its owner; both arms for a handover)."""
    arms = torch.arange(2, device=v.table.device)
    return (v.table[..., None] == arms) | (v.goal_table[..., None] == arms)


def block_priority(v: View, attempts: torch.Tensor, c: ExpertConfig) -> torch.Tensor:
    """(N, K) rank of each block, lowest first: local or handover blocks (``handover_first``), then air
    goals (lowest first), then blocks whose goal another unfinished block covers, then blocks already
    tried ``max_attempts`` times."""
    handover = v.table != v.goal_table
    rank = torch.where(handover, 0.0 if c.handover_first else 1.0, 1.0 if c.handover_first else 0.0)
    rank = torch.where(v.air, 2.0 + v.goal[..., 2], rank)  # air goals after the ground goals, lowest first
    # A goal covered by another unfinished block (footprint overlap, long sides along x) waits.
    d = v.goal[:, :, None, :2] - v.pos[:, None, :, :2]  # (N, K goal, K block, 2)
    covers = (d[..., 0].abs() < 0.2) & (d[..., 1].abs() < 0.06) & v.unfinished[:, None, :]
    k = v.pos.shape[1]
    covers &= ~torch.eye(k, dtype=torch.bool, device=v.pos.device)
    # Behind every uncovered block, air goals included (placing onto a block pushes it, possibly out of reach).
    return rank + 3.0 * covers.any(-1).float() + 10.0 * (attempts >= c.max_attempts).float()
