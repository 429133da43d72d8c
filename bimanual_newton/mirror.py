"""The mirror map M on everything the learner sees and does (torch, differentiable, batched).

M is the half turn about the scene's vertical axis with the two arms swapped (Li et al.,
ICRA 2023; layout in :mod:`bimanual_newton.spaces`). It maps a state of one scene
to the state of the mirrored scene, so ``Q(s, a, g)`` and ``Q(M s, M a, M g)`` estimate the
same value (symmetric critic) and one actor can act for both arms (shared actor).

- positions and velocities ``(x, y, z) -> (-x, -y, z)``;
- robot rows swapped (arm 0 <-> arm 1; each finger width travels with its arm);
- objects stay in their slot: position mirrored, quaternion ``q -> canonical(q_z180 * q)``
  with ``q_z180 = (0, 0, 1, 0)`` (x y z w), in closed form ``(x, y, z, w) -> (-y, x, w, -z)``;
- goals and achieved goals mirrored as positions; the mask is unchanged;
- actions: halves swapped, each arm's ``dx, dy`` negated (displacements in the scene frame).

Canonical quaternion (one rule, also in :func:`kernels.mirror.canonical_quat`): of ``q`` and
``-q`` keep the one whose first nonzero component in the order ``w, z, y, x`` is positive
(so ``w > 0``, or ``w == 0`` and ``z > 0``, ...). It depends only on the pair ``{q, -q}``, and
``q_z180 * (q_z180 * q) = -q``, hence ``M(M(q)) = canonical(-q) = q`` for every canonical
``q``, including ``w == 0``. Only permutations and negations are used, so M(M(x)) == x
bit for bit (up to the sign of zeros) and autograd passes straight through.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from scenes.layout import NUM_ARMS
from scenes.spaces import (
    ACT_DELTA,
    ACT_FINGER,
    ARM_ACTION_DIM,
    ARM_STATE_DIM,
    FINGER_WIDTH,
    GOAL_DIM,
    OBJ_POS,
    OBJ_QUAT,
    OBJECT_DIM,
    ROBOT_DIM,
    TCP_POS,
    TCP_VEL,
    TOKEN_DIM,
    TOKEN_GOAL,
    TOKEN_OBJECT,
    TOKEN_ROBOT,
    policy_dim,
)

assert NUM_ARMS == 2, "M swaps exactly two arms"

POSITION_KEYS = ("desired_goal", "achieved_goal")
"""Observation keys holding (..., K, 3) positions."""


def _at(index: int | slice) -> slice:
    return index if isinstance(index, slice) else slice(index, index + 1)


def _assemble(size: int, *parts: tuple[int | slice, torch.Tensor]) -> torch.Tensor:
    """Concatenate ``(place in the last dim, values)`` parts in order; together they must tile ``size``."""
    ordered = sorted(((_at(k), v) for k, v in parts), key=lambda kv: kv[0].start)
    end = 0
    for s, v in ordered:
        assert s.start == end and v.shape[-1] == s.stop - s.start, f"layout gap or overlap at {s}"
        end = s.stop
    assert end == size, f"layout covers {end} of {size} entries"
    return torch.cat([v for _, v in ordered], dim=-1)


def _check_last(x: torch.Tensor, size: int, what: str):
    if x.shape[-1] != size:
        raise ValueError(f"{what}: last dim must be {size}, got shape {tuple(x.shape)}")


def canonical_quat(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) x y z w: of ``q`` and ``-q`` the one whose first nonzero of (w, z, y, x) is > 0."""
    _check_last(q, 4, "canonical_quat")
    x, y, z, w = q.unbind(-1)
    flip = (w < 0) | ((w == 0) & ((z < 0) | ((z == 0) & ((y < 0) | ((y == 0) & (x < 0))))))
    return torch.where(flip.unsqueeze(-1), -q, q)


def mirror_quat(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) x y z w: ``canonical(q_z180 * q)``, i.e. ``(x, y, z, w) -> ±(-y, x, w, -z)``."""
    _check_last(q, 4, "mirror_quat")
    x, y, z, w = q.unbind(-1)
    return canonical_quat(torch.stack((-y, x, w, -z), dim=-1))


def mirror_positions(p: torch.Tensor) -> torch.Tensor:
    """(..., 3) positions, velocities or displacements: the half turn ``(x, y, z) -> (-x, -y, z)``."""
    _check_last(p, 3, "mirror_positions")
    return torch.cat((-p[..., :2], p[..., 2:]), dim=-1)


def mirror_robot(robot: torch.Tensor) -> torch.Tensor:
    """(..., 2, 7) per-arm [tcp_pos, tcp_vel, finger_width]: arms swapped, vectors half-turned."""
    _check_last(robot, ARM_STATE_DIM, "mirror_robot")
    if robot.dim() < 2 or robot.shape[-2] != NUM_ARMS:
        raise ValueError(f"mirror_robot: expected (..., {NUM_ARMS}, {ARM_STATE_DIM}), got {tuple(robot.shape)}")
    swapped = robot.flip(-2)
    return _assemble(
        ARM_STATE_DIM,
        (TCP_POS, mirror_positions(swapped[..., TCP_POS])),
        (TCP_VEL, mirror_positions(swapped[..., TCP_VEL])),
        (FINGER_WIDTH, swapped[..., _at(FINGER_WIDTH)]),
    )


def mirror_robot_flat(robot: torch.Tensor) -> torch.Tensor:
    """(..., 14) ``robot.flatten()`` layout: :func:`mirror_robot` on the unflattened rows."""
    _check_last(robot, ROBOT_DIM, "mirror_robot_flat")
    return mirror_robot(robot.unflatten(-1, (NUM_ARMS, ARM_STATE_DIM))).flatten(-2)


def mirror_objects(objects: torch.Tensor) -> torch.Tensor:
    """(..., K, 7) per slot [pos, quat]: slots kept, positions half-turned, quats :func:`mirror_quat`."""
    _check_last(objects, OBJECT_DIM, "mirror_objects")
    return _assemble(
        OBJECT_DIM,
        (OBJ_POS, mirror_positions(objects[..., OBJ_POS])),
        (OBJ_QUAT, mirror_quat(objects[..., OBJ_QUAT])),
    )


def mirror_tokens(tokens: torch.Tensor) -> torch.Tensor:
    """(..., K, 24) per slot [robot.flatten(), objects[k], goals[k]]: each part mirrored."""
    _check_last(tokens, TOKEN_DIM, "mirror_tokens")
    return _assemble(
        TOKEN_DIM,
        (TOKEN_ROBOT, mirror_robot_flat(tokens[..., TOKEN_ROBOT])),
        (TOKEN_OBJECT, mirror_objects(tokens[..., TOKEN_OBJECT])),
        (TOKEN_GOAL, mirror_positions(tokens[..., TOKEN_GOAL])),
    )


def policy_slices(num_objects: int) -> tuple[slice, slice, slice]:
    """Robot, objects and goals parts of the flat policy observation (14 + 7K + 3K)."""
    objects_end = ROBOT_DIM + num_objects * OBJECT_DIM
    return slice(0, ROBOT_DIM), slice(ROBOT_DIM, objects_end), slice(objects_end, policy_dim(num_objects))


def mirror_policy_obs(obs: torch.Tensor, num_objects: int) -> torch.Tensor:
    """(..., 14 + 10K) flat [robot.flatten(), objects.flatten(), goals.flatten()]: each part mirrored."""
    _check_last(obs, policy_dim(num_objects), "mirror_policy_obs")
    robot, objects, goals = policy_slices(num_objects)
    return _assemble(
        policy_dim(num_objects),
        (robot, mirror_robot_flat(obs[..., robot])),
        (objects, mirror_objects(obs[..., objects].unflatten(-1, (num_objects, OBJECT_DIM))).flatten(-2)),
        (goals, mirror_positions(obs[..., goals].unflatten(-1, (num_objects, GOAL_DIM))).flatten(-2)),
    )


def mirror_actions(a: torch.Tensor) -> torch.Tensor:
    """(..., 8) per arm [dx, dy, dz, finger]: halves swapped, each arm's dx, dy negated."""
    _check_last(a, NUM_ARMS * ARM_ACTION_DIM, "mirror_actions")
    swapped = a.unflatten(-1, (NUM_ARMS, ARM_ACTION_DIM)).flip(-2)
    return _assemble(
        ARM_ACTION_DIM,
        (ACT_DELTA, mirror_positions(swapped[..., ACT_DELTA])),
        (ACT_FINGER, swapped[..., _at(ACT_FINGER)]),
    ).flatten(-2)


def num_objects_of_policy(dim: int) -> int:
    """K from the length of a flat policy observation; raises if ``dim`` is not 14 + 10K."""
    k, rest = divmod(dim - ROBOT_DIM, OBJECT_DIM + GOAL_DIM)
    if k < 0 or rest != 0:
        raise ValueError(f"policy observation length {dim} is not {ROBOT_DIM} + {OBJECT_DIM + GOAL_DIM} K")
    return k


def mirror_observation(obs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """M on an observation dict with any of the env's keys (robot, objects, desired_goal, achieved_goal, object_mask, tokens, policy).

    Returns a new dict with the same keys; ``object_mask`` is passed through unchanged (same tensor).
    Unknown keys raise, so nothing reaches a network unmirrored by accident.
    """
    out = {}
    for key, value in obs.items():
        if key == "robot":
            out[key] = mirror_robot(value)
        elif key == "objects":
            out[key] = mirror_objects(value)
        elif key in POSITION_KEYS:
            out[key] = mirror_positions(value)
        elif key == "object_mask":
            out[key] = value
        elif key == "tokens":
            out[key] = mirror_tokens(value)
        elif key == "policy":
            out[key] = mirror_policy_obs(value, num_objects_of_policy(value.shape[-1]))
        else:
            raise KeyError(f"mirror_observation: no mirror rule for key {key!r}")
    return out
