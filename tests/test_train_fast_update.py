"""The fast update path (``SACConfig.update_mode="cuda_graph"``) gives eager's losses on the same
batches. On the CPU its static-buffer path runs uncaptured (no CUDA graph there): the batch is
copied into fixed tensors, discount None becomes γ, and the update reads only those. Tolerance:
exact (0) on the CPU, the same kernels on the same numbers; a captured CUDA graph replays the same
kernels but draws the policy noise at other Philox offsets, so on the GPU compare with 1e-4 at
most after seeding both (benchmarks/sac_speed.py measures it there)."""

from __future__ import annotations

import pytest
import torch

from train.networks import NetworkConfig
from train.replay import Batch
from train.sac import SAC, SACConfig

TINY = NetworkConfig(width=16, heads=2, layers=1, feedforward=16, head_hidden=16)


def random_batch(seed: int, n: int = 32, k: int = 3, discount: bool = False) -> Batch:
    g = torch.Generator().manual_seed(seed)
    mask = (torch.rand(n, k, generator=g) < 0.7).float()
    mask[:, 0] = 1.0
    return Batch(tokens=0.3 * torch.randn(n, k, 24, generator=g), next_tokens=0.3 * torch.randn(n, k, 24, generator=g),
                 mask=mask, action=2 * torch.rand(n, 8, generator=g) - 1, reward=-torch.rand(n, generator=g).round(),
                 terminated=(torch.rand(n, generator=g) < 0.2).float(), truncated=torch.zeros(n),
                 gap=torch.full((n,), 0.3), row=torch.zeros(n, dtype=torch.long), world=torch.zeros(n, dtype=torch.long),
                 discount=0.9 ** torch.randint(1, 4, (n,), generator=g).float() if discount else None)


def agents(**config):
    out = []
    for mode in ("eager", "cuda_graph"):
        torch.manual_seed(0)
        out.append(SAC(SACConfig(update_mode=mode, batch_size=32, gamma=0.9, actor_every=2, **config), TINY, "cpu"))
    return out


@pytest.mark.parametrize("config", [{}, {"log_alpha_clamp": (-20.0, 2.0), "grad_clip": 1.0}])
def test_static_buffer_update_gives_the_eager_losses(config):
    eager, fast = agents(**config)
    # actor_every 2: updates 0, 2 step the actor, 1, 3 only the critic (both kinds of step).
    for i, batch in enumerate([random_batch(1), random_batch(2, discount=True), random_batch(3), random_batch(4)]):
        torch.manual_seed(100 + i)
        expected = {k: float(v) for k, v in eager.update_batch(batch).items()}
        torch.manual_seed(100 + i)
        got = {k: float(v) for k, v in fast.update_batch(batch).items()}
        assert got == expected, f"update {i}"
    for a, b in ((eager.policy, fast.policy), (eager.critic, fast.critic), (eager.target_critic, fast.target_critic)):
        for x, y in zip(a.parameters(), b.parameters()):
            assert torch.equal(x, y)
    assert torch.equal(eager.log_alpha, fast.log_alpha)


def test_static_buffers_are_reused_and_need_one_batch_shape():
    _, fast = agents()
    fast.update_batch(random_batch(1))
    static = fast._graphed.static[3]
    tokens = static.tokens
    fast.update_batch(random_batch(2))
    assert fast._graphed.static[3].tokens is tokens, "the same tensors every update (a graph's fixed addresses)"
    assert torch.equal(tokens, random_batch(2).tokens)
    with pytest.raises(ValueError, match=r"needs one batch shape: tokens was captured as \(32, 3, 24\)"):
        fast.update_batch(random_batch(3, n=16))
    with pytest.raises(ValueError, match="SACConfig.update_mode must be one of"):
        SACConfig(update_mode="graph")

