"""Test support: read the env's per-world arrays by name, wherever the env keeps them.

The env's loose per-world arrays (``env.tcp_target``, ``env.terminated``, ...) are being regrouped
into ``env.episode`` (episode state) and ``env.outputs`` (step outputs); tests read them through
:func:`env_array` so they work before and after.
"""

from __future__ import annotations

import numpy as np
import warp as wp

GROUPS = ("episode", "outputs")


def env_array(env, name: str) -> wp.array:
    """The env's array ``name`` from ``env.episode``/``env.outputs`` if there, else ``env.<name>``."""
    for group in GROUPS:
        holder = getattr(env, group, None)
        if holder is not None and hasattr(holder, name):
            return getattr(holder, name)
    if hasattr(env, name):
        return getattr(env, name)
    if hasattr(env, "_" + name):  # e.g. count_finished, private today
        return getattr(env, "_" + name)
    raise AttributeError(f"env has no array {name!r} (looked in {GROUPS} and on the env)")


def read(env, name: str) -> np.ndarray:
    """A host copy of :func:`env_array`."""
    return env_array(env, name).numpy().copy()


def write(env, name: str, values) -> None:
    """Overwrite the env's array ``name`` (host to device)."""
    arr = env_array(env, name)
    arr.assign(np.asarray(values, dtype=arr.numpy().dtype).reshape(arr.numpy().shape))
