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

from bimanual_newton import CurriculumConfig, EnvConfig, TaskConfig, make_env
from scenes.scene import SceneConfig, arm_base_xform

from .test_limits import DATASHEET_LOWER, DATASHEET_UPPER
from .test_panda import _pose_matrix, numpy_tcp
from .test_reset_curriculum import REST_Z, Harness, within_band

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
    base = _pose_matrix(np.array(list(arm_base_xform(SCENE, 0, SCENE.table_gap))))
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


def test_in_hand_starts_at_the_configured_rate(harness):
    for prob in (0.2, 0.6):
        task = replace(TaskConfig(), start_in_hand_prob=prob)
        held = []
        for _ in range(4):
            r = harness.reset(curriculum=(0.1, 0.5, 2.0), task=task)
            held.append(r["pose"][:, 0, 2] > REST_Z + 0.05)  # block 0 up in a hand, not on its table
            assert (r["pose"][:, 1, 2] < REST_Z + 1e-3).all(), "only block 0 starts in a hand"
        held = np.concatenate(held)
        assert within_band(held.sum(), held.size, prob), (prob, held.mean())


@pytest.mark.parametrize("gap", [0.30])
def test_a_block_started_in_the_hand_is_still_held_after_one_second(gap):
    task = replace(TaskConfig(), start_in_hand_prob=1.0, steps_per_object=1000, idle_steps=1000)
    cfg = EnvConfig(task=task, curriculum=CurriculumConfig(mode="fixed", gap_initial=gap, gap_final=gap,
                                                           objects_initial=2.0, objects_final=2.0), seed=5)
    env = make_env(2, device="cpu", config=cfg)
    obs = env.reset()
    arm = (obs.objects[:, 0, 0] > 0).long()  # block 0's start table = its holding arm
    actions = torch.zeros(2, 8)
    actions[torch.arange(2), 4 * arm + 3] = -1.0  # keep that hand closed, nothing else moves
    actions[torch.arange(2), 4 * (1 - arm) + 3] = 1.0
    start = obs.objects[:, 0, :3].clone()
    for _ in range(10):  # 10 control steps = 1 s
        obs, *_ = env.step(actions)
    block = obs.objects[:, 0, :3]
    tcp = obs.robot[torch.arange(2), arm, :3]
    assert ((block - tcp).norm(dim=-1) < 0.02).all(), (block, tcp)
    assert ((block - start).norm(dim=-1) < 0.02).all(), (block, start)
    assert (block[:, 2] > 0.1).all(), "still up in the air (the scene frame's z is above the table top)"
