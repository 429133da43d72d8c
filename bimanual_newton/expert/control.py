"""Low-level control: waypoints to actions through the env's TCP target filter, per-arm commands."""

from __future__ import annotations

import torch

from .phases import ExpertConfig


class WaypointController:
    """Actions that put the env's filtered TCP targets on given waypoints, with capped steps.

    Tracks the env's low-pass filter state (``ActionConfig.target_filter``) in ``target``.
    """

    def __init__(self, config: ExpertConfig, num_envs: int, max_step: float, filter_weight: float, device):
        self.config = config
        self.max_step = max_step
        self.filter_weight = filter_weight
        self.target = torch.zeros((num_envs, 2, 3), device=device)
        """(N, 2, 3) estimate of the env's filtered TCP target (its filter state), scene frame."""
        self.fresh = torch.ones(num_envs, dtype=torch.bool, device=device)
        """Worlds just reset: the env's filter restarts at the TCP."""

    def reset(self, mask: torch.Tensor):
        self.fresh = self.fresh | mask

    def actions(self, tcp: torch.Tensor, wp: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
        """(N, 2, 3) TCP actions in [-1, 1] towards the waypoints ``wp``; ``base`` (N, 2, 2) arm base xy.

        The target's horizontal step is capped at ``travel_step``, its step away from the base at
        ``outward_step`` (the env's IK sags on fast or outward moves). The env sets
        target = w * (tcp + a * max_step) + (1 - w) * previous target, so
        a = ((wp - (1 - w) * previous) / w - tcp) / max_step puts the target on the waypoint.
        """
        w = self.filter_weight
        prev = torch.where(self.fresh[:, None, None], tcp, self.target)
        radial = prev[..., :2] - base
        radial = radial / radial.norm(dim=-1, keepdim=True).clamp(min=1e-6)
        step = wp - prev
        outward = (step[..., :2] * radial).sum(-1, keepdim=True)
        excess = (outward - self.config.outward_step).clamp(min=0.0)
        flat = step[..., :2] - excess * radial
        flat = flat * (self.config.travel_step / flat.norm(dim=-1, keepdim=True).clamp(min=1e-9)).clamp(max=1.0)
        wp = torch.cat([prev[..., :2] + flat, wp[..., 2:]], dim=-1)
        if self.config.filter_aware:
            delta = ((wp - (1.0 - w) * prev) / w - tcp) / self.max_step
        else:
            delta = (wp - tcp) / self.max_step
        delta = delta.clamp(-1.0, 1.0)
        self.target = w * (tcp + delta * self.max_step) + (1.0 - w) * prev
        self.fresh = torch.zeros_like(self.fresh)
        return delta


def long_axis(quat: torch.Tensor) -> torch.Tensor:
    """(..., 3) the block's long (body x) axis in the scene frame from quaternions (..., 4) x y z w,
    signed so that it points towards +x (the block is symmetric end to end)."""
    x, y, z, w = quat.unbind(-1)
    axis = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], -1)
    axis = torch.where(axis[..., :1] < 0.0, -axis, axis)
    return axis / axis.norm(dim=-1, keepdim=True).clamp(min=1e-6)


def command(wp, finger, mask, arm, target, fing):
    """Set arm ``arm`` (N,)'s waypoint to ``target`` (N, 3) and finger to ``fing`` in the worlds of ``mask`` (N,)."""
    sel = mask[:, None] & (arm[:, None] == torch.arange(2, device=arm.device))  # (N, 2)
    wp = torch.where(sel[..., None], target[:, None, :], wp)
    finger = torch.where(sel, torch.as_tensor(fing, dtype=finger.dtype, device=finger.device), finger)
    return wp, finger
