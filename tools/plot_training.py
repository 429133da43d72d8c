"""Training curves as one PNG: blocks rearranged (the paper's Fig. 3), success on local-only vs
handover tasks, success and curricula vs env steps and vs training wall-clock.

Reads the scalars that ``python -m train.sac`` and ``python -m train.ppo`` log (``metrics.jsonl``,
else TensorBoard: ``success/*``, ``eval/*``, ``curriculum/*``, ``perf/*``, ``time/train_seconds``)
from one or more log dirs and draws them side by side, one line per run; runs given the same
``--group`` label are seeds of one setting: their mean with a shaded band of +-1 standard
deviation over the seeds. Success looks like: the blocks-rearranged line climbs towards 8 while
the curriculum lines step up to their final values.

Derived series (:func:`derived_scalars`), from each log line's ``success/n{n}_h{h}`` (success of
episodes with n blocks and h handovers since the previous line) and ``curriculum/object_count`` c:

- ``blocks/rearranged`` = (n_c - 1) + s(n_c) with n_c = floor(c): the blocks of the levels the
  curriculum has passed, plus the share of the current level solved, where s(n_c) is the success at
  n_c blocks over its handover counts. Between 0 and the final count; with a fixed one-block
  curriculum it is the one-block success.
- ``success/local``: success over the episodes with no handover (h = 0), any block count;
  ``success/handover``: over those with h >= 1.

Means over strata weight each (n, h) by its episode count where the log has it
(``episodes/n{n}_h{h}``, train.ppo), else equally (train.sac logs rates only).

    python -m tools.plot_training runs/sac --out runs/sac/curves.png
    python -m tools.plot_training runs/both runs/none --labels both none --out symmetry.png
    python -m tools.plot_training runs/sac_s0 runs/sac_s1 runs/ppo_s0 runs/ppo_s1 --group sac sac ppo ppo --out ppo_vs_sac.png
"""

from __future__ import annotations

import json
import math
import os
import re

import numpy as np

from bimanual_newton.cli import ArgumentParser

SERIES_NAMES = {"success/all": "training (stochastic policy)", "eval/success": "evaluation (deterministic)",
                "blocks/rearranged": "blocks rearranged", "success/local": "local only (0 handovers)",
                "success/handover": "with handovers (>= 1)", "eval/n1_h1": "evaluation, 1-block handover",
                "perf/slots": "token slots the learner runs"}

PANELS = (
    ("blocks rearranged vs env steps", "steps", ("blocks/rearranged",)),
    ("success: local-only vs handover tasks", "steps", ("success/local", "success/handover")),
    ("success vs env steps", "steps", ("success/all", "eval/success")),
    ("success vs training minutes", "minutes", ("success/all", "eval/success", "eval/n1_h1")),
    ("curricula vs training minutes", "minutes", ("curriculum/table_gap", "curriculum/opposite_goal_prob",
                                                  "curriculum/object_count")),
    ("throughput vs env steps", "steps", ("perf/env_steps_per_s", "perf/updates_per_s")),
    ("learner slots vs training minutes", "minutes", ("perf/slots",)),
    ("curricula vs env steps", "steps", ("curriculum/table_gap", "curriculum/opposite_goal_prob",
                                         "curriculum/object_count")),
)
"""(axes title, x axis, tags drawn) per panel, in reading order."""

STRATUM = re.compile(r"^success/n(\d+)_h(\d+)$")
LINE_STYLES = ("-", "--", ":")

Scalars = dict[str, tuple[np.ndarray, np.ndarray]]


def read_scalars(log_dir: str) -> Scalars:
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


def read_metrics(path: str) -> Scalars:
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


def minutes_at(scalars: Scalars, steps: np.ndarray) -> np.ndarray:
    """Training minutes at each env-step count (``time/train_seconds`` is logged at the same steps)."""
    t_steps, seconds = scalars.get("time/train_seconds", (np.zeros(0), np.zeros(0)))
    if len(t_steps) == 0:
        return np.full(len(steps), np.nan)
    return np.interp(steps, t_steps, seconds) / 60.0


# --- derived series --------------------------------------------------------------------
def strata_by_step(scalars: Scalars) -> dict[int, dict[tuple[int, int], tuple[float, float]]]:
    """{env steps: {(blocks n, handovers h): (success rate, weight)}} of every log line; the weight
    is the line's ``episodes/n{n}_h{h}`` when logged, else 1."""
    out: dict[int, dict[tuple[int, int], tuple[float, float]]] = {}
    for tag, (steps, values) in scalars.items():
        match = STRATUM.match(tag)
        if not match:
            continue
        n, h = int(match.group(1)), int(match.group(2))
        counts = dict(zip(*(a.tolist() for a in scalars.get(f"episodes/n{n}_h{h}", (np.zeros(0), np.zeros(0))))))
        for step, rate in zip(steps.tolist(), values.tolist()):
            if math.isfinite(rate):
                out.setdefault(step, {})[(n, h)] = (rate, counts.get(step, 1.0))
    return out


def weighted_success(strata: dict[tuple[int, int], tuple[float, float]], keep) -> float:
    """Mean success rate over the strata (n, h) with ``keep(n, h)``, weighted; NaN if none."""
    chosen = [(rate, weight) for (n, h), (rate, weight) in strata.items() if keep(n, h)]
    total = sum(w for _, w in chosen)
    return sum(r * w for r, w in chosen) / total if total > 0 else float("nan")


def blocks_rearranged(scalars: Scalars) -> tuple[np.ndarray, np.ndarray]:
    """(env steps, (n_c - 1) + s(n_c)) with n_c = floor(curriculum/object_count), s(n_c) the
    success over the n_c-block strata of the same log line (lines without any: left out)."""
    if "curriculum/object_count" not in scalars:
        return np.zeros(0, np.int64), np.zeros(0)
    strata = strata_by_step(scalars)
    steps, values = [], []
    for step, count in zip(*(a.tolist() for a in scalars["curriculum/object_count"])):
        n_c = math.floor(count + 1e-6)  # 2.0 logged as 1.9999999 is 2 blocks
        s = weighted_success(strata.get(step, {}), lambda n, h: n == n_c)
        if math.isfinite(s):
            steps.append(step)
            values.append(n_c - 1 + s)
    return np.array(steps, np.int64), np.array(values, np.float64)


def derived_scalars(scalars: Scalars) -> Scalars:
    """``blocks/rearranged``, ``success/local`` and ``success/handover`` (module docstring)."""
    strata = strata_by_step(scalars)
    out = {"blocks/rearranged": blocks_rearranged(scalars)}
    for tag, keep in (("success/local", lambda n, h: h == 0), ("success/handover", lambda n, h: h >= 1)):
        points = [(step, weighted_success(s, keep)) for step, s in sorted(strata.items())]
        points = [(step, v) for step, v in points if math.isfinite(v)]
        out[tag] = (np.array([p[0] for p in points], np.int64), np.array([p[1] for p in points], np.float64))
    return {tag: series for tag, series in out.items() if len(series[0])}


# --- seeds --------------------------------------------------------------------------------
def seed_band(series: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x grid, mean, std) of several runs' (x, y) curves: the grid is the union of their x values
    inside the range every run covers, each run linearly interpolated onto it (NaN points dropped
    first); std is the sample standard deviation over the runs (ddof 1), 0 for a single run."""
    clean = []
    for x, y in series:
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        ok = np.isfinite(x) & np.isfinite(y)
        if ok.any():
            order = np.argsort(x[ok], kind="stable")
            clean.append((x[ok][order], y[ok][order]))
    if not clean:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    lo, hi = max(x[0] for x, _ in clean), min(x[-1] for x, _ in clean)
    grid = np.unique(np.concatenate([x for x, _ in clean]))
    grid = grid[(grid >= lo) & (grid <= hi)]
    ys = np.stack([np.interp(grid, x, y) for x, y in clean])
    std = ys.std(axis=0, ddof=1) if len(clean) > 1 else np.zeros(len(grid))
    return grid, ys.mean(axis=0), std


# --- figure -------------------------------------------------------------------------------
def build_figure(runs: list[Scalars], groups: list[str]):
    """The figure of :data:`PANELS`: one line per group (the mean over its runs) and, for groups of
    several runs, a shaded mean +- std band."""
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    runs = [{**scalars, **derived_scalars(scalars)} for scalars in runs]
    names = list(dict.fromkeys(groups))
    fig, axes = plt.subplots(2, 4, figsize=(22, 8.5))
    for ax, (title, x_kind, tags) in zip(axes.flat, PANELS):
        for colour, group in enumerate(names):
            members = [s for s, g in zip(runs, groups) if g == group]
            for style, tag in zip(LINE_STYLES, tags):
                series = [(s[tag][0] if x_kind == "steps" else minutes_at(s, s[tag][0]), s[tag][1])
                          for s in members if tag in s]
                x, mean, std = seed_band(series)
                if len(x) == 0:
                    continue
                seeds = f" ({len(series)} runs)" if len(series) > 1 else ""
                name = SERIES_NAMES.get(tag, tag.split("/")[-1])
                ax.plot(x, mean, style, color=f"C{colour}", marker="." if len(x) < 30 else None,
                        label=f"{group}: {name}{seeds}")
                if len(series) > 1:
                    ax.fill_between(x, mean - std, mean + std, color=f"C{colour}", alpha=0.2, linewidth=0)
        ax.set_title(title)
        ax.set_xlabel("env steps (all worlds)" if x_kind == "steps" else "training minutes")
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=7)
    axes.flat[0].set_ylabel("blocks")
    axes.flat[1].set_ylabel("success rate")
    fig.tight_layout()
    return fig


def plot_runs(log_dirs: list[str], labels: list[str], out: str) -> str:
    """Write the PNG of the runs in ``log_dirs``; runs sharing a label are grouped (seeds)."""
    import matplotlib.pyplot as plt

    fig = build_figure([read_scalars(d) for d in log_dirs], labels)
    missing = [t for t, ax in zip((p[0] for p in PANELS), fig.axes) if ax.get_title() != t]
    if missing or len(fig.axes) != len(PANELS):
        raise RuntimeError(f"figure panels {[ax.get_title() for ax in fig.axes]} are not {[p[0] for p in PANELS]}")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv=None):
    p = ArgumentParser(description=__doc__.split("\n")[0])  # one-line errors, exit 2, like every CLI
    p.add_argument("log_dirs", nargs="+", help="train.sac / train.ppo log dirs (metrics.jsonl or TensorBoard files)")
    p.add_argument("--labels", nargs="+", help="one name per log dir (default: the dir names)")
    p.add_argument("--group", nargs="+", help="one group label per log dir: runs with the same label are seeds, "
                   "drawn as their mean with a +-1 std band (instead of --labels)")
    p.add_argument("--out", default="curves.png", help="PNG to write (default curves.png)")
    args = p.parse_args(argv)
    if args.labels and args.group:
        p.error("give --labels (one line per run) or --group (one line per group of seeds), not both")
    labels = args.group or args.labels or [os.path.basename(os.path.normpath(d)) for d in args.log_dirs]
    if len(labels) != len(args.log_dirs):
        p.error(f"{len(labels)} {'group labels' if args.group else 'labels'} for {len(args.log_dirs)} log dirs")
    if not args.group:  # one line per run: repeated names must not merge runs
        labels = [f"{name} #{labels[:i].count(name) + 1}" if labels.count(name) > 1 else name
                  for i, name in enumerate(labels)]
    print(f"wrote {plot_runs(args.log_dirs, labels, args.out)}")


if __name__ == "__main__":
    main()
