"""A world that restarts inside ``step`` leaves every other world bit-identical.

Two envs built alike (same seed, same actions) step in lockstep; in env ``a`` worlds 0 and 2 reach
their time limit and restart inside one step, in env ``b`` nothing ends. World 1 must come out of
that step the same in both, bit for bit, in everything a world owns: physics state (poses,
velocities), control (joint targets), layout, the solver's warm start, every episode array
(TCP targets and filter state, goals, counters), the step outputs and both observation buffers.
The restarted worlds must show a fresh episode (counters at zero, warm start cleared, at rest).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bimanual_newton import CurriculumConfig, EnvConfig, TaskConfig, make_env
from scenes.spaces import ACTION_DIM

from .env_access import read, write

N = 3
RESET = np.array([True, False, True])
STEPS_PER_OBJECT = 1000
CONFIG = EnvConfig(
    task=TaskConfig(steps_per_object=STEPS_PER_OBJECT, idle_steps=1000),
    curriculum=CurriculumConfig(mode="fixed", objects_initial=2.0, objects_final=2.0),
    seed=11,
)
EPISODE_ARRAYS = ("actions", "tcp_target", "tcp_target_rot", "tcp_prev", "tcp_vel", "goals", "num_objects",
                  "num_handovers", "object_table", "goal_table", "episode_index", "episode_step", "success_steps",
                  "idle_count", "last_object_pos", "episode_counts")
OUTPUT_ARRAYS = ("reward", "success", "terminated", "truncated", "done", "episode_length", "end_reason", "count_finished")
OBSERVATION_ARRAYS = ("policy", "robot", "objects", "desired", "achieved", "mask", "tokens")


def per_world(env) -> dict[str, np.ndarray]:
    """Everything world-owned, as host arrays with the world as the first axis."""
    sim, model = env.sim, env.sim.model

    def split(flat, count):
        return flat.reshape(N, count // N, *flat.shape[1:])

    out = {
        "joint_q": split(sim.state_0.joint_q.numpy(), model.joint_coord_count),
        "joint_qd": split(sim.state_0.joint_qd.numpy(), model.joint_dof_count),
        "body_q": split(sim.state_0.body_q.numpy(), model.body_count),
        "body_qd": split(sim.state_0.body_qd.numpy(), model.body_count),
        "joint_target_q": split(sim.control.joint_target_q.numpy(), model.joint_coord_count),
        "joint_X_p": split(model.joint_X_p.numpy(), model.joint_count),
        "table_gap": sim.table_gap.numpy(),
        "base_offset": sim.base_offset.numpy(),
        "object_active": sim.object_active.numpy(),
        "qacc_warmstart": sim.solver.mjw_data.qacc_warmstart.numpy(),
    }
    for name in EPISODE_ARRAYS + OUTPUT_ARRAYS:
        out[name] = read(env, name)
    for name in OBSERVATION_ARRAYS:
        out[f"obs.{name}"] = getattr(env.obs_buf, name).numpy()
        out[f"final_obs.{name}"] = getattr(env.final_obs_buf, name).numpy()
    return {k: v.copy() for k, v in out.items()}


@pytest.fixture(scope="module")
def envs():
    return make_env(N, device="cpu", config=CONFIG), make_env(N, device="cpu", config=CONFIG)


def test_restarting_worlds_leave_the_others_bit_identical(envs):
    a, b = envs
    a.reset()
    b.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):  # moving arms: velocities, filter state and warm start are all non-trivial
        actions = torch.rand(N, ACTION_DIM, generator=gen) * 2 - 1
        a.step(actions)
        b.step(actions)
    before = per_world(a)
    for name, value in before.items():  # the two envs really are alike
        assert np.array_equal(value, per_world(b)[name]), name
    assert (before["qacc_warmstart"] != 0).any(axis=1).all(), "warm start should be in use in every world"
    assert (np.abs(before["tcp_vel"]) > 1e-3).any(axis=(1, 2)).all(), "every world's hands should be moving"
    assert (before["joint_q"] != before["joint_target_q"]).any(axis=1).all()

    steps = read(a, "episode_step")
    steps[RESET] = STEPS_PER_OBJECT * read(a, "num_objects")[RESET] - 1  # their last step is the next one
    write(a, "episode_step", steps)
    actions = torch.rand(N, ACTION_DIM, generator=gen) * 2 - 1
    a.step(actions)
    b.step(actions)
    got, want = per_world(a), per_world(b)
    assert got["done"].tolist() == RESET.astype(int).tolist()
    assert not want["done"].any()

    kept = ~RESET
    for name in got:
        assert np.array_equal(got[name][kept], want[name][kept]), f"{name} of an untouched world changed"
    # The same code runs in both envs (a reset pass with an empty mask in b), so a reset that
    # ignored its mask would change b's world 1 too: world 1 must also have just gone on.
    for name in ("goals", "num_objects", "num_handovers", "object_table", "goal_table", "episode_index",
                 "episode_counts", "table_gap", "base_offset", "object_active", "joint_X_p", "tcp_target_rot"):
        assert np.array_equal(got[name][kept], before[name][kept]), f"{name} of a running world changed"
    assert (got["episode_step"][kept] == before["episode_step"][kept] + 1).all()
    assert (got["episode_length"][kept] == got["episode_step"][kept]).all()
    dt = a.sim.config.control_dt
    np.testing.assert_allclose(got["tcp_vel"][kept], (got["tcp_prev"][kept] - before["tcp_prev"][kept]) / dt, atol=1e-4)
    assert (np.abs(got["tcp_vel"][kept]) > 1e-3).any() and (got["qacc_warmstart"][kept] != 0).any()
    assert not np.array_equal(got["tcp_target"][kept], got["tcp_prev"][kept])  # the filter was not restarted

    # The restarted worlds: a fresh episode, at rest, no warm start, the action filter at the TCP.
    for name in ("episode_step", "success_steps", "idle_count"):
        assert (got[name][RESET] == 0).all(), name
    assert (got["episode_counts"][RESET] == 1).all()
    assert (got["episode_index"][RESET] == before["episode_index"][RESET] + 1).all()
    assert (got["qacc_warmstart"][RESET] == 0).all()
    assert (got["joint_qd"][RESET] == 0).all()
    assert (got["tcp_vel"][RESET] == 0).all()
    assert np.array_equal(got["tcp_prev"][RESET], got["tcp_target"][RESET])
    assert not np.array_equal(got["joint_q"][RESET], want["joint_q"][RESET])
