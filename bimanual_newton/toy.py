"""A pure-torch stand-in for the bimanual env: the CPU bench on which the learner must learn.

Torch only: importing it loads no Warp, Newton or MuJoCo (``tests/test_layers.py``).

Same observation and action layout as :class:`bimanual_newton.BimanualEnv` (``spaces``), the
same reward rule (:mod:`bimanual_newton.reward`), the same ``step()`` contract (auto-reset,
``info["final_observation"]``, terminated only on success, truncation otherwise) and the same
``episode_stats`` / ``curriculum`` tensors, but no physics: two point hands move by the action
deltas inside their own workspace (``ActionConfig``: their own table plus a little over the
gap), a closed hand picks up a free block whose centre is within ``grasp_box`` of it and carries
it rigidly, an opened hand drops its block onto the table below (or into the gap: "block fell").
A block whose goal is on the other table must be handed over: the giver holds it by the end
that sticks out over the gap, the taker closes on it, the giver opens. Thousands of worlds
step per second on a CPU core.

Run it alone::

    python -m bimanual_newton.toy   # prints steps/s with random actions
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from scenes import spaces
from scenes.config import SceneConfig
from scenes.layout import END_REASONS, PACING_SLOTS

from .config import ActionConfig, CurriculumConfig, TaskConfig
from .contract import Observation
from .reward import compute_reward, goal_resting_height, sample_goals

END_RUNNING, END_SUCCESS = END_REASONS.index("running"), END_REASONS.index("success")
END_TIME_LIMIT, END_FELL = END_REASONS.index("time limit"), END_REASONS.index("block fell")
END_IDLE = END_REASONS.index("idle")
CONTROL_DT = 0.1
"""Seconds per step, as the env's 10 Hz control (hand velocities are in m/s)."""


@dataclass(frozen=True)
class ToyConfig:
    """The toy task. Lengths in metres; the scene geometry and reward come from the env's configs."""

    num_objects: int = 1
    """Active blocks per episode (fixed: the toy has no object-count curriculum)."""
    table_gap: float = CurriculumConfig.gap_final
    """Table gap [m] (fixed): the env curriculum's widest (``CurriculumConfig.gap_final``)."""
    opposite_goal_prob: float = 0.8
    """Chance that a block's goal lies on the other table (a handover)."""
    hand_step: float = 0.2
    """Hand displacement per step at action 1 [m]: the env's nominal (``ActionConfig.max_tcp_speed``
    2 m/s x 0.1 s)."""
    grasp_box: tuple[float, float, float] = (0.1, 0.1, 0.1)
    """A closed hand holds a free block whose centre is within this (|dx|, |dy|, |dz|) of it; x is
    half the block length, so a block can be held by either end. Laxer than the Panda's fingers
    (about (0.1, 0.03, 0.04)): with that box the learner needs far more than the few thousand
    updates a CPU gives in minutes (benchmarks/notebook/2026-12.md, toy task)."""
    hand_noise: float = 0.05
    """Start hand position: above the table centre, 0.22 m up, +-this in x and y."""
    task: TaskConfig = field(default_factory=lambda: TaskConfig(steps_per_object=25, idle_steps=10))
    """Shorter episodes than the env's, cut after 10 still steps: most of a failed episode is steps in
    which nothing moves, and they crowd the decisive ones out of the replay (benchmarks/notebook/2026-12.md, toy task)."""
    scene: SceneConfig = field(default_factory=SceneConfig)
    action: ActionConfig = field(default_factory=ActionConfig)
    seed: int = 0
    """Seeds the toy's episode draws."""

    def __post_init__(self):
        if not 1 <= self.num_objects <= self.scene.max_objects:
            raise ValueError(f"ToyConfig.num_objects must be in [1, {self.scene.max_objects}], got {self.num_objects}")
        if not 0.0 <= self.opposite_goal_prob <= 1.0:
            raise ValueError(f"ToyConfig.opposite_goal_prob must be in [0, 1], got {self.opposite_goal_prob}")
        if not 0.0 < self.hand_step <= 0.5:
            raise ValueError(f"ToyConfig.hand_step must be in (0, 0.5] m, got {self.hand_step}")


class ToyEnv:
    """N worlds of the toy task; every tensor lives on ``device`` and is written in place."""

    def __init__(self, num_envs: int, device: str = "cpu", config: ToyConfig | None = None):
        self.config = cfg = config or ToyConfig()
        self.num_envs = n = int(num_envs)
        self.max_objects = k = cfg.scene.max_objects
        self.num_actions = spaces.ACTION_DIM
        self.max_episode_length = cfg.task.steps_per_object * (k if cfg.task.time_limit_per_slot else cfg.num_objects)
        self.torch_device = dev = torch.device(device)
        self.generator = torch.Generator(device=dev).manual_seed(cfg.seed)
        z = lambda *shape, dtype=torch.float32: torch.zeros(*shape, dtype=dtype, device=dev)  # noqa: E731
        self.hand = z(n, 2, 3)
        self.hand_vel = z(n, 2, 3)
        self.closed = z(n, 2, dtype=torch.bool)
        self.opening = z(n, 2)  # finger command of the incremental rule: 1 open, 0 shut; closed below 0.5
        self.block = z(n, k, 3)
        self.holder = torch.full((n, k), -1, dtype=torch.long, device=dev)  # hand holding each block, -1 none
        self.grip_offset = z(n, k, 3)  # block centre - holding hand
        self.goal = z(n, k, 3)
        self.mask = z(n, k)
        self.gap = torch.full((n,), cfg.table_gap, device=dev)
        self.num_objects = torch.full((n,), cfg.num_objects, dtype=torch.int32, device=dev)
        self.num_handovers = z(n, dtype=torch.int32)
        self.episode_step = z(n, dtype=torch.int32)
        self.success_steps = z(n, dtype=torch.int32)
        self.idle_count = z(n, dtype=torch.int32)
        self.episode_length = z(n, dtype=torch.int32)
        self.end_reason = z(n, dtype=torch.int32)
        self.success = z(n, dtype=torch.bool)
        self.reward = z(n)
        self.terminated = z(n, dtype=torch.bool)
        self.truncated = z(n, dtype=torch.bool)
        self.curriculum = torch.tensor([cfg.table_gap, cfg.opposite_goal_prob, float(cfg.num_objects)], device=dev)
        self.curriculum_stats = z(k + 1, k + 1, 2)
        self.curriculum_pacing = z(len(PACING_SLOTS))
        """As :attr:`BimanualEnv.curriculum_pacing`; the toy has no rule to pace (it stays zero)."""
        self.episode_stats = z(k + 1, k + 1, 2)
        """Success/episode counts per (objects, handovers) since :meth:`clear_episode_stats`."""
        self._obs = self._empty_obs()
        self._final_obs = self._empty_obs()
        self.info = {"success": self.success, "num_objects": self.num_objects, "num_handovers": self.num_handovers,
                     "episode_length": self.episode_length, "final_observation": self._final_obs,
                     "curriculum": self.curriculum, "table_gap": self.gap, "end_reason": self.end_reason}

    # --- public API (contract.VecEnv, as BimanualEnv) ----------------------------
    @property
    def curriculum_values(self) -> dict[str, float]:
        gap, opposite, objects = self.curriculum.tolist()
        return {"table_gap": gap, "opposite_goal_prob": opposite, "object_count": objects}

    def reset(self) -> Observation:
        self._reset_worlds(torch.ones(self.num_envs, dtype=torch.bool, device=self.torch_device))
        self._write_obs(self._obs)
        return self._obs

    def step(self, actions: torch.Tensor):
        if actions.shape != (self.num_envs, self.num_actions):
            raise ValueError(f"actions must have shape ({self.num_envs}, {self.num_actions}), got {tuple(actions.shape)}")
        a = actions.detach().to(self.torch_device).clamp(-1.0, 1.0).view(self.num_envs, 2, spaces.ARM_ACTION_DIM)
        before = self.block.clone()  # for the idle rule
        self._move_hands(a[..., spaces.ACT_DELTA])
        self._grip(self._finger_closed(a[..., spaces.ACT_FINGER]))
        self._evaluate(before)
        self._write_obs(self._final_obs)
        done = self.terminated | self.truncated
        self._count_episodes(done)
        self._reset_worlds(done)
        self._write_obs(self._obs)
        return self._obs, self.reward, self.terminated, self.truncated, self.info

    def clear_episode_stats(self):
        self.episode_stats.zero_()

    advance_curriculum_in_step = False
    """The toy's task values are fixed (``ToyConfig``): it has no curriculum rule to run."""

    def restart_cohort(self):
        """As :meth:`BimanualEnv.restart_cohort`: the window's statistics start empty."""
        self.curriculum_stats.zero_()

    def advance_curriculum(self, stats: torch.Tensor, pacing: torch.Tensor):
        """As :meth:`BimanualEnv.advance_curriculum`; the toy's values stay fixed, ``stats`` as given."""

    # --- dynamics -------------------------------------------------------------------
    def _table_centre(self, arm: int) -> torch.Tensor:
        return self.config.scene.region_centre_x(arm, self.gap)

    def _workspace(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, 2, 3) low and high hand bounds: ActionConfig's box about each arm's table centre."""
        ws = self.config.action
        lows, highs = [], []
        for arm in range(2):
            c = self._table_centre(arm)
            x = tuple(self.config.scene.workspace_x(arm, self.gap, u) for u in ws.workspace_x)
            lo = torch.stack((torch.minimum(*x), torch.full_like(c, ws.workspace_y[0]), torch.full_like(c, ws.workspace_z[0])), -1)
            hi = torch.stack((torch.maximum(*x), torch.full_like(c, ws.workspace_y[1]), torch.full_like(c, ws.workspace_z[1])), -1)
            lows.append(lo)
            highs.append(hi)
        return torch.stack(lows, 1), torch.stack(highs, 1)

    def _move_hands(self, delta: torch.Tensor):
        lo, hi = self._workspace()
        new = torch.maximum(torch.minimum(self.hand + self.config.hand_step * delta, hi), lo)
        self.hand_vel = (new - self.hand) / CONTROL_DT
        self.hand = new
        held = self.holder >= 0
        carried = self.hand.gather(1, self.holder.clamp(min=0).unsqueeze(-1).expand(-1, -1, 3)) + self.grip_offset
        self.block = torch.where(held.unsqueeze(-1), carried, self.block)

    def _finger_closed(self, finger: torch.Tensor) -> torch.Tensor:
        """(N, 2) closed hands after the finger actions, by the env's ``ActionConfig.finger_mode``:
        incremental (a zero action keeps the hand as it is, a full one switches it in one step, as
        the env's fingers close on a block within a step) or absolute (closed while negative)."""
        if self.config.action.finger_mode == "absolute":
            return finger < 0.0
        self.opening = (self.opening + finger).clamp(0.0, 1.0)
        return self.opening < 0.5

    def _grip(self, close: torch.Tensor):
        """Open hands drop their blocks; closed empty hands take the nearest free block in reach."""
        self.closed = close
        released = (self.holder >= 0) & ~close.gather(1, self.holder.clamp(min=0))
        self.holder = torch.where(released, torch.full_like(self.holder, -1), self.holder)
        box = torch.tensor(self.config.grasp_box, device=self.torch_device)
        for arm in range(2):
            empty = close[:, arm] & ~(self.holder == arm).any(-1)
            offset = self.block - self.hand[:, arm : arm + 1]
            free = (self.holder < 0) & (self.mask > 0)
            reach = free & (offset.abs() <= box).all(-1) & empty.unsqueeze(-1)
            dist = torch.where(reach, offset.norm(dim=-1), torch.full_like(offset[..., 0], float("inf")))
            nearest = torch.nn.functional.one_hot(dist.argmin(-1), self.max_objects).bool() & reach
            self.holder = torch.where(nearest, torch.full_like(self.holder, arm), self.holder)
            self.grip_offset = torch.where(nearest.unsqueeze(-1), offset, self.grip_offset)
        # A dropped block lands on the table below it, or falls through the gap.
        dropped = released & (self.holder < 0)
        rest = goal_resting_height(self.config.scene)
        self.block[..., 2] = torch.where(dropped, torch.full_like(self.block[..., 2], rest), self.block[..., 2])
        self._fell = (dropped & (self.block[..., 0].abs() < 0.5 * self.gap.unsqueeze(-1))).any(-1)

    def _evaluate(self, block_before: torch.Tensor):
        task = self.config.task
        reward, success = compute_reward(self.block, self.goal, self.mask, task)
        self.reward.copy_(reward)
        self.success.copy_(success)
        self.episode_step += 1
        self.episode_length.copy_(self.episode_step)
        self.success_steps = torch.where(success, self.success_steps + 1, torch.zeros_like(self.success_steps))
        # As the env (kernels.task): terminated on the steps_after_success-th step in a row at the goals.
        term = success & (self.success_steps >= task.steps_after_success)
        counted = self.max_objects if task.time_limit_per_slot else self.num_objects  # slots or blocks
        limit = self.episode_step >= task.steps_per_object * counted
        # As the env: truncate once no block moved more than idle_motion for idle_steps steps.
        moved = ((self.block - block_before).norm(dim=-1) * self.mask).amax(-1) > task.idle_motion
        self.idle_count = torch.where(moved, torch.zeros_like(self.idle_count), self.idle_count + 1)
        idle = self.idle_count >= task.idle_steps
        trunc = ~term & (limit | self._fell | idle)
        self.terminated.copy_(term)
        self.truncated.copy_(trunc)
        reason = torch.full_like(self.end_reason, END_RUNNING)
        reason = torch.where(trunc & idle, torch.full_like(reason, END_IDLE), reason)
        reason = torch.where(trunc & limit, torch.full_like(reason, END_TIME_LIMIT), reason)
        reason = torch.where(trunc & self._fell, torch.full_like(reason, END_FELL), reason)
        self.end_reason.copy_(torch.where(term, torch.full_like(reason, END_SUCCESS), reason))

    def _count_episodes(self, done: torch.Tensor):
        n = self.num_objects.long().clamp(max=self.max_objects)
        h = self.num_handovers.long().clamp(max=self.max_objects)
        values = torch.stack((self.success.float(), torch.ones_like(self.reward)), -1) * done.unsqueeze(-1)
        for stats in (self.episode_stats, self.curriculum_stats):
            stats.index_put_((n, h), values, accumulate=True)

    def _reset_worlds(self, done: torch.Tensor):
        cfg, g, dev = self.config, self.generator, self.torch_device
        n, k, m = self.num_envs, self.max_objects, cfg.num_objects
        active = (torch.arange(k, device=dev) < m).expand(n, k)
        start_table = torch.randint(0, 2, (n, k), generator=g, device=dev)
        opposite = torch.rand(n, k, generator=g, device=dev) < cfg.opposite_goal_prob
        goal_table = torch.where(opposite, 1 - start_table, start_table)
        ox, oy = cfg.task.object_region
        u = torch.rand(n, k, 2, generator=g, device=dev)
        centre = torch.where(start_table == 0, self._table_centre(0).unsqueeze(-1), self._table_centre(1).unsqueeze(-1))
        block = torch.stack((centre + ox * (u[..., 0] - 0.5), oy * (u[..., 1] - 0.5),
                             torch.full_like(centre, goal_resting_height(cfg.scene))), -1)
        goal = sample_goals(goal_table, self.gap, cfg.task, cfg.scene, generator=g)
        hand_noise = cfg.hand_noise * (2 * torch.rand(n, 2, 2, generator=g, device=dev) - 1)
        hand = torch.stack([torch.stack((self._table_centre(a) + hand_noise[:, a, 0], hand_noise[:, a, 1],
                                         torch.full_like(self.gap, 0.22)), -1) for a in range(2)], 1)
        # As the env (TaskConfig.start_in_hand_prob): block 0 may start closed in its table's hand.
        in_hand = torch.rand(n, generator=g, device=dev) < cfg.task.start_in_hand_prob
        first_arm = start_table[:, 0]
        block[:, 0] = torch.where(in_hand.unsqueeze(-1), hand[torch.arange(n, device=dev), first_arm], block[:, 0])
        holder = torch.full_like(self.holder, -1)
        holder[:, 0] = torch.where(in_hand, first_arm, -1)
        closed = torch.nn.functional.one_hot(first_arm, 2).bool() & in_hand.unsqueeze(-1)
        d, d3 = done.unsqueeze(-1), done.view(n, 1, 1)
        self.mask = torch.where(d, active.float(), self.mask)
        self.block = torch.where(d3, block * active.unsqueeze(-1), self.block)
        self.goal = torch.where(d3, goal * active.unsqueeze(-1), self.goal)
        self.hand = torch.where(d3, hand, self.hand)
        self.hand_vel = torch.where(d3, torch.zeros_like(self.hand_vel), self.hand_vel)
        self.closed = torch.where(d, closed, self.closed)
        self.opening = torch.where(d, (~closed).float(), self.opening)
        self.holder = torch.where(d, holder, self.holder)
        self.grip_offset = torch.where(d3, torch.zeros_like(self.grip_offset), self.grip_offset)
        handovers = ((goal_table != start_table) & active).sum(-1).to(torch.int32)
        self.num_handovers.copy_(torch.where(done, handovers, self.num_handovers))
        zero = torch.zeros_like(self.episode_step)
        self.episode_step = torch.where(done, zero, self.episode_step)
        self.success_steps = torch.where(done, zero, self.success_steps)
        self.idle_count = torch.where(done, zero, self.idle_count)

    # --- observations ---------------------------------------------------------------
    def _empty_obs(self) -> Observation:
        n, k, dev = self.num_envs, self.max_objects, self.torch_device
        z = lambda *shape: torch.zeros(*shape, device=dev)  # noqa: E731
        return Observation(policy=z(n, spaces.policy_dim(k)), robot=z(n, 2, spaces.ARM_STATE_DIM),
                           objects=z(n, k, spaces.OBJECT_DIM), desired_goal=z(n, k, 3), achieved_goal=z(n, k, 3),
                           object_mask=z(n, k), tokens=z(n, k, spaces.TOKEN_DIM))

    def _write_obs(self, obs: Observation):
        holding = torch.stack([(self.holder == a).any(-1) for a in range(2)], -1)
        # Pads apart when open (8 cm), on the block when holding one (4 cm), shut otherwise.
        width = torch.where(self.closed, torch.where(holding, 0.04, 0.0), 0.08)
        robot = torch.cat((self.hand, self.hand_vel, width.unsqueeze(-1)), -1)
        quat = torch.zeros(self.num_envs, self.max_objects, 4, device=self.torch_device)
        quat[..., 3] = 1.0
        m = self.mask.unsqueeze(-1)
        objects = torch.cat((self.block, quat), -1) * m
        obs.robot.copy_(robot)
        obs.objects.copy_(objects)
        obs.achieved_goal.copy_(self.block * m)
        obs.desired_goal.copy_(self.goal * m)
        obs.object_mask.copy_(self.mask)
        flat = robot.flatten(1)
        obs.tokens.copy_(torch.cat((flat.unsqueeze(1).expand(-1, self.max_objects, -1), objects, self.goal * m), -1))
        obs.policy.copy_(torch.cat((flat, objects.flatten(1), (self.goal * m).flatten(1)), -1))


def scripted_actions(obs: Observation, config: ToyConfig) -> torch.Tensor:
    """A hand-written solver of the toy task, driven by the observation only: (N, 8) actions.

    Per world it works on the first active block that is not at its goal: the arm of the block's
    table picks it (by its centre for a local goal, by the end away from the gap for a handover),
    carries it to its goal and opens, or to the gap, where the other arm closes on the end that
    sticks out and the giver opens once the taker is closed. It proves the toy task solvable
    (``tests/test_train_toy.py``) and is no part of the learner.
    """
    n, k = obs.object_mask.shape
    dev = obs.object_mask.device
    hand, width = obs.robot[..., spaces.TCP_POS], obs.robot[..., spaces.FINGER_WIDTH]
    block, goal, mask = obs.achieved_goal, obs.desired_goal, obs.object_mask
    far = (torch.linalg.vector_norm(block - goal, dim=-1) > 0.5 * config.task.success_distance) & (mask > 0.5)
    slot = torch.where(far.any(-1), far.float().argmax(-1), torch.zeros(n, dtype=torch.long, device=dev))
    rows = torch.arange(n, device=dev)
    b, g = block[rows, slot], goal[rows, slot]
    box = torch.tensor(config.grasp_box, device=dev)
    rest = goal_resting_height(config.scene)
    # Which hand holds the block: closed on it (width 0.04 means holding; the toy's finger rule).
    in_box = ((b.unsqueeze(1) - hand).abs() <= box).all(-1)  # (N, 2)
    holding = (width - 0.04).abs() < 1e-4
    held_by = torch.where(holding[:, 0] & in_box[:, 0], 0, torch.where(holding[:, 1] & in_box[:, 1], 1, -1))
    own = (b[:, 0] > 0).long()  # arm of the table under the block (arm 0 at negative x)
    goal_arm = (g[:, 0] > 0).long()
    towards_gap = torch.tensor([1.0, -1.0], device=dev)
    target = hand.clone()
    close = torch.zeros(n, 2, dtype=torch.bool, device=dev)
    lift = 0.08
    for arm in range(2):
        t = target[:, arm]
        sgn = towards_gap[arm]
        mine_free = (held_by < 0) & (own == arm)
        # Pick: above the grasp point, then down onto it; close once there.
        grip_x = torch.where(goal_arm == arm, b[:, 0], b[:, 0] - sgn * 0.9 * box[0])
        grasp = torch.stack((grip_x, b[:, 1], b[:, 2]), -1)
        near = ((hand[:, arm] - grasp).abs() <= 0.01).all(-1)
        above = ((hand[:, arm, :2] - grasp[:, :2]).abs() <= 0.01).all(-1)
        pick_target = torch.where(above.unsqueeze(-1), grasp, torch.cat((grasp[:, :2], torch.full_like(grasp[:, 2:], rest + lift)), -1))
        t = torch.where(mine_free.unsqueeze(-1), pick_target, t)
        close[:, arm] |= mine_free & near
        # Carry: a held block goes to its goal (own table) or to the gap (other table).
        mine_held = held_by == arm
        offset = b - hand[:, arm]
        place = g - offset
        place = torch.stack((place[:, 0], place[:, 1], torch.full_like(place[:, 0], rest + 0.01) - offset[:, 2]), -1)
        at_place = ((b[:, :2] - g[:, :2]).abs() <= 0.01).all(-1)
        handover = torch.stack((torch.zeros_like(b[:, 0]), torch.zeros_like(b[:, 0]), torch.full_like(b[:, 0], rest + lift)), -1)
        carry_target = torch.where((goal_arm == arm).unsqueeze(-1), place, handover)
        t = torch.where(mine_held.unsqueeze(-1), carry_target, t)
        other = 1 - arm
        taker_ready = (width[:, other] < 1e-4) & in_box[:, other]
        release = (goal_arm == arm) & at_place | (goal_arm != arm) & taker_ready
        close[:, arm] |= mine_held & ~release
        # Take: the other arm meets a block held for a handover to it and closes when in reach.
        giver_holds = (held_by == other) & (goal_arm == arm)
        meet = torch.stack((b[:, 0] - sgn * 0.5 * box[0], b[:, 1], b[:, 2]), -1)
        t = torch.where(giver_holds.unsqueeze(-1), meet, t)
        close[:, arm] |= giver_holds & in_box[:, arm]
        # Idle arms wait above their table, clear of the block.
        idle = ~mine_free & ~mine_held & ~giver_holds
        wait = torch.stack((config.scene.region_centre_x(arm, obs.robot.new_tensor(config.table_gap)).expand(n),
                            torch.zeros_like(b[:, 0]), torch.full_like(b[:, 0], 0.2)), -1)
        t = torch.where(idle.unsqueeze(-1), wait, t)
        target[:, arm] = t
    delta = ((target - hand) / config.hand_step).clamp(-1.0, 1.0)
    finger = torch.where(close, -1.0, 1.0).unsqueeze(-1)
    return torch.cat((delta, finger), -1).flatten(1)


def make_toy_env(num_envs: int, device: str = "cpu", config: ToyConfig | None = None) -> ToyEnv:
    return ToyEnv(num_envs, device, config)


if __name__ == "__main__":
    env = make_toy_env(4096)
    env.reset()
    start = time.perf_counter()
    for _ in range(100):
        env.step(2 * torch.rand(env.num_envs, 8) - 1)
    print(f"{100 * env.num_envs / (time.perf_counter() - start):,.0f} world-steps/s with random actions")
