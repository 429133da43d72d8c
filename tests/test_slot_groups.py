"""Rows at their own slot count (``SACConfig.slot_groups``): a batch drawn as groups of one slot
extent each, whose sizes follow the stored counts in expectation, and an update that runs each
group on its own slots equals one that runs every row at the largest extent."""

from __future__ import annotations

import copy
import dataclasses

import pytest
import torch

from scenes import spaces
from scenes.layout import END_REASONS
from train.replay import ReplayBuffer, ReplayConfig, row_extent
from train.sac import slot_plan
from tests.test_train_slots import TINY_YAML, agent, prefix_batch

K = 8


def test_slot_plan_gives_each_extent_its_stored_share_in_expectation():
    counts = [0, 700, 250, 0, 50, 0, 0, 0, 0]
    grid = [(i + 0.5) / 4096 for i in range(4096)]  # u uniform: the mean over a fine grid is the expectation
    for rows, quanta in ((4096, 16), (2048, 32), (100, 16)):
        plans = [slot_plan(counts, rows, quanta, u) for u in grid]
        for plan in plans:
            assert sum(n for _, n in plan) == rows and all(n > 0 for _, n in plan)
            assert [e for e, _ in plan] == sorted(e for e, _ in plan) and {e for e, _ in plan} <= {1, 2, 4}
            if rows % quanta == 0:
                assert all(n % (rows // quanta) == 0 for _, n in plan)
        for extent in (1, 2, 4):
            mean = sum(dict(plan).get(extent, 0) for plan in plans) / len(plans)
            share = rows * counts[extent] / sum(counts)  # an independent count: the uniform draw's expectation
            assert mean == pytest.approx(share, abs=0.01 * rows / quanta + (1.0 if rows % quanta else 0.0)), extent
    # A rare extent (0.1 % of the rows stored) is drawn now and then, not never.
    rare = [slot_plan([0, 999, 1], 4096, 16, u) for u in grid]
    assert 0 < sum(dict(plan).get(2, 0) for plan in rare) / len(rare) == pytest.approx(4.096, abs=0.1)
    assert slot_plan([0, 0, 0], 64, 16, 0.3) == ((2, 64),)  # nothing valid: every row at the largest extent
    assert slot_plan([0, 5, 5], 0, 16, 0.3) == ()


def mixed_replay(worlds: int = 12, steps: int = 6, invalid_world: int | None = None, gap: float = 0.3) -> ReplayBuffer:
    """A replay whose world w holds rows of extent 1 + w % 3 (prefix masks), tokens marking (step, world)."""
    replay = ReplayBuffer(ReplayConfig(capacity=worlds * steps), worlds, K, "cpu")
    extent = 1 + torch.arange(worlds) % 3
    mask = (torch.arange(K) < extent[:, None]).float()
    for t in range(steps):
        tokens = torch.zeros(worlds, K, spaces.TOKEN_DIM)
        tokens[..., 0] = t + 100 * torch.arange(worlds).view(-1, 1).float()
        tokens *= mask.unsqueeze(-1)
        end = torch.zeros(worlds, dtype=torch.long)
        if invalid_world is not None:
            end[invalid_world] = END_REASONS.index("non-finite state")
        replay.add(tokens, mask, torch.zeros(worlds, 8), torch.zeros(worlds), tokens, torch.zeros(worlds, dtype=torch.bool),
                   torch.zeros(worlds, dtype=torch.bool), end, torch.full((worlds,), gap))
    return replay


def test_a_group_is_drawn_uniformly_from_the_valid_rows_of_its_extent():
    replay = mixed_replay(invalid_world=4)  # world 4 (extent 2) is never valid
    assert replay.extent_counts().tolist() == [0, 24, 18, 24, 0, 0, 0, 0, 0]
    torch.manual_seed(0)
    batch = replay.sample_groups(((1, 6000), (2, 3000)), torch.Generator().manual_seed(1))
    extents = row_extent(batch.mask)
    assert extents[:6000].eq(1).all() and extents[6000:].eq(2).all()
    assert not batch.world.eq(4).any()
    for part, stratum in ((slice(0, 6000), 24), (slice(6000, None), 18)):
        ids = (batch.row[part] * 100 + batch.world[part]).tolist()
        hits = torch.tensor([ids.count(i) for i in set(ids)], dtype=torch.float)
        assert len(hits) == stratum  # every valid transition of the extent, and only those
        expected = len(ids) / stratum
        assert (hits - expected).abs().max() < 5 * expected ** 0.5  # uniform within it


def grouped(batch, extents):
    """``batch`` sorted by row extent, cut to the largest, with its row groups."""
    order = torch.argsort(extents, stable=True)
    batch = dataclasses.replace(batch, **{f.name: getattr(batch, f.name)[order] for f in dataclasses.fields(batch)
                                          if isinstance(getattr(batch, f.name), torch.Tensor)})
    extents = extents[order]
    groups, start = [], 0
    for e in sorted(set(extents.tolist())):
        end = start + int((extents == e).sum())
        groups.append((start, end, e))
        start = end
    top = groups[-1][2]
    cut = dataclasses.replace(batch, tokens=batch.tokens[:, :top], next_tokens=batch.next_tokens[:, :top],
                              mask=batch.mask[:, :top])
    return dataclasses.replace(cut, groups=tuple(groups)), cut


@pytest.mark.parametrize("symmetry", ["none", "both"])
@pytest.mark.parametrize("update_mode", ["eager", "cuda_graph"])
def test_a_grouped_update_equals_a_full_update_on_the_same_rows(monkeypatch, symmetry, update_mode):
    # The policy's noise as a function of the row (not of the draw's order), so both see the same.
    monkeypatch.setattr(torch, "randn_like", lambda x: torch.sin(37.0 * x + 1.0))
    full = agent(symmetry, update_mode=update_mode)
    for net in (full.policy, full.critic, full.target_critic):
        net.double()  # float64: Adam's normalised steps would amplify float32 reassociation to ~1e-5
    split = copy.deepcopy(full)
    for i, most in enumerate((3, 2, 3)):
        b = prefix_batch(20 + i, most)
        b = dataclasses.replace(b, **{f.name: getattr(b, f.name).double() for f in dataclasses.fields(b)
                                      if isinstance(getattr(b, f.name), torch.Tensor) and getattr(b, f.name).is_floating_point()})
        by_groups, everything = grouped(b, row_extent(b.mask))
        assert len(by_groups.groups) == most
        expected = {k: float(v) for k, v in full.update_batch(everything).items()}
        got = {k: float(v) for k, v in split.update_batch(by_groups).items()}
        assert expected.keys() == got.keys()
        for key in expected:
            assert got[key] == pytest.approx(expected[key], rel=1e-9, abs=1e-9), key
    for name in ("policy", "critic", "target_critic"):
        for x, y in zip(getattr(full, name).parameters(), getattr(split, name).parameters()):
            assert (x - y).abs().max() <= 1e-9, name
    if update_mode == "cuda_graph":  # one static batch per layout: the groups are part of it
        assert all(isinstance(key, tuple) for key in split._graphed.static)


def test_demo_and_online_rows_of_one_extent_run_together():
    sac = agent(demo_fraction=0.25)
    online, demos = mixed_replay(gap=0.3), mixed_replay(gap=0.7)
    plans = (((1, 16), (2, 16), (3, 16)), ((1, 8), (3, 8)))
    batch = sac.make_batch(online, torch.Generator().manual_seed(0), demos, plans)
    assert batch.groups == ((0, 24, 1), (24, 40, 2), (40, 64, 3))
    extents = row_extent(batch.mask)
    for a, b, k in batch.groups:
        assert extents[a:b].eq(k).all()
    assert batch.gap.gt(0.5).sum() == 16 == sac.demo_rows()  # the demo rows, all kept
    assert batch.gap[:24].gt(0.5).sum() == 8 and batch.gap[24:40].gt(0.5).sum() == 0
    from train.sac import SACConfig

    with pytest.raises(ValueError, match="SACConfig.slot_group_quanta must be >= 1, got 0"):
        SACConfig(slot_group_quanta=0)
    with pytest.raises(ValueError, match="holds 40 rows, the part 48"):
        sac.make_batch(online, None, demos, (((1, 40),), ((1, 16),)))


@pytest.mark.parametrize("slot_groups,quanta", [(True, 16), (True, 2), (False, 16)])
def test_the_runner_runs_each_row_group_at_its_own_extent(tmp_path, slot_groups, quanta):
    from train.config import load_config, parse_args
    from train.runner import build_runner

    config = tmp_path / "tiny.yaml"
    config.write_text(TINY_YAML)
    run = load_config(parse_args(["--env", "toy", "--device", "cpu", "--num-envs", "8", "--log-dir",
                                  str(tmp_path / "run"), "--config", str(config)]))
    run = dataclasses.replace(run, sac=dataclasses.replace(run.sac, slot_groups=slot_groups, slot_group_quanta=quanta))
    runner = build_runner(run)
    obs = runner.env.reset()
    for _ in range(3):
        obs = runner.collect(obs)
    runner.replay.mask[:, :3, 1:] = 0.0  # worlds 0-2 hold one active slot, worlds 3-7 two
    runner.replay.extent[:, :3] = 1
    seen = []
    step = runner.agent.update_batch
    runner.agent.update_batch = lambda batch: seen.append(batch) or step(batch)
    runner.learn()
    assert seen
    for batch in seen:
        extents = row_extent(batch.mask)
        if slot_groups:
            assert {k for _, _, k in batch.groups} <= {1, 2} and batch.groups[-1][1] == 32
            assert all((b - a) % (32 // quanta) == 0 for a, b, _ in batch.groups)  # multiples of batch / quanta
            for a, b, k in batch.groups:
                assert extents[a:b].eq(k).all() and batch.world[a:b].lt(3).eq(k == 1).all()
        else:
            assert batch.groups is None and batch.mask.shape[1] == 2
