"""Every SAC term by hand, with numbers that tell the alternatives apart (twin min vs max, mean or
the first twin; target vs online critic; the α-loss sign; the Polyak direction), through the pure
losses and through :meth:`SAC.update` with fake networks of known outputs."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from train.networks import NetworkConfig
from train.replay import Batch
from train.sac import SAC, SACConfig, actor_loss, alpha_loss, critic_loss, critic_target, soft_update

GAMMA, ALPHA, LOG_PI = 0.5, 0.2, -1.5
"""γ, α and the fake policy's log π(a|s) for every state: -α log π = +0.3."""
ONLINE = ([-2.0, 0.0], [-2.5, 0.5])
"""The online critic's twins (q1, q2) on the batch's two transitions."""
TARGET = ([-2.0, 1.0], [-3.0, 4.0])
"""The target critic's twins on s': min (-3, 1); max (-2, 4), mean (-2.5, 2.5), first (-2, 1)."""
# y = r + γ (min_j Q'_j(s', a') - α log π) = (-1 + 0.5 (-3 + 0.3), -0.5 + 0.5 (1 + 0.3)) = (-2.35, 0.15).
# With the online critic in the target instead: min (-2.5, 0) -> (-2.1, -0.35).
TARGET_Y = [-2.35, 0.15]
# Eq. 1, Huber δ = 1 (all |e| < 1: ½ e²): q1 - y = (0.35, -0.15), q2 - y = (-0.15, 0.35);
# each twin ½ (0.1225 + 0.0225) / 2 = 0.03625, both 0.0725.
CRITIC_LOSS = 0.0725
# Eq. 2 on s with the online critic: mean(α log π - min(q1, q2)) = mean(-0.3 + 2.5, -0.3 - 0) = 0.95.
# (target critic: 0.7; max: 0.45; mean: 0.7; first twin: 0.95 - 0.25 = 0.7.)
ACTOR_LOSS = 0.95


class FakePolicy(nn.Module):
    """a = w (every dim), log π = LOG_PI + w; w starts at 0 (a parameter, so the actor can step)."""

    def __init__(self):
        super().__init__()
        self.w = nn.Parameter(torch.zeros(()))

    def forward(self, tokens, mask, deterministic=False):
        n = tokens.shape[0]
        return torch.zeros(n, 8) + self.w, torch.full((n,), LOG_PI) + self.w


class FakeCritic(nn.Module):
    """Twins (q1 + b, q2 + b) whatever the input (b a parameter starting at ``b``); the action enters
    with weight 0 so the actor's gradient path exists."""

    def __init__(self, q1, q2, b=0.0):
        super().__init__()
        self.q1, self.q2 = torch.tensor(q1), torch.tensor(q2)
        self.b = nn.Parameter(torch.tensor(b))

    def forward(self, tokens, mask, action):
        zero = 0.0 * action.sum(-1)
        return self.q1 + self.b + zero, self.q2 + self.b + zero


def batch_of_two() -> Batch:
    z = torch.zeros(2, 1, 24)
    return Batch(tokens=z, next_tokens=z, mask=torch.ones(2, 1), action=torch.zeros(2, 8),
                 reward=torch.tensor([-1.0, -0.5]), terminated=torch.zeros(2), truncated=torch.tensor([0.0, 1.0]),
                 gap=torch.zeros(2), row=torch.zeros(2, dtype=torch.long), world=torch.zeros(2, dtype=torch.long))


def test_critic_target_takes_the_twin_minimum_of_the_target_critic():
    y = critic_target(batch_of_two(), FakePolicy(), FakeCritic(*TARGET), torch.tensor(ALPHA), GAMMA)
    assert torch.allclose(y, torch.tensor(TARGET_Y), atol=1e-6)


def test_critic_loss_regresses_both_online_twins_on_the_target_critics_y():
    loss, info = critic_loss(batch_of_two(), FakePolicy(), FakeCritic(*ONLINE), FakeCritic(*TARGET),
                             torch.tensor(ALPHA), GAMMA, huber_delta=1.0)
    assert float(loss.detach()) == pytest.approx(CRITIC_LOSS, abs=1e-6)
    assert float(info["target_q"]) == pytest.approx(sum(TARGET_Y) / 2, abs=1e-6)


def test_actor_loss_takes_the_twin_minimum():
    loss, log_pi = actor_loss(torch.zeros(2, 1, 24), torch.ones(2, 1), FakePolicy(), FakeCritic(*ONLINE),
                              torch.tensor(ALPHA))
    assert float(loss.detach()) == pytest.approx(ACTOR_LOSS, abs=1e-6)
    assert torch.equal(log_pi, torch.full((2,), LOG_PI))


def test_alpha_loss_raises_alpha_while_the_entropy_is_below_the_target():
    # -log α (log π + H): log π = (1, 3) (entropy -2), H = 0, log α = ln 0.5:
    # loss = -ln 0.5 x 2 = 1.386; d loss / d log α = -(log π + H) mean = -2 < 0: descent raises α.
    log_alpha = torch.tensor(math.log(0.5), requires_grad=True)
    loss = alpha_loss(log_alpha, torch.tensor([1.0, 3.0]), target_entropy=0.0)
    loss.backward()
    assert float(loss.detach()) == pytest.approx(-math.log(0.5) * 2.0, abs=1e-6)
    assert float(log_alpha.grad) == pytest.approx(-2.0)
    # Entropy 5 above a target of -8 (log π = -5): the gradient -(-5 - 8) = 13 > 0 lowers α.
    log_alpha.grad = None
    alpha_loss(log_alpha, torch.tensor([-5.0]), target_entropy=-8.0).backward()
    assert float(log_alpha.grad) == pytest.approx(13.0)


def test_soft_update_moves_the_target_towards_the_online_network_by_tau():
    target, online = nn.Linear(1, 1, bias=False), nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        target.weight.fill_(1.0)
        online.weight.fill_(3.0)
    soft_update(target, online, tau=0.1)
    # θ' <- (1 - τ) θ' + τ θ = 0.9 + 0.3 = 1.2 (the other way round: 2.8); the online one is untouched.
    assert float(target.weight) == pytest.approx(1.2)
    assert float(online.weight) == 3.0


def fake_sac(**overrides) -> SAC:
    """A SAC whose networks are the fakes (both critics' b = 0; lr 1e-7 unless overridden)."""
    config = SACConfig(**{"lr": 1e-7, "gamma": GAMMA, "initial_alpha": ALPHA, "huber_delta": 1.0, "tau": 0.1,
                          **overrides})
    tiny = NetworkConfig(symmetry="none", width=8, heads=1, layers=1, feedforward=8, head_hidden=8)
    agent = SAC(config, tiny, "cpu")
    agent.policy = agent._policy = FakePolicy()
    agent.critic = agent._critic = FakeCritic(*ONLINE)
    agent.target_critic = agent._target = FakeCritic(*TARGET).requires_grad_(False)
    agent.actor_optimizer = torch.optim.Adam(agent.policy.parameters(), lr=config.lr)
    agent.critic_optimizer = torch.optim.Adam(agent.critic.parameters(), lr=config.lr)
    return agent


def test_sac_update_wires_each_term_to_the_right_network():
    """lr 1e-7: the critic's step before the actor's moves Q by 1e-7 only, so the hand values hold."""
    agent = fake_sac()
    out = agent.update_batch(batch_of_two())
    assert float(out["loss/critic"]) == pytest.approx(CRITIC_LOSS, abs=1e-5)  # y from the target critic
    assert float(out["loss/actor"]) == pytest.approx(ACTOR_LOSS, abs=1e-5)  # Q from the online critic
    # α loss -log α (log π + H) = -ln 0.2 (-1.5 - 8) = -15.29 (the other sign: +15.29).
    assert float(out["loss/alpha"]) == pytest.approx(-math.log(ALPHA) * (LOG_PI - 8.0), abs=1e-4)
    assert float(out["entropy"]) == pytest.approx(-LOG_PI)
    # Polyak after the critic step: b' = 0.9 x 0 + 0.1 x b (b ~ ±1e-7): the target stays ~0,
    # the online critic is not pulled to the target.
    assert abs(float(agent.target_critic.b)) < 1e-6


def test_sac_update_polyak_direction_and_alpha_step_towards_the_target_entropy():
    agent = fake_sac(target_entropy=100.0, lr=1e-3)
    with torch.no_grad():
        agent.target_critic.b.fill_(1.0)
    log_alpha = float(agent.log_alpha)
    agent.update_batch(batch_of_two())
    # θ' <- 0.9 x 1 + 0.1 x b_online (±1e-3 after its Adam step) = 0.9 ± 1e-4 (the other direction: 0.1).
    assert float(agent.target_critic.b) == pytest.approx(0.9, abs=2e-4)
    # Entropy 1.5 below the target 100: Adam's first step moves log α by lr x sign = +1e-3 (up).
    assert float(agent.log_alpha) - log_alpha == pytest.approx(1e-3, abs=1e-6)
    agent = fake_sac(target_entropy=-100.0, lr=1e-3)
    agent.update_batch(batch_of_two())
    assert float(agent.log_alpha) - log_alpha == pytest.approx(-1e-3, abs=1e-6)


def test_log_alpha_clamp_and_the_reference_entropy_option():
    from train.sac import REFERENCE_LOG_ALPHA_CLAMP, REFERENCE_TARGET_ENTROPY

    assert REFERENCE_TARGET_ENTROPY == pytest.approx(2.0794, abs=1e-4) and REFERENCE_LOG_ALPHA_CLAMP == (-20.0, 2.0)
    high = math.log(ALPHA) + 0.5e-3  # entropy 1.5 < ln 8: the step would go 1e-3 up, clamped to half of it
    agent = fake_sac(target_entropy=REFERENCE_TARGET_ENTROPY, log_alpha_clamp=(-20.0, high), lr=1e-3)
    agent.update_batch(batch_of_two())
    assert float(agent.log_alpha) == pytest.approx(high, abs=1e-6)
    with pytest.raises(ValueError, match=r"SACConfig.log_alpha_clamp must be \(low, high\)"):
        SACConfig(log_alpha_clamp=(2.0, -20.0))
    with pytest.raises(ValueError, match="SACConfig.target_entropy must be in"):
        SACConfig(target_entropy=float("nan"))


def test_an_n_step_target_discounts_by_its_own_gamma_to_the_k():
    """batch.discount (γ^k of a k-step return) replaces γ in the target, row by row:
    y = r + γ^k (min Q' - α log π); with γ instead the rows would agree (-2.35, 0.15)."""
    batch = batch_of_two()
    batch.discount = torch.tensor([GAMMA**3, GAMMA**2])
    y = critic_target(batch, FakePolicy(), FakeCritic(*TARGET), torch.tensor(ALPHA), GAMMA)
    # (-1 + 0.125 (-3 + 0.3), -0.5 + 0.25 (1 + 0.3)) = (-1.3375, -0.175)
    assert y.tolist() == pytest.approx([-1.3375, -0.175])


def test_the_actor_loss_carries_the_entropy_gradient():
    """Eq. 2's α log π term reaches the actor's parameters (a detached log π would leave only the
    critic's part): with a critic that ignores the action, the gradient is exactly α d(log π)/dw = α."""
    policy = FakePolicy()
    loss, _ = actor_loss(batch_of_two().tokens, torch.ones(2, 1), policy, FakeCritic(*ONLINE), torch.tensor(ALPHA))
    loss.backward()
    assert policy.w.grad is not None and float(policy.w.grad) == pytest.approx(ALPHA)
