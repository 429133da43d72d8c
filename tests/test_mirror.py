"""The mirror map M (bimanual_newton.mirror): involution, geometry, the observation kernel's sign rule, autograd.

CPU only, no scene build: runs in seconds (plus one small Warp compile).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import warp as wp

from bimanual_newton import mirror as M
from kernels.observations import canonical_quat as canonical_quat_wp
from scenes.config import SceneConfig
from scenes.layout import NUM_ARMS
from scenes.scene import arm_base_xform
from scenes.spaces import ACTION_DIM, GOAL_DIM, OBJ_POS, OBJ_QUAT, OBJECT_DIM, ROBOT_DIM, TOKEN_DIM, policy_dim

K = 5
HALF_TURN_Z = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))
Q_Z180 = torch.tensor([0.0, 0.0, 1.0, 0.0], dtype=torch.float64)  # x y z w


def edge_quats(dtype=torch.float32) -> torch.Tensor:
    """Quaternions at and near the canonicalization ties (w, z, y zero or tiny, either sign)."""
    h = math.sqrt(0.5)
    rows = [
        (0, 0, 0, 1), (0, 0, 0, -1), (1, 0, 0, 0), (-1, 0, 0, 0), (0, 1, 0, 0), (0, -1, 0, 0),
        (0, 0, 1, 0), (0, 0, -1, 0), (h, 0, h, 0), (h, 0, -h, 0), (-h, h, 0, 0), (0.6, -0.8, 0, 0),
        (0.6, 0, 0, 0.8), (0, 0.6, 0, 0.8), (0, 0, 0.6, -0.8), (0.6, 0, 0, -0.8), (0, -0.6, 0, -0.8),
        (0.5, 0.5, 0.5, 1e-8), (0.5, 0.5, 0.5, -1e-8), (0.5, -0.5, 1e-9, 0), (-0.5, 0.5, -1e-9, 0),
        (0.3, -0.4, 0, 1e-30), (0.3, -0.4, 0, -0.0), (0, 0, -0.0, -0.0),
    ]
    q = torch.tensor(rows, dtype=torch.float64)
    return (q / q.norm(dim=-1, keepdim=True).clamp_min(1e-300)).to(dtype)  # unit; exact zeros stay zero


def random_quats(n: int, gen: torch.Generator, dtype=torch.float32) -> torch.Tensor:
    q = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    return torch.cat((q / q.norm(dim=-1, keepdim=True), edge_quats(torch.float64))).to(dtype)


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(0)


def random_obs(gen: torch.Generator, n: int = 8, dtype=torch.float32) -> dict[str, torch.Tensor]:
    """A consistent random observation dict (canonical quats, parked slots zeroed), spaces layout."""
    robot = torch.randn(n, NUM_ARMS, 7, generator=gen, dtype=dtype)
    objects = torch.randn(n, K, OBJECT_DIM, generator=gen, dtype=dtype)
    quats = random_quats(n * K - len(edge_quats()), gen, dtype)[torch.randperm(n * K, generator=gen)]
    objects = torch.cat((objects[..., OBJ_POS], M.canonical_quat(quats).reshape(n, K, 4)), dim=-1)
    goals = torch.randn(n, K, GOAL_DIM, generator=gen, dtype=dtype)
    mask = (torch.rand(n, K, generator=gen) < 0.7).to(dtype)
    objects, goals = objects * mask[..., None], goals * mask[..., None]
    robot_rep = robot.flatten(-2)[:, None, :].expand(n, K, ROBOT_DIM)
    return {
        "robot": robot, "objects": objects, "desired_goal": goals, "achieved_goal": objects[..., OBJ_POS], "object_mask": mask,
        "tokens": torch.cat((robot_rep, objects, goals), dim=-1),
        "policy": torch.cat((robot.flatten(-2), objects.flatten(-2), goals.flatten(-2)), dim=-1),
    }


# ---- own quaternion helpers, independent of mirror.py (x y z w) ----
def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    av, aw, bv, bw = a[..., :3], a[..., 3:], b[..., :3], b[..., 3:]
    return torch.cat((aw * bv + bw * av + torch.cross(av, bv, dim=-1), aw * bw - (av * bv).sum(-1, keepdim=True)), -1)


def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    u, w = q[..., :3], q[..., 3:]
    t = 2.0 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


# ---- (a) involution ----
def test_canonical_quat_rule():
    q = edge_quats()
    c = M.canonical_quat(q)
    assert torch.equal(M.canonical_quat(-q), c), "rule must depend on the pair {q, -q} only"
    assert torch.equal(M.canonical_quat(c), c)
    assert torch.all((c == q).all(-1) | (c == -q).all(-1))
    # first nonzero of (w, z, y, x) is positive
    lead = [next((v for v in (r[3], r[2], r[1], r[0]) if v != 0), 1.0) for r in c.tolist()]
    assert all(v > 0 for v in lead)
    assert torch.equal(c[3], torch.tensor([1.0, 0, 0, 0])) and torch.equal(c[7], torch.tensor([0.0, 0, 1, 0]))


def test_involution_exact(gen):
    obs = random_obs(gen)
    back = M.mirror_observation(M.mirror_observation(obs))
    assert back.keys() == obs.keys()
    for key, value in obs.items():
        assert torch.equal(back[key], value), key
    q = M.canonical_quat(random_quats(64, gen))
    assert torch.equal(M.mirror_quat(M.mirror_quat(q)), q)
    a = torch.rand(3, 4, ACTION_DIM, generator=gen) * 2 - 1
    assert torch.equal(M.mirror_actions(M.mirror_actions(a)), a)


def test_mirror_observation_consistent(gen):
    """M commutes with assembling tokens / policy from the parts; mask untouched; inputs unchanged."""
    obs = random_obs(gen)
    saved = {k: v.clone() for k, v in obs.items()}
    m = M.mirror_observation(obs)
    n = m["robot"].shape[0]
    assert m["object_mask"] is obs["object_mask"]
    assert torch.equal(m["achieved_goal"], m["objects"][..., OBJ_POS])
    rep = m["robot"].flatten(-2)[:, None, :].expand(n, K, ROBOT_DIM)
    assert torch.equal(m["tokens"], torch.cat((rep, m["objects"], m["desired_goal"]), dim=-1))
    flat = torch.cat((m["robot"].flatten(-2), m["objects"].flatten(-2), m["desired_goal"].flatten(-2)), dim=-1)
    assert torch.equal(m["policy"], flat)
    assert torch.equal(M.mirror_policy_obs(obs["policy"], K), flat)
    for k, v in saved.items():
        assert torch.equal(obs[k], v), f"{k} modified in place"
    with pytest.raises(KeyError):
        M.mirror_observation({"bogus": obs["object_mask"]})
    with pytest.raises(ValueError):
        M.mirror_policy_obs(obs["policy"], K + 1)


# ---- (b) the observation kernel's sign rule == the learner's ----
@wp.kernel
def _canonical_quat_kernel(q: wp.array[wp.quat], out: wp.array[wp.quat]):
    i = wp.tid()
    out[i] = canonical_quat_wp(q[i])


def test_observation_kernel_canonical_quat_matches_torch(gen):
    """Observed orientations use the same tie-breaks as M, so M(M(obs)) == obs on the env's buffers."""
    q = torch.cat((edge_quats(), random_quats(64, gen)))
    q = torch.cat((q, -q))
    src = wp.array(q.numpy(), dtype=wp.quat, device="cpu")
    out = wp.empty_like(src)
    wp.launch(_canonical_quat_kernel, dim=len(q), inputs=[src], outputs=[out], device="cpu")
    np.testing.assert_array_equal(out.numpy(), M.canonical_quat(q).numpy())


# ---- (c) autograd ----
def test_gradcheck(gen):
    """Generic inputs (no quaternion component near 0: canonical() is discontinuous at its ties)."""
    tokens = torch.randn(2, 3, TOKEN_DIM, generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(M.mirror_tokens, (tokens,))
    policy = torch.randn(2, policy_dim(K), generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda p: M.mirror_policy_obs(p, K), (policy,))
    a = torch.randn(2, ACTION_DIM, dtype=torch.float64, generator=gen, requires_grad=True)
    assert torch.autograd.gradcheck(M.mirror_actions, (a,))


# ---- (d) positions: half turn about z ----
def test_positions_are_half_turn(gen):
    p = torch.randn(4, 6, 3, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(M.mirror_positions(p), p @ HALF_TURN_Z.T, rtol=0, atol=0)
    robot = torch.randn(4, NUM_ARMS, 7, generator=gen, dtype=torch.float64)
    m = M.mirror_robot(robot)
    for arm in range(NUM_ARMS):
        src = robot[:, NUM_ARMS - 1 - arm]
        torch.testing.assert_close(m[:, arm, 0:3], src[:, 0:3] @ HALF_TURN_Z.T, rtol=0, atol=0)  # tcp pos
        torch.testing.assert_close(m[:, arm, 3:6], src[:, 3:6] @ HALF_TURN_Z.T, rtol=0, atol=0)  # tcp vel
        assert torch.equal(m[:, arm, 6], src[:, 6])  # finger width travels with its arm


# ---- (e) quaternions: left-multiplication by the half turn ----
def test_quat_is_left_half_turn(gen):
    q = random_quats(256, gen, torch.float64)
    mq = M.mirror_quat(q)
    ref = quat_mul(Q_Z180.expand_as(q), q)
    assert torch.all((mq == ref).all(-1) | (mq == -ref).all(-1))
    unit = q.norm(dim=-1) > 0.5  # the all-zero row (a parked slot) is no rotation
    v = torch.randn(int(unit.sum()), 3, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(quat_rotate(mq[unit], v), quat_rotate(q[unit], v) @ HALF_TURN_Z.T, rtol=0, atol=1e-12)
    objects = torch.cat((torch.randn(len(q), 3, dtype=torch.float64, generator=gen), q), -1)
    mo = M.mirror_objects(objects)
    assert torch.equal(mo[:, OBJ_QUAT], mq) and torch.equal(mo[:, OBJ_POS], M.mirror_positions(objects[:, OBJ_POS]))


def test_mirror_maps_arm0_base_to_arm1():
    """The scene's arm bases are mirror images (same own-frame offset) in the spaces.py frame."""
    cfg = SceneConfig()
    for offset in ((0.0, 0.0, 0.0), (0.03, -0.02, 0.1)):
        b0, b1 = (np.array(arm_base_xform(cfg, arm, 0.2, *offset), dtype=np.float64) for arm in range(NUM_ARMS))
        p0, q0 = torch.tensor(b0[:3]), torch.tensor(b0[3:])
        torch.testing.assert_close(M.mirror_positions(p0), torch.tensor(b1[:3]), rtol=0, atol=1e-6)
        torch.testing.assert_close(M.mirror_quat(q0), M.canonical_quat(torch.tensor(b1[3:])), rtol=0, atol=1e-6)


# ---- (f) actions ----
def test_actions():
    a = torch.arange(1.0, ACTION_DIM + 1.0)  # arm0 (1, 2, 3, 4), arm1 (5, 6, 7, 8)
    assert torch.equal(M.mirror_actions(a), torch.tensor([-5.0, -6.0, 7.0, 8.0, -1.0, -2.0, 3.0, 4.0]))
    assert torch.equal(M.mirror_actions(M.mirror_actions(a)), a)
    b = torch.stack((a, -a)).reshape(2, 1, ACTION_DIM)
    assert torch.equal(M.mirror_actions(b)[1, 0], -M.mirror_actions(a))


def test_shapes():
    assert M.mirror_tokens(torch.zeros(3, 2, K, TOKEN_DIM)).shape == (3, 2, K, TOKEN_DIM)
    assert M.mirror_policy_obs(torch.zeros(policy_dim(K)), K).shape == (policy_dim(K),)
    assert M.num_objects_of_policy(policy_dim(8)) == 8
    with pytest.raises(ValueError):
        M.mirror_robot(torch.zeros(3, 7))
