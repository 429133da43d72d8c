"""The scene: per-world layout changes stay in their world; a short rollout stays finite."""

from __future__ import annotations

import mujoco_warp
import numpy as np
import pytest

from bimanual_newton.config import SimConfig
from bimanual_newton.sim import Simulation
from scenes.scene import arm_base_xform, build_scene, resting_block_poses, table_xform


@pytest.fixture(scope="module")
def three_worlds():
    sim = Simulation(build_scene(3, device="cpu"))
    sim.place_blocks(resting_block_poses(sim.scene.config, 4))
    return sim


def _world_bodies(sim, w):
    per = sim.scene.indices.bodies_per_world
    return sim.state_0.body_q.numpy()[w * per:(w + 1) * per]


def test_layout_change_moves_only_that_world(three_worlds):
    """World 1 gets a wider gap and offset, turned bases: its tables and arms move there (rigidly),
    worlds 0 and 2 stay identical to each other and to their start."""
    sim = three_worlds
    cfg, idx = sim.scene.config, sim.scene.indices
    sim.step()
    start = [_world_bodies(sim, w).copy() for w in range(3)]
    gap = np.full(3, sim.scene.gap, dtype=np.float32)
    gap[1] = 0.30
    offset = np.zeros((3, 2, 3), dtype=np.float32)
    offset[1] = [[0.03, -0.02, 0.1], [-0.01, 0.02, -0.05]]
    sim.table_gap.assign(gap)
    sim.base_offset.assign(offset)
    sim.apply_layout()
    sim.step()
    after = [_world_bodies(sim, w) for w in range(3)]
    # Untouched worlds: identical to each other, bit for bit, and still where they were.
    assert np.array_equal(after[0], after[2])
    assert np.abs(after[0] - start[0]).max() < 1e-4
    local = idx.local
    for arm in range(2):
        table = after[1][local["tables"][arm]]
        assert np.allclose(table[:3], np.array(table_xform(cfg, arm, 0.30).p), atol=1e-5)
        base = after[1][local["arms"][arm].bodies[0]]
        expected = arm_base_xform(cfg, arm, 0.30, *offset[1, arm])
        assert np.allclose(base[:3], np.array(expected.p), atol=1e-5)
        assert abs(abs(np.dot(base[3:], np.array(expected.q))) - 1.0) < 1e-5
        # The arm moved with its base: hand position relative to the base is unchanged.
        hand_before = start[1][local["arms"][arm].hand_body][:3] - start[1][local["arms"][arm].bodies[0]][:3]
        hand_after = after[1][local["arms"][arm].hand_body][:3] - base[:3]
        assert abs(np.linalg.norm(hand_before) - np.linalg.norm(hand_after)) < 2e-3
    assert not np.allclose(after[1], start[1], atol=1e-3)


def test_two_worlds_step_one_second_without_nan(cpu_scene_2):
    sim = Simulation(cpu_scene_2)
    sim.place_blocks(resting_block_poses(sim.scene.config, 8))
    steps = round(1.0 / sim.config.control_dt)
    for _ in range(steps):
        sim.step()
    q, body_q = sim.state_0.joint_q.numpy(), sim.state_0.body_q.numpy()
    assert np.isfinite(q).all() and np.isfinite(body_q).all()
    health = sim.read_health()
    assert health.overflow == {}
    assert 0 < health.peak_rows <= sim.config.constraints_per_world
    assert 0 < health.peak_contacts <= sim.num_worlds * sim.config.contacts_per_world
    assert sim.read_health().peak_rows == 0  # read_health cleared the peaks
    blocks = body_q[sim.scene.indices.object_body.numpy()]
    resting = sim.scene.config.table_top + 0.5 * sim.scene.config.object_size[1]
    assert np.abs(blocks[..., 2] - resting).max() < 2e-3  # all 8 blocks per world rest on the tables


def test_too_few_constraint_rows_is_reported_as_overflow(cpu_scene_2):
    """8 resting blocks need ~130 rows per world: 40 overflow in every world, and the peak shows the need."""
    sim = Simulation(cpu_scene_2, SimConfig(constraints_per_world=40))
    sim.place_blocks(resting_block_poses(sim.scene.config, 8))
    sim.step()
    health = sim.read_health(clear=False)
    assert set(health.overflow) == {0, 1}
    assert all(bits & int(mujoco_warp.OverflowType.NEFC) for bits in health.overflow.values())
    assert health.peak_rows > 40
    assert sim.overflowed_worlds() == health.overflow
    with pytest.raises(RuntimeError, match="constraints_per_world"):
        sim.step()
        sim.check_capacity()
