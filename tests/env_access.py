"""Test support: read and write the env's per-world arrays by name.

The env keeps them in ``env.episode`` (episode state) and ``env.outputs`` (step outputs).
"""

from __future__ import annotations

import numpy as np
import warp as wp

GROUPS = ("episode", "outputs")


def env_array(env, name: str) -> wp.array:
    """The env's array ``name`` from ``env.episode`` or ``env.outputs``."""
    for group in GROUPS:
        holder = getattr(env, group)
        if hasattr(holder, name):
            return getattr(holder, name)
    raise AttributeError(f"env has no array {name!r} (looked in env.{' and env.'.join(GROUPS)})")


def read(env, name: str) -> np.ndarray:
    """A host copy of :func:`env_array`."""
    return env_array(env, name).numpy().copy()


def write(env, name: str, values) -> None:
    """Overwrite the env's array ``name`` (host to device)."""
    arr = env_array(env, name)
    arr.assign(np.asarray(values, dtype=arr.numpy().dtype).reshape(arr.numpy().shape))
