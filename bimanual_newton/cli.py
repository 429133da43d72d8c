"""Command-line options every tool shares: device, Warp's verbosity, sizes, timing, physics, and
the physics and scene sections as generated flags (:mod:`bimanual_newton.config_flags`).

Tools build their parsers from these so the flags mean one thing everywhere.

Bad input, one convention for every CLI (tools, ``train.sac``): one line on stderr,
``<prog>: error: <what>``, naming the flag or field, the value and what is allowed, and exit
status 2; no usage block, no traceback (:class:`ArgumentParser`, :func:`usage_error`,
:func:`one_line_errors`, :func:`check_device`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import re
import sys
import typing

import numpy as np

from scenes.config import SceneConfig

from .config import SimConfig, config_from_dict
from .config_flags import SECTION_SEP, add_config_flags, config_values, field_names, typed_flags, with_flag

if typing.TYPE_CHECKING:
    from .sim import SolverHealth


class UsageError(SystemExit):
    """Exit status 2 for a bad input; its line is already on stderr (:func:`usage_error`)."""

    def __init__(self, message: str):
        super().__init__(message)
        self.code = 2


def main_prog() -> str:
    """``python -m <module>`` of the running program (argparse's default would say ``__main__.py``)."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    return f"python -m {spec.name}" if spec is not None and spec.name else "error"


def usage_error(message: str, prog: str | None = None) -> UsageError:
    """Write ``message`` as one line to stderr and return the :class:`UsageError` to raise."""
    line = " ".join(str(message).split())  # one line, whatever the message held
    print(f"{prog or main_prog()}: error: {line}", file=sys.stderr, flush=True)
    return UsageError(line)


class ArgumentParser(argparse.ArgumentParser):
    """argparse whose errors (unknown flag, bad type, bad choice) are one line and exit status 2, and
    whose usage line lists the short flags only (``--help`` lists the generated ``--<section>.<field>``
    flags in their groups)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("prog", main_prog())
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        raise usage_error(message, self.prog)

    def _get_option_tuples(self, option_string: str):
        """An abbreviation that fits a short flag and generated ``--<section>.<field>`` flags means the
        short flag, as before the generated flags existed (``--rep 16``: ``--replay-ratio``)."""
        found = super()._get_option_tuples(option_string)
        short = [t for t in found if SECTION_SEP not in t[1]]
        return short if short and len(found) > 1 else found

    def format_usage(self) -> str:
        return self._with_short_usage(super().format_usage)

    def format_help(self) -> str:
        return self._with_short_usage(super().format_help)

    def _with_short_usage(self, format_text) -> str:
        if self.usage is not None or not any(SECTION_SEP in s for a in self._actions for s in a.option_strings):
            return format_text()
        shown = [a for a in self._actions
                 if not a.option_strings or any(SECTION_SEP not in s for s in a.option_strings)]
        formatter = self._get_formatter()
        formatter.add_usage(None, shown, [], prefix="")
        indent = " " * (len(self.prog) + 1)  # argparse's continuation indent of a usage without prefix
        self.usage = (formatter.format_help().strip() + f"\n{indent}[--SECTION.FIELD VALUE ...]").replace("%", "%%")
        try:
            return format_text()
        finally:
            self.usage = None


@contextlib.contextmanager
def one_line_errors(prog: str | None = None, errors: tuple = (ValueError, TypeError)):
    """Inside: a config or input error (``errors``: the configs' ValueError / TypeError) ends the
    program as :func:`usage_error`'s one line and exit status 2."""
    try:
        yield
    except errors as e:
        raise usage_error(str(e) or type(e).__name__, prog) from None


def check_device(device: str | None) -> str | None:
    """``device`` if it is cpu, cuda or cuda:N that this machine has (None: the default), else ValueError."""
    if device in (None, "auto"):
        return device
    match = re.fullmatch(r"cpu|cuda(?::(\d+))?", device)
    if match is None:
        raise ValueError(f"--device must be cpu, cuda or cuda:N, got {device!r}")
    if device != "cpu":
        import torch

        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        index = int(match.group(1) or 0)
        if index >= count:
            allowed = f"cpu, cuda or cuda:0..{count - 1}" if count else "cpu (no CUDA device is visible)"
            raise ValueError(f"--device {device}: this machine has {count} CUDA device(s); allowed: {allowed}")
    return device


def default_device(device: str | None) -> str:
    """``device``, or for None (and "auto") CUDA when torch sees a GPU, else the CPU."""
    if device not in (None, "auto"):
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def add_common_args(p: argparse.ArgumentParser):
    """``--device`` and ``--verbose`` (Warp's module-load lines)."""
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda if available, else cpu)")
    p.add_argument("--verbose", action="store_true", help="show Warp's start-up and module-load lines")


def configure_warp(args: argparse.Namespace):
    """Silence Warp's per-module load lines (dozens on a first run) unless ``--verbose``."""
    import warp as wp

    wp.config.log_level = wp.LOG_INFO if getattr(args, "verbose", False) else wp.LOG_WARNING
    wp.config.quiet = not getattr(args, "verbose", False)


def append_result(path: str | None, result: dict):
    """Append ``result`` as one JSON line to ``path`` (``--out``), if given."""
    if path:
        with open(path, "a") as f:
            f.write(json.dumps(result) + "\n")


def health_fields(health: SolverHealth, cfg: SimConfig, num_worlds: int) -> dict:
    """Result fields of a :class:`SolverHealth`: overflows, iteration limits, peak buffer use."""
    return {
        "overflow_worlds": len(health.overflow),
        "overflow_bits": int(np.bitwise_or.reduce(list(health.overflow.values()) or [0])),
        "unconverged_worlds": health.unconverged_worlds,
        "peak_rows_per_world": health.peak_rows,
        "rows_capacity": cfg.constraints_per_world,
        "peak_contacts_per_world_mean": health.peak_contacts / num_worlds,
        "contacts_capacity": cfg.contacts_per_world,
    }


def health_line(r: dict) -> str:
    return (f"overflow worlds={r['overflow_worlds']} (bits {r['overflow_bits']:#x}), iteration-limit worlds="
            f"{r['unconverged_worlds']}, peak rows {r['peak_rows_per_world']}/{r['rows_capacity']} per world, "
            f"peak contacts {r['peak_contacts_per_world_mean']:.1f}/{r['contacts_capacity']} per world")


def add_timing_args(p: argparse.ArgumentParser):
    """The options every benchmark shares: device, verbosity, sizes, blocks, timing."""
    add_common_args(p)
    p.add_argument("--num-envs", default="1024,4096,8192", help="comma-separated world counts")
    p.add_argument("--objects", type=int, default=8, help="active blocks per world")
    p.add_argument("--steps", type=int, default=20, help="control steps per timed run")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--warmup", type=int, default=3)


def check_timing_args(args: argparse.Namespace, min_objects: int = 0):
    """The ranges of :func:`add_timing_args`' options (blocks within the scene's slots)."""
    max_objects = SceneConfig().max_objects
    if not min_objects <= args.objects <= max_objects:
        raise usage_error(f"--objects must be in [{min_objects}, {max_objects}], got {args.objects}")
    for name in ("steps", "repeats", "warmup"):
        if getattr(args, name) < 1:
            raise usage_error(f"--{name} must be >= 1 (the warm-up captures the CUDA graphs), got {getattr(args, name)}")


SIM_ALIASES = {"--cone": "sim.cone", "--box-collider": "sim.box_collider", "--iterations": "sim.solver_iterations",
               "--ls-iterations": "sim.ls_iterations", "--tolerance": "sim.tolerance",
               "--ls-tolerance": "sim.ls_tolerance", "--constraints-per-world": "sim.constraints_per_world",
               "--contacts-per-world": "sim.contacts_per_world", "--substeps": "sim.substeps", "--dt": "sim.dt"}
"""The benchmarks' short spellings of ``--sim.*`` field flags."""
SCENE_ALIASES = {"--link-collisions": "scene.panda.link_collisions", "--arm-drive": "scene.panda.arm_drive"}


def add_sim_args(p: argparse.ArgumentParser):
    """Physics settings: every ``SimConfig`` field as ``--sim.<field>`` (and :data:`SIM_ALIASES`)."""
    add_config_flags(p, {"sim": SimConfig}, SIM_ALIASES)


def sim_config(args: argparse.Namespace) -> SimConfig:
    """The ``SimConfig`` of the parsed :func:`add_sim_args` options (validated by SimConfig)."""
    return tool_config(args, "sim", SimConfig, SIM_ALIASES)


def tool_config(args: argparse.Namespace, section: str, cls, aliases: dict[str, str] | None = None):
    """``cls`` from the section's flags given; a bad value is :func:`usage_error`'s line naming its flag."""
    try:
        return config_from_dict(cls, config_values(args, section), cls.__name__)
    except (ValueError, TypeError) as e:
        flags = {dest: flag for flag, dest in (aliases or {}).items()}
        raise usage_error(with_flag(str(e), field_names({section: cls}), flags, typed_flags(args))) from None


def world_counts(text: str) -> list[int]:
    """``--num-envs`` "1024,4096" -> [1024, 4096]; every entry >= 1."""
    try:
        sizes = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise usage_error(f"--num-envs must be comma-separated integers, got {text!r}") from None
    if not sizes or any(s < 1 for s in sizes):
        raise usage_error(f"--num-envs entries must be >= 1, got {text!r}")
    return sizes


def add_scene_args(p: argparse.ArgumentParser):
    """Scene settings: every ``SceneConfig`` field as ``--scene.<field>`` (and :data:`SCENE_ALIASES`)."""
    add_config_flags(p, {"scene": SceneConfig}, SCENE_ALIASES)


def scene_config(args: argparse.Namespace) -> SceneConfig:
    """The ``SceneConfig`` of the parsed :func:`add_scene_args` options."""
    return tool_config(args, "scene", SceneConfig, SCENE_ALIASES)
