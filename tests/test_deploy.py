"""Deployment: ``tools.export_policy`` files against the checkpoint's torch actor,
``bimanual_newton.deploy.PolicyRunner``'s tokens and TCP targets against the env's own, and its
input checks naming the array and the bad value.

The checkpoint is a freshly built toy run with a tiny network (8 slots, as ``EnvConfig()``); the
states come from a real 2-world CPU env, raw pieces read from its simulation the way a cell's
sensors would give them (world positions minus the scene origin, the joint's own quaternion sign)."""

from __future__ import annotations

import os
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import warp as wp

from bimanual_newton import EnvConfig, make_env
from bimanual_newton.deploy import INPUT_NAMES, PolicyRunner, build_tokens, load_exported
from scenes import spaces
from scenes.layout import FINGER_Q
from tools import export_policy
from train.config import load_config, parse_args
from train.runner import build_runner
from train.policy import load_policy

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY_YAML = """
network: {width: 16, heads: 2, layers: 1, feedforward: 32, head_hidden: 16}
sac: {batch_size: 32}
replay: {capacity: 2048}
train: {warmup_steps: 2, update_ramp: 0}
"""


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A tiny untrained SAC checkpoint (shared mirrored actor, symmetry both) and its two exports."""
    d = tmp_path_factory.mktemp("deploy")
    (d / "tiny.yaml").write_text(TINY_YAML)
    args = parse_args(["--env", "toy", "--device", "cpu", "--num-envs", "8", "--log-dir", str(d / "run"),
                       "--config", str(d / "tiny.yaml")])
    checkpoint = build_runner(load_config(args)).save(str(d / "checkpoint.pt"))
    paths = {"checkpoint": checkpoint}
    for fmt, name in (("torchscript", "policy.pt"), ("onnx", "policy.onnx")):
        export_policy.main([checkpoint, "--format", fmt, "--out", str(d / name)])
        paths[fmt] = str(d / name)
    return SimpleNamespace(**paths)


def cell_pieces(env, world: int) -> dict[str, np.ndarray]:
    """What a cell measures, from the env's simulation state: scene-frame positions (origin between
    the tables at table-top height), the TCP velocity, finger widths, raw joint quaternions."""
    origin = np.array([0.0, 0.0, env.config.scene.table_top])
    idx, q = env.sim.scene.indices, env.sim.state_0.joint_q.numpy()
    tcp = wp.to_torch(env.ik.tcp_pose).numpy()[world, :, :3] - origin
    arm_q = idx.arm_q_start.numpy()[world]
    blocks = np.stack([q[s: s + 7] for s in idx.object_q_start.numpy()[world]])
    return {
        "tcp_pos": tcp, "tcp_vel": env.episode.tcp_vel.numpy()[world].copy(),
        "finger_width": np.array([q[s + FINGER_Q] + q[s + FINGER_Q + 1] for s in arm_q]),
        "block_pos": blocks[:, :3] - origin, "block_quat": blocks[:, 3:7],
        "goals": env.episode.goals.numpy()[world] - origin,
        "active": env.sim.object_active.numpy()[world].astype(np.float64),
    }


@pytest.fixture(scope="module")
def states():
    """Two env snapshots (after a reset, after one step with large actions): the env's tokens, its
    pieces per world, and for the stepped one the actions and the env's resulting TCP targets."""
    env = make_env(2, "cpu", EnvConfig())
    obs = env.reset()
    snaps = [SimpleNamespace(tokens=obs.tokens.clone(), mask=obs.object_mask.clone(),
                             pieces=[cell_pieces(env, w) for w in range(2)])]
    actions = torch.tensor([[1.0, -1.0, -1.0, 0.5, -1.0, 1.0, 1.0, -0.5], [0.3, 1.0, 0.7, 1.0, 1.0, -0.2, -1.0, 0.0]])
    obs, *_ = env.step(actions)
    origin = np.array([0.0, 0.0, env.config.scene.table_top])
    snaps[0].actions = actions.numpy().astype(np.float64)
    snaps[0].env_targets = env.episode.tcp_target.numpy() - origin  # from the reset state's TCP
    snaps[0].done = env.outputs.done.numpy().copy()
    snaps.append(SimpleNamespace(tokens=obs.tokens.clone(), mask=obs.object_mask.clone(),
                                 pieces=[cell_pieces(env, w) for w in range(2)]))
    return snaps


def batch(pieces: list[dict]) -> dict[str, np.ndarray]:
    return {name: np.stack([p[name] for p in pieces]).astype(np.float32) for name in INPUT_NAMES}


def perturbed(pieces: list[dict], n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """n states around the env's: positions +-3 cm, velocities +-0.3 m/s, widths anywhere in
    0..0.08, random (non-canonical) quaternions, random masks with at least one block."""
    g = np.random.default_rng(seed)
    base = batch([pieces[i % len(pieces)] for i in range(n)])
    out = {name: value.copy() for name, value in base.items()}
    for name, scale in (("tcp_pos", 0.03), ("block_pos", 0.03), ("goals", 0.03), ("tcp_vel", 0.3)):
        out[name] += g.uniform(-scale, scale, out[name].shape)
    out["finger_width"] = g.uniform(0.0, 0.08, out["finger_width"].shape)
    quat = g.normal(size=out["block_quat"].shape)
    out["block_quat"] = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    out["active"] = (g.random(out["active"].shape) < 0.5).astype(np.float64)
    out["active"][np.arange(n), g.integers(0, out["active"].shape[1], n)] = 1.0
    return {name: value.astype(np.float32) for name, value in out.items()}


def torch_actions(checkpoint: str, tokens: torch.Tensor, mask: torch.Tensor) -> np.ndarray:
    return load_policy(checkpoint, "cpu")(SimpleNamespace(tokens=tokens, object_mask=mask)).numpy()


# --- the exported actor equals the checkpoint's ---------------------------------------------
def check_equal_to_torch_actor(files, states, run):
    for snap in states:  # the env's own tokens into the torch actor, its raw pieces into the file
        action, tokens = run(batch(snap.pieces))
        np.testing.assert_allclose(action, torch_actions(files.checkpoint, snap.tokens, snap.mask), rtol=0, atol=1e-5)
    raw = perturbed(states[0].pieces + states[1].pieces, 48)
    tokens = build_tokens(*(torch.from_numpy(raw[name]) for name in INPUT_NAMES))
    expected = torch_actions(files.checkpoint, tokens, torch.from_numpy(raw["active"]))
    action, exported_tokens = run(raw)
    np.testing.assert_allclose(exported_tokens, tokens.numpy(), rtol=0, atol=1e-6)
    np.testing.assert_allclose(action, expected, rtol=0, atol=1e-5)
    assert np.abs(expected[:, 4:]).max() > 1e-3  # the mirrored pass's arm-1 half is not trivially zero


def test_torchscript_equals_torch_actor(files, states):
    run, spec = load_exported(files.torchscript)
    assert spec["num_slots"] == 8 and spec["source"]["symmetry"] == "both"
    check_equal_to_torch_actor(files, states, run)


def test_onnx_file_checks_and_equals_torch_actor_on_the_reference_runtime(files, states):
    import onnx

    model = onnx.load(files.onnx)
    onnx.checker.check_model(model, full_check=True)
    assert [i.name for i in model.graph.input] == list(INPUT_NAMES)
    check_equal_to_torch_actor(files, states, load_exported(files.onnx, runtime="reference")[0])


def test_onnx_equals_torch_actor_on_onnxruntime(files, states):
    pytest.importorskip("onnxruntime", reason="onnxruntime not installed: the ONNX file is checked with "
                                              "onnx.checker and onnx.reference instead")
    check_equal_to_torch_actor(files, states, load_exported(files.onnx, runtime="onnxruntime")[0])


# --- the runner builds the env's tokens and targets -------------------------------------------
@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_runner_tokens_equal_the_envs(files, states, fmt):
    runner = PolicyRunner(getattr(files, fmt), runtime="reference" if fmt == "onnx" else "auto")
    for snap in states:
        # The graph's own builder on the unsanitised pieces (parked slots hold their park pose and goal).
        raw = batch(snap.pieces)
        tokens = build_tokens(*(torch.from_numpy(raw[name]) for name in INPUT_NAMES))
        np.testing.assert_allclose(tokens.numpy(), snap.tokens.numpy(), rtol=0, atol=1e-6)
        for w, pieces in enumerate(snap.pieces):
            decision = runner(**pieces)
            np.testing.assert_allclose(decision.tokens, snap.tokens[w].numpy(), rtol=0, atol=1e-6)
            # q and -q are one orientation: the token holds the canonical one either way.
            flipped = runner(**{**pieces, "block_quat": -pieces["block_quat"]})
            np.testing.assert_allclose(flipped.tokens, snap.tokens[w].numpy(), rtol=0, atol=1e-6)
            # Only the active blocks given (fewer than the slots): padded, the same tokens and action.
            n = int(pieces["active"].sum())
            assert pieces["active"][:n].all()  # the env fills slots from 0
            short = runner(**{k: v[:n] if k in ("block_pos", "block_quat", "goals", "active") else v
                              for k, v in pieces.items()})
            np.testing.assert_allclose(short.tokens, decision.tokens, rtol=0, atol=0)
            np.testing.assert_allclose(short.action, decision.action, rtol=0, atol=1e-6)


def test_runner_tcp_targets_equal_the_envs(files, states):
    runner = PolicyRunner(files.torchscript)
    snap, clipped = states[0], False
    assert runner.spec["max_step"] == pytest.approx(0.2)  # ActionConfig.max_tcp_speed 2 m/s x 0.1 s
    for w, pieces in enumerate(snap.pieces):
        assert not snap.done[w]  # a reset world's target restarts at its TCP
        targets = runner.tcp_targets(pieces["tcp_pos"], pieces["tcp_vel"], snap.actions[w])
        np.testing.assert_allclose(targets, snap.env_targets[w], rtol=0, atol=1e-5)
        clipped |= np.abs(targets - (pieces["tcp_pos"] + 0.2 * snap.actions[w].reshape(2, 4)[:, :3])).max() > 1e-3
    assert clipped  # the workspace clip took part (a full dz = -1 from under 0.22 m goes below z = 0.02)


def test_tcp_targets_by_hand(files):
    runner = PolicyRunner(files.torchscript)
    # Arm 0's box: region centre -0.35; x = -0.35 - u0 for u0 in (-0.33, 0.33): [-0.68, -0.02];
    # y = u1: [-0.2, 0.2]; z = [0.02, 0.32]. Arm 1's: x [0.02, 0.68], y [-0.2, 0.2].
    lo, hi = runner.workspace(0)
    np.testing.assert_allclose(lo, [-0.68, -0.2, 0.02], atol=1e-12)
    np.testing.assert_allclose(hi, [-0.02, 0.2, 0.32], atol=1e-12)
    tcp = np.array([[-0.10, 0.15, 0.10], [0.40, 0.0, 0.05]])
    action = np.array([1.0, 0.5, -0.2, 0.0, -2.0, 0.0, -1.0, 0.0])  # -2 counts as -1
    # arm 0: x -0.10 + 0.2 = 0.10 -> -0.02; y 0.15 + 0.1 = 0.25 -> 0.2; z 0.10 - 0.04 = 0.06.
    # arm 1: x 0.40 - 0.2 = 0.20; y 0; z 0.05 - 0.2 = -0.15 -> 0.02.
    np.testing.assert_allclose(runner.tcp_targets(tcp, np.zeros((2, 3)), action),
                               [[-0.02, 0.2, 0.06], [0.20, 0.0, 0.02]], atol=1e-12)


def test_tcp_targets_under_the_ramp_drive_by_hand(files):
    """A ramp-drive export (spec brake_decel > 0): the bound a TCP moves towards at speed v is pulled
    in by its stopping distance v^2 / (2 decel), as the env's kernel does; never past the TCP itself."""
    runner = PolicyRunner(files.torchscript)
    runner.spec = {**runner.spec, "brake_decel": 2.0}  # as deploy_spec writes it for arm_drive "ramp"
    tcp = np.array([[-0.30, 0.0, 0.10], [0.40, 0.0, 0.20]])
    vel = np.array([[0.0, 0.0, -0.4], [0.0, 0.0, 0.4]])  # stopping distance 0.16 / 4 = 0.04 m
    action = np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    # arm 0 down: z 0.10 - 0.2 = -0.10, bound 0.02 + 0.04 = 0.06; arm 1 up: 0.40 -> 0.32 - 0.04 = 0.28.
    np.testing.assert_allclose(runner.tcp_targets(tcp, vel, action), [[-0.30, 0.0, 0.06], [0.40, 0.0, 0.28]],
                               atol=1e-12)
    # Already inside the braking zone: the bound stops at the TCP (no pull backwards).
    np.testing.assert_allclose(runner.tcp_targets(np.array([[-0.30, 0.0, 0.04], [0.40, 0.0, 0.30]]), vel, action),
                               [[-0.30, 0.0, 0.04], [0.40, 0.0, 0.30]], atol=1e-12)


def test_the_target_filter_keeps_the_clipped_target_at_a_bound(files):
    """``target_filter`` 0.5: a target pushed past arm 0's upper x bound (-0.02) is kept as clipped, so a
    push back moves it inside at once, as the env's filter does (it filters the clipped target). By hand,
    TCP at x -0.10: +1 -> 0.5 x 0.10 + 0.5 x -0.10 = 0.0 -> -0.02; +1 -> 0.5 x 0.10 + 0.5 x -0.02 = 0.04
    -> -0.02; -1 -> 0.5 x -0.30 + 0.5 x -0.02 = -0.16 (with the unclipped 0.04 kept: -0.13)."""
    runner = PolicyRunner(files.torchscript)
    runner.spec = {**runner.spec, "target_filter": 0.5}
    runner.reset()
    tcp, still = np.array([[-0.10, 0.0, 0.10], [0.40, 0.0, 0.10]]), np.zeros((2, 3))
    push = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert runner.tcp_targets(tcp, still, push)[0, 0] == pytest.approx(-0.02, abs=1e-12)
    assert runner.tcp_targets(tcp, still, push)[0, 0] == pytest.approx(-0.02, abs=1e-12)
    assert runner.tcp_targets(tcp, still, -push)[0, 0] == pytest.approx(-0.16, abs=1e-12)


@pytest.mark.parametrize("yaml, symmetry", [("toy: {task: {hide_partner_arm: true}}\n", "none"),
                                            ("network: {hide_partner: true}\n", "both")])
def test_a_human_robot_export_ignores_the_partner_arm(tmp_path, files, states, yaml, symmetry):
    """A human-robot checkpoint (the env hides arm 1, or the networks do) exports an actor whose arm-0
    action does not depend on arm 1's TCP, velocity or fingers; the same export of an ordinary
    checkpoint does (the test can tell)."""
    (tmp_path / "hr.yaml").write_text(TINY_YAML + yaml)
    args = parse_args(["--env", "toy", "--device", "cpu", "--num-envs", "8", "--log-dir", str(tmp_path / "run"),
                       "--config", str(tmp_path / "hr.yaml"), "--symmetry", symmetry])
    checkpoint = build_runner(load_config(args)).save(str(tmp_path / "hr.pt"))
    export_policy.main([checkpoint, "--format", "torchscript", "--out", str(tmp_path / "hr_policy.pt")])
    good = states[0].pieces[0]
    moved = {**good, "tcp_pos": good["tcp_pos"] + np.array([[0.0, 0.0, 0.0], [0.05, -0.05, 0.03]]),
             "tcp_vel": good["tcp_vel"] + np.array([[0.0, 0.0, 0.0], [0.1, 0.0, -0.1]]),
             "finger_width": np.array([good["finger_width"][0], 0.5 * good["finger_width"][1] + 0.005])}
    for path, hidden in ((str(tmp_path / "hr_policy.pt"), True), (files.torchscript, False)):
        runner = PolicyRunner(path)
        arm0 = [runner(**pieces).action[: spaces.ARM_ACTION_DIM] for pieces in (good, moved)]
        assert np.allclose(*arm0, atol=1e-6) == hidden, path


def test_build_tokens_hide_partner_arm():
    # 1 world, 2 slots: arm 0 = [1, 2, 3, 4, 5, 6, 0.07], arm 1 = [7, 8, 9, 1, 2, 3, 0.03]; slot 1 empty.
    g = torch.Generator().manual_seed(0)
    pieces = (torch.tensor([[[1.0, 2, 3], [7, 8, 9]]]), torch.tensor([[[4.0, 5, 6], [1, 2, 3]]]),
              torch.tensor([[0.07, 0.03]]), torch.rand(1, 2, 3, generator=g), torch.tensor([[[0.0, 0, 0.6, -0.8]] * 2]),
              torch.rand(1, 2, 3, generator=g), torch.tensor([[1.0, 0.0]]))
    seen = build_tokens(*pieces)
    hidden = build_tokens(*pieces, hide_partner_arm=True)
    assert seen[0, 0, :14].tolist() == pytest.approx([1, 2, 3, 4, 5, 6, 0.07, 7, 8, 9, 1, 2, 3, 0.03])
    assert hidden[0, :, 7:14].abs().max() == 0 and torch.equal(hidden[..., :7], seen[..., :7])
    # Slot 0: its position, the canonical quaternion (w < 0: negated to (0, 0, -0.6, 0.8)), its goal; slot 1 zeros.
    assert seen[0, 0, 17:21].tolist() == pytest.approx([0.0, 0.0, -0.6, 0.8])
    assert torch.equal(seen[0, 0, 14:17], pieces[3][0, 0]) and torch.equal(seen[0, 0, 21:], pieces[5][0, 0])
    assert seen[0, 1, 14:].abs().max() == 0


# --- the runner rejects bad input by name -----------------------------------------------------
def edit(name: str, index, value):
    def apply(p):
        out = {k: np.array(v, dtype=np.float64) for k, v in p.items()}
        out[name][index] = value
        return out
    return apply


BAD = {  # id: (change to a valid state, fragments of the message)
    "tcp_pos_shape": (lambda p: {**p, "tcp_pos": p["tcp_pos"][0]}, ["tcp_pos: shape (3,)", "expected (2, 3)"]),
    "quat_shape": (lambda p: {**p, "block_quat": p["block_quat"][:, :3]}, ["block_quat: shape (8, 3)", "(8, 4)"]),
    "goals_rows": (lambda p: {**p, "goals": p["goals"][:3]}, ["goals: shape (3, 3)", "expected (8, 3)"]),
    "too_many_slots": (lambda p: {k: np.concatenate([v, v[:1]]) if k in ("block_pos", "block_quat", "goals", "active")
                                  else v for k, v in p.items()}, ["active: 9 blocks", "1 .. 8 slots"]),
    "tcp_vel_nan": (edit("tcp_vel", (1, 2), np.nan), ["tcp_vel[1, 2] = nan", "not finite"]),
    "width_inf": (edit("finger_width", 0, np.inf), ["finger_width[0] = inf", "not finite"]),
    "block_nan": (edit("block_pos", (0, 1), np.nan), ["block_pos[0, 1] = nan", "not finite"]),
    "tcp_in_mm": (lambda p: {**p, "tcp_pos": 1000.0 * p["tcp_pos"]}, ["tcp_pos[0] =", "outside arm 0's workspace",
                                                                      "units metres?"]),
    "tcp_on_partner_side": (edit("tcp_pos", (0, 0), 0.4),
                            ["tcp_pos[0] = [0.4, ", "arm 0's workspace", "x [-0.730, 0.030]"]),
    "tcp_below_table": (edit("tcp_pos", (1, 2), -0.2), ["tcp_pos[1] =", "arm 1's workspace"]),
    "goal_high": (edit("goals", (0, 2), 2.0), ["goals[0] =", "outside both arms' workspaces"]),
    "block_far": (edit("block_pos", (0, 1), -0.9), ["block_pos[0] =", "outside both arms' workspaces"]),
    "width_in_mm": (edit("finger_width", 1, 40.0), ["finger_width[1] = 40", "[0, 0.08] m"]),
    "width_negative": (edit("finger_width", 0, -0.01), ["finger_width[0] = -0.01", "[0, 0.08] m"]),
    "quat_not_unit": (edit("block_quat", 0, [0.0, 0.0, 0.0, 2.0]), ["block_quat[0] =", "norm 2", "unit quaternion"]),
    "quat_too_short": (edit("block_quat", 0, [0.0, 0.0, 0.0, 0.5]), ["block_quat[0] =", "norm 0.5", "unit quaternion"]),
    "speed_mm_per_s": (edit("tcp_vel", 0, [300.0, 0.0, 0.0]), ["tcp_vel[0] =", "speed 300 m/s", "units m/s?"]),
    "active_half": (edit("active", 0, 0.5), ["active[0] = 0.5", "must be 0 or 1"]),
    "none_active": (lambda p: {**p, "active": np.zeros(8)}, ["no block is active"]),
    "gap_negative": (lambda p: {**p, "table_gap": -0.1}, ["table_gap = -0.1", "[0, 2] m"]),
    "not_numeric": (lambda p: {**p, "goals": "here"}, ["goals: not a numeric array"]),
}


@pytest.mark.parametrize("case", list(BAD))
def test_runner_rejects_bad_input_by_name(files, states, case):
    runner = PolicyRunner(files.torchscript)
    good = states[0].pieces[0]
    runner(**good)  # the unedited state passes
    change, fragments = BAD[case]
    with pytest.raises(ValueError) as error:
        runner(**change(good))
    for fragment in fragments:
        assert fragment in str(error.value), (fragment, str(error.value))


def test_inactive_slots_are_not_checked(files, states):
    runner = PolicyRunner(files.torchscript)
    good = states[0].pieces[0]
    parked = int(np.flatnonzero(good["active"] == 0.0)[0])
    untracked = {k: np.array(v, dtype=np.float64) for k, v in good.items()}
    for name in ("block_pos", "block_quat", "goals"):
        untracked[name][parked] = np.nan  # a block not in play need not be seen
    decision = runner(**untracked)
    np.testing.assert_allclose(decision.action, runner(**good).action, rtol=0, atol=0)
    assert np.isfinite(decision.tokens).all()


# --- the CLI's bad values ---------------------------------------------------------------------
CLI_BAD = {  # id: (argv after the checkpoint, fragments of the one line)
    "opset": (["--format", "onnx", "--out", "{d}/x.onnx", "--opset", "3"], ["--opset 3", "[14, 20]"]),
    "format": (["--format", "pickle", "--out", "{d}/x"], ["--format", "invalid choice: 'pickle'", "torchscript"]),
    "out_dir": (["--format", "onnx", "--out", "/missing/dir/x.onnx"], ["--out /missing/dir/x.onnx", "does not exist"]),
}


@pytest.mark.parametrize("case", list(CLI_BAD))
def test_cli_bad_values_one_line_exit_2(files, tmp_path, capsys, case):
    argv, fragments = CLI_BAD[case]
    with pytest.raises(SystemExit) as exit_:
        export_policy.main([files.checkpoint, *(a.replace("{d}", str(tmp_path)) for a in argv)])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and len(err.strip().splitlines()) == 1, err
    for fragment in fragments:
        assert fragment in err, (fragment, err)


@pytest.mark.parametrize("name, fragment", [("missing.pt", "no such file"),
                                            ("garbage.pt", "is truncated or corrupt"),
                                            ("ppo.pt", "algorithm 'ppo', only SAC")])
def test_cli_bad_checkpoints_one_line_exit_2(tmp_path, capsys, name, fragment):
    (tmp_path / "garbage.pt").write_bytes(os.urandom(512))
    torch.save({"algorithm": "ppo", "configs": {}, "agent": {}}, tmp_path / "ppo.pt")
    with pytest.raises(SystemExit) as exit_:
        export_policy.main([str(tmp_path / name), "--format", "torchscript", "--out", str(tmp_path / "x.pt")])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and len(err.strip().splitlines()) == 1, err
    assert str(tmp_path / name) in err and fragment in err, err


@pytest.mark.slow
def test_cli_exit_status_in_a_real_process(tmp_path):
    result = subprocess.run([sys.executable, "-m", "tools.export_policy", str(tmp_path / "missing.pt"), "--format",
                             "onnx", "--out", str(tmp_path / "x.onnx")], cwd=REPO, capture_output=True, text=True)
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().splitlines() == [f"python -m tools.export_policy: error: CHECKPOINT "
                                                  f"{tmp_path / 'missing.pt'}: no such file"]
