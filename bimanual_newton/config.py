"""Configuration of the task environment: frozen dataclasses, one per concern.

Every default is the paper's or its reference code's (see ``shared/TASK.md``) unless the
field says otherwise. Units: metres, seconds, radians. ``EnvConfig.from_dict`` and
``EnvConfig.from_yaml`` fill the tree from plain data and reject unknown keys by name.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from scenes.scene import SceneConfig

from .arm_ik import IKConfig
from .sim import SimConfig


def _check_range(owner: str, name: str, value: float, lo: float, hi: float):
    if not lo <= value <= hi:
        raise ValueError(f"{owner}.{name} must be in [{lo}, {hi}], got {value}")


@dataclass(frozen=True)
class ActionConfig:
    """How a policy action in [-1, 1]^4 per arm becomes a TCP target and a finger command."""

    max_tcp_speed: float = 2.0
    """TCP displacement per control step = action * max_tcp_speed * control period (0.2 m at 10 Hz)."""
    target_filter: float = 0.5
    """Low-pass weight of the new TCP target: filtered = w * new + (1 - w) * previous."""
    workspace_x: tuple[float, float] = (-0.33, 0.43)
    """TCP range across the gap, from the own table's centre, positive towards the gap;
    the upper bound reaches 8 cm past the table's inner edge, over the gap."""
    workspace_y: tuple[float, float] = (-0.2, 0.2)
    """TCP range along the tables, from the table centre (y = 0)."""
    workspace_z: tuple[float, float] = (0.02, 0.32)
    """TCP height range above the table top."""

    def __post_init__(self):
        _check_range("ActionConfig", "max_tcp_speed", self.max_tcp_speed, 1e-3, 10.0)
        _check_range("ActionConfig", "target_filter", self.target_filter, 1e-3, 1.0)
        for name in ("workspace_x", "workspace_y", "workspace_z"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"ActionConfig.{name} must be (low, high) with low < high, got {(lo, hi)}")


@dataclass(frozen=True)
class TaskConfig:
    """Episodes: objects, goals, reward, termination."""

    success_distance: float = 0.05
    """d_eps: an object is at its goal when closer than this."""
    steps_per_object: int = 100
    """Episode length = steps_per_object * number of active objects (control steps)."""
    steps_after_success: int = 5
    """The episode ends (terminated) this many steps after every object reached its goal."""
    idle_steps: int = 50
    """Truncate after this many control steps in which no object moved more than ``idle_motion``."""
    idle_motion: float = 0.002
    fall_height: float = 0.05
    """An object this far below the table top has fallen off (episode truncated)."""
    table_contact_height: float = 0.005
    """A finger pad's lowest point this close to its table top counts as hitting the table."""
    object_region: tuple[float, float] = (0.5, 0.36)
    """Initial block centres: (x, y) extent of a region on each table, centred on the table."""
    goal_region: tuple[float, float, float] = (0.4, 0.3, 0.2)
    """Goal box per table (x, y, height above the resting height), centred on the table."""
    air_goal_prob: float = 0.5
    """Chance that a goal on the object's own table is in the air (handover goals rest on the table).
    At most one goal per table is in the air (one hand holds it), so with several local goals on a
    table the first one that draws "air" takes it."""
    object_yaw_noise: float = 0.3
    """Initial block yaw is uniform in +-this about the across-the-gap axis."""
    base_position_noise: float = 0.02
    """Robot base offset (forward, left) per episode, uniform in +-this."""
    base_yaw_noise: float = 0.05
    """Robot base yaw per episode, uniform in +-this."""
    start_in_hand_prob: float = 0.0
    """Chance that object 0 starts held in its own arm's closed gripper."""
    hide_partner_arm: bool = False
    """Human-robot mode (paper Sec. IV-D): zero arm 1's state in every observation."""

    def __post_init__(self):
        _check_range("TaskConfig", "success_distance", self.success_distance, 1e-3, 0.5)
        if self.steps_per_object < 1:
            raise ValueError(f"TaskConfig.steps_per_object must be >= 1, got {self.steps_per_object}")
        if self.steps_after_success < 0 or self.idle_steps < 1:
            raise ValueError(f"TaskConfig.steps_after_success >= 0 and idle_steps >= 1, got "
                             f"{self.steps_after_success}, {self.idle_steps}")
        for name in ("air_goal_prob", "start_in_hand_prob"):
            _check_range("TaskConfig", name, getattr(self, name), 0.0, 1.0)
        for name in ("object_region", "goal_region"):
            if any(v <= 0.0 for v in getattr(self, name)):
                raise ValueError(f"TaskConfig.{name} must be positive, got {getattr(self, name)}")


@dataclass(frozen=True)
class CurriculumConfig:
    """Curricula on table gap, opposite-goal probability and object count (advance on success).

    ``mode="fixed"`` holds the initial values (ablations); ``"success"`` applies the rules.
    """

    mode: str = "success"
    gap_initial: float = 0.10
    gap_final: float = 0.30
    gap_step: float = 0.05
    gap_threshold: float = 0.3
    """Advance the gap when 2-object, 1-handover success exceeds this."""
    opposite_initial: float = 0.2
    opposite_final: float = 0.8
    opposite_step: float = 0.3
    opposite_threshold: float = 0.7
    """Raise the opposite-goal probability when 1-object local (0-handover) success exceeds this."""
    objects_initial: float = 1.0
    objects_final: float = 8.0
    objects_step: float = 0.5
    objects_threshold: float = 0.7
    """Add objects when success over episodes with the current largest count exceeds this."""
    min_episodes: int = 200
    """Episodes a statistic needs (since the last change) before its rule may fire."""
    gap_jitter: float = 0.01
    """Each world's gap = curriculum gap + U(0, gap_jitter)."""

    def __post_init__(self):
        if self.mode not in ("success", "fixed"):
            raise ValueError(f"CurriculumConfig.mode must be 'success' or 'fixed', got {self.mode!r}")
        _check_range("CurriculumConfig", "gap_initial", self.gap_initial, 0.0, 1.0)
        _check_range("CurriculumConfig", "gap_final", self.gap_final, self.gap_initial, 1.0)
        _check_range("CurriculumConfig", "opposite_initial", self.opposite_initial, 0.0, 1.0)
        _check_range("CurriculumConfig", "opposite_final", self.opposite_final, self.opposite_initial, 1.0)
        _check_range("CurriculumConfig", "objects_initial", self.objects_initial, 1.0, 16.0)
        _check_range("CurriculumConfig", "objects_final", self.objects_final, self.objects_initial, 16.0)
        for name in ("gap_step", "opposite_step", "objects_step"):
            _check_range("CurriculumConfig", name, getattr(self, name), 1e-6, 16.0)
        for name in ("gap_threshold", "opposite_threshold", "objects_threshold"):
            _check_range("CurriculumConfig", name, getattr(self, name), 0.0, 1.0)
        if self.min_episodes < 1:
            raise ValueError(f"CurriculumConfig.min_episodes must be >= 1, got {self.min_episodes}")


@dataclass(frozen=True)
class EnvConfig:
    """Everything an environment needs; ``seed`` fixes every episode."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    ik: IKConfig = field(default_factory=IKConfig)
    action: ActionConfig = field(default_factory=ActionConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    seed: int = 0

    def __post_init__(self):
        if self.curriculum.objects_final > self.scene.max_objects:
            raise ValueError(
                f"CurriculumConfig.objects_final ({self.curriculum.objects_final}) exceeds "
                f"SceneConfig.max_objects ({self.scene.max_objects})"
            )

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EnvConfig:
        """Build from nested plain data, e.g. ``{"task": {"success_distance": 0.04}, "seed": 3}``."""
        return _from_dict(cls, data, "EnvConfig")

    @classmethod
    def from_yaml(cls, path: str) -> EnvConfig:
        import yaml  # optional; only needed for YAML files

        with open(path) as f:
            return cls.from_dict(yaml.safe_load(f) or {})


def _from_dict(cls, data: dict[str, Any], where: str):
    if not isinstance(data, dict):
        raise TypeError(f"{where} must be a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"unknown {where} keys {unknown}; known: {sorted(fields)}")
    kwargs = {}
    for name, value in data.items():
        default = getattr(cls(), name) if name not in kwargs else None
        if dataclasses.is_dataclass(default):
            kwargs[name] = _from_dict(type(default), value, f"{where}.{name}")
        elif isinstance(default, tuple):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)
