"""The expert's phases and its configuration (waypoint geometry, tolerances, timeouts)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import torch

NO_OBJECT = -1


class Phase(IntEnum):
    """What a world's expert is doing; the arm it concerns is ``ScriptedExpert.arm``."""

    IDLE = 0
    """Nothing in hand: choose the next block (every step until one is available)."""
    PICK_ABOVE = 1
    """Owner: open, to ``approach_height`` above the grip point."""
    PICK_DESCEND = 2
    """Owner: down to the grip point (block centre height)."""
    PICK_CLOSE = 3
    PICK_LIFT = 4
    """Owner: up to ``carry_height``; a block that did not come along fails the pick."""
    HANDOVER_CARRY = 5
    """Giver: block centre to the handover point; receiver: open, above the far end's grip point."""
    HANDOVER_DESCEND = 6
    """Receiver: down to the grip point on the far end."""
    HANDOVER_CLOSE = 7
    HANDOVER_RELEASE = 8
    """Giver opens, the receiver holds still; then the receiver carries on (as the carrier) while
    the giver, no longer commanded, backs off to its rest pose, its open fingers sliding off the block."""
    PLACE_ABOVE = 9
    """Carrier: block above its goal at ``carry_height`` (or the goal's height if higher)."""
    PLACE_DESCEND = 10
    """Carrier: block to its goal (air goal held) or onto the table below it."""
    PLACE_RELEASE = 11
    PLACE_RETREAT = 12
    """Carrier: open, straight up; then IDLE."""


PICK_PHASES = (Phase.PICK_ABOVE, Phase.PICK_DESCEND, Phase.PICK_CLOSE, Phase.PICK_LIFT)
HANDOVER_PHASES = (Phase.HANDOVER_CARRY, Phase.HANDOVER_DESCEND, Phase.HANDOVER_CLOSE, Phase.HANDOVER_RELEASE)


@dataclass(frozen=True)
class ExpertConfig:
    """Waypoint geometry (scene frame: z = 0 at the table tops), tolerances and timeouts."""

    filter_aware: bool = True
    """Undo the env's low-pass filter on TCP targets (``ActionConfig.target_filter``, tracked here):
    the filtered target lands on the waypoint in one step. False: plain ``(waypoint - tcp) / max_step``,
    which only halves the distance per step (the filter's weight is 0.5)."""
    approach_height: float = 0.06
    """TCP height above a grip point before descending (also the receiver's wait height offset)."""
    carry_height: float = 0.08
    """Height of a carried block's centre on the way to its goal [m above the table top]."""
    handover_height: float = 0.12
    """Height of the block's centre at the handover point (middle of the gap, y = handover_y)."""
    handover_y: float = 0.0
    handover_grip: float = 0.07
    """Distance of both hands' grip points from the block centre along its axis during a handover;
    raised automatically when the gap is too wide for the arms' reach past their table edges."""
    handover_wait_height: float = 0.05
    """The receiver waits this far above its grip point until the block is at the handover point."""
    lift_clearance: float = 0.03
    """The pick is done once the block is this far above its resting height (the carry goes on up)."""
    min_tcp_height: float = 0.027
    """Lowest TCP waypoint; the env truncates an episode when a TCP goes below ~0.017 m. 0.022 left the
    ramp arm drive, which stops a descent ~7 mm low, no margin (16 local grasps: 0.88 vs 1.00 at 0.027)."""
    place_clearance: float = 0.005
    """A block set down on the table is released this far above its resting height."""
    retreat_height: float = 0.10
    """How far a hand rises above the block it let go of."""
    rest_height: float = 0.22
    """Rest pose: above the own table's centre at this height."""
    outward_step: float = 0.03
    """Most a waypoint may move away from its arm's base (horizontally) per control step [m]. The IK
    clamps each joint's step at its velocity limit, so fast outward moves sag the TCP by up to ~10 cm."""
    travel_step: float = 0.08
    """Most a waypoint may move horizontally per control step [m] (fast diagonal moves sag too)."""
    travel_clearance: float = 0.06
    """Extra height of approach and carry waypoints while still far away (up to this much, 1:1 with the
    remaining horizontal distance), so that travel sags clear the other blocks."""
    move_tolerance: float = 0.02
    """Reached a travel waypoint (approach, carry, handover point) [m]."""
    fine_tolerance: float = 0.008
    """Reached a grip or placement waypoint [m]."""
    settle_speed: float = 0.08
    """The giver's TCP must be slower than this [m/s] before the receiver descends."""
    lost_distance: float = 0.15
    """A carried block farther than this from its carrier's TCP was dropped [m]."""
    air_goal_height: float = 0.03
    """A goal more than this above the resting height is an air goal, held there; a lower one is met by
    setting the block on the table below it (within d_eps = 0.05 m) [m]."""
    max_attempts: int = 3
    """After this many picks a block goes to the back of the queue."""
    handover_first: bool = False
    """Priority order: handover blocks before local ones (else local first); air goals after both,
    covered goals after those."""
    move_timeout: int = 25
    """Control steps before a travel phase gives up and moves on."""
    fine_timeout: int = 12
    close_steps: int = 2
    """Control steps a closing hand waits before the arm moves on (the fingers close within one step)."""
    open_steps: int = 1
    """Control steps an opening hand waits (the fingers open fully within one step)."""


def any_phase(phase: torch.Tensor, phases) -> torch.Tensor:
    m = torch.zeros_like(phase, dtype=torch.bool)
    for p in phases:
        m |= phase == p
    return m


def phase_timeouts(config: ExpertConfig, device) -> torch.Tensor:
    """(len(Phase),) control steps before each phase gives up and moves on (IDLE never does)."""
    timeout = torch.zeros(len(Phase), dtype=torch.long, device=device)
    for p in Phase:
        fine = p in (Phase.PICK_DESCEND, Phase.HANDOVER_DESCEND, Phase.PLACE_DESCEND)
        timeout[p] = config.fine_timeout if fine else config.move_timeout
    for p in (Phase.PICK_CLOSE, Phase.HANDOVER_CLOSE):
        timeout[p] = config.close_steps
    for p in (Phase.HANDOVER_RELEASE, Phase.PLACE_RELEASE):
        timeout[p] = config.open_steps
    timeout[Phase.IDLE] = 1 << 30
    return timeout
