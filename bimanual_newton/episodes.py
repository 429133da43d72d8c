"""What episodes are drawn from: the configs turned into the reset kernel's parameters.

``kernels.reset`` draws every episode on the device from one :class:`~kernels.reset.EpisodeSampling`
struct; this module builds it (slot grids, pitches, regions, the Panda's kinematics) from the
scene and task configs, once per env.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from kernels.reset import MAX_OBJECTS, MAX_SLOTS, EpisodeSampling
from scenes.layout import resting_height
from scenes.scene import READY_Q, SceneConfig

from .config import EnvConfig, TaskConfig

OBJECT_MARGIN = 0.005
"""Clearance between the rotated footprints of two initial blocks [m]."""
GOAL_MARGIN = 0.01
"""Clearance between two goal blocks side by side (along y) [m]."""


def block_extent(scene: SceneConfig) -> tuple[float, float, float]:
    """Block extent in its body frame: (long side along x, side closed on by the fingers, height).

    ``scenes.scene._build_world`` builds the box with hx = size[2] / 2, hy = size[0] / 2, hz = size[1] / 2.
    """
    s = scene.object_size
    return (s[2], s[0], s[1])


def _grid(region: tuple[float, float], pitch: tuple[float, float]) -> tuple[int, int]:
    # Centres span the region, so n points fit when (n - 1) * pitch <= extent.
    cols = min(int(math.floor(region[0] / pitch[0] + 1e-6)) + 1, MAX_SLOTS)
    rows = max(1, min(int(math.floor(region[1] / pitch[1] + 1e-6)) + 1, MAX_SLOTS // cols))
    return cols, rows


def object_slot_grid(scene: SceneConfig, task: TaskConfig) -> tuple[tuple[int, int], tuple[float, float]]:
    """((cols, rows), (pitch_x, pitch_y)) of the initial-block grid on each table.

    The pitch is the axis-aligned footprint of a block at any yaw in +-object_yaw_noise, plus
    ``OBJECT_MARGIN``.
    """
    length, width, _ = block_extent(scene)
    yaw = np.linspace(-task.object_yaw_noise, task.object_yaw_noise, 721)
    fx = np.max(length * np.abs(np.cos(yaw)) + width * np.abs(np.sin(yaw)))
    fy = np.max(length * np.abs(np.sin(yaw)) + width * np.abs(np.cos(yaw)))
    pitch = (float(fx) + OBJECT_MARGIN, float(fy) + OBJECT_MARGIN)
    grid = _grid(task.object_region, pitch)
    if 2 * grid[0] * grid[1] < scene.max_objects:
        raise ValueError(f"TaskConfig.object_region {task.object_region} holds {2 * grid[0] * grid[1]} blocks on two "
                         f"tables at yaw noise {task.object_yaw_noise}; SceneConfig.max_objects is {scene.max_objects}")
    return grid, pitch


def goal_slot_grid(scene: SceneConfig, task: TaskConfig) -> tuple[tuple[int, int], tuple[float, float]]:
    """((cols, rows), (pitch_x, pitch_y)) of the goal grid: blocks resting at two goals, long
    side across the gap, never overlap (end to end in x, ``GOAL_MARGIN`` apart side by side)."""
    length, width, _ = block_extent(scene)
    pitch = (length, width + GOAL_MARGIN)
    grid = _grid(task.goal_region[:2], pitch)
    if 2 * grid[0] * grid[1] < scene.max_objects:
        raise ValueError(f"TaskConfig.goal_region {task.goal_region} holds {2 * grid[0] * grid[1]} goals on two "
                         f"tables; SceneConfig.max_objects is {scene.max_objects}")
    return grid, pitch


def episode_sampling(config: EnvConfig, *, park_position: wp.array, dh: wp.array, tcp_in_link7: wp.transform,
                     device=None) -> EpisodeSampling:
    """The reset kernel's parameters for ``config``; ``park_position`` (K,), ``dh`` (7,) and
    ``tcp_in_link7`` come from the built simulation and IK."""
    scene, task = config.scene, config.task
    if scene.max_objects > MAX_OBJECTS:
        raise ValueError(f"SceneConfig.max_objects must be <= {MAX_OBJECTS}, got {scene.max_objects}")
    (ocols, orows), opitch = object_slot_grid(scene, task)
    (gcols, grows), gpitch = goal_slot_grid(scene, task)
    p = EpisodeSampling()
    p.gap_jitter = config.curriculum.gap_jitter
    p.base_position_noise = task.base_position_noise
    p.base_yaw_noise = task.base_yaw_noise
    p.object_yaw_noise = task.object_yaw_noise
    p.air_goal_prob = task.air_goal_prob
    p.start_in_hand_prob = task.start_in_hand_prob
    p.object_grid = wp.vec2i(ocols, orows)
    p.object_pitch = wp.vec2(*opitch)
    p.object_region = wp.vec2(*task.object_region)
    p.goal_grid = wp.vec2i(gcols, grows)
    p.goal_pitch = wp.vec2(*gpitch)
    p.goal_region = wp.vec3(*task.goal_region)
    p.table_width = scene.table_size[0]
    p.table_top = scene.table_top
    p.rest_height = resting_height(scene.object_size)
    p.arm_mount = wp.vec2(*scene.arm_mount)
    p.object_extent = wp.vec3(*block_extent(scene))
    p.park_position = park_position
    p.ready_q = wp.array(READY_Q, dtype=wp.float32, device=device)
    p.dh = dh
    p.tcp_in_link7 = tcp_in_link7
    return p
