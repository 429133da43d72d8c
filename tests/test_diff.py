"""The differentiable rollout (``bimanual_newton.diff``): gradcheck, the reach example, and an env that pays nothing.

- ``RolloutLoss`` passes ``torch.autograd.gradcheck`` on a 2-step rollout (40 Featherstone steps
  through the action filter and the IK), w.r.t. the actions and w.r.t. three link masses.
- The reach example (``tools.example_gradient_reach``) lowers its loss at least 10x.
- The default env owns no array with gradient buffers.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp

from bimanual_newton.config import ActionConfig
from bimanual_newton.diff import DiffConfig, DiffRollout, RolloutLoss


@pytest.fixture(scope="module")
def rollout_2() -> DiffRollout:
    torch.set_num_threads(1)
    # The old cross-step filter (0.5) halves each step's target move, keeping the IK's joint step cap
    # away from the gradcheck's actions; the filter's state then carries a gradient too.
    r = DiffRollout(1, "cpu", DiffConfig(steps=2), action=ActionConfig(target_filter=0.5, finger_mode="absolute"))
    r.set_tcp_goals(r.start_tcp + np.array([[0.05, 0.05, -0.05], [-0.05, 0.03, 0.05]]))
    return r


@pytest.mark.slow
def test_rollout_gradcheck_actions(rollout_2):
    """The physics and our kernels are float32, so gradcheck runs in float64 around a float32 function:
    eps 3e-3 (action units; the rollout is smooth over it: no clamp, joint limit or step cap is
    near), atol 1e-5 (the loss, ~0.1, carries ~1e-8 of float32 rounding, i.e. ~1e-6 after dividing
    by 2 eps; typical derivatives are 1e-3-1e-2) and rtol 1e-2."""
    mass = rollout_2.body_mass_torch()
    gen = torch.Generator().manual_seed(0)
    actions = (torch.rand(2, 1, 8, generator=gen, dtype=torch.float64) * 0.6 - 0.3).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a: RolloutLoss.apply(rollout_2, a.float(), mass).double(), (actions,),
                                    eps=3e-3, atol=1e-5, rtol=1e-2)


def test_rollout_gradcheck_masses(rollout_2):
    """W.r.t. arm 0's hand, link 7 and link 6 masses. A 40 ms rollout barely feels a mass (derivatives
    ~1e-6-1e-5 per kg), so eps is 0.3 kg (the loss is smooth in the mass; at 0.1 kg float32 rounding
    is as large as the change) and atol 2e-7 (the rounding left at 0.3 kg, ~1 % of the largest)."""
    gen = torch.Generator().manual_seed(1)
    actions = (torch.rand(2, 1, 8, generator=gen) * 0.6 - 0.3)
    mass = rollout_2.body_mass_torch().double()
    hand = int(rollout_2.scene.indices.hand_body.numpy()[0, 0])
    chosen = torch.tensor([hand, hand - 1, hand - 2])  # bodies: link0..link7, hand (arm 0's, in order)
    assert (mass[chosen] > 0.5).all()

    def loss(m):
        return RolloutLoss.apply(rollout_2, actions, mass.index_put((chosen,), m).float()).double()

    m = mass[chosen].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(loss, (m,), eps=0.3, atol=2e-7, rtol=1e-2)
    # Not a pass of two zeros: a heavier hand changes the loss, and the gradient says so.
    loss(m).backward()
    assert m.grad.abs().max() > 5e-6, m.grad


def test_rollout_is_zero_copy(rollout_2):
    """The actions tensor is the rollout's action array; the gradient is the rollout's gradient array's content."""
    actions = torch.full((2, 1, 8), 0.1, requires_grad=True)
    loss = RolloutLoss.apply(rollout_2, actions, rollout_2.body_mass_torch()).sum()
    assert wp.to_torch(rollout_2.actions).data_ptr() == actions.data_ptr()
    loss.backward()
    assert torch.equal(actions.grad, wp.to_torch(rollout_2.actions.grad))
    assert actions.grad.abs().max() > 0.0


@pytest.mark.slow
def test_reach_example_lowers_its_loss_tenfold():
    from tools.example_gradient_reach import optimise, reach_goals

    torch.set_num_threads(1)
    rollout = DiffRollout(1, "cpu", DiffConfig())
    rollout.set_tcp_goals(reach_goals(rollout))
    losses = optimise(rollout, iterations=8, log=lambda line: None)
    assert losses[-1] <= losses[0] / 10.0, losses


def _arrays(obj, seen: set, path: str, found: list, depth: int = 0):
    """Every wp.array reachable from ``obj`` through attributes, dicts, lists and tuples."""
    if id(obj) in seen or depth > 6:
        return
    seen.add(id(obj))
    if isinstance(obj, wp.array):
        found.append((path, obj))
        return
    if isinstance(obj, dict):
        items = obj.items()
    elif isinstance(obj, (list, tuple)):
        items = enumerate(obj)
    elif hasattr(obj, "__dict__") and type(obj).__module__.split(".")[0] in ("bimanual_newton", "scenes", "newton", "kernels"):
        items = vars(obj).items()
    else:
        return
    for key, value in items:
        _arrays(value, seen, f"{path}.{key}", found, depth + 1)


def test_default_env_allocates_no_gradient_buffers():
    """Every Warp array the env owns (model, states, control, solver's Newton side, buffers) has no gradient."""
    from bimanual_newton import EnvConfig, make_env

    env = make_env(1, "cpu", EnvConfig())
    found = []
    _arrays(env, set(), "env", found)
    assert len(found) > 100  # model, states, control, episode, observation buffers, ...
    with_grad = [p for p, a in found if a.requires_grad or a.grad is not None]
    assert with_grad == []
    assert env.sim.model.requires_grad is False
