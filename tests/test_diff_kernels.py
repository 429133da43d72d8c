"""Gradients of our kernels on ``wp.Tape`` against central finite differences.

Every kernel on the differentiable path (actions -> TCP targets -> IK joint targets, joint state ->
TCP poses -> observations, the smooth task loss) runs on random inputs of a few worlds, its outputs
are reduced with random weights ``L = sum(w * out)``, and the tape's gradient of ``L`` along a
random input direction ``v`` is compared with ``(L(x + eps v) - L(x - eps v)) / 2 eps``.

Precision: our kernels are float32 (``wp.vec3``, ``wp.transform``; no float64 overloads), so the
finite differences are taken in float32 with eps = 1e-3 (input units: m, rad) and L is summed in
float64 on the host. Rounding then costs ~1e-7 / 1e-3 = 1e-4 of a unit derivative and the
truncation ~eps^2 = 1e-6, inside the 1e-3 relative tolerance. Inputs stay away from kinks (clamps,
joint limits, quaternion sign flips) so that the functions are smooth within eps.

The mirror map is torch (``bimanual_newton.mirror``): ``torch.autograd.gradcheck`` in float64.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import warp as wp

from bimanual_newton import mirror
from kernels.actions import action_rule
from bimanual_newton.arm_ik import down_rotation_in_base
from bimanual_newton.config import ActionConfig
from kernels.layout import table_layout
from kernels.actions import action_inputs, apply_actions
from kernels.ik import ik_solver, tcp_ik_targets, tcp_poses
from kernels.loss import accumulate_task_loss
from kernels.observations import compute_observations, observation_layout, observations, update_tcp_motion
from scenes.config import SceneConfig
from scenes.panda import FLANGE_D, HAND_YAW, JOINT_LOWER, JOINT_UPPER, PANDA_DH, TCP_OFFSET
from scenes.scene import READY_Q, arm_base_xform

DEV = "cpu"
N, K = 3, 3
"""Worlds and object slots of the random inputs."""
EPS = 1e-3
RTOL = 1e-3


def fd_check(launch, inputs: dict[str, wp.array], outputs: dict[str, wp.array], seed: int, directions: int = 2,
             reference=None):
    """Compare tape gradients of ``sum(w * outputs)`` with central differences along random directions.

    ``launch()`` runs the kernel(s) on ``inputs``, writing ``outputs`` (it zeroes accumulated outputs
    itself). ``reference``: a float64 numpy twin ``{input name: values} -> {output name: values}``
    whose finite differences (eps 1e-6) replace the kernel's own float32 ones. Returns the worst
    relative error over inputs and directions.
    """
    rng = np.random.default_rng(seed)
    weights = {k: rng.normal(size=a.numpy().shape) for k, a in outputs.items()}
    eps = EPS if reference is None else 1e-6

    def reduced() -> float:
        launch()
        return float(sum((weights[k] * a.numpy().astype(np.float64)).sum() for k, a in outputs.items()))

    def perturbed(x, x0, dx) -> float:
        if reference is None:
            x.assign((x0 + dx).astype(np.float32))
            value = reduced()
            x.assign(x0)
            return value
        values = {k: a.numpy().astype(np.float64) for k, a in inputs.items()}
        values[next(k for k, a in inputs.items() if a is x)] = x0.astype(np.float64) + dx
        out = reference(values)
        return float(sum((weights[k] * out[k]).sum() for k in outputs))

    if reference is not None:  # the twin must compute what the kernel computes
        launch()
        want = reference({k: x.numpy().astype(np.float64) for k, x in inputs.items()})
        for k, a in outputs.items():
            np.testing.assert_allclose(a.numpy(), want[k], atol=2e-5, err_msg=k)
    tape = wp.Tape()
    with tape:
        launch()
    tape.backward(grads={a: wp.array(weights[k].astype(np.float32), dtype=a.dtype, device=DEV)
                         for k, a in outputs.items()})
    worst = 0.0
    for name, x in inputs.items():
        grad = x.grad.numpy().astype(np.float64)
        assert np.isfinite(grad).all(), name
        x0 = x.numpy().copy()
        for _ in range(directions):
            v = rng.normal(size=x0.shape)
            analytic = float((grad * v).sum())
            plus, minus = perturbed(x, x0, +eps * v), perturbed(x, x0, -eps * v)
            numeric = (plus - minus) / (2.0 * eps)
            # Floor: the typical size |grad| of a directional derivative along v ~ N(0, I), so that a
            # direction nearly orthogonal to the gradient is not judged by rounding noise alone.
            scale = max(abs(numeric), abs(analytic), 0.1 * float(np.linalg.norm(grad)))
            err = abs(numeric - analytic) / scale
            assert err <= RTOL, f"{name}: tape {analytic:.6g} vs finite difference {numeric:.6g} (rel {err:.2e})"
            worst = max(worst, err)
        assert np.abs(grad).max() > 0.0, f"{name}: gradient is zero everywhere"
    return worst


def arr(values, dtype, grad=False):
    return wp.array(np.asarray(values, np.float32), dtype=dtype, device=DEV, requires_grad=grad)


def iarr(values):
    return wp.array(np.asarray(values, np.int32), dtype=wp.int32, device=DEV)


# --- a tiny layout: N worlds x 2 arms of 9 coordinates, then K blocks of 7 -------------------
ARM_Q_START = np.array([[18 * w, 18 * w + 9] for w in range(N)], np.int32)
OBJ_Q_START = (18 * N + 7 * np.arange(N * K)).reshape(N, K).astype(np.int32)
NUM_COORDS = 18 * N + 7 * N * K
ACTIVE = np.array([[1, 0, 1], [1, 1, 0], [0, 1, 1]], np.int32)


def random_tcp_poses(rng, random_rotation: bool = False) -> wp.array:
    """(N, 2) TCP transforms with positions in +-0.5 m and identity (or random unit) rotations, with gradients."""
    tcp = np.zeros((N, 2, 7), np.float32)
    tcp[..., :3] = rng.uniform(-0.5, 0.5, (N, 2, 3))
    if random_rotation:
        quat = rng.normal(size=(N, 2, 4))
        tcp[..., 3:] = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    else:
        tcp[..., 6] = 1.0
    return arr(tcp, wp.transform, grad=True)


def random_joint_q(rng) -> np.ndarray:
    """Arm angles within 0.3 rad of the ready pose (inside the limits), fingers mid-travel, unit block quats with w > 0.3."""
    q = np.zeros(NUM_COORDS, np.float32)
    for w in range(N):
        for arm in range(2):
            s = ARM_Q_START[w, arm]
            q[s:s + 7] = np.asarray(READY_Q[:7]) + rng.uniform(-0.3, 0.3, 7)
            q[s + 7:s + 9] = rng.uniform(0.01, 0.03, 2)
    for s in OBJ_Q_START.ravel():
        q[s:s + 3] = rng.uniform(-0.5, 0.5, 3) + [0.0, 0.0, 0.45]
        quat = rng.normal(size=4)
        quat[3] = abs(quat[3]) + 1.0
        q[s + 3:s + 7] = quat / np.linalg.norm(quat)
    return q


def kinematics():
    """(dh, tcp_in_link7, joint_X_p (2N,), arm_root_joint (N, 2)) as ``ArmIK`` builds them."""
    dh = wp.array([wp.vec3(*row) for row in PANDA_DH], dtype=wp.vec3, device=DEV)
    tcp_in_link7 = wp.transform(wp.vec3(0.0, 0.0, FLANGE_D + TCP_OFFSET),
                                wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), HAND_YAW))
    bases = [arm_base_xform(SceneConfig(), arm, 0.1, dx=0.01 * w) for w in range(N) for arm in range(2)]
    joint_X_p = wp.array(bases, dtype=wp.transform, device=DEV)
    root = iarr(np.arange(2 * N).reshape(N, 2))
    return dh, tcp_in_link7, joint_X_p, root


# --- float64 twin of kernels.ik.solve_tcp_ik_kernel (quaternions x y z w), written from the DH table ------
def _qmul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


def _qrot(q, v):
    u, w = q[:3], q[3]
    return v * (2.0 * w * w - 1.0) + np.cross(u, v) * 2.0 * w + u * 2.0 * (u @ v)


def _about(axis, angle):
    return np.array([*(np.asarray(axis, float) * math.sin(0.5 * angle)), math.cos(0.5 * angle)])


def _compose(x, y):
    """(p, q) transforms: x * y."""
    return x[0] + _qrot(x[1], y[0]), _qmul(x[1], y[1])


def numpy_ik(base, q0, target_pos, target_rot, lower, upper, max_step, damping=0.05, iterations=4):
    """Joint targets of one arm: DLS steps from q0, clipped; the step scaled to ``max_step``."""
    tcp_in_link7 = (np.array([0.0, 0.0, FLANGE_D + TCP_OFFSET]), _about((0, 0, 1), HAND_YAW))
    q = q0.copy()
    for _ in range(iterations):
        x, axes, origins = base, [], []
        for (a, d, alpha), theta in zip(PANDA_DH, q):
            qa = _about((1, 0, 0), alpha)
            x = _compose(x, (np.array([a, 0.0, 0.0]) + _qrot(qa, np.array([0.0, 0.0, d])), _qmul(qa, _about((0, 0, 1), theta))))
            axes.append(_qrot(x[1], np.array([0.0, 0.0, 1.0])))
            origins.append(x[0])
        tcp = _compose(x, tcp_in_link7)
        e = _qmul(target_rot, np.array([-tcp[1][0], -tcp[1][1], -tcp[1][2], tcp[1][3]]))
        err = np.concatenate([target_pos - tcp[0], 2.0 * (-1.0 if e[3] < 0 else 1.0) * e[:3]])
        jac = np.stack([np.concatenate([np.cross(z, tcp[0] - o), z]) for z, o in zip(axes, origins)], axis=1)
        dq = jac.T @ np.linalg.solve(jac @ jac.T + damping ** 2 * np.eye(6), err)
        q = np.clip(q + dq, lower, upper)
    ratio = max(1.0, float(np.max(np.abs(q - q0) / max_step)))
    return np.clip(q0 + (q - q0) / ratio, lower, upper)


@pytest.mark.parametrize("max_joint_step", [10.0, 0.02], ids=["free-step", "scaled-step"])
def test_ik_gradient(max_joint_step):
    """IK joint targets w.r.t. the joint angles and the TCP target positions and orientations;
    ``scaled-step``: the velocity cap scales every step (the max over joints is then active)."""
    rng = np.random.default_rng(1)
    dh, tcp_in_link7, joint_X_p, root = kinematics()
    q = random_joint_q(rng)
    joint_q = arr(q, wp.float32, grad=True)
    pose = wp.zeros((N, 2), dtype=wp.transform, device=DEV)
    q_start = iarr(ARM_Q_START)
    # Targets 5-10 cm from the current TCP, orientations tilted from pointing down.
    tcp_poses(joint_q=joint_q, arm_q_start=q_start, arm_root_joint=root, joint_X_p=joint_X_p, dh=dh,
              tcp_in_link7=tcp_in_link7, tcp_pose=pose)
    p = pose.numpy()
    target_pos = arr(p[..., :3] + rng.uniform(-0.1, 0.1, (N, 2, 3)), wp.vec3, grad=True)
    rot = np.array([*down_rotation_in_base()])
    target_rot = arr(np.broadcast_to(rot, (N, 2, 4)) + rng.uniform(-0.1, 0.1, (N, 2, 4)), wp.quat, grad=True)
    targets = wp.zeros(NUM_COORDS, dtype=wp.float32, device=DEV, requires_grad=True)
    lower, upper = arr(JOINT_LOWER, wp.float32), arr(JOINT_UPPER, wp.float32)
    step = arr([max_joint_step] * 7, wp.float32)
    solver = ik_solver(dh=dh, tcp_in_link7=tcp_in_link7, joint_lower=lower, joint_upper=upper, max_joint_step=step,
                       damping=0.05, iterations=4)

    def launch():
        tcp_ik_targets(joint_q=joint_q, arm_q_start=q_start, arm_root_joint=root, joint_X_p=joint_X_p,
                       tcp_target_pos=target_pos, tcp_target_rot=target_rot, solver=solver, joint_target_q=targets)

    bases = joint_X_p.numpy().astype(np.float64)
    lo, hi = np.asarray(JOINT_LOWER), np.asarray(JOINT_UPPER)

    def reference(x):
        out = x["joint_target_q"].copy() if "joint_target_q" in x else np.zeros(NUM_COORDS)
        for w in range(N):
            for a in range(2):
                s = ARM_Q_START[w, a]
                base = bases[2 * w + a]
                out[s:s + 7] = numpy_ik((base[:3], base[3:]), x["joint_q"][s:s + 7], x["tcp_target_pos"][w, a],
                                        x["tcp_target_rot"][w, a], lo, hi, max_joint_step)
        return {"joint_target_q": out}

    # float32 differences of a 4-step DLS are too noisy for 1e-3 (its rounding, amplified by the
    # damped solve, is ~1e-6 rad): the finite differences are the float64 twin's.
    fd_check(launch, {"joint_q": joint_q, "tcp_target_pos": target_pos, "tcp_target_rot": target_rot},
             {"joint_target_q": targets}, seed=2, reference=reference)


def test_tcp_pose_gradient():
    rng = np.random.default_rng(3)
    dh, tcp_in_link7, joint_X_p, root = kinematics()
    joint_q = arr(random_joint_q(rng), wp.float32, grad=True)
    pose = wp.zeros((N, 2), dtype=wp.transform, device=DEV, requires_grad=True)

    def launch():
        tcp_poses(joint_q=joint_q, arm_q_start=iarr(ARM_Q_START), arm_root_joint=root, joint_X_p=joint_X_p, dh=dh,
                  tcp_in_link7=tcp_in_link7, tcp_pose=pose)

    fd_check(launch, {"joint_q": joint_q}, {"tcp_pose": pose}, seed=4)


def test_action_gradient():
    """Actions -> filtered, clipped TCP targets and finger targets, with the filter state in its own array."""
    rng = np.random.default_rng(5)
    a = ActionConfig(target_filter=0.5, finger_mode="absolute")  # a filter, so its state has a gradient
    cfg = SceneConfig()
    # TCPs well inside their workspace boxes (centre +-0.35 m, 0.02-0.32 m above the 0.4 m top).
    tcp = np.zeros((N, 2, 7), np.float32)
    tcp[..., 0] = np.array([-0.35, 0.35]) + rng.uniform(-0.1, 0.1, (N, 2))
    tcp[..., 1] = rng.uniform(-0.1, 0.1, (N, 2))
    tcp[..., 2] = 0.55 + rng.uniform(-0.05, 0.05, (N, 2))
    tcp[..., 6] = 1.0
    tcp_pose = arr(tcp, wp.transform, grad=True)
    prev = arr(tcp[..., :3] + rng.uniform(-0.02, 0.02, (N, 2, 3)), wp.vec3, grad=True)
    actions = arr(rng.uniform(-0.8, 0.8, (N, 8)), wp.float32, grad=True)
    target = wp.zeros((N, 2), dtype=wp.vec3, device=DEV, requires_grad=True)
    joint_target_q = wp.zeros(NUM_COORDS, dtype=wp.float32, device=DEV, requires_grad=True)
    gap = wp.full(N, 0.1, dtype=wp.float32, device=DEV)
    finger_q = wp.zeros(NUM_COORDS, dtype=wp.float32, device=DEV)
    inputs = action_inputs(rule=action_rule(a, control_dt=0.02), layout=table_layout(cfg), table_gap=gap,
                           tcp_vel=wp.zeros((N, 2), dtype=wp.vec3, device=DEV), arm_q_start=iarr(ARM_Q_START))

    def launch():
        apply_actions(actions=actions, tcp_pose=tcp_pose, inputs=inputs, joint_q=finger_q,
                      tcp_target=target, joint_target_q=joint_target_q, tcp_target_prev=prev,
                      finger_target_prev=finger_q)

    fd_check(launch, {"actions": actions, "tcp_pose": tcp_pose, "tcp_target_prev": prev},
             {"tcp_target": target, "joint_target_q": joint_target_q}, seed=6)


def test_tcp_motion_gradient():
    """TCP velocity from this and the previous TCP position (previous position in its own array)."""
    rng = np.random.default_rng(7)
    tcp_pose = random_tcp_poses(rng)
    prev_in = arr(rng.uniform(-0.5, 0.5, (N, 2, 3)), wp.vec3, grad=True)
    prev, vel, target = (wp.zeros((N, 2), dtype=wp.vec3, device=DEV, requires_grad=True) for _ in range(3))

    def launch():
        update_tcp_motion(tcp_pose=tcp_pose, reset_mask=iarr([0, 1, 0]), update_unmasked=True, inv_control_dt=10.0,
                          tcp_prev=prev, tcp_vel=vel, tcp_target=target, tcp_prev_in=prev_in)

    fd_check(launch, {"tcp_pose": tcp_pose, "tcp_prev_in": prev_in},
             {"tcp_prev": prev, "tcp_vel": vel, "tcp_target": target}, seed=8)


@pytest.mark.parametrize("hide_partner_arm", [False, True])
def test_observation_gradient(hide_partner_arm):
    rng = np.random.default_rng(9)
    tcp_pose = random_tcp_poses(rng, random_rotation=True)
    tcp_vel = arr(rng.normal(size=(N, 2, 3)), wp.vec3, grad=True)
    joint_q = arr(random_joint_q(rng), wp.float32, grad=True)
    goals = arr(rng.uniform(-0.5, 0.5, (N, K, 3)), wp.vec3, grad=True)

    def z(*shape):
        return wp.zeros(shape, dtype=wp.float32, device=DEV, requires_grad=True)

    out = dict(robot=z(N, 2, 7), objects=z(N, K, 7), desired=z(N, K, 3), achieved=z(N, K, 3), mask=z(N, K),
               tokens=z(N, K, 24), policy=z(N, 14 + 10 * K))

    layout = observation_layout(arm_q_start=iarr(ARM_Q_START), object_q_start=iarr(OBJ_Q_START),
                                object_active=iarr(ACTIVE), table_top=0.4, hide_partner_arm=hide_partner_arm)

    def launch():
        compute_observations(tcp_pose=tcp_pose, tcp_vel=tcp_vel, joint_q=joint_q, goals=goals, layout=layout,
                             out=observations(**out))

    fd_check(launch, {"tcp_pose": tcp_pose, "tcp_vel": tcp_vel, "joint_q": joint_q, "goals": goals}, out, seed=10)


def test_task_loss_gradient():
    rng = np.random.default_rng(11)
    tcp_pose = random_tcp_poses(rng)
    tcp_goal = arr(rng.uniform(-0.5, 0.5, (N, 2, 3)), wp.vec3, grad=True)
    joint_q = arr(random_joint_q(rng), wp.float32, grad=True)
    object_goal = arr(rng.uniform(-0.5, 0.5, (N, K, 3)), wp.vec3, grad=True)
    loss = wp.zeros(N, dtype=wp.float32, device=DEV, requires_grad=True)

    def launch():
        loss.zero_()
        accumulate_task_loss(tcp_pose=tcp_pose, tcp_goal=tcp_goal, tcp_weight=1.0, joint_q=joint_q,
                             object_q_start=iarr(OBJ_Q_START), object_active=iarr(ACTIVE), object_goal=object_goal,
                             object_weight=0.5, delta=0.05, loss=loss)

    fd_check(launch, {"tcp_pose": tcp_pose, "tcp_goal": tcp_goal, "joint_q": joint_q, "object_goal": object_goal},
             {"loss": loss}, seed=12)
    # The value, written out for world 0: pseudo-Huber of both TCP distances and the active blocks' (slots 0, 2).
    launch()
    q = joint_q.numpy()

    def huber(d):
        return 0.05 * (math.sqrt(1.0 + float(d @ d) / 0.05 ** 2) - 1.0)

    tcp = tcp_pose.numpy()
    expected = sum(huber(tcp[0, a, :3] - tcp_goal.numpy()[0, a]) for a in range(2))
    expected += sum(0.5 * huber(q[OBJ_Q_START[0, k]:OBJ_Q_START[0, k] + 3] - object_goal.numpy()[0, k]) for k in (0, 2))
    assert loss.numpy()[0] == pytest.approx(expected, rel=1e-5)


# --- the mirror map (torch) ---------------------------------------------------------------------
MIRROR_FUNCTIONS = {
    "robot": (mirror.mirror_robot, (4, 2, 7)),
    "objects": (mirror.mirror_objects, (4, K, 7)),
    "tokens": (mirror.mirror_tokens, (4, K, 24)),
    "policy": (lambda x: mirror.mirror_policy_obs(x, K), (4, 14 + 10 * K)),
    "actions": (mirror.mirror_actions, (4, 8)),
}


@pytest.mark.parametrize("name", sorted(MIRROR_FUNCTIONS))
def test_mirror_gradient(name):
    """gradcheck (float64 finite differences), and M's Jacobian is a signed permutation: every output
    has exactly one input with derivative +-1 (the map only swaps and negates)."""
    fn, shape = MIRROR_FUNCTIONS[name]
    gen = torch.Generator().manual_seed(13)
    x = torch.randn(shape, dtype=torch.float64, generator=gen)
    x = x + 0.5 * torch.sign(x)  # away from 0, where the canonical quaternion's sign rule flips
    x.requires_grad_(True)
    assert torch.autograd.gradcheck(fn, (x,), eps=1e-6, atol=1e-8)
    jac = torch.autograd.functional.jacobian(lambda y: fn(y.view(shape)).reshape(-1), x.detach().reshape(-1))
    assert torch.equal(jac.abs().sum(dim=1), torch.ones(jac.shape[0], dtype=torch.float64))
    assert torch.equal(jac.abs().sum(dim=0), torch.ones(jac.shape[1], dtype=torch.float64))
