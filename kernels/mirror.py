"""The mirror map M on the device (Warp), the same map as :mod:`bimanual_newton.mirror`.

Every buffer is a flat ``wp.array2d[wp.float32]`` of shape (rows, D) in the layout of
:mod:`bimanual_newton.spaces`: ``robot`` (N, 14) = ``robot.flatten()``, ``objects`` (N, 7K),
``goals`` / ``achieved`` (N, 3K), ``policy`` (N, 14 + 10K), ``tokens`` (N K, 24) (one row per
token), ``actions`` (N, 8). K is read from the array widths. Each thread reads all of its row
before writing, so an output may be the input itself (in-place mirroring).

``canonical_quat`` is the one canonicalization rule of the project (see
:mod:`bimanual_newton.mirror`); observation kernels should use it too, otherwise a quaternion
with ``w == 0`` that is canonical by ``w >= 0`` alone need not satisfy ``M(M(q)) = q``.
"""

from __future__ import annotations

import warp as wp

from bimanual_newton.spaces import (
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
)
from scenes.scene import NUM_ARMS

_NUM_ARMS = wp.constant(NUM_ARMS)
_ARM_STATE_DIM = wp.constant(ARM_STATE_DIM)
_TCP_POS = wp.constant(TCP_POS.start)
_TCP_VEL = wp.constant(TCP_VEL.start)
_FINGER_WIDTH = wp.constant(FINGER_WIDTH)
_OBJECT_DIM = wp.constant(OBJECT_DIM)
_OBJ_POS = wp.constant(OBJ_POS.start)
_OBJ_QUAT = wp.constant(OBJ_QUAT.start)
_GOAL_DIM = wp.constant(GOAL_DIM)
_ROBOT_DIM = wp.constant(ROBOT_DIM)
_TOKEN_ROBOT = wp.constant(TOKEN_ROBOT.start)
_TOKEN_OBJECT = wp.constant(TOKEN_OBJECT.start)
_TOKEN_GOAL = wp.constant(TOKEN_GOAL.start)
_ARM_ACTION_DIM = wp.constant(ARM_ACTION_DIM)
_ACT_DELTA = wp.constant(ACT_DELTA.start)
_ACT_FINGER = wp.constant(ACT_FINGER)


@wp.func
def canonical_quat(q: wp.quat) -> wp.quat:
    """Of ``q`` and ``-q`` (x y z w) the one whose first nonzero of (w, z, y, x) is positive."""
    flip = q[3] < 0.0 or (
        q[3] == 0.0 and (q[2] < 0.0 or (q[2] == 0.0 and (q[1] < 0.0 or (q[1] == 0.0 and q[0] < 0.0))))
    )
    if flip:
        return wp.quat(-q[0], -q[1], -q[2], -q[3])
    return q


@wp.func
def mirror_quat(q: wp.quat) -> wp.quat:
    """``canonical(q_z180 * q)`` with ``q_z180 = (0, 0, 1, 0)``: ``(x, y, z, w) -> ±(-y, x, w, -z)``."""
    return canonical_quat(wp.quat(-q[1], q[0], q[3], -q[2]))


@wp.func
def mirror_position(p: wp.vec3) -> wp.vec3:
    """Half turn about z: ``(x, y, z) -> (-x, -y, z)``."""
    return wp.vec3(-p[0], -p[1], p[2])


@wp.func
def read_vec3(a: wp.array2d[wp.float32], row: int, col: int) -> wp.vec3:
    return wp.vec3(a[row, col], a[row, col + 1], a[row, col + 2])


@wp.func
def write_vec3(a: wp.array2d[wp.float32], row: int, col: int, v: wp.vec3):
    a[row, col] = v[0]
    a[row, col + 1] = v[1]
    a[row, col + 2] = v[2]


@wp.func
def mirror_robot_block(src: wp.array2d[wp.float32], row: int, col: int, dst: wp.array2d[wp.float32]):
    """Mirror the 14 robot values at ``src[row, col:]`` into ``dst[row, col:]`` (arms swapped)."""
    arms = wp.matrix(shape=(_NUM_ARMS, _ARM_STATE_DIM), dtype=wp.float32)
    for arm in range(_NUM_ARMS):
        for i in range(_ARM_STATE_DIM):
            arms[arm, i] = src[row, col + arm * _ARM_STATE_DIM + i]
    for arm in range(_NUM_ARMS):
        other = _NUM_ARMS - 1 - arm
        base = col + arm * _ARM_STATE_DIM
        pos = wp.vec3(arms[other, _TCP_POS], arms[other, _TCP_POS + 1], arms[other, _TCP_POS + 2])
        vel = wp.vec3(arms[other, _TCP_VEL], arms[other, _TCP_VEL + 1], arms[other, _TCP_VEL + 2])
        write_vec3(dst, row, base + _TCP_POS, mirror_position(pos))
        write_vec3(dst, row, base + _TCP_VEL, mirror_position(vel))
        dst[row, base + _FINGER_WIDTH] = arms[other, _FINGER_WIDTH]


@wp.func
def mirror_object_block(src: wp.array2d[wp.float32], row: int, col: int, dst: wp.array2d[wp.float32]):
    """Mirror one object's [pos, quat] at ``src[row, col:]`` into ``dst[row, col:]``."""
    p = read_vec3(src, row, col + _OBJ_POS)
    q0 = col + _OBJ_QUAT
    q = mirror_quat(wp.quat(src[row, q0], src[row, q0 + 1], src[row, q0 + 2], src[row, q0 + 3]))
    write_vec3(dst, row, col + _OBJ_POS, mirror_position(p))
    for i in range(4):
        dst[row, q0 + i] = q[i]


@wp.func
def mirror_position_block(src: wp.array2d[wp.float32], row: int, col: int, dst: wp.array2d[wp.float32]):
    """Mirror the position at ``src[row, col:col+3]`` into ``dst``."""
    write_vec3(dst, row, col, mirror_position(read_vec3(src, row, col)))


@wp.kernel
def mirror_observations(
    robot: wp.array2d[wp.float32],  # (N, 14) robot.flatten()
    objects: wp.array2d[wp.float32],  # (N, 7K) objects.flatten()
    goals: wp.array2d[wp.float32],  # (N, 3K)
    achieved: wp.array2d[wp.float32],  # (N, 3K)
    # outputs
    robot_out: wp.array2d[wp.float32],  # (N, 14)
    objects_out: wp.array2d[wp.float32],  # (N, 7K)
    goals_out: wp.array2d[wp.float32],  # (N, 3K)
    achieved_out: wp.array2d[wp.float32],  # (N, 3K)
):
    """One thread per world: mirror its robot, objects, goals and achieved goals (mask needs nothing)."""
    w = wp.tid()
    mirror_robot_block(robot, w, 0, robot_out)
    for k in range(objects.shape[1] // _OBJECT_DIM):
        mirror_object_block(objects, w, k * _OBJECT_DIM, objects_out)
        mirror_position_block(goals, w, k * _GOAL_DIM, goals_out)
        mirror_position_block(achieved, w, k * _GOAL_DIM, achieved_out)


@wp.kernel
def mirror_policy_observations(
    policy: wp.array2d[wp.float32],  # (N, 14 + 10K) [robot (14), objects (7K), goals (3K)]
    # outputs
    policy_out: wp.array2d[wp.float32],  # (N, 14 + 10K)
):
    """One thread per world: mirror its flat policy observation."""
    w = wp.tid()
    num_objects = (policy.shape[1] - _ROBOT_DIM) // (_OBJECT_DIM + _GOAL_DIM)
    goals = _ROBOT_DIM + num_objects * _OBJECT_DIM
    mirror_robot_block(policy, w, 0, policy_out)
    for k in range(num_objects):
        mirror_object_block(policy, w, _ROBOT_DIM + k * _OBJECT_DIM, policy_out)
        mirror_position_block(policy, w, goals + k * _GOAL_DIM, policy_out)


@wp.kernel
def mirror_tokens(
    tokens: wp.array2d[wp.float32],  # (N K, 24) [robot (14), object (7), goal (3)]
    # outputs
    tokens_out: wp.array2d[wp.float32],  # (N K, 24)
):
    """One thread per token (world, slot): mirror its robot, object and goal parts."""
    r = wp.tid()
    mirror_robot_block(tokens, r, _TOKEN_ROBOT, tokens_out)
    mirror_object_block(tokens, r, _TOKEN_OBJECT, tokens_out)
    mirror_position_block(tokens, r, _TOKEN_GOAL, tokens_out)


@wp.kernel
def mirror_actions(
    actions: wp.array2d[wp.float32],  # (N, 8) per arm [dx, dy, dz, finger]
    # outputs
    actions_out: wp.array2d[wp.float32],  # (N, 8)
):
    """One thread per world: swap the arms' action halves and negate each arm's dx, dy."""
    w = wp.tid()
    arms = wp.matrix(shape=(_NUM_ARMS, _ARM_ACTION_DIM), dtype=wp.float32)
    for arm in range(_NUM_ARMS):
        for i in range(_ARM_ACTION_DIM):
            arms[arm, i] = actions[w, arm * _ARM_ACTION_DIM + i]
    for arm in range(_NUM_ARMS):
        other = _NUM_ARMS - 1 - arm
        base = arm * _ARM_ACTION_DIM
        d = wp.vec3(arms[other, _ACT_DELTA], arms[other, _ACT_DELTA + 1], arms[other, _ACT_DELTA + 2])
        write_vec3(actions_out, w, base + _ACT_DELTA, mirror_position(d))
        actions_out[w, base + _ACT_FINGER] = arms[other, _ACT_FINGER]


def _output(a: wp.array, out: wp.array | None) -> wp.array:
    if out is None:
        return wp.empty_like(a)
    if out.shape != a.shape:
        raise ValueError(f"output shape {out.shape} != input shape {a.shape}")
    return out


def _check_width(a: wp.array, width: int, what: str):
    if a.ndim != 2 or a.shape[1] != width:
        raise ValueError(f"{what}: expected (rows, {width}), got {a.shape}")


def mirror_observation_arrays(
    robot: wp.array, objects: wp.array, goals: wp.array, achieved: wp.array,
    robot_out: wp.array | None = None, objects_out: wp.array | None = None,
    goals_out: wp.array | None = None, achieved_out: wp.array | None = None,
) -> tuple[wp.array, wp.array, wp.array, wp.array]:
    """M on per-world robot (N, 14), objects (N, 7K), goals and achieved (N, 3K); returns the outputs."""
    _check_width(robot, ROBOT_DIM, "robot")
    num_objects = objects.shape[1] // OBJECT_DIM
    _check_width(objects, num_objects * OBJECT_DIM, "objects")
    _check_width(goals, num_objects * GOAL_DIM, "goals")
    _check_width(achieved, num_objects * GOAL_DIM, "achieved")
    outs = tuple(_output(a, o) for a, o in
                 ((robot, robot_out), (objects, objects_out), (goals, goals_out), (achieved, achieved_out)))
    wp.launch(mirror_observations, dim=robot.shape[0], inputs=[robot, objects, goals, achieved], outputs=list(outs),
              device=robot.device)
    return outs


def mirror_policy_array(policy: wp.array, out: wp.array | None = None) -> wp.array:
    """M on flat policy observations (N, 14 + 10K); ``out`` may be ``policy`` (in place)."""
    if policy.ndim != 2 or (policy.shape[1] - ROBOT_DIM) % (OBJECT_DIM + GOAL_DIM) != 0:
        raise ValueError(f"policy: expected (N, {ROBOT_DIM} + {OBJECT_DIM + GOAL_DIM} K), got {policy.shape}")
    out = _output(policy, out)
    wp.launch(mirror_policy_observations, dim=policy.shape[0], inputs=[policy], outputs=[out], device=policy.device)
    return out


def mirror_token_array(tokens: wp.array, out: wp.array | None = None) -> wp.array:
    """M on tokens (R, 24) or (N, K, 24) (contiguous); ``out`` of the same shape, may be ``tokens``."""
    out = _output(tokens, out)
    flat_in, flat_out = tokens.reshape((-1, TOKEN_DIM)), out.reshape((-1, TOKEN_DIM))
    _check_width(flat_in, TOKEN_DIM, "tokens")
    wp.launch(mirror_tokens, dim=flat_in.shape[0], inputs=[flat_in], outputs=[flat_out], device=tokens.device)
    return out


def mirror_action_array(actions: wp.array, out: wp.array | None = None) -> wp.array:
    """M on actions (N, 8); ``out`` may be ``actions`` (in place)."""
    _check_width(actions, NUM_ARMS * ARM_ACTION_DIM, "actions")
    out = _output(actions, out)
    wp.launch(mirror_actions, dim=actions.shape[0], inputs=[actions], outputs=[out], device=actions.device)
    return out
