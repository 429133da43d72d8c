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


# --- derived series, seed bands, the figure's panels -----------------------
def write_metrics(log_dir, rows):
    """A fake metrics.jsonl: one JSON line per row (env_steps plus scalars), as the trainers write."""
    import json
    import os

    os.makedirs(log_dir, exist_ok=True)
    with open(os.path.join(log_dir, "metrics.jsonl"), "w") as f:
        for row in rows:
            f.write(json.dumps(row) + "\n")
    return str(log_dir)


def test_blocks_rearranged_and_local_vs_handover_by_hand(tmp_path):
    from tools.plot_training import derived_scalars

    rows = [
        # count 1: n_c = 1, s(1) = mean(0.5, 0.3) = 0.4 -> 0 + 0.4
        {"env_steps": 100, "curriculum/object_count": 1.0, "success/n1_h0": 0.5, "success/n1_h1": 0.3},
        # count 2.501 logged as float32: n_c = 2, s(2) = (0.6 + 0.2) / 2 = 0.4 -> 1.4 (n1 ignored)
        {"env_steps": 200, "curriculum/object_count": 2.5009999, "success/n1_h0": 1.0,
         "success/n2_h0": 0.6, "success/n2_h1": 0.2},
        # count 2.0 logged as 1.9999999 is 2 blocks; no 2-block episode ended: the line is left out
        {"env_steps": 300, "curriculum/object_count": 1.9999999, "success/n1_h0": 1.0},
        # with episode counts: s(3) = (0.9 x 30 + 0.5 x 10) / 40 = 0.8 -> 2.8
        {"env_steps": 400, "curriculum/object_count": 3.002, "success/n3_h0": 0.9, "episodes/n3_h0": 30,
         "success/n3_h2": 0.5, "episodes/n3_h2": 10},
    ]
    derived = derived_scalars(read_scalars(write_metrics(tmp_path, rows)))
    steps, blocks = derived["blocks/rearranged"]
    assert steps.tolist() == [100, 200, 400]
    np.testing.assert_allclose(blocks, [0.4, 1.4, 2.8])
    steps, local = derived["success/local"]  # h = 0 strata, any n
    assert steps.tolist() == [100, 200, 300, 400]
    np.testing.assert_allclose(local, [0.5, (1.0 + 0.6) / 2, 1.0, 0.9])
    steps, handover = derived["success/handover"]  # h >= 1 strata
    assert steps.tolist() == [100, 200, 400]
    np.testing.assert_allclose(handover, [0.3, 0.2, 0.5])


def test_seed_band_by_hand():
    from tools.plot_training import seed_band

    a = (np.array([10, 20, 30]), np.array([0.0, 0.5, 1.0]))
    b = (np.array([10, 20, 30]), np.array([0.2, 0.3, 0.4]))
    x, mean, std = seed_band([a, b])
    assert x.tolist() == [10, 20, 30]
    np.testing.assert_allclose(mean, [0.1, 0.4, 0.7])
    # sample std of two values = |a - b| / sqrt(2)
    np.testing.assert_allclose(std, [0.2 / 2 ** 0.5, 0.2 / 2 ** 0.5, 0.6 / 2 ** 0.5])
    # Logged at other steps (and a NaN line): interpolated on the union grid inside the common range.
    c = (np.array([0, 20, 40, 50]), np.array([0.0, 1.0, np.nan, 3.0]))  # NaN dropped: 20 -> 50 is 1 -> 3
    x, mean, std = seed_band([a, c])
    assert x.tolist() == [10, 20, 30]  # a covers 10..30; c's 0 and 50 lie outside
    c_on_grid = np.array([0.5, 1.0, 1.0 + 2.0 * 10 / 30])
    np.testing.assert_allclose(mean, (a[1] + c_on_grid) / 2)
    np.testing.assert_allclose(std, np.abs(a[1] - c_on_grid) / 2 ** 0.5)
    x, mean, std = seed_band([a])
    assert std.tolist() == [0.0, 0.0, 0.0] and mean.tolist() == a[1].tolist()


def test_grouped_runs_draw_every_panel_with_the_band_over_seeds(tmp_path):
    import matplotlib.image
    import matplotlib.pyplot as plt

    from tools.plot_training import PANELS, build_figure

    def run(name, success):
        rows = [{"env_steps": 1000 * (i + 1), "success/all": s, "success/n1_h0": s, "success/n1_h1": s / 2,
                 "curriculum/object_count": 1.0, "time/train_seconds": 60.0 * (i + 1)} for i, s in enumerate(success)]
        return write_metrics(tmp_path / name, rows)

    dirs = [run("sac0", [0.0, 0.4, 0.8]), run("sac1", [0.2, 0.6, 1.0]), run("ppo0", [0.0, 0.1, 0.1])]
    fig = build_figure([read_scalars(d) for d in dirs], ["sac", "sac", "ppo"])
    assert [ax.get_title() for ax in fig.axes] == [title for title, _, _ in PANELS]
    blocks_ax = fig.axes[0]
    assert [line.get_label() for line in blocks_ax.lines] == ["sac: blocks rearranged (2 runs)", "ppo: blocks rearranged"]
    # blocks rearranged = 0 + mean(s, s/2) = 0.75 s; sac seeds: 0.75 x [0.0, 0.4, 0.8] and 0.75 x [0.2, 0.6, 1.0]
    np.testing.assert_allclose(blocks_ax.lines[0].get_ydata(), 0.75 * np.array([0.1, 0.5, 0.9]))
    assert len(blocks_ax.collections) == 1  # one band: the single ppo run has none
    band = blocks_ax.collections[0].get_paths()[0].vertices
    half = 0.75 * 0.2 / 2 ** 0.5
    np.testing.assert_allclose(band[:, 1].min(), 0.75 * 0.1 - half, rtol=1e-6)
    np.testing.assert_allclose(band[:, 1].max(), 0.75 * 0.9 + half, rtol=1e-6)
    local_ax = fig.axes[1]
    assert {line.get_label() for line in local_ax.lines} == {
        "sac: local only (0 handovers) (2 runs)", "sac: with handovers (>= 1) (2 runs)",
        "ppo: local only (0 handovers)", "ppo: with handovers (>= 1)"}
    minutes_ax = fig.axes[3]
    assert minutes_ax.lines[0].get_xdata().tolist() == [1.0, 2.0, 3.0]
    plt.close(fig)
    out = plot_runs(dirs, ["sac", "sac", "ppo"], str(tmp_path / "grouped.png"))
    image = matplotlib.image.imread(out)
    assert image.shape[0] > 800 and image.shape[1] > 1500
    colours = {tuple(px) for px in (image[..., :3].reshape(-1, 3) * 255).astype(int)[::7]}
    assert len(colours) > 20


def test_cli_groups_and_keeps_same_named_runs_apart(tmp_path, monkeypatch):
    from tools import plot_training

    rows = [{"env_steps": 10, "success/all": 0.5}, {"env_steps": 20, "success/all": 0.7}]
    a, b = write_metrics(tmp_path / "x" / "run", rows), write_metrics(tmp_path / "y" / "run", rows)
    seen = []
    monkeypatch.setattr(plot_training, "plot_runs", lambda dirs, labels, out: seen.append(labels) or out)
    plot_training.main([a, b, "--out", str(tmp_path / "o.png")])
    plot_training.main([a, b, "--group", "g", "g", "--out", str(tmp_path / "o.png")])
    assert seen == [["run #1", "run #2"], ["g", "g"]]
    with pytest.raises(SystemExit):
        plot_training.main([a, b, "--group", "g", "--out", str(tmp_path / "o.png")])
