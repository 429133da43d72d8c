"""How fast can the Panda's TCP move at all? The joint-speed ceiling over the workspace.

For TCP positions on a grid in front of one arm (its base frame: forward = along the tables, lateral
= across the gap, hand pointing down, solved by DLS IK from the ready pose), the largest TCP speed
along each axis with the hand's orientation held and every joint within its datasheet speed: a linear
program over the arm's 7 joint rates (SciPy), or the minimum-norm joint rates without SciPy. Printed
per 0.1 s control step, the unit of the target of 0.15 m per full-action step.

    python -m benchmarks.arm_speed_ceiling
"""

from __future__ import annotations

import argparse

import numpy as np

from scenes.panda import FLANGE_D, HAND_YAW, JOINT_LOWER, JOINT_UPPER, JOINT_VELOCITY_LIMIT, PANDA_DH, TCP_OFFSET
from scenes.scene import READY_Q


def _rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _trans(x: float, y: float, z: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def tcp_pose(q: np.ndarray) -> np.ndarray:
    """4x4 TCP pose in the base frame (modified DH)."""
    T = np.eye(4)
    for (a, d, alpha), qi in zip(PANDA_DH, q):
        T = T @ _rot_x(alpha) @ _trans(a, 0, 0) @ _rot_z(qi) @ _trans(0, 0, d)
    return T @ _trans(0, 0, FLANGE_D) @ _rot_z(HAND_YAW) @ _trans(0, 0, TCP_OFFSET)


def jacobian(q: np.ndarray) -> np.ndarray:
    """(6, 7) TCP Jacobian (linear velocity, angular velocity) by finite differences."""
    T, J, h = tcp_pose(q), np.zeros((6, 7)), 1e-6
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = h
        M = tcp_pose(q + dq)
        dR = M[:3, :3] @ T[:3, :3].T
        J[:3, i] = (M[:3, 3] - T[:3, 3]) / h
        J[3:, i] = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / (2 * h)
    return J


def solve_ik(p: np.ndarray, R: np.ndarray, q0: np.ndarray, iterations: int = 200) -> tuple[np.ndarray, float]:
    """DLS IK to position ``p`` and rotation ``R``: joint angles and the remaining position error [m]."""
    q = q0.copy()
    for _ in range(iterations):
        T = tcp_pose(q)
        E = R @ T[:3, :3].T
        e = np.r_[p - T[:3, 3], 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])]
        J = jacobian(q)
        q = np.clip(q + J.T @ np.linalg.solve(J @ J.T + 0.05 ** 2 * np.eye(6), e), JOINT_LOWER, JOINT_UPPER)
    return q, float(np.linalg.norm(tcp_pose(q)[:3, 3] - p))


def ceilings(J: np.ndarray, direction: np.ndarray, max_rate: np.ndarray) -> tuple[float, float | None]:
    """Largest TCP speed along ``direction``, orientation held, |joint rates| <= ``max_rate`` [m/s]:
    (with the minimum-norm joint rates, with the best use of the redundancy; None without SciPy)."""
    target = np.r_[direction, 0.0, 0.0, 0.0]
    min_norm = float(1.0 / np.max(np.abs(np.linalg.pinv(J) @ target) / max_rate))
    try:
        from scipy.optimize import linprog
    except ImportError:
        return min_norm, None
    res = linprog(c=np.r_[np.zeros(7), -1.0], A_eq=np.c_[J, -target], b_eq=np.zeros(6),
                  bounds=[(-r, r) for r in max_rate] + [(0.0, None)])
    return min_norm, float(res.x[-1]) if res.success else float("nan")


def ceiling(J: np.ndarray, direction: np.ndarray, max_rate: np.ndarray) -> float:
    """The best of :func:`ceilings`, or without SciPy the minimum-norm one (a lower bound, within 3 % here)."""
    min_norm, best = ceilings(J, direction, max_rate)
    return min_norm if best is None else best


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--control-dt", type=float, default=0.1, help="control period [s]")
    args = parser.parse_args(argv)
    q_ready = np.array(READY_Q[:7])
    ready = tcp_pose(q_ready)
    axes = {"forward (along the tables)": [1.0, 0.0, 0.0], "lateral (across the gap)": [0.0, 1.0, 0.0],
            "down": [0.0, 0.0, -1.0]}
    found = {name: [] for name in axes}
    rate = np.array(JOINT_VELOCITY_LIMIT)
    poses = 0
    for forward in np.linspace(0.35, 0.65, 4):
        for lateral in np.linspace(-0.2, 0.2, 5):
            for height in (-0.15, -0.05, 0.05):  # relative to the ready pose's TCP (0.22 m above the base)
                q, error = solve_ik(np.array([forward, lateral, ready[2, 3] + height]), ready[:3, :3], q_ready)
                if error > 2e-3:
                    continue
                poses += 1
                J = jacobian(q)
                for name, d in axes.items():
                    found[name].append(ceiling(J, np.array(d), rate) * args.control_dt)
    print(f"TCP speed ceiling per {args.control_dt:g} s step over {poses} reachable poses (datasheet joint speeds):")
    for name, v in found.items():
        v = np.array(v)
        print(f"  {name:28s} median {np.nanmedian(v):.3f} m, range {np.nanmin(v):.3f}-{np.nanmax(v):.3f} m, "
              f">= 0.15 m in {np.mean(v >= 0.15):.0%} of poses")


if __name__ == "__main__":
    main()
