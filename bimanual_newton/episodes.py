"""What episodes are drawn from: the configs turned into the reset kernel's parameters.

``kernels.reset`` draws every episode on the device from one :class:`~kernels.reset.EpisodeSampling`
struct; this module builds it (regions, spacing rules, air-goal rule, the Panda's kinematics) from the
scene and task configs, once per env.
"""

from __future__ import annotations

import warp as wp

from kernels.reset import AIR_PER_EPISODE, AIR_PER_OBJECT, FALLBACK_GOAL, FALLBACK_OBJECT, MAX_OBJECTS, EpisodeSampling
from scenes.layout import resting_height
from scenes.scene import READY_Q, SceneConfig

from .config import EnvConfig
from .sim import table_layout


def block_extent(scene: SceneConfig) -> tuple[float, float, float]:
    """Block extent in its body frame: (long side along x, side closed on by the fingers, height).

    ``scenes.scene._build_world`` builds the box with hx = size[2] / 2, hy = size[0] / 2, hz = size[1] / 2.
    """
    s = scene.object_size
    return (s[2], s[0], s[1])


def episode_sampling(config: EnvConfig, *, park_position: wp.array, dh: wp.array, tcp_in_link7: wp.transform,
                     device=None) -> EpisodeSampling:
    """The reset kernel's parameters for ``config``; ``park_position`` (K,), ``dh`` (7,) and
    ``tcp_in_link7`` come from the built simulation and IK."""
    scene, task = config.scene, config.task
    if scene.max_objects > MAX_OBJECTS:
        raise ValueError(f"SceneConfig.max_objects must be <= {MAX_OBJECTS}, got {scene.max_objects}")
    p = EpisodeSampling()
    p.gap_jitter = config.curriculum.gap_jitter
    p.base_position_noise = task.base_position_noise
    p.base_yaw_noise = task.base_yaw_noise
    p.object_yaw_flip = 1 if task.object_yaw == "flip" else 0
    p.object_yaw_noise = task.object_yaw_noise
    p.air_goal_rule = AIR_PER_EPISODE if task.air_goal_rule == "episode" else AIR_PER_OBJECT
    p.air_goal_prob = task.air_goal_prob
    p.air_goal_max_objects = task.air_goal_max_objects
    p.start_in_hand_prob = task.start_in_hand_prob
    p.object_region = wp.vec2(*task.object_region)
    p.object_spacing = wp.vec2(*task.object_spacing)
    p.goal_region = wp.vec3(*task.goal_region)
    p.goal_spacing = wp.vec2(*task.goal_spacing)
    p.placement_tries = task.placement_tries
    p.placement_restarts = task.placement_restarts
    p.placement_fallbacks = wp.zeros(2, dtype=wp.int32, device=device)
    p.edge_margin = task.table_edge_margin
    p.layout = table_layout(scene)
    p.rest_height = resting_height(scene.object_size)
    p.object_extent = wp.vec3(*block_extent(scene))
    p.park_position = park_position
    p.ready_q = wp.array(READY_Q, dtype=wp.float32, device=device)
    p.dh = dh
    p.tcp_in_link7 = tcp_in_link7
    return p


def placement_fallbacks(sampling: EpisodeSampling) -> dict[str, int]:
    """{"goals": n, "objects": n}: goals and initial blocks kept without the spacing rule so far."""
    counts = sampling.placement_fallbacks.numpy()
    return {"goals": int(counts[FALLBACK_GOAL]), "objects": int(counts[FALLBACK_OBJECT])}
