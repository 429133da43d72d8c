"""Layout of what the learner sees and does. One place for every observation/action index.

Frame: the scene frame, origin on the vertical axis midway between the tables (x across
the gap towards arm 1's table, y along the tables, z up) at the height of the table tops.
The mirror map M is the half turn about that vertical axis with the arms swapped.

Per world (K = ``SceneConfig.max_objects`` object slots):

- ``robot``   (2, 7): per arm [tcp_pos (3), tcp_vel (3), finger_width (1)]; arm 0 first.
  ``finger_width`` is the opening between the pads (sum of both finger coordinates).
- ``objects`` (K, 7): per slot [pos (3), quat (4, x y z w, canonical: w >= 0)].
- ``goals``   (K, 3): desired position per slot.  ``achieved`` (K, 3): current position.
- ``mask``    (K,):   1.0 for slots in play, 0.0 for parked ones (their entries are zero).
- ``tokens``  (K, TOKEN_DIM): per slot [robot.flatten() (14), objects[k] (7), goals[k] (3)];
  the object-centric networks' input, one token per object.
- ``policy``  (POLICY_DIM(K),): [robot.flatten() (14), objects.flatten() (7K), goals.flatten() (3K)].
- actions (8,): per arm [dx, dy, dz, finger] in [-1, 1]; arm 0 first; the TCP displacement
  (dx, dy, dz) is in the scene frame (so M negates dx, dy); finger -1 closes, +1 opens.

Plain Python: the Warp kernels turn these into ``wp.constant`` s (``kernels.observations``),
torch code slices with them (``bimanual_newton.mirror``).
"""

from __future__ import annotations

from .layout import NUM_ARMS

__all__ = [
    "ARM_STATE_DIM", "ROBOT_DIM", "OBJECT_DIM", "GOAL_DIM", "TOKEN_DIM", "ARM_ACTION_DIM", "ACTION_DIM",
    "TCP_POS", "TCP_VEL", "FINGER_WIDTH", "OBJ_POS", "OBJ_QUAT", "TOKEN_ROBOT", "TOKEN_OBJECT", "TOKEN_GOAL",
    "ACT_DELTA", "ACT_FINGER", "policy_dim", "policy_goals_start",
]

ARM_STATE_DIM = 7
ROBOT_DIM = NUM_ARMS * ARM_STATE_DIM  # 14
OBJECT_DIM = 7
GOAL_DIM = 3
TOKEN_DIM = ROBOT_DIM + OBJECT_DIM + GOAL_DIM  # 24
ARM_ACTION_DIM = 4
ACTION_DIM = NUM_ARMS * ARM_ACTION_DIM  # 8

# Offsets inside one arm's state, one object's state, one token and one arm's action.
TCP_POS = slice(0, 3)
TCP_VEL = slice(3, 6)
FINGER_WIDTH = 6
OBJ_POS = slice(0, 3)
OBJ_QUAT = slice(3, 7)
TOKEN_ROBOT = slice(0, ROBOT_DIM)
TOKEN_OBJECT = slice(ROBOT_DIM, ROBOT_DIM + OBJECT_DIM)
TOKEN_GOAL = slice(ROBOT_DIM + OBJECT_DIM, TOKEN_DIM)
ACT_DELTA = slice(0, 3)
ACT_FINGER = 3


def policy_dim(num_objects: int) -> int:
    """Length of the flat policy observation for ``num_objects`` slots (14 + 10 K)."""
    return ROBOT_DIM + num_objects * (OBJECT_DIM + GOAL_DIM)


def policy_goals_start(num_objects: int) -> int:
    """Offset of the first desired goal in the flat policy observation (14 + 7 K)."""
    return ROBOT_DIM + num_objects * OBJECT_DIM
