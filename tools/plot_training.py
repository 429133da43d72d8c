"""Training curves as one PNG: success and curricula vs env steps and vs training wall-clock.

Reads the TensorBoard scalars that ``python -m train.sac`` writes (``success/*``, ``eval/*``,
``curriculum/*``, ``perf/*``, ``time/train_seconds``) from one or more log dirs and draws them
side by side, one line per run (e.g. ``--symmetry both`` vs ``none``). Success looks like: the
success lines rise while the curriculum lines step up towards their final values.

    python -m tools.plot_training runs/sac --out runs/sac/curves.png
    python -m tools.plot_training runs/both runs/none --labels both none --out symmetry.png
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

SERIES_NAMES = {"success/all": "training (stochastic policy)", "eval/success": "evaluation (deterministic)"}

PANELS = (
    ("success vs env steps", "steps", ("success/all", "eval/success")),
    ("success vs training minutes", "minutes", ("success/all", "eval/success")),
    ("curricula vs env steps", "steps", ("curriculum/table_gap", "curriculum/opposite_goal_prob",
                                         "curriculum/object_count")),
    ("throughput vs env steps", "steps", ("perf/env_steps_per_s", "perf/updates_per_s")),
)


def read_scalars(log_dir: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{tag: (env steps, values)} of every scalar of a run: its ``metrics.jsonl`` (written by
    train.sac with or without TensorBoard) or else its TensorBoard event files."""
    if not os.path.isdir(log_dir):
        raise FileNotFoundError(f"log dir {log_dir!r} does not exist")
    metrics = os.path.join(log_dir, "metrics.jsonl")
    if os.path.isfile(metrics):
        return read_metrics(metrics)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(log_dir, size_guidance={"scalars": 0})
    acc.Reload()
    tags = acc.Tags()["scalars"]
    if not tags:
        raise ValueError(f"no scalars in {log_dir!r} (is it a train.sac log dir?)")
    out = {}
    for tag in tags:
        events = acc.Scalars(tag)
        out[tag] = (np.array([e.step for e in events], np.int64), np.array([e.value for e in events], np.float64))
    return out


def read_metrics(path: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{tag: (env steps, values)} from a ``metrics.jsonl`` (one JSON object per log line)."""
    series: dict[str, tuple[list, list]] = {}
    with open(path) as f:
        for line in f:
            if line.strip():
                row = json.loads(line)
                step = row.pop("env_steps")
                for tag, value in row.items():
                    series.setdefault(tag, ([], []))[0].append(step)
                    series[tag][1].append(value)
    if not series:
        raise ValueError(f"no scalars in {path!r}")
    return {tag: (np.array(s, np.int64), np.array(v, np.float64)) for tag, (s, v) in series.items()}


def minutes_at(scalars: dict, steps: np.ndarray) -> np.ndarray:
    """Training minutes at each env-step count (``time/train_seconds`` is logged at the same steps)."""
    t_steps, seconds = scalars.get("time/train_seconds", (np.zeros(0), np.zeros(0)))
    if len(t_steps) == 0:
        return np.full(len(steps), np.nan)
    return np.interp(steps, t_steps, seconds) / 60.0


def plot_runs(log_dirs: list[str], labels: list[str], out: str) -> str:
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    runs = [read_scalars(d) for d in log_dirs]
    fig, axes = plt.subplots(2, 2, figsize=(12, 8))
    for ax, (title, x_kind, tags) in zip(axes.flat, PANELS):
        for scalars, label in zip(runs, labels):
            for tag in tags:
                if tag not in scalars:
                    continue
                steps, values = scalars[tag]
                x = steps if x_kind == "steps" else minutes_at(scalars, steps)
                name = SERIES_NAMES.get(tag, tag.split("/")[-1])
                ax.plot(x, values, marker="." if len(x) < 30 else None, label=f"{label}: {name}")
        ax.set_title(title)
        ax.set_xlabel("env steps (all worlds)" if x_kind == "steps" else "training minutes")
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=7)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("log_dirs", nargs="+", help="train.sac log dirs (TensorBoard event files)")
    p.add_argument("--labels", nargs="+", help="one name per log dir (default: the dir names)")
    p.add_argument("--out", default="curves.png", help="PNG to write (default curves.png)")
    args = p.parse_args(argv)
    labels = args.labels or [os.path.basename(os.path.normpath(d)) for d in args.log_dirs]
    if len(labels) != len(args.log_dirs):
        p.error(f"{len(labels)} labels for {len(args.log_dirs)} log dirs")
    print(f"wrote {plot_runs(args.log_dirs, labels, args.out)}")


if __name__ == "__main__":
    main()
