"""TCP step response of the arms in free space: how far a full action moves the TCP per control step.

Three worlds, each moving both arms (mirror images) along one axis: x (across the gap), y (along the
table), z (down), 3 control steps of full action then 5 of none. Prints the displacement along the
axis per step and the largest joint speed over the datasheet limit seen at a step's end. Issue 10
item 5 asks for >= 0.15 m per full-action step with <= 1 cm overshoot, joint speeds within limits.

    python -m benchmarks.step_response [--filter 1.0] [--kd-scale 0.35]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--filter", type=float, default=None, help="ActionConfig.target_filter (default: the config's)")
    parser.add_argument("--kd-scale", type=float, default=1.0, help="scale the arm joints' PD damping (what-if)")
    args = parser.parse_args(argv)
    import scenes.panda as panda
    from bimanual_newton import ActionConfig, CurriculumConfig, EnvConfig, TaskConfig, make_env

    panda.ARM_KD = tuple(v * args.kd_scale for v in panda.ARM_KD)  # read when the scene is built
    action = ActionConfig() if args.filter is None else ActionConfig(target_filter=args.filter)
    cfg = EnvConfig(task=TaskConfig(steps_per_object=1000, idle_steps=1000, start_pose="ready", start_in_hand_prob=0.0),
                    action=action, curriculum=CurriculumConfig(mode="fixed", objects_initial=1.0, objects_final=1.0))
    env = make_env(3, device="cpu", config=cfg)
    env.reset()
    axes = np.eye(3)[[0, 1, 2]] * np.array([[1.0], [1.0], [-1.0]])  # +x (towards the gap for arm 0), +y, -z
    mirror = np.array([-1.0, -1.0, 1.0])  # arm 1 moves as arm 0's mirror image
    limit = np.array(panda.JOINT_VELOCITY_LIMIT)
    dofs = env.sim.scene.indices.arm_dof_start.numpy()[..., None] + np.arange(7)
    path, speed = [env.ik.forward().numpy()[..., :3].copy()], 0.0
    for i in range(8):
        a = np.zeros((3, 2, 4), np.float32)
        if i < 3:
            a[:, 0, :3], a[:, 1, :3] = axes, axes * mirror
        env.step(torch.from_numpy(a.reshape(3, 8)))
        path.append(env.ik.forward().numpy()[..., :3].copy())
        speed = max(speed, float((np.abs(env.sim.state_0.joint_qd.numpy()[dofs]) / limit).max()))
    path = np.array(path)
    for w, name in enumerate(("x", "y", "-z")):
        along = (path[:, w, 0] - path[0, w, 0]) @ axes[w]
        print(f"{name:>2}: per step {np.round(np.diff(along), 3).tolist()}  overshoot {along.max() - along[-1]:.3f} m")
    print(f"filter {cfg.action.target_filter}, kd x{args.kd_scale}: largest joint speed / limit at a step's end {speed:.2f}")


if __name__ == "__main__":
    main()
