"""Shared pytest fixtures: small scenes and simulations on Warp's CPU device.

Session-scoped, so the solver is built once per test run (the first CPU compile of the MuJoCo
Warp kernels takes 1-2 minutes; later runs load them from Warp's kernel cache).

A test that steps a shared simulation changes it for every test after it: such a test must
only append (read the current state, step, read again) and never assume the initial state,
the block layout or the step count. A test that needs a state of its own builds its own scene.
"""

from __future__ import annotations

import pytest

from bimanual_newton.sim import Simulation
from scenes.scene import Scene, build_scene


@pytest.fixture(scope="session")
def cpu_scene_2() -> Scene:
    """Two worlds of the default scene on the CPU (model and index maps only; never stepped)."""
    return build_scene(2, device="cpu")


@pytest.fixture(scope="session")
def cpu_sim_2(cpu_scene_2: Scene) -> Simulation:
    """A :class:`Simulation` of ``cpu_scene_2`` with the default ``SimConfig``; shared, append only."""
    return Simulation(cpu_scene_2)
