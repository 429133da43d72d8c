"""The scripted expert's state machine: pick, hand over, place (see :mod:`bimanual_newton.expert`)."""

from __future__ import annotations

import torch

from scenes import spaces
from scenes.layout import resting_height

from .control import WaypointController, command, long_axis
from .phases import HANDOVER_PHASES, NO_OBJECT, PICK_PHASES, ExpertConfig, Phase, any_phase, phase_timeouts
from .planner import View, block_priority, needs_arm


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
        self.rest_z = resting_height(cfg.scene.object_size)
        """Height of a resting block's centre (its 4 cm side is vertical)."""
        self.scene = cfg.scene
        self.reach_towards_gap = cfg.action.workspace_x[1]
        """How far from its region centre towards the gap a TCP may go [m]."""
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
        self.controller = WaypointController(self.config, n, self.max_step, self.filter_weight, dev)
        self._timeout = phase_timeouts(self.config, dev)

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
        self.controller.reset(m)

    @torch.no_grad()
    def act(self, obs) -> torch.Tensor:
        """Actions (N, 8) for the observation ``obs`` (an :class:`~bimanual_newton.contract.Observation`)."""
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
        delta = self.controller.actions(v.tcp, wp, v.base)
        actions = torch.cat([delta, finger[..., None]], dim=-1)  # (N, 2, 4)
        return actions.reshape(self.num_envs, spaces.ACTION_DIM)

    # --- observation ----------------------------------------------------------------
    def _view(self, obs) -> View:
        c = self.config
        robot = obs.robot.to(self.device)
        objects = obs.objects.to(self.device)
        gap = self.env.info["table_gap"].to(self.device)  # (N,) each world's jittered gap
        v = View()
        v.tcp = robot[..., spaces.TCP_POS]
        v.tcp_speed = robot[..., spaces.TCP_VEL].norm(dim=-1)
        v.pos = objects[..., spaces.OBJ_POS]
        v.axis = long_axis(objects[..., spaces.OBJ_QUAT])
        v.goal = obs.desired_goal.to(self.device)
        v.active = obs.object_mask.to(self.device) > 0.5
        v.unfinished = v.active & ((v.pos - v.goal).norm(dim=-1) > self.success_distance)
        v.table = (v.pos[..., 0] > 0.0).long()  # (N, K) owning arm
        v.goal_table = (v.goal[..., 0] > 0.0).long()
        v.air = v.goal[..., 2] > self.rest_z + c.air_goal_height
        centre = self.scene.region_centre_x(1, gap)[:, None] * self._sign  # (N, 2) own region centre x
        v.rest = torch.stack([centre, torch.zeros_like(centre), torch.full_like(centre, c.rest_height)], dim=-1)
        mx, my = self.scene.arm_mount  # arm 0's base from its region centre; arm 1's is the mirror image
        v.base = torch.stack([centre - self._sign * mx, (-self._sign * my).expand_as(centre)], dim=-1)  # (N, 2, 2)
        closest = centre[:, 1] - self.reach_towards_gap  # (N,) nearest |x| a TCP reaches to the middle
        v.handover_grip = torch.clamp(closest + 0.01, min=c.handover_grip)
        # Current block of each world.
        o = self.obj
        v.obj_pos = v.pos[self._ar, o]
        v.obj_axis = v.axis[self._ar, o]
        v.obj_goal = v.goal[self._ar, o]
        return v

    # --- phase groups ---------------------------------------------------------------
    def _update_holds(self, v: View):
        """An arm whose held block is gone (dropped) holds nothing any more."""
        h = self.held.clamp(min=0)
        pos = v.pos.gather(1, h[..., None].expand(-1, -1, 3))  # (N, 2, 3)
        lost = (pos - v.tcp).norm(dim=-1) > self.config.lost_distance
        self.held = torch.where((self.held >= 0) & lost, NO_OBJECT, self.held)

    def _select(self, v: View):
        """Worlds in IDLE start on the best available block (its arms free), else stay IDLE."""
        c = self.config
        idle = self.phase == Phase.IDLE
        held_obj = torch.zeros_like(v.active)
        for arm in range(2):
            h = self.held[:, arm]
            held_obj |= (h[:, None] == torch.arange(self.max_objects, device=self.device)) & (h[:, None] >= 0)
        arm_busy = self.held >= 0  # (N, 2)
        needs = needs_arm(v)
        blocked_arm = (needs & arm_busy[:, None, :]).any(-1)
        candidate = v.unfinished & ~held_obj
        available = candidate & ~blocked_arm
        # An arm holding a block at its air goal lets go when nothing else is left but a block with a goal
        # on the table that needs it (two air goals of one arm cannot both be held).
        stuck = idle & ~available.any(-1) & candidate.any(-1)
        release = stuck[:, None] & (needs & (candidate & ~v.air)[..., None]).any(1)
        self.held = torch.where(release, NO_OBJECT, self.held)
        handover = v.table != v.goal_table
        rank = torch.where(available, block_priority(v, self.attempts, c), float("inf"))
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

    def _hold_commands(self, v: View, wp, finger):
        """Arms holding a block at its air goal keep it there, hand closed."""
        h = self.held.clamp(min=0)
        pos = v.pos.gather(1, h[..., None].expand(-1, -1, 3))
        goal = v.goal.gather(1, h[..., None].expand(-1, -1, 3))
        holding = self.held >= 0
        wp = torch.where(holding[..., None], v.tcp + goal - pos, wp)
        finger = torch.where(holding, -1.0, finger)
        return wp, finger

    def _pick(self, v: View, wp, finger, done, fail):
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
            wp, finger = command(wp, finger, m, arm, target, fing)
            done = done | (m & reached)
        # A block that stayed behind failed the pick; a handover's receiver waits open above the gap.
        lifting = self.phase == Phase.PICK_LIFT
        lifted = v.obj_pos[:, 2] > self.rest_z + c.lift_clearance
        came_along = ((v.obj_pos - tcp).norm(dim=-1) < c.lost_distance) & lifted
        fail = fail | (lifting & (done | (self.timer + 1 >= self._timeout[Phase.PICK_LIFT])) & ~came_along)
        in_pick = any_phase(self.phase, PICK_PHASES) & self.handover
        wp, finger = command(wp, finger, in_pick, 1 - arm, self._receiver_wait(v, 1 - arm), 1.0)
        return wp, finger, done, fail

    def _handover(self, v: View, wp, finger, done, fail):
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
        wp, finger = command(wp, finger, m, giver, hold_g, -1.0)
        wp, finger = command(wp, finger, m, receiver, wait, 1.0)
        ready = ((v.obj_pos - point).norm(dim=-1) < c.move_tolerance) & ((tcp_r - wait).norm(dim=-1) < c.move_tolerance)
        done = done | (m & ready & (v.tcp_speed[self._ar, giver] < c.settle_speed))
        m = self.phase == Phase.HANDOVER_DESCEND
        wp, finger = command(wp, finger, m, giver, hold_g, -1.0)
        wp, finger = command(wp, finger, m, receiver, grip_r, 1.0)
        done = done | (m & ((tcp_r - grip_r).norm(dim=-1) < c.fine_tolerance))
        m = self.phase == Phase.HANDOVER_CLOSE
        wp, finger = command(wp, finger, m, giver, hold_g, -1.0)
        wp, finger = command(wp, finger, m, receiver, grip_r, -1.0)
        done = done | (m & (self.timer + 1 >= c.close_steps))
        m = self.phase == Phase.HANDOVER_RELEASE
        wp, finger = command(wp, finger, m, giver, tcp_g, 1.0)
        wp, finger = command(wp, finger, m, receiver, tcp_r, -1.0)
        done = done | (m & (self.timer + 1 >= c.open_steps))
        carrying = any_phase(self.phase, HANDOVER_PHASES)
        fail = fail | (carrying & ((v.obj_pos - tcp_g).norm(dim=-1) > c.lost_distance))
        return wp, finger, done, fail

    def _place(self, v: View, wp, finger, done, fail):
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
        wp, finger = command(wp, finger, m, arm, tcp + above - v.obj_pos, -1.0)
        reached_above = m & ((v.obj_pos - above).norm(dim=-1) < c.move_tolerance)
        done = done | reached_above
        # Decided until PLACE_DESCEND starts: hold an air goal when no other unfinished block needs this arm.
        needs = needs_arm(v)[self._ar, :, arm]  # (N, K)
        others = v.unfinished & (self.attempts < c.max_attempts)
        others[self._ar, self.obj] = False
        hold = v.air[self._ar, self.obj] & ~(others & needs).any(-1)
        self.hold_plan = torch.where(m, hold, self.hold_plan)
        m = self.phase == Phase.PLACE_DESCEND
        wp, finger = command(wp, finger, m, arm, tcp + down - v.obj_pos, -1.0)
        done = done | (m & ((v.obj_pos - down).norm(dim=-1) < c.fine_tolerance))
        carrying = any_phase(self.phase, (Phase.PLACE_ABOVE, Phase.PLACE_DESCEND))
        fail = fail | (carrying & ((v.obj_pos - tcp).norm(dim=-1) > c.lost_distance))
        m = self.phase == Phase.PLACE_RELEASE
        wp, finger = command(wp, finger, m, arm, tcp, 1.0)
        done = done | (m & (self.timer + 1 >= c.open_steps))
        m = self.phase == Phase.PLACE_RETREAT
        wp, finger = command(wp, finger, m, arm, up, 1.0)
        done = done | (m & (tcp[:, 2] > v.obj_pos[:, 2] + 0.6 * c.retreat_height))
        return wp, finger, done, fail

    def _receiver_wait(self, v: View, receiver: torch.Tensor) -> torch.Tensor:
        """(N, 3) where the receiver waits: above its grip point of a block centred at the handover point."""
        c = self.config
        x = self._sign[receiver] * v.handover_grip
        return torch.stack([x, torch.full_like(x, c.handover_y),
                            torch.full_like(x, c.handover_height + c.handover_wait_height)], -1)

    def _advance(self, v: View, done: torch.Tensor, fail: torch.Tensor):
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
