"""Networks and symmetry: Eq. 3 invariance, Eq. 4 equivariance, masks and slot permutations."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from bimanual_newton.mirror import mirror_actions, mirror_tokens
from scenes import spaces
from train.networks import MaskedSelfAttention, NetworkConfig, TokenFeatures, phasic_mask
from train.symmetry import build_networks

SMALL = NetworkConfig(width=32, heads=2, layers=2, feedforward=64, head_hidden=32)
N, K = 16, 5


def random_batch(seed: int = 0, with_inactive: bool = True):
    g = torch.Generator().manual_seed(seed)
    tokens = torch.randn(N, K, spaces.TOKEN_DIM, generator=g)
    # Canonical quaternions (w >= 0), as the env writes them; M keeps that form.
    quat = tokens[..., spaces.TOKEN_OBJECT][..., spaces.OBJ_QUAT]
    tokens[..., 17:21] = quat / quat.norm(dim=-1, keepdim=True) * torch.sign(quat[..., 3:4])
    mask = torch.ones(N, K)
    if with_inactive:
        count = torch.randint(1, K + 1, (N,), generator=g)
        mask = (torch.arange(K) < count[:, None]).float()
    tokens = tokens * mask.unsqueeze(-1)  # the env zeroes inactive slots
    action = 2 * torch.rand(N, spaces.ACTION_DIM, generator=g) - 1
    return tokens, mask, action


def networks(symmetry: str, seed: int = 0):
    torch.manual_seed(seed)
    policy, critic = build_networks(replace(SMALL, symmetry=symmetry))
    return policy.double(), critic.double()


@pytest.mark.parametrize("symmetry", ["critic", "both"])
def test_symmetric_critic_is_invariant(symmetry):
    _, critic = networks(symmetry)
    tokens, mask, action = (x.double() for x in random_batch(1))
    q = critic(tokens, mask, action)
    q_mirrored = critic(mirror_tokens(tokens), mask, mirror_actions(action))
    for a, b in zip(q, q_mirrored):
        assert (a - b).abs().max() <= 1e-5
    # The plain critic is not invariant: the test can tell.
    _, plain = networks("none")
    q, qm = plain(tokens, mask, action), plain(mirror_tokens(tokens), mask, mirror_actions(action))
    assert (q[0] - qm[0]).abs().max() > 1e-3


@pytest.mark.parametrize("symmetry", ["actor", "both"])
def test_shared_actor_is_equivariant(symmetry):
    policy, _ = networks(symmetry)
    tokens, mask, _ = (x.double() for x in random_batch(2))
    a, _ = policy(tokens, mask, deterministic=True)
    a_of_mirrored, _ = policy(mirror_tokens(tokens), mask, deterministic=True)
    assert torch.allclose(a_of_mirrored, mirror_actions(a), atol=1e-6)
    plain, _ = networks("none")
    a, _ = plain(tokens, mask, deterministic=True)
    assert not torch.allclose(plain(mirror_tokens(tokens), mask, deterministic=True)[0], mirror_actions(a), atol=1e-3)


def test_shared_actor_log_prob_is_sum_of_halves():
    policy, _ = networks("actor")
    tokens, mask, _ = (x.double() for x in random_batch(3))
    torch.manual_seed(5)
    action, log_pi = policy(tokens, mask)
    # Independently: each half is tanh of a Gaussian; density of the pre-tanh value, minus log|d tanh|.
    mean, log_std = policy.actor(torch.cat((tokens, mirror_tokens(tokens))), torch.cat((mask, mask)))
    arm0 = action[:, :4]
    arm1_in_mirror = mirror_actions(action)[:, :4]  # arm 1's action seen from the mirrored scene
    total = 0
    for half, m, s in ((arm0, mean[:N], log_std[:N]), (arm1_in_mirror, mean[N:], log_std[N:])):
        u = torch.atanh(half.clamp(-1 + 1e-12, 1 - 1e-12))
        normal = torch.distributions.Normal(m, s.exp())
        total = total + (normal.log_prob(u) - torch.log(1 - half ** 2)).sum(-1)
    assert torch.allclose(log_pi, total, atol=1e-4)


@pytest.mark.parametrize("symmetry", ["none", "both"])
def test_inactive_slots_change_no_output(symmetry):
    policy, critic = networks(symmetry)
    tokens, mask, action = (x.double() for x in random_batch(4))
    garbage = tokens + 10 * torch.randn_like(tokens) * (1 - mask).unsqueeze(-1)
    assert (garbage != tokens).any()
    for out, out_g in ((critic(tokens, mask, action), critic(garbage, mask, action)),
                       ((policy(tokens, mask, True)[0],), (policy(garbage, mask, True)[0],))):
        for a, b in zip(out, out_g):
            assert torch.allclose(a, b, atol=1e-9)


@pytest.mark.parametrize("symmetry", ["none", "both"])
def test_permuting_active_slots_changes_no_output(symmetry):
    policy, critic = networks(symmetry)
    tokens, mask, action = (x.double() for x in random_batch(5))
    perm = torch.randperm(K, generator=torch.Generator().manual_seed(0))
    assert not torch.equal(perm, torch.arange(K))
    pt, pm = tokens[:, perm], mask[:, perm]
    for a, b in zip(critic(tokens, mask, action), critic(pt, pm, action)):
        assert torch.allclose(a, b, atol=1e-9)
    assert torch.allclose(policy(tokens, mask, True)[0], policy(pt, pm, True)[0], atol=1e-9)


def test_phasic_mask_hides_handover_slots_until_local_done():
    d = 0.05
    tokens = torch.zeros(2, 3, spaces.TOKEN_DIM)
    obj, goal = slice(14, 17), slice(21, 24)
    for w in range(2):
        tokens[w, 0, obj] = torch.tensor([-0.5, 0.0, 0.02])  # local block, table 0
        tokens[w, 1, obj] = torch.tensor([-0.4, 0.1, 0.02])  # handover block: goal on table 1
        tokens[w, 1, goal] = torch.tensor([0.5, 0.0, 0.02])
    tokens[0, 0, goal] = torch.tensor([-0.3, 0.0, 0.02])  # world 0: local block 0.2 m from its goal
    tokens[1, 0, goal] = torch.tensor([-0.5, 0.01, 0.02])  # world 1: local block at its goal
    mask = torch.tensor([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0]])
    assert phasic_mask(tokens, mask, d).tolist() == [[1.0, 0.0, 0.0], [1.0, 1.0, 0.0]]


def test_token_features_scale_positions_and_append_hand_and_goal_offsets():
    """One slot written by hand: hands at (-0.3, 0.1, 0.2) and (0.3, 0, 0.25) moving at 0.5 m/s in x,
    pads 0.04 / 0.08 apart, block at (-0.25, 0.05, 0.02), goal at (0.35, -0.05, 0.02); the action
    columns of a critic token pass as they are."""
    token = torch.tensor([-0.3, 0.1, 0.2, 0.5, 0.0, 0.0, 0.04, 0.3, 0.0, 0.25, 0.5, 0.0, 0.0, 0.08,
                          -0.25, 0.05, 0.02, 0.0, 0.0, 0.0, 1.0, 0.35, -0.05, 0.02] + [0.7] * 8)
    features = TokenFeatures(NetworkConfig(position_scale=10.0), extra=8)
    out = features(token.view(1, 1, -1))[0, 0]
    assert out.shape == (features.out_dim,) == (24 + 8 + 9,)
    expected_prefix = [-3.0, 1.0, 2.0, 0.5, 0.0, 0.0, 0.4, 3.0, 0.0, 2.5, 0.5, 0.0, 0.0, 0.8,
                       -2.5, 0.5, 0.2, 0.0, 0.0, 0.0, 1.0, 3.5, -0.5, 0.2] + [0.7] * 8
    # block - hand 0 = (0.05, -0.05, -0.18), block - hand 1 = (-0.55, 0.05, -0.23), goal - block = (0.6, -0.1, 0)
    expected_offsets = [0.5, -0.5, -1.8, -5.5, 0.5, -2.3, 6.0, -1.0, 0.0]
    assert torch.allclose(out, torch.tensor(expected_prefix + expected_offsets), atol=1e-5)
    plain = TokenFeatures(NetworkConfig(relative_features=False, position_scale=1.0), extra=8)
    assert torch.equal(plain(token.view(1, 1, -1))[0, 0], token)


@pytest.mark.parametrize("slots", [1, 3])
def test_masked_attention_matches_torch_attention(slots):
    """The CPU paths (by hand; a single slot short-cut) against torch's fused attention."""
    torch.manual_seed(0)
    attn = MaskedSelfAttention(16, 2)
    x = torch.randn(6, slots, 16)
    attend = torch.ones(6, slots, dtype=torch.bool)
    attend[:3, 1:] = False
    q, k, v = attn.qkv(x).view(6, slots, 3, 2, 8).permute(2, 0, 3, 1, 4)
    y = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=attend[:, None, None, :])
    expected = attn.out(y.transpose(1, 2).reshape(6, slots, 16))
    assert torch.allclose(attn(x, attend), expected, atol=1e-6)


def test_policy_sampling_traces_under_torch_compile():
    """``--compile``: the tanh-Gaussian sample traces with dynamic batch sizes and draws what eager draws."""
    from train.networks import tanh_gaussian

    compiled = torch.compile(tanh_gaussian, backend="eager", dynamic=True, fullgraph=True)
    for batch in (6, 10):
        mean, log_std = torch.randn(batch, 4), torch.full((batch, 4), -1.0)
        torch.manual_seed(3)
        expected = tanh_gaussian(mean, log_std)
        torch.manual_seed(3)
        got = compiled(mean, log_std)
        for e, g in zip(expected, got):
            torch.testing.assert_close(g, e)


@pytest.mark.parametrize("symmetry", ["none", "both"])
@pytest.mark.parametrize("other", ["sdpa", "blocked", "broadcast"])
def test_every_attention_mode_gives_the_same_networks(symmetry, other):
    """NetworkConfig.attention is a speed choice: sdpa (fused), blocked (block-diagonal groups) and
    broadcast (elementwise products and sums) give the outputs of the softmax by hand (float reassociation: 1e-5) on the same weights, masks
    with inactive slots included."""
    outputs = {}
    for mode in ("matmul", other):
        torch.manual_seed(0)
        policy, critic = build_networks(replace(SMALL, symmetry=symmetry, attention=mode))
        tokens, mask, action = random_batch(3)
        outputs[mode] = (policy(tokens, mask, deterministic=True)[0], *critic(tokens, mask, action))
    for a, b in zip(outputs["matmul"], outputs[other]):
        assert (a - b).abs().max() <= 1e-5
    with pytest.raises(ValueError, match="NetworkConfig.attention must be one of"):
        NetworkConfig(attention="flash")


@pytest.mark.parametrize("mode,slots,fused", [("auto", 2, False), ("auto", 8, False), ("auto", 9, True),
                                               ("sdpa", 2, True), ("matmul", 9, False)])
def test_which_attention_kernel_runs(monkeypatch, mode, slots, fused):
    """auto is the softmax by hand up to 8 slots on every device (the faster one: benchmarks/RESULTS.md), fused above;
    sdpa and matmul are what they say at any size. Counted by wrapping torch's fused kernel."""
    calls = []
    fused_kernel = torch.nn.functional.scaled_dot_product_attention
    monkeypatch.setattr(torch.nn.functional, "scaled_dot_product_attention",
                        lambda *a, **k: calls.append(1) or fused_kernel(*a, **k))
    attention = MaskedSelfAttention(16, 2, mode)
    attention(torch.randn(3, slots, 16), torch.ones(3, slots, dtype=torch.bool))
    assert bool(calls) == fused


def test_auto_attention_is_broadcast_on_cuda_up_to_3_slots_and_when_compiled(monkeypatch):
    """The rule ``auto`` follows (measured inside the update on an H200: benchmarks/RESULTS.md): on CUDA
    broadcast at 2-3 slots, by hand at 4-8, fused above; the CPU by hand up to 8; under torch.compile
    broadcast up to 8. Then which code runs: counted by wrapping broadcast_attention."""
    from train import networks
    from train.networks import attention_kind

    assert [attention_kind("auto", k, "cuda") for k in (2, 3, 4, 8, 9)] == \
        ["broadcast", "broadcast", "by_hand", "by_hand", "sdpa"]
    assert [attention_kind("auto", k, "cpu") for k in (2, 3, 8, 9)] == ["by_hand", "by_hand", "by_hand", "sdpa"]
    assert attention_kind("matmul", 2, "cuda") == "by_hand" and attention_kind("sdpa", 2, "cuda") == "sdpa"
    calls = []
    broadcast = networks.broadcast_attention
    monkeypatch.setattr(networks, "broadcast_attention", lambda *a: calls.append(1) or broadcast(*a))
    layer = MaskedSelfAttention(16, 2, "auto")
    layer(torch.randn(3, 5, 16), torch.ones(3, 5, dtype=torch.bool))
    assert not calls
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    assert attention_kind("auto", 8, "cpu") == "broadcast" and attention_kind("auto", 9, "cpu") == "sdpa"
    layer(torch.randn(3, 5, 16), torch.ones(3, 5, dtype=torch.bool))
    assert calls


def test_a_resume_may_change_how_attention_is_computed_only():
    from train.checkpoint import config_changes

    saved = {"network": {"width": 256, "attention": "auto"}}
    refused, changed = config_changes(saved, {"network": {"width": 256, "attention": "matmul"}})
    assert refused == [] and changed == ["network.attention 'auto' -> 'matmul'"]
    refused, _ = config_changes(saved, {"network": {"width": 128, "attention": "auto"}})
    assert refused == ["network.width 256 -> 128"]


@pytest.mark.parametrize("mode", ["blocked", "broadcast"])
@pytest.mark.parametrize("slots", range(1, 9))
def test_fast_attention_equals_the_per_row_attention(slots, mode):
    """``attention="blocked"`` (groups of rows as one block-diagonal product per head) and
    ``"broadcast"`` (the products as broadcast multiplies and sums) against today's
    softmax by hand, on random masks with at least one active slot per row (some rows a single one)
    and a batch of 48 rows: in fp32 the outputs (unit scale) and the input's gradients within 1e-5;
    in fp64 every weight's gradient (a sum over 384 tokens, entries up to ~50) within 1e-9."""
    torch.manual_seed(slots)
    attend = torch.rand(48, slots) < 0.6
    attend[torch.arange(48), torch.randint(0, slots, (48,))] = True  # >= 1 key per row
    attend[:5] = False
    attend[:5, 0] = True  # single active slot
    x = torch.randn(48, slots, 64)
    for dtype, tolerance in ((torch.float32, 1e-5), (torch.float64, 1e-9)):
        results = []
        for m in ("matmul", mode):
            torch.manual_seed(100)
            layer = MaskedSelfAttention(64, 4, m).to(dtype)
            xi = x.to(dtype).clone().requires_grad_(True)
            y = layer(xi, attend)
            (y * torch.linspace(-1, 1, y.numel(), dtype=dtype).view_as(y)).sum().backward()
            results.append((y.detach(), xi.grad, [p.grad for p in layer.parameters()]))
        (ya, ga, pa), (yb, gb, pb) = results
        assert ya.abs().mean() > 0.1  # unit scale
        assert (yb - ya).abs().max() <= tolerance and (gb - ga).abs().max() <= tolerance
        if dtype == torch.float64:
            for a, b in zip(pa, pb):
                assert (b - a).abs().max() <= tolerance, (b - a).abs().max()


def test_blocked_attention_keeps_rows_apart():
    """A key of another row in the same group never reaches a query: changing row 1's tokens leaves
    row 0's output unchanged (the block mask), and the group is the ~128-token one (16 rows of 8)."""
    from train.networks import attention_group

    assert attention_group(4096, 8) == 16 and attention_group(4096, 2) == 64 and attention_group(48, 8) == 16
    assert attention_group(7, 8) == 7 and attention_group(13, 3) == 13 and attention_group(12, 5) == 12
    layer = MaskedSelfAttention(32, 2, "blocked")
    attend = torch.ones(16, 8, dtype=torch.bool)
    x = torch.randn(16, 8, 32)
    y = layer(x, attend)
    x2 = x.clone()
    x2[1] += 5.0
    y2 = layer(x2, attend)
    assert torch.equal(y[0], y2[0]) and not torch.allclose(y[1], y2[1])


def test_the_shared_trunk_critic_is_mirror_invariant_with_separate_heads():
    """``critic_trunk="shared"`` (the reference's CriticTwin): one encoder, two heads. Symmetrised it
    is invariant under M; its twins differ and each head's gradient reaches its own head only; it
    holds one encoder where the twin critic holds two (an independent count of the parameters)."""
    from train.networks import SharedTrunkTwinQ, TwinQ

    torch.manual_seed(0)
    _, critic = build_networks(replace(SMALL, symmetry="both", critic_trunk="shared"))
    critic = critic.double()
    assert isinstance(critic.twin, SharedTrunkTwinQ)
    tokens, mask, action = (x.double() for x in random_batch(6))
    q1, q2 = critic(tokens, mask, action)
    m1, m2 = critic(mirror_tokens(tokens), mask, mirror_actions(action))
    assert (q1 - m1).abs().max() <= 1e-9 and (q2 - m2).abs().max() <= 1e-9
    assert (q1 - q2).abs().max() > 1e-3  # two twins, not one
    q1.sum().backward()
    twin = critic.twin
    assert all(p.grad is None or not p.grad.any() for p in twin.head2.parameters())
    assert all(p.grad is not None and p.grad.any() for p in twin.head1.parameters())
    assert twin.encoder.embed[0].weight.grad.any()
    count = lambda module: sum(p.numel() for p in module.parameters())  # noqa: E731
    separate = TwinQ(SMALL)
    assert count(twin) == count(separate) - count(separate.q2.encoder)
    with pytest.raises(ValueError, match="NetworkConfig.critic_trunk must be one of"):
        NetworkConfig(critic_trunk="one")


def test_a_checkpoint_from_before_the_critic_trunk_resumes_as_twin():
    """Checkpoints without ``network.critic_trunk`` ran two whole Q networks: read as "twin" (and a
    resume cannot switch a checkpoint's critic to the shared trunk)."""
    from dataclasses import asdict

    from train.checkpoint import CheckpointError, check_resumable, upgrade_configs

    saved = asdict(NetworkConfig(width=32))
    del saved["critic_trunk"]
    old = {"configs": upgrade_configs({"network": saved})}
    assert old["configs"]["network"]["critic_trunk"] == "twin"
    check_resumable("old.pt", old, {"network": asdict(NetworkConfig(width=32))})
    with pytest.raises(CheckpointError, match="network.critic_trunk 'twin' -> 'shared'"):
        check_resumable("old.pt", old, {"network": asdict(NetworkConfig(width=32, critic_trunk="shared"))})
