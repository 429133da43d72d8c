"""benchmarks.soak on the CPU: 2 worlds x 2 blocks, a few steps of each phase, in-process.

Episodes are 6 control steps (``--steps-per-object 3``), so each phase of 7 steps ends one
episode per world: the device-side end-reason tallies must add up to the episodes the env
counted in ``env.episode_stats``, and the JSON summary must hold every field.
"""

from __future__ import annotations

import json

import pytest

from benchmarks import soak
from bimanual_newton.cli import append_result


@pytest.fixture(scope="module")
def soaked(tmp_path_factory):
    out = tmp_path_factory.mktemp("soak") / "soak.jsonl"
    args = soak.parse_args(["--device", "cpu", "--num-envs", "2", "--objects", "2", "--env-steps", "28",
                            "--steps-per-object", "3", "--read-every", "3", "--out", str(out)])
    summary, env = soak.run(args, log=lambda line: None)
    append_result(args.out, summary)
    return summary, env, out


def test_end_reasons_add_up_to_the_envs_episode_count(soaked):
    summary, env, _ = soaked
    stats = env.episode_stats.cpu().numpy()
    episodes, successes = float(stats[..., 1].sum()), float(stats[..., 0].sum())
    assert summary["episodes_counted"] == episodes >= 4  # one per world and phase at least
    assert sum(summary["ended_by_reason"].values()) == summary["episodes_ended"]
    assert summary["episodes_ended"] == summary["episodes_counted"] + summary["fault_events"]
    assert sum(r["counted_by_reason"]["success"] for r in summary["phases"]) == successes
    for r in summary["phases"]:
        assert sum(r["counted_by_reason"].values()) == r["episodes_counted"] == r["env_episode_stats_episodes"]
        assert sum(r["ended_by_reason"].values()) == r["episodes_ended"]
        assert r["control_steps"] == 7 and r["env_steps"] == 14 and r["stopped_by"] == "steps"
    assert summary["env_steps"] == 28 and summary["faulted_worlds"] == 0 and summary["overflow_worlds"] == 0


def test_json_summary_has_every_field(soaked):
    summary, _, out = soaked
    lines = out.read_text().splitlines()
    assert len(lines) == 1
    row = json.loads(lines[0])
    assert set(soak.SUMMARY_FIELDS) == set(row)
    assert set(row["ended_by_reason"]) == set(soak.REASON_KEYS) == {
        "success", "time_limit", "idle", "block_fell", "pad_hit_table", "non_finite_state"}
    assert [p["phase"] for p in row["phases"]] == ["random", "expert"]
    for p in row["phases"]:
        assert set(soak.PHASE_FIELDS) == set(p)
    for key in ("memory_start", "memory_end"):
        assert set(row[key]) == {"torch_allocated", "torch_max_allocated", "warp_mempool_used", "warp_mempool_high",
                                 "device_used"}


@pytest.mark.parametrize("argv", [["--num-envs", "0"], ["--objects", "9"], ["--max-minutes", "-1"],
                                  ["--phases", "bogus"], ["--read-every", "0"], ["--env-steps", "0"]])
def test_bad_flags_are_one_line_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as e:
        soak.parse_args(["--device", "cpu", *argv])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and argv[0] in err[0] and "Traceback" not in err[0]
