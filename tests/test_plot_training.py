"""tools.plot_training: the scalars read back are the ones written, and the PNG shows them."""

from __future__ import annotations

import numpy as np
import pytest

from tests.toy_runs import tiny_toy_runner
from tools.plot_training import minutes_at, plot_runs, read_scalars


def write_run(log_dir, success, seconds):
    from torch.utils.tensorboard import SummaryWriter

    with SummaryWriter(str(log_dir)) as w:
        for i, (s, t) in enumerate(zip(success, seconds)):
            step = 4096 * (i + 1)
            w.add_scalar("success/all", s, step)
            w.add_scalar("curriculum/table_gap", 0.1 + 0.05 * i, step)
            w.add_scalar("time/train_seconds", t, step)


def test_scalars_round_trip_and_minutes_follow_train_seconds(tmp_path):
    write_run(tmp_path, [0.1, 0.5, 0.9], [30.0, 90.0, 150.0])
    scalars = read_scalars(str(tmp_path))
    steps, values = scalars["success/all"]
    assert steps.tolist() == [4096, 8192, 12288]
    np.testing.assert_allclose(values, [0.1, 0.5, 0.9], rtol=1e-6)
    np.testing.assert_allclose(minutes_at(scalars, steps), [0.5, 1.5, 2.5])


def test_the_png_draws_every_run(tmp_path):
    import matplotlib.image

    write_run(tmp_path / "a", [0.0, 0.5, 1.0], [60.0, 120.0, 180.0])
    write_run(tmp_path / "b", [0.0, 0.2, 0.3], [60.0, 120.0, 180.0])
    out = plot_runs([str(tmp_path / "a"), str(tmp_path / "b")], ["both", "none"], str(tmp_path / "curves.png"))
    image = matplotlib.image.imread(out)
    assert image.shape[0] > 500 and image.shape[1] > 800
    colours = {tuple(px) for px in (image[..., :3].reshape(-1, 3) * 255).astype(int)[::7]}
    assert len(colours) > 20  # lines, text and axes, not a blank canvas


def test_a_missing_log_dir_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        read_scalars(str(tmp_path / "nowhere"))


def test_a_training_run_is_read_from_its_metrics_file_as_from_tensorboard(tmp_path):
    """train.sac writes every logged scalar to metrics.jsonl and TensorBoard: both read the same."""
    import os

    from tools.plot_training import read_metrics

    tiny_toy_runner(tmp_path / "run", 6).run()
    from_jsonl = read_metrics(str(tmp_path / "run" / "metrics.jsonl"))
    os.remove(tmp_path / "run" / "metrics.jsonl")
    from_events = read_scalars(str(tmp_path / "run"))
    assert from_jsonl["perf/env_steps_per_s"][0].tolist() == [16, 32, 48]  # 8 worlds x 2 iterations per log
    for tag in ("loss/critic", "time/train_seconds", "curriculum/table_gap"):
        assert np.array_equal(from_jsonl[tag][0], from_events[tag][0])
        np.testing.assert_allclose(from_jsonl[tag][1], from_events[tag][1], rtol=1e-6)


def test_training_logs_without_tensorboard(tmp_path, monkeypatch):
    """The GPU machine's bundle has no tensorboard: a run still logs every scalar to metrics.jsonl."""
    import sys

    from tools.plot_training import read_metrics

    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import raises ImportError
    tiny_toy_runner(tmp_path / "run", 4).run()
    written = sorted(p.name for p in (tmp_path / "run").iterdir())
    assert not any(n.startswith("events.out") for n in written) and "checkpoint.pt" in written
    assert read_metrics(str(tmp_path / "run" / "metrics.jsonl"))["loss/critic"][0].tolist() == [16, 32]
