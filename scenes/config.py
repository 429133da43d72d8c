"""The scene's configuration: plain dataclasses (no Warp, no Newton), so the torch-only code
(the toy env, the reward twin, the learner) reads the same geometry as the simulator.

``scenes.panda`` and ``scenes.scene`` re-export these names; the builders that use them live there.
"""

from __future__ import annotations

from dataclasses import dataclass, field

TABLE_GAP = 0.10
"""The one default table gap between the tables' inner edges [m]: where the gap curriculum starts
(``bimanual_newton.config.CurriculumConfig.gap_initial``) and the layout a scene is built with
(``scenes.scene.build_scene``) until the first reset writes each world's own gap."""

# Joint-space PD gains [N m/rad, N m s/rad] per arm drive (``PandaConfig.arm_drive``).
# "step": one position target per control step, stiff enough to track IK targets at 10 Hz; the damping
# pulls towards zero speed, so the joints cover only ~60 % of each step. "ramp": position and velocity
# targets follow a profile over the substeps (``kernels.drive``; no lag to make up), so softer gains
# suffice and keep the 12 N m wrist drives out of saturation (with the "step" gains the scripted expert
# did worse: 0.81 / 0.75 on 1-block local / handover).
ARM_GAINS = {
    "step": ((4500.0, 4500.0, 3500.0, 3500.0, 2000.0, 2000.0, 2000.0), (450.0, 450.0, 350.0, 350.0, 200.0, 200.0, 200.0)),
    "ramp": ((1350.0, 1350.0, 1050.0, 1050.0, 600.0, 600.0, 600.0), (225.0, 225.0, 175.0, 175.0, 100.0, 100.0, 100.0)),
}


@dataclass(frozen=True)
class PandaConfig:
    """Gripper and contact settings of one Panda."""

    finger_ke: float = 2000.0
    """Finger position gain [N/m]."""
    finger_kd: float = 60.0
    """Finger damping [N s/m]."""
    finger_armature: float = 0.5
    """Reflected drive inertia of each finger [kg]. A bare 15 g finger pushed by 35 N sinks
    centimetres into MuJoCo's soft contacts and limits; the geared drive's inertia stops that."""
    finger_force_limit: float = 35.0
    """Force limit per finger [N] (the hand's 70 N continuous grasp force shared by two fingers)."""
    pad_friction: float = 1.5
    """Sliding friction of the finger pads."""
    pad_torsional_friction: float = 0.02
    """Torsional friction of the finger pads [m]; stops a grasped block from spinning."""
    arm_drive: str = "step"
    """How the arm joints follow the IK (``python -m benchmarks.step_response`` compares the two).
    "step": one joint target per control step, the IK's step capped at the datasheet joint speeds.
    "ramp" (opt-in): the IK solves the whole TCP step and the joints run to it along a speed- and
    acceleration-limited profile with a velocity target (``kernels.drive``): slower from rest, closer
    to the joint-speed ceiling once moving (step sizes of both: benchmarks/RESULTS.md). The ramp drive keeps
    a command between control steps outside Newton's state (``Simulation.arm_line``, ``arm_path``:
    copy them with a world's state), and the differentiable rollout needs "step". Gains: ``ARM_GAINS``."""
    link_collisions: bool = True
    """Links 1-7 collide (capsules ``LINK_COLLIDERS``) with the other arm, the tables and the
    blocks; the hand and finger pads always do. Off: the links are visual only and the arms pass
    through each other and the tables (the scene is then exactly the one before link collisions
    existed: same shapes in the same order)."""

    def __post_init__(self):
        for name in ("finger_ke", "finger_kd", "finger_armature", "finger_force_limit", "pad_friction"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"PandaConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.arm_drive not in ARM_GAINS:
            raise ValueError(f"PandaConfig.arm_drive must be one of {sorted(ARM_GAINS)}, got {self.arm_drive!r}")
        if self.pad_torsional_friction < 0.0:
            raise ValueError(f"PandaConfig.pad_torsional_friction must be >= 0, got {self.pad_torsional_friction}")


@dataclass(frozen=True)
class SceneConfig:
    """Geometry of one world. Lengths in metres, masses in kg."""

    table_size: tuple[float, float, float] = (0.6, 2.0, 0.4)
    """Table extent (x across the gap, y along it, height); reference code: 0.7 m - initial gap wide."""
    region_x: float = 0.35
    """|x| of the arm bases, the object and goal regions and the TCP workspace box, which stay put
    while the gap changes: only the tables move (the reference code's geometry)."""
    arm_mount: tuple[float, float] = (0.0, -0.5)
    """Arm 0's base on the table top, relative to its region centre (x, y). Arm 1's is the
    mirror image (0.0, +0.5) on the other table."""
    max_objects: int = 8
    """Object slots per world; unused slots are parked out of reach."""
    object_size: tuple[float, float, float] = (0.04, 0.04, 0.20)
    """Block extent; blocks lie on the table with the long side horizontal."""
    object_mass: float = 0.1
    """Mass of each block [kg]."""
    object_friction: float = 1.0
    """Friction coefficient of the blocks."""
    table_friction: float = 0.6
    """Friction coefficient of the table tops."""
    park_height: float = 3.0
    """Height at which inactive blocks are parked, far above every other body [m]."""
    panda: PandaConfig = field(default_factory=PandaConfig)

    def __post_init__(self):
        if any(s <= 0.0 for s in self.table_size):
            raise ValueError(f"SceneConfig.table_size must be positive, got {self.table_size}")
        if not 1 <= self.max_objects <= 16:
            raise ValueError(f"SceneConfig.max_objects must be in [1, 16], got {self.max_objects}")
        if any(s <= 0.0 for s in self.object_size):
            raise ValueError(f"SceneConfig.object_size must be positive, got {self.object_size}")
        if not 0.0 < self.region_x <= 2.0:
            raise ValueError(f"SceneConfig.region_x must be in (0, 2] m, got {self.region_x}")
        if self.object_mass <= 0.0:
            raise ValueError(f"SceneConfig.object_mass must be > 0, got {self.object_mass}")

    @property
    def table_top(self) -> float:
        return self.table_size[2]

    def table_centre_x(self, arm: int, gap):
        """x of arm ``arm``'s table centre for a gap (float or tensor); ``kernels.layout.table_centre_x``
        is its device twin."""
        return (-1.0 if arm == 0 else 1.0) * (0.5 * gap + 0.5 * self.table_size[0])

    def region_centre_x(self, arm: int, gap):
        """x of the centre of arm ``arm``'s object and goal regions, TCP workspace and (with
        ``arm_mount``) base for a gap: +-``region_x``, whatever the gap.

        The one definition every layer uses (floats, or tensors of per-world gaps);
        ``kernels.layout.region_centre_x`` is its device twin.
        """
        return (-1.0 if arm == 0 else 1.0) * self.region_x + 0.0 * gap  # a tensor for tensor gaps

    def region_cut(self, gap, extent_x: float, edge_margin: float):
        """(outward shift of the centre, x extent) of a region ``extent_x`` wide centred on
        ``region_centre_x``, cut where it would reach within ``edge_margin`` of the table's inner
        edge (|x| = gap / 2): wide gaps eat into the fixed regions. Floats or tensors;
        ``kernels.layout.region_cut`` is the device twin."""
        cut = 0.5 * gap + edge_margin - (self.region_centre_x(1, gap) - 0.5 * extent_x)
        cut = 0.5 * (cut + abs(cut))  # max(cut, 0) for floats and tensors
        return 0.5 * cut, extent_x - cut

    def cut_region_centre_x(self, arm: int, gap, shift):
        """x of the centre of a cut region: ``region_centre_x`` moved outwards by ``shift``
        (``region_cut``'s first number). ``kernels.layout.cut_region_centre_x`` is the device twin."""
        return self.region_centre_x(arm, gap) + (-1.0 if arm == 0 else 1.0) * shift

    def workspace_x(self, arm: int, gap, u):
        """x of the arm-local workspace coordinate ``u`` (towards the gap from the region centre [m]):
        ``kernels.actions.workspace_point``'s x, its device twin. Floats or tensors."""
        return self.region_centre_x(arm, gap) - (-1.0 if arm == 0 else 1.0) * u

    def park_position(self, slot: int) -> tuple[float, float, float]:
        """Parking spot of object slot ``slot``: spaced out high above the scene."""
        return (0.0, 0.5 * (slot - 0.5 * (self.max_objects - 1)), self.park_height)
