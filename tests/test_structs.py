"""The kernels' parameter structs are built by one builder (``kernels.structs.struct_from``) from
the config each is handed: plain copies by field name, derived values by name, nothing left unset."""

from __future__ import annotations

import dataclasses

import pytest

from bimanual_newton.config import FINGER_MODES, ActionConfig, CurriculumConfig, SafetyConfig, TaskConfig
from kernels.actions import FINGER_CODES, action_rule
from kernels.curriculum import CurriculumRules
from kernels.safety import force_rule
from kernels.structs import struct_from
from kernels.task import TaskRule, task_rule


def test_a_struct_takes_named_values_then_the_configs_fields_and_refuses_gaps():
    task = dataclasses.replace(TaskConfig(), success_distance=0.0625, idle_steps=7)
    rule = task_rule(task, fall_z=0.3, table_hit_z=0.45, early_end_start=99)
    assert (rule.success_distance, rule.idle_steps, rule.early_end_start) == (0.0625, 7, 99)
    assert (rule.fall_z, rule.table_hit_z, rule.time_limit_per_slot) == (0.3, 0.45, 0)
    assert task_rule(dataclasses.replace(task, time_limit_per_slot=True), fall_z=0, table_hit_z=0).time_limit_per_slot == 1
    with pytest.raises(ValueError, match="TaskRule: fall_z, table_hit_z neither given nor a field of TaskConfig"):
        struct_from(TaskRule, task)
    with pytest.raises(ValueError, match="TaskRule: no field idle_time"):
        struct_from(TaskRule, task, fall_z=0.0, table_hit_z=0.0, idle_time=3)


def test_the_rule_builders_read_their_configs():
    safety = SafetyConfig(finger_force_limit=12.5, force_penalty=0.03, max_penalty=0.9)
    rule = force_rule(safety)
    assert (rule.force_limit, rule.penalty_per_newton, rule.max_penalty) == (12.5, 0.03, 0.9)
    action = dataclasses.replace(ActionConfig(), max_tcp_speed=1.5, finger_mode="absolute", finger_step=0.02)
    rule = action_rule(action, control_dt=0.1, arm_drive="ramp")
    assert rule.max_step == pytest.approx(0.15) and rule.finger_mode == FINGER_CODES["absolute"]
    assert rule.finger_step == 0.02 and rule.brake_decel == action.ramp_brake_decel
    assert action_rule(action, control_dt=0.1).brake_decel == 0.0
    assert tuple(FINGER_CODES) == FINGER_MODES  # the config's names, the kernel's codes
    from bimanual_newton.curriculum import curriculum_rules

    rules = curriculum_rules(dataclasses.replace(CurriculumConfig(), min_episodes=37, gap_step=0.07))
    assert (rules.min_episodes, rules.gap_step) == (37.0, 0.07) and isinstance(rules.min_episodes, float)
    assert set(CurriculumRules.vars) >= {"min_episodes", "gap_rule", "objects_rule"}
