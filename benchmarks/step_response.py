"""TCP step response of the arms in free space: how far a full action moves the TCP per control step,
against the kinematic ceiling of the joint speed limits.

Three worlds, each moving both arms (mirror images) along one axis: x (across the gap), y (along the
table), z (down), ``--full-steps`` control steps of full action then 5 of none. Prints the displacement
along the axis per step, how far the TCP came back from its farthest point, the largest joint speed
over the datasheet limit at any substep, and the ceiling: the fastest TCP speed along the axis, hand
orientation held, with every joint within the IK's speed cap (minimum-norm joint rates, and the best
use of the arm's redundancy when SciPy is installed), from a finite-difference Jacobian of the TCP.
The target: >= 0.15 m per full-action step with <= 1 cm overshoot.

    python -m benchmarks.step_response [--arm-drive step|ramp] [--filter 1.0] [--full-steps 2]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
import warp as wp

from benchmarks.arm_speed_ceiling import ceilings


def tcp_jacobian(env, world: int, arm: int) -> np.ndarray:
    """(6, 7) Jacobian of arm ``arm``'s TCP (position, rotation vector) by central differences of the env's FK."""
    q = env.sim.state_0.joint_q.numpy()
    start = int(env.sim.scene.indices.arm_q_start.numpy()[world, arm])
    h, J = 1e-4, np.zeros((6, 7))

    def pose(qq):
        env.sim.state_0.joint_q.assign(qq)
        x = env.ik.forward().numpy()[world, arm].astype(float)
        return x[:3], np.array(wp.quat_to_matrix(wp.quat(*x[3:]))).reshape(3, 3)

    for i in range(7):
        plus, minus = q.copy(), q.copy()
        plus[start + i] += h
        minus[start + i] -= h
        (p1, R1), (p0, R0) = pose(plus), pose(minus)
        dR = R1 @ R0.T
        J[:3, i] = (p1 - p0) / (2 * h)
        J[3:, i] = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / (4 * h)
    env.sim.state_0.joint_q.assign(q)
    env.ik.forward()
    return J


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arm-drive", choices=("step", "ramp"), default=None, help="PandaConfig.arm_drive (default: its default)")
    parser.add_argument("--filter", type=float, default=None, help="ActionConfig.target_filter (default: the config's)")
    parser.add_argument("--full-steps", type=int, default=2, help="full-action steps (a third one down reaches the table)")
    args = parser.parse_args(argv)
    import scenes.panda as panda
    from bimanual_newton import ActionConfig, CurriculumConfig, EnvConfig, TaskConfig, make_env
    from scenes.config import PandaConfig, SceneConfig

    pcfg = PandaConfig() if args.arm_drive is None else PandaConfig(arm_drive=args.arm_drive)
    action = ActionConfig() if args.filter is None else ActionConfig(target_filter=args.filter)
    cfg = EnvConfig(scene=SceneConfig(panda=pcfg), action=action,
                    task=TaskConfig(steps_per_object=1000, idle_steps=1000, start_pose="ready", start_in_hand_prob=0.0),
                    curriculum=CurriculumConfig(mode="fixed", objects_initial=1.0, objects_final=1.0))
    env = make_env(3, device="cpu", config=cfg)
    env.reset()
    sim = env.sim
    axes = np.eye(3) * np.array([[1.0], [1.0], [-1.0]])  # +x (towards the gap for arm 0), +y, -z
    mirror = np.array([-1.0, -1.0, 1.0])  # arm 1 moves as arm 0's mirror image
    limit = np.array(panda.JOINT_VELOCITY_LIMIT)
    capped = env.ik.max_joint_step if pcfg.arm_drive == "step" else sim.max_joint_step  # the IK's or the profile's
    cap = capped.numpy() / sim.config.control_dt  # joint speed cap [rad/s]
    J = tcp_jacobian(env, 0, 0)
    dofs = sim.scene.indices.arm_dof_start.numpy()[..., None] + np.arange(7)
    peak = [0.0]
    solver_step = sim.solver.step

    def step_and_watch(state_in, state_out, *a, **k):
        solver_step(state_in, state_out, *a, **k)
        peak[0] = max(peak[0], float((np.abs(state_out.joint_qd.numpy()[dofs]) / limit).max()))

    sim.solver.step = step_and_watch
    path = [env.ik.forward().numpy()[..., :3].copy()]
    for i in range(args.full_steps + 5):
        a = np.zeros((3, 2, 4), np.float32)
        if i < args.full_steps:
            a[:, 0, :3], a[:, 1, :3] = axes, axes * mirror
        env.step(torch.from_numpy(a.reshape(3, 8)))
        path.append(env.ik.forward().numpy()[..., :3].copy())
    path = np.array(path)
    dt = sim.config.control_dt
    print(f"arm drive {pcfg.arm_drive}, filter {cfg.action.target_filter}, joint speed cap / datasheet "
          f"{float((cap / limit).max()):.2f}")
    for w, name in enumerate(("x", "y", "-z")):
        along = (path[:, w, 0] - path[0, w, 0]) @ axes[w]
        min_norm, best = ceilings(J, axes[w], cap)
        best_text = "n/a (no SciPy)" if best is None else f"{best * dt:.3f}"
        print(f"{name:>2}: per step {np.round(np.diff(along), 3).tolist()}  came back {along.max() - along[-1]:.3f} m  "
              f"ceiling per step: min-norm {min_norm * dt:.3f}, best {best_text}")
    print(f"largest joint speed / datasheet limit at any substep {peak[0]:.2f}")


if __name__ == "__main__":
    main()
