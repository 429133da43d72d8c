"""Symmetry-aware actor and critic (Li et al., ICRA 2023, Eq. 3 and Eq. 4), via the mirror map M.

- Symmetric critic (Eq. 3): ``Q̄(s, a, g) = ½ (Q(s, a, g) + Q(Ms, Ma, Mg))`` for each twin, so
  Q̄ is exactly invariant under M (M is an involution).
- Shared actor (Eq. 4): one single-arm policy π gives arm 0's action from (s, g) and, applied to
  the mirrored scene (Ms, Mg), the action of the mirrored scene's arm 0, i.e. our arm 1 seen
  through M; mapping it back with M and concatenating gives both arms' actions, and the two
  halves' log-probabilities add (M only permutes and negates, so it keeps densities).

Goals live inside the tokens, so ``mirror_tokens`` maps s and g together; the mask is unchanged.
"""

from __future__ import annotations

import torch
from torch import nn

from bimanual_newton.mirror import mirror_actions, mirror_tokens
from scenes import spaces

from .networks import SYMMETRY_MODES, Actor, NetworkConfig, tanh_gaussian, twin_q

__all__ = ["SYMMETRY_MODES", "Critic", "Policy", "build_networks"]



class Critic(nn.Module):
    """Twin Q, optionally symmetrised (Eq. 3). ``forward(tokens (N,K,24), mask (N,K), action (N,8))``."""

    def __init__(self, config: NetworkConfig, symmetric: bool, success_distance: float | None = None):
        super().__init__()
        self.symmetric = symmetric
        self.twin = twin_q(config, success_distance)

    def forward(self, tokens, mask, action) -> tuple[torch.Tensor, torch.Tensor]:
        if not self.symmetric:
            return self.twin(tokens, mask, action)
        n = tokens.shape[0]
        # One pass over [s; Ms]: the mirrored half averaged in.
        q1, q2 = self.twin(torch.cat((tokens, mirror_tokens(tokens))), torch.cat((mask, mask)),
                           torch.cat((action, mirror_actions(action))))
        return 0.5 * (q1[:n] + q1[n:]), 0.5 * (q2[:n] + q2[n:])


PARTNER_STATE = slice(spaces.ARM_STATE_DIM, spaces.ROBOT_DIM)
"""Arm 1's state inside a token: the partner of the arm the actor acts for (after any mirroring)."""


def without_partner(tokens: torch.Tensor) -> torch.Tensor:
    """Tokens with arm 1's state zeroed (``NetworkConfig.hide_partner``)."""
    out = tokens.clone()
    out[..., PARTNER_STATE] = 0.0
    return out


class Policy(nn.Module):
    """Both arms' tanh-Gaussian policy; ``shared=True`` is the shared mirrored actor (Eq. 4)."""

    def __init__(self, config: NetworkConfig, shared: bool, success_distance: float | None = None):
        super().__init__()
        self.shared = shared
        self.hide_partner = config.hide_partner
        self.actor = Actor(config, spaces.ARM_ACTION_DIM if shared else spaces.ACTION_DIM, success_distance)

    def _actor(self, tokens, mask):
        return self.actor(without_partner(tokens) if self.hide_partner else tokens, mask)

    def forward(self, tokens, mask, deterministic: bool = False, generator: torch.Generator | None = None):
        """Returns actions (N, 8) in [-1, 1] and their log-probability (N,)."""
        if not self.shared:
            return tanh_gaussian(*self._actor(tokens, mask), deterministic, generator)
        n = tokens.shape[0]
        half, log_pi = tanh_gaussian(*self._actor(torch.cat((tokens, mirror_tokens(tokens))), torch.cat((mask, mask))),
                                     deterministic, generator)
        # half[n:] is the mirrored scene's arm-0 action. M of (it, anything) puts it, mapped back,
        # into the arm-1 half (M swaps the halves and negates dx, dy).
        arm1 = mirror_actions(torch.cat((half[n:], torch.zeros_like(half[n:])), -1))[:, spaces.ARM_ACTION_DIM:]
        return torch.cat((half[:n], arm1), -1), log_pi[:n] + log_pi[n:]


def build_networks(config: NetworkConfig, success_distance: float | None = None) -> tuple[Policy, Critic]:
    """Policy and critic of ``config.symmetry``: none, actor (Eq. 4), critic (Eq. 3) or both.
    ``success_distance``: the task's d_eps, needed by the phasic mask (``config.phasic``)."""
    return (Policy(config, config.symmetry in ("actor", "both"), success_distance),
            Critic(config, config.symmetry in ("critic", "both"), success_distance))
