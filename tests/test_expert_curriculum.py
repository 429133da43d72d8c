"""benchmarks.expert_curriculum: the scripted expert as a training run's policy moves the curricula
(the success rules fire on its episodes), the progress rows count what was stepped, and the run
stops when every curriculum is final."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from benchmarks.expert_curriculum import drive, finished
from bimanual_newton import EnvConfig, make_env
from bimanual_newton.config import CurriculumConfig
from bimanual_newton.expert import ScriptedExpert


def test_finished_needs_every_curriculum_at_its_final_value():
    c = CurriculumConfig()
    final = {"table_gap": c.gap_final, "opposite_goal_prob": c.opposite_final, "object_count": c.objects_final}
    assert finished(final, c)
    for key, short in (("table_gap", 0.29), ("opposite_goal_prob", 0.79), ("object_count", 7.99)):
        assert not finished({**final, key: short}, c), key


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["success", "fixed"])
def test_the_expert_moves_the_curricula_of_a_training_style_run(mode):
    """4 worlds, 1 block at gap 0.10, cohorts of 4 episodes and statistics of 1 enough: the expert's
    successes raise a curriculum value (values only ever up); a fixed curriculum
    stays where it started."""
    curriculum = replace(CurriculumConfig(min_episodes=1, cohort_episodes=4, cohort_steps=1), mode=mode)
    env = make_env(4, "cpu", EnvConfig(seed=0, curriculum=curriculum))
    rows = drive(env, ScriptedExpert(env), max_minutes=10.0, max_steps=120, progress_s=0.0)
    assert rows[-1]["env_steps"] == 120 * 4 and [r["env_steps"] for r in rows] == sorted(r["env_steps"] for r in rows)
    assert sum(r["episodes"] for r in rows) >= 8 and all(r["success"] is None or r["success"] >= 0.5 for r in rows)
    for key in ("table_gap", "opposite_goal_prob", "object_count"):
        values = [r[key] for r in rows]
        assert values == sorted(values), (key, values)
    start = (curriculum.gap_initial, curriculum.opposite_initial, curriculum.objects_initial)
    end = (rows[-1]["table_gap"], rows[-1]["opposite_goal_prob"], rows[-1]["object_count"])
    if mode == "success":
        assert any(e > s + 1e-6 for e, s in zip(end, start)), rows[-1]
    else:
        assert end == pytest.approx(start), rows[-1]
    torch.testing.assert_close(env.curriculum.cpu(), torch.tensor([rows[-1][k] for k in
                                                                   ("table_gap", "opposite_goal_prob", "object_count")]))
