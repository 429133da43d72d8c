"""USD export of simulated rollouts: body poses of chosen worlds as a time-sampled USD stage.

One ``UsdGeom.Xform`` per body under ``/World/world_<w>`` with a time-sampled translate and
orient (one sample per recorded frame, time code = frame, ``timeCodesPerSecond`` = ``fps``),
and each visible shape of the body as a geometry prim under it (boxes as scaled ``Cube``,
capsules as ``Capsule``). Z up, metres (``metersPerUnit`` 1). Worlds are not offset: every
position in the file is the simulator's true world position.

A tool steps its own env, calls ``recorder.record(state)`` after every control step, then
``recorder.save(path)``. ``pxr`` (usd-core) is imported only when a stage is written, so
importing this module works on machines without usd-core.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import newton

_BODY_KEY = "newtonBody"
"""customData key of a body prim: the body's index in the Newton model."""

_GEOMETRY = {newton.GeoType.BOX, newton.GeoType.CAPSULE, newton.GeoType.SPHERE, newton.GeoType.CYLINDER}
"""Shape types written as USD geometry; others (meshes, planes, ...) are skipped with a note."""

_COLOURS = (
    ("table", (0.55, 0.40, 0.25)),
    ("object", (0.85, 0.25, 0.20)),
    ("finger", (0.20, 0.20, 0.22)),
    ("pad", (0.10, 0.10, 0.10)),
    ("", (0.88, 0.88, 0.90)),
)
"""Display colour by the first matching substring of a shape's or body's label."""


def shape_colour(label: str) -> tuple[float, float, float]:
    """Display colour of a shape or body by its label (the first match in ``_COLOURS``)."""
    return next(c for key, c in _COLOURS if key in label)


def select_bodies(model: newton.Model, worlds: list[int] | None = None) -> np.ndarray:
    """Model indices of the bodies of ``worlds`` (all worlds if None) and of the shared world -1."""
    body_world = model.body_world.numpy()
    if worlds is None:
        return np.arange(model.body_count)
    bad = [w for w in worlds if not 0 <= w < model.world_count]
    if bad:
        raise ValueError(f"worlds {bad} out of range [0, {model.world_count})")
    return np.flatnonzero(np.isin(body_world, list(worlds) + [-1]))


class UsdRecorder:
    """Collects body poses of chosen worlds, one frame per :meth:`record`, and writes a USD stage.

    Args:
        model: The Newton model whose states are recorded.
        worlds: World indices to keep (all if None); bodies of the shared world -1 are always kept.
        fps: Frames per second of the recording [Hz], normally the control rate ``1 / control_dt``.
    """

    def __init__(self, model: newton.Model, worlds: list[int] | None = None, fps: float = 10.0):
        if fps <= 0.0:
            raise ValueError(f"fps must be > 0, got {fps}")
        self.model = model
        self.fps = fps
        self.body_ids = select_bodies(model, worlds)
        """(B,) model indices of the recorded bodies."""
        self.frames: list[np.ndarray] = []
        """Recorded (B, 7) body poses (x, y, z, qx, qy, qz, qw), world frame [m]."""

    def record(self, state: newton.State):
        """Append the current body poses of ``state`` (one device-to-host copy)."""
        self.frames.append(state.body_q.numpy()[self.body_ids].copy())

    def save(self, path: str | Path) -> int:
        """Write the recorded frames to ``path`` (.usda text, .usd/.usdc binary); returns the prim count."""
        if not self.frames:
            raise RuntimeError("UsdRecorder.save: nothing recorded (call record(state) first)")
        return write_stage(self.model, self.body_ids, np.stack(self.frames), path, self.fps)


def _unique_name(name: str, taken: set[str]) -> str:
    from pxr import Tf

    base = Tf.MakeValidIdentifier(name)
    out, i = base, 1
    while out in taken:
        out, i = f"{base}_{i}", i + 1
    taken.add(out)
    return out


def _define_shape(stage, parent_path, name: str, geo: int, scale: np.ndarray, xform: np.ndarray, colour):
    """One geometry prim for a Newton shape (local pose ``xform`` = p, quat xyzw; ``scale`` as Newton's)."""
    from pxr import Gf, UsdGeom

    path = parent_path.AppendChild(name)
    if geo == newton.GeoType.BOX:
        prim = UsdGeom.Cube.Define(stage, path)
        prim.CreateSizeAttr(2.0)
        half = (1.0, 1.0, 1.0)
    elif geo == newton.GeoType.SPHERE:
        prim = UsdGeom.Sphere.Define(stage, path)
        prim.CreateRadiusAttr(float(scale[0]))
        r = float(scale[0])
        half = (r, r, r)
    else:  # capsule, cylinder: Newton's (radius, half_height) along local z
        cls = UsdGeom.Capsule if geo == newton.GeoType.CAPSULE else UsdGeom.Cylinder
        prim = cls.Define(stage, path)
        r, hh = float(scale[0]), float(scale[1])
        prim.CreateRadiusAttr(r)
        prim.CreateHeightAttr(2.0 * hh)
        prim.CreateAxisAttr(UsdGeom.Tokens.z)
        half = (r, r, hh + (r if geo == newton.GeoType.CAPSULE else 0.0))
    prim.CreateExtentAttr([Gf.Vec3f(*(-h for h in half)), Gf.Vec3f(*half)])
    prim.CreateDisplayColorAttr([Gf.Vec3f(*colour)])
    prim.AddTranslateOp().Set(Gf.Vec3d(*(float(v) for v in xform[:3])))
    qx, qy, qz, qw = (float(v) for v in xform[3:7])
    prim.AddOrientOp().Set(Gf.Quatf(qw, qx, qy, qz))
    if geo == newton.GeoType.BOX:
        prim.AddScaleOp().Set(Gf.Vec3f(*(float(v) for v in scale[:3])))
    return prim


def write_stage(model: newton.Model, body_ids: np.ndarray, frames: np.ndarray, path: str | Path, fps: float) -> int:
    """Write a USD stage of the bodies ``body_ids`` posed by ``frames`` ((F, B, 7)); returns the prim count.

    Layout: ``/World/world_<w>/<body>`` (``/World/shared`` for world -1) is an Xform per body
    with time-sampled ``xformOp:translate`` (double3) and ``xformOp:orient`` (quatf) at time
    codes 0..F-1, and customData ``newtonBody`` = the model body index; under it one geometry
    prim per visible, non-site shape. Static shapes (no body) of the chosen worlds go under
    ``/World/.../static``.
    """
    from pxr import Gf, Sdf, Usd, UsdGeom

    path = Path(path)
    if path.suffix not in (".usda", ".usd", ".usdc"):
        raise ValueError(f"USD path must end in .usda, .usd or .usdc, got {path}")
    frames = np.asarray(frames, dtype=np.float64)
    if frames.ndim != 3 or frames.shape[1:] != (len(body_ids), 7):
        raise ValueError(f"frames must be (F, {len(body_ids)}, 7), got {frames.shape}")
    if not np.isfinite(frames).all():
        bad = sorted({int(body_ids[b]) for b in np.argwhere(~np.isfinite(frames))[:, 1]})
        raise ValueError(f"non-finite poses of bodies {bad[:10]} ({len(bad)} bodies); not writing {path}")
    num_frames = frames.shape[0]

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(fps)
    stage.SetFramesPerSecond(fps)
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(num_frames - 1)
    root = UsdGeom.Xform.Define(stage, "/World").GetPrim()
    stage.SetDefaultPrim(root)

    body_world = model.body_world.numpy()
    body_label = list(model.body_label)
    shape_body = model.shape_body.numpy()
    shape_world = model.shape_world.numpy()
    shape_type = model.shape_type.numpy()
    shape_flags = model.shape_flags.numpy()
    shape_scale = model.shape_scale.numpy()
    shape_xform = model.shape_transform.numpy()
    shape_label = list(model.shape_label)
    site = int(newton.ShapeFlags.SITE)
    visible = int(newton.ShapeFlags.VISIBLE)

    groups: dict[int, tuple[Sdf.Path, set[str]]] = {}

    def group(w: int):
        if w not in groups:
            gpath = root.GetPath().AppendChild("shared" if w < 0 else f"world_{w}")
            UsdGeom.Xform.Define(stage, gpath)
            groups[w] = (gpath, set())
        return groups[w]

    body_paths, translate_paths, orient_paths = {}, [], []
    for b in body_ids:
        gpath, taken = group(int(body_world[b]))
        bpath = gpath.AppendChild(_unique_name(body_label[b].replace("/", "_"), taken))
        xf = UsdGeom.Xform.Define(stage, bpath)
        xf.GetPrim().SetCustomDataByKey(_BODY_KEY, int(b))
        translate_paths.append(xf.AddTranslateOp().GetAttr().GetPath())
        orient_paths.append(xf.AddOrientOp().GetAttr().GetPath())
        body_paths[int(b)] = (bpath, set())

    worlds_kept = {int(w) for w in body_world[body_ids]}
    skipped, statics = {}, {}
    for s in range(model.shape_count):
        b = int(shape_body[s])
        if shape_flags[s] & site or not shape_flags[s] & visible:
            continue
        if b >= 0 and b not in body_paths:
            continue
        if b < 0 and int(shape_world[s]) not in worlds_kept | {-1}:
            continue
        geo = int(shape_type[s])
        if geo not in _GEOMETRY:
            skipped[newton.GeoType(geo).name] = skipped.get(newton.GeoType(geo).name, 0) + 1
            continue
        if b >= 0:
            parent, taken = body_paths[b]
        else:  # static shape: posed in the world frame by its shape transform
            w = int(shape_world[s])
            if w not in statics:
                gpath, taken = group(w)
                statics[w] = (gpath.AppendChild(_unique_name("static", taken)), set())
                UsdGeom.Xform.Define(stage, statics[w][0])
            parent, taken = statics[w]
        label = shape_label[s] or f"shape{s}"
        name = _unique_name(label.rsplit("/", 1)[-1], taken)
        _define_shape(stage, parent, name, geo, shape_scale[s], shape_xform[s], shape_colour(label))
    if skipped:
        print(f"export_usd: skipped shapes of unsupported types {skipped}")

    layer = stage.GetRootLayer()
    with Sdf.ChangeBlock():
        for i in range(len(body_ids)):
            for f in range(num_frames):
                x, y, z, qx, qy, qz, qw = frames[f, i]
                layer.SetTimeSample(translate_paths[i], f, Gf.Vec3d(x, y, z))
                layer.SetTimeSample(orient_paths[i], f, Gf.Quatf(qw, qx, qy, qz))
    path.parent.mkdir(parents=True, exist_ok=True)
    if not layer.Export(str(path)):
        raise RuntimeError(f"could not write {path}")
    return sum(1 for _ in stage.Traverse())
