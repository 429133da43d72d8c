"""Layout facts every layer shares: arm count, each arm's coordinates, where a block rests, end reasons.

Plain Python with no imports, so Warp kernels, torch code and tests all read one definition.
"""

from __future__ import annotations

NUM_ARMS = 2
"""Arms per world; arm 0 stands on the table at -x, arm 1 on the one at +x."""

ARM_JOINTS = 7
"""Revolute joints of one Panda arm; its coordinates come first in the arm's block of ``joint_q``."""
FINGER_JOINTS = 2
"""Prismatic finger joints of one hand, right after the arm's joints."""
ARM_COORDS = ARM_JOINTS + FINGER_JOINTS
"""Coordinates (and dofs) of one arm with its hand: 7 arm angles, then 2 finger positions."""
FINGER_Q = ARM_JOINTS
"""Offset of the first finger coordinate inside an arm's block."""


def resting_height(object_size: tuple[float, float, float]) -> float:
    """Height of a resting block's centre above the table top [m] (blocks lie on a 4 cm side)."""
    return 0.5 * object_size[1]


END_REASONS = ("running", "success", "time limit", "idle", "block fell", "pad hit table", "non-finite state")
"""Why an episode ended, by the code in ``info["end_reason"]`` (0: still running). ``kernels.task``
writes these codes (``END_*``, each the index of its name here: ``tests/test_layers.py``)."""


CURRICULUM_SLOTS = ("table_gap", "opposite_goal_prob", "object_count")
"""The env's ``curriculum`` array by slot (``kernels.curriculum.CURRICULUM_*``, each the index of its name here)."""
OBJECT_COUNT_EPS = 1.0e-4
"""Tolerance on the object count: 2.00001 counts as 2 (float sums of the step)."""
PACING_SLOTS = ("hold", "open", "steps", "admitted", "larger", "ended", "decisions", "changes")
"""The curricula's cohort window, the env's ``curriculum_pacing`` by slot (``kernels.curriculum.PACING_*``):
hold (1: nothing moves), open (1: new episodes join the cohort), steps (env steps since the window
opened), admitted (episodes in the cohort), larger (of those, with more blocks than floor(count)),
ended (of those, ended and counted), decisions (made), changes (decisions that moved a value)."""
PACING = {name: slot for slot, name in enumerate(PACING_SLOTS)}
"""Slot of each pacing name."""
PACING_COUNTED = ("admitted", "larger", "ended")
"""Pacing slots that count one process's episodes (summed over ranks); the others are the rule's state."""
