"""The learner runs only the token slots in use: on random prefix masks the networks and a
whole update on the first k slots equal those on all of them (float32 reassociation only: 1e-5 on
values of order 1), and a k that would drop an active slot is refused. The slot count comes from
the replay's stored masks and the observation acted on (``slot_extent``: 1 + the last active slot).
"""

from __future__ import annotations

import copy
from dataclasses import replace

import pytest
import torch

from scenes import spaces
from train.config import load_config, parse_args
from train.runner import build_runner
from train.networks import SYMMETRY_MODES, NetworkConfig
from train.replay import Batch, slot_extent, trim_slots
from train.sac import SAC, SACConfig
from train.symmetry import build_networks

SMALL = NetworkConfig(width=32, heads=2, layers=2, feedforward=64, head_hidden=32)
N, K = 64, 8
TOL = 1e-5


def prefix_batch(seed: int, most: int, n: int = N) -> Batch:
    """Random tokens with 1..``most`` active slots per row, a prefix of the K slots (as the env makes them)."""
    g = torch.Generator().manual_seed(seed)
    count = torch.randint(1, most + 1, (n,), generator=g)
    mask = (torch.arange(K) < count[:, None]).float()
    count[0] = most  # some row reaches the bound
    mask[0, :most] = 1.0

    def tokens():
        t = 0.3 * torch.randn(n, K, spaces.TOKEN_DIM, generator=g)
        return t * mask.unsqueeze(-1)  # the env zeroes inactive slots

    return Batch(tokens=tokens(), next_tokens=tokens(), mask=mask, action=2 * torch.rand(n, 8, generator=g) - 1,
                 reward=-torch.rand(n, generator=g).round(), terminated=(torch.rand(n, generator=g) < 0.2).float(),
                 truncated=torch.zeros(n), gap=torch.full((n,), 0.3), row=torch.zeros(n, dtype=torch.long),
                 world=torch.zeros(n, dtype=torch.long))


def test_slot_extent_is_one_past_the_last_active_slot():
    mask = torch.zeros(3, K)
    assert int(slot_extent(mask)) == 0
    mask[0, 0] = 1.0
    assert int(slot_extent(mask)) == 1
    mask[2, 4] = 1.0  # not a prefix: the extent still covers it (a count of active slots would say 2)
    assert int(slot_extent(mask)) == 5


@pytest.mark.parametrize("symmetry", SYMMETRY_MODES)
@pytest.mark.parametrize("phasic", [False, True])
def test_networks_on_the_active_slots_equal_all_slots(symmetry, phasic):
    torch.manual_seed(0)
    policy, critic = build_networks(replace(SMALL, symmetry=symmetry, phasic=phasic), 0.05 if phasic else None)
    for seed, most in ((1, 1), (2, 2), (3, 5)):
        b = prefix_batch(seed, most)
        for k in (most, most + 1):
            short = trim_slots(b, k)
            assert short.tokens.shape[1] == short.mask.shape[1] == k
            a_full, logp_full = policy(b.tokens, b.mask, deterministic=True)
            a_short, logp_short = policy(short.tokens, short.mask, deterministic=True)
            assert (a_full - a_short).abs().max() <= TOL and (logp_full - logp_short).abs().max() <= 10 * TOL
            for q_full, q_short in zip(critic(b.tokens, b.mask, b.action), critic(short.tokens, short.mask, b.action)):
                assert (q_full - q_short).abs().max() <= TOL
    # The comparison can tell: dropping an active slot changes the outputs.
    b = prefix_batch(4, 3)
    dropped = trim_slots(b, 2)
    q_full, q_dropped = critic(b.tokens, b.mask, b.action)[0], critic(dropped.tokens, dropped.mask, b.action)[0]
    assert (q_full - q_dropped).abs().max() > 1e-3


def agent(symmetry: str = "both", **config) -> SAC:
    torch.manual_seed(0)
    return SAC(SACConfig(batch_size=N, gamma=0.9, **config), replace(SMALL, symmetry=symmetry), "cpu")


@pytest.mark.parametrize("symmetry", SYMMETRY_MODES)
@pytest.mark.parametrize("update_mode", ["eager", "cuda_graph"])
def test_an_update_on_the_active_slots_equals_one_on_all_slots(symmetry, update_mode):
    full = agent(symmetry, update_mode=update_mode)
    short = copy.deepcopy(full)
    for i, most in enumerate((2, 2, 3)):
        b = prefix_batch(10 + i, most)
        torch.manual_seed(100 + i)
        expected = {k: float(v) for k, v in full.update_batch(b).items()}
        torch.manual_seed(100 + i)
        got = {k: float(v) for k, v in short.update_batch(trim_slots(b, most)).items()}
        assert expected.keys() == got.keys()
        for key in expected:
            assert got[key] == pytest.approx(expected[key], rel=TOL, abs=TOL), key
    for name in ("policy", "critic", "target_critic"):
        for x, y in zip(getattr(full, name).parameters(), getattr(short, name).parameters()):
            assert (x - y).abs().max() <= TOL, name
    if update_mode == "cuda_graph":  # one set of static tensors per slot count
        assert sorted(short._graphed.static) == [2, 3] and sorted(full._graphed.static) == [K]


def test_a_slot_count_below_an_active_slot_is_refused():
    sac = agent()
    b = prefix_batch(5, 3)
    with pytest.raises(ValueError, match="active slot past the first 2 slots"):
        sac.act(b.tokens, b.mask, slots=2)
    sac.act(b.tokens, b.mask, slots=3)  # the extent itself is fine

    class OneBatch:  # SAC.update draws from a replay; this one always gives ``b``
        pass

    sac.make_batch = lambda replay, generator=None, demos=None, plans=None: b
    with pytest.raises(ValueError, match="active slot past the first 2 slots"):
        sac.update(OneBatch(), slots=2)
    assert sac.updates == 0
    sac.update(OneBatch(), slots=3)
    assert sac.updates == 1


TINY_YAML = """
network: {width: 16, heads: 2, layers: 1, feedforward: 32, head_hidden: 16}
sac: {batch_size: 32}
replay: {capacity: 2048}
train: {warmup_steps: 2, update_ramp: 0}
toy: {num_objects: 2, scene: {max_objects: 5}}
"""


def test_the_runner_runs_the_slots_of_its_replay_and_observation(tmp_path):
    config = tmp_path / "tiny.yaml"
    config.write_text(TINY_YAML)
    runner = build_runner(load_config(parse_args(["--env", "toy", "--device", "cpu", "--num-envs", "8", "--log-dir",
                                                    str(tmp_path / "run"), "--config", str(config)])))
    assert runner.slots.count == 5  # nothing seen yet: every slot
    obs = runner.env.reset()
    seen = []
    update = runner.agent.update
    runner.agent.update = lambda replay, generator=None, slots=None, demos=None, plans=None: \
        seen.append(slots) or update(replay, generator, slots, demos, plans)
    for _ in range(4):
        obs = runner.collect(obs)
        runner.learn()
    assert int(runner.replay.slot_extent) == 2 and runner.slots.count == 2
    assert seen and set(seen) == {2}
    # A row stored with a later slot active raises the count for every later update.
    runner.replay.mask[0, 0, 3] = 1.0
    runner.replay.slot_extent.fill_(4)
    runner.collect(obs)
    assert runner.slots.count == 4
