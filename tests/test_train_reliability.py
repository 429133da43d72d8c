"""A trainer that survives bad values and long runs, on the toy env (CPU):
exact sampling of finite transitions, the non-finite update guard and its stop, SIGTERM and
resume, what a checkpoint records, what a resume may change, the CPU preset and estimate."""

from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import threading
import time

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from scenes.layout import END_REASONS
from tests.toy_runs import TINY_TOY_YAML, tiny_toy_runner
from train import checkpoint, cli
from train.config import load_config, parse_args
from train.replay import ReplayBuffer, ReplayConfig
from train.stopping import NonFiniteLosses

RUNNING, NONFINITE = END_REASONS.index("running"), END_REASONS.index("non-finite state")


# --- replay: only finite transitions, exactly uniform ------------------------------------------
def test_sampling_is_uniform_over_finite_transitions_only():
    n, rows, k = 10, 6, 2
    replay = ReplayBuffer(ReplayConfig(capacity=n * rows), n, k, "cpu")
    for s in range(rows):
        tokens = torch.zeros(n, k, 24)
        tokens[:, :, 0] = torch.arange(n)[:, None] + 100 * s  # identifies (row, world)
        reason = torch.full((n,), RUNNING)
        reason[1:] = NONFINITE if s % 2 else RUNNING  # odd rows: 9 of 10 worlds flagged by the env
        reward = torch.zeros(n)
        reward[0] = float("nan") if s == 2 else 0.0  # a NaN the env did not flag
        next_tokens = tokens.clone()
        if s == 4:
            next_tokens[3, 1, 5] = float("inf")
        replay.add(tokens, torch.ones(n, k), torch.zeros(n, 8), reward, next_tokens, torch.zeros(n, dtype=torch.bool),
                   torch.zeros(n, dtype=torch.bool), reason.int(), torch.full((n,), 0.3))
    valid = {(s, w) for s in range(rows) for w in range(n)
             if not (s % 2 and w > 0) and (s, w) != (2, 0) and (s, w) != (4, 3)}
    row, world = replay.sample_indices(60_000, torch.Generator().manual_seed(0))
    drawn = list(zip(row.tolist(), world.tolist()))
    assert set(drawn) == valid, "a non-finite transition reached a batch (or a finite one never did)"
    counts = torch.bincount(row * n + world, minlength=rows * n).float()[[s * n + w for s, w in sorted(valid)]]
    expected = 60_000 / len(valid)
    assert (counts - expected).abs().max() < 0.2 * expected, "not uniform over the valid transitions"
    batch = replay.gather(row, world)
    assert torch.isfinite(batch.reward).all() and torch.isfinite(batch.next_tokens).all()


# --- the non-finite guard -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny toy runner after 3 iterations (Adam's state exists) and a fresh one."""
    runner = tiny_toy_runner(tmp_path_factory.mktemp("guard") / "run", 3)
    runner.run()
    return runner


def learner_values(agent) -> list[torch.Tensor]:
    return [t.detach().clone() for t in agent.guard.tensors()]


def poisoned(batch, field="reward"):
    batch = copy.copy(batch)
    value = getattr(batch, field).clone()
    value.view(-1)[3] = float("nan")
    setattr(batch, field, value)
    return batch


@pytest.mark.parametrize("field", ["reward", "tokens", "next_tokens"])
def test_a_nonfinite_update_changes_nothing_and_is_counted(trained, field):
    agent = copy.deepcopy(trained.agent)
    batch = trained.agent.make_batch(trained.replay, trained.generator)
    before, updates = learner_values(agent), agent.updates
    out = agent.update_batch(poisoned(batch, field))
    assert not bool(out["nonfinite/ok"])
    after = learner_values(agent)
    assert len(after) == len(before) and all(torch.equal(a, b) for a, b in zip(after, before)), \
        "a parameter, the target critic, log alpha or an Adam moment / step moved"
    assert (int(agent.guard.skipped), int(agent.guard.streak), agent.updates) == (1, 1, updates + 1)
    out = agent.update_batch(batch)
    assert bool(out["nonfinite/ok"]) and int(agent.guard.streak) == 0 and int(agent.guard.peak) == 1
    assert not all(torch.equal(a, b) for a, b in zip(learner_values(agent), before))


class OpCount(TorchDispatchMode):
    """Counts the ATen ops dispatched inside it (what the host pays per update, eager)."""

    def __init__(self):
        super().__init__()
        self.ops = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops += 1
        return func(*args, **(kwargs or {}))


def test_the_guards_host_cost_does_not_grow_with_the_network():
    """The guard works on persistent flat buffers: a fixed handful of ops per update whatever the
    networks' size (a flatten per tensor cost 2 x 620 copies plus a cat and split: 3.1k of the
    default update's 6.8k ops), and the default update dispatches under 4,000 ops (6,772 with the
    per-tensor guard, counted on the CPU at batch 32)."""
    from train.networks import NetworkConfig
    from train.sac import SAC, SACConfig
    from tests.test_train_slots import prefix_batch

    batch = prefix_batch(0, 2, n=32)
    for network, most in ((NetworkConfig(width=16, heads=2, layers=1, feedforward=16, head_hidden=16), 4000),
                          (NetworkConfig(), 4000)):
        agent = SAC(SACConfig(batch_size=32), network, "cpu")
        agent.update_batch(batch)  # Adam's state exists from here on
        guard_ops = []
        for step in (agent.guard.snapshot, lambda: agent.guard.settle([torch.zeros(())])):
            with OpCount() as count:
                step()
            guard_ops.append(count.ops)
        assert sum(guard_ops) <= 32, f"{len(agent.guard.tensors())} tensors: the guard took {guard_ops} ops"
        with OpCount() as count:
            agent.update_batch(batch)
        assert count.ops <= most, f"one eager update dispatched {count.ops} ops"


def test_a_skipped_first_update_leaves_adams_state_fresh(tmp_path, trained):
    batch = trained.agent.make_batch(trained.replay, trained.generator)
    a, b = (tiny_toy_runner(tmp_path / name, 1).agent for name in ("a", "b"))
    a.update_batch(poisoned(batch))  # the first update: Adam's state is born and must go back to zeros
    a.updates = b.updates  # (the counter of update calls is not learner state)
    for agent in (a, b):
        torch.manual_seed(5)
        agent.update_batch(batch)
    assert all(torch.equal(x, y) for x, y in zip(learner_values(a), learner_values(b)))


def test_run_stops_after_k_nonfinite_updates_in_a_row(tmp_path):
    runner = tiny_toy_runner(tmp_path / "run", 50, flags=("--max-nonfinite-streak", "5", "--log-every", "1"))
    clean = runner.agent.make_batch
    runner.agent.make_batch = lambda replay, generator, demos=None, plans=None: poisoned(clean(replay, generator, demos, plans))
    with pytest.raises(NonFiniteLosses, match=r"updates in a row had a non-finite loss .*max_nonfinite_streak 5"):
        runner.run()
    assert runner.iteration < 50
    metrics = [json.loads(line) for line in open(tmp_path / "run" / "metrics.jsonl")]
    assert metrics[-1]["nonfinite/skipped"] >= 5 and metrics[-1]["nonfinite/ok"] == 0.0
    saved = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert all(torch.isfinite(v).all() for v in saved["agent"]["policy"].values())
    assert saved["agent"]["nonfinite_skipped"] == int(runner.agent.guard.skipped)


def dataclassed(config, **changes):
    import dataclasses

    return dataclasses.replace(config, **changes)


# --- SIGTERM, resume ------------------------------------------------------------------------------
def toy_argv(tmp_path, *flags):
    yaml = tmp_path / "tiny.yaml"
    yaml.write_text(TINY_TOY_YAML.replace("log_every: 2", "log_every: 1"))
    return ["--env", "toy", "--device", "cpu", "--num-envs", "8", "--config", str(yaml), "--log-dir",
            str(tmp_path / "run"), *flags]


def test_sigterm_leaves_a_checkpoint_that_resumes_with_its_counters(tmp_path, capsys):
    metrics = tmp_path / "run" / "metrics.jsonl"

    def terminate_once_logging():
        deadline = time.time() + 120
        while time.time() < deadline and not (metrics.exists() and len(metrics.read_text().splitlines()) >= 3):
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGTERM)

    killer = threading.Thread(target=terminate_once_logging)
    killer.start()
    runner = cli.main(toy_argv(tmp_path))  # no iteration limit: only the signal stops it
    killer.join()
    out = capsys.readouterr().out
    assert out.startswith("learner: eager updates (auto: not on CUDA)") and "\nCPU estimate: " in out, out
    n = runner.iteration
    assert n >= 3 and f"checkpoint {tmp_path / 'run' / 'checkpoint.pt'} at iteration {n}" in out
    saved = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert saved["counters"]["iteration"] == n and saved["counters"]["env_steps"] == 8 * n
    assert saved["agent"]["updates"] == runner.agent.updates

    resumed = cli.main(toy_argv(tmp_path, "--resume", str(tmp_path / "run" / "checkpoint.pt"), "--max-iterations",
                                str(n + 2)))
    out = capsys.readouterr().out
    assert f"resumed {tmp_path / 'run' / 'checkpoint.pt'} at iteration {n}, {8 * n} env steps" in out
    assert "train.max_iterations 0 -> " in out  # the one setting the flags changed, named
    assert (resumed.iteration, resumed.env_steps) == (n + 2, 8 * (n + 2))
    # The replay refills (warmup_steps 2): the first resumed iteration only collects, the second updates.
    assert resumed.agent.updates == runner.agent.updates + resumed.schedule.updates_per_iteration


def test_runner_load_refuses_other_networks_and_corrupt_files(tmp_path):
    runner = tiny_toy_runner(tmp_path / "a", 1)
    os.makedirs(tmp_path / "a")
    path = runner.save()
    other = copy.deepcopy(runner)
    other.config = dataclassed(runner.config, network=dataclassed(runner.config.network, layers=2))
    with pytest.raises(checkpoint.CheckpointError, match=r"network.layers 1 -> 2"):
        other.load(path)
    data = open(path, "rb").read()
    (tmp_path / "short.pt").write_bytes(data[:-100])
    with pytest.raises(checkpoint.CheckpointError, match=r"short.pt is truncated or corrupt"):
        runner.load(str(tmp_path / "short.pt"))
    torch.save({"agent": {}}, tmp_path / "foreign.pt")
    with pytest.raises(checkpoint.CheckpointError, match=r"not a train.sac checkpoint: it has no counters"):
        runner.load(str(tmp_path / "foreign.pt"))


def test_checkpoint_records_versions_and_commit_and_survives_without_git(tmp_path, monkeypatch):
    runner = tiny_toy_runner(tmp_path / "a", 1)
    os.makedirs(tmp_path / "a")
    checkpoint.provenance.cache_clear()
    saved = torch.load(runner.save(), weights_only=False)["provenance"]
    assert saved["packages"]["torch"] == torch.__version__
    assert set(saved["packages"]) == {"torch", "warp-lang", "newton", "mujoco-warp"}
    in_git = subprocess.run(["git", "rev-parse", "HEAD"], cwd=os.path.dirname(__file__), capture_output=True, text=True)
    if in_git.returncode == 0:
        assert saved["commit"] == in_git.stdout.strip()

    def no_git(*args, **kwargs):
        raise FileNotFoundError("git")

    checkpoint.provenance.cache_clear()
    monkeypatch.setattr(checkpoint.subprocess, "run", no_git)
    saved = torch.load(runner.save(), weights_only=False)["provenance"]
    checkpoint.provenance.cache_clear()
    assert saved["commit"] is None and saved["dirty"] is None and saved["packages"]["torch"] == torch.__version__


# --- CPU: preset, estimate, quiet Warp ------------------------------------------------------------
def test_cpu_preset_sets_what_it_says_and_flags_win():
    config = load_config(parse_args(["--preset", "cpu", "--env", "toy"]))
    train, sac, net = config.train, config.sac, config.network
    assert (train.num_envs, train.log_every, sac.batch_size) == (16, 5, 256)
    assert (net.width, net.layers, net.feedforward, net.head_hidden, config.replay.capacity) == (64, 2, 128, 64, 160_000)
    config = load_config(parse_args(["--preset", "cpu", "--env", "toy", "--batch-size", "128"]))
    assert config.sac.batch_size == 128 and config.train.num_envs == 16


def test_cpu_estimate_leaves_the_learner_untouched(trained):
    before, rng = learner_values(trained.agent), torch.get_rng_state()
    line = cli.cpu_estimate(trained, None)
    assert line.startswith("CPU estimate: ") and "updates x" in line and "per iteration" in line
    assert all(torch.equal(a, b) for a, b in zip(learner_values(trained.agent), before))
    assert torch.equal(torch.get_rng_state(), rng)


def test_warp_module_lines_only_with_verbose(capsys):
    import warp as wp

    try:
        for flags, quiet in ((["--verbose"], False), ([], True)):
            with pytest.raises(SystemExit):
                cli.main([*flags, "--num-envs", "-3"])
            assert wp.config.quiet is quiet
    finally:
        wp.config.quiet = True
    capsys.readouterr()


def test_a_checkpoint_with_the_old_symmetry_field_loads_and_resumes_its_mode(tmp_path, capsys):
    """Checkpoints before 2026-12-20 kept the symmetry mode in the train section: reading one puts it
    into the network section, where it now lives (it decides the actor's shape)."""
    from train.policy import load_policy

    runner = cli.main(toy_argv(tmp_path, "--symmetry", "none", "--max-iterations", "2"))
    assert runner.agent.network_config.symmetry == "none" and not runner.agent.policy.shared
    path = tmp_path / "run" / "checkpoint.pt"
    state = torch.load(path, weights_only=False)
    state["configs"]["train"]["symmetry"] = state["configs"]["network"].pop("symmetry")  # the old layout
    state["configs"]["env"]["scene"].update(table_gap=0.1, bases_on_tables=False)  # removed, at the kept values
    old = tmp_path / "old.pt"
    torch.save(state, old)
    assert not load_policy(str(old)).policy.shared  # rebuilt as "none", the saved weights fit
    resumed = cli.main(toy_argv(tmp_path, "--resume", str(old), "--max-iterations", "3", "--log-dir",
                                str(tmp_path / "resumed")))
    assert resumed.agent.network_config.symmetry == "none" and resumed.iteration == 3


def test_a_checkpoint_that_used_a_removed_option_is_refused_by_name(tmp_path, capsys):
    cli.main(toy_argv(tmp_path, "--max-iterations", "1"))
    path = tmp_path / "run" / "checkpoint.pt"
    state = torch.load(path, weights_only=False)
    state["configs"]["env"]["scene"]["bases_on_tables"] = True  # a removed geometry option
    torch.save(state, tmp_path / "old.pt")
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        cli.main(toy_argv(tmp_path, "--resume", str(tmp_path / "old.pt"), "--log-dir", str(tmp_path / "resumed")))
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and len(err.splitlines()) == 1, err
    assert "env.scene.bases_on_tables is True, an option removed" in err
