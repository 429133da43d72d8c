"""Configuration is data: YAML and dicts fill it, bad values fail early with their name and value."""

from __future__ import annotations

import pytest

from bimanual_newton import CurriculumConfig, EnvConfig, TaskConfig
from bimanual_newton.config import SimConfig, config_from_dict
from scenes.config import TABLE_GAP


def test_yaml_fills_nested_fields(tmp_path):
    path = tmp_path / "env.yaml"
    path.write_text("seed: 7\nsim:\n  substeps: 10\n  box_collider: ccd\ntask:\n  success_distance: 0.04\n"
                    "curriculum:\n  mode: fixed\n  objects_initial: 2.0\n")
    cfg = EnvConfig.from_yaml(str(path))
    assert cfg.seed == 7 and cfg.sim.substeps == 10 and cfg.sim.box_collider == "ccd"
    assert cfg.task.success_distance == 0.04 and cfg.curriculum.mode == "fixed"
    assert cfg.curriculum.objects_initial == 2.0
    assert cfg.sim.dt == SimConfig().dt and cfg.action == EnvConfig().action  # the rest keeps its defaults


def test_unknown_keys_are_named():
    with pytest.raises(ValueError, match=r"unknown EnvConfig.sim keys \['substep'\]"):
        EnvConfig.from_dict({"sim": {"substep": 10}})


@pytest.mark.parametrize("make, message", [
    (lambda: SimConfig(substeps=5), "substeps must be even and >= 2.*got 5"),
    (lambda: SimConfig(cone="cubic"), "cone must be.*'cubic'"),
    (lambda: SimConfig(box_collider="gjk"), "box_collider must be.*'gjk'"),
    (lambda: SimConfig(dt=0.05), r"dt must be in \(0, 0.02\] s, got 0.05"),
    (lambda: TaskConfig(steps_per_object=0), "steps_per_object must be >= 1, got 0"),
    (lambda: CurriculumConfig(mode="linear"), "mode must be 'success' or 'fixed', got 'linear'"),
    (lambda: EnvConfig(curriculum=CurriculumConfig(objects_final=9.0)), r"objects_final \(9.0\) exceeds"),
    (lambda: CurriculumConfig(objects_rule="pooled"), r"objects_rule must be one of \('capped', 'reference'\), got 'pooled'"),
    (lambda: CurriculumConfig(objects_bin_episodes=0), r"objects_bin_episodes must be in \[1, 100000\], got 0"),
    (lambda: CurriculumConfig(objects_max_handovers=17), r"objects_max_handovers must be None or in \[0, 16\], got 17"),
    (lambda: CurriculumConfig(gap_jitter=-0.01), r"gap_jitter must be in \[0.0, 1.0\], got -0.01"),
])
def test_bad_values_name_themselves(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_benchmark_options_fill_sim_config():
    import argparse

    from bimanual_newton.cli import add_sim_args, sim_config

    p = argparse.ArgumentParser()
    add_sim_args(p)
    args = ["--iterations", "10", "--box-collider", "ccd", "--tolerance", "1e-6", "--ls-tolerance", "0.001"]
    cfg = sim_config(p.parse_args(args))  # none of these values is a default
    assert (cfg.solver_iterations, cfg.box_collider, cfg.tolerance, cfg.ls_tolerance) == (10, "ccd", 1e-6, 0.001)
    assert cfg.substeps == SimConfig().substeps
    with pytest.raises(SystemExit, match="substeps must be even.*got 3"):
        sim_config(p.parse_args(["--substeps", "3"]))


def test_fixed_curriculum_holds_its_values_within_the_default_ranges():
    """``CurriculumConfig.fixed``: mode "fixed", the held values as initials, each final the default's
    (gap 0.30, opposite 0.8, objects 8) or the held value if larger; fields override any of it."""
    c = CurriculumConfig.fixed(gap=0.2, objects=3, opposite=1.0)
    assert (c.mode, c.gap_initial, c.opposite_initial, c.objects_initial) == ("fixed", 0.2, 1.0, 3.0)
    assert (c.gap_final, c.opposite_final, c.objects_final) == (0.30, 1.0, 8.0)
    wide = CurriculumConfig.fixed(gap=0.5, objects=1, opposite=0.0, objects_final=1.0, gap_jitter=0.0)
    assert (wide.gap_final, wide.opposite_final, wide.objects_final, wide.gap_jitter) == (0.5, 0.8, 1.0, 0.0)
    assert CurriculumConfig().gap_initial == TABLE_GAP == 0.10  # the one default gap
    assert CurriculumConfig.fixed(gap=0.1, objects=2, opposite=0.2) != CurriculumConfig()


def test_saved_configs_drop_the_removed_sampling_options():
    """A checkpoint saved with the split and yaw options that remain (any yaw range: it only served the
    removed one) reads as today's task; one that used a removed option is refused, naming it."""
    from train.checkpoint import CheckpointError, upgrade_configs

    task = {"table_split": "reference", "object_yaw": "flip", "object_yaw_noise": 0.5, "idle_steps": 7}
    configs = upgrade_configs({"env": {"task": dict(task)}})
    assert TaskConfig(**configs["env"]["task"]) == TaskConfig(idle_steps=7)
    for name, value in (("table_split", "coin"), ("object_yaw", "noise")):
        with pytest.raises(CheckpointError, match=f"env.task.{name} is '{value}', an option removed"):
            upgrade_configs({"env": {"task": {**task, name: value}}})


def test_a_nested_section_keeps_the_enclosing_defaults_other_fields():
    """YAML ``toy: {task: {steps_per_object: 30}}`` changes that one field of the toy's task: its
    other settings stay the toy's (idle_steps 10), not ``TaskConfig()``'s (25); the env's nested
    sections (plain class defaults) read the same either way."""
    from bimanual_newton.toy import ToyConfig

    toy = config_from_dict(ToyConfig, {"task": {"steps_per_object": 30}, "num_objects": 2})
    assert (toy.task.steps_per_object, toy.task.idle_steps, toy.num_objects) == (30, ToyConfig().task.idle_steps, 2)
    assert ToyConfig().task.idle_steps == 10 != TaskConfig().idle_steps
    env = EnvConfig.from_dict({"task": {"success_distance": 0.04}, "seed": 3})
    assert env == EnvConfig(task=TaskConfig(success_distance=0.04), seed=3)
