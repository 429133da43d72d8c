"""USD export of a rollout (tools/export_usd.py): valid stage, one prim per body, true poses.

Uses the shared ``cpu_sim_2`` fixture and only appends to it: it records the current state,
steps, and compares the file with the state after the last step.
"""

from __future__ import annotations

import numpy as np
import pytest

from bimanual_newton.usd import UsdRecorder

pxr = pytest.importorskip("pxr")
from pxr import Usd, UsdGeom, UsdValidation  # noqa: E402

STEPS = 5
"""Control steps recorded: 0.5 s at the default 0.1 s control step."""


def _validate(stage) -> list:
    registry = UsdValidation.ValidationRegistry()
    return UsdValidation.ValidationContext(registry.GetOrLoadAllValidators()).Validate(stage)


def _errors(results) -> list[str]:
    """Messages of the validation results of type Error (Warn/Info results are not failures)."""
    return [
        f"{r.GetName()}: {r.GetMessage()}" for r in results if r.GetType() == UsdValidation.ValidationErrorType.Error
    ]


def test_validator_catches_missing_stage_metadata():
    """The validator run below is live: a bare stage without upAxis/metersPerUnit fails it."""
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.Xform.Define(stage, "/World")
    names = {r.GetName() for r in _validate(stage)}
    assert {"MissingUpAxisMetadata", "MissingMetersPerUnitMetadata"} <= names


def test_recorded_rollout_to_usda(cpu_sim_2, tmp_path):
    sim = cpu_sim_2
    model = sim.model
    worlds = [0, 1]
    recorder = UsdRecorder(model, worlds, fps=1.0 / sim.config.control_dt)
    recorder.record(sim.state_0)
    for _ in range(STEPS):
        sim.step()
        recorder.record(sim.state_0)
    num_frames = STEPS + 1
    path = tmp_path / "rollout.usda"
    prim_count = recorder.save(path)

    stage = Usd.Stage.Open(str(path))
    assert stage is not None
    assert prim_count == sum(1 for _ in stage.Traverse())
    # Usd 0.26 with all 30 registered validators reports nothing at all for this stage (no
    # warnings either); only Error results fail the test.
    assert _errors(_validate(stage)) == []

    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetStartTimeCode() == 0 and stage.GetEndTimeCode() == num_frames - 1

    body_prims = {p.GetCustomDataByKey("newtonBody"): p for p in stage.Traverse() if p.HasCustomDataKey("newtonBody")}
    per_world = sim.scene.indices.bodies_per_world
    assert len(body_prims) == per_world * len(worlds)
    assert sorted(body_prims) == list(range(per_world * len(worlds)))  # one prim per body, no gaps

    frames = np.stack(recorder.frames)
    assert frames.shape == (num_frames, per_world * len(worlds), 7)
    for b, prim in body_prims.items():
        translate = prim.GetAttribute("xformOp:translate")
        orient = prim.GetAttribute("xformOp:orient")
        assert translate.GetTimeSamples() == list(range(num_frames)), prim.GetPath()
        assert orient.GetTimeSamples() == list(range(num_frames)), prim.GetPath()
        got = np.array([translate.Get(f) for f in range(num_frames)])
        np.testing.assert_allclose(got, frames[:, b, :3], atol=1e-6, err_msg=str(prim.GetPath()))
        # Each visible shape of the body is a geometry prim under it.
        assert any(c.IsA(UsdGeom.Gprim) for c in prim.GetChildren()), prim.GetPath()

    # A block's pose in the file at the last frame is the simulator's after the last step.
    block = int(sim.scene.indices.object_body.numpy()[1, 0])
    body_q = sim.state_0.body_q.numpy()[block]
    prim = body_prims[block]
    np.testing.assert_allclose(prim.GetAttribute("xformOp:translate").Get(num_frames - 1), body_q[:3], atol=1e-5)
    q = prim.GetAttribute("xformOp:orient").Get(num_frames - 1)
    q_xyzw = np.array([*q.GetImaginary(), q.GetReal()])
    assert abs(np.dot(q_xyzw, body_q[3:])) == pytest.approx(1.0, abs=1e-5)
    world = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode(num_frames - 1)).ExtractTranslation()
    np.testing.assert_allclose(world, body_q[:3], atol=1e-5)  # no world offsets above the body
