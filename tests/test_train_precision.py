"""bf16 autocast keeps the values a sparse-reward critic needs in float32: the Q
heads' last layers, the twin minimum, the target, log pi and every loss, while the Transformer's
matmuls do run in bf16. Checked on the CPU under bf16 autocast (the GPU runs the same code)."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from tests.test_train_slots import SMALL, prefix_batch
from train.networks import SYMMETRY_MODES
from train.sac import actor_loss, critic_loss, critic_target
from train.symmetry import build_networks


@pytest.mark.parametrize("symmetry", SYMMETRY_MODES)
def test_bf16_autocast_keeps_q_targets_log_pi_and_losses_float32(symmetry):
    torch.manual_seed(0)
    policy, critic = build_networks(replace(SMALL, symmetry=symmetry))
    target_critic = build_networks(replace(SMALL, symmetry=symmetry))[1]
    batch = prefix_batch(0, 3)
    alpha = torch.tensor(0.01)
    embedded = []
    hook = critic.twin.q1.encoder.embed[0].register_forward_hook(lambda m, i, o: embedded.append(o.dtype))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        action, log_pi = policy(batch.tokens, batch.mask)
        q1, q2 = critic(batch.tokens, batch.mask, batch.action)
        target = critic_target(batch, policy, target_critic, alpha, 0.98)
        q_loss, _ = critic_loss(batch, policy, critic, target_critic, alpha, 0.98, 1.0)
        pi_loss, pi_log_pi = actor_loss(batch.tokens, batch.mask, policy, critic, alpha)
    hook.remove()
    assert embedded and embedded[0] == torch.bfloat16, "autocast must be on inside the networks"
    for name, value in {"action": action, "log_pi": log_pi, "q1": q1, "q2": q2, "target": target,
                        "critic loss": q_loss, "actor loss": pi_loss, "actor log_pi": pi_log_pi}.items():
        assert value.dtype == torch.float32, f"{name} is {value.dtype}"
    # Q kept in float32 resolves a 0.02 difference near |Q| = 50, which bf16 (step 0.25 there) cannot.
    near = torch.tensor([50.0, 50.02])
    assert near.bfloat16().float().unique().numel() == 1 and near.unique().numel() == 2
