"""Episode sampling (kernels.reset) and curriculum rules (kernels.curriculum) on the CPU.

Kernels only: a scene supplies index maps and state/control buffers; no solver is built and
nothing is stepped. Statistical checks use a 4-sigma binomial band.
"""

from __future__ import annotations

import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import warp as wp

import kernels.curriculum as cur
import kernels.reset as reset
from kernels.structs import struct_from
from bimanual_newton import episodes
from bimanual_newton.config import CurriculumConfig, EnvConfig, TaskConfig
from bimanual_newton.curriculum import advance_curricula, curriculum_rules, initial_curriculum
from kernels.layout import world_indices
from scenes.config import SceneConfig
from scenes.panda import FLANGE_D, HAND_YAW, PANDA_DH, TCP_OFFSET
from scenes.scene import READY_Q, arm_base_xform, build_scene

from .test_panda import _pose_matrix, numpy_tcp

N = 256
SCENE = SceneConfig()
K = SCENE.max_objects
L, W, H = episodes.block_extent(SCENE)  # 0.20 long (body x), 0.04 wide, 0.04 high
REST_Z = SCENE.table_top + 0.5 * H


class Harness:
    """The buffers sample_episodes writes, on a fresh scene; ``reset`` returns them as numpy."""

    def __init__(self, scene):
        self.scene = scene
        dev = scene.model.device
        z = lambda shape, dtype: wp.zeros(shape, dtype=dtype, device=dev)  # noqa: E731
        self.sim = SimpleNamespace(
            scene=scene, table_gap=z(N, wp.float32), base_offset=z((N, 2), wp.vec3), object_active=z((N, K), wp.int32),
            park_position=wp.array([SCENE.park_position(s) for s in range(K)], dtype=wp.vec3, device=dev),
            state_0=scene.model.state(), control=scene.model.control(),
        )
        self.ik = SimpleNamespace(
            dh=wp.array([wp.vec3(*r) for r in PANDA_DH], dtype=wp.vec3, device=dev),
            tcp_in_link7=wp.transform(wp.vec3(0.0, 0.0, FLANGE_D + TCP_OFFSET),
                                      wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), HAND_YAW)),
        )
        self.episode_index = z(N, wp.int32)
        self.out = {name: z(shape, dtype) for name, shape, dtype in [
            ("goals", (N, K), wp.vec3), ("num_objects", N, wp.int32), ("num_handovers", N, wp.int32),
            ("object_table", (N, K), wp.int32), ("goal_table", (N, K), wp.int32)]}

    def reset(self, curriculum=(0.1, 0.2, 1.0), task=None, seed=0, mask=None, curriculum_config=None):
        dev = self.scene.model.device
        mask = wp.array(np.ones(N, np.int32) if mask is None else mask.astype(np.int32), dtype=wp.int32, device=dev)
        sim, idx = self.sim, self.scene.indices
        config = EnvConfig(scene=SCENE, task=task or TaskConfig(), curriculum=curriculum_config or CurriculumConfig())
        sampling = episodes.episode_sampling(config,
                                             park_position=sim.park_position, dh=self.ik.dh,
                                             tcp_in_link7=self.ik.tcp_in_link7, device=dev)
        sampling.seed = seed
        self.sampling = sampling
        reset.sample_episodes(
            reset_mask=mask, curriculum=wp.array(curriculum, dtype=wp.float32, device=dev), sampling=sampling,
            index=world_indices(arm_q_start=idx.arm_q_start, arm_dof_start=idx.arm_dof_start,
                                object_q_start=idx.object_q_start, object_dof_start=idx.object_dof_start),
            episode=struct_from(reset.EpisodeStart, episode_index=self.episode_index, table_gap=sim.table_gap,
                                base_offset=sim.base_offset, object_active=sim.object_active, **self.out),
            joint_q=sim.state_0.joint_q, joint_qd=sim.state_0.joint_qd, joint_target_q=sim.control.joint_target_q,
        )
        return self.read()

    def read(self):
        s = self.sim
        r = {k: v.numpy().copy() for k, v in self.out.items()}
        r.update(table_gap=s.table_gap.numpy().copy(), base_offset=s.base_offset.numpy().copy(),
                 object_active=s.object_active.numpy().copy(), episode_index=self.episode_index.numpy().copy(),
                 joint_q=s.state_0.joint_q.numpy().copy(), joint_qd=s.state_0.joint_qd.numpy().copy(),
                 joint_target_q=s.control.joint_target_q.numpy().copy())
        idx = self.scene.indices
        r["pose"] = r["joint_q"][idx.object_q_start.numpy()[..., None] + np.arange(7)]  # (N, K, 7)
        return r


@pytest.fixture(scope="module")
def scene():
    return build_scene(N, SCENE, device="cpu")


@pytest.fixture
def harness(scene):
    return Harness(scene)


REGION_X = 0.35
"""Reference code: bases, regions and workspace box centred at x = +-0.35 m whatever the gap."""


def table_x(table, gap):
    """x of the region centre of ``table`` (fixed: the reference geometry)."""
    return np.where(np.asarray(table) == 0, -1.0, 1.0) * REGION_X + 0.0 * np.asarray(gap)


def region_abs_x(extent, gap, margin):
    """(inner, outer) |x| bounds of a region ``extent`` wide at +-0.35, cut ``margin`` inside the table edge."""
    return max(REGION_X - 0.5 * extent, 0.5 * gap + margin), REGION_X + 0.5 * extent


def within_band(count, trials, p, sigmas=4.0):
    return abs(count - p * trials) <= sigmas * math.sqrt(trials * p * (1 - p)) + 1e-9


def rectangles_overlap(c0, yaw0, c1, yaw1, half=(0.5 * L, 0.5 * W)):
    """Separating-axis test for two rotated rectangles in the plane."""
    axes = [np.array([math.cos(a), math.sin(a)]) for a in (yaw0, yaw0 + math.pi / 2, yaw1, yaw1 + math.pi / 2)]
    d = np.asarray(c1) - np.asarray(c0)
    for ax in axes:
        r0 = sum(h * abs(np.dot(ax, [math.cos(yaw0 + i * math.pi / 2), math.sin(yaw0 + i * math.pi / 2)])) for i, h in enumerate(half))
        r1 = sum(h * abs(np.dot(ax, [math.cos(yaw1 + i * math.pi / 2), math.sin(yaw1 + i * math.pi / 2)])) for i, h in enumerate(half))
        if abs(np.dot(ax, d)) >= r0 + r1:
            return False
    return True


def yaw_of(quat):
    return 2.0 * np.arctan2(quat[..., 2], quat[..., 3])


def held_blocks(harness, r) -> np.ndarray:
    """(N, K) True for a block that starts in a hand: block 0 in the hand of its start table's arm,
    block 1 in the other, when that arm's finger target is closed (0)."""
    starts = harness.scene.indices.arm_q_start.numpy()
    closed = r["joint_target_q"][starts + 7] == 0.0  # (N, 2)
    held = np.zeros((N, K), bool)
    w = np.arange(N)
    arm0 = r["object_table"][:, 0]
    held[:, 0] = closed[w, arm0]
    held[:, 1] = held[:, 0] & closed[w, 1 - arm0] & (r["num_objects"] >= 2)
    assert (closed.sum(1) == held.sum(1)).all(), "every closed hand holds a block"
    return held


# --- goal statistics -------------------------------------------------------------------
def spaced(xy, table, n, spacing):
    """Pairs (i, j) of the first n points on one table that break |dx| > sx or |dy| > sy."""
    bad = []
    for i in range(n):
        for j in range(i + 1, n):
            if table[i] == table[j] and table[i] >= 0:
                d = np.abs(xy[i] - xy[j])
                if not (d[0] > spacing[0] or d[1] > spacing[1]):
                    bad.append((i, j, tuple(d)))
    return bad


@pytest.mark.parametrize("p", [0.2, 0.8])
def test_handover_goals_rest_and_are_counted(harness, p):
    """With blocks on the tables, a handover goal (on the other table than its block) rests on the table
    and the episode's handover count is the number of them. How many there are follows the reference's
    split (tests.test_reset_split); a held block's goal: tests.test_starts."""
    task = replace(TaskConfig(), start_in_hand_prob=0.0)
    for _ in range(2):
        r = harness.reset(curriculum=(0.1, p, 3.0), task=task)
        assert (r["num_objects"] == 3).all()
        active = r["object_active"] == 1
        handover = (r["goal_table"] != r["object_table"]) & active
        assert handover.any()
        assert np.allclose(r["goals"][handover][:, 2], REST_Z), "handover goals rest on the table"
        assert (r["num_handovers"] == handover.sum(1)).all()


def test_air_goals_per_episode(harness):
    """Reference rule (the only one): an episode with no handover goal, no table
    holding 2+ goals and at most 2 blocks lifts goals with probability air_goal_prob, then exactly one
    per table that has goals (its lowest-numbered); none with a handover goal, none with 3 or more blocks."""
    q = TaskConfig().air_goal_prob
    eligible = with_air = 0
    for count, opposite in ((1.0, 0.2), (1.5, 0.5), (2.0, 0.2), (2.5, 0.5), (3.0, 0.0), (8.0, 0.0)):
        for _ in range(3):
            r = harness.reset(curriculum=(0.1, opposite, count))
            active = r["object_active"] == 1
            air = active & (r["goals"][..., 2] > REST_Z + 1e-6)
            n, h = r["num_objects"], r["num_handovers"]
            crowded = np.stack([(active & (r["goal_table"] == t)).sum(1) for t in range(2)]).max(0) > 1
            ok = (h == 0) & (n <= 2) & ~crowded
            assert not air[~ok].any(), "air goal in an episode with a handover goal, 2+ goals on a table or 3+ blocks"
            lifted = air.any(1)
            for t in range(2):
                on_t = active & (r["goal_table"] == t)
                per_table = (air & on_t).sum(1)
                assert per_table.max() <= 1, "two air goals on one table"
                # In an air episode every table with goals lifts exactly its first goal.
                has = on_t.any(1)
                assert (per_table[lifted & has] == 1).all()
                first = np.argmax(on_t, axis=1)
                assert air[np.arange(N), first][lifted & has].all()
            eligible += ok.sum()
            with_air += lifted.sum()
    assert eligible > 1000
    assert within_band(with_air, eligible, q), (with_air, eligible, q)


@pytest.mark.parametrize("count, case, rate", [
    (1.0, "local", 0.5), (2.0, "same table", 0.0), (2.0, "split, local", 0.5), (2.0, "handover", 0.0),
    (3.0, "any", 0.0), (8.0, "any", 0.0)])
def test_air_goal_rates(harness, count, case, rate):
    """Episodes with air goals (the reference puts every goal on the ground when any
    table holds 2+ goals or any goal is a handover): 1 block local 50 %; 2 blocks with both goals on
    one table 0 %; 2 blocks, one goal per table, no handover 50 % (both goals lifted); 3+ blocks 0 %."""
    task = replace(TaskConfig(), start_in_hand_prob=0.0)
    lifted = trials = 0
    for seed in range(8):
        r = harness.reset(curriculum=(0.1, 0.3, count), task=task, seed=seed)
        active = r["object_active"] == 1
        air = (active & (r["goals"][..., 2] > REST_Z + 1e-6)).sum(1)
        on_0 = (active & (r["goal_table"] == 0)).sum(1)
        n, h = r["num_objects"], r["num_handovers"]
        pick = {"local": h == 0, "same table": (on_0 != 1) if count == 2.0 else None,
                "split, local": (on_0 == 1) & (h == 0), "handover": h > 0, "any": n > 0}[case]
        assert (n == int(count)).all()
        if case == "split, local":
            assert set(np.unique(air[pick])) <= {0, 2}, "both goals or none"
        lifted += (air[pick] > 0).sum()
        trials += pick.sum()
    assert trials > 300
    assert within_band(lifted, trials, rate), (case, lifted, trials)


@pytest.mark.parametrize("opposite", [0.2, 0.5, 0.8])
def test_spacing_rule_goals_and_blocks(scene, opposite):
    """At 8 blocks every goal is |dx| > 0.24 or |dy| > 0.08 m from every other goal on its table,
    and so is every initial block; no placement ever falls back to an unspaced candidate."""
    task = TaskConfig()
    h = Harness(scene)
    sampling = None
    for i in range(4):
        r = h.reset(curriculum=(0.3, opposite, 8.0), task=task, seed=11)
        sampling = h.sampling
        held = held_blocks(h, r)
        for w in range(N):
            n = r["num_objects"][w]
            assert n == 8
            bad_goals = spaced(r["goals"][w, :, :2], r["goal_table"][w], n, task.goal_spacing)
            on_table = np.where(held[w], -1, r["object_table"][w])  # not in a hand
            bad_blocks = spaced(r["pose"][w, :, :2], on_table, n, task.object_spacing)
            assert not bad_goals, (i, w, bad_goals)
            assert not bad_blocks, (i, w, bad_blocks)
        assert episodes.placement_fallbacks(sampling) == {"goals": 0, "objects": 0, "start_poses": 0}


def test_spacing_rule_fallback_is_counted(harness):
    """A rule that cannot hold (4 blocks, spacing wider than the region, no restarts) falls back and counts it."""
    task = replace(TaskConfig(), goal_spacing=(0.5, 0.5), object_spacing=(0.5, 0.5), placement_tries=3,
                   placement_restarts=0, start_in_hand_prob=0.0)
    r = harness.reset(curriculum=(0.1, 0.5, 4.0), task=task)
    counts = episodes.placement_fallbacks(harness.sampling)
    assert counts["goals"] == N * 2 and counts["objects"] == N * 2, counts  # 2 per table fit only one each
    assert (r["num_objects"] == 4).all()


def test_block_yaw_is_zero_or_pi(harness):
    """Yaw 0 or pi (the reference's), each about half the time."""
    task = replace(TaskConfig(), start_in_hand_prob=0.0)
    yaws = np.concatenate([yaw_of(harness.reset(curriculum=(0.1, 0.5, 4.0), task=task)["pose"][:, :4, 3:7]).ravel()
                           for _ in range(2)])
    flipped = np.abs(np.abs(yaws) - math.pi) < 1e-4
    assert (flipped | (np.abs(yaws) < 1e-4)).all(), yaws[~flipped][:8]
    assert within_band(flipped.sum(), yaws.size, 0.5)


def test_object_count_distribution(harness):
    threes = 0
    for _ in range(6):
        n = harness.reset(curriculum=(0.1, 0.2, 2.3))["num_objects"]
        assert set(np.unique(n)) <= {2, 3}
        threes += (n == 3).sum()
    assert within_band(threes, 6 * N, 0.3), threes


def test_draws_are_independent(harness):
    """The arms' base offsets and the blocks' yaws get their own draws, independent of each other.
    Which tables the blocks start on: tests.test_reset_split."""
    offsets, yaws = [], []
    for _ in range(4):
        r = harness.reset(curriculum=(0.1, 0.5, 4.0))
        offsets.append(r["base_offset"].reshape(N, 6))
        yaws.append(yaw_of(r["pose"][..., 3:7]))
    off, yaw = np.concatenate(offsets), np.concatenate(yaws)
    corr = np.corrcoef(off.T)[~np.eye(6, dtype=bool)]
    assert np.abs(corr).max() < 4.0 / math.sqrt(len(off)), corr
    assert np.abs(np.corrcoef(yaw[:, 0], yaw[:, 1])[0, 1]) < 4.0 / math.sqrt(len(yaw))


# --- determinism -----------------------------------------------------------------------
def test_same_seed_same_episodes(scene):
    a, b, c = Harness(scene), Harness(scene), Harness(scene)
    for _ in range(2):
        ra, rb, rc = (h.reset(curriculum=(0.1, 0.5, 4.5), seed=s) for h, s in ((a, 7), (b, 7), (c, 8)))
    for key in ra:
        assert np.array_equal(ra[key], rb[key]), key
    assert not np.array_equal(ra["pose"], rc["pose"]) and not np.array_equal(ra["goals"], rc["goals"])


def test_masked_reset_leaves_other_worlds_untouched(scene):
    a, b = Harness(scene), Harness(scene)
    first = a.reset(curriculum=(0.1, 0.5, 4.5))
    b.reset(curriculum=(0.1, 0.5, 4.5))
    mask = np.zeros(N, bool)
    mask[::3] = True
    after = a.reset(curriculum=(0.1, 0.5, 4.5), mask=mask)
    both = b.reset(curriculum=(0.1, 0.5, 4.5))  # every world's 2nd episode
    coords = scene.model.joint_coord_count // N
    dofs = scene.model.joint_dof_count // N
    for key in after:
        per = {"joint_q": coords, "joint_target_q": coords, "joint_qd": dofs}.get(key)
        x0, x1, x2 = (r[key].reshape(N, -1) if per else r[key] for r in (first, after, both))
        assert np.array_equal(x1[~mask], x0[~mask]), key  # untouched
        assert np.array_equal(x1[mask], x2[mask]), key  # episode k of world w depends on (seed, w, k) only
    assert (after["episode_index"] == np.where(mask, 2, 1)).all()


# --- geometry --------------------------------------------------------------------------
@pytest.mark.parametrize("gap, count", [(0.10, 1.0), (0.10, 3.5), (0.30, 8.0), (0.30, 1.0)])
def test_block_and_goal_geometry(harness, gap, count):
    task, cfg = replace(TaskConfig(), start_in_hand_prob=0.0), CurriculumConfig()  # blocks on the tables
    idx = harness.scene.indices
    for _ in range(2):
        r = harness.reset(curriculum=(gap, 0.5, count), task=task)
        gaps = r["table_gap"]
        assert ((gaps >= gap) & (gaps <= gap + cfg.gap_jitter + 1e-7)).all()
        off = r["base_offset"]
        assert (np.abs(off[..., :2]) <= task.base_position_noise + 1e-7).all()
        assert (np.abs(off[..., 2]) <= task.base_yaw_noise + 1e-7).all()
        for w in range(N):
            n = r["num_objects"][w]
            assert r["object_active"][w].tolist() == [1] * n + [0] * (K - n)
            pose, goal, t, g = r["pose"][w], r["goals"][w], r["object_table"][w], r["goal_table"][w]
            for k in range(n, K):  # parked
                assert np.allclose(pose[k], [*SCENE.park_position(k), 0, 0, 0, 1]) and np.allclose(goal[k], SCENE.park_position(k))
                assert t[k] == -1 and g[k] == -1
            assert r["num_handovers"][w] == (t[:n] != g[:n]).sum()
            assert (np.sign(pose[:n, 0]) == np.where(t[:n] == 0, -1, 1)).all()
            lo, hi = region_abs_x(task.object_region[0], gaps[w], task.table_edge_margin)
            assert ((np.abs(pose[:n, 0]) >= lo - 1e-5) & (np.abs(pose[:n, 0]) <= hi + 1e-5)).all()
            assert (np.abs(pose[:n, 1]) <= 0.5 * task.object_region[1] + 1e-5).all()
            assert np.allclose(pose[:n, 2], REST_Z) and np.allclose(pose[:n, 3:5], 0.0)
            yaw = yaw_of(pose[:n, 3:7])
            assert (np.minimum(np.abs(yaw), np.abs(np.abs(yaw) - math.pi)) < 1e-4).all()
            assert (np.sign(goal[:n, 0]) == np.where(g[:n] == 0, -1, 1)).all()
            lo, hi = region_abs_x(task.goal_region[0], gaps[w], task.table_edge_margin)
            assert ((np.abs(goal[:n, 0]) >= lo - 1e-5) & (np.abs(goal[:n, 0]) <= hi + 1e-5)).all()
            assert (np.abs(goal[:n, 1]) <= 0.5 * task.goal_region[1] + 1e-5).all()
            assert ((goal[:n, 2] >= REST_Z - 1e-6) & (goal[:n, 2] <= REST_Z + task.goal_region[2] + 1e-6)).all()
            for i in range(n):
                for j in range(i + 1, n):
                    if t[i] == t[j]:
                        assert not rectangles_overlap(pose[i, :2], yaw[i], pose[j, :2], yaw[j]), (w, i, j)
                    if g[i] == g[j]:  # goal blocks (long side across the gap) could rest at both
                        d = np.abs(goal[i, :2] - goal[j, :2])
                        assert d[0] >= L - 1e-5 or d[1] >= W - 1e-5, (w, i, j, d)
        q, qd, tq = r["joint_q"], r["joint_qd"], r["joint_target_q"]
        arm_q = q[idx.arm_q_start.numpy()[..., None] + np.arange(9)]  # (N, 2, 9)
        poses = harness.sampling.start_poses.numpy()
        row = np.abs(arm_q[..., None, :7] - poses).max(-1).argmin(-1)  # (N, 2) nearest start pose
        assert np.allclose(arm_q[..., :7], poses[row]) and np.allclose(arm_q[..., 7:], READY_Q[7])
        assert np.allclose(tq[idx.arm_q_start.numpy()[..., None] + np.arange(9)], arm_q)
        assert (qd[idx.arm_dof_start.numpy()[..., None] + np.arange(9)] == 0).all()
        assert (qd[idx.object_dof_start.numpy()[..., None] + np.arange(6)] == 0).all()


@pytest.mark.parametrize("gap, fields, low, high", [
    (0.10, {}, 0.10, 0.11),  # below the final: gap + U(0, 1 cm)
    (0.295, {}, 0.295, 0.30),  # capped at gap_final (0.30), as the reference caps it at its final gap
    (0.30, {}, 0.30, 0.30),  # at the final: every world at exactly the final gap
    (0.18, {"gap_final": 0.20, "gap_jitter": 0.05}, 0.18, 0.20),
    (0.35, {}, 0.35, 0.35),  # a curriculum gap set past the final by hand is not cut
])
def test_gap_jitter_is_capped_at_the_final_gap(harness, gap, fields, low, high):
    r = harness.reset(curriculum=(gap, 0.5, 1.0), curriculum_config=CurriculumConfig(**fields))
    gaps = r["table_gap"].astype(np.float64)
    assert gaps.min() >= low - 1e-6 and gaps.max() <= high + 1e-6, (gaps.min(), gaps.max())
    if high > low:  # the jitter still spreads the gaps, and the capped cases pile up at the cap
        assert gaps.max() - gaps.min() > 0.5 * (high - low)
    capped = np.isclose(gaps, high, atol=1e-6).mean()
    jitter = fields.get("gap_jitter", CurriculumConfig().gap_jitter)
    expected = max(0.0, 1.0 - (high - gap) / jitter)  # P(gap + U(0, jitter) >= cap)
    assert abs(capped - expected) < 4 * np.sqrt(max(expected * (1 - expected), 1e-4) / N) + 0.01, (capped, expected)


def test_single_block_covers_the_region(harness):
    """One block (and goal) is uniform over the whole region: range and standard deviation."""
    task = replace(TaskConfig(), start_in_hand_prob=0.0)
    dx, dy, gx = [], [], []
    for _ in range(6):
        r = harness.reset(curriculum=(0.1, 0.5, 1.0), task=task)
        dx.append(r["pose"][:, 0, 0] - table_x(r["object_table"][:, 0], r["table_gap"]))
        dy.append(r["pose"][:, 0, 1])
        gx.append(r["goals"][:, 0, 0] - table_x(r["goal_table"][:, 0], r["table_gap"]))
    for values, extent in ((dx, task.object_region[0]), (dy, task.object_region[1]), (gx, task.goal_region[0])):
        v = np.concatenate(values)
        assert v.min() < -0.45 * extent and v.max() > 0.45 * extent
        assert abs(v.std() - extent / math.sqrt(12)) < 0.05 * extent


def test_start_in_hand(harness):
    """A held block sits on its arm's start TCP line, U(+-0.35 L) along the TCP x (numpy DH from
    tests.test_panda on scenes.scene.arm_base_xform); block 1 in the other hand or on a table."""
    task = replace(TaskConfig(), start_in_hand_prob=1.0)
    r = harness.reset(curriculum=(0.2, 0.5, 3.0), task=task)
    starts = harness.scene.indices.arm_q_start.numpy()
    held = held_blocks(harness, r)
    assert held[:, 0].all()
    offsets = []
    for w in range(N):
        for k in np.nonzero(held[w])[0]:
            arm = r["object_table"][w, k]
            dx, dy, dyaw = r["base_offset"][w, arm]
            base = np.array(list(arm_base_xform(SCENE, arm, float(r["table_gap"][w]), float(dx), float(dy), float(dyaw))))
            tcp = numpy_tcp(_pose_matrix(base), r["joint_q"][starts[w, arm] + np.arange(7)].astype(np.float64))
            pose = r["pose"][w, k]
            d = pose[:3] - tcp[:3, 3]
            along = d @ tcp[:3, 0]
            assert np.abs(d - along * tcp[:3, 0]).max() < 1e-4 and abs(along) <= 0.35 * L + 1e-4
            offsets.append(along)
            R = _pose_matrix(pose)[:3, :3]
            assert abs(abs(R[0, 0]) - 1.0) < 1e-2 and R[2, 2] > 0.999  # long side across the gap, upright
        fingers = r["joint_q"][starts[w, :, None] + np.array([7, 8])]
        targets = r["joint_target_q"][starts[w, :, None] + np.array([7, 8])]
        arm = r["object_table"][w, 0]
        assert np.allclose(fingers[arm], 0.5 * W) and np.allclose(targets[arm], 0.0)
        if not held[w, 1]:
            assert np.allclose(fingers[1 - arm], READY_Q[7]) and np.allclose(targets[1 - arm], READY_Q[7])
    # Uniform over +-0.35 L: std 0.7 L / sqrt(12) = 0.040 m.
    assert abs(np.std(offsets) - 0.7 * L / math.sqrt(12)) < 0.1 * 0.7 * L / math.sqrt(12), np.std(offsets)


def test_clear_solver_warmstart():
    qacc = wp.array(np.ones((4, 66), np.float32), dtype=wp.float32, device="cpu")
    mask = wp.array([0, 1, 0, 1], dtype=wp.int32, device="cpu")
    reset.clear_solver_warmstart(reset_mask=mask, qacc_warmstart=qacc)
    assert (qacc.numpy() == np.array([1, 0, 1, 0])[:, None]).all()


# --- curriculum ------------------------------------------------------------------------
RULE_FIELDS = dict(min_episodes=200, objects_next_min_episodes=0)
"""The rules on one statistic as decided (``apply_curriculum_rules``): 200 episodes per rule, no gate of
the larger count (the cohorts and that gate: test_curriculum_pacing.py)."""


def _advance(curriculum, stats, config=None):
    c = wp.array(curriculum, dtype=wp.float32, device="cpu")
    s = wp.array(stats.astype(np.float32), dtype=wp.float32, device="cpu")
    config = replace(config or CurriculumConfig(), **RULE_FIELDS)
    if config.mode == "success":
        cur.apply_curriculum_rules(rules=curriculum_rules(config), stats=s, curriculum=c)
    else:  # a complete cohort: the rules would decide now, were they not held
        pacing = wp.zeros(cur.PACING_SIZE, dtype=wp.float32, device="cpu")
        advance_curricula(config, rules=curriculum_rules(config), stats=s, curriculum=c, pacing=pacing)
    return c.numpy(), s.numpy()


def _stats(bins):
    s = np.zeros((K + 1, K + 1, 2), np.float32)
    for (n, h), (succ, eps) in bins.items():
        s[n, h] = succ, eps
    return s


def test_init_curriculum():
    assert np.allclose(initial_curriculum(CurriculumConfig(), device="cpu").numpy(), [0.10, 0.2, 1.0])


@pytest.mark.parametrize("bins, expected_change", [
    ({(1, 0): (141, 200)}, (0, 0.3, 0)),  # 0.705 > 0.7 with 200 episodes: opposite 0.2 -> 0.5
    ({(1, 0): (139, 200)}, None),  # 0.695: below the threshold
    ({(1, 0): (190, 199)}, None),  # one episode short of min_episodes
    ({(1, 1): (61, 200)}, (0.05, 0, 0)),  # 1 block: 1-handover 0.305 > 0.3: gap 0.10 -> 0.15
    ({(1, 1): (59, 200)}, None),
    ({(2, 1): (200, 200)}, None),  # below 2 blocks the 2-block bin does not move the gap
    ({(1, 0): (199, 200), (2, 1): (199, 200)}, (0, 0.3, 0)),  # both ready: only opposite, first
])
def test_advance_rules(bins, expected_change):
    stats = _stats(bins)
    start = np.array([0.10, 0.2, 1.0], np.float32)
    c, s = _advance(start, stats)
    if expected_change is None:
        assert np.array_equal(c, start) and np.array_equal(s, stats)
    else:
        assert np.allclose(c, start + np.array(expected_change), atol=1e-6) and (s == 0).all()


# Object-count schedule. Gap and opposite-goal probability sit at their final values, so only the
# object rule can fire (the gap rule reads the (2, 1) bin too).
REFERENCE_COUNT_RULE = CurriculumConfig(objects_rule="reference", objects_max_handovers=2)
"""The reference's count rule: the plain mean over 0..2 handovers, an empty bin as rate 0."""


def _objects(count, bins, config=None):
    c, s = _advance(np.array([0.30, 0.8, count], np.float32), _stats(bins), config)
    return float(c[2]), bool((s == 0).all())


@pytest.mark.parametrize("count, bins, expected", [
    (1.0, {(1, 1): (180, 200)}, 1.0),  # 0.9 exactly: not above the threshold
    (1.0, {(1, 1): (181, 200)}, 1.1),  # 0.905 > 0.9: step 0.1
    (1.0, {(1, 1): (199, 199)}, 1.0),  # one episode short of min_episodes
    (1.0, {(1, 0): (200, 200), (1, 2): (200, 200), (2, 1): (200, 200)}, 1.0),  # only 1 object, 1 handover counts
    (1.5, {(1, 1): (200, 200)}, 1.6),
    (1.95, {(1, 1): (200, 200)}, 2.0),  # clamped at 2 at the end of the first phase
    (2.0, {(1, 1): (200, 200)}, 2.0),  # from 2 on, the 1-object bin no longer counts
    (2.0, {(2, 0): (140, 200), (2, 1): (70, 100), (2, 2): (35, 50)}, 2.0),  # mean 0.7 exactly
    (2.0, {(2, 0): (141, 200), (2, 1): (70, 100), (2, 2): (35, 50)}, 2.501),  # mean 0.7017: step 0.501
    # mean of the per-handover-count rates, not pooled: (1.0 + 0.6 + 0.6) / 3 = 0.733 > 0.7, pooled 0.619
    (2.0, {(2, 0): (10, 10), (2, 1): (60, 100), (2, 2): (60, 100)}, 2.501),
    # and the reverse: (1.0 + 0.4 + 0.65) / 3 = 0.683, pooled 184 / 220 = 0.836
    (2.0, {(2, 0): (150, 150), (2, 1): (20, 50), (2, 2): (13, 20)}, 2.0),
    (2.0, {(2, 0): (150, 150), (2, 1): (49, 49)}, 2.0),  # 199 episodes in the bins together
    (2.0, {(2, 0): (150, 150), (2, 1): (50, 50)}, 2.0),  # 200 enough, but the empty 2-handover bin is rate 0: 0.667
    (2.0, {(2, 0): (150, 150), (2, 1): (49, 49), (2, 2): (1, 1)}, 2.501),  # 200 episodes, every bin at rate 1
    (2.0, {(2, 3): (200, 200)}, 2.0),  # 3 handovers never count
    (2.0, {(3, 0): (200, 200)}, 2.0),  # another count never counts
    (2.501, {(2, 0): (200, 200), (2, 1): (200, 200), (2, 2): (200, 200)}, 3.002),  # floor(2.501) = 2 decides
    (2.501, {(3, 0): (200, 200), (3, 1): (200, 200), (3, 2): (200, 200)}, 2.501),  # not round(2.501) = 3
    (3.002, {(3, 0): (200, 200), (3, 1): (200, 200), (3, 2): (200, 200)}, 3.503),
    (3.002, {(3, 0): (200, 200)}, 3.002),  # two empty bins: (1 + 0 + 0) / 3
    (3.002, {(4, 0): (200, 200), (4, 1): (200, 200), (4, 2): (200, 200)}, 3.002),
    (7.8, {(7, 0): (200, 200), (7, 1): (200, 200), (7, 2): (200, 200)}, 8.0),  # clamped at 8
    (8.0, {(8, 0): (200, 200)}, 8.0),  # final: never fires
])
def test_reference_object_rule(count, bins, expected):
    new, cleared = _objects(count, bins, REFERENCE_COUNT_RULE)
    assert abs(new - expected) < 1e-5, (count, bins, new, expected)
    assert cleared == (abs(new - count) > 1e-5)  # the window restarts exactly when the count changed


@pytest.mark.parametrize("count, bins, fields, expected", [
    # weights min(episodes, 20): (10 x 1.0 + 20 x 0.6 + 20 x 0.6) / 50 = 0.68 (the reference's plain mean 0.733)
    (2.0, {(2, 0): (10, 10), (2, 1): (60, 100), (2, 2): (60, 100)}, {}, 2.0),
    # weight 1 per non-empty bin: (1.0 + 0.6 + 0.6) / 3 = 0.733 > 0.7
    (2.0, {(2, 0): (10, 10), (2, 1): (60, 100), (2, 2): (60, 100)}, {"objects_bin_episodes": 1}, 2.501),
    # a bin's rate counts all its episodes: (20 x 1.0 + 20 x 0.75 + 20 x 0.75) / 60 = 0.833
    (2.0, {(2, 0): (100, 100), (2, 1): (150, 200), (2, 2): (150, 200)}, {}, 2.501),
    (2.0, {(2, 0): (150, 150), (2, 1): (50, 50)}, {}, 2.501),  # the empty 2-handover bin weighs nothing: 1.0
    (2.0, {(2, 0): (150, 150), (2, 1): (49, 49)}, {}, 2.0),  # 199 episodes: one short of min_episodes
    (2.0, {(2, 3): (200, 200)}, {}, 2.0),  # 3 handovers of 2 blocks: no such bin
    # every handover count enters, 3 handovers too: (20 x 1.0 + 20 x 0.0) / 40 = 0.5; without it 1.0
    (3.002, {(3, 1): (200, 200), (3, 3): (0, 20)}, {}, 3.002),
    (3.002, {(3, 1): (200, 200)}, {}, 3.503),
    # a rare bin weighs as its episodes: 20 / (20 + 5) = 0.8 > 0.7, 20 / (20 + 10) = 0.667 is not
    (7.01, {(7, 7): (195, 195), (7, 3): (0, 5)}, {}, 7.511),
    (7.01, {(7, 7): (195, 195), (7, 3): (0, 10)}, {}, 7.01),
    # objects_max_handovers=1: the failed 2-handover bin stays out, (20 + 20) / 40 = 1.0; else 0.667
    (2.0, {(2, 0): (100, 100), (2, 1): (100, 100), (2, 2): (0, 100)}, {"objects_max_handovers": 1}, 2.501),
    (2.0, {(2, 0): (100, 100), (2, 1): (100, 100), (2, 2): (0, 100)}, {}, 2.0),
    (2.501, {(2, 0): (20, 20), (2, 1): (90, 90), (2, 2): (90, 90)}, {}, 3.002),  # floor(2.501) = 2 decides
    (2.501, {(3, 0): (200, 200), (3, 1): (200, 200), (3, 2): (200, 200)}, {}, 2.501),
])
def test_capped_object_rule(count, bins, fields, expected):
    """The default count rule (``objects_rule="capped"``): each handover bin of n = floor(count) blocks
    weighs as its episodes up to ``objects_bin_episodes`` (20), empty bins not at all, all counts 0..n."""
    new, cleared = _objects(count, bins, CurriculumConfig(**fields))
    assert abs(new - expected) < 1e-5, (count, bins, new, expected)
    assert cleared == (abs(new - count) > 1e-5)


def test_objects_rule_names_match_the_kernel_codes():
    for name in ("capped", "reference"):
        assert curriculum_rules(CurriculumConfig(objects_rule=name)).objects_rule == getattr(cur, f"OBJECTS_{name.upper()}")


def test_clamping_and_final_values():
    ready = _stats({(1, 0): (200, 200), (2, 1): (200, 200), (7, 0): (200, 200), (7, 1): (200, 200), (7, 2): (200, 200)})
    c, s = _advance(np.array([0.28, 0.7, 7.8], np.float32), ready)
    assert np.allclose(c, [0.28, 0.8, 7.8]) and (s == 0).all()  # opposite clamped to 0.8
    c, s = _advance(np.array([0.28, 0.8, 7.8], np.float32), ready)
    assert np.allclose(c, [0.30, 0.8, 7.8])  # gap clamped to 0.30
    c, s = _advance(np.array([0.30, 0.8, 7.8], np.float32), ready)
    assert np.allclose(c, [0.30, 0.8, 8.0])  # objects clamped to 8
    c, s = _advance(np.array([0.30, 0.8, 8.0], np.float32), ready)
    assert np.allclose(c, [0.30, 0.8, 8.0]) and np.array_equal(s, ready)  # all final: window kept


def test_fixed_mode_never_changes():
    ready = _stats({(1, 0): (200, 200), (2, 1): (200, 200), (1, 1): (200, 200)})
    c, s = _advance(np.array([0.10, 0.2, 1.0], np.float32), ready, CurriculumConfig(mode="fixed"))
    assert np.allclose(c, [0.10, 0.2, 1.0]) and np.array_equal(s, ready)


@pytest.mark.parametrize("dtype", [wp.bool, wp.int32, wp.float32])
def test_accumulate_episode_stats(dtype):
    stats = wp.zeros((K + 1, K + 1, 2), dtype=wp.float32, device="cpu")
    arr = lambda v, t=wp.int32: wp.array(v, dtype=t, device="cpu")  # noqa: E731
    cur.accumulate_episode_stats(count_mask=arr([1, 1, 0, 1]), success=arr([1, 0, 1, 1], dtype),
                                 num_objects=arr([2, 2, 2, 1]), num_handovers=arr([1, 1, 1, 0]), stats=stats)
    s = stats.numpy()
    assert tuple(s[2, 1]) == (1.0, 2.0) and tuple(s[1, 0]) == (1.0, 1.0) and s.sum() == 5.0
