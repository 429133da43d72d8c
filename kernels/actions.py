"""Policy actions to TCP targets and finger commands, one thread per arm."""

from __future__ import annotations

import warp as wp

from kernels.layout import TableLayout, arm_sign, region_centre_x
from kernels.structs import struct_from
from scenes.layout import FINGER_Q
from scenes.panda import FINGER_TRAVEL
from scenes.spaces import ACT_DELTA, ACT_FINGER, ARM_ACTION_DIM

ACTION_DELTA = wp.constant(ACT_DELTA.start)
ACTION_FINGER = wp.constant(ACT_FINGER)
ACTION_STRIDE = wp.constant(ARM_ACTION_DIM)
FINGER_0 = wp.constant(FINGER_Q)
FINGER_INCREMENTAL = wp.constant(0)
FINGER_ABSOLUTE = wp.constant(1)
FINGER_CODES = {"incremental": FINGER_INCREMENTAL, "absolute": FINGER_ABSOLUTE}
"""``ActionConfig.finger_mode`` -> its code, in ``bimanual_newton.config.FINGER_MODES`` order."""


@wp.func
def finger_target(action: float, mode: int, previous: float, measured: float, step: float, lead: float,
                  travel: float) -> float:
    """Finger coordinate target of one finger [m] from the finger action in [-1, 1].

    Incremental: the previous target, held within ``lead`` of the measured coordinate, plus
    ``action * step``; absolute: -1 closed .. +1 fully open (each finger travels half the opening)."""
    a = wp.clamp(action, -1.0, 1.0)
    if mode == FINGER_ABSOLUTE:
        return 0.5 * (a + 1.0) * travel
    base = wp.clamp(previous, measured - lead, measured + lead)
    return wp.clamp(base + a * step, 0.0, travel)


@wp.func
def workspace_point(arm: int, gap: float, layout: TableLayout, u: wp.vec3) -> wp.vec3:
    """World point of arm-local workspace coordinates ``u`` = (towards the gap, along the table
    as seen by that arm, height above the table top); arm 1's frame is arm 0's turned by 180 degrees."""
    s = arm_sign(arm)
    centre_x = region_centre_x(arm, gap, layout)
    return wp.vec3(centre_x - s * u[0], -s * u[1], layout.table_top + u[2])


@wp.func
def clip_axis(target: float, a: float, b: float, tcp: float, v: float, brake_decel: float) -> float:
    """``target`` clipped to [min(a, b), max(a, b)] along one world axis. With ``brake_decel`` > 0, a
    TCP moving towards a bound at speed v is not sent closer to it than v^2 / (2 brake_decel), nor
    back from where it is: a drive that carries speed across steps (the ramp) would overshoot a bound
    it reaches at speed."""
    low = wp.min(a, b)
    high = wp.max(a, b)
    if brake_decel > 0.0:
        stop = v * v / (2.0 * brake_decel)
        if v < 0.0:
            low = wp.min(low + stop, wp.max(tcp, low))
        else:
            high = wp.max(high - stop, wp.min(tcp, high))
    return wp.clamp(target, low, high)


@wp.struct
class ActionRule:
    """How actions become targets; built once from ``ActionConfig`` (:func:`action_rule`)."""

    max_step: float  # TCP displacement of a full action [m]
    filter_weight: float  # weight of the new TCP target in the cross-step low-pass filter (1: none)
    workspace_lo: wp.vec3  # arm-local workspace box (see workspace_point)
    workspace_hi: wp.vec3
    finger_travel: float  # [m]
    finger_mode: int  # FINGER_INCREMENTAL or FINGER_ABSOLUTE
    finger_step: float  # incremental: target change per step at a full action [m]
    finger_lead: float  # incremental: the target is first held this close to the measured finger [m]
    brake_decel: float  # > 0: a TCP moving towards a workspace bound aims its stopping distance short of it [m/s^2]


def action_rule(config, control_dt: float, arm_drive: str = "step") -> ActionRule:
    """``config``'s (an ``ActionConfig``) rule for one control step of ``control_dt`` seconds under
    ``arm_drive`` (``PandaConfig``): its finger step and lead as they are, the rest derived."""
    return struct_from(
        ActionRule, config, max_step=config.max_tcp_speed * control_dt, filter_weight=config.target_filter,
        workspace_lo=wp.vec3(config.workspace_x[0], config.workspace_y[0], config.workspace_z[0]),
        workspace_hi=wp.vec3(config.workspace_x[1], config.workspace_y[1], config.workspace_z[1]),
        finger_travel=FINGER_TRAVEL, finger_mode=int(FINGER_CODES[config.finger_mode]),
        brake_decel=config.ramp_brake_decel if arm_drive == "ramp" else 0.0)


@wp.struct
class ActionInputs:
    """What the action kernel reads besides the differentiable arrays; built once (the env, ``bimanual_newton.diff``)."""

    rule: ActionRule
    layout: TableLayout
    table_gap: wp.array[wp.float32]  # (N,) [m]
    tcp_vel: wp.array2d[wp.vec3]  # (N, 2) TCP velocity over the last control step (world) [m/s]
    arm_q_start: wp.array2d[wp.int32]  # (N, 2)


@wp.kernel
def apply_actions_kernel(
    actions: wp.array2d[wp.float32],  # (N, 8) [dx, dy, dz, finger] per arm, in [-1, 1]
    tcp_pose: wp.array2d[wp.transform],  # (N, 2) measured TCP pose (world)
    inputs: ActionInputs,
    joint_q: wp.array[wp.float32],  # measured finger coordinates (incremental mode)
    finger_target_prev: wp.array[wp.float32],  # last step's finger targets (joint target layout)
    tcp_target_prev: wp.array2d[wp.vec3],  # (N, 2) the filter's state: last step's TCP target
    # outputs
    tcp_target: wp.array2d[wp.vec3],  # (N, 2) filtered, clipped TCP target
    joint_target_q: wp.array[wp.float32],  # finger targets written
):
    """One thread per (world, arm): TCP target = TCP + a * step, low-pass filtered, clipped to the
    workspace; finger targets by :func:`finger_target`.

    Each thread reads its ``tcp_target_prev`` and ``finger_target_prev`` entries before writing
    ``tcp_target`` and ``joint_target_q``, so the env updates both in place; a ``wp.Tape`` needs
    separate arrays (``bimanual_newton.diff``)."""
    w, arm = wp.tid()
    rule = inputs.rule
    layout = inputs.layout
    a0 = arm * ACTION_STRIDE + ACTION_DELTA
    delta = wp.vec3(
        wp.clamp(actions[w, a0 + 0], -1.0, 1.0),
        wp.clamp(actions[w, a0 + 1], -1.0, 1.0),
        wp.clamp(actions[w, a0 + 2], -1.0, 1.0),
    )
    tcp = wp.transform_get_translation(tcp_pose[w, arm])
    raw = tcp + delta * rule.max_step
    filtered = rule.filter_weight * raw + (1.0 - rule.filter_weight) * tcp_target_prev[w, arm]
    lo = workspace_point(arm, inputs.table_gap[w], layout, rule.workspace_lo)
    hi = workspace_point(arm, inputs.table_gap[w], layout, rule.workspace_hi)
    v = inputs.tcp_vel[w, arm]
    tcp_target[w, arm] = wp.vec3(
        clip_axis(filtered[0], lo[0], hi[0], tcp[0], v[0], rule.brake_decel),
        clip_axis(filtered[1], lo[1], hi[1], tcp[1], v[1], rule.brake_decel),
        clip_axis(filtered[2], lo[2], hi[2], tcp[2], v[2], rule.brake_decel),
    )
    start = inputs.arm_q_start[w, arm] + FINGER_0
    action = actions[w, arm * ACTION_STRIDE + ACTION_FINGER]
    for i in range(2):
        joint_target_q[start + i] = finger_target(action, rule.finger_mode, finger_target_prev[start + i],
                                                  joint_q[start + i], rule.finger_step, rule.finger_lead,
                                                  rule.finger_travel)


@wp.kernel
def set_target_rotation_kernel(
    joint_X_p: wp.array[wp.transform],
    arm_root_joint: wp.array2d[wp.int32],  # (N, 2)
    rot_in_base: wp.quat,
    # outputs
    tcp_target_rot: wp.array2d[wp.quat],  # (N, 2)
):
    """One thread per (world, arm): the held TCP orientation (pointing down) in the world frame."""
    w, arm = wp.tid()
    tcp_target_rot[w, arm] = wp.transform_get_rotation(joint_X_p[arm_root_joint[w, arm]]) * rot_in_base


@wp.kernel
def start_substep_targets_kernel(
    tcp_pose: wp.array2d[wp.transform],  # (N, 2) the hand, measured at the start of the control step
    # outputs
    substep_target: wp.array2d[wp.vec3],  # (N, 2)
):
    """One thread per (world, arm): the substep target starts the control step at the hand."""
    w, arm = wp.tid()
    substep_target[w, arm] = wp.transform_get_translation(tcp_pose[w, arm])


@wp.kernel
def smooth_tcp_targets_kernel(
    tcp_target: wp.array2d[wp.vec3],  # (N, 2) the step's command
    weight: float,  # share of the remaining way per substep
    # outputs
    substep_target: wp.array2d[wp.vec3],  # (N, 2) in/out
):
    """One thread per (world, arm): the substep's TCP target, ``weight`` of the way from the last one to the command."""
    w, arm = wp.tid()
    previous = substep_target[w, arm]
    substep_target[w, arm] = previous + weight * (tcp_target[w, arm] - previous)


# --- host side ----------------------------------------------------------------------------
def start_substep_targets(*, tcp_pose: wp.array, substep_target: wp.array):
    """Put each substep target at its hand (the start of a control step's smoothing)."""
    wp.launch(start_substep_targets_kernel, dim=substep_target.shape, device=substep_target.device,
              inputs=[tcp_pose], outputs=[substep_target])


def smooth_tcp_targets(*, tcp_target: wp.array, weight: float, substep_target: wp.array):
    """Move each substep target ``weight`` of the way to the step's command."""
    wp.launch(smooth_tcp_targets_kernel, dim=tcp_target.shape, device=tcp_target.device,
              inputs=[tcp_target, weight], outputs=[substep_target])


def apply_actions(
    *, actions: wp.array, tcp_pose: wp.array, inputs: ActionInputs, joint_q: wp.array, tcp_target: wp.array,
    joint_target_q: wp.array, tcp_target_prev: wp.array | None = None, finger_target_prev: wp.array | None = None,
):
    """Turn the (N, 8) actions into clipped TCP targets and finger joint targets.

    ``tcp_target_prev`` / ``finger_target_prev`` (default: ``tcp_target`` / ``joint_target_q``,
    updated in place) are last step's targets; pass separate arrays to record the launch on a ``wp.Tape``."""
    prev = tcp_target if tcp_target_prev is None else tcp_target_prev
    finger_prev = joint_target_q if finger_target_prev is None else finger_target_prev
    wp.launch(apply_actions_kernel, dim=tcp_target.shape, device=actions.device,
              inputs=[actions, tcp_pose, inputs, joint_q, finger_prev, prev], outputs=[tcp_target, joint_target_q])


def action_inputs(*, rule: ActionRule, layout: TableLayout, table_gap: wp.array, tcp_vel: wp.array,
                  arm_q_start: wp.array) -> ActionInputs:
    """The rule, the layout, each world's gap, the TCP velocities and the arms' coordinates as one :class:`ActionInputs`."""
    inputs = ActionInputs()
    inputs.rule, inputs.layout = rule, layout
    inputs.table_gap, inputs.tcp_vel, inputs.arm_q_start = table_gap, tcp_vel, arm_q_start
    return inputs


def set_target_rotation(*, joint_X_p: wp.array, arm_root_joint: wp.array, rot_in_base: wp.quat, tcp_target_rot: wp.array):
    """Hold every TCP pointing down: its world orientation from each arm's base pose."""
    wp.launch(set_target_rotation_kernel, dim=tcp_target_rot.shape, device=tcp_target_rot.device,
              inputs=[joint_X_p, arm_root_joint, rot_in_base], outputs=[tcp_target_rot])
