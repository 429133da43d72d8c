"""M is the symmetry of the simulated scene (bimanual_newton.mirror_scene with the real env, CPU).

(a) the physically mirrored world observes ``M(obs)``, its arms are the half-turned arms of the
    source (same joint angles), and its blocks' velocities follow Newton's free-joint convention;
(b) dynamics are equivariant: a world stepped with ``a`` and its mirror stepped with ``M(a)``
    stay mirror images through a scripted grasp and lift, from a reset and from mid-episode;
(c) rewards, success and episode ends of the two worlds are equal at every step.

The two worlds are not bit-identical after contact events: the mirrored world rounds
differently (float32: bases posed at yaw -pi/2 vs +pi/2, contacts listed in another order),
and closing a grasp or lifting a block off the table (a near-degenerate box-box contact)
amplifies that, exactly as a 1e-7 rad perturbation of an identical copy does (an unperturbed
copy stays bit-exact: ``test_copy_is_exact``). Bounds: 2 mm, 0.02 rad, 0.02 m/s. Measured on
the CPU over 32 episodes of this script: at most 0.94 mm, 8.8e-3 rad, 1.8e-3 m/s; copies
perturbed by 1e-7 rad reached 2.1 mm and 0.054 rad in 1 of 24 episodes, so the bounds hold for
the (deterministic) episodes here, not for every episode of every length.
One 2-world env, ~60 control steps: ~15 s on a CPU after the first Warp compile.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bimanual_newton import CurriculumConfig, EnvConfig, TaskConfig, make_env
from bimanual_newton.mirror import mirror_actions, mirror_observation
from scenes.config import PandaConfig, SceneConfig
from .mirror_scene import (
    half_turn, half_turn_quat, local_dof_starts, mirror_world, mirror_world_state, read_world_state,
    world_state_difference, write_world_state,
)

from .helpers import down_targets

POS_TOL, QUAT_TOL, VEL_TOL = 2e-3, 0.02, 0.02  # m, rad, m/s
STEPS = 20
TIMELINE = ((8, "above"), (12, "descend"), (15, "close"), (STEPS, "lift"))
"""Scripted grasp: phase by control step (until the step given)."""


def config(seed: int = 0, arm_drive: str = "step") -> EnvConfig:
    # Two blocks, and episodes that cannot end within the test (no auto-reset).
    return EnvConfig(
        seed=seed, scene=SceneConfig(panda=PandaConfig(arm_drive=arm_drive)),
        curriculum=CurriculumConfig(mode="fixed", objects_initial=2.0, objects_final=2.0),
        task=TaskConfig(steps_per_object=1000, idle_steps=1000, steps_after_success=1000),
    )


@pytest.fixture(scope="module", params=["step", "ramp"])
def env(request):
    return make_env(2, device="cpu", config=config(arm_drive=request.param))


def obs_dict(obs) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in obs.as_dict().items()}


def quat_angle(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Rotation angle between unit quaternions (..., 4), sign-blind [rad].

    ``4 asin(|a - b| / 2)`` (|a - b| = 2 sin(angle / 4)), not ``2 acos(a . b)``, which cannot
    resolve angles below ~7e-4 rad in float32.
    """
    a, b = a.double(), b.double()
    chord = torch.minimum((a - b).norm(dim=-1), (a + b).norm(dim=-1))
    return 4.0 * torch.asin((0.5 * chord).clamp(max=1.0))


def mirror_deviation(obs: dict[str, torch.Tensor], src: int = 0, dst: int = 1) -> dict[str, float]:
    """Largest deviation of world ``dst``'s observation from M(world ``src``'s), by quantity."""
    mirrored = mirror_observation({k: v[src] for k, v in obs.items()})
    got = {k: v[dst] for k, v in obs.items()}
    active = got["object_mask"] > 0
    robot, want = got["robot"], mirrored["robot"]
    return {
        "tcp_pos": float((robot[:, :3] - want[:, :3]).abs().max()),
        "tcp_vel": float((robot[:, 3:6] - want[:, 3:6]).abs().max()),
        "finger": float((robot[:, 6] - want[:, 6]).abs().max()),
        "obj_pos": float((got["objects"][active, :3] - mirrored["objects"][active, :3]).abs().max()),
        "obj_rot": float(quat_angle(got["objects"][active, 3:], mirrored["objects"][active, 3:]).max()),
        "goal": float((got["desired_goal"] - mirrored["desired_goal"]).abs().max()),
        "all_keys": max(float((got[k] - mirrored[k]).abs().max()) for k in got),
    }


def assert_within_bounds(dev: dict[str, float], where: str):
    for key, tol in (("tcp_pos", POS_TOL), ("finger", POS_TOL), ("obj_pos", POS_TOL), ("goal", POS_TOL),
                     ("obj_rot", QUAT_TOL), ("tcp_vel", VEL_TOL)):
        assert dev[key] <= tol, f"{where}: {key} deviates by {dev[key]:.2e} > {tol}"


def grasp_actions(obs: dict[str, torch.Tensor], step: int, world: int = 0, gain: float = 1.5) -> torch.Tensor:
    """(8,) scripted actions: each arm goes for the first block on its own table, closes, lifts.

    A proportional TCP controller (full action = 0.2 m); arms without a block sway. The gain leads
    the step arm drive's target past the waypoint (it covers ~60 % of a step); the ramp drive reaches
    its target, so it needs 1.0 (:func:`controller_gain`).
    """
    phase = next(name for end, name in TIMELINE if step < end)
    robot, objects, mask = obs["robot"][world], obs["objects"][world], obs["object_mask"][world]
    a = torch.zeros(8)
    for arm in range(2):
        side = -1.0 if arm == 0 else 1.0  # arm 0's table is at -x
        mine = [k for k in range(len(mask)) if mask[k] > 0 and side * objects[k, 0] > 0]
        tcp = robot[arm, :3]
        if mine:
            block = objects[mine[0], :3]
            # TCP 8 mm above the block centre: pads on the block's upper half, clear of the table.
            lift = {"above": 0.10, "descend": 0.008, "close": 0.008, "lift": 0.15}[phase]
            target, finger = block + torch.tensor([0.0, 0.0, lift]), (-1.0 if phase in ("close", "lift") else 1.0)
        else:
            target, finger = tcp + torch.tensor([0.05 * math.sin(step), 0.05, 0.0]), 0.0
        a[4 * arm: 4 * arm + 3] = ((target - tcp) / 0.2 * gain).clamp(-1.0, 1.0)
        a[4 * arm + 3] = finger
    return a


def controller_gain(env) -> float:
    return 1.0 if env.config.scene.panda.arm_drive == "ramp" else 1.5


def run_mirrored(env, obs: dict[str, torch.Tensor], first_step: int, last_step: int, gen: torch.Generator):
    """Step world 0 with scripted (noisy) actions ``a`` and world 1 with ``M(a)``; check every step.

    Returns the last observation and the per-step deviations ``[(step, dev, rewards)]``.
    """
    rows = []
    for step in range(first_step, last_step):
        a = grasp_actions(obs, step, gain=controller_gain(env)) + 0.05 * torch.randn(8, generator=gen)
        out, reward, terminated, truncated, info = env.step(torch.stack((a, mirror_actions(a))))
        obs = obs_dict(out)
        dev = mirror_deviation(obs)
        rows.append((step, dev, reward.tolist()))
        # (c) rewards, success and episode ends agree; nothing ended (no auto-reset in the test).
        assert reward[0] == reward[1], f"step {step}: rewards {reward.tolist()}"
        assert bool(info["success"][0]) == bool(info["success"][1]), f"step {step}: success differs"
        assert not terminated.any() and not truncated.any(), f"step {step}: an episode ended"
        assert_within_bounds(dev, f"step {step}")
    return obs, rows


def format_rows(rows) -> str:
    keys = ("tcp_pos", "tcp_vel", "finger", "obj_pos", "obj_rot")
    lines = ["step " + " ".join(f"{k:>9s}" for k in keys) + "  reward"]
    for step, dev, reward in rows:
        lines.append(f"{step:4d} " + " ".join(f"{dev[k]:9.2e}" for k in keys) + f"  {reward}")
    return "\n".join(lines)


def goals_above_blocks(env, height: float = 0.12):
    """Goal of each block in play in world 0: ``height`` above where it lies (the lift passes it)."""
    goals = env.episode.goals.numpy()
    active = env.sim.object_active.numpy()[0] > 0
    q = env.sim.state_0.joint_q.numpy()
    starts = env.sim.scene.indices.object_q_start.numpy()[0]
    goals[0, active] = q[starts[active, None] + np.arange(3)] + np.array([0.0, 0.0, height], dtype=np.float32)
    env.episode.goals.assign(goals)


# ---- (a) the mirrored world -----------------------------------------------------------------
def test_mirrored_world_observes_M_of_source(env):
    views = env.reset()
    mirror_world(env, 0, 1)
    obs = obs_dict(views)
    mirrored = mirror_observation({k: v[0] for k, v in obs.items()})
    for key, value in mirrored.items():
        assert torch.allclose(obs[key][1], value, atol=1e-4, rtol=0.0), f"{key}: {(obs[key][1] - value).abs().max()}"
    assert obs["object_mask"][1].sum() >= 1


def test_same_joint_angles_give_half_turned_arms(env):
    """The claim behind mirroring arms by swapping joint coordinates: TCP poses (our DH FK) and every
    arm body pose (Newton's FK of the model) of the mirror are the half-turned poses of the source."""
    env.reset()
    mirror_world(env, 0, 1)
    tcp = env.ik.tcp_pose.numpy()  # (N, 2, 7) p, q (x y z w)
    for arm in range(2):
        src = tcp[0, 1 - arm]
        np.testing.assert_allclose(tcp[1, arm, :3], half_turn(src[:3]), atol=1e-5)
        q_want, q_got = half_turn_quat(src[3:]), tcp[1, arm, 3:]
        assert min(np.abs(q_got - q_want).max(), np.abs(q_got + q_want).max()) < 1e-5
    # Newton's own forward kinematics: every link, hand and finger body.
    idx = env.sim.scene.indices
    body_q = env.sim.state_0.body_q.numpy()
    arms = [np.asarray(a.bodies) for a in idx.local["arms"]]
    for arm in range(2):
        src = body_q[arms[1 - arm]]
        dst = body_q[arms[arm] + idx.bodies_per_world]
        np.testing.assert_allclose(dst[:, :3], half_turn(src[:, :3]), atol=1e-5)
        q_want = half_turn_quat(src[:, 3:])
        err = np.minimum(np.abs(dst[:, 3:] - q_want).max(-1), np.abs(dst[:, 3:] + q_want).max(-1))
        assert err.max() < 1e-5, f"arm {arm} body orientations differ by {err.max()}"
    # The held TCP orientation written by the mirror is the env's own rule for the mirrored bases.
    want = down_targets(env.sim).numpy()[1]
    got = env.episode.tcp_target_rot.numpy()[1]
    assert np.minimum(np.abs(got - want).max(-1), np.abs(got + want).max(-1)).max() < 1e-5


def test_mirror_state_is_an_involution(env):
    env.reset()
    s = read_world_state(env, 0)
    starts = local_dof_starts(env, 0)
    twice = mirror_world_state(mirror_world_state(s, *starts), *starts)
    diff = world_state_difference(s, twice)
    assert max(diff.values()) == 0.0, diff


def throw_block(env, world: int = 0) -> int:
    """Lift world ``world``'s first block 15 cm and give it a linear and angular velocity; returns its slot."""
    s = read_world_state(env, world)
    k = int(np.flatnonzero(s.object_active)[0])
    s.object_q[k, 2] += 0.15
    s.object_qd[k] = (0.4, -0.3, 0.8, 3.0, -2.0, 6.0)  # v_com [m/s], omega [rad/s], world frame
    write_world_state(env, world, s)
    return k


def test_thrown_block_is_mirrored_with_newton_velocity_convention(env):
    """A block flying and spinning: Newton's FK body twists (v_com, omega, world) of the mirror are
    the half-turned twists of the source, and the flight stays mirrored (a wrong velocity rule
    shows up here at once: the block spins about a tilted axis and drifts off)."""
    views = env.reset()
    k = throw_block(env)
    mirror_world(env, 0, 1)
    bodies = env.sim.scene.indices.object_body.numpy()[:, k]
    qd = env.sim.state_0.body_qd.numpy()[bodies]
    np.testing.assert_allclose(qd[1, :3], half_turn(qd[0, :3]), atol=1e-6)
    np.testing.assert_allclose(qd[1, 3:], half_turn(qd[0, 3:]), atol=1e-6)
    gen = torch.Generator().manual_seed(3)
    _, rows = run_mirrored(env, obs_dict(views), 0, 4, gen)
    print("\nthrown block, max deviation per step:\n" + format_rows(rows))


# ---- (b), (c) equivariant dynamics -------------------------------------------------------------
def test_dynamics_are_equivariant_through_a_grasp(env):
    views = env.reset()
    goals_above_blocks(env)
    mirror_world(env, 0, 1)  # copies the goals and recomputes every world's observation
    start = obs_dict(views)
    obs, rows = run_mirrored(env, start, 0, STEPS, torch.Generator().manual_seed(1))
    print("\nworld 1 vs M(world 0), max deviation per step:\n" + format_rows(rows))
    assert env.episode.episode_step.numpy().tolist() == [STEPS, STEPS], "an auto-reset happened"
    active = obs["object_mask"][0] > 0
    rise = (obs["objects"][0, :, 2] - start["objects"][0, :, 2])[active]
    assert rise.max() > 0.05, f"the scripted grasp lifted nothing (rise {rise.tolist()})"
    rewards = {r[0] for _, _, r in rows}
    assert len(rewards) > 1, f"reward never changed ({rewards}); (c) would be vacuous"


def test_dynamics_are_equivariant_from_mid_episode(env):
    """Mirror while blocks are lifted (velocities and solver warm start nonzero), then go on."""
    views = env.reset()
    gen = torch.Generator().manual_seed(2)
    obs = obs_dict(views)
    for step in range(16):
        a = grasp_actions(obs, step, gain=controller_gain(env)) + 0.05 * torch.randn(8, generator=gen)
        obs = obs_dict(env.step(torch.stack((a, a)))[0])
    mirror_world(env, 0, 1)
    _, rows = run_mirrored(env, obs_dict(views), 16, STEPS, gen)
    print("\nmirrored at step 16, max deviation per step:\n" + format_rows(rows))


def test_copy_is_exact(env):
    """Control for the bounds above: an identical copy stepped with the same actions stays bit-exact
    (worlds are independent and deterministic), so the mirror's deviations are float32 rounding
    of a differently posed but equivalent world, amplified by contact events."""
    views = env.reset()
    write_world_state(env, 1, read_world_state(env, 0))
    gen = torch.Generator().manual_seed(1)
    obs = obs_dict(views)
    for step in range(16):
        a = grasp_actions(obs, step, gain=controller_gain(env)) + 0.05 * torch.randn(8, generator=gen)
        obs = obs_dict(env.step(torch.stack((a, a)))[0])
        for key, value in obs.items():
            assert torch.equal(value[0], value[1]), f"step {step}: {key} differs in an exact copy"
