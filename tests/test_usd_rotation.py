"""USD orientations: random body rotations written by the recorder read back as the same rotations.

One identity rotation proves nothing (any component order reads it back); here every body gets a
random rotation in every frame, and pxr reads the file back: the orient samples as quaternions
(up to sign) and USD's own composed world transform as rotation matrices, compared with a NumPy
rotation matrix from the quaternion written. Shapes turned inside their body (link capsules)
keep their local rotation.
"""

from __future__ import annotations

import numpy as np
import pytest

from bimanual_newton.usd import UsdRecorder

pxr = pytest.importorskip("pxr")
from pxr import Tf, Usd, UsdGeom  # noqa: E402

FRAMES = 3


def random_quaternions(rng, count: int) -> np.ndarray:
    """(count, 4) uniform random unit quaternions, x y z w."""
    q = rng.normal(size=(count, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def rotation_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """3x3 rotation of a unit quaternion (x, y, z, w), column-vector convention."""
    x, y, z, w = q_xyzw
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def xyzw(gf_quat) -> np.ndarray:
    return np.array([*gf_quat.GetImaginary(), gf_quat.GetReal()])


def same_rotation(a: np.ndarray, b: np.ndarray, atol: float = 1e-6) -> bool:
    return np.allclose(a, b, atol=atol) or np.allclose(a, -b, atol=atol)


@pytest.mark.parametrize("suffix", [".usda", ".usdc"])
def test_random_rotations_read_back(cpu_scene_2, tmp_path, suffix):
    model = cpu_scene_2.model
    rng = np.random.default_rng(5)
    state = model.state()
    recorder = UsdRecorder(model, [1], fps=10.0)  # world 1 only: bodies keep their model index
    written = []
    for _ in range(FRAMES):
        body_q = np.concatenate([rng.uniform(-1.0, 1.0, size=(model.body_count, 3)),
                                 random_quaternions(rng, model.body_count)], axis=1).astype(np.float32)
        state.body_q.assign(body_q)
        recorder.record(state)
        written.append(body_q.astype(np.float64))
    path = tmp_path / f"rotations{suffix}"
    recorder.save(path)

    stage = Usd.Stage.Open(str(path))
    prims = {p.GetCustomDataByKey("newtonBody"): p for p in stage.Traverse() if p.HasCustomDataKey("newtonBody")}
    body_world = model.body_world.numpy()
    assert sorted(prims) == np.flatnonzero(body_world == 1).tolist()
    cache = [UsdGeom.XformCache(Usd.TimeCode(f)) for f in range(FRAMES)]
    for b, prim in prims.items():
        orient = prim.GetAttribute("xformOp:orient")
        for f in range(FRAMES):
            q = written[f][b, 3:]
            assert same_rotation(xyzw(orient.Get(f)), q), (prim.GetPath(), f, xyzw(orient.Get(f)), q)
            m = np.array(cache[f].GetLocalToWorldTransform(prim))  # row vectors: p' = p M
            np.testing.assert_allclose(m[:3, :3].T, rotation_matrix(q), atol=1e-6, err_msg=str(prim.GetPath()))
            np.testing.assert_allclose(m[3, :3], written[f][b, :3], atol=1e-6)

    # Shapes carry their own rotation inside the body (capsules from link to link).
    shape_body, shape_xform, labels = model.shape_body.numpy(), model.shape_transform.numpy(), list(model.shape_label)
    turned = 0
    for s in range(model.shape_count):
        b = int(shape_body[s])
        if b not in prims or np.allclose(np.abs(shape_xform[s, 6]), 1.0):
            continue
        child = prims[b].GetChild(Tf.MakeValidIdentifier(labels[s].rsplit("/", 1)[-1]))
        if not child or not child.GetAttribute("xformOp:orient"):
            continue
        local = xyzw(child.GetAttribute("xformOp:orient").Get())
        assert same_rotation(local, shape_xform[s, 3:]), (child.GetPath(), local, shape_xform[s, 3:])
        m = np.array(cache[-1].GetLocalToWorldTransform(child))
        expected = rotation_matrix(written[-1][b, 3:]) @ rotation_matrix(shape_xform[s, 3:])
        if not child.IsA(UsdGeom.Cube):  # cubes carry a scale op
            np.testing.assert_allclose(m[:3, :3].T, expected, atol=1e-5, err_msg=str(child.GetPath()))
        turned += 1
    assert turned >= 7, f"only {turned} turned shapes found"
