"""Two tables with a gap, one Panda on each, up to ``max_objects`` blocks, replicated to N worlds.

Frame: the origin is the scene centre on the floor, midway between the tables; x points
across the gap (arm 0's table at -x, arm 1's at +x), z up. A 180 degree turn about the
z axis maps the scene onto itself with the arms swapped (the mirror map M).

Tables and arm bases are fixed-root bodies, which SolverMuJoCo drives as MuJoCo mocap
bodies posed from ``model.joint_X_p`` on every step; so the per-world table gap and base
poses are changed by a kernel writing ``joint_X_p`` (see ``kernels.layout``), without a
rebuild and without ``notify_model_changed``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import warp as wp

import newton

from .layout import NUM_ARMS, resting_height
from .config import TABLE_GAP, SceneConfig
from .panda import PandaIndices, add_panda

READY_Q = (0.0, -0.1289, 0.0, -2.5263, 0.0, 2.3974, -math.pi / 4, 0.04)
"""Ready pose: 7 arm angles [rad] and finger coordinate [m]. The TCP points down 0.22 m above
the table top, 0.45 m in front of the base, fingers open and closing along the tables (y)."""


@dataclass
class SceneIndices:
    """Per-world index maps, world-major, as device arrays.

    Worlds are identical copies, so entity ``i`` of world ``w`` is ``w * per_world + i``;
    that arithmetic is done here once and nowhere else.
    """

    num_worlds: int
    max_objects: int
    table_joint: wp.array2d[wp.int32]
    """(N, 2) fixed root joint of each arm's table."""
    arm_root_joint: wp.array2d[wp.int32]
    """(N, 2) fixed root joint mounting each arm's link 0."""
    arm_q_start: wp.array2d[wp.int32]
    """(N, 2) coordinate index of joint 1 of each arm; 7 arm then 2 finger coordinates follow."""
    arm_dof_start: wp.array2d[wp.int32]
    """(N, 2) dof index of joint 1 of each arm (same layout as ``arm_q_start``)."""
    hand_body: wp.array2d[wp.int32]
    """(N, 2) hand body of each arm; the TCP is ``TCP_OFFSET`` along its z axis."""
    finger_body: wp.array2d[wp.int32]
    """(N, 4) finger bodies: arm 0 left, right, arm 1 left, right."""
    object_body: wp.array2d[wp.int32]
    """(N, max_objects) body of each block."""
    object_q_start: wp.array2d[wp.int32]
    """(N, max_objects) first coordinate (x, y, z, qx, qy, qz, qw) of each block's free joint."""
    object_dof_start: wp.array2d[wp.int32]
    """(N, max_objects) first dof (linear, angular) of each block's free joint."""
    bodies_per_world: int
    local: dict = field(default_factory=dict)
    """Template-world indices by name (for tools and tests)."""


@dataclass
class Scene:
    model: newton.Model
    indices: SceneIndices
    config: SceneConfig
    gap: float = TABLE_GAP
    """The table gap the model was built with [m] (each world's gap is rewritten at reset)."""


def arm_base_xform(config: SceneConfig, arm: int, gap: float, dx: float = 0.0, dy: float = 0.0, dyaw: float = 0.0):
    """Pose of arm ``arm``'s link 0 for a table gap and a base offset.

    The offset (dx forward, dy left [m], dyaw [rad]) is in the arm's own frame, so equal
    offsets for both arms keep the scene mirror-symmetric. ``kernels.layout`` computes the
    same pose on the device.
    """
    sign = -1.0 if arm == 0 else 1.0
    yaw = -sign * math.pi / 2 + dyaw
    mx, my = config.arm_mount
    x = config.region_centre_x(arm, gap) - sign * mx + dx * math.cos(yaw) - dy * math.sin(yaw)
    y = -sign * my + dx * math.sin(yaw) + dy * math.cos(yaw)
    return wp.transform(wp.vec3(x, y, config.table_top), wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), yaw))


def table_xform(config: SceneConfig, arm: int, gap: float) -> wp.transform:
    return wp.transform(wp.vec3(config.table_centre_x(arm, gap), 0.0, 0.5 * config.table_top), wp.quat_identity())


def _build_world(config: SceneConfig, gap: float) -> tuple[newton.ModelBuilder, dict]:
    builder = newton.ModelBuilder()
    newton.solvers.SolverMuJoCo.register_custom_attributes(builder)
    hx, hy, hz = (0.5 * s for s in config.table_size)
    table_cfg = newton.ModelBuilder.ShapeConfig(density=0.0, mu=config.table_friction, collision_group=1)
    tables, table_shapes = [], []
    for arm in range(NUM_ARMS):
        xf = table_xform(config, arm, gap)
        body = builder.add_link(xform=xf, mass=50.0, inertia=wp.mat33(np.eye(3) * 10.0), label=f"table{arm}")
        tables.append(builder.add_joint_fixed(-1, body, parent_xform=xf, label=f"table{arm}/mount"))
        table_shapes.append(builder.add_shape_box(body, hx=hx, hy=hy, hz=hz, cfg=table_cfg, label=f"table{arm}/top"))
        builder.add_articulation([tables[-1]], label=f"table{arm}")
    arms: list[PandaIndices] = []
    for arm in range(NUM_ARMS):
        arms.append(add_panda(
            builder, arm_base_xform(config, arm, gap), config=config.panda,
            collision_group=-(arm + 1), joint_q=READY_Q, prefix=f"arm{arm}",
        ))
    ox, oy, oz = (0.5 * s for s in config.object_size)
    obj_cfg = newton.ModelBuilder.ShapeConfig(
        density=0.0, mu=config.object_friction, mu_torsional=config.panda.pad_torsional_friction, collision_group=1,
    )
    m = config.object_mass
    # Solid cuboid inertia about its centre; the 20 cm side lies along the body x axis.
    inertia = wp.mat33(np.diag([m / 12 * (4 * oy * oy + 4 * oz * oz), m / 12 * (4 * ox * ox + 4 * oz * oz), m / 12 * (4 * ox * ox + 4 * oy * oy)]))
    objects = []
    for slot in range(config.max_objects):
        xf = wp.transform(wp.vec3(*config.park_position(slot)), wp.quat_identity())
        body = builder.add_body(xform=xf, mass=m, inertia=inertia, lock_inertia=True, label=f"object{slot}")
        builder.add_shape_box(body, hx=oz, hy=ox, hz=oy, cfg=obj_cfg, label=f"object{slot}/box",
                              custom_attributes={"mujoco:condim": 4})
        objects.append(body)
    # The two static tables never need a contact check against each other.
    builder.add_shape_collision_filter_pair(table_shapes[0], table_shapes[1])
    local = {"tables": tables, "table_shapes": table_shapes, "arms": arms, "objects": objects}
    return builder, local


def _object_joint(model_builder: newton.ModelBuilder, body: int) -> int:
    for j, child in enumerate(model_builder.joint_child):
        if child == body:
            return j
    raise KeyError(f"no joint has body {body} as its child")


def build_scene(num_worlds: int, config: SceneConfig | None = None, device: str | None = None,
                requires_grad: bool = False, gap: float = TABLE_GAP) -> Scene:
    """Build the Newton model of ``num_worlds`` identical worlds and their index maps.

    Args:
        num_worlds: Number of worlds (>= 1).
        config: Scene geometry; defaults to :class:`SceneConfig`.
        device: Warp device (``"cpu"``, ``"cuda"``, ``"cuda:0"``); default: Warp's default.
        requires_grad: Allocate gradient buffers for the model's arrays (differentiable solvers,
            ``bimanual_newton.diff``); the env never does.
        gap: Table gap of the built layout [m]; the env's resets rewrite each world's
            (``kernels.layout.apply_world_layout``).
    """
    if num_worlds < 1:
        raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
    config = config or SceneConfig()
    world, local = _build_world(config, gap)
    for i, b in enumerate(local["objects"]):
        local.setdefault("object_joints", []).append(_object_joint(world, b))
    scene = newton.ModelBuilder()
    newton.solvers.SolverMuJoCo.register_custom_attributes(scene)
    scene.replicate(world, num_worlds)
    model = scene.finalize(device=device, requires_grad=requires_grad)

    bodies = world.body_count
    joints = world.joint_count
    coords = world.joint_coord_count
    dofs = world.joint_dof_count
    w = np.arange(num_worlds)[:, None]

    def per_world(local_idx, stride):
        return wp.array((w * stride + np.asarray(local_idx)[None, :]).astype(np.int32), dtype=wp.int32, device=model.device)

    arms = local["arms"]
    q_start = [world.joint_q_start[a.arm_joints[0]] for a in arms]
    dof_start = [world.joint_qd_start[a.arm_joints[0]] for a in arms]
    obj_joints = local["object_joints"]
    indices = SceneIndices(
        num_worlds=num_worlds,
        max_objects=config.max_objects,
        table_joint=per_world(local["tables"], joints),
        arm_root_joint=per_world([a.root_joint for a in arms], joints),
        arm_q_start=per_world(q_start, coords),
        arm_dof_start=per_world(dof_start, dofs),
        hand_body=per_world([a.hand_body for a in arms], bodies),
        finger_body=per_world([b for a in arms for b in a.bodies[-2:]], bodies),
        object_body=per_world(local["objects"], bodies),
        object_q_start=per_world([world.joint_q_start[j] for j in obj_joints], coords),
        object_dof_start=per_world([world.joint_qd_start[j] for j in obj_joints], dofs),
        bodies_per_world=bodies,
        local=local,
    )
    return Scene(model=model, indices=indices, config=config, gap=gap)


def resting_block_poses(config: SceneConfig, count: int, gap: float = TABLE_GAP) -> np.ndarray:
    """(count, 7) poses (x, y, z, qx, qy, qz, qw) of blocks lying flat in rows on the two tables.

    Blocks alternate between arm 0's and arm 1's table; on a table they lie side by side along
    y, 8 cm apart, long side along x (across the gap), the two tables mirror images. A fixed layout for benchmarks and demos;
    the env samples random ones.
    """
    if not 0 <= count <= config.max_objects:
        raise ValueError(f"count must be in [0, {config.max_objects}], got {count}")
    poses = np.zeros((count, 7), dtype=np.float32)
    for i in range(count):
        arm, row = i % NUM_ARMS, i // NUM_ARMS
        # Long side along x (across the gap), as the hands grip and hand over blocks;
        # arm 1's rows are the mirror image of arm 0's (180 degrees about z).
        sign = 1.0 if arm == 0 else -1.0
        poses[i, 0] = config.region_centre_x(arm, gap)
        poses[i, 1] = sign * (row - 0.5 * (config.max_objects // NUM_ARMS - 1)) * 0.08
        poses[i, 2] = config.table_top + resting_height(config.object_size) + 1e-3
        poses[i, 6] = 1.0
    return poses
