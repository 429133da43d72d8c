"""Checkpoint files: reading one with a clear error, what it records about the code that wrote it,
and what a resume may change.

A checkpoint (:meth:`train.runner.Runner.state_dict`) records the configs of its run, the versions
of torch, warp, newton and mujoco_warp and the git commit (``provenance``; None where unknown,
e.g. without git). On ``--resume`` its configs are the run's defaults again; flags and YAML may
change any field but those in :data:`FIXED` (the networks' shapes and symmetry mode, the env
kind), and the trainer prints which ones they changed (:func:`config_changes`).
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import os
import pickle
import re
import subprocess
from importlib import metadata

import torch

PACKAGES = ("torch", "warp-lang", "newton", "mujoco-warp")
"""Distributions whose versions a checkpoint records."""
REQUIRED_KEYS = ("agent", "counters", "curriculum", "curriculum_stats", "rng")
FIXED = {"network": None, "train": ("env",)}
"""Config fields a resume cannot change (None: the whole section: shapes and symmetry mode): the saved
networks would not fit."""
FREE = {"network": ("attention",)}
"""Fields of a :data:`FIXED` section a resume may change: how the same networks compute, not their shapes."""
NOT_CARRIED = {"train": ("device",)}
"""Saved fields that do not become a resumed run's defaults (the machine may differ)."""


MANIFEST = "portable.json"
"""The manifest of a portable checkpoint (:mod:`train.portable` writes it beside its parts)."""


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or resumed, with the reason in one line."""


def load_checkpoint_file(path: str, device="cpu") -> dict:
    """The dict saved at ``path`` (a file, or a portable checkpoint's manifest or folder:
    :mod:`train.portable`), read with ``torch.load(weights_only=True)``: tensors and plain
    data only, so a shared checkpoint cannot run code on load. :class:`CheckpointError` (one line)
    for a missing file, one that is no checkpoint, and one whose pickle asks for anything else."""
    manifest = manifest_path(path)
    if manifest is None and not os.path.isfile(path):
        raise CheckpointError(f"checkpoint {path}: no such file")
    source = io.BytesIO(read_portable(manifest)) if manifest else path
    check_torch_format(path, source)
    try:
        state = torch.load(source, map_location=device, weights_only=True)
    except pickle.UnpicklingError as e:
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(e))
        if found:
            raise CheckpointError(f"checkpoint {path} asks for {found.group(1)}, not tensors and plain data; not "
                                  f"loaded (a checkpoint's pickle could run code)") from None
        raise CheckpointError(f"checkpoint {path} is truncated or corrupt ({os.path.getsize(path)} bytes; not a "
                              f"torch checkpoint)") from None
    except Exception as e:  # truncated zip, foreign file, ...: torch raises many kinds
        reason = " ".join(str(e).split())[:200] or type(e).__name__
        raise CheckpointError(f"checkpoint {path} is truncated or corrupt ({os.path.getsize(path)} bytes; torch.load: "
                              f"{reason})") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path}: not a checkpoint (a {type(state).__name__}, not a dict)")
    return state


ZIP_MAGIC = b"PK\x03\x04"
"""How a ``torch.save`` file starts (a zip archive)."""
LEGACY_MAGIC = pickle.dumps(torch.serialization.MAGIC_NUMBER, protocol=2)
"""How a legacy (pre-zip) ``torch.save`` file starts: its magic number, pickled."""


def manifest_path(path: str) -> str | None:
    """The manifest ``path`` names (the file itself or a folder holding one); None when it names neither."""
    if os.path.isdir(path) and os.path.isfile(os.path.join(path, MANIFEST)):
        return os.path.join(path, MANIFEST)
    if os.path.basename(path) == MANIFEST:
        return path
    return None


def read_portable(path: str) -> bytes:
    """The checkpoint's bytes joined from the parts of the manifest at ``path``, every hash checked;
    :class:`CheckpointError` (one line) naming a missing, short or altered part."""
    try:
        with open(path) as f:
            manifest = json.load(f)
        parts = manifest["parts"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"portable checkpoint {path}: not a readable manifest ({type(e).__name__}: {e})") from None
    folder, chunks = os.path.dirname(path), []
    for part in parts:
        part_path = os.path.join(folder, part["name"])
        if not os.path.isfile(part_path):
            raise CheckpointError(f"portable checkpoint {path}: part {part['name']} is missing")
        with open(part_path, "rb") as f:
            chunk = f.read()
        if len(chunk) != part["bytes"] or hashlib.sha256(chunk).hexdigest() != part["sha256"]:
            raise CheckpointError(f"portable checkpoint {path}: part {part['name']} is {len(chunk)} bytes, not the "
                                  f"{part['bytes']} written, or its contents changed")
        chunks.append(chunk)
    data = b"".join(chunks)
    if hashlib.sha256(data).hexdigest() != manifest.get("sha256"):
        raise CheckpointError(f"portable checkpoint {path}: the joined parts do not match the manifest's hash")
    return data


def check_torch_format(path: str, source) -> None:
    """:class:`CheckpointError` for a plain pickle (``pickle.dump``, not ``torch.save``): a pickle
    that is no torch checkpoint is never handed to the unpickler."""
    if isinstance(source, io.BytesIO):
        head = source.getvalue()[: len(LEGACY_MAGIC)]
    else:
        with open(source, "rb") as f:
            head = f.read(len(LEGACY_MAGIC))
    if head[:1] == b"\x80" and not head.startswith(ZIP_MAGIC) and head != LEGACY_MAGIC:
        raise CheckpointError(f"checkpoint {path} is a plain pickle, not a weights-only torch checkpoint "
                              f"(torch.save); not unpickled (a pickle could run code)")


def read_checkpoint(path: str, device="cpu") -> dict:
    """The train.sac checkpoint at ``path`` as saved (configs upgraded), or :class:`CheckpointError`
    saying why it is not one (:func:`load_checkpoint_file`)."""
    state = load_checkpoint_file(path, device)
    missing = [k for k in REQUIRED_KEYS if k not in state]
    if missing:
        raise CheckpointError(f"checkpoint {path} is not a train.sac checkpoint: it has no {', '.join(missing)}")
    upgrade_configs(state.get("configs") or {})
    return state


ANY_VALUE = object()
"""A removed field whose value never changed what the env does (a range of an option also removed)."""
REMOVED_FIELDS = {("env", "task", "air_goal_rule"): "episode", ("env", "curriculum", "objects_schedule"): "reference",
                  ("env", "scene", "bases_on_tables"): False, ("env", "scene", "table_gap"): 0.10,
                  ("env", "task", "table_split"): "reference", ("env", "task", "object_yaw"): "flip",
                  ("env", "task", "object_yaw_noise"): ANY_VALUE}
"""Config fields that no longer exist -> the value whose behaviour stayed: a checkpoint saved with that
value reads as today's configs; one that used the removed option cannot be rebuilt."""


ADDED_FIELDS = {("network", "critic_trunk"): "twin"}
"""Fields of a :data:`FIXED` section added since checkpoints were first written -> the value every
checkpoint without the field ran with (the networks they hold need it)."""


def upgrade_configs(saved: dict) -> dict:
    """Saved configs in today's layout, in place: checkpoints before 2026-12-20 kept the symmetry
    mode in the train section (``TrainConfig.symmetry``), now ``NetworkConfig.symmetry``; they may
    lack :data:`ADDED_FIELDS` (set to the value they ran with) and may hold :data:`REMOVED_FIELDS`
    (dropped when they hold the surviving value, else CheckpointError)."""
    train = saved.get("train") or {}
    if "symmetry" in train:
        saved.setdefault("network", {}).setdefault("symmetry", train.pop("symmetry"))
    for (section, name), value in ADDED_FIELDS.items():
        if saved.get(section):
            saved[section].setdefault(name, value)
    for (top, section, name), kept in REMOVED_FIELDS.items():
        values = (saved.get(top) or {}).get(section) or {}
        if name not in values:
            continue
        value = values.pop(name)
        if kept is not ANY_VALUE and value != kept:
            raise CheckpointError(f"the checkpoint's {top}.{section}.{name} is {value!r}, an option removed "
                                  f"(only {kept!r} remains): this code cannot rebuild its env")
    return saved


@functools.lru_cache(maxsize=1)
def provenance() -> dict:
    """{"packages": {name: version or None}, "commit": hash or None, "dirty": bool or None}."""
    packages = {}
    for name in PACKAGES:
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            packages[name] = None
    return {"packages": packages, **git_state(os.path.dirname(os.path.abspath(__file__)))}


def git_state(directory: str) -> dict:
    """{"commit", "dirty"} of the git work tree holding ``directory``; None each without git or a repository."""
    def git(*args):
        return subprocess.run(["git", "-C", directory, *args], capture_output=True, text=True, timeout=10, check=True).stdout

    try:
        return {"commit": git("rev-parse", "HEAD").strip(), "dirty": bool(git("status", "--porcelain", "-uno").strip())}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def describe(saved: dict | None) -> str:
    """"torch 2.13.0, warp-lang 1.9, ..., commit abc1234" of a checkpoint's provenance."""
    if not saved:
        return "no provenance recorded"
    versions = ", ".join(f"{k} {v}" for k, v in saved.get("packages", {}).items() if v)
    commit = saved.get("commit")
    return f"{versions}, commit {commit[:10] + (' (dirty)' if saved.get('dirty') else '') if commit else 'unknown'}"


def saved_defaults(state: dict) -> dict:
    """The checkpoint's configs as YAML-like sections, less :data:`NOT_CARRIED` (the env's seed follows train.seed)."""
    sections = {k: dict(v) for k, v in (state.get("configs") or {}).items()}
    for section, names in NOT_CARRIED.items():
        for name in names:
            sections.get(section, {}).pop(name, None)
    sections.get("env", {}).pop("seed", None)
    return sections


def config_changes(saved: dict, current: dict) -> tuple[list[str], list[str]]:
    """(refused, changed): "section.field saved -> current" for every field that differs, split into
    those :data:`FIXED` refuses and the others (``saved``/``current``: section -> asdict of a config)."""
    refused, changed = [], []
    for section, values in current.items():
        old = saved.get(section)
        if old is None:
            continue
        for name, value in flatten(values).items():
            before = flatten(old).get(name, "(absent)")
            if before == value or name in NOT_CARRIED.get(section, ()):
                continue
            fixed = section in FIXED and (FIXED[section] is None or name in FIXED[section]) \
                and name not in FREE.get(section, ())
            (refused if fixed else changed).append(f"{section}.{name} {before!r} -> {value!r}")
    return refused, changed


def check_resumable(path: str, state: dict, current: dict):
    """:class:`CheckpointError` if ``current`` (section -> its fields as plain data:
    :meth:`train.config.ConfigTree.sections`) changes a :data:`FIXED` field of the checkpoint
    ``state`` read from ``path``."""
    refused, _ = config_changes(state.get("configs") or {}, current)
    if refused:
        raise CheckpointError(f"checkpoint {path} cannot resume with these settings: {'; '.join(refused)} "
                              f"(the networks, env kind and symmetry mode stay those of the checkpoint)")


def flatten(values: dict, prefix: str = "") -> dict:
    """{"a.b": v} of nested dicts; lists and tuples compare as tuples."""
    out = {}
    for key, value in values.items():
        if isinstance(value, dict):
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = tuple(value) if isinstance(value, list) else value
    return out
