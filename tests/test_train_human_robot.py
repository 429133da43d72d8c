"""Human-robot mode (``NetworkConfig.hide_partner``): arm 0's action ignores arm 1's state under
every symmetry mode, because the partner is masked after the mirror map, in each actor pass."""

from __future__ import annotations

import pytest
import torch

from scenes import spaces
from train.networks import SYMMETRY_MODES, NetworkConfig
from train.symmetry import build_networks

TINY = dict(width=16, heads=2, layers=1, feedforward=32, head_hidden=16)
ARM0 = slice(0, spaces.ARM_ACTION_DIM)


def robot_actions(symmetry: str, hide_partner: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Deterministic arm-0 actions for random scenes, and for the same scenes with arm 1 moved."""
    torch.manual_seed(0)
    policy, _ = build_networks(NetworkConfig(**TINY, symmetry=symmetry, hide_partner=hide_partner))
    n, k = 6, 3
    tokens = torch.randn(n, k, spaces.TOKEN_DIM) * 0.3
    robot = torch.randn(n, spaces.ROBOT_DIM) * 0.3
    tokens[..., spaces.TOKEN_ROBOT] = robot.unsqueeze(1)  # every token carries the same robot state
    mask = torch.ones(n, k)
    mask[0, 2] = 0.0
    moved = tokens.clone()
    moved[..., spaces.ARM_STATE_DIM:spaces.ROBOT_DIM] += torch.randn(n, 1, spaces.ARM_STATE_DIM)  # the partner
    with torch.no_grad():
        return policy(tokens, mask, deterministic=True)[0][:, ARM0], policy(moved, mask, deterministic=True)[0][:, ARM0]


@pytest.mark.parametrize("symmetry", SYMMETRY_MODES)
def test_the_robot_arm_ignores_its_partner(symmetry):
    before, after = robot_actions(symmetry, hide_partner=True)
    torch.testing.assert_close(after, before, atol=1e-6, rtol=0)


@pytest.mark.parametrize("symmetry", SYMMETRY_MODES)
def test_without_the_mode_the_partner_matters(symmetry):
    """The control: the same networks without the mode react to the partner (the test above can fail)."""
    before, after = robot_actions(symmetry, hide_partner=False)
    assert (after - before).abs().max() > 1e-3


@pytest.mark.parametrize("symmetry", ["actor", "both"])
def test_the_shared_actor_masks_each_pass_after_mirroring(symmetry):
    """The shared actor's mirrored pass acts for arm 1: it must see arm 1's own state and not arm 0's.
    Masking arm 1 before the mirror map (the env's TaskConfig.hide_partner_arm) fails this: that pass
    would see its own arm zeroed and the partner in full."""
    torch.manual_seed(1)
    policy, _ = build_networks(NetworkConfig(**TINY, symmetry=symmetry, hide_partner=True))
    n, k = 6, 2
    tokens = torch.randn(n, k, spaces.TOKEN_DIM) * 0.3
    tokens[..., spaces.TOKEN_ROBOT] = (torch.randn(n, spaces.ROBOT_DIM) * 0.3).unsqueeze(1)
    mask = torch.ones(n, k)
    arm0, arm1 = slice(0, spaces.ARM_STATE_DIM), slice(spaces.ARM_STATE_DIM, spaces.ROBOT_DIM)
    act = lambda t: policy(t, mask, deterministic=True)[0][:, spaces.ARM_ACTION_DIM:]  # noqa: E731
    with torch.no_grad():
        base = act(tokens)
        moved0, moved1 = tokens.clone(), tokens.clone()
        moved0[..., arm0] += 1.0
        moved1[..., arm1] += 1.0
        torch.testing.assert_close(act(moved0), base, atol=1e-6, rtol=0)  # arm 1 ignores arm 0
        assert (act(moved1) - base).abs().max() > 1e-3  # and sees itself
