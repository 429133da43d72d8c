"""A scripted expert in the policy's action space: pick, hand over, place, one block after another.

A batched state machine in torch, vectorised over worlds (no Python loop over worlds, no host
synchronisation), on the env's torch device. It reads only the env's observation views
(``obs.robot``, ``obs.objects``, ``obs.desired_goal``, ``obs.object_mask``) and ``env.info``
(the curriculum's table gap), and returns actions (N, 8) in [-1, 1] for ``env.step``.

Per world, one block at a time (:meth:`ScriptedExpert._select`): the next unfinished block (farther
than ``TaskConfig.success_distance`` from its goal) by a priority order (local or handover blocks
first, then air goals; blocks whose goal is covered by another unfinished block after all uncovered
ones; blocks already tried ``max_attempts`` times last). Its owner is the arm of the table it lies
on (x < 0: arm 0). Local goal: the owner picks the block at its centre and places it. Goal on the
other table: the owner picks the block near the end on its own side, carries it so that the block's
centre is above the middle of the gap and its far end sticks out over the other table; the receiver,
waiting above, grips that far end, the giver opens and backs off, and the receiver places the block.
The hand cannot turn, so grip points lie on the block's long axis (from its quaternion) and the
fingers close across it. Each arm is driven by a proportional controller,
``action = clip((waypoint - tcp) / max_step)``, corrected for the env's low-pass filter on TCP
targets so that the filtered target lands on the waypoint; a phase ends when its waypoint is reached
within a tolerance or after a timeout, so the machine never deadlocks. Carried blocks are steered by
their own position (waypoint = tcp + target - block), which absorbs the grasp offset. A block with
an air goal is held there when no other unfinished block needs its arm (else it is set down below
its goal). An arm with nothing to do waits at a rest pose above its table. Waypoints move at most
``travel_step`` per step horizontally and ``outward_step`` away from the arm's base: the env's IK
once sagged the TCP by up to ~10 cm on fast outward moves; it now scales the joint step as a whole,
and the caps stay because every number below was measured with them.

Measured on the GPU (4096 episodes each, `benchmarks/RESULTS.md`): 1 block local 100 % (27 control
steps mean), 1 block handover at gap 0.30 m 100 % (51), mixed 2 / 3 / 4 / 5 / 6 / 7 / 8 blocks
99 / 99 / 99 / 98 / 98 / 96 / 94 % (8 blocks: 320 steps). Limits: blocks are only ordered, never
parked aside, so a cycle of blocks lying on each other's goals is not resolved; a carried block can
still knock another one off the table.

    expert = ScriptedExpert(env)
    obs = env.reset()
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(expert.act(obs))
        expert.reset(terminated | truncated)
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import torch

from . import spaces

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
    min_tcp_height: float = 0.022
    """Lowest TCP waypoint; the env truncates an episode when a TCP goes below ~0.017 m."""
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


class ScriptedExpert:
    """Batched scripted expert for a :class:`~bimanual_newton.env.BimanualEnv`.

    Args:
        env: The env (its config, device, number of worlds and ``info`` views are read).
        config: Waypoints, tolerances, timeouts.
    """

    def __init__(self, env, config: ExpertConfig | None = None):
        self.config = config or ExpertConfig()
        self.env = env
        cfg = env.config
        self.device = env.torch_device
        self.num_envs = n = env.num_envs
        self.max_objects = k = env.max_objects
        self.max_step = cfg.action.max_tcp_speed * cfg.sim.control_dt
        self.filter_weight = cfg.action.target_filter
        self.success_distance = cfg.task.success_distance
        self.rest_z = 0.5 * cfg.scene.object_size[1]
        """Height of a resting block's centre (its 4 cm side is vertical)."""
        self.table_width = cfg.scene.table_size[0]
        self.arm_mount = cfg.scene.arm_mount
        self.overreach = cfg.action.workspace_x[1] - 0.5 * self.table_width
        """How far past its table's inner edge a TCP may go [m]."""
        dev = self.device
        self._ar = torch.arange(n, device=dev)
        self._sign = torch.tensor([-1.0, 1.0], device=dev)
        self.phase = torch.full((n,), int(Phase.IDLE), dtype=torch.long, device=dev)
        self.timer = torch.zeros(n, dtype=torch.long, device=dev)
        self.obj = torch.zeros(n, dtype=torch.long, device=dev)
        """Block being worked on (valid outside IDLE)."""
        self.arm = torch.zeros(n, dtype=torch.long, device=dev)
        """Arm that picks (before and during a handover) or carries (after it) the block."""
        self.handover = torch.zeros(n, dtype=torch.bool, device=dev)
        """The current block still has to be handed over."""
        self.hold_plan = torch.zeros(n, dtype=torch.bool, device=dev)
        """The current block's air goal will be held, not let go."""
        self.held = torch.full((n, 2), NO_OBJECT, dtype=torch.long, device=dev)
        """(N, 2) block each arm holds at its air goal, or NO_OBJECT."""
        self.attempts = torch.zeros((n, k), dtype=torch.long, device=dev)
        self.handovers_done = torch.zeros(n, dtype=torch.long, device=dev)
        """Handovers completed this episode (for reports)."""
        self.target = torch.zeros((n, 2, 3), device=dev)
        """(N, 2, 3) estimate of the env's filtered TCP target (its filter state), scene frame."""
        self._fresh = torch.ones(n, dtype=torch.bool, device=dev)
        """Worlds just reset: the env's filter restarts at the TCP."""
        self._timeout = torch.zeros(len(Phase), dtype=torch.long, device=dev)
        c = self.config
        for p in Phase:
            fine = p in (Phase.PICK_DESCEND, Phase.HANDOVER_DESCEND, Phase.PLACE_DESCEND)
            self._timeout[p] = c.fine_timeout if fine else c.move_timeout
        for p in (Phase.PICK_CLOSE, Phase.HANDOVER_CLOSE):
            self._timeout[p] = c.close_steps
        for p in (Phase.HANDOVER_RELEASE, Phase.PLACE_RELEASE):
            self._timeout[p] = c.open_steps
        self._timeout[Phase.IDLE] = 1 << 30

    # --- public API -----------------------------------------------------------------
    def reset(self, mask: torch.Tensor | None = None):
        """Forget the plan of the worlds in ``mask`` (N,) bool (all if None), e.g. ``terminated | truncated``."""
        if mask is None:
            mask = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        m = mask.to(self.device).bool()
        self.phase = torch.where(m, int(Phase.IDLE), self.phase)
        self.timer = torch.where(m, 0, self.timer)
        self.handover = self.handover & ~m
        self.hold_plan = self.hold_plan & ~m
        self.held = torch.where(m[:, None], NO_OBJECT, self.held)
        self.attempts = torch.where(m[:, None], 0, self.attempts)
        self.handovers_done = torch.where(m, 0, self.handovers_done)
        self._fresh = self._fresh | m

    @torch.no_grad()
    def act(self, obs) -> torch.Tensor:
        """Actions (N, 8) for the observation ``obs`` (an :class:`~bimanual_newton.env.Observation`)."""
        v = self._view(obs)
        self._update_holds(v)
        self._select(v)
        wp = v.rest.clone()  # (N, 2, 3) waypoints; idle arms rest with open hands
        finger = torch.ones(self.num_envs, 2, device=self.device)
        wp, finger = self._hold_commands(v, wp, finger)
        done = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        fail = torch.zeros_like(done)
        for group in (self._pick, self._handover, self._place):
            wp, finger, done, fail = group(v, wp, finger, done, fail)
        self._advance(v, done, fail)
        wp = wp.clone()
        wp[..., 2] = wp[..., 2].clamp(min=self.config.min_tcp_height)
        delta = self._delta(v.tcp, wp, v.base)
        actions = torch.cat([delta, finger[..., None]], dim=-1)  # (N, 2, 4)
        return actions.reshape(self.num_envs, spaces.ACTION_DIM)

    def _delta(self, tcp: torch.Tensor, wp: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
        """(N, 2, 3) TCP actions in [-1, 1] towards the waypoints ``wp``; ``base`` (2, 2) arm base xy.

        The target's horizontal step is capped at ``travel_step``, its step away from the base at
        ``outward_step`` (the env's IK sags on fast or outward moves). The env sets
        target = w * (tcp + a * max_step) + (1 - w) * previous target, so
        a = ((wp - (1 - w) * previous) / w - tcp) / max_step puts the target on the waypoint.
        """
        w = self.filter_weight
        prev = torch.where(self._fresh[:, None, None], tcp, self.target)
        radial = prev[..., :2] - base
        radial = radial / radial.norm(dim=-1, keepdim=True).clamp(min=1e-6)
        step = wp - prev
        outward = (step[..., :2] * radial).sum(-1, keepdim=True)
        excess = (outward - self.config.outward_step).clamp(min=0.0)
        flat = step[..., :2] - excess * radial
        flat = flat * (self.config.travel_step / flat.norm(dim=-1, keepdim=True).clamp(min=1e-9)).clamp(max=1.0)
        wp = torch.cat([prev[..., :2] + flat, wp[..., 2:]], dim=-1)
        if self.config.filter_aware:
            delta = ((wp - (1.0 - w) * prev) / w - tcp) / self.max_step
        else:
            delta = (wp - tcp) / self.max_step
        delta = delta.clamp(-1.0, 1.0)
        self.target = w * (tcp + delta * self.max_step) + (1.0 - w) * prev
        self._fresh = torch.zeros_like(self._fresh)
        return delta

    # --- observation ----------------------------------------------------------------
    def _view(self, obs) -> _View:
        c = self.config
        robot = obs.robot.to(self.device)
        objects = obs.objects.to(self.device)
        gap = self.env.info["curriculum"][0].to(self.device)
        v = _View()
        v.tcp = robot[..., spaces.TCP_POS]
        v.tcp_speed = robot[..., spaces.TCP_VEL].norm(dim=-1)
        v.pos = objects[..., spaces.OBJ_POS]
        v.axis = _long_axis(objects[..., spaces.OBJ_QUAT])
        v.goal = obs.desired_goal.to(self.device)
        v.active = obs.object_mask.to(self.device) > 0.5
        v.unfinished = v.active & ((v.pos - v.goal).norm(dim=-1) > self.success_distance)
        v.table = (v.pos[..., 0] > 0.0).long()  # (N, K) owning arm
        v.goal_table = (v.goal[..., 0] > 0.0).long()
        v.air = v.goal[..., 2] > self.rest_z + c.air_goal_height
        centre = self._sign * (0.5 * gap + 0.5 * self.table_width)  # (2,) own table centre x
        v.rest = torch.stack([centre, torch.zeros_like(centre), torch.full_like(centre, c.rest_height)], dim=-1)
        v.rest = v.rest.expand(self.num_envs, 2, 3)
        mx, my = self.arm_mount  # arm 0's base on its table; arm 1's is the mirror image
        v.base = torch.stack([centre - self._sign * mx, -self._sign * my], dim=-1)  # (2, 2) nominal base xy
        v.handover_grip = torch.clamp(0.5 * gap - self.overreach + 0.01, min=c.handover_grip)
        # Current block of each world.
        o = self.obj
        v.obj_pos = v.pos[self._ar, o]
        v.obj_axis = v.axis[self._ar, o]
        v.obj_goal = v.goal[self._ar, o]
        return v

    def _needs_arm(self, v: _View) -> torch.Tensor:
        """(N, K, 2) bool: the block needs that arm (its owner; both arms for a handover)."""
        arms = torch.arange(2, device=self.device)
        return (v.table[..., None] == arms) | (v.goal_table[..., None] == arms)

    # --- phase groups ---------------------------------------------------------------
    def _update_holds(self, v: _View):
        """An arm whose held block is gone (dropped) holds nothing any more."""
        h = self.held.clamp(min=0)
        pos = v.pos.gather(1, h[..., None].expand(-1, -1, 3))  # (N, 2, 3)
        lost = (pos - v.tcp).norm(dim=-1) > self.config.lost_distance
        self.held = torch.where((self.held >= 0) & lost, NO_OBJECT, self.held)

    def _select(self, v: _View):
        """Worlds in IDLE start on the best available block (its arms free), else stay IDLE."""
        c = self.config
        idle = self.phase == Phase.IDLE
        held_obj = torch.zeros_like(v.active)
        for arm in range(2):
            h = self.held[:, arm]
            held_obj |= (h[:, None] == torch.arange(self.max_objects, device=self.device)) & (h[:, None] >= 0)
        arm_busy = self.held >= 0  # (N, 2)
        needs = self._needs_arm(v)
        blocked_arm = (needs & arm_busy[:, None, :]).any(-1)
        candidate = v.unfinished & ~held_obj
        available = candidate & ~blocked_arm
        # An arm holding a block at its air goal lets go when nothing else is left but a block with a goal
        # on the table that needs it (two air goals of one arm cannot both be held).
        stuck = idle & ~available.any(-1) & candidate.any(-1)
        release = stuck[:, None] & (needs & (candidate & ~v.air)[..., None]).any(1)
        self.held = torch.where(release, NO_OBJECT, self.held)
        handover = v.table != v.goal_table
        rank = torch.where(handover, 0.0 if c.handover_first else 1.0, 1.0 if c.handover_first else 0.0)
        rank = torch.where(v.air, 2.0 + v.goal[..., 2], rank)  # air goals after the ground goals, lowest first
        # A goal covered by another unfinished block (footprint overlap, long sides along x) waits.
        d = v.goal[:, :, None, :2] - v.pos[:, None, :, :2]  # (N, K goal, K block, 2)
        covers = (d[..., 0].abs() < 0.2) & (d[..., 1].abs() < 0.06) & v.unfinished[:, None, :]
        covers &= ~torch.eye(self.max_objects, dtype=torch.bool, device=self.device)
        # Behind every uncovered block, air goals included (placing onto a block pushes it, possibly out of reach).
        rank = rank + 3.0 * covers.any(-1).float() + 10.0 * (self.attempts >= c.max_attempts).float()
        rank = torch.where(available, rank, float("inf"))
        best = rank.argmin(-1)
        start = idle & available.any(-1)
        self.obj = torch.where(start, best, self.obj)
        self.arm = torch.where(start, v.table[self._ar, best], self.arm)
        self.handover = torch.where(start, handover[self._ar, best], self.handover)
        self.hold_plan = self.hold_plan & ~start
        self.attempts[self._ar, best] += start.long()
        self.phase = torch.where(start, int(Phase.PICK_ABOVE), self.phase)
        self.timer = torch.where(start, 0, self.timer)
        # The new block's quantities (the view was gathered at the old index).
        v.obj_pos = v.pos[self._ar, self.obj]
        v.obj_axis = v.axis[self._ar, self.obj]
        v.obj_goal = v.goal[self._ar, self.obj]

    def _hold_commands(self, v: _View, wp, finger):
        """Arms holding a block at its air goal keep it there, hand closed."""
        h = self.held.clamp(min=0)
        pos = v.pos.gather(1, h[..., None].expand(-1, -1, 3))
        goal = v.goal.gather(1, h[..., None].expand(-1, -1, 3))
        holding = self.held >= 0
        wp = torch.where(holding[..., None], v.tcp + goal - pos, wp)
        finger = torch.where(holding, -1.0, finger)
        return wp, finger

    def _pick(self, v: _View, wp, finger, done, fail):
        """PICK_*: the owner grips the block at its centre (local) or near its own end (handover)."""
        c = self.config
        arm = self.arm
        tcp = v.tcp[self._ar, arm]
        offset = torch.where(self.handover, self._sign[arm] * v.handover_grip, 0.0)
        grip = v.obj_pos + offset[:, None] * v.obj_axis
        grip_z = grip[:, 2].clamp(min=c.min_tcp_height)
        far = (grip[:, :2] - tcp[:, :2]).norm(dim=-1).clamp(max=c.travel_clearance)
        above = torch.stack([grip[:, 0], grip[:, 1], grip_z + c.approach_height + far], -1)
        at_grip = torch.stack([grip[:, 0], grip[:, 1], grip_z], -1)
        lift = torch.stack([tcp[:, 0], tcp[:, 1], torch.full_like(grip_z, c.carry_height)], -1)
        steps = (
            (Phase.PICK_ABOVE, above, 1.0, (tcp - above).norm(dim=-1) < c.move_tolerance),
            (Phase.PICK_DESCEND, at_grip, 1.0, (tcp - at_grip).norm(dim=-1) < c.fine_tolerance),
            (Phase.PICK_CLOSE, at_grip, -1.0, self.timer + 1 >= c.close_steps),
            (Phase.PICK_LIFT, lift, -1.0, v.obj_pos[:, 2] > self.rest_z + c.lift_clearance),
        )
        for phase, target, fing, reached in steps:
            m = self.phase == phase
            wp, finger = _command(wp, finger, m, arm, target, fing)
            done = done | (m & reached)
        # A block that stayed behind failed the pick; a handover's receiver waits open above the gap.
        lifting = self.phase == Phase.PICK_LIFT
        lifted = v.obj_pos[:, 2] > self.rest_z + c.lift_clearance
        came_along = ((v.obj_pos - tcp).norm(dim=-1) < c.lost_distance) & lifted
        fail = fail | (lifting & (done | (self.timer + 1 >= self._timeout[Phase.PICK_LIFT])) & ~came_along)
        in_pick = _any_phase(self.phase, PICK_PHASES) & self.handover
        wp, finger = _command(wp, finger, in_pick, 1 - arm, self._receiver_wait(v, 1 - arm), 1.0)
        return wp, finger, done, fail

    def _handover(self, v: _View, wp, finger, done, fail):
        """HANDOVER_*: block centre above the gap; the receiver grips the far end; the giver lets go."""
        c = self.config
        giver, receiver = self.arm, 1 - self.arm
        tcp_g, tcp_r = v.tcp[self._ar, giver], v.tcp[self._ar, receiver]
        point = torch.zeros_like(v.obj_pos)
        point[:, 1] = c.handover_y
        point[:, 2] = c.handover_height
        hold_g = tcp_g + point - v.obj_pos  # steer the block's centre to the handover point
        wait = self._receiver_wait(v, receiver)
        grip_r = v.obj_pos + (self._sign[receiver] * v.handover_grip)[:, None] * v.obj_axis
        m = self.phase == Phase.HANDOVER_CARRY
        wp, finger = _command(wp, finger, m, giver, hold_g, -1.0)
        wp, finger = _command(wp, finger, m, receiver, wait, 1.0)
        ready = ((v.obj_pos - point).norm(dim=-1) < c.move_tolerance) & ((tcp_r - wait).norm(dim=-1) < c.move_tolerance)
        done = done | (m & ready & (v.tcp_speed[self._ar, giver] < c.settle_speed))
        m = self.phase == Phase.HANDOVER_DESCEND
        wp, finger = _command(wp, finger, m, giver, hold_g, -1.0)
        wp, finger = _command(wp, finger, m, receiver, grip_r, 1.0)
        done = done | (m & ((tcp_r - grip_r).norm(dim=-1) < c.fine_tolerance))
        m = self.phase == Phase.HANDOVER_CLOSE
        wp, finger = _command(wp, finger, m, giver, hold_g, -1.0)
        wp, finger = _command(wp, finger, m, receiver, grip_r, -1.0)
        done = done | (m & (self.timer + 1 >= c.close_steps))
        m = self.phase == Phase.HANDOVER_RELEASE
        wp, finger = _command(wp, finger, m, giver, tcp_g, 1.0)
        wp, finger = _command(wp, finger, m, receiver, tcp_r, -1.0)
        done = done | (m & (self.timer + 1 >= c.open_steps))
        carrying = _any_phase(self.phase, HANDOVER_PHASES)
        fail = fail | (carrying & ((v.obj_pos - tcp_g).norm(dim=-1) > c.lost_distance))
        return wp, finger, done, fail

    def _place(self, v: _View, wp, finger, done, fail):
        """PLACE_*: the carrier brings the block above its goal, lowers it, lets go (or holds) and rises."""
        c = self.config
        arm = self.arm
        tcp = v.tcp[self._ar, arm]
        goal = v.obj_goal
        above = goal.clone()
        far = (goal[:, :2] - v.obj_pos[:, :2]).norm(dim=-1).clamp(max=c.travel_clearance)
        above[:, 2] = goal[:, 2].clamp(min=c.carry_height) + far
        down = goal.clone()
        down[:, 2] = torch.where(self.hold_plan, goal[:, 2], self.rest_z + c.place_clearance)
        up = torch.stack([tcp[:, 0], tcp[:, 1], v.obj_pos[:, 2] + c.retreat_height], -1)
        m = self.phase == Phase.PLACE_ABOVE
        wp, finger = _command(wp, finger, m, arm, tcp + above - v.obj_pos, -1.0)
        reached_above = m & ((v.obj_pos - above).norm(dim=-1) < c.move_tolerance)
        done = done | reached_above
        # Decided until PLACE_DESCEND starts: hold an air goal when no other unfinished block needs this arm.
        needs = self._needs_arm(v)[self._ar, :, arm]  # (N, K)
        others = v.unfinished & (self.attempts < c.max_attempts)
        others[self._ar, self.obj] = False
        hold = v.air[self._ar, self.obj] & ~(others & needs).any(-1)
        self.hold_plan = torch.where(m, hold, self.hold_plan)
        m = self.phase == Phase.PLACE_DESCEND
        wp, finger = _command(wp, finger, m, arm, tcp + down - v.obj_pos, -1.0)
        done = done | (m & ((v.obj_pos - down).norm(dim=-1) < c.fine_tolerance))
        carrying = _any_phase(self.phase, (Phase.PLACE_ABOVE, Phase.PLACE_DESCEND))
        fail = fail | (carrying & ((v.obj_pos - tcp).norm(dim=-1) > c.lost_distance))
        m = self.phase == Phase.PLACE_RELEASE
        wp, finger = _command(wp, finger, m, arm, tcp, 1.0)
        done = done | (m & (self.timer + 1 >= c.open_steps))
        m = self.phase == Phase.PLACE_RETREAT
        wp, finger = _command(wp, finger, m, arm, up, 1.0)
        done = done | (m & (tcp[:, 2] > v.obj_pos[:, 2] + 0.6 * c.retreat_height))
        return wp, finger, done, fail

    def _receiver_wait(self, v: _View, receiver: torch.Tensor) -> torch.Tensor:
        """(N, 3) where the receiver waits: above its grip point of a block centred at the handover point."""
        c = self.config
        x = self._sign[receiver] * v.handover_grip
        return torch.stack([x, torch.full_like(x, c.handover_y),
                            torch.full_like(x, c.handover_height + c.handover_wait_height)], -1)

    def _advance(self, v: _View, done: torch.Tensor, fail: torch.Tensor):
        """Next phase for worlds whose phase is done or timed out; failures go back to IDLE."""
        p = self.phase
        timed_out = (self.timer + 1 >= self._timeout[p]) & (p != Phase.IDLE)
        step = (done | timed_out) & ~fail
        nxt = p + 1
        nxt = torch.where(p == Phase.PICK_LIFT, torch.where(self.handover, int(Phase.HANDOVER_CARRY),
                                                            int(Phase.PLACE_ABOVE)), nxt)
        handed = step & (p == Phase.HANDOVER_RELEASE)
        held = step & (p == Phase.PLACE_DESCEND) & self.hold_plan
        nxt = torch.where(held | (p == Phase.PLACE_RETREAT), int(Phase.IDLE), nxt)
        self.held[self._ar, self.arm] = torch.where(held, self.obj, self.held[self._ar, self.arm])
        self.arm = torch.where(handed, 1 - self.arm, self.arm)
        self.handover = self.handover & ~handed
        self.handovers_done += handed.long()
        new = torch.where(fail, int(Phase.IDLE), torch.where(step, nxt, p))
        self.timer = torch.where(new != p, 0, self.timer + 1)
        self.phase = new


class _View:
    """Per-step quantities gathered from the observation (scene frame)."""

    tcp: torch.Tensor  # (N, 2, 3)
    tcp_speed: torch.Tensor  # (N, 2)
    pos: torch.Tensor  # (N, K, 3) block centres
    axis: torch.Tensor  # (N, K, 3) unit long axis, x >= 0
    goal: torch.Tensor  # (N, K, 3)
    active: torch.Tensor  # (N, K) bool
    unfinished: torch.Tensor  # (N, K) bool: active and farther than d_eps from the goal
    table: torch.Tensor  # (N, K) owning arm (table the block is on)
    goal_table: torch.Tensor  # (N, K)
    air: torch.Tensor  # (N, K) bool: goal above the resting height
    rest: torch.Tensor  # (N, 2, 3) rest waypoint per arm
    base: torch.Tensor  # (2, 2) nominal arm base xy
    handover_grip: torch.Tensor  # (N,) grip distance from the block centre in a handover
    obj_pos: torch.Tensor  # (N, 3) current block of each world
    obj_axis: torch.Tensor  # (N, 3)
    obj_goal: torch.Tensor  # (N, 3)


def _long_axis(quat: torch.Tensor) -> torch.Tensor:
    """(..., 3) the block's long (body x) axis in the scene frame from quaternions (..., 4) x y z w,
    signed so that it points towards +x (the block is symmetric end to end)."""
    x, y, z, w = quat.unbind(-1)
    axis = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], -1)
    axis = torch.where(axis[..., :1] < 0.0, -axis, axis)
    return axis / axis.norm(dim=-1, keepdim=True).clamp(min=1e-6)


def _any_phase(phase: torch.Tensor, phases) -> torch.Tensor:
    m = torch.zeros_like(phase, dtype=torch.bool)
    for p in phases:
        m |= phase == p
    return m


def _command(wp, finger, mask, arm, target, fing):
    """Set arm ``arm`` (N,)'s waypoint to ``target`` (N, 3) and finger to ``fing`` in the worlds of ``mask`` (N,)."""
    sel = mask[:, None] & (arm[:, None] == torch.arange(2, device=arm.device))  # (N, 2)
    wp = torch.where(sel[..., None], target[:, None, :], wp)
    finger = torch.where(sel, torch.as_tensor(fing, dtype=finger.dtype, device=finger.device), finger)
    return wp, finger
