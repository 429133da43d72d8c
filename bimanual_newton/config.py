"""Configuration of the task environment: frozen dataclasses, one per concern.

Every default is the paper's or its reference code's (the authors' ``envs/franka_cube.py``; README,
"Reference task vs ours") unless the field says otherwise. Units: metres, seconds, radians. ``EnvConfig.from_dict`` and
``EnvConfig.from_yaml`` fill the tree from plain data and reject unknown keys by name.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from scenes.config import TABLE_GAP, SceneConfig


def _check_range(owner: str, name: str, value: float, lo: float, hi: float):
    if not lo <= value <= hi:
        raise ValueError(f"{owner}.{name} must be in [{lo}, {hi}], got {value}")


def _check_box(owner: str, config):
    """``config``'s TCP box ``workspace_x/y/z``: each (low, high) with low < high."""
    for name in ("workspace_x", "workspace_y", "workspace_z"):
        lo, hi = getattr(config, name)
        if not lo < hi:
            raise ValueError(f"{owner}.{name} must be (low, high) with low < high, got {(lo, hi)}")


@dataclass(frozen=True)
class SimConfig:
    """Physics settings. Times in seconds."""

    dt: float = 0.005
    """Physics substep."""
    substeps: int = 20
    """Substeps per control step (0.1 s = the paper's 10 Hz policy with the defaults)."""
    solver_iterations: int = 6
    """Newton-solver iteration cap per substep. Under motion the slowest of all worlds sets every
    substep's count; 6 instead of 20: a faster env step, the scripted expert as good (benchmarks/RESULTS.md)."""
    ls_iterations: int = 20
    """Line-search iterations of the solver per solver iteration."""
    tolerance: float = 1e-8
    """Solver stops when the relative cost improvement or gradient falls below this (MuJoCo's default)."""
    ls_tolerance: float = 0.01
    """Line-search stopping tolerance (MuJoCo's default)."""
    cone: str = "elliptic"
    """Friction cone, "elliptic" (grasp-stable) or "pyramidal" (cheaper)."""
    impratio: float = 10.0
    """Frictional-to-normal impedance ratio; higher keeps grasped blocks from creeping."""
    box_collider: str = "primitive"
    """Box-box pairs (blocks, tables, finger pads): "primitive" (MuJoCo's box-box routine, much
    cheaper on the GPU than the general one: benchmarks/RESULTS.md) or "ccd" (MuJoCo's native convex CCD, fewer points)."""
    contacts_per_world: int = 160
    """MuJoCo contact capacity per world (nconmax)."""
    constraints_per_world: int = 720
    """MuJoCo constraint-row capacity per world (njmax)."""
    use_cuda_graph: bool = True
    """Capture the control step's substep loop in a CUDA graph (CUDA devices only)."""

    def __post_init__(self):
        if not 0.0 < self.dt <= 0.02:
            raise ValueError(f"SimConfig.dt must be in (0, 0.02] s, got {self.dt}")
        if self.substeps < 2 or self.substeps % 2:
            raise ValueError(
                f"SimConfig.substeps must be even and >= 2 (the double-buffered state must end where it "
                f"started for graph replays), got {self.substeps}"
            )
        if self.box_collider not in ("primitive", "ccd"):
            raise ValueError(f"SimConfig.box_collider must be 'primitive' or 'ccd', got {self.box_collider!r}")
        if self.cone not in ("elliptic", "pyramidal"):
            raise ValueError(f"SimConfig.cone must be 'elliptic' or 'pyramidal', got {self.cone!r}")
        for name in ("solver_iterations", "ls_iterations", "contacts_per_world", "constraints_per_world"):
            if getattr(self, name) < 1:
                raise ValueError(f"SimConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("tolerance", "ls_tolerance"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ValueError(f"SimConfig.{name} must be in (0, 1), got {getattr(self, name)}")
        if self.impratio < 1.0:
            raise ValueError(f"SimConfig.impratio must be >= 1, got {self.impratio}")

    @property
    def control_dt(self) -> float:
        return self.dt * self.substeps


@dataclass(frozen=True)
class IKConfig:
    damping: float = 0.05
    """DLS damping lambda (paper's reference code: 0.05)."""
    iterations: int = 4
    """DLS steps per control step, each from the previous estimate."""
    joint_speed_fraction: float | None = None
    """Share of the datasheet joint speeds one control step's joint step may use; None: 1.0 with the
    "step" arm drive, 0.85 with "ramp" (``PandaConfig.arm_drive``), whose joints overshoot the ramp
    speed by up to ~15 % while catching up (peak 0.88 of the limits at 0.85, ``benchmarks.step_response``)."""

    def __post_init__(self):
        if self.damping <= 0.0:
            raise ValueError(f"IKConfig.damping must be > 0, got {self.damping}")
        if not 1 <= self.iterations <= 32:
            raise ValueError(f"IKConfig.iterations must be in [1, 32], got {self.iterations}")
        if self.joint_speed_fraction is not None and not 0.0 < self.joint_speed_fraction <= 1.0:
            raise ValueError(f"IKConfig.joint_speed_fraction must be in (0, 1], got {self.joint_speed_fraction}")

    def speed_fraction(self, arm_drive: str) -> float:
        """``joint_speed_fraction`` or the arm drive's default."""
        if self.joint_speed_fraction is not None:
            return self.joint_speed_fraction
        return 0.85 if arm_drive == "ramp" else 1.0


FINGER_MODES = ("incremental", "absolute")
"""``ActionConfig.finger_mode`` names, in the order of ``kernels.actions`` FINGER_* codes."""


@dataclass(frozen=True)
class ActionConfig:
    """How a policy action in [-1, 1]^4 per arm becomes a TCP target and a finger command."""

    max_tcp_speed: float = 2.0
    """TCP displacement per control step = action * max_tcp_speed * control period (0.2 m at 10 Hz)."""
    target_filter: float = 1.0
    """Low-pass weight of the new TCP target across control steps: w * new + (1 - w) * previous.
    1 (reference): every step's target is re-issued from the measured TCP, with no memory, so a
    full action asks for the whole 0.2 m; inside the step the joint drive smooths the motion.
    Below 1 a first full action asks for less (0.5: 0.10 m)."""
    finger_mode: str = "incremental"
    """``"incremental"`` (reference): the finger action moves the finger target by
    ``finger_step`` per unit action and step, so a zero action holds what the hand holds.
    ``"absolute"`` (the differentiable rollout's): action -1 .. 1 maps to a
    closed .. fully open finger target, so a zero action means a 4 cm opening."""
    finger_step: float = 0.01
    """Incremental mode: finger target change per control step at a full action [m per finger]."""
    finger_lead: float = 0.01
    """Incremental mode: the finger target stays within this of the measured finger coordinate
    before the step is added [m]. A closed hand then keeps squeezing (about ke * lead) while the
    action is zero, and opens within a step of being told to: no hidden wind-up the policy cannot see."""
    workspace_x: tuple[float, float] = (-0.33, 0.33)
    """TCP range across the gap, from the own region centre (``SceneConfig.region_centre_x``),
    positive towards the gap; the reference's +-0.33 m lets the hands meet 4 cm apart over the gap."""
    workspace_y: tuple[float, float] = (-0.2, 0.2)
    """TCP range along the tables, from the region centre (y = 0)."""
    workspace_z: tuple[float, float] = (0.02, 0.32)
    """TCP height range above the table top."""
    substep_ik: bool = False
    """Reference smoothing: inside each control step the TCP target moves from the hand towards the
    step's command by ``substep_smoothing`` of the rest every physics substep, with an IK solve per
    substep from the current joints (each solve's joint step capped as the control step's): the arm
    tracks faster for 20x the IK solves (measured in ``tests/test_substep_ik.py``). Off: one IK per
    control step and the joint drive smooths. Step arm drive only."""
    substep_smoothing: float = 0.4
    """With ``substep_ik``: the share of the remaining way the target moves per substep (reference 0.4:
    99 % of the command after 9 substeps)."""
    ramp_brake_decel: float = 3.0
    """Ramp arm drive only: a TCP moving towards a workspace bound at speed v gets its target no
    closer to the bound than v^2 / (2 x this) [m/s^2], as the joint profile carries its speed into
    the next step; the step drive stops within a step and needs none."""

    def __post_init__(self):
        _check_range("ActionConfig", "max_tcp_speed", self.max_tcp_speed, 1e-3, 10.0)
        _check_range("ActionConfig", "target_filter", self.target_filter, 1e-3, 1.0)
        if self.finger_mode not in FINGER_MODES:
            raise ValueError(f"ActionConfig.finger_mode must be one of {FINGER_MODES}, got {self.finger_mode!r}")
        _check_range("ActionConfig", "finger_step", self.finger_step, 1e-4, 0.04)
        _check_range("ActionConfig", "finger_lead", self.finger_lead, 0.0, 0.04)
        _check_range("ActionConfig", "ramp_brake_decel", self.ramp_brake_decel, 0.1, 100.0)
        _check_range("ActionConfig", "substep_smoothing", self.substep_smoothing, 1e-3, 1.0)
        _check_box("ActionConfig", self)


@dataclass(frozen=True)
class TaskConfig:
    """Episodes: objects, goals, reward, termination."""

    success_distance: float = 0.05
    """d_eps: an object is at its goal when closer than this."""
    steps_per_object: int = 100
    """Time limit = steps_per_object * number of active objects (control steps); see ``time_limit_per_slot``."""
    time_limit_per_slot: bool = False
    """True: the time limit is steps_per_object * object slots (``SceneConfig.max_objects``), the
    reference's (800 steps even for 2 blocks); compare episode lengths with the paper's this way.
    False (ours): per block in play, as long as the task needs."""
    steps_after_success: int = 5
    """The episode ends (terminated) on the steps_after_success-th consecutive step with every object at
    its goal (reference extra_steps 5: at the goal from step t, it ends on step t + 4); 0 and 1 end it on
    the first."""
    idle_steps: int = 25
    """Truncate once every block has been idle for more than this many control steps: it moved
    less than ``idle_motion`` in each and was not at its goal (reference max_ag_unmoved_steps)."""
    idle_motion: float = 0.002
    """A block that moved less than this in a control step is idle [m] (``idle_steps``)."""
    early_end_start: int = 30
    """No idle, fallen-block or pad-on-table end before this control step (reference
    early_termin_step): an untouched world ends at step 30, not at 26."""
    fall_height: float = 0.05
    """An object this far below the table top has fallen off (episode truncated)."""
    table_contact_height: float = 0.005
    """A finger pad's lowest point this close to its table top counts as hitting the table."""
    object_region: tuple[float, float] = (0.4, 0.3)
    """Initial block centres: (x, y) extent of a region on each table, centred on the table's region
    centre (``SceneConfig.region_centre_x``); reference code 0.4 x 0.3 m."""
    table_edge_margin: float = 0.03
    """Block and goal regions are cut to keep their points this far inside the table's inner edge
    (``SceneConfig.region_cut``): at wide gaps the fixed regions reach past it, and a block
    centred past the edge would fall into the gap."""
    goal_region: tuple[float, float, float] = (0.4, 0.3, 0.2)
    """Goal box per table (x, y, height above the resting height), centred like ``object_region``."""
    goal_spacing: tuple[float, float] = (0.24, 0.08)
    """(sx, sy): a goal is redrawn unless, for every other goal on its table, |dx| > sx or |dy| > sy
    (reference code: 0.24, 0.08 m; with the 20 cm block along x, resting goal blocks never touch)."""
    object_spacing: tuple[float, float] = (0.24, 0.08)
    """(sx, sy) of the same rule for the initial blocks of one table (their yaw is 0 or pi, as the reference's)."""
    placement_tries: int = 100
    """Uniform candidates drawn per goal (and per initial block) before the placement of its table
    restarts; see ``placement_restarts``."""
    placement_restarts: int = 8
    """When no candidate of ``placement_tries`` satisfies the spacing rule, redraw all positions of
    that table so far (up to this many times), then try the other table (a start table or goal table
    that changes this way changes the handover count), and only then keep the best candidate
    (the largest min over neighbours of max(|dx| / sx, |dy| / sy)), counted in
    ``EpisodeSampling.placement_fallbacks``. Never needed at 8 blocks with the defaults in tests."""
    air_goal_prob: float = 0.5
    """Chance of air goals (reference): an episode with no handover goal, no table holding 2+ goals and
    at most ``air_goal_max_objects`` blocks lifts its goals (one per table) into the air."""
    air_goal_max_objects: int = 2
    """Episodes with more blocks than this get no air goal (reference 2)."""
    base_position_noise: float = 0.02
    """Robot base offset (forward, left) per episode, uniform in +-this."""
    base_yaw_noise: float = 0.05
    """Robot base yaw per episode, uniform in +-this."""
    start_in_hand_prob: float = 0.2
    """Chance that block 0 starts held in the closed gripper of a random arm, whatever its goal table
    (reference code: 0.2)."""
    start_second_in_hand_prob: float = 0.5
    """In an in-hand episode with 2+ blocks, the chance that block 1 starts in the other hand (reference: 0.5)."""
    start_grasp_offset: float = 0.35
    """A held block's centre starts U(+-this * block length) from the TCP along the block (reference: 0.35)."""
    start_pose: str = "random"
    """Arm joint angles at the start of an episode: ``"random"`` (reference) one row per arm of a set
    of reachable configurations solved at start-up (``bimanual_newton.episodes.start_poses``);
    ``"ready"``: always ``scenes.scene.READY_Q``."""
    start_pose_count: int = 256
    """Candidate TCP targets of the ``"random"`` set (the unconverged ones are dropped)."""
    start_tcp_region: tuple[float, float] = (0.4, 0.3)
    """(x, y) extent of the start TCP targets, centred on the region centre, like ``object_region``
    (so the two hands start at least 0.3 m apart)."""
    start_tcp_height: tuple[float, float] = (0.02, 0.20)
    """Start TCP height range above the table top (reference: 0.02-0.20 m). Low hands may meet the
    blocks: see ``start_pose_tries``."""
    start_pose_tries: int = 16
    """Start-pose rows drawn per arm until its hand (and the block it holds) keeps ``start_clearance``
    from the blocks on the tables, the table top and the other hand; else the highest try is kept
    (counted in ``EpisodeSampling.placement_fallbacks``)."""
    start_clearance: float = 0.005
    """Gap kept at the start between a hand or held block and the blocks, the table and the other hand."""
    hide_partner_arm: bool = False
    """Zero arm 1's state in every observation (a robot-only deployment view). For learning the
    human-robot mode (paper Sec. IV-D) use the learner's ``NetworkConfig.hide_partner``: it masks
    the partner after the mirror map, where this masks arm 1 before it (the shared actor's
    mirrored pass would see its own arm zeroed)."""

    def __post_init__(self):
        _check_range("TaskConfig", "success_distance", self.success_distance, 1e-3, 0.5)
        if self.steps_per_object < 1:
            raise ValueError(f"TaskConfig.steps_per_object must be >= 1, got {self.steps_per_object}")
        if self.steps_after_success < 0 or self.idle_steps < 1 or self.early_end_start < 0:
            raise ValueError(f"TaskConfig.steps_after_success >= 0, idle_steps >= 1 and early_end_start >= 0, got "
                             f"{self.steps_after_success}, {self.idle_steps}, {self.early_end_start}")
        _check_range("TaskConfig", "table_edge_margin", self.table_edge_margin, 0.0, 0.2)
        for name in ("air_goal_prob", "start_in_hand_prob", "start_second_in_hand_prob"):
            _check_range("TaskConfig", name, getattr(self, name), 0.0, 1.0)
        for name in ("object_region", "goal_region"):
            if any(v <= 0.0 for v in getattr(self, name)):
                raise ValueError(f"TaskConfig.{name} must be positive, got {getattr(self, name)}")
        for name in ("goal_spacing", "object_spacing"):
            sx, sy = getattr(self, name)
            if not (0.0 < sx <= 1.0 and 0.0 < sy <= 1.0):
                raise ValueError(f"TaskConfig.{name} must be (sx, sy) in (0, 1] m, got {getattr(self, name)}")
        if not 1 <= self.placement_tries <= 10000:
            raise ValueError(f"TaskConfig.placement_tries must be in [1, 10000], got {self.placement_tries}")
        if not 0 <= self.placement_restarts <= 1000:
            raise ValueError(f"TaskConfig.placement_restarts must be in [0, 1000], got {self.placement_restarts}")
        if self.start_pose not in ("random", "ready"):
            raise ValueError(f"TaskConfig.start_pose must be 'random' or 'ready', got {self.start_pose!r}")
        if not 1 <= self.start_pose_count <= 65536:
            raise ValueError(f"TaskConfig.start_pose_count must be in [1, 65536], got {self.start_pose_count}")
        lo, hi = self.start_tcp_height
        if not 0.0 < lo <= hi <= 1.0 or any(v <= 0.0 for v in self.start_tcp_region):
            raise ValueError(f"TaskConfig.start_tcp_height must be 0 < low <= high <= 1 and start_tcp_region positive, "
                             f"got {self.start_tcp_height}, {self.start_tcp_region}")
        _check_range("TaskConfig", "start_grasp_offset", self.start_grasp_offset, 0.0, 0.5)
        _check_range("TaskConfig", "start_clearance", self.start_clearance, 0.0, 0.1)
        if not 1 <= self.start_pose_tries <= 1000:
            raise ValueError(f"TaskConfig.start_pose_tries must be in [1, 1000], got {self.start_pose_tries}")
        if not 0 <= self.air_goal_max_objects <= 16:
            raise ValueError(f"TaskConfig.air_goal_max_objects must be in [0, 16], got {self.air_goal_max_objects}")


OBJECTS_RULES = ("capped", "reference")
"""``CurriculumConfig.objects_rule`` names, in the order of ``kernels.curriculum`` OBJECTS_* codes."""
GAP_RULES = ("nho", "2ho")
"""``CurriculumConfig.gap_rule`` names, in the order of ``kernels.curriculum`` GAP_* codes."""


@dataclass(frozen=True)
class CurriculumConfig:
    """Curricula on table gap, opposite-goal probability and object count (advance on success).

    ``mode="fixed"`` holds the initial values (ablations, demos, evaluations; :meth:`fixed`);
    ``"success"`` applies the rules. The rules decide on cohorts of episodes (``kernels.curriculum``):
    a window opens after each decision and admits the episodes begun in it for at least
    ``cohort_steps`` env steps and ``cohort_episodes`` episodes; once all of them have ended, at
    most one rule fires (opposite, gap, count) and the next window opens.
    """

    mode: str = "success"
    """``success``: the rules advance the curricula; ``fixed``: the initial values are held."""
    gap_initial: float = TABLE_GAP
    """Table gap every episode starts from [m] (``scenes.config.TABLE_GAP``, the one default)."""
    gap_final: float = 0.30
    """Largest table gap the curriculum reaches [m]."""
    gap_step: float = 0.05
    """Table-gap increment each time its rule fires [m]."""
    gap_threshold: float = 0.3
    """Advance the gap when handover success at the current count exceeds this: below 2 blocks the
    1-block, 1-handover bin (the reference's 1ho stage); from 2 blocks as ``gap_rule`` says."""
    gap_rule: str = "nho"
    """The gap rule's statistic from 2 blocks on: ``"nho"`` the 2-block, 1-handover bin (the reference's
    multi-block stage, and the paper's "2-object 1-handover success"); ``"2ho"`` every 2-block episode
    with a handover (the reference's 2ho stage)."""
    opposite_initial: float = 0.2
    """Probability that a block's goal is on the other table, at the start."""
    opposite_final: float = 0.8
    """Largest opposite-goal probability the curriculum reaches."""
    opposite_step: float = 0.3
    """Opposite-goal probability increment each time its rule fires."""
    opposite_threshold: float = 0.7
    """Raise the opposite-goal probability when 1-object local (0-handover) success exceeds this."""
    objects_initial: float = 1.0
    """Object count at the start (a fractional count is the chance of one more block)."""
    objects_final: float = 8.0
    """Largest object count the curriculum reaches."""
    objects_first_step: float = 0.1
    """Object count step from 1 to 2. The object-count rule (reference configs os_gap_num, num_28; the
    fractional count is the chance of one more block): below 2 objects, += ``objects_first_step``
    (up to 2) when 1-object, 1-handover success > ``objects_first_threshold``; from 2 on,
    += ``objects_step`` when the mean success over the handover counts at n = floor(count) blocks
    > ``objects_threshold`` (at 2.501 the 2-block success decides; the step is 0.501 so that two steps
    make a whole block). The mean is over the per-handover-count success rates of the bins
    (n, h <= ``objects_max_handovers``), weighted by ``objects_rule``; those bins together need
    ``min_episodes``."""
    objects_first_threshold: float = 0.9
    """1 -> 2 advances when 1-object, 1-handover success exceeds this."""
    objects_step: float = 0.501
    """Object count step from 2 on."""
    objects_threshold: float = 0.7
    """Add objects (from 2 on) when the mean success at the current count exceeds this."""
    objects_rule: str = "capped"
    """How the handover bins weigh in the count rule's mean. ``"capped"`` (ours): a bin weighs as its
    episodes, at most ``objects_bin_episodes``; the frequent bins weigh alike (local and handover tasks
    as one), a rare one as the few episodes it holds, an empty one not at all. ``"reference"``: every bin
    alike, an empty one as rate 0; at opposite-goal 0.8 the 0-handover bin stays (nearly) empty from 6
    blocks on (P = 0.2^n), so with ``objects_max_handovers=2`` (the reference's) even a perfect policy
    waits for a rare draw there (README, "Reference task vs ours")."""
    objects_bin_episodes: int = 20
    """``objects_rule="capped"``: a handover bin's weight is its episode count up to this."""
    objects_max_handovers: int | None = None
    """Handover counts 0..this (at most n) enter the mean at the current count n; None: every count.
    The reference's: 2 (with ``objects_rule="reference"``)."""
    objects_next_min_episodes: int = 20
    """At a fractional count n + f: the count rule waits for a cohort with this many (n + 1)-block
    episodes (the window stays open for them, up to ``cohort_max_steps``); 0: no such gate (the
    reference's: the count rises on the smaller count's success alone)."""
    objects_next_threshold: float = 0.7
    """At a fractional count n + f: the count rises only while the (n + 1)-block mean success exceeds
    this x f (at 1.1: 0.07, at 1.9: 0.63, near the 0.7 that the next whole count must pass)."""
    min_episodes: int = 50
    """Episodes a rule's statistic (its bin in one cohort) needs before it may fire."""
    cohort_steps: int = 10
    """Env steps a window admits new episodes, at least."""
    cohort_episodes: int = 200
    """Episodes at floor(count) blocks a cohort admits, at least (summed over ranks): with fewer worlds than
    ``cohort_episodes`` / ``cohort_steps`` episode ends per step the window stays open longer."""
    cohort_max_steps: int = 200
    """A window closes after this many steps even without ``objects_next_min_episodes``."""
    gap_jitter: float = 0.01
    """Each world's gap = curriculum gap + U(0, gap_jitter), capped at ``gap_final`` (the reference
    caps it at its final gap: at the curriculum's end every world has the final gap)."""

    def __post_init__(self):
        if self.mode not in ("success", "fixed"):
            raise ValueError(f"CurriculumConfig.mode must be 'success' or 'fixed', got {self.mode!r}")
        _check_range("CurriculumConfig", "gap_initial", self.gap_initial, 0.0, 1.0)
        _check_range("CurriculumConfig", "gap_final", self.gap_final, self.gap_initial, 1.0)
        _check_range("CurriculumConfig", "opposite_initial", self.opposite_initial, 0.0, 1.0)
        _check_range("CurriculumConfig", "opposite_final", self.opposite_final, self.opposite_initial, 1.0)
        _check_range("CurriculumConfig", "objects_initial", self.objects_initial, 1.0, 16.0)
        _check_range("CurriculumConfig", "objects_final", self.objects_final, self.objects_initial, 16.0)
        if self.objects_max_handovers is not None and not 0 <= self.objects_max_handovers <= 16:
            raise ValueError(f"CurriculumConfig.objects_max_handovers must be None or in [0, 16], got "
                             f"{self.objects_max_handovers}")
        if self.objects_rule not in OBJECTS_RULES:
            raise ValueError(f"CurriculumConfig.objects_rule must be one of {OBJECTS_RULES}, got {self.objects_rule!r}")
        if not 1 <= self.objects_bin_episodes <= 100000:
            raise ValueError(f"CurriculumConfig.objects_bin_episodes must be in [1, 100000], got {self.objects_bin_episodes}")
        for name in ("gap_step", "opposite_step", "objects_step", "objects_first_step"):
            _check_range("CurriculumConfig", name, getattr(self, name), 1e-6, 16.0)
        for name in ("gap_threshold", "opposite_threshold", "objects_threshold", "objects_first_threshold"):
            _check_range("CurriculumConfig", name, getattr(self, name), 0.0, 1.0)
        if self.gap_rule not in GAP_RULES:
            raise ValueError(f"CurriculumConfig.gap_rule must be one of {GAP_RULES}, got {self.gap_rule!r}")
        _check_range("CurriculumConfig", "objects_next_threshold", self.objects_next_threshold, 0.0, 1.0)
        for name in ("min_episodes", "cohort_steps", "cohort_episodes", "cohort_max_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"CurriculumConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.objects_next_min_episodes < 0:
            raise ValueError(f"CurriculumConfig.objects_next_min_episodes must be >= 0, got "
                             f"{self.objects_next_min_episodes}")
        if self.cohort_max_steps < self.cohort_steps:
            raise ValueError(f"CurriculumConfig.cohort_max_steps ({self.cohort_max_steps}) must be >= cohort_steps "
                             f"({self.cohort_steps})")
        _check_range("CurriculumConfig", "gap_jitter", self.gap_jitter, 0.0, 1.0)

    @classmethod
    def fixed(cls, gap: float, objects: int, opposite: float, **fields) -> CurriculumConfig:
        """A fixed curriculum (``mode="fixed"``) at ``gap`` [m], ``objects`` blocks and opposite-goal
        probability ``opposite``. Each final value is the default's or the held value if larger, so
        the time limit (``steps_per_object * objects_final``) and the block spacing (over the gaps up to
        ``gap_final``) stay those of a default run; ``fields`` set any field (a final included)."""
        d = cls()
        held = dict(mode="fixed", gap_initial=gap, gap_final=max(gap, d.gap_final),
                    opposite_initial=opposite, opposite_final=max(opposite, d.opposite_final),
                    objects_initial=float(objects), objects_final=max(float(objects), d.objects_final))
        return cls(**{**held, **fields})


@dataclass(frozen=True)
class SafetyConfig:
    """Constraints for fine-tuning a trained policy towards a real cell (paper Sec. IV-D): a
    tighter TCP box and a cost for fingers pressing down on blocks or the table. Off by default."""

    enabled: bool = False
    """On: the box below bounds ``ActionConfig``'s workspace and every step pays the force cost."""
    finger_force_limit: float = 10.0
    """[N] upward contact force on one finger (it pushes down into something) allowed for free;
    a held block's weight pulls the fingers down and costs nothing."""
    force_penalty: float = 0.02
    """Reward lost per N above the limit, summed over the four fingers (the task reward is -1 .. 0)."""
    max_penalty: float = 1.0
    """Cap of one step's force cost."""
    workspace_x: tuple[float, float] = (-0.33, 0.33)
    """Safe TCP range across the gap (as ``ActionConfig.workspace_x``); the two boxes intersect."""
    workspace_y: tuple[float, float] = (-0.18, 0.18)
    """Safe TCP range along the tables (as ``ActionConfig.workspace_y``)."""
    workspace_z: tuple[float, float] = (0.02, 0.25)
    """Safe TCP height above the table top (as ``ActionConfig.workspace_z``)."""

    def __post_init__(self):
        _check_range("SafetyConfig", "finger_force_limit", self.finger_force_limit, 0.0, 1000.0)
        _check_range("SafetyConfig", "force_penalty", self.force_penalty, 0.0, 10.0)
        _check_range("SafetyConfig", "max_penalty", self.max_penalty, 0.0, 100.0)
        _check_box("SafetyConfig", self)

    def bound(self, action: ActionConfig) -> ActionConfig:
        """``action`` with its TCP box cut to this one (unchanged when off)."""
        if not self.enabled:
            return action
        boxes = {}
        for name in ("workspace_x", "workspace_y", "workspace_z"):
            (lo, hi), (safe_lo, safe_hi) = getattr(action, name), getattr(self, name)
            if max(lo, safe_lo) >= min(hi, safe_hi):
                raise ValueError(f"SafetyConfig.{name} {(safe_lo, safe_hi)} does not overlap ActionConfig.{name} {(lo, hi)}")
            boxes[name] = (max(lo, safe_lo), min(hi, safe_hi))
        return dataclasses.replace(action, **boxes)


def finger_force_limit(config) -> float | None:
    """The finger force limit [N] of an env config whose safety constraints are on, else None
    (off, or a config without them, such as the toy's)."""
    safety = getattr(config, "safety", None)
    return safety.finger_force_limit if safety is not None and safety.enabled else None


@dataclass(frozen=True)
class EnvConfig:
    """Everything an environment needs; ``seed`` fixes every episode."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    ik: IKConfig = field(default_factory=IKConfig)
    action: ActionConfig = field(default_factory=ActionConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    seed: int = 0
    """Seeds the env's episode draws (starts, goals, table splits)."""

    def __post_init__(self):
        # One workspace for everything that reads it (action kernel, expert, exported policy).
        object.__setattr__(self, "action", self.safety.bound(self.action))
        if self.action.substep_ik and self.scene.panda.arm_drive != "step":
            raise ValueError(f"ActionConfig.substep_ik needs PandaConfig.arm_drive 'step', got "
                             f"{self.scene.panda.arm_drive!r} (the ramp drive sets the joint targets of every substep itself)")
        if self.curriculum.objects_final > self.scene.max_objects:
            raise ValueError(
                f"CurriculumConfig.objects_final ({self.curriculum.objects_final}) exceeds "
                f"SceneConfig.max_objects ({self.scene.max_objects})"
            )

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EnvConfig:
        """Build from nested plain data, e.g. ``{"task": {"success_distance": 0.04}, "seed": 3}``."""
        return config_from_dict(cls, data, "EnvConfig")

    @classmethod
    def from_yaml(cls, path: str) -> EnvConfig:
        import yaml  # optional; only needed for YAML files

        with open(path) as f:
            return cls.from_dict(yaml.safe_load(f) or {})


def config_from_dict(cls, data: dict[str, Any], where: str | None = None, base=None):
    """A config dataclass ``cls`` from nested plain data (YAML), rejecting unknown keys by name.

    Nested dataclass fields are built recursively on top of the enclosing default's value (a toy's
    ``task: {steps_per_object: 30}`` keeps the toy's other task settings, not ``TaskConfig()``'s);
    lists become tuples where the default is one; ``where`` names the config in error messages
    (default: the class name); ``base``: the instance the given keys replace fields of (default: ``cls()``)."""
    where = where or cls.__name__
    if not isinstance(data, dict):
        raise TypeError(f"{where} must be a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"unknown {where} keys {unknown}; known: {sorted(fields)}")
    defaults = cls() if base is None else base
    kwargs = {}
    for name, value in data.items():
        default = getattr(defaults, name)
        if dataclasses.is_dataclass(default):
            kwargs[name] = config_from_dict(type(default), value, f"{where}.{name}", base=default)
        elif isinstance(default, tuple):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs) if base is None else dataclasses.replace(base, **kwargs)
