"""The mirror map M on the physical scene: write one world of an env as the mirror image of another.

:mod:`bimanual_newton.mirror` maps observations and actions; this module maps the simulator
state behind them, so tests can check that M is the true symmetry of the scene: the
observation of the mirrored world is ``M(obs)`` and, stepped with ``M(a)``, it stays the mirror
image of the source world stepped with ``a`` (``tests/test_mirror_sim.py``).

The mirror image of a world is its half turn about the vertical axis through the scene centre
with the arms swapped:

- arms: arm 1 is arm 0's base pose turned by the half turn (``scenes.scene.arm_base_xform``:
  the base offset is in each arm's own frame), and the arms are identical, so a whole arm maps
  rigidly onto the other one with the **same** joint coordinates and velocities (fingers
  included, left finger onto left finger). Joint coordinates, velocities, joint targets
  and base offsets are swapped between the arms, unchanged; the table gap is kept. So is the ramp
  arm drive's command (``Simulation.arm_line``, ``arm_path``: joint coordinates and a path parameter).
- blocks in play keep their slot: position ``(x, y, z) -> (-x, -y, z)``, orientation
  ``q -> q_z180 * q``. Newton's free-joint ``joint_qd`` is ``(v_com, omega)``, both in the
  joint's parent frame (``newton/_src/sim/articulation.py``, ``eval_joint_child_state`` and
  ``eval_ik``; ``solvers/mujoco/kernels.py``), which is the world frame here (the blocks'
  free joints have identity ``joint_X_p``, checked below); the centre of mass is
  body-fixed, so both vectors just turn: ``(vx, vy, vz) -> (-vx, -vy, vz)``, likewise omega.
  Parked blocks stay on their parking spots (they never touch anything).
- goals of blocks in play, ``last_object_pos`` and the env's TCP filter state
  (``tcp_target``, ``tcp_prev``, ``tcp_vel``) half-turned with the arms swapped,
  ``tcp_target_rot`` turned (``q_z180 * q``) and swapped, start/goal tables swapped
  (``t -> 1 - t``), counters copied (object and handover counts, episode step, success and
  idle counters, last step's outputs). ``episode_index`` (the reset RNG counter) is left alone.
- the solver's warm start (MuJoCo Warp ``qacc_warmstart``, MuJoCo semantics: a free joint's
  linear part in the world frame, its angular part in the body frame) is mirrored the same
  way: arm rows swapped, block linear parts half-turned, angular parts unchanged.

Host-side NumPy (a test and analysis tool, not a per-step path). This module reaches into
the env's buffers (and ``BimanualEnv.refresh_observations``)
on purpose: mirroring a world is a privileged operation on the env's state. The mirrored
observation equals ``M(obs)`` only with ``TaskConfig.hide_partner_arm`` off (that mode hides
arm 1 only, which M does not commute with).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np
import warp as wp

from scenes.layout import ARM_COORDS, NUM_ARMS

from .env_access import env_array

HALF_TURN = np.array([-1.0, -1.0, 1.0], dtype=np.float32)
"""The half turn about z acting on a vector: ``(x, y, z) -> (-x, -y, z)``."""


def half_turn(v: np.ndarray) -> np.ndarray:
    """(..., 3) positions or vectors turned by the half turn about the vertical axis."""
    return np.asarray(v, dtype=np.float32) * HALF_TURN


def half_turn_quat(q: np.ndarray) -> np.ndarray:
    """(..., 4) x y z w: ``q_z180 * q`` with ``q_z180 = (0, 0, 1, 0)``, i.e. ``(x, y, z, w) -> (-y, x, w, -z)``."""
    q = np.asarray(q, dtype=np.float32)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack((-y, x, w, -z), axis=-1)


@dataclass
class WorldState:
    """Everything that makes one world of a :class:`~bimanual_newton.env.BimanualEnv` (host copies).

    Shapes per world; K object slots, ``nv`` dofs per world. Frames and units as in the env.
    """

    arm_q: np.ndarray  # (2, 9) joint coordinates per arm [rad, m]
    arm_qd: np.ndarray  # (2, 9) joint velocities
    arm_target_q: np.ndarray  # (2, 9) control.joint_target_q
    arm_target_qd: np.ndarray  # (2, 9) control.joint_target_qd
    base_offset: np.ndarray  # (2, 3) (forward, left, yaw) in each arm's frame
    table_gap: float
    object_q: np.ndarray  # (K, 7) free-joint coordinates (x y z, qx qy qz qw)
    object_qd: np.ndarray  # (K, 6) (v_com, omega), world frame
    object_active: np.ndarray  # (K,) int32
    goals: np.ndarray  # (K, 3) world frame
    last_object_pos: np.ndarray  # (K, 3)
    object_table: np.ndarray  # (K,) int32, -1 parked
    goal_table: np.ndarray  # (K,) int32, -1 parked
    tcp_target: np.ndarray  # (2, 3) filtered TCP target (world)
    tcp_target_rot: np.ndarray  # (2, 4) held TCP orientation (world, x y z w)
    tcp_prev: np.ndarray  # (2, 3)
    tcp_vel: np.ndarray  # (2, 3)
    actions: np.ndarray  # (8,) last actions
    counters: dict  # per-world scalars, copied unchanged (see COUNTERS)
    warmstart: np.ndarray  # (nv,) solver qacc_warmstart, in this world's Newton dof order
    arm_line: np.ndarray  # (2, 7, 2) the ramp arm drive's command line (kernels.drive), joint coordinates
    arm_path: np.ndarray  # (2, 4) the ramp arm drive's place on it


COUNTERS = ("num_objects", "num_handovers", "episode_step", "success_steps", "idle_count",
            "reward", "success", "terminated", "truncated", "done", "episode_length")
"""Per-world env arrays that M leaves unchanged (counts, step outputs)."""


def _arm_rows(flat: np.ndarray, starts: np.ndarray) -> np.ndarray:
    return np.stack([flat[s:s + ARM_COORDS] for s in starts])


def _warmstart_index(env, w: int) -> tuple[np.ndarray, np.ndarray]:
    """(MuJoCo dof columns, this world's local Newton dofs) of world ``w``'s warm start."""
    solver = env.sim.solver
    dofs_per_world = env.sim.model.joint_dof_count // env.num_envs
    newton_dof = solver.mjc_dof_to_newton_dof.numpy()[w]
    cols = np.flatnonzero(newton_dof >= 0)
    return cols, newton_dof[cols] - w * dofs_per_world


def read_world_state(env, w: int) -> WorldState:
    """Host copy of world ``w``'s state (see :class:`WorldState`)."""
    sim, idx = env.sim, env.sim.scene.indices
    q, qd = sim.state_0.joint_q.numpy(), sim.state_0.joint_qd.numpy()
    tq, tqd = sim.control.joint_target_q.numpy(), sim.control.joint_target_qd.numpy()
    q0, d0 = idx.arm_q_start.numpy()[w], idx.arm_dof_start.numpy()[w]
    oq, od = idx.object_q_start.numpy()[w], idx.object_dof_start.numpy()[w]
    cols, local = _warmstart_index(env, w)
    warmstart = np.zeros(sim.model.joint_dof_count // env.num_envs, dtype=np.float32)
    warmstart[local] = sim.solver.mjw_data.qacc_warmstart.numpy()[w, cols]
    return WorldState(
        arm_q=_arm_rows(q, q0), arm_qd=_arm_rows(qd, d0),
        arm_target_q=_arm_rows(tq, q0), arm_target_qd=_arm_rows(tqd, d0),
        base_offset=sim.base_offset.numpy()[w].copy(), table_gap=float(sim.table_gap.numpy()[w]),
        object_q=q[oq[:, None] + np.arange(7)], object_qd=qd[od[:, None] + np.arange(6)],
        object_active=sim.object_active.numpy()[w].copy(),
        goals=env.episode.goals.numpy()[w].copy(), last_object_pos=env.episode.last_object_pos.numpy()[w].copy(),
        object_table=env.episode.object_table.numpy()[w].copy(), goal_table=env.episode.goal_table.numpy()[w].copy(),
        tcp_target=env.episode.tcp_target.numpy()[w].copy(), tcp_target_rot=env.episode.tcp_target_rot.numpy()[w].copy(),
        tcp_prev=env.episode.tcp_prev.numpy()[w].copy(), tcp_vel=env.episode.tcp_vel.numpy()[w].copy(),
        actions=env.episode.actions.numpy()[w].copy(),
        counters={name: env_array(env, name).numpy()[w].copy() for name in COUNTERS},
        warmstart=warmstart,
        arm_line=sim.arm_line.numpy()[w].copy(), arm_path=sim.arm_path.numpy()[w].copy(),
    )


def mirror_world_state(s: WorldState, arm_dof_start: np.ndarray, object_dof_start: np.ndarray) -> WorldState:
    """The mirror image of a world's state (pure NumPy; see the module docstring for the rules).

    Args:
        s: The source world's state.
        arm_dof_start: (2,) first dof of each arm in the world's local dof order (warm start rows).
        object_dof_start: (K,) first dof of each block's free joint, local order.
    """
    active = s.object_active != 0
    swap = slice(None, None, -1)  # arm 0 <-> arm 1

    def turn_active(v, turn):
        out = v.copy()
        out[active] = turn(v[active])
        return out

    object_q = s.object_q.copy()
    object_q[active, :3] = half_turn(s.object_q[active, :3])
    object_q[active, 3:] = half_turn_quat(s.object_q[active, 3:])
    object_qd = s.object_qd.copy()
    object_qd[active, :3] = half_turn(s.object_qd[active, :3])
    object_qd[active, 3:] = half_turn(s.object_qd[active, 3:])

    ws = s.warmstart.copy()
    for arm in range(NUM_ARMS):
        dst, src = arm_dof_start[arm], arm_dof_start[NUM_ARMS - 1 - arm]
        ws[dst:dst + ARM_COORDS] = s.warmstart[src:src + ARM_COORDS]
    for k in np.flatnonzero(active):
        d = object_dof_start[k]
        ws[d:d + 3] = half_turn(s.warmstart[d:d + 3])  # MuJoCo: linear in world, angular in body frame

    def swap_table(t):
        return np.where(t >= 0, 1 - t, t).astype(t.dtype)

    a = s.actions.reshape(NUM_ARMS, -1)[swap].copy()
    a[:, :2] *= -1.0
    return replace(
        s,
        arm_q=s.arm_q[swap].copy(), arm_qd=s.arm_qd[swap].copy(),
        arm_target_q=s.arm_target_q[swap].copy(), arm_target_qd=s.arm_target_qd[swap].copy(),
        base_offset=s.base_offset[swap].copy(),
        object_q=object_q, object_qd=object_qd,
        goals=turn_active(s.goals, half_turn), last_object_pos=turn_active(s.last_object_pos, half_turn),
        object_table=swap_table(s.object_table), goal_table=swap_table(s.goal_table),
        tcp_target=half_turn(s.tcp_target[swap]), tcp_target_rot=half_turn_quat(s.tcp_target_rot[swap]),
        tcp_prev=half_turn(s.tcp_prev[swap]), tcp_vel=half_turn(s.tcp_vel[swap]),
        actions=a.reshape(-1), counters={k: v.copy() for k, v in s.counters.items()}, warmstart=ws,
        arm_line=s.arm_line[swap].copy(), arm_path=s.arm_path[swap].copy(),
    )


def _assign_rows(array: wp.array, w: int, rows: np.ndarray):
    full = array.numpy()
    full[w] = rows
    array.assign(full)


def _merge(row: np.ndarray, cols: np.ndarray, values: np.ndarray) -> np.ndarray:
    row = row.copy()
    row[cols] = values
    return row


def write_world_state(env, w: int, s: WorldState):
    """Write ``s`` into world ``w``, pose its tables and bases, and recompute kinematics and observations."""
    sim, idx = env.sim, env.sim.scene.indices
    q, qd = sim.state_0.joint_q.numpy(), sim.state_0.joint_qd.numpy()
    tq, tqd = sim.control.joint_target_q.numpy(), sim.control.joint_target_qd.numpy()
    for arm, (qs, ds) in enumerate(zip(idx.arm_q_start.numpy()[w], idx.arm_dof_start.numpy()[w])):
        q[qs:qs + ARM_COORDS], tq[qs:qs + ARM_COORDS] = s.arm_q[arm], s.arm_target_q[arm]
        qd[ds:ds + ARM_COORDS], tqd[ds:ds + ARM_COORDS] = s.arm_qd[arm], s.arm_target_qd[arm]
    oq, od = idx.object_q_start.numpy()[w], idx.object_dof_start.numpy()[w]
    q[oq[:, None] + np.arange(7)] = s.object_q
    qd[od[:, None] + np.arange(6)] = s.object_qd
    for array, value in ((sim.state_0.joint_q, q), (sim.state_0.joint_qd, qd),
                         (sim.control.joint_target_q, tq), (sim.control.joint_target_qd, tqd)):
        array.assign(value)

    _assign_rows(sim.base_offset, w, s.base_offset)
    _assign_rows(sim.table_gap, w, s.table_gap)
    _assign_rows(sim.object_active, w, s.object_active)
    _assign_rows(sim.arm_line, w, s.arm_line)
    _assign_rows(sim.arm_path, w, s.arm_path)
    for name in ("goals", "last_object_pos", "object_table", "goal_table", "tcp_target", "tcp_target_rot",
                 "tcp_prev", "tcp_vel", "actions"):
        _assign_rows(env_array(env, name), w, getattr(s, name))
    for name, value in s.counters.items():
        _assign_rows(env_array(env, name), w, value)
    cols, local = _warmstart_index(env, w)
    _assign_rows(sim.solver.mjw_data.qacc_warmstart, w,
                 _merge(sim.solver.mjw_data.qacc_warmstart.numpy()[w], cols, s.warmstart[local]))

    mask = np.zeros(env.num_envs, dtype=np.int32)
    mask[w] = 1
    sim.apply_layout(wp.array(mask, dtype=wp.int32, device=sim.device))
    sim.forward_kinematics()
    env.refresh_observations()


def local_dof_starts(env, w: int) -> tuple[np.ndarray, np.ndarray]:
    """World ``w``'s (arm, object) first dofs in its local dof order."""
    idx = env.sim.scene.indices
    base = w * (env.sim.model.joint_dof_count // env.num_envs)
    return idx.arm_dof_start.numpy()[w] - base, idx.object_dof_start.numpy()[w] - base


def check_free_joints_in_world_frame(env):
    """Raise unless every block's free joint has identity parent and child frames (joint_q/qd in world)."""
    idx = env.sim.scene.indices
    joints = np.asarray(idx.local["object_joints"])
    per_world = env.sim.model.joint_count // env.num_envs
    ident = np.array([0, 0, 0, 0, 0, 0, 1], dtype=np.float32)
    for name in ("joint_X_p", "joint_X_c"):
        x = getattr(env.sim.model, name).numpy()
        all_joints = (np.arange(env.num_envs)[:, None] * per_world + joints[None]).ravel()
        if not np.allclose(x[all_joints], ident):
            raise AssertionError(f"block free joints have a non-identity {name}; mirror the frames first")


def mirror_world(env, src: int, dst: int) -> WorldState:
    """Make world ``dst`` of ``env`` the physical mirror image of world ``src``; returns what was written.

    Afterwards ``env``'s observation of ``dst`` is ``M`` of that of ``src`` (recomputed for
    all worlds from their unchanged state; ``src`` is not modified).
    """
    if src == dst or not (0 <= src < env.num_envs and 0 <= dst < env.num_envs):
        raise ValueError(f"need two distinct worlds in [0, {env.num_envs}), got src={src}, dst={dst}")
    check_free_joints_in_world_frame(env)
    src_arm, src_obj = local_dof_starts(env, src)
    dst_arm, dst_obj = local_dof_starts(env, dst)
    assert np.array_equal(src_arm, dst_arm) and np.array_equal(src_obj, dst_obj), "worlds differ in layout"
    mirrored = mirror_world_state(read_world_state(env, src), src_arm, src_obj)
    write_world_state(env, dst, mirrored)
    return mirrored


def _quat_distance(x: np.ndarray, y: np.ndarray) -> float:
    """Max over rows of min(|x - y|, |x + y|) (q and -q are one rotation)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    return float(np.max(np.minimum(np.linalg.norm(x - y, axis=-1), np.linalg.norm(x + y, axis=-1)), initial=0.0))


def world_state_difference(a: WorldState, b: WorldState) -> dict[str, float]:
    """Max abs difference per field (quaternions compared up to sign); for tests and diagnostics."""
    out = {}
    for f in fields(WorldState):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "counters":
            out[f.name] = max(float(np.max(np.abs(np.asarray(x[k], np.float64) - np.asarray(y[k], np.float64))))
                              for k in x)
        elif f.name == "object_q":
            out[f.name] = max(float(np.max(np.abs(x[:, :3] - y[:, :3]))), _quat_distance(x[:, 3:], y[:, 3:]))
        elif f.name == "tcp_target_rot":
            out[f.name] = _quat_distance(x, y)
        else:
            out[f.name] = float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)), initial=0.0))
    return out
