"""Trained policy as a plain callable: ``load_policy(checkpoint, device)(obs) -> actions (N, 8)``.

Deterministic (the tanh of the Gaussian mean), gradient-free, and independent of the trainer:
it rebuilds the actor from the configs stored in the checkpoint, so it works on a freshly made
env (or the toy env) with the same number of object slots.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from bimanual_newton.contract import Observation

from .checkpoint import read_checkpoint
from .config import saved_config
from .symmetry import build_networks


def load_policy(checkpoint: str, device: str | torch.device = "cpu") -> Callable[[Observation], torch.Tensor]:
    """The checkpoint's actor as ``policy(obs) -> (N, 8)`` actions in [-1, 1]."""
    return policy_from_state(read_checkpoint(checkpoint, device), device)


def policy_from_state(state: dict, device: str | torch.device = "cpu") -> Callable[[Observation], torch.Tensor]:
    """:func:`load_policy` of a checkpoint already read (``read_checkpoint``, configs upgraded)."""
    saved = saved_config(state)
    network = saved.network
    success_distance = saved.env.task.success_distance if network.phasic else None
    policy = build_networks(network, success_distance)[0].to(device)
    policy.load_state_dict(state["agent"]["policy"])
    policy.eval()

    @torch.no_grad()
    def act(obs: Observation) -> torch.Tensor:
        return policy(obs.tokens.to(device), obs.object_mask.to(device), deterministic=True)[0]

    act.policy = policy
    return act
