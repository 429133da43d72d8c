"""Run an exported policy on a real cell: ``PolicyRunner(FILE)(tcp_pos=..., ...) -> Decision``.

``python -m tools.export_policy CHECKPOINT --format torchscript|onnx --out FILE`` writes FILE: the
trained actor (token features, the shared actor's mirror logic, tanh of the mean) behind a token
builder, so its inputs are the raw pieces a cell has, batched (N worlds, K = ``num_slots``):

=================  ==========  ===========================================================
``tcp_pos``        (N, 2, 3)   each arm's TCP position [m], arm 0 first
``tcp_vel``        (N, 2, 3)   TCP velocity over the last control step [m/s]
``finger_width``   (N, 2)      opening between the pads [m], 0 .. 2 x finger travel
``block_pos``      (N, K, 3)   block centres [m] (a tracker's)
``block_quat``     (N, K, 4)   block orientations, x y z w, unit (either sign)
``goals``          (N, K, 3)   goal positions [m]
``active``         (N, K)      1.0 for blocks in play, 0.0 for empty slots
=================  ==========  ===========================================================

Positions are in the scene frame (``scenes.spaces``): origin on the vertical axis midway between
the tables at table-top height, x across the gap towards arm 1's table, z up. Outputs: ``action``
(N, 8) in [-1, 1] and the ``tokens`` (N, K, 24) the actor saw (the env's ``obs.tokens`` for the
same state). The file carries a JSON ``deploy.json`` (:func:`deploy_spec`): the slot count, the
action scale and the TCP workspace, taken from the checkpoint's ``ActionConfig`` and scene.

:class:`PolicyRunner` loads the file (``torch.jit.load``; onnxruntime for ONNX, else the ``onnx``
package's reference evaluator), takes one state as named numpy arrays (K may be fewer than the
slots: the rest are padded as empty), checks shapes, units, ranges and finiteness with messages
naming the array and the bad value, and returns the action and the TCP targets it implies
(TCP + action x step, clipped to the workspace as ``kernels.actions`` does).
"""

from __future__ import annotations

import json
import warnings
import zipfile
from dataclasses import dataclass

import numpy as np
import torch

from scenes import spaces
from scenes.layout import NUM_ARMS

from .mirror import canonical_quat

SPEC_NAME = "deploy.json"
"""Name of the JSON spec inside the exported file (TorchScript extra file, ONNX metadata key)."""
SPEC_FORMAT = 1
INPUT_NAMES = ("tcp_pos", "tcp_vel", "finger_width", "block_pos", "block_quat", "goals", "active")
OUTPUT_NAMES = ("action", "tokens")
POSITION_MARGIN = 0.05
"""[m] measured positions may lie this far outside the workspace box (a TCP overshoots its clipped
target, a held block sticks out of the hand)."""
SPEED_FACTOR = 1.5
"""A TCP speed above this x ``ActionConfig.max_tcp_speed`` is not a measurement in m/s."""
WIDTH_TOLERANCE = 1e-3
"""[m] finger widths may read this far outside 0 .. 2 x travel (sensor noise)."""
QUAT_TOLERANCE = 1e-3
"""Allowed | |q| - 1 | of a block orientation."""


# --- the exported graph's token builder (torch) ---------------------------------------------
def build_tokens(tcp_pos: torch.Tensor, tcp_vel: torch.Tensor, finger_width: torch.Tensor, block_pos: torch.Tensor,
                 block_quat: torch.Tensor, goals: torch.Tensor, active: torch.Tensor,
                 hide_partner_arm: bool = False) -> torch.Tensor:
    """(N, K, 24) tokens from the raw pieces (shapes in the module docstring), as the env's
    ``kernels.observations.compute_observations_kernel`` writes them: every token carries both arms'
    [tcp_pos, tcp_vel, finger_width] (arm 1's zeros with ``hide_partner_arm``), then its slot's
    position, canonical quaternion and goal, all zeros for an empty slot."""
    robot = torch.cat((tcp_pos, tcp_vel, finger_width.unsqueeze(-1)), -1)  # (N, 2, 7)
    if hide_partner_arm:
        robot = robot * robot.new_tensor([1.0, 0.0]).view(1, NUM_ARMS, 1)
    a = active.unsqueeze(-1)
    objects = torch.cat((block_pos * a, canonical_quat(block_quat) * a), -1)  # (N, K, 7)
    k = block_pos.shape[1]
    return torch.cat((robot.flatten(1).unsqueeze(1).expand(-1, k, -1), objects, goals * a), -1)


def deploy_spec(scene, action, control_dt: float, arm_drive: str, hide_partner_arm: bool, **source) -> dict:
    """The plain numbers a runner needs, from a ``SceneConfig``, an ``ActionConfig`` and the control period.

    ``region_centre_x``: arm 1's region centre is ``c0 + c1 x gap`` (``SceneConfig.region_centre_x``,
    linear in the gap; arm 0's is its negative); ``workspace``: the arm-local box of ``ActionConfig``
    (``kernels.actions.workspace_point``); ``source``: anything else worth keeping (checkpoint, symmetry)."""
    from scenes.panda import FINGER_TRAVEL

    c0 = float(scene.region_centre_x(1, 0.0))
    return {
        "format": SPEC_FORMAT,
        "num_slots": int(scene.max_objects),
        "inputs": list(INPUT_NAMES),
        "outputs": list(OUTPUT_NAMES),
        "max_step": float(action.max_tcp_speed * control_dt),
        "max_tcp_speed": float(action.max_tcp_speed),
        "target_filter": float(action.target_filter),
        "brake_decel": float(action.ramp_brake_decel) if arm_drive == "ramp" else 0.0,
        "workspace": {"x": list(action.workspace_x), "y": list(action.workspace_y), "z": list(action.workspace_z)},
        "region_centre_x": [c0, float(scene.region_centre_x(1, 1.0)) - c0],
        "max_finger_width": 2.0 * FINGER_TRAVEL,
        "hide_partner_arm": bool(hide_partner_arm),
        "table_top": float(scene.table_top),
        "source": source,
    }


# --- loading ---------------------------------------------------------------------------------
def load_exported(path: str, runtime: str = "auto"):
    """``(run, spec)``: ``run(inputs: dict of float32 arrays) -> (action, tokens)`` numpy, and the spec.

    TorchScript (a zip archive) runs on ``torch.jit.load``; ONNX on onnxruntime (``runtime="auto"``
    or ``"onnxruntime"``), else on ``onnx.reference`` (``"reference"``; pure Python, slow)."""
    if zipfile.is_zipfile(path):
        files = {SPEC_NAME: ""}
        module = torch.jit.load(path, map_location="cpu", _extra_files=files)
        spec = json.loads(files[SPEC_NAME])

        @torch.no_grad()
        def run(inputs):
            action, tokens = module(*(torch.from_numpy(inputs[k]) for k in INPUT_NAMES))
            return action.numpy(), tokens.numpy()

        return run, check_spec(spec, path)
    if runtime not in ("auto", "onnxruntime", "reference"):
        raise ValueError(f"runtime must be 'auto', 'onnxruntime' or 'reference', got {runtime!r}")
    try:
        import onnx
    except ImportError:
        onnx = None
    try:
        import onnxruntime
    except ImportError:
        if runtime == "onnxruntime" or onnx is None:
            raise ImportError(f"{path} is an ONNX file: install onnxruntime (or onnx) to run it") from None
        onnxruntime = None
    if onnxruntime is not None and runtime != "reference":
        session = onnxruntime.InferenceSession(path, providers=["CPUExecutionProvider"])
        spec = json.loads(session.get_modelmeta().custom_metadata_map[SPEC_NAME])
        return (lambda inputs: tuple(session.run(list(OUTPUT_NAMES), inputs))), check_spec(spec, path)
    from onnx.reference import ReferenceEvaluator

    if runtime == "auto":
        warnings.warn("onnxruntime is not installed: running the ONNX file on onnx.reference (slow)", stacklevel=3)
    model = onnx.load(path)
    spec = json.loads({p.key: p.value for p in model.metadata_props}[SPEC_NAME])
    evaluator = ReferenceEvaluator(model)
    return (lambda inputs: tuple(evaluator.run(list(OUTPUT_NAMES), inputs))), check_spec(spec, path)


def check_spec(spec: dict, path: str) -> dict:
    if spec.get("format") != SPEC_FORMAT or tuple(spec.get("inputs", ())) != INPUT_NAMES:
        raise ValueError(f"{path}: deploy spec format {spec.get('format')} with inputs {spec.get('inputs')}, "
                         f"expected format {SPEC_FORMAT} with {list(INPUT_NAMES)} (re-export with tools.export_policy)")
    return spec


# --- the runner ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Decision:
    """One control step's answer."""

    action: np.ndarray
    """(8,) per arm [dx, dy, dz, finger] in [-1, 1], arm 0 first (``scenes.spaces``)."""
    tcp_targets: np.ndarray
    """(2, 3) TCP targets [m, scene frame]: TCP + action x ``max_step``, clipped to the workspace."""
    tokens: np.ndarray
    """(num_slots, 24) what the actor saw."""


def _fmt(value) -> str:
    """A vector in a message: ``[0.4, 0.07961, -0.1074]``."""
    return "[" + ", ".join(f"{x:.4g}" for x in np.asarray(value, np.float64).ravel()) + "]"


class PolicyRunner:
    """An exported policy on one state given as named numpy arrays (metres, m/s, unit quaternions x y z w).

    ``runner(tcp_pos=(2, 3), tcp_vel=(2, 3), finger_width=(2,), block_pos=(K, 3), block_quat=(K, 4),
    goals=(K, 3), active=(K,), table_gap=None) -> Decision``; K <= ``num_slots``. Entries of inactive
    blocks are ignored (NaN allowed: a block not in play need not be tracked). ``table_gap`` [m] is
    needed only when the arm bases ride on the tables (the workspace moves with the gap). ``ValueError``
    names the array, the index and the bad value. With ``ActionConfig.target_filter < 1`` the TCP
    targets are filtered across calls as the env does; :meth:`reset` starts a new episode."""

    def __init__(self, path: str, runtime: str = "auto"):
        self._run, self.spec = load_exported(path, runtime)
        self.num_slots = int(self.spec["num_slots"])
        self._previous_target = None

    def reset(self):
        """Forget the TCP target filter's state (a new episode)."""
        self._previous_target = None

    # -- geometry ------------------------------------------------------------------------------
    def workspace(self, arm: int, table_gap: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) (3,) corners of arm ``arm``'s TCP box in the scene frame (``kernels.actions.workspace_point``:
        arm-local u = (towards the gap, along the table as that arm sees it, height) -> (c - s u0, -s u1, u2))."""
        c0, c1 = self.spec["region_centre_x"]
        if c1 != 0.0 and table_gap is None:
            raise ValueError("table_gap is needed: the arm bases and workspace ride on the tables")
        gap = 0.0 if table_gap is None else float(table_gap)
        s = -1.0 if arm == 0 else 1.0
        box = self.spec["workspace"]
        xs = [s * (c0 + c1 * gap) - s * u for u in box["x"]]
        ys = [-s * u for u in box["y"]]
        lo = np.array([min(xs), min(ys), box["z"][0]])
        hi = np.array([max(xs), max(ys), box["z"][1]])
        return lo, hi

    def tcp_targets(self, tcp_pos: np.ndarray, tcp_vel: np.ndarray, action: np.ndarray,
                    table_gap: float | None = None) -> np.ndarray:
        """(2, 3) TCP targets of an (8,) action (``kernels.actions.apply_actions_kernel``): TCP + clip(a) x
        max_step, low-pass filtered across calls, clipped per axis to the workspace; with the ramp drive
        the bound a TCP moves towards at speed v is pulled in by its stopping distance v^2 / (2 decel)."""
        per_arm = np.asarray(action, np.float64).reshape(NUM_ARMS, spaces.ARM_ACTION_DIM)
        delta = np.clip(per_arm[:, spaces.ACT_DELTA], -1.0, 1.0)
        raw = tcp_pos + delta * self.spec["max_step"]
        w = self.spec["target_filter"]
        previous = tcp_pos if self._previous_target is None else self._previous_target
        target = w * raw + (1.0 - w) * previous
        out = np.empty_like(target)
        decel = self.spec["brake_decel"]
        for arm in range(NUM_ARMS):
            lo, hi = self.workspace(arm, table_gap)
            if decel > 0.0:
                v, p = tcp_vel[arm], tcp_pos[arm]
                stop = v * v / (2.0 * decel)
                lo = np.where(v < 0.0, np.minimum(lo + stop, np.maximum(p, lo)), lo)
                hi = np.where(v >= 0.0, np.maximum(hi - stop, np.minimum(p, hi)), hi)
            out[arm] = np.clip(target[arm], lo, hi)
        if w < 1.0:
            self._previous_target = out
        return out

    # -- input checks --------------------------------------------------------------------------
    def check_inputs(self, *, tcp_pos, tcp_vel, finger_width, block_pos, block_quat, goals, active,
                     table_gap: float | None = None) -> dict[str, np.ndarray]:
        """The model's inputs (batch of one, padded to ``num_slots``, float32) from one state, or a
        ValueError naming the array and the bad value."""
        arms = NUM_ARMS
        tcp_pos = _array("tcp_pos", tcp_pos, (arms, 3))
        tcp_vel = _array("tcp_vel", tcp_vel, (arms, 3))
        finger_width = _array("finger_width", finger_width, (arms,))
        active = _array("active", active, (None,), finite=False)
        k = active.shape[0]
        if not 1 <= k <= self.num_slots:
            raise ValueError(f"active: {k} blocks, the policy has 1 .. {self.num_slots} slots")
        if not np.all((active == 0.0) | (active == 1.0)):
            bad = int(np.flatnonzero((active != 0.0) & (active != 1.0))[0])
            raise ValueError(f"active[{bad}] = {active[bad]}: must be 0 or 1")
        on = active == 1.0
        if not on.any():
            raise ValueError("active: no block is active")
        blocks = {name: _array(name, value, (k, dim), finite=False)
                  for name, value, dim in (("block_pos", block_pos, 3), ("block_quat", block_quat, 4),
                                           ("goals", goals, 3))}
        for name, value in blocks.items():
            _check_finite(name, np.where(on[:, None], value, 0.0))
        if table_gap is not None and not (np.isfinite(table_gap) and 0.0 <= table_gap <= 2.0):
            raise ValueError(f"table_gap = {table_gap} m: must be in [0, 2] m")

        boxes = [self.workspace(arm, table_gap) for arm in range(arms)]
        for arm, (lo, hi) in enumerate(boxes):
            _check_box(f"tcp_pos[{arm}]", tcp_pos[arm], lo - POSITION_MARGIN, hi + POSITION_MARGIN,
                       f"arm {arm}'s workspace")
        lo = np.minimum(*(b[0] for b in boxes)) - POSITION_MARGIN
        hi = np.maximum(*(b[1] for b in boxes)) + POSITION_MARGIN
        for name in ("block_pos", "goals"):
            for slot in np.flatnonzero(on):
                _check_box(f"{name}[{slot}]", blocks[name][slot], lo, hi, "both arms' workspaces")
        speed_limit = SPEED_FACTOR * self.spec["max_tcp_speed"]
        for arm in range(arms):
            speed = float(np.linalg.norm(tcp_vel[arm]))
            if speed > speed_limit:
                raise ValueError(f"tcp_vel[{arm}] = {_fmt(tcp_vel[arm])}: speed {speed:.4g} m/s above "
                                 f"{speed_limit:.4g} m/s ({SPEED_FACTOR} x ActionConfig.max_tcp_speed; units m/s?)")
        top = self.spec["max_finger_width"]
        for arm in range(arms):
            if not -WIDTH_TOLERANCE <= finger_width[arm] <= top + WIDTH_TOLERANCE:
                raise ValueError(f"finger_width[{arm}] = {finger_width[arm]:.6g}: must be in [0, {top:.4g}] m")
        for slot in np.flatnonzero(on):
            norm = float(np.linalg.norm(blocks["block_quat"][slot]))
            if abs(norm - 1.0) > QUAT_TOLERANCE:
                raise ValueError(f"block_quat[{slot}] = {_fmt(blocks['block_quat'][slot])}: norm {norm:.6g}, "
                                 f"must be a unit quaternion (x y z w) within {QUAT_TOLERANCE}")

        def padded(value, fill):
            out = np.tile(np.asarray(fill, np.float64), (self.num_slots, 1))
            out[:k][on] = value[on]
            return out

        inputs = {
            "tcp_pos": tcp_pos, "tcp_vel": tcp_vel, "finger_width": finger_width,
            "block_pos": padded(blocks["block_pos"], [0.0] * 3),
            "block_quat": padded(blocks["block_quat"], [0.0, 0.0, 0.0, 1.0]),
            "goals": padded(blocks["goals"], [0.0] * 3),
            "active": np.concatenate((on.astype(np.float64), np.zeros(self.num_slots - k))),
        }
        return {name: np.ascontiguousarray(inputs[name], np.float32)[None] for name in INPUT_NAMES}

    def __call__(self, *, tcp_pos, tcp_vel, finger_width, block_pos, block_quat, goals, active,
                 table_gap: float | None = None) -> Decision:
        inputs = self.check_inputs(tcp_pos=tcp_pos, tcp_vel=tcp_vel, finger_width=finger_width, block_pos=block_pos,
                                   block_quat=block_quat, goals=goals, active=active, table_gap=table_gap)
        action, tokens = self._run(inputs)
        action = np.asarray(action, np.float64)[0]
        targets = self.tcp_targets(inputs["tcp_pos"][0].astype(np.float64), inputs["tcp_vel"][0].astype(np.float64),
                                   action, table_gap)
        return Decision(action=action, tcp_targets=targets, tokens=np.asarray(tokens)[0])


def _array(name: str, value, shape: tuple, finite: bool = True) -> np.ndarray:
    """``value`` as a float64 array of ``shape`` (None: any length), or a ValueError naming it."""
    try:
        out = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: not a numeric array ({type(value).__name__})") from None
    if out.ndim != len(shape) or any(want is not None and got != want for got, want in zip(out.shape, shape)):
        want = "(" + ", ".join("K" if s is None else str(s) for s in shape) + (",)" if len(shape) == 1 else ")")
        raise ValueError(f"{name}: shape {out.shape}, expected {want}")
    if finite:
        _check_finite(name, out)
    return out


def _check_finite(name: str, value: np.ndarray):
    bad = np.argwhere(~np.isfinite(value))
    if len(bad):
        index = tuple(int(i) for i in bad[0])
        raise ValueError(f"{name}[{', '.join(map(str, index))}] = {value[index]}: not finite")


def _check_box(name: str, point: np.ndarray, lo: np.ndarray, hi: np.ndarray, what: str):
    if np.all(point >= lo) and np.all(point <= hi):
        return
    box = ", ".join(f"{axis} [{a:.3f}, {b:.3f}]" for axis, a, b in zip("xyz", lo, hi))
    raise ValueError(f"{name} = {_fmt(point)} m: outside {what} ({box} m, scene frame: origin between the tables "
                     f"at table-top height, {POSITION_MARGIN} m margin; units metres?)")
