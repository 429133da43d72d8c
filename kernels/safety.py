"""Safety cost of a control step: fingers pressing down on blocks or the table, one thread per world."""

from __future__ import annotations

import warp as wp

from scenes.layout import NUM_ARMS

from .structs import struct_from

FINGERS_PER_ARM = 2


@wp.struct
class ForceRule:
    """``SafetyConfig`` as the penalty kernel's parameters."""

    force_limit: float  # [N] upward contact force on one finger allowed for free
    penalty_per_newton: float  # reward lost per N above the limit, summed over the fingers
    max_penalty: float  # cap of one step's cost


@wp.kernel
def penalise_finger_forces_kernel(
    finger_force: wp.array[wp.vec3],  # (N * 2 * 2,) contact force on each finger, world-major (world, arm, finger) [N]
    rule: ForceRule,
    # outputs
    pressing_force: wp.array[wp.float32],  # (N,) largest upward finger force of the world [N]
    safety_cost: wp.array[wp.float32],  # (N,) this step's cost (>= 0)
    reward: wp.array[wp.float32],  # (N,) in/out: the task reward, minus the cost
):
    """One thread per world: cost = min(penalty x sum of (f_z - limit)+ over its four fingers, cap).

    f_z is the contact force *on* the finger along world z: positive when the finger pushes down
    into something (the table, a block from above), negative when it carries a block's weight."""
    w = wp.tid()
    fingers = NUM_ARMS * FINGERS_PER_ARM
    excess = float(0.0)
    top = float(0.0)
    for i in range(fingers):
        fz = finger_force[w * fingers + i][2]
        top = wp.max(top, fz)
        excess += wp.max(fz - rule.force_limit, 0.0)
    cost = wp.min(rule.penalty_per_newton * excess, rule.max_penalty)
    pressing_force[w] = top
    safety_cost[w] = cost
    reward[w] = reward[w] - cost


def penalise_finger_forces(*, finger_force: wp.array, rule: ForceRule, pressing_force: wp.array, safety_cost: wp.array,
                           reward: wp.array):
    """Charge every world for fingers pressing harder than ``rule.force_limit`` (subtracted from ``reward``)."""
    wp.launch(penalise_finger_forces_kernel, dim=reward.shape[0], device=reward.device, inputs=[finger_force, rule],
              outputs=[pressing_force, safety_cost, reward])


def force_rule(config) -> ForceRule:
    """``config``'s (a ``SafetyConfig``) force limit, penalty per newton and cap as one :class:`ForceRule`."""
    return struct_from(ForceRule, config, force_limit=config.finger_force_limit, penalty_per_newton=config.force_penalty)
