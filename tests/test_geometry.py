"""Scene geometry against the reference code's numbers: tables, arm bases and the TCP clip box.

Kernels only (``kernels.layout.apply_world_layout``, ``kernels.actions.apply_actions``) on a scene of
their own; nothing is stepped. Expected values are the reference's formulas written out here.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import warp as wp

from dataclasses import replace

from kernels.actions import action_rule
from bimanual_newton.config import ActionConfig, EnvConfig
from kernels.layout import table_layout
from kernels.actions import action_inputs, apply_actions, workspace_point
from kernels.layout import (TableLayout, apply_world_layout, cut_region_centre_x, region_centre_x, region_cut, table_centre_x,
                            world_indices)
from scenes.config import SceneConfig
from scenes.scene import build_scene

REF_BASE = ((-0.35, -0.5), (0.35, 0.5))
"""Reference code: arm 0's base at (-0.35, -0.5) facing +y, arm 1's at (+0.35, +0.5) facing -y."""
REF_TABLE_WIDTH = 0.7 - 0.10
"""Reference code: tables are 0.7 m - the initial gap wide."""


@pytest.fixture(scope="module")
def scene():
    return build_scene(2, device="cpu")


def layout_poses(scene, scene_config: SceneConfig, gaps, offsets):
    """(table poses (N, 2, 7), base poses (N, 2, 7)) after the layout kernel for per-world gaps/offsets."""
    idx = scene.indices
    apply_world_layout(world_mask=wp.array([1, 1], dtype=wp.int32, device="cpu"),
                       table_gap=wp.array(gaps, dtype=wp.float32, device="cpu"),
                       base_offset=wp.array(offsets, dtype=wp.vec3, device="cpu"),
                       index=world_indices(table_joint=idx.table_joint, arm_root_joint=idx.arm_root_joint),
                       layout=table_layout(scene_config), joint_X_p=scene.model.joint_X_p)
    x = scene.model.joint_X_p.numpy()
    return x[idx.table_joint.numpy()], x[idx.arm_root_joint.numpy()]


def yaw_of(q):
    return 2.0 * math.atan2(q[5], q[6])  # (x, y, z, qx, qy, qz, qw), a turn about z


@pytest.mark.parametrize("gap", [0.10, 0.30])
def test_bases_stay_put_and_tables_move(scene, gap):
    offsets = [[(0.0, 0.0, 0.0)] * 2, [(0.02, -0.01, 0.05)] * 2]  # world 1: 2 cm forward, 1 cm right, 0.05 rad
    tables, bases = layout_poses(scene, SceneConfig(), [gap, gap], offsets)
    for w in range(2):
        for arm, sign in ((0, -1.0), (1, 1.0)):
            assert np.allclose(tables[w, arm, :3], [sign * 0.5 * (REF_TABLE_WIDTH + gap), 0.0, 0.2], atol=1e-6)
    for arm, sign in ((0, -1.0), (1, 1.0)):
        assert np.allclose(bases[0, arm, :3], [*REF_BASE[arm], 0.4], atol=1e-6)
        facing = math.pi / 2 if arm == 0 else -math.pi / 2  # arm 0 faces +y
        assert abs(math.remainder(yaw_of(bases[0, arm]) - facing, 2 * math.pi)) < 1e-5
        # Offsets (forward, left) are in the arm's own (turned) frame.
        yaw = facing + 0.05
        forward, left = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
        expected = np.array(REF_BASE[arm]) + 0.02 * forward - 0.01 * left
        assert np.allclose(bases[1, arm, :2], expected, atol=1e-6), (arm, bases[1, arm, :2], expected)
        assert abs(math.remainder(yaw_of(bases[1, arm]) - facing - 0.05, 2 * math.pi)) < 1e-5


@pytest.mark.parametrize("gap", [0.10, 0.30])
def test_tcp_clip_box_is_fixed_and_the_hands_meet_4cm_apart(gap):
    """Full actions far past the box clip every TCP target to +-0.35 -+ 0.33 in x, +-0.2 in y, 0.02-0.32 up."""
    cfg = EnvConfig()
    a = cfg.action
    n = 4
    dev = "cpu"
    tcp = np.zeros((n, 2, 7), np.float32)
    tcp[..., 0] = [-0.35, 0.35]
    tcp[..., 2] = 0.6
    tcp[..., 6] = 1.0
    signs = np.array([[1, 1, 1], [-1, -1, -1], [1, -1, 1], [-1, 1, -1]], np.float32)  # per world
    actions = np.zeros((n, 8), np.float32)
    for arm in range(2):
        actions[:, 4 * arm: 4 * arm + 3] = signs
    target = wp.array(tcp[..., :3] + signs[:, None, :] * 5.0, dtype=wp.vec3, device=dev)  # filter state far out too
    q_start = wp.array(np.array([[0, 9], [18, 27], [36, 45], [54, 63]], np.int32), dtype=wp.int32, device=dev)
    apply_actions(
        actions=wp.array(actions, dtype=wp.float32, device=dev),
        tcp_pose=wp.array(tcp, dtype=wp.transform, device=dev),
        inputs=action_inputs(
            rule=action_rule(replace(a, target_filter=0.5), control_dt=2.5),  # 5 m per step, filter state far out too
            layout=table_layout(cfg.scene), table_gap=wp.full(n, gap, dtype=wp.float32, device=dev),
            tcp_vel=wp.zeros((n, 2), dtype=wp.vec3, device=dev), arm_q_start=q_start),
        joint_q=wp.zeros(72, dtype=wp.float32, device=dev), tcp_target=target,
        joint_target_q=wp.zeros(72, dtype=wp.float32, device=dev),
    )
    t = target.numpy()
    x_box = {0: (-0.68, -0.02), 1: (0.02, 0.68)}
    for w in range(n):
        for arm in range(2):
            lo, hi = x_box[arm]
            expected = [hi if signs[w, 0] > 0 else lo, 0.2 * signs[w, 1], 0.4 + (0.32 if signs[w, 2] > 0 else 0.02)]
            assert np.allclose(t[w, arm], expected, atol=1e-5), (w, arm, t[w, arm], expected)
    assert ActionConfig().workspace_x == (-0.33, 0.33)


@wp.kernel
def _layout_twins_kernel(gap: wp.array[wp.float32],  # (G,) [m]
                         u: wp.array[wp.float32],  # (G,) arm-local workspace x [m]
                         extent: wp.vec2,  # region x extent [m], edge margin [m]
                         layout: TableLayout,
                         # outputs
                         out: wp.array3d[wp.float32]):  # (G, 2 arms, 6)
    """One thread per (gap, arm): the Warp layout formulas of ``kernels.layout`` / ``kernels.actions``."""
    g, arm = wp.tid()
    cut = region_cut(gap[g], extent[0], extent[1], layout)
    out[g, arm, 0] = table_centre_x(arm, gap[g], layout)
    out[g, arm, 1] = region_centre_x(arm, gap[g], layout)
    out[g, arm, 2] = cut[0]
    out[g, arm, 3] = cut[1]
    out[g, arm, 4] = workspace_point(arm, gap[g], layout, wp.vec3(u[g], 0.0, 0.0))[0]
    out[g, arm, 5] = cut_region_centre_x(arm, gap[g], cut[0], layout)


@pytest.mark.parametrize("scene_config", [SceneConfig(), SceneConfig(region_x=0.41, table_size=(0.55, 2.0, 0.4))])
def test_torch_and_warp_region_geometry_are_the_same_numbers(scene_config):
    """The torch twin (``SceneConfig.table_centre_x`` / ``region_centre_x`` / ``region_cut`` /
    ``cut_region_centre_x`` / ``workspace_x``, read by the reward's goal sampler, the toy and the expert) and the Warp twin (``kernels.layout``,
    ``kernels.actions.workspace_point``, read by the reset and action kernels) give bit-equal float32
    numbers on the same gaps, over cut and uncut regions."""
    gaps = np.array([0.0, 0.10, 0.13, 0.30, 0.47, 0.62, 1.0], np.float32)
    u = np.linspace(-0.33, 0.33, len(gaps)).astype(np.float32)
    extent, margin = float(np.float32(0.4)), float(np.float32(0.02))
    out = wp.zeros((len(gaps), 2, 6), dtype=wp.float32, device="cpu")
    wp.launch(_layout_twins_kernel, dim=(len(gaps), 2), device="cpu",
              inputs=[wp.array(gaps, dtype=wp.float32, device="cpu"), wp.array(u, dtype=wp.float32, device="cpu"),
                      wp.vec2(extent, margin), table_layout(scene_config)], outputs=[out])
    warp_numbers = out.numpy()
    gap, ut = torch.from_numpy(gaps), torch.from_numpy(u)
    for arm in range(2):
        cut = scene_config.region_cut(gap, extent, margin)
        torch_numbers = torch.stack([scene_config.table_centre_x(arm, gap), scene_config.region_centre_x(arm, gap),
                                     cut[0], cut[1], scene_config.workspace_x(arm, gap, ut),
                                     scene_config.cut_region_centre_x(arm, gap, cut[0])], -1)
        assert torch_numbers.dtype == torch.float32
        np.testing.assert_array_equal(torch_numbers.numpy(), warp_numbers[:, arm], err_msg=f"arm {arm}")
    assert (warp_numbers[:, 1, 2] > 0).any() and (warp_numbers[:, 1, 2] == 0).any(), "cut and uncut regions both tested"
