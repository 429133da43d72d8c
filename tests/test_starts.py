"""Episode starts of the reference task: random reachable arm poses and blocks starting in the hand.

The start-pose set is checked with the numpy DH of tests.test_panda (not the kernel that solved it);
the in-hand start with the real physics (the block is still held after 1 s).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from bimanual_newton import CurriculumConfig, EnvConfig, TaskConfig, episodes, make_env
from scenes.config import TABLE_GAP, SceneConfig
from scenes.scene import arm_base_xform

from .test_limits import DATASHEET_LOWER, DATASHEET_UPPER
from .test_panda import _pose_matrix, numpy_tcp
from .test_reset_curriculum import H, L, N, W, Harness, held_blocks, within_band

SCENE = SceneConfig()


@pytest.fixture(scope="module")
def harness():
    from scenes.scene import build_scene

    return Harness(build_scene(256, SCENE, device="cpu"))


def test_start_poses_are_reachable_pointing_down_and_spread(harness):
    harness.reset(task=TaskConfig())
    poses = harness.sampling.start_poses.numpy().astype(np.float64)
    task = TaskConfig()
    assert task.start_pose_count // 2 <= len(poses) <= task.start_pose_count
    assert ((poses >= np.array(DATASHEET_LOWER) - 1e-6) & (poses <= np.array(DATASHEET_UPPER) + 1e-6)).all()
    base = _pose_matrix(np.array(list(arm_base_xform(SCENE, 0, TABLE_GAP))))
    tcp = np.array([numpy_tcp(base, q) for q in poses])  # (S, 4, 4)
    p = tcp[:, :3, 3]
    ex, ey = task.start_tcp_region
    lo, hi = task.start_tcp_height
    assert (np.abs(p[:, 0] + 0.35) <= 0.5 * ex + 2e-3).all() and (np.abs(p[:, 1]) <= 0.5 * ey + 2e-3).all()
    assert ((p[:, 2] >= SCENE.table_top + lo - 2e-3) & (p[:, 2] <= SCENE.table_top + hi + 2e-3)).all()
    assert (tcp[:, 2, 2] < -0.999).all(), "TCP z axis points down"
    assert (np.abs(tcp[:, 0, 0]) > 0.999).all(), "fingers close along y: TCP x across the gap"
    # Spread over the region, not a handful of poses (uniform: std = extent / sqrt(12)).
    for axis, extent in ((0, ex), (1, ey), (2, hi - lo)):
        assert p[:, axis].std() > 0.7 * extent / math.sqrt(12), (axis, p[:, axis].std())


def test_resets_draw_start_poses_per_arm(harness):
    r = harness.reset(task=replace(TaskConfig(), start_in_hand_prob=0.0))
    poses = harness.sampling.start_poses.numpy()
    q = r["joint_q"][harness.scene.indices.arm_q_start.numpy()[..., None] + np.arange(7)]  # (N, 2, 7)
    row = np.abs(q[..., None, :] - poses).max(-1).argmin(-1)  # (N, 2)
    assert np.allclose(q, poses[row], atol=1e-6)
    assert len(np.unique(row)) > 0.6 * len(poses), "most start poses get drawn"
    assert (row[:, 0] != row[:, 1]).mean() > 0.9, "the arms draw independently"
    ready = harness.reset(task=replace(TaskConfig(), start_pose="ready", start_in_hand_prob=0.0))
    q = ready["joint_q"][harness.scene.indices.arm_q_start.numpy()[..., None] + np.arange(7)]
    assert np.allclose(q, q[0, 0]), "start_pose='ready': one pose for every arm"


@pytest.mark.parametrize("count", [1.0, 2.0, 4.0])
def test_in_hand_rates(harness, count):
    """Reference: block 0 starts in a hand in 20 % of episodes, a random arm's whatever its goal (so
    half of them are handovers even at opposite-goal probability 0.2); with 2+ blocks block 1 starts in
    the other hand in half of those; never a third block."""
    task = TaskConfig()
    held, arm, handover = [], [], []
    for seed in range(8):
        r = harness.reset(curriculum=(0.1, 0.2, count), task=task, seed=seed)
        h = held_blocks(harness, r)
        assert not h[:, 2:].any()
        held.append(h[:, :2])
        arm.append(r["object_table"][h[:, 0], 0])
        handover.append(r["goal_table"][h[:, 0], 0] != r["object_table"][h[:, 0], 0])
    held, arm, handover = np.concatenate(held), np.concatenate(arm), np.concatenate(handover)
    assert within_band(held[:, 0].sum(), len(held), task.start_in_hand_prob), held[:, 0].mean()
    assert within_band((arm == 0).sum(), len(arm), 0.5) and within_band(handover.sum(), len(handover), 0.5)
    if count == 1.0:
        assert not held[:, 1].any()
    else:
        assert within_band(held[held[:, 0], 1].sum(), held[:, 0].sum(), task.start_second_in_hand_prob)


def aabb(centre, quat, half):
    """(lo, hi) of the world-axis box around a box of half extents ``half`` posed at (centre, quat)."""
    R = _pose_matrix(np.concatenate([centre, quat]))[:3, :3]
    h = np.abs(R) @ np.asarray(half)
    return centre - h, centre + h


def overlap(a, b):
    return bool((a[0] < b[1]).all() and (b[0] < a[1]).all())


@pytest.mark.parametrize("count", [2.0, 8.0])
def test_start_hands_low_but_clear_of_the_blocks(harness, count):
    """Start TCPs 0.02-0.20 m above the table (reference), low ones included; a hand's pads and the
    block it holds never start inside a block on the table, the table or the other hand's block."""
    task = replace(TaskConfig(), start_in_hand_prob=1.0)
    starts = harness.scene.indices.arm_q_start.numpy()
    top = SCENE.table_top
    heights = []
    for seed in range(2):
        r = harness.reset(curriculum=(0.3, 0.5, count), task=task, seed=seed)
        held = held_blocks(harness, r)
        for w in range(N):
            n = r["num_objects"][w]
            table_boxes = [aabb(r["pose"][w, k, :3], r["pose"][w, k, 3:], (0.5 * L, 0.5 * W, 0.5 * H))
                           for k in range(n) if not held[w, k]]
            hand_boxes = []
            for arm in range(2):
                dx, dy, dyaw = r["base_offset"][w, arm]
                base = np.array(list(arm_base_xform(SCENE, arm, float(r["table_gap"][w]), float(dx), float(dy), float(dyaw))))
                q = r["joint_q"][starts[w, arm] + np.arange(9)].astype(np.float64)
                tcp = numpy_tcp(_pose_matrix(base), q[:7])
                heights.append(tcp[2, 3] - top)
                boxes = [(tcp[:3, 3] - np.abs(tcp[:3, :3]) @ (0.0105, q[7] + 0.01, 0.012),
                          tcp[:3, 3] + np.abs(tcp[:3, :3]) @ (0.0105, q[7] + 0.01, 0.012))]  # the pads
                for k in np.nonzero(held[w])[0]:
                    if r["object_table"][w, k] == arm:
                        boxes.append(aabb(r["pose"][w, k, :3], r["pose"][w, k, 3:], (0.5 * L, 0.5 * W, 0.5 * H)))
                        assert boxes[-1][0][2] > top - 2e-3, "a held block starts inside the table"
                for box in boxes:
                    assert not any(overlap(box, b) for b in table_boxes), (w, arm)
                hand_boxes.append(boxes)
            assert not any(overlap(a, b) for a in hand_boxes[0] for b in hand_boxes[1]), w
    heights = np.array(heights)
    lo, hi = TaskConfig().start_tcp_height
    assert heights.min() > lo - 2e-3 and heights.max() < hi + 2e-3
    assert (heights < lo + 0.03).mean() > 0.05, "low hands are drawn (uniform: 17 % below 5 cm)"
    fallbacks = episodes.placement_fallbacks(harness.sampling)["start_poses"]
    assert fallbacks <= 0.002 * len(heights), fallbacks


@pytest.mark.parametrize("gap", [0.30])
def test_a_block_started_in_the_hand_is_still_held_after_one_second(gap):
    task = replace(TaskConfig(), start_in_hand_prob=1.0, steps_per_object=1000, idle_steps=1000)
    cfg = EnvConfig(task=task, curriculum=CurriculumConfig.fixed(gap=gap, objects=2, opposite=0.2, gap_final=gap,
                                                                  objects_final=2.0), seed=5)
    env = make_env(2, device="cpu", config=cfg)
    obs = env.reset()
    arm = (obs.objects[:, 0, 0] > 0).long()  # block 0's start table = its holding arm
    actions = torch.zeros(2, 8)
    actions[:, [3, 7]] = -1.0  # keep both hands closed (block 1 may be in the other), nothing else moves
    start = obs.objects[:, 0, :3].clone()
    grip = start - obs.robot[torch.arange(2), arm, :3]  # the grasp offset along the block
    for _ in range(10):  # 10 control steps = 1 s
        obs, *_ = env.step(actions)
    block = obs.objects[:, 0, :3]
    tcp = obs.robot[torch.arange(2), arm, :3]
    assert ((block - tcp - grip).norm(dim=-1) < 0.02).all(), (block, tcp, grip)
    assert ((block - start).norm(dim=-1) < 0.02).all(), (block, start)
