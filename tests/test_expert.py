"""The scripted expert solves 1-block tasks in our physics (CPU, 2 worlds, fixed seed).

End-to-end: the real env (IK, SolverMuJoCo, task kernels) driven by ``ScriptedExpert`` through
``tools.demo.run_episodes``. A 1-block local episode takes ~25 control steps (6-37 over
30 episodes), a 1-block handover at gap 0.10 m ~47 (40-56); the limit is 100 per block, we
require success within 60.
"""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from bimanual_newton import make_env
from bimanual_newton.contract import Observation
from bimanual_newton.expert import Phase, long_axis
from bimanual_newton.expert.scripted import ScriptedExpert
from scenes.config import PandaConfig, SceneConfig
from tools.demo import run_episodes, task_config

NUM_WORLDS = 2
SEED = 0
MAX_STEPS = 60


def _env(task: str, arm_drive: str = "step"):
    scene = SceneConfig(panda=PandaConfig(arm_drive=arm_drive))
    config = task_config(task, objects=1, gap=0.10, seed=SEED, scene=scene)
    # Blocks start on the tables: a block started in the hand goes to a random arm whatever its goal
    # (reference), so it would make a "local" episode a handover half the time.
    return make_env(NUM_WORLDS, "cpu", replace(config, task=replace(config.task, start_in_hand_prob=0.0)))


@pytest.fixture(scope="module")
def local_env():
    return _env("local")


@pytest.fixture(scope="module")
def handover_env():
    return _env("handover")


def test_long_axis_points_along_block_towards_plus_x():
    # Yaw 0.3 about z: quat (0, 0, sin 0.15, cos 0.15) -> axis (cos 0.3, sin 0.3, 0).
    # Yaw pi + 0.3 is the same block turned end for end: the axis is flipped back to +x.
    def yaw_quat(a):
        return torch.tensor([0.0, 0.0, math.sin(a / 2), math.cos(a / 2)])

    axis = long_axis(torch.stack([yaw_quat(0.3), yaw_quat(math.pi + 0.3), yaw_quat(-0.3)]))
    expected = torch.tensor([[math.cos(0.3), math.sin(0.3), 0.0], [math.cos(0.3), math.sin(0.3), 0.0],
                             [math.cos(0.3), -math.sin(0.3), 0.0]])
    torch.testing.assert_close(axis, expected, atol=1e-6, rtol=0)


def _check_solved(env, handovers: int):
    expert = ScriptedExpert(env)
    episodes = run_episodes(env, expert, NUM_WORLDS)
    assert [e.objects for e in episodes] == [1] * NUM_WORLDS
    assert [e.handovers for e in episodes] == [handovers] * NUM_WORLDS
    summary = [(e.world, e.success, e.length) for e in episodes]
    assert all(e.success for e in episodes), f"(world, success, steps): {summary}"
    assert all(e.length <= MAX_STEPS for e in episodes), f"(world, success, steps): {summary}"
    assert [e.expert_handovers for e in episodes] == [handovers] * NUM_WORLDS


@pytest.mark.slow
def test_expert_solves_one_block_local(local_env):
    _check_solved(local_env, handovers=0)


@pytest.mark.slow
def test_expert_solves_one_block_handover(handover_env):
    _check_solved(handover_env, handovers=1)


@pytest.mark.slow
def test_expert_solves_one_block_handover_with_the_ramp_arm_drive():
    _check_solved(_env("handover", arm_drive="ramp"), handovers=1)


@pytest.mark.parametrize("covered, first", [(True, 1), (False, 0)])
def test_a_covered_goal_waits_for_the_block_on_it(local_env, covered, first):
    """Block 0 (local) would go first, but its goal lies under block 1 (bound for the other table):
    block 1 must move first, or setting block 0 down would push it. With the goal free, local first."""
    env = local_env
    obs = Observation(**{name: t.clone() for name, t in env.reset().as_dict().items()})
    rest_z = 0.5 * env.config.scene.object_size[1]
    obs.object_mask.zero_()
    obs.object_mask[:, :2] = 1.0
    obs.objects.zero_()
    obs.objects[:, :2, 6] = 1.0  # identity quaternion (x y z w): long side along x
    obs.objects[:, 0, :3] = torch.tensor([-0.55, -0.15, rest_z])
    obs.objects[:, 1, :3] = torch.tensor([-0.30, 0.10 if covered else -0.25, rest_z])
    obs.desired_goal.zero_()
    obs.desired_goal[:, 0] = torch.tensor([-0.30, 0.10, rest_z])
    obs.desired_goal[:, 1] = torch.tensor([0.40, 0.0, rest_z])
    expert = ScriptedExpert(env)
    expert.act(obs)
    assert expert.obj.tolist() == [first] * NUM_WORLDS
    assert expert.phase.tolist() == [int(Phase.PICK_ABOVE)] * NUM_WORLDS
