"""Independent RNG streams in the episode draw.

A sub-draw of the reset kernel (the two random orders of ``kernels.reset.draw_tables``) runs on a child
stream. Started at the parent's state (``wp.uint32(wp.randi(s))``: ``randi`` returns the new state), the
child replays the parent's next draws, and which block the held arm gets ties to its goal table: the held
block had a handover in 55 % of episodes at 4 blocks and 60 % at 8. The reference puts block 0 into a
random arm's hand whatever its goal, so its share is 1/2.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import warp as wp

from bimanual_newton.config import TaskConfig
from kernels.placement import child_stream

from .test_reset_curriculum import N, SCENE, Harness

DRAWS = 4
"""Draws compared per stream pair."""


@pytest.fixture(scope="module")
def harness():
    from scenes.scene import build_scene

    return Harness(build_scene(N, SCENE, device="cpu"))


@wp.kernel
def parent_and_children_kernel(
    seed: int,
    # outputs
    draws: wp.array3d[wp.int32],  # (T, 4, DRAWS) parent after the draw, child tag 1, child tag 2, parent's own state as a stream
):
    """One thread per trial: a parent stream makes one draw, then the parent and three streams started from
    that draw (two child streams, and the parent's state itself as the old code did) each draw DRAWS more."""
    t = wp.tid()
    parent = wp.rand_init(seed, t)
    d = wp.randi(parent)
    a = child_stream(d, 1)
    b = child_stream(d, 2)
    same = wp.uint32(d)
    for i in range(draws.shape[2]):
        draws[t, 0, i] = wp.randi(parent)
        draws[t, 1, i] = wp.randi(a)
        draws[t, 2, i] = wp.randi(b)
        draws[t, 3, i] = wp.randi(same)


def test_child_streams_do_not_repeat_their_parent_or_each_other():
    trials = 4096
    draws = wp.zeros((trials, 4, DRAWS), dtype=wp.int32, device="cpu")
    wp.launch(parent_and_children_kernel, dim=trials, inputs=[3], outputs=[draws], device="cpu")
    d = draws.numpy()
    parent, a, b, same = d[:, 0], d[:, 1], d[:, 2], d[:, 3]
    assert (same == parent).all(), "control: the parent's own state as a stream repeats the parent exactly"
    # 32-bit draws: a chance match anywhere in 4096 x 4 x 3 pairs has probability ~1e-5.
    for name, x, y in (("child 1 vs parent", a, parent), ("child 2 vs parent", b, parent), ("child 1 vs 2", a, b)):
        assert not (x == y).any(), f"{name}: {(x == y).sum()} repeated draws"
    # Nor shifted by one draw (a child one step ahead of or behind the parent).
    assert not (a[:, 1:] == parent[:, :-1]).any() and not (a[:, :-1] == parent[:, 1:]).any()


@pytest.mark.parametrize("blocks", [4, 8])
def test_the_held_block_goes_to_a_random_arm(harness, blocks):
    """``start_in_hand_prob=1``, 40 resets x 256 worlds = 10,240 episodes: block 0 starts in a hand and
    its goal is on the other table in 0.50 +- 0.02 of them (4 sigma: 0.020), from either arm alike."""
    task = replace(TaskConfig(), start_in_hand_prob=1.0)
    handover, arm = [], []
    for seed in range(40):
        r = harness.reset(curriculum=(0.30, 0.8, float(blocks)), task=task, seed=seed)
        assert (r["num_objects"] == blocks).all()
        held_arm = r["object_table"][:, 0]  # a held block's start table is its arm's
        handover.append(r["goal_table"][:, 0] != held_arm)
        arm.append(held_arm)
    handover, arm = np.concatenate(handover), np.concatenate(arm)
    assert abs(handover.mean() - 0.5) <= 0.02, handover.mean()
    assert abs(arm.mean() - 0.5) <= 0.02, arm.mean()
    for a in (0, 1):
        assert abs(handover[arm == a].mean() - 0.5) <= 0.03, (a, handover[arm == a].mean())
