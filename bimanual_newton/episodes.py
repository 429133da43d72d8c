"""What episodes are drawn from: the configs turned into the reset kernel's parameters.

``kernels.reset`` draws every episode on the device from one :class:`~kernels.reset.EpisodeSampling`
struct; this module builds it (regions, spacing rules, air-goal rule, the Panda's kinematics) from the
scene and task configs, once per env.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import warp as wp

from kernels.ik import ik_solver, solve_start_poses
from kernels.layout import table_layout
from kernels.placement import MAX_OBJECTS
from kernels.reset import FALLBACK_GOAL, FALLBACK_OBJECT, FALLBACK_START, EpisodeSampling
from kernels.structs import struct_from
from scenes.layout import ARM_JOINTS, resting_height
from scenes.panda import JOINT_LOWER, JOINT_UPPER, PAD_HALF_HEIGHT
from scenes.config import TABLE_GAP, SceneConfig
from scenes.scene import READY_Q, arm_base_xform

from .arm_ik import down_rotation_in_base
from .config import EnvConfig


def block_extent(scene: SceneConfig) -> tuple[float, float, float]:
    """Block extent in its body frame: (long side along x, side closed on by the fingers, height).

    ``scenes.scene._build_world`` builds the box with hx = size[2] / 2, hy = size[0] / 2, hz = size[1] / 2.
    """
    s = scene.object_size
    return (s[2], s[0], s[1])


START_POSE_TOLERANCE = (1e-3, 1e-2)
"""A start-pose candidate is kept when its IK solution is this close to its target (m, rad)."""
START_POSE_IK_ITERATIONS = 200
"""DLS steps per candidate (start-up only; no per-step joint-speed cap)."""


def start_tcp_targets(config: EnvConfig) -> np.ndarray:
    """(S, 3) TCP targets of arm 0, uniform in the start region above its table (world frame, nominal gap)."""
    scene, task = config.scene, config.task
    rng = np.random.default_rng(config.seed)
    ex, ey = task.start_tcp_region
    lo, hi = task.start_tcp_height
    u = rng.random((task.start_pose_count, 3))
    x = scene.region_centre_x(0, TABLE_GAP) + ex * (u[:, 0] - 0.5)
    return np.stack([x, ey * (u[:, 1] - 0.5), scene.table_top + lo + (hi - lo) * u[:, 2]], axis=1).astype(np.float32)


def start_poses(config: EnvConfig, *, dh: wp.array, tcp_in_link7: wp.transform, device=None) -> np.ndarray:
    """(S, 7) arm joint angles the episodes start from (``TaskConfig.start_pose``).

    ``"ready"``: one row, READY_Q. ``"random"``: the reference's set of reachable configurations,
    built here once: TCP targets uniform in the start region (:func:`start_tcp_targets`), pointing
    down, each solved by DLS IK from the ready pose; candidates that do not converge within
    ``START_POSE_TOLERANCE`` are dropped. Rows are in the arm's own frame, so arm 1 uses them too
    (the mirror image).
    """
    if config.task.start_pose == "ready":
        return np.array([READY_Q[:ARM_JOINTS]], dtype=np.float32)
    base = arm_base_xform(config.scene, 0, TABLE_GAP)
    targets = start_tcp_targets(config)
    n = len(targets)
    poses = wp.zeros((n, ARM_JOINTS), dtype=wp.float32, device=device)
    errors = wp.zeros((n, 2), dtype=wp.float32, device=device)
    lower = wp.array(JOINT_LOWER, dtype=wp.float32, device=device)
    solver = ik_solver(dh=dh, tcp_in_link7=tcp_in_link7, joint_lower=lower,
                       joint_upper=wp.array(JOINT_UPPER, dtype=wp.float32, device=device), max_joint_step=lower,
                       damping=config.ik.damping, iterations=START_POSE_IK_ITERATIONS)  # max_joint_step: not read
    solve_start_poses(base=base, tcp_target_pos=wp.array(targets, dtype=wp.vec3, device=device),
                      tcp_target_rot=wp.transform_get_rotation(base) * down_rotation_in_base(),
                      start_q=wp.array(READY_Q[:ARM_JOINTS], dtype=wp.float32, device=device), solver=solver,
                      poses=poses, errors=errors)
    err = errors.numpy()
    ok = (err[:, 0] < START_POSE_TOLERANCE[0]) & (err[:, 1] < START_POSE_TOLERANCE[1])
    if ok.sum() < max(1, n // 2):
        raise RuntimeError(f"only {int(ok.sum())} of {n} start poses converged; check TaskConfig.start_tcp_region/"
                           f"start_tcp_height {config.task.start_tcp_region}/{config.task.start_tcp_height}")
    return poses.numpy()[ok]


PAD_EXTENT = (0.0105, 0.01, PAD_HALF_HEIGHT)
"""A finger pad's half extent along the TCP x, its thickness (the outer face is this far past the
finger coordinate) and its half height [m]: the pad box of ``scenes.panda`` (hx 0.0105, hy 0.005)."""
SPACED_SAMPLES = 16000
"""Sequential importance samples per region extent in :func:`spaced_probabilities`."""
SPACED_PROBES = 64
SPACED_EXTENT_STEP = 0.02
"""Rows of the spacing table: one per this much x extent between the narrowest and widest region [m]."""


@functools.lru_cache(maxsize=64)
def spaced_probabilities(extent: tuple[float, float], spacing: tuple[float, float], max_points: int,
                         samples: int = SPACED_SAMPLES, seed: int = 0) -> np.ndarray:
    """(max_points + 1,) P(m): the chance that m points uniform over a region of ``extent`` (x, y) are
    mutually spaced (every pair |dx| > sx or |dy| > sy), m = 0..max_points.

    Sequential importance sampling: each sample places its points one at a time, uniform over the part
    of the region spaced from the ones before, and carries the product of those parts' area fractions
    (each estimated from ``SPACED_PROBES`` uniform probes, one of the free ones becoming the next point);
    the mean of the product over the first m - 1 placements is an unbiased estimate of P(m). Relative
    standard error with the defaults (0.4 x 0.3 m, spacing 0.24 x 0.08 m): 0.1 / 0.4 / 0.8 / 1.5 / 3 %
    for m = 2..6 (P(4) = 0.035, P(6) = 1.3e-4). Fixed seed: the same table in every process.
    """
    rng = np.random.default_rng(seed)
    sx, sy = spacing
    scale = np.array(extent, np.float32)
    probs = np.ones(max_points + 1)
    if max_points < 2:
        return probs
    points = np.zeros((samples, max_points, 2), np.float32)
    points[:, 0] = rng.random((samples, 2), np.float32) * scale
    weight = np.ones(samples)
    rows = np.arange(samples)
    for j in range(1, max_points):
        probe = rng.random((samples, SPACED_PROBES, 2), np.float32) * scale
        free = np.ones((samples, SPACED_PROBES), bool)
        for i in range(j):
            free &= (np.abs(probe[..., 0] - points[:, i, None, 0]) > sx) | (np.abs(probe[..., 1] - points[:, i, None, 1]) > sy)
        weight = weight * free.mean(1)
        points[:, j] = probe[rows, np.argmax(free * rng.random((samples, SPACED_PROBES), np.float32), axis=1)]
        probs[j + 1] = weight.mean()
    return probs


def spaced_table(config: EnvConfig, region: tuple[float, ...], spacing: tuple[float, float]) -> tuple[np.ndarray, tuple[float, float]]:
    """((X, K + 1) float32 P(m) rows, (first, last) x extent): :func:`spaced_probabilities` at the x
    extents the region takes over the curriculum's gaps (cut at the table edge, ``SceneConfig.region_cut``),
    from gap_initial to gap_final (the jitter is capped there). Below the x spacing the x extent no longer matters."""
    scene, cur = config.scene, config.curriculum
    widest = scene.region_cut(cur.gap_initial, region[0], config.task.table_edge_margin)[1]
    narrowest = scene.region_cut(cur.gap_final, region[0], config.task.table_edge_margin)[1]
    narrowest = max(narrowest, min(spacing[0], widest))
    rows = 1 if widest - narrowest < 1e-4 else 1 + max(1, math.ceil((widest - narrowest) / SPACED_EXTENT_STEP))
    extents = np.linspace(narrowest, widest, rows)
    table = np.stack([spaced_probabilities((round(float(e), 6), float(region[1])), tuple(spacing), scene.max_objects)
                      for e in extents])
    return table.astype(np.float32), (float(narrowest), float(widest))


def episode_sampling(config: EnvConfig, *, park_position: wp.array, dh: wp.array, tcp_in_link7: wp.transform,
                     device=None) -> EpisodeSampling:
    """The reset kernel's parameters for ``config``; ``park_position`` (K,), ``dh`` (7,) and
    ``tcp_in_link7`` come from the built simulation and IK."""
    scene, task = config.scene, config.task
    if scene.max_objects > MAX_OBJECTS:
        raise ValueError(f"SceneConfig.max_objects must be <= {MAX_OBJECTS}, got {scene.max_objects}")
    spaced = {}
    for name, region, spacing in (("goal", task.goal_region, task.goal_spacing), ("object", task.object_region, task.object_spacing)):
        table, extent = spaced_table(config, region, spacing)
        spaced[f"{name}_spaced"] = wp.array(table, dtype=wp.float32, device=device)
        spaced[f"{name}_spaced_extent"] = wp.vec2(*extent)
    poses = start_poses(config, dh=dh, tcp_in_link7=tcp_in_link7, device=device)
    return struct_from(  # the task's fields by name; the rest derived here
        EpisodeSampling, task, **spaced, seed=config.seed, gap_jitter=config.curriculum.gap_jitter,
        gap_final=config.curriculum.gap_final, object_region=wp.vec2(*task.object_region),
        object_spacing=wp.vec2(*task.object_spacing), goal_region=wp.vec3(*task.goal_region),
        goal_spacing=wp.vec2(*task.goal_spacing), placement_fallbacks=wp.zeros(3, dtype=wp.int32, device=device),
        grasp_offset=task.start_grasp_offset * block_extent(scene)[0], pad_extent=wp.vec3(*PAD_EXTENT),
        edge_margin=task.table_edge_margin, layout=table_layout(scene), rest_height=resting_height(scene.object_size),
        object_extent=wp.vec3(*block_extent(scene)), park_position=park_position, finger_open=READY_Q[ARM_JOINTS],
        start_poses=wp.array(poses, dtype=wp.float32, device=device), dh=dh, tcp_in_link7=tcp_in_link7)


def placement_fallbacks(sampling: EpisodeSampling) -> dict[str, int]:
    """{"goals": n, "objects": n, "start_poses": n}: goals and initial blocks kept without the spacing
    rule so far, and arm start poses kept although their hand does not clear the blocks."""
    counts = sampling.placement_fallbacks.numpy()
    return {"goals": int(counts[FALLBACK_GOAL]), "objects": int(counts[FALLBACK_OBJECT]),
            "start_poses": int(counts[FALLBACK_START])}
